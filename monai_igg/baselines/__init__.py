"""Baselines of the evaluation: an image-space video diffusion model (VDM) trained on the same sequences as IGG.

- :class:`VideoDiffusionBaseline`, :class:`VDMSampler`, :class:`ImageSpaceCodec`, :func:`load_vdm`
  (:mod:`monai_igg.baselines.vdm`);
- :func:`geodesic_frames`, :class:`GeodesicFramesd`, :func:`frame_dataset` (:mod:`monai_igg.baselines.vdm_data`):
  the training sequences (the template deformed along each pair's EPDiff geodesic).

The VDM trains with IGG's stage-2 trainer, :func:`monai_igg.engines.stage2.build_stage2_trainer`.
"""

from . import vdm, vdm_data
from .vdm import *  # noqa: F401,F403
from .vdm_data import *  # noqa: F401,F403

__all__ = [*vdm.__all__, *vdm_data.__all__]
