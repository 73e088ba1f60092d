"""MONAI bundles in ``bundles/``: configs, property checks, end-to-end runs, multi-GPU, resume, bad input.

Every run uses a tiny overlay (16^2 / 16^3 / 32^2 images, one epoch per stage) written next to the
test's outputs; it only replaces top-level keys, like the bundles' own ``quick.json``, so it overlays
every config file of a bundle.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import torch
from ignite.engine import Events
from monai.bundle import ConfigParser, ConfigWorkflow
from monai.bundle.config_item import ConfigComponent, ConfigExpression
from PIL import Image

from monai_igg import evaluation
from monai_igg.data.datalist import PATH_KEYS
from monai_igg.engines import bundle as glue
from monai_igg.engines.checks import check_config

ROOT = Path(__file__).resolve().parents[1]
BUNDLES_DIR = ROOT / "bundles"
BUNDLES = ("igg_brain_mri", "igg_brain_mri_3d", "igg_plant")
CONFIG_SETS = {
    "train": ["train.json"],
    "train_quick": ["train.json", "quick.json"],
    "multi_gpu": ["train.json", "multi_gpu_train.json"],
    "multi_gpu_quick": ["train.json", "multi_gpu_train.json", "quick.json"],
    "inference": ["inference.json"],
    "inference_quick": ["inference.json", "quick.json"],
    "evaluate": ["inference.json", "evaluate.json"],
    "evaluate_quick": ["inference.json", "evaluate.json", "quick.json"],
}
METADATA_KEYS = (
    "version",
    "changelog",
    "monai_version",
    "pytorch_version",
    "numpy_version",
    "required_packages_version",
    "task",
    "description",
    "authors",
    "copyright",
    "data_source",
    "intended_use",
    "network_data_format",
)
NUM_STEPS = 2  # T of the tiny overlays: every sequence has T + 1 = 3 frames


def _tiny(bundle: str) -> dict:
    """Top-level overrides that make every stage of a bundle run in seconds on a CPU."""
    size = {"igg_brain_mri": 16, "igg_brain_mri_3d": 16, "igg_plant": 32}[bundle]
    cfg = {
        "image_size": size,
        "num_steps": NUM_STEPS,
        "text_encoder_name": "none",
        "autoencoder_config": {
            "latent_channels": 2,
            "downsample": 4,
            "fno_modes": 2,
            "fno_width": 4,
            "fno_layers": 1,
            "channels": [8, 8],
            "velocity_smoothing": 1.0,
            "registration_features": False,
            "registration_iterations": 1,
        },
        "autoencoder_training": {
            "schedule": [["autoencoder", 1], ["propagator", 1], ["joint", 1]],
            "batch_size": 2,
            "lr": 0.001,
            "weight_decay": 0.0001,
            "sigma": 0.05,
            "energy_weight": 0.5,
            "eta": 1.0,
            "mse_weight": 1.0,
            "relative_weight": 0.0,
            "shooting_method": "euler",
            "flow_downsample": 1,
            "checkpoint_interval": 1,
            "n_saved": None,
            "val_interval": 3,
            "ssim_win_size": 3,
            "lr_schedule": "cosine_per_stage",
            "lr_min_factor": 0.05,
            "identity_fraction": 0.5,
        },
        "diffusion_config": {
            "cross_attention_dim": 8,
            "max_text_tokens": None,
            "channels": [8, 8],
            "attention_levels": [False, True],
            "num_res_blocks": 1,
            "num_head_channels": 8,
            "norm_num_groups": 8,
            "template_drop_prob": 0.1,
            "text_drop_prob": 0.1,
            "num_train_timesteps": 20,
            "schedule": "cosine",
            "prediction_type": "v_prediction",
            "context_to_timestep": False,
            "covariate_drop_prob": 0.5,
            # the 3D bundle's network models the change per year, as its quick configuration does
            "latent_time_covariate": "interval_years" if bundle == "igg_brain_mri_3d" else None,
        },
        "diffusion_training": {
            "max_epochs": 2,
            "batch_size": 2,
            "lr": 0.001,
            "weight_decay": 0.0,
            "ema_decay": 0.9,
            "save_interval": 1,
            "n_saved": None,
            "val_interval": 2,
            "val_num_inference_steps": 2,
            "val_image_scale": 1.0,
            "val_text_scale": 1.0,
            "grad_clip": None,
            "amp": False,
            "latent_batch_size": 4,
        },
        "sampling": {
            "scheduler": "ddim",
            "num_samples": 2,
            "num_inference_steps": 2,
            "image_scale": 1.0,
            "text_scale": 1.0,
            "confidence_samples": 4,
            "confidence_batch_size": 4,
            "batch_size": 8,
        },
        "evaluation_config": {
            "data_list_key": "test",
            "num_samples": 2,
            "max_pairs": None,
            "batch_size": 8,
            "ssim_win_size": 3,
            "data_range": 1.0,
            "shooting_method": "euler",
            "dose_covariate": "interval_years",
            "dose_values": [1.0, 3.0],
            "dose_groups": {"diagnosis": ["CN", "AD"]},
            "dose_region": "ventricles",
            "dose_samples": 1,
            "max_templates": 1,
            "plot": True,
        },
        "max_items": 2,
        "progress": False,
    }
    if bundle == "igg_plant":
        cfg["simulation"] = {
            "num_plants": 3,
            "size": "@image_size",
            "num_days": 2,
            "steps_per_day": 2,
            "hours_per_step": 8.0,
            "num_leaves": [3, 4],
            "seed": 0,
            "fractions": [0.34, 0.33, 0.33],
        }
        cfg["evaluation_config"].update(
            dose_covariate="interval_hours",
            dose_values=[8.0, 24.0],
            dose_groups=None,
            dose_region="foreground",
        )
    else:
        cfg["simulation"] = {
            "spatial_dims": "@spatial_dims",
            "size": "@image_size",
            "num_subjects": 6,
            "seed": 0,
            "num_steps": 4,
            "num_followups": [1, 1],
            "save_velocities": bundle == "igg_brain_mri",
            "fractions": [0.5, 0.25, 0.25],
        }
    return cfg


def _configs(bundle: str, *names: str) -> list[str]:
    return [str(BUNDLES_DIR / bundle / "configs" / n) for n in names]


def _overlay(path: Path, content: dict) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(content, indent=1))
    return str(path)


def _cause_chain(err: BaseException) -> list[BaseException]:
    out = []
    while err is not None and err not in out:
        out.append(err)
        err = err.__cause__ or err.__context__
    return out


def _workflow(bundle: str, files: list[str], workflow_type: str = "train", run_id: str = "run", **override):
    wf = ConfigWorkflow(
        config_file=files,
        workflow_type=workflow_type,
        run_id=run_id,
        logging_file=False,
        meta_file=str(BUNDLES_DIR / bundle / "configs" / "metadata.json"),
        bundle_root=str(BUNDLES_DIR / bundle),
        **override,
    )
    wf.initialize()
    return wf


@pytest.fixture(scope="session")
def shared_data(tmp_path_factory):
    """One folder per bundle for the simulated tiny cohorts (generated once, reused by the cache)."""
    return tmp_path_factory.mktemp("bundle_data")


# --------------------------------------------------------------------------------------------------
# configs
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bundle", BUNDLES)
def test_bundle_layout_and_metadata(bundle):
    root = BUNDLES_DIR / bundle
    for rel in (
        "LICENSE",
        "docs/README.md",
        "docs/data_license.txt",
        "configs/logging.conf",
        "configs/metadata.json",
        *[f"configs/{n}" for s in CONFIG_SETS.values() for n in s],
    ):
        assert (root / rel).is_file(), f"{bundle} lacks {rel}"
    meta = json.loads((root / "configs" / "metadata.json").read_text())
    missing = [k for k in METADATA_KEYS if k not in meta]
    assert not missing, f"{bundle} metadata lacks {missing}"
    assert meta["version"] in meta["changelog"]
    assert {"inputs", "outputs"} <= set(meta["network_data_format"])
    # MONAI 1.6 refuses logging configs that name non-logging classes or call code through args=
    from monai.bundle import workflows

    if hasattr(workflows, "_reject_executable_logging_config"):
        workflows._reject_executable_logging_config(str(root / "configs" / "logging.conf"))
    # the MNI notice travels with the brain bundles (their default data derive from the template)
    notice = (root / "docs" / "data_license.txt").read_text()
    if "brain" in bundle:
        assert "McConnell Brain Imaging Centre" in notice
    # every file of the bundle stays far below the model-zoo limit of 25 MB
    assert all(p.stat().st_size < 25 * 2**20 for p in root.rglob("*") if p.is_file())


@pytest.mark.parametrize("bundle", BUNDLES)
@pytest.mark.parametrize("config_set", sorted(CONFIG_SETS))
def test_every_config_parses(bundle, config_set):
    files = _configs(bundle, *CONFIG_SETS[config_set])
    parser = ConfigParser()
    parser.read_config(files)
    parser.read_meta(str(BUNDLES_DIR / bundle / "configs" / "metadata.json"))
    parser.parse()
    # every reference of every item resolves (without running or instantiating anything)
    for key in parser.get():
        if key != "_meta_":
            parser.get_parsed_content(key, instantiate=False, eval_expr=False)
    for item in parser.ref_resolver.items.values():
        if isinstance(item, ConfigComponent):
            assert item.resolve_module_name() is not None, item.get_config()
        elif isinstance(item, ConfigExpression) and isinstance(item.get_config(), str):
            expr = item.get_config()[1:]
            if not ConfigExpression.is_import_statement(item.get_config()):
                compile(re.sub(r"@[\w#]+", "ref", expr), item.get_id(), "eval")  # valid Python
    run_ids = {
        "train": ("training", "train_autoencoder", "train_diffusion", "initialize"),
        "multi": ("training", "initialize", "finalize"),
        "inference": ("inference", "initialize"),
        "evaluate": ("evaluate", "inference", "initialize"),
    }
    for prefix, ids in run_ids.items():
        if config_set.startswith(prefix):
            assert all(i in parser for i in ids), (config_set, [i for i in ids if i not in parser])
    # the pre-flight key check of `initialize` passes on the files as shipped (an overlay that references a
    # section the run does not read whole would make it flag that section's other keys)
    check_config(parser=parser)


# The model zoo's 20240725 metadata schema (MONAI-extra-test-data release 0.8.1, the file every zoo
# bundle's "schema" points at), shipped so the check runs offline; see tests/data/README.md.
ZOO_SCHEMA = Path(__file__).parent / "data" / "meta_schema_20240725.json"


@pytest.mark.parametrize("bundle", BUNDLES)
def test_metadata_validates_against_the_model_zoo_schema(bundle, tmp_path):
    from monai.bundle import verify_metadata

    meta_file = BUNDLES_DIR / bundle / "configs" / "metadata.json"
    meta = json.loads(meta_file.read_text())
    assert meta["schema"].endswith("/meta_schema_20240725.json"), meta["schema"]
    schema = tmp_path / "schema.json"  # an existing file: verify_metadata does not download
    schema.write_bytes(ZOO_SCHEMA.read_bytes())
    verify_metadata(meta_file=str(meta_file), filepath=str(schema))
    # the check is real: metadata without a required key, or a tensor with a bad shape type, fail it
    for broken in ({k: v for k, v in meta.items() if k != "numpy_version"},
                   {**meta, "network_data_format": {"inputs": {"image": {"type": "image"}}, "outputs": {}}}):
        bad = tmp_path / "metadata.json"
        bad.write_text(json.dumps(broken))
        with pytest.raises(ValueError, match="Failed validating"):
            verify_metadata(meta_file=str(bad), filepath=str(schema))


@pytest.mark.parametrize("bundle", BUNDLES)
def test_run_id_run_is_the_default_of_every_config(bundle):
    """Like every zoo bundle, ``run`` is the run id of each config; the named ids stay as aliases."""
    for name, alias in (("train.json", "training"), ("inference.json", "inference"), ("evaluate.json", "evaluate")):
        cfg = json.loads((BUNDLES_DIR / bundle / "configs" / name).read_text())
        assert cfg["run"] == f"$@{alias}", (bundle, name)
        assert alias in cfg


def test_bundles_share_one_structure():
    """The 3D and plant bundles are the 2D bundle with other values: same keys, same run ids."""

    def keys(cfg, prefix=""):
        out = set()
        for k, v in cfg.items():
            out.add(prefix + k)
            if isinstance(v, dict) and "_target_" not in v and k not in ("simulation", "evaluation_config"):
                out |= keys(v, prefix + k + "#")
        return out

    # what only the 3D brain bundle does: a raw scan as --template, futures written on its own grid; its quick
    # configuration refines the stage-2 latents (the others' latent_refinement is null)
    own = {("igg_brain_mri_3d", "inference.json"): {"native_template", "native_generate", "taper_mm"},
           ("igg_brain_mri_3d", "quick.json"): {"latent_refinement#iterations", "latent_refinement#history_size"}}
    for name in ("train.json", "inference.json", "evaluate.json", "multi_gpu_train.json", "quick.json"):
        ref = keys(json.loads((BUNDLES_DIR / BUNDLES[0] / "configs" / name).read_text()))
        for b in BUNDLES[1:]:
            got = keys(json.loads((BUNDLES_DIR / b / "configs" / name).read_text()))
            extra = own.get((b, name), set())
            assert extra <= got and got - extra == ref, (b, name, sorted(got ^ ref))


def test_multi_gpu_overlay_follows_the_model_zoo_pattern():
    for b in BUNDLES:
        mg = json.loads((BUNDLES_DIR / b / "configs" / "multi_gpu_train.json").read_text())
        for stage in ("train", "diffusion"):
            assert "DistributedDataParallel" in mg[f"{stage}#network"]
            assert mg[f"{stage}#sampler"]["_target_"] == "DistributedSampler"
            assert mg[f"{stage}#dataloader#shuffle"] is False
        assert "get_rank() == 0" in mg["train#trainer#checkpoint_dir"]
        assert "get_rank() == 0" in mg["train#trainer#tensorboard_dir"]
        assert "get_rank() == 0" in mg["diffusion#trainer#checkpoint_dir"]
        # validation is split over the ranks too, and ranks > 0 log warnings only
        for key in ("validate#dataloader", "diffusion#val_dataloader"):
            assert "DistributedSampler" in mg[key], key
        assert any("quiet_other_ranks" in x for x in mg["initialize"])
        assert "init_distributed" in mg["initialize"][0] and "destroy_distributed" in mg["finalize"][-1]


# --------------------------------------------------------------------------------------------------
# property checks, pre-flight checks
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bundle", BUNDLES)
def test_train_property_check(bundle, tmp_path, shared_data):
    """MONAI's train properties exist and resolve (the stage-1 trainer is built on the simulated cohort)."""
    tiny = _overlay(tmp_path / "tiny.json", _tiny(bundle))
    wf = _workflow(
        bundle,
        _configs(bundle, "train.json") + [tiny],
        "train",
        output_dir=str(tmp_path / "out"),
        simulation_dir=str(shared_data / bundle),
    )
    assert wf.check_properties() == []
    trainer = wf.trainer  # the MONAI property train#trainer: the stage-1 trainer
    assert type(trainer).__name__ == "Stage1Trainer"
    assert trainer.state.max_epochs == 3 == wf.max_epochs
    assert len(wf.train_dataset) > 0
    # the cohort was generated on demand into the configured cache folder
    assert (shared_data / bundle / "datalist.json").is_file()


