"""Spectral dynamics embeddings as TorchRL transforms, and the kernel maths behind them."""

from sdec_trl.transforms.nystrom import NystromFeatures
from sdec_trl.transforms.random_fourier import RandomFourierFeatures
from sdec_trl.transforms.spectral import SpectralFeatures
from sdec_trl.transforms.symmetrized import SymmetrizedFeatures

__all__ = ["NystromFeatures", "RandomFourierFeatures", "SpectralFeatures", "SymmetrizedFeatures"]
