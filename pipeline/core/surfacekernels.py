"""Compiled kernels of the posable body's evaluation (:class:`pipeline.core.patchsurface.PatchSurface`,
:meth:`pipeline.body.model.PosableBody.evaluate`), pure functions on arrays.

:func:`evaluate_patches` evaluates eq. 1 (``x = T + d n``) for ``F`` poses, patch by patch, without a temporary
array of the size of the surface: per patch its control points are gathered, the positions and both
derivatives computed separably for a bicubic B-spline patch (a ``4 x S`` pass along ``v``, then per row of
samples one loop that does the pass along ``u`` for the three coordinates, the normal ``du x dv`` and
``T + d n / |n|`` in registers) or from its rows of the limit and tangent operators for a dense patch (four
control points per pass), the patch's displacement summed from the examples' rows with the pose weights
(eq. 2; zero weights skipped), and each sample written straight to its vertex. A sample on an edge shared by
several patches is written by the one patch that owns it (:attr:`PatchSurface.take`), and each patch computes
only the bounding box ``[a0, a1) x [b0, b1)`` of the samples it owns, so the duplicated edges (14 % of the
patch layout at level 5) cost nothing. Patches are the outer loop and poses the inner one, so a batch reads a
patch's operator and displacement rows from memory once. :func:`level_points` refines the cage to the
patches' control points; :func:`pose_cages` and :func:`knn_pose_weights` are the pose-dependent inputs (the
dual-quaternion-skinned cage, the eq. 5 weights), so that one pose costs no Python beyond a few calls.

Arithmetic is in the dtype of ``out`` (float64 or float32); the refinement is summed in float64 and rounded
once, as the numpy path does. The surface kernels allow FP contraction and nothing else of fast math
(``fastmath={"contract"}``): a product followed by a sum may become one FMA, rounded once instead of twice, at
least as accurate as numpy's separate operations; no reassociation, no assumptions about NaN or infinity. The
pose kernels are plain IEEE in program order (the great arc of a pose to itself must stay exactly 0, so that
an example's own pose gives it weight exactly 1). Results equal the numpy reference's to rounding (1e-15 m in
float64; tests/test_body.py). Compiled on first use and cached on disk (``cache=True``); ``parallel`` is off
(one call, one core) and the GIL is released, so threads can evaluate poses side by side.

How the loops are written, so that LLVM vectorises them: scratch buffers are flat with compile-time strides
(:data:`RS`, :data:`HS`), so the distances between their streams are known and no runtime alias checks are
needed; every vectorised loop runs from 0 over views and indexes ``constant + loop index`` (an index with a
runtime offset of unknown sign keeps numba's negative-index wraparound in the loop, and LLVM then leaves it
scalar); the three coordinates are written out, not looped over, inside the sample loop.

Layout (what :class:`pipeline.core.patchsurface.PatchSurface` builds): ``M`` samples; patch ``i`` holds ``size[i]**2``
consecutive ones from ``first[i]`` (row-major over its ``(a, b)`` grid, ``a`` along ``u``) and owns those in
``box[i] = (a0, a1, b0, b1)``; ``kind[i]`` is 0 for a B-spline patch of the 16 control points ``grid[item[i]]``
(``(a, b)`` order) with the basis ``bases[size[i]]`` (``[0]`` values, ``[1]`` derivatives, ``(size, 4)`` used),
1 for a dense patch of the control points ``support[support_ptr[j]:support_ptr[j + 1]]`` (``j = item[i]``)
with the weights ``dense[dense_ptr[j]:]`` as ``(K, 3, R)`` (position, d/du, d/dv rows). Control points index
the *level points*: the cage's ``C`` points, then the rows of a CSR ``refine`` matrix applied to the cage.
``dest (M,)``: the vertex each sample is written to, -1 where another patch owns it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

FASTMATH = {"contract"}
"""Fast-math flags of the kernels: FP contraction (FMA) only."""
MODE_POSITIONS = 0
"""Write the limit positions ``T`` (no normals, no displacement)."""
MODE_DISPLACED = 1
"""Write ``T + d n`` (eq. 1)."""
MODE_NORMALS = 2
"""Write ``T`` to ``out`` and the unit normals ``n`` to ``normals``."""

_JIT = {"cache": True, "error_model": "numpy", "boundscheck": False, "nogil": True, "fastmath": FASTMATH}


@njit(**_JIT)
def level_points(cages, indptr, indices, data, dtype_probe):
    """``(F, C + P, 3)`` the cage's points ``cages (F, C, 3)`` (float64) then the ``P`` rows of the CSR matrix
    ``(indptr, indices, data)`` applied to them, summed in float64 and rounded to ``dtype_probe.dtype``."""
    f_count = cages.shape[0]
    c_count = cages.shape[1]
    n_rows = len(indptr) - 1
    out = np.empty((f_count, c_count + n_rows, 3), dtype=dtype_probe.dtype)
    for f in range(f_count):
        for p in range(c_count):
            for c in range(3):
                out[f, p, c] = cages[f, p, c]
        for r in range(n_rows):
            x = 0.0
            y = 0.0
            z = 0.0
            for t in range(indptr[r], indptr[r + 1]):
                w = data[t]
                q = indices[t]
                x += w * cages[f, q, 0]
                y += w * cages[f, q, 1]
                z += w * cages[f, q, 2]
            out[f, c_count + r, 0] = x
            out[f, c_count + r, 1] = y
            out[f, c_count + r, 2] = z
    return out


RS = 4232
"""Samples per quantity in the scratch buffers: a patch of at most 65 x 65 samples (``2^(L - k) <= 64``).
The buffers are flat with these compile-time strides, so that LLVM sees the distances between the streams
and vectorises the loops without runtime alias checks."""
HS = 72
"""Samples per row of the B-spline's intermediate ``h`` buffer (at least the patch side)."""


