"""The SAC update with the fused random-feature heads against the materialised features (issue 15).

``SpectralCritic(fuse=True)`` evaluates ``w^T LayerNorm(psi(f(s, a))) + b`` by
``normalized_fourier_heads`` (one pass of reductions, the ``[B, m]`` features never written,
recomputed in the backward pass); ``fuse=False`` is the previous path (features, LayerNorm and
heads as separate tensors). Both run as the trainer runs them: one compiled ``FusedUpdate``
(loss, gradients, Adam, Polyak), on the same replay data, interleaved in blocks in one process
so the machine's drift cancels in the ratio. Also printed, measured in the same run: the GEMM
ceiling (a 256 x 256 x 256 float32 product) and a fused elementwise reference, one sine over
the ``[B, m]`` matrix (compiled), beside which a feature evaluation can be read.

    python benchmarks/fused_heads.py [--threads 2] [--blocks 5] [--updates 20]
    python benchmarks/fused_heads.py --profile quadrotor2d   # where the fused update's time goes

``--profile SYSTEM`` prints instead torch's profiler table of 10 fused updates at that system's
paper setting, with inductor's kernels named (``cpp.enable_kernel_profile``).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

from sdec_trl import make_env
from sdec_trl.losses import SpectralSACLoss
from sdec_trl.modules import SpectralCritic, make_actor
from sdec_trl.training.fused_update import FusedUpdate
from sdec_trl.transforms import RandomFourierFeatures

SETTINGS = [  # (system, m, batch): the default, and the paper's pendubot / drone / cart-pole
    ("pendulum", 512, 256),
    ("pendubot", 4096, 1024),
    ("quadrotor2d", 4096, 1024),
    ("cartpole", 8192, 1024),
]


def make_update(system, m: int, fuse: bool) -> FusedUpdate:
    return update_for(system, RandomFourierFeatures(system, m, seed=0), fuse=fuse)


def update_for(system, features, fuse: bool = True) -> FusedUpdate:
    """The trainer's compiled SAC update with a spectral critic on ``features``."""
    critic = TensorDictModule(
        SpectralCritic(features, normalize=True, scale=10.0, fuse=fuse),
        in_keys=["state", "action"],
        out_keys=["state_action_value"],
    )
    torch.manual_seed(0)
    loss = SpectralSACLoss(make_actor(system), critic, loss_function="l2", alpha_init=0.1)
    loss.make_value_estimator(gamma=system.gamma)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-4)
    terms = ["loss_actor", "loss_qvalue", "loss_alpha"]
    return FusedUpdate(loss, opt, terms, target_updater=SoftUpdate(loss, tau=0.005))


def gemm_gflops(reps: int = 50) -> float:
    a, b = torch.randn(256, 256), torch.randn(256, 256)
    for _ in range(5):
        a @ b
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * 256**3 * reps / (time.perf_counter() - t0) / 1e9


def sine_ms(batch: int, m: int, reps: int = 10) -> float:
    x = torch.randn(batch, m) * 3.0
    sine = torch.compile(torch.sin)
    for _ in range(3):
        sine(x)
    t0 = time.perf_counter()
    for _ in range(reps):
        sine(x)
    return (time.perf_counter() - t0) / reps * 1e3


def replay(name: str):
    env = make_env(name, num_envs=16, sigma=1.0, seed=0)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100_000))
    rb.extend(env.rollout(200, break_when_any_done=False).reshape(-1))
    return env, rb


def profile(name: str) -> None:
    import torch._inductor.config as inductor_config
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    inductor_config.cpp.enable_kernel_profile = True
    _, m, batch = next(s for s in SETTINGS if s[0] == name)
    env, rb = replay(name)
    update = make_update(env.system, m, True)
    keys = update.objective.in_keys
    for _ in range(5):
        update(rb.sample(batch).select(*keys))
    samples = [rb.sample(batch).select(*keys) for _ in range(10)]
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        for td in samples:
            update(td)
    print(f"# {name}, m = {m}, batch {batch}: 10 fused updates")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--blocks", type=int, default=5)
    parser.add_argument("--updates", type=int, default=20, help="updates per block")
    parser.add_argument("--systems", nargs="*", default=None, help="restrict to these systems")
    parser.add_argument("--profile", default=None, help="profile the fused update of SYSTEM")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.profile:
        profile(args.profile)
        return
    print(
        f"# {args.threads} thread(s), torch {torch.__version__}; GEMM ceiling "
        f"{gemm_gflops():.0f} GFLOP/s (256^3 float32); median ms per update over "
        f"{args.blocks} interleaved blocks of {args.updates}"
    )
    print("system        m      B     sine [B,m]   materialised    fused   ratio   fused updates/s")
    for name, m, batch in SETTINGS:
        if args.systems and name not in args.systems:
            continue
        env, rb = replay(name)
        updates = {fuse: make_update(env.system, m, fuse) for fuse in (False, True)}
        keys = updates[True].objective.in_keys
        times = {False: [], True: []}
        for block in range(args.blocks + 1):  # block 0 compiles and warms up
            for fuse, update in updates.items():
                samples = [rb.sample(batch).select(*keys) for _ in range(args.updates)]
                t0 = time.perf_counter()
                for td in samples:
                    update(td)
                if block:
                    times[fuse].append((time.perf_counter() - t0) / args.updates * 1e3)
        slow, fast = statistics.median(times[False]), statistics.median(times[True])
        print(
            f"{name:12s} {m:5d} {batch:5d}   {sine_ms(batch, m):7.2f} ms   {slow:9.2f} ms  "
            f"{fast:7.2f} ms  {slow / fast:5.2f}x  {1e3 / fast:8.0f}"
        )


if __name__ == "__main__":
    main()
