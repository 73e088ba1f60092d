"""Update what a bundle release states about its shipped weights.

- ``large_files.yml``: the md5 of every file it lists (the files are stored in the bundle's ``models/``).
- with ``--report``: ``eval_metrics`` of ``configs/metadata.json`` from an ``evaluation/report.json`` of the
  shipped weights, and the same figures in the Performance table of ``docs/README.md``.

Usage (from the repository root)::

    python tools/update_bundle_release.py bundles/igg_brain_mri --report outputs/igg_brain_quick/evaluation/report.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
from pathlib import Path
from typing import Any

import yaml

__all__ = [
    "REPORT_KEYS", "PLANT_REPORT_KEYS", "eval_metrics_from_report", "update_large_files", "update_eval_metrics",
    "readme_metrics", "main",
]

#: metadata ``eval_metrics`` key -> (path in report.json, rounding digits)
REPORT_KEYS: dict[str, tuple[tuple[str, ...], int]] = {
    "dose_response_spearman_CN": (("dose_response", "groups", "CN", "spearman"), 2),
    "dose_response_spearman_AD": (("dose_response", "groups", "AD", "spearman"), 2),
    "ad_above_cn_fraction": (("dose_response", "last_group_above_first_fraction"), 2),
    "sampled_vs_true_expansion_spearman": (("generation", "region_response", "spearman_vs_ground_truth"), 2),
    "expansion_mean_absolute_error": (("generation", "region_response", "mean_absolute_error"), 3),
    "v0_relative_l2": (("geodesic", "v0_relative_l2_vs_ground_truth"), 2),
    "fraction_samples_without_folding": (("generation", "fraction_samples_without_folding"), 3),
    "ssim_mean_sample": (("generation", "ssim_mean_sample"), 3),
    "ssim_template": (("generation", "ssim_template"), 3),
}
#: the same for the plant bundle (one growth curve, the plant's foreground area)
PLANT_REPORT_KEYS: dict[str, tuple[tuple[str, ...], int]] = {
    "dose_response_spearman": (("dose_response", "groups", "all", "spearman"), 2),
    "sampled_vs_true_area_spearman": (("generation", "region_response", "spearman_vs_ground_truth"), 2),
    "area_ratio_mean_absolute_error": (("generation", "region_response", "mean_absolute_error"), 3),
    "mean_true_area_change": (("generation", "region_response", "mean_true_change"), 3),
    "fraction_samples_without_folding": (("generation", "fraction_samples_without_folding"), 3),
    "ssim_mean_sample": (("generation", "ssim_mean_sample"), 3),
    "ssim_template": (("generation", "ssim_template"), 3),
}
_KEYS_BY_TASK = {"brain": REPORT_KEYS, "plant": PLANT_REPORT_KEYS}
_ROW = re.compile(r"^\| `(?P<key>\w+)` \| (?P<value>[^|]+?) \|")


def md5(path: Path) -> str:
    h = hashlib.md5()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def eval_metrics_from_report(report: dict[str, Any]) -> dict[str, float]:
    """The figures of :data:`REPORT_KEYS` (:data:`PLANT_REPORT_KEYS` for a plant report) from an evaluation
    report (a missing figure raises ``KeyError``)."""
    out = {}
    for key, (path, digits) in _KEYS_BY_TASK[report.get("task", "brain")].items():
        value: Any = report
        for p in path:
            if not isinstance(value, dict) or p not in value or value[p] is None:
                raise KeyError(f"the report has no {'.'.join(path)} (for {key}).")
            value = value[p]
        out[key] = round(float(value), digits)
    return out


def update_large_files(bundle: Path) -> list[dict[str, Any]]:
    """Write the md5 of every file listed in ``bundle/large_files.yml`` (each must exist)."""
    path = bundle / "large_files.yml"
    doc = yaml.safe_load(path.read_text())
    text = path.read_text()
    for entry in doc["large_files"]:
        f = bundle / entry["path"]
        if not f.is_file():
            raise FileNotFoundError(f"{path} lists '{entry['path']}', which is not in {bundle}.")
        new = md5(f)
        block = re.compile(r'(- path: "' + re.escape(entry["path"]) + r'"\n(?:\s+\w+: .*\n)*?\s+hash_val: )"[^"]*"')
        text, n = block.subn(lambda m, new=new: m.group(1) + f'"{new}"', text)
        if n != 1:
            raise ValueError(f"cannot find the hash_val of '{entry['path']}' in {path}.")
        entry["hash_val"] = new
    path.write_text(text)
    return doc["large_files"]


def _performance_section(readme: str) -> tuple[int, int]:
    """Start and end offsets of the README's Performance section (up to the next heading of its level or above)."""
    m = re.search(r"^(#+) \**Performance\**\s*$", readme, flags=re.M)
    if m is None:
        raise ValueError("the README has no Performance heading.")
    level = len(m.group(1))
    nxt = re.compile(rf"^#{{1,{level}}} ", flags=re.M).search(readme, m.end())
    return m.end(), nxt.start() if nxt else len(readme)


def readme_metrics(readme: str) -> dict[str, str]:
    """``key -> value`` of the rows ``| `key` | value | ...`` of the README's Performance section."""
    start, end = _performance_section(readme)
    return {m["key"]: m["value"].strip() for line in readme[start:end].splitlines() if (m := _ROW.match(line))}


def update_eval_metrics(bundle: Path, metrics: dict[str, float]) -> None:
    """Write ``metrics`` into the metadata's ``eval_metrics`` and the README's Performance table."""
    meta_file = bundle / "configs" / "metadata.json"
    meta = json.loads(meta_file.read_text())
    meta["eval_metrics"] = metrics
    meta_file.write_text(json.dumps(meta, indent=4) + "\n")
    readme_file = bundle / "docs" / "README.md"
    readme = readme_file.read_text()
    start, end = _performance_section(readme)
    lines = []
    for line in readme[start:end].splitlines(keepends=True):
        m = _ROW.match(line)
        if m and m["key"] in metrics:
            line = line[: m.start("value")] + f"{metrics[m['key']]:g}" + line[m.end("value"):]
        lines.append(line)
    readme_file.write_text(readme[:start] + "".join(lines) + readme[end:])
    missing = set(metrics) - set(readme_metrics(readme_file.read_text()))
    if missing:
        raise ValueError(f"{readme_file}: the Performance table has no row for {sorted(missing)}.")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle", type=Path, help="the bundle folder, e.g. bundles/igg_brain_mri")
    parser.add_argument("--report", type=Path, help="evaluation/report.json of the shipped weights")
    args = parser.parse_args(argv)
    if (args.bundle / "large_files.yml").is_file():
        for entry in update_large_files(args.bundle):
            print(f"{entry['path']}: md5 {entry['hash_val']}")
    if args.report is not None:
        metrics = eval_metrics_from_report(json.loads(args.report.read_text()))
        update_eval_metrics(args.bundle, metrics)
        print(json.dumps(metrics, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
