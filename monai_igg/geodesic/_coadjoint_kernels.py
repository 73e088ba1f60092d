"""numba kernels of :mod:`monai_igg.geodesic._coadjoint_cpu` (imported on first use: numba takes a while to load).

Module-level functions, so that numba's on-disk cache (``cache=True``) serves later processes without a compile.
"""

from numba import njit, prange

__all__ = ["KERNELS"]


@njit(inline="always")
def wrapped(i, n):
    """The periodic neighbours ``i + 1`` and ``i - 1`` of index ``i`` on an axis of ``n``."""
    return (i + 1 if i + 1 < n else 0), (i - 1 if i > 0 else n - 1)


@njit(inline="always")
def row2(row, h):
    """Batch item, ``y`` and its neighbours of row ``row`` of the loop over ``(B, H)``."""
    b, y = row // h, row % h
    yp, ym = wrapped(y, h)
    return b, y, yp, ym


@njit(inline="always")
def row3(row, d, h):
    """Batch item, ``z``, ``y`` and their neighbours of row ``row`` of the loop over ``(B, D, H)``."""
    b, rest = row // (d * h), row % (d * h)
    z, y = rest // h, rest % h
    zp, zm = wrapped(z, d)
    yp, ym = wrapped(y, h)
    return b, z, zp, zm, y, yp, ym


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
        b, y, yp, ym = row2(row, h)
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
        b, z, zp, zm, y, yp, ym = row3(row, d, h)
        point3(v, m, out, b, z, zp, zm, y, yp, ym, 0, 1 % w, w - 1)
        for x in range(1, w - 1):
            point3(v, m, out, b, z, zp, zm, y, yp, ym, x, x + 1, x - 1)
        if w > 1:
            point3(v, m, out, b, z, zp, zm, y, yp, ym, w - 1, 0, w - 2)


@njit(inline="always")
def axis_terms2(gc, gA, vA, mA, gB, vB, mB, d):
    """What the two neighbours along axis ``d`` (``A`` ahead, ``B`` behind; 2-tuples of the components) add to the
    gradients at a voxel (``gc``: ``g`` there). ``d`` is a literal at every call, so the tuples' ``[d]`` fold away.

    Returns ``(gm0, gm1, gv0, gv1, e, dd)``: the axis's part of ``grad_m`` (without ``g_i div v``) and of
    ``grad_v`` (without ``e``, which belongs to ``grad_v_d`` alone), and ``dd = dd v_d`` for the divergence.
    """
    gcd, gAd, gBd, vAd, vBd = gc[d], gA[d], gB[d], vA[d], vB[d]
    sA = gA[0] * mA[0] + gA[1] * mA[1]
    sB = gB[0] * mB[0] + gB[1] * mB[1]
    gm0 = gcd * (vA[0] - vB[0]) - (gA[0] * vAd - gB[0] * vBd)
    gm1 = gcd * (vA[1] - vB[1]) - (gA[1] * vAd - gB[1] * vBd)
    gv0 = gBd * mB[0] - gAd * mA[0]
    gv1 = gBd * mB[1] - gAd * mA[1]
    e = gc[0] * (mA[0] - mB[0]) + gc[1] * (mA[1] - mB[1]) - (sA - sB)
    return gm0, gm1, gv0, gv1, e, vAd - vBd


@njit(inline="always")
def axis_terms3(gc, gA, vA, mA, gB, vB, mB, d):
    """:func:`axis_terms2` for 3-tuples: ``(gm0, gm1, gm2, gv0, gv1, gv2, e, dd)``."""
    gcd, gAd, gBd, vAd, vBd = gc[d], gA[d], gB[d], vA[d], vB[d]
    sA = gA[0] * mA[0] + gA[1] * mA[1] + gA[2] * mA[2]
    sB = gB[0] * mB[0] + gB[1] * mB[1] + gB[2] * mB[2]
    gm0 = gcd * (vA[0] - vB[0]) - (gA[0] * vAd - gB[0] * vBd)
    gm1 = gcd * (vA[1] - vB[1]) - (gA[1] * vAd - gB[1] * vBd)
    gm2 = gcd * (vA[2] - vB[2]) - (gA[2] * vAd - gB[2] * vBd)
    gv0 = gBd * mB[0] - gAd * mA[0]
    gv1 = gBd * mB[1] - gAd * mA[1]
    gv2 = gBd * mB[2] - gAd * mA[2]
    e = gc[0] * (mA[0] - mB[0]) + gc[1] * (mA[1] - mB[1]) + gc[2] * (mA[2] - mB[2]) - (sA - sB)
    return gm0, gm1, gm2, gv0, gv1, gv2, e, vAd - vBd


@njit(inline="always")
def at2(f, b, y, x):
    return f[b, 0, y, x], f[b, 1, y, x]


@njit(inline="always")
def at3(f, b, z, y, x):
    return f[b, 0, z, y, x], f[b, 1, z, y, x], f[b, 2, z, y, x]


