r"""A deep Koopman operator with control: the lifted linear model of the DKUC baseline.

After Shi and Meng (2022, "Deep Koopman operator with control for nonlinear systems", IEEE
Robotics and Automation Letters), the row "Deep Koopman + MPC (DKUC)" of the paper's Table I.
The observation ``o = obs(s)`` (angles as cos/sin, so the lifting never sees a wrap) is
normalised, ``x = (o - mu) / sd``, and lifted by a learned map ``g_theta`` that keeps the state:

.. math::

    z = \psi(o) = [x,\ g_\theta(x)] \in \mathbb{R}^{n + p}, \qquad
    z' = A z + B a + c, \qquad \hat o = \mu + sd \odot C z, \quad C = [I_n\ 0],

so decoding is a projection. ``c`` is the constant observable (the lifting ``[z, 1]`` written
out): the built-in systems are affine about their goal (the drone's gravity, the pendulum's
upright offset), and without it a least-squares fit of ``A`` and ``B`` would have to spend a
learned coordinate on the constant. The model is data-driven: it never calls the system's
dynamics ``f``, only learns from the transitions in a replay buffer.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from sdec_trl.checks import check_int, check_nonnegative

__all__ = ["KoopmanModel"]

Tensor = torch.Tensor

_ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU, "tanh": nn.Tanh}


class KoopmanModel(nn.Module):
    """The lifted linear model ``z' = A z + B a + c`` with ``z = [x, g_theta(x)]``.

    Args:
        obs_dim (int): width ``n`` of the observation.
        action_dim (int): width of the action.
        lift_dim (int, optional): learned observables ``p`` (``0``: the plain linear model
            ``x' = A x + B a + c``, DMD with control). Defaults to 32.
        hidden (sequence of int, optional): hidden widths of ``g_theta``. Defaults to
            ``(128, 128)``.
        activation (str, optional): ``"elu"``, ``"relu"`` or ``"tanh"``. Defaults to ``"elu"``.

    Examples:
        >>> import torch
        >>> from sdec_trl.modules import KoopmanModel
        >>> model = KoopmanModel(3, 1, lift_dim=8)
        >>> model.lift(torch.zeros(5, 3)).shape
        torch.Size([5, 11])
        >>> model(torch.zeros(5, 3), torch.zeros(5, 1)).shape  # one-step prediction of o'
        torch.Size([5, 3])
        >>> model.predict(torch.zeros(5, 3), torch.zeros(5, 10, 1))[1].shape  # 10 steps ahead
        torch.Size([5, 10, 3])
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        lift_dim: int = 32,
        hidden: Sequence[int] = (128, 128),
        activation: str = "elu",
    ) -> None:
        super().__init__()
        self.obs_dim = check_int("obs_dim", obs_dim)
        self.action_dim = check_int("action_dim", action_dim)
        self.lift_dim = check_int("lift_dim", lift_dim, 0)
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}."
            )
        widths = [int(h) for h in hidden]
        if any(w < 1 for w in widths):
            raise ValueError(f"hidden widths must be integers >= 1, got {tuple(hidden)!r}.")
        layers: list[nn.Module] = []
        if self.lift_dim:
            width = obs_dim
            for h in widths:
                layers += [nn.Linear(width, h), _ACTIVATIONS[activation]()]
                width = h
            layers.append(nn.Linear(width, self.lift_dim))
        self.observables = nn.Sequential(*layers)
        n = self.lifted_dim
        self.A = nn.Parameter(torch.eye(n))
        self.B = nn.Parameter(torch.zeros(n, action_dim))
        self.c = nn.Parameter(torch.zeros(n))
        self.register_buffer("obs_loc", torch.zeros(obs_dim))
        self.register_buffer("obs_scale", torch.ones(obs_dim))

    @property
    def lifted_dim(self) -> int:
        """``n + p``, the width of ``z``."""
        return self.obs_dim + self.lift_dim

    # ------------------------------------------------------------------ maps
    def normalize(self, observation: Tensor) -> Tensor:
        """``x = (o - mu) / sd``."""
        return (observation - self.obs_loc) / self.obs_scale

    def lift(self, observation: Tensor) -> Tensor:
        """``z = [x, g_theta(x)]``, shape ``[*B, n + p]``."""
        if observation.shape[-1] != self.obs_dim:
            raise ValueError(
                f"expected observations of width {self.obs_dim}, got shape "
                f"{tuple(observation.shape)}."
            )
        x = self.normalize(observation.to(self.A.dtype))
        if not self.lift_dim:
            return x
        return torch.cat([x, self.observables(x)], -1)

    def decode(self, z: Tensor) -> Tensor:
        """``o = mu + sd * C z`` (the first ``n`` coordinates of ``z``, un-normalised)."""
        return self.obs_loc + self.obs_scale * z[..., : self.obs_dim]

    def step(self, z: Tensor, action: Tensor) -> Tensor:
        """``z' = A z + B a + c``."""
        return z @ self.A.T + action.to(z.dtype) @ self.B.T + self.c

    def predict(self, observation: Tensor, actions: Tensor) -> tuple[Tensor, Tensor]:
        """Open-loop prediction over ``H`` steps from ``o_0`` under ``a_0, ..., a_{H-1}``.

        Args:
            observation (Tensor): ``o_0``, ``[*B, n]``.
            actions (Tensor): ``[*B, H, action_dim]``.

        Returns:
            ``(z, o)``: the lifted states ``z_1..z_H`` ``[*B, H, n + p]`` and the decoded
            observations ``[*B, H, n]``.
        """
        z = self.lift(observation)
        out = []
        for k in range(actions.shape[-2]):  # H small matrix products; H is the horizon
            z = self.step(z, actions[..., k, :])
            out.append(z)
        zs = torch.stack(out, -2)
        return zs, self.decode(zs)

    def forward(self, observation: Tensor, action: Tensor) -> Tensor:
        """The one-step prediction ``o' = decode(A psi(o) + B a + c)``."""
        return self.decode(self.step(self.lift(observation), action))

    @torch.no_grad()
    def prediction_error(
        self,
        observation: Tensor,
        action: Tensor,
        next_observation: Tensor,
        horizon: int,
        valid: Tensor | None = None,
    ) -> Tensor:
        """The open-loop ``k``-step prediction error on trajectories, ``k = 1..horizon``.

        Every window of ``horizon`` consecutive steps of every trajectory is predicted from
        its first observation under its recorded actions (all windows at once).

        Args:
            observation (Tensor): ``o_t``, ``[N, T, n]``; action (Tensor): ``[N, T, m]``;
                next_observation (Tensor): ``o_{t+1}``, ``[N, T, n]``.
            horizon (int): prediction steps ``<= T``.
            valid (Tensor, optional): ``[N, T]`` bool, steps that belong to the trajectory
                (a window with an invalid step is left out). Defaults to all.

        Returns:
            ``[horizon]``: the root-mean-square error of the normalised observation ``x``
            (every coordinate in units of its spread in the training data) ``k`` steps ahead.
        """
        T = observation.shape[-2]
        check_int("horizon", horizon)
        if horizon > T:
            raise ValueError(f"horizon ({horizon}) exceeds the trajectories' length ({T}).")
        start = observation[:, : T - horizon + 1]  # [N, W, n]
        acts = action.unfold(1, horizon, 1).transpose(-1, -2)  # [N, W, k, m]
        targets = next_observation.unfold(1, horizon, 1).transpose(-1, -2)  # [N, W, k, n]
        _, pred = self.predict(start, acts)
        err = (self.normalize(pred) - self.normalize(targets.to(pred.dtype))).square().mean(-1)
        if valid is None:
            keep = torch.ones(err.shape[:2], dtype=torch.bool, device=err.device)
        else:
            keep = valid.unfold(1, horizon, 1).all(-1)
        if not bool(keep.any()):
            raise ValueError("no window of the trajectories is valid over the whole horizon.")
        return err[keep].mean(0).sqrt()

    # ------------------------------------------------------------------ fitting
    @torch.no_grad()
    def set_normalization(self, observation: Tensor, min_scale: float = 1e-3) -> None:
        """``mu, sd`` from a sample of observations (``sd`` floored at ``min_scale``)."""
        flat = observation.reshape(-1, self.obs_dim).to(self.obs_loc.dtype)
        self.obs_loc.copy_(flat.mean(0))
        self.obs_scale.copy_(flat.std(0).clamp_min(min_scale))

    @torch.no_grad()
    def fit_linear_(
        self, observation: Tensor, action: Tensor, next_observation: Tensor, ridge: float = 1e-6
    ) -> Tensor:
        """``A, B, c`` by ridge least squares with the lifting held fixed (EDMD with control).

        Solves ``min sum_i |A z_i + B a_i + c - z'_i|^2 + n ridge |[A B c]|^2`` with
        ``z = psi(o)``, ``z' = psi(o')``, in float64, and writes the result into the model: the
        one-step optimum of the current lifting, the usual start of the multi-step training.

        Returns:
            the root-mean-square one-step residual in ``z``.
        """
        check_nonnegative("ridge", ridge)
        z = self.lift(observation).reshape(-1, self.lifted_dim).double()
        z_next = self.lift(next_observation).reshape(-1, self.lifted_dim).double()
        a = action.reshape(-1, self.action_dim).double()
        X = torch.cat([z, a, torch.ones_like(z[:, :1])], -1)
        gram = X.T @ X / X.shape[0]
        gram = gram + ridge * torch.eye(gram.shape[0], dtype=gram.dtype, device=gram.device)
        W = torch.linalg.solve(gram, X.T @ z_next / X.shape[0])  # [n+p+m+1, n+p]
        n = self.lifted_dim
        self.A.copy_(W[:n].T)
        self.B.copy_(W[n : n + self.action_dim].T)
        self.c.copy_(W[-1])
        return (X @ W - z_next).square().mean().sqrt()
