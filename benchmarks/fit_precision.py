"""How precise can the spectral critic's least-squares fit be near a goal? (issue #11 item 4)

Offline, with no learning in the loop: the closed loop of LQR (plus Gaussian exploration noise
``--noise`` on the action) from the task's starts gives ``--frames`` transitions; the targets
are the LQR cost-to-go of the noisy next state, ``z = V(f(s, a) + eps)`` with ``V(x) = -(x -
x*)^T P (x - x*)`` (``P`` the DARE solution about the goal; ``--exact-targets``: ``V(f(s, a))``,
no noise), the value SDEC's features must represent (Q linear in features of ``f(s, a)``,
Lemma 1). The fit is the library's ridge solve (:func:`sdec_trl.losses.centred_ridge_fit`,
what ``critic_fit="lstsq"`` runs) on the critic a training run would build
(``make_config("sac", ...)`` and ``--set`` overrides). On a fresh noise-free LQR closed loop
(every 5th state) the script compares the greedy action of the fitted ``Q = r + gamma psi^T w``
with that of the quadratic ``Q = r + gamma V(f)`` over a grid of actions: an error near zero
means the fit could carry an LQR-precise policy.

``--drop-falls`` keeps only the episodes whose angle error stays below 0.6 rad (the balance
task's LQR with exploration noise loses a few, whose quadratic "values" reach -70 against
-0.7 at most near the goal).

    python benchmarks/fit_precision.py --task balance [--frames 5000] [--ridges 1e-8 1e-6 1e-4 3e-3] [--drop-falls] [--set num_features=2048 bandwidth=0.5]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch

from sdec_trl.baselines.lqr import linear_quadratic_model
from sdec_trl.losses import centred_ridge_fit
from sdec_trl.training.config import parse_assignments
from sdec_trl.training.recipes import make_config
from sdec_trl.training.sac import SACTrainer

sys.path.insert(0, str(Path(__file__).parent))
from lq_precision import double_integrator, pendulum_balance


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=("lq", "balance"), default="balance")
    parser.add_argument("--sigma", type=float, default=None, help="default: 0.5 (lq), 1 (balance)")
    parser.add_argument("--ridges", type=float, nargs="+", default=[1e-8, 1e-6, 1e-4, 3e-3])
    parser.add_argument("--frames", type=int, default=5000)
    parser.add_argument("--noise", type=float, default=0.1, help="exploration noise std")
    parser.add_argument("--drop-falls", action="store_true")
    parser.add_argument("--exact-targets", action="store_true")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--action-cost", type=float, default=None,
        help="the weight of u^2 in the reward (a diagnostic variant; default the task's: 0.5 lq, 0.001 balance)",
    )  # fmt: skip
    parser.add_argument("--set", nargs="*", default=[], help="critic config overrides k=v")
    args = parser.parse_args()
    torch.set_num_threads(1)
    sigma = (0.5 if args.task == "lq" else 1.0) if args.sigma is None else args.sigma
    make_task = double_integrator if args.task == "lq" else pendulum_balance
    options = {} if args.action_cost is None else {"action_cost": args.action_cost}
    system = make_task(sigma, **options)
    model = linear_quadratic_model(system)
    P, K, goal = model.P.float(), model.K.float(), model.target_state.float()
    low, high = system.action_low, system.action_high
    noise_std = torch.as_tensor(system.noise_std)

    def error(s):
        return system.state_error(s, goal).float()

    def lqr(s):
        return torch.clamp(model.target_action.float() - error(s) @ K.T, low, high)

    def value(s):
        e = error(s)
        return -torch.einsum("...i,ij,...j->...", e, P, e)

    extra = parse_assignments(args.set)
    config = make_config(
        "sac", system=system.name, seed=0, total_steps=20_000, threads=1, **extra
    )  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        critic = SACTrainer(config, tmp, system=system, progress=False).loss.qvalue_network.module

    g = torch.Generator().manual_seed(args.seed)
    episodes = max(1, args.frames // system.horizon)
    s, states, actions = system.sample_initial_state(episodes, g), [], []
    for _ in range(system.horizon):
        a = lqr(s) + args.noise * torch.randn(episodes, system.action_dim, generator=g)
        a = torch.clamp(a, low, high)
        states.append(s)
        actions.append(a)
        s = system.dynamics(s, a) + noise_std * torch.randn(s.shape, generator=g)
    S, A = torch.stack(states), torch.stack(actions)  # [T, episodes, .]
    kept = error(S)[..., 0].abs().amax(0) < 0.6
    worst = float(error(S)[..., 0].abs().max())
    if args.drop_falls:
        S, A = S[:, kept], A[:, kept]
    S, A = S.reshape(-1, S.shape[-1]), A.reshape(-1, A.shape[-1])
    nxt = system.dynamics(S, A)
    z = value(nxt if args.exact_targets else nxt + noise_std * torch.randn(nxt.shape, generator=g))
    with torch.no_grad():
        psi = critic.embed(S, A)[0].double()
    centred = psi - psi.mean(0)
    spectrum = torch.linalg.eigvalsh(centred.T @ centred / len(z)).flip(0)
    print(
        f"{system.name}, {psi.shape[1]} features ({config.features}, bandwidth "
        f"{config.bandwidth:g}), {len(z)} frames of {episodes} LQR episodes ({int(kept.sum())} "
        f"without a fall; {'dropped' if args.drop_falls else 'kept'}: largest angle error "
        f"{worst:.2f}); V(f(s, a)) from {float(value(nxt).min()):.3g} to "
        f"{float(value(nxt).max()):.3g}; eigenvalues 1, 2, 3, 5, 9, 17, 33, 65 of the centred "
        f"feature covariance: " + ", ".join(f"{float(spectrum[i]):.1e}" for i in (0, 1, 2, 4, 8, 16, 32, 64))
    )  # fmt: skip

    # evaluation states: a noise-free-action LQR closed loop from other starts
    ge = torch.Generator().manual_seed(args.seed + 1)
    s, held_out = system.sample_initial_state(50, ge), []
    for _ in range(system.horizon):
        held_out.append(s)
        s = system.dynamics(s, lqr(s)) + noise_std * torch.randn(s.shape, generator=ge)
    held_out = torch.cat(held_out)[::5]
    grid = torch.linspace(float(low[0]), float(high[0]), 401)
    sg = held_out.repeat_interleave(len(grid), 0)
    ag = grid.repeat(len(held_out)).unsqueeze(-1)
    with torch.no_grad():
        psi_grid = critic.embed(sg, ag)[0].double()
    reward = system.reward(sg, ag).double()
    gamma = critic.discount
    q_true = (reward + gamma * value(system.dynamics(sg, ag)).double()).reshape(len(held_out), -1)
    best = grid[q_true.argmax(1)]
    scale = float(best.pow(2).mean().sqrt())
    print(f"  the quadratic Q's greedy action on the held-out states: rms {scale:.3f}")
    for ridge in args.ridges:
        w, b = centred_ridge_fit(psi, z, ridge)
        residual = (psi @ w + b - value(nxt).double()).std()
        q_fit = (reward + gamma * (psi_grid @ w + b)).reshape(len(held_out), -1)
        miss = grid[q_fit.argmax(1)] - best
        print(
            f"  ridge {ridge:.0e}: fit residual against V(f) {float(residual):.2e} (std); greedy "
            f"action error rms {float(miss.pow(2).mean().sqrt()):.4f} ({float(miss.pow(2).mean().sqrt()) / scale:.1%}"
            f" of the action's rms), mean {float(miss.mean()):+.4f}"
        )  # fmt: skip


if __name__ == "__main__":
    main()
