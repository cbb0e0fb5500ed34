"""Ray casting against a triangle mesh: Embree for the search, float64 for the answer.

:class:`RayCaster` builds an Embree BVH once from ``(V, 3)`` vertices and ``(T, 3)`` triangles and
answers batches of rays: the first hit (:meth:`RayCaster.first_hits`) or whether anything is hit
at all (:meth:`RayCaster.occluded`). It is used by the virtual scanner (laser and camera rays), by
the renderer, and for displacement ray casting (§4.2).

Precision. Embree stores the mesh and traverses rays in float32, so its hit distance and even
its choice of triangle are only good to about ``6e-8`` times the coordinates' magnitude (~1e-7 m
for a body a metre from the origin). Two consequences:

* The answer is recomputed in float64: the distance ``t`` is re-intersected with the plane of
  the triangle Embree reported, using the float64 vertices, so ``origin + t * direction`` lies on
  that triangle's plane to ~1e-12 m and inside the triangle to within Embree's float32 error
  (barycentric coordinates may be ~1e-7 outside [0, 1] at an edge). Normals and barycentric
  coordinates come from the float64 triangle (:attr:`RayCaster.face_normals`,
  :meth:`RayCaster.barycentric`).
* A secondary ray that starts on the surface (a camera ray from a laser spot, a shadow ray) may
  hit its own triangle again at ``t ~ 1e-7``. Pass ``t_min`` (:data:`SURFACE_EPSILON`, 1e-5 m, is
  ample at body scale): the origin is moved by ``t_min`` along the ray before it goes to Embree,
  so hits closer than ``t_min`` are never reported. Likewise end a ray that must stop short of a
  surface (a camera) ``t_min`` before it.

Distances are ray parameters: metres when the directions are unit vectors.
"""

from __future__ import annotations

import numpy as np
from embreex import mesh_construction, rtcore_scene
from numpy.typing import ArrayLike, NDArray

from pipeline.core.raykernels import refined_hits

SURFACE_EPSILON = 1e-5
"""Metres. A safe ``t_min`` for rays leaving a surface of body scale (about 100 times Embree's
float32 resolution at 1 m from the origin, well below the 0.5 mm scanner noise)."""

# embreex's own "no limit" ray length; an unbounded t_max is clamped to it.
_EMBREE_FAR = 1e37


