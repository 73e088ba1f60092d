"""Dose-response of a trained IGG model: does the sampled change follow the requested covariate?

:func:`evaluate_dose_response` samples, per held-out template and group (e.g. diagnosis CN / AD), one cell per
value of the dose covariate (e.g. the interval in years) and reports the Spearman rho of the response (the
mean DetJac of ``phi_1`` over a region map, e.g. the ventricles) against the dose, the fraction of cells where
the last group responds more than the first, and, for a simulated cohort, the counterfactual ground truth
of every cell. :func:`spearman` and :func:`region_expansion` are the measures it uses.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from monai.config import PathLike
from monai.utils import convert_to_tensor

from monai_igg.networks.covariates import covariate_keys

__all__ = [
    "spearman",
    "region_expansion",
    "region_map",
    "evaluate_dose_response",
]

logger = logging.getLogger(__name__)


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman rank correlation (:func:`scipy.stats.spearmanr`, average ranks for ties); NaN when either
    side is constant (a model that ignores its dose gives NaN per cell set, not an error)."""
    from scipy.stats import spearmanr

    a, b = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"x and y must be 1-d of equal length, got {a.shape} and {b.shape}.")
    if len(a) < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(spearmanr(a, b).statistic)


def region_expansion(detjac: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
    """Weighted mean Jacobian determinant ``(N,)`` of ``(N, 1, *S)`` maps over ``(N, 1, *S)`` region weights:
    the relative volume of the region after the deformation (> 1 expansion)."""
    w = region.clamp_min(0).to(detjac.dtype)
    return (detjac * w).flatten(1).sum(1) / w.flatten(1).sum(1).clamp_min(1e-8)


def region_map(item: Mapping[str, Any], key: str, task: str, which: str) -> torch.Tensor | None:
    """Region map of the source / target: a datalist map (e.g. ventricles) or, for plants, the foreground."""
    name = f"{which}_{key}" if key != "foreground" else which
    x = item.get(name)
    if not isinstance(x, torch.Tensor):
        return None
    x = convert_to_tensor(x, track_meta=False)
    if key == "foreground":
        return (x.sum(0, keepdim=True) > 0).to(torch.float32)
    return x[:1].to(torch.float32)


_COVARIATE_KEYS = {task: covariate_keys(task) for task in ("brain", "plant")}


def evaluate_dose_response(
    sampler: Any,
    items: Sequence[Mapping[str, Any]],
    task: str = "brain",
    text_encoder: Any = None,
    datalist: PathLike | None = None,
    dose_covariate: str = "interval_years",
    dose_values: Sequence[float] = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0),
    dose_groups: Mapping[str, Sequence[Any]] | None = None,
    dose_region: str = "ventricles",
    dose_samples: int = 4,
    max_templates: int | None = None,
    seed: int = 0,
    training_range: Sequence[float] | None = None,
    plot_path: PathLike | None = None,
    **sample_kwargs: Any,
) -> dict[str, Any]:
    """Dose-response of a sampler: does the generated change follow the requested covariate?

    For each template (one per subject of ``items``), each group value (e.g. diagnosis CN / AD) and each
    value of ``dose_covariate``, ``dose_samples`` sequences are sampled with that instruction; the response
    is the weighted mean DetJac of ``phi_1`` over the template's ``dose_region`` map. When ``datalist`` is a
    simulated cohort that saved each subject's progression, every cell also gets its true response
    (:func:`monai_igg.data.simulate.ground_truth_response`).

    Args:
        sampler: an :class:`~monai_igg.engines.sampler.IGGSampler` (anything with its ``sample`` and
            ``diffusion``).
        items: loaded datalist items (``source`` image, covariates, region maps).
        task: ``"brain"`` or ``"plant"``.
        text_encoder: None: the instructions are the null text (covariates still apply).
        datalist: the datalist file, for the ground truth of simulated cohorts.
        dose_covariate, dose_values: the covariate varied and its values.
        dose_groups: ``{covariate: [values]}`` of one grouping covariate (the last group is compared
            with the first).
        dose_region: ``"ventricles"`` (brain) or ``"foreground"`` (plant).
        dose_samples: samples per cell.
        max_templates: use the first N templates.
        seed: sampling seed.
        training_range: the dose covariate's training range (shown in the plot and the report).
        plot_path: where to write the dose-response plot (None: no plot).
        sample_kwargs: passed to ``sampler.sample`` (scales, steps, batch size).

    Returns:
        the ``dose_response`` section of the evaluation report (per group Spearman rho of response vs
        dose, per-value means and spread, last-above-first fraction, ground truth when known, the cells).

    Raises:
        ValueError: more than one grouping covariate.
    """
    from monai_igg.data.dataset import build_text

    device = sampler.device
    plain = lambda x: (x.as_tensor() if hasattr(x, "as_tensor") else x).to(device, torch.float32)  # noqa: E731
    keys = _COVARIATE_KEYS[task]
    templates: dict[str, dict] = {}
    for item in items:
        templates.setdefault(str(item.get("subject")), item)
    tmpl_items = [t for t in templates.values() if region_map(t, dose_region, task, "source") is not None]
    if max_templates is not None:
        tmpl_items = tmpl_items[: int(max_templates)]
    groups = {k: list(v) for k, v in (dose_groups or {}).items()}
    if len(groups) > 1:
        raise ValueError(f"dose_groups takes one covariate (e.g. diagnosis), got {list(groups)}.")
    g_key, g_values = next(iter(groups.items())) if groups else (None, [None])
    cells, c_src, c_txt, c_cov, c_reg = [], [], [], [], []
    for ti, item in enumerate(tmpl_items):
        for g in g_values:
            for dose in dose_values:
                meta = {k: item[k] for k in keys if item.get(k) is not None}
                meta[dose_covariate] = float(dose)
                if g_key is not None:
                    meta[g_key] = g
                try:
                    text = (
                        build_text({**item, **meta, "text": None}, task=task)
                        if text_encoder is not None
                        else ""
                    )
                except (KeyError, ValueError):
                    text = ""
                cells.append({"template": ti, "group": g, "dose": float(dose)})
                c_src.append(plain(item["source"]))
                c_txt.append(text)
                c_cov.append(meta)
                c_reg.append(region_map(item, dose_region, task, "source").to(device))
    dose_report: dict[str, Any] = {
        "covariate": dose_covariate,
        "values": [float(d) for d in dose_values],
        "region": dose_region,
        "templates": len(tmpl_items),
        "samples_per_cell": dose_samples,
        "group_key": g_key,
        "groups": {},
    }
    if training_range is not None:
        dose_report["training_range"] = [float(x) for x in training_range]
    if cells:
        gen = torch.Generator(device=device).manual_seed(seed + 1)
        if getattr(sampler.diffusion, "covariate_embedding", None) is None:
            c_cov = None
        # cells are sampled a chunk at a time and reduced to their response at once: all cells' samples together
        # (their velocities and flows) outgrow memory on 3D grids. A chunk holds a whole number of the sampler's
        # batches, so the noise is drawn in the same order as in one call and the responses are the same.
        bs = int(sample_kwargs.get("batch_size") or 32)
        step = math.lcm(bs, int(dose_samples)) // int(dose_samples)
        chunk = step * max(1, 64 // (step * int(dose_samples)))
        parts = []
        logger.info("dose-response: %d cells (%d templates) x %d samples, in %d chunks", len(cells),
                    len(tmpl_items), dose_samples, math.ceil(len(cells) / chunk))
        for i in range(0, len(cells), chunk):
            logger.info("dose-response: cells %d-%d of %d", i + 1, min(i + chunk, len(cells)), len(cells))
            res_d = sampler.sample(
                torch.stack(c_src[i : i + chunk]), c_txt[i : i + chunk],
                None if c_cov is None else c_cov[i : i + chunk], num_samples=dose_samples, generator=gen,
                **sample_kwargs,
            )
            regions = torch.stack(c_reg[i : i + chunk])[res_d.template_index]
            parts.append(region_expansion(res_d.detjac[:, -1], regions).cpu())
            del res_d
        resp = torch.cat(parts).reshape(len(cells), dose_samples).mean(1)
        for c, r in zip(cells, resp.tolist()):
            c["response"] = r
        truth = _counterfactual_truth(datalist, tmpl_items, cells, g_key, dose_covariate, dose_region, task)
        if truth is not None:
            for c, t in zip(cells, truth):
                c["ground_truth"] = t
            err = [abs(c["response"] - c["ground_truth"]) for c in cells]
            change = [abs(c["ground_truth"] - 1.0) for c in cells]
            dose_report["ground_truth"] = {
                "mean_absolute_error": float(np.mean(err)),
                "mean_true_change": float(np.mean(change)),
                "spearman_vs_ground_truth": spearman([c["response"] for c in cells], truth),
            }
        for g in g_values:
            sel = [c for c in cells if c["group"] == g]
            doses = [c["dose"] for c in sel]
            vals = [c["response"] for c in sel]
            means = [
                float(np.mean([c["response"] for c in sel if c["dose"] == float(d)])) for d in dose_values
            ]
            dose_report["groups"][str(g) if g is not None else "all"] = {
                "spearman": spearman(doses, vals) if len(set(doses)) > 1 else None,
                "spearman_of_means": spearman(list(dose_values), means) if len(dose_values) > 1 else None,
                "mean_response_per_value": means,
                "std_response_per_value": [
                    float(np.std([c["response"] for c in sel if c["dose"] == float(d)])) for d in dose_values
                ],
            }
            if all("ground_truth" in c for c in sel):
                dose_report["groups"][str(g) if g is not None else "all"]["ground_truth_per_value"] = [
                    float(np.mean([c["ground_truth"] for c in sel if c["dose"] == float(d)])) for d in dose_values
                ]
        if g_key is not None and len(g_values) > 1:
            lo, hi = g_values[0], g_values[-1]
            table = {(c["template"], c["dose"], c["group"]): c["response"] for c in cells}
            pairs = [
                (table[(t, d, hi)], table[(t, d, lo)]) for t in range(len(tmpl_items)) for d in dose_values
            ]
            dose_report["last_group_above_first_fraction"] = float(np.mean([a > b for a, b in pairs]))
            dose_report["compared_groups"] = [str(lo), str(hi)]
        dose_report["cells"] = cells
        if plot_path is not None:
            _plot_dose(dose_report, Path(plot_path))
    return dose_report


def _plot_dose(dose: Mapping[str, Any], path: Path) -> None:
    """Response against the dose per group: sampled mean +- std over templates, and the ground truth."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.6, 4.0), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    colours = ["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange"]
    x = np.asarray(dose["values"], dtype=float)
    for k, (name, g) in enumerate(dose["groups"].items()):
        col = colours[k % len(colours)]
        mean = np.asarray(g["mean_response_per_value"])
        std = np.asarray(g.get("std_response_per_value") or np.zeros_like(mean))
        ax.plot(x, mean, marker="o", color=col, label=f"{name}: IGG samples (mean over templates)")
        ax.fill_between(x, mean - std, mean + std, color=col, alpha=0.15, linewidth=0)
        if g.get("ground_truth_per_value"):
            ax.plot(x, g["ground_truth_per_value"], linestyle="--", color=col, label=f"{name}: ground truth")
    ax.axhline(1.0, color="0.6", linewidth=0.8)
    unit = {"interval_years": "interval (years)", "interval_hours": "interval (hours)"}.get(
        dose["covariate"], dose["covariate"]
    )
    ax.set_xlabel(unit)
    ax.set_ylabel(f"{dose['region']} volume ratio (mean DetJac of phi_1)")
    title = f"Dose-response on {dose['templates']} held-out templates"
    rng = dose.get("training_range")
    if rng:
        ax.axvspan(rng[1], max(rng[1], float(x.max())), color="0.9", zorder=0)
        title += f"\n(shaded: beyond the training range {rng[0]:g}-{rng[1]:g})"
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, format="png")


def _counterfactual_truth(
    datalist: PathLike,
    templates: Sequence[Mapping[str, Any]],
    cells: Sequence[Mapping[str, Any]],
    group_key: str | None,
    dose_covariate: str,
    region: str,
    task: str,
) -> list[float] | None:
    """True response of each dose cell when the datalist is a simulated cohort with saved progressions."""
    from monai_igg.data.io import load_field
    from monai_igg.data.simulate import ground_truth_response

    if datalist is None or task != "brain" or dose_covariate != "interval_years" or group_key not in (
        None, "diagnosis"
    ):
        return None
    doc = json.loads(Path(datalist).read_text())
    params, voxel_mm = doc.get("params"), doc.get("voxel_mm")
    if not params or voxel_mm is None or not all(isinstance(t.get("progression"), str) for t in templates):
        return None
    directions = [load_field(t["progression"]) for t in templates]
    out = []
    for c in cells:
        t = templates[c["template"]]
        d = directions[c["template"]]
        d = d.as_tensor() if hasattr(d, "as_tensor") else d
        out.append(
            ground_truth_response(
                d, region_map(t, region, task, "source"), params, float(voxel_mm),
                diagnosis=str(c["group"] if group_key else t["diagnosis"]), age=float(t["age"]),
                interval_years=float(c["dose"]),
            )
        )
    return out
