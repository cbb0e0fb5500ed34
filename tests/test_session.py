"""session.toml / markerset.toml / labels validation: bad input names the file and the key."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tomli_w
import trimesh

from pipeline.errors import InputError
from pipeline.session import load_markerset, load_session, read_labels
from pipeline.specs.templates import load_joint_graph

MARKERSET = {
    "format": 1,
    "colours": {"red": [200, 30, 30], "blue": [30, 30, 200]},
    "markers": [
        {"label": "LUPA01", "colour": "red", "joint": "l_shoulder", "sets": ["arm", "shoulder"]},
        {"label": "WAIS01", "colour": "blue", "joint": "waist", "sets": ["torso"]},
    ],
}


def _session_doc() -> dict:
    return {
        "format": 1, "name": "t", "subject": "s", "units": "m", "reference_scan": "ref",
        "scanner": {"model": "x", "heads": 4, "pitch_horizontal_mm": 5.0, "pitch_vertical_mm": 2.0},
        "scans": [{"name": "ref", "file": "scans/ref.ply", "dataset": "reference", "labels": "labels/ref.csv"},
                  {"name": "arm_01", "file": "scans/arm_01.ply", "dataset": "arm"}],
        "poses": {"reach": {"l_elbow_bend": 30}},
    }


def _write_session(root: Path, doc: dict | None = None, markerset: dict | None = None) -> Path:
    (root / "scans").mkdir(parents=True, exist_ok=True)
    (root / "labels").mkdir(exist_ok=True)
    mesh = trimesh.creation.icosphere(subdivisions=1)
    mesh.visual.vertex_colors = np.full((len(mesh.vertices), 4), 200, dtype=np.uint8)
    for name in ("ref", "arm_01"):
        mesh.export(root / "scans" / f"{name}.ply")
    (root / "labels" / "ref.csv").write_text("label,x,y,z\nLUPA01,0.1,0.2,0.3\n")
    (root / "session.toml").write_text(tomli_w.dumps(doc or _session_doc()))
    (root / "markerset.toml").write_text(tomli_w.dumps(markerset or MARKERSET))
    return root


def test_valid_session_loads(tmp_path):
    session = load_session(_write_session(tmp_path))
    assert [s.name for s in session.scans] == ["ref", "arm_01"]
    assert session.scan("arm_01").dataset == "arm"
    assert session.poses["reach"]["l_elbow_bend"] == 30.0 and session.poses["reach"]["torso_twist"] == 0.0
    assert session.markerset.for_dataset("torso")[0].label == "WAIS01"
    assert len(session.markerset.for_dataset("reference")) == 2
    labels = read_labels(session.scan("ref").labels, session.markerset)
    np.testing.assert_array_equal(labels["LUPA01"], [0.1, 0.2, 0.3])


def _mutated(change) -> dict:
    doc = _session_doc()
    change(doc)
    return doc


@pytest.mark.parametrize(("change", "expected"), [
    (lambda d: d.update(colour="red"), "key 'colour': unknown key"),
    (lambda d: d["scanner"].update(heads="four"), "key 'scanner.heads'"),
    (lambda d: d.pop("units"), "key 'units': required key is missing"),
    (lambda d: d.update(units="furlong"), "key 'units'"),
    (lambda d: d["scans"][1].update(file="scans/missing.ply"),
     "key 'scans[1].file': file 'scans/missing.ply' not found"),
    (lambda d: d["scans"][1].update(file="../outside.ply"), "key 'scans[1].file'"),
    (lambda d: d["scans"][1].update(file="/etc/passwd"), "key 'scans[1].file'"),
    (lambda d: d["scans"][1].update(dataset="legs"), "key 'scans[1].dataset'"),
    (lambda d: d["scans"][1].update(name="ref"), "scan 'ref' is listed twice"),
    (lambda d: d.update(reference_scan="nope"), "key 'reference_scan'"),
    (lambda d: d["poses"]["reach"].update(knee_bend=3.0), "poses.reach.knee_bend"),
])
def test_bad_session_names_file_and_key(tmp_path, change, expected):
    root = _write_session(tmp_path, _mutated(change))
    with pytest.raises(InputError) as err:
        load_session(root)
    assert "session.toml" in str(err.value)
    assert expected in str(err.value)
    assert "\n" not in str(err.value)


def test_symlink_leaving_session_is_refused(tmp_path):
    root = _write_session(tmp_path / "s")
    outside = tmp_path / "elsewhere.ply"
    outside.write_bytes((root / "scans" / "arm_01.ply").read_bytes())
    (root / "scans" / "arm_01.ply").unlink()
    (root / "scans" / "arm_01.ply").symlink_to(outside)
    with pytest.raises(InputError, match="leaves the session folder"):
        load_session(root)


def test_toml_syntax_error_names_line(tmp_path):
    root = _write_session(tmp_path)
    (root / "session.toml").write_text('format = 1\nname = "unterminated\n')
    with pytest.raises(InputError, match=r"session.toml: not valid TOML: .*line 2"):
        load_session(root)


def test_mirror_pairs_load_once_per_pair(tmp_path):
    """A pair declared on one marker or on both is one pair."""
    extra = [{"label": f"WAIS0{k}", "colour": "red", "joint": "waist", "sets": ["torso"]} for k in (2, 3, 4)]
    extra[0]["mirror"] = "WAIS01"
    extra[1]["mirror"], extra[2]["mirror"] = "WAIS04", "WAIS03"
    path = tmp_path / "markerset.toml"
    path.write_text(tomli_w.dumps({**MARKERSET, "markers": [*MARKERSET["markers"], *extra]}))
    markerset = load_markerset(path)
    assert markerset.mirror_pairs == (("WAIS01", "WAIS02"), ("WAIS03", "WAIS04"))
    assert [m.mirror for m in markerset.markers] == [None, "WAIS02", "WAIS01", "WAIS04", "WAIS03"]


@pytest.mark.parametrize(("change", "expected"), [
    (lambda m: m["markers"][1].update(joint="l_knee"), "unknown joint 'l_knee'"),
    (lambda m: m["markers"][1].update(colour="teal"), "colour 'teal'"),
    (lambda m: m["markers"][1].update(label="LUPA01"), "declared twice"),
    (lambda m: m["colours"].update(red=[300, 0, 0]), "key 'colours.red[0]'"),
    (lambda m: m["markers"][0].update(sets=[]), "key 'markers[0].sets'"),
    (lambda m: m["markers"][1].update(mirror="WAIS09"), "marker 'WAIS01' names unknown mirror marker 'WAIS09'"),
    (lambda m: m["markers"][1].update(mirror="LUPA01"), "must be two markers on one joint"),
    (lambda m: m["markers"][1].update(mirror="WAIS01"), "must be two markers on one joint"),
    (lambda m: m["markers"].extend([{"label": "WAIS02", "colour": "red", "joint": "waist", "sets": ["torso"],
                                     "mirror": "WAIS01"},
                                    {"label": "WAIS03", "colour": "red", "joint": "waist", "sets": ["torso"],
                                     "mirror": "WAIS01"}]), "'WAIS01' is paired with both 'WAIS02' and 'WAIS03'"),
])
def test_bad_markerset(tmp_path, change, expected):
    doc = {**MARKERSET, "markers": [dict(m) for m in MARKERSET["markers"]], "colours": dict(MARKERSET["colours"])}
    change(doc)
    path = tmp_path / "markerset.toml"
    path.write_text(tomli_w.dumps(doc))
    with pytest.raises(InputError) as err:
        load_markerset(path)
    assert "markerset.toml" in str(err.value) and expected in str(err.value)


@pytest.mark.parametrize(("text", "expected"), [
    ("label,x,y,z\nLUPA01,1,2,3\nLUPA01,1,2,3\n", ":3: marker 'LUPA01' is labelled twice"),
    ("label,x,y,z\nNOPE,1,2,3\n", ":2: unknown marker 'NOPE'"),
    ("label,x,y,z\nLUPA01,1,two,3\n", ":2: coordinates must be numbers"),
    ("label,x,y,z\nLUPA01,1,2\n", ":2: expected 4 columns"),
    ("name,x,y,z\n", ":1: expected the header"),
])
def test_bad_labels(tmp_path, text, expected):
    root = _write_session(tmp_path)
    session = load_session(root)
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=expected):
        read_labels(path, session.markerset)


def test_skeleton_template_graph(tmp_path):
    joints = load_joint_graph()
    assert joints[0].name == "base" and joints[0].parent is None
    names = [j.name for j in joints]
    for j in joints[1:]:
        assert names.index(j.parent) < names.index(j.name)
    bad = tmp_path / "skeleton.toml"
    bad.write_text('format = 1\n[[joints]]\nname = "base"\nkind = "free"\n'
                   '[[joints]]\nname = "a"\nparent = "b"\nkind = "quaternion"\n'
                   '[[joints]]\nname = "b"\nparent = "a"\nkind = "quaternion"\n')
    with pytest.raises(InputError, match="joint 'a': parent 'b' is declared after it"):
        load_joint_graph(bad)
    bad.write_text('format = 1\n[[joints]]\nname = "base"\nkind = "free"\n'
                   '[[joints]]\nname = "a"\nparent = "ghost"\nkind = "axis"\n')
    with pytest.raises(InputError, match="parent 'ghost' is unknown"):
        load_joint_graph(bad)


def test_cli_bad_session_exits_2_with_one_line(tmp_path):
    root = _write_session(tmp_path / "s", _mutated(lambda d: d["scanner"].update(heads="four")))
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "build", str(root), str(tmp_path / "asset")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "session.toml" in lines[0] and "scanner.heads" in lines[0]
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "asset").exists()
