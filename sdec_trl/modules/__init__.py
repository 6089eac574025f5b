"""Networks: the spectral critic, the MLP baseline critic and the SAC actor."""

from sdec_trl.modules.actor import BoundedLogStd, make_actor, tanh_normal_parts, tanh_normal_rsample
from sdec_trl.modules.critic import SpectralCritic
from sdec_trl.modules.mlp_critic import MLPCritic

__all__ = [
    "BoundedLogStd",
    "MLPCritic",
    "SpectralCritic",
    "make_actor",
    "tanh_normal_parts",
    "tanh_normal_rsample",
]
