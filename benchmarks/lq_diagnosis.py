"""Who is wrong near the goal, the actor or the critic? (issue #11, RESULTS finding 9)

On the LQ problem of ``benchmarks/lq_precision.py`` (LQR optimal), trains SDEC-SAC and, at each
of 8 evaluations, prints the protocol's return beside: the actor's deterministic action (the
mode) at the goal, the greedy action of the critic (the clipped double-Q minimum over a
201-point action grid) at the goal and at ``(0.3, 0)`` (LQR: 0 and -0.365), the range of
``Q(0, .)`` over the action box, ``Q(0, 0)``, and the temperature. When the actor's mode tracks
the critic's greedy action, an offset at the goal is the critic's.

    python benchmarks/lq_diagnosis.py [--steps 20000] [--seed 0] [--set k=v ...]
"""

import argparse
import tempfile
import time

import torch
from lq_precision import double_integrator

from sdec_trl.modules.actor import tanh_normal_parts
from sdec_trl.training import SACTrainer
from sdec_trl.training.config import parse_assignments
from sdec_trl.training.recipes import make_config


class DiagnosedTrainer(SACTrainer):
    """SACTrainer that prints the actor's and the critic's actions near the goal at each evaluation."""

    grid = torch.linspace(-1.0, 1.0, 201)[:, None]

    @torch.no_grad()
    def greedy(self, state) -> tuple[float, torch.Tensor]:
        critic = self.critic.module
        params = self.loss.qvalue_network_params.get("module")
        states = torch.tensor([state]).expand(self.grid.shape[0], 2)
        q = critic.ensemble_forward(states, self.grid, params).min(0).values.flatten()
        return float(self.grid[q.argmax(), 0]), q

    def evaluate(self):
        result = super().evaluate()
        net, low, high = tanh_normal_parts(self.actor)
        with torch.no_grad():
            loc, _ = net(self.train_system.observe(torch.zeros(1, 2)))
            mode = float(((high + low) / 2 + (high - low) / 2 * torch.tanh(loc)).flatten()[0])
        at_goal, q = self.greedy([0.0, 0.0])
        off_goal, _ = self.greedy([0.3, 0.0])
        print(
            f"{self.frames:6d} frames: return {result.mean:9.3f}; actor mode at the goal "
            f"{mode:+.3f}, critic greedy at the goal {at_goal:+.3f} (LQR 0), at (0.3, 0) "
            f"{off_goal:+.3f} (LQR -0.365); Q(0, .) range {float(q.max() - q.min()):.3f}, "
            f"Q(0, 0) {float(q[len(q) // 2]):.2f}; temperature {float(self.loss.log_alpha.detach().exp()):.3g}",
            flush=True,
        )
        return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sigma", type=float, default=0.5)
    parser.add_argument("--set", nargs="*", default=[], help="config overrides k=v")
    args = parser.parse_args()
    torch.set_num_threads(1)
    system = double_integrator(args.sigma)
    extra = parse_assignments(args.set)
    config = make_config(
        "sac", system=system.name, seed=args.seed, total_steps=args.steps,
        eval_every=args.steps // 8, threads=1, **extra,
    )  # fmt: skip
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        DiagnosedTrainer(config, tmp, system=system, progress=False).train()
    print(f"{time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
