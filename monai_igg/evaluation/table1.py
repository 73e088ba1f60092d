"""Table 1 of the paper on the embedded cohorts: IGG against image-space video diffusion models (VDM).

``python -m monai_igg.evaluation table1 --output_dir DIR [--full] [--seed 0] [--datasets brain,plant]``

Per dataset (the bundles' quick configurations: the same simulated cohort, seeds and held-out ``test`` split):

1. **IGG**: the bundle's shipped autoencoder (``models/model_autoencoder.pt``); its stage 2 is trained here by the
   bundle's own stage-2 trainer (``train.json`` + ``quick.json``, ``diffusion#trainer``) and timed, in the same
   process as the VDMs (``--shipped_igg``: the shipped ``models/model.pt`` instead, untimed).
2. **VDM** and **VDM-residual** (:class:`~monai_igg.baselines.VideoDiffusionBaseline`, ``residual`` False / True)
   are trained with IGG's stage-2 trainer on the training pairs' sequences (the template deformed along each
   pair's EPDiff geodesic at IGG's T), with the UNet, scheduler, epochs and batch size of the bundle's stage 2
   (``diffusion_config``, ``diffusion_training``): the same budget. The residual one models ``frame - template``,
   the stronger pixel baseline at a small budget. Weights go to ``DIR/models`` and are reused by a later run.
   The CPU default folds ``p``-pixel patches into channels (``patch_size``: 8 for the 64² brain, 4 for the 32²
   plant) so that the UNet runs on IGG's latent grid (8²); ``--full`` (a GPU) trains pixel-level models.
3. Every model samples ``num_samples`` sequences per held-out template with its real instruction and covariates.
4. Metrics (:mod:`monai_igg.metrics`), against the true sequences (the template deformed along the pair's true
   geodesic; its last frame is the follow-up): the Fréchet sequence distance on Inception features (not FVD, see
   :func:`~monai_igg.metrics.sequence_frechet_distance`), FID pooled over frames, KID, IS (NaN without a classifier
   head on the shipped InceptionV3), SSIM per frame (mean over frames 1..T; frame 0 is the template for every
   model) beside the template-only baseline, the topology-error rate (frames 1..T against the template; the
   persistent Betti numbers of intensity level sets, :func:`~monai_igg.metrics.persistent_betti_numbers`), IGG's
   folded-voxel fraction, the dose-response Spearman rho of an image-based measure (:func:`csf_amount` for the
   ventricles, foreground area for the plant) and the coverage of the ``mean ± 2 std`` band.
5. Self-checks on the same data: FID and KID of a set against itself, the true sequences' topology-error rate
   (0 when the masks are right) and the dose measure on the true follow-ups against the true change.

Outputs in ``DIR``: ``table1.json``, ``table1.md``, ``fig3_<dataset>.png`` (template, true target, IGG frames with
DetJac, VDM frames) and ``band_reliability_<dataset>.png``. Generated frames are clipped to the data range
``[0, 1]`` before scoring (IGG's warps never leave it; the VDM's pixels may).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from monai.config import PathLike
from monai.utils import convert_to_tensor, set_determinism

from monai_igg.baselines import VDMSampler, VideoDiffusionBaseline, frame_dataset, load_vdm
from monai_igg.engines.bundle import export_diffusion, simulated_dataset_dir
from monai_igg.engines.sampler import IGGSample, IGGSampler
from monai_igg.engines.stage2 import build_stage2_trainer
from monai_igg.evaluation.band import sample_diversity
from monai_igg.evaluation.dose import spearman
from monai_igg.metrics import (
    BandCalibration,
    InceptionFeatureExtractor,
    band_coverage,
    fid,
    generation_metrics,
    kid,
    plot_band_reliability,
    sequence_features,
    ssim_per_frame,
    topology_error_rate,
)
from monai_igg.networks.covariates import covariate_keys

__all__ = ["TABLE1_DATASETS", "TABLE1_COLUMNS", "VDM_VARIANTS", "table1_settings", "run_table1", "write_table1",
           "csf_amount"]

logger = logging.getLogger(__name__)

#: dataset name -> bundle folder, task, intensity threshold and tolerance of its topology masks, dose covariate.
#: The brain threshold lies between ventricular CSF (~0.34) and the tissue around it (~0.68), so the masks'
#: holes are the ventricles; the tolerance keeps only features that persist over threshold +- tolerance, without
#: which the true sequences themselves changed topology in 56 % of frames at 0.3 (0 % with it).
TABLE1_DATASETS: dict[str, dict[str, Any]] = {
    "brain": {"bundle": "igg_brain_mri", "task": "brain", "mask_threshold": 0.5, "mask_tolerance": 0.1,
              "foreground_threshold": 0.3,
              "dose": "interval_years", "dose_values": (0.5, 1.0, 2.0, 3.0, 4.0), "patch_size": 8},
    "plant": {"bundle": "igg_plant", "task": "plant", "mask_threshold": 0.5, "mask_tolerance": 0.1,
              "foreground_threshold": 0.5,
              "dose": "interval_hours", "dose_values": (8.0, 24.0, 48.0, 64.0), "patch_size": 4},
}
#: the diagnoses whose dose rho the table gives one by one (the brain cohort's; the plant has none)
DOSE_GROUPS: tuple[str, ...] = ("CN", "AD")
#: the image-space baselines of the table: row name -> ``residual`` of :class:`VideoDiffusionBaseline`
VDM_VARIANTS: dict[str, bool] = {"VDM": False, "VDM-residual": True}
#: (key, header) of the columns of ``table1.md``
TABLE1_COLUMNS: tuple[tuple[str, str], ...] = (
    ("sequence_frechet", "seq. Fréchet ↓"), ("fid", "FID ↓"), ("kid", "KID ↓"), ("ssim", "SSIM ↑"),
    ("is", "IS ↑"), ("topology_error_rate", "topology err. ↓"), ("folding_fraction", "folding ↓"),
    ("dose_rho", "dose ρ ↑"), ("dose_rho_CN", "ρ CN ↑"), ("dose_rho_AD", "ρ AD ↑"),
    ("band_coverage_2sd", "2σ coverage raw (nominal 0.954)"),
    ("band_coverage_2sd_calibrated", "2σ coverage calibrated"), ("diversity_ratio", "spread / error (1 ideal)"),
)


def table1_settings(full: bool = False) -> dict[str, Any]:
    """Sampling and size settings of the CPU default and of ``--full``."""
    if full:
        return {"num_samples": 16, "num_inference_steps": 50, "max_pairs": None, "patch_size": 1,
                "dose_templates": 8, "dose_samples": 4}
    return {"num_samples": 3, "num_inference_steps": 25, "max_pairs": None, "patch_size": None,
            "dose_templates": 3, "dose_samples": 2}


def _bundle_parser(bundle_dir: Path, output_dir: Path) -> Any:
    from monai.bundle import ConfigParser

    parser = ConfigParser()
    parser.read_config([str(bundle_dir / "configs" / "inference.json"), str(bundle_dir / "configs" / "quick.json")])
    parser["bundle_root"] = str(bundle_dir)
    parser["output_dir"] = str(output_dir)  # holds no trained weights: the shipped ones are read
    return parser


def _plain(x: Any) -> torch.Tensor:
    return convert_to_tensor(x, track_meta=False).to(torch.float32)


def _load_igg(parser: Any, device: torch.device) -> tuple[Any, Any, Any]:
    from ignite.engine import Engine

    parser["device"] = f"$torch.device('{device}')"
    autoencoder = parser.get_parsed_content("autoencoder")
    network = parser.get_parsed_content("network")
    engine = Engine(lambda e, b: None)
    parser.get_parsed_content("load_autoencoder_weights")(engine)
    parser.get_parsed_content("load_diffusion_weights")(engine)
    return autoencoder.eval(), network.eval(), parser.get_parsed_content("text_encoder")


def _train_igg_stage2(name: str, bundle_dir: Path, datalist: Path, out: Path, device: torch.device, seed: int,
                      max_epochs: int | None) -> tuple[Path, dict]:
    """IGG's stage 2 as the bundle trains it (``train.json`` + ``quick.json``, its ``diffusion#trainer``) on the
    shipped autoencoder's latents, timed; validation off, as for the VDM. Reuses an earlier run's export."""
    from monai.bundle import ConfigParser

    parser = ConfigParser()
    parser.read_config([str(bundle_dir / "configs" / "train.json"), str(bundle_dir / "configs" / "quick.json")])
    parser["bundle_root"] = str(bundle_dir)
    parser["output_dir"] = str(out / "bundle_outputs" / name / "igg_stage2")
    parser["autoencoder_file"] = str(bundle_dir / "models" / "model_autoencoder.pt")
    parser["datalist"] = str(datalist)
    parser["device"] = f"$torch.device('{device}')"
    parser["progress"] = False
    parser["resume"] = False
    parser["diffusion#val_dataloader"] = None  # the VDM trains without validation: the same budget
    if max_epochs is not None:
        parser["diffusion_training#max_epochs"] = int(max_epochs)
    epochs = int(parser["diffusion_training#max_epochs"])
    model_file = out / "models" / f"igg_{name}_stage2_e{epochs}_s{seed}.pt"
    info = {"epochs": epochs, "batch_size": int(parser["diffusion_training#batch_size"]), "model_file": str(model_file)}
    if model_file.is_file():
        return model_file, {**info, "wall_time_s": None, "loaded": True}
    set_determinism(seed=seed)
    trainer = parser.get_parsed_content("diffusion#trainer")
    start = time.perf_counter()
    trainer.run()
    info.update(wall_time_s=time.perf_counter() - start, loaded=False,
                final_loss=float(trainer.state.output[0]["loss"]))
    model_file.parent.mkdir(parents=True, exist_ok=True)
    export_diffusion(trainer, model_file)
    return model_file, info


def _train_vdm(name: str, parser: Any, igg: Any, train_items: Sequence[Mapping], metric: Mapping[str, float],
               text_encoder: Any, settings: Mapping[str, Any], out: Path, device: torch.device, seed: int,
               max_epochs: int | None, register_kwargs: Mapping[str, Any],
               residual: bool = False) -> tuple[VideoDiffusionBaseline, dict]:
    cfg = parser.get_parsed_content("diffusion_config")
    quick = json.loads((Path(parser["bundle_root"]) / "configs" / "quick.json").read_text())
    training = quick["diffusion_training"]
    patch = settings["patch_size"] or TABLE1_DATASETS[name]["patch_size"]
    epochs = int(max_epochs if max_epochs is not None else training["max_epochs"])
    num_steps = int(parser.get_parsed_content("num_steps"))
    kind = "r" if residual else ""
    model_file = out / "models" / f"vdm{kind}_{name}_p{patch}_e{epochs}_s{seed}.pt"
    specs = list(igg.covariate_embedding.specs) if igg.covariate_embedding is not None else None
    frames = frame_dataset(train_items, metric, num_steps, text_encoder=text_encoder, covariates=specs,
                           register_kwargs=register_kwargs, patch_size=patch, residual=residual,
                           cache_file=out / "cache" / f"frames{kind}_{name}_training_p{patch}.pt",
                           description={"dataset": name, "split": "training", "n": len(train_items)})
    info = {"patch_size": patch, "epochs": epochs, "batch_size": int(training["batch_size"]), "residual": residual,
            "igg_stage2_epochs": int(training["max_epochs"]),
            "training_pairs": len(frames), "model_file": str(model_file)}
    if model_file.is_file():
        info["wall_time_s"] = None
        info["loaded"] = True
        return load_vdm(model_file, map_location=device), info
    set_determinism(seed=seed)
    vdm = VideoDiffusionBaseline(
        spatial_dims=igg.spatial_dims, num_frames=igg.num_frames, image_shape=igg.image_shape,
        image_channels=igg.image_channels, patch_size=patch, text_embed_dim=igg.text_embed_dim, covariates=specs,
        **{k: cfg[k] for k in ("cross_attention_dim", "max_text_tokens", "channels", "attention_levels",
                               "num_res_blocks", "num_head_channels", "norm_num_groups", "template_drop_prob",
                               "text_drop_prob", "num_train_timesteps", "schedule", "prediction_type",
                               "context_to_timestep", "covariate_drop_prob")},
        residual=residual,
    )
    trainer = build_stage2_trainer(vdm, frames, device=device, max_epochs=epochs,
                                   batch_size=int(training["batch_size"]), lr=float(training["lr"]),
                                   weight_decay=float(training["weight_decay"]),
                                   ema_decay=float(training["ema_decay"]), grad_clip=training["grad_clip"],
                                   progress=False, resume=False)
    start = time.perf_counter()
    trainer.run()
    info["wall_time_s"] = time.perf_counter() - start
    info["loaded"] = False
    info["final_loss"] = float(trainer.state.output[0]["loss"])
    model_file.parent.mkdir(parents=True, exist_ok=True)
    export_diffusion(trainer, model_file)
    return load_vdm(model_file, map_location=device), info


def _masks(frames: torch.Tensor, task: str, threshold: float) -> torch.Tensor:
    """Binary masks ``(..., *S)`` of frames ``(..., C, *S)``: brain tissue / plant foreground above ``threshold``."""
    return _intensity(frames, task) > threshold


def _intensity(frames: torch.Tensor, task: str) -> torch.Tensor:
    """The grey image ``(..., *S)`` of frames ``(..., C, *S)`` whose level sets are scored (plant: max over labels)."""
    return frames.amax(-3) if task == "plant" else frames[..., 0, :, :]


def _topology(samples: torch.Tensor, templates: torch.Tensor, task: str, threshold: float, tolerance: float) -> float:
    """Mean topology-error rate over samples ``(N, K, T+1, C, *S)`` (frames 1..T) against their templates."""
    rates = []
    for i in range(samples.shape[0]):
        ref = _intensity(templates[i], task).cpu()
        for k in range(samples.shape[1]):
            rates.append(topology_error_rate(_intensity(samples[i, k, 1:], task).cpu(), ref, threshold=threshold,
                                             tolerance=tolerance))
    return float(np.mean(rates))


def csf_amount(frames: torch.Tensor, template: torch.Tensor, ventricles: torch.Tensor,
               dilation: int = 3) -> torch.Tensor:
    """Image-based ventricle size: the partial-volume CSF fraction summed around the template's ventricles.

    Each voxel counts ``clip((mu_tissue - I) / (mu_tissue - mu_csf), 0, 1)``, with ``mu_csf`` the template's mean
    intensity in its ventricle map and ``mu_tissue`` that of a 2-voxel ring around it, over the ventricle map
    dilated by ``dilation`` voxels (room for expansion). A VDM has no deformation whose Jacobian could be read, so
    the dose response of every model is read from images this way. On the true follow-ups of the 2D brain cohort
    its ratio to the template's tracks the true ventricular volume ratio with Spearman 0.995 (36 pairs); a hard
    threshold at 0.3 did not (ventricles average 0.34 at 64^2 and the count fell as they grew).

    Args:
        frames: ``(..., 1, *S)`` images.
        template: ``(1, *S)`` the template.
        ventricles: ``(*S)`` its ventricle map (``> 0.5`` inside).
        dilation: voxels of the region beyond the map.

    Returns:
        ``(...)`` CSF amounts (voxels).
    """
    import torch.nn.functional as F

    dims = ventricles.ndim
    pool = F.max_pool2d if dims == 2 else F.max_pool3d
    inside = ventricles > 0.5
    grow = lambda m, r: pool(m[None, None].float(), 2 * r + 1, stride=1, padding=r)[0, 0] > 0.5  # noqa: E731
    ring = grow(inside, 2) & ~inside
    img = template[0]
    mu_csf, mu_tissue = img[inside].mean(), img[ring].mean()
    roi = grow(inside, dilation)
    grey = frames.select(frames.ndim - dims - 1, 0)
    fraction = ((mu_tissue - grey) / (mu_tissue - mu_csf).clamp_min(1e-6)).clamp(0, 1)
    return (fraction * roi).flatten(-dims).sum(-1)


def _region_ratio(frames: torch.Tensor, template: torch.Tensor, region: torch.Tensor | None, task: str,
                  threshold: float) -> torch.Tensor:
    """Image-based size change of the dose region from the template to the last frame, ``(K,)``: plant foreground
    pixels; brain :func:`csf_amount`."""
    if task == "plant":
        return _masks(frames[:, -1], task, threshold).flatten(1).sum(1) / _masks(template, task, threshold).sum()
    return csf_amount(frames[:, -1], template, region) / csf_amount(template[None], template, region).clamp_min(1e-6)


def _dose_rho(sample_fn: Any, items: Sequence[Mapping], task: str, dose_key: str, dose_values: Sequence[float],
              num_templates: int, num_samples: int, threshold: float) -> dict[str, Any]:
    """Spearman rho of the image-based region change against the requested dose, over templates and doses: pooled,
    and per diagnosis (CN, AD; ``num_templates`` templates of each) where the items have one.

    Returns:
        ``{"pooled": rho, "per_group": {group: rho}}`` (``per_group`` empty without diagnoses).
    """
    from monai_igg.data.dataset import build_text

    keys = covariate_keys(task)
    seen: dict[str, Mapping] = {}
    for it in items:
        seen.setdefault(str(it.get("subject")), it)
    groups = {str(it.get("diagnosis")) for it in seen.values()} & set(DOSE_GROUPS)
    if groups:  # num_templates of each diagnosis, so that each group's rho has templates behind it
        chosen = [it for g in DOSE_GROUPS if g in groups
                  for it in [x for x in seen.values() if str(x.get("diagnosis")) == g][:num_templates]]
    else:
        chosen = list(seen.values())[:num_templates]
    doses, responses, labels = [], [], []
    for it in chosen:
        src = _plain(it["source"])
        region = _plain(it["source_ventricles"])[0] if task == "brain" and "source_ventricles" in it else None
        if task == "brain" and region is None:
            continue
        for d in dose_values:
            meta = {k: it[k] for k in keys if it.get(k) is not None}
            meta[dose_key] = float(d)
            text = build_text({**it, **meta, "text": None}, task=task)
            frames = sample_fn(src[None], [text], [meta], num_samples)[0]  # (K, T+1, C, *S)
            resp = _region_ratio(frames.clamp(0, 1), src, region, task, threshold)
            doses += [float(d)] * len(resp)
            responses += resp.tolist()
            labels += [str(it.get("diagnosis"))] * len(resp)

    def rho(sel: list[int]) -> float:
        ds = [doses[i] for i in sel]
        return spearman(ds, [responses[i] for i in sel]) if len(set(ds)) > 1 else float("nan")

    per_group = {g: rho([i for i, lab in enumerate(labels) if lab == g]) for g in DOSE_GROUPS if g in groups}
    return {"pooled": rho(list(range(len(doses)))), "per_group": per_group}


def _dose_measure_check(truth: torch.Tensor, src: torch.Tensor, items: Sequence[Mapping], task: str,
                        threshold: float) -> float:
    """Spearman rho of the image-based dose measure of the true follow-ups against the true change (brain: the
    ventricular volume ratio stored with the pair; plant: its foreground ratio, so 1 by construction: NaN)."""
    if task != "brain":
        return float("nan")
    measured, true = [], []
    for i, it in enumerate(items):
        if it.get("source_ventricles") is None or not it.get("ventricle_volume_source"):
            continue
        region = _plain(it["source_ventricles"])[0].to(src.device)
        measured.append(float(_region_ratio(truth[i, None], src[i], region, task, threshold)[0]))
        true.append(float(it["ventricle_volume_target"]) / float(it["ventricle_volume_source"]))
    return spearman(true, measured) if len(set(true)) > 1 else float("nan")


def _figure(path: Path, name: str, truth: torch.Tensor, igg: torch.Tensor, detjac: torch.Tensor,
            vdms: Mapping[str, torch.Tensor]) -> None:
    """Fig. 3 style, one pair: rows true sequence (frame 0 the template, the last the follow-up) | IGG frames |
    IGG DetJac | one row per VDM; sequences ``(T+1, C, *S)``, DetJac ``(T+1, 1, *S)``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t = truth.shape[0]
    rows = [("true", truth), ("IGG", igg), ("IGG DetJac", detjac), *vdms.items()]
    fig = Figure(figsize=(1.6 * t, 1.7 * len(rows) + 0.4), dpi=110)
    FigureCanvasAgg(fig)
    show = lambda x: x.permute(1, 2, 0).clamp(0, 1).numpy() if x.shape[0] == 3 else x[0].clamp(0, 1).numpy()  # noqa: E731
    for r, (label, seq) in enumerate(rows):
        for k in range(t):
            ax = fig.add_subplot(len(rows), t, r * t + k + 1)
            if label == "IGG DetJac":
                im = ax.imshow(seq[k, 0].numpy(), cmap="coolwarm", vmin=0.5, vmax=1.5)
            else:
                ax.imshow(show(seq[k]), cmap="gray", vmin=0, vmax=1)
            ax.set_xticks([])
            ax.set_yticks([])
            if k == 0:
                ax.set_ylabel(label, fontsize=8)
            if r == 0:
                ax.set_title(f"t = {k}/{t - 1}", fontsize=8)
    fig.colorbar(im, ax=fig.axes[2 * t:3 * t], shrink=0.8, label="DetJac")
    fig.suptitle(f"{name}: frame 0 is the template; the last true frame is the follow-up", fontsize=9)
    fig.savefig(path, format="png")


