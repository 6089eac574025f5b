"""Training-time probes of the drone's random-feature recipe (finding 19 of benchmarks/RESULTS.md).

Each probe trains the drone's SDEC-SAC recipe (``sdec-trl train --system quadrotor2d
--features rff``: 512 random features, batch 256, termination in the "near" region priced at
-300, training cost 300) with one change, on seeds of our own, evaluating every 2,500 steps on
the starts of ``--eval-seed`` (7) and choosing on those of ``--validation-seed`` (8), as the
screening runs of finding 18 did, so the rows compare with them to the digit where the change
has not acted yet (finding 19's learning-rate probe is the library's ``--lr-decay`` now):

- ``--anneal-to C``: the training cost ``c`` falls geometrically from 300 to ``C`` over the
  second half of the budget (``--anneal-start``), with every replay sample's reward recomputed
  from its ``(state, action)`` at the current ``c`` (failed steps keep the failure reward), so
  the buffer never mixes two costs;
- ``--action-only W``: the training cost's action part ``W |a - a*|^2`` (the recipe's is 0.3),
  its state part at the library LQR's own weights (``c = 1``) instead of 300 times them;
- ``--feature-seed F``: the random features of seed ``F`` (a run draws them from ``seed + 1``,
  so ``F - 1``'s run's), the rest of the run (initialisation, collection, noise) from its own
  seed: which of the two sticks a seed (finding 51).

    python benchmarks/drone_probes.py --anneal-to 30 --seeds 1 2
    python benchmarks/drone_probes.py --action-only 0.3 --seeds 1 2
    python benchmarks/drone_probes.py --feature-seed 9 --sigma 0 --seeds 7 --steps 40000

Prints, per seed, the evaluation returns (evaluation starts / validation starts) and the
checkpoint the validation starts choose. One process per seed would be faster; this runs them
one after the other on one thread each (run two commands side by side on two cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import tempfile

import torch

import sdec_trl.systems.quadrotor2d as q
import sdec_trl.training.sac as sac
from sdec_trl.training.recipes import make_config
from sdec_trl.training.sac import SACTrainer

RECIPE_COST = 300.0


def _reward(state, action, state_c: float, action_w: float):
    """The drone's reward minus ``state_c`` times the LQR's state weights and ``action_w |a - a*|^2``.

    Written term by term as :func:`quadrotor2d.regularising_cost` is, not as a difference of it:
    the training runs amplify a last-bit difference in the reward, and this order repeats the
    runs of finding 19.
    """
    error = state - state.new_tensor(q.HOVER_STATE)
    error = torch.cat([error[..., :4], q.wrap_angle(error[..., 4:5]), error[..., 5:]], -1)
    cost = state_c * (error * error * state.new_tensor(q.REGULARISING_STATE_COST)).sum(-1)
    cost = cost + action_w * ((action - q.HOVER_ACTION) ** 2).sum(-1)
    return q.reward(state, action) - cost


class ProbeTrainer(SACTrainer):
    """The SAC trainer with the probe's change (cost annealing, cost split, feature draw)."""

    anneal_to: float | None = None
    anneal_start: float = 0.5
    action_only: float | None = None
    feature_seed: int | None = None

    def build(self) -> None:
        if self.action_only is not None:
            # the training system's reward: the split cost (the evaluation system is untouched)
            self.train_system._reward = functools.partial(
                _reward, state_c=1.0, action_w=self.action_only
            )
        if self.feature_seed is None:
            super().build()
        else:
            # the features as a run of seed feature_seed - 1 draws them (make_features: seed + 1)
            make_features = sac.make_features
            sac.make_features = lambda config, *args, **kwargs: make_features(
                dataclasses.replace(config, seed=self.feature_seed - 1), *args, **kwargs
            )
            try:
                super().build()
            finally:
                sac.make_features = make_features
        if self.anneal_to is not None:
            sample = self.replay_buffer.sample

            def relabelled(*args, **kwargs):
                td = sample(*args, **kwargs)
                c = self.current_cost()
                s, a = td.get("state"), self.train_system.clip_action(td.get("action"))
                r = q._costed_reward(s, a, c=c)  # the training reward of the system at this c
                old = td.get(("next", "reward"))
                failed = td.get(("next", "terminated")).reshape(old.shape)
                td.set(("next", "reward"), torch.where(failed, old, r.reshape(old.shape)))
                return td

            self.replay_buffer.sample = relabelled

    def current_cost(self) -> float:
        frac = (self.frames / self.config.total_steps - self.anneal_start) / (1 - self.anneal_start)
        return RECIPE_COST * (self.anneal_to / RECIPE_COST) ** min(1.0, max(0.0, frac))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    change = parser.add_mutually_exclusive_group(required=True)
    change.add_argument("--anneal-to", type=float)
    change.add_argument("--action-only", type=float)
    change.add_argument("--feature-seed", type=int)
    parser.add_argument("--anneal-start", type=float, default=0.5)
    parser.add_argument("--sigma", type=float, default=1.0)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--eval-seed", type=int, default=7)
    parser.add_argument("--validation-seed", type=int, default=8)
    parser.add_argument(
        "--out", default=None, help="parent folder of the run folders (a temporary one)"
    )
    args = parser.parse_args()
    trainer = type(
        "Probe",
        (ProbeTrainer,),
        {
            "anneal_to": args.anneal_to,
            "anneal_start": args.anneal_start,
            "action_only": args.action_only,
            "feature_seed": args.feature_seed,
        },
    )
    out = args.out or tempfile.mkdtemp(prefix="drone_probes_")
    for seed in args.seeds:
        config = make_config(
            "sac",
            system="quadrotor2d",
            sigma=args.sigma,
            features="rff",
            total_steps=args.steps,
            eval_every=2500,
            seed=seed,
            eval_seed=args.eval_seed,
            validation_seed=args.validation_seed,
            threads=1,
            restarts=1,  # a probe studies one run (the recipe's restarts: finding 52)
        )
        run = trainer(config, f"{out}/seed{seed}", progress=False, overwrite=True)
        run.train()
        rows = ", ".join(f"{e['mean']:.2f} / {e['validation_mean']:.2f}" for e in run.evaluations)
        best = run.best_evaluation()
        print(
            f"seed {seed}: {rows}; chosen {best['mean']:.2f} ({best['frames']} frames)", flush=True
        )


if __name__ == "__main__":
    main()
