"""numba kernels of :mod:`monai_igg.geodesic._sampling_cpu` (imported on first use: numba takes a while to load).

Periodic linear interpolation of ``field`` ``(B, C, *N)`` at voxel coordinates ``coords`` ``(B, D, P)`` (the output
points flattened) into ``out`` ``(B, C, P)``, and its adjoint. Every coordinate must be finite and small enough to
floor into an int64 (the caller checks). Module-level functions, so that numba's on-disk cache
(``cache=True``) serves later processes without a compile. Each kernel has a threaded build and a serial one with
the same arithmetic (for a process forked after numba's pool started, see :mod:`._numba_pool`).
"""

import numpy as np
from numba import njit, prange

__all__ = ["KERNELS"]


@njit(inline="always")
def cell(y, n):
    """Lower corner (wrapped into [0, n)), upper corner and weight of the upper corner of coordinate ``y``."""
    f = np.floor(y)  # in y's dtype: float32 arithmetic for float32 fields
    i = np.int64(f)
    if i < 0 or i >= n:  # integer division only off the grid (it cost more than the interpolation)
        i %= n  # floored modulo (Python semantics in numba): negative coordinates wrap too
    j = i + 1
    if j == n:
        j = 0
    return i, j, y - f


# The points index the fields flattened to (B * C, voxels) with unsigned offsets: numba's wrap-around handling of
# signed indices (a test per index) cost more than the interpolation itself.


@njit(inline="always")
def forward_point2(ff, c, oo, b, p, nc, n0, n1, n2, one):
    y0, y1 = c[b, 0, p], c[b, 1, p]
    i0, j0, w0 = cell(y0, n0)
    i1, j1, w1 = cell(y1, n1)
    u0, u1 = one - w0, one - w1
    a, bq, cq, dq = np.uint64(i0 * n1 + i1), np.uint64(i0 * n1 + j1), np.uint64(j0 * n1 + i1), np.uint64(j0 * n1 + j1)
    for ch in range(nc):
        row = ff[b * nc + ch]
        oo[b * nc + ch, p] = u0 * (u1 * row[a] + w1 * row[bq]) + w0 * (u1 * row[cq] + w1 * row[dq])


@njit(inline="always")
def forward_point3(ff, c, oo, b, p, nc, n0, n1, n2, one):
    y0, y1, y2 = c[b, 0, p], c[b, 1, p], c[b, 2, p]
    i0, j0, w0 = cell(y0, n0)
    i1, j1, w1 = cell(y1, n1)
    i2, j2, w2 = cell(y2, n2)
    u0, u1, u2 = one - w0, one - w1, one - w2
    r00, r01, r10, r11 = (i0 * n1 + i1) * n2, (i0 * n1 + j1) * n2, (j0 * n1 + i1) * n2, (j0 * n1 + j1) * n2
    for ch in range(nc):
        row = ff[b * nc + ch]
        low = u1 * (u2 * row[np.uint64(r00 + i2)] + w2 * row[np.uint64(r00 + j2)]) + w1 * (
            u2 * row[np.uint64(r01 + i2)] + w2 * row[np.uint64(r01 + j2)]
        )
        high = u1 * (u2 * row[np.uint64(r10 + i2)] + w2 * row[np.uint64(r10 + j2)]) + w1 * (
            u2 * row[np.uint64(r11 + i2)] + w2 * row[np.uint64(r11 + j2)]
        )
        oo[b * nc + ch, p] = u0 * low + w0 * high


@njit(inline="always")
def slope(i, w, n, one):
    """Lower index and factor of the derivative along an axis: on a grid line (``w == 0``) the linear interpolant
    has a kink, and its derivative there is taken as the mean of both sides, the central difference (the
    derivative of a warp at the identity is then the classical central-difference image gradient, not one biased
    by half a voxel); elsewhere the cell's own difference."""
    if w == 0:
        return (i - 1 if i > 0 else n - 1), one / (one + one)
    return i, one


@njit(inline="always")
def backward_point2(ff, c, gg, gf, grad_c, b, p, want_f, want_c, nc, n0, n1, n2, one):
    """Adds ``p``'s share of the field's gradient to ``gf``, writes the coordinates' gradient at ``p``."""
    y0, y1 = c[b, 0, p], c[b, 1, p]
    i0, j0, w0 = cell(y0, n0)
    i1, j1, w1 = cell(y1, n1)
    u0, u1 = one - w0, one - w1
    a, bq, cq, dq = np.uint64(i0 * n1 + i1), np.uint64(i0 * n1 + j1), np.uint64(j0 * n1 + i1), np.uint64(j0 * n1 + j1)
    lo0, s0 = slope(i0, w0, n0, one)
    lo1, s1 = slope(i1, w1, n1, one)
    # the lower values of each axis's difference
    a0, b0 = np.uint64(lo0 * n1 + i1), np.uint64(lo0 * n1 + j1)
    a1, c1 = np.uint64(i0 * n1 + lo1), np.uint64(j0 * n1 + lo1)
    d0 = y0 - y0
    d1 = y0 - y0
    for ch in range(nc):
        k = b * nc + ch
        gv = gg[k, p]
        if want_c:
            row = ff[k]
            fb, fc, fd = row[bq], row[cq], row[dq]
            d0 += gv * (u1 * (fc - row[a0]) + w1 * (fd - row[b0]))
            d1 += gv * (u0 * (fb - row[a1]) + w0 * (fd - row[c1]))
        if want_f:
            out = gf[k]
            out[a] += gv * u0 * u1
            out[bq] += gv * u0 * w1
            out[cq] += gv * w0 * u1
            out[dq] += gv * w0 * w1
    if want_c:
        grad_c[b, 0, p] = d0 * s0
        grad_c[b, 1, p] = d1 * s1


