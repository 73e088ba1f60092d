"""A simulated longitudinal brain cohort with known ground-truth geodesics, and the built-in demo pair.

**Subjects.** Subject ``i`` is the embedded MNI template (:func:`~monai_igg.data.template.load_template`)
deformed by a smooth random diffeomorphism: a random initial velocity
(:meth:`FluidMetric.random_velocity`, ``subject_displacement_mm`` at most) is shot along its EPDiff
geodesic and integrated, and the template, its ventricle / GM maps and brain mask are warped. A smooth
multiplicative gain field (``1 +- gain_std``, moving with the tissue) varies the intensities.

**Progression.** Each subject gets an age, a sex and a diagnosis (CN / MCI / AD), a baseline and 1-3
follow-ups. The follow-up at interval ``tau`` years is the baseline deformed along the geodesic shot
from ``v0 = tau * w``, with the subject's yearly progression velocity ``w = K m`` made of

- ventricle expansion: ``m_v = -grad(G_sigma * V)`` (V the subject's lateral-ventricle map): the
  momentum points out of the ventricles, so the ventricles grow;
- cortical atrophy: ``m_c = (G_sigma * GM) grad(G_sigma * M)`` (M the brain mask): inward at the
  cortex, so the brain surface recedes;
- a small random component (a random smooth velocity whose momentum lies in the head),

each turned into a velocity by ``K`` and scaled to a maximal speed in mm / year. The ventricle and cortex
rates grow with the diagnosis (``ventricle_rate_mm``, ``cortex_rate_mm``: CN < MCI < AD) and with age
(factor ``1 + age_effect * (age - 70)``). Because every follow-up of a subject uses the same direction
``w``, all follow-ups lie on one geodesic ray ``tau -> Exp(tau w)``: anatomy changes monotonically with
the interval. The default rates are exaggerated (a few times real atrophy rates) so that changes are
visible at 64^2.

**Images.** Observed scans get independent Rician noise (``noise_std``); the ground truth maps the
noise-free baseline exactly onto the noise-free follow-up: ``target_clean = warp(source_clean,
phi_inv_1)``.

**Files** (under ``out_dir``; paths in the datalist are relative to it):
``sub-XXX/ses-0.nii.gz`` (baseline), ``sub-XXX/ses-0_ventricles.nii.gz``, per follow-up ``k``:
``ses-k.nii.gz``, ``ses-k_ventricles.nii.gz`` (the warped ventricle map), ``ses-k_v0.nii.gz``
(``(D, *S)``), ``ses-k_velocity.nii.gz`` (geodesic ``(T+1, D, *S)``, optional), ``ses-k_detjac.nii.gz``
(``det D phi_1`` at baseline coordinates: > 1 where tissue expands), and ``datalist.json`` with the
metadata, the splits, the parameters, their hash and the size of every file (``file_sizes``).
Velocities are in voxels of the written grid, channel d along array axis d.

**Caching.** A folder is reused only when its datalist has the same parameter hash and every file of
its manifest is there with its size. Otherwise the cohort is generated into a fresh folder beside
``out_dir`` (``.<name>.partial-*``) and renamed onto it only when complete, so an interrupted or failed
run leaves the previous content untouched and a half-written cohort is never served. Concurrent
callers (e.g. distributed ranks) each stage their own copy; the first complete one is kept.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from monai.config import PathLike

from .datalist import (
    DEFAULT_DIAGNOSES,
    check_int,
    check_real,
    check_replaceable_folder,
    check_split_fractions,
    file_sizes,
    manifest_matches,
    split_subjects,
    staged_folder,
    write_datalist,
)
from .io import save_field, save_image
from .template import ASSETS_DIR, BOX_CENTRES, brain_box, load_template, ventricle_box

__all__ = [
    "DEFAULT_VENTRICLE_RATE_MM",
    "DEFAULT_CORTEX_RATE_MM",
    "smooth_periodic",
    "progression_directions",
    "progression_velocity",
    "ground_truth_response",
    "simulate_brain_cohort",
    "demo_pair",
]

GENERATOR_VERSION = "monai_igg.data.simulate/2"  # 2: writes the progression directions
DEFAULT_VENTRICLE_RATE_MM = {"CN": 0.4, "MCI": 0.8, "AD": 1.5}
DEFAULT_CORTEX_RATE_MM = {"CN": 0.2, "MCI": 0.4, "AD": 0.75}


def _geodesic():
    try:
        from monai_igg import geodesic
    except ImportError as e:  # pragma: no cover - the core is part of the package
        raise ImportError("monai_igg.geodesic is required for the brain simulation") from e
    return geodesic


def smooth_periodic(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Gaussian smoothing on the periodic torus (FFT), ``sigma`` in voxels.

    Args:
        x: ``(B, C, *S)``.
        sigma: standard deviation in voxels (0 returns ``x``).

    Returns:
        tensor like ``x``.
    """
    if sigma <= 0:
        return x
    dims = tuple(range(2, x.ndim))
    spatial = x.shape[2:]
    filt = torch.zeros((), dtype=torch.float64)
    for d, n in enumerate(spatial):
        k = (
            torch.fft.rfftfreq(n, dtype=torch.float64)
            if d == len(spatial) - 1
            else torch.fft.fftfreq(n, dtype=torch.float64)
        )
        shape = [1] * len(spatial)
        shape[d] = -1
        filt = filt + (k**2).reshape(shape)
    filt = torch.exp(-2.0 * math.pi**2 * sigma**2 * filt).to(x.device, x.dtype)
    return torch.fft.irfftn(torch.fft.rfftn(x, dim=dims) * filt, s=spatial, dim=dims)