def test_missing_file_fails_before_training(tmp_path, shared_data):
    bundle = "igg_brain_mri"
    tiny = _overlay(tmp_path / "tiny.json", _tiny(bundle))
    files = _configs(bundle, "train.json") + [tiny]
    _workflow(
        bundle, files, "train", output_dir=str(tmp_path / "ok"), simulation_dir=str(shared_data / bundle)
    )
    doc = json.loads((shared_data / bundle / "datalist.json").read_text())
    missing = tmp_path / "gone" / "ses-1.nii.gz"
    for split in ("training", "validation", "test"):
        for e in doc.get(split, []):
            for k in PATH_KEYS:  # every file key, so that only the planted one is missing
                if k in e:
                    e[k] = str(shared_data / bundle / e[k])
    doc["validation"][0]["target"] = str(missing)
    bad = tmp_path / "bad_datalist.json"
    bad.write_text(json.dumps(doc))
    out = tmp_path / "out"
    with pytest.raises(Exception) as info:
        _workflow(bundle, files, "train", output_dir=str(out), datalist=str(bad))
    err = [e for e in _cause_chain(info.value) if isinstance(e, FileNotFoundError)]
    assert err and str(missing) in str(err[0])
    assert not (out / "models").exists()  # nothing trained, no checkpoint folder


