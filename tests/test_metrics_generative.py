"""FID / KID / IS / sequence distance / FVD / SSIM: identities, monotonicity and unbiasedness.

The InceptionV3 TorchScript runs on CPU: one extractor and one feature batch serve the whole module, and the
tests that run it are marked slow (about 70 images at 299², a quarter of a second each on one core).
"""

from __future__ import annotations

import math

import pytest
import torch
from monai.metrics import MMDMetric

from monai_igg.metrics import (
    FVD,
    INCEPTION_INPUT_RANGE,
    InceptionFeatureExtractor,
    central_slices,
    default_inception_path,
    fid,
    generation_metrics,
    inception_score,
    kid,
    sequence_features,
    sequence_frechet_distance,
    sequence_vectors,
    ssim_per_frame,
)

NOISE_LEVELS = (0.0, 0.03, 0.1, 0.3)


def _phantoms(n: int, size: int = 32, seed: int = 0) -> torch.Tensor:
    """``(n, 1, size, size)`` smooth images in [0, 1]: a disk and three random Gaussian blobs each."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
    out = []
    for _ in range(n):
        img = 0.4 * (xx.square() + yy.square() < 0.6**2).float()
        for _ in range(3):
            cy, cx = torch.rand(2, generator=g) * 1.2 - 0.6
            w = 0.1 + 0.3 * torch.rand((), generator=g)
            img = img + 0.5 * torch.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * w**2))
        out.append(img / img.max())
    return torch.stack(out)[:, None]


@pytest.fixture(scope="module")
def extractor():
    # the `metrics` extra (part of `all`, which the set-up installs) ships the TorchScript: a missing file is a failure
    assert default_inception_path().is_file(), f"{default_inception_path()} is missing: pip install -e '.[metrics]'"
    return InceptionFeatureExtractor(batch_size=32)


@pytest.fixture(scope="module")
def noise_features(extractor):
    """Pool features of 12 phantoms at each noise level: ``{sigma: (12, 2048)}``."""
    clean = _phantoms(12)
    g = torch.Generator().manual_seed(1)
    batches = [(clean + s * torch.randn(clean.shape, generator=g)).clamp(0, 1) for s in NOISE_LEVELS]
    pool = extractor(torch.cat(batches))["pool"]
    return dict(zip(NOISE_LEVELS, pool.split(clean.shape[0])))


@pytest.mark.slow  # InceptionV3 on CPU
def test_extractor_preprocessing(extractor):
    img = _phantoms(2)
    x = extractor.preprocess(img)
    assert x.shape == (2, 3, 299, 299)
    lo, hi = INCEPTION_INPUT_RANGE
    assert x.min() >= lo and x.max() <= hi and x.max() > 0.9  # white maps to the top of the TF range
    torch.testing.assert_close(x[:, 0], x[:, 2])  # grey repeated into 3 channels
    out = extractor(img)
    assert out["pool"].shape == (2, 2048) and out["logits"] is None and not extractor.has_logits
    # a 3-channel copy and a [0, 255] copy of the same images give the same features
    torch.testing.assert_close(extractor(img.expand(-1, 3, -1, -1))["pool"], out["pool"])
    torch.testing.assert_close(extractor(img * 255, data_range=255.0)["pool"], out["pool"])
    # chunking does not change the result
    extractor.batch_size = 1
    try:
        torch.testing.assert_close(extractor(img)["pool"], out["pool"], atol=1e-4, rtol=1e-4)
    finally:
        extractor.batch_size = 32
    with pytest.raises(ValueError, match="C in"):
        extractor(torch.zeros(2, 2, 8, 8))


@pytest.mark.slow  # InceptionV3 on CPU
def test_extractor_with_classifier_gives_logits(extractor):
    head = torch.nn.Linear(2048, 10)
    with_head = InceptionFeatureExtractor(extractor.model_path, classifier=head)
    out = with_head(_phantoms(2))
    assert out["logits"].shape == (2, 10)
    torch.testing.assert_close(out["logits"], head(out["pool"]))


def test_missing_files_are_named(tmp_path):
    missing = tmp_path / "no_inception.pt"
    with pytest.raises(FileNotFoundError, match="no_inception.pt"):
        InceptionFeatureExtractor(model_path=missing)
    with pytest.raises(FileNotFoundError, match="no_i3d.pt"):
        FVD(i3d_path=tmp_path / "no_i3d.pt")


@pytest.mark.slow  # InceptionV3 on CPU
def test_fid_of_a_set_with_itself_is_zero_and_grows_with_noise(noise_features):
    clean = noise_features[0.0]
    assert abs(fid(clean, clean).item()) < 1e-6 * clean.square().sum(1).mean().item()
    curve = [fid(clean, noise_features[s]).item() for s in NOISE_LEVELS]
    assert curve[1] > 0
    assert all(a < b for a, b in zip(curve, curve[1:])), curve


def test_fid_methods_agree_and_match_monai():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(80, 24, generator=g)
    b = 1.3 * torch.randn(60, 24, generator=g) + 0.2
    # both sets larger than the feature size: auto uses MONAI's FIDMetric; the low-rank form is exact too
    torch.testing.assert_close(fid(a, b, method="low_rank"), fid(a, b, method="monai"), rtol=1e-6, atol=1e-8)
    # fewer samples than features: covariances are singular, the low-rank form is still exact and symmetric
    small_a, small_b = a[:10], b[:12]
    assert fid(small_a, small_a).abs() < 1e-10
    torch.testing.assert_close(fid(small_a, small_b), fid(small_b, small_a))
    with pytest.raises(ValueError, match="feature size"):
        fid(a, b[:, :3])
    with pytest.raises(ValueError, match="at least 2"):
        fid(a[:1], b)


def test_kid_is_unbiased_and_sees_a_shift():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1200, 32, generator=g)
    halves_mean, halves_std = kid(x[:600], x[600:], num_subsets=50, subset_size=300)
    assert abs(halves_mean.item()) < 3 * halves_std.item()
    shifted_mean, shifted_std = kid(x[:600], x[600:] + 0.5, num_subsets=50, subset_size=300)
    assert shifted_mean.item() > 10 * shifted_std.item() > 0
    assert shifted_mean.item() > 20 * abs(halves_mean.item())
    # degree 1, coef0 0 is the linear kernel / d: on all samples it equals MONAI's unbiased MMD
    y = x[:50] + 0.3
    lin, _ = kid(x[:50], y, num_subsets=1, subset_size=50, degree=1, coef0=0.0)
    torch.testing.assert_close(lin, MMDMetric()(x[:50].double(), y.double()) / 32)


@pytest.mark.slow  # InceptionV3 on CPU
def test_kid_on_inception_features(noise_features):
    clean, noisy = noise_features[0.0], noise_features[0.3]
    mean_self, _ = kid(clean, clean, num_subsets=20, subset_size=6)
    mean_noisy, std_noisy = kid(clean, noisy, num_subsets=20, subset_size=6)
    # subsets of one set share samples, which biases kid(x, x) downwards; a noisy copy is clearly farther
    assert mean_noisy > 3 * std_noisy and mean_noisy > mean_self + 3 * std_noisy


def test_inception_score():
    same = torch.randn(1, 7).expand(20, 7)
    mean, std = inception_score(same, num_splits=4)
    assert mean.item() == pytest.approx(1.0, abs=1e-9) and std.item() == pytest.approx(0.0, abs=1e-9)
    # confident predictions spread evenly over 5 classes: IS -> 5
    confident = 50.0 * torch.eye(5).repeat(4, 1)
    assert inception_score(confident, num_splits=2)[0].item() == pytest.approx(5.0, rel=1e-6)
    with pytest.raises(ValueError, match="num_splits"):
        inception_score(confident, num_splits=21)


def test_sequence_distance_sees_the_temporal_order():
    g = torch.Generator().manual_seed(0)
    n, t, f = 40, 4, 6
    drift = torch.randn(n, 1, f, generator=g)
    feats = torch.randn(n, 1, f, generator=g) + drift * torch.arange(t).view(1, t, 1) + 0.1 * torch.randn(n, t, f)
    assert sequence_vectors(feats).shape == (n, (2 * t - 1) * f)
    assert abs(sequence_frechet_distance(feats, feats).item()) < 1e-8
    # reverse every sequence: the pooled frames are the same set (pooled FID 0), the motion is not
    reversed_ = feats.flip(1)
    assert abs(fid(feats.flatten(0, 1), reversed_.flatten(0, 1)).item()) < 1e-8
    assert sequence_frechet_distance(feats, reversed_).item() > 1.0
    with pytest.raises(ValueError, match="T\\+1"):
        sequence_frechet_distance(feats, feats[:, :3])


class _TinyI3D(torch.nn.Module):
    """A randomly initialised stand-in with the I3D interface: (N, 3, T, H, W) -> (N, F)."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv3d(3, 8, kernel_size=3, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.conv(x)).mean(dim=(2, 3, 4))


