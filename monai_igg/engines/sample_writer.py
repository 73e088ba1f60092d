"""The bundles' inference writer: :class:`IGGSampleWriter` saves each sampled sequence of a
``SupervisedEvaluator`` run as NIfTI (template affine), labelled PNG montages with DetJac colour bars, GIFs
and confidence maps, and ends with a ``summary.json`` of every input and its folding statistics."""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from monai.config import PathLike
from monai.utils import CommonKeys as Keys

__all__ = ["IGGSampleWriter"]

logger = logging.getLogger(__name__)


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
    ) -> None:
        self.output_dir = Path(output_dir)
        self.save_nifti, self.save_png, self.save_gif = save_nifti, save_png, save_gif
        self.save_velocities = save_velocities
        self.zoom = int(zoom)
        self.detjac_range = (float(detjac_range[0]), float(detjac_range[1]))
        self.gif_duration_ms = int(gif_duration_ms)
        self.records: list[dict[str, Any]] = []

    def attach(self, engine: Any) -> None:
        from ignite.engine import Events

        engine.add_event_handler(Events.STARTED, self._reset)
        engine.add_event_handler(Events.ITERATION_COMPLETED, self._write_batch)
        engine.add_event_handler(Events.COMPLETED, self._write_summary)

    def _reset(self, engine: Any) -> None:
        self.records = []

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
            folder = self.output_dir / str(item["name"])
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
                }
            record["files"] = [os.path.relpath(f, self.output_dir) for f in files]
            self.records.append(record)

    def _write_summary(self, engine: Any) -> None:
        self.output_dir.mkdir(parents=True, exist_ok=True)
        doc = {"num_templates": len(self.records), "items": self.records}
        (self.output_dir / "summary.json").write_text(json.dumps(doc, indent=2) + "\n")
        n = sum(r["num_samples"] for r in self.records)
        logger.info(
            f"IGG inference: {n} sequences of {len(self.records)} templates written to {self.output_dir}"
        )
