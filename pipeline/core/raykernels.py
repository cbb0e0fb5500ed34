"""Compiled per-ray kernels of :mod:`pipeline.core.raycast` and :mod:`pipeline.core.displacement`, pure
functions on arrays.

Embree answers a batch of rays in float32 (:mod:`pipeline.core.raycast`, "Precision"); what follows it, per ray,
is a handful of dot products with the hit triangle: the float64 re-intersection with that triangle's plane
(:func:`refined_hits`), and for displacement casting the facing test and the choice of the nearer of the two
rays from a sample (:func:`nearer_valid_hits`). Written as numpy, each of those steps is a gather of the hit
triangles' normals and corners and a pass over the whole batch, about as long as Embree's own traversal of these
short rays; one loop per ray keeps the triangle's data in registers. Plain IEEE arithmetic in program order (no
fast math): distances equal the numpy formulas' to 1e-15 m (numpy's einsum pairs the three products
differently), the choice of hits exactly (tests/test_raycast_kernels.py). Compiled on first use and cached on
disk; the GIL is released.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@numba.njit(cache=True, nogil=True)
def _refine(prim, geom, tfar, origins, directions, lo, normals, v0, t, triangle):  # pragma: no cover - compiled
    for i in range(prim.shape[0]):
        if geom[i] < 0:
            t[i] = np.inf
            triangle[i] = -1
            continue
        f = prim[i]
        triangle[i] = f
        nx, ny, nz = normals[f, 0], normals[f, 1], normals[f, 2]
        denom = nx * directions[i, 0] + ny * directions[i, 1] + nz * directions[i, 2]
        if denom != 0.0:
            num = (nx * (v0[f, 0] - origins[i, 0]) + ny * (v0[f, 1] - origins[i, 1])
                   + nz * (v0[f, 2] - origins[i, 2]))
            t[i] = num / denom
        else:  # grazing: float64 disagrees with Embree's float32; keep Embree's distance
            t[i] = lo[i] + np.float64(tfar[i])


def refined_hits(prim: NDArray[np.int32], geom: NDArray[np.int32], tfar: NDArray[np.float32], origins: Array,
                 directions: Array, t_min: Array, normals: Array, v0: Array) -> tuple[Array, NDArray[np.int64]]:
    """Embree's first hits re-intersected in float64 with the hit triangles' planes.

    Parameters
    ----------
    prim, geom, tfar : (N,) Embree's answer (``primID``, ``geomID`` < 0 for a miss, float32 ``tfar``
        measured from the ray moved forward by ``t_min``).
    origins, directions : (N, 3) float64, the rays as given (not moved).
    t_min : (N,) float64, the offset Embree's rays were moved by.
    normals, v0 : (T, 3) float64, unit face normals and first corners of the triangles.

    Returns
    -------
    t : (N,) float64 ray parameter on the hit triangle's plane (``inf`` for a miss; Embree's distance plus
        ``t_min`` where the ray is parallel to that plane in float64).
    triangle : (N,) int64 hit triangle, -1 for a miss.
    """
    t = np.empty(len(prim))
    triangle = np.empty(len(prim), dtype=np.int64)
    _refine(prim, geom, tfar, origins, directions, t_min, normals, v0, t, triangle)
    return t, triangle


@numba.njit(cache=True, nogil=True)
def _nearer(t_plus, tri_plus, t_minus, tri_minus, unit, normals, limit, min_cos, d, triangle):  # pragma: no cover
    for i in range(t_plus.shape[0]):
        best = np.inf
        d[i] = np.nan
        triangle[i] = -1
        for side in range(2):
            f = tri_plus[i] if side == 0 else tri_minus[i]
            if f < 0:
                continue
            # float64 re-intersection may move t a hair past t_max or below 0 (raycast's docstring).
            t = abs(t_plus[i] if side == 0 else t_minus[i])
            # Both rays' hits must face the template normal's way (not the ray's): the scan's outside.
            facing = normals[f, 0] * unit[i, 0] + normals[f, 1] * unit[i, 1] + normals[f, 2] * unit[i, 2]
            if t <= limit[i] and facing > min_cos and t < best:  # ties keep the +n hit, which comes first
                best = t
                d[i] = t if side == 0 else -t
                triangle[i] = f


@numba.njit(cache=True, nogil=True)
def _reach(t_plus, tri_plus, unit, normals, limit, min_cos, slack, reach):  # pragma: no cover - compiled
    for i in range(t_plus.shape[0]):
        reach[i] = limit[i]
        f = tri_plus[i]
        if f < 0:
            continue
        t = abs(t_plus[i])
        facing = normals[f, 0] * unit[i, 0] + normals[f, 1] * unit[i, 1] + normals[f, 2] * unit[i, 2]
        if t <= limit[i] and facing > min_cos:
            reach[i] = min(limit[i], t * (1.0 + slack) + slack)


def minus_reach(t_plus: Array, tri_plus: NDArray[np.int64], unit: Array, normals: Array, limit: Array,
                min_facing_cosine: float) -> Array:
    """``(N,)`` metres: how far each ``-n`` ray must go once its ``+n`` ray is known (the closest-hit cut).

    Where the ``+n`` hit is valid (:func:`nearer_valid_hits`' rule) a ``-n`` hit beyond it cannot win, so the
    ``-n`` ray stops there (widened by a relative and absolute ``1e-6``, more than Embree's float32 error, so a
    near tie is still decided in float64); elsewhere it goes to ``limit``. The answer of
    :func:`nearer_valid_hits` is the same as with the full-length ray; the ``-n`` traversal is shorter.
    Arguments as there.
    """
    reach = np.empty(len(t_plus))
    _reach(t_plus, tri_plus, unit, normals, limit, float(min_facing_cosine), 1e-6, reach)
    return reach


def nearer_valid_hits(t_plus: Array, tri_plus: NDArray[np.int64], t_minus: Array, tri_minus: NDArray[np.int64],
                      unit: Array, normals: Array, limit: Array, min_facing_cosine: float
                      ) -> tuple[Array, NDArray[np.int64]]:
    """The signed displacement of each sample from its ``+n`` and ``-n`` first hits (§4.1, Fig. 4(a)).

    A hit is valid when ``|t| <= limit`` and the hit triangle's normal dotted with the sample's unit normal
    exceeds ``min_facing_cosine``; the nearer valid hit wins, the ``+n`` one on a tie.

    Parameters
    ----------
    t_plus, tri_plus, t_minus, tri_minus : (N,) the two rays' :func:`refined_hits`.
    unit : (N, 3) float64 unit template normals; normals : (T, 3) the scan's unit face normals.
    limit : (N,) float64 metres.

    Returns
    -------
    d : (N,) float64 metres along ``unit`` (NaN for a hole); triangle : (N,) int64 (-1 for a hole).
    """
    d = np.empty(len(t_plus))
    triangle = np.empty(len(t_plus), dtype=np.int64)
    _nearer(t_plus, tri_plus, t_minus, tri_minus, unit, normals, limit, float(min_facing_cosine), d, triangle)
    return d, triangle
