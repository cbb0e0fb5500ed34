"""Marker finding and automatic labelling: hand-made colour fields, rigid segments, a virtual session."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from pipeline.core.labelling import kabsch, label_dots
from pipeline.core.markerfind import find_dots, laplacian_response

SKIN = np.array([224, 172, 150])
PALETTE = np.array([[205, 30, 35], [30, 160, 60], [35, 70, 210], [235, 215, 40]], dtype=np.float64)


def _grid_scan(nx=120, ny=120, pitch=(0.005, 0.002)):
    """A flat range grid (metres) triangulated like a scanner export: points, faces."""
    x, y = np.meshgrid(np.arange(nx) * pitch[0], np.arange(ny) * pitch[1])
    points = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    i = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return points, faces


def _paint(points, centres, colours, radius, rng):
    colour = np.tile(SKIN, (len(points), 1)).astype(np.float64) + rng.normal(0, 2, (len(points), 3))
    for c, k in zip(centres, colours, strict=True):
        colour[np.linalg.norm(points - c, axis=1) <= radius] = PALETTE[k]
    return np.clip(colour, 0, 255).astype(np.uint8)


def test_laplacian_cancels_skin_and_keeps_dots():
    rng = np.random.default_rng(0)
    points, _ = _grid_scan()
    # A slow skin-tone gradient (shading) must not respond; a dot must.
    colours = _paint(points, [np.array([0.3, 0.12, 0.0])], [2], 0.005, rng).astype(np.float64)
    colours += 30 * points[:, :1] / points[:, 0].max()
    response, _ = laplacian_response(points, np.clip(colours, 0, 255).astype(np.uint8), 0.015)
    magnitude = np.linalg.norm(response, axis=1)
    dot = np.linalg.norm(points - [0.3, 0.12, 0.0], axis=1) <= 0.005
    far = np.linalg.norm(points - [0.3, 0.12, 0.0], axis=1) > 0.03
    assert magnitude[dot].min() > 100 and np.percentile(magnitude[far], 99) < 15


def test_find_dots_on_hand_made_field():
    rng = np.random.default_rng(1)
    points, faces = _grid_scan()
    radius = 0.005
    centres = np.array([[0.1, 0.05, 0], [0.2, 0.1, 0], [0.33, 0.07, 0], [0.45, 0.15, 0], [0.25, 0.2, 0]])
    centres[:, :2] += rng.uniform(-0.002, 0.002, (len(centres), 2))  # off the sample grid
    kinds = [0, 1, 2, 3, 0]
    colours = _paint(points, centres, kinds, radius, rng)
    # A blob far too big (a patch of coloured clothing) and a speck far too small: not markers.
    colours[np.linalg.norm(points - [0.45, 0.04, 0], axis=1) <= 0.02] = PALETTE[1]
    colours[np.argmin(np.linalg.norm(points - [0.52, 0.2, 0], axis=1))] = PALETTE[2]
    dots = find_dots(points, faces, colours, PALETTE, radius)
    assert len(dots) == len(centres)
    order = [int(np.argmin(np.linalg.norm(dots.positions - c, axis=1))) for c in centres]
    error = np.linalg.norm(dots.positions[order] - centres, axis=1)
    assert error.max() < 0.0015  # well below the 5 mm pitch
    assert list(dots.colour[order]) == kinds
    assert np.all(dots.confidence > 0.5)


def test_dot_cut_by_the_edge_of_the_scan():
    """A dot mostly beyond the edge of the data is rejected; one mostly inside is kept, less trusted."""
    rng = np.random.default_rng(2)
    points, faces = _grid_scan()
    radius = 0.005
    outside = np.array([-0.004, 0.12, 0.0])
    assert len(find_dots(points, faces, _paint(points, [outside], [3], radius, rng), PALETTE, radius)) == 0
    inside = np.array([0.0015, 0.12, 0.0])
    dots = find_dots(points, faces, _paint(points, [inside], [3], radius, rng), PALETTE, radius)
    assert len(dots) == 1 and dots.confidence[0] <= 0.5
    assert np.linalg.norm(dots.positions[0] - inside) < radius


def _segments_scene(rng):
    """Three chained rigid segments with 8 markers each, colours cycling over 4."""
    offsets = np.array([[0.3 * g, 0.0, 0.0] for g in range(3)])
    reference = np.concatenate([rng.uniform([-0.1, 0, -0.05], [0.1, 0.2, 0.05], (8, 3)) + o for o in offsets])
    colour = np.arange(24) % 4
    segment = np.repeat(np.arange(3), 8)
    return reference, colour, segment, np.array([-1, 0, 1])


def _rotation(axis, degrees):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(degrees) * np.asarray(axis) / np.linalg.norm(axis)).as_matrix()


def test_label_dots_recovers_chained_segments():
    rng = np.random.default_rng(3)
    reference, colour, segment, parent = _segments_scene(rng)
    # Pose: root moves a little, each child rotates about its proximal end.
    moved = reference.copy()
    r0, t0 = _rotation([0, 1, 0], 10), np.array([0.02, 0.0, 0.01])
    moved = moved @ r0.T + t0
    for g, angle in ((2, 50), (1, 35)):  # distal first, so each joint is carried by its parents
        pivot = np.array([0.3 * g - 0.11, 0.1, 0]) @ r0.T + t0  # the joint, at the proximal end
        rot = _rotation([0, 0, 1], angle)
        ids = segment >= g
        moved[ids] = (moved[ids] - pivot) @ rot.T + pivot
    seen = rng.random(24) > 0.2
    order = rng.permutation(np.flatnonzero(seen))
    dots = moved[order] + rng.normal(0, 0.001, (len(order), 3))
    result = label_dots(reference, colour, segment, parent, np.ones(24, bool), dots, colour[order], rng)
    labelled = result.marker >= 0
    assert labelled.mean() > 0.9
    assert np.array_equal(result.marker[labelled], order[labelled])
    assert not result.doubtful[labelled].any()


def test_ambiguous_label_is_doubtful():
    rng = np.random.default_rng(4)
    reference, colour, segment, parent = _segments_scene(rng)
    # Two markers of one colour 1.5 cm apart on the root segment: either dot could be either.
    reference[4] = reference[0] + [0.015, 0, 0]
    colour[4] = colour[0]
    dots = reference + rng.normal(0, 0.002, reference.shape)
    result = label_dots(reference, colour, segment, parent, np.ones(24, bool), dots, colour, rng)
    assert result.doubtful[[0, 4]].all()
    assert not result.doubtful[np.setdiff1d(np.arange(24), [0, 4])].any()


def test_kabsch_recovers_a_rigid_motion():
    rng = np.random.default_rng(5)
    source = rng.normal(size=(10, 3))
    rot, t = _rotation([1, 2, 3], 77), np.array([0.1, -0.2, 0.3])
    r, tt = kabsch(source, source @ rot.T + t)
    np.testing.assert_allclose(r, rot, atol=1e-12)
    np.testing.assert_allclose(tt, t, atol=1e-12)


# ----------------------------------------------------------------------------------- session


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    from pipeline.builder import build
    from pipeline.synth.session import synthesize

    root = tmp_path_factory.mktemp("markers")
    synthesize(root / "session", "quick", seed=5, only=("arm_05", "arm_12", "shoulder_03", "shoulder_07",
                                                          "torso_04", "torso_08"))
    build(root / "session", root / "asset")
    return root


def test_markers_against_truth(built):
    from pipeline.asset import open_asset
    from pipeline.metrics.markers import section as markers_section
    from pipeline.session import load_session

    layout, session_dir = open_asset(built / "asset")
    session = load_session(session_dir)
    m = markers_section(layout, session, session.truth_dir)
    assert m["recall"] >= 0.98
    assert m["precision"] >= 0.99
    assert m["position_error_mm"]["mean"] <= 1.0
    assert m["label_accuracy"] >= 0.995 and m["wrong_labels"] == 0
    assert m["labelled"] >= 0.6 * (m["labelled"] + m["unlabelled"] + m["doubtful"])


def test_marker_layers_validate_and_compose(built):
    from pxr import Usd, UsdValidation

    path = built / "asset" / "scans" / "arm_05.markers.usda"
    stage = Usd.Stage.Open(str(path))
    assert stage.GetPrimAtPath("/arm_05/surface").IsValid()  # the sublayered scan
    markers = [p for p in stage.Traverse() if p.GetTypeName() == "PosableMarker"]
    assert markers and all(p.GetAttribute("posable:status").Get() in ("labelled", "doubtful", "unlabelled")
                           for p in markers)
    assert stage.GetPrimAtPath("/arm_05/markers").HasAPI("PosableProvenanceAPI")
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    assert [e.GetMessage() for e in errors if e.GetType() == UsdValidation.ValidationErrorType.Error] == []


def test_hand_override_wins(built, tmp_path):
    import shutil

    import tomli_w

    from pipeline.builder import build
    from pipeline.session import load_session
    from pipeline.usd.markers import read_markers

    session = tmp_path / "session"
    shutil.copytree(built / "session", session)
    before = {r.label: r for r in read_markers(built / "asset" / "scans" / "torso_04.markers.usda")
              if r.status == "labelled"}
    a, b = sorted(before)[:2]
    s = load_session(session)
    colour_of = {m.label: m.colour for m in s.markerset.markers}
    if colour_of[a] != colour_of[b]:  # relabel dot a as another marker of its colour, if one exists
        b = next(m.label for m in s.markerset.markers if m.colour == colour_of[a] and m.label != a)
    row = ",".join([b, *map(str, before[a].position)])
    (session / "labels" / "torso_04.csv").write_text(f"label,x,y,z\n{row}\n")
    import tomllib

    doc = tomllib.loads((session / "session.toml").read_text())
    for scan in doc["scans"]:
        if scan["name"] == "torso_04":
            scan["labels"] = "labels/torso_04.csv"
    (session / "session.toml").write_text(tomli_w.dumps(doc))
    build(session, tmp_path / "asset")
    after = read_markers(tmp_path / "asset" / "scans" / "torso_04.markers.usda")
    override = [r for r in after if r.label == b and r.status == "labelled"]
    assert len(override) == 1 and override[0].source == "hand"
    assert np.allclose(override[0].position, before[a].position)
    assert not any(r.label == a and r.position == before[a].position for r in after)


def test_cli_markers_table_and_evaluate_json(built, tmp_path):
    out = tmp_path / "metrics.json"
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "markers", str(built / "asset")],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and "torso_08" in proc.stdout and "labelled" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "evaluate", str(built / "asset"), "--json", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    import json

    metrics = json.loads(out.read_text())["markers"]
    assert set(metrics) >= {"recall", "precision", "position_error_mm", "label_accuracy", "doubtful"}


def test_labels_naming_unknown_marker_exit_2(built, tmp_path):
    import shutil

    session = tmp_path / "session"
    shutil.copytree(built / "session", session)
    (session / "labels" / "reference.csv").write_text("label,x,y,z\nNOSUCH01,0.1,0.2,0.3\n")
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "build", str(session), str(tmp_path / "asset")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "reference.csv:2" in lines[0] and "NOSUCH01" in lines[0]
    assert not list((tmp_path / "asset" / "scans").glob("*.markers.usda"))
