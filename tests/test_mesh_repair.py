"""Scan-mesh defects are mended (faces dropped), counted in the report and the scan layer, never a reason to refuse
a body (pipeline/core/meshrepair.py; docs/design.md, "Ingest").

The defects that were bad input before (the corpus's NaN and infinite vertex, zero-area and duplicate face
cases) are built here the same way, on a virtual scan, and must now ingest."""

from __future__ import annotations

import shutil

import numpy as np
import plyfile
import pytest

from pipeline.builder import build
from pipeline.core.meshrepair import face_pieces, repair_faces, repair_summary, stand_ins
from pipeline.errors import InputError
from pipeline.formats.ply import read_ply
from pipeline.usd.scans import read_scan_layer

# ------------------------------------------------------------------------------------------------
# the kernel


def _grid(n: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """An n x n grid of points 1 cm apart, two triangles per cell."""
    y, x = np.mgrid[0:n, 0:n]
    points = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)] * 0.01
    i = (y[:-1, :-1] * n + x[:-1, :-1]).ravel()
    faces = np.concatenate([np.c_[i, i + 1, i + n + 1], np.c_[i, i + n + 1, i + n]])
    return points, faces


def test_clean_mesh_is_kept_whole():
    points, faces = _grid()
    repair = repair_faces(points, faces)
    assert repair.kept.all() and repair.dropped_faces == 0
    np.testing.assert_array_equal(repair.faces, faces)
    assert set(repair.counts.values()) == {0}


def test_each_defect_is_dropped_and_counted():
    points, faces = _grid()
    n = len(points)
    points = np.vstack([points, [[0.5, 0.5, np.nan]], [[0.015, 0.0, 0.0]], [[1.0, 1.0, 1.0]]])  # NaN, midpoint, stray
    extra = np.array([
        [1, 2, n + 1],          # zero area: the midpoint lies on edge 1-2 (x 0.01 .. 0.02)
        [2, 2, 3],              # zero area: a repeated corner
        [faces[4, 1], faces[4, 2], faces[4, 0]],  # duplicate, corners rotated
        [faces[5, 0], faces[5, 2], faces[5, 1]],  # duplicate, flipped
        [0, 1, n],              # uses the NaN vertex
    ])
    all_faces = np.vstack([faces, extra])
    repair = repair_faces(points, all_faces)
    c = repair.counts
    assert (c["zeroAreaFaces"], c["duplicateFaces"], c["nonFiniteFaces"], c["nonFiniteVertices"]) == (2, 2, 1, 1)
    assert c["unreferencedVertices"] == 2  # the midpoint (only on a dropped face) and the stray point
    np.testing.assert_array_equal(repair.faces, faces)  # the first of each duplicate pair is kept, order unchanged
    assert repair.kept[: len(faces)].all() and not repair.kept[len(faces):].any()
    assert repair_summary([c, {}]) == "dropped 2 zero-area, 2 duplicate and 1 NaN-vertex faces in 1 scan"


def test_non_manifold_edges_are_counted_not_dropped():
    points, faces = _grid(3)
    points = np.vstack([points, [[0.005, 0.0, 0.01]]])
    fin = np.array([[0, 1, len(points) - 1]])  # a third face on boundary edge 0-1 ... and 0-4 from the grid
    fin2 = np.array([[0, 4, len(points) - 1]])
    repair = repair_faces(points, np.vstack([faces, fin, fin2]))
    assert repair.dropped_faces == 0
    assert repair.counts["nonManifoldEdges"] == 1  # edge 0-4 is the grid's diagonal: two faces, plus fin2


def test_small_pieces_dropped_only_when_asked_and_small():
    points, faces = _grid(12)  # 242 faces
    far = points[[0, 1, 12]] + np.array([0.0, 0.0, 1.0])
    points = np.vstack([points, far])
    stool = np.array([[len(points) - 3, len(points) - 2, len(points) - 1]])
    all_faces = np.vstack([faces, stool])
    assert np.array_equal(np.unique(face_pieces(all_faces, len(points))), [0, 1])
    assert repair_faces(points, all_faces).dropped_faces == 0
    repair = repair_faces(points, all_faces, keep_largest_piece=True)
    assert (repair.counts["smallPieceFaces"], repair.counts["smallPieces"]) == (1, 1)
    np.testing.assert_array_equal(repair.faces, faces)
    kept = repair_faces(points, all_faces, keep_largest_piece=True, must_keep=np.array([len(points) - 1]))
    assert kept.dropped_faces == 0  # a piece with a marker dot on it stays


