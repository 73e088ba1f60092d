"""numba kernels of :mod:`monai_igg.geodesic._coadjoint_cpu` (imported on first use: numba takes a while to load).

Module-level functions, so that numba's on-disk cache (``cache=True``) serves later processes without a compile.
"""

from numba import njit, prange

__all__ = ["KERNELS"]


@njit(inline="always")
def point2(v, m, out, b, y, yp, ym, x, xp, xm):
    v0, v1 = v[b, 0, y, x], v[b, 1, y, x]
    m0, m1 = m[b, 0, y, x], m[b, 1, y, x]
    # aDJ = d_D v_J, cDJ = d_D m_J (doubled central differences), D the spatial axis
    a00, a01 = v[b, 0, yp, x] - v[b, 0, ym, x], v[b, 1, yp, x] - v[b, 1, ym, x]
    c00, c01 = m[b, 0, yp, x] - m[b, 0, ym, x], m[b, 1, yp, x] - m[b, 1, ym, x]
    a10, a11 = v[b, 0, y, xp] - v[b, 0, y, xm], v[b, 1, y, xp] - v[b, 1, y, xm]
    c10, c11 = m[b, 0, y, xp] - m[b, 0, y, xm], m[b, 1, y, xp] - m[b, 1, y, xm]
    div = a00 + a11
    # [(Dm) v]_i + [(Dv)^T m]_i + m_i div v
    out[b, 0, y, x] = (c00 * v0 + c10 * v1) + (a00 * m0 + a01 * m1) + m0 * div
    out[b, 1, y, x] = (c01 * v0 + c11 * v1) + (a10 * m0 + a11 * m1) + m1 * div


@njit(inline="always")
def rows2(v, m, out):
    nb, _, h, w = v.shape
    for row in prange(nb * h):
        b, y = row // h, row % h
        yp = y + 1 if y + 1 < h else 0
        ym = y - 1 if y > 0 else h - 1
        # the wrapped first and last columns apart, so that the interior loop has unit-stride neighbours
        point2(v, m, out, b, y, yp, ym, 0, 1 % w, w - 1)
        for x in range(1, w - 1):
            point2(v, m, out, b, y, yp, ym, x, x + 1, x - 1)
        if w > 1:
            point2(v, m, out, b, y, yp, ym, w - 1, 0, w - 2)


@njit(inline="always")
def point3(v, m, out, b, z, zp, zm, y, yp, ym, x, xp, xm):
    v0, v1, v2 = v[b, 0, z, y, x], v[b, 1, z, y, x], v[b, 2, z, y, x]
    m0, m1, m2 = m[b, 0, z, y, x], m[b, 1, z, y, x], m[b, 2, z, y, x]
    a00 = v[b, 0, zp, y, x] - v[b, 0, zm, y, x]
    a01 = v[b, 1, zp, y, x] - v[b, 1, zm, y, x]
    a02 = v[b, 2, zp, y, x] - v[b, 2, zm, y, x]
    c00 = m[b, 0, zp, y, x] - m[b, 0, zm, y, x]
    c01 = m[b, 1, zp, y, x] - m[b, 1, zm, y, x]
    c02 = m[b, 2, zp, y, x] - m[b, 2, zm, y, x]
    a10 = v[b, 0, z, yp, x] - v[b, 0, z, ym, x]
    a11 = v[b, 1, z, yp, x] - v[b, 1, z, ym, x]
    a12 = v[b, 2, z, yp, x] - v[b, 2, z, ym, x]
    c10 = m[b, 0, z, yp, x] - m[b, 0, z, ym, x]
    c11 = m[b, 1, z, yp, x] - m[b, 1, z, ym, x]
    c12 = m[b, 2, z, yp, x] - m[b, 2, z, ym, x]
    a20 = v[b, 0, z, y, xp] - v[b, 0, z, y, xm]
    a21 = v[b, 1, z, y, xp] - v[b, 1, z, y, xm]
    a22 = v[b, 2, z, y, xp] - v[b, 2, z, y, xm]
    c20 = m[b, 0, z, y, xp] - m[b, 0, z, y, xm]
    c21 = m[b, 1, z, y, xp] - m[b, 1, z, y, xm]
    c22 = m[b, 2, z, y, xp] - m[b, 2, z, y, xm]
    div = a00 + a11 + a22
    out[b, 0, z, y, x] = (c00 * v0 + c10 * v1 + c20 * v2) + (a00 * m0 + a01 * m1 + a02 * m2) + m0 * div
    out[b, 1, z, y, x] = (c01 * v0 + c11 * v1 + c21 * v2) + (a10 * m0 + a11 * m1 + a12 * m2) + m1 * div
    out[b, 2, z, y, x] = (c02 * v0 + c12 * v1 + c22 * v2) + (a20 * m0 + a21 * m1 + a22 * m2) + m2 * div


