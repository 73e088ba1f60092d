"""Networks of IGG: the NeurEPDiff autoencoder (FNO propagator), the latent geodesic diffusion model,
dual classifier-free guidance and the text / covariate encoders."""

from . import autoencoder, covariates, diffusion, fno, guidance, schedulers, text
from .autoencoder import *  # noqa: F401,F403
from .covariates import *  # noqa: F401,F403
from .diffusion import *  # noqa: F401,F403
from .fno import *  # noqa: F401,F403
from .guidance import *  # noqa: F401,F403
from .schedulers import *  # noqa: F401,F403
from .text import *  # noqa: F401,F403

__all__ = [*autoencoder.__all__, *fno.__all__, *diffusion.__all__, *guidance.__all__, *text.__all__,
           *covariates.__all__, *schedulers.__all__]
