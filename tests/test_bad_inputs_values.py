"""Impossible values are refused where they enter, naming the input, its range and the value given.

One table: ``(id, call, expected exception or None, message regex)``; ``call`` takes a scratch folder. A row
with ``None`` proves that valid values still work (its ``call`` asserts the result). The next probe is one
line: add a row.
"""

from __future__ import annotations

import functools
import json
import re
from pathlib import Path
from unittest import mock

import pytest
import torch

from monai_igg.data.datalist import load_datalist_splits, load_longitudinal_datalist, write_datalist
from monai_igg.data.oasis import oasis_datalist, read_sessions_csv
from monai_igg.geodesic import FluidMetric, NonFiniteError, register
from monai_igg.networks.covariates import DEFAULT_COVARIATES, covariates_to_tensor
from monai_igg.transforms import instruction_parser
from monai_igg.transforms.instruction_parser import parse_instruction

S = (16, 16)
INF, NAN = float("inf"), float("nan")
GOOD = "A 75-year-old woman with AD, 4 years later"
GOOD_PARSED = {"age": 75.0, "sex": "F", "diagnosis": "AD", "interval_years": 4.0}


# ------------------------------------------------------------------------------------------------ helpers
def _expect_eq(got, expected):
    assert got == expected, got


def _cov(covariates, batch_size=1):
    return covariates_to_tensor(DEFAULT_COVARIATES, covariates, batch_size)


def _expect_cov(covariates, expected):
    got = _cov(covariates)
    assert torch.allclose(got, torch.tensor([expected]), equal_nan=True), got


def _entry(tmp, subject="s1", source="a0", target="a1", **kw):
    e = {"source": f"{subject}/{source}.nii.gz", "target": f"{subject}/{target}.nii.gz", "subject": subject,
         "age": 70.0, "sex": "F", "diagnosis": "CN", "interval_years": 2.0}
    e.update(kw)
    return e


def _datalist(tmp, *entries):
    """Load a datalist of ``entries`` (paths relative to ``tmp``, files not required)."""
    path = Path(tmp) / "datalist.json"
    path.write_text(json.dumps({"task": "brain", "training": list(entries)}))
    return load_longitudinal_datalist(path, check_files=False)


def _latin1_splits(tmp):
    path = Path(tmp) / "latin1.json"
    text = json.dumps({"description": "é", "training": [_entry(tmp)]}, ensure_ascii=False)
    path.write_bytes(text.encode("latin-1"))
    return load_datalist_splits(path, check_files=False)


def _valid_datalist(tmp):
    # a subject's chain a0 -> a1 -> a2: the ages agree with the intervals (72 + 2 = 74)
    out = _datalist(tmp, _entry(tmp, age=72.0), _entry(tmp, source="a1", target="a2", age=74.0, interval_years=1.0))
    assert [e["age"] for e in out] == [72.0, 74.0]
    path = write_datalist(Path(tmp) / "dl.json", [_entry(tmp)])
    assert load_datalist_splits(path, check_files=False)["training"][0]["age"] == 70.0


OASIS_HEADER = "OASISID,MR ID,days_to_visit,Age,M/F,dx1,T1w\n"
ROW1 = "S1,S1_MR_d0000,0,70,F,CN,a.nii.gz\n"
ROW2 = "S1,S1_MR_d0400,400,71.1,F,MCI,b.nii.gz\n"


def _sessions(tmp, text, datalist=False):
    csv = Path(tmp) / "sessions.csv"
    csv.write_text(OASIS_HEADER + text)
    if datalist:
        return oasis_datalist(csv, tmp, Path(tmp) / "out.json", fractions=(1.0, 0.0, 0.0), check_files=False)
    return read_sessions_csv(csv)