def _calibrations(samplers: Mapping[str, Any], datalist: Path, task: str, metric: Any, num_steps: int,
                  reg: Mapping[str, Any], settings: Mapping[str, Any], spec: Mapping[str, Any], out: Path, name: str,
                  device: torch.device, seed: int, use_cov: bool) -> dict[str, BandCalibration]:
    """Each model's band calibration, fit on the validation split's pairs (never the test pairs) at the table's K."""
    from monai_igg.data import LongitudinalDataset

    if not json.loads(datalist.read_text()).get("validation"):
        logger.info("%s: no validation pairs, the bands stay uncalibrated", name)
        return {}
    val = LongitudinalDataset(datalist, "validation", task=task, load_ground_truth=True)
    count = len(val) if settings["max_pairs"] is None else min(len(val), int(settings["max_pairs"]))
    items = [val[i] for i in range(count)]
    truth = frame_dataset(items, metric, num_steps, covariates=None, register_kwargs=reg,
                          cache_file=out / "cache" / f"frames_{name}_validation.pt",
                          description={"dataset": name, "split": "validation", "n": len(items)}).targets.to(device)
    src = torch.stack([_plain(i["source"]) for i in items]).to(device)
    texts = [str(i.get("text") or "") for i in items]
    keys = covariate_keys(task)
    covs = [{k: i[k] for k in keys if i.get(k) is not None} for i in items] if use_cov else None
    mask = _masks(src, task, spec["foreground_threshold"])[:, None]
    subjects = sorted({str(i.get("subject")) for i in items})
    k_s, steps = int(settings["num_samples"]), int(settings["num_inference_steps"])
    found = {}
    for model, sampler in samplers.items():
        gen = torch.Generator(device=device).manual_seed(seed + 2)  # not the test samples' noise
        r = sampler.sample(src, texts, covs, num_samples=k_s, num_inference_steps=steps, generator=gen)
        frames = r.images.reshape(len(items), k_s, *r.images.shape[1:]) if isinstance(r, IGGSample) else r
        found[model] = BandCalibration.fit(frames.clamp(0, 1), truth, mask=mask, subjects=subjects)
        logger.info("%s: %s band calibrated on %d validation pairs (2σ half-width %.2f sds)", name, model,
                    len(items), found[model].half_width(2.0))
    return found