def test_unwritable_output_dir_fails_with_that_message(tmp_path, shared_data):
    bundle = "igg_brain_mri"
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")  # a path under a regular file is unwritable, even for root
    tiny = _overlay(tmp_path / "tiny.json", _tiny(bundle))
    with pytest.raises(Exception) as info:
        _workflow(
            bundle,
            _configs(bundle, "train.json") + [tiny],
            "train",
            output_dir=str(blocker / "out"),
            simulation_dir=str(shared_data / bundle),
        )
    err = [e for e in _cause_chain(info.value) if isinstance(e, PermissionError)]
    assert (
        err
        and "no write access to the output directory" in str(err[0])
        and str(blocker / "out") in str(err[0])
    )


def test_glue_helpers(tmp_path):
    assert evaluation.spearman([1, 2, 3, 4], [10, 20, 30, 45]) == pytest.approx(1.0)
    assert evaluation.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert evaluation.spearman([1, 2, 2, 3], [1, 3, 2, 4]) == pytest.approx(
        0.9486833, abs=1e-6
    )  # ties: average ranks
    assert np.isnan(evaluation.spearman([1, 1, 1], [1, 2, 3]))
    detjac = torch.ones(2, 1, 4, 4)
    detjac[1, :, :2] = 2.0
    region = torch.zeros(2, 1, 4, 4)
    region[:, :, :2] = 1.0
    assert evaluation.region_expansion(detjac, region).tolist() == [1.0, 2.0]
    assert glue.rank_zero_first(lambda a, b=0: a + b, 1, b=2) == 3
    with pytest.raises(PermissionError, match="no write access"):
        f = tmp_path / "f"
        f.write_text("")
        glue.check_output_dir(f / "sub")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        glue.check_datalist(tmp_path / "none.json")
    with pytest.raises(ValueError, match="no 'training' list"):
        (tmp_path / "d.json").write_text(json.dumps({"test": []}))
        glue.check_datalist(tmp_path / "d.json")
    with pytest.raises(ValueError, match="inference needs inputs"):
        glue.inference_items(None)
    with pytest.raises(FileNotFoundError, match="missing.nii.gz"):
        glue.inference_items(template=tmp_path / "missing.nii.gz")


