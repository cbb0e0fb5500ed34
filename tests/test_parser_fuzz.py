"""Every parser and config loader either parses or raises InputError: never another exception (docs/reliability.md).

Each reader gets arbitrary bytes and damaged copies of a small valid file (truncations, byte flips,
junk lines, deleted or repeated lines, numbers swapped for awkward ones); the TOML loaders also get
valid TOML whose values are swapped, deleted or joined by unknown keys, so the checks behind the
syntax are reached. Whatever is raised must be an :class:`~pipeline.errors.InputError` whose one
line names the file. Runs are derandomized (the same examples every run, as CI needs them).
"""

from __future__ import annotations

import copy
import io
import os
import shutil
import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import plyfile
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from motion_samples import SMALL_BVH

from pipeline.errors import InputError

SCALE = float(os.environ.get("POSABLE_FUZZ_SCALE", "1"))
"""Multiplies every test's example count: ``POSABLE_FUZZ_SCALE=20`` for a long local hunt."""


def fuzz(examples: int):
    return settings(
        max_examples=max(1, round(examples * SCALE)),
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


AWKWARD_NUMBERS = (
    b"0",
    b"-1",
    b"nan",
    b"inf",
    b"-inf",
    b"1e999",
    b"99999999999999999999",
    b"2147483648",
    b"4294967296",
    b"0.5",
    b"-0",
    b"1_0",
    b"0x10",
    b"",
)
JUNK_LINES = (
    b"",
    b"{",
    b"}",
    b"[[joints]]",
    b"[scanner]",
    b"element vertex 3",
    b"end_header",
    b"f 1 2",
    b"v 1 2",
    b"MOTION",
    b"Frames: 9",
    b"\x00",
    b"\xff\xfe",
    b"x = [",
    b'"',
    b"label,x,y,z",
    b"\t\t\t",
)


@st.composite
def damaged(draw, seed: bytes) -> bytes:
    """``seed`` with one to four of: a truncation, byte flips, an inserted junk line, a deleted or repeated
    line, a number replaced by an awkward one."""
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(("truncate", "flip", "junk", "delete", "repeat", "number")))
        lines = bytes(data).split(b"\n")
        if kind == "truncate" and data:
            data = data[: draw(st.integers(0, len(data) - 1))]
        elif kind == "flip" and data:
            for _ in range(draw(st.integers(1, 8))):
                data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
        elif kind == "junk":
            junk = draw(
                st.one_of(st.sampled_from(JUNK_LINES), st.binary(max_size=20), st.text(max_size=20).map(str.encode))
            )
            lines.insert(draw(st.integers(0, len(lines))), junk)
            data = bytearray(b"\n".join(lines))
        elif kind in ("delete", "repeat") and len(lines) > 1:
            i = draw(st.integers(0, len(lines) - 1))
            lines[i : i + 1] = [] if kind == "delete" else [lines[i], lines[i]]
            data = bytearray(b"\n".join(lines))
        elif kind == "number":
            i = draw(st.integers(0, len(lines) - 1))
            words = lines[i].split(b" ")
            numeric = [k for k, w in enumerate(words) if w[:1].isdigit() or w[:1] == b"-"]
            if numeric:
                words[draw(st.sampled_from(numeric))] = draw(st.sampled_from(AWKWARD_NUMBERS))
                lines[i] = b" ".join(words)
                data = bytearray(b"\n".join(lines))
    return bytes(data)


def inputs(seed: bytes, max_size: int = 400) -> st.SearchStrategy[bytes]:
    """Arbitrary bytes, or damaged copies of ``seed`` (more often: they get past the first line)."""
    return st.one_of(st.binary(max_size=max_size), damaged(seed), damaged(seed))


TOML_VALUES = st.recursive(
    st.one_of(
        st.booleans(),
        st.integers(-(2**63), 2**63 - 1),
        st.floats(),
        st.text(max_size=12),
        st.sampled_from(("", "..", "/abs", "../x.ply", "a/../../b", "scans", "base", "reference", "*")),
        st.dates(),
        st.datetimes(timezones=st.none()),
    ),
    lambda children: st.one_of(
        st.lists(children, max_size=4), st.dictionaries(st.text(min_size=1, max_size=8), children, max_size=3)
    ),
    max_leaves=6,
)


def _places(doc: object, path: tuple = ()) -> list[tuple]:
    """Every key path into a parsed TOML document (dict keys and list indices)."""
    out = [path]
    if isinstance(doc, dict):
        for key, value in doc.items():
            out += _places(value, (*path, key))
    elif isinstance(doc, list):
        for i, value in enumerate(doc):
            out += _places(value, (*path, i))
    return out