def _row(gen: Mapping[str, Any], ssim: Mapping[str, Any], topo: float, folding: float | None,
         rho: Mapping[str, Any], cover: Mapping[str, Any], calibrated: Mapping[str, Any] | None,
         calibration: BandCalibration | None, diversity: Mapping[str, float] | None,
         wall: float | None) -> dict[str, Any]:
    frames = slice(1, None)  # frame 0 is the template for both models
    k2 = cover["ks"].index(2.0)
    per_group = {f"dose_rho_{g}": rho["per_group"].get(g) for g in DOSE_GROUPS}
    return {
        "sequence_frechet": gen["sequence_frechet"], "fid": gen["fid"], "fid_per_frame": gen["fid_per_frame"],
        "kid": gen["kid_mean"], "kid_std": gen["kid_std"], "is": gen["is_mean"], "is_std": gen["is_std"],
        "ssim": float(np.mean(ssim["ssim_mean"][frames])), "ssim_std": float(np.mean(ssim["ssim_std"][frames])),
        "ssim_per_frame": ssim["ssim_mean"],
        "template_ssim": float(np.mean(ssim["template_ssim_mean"][frames])),
        "topology_error_rate": topo, "folding_fraction": folding, "dose_rho": rho["pooled"], **per_group,
        "band_coverage_2sd": cover["coverage"][k2], "band_coverage": cover,
        "band_coverage_2sd_calibrated": calibrated["coverage"][k2] if calibrated else None,
        "band_coverage_calibrated": calibrated, "band_calibration": calibration.to_dict() if calibration else None,
        "diversity_ratio": diversity["ratio"] if diversity else None, "diversity": diversity,
        "train_wall_time_s": wall,
    }