@njit(**_JIT)
def _collapse_v(h, pts, f, ids, basis, deriv, b0, width, tangents):
    """``h[(8 c + i) HS + b] = sum_j P[i, j] B_j(b)`` (and ``B'_j`` at ``+ 4 HS``) for the columns ``b0 + b``,
    ``b < width``: the four u-rows of control points collapsed along v, one loop per coordinate."""
    bv = basis[b0:b0 + width]
    dv = deriv[b0:b0 + width]
    for c in range(3):
        p00, p01, p02, p03 = pts[f, ids[0], c], pts[f, ids[1], c], pts[f, ids[2], c], pts[f, ids[3], c]
        p10, p11, p12, p13 = pts[f, ids[4], c], pts[f, ids[5], c], pts[f, ids[6], c], pts[f, ids[7], c]
        p20, p21, p22, p23 = pts[f, ids[8], c], pts[f, ids[9], c], pts[f, ids[10], c], pts[f, ids[11], c]
        p30, p31, p32, p33 = pts[f, ids[12], c], pts[f, ids[13], c], pts[f, ids[14], c], pts[f, ids[15], c]
        o = h[8 * c * HS:]
        if tangents:
            for b in range(width):
                v0, v1, v2, v3 = bv[b, 0], bv[b, 1], bv[b, 2], bv[b, 3]
                e0, e1, e2, e3 = dv[b, 0], dv[b, 1], dv[b, 2], dv[b, 3]
                o[b] = p00 * v0 + p01 * v1 + p02 * v2 + p03 * v3
                o[HS + b] = p10 * v0 + p11 * v1 + p12 * v2 + p13 * v3
                o[2 * HS + b] = p20 * v0 + p21 * v1 + p22 * v2 + p23 * v3
                o[3 * HS + b] = p30 * v0 + p31 * v1 + p32 * v2 + p33 * v3
                o[4 * HS + b] = p00 * e0 + p01 * e1 + p02 * e2 + p03 * e3
                o[5 * HS + b] = p10 * e0 + p11 * e1 + p12 * e2 + p13 * e3
                o[6 * HS + b] = p20 * e0 + p21 * e1 + p22 * e2 + p23 * e3
                o[7 * HS + b] = p30 * e0 + p31 * e1 + p32 * e2 + p33 * e3
        else:
            for b in range(width):
                v0, v1, v2, v3 = bv[b, 0], bv[b, 1], bv[b, 2], bv[b, 3]
                o[b] = p00 * v0 + p01 * v1 + p02 * v2 + p03 * v3
                o[HS + b] = p10 * v0 + p11 * v1 + p12 * v2 + p13 * v3
                o[2 * HS + b] = p20 * v0 + p21 * v1 + p22 * v2 + p23 * v3
                o[3 * HS + b] = p30 * v0 + p31 * v1 + p32 * v2 + p33 * v3


