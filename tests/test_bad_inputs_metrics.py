"""Bad inputs of the metrics and the image I/O: each raises a clear error instead of a wrong figure or a crash.

One row per probe: ``(id, call, exception type, regex the message must contain)``; ``call`` takes the pytest
``tmp_path`` (for the I/O rows) and makes the call. The last rows check that valid input still gives the right
figure. NaN is never a figure: a NaN in any DetJac, folding, coverage, Betti or FID input raises.
"""

from __future__ import annotations

import re

import nibabel as nib
import numpy as np
import pytest
import torch

from monai_igg.data.io import load_field, load_image, save_field, save_image
from monai_igg.metrics import (
    TopologyErrorMetric,
    TopologyMetric,
    band_coverage,
    betti_numbers,
    detjac,
    detjac_min,
    fid,
    folding_fraction,
    inception_score,
    kid,
    persistent_betti_numbers,
    ssim_per_frame,
)

NAN = float("nan")


def _with_nan(shape, where=(0,), value=NAN, dtype=torch.float64):
    x = torch.zeros(shape, dtype=dtype)
    x[where] = value
    return x


def _ring() -> np.ndarray:
    ring = np.zeros((7, 7))
    ring[1:6, 1:6] = 1
    ring[3, 3] = 0
    return ring


def _ddf_nan(shape=(1, 2, 6, 6)) -> torch.Tensor:
    ddf = torch.zeros(shape, dtype=torch.float64)
    ddf.view(-1)[5] = NAN
    return ddf


def _samples(nan_in=None):
    gen = torch.Generator().manual_seed(0)
    samples = torch.randn(1, 3, 2, 1, 4, 4, generator=gen, dtype=torch.float64)
    truth = torch.randn(1, 2, 1, 4, 4, generator=gen, dtype=torch.float64)
    if nan_in == "samples":
        samples[0, 1, 1, 0, 2, 2] = NAN
    if nan_in == "truth":
        truth[0, 1, 0, 2, 2] = NAN
    return samples, truth


def _features(nan_in=None):
    gen = torch.Generator().manual_seed(0)
    real, fake = torch.randn(6, 3, generator=gen), torch.randn(5, 3, generator=gen)
    if nan_in:
        (real if nan_in == "real" else fake)[1, 1] = NAN
    return real, fake


def _complex_nifti(path, shape, descrip=None):
    data = (np.ones(shape) + 1j * np.ones(shape)).astype(np.complex64)
    img = nib.Nifti1Image(data, np.eye(4))
    if descrip:
        img.header["descrip"] = descrip
    nib.save(img, str(path))
    return path