# --------------------------------------------------------------------------------------------------
# end to end through `python -m monai.bundle run` (2D brain)
# --------------------------------------------------------------------------------------------------
def _bundle_cli(run_id: str, files: list[str], cwd: Path = ROOT, torchrun: bool = False, **override) -> str:
    cmd = [sys.executable]
    if torchrun:
        cmd += ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"]
    cmd += ["-m", "monai.bundle", "run", run_id, "--config_file", str(files)]
    for k, v in override.items():
        cmd += [f"--{k}", str(v)]
    env = dict(
        os.environ,
        PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
        OMP_NUM_THREADS="1",
        HF_HUB_OFFLINE="1",
        TRANSFORMERS_OFFLINE="1",
    )
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"{run_id} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}"
    return proc.stdout + proc.stderr


@pytest.fixture(scope="session")
def trained_2d(tmp_path_factory, shared_data):
    """The tiny 2D brain bundle trained through the CLI (both stages, MiniLM text encoder)."""
    tmp = tmp_path_factory.mktemp("bundle_2d")
    bundle = "igg_brain_mri"
    tiny = _overlay(tmp / "tiny.json", dict(_tiny(bundle), text_encoder_name="minilm"))
    out = tmp / "out"
    log = _bundle_cli(
        "run",  # the model zoo's default run id, an alias of "training"
        _configs(bundle, "train.json") + [tiny],
        bundle_root=BUNDLES_DIR / bundle,
        output_dir=out,
        simulation_dir=shared_data / bundle,
    )
    return {"tiny": tiny, "out": out, "log": log, "bundle": bundle, "dataset_dir": shared_data / bundle}


def _check_sequence_outputs(folder: Path, spatial: tuple, channels: int) -> None:
    frames = NUM_STEPS + 1
    montage = sorted(folder.glob("sample*_montage.png"))
    assert montage and all(Image.open(p).size[0] > 0 for p in montage)
    gif = Image.open(sorted(folder.glob("sample*.gif"))[0])
    assert gif.n_frames == frames
    assert Image.open(folder / "confidence.png").size[0] > 0
    if channels == 1:
        img = nib.load(str(sorted(folder.glob("sample*_images.nii.gz"))[0])).get_fdata()
        det = nib.load(str(sorted(folder.glob("sample*_detjac.nii.gz"))[0])).get_fdata()
        assert img.size == frames * int(np.prod(spatial)) and np.isfinite(img).all()
        assert det.size == frames * int(np.prod(spatial)) and (det > 0).all()
        tmpl = nib.load(str(folder / "template.nii.gz")).get_fdata()
        assert tmpl.size == int(np.prod(spatial))
        for key in ("mean", "std", "lower", "upper"):
            band = nib.load(str(folder / f"confidence_{key}_images.nii.gz")).get_fdata()
            assert band.size == frames * int(np.prod(spatial)) and np.isfinite(band).all()


