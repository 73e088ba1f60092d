"""The bundles follow the MONAI Model Zoo's conventions.

- the structural checks of the zoo's ``ci/verify_bundle.py`` (necessary and preferred files, version in the
  changelog, a ``large_files.yml`` that its download step accepts), as assertions;
- ``*_data_format`` in the metadata describes the real ``forward`` of the networks that the configs build;
- one ``--dataset_dir`` / ``--datalist`` override reaches training, inference and evaluate alike;
- ``network_def`` / ``autoencoder_def`` are bare networks and MONAI's ``CheckpointLoader`` loads the weights
  that training exports, from ``<output_dir>/models`` after training and from ``<bundle_root>/models``
  otherwise;
- the bundle READMEs follow the zoo's template and state the figures of ``eval_metrics``.
"""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import yaml
from ignite.engine import Engine
from monai.apps.utils import check_hash, download_url
from monai.bundle import ConfigParser

from monai_igg.engines.bundle import export_autoencoder, export_diffusion
from monai_igg.networks.text import TextEmbedding

ROOT = Path(__file__).resolve().parents[1]
BUNDLES_DIR = ROOT / "bundles"
BUNDLES = ("igg_brain_mri", "igg_brain_mri_3d", "igg_plant")
#: bundles that ship trained weights in models/ (the others are trained by the user)
SHIPS_WEIGHTS = ("igg_brain_mri", "igg_brain_mri_3d", "igg_plant")
RUN_CONFIGS = {
    "train": ("train.json", "quick.json"),
    "inference": ("inference.json", "quick.json"),
    "evaluate": ("inference.json", "evaluate.json", "quick.json"),
}


def _files(bundle: str, names) -> list[str]:
    return [str(BUNDLES_DIR / bundle / "configs" / n) for n in names]


def _parser(bundle: str, names, **override) -> ConfigParser:
    """Configs merged like ``monai.bundle run`` does, with command-line style overrides."""
    parser = ConfigParser()
    parser.read_config(_files(bundle, names))
    parser.read_meta(str(BUNDLES_DIR / bundle / "configs" / "metadata.json"))
    parser.update({"bundle_root": str(BUNDLES_DIR / bundle), "text_encoder_name": "none", **override})
    return parser


def _meta(bundle: str) -> dict:
    return json.loads((BUNDLES_DIR / bundle / "configs" / "metadata.json").read_text())


