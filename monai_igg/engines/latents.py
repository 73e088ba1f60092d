"""Latents of the frozen stage-1 autoencoder, computed once for stage 2.

- :class:`LatentDataset`: latent geodesics with their conditions (template, text embedding, covariates);
- :func:`compute_latents`: runs the frozen autoencoder once over (template, target) pairs, encodes every text
  once, converts covariates and returns a :class:`LatentDataset`, optionally cached on disk and keyed by
  :func:`autoencoder_fingerprint` (the autoencoder's configuration and weights).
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
from monai.data import list_data_collate
from torch import nn
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from monai_igg.engines.checkpoint import atomic_torch_save, load_checkpoint_file
from monai_igg.engines.refinement import LatentRefinement
from monai_igg.networks.text import (
    CovariateEmbedding,
    CovariateSpec,
    TextEmbedding,
    TextEncoder,
    covariates_to_tensor,
)

__all__ = ["LatentDataset", "LatentRefinement", "compute_latents", "autoencoder_fingerprint", "no_change_latent"]

logger = logging.getLogger(__name__)

#: keys of a :class:`LatentDataset` item
LATENT, TEMPLATE, TARGET, TEXT = "latent", "template", "target", "text"
TEXT_TOKENS, TEXT_MASK, TEXT_POOLED, COVARIATES = "text_tokens", "text_mask", "text_pooled", "covariates"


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
        fingerprint: identifies the autoencoder (and the refinement) that produced the latents.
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
    refinement: LatentRefinement | None = None,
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
        refinement: refine every pair's ``z0`` on the pair before propagating it
            (:class:`~monai_igg.engines.refinement.LatentRefinement`, semi-amortised encoding). None: the
            encoder's ``z0``.

    Returns:
        :class:`LatentDataset`.

    Raises:
        ValueError: missing keys, a text that is not a string, or an empty dataset.
    """
    fingerprint = autoencoder_fingerprint(autoencoder)
    if refinement is not None:
        fingerprint = refinement.fingerprint(fingerprint)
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
            logger.info("latent cache %s is stale (other autoencoder, refinement or data size); recomputing",
                        cache_file)
    specs = None
    if isinstance(covariates, CovariateEmbedding):
        specs = covariates.specs
    elif covariates is not None:
        specs = [CovariateSpec.from_any(s) for s in covariates]
    autoencoder = autoencoder.to(device).eval()
    lat, tmpl, targ, cov = [], [], [], []
    texts: list[str] = []
    desc = "stage-2 latents" if refinement is None else f"stage-2 latents ({refinement.iterations} refinement steps)"
    pool = data.dataset if isinstance(data, DataLoader) else data
    n_items = len(pool) if hasattr(pool, "__len__") else None
    # logged whatever ``progress`` is: with refinement this takes minutes on a 3D cohort
    logger.info("%s: encoding %s pairs%s", desc, n_items if n_items is not None else "the",
                "" if cache_file is None else f" (cache {cache_file})")
    for batch in tqdm(_as_loader(data, batch_size), desc=desc, disable=not progress):
        for key in (source_key, target_key):
            if key not in batch:
                raise ValueError(f"data items need key {key!r}, got keys {sorted(batch)}.")
        src = _plain(batch[source_key]).to(device, torch.float32)
        tgt = _plain(batch[target_key]).to(device, torch.float32)
        z0 = autoencoder.encode(src, tgt) if refinement is None else refinement(autoencoder, src, tgt)
        z = autoencoder.propagate(z0)
        lat.append(z.cpu())
        if refinement is not None and not progress:  # minutes without a bar otherwise
            logger.info("%s: %d of %s pairs", desc, sum(x.shape[0] for x in lat), n_items)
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


@torch.no_grad()
def no_change_latent(autoencoder: nn.Module, templates: torch.Tensor, device: torch.device | str = "cpu",
                     num_templates: int = 8) -> torch.Tensor:
    """The latent geodesic of no change: the encoder's, averaged over a few templates each paired with itself.

    The encoder does not map a pair without change to zero, so a model of the change per unit time needs this
    reference (:meth:`~monai_igg.networks.LatentGeodesicDiffusion.fit_normalization` ``origin``). It is not
    refined (:class:`~monai_igg.engines.refinement.LatentRefinement`) even when the training latents are: a pair
    without change has no image force, and L-BFGS then only lowers the energy of a velocity that is already
    about zero, along directions the decoder hardly reads (ten iterations moved the 3D model's latent by 64 %
    of its norm and its ventricular DetJac by 0.001), away from where the latents of small changes lie.

    Args:
        autoencoder: the stage-1 model.
        templates: ``(N, C_img, *S)``; ``num_templates`` of them, evenly spaced, are used.
        device: where the autoencoder runs.
        num_templates: how many templates.

    Returns:
        ``(T+1, C, *s)``.
    """
    autoencoder = autoencoder.to(device).eval()
    pick = torch.linspace(0, templates.shape[0] - 1, min(num_templates, templates.shape[0])).round().long()
    z = []
    for t in templates[pick].to(device, torch.float32):
        z.append(autoencoder.propagate(autoencoder.encode(t[None], t[None]))[0])
    return torch.stack(z).mean(0)


def _batch_conditions(batch: Mapping[str, Any], device: torch.device) -> tuple[Any, TextEmbedding | None, Any]:
    template = _plain(batch[TEMPLATE]).to(device, torch.float32)
    text = None
    if TEXT_TOKENS in batch:
        text = TextEmbedding(batch[TEXT_TOKENS], batch[TEXT_MASK], batch[TEXT_POOLED]).to(device)
    cov = batch.get(COVARIATES)
    return template, text, None if cov is None else cov.to(device)


def _text_for(network: nn.Module, text: TextEmbedding | None) -> TextEmbedding | None:
    # a dataset built without a text encoder holds 1-d null texts: hand the model its own null
    if text is not None and text.embedding_dim != network.text_embed_dim and bool(text.is_null.all()):
        return None
    return text