def _check_report(folder: Path) -> dict:
    rep = json.loads((folder / "report.json").read_text())
    md = (folder / "report.md").read_text()
    assert "# IGG evaluation report" in md and "Dose-response" in md
    g, gen = rep["geodesic"], rep["generation"]
    assert len(g["per_step"]["velocity_mae"]) == NUM_STEPS + 1 and g["per_step"]["velocity_mae"][0] == 0.0
    assert all(np.isfinite(v) for v in g["mean"].values())
    assert -1.0 <= gen["ssim_mean_sample"] <= 1.0 and -1.0 <= gen["ssim_template"] <= 1.0
    assert 0.0 <= gen["fraction_samples_without_folding"] <= 1.0
    assert f"{gen['ssim_mean_sample']:.4f}" in md
    assert rep["dose_response"]["groups"] and (folder / "geodesic_error.png").is_file()
    assert (folder / "dose_response.png").is_file()
    _check_dose_report(rep["dose_response"])
    return rep


def _check_dose_report(dose: dict) -> None:
    """Every summary of the dose-response section is recomputed from its own cells (scipy for the ranks)."""
    from scipy.stats import spearmanr

    cells, values = dose["cells"], dose["values"]
    n_templates = dose["templates"]
    assert len(cells) == n_templates * len(values) * len(dose["groups"])
    for name, grp in dose["groups"].items():
        sel = [c for c in cells if (str(c["group"]) if c["group"] is not None else "all") == name]
        means = [np.mean([c["response"] for c in sel if c["dose"] == v]) for v in values]
        np.testing.assert_allclose(grp["mean_response_per_value"], means, rtol=1e-6)
        pooled = spearmanr([c["dose"] for c in sel], [c["response"] for c in sel]).statistic
        if np.isfinite(pooled):
            assert grp["spearman"] == pytest.approx(pooled, abs=1e-9)
        if "ground_truth_per_value" in grp:
            truth = [np.mean([c["ground_truth"] for c in sel if c["dose"] == v]) for v in values]
            np.testing.assert_allclose(grp["ground_truth_per_value"], truth, rtol=1e-6)
    if "compared_groups" in dose:
        lo, hi = dose["compared_groups"]
        resp = {(c["template"], c["dose"], str(c["group"])): c["response"] for c in cells}
        above = [resp[(t, v, hi)] > resp[(t, v, lo)] for t in range(n_templates) for v in values]
        assert dose["last_group_above_first_fraction"] == pytest.approx(np.mean(above))
    if "ground_truth" in dose:
        err = np.mean([abs(c["response"] - c["ground_truth"]) for c in cells])
        assert dose["ground_truth"]["mean_absolute_error"] == pytest.approx(err)


@pytest.mark.slow
def test_cli_training_inference_evaluate(trained_2d, tmp_path):
    out, bundle = trained_2d["out"], trained_2d["bundle"]
    from monai_igg.engines.stage1 import load_autoencoder
    from monai_igg.engines.stage2 import load_diffusion

    ae = load_autoencoder(out / "models" / "model_autoencoder.pt")
    net = load_diffusion(out / "models" / "model.pt")
    assert ae.num_steps == NUM_STEPS and net.num_frames == NUM_STEPS + 1 and net.image_shape == (16, 16)
    assert net.text_embed_dim == 384  # MiniLM
    assert bool(net.normalization_fitted)
    assert (out / "models" / "autoencoder" / "checkpoint_epoch=3.pt").is_file()
    assert (out / "models" / "diffusion" / "checkpoint_epoch=2.pt").is_file()
    assert "stage 'autoencoder' -> 'propagator'" in trained_2d["log"]

    infer = _configs(bundle, "inference.json") + [trained_2d["tiny"]]
    _bundle_cli(
        "inference",
        infer,
        bundle_root=BUNDLES_DIR / bundle,
        output_dir=out,
        dataset_dir=trained_2d["dataset_dir"],
    )
    summary = json.loads((out / "inference" / "summary.json").read_text())
    assert summary["num_templates"] == 2
    for item in summary["items"]:
        assert item["num_samples"] == 2 and item["text"]  # real instructions from the test split
        assert all(s["folding_fraction"] == 0.0 for s in item["samples"])
        assert all((out / "inference" / f).is_file() for f in item["files"])
        _check_sequence_outputs(out / "inference" / item["name"], (16, 16), 1)

    log = _bundle_cli(
        "evaluate",
        _configs(bundle, "inference.json", "evaluate.json") + [trained_2d["tiny"]],
        bundle_root=BUNDLES_DIR / bundle,
        output_dir=out,
        dataset_dir=trained_2d["dataset_dir"],
    )
    rep = _check_report(out / "evaluation")
    assert rep["pairs"] >= 1 and rep["geodesic"]["v0_relative_l2_vs_ground_truth"] is not None
    assert set(rep["dose_response"]["groups"]) == {"CN", "AD"}
    # the simulated cohort's true futures are in the report, and the run ends with its summary
    assert all("ground_truth" in c for c in rep["dose_response"]["cells"])
    assert rep["dose_response"]["training_range"][0] <= rep["dose_response"]["training_range"][1]
    assert "IGG main-job summary" in log and "report.md" in log
    # the band: calibrated on the validation split (its subjects, none of the test's), scored on the test pairs,
    # and written beside the trained weights, where the next inference applies it
    datalist = json.loads((Path(trained_2d["dataset_dir"]) / "datalist.json").read_text())
    subjects = {k: {str(i["subject"]) for i in datalist[k]} for k in ("validation", "test")}
    cal = json.loads((out / "models" / "band_calibration.json").read_text())
    assert cal["split"] == "validation" and set(cal["subjects"]) <= subjects["validation"]
    assert not set(cal["subjects"]) & subjects["test"]
    assert rep["band"]["calibrated"]["calibrated"] and rep["band"]["calibration"]["subjects"] == cal["subjects"]
    assert (out / "evaluation" / "band_reliability.png").stat().st_size > 0 and "band of the futures" in log


