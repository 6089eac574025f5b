"""The first run's compilation of the SAC update (issue 15, item 6).

Each measurement is a fresh process: the pendulum's SAC trainer with its recipe (one thread),
a replay buffer of a few collected rounds, then the first call of the fused update (what
``torch.compile`` compiles) and 200 calls after it. "cold" gives the process an empty
inductor cache folder of its own, "warm" runs a second process on the cold one's folder (what
every later run on the machine sees). Each variant sets inductor options (``--variant
name:key=value,...``) in its processes; ``default`` sets none. Variants run interleaved,
``--repeats`` times, so a machine that drifts affects them alike; the report gives each
variant's medians and the breakdown of the compilation (``torch._dynamo.utils.compile_times``)
of its first cold run.

    python benchmarks/first_compile.py
    python benchmarks/first_compile.py --variant default --variant nopm:pattern_matcher=False
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

CHILD = r"""
import json, os, sys, tempfile, time
settings = json.loads(sys.argv[1])
import torch
import torch._inductor.config as inductor_config
for key, value in settings.items():
    setattr(inductor_config, key, value)
torch.set_num_threads(1)
from sdec_trl.training.recipes import make_config
from sdec_trl.training.sac import SACTrainer

cfg = make_config("sac", system=sys.argv[2], threads=1, compile=sys.argv[3] == "1")
trainer = SACTrainer(cfg, tempfile.mkdtemp(), progress=False)
for _ in range(8):
    trainer.replay_buffer.extend(next(trainer._batches).reshape(-1))
batches = [trainer.replay_buffer.sample(cfg.batch_size).select(*trainer._in_keys)
           for _ in range(201)]
start = time.perf_counter()
trainer._update(batches[0])
first = time.perf_counter() - start
n = 200 if cfg.compile else 40
start = time.perf_counter()
for batch in batches[1 : n + 1]:
    trainer._update(batch)
rate = n / (time.perf_counter() - start)
times = {}
if cfg.compile:
    names, values = torch._dynamo.utils.compile_times(repr="csv", aggregate=True)
    times = {name: float(value) for name, value in zip(names, values)}
print("RESULT " + json.dumps({"first": first, "rate": rate, "compiled": trainer._step.compiled,
                              "times": times}))
"""

PHASES = {  # compile_times entries: what each part of the compilation costs
    "dynamo tracing": "bytecode_tracing",
    "AOT autograd (all)": "create_aot_dispatcher_function",
    "inductor lowering": "GraphLowering.run",
    "inductor scheduling + codegen": "GraphLowering.codegen",
    "waiting for C++ builds": "async_compile.wait",
    "C++ builds (summed over workers)": "compile_file",
}


def child(settings: dict, system: str, cache: str, compile_: bool = True) -> dict:
    env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=cache, OMP_NUM_THREADS="1")
    out = subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps(settings), system, "1" if compile_ else "0"],
        capture_output=True, text=True, env=env,
    )  # fmt: skip
    for line in out.stdout.splitlines():
        if line.startswith("RESULT "):
            result = json.loads(line[len("RESULT ") :])
            if compile_ and not result["compiled"]:  # fell back to eager: the times mean nothing
                raise RuntimeError(f"the update did not compile:\n{out.stderr[-3000:]}")
            return result
    raise RuntimeError(f"measurement failed:\n{out.stderr[-3000:]}")


def parse_variant(text: str) -> tuple[str, dict]:
    name, _, rest = text.partition(":")
    settings = {}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        settings[key] = json.loads(value.lower() if value in ("True", "False") else value)
    return name, settings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", action="append", default=None, help="name:key=value,...")
    parser.add_argument("--system", default="pendulum")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    variants = dict(map(parse_variant, args.variant or ["default"]))
    eager = child({}, args.system, tempfile.mkdtemp(), compile_=False)
    print(f"# {args.system}, recipe, one thread; eager (compile=False): {eager['rate']:.1f} "
          "updates/s", flush=True)  # fmt: skip
    rows = {name: {"cold": [], "warm": [], "rate": [], "times": None} for name in variants}
    for _ in range(args.repeats):
        for name, settings in variants.items():
            with tempfile.TemporaryDirectory() as cache:
                cold = child(settings, args.system, cache)
                warm = child(settings, args.system, cache)
            row = rows[name]
            row["cold"].append(cold["first"])
            row["warm"].append(warm["first"])
            row["rate"] += [cold["rate"], warm["rate"]]
            row["times"] = row["times"] or cold["times"]
            print(f"  {name}: cold {cold['first']:.1f} s, warm {warm['first']:.1f} s, "
                  f"{cold['rate']:.0f} / {warm['rate']:.0f} updates/s", flush=True)  # fmt: skip
    print(f"\n{'variant':28s} {'cold first call':>16s} {'warm':>8s} {'updates/s':>10s}")
    for name, row in rows.items():
        print(
            f"{name:28s} {statistics.median(row['cold']):14.1f} s {statistics.median(row['warm']):6.1f} s"
            f" {statistics.median(row['rate']):10.0f}"
        )
    for name, row in rows.items():
        print(f"\nbreakdown of {name}'s first cold compilation (s):")
        for label, key in PHASES.items():
            print(f"  {label:34s} {row['times'].get(key, float('nan')):6.1f}")


if __name__ == "__main__":
    main()
