"""monai-igg: IGG (Image Generation informed by Geodesic dynamics) as a MONAI plugin."""

__version__ = "0.1.0"
