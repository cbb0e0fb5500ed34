"""The compiled per-ray kernels equal the numpy formulas they replace (distances to 1e-15 m, the selection exactly)."""

from __future__ import annotations

import numpy as np

from pipeline.core.displacement import cast_displacements
from pipeline.core.raycast import RayCaster
from pipeline.core.raykernels import minus_reach, nearer_valid_hits, refined_hits


def _sphere(n: int = 40, radius: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    th, ph = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False), indexing="ij")
    v = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3) * radius
    idx = np.arange(n * 2 * n).reshape(n, 2 * n)
    a, b = idx[:-1], np.roll(idx, -1, 1)[:-1]
    c, d = idx[1:], np.roll(idx, -1, 1)[1:]
    f = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return v, f


def _numpy_refined(out, o, d, lo, normals, v0):
    """The float64 re-intersection as numpy, the reference the kernel must match."""
    triangle = np.asarray(out["primID"], dtype=np.int64)
    triangle[np.asarray(out["geomID"]) < 0] = -1
    t = np.full(len(o), np.inf)
    hit = np.flatnonzero(triangle >= 0)
    n = normals[triangle[hit]]
    denom = np.einsum("ij,ij->i", n, d[hit])
    num = np.einsum("ij,ij->i", n, v0[triangle[hit]] - o[hit])
    exact = denom != 0.0
    t[hit[exact]] = num[exact] / denom[exact]
    rough = hit[~exact]
    t[rough] = lo[rough] + np.asarray(out["tfar"], dtype=np.float64)[rough]
    return t, triangle


def test_refined_hits_equal_the_numpy_formula():
    v, f = _sphere()
    caster = RayCaster(v, f)
    rng = np.random.default_rng(1)
    o = rng.normal(size=(5000, 3)) * 0.1
    d = rng.normal(size=(5000, 3))
    lo = rng.uniform(0.0, 0.01, 5000)
    _, _, _, rays = caster._embree(o, d, np.inf, lo)
    out = caster._scene.run(**rays, query="INTERSECT", output=1)
    assert (out["geomID"] >= 0).mean() > 0.9
    t, tri = refined_hits(out["primID"], out["geomID"], out["tfar"], o, d, lo, caster.face_normals, caster._v0)
    t_ref, tri_ref = _numpy_refined(out, o, d, lo, caster.face_normals, caster._v0)
    np.testing.assert_array_equal(tri, tri_ref)
    np.testing.assert_allclose(t, t_ref, rtol=0, atol=1e-15)  # metres; numpy's einsum pairs the products apart


def _random_rays(rng: np.random.Generator, n: int, t_count: int):
    """Unit triangle normals ``(t_count, 3)``, unit ray directions ``(n, 3)`` and distance limits ``(n,)`` (m)."""
    normals = rng.normal(size=(t_count, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    unit = rng.normal(size=(n, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    return normals, unit, rng.uniform(0.01, 0.05, n)


def _random_hits(rng: np.random.Generator, n: int, t_count: int):
    """Hit triangles ``(n,)`` (-1: a miss) and their distances ``(n,)`` (inf at a miss), some a rounding behind."""
    tri = rng.integers(-1, t_count, n)
    return np.where(tri >= 0, rng.uniform(-1e-7, 0.07, n), np.inf), tri


def test_nearer_valid_hits_equal_the_numpy_selection():
    rng = np.random.default_rng(2)
    n, t_count = 4000, 50
    normals, unit, limit = _random_rays(rng, n, t_count)
    sides = []
    for _ in range(2):
        t, tri = _random_hits(rng, n, t_count)
        t[:50] = 0.02  # ties between the two rays
        sides.append((t, tri))
    d, tri = nearer_valid_hits(*sides[0], *sides[1], unit, normals, limit, 0.1)
    # numpy reference: the nearer valid hit chosen per side, as the kernel must choose it.
    d_ref, tri_ref, best = np.full(n, np.nan), np.full(n, -1), np.full(n, np.inf)
    for sign, (t, tr) in zip((1.0, -1.0), sides, strict=True):
        hit = tr >= 0
        facing = np.full(n, -np.inf)
        facing[hit] = np.einsum("ij,ij->i", normals[tr[hit]], unit[hit])
        t = np.abs(t)
        valid = hit & (t <= limit) & (facing > 0.1)
        better = valid & (t < best)
        best[better] = t[better]
        d_ref[better] = sign * t[better]
        tri_ref[better] = tr[better]
    np.testing.assert_array_equal(tri, tri_ref)
    np.testing.assert_array_equal(d, d_ref)
    assert np.isfinite(d).sum() > n // 4 and (d < 0).any() and (d > 0).any()


def test_minus_reach_stops_where_a_valid_plus_hit_already_wins():
    rng = np.random.default_rng(3)
    n, t_count = 4000, 50
    normals, unit, limit = _random_rays(rng, n, t_count)
    t, tri = _random_hits(rng, n, t_count)
    reach = minus_reach(t, tri, unit, normals, limit, 0.1)
    facing = np.where(tri >= 0, np.einsum("ij,ij->i", normals[np.maximum(tri, 0)], unit), -np.inf)
    valid = (tri >= 0) & (np.abs(t) <= limit) & (facing > 0.1)
    np.testing.assert_array_equal(reach[~valid], limit[~valid])
    np.testing.assert_allclose(reach[valid], np.minimum(limit, np.abs(t) * (1 + 1e-6) + 1e-6)[valid], rtol=0, atol=0)
    assert valid.sum() > n // 10 and (reach[valid] < limit[valid]).all()


def test_cast_displacements_on_a_sphere_match_the_analytic_distance():
    v, f = _sphere(n=120, radius=0.3)
    rng = np.random.default_rng(3)
    dirs = rng.normal(size=(3000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radius = rng.uniform(0.28, 0.32, 3000)
    d, tri = cast_displacements(dirs * radius[:, None], dirs, v, f, 0.05)
    assert (tri >= 0).all()
    # Tessellation error of a lat-long sphere: a triangle's centre lies up to r (a^2 + b^2) / 8 inside it
    # for steps a (latitude) and b (longitude) radians: 52 um here.
    a, b = np.pi / 119, 2 * np.pi / 240
    np.testing.assert_allclose(d, 0.3 - radius, rtol=0, atol=0.3 * (a * a + b * b) / 8)
