"""Table 1 end to end at tiny size (plant cohort, the shipped IGG autoencoder, IGG's stage 2 and both VDMs trained for
one epoch): the files, their structure and the metric identities. Which model wins is not asserted."""

import json
import math

import pytest
import torch
from torch import nn

from monai_igg.evaluation.__main__ import main
from monai_igg.evaluation.table1 import TABLE1_COLUMNS, run_table1


class PooledFeatures(nn.Module):
    """A small deterministic stand-in for InceptionV3 (``{"pool", "logits"}`` of ``(N, C, H, W)``): block means
    and their squares, and softmax-able logits, so that the table runs in seconds."""

    def forward(self, images, data_range=1.0):
        x = images.mean(1, keepdim=True) / data_range
        f = torch.nn.functional.adaptive_avg_pool2d(x, 4).flatten(1)
        return {"pool": torch.cat([f, f**2], 1), "logits": 4.0 * f[:, :5]}


# a few LDDMM iterations and one VDM epoch: the test checks the plumbing and the identities, not the models
TINY = {"datasets": ["plant"], "num_samples": 2, "max_pairs": 3, "max_epochs": 1, "num_inference_steps": 3,
        "dose_templates": 1, "extractor": PooledFeatures(), "device": "cpu",
        "register_kwargs": {"sigma": 0.05, "max_iter": 10}}


@pytest.mark.slow
def test_table1_end_to_end(tmp_path):
    table = run_table1(tmp_path, **TINY)
    assert (tmp_path / "table1.json").is_file() and (tmp_path / "fig3_plant.png").stat().st_size > 0
    assert (tmp_path / "band_reliability_plant.png").is_file()
    on_disk = json.loads((tmp_path / "table1.json").read_text())
    assert set(on_disk["datasets"]) == {"plant"} and on_disk["settings"]["seed"] == 0
    d = table["datasets"]["plant"]
    assert d["pairs"] == 3 and d["samples_per_pair"] == 2
    assert set(d["vdm"]) == {"VDM", "VDM-residual"} and all(v["epochs"] == 1 for v in d["vdm"].values())
    assert d["vdm"]["VDM-residual"]["residual"] is True and d["vdm"]["VDM"]["residual"] is False
    assert d["igg"]["epochs"] == 1 and d["igg"]["loaded"] is False and d["igg"]["wall_time_s"] > 0
    assert set(d["models"]) == {"IGG", "VDM", "VDM-residual"}
    assert all(r["train_wall_time_s"] > 0 for r in d["models"].values())  # each stage 2 timed in this process
    for model, row in d["models"].items():
        for key, _ in TABLE1_COLUMNS:
            assert key in row, (model, key)
        assert row["fid"] >= 0 and math.isfinite(row["fid"]) and len(row["fid_per_frame"]) == d["num_frames"]
        assert row["sequence_frechet"] >= 0
        assert -1 <= row["ssim"] <= 1 and 0 <= row["topology_error_rate"] <= 1
        cover = row["band_coverage"]
        assert cover["ks"] == [1.0, 2.0, 3.0] and all(0 <= c <= 1 for c in cover["coverage"])
        assert cover["coverage"] == sorted(cover["coverage"])  # a wider band covers at least as much
        assert row["is"] >= 1.0 - 1e-6  # exp(KL) >= 1
    # frame 0 is the template for every model: its per-frame SSIM against the truth is 1
    for row in d["models"].values():
        assert row["ssim_per_frame"][0] == pytest.approx(1.0, abs=1e-5)
    # each band is calibrated on the validation split: its subjects are the validation subjects, none of the test
    datalist = json.loads(next((tmp_path / "data" / "plant").rglob("datalist.json")).read_text())
    split_subjects = {k: {str(i["subject"]) for i in datalist[k]} for k in ("validation", "test")}
    for row in d["models"].values():
        cal = row["band_calibration"]
        assert cal["split"] == "validation" and cal["subjects"]
        assert set(cal["subjects"]) <= split_subjects["validation"]
        assert not set(cal["subjects"]) & split_subjects["test"]
        assert row["band_coverage_calibrated"]["calibrated"] and 0 <= row["band_coverage_2sd_calibrated"] <= 1
        assert row["diversity"]["pairwise_rms"] >= 0 and row["diversity_ratio"] is not None
        assert row["dose_rho_CN"] is None and row["dose_rho_AD"] is None  # the plant cohort has no diagnoses
    assert d["models"]["IGG"]["folding_fraction"] is not None and d["models"]["VDM"]["folding_fraction"] is None
    assert d["models"]["IGG"]["template_ssim"] == d["models"]["VDM"]["template_ssim"]
    # the true sequences are deformations of the template: the persistent masks keep its topology
    assert d["self_checks"]["topology_error_rate_truth"] == 0.0
    # the metric identities on the table's own data
    checks = d["self_checks"]
    assert checks["fid_real_vs_real"] == pytest.approx(0.0, abs=1e-3)
    assert checks["fid_igg_vs_igg"] == pytest.approx(0.0, abs=1e-3)
    assert abs(checks["kid_real_vs_real"]) < 1e-3
    md = (tmp_path / "table1.md").read_text()
    assert "| plant | IGG |" in md and "| plant | VDM |" in md and "| plant | VDM-residual |" in md
    assert "n/a" in md  # the VDMs have no folding
    # a second run reuses the trained models and the caches
    again = run_table1(tmp_path, **TINY)["datasets"]["plant"]
    assert again["igg"]["loaded"] is True and all(v["loaded"] is True for v in again["vdm"].values())


def test_cli_rejects_an_unknown_dataset(tmp_path, capsys):
    assert main(["table1", "--output_dir", str(tmp_path), "--datasets", "mouse"]) == 2
    assert "mouse" in capsys.readouterr().err
