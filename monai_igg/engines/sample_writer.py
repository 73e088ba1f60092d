"""The bundles' inference writer: :class:`IGGSampleWriter` saves each sampled sequence of a
``SupervisedEvaluator`` run as NIfTI (template affine), labelled PNG montages with DetJac colour bars, GIFs
and confidence maps, and ends with a ``summary.json`` of every input and its folding statistics.

Everything is written into a hidden folder beside ``output_dir`` and renamed onto it when the run completes, so a
failed run leaves the previous outputs as they were; earlier outputs are replaced only with ``overwrite``."""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from monai.config import PathLike
from monai.utils import CommonKeys as Keys

__all__ = ["IGGSampleWriter", "atomic_write_json"]

logger = logging.getLogger(__name__)


def atomic_write_json(doc: Any, path: PathLike) -> Path:
    """Write ``doc`` as JSON so that ``path`` holds either its old content or the whole new one, never a part.

    The text goes to a temporary file in the same folder (the same file system), which ``os.replace`` then renames
    onto ``path`` in one step.

    Args:
        doc: a JSON-serialisable object.
        path: the file.

    Returns:
        ``Path(path)``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _earlier_outputs(folder: Path) -> list[str]:
    """What an existing output folder holds; a folder of other files is never replaced."""
    held = sorted(c.name for c in folder.iterdir()) if folder.is_dir() else []
    if not held:
        return held
    try:
        names = {str(r["name"]) for r in json.loads((folder / "summary.json").read_text())["items"]}
    except (OSError, ValueError, KeyError, TypeError):
        names = None
    foreign = held if names is None else [h for h in held if h != "summary.json" and h not in names]
    if foreign:
        raise ValueError(
            f"'{folder}' holds files that are not the outputs of an earlier inference run ({', '.join(foreign[:3])}"
            f"{', ...' if len(foreign) > 3 else ''}); choose another --output_dir (or --inference_dir)."
        )
    return held


def _frame_times(covariates: Mapping[str, Any] | None, num_steps: int) -> tuple[list[float] | None, str]:
    """Frame times for figure labels: frame k of a geodesic ray to ``tau`` lies at ``k / T * tau``."""
    cov = dict(covariates or {})
    for key, unit in (("interval_years", "y"), ("interval_hours", "h")):
        value = cov.get(key)
        if isinstance(value, (int, float)) and math.isfinite(float(value)):
            return [float(value) * k / max(num_steps, 1) for k in range(num_steps + 1)], unit
    return None, ""


def _save_rgb_png(image: torch.Tensor, path: Path) -> Path:
    from PIL import Image

    arr = np.clip(np.moveaxis(image[:3].numpy(), 0, -1), 0.0, 1.0)
    Image.fromarray((arr * 255 + 0.5).astype(np.uint8)).save(path)
    return path


class IGGSampleWriter:
    """Evaluator handler writing each template's samples and a ``summary.json`` at the end.

    Per template (folder ``output_dir/<name>/``): for every sample ``k`` the sequence and its DetJac maps
    as NIfTI (``sample{k}_images.nii.gz``, ``sample{k}_detjac.nii.gz``, the template's affine; time on
    the 4th axis), a PNG montage of the frames above their DetJac maps, an animated GIF, optionally the
    velocities (``sample{k}_velocity.nii.gz``, components last); with a confidence band
    ``confidence.png`` and ``confidence_{mean,std,lower,upper}.nii.gz``; and ``template.nii.gz``.

    Args:
        output_dir: the output folder.
        save_nifti, save_png, save_gif, save_velocities: which files to write.
        zoom: integer up-scaling of PNG / GIF tiles.
        detjac_range: DetJac values at full blue / red in the montage.
        gif_duration_ms: frame duration of the GIF.
        overwrite: replace the outputs of an earlier run in ``output_dir`` (otherwise the run stops before its
            first sample when there are any).

    Raises:
        BundleInputError: a ``save_*`` / ``overwrite`` value that is not a boolean.
    """

    def __init__(
        self,
        output_dir: PathLike,
        save_nifti: bool = True,
        save_png: bool = True,
        save_gif: bool = True,
        save_velocities: bool = False,
        zoom: int = 2,
        detjac_range: Sequence[float] = (0.5, 2.0),
        gif_duration_ms: int = 250,
        overwrite: bool = False,
    ) -> None:
        from monai_igg.engines.checks import as_bool

        self.output_dir = Path(output_dir)
        # "--writer#save_png false" arrives as the string "false", which Python reads as true
        self.save_nifti, self.save_png, self.save_gif = (
            as_bool(v, f"writer#{k}") for k, v in (("save_nifti", save_nifti), ("save_png", save_png),
                                                   ("save_gif", save_gif))
        )
        self.save_velocities = as_bool(save_velocities, "writer#save_velocities")
        self.overwrite = as_bool(overwrite, "overwrite")
        self.zoom = int(zoom)
        self.detjac_range = (float(detjac_range[0]), float(detjac_range[1]))
        self.gif_duration_ms = int(gif_duration_ms)
        self.records: list[dict[str, Any]] = []
        self._stage: Path | None = None
        self._t0 = 0.0

    def attach(self, engine: Any) -> None:
        from ignite.engine import Events

        engine.add_event_handler(Events.STARTED, self._reset)
        engine.add_event_handler(Events.ITERATION_STARTED, self._log_batch)
        engine.add_event_handler(Events.ITERATION_COMPLETED, self._write_batch)
        engine.add_event_handler(Events.COMPLETED, self._write_summary)
        # ignite hands an exception to the EXCEPTION_RAISED handlers in the order they were attached and stops at
        # the first that raises; attached before MONAI's StatsHandler (which logs the whole traceback), this one
        # removes the half-written outputs and raises the error on, so the run ends with its message alone
        engine.add_event_handler(Events.EXCEPTION_RAISED, self._discard)

    @property
    def folder(self) -> Path:
        """Where the current run writes (the hidden staging folder while it runs)."""
        return self._stage if self._stage is not None else self.output_dir

    def _reset(self, engine: Any) -> None:
        from monai_igg.engines.checks import BundleInputError

        self.records = []
        held = _earlier_outputs(self.output_dir)
        if held and not self.overwrite:
            raise BundleInputError(
                f"inference_dir='{self.output_dir}' already holds the outputs of an earlier run "
                f"({', '.join(held[:3])}{', ...' if len(held) > 3 else ''}); pass --overwrite true to replace them, "
                f"or choose another --output_dir."
            )
        self.output_dir.parent.mkdir(parents=True, exist_ok=True)
        self._stage = self.output_dir.parent / f".{self.output_dir.name}.partial-{uuid.uuid4().hex[:8]}"
        self._stage.mkdir()
        self._t0 = time.perf_counter()

    def _log_batch(self, engine: Any) -> None:
        names = [str(i.get("name", "")) for i in engine.state.batch]
        total = getattr(engine.state, "epoch_length", None) or "?"
        logger.info(f"IGG inference: sampling template {engine.state.iteration}/{total} ({', '.join(names)})")

    def _discard(self, engine: Any, err: BaseException) -> None:
        if self._stage is not None:
            shutil.rmtree(self._stage, ignore_errors=True)
            self._stage = None
        raise err

    def _write_batch(self, engine: Any) -> None:
        from monai_igg.data.io import save_field, save_image
        from monai_igg.engines.writers import (
            save_confidence_png,
            save_gif,
            save_montage_png,
            save_sequence_nifti,
        )

        items = engine.state.batch
        out = engine.state.output[Keys.PRED]
        res, bands = out["samples"], out["confidence"]
        idx = res.template_index.cpu()
        for m, item in enumerate(items):
            folder = self.folder / str(item["name"])
            folder.mkdir(parents=True, exist_ok=True)
            tmpl = item["source"]
            files: list[str] = []
            affine = tmpl.affine if hasattr(tmpl, "affine") else None
            if self.save_nifti:
                plain_tmpl = (tmpl.as_tensor() if hasattr(tmpl, "as_tensor") else tmpl).cpu()
                if plain_tmpl.shape[0] == 1:
                    files.append(str(save_image(plain_tmpl, folder / "template.nii.gz", affine)))
                else:  # RGB label maps (plants): as an image
                    files.append(str(_save_rgb_png(plain_tmpl, folder / "template.png")))
            rows = torch.nonzero(idx == m).reshape(-1).tolist()
            times, unit = _frame_times(item.get("covariates"), res.images.shape[1] - 1)
            sample_stats = []
            for k, r in enumerate(rows):
                images, detjac = res.images[r].cpu(), res.detjac[r].cpu()
                stem = f"sample{k:02d}"
                if self.save_nifti:
                    files += map(str, save_sequence_nifti(images, folder, stem, template=tmpl, detjac=detjac))
                if self.save_velocities:
                    files.append(
                        str(
                            save_field(
                                res.velocities[r].cpu(),
                                folder / f"{stem}_velocity.nii.gz",
                                affine,
                                geodesic=True,
                            )
                        )
                    )
                if self.save_png:
                    files.append(
                        str(
                            save_montage_png(
                                images,
                                folder / f"{stem}_montage.png",
                                detjac=detjac,
                                zoom=self.zoom,
                                detjac_range=self.detjac_range,
                                times=times,
                                time_unit=unit,
                            )
                        )
                    )
                if self.save_gif:
                    files.append(
                        str(
                            save_gif(
                                images,
                                folder / f"{stem}.gif",
                                zoom=self.zoom,
                                duration_ms=self.gif_duration_ms,
                            )
                        )
                    )
                sample_stats.append(
                    {
                        "sample": k,
                        "folding_fraction": float(res.folding_fraction[r]),
                        "detjac_min": float(detjac.min()),
                        "detjac_max": float(detjac.max()),
                    }
                )
            record: dict[str, Any] = {
                "name": str(item["name"]),
                "template": str(item.get("source_path", "")),
                "text": str(item.get("text", "")),
                "covariates": {
                    k: (v if isinstance(v, (int, float, str)) else str(v))
                    for k, v in dict(item.get("covariates") or {}).items()
                },
                "num_samples": len(rows),
                "samples": sample_stats,
                "sample_spread_rms": _spread(res.images[rows].cpu()) if len(rows) > 1 else None,
            }
            if bands is not None:
                band = bands[m]
                if self.save_png:
                    files.append(str(save_confidence_png(
                        band, folder / "confidence.png", zoom=self.zoom, times=times, time_unit=unit
                    )))
                if self.save_nifti:
                    for key in ("mean", "std", "lower", "upper"):
                        files += map(
                            str,
                            save_sequence_nifti(
                                getattr(band, key).cpu(), folder, f"confidence_{key}", template=tmpl
                            ),
                        )
                record["confidence"] = {
                    "num_samples": band.num_samples,
                    "max_std": float(band.std.max()),
                    "folding_fraction": float(band.folding_fraction),
                    "half_width": float(band.half_width),
                    "calibrated": bool(band.calibrated),
                    "floor": float(band.band_floor),
                }
            record["files"] = [os.path.relpath(f, self.folder) for f in files]
            self.records.append(record)

    def _write_summary(self, engine: Any) -> None:
        doc = {"num_templates": len(self.records), **_sampling_summary(getattr(engine, "inferer", None)),
               "items": self.records}
        if self._stage is None:  # attached without STARTED (a writer driven by hand): write in place
            self.folder.mkdir(parents=True, exist_ok=True)
        atomic_write_json(doc, self.folder / "summary.json")
        if self._stage is not None:
            self._install()
        n = sum(r["num_samples"] for r in self.records)
        logger.info(
            f"IGG inference: {n} sequences of {len(self.records)} templates written to {self.output_dir} "
            f"({time.perf_counter() - self._t0:.1f} s)"
        )

    def _install(self) -> None:
        """Rename the staging folder onto ``output_dir``; an earlier run's folder goes only once the new is there."""
        assert self._stage is not None
        old = None
        if self.output_dir.exists():
            _earlier_outputs(self.output_dir)  # still only outputs of ours: checked again right before replacing
            old = self.output_dir.parent / f".{self.output_dir.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(self.output_dir, old)
        os.replace(self._stage, self.output_dir)
        self._stage = None
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def _spread(images: torch.Tensor) -> float:
    """Mean pairwise RMS distance of a template's sampled sequences ``(K, T+1, C, *S)`` (their diversity)."""
    x = images.to(torch.float64)
    k = x.shape[0]
    return float((2.0 * k / (k - 1) * x.var(0, unbiased=False)).mean().sqrt())


def _sampling_summary(inferer: Any) -> dict[str, Any]:
    """How the futures were sampled, and one line on how far their band can be trusted."""
    sampler = getattr(inferer, "_sampler", None)
    if sampler is None:
        return {}
    cal = sampler.calibration
    k = int(getattr(inferer, "confidence_samples", 0) or getattr(inferer, "num_samples", 0))
    if cal is not None and k >= 2:
        raw = cal.raw_coverage[1] if len(cal.raw_coverage) > 1 else float("nan")
        line = (f"band = mean -/+ {sampler.band_half_width():.2f} x sqrt(sd^2 + {cal.floor:.3g}^2) of {k} samples, "
                f"calibrated on {cal.num_pairs} validation pairs to cover 95.4 % of their follow-ups (mean -/+ 2 sd "
                f"covered {raw:.2f} there)")
    else:
        line = "band = mean -/+ 2 sd of the samples, not calibrated (no band_calibration.json with the model)"
    return {"sampling": {"scheduler": type(sampler.scheduler).__name__,
                         "num_inference_steps": getattr(inferer, "num_inference_steps", None),
                         "num_samples": getattr(inferer, "num_samples", None), "confidence_samples": k},
            "band": line}