def _load_release_tool():
    spec = importlib.util.spec_from_file_location("update_bundle_release", ROOT / "tools" / "update_bundle_release.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# --------------------------------------------------------------------------------------------------
# the zoo's verify_bundle_directory / verify_version_changes / download_large_files
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bundle", BUNDLES)
def test_zoo_directory_checks(bundle):
    root = BUNDLES_DIR / bundle
    # necessary files: configs/metadata.json and a file named exactly LICENSE
    assert (root / "configs" / "metadata.json").is_file()
    assert (root / "LICENSE").is_file()
    # preferred files: an inference config with one of the zoo's suffixes, and models/model.pt
    assert [s for s in ("json", "yaml", "yml") if (root / "configs" / f"inference.{s}").is_file()] == ["json"]
    if bundle in SHIPS_WEIGHTS:
        assert (root / "models" / "model.pt").is_file(), f"{bundle} ships no models/model.pt"
        assert (root / "models" / "model_autoencoder.pt").is_file()
    else:
        # no weights: nothing pretends otherwise
        assert not (root / "models" / "model.pt").exists()
        assert not (root / "large_files.yml").exists()
        assert _meta(bundle)["eval_metrics"] == {}


@pytest.mark.parametrize("bundle", BUNDLES)
def test_version_is_in_the_changelog(bundle):
    meta = _meta(bundle)
    assert re.fullmatch(r"\d+\.\d+\.\d+", meta["version"])
    assert meta["version"] in meta["changelog"]
    assert list(meta["changelog"])[0] == meta["version"]  # newest first
    assert "CheckpointLoader" in meta["changelog"]["0.2.0"]


@pytest.mark.parametrize("bundle", BUNDLES)
def test_run_id_run_in_every_config(bundle):
    for names in RUN_CONFIGS.values():
        parser = _parser(bundle, names)
        assert "run" in parser and parser["run"].startswith("$@"), (bundle, names)


@pytest.mark.parametrize("bundle", BUNDLES)
def test_required_packages_are_registry_packages(bundle):
    meta = _meta(bundle)
    reqs = meta["required_packages_version"]
    assert "monai-igg" not in reqs and "monai_igg" not in reqs
    assert all(re.fullmatch(r"\d+(\.\d+)*", v) for v in reqs.values()), reqs
    # how the package itself is installed is said where a user reads it
    assert 'pip install -e ".[all]"' in meta["description"]
    assert 'pip install -e ".[all]"' in (BUNDLES_DIR / bundle / "docs" / "README.md").read_text()


@pytest.mark.parametrize("bundle", SHIPS_WEIGHTS)
def test_large_files_yml_is_what_the_zoo_download_step_accepts(bundle):
    root = BUNDLES_DIR / bundle
    doc = yaml.safe_load((root / "large_files.yml").read_text())
    entries = doc["large_files"]
    assert sorted(e["path"] for e in entries) == ["models/model.pt", "models/model_autoencoder.pt"]
    for e in entries:
        assert set(e) == {"path", "url", "hash_val", "hash_type"}, e
        assert e["hash_type"] == "md5" and re.fullmatch(r"[0-9a-f]{32}", e["hash_val"]), e
        f = root / e["path"]
        assert f.is_file() and f.resolve().is_relative_to(root.resolve())
        assert check_hash(f, e["hash_val"], e["hash_type"]), f"{f}: hash_val is not the file's md5"
        # the zoo's download_large_files: download_url keeps an existing file whose hash matches (no network)
        download_url(url=e["url"], filepath=f, hash_val=e["hash_val"], hash_type=e["hash_type"], fuzzy=True)
        # and refuses one that does not match
        with pytest.raises(ValueError, match="hash check"):
            download_url(url=e["url"], filepath=f, hash_val="0" * 32, hash_type="md5")
    assert (root / "models" / "model.pt").stat().st_size < 25 * 2**20  # the zoo's per-file limit


@pytest.mark.parametrize("bundle", SHIPS_WEIGHTS)
def test_shipped_weights_are_not_ignored_by_git(bundle):
    rel = [f"bundles/{bundle}/models/model.pt", f"bundles/{bundle}/models/model_autoencoder.pt",
           f"bundles/{bundle}/large_files.yml"]
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    proc = subprocess.run(["git", "check-ignore", *rel], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 1 and not proc.stdout.strip(), f"ignored by git: {proc.stdout}"


@pytest.mark.parametrize("bundle", SHIPS_WEIGHTS)
def test_shipped_weights_load_into_the_quick_config(bundle):
    """The files in models/ fit the networks that inference.json + quick.json build, through CheckpointLoader."""
    from monai_igg.engines.checks import check_checkpoint_config

    parser = _parser(bundle, RUN_CONFIGS["inference"], output_dir=str(BUNDLES_DIR / bundle / "no_outputs_here"))
    assert Path(parser.get_parsed_content("ckpt_dir")) == BUNDLES_DIR / bundle / "models"
    for key, net in (("autoencoder_file", "autoencoder_def"), ("diffusion_file", "network_def")):
        check_checkpoint_config(parser.get_parsed_content(key), parser.get_parsed_content(net), name=net)
    engine = Engine(lambda e, b: None)
    parser.get_parsed_content("load_autoencoder_weights")(engine)
    parser.get_parsed_content("load_diffusion_weights")(engine)
    net = parser.get_parsed_content("network")
    assert bool(net.normalization_fitted)  # trained: the normalisation buffers came with the weights


# --------------------------------------------------------------------------------------------------
# the zoo's own checks: verify_metadata offline, verify_net_in_out excluded like the zoo's diffusion bundles
# --------------------------------------------------------------------------------------------------
#: the command each README gives (run in the bundle folder); the schema ships in docs/, so nothing is downloaded
VERIFY_METADATA = ("python -m monai.bundle verify_metadata --meta_file configs/metadata.json "
                   "--filepath docs/meta_schema_20240725.json \\\n    --hash_val 76e1add273836515d0bbb3bc71962474")


@pytest.mark.parametrize("bundle", BUNDLES)
def test_verify_metadata_runs_offline_with_the_shipped_schema(bundle, monkeypatch):
    import socket

    from monai.bundle import verify_metadata

    root = BUNDLES_DIR / bundle
    schema = root / "docs" / "meta_schema_20240725.json"
    # the copy the zoo's metadata names ("schema"), byte for byte the one tests/data documents
    assert _meta(bundle)["schema"].endswith("/" + schema.name)
    assert schema.read_bytes() == (ROOT / "tests" / "data" / schema.name).read_bytes()

    def no_network(*args, **kwargs):
        raise AssertionError("verify_metadata tried to reach the network")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.chdir(root)
    before = schema.stat().st_mtime_ns
    args = dict(a.split(" ", 1) for a in " ".join(VERIFY_METADATA.replace("\\\n", " ").split()).split(" --")[1:])
    assert set(args) == {"meta_file", "filepath", "hash_val"}  # the hash proves the local copy is the zoo's file
    verify_metadata(**args)
    assert schema.stat().st_mtime_ns == before  # found, not downloaded again
    assert VERIFY_METADATA in (root / "docs" / "README.md").read_text()


@pytest.mark.parametrize("bundle", BUNDLES)
def test_metadata_names_the_installed_monai(bundle):
    import monai

    assert _meta(bundle)["monai_version"] == monai.__version__, (
        f"{bundle}: metadata.json says monai_version {_meta(bundle)['monai_version']}, MONAI {monai.__version__} is "
        "installed; set the version the bundle is tested with"
    )


@pytest.mark.parametrize("bundle", BUNDLES)
def test_verify_net_in_out_is_excluded_with_its_reason(bundle):
    """verify_net_in_out feeds one ``image`` tensor to ``network_def``; IGG's diffusion network takes five inputs
    (``x, timesteps, template, text, covariates``), so the check is excluded as the zoo excludes its diffusion
    bundles (``exclude_verify_shape_list`` of its ``ci/bundle_custom_data.py``), and the README says why."""
    assert "image" not in _meta(bundle)["network_data_format"]["inputs"]
    text = (BUNDLES_DIR / bundle / "docs" / "README.md").read_text()
    section = text[text.index("### Model Zoo checks"):]
    assert "verify_net_in_out" in section and "exclude_verify_shape_list" in section
    assert "test_data_formats_match_the_networks" in section  # what checks the data formats instead


@pytest.mark.parametrize("bundle", BUNDLES)
def test_inference_intensity_range_is_the_metadatas(bundle):
    """The range the pre-flight check holds templates to is the one ``inference_data_format`` declares."""
    parser = _parser(bundle, RUN_CONFIGS["inference"])
    declared = _meta(bundle)["inference_data_format"]["inputs"]["image"]["value_range"]
    assert [float(v) for v in parser.get_parsed_content("intensity_range")] == [float(v) for v in declared]
    assert parser["intensity"] == "normalise" and parser["overwrite"] is False and parser["debug"] is False
    init = parser["initialize"]
    assert "install_error_hook" in init[0] and "check_config" in init[1]
    # every input check runs before the weights are read
    first_weights = next(i for i, x in enumerate(init) if "check_checkpoint_config" in x)
    assert all(i < first_weights for i, x in enumerate(init) if "check_inference_inputs" in x or "check_output" in x)


# --------------------------------------------------------------------------------------------------
# *_data_format = the real forward of the networks built from the configs
# --------------------------------------------------------------------------------------------------
def _shape(entry: dict, batch: int) -> tuple:
    return (batch, entry["num_channels"], *entry["spatial_shape"])


@pytest.mark.parametrize("bundle", BUNDLES)
def test_data_formats_match_the_networks(bundle):
    meta = _meta(bundle)
    assert {"network_data_format", "autoencoder_data_format", "inference_data_format"} <= set(meta)
    parser = _parser(bundle, RUN_CONFIGS["inference"])
    ae = parser.get_parsed_content("autoencoder").eval()
    net = parser.get_parsed_content("network").eval()
    image_shape = tuple(parser.get_parsed_content("image_shape"))
    frames = parser.get_parsed_content("num_steps") + 1
    b = 2

    fmt = meta["autoencoder_data_format"]
    assert list(fmt["inputs"]) == ["source", "target"]  # forward(source, target)
    for entry in fmt["inputs"].values():
        assert entry["num_channels"] == ae.in_channels and tuple(entry["spatial_shape"]) == image_shape
    src = torch.rand(_shape(fmt["inputs"]["source"], b))
    tgt = torch.rand(_shape(fmt["inputs"]["target"], b))
    with torch.no_grad():
        out = ae(src, tgt)
    assert set(fmt["outputs"]) == set(out), (sorted(fmt["outputs"]), sorted(out))
    for name, entry in fmt["outputs"].items():
        assert tuple(out[name].shape) == _shape(entry, b), (name, tuple(out[name].shape), entry)
        assert entry["num_channels"] == frames and len(entry.get("channel_def", {})) == frames

    fmt = meta["network_data_format"]
    ins = fmt["inputs"]
    assert list(ins) == ["x", "timesteps", "template", "text", "covariates"]  # forward's argument order
    assert _shape(ins["x"], b) == (b, *net.latent_geodesic_shape)
    assert ins["timesteps"]["dtype"] == "long" and ins["timesteps"]["value_range"] == [0, net.num_train_timesteps - 1]
    assert ins["template"]["num_channels"] == net.image_channels
    assert tuple(ins["template"]["spatial_shape"]) == net.image_shape == image_shape
    assert ins["text"]["num_channels"] == net.text_embed_dim
    assert ins["covariates"]["num_channels"] == len(net.config["covariates"]) == len(ins["covariates"]["channel_def"])
    tokens = torch.randn(b, 3, net.text_embed_dim)
    text = TextEmbedding(tokens, torch.ones(b, 3, dtype=torch.bool), tokens.mean(1))
    cov = torch.zeros(b, ins["covariates"]["num_channels"])
    with torch.no_grad():
        pred = net(torch.randn(_shape(ins["x"], b)), torch.randint(0, net.num_train_timesteps, (b,)),
                   torch.rand(_shape(ins["template"], b)), text, cov)
    assert list(fmt["outputs"]) == ["pred"] and tuple(pred.shape) == _shape(fmt["outputs"]["pred"], b)

    # the inference run id's own inputs and outputs: a template image in, image / DetJac sequences out
    fmt = meta["inference_data_format"]
    assert tuple(fmt["inputs"]["image"]["spatial_shape"]) == image_shape
    assert fmt["inputs"]["image"]["num_channels"] == net.image_channels
    for name in ("pred", "detjac"):
        assert tuple(fmt["outputs"][name]["spatial_shape"]) == (frames, *image_shape)


# --------------------------------------------------------------------------------------------------
# one datalist for every run id
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bundle", BUNDLES)
def test_one_dataset_override_for_training_inference_and_evaluate(bundle, tmp_path):
    def resolved(override):
        return {run: Path(_parser(bundle, names, output_dir=str(tmp_path / "out"), **override)
                          .get_parsed_content("datalist")) for run, names in RUN_CONFIGS.items()}

    data = tmp_path / "real_data"
    assert set(resolved({"dataset_dir": str(data)}).values()) == {data / "datalist.json"}
    listed = tmp_path / "lists" / "my_list.json"
    assert set(resolved({"datalist": str(listed)}).values()) == {listed}
    # without an override all three read the same simulated cohort (its folder and its parameters)
    sim = {run: _parser(bundle, names, output_dir=str(tmp_path / "out")) for run, names in RUN_CONFIGS.items()}
    dirs = {run: p.get_parsed_content("simulation_dir") for run, p in sim.items()}
    assert len(set(dirs.values())) == 1 and dirs["train"].startswith(str(tmp_path / "out"))
    params = {run: json.dumps(p.get_parsed_content("simulation"), sort_keys=True) for run, p in sim.items()}
    assert len(set(params.values())) == 1
    train_raw = sim["train"]["dataset_dir"]
    assert sim["evaluate"]["dataset_dir"].startswith(train_raw + " if "), sim["evaluate"]["dataset_dir"]
    # inference reads only the templates of that cohort, simulated alone (the same files, see test_bundles.py)
    templates = train_raw.replace("simulated_dataset_dir(@simulation_dir, task=@task,",
                                  "simulated_templates_dir(@simulation_dir, task=@task, data_list_key=@data_list_key, "
                                  "max_items=@max_items,")
    assert sim["inference"]["dataset_dir"].startswith(templates + " if "), sim["inference"]["dataset_dir"]
    for run in ("inference", "evaluate"):
        assert sim[run]["datalist"] == sim["train"]["datalist"]


def test_inference_with_a_template_does_not_simulate_a_cohort(tmp_path):
    parser = _parser("igg_brain_mri", RUN_CONFIGS["inference"], output_dir=str(tmp_path / "out"),
                     template=str(tmp_path / "t.nii.gz"))
    assert parser.get_parsed_content("dataset_dir") == parser.get_parsed_content("simulation_dir")
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------------------
# network_def + CheckpointLoader load what training exports
# --------------------------------------------------------------------------------------------------
def _export_trained(bundle: str, folder: Path) -> tuple[dict, dict]:
    """Weights as ``training`` exports them, from the networks that train.json + quick.json build (perturbed, so
    that they differ from a fresh initialisation)."""
    folder.mkdir(parents=True, exist_ok=True)
    train = _parser(bundle, RUN_CONFIGS["train"], output_dir=str(folder / "train_out"),
                    autoencoder_file=str(folder / "model_autoencoder.pt"))
    torch.manual_seed(1)
    ae = train.get_parsed_content("train#network_def")
    with torch.no_grad():
        for p in ae.parameters():
            p.add_(torch.randn_like(p))
    export_autoencoder(ae, folder / "model_autoencoder.pt")
    net = train.get_parsed_content("diffusion#network_def")  # reads the exported autoencoder, as stage 2 does
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p))
        net.latent_scale.fill_(3.0)
        net.normalization_fitted.fill_(True)
        net.covariate_range[0] = torch.tensor([0.5, 2.0])
    export_diffusion(SimpleNamespace(network=net, ema=SimpleNamespace(module=net)), folder / "model.pt")
    return ({k: v.clone() for k, v in ae.state_dict().items()}, {k: v.clone() for k, v in net.state_dict().items()})


