r"""One gradient step as one function: losses, gradients, Adam, Polyak averaging.

An implementation detail of the SAC trainer (:mod:`sdec_trl.training.sac`, whose
``SACTrainer._update`` states the path of one update). The textbook TorchRL update is four
calls::

    out = loss(batch)
    optimizer.zero_grad(); (out["loss_actor"] + ...).backward(); optimizer.step()
    target_updater.step()

:class:`FusedUpdate` performs the same step as one function (:meth:`FusedUpdate._step`):
``torch.autograd.grad`` of the summed losses, Adam's update written out on the optimizer's own
state tensors (:func:`_adam`), and ``target <- target + tau (source - target)`` on the loss
module's target parameters. Under ``torch.compile`` (with dynamo's ``trace_autograd_ops``)
that is a single graph, forward, backward and both updates, which inductor fuses; what that
gains is measured by ``benchmarks/sac_throughput.py`` (benchmarks/RESULTS.md).

The arithmetic is Adam's (Kingma and Ba 2015) exactly as :class:`torch.optim.Adam` states it
(``amsgrad=False``, no weight decay), with the optimizer's hyper-parameters read at each call
and its ``state`` (``step``, ``exp_avg``, ``exp_avg_sq``) updated in place, so
``optimizer.state_dict()`` checkpoints and resumes as usual and ``optimizer.step()`` can take
over at any point. The gradients are not written to ``.grad``.
"""

from __future__ import annotations

import types
import warnings
from collections.abc import Callable, Mapping, Sequence

import torch
from torchrl.objectives import LossModule, SoftUpdate

__all__ = ["FusedUpdate"]


def _own_code(method):
    """``method`` bound to a copy of its code object: a compilation cache of its own.

    torch._dynamo keeps compiled graphs per code object. Every FusedUpdate's ``_step`` has
    the same one, so each new instance (a new run in the same process: a sweep, a benchmark
    worker's next trial) was a recompilation of that code, and after dynamo's recompile limit
    (8) every later instance silently ran eagerly (a drone trial at 6 updates/s instead of 34).
    With a code object per instance, each compiles once, and its graphs go with it.
    """
    func = method.__func__
    code = func.__code__.replace()  # an equal but distinct code object
    copy = types.FunctionType(
        code, func.__globals__, func.__name__, func.__defaults__, func.__closure__
    )
    copy.__qualname__, copy.__kwdefaults__ = func.__qualname__, func.__kwdefaults__
    return types.MethodType(copy, method.__self__)