def test_fvd_with_a_torchscript_file(tmp_path):
    path = tmp_path / "i3d.pt"
    torch.manual_seed(0)
    torch.jit.script(_TinyI3D()).save(str(path))
    fvd = FVD(i3d_path=path, size=32, num_frames=8)
    g = torch.Generator().manual_seed(0)
    real = torch.rand(12, 5, 1, 16, 16, generator=g)
    assert fvd.preprocess(real).shape == (12, 3, 8, 32, 32)
    assert abs(fvd(real, real).item()) < 1e-8
    assert fvd(real, (real + 0.5 * torch.rand(real.shape, generator=g)).clamp(0, 1)).item() > 0


@pytest.mark.slow  # InceptionV3 on CPU
def test_generation_metrics_end_to_end(extractor):
    frames = _phantoms(6, seed=3).reshape(3, 2, 1, 32, 32)  # 3 sequences of 2 frames
    fake = (frames + 0.2 * torch.randn(frames.shape, generator=torch.Generator().manual_seed(0))).clamp(0, 1)
    with pytest.warns(UserWarning, match="no logits"):
        out = generation_metrics(frames, fake, extractor, num_subsets=5, subset_size=6)
    assert set(out) >= {"fid", "fid_per_frame", "kid_mean", "kid_std", "is_mean", "is_std", "sequence_frechet"}
    assert len(out["fid_per_frame"]) == 2 and all(isinstance(v, float) for v in out["fid_per_frame"])
    assert out["fid"] > 0 and out["sequence_frechet"] > 0 and math.isnan(out["is_mean"])
    assert (out["num_real"], out["num_fake"]) == (3, 3)
    with pytest.raises(ValueError, match="agree"):
        generation_metrics(frames, fake[:, :1], extractor)