@pytest.mark.parametrize("config_names", ["inference", "evaluate"])
def test_checkpoint_loader_loads_the_exported_weights(tmp_path, config_names):
    from monai_igg.engines.checks import check_checkpoint_config

    bundle = "igg_brain_mri"
    out = tmp_path / "out"
    ae_ref, net_ref = _export_trained(bundle, out / "models")
    parser = _parser(bundle, RUN_CONFIGS[config_names], output_dir=str(out))
    assert Path(parser.get_parsed_content("ckpt_dir")) == out / "models"  # trained weights win
    assert Path(parser.get_parsed_content("diffusion_file")).name == "model.pt"
    assert Path(parser.get_parsed_content("autoencoder_file")).name == "model_autoencoder.pt"
    assert parser["network_def"]["_target_"].endswith("LatentGeodesicDiffusion")  # a bare network
    assert parser["autoencoder_def"]["_target_"].endswith("NeurEPDiffAutoencoder")
    for key, net in (("autoencoder_file", "autoencoder_def"), ("diffusion_file", "network_def")):
        check_checkpoint_config(parser.get_parsed_content(key), parser.get_parsed_content(net), name=net)
    ae, net = parser.get_parsed_content("autoencoder"), parser.get_parsed_content("network")
    assert not torch.equal(net.state_dict()["latent_scale"], net_ref["latent_scale"])  # not loaded yet
    if config_names == "inference":
        loaders = [h for h in parser.get_parsed_content("handlers") if type(h).__name__ == "CheckpointLoader"]
        assert len(loaders) == 2
        engine = Engine(lambda e, b: None)
        for h in loaders:
            h(engine)
    else:
        parser.get_parsed_content("evaluate#0")
        parser.get_parsed_content("evaluate#1")
    for got, ref in ((ae.state_dict(), ae_ref), (net.state_dict(), net_ref)):
        assert set(got) == set(ref)
        assert all(torch.equal(got[k].cpu(), ref[k]) for k in ref)
    assert not net.training and not ae.training
    assert net.training_ranges()["interval_years"] == (0.5, 2.0)