@njit(**_JIT)
def _bspline_positions(buf, h, basis, size, a0, a1, b0, width):
    """Positions of a B-spline patch's box into ``buf[c RS + r]``."""
    for a in range(a0, a1):
        u0, u1, u2, u3 = basis[a, 0], basis[a, 1], basis[a, 2], basis[a, 3]
        x = buf[a * size + b0:]
        for b in range(width):
            x[b] = u0 * h[b] + u1 * h[b + HS] + u2 * h[b + 2 * HS] + u3 * h[b + 3 * HS]
            x[RS + b] = u0 * h[b + 8 * HS] + u1 * h[b + 9 * HS] + u2 * h[b + 10 * HS] + u3 * h[b + 11 * HS]
            x[2 * RS + b] = u0 * h[b + 16 * HS] + u1 * h[b + 17 * HS] + u2 * h[b + 18 * HS] + u3 * h[b + 19 * HS]


@njit(**_JIT)
def _bspline_surface(buf, h, disp, basis, deriv, size, a0, a1, b0, width, displaced):
    """A B-spline patch's box, all of eq. 1 per sample in one loop per row: positions, d/du (from ``h``) and
    d/dv (from ``h'``) of the three coordinates, the normal, then ``T + d n`` into ``buf[c RS + r]``
    (``displaced``, with ``disp[r]``) or ``T`` there and the unit normal into ``buf[(3 + c) RS + r]``."""
    for a in range(a0, a1):
        u0, u1, u2, u3 = basis[a, 0], basis[a, 1], basis[a, 2], basis[a, 3]
        d0, d1, d2, d3 = deriv[a, 0], deriv[a, 1], deriv[a, 2], deriv[a, 3]
        lo = a * size + b0
        x = buf[lo:]
        d = disp[lo:]
        for b in range(width):
            h0, h1, h2, h3 = h[b], h[b + HS], h[b + 2 * HS], h[b + 3 * HS]
            px = u0 * h0 + u1 * h1 + u2 * h2 + u3 * h3
            ux = d0 * h0 + d1 * h1 + d2 * h2 + d3 * h3
            vx = u0 * h[b + 4 * HS] + u1 * h[b + 5 * HS] + u2 * h[b + 6 * HS] + u3 * h[b + 7 * HS]
            h0, h1, h2, h3 = h[b + 8 * HS], h[b + 9 * HS], h[b + 10 * HS], h[b + 11 * HS]
            py = u0 * h0 + u1 * h1 + u2 * h2 + u3 * h3
            uy = d0 * h0 + d1 * h1 + d2 * h2 + d3 * h3
            vy = u0 * h[b + 12 * HS] + u1 * h[b + 13 * HS] + u2 * h[b + 14 * HS] + u3 * h[b + 15 * HS]
            h0, h1, h2, h3 = h[b + 16 * HS], h[b + 17 * HS], h[b + 18 * HS], h[b + 19 * HS]
            pz = u0 * h0 + u1 * h1 + u2 * h2 + u3 * h3
            uz = d0 * h0 + d1 * h1 + d2 * h2 + d3 * h3
            vz = u0 * h[b + 20 * HS] + u1 * h[b + 21 * HS] + u2 * h[b + 22 * HS] + u3 * h[b + 23 * HS]
            nx = uy * vz - uz * vy
            ny = uz * vx - ux * vz
            nz = ux * vy - uy * vx
            length = np.sqrt(nx * nx + ny * ny + nz * nz)
            if displaced:
                k = d[b] / length
                x[b] = px + k * nx
                x[RS + b] = py + k * ny
                x[2 * RS + b] = pz + k * nz
            else:
                x[b] = px
                x[RS + b] = py
                x[2 * RS + b] = pz
                x[3 * RS + b] = nx / length
                x[4 * RS + b] = ny / length
                x[5 * RS + b] = nz / length


