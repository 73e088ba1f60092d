"""Data for monai-igg: longitudinal datalists, readers, datasets, the embedded template and simulators.

- :mod:`.template`: the embedded MNI ICBM152 2009a template (T1, brain mask, lateral ventricles,
  GM / WM / CSF), :func:`load_template` at any size; licence in ``assets/LICENSE_MNI.txt``.
- :mod:`.datalist`: MONAI / Decathlon-style JSON datalists (writer, validating reader, subject split).
- :mod:`.oasis`: OASIS-3-like sessions CSV -> baseline / follow-up datalist.
- :mod:`.komatsuna`: reader of ``multi_label/label_AA_BB_CCC_DD.png`` leaf label maps.
- :mod:`.dataset`: :class:`LongitudinalDataset` / :class:`PersistentLongitudinalDataset`.
- :mod:`.simulate`: simulated brain cohort with ground-truth geodesics; :func:`demo_pair`.
- :mod:`.plants`: procedural plant growth in the Komatsuna layout, with leaf-area ground truth.

Command line: ``python -m monai_igg.data {simulate-brain, simulate-plants, oasis-datalist,
komatsuna-datalist, export-template} ...``.
"""

from .datalist import (
    BRAIN_REQUIRED_KEYS,
    DEFAULT_DIAGNOSES,
    PLANT_REQUIRED_KEYS,
    SPLITS,
    load_datalist_splits,
    load_longitudinal_datalist,
    normalise_diagnosis,
    normalise_sex,
    split_subjects,
    validate_entry,
    write_datalist,
)
from .dataset import (
    LoadLongitudinald,
    LongitudinalDataset,
    PersistentLongitudinalDataset,
    build_text,
    covariate_names,
    encode_covariates,
)
from .io import DataLoadError, load_field, load_image, save_field, save_image
from .komatsuna import (
    decode_label_png,
    encode_label_png,
    komatsuna_name,
    komatsuna_pairs,
    parse_komatsuna_name,
    scan_komatsuna,
    series_palette,
)
from .oasis import oasis_datalist, pair_sessions, read_sessions_csv
from .plants import simulate_plant_growth
from .simulate import demo_pair, progression_directions, simulate_brain_cohort
from .template import TEMPLATE_KEYS, load_template, template_file, template_license

__all__ = [
    "BRAIN_REQUIRED_KEYS",
    "DEFAULT_DIAGNOSES",
    "PLANT_REQUIRED_KEYS",
    "SPLITS",
    "TEMPLATE_KEYS",
    "DataLoadError",
    "LoadLongitudinald",
    "LongitudinalDataset",
    "PersistentLongitudinalDataset",
    "build_text",
    "covariate_names",
    "decode_label_png",
    "demo_pair",
    "encode_covariates",
    "encode_label_png",
    "komatsuna_name",
    "komatsuna_pairs",
    "load_field",
    "load_image",
    "load_datalist_splits",
    "load_longitudinal_datalist",
    "load_template",
    "normalise_diagnosis",
    "normalise_sex",
    "oasis_datalist",
    "pair_sessions",
    "parse_komatsuna_name",
    "progression_directions",
    "read_sessions_csv",
    "save_field",
    "save_image",
    "scan_komatsuna",
    "series_palette",
    "simulate_brain_cohort",
    "simulate_plant_growth",
    "split_subjects",
    "template_file",
    "template_license",
    "validate_entry",
    "write_datalist",
]