class _MeanFeatures(torch.nn.Module):
    """A cheap extractor: 4×4 average-pooled intensities as features, softmax-able logits."""

    def forward(self, images, data_range=1.0):
        pool = torch.nn.functional.adaptive_avg_pool2d(images.mean(1, keepdim=True), 4).flatten(1)
        return {"pool": pool, "logits": pool[:, :5]}


def test_generation_metrics_on_3d_central_slices():
    g = torch.Generator().manual_seed(0)
    vols = torch.rand(4, 2, 1, 8, 8, 6, generator=g)
    sliced = central_slices(vols, slice_axis=-1, num_slices=2)
    assert sliced.shape == (8, 2, 1, 8, 8)
    torch.testing.assert_close(sliced[0], vols[0, ..., 2])
    torch.testing.assert_close(sliced[1], vols[0, ..., 3])
    out = generation_metrics(vols, vols, _MeanFeatures(), num_slices=2, num_subsets=3, subset_size=8, num_splits=2)
    assert abs(out["fid"]) < 1e-8 and abs(out["sequence_frechet"]) < 1e-8 and out["num_real"] == 8
    assert out["is_mean"] >= 1.0
    # precomputed real features give the same figures
    fake = vols.flip(1)
    direct = generation_metrics(vols, fake, _MeanFeatures(), num_slices=2, num_subsets=3, subset_size=8, num_splits=2)
    cached = generation_metrics(
        vols,
        fake,
        _MeanFeatures(),
        num_slices=2,
        num_subsets=3,
        subset_size=8,
        num_splits=2,
        real_features=sequence_features(vols, _MeanFeatures(), num_slices=2),
    )
    assert direct == cached and direct["sequence_frechet"] > 0
    with pytest.raises(ValueError, match="num_slices"):
        central_slices(vols, num_slices=7)


def test_ssim_per_frame_against_the_template_baseline():
    g = torch.Generator().manual_seed(0)
    template = _phantoms(2)
    # truth: the template drifting to the right, one pixel per frame
    truth = torch.stack([template.roll(k, dims=-1) for k in range(4)], dim=1)
    out = ssim_per_frame(truth, truth, template, data_range=1.0, win_size=7)
    assert out["ssim_mean"] == pytest.approx([1.0] * 4, abs=1e-5) and out["ssim"] == pytest.approx(1.0, abs=1e-5)
    base = out["template_ssim_mean"]
    assert base[0] == pytest.approx(1.0, abs=1e-5) and all(a > b for a, b in zip(base, base[1:]))
    noisy = (truth + 0.1 * torch.randn(truth.shape, generator=g)).clamp(0, 1)
    assert ssim_per_frame(noisy, truth, template)["ssim"] < 1.0
    vol = torch.rand(2, 2, 1, 8, 8, 8, generator=g)
    assert ssim_per_frame(vol, vol, vol[:, 0], win_size=3)["ssim"] == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(ValueError, match="template must have shape"):
        ssim_per_frame(truth, truth, template[:1])
    with pytest.raises(ValueError, match="win_size"):
        ssim_per_frame(truth, truth, template, win_size=33)
