"""A probe (issue #11, RESULTS finding 8): SDEC-SAC with its critic head refit by least squares.

Not a method of the library: the SAC trainer with one change, on the LQ problem of
``benchmarks/lq_precision.py``. Every ``--every`` updates the linear head ``(w, b)`` of each
critic is set to the exact ridge least-squares fit, on ``--batch`` replay samples, of the soft
Bellman target of the Polyak target critic,
``(r + gamma (1 - d) (min_j Qbar_j(s', a') - alpha log pi(a' | s')) - c r(s, a)) / gamma``,
instead of Adam steps (the head is left out of the optimiser; the actor, the temperature and
the Polyak average train as usual). It checks whether the linear critic's imprecision near the
goal is the stochastic-gradient fit: it is not (the fit diverges, see RESULTS.md).

    python benchmarks/lq_lstsq_head.py [--steps 20000] [--every 50] [--ridge 1e-5] [--seed 0]
        [--set k=v ...]
"""

import argparse
import tempfile
import time

import torch
from lq_precision import double_integrator

from sdec_trl.modules.actor import tanh_normal_parts, tanh_normal_rsample
from sdec_trl.training import SACTrainer
from sdec_trl.training.config import parse_assignments
from sdec_trl.training.fused_update import FusedUpdate
from sdec_trl.training.recipes import make_config
from sdec_trl.training.sac import _TERMS, _trainable


@torch.no_grad()
def fit_heads(loss, td, ridge: float) -> float:
    """Sets every critic head to the ridge fit of the soft Bellman target; returns the RMS."""
    critic = loss.qvalue_network.module
    in_key = loss.qvalue_network.in_keys[0]
    n = td.batch_size[0]
    x, nx, a = td.get(in_key), td.get(("next", in_key)), td.get("action")
    reward = td.get(("next", "reward")).reshape(n).double()
    alive = (~td.get(("next", "terminated")).reshape(n)).double()
    loc, scale = loss._actor_net(td.get(("next", "observation")))
    na, nlp = tanh_normal_rsample(
        loc, scale, loss.action_low, loss.action_high, torch.randn_like(loc)
    )
    emb, emb_reward = critic.embed(torch.cat([x, nx]), torch.cat([a, na.to(a.dtype)]))
    target_params = loss.target_qvalue_network_params.get("module")
    next_q = critic.head_values(emb[n:], emb_reward[n:], target_params).min(0)[0].double()
    y = reward + loss.value_estimator.gamma * alive * (next_q - float(loss._alpha) * nlp.double())
    t = (y - emb_reward[:n].double()) / critic.discount
    psi = emb[:n].double()
    blocks = psi.reshape(n, critic.heads, -1)  # one block per independent head (or one shared)
    m = blocks.shape[-1]
    penalty = ridge * torch.eye(m + 1, dtype=torch.float64)
    penalty[-1, -1] = 0.0  # the bias is not penalised
    ones = torch.ones(n, 1, dtype=torch.float64)
    params = loss.qvalue_network_params.get("module")
    weight, bias = params.get(("head", "weight")), params.get(("head", "bias"))  # [N, 1, m], [N, 1]
    rms = 0.0
    for k in range(weight.shape[0]):
        X = torch.cat([blocks[:, k % critic.heads], ones], 1)
        sol = torch.linalg.solve(X.T @ X / n + penalty, X.T @ t / n)
        rms = max(rms, float((X @ sol - t).pow(2).mean().sqrt()))
        mult = critic.scale * (params.get("gain")[k].double() if critic.normalize else 1.0)
        weight.data[k, 0] = (sol[:m] / mult).to(weight.dtype)
        bias.data[k, 0] = sol[m].to(bias.dtype)
    return rms


class LeastSquaresHeadTrainer(SACTrainer):
    """SACTrainer whose critic heads are refit by least squares instead of Adam steps."""

    every, batch, ridge = 50, 8192, 1e-5

    def build(self) -> None:
        super().build()
        cfg, loss = self.config, self.loss
        self.optimizer = torch.optim.Adam(
            [
                {"params": _trainable(loss.actor_network_params), "lr": cfg.actor_lr},
                {"params": [loss.log_alpha], "lr": cfg.alpha_lr},
            ]
        )
        self._step = FusedUpdate(
            loss, self.optimizer, _TERMS[:3], _TERMS,
            target_updater=self.target_updater, compile=cfg.compile,
        )  # fmt: skip
        self.residuals: list[tuple[int, float]] = []

    def _update(self, batch):
        if self.num_updates % self.every == 0:
            rms = fit_heads(self.loss, self.replay_buffer.sample(self.batch), self.ridge)
            if self.num_updates % 1000 == 0:
                self.residuals.append((self.num_updates, rms))
        return super()._update(batch)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--every", type=int, default=50)
    parser.add_argument("--batch", type=int, default=8192)
    parser.add_argument("--ridge", type=float, default=1e-5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sigma", type=float, default=0.5)
    parser.add_argument("--set", nargs="*", default=[], help="config overrides k=v")
    args = parser.parse_args()
    extra = parse_assignments(args.set)
    torch.set_num_threads(1)
    system = double_integrator(args.sigma)
    config = make_config(
        "sac", system=system.name, seed=args.seed, total_steps=args.steps,
        eval_every=args.steps // 4, threads=1, **extra,
    )  # fmt: skip
    LeastSquaresHeadTrainer.every, LeastSquaresHeadTrainer.batch = args.every, args.batch
    LeastSquaresHeadTrainer.ridge = args.ridge
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        trainer = LeastSquaresHeadTrainer(config, tmp, system=system, progress=False)
        summary = trainer.train()
        net, low, high = tanh_normal_parts(trainer.actor)
        with torch.no_grad():
            loc, _ = net(system.observe(torch.zeros(1, 2)))
            at_goal = float(((high + low) / 2 + (high - low) / 2 * torch.tanh(loc)).flatten()[0])
    curve = ", ".join(f"{e['mean']:.3f}" for e in summary["evaluations"])
    residuals = ", ".join(f"{u}: {r:.3g}" for u, r in trainer.residuals)
    print(
        f"least-squares head every {args.every} updates, ridge {args.ridge:g}, seed {args.seed}: "
        f"evaluations {curve}; action at the goal {at_goal:+.4f} (LQR: 0); fit RMS by update "
        f"{residuals}; {time.time() - t0:.0f} s"
    )


if __name__ == "__main__":
    main()