def test_without_trained_weights_the_shipped_folder_is_used(tmp_path):
    parser = _parser("igg_plant", RUN_CONFIGS["inference"], output_dir=str(tmp_path / "out"))
    assert Path(parser.get_parsed_content("ckpt_dir")) == BUNDLES_DIR / "igg_plant" / "models"
    # one of the two files is not enough
    (tmp_path / "out" / "models").mkdir(parents=True)
    torch.save({}, tmp_path / "out" / "models" / "model.pt")
    parser = _parser("igg_plant", RUN_CONFIGS["inference"], output_dir=str(tmp_path / "out"))
    assert Path(parser.get_parsed_content("ckpt_dir")) == BUNDLES_DIR / "igg_plant" / "models"
    parser = _parser("igg_plant", RUN_CONFIGS["inference"], output_dir=str(tmp_path / "out"), ckpt_dir="/x/y")
    assert parser.get_parsed_content("diffusion_file") == "/x/y/model.pt"


def test_weights_of_another_config_are_refused_naming_the_values(tmp_path):
    from monai_igg.engines.checks import check_checkpoint_config

    bundle = "igg_brain_mri"
    _export_trained(bundle, tmp_path)
    parser = _parser(bundle, ("inference.json",))  # full config, weights of quick.json
    with pytest.raises(ValueError, match=r"image_shape: file \[64, 64\], config \[128, 128\].*quick.json"):
        check_checkpoint_config(tmp_path / "model.pt", parser.get_parsed_content("network_def"), name="network_def")
    with pytest.raises(ValueError, match=r"latent_channels: file 8, config 20"):
        check_checkpoint_config(tmp_path / "model_autoencoder.pt", parser.get_parsed_content("autoencoder_def"),
                                name="autoencoder_def")
    torch.save({"network": {}}, tmp_path / "bare.pt")
    with pytest.raises(ValueError, match="no 'config' entry"):
        check_checkpoint_config(tmp_path / "bare.pt", parser.get_parsed_content("network_def"))
    # and the configs run these checks before anything is loaded
    for names in (RUN_CONFIGS["inference"], RUN_CONFIGS["evaluate"]):
        init = _parser(bundle, names)["initialize"]
        assert sum("check_checkpoint_config" in s for s in init) == 2, names