def _collapsed_scan_only():
    """40 kB of whitespace runs parse as their collapsed form, and the patterns only ever see that form."""
    long = "A 75-year-old   woman\twith AD,\n4" + " \t\n" * 13_334 + "years later"
    seen = []
    real = instruction_parser._Scan.__init__

    def spy(self, text):
        seen.append(len(text))
        real(self, text)

    with mock.patch.object(instruction_parser._Scan, "__init__", spy):
        got = parse_instruction(long)
    # the property, not the time: the scanning never meets the input's length, only the bounded collapsed text
    assert len(long) > 40_000 and seen and max(seen) <= instruction_parser.MAX_INSTRUCTION_CHARS
    assert got == parse_instruction(re.sub(r"\s+", " ", long)) == GOOD_PARSED


@functools.lru_cache(maxsize=1)
def _sampler():
    """The smallest sampler of tests/test_sampler.py (untrained; the rows fail before any denoising)."""
    from monai_igg.engines.sampler import IGGSampler
    from monai_igg.networks.autoencoder import NeurEPDiffAutoencoder
    from monai_igg.networks.diffusion import LatentGeodesicDiffusion

    torch.manual_seed(0)
    ae = NeurEPDiffAutoencoder(2, 1, latent_channels=2, downsample=4, num_steps=3, metric=FluidMetric(2.0, 1.0, 3),
                               fno_modes=2, fno_width=4, fno_layers=1, channels=(8, 8))
    net = LatentGeodesicDiffusion(2, 2, 4, (4, 4), S, text_embed_dim=4, cross_attention_dim=8,
                                  covariates=DEFAULT_COVARIATES[:2], channels=(8, 8),
                                  attention_levels=(False, True), num_head_channels=8, norm_num_groups=8,
                                  num_train_timesteps=20)
    return IGGSampler(ae.eval(), net.eval(), None, progress=False, clip_latents=None)


def _blob():
    x = torch.linspace(-1, 1, S[0])
    return torch.exp(-(x[:, None] ** 2 + x[None] ** 2) / 0.2)[None]


def _sample(template=None, **kw):
    return _sampler().sample(_blob() if template is None else template, num_samples=1, num_inference_steps=1, **kw)


def _nan_template():
    t = _blob()
    t[0, 3, 3] = NAN
    return t


def _valid_sample():
    res = _sample(covariates={"age": 75.0, "interval_years": 4.0})
    assert res.images.shape == (1, 4, 1, *S) and torch.isfinite(res.images).all()


def _register(alpha, gamma=1.0, **kw):
    src = _blob()[None]
    return register(src, torch.roll(src, 1, -1), FluidMetric(alpha, gamma, 3), max_iter=2, **kw)


