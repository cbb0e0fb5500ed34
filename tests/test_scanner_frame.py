"""Scans in any rigid frame and length unit (issue #27): the scanner-to-posable transform from the reference labels.

The kernel (:mod:`pipeline.core.subjectframe`) is checked on a virtual session's reference labels moved into known
random frames: the fit is equivariant, so the transform found in the moved frame, composed with the move, is the one
found in posable's frame. The end-to-end test builds the small virtual session written as a studio's scanner would
(Z up, mm, turned 35 degrees, 1.5 m off; textured OBJ scans standing on a turntable) and compares its rig with the
posable-frame build's.
"""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL_SCANS

from pipeline.core import subjectframe as sf
from pipeline.errors import InputError
from pipeline.session import UNITS_TO_METRES, load_session, read_labels
from pipeline.stages.ingest import FRAME_SNAP_DEGREES, FRAME_SNAP_METRES, scanner_frame, template_joint_positions

ROTATION_DEG = 1e-9
"""Bound on the recovered rotation's error (the angle of its skew part): the fit is closed form and equivariant, so
only rounding is left: measured under 3e-14 degrees for all four cases."""
TRANSLATION_M = 1e-12
"""Bound on the recovered translation's error, metres: rounding, measured under 7e-16 m for all four cases."""


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    return q if np.linalg.det(q) > 0 else -q


def _turned_about(axis: np.ndarray, degrees: float) -> np.ndarray:
    from pipeline.core.kinematics import axis_rotation

    return np.asarray(axis_rotation(np.asarray(axis, dtype=np.float64), np.radians(degrees)))


@pytest.fixture(scope="module")
def reference_fit(small_session: Path):
    """The reference labels of the small virtual session, their joints' template positions, the pairs."""
    session = load_session(small_session)
    labels = read_labels(session.scan("reference").labels, session.markerset)
    joints = template_joint_positions()
    joint_of = {m.label: m.joint for m in session.markerset.markers}
    names = sorted(labels)
    index = {n: i for i, n in enumerate(names)}
    pairs = np.array([(index[a], index[b]) for a, b in session.markerset.mirror_pairs if a in index and b in index])
    kinds = sorted({joint_of[n] for n in names})
    return (np.array([labels[n] for n in names]), np.array([joints[joint_of[n]] for n in names]),
            np.array([kinds.index(joint_of[n]) for n in names]), pairs, session)


def _fit(markers, targets, joint, pairs, metres_per_unit=1.0, up=None, front=None) -> sf.SubjectFrame:
    return sf.fit_subject_frame(markers, targets, joint, pairs, metres_per_unit, up, front)


def test_the_virtual_session_is_in_posables_frame(reference_fit) -> None:
    markers, targets, joint, pairs, session = reference_fit
    frame = _fit(markers, targets, joint, pairs)
    assert frame.up_snapped and np.array_equal(frame.up, [0.0, 1.0, 0.0])
    assert frame.angle_deg < 0.1 and frame.offset_m < FRAME_SNAP_METRES  # measured 0.03 deg, 0.12 m
    assert frame.angle_deg < FRAME_SNAP_DEGREES
    assert abs(frame.marker_scale - 1.0) < 0.2  # the markers sit off their joints: 0.92 measured
    found, posables = scanner_frame(session)
    assert posables and np.array_equal(found.matrix, np.eye(4))  # exactly today's points


CASES = {"z_up_turned_mm": ((0, 0, 1), "mm"), "y_up_turned_cm": ((0, 1, 0), "cm"), "x_down_dm": ((-1, 0, 0), "dm"),
         "tilted_in": (None, "in")}


