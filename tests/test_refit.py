"""The template's refit (paper §4.3): per-example offsets at the control vertices, their robust combination, M A = V."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.core.displacement import MIRROR, combine_offsets
from pipeline.core.subdivision import Subdivision


def lattice_box(dims=(2, 3, 2)) -> tuple[np.ndarray, np.ndarray]:
    """The surface of a ``dims`` lattice box in [-1, 1]^3: ``(points (P, 3), quads (F, 4))``, outward wound.

    (A plain cube will not do: its limit stencil matrix is singular, the checkerboard mode being in its null space.)
    """
    ids: dict[tuple[int, ...], int] = {}
    points: list[list[float]] = []
    faces: list[list[int]] = []
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        for side in (0, 1):
            for u in range(dims[a]):
                for w in range(dims[b]):
                    quad = []
                    for du, dw in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        ijk = [0, 0, 0]
                        ijk[a], ijk[b], ijk[c] = u + du, w + dw, side * dims[c]
                        if tuple(ijk) not in ids:
                            ids[tuple(ijk)] = len(points)
                            points.append([2.0 * ijk[k] / dims[k] - 1.0 for k in range(3)])
                        quad.append(ids[tuple(ijk)])
                    faces.append(quad if side else quad[::-1])
    return np.array(points), np.array(faces)


BOX, BOX_FACES = lattice_box()
N = len(BOX)
BOX_MIRROR = np.array([int(np.flatnonzero((np.abs(BOX - p * [-1, 1, 1]) < 1e-12).all(axis=1))[0]) for p in BOX])
GROW = 1.08  # the "scan": the box's own limit surface, 8 % larger


def box() -> Subdivision:
    return Subdivision([4] * len(BOX_FACES), BOX_FACES.ravel(), N)


def _rigid(angle: float, axis, translation) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(angle * np.asarray(axis, float) / np.linalg.norm(axis)).as_matrix()
    m[:3, 3] = translation
    return m


def _scan_layer(path: Path, vertices: np.ndarray, triangles: np.ndarray) -> Path:
    from pipeline.usd.scans import scan_stage

    stage = scan_stage("scan", vertices, triangles, np.zeros((len(vertices), 3), np.uint8), {})
    assert stage.GetRootLayer().Export(str(path))
    return path


def _job(scan_layer: Path, points: np.ndarray, frames: np.ndarray):
    from pipeline.stages.template import RefitJob

    return RefitJob("scan", scan_layer, points, BOX_FACES, np.zeros((N, 1), np.int64), np.ones((N, 1)),
                    np.eye(4)[None], frames[None], 3, 0.5, 3)


@pytest.fixture(scope="module")
def grown_scan() -> tuple[np.ndarray, np.ndarray]:
    """The box's level-5 limit surface scaled by :data:`GROW` about its centre, triangulated."""
    positions, _, quads = box().limit(BOX, 5)
    return GROW * positions, np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


# ------------------------------------------------------------------------------------------------
# combine_offsets


def test_median_over_measured_examples_ignores_outliers_and_holes() -> None:
    rng = np.random.default_rng(1)
    truth = rng.normal(size=(5, 3)) * 0.01
    offsets = truth + rng.normal(size=(9, 5, 3)) * 1e-4
    offsets[:3, 2] += 0.5  # a third of the examples wildly off at vertex 2
    measured = np.ones((9, 5), bool)
    measured[:, 4] = False  # nobody measured vertex 4
    measured[5:, 3] = False
    offsets[5:, 3] = 100.0  # unmeasured values are never used
    fallback = np.full((5, 3), 7.0)
    combined, counts = combine_offsets(offsets, measured, fallback)
    np.testing.assert_allclose(combined[:4], truth[:4], atol=5e-4)
    np.testing.assert_array_equal(combined[4], fallback[4])
    np.testing.assert_array_equal(counts, [9, 9, 9, 5, 0])


def test_mirror_pooling_is_exactly_symmetric() -> None:
    rng = np.random.default_rng(2)
    mirror = np.array([1, 0, 3, 2, 5, 4, 7, 6])
    offsets = rng.normal(size=(6, 8, 3))
    measured = rng.random((6, 8)) > 0.3
    measured[:, 0] = measured[:, 1] = False  # a pair nobody measured takes the symmetrised fallback
    fallback = rng.normal(size=(8, 3))
    combined, counts = combine_offsets(offsets, measured, fallback, mirror)
    np.testing.assert_array_equal(combined[mirror] * MIRROR, combined)
    np.testing.assert_array_equal(counts, counts[mirror])
    assert counts[0] == 0 and (counts[2:] > 0).all()
    np.testing.assert_allclose(combined[0], 0.5 * (fallback[0] + fallback[1] * MIRROR))
    # A vertex on the mirror plane (its own image) gets x = 0 exactly.
    plane = np.array([0, 1, 2])
    combined, _ = combine_offsets(rng.normal(size=(4, 3, 3)), np.ones((4, 3), bool), np.zeros((3, 3)),
                                  np.array([0, 2, 1]))
    assert combined[0, 0] == 0.0 and combined[plane[1], 0] == -combined[plane[2], 0]


def test_combine_offsets_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match="offsets"):
        combine_offsets(np.zeros((2, 3, 3)), np.ones((2, 4), bool), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="involution"):
        combine_offsets(np.zeros((2, 3, 3)), np.ones((2, 3), bool), np.zeros((3, 3)), np.array([1, 2, 0]))


