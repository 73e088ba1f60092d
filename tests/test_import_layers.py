"""Imports run one way: geodesic <- losses / networks <- engines <- evaluation (<- bundles' configs)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "monai_igg"
# a package may import only itself and the packages listed for it (data, transforms and metrics are leaves
# that the learning packages use; geodesic imports only torch)
ALLOWED = {
    "geodesic": set(),
    "losses": {"geodesic"},
    "metrics": {"geodesic"},
    "networks": {"geodesic"},
    "transforms": {"data", "networks"},
    "data": {"geodesic", "networks", "transforms"},
    "engines": {"geodesic", "losses", "metrics", "networks", "data", "transforms"},
    "baselines": {"geodesic", "losses", "metrics", "networks", "data", "transforms", "engines"},
    "evaluation": {"geodesic", "losses", "metrics", "networks", "data", "transforms", "engines", "baselines"},
}


def _imported_packages(path: Path, package: str, root: Path = PKG) -> set[str]:
    tree = ast.parse(path.read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this file's package
                base = path.relative_to(root).parts[: -node.level]
                mod = ".".join(base + ((node.module,) if node.module else ()))
            else:
                mod = node.module or ""
                if not mod.startswith("monai_igg"):
                    continue
                mod = mod[len("monai_igg.") :] if mod != "monai_igg" else ""
            found.add(mod.split(".")[0])
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("monai_igg."):
                    found.add(a.name.split(".")[1])
    return {p for p in found if p and p != package}


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_imports_run_one_way(package):
    bad = {}
    for f in sorted((PKG / package).rglob("*.py")):
        extra = _imported_packages(f, package) - ALLOWED[package]
        if extra:
            bad[str(f.relative_to(PKG))] = sorted(extra)
    assert not bad, f"{package} imports against the layering: {bad}"


def test_the_check_sees_a_violation(tmp_path):
    assert _imported_packages(PKG / "geodesic" / "metric.py", "geodesic") == set()
    probe = tmp_path / "geodesic" / "probe.py"
    probe.parent.mkdir()
    probe.write_text(
        "from monai_igg.engines import sampler\nfrom ..networks import fno\nfrom .metric import FluidMetric\n"
    )
    assert _imported_packages(probe, "geodesic", root=tmp_path) == {"engines", "networks"}