class FusedUpdate:
    """``loss -> gradients -> Adam -> Polyak`` in one call, compiled into one graph by default.

    Args:
        objective (callable): ``batch -> mapping`` of tensors, e.g. a TorchRL ``LossModule``.
        optimizer (torch.optim.Adam): holds the parameters (every parameter of its groups that
            requires a gradient is trained), the hyper-parameters and the moment estimates.
        loss_keys (sequence of str): the entries of ``objective``'s output whose sum is
            minimised.
        out_keys (sequence of str, optional): the entries returned, detached and stacked, by
            each call. Defaults to ``loss_keys``.

    Keyword Args:
        target_updater (SoftUpdate, optional): its loss module's target parameters (the
            ``target_*_params`` children, as TorchRL's target updaters find them) are moved
            towards their sources by ``tau = 1 - target_updater.eps`` when a call asks for it.
        compile (bool, optional): run the step under ``torch.compile``. If compilation fails
            (no C++ compiler, an unsupported platform), a warning is raised and the step runs
            eagerly. Defaults to True.

    Raises:
        ValueError: if ``optimizer`` is not a plain ``torch.optim.Adam`` (``amsgrad``,
            ``weight_decay``, ``decoupled_weight_decay``, ``maximize`` or ``differentiable``
            set) or trains nothing, if ``loss_keys`` is empty, or if ``target_updater`` is
            not a SoftUpdate.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.objectives import SoftUpdate
        >>> from sdec_trl import make_env
        >>> from sdec_trl.losses import SpectralSACLoss
        >>> from sdec_trl.modules import SpectralCritic, make_actor
        >>> from sdec_trl.training.fused_update import FusedUpdate
        >>> from sdec_trl.transforms import RandomFourierFeatures
        >>> env = make_env("pendulum", num_envs=8, seed=0)
        >>> critic = TensorDictModule(
        ...     SpectralCritic(RandomFourierFeatures(env.system, 64, seed=0)),
        ...     in_keys=["state", "action"], out_keys=["state_action_value"])
        >>> loss = SpectralSACLoss(make_actor(env.system, hidden=(32, 32)), critic)
        >>> loss.make_value_estimator(gamma=0.99)
        >>> step = FusedUpdate(
        ...     loss, torch.optim.Adam(loss.parameters(), lr=3e-4),
        ...     ["loss_actor", "loss_qvalue", "loss_alpha"],
        ...     target_updater=SoftUpdate(loss, tau=0.005), compile=False)
        >>> step(env.rollout(4).reshape(-1)).shape  # the three losses, before the step
        torch.Size([3])
    """

    def __init__(
        self,
        objective: Callable[..., Mapping[str, torch.Tensor]],
        optimizer: torch.optim.Optimizer,
        loss_keys: Sequence[str],
        out_keys: Sequence[str] | None = None,
        *,
        target_updater: SoftUpdate | None = None,
        compile: bool = True,
    ) -> None:
        if not isinstance(optimizer, torch.optim.Adam):
            raise ValueError(
                f"optimizer must be a torch.optim.Adam, got {type(optimizer).__name__}."
            )
        for i, group in enumerate(optimizer.param_groups):
            unsupported = {
                k: group.get(k)
                for k in ("amsgrad", "maximize", "differentiable", "decoupled_weight_decay")
                if group.get(k)
            }
            if group.get("weight_decay", 0) != 0:
                unsupported["weight_decay"] = group["weight_decay"]
            if unsupported:
                raise ValueError(
                    f"optimizer param_groups[{i}] sets {unsupported}: FusedUpdate implements "
                    "plain Adam (amsgrad=False, weight_decay=0, maximize=False); use "
                    "loss.backward() and optimizer.step() for the others."
                )
        if not any(p.requires_grad for g in optimizer.param_groups for p in g["params"]):
            raise ValueError("optimizer has no parameter that requires a gradient.")
        loss_keys = list(loss_keys)
        if not loss_keys:
            raise ValueError("loss_keys must name at least one entry of the objective's output.")
        if target_updater is not None and not isinstance(target_updater, SoftUpdate):
            raise ValueError(
                f"target_updater must be a torchrl SoftUpdate, got {type(target_updater).__name__}."
            )
        self.objective = objective
        self.optimizer = optimizer
        self.loss_keys = loss_keys
        self.out_keys = list(loss_keys if out_keys is None else out_keys)
        self._targets = _target_pairs(target_updater.loss_module) if target_updater else None
        self.tau = None if target_updater is None else 1.0 - float(target_updater.eps)
        self._compiled = torch.compile(_own_code(self._step)) if compile else None

    @property
    def compiled(self) -> bool:
        """Whether the step runs under ``torch.compile`` (False after a failed compilation)."""
        return self._compiled is not None

    def __call__(self, batch, update_target: bool = True) -> torch.Tensor:
        """One step on ``batch``; returns ``out_keys`` (evaluated before the step) stacked.

        Args:
            batch: the objective's input.
            update_target (bool, optional): also apply the Polyak update (ignored without a
                ``target_updater``). Defaults to True.
        """
        update_target = bool(update_target) and self._targets is not None
        state = self._gather()
        if self._compiled is not None:
            try:
                with warnings.catch_warnings():
                    # tensordict's deprecation notice about a dynamo setting, raised when compiling
                    warnings.filterwarnings(
                        "ignore", message=".*inline_inbuilt_nn_modules", category=FutureWarning
                    )
                    # autograd.grad inside the graph: only read while tracing
                    with torch._dynamo.config.patch(trace_autograd_ops=True):
                        return self._compiled(batch, state, update_target)
            except Exception as err:  # no C++ compiler, an unsupported platform, ...
                warnings.warn(
                    f"torch.compile of the update step failed ({type(err).__name__}: {err}); "
                    "continuing without compilation.",
                    RuntimeWarning,
                    stacklevel=2,
                )
                self._compiled = None
                state = self._gather()
        return self._step(batch, state, update_target)

    def _gather(self):
        """Per trained parameter: ``(param, step, exp_avg, exp_avg_sq)`` and each group's
        hyper-parameters; the moments are created as ``torch.optim.Adam`` would (fused layout:
        a float32 ``step`` tensor beside the parameter)."""
        groups = []
        for group in self.optimizer.param_groups:
            rows = []
            for p in group["params"]:
                if not p.requires_grad:
                    continue
                st = self.optimizer.state[p]
                if not st:
                    st["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                    st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                rows.append((p, st["step"], st["exp_avg"], st["exp_avg_sq"]))
            beta1, beta2 = group["betas"]
            groups.append(
                (rows, float(group["lr"]), float(beta1), float(beta2), float(group["eps"]))
            )
        return groups

    def _step(self, batch, groups, update_target: bool) -> torch.Tensor:
        out = self.objective(batch)
        total = out[self.loss_keys[0]]
        for key in self.loss_keys[1:]:
            total = total + out[key]
        params = [row[0] for rows, *_ in groups for row in rows]
        grads = torch.autograd.grad(total, params, allow_unused=True)
        with torch.no_grad():
            i = 0
            for rows, lr, beta1, beta2, eps in groups:
                for p, step, exp_avg, exp_avg_sq in rows:
                    grad = grads[i]
                    i += 1
                    if grad is not None:
                        _adam(p, grad, step, exp_avg, exp_avg_sq, lr, beta1, beta2, eps)
            if update_target:
                for source, target in self._targets:
                    target.lerp_(source, self.tau)
        return torch.stack([out[k].detach() for k in self.out_keys])


def _adam(p, grad, step, exp_avg, exp_avg_sq, lr, beta1, beta2, eps) -> None:
    """Adam's update of one parameter, in place (torch.optim.Adam's order of operations)."""
    step.add_(1)
    exp_avg.lerp_(grad, 1.0 - beta1)
    exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1.0 - beta2)
    bias_correction1 = 1.0 - beta1**step
    bias_correction2_sqrt = (1.0 - beta2**step).sqrt()
    denom = (exp_avg_sq.sqrt() / bias_correction2_sqrt).add_(eps)
    p.sub_((lr / bias_correction1) * exp_avg / denom)


def _target_pairs(loss_module: LossModule) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``(source, target)`` leaves of each ``target_<name>_params`` child of the loss (the
    pairs TorchRL's target updaters average), sources that are trained parameters only."""
    pairs = []
    for name, target in loss_module.named_children():
        if not (name.startswith("target_") and name.endswith("_params")):
            continue
        source = getattr(loss_module, name[len("target_") :])
        for key, t in target.items(True, True):
            s = source.get(key)
            if s.requires_grad and t.data_ptr() != s.data_ptr():
                pairs.append((s, t.data))
    if not pairs:
        raise ValueError("target_updater's loss module has no trained parameter with a target.")
    return pairs
