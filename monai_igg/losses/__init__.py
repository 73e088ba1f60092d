"""Stage-1 losses (MONAI ``_Loss`` style, ``reduction=``): registration, geodesic, combined objective."""

from .geodesic import GeodesicLoss
from .registration import RegistrationLoss, reduce_loss
from .stage1 import STAGES, Stage1Loss

__all__ = ["RegistrationLoss", "GeodesicLoss", "Stage1Loss", "STAGES", "reduce_loss"]
