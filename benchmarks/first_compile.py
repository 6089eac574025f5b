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

``--horizons 1 10 50`` repeats every measurement for each ``actor_horizon`` (the SAC actor's
loss through ``H - 1`` steps of the model, unrolled in the compiled graph): what a look-ahead
costs in compilation and in updates per second, side by side in one run; each horizon's eager
rate (``compile=False``) is measured too, so "compiled / eager" says whether compiling pays.

    python benchmarks/first_compile.py
    python benchmarks/first_compile.py --variant default --variant nopm:pattern_matcher=False
    python benchmarks/first_compile.py --system cartpole --horizons 1 10 50 --repeats 1
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

from sdec_trl.training.config import parse_assignment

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

cfg = make_config("sac", system=sys.argv[2], threads=1, compile=sys.argv[3] == "1",
                  restarts=1, **json.loads(sys.argv[4]))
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


def child(
    settings: dict, system: str, cache: str, compile_: bool = True, overrides: dict | None = None
) -> dict:
    """One fresh process: ``settings`` are inductor options, ``overrides`` config fields."""
    env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=cache, OMP_NUM_THREADS="1")
    flag = "1" if compile_ else "0"
    out = subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps(settings), system, flag,
         json.dumps(overrides or {})],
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
        key, value = parse_assignment(item, flag="--variant", form="NAME:KEY=VALUE,...")
        settings[key] = value
    return name, settings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", action="append", default=None, help="name:key=value,...")
    parser.add_argument("--system", default="pendulum")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument(
        "--horizons", type=int, nargs="+", default=None,
        help="actor_horizon values to measure each variant at (default: the recipe's)",
    )  # fmt: skip
    args = parser.parse_args()
    variants = dict(map(parse_variant, args.variant or ["default"]))
    horizons = args.horizons or [None]
    configs = {  # label -> config overrides
        (f"H={h}" if h is not None else "recipe"): ({} if h is None else {"actor_horizon": h})
        for h in horizons
    }
    eager = {}
    for label, overrides in configs.items():
        eager[label] = child({}, args.system, tempfile.mkdtemp(), False, overrides)["rate"]
        print(f"# {args.system}, {label}, one thread; eager (compile=False): "
              f"{eager[label]:.1f} updates/s", flush=True)  # fmt: skip
    keys = [(name, label) for label in configs for name in variants]
    rows = {key: {"cold": [], "warm": [], "rate": [], "times": None} for key in keys}
    for _ in range(args.repeats):
        for name, label in keys:
            with tempfile.TemporaryDirectory() as cache:
                cold = child(variants[name], args.system, cache, True, configs[label])
                warm = child(variants[name], args.system, cache, True, configs[label])
            row = rows[name, label]
            row["cold"].append(cold["first"])
            row["warm"].append(warm["first"])
            row["rate"] += [cold["rate"], warm["rate"]]
            row["times"] = row["times"] or cold["times"]
            print(f"  {name} {label}: cold {cold['first']:.1f} s, warm {warm['first']:.1f} s, "
                  f"{cold['rate']:.0f} / {warm['rate']:.0f} updates/s", flush=True)  # fmt: skip
    print(
        f"\n{'variant':28s} {'cold first call':>16s} {'warm':>8s} {'updates/s':>10s}"
        f" {'eager/s':>8s} {'compiled/eager':>15s}"
    )
    for (name, label), row in rows.items():
        rate = statistics.median(row["rate"])
        print(
            f"{name + ' ' + label:28s} {statistics.median(row['cold']):14.1f} s"
            f" {statistics.median(row['warm']):6.1f} s {rate:10.0f} {eager[label]:8.1f}"
            f" {rate / eager[label]:14.1f}x"
        )
    for (name, label), row in rows.items():
        print(f"\nbreakdown of {name} {label}'s first cold compilation (s):")
        for phase, key in PHASES.items():
            print(f"  {phase:34s} {row['times'].get(key, float('nan')):6.1f}")


if __name__ == "__main__":
    main()
