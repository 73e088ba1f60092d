"""A scanner-space T1 made from the embedded MNI template: oblique, anisotropic, with a head around the brain.

No real head T1 with its skull can be redistributed with monai-igg, and none ships in a package registry
wheel that the project can depend on. :func:`scanner_space_t1` therefore writes the embedded MNI ICBM152
2009a T1 (:mod:`monai_igg.data.template`, skull-stripped, 2 mm) as a scanner would hand it over:

- on a grid of its own: ``spacing`` mm (default 1 x 1 x 1.2), axes in ``orientation`` (default ``"LPI"``),
  rotated by ``rotation_deg`` about the head's centre and shifted, so that nothing lines up with MNI space;
- with a head around the brain (``skull``): a CSF rim, a dark skull and a bright scalp at fixed distances
  from the brain mask, and a neck below, so that skull stripping and the affine fit have something to do;
- with a smooth multiplicative bias field, Rician noise and int16 storage with a scale factor.

It is the input of the ``generate`` walk-through and of the tests of the native-space path. Because the scan
is the template under a known affine, the affine that the preprocessing should find is known
(:func:`scanner_space_t1` returns it), and so is the brain mask on the scan's grid.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import nibabel as nib
import numpy as np

from .template import template_file

__all__ = ["scanner_space_t1", "rotation_matrix"]


def rotation_matrix(degrees: Sequence[float]) -> np.ndarray:
    """``R = Rz Ry Rx`` for rotations of ``degrees = (x, y, z)`` about the RAS axes.

    Returns:
        ``(3, 3)`` float64 rotation matrix.
    """
    ax, ay, az = (np.deg2rad(float(d)) for d in degrees)
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _orientation_matrix(orientation: str) -> np.ndarray:
    """``(3, 3)`` signed permutation whose column d is the RAS direction of array axis d (e.g. ``"LPI"``)."""
    codes = {"R": (0, 1), "L": (0, -1), "A": (1, 1), "P": (1, -1), "S": (2, 1), "I": (2, -1)}
    orientation = orientation.upper()
    if len(orientation) != 3 or any(c not in codes for c in orientation) or len({codes[c][0] for c in orientation}) < 3:
        raise ValueError(f"`orientation` must be three axis codes naming R/L, A/P, S/I once each, got {orientation!r}.")
    out = np.zeros((3, 3))
    for d, c in enumerate(orientation):
        axis, sign = codes[c]
        out[axis, d] = sign
    return out


def _head_layers(brain: np.ndarray, t1: np.ndarray, voxel_mm: float) -> np.ndarray:
    """Intensities of a T1 head on the template grid: brain, CSF rim, skull, scalp, neck."""
    from scipy import ndimage as ndi

    outside_mm = ndi.distance_transform_edt(~brain) * voxel_mm
    head = np.where(brain, t1, 0.0)
    head = np.where(~brain & (outside_mm <= 3.0), 0.08, head)  # CSF and meninges
    head = np.where((outside_mm > 3.0) & (outside_mm <= 8.0), 0.18, head)  # skull (dark on T1)
    head = np.where((outside_mm > 8.0) & (outside_mm <= 13.0), 0.85, head)  # scalp fat (bright)
    # the neck: a cylinder of soft tissue below the brain, centred under it
    idx = np.argwhere(brain)
    cx, cy = idx[:, 0].mean(), idx[:, 1].mean()
    zmin = idx[:, 2].min()
    x, y, z = np.meshgrid(*(np.arange(n) for n in brain.shape), indexing="ij")
    neck = (((x - cx) ** 2 + ((y - cy - 5.0 / voxel_mm) * 1.2) ** 2) * voxel_mm**2 <= 45.0**2) & (z < zmin + 4)
    head = np.where(neck & (head == 0), 0.45, head)
    return head.astype(np.float32)


def scanner_space_t1(
    path: str | Path | None = None,
    spacing: Sequence[float] = (1.0, 1.0, 1.2),
    orientation: str = "LPI",
    rotation_deg: Sequence[float] = (8.0, -6.0, 12.0),
    shift_mm: Sequence[float] = (6.0, -9.0, 14.0),
    skull: bool = True,
    bias: float = 0.25,
    noise_std: float = 0.01,
    intensity_scale: float = 1000.0,
    margin_mm: float = 4.0,
    seed: int = 0,
) -> tuple[nib.Nifti1Image, dict]:
    """Write the embedded MNI T1 as a scanner-space T1 (own grid, orientation, obliquity, head, bias, noise).

    Args:
        path: where to write the NIfTI (``.nii`` / ``.nii.gz``); None returns it without writing.
        spacing: voxel size (mm) along the three array axes.
        orientation: axis codes of the array axes (e.g. ``"LPI"``, ``"RAS"``, ``"ASL"``).
        rotation_deg: rotation of the scanner grid about the head centre, degrees about x, y, z.
        shift_mm: the head centre's offset from the scanner's isocentre.
        skull: put a CSF rim, skull, scalp and neck around the brain (False: the skull-stripped brain).
        bias: amplitude of the smooth multiplicative bias field (0: none).
        noise_std: Rician noise, relative to the brightest tissue.
        intensity_scale: the stored intensities are ``intensity_scale x`` the [0, 1] template's.
        margin_mm: background beyond the head on every face of the field of view.
        seed: seed of the noise.

    Returns:
        ``(image, truth)``: the ``nibabel.Nifti1Image`` and a dict with ``world_to_mni`` (``(4, 4)``, scanner
        RAS mm -> MNI mm), ``brain_mask`` (the brain on the scan's grid, bool array) and ``affine``.

    Raises:
        ValueError: a bad ``spacing`` or ``orientation``.
    """
    from scipy import ndimage as ndi

    spacing = tuple(float(s) for s in spacing)
    if len(spacing) != 3 or not all(np.isfinite(s) and s > 0 for s in spacing):
        raise ValueError(f"`spacing` must be three numbers > 0 (mm), got {spacing!r}.")
    t1_img = nib.load(str(template_file("image", 3)))
    mask_img = nib.load(str(template_file("mask", 3)))
    t1 = np.asarray(t1_img.get_fdata(), dtype=np.float32)
    brain = np.asarray(mask_img.get_fdata()) > 0.5
    tpl_aff = t1_img.affine
    voxel_mm = float(np.linalg.norm(tpl_aff[:3, 0]))
    head = _head_layers(brain, t1, voxel_mm) if skull else np.where(brain, t1, 0.0).astype(np.float32)

    # the head's extent in MNI mm, and its centre
    occupied = np.argwhere(head > 0)
    corners = tpl_aff[:3, :3] @ np.stack([occupied.min(0), occupied.max(0)]).T + tpl_aff[:3, 3:4]
    centre = corners.mean(1)
    # scanner world -> MNI: a rotation about the head centre and a shift; grid axes along `orientation`
    rot = rotation_matrix(rotation_deg)
    world_to_mni = np.eye(4)
    world_to_mni[:3, :3] = rot.T
    world_to_mni[:3, 3] = centre - rot.T @ (centre + np.asarray(shift_mm, dtype=np.float64))
    mni_to_world = np.linalg.inv(world_to_mni)
    # the field of view: the rotated head's bounding box in scanner coordinates, plus a margin
    box = np.array(np.meshgrid(*[[lo, hi] for lo, hi in zip(corners[:, 0], corners[:, 1])], indexing="ij"))
    box_world = mni_to_world[:3, :3] @ box.reshape(3, -1) + mni_to_world[:3, 3:4]
    lo = box_world.min(1) - margin_mm
    hi = box_world.max(1) + margin_mm
    axes = _orientation_matrix(orientation)  # column d: RAS direction of array axis d
    extent = np.abs(axes.T @ (hi - lo))
    shape = tuple(int(np.ceil(e / s)) + 1 for e, s in zip(extent, spacing))
    affine = np.eye(4)
    affine[:3, :3] = axes * np.asarray(spacing)
    # the first voxel sits at the corner of the box that each axis starts from
    start = np.where(axes.sum(1) > 0, lo, hi)
    affine[:3, 3] = start
    # sample the template grid at every scan voxel
    grid = np.stack(np.meshgrid(*(np.arange(n, dtype=np.float64) for n in shape), indexing="ij")).reshape(3, -1)
    vox_to_tpl = np.linalg.inv(tpl_aff) @ world_to_mni @ affine
    tpl_idx = vox_to_tpl[:3, :3] @ grid + vox_to_tpl[:3, 3:4]
    img = ndi.map_coordinates(head, tpl_idx, order=1, mode="constant", cval=0.0).reshape(shape)
    mask = ndi.map_coordinates(brain.astype(np.float32), tpl_idx, order=1, mode="constant").reshape(shape) > 0.5
    if bias:
        # a smooth field over the scanner's frame: a tilt and a bump, as a receive coil would give
        w = affine[:3, :3] @ grid + affine[:3, 3:4] - (lo + hi)[:, None] / 2
        w = w / np.maximum(np.abs(w).max(1, keepdims=True), 1e-6)
        field = np.exp(bias * (0.6 * w[0] - 0.4 * w[1] + 0.5 * w[2] - 0.5 * (w**2).sum(0) / 3)).reshape(shape)
        img = img * field
    if noise_std:
        rng = np.random.default_rng(seed)
        real = img + rng.normal(0.0, noise_std, shape)
        imag = rng.normal(0.0, noise_std, shape)
        img = np.sqrt(real**2 + imag**2)
    stored = np.clip(np.round(img * intensity_scale), 0, 32767).astype(np.int16)
    nii = nib.Nifti1Image(stored, affine)
    nii.header.set_xyzt_units("mm", "sec")
    nii.set_qform(affine, code=1)  # scanner anatomical
    nii.set_sform(affine, code=1)
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        nib.save(nii, str(path))
    return nii, {"world_to_mni": world_to_mni, "brain_mask": mask, "affine": affine}