def _unit(v: torch.Tensor) -> torch.Tensor:
    """Scale a velocity so that its largest speed is 1."""
    speed = v.square().sum(1, keepdim=True).sqrt().flatten(1).amax(1)
    return v / speed.clamp_min(1e-12).reshape(-1, *([1] * (v.ndim - 1)))


def progression_directions(
    ventricles: torch.Tensor, gm: torch.Tensor, mask: torch.Tensor, metric, sigma: float = 1.0
) -> dict[str, torch.Tensor]:
    """Unit-speed velocities of ventricle expansion and cortical atrophy (``v = K m``, max speed 1).

    Args:
        ventricles: ventricle map ``(B, 1, *S)``.
        gm: grey-matter map ``(B, 1, *S)``.
        mask: brain mask ``(B, 1, *S)``.
        metric: :class:`monai_igg.geodesic.FluidMetric`.
        sigma: Gaussian smoothing (voxels) of the maps before taking gradients.

    Returns:
        ``{"ventricles": (B, D, *S), "cortex": (B, D, *S)}`` velocities, and the matching momenta
        ``"m_ventricles"``, ``"m_cortex"`` (scaled consistently: ``v = K m``).
    """
    g = _geodesic()
    m_v = -g.spatial_gradient(smooth_periodic(ventricles, sigma))[:, 0]
    m_c = smooth_periodic(gm, sigma) * g.spatial_gradient(smooth_periodic(mask, sigma))[:, 0]
    out = {}
    for name, m in (("ventricles", m_v), ("cortex", m_c)):
        v = metric.velocity(m)
        speed = v.square().sum(1, keepdim=True).sqrt().flatten(1).amax(1).clamp_min(1e-12)
        scale = (1.0 / speed).reshape(-1, *([1] * (v.ndim - 1)))
        out[name] = v * scale
        out["m_" + name] = m * scale
    return out