# ------------------------------------------------------------------------------------------------
# refit_template: M A = V from the combined targets


@pytest.mark.parametrize("mirror", [None, BOX_MIRROR])
def test_targets_from_a_known_cage_give_that_cage_back(mirror) -> None:
    from pipeline.stages.template import refit_template

    sub = box()
    rng = np.random.default_rng(3)
    current = BOX + 0.05 * rng.normal(size=BOX.shape)
    known = BOX * [1.2, 0.9, 1.1] + 0.05 * rng.normal(size=BOX.shape)
    if mirror is not None:  # both cages symmetric
        current = 0.5 * (current + current[mirror] * MIRROR)
        known = 0.5 * (known + known[mirror] * MIRROR)
    limit0 = sub.limit_matrix(0)
    offsets = limit0 @ known - limit0 @ current
    casts = [{"scan": name, "offsets": offsets, "measured": np.ones(N, bool)} for name in ("a", "reference", "b")]
    refitted, report = refit_template(sub, current, casts, mirror)
    np.testing.assert_allclose(refitted, known, atol=1e-9)
    shift = np.linalg.norm(offsets, axis=1) * 1000
    assert report["refitShiftMeanMm"] == pytest.approx(shift.mean(), abs=1e-3)
    assert report["refitShiftMaxMm"] == pytest.approx(shift.max(), abs=1e-3)
    assert report["refitExamples"] == 3 and report["refitKeptPoints"] == 0
    if mirror is not None:
        np.testing.assert_array_equal(refitted[mirror] * MIRROR, refitted)
    with pytest.raises(ValueError, match="at least one"):
        refit_template(sub, current, [], mirror)


def test_rarely_measured_vertices_keep_their_place() -> None:
    from pipeline.stages.template import refit_template

    sub = box()
    limit0 = sub.limit_matrix(0)
    offsets = np.full((N, 3), 0.01)
    rarely = np.zeros(N, bool)
    rarely[[0, BOX_MIRROR[0]]] = True  # a mirror pair, so the pooled count is the pair's
    casts = [{"scan": str(k), "offsets": offsets, "measured": ~rarely | (k == 0)} for k in range(4)]
    refitted, report = refit_template(sub, BOX, casts, BOX_MIRROR, min_measured=0.5)
    # 2 of 8 pooled measurements < half: vertices 0 and its mirror stay; the others move by their offset.
    assert report["refitKeptPoints"] == 2
    moved = limit0 @ refitted - limit0 @ BOX
    np.testing.assert_allclose(moved[rarely], 0.0, atol=1e-12)
    # Pooled with their mirror images, the x offsets cancel (the median of +-0.01 is 0): y and z move.
    np.testing.assert_allclose(moved[~rarely], np.tile([0.0, 0.01, 0.01], (N - 2, 1)), atol=1e-12)
    refitted, report = refit_template(sub, BOX, casts, BOX_MIRROR, min_measured=0.25)
    assert report["refitKeptPoints"] == 0


# ------------------------------------------------------------------------------------------------
# refit_cast: one example, cast from the posed cage, brought into the bind pose


def test_refit_against_a_displaced_surface_reduces_the_displacements(grown_scan, tmp_path: Path) -> None:
    from pipeline.stages.template import refit_cast, refit_template

    layer = _scan_layer(tmp_path / "grown.usdc", *grown_scan)
    before = refit_cast(_job(layer, BOX, np.eye(4)))
    assert before["measured"].all() and before["coverage"] > 0.99
    sub = box()
    limit0 = sub.limit_matrix(0) @ BOX
    refitted, report = refit_template(sub, BOX, [before], BOX_MIRROR)
    after = refit_cast(_job(layer, refitted, np.eye(4)))
    assert before["meanAbsDisplacement"] > 0.05
    assert after["meanAbsDisplacement"] < 0.1 * before["meanAbsDisplacement"]
    shift = 1000 * (GROW - 1) * np.linalg.norm(limit0, axis=1)
    assert report["refitShiftMeanMm"] == pytest.approx(shift.mean(), rel=0.05)


def test_offsets_are_brought_into_the_bind_pose(grown_scan, tmp_path: Path) -> None:
    from pipeline.stages.template import refit_cast

    vertices, triangles = grown_scan
    # The scan in a pose: the template's single joint rotated and moved, the scan with it (an irregular shape,
    # so that the offsets differ from vertex to vertex and a wrong rotation would show).
    shape = vertices * [1.0, 0.95, 1.05] + [0.04, -0.02, 0.03]
    pose = _rigid(1.1, [0.3, 1.0, -0.4], [0.2, -0.5, 1.5])
    posed = shape @ pose[:3, :3].T + pose[:3, 3]
    rest = refit_cast(_job(_scan_layer(tmp_path / "rest.usdc", shape, triangles), BOX, np.eye(4)))
    moved = refit_cast(_job(_scan_layer(tmp_path / "posed.usdc", posed, triangles), BOX, pose))
    assert rest["measured"].all() and moved["measured"].all()
    np.testing.assert_allclose(moved["offsets"], rest["offsets"], atol=2e-6)  # the scan layer is float32
    assert np.ptp(np.linalg.norm(rest["offsets"], axis=1)) > 0.01
