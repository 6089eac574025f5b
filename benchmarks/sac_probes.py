"""Training-time probes of SDEC-SAC's recipes (finding 20 of benchmarks/RESULTS.md).

Each probe trains a system's SDEC-SAC recipe (random features) with one change, on seeds and
starts of our own (``--eval-seed``, and ``--validation-seed`` where a checkpoint is chosen),
never on the protocol's, and prints the evaluation returns:

- ``resets``: while collecting, each episode ends after every step with probability
  ``--reset-probability`` (:class:`~sdec_trl.envs.DiscountedResets`, a truncation: targets still
  bootstrap through it), so the replay data holds more starts of the reset distribution;
- ``ema``: training unchanged; beside the actor, exponential moving averages of its parameters
  (``torch.optim.swa_utils``' EMA rule, one per ``--halflives`` entry, a half-life in updates)
  are evaluated on the same starts at every evaluation (a Polyak-averaged policy against the
  wander between checkpoints);
- ``lstsq``: the library's ``critic_fit="lstsq"`` (:class:`~sdec_trl.training.SACConfig`):
  the critic's SGD off, and after every round of updates the heads ``(w, b)`` set to the
  ridge least-squares fit (``--ridge``, on the layer-normalised features; the bias
  unpenalised) of the soft Bellman targets (:meth:`~sdec_trl.losses.SpectralSACLoss.fit_critic`)
  on ``--samples`` draws from the last ``--recent`` frames (default: the whole buffer): LSPE's
  critic step (Algorithm 1) inside SAC. At the end the critic-greedy policy (201 actions) is
  evaluated beside the actor; ``lstsq-ema`` adds the EMAs of ``ema``;
- ``lstsq-after``: the recipe's SGD critic until ``--switch`` frames, then the least-squares
  fit of ``lstsq`` (``critic_fit_after``) (a fine-tuning of the precision near the goal once the policy reaches it;
  ``--run-dir`` and ``--resume`` continue one run from its checkpoint, so both branches can
  start from the same one);
- ``sgd``: the recipe itself, unchanged (the baseline of ``lstsq``).

``--system lq`` is the linear-quadratic problem of ``benchmarks/lq_precision.py`` (LQR optimal;
its action at the goal is printed), ``--system balance`` its nonlinear stabilisation task. The action bound (``--saturation RUN``) evaluates a trained
run's deterministic policy with its action scaled by ``k`` about the box's centre and clipped,
``a_k = clip(mid + k (a - mid))``: if a tanh policy that cannot reach its bounds were what it
lacks, ``k > 1`` would score better.

    python benchmarks/sac_probes.py --probe resets --system pendulum --reset-probability 0.02 --seeds 1 --steps 15000 --eval-every 5000
    python benchmarks/sac_probes.py --probe ema --system quadrotor2d --sigma 1 --seeds 1 2 --steps 20000 --eval-every 2500 --validation-seed 8
    python benchmarks/sac_probes.py --probe lstsq --system lq --sigma 0.5 --ridge 0.3 --seeds 0
    python benchmarks/sac_probes.py --saturation RUN [--eval-seed 7]
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModuleBase
from torch.optim.swa_utils import get_ema_multi_avg_fn
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from sdec_trl.envs import DiscountedResets
from sdec_trl.evaluation import evaluate_policy
from sdec_trl.training.config import parse_assignments
from sdec_trl.training.recipes import make_config
from sdec_trl.training.registry import load_run_policy
from sdec_trl.training.sac import SACTrainer

sys.path.insert(0, str(Path(__file__).parent))
from critic_greedy import critic_greedy_policy
from lq_precision import action_at_goal, double_integrator, pendulum_balance


class ResetsTrainer(SACTrainer):
    """The recipe, collecting through :class:`DiscountedResets` (``1 - gamma = p``)."""

    reset_probability: float = 0.0

    def build_collector(self, env, policy, postproc=None) -> None:
        # the env the trainer built (its reward scaling included), wrapped once more
        self.env = TransformedEnv(
            env, DiscountedResets(1.0 - self.reset_probability, seed=self.config.seed + 2)
        )
        super().build_collector(self.env, policy, postproc=postproc)


class EMATrainer(SACTrainer):
    """The recipe; EMAs of the actor's parameters evaluated beside it (training unchanged)."""

    halflives: tuple[float, ...] = ()

    def build(self) -> None:
        super().build()
        self.emas = [copy.deepcopy(self.actor) for _ in self.halflives]
        self._seen = 0
        self.rows: dict[int, dict[int, list[float]]] = {}

    def train_round(self):
        metrics = super().train_round()
        n, self._seen = self.num_updates - self._seen, self.num_updates
        if n:
            actor = list(self.actor.parameters())
            with torch.no_grad():
                for halflife, ema in zip(self.halflives, self.emas):
                    # n updates of the per-update EMA of decay 2^(-1/halflife) toward the
                    # round's last parameters
                    update = get_ema_multi_avg_fn(0.5 ** (n / halflife))
                    update(list(ema.parameters()), actor, None)
        return metrics

    def evaluate(self, seed=None):
        result = super().evaluate(seed)
        seed = self.config.eval_seed if seed is None else seed
        row = [result.mean]
        for ema in self.emas:
            row.append(
                evaluate_policy(
                    ema,
                    self.eval_system,
                    num_episodes=self.config.eval_episodes,
                    seed=seed,
                    device=self.device,
                ).mean
            )
        self.rows.setdefault(self.frames, {})[seed] = row
        return result


