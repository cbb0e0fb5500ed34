"""Closest points on triangle meshes: distances from samples to a surface (evaluation, tests).

Pure numpy/scipy. Candidate triangles come from a k-d tree over triangle centroids; the exact
point-triangle closest point is Ericson's region test (Real-Time Collision Detection, 5.1.5),
vectorised.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree


def closest_on_triangles(points: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64],
                         c: NDArray[np.float64]) -> NDArray[np.float64]:
    """The point of triangle ``(a, b, c)`` closest to ``p``, row by row; all arrays ``(N, 3)``."""
    p = points
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v_in, w_in = vb / denom, vc / denom
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    out = a + v_in[:, None] * ab + w_in[:, None] * ac  # interior by default
    # Regions in reverse priority, so the first matching test of Ericson's order wins.
    cases = [
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + t_bc[:, None] * (c - b)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + t_ac[:, None] * ac),
        ((d6 >= 0) & (d5 <= d6), c),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + t_ab[:, None] * ab),
        ((d3 >= 0) & (d4 <= d3), b),
        ((d1 <= 0) & (d2 <= 0), a),
    ]
    for mask, value in cases:
        out = np.where(mask[:, None], value, out)
    return out


class MeshProximity:
    """Closest points on one triangle mesh, for many queries: a k-d tree over triangle centroids, built once.

    ``vertices (V, 3)`` metres, ``triangles (T, 3)``; ``candidates``: how many nearest-centroid triangles each
    query tests exactly, which is exact whenever triangles are small compared with the distances measured.
    """

    def __init__(self, vertices: NDArray[np.float64], triangles: NDArray[np.int64], candidates: int = 16) -> None:
        self.corners = np.asarray(vertices, dtype=np.float64)[np.asarray(triangles)]
        self.tree = cKDTree(self.corners.mean(axis=1))
        self.k = min(candidates, len(self.corners))

    def closest(self, points: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """``(closest points (N, 3), their triangle (N,))`` for ``points (N, 3)``."""
        p = np.asarray(points, dtype=np.float64)
        _, near = self.tree.query(p, k=self.k)
        near = near.reshape(len(p), self.k)
        best = np.full(len(p), np.inf)
        point = np.zeros_like(p)
        which = np.full(len(p), -1, dtype=np.int64)
        for j in range(self.k):
            t = near[:, j]
            q = closest_on_triangles(p, self.corners[t, 0], self.corners[t, 1], self.corners[t, 2])
            d = np.linalg.norm(p - q, axis=1)
            better = d < best
            best[better], point[better], which[better] = d[better], q[better], t[better]
        return point, which

    def distance(self, points: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """``(distance (N,) metres, nearest triangle (N,))`` for ``points (N, 3)``."""
        p = np.asarray(points, dtype=np.float64)
        q, which = self.closest(p)
        return np.linalg.norm(p - q, axis=1), which


def distance_to_mesh(points: NDArray[np.float64], vertices: NDArray[np.float64], triangles: NDArray[np.int64],
                     candidates: int = 16) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Distance from each point ``(N, 3)`` to a triangle mesh, and the nearest triangle ``(N,)``
    (:class:`MeshProximity`, for one batch of queries)."""
    return MeshProximity(vertices, triangles, candidates).distance(points)
