"""The tanh-Gaussian actor of SAC (MLP 2x256, log-std in [-5, 2], as in the authors' code; ReLU)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModule, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

from sdec_trl.systems import ControlSystem, Reflection

__all__ = [
    "BoundedLogStd",
    "ReflectionEquivariant",
    "TanhNormalPolicy",
    "make_actor",
    "tanh_normal_parts",
    "tanh_normal_rsample",
]

_ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU, "tanh": nn.Tanh, "silu": nn.SiLU}


class BoundedLogStd(nn.Module):
    """Splits ``[loc, x]`` and maps ``x`` to a scale with ``log_std`` squashed into ``[low, high]``.

    ``log_std = low + (high - low) * (tanh(x) + 1) / 2`` (the SAC convention of the authors' code).

    Args:
        log_std_min (float): lower bound of the log standard deviation.
        log_std_max (float): upper bound of the log standard deviation.
    """

    def __init__(self, log_std_min: float = -5.0, log_std_max: float = 2.0) -> None:
        super().__init__()
        if not log_std_min < log_std_max:
            raise ValueError(
                f"log_std bounds must satisfy min < max, got ({log_std_min}, {log_std_max})."
            )
        self.log_std_min = float(log_std_min)
        self.log_std_max = float(log_std_max)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, raw = x.chunk(2, -1)
        half = 0.5 * (self.log_std_max - self.log_std_min)
        log_std = self.log_std_min + half * (torch.tanh(raw) + 1.0)
        return loc, log_std.exp()


class ReflectionEquivariant(nn.Module):
    """A network ``h: obs -> [loc, raw]`` made equivariant under a system's reflection.

    ``loc(o) = (h_loc(o) + G h_loc(D o)) / 2`` and ``raw(o) = (h_raw(o) + P h_raw(D o)) / 2``
    (``D`` the reflection on the observation, ``G`` its signed permutation of the action, ``P``
    the permutation alone), so the tanh-Gaussian policy on top is equivariant: ``pi(. | R s)``
    is the image under ``G`` of ``pi(. | s)`` (:class:`~sdec_trl.systems.Reflection`; the box's
    centre is fixed by ``G``). Where the reflection fixes the state (the goal), its
    deterministic action is fixed by ``G`` too: for a one-dimensional action whose ``G`` is
    ``-1``, exactly the box's centre, the goal's action of the built-ins. ``h`` is evaluated
    twice per observation.

    Args:
        net (nn.Module): ``obs [*B, obs_dim] -> [*B, 2 action_dim]`` (loc, then raw log-scale).
        reflection (Reflection): the system's reflection.
    """

    def __init__(self, net: nn.Module, reflection: Reflection) -> None:
        super().__init__()
        if not isinstance(reflection, Reflection):
            raise ValueError(
                f"reflection must be a sdec_trl.systems.Reflection, got {type(reflection).__name__}."
            )
        self.net = net
        self.reflection = reflection
        self.register_buffer(
            "signs", torch.tensor(reflection.observation_signs, dtype=torch.float32)
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.net(obs)
        mirrored = self.net(obs * self.signs.to(obs.dtype))
        k = len(self.reflection.action_signs)
        loc = (out[..., :k] + self.reflection.action_map(mirrored[..., :k])) / 2
        raw = (out[..., k:] + self.reflection.permute(mirrored[..., k:])) / 2
        return torch.cat([loc, raw], -1)


def make_actor(
    system: ControlSystem,
    *,
    hidden: Sequence[int] = (256, 256),
    activation: str = "relu",
    log_std_bounds: tuple[float, float] = (-5.0, 2.0),
    observation_key="observation",
    action_key="action",
    device: torch.device | str | None = None,
    equivariant: bool = False,
) -> ProbabilisticActor:
    """The SAC actor: ``obs -> MLP -> (loc, scale) -> TanhNormal`` over the system's action box.

    Its deterministic mode (``ExplorationType.DETERMINISTIC``, used by the evaluation protocol)
    is the squashed mean ``tanh(loc)`` mapped to the box.

    Args:
        system (ControlSystem): gives the observation width and the action box.
        hidden (sequence of int, optional): hidden widths. Defaults to ``(256, 256)``.
        activation (str, optional): ``"relu"`` (default), ``"elu"`` (the authors' choice, slower
            on CPU), ``"tanh"`` or ``"silu"``.
        log_std_bounds (tuple, optional): bounds of the log standard deviation.
        observation_key, action_key (NestedKey, optional): input and output keys.
        device (optional): where the parameters live.
        equivariant (bool, optional): make the policy equivariant under the system's
            reflection (:class:`ReflectionEquivariant` around the MLP; the SAC option
            ``symmetry``). Defaults to False.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_env
        >>> from sdec_trl.modules import make_actor
        >>> env = make_env("pendulum", num_envs=4, seed=0)
        >>> actor = make_actor(env.system)
        >>> td = actor(env.reset())
        >>> td["action"].shape, bool(td["action"].abs().max() <= 2.0)
        (torch.Size([4, 1]), True)
    """
    if activation not in _ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}.")
    if not hidden or any(int(h) < 1 for h in hidden):
        raise ValueError(f"hidden must be a non-empty sequence of positive widths, got {hidden!r}.")
    if equivariant:
        system.require_reflection("equivariant=True")
    mlp = MLP(
        in_features=system.obs_dim,
        out_features=2 * system.action_dim,
        num_cells=list(hidden),
        activation_class=_ACTIVATIONS[activation],
        device=device,
    )
    if equivariant:
        mlp = ReflectionEquivariant(mlp, system.reflection)
        if device is not None:
            mlp = mlp.to(device)
    net = nn.Sequential(mlp, BoundedLogStd(*log_std_bounds))
    module = TensorDictModule(net, in_keys=[observation_key], out_keys=["loc", "scale"])
    low = system.action_low.to(device=device, dtype=torch.float32)
    high = system.action_high.to(device=device, dtype=torch.float32)
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=Bounded(low=low, high=high, shape=(system.action_dim,), device=device),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        return_log_prob=False,
    )


def tanh_normal_rsample(
    loc: torch.Tensor,
    scale: torch.Tensor,
    low: torch.Tensor,
    high: torch.Tensor,
    noise: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reparameterised sample of a tanh-Gaussian on the box ``[low, high]`` and its log-density.

    ``u = loc + scale * noise``, ``a = mid + half * tanh(u)`` with ``mid, half`` the centre and
    half-width of the box, and ``log pi(a) = sum_i [log N(u_i; loc_i, scale_i) - log(1 -
    tanh(u_i)^2) - log half_i]``, with ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2 u))``
    computed stably. It equals TorchRL's ``TanhNormal(loc, scale, low, high)`` (its ``rsample``
    draws ``noise`` from the same stream as ``torch.randn``).
    """
    u = torch.addcmul(loc, scale, noise)
    half = 0.5 * (high - low)
    action = torch.addcmul(0.5 * (high + low), half, torch.tanh(u))
    log_normal = -0.5 * noise.square() - scale.log() - 0.5 * math.log(2.0 * math.pi)
    log_jacobian = 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u)) + half.log()
    return action, (log_normal - log_jacobian).sum(-1)


