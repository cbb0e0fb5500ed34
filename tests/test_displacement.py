"""Displacement ray casting (pipeline.core.displacement) against analytic ray-sphere and ray-plane distances."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.core.displacement import DEFAULT_MAX_DISTANCE_FRACTION, cast_displacements, default_max_distance
from pipeline.core.raycast import RayCaster
from pipeline.core.raykernels import nearer_valid_hits
from pipeline.core.subdivision import Subdivision

RADIUS = 0.85  # the cube cage's limit surface lies between radii 0.8395 and 0.8660, so d takes both signs
CUBE = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]],
                dtype=float)
CUBE_FACES = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]


def cube_subdivision() -> Subdivision:
    return Subdivision([4] * 6, np.ravel(CUBE_FACES), 8)


@pytest.fixture(scope="module")
def template() -> tuple[np.ndarray, np.ndarray]:
    positions, normals, _ = cube_subdivision().limit(CUBE, 4)
    return positions, normals


@pytest.fixture(scope="module")
def sphere() -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.creation.icosphere(subdivisions=6, radius=RADIUS)  # 81920 outward-wound triangles
    return np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces, dtype=np.int64)


def sphere_distance(origins: np.ndarray, normals: np.ndarray, radius: float) -> np.ndarray:
    """The root of |o + t n| = radius nearest to t = 0 (the near side of the sphere along +-n)."""
    b = np.einsum("ij,ij->i", origins, normals)
    c = np.einsum("ij,ij->i", origins, origins) - radius**2
    root = np.sqrt(b * b - c)
    roots = np.stack([-b + root, -b - root], axis=1)
    return roots[np.arange(len(b)), np.argmin(np.abs(roots), axis=1)]


def tessellation_bound(vertices: np.ndarray, triangles: np.ndarray, origins, normals, exact) -> np.ndarray:
    """How far along each ray the polyhedron can differ from the sphere: the deepest a triangle sinks below
    the sphere, divided by the cosine between the ray and the sphere's normal at the analytic hit."""
    corners = vertices[triangles]
    plane = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    plane /= np.linalg.norm(plane, axis=1)[:, None]
    depth = RADIUS - np.abs(np.einsum("ij,ij->i", plane, corners[:, 0])).min()
    hit = origins + exact[:, None] * normals
    return depth / np.abs(np.einsum("ij,ij->i", hit / RADIUS, normals))


def test_sphere_distances_match_analytic(template, sphere) -> None:
    origins, normals = template
    vertices, triangles = sphere
    d, tri = cast_displacements(origins, normals, vertices, triangles, 0.1)
    exact = sphere_distance(origins, normals, RADIUS)
    assert not np.isnan(d).any() and (tri >= 0).all()
    assert d.min() < -0.015 and d.max() > 0.010  # both ray directions are exercised
    bound = tessellation_bound(vertices, triangles, origins, normals, exact)
    error = np.abs(d - exact)
    assert (error <= bound + 1e-9).all()  # the polyhedron's own departure from the sphere
    assert error.max() < 7e-5
    # The reported triangle is the one hit: the hit point lies in it.
    caster = RayCaster(vertices, triangles)
    weights = caster.barycentric(origins + d[:, None] * normals, tri)
    assert weights.min() > -1e-6


def test_caster_reuse_gives_the_same_answer(template, sphere) -> None:
    origins, normals = template
    caster = RayCaster(*sphere, robust=False)  # as cast_displacements builds it
    direct = cast_displacements(origins, normals, *sphere, 0.1)
    reused = cast_displacements(origins, normals, None, None, 0.1, caster=caster)
    np.testing.assert_array_equal(direct[0], reused[0])
    np.testing.assert_array_equal(direct[1], reused[1])
    with pytest.raises(ValueError, match="not both"):
        cast_displacements(origins, normals, *sphere, 0.1, caster=caster)
    with pytest.raises(ValueError, match="required"):
        cast_displacements(origins, normals, None, None, 0.1)


