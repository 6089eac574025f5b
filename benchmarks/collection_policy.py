"""Collection cost per frame: the SAC actor as TorchRL's ProbabilisticActor against a lean module.

Issue 15, item 4. A TorchRL ``Collector`` over 8 pendulum envs, 200 frames per batch, 50
batches, with (a) the trainer's actor (``ProbabilisticActor`` + ``TanhNormal``) and (b) a
plain ``TensorDictModule`` running the same actor network and ``tanh_normal_rsample``; the two
alternate twice in one process. Prints milliseconds per frame.

    python benchmarks/collection_policy.py [--threads 1]
"""

import argparse
import time

import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from sdec_trl import make_env
from sdec_trl.modules import make_actor, tanh_normal_parts, tanh_normal_rsample


class LeanPolicy(torch.nn.Module):
    """The actor's network and a reparameterised tanh-Gaussian draw, nothing else."""

    def __init__(self, actor) -> None:
        super().__init__()
        self.net, self.low, self.high = tanh_normal_parts(actor)

    def forward(self, observation):
        loc, scale = self.net(observation)
        return tanh_normal_rsample(loc, scale, self.low, self.high, torch.randn_like(loc))[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    env = make_env("pendulum", num_envs=8, sigma=1.0, seed=0)
    actor = make_actor(env.system)
    lean = TensorDictModule(LeanPolicy(actor), in_keys=["observation"], out_keys=["action"])
    for name, policy in (("ProbabilisticActor", actor), ("lean module", lean)) * 2:
        collector = Collector(
            env, policy, frames_per_batch=200, total_frames=-1,
            exploration_type=ExplorationType.RANDOM,
        )  # fmt: skip
        batches = iter(collector)
        next(batches)
        t0 = time.perf_counter()
        with torch.no_grad():
            for _ in range(50):
                next(batches)
        print(f"{name:20s} {(time.perf_counter() - t0) / (50 * 200) * 1e3:.4f} ms per frame")
        collector.shutdown()


if __name__ == "__main__":
    main()