def _params_hash(params: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()


def _assets_fingerprint(spatial_dims: int) -> str:
    prov = json.loads((ASSETS_DIR / "provenance.json").read_text())
    sel = {k: v for k, v in sorted(prov["outputs_sha256"].items()) if f"_{spatial_dims}d_" in k}
    return hashlib.sha256(json.dumps(sel, sort_keys=True).encode()).hexdigest()[:16]


MIN_SIZE = 8  # below this the template's ventricles and cortex vanish on the grid


def _normalise_size(size, spatial_dims):
    if isinstance(size, (int, np.integer)) and not isinstance(size, bool):
        size = (size,) * spatial_dims
    try:
        size = tuple(size)
    except TypeError:
        raise ValueError(f"`size` must be an int or {spatial_dims} ints >= {MIN_SIZE}, got {size!r}.") from None
    if len(size) != spatial_dims or not all(
        isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n >= MIN_SIZE for n in size
    ):
        raise ValueError(f"`size` must be an int or {spatial_dims} ints >= {MIN_SIZE}, got {size!r}.")
    return tuple(int(n) for n in size)


def _check_range(value: Any, name: str, minimum: float, strict: bool) -> tuple:
    """A ``(lo, hi)`` pair of finite numbers with ``minimum <= lo <= hi`` (``<`` when ``strict``)."""
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be a pair (lo, hi), got {value!r}.") from None
    lo = check_real(lo, f"{name}[0]", minimum, strict=strict)
    hi = check_real(hi, f"{name}[1]", minimum, strict=strict)
    if lo > hi:
        raise ValueError(f"`{name}` must be (lo, hi) with lo <= hi, got {tuple(value)}.")
    return lo, hi


# top-level names of a cohort folder: anything else in it belongs to someone else and is not replaced
_COHORT_NAME = re.compile(r"^(datalist\.json|LICENSE_MNI\.txt|sub-\d{3,})$")


def _cohort_owned(name: str) -> bool:
    return _COHORT_NAME.match(name) is not None


def _rician(x: torch.Tensor, std: float, gen: torch.Generator) -> torch.Tensor:
    if std <= 0:
        return x
    n1 = torch.randn(x.shape, generator=gen, dtype=x.dtype) * std
    n2 = torch.randn(x.shape, generator=gen, dtype=x.dtype) * std
    return torch.sqrt((x + n1) ** 2 + n2**2)


_COHORT_PATH_KEYS = (
    "source",
    "target",
    "v0",
    "velocity",
    "detjac",
    "source_ventricles",
    "target_ventricles",
    "progression",
)


def _existing_cohort(datalist: Path, phash: str) -> dict[str, Any] | None:
    """The cached cohort's datalist if it was made with the same parameters and its files are intact.

    The hash alone is not enough: the datalist must also carry the manifest (``file_sizes``) written with
    its files, and every file must still be there with its size, so that files of another run (a folder
    written by a version without atomic installs, or edited by hand) are never served under this hash.
    """
    if not datalist.is_file():
        return None
    try:
        doc = json.loads(datalist.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(doc, dict) or doc.get("params_hash") != phash:
        return None
    try:
        referenced = [
            e[k]
            for split in ("training", "validation", "test")
            for e in doc.get(split, [])
            for k in _COHORT_PATH_KEYS
            if k in e
        ]
    except (TypeError, KeyError):
        return None
    if not manifest_matches(datalist.parent, doc.get("file_sizes"), referenced):
        return None
    return doc


def simulate_brain_cohort(
    out_dir: PathLike,
    spatial_dims: int = 2,
    size: int | Sequence[int] = 64,
    num_subjects: int = 8,
    seed: int = 0,
    num_followups: Sequence[int] = (1, 3),
    interval_range: Sequence[float] = (0.5, 1.5),
    age_range: Sequence[float] = (60.0, 85.0),
    diagnosis_labels: Sequence[str] = DEFAULT_DIAGNOSES,
    diagnosis_probs: Sequence[float] | None = (0.4, 0.35, 0.25),
    ventricle_rate_mm: Mapping[str, float] | None = None,
    cortex_rate_mm: Mapping[str, float] | None = None,
    random_rate_mm: float = 0.15,
    random_in_brain: bool = True,
    age_effect: float = 0.02,
    subject_displacement_mm: float = 5.0,
    subject_smoothness: float = 1.5,
    gain_std: float = 0.05,
    noise_std: float = 0.01,
    momentum_sigma: float = 1.0,
    alpha: float = 3.0,
    gamma: float = 1.0,
    power: float = 3.0,
    num_steps: int = 10,
    method: str = "rk4",
    fractions: Sequence[float] = (0.8, 0.1, 0.1),
    save_velocities: bool = True,
    overwrite: bool = False,
    field_of_view_mm: float | Sequence[float] | None = None,
    box_centre: str = "ventricles",
) -> Path:
    """Simulate (or reuse) a longitudinal cohort with ground truth; see the module docstring.

    Args:
        out_dir: output folder.
        spatial_dims: 2 (axial slice) or 3 (volume).
        size: grid size, int or ``spatial_dims`` ints (64 / 128 in 2D, 32 / 64 in 3D).
        num_subjects: number of subjects.
        seed: random seed; the same seed and parameters give bit-identical files (on the same platform
            and thread count). Subject ``i`` depends only on ``(seed, i)``.
        num_followups: inclusive range of follow-ups per subject.
        interval_range: range (years) of the gap between consecutive sessions.
        age_range: baseline age range (years).
        diagnosis_labels: diagnosis vocabulary; rates must be given for every label.
        diagnosis_probs: sampling probabilities of the labels (None: uniform).
        ventricle_rate_mm: max ventricle-boundary speed (mm / year) per diagnosis
            (default :data:`DEFAULT_VENTRICLE_RATE_MM`).
        cortex_rate_mm: max cortical speed (mm / year) per diagnosis (default :data:`DEFAULT_CORTEX_RATE_MM`).
        random_rate_mm: max speed (mm / year) of the random progression component.
        random_in_brain: confine the random component's momentum to the head (its background part would
            move no tissue, so no method could recover it from the images).
        age_effect: relative rate increase per year of baseline age above 70.
        subject_displacement_mm: max initial speed of the inter-subject random warp (mm).
        subject_smoothness: ``smoothness`` of :meth:`FluidMetric.random_velocity` for subject warps.
        gain_std: amplitude of the smooth multiplicative intensity gain.
        noise_std: Rician noise level (image intensities are in [0, 1]).
        momentum_sigma: smoothing (voxels) of the maps before the momentum gradients.
        alpha, gamma, power: the :class:`FluidMetric` of the ground-truth geodesics.
        num_steps: geodesic time steps T (velocities are written at T + 1 times).
        method: EPDiff integrator of :func:`monai_igg.geodesic.shoot`.
        fractions: subject-level (training, validation, test) split, stratified by diagnosis.
        save_velocities: also write the full geodesic per follow-up (large in 3D).
        overwrite: regenerate even if ``out_dir`` holds a complete cohort with the same parameters.
        field_of_view_mm: simulate in a box of this extent (mm) centred on the ventricles (or on the brain, see
            ``box_centre``) instead of the whole 208 mm head (see :func:`~monai_igg.data.template.load_template`);
            the grid's voxels are then ``field_of_view_mm / size`` mm.
        box_centre: what the ``field_of_view_mm`` box is centred on: ``"ventricles"`` or ``"brain"`` (the
            whole brain with background around it; the box may be larger than the shipped 208 mm grid, which
            is padded with zeros; see :func:`~monai_igg.data.template.brain_box`). Recorded in the parameters
            (and their hash) only when it is not ``"ventricles"``.

    Returns:
        path of ``datalist.json``.

    Raises:
        ValueError: an invalid argument (checked before any work; the message names it), ``out_dir`` holds
            files the simulator did not write, or rates so large that a ground-truth deformation would fold
            (then ``out_dir`` is left as it was).
    """
    g = _geodesic()
    # every argument is checked before anything is computed or written: a bad split fraction or noise
    # level must not surface only after minutes of simulation
    if isinstance(spatial_dims, bool) or spatial_dims not in (2, 3):
        raise ValueError(f"`spatial_dims` must be 2 or 3, got {spatial_dims!r}.")
    size = _normalise_size(size, spatial_dims)
    check_int(num_subjects, "num_subjects", 1)
    check_int(seed, "seed", 0)
    try:
        f_lo, f_hi = (check_int(n, f"num_followups[{i}]", 1) for i, n in enumerate(num_followups))
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"`num_followups` must be (lo, hi) with 1 <= lo <= hi integers, got {num_followups!r} ({e})."
        ) from None
    if f_lo > f_hi:
        raise ValueError(f"`num_followups` must be (lo, hi) with 1 <= lo <= hi, got {tuple(num_followups)}.")
    i_lo, i_hi = _check_range(interval_range, "interval_range", 0.0, strict=True)
    _check_range(age_range, "age_range", 0.0, strict=False)
    labels = tuple(diagnosis_labels)
    if not labels or len(set(labels)) != len(labels) or not all(isinstance(d, str) and d for d in labels):
        raise ValueError(f"`diagnosis_labels` must be distinct non-empty strings, got {diagnosis_labels!r}.")
    vent_rate = dict(DEFAULT_VENTRICLE_RATE_MM if ventricle_rate_mm is None else ventricle_rate_mm)
    cort_rate = dict(DEFAULT_CORTEX_RATE_MM if cortex_rate_mm is None else cortex_rate_mm)
    for name, table in (("ventricle_rate_mm", vent_rate), ("cortex_rate_mm", cort_rate)):
        missing = [d for d in labels if d not in table]
        if missing:
            raise ValueError(f"`{name}` has no rate for diagnosis labels {missing}; labels are {list(labels)}.")
        for d in labels:
            check_real(table[d], f"{name}[{d!r}]", 0.0)
    probs = None
    if diagnosis_probs is not None:
        probs = [check_real(q, f"diagnosis_probs[{i}]", 0.0, 1.0) for i, q in enumerate(diagnosis_probs)]
        if len(probs) != len(labels) or not math.isclose(sum(probs), 1.0, abs_tol=1e-6):
            raise ValueError(f"`diagnosis_probs` must have {len(labels)} entries summing to 1, got {diagnosis_probs}.")
    check_real(random_rate_mm, "random_rate_mm", 0.0)
    check_real(age_effect, "age_effect")
    check_real(subject_displacement_mm, "subject_displacement_mm", 0.0, strict=True)
    check_real(subject_smoothness, "subject_smoothness", 0.0, strict=True)
    check_real(gain_std, "gain_std", 0.0)
    check_real(noise_std, "noise_std", 0.0)
    check_real(momentum_sigma, "momentum_sigma", 0.0)
    for name, value in (("alpha", alpha), ("gamma", gamma), ("power", power)):
        check_real(value, name, 0.0, strict=True)
    check_int(num_steps, "num_steps", 1)
    if method not in g.SHOOTING_METHODS:
        raise ValueError(f"`method` must be one of {g.SHOOTING_METHODS}, got {method!r}.")
    check_split_fractions(fractions)
    for name, flag in (
        ("random_in_brain", random_in_brain),
        ("save_velocities", save_velocities),
        ("overwrite", overwrite),
    ):
        if not isinstance(flag, (bool, np.bool_)):
            raise ValueError(f"`{name}` must be True or False, got {flag!r}.")

    params = {
        "generator": GENERATOR_VERSION,
        "assets": _assets_fingerprint(spatial_dims),
        "spatial_dims": spatial_dims,
        "size": list(size),
        "num_subjects": num_subjects,
        "seed": seed,
        "num_followups": [f_lo, f_hi],
        "interval_range": [float(x) for x in interval_range],
        "age_range": [float(x) for x in age_range],
        "diagnosis_labels": list(labels),
        "diagnosis_probs": probs,
        "ventricle_rate_mm": {d: float(vent_rate[d]) for d in labels},
        "cortex_rate_mm": {d: float(cort_rate[d]) for d in labels},
        "random_rate_mm": random_rate_mm,
        "random_in_brain": bool(random_in_brain),
        "age_effect": age_effect,
        "subject_displacement_mm": subject_displacement_mm,
        "subject_smoothness": subject_smoothness,
        "gain_std": gain_std,
        "noise_std": noise_std,
        "momentum_sigma": momentum_sigma,
        "metric": {"alpha": alpha, "gamma": gamma, "power": power},
        "num_steps": num_steps,
        "method": method,
        "fractions": [float(f) for f in fractions],
        "save_velocities": save_velocities,
    }
    if box_centre not in BOX_CENTRES:
        raise ValueError(f"`box_centre` must be one of {BOX_CENTRES}, got {box_centre!r}.")
    if box_centre != "ventricles" and field_of_view_mm is None:
        raise ValueError(f"`box_centre` {box_centre!r} needs `field_of_view_mm` (the extent of the box).")
    if field_of_view_mm is not None:
        # checked before any work; only present when set, so older cohorts keep their hash
        box = brain_box if box_centre == "brain" else ventricle_box
        params["field_of_view_mm"] = list(box(field_of_view_mm, spatial_dims)[1])
    if box_centre != "ventricles":
        params["box_centre"] = box_centre
    phash = _params_hash(params)
    out = Path(out_dir)
    datalist = out / "datalist.json"
    if not overwrite and _existing_cohort(datalist, phash) is not None:
        return datalist
    check_replaceable_folder(out, _cohort_owned)
    with staged_folder(out, _cohort_owned, reuse=lambda: _existing_cohort(datalist, phash) is not None) as stage:
        _write_cohort(stage, params, phash, g, size, labels, probs, vent_rate, cort_rate, (f_lo, f_hi), (i_lo, i_hi))
    return datalist


def _write_cohort(out: Path, params, phash, g, size, labels, probs, vent_rate, cort_rate, followups, interval_range):
    """Simulate the cohort of the validated ``params`` into the (staging) folder ``out``."""
    spatial_dims, num_subjects, seed = params["spatial_dims"], params["num_subjects"], params["seed"]
    age_range, fractions = params["age_range"], params["fractions"]
    random_rate_mm, random_in_brain = params["random_rate_mm"], params["random_in_brain"]
    age_effect, subject_displacement_mm = params["age_effect"], params["subject_displacement_mm"]
    subject_smoothness, gain_std, noise_std = params["subject_smoothness"], params["gain_std"], params["noise_std"]
    momentum_sigma, num_steps, method = params["momentum_sigma"], params["num_steps"], params["method"]
    alpha, gamma, power = (params["metric"][k] for k in ("alpha", "gamma", "power"))
    save_velocities = params["save_velocities"]
    f_lo, f_hi = followups
    datalist = out / "datalist.json"
    metric = g.FluidMetric(alpha=alpha, gamma=gamma, power=power)
    dtype = torch.float64  # simulate in double precision, write float32
    tpl = load_template(
        spatial_dims, size, keys=("image", "mask", "ventricles", "gm"), dtype=dtype,
        field_of_view_mm=params.get("field_of_view_mm"), box_centre=params.get("box_centre", "ventricles"),
    )
    affine = tpl["image"].affine.clone()
    voxel_mm = float(torch.linalg.norm(affine[:3, :3], dim=0)[:spatial_dims].mean())
    base = {k: v.as_tensor()[None] for k, v in tpl.items()}  # (1, 1, *S)
    entries = []
    rng_meta = np.random.default_rng(seed)
    subject_seeds = rng_meta.integers(0, 2**62, size=num_subjects)
    for i in range(num_subjects):
        rng = np.random.default_rng(int(subject_seeds[i]))
        gen = torch.Generator().manual_seed(int(subject_seeds[i]) % (2**63))
        sid = f"sub-{i:03d}"
        dx = str(rng.choice(labels, p=probs))
        age = float(np.round(rng.uniform(*age_range), 1))
        sex = str(rng.choice(["F", "M"]))
        n_fu = int(rng.integers(f_lo, f_hi + 1))
        gaps = rng.uniform(interval_range[0], interval_range[1], size=n_fu)
        intervals = np.round(np.cumsum(gaps), 2)

        # --- the subject's anatomy: a random geodesic warp of the template
        v_subj = metric.random_velocity(
            1,
            size,
            max_displacement=subject_displacement_mm / voxel_mm,
            smoothness=subject_smoothness,
            generator=gen,
            dtype=dtype,
        )
        _, phi_inv_subj = g.integrate(g.shoot(v_subj, metric, num_steps=num_steps, method=method))
        u_subj = phi_inv_subj[:, -1]
        anat = {k: g.warp(v, u_subj) for k, v in base.items()}
        anat["mask"] = (anat["mask"] > 0.5).to(dtype)
        gain_field = metric.random_velocity(1, size, 1.0, smoothness=2.0, generator=gen, dtype=dtype)[:, :1]
        src_clean = (anat["image"] * (1.0 + gain_std * gain_field)).clamp_min(0.0)

        # --- the subject's yearly progression velocity w (voxels / year)
        dirs = progression_directions(anat["ventricles"], anat["gm"], anat["mask"], metric, momentum_sigma)
        rand_dir = metric.random_velocity(1, size, 1.0, smoothness=2.0, generator=gen, dtype=dtype)
        if random_in_brain:
            # Tissue-free background carries no image information, so a velocity there cannot be recovered
            # from any scan pair; confine the random momentum to the (smoothed) head.
            head = smooth_periodic(anat["mask"], 2.0 * momentum_sigma)
            rand_dir = metric.velocity(head * metric.momentum(rand_dir))
        rand_dir = _unit(rand_dir)
        age_factor = max(0.0, 1.0 + age_effect * (age - 70.0))
        a_v = vent_rate[dx] * age_factor / voxel_mm
        a_c = cort_rate[dx] * age_factor / voxel_mm
        a_r = random_rate_mm / voxel_mm
        w = a_v * dirs["ventricles"] + a_c * dirs["cortex"] + a_r * rand_dir
        # the counterfactual API must rebuild exactly this velocity from the saved directions
        assert a_r == _random_speed(random_rate_mm, voxel_mm)

        folder = out / sid
        src_path = save_image(_rician(src_clean, noise_std, gen)[0], folder / "ses-0.nii.gz", affine)
        # the three unit directions, so that the true future is known for any interval / diagnosis / age
        prog_path = save_field(
            torch.cat([dirs["ventricles"], dirs["cortex"], rand_dir]),
            folder / "ses-0_progression.nii.gz",
            affine,
            geodesic=True,
        )
        src_vent_path = save_image(anat["ventricles"][0], folder / "ses-0_ventricles.nii.gz", affine)
        vent_mask = anat["ventricles"] > 0.5
        vol_src = float(anat["ventricles"].sum())
        for k, tau in enumerate(intervals, start=1):
            v0 = float(tau) * w
            vs = g.shoot(v0, metric, num_steps=num_steps, method=method)
            phi, phi_inv = g.integrate(vs)
            tgt_clean = g.warp(src_clean, phi_inv[:, -1])
            tgt_vent = g.warp(anat["ventricles"], phi_inv[:, -1])
            detjac = g.jacobian_determinant(phi[:, -1])
            if float(detjac.min()) <= 0.0:
                # never write a folded "ground truth": the rates are too large for this grid / metric
                raise ValueError(
                    f"{sid} (diagnosis {dx}, interval {tau} years): the ground-truth deformation folds "
                    f"(min DetJac {float(detjac.min()):.3f}); lower `ventricle_rate_mm` / `cortex_rate_mm` / "
                    f"`interval_range`, or raise `alpha`."
                )
            name = f"ses-{k}"
            entry = {
                "source": str(src_path),
                "target": str(save_image(_rician(tgt_clean, noise_std, gen)[0], folder / f"{name}.nii.gz", affine)),
                "subject": sid,
                "session_source": "ses-0",
                "session_target": name,
                "age": age,
                "sex": sex,
                "diagnosis": dx,
                "interval_years": float(tau),
                "v0": str(save_field(v0[0], folder / f"{name}_v0.nii.gz", affine, geodesic=False)),
                "detjac": str(save_image(detjac[0], folder / f"{name}_detjac.nii.gz", affine)),
                "source_ventricles": str(src_vent_path),
                "progression": str(prog_path),
                "target_ventricles": str(save_image(tgt_vent[0], folder / f"{name}_ventricles.nii.gz", affine)),
                "ventricle_volume_source": round(vol_src * voxel_mm**spatial_dims, 4),
                "ventricle_volume_target": round(float(tgt_vent.sum()) * voxel_mm**spatial_dims, 4),
                "detjac_min": round(float(detjac.min()), 6),
                "detjac_mean_ventricles": round(float(detjac[vent_mask].mean()), 6) if bool(vent_mask.any()) else 1.0,
                "energy": round(float(metric.energy(v0)[0]), 6),
            }
            if save_velocities:
                entry["velocity"] = str(save_field(vs[0], folder / f"{name}_velocity.nii.gz", affine, geodesic=True))
            entries.append(entry)

    splits = split_subjects(entries, fractions=fractions, seed=seed, stratify_key="diagnosis")
    (out / "LICENSE_MNI.txt").write_text((ASSETS_DIR / "LICENSE_MNI.txt").read_text())
    sizes = file_sizes(out)  # written last with the datalist: see _existing_cohort
    write_datalist(
        datalist,
        splits["training"],
        splits["validation"],
        splits["test"],
        metadata={
            "name": "monai-igg simulated longitudinal brain cohort",
            "description": (
                "random geodesic warps of the MNI ICBM152 2009a template (see LICENSE_MNI.txt) with "
                "ventricle / cortex progression along known EPDiff geodesics"
            ),
            "task": "brain",
            "spatial_dims": spatial_dims,
            "diagnosis_labels": list(labels),
            "voxel_mm": voxel_mm,
            "ventricle_volume_unit": "mm^2" if spatial_dims == 2 else "mm^3",
            "params": params,
            "params_hash": phash,
            "file_sizes": sizes,
        },
    )


def _random_speed(random_rate_mm: float, voxel_mm: float) -> float:
    return random_rate_mm / voxel_mm


def progression_velocity(
    directions: torch.Tensor,
    params: Mapping[str, Any],
    voxel_mm: float,
    diagnosis: str,
    age: float,
    interval_years: float,
) -> torch.Tensor:
    """The simulator's ground-truth initial velocity ``v0 = tau * w`` for any diagnosis, age and interval.

    A simulated subject's progression is fixed by three unit-speed directions (saved per subject as
    ``ses-0_progression.nii.gz``, datalist key ``"progression"``) and the cohort's rates, so its true
    future can be computed for a counterfactual instruction (another interval or diagnosis), which is
    the ground truth of a dose-response curve.

    Args:
        directions: ``(3, D, *S)`` (ventricle, cortex, random directions) or ``(B, 3, D, *S)``.
        params: the cohort's ``params`` (datalist metadata) with ``ventricle_rate_mm``, ``cortex_rate_mm``,
            ``random_rate_mm`` and ``age_effect``.
        voxel_mm: the grid's voxel size (datalist metadata ``voxel_mm``).
        diagnosis: a label of ``params["ventricle_rate_mm"]``.
        age: baseline age in years.
        interval_years: the interval ``tau``.

    Returns:
        ``v0`` ``(B, D, *S)`` in voxels (B = 1 for unbatched ``directions``).

    Raises:
        ValueError: unknown diagnosis, negative interval or a ``directions`` tensor of the wrong layout.
    """
    unbatched = directions.ndim >= 4 and directions.shape[0] == 3 and directions.ndim == directions.shape[1] + 2
    d = directions[None] if unbatched else directions
    if d.ndim < 5 or d.shape[1] != 3 or d.ndim != d.shape[2] + 3:
        raise ValueError(f"`directions` must be (3, D, *S) or (B, 3, D, *S), got shape {tuple(directions.shape)}.")
    rates_v, rates_c = params["ventricle_rate_mm"], params["cortex_rate_mm"]
    if diagnosis not in rates_v:
        raise ValueError(f"unknown diagnosis {diagnosis!r}; the cohort's labels are {list(rates_v)}.")
    if interval_years < 0:
        raise ValueError(f"`interval_years` must be >= 0, got {interval_years}.")
    age_factor = max(0.0, 1.0 + float(params["age_effect"]) * (float(age) - 70.0))
    a_v = float(rates_v[diagnosis]) * age_factor / voxel_mm
    a_c = float(rates_c[diagnosis]) * age_factor / voxel_mm
    a_r = _random_speed(float(params["random_rate_mm"]), voxel_mm)
    w = a_v * d[:, 0] + a_c * d[:, 1] + a_r * d[:, 2]
    return float(interval_years) * w


def ground_truth_response(
    directions: torch.Tensor,
    region: torch.Tensor,
    params: Mapping[str, Any],
    voxel_mm: float,
    diagnosis: str,
    age: float,
    interval_years: float,
) -> float:
    """True relative volume of ``region`` after ``interval_years``: ``sum(R * det D phi_1) / sum(R)``.

    The geodesic is shot with the cohort's own metric, number of steps and integrator (``params``), from
    :func:`progression_velocity`; this is the quantity the IGG evaluation reports for samples.

    Args:
        directions: ``(3, D, *S)`` progression directions of one subject.
        region: ``(1, *S)`` region weights (e.g. the baseline ventricle map).
        params, voxel_mm, diagnosis, age, interval_years: see :func:`progression_velocity`.

    Returns:
        the weighted mean Jacobian determinant of ``phi_1`` over ``region`` (1.0: no change).

    Raises:
        ValueError: an empty region, or see :func:`progression_velocity`.
    """
    g = _geodesic()
    weights = region.to(torch.float64)
    if float(weights.sum()) <= 0:
        raise ValueError("`region` is empty: the response of an empty region is undefined.")
    v0 = progression_velocity(directions.to(torch.float64), params, voxel_mm, diagnosis, age, interval_years)
    m = params["metric"]
    metric = g.FluidMetric(alpha=m["alpha"], gamma=m["gamma"], power=m["power"])
    phi, _ = g.integrate(g.shoot(v0, metric, num_steps=int(params["num_steps"]), method=params["method"]))
    detjac = g.jacobian_determinant(phi[:, -1])[0]
    return float((detjac * weights).sum() / weights.sum())


def demo_pair(
    spatial_dims: int = 2,
    size: int | Sequence[int] = 64,
    seed: int = 0,
    max_displacement: float = 3.0,
    ventricle_weight: float = 0.6,
    cortex_weight: float = 0.25,
    random_weight: float = 0.15,
    alpha: float = 3.0,
    gamma: float = 1.0,
    power: float = 3.0,
    num_steps: int = 10,
    method: str = "rk4",
) -> dict[str, Any]:
    """The built-in demo pair: the template and the template deformed along a known geodesic.

    The initial velocity mixes ventricle expansion, cortical atrophy and a random smooth field
    (weights as given; each unit field has max speed 1) and is scaled to ``max_displacement`` voxels.

    Args:
        spatial_dims: 2 or 3.
        size: grid size.
        seed: seed of the random component.
        max_displacement: max speed of ``v0`` (voxels).
        ventricle_weight, cortex_weight, random_weight: mixture weights of the unit fields.
        alpha, gamma, power: the :class:`FluidMetric`.
        num_steps, method: geodesic shooting.

    Returns:
        dict (unbatched, channel-first; add ``[None]`` for the geodesic core):
        ``"source"`` ``(1, *S)`` MetaTensor (template), ``"target"`` ``(1, *S)`` MetaTensor,
        ``"mask"``, ``"ventricles"`` ``(1, *S)``, ``"v0"`` ``(D, *S)``, ``"velocities"`` and ``"phi_inv"``
        ``(T+1, D, *S)``, ``"detjac"`` ``(1, *S)`` of ``phi_1``, and ``"metric"`` (its config dict).
    """
    g = _geodesic()
    size = _normalise_size(size, spatial_dims)
    metric = g.FluidMetric(alpha=alpha, gamma=gamma, power=power)
    tpl = load_template(spatial_dims, size, keys=("image", "mask", "ventricles", "gm"))
    x = {k: v.as_tensor()[None] for k, v in tpl.items()}
    gen = torch.Generator().manual_seed(int(seed))
    dirs = progression_directions(x["ventricles"], x["gm"], x["mask"], metric)
    rand_dir = _unit(metric.random_velocity(1, size, 1.0, smoothness=2.0, generator=gen))
    v0 = _unit(ventricle_weight * dirs["ventricles"] + cortex_weight * dirs["cortex"] + random_weight * rand_dir)
    v0 = max_displacement * v0
    vs = g.shoot(v0, metric, num_steps=num_steps, method=method)
    phi, phi_inv = g.integrate(vs)
    from monai.data import MetaTensor

    target = MetaTensor(g.warp(x["image"], phi_inv[:, -1])[0], meta=dict(tpl["image"].meta))
    return {
        "source": tpl["image"],
        "target": target,
        "mask": tpl["mask"],
        "ventricles": tpl["ventricles"],
        "v0": v0[0],
        "velocities": vs[0],
        "phi_inv": phi_inv[0],
        "detjac": g.jacobian_determinant(phi[:, -1])[0],
        "metric": metric.config(),
    }
