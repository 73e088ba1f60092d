"""Text instructions from metadata, worded by configurable templates."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from monai.data import MetaTensor

from monai_igg.transforms import (
    DEFAULT_INSTRUCTION_TEMPLATES,
    BuildInstruction,
    BuildInstructiond,
    load_instruction_templates,
    template_fields,
)

BRAIN = {"age": 72, "sex": "F", "diagnosis": "MCI", "interval_years": 3.14}


def test_default_templates_come_from_the_packaged_json():
    assert DEFAULT_INSTRUCTION_TEMPLATES.is_file()
    on_disk = json.loads(DEFAULT_INSTRUCTION_TEMPLATES.read_text())
    assert load_instruction_templates()["brain"] == on_disk["brain"]
    expected = "72-year-old female, mild cognitive impairment; follow-up after 3.1 years"
    assert BuildInstruction("brain")(BRAIN) == expected
    assert BuildInstruction("plant")({"interval_hours": 36}) == "Komatsuna plant, top view; growth over 36 hours"


def test_custom_template_dict_sets_the_wording():
    custom = {
        "brain": {
            "description": "Scan of a {sex} patient aged {age:d} ({diagnosis})",
            "progression": "predict {interval_years:.2f} y later",
            "separator": " -> ",
            "value_maps": {"sex": {"F": "woman", "M": "man"}, "diagnosis": {"AD": "dementia"}},
        }
    }
    b = BuildInstruction("brain", custom)
    assert b.fields == ["sex", "age", "diagnosis", "interval_years"]
    assert b({**BRAIN, "age": "71.6"}) == "Scan of a woman patient aged 72 (MCI) -> predict 3.14 y later"
    # a single template (no kind level) works too, and numbers given as strings are converted
    single = {"description": "{hours:g} h plant", "progression": "grow {delta:.0f} h"}
    assert BuildInstruction(templates=single)({"hours": "12", "delta": 24.2}) == "12 h plant grow 24 h"
    assert template_fields(single) == ["hours", "delta"]


def test_template_file_and_dict_transform(tmp_path):
    path = tmp_path / "wording.json"
    path.write_text(json.dumps({"plant": {"description": "plant", "progression": "+{hours:g} h", "separator": ", "}}))
    t = BuildInstructiond("plant", str(path))
    assert t({"hours": np.float64(5.0)})["text"] == "plant, +5 h"
    # an existing datalist text is kept unless overwrite=True
    assert t({"hours": 5, "text": "given"})["text"] == "given"
    assert BuildInstructiond("plant", str(path), overwrite=True)({"hours": 5, "text": "given"})["text"] == "plant, +5 h"
    # fields can come from an image's metadata
    img = MetaTensor(torch.zeros(1, 2, 2), meta={"hours": torch.tensor(7.0)})
    out = BuildInstructiond("plant", str(path), metadata_key="image", output_key="caption")({"image": img})
    assert out["caption"] == "plant, +7 h"


def test_missing_and_bad_fields_raise_naming_the_field():
    b = BuildInstruction("brain")
    for field in BRAIN:
        meta = {k: v for k, v in BRAIN.items() if k != field}
        with pytest.raises(ValueError, match=f"requires field '{field}'"):
            b(meta)
    with pytest.raises(ValueError, match="requires field 'age'"):
        b({**BRAIN, "age": float("nan")})
    with pytest.raises(ValueError, match="unknown diagnosis label 'Pick'"):
        b({**BRAIN, "diagnosis": "Pick"})
    with pytest.raises(ValueError, match="'interval_years' must be numeric"):
        b({**BRAIN, "interval_years": "soon"})
    with pytest.raises(ValueError, match="kind 'mouse'"):
        BuildInstruction("mouse")
    with pytest.raises(FileNotFoundError, match="missing.json"):
        BuildInstruction("brain", "missing.json")
    # allow_missing_keys: no text instead of an error
    assert "text" not in BuildInstructiond("brain", allow_missing_keys=True)({"age": 70})