@njit(**_JIT)
def _dense_patch(buf, pts, f, support, lo, hi, dense, at, rows, r0, r1, quantities):
    """Positions (and d/du, d/dv when ``quantities == 3``) of samples ``r0:r1`` of one dense patch into
    ``buf[(3 q + c) RS + r]``, four control points per pass over the buffer."""
    n = r1 - r0
    x = buf[r0:]
    for q in range(3 * quantities):
        xq = x[q * RS:]
        for r in range(n):
            xq[r] = 0.0
    stride = 3 * rows
    count = hi - lo
    k = 0
    while k < count:
        m = min(4, count - k)
        p0 = support[lo + k]
        p1 = support[lo + k + 1] if m > 1 else p0
        p2 = support[lo + k + 2] if m > 2 else p0
        p3 = support[lo + k + 3] if m > 3 else p0
        x0, y0, z0 = pts[f, p0, 0], pts[f, p0, 1], pts[f, p0, 2]
        x1, y1, z1 = (pts[f, p1, 0], pts[f, p1, 1], pts[f, p1, 2]) if m > 1 else (0.0, 0.0, 0.0)
        x2, y2, z2 = (pts[f, p2, 0], pts[f, p2, 1], pts[f, p2, 2]) if m > 2 else (0.0, 0.0, 0.0)
        x3, y3, z3 = (pts[f, p3, 0], pts[f, p3, 1], pts[f, p3, 2]) if m > 3 else (0.0, 0.0, 0.0)
        w1 = stride if m > 1 else 0  # a missing point reads point 0's weights, times 0
        w2 = 2 * stride if m > 2 else 0
        w3 = 3 * stride if m > 3 else 0
        for q in range(quantities):
            ow = at + k * stride + q * rows + r0
            c0, c1, c2, c3 = dense[ow:], dense[ow + w1:], dense[ow + w2:], dense[ow + w3:]
            xq = x[3 * q * RS:]
            for r in range(n):
                a0, a1, a2, a3 = c0[r], c1[r], c2[r], c3[r]
                xq[r] += x0 * a0 + x1 * a1 + x2 * a2 + x3 * a3
                xq[RS + r] += y0 * a0 + y1 * a1 + y2 * a2 + y3 * a3
                xq[2 * RS + r] += z0 * a0 + z1 * a1 + z2 * a2 + z3 * a3
        k += m


@njit(**_JIT)
def _dense_surface(buf, disp, r0, r1, displaced):
    """From ``buf[(3 q + c) RS + r]`` (positions, d/du, d/dv) of samples ``r0:r1``: ``T + d n`` in place of
    the positions (``displaced``), or the unit normals in place of d/du."""
    x = buf[r0:]
    d = disp[r0:]
    for r in range(r1 - r0):
        ux, uy, uz = x[3 * RS + r], x[4 * RS + r], x[5 * RS + r]
        vx, vy, vz = x[6 * RS + r], x[7 * RS + r], x[8 * RS + r]
        nx = uy * vz - uz * vy
        ny = uz * vx - ux * vz
        nz = ux * vy - uy * vx
        length = np.sqrt(nx * nx + ny * ny + nz * nz)
        if displaced:
            k = d[r] / length
            x[r] = x[r] + k * nx
            x[RS + r] = x[RS + r] + k * ny
            x[2 * RS + r] = x[2 * RS + r] + k * nz
        else:
            x[3 * RS + r] = nx / length
            x[4 * RS + r] = ny / length
            x[5 * RS + r] = nz / length