CASES = [
    # --- Betti numbers: empty masks crashed gudhi (SIGSEGV), NaN masks were scored as foreground
    ("betti_empty_0x0", lambda p: betti_numbers(np.zeros((0, 0))), ValueError, r"mask must have at least one voxel"),
    ("betti_empty_0x5", lambda p: betti_numbers(np.zeros((0, 5))), ValueError, r"mask .*shape \(0, 5\)"),
    ("betti_empty_3d", lambda p: betti_numbers(torch.zeros(3, 0, 4)), ValueError, r"mask .*at least one voxel"),
    ("betti_all_nan", lambda p: betti_numbers(np.full((4, 4), NAN)), ValueError, r"mask must not contain NaN.*16 NaN"),
    ("betti_one_nan", lambda p: betti_numbers(_with_nan((5, 5), (2, 2))), ValueError, r"mask must not contain NaN"),
    ("persistent_empty", lambda p: persistent_betti_numbers(np.zeros((0, 5)), 0.5), ValueError,
     r"image must have at least one voxel"),
    ("persistent_nan", lambda p: persistent_betti_numbers(_with_nan((5, 5), (2, 2)), 0.5), ValueError,
     r"image must not contain NaN"),
    ("persistent_complex", lambda p: persistent_betti_numbers(np.ones((4, 4), complex), 0.5), TypeError,
     r"image must be real"),
    ("topology_error_metric_nan", lambda p: TopologyErrorMetric()(_with_nan((1, 2, 1, 5, 5), (0, 1, 0, 2, 2)),
                                                                   torch.zeros(1, 1, 5, 5)),
     ValueError, r"y_pred must not contain NaN"),
    # --- DetJac figures: a NaN displacement counted as unfolded (0.0), its minimum was NaN
    ("folding_nan", lambda p: folding_fraction(_ddf_nan()), ValueError, r"ddf must be finite, got 1 NaN or Inf"),
    ("folding_nan_sequence", lambda p: folding_fraction(_ddf_nan((1, 2, 2, 6, 6)), sequence=True), ValueError,
     r"ddf must be finite"),
    ("folding_inf", lambda p: folding_fraction(_with_nan((1, 2, 6, 6), (0, 0, 1, 1), float("inf"))), ValueError,
     r"ddf must be finite"),
    ("folding_overflow", lambda p: folding_fraction(torch.full((1, 2, 6, 6), 1e30).mul_(
        torch.arange(36.0).reshape(6, 6))), ValueError, r"determinant of ddf overflows torch.float32"),
    ("folding_nan_threshold", lambda p: folding_fraction(torch.zeros(1, 2, 6, 6), threshold=NAN), ValueError,
     r"threshold must be a number"),
    ("detjac_nan", lambda p: detjac(_ddf_nan()), ValueError, r"ddf must be finite"),
    ("detjac_min_nan", lambda p: detjac_min(_ddf_nan((1, 3, 4, 4, 4))), ValueError, r"ddf must be finite"),
    ("topology_metric_nan", lambda p: TopologyMetric("detjac_min")(_ddf_nan()), ValueError, r"ddf must be finite"),
    # --- band coverage: a NaN voxel counted as outside every band
    ("coverage_nan_samples", lambda p: band_coverage(*_samples("samples")), ValueError,
     r"samples must be finite, got 1 NaN or Inf"),
    ("coverage_nan_truth", lambda p: band_coverage(*_samples("truth")), ValueError, r"truth must be finite"),
    ("coverage_nan_mask", lambda p: band_coverage(*_samples(), mask=_with_nan((1, 1, 4, 4), (0, 0, 1, 1))),
     ValueError, r"mask must be finite"),
    ("coverage_no_pair", lambda p: band_coverage(torch.zeros(0, 2, 2, 1, 4, 4), torch.zeros(0, 2, 1, 4, 4)),
     ValueError, r"samples must hold at least one pair"),
    # --- SSIM: an empty batch failed in a reshape
    ("ssim_empty_batch", lambda p: ssim_per_frame(torch.zeros(0, 2, 1, 8, 8), torch.zeros(0, 2, 1, 8, 8),
                                                  torch.zeros(0, 1, 8, 8)), ValueError,
     r"at least one sequence \(N\).*\(0, 2, 1, 8, 8\)"),
    ("ssim_no_frame", lambda p: ssim_per_frame(torch.zeros(2, 0, 1, 8, 8), torch.zeros(2, 0, 1, 8, 8),
                                               torch.zeros(2, 1, 8, 8)), ValueError, r"frame \(T\+1\)"),
    # --- FID / KID / IS: NaN features failed inside scipy's sqrtm or gave NaN
    ("fid_nan_real", lambda p: fid(*_features("real"), method="monai"), ValueError,
     r"real_features must be finite, got 1 NaN"),
    ("fid_nan_fake", lambda p: fid(*_features("fake")), ValueError, r"fake_features must be finite"),
    ("kid_nan_fake", lambda p: kid(*_features("fake"), num_subsets=2), ValueError, r"fake_features must be finite"),
    ("is_nan_logits", lambda p: inception_score(_with_nan((4, 3), (1, 1)), num_splits=2), ValueError,
     r"logits must be finite"),
    # --- image I/O: shape confusions and complex values dropped without a word
    ("save_image_4_channels", lambda p: save_image(np.zeros((4, 8, 8)), p / "x.nii.gz"), ValueError,
     r"`image` must have one channel, got shape \(4, 8, 8\).*channel_first=False"),
    ("save_image_4_channels_tensor", lambda p: save_image(torch.zeros(4, 8, 8, 8), p / "x.nii.gz"), ValueError,
     r"`image` must have one channel.*C = 4"),
    ("save_image_volume_5d", lambda p: save_image(np.zeros((2, 4, 8, 8)), p / "x.nii.gz", channel_first=False),
     ValueError, r"`image` must be \(\*S\) with 2 or 3 spatial dims, got shape \(2, 4, 8, 8\)"),
    ("save_image_complex", lambda p: save_image(np.ones((1, 8, 8), complex), p / "x.nii.gz"), TypeError,
     r"`image` must be real, got complex dtype complex128"),
    ("save_field_complex", lambda p: save_field(torch.ones(2, 6, 6, dtype=torch.complex64), p / "f.nii.gz"),
     TypeError, r"`field` must be real, got complex"),
    ("load_image_complex", lambda p: load_image(_complex_nifti(p / "c.nii.gz", (6, 5))), ValueError,
     r"c\.nii\.gz' holds complex voxels"),
    ("load_image_complex_dtype", lambda p: load_image(p / "missing.nii.gz", dtype=torch.complex64), TypeError,
     r"`dtype` must be a real floating torch dtype"),
    ("load_field_complex", lambda p: load_field(_complex_nifti(p / "f.nii.gz", (6, 5, 1, 1, 2),
                                                               b"monai_igg field sdims=2")), ValueError,
     r"f\.nii\.gz' holds complex values"),
]

VALID = [
    ("betti_ring", lambda p: betti_numbers(_ring()), (1, 1)),
    ("betti_ring_tensor_face", lambda p: betti_numbers(torch.as_tensor(_ring()), connectivity="face"), (1, 1)),
    ("folding_identity", lambda p: folding_fraction(torch.zeros(2, 2, 6, 6)).tolist(), [[0.0], [0.0]]),
    ("detjac_min_identity", lambda p: detjac_min(torch.zeros(1, 3, 4, 4, 4)).tolist(), [[1.0]]),
    ("coverage_identical_samples", lambda p: band_coverage(torch.ones(1, 2, 2, 1, 4, 4), torch.ones(1, 2, 1, 4, 4),
                                                           ks=(1,))["coverage"], [1.0]),
    ("save_image_volume", lambda p: nib.load(save_image(np.zeros((4, 8, 8)), p / "v.nii.gz",
                                                        channel_first=False)).shape, (4, 8, 8)),
    ("save_image_one_channel", lambda p: nib.load(save_image(torch.zeros(1, 8, 8), p / "c.nii.gz")).shape, (8, 8)),
]


@pytest.mark.parametrize("call, error, pattern", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_raises(tmp_path, call, error, pattern):
    with pytest.raises(error) as info:
        call(tmp_path)
    assert re.search(pattern, str(info.value)), str(info.value)


@pytest.mark.parametrize("call, expected", [c[1:] for c in VALID], ids=[c[0] for c in VALID])
def test_valid_input_still_scores(tmp_path, call, expected):
    assert call(tmp_path) == expected