@njit(inline="always")
def rows3(v, m, out):
    nb, _, d, h, w = v.shape
    for row in prange(nb * d * h):
        b, rest = row // (d * h), row % (d * h)
        z, y = rest // h, rest % h
        zp = z + 1 if z + 1 < d else 0
        zm = z - 1 if z > 0 else d - 1
        yp = y + 1 if y + 1 < h else 0
        ym = y - 1 if y > 0 else h - 1
        point3(v, m, out, b, z, zp, zm, y, yp, ym, 0, 1 % w, w - 1)
        for x in range(1, w - 1):
            point3(v, m, out, b, z, zp, zm, y, yp, ym, x, x + 1, x - 1)
        if w > 1:
            point3(v, m, out, b, z, zp, zm, y, yp, ym, w - 1, 0, w - 2)


@njit(inline="always")
def neighbours(axis, z, y, x, zp, zm, yp, ym, xp, xm):
    """The voxels one step ahead and behind along ``axis`` (0, 1, 2 = z, y, x) of ``(z, y, x)``."""
    if axis == 0:
        return zp, y, x, zm, y, x
    if axis == 1:
        return z, yp, x, z, ym, x
    return z, y, xp, z, y, xm


@njit(inline="always")
def backward_point(v, m, g, grad_v, grad_m, b, z, y, x, zp, zm, yp, ym, xp, xm, nd):
    """One voxel of :func:`coadjoint_backward2` / :func:`coadjoint_backward3`; ``nd`` is a constant there, so that
    the component loops unroll."""
    off = 3 - nd
    div = 0.0
    for c in range(nd):
        za, ya, xa, zb, yb, xb = neighbours(c + off, z, y, x, zp, zm, yp, ym, xp, xm)
        div += v[b, c, za, ya, xa] - v[b, c, zb, yb, xb]
    for i in range(nd):
        acc_m = g[b, i, z, y, x] * div
        acc_v = 0.0
        for k in range(nd):
            za, ya, xa, zb, yb, xb = neighbours(k + off, z, y, x, zp, zm, yp, ym, xp, xm)
            acc_m -= g[b, i, za, ya, xa] * v[b, k, za, ya, xa] - g[b, i, zb, yb, xb] * v[b, k, zb, yb, xb]
            acc_m += g[b, k, z, y, x] * (v[b, i, za, ya, xa] - v[b, i, zb, yb, xb])
            acc_v -= g[b, k, za, ya, xa] * m[b, i, za, ya, xa] - g[b, k, zb, yb, xb] * m[b, i, zb, yb, xb]
        za, ya, xa, zb, yb, xb = neighbours(i + off, z, y, x, zp, zm, yp, ym, xp, xm)
        ahead = 0.0
        behind = 0.0
        for j in range(nd):
            acc_v += g[b, j, z, y, x] * (m[b, j, za, ya, xa] - m[b, j, zb, yb, xb])
            ahead += g[b, j, za, ya, xa] * m[b, j, za, ya, xa]
            behind += g[b, j, zb, yb, xb] * m[b, j, zb, yb, xb]
        grad_m[b, i, z, y, x] = acc_m
        grad_v[b, i, z, y, x] = acc_v - (ahead - behind)


