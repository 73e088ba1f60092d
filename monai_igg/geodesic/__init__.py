"""The geodesic core of monai-igg: Fourier metric, EPDiff shooting (full resolution and band-limited),
flows, warping, Jacobians, LDDMM.

Pure PyTorch (no learning); 2D and 3D; batched, differentiable, device and dtype agnostic.
One boundary model throughout: the periodic torus with unit voxel spacing.
"""

from ._checks import EnergyDriftWarning, NonFiniteError
from .differential import divergence, jacobian_determinant, jacobian_matrix, spatial_gradient
from .epdiff import (
    BAND_SHOOTING_METHODS,
    ENERGY_DRIFT_LIMIT,
    FLASH_MODEL_DERIVATIVE,
    SHOOTING_METHODS,
    coadjoint,
    energy_drift,
    epdiff_rhs,
    shoot,
    use_compiled_kernels,
)
from .flash import band_energy, band_symbol, from_band, pad_band, shoot_band, to_band
from .flow import integrate
from .interpolation import compose, sample_periodic, warp
from .lddmm import OPTIMIZERS, RegistrationResult, register, registration_energy
from .linearized import linearized_registration_step
from .metric import FluidMetric
from .registration_schedule import cfl_num_steps, default_levels, default_metric, default_modes
from .spectral import fourier_upsample, metric_symbol

__all__ = [
    "fourier_upsample",
    "metric_symbol",
    "FluidMetric",
    "shoot",
    "epdiff_rhs",
    "use_compiled_kernels",
    "coadjoint",
    "SHOOTING_METHODS",
    "FLASH_MODEL_DERIVATIVE",
    "energy_drift",
    "BAND_SHOOTING_METHODS",
    "to_band",
    "from_band",
    "shoot_band",
    "band_energy",
    "band_symbol",
    "pad_band",
    "integrate",
    "warp",
    "compose",
    "sample_periodic",
    "jacobian_determinant",
    "jacobian_matrix",
    "spatial_gradient",
    "divergence",
    "register",
    "linearized_registration_step",
    "RegistrationResult",
    "registration_energy",
    "OPTIMIZERS",
    "cfl_num_steps",
    "default_metric",
    "default_levels",
    "default_modes",
    "NonFiniteError",
    "EnergyDriftWarning",
    "ENERGY_DRIFT_LIMIT",
]
