"""IGG stage 2: training the latent geodesic diffusion on latents of the frozen stage-1 autoencoder.

Pieces (all usable from MONAI bundle configs):

- :func:`compute_latents`: runs the frozen autoencoder once over (template, target) pairs, encodes
  every text once, converts covariates, and returns a :class:`LatentDataset` (optionally cached on
  disk, keyed by a fingerprint of the autoencoder weights).
- :class:`Stage2Trainer`: a MONAI ``SupervisedTrainer`` whose iteration draws noise and timesteps,
  noises the normalised latents with the MONAI scheduler, predicts the noise with conditioning dropout
  (the network is in training mode), takes an optimiser step and updates the EMA weights.
- :class:`Stage2Evaluator`: a MONAI ``SupervisedEvaluator`` whose iteration *samples* a sequence per
  validation pair with the EMA weights (:class:`~monai_igg.engines.sampler.IGGSampler`) and scores
  it: SSIM of the last frame against the real follow-up and the folded-voxel fraction.
- :func:`build_stage2_trainer`: the standard assembly — MONAI ``StatsHandler``,
  ``TensorBoardStatsHandler``, ``CheckpointSaver`` (network, EMA, optimiser, trainer state),
  ``CheckpointLoader`` for resume, ``ValidationHandler`` — plus a progress bar.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from ignite.metrics import Metric
from monai.data import list_data_collate
from monai.engines import SupervisedEvaluator, SupervisedTrainer
from monai.handlers import (
    CheckpointLoader,
    StatsHandler,
    TensorBoardStatsHandler,
    ValidationHandler,
)
from monai.metrics import SSIMMetric
from monai.utils import CommonKeys as Keys
from torch import nn
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from monai_igg.engines.checkpoint import (
    AtomicCheckpointSaver,
    atomic_torch_save,
    find_latest_checkpoint,
    load_checkpoint_file,
)
from monai_igg.engines.sampler import IGGSampler
from monai_igg.networks.diffusion import LatentGeodesicDiffusion
from monai_igg.networks.ema import ExponentialMovingAverage
from monai_igg.networks.guidance import build_scheduler
from monai_igg.networks.text import (
    CovariateEmbedding,
    CovariateSpec,
    TextEmbedding,
    TextEncoder,
    covariates_to_tensor,
)

__all__ = [
    "LatentDataset",
    "compute_latents",
    "Stage2Trainer",
    "Stage2Evaluator",
    "build_stage2_trainer",
    "find_last_checkpoint",
    "autoencoder_fingerprint",
    "load_diffusion",
    "train_diffusion",
]

logger = logging.getLogger(__name__)

#: keys of a :class:`LatentDataset` item
LATENT, TEMPLATE, TARGET, TEXT = "latent", "template", "target", "text"
TEXT_TOKENS, TEXT_MASK, TEXT_POOLED, COVARIATES = "text_tokens", "text_mask", "text_pooled", "covariates"


# --------------------------------------------------------------------------------------------------
# latents, computed once
# --------------------------------------------------------------------------------------------------
class LatentDataset(Dataset):
    """Latent geodesics with their conditions, one dict per training pair.

    Items: ``latent`` ``(T+1, C, *s)`` (un-normalised), ``template`` and ``target`` ``(C_img, *S)``,
    ``text`` (str), ``text_tokens`` ``(L, E)``, ``text_mask`` ``(L,)``, ``text_pooled`` ``(E,)`` and,
    when covariates were given, ``covariates`` ``(K,)`` (NaN = missing).

    Args:
        latents, templates, targets: stacked tensors ``(N, ...)``.
        texts: N strings.
        text: the :class:`TextEmbedding` of the N texts (one common token length).
        covariates: ``(N, K)`` or ``None``.
        fingerprint: identifies the autoencoder that produced the latents.
    """

    def __init__(self, latents: torch.Tensor, templates: torch.Tensor, targets: torch.Tensor,
                 texts: Sequence[str], text: TextEmbedding, covariates: torch.Tensor | None = None,
                 fingerprint: str = "") -> None:
        n = latents.shape[0]
        sizes = {"templates": templates.shape[0], "targets": targets.shape[0], "texts": len(texts),
                 "text": text.batch_size}
        if covariates is not None:
            sizes["covariates"] = covariates.shape[0]
        bad = {k: v for k, v in sizes.items() if v != n}
        if bad:
            raise ValueError(f"latents has {n} items but {bad}.")
        self.latents, self.templates, self.targets = latents, templates, targets
        self.texts, self.text, self.covariates = list(texts), text, covariates
        self.fingerprint = fingerprint

    def __len__(self) -> int:
        return int(self.latents.shape[0])

    def __getitem__(self, i: int) -> dict[str, Any]:
        item = {
            LATENT: self.latents[i], TEMPLATE: self.templates[i], TARGET: self.targets[i], TEXT: self.texts[i],
            TEXT_TOKENS: self.text.tokens[i], TEXT_MASK: self.text.mask[i], TEXT_POOLED: self.text.pooled[i],
        }
        if self.covariates is not None:
            item[COVARIATES] = self.covariates[i]
        return item

    def subset(self, indices: Sequence[int]) -> LatentDataset:
        idx = torch.as_tensor(list(indices), dtype=torch.long)
        return LatentDataset(
            self.latents[idx], self.templates[idx], self.targets[idx], [self.texts[i] for i in idx.tolist()],
            self.text[idx], None if self.covariates is None else self.covariates[idx], self.fingerprint,
        )

    def state(self) -> dict[str, Any]:
        return {
            "latents": self.latents, "templates": self.templates, "targets": self.targets, "texts": self.texts,
            "text_tokens": self.text.tokens, "text_mask": self.text.mask, "text_pooled": self.text.pooled,
            "covariates": self.covariates, "fingerprint": self.fingerprint,
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the dataset to ``path`` atomically (a reader never sees a half-written cache).

        Returns:
            the path.
        """
        return atomic_torch_save(self.state(), path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> LatentDataset:
        """Read a dataset written by :meth:`save` (plain tensors only: ``weights_only=True``).

        Raises:
            FileNotFoundError: a missing file.
            ValueError: a truncated, corrupt or foreign file, or one that lacks entries (names the file).
        """
        need = ("latents", "templates", "targets", "texts", "text_tokens", "text_mask", "text_pooled")
        s = load_checkpoint_file(path, map_location="cpu", required_keys=need, kind="latent cache")
        return cls(s["latents"], s["templates"], s["targets"], s["texts"],
                   TextEmbedding(s["text_tokens"], s["text_mask"], s["text_pooled"]), s.get("covariates"),
                   s.get("fingerprint", ""))


def autoencoder_fingerprint(autoencoder: nn.Module) -> str:
    """SHA-1 of the autoencoder's configuration and weights (a latent cache is valid only for them)."""
    h = hashlib.sha1()
    config = getattr(autoencoder, "config", None)
    h.update(json.dumps(config, sort_keys=True, default=str).encode())
    for name, t in sorted(autoencoder.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().to("cpu", torch.float64).contiguous().numpy().tobytes())
    return h.hexdigest()


def _as_loader(data: Any, batch_size: int) -> Iterable:
    if isinstance(data, DataLoader):
        return data
    return DataLoader(data, batch_size=batch_size, shuffle=False, collate_fn=list_data_collate)


def _plain(x: torch.Tensor) -> torch.Tensor:
    return x.as_tensor() if hasattr(x, "as_tensor") else x


@torch.no_grad()
def compute_latents(
    autoencoder: nn.Module,
    data: Any,
    text_encoder: TextEncoder | None = None,
    covariates: Sequence[CovariateSpec | Mapping] | CovariateEmbedding | None = None,
    device: torch.device | str = "cpu",
    batch_size: int = 8,
    source_key: str = "source",
    target_key: str = "target",
    text_key: str = "text",
    covariate_key: str | None = None,
    text_length: int | None = None,
    cache_file: str | os.PathLike | None = None,
    progress: bool = True,
) -> LatentDataset:
    """Encode every training pair once with the frozen stage-1 autoencoder.

    Args:
        autoencoder: trained NeurEPDiff autoencoder (set to eval; no gradients).
        data: a sequence / MONAI dataset of dicts, or a DataLoader of collated dicts, with
            ``source_key`` and ``target_key`` images ``(C, *S)`` (``(B, C, *S)`` batched), optional
            ``text_key`` strings and covariates.
        text_encoder: encodes the texts (each distinct text once); ``None`` -> all texts null.
        covariates: the covariate specs (or the diffusion's ``CovariateEmbedding``) to read; values come
            from the keys named by the specs (and aliases), or from one vector key ``covariate_key``.
        device: where the autoencoder runs.
        batch_size: pairs per autoencoder call when ``data`` is not a DataLoader.
        source_key, target_key, text_key, covariate_key: dictionary keys.
        text_length: token length of the stored text embedding (default: the longest text).
        cache_file: ``.pt`` file; when it exists and was made by the same autoencoder it is loaded
            instead of recomputing; otherwise (also when it is unreadable, with a warning naming it) it is
            written, atomically.
        progress: progress bar.

    Returns:
        :class:`LatentDataset`.

    Raises:
        ValueError: missing keys, a text that is not a string, or an empty dataset.
    """
    fingerprint = autoencoder_fingerprint(autoencoder)
    if cache_file is not None and Path(cache_file).is_file():
        try:
            cached: LatentDataset | None = LatentDataset.load(cache_file)
        except ValueError as e:
            # a cache is derived data: an unreadable one (e.g. from a killed run) is rebuilt, not fatal
            msg = f"{e} Recomputing the latents and overwriting it."
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
            logger.warning(msg)
            cached = None
        n = len(data) if hasattr(data, "__len__") and not isinstance(data, DataLoader) else None
        if cached is not None and cached.fingerprint == fingerprint and (n is None or n == len(cached)):
            logger.info("latents loaded from cache %s", cache_file)
            return cached
        if cached is not None:
            logger.info("latent cache %s is stale (other autoencoder or data size); recomputing", cache_file)
    specs = None
    if isinstance(covariates, CovariateEmbedding):
        specs = covariates.specs
    elif covariates is not None:
        specs = [CovariateSpec.from_any(s) for s in covariates]
    autoencoder = autoencoder.to(device).eval()
    lat, tmpl, targ, cov = [], [], [], []
    texts: list[str] = []
    for batch in tqdm(_as_loader(data, batch_size), desc="stage-2 latents", disable=not progress):
        for key in (source_key, target_key):
            if key not in batch:
                raise ValueError(f"data items need key {key!r}, got keys {sorted(batch)}.")
        src = _plain(batch[source_key]).to(device, torch.float32)
        tgt = _plain(batch[target_key]).to(device, torch.float32)
        z = autoencoder.propagate(autoencoder.encode(src, tgt))
        lat.append(z.cpu())
        tmpl.append(src.cpu())
        targ.append(tgt.cpu())
        b = src.shape[0]
        t = batch.get(text_key, [""] * b)
        t = [t] if isinstance(t, str) else list(t)
        if len(t) != b or any(not isinstance(x, str) for x in t):
            raise ValueError(f"data key {text_key!r} must hold one str per item, got {t!r}.")
        texts += t
        if specs is not None:
            if covariate_key is not None:
                if covariate_key not in batch:
                    raise ValueError(f"data items need covariate key {covariate_key!r}.")
                raw: Any = _plain(torch.as_tensor(batch[covariate_key]))
            else:
                names = {n for s in specs for n in (s.name, *s.aliases)}
                raw = {k: v for k, v in batch.items() if k in names}
            cov.append(covariates_to_tensor(specs, raw, b))
    if not lat:
        raise ValueError("data is empty.")
    if text_encoder is None:
        if any(t.strip() for t in texts):
            logger.warning("texts present but no text_encoder given: every text is treated as null")
        dim = 1
        text = TextEmbedding.null(len(texts), dim)
    else:
        text = text_encoder.encode(texts)
    if text_length is not None:
        text = text.fit_length(text_length)
    ds = LatentDataset(torch.cat(lat), torch.cat(tmpl), torch.cat(targ), texts, text,
                       torch.cat(cov) if specs is not None else None, fingerprint)
    if cache_file is not None:
        ds.save(cache_file)
    return ds


def _unwrap(network: nn.Module) -> LatentGeodesicDiffusion:
    """The diffusion network inside a (Distributed)DataParallel wrapper, or the network itself."""
    net = network.module if isinstance(network, (nn.DataParallel, nn.parallel.DistributedDataParallel)) else network
    if not isinstance(net, LatentGeodesicDiffusion):
        raise ValueError(f"network must be a LatentGeodesicDiffusion (optionally wrapped), got {type(net).__name__}.")
    return net


class _ConfigState:
    """Lets ``CheckpointSaver`` store the network's constructor arguments; refuses a foreign checkpoint."""

    def __init__(self, network: nn.Module) -> None:
        self.config = dict(_unwrap(network).config)

    def state_dict(self) -> dict:
        return dict(self.config)

    def load_state_dict(self, state_dict: Mapping) -> None:
        if dict(state_dict) != self.config:
            raise ValueError(f"checkpoint was written for config {dict(state_dict)}, this network has {self.config}.")


def load_diffusion(checkpoint: str | os.PathLike, map_location: torch.device | str = "cpu",
                   use_ema: bool = True) -> LatentGeodesicDiffusion:
    """Rebuild the diffusion network from a stage-2 checkpoint (``config`` + ``network`` [+ ``ema``]).

    Args:
        checkpoint: a file written by :func:`build_stage2_trainer`'s ``CheckpointSaver``.
        map_location: device of the weights.
        use_ema: load the EMA weights (those used for sampling) when the checkpoint has them.

    Returns:
        the model on ``map_location``, in eval mode.

    Raises:
        FileNotFoundError: missing file.
        ValueError: the file is truncated, corrupt or not a plain-tensor checkpoint, lacks ``config`` /
            ``network``, or belongs to another model (e.g. a stage-1 autoencoder checkpoint); the message names
            the file.
    """
    path = Path(checkpoint)
    state = load_checkpoint_file(path, map_location=map_location, kind="stage-2 (diffusion) checkpoint")
    if "config" not in state or "network" not in state:
        raise ValueError(f"'{path}' is not a stage-2 checkpoint with 'config' and 'network' (found {sorted(state)}).")
    config = state["config"]
    looks_stage1 = isinstance(config, Mapping) and "num_train_timesteps" not in config and (
        "fno_modes" in config or "metric" in config or "downsample" in config
    )
    hint = " It looks like a stage-1 (autoencoder) checkpoint: pass it as the autoencoder file." if looks_stage1 else ""
    try:
        model = LatentGeodesicDiffusion.from_config(config)
    except (TypeError, ValueError, KeyError) as e:
        raise ValueError(f"'{path}' does not hold a LatentGeodesicDiffusion configuration ({e}).{hint}") from e
    weights = state["network"]
    if use_ema and "ema" in state:
        prefix = "module."
        weights = {k[len(prefix):]: v for k, v in state["ema"].items() if k.startswith(prefix)}
    try:
        model.load_state_dict(weights)
    except (RuntimeError, TypeError, AttributeError) as e:
        raise ValueError(f"the weights in '{path}' do not fit its LatentGeodesicDiffusion configuration: {e}") from e
    return model.to(map_location).eval()


def _batch_conditions(batch: Mapping[str, Any], device: torch.device) -> tuple[Any, TextEmbedding | None, Any]:
    template = _plain(batch[TEMPLATE]).to(device, torch.float32)
    text = None
    if TEXT_TOKENS in batch:
        text = TextEmbedding(batch[TEXT_TOKENS], batch[TEXT_MASK], batch[TEXT_POOLED]).to(device)
    cov = batch.get(COVARIATES)
    return template, text, None if cov is None else cov.to(device)


def _text_for(network: LatentGeodesicDiffusion, text: TextEmbedding | None) -> TextEmbedding | None:
    # a dataset built without a text encoder holds 1-d null texts: hand the model its own null
    if text is not None and text.embedding_dim != network.text_embed_dim and bool(text.is_null.all()):
        return None
    return text


# --------------------------------------------------------------------------------------------------
# the trainer
# --------------------------------------------------------------------------------------------------
class Stage2Trainer(SupervisedTrainer):
    """MONAI ``SupervisedTrainer`` for the latent geodesic diffusion (L2 loss).

    One iteration: normalise the batch's latents, draw ``tau ~ U{0..T-1}`` and ``eps ~ N(0, I)``, noise
    the latents with ``noise_scheduler.add_noise``, predict the network's ``prediction_type`` target
    (``eps``, the velocity ``v`` or ``z_0``) with conditioning dropout (the network's training mode),
    ``loss = loss_function(pred, target)``, backward, optimiser step, EMA update.

    Args:
        device, max_epochs, train_data_loader, optimizer, epoch_length, train_handlers, amp,
            amp_kwargs, key_train_metric, additional_metrics: as in ``SupervisedTrainer``; the loader
            yields collated :class:`LatentDataset` items.
        network: :class:`~monai_igg.networks.diffusion.LatentGeodesicDiffusion`.
        noise_scheduler: the MONAI training scheduler (default: DDPM with the network's schedule).
        ema: optional :class:`~monai_igg.networks.ema.ExponentialMovingAverage` updated every step.
        loss_function: default ``nn.MSELoss()``.
        grad_clip: optional max gradient norm.
    """

    def __init__(self, device: torch.device | str, max_epochs: int, train_data_loader: Iterable,
                 network: LatentGeodesicDiffusion, optimizer: torch.optim.Optimizer,
                 noise_scheduler: Any = None, ema: ExponentialMovingAverage | None = None,
                 loss_function: Any = None, grad_clip: float | None = None, **kwargs: Any) -> None:
        kwargs.setdefault("decollate", False)
        super().__init__(device=device, max_epochs=max_epochs, train_data_loader=train_data_loader,
                         network=network, optimizer=optimizer,
                         loss_function=loss_function if loss_function is not None else nn.MSELoss(), **kwargs)
        core = _unwrap(network)
        if noise_scheduler is None:
            noise_scheduler = build_scheduler("ddpm", core.num_train_timesteps, core.schedule,
                                              prediction_type=core.prediction_type)
        if int(noise_scheduler.num_train_timesteps) != core.num_train_timesteps:
            raise ValueError(
                f"noise_scheduler has num_train_timesteps={noise_scheduler.num_train_timesteps}, the network "
                f"says {core.num_train_timesteps}."
            )
        if str(noise_scheduler.prediction_type) != core.prediction_type:
            raise ValueError(
                f"noise_scheduler has prediction_type={noise_scheduler.prediction_type!r}, the network predicts "
                f"{core.prediction_type!r}."
            )
        self.noise_scheduler = noise_scheduler
        self.ema = ema
        self.grad_clip = grad_clip

    def _iteration(self, engine: Any, batchdata: dict[str, Any]) -> dict:
        if batchdata is None:
            raise ValueError("Must provide batch data for current iteration.")
        device = engine.state.device
        net = engine.network
        core = _unwrap(net)
        z = core.normalize(_plain(batchdata[LATENT]).to(device, torch.float32))
        template, text, cov = _batch_conditions(batchdata, device)
        text = _text_for(core, text)
        noise = torch.randn_like(z)
        t = torch.randint(0, self.noise_scheduler.num_train_timesteps, (z.shape[0],), device=device).long()
        self.noise_scheduler.to(device)
        noisy = self.noise_scheduler.add_noise(original_samples=z, noise=noise, timesteps=t)
        if core.prediction_type == "v_prediction":
            target = self.noise_scheduler.get_velocity(z, noise, t)
        elif core.prediction_type == "sample":
            target = z
        else:
            target = noise
        engine.state.output = {Keys.IMAGE: noisy, Keys.LABEL: target}
        net.train()
        engine.optimizer.zero_grad(set_to_none=engine.optim_set_to_none)

        def _step() -> None:
            pred = net(noisy, t, template=template, text=text, covariates=cov)
            engine.state.output[Keys.PRED] = pred
            engine.state.output[Keys.LOSS] = engine.loss_function(pred, target).mean()

        if engine.amp and engine.scaler is not None:
            with torch.autocast("cuda", **engine.amp_kwargs):
                _step()
            engine.scaler.scale(engine.state.output[Keys.LOSS]).backward()
            if self.grad_clip is not None:
                engine.scaler.unscale_(engine.optimizer)
                nn.utils.clip_grad_norm_(net.parameters(), self.grad_clip)
            engine.scaler.step(engine.optimizer)
            engine.scaler.update()
        else:
            _step()
            engine.state.output[Keys.LOSS].backward()
            if self.grad_clip is not None:
                nn.utils.clip_grad_norm_(net.parameters(), self.grad_clip)
            engine.optimizer.step()
        if self.ema is not None:
            self.ema.update(core)
        engine.state.output[Keys.LOSS] = engine.state.output[Keys.LOSS].detach()
        return engine.state.output


# --------------------------------------------------------------------------------------------------
# validation by sampling
# --------------------------------------------------------------------------------------------------
class _SampleMean(Metric):
    """Mean of per-sample values ``(B,)`` over all validation samples (ignite's ``Average`` would treat a
    1-d tensor as one feature vector)."""

    def reset(self) -> None:
        self._sum, self._count = 0.0, 0

    def update(self, output: torch.Tensor) -> None:
        v = torch.as_tensor(output).detach().reshape(-1).to(torch.float64)
        self._sum += float(v.sum())
        self._count += int(v.numel())

    def compute(self) -> float:
        return self._sum / self._count if self._count else float("nan")


class Stage2Evaluator(SupervisedEvaluator):
    """Samples one sequence per validation pair and scores it against the real follow-up.

    Output per iteration: ``pred`` (last sampled frame ``(B, C, *S)``), ``label`` (the target),
    ``ssim`` ``(B,)`` (MONAI ``SSIMMetric``, ``data_range`` from config), ``folding`` ``(B,)`` (folded
    voxel fraction) — averaged by the ignite metrics ``val_ssim`` (key metric) and ``val_folding``.

    Args:
        device, val_data_loader: as in ``SupervisedEvaluator`` (collated :class:`LatentDataset` items).
        sampler: :class:`IGGSampler` (built on the EMA weights by :func:`build_stage2_trainer`).
        num_inference_steps, image_scale, text_scale: sampling settings.
        data_range, win_size: SSIM settings.
        seed: seed of the sampling noise (same noise every validation round).
        val_handlers: MONAI handlers.
    """

    def __init__(self, device: torch.device | str, val_data_loader: Iterable, sampler: IGGSampler,
                 num_inference_steps: int = 20, image_scale: float = 1.0, text_scale: float = 1.0,
                 data_range: float = 1.0, win_size: int = 7, seed: int = 0,
                 val_handlers: Sequence | None = None, **kwargs: Any) -> None:
        metrics = {"val_ssim": _SampleMean(output_transform=lambda o: o["ssim"])}
        extra = {"val_folding": _SampleMean(output_transform=lambda o: o["folding"])}
        super().__init__(device=device, val_data_loader=val_data_loader, network=sampler.diffusion,
                         key_val_metric=metrics, additional_metrics=extra, val_handlers=val_handlers,
                         decollate=False, **kwargs)
        self.sampler = sampler
        self.num_inference_steps = num_inference_steps
        self.image_scale, self.text_scale = image_scale, text_scale
        self.seed = seed
        self.ssim = None
        self.data_range, self.win_size = data_range, win_size

    def _iteration(self, engine: Any, batchdata: dict[str, Any]) -> dict:
        device = engine.state.device
        template, text, cov = _batch_conditions(batchdata, device)
        text = _text_for(self.sampler.diffusion, text)
        target = _plain(batchdata[TARGET]).to(device, torch.float32)
        gen = torch.Generator(device=device).manual_seed(self.seed + engine.state.iteration)
        res = self.sampler.sample(template, text, cov, num_samples=1, image_scale=self.image_scale,
                                  text_scale=self.text_scale, num_inference_steps=self.num_inference_steps,
                                  generator=gen)
        last = res.images[:, -1]
        if self.ssim is None:
            win = min(self.win_size, *template.shape[2:])
            win -= 1 - win % 2  # SSIM needs an odd window
            self.ssim = SSIMMetric(spatial_dims=template.ndim - 2, data_range=self.data_range, win_size=win)
        ssim = self.ssim(last, target).reshape(-1)
        engine.state.output = {Keys.IMAGE: template, Keys.LABEL: target, Keys.PRED: last,
                               "ssim": ssim, "folding": res.folding_fraction}
        return engine.state.output


# --------------------------------------------------------------------------------------------------
# assembly
# --------------------------------------------------------------------------------------------------
def _loss_value(output: Mapping[str, Any]) -> float:
    return float(output[Keys.LOSS])


def find_last_checkpoint(directory: str | os.PathLike) -> Path | None:
    """Newest checkpoint of ``directory`` that loads (``*checkpoint_epoch=N.pt`` by N, or a newer ``*final*.pt``).

    Unreadable newer files are skipped with a warning naming them; ``None`` when nothing usable is there.
    See :func:`monai_igg.engines.checkpoint.find_latest_checkpoint`.
    """
    return find_latest_checkpoint(directory)


def build_stage2_trainer(
    network: LatentGeodesicDiffusion,
    train_data: LatentDataset | DataLoader,
    autoencoder: nn.Module | None = None,
    val_data: LatentDataset | DataLoader | None = None,
    device: torch.device | str = "cpu",
    max_epochs: int = 100,
    batch_size: int = 8,
    lr: float = 1e-4,
    weight_decay: float = 0.0,
    ema_decay: float = 0.999,
    noise_scheduler: Any = None,
    output_dir: str | os.PathLike | None = None,
    save_interval: int = 10,
    n_saved: int | None = 2,
    val_interval: int = 10,
    val_num_inference_steps: int = 20,
    val_image_scale: float = 1.0,
    val_text_scale: float = 1.0,
    resume_from: str | os.PathLike | None = None,
    fit_normalization: bool = True,
    tensorboard: bool = True,
    progress: bool = True,
    num_workers: int = 0,
    amp: bool = False,
    grad_clip: float | None = None,
) -> Stage2Trainer:
    """Assemble a :class:`Stage2Trainer` with MONAI handlers.

    Args:
        network: the diffusion network (moved to ``device``).
        train_data: a :class:`LatentDataset` (shuffled into batches of ``batch_size``) or a DataLoader.
        autoencoder: the frozen stage-1 model, needed for validation by sampling.
        val_data: validation pairs (with real targets); ``None`` disables validation.
        device, max_epochs, batch_size, lr, weight_decay: training settings (Adam, paper lr 1e-4).
        ema_decay: EMA decay of the sampling weights (``trainer.ema``).
        noise_scheduler: the MONAI training scheduler (default DDPM, the network's T and schedule).
        output_dir: checkpoints (``checkpoint_epoch=N.pt``) and TensorBoard logs (``tb/``).
        save_interval, n_saved: checkpoint every N epochs, keep the last ``n_saved``.
        val_interval, val_num_inference_steps, val_image_scale, val_text_scale: validation settings.
        resume_from: a checkpoint file, a directory (its last checkpoint) or ``None``; restores
            network, EMA, optimiser and trainer state (epoch, iteration).
        fit_normalization: fit the latent / template normalisation on ``train_data`` when not yet fitted.
        tensorboard, progress: logging options.
        num_workers, amp, grad_clip: loader workers, mixed precision (CUDA), gradient clipping.

    Returns:
        the trainer; ``trainer.ema`` holds the EMA, ``trainer.evaluator`` the validator (or ``None``).

    Raises:
        ValueError: validation requested without an autoencoder; FileNotFoundError: a missing resume path.
    """
    device = torch.device(device)
    network = network.to(device)
    core = _unwrap(network)
    if fit_normalization and not bool(core.normalization_fitted):
        if not isinstance(train_data, LatentDataset):
            raise ValueError("fit_normalization needs train_data as a LatentDataset (or fit it beforehand).")
        core.fit_normalization(
            train_data.latents.to(device), train_data.templates.to(device),
            covariates=None if train_data.covariates is None else train_data.covariates.to(device),
        )
    loader = train_data if isinstance(train_data, DataLoader) else DataLoader(
        train_data, batch_size=batch_size, shuffle=True, num_workers=num_workers
    )
    optimizer = torch.optim.Adam(network.parameters(), lr=lr, weight_decay=weight_decay)
    ema = ExponentialMovingAverage(core, decay=ema_decay)
    handlers: list[Any] = [StatsHandler(name="monai_igg.stage2", tag_name="train_loss",
                                        output_transform=_loss_value)]
    out = Path(output_dir) if output_dir is not None else None
    if out is not None and tensorboard:
        handlers.append(TensorBoardStatsHandler(log_dir=str(out / "tb"), tag_name="train_loss",
                                                output_transform=_loss_value))
    trainer = Stage2Trainer(device=device, max_epochs=max_epochs, train_data_loader=loader, network=network,
                            optimizer=optimizer, noise_scheduler=noise_scheduler, ema=ema, grad_clip=grad_clip,
                            amp=amp)
    trainer.evaluator = None
    if val_data is not None:
        if autoencoder is None:
            raise ValueError("val_data given but no autoencoder: validation samples need the stage-1 decoder.")
        autoencoder = autoencoder.to(device).eval()
        sampler = IGGSampler(autoencoder, ema, text_encoder=None, device=device, progress=False)
        val_loader = val_data if isinstance(val_data, DataLoader) else DataLoader(
            val_data, batch_size=batch_size, shuffle=False
        )
        val_handlers: list[Any] = [StatsHandler(name="monai_igg.stage2", output_transform=lambda x: None,
                                                iteration_log=False)]
        if out is not None and tensorboard:
            val_handlers.append(TensorBoardStatsHandler(
                log_dir=str(out / "tb"), output_transform=lambda x: None, iteration_log=False,
                global_epoch_transform=lambda x: trainer.state.epoch,
            ))
        evaluator = Stage2Evaluator(device, val_loader, sampler, num_inference_steps=val_num_inference_steps,
                                    image_scale=val_image_scale, text_scale=val_text_scale,
                                    val_handlers=val_handlers)
        ValidationHandler(validator=evaluator, interval=val_interval, epoch_level=True).attach(trainer)
        trainer.evaluator = evaluator
    save_dict = {"network": core, "ema": ema, "optimizer": optimizer, "trainer": trainer,
                 "config": _ConfigState(core)}
    if out is not None:
        # atomic writes, and the superseded file is removed only after the new one is complete
        AtomicCheckpointSaver(save_dir=str(out), save_dict=save_dict, save_interval=save_interval, n_saved=n_saved,
                        epoch_level=True, save_final=True, final_filename="checkpoint_final.pt").attach(trainer)
    if resume_from is not None:
        path = Path(resume_from)
        if path.is_dir():
            found = find_latest_checkpoint(path, required_keys=tuple(save_dict))
            if found is None:
                raise FileNotFoundError(f"resume_from {str(path)!r} holds no readable checkpoint_epoch=N.pt.")
            path = found
        else:
            # an explicit file gets no fallback, but a clear error instead of a torch / zip one at STARTED
            load_checkpoint_file(path, required_keys=tuple(save_dict), kind="stage-2 resume checkpoint")
        CheckpointLoader(load_path=str(path), load_dict=save_dict, map_location=device).attach(trainer)
    for h in handlers:
        h.attach(trainer)
    if progress:
        from ignite.handlers import ProgressBar

        ProgressBar(persist=False).attach(trainer, output_transform=lambda o: {"loss": _loss_value(o)})
    return trainer


def train_diffusion(network: LatentGeodesicDiffusion, train_data: LatentDataset | DataLoader,
                    **kwargs: Any) -> Stage2Trainer:
    """Build the stage-2 trainer (:func:`build_stage2_trainer`, same keyword arguments) and run it.

    Returns:
        the finished trainer; ``trainer.ema.module`` holds the EMA weights used for sampling.
    """
    trainer = build_stage2_trainer(network, train_data, **kwargs)
    trainer.run()
    return trainer
