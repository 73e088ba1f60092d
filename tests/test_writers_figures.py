"""Self-explaining PNG figures: frame-time column labels, row labels, DetJac / band-width colour bars, legend."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from PIL import Image

from monai_igg.engines.writers import (
    _band_multiplier,
    _confidence_row_labels,
    _detjac_bar,
    _gray,
    _time_labels,
    detjac_colormap,
    save_confidence_png,
    save_montage_png,
    sequence_montage,
)

OUTLINE = np.array([96, 96, 96])


def _images(t=3, shape=(32, 32), channels=1, seed=0):
    return np.random.default_rng(seed).random((t + 1, channels, *shape)).astype(np.float32)


def _band(t=3, shape=(32, 32), k=2.0, std=0.05):
    mean = _images(t, shape)
    s = np.full_like(mean, std)
    return SimpleNamespace(mean=mean, std=s, lower=mean - k * s, upper=mean + k * s, num_samples=7)


def _rgb(im):
    return np.asarray(im.convert("RGB")).astype(int)


def _zoomed(tile, zoom):
    return np.asarray(Image.fromarray(tile).resize((tile.shape[1] * zoom, tile.shape[0] * zoom), Image.NEAREST))


def _contains(arr, tile):
    """Whether ``tile`` ``(h, w, 3)`` occurs pixel for pixel in ``arr``."""
    h, w = tile.shape[:2]
    ys, xs = np.nonzero((arr == tile[0, 0]).all(-1))
    return any(
        y + h <= arr.shape[0] and x + w <= arr.shape[1] and np.array_equal(arr[y : y + h, x : x + w], tile)
        for y, x in zip(ys, xs)
    )


def _bar_column(arr, top_mask, bottom_mask):
    """The interior ``(n, 3)`` of a vertical colour bar whose top pixels match ``top_mask`` and bottom ones
    ``bottom_mask``, found through its outline."""
    ty, tx = np.nonzero(top_mask)
    by, bx = np.nonzero(bottom_mask)
    assert ty.size and by.size, "colour bar ends not found"
    assert ty.max() < by.min(), "high end must be on top"
    assert abs(np.median(tx) - np.median(bx)) <= 1, "ends must lie in one vertical strip"
    x = int(np.median(tx))
    col = arr[:, x]
    outline = np.nonzero((col == OUTLINE).all(-1))[0]
    top = outline[outline < ty.min()].max() + 1
    bottom = outline[outline > by.max()].min() - 1
    return col[top : bottom + 1], x


@pytest.mark.parametrize("detjac_range", [(0.5, 2.0), (0.25, 2.0)])
def test_montage_detjac_colorbar_shows_colormap(detjac_range):
    lo, hi = detjac_range
    # J = 1 everywhere: white DetJac tiles, grey frames, so saturated red / blue can only be the colour bar
    im = sequence_montage(_images(), detjac=np.ones((4, 1, 32, 32), np.float32), detjac_range=detjac_range, zoom=2)
    arr = _rgb(im)
    red = (arr[..., 0] > 230) & (arr[..., 1] < 40) & (arr[..., 2] < 40)
    blue = (arr[..., 2] > 230) & (arr[..., 0] < 40) & (arr[..., 1] < 40)
    bar, x = _bar_column(arr, red, blue)
    assert x > 4 * 64, "the colour bar sits right of the four tile columns"
    n = len(bar)
    assert n >= 64  # at least the DetJac row's height
    np.testing.assert_array_equal(bar[0], detjac_colormap(np.array(hi), detjac_range))  # red
    np.testing.assert_array_equal(bar[-1], detjac_colormap(np.array(lo), detjac_range))  # blue
    # log scale: J = 1 lies at log(1/lo) / log(hi/lo) of the height from the bottom, and is white there
    i1 = round((1 - math.log(1 / lo) / math.log(hi / lo)) * (n - 1))
    assert (bar[i1] >= 250).all()
    expected = detjac_colormap(lo * (hi / lo) ** (1 - np.arange(n) / (n - 1)), detjac_range)
    assert np.abs(bar - expected).max() <= 1


def test_montage_detjac_ticks_are_numbers_of_the_range():
    ticks = dict((s, u) for u, s in _detjac_bar((0.5, 2.0)).ticks)
    assert ticks == {"0.5": 0.0, "2": 1.0, "1": pytest.approx(0.5)}
    ticks = dict((s, u) for u, s in _detjac_bar((0.25, 4.0)).ticks)
    assert set(ticks) == {"0.25", "0.5", "1", "2", "4"} and ticks["2"] == pytest.approx(0.75)
    with pytest.raises(ValueError, match="detjac_range"):
        sequence_montage(_images(), detjac=np.ones((4, 1, 32, 32)), detjac_range=(1.5, 2.0))


def test_montage_legend_area_and_tiles_unchanged(tmp_path):
    x, zoom, vmin, vmax = _images(), 2, 0.2, 0.8
    dj = np.exp(np.random.default_rng(1).normal(0, 0.3, (4, 1, 32, 32))).astype(np.float32)
    bare = sequence_montage(x, detjac=dj, zoom=zoom, vmin=vmin, vmax=vmax, labels=False)
    assert bare.size == (4 * (64 + 2) + 2, 2 * (64 + 2) + 2)  # the historic bare grid
    full = sequence_montage(x, detjac=dj, zoom=zoom, vmin=vmin, vmax=vmax)
    no_dj = sequence_montage(x, zoom=zoom, vmin=vmin, vmax=vmax)
    # row-label column + colour bar with ticks on the side, time labels above and the legend below
    assert full.width >= bare.width + 30 + 10
    assert full.height >= bare.height + 10 + 30
    assert full.width > no_dj.width  # the colour bar's column exists only with a DetJac row
    arr = np.asarray(full)
    for k in range(4):  # every tile keeps its pixels and the shared intensity window
        assert _contains(arr, _zoomed(_gray(x[k], vmin, vmax), zoom))
        assert _contains(arr, _zoomed(detjac_colormap(dj[k, 0]), zoom))
    p = save_montage_png(torch.as_tensor(x), tmp_path / "sub" / "m.png", detjac=torch.as_tensor(dj), zoom=zoom,
                         vmin=vmin, vmax=vmax, times=[0, 1, 2, 3], time_unit="y")
    with Image.open(p) as im:
        # same layout; the legend line explaining t = k/T is not needed with explicit times
        assert im.size[0] == full.size[0] and im.size[1] < full.size[1]


def test_time_labels_default_and_given():
    assert _time_labels(4, None, "") == ["t=0.00", "t=0.33", "t=0.67", "t=1.00"]
    assert _time_labels(1, None, "") == ["t=0.00"]
    assert _time_labels(3, [0, 1.5, 3.0], "y") == ["t=0 y", "t=1.5 y", "t=3 y"]
    assert _time_labels(2, torch.tensor([0.0, 48.0]), "h") == ["t=0 h", "t=48 h"]
    x = _images()
    a = np.asarray(sequence_montage(x, zoom=2))
    b = np.asarray(sequence_montage(x, zoom=2, times=[0.0, 1.0, 2.0, 3.0], time_unit="y"))
    assert a.shape[1] == b.shape[1] and not np.array_equal(a[:20], b[:20])  # different column headers


@pytest.mark.parametrize("n_times", [3, 5])
def test_times_of_wrong_length_raise(tmp_path, n_times):
    times = list(range(n_times))
    msg = rf"times has {n_times} entries but the sequence has 4 frames"
    with pytest.raises(ValueError, match=msg):
        sequence_montage(_images(), times=times)
    with pytest.raises(ValueError, match=msg):
        save_montage_png(_images(), tmp_path / "m.png", times=times, labels=False)
    with pytest.raises(ValueError, match=msg):
        save_confidence_png(_band(), tmp_path / "c.png", times=times)
    assert not (tmp_path / "c.png").exists()


def test_confidence_row_labels_follow_the_band():
    b = _band()
    assert _band_multiplier(b.mean, b.std, b.lower, b.upper) == pytest.approx(2.0)
    assert _confidence_row_labels(2.0) == ["lower bound (LB)\nmean - 2 std", "mean", "upper bound (UB)\nmean + 2 std",
                                           "band width\nUB - LB = 4 std"]
    b = _band(k=1.96)
    assert _confidence_row_labels(_band_multiplier(b.mean, b.std, b.lower, b.upper))[0].endswith("mean - 1.96 std")
    # float32 rounding on large intensities still reads as mean -/+ 2 std
    mean = (100 + _images()).astype(np.float32)
    s = (1e-3 * (1 + _images(seed=2))).astype(np.float32)
    assert _band_multiplier(mean, s, mean - 2 * s, mean + 2 * s) == pytest.approx(2.0, rel=1e-3)
    # bounds that are not mean -/+ k std, or no std: no claim about std in the labels
    assert _band_multiplier(b.mean, b.std, b.lower, b.upper + 0.1) is None
    assert _band_multiplier(b.mean, None, b.lower, b.upper) is None
    assert _confidence_row_labels(None) == ["lower bound (LB)", "mean", "upper bound (UB)", "band width\nUB - LB"]


def test_confidence_png_heat_colorbar_and_legend(tmp_path):
    band = _band(std=0.05)  # uniform width 0.2: white heat tiles, so orange pixels belong to the colour bar
    bare = save_confidence_png(band, tmp_path / "bare.png", zoom=2, labels=False)
    full = save_confidence_png(band, tmp_path / "full.png", zoom=2, times=[0, 16, 32, 48], time_unit="h")
    with Image.open(bare) as b, Image.open(full) as f:
        assert b.size == (4 * (64 + 2) + 2, 4 * (64 + 2) + 2)
        assert f.width >= b.width + 60 + 10 and f.height >= b.height + 10 + 30
        arr = _rgb(f)
    orange = (arr[..., 0] > 230) & (arr[..., 1] > 90) & (arr[..., 1] < 170) & (arr[..., 2] < 30)
    dark = (arr[..., :3] < 30).all(-1)
    oy, ox = np.nonzero(orange)
    keep = np.zeros_like(dark)
    keep[oy.max() :, ox.min() : ox.max() + 1] = True  # below the orange middle, not the black tick labels
    dark &= keep
    bar, x = _bar_column(arr, orange, dark)
    assert x > 4 * 64
    assert (bar[0] >= 250).all() and (bar[-1] == 0).all()  # white at the maximum width, black at 0
    brightness = bar.sum(-1)
    assert (np.diff(brightness) <= 0).all()  # black -> red -> yellow -> white from bottom to top
    # the heat bar spans at least the band-width row (the last of four rows)
    assert len(bar) >= 64 and bar.shape[0] < arr.shape[0] / 3


def test_3d_and_rgb_figures(tmp_path):
    vol = _images(t=2, shape=(8, 10, 6))
    dj = np.ones((3, 1, 8, 10, 6), np.float32)
    im = sequence_montage(vol, detjac=dj, zoom=3, slice_axis=0, slice_index=5, times=[0, 2, 4], time_unit="y")
    assert _contains(np.asarray(im), _zoomed(_gray(vol[1, :, 5], float(vol[:, :, 5].min()),
                                                   float(vol[:, :, 5].max())), 3))
    rgb = _images(t=1, shape=(16, 16), channels=3)
    tile = _zoomed(_gray(rgb[1], float(rgb.min()), float(rgb.max())), 2)
    assert _contains(np.asarray(sequence_montage(rgb, zoom=2)), tile) and tile.std(-1).max() > 0  # colour kept
    band = SimpleNamespace(mean=vol, lower=vol - 0.1, upper=vol + 0.1)  # no std / num_samples attributes
    p = save_confidence_png(band, tmp_path / "c3.png", zoom=2, slice_axis=1)
    with Image.open(p) as f:
        assert f.height > 4 * 2 * 10