def run_table1(
    output_dir: PathLike,
    full: bool = False,
    seed: int = 0,
    datasets: Sequence[str] = ("brain", "plant"),
    bundles_dir: PathLike | None = None,
    device: Any = None,
    num_samples: int | None = None,
    max_pairs: int | None = None,
    max_epochs: int | None = None,
    num_inference_steps: int | None = None,
    extractor: torch.nn.Module | None = None,
    simulation_overrides: Mapping[str, Mapping[str, Any]] | None = None,
    vdm_config_overrides: Mapping[str, Any] | None = None,
    dose_templates: int | None = None,
    register_kwargs: Mapping[str, Any] | None = None,
    train_igg: bool = True,
) -> dict[str, Any]:
    """Train / load both models per dataset, sample, score, and write ``table1.json`` / ``table1.md`` and figures.

    Args:
        output_dir: results folder (also holds the cohorts, caches and the VDM weights).
        full: the GPU setting (pixel-level VDM, more samples and steps; :func:`table1_settings`).
        seed: seed of training and sampling.
        datasets: names of :data:`TABLE1_DATASETS`.
        bundles_dir: the folder of the bundles (default: the repository's ``bundles``).
        device: torch device (default CUDA if available).
        num_samples, max_pairs, num_inference_steps, dose_templates: override the settings (tests use small ones).
        max_epochs: override the stage-2 epochs of IGG and the VDMs (default: the bundle's).
        extractor: the feature extractor (default :class:`InceptionFeatureExtractor`).
        simulation_overrides: per dataset, entries replacing the bundle's ``simulation`` (tests: tiny cohorts).
        vdm_config_overrides: entries replacing the bundle's ``diffusion_config`` for the VDM.
        register_kwargs: LDDMM settings (:func:`monai_igg.geodesic.register`) of the pairs that store no ``v0``
            (the plant cohort); default ``sigma=0.05, max_iter=100``.
        train_igg: train IGG's stage 2 here, on the shipped autoencoder, with the bundle's own stage-2 trainer
            and budget, timed in the same process as the VDMs (default); False: use the shipped stage-2 weights.

    Returns:
        the table dict (also in ``table1.json``).

    Raises:
        ValueError: an unknown dataset name.
    """
    unknown = [d for d in datasets if d not in TABLE1_DATASETS]
    if unknown:
        raise ValueError(f"datasets must be among {sorted(TABLE1_DATASETS)}, got {list(datasets)}.")
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    bundles = Path(bundles_dir) if bundles_dir is not None else Path(__file__).resolve().parents[2] / "bundles"
    device = torch.device(device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu"))
    settings = dict(table1_settings(full))
    for key, value in (("num_samples", num_samples), ("max_pairs", max_pairs),
                       ("num_inference_steps", num_inference_steps), ("dose_templates", dose_templates)):
        if value is not None:
            settings[key] = value
    extractor = extractor if extractor is not None else InceptionFeatureExtractor(batch_size=32).to(device)
    table: dict[str, Any] = {"settings": {**settings, "seed": seed, "full": full, "device": str(device)},
                             "datasets": {}}
    for name in datasets:
        spec = TABLE1_DATASETS[name]
        task, thr, tol = spec["task"], spec["mask_threshold"], spec["mask_tolerance"]
        bundle_dir = bundles / spec["bundle"]
        parser = _bundle_parser(bundle_dir, out / "bundle_outputs" / name)
        if vdm_config_overrides:
            cfg = dict(parser["diffusion_config"])
            cfg.update(vdm_config_overrides)
            parser["diffusion_config"] = cfg
        sim = dict(parser.get_parsed_content("simulation"))
        sim.update((simulation_overrides or {}).get(name, {}))
        data_dir = simulated_dataset_dir(out / "data" / name, task=task, **sim)
        datalist = Path(data_dir) / "datalist.json"
        from monai_igg.data import LongitudinalDataset

        train = LongitudinalDataset(datalist, "training", task=task, load_ground_truth=True)
        test = LongitudinalDataset(datalist, "test", task=task, load_ground_truth=True)
        test_items = [test[i] for i in range(len(test) if settings["max_pairs"] is None
                                               else min(len(test), settings["max_pairs"]))]
        train_items = [train[i] for i in range(len(train))]
        igg_file, igg_info = None, {"wall_time_s": None, "loaded": True, "shipped": True}
        if train_igg:
            igg_file, igg_info = _train_igg_stage2(name, bundle_dir, datalist, out, device, seed, max_epochs)
            parser["diffusion_file"] = str(igg_file)
            logger.info("%s: IGG stage 2 ready (%s)", name, igg_info)
        autoencoder, igg, text_encoder = _load_igg(parser, device)
        logger.info("%s: IGG loaded (autoencoder of %s); %d training / %d held-out pairs", name, bundle_dir,
                    len(train_items), len(test_items))
        doc = json.loads(datalist.read_text())
        metric = (doc.get("params") or {}).get("metric") or parser.get_parsed_content("metric")
        reg = dict(register_kwargs) if register_kwargs is not None else {"sigma": 0.05, "max_iter": 100}
        vdms = {}
        for row_name, residual in VDM_VARIANTS.items():
            vdms[row_name] = _train_vdm(name, parser, igg, train_items, metric, text_encoder, settings, out, device,
                                        seed, max_epochs, reg, residual=residual)
            logger.info("%s: %s ready (%s)", name, row_name, vdms[row_name][1])
        num_steps = int(parser.get_parsed_content("num_steps"))
        truth_ds = frame_dataset(test_items, metric, num_steps, covariates=None, register_kwargs=reg,
                                 cache_file=out / "cache" / f"frames_{name}_test.pt",
                                 description={"dataset": name, "split": "test", "n": len(test_items)})
        truth = truth_ds.targets.to(device)  # (N, T+1, C, *S)
        src = torch.stack([_plain(i["source"]) for i in test_items]).to(device)
        texts = [str(i.get("text") or "") for i in test_items]
        keys = covariate_keys(task)
        use_cov = igg.covariate_embedding is not None
        covs = [{k: i[k] for k in keys if i.get(k) is not None} for i in test_items] if use_cov else None
        k_s, steps = int(settings["num_samples"]), int(settings["num_inference_steps"])
        gen = torch.Generator(device=device).manual_seed(seed)
        samplers: dict[str, Any] = {"IGG": IGGSampler(autoencoder, igg, text_encoder, device=device, progress=False)}
        res = samplers["IGG"].sample(src, texts, covs, num_samples=k_s, num_inference_steps=steps, generator=gen)
        n = src.shape[0]
        generated = {"IGG": res.images.reshape(n, k_s, *res.images.shape[1:]).clamp(0, 1)}
        for row_name, (vdm, _) in vdms.items():
            gen = torch.Generator(device=device).manual_seed(seed)
            samplers[row_name] = VDMSampler(vdm, text_encoder, device=device)
            generated[row_name] = samplers[row_name].sample(src, texts, covs, num_samples=k_s,
                                                            num_inference_steps=steps, generator=gen).clamp(0, 1)
        logger.info("%s: sampled %d x %d sequences of each model; scoring", name, n, k_s)
        real_feats = sequence_features(truth, extractor)
        mask = _masks(src, task, spec["foreground_threshold"])[:, None]
        calibrations = _calibrations(samplers, datalist, task, metric, num_steps, reg, settings, spec, out, name,
                                     device, seed, use_cov) if k_s >= 2 else {}
        win = min(7, *src.shape[2:])
        rows: dict[str, Any] = {}
        for model, frames in generated.items():
            flat = frames.flatten(0, 1)
            g = generation_metrics(truth, flat, extractor, real_features=real_feats, seed=seed)
            s = ssim_per_frame(flat, truth.repeat_interleave(k_s, 0), src.repeat_interleave(k_s, 0), win_size=win)
            topo = _topology(frames, src, task, thr, tol)
            folding = float(res.folding_fraction.mean()) if model == "IGG" else None

            def sample_fn(t, tx, cv, k, sampler=samplers[model], use_cov=use_cov, steps=steps):
                r = sampler.sample(t, tx, cv if use_cov else None, num_samples=k, num_inference_steps=steps,
                                   generator=torch.Generator(device=device).manual_seed(seed + 1))
                return r.images.reshape(t.shape[0], k, *r.images.shape[1:]) if isinstance(r, IGGSample) else r

            rho = _dose_rho(sample_fn, test_items, task, spec["dose"], spec["dose_values"],
                            int(settings["dose_templates"]), int(settings["dose_samples"]),
                            spec["foreground_threshold"])
            cover = band_coverage(frames, truth, mask=mask) if k_s >= 2 else {"ks": [2.0], "coverage": [float("nan")]}
            cal = calibrations.get(model)
            calibrated = band_coverage(frames, truth, mask=mask, calibration=cal) if cal is not None else None
            diversity = (sample_diversity(frames[:, :, 1:], truth[:, 1:], mask[:, None].bool())
                         if k_s >= 2 else None)
            wall = igg_info["wall_time_s"] if model == "IGG" else vdms[model][1].get("wall_time_s")
            rows[model] = _row(g, s, topo, folding, rho, cover, calibrated, cal, diversity, wall)
        # identities of the metrics on this data: a set against itself (FID ~ 0, KID ~ 0 up to its unbiasedness);
        # the true sequences keep the template's topology (the masks' tolerance is right) and the image-based dose
        # measure follows the true change
        few = generated["IGG"][: min(n, 8), 0]
        igg_feats = sequence_features(few, extractor)["pool"].flatten(0, 1)
        real_pool = real_feats["pool"].flatten(0, 1)
        checks = {"fid_real_vs_real": float(fid(real_pool, real_pool)),
                  "fid_igg_vs_igg": float(fid(igg_feats, igg_feats)),
                  "kid_real_vs_real": float(kid(real_pool, real_pool, num_subsets=10,
                                                subset_size=min(100, real_pool.shape[0]))[0]),
                  "topology_error_rate_truth": _topology(truth[:, None], src, task, thr, tol),
                  "dose_measure_vs_truth_rho": _dose_measure_check(truth, src, test_items, task,
                                                                   spec["foreground_threshold"])}
        table["datasets"][name] = {"pairs": n, "samples_per_pair": k_s, "image_shape": list(src.shape[2:]),
                                   "num_frames": int(truth.shape[1]), "igg": igg_info,
                                   "vdm": {m: info for m, (_, info) in vdms.items()}, "models": rows,
                                   "template_ssim": rows["IGG"]["template_ssim"], "self_checks": checks,
                                   "topology_masks": {"threshold": thr, "tolerance": tol}}
        _figure(out / f"fig3_{name}.png", name, truth[0].cpu(), generated["IGG"][0, 0].cpu(), res.detjac[0].cpu(),
                {m: generated[m][0, 0].cpu() for m in vdms})
        if k_s >= 2:
            curves = {m: rows[m]["band_coverage"] for m in rows}
            curves.update({f"{m}, calibrated": rows[m]["band_coverage_calibrated"] for m in rows
                           if rows[m]["band_coverage_calibrated"] is not None})
            plot_band_reliability(curves, out / f"band_reliability_{name}.png",
                                  title=f"{name}: coverage of mean ± kσ (raw; calibrated on validation)")
    write_table1(table, out)
    return table


def _fmt(value: Any, std: Any = None) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float) and not np.isfinite(value):
        return "n/a"
    text = f"{value:.4g}"
    return f"{text} ± {std:.2g}" if std is not None and np.isfinite(std) else text