@njit(**_JIT)
def evaluate_patches(out, normals, mode, pts, kind, first, size, box, item, bases, grid, support_ptr, support,
                     dense_ptr, dense, dest, base, part_ptr, part_group, part_col, group_offset, group_stride,
                     group_count, rows, weights):
    """Fill ``out (F, N, 3)`` (and ``normals (F, N, 3)`` in :data:`MODE_NORMALS`) for the level points
    ``pts (F, P, 3)`` (:func:`level_points`), in the dtype of ``out``. Patches of at most :data:`RS` samples
    and :data:`HS` a side.

    Displacement (:data:`MODE_DISPLACED`): ``d = base[f or 0] + sum_g sum_e weights[f, g, e] rows_g[e]`` on
    each patch, with per patch ``i`` its parts ``part_ptr[i]:part_ptr[i + 1]``: group ``part_group``, whose
    rows ``(group_count[g], group_stride[g])`` start at ``rows[group_offset[g]]``, read from column
    ``part_col`` on; ``base (1 or F, M)``. Zero weights are skipped. Patches are the outer loop, poses the
    inner one: a patch's operator and displacement rows are read from memory once per call.
    """
    dt = out.dtype
    f_count = pts.shape[0]
    buf = np.zeros(9 * RS, dtype=dt)
    disp = np.zeros(RS, dtype=dt)
    h = np.zeros(24 * HS, dtype=dt)
    tangents = mode != MODE_POSITIONS
    quantities = 3 if tangents else 1
    shared_base = base.shape[0] == 1
    for i in range(len(kind)):
        s = size[i]
        m0 = first[i]
        a0, a1, b0, b1 = box[i, 0], box[i, 1], box[i, 2], box[i, 3]
        if a1 <= a0:
            continue
        r0 = a0 * s + b0  # the samples spanned by the box's rows
        r1 = (a1 - 1) * s + b1
        for f in range(f_count):
            if mode == MODE_DISPLACED:
                n = r1 - r0
                dd = disp[r0:]
                bb = base[0 if shared_base else f, m0 + r0:]
                for r in range(n):
                    dd[r] = bb[r]
                for t in range(part_ptr[i], part_ptr[i + 1]):
                    g = part_group[t]
                    at = group_offset[g] + part_col[t] + r0
                    stride = group_stride[g]
                    for e in range(group_count[g]):
                        w = weights[f, g, e]
                        if w != 0.0:
                            src = rows[at + e * stride:]
                            for r in range(n):
                                dd[r] += w * src[r]
            if kind[i] == 0:
                ids = grid[item[i]]
                basis, deriv = bases[s, 0], bases[s, 1]
                _collapse_v(h, pts, f, ids, basis, deriv, b0, b1 - b0, tangents)
                if mode == MODE_POSITIONS:
                    _bspline_positions(buf, h, basis, s, a0, a1, b0, b1 - b0)
                else:
                    _bspline_surface(buf, h, disp, basis, deriv, s, a0, a1, b0, b1 - b0, mode == MODE_DISPLACED)
            else:
                j = item[i]
                _dense_patch(buf, pts, f, support, support_ptr[j], support_ptr[j + 1], dense, dense_ptr[j], s * s,
                             r0, r1, quantities)
                if mode != MODE_POSITIONS:
                    _dense_surface(buf, disp, r0, r1, mode == MODE_DISPLACED)
            for r in range(r0, r1):
                v = dest[m0 + r]
                if v >= 0:
                    out[f, v, 0] = buf[r]
                    out[f, v, 1] = buf[RS + r]
                    out[f, v, 2] = buf[2 * RS + r]
                    if mode == MODE_NORMALS:
                        normals[f, v, 0] = buf[3 * RS + r]
                        normals[f, v, 1] = buf[4 * RS + r]
                        normals[f, v, 2] = buf[5 * RS + r]


