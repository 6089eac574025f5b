"""TorchRL loss modules: SDEC-SAC, least-squares policy evaluation, the natural policy gradient,
the multi-step prediction loss of the deep Koopman model."""

from sdec_trl.losses.koopman import KoopmanLoss
from sdec_trl.losses.lspe import LSPELoss, LSPESolution
from sdec_trl.losses.npg import NaturalPolicyGradient
from sdec_trl.losses.sac import SpectralSACLoss, centred_ridge_fit

__all__ = [
    "KoopmanLoss",
    "LSPELoss",
    "LSPESolution",
    "NaturalPolicyGradient",
    "SpectralSACLoss",
    "centred_ridge_fit",
]
