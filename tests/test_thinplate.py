"""Thin-plate hole filling (pipeline.core.thinplate, eq. 4) on a regular grid and on a Catmull-Clark surface."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

from pipeline.core.subdivision import Subdivision
from pipeline.core.thinplate import RAMP_RINGS, ThinPlate


def plane_grid(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An open nx x ny quad lattice: faces (F, 4), and each vertex's integer lattice coordinates x, y."""
    index = np.arange((nx + 1) * (ny + 1)).reshape(ny + 1, nx + 1)
    faces = np.stack([index[:-1, :-1], index[:-1, 1:], index[1:, 1:], index[1:, :-1]], axis=-1).reshape(-1, 4)
    y, x = np.mgrid[0 : ny + 1, 0 : nx + 1]
    return faces, x.ravel().astype(float), y.ravel().astype(float)


def cube_surface(level: int) -> tuple[Subdivision, np.ndarray, np.ndarray]:
    """The level-``level`` limit surface of the [-1, 1]^3 cube cage: subdivision, positions (N, 3), faces (F, 4)."""
    p = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]],
                 dtype=float)
    f = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    sub = Subdivision([4] * 6, np.ravel(f), 8)
    positions, _, faces = sub.limit(p, level)
    return sub, positions, faces


def graph_distance(faces: np.ndarray, n: int, holes: np.ndarray) -> np.ndarray:
    """Exact ring distance of every vertex to the nearest hole (an independent BFS through scipy)."""
    a, b = faces.ravel(), np.roll(faces, -1, axis=1).ravel()
    adjacency = sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)).tocsr()
    dist = csgraph.shortest_path(adjacency, directed=False, unweighted=True, indices=np.flatnonzero(holes))
    return dist.min(axis=0)


GRID = plane_grid(64, 48)


@pytest.fixture(scope="module")
def grid_plate() -> ThinPlate:
    faces, x, _ = GRID
    return ThinPlate(faces, len(x))


def _holes_touching_everything(x: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "interior disc": (x - 32) ** 2 + (y - 24) ** 2 < 10**2,
        "at the side": (x > 56) & (y > 10) & (y < 22),
        "with a corner": (x < 9) & (y < 7),
        "whole bottom edge": y < 3,
    }


@pytest.mark.parametrize("which", ["interior disc", "at the side", "with a corner", "whole bottom edge"])
def test_linear_fields_are_reproduced(grid_plate: ThinPlate, which: str) -> None:
    # The umbrella with ghost-vertex boundary rows has linear fields in its null space up to the boundary.
    _, x, y = GRID
    holes = _holes_touching_everything(x, y)[which]
    field = 0.003 * x - 0.002 * y + 0.05
    d = np.where(holes, np.nan, field)
    filled, lam = grid_plate.fill(d)
    relative = np.abs(filled - field).max() / np.ptp(field)
    assert relative < 1e-9
    assert (lam[holes] == 0).all()


def test_near_quadratic_field_is_close(grid_plate: ThinPlate) -> None:
    # A quadratic is biharmonic, but the ramp trades curvature against data, so it is not exact.
    _, x, y = GRID
    u, v = x / 64, y / 48
    field = 0.02 * (u**2 + 0.5 * u * v - 0.7 * v**2) + 0.01 * u
    for radius in (3, 6, 10):
        holes = (x - 32) ** 2 + (y - 24) ** 2 < radius**2
        filled, _ = grid_plate.fill(np.where(holes, np.nan, field))
        error = np.abs(filled - field).max()
        assert error < 1e-3 * np.ptp(field[holes])  # a smooth quadratic is nearly reproduced, whatever the radius
        assert error < 2e-4 * np.ptp(field)


def test_lambda_ramps_over_three_rings(grid_plate: ThinPlate) -> None:
    faces, x, y = GRID
    holes = (x - 32) ** 2 + (y - 24) ** 2 < 5**2
    lam = grid_plate.weights(holes)
    ring = graph_distance(faces, len(x), holes)
    assert RAMP_RINGS == 3
    for r, expected in [(0, 0.0), (1, 0.25), (2, 0.5), (3, 0.75)]:
        np.testing.assert_array_equal(lam[ring == r], expected)
    assert (lam[ring >= 4] == 1.0).all()
    np.testing.assert_array_equal(grid_plate.ring_distance(holes), np.minimum(ring, 4).astype(int))


def test_data_outside_the_ramp_is_unchanged(grid_plate: ThinPlate) -> None:
    # Rings >= 5 appear in no weighted row and are copied bit for bit; ring 4 (lambda = 1) sits in the
    # smoothness rows of ring 3 and moves a little, bounded here on noisy data.
    faces, x, y = GRID
    rng = np.random.default_rng(7)
    sigma = 5e-4
    field = 0.01 * np.sin(x / 9) * np.cos(y / 7) + rng.normal(0, sigma, len(x))
    holes = ((x - 20) ** 2 + (y - 20) ** 2 < 36) | ((x - 45) ** 2 + (y - 30) ** 2 < 16)
    filled, _ = grid_plate.fill(np.where(holes, np.nan, field))
    ring = graph_distance(faces, len(x), holes)
    np.testing.assert_array_equal(filled[ring >= 5], field[ring >= 5])
    moved = np.abs(filled - field)[ring == 4]
    assert moved.max() < 0.5 * sigma  # well within the noise
    assert np.sqrt(np.mean(moved**2)) < 0.1 * sigma


