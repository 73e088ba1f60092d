"""The evaluation report: ``report.json``, ``report.md`` and the short summary printed at the end of a run."""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from monai.config import PathLike

__all__ = [
    "write_report",
    "report_summary",
    "print_report_summary",
]

logger = logging.getLogger(__name__)


def _fmt(x: Any, nd: int = 4) -> str:
    if isinstance(x, float):
        return "n/a" if math.isnan(x) else f"{x:.{nd}f}"
    return str(x)


@torch.no_grad()


def write_report(report: Mapping[str, Any], output_dir: PathLike) -> Path:
    """Write ``report.json`` and ``report.md`` into ``output_dir``; return the markdown path."""
    out = Path(output_dir)
    (out / "report.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    md = out / "report.md"
    md.write_text(_markdown(report))
    logger.info(f"IGG evaluation report written to {md}")
    return md


def report_summary(report: Mapping[str, Any], report_path: PathLike | None = None) -> str:
    """A few lines a person reads at the end of the main job: what the model learned, and where the report is.

    Args:
        report: as returned by :func:`evaluate_igg`.
        report_path: the ``report.md`` file to point at.

    Returns:
        the summary text (also what the bundle's ``evaluate`` run prints).
    """
    g, gen, d = report["geodesic"], report["generation"], report["dose_response"]
    lines = ["IGG main-job summary (held-out pairs: " + str(report["pairs"]) + ")"]
    for name, grp in d.get("groups", {}).items():
        rho = grp.get("spearman")
        means = ", ".join(f"{v:.3f}" for v in grp["mean_response_per_value"])
        lines.append(
            f"  dose-response {name}: Spearman rho {rho:.2f} ({d['covariate']} {d['values']} -> {means})"
            if rho is not None else f"  dose-response {name}: n/a"
        )
    if "last_group_above_first_fraction" in d:
        lo, hi = d["compared_groups"]
        lines.append(f"  {hi} > {lo} at equal {d['covariate']}: {100 * d['last_group_above_first_fraction']:.0f} %")
    gt = d.get("ground_truth")
    if gt:
        lines.append(
            f"  dose cells vs ground truth: Spearman {gt['spearman_vs_ground_truth']:.2f}, "
            f"MAE {gt['mean_absolute_error']:.3f} (mean true change {gt['mean_true_change']:.3f})"
        )
    rr = gen.get("region_response")
    if rr and rr.get("spearman_vs_ground_truth") is not None:
        lines.append(
            f"  sampled vs true {rr['region']} change on the real pairs: Spearman {rr['spearman_vs_ground_truth']:.2f},"
            f" MAE {rr['mean_absolute_error']:.3f} (mean true change {rr['mean_true_change']:.3f})"
        )
    v0 = g.get("v0_relative_l2_vs_ground_truth")
    if v0 is not None:
        lines.append(f"  learned v0 vs ground-truth v0: relative L2 {v0:.2f}")
    lines.append(
        f"  folding: {100 * gen['fraction_samples_without_folding']:.1f} % of samples fold-free "
        f"(DetJac {gen['detjac_min']:.3f}..{gen['detjac_max']:.3f})"
    )
    lines.append(
        f"  SSIM of the mean sample vs follow-up {gen['ssim_mean_sample']:.4f} "
        f"(template alone {gen['ssim_template']:.4f})"
    )
    band = report.get("band")
    if band:
        lines.append("  " + band_line(band))
    if report_path is not None:
        lines.append(f"  report: {report_path}")
    return "\n".join(lines)


def band_line(band: Mapping[str, Any]) -> str:
    """One line on the band of the futures: its coverage at k = 1, 2, 3, raw and calibrated, and the diversity."""
    def cov(c: Mapping[str, Any]) -> str:
        return "/".join(f"{x:.2f}" for x in c["coverage"])

    nominal = "/".join(f"{x:.2f}" for x in band["raw"]["nominal"])
    text = f"band of the futures (mean ± 1/2/3 sd, K = {band['num_samples']}): covers {cov(band['raw'])}"
    if band.get("calibrated"):
        text += f" raw, {cov(band['calibrated'])} calibrated on validation"
    div = band["diversity"]
    return (text + f" (nominal {nominal}); sample spread / distance to the follow-up "
            f"{div['pairwise_rms']:.4f} / {div['to_truth_rms']:.4f}")


def print_report_summary(report: Mapping[str, Any], output_dir: PathLike) -> str:
    """Print :func:`report_summary` (pointing at ``output_dir/report.md``) and return it."""
    text = report_summary(report, Path(output_dir) / "report.md")
    print(text, flush=True)
    return text


def _markdown(r: Mapping[str, Any]) -> str:
    g, gen, d = r["geodesic"], r["generation"], r["dose_response"]
    lines = [
        "# IGG evaluation report",
        "",
        f"Datalist `{r['datalist']}`, split `{r['split']}`: {r['pairs']} pairs, images {r['image_shape']}, "
        f"device {r['device']}.",
        "",
        "## 1. Geodesic error of the latent path vs EPDiff (stage 1)",
        "",
        "| metric | mean over steps 1..T | per step t = 0..T |",
        "|---|---|---|",
    ]
    for k, v in g["per_step"].items():
        lines.append(f"| {k} | {_fmt(g['mean'][k])} | {' '.join(_fmt(x, 4) for x in v)} |")
    v0 = g["v0_relative_l2_vs_ground_truth"]
    lines += [
        "",
        f"- relative L2 of the learned v0 vs the ground-truth v0: {_fmt(v0) if v0 is not None else 'n/a'}",
        f"- registration SSIM (s o phi_1^-1 vs follow-up): {_fmt(g['registration_ssim'])} "
        f"(template itself: {_fmt(g['template_ssim'])})",
        f"- folded-voxel fraction of the learned flows: {_fmt(g['folding_fraction'], 6)} "
        f"({g['pairs_with_folding']} pairs with any folding)",
        "",
        "## 2. Generation vs the real follow-up (stage 2)",
        "",
        f"- samples per pair: {gen['samples_per_pair']}",
        f"- SSIM of the mean sample (last frame): {_fmt(gen['ssim_mean_sample'])}",
        f"- SSIM per sample: {_fmt(gen['ssim_per_sample'])}",
        f"- SSIM of the template itself (no-change baseline): {_fmt(gen['ssim_template'])}",
        f"- samples without any folded voxel: {100 * gen['fraction_samples_without_folding']:.1f} %",
        f"- DetJac range over all samples and frames: {_fmt(gen['detjac_min'])} .. {_fmt(gen['detjac_max'])}",
    ]
    rr = gen.get("region_response")
    if rr:
        rho = rr["spearman_vs_ground_truth"]
        lines.append(
            f"- {rr['region']} volume ratio, sampled vs ground truth: {_fmt(rr['sampled_mean'])} vs "
            f"{_fmt(rr['ground_truth_mean'])} (MAE {_fmt(rr['mean_absolute_error'])}, Spearman "
            f"{_fmt(rho) if rho is not None else 'n/a'})"
        )
    band = r.get("band")
    if band:
        cal = band.get("calibration")
        raw_widths = "/".join(f"{w:g}" for w in band["raw"]["half_widths"])
        widths = f"- half-widths in sample sds at k = 1/2/3: raw {raw_widths}"
        if band.get("calibrated"):
            widths += ("; calibrated " + "/".join(f"{w:.2f}" for w in band["calibrated"]["half_widths"])
                       + f" (fit on {cal['num_pairs']} {cal['split']} pairs of {len(cal['subjects'])} subjects, "
                       f"K = {cal['num_samples']})")
        else:
            widths += "; no calibration (no validation pairs)"
        lines += ["", "### The band of the futures", "", f"- {band_line(band)}", widths,
                  "- `band_reliability.png`: coverage against nominal, with the diagonal"]
    lines += ["", f"## 3. Dose-response ({d['covariate']} -> mean DetJac in {d['region']})", ""]
    if d["groups"]:
        lines += [
            f"{d['templates']} templates, {d['samples_per_cell']} samples per cell.",
            "",
            "| group | Spearman rho | rho of the means | " + " | ".join(f"{v:g}" for v in d["values"]) + " |",
            "|---|---|---|" + "---|" * len(d["values"]),
        ]
        for name, grp in d["groups"].items():
            rho = _fmt(grp["spearman"]) if grp["spearman"] is not None else "n/a"
            rho_m = _fmt(grp["spearman_of_means"]) if grp["spearman_of_means"] is not None else "n/a"
            lines.append(
                f"| {name} | {rho} | {rho_m} | "
                + " | ".join(_fmt(x) for x in grp["mean_response_per_value"])
                + " |"
            )
        for name, grp in d["groups"].items():
            if grp.get("ground_truth_per_value"):
                lines.append(
                    f"| {name}, ground truth | | | " + " | ".join(_fmt(x) for x in grp["ground_truth_per_value"]) + " |"
                )
        if "last_group_above_first_fraction" in d:
            lo, hi = d["compared_groups"]
            lines += [
                "",
                f"- {hi} above {lo} at equal {d['covariate']}: "
                f"{100 * d['last_group_above_first_fraction']:.0f} % of (template, value) cells",
            ]
        gt = d.get("ground_truth")
        if gt:
            lines.append(
                f"- every (template, group, value) cell against its simulated ground truth: Spearman "
                f"{_fmt(gt['spearman_vs_ground_truth'])}, MAE {_fmt(gt['mean_absolute_error'])} "
                f"(mean true change {_fmt(gt['mean_true_change'])})"
            )
        if d.get("training_range"):
            lo_r, hi_r = d["training_range"]
            lines.append(f"- {d['covariate']} seen in training: {lo_r:g} .. {hi_r:g}")
    else:
        lines.append("No template with a region map: dose-response skipped.")
    return "\n".join(lines) + "\n"
