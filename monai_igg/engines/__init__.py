"""MONAI / ignite engines of IGG: the stage-1 (NeurEPDiff) and stage-2 (latent diffusion) trainers,
the IGG sampler (paper Alg. 2), writers, crash-safe checkpoint files, inference for the bundles
(:mod:`.inference`), pre-flight checks (:mod:`.checks`), multi-GPU helpers (:mod:`.distributed`) and the
glue the bundle configs call (:mod:`.bundle`)."""

from . import bundle, checkpoint, checks, distributed, inference, sampler, stage1, stage2, writers
from .checkpoint import *  # noqa: F401,F403
from .sampler import *  # noqa: F401,F403
from .stage1 import *  # noqa: F401,F403
from .stage2 import *  # noqa: F401,F403
from .writers import *  # noqa: F401,F403

__all__ = [
    *checkpoint.__all__, *stage1.__all__, *stage2.__all__, *sampler.__all__, *writers.__all__,
    "bundle", "checks", "distributed", "inference",
]