def _plain_cast(caster: RayCaster, origins: np.ndarray, normals: np.ndarray, limit: float) -> np.ndarray:
    """Both rays of every sample to the full distance, in the samples' order: the cast without its speed-ups."""
    unit = normals / np.sqrt(np.einsum("ij,ij->i", normals, normals))[:, None]  # cast_displacements' own rounding
    lim = np.full(len(origins), limit)
    plus = caster.first_hits(origins, unit, t_max=lim)
    minus = caster.first_hits(origins, -unit, t_max=lim)
    return nearer_valid_hits(*plus, *minus, unit, caster.face_normals, lim, 0.0)[0]


def test_ray_order_and_the_closest_hit_cut_leave_the_answer_unchanged(template, sphere) -> None:
    # An outward-facing inner sphere gives the -n rays of the samples inside the scan a valid hit behind the
    # +n one, which the cut must not let win, and a random order must give the same field as the tile order.
    origins, normals = template
    vertices, triangles = sphere
    inner = vertices * (0.80 / RADIUS)
    both = np.concatenate([vertices, inner])
    tris = np.concatenate([triangles, triangles + len(vertices)])
    caster = RayCaster(both, tris)
    plain = _plain_cast(caster, origins, normals, 0.1)
    sub = cube_subdivision()
    tiles = sub.tile_order(4)
    assert np.array_equal(np.sort(tiles), np.arange(len(origins)))  # every sample once
    assert np.array_equal(tiles[:17], sub.face_grids(4)[0, 0])  # face 0's first row first
    rng = np.random.default_rng(0)
    for order in (None, tiles, rng.permutation(len(origins))):
        d, _ = cast_displacements(origins, normals, None, None, 0.1, caster=caster, order=order)
        np.testing.assert_array_equal(d, plain)
    inside = sphere_distance(origins, normals, RADIUS) > 0
    assert inside.sum() > 100 and (plain[inside] > 0).all()  # the +n hit won where the inner sphere was behind
    for bad in (tiles[:-1], np.r_[tiles[:-1], tiles[0]], np.r_[tiles[:-1], len(origins)]):
        with pytest.raises(ValueError, match="permutation"):
            cast_displacements(origins, normals, None, None, 0.1, caster=caster, order=bad)


def test_the_non_robust_caster_finds_the_robust_hits(template, sphere) -> None:
    origins, normals = template
    robust = cast_displacements(origins, normals, None, None, 0.1, caster=RayCaster(*sphere))
    fast = cast_displacements(origins, normals, *sphere, 0.1)
    # The same holes; where a ray meets an edge the two may pick either triangle of it (1e-18 m apart).
    np.testing.assert_array_equal(np.isnan(robust[0]), np.isnan(fast[0]))
    np.testing.assert_allclose(fast[0], robust[0], rtol=0, atol=1e-15)


def test_back_facing_hits_are_holes(template, sphere) -> None:
    origins, normals = template
    vertices, triangles = sphere
    d, tri = cast_displacements(origins, normals, vertices, triangles[:, ::-1], 0.1)  # inside-out scan
    assert np.isnan(d).all() and (tri == -1).all()


def test_a_nearer_back_facing_shell_does_not_hide_the_valid_hit(template, sphere) -> None:
    # An inside-out shell of radius 0.87 is nearer than the valid sphere along +n for the samples outside
    # the sphere; the valid hit along -n must win.
    origins, normals = template
    vertices, triangles = sphere
    shell = vertices * (0.87 / RADIUS)
    both = np.concatenate([vertices, shell])
    tris = np.concatenate([triangles, triangles[:, ::-1] + len(vertices)])
    d, tri = cast_displacements(origins, normals, both, tris, 0.1)
    exact = sphere_distance(origins, normals, RADIUS)
    shell_first = (exact < 0) & (sphere_distance(origins, normals, 0.87) < -exact)
    assert shell_first.sum() > 100
    assert (tri < len(triangles)).all()
    assert np.abs(d - exact).max() < 7e-5


