"""Metrics: learned-vs-numerical geodesic errors per time step, and topology (DetJac, folding)."""

from .geodesic_error import (
    GEODESIC_ERRORS,
    GeodesicErrorMetric,
    deformation_error,
    geodesic_errors,
    image_error,
    velocity_mae,
    velocity_relative_l2,
)
from .plot import plot_geodesic_errors
from .topology import TOPOLOGY_METRICS, TopologyMetric, detjac, detjac_min, folding_fraction

__all__ = [
    "GEODESIC_ERRORS",
    "GeodesicErrorMetric",
    "deformation_error",
    "geodesic_errors",
    "image_error",
    "velocity_mae",
    "velocity_relative_l2",
    "plot_geodesic_errors",
    "TOPOLOGY_METRICS",
    "TopologyMetric",
    "detjac",
    "detjac_min",
    "folding_fraction",
]
