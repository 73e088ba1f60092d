"""Networks of IGG: the NeurEPDiff autoencoder (FNO propagator) and the latent geodesic diffusion model."""

from .autoencoder import (
    OUTPUT_KEYS,
    NeurEPDiffAutoencoder,
    NeurEPDiffDecoder,
    NeurEPDiffEncoder,
    PeriodicConvBlock,
    fourier_upsample,
    metric_symbol,
)
from .fno import FNO, FNOBlock, LatentGeodesicPropagator, SpectralConv

__all__ = [
    "NeurEPDiffAutoencoder",
    "NeurEPDiffEncoder",
    "NeurEPDiffDecoder",
    "PeriodicConvBlock",
    "fourier_upsample",
    "metric_symbol",
    "OUTPUT_KEYS",
    "SpectralConv",
    "FNOBlock",
    "FNO",
    "LatentGeodesicPropagator",
]