@pytest.mark.parametrize("case", list(CASES))
def test_a_known_similarity_is_recovered(reference_fit, case: str) -> None:
    """Scanner coordinates ``q = (R p + t) / m`` of posable's points ``p``: the fit on ``q``, composed with the
    move, is the fit on ``p``. A level scanner (up along one of its axes, the subject turned any way about it) has
    its up snapped in both frames; a tilted one is compared with snapping off."""
    markers, targets, joint, pairs, _ = reference_fit
    rng = np.random.default_rng(list(CASES).index(case))
    up, units = CASES[case]
    if up is None:
        rotation, snap = _random_rotation(rng), 0.0
    else:
        up_axis = np.array(up, dtype=np.float64)
        rotation = _turned_about(up_axis, rng.uniform(-180, 180)) @ _rotation_taking(np.array([0.0, 1, 0]), up_axis)
        snap = sf.SNAP_DEGREES
    offset = rng.uniform(-2.0, 2.0, 3)
    metres = UNITS_TO_METRES[units]
    truth = sf.fit_subject_frame(markers, targets, joint, pairs, 1.0, snap_degrees=snap)
    found = sf.fit_subject_frame((markers @ rotation.T + offset) / metres, targets, joint, pairs, metres,
                                 snap_degrees=snap)
    assert found.up_snapped == (up is not None)
    move = np.eye(4)
    move[:3, :3], move[:3, 3] = rotation / metres, offset / metres
    composed = found.matrix @ move
    residual = composed[:3, :3] @ truth.rotation.T
    skew = residual - residual.T
    angle = np.degrees(np.arcsin(min(np.linalg.norm([skew[2, 1], skew[0, 2], skew[1, 0]]) / 2, 1.0)))
    assert angle < ROTATION_DEG and np.trace(residual) > 2.9
    np.testing.assert_allclose(composed[:3, 3], truth.translation, rtol=0, atol=TRANSLATION_M)
    assert found.marker_scale / metres == pytest.approx(truth.marker_scale, rel=1e-9)


def _rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A proper rotation taking unit ``a`` onto unit ``b``."""
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        if c > 0:
            return np.eye(3)
        other = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
        axis = np.cross(a, other)
        return _turned_about(axis / np.linalg.norm(axis), 180.0)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def test_a_given_up_and_front_are_honoured(reference_fit) -> None:
    markers, targets, joint, pairs, _ = reference_fit
    frame = _fit(markers, targets, joint, pairs, up="+y", front="+z")
    np.testing.assert_array_equal(frame.rotation, np.eye(3))
    # a scanner with Z up facing -X: posable's +Y is the scanner's +Z, +Z its -X
    swap = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]]).T  # posable -> scanner
    frame = _fit(markers @ swap.T, targets, joint, pairs, up="+z", front="-x")
    np.testing.assert_allclose(frame.rotation @ swap, np.eye(3), atol=1e-12)
    assert sf.describe(frame, "m").startswith("Z up, facing -X")


@pytest.mark.parametrize(("declared", "actual"), [("m", "mm"), ("mm", "m"), ("cm", "in"), ("m", "cm"), ("in", "mm")])
def test_a_units_slip_in_the_reference_labels_is_refused(reference_fit, declared: str, actual: str) -> None:
    markers, targets, joint, pairs, _ = reference_fit
    frame = _fit(markers / UNITS_TO_METRES[actual], targets, joint, pairs, UNITS_TO_METRES[declared])
    problem = sf.units_problem(frame.marker_scale, UNITS_TO_METRES[declared], UNITS_TO_METRES)
    assert problem is not None and f"'{actual}'" in problem
    assert sf.units_problem(frame.marker_scale, UNITS_TO_METRES[actual], UNITS_TO_METRES) is None


def _copy(session: Path, to: Path) -> Path:
    shutil.copytree(session, to, ignore=shutil.ignore_patterns("truth", "motion"))
    return to


def test_the_session_names_the_reference_scan_and_the_units(small_session: Path, tmp_path: Path) -> None:
    session = _copy(small_session, tmp_path / "session")
    toml = session / "session.toml"
    toml.write_text(toml.read_text().replace('units = "m"', 'units = "mm"'))
    with pytest.raises(InputError, match=r"reference scan 'reference'.*look like they are in 'm'.*fix 'units'"):
        scanner_frame(load_session(session))


def test_a_scan_in_other_units_is_refused_naming_it(small_session: Path, tmp_path: Path) -> None:
    from pipeline.builder import build
    from pipeline.formats.meshes import read_scan_mesh
    from pipeline.formats.ply import write_ply

    session = _copy(small_session, tmp_path / "session")
    scan = session / "scans" / "torso_04.ply"
    mesh = read_scan_mesh(scan)
    write_ply(scan, mesh.points * 10.0, mesh.faces, mesh.colours, ("units dm by mistake",))
    with pytest.raises(InputError, match=r"scan 'torso_04' is about 10x larger than the reference scan.*'dm'"):
        build(session, tmp_path / "asset", stages=("ingest",))
    for good in SMALL_SCANS[:2]:
        assert (tmp_path / "asset" / "scans" / f"{good}.usdc").is_file()


def test_up_and_front_must_be_across(small_session: Path, tmp_path: Path) -> None:
    session = _copy(small_session, tmp_path / "session")
    toml = session / "session.toml"
    toml.write_text(toml.read_text().replace('units = "m"\n', 'units = "m"\nup = "+y"\nfront = "-y"\n'))
    with pytest.raises(InputError, match="key 'front'"):
        load_session(session)


BONE_MM = 0.25
"""The studio-frame build (textured OBJ scans on a turntable) against the posable-frame build (PLY): the bone
translations. Measured 0.134 mm (bone lengths 0.098 mm): the fit the studio's scans are moved by is the
posable-frame session's fit (to 1e-12), which lies 0.026 degrees and 12 cm from the identity that session is snapped
to; the solve's valley is flat enough that this moves its stop (290 iterations against 271)."""
SAME_FIT_MM = 1e-3
"""The studio-frame build against the posable-frame session told ``up = "+y"`` (so its fit is applied, not snapped):
the same transform, so only rounding differs. Measured 5e-5 mm for the bones, 7e-7 mm for the residual RMS."""
RESIDUAL_MM = 0.01
"""The residual RMS and each scan's: measured within 0.0002 and 0.0006 mm."""
COVERAGE_PERCENT = 0.1
"""Each displacement atlas's coverage, percentage points: measured within 0.085 (the turntable's vertices stay in the
scan layers, unreferenced)."""
END_TO_END = ("ingest", "markers", "solve", "template", "displace")