def test_hits_beyond_max_distance_are_holes(template, sphere) -> None:
    origins, normals = template
    exact = sphere_distance(origins, normals, RADIUS)
    limit = 0.005
    d, tri = cast_displacements(origins, normals, *sphere, limit)
    tolerance = 7e-5  # the tessellation error
    assert np.isnan(d[np.abs(exact) > limit + tolerance]).all()
    assert not np.isnan(d[np.abs(exact) < limit - tolerance]).any()
    assert (tri[np.isnan(d)] == -1).all()
    assert 100 < np.isnan(d).sum() < len(d) - 100
    # Per-sample limits: a tiny limit on every other sample.
    per_sample = np.where(np.arange(len(d)) % 2 == 0, 1e-6, 0.1)
    d2, _ = cast_displacements(origins, normals, *sphere, per_sample)
    assert np.isnan(d2[::2][np.abs(exact[::2]) > 1e-4]).all()
    assert not np.isnan(d2[1::2]).any()


def test_facing_cosine_threshold() -> None:
    # Samples on z = 0 facing +z under a plane tilted by 60 degrees: facing cosine 0.5.
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, 11), np.linspace(-0.5, 0.5, 11))
    origins = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    normals = np.tile([0.0, 0.0, 1.0], (len(origins), 1))
    slope = np.tan(np.radians(60))
    corners = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], dtype=float)
    corners[:, 2] = 2.0 + slope * corners[:, 0]
    plane = np.array([[0, 1, 2], [0, 2, 3]])
    d, _ = cast_displacements(origins, normals, corners, plane, 10.0, min_facing_cosine=0.45)
    np.testing.assert_allclose(d, 2.0 + slope * origins[:, 0], atol=1e-12)
    d, _ = cast_displacements(origins, normals, corners, plane, 10.0, min_facing_cosine=0.55)
    assert np.isnan(d).all()


def test_degenerate_normals_are_holes(template, sphere) -> None:
    origins, normals = template
    broken = normals.copy()
    broken[:3] = [np.nan, 0, 0]
    broken[3:6] = 0.0
    d, tri = cast_displacements(origins, 2.5 * broken, *sphere, 0.1)  # also: normals need not be unit
    assert np.isnan(d[:6]).all() and (tri[:6] == -1).all()
    np.testing.assert_allclose(d[6:], cast_displacements(origins, normals, *sphere, 0.1)[0][6:], atol=1e-12)
    with pytest.raises(ValueError, match="max_distance"):
        cast_displacements(origins, normals, *sphere, 0.0)


def test_default_max_distance_follows_the_local_cage_size() -> None:
    sub = cube_subdivision()
    level = 3
    np.testing.assert_allclose(default_max_distance(sub, CUBE, level), DEFAULT_MAX_DISTANCE_FRACTION * 2.0)
    # A box 6 x 2 x 2: the +-x faces have mean edge 2, the other four 4.
    box = CUBE * [3.0, 1.0, 1.0]
    limit = default_max_distance(sub, box, level, fraction=1.0)
    grids = sub.face_grids(level)
    inner = grids[:, 1:-1, 1:-1].reshape(6, -1)
    x_faces = [3, 5]  # faces whose corners all have the same x
    for f in range(6):
        np.testing.assert_allclose(limit[inner[f]], 2.0 if f in x_faces else 4.0)
    assert limit.min() == 2.0 and limit.max() == 4.0
    np.testing.assert_allclose(default_max_distance(sub, 2 * box, level, fraction=1.0), 2 * limit)
    # Cages with other n-gons work from level 1.
    n = 5
    ring = [[np.cos(2 * np.pi * i / n), np.sin(2 * np.pi * i / n), z] for z in (-1.0, 1.0) for i in range(n)]
    faces = [list(range(n - 1, -1, -1)), list(range(n, 2 * n))] + [[i, (i + 1) % n, n + (i + 1) % n, n + i]
                                                                    for i in range(n)]
    prism = Subdivision([len(f) for f in faces], np.concatenate(faces), 2 * n)
    limit = default_max_distance(prism, np.array(ring), 2)
    assert limit.shape == (prism.vertex_count(2),)
    side = 2 * np.sin(np.pi / n)
    cap, wall = side, (2 * side + 2 * 2.0) / 4
    assert DEFAULT_MAX_DISTANCE_FRACTION * cap - 1e-12 <= limit.min()
    assert limit.max() <= DEFAULT_MAX_DISTANCE_FRACTION * wall + 1e-12
