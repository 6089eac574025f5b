"""Networks: the spectral critic (and its value prior), the MLP baseline critic, the SAC actor, the log-linear policy,
the deep Koopman model of the DKUC baseline."""

from sdec_trl.modules.actor import (
    BoundedLogStd,
    ReflectionEquivariant,
    TanhNormalPolicy,
    make_actor,
    tanh_normal_parts,
    tanh_normal_rsample,
)
from sdec_trl.modules.critic import SpectralCritic
from sdec_trl.modules.koopman import KoopmanModel
from sdec_trl.modules.loglinear import (
    GridCategorical,
    LogLinearPolicy,
    action_grid,
    make_loglinear_actor,
)
from sdec_trl.modules.mlp_critic import MLPCritic
from sdec_trl.modules.value_prior import QuadraticValuePrior

__all__ = [
    "BoundedLogStd",
    "GridCategorical",
    "KoopmanModel",
    "LogLinearPolicy",
    "MLPCritic",
    "QuadraticValuePrior",
    "ReflectionEquivariant",
    "SpectralCritic",
    "TanhNormalPolicy",
    "action_grid",
    "make_actor",
    "make_loglinear_actor",
    "tanh_normal_parts",
    "tanh_normal_rsample",
]
