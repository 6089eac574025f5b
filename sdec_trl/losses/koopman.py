r"""The multi-step prediction objective of the deep Koopman model (DKUC's training loss).

On a window of ``H`` consecutive transitions ``(o_k, a_k, o_{k+1})``, ``k = 0..H-1``, of one
trajectory (a TorchRL ``SliceSampler`` draws them from the replay buffer), the model is rolled
out open loop from ``z_0 = psi(o_0)``: ``z_{k+1} = A z_k + B a_k + c``. The loss (Shi and Meng,
2022, the prediction terms of their objective) compares the prediction with the data in the
state space and in the lifted space,

.. math::

    L = \frac1H \sum_{k=1}^{H} \big\| C z_k - x_k \big\|^2
        + \lambda \frac1H \sum_{k=1}^{H} \big\| z_k - \psi(o_k) \big\|^2 ,

with ``x_k`` the normalised observation (so each coordinate counts by its spread in the data,
not its units) and ``lambda`` the weight of the lifted term (``lifted_weight``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from sdec_trl.checks import check_nonnegative
from sdec_trl.modules.koopman import KoopmanModel

__all__ = ["KoopmanLoss"]


class KoopmanLoss(LossModule):
    """Multi-step prediction loss of a :class:`~sdec_trl.modules.KoopmanModel`.

    Args:
        model (KoopmanModel): the lifted linear model to train.
        lifted_weight (float, optional): ``lambda``, the weight of the lifted-space term.
            Defaults to 1.

    Keys (:meth:`set_keys`): ``observation`` (default ``"observation"``), ``action``
    (``"action"``), ``next_observation`` (``("next", "observation")``), ``weight``
    (``"loss_weight"``, optional: a weight per window, read at its first step and normalised
    to mean 1; absent, every window counts the same). The input is a TensorDict of batch
    shape ``[B, H]``: ``B`` windows of ``H`` consecutive steps.

    Returns (forward): ``loss_state`` and ``loss_lifted`` (the two terms, the second already
    weighted), and the detached diagnostics ``prediction_rmse`` (of the normalised
    observation, over all ``H`` steps) and ``final_rmse`` (at step ``H``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from sdec_trl.losses import KoopmanLoss
        >>> from sdec_trl.modules import KoopmanModel
        >>> loss = KoopmanLoss(KoopmanModel(3, 1, lift_dim=4))
        >>> windows = TensorDict({"observation": torch.randn(8, 5, 3),
        ...                       "action": torch.randn(8, 5, 1),
        ...                       ("next", "observation"): torch.randn(8, 5, 3)}, [8, 5])
        >>> out = loss(windows)
        >>> sorted(out.keys())
        ['final_rmse', 'loss_lifted', 'loss_state', 'prediction_rmse']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys of :class:`KoopmanLoss` (see :meth:`set_keys`)."""

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        next_observation: NestedKey = ("next", "observation")
        weight: NestedKey = "loss_weight"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, model: KoopmanModel, *, lifted_weight: float = 1.0) -> None:
        super().__init__()
        if not isinstance(model, KoopmanModel):
            raise ValueError(f"model must be a KoopmanModel, got {type(model).__name__}.")
        self.model = model
        self.lifted_weight = check_nonnegative("lifted_weight", lifted_weight)

    def _forward_value_estimator_keys(self, **kwargs) -> None:  # no value estimator
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [keys.observation, keys.action, keys.next_observation]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        if tensordict.batch_dims != 2:
            raise ValueError(
                "KoopmanLoss needs windows of consecutive steps, batch shape [B, H]; got "
                f"{tuple(tensordict.batch_size)}."
            )
        obs = tensordict.get(keys.observation)
        action = tensordict.get(keys.action)
        next_obs = tensordict.get(keys.next_observation)
        model = self.model
        z, _ = model.predict(obs[:, 0], action)
        target = model.lift(next_obs)
        n = model.obs_dim
        state_err = (z[..., :n] - target[..., :n]).square()
        lifted_err = (z - target).square().sum(-1)
        weight = tensordict.get(keys.weight, None)
        if weight is None:
            loss_state = state_err.sum(-1).mean()
            loss_lifted = lifted_err.mean() * self.lifted_weight
        else:  # one weight per window, normalised to mean 1
            w = weight.reshape(weight.shape[0], -1)[:, :1].to(z.dtype)
            w = w / w.mean()
            loss_state = (state_err.sum(-1) * w).mean()
            loss_lifted = (lifted_err * w).mean() * self.lifted_weight
        with torch.no_grad():
            rmse = state_err.mean().sqrt()
            final = state_err[:, -1].mean().sqrt()
        return TensorDict(
            {
                "loss_state": loss_state,
                "loss_lifted": loss_lifted,
                "prediction_rmse": rmse,
                "final_rmse": final,
            },
            batch_size=[],
        )