@njit(inline="always")
def backward_rows(v, m, g, grad_v, grad_m, nd):
    nb, _, dz, dy, dx = v.shape
    for row in prange(nb * dz * dy):
        b, rest = row // (dz * dy), row % (dz * dy)
        z, y = rest // dy, rest % dy
        zp = z + 1 if z + 1 < dz else 0
        zm = z - 1 if z > 0 else dz - 1
        yp = y + 1 if y + 1 < dy else 0
        ym = y - 1 if y > 0 else dy - 1
        backward_point(v, m, g, grad_v, grad_m, b, z, y, 0, zp, zm, yp, ym, 1 % dx, dx - 1, nd)
        for x in range(1, dx - 1):
            backward_point(v, m, g, grad_v, grad_m, b, z, y, x, zp, zm, yp, ym, x + 1, x - 1, nd)
        if dx > 1:
            backward_point(v, m, g, grad_v, grad_m, b, z, y, dx - 1, zp, zm, yp, ym, 0, dx - 2, nd)


# Each kernel twice: threaded, and serial for a forked child. Serial code never starts numba's thread pool, and its
# GNU OpenMP layer terminates a forked child that uses a pool started before the fork. (The fork-safe workqueue
# layer instead made register at 64^2 take 2x longer: its launches cost more than a small field's loop.)


@njit(parallel=True, cache=True)
def coadjoint2(v, m, out):
    """``2 ad*_v m`` of 2D fields ``(B, 2, H, W)`` into ``out``, threaded."""
    rows2(v, m, out)


@njit(cache=True)
def coadjoint2_serial(v, m, out):
    """:func:`coadjoint2` on the calling thread."""
    rows2(v, m, out)


@njit(parallel=True, cache=True)
def coadjoint3(v, m, out):
    """``2 ad*_v m`` of 3D fields ``(B, 3, D, H, W)`` into ``out``, threaded."""
    rows3(v, m, out)


@njit(cache=True)
def coadjoint3_serial(v, m, out):
    """:func:`coadjoint3` on the calling thread."""
    rows3(v, m, out)


@njit(parallel=True, cache=True)
def coadjoint_backward2(v, m, g, grad_v, grad_m):
    """Gradients of ``<g, 2 ad*_v m>`` with respect to ``v`` and ``m`` for 2D fields passed as ``(B, 2, 1, H, W)``.

    With ``out_i = sum_d v_d dd m_i + sum_j m_j di v_j + m_i div v`` (``dd`` the doubled central difference along
    axis ``d``, whose adjoint on the torus is ``-dd``):

    - ``grad_m_i = -sum_d dd(g_i v_d) + sum_k g_k dk v_i + g_i div v``;
    - ``grad_v_i = sum_j g_j di m_j - sum_k dk(g_k m_i) - di(g . m)``.
    """
    backward_rows(v, m, g, grad_v, grad_m, 2)


@njit(cache=True)
def coadjoint_backward2_serial(v, m, g, grad_v, grad_m):
    """:func:`coadjoint_backward2` on the calling thread."""
    backward_rows(v, m, g, grad_v, grad_m, 2)


@njit(parallel=True, cache=True)
def coadjoint_backward3(v, m, g, grad_v, grad_m):
    """:func:`coadjoint_backward2` for 3D fields ``(B, 3, D, H, W)``."""
    backward_rows(v, m, g, grad_v, grad_m, 3)


@njit(cache=True)
def coadjoint_backward3_serial(v, m, g, grad_v, grad_m):
    """:func:`coadjoint_backward3` on the calling thread."""
    backward_rows(v, m, g, grad_v, grad_m, 3)


#: (dims, backward, threaded) -> kernel
KERNELS = {
    (2, False, True): coadjoint2,
    (2, False, False): coadjoint2_serial,
    (3, False, True): coadjoint3,
    (3, False, False): coadjoint3_serial,
    (2, True, True): coadjoint_backward2,
    (2, True, False): coadjoint_backward2_serial,
    (3, True, True): coadjoint_backward3,
    (3, True, False): coadjoint_backward3_serial,
}