@pytest.mark.slow
def test_infer_property_check_and_template_override(trained_2d, tmp_path):
    """After training: MONAI's infer properties, and inference on one template given on the command line."""
    out, bundle = trained_2d["out"], trained_2d["bundle"]
    infer = _configs(bundle, "inference.json") + [trained_2d["tiny"]]
    template = sorted(Path(trained_2d["dataset_dir"]).glob("sub-*/ses-0.nii.gz"))[0]
    wf = _workflow(
        bundle,
        infer,
        "infer",
        run_id="inference",
        output_dir=str(out),
        inference_dir=str(tmp_path / "one"),
        template=str(template),
        instruction="75-year-old woman with Alzheimer's disease, follow-up after 4 years",
        covariates={"interval_years": 4.0, "age": 75.0, "sex": "F", "diagnosis": "AD"},
    )
    assert wf.check_properties() == []
    assert len(wf.dataset) == 1
    wf.run()
    summary = json.loads((tmp_path / "one" / "summary.json").read_text())
    assert summary["items"][0]["text"].startswith("75-year-old woman")
    assert summary["items"][0]["covariates"]["diagnosis"] == "AD"
    _check_sequence_outputs(tmp_path / "one" / summary["items"][0]["name"], (16, 16), 1)


@pytest.mark.slow
def test_multi_gpu_torchrun_cpu(tmp_path, shared_data):
    """2 processes (gloo) of the multi-GPU overlay train both stages; both ranks end with equal weights."""
    bundle = "igg_brain_mri"
    tiny = _overlay(tmp_path / "tiny.json", _tiny(bundle))
    save = "$torch.save({k: v.cpu() for k, v in @%s.state_dict().items()}, @output_dir + '/%s_rank' + str(torch.distributed.get_rank()) + '.pt')"  # noqa: E501
    dump = _overlay(
        tmp_path / "dump.json",
        {
            "finalize": [
                save % ("train#network_def", "autoencoder"),
                save % ("diffusion#network_def", "diffusion"),
                "$monai_igg.engines.bundle.destroy_distributed()",
            ]
        },
    )
    out = tmp_path / "out"
    _bundle_cli(
        "training",
        _configs(bundle, "train.json", "multi_gpu_train.json") + [tiny, dump],
        torchrun=True,
        bundle_root=BUNDLES_DIR / bundle,
        output_dir=out,
        simulation_dir=shared_data / bundle,
    )
    for stage in ("autoencoder", "diffusion"):
        w0 = torch.load(out / f"{stage}_rank0.pt", weights_only=True)
        w1 = torch.load(out / f"{stage}_rank1.pt", weights_only=True)
        assert set(w0) == set(w1)
        assert all(torch.equal(w0[k], w1[k]) for k in w0), stage
    # the exported stage-1 weights are rank 0's
    ae = torch.load(out / "models" / "model_autoencoder.pt", weights_only=True)["network"]
    rank0 = torch.load(out / "autoencoder_rank0.pt", weights_only=True)
    assert all(torch.equal(ae[k], rank0[k]) for k in ae)
    # TensorBoard events come from one process only (rank 0)
    events = list(out.rglob("events.out.tfevents.*"))
    assert events and len({p.name.split(".")[4] for p in events}) == 1


@pytest.mark.slow
def test_interrupted_training_resumes(tmp_path, shared_data):
    """A crash after epoch 2 of stage 1 and after epoch 1 of stage 2; reruns finish the planned epochs."""
    from ignite.engine import Events

    bundle = "igg_brain_mri"
    cfg = _tiny(bundle)
    cfg["autoencoder_training"]["schedule"] = [["autoencoder", 2], ["propagator", 1], ["joint", 1]]
    cfg["diffusion_training"]["max_epochs"] = 3
    files = _configs(bundle, "train.json") + [_overlay(tmp_path / "tiny.json", cfg)]
    kw = dict(output_dir=str(tmp_path / "out"), simulation_dir=str(shared_data / bundle))

    def crash_after(trainer, epoch):
        @trainer.on(Events.EPOCH_COMPLETED(once=epoch))
        def _crash(engine):
            raise RuntimeError("simulated interruption")

    def count_epochs(trainer):
        seen = []
        trainer.add_event_handler(Events.EPOCH_STARTED, lambda e: seen.append(e.state.epoch))
        return seen

    for run_id, key, crash_epoch, planned in (
        ("train_autoencoder", "train#trainer", 2, 4),
        ("train_diffusion", "diffusion#trainer", 1, 3),
    ):
        wf = _workflow(bundle, files, run_id=run_id, **kw)
        crash_after(wf.parser.get_parsed_content(key), crash_epoch)
        with pytest.raises(Exception) as info:
            wf.run()
        assert any("simulated interruption" in str(e) for e in _cause_chain(info.value))
        wf = _workflow(bundle, files, run_id=run_id, **kw)
        trainer = wf.parser.get_parsed_content(key)
        seen = count_epochs(trainer)
        wf.run()
        assert seen == list(range(crash_epoch + 1, planned + 1)), (run_id, seen)
        assert trainer.state.epoch == planned
    assert (tmp_path / "out" / "models" / "model_autoencoder.pt").is_file()
    assert (tmp_path / "out" / "models" / "model.pt").is_file()


