"""MONAI / ignite engines of IGG: the stage-1 (NeurEPDiff) and stage-2 (latent diffusion) trainers, what they
share (:mod:`.common`), the stage-1 schedule and validation (:mod:`.stage1_schedule`, :mod:`.stage1_validation`),
the latent cache, its semi-amortised refinement and the validation of stage 2 (:mod:`.latents`,
:mod:`.refinement`, :mod:`.stage2_validation`),
the IGG sampler (paper Alg. 2), writers, crash-safe checkpoint files, inference for the bundles
(:mod:`.inference`), pre-flight checks (:mod:`.checks`), multi-GPU helpers (:mod:`.distributed`) and the
glue the bundle configs call (:mod:`.bundle`)."""

from . import (
    bundle,
    checkpoint,
    checks,
    common,
    distributed,
    inference,
    latents,
    refinement,
    sampler,
    stage1,
    stage2,
    writers,
)
from .checkpoint import *  # noqa: F401,F403
from .common import *  # noqa: F401,F403
from .latents import *  # noqa: F401,F403
from .sampler import *  # noqa: F401,F403
from .stage1 import *  # noqa: F401,F403
from .stage2 import *  # noqa: F401,F403
from .writers import *  # noqa: F401,F403

__all__ = [
    *checkpoint.__all__, *common.__all__, *latents.__all__, *stage1.__all__, *stage2.__all__, *sampler.__all__,
    *writers.__all__,
    "bundle", "checks", "distributed", "inference", "refinement",
]