def _as_rays(origins: ArrayLike, directions: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != 3:
        raise ValueError(f"origins must have shape (N, 3), got {o.shape}")
    if d.shape != o.shape:
        raise ValueError(f"directions must have the shape of origins {o.shape}, got {d.shape}")
    if not (np.isfinite(o).all() and np.isfinite(d).all()):
        raise ValueError("origins and directions must be finite")
    return o, d


def _per_ray(value: ArrayLike, n: int, name: str) -> NDArray[np.float64]:
    v = np.broadcast_to(np.asarray(value, dtype=np.float64), (n,))
    if np.isnan(v).any():
        raise ValueError(f"{name} must not be NaN")
    return v


class RayCaster:
    """First-hit and occlusion queries on one triangle mesh (built once, queried many times).

    Parameters
    ----------
    vertices : (V, 3) float, metres.
    triangles : (T, 3) int, indices into ``vertices``; the winding defines :attr:`face_normals`.
    robust : Embree's watertight traversal (``RTC_SCENE_FLAG_ROBUST``): a ray aimed exactly at an edge shared by
        two triangles cannot slip through between them. The scanner's laser rays need it (a leak there is a
        spot on the far side of the body); without it traversal runs faster, which suits rays whose
        rare leak costs one sample of a hole-filled field (displacement casting).

    The arrays are copied (float64 and int64), so later changes by the caller do not affect the
    caster. Degenerate (zero-area) triangles are allowed: Embree never reports them.
    """

    def __init__(self, vertices: ArrayLike, triangles: ArrayLike, robust: bool = True) -> None:
        v = np.array(vertices, dtype=np.float64)
        f = np.array(triangles, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"triangles must have shape (T, 3), got {f.shape}")
        if len(f) == 0:
            raise ValueError("triangles must not be empty")
        if not np.isfinite(v).all():
            raise ValueError("vertices must be finite")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"triangles index outside [0, {len(v)})")
        v.flags.writeable = False
        f.flags.writeable = False
        self.vertices: NDArray[np.float64] = v
        self.triangles: NDArray[np.int64] = f
        corners = v[f]
        self._v0 = corners[:, 0]
        self._e1 = corners[:, 1] - corners[:, 0]
        self._e2 = corners[:, 2] - corners[:, 0]
        cross = np.cross(self._e1, self._e2)
        length = np.linalg.norm(cross, axis=1)
        normals = np.divide(cross, length[:, None], out=np.zeros_like(cross), where=length[:, None] > 0)
        normals.flags.writeable = False
        self.face_normals: NDArray[np.float64] = normals
        """(T, 3) float64 unit geometric normals, right-handed in the triangle's winding (zero for
        degenerate triangles)."""
        self.robust = bool(robust)
        self._scene = rtcore_scene.EmbreeScene(robust=self.robust)
        self._mesh = mesh_construction.TriangleMesh(self._scene, v.astype(np.float32), f.astype(np.int32))

    def _embree(
        self,
        origins: ArrayLike,
        directions: ArrayLike,
        t_max: ArrayLike,
        t_min: ArrayLike,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], dict[str, np.ndarray]]:
        """Validate a batch and hand Embree the rays moved forward by ``t_min``."""
        o, d = _as_rays(origins, directions)
        n = len(o)
        lo = _per_ray(t_min, n, "t_min")
        hi = _per_ray(t_max, n, "t_max")
        if (lo < 0).any() or (hi < lo).any():
            raise ValueError("need 0 <= t_min <= t_max for every ray")
        rays = {
            "vec_origins": (o + lo[:, None] * d if lo.any() else o).astype(np.float32),
            "vec_directions": d.astype(np.float32),
            "dists": np.minimum(hi - lo, _EMBREE_FAR).astype(np.float32),
        }
        return o, d, lo, rays

    def first_hits(
        self,
        origins: ArrayLike,
        directions: ArrayLike,
        t_max: ArrayLike = np.inf,
        t_min: ArrayLike = 0.0,
    ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """The nearest hit of each ray with ``t_min <= t <= t_max``.

        Parameters
        ----------
        origins, directions : (N, 3) float; directions need not be unit (``t`` is in their units).
        t_max, t_min : scalar or (N,) float, ray parameter bounds (``t_min`` is the self-hit
            offset for rays leaving a surface, see the module docstring).

        Returns
        -------
        t : (N,) float64, the ray parameter of the hit, re-intersected in float64 with the hit
            triangle's plane; ``inf`` for a miss.
        triangle : (N,) int64 index of the hit triangle; -1 for a miss.
        """
        o, d, lo, rays = self._embree(origins, directions, t_max, t_min)
        out = self._scene.run(**rays, query="INTERSECT", output=1)
        t, triangle = refined_hits(out["primID"], out["geomID"], out["tfar"], np.ascontiguousarray(o),
                                   np.ascontiguousarray(d), np.ascontiguousarray(lo), self.face_normals, self._v0)
        return t, triangle

    def occluded(
        self,
        origins: ArrayLike,
        directions: ArrayLike,
        t_max: ArrayLike = np.inf,
        t_min: ArrayLike = 0.0,
    ) -> NDArray[np.bool_]:
        """Whether each ray hits anything with ``t_min <= t <= t_max`` (any hit, not the nearest).

        Faster than :meth:`first_hits`; the answer is Embree's float32 one, so a blocker within
        ~1e-7 m of either end of the interval may go either way: keep the interval ends a
        :data:`SURFACE_EPSILON` away from surfaces that must not count.

        Returns
        -------
        (N,) bool
        """
        _, _, _, rays = self._embree(origins, directions, t_max, t_min)
        return np.asarray(self._scene.run(**rays, query="OCCLUDED")) >= 0

    def barycentric(self, points: ArrayLike, triangle: ArrayLike) -> NDArray[np.float64]:
        """Barycentric coordinates of ``points`` (N, 3) with respect to ``triangle`` (N,) int.

        The points are projected onto each triangle's plane first. Returns (N, 3) float64 weights
        of the triangle's three corners, summing to 1; (NaN for degenerate triangles).
        """
        p = np.asarray(points, dtype=np.float64)
        t = np.asarray(triangle, dtype=np.int64)
        if p.ndim != 2 or p.shape[1] != 3 or t.shape != (len(p),):
            raise ValueError(f"need points (N, 3) and triangle (N,), got {p.shape} and {t.shape}")
        e1, e2 = self._e1[t], self._e2[t]
        w = p - self._v0[t]
        d11 = np.einsum("ij,ij->i", e1, e1)
        d12 = np.einsum("ij,ij->i", e1, e2)
        d22 = np.einsum("ij,ij->i", e2, e2)
        w1 = np.einsum("ij,ij->i", w, e1)
        w2 = np.einsum("ij,ij->i", w, e2)
        det = d11 * d22 - d12 * d12
        with np.errstate(divide="ignore", invalid="ignore"):
            b1 = (d22 * w1 - d12 * w2) / det
            b2 = (d11 * w2 - d12 * w1) / det
        return np.stack([1.0 - b1 - b2, b1, b2], axis=1)