@pytest.mark.slow
@pytest.mark.parametrize("bundle", ["igg_brain_mri_3d", "igg_plant"])
def test_3d_and_plant_end_to_end(bundle, tmp_path, shared_data):
    """Training (both stages), the infer property check, inference and evaluation in-process."""
    files = _configs(bundle, "train.json") + [_overlay(tmp_path / "tiny.json", _tiny(bundle))]
    out = tmp_path / "out"
    wf = _workflow(
        bundle, files, run_id="training", output_dir=str(out), simulation_dir=str(shared_data / bundle)
    )
    wf.run()
    tiny = files[-1]
    kw = dict(output_dir=str(out), dataset_dir=str(shared_data / bundle))
    wf = _workflow(bundle, _configs(bundle, "inference.json") + [tiny], "infer", run_id="inference", **kw)
    assert wf.check_properties() == []
    wf.run()
    summary = json.loads((out / "inference" / "summary.json").read_text())
    spatial = (16, 16, 16) if bundle == "igg_brain_mri_3d" else (32, 32)
    for item in summary["items"]:
        _check_sequence_outputs(out / "inference" / item["name"], spatial, 1 if "brain" in bundle else 3)
    wf = _workflow(
        bundle, _configs(bundle, "inference.json", "evaluate.json") + [tiny], "infer", run_id="evaluate", **kw
    )
    wf.run()
    rep = _check_report(out / "evaluation")
    assert rep["image_shape"] == list(spatial)
    if bundle == "igg_plant":
        assert rep["dose_response"]["region"] == "foreground" and "all" in rep["dose_response"]["groups"]


@pytest.mark.parametrize("spatial_dims, box", [(2, {}), (3, {"field_of_view_mm": 150.0, "box_centre": "brain"})])
def test_inference_templates_are_the_whole_cohorts(spatial_dims, box, tmp_path):
    """simulated_templates_dir simulates only the baselines that inference reads: the same files and entries as
    the whole cohort's, for every split and a cut by max_items."""
    from monai_igg.data import simulate_brain_cohort

    params = dict(spatial_dims=spatial_dims, size=16, num_subjects=6, seed=3, num_steps=3, num_followups=[1, 2],
                  save_velocities=False, fractions=[0.5, 0.25, 0.25], **box)
    simulate_brain_cohort(tmp_path / "whole", **params)  # the reference: the same cohort, simulated whole
    whole = json.loads((tmp_path / "whole" / "datalist.json").read_text())
    for split, max_items in (("test", None), ("validation", 1), ("training", 3)):
        folder = Path(glue.simulated_templates_dir(tmp_path / "cohort", task="brain", data_list_key=split,
                                                   max_items=max_items, **params))
        assert folder == tmp_path / "cohort_templates"
        got = json.loads((folder / "datalist.json").read_text())[split]
        want = whole[split][:max_items]
        assert len(got) == len(want) > 0
        for a, b in zip(want, got):
            keys = ("subject", "session_source", "session_target", "age", "sex", "diagnosis", "interval_years")
            assert {k: a[k] for k in keys} == {k: b[k] for k in keys}
            x, y = nib.load(str(tmp_path / "whole" / a["source"])), nib.load(str(folder / b["source"]))
            assert np.array_equal(x.get_fdata(), y.get_fdata()) and np.array_equal(x.affine, y.affine)
            assert Path(b["target"]) == tmp_path / "cohort" / a["target"]  # the whole cohort's file, not simulated
        subjects = {e["subject"] for e in got}
        assert {p.name for p in folder.iterdir() if p.is_dir()} == subjects  # nothing else was simulated
    assert not (tmp_path / "cohort").exists()
    # reused while the parameters match: the file is not rewritten
    stamp = (folder / "datalist.json").stat().st_mtime_ns
    glue.simulated_templates_dir(tmp_path / "cohort", task="brain", data_list_key="training", max_items=3, **params)
    assert (folder / "datalist.json").stat().st_mtime_ns == stamp
    # a whole cohort already there (a training run's) is what inference reads
    reused = glue.simulated_templates_dir(tmp_path / "whole", task="brain", max_items=1, **params)
    assert reused == str(tmp_path / "whole")
    with pytest.raises(ValueError, match="not arguments of simulate_brain_cohort"):
        glue.simulated_templates_dir(tmp_path / "cohort", task="brain", num_subject=3)


