"""TorchRL loss modules: SDEC-SAC (and, later, LSPE and the natural policy gradient)."""

from sdec_trl.losses.sac import SpectralSACLoss

__all__ = ["SpectralSACLoss"]
