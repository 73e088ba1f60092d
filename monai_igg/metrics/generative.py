"""Distribution metrics of generated images and sequences: FID, KID, IS and a Fréchet sequence distance.

All distances take feature vectors (e.g. the InceptionV3 pool features of
:class:`~monai_igg.metrics.inception.InceptionFeatureExtractor`); :func:`generation_metrics` runs the
extractor on image sequences and returns every figure as a plain float.

- :func:`fid`: Fréchet distance between Gaussians fitted to two feature sets. MONAI's ``FIDMetric`` computes it
  with a dense matrix square root of ``Σ_real Σ_fake``; that takes about 20 s per call for 2048-d features on
  one CPU core and is inaccurate when the covariances are singular, which they are whenever a set has fewer
  samples than feature dimensions (always true at the few hundred frames evaluated here). In that regime the
  same quantity is computed exactly from the centred data: with ``Σ_r = AᵀA`` and ``Σ_f = BᵀB``,
  ``tr (Σ_r Σ_f)^½`` is the sum of the singular values of ``A Bᵀ`` (an ``N_r × N_f`` matrix), because the
  non-zero eigenvalues of ``AᵀA BᵀB`` are those of ``(A Bᵀ)(A Bᵀ)ᵀ``.
- :func:`kid`: the unbiased MMD² with the polynomial kernel ``k(x, y) = (xᵀy / d + 1)³`` (Bińkowski et al.,
  ICLR 2018) over random subsets, mean and std. MONAI's ``MMDMetric`` is the unbiased MMD² of the *linear*
  kernel only (``y_mapping`` maps each sample separately, and the cubic kernel's feature map has
  ~1.4e9 dimensions for 2048-d inputs), so it cannot give KID.
- :func:`inception_score`: ``exp E_x KL(p(y|x) || p(y))`` over splits (Salimans et al., 2016).
- :func:`sequence_frechet_distance`: an offline sequence metric, **not FVD**: each sequence of per-frame
  features ``f_0 … f_T`` becomes one vector ``[f_0, …, f_T, f_1 − f_0, …, f_T − f_{T−1}]`` and the Fréchet
  distance of these vectors is reported. Reordering frames leaves a pooled per-frame FID unchanged but changes
  this distance. The standard FVD (I3D features) is :class:`~monai_igg.metrics.fvd.FVD`.
"""

from __future__ import annotations

import math
import warnings

import torch
from monai.metrics import FIDMetric

__all__ = [
    "fid",
    "kid",
    "inception_score",
    "sequence_frechet_distance",
    "sequence_vectors",
    "sequence_features",
    "generation_metrics",
    "central_slices",
]


def _check_features(x: torch.Tensor, name: str, min_samples: int = 2) -> torch.Tensor:
    if not isinstance(x, torch.Tensor) or x.ndim != 2:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must have shape (N, F), got {shape}.")
    if x.shape[0] < min_samples:
        raise ValueError(f"{name} needs at least {min_samples} samples, got shape {tuple(x.shape)}.")
    if x.is_complex():
        raise TypeError(f"{name} must be real, got dtype {x.dtype}.")
    # a NaN or Inf feature makes every mean and covariance non-finite: the matrix square root then fails deep
    # in scipy, and KID / IS would come out as NaN; name the input instead
    if x.is_floating_point() and not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(
            f"{name} must be finite, got {bad} NaN or Inf values of {x.numel()}, shape {tuple(x.shape)}."
        )
    return x


def _check_pair(real: torch.Tensor, fake: torch.Tensor, min_samples: int = 2) -> None:
    _check_features(real, "real_features", min_samples)
    _check_features(fake, "fake_features", min_samples)
    if real.shape[1] != fake.shape[1]:
        raise ValueError(
            f"real_features and fake_features must have the same feature size, got {tuple(real.shape)} and "
            f"{tuple(fake.shape)}."
        )