class _Scaled(TensorDictModuleBase):
    """A policy's deterministic action scaled by ``k`` about the box's centre, clipped."""

    def __init__(self, policy, system, k: float) -> None:
        super().__init__()
        self.policy, self.k = policy, float(k)
        self.in_keys, self.out_keys = list(policy.in_keys), ["action"]
        self.mid = (system.action_high + system.action_low) / 2
        self.half = (system.action_high - system.action_low) / 2

    def forward(self, tensordict):
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            action = self.policy(tensordict.clone())["action"]
        unit = (self.k * (action - self.mid) / self.half).clamp(-1.0, 1.0)
        tensordict["action"] = (self.mid + unit * self.half).to(action)
        return tensordict


def saturation(run: str, eval_seed: int, ks=(1.0, 1.05, 1.1, 1.25, 1.5, 2.0)) -> None:
    policy, system, _, frames = load_run_policy(run)
    for k in ks:
        result = evaluate_policy(_Scaled(policy, system, k), system, seed=eval_seed)
        print(f"{run} ({frames} frames), eval seed {eval_seed}, k = {k:g}: {result.mean:.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--probe", choices=["resets", "ema", "lstsq", "lstsq-ema", "lstsq-after", "sgd"]
    )
    parser.add_argument("--saturation", metavar="RUN", help="the action-bound probe of a run")
    parser.add_argument("--system", default="pendulum")
    parser.add_argument("--sigma", type=float, default=0.0)
    parser.add_argument(
        "--action-cost", type=float, default=None,
        help="lq / balance: the weight of u^2 in the reward (a diagnostic variant)",
    )  # fmt: skip
    parser.add_argument("--seeds", type=int, nargs="+", default=[1])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--eval-every", type=int, default=5_000)
    parser.add_argument("--eval-seed", type=int, default=7)
    parser.add_argument("--validation-seed", type=int, default=None)
    parser.add_argument("--reset-probability", type=float, default=0.02)
    parser.add_argument("--halflives", type=float, nargs="+", default=[500.0, 2000.0, 5000.0])
    parser.add_argument("--samples", type=int, default=8192)
    parser.add_argument("--ridge", type=float, default=0.3)
    parser.add_argument(
        "--recent", type=int, default=None, help="lstsq: fit on the last N frames only"
    )
    parser.add_argument("--switch", type=int, default=0, help="lstsq-after: frames of SGD first")
    parser.add_argument("--run-dir", default=None, help="keep the run here (one seed)")
    parser.add_argument("--resume", action="store_true", help="resume the run in --run-dir")
    parser.add_argument("--set", nargs="*", default=[], help="config overrides k=v")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.saturation:
        saturation(args.saturation, args.eval_seed)
        return
    if args.probe is None:
        parser.error("give --probe or --saturation RUN")
    extra = {}
    if args.probe in ("lstsq", "lstsq-ema", "lstsq-after"):  # the library's critic_fit="lstsq"
        window = 10**9 if args.recent is None else args.recent  # None: the whole buffer
        extra = {
            "critic_window": window,
            "critic_fit_samples": args.samples,
            "critic_fit_ridge": args.ridge,
            "critic_fit": "lstsq",
            "critic_fit_after": args.switch if args.probe == "lstsq-after" else 0,
        }
    trainer_class = {
        "resets": type("Probe", (ResetsTrainer,), {"reset_probability": args.reset_probability}),
        "ema": type("Probe", (EMATrainer,), {"halflives": tuple(args.halflives)}),
        "lstsq": SACTrainer,
        "lstsq-ema": type("Probe", (EMATrainer,), {"halflives": tuple(args.halflives)}),
        "lstsq-after": SACTrainer,
        "sgd": SACTrainer,
    }[args.probe]
    extra.update(parse_assignments(args.set))
    system, names = None, {"system": args.system, "sigma": args.sigma, "eval_seed": args.eval_seed}
    if args.system in ("lq", "balance"):
        make_task = double_integrator if args.system == "lq" else pendulum_balance
        options = {} if args.action_cost is None else {"action_cost": args.action_cost}
        system = make_task(args.sigma, **options)
        names = {"system": system.name, "eval_seed": args.eval_seed}
    for seed in args.seeds:
        config = make_config(
            "sac",
            features=extra.get("features", "rff"),
            seed=seed,
            total_steps=args.steps,
            eval_every=args.eval_every,
            validation_seed=args.validation_seed,
            threads=1,
            restarts=1,  # a probe studies one run (the drone recipe's restarts: finding 52)
            **names,
            **{k: v for k, v in extra.items() if k != "features"},
        )
        t0 = time.time()
        with tempfile.TemporaryDirectory() as tmp:
            kwargs = {} if system is None else {"system": system}
            run_dir = args.run_dir or tmp
            trainer = trainer_class(config, run_dir, progress=False, resume=args.resume, **kwargs)
            summary = trainer.train()
            curve = ", ".join(f"{e['mean']:.3f}" for e in summary["evaluations"])
            line = f"{args.probe} {args.system} sigma {args.sigma:g} seed {seed}: {curve}"
            if args.validation_seed is not None:
                best = trainer.best_evaluation()
                validation = ", ".join(
                    f"{e['validation_mean']:.3f}" for e in summary["evaluations"]
                )
                line += f"; validation {validation}; chosen {best['mean']:.3f} at {best['frames']}"
            if args.probe in ("ema", "lstsq-ema"):
                line += f"\n  actor, then EMAs of half-life {args.halflives} updates:"
                for frames, row in trainer.rows.items():
                    cells = " | ".join(" ".join(f"{v:.2f}" for v in row[s]) for s in sorted(row))
                    line += f"\n  {frames}: {cells} (seeds {sorted(row)})"
            if args.probe in ("lstsq", "lstsq-ema", "lstsq-after", "sgd") and system is not None:
                critic = trainer.loss.qvalue_network.module
                params = trainer.loss.qvalue_network_params.get("module")
                greedy = critic_greedy_policy(critic, params, system, 201)
                greedy = evaluate_policy(greedy, system).mean
                line += (
                    f"; critic-greedy {greedy:.3f}; the actor's action at the goal "
                    f"{action_at_goal(trainer.actor, system):+.3f}"
                )
            print(f"{line} ({time.time() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