@njit(inline="always")
def backward_point3(ff, c, gg, gf, grad_c, b, p, want_f, want_c, nc, n0, n1, n2, one):
    """:func:`backward_point2` in 3D."""
    y0, y1, y2 = c[b, 0, p], c[b, 1, p], c[b, 2, p]
    i0, j0, w0 = cell(y0, n0)
    i1, j1, w1 = cell(y1, n1)
    i2, j2, w2 = cell(y2, n2)
    u0, u1, u2 = one - w0, one - w1, one - w2
    r00, r01, r10, r11 = (i0 * n1 + i1) * n2, (i0 * n1 + j1) * n2, (j0 * n1 + i1) * n2, (j0 * n1 + j1) * n2
    o000, o001, o010, o011 = np.uint64(r00 + i2), np.uint64(r00 + j2), np.uint64(r01 + i2), np.uint64(r01 + j2)
    o100, o101, o110, o111 = np.uint64(r10 + i2), np.uint64(r10 + j2), np.uint64(r11 + i2), np.uint64(r11 + j2)
    lo0, s0 = slope(i0, w0, n0, one)
    lo1, s1 = slope(i1, w1, n1, one)
    lo2, s2 = slope(i2, w2, n2, one)
    # the lower values of each axis's difference: g along axis 0, h along 1, q along 2
    g0, g1 = (lo0 * n1 + i1) * n2, (lo0 * n1 + j1) * n2
    g000, g001, g010, g011 = np.uint64(g0 + i2), np.uint64(g0 + j2), np.uint64(g1 + i2), np.uint64(g1 + j2)
    h0, h1 = (i0 * n1 + lo1) * n2, (j0 * n1 + lo1) * n2
    h000, h001, h100, h101 = np.uint64(h0 + i2), np.uint64(h0 + j2), np.uint64(h1 + i2), np.uint64(h1 + j2)
    q000, q010, q100, q110 = np.uint64(r00 + lo2), np.uint64(r01 + lo2), np.uint64(r10 + lo2), np.uint64(r11 + lo2)
    d0 = y0 - y0
    d1 = y0 - y0
    d2 = y0 - y0
    for ch in range(nc):
        k = b * nc + ch
        gv = gg[k, p]
        if want_c:
            row = ff[k]
            f001, f010, f011 = row[o001], row[o010], row[o011]
            f100, f101, f110, f111 = row[o100], row[o101], row[o110], row[o111]
            # the trilinear form's partial derivatives along each axis
            d0 += gv * (u1 * (u2 * (f100 - row[g000]) + w2 * (f101 - row[g001]))
                        + w1 * (u2 * (f110 - row[g010]) + w2 * (f111 - row[g011])))
            d1 += gv * (u0 * (u2 * (f010 - row[h000]) + w2 * (f011 - row[h001]))
                        + w0 * (u2 * (f110 - row[h100]) + w2 * (f111 - row[h101])))
            d2 += gv * (u0 * (u1 * (f001 - row[q000]) + w1 * (f011 - row[q010]))
                        + w0 * (u1 * (f101 - row[q100]) + w1 * (f111 - row[q110])))
        if want_f:
            out = gf[k]
            out[o000] += gv * u0 * u1 * u2
            out[o001] += gv * u0 * u1 * w2
            out[o010] += gv * u0 * w1 * u2
            out[o011] += gv * u0 * w1 * w2
            out[o100] += gv * w0 * u1 * u2
            out[o101] += gv * w0 * u1 * w2
            out[o110] += gv * w0 * w1 * u2
            out[o111] += gv * w0 * w1 * w2
    if want_c:
        grad_c[b, 0, p] = d0 * s0
        grad_c[b, 1, p] = d1 * s1
        grad_c[b, 2, p] = d2 * s2


