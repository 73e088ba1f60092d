"""Betti numbers of known shapes (gudhi cubical homology) and the image-based topology-error rate."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from monai_igg.metrics import (
    TopologyErrorMetric,
    betti_numbers,
    frame_betti_numbers,
    persistent_betti_numbers,
    topology_error_rate,
)

pytest.importorskip("gudhi")


def _radius(shape, centre):
    grid = np.meshgrid(*[np.arange(s) for s in shape], indexing="ij")
    return np.sqrt(sum((g - c) ** 2 for g, c in zip(grid, centre)))


def disk(n=24, r=6, centre=None):
    return _radius((n, n), centre or (n / 2, n / 2)) < r


def annulus(n=24, r_in=4, r_out=8):
    r = _radius((n, n), (n / 2, n / 2))
    return (r < r_out) & (r > r_in)


def test_betti_numbers_2d_shapes():
    assert betti_numbers(disk()) == (1, 0)
    assert betti_numbers(annulus()) == (1, 1)
    assert betti_numbers(disk(32, 5, (8, 8)) | disk(32, 5, (22, 22))) == (2, 0)
    assert betti_numbers(np.zeros((8, 8))) == (0, 0)
    # a torch tensor works as well, and an annulus with two holes has b1 = 2
    two_holes = torch.from_numpy(disk(32, 13, (16, 16)) & ~disk(32, 3, (16, 9)) & ~disk(32, 3, (16, 23)))
    assert betti_numbers(two_holes) == (1, 2)


def test_betti_numbers_3d_shapes():
    n = 20
    r = _radius((n, n, n), (n / 2, n / 2, n / 2))
    assert betti_numbers(r < 6) == (1, 0, 0)
    assert betti_numbers((r < 7) & (r > 4)) == (1, 0, 1)  # hollow sphere: one enclosed cavity
    # solid torus around the z axis: distance to the circle of radius 6 in the z = centre plane below 2.5
    x, y, z = np.meshgrid(*[np.arange(n) - n / 2 for _ in range(3)], indexing="ij")
    torus = (np.sqrt(x**2 + y**2) - 6) ** 2 + z**2 < 2.5**2
    assert betti_numbers(torus) == (1, 1, 0)


def test_connectivity_of_diagonal_pixels():
    diagonal = np.eye(6, dtype=bool)
    assert betti_numbers(diagonal, connectivity="full") == (1, 0)  # corner-touching pixels are connected
    assert betti_numbers(diagonal, connectivity="face") == (6, 0)  # only axis neighbours are
    with pytest.raises(ValueError, match="connectivity"):
        betti_numbers(diagonal, connectivity="corner")
    with pytest.raises(ValueError, match="2D or 3D"):
        betti_numbers(np.zeros(5))


def test_topology_error_rate_identities():
    template = disk(24, 8)
    same = np.stack([template] * 4)
    assert topology_error_rate(same, template) == 0.0
    punched = same.copy()
    punched[:, 12, 12] = False  # a hole in the middle of every frame: b1 0 -> 1
    assert topology_error_rate(punched, template) == 1.0
    half = same.copy()
    half[1::2, 12, 12] = False
    assert topology_error_rate(half, template) == 0.5
    np.testing.assert_array_equal(frame_betti_numbers(half, 2), [[1, 0], [1, 1], [1, 0], [1, 1]])
    with pytest.raises(ValueError, match="template's spatial shape"):
        topology_error_rate(same[:, :20], template)


def test_topology_error_metric_cumulates_per_frame():
    template = torch.from_numpy(disk(24, 8)).float()
    frames = template.expand(2, 3, 1, 24, 24).clone()  # (B, T+1, 1, H, W)
    frames[0, 2, 0, 12, 12] = 0.0  # pair 0, last frame: a hole
    metric = TopologyErrorMetric(threshold=0.5)
    metric(frames, template.expand(2, 1, 24, 24))
    metric(frames[1:], template.expand(1, 1, 24, 24))  # a second batch, all frames correct
    assert metric.get_buffer().shape == (3, 3)
    assert metric.aggregate().item() == pytest.approx(1 / 9)
    np.testing.assert_allclose(metric.aggregate("mean_batch").numpy(), [0.0, 0.0, 1 / 3])
    with pytest.raises(ValueError, match="template"):
        metric(frames, template.expand(2, 24, 24))


def _ring_image(n=32, level=0.8, seed=0, noise=0.0):
    """A smooth ring of intensity ``level`` on a zero background (plus optional uniform noise)."""
    r = _radius((n, n), (n / 2, n / 2))
    img = level * np.exp(-((r - 8.0) ** 2) / 8.0)
    if noise:
        img = img + np.random.default_rng(seed).uniform(-noise, noise, img.shape)
    return img


def test_persistent_betti_numbers_of_a_thresholded_image():
    img = _ring_image()
    # tolerance 0: the Betti numbers of the mask (>= threshold)
    assert persistent_betti_numbers(img, 0.4) == betti_numbers(img >= 0.4) == (1, 1)
    # features must persist over threshold +- tolerance: the ring (peak 0.8) does from 0.6 down to 0.2
    assert persistent_betti_numbers(img, 0.4, tolerance=0.2) == (1, 1)
    # ... but not beyond its peak: nothing is present at 0.4 + 0.45
    assert persistent_betti_numbers(img, 0.4, tolerance=0.45) == (0, 0)
    # noise of amplitude 0.05 breaks a mask whose level it crosses into specks ...
    noisy = _ring_image(noise=0.05)
    assert betti_numbers(noisy >= 0.03)[0] > 5
    # ... and cannot change the features that persist over a tolerance above it (stability of persistence)
    for seed in range(5):
        assert persistent_betti_numbers(_ring_image(noise=0.05, seed=seed), 0.4, tolerance=0.1) == (1, 1)
    ball = (_radius((12, 12, 12), (6, 6, 6)) < 4).astype(float)
    assert persistent_betti_numbers(ball, 0.5, 0.2) == (1, 0, 0)
    with pytest.raises(ValueError, match="tolerance"):
        persistent_betti_numbers(img, 0.4, tolerance=-1.0)
    with pytest.raises(ValueError, match="2D or 3D"):
        persistent_betti_numbers(img[0], 0.4)


def test_topology_error_rate_of_intensity_frames():
    template = _ring_image()
    noisy = np.stack([_ring_image(noise=0.05, seed=s) for s in range(4)])
    # persisting features only: noise below the tolerance changes nothing
    assert topology_error_rate(noisy, template, threshold=0.4, tolerance=0.1) == 0.0
    # a gap cut through the ring opens its loop in every frame
    cut = noisy.copy()
    cut[:, 14:18, :14] = 0.0  # across the ring at x = 8 +- 4
    assert topology_error_rate(cut, template, threshold=0.4, tolerance=0.1) == 1.0
    metric = TopologyErrorMetric(threshold=0.4, tolerance=0.1)
    frames = torch.as_tensor(np.stack([noisy, cut]))[:, :, None].float()  # (B, T+1, 1, H, W)
    ref = torch.as_tensor(np.stack([template, template]))[:, None].float()
    metric(frames, ref)
    assert metric.aggregate().item() == pytest.approx(0.5)
