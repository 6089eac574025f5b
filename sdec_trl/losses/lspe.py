r"""Least-squares policy evaluation (LSPE) on spectral features: Algorithm 1, lines 5-9.

Given samples ``(phi_i, r_i, phi'_i)`` with ``phi_i = phi(s_i, a_i)`` and
``phi'_i = phi(s'_i, a'_i)``, ``a'_i ~ pi(s'_i)``, the paper's eq. ``projected_least_square``
iterates, from ``w_0 = 0``,

.. math::

    w_{t+1} = \arg\min_w \sum_i \big(\phi_i^\top w - r_i - \gamma (1 - d_i)\, \phi_i'^\top w_t\big)^2
              + n \lambda \|w\|^2,

(``d_i`` the ``terminated`` flag; the ridge ``lambda`` keeps the normal equations solvable when
the features are degenerate). Each step is the same linear system with a new right-hand side,
``(G + lambda I) w_{t+1} = (Phi^T r + gamma Phi^T D Phi' w_t) / n`` with ``G = Phi^T Phi / n``:
one float64 Cholesky factorisation and one ``m x m`` cross matrix serve all ``T`` iterations. The smallest eigenvalue of
``G`` is the empirical ``Upsilon_1`` of the paper's Assumption 3; its condition number tells
when the features are nearly degenerate.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from sdec_trl.checks import check_int, check_nonnegative, check_real

__all__ = ["LSPELoss", "LSPESolution"]


@dataclass
class LSPESolution:
    """The result of :meth:`LSPELoss.solve`.

    Attributes:
        weight: ``w_T``, shape ``[*H, m]`` (float64).
        iterates: ``T`` (the number of fixed-point iterations run).
        fixed_point_residual: ``|w_T - w_{T-1}| / max(|w_T|, 1e-12)`` per head.
        bellman_residual: root-mean-square of ``phi^T w_T - r - gamma (1 - d) phi'^T w_T``.
        regression_residual: root-mean-square of the last regression's residual.
        min_eigenvalue: smallest eigenvalue of ``G = Phi^T Phi / n`` (Assumption 3's
            ``Upsilon_1``).
        condition_number: ``lambda_max(G) / lambda_min(G)`` (inf when singular).
    """

    weight: torch.Tensor
    iterates: int
    fixed_point_residual: torch.Tensor
    bellman_residual: torch.Tensor
    regression_residual: torch.Tensor
    min_eigenvalue: torch.Tensor
    condition_number: torch.Tensor

    def as_dict(self) -> dict[str, float]:
        """Scalar diagnostics (the worst head) for logging."""
        return {
            "lspe/fixed_point_residual": float(self.fixed_point_residual.max()),
            "lspe/bellman_residual": float(self.bellman_residual.max()),
            "lspe/regression_residual": float(self.regression_residual.max()),
            "lspe/min_eigenvalue": float(self.min_eigenvalue.min()),
            "lspe/condition_number": float(self.condition_number.max()),
        }


class LSPELoss(LossModule):
    """Least-squares policy evaluation of Algorithm 1 as a TorchRL ``LossModule``.

    Two ways to use it, on the same samples:

    - :meth:`forward` returns the projected least-squares loss
      ``mean_i (phi_i^T w - r_i - gamma (1 - d_i) phi'^T_i w_t)^2 + lambda |w|^2`` of the
      trainable ``weight`` ``w`` against the frozen ``target_weight`` ``w_t`` (call
      :meth:`update_target` to advance ``t``), for gradient-based training;
    - :meth:`solve` runs ``T`` exact fixed-point iterations in float64 (one Cholesky
      factorisation) and reports the residuals and the conditioning.

    The data may carry leading "head" dimensions (``batch_size = [*H, n]``): each head is an
    independent regression, solved in one batched factorisation.

    Args:
        num_features (int): width ``m`` of ``phi`` (``[psi, r]``: ``num_features + 1`` of the
            feature transform).

    Keyword Args:
        gamma (float, optional): the discount. Defaults to 0.99.
        ridge (float, optional): ``lambda >= 0`` added to ``Phi^T Phi / n``. Defaults to 1e-6.
        num_iterations (int, optional): ``T``, the fixed-point iterations of :meth:`solve`.
            Defaults to 50.
        num_heads (tuple of int, optional): leading shape ``H`` of ``weight``. Defaults to ``()``.
        warn_ill_conditioned (bool, optional): warn from :meth:`solve` when the condition number
            of ``Phi^T Phi / n`` exceeds 1e12 (the solution then leans on the ridge). Trainers
            that log the conditioning turn it off. Defaults to True.

    Keys (:meth:`set_keys`): ``features`` (``phi(s, a)``, default ``"features"``),
    ``next_features`` (``phi(s', a')``, default ``("next", "features")``), ``reward``
    (default ``("next", "reward")``), ``terminated`` (default ``("next", "terminated")``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from sdec_trl.losses import LSPELoss
        >>> n, m = 1000, 3
        >>> phi = torch.randn(n, m, dtype=torch.float64)
        >>> true_w = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
        >>> next_phi = 0.5 * phi  # then Q = phi^T w solves r = phi^T w - 0.9 * next_phi^T w
        >>> reward = (phi @ true_w - 0.9 * next_phi @ true_w)[:, None]
        >>> td = TensorDict({"features": phi, ("next", "features"): next_phi,
        ...                  ("next", "reward"): reward,
        ...                  ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, [n])
        >>> lspe = LSPELoss(m, gamma=0.9, ridge=0.0, num_iterations=200)
        >>> sol = lspe.solve(td)
        >>> torch.allclose(sol.weight, true_w)
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys of :class:`LSPELoss` (see :meth:`set_keys`)."""

        features: NestedKey = "features"
        next_features: NestedKey = ("next", "features")
        reward: NestedKey = ("next", "reward")
        terminated: NestedKey = ("next", "terminated")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        num_features: int,
        *,
        gamma: float = 0.99,
        ridge: float = 1e-6,
        num_iterations: int = 50,
        num_heads: tuple[int, ...] = (),
        warn_ill_conditioned: bool = True,
    ) -> None:
        super().__init__()
        self.num_features = check_int("num_features", num_features)
        self.gamma = check_real("gamma", gamma, low=0.0, high=1.0, high_open=True)
        self.ridge = check_nonnegative("ridge", ridge)
        self.num_iterations = check_int("num_iterations", num_iterations)
        self.warn_ill_conditioned = bool(warn_ill_conditioned)
        shape = (*tuple(num_heads), num_features)
        self.weight = nn.Parameter(torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("target_weight", torch.zeros(shape, dtype=torch.float64))

    def _forward_value_estimator_keys(self, **kwargs) -> None:  # no value estimator
        pass

    # ------------------------------------------------------------------ data
    def _data(self, tensordict: TensorDictBase):
        keys = self.tensor_keys
        phi = tensordict.get(keys.features)
        next_phi = tensordict.get(keys.next_features)
        reward = tensordict.get(keys.reward)
        terminated = tensordict.get(keys.terminated, None)
        if phi.shape[-1] != self.num_features or next_phi.shape != phi.shape:
            raise ValueError(
                f"LSPELoss expects features and next features of width {self.num_features} and "
                f"equal shapes, got {tuple(phi.shape)} and {tuple(next_phi.shape)}."
            )
        reward = reward.reshape(phi.shape[:-1])
        if terminated is None:
            cont = torch.ones_like(reward, dtype=torch.float64)
        else:
            cont = (~terminated.reshape(phi.shape[:-1])).to(torch.float64)
        as64 = {"dtype": torch.float64}
        return phi.to(**as64), next_phi.to(**as64), reward.to(**as64), cont

    # ------------------------------------------------------------------ gradient-based
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The projected least-squares loss of ``weight`` against ``target_weight``."""
        phi, next_phi, reward, cont = self._data(tensordict)
        target = reward + self.gamma * cont * (next_phi * self.target_weight.unsqueeze(-2)).sum(-1)
        pred = (phi * self.weight.unsqueeze(-2)).sum(-1)
        loss = (pred - target.detach()).square().mean(-1)
        if self.ridge:
            loss = loss + self.ridge * self.weight.square().sum(-1)
        return TensorDict({"loss_lspe": loss.sum()}, batch_size=[])

    @torch.no_grad()
    def update_target(self) -> None:
        """``w_t <- w``: the next outer iteration of the projected least squares."""
        self.target_weight.copy_(self.weight)

    # ------------------------------------------------------------------ exact solve
    @torch.no_grad()
    def solve(
        self,
        tensordict: TensorDictBase,
        *,
        num_iterations: int | None = None,
        initial: torch.Tensor | None = None,
        write: bool = True,
    ) -> LSPESolution:
        """``T`` fixed-point iterations of eq. ``projected_least_square`` in float64.

        Args:
            tensordict: the samples (``batch_size = [*H, n]``).
            num_iterations: ``T`` (default: the module's).
            initial: ``w_0`` (default: zeros, as in Algorithm 1).
            write: copy ``w_T`` into ``weight`` and ``target_weight``.

        Returns:
            An :class:`LSPESolution`.
        """
        iterations = (
            self.num_iterations
            if num_iterations is None
            else check_int("num_iterations", num_iterations)
        )
        phi, next_phi, reward, cont = self._data(tensordict)
        n = phi.shape[-2]
        gram = phi.transpose(-1, -2) @ phi / n
        eye = torch.eye(self.num_features, dtype=torch.float64, device=phi.device)
        eig = torch.linalg.eigvalsh(gram)
        lam_min, lam_max = eig[..., 0], eig[..., -1]
        cond = torch.where(
            lam_min > 0, lam_max / lam_min.clamp_min(1e-300), torch.full_like(lam_min, math.inf)
        )
        chol, info = torch.linalg.cholesky_ex(gram + self.ridge * eye)
        if bool((info != 0).any()):
            raise ValueError(
                "LSPELoss.solve: Phi^T Phi / n + ridge I is not positive definite "
                f"(smallest eigenvalue {float(lam_min.min()):.3g}, ridge {self.ridge:g}): the "
                "features are degenerate on these samples (the paper's Assumption 3); increase "
                "the ridge or use fewer / better-spread features."
            )
        if self.warn_ill_conditioned and float(cond.max()) > 1e12:
            warnings.warn(
                f"LSPELoss.solve: the feature Gram matrix is ill-conditioned (condition number "
                f"{float(cond.max()):.3g}); the solution leans on the ridge ({self.ridge:g}).",
                UserWarning,
                stacklevel=2,
            )
        phi_t = phi.transpose(-1, -2)
        b_reward = (phi_t @ reward.unsqueeze(-1)).squeeze(-1) / n
        discounted_next = self.gamma * cont.unsqueeze(-1) * next_phi  # [*H, n, m]
        cross = phi_t @ discounted_next / n  # gamma Phi^T D Phi' / n: each iteration is O(m^2)
        shape = (*phi.shape[:-2], self.num_features)
        if initial is None:
            w = torch.zeros(shape, dtype=torch.float64, device=phi.device)
        else:
            w = initial.to(device=phi.device, dtype=torch.float64).expand(shape).clone()
        prev = w
        for _ in range(iterations):
            rhs = b_reward + (cross @ w.unsqueeze(-1)).squeeze(-1)
            prev, w = w, torch.cholesky_solve(rhs.unsqueeze(-1), chol).squeeze(-1)
        target_last = reward + (discounted_next @ prev.unsqueeze(-1)).squeeze(-1)
        regression = (phi @ w.unsqueeze(-1)).squeeze(-1) - target_last
        bellman = (
            (phi @ w.unsqueeze(-1)).squeeze(-1)
            - reward
            - (discounted_next @ w.unsqueeze(-1)).squeeze(-1)
        )
        solution = LSPESolution(
            weight=w,
            iterates=iterations,
            fixed_point_residual=(w - prev).norm(dim=-1) / w.norm(dim=-1).clamp_min(1e-12),
            bellman_residual=bellman.square().mean(-1).sqrt(),
            regression_residual=regression.square().mean(-1).sqrt(),
            min_eigenvalue=lam_min,
            condition_number=cond,
        )
        if write:
            if self.weight.shape != w.shape:
                raise ValueError(
                    f"the data's heads {tuple(w.shape[:-1])} differ from the module's "
                    f"{tuple(self.weight.shape[:-1])}; pass write=False or build with num_heads."
                )
            self.weight.copy_(w)
            self.target_weight.copy_(w)
        return solution