def _loops(point_forward, point_backward):
    """The parallel loops of one dimension around its point functions. The arrays are flattened once here:
    fields to ``(B * C, voxels)``, outputs and incoming gradients to ``(B * C, P)``."""

    @njit(inline="always")
    def forward_all(f, c, out):
        nb, nc, npts = f.shape[0], f.shape[1], c.shape[2]
        n0, n1, n2 = f.shape[2], f.shape[3], f.shape[-1]  # n2 only read in 3D
        ff, oo = f.reshape(nb * nc, -1), out.reshape(nb * nc, npts)
        one = np.ones(1, c.dtype)[0]  # 1 in the coordinates' dtype: a literal 1 would promote float32 to float64
        for b in range(nb):
            for p in prange(npts):
                point_forward(ff, c, oo, b, p, nc, n0, n1, n2, one)

    @njit(inline="always")
    def backward_all(f, c, g, grad_f, grad_c, want_f, want_c, extra):
        nb, nc, npts = f.shape[0], f.shape[1], c.shape[2]
        n0, n1, n2 = f.shape[2], f.shape[3], f.shape[-1]
        ff, gg = f.reshape(nb * nc, -1), g.reshape(nb * nc, npts)
        gf = grad_f.reshape(grad_f.shape[0] * grad_f.shape[1], -1)
        one = np.ones(1, c.dtype)[0]
        nparts = extra.shape[0] + 1
        if want_f and nparts > 1:
            # fewer batch items than threads: each item's points in `nparts` runs, the first scattering into gf,
            # the others into their own zeroed copies in `extra` (race-free), then the copies added to gf
            for b in range(nb):
                for q in prange(nparts):
                    target = gf if q == 0 else extra[q - 1]
                    for p in range((q * npts) // nparts, ((q + 1) * npts) // nparts):
                        point_backward(ff, c, gg, target, grad_c, b, p, True, want_c, nc, n0, n1, n2, one)
            nv = gf.shape[1]
            for i in prange(gf.shape[0] * nv):
                k, vox = i // nv, i % nv
                total = gf[k, vox]
                for q in range(nparts - 1):
                    total += extra[q, k, vox]
                gf[k, vox] = total
        elif want_f:
            # the field's gradient is a scatter: points of one batch item may hit the same voxel, so the items
            # are the parallel loop and each item's points run in order (race-free)
            for b in prange(nb):
                for p in range(npts):
                    point_backward(ff, c, gg, gf, grad_c, b, p, True, want_c, nc, n0, n1, n2, one)
        elif want_c:
            # without it there is no scatter: every point in parallel
            for b in range(nb):
                for p in prange(npts):
                    point_backward(ff, c, gg, gf, grad_c, b, p, False, True, nc, n0, n1, n2, one)

    return forward_all, backward_all


forward_all2, backward_all2 = _loops(forward_point2, backward_point2)
forward_all3, backward_all3 = _loops(forward_point3, backward_point3)


@njit(parallel=True, cache=True)
def sample2(f, c, out):
    """``out[b, :, p] = f[b]`` linearly interpolated at ``c[b, :, p]``, periodically; 2D ``f``."""
    forward_all2(f, c, out)


@njit(cache=True)
def sample2_serial(f, c, out):
    """:func:`sample2` on the calling thread (the same arithmetic, the same values)."""
    forward_all2(f, c, out)


@njit(parallel=True, cache=True)
def sample3(f, c, out):
    """:func:`sample2` for 3D ``f``."""
    forward_all3(f, c, out)


@njit(cache=True)
def sample3_serial(f, c, out):
    forward_all3(f, c, out)


@njit(parallel=True, cache=True)
def sample_backward2(f, c, g, grad_f, grad_c, want_f, want_c, extra):
    """Gradients of ``<g, sample2(f, c)>``: ``grad_f`` (zero-filled on entry) and ``grad_c``; 2D ``f``. ``extra``
    ``(P - 1, B * C, voxels)``, zero-filled, splits each batch item's scatter into ``P`` parallel runs (``P = 1``:
    ``extra`` has no rows, and the batch items are the parallel loop)."""
    backward_all2(f, c, g, grad_f, grad_c, want_f, want_c, extra)


@njit(cache=True)
def sample_backward2_serial(f, c, g, grad_f, grad_c, want_f, want_c, extra):
    """:func:`sample_backward2` on the calling thread (the field's scatter runs in the same order: the same values;
    about 3x slower than the threaded build at one thread, which only a forked child of a training uses)."""
    backward_all2(f, c, g, grad_f, grad_c, want_f, want_c, extra)


@njit(parallel=True, cache=True)
def sample_backward3(f, c, g, grad_f, grad_c, want_f, want_c, extra):
    """:func:`sample_backward2` for 3D ``f``."""
    backward_all3(f, c, g, grad_f, grad_c, want_f, want_c, extra)


@njit(cache=True)
def sample_backward3_serial(f, c, g, grad_f, grad_c, want_f, want_c, extra):
    backward_all3(f, c, g, grad_f, grad_c, want_f, want_c, extra)


#: (dims, backward, threaded) -> kernel
KERNELS = {
    (2, False, True): sample2,
    (2, False, False): sample2_serial,
    (3, False, True): sample3,
    (3, False, False): sample3_serial,
    (2, True, True): sample_backward2,
    (2, True, False): sample_backward2_serial,
    (3, True, True): sample_backward3,
    (3, True, False): sample_backward3_serial,
}