def tanh_normal_parts(actor: ProbabilisticActor) -> tuple[nn.Module, torch.Tensor, torch.Tensor]:
    """``(net, low, high)`` of a TanhNormal ProbabilisticActor: ``net(obs) -> (loc, scale)``.

    Raises:
        ValueError: if the actor is not a ``(loc, scale) -> TanhNormal`` ProbabilisticActor.
    """
    try:
        head, prob = actor.module[0], actor.module[-1]
        dist_class, kwargs = prob.distribution_class, prob.distribution_kwargs
        net = head.module
    except (AttributeError, IndexError, TypeError) as err:
        raise ValueError("actor must be a ProbabilisticActor over a (loc, scale) module.") from err
    if dist_class is not TanhNormal or list(head.out_keys) != ["loc", "scale"]:
        raise ValueError(
            "actor must output (loc, scale) for a TanhNormal distribution (see make_actor), got "
            f"{getattr(dist_class, '__name__', dist_class)} over {list(head.out_keys)}."
        )
    low = torch.as_tensor(kwargs.get("low", -1.0), dtype=torch.float32)
    high = torch.as_tensor(kwargs.get("high", 1.0), dtype=torch.float32)
    return net, low, high


class TanhNormalPolicy(TensorDictModuleBase):
    """The action rule of a tanh-Gaussian actor, without a distribution object per call.

    A :func:`make_actor` ``ProbabilisticActor`` builds a ``TanhNormal`` (a transformed torch
    distribution with its checks and transforms) on every call, and its ``TensorDictModule``
    layers wrap each output in ``TensorDict.from_any``: on the 8 small environments of a
    collection round that is most of the policy's time (benchmarks/RESULTS.md, "Collection").
    This module reads the observation, runs the actor's own network (the same parameters, so
    every update of the actor reaches it) and writes the action that the actor would write
    under the current exploration type, with the same random draws:

    - ``ExplorationType.RANDOM``: ``a = mid + half * tanh(loc + eps * scale)``, with
      ``eps ~ N(0, I)`` drawn as ``Normal.rsample`` draws it;
    - ``ExplorationType.DETERMINISTIC`` or none set (the actor's default):
      ``a = mid + half * tanh(loc)``;

    with ``mid, half`` the centre and half-width of the action box and ``tanh`` clamped to
    ``1 - 1e-6`` in absolute value, as TorchRL's ``TanhNormal`` does (``safe_tanh``). ``MODE``
    and ``MEAN`` have no closed form for a tanh-Gaussian, and are refused as TorchRL refuses
    them. Like the actor it writes ``loc`` and ``scale`` beside the action, and no
    log-probability (the SAC loss draws its own actions). It does not call
    :func:`tanh_normal_rsample`, the loss's draw with its log-density: to collect exactly what
    the actor collects it follows ``TanhNormal``'s own operations (``loc + eps * scale``, the
    clamp, then the affine map), which round differently from that function's fused ones.

    Args:
        actor (ProbabilisticActor): a ``(loc, scale) -> TanhNormal`` actor (:func:`make_actor`).

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from sdec_trl import make_env
        >>> from sdec_trl.modules import TanhNormalPolicy, make_actor
        >>> env = make_env("pendulum", num_envs=4, seed=0)
        >>> actor = make_actor(env.system)
        >>> policy = TanhNormalPolicy(actor)
        >>> td = env.reset()
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     _ = torch.manual_seed(0); a = policy(td.clone())["action"]
        ...     _ = torch.manual_seed(0); b = actor(td.clone())["action"]
        >>> torch.equal(a, b)
        True
    """

    def __init__(self, actor) -> None:
        super().__init__()
        net, low, high = tanh_normal_parts(actor)
        self.net = net
        self.register_buffer("_mid", (high + low) / 2)
        self.register_buffer("_half", (high - low) / 2)
        self._lim = 1.0 - torch.finfo(torch.float32).resolution
        head = actor.module[0]
        self.in_keys = list(head.in_keys)
        self.out_keys = list(actor.out_keys)  # loc, scale and the action, as the actor writes
        if (
            len(self.in_keys) != 1
            or self.out_keys[:2] != list(head.out_keys)
            or len(self.out_keys) != 3
        ):
            raise ValueError(
                "actor must read one observation key and write (loc, scale, action), got "
                f"in_keys {self.in_keys} and out_keys {self.out_keys}."
            )
        device = next(net.parameters()).device
        self.to(device)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loc, scale = self.net(tensordict.get(self.in_keys[0]))
        kind = interaction_type()
        if kind is InteractionType.RANDOM:
            noise = torch.empty_like(loc).normal_()
            u = loc + noise * scale
        elif kind is None or kind is InteractionType.DETERMINISTIC:
            u = loc
        else:
            raise RuntimeError(
                f"TanhNormalPolicy has no closed form for exploration type {kind.name}; use "
                "ExplorationType.RANDOM or ExplorationType.DETERMINISTIC."
            )
        action = self._mid + self._half * torch.tanh(u).clamp(-self._lim, self._lim)
        loc_key, scale_key, action_key = self.out_keys
        tensordict.set(loc_key, loc)
        tensordict.set(scale_key, scale)
        tensordict.set(action_key, action)
        return tensordict