def _low_rank_frechet(real: torch.Tensor, fake: torch.Tensor) -> torch.Tensor:
    """Exact Fréchet distance from the centred data (cost O(N² F)); see the module docstring."""
    real, fake = real.double(), fake.double().to(real.device)
    a = (real - real.mean(0)) / math.sqrt(real.shape[0] - 1)
    b = (fake - fake.mean(0)) / math.sqrt(fake.shape[0] - 1)
    diff = real.mean(0) - fake.mean(0)
    tr_sqrt = torch.linalg.svdvals(a @ b.T).sum()
    return diff.dot(diff) + a.square().sum() + b.square().sum() - 2.0 * tr_sqrt


def fid(real_features: torch.Tensor, fake_features: torch.Tensor, method: str = "auto") -> torch.Tensor:
    """Fréchet distance between Gaussians fitted to two feature sets (FID on Inception pool features).

    Args:
        real_features: ``(N_r, F)``, ``N_r >= 2``.
        fake_features: ``(N_f, F)``, ``N_f >= 2``.
        method: ``"monai"`` (MONAI ``FIDMetric``, dense matrix square root), ``"low_rank"`` (exact, from the
            centred data; fast when ``min(N_r, N_f) <= F``) or ``"auto"`` (``"monai"`` when both sets have more
            samples than features, else ``"low_rank"``).

    Returns:
        0-dim float64 tensor; ``0`` for identical sets (up to round-off).

    Raises:
        ValueError: malformed inputs, fewer than 2 samples, NaN or Inf features, different feature sizes,
            unknown ``method``.
        TypeError: complex features.
    """
    _check_pair(real_features, fake_features)
    if method not in ("auto", "monai", "low_rank"):
        raise ValueError(f"method must be 'auto', 'monai' or 'low_rank', got {method!r}.")
    if method == "auto":
        method = "monai" if min(real_features.shape[0], fake_features.shape[0]) > real_features.shape[1] else "low_rank"
    if method == "monai":
        return FIDMetric()(fake_features.double(), real_features.double().to(fake_features.device))
    return _low_rank_frechet(real_features, fake_features)


def _polynomial_mmd2(x: torch.Tensor, y: torch.Tensor, degree: int, coef0: float) -> torch.Tensor:
    """Unbiased MMD² with ``k(a, b) = (aᵀb / d + coef0) ** degree``."""
    d = x.shape[1]
    m, n = x.shape[0], y.shape[0]
    k_xx = (x @ x.T / d + coef0) ** degree
    k_yy = (y @ y.T / d + coef0) ** degree
    k_xy = (x @ y.T / d + coef0) ** degree
    # the diagonal terms k(x_i, x_i) bias the estimate: the unbiased statistic leaves them out
    sum_xx = k_xx.sum() - k_xx.diagonal().sum()
    sum_yy = k_yy.sum() - k_yy.diagonal().sum()
    return sum_xx / (m * (m - 1)) + sum_yy / (n * (n - 1)) - 2.0 * k_xy.mean()