# ----------------------------------------------------------------------------------------------
# The pose-dependent inputs: the posed cage and the k-NN pose weights, for F poses at once. These follow
# pipeline.core.kinematics.frames, pipeline.core.cage.skinning_transforms, pipeline.core.skinning.dual_quaternion
# and pipeline.core.posespace (dataset_features, mirror_features, pose_distances, knn_weights) operation by
# operation in float64, without fast math (the great-arc distance of a pose to itself must stay exactly 0);
# tests/test_body.py checks them against those.

_EXACT = {"cache": True, "error_model": "numpy", "boundscheck": False, "nogil": True}


@njit(**_EXACT)
def _matrix_to_quat(m00, m01, m02, m10, m11, m12, m20, m21, m22):
    """Shepperd's method, canonical (as ``rotations.matrix_to_quat``)."""
    trace = m00 + m11 + m22
    pivot = 0
    best = trace
    if m00 > best:
        pivot, best = 1, m00
    if m11 > best:
        pivot, best = 2, m11
    if m22 > best:
        pivot = 3
    if pivot == 0:
        w, x, y, z = 1 + trace, m21 - m12, m02 - m20, m10 - m01
    elif pivot == 1:
        w, x, y, z = m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20
    elif pivot == 2:
        w, x, y, z = m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21
    else:
        w, x, y, z = m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22
    norm = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    return w, x, y, z


