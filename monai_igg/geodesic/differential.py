"""Periodic finite differences: gradients, divergence, Jacobians and their determinants.

Central differences with wrap-around (``torch.roll``) — the torus of :class:`FluidMetric`, so
the discrete operator, the derivatives and the interpolation share one boundary model.
"""

from __future__ import annotations

import torch

from ._checks import check_vector_field

__all__ = ["spatial_gradient", "divergence", "jacobian_matrix", "jacobian_determinant"]


def _central_difference(x: torch.Tensor, axis: int) -> torch.Tensor:
    return 0.5 * _wrapped_difference(x, axis)


def _wrapped_difference(x: torch.Tensor, axis: int) -> torch.Tensor:
    """``x[i + 1] - x[i - 1]`` along ``axis`` with wrap-around: twice the central difference.

    Without autograd the difference is written straight into one output (the interior and the two
    wrapped slabs), instead of materialising two rolled copies: the EPDiff step is memory bound,
    and this halves its traffic. Under autograd (``out=`` does not record), the rolled form; both
    give bit-identical values.
    """
    n = x.shape[axis]
    if n < 3 or (x.requires_grad and torch.is_grad_enabled()):
        return torch.roll(x, shifts=-1, dims=axis) - torch.roll(x, shifts=1, dims=axis)
    out = torch.empty_like(x)
    torch.sub(x.narrow(axis, 2, n - 2), x.narrow(axis, 0, n - 2), out=out.narrow(axis, 1, n - 2))
    torch.sub(x.narrow(axis, 1, 1), x.narrow(axis, n - 1, 1), out=out.narrow(axis, 0, 1))
    torch.sub(x.narrow(axis, 0, 1), x.narrow(axis, n - 2, 1), out=out.narrow(axis, n - 1, 1))
    return out


def spatial_gradient(x: torch.Tensor) -> torch.Tensor:
    """Periodic central-difference gradient of every channel.

    Args:
        x: tensor ``(B, C, *S)`` with 2 or 3 spatial dims.

    Returns:
        tensor ``(B, C, D, *S)``; ``[:, c, d]`` is ``d x_c / d axis_d`` (voxel units).

    Raises:
        ValueError: if ``x`` does not have 2 or 3 spatial dims.
    """
    if not isinstance(x, torch.Tensor) or x.ndim not in (4, 5):
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"`x` must have shape (B, C, *S) with 2 or 3 spatial dims, got {shape}.")
    return torch.stack([_central_difference(x, 2 + d) for d in range(x.ndim - 2)], dim=2)


def divergence(v: torch.Tensor) -> torch.Tensor:
    """Periodic central-difference divergence of a vector field.

    Args:
        v: field ``(B, D, *S)``.

    Returns:
        tensor ``(B, 1, *S)``.
    """
    dims = check_vector_field(v, "v", finite=False)
    return sum(_central_difference(v[:, d], 1 + d) for d in range(dims)).unsqueeze(1)


def jacobian_matrix(ddf: torch.Tensor) -> torch.Tensor:
    """Jacobian ``I + Du`` of the map ``x -> x + u(x)``.

    Args:
        ddf: displacement ``u``, ``(B, D, *S)`` in voxels.

    Returns:
        tensor ``(B, D, D, *S)``, entry ``[i, j] = delta_ij + d u_i / d x_j``.
    """
    dims = check_vector_field(ddf, "ddf", finite=False)
    jac = spatial_gradient(ddf)
    eye = torch.eye(dims, dtype=ddf.dtype, device=ddf.device).reshape(1, dims, dims, *([1] * dims))
    return jac + eye


def jacobian_determinant(ddf: torch.Tensor) -> torch.Tensor:
    """Jacobian determinant ``det(I + Du)`` of a displacement field (periodic central differences).

    Values <= 0 mark folding; ``log`` of it is the local log volume change.

    Like the other operators here, NaN / Inf in ``ddf`` propagate to the result unchecked: it also runs
    inside the geodesic solvers, where a check per call would cost a pass over the field. Figures computed
    from it, such as :func:`monai_igg.metrics.folding_fraction`, refuse a non-finite result, since
    ``NaN <= 0`` is False.

    Args:
        ddf: displacement ``(B, D, *S)`` in voxels, MONAI ``Warp`` convention.

    Returns:
        tensor ``(B, 1, *S)``; non-finite where ``ddf`` is non-finite nearby.

    Raises:
        ValueError: if ``ddf`` is not a ``(B, D, *S)`` field with ``D == len(S)`` in {2, 3}.
    """
    dims = check_vector_field(ddf, "ddf", finite=False)
    j = jacobian_matrix(ddf)
    if dims == 2:
        det = j[:, 0, 0] * j[:, 1, 1] - j[:, 0, 1] * j[:, 1, 0]
    else:
        det = (
            j[:, 0, 0] * (j[:, 1, 1] * j[:, 2, 2] - j[:, 1, 2] * j[:, 2, 1])
            - j[:, 0, 1] * (j[:, 1, 0] * j[:, 2, 2] - j[:, 1, 2] * j[:, 2, 0])
            + j[:, 0, 2] * (j[:, 1, 0] * j[:, 2, 1] - j[:, 1, 1] * j[:, 2, 0])
        )
    return det.unsqueeze(1)