def kid(
    real_features: torch.Tensor,
    fake_features: torch.Tensor,
    num_subsets: int = 100,
    subset_size: int = 1000,
    degree: int = 3,
    coef0: float = 1.0,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Kernel Inception Distance: unbiased polynomial-kernel MMD² over random subsets.

    Each of ``num_subsets`` rounds draws ``subset_size`` samples without replacement from each set (capped at
    the smaller set's size) and computes the unbiased MMD²; the mean is an unbiased estimate (it can be
    slightly negative when the sets match).

    Args:
        real_features: ``(N_r, F)``, ``N_r >= 2``.
        fake_features: ``(N_f, F)``, ``N_f >= 2``.
        num_subsets: rounds of subsampling.
        subset_size: samples per set and round (capped at ``min(N_r, N_f)``).
        degree: polynomial degree of the kernel (3 for KID).
        coef0: constant of the kernel (1 for KID).
        seed: seed of the subset draws (a private generator; the global RNG is untouched).

    Returns:
        ``(mean, std)`` over the subsets, 0-dim float64 tensors (std is 0 for one subset).

    Raises:
        ValueError: malformed inputs, NaN or Inf features, or non-positive ``num_subsets`` / ``subset_size`` /
            ``degree``.
        TypeError: complex features.
    """
    _check_pair(real_features, fake_features)
    for name, value in (("num_subsets", num_subsets), ("subset_size", subset_size), ("degree", degree)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}.")
    if subset_size < 2:
        raise ValueError(f"subset_size must be at least 2, got {subset_size}.")
    real = real_features.double()
    fake = fake_features.double().to(real.device)
    size = min(subset_size, real.shape[0], fake.shape[0])
    gen = torch.Generator().manual_seed(seed)
    values = []
    for _ in range(num_subsets):
        ir = torch.randperm(real.shape[0], generator=gen)[:size].to(real.device)
        jf = torch.randperm(fake.shape[0], generator=gen)[:size].to(real.device)
        values.append(_polynomial_mmd2(real[ir], fake[jf], degree, coef0))
    values = torch.stack(values)
    std = values.std() if num_subsets > 1 else torch.zeros((), dtype=values.dtype, device=values.device)
    return values.mean(), std


def inception_score(logits: torch.Tensor, num_splits: int = 10) -> tuple[torch.Tensor, torch.Tensor]:
    """Inception Score ``exp E_x KL(p(y|x) || p(y))``, mean and (population) std over ``num_splits`` splits.

    Args:
        logits: ``(N, num_classes)`` classifier logits of generated images, ``N >= num_splits``.
        num_splits: consecutive splits of the samples (10 in the original protocol).

    Returns:
        ``(mean, std)``, 0-dim float64 tensors; ``1`` when every image gets the same class posterior, up to
        ``num_classes`` for confident, evenly spread classes.

    Raises:
        ValueError: malformed ``logits``, NaN or Inf logits, or ``num_splits`` not in ``[1, N]``.
        TypeError: complex ``logits``.
    """
    _check_features(logits, "logits", min_samples=1)
    if not isinstance(num_splits, int) or not 1 <= num_splits <= logits.shape[0]:
        raise ValueError(f"num_splits must be an int in [1, N={logits.shape[0]}], got {num_splits!r}.")
    log_p = torch.log_softmax(logits.double(), dim=1)
    scores = []
    for part in torch.tensor_split(log_p, num_splits):
        log_py = torch.logsumexp(part, dim=0) - math.log(part.shape[0])  # log of the split's marginal p(y)
        kl = (part.exp() * (part - log_py)).sum(1).mean()
        scores.append(kl.exp())
    scores = torch.stack(scores)
    return scores.mean(), scores.std(unbiased=False)


def _check_sequence_features(x: torch.Tensor, name: str) -> None:
    if not isinstance(x, torch.Tensor) or x.ndim != 3 or x.shape[1] < 2:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must have shape (N, T+1, F) with T+1 >= 2 frames, got {shape}.")


def sequence_vectors(features: torch.Tensor) -> torch.Tensor:
    """One vector per sequence: per-frame features and their temporal differences, concatenated.

    Args:
        features: ``(N, T+1, F)``.

    Returns:
        ``(N, (2T+1) F)``: ``[f_0, …, f_T, f_1 − f_0, …, f_T − f_{T−1}]``.

    Raises:
        ValueError: malformed ``features``.
    """
    _check_sequence_features(features, "features")
    return torch.cat([features.flatten(1), features.diff(dim=1).flatten(1)], dim=1)


def sequence_frechet_distance(real_features: torch.Tensor, fake_features: torch.Tensor) -> torch.Tensor:
    """Fréchet distance of per-frame features concatenated with their temporal differences (not FVD).

    Gaussians are fitted to :func:`sequence_vectors` of each set (one vector per sequence) and compared with
    :func:`fid`. It sees the order and the motion of the frames, which a per-frame or pooled FID does not;
    like FVD it needs many sequences for a stable estimate (values are comparable only at equal counts).

    Args:
        real_features: ``(N_r, T+1, F)`` per-frame features of real sequences, ``N_r >= 2``.
        fake_features: ``(N_f, T+1, F)``, same ``T+1`` and ``F``.

    Returns:
        0-dim float64 tensor.

    Raises:
        ValueError: malformed inputs, mismatched ``T+1`` / ``F``, or NaN or Inf features.
    """
    _check_sequence_features(real_features, "real_features")
    _check_sequence_features(fake_features, "fake_features")
    if real_features.shape[1:] != fake_features.shape[1:]:
        raise ValueError(
            "real_features and fake_features must agree in (T+1, F), got "
            f"{tuple(real_features.shape)} and {tuple(fake_features.shape)}."
        )
    return fid(sequence_vectors(real_features), sequence_vectors(fake_features))


def central_slices(volumes: torch.Tensor, slice_axis: int = -1, num_slices: int = 1) -> torch.Tensor:
    """The ``num_slices`` central slices of 3D frames as 2D frames of extra sequences.

    Args:
        volumes: ``(N, T+1, C, X, Y, Z)``.
        slice_axis: spatial axis across which to slice (``-1``: the last, Z, the axial axis of RAS-like volumes).
        num_slices: consecutive slices around the centre.

    Returns:
        ``(N * num_slices, T+1, C, *S2)`` with the sliced axis removed (slices of one sequence are adjacent).

    Raises:
        ValueError: malformed ``volumes``, bad ``slice_axis`` or ``num_slices``.
    """
    if not isinstance(volumes, torch.Tensor) or volumes.ndim != 6:
        shape = tuple(volumes.shape) if isinstance(volumes, torch.Tensor) else type(volumes).__name__
        raise ValueError(f"volumes must have shape (N, T+1, C, X, Y, Z), got {shape}.")
    if slice_axis not in (-3, -2, -1, 0, 1, 2):
        raise ValueError(f"slice_axis must be a spatial axis in [-3, 2], got {slice_axis!r}.")
    axis = 3 + slice_axis % 3
    size = volumes.shape[axis]
    if not isinstance(num_slices, int) or not 1 <= num_slices <= size:
        raise ValueError(f"num_slices must be an int in [1, {size}], got {num_slices!r}.")
    start = (size - num_slices) // 2
    picked = volumes.narrow(axis, start, num_slices).movedim(axis, 1)  # (N, k, T+1, C, *S2)
    return picked.reshape(-1, *picked.shape[2:])


def _check_sequences(x: torch.Tensor, name: str) -> None:
    if not isinstance(x, torch.Tensor) or x.ndim not in (5, 6):
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must have shape (N, T+1, C, *S) with 2 or 3 spatial dims, got {shape}.")


def sequence_features(
    sequences: torch.Tensor,
    extractor: torch.nn.Module,
    data_range: float = 1.0,
    slice_axis: int = -1,
    num_slices: int = 1,
) -> dict[str, torch.Tensor | None]:
    """Per-frame features of image sequences (3D frames: their central slices, see :func:`central_slices`).

    Args:
        sequences: ``(N, T+1, C, *S)``, 2 or 3 spatial dims, intensities in ``[0, data_range]``.
        extractor: e.g. :class:`~monai_igg.metrics.inception.InceptionFeatureExtractor`; called as
            ``extractor(images, data_range)`` on ``(M, C, H, W)`` and returning ``{"pool", "logits"}``.
        data_range: intensity of white.
        slice_axis: for 3D frames, see :func:`central_slices`.
        num_slices: for 3D frames, see :func:`central_slices`.

    Returns:
        ``{"pool": (N', T+1, F), "logits": (N', T+1, K) or None}``, ``N' = N`` (2D) or ``N * num_slices`` (3D).

    Raises:
        ValueError: malformed ``sequences``.
    """
    _check_sequences(sequences, "sequences")
    if sequences.ndim == 6:
        sequences = central_slices(sequences, slice_axis, num_slices)
    n, t = sequences.shape[:2]
    out = extractor(sequences.reshape(n * t, *sequences.shape[2:]), data_range)
    logits = out.get("logits")
    return {
        "pool": out["pool"].reshape(n, t, -1),
        "logits": logits.reshape(n, t, -1) if logits is not None else None,
    }


def generation_metrics(
    real: torch.Tensor,
    fake: torch.Tensor,
    extractor: torch.nn.Module,
    data_range: float = 1.0,
    num_subsets: int = 100,
    subset_size: int = 1000,
    num_splits: int = 10,
    slice_axis: int = -1,
    num_slices: int = 1,
    seed: int = 0,
    real_features: dict[str, torch.Tensor | None] | None = None,
) -> dict[str, float | list[float]]:
    """FID (pooled and per frame), KID, IS and the Fréchet sequence distance of generated sequences.

    Frames are 2D images; 3D frames are scored on their central slice(s) across ``slice_axis`` (each slice an
    extra sequence). Pooled metrics treat all frames of all sequences as one image set.

    Args:
        real: ``(N_r, T+1, C, *S)``, ``N_r >= 2``, C in {1, 3}, intensities in ``[0, data_range]``.
        fake: ``(N_f, T+1, C, *S)``, same ``T+1``, ``C`` and number of spatial dims (sizes may differ: frames
            are resized to 299²).
        extractor: see :func:`sequence_features`.
        data_range: intensity of white.
        num_subsets: KID rounds (see :func:`kid`).
        subset_size: KID subset size, capped at half the smaller number of frames (at least 2) so that the
            subsets differ and ``kid_std`` measures their spread (subsets as large as the sets would all coincide).
        num_splits: IS splits (capped at the number of fake frames).
        slice_axis: 3D only, see :func:`central_slices`.
        num_slices: 3D only, see :func:`central_slices`.
        seed: seed of the KID subsets.
        real_features: the :func:`sequence_features` of ``real``, when already computed (e.g. to score several
            generators against the same real set); ``real`` is then only checked against ``fake``.

    Returns:
        plain floats: ``fid``, ``fid_per_frame`` (list of ``T+1``), ``kid_mean``, ``kid_std``, ``is_mean``,
        ``is_std`` (NaN when the extractor gives no logits), ``sequence_frechet``, and the counts
        ``num_real`` / ``num_fake`` (sequences scored).

    Raises:
        ValueError: malformed or mismatched inputs.
    """
    _check_sequences(real, "real")
    _check_sequences(fake, "fake")
    if real.ndim != fake.ndim or real.shape[1:3] != fake.shape[1:3]:
        raise ValueError(
            f"real and fake must agree in (T+1, C) and spatial dims, got {tuple(real.shape)} and {tuple(fake.shape)}."
        )
    if real_features is None:
        real_features = sequence_features(real, extractor, data_range, slice_axis, num_slices)
    fr = real_features
    ff = sequence_features(fake, extractor, data_range, slice_axis, num_slices)
    real_pool, fake_pool = fr["pool"], ff["pool"]
    if real_pool.shape[0] < 2 or fake_pool.shape[0] < 2:
        raise ValueError(
            f"real and fake need at least 2 sequences each, got {tuple(real.shape)} and {tuple(fake.shape)}."
        )
    n_frames = min(real_pool.shape[0] * real_pool.shape[1], fake_pool.shape[0] * fake_pool.shape[1])
    kid_mean, kid_std = kid(
        real_pool.flatten(0, 1),
        fake_pool.flatten(0, 1),
        num_subsets=num_subsets,
        subset_size=max(2, min(subset_size, n_frames // 2)),
        seed=seed,
    )
    if ff["logits"] is not None:
        logits = ff["logits"].flatten(0, 1)
        is_mean, is_std = (float(v) for v in inception_score(logits, min(num_splits, logits.shape[0])))
    else:
        warnings.warn("the feature extractor gives no logits (no classifier head): IS is NaN.", stacklevel=2)
        is_mean = is_std = float("nan")
    return {
        "fid": float(fid(real_pool.flatten(0, 1), fake_pool.flatten(0, 1))),
        "fid_per_frame": [float(fid(real_pool[:, k], fake_pool[:, k])) for k in range(real_pool.shape[1])],
        "kid_mean": float(kid_mean),
        "kid_std": float(kid_std),
        "is_mean": is_mean,
        "is_std": is_std,
        "sequence_frechet": float(sequence_frechet_distance(real_pool, fake_pool)),
        "num_real": int(real_pool.shape[0]),
        "num_fake": int(fake_pool.shape[0]),
    }