def write_table1(table: Mapping[str, Any], output_dir: PathLike) -> tuple[Path, Path]:
    """Write ``table1.json`` and ``table1.md`` (one row per dataset and model) into ``output_dir``.

    Returns:
        the two paths.
    """
    out = Path(output_dir)
    json_path = out / "table1.json"
    json_path.write_text(json.dumps(table, indent=2, default=float))
    lines = ["| dataset | model | " + " | ".join(h for _, h in TABLE1_COLUMNS) + " | stage-2 train wall time (s) |",
             "|" + "---|" * (len(TABLE1_COLUMNS) + 3)]
    for name, d in table["datasets"].items():
        for model, r in d["models"].items():
            cells = []
            for key, _ in TABLE1_COLUMNS:
                std = r.get(f"{key}_std") if key in ("kid", "ssim", "is") else None
                cells.append(_fmt(r.get(key), std))
            lines.append(f"| {name} | {model} | " + " | ".join(cells) + f" | {_fmt(r.get('train_wall_time_s'))} |")
    lines.append("")
    for name, d in table["datasets"].items():
        igg, vdm = d["igg"], next(iter(d["vdm"].values()))
        trained = ("trained here" if not igg.get("loaded") else
                   "the bundle's shipped weights (not timed)" if igg.get("shipped") else "loaded from an earlier run")
        checks = d["self_checks"]
        lines.append(
            f"{name}: {d['pairs']} held-out pairs x {d['samples_per_pair']} samples, frames {d['num_frames']} of "
            f"{d['image_shape']}; template-only SSIM {d['template_ssim']:.4g}. IGG's stage 2: {trained}, on the "
            f"shipped autoencoder. VDMs ({', '.join(d['vdm'])}): patch size {vdm['patch_size']}, {vdm['epochs']} "
            f"epochs, batch {vdm['batch_size']} (IGG's stage 2: {vdm['igg_stage2_epochs']} epochs, the same batch). "
            f"Topology masks: intensity >= {d['topology_masks']['threshold']} with features persisting over "
            f"+-{d['topology_masks']['tolerance']}; the true sequences' topology-error rate is "
            f"{_fmt(checks['topology_error_rate_truth'])}; the image-based dose measure on the true follow-ups "
            f"against the true change: Spearman {_fmt(checks['dose_measure_vs_truth_rho'])}.")
    md_path = out / "table1.md"
    md_path.write_text("\n".join(lines) + "\n")
    return json_path, md_path
