"""The displacement evaluation (pipeline.metrics.displacement) against a synthetic truth with a known answer.

The template is the level-4 limit surface of a cube cage (radii 0.8395-0.8660), the truth a finely tessellated
sphere of radius 0.85. Measured samples carry the analytic ray-sphere distance, so the displaced surface lies on
the sphere to within its tessellation (< 0.07 mm); filled samples carry it plus 2 mm, so they lie 2 mm outside.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.core.subdivision import Subdivision
from pipeline.metrics.displacement import displaced_errors, rows, summarise

RADIUS = 0.85
CUBE = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]],
                dtype=float)
CUBE_FACES = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
OFFSET = 0.002


def sphere_distance(origins: np.ndarray, normals: np.ndarray, radius: float) -> np.ndarray:
    """The root of |o + t n| = radius nearest to t = 0."""
    b = np.einsum("ij,ij->i", origins, normals)
    c = np.einsum("ij,ij->i", origins, origins) - radius**2
    root = np.sqrt(b * b - c)
    roots = np.stack([-b + root, -b - root], axis=1)
    return roots[np.arange(len(b)), np.argmin(np.abs(roots), axis=1)]


@pytest.fixture(scope="module")
def case():
    positions, normals, _ = Subdivision([4] * 6, np.ravel(CUBE_FACES), 8).limit(CUBE, 4)
    mesh = trimesh.creation.icosphere(subdivisions=6, radius=RADIUS)
    truth = np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces, dtype=np.int64)
    exact = sphere_distance(positions, normals, RADIUS)
    # Holes: the samples above z = 0.5 (a cap) and every seventh sample.
    measured = (positions[:, 2] < 0.5) & (np.arange(len(positions)) % 7 != 0)
    d = np.where(measured, exact, exact + OFFSET)
    return positions, normals, d, measured, truth


def test_measured_samples_lie_on_the_truth_and_filled_ones_off_it(case) -> None:
    positions, normals, d, measured, (vertices, triangles) = case
    errors = displaced_errors(positions, normals, d, vertices, triangles)
    assert errors.shape == (len(positions),)
    assert errors[measured].max() < 7e-5  # the sphere's tessellation error
    # 2 mm along the template normal (within 3 degrees of the sphere's) beyond the tessellated sphere.
    np.testing.assert_allclose(errors[~measured], OFFSET, atol=7e-5)
    # No displacement: the template's own distance to the sphere (0 to 16 mm).
    template = displaced_errors(positions, normals, np.zeros(len(d)), vertices, triangles)
    np.testing.assert_allclose(template, np.abs(np.linalg.norm(positions, axis=1) - RADIUS), atol=7e-5)


def test_summary_pools_examples_and_reports_per_scan(case) -> None:
    positions, normals, d, measured, (vertices, triangles) = case
    errors = displaced_errors(positions, normals, d, vertices, triangles)
    exact = displaced_errors(positions, normals, np.where(measured, d, d - OFFSET), vertices, triangles)
    everything = np.ones(len(d), dtype=bool)
    result = summarise({"a": (errors, measured), "b": (exact, everything)})  # b: fully measured
    assert result["coverage"]["mean"] == pytest.approx((measured.mean() + 1.0) / 2)
    assert result["coverage"]["min"] == pytest.approx(measured.mean())
    assert result["measured_error_mm"]["mean"] < 0.07 and result["measured_error_mm"]["p95"] < 0.07
    assert result["filled_error_mm"]["mean"] == pytest.approx(2.0, abs=0.07)
    assert result["filled_error_mm"]["p95"] == pytest.approx(2.0, abs=0.07)
    assert result["samples"] == {"measured": int(measured.sum()) + len(d), "filled": int((~measured).sum())}
    assert result["per_scan"]["a"]["filled_mean_mm"] == pytest.approx(2.0, abs=0.07)
    assert result["per_scan"]["b"]["filled_mean_mm"] is None and result["per_scan"]["b"]["coverage"] == 1.0
    labels = [label for label, _ in rows(result)]
    assert any("filled" in label for label in labels) and any("coverage" in label for label in labels)


def test_no_filled_samples_gives_none_not_nan() -> None:
    result = summarise({"a": (np.full(10, 1e-4), np.ones(10, dtype=bool))})
    assert result["filled_error_mm"] == {"mean": None, "median": None, "p95": None}
    assert rows(result)[2][1] == "- / -"


def test_parts_name_the_rings_and_share_the_filled_error(case) -> None:
    from pipeline.metrics.displacement import sample_parts

    positions, normals, d, measured, (vertices, triangles) = case
    sub = Subdivision([4] * 6, np.ravel(CUBE_FACES), 8)
    names = [f"{'top' if p[2] > 0 else 'bottom'}.{k}" for k, p in enumerate(CUBE)]
    part, labels = sample_parts(np.asarray(CUBE_FACES), names, sub.face_grids(4))
    assert labels == ["bottom", "bottom+top", "top"] and part.shape == (len(d),)
    np.testing.assert_array_equal(part[sub.face_grids(4)[1, 1:-1, 1:-1]], labels.index("top"))  # face 1: z = +1
    errors = displaced_errors(positions, normals, d, vertices, triangles)
    result = summarise({"a": (errors, measured)}, (part, labels))
    shares = [result["per_part"][k]["filled_error_share"] for k in labels]
    assert sum(shares) == pytest.approx(1.0)
    assert result["per_part"]["top"]["coverage"] == 0.0  # the top face lies in the cap z > 0.5, a hole
    assert result["per_part"]["top"]["filled_mean_mm"] == pytest.approx(2.0, abs=0.07)


def test_examples_with_undetermined_poses_are_pooled_apart() -> None:
    from pipeline.body.model import undetermined_examples

    good = (np.full(10, 0.001), np.arange(10) < 5)  # 1 mm everywhere, half filled
    guessed = (np.full(10, 0.1), np.arange(10) < 5)  # 100 mm: its arm was posed from two markers
    excluded = undetermined_examples({"good": "arm", "guessed": "arm", "torso": "torso"},
                                     [("guessed", "l_elbow"), ("torso", "l_elbow"), ("good", "nope")])
    assert excluded == {"guessed": ("l_elbow",)}  # the torso set does not own the elbow
    result = summarise({"good": good, "guessed": guessed}, excluded=excluded)
    assert result["filled_error_mm"]["mean"] == pytest.approx(1.0)
    assert result["filled_error_all_mm"]["mean"] == pytest.approx(50.5)
    assert result["samples"] == {"measured": 5, "filled": 5}
    assert result["excluded"] == {"guessed": ["l_elbow"]} and set(result["per_scan"]) == {"good", "guessed"}


def test_samples_the_body_never_reads_are_pooled_apart() -> None:
    # A torso scan's arm: 100 mm off where filled, but the body never reads it.
    errors = np.where(np.arange(10) < 5, 0.002, 0.1)
    measured = np.arange(10) % 2 == 0
    read = {"torso": np.arange(10) < 5}
    parts = (np.where(np.arange(10) < 5, 0, 1), ["chest", "l_hand"])
    result = summarise({"torso": (errors, measured)}, parts, read=read)
    assert result["filled_error_mm"]["mean"] == pytest.approx(2.0)
    assert result["measured_error_mm"]["mean"] == pytest.approx(2.0)
    assert result["filled_error_all_mm"]["mean"] == pytest.approx(0.4 * 2.0 + 0.6 * 100.0)
    assert result["samples"] == {"measured": 3, "filled": 2} and result["read_share"] == pytest.approx(0.5)
    assert result["per_part"]["l_hand"]["read_share"] == 0.0 and result["per_part"]["l_hand"]["filled_mean_mm"] is None
    assert result["per_part"]["chest"]["filled_error_share"] == pytest.approx(1.0)
    assert result["per_scan"]["torso"]["filled_mean_mm"] == pytest.approx(result["filled_error_all_mm"]["mean"])