@njit(**_EXACT)
def pose_cages(parents, bone_translations, rotations, base_translation, bind, points, joints, weights, pivot):
    """``(F, C, 3)`` the control points in ``F`` poses: the joints' world frames from ``rotations (F, J, 4)``
    (relative to the parent, ``w, x, y, z``) and ``base_translation (F, 3)``, each joint's motion
    ``F_j B_j^-1`` from the ``bind (J, 4, 4)`` frames, and dual-quaternion skinning of the bind-pose ``points
    (C, 3)`` with influences ``joints``/``weights (C, K)`` (weight 0: unused slot), each point's dual
    quaternions aligned to the hemisphere of its dominant joint ``pivot (C,)``."""
    f_count, j_count = rotations.shape[0], rotations.shape[1]
    c_count, k_count = joints.shape[0], joints.shape[1]
    out = np.empty((f_count, c_count, 3))
    world = np.empty((j_count, 3, 3))
    origin = np.empty((j_count, 3))
    dq = np.empty((j_count, 8))
    local = np.empty((3, 3))
    for f in range(f_count):
        for j in range(j_count):
            w, x, y, z = rotations[f, j, 0], rotations[f, j, 1], rotations[f, j, 2], rotations[f, j, 3]
            norm = np.sqrt(w * w + x * x + y * y + z * z)
            w, x, y, z = w / norm, x / norm, y / norm, z / norm
            xx, yy, zz = x * x, y * y, z * z
            xy, xz, yz = x * y, x * z, y * z
            wx, wy, wz = w * x, w * y, w * z
            local[0, 0], local[0, 1], local[0, 2] = 1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)
            local[1, 0], local[1, 1], local[1, 2] = 2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)
            local[2, 0], local[2, 1], local[2, 2] = 2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)
            p = parents[j]
            if p < 0:
                for a in range(3):
                    origin[j, a] = base_translation[f, a]
                    for b in range(3):
                        world[j, a, b] = local[a, b]
            else:
                for a in range(3):
                    t = origin[p, a]
                    for b in range(3):
                        t += world[p, a, b] * bone_translations[j, b]
                        s = 0.0
                        for c in range(3):
                            s += world[p, a, c] * local[c, b]
                        world[j, a, b] = s
                    origin[j, a] = t
        for j in range(j_count):
            # S_j = F_j B_j^-1 = (R_F R_B^T, t_F - R_S t_B) as a unit dual quaternion (q, t q / 2).
            m = np.empty((3, 3))
            for a in range(3):
                for b in range(3):
                    s = 0.0
                    for c in range(3):
                        s += world[j, a, c] * bind[j, b, c]
                    m[a, b] = s
            tx = origin[j, 0] - (m[0, 0] * bind[j, 0, 3] + m[0, 1] * bind[j, 1, 3] + m[0, 2] * bind[j, 2, 3])
            ty = origin[j, 1] - (m[1, 0] * bind[j, 0, 3] + m[1, 1] * bind[j, 1, 3] + m[1, 2] * bind[j, 2, 3])
            tz = origin[j, 2] - (m[2, 0] * bind[j, 0, 3] + m[2, 1] * bind[j, 1, 3] + m[2, 2] * bind[j, 2, 3])
            w, x, y, z = _matrix_to_quat(m[0, 0], m[0, 1], m[0, 2], m[1, 0], m[1, 1], m[1, 2], m[2, 0], m[2, 1],
                                         m[2, 2])
            norm = np.sqrt(w * w + x * x + y * y + z * z)
            w, x, y, z = w / norm, x / norm, y / norm, z / norm
            dq[j, 0], dq[j, 1], dq[j, 2], dq[j, 3] = w, x, y, z
            dq[j, 4] = 0.5 * (0.0 * w - tx * x - ty * y - tz * z)
            dq[j, 5] = 0.5 * (0.0 * x + tx * w + ty * z - tz * y)
            dq[j, 6] = 0.5 * (0.0 * y - tx * z + ty * w + tz * x)
            dq[j, 7] = 0.5 * (0.0 * z + tx * y - ty * x + tz * w)
        for i in range(c_count):
            b = np.zeros(8)
            q = pivot[i]
            for k in range(k_count):
                wk = weights[i, k]
                if wk == 0.0:
                    continue
                j = joints[i, k]
                dot = dq[j, 0] * dq[q, 0] + dq[j, 1] * dq[q, 1] + dq[j, 2] * dq[q, 2] + dq[j, 3] * dq[q, 3]
                if dot < 0.0:
                    wk = -wk
                for a in range(8):
                    b[a] += wk * dq[j, a]
            norm = np.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2] + b[3] * b[3])
            w0, vx, vy, vz = b[0] / norm, b[1] / norm, b[2] / norm, b[3] / norm
            we, ex, ey, ez = b[4] / norm, b[5] / norm, b[6] / norm, b[7] / norm
            tx = 2.0 * (w0 * ex - we * vx + (vy * ez - vz * ey))
            ty = 2.0 * (w0 * ey - we * vy + (vz * ex - vx * ez))
            tz = 2.0 * (w0 * ez - we * vz + (vx * ey - vy * ex))
            px, py, pz = points[i, 0], points[i, 1], points[i, 2]
            cx = 2.0 * (vy * pz - vz * py)
            cy = 2.0 * (vz * px - vx * pz)
            cz = 2.0 * (vx * py - vy * px)
            out[f, i, 0] = px + w0 * cx + (vy * cz - vz * cy) + tx
            out[f, i, 1] = py + w0 * cy + (vz * cx - vx * cz) + ty
            out[f, i, 2] = pz + w0 * cz + (vx * cy - vy * cx) + tz
    return out


