"""Analytic synthetic "head" phantoms shared by the transform tests (and sanity tests of them).

The phantom is a function of RAS world coordinates (mm), so it can be sampled on any grid --
oblique, anisotropic, or through a known affine map -- without interpolation error. It has a
scalp, a dark skull, a textured brain with two ventricles and an asymmetric bright marker in the
right-anterior-superior brain (so that flips and axis swaps are detectable).
"""

from __future__ import annotations

import nibabel as nib
import numpy as np

HEAD_AXES = (17.0, 20.0, 16.0)
SKULL_AXES = (14.5, 17.5, 13.5)
BRAIN_AXES = (12.5, 15.5, 11.5)
VENTRICLES = (((-3.5, 1.0, 2.0), (2.0, 5.5, 3.0)), ((3.5, 1.0, 2.0), (2.0, 5.5, 3.0)))
MARKER_CENTER = (6.5, 8.0, 3.5)
MARKER_RADIUS = 3.0
# wave vectors (rad/mm) and phases of the smooth brain texture; fixed so phantoms are deterministic
_WAVES = (((0.55, 0.2, 0.1), 0.3), ((-0.15, 0.6, 0.25), 1.1), ((0.3, -0.25, 0.65), 2.0), ((0.7, 0.5, -0.3), 0.7))


def _pts3(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape[1] == 2:
        pts = np.concatenate([pts, np.zeros((pts.shape[0], 1))], 1)
    return pts


def _soft_ellipsoid(pts: np.ndarray, center, axes, edge: float = 0.8) -> np.ndarray:
    """Smooth indicator of an ellipsoid; ``edge`` is the transition width in mm (approx.)."""
    d = (pts - np.asarray(center)) / np.asarray(axes)
    r = np.sqrt((d**2).sum(1))
    scale = float(np.mean(axes))
    return 1.0 / (1.0 + np.exp(-np.clip((1.0 - r) * scale / edge, -50, 50)))


def brain_indicator(points: np.ndarray) -> np.ndarray:
    """Soft brain mask in [0, 1] at RAS points ``(N, 2|3)``."""
    return _soft_ellipsoid(_pts3(points), (0, 0, 0), BRAIN_AXES)


def head_phantom(points: np.ndarray, texture: float = 0.12, marker: bool = True) -> np.ndarray:
    """Phantom intensity (>= 0) at RAS points ``(N, 2|3)`` (2D points lie in the plane z = 0)."""
    pts = _pts3(points)
    head = _soft_ellipsoid(pts, (0, 0, 0), HEAD_AXES)
    skull = _soft_ellipsoid(pts, (0, 0, 0), SKULL_AXES)
    brain = _soft_ellipsoid(pts, (0, 0, 0), BRAIN_AXES)
    img = 0.55 * head - 0.45 * skull + 0.7 * brain
    for c, a in VENTRICLES:
        img = img - 0.5 * _soft_ellipsoid(pts, c, a)
    if texture:
        tex = sum(np.sin(pts @ np.asarray(k) + ph) for k, ph in _WAVES) / len(_WAVES)
        img = img + texture * tex * brain
    if marker:
        img = img + 0.6 * _soft_ellipsoid(pts, MARKER_CENTER, (MARKER_RADIUS,) * 3)
    return np.clip(img, 0.0, None)


def grid_points(shape, affine) -> np.ndarray:
    """RAS world coordinates ``(prod(shape), r)`` of every voxel (C order) of a grid."""
    r = len(shape)
    aff = np.asarray(affine, dtype=np.float64)
    idx = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1).reshape(-1, r)
    if aff.shape[0] == r + 1:
        return idx @ aff[:r, :r].T + aff[:r, r]
    # a 2D grid with a 4x4 affine: embed the index in 3D with k = 0
    idx3 = np.concatenate([idx, np.zeros((idx.shape[0], 1))], 1)
    return (idx3 @ aff[:3, :3].T + aff[:3, 3])[:, :r]


def sample(fn, shape, affine, world_map=None) -> np.ndarray:
    """Sample ``fn`` on a grid; ``world_map`` (homogeneous RAS matrix ``G``) samples ``fn(G y)``."""
    pts = grid_points(shape, affine)
    if world_map is not None:
        g = np.asarray(world_map, dtype=np.float64)
        r = pts.shape[1]
        pts = pts @ g[:r, :r].T + g[:r, r]
    return fn(pts).reshape(shape).astype(np.float32)


def rotation(axis: str, degrees: float) -> np.ndarray:
    t = np.deg2rad(degrees)
    c, s = np.cos(t), np.sin(t)
    m = {"x": [[1, 0, 0], [0, c, -s], [0, s, c]], "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
         "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[axis]
    return np.asarray(m, dtype=np.float64)


def centered_affine(shape, spacing, rot=None, center=(0.0, 0.0, 0.0), flips=None) -> np.ndarray:
    """A RAS affine with given spacing / rotation / axis flips whose grid centre sits at ``center``."""
    r = len(shape)
    m = np.diag(np.asarray(spacing, dtype=np.float64))
    if flips is not None:
        m = m @ np.diag(flips)
    if rot is not None:
        m = np.asarray(rot)[:r, :r] @ m
    aff = np.eye(r + 1)
    aff[:r, :r] = m
    aff[:r, r] = np.asarray(center[:r]) - m @ ((np.asarray(shape) - 1) / 2.0)
    return aff


def save_nifti(path, array: np.ndarray, affine: np.ndarray) -> str:
    nib.save(nib.Nifti1Image(np.asarray(array, dtype=np.float32), affine), str(path))
    return str(path)


def dice(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a) > 0.5, np.asarray(b) > 0.5
    return float(2.0 * (a & b).sum() / max(a.sum() + b.sum(), 1))


# ---------------------------------------------------------------------------------------------
def test_phantom_marker_sits_where_defined_on_an_oblique_grid():
    shape = (30, 28, 24)
    aff = centered_affine(shape, (1.6, 1.8, 2.0), rot=rotation("z", 25) @ rotation("x", 15), flips=(-1, 1, -1))
    img = sample(lambda p: head_phantom(p, texture=0.0), shape, aff)
    marker = img > 1.0  # only the marker exceeds brain intensity (0.8)
    assert marker.sum() > 5
    pts = grid_points(shape, aff)[marker.ravel()]
    np.testing.assert_allclose(pts.mean(0), MARKER_CENTER, atol=1.0)


def test_phantom_is_textured_inside_brain_and_deterministic():
    shape = (24, 24, 24)
    aff = centered_affine(shape, (1.5, 1.5, 1.5))
    a = sample(head_phantom, shape, aff)
    b = sample(head_phantom, shape, aff)
    np.testing.assert_array_equal(a, b)
    inside = sample(brain_indicator, shape, aff) > 0.99
    assert a[inside].std() > 0.05  # texture gives mutual information something to lock on to