def test_sample_writer_replaces_earlier_outputs_only_when_asked(tmp_path):
    """Outputs are staged beside the folder and renamed onto it at the end; summary.json is written atomically; a
    failed run leaves the earlier outputs as they were."""
    from monai_igg.engines.checks import BundleInputError
    from monai_igg.engines.sample_writer import IGGSampleWriter, atomic_write_json

    out = tmp_path / "inference"
    atomic_write_json({"num_templates": 1, "items": [{"name": "000_old"}]}, out / "summary.json")
    (out / "000_old").mkdir()
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []  # no temporary file stays
    engine = type("E", (), {})()
    with pytest.raises(BundleInputError, match="already holds the outputs of an earlier run"):
        IGGSampleWriter(out)._reset(engine)
    writer = IGGSampleWriter(out, overwrite="true", save_png="false")
    assert writer.save_png is False and writer.overwrite is True
    writer._reset(engine)
    assert writer.folder != out and writer.folder.parent == out.parent
    with pytest.raises(RuntimeError, match="boom"):
        writer._discard(engine, RuntimeError("boom"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["inference"] and (out / "000_old").is_dir()
    writer._reset(engine)
    writer._write_summary(engine)
    assert json.loads((out / "summary.json").read_text()) == {"num_templates": 0, "items": []}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["inference"] and not (out / "000_old").exists()
    (out / "notes.txt").write_text("mine")  # a folder of other files is never replaced
    with pytest.raises(ValueError, match="not the outputs of an earlier inference run"):
        IGGSampleWriter(out, overwrite=True)._reset(engine)
    with pytest.raises(BundleInputError, match="must be true or false"):
        IGGSampleWriter(out, save_gif="no")


def test_inference_inputs_parse_the_instruction_and_flags_win(tmp_path):
    import nibabel as nib_

    tpl = tmp_path / "t.nii.gz"
    nib_.save(nib_.Nifti1Image(np.zeros((8, 8), np.float32), np.eye(4)), str(tpl))
    text = "75-year-old man with Alzheimer's, 4 years later"
    item = glue.inference_items(template=tpl, instruction=text)[0]
    assert item["covariates"] == {"interval_years": 4.0, "age": 75.0, "sex": "M", "diagnosis": "AD"}
    # --covariates beat the text; the flags beat both
    item = glue.inference_items(template=tpl, instruction=text, covariates={"age": 70},
                                overrides={"interval_years": 2, "sex": None})[0]
    assert item["covariates"] == {"interval_years": 2, "age": 70, "sex": "M", "diagnosis": "AD"}
    assert item["text"] == text  # the instruction itself is kept for the text encoder
    off = glue.inference_items(template=tpl, instruction=text, parse_instructions=False)[0]
    assert off["covariates"] == {}
    with pytest.raises(ValueError, match=r"unknown covariate override.*interval_hours.*'brain'"):
        glue.inference_items(template=tpl, instruction=text, overrides={"interval_hours": 5})


def test_3d_bundle_trains_stage1_on_the_band_with_a_coarse_flow(tmp_path, shared_data):
    """The large-grid settings of docs/performance.md, set on the command line's keys, reach the stage-1 trainer
    and train (one schedule of the tiny 3D overlay)."""
    bundle = "igg_brain_mri_3d"
    tiny = _tiny(bundle)
    tiny["autoencoder_training"] = dict(tiny["autoencoder_training"], shooting_method="flash", flow_downsample=2)
    wf = _workflow(
        bundle,
        _configs(bundle, "train.json") + [_overlay(tmp_path / "tiny.json", tiny)],
        "train",
        output_dir=str(tmp_path / "out"),
        simulation_dir=str(shared_data / bundle),
    )
    trainer = wf.trainer
    assert trainer.inferer.shooting_method == "flash" and trainer.inferer.flow_downsample == 2
    losses = []
    trainer.add_event_handler(Events.ITERATION_COMPLETED, lambda e: losses.append(float(e.state.output[0]["loss"])))
    trainer.run()
    assert trainer.state.epoch == trainer.state.max_epochs and losses and all(math.isfinite(x) for x in losses)


@pytest.mark.parametrize("image_size, method, flow_downsample", [(64, "rk4", 1), (96, "flash", 1), (128, "flash", 2)])
def test_3d_bundle_picks_the_large_grid_stage1_settings_from_the_image_size(image_size, method, flow_downsample):
    """train.json derives shooting_method and flow_downsample from image_size: full-resolution RK4 below 96^3, the
    band from 96^3 and the coarse flow from 128^3 (where a stage-1 step otherwise needs more than 4 GB); the loss's
    target, the inferer and the trainer (its validation) all get them, and a key given explicitly still wins."""
    parser = ConfigParser()
    parser.read_config([str(BUNDLES_DIR / "igg_brain_mri_3d" / "configs" / "train.json")])
    parser["image_size"] = image_size
    keys = ("shooting_method", "flow_downsample")
    got = {key: parser.get_parsed_content(f"autoencoder_training#{key}") for key in keys}
    assert got == {"shooting_method": method, "flow_downsample": flow_downsample}
    assert parser.get_parsed_content("train#loss_function#geodesic_method") == method
    inferer = parser.get_parsed_content("train#inferer")
    assert (inferer.shooting_method, inferer.flow_downsample) == (method, flow_downsample)
    assert parser.get_parsed_content("train#trainer#shooting_method") == method  # the trainer and its validation
    parser["autoencoder_training#shooting_method"] = "rk4"
    assert parser.get_parsed_content("autoencoder_training#shooting_method") == "rk4"