@njit(**_EXACT)
def knn_pose_weights(out, rotations, angles, quat_cols, angle_cols, mirrored, example_quats, example_angles,
                     example_count, excluded, keep, k):
    """The eq. 5 weights of ``F`` poses for ``G`` groups into ``out (F, G, E)`` (the columns ``keep[g, :]`` of
    each group's examples; ``-1`` pads), as ``PosableBody.pose_weights`` with ``method="knn"`` (``k`` nearest).

    Group ``g`` compares the ball joints ``quat_cols[g]`` (great arcs of the canonical, for ``mirrored[g]``
    mirrored, quaternions of ``rotations (F, J, 4)``) and the axis joints ``angle_cols[g]`` (wrapped angle
    differences of ``angles (F, J)``), ``-1`` padded, with its ``example_count[g]`` examples' features
    ``example_quats (G, E, 2, 4)``, ``example_angles (G, E, 3)``; ``excluded[g]`` (or -1) gets no weight."""
    f_count = rotations.shape[0]
    g_count = quat_cols.shape[0]
    e_max = example_quats.shape[1]
    d = np.empty(e_max)
    srt = np.empty(e_max)
    u = np.empty(e_max)
    qf = np.empty((quat_cols.shape[1], 4))
    for f in range(f_count):
        for g in range(g_count):
            nq = 0
            for c in range(quat_cols.shape[1]):
                j = quat_cols[g, c]
                if j < 0:
                    break
                w, x, y, z = rotations[f, j, 0], rotations[f, j, 1], rotations[f, j, 2], rotations[f, j, 3]
                norm = np.sqrt(w * w + x * x + y * y + z * z)  # canonical (PoseFeatures)
                w, x, y, z = w / norm, x / norm, y / norm, z / norm
                if w < 0.0:
                    w, x, y, z = -w, -x, -y, -z
                if mirrored[g]:  # mirror_features: (w, x, -y, -z), canonical again
                    y, z = -y, -z
                    norm = np.sqrt(w * w + x * x + y * y + z * z)
                    w, x, y, z = w / norm, x / norm, y / norm, z / norm
                    if w < 0.0:
                        w, x, y, z = -w, -x, -y, -z
                qf[c, 0], qf[c, 1], qf[c, 2], qf[c, 3] = w, x, y, z
                nq += 1
            n = example_count[g]
            for e in range(n):
                sq = 0.0
                for c in range(nq):
                    aw, ax, ay, az = qf[c, 0], qf[c, 1], qf[c, 2], qf[c, 3]
                    bw, bx = example_quats[g, e, c, 0], example_quats[g, e, c, 1]
                    by, bz = example_quats[g, e, c, 2], example_quats[g, e, c, 3]
                    sx = (aw * bx - ax * bw) + (az * by - ay * bz)
                    sy = (aw * by - ay * bw) + (ax * bz - az * bx)
                    sz = (aw * bz - az * bw) + (ay * bx - ax * by)
                    arc = np.arctan2(np.sqrt(sx * sx + sy * sy + sz * sz), abs(aw * bw + ax * bx + ay * by + az * bz))
                    sq += arc * arc
                for c in range(angle_cols.shape[1]):
                    j = angle_cols[g, c]
                    if j < 0:
                        break
                    diff = angles[f, j] - example_angles[g, e, c]
                    wrapped = np.remainder(diff + np.pi, 2.0 * np.pi) - np.pi
                    sq += wrapped * wrapped
                d[e] = np.sqrt(sq)
            if excluded[g] >= 0:
                d[excluded[g]] = np.inf
            # eq. 5 (posespace.knn_weights): D_t the (k+1)-th smallest distance, ratios D_min / D.
            d_min = np.inf
            for e in range(n):
                d_min = min(d_min, d[e])
                srt[e] = d[e]
            if n > k:
                srt[:n].sort()
                d_t = srt[k]
            else:
                d_t = np.inf
            total = 0.0
            for e in range(n):
                ratio = d_min / d[e] if d[e] > 0.0 else 1.0
                offset = d_min / d_t if d_min > 0.0 else 0.0
                u[e] = max(ratio - offset, 0.0)
                total += u[e]
            if total == 0.0:
                for e in range(n):
                    u[e] = 1.0 if d[e] == d_min else 0.0
                    total += u[e]
            for c in range(keep.shape[1]):
                e = keep[g, c]
                out[f, g, c] = u[e] / total if e >= 0 else 0.0


__all__ = ["FASTMATH", "HS", "MODE_DISPLACED", "MODE_NORMALS", "MODE_POSITIONS", "RS", "evaluate_patches",
           "knn_pose_weights", "level_points", "pose_cages"]