@st.composite
def edited_toml(draw, doc: dict) -> bytes:
    """``doc`` with one to three edits: a value replaced (any type), a key or item deleted, an unknown key
    added; dumped as TOML (what a person with a text editor can make of a valid file)."""
    doc = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(_places(doc)))
        kind = draw(st.sampled_from(("replace", "replace", "delete", "add")))
        if not path:
            kind = "add"
        node = doc
        for key in path[:-1] if path else ():
            node = node[key]
        target = node[path[-1]] if path else doc
        if kind == "replace":
            node[path[-1]] = draw(TOML_VALUES)
        elif kind == "delete":
            del node[path[-1]]
        elif isinstance(target, dict):
            target[draw(st.text(min_size=1, max_size=8))] = draw(TOML_VALUES)
        elif isinstance(target, list):
            target.append(draw(TOML_VALUES))
    try:
        return tomli_w.dumps(doc).encode()
    except (TypeError, ValueError):  # e.g. a list mixing tables and values: not TOML tomli-w writes
        return tomli_w.dumps({}).encode()


def check(call: Callable[[], object], names: str | Path) -> None:
    """``call()`` parses, or raises an InputError on one line whose ``where`` names ``names``."""
    try:
        call()
    except InputError as err:
        assert str(names) in err.where, str(err)
        assert "\n" not in str(err) and "\r" not in str(err), repr(str(err))


@pytest.fixture(scope="module")
def tmp(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def _file(tmp: Path, name: str, data: bytes) -> Path:
    path = tmp / name
    path.write_bytes(data)
    return path


# ----------------------------------------------------------------------------------------------
# seeds: small valid files of every format

POINTS = np.array([[0, 0, 0], [0.3, 0, 0], [0, 0.4, 0], [0.3, 0.4, 0.1], [0.1, 0.2, 0.3]], dtype=np.float32)
FACES = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4]])
COLOURS = np.array([[200, 150, 120]] * 4 + [[205, 30, 35]], dtype=np.uint8)


def _ply(text: bool) -> bytes:
    vertex = np.empty(
        len(POINTS), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    )
    for axis, name in enumerate("xyz"):
        vertex[name] = POINTS[:, axis]
    for channel, name in enumerate(("red", "green", "blue")):
        vertex[name] = COLOURS[:, channel]
    face = np.empty(len(FACES), dtype=[("vertex_indices", "<i4", (3,))])
    face["vertex_indices"] = FACES
    buffer = io.BytesIO()
    plyfile.PlyData(
        [
            plyfile.PlyElement.describe(vertex, "vertex"),
            plyfile.PlyElement.describe(
                face, "face", len_types={"vertex_indices": "u1"}, val_types={"vertex_indices": "i4"}
            ),
        ],
        text=text,
        byte_order="<",
        comments=["fuzz seed"],
    ).write(buffer)
    return buffer.getvalue()


PLY_BINARY, PLY_ASCII = _ply(False), _ply(True)
OBJ = (
    "# fuzz seed\n"
    + "".join(
        f"v {x:g} {y:g} {z:g} {r / 255:.4f} {g / 255:.4f} {b / 255:.4f}\n"
        for (x, y, z), (r, g, b) in zip(POINTS, COLOURS, strict=True)
    )
    + "vn 0 0 1\n"
    + "".join(f"f {a + 1}//1 {b + 1}//1 {c + 1}//1\n" for a, b, c in FACES[:2])
    + f"f {FACES[2, 0] + 1} {FACES[2, 1] + 1} {FACES[2, 2] + 1}\n"
).encode()

BVH = SMALL_BVH.encode()


def _trajectories():
    from pipeline.formats.trc import trajectories

    positions = np.array(
        [
            [[0.1, 1.2, 0.0], [0.2, 1.3, 0.1]],
            [[0.1, 1.2, np.nan], [0.2, 1.31, 0.1]],
            [[0.11, 1.2, 0.0], [0.2, 1.32, 0.1]],
        ]
    )
    return trajectories(["LSHO", "LELB"], positions, 30.0, first_frame=1)


def _trc() -> bytes:
    from pipeline.formats.trc import format_trc

    return format_trc(_trajectories(), "mm", "fuzz.trc").encode()


def _seeded(tmp: Path, data, make, suffix: str, max_size: int) -> Path:
    """A fuzzed copy of the valid file ``make(tmp)`` writes (once per temporary folder) as ``fuzz.<suffix>``."""
    seed = tmp / f"seed.{suffix}"
    valid = seed.read_bytes() if seed.exists() else make(tmp)
    return _file(tmp, f"fuzz.{suffix}", data.draw(inputs(valid, max_size=max_size)))