# --------------------------------------------------------------------------------------------------
# READMEs
# --------------------------------------------------------------------------------------------------
TEMPLATE_HEADINGS = ("Model Overview", "Data", "Training configuration", "Performance", "MONAI Bundle Commands",
                     "References", "License")


@pytest.mark.parametrize("bundle", BUNDLES)
def test_readme_follows_the_zoo_template(bundle):
    text = (BUNDLES_DIR / bundle / "docs" / "README.md").read_text()
    headings = re.findall(r"^#+ (.+)$", text, flags=re.M)
    pos = [next((i for i, h in enumerate(headings) if h.startswith(t)), None) for t in TEMPLATE_HEADINGS]
    assert None not in pos, dict(zip(TEMPLATE_HEADINGS, pos))
    assert pos == sorted(pos), "headings out of the template's order"
    assert any("requirements" in h.lower() for h in headings)
    assert "TorchScript" in text
    for other in BUNDLES:
        if other != bundle:
            assert f"{other}/docs/README.md" not in text, f"{bundle} sends the reader to {other}'s README"
    for key in ("--dataset_dir", "--datalist", "--ckpt_dir", "model.pt", "model_autoencoder.pt"):
        assert key in text, key


@pytest.mark.parametrize("bundle", BUNDLES)
def test_readme_performance_states_the_eval_metrics(bundle):
    text = (BUNDLES_DIR / bundle / "docs" / "README.md").read_text()
    metrics = _meta(bundle)["eval_metrics"]
    rows = _load_release_tool().readme_metrics(text)
    if bundle in SHIPS_WEIGHTS:
        assert metrics and set(rows) == set(metrics)
        assert all(float(rows[k]) == pytest.approx(v) for k, v in metrics.items()), (rows, metrics)
    else:
        assert metrics == {} and rows == {}
        assert "eval_metrics" in text and "no trained weights" in text.lower()