@njit(inline="always")
def backward_point2(v, m, g, grad_v, grad_m, b, y, yp, ym, x, xp, xm):
    """One voxel of :func:`coadjoint_backward2`: each neighbour's fields are read once, every axis's terms unrolled
    (so that the interior loop vectorises like the forward's)."""
    gc = at2(g, b, y, x)
    gA, vA, mA = at2(g, b, yp, x), at2(v, b, yp, x), at2(m, b, yp, x)
    gB, vB, mB = at2(g, b, ym, x), at2(v, b, ym, x), at2(m, b, ym, x)
    t0 = axis_terms2(gc, gA, vA, mA, gB, vB, mB, 0)
    gA, vA, mA = at2(g, b, y, xp), at2(v, b, y, xp), at2(m, b, y, xp)
    gB, vB, mB = at2(g, b, y, xm), at2(v, b, y, xm), at2(m, b, y, xm)
    t1 = axis_terms2(gc, gA, vA, mA, gB, vB, mB, 1)
    div = t0[5] + t1[5]
    grad_m[b, 0, y, x] = t0[0] + t1[0] + gc[0] * div
    grad_m[b, 1, y, x] = t0[1] + t1[1] + gc[1] * div
    grad_v[b, 0, y, x] = t0[2] + t1[2] + t0[4]
    grad_v[b, 1, y, x] = t0[3] + t1[3] + t1[4]


@njit(inline="always")
def backward_point3(v, m, g, grad_v, grad_m, b, z, zp, zm, y, yp, ym, x, xp, xm):
    """:func:`backward_point2` in 3D."""
    gc = at3(g, b, z, y, x)
    gA, vA, mA = at3(g, b, zp, y, x), at3(v, b, zp, y, x), at3(m, b, zp, y, x)
    gB, vB, mB = at3(g, b, zm, y, x), at3(v, b, zm, y, x), at3(m, b, zm, y, x)
    t0 = axis_terms3(gc, gA, vA, mA, gB, vB, mB, 0)
    gA, vA, mA = at3(g, b, z, yp, x), at3(v, b, z, yp, x), at3(m, b, z, yp, x)
    gB, vB, mB = at3(g, b, z, ym, x), at3(v, b, z, ym, x), at3(m, b, z, ym, x)
    t1 = axis_terms3(gc, gA, vA, mA, gB, vB, mB, 1)
    gA, vA, mA = at3(g, b, z, y, xp), at3(v, b, z, y, xp), at3(m, b, z, y, xp)
    gB, vB, mB = at3(g, b, z, y, xm), at3(v, b, z, y, xm), at3(m, b, z, y, xm)
    t2 = axis_terms3(gc, gA, vA, mA, gB, vB, mB, 2)
    div = t0[7] + t1[7] + t2[7]
    grad_m[b, 0, z, y, x] = t0[0] + t1[0] + t2[0] + gc[0] * div
    grad_m[b, 1, z, y, x] = t0[1] + t1[1] + t2[1] + gc[1] * div
    grad_m[b, 2, z, y, x] = t0[2] + t1[2] + t2[2] + gc[2] * div
    grad_v[b, 0, z, y, x] = t0[3] + t1[3] + t2[3] + t0[6]
    grad_v[b, 1, z, y, x] = t0[4] + t1[4] + t2[4] + t1[6]
    grad_v[b, 2, z, y, x] = t0[5] + t1[5] + t2[5] + t2[6]


@njit(inline="always")
def backward_rows2(v, m, g, grad_v, grad_m):
    nb, _, h, w = v.shape
    for row in prange(nb * h):
        b, y, yp, ym = row2(row, h)
        backward_point2(v, m, g, grad_v, grad_m, b, y, yp, ym, 0, 1 % w, w - 1)
        for x in range(1, w - 1):
            backward_point2(v, m, g, grad_v, grad_m, b, y, yp, ym, x, x + 1, x - 1)
        if w > 1:
            backward_point2(v, m, g, grad_v, grad_m, b, y, yp, ym, w - 1, 0, w - 2)


@njit(inline="always")
def backward_rows3(v, m, g, grad_v, grad_m):
    nb, _, d, h, w = v.shape
    for row in prange(nb * d * h):
        b, z, zp, zm, y, yp, ym = row3(row, d, h)
        backward_point3(v, m, g, grad_v, grad_m, b, z, zp, zm, y, yp, ym, 0, 1 % w, w - 1)
        for x in range(1, w - 1):
            backward_point3(v, m, g, grad_v, grad_m, b, z, zp, zm, y, yp, ym, x, x + 1, x - 1)
        if w > 1:
            backward_point3(v, m, g, grad_v, grad_m, b, z, zp, zm, y, yp, ym, w - 1, 0, w - 2)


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
    """Gradients of ``<g, 2 ad*_v m>`` with respect to ``v`` and ``m`` for 2D fields ``(B, 2, H, W)``, threaded.

    With ``out_i = sum_d v_d dd m_i + sum_j m_j di v_j + m_i div v`` (``dd`` the doubled central difference along
    axis ``d``, whose adjoint on the torus is ``-dd``):

    - ``grad_m_i = -sum_d dd(g_i v_d) + sum_k g_k dk v_i + g_i div v``;
    - ``grad_v_i = sum_j g_j di m_j - sum_k dk(g_k m_i) - di(g . m)``.
    """
    backward_rows2(v, m, g, grad_v, grad_m)


@njit(cache=True)
def coadjoint_backward2_serial(v, m, g, grad_v, grad_m):
    """:func:`coadjoint_backward2` on the calling thread."""
    backward_rows2(v, m, g, grad_v, grad_m)


@njit(parallel=True, cache=True)
def coadjoint_backward3(v, m, g, grad_v, grad_m):
    """:func:`coadjoint_backward2` for 3D fields ``(B, 3, D, H, W)``."""
    backward_rows3(v, m, g, grad_v, grad_m)


@njit(cache=True)
def coadjoint_backward3_serial(v, m, g, grad_v, grad_m):
    """:func:`coadjoint_backward3` on the calling thread."""
    backward_rows3(v, m, g, grad_v, grad_m)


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
