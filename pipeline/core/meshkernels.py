"""Compiled kernels of the bake's per-frame mesh work (:func:`pipeline.stages.bake.evaluate_chunk`), pure
functions on arrays.

:func:`bake_frame` turns one frame of the posable body's render surface (float64 points, as
:meth:`pipeline.body.model.PosableBody.evaluate_many` gives them) into what a chunk stores: the points rounded to
float32, their area-weighted unit vertex normals (a quad's area vector is the cross product of its diagonals, as
:func:`pipeline.core.meshnormals.vertex_normals`) rounded to float32, and the frame's extent, in two passes over
the mesh and no temporary array but one ``(N, 3)`` accumulator.

The arithmetic is the sparse-operator numpy formula's (``incidence @ cross(diagonal_02 @ x, diagonal_13 @ x)``
normalised by ``sqrt(einsum("ij,ij->i", n, n))``) to the bit: the same float64 operations in the same order, so a
chunk's bytes are the ones that formula gives. In particular a diagonal is summed as scipy's CSR product sums it
(from 0, the smaller vertex index first), a vertex's normal is summed from 0 over its faces in face order, and its
squared length is ``(x*x + z*z) + y*y``, the order numpy's vectorised ``einsum`` sums three terms in. Plain IEEE
arithmetic (no fast math, no FP contraction), compiled on first use and cached on disk (``cache=True``),
single-threaded, the GIL released.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_JIT = {"cache": True, "error_model": "numpy", "boundscheck": False, "nogil": True}


@njit(**_JIT)
def _diagonal(points, a, b, k):
    """``points[b, k] - points[a, k]`` summed as a CSR row with ``-1`` at column ``a`` and ``+1`` at ``b`` sums it,
    from 0: ``(0 - x_a) + x_b`` (or ``(0 + x_b) - x_a`` when ``b < a``: the same value, signed zeros included)."""
    return (0.0 - points[a, k]) + points[b, k]


@njit(**_JIT)
def bake_frame(points, faces, out_points, out_normals, extent, accumulator):
    """One frame: ``out_points (N, 3)`` float32 the ``points (N, 3)`` float64 rounded; ``out_normals (N, 3)``
    float32 their area-weighted unit vertex normals over the quads ``faces (F, 4)`` (a zero normal where no face
    has a vertex; pass a ``(0, 3)`` array to skip the normals); ``extent (2, 3)`` float32 the minimum and maximum
    of ``out_points``. ``accumulator (N, 3)`` float64 scratch."""
    n_points = points.shape[0]
    lo0 = lo1 = lo2 = np.float32(np.inf)
    hi0 = hi1 = hi2 = np.float32(-np.inf)
    for v in range(n_points):
        x = np.float32(points[v, 0])
        y = np.float32(points[v, 1])
        z = np.float32(points[v, 2])
        out_points[v, 0] = x
        out_points[v, 1] = y
        out_points[v, 2] = z
        lo0 = min(lo0, x)
        lo1 = min(lo1, y)
        lo2 = min(lo2, z)
        hi0 = max(hi0, x)
        hi1 = max(hi1, y)
        hi2 = max(hi2, z)
    extent[0, 0] = lo0
    extent[0, 1] = lo1
    extent[0, 2] = lo2
    extent[1, 0] = hi0
    extent[1, 1] = hi1
    extent[1, 2] = hi2
    if out_normals.shape[0] == 0:
        return
    accumulator[:] = 0.0
    for f in range(faces.shape[0]):
        i0 = faces[f, 0]
        i1 = faces[f, 1]
        i2 = faces[f, 2]
        i3 = faces[f, 3]
        a0 = _diagonal(points, i0, i2, 0)
        a1 = _diagonal(points, i0, i2, 1)
        a2 = _diagonal(points, i0, i2, 2)
        b0 = _diagonal(points, i1, i3, 0)
        b1 = _diagonal(points, i1, i3, 1)
        b2 = _diagonal(points, i1, i3, 2)
        c0 = a1 * b2 - a2 * b1
        c1 = a2 * b0 - a0 * b2
        c2 = a0 * b1 - a1 * b0
        for c in range(4):
            v = faces[f, c]
            accumulator[v, 0] += c0
            accumulator[v, 1] += c1
            accumulator[v, 2] += c2
    for v in range(n_points):
        n0 = accumulator[v, 0]
        n1 = accumulator[v, 1]
        n2 = accumulator[v, 2]
        length = np.sqrt((n0 * n0 + n2 * n2) + n1 * n1)
        if length == 0.0:
            length = np.inf  # a point no quad uses: a zero normal, never NaN
        out_normals[v, 0] = np.float32(n0 / length)
        out_normals[v, 1] = np.float32(n1 / length)
        out_normals[v, 2] = np.float32(n2 / length)