def _c3d(tmp: Path) -> bytes:
    from pipeline.formats.c3d import write_c3d

    write_c3d(tmp / "seed.c3d", _trajectories())
    return (tmp / "seed.c3d").read_bytes()


def _exr(tmp: Path) -> bytes:
    from pipeline.formats.exr import AtlasMeta, write_atlas

    rng = np.random.default_rng(0)
    write_atlas(
        tmp / "seed.exr",
        rng.normal(0, 0.002, (2, 3, 3)),
        np.ones((2, 3, 3)),
        AtlasMeta("reference", 1, {"l_elbow": 30.0}),
    )
    return (tmp / "seed.exr").read_bytes()


def _npz(tmp: Path) -> bytes:
    from pipeline.formats.arrays import write_npz

    write_npz(tmp / "seed.npz", {"points": POINTS, "faces": FACES})
    return (tmp / "seed.npz").read_bytes()


MARKERSET = {
    "format": 1,
    "dot_radius_mm": 6.0,
    "colours": {"red": [205, 30, 35], "green": [30, 160, 60]},
    "markers": [
        {"label": "PELV01", "colour": "red", "joint": "base", "sets": ["torso"]},
        {"label": "LELB01", "colour": "green", "joint": "l_elbow", "sets": ["arm", "shoulder"]},
    ],
}
SESSION = {
    "format": 1,
    "name": "fuzz",
    "subject": "s",
    "units": "m",
    "reference_scan": "reference",
    "markerset": "markerset.toml",
    "scanner": {"model": "m", "heads": 4, "pitch_horizontal_mm": 6.0, "pitch_vertical_mm": 2.5, "noise_mm": 0.5},
    "scans": [
        {"name": "reference", "file": "scans/reference.ply", "dataset": "reference", "labels": "labels/reference.csv"},
        {"name": "arm_05", "file": "scans/arm_05.ply", "dataset": "arm", "date": "2026-01-02"},
    ],
    "poses": {"reach": {"l_elbow_bend": 30.0}},
}
LABELS = b"label,x,y,z\nPELV01,0.100902,0.061289,-0.079019\nLELB01,0.5,1.2,0.01\n"


# ----------------------------------------------------------------------------------------------
# meshes


@fuzz(500)
@given(inputs(PLY_BINARY) | inputs(PLY_ASCII))
def test_read_ply(tmp, data):
    from pipeline.formats.ply import read_ply

    path = _file(tmp, "fuzz.ply", data)
    check(lambda: read_ply(path), path)


@fuzz(400)
@given(inputs(PLY_BINARY) | inputs(PLY_ASCII))
def test_read_scan_mesh_ply(tmp, data):
    from pipeline.formats.meshes import read_scan_mesh

    path = _file(tmp, "fuzz_scan.ply", data)
    check(lambda: read_scan_mesh(path), path)


@fuzz(500)
@given(inputs(OBJ))
def test_read_scan_mesh_obj(tmp, data):
    from pipeline.formats.meshes import read_scan_mesh

    path = _file(tmp, "fuzz_scan.obj", data)
    check(lambda: read_scan_mesh(path), path)


# ----------------------------------------------------------------------------------------------
# motion


@fuzz(500)
@given(inputs(BVH))
def test_read_bvh(tmp, data):
    from pipeline.formats.bvh import read_bvh

    path = _file(tmp, "fuzz.bvh", data)
    check(lambda: read_bvh(path), path)


@fuzz(500)
@given(inputs(_trc()))
def test_read_trc(tmp, data):
    from pipeline.formats.trc import read_trc

    path = _file(tmp, "fuzz.trc", data)
    check(lambda: read_trc(path), path)


@fuzz(300)
@given(st.data())
def test_read_c3d(tmp, data):
    from pipeline.formats.c3d import read_c3d

    path = _seeded(tmp, data, _c3d, "c3d", 2000)
    check(lambda: read_c3d(path), path)


# ----------------------------------------------------------------------------------------------
# arrays and images


@fuzz(300)
@given(st.data())
def test_read_atlas(tmp, data):
    from pipeline.formats.exr import read_atlas

    path = _seeded(tmp, data, _exr, "exr", 1500)
    check(lambda: read_atlas(path), path)


@fuzz(300)
@given(st.data())
def test_read_npz(tmp, data):
    from pipeline.formats.arrays import read_npz

    path = _seeded(tmp, data, _npz, "npz", 800)
    check(lambda: read_npz(path), path)


@fuzz(150)
@given(inputs(b"line one\nline two\n"))
def test_read_input_text(tmp, data):
    from pipeline.formats.files import read_input_text

    path = _file(tmp, "fuzz.txt", data)
    check(lambda: read_input_text(path), path)


# ----------------------------------------------------------------------------------------------
# TOML configs and the labels file