def test_fill_crosses_control_face_borders_and_extraordinary_vertices() -> None:
    # A cap around the cube cage's corner (1, 1, 1): a valence-3 vertex, three control faces, their borders.
    sub, positions, faces = cube_surface(4)
    plate = ThinPlate(faces, len(positions))
    field = 0.01 * np.sin(2 * positions[:, 0]) * np.cos(positions[:, 1]) + 0.005 * positions[:, 2]
    direction = np.ones(3) / np.sqrt(3)
    holes = (positions / np.linalg.norm(positions, axis=1)[:, None]) @ direction > np.cos(0.5)
    touched = np.unique(np.nonzero(holes[sub.face_grids(4)])[0])
    assert len(touched) == 3
    filled, _ = plate.fill(np.where(holes, np.nan, field))
    error = np.abs(filled - field)[holes].max()
    assert error < 0.05 * np.ptp(field[holes])  # 5 %: a coarse (1538-vertex) surface


def test_filling_never_gives_nan_or_inf(grid_plate: ThinPlate) -> None:
    _, x, y = GRID
    rng = np.random.default_rng(3)
    field = 0.01 * np.cos(x / 5) + 0.002 * y
    for density in (0.02, 0.3, 0.7, 0.95, 0.999):
        holes = rng.random(len(x)) < density
        filled, lam = grid_plate.fill(np.where(holes, np.nan, field))
        assert np.isfinite(filled).all() and np.isfinite(lam).all()
        assert np.abs(filled).max() < 10 * np.abs(field).max()
    filled, lam = grid_plate.fill(np.full(len(x), np.nan))  # nothing measured: the template (0)
    np.testing.assert_array_equal(filled, 0.0)
    np.testing.assert_array_equal(lam, 0.0)
    filled, lam = grid_plate.fill(field)  # nothing missing: unchanged
    np.testing.assert_array_equal(filled, field)
    np.testing.assert_array_equal(lam, 1.0)


def test_a_component_without_data_is_set_to_zero() -> None:
    faces, x, _ = plane_grid(10, 10)
    other = faces + len(x)
    plate = ThinPlate(np.concatenate([faces, other]), 2 * len(x))
    field = np.concatenate([0.01 * x + 0.1, np.full(len(x), np.nan)])
    field[5] = np.nan
    filled, lam = plate.fill(field)
    np.testing.assert_array_equal(filled[len(x) :], 0.0)
    assert abs(filled[5] - (0.01 * x[5] + 0.1)) < 1e-12
    assert (lam[len(x) :] == 0).all()


def test_factorisation_is_reused_for_the_same_holes(grid_plate: ThinPlate) -> None:
    _, x, y = GRID
    holes = (x - 32) ** 2 + (y - 24) ** 2 < 49
    first, second = 0.001 * x + 0.002 * y, -0.003 * x + 0.001 * y + 0.2
    grid_plate.fill(np.where(holes, np.nan, first))
    count = grid_plate.factorizations
    filled, _ = grid_plate.fill(np.where(holes, np.nan, second))
    assert grid_plate.factorizations == count
    assert np.abs(filled - second).max() < 1e-12
    grid_plate.fill(np.where(holes | (x < 2), np.nan, second))
    assert grid_plate.factorizations == count + 1


def test_laplacian_rows() -> None:
    faces, x, y = plane_grid(4, 3)
    plate = ThinPlate(faces, len(x))
    lap = plate.laplacian.toarray()
    interior = (x > 0) & (x < 4) & (y > 0) & (y < 3)
    corner = np.isin(x, (0, 4)) & np.isin(y, (0, 3))
    side = ~interior & ~corner
    np.testing.assert_allclose(np.diag(lap)[interior], -1.0)
    np.testing.assert_allclose(np.diag(lap)[side], -0.5)
    assert (lap[corner] == 0).all()
    np.testing.assert_allclose(lap.sum(axis=1), 0.0, atol=1e-15)
    np.testing.assert_allclose(lap @ x, 0.0, atol=1e-15)
    np.testing.assert_allclose(lap @ y, 0.0, atol=1e-15)


def test_bad_input_is_rejected(grid_plate: ThinPlate) -> None:
    faces, x, _ = GRID
    with pytest.raises(ValueError, match="infinite"):
        grid_plate.fill(np.where(x == 3, np.inf, x))
    with pytest.raises(ValueError, match="shape"):
        grid_plate.fill(x[:-1])
    with pytest.raises(ValueError, match="outside"):
        ThinPlate(faces, 10)
    with pytest.raises(ValueError, match="more than two faces"):
        ThinPlate(np.array([[0, 1, 2, 3], [1, 0, 4, 5], [0, 1, 6, 7]]), 8)
