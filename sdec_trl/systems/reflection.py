"""A system's reflection symmetry: ``f(R s, G a) = R f(s, a)`` and ``r(R s, G a) = r(s, a)``.

Each built-in system is symmetric under a reflection about its goal (docs/systems.md,
"Reflection symmetry"): pendulum and cart-pole negate every angle, position and velocity and
the force; the pendubot maps ``theta1 -> pi - theta1`` and negates the rest; the drone negates
its horizontal coordinates and its attitude and swaps its two rotors. Where the noise is
invariant too (a diagonal Gaussian is, under sign flips), the transition kernel is, and then
so are the optimal values: ``V*(R s) = V*(s)`` and ``Q*(R s, G a) = Q*(s, a)``, and an optimal
policy can be taken equivariant, ``pi(R s) = G pi(s)``. A learner may build that in
(:class:`~sdec_trl.transforms.SymmetrizedFeatures`,
:class:`~sdec_trl.modules.ReflectionEquivariant`; the SAC option ``symmetry``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = ["Reflection"]


def _signs(value, name: str) -> tuple[float, ...]:
    try:
        signs = tuple(float(v) for v in value)
    except TypeError as err:
        raise ValueError(f"{name} must be a sequence of +1 / -1, got {value!r}.") from err
    if not signs or any(s not in (1.0, -1.0) for s in signs):
        raise ValueError(f"{name} must be a non-empty sequence of +1 / -1, got {value!r}.")
    return signs


class Reflection:
    """An involutive symmetry of a control system: affine on the state, a sign flip on the
    observation, a signed permutation of the action.

    ``R s = state_signs * s + state_offset``, ``obs(R s) = observation_signs * obs(s)`` and
    ``G a = action_signs * a[action_permutation]``, with ``R`` and ``G`` involutions. A
    :class:`~sdec_trl.systems.ControlSystem` given one checks, when it is built, on random
    states and actions, that ``obs(f(R s, G a)) = D obs(f(s, a))``, ``r(R s, G a) = r(s, a)``,
    that failures are mapped to failures, and that ``G`` maps the action box onto itself (a
    sign flip of the state leaves the diagonal Gaussian noise invariant).

    Args:
        state_signs (sequence of float): ``+1`` or ``-1`` per state coordinate.
        observation_signs (sequence of float): ``+1`` or ``-1`` per observation coordinate.
        action_signs (sequence of float): ``+1`` or ``-1`` per action coordinate.
        state_offset (sequence of float, optional): the offset of ``R`` (e.g. ``pi`` for the
            pendubot's ``theta1 -> pi - theta1``). Defaults to zeros.
        action_permutation (sequence of int, optional): ``G``'s permutation of the action
            coordinates (e.g. ``[1, 0]`` for the drone's two rotors); an involution. Defaults
            to the identity.

    Examples:
        >>> import torch
        >>> from sdec_trl.systems import Reflection
        >>> mirror = Reflection(state_signs=[-1, -1], observation_signs=[1, -1, -1],
        ...                     action_signs=[-1])
        >>> mirror.state_map(torch.tensor([0.5, 2.0])).tolist()
        [-0.5, -2.0]
        >>> mirror.action_map(torch.tensor([1.5])).tolist()
        [-1.5]
    """

    def __init__(
        self,
        *,
        state_signs: Sequence[float],
        observation_signs: Sequence[float],
        action_signs: Sequence[float],
        state_offset: Sequence[float] | None = None,
        action_permutation: Sequence[int] | None = None,
    ) -> None:
        self.state_signs = _signs(state_signs, "state_signs")
        self.observation_signs = _signs(observation_signs, "observation_signs")
        self.action_signs = _signs(action_signs, "action_signs")
        n, k = len(self.state_signs), len(self.action_signs)
        offset = (0.0,) * n if state_offset is None else tuple(float(v) for v in state_offset)
        if len(offset) != n or not all(torch.isfinite(torch.tensor(offset))):
            raise ValueError(
                f"state_offset must be {n} finite numbers (one per state coordinate), got "
                f"{state_offset!r}."
            )
        # an involution: R R s = s needs offset_i = 0 where the sign is +1
        if any(s == 1.0 and o != 0.0 for s, o in zip(self.state_signs, offset)):
            raise ValueError(
                f"state_offset must be 0 where state_signs is +1 (R must be an involution), "
                f"got signs {list(self.state_signs)} and offset {list(offset)}."
            )
        self.state_offset = offset
        perm = tuple(range(k)) if action_permutation is None else tuple(action_permutation)
        if sorted(perm) != list(range(k)) or any(not isinstance(p, int) for p in perm):
            raise ValueError(
                f"action_permutation must be a permutation of range({k}) (one index per action "
                f"coordinate), got {action_permutation!r}."
            )
        if any(perm[perm[i]] != i for i in range(k)) or any(
            self.action_signs[i] != self.action_signs[perm[i]] for i in range(k)
        ):
            raise ValueError(
                f"G a = action_signs * a[action_permutation] must be an involution (the "
                f"permutation its own inverse, swapped coordinates with equal signs), got "
                f"{list(perm)} and {list(self.action_signs)}."
            )
        self.action_permutation = perm

    # ------------------------------------------------------------------ the maps
    def state_map(self, state: Tensor) -> Tensor:
        """``R s`` on ``[*B, state_dim]``."""
        signs = state.new_tensor(self.state_signs)
        return torch.addcmul(state.new_tensor(self.state_offset), state, signs)

    def observation_map(self, observation: Tensor) -> Tensor:
        """``D o`` on ``[*B, obs_dim]``."""
        return observation * observation.new_tensor(self.observation_signs)

    def action_map(self, action: Tensor) -> Tensor:
        """``G a`` on ``[*B, action_dim]``."""
        return action[..., list(self.action_permutation)] * action.new_tensor(self.action_signs)

    def permute(self, value: Tensor) -> Tensor:
        """The permutation of ``G`` alone (no signs), e.g. for an actor's per-coordinate
        scales."""
        return value[..., list(self.action_permutation)]

    # ------------------------------------------------------------------ validation
    def check(self, system, samples: int = 256, seed: int = 0) -> None:
        """Raises ``ValueError`` (naming ``reflection``) unless this is a symmetry of
        ``system``: checked on ``samples`` perturbed initial states and random actions of the
        box, in float64 (in float32, with looser tolerances, where the system's functions do
        not run in float64)."""
        sizes = {
            "state_signs": (len(self.state_signs), system.state_dim),
            "observation_signs": (len(self.observation_signs), system.obs_dim),
            "action_signs": (len(self.action_signs), system.action_dim),
        }
        for name, (got, want) in sizes.items():
            if got != want:
                raise ValueError(
                    f"reflection.{name} has {got} entries; system {system.name!r} needs {want}."
                )
        low, high = system.action_low.double(), system.action_high.double()
        g_low, g_high = self.action_map(low), self.action_map(high)
        if not (
            torch.allclose(torch.minimum(g_low, g_high), low)
            and torch.allclose(torch.maximum(g_low, g_high), high)
        ):
            raise ValueError(
                f"reflection: G must map the action box [{low.tolist()}, {high.tolist()}] onto "
                f"itself, but it maps its corners to {g_low.tolist()} and {g_high.tolist()}."
            )
        try:  # float64 where the user's functions allow it, float32 (their probe dtype) else
            self._check_identities(system, samples, seed, torch.float64, 1e-6, 1e-8)
        except (RuntimeError, TypeError):
            self._check_identities(system, samples, seed, torch.float32, 1e-4, 1e-5)

    def _check_identities(self, system, samples, seed, dtype, rtol, atol) -> None:
        gen = torch.Generator().manual_seed(seed)
        low, high = system.action_low.to(dtype), system.action_high.to(dtype)
        s = system.sample_initial_state(samples, gen).to(dtype)
        s = s + 0.5 * torch.randn(s.shape, generator=gen, dtype=dtype)
        a = low + (high - low) * torch.rand(samples, len(low), generator=gen, dtype=dtype)
        rs, ga = self.state_map(s), self.action_map(a)
        checks = (
            ("obs(R s) = D obs(s)", system.observe(rs), self.observation_map(system.observe(s))),
            (
                "obs(f(R s, G a)) = D obs(f(s, a))",
                system.observe(system.dynamics(rs, ga)),
                self.observation_map(system.observe(system.dynamics(s, a))),
            ),
            ("r(R s, G a) = r(s, a)", system.reward(rs, ga), system.reward(s, a)),
        )
        for what, left, right in checks:
            if not torch.allclose(left.to(dtype), right.to(dtype), rtol=rtol, atol=atol):
                worst = float((left - right).abs().max())
                raise ValueError(
                    f"reflection is not a symmetry of system {system.name!r}: {what} fails "
                    f"(largest difference {worst:.3g} on {samples} random states and actions)."
                )
        if system.has_termination:
            nxt = system.dynamics(s, a)
            if not torch.equal(system.is_failure(self.state_map(nxt)), system.is_failure(nxt)):
                raise ValueError(
                    f"reflection is not a symmetry of system {system.name!r}: it maps some "
                    "failed states to states that have not failed (or the reverse)."
                )

    def __repr__(self) -> str:
        return (
            f"Reflection(state_signs={list(self.state_signs)}, state_offset="
            f"{list(self.state_offset)}, observation_signs={list(self.observation_signs)}, "
            f"action_signs={list(self.action_signs)}, action_permutation="
            f"{list(self.action_permutation)})"
        )