def test_release_tool_updates_metadata_readme_and_hashes(tmp_path):
    tool = _load_release_tool()
    bundle = tmp_path / "b"
    (bundle / "configs").mkdir(parents=True)
    (bundle / "docs").mkdir()
    (bundle / "models").mkdir()
    (bundle / "configs" / "metadata.json").write_text(json.dumps({"version": "1", "eval_metrics": {}}))
    src = (BUNDLES_DIR / "igg_brain_mri" / "docs" / "README.md").read_text()
    (bundle / "docs" / "README.md").write_text(src)
    (bundle / "models" / "model.pt").write_bytes(b"abc")
    (bundle / "models" / "model_autoencoder.pt").write_bytes(b"def")
    (bundle / "large_files.yml").write_text((BUNDLES_DIR / "igg_brain_mri" / "large_files.yml").read_text())
    report = {
        "dose_response": {"groups": {"CN": {"spearman": 0.5}, "AD": {"spearman": 0.61}},
                          "last_group_above_first_fraction": 0.75},
        "generation": {"region_response": {"spearman_vs_ground_truth": 0.3, "mean_absolute_error": 0.1234},
                       "fraction_samples_without_folding": 0.875, "ssim_mean_sample": 0.9, "ssim_template": 0.8},
        "geodesic": {"v0_relative_l2_vs_ground_truth": 0.25},
    }
    metrics = tool.eval_metrics_from_report(report)
    assert metrics["expansion_mean_absolute_error"] == 0.123 and metrics["dose_response_spearman_AD"] == 0.61
    tool.update_eval_metrics(bundle, metrics)
    assert json.loads((bundle / "configs" / "metadata.json").read_text())["eval_metrics"] == metrics
    rows = tool.readme_metrics((bundle / "docs" / "README.md").read_text())
    assert {k: float(v) for k, v in rows.items()} == metrics
    tool.update_large_files(bundle)
    doc = yaml.safe_load((bundle / "large_files.yml").read_text())
    hashes = {e["path"]: e["hash_val"] for e in doc["large_files"]}
    assert hashes == {"models/model.pt": "900150983cd24fb0d6963f7d28e17f72",
                      "models/model_autoencoder.pt": "4ed9407630eb1000c0f6b63842defa7d"}
    del report["geodesic"]["v0_relative_l2_vs_ground_truth"]
    with pytest.raises(KeyError, match="v0_relative_l2"):
        tool.eval_metrics_from_report(report)