def _toml(doc: dict) -> st.SearchStrategy[bytes]:
    return st.one_of(inputs(tomli_w.dumps(doc).encode()), edited_toml(doc), edited_toml(doc), edited_toml(doc))


@pytest.fixture(scope="module")
def session_dir(tmp: Path) -> Path:
    root = tmp / "session"
    (root / "scans").mkdir(parents=True)
    (root / "labels").mkdir()
    (root / "scans" / "reference.ply").write_bytes(PLY_BINARY)
    (root / "scans" / "arm_05.ply").write_bytes(PLY_BINARY)
    (root / "labels" / "reference.csv").write_bytes(LABELS)
    (root / "markerset.toml").write_text(tomli_w.dumps(MARKERSET))
    (root / "session.toml").write_text(tomli_w.dumps(SESSION))
    from pipeline.session import load_session

    load_session(root)  # the seed is valid
    return root


@fuzz(600)
@given(_toml(SESSION))
def test_load_session(session_dir, data):
    from pipeline.session import load_session

    (session_dir / "session.toml").write_bytes(data)
    check(lambda: load_session(session_dir), session_dir)


@fuzz(500)
@given(_toml(MARKERSET))
def test_load_markerset(tmp, data):
    from pipeline.session import load_markerset

    path = _file(tmp, "markerset.toml", data)
    check(lambda: load_markerset(path), path)


@fuzz(500)
@given(inputs(LABELS))
def test_read_labels(tmp, data):
    from pipeline.session import MarkerSet, MarkerSpec, read_labels

    markerset = MarkerSet(
        tmp / "markerset.toml",
        {"red": (205, 30, 35)},
        (MarkerSpec("PELV01", "red", "base", ("torso",)), MarkerSpec("LELB01", "red", "l_elbow", ("arm",))),
        0.006,
    )
    path = _file(tmp, "labels.csv", data)
    check(lambda: read_labels(path, markerset), path)


def _template(name: str) -> dict:
    from pipeline.specs.templates import UPPER_BODY_DIR

    return tomllib.loads((UPPER_BODY_DIR / name).read_text())


@fuzz(400)
@given(_toml(_template("skeleton.toml")))
def test_load_joint_graph_and_skeleton(tmp, data):
    from pipeline.specs.skeleton import load_skeleton
    from pipeline.specs.templates import load_joint_graph

    path = _file(tmp, "skeleton.toml", data)
    check(lambda: load_joint_graph(path), path)
    check(lambda: load_skeleton(path), path)


@fuzz(500)
@given(_toml(_template("retarget_mocap.toml")))
def test_load_retarget(tmp, data):
    from pipeline.motion.retarget import load_retarget

    path = _file(tmp, "retarget.toml", data)
    check(lambda: load_retarget(path), path)


@fuzz(200)
@given(inputs(b'{"format": 1, "session": "/tmp/session"}'))
def test_read_asset_record(tmp, data):
    from pipeline.asset import AssetLayout, read_asset_record

    root = tmp / "asset"
    if root.exists():
        shutil.rmtree(root)
    root.mkdir()
    (root / "posable.json").write_bytes(data)
    check(lambda: read_asset_record(AssetLayout(root)), root)


def test_seeds_are_valid(tmp, session_dir):
    """The seeds parse, so the damaged copies start from files the readers accept."""
    from pipeline.formats.bvh import read_bvh
    from pipeline.formats.c3d import read_c3d
    from pipeline.formats.exr import read_atlas
    from pipeline.formats.meshes import read_scan_mesh
    from pipeline.formats.ply import read_ply
    from pipeline.formats.trc import read_trc
    from pipeline.motion.retarget import load_retarget
    from pipeline.specs.skeleton import load_skeleton
    from pipeline.specs.templates import UPPER_BODY_DIR

    assert read_ply(_file(tmp, "a.ply", PLY_BINARY))[2] is not None
    assert read_ply(_file(tmp, "b.ply", PLY_ASCII))[1].shape == (3, 3)
    mesh = read_scan_mesh(_file(tmp, "c.obj", OBJ))
    assert mesh.faces.shape == (3, 3) and mesh.colours is not None
    assert read_bvh(_file(tmp, "d.bvh", BVH)).frame_count == 2
    assert read_trc(_file(tmp, "e.trc", _trc())).frame_count == 3
    assert read_c3d(_file(tmp, "f.c3d", _c3d(tmp))).frame_count == 3
    assert read_atlas(_file(tmp, "g.exr", _exr(tmp)))[2].scan == "reference"
    load_skeleton(UPPER_BODY_DIR / "skeleton.toml")
    load_retarget(UPPER_BODY_DIR / "retarget_mocap.toml")
