"""ingest: scans into USD, checked, incremental, bad scans fail alone."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import tomli_w
import trimesh

from pipeline.asset import read_layer_stamp
from pipeline.builder import build
from pipeline.errors import InputError
from pipeline.usd.scans import read_scan_layer

MARKERSET = {"format": 1, "colours": {"red": [200, 30, 30]},
             "markers": [{"label": "M01", "colour": "red", "joint": "waist", "sets": ["torso"]}]}


def _scan_mesh(seed: int, scale: float = 1.0) -> trimesh.Trimesh:
    rng = np.random.default_rng(seed)
    mesh = trimesh.creation.capsule(height=1.2, radius=0.2, count=[12, 12])
    mesh = trimesh.Trimesh(mesh.vertices * scale, mesh.faces, process=False,
                           vertex_colors=rng.integers(0, 255, (len(mesh.vertices), 4), dtype=np.uint8))
    return mesh


def _session(root, names=("reference", "torso_01", "torso_02"), units="m"):
    (root / "scans").mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(names):
        _scan_mesh(i).export(root / "scans" / f"{name}.ply")
    doc = {"format": 1, "name": "t", "subject": "s", "units": units, "reference_scan": "reference",
           "scanner": {"model": "test", "heads": 4, "pitch_horizontal_mm": 5.0, "pitch_vertical_mm": 2.0},
           "scans": [{"name": n, "file": f"scans/{n}.ply", "dataset": "reference" if n == "reference" else "torso"}
                     for n in names]}
    (root / "session.toml").write_text(tomli_w.dumps(doc))
    (root / "markerset.toml").write_text(tomli_w.dumps(MARKERSET))
    return root


def test_ingest_round_trip_and_skip(tmp_path):
    from pxr import Usd, UsdGeom, UsdValidation

    session = _session(tmp_path / "s")
    reports = build(session, tmp_path / "a", stages=("ingest",))
    assert reports[0].status == "ran"
    layer = tmp_path / "a" / "scans" / "torso_01.usdc"
    points, faces, colours, meta = read_scan_layer(layer)
    source = _scan_mesh(1)
    np.testing.assert_allclose(points, source.vertices, atol=1e-7)  # float32 storage
    np.testing.assert_array_equal(faces, source.faces)
    np.testing.assert_array_equal(colours, source.visual.vertex_colors[:, :3])
    assert meta["dataset"] == "torso" and meta["sourceDigest"].startswith("sha256:")

    stage = Usd.Stage.Open(str(layer))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0 and UsdGeom.GetStageUpAxis(stage) == "Y"
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/torso_01/surface"))
    assert mesh.GetSubdivisionSchemeAttr().Get() == "none"
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    assert [e.GetMessage() for e in errors if e.GetType() == UsdValidation.ValidationErrorType.Error] == []

    before = layer.read_bytes()
    assert build(session, tmp_path / "a", stages=("ingest",))[0].status == "skipped"
    assert layer.read_bytes() == before
    stamp = read_layer_stamp(layer)
    assert stamp["stage"] == "ingest" and "torso_01.ply" in stamp["inputs"]


def test_units_are_converted(tmp_path):
    session = _session(tmp_path / "s", units="mm")
    for i, name in enumerate(("reference", "torso_01", "torso_02")):
        _scan_mesh(i, scale=1000.0).export(session / "scans" / f"{name}.ply")
    build(session, tmp_path / "a", stages=("ingest",))
    points, *_ = read_scan_layer(tmp_path / "a" / "scans" / "torso_02.usdc")
    np.testing.assert_allclose(points, _scan_mesh(2).vertices, atol=1e-6)


def _colourless(path):
    mesh = _scan_mesh(0)
    trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(path)


def _every_face_degenerate(path):  # NaN vertices and duplicate faces are mended (tests/test_mesh_repair.py)
    mesh = _scan_mesh(0)
    faces = mesh.faces.copy()
    faces[:, 2] = faces[:, 1]
    trimesh.Trimesh(mesh.vertices, faces, process=False, vertex_colors=mesh.visual.vertex_colors).export(path)


def _millimetres(path):
    _scan_mesh(0, scale=1000.0).export(path)


def _truncated(path):
    _scan_mesh(0).export(path)
    path.write_bytes(path.read_bytes()[:-500])


def _obj_without_faces(path):
    path.with_suffix(".ply").unlink()
    path.with_suffix(".obj").write_text("v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\n")


@pytest.mark.parametrize(("spoil", "expected"), [
    (_colourless, "no vertex colours"),
    (_every_face_degenerate, "no faces left: all 288 are defective (288 zero-area faces)"),
    (_millimetres, "millimetres"),
    (_truncated, "cannot read mesh"),
    (_obj_without_faces, "no faces"),
])
def test_bad_scan_fails_alone(tmp_path, spoil, expected):
    session = _session(tmp_path / "s")
    bad = session / "scans" / "torso_01.ply"
    spoil(bad)
    if not bad.exists():  # the OBJ case: point the session at the .obj
        text = (session / "session.toml").read_text().replace("scans/torso_01.ply", "scans/torso_01.obj")
        (session / "session.toml").write_text(text)
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "build", str(session), str(tmp_path / "a")],
                          capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "torso_01" in lines[0] and expected in lines[0], lines
    assert not (tmp_path / "a" / "scans" / "torso_01.usdc").exists()
    assert (tmp_path / "a" / "scans" / "torso_02.usdc").exists()
    assert not list((tmp_path / "a").rglob(".*tmp-*"))


def test_missing_listed_scan(tmp_path):
    session = _session(tmp_path / "s")
    (session / "scans" / "torso_02.ply").unlink()
    with pytest.raises(InputError, match=r"session.toml: key 'scans\[2\].file': file 'scans/torso_02.ply' not found"):
        build(session, tmp_path / "a", stages=("ingest",))
