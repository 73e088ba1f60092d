import math

import pytest
import torch

from monai_igg.geodesic import FluidMetric, shoot
from monai_igg.metrics.geodesic_error import (
    GeodesicErrorMetric,
    deformation_error,
    geodesic_errors,
    image_error,
    velocity_mae,
    velocity_relative_l2,
)
from monai_igg.metrics.plot import plot_geodesic_errors
from monai_igg.metrics.topology import TopologyMetric, detjac, detjac_min, folding_fraction

METRIC = FluidMetric(alpha=2.0, gamma=1.0, power=2)


def _path(steps=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    v0 = METRIC.random_velocity(2, (24, 24), max_displacement=2.5, generator=g, dtype=torch.float64)
    return shoot(v0, METRIC, num_steps=steps)


def test_pointwise_errors_known_values():
    ref = _path()
    pred = ref + torch.tensor([0.3, -0.4], dtype=torch.float64).reshape(1, 1, 2, 1, 1)
    torch.testing.assert_close(velocity_mae(pred, ref), torch.full((2, 5), 0.35, dtype=torch.float64))
    expected_rel = 0.5 * math.sqrt(24 * 24) / ref.flatten(2).norm(dim=2)
    torch.testing.assert_close(velocity_relative_l2(pred, ref), expected_rel)
    # a constant displacement offset of (0.3, -0.4) is 0.5 voxel away everywhere
    torch.testing.assert_close(deformation_error(pred, ref), torch.full((2, 5), 0.5, dtype=torch.float64))
    imgs = torch.rand(2, 5, 1, 8, 8, dtype=torch.float64)
    torch.testing.assert_close(image_error(imgs + 0.2, imgs), torch.full((2, 5), 0.2, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"\(2, 5, 2, 24, 24\).*\(2, 4, 2, 24, 24\)"):
        velocity_mae(pred, ref[:, :4])
    with pytest.raises(ValueError, match="D = len"):
        deformation_error(imgs, imgs)


def test_geodesic_errors_zero_for_exact_and_growing_for_shifted_path():
    ref = _path()
    source = torch.rand(2, 1, 24, 24, dtype=torch.float64)
    exact = geodesic_errors(ref, ref, source=source)
    assert set(exact) == {"velocity_mae", "velocity_relative_l2", "deformation_error", "image_error"}
    assert all(v.shape == (2, 5) and v.abs().max() == 0 for v in exact.values())
    shifted = torch.cat([ref[:, :1], ref[:, :-1]], dim=1)
    err = geodesic_errors(shifted, ref, source=source)
    assert (err["velocity_relative_l2"][:, 1:] > 0.01).all()
    assert (err["deformation_error"][:, 0] == 0).all()
    # the map error accumulates along the path
    assert (err["deformation_error"][:, -1] > err["deformation_error"][:, 1]).all()
    assert (err["image_error"][:, -1] > 0).all()
    assert "image_error" not in geodesic_errors(shifted, ref)


def test_geodesic_error_metric_cumulates_and_reduces():
    ref = _path()
    pred = ref + 0.1
    metric = GeodesicErrorMetric("velocity_mae")
    metric(pred, ref)
    metric(pred[:1], ref[:1])
    assert metric.get_buffer().shape == (3, 4)  # steps 1..T only
    assert float(metric.aggregate()) == pytest.approx(0.1, rel=1e-6)
    assert metric.aggregate("mean_batch").shape == (4,)
    full = GeodesicErrorMetric("velocity_relative_l2", skip_first=False)
    full(pred, ref)
    assert full.get_buffer().shape == (2, 5)
    with pytest.raises(ValueError, match="error"):
        GeodesicErrorMetric("fid")


def test_topology_identity_and_known_folding():
    n = 32
    zero = torch.zeros(2, 2, n, n, dtype=torch.float64)
    assert (detjac(zero) == 1).all() and detjac(zero).shape == (2, 1, n, n)
    assert (folding_fraction(zero) == 0).all() and (detjac_min(zero) == 1).all()
    # u_0 = A sin(2 pi i / n): periodic central differences give det = 1 + a cos(theta), a = A sin(2 pi / n)
    amplitude = 3.0 / math.sin(2 * math.pi / n)
    theta = 2 * math.pi * torch.arange(n, dtype=torch.float64) / n
    ddf = zero.clone()
    ddf[:, 0] = (amplitude * torch.sin(theta))[:, None]
    a = amplitude * math.sin(2 * math.pi / n)
    torch.testing.assert_close(detjac_min(ddf), torch.full((2, 1), 1 - a, dtype=torch.float64))
    expected = float((1 + a * torch.cos(theta) <= 0).double().mean())
    torch.testing.assert_close(folding_fraction(ddf), torch.full((2, 1), expected, dtype=torch.float64))
    assert 0.3 < expected < 0.5
    # sequences (B, T+1, D, *S) and 3D fields
    seq = torch.stack([zero, ddf], dim=1)
    torch.testing.assert_close(folding_fraction(seq)[:, 1], folding_fraction(ddf)[:, 0])
    assert detjac(seq).shape == (2, 2, n, n)
    assert folding_fraction(torch.zeros(1, 3, 8, 8, 8)).shape == (1, 1)
    with pytest.raises(ValueError, match="ambiguous"):
        folding_fraction(torch.zeros(1, 3, 2, 8, 8))
    assert folding_fraction(torch.zeros(1, 3, 2, 8, 8), sequence=True).shape == (1, 3)
    with pytest.raises(ValueError, match=r"\(2, 4, 8, 8\)"):
        detjac(torch.zeros(2, 4, 8, 8))


def test_topology_metric():
    ddf = torch.zeros(2, 2, 16, 16)
    ddf[1, 0] = (4.0 * torch.sin(2 * math.pi * torch.arange(16) / 16))[:, None]
    fold = TopologyMetric("folding_fraction")
    fold(ddf)
    assert fold.aggregate("none")[0] == 0 and fold.aggregate("none")[1] > 0
    dmin = TopologyMetric("detjac_min")
    dmin(ddf)
    assert dmin.aggregate("none")[1, 0] < 0 < dmin.aggregate("none")[0, 0]
    with pytest.raises(ValueError, match="kind"):
        TopologyMetric("euler_characteristic")


def test_plot_writes_png(tmp_path):
    ref = _path()
    errors = geodesic_errors(torch.cat([ref[:, :1], ref[:, :-1]], 1), ref)
    path = plot_geodesic_errors(errors, tmp_path / "sub" / "errors.png", title="shifted path")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    with pytest.raises(ValueError, match="same number of time points"):
        plot_geodesic_errors({"a": [0, 1, 2], "b": [0, 1]}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="at least one"):
        plot_geodesic_errors({}, tmp_path / "x.png")
