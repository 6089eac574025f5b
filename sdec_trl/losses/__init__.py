"""TorchRL loss modules: SDEC-SAC, least-squares policy evaluation, the natural policy gradient."""

from sdec_trl.losses.lspe import LSPELoss, LSPESolution
from sdec_trl.losses.npg import NaturalPolicyGradient
from sdec_trl.losses.sac import SpectralSACLoss

__all__ = ["LSPELoss", "LSPESolution", "NaturalPolicyGradient", "SpectralSACLoss"]
