r"""The natural policy gradient step of Algorithm 1 (eq. ``natural_pg``).

For the log-linear policy ``pi_theta(a | s) ~ exp(phi(s, a)^T theta)`` and a critic
``Q^{pi_k}(s, a) ~ phi(s, a)^T w_k`` in the same features, mirror descent with a KL proximal
term (the paper's "Policy update" paragraph) has the closed form
``pi_{k+1}(a | s) ~ pi_k(a | s) exp(eta phi(s, a)^T w_k)``, that is

.. math::   \theta_{k+1} = \theta_k + \eta\, w_k,

the natural gradient of the compatible function approximation. ``w_k`` comes from least-squares
policy evaluation (:class:`~sdec_trl.losses.LSPELoss`) on fresh samples of ``pi_k``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from sdec_trl.checks import check_positive
from sdec_trl.losses.lspe import LSPELoss, LSPESolution
from sdec_trl.modules.loglinear import LogLinearPolicy

__all__ = ["NaturalPolicyGradient"]


class NaturalPolicyGradient(LossModule):
    """Policy improvement of Algorithm 1: evaluate ``pi_k`` by LSPE, then ``theta += eta w``.

    Args:
        policy (LogLinearPolicy or ProbabilisticActor): the log-linear policy (or the actor of
            :func:`~sdec_trl.modules.make_loglinear_actor`, whose ``LogLinearPolicy`` is found).
        evaluator (LSPELoss): the policy evaluation on the same features (its width must equal
            the policy's ``theta``); its keys say where the samples' features are.

    Keyword Args:
        step_size (float): ``eta > 0``.

    Examples:
        >>> import torch
        >>> from sdec_trl import make_system
        >>> from sdec_trl.losses import LSPELoss, NaturalPolicyGradient
        >>> from sdec_trl.modules import LogLinearPolicy, action_grid
        >>> from sdec_trl.transforms import RandomFourierFeatures
        >>> system = make_system("pendulum")
        >>> policy = LogLinearPolicy(RandomFourierFeatures(system, 16, seed=0), action_grid(system, 5))
        >>> npg = NaturalPolicyGradient(policy, LSPELoss(17), step_size=0.1)
        >>> w = torch.randn(17, dtype=torch.float64)
        >>> npg.apply_step(w)
        >>> torch.equal(policy.theta, 0.1 * w)
        True
    """

    def __init__(self, policy, evaluator: LSPELoss, *, step_size: float) -> None:
        super().__init__()
        policy = _find_policy(policy)
        if not isinstance(evaluator, LSPELoss):
            raise ValueError(f"evaluator must be an LSPELoss, got {type(evaluator).__name__}.")
        if evaluator.num_features != policy.theta.numel() or evaluator.weight.dim() != 1:
            raise ValueError(
                f"the evaluator's weight ({tuple(evaluator.weight.shape)}) must be one head of the "
                f"policy's feature width {policy.theta.numel()}."
            )
        self.policy = policy
        self.evaluator = evaluator
        self.step_size = check_positive("step_size", step_size)

    def _forward_value_estimator_keys(self, **kwargs) -> None:  # no value estimator
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Evaluates ``pi_k`` on the samples (exact LSPE); returns ``w_k`` and ``eta w_k``."""
        solution = self.evaluator.solve(tensordict)
        return self._output(solution)

    def _output(self, solution: LSPESolution) -> TensorDictBase:
        out = {
            "weight": solution.weight,
            "theta_step": self.step_size * solution.weight,
        }
        out.update({k.split("/")[-1]: torch.tensor(v) for k, v in solution.as_dict().items()})
        return TensorDict(out, batch_size=[])

    @torch.no_grad()
    def apply_step(self, weight: torch.Tensor) -> None:
        """``theta <- theta + eta * weight`` (eq. ``natural_pg``)."""
        self.policy.theta.add_(self.step_size * weight.to(self.policy.theta))

    def step(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, LSPESolution]:
        """One iteration of Algorithm 1's outer loop on fresh samples of ``pi_k``."""
        solution = self.evaluator.solve(tensordict)
        self.apply_step(solution.weight)
        return self._output(solution), solution


def _find_policy(policy) -> LogLinearPolicy:
    if isinstance(policy, LogLinearPolicy):
        return policy
    for module in getattr(policy, "modules", lambda: [])():
        if isinstance(module, LogLinearPolicy):
            return module
    raise ValueError(f"policy must be (or contain) a LogLinearPolicy, got {type(policy).__name__}.")