def test_stand_ins_copy_the_nearest_finite_vertex_in_file_order():
    points = np.arange(18, dtype=float).reshape(6, 3)
    points[[0, 3, 4]] = np.nan
    np.testing.assert_array_equal(stand_ins(points), [1, 1, 2, 2, 5, 5])


# ------------------------------------------------------------------------------------------------
# through the ingest stage: the corpus's old refusals, mended


def _write_ply(path, points, faces, colours) -> None:
    """A binary PLY as a scanner might write it, NaN coordinates and all (write_ply refuses them)."""
    vertex = np.empty(len(points), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"),
                                          ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for i, axis in enumerate("xyz"):
        vertex[axis] = points[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        vertex[channel] = colours[:, i]
    face = np.empty(len(faces), dtype=[("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = faces
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex"), plyfile.PlyElement.describe(face, "face")],
                    text=False).write(str(path))


def _reference_only(small_session, root):
    """The small session cut to its reference scan, and that scan's arrays."""
    import tomllib

    import tomli_w

    shutil.copytree(small_session, root)
    doc = tomllib.loads((root / "session.toml").read_text())
    doc["scans"] = [s for s in doc["scans"] if s["name"] == doc["reference_scan"]]
    (root / "session.toml").write_text(tomli_w.dumps(doc))
    ply = root / doc["scans"][0]["file"]
    points, faces, colours, _ = read_ply(ply)
    return ply, points, faces, colours


def _spoiled(points, faces, colours):
    """The corpus's four faults at once: vertex 7 NaN, vertex 11 infinite, a sliver face on face 0's first edge
    and face 3 repeated with its corners rotated."""
    p = points.astype(np.float64).copy()
    p[7, 1], p[11, 0] = np.nan, np.inf
    a, b = faces[0, 0], faces[0, 1]
    p = np.vstack([p, (p[a] + p[b]) / 2])
    c = np.vstack([colours, colours[a]])
    f = np.vstack([faces, [[a, b, len(points)]], np.roll(faces[3], 1)])
    return p, f, c


def test_defective_scan_is_mended_counted_and_ingested(small_session, tmp_path):
    ply, points, faces, colours = _reference_only(small_session, tmp_path / "s")
    p, f, c = _spoiled(points, faces, colours)
    _write_ply(ply, p, f, c)
    nan_faces = int(np.isin(f, [7, 11]).any(axis=1).sum())
    report = build(tmp_path / "s", tmp_path / "a", stages=("ingest",))[0]
    assert report.status == "ran"
    assert f"dropped 1 zero-area, 1 duplicate and {nan_faces} NaN-vertex faces in 1 scan" in report.summary
    layer_points, layer_faces, layer_colours, meta = read_scan_layer(tmp_path / "a" / "scans" / "reference.usdc")
    repairs = meta["repairs"]
    assert (repairs["zeroAreaFaces"], repairs["duplicateFaces"], repairs["nonFiniteVertices"]) == (1, 1, 2)
    assert repairs["nonFiniteFaces"] == nan_faces
    assert report.details["repairs"]["reference"] == repairs
    assert len(layer_points) == len(p) and np.isfinite(layer_points).all()  # every vertex keeps its index
    np.testing.assert_array_equal(layer_points[7], layer_points[stand_ins(p)[7]])
    keep = ~np.isin(faces, [7, 11]).any(axis=1)
    np.testing.assert_array_equal(layer_faces, faces[keep])  # the file's faces, less the defective, in order
    np.testing.assert_array_equal(layer_colours[7], c[stand_ins(p)[7]])
    finite = np.isfinite(p).all(axis=1)
    np.testing.assert_allclose(layer_points[finite], p[finite], atol=1e-7)


def test_a_scan_with_nothing_usable_left_is_refused(tmp_path):
    from pipeline.stages.ingest import checked_scan

    points, faces = _grid(12)
    colours = np.zeros((len(points), 3), np.uint8)
    flat = faces.copy()
    flat[:, 2] = flat[:, 1]  # every face repeats a corner
    with pytest.raises(InputError, match=r"no faces left: all 242 are defective \(242 zero-area faces\)"):
        checked_scan(tmp_path / "s.ply", points * 50, flat, colours, 1.0, "m")
    with pytest.raises(InputError, match="only 9 vertices are on usable faces"):
        checked_scan(tmp_path / "s.ply", points * 50, faces[:4], colours, 1.0, "m")
    repair = checked_scan(tmp_path / "s.ply", points * 50, np.vstack([faces, flat]), colours, 1.0, "m")
    assert repair.counts["zeroAreaFaces"] == 242 and len(repair.faces) == 242


def test_unwelded_views_within_reach_are_one_piece():
    """A scan's views are not welded: two grids side by side, 1 cm apart, are one body piece, not two."""
    points, faces = _grid(12)
    second = points + np.array([0.12, 0.0, 0.0])  # the first grid spans 0 .. 0.11 m
    both_points = np.vstack([points, second])
    both_faces = np.vstack([faces, faces[:20] + len(points)])  # a small strip of the second view
    assert len(np.unique(face_pieces(both_faces, len(both_points)))) == 2
    assert len(np.unique(face_pieces(both_faces, len(both_points), both_points, 0.03))) == 1
    assert repair_faces(both_points, both_faces, keep_largest_piece=True).dropped_faces == 0


def test_a_piece_near_the_body_is_kept_a_far_one_dropped():
    """``far``: a fragment beside the body (a hole's far rim) stays, a stool 1 m off goes."""
    points, faces = _grid(12)  # 0 .. 0.11 m, reach 3 edges: 3 cm
    fragment = points[[0, 1, 12]] + np.array([0.0, -0.05, 0.0])  # 4 cm below the grid: a piece of its own
    stool = points[[0, 1, 12]] + np.array([0.0, 0.0, 1.0])
    all_points = np.vstack([points, fragment, stool])
    n = len(points)
    all_faces = np.vstack([faces, [[n, n + 1, n + 2]], [[n + 3, n + 4, n + 5]]])
    assert repair_faces(all_points, all_faces, keep_largest_piece=True).counts["smallPieces"] == 2
    repair = repair_faces(all_points, all_faces, keep_largest_piece=True, far=0.05)
    assert (repair.counts["smallPieceFaces"], repair.counts["smallPieces"]) == (1, 1)
    np.testing.assert_array_equal(repair.faces, all_faces[:-1])


def test_ingest_drops_a_grey_stool_never_a_marker_coloured_piece(tmp_path):
    from pipeline.stages.ingest import checked_scan

    points, faces = _grid(12)
    stool = points[[0, 1, 12]] + np.array([0.0, 0.0, 1.0])
    all_points = np.vstack([points, stool]) * 20  # a body-sized grid, 2.2 m across
    all_faces = np.vstack([faces, [[len(points), len(points) + 1, len(points) + 2]]])
    colours = np.full((len(all_points), 3), 128, np.uint8)
    red = ((205, 30, 35),)
    assert checked_scan(tmp_path / "s.ply", all_points, all_faces, colours, 1.0, "m", red).dropped_faces == 1
    colours[-1] = (200, 40, 40)  # a red dot's sample on the stool: the piece stays
    assert checked_scan(tmp_path / "s.ply", all_points, all_faces, colours, 1.0, "m", red).dropped_faces == 0
    # in mm the stool is 20 m off, the gap 50 mm: still dropped
    colours[-1] = 128
    assert checked_scan(tmp_path / "s.ply", all_points * 1000, all_faces, colours, 0.001, "mm", red).dropped_faces == 1


def test_the_pieces_rule_changes_nothing_on_the_virtual_session(small_session):
    """Its scans' stray fragments (2-10 faces) lie 21-25 mm off the body, within PIECE_GAP_M: every face stays."""
    from pipeline.formats.meshes import read_scan_mesh
    from pipeline.session import load_session
    from pipeline.stages.ingest import checked_scan

    session = load_session(small_session)
    palette = tuple(session.markerset.colours.values())
    for scan in session.scans:
        mesh = read_scan_mesh(scan.file)
        repair = checked_scan(scan.file, mesh.points, mesh.faces, mesh.colours, 1.0, "m", palette)
        assert repair.counts["smallPieceFaces"] == 0, scan.name
        np.testing.assert_array_equal(repair.faces, repair_faces(mesh.points, mesh.faces).faces)
