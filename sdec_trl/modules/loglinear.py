r"""The log-linear policy of Algorithm 1: ``pi_theta(a | s) ~ exp(phi(s, a)^T theta)``.

Over a finite set of candidate actions (a grid over the action box, or given), the policy is a
categorical distribution whose logits are the spectral features of each candidate,
``logits_k(s) = phi(s, a_k)^T theta`` with ``phi = [psi(f(s, a)), r(s, a)]``. With
``theta = 0`` it is uniform (Algorithm 1's ``pi_0``); the natural policy gradient of eq.
``natural_pg`` moves ``theta`` by ``eta * w`` (:class:`~sdec_trl.losses.NaturalPolicyGradient`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torch.distributions import Categorical
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor

from sdec_trl.systems import ControlSystem
from sdec_trl.transforms import SpectralFeatures

__all__ = ["GridCategorical", "LogLinearPolicy", "action_grid", "make_loglinear_actor"]


#: the largest block of candidate features ``[rows, K, m]`` that :class:`LogLinearPolicy` forms
#: at once (64 MiB in float32)
CHUNK_ELEMENTS = 2**24


def action_grid(system: ControlSystem, resolution: int | Sequence[int]) -> torch.Tensor:
    """The Cartesian grid of candidate actions over the system's box, ``[K, action_dim]``.

    Args:
        system: gives the action box.
        resolution: points per action dimension (an int for all, or one per dimension; >= 2).
    """
    res = [resolution] * system.action_dim if isinstance(resolution, int) else list(resolution)
    if len(res) != system.action_dim or any(
        isinstance(r, bool) or not isinstance(r, int) or r < 2 for r in res
    ):
        raise ValueError(
            f"resolution must be an integer >= 2 or {system.action_dim} such integers (one per "
            f"action dimension), got {resolution!r}."
        )
    axes = [
        torch.linspace(float(lo), float(hi), r)
        for lo, hi, r in zip(system.action_low, system.action_high, res)
    ]
    return torch.cartesian_prod(*axes).reshape(-1, system.action_dim)


class GridCategorical(Categorical):
    """A categorical distribution over candidate action *values*.

    ``sample()`` returns ``candidates[k]`` with ``k ~ Categorical(logits)``; ``log_prob(a)``
    looks the index of ``a`` up among the candidates (nearest candidate); ``mode`` and
    ``deterministic_sample`` are the most probable candidate (the argmax used for evaluation).

    Args:
        logits: ``[*B, K]`` unnormalised log-probabilities.
        candidates: ``[K, action_dim]`` action values.
    """

    def __init__(self, logits: torch.Tensor, candidates: torch.Tensor, validate_args=None) -> None:
        super().__init__(logits=logits, validate_args=validate_args)
        self.candidates = candidates.to(logits.device)

    def _index(self, value: torch.Tensor) -> torch.Tensor:
        return (
            torch.cdist(value.reshape(-1, value.shape[-1]), self.candidates.to(value.dtype))
            .argmin(-1)
            .reshape(value.shape[:-1])
        )

    def sample(self, sample_shape=()) -> torch.Tensor:
        return self.candidates[super().sample(torch.Size(sample_shape))]

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        return super().log_prob(self._index(value))

    @property
    def mode(self) -> torch.Tensor:
        return self.candidates[self.logits.argmax(-1)]

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self.mode


class LogLinearPolicy(nn.Module):
    """Logits ``phi(s, a_k)^T theta`` of the log-linear policy over candidate actions.

    ``theta`` is a buffer (the natural policy gradient sets it; autograd does not train it).

    Args:
        features (SpectralFeatures): the embedding ``phi`` (with the reward appended, the
            paper's ``phi = [psi, r]``, or without).
        candidates (Tensor): ``[K, action_dim]`` candidate actions.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_system
        >>> from sdec_trl.modules import LogLinearPolicy, action_grid
        >>> from sdec_trl.transforms import RandomFourierFeatures
        >>> system = make_system("pendulum")
        >>> policy = LogLinearPolicy(RandomFourierFeatures(system, 64, seed=0), action_grid(system, 11))
        >>> policy(torch.zeros(5, 2)).shape  # logits over the 11 candidates
        torch.Size([5, 11])
        >>> bool((policy.probabilities(torch.zeros(5, 2)) == 1 / 11).all())  # theta = 0: uniform
        True
    """

    def __init__(self, features: SpectralFeatures, candidates: torch.Tensor) -> None:
        super().__init__()
        if not isinstance(features, SpectralFeatures):
            raise ValueError(
                f"features must be a SpectralFeatures transform, got {type(features).__name__}."
            )
        candidates = torch.as_tensor(candidates, dtype=torch.float32)
        system = features.system
        if (
            candidates.dim() != 2
            or candidates.shape[1] != system.action_dim
            or candidates.shape[0] < 2
        ):
            raise ValueError(
                f"candidates must have shape (K >= 2, action_dim = {system.action_dim}), got "
                f"{tuple(candidates.shape)}."
            )
        if bool(
            (candidates < system.action_low.float() - 1e-6).any()
            | (candidates > system.action_high.float() + 1e-6).any()
        ):
            raise ValueError("candidates must lie in the system's action box.")
        self.features = features
        self.register_buffer("candidates", candidates)
        self.register_buffer("theta", torch.zeros(features.out_features, dtype=torch.float64))

    @property
    def num_candidates(self) -> int:
        return self.candidates.shape[0]

    def candidate_features(self, state: torch.Tensor) -> torch.Tensor:
        """``phi(s, a_k)`` for every candidate: ``[*B, K, m]``."""
        k = self.num_candidates
        states = state.unsqueeze(-2).expand(*state.shape[:-1], k, state.shape[-1])
        actions = self.candidates.to(state.dtype).expand(
            *state.shape[:-1], k, self.candidates.shape[-1]
        )
        return self.features.phi(states, actions)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """The logits ``theta^T phi(s, a_k)``, ``[*B, K]``.

        The ``[n, K, m]`` candidate features are evaluated in blocks of at most
        :data:`CHUNK_ELEMENTS` elements (a 2-D action grid of 21 x 21 candidates with 512
        features is 18 GB for 20,000 states at once).
        """
        batch = state.shape[:-1]
        flat = state.reshape(-1, state.shape[-1])
        rows = max(1, CHUNK_ELEMENTS // (self.num_candidates * self.theta.numel()))
        logits = [
            (self.candidate_features(chunk).to(torch.float64) @ self.theta).to(state.dtype)
            for chunk in flat.split(rows)
        ]
        if not logits:  # an empty batch
            return state.new_zeros(*batch, self.num_candidates)
        return torch.cat(logits).reshape(*batch, self.num_candidates)

    def probabilities(self, state: torch.Tensor) -> torch.Tensor:
        """``pi_theta(a_k | s)``, ``[*B, K]``."""
        return torch.softmax(self(state).to(torch.float64), -1).to(state.dtype)


def make_loglinear_actor(
    features: SpectralFeatures,
    candidates: torch.Tensor,
    *,
    state_key="state",
    action_key="action",
) -> ProbabilisticActor:
    """The log-linear policy as a TorchRL ``ProbabilisticActor`` writing action values.

    ``ExplorationType.RANDOM`` samples ``a ~ pi_theta(. | s)``; ``DETERMINISTIC`` (the
    evaluation protocol) takes the most probable candidate.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_env
        >>> from sdec_trl.modules import action_grid, make_loglinear_actor
        >>> from sdec_trl.transforms import RandomFourierFeatures
        >>> env = make_env("pendulum", num_envs=3, seed=0)
        >>> actor = make_loglinear_actor(RandomFourierFeatures(env.system, 32, seed=0),
        ...                              action_grid(env.system, 5))
        >>> actor(env.reset())["action"].shape
        torch.Size([3, 1])
    """
    policy = LogLinearPolicy(features, candidates)
    system = features.system
    return ProbabilisticActor(
        TensorDictModule(policy, in_keys=[state_key], out_keys=["logits"]),
        in_keys=["logits"],
        out_keys=[action_key],
        spec=Bounded(
            low=system.action_low.float(),
            high=system.action_high.float(),
            shape=(system.action_dim,),
        ),
        distribution_class=GridCategorical,
        distribution_kwargs={"candidates": policy.candidates},
        return_log_prob=False,
    )
