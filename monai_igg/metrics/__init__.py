"""Metrics: geodesic errors per time step, topology (DetJac, folding, Betti numbers), FID / KID / IS, sequence
distances (offline Fréchet sequence distance, FVD with user I3D weights), SSIM and band calibration."""

from .calibration import BandCalibration, band_coverage, nominal_coverage, plot_band_reliability, student_band_factor
from .fvd import FVD
from .generative import (
    central_slices,
    fid,
    generation_metrics,
    inception_score,
    kid,
    sequence_features,
    sequence_frechet_distance,
    sequence_vectors,
)
from .geodesic_error import (
    GEODESIC_ERRORS,
    GeodesicErrorMetric,
    deformation_error,
    geodesic_errors,
    image_error,
    velocity_mae,
    velocity_relative_l2,
)
from .homology import (
    TopologyErrorMetric,
    betti_numbers,
    frame_betti_numbers,
    persistent_betti_numbers,
    topology_error_rate,
)
from .inception import INCEPTION_INPUT_RANGE, INCEPTION_SIZE, InceptionFeatureExtractor, default_inception_path
from .plot import plot_geodesic_errors
from .ssim import ssim_per_frame
from .topology import TOPOLOGY_METRICS, TopologyMetric, detjac, detjac_min, folding_fraction

__all__ = [
    "BandCalibration",
    "student_band_factor",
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
    "InceptionFeatureExtractor",
    "default_inception_path",
    "INCEPTION_INPUT_RANGE",
    "INCEPTION_SIZE",
    "fid",
    "kid",
    "inception_score",
    "sequence_frechet_distance",
    "sequence_vectors",
    "sequence_features",
    "central_slices",
    "generation_metrics",
    "FVD",
    "ssim_per_frame",
    "band_coverage",
    "nominal_coverage",
    "plot_band_reliability",
    "betti_numbers",
    "persistent_betti_numbers",
    "frame_betti_numbers",
    "topology_error_rate",
    "TopologyErrorMetric",
]
