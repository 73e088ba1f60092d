"""The geodesic core of monai-igg: Fourier metric, EPDiff shooting, flows, warping, Jacobians, LDDMM.

Pure PyTorch (no learning); 2D and 3D; batched, differentiable, device and dtype agnostic.
One boundary model throughout: the periodic torus with unit voxel spacing.
"""

from ._checks import EnergyDriftWarning, NonFiniteError
from .differential import divergence, jacobian_determinant, jacobian_matrix, spatial_gradient
from .epdiff import ENERGY_DRIFT_LIMIT, SHOOTING_METHODS, coadjoint, epdiff_rhs, shoot
from .flow import integrate
from .interpolation import compose, sample_periodic, warp
from .lddmm import RegistrationResult, register, registration_energy
from .metric import FluidMetric
from .spectral import fourier_upsample, metric_symbol

__all__ = [
    "fourier_upsample",
    "metric_symbol",
    "FluidMetric",
    "shoot",
    "epdiff_rhs",
    "coadjoint",
    "SHOOTING_METHODS",
    "integrate",
    "warp",
    "compose",
    "sample_periodic",
    "jacobian_determinant",
    "jacobian_matrix",
    "spatial_gradient",
    "divergence",
    "register",
    "RegistrationResult",
    "registration_energy",
    "NonFiniteError",
    "EnergyDriftWarning",
    "ENERGY_DRIFT_LIMIT",
]