# ------------------------------------------------------------------------------------------------ the table
NOT_V0_INIT = r"^(?!.*v0_init)"  # the message must not blame a v0_init that was never given
ROWS = [
    # instruction parser
    ("parse-age-negative", lambda t: parse_instruction("A -5-year-old man"), ValueError,
     r"'-5-year-old' is not a possible age: 'age' must be >= 0 and <= 130 years, got -5"),
    ("parse-age-300", lambda t: parse_instruction("A 300-year-old man"), ValueError,
     r"'age' must be >= 0 and <= 130 years, got 300"),
    ("parse-interval-negative", lambda t: parse_instruction("75 yo, -2 years later"), ValueError,
     r"'-2 years' is not a follow-up interval: 'interval_years' must be >= 0 and <= 130 years, got -2"),
    ("parse-interval-1e308", lambda t: parse_instruction("75 yo man, after 1e308 years"), ValueError,
     r"'interval_years' must be >= 0 and <= 130 years, got 1e\+308"),
    ("parse-interval-1e999", lambda t: parse_instruction("a 75-year-old woman, 1e999 years later"), ValueError,
     r"'1e999 years' is not a follow-up interval: 'interval_years' must be >= 0 and <= 130 years, got inf"),
    ("parse-plant-interval-inf", lambda t: parse_instruction("growth over 1e999 hours", task="plant"), ValueError,
     r"'interval_hours' must be >= 0 and <= 1\.13958e\+06 hours \(130 years\), got inf"),
    ("parse-too-long", lambda t: parse_instruction("75 yo man " + "word " * 500), ValueError,
     r"instruction has 2509 characters .* MAX_INSTRUCTION_CHARS = 2000"),
    ("parse-valid", lambda t: _expect_eq(parse_instruction(GOOD), GOOD_PARSED), None, None),
    ("parse-whitespace-runs-40kB", lambda t: _collapsed_scan_only(), None, None),
    # covariates_to_tensor
    ("cov-age-bool", lambda t: _cov({"age": True}), ValueError, r"covariate 'age'.*True.*a bool"),
    ("cov-age-300", lambda t: _cov({"age": 300}), ValueError,
     r"covariate 'age' must be >= 0 and <= 130 years, got 300"),
    ("cov-age-negative", lambda t: _cov([{"age": -5}]), ValueError, r"'age' must be >= 0 and <= 130 years, got -5"),
    ("cov-age-inf-tensor", lambda t: _cov(torch.tensor([[1.0, INF, NAN, NAN]])), ValueError,
     r"covariate 'age' must be >= 0 and <= 130 years, got inf"),
    ("cov-interval-negative", lambda t: _cov({"interval_years": -2}), ValueError,
     r"covariate 'interval_years' must be >= 0 and <= 130 years, got -2"),
    ("cov-interval-1e308", lambda t: _cov({"interval": 1e308}), ValueError, r"'interval_years' .* got 1e\+308"),
    ("cov-bool-tensor", lambda t: _cov(torch.tensor([[True, True, False, False]])), ValueError, r"boolean"),
    ("cov-valid", lambda t: _expect_cov({"age": 75, "interval_years": 4, "sex": "F", "diagnosis": "AD"},
                                        [4.0, 75.0, 0.0, 2.0]), None, None),
    ("cov-valid-missing", lambda t: _expect_cov({"age": NAN, "interval_years": None}, [NAN] * 4), None, None),
    # datalist loader
    ("datalist-age-bool", lambda t: _datalist(t, _entry(t, age=True)), ValueError,
     r"entry 0 \(subject 's1'\): 'age' must be a number, got True"),
    ("datalist-age-negative", lambda t: _datalist(t, _entry(t, age=-5)), ValueError,
     r"'age' must be >= 0 and <= 130 years, got -5"),
    ("datalist-age-300", lambda t: _datalist(t, _entry(t, age=300)), ValueError, r"'age' must be .* got 300"),
    ("datalist-interval-1e308", lambda t: _datalist(t, _entry(t, interval_years=1e308)), ValueError,
     r"'interval_years' must be >= 0 and <= 130 years, got 1e\+308"),
    ("datalist-two-sexes", lambda t: _datalist(t, _entry(t), _entry(t, target="a2", sex="M")), ValueError,
     r"subject 's1' has sex 'F' in entry 0 but 'M' in entry 1"),
    ("datalist-ages-backwards", lambda t: _datalist(t, _entry(t, age=72.0), _entry(t, source="a1", target="a2",
                                                                                     age=70.0)), ValueError,
     r"subject 's1': scan .*a1\.nii\.gz' is at age 74 as the 'target' of entry 0 but at age 70 as the 'source' "
     r"of entry 1.*ages run backwards"),
    ("datalist-target-is-source", lambda t: _datalist(t, _entry(t, target="a0")), ValueError,
     r"'target' is the 'source' image itself .*a0\.nii\.gz'\) over 'interval_years' = 2"),
    ("datalist-latin1-splits", _latin1_splits, ValueError,
     r"datalist '.*latin1\.json' is not UTF-8 text .* must be UTF-8 encoded JSON"),
    ("datalist-valid", _valid_datalist, None, None),
    # OASIS converter
    ("oasis-age-300", lambda t: _sessions(t, ROW1.replace(",70,", ",300,")), ValueError,
     r"line 2, column 'Age': must be >= 0 and <= 130 years, got '300'"),
    ("oasis-two-sexes", lambda t: _sessions(t, ROW1 + ROW2.replace(",F,", ",M,")), ValueError,
     r"lines 2 and 3: subject 'S1' has sex 'F' in session 'S1_MR_d0000' but 'M'"),
    ("oasis-ages-backwards", lambda t: _sessions(t, ROW1 + ROW2.replace("71.1", "60")), ValueError,
     r"lines 2 and 3: subject 'S1' is 70 .* but 60 at the later session 'S1_MR_d0400'.*run backwards"),
    ("oasis-target-is-source", lambda t: _sessions(t, ROW1 + ROW2.replace("b.nii", "a.nii"), datalist=True),
     ValueError, r"both sessions refer to image '.*a\.nii\.gz'; a pair over 400 days needs two scans"),
    ("oasis-valid", lambda t: _expect_eq(len(_sessions(t, ROW1 + ROW2, datalist=True)["training"]), 1), None, None),
    # sampler entry
    ("sampler-template-nan", lambda t: _sample(_nan_template()), ValueError,
     r"template '<in-memory>' has 1 non-finite voxel\(s\) \(NaN or Inf\) out of 256"),
    ("sampler-template-1e30", lambda t: _sample(_blob() * 1e30), ValueError,
     r"template '<in-memory>' reaches \|value\| = 9\.\d+e\+29, beyond MAX_TEMPLATE_ABS = 1e\+06"),
    ("sampler-age-inf", lambda t: _sample(covariates={"age": INF}), ValueError,
     r"covariate 'age' must be >= 0 and <= 130 years, got inf"),
    ("sampler-age-bool", lambda t: _sample(covariates={"age": True}), ValueError, r"covariate 'age'.*a bool"),
    ("sampler-interval-negative", lambda t: _sample(covariates={"interval_years": -2.0}), ValueError,
     r"covariate 'interval_years' must be >= 0 and <= 130 years, got -2"),
    ("sampler-instruction-age-negative", lambda t: _sample(texts="A -5-year-old man"), ValueError,
     r"'age' must be >= 0 and <= 130 years, got -5"),
    ("sampler-valid", lambda t: _valid_sample(), None, None),
    # registration: an extreme metric is named as such, not as a v0_init nobody gave
    ("register-alpha-huge", lambda t: _register(1e30), NonFiniteError,
     NOT_V0_INIT + r".*from v0 = 0: the metric's `alpha`=1e\+30 .* reaches 5\.12e\+92"),
    ("register-alpha-gamma-tiny", lambda t: _register(1e-30, 1e-30), NonFiniteError,
     NOT_V0_INIT + r".*`alpha`=1e-30 \(gamma=1e-30, power=3\) .* falls to 1e-90.*use a `gamma`"),
    ("register-v0-init-kept", lambda t: _register(3.0, v0_init=torch.full((1, 2, *S), 1e30)), NonFiniteError,
     r"`v0_init` is too large or too rough"),
]


def test_every_row_has_a_unique_id():
    ids = [r[0] for r in ROWS]
    assert len(set(ids)) == len(ids)
    assert all((exc is None) == (regex is None) for _, _, exc, regex in ROWS)


@pytest.mark.parametrize("call, exc, regex", [pytest.param(*r[1:], id=r[0]) for r in ROWS])
def test_bad_input_value(call, exc, regex, tmp_path):
    if exc is None:
        call(tmp_path)
        return
    with pytest.raises(exc) as info:
        call(tmp_path)
    message = str(info.value)
    assert re.search(regex, message), message
    if exc is NonFiniteError:  # the argument named for programmatic use (the command line maps it to its option)
        assert info.value.parameter in message
