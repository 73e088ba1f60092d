"""MONAI array and dictionary transforms for IGG preprocessing (2D and 3D).

Array transforms ``Foo`` take channel-first images ``(C, *S)`` (MetaTensors carry the affine);
dictionary transforms ``Food`` take ``keys`` and ``allow_missing_keys`` like MONAI's own.
"""

from ._sitk import affine_to_sitk_geometry, array_to_sitk, sitk_geometry_to_affine, sitk_to_array
from .affine_registration import (
    DEFAULT_ALIGN_META_KEY,
    alignment_info,
    apply_template_alignment,
    invert_template_alignment,
    load_reference,
    register_affine,
    transform_from_info,
    transform_points,
)
from .alignment import AffineAlign, AffineAlignd
from .bias_field import N4BiasFieldCorrection, N4BiasFieldCorrectiond
from .checks import (
    CheckFilesExistd,
    CheckSameShape,
    CheckSameShaped,
    EnsureFinite,
    EnsureFinited,
    source_name,
)
from .instruction_parser import (
    INSTRUCTION_COVARIATES,
    ParseInstruction,
    ParseInstructiond,
    merge_covariates,
    parse_instruction,
)
from .pipeline import longitudinal_preprocessing, prepare_template
from .skull_strip import AtlasSkullStrip, AtlasSkullStripd
from .slicing import SLICE_META_KEY, ExtractSlice, ExtractSliced, slice_affine
from .text import (
    DEFAULT_INSTRUCTION_TEMPLATES,
    BuildInstruction,
    BuildInstructiond,
    load_instruction_templates,
    template_fields,
)

__all__ = [
    "DEFAULT_ALIGN_META_KEY",
    "DEFAULT_INSTRUCTION_TEMPLATES",
    "INSTRUCTION_COVARIATES",
    "SLICE_META_KEY",
    "AffineAlign",
    "AffineAlignd",
    "AtlasSkullStrip",
    "AtlasSkullStripd",
    "BuildInstruction",
    "BuildInstructiond",
    "CheckFilesExistd",
    "CheckSameShape",
    "CheckSameShaped",
    "EnsureFinite",
    "EnsureFinited",
    "ExtractSlice",
    "ExtractSliced",
    "N4BiasFieldCorrection",
    "N4BiasFieldCorrectiond",
    "ParseInstruction",
    "ParseInstructiond",
    "affine_to_sitk_geometry",
    "alignment_info",
    "apply_template_alignment",
    "array_to_sitk",
    "invert_template_alignment",
    "load_instruction_templates",
    "load_reference",
    "longitudinal_preprocessing",
    "merge_covariates",
    "parse_instruction",
    "prepare_template",
    "register_affine",
    "sitk_geometry_to_affine",
    "sitk_to_array",
    "slice_affine",
    "source_name",
    "template_fields",
    "transform_from_info",
    "transform_points",
]