@pytest.fixture(scope="module")
def two_builds(small_session: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, list]:
    """The small session built in posable's frame and, written as a studio's scanner would, in the studio's."""
    from pipeline.builder import build
    from pipeline.synth.session import synthesize

    root = tmp_path_factory.mktemp("scanner_frame")
    synthesize(root / "studio", "quick", seed=0, only=SMALL_SCANS, frame="studio")
    build(small_session, root / "posable_asset", stages=END_TO_END)
    reports = build(root / "studio", root / "studio_asset", stages=END_TO_END)
    fitted = _copy(small_session, root / "fitted")
    toml = fitted / "session.toml"
    toml.write_text(toml.read_text().replace('units = "m"\n', 'units = "m"\nup = "+y"\n'))
    build(fitted, root / "fitted_asset", stages=END_TO_END[:3])
    return root / "posable_asset", root / "studio_asset", reports


def test_a_studio_session_builds_as_the_posable_one(two_builds) -> None:
    from pipeline.synth.session import studio_transform
    from pipeline.usd.scans import read_scan_metadata
    from pipeline.usd.skeleton import read_skeleton

    posable, studio, reports = two_builds
    assert "frame: Z up (snapped), facing -Y (35 deg off)" in reports[0].summary and ", mm" in reports[0].summary
    recorded = read_scan_metadata(posable / "scans" / "torso_04.usdc")["scannerToPosable"]
    np.testing.assert_array_equal(np.array(list(recorded)).reshape(4, 4), np.eye(4))
    matrix = np.array(list(read_scan_metadata(studio / "scans" / "torso_04.usdc")["scannerToPosable"])).reshape(4, 4)
    back = matrix @ studio_transform()  # the studio's move undone, to the posable-frame fit (12 cm off, snapped)
    angle = np.degrees(np.arccos(np.clip((np.trace(back[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 0.05 and np.linalg.norm(back[:3, 3]) < FRAME_SNAP_METRES

    a, b = read_skeleton(posable / "rig" / "skeleton.usda"), read_skeleton(studio / "rig" / "skeleton.usda")
    assert np.abs(a.bone_translations - b.bone_translations).max() * 1000 < BONE_MM
    assert abs(a.report.rms_mm - b.report.rms_mm) < RESIDUAL_MM
    for scan, rms in a.report.residual_scan_mm.items():
        assert abs(rms - b.report.residual_scan_mm[scan]) < RESIDUAL_MM, scan

    same = read_skeleton(studio.parent / "fitted_asset" / "rig" / "skeleton.usda")
    assert np.abs(same.bone_translations - b.bone_translations).max() * 1000 < SAME_FIT_MM
    assert abs(same.report.rms_mm - b.report.rms_mm) < SAME_FIT_MM / 100


def test_a_studio_session_displaces_as_the_posable_one(two_builds) -> None:
    from pipeline.asset import AssetLayout
    from pipeline.formats.exr import read_atlas

    posable, studio, _ = two_builds
    for scan in ("reference", *SMALL_SCANS):
        covers = [read_atlas(AssetLayout(root).displacement_texture(scan))[1] for root in (posable, studio)]
        assert abs(np.mean(covers[0] > 0) - np.mean(covers[1] > 0)) * 100 < COVERAGE_PERCENT, scan


def test_the_asset_records_the_transform() -> None:
    from pipeline.synth.session import studio_transform
    from pipeline.usd.composed import interface_layer

    matrix = np.linalg.inv(studio_transform())
    layer = interface_layer("t", ["neutral"], "neutral", np.zeros((2, 3)), "0", matrix)
    np.testing.assert_array_equal(np.array(list(layer.customLayerData["scannerToPosable"])).reshape(4, 4), matrix)
    assert "scannerToPosable" not in dict(interface_layer("t", ["neutral"], "neutral", np.zeros((2, 3)), "0")
                                          .customLayerData)


def test_the_studio_export_is_textured_obj_on_a_turntable(two_builds, small_session: Path) -> None:
    """Each scan a textured OBJ (+ MTL + PNG) in mm, Z up, turned: the posable-frame scan moved by
    :func:`studio_transform`, plus a grey disc 0.5 m across, 10 cm below the lowest sample, a piece of its own."""
    from pipeline.formats.meshes import read_scan_mesh
    from pipeline.formats.ply import read_ply
    from pipeline.synth.session import studio_transform
    from pipeline.synth.textured import TURNTABLE_SEGMENTS

    root = two_builds[1].parent / "studio"
    doc = tomllib.loads((root / "session.toml").read_text())
    assert doc["units"] == "mm"
    move = studio_transform()
    table = 2 * TURNTABLE_SEGMENTS + 2
    for scan in doc["scans"]:
        name = scan["name"]
        assert scan["file"] == f"scans/{name}.obj"
        assert (root / "scans" / f"{name}.mtl").is_file() and (root / "scans" / f"{name}_0.png").is_file()
        mesh = read_scan_mesh(root / scan["file"])
        points, faces, colours, _ = read_ply(small_session / "scans" / f"{name}.ply")
        np.testing.assert_allclose(mesh.points[:-table], np.asarray(points, np.float64) @ move[:3, :3].T + move[:3, 3],
                                   rtol=0, atol=1e-3)  # mm: the PLY's float32 metres
        np.testing.assert_array_equal(mesh.faces[: len(faces)], faces)
        used = np.unique(faces)  # a vertex on no face has no texture to sample
        assert np.abs(mesh.colours[used].astype(int) - colours[used].astype(int)).max() <= 1
        disc = mesh.points[-table:]
        top = disc[:TURNTABLE_SEGMENTS]
        assert np.ptp(top[:, 2]) < 1e-4  # level in the scanner's Z (the OBJ's 9 digits: 1e-5 mm)
        np.testing.assert_allclose(np.linalg.norm(top[:, :2] - disc[-2, :2], axis=1), 500.0, rtol=0, atol=1e-4)
        assert disc[:, 2].max() == pytest.approx(mesh.points[:-table, 2].min() - 100.0, abs=1e-4)
        assert (mesh.colours[-table:] == 128).all() and len(mesh.faces) == len(faces) + 4 * TURNTABLE_SEGMENTS


def test_the_turntable_is_dropped_and_every_dot_kept(two_builds) -> None:
    """Ingest drops each scan's turntable (one piece, its faces), says so, and keeps every marker dot: the markers
    stage labels as many markers on each scan, the same ones, as on the posable-frame (PLY) build."""
    from pipeline.synth.textured import TURNTABLE_SEGMENTS
    from pipeline.usd.markers import read_markers
    from pipeline.usd.scans import read_scan_metadata

    posable, studio, reports = two_builds
    faces = 4 * TURNTABLE_SEGMENTS
    scans = ("reference", *SMALL_SCANS)
    assert (f"dropped {len(scans) * faces} small-piece faces in {len(scans)} scans ({len(scans)} pieces apart from "
            "the body" in reports[0].summary)
    for scan in scans:
        repairs = read_scan_metadata(studio / "scans" / f"{scan}.usdc")["repairs"]
        assert (repairs["smallPieceFaces"], repairs["smallPieces"]) == (faces, 1), scan
        assert reports[0].details["repairs"][scan]["smallPieceFaces"] == faces
        assert read_scan_metadata(posable / "scans" / f"{scan}.usdc")["repairs"]["smallPieceFaces"] == 0

        def labelled(asset: Path, name: str = scan) -> list[str]:
            return sorted(r.label for r in read_markers(asset / "scans" / f"{name}.markers.usda")
                          if r.status == "labelled")

        assert labelled(studio) == labelled(posable) and len(labelled(posable)) > 0, scan