def test_checkpoint_config_key_added_later_reads_as_its_default(tmp_path):
    """A weights file written before a network argument existed was trained with its default: the config check
    accepts a config that builds the default and names the key when the config asks for another value."""
    from monai_igg.engines.checks import check_checkpoint_config
    from monai_igg.networks.covariates import DEFAULT_COVARIATES
    from monai_igg.networks.diffusion import LatentGeodesicDiffusion

    kw = dict(text_embed_dim=4, cross_attention_dim=8, covariates=DEFAULT_COVARIATES, channels=(8, 8),
              attention_levels=(False, True), num_head_channels=8, norm_num_groups=8, num_train_timesteps=20)
    net = LatentGeodesicDiffusion(2, 2, 4, (4, 4), (16, 16), **kw)
    old = {k: v for k, v in net.config.items() if k not in ("latent_time_covariate", "latent_time_floor")}
    path = tmp_path / "model.pt"
    torch.save({"config": old, "network": net.state_dict()}, path)
    assert check_checkpoint_config(path, net) == str(path)
    timed = LatentGeodesicDiffusion(2, 2, 4, (4, 4), (16, 16), latent_time_covariate="interval_years", **kw)
    with pytest.raises(ValueError, match="latent_time_covariate: file None, config 'interval_years'"):
        check_checkpoint_config(path, timed)
