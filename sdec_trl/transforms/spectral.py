"""The TorchRL plumbing shared by the spectral feature transforms.

A spectral feature transform maps a (state, action) pair to the spectral dynamics embedding
``phi(s, a) = [psi(f(s, a)), r(s, a)]`` of the paper (Lemma "Bochner linear representation" and
Lemma "Mercer linear representation"; Algorithm 2). Subclasses implement only ``feature_map``,
the truncation ``psi`` on a batch of points ``z = obs(f(s, a))``; this base class wires it into
TorchRL: a standalone call or a replay-buffer transform (``forward``), a ``TransformedEnv`` step
(``_step``), specs, keys and input checks.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from sdec_trl.checks import check_int
from sdec_trl.systems import ControlSystem
from sdec_trl.transforms.kernels import check_alpha, check_bandwidth, check_coordinate_scale

__all__ = ["SpectralFeatures"]


class SpectralFeatures(Transform):
    """Base class of the spectral dynamics embeddings ``phi(s, a) = [psi(f(s, a)), r(s, a)]``.

    ``psi`` is computed on the observation of the noise-free next state, ``z = obs(f(s, a))``
    (angles as cos/sin), with the system's own ``f``, ``r`` and ``obs``. Everything is
    differentiable: gradients flow through ``f`` and ``r`` to the action.

    Where the output goes:

    - standalone or as a replay-buffer transform (``forward``): ``phi`` of the ``state`` and
      ``action`` of the input is written next to them, under ``out_keys[0]``;
    - inside a ``TransformedEnv``: like the reward, ``phi(s_t, a_t)`` of the action taken is
      written to the ``"next"`` tensordict of step ``t`` (the reset tensordict carries zeros,
      there being no action yet). The observation spec declares it.

    Args:
        system (ControlSystem): the system whose dynamics, reward and observation map are used.
        num_features (int): the number ``m`` of features ``psi``.
        bandwidth (float): the kernel bandwidth (the ``sigma`` of the lemmas).
        alpha (float): the factorisation scale, in ``[0, 1)``.
        coordinate_scale (sequence of float, optional): per-coordinate multipliers ``c`` of the
            bandwidth (``obs_dim`` positive numbers): the kernel becomes
            ``exp(-sum_k (x_k - y_k)^2 / (2 bandwidth^2 c_k^2))``, the Gaussian transition
            kernel of a noise with a diagonal covariance (Lemma 1 holds after the change of
            variables ``z -> z / c``). The maths of the truncations then runs on ``z / c``.
            Observations of different physical scales (angles as cos/sin next to velocities
            of 10 rad/s, or positions of 0.1 m) otherwise share one length: a coordinate far
            below the bandwidth is invisible to the features, one far above it is aliased.
            Defaults to ``None`` (all ones).
        seed (int, optional): seed of the random draws; from the global torch generator if
            ``None``.
        in_keys (list of NestedKey, optional): the state and action keys. Defaults to
            ``["state", "action"]``.
        out_keys (list of NestedKey, optional): the output key. Defaults to ``["features"]``.
        append_reward (bool, optional): output ``[psi, r]`` (width ``m + 1``, the paper's
            ``phi``) when True, ``psi`` alone (width ``m``) when False. Defaults to True.
    """

    def __init__(
        self,
        system: ControlSystem,
        num_features: int,
        *,
        bandwidth: float,
        alpha: float,
        coordinate_scale=None,
        seed: int | None = None,
        in_keys=None,
        out_keys=None,
        append_reward: bool = True,
    ) -> None:
        if not isinstance(system, ControlSystem):
            raise ValueError(
                f"system must be a sdec_trl.ControlSystem, got {type(system).__name__}."
            )
        check_int("num_features", num_features)
        in_keys = ["state", "action"] if in_keys is None else list(in_keys)
        out_keys = ["features"] if out_keys is None else list(out_keys)
        if len(in_keys) != 2:
            raise ValueError(f"in_keys must name the state and the action keys, got {in_keys}.")
        if len(out_keys) != 1:
            raise ValueError(f"out_keys must name one output key, got {out_keys}.")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.system = system
        self.num_features = num_features
        self.alpha = check_alpha(alpha)
        self.bandwidth = check_bandwidth(bandwidth)
        self.append_reward = bool(append_reward)
        self.obs_dim = system.obs_dim
        self.register_buffer(
            "coordinate_scale", check_coordinate_scale(coordinate_scale, self.obs_dim)
        )
        if seed is None:  # reproducible under torch.manual_seed
            seed = int(torch.randint(2**62, ()).item())
        self.seed = int(seed)

    def standardize(self, z: torch.Tensor) -> torch.Tensor:
        """``z / c``: the coordinates the kernel maths runs on (``z`` itself without a
        ``coordinate_scale``)."""
        if self.coordinate_scale is None:
            return z
        return z / self.coordinate_scale.to(z.dtype)

    def _generator(self) -> torch.Generator:
        """A fresh CPU generator seeded with ``seed``: the source of every random draw."""
        return torch.Generator().manual_seed(self.seed)

    # ------------------------------------------------------------------ maths
    @property
    def out_features(self) -> int:
        """Width of the output: ``m + 1`` with the reward appended, else ``m``."""
        return self.num_features + int(self.append_reward)

    def feature_map(self, z: torch.Tensor) -> torch.Tensor:
        """The truncation ``psi(z)`` on points ``z`` of shape ``[*B, obs_dim]`` -> ``[*B, m]``."""
        raise NotImplementedError

    def _check_inputs(self, state: torch.Tensor, action: torch.Tensor) -> None:
        sys = self.system
        if state.shape[-1] != sys.state_dim or action.shape[-1] != sys.action_dim:
            raise ValueError(
                f"{type(self).__name__} of system {sys.name!r} expects states of width "
                f"{sys.state_dim} and actions of width {sys.action_dim}, got shapes "
                f"{tuple(state.shape)} and {tuple(action.shape)}."
            )

    def next_point(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``z = obs(f(s, a))``, the point the features see: ``[*B, obs_dim]``."""
        return self.next_state_and_point(state, action)[1]

    def next_state_and_point(
        self, state: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(f(s, a), obs(f(s, a)))``: the noise-free next state and the point the features
        see, the dynamics evaluated once (a critic's value prior reads the state)."""
        self._check_inputs(state, action)
        next_state = self.system.dynamics(state, action)
        return next_state, self.system.observe(next_state)

    def embed(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(psi(obs(f(s, a))), r(s, a))`` with shapes ``[*B, m]`` and ``[*B]``."""
        return self.feature_map(self.next_point(state, action)), self.system.reward(state, action)

    def coverage_box(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The box of ``z`` the features are built for (Nystrom: the landmarks' box), if any."""
        if self.system.observation_low is None:
            return None
        return self.system.observation_low, self.system.observation_high

    @torch.no_grad()
    def coverage(self, state: torch.Tensor, action: torch.Tensor) -> dict[str, float]:
        """Where the points ``z = obs(f(s, a))`` of a batch fall for these features.

        Returns:
            ``outside_box``: the fraction of points outside :meth:`coverage_box` (NaN without
            one); ``z_std_min`` / ``z_std_max``: the smallest and largest per-coordinate
            standard deviation of ``z`` in bandwidths (a coordinate far below one is invisible
            to the kernel, one far above it is aliased); ``feature_rms``: ``|psi| / sqrt(m)``;
            and what :meth:`_point_diagnostics` of the feature kind adds.
        """
        z = self.next_point(state, action).to(torch.float64)
        flat = z.reshape(-1, z.shape[-1])
        box = self.coverage_box()
        outside = float("nan")
        if box is not None:
            low, high = (b.to(flat) for b in box)
            outside = float(((flat < low) | (flat > high)).any(-1).to(torch.float64).mean())
        scaled = self.standardize(flat)
        std = scaled.std(0, unbiased=False) / self.bandwidth if flat.shape[0] > 1 else flat[0] * 0
        psi = self.feature_map(z.to(self._feature_dtype()))
        rms = psi.to(torch.float64).pow(2).mean(-1).sqrt().mean()
        return {
            "outside_box": outside,
            "z_std_min": float(std.min()),
            "z_std_max": float(std.max()),
            "feature_rms": float(rms),
            **self._point_diagnostics(flat),
        }

    def _point_diagnostics(self, z: torch.Tensor) -> dict[str, float]:
        """Diagnostics of a feature kind at the points ``z`` (``[N, obs_dim]``) of
        :meth:`coverage`; none here."""
        return {}

    def phi(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The transform's output for ``(state, action)``: ``[psi, r]`` or ``psi``."""
        psi, reward = self.embed(state, action)
        if not self.append_reward:
            return psi
        return torch.cat([psi, reward.unsqueeze(-1).to(psi.dtype)], -1)

    # ------------------------------------------------------------------ TorchRL plumbing
    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        state_key, action_key = self.in_keys
        out = self.phi(tensordict.get(state_key), tensordict.get(action_key))
        tensordict.set(self.out_keys[0], out)
        return tensordict

    forward = _call

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        state_key, action_key = self.in_keys
        out = self.phi(tensordict.get(state_key), tensordict.get(action_key))
        next_tensordict.set(self.out_keys[0], out)
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        state = tensordict_reset.get(self.in_keys[0])
        zeros = state.new_zeros((*state.shape[:-1], self.out_features))
        tensordict_reset.set(self.out_keys[0], zeros.to(self._feature_dtype()))
        return tensordict_reset

    def _feature_dtype(self) -> torch.dtype:
        for name, buf in self.named_buffers():
            if buf.is_floating_point() and name != "coordinate_scale":  # kept in float64
                return buf.dtype
        return torch.get_default_dtype()

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        state_key = self.in_keys[0]
        if state_key not in observation_spec.keys(True, True):
            raise ValueError(
                f"{type(self).__name__}: the env has no {state_key!r} observation to compute "
                f"features from (observation keys: {list(observation_spec.keys(True, True))})."
            )
        state_spec = observation_spec[state_key]
        if state_spec.shape[-1] != self.system.state_dim:
            raise ValueError(
                f"{type(self).__name__} was built for system {self.system.name!r} with state width "
                f"{self.system.state_dim}, but the env's {state_key!r} has width "
                f"{state_spec.shape[-1]}."
            )
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*state_spec.shape[:-1], self.out_features),
            dtype=self._feature_dtype(),
            device=state_spec.device,
        )
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(system={self.system.name!r}, num_features="
            f"{self.num_features}, bandwidth={self.bandwidth}, alpha={self.alpha}, "
            f"in_keys={self.in_keys}, out_keys={self.out_keys})"
        )
