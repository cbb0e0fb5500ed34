"""Write the bad-input corpus that ``tests/test_bad_input.py`` runs the CLI on (docs/reliability.md, "Bad input").

Usage::

    .venv/bin/python tools/make_bad_corpus.py [OUT]        # OUT defaults to tests/data/bad

Every case is the smallest input that shows one fault: a session folder (``session.toml``,
``markerset.toml``, ``labels/reference.csv`` and one scan) for ``posable build``, or a single motion
file for ``posable bake``. Everything is cut from a virtual session (``posable synth``, quick preset,
seed 0, the reference scan only), synthesised into a temporary folder: the scan is the 25 mm patch
of the reference scan around marker PELV01's dot (about 160 vertices, so a few KB), the marker set
is that one marker and the colours, the labels file that marker's hand label, and the motion files
the session's take cut to three markers or two frames. Apart from its fault each session is valid
(``labels_duplicate`` passes ingest). The same code always writes the same bytes. ``OUT/README.md``
lists the cases; the script removes and rewrites only the case folders and files it names.
"""

from __future__ import annotations

import io
import shutil
import sys
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import plyfile
import tomli_w

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "tests" / "data" / "bad"
PATCH_MARKER = "PELV01"
PATCH_RADIUS = 0.025  # metres around the marker's dot
SEED = 11  # the garbage bytes' generator, fixed so every run writes the same corpus


@dataclass(frozen=True)
class Base:
    """What the cases are cut from: the scan patch, the session's TOML documents, the marker's label row and
    the take's text."""

    points: np.ndarray  # (N, 3) float32 metres
    faces: np.ndarray  # (F, 3) int
    colours: np.ndarray  # (N, 3) uint8
    comments: tuple[str, ...]
    session: dict
    markerset: dict
    label_row: str
    bvh: str
    trc: str


# ----------------------------------------------------------------------------------------------
# the base: a virtual session, cut down


def make_base() -> Base:
    from pipeline.formats.ply import read_ply
    from pipeline.synth.session import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "session"
        synthesize(root, "quick", seed=0, only=())
        points, faces, colours, comments = read_ply(root / "scans" / "reference.ply")
        assert colours is not None
        rows = (root / "labels" / "reference.csv").read_text().splitlines()
        label_row = next(r for r in rows if r.startswith(PATCH_MARKER + ","))
        centre = np.array([float(v) for v in label_row.split(",")[1:]])
        near = np.linalg.norm(points - centre, axis=1) <= PATCH_RADIUS
        faces = faces[near[faces].all(axis=1)]
        used = np.unique(faces)  # vertices of the kept faces, in file order
        index = np.full(len(points), -1)
        index[used] = np.arange(len(used))
        session = tomllib.loads((root / "session.toml").read_text())
        markerset = tomllib.loads((root / "markerset.toml").read_text())
        bvh = (root / "motion" / "reach_wave_twist.bvh").read_text()
        trc = (root / "motion" / "reach_wave_twist.trc").read_text()
    for key in ("synth", "poses"):  # informative or unused by ingest: not needed for a minimal session
        session.pop(key, None)
    session["name"] = "bad-input"
    markerset["markers"] = [m for m in markerset["markers"] if m["label"] == PATCH_MARKER]
    return Base(
        points[used].astype(np.float32), index[faces], colours[used], comments, session, markerset, label_row, bvh, trc
    )


# ----------------------------------------------------------------------------------------------
# writers that, unlike posable's own, also write what posable must refuse


def ply_bytes(points: np.ndarray, faces: np.ndarray, colours: np.ndarray | None, comments=()) -> bytes:
    """Binary little-endian PLY in the layout of :func:`pipeline.formats.ply.write_ply`, NaN and all."""
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colours is not None:
        dtype += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex = np.empty(len(points), dtype=dtype)
    for axis, name in enumerate("xyz"):
        vertex[name] = points[:, axis]
    if colours is not None:
        for channel, name in enumerate(("red", "green", "blue")):
            vertex[name] = colours[:, channel]
    face = np.empty(len(faces), dtype=[("vertex_indices", "<i4", (3,))])
    face["vertex_indices"] = faces
    data = plyfile.PlyData(
        [
            plyfile.PlyElement.describe(vertex, "vertex"),
            plyfile.PlyElement.describe(
                face, "face", len_types={"vertex_indices": "u1"}, val_types={"vertex_indices": "i4"}
            ),
        ],
        text=False,
        byte_order="<",
        comments=list(comments),
    )
    buffer = io.BytesIO()
    data.write(buffer)
    return buffer.getvalue()


def obj_text(points: np.ndarray, faces: np.ndarray, colours: np.ndarray) -> str:
    """Wavefront OBJ with per-vertex colours (``v x y z r g b``, colours in [0, 1]), as scanner software exports."""
    lines = ["# posable bad-input corpus: a scan patch as OBJ with vertex colours"]
    for p, c in zip(points.astype(np.float64), colours / 255.0, strict=True):
        lines.append("v " + " ".join(f"{v:.6f}" for v in p) + " " + " ".join(f"{v:.6f}" for v in c))
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    return "\n".join(lines) + "\n"


def toml_text(doc: dict, fault: str) -> str:
    return f"# posable bad-input corpus (tools/make_bad_corpus.py): {fault}\n" + tomli_w.dumps(doc)


# ----------------------------------------------------------------------------------------------
# the cases


def session_case(
    out: Path,
    base: Base,
    name: str,
    fault: str,
    *,
    scan: bytes | str | None = None,
    scan_name: str = "reference.ply",
    session: dict | None = None,
    markerset: dict | None = None,
    labels: str | None = None,
) -> None:
    """A session folder: the base session with ``fault``; ``scan`` replaces the patch's bytes."""
    folder = out / name
    shutil.rmtree(folder, ignore_errors=True)
    (folder / "scans").mkdir(parents=True)
    (folder / "labels").mkdir()
    doc = session if session is not None else _session(base, f"scans/{scan_name}")
    (folder / "session.toml").write_text(toml_text(doc, fault))
    (folder / "markerset.toml").write_text(
        toml_text(markerset or base.markerset, "the marker of the scan patch" if markerset is None else fault)
    )
    (folder / "labels" / "reference.csv").write_text(labels or f"label,x,y,z\n{base.label_row}\n")
    if scan is None:
        scan = ply_bytes(base.points, base.faces, base.colours, base.comments)
    target = folder / "scans" / scan_name
    target.write_bytes(scan) if isinstance(scan, bytes) else target.write_text(scan)


def _session(base: Base, scan_file: str) -> dict:
    doc = {k: v for k, v in base.session.items() if k != "scans"}
    doc["scans"] = [{**base.session["scans"][0], "file": scan_file}]
    return doc


def _with(doc: dict, path: tuple, value: object) -> dict:
    """A deep copy of ``doc`` with ``doc[path[0]][path[1]]... = value`` (ints index lists)."""
    import copy

    doc = copy.deepcopy(doc)
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return doc


def write_cases(out: Path, base: Base) -> list[tuple[str, str]]:
    rng = np.random.default_rng(SEED)
    p, f, c, comments = base.points, base.faces, base.colours, base.comments
    good_ply = ply_bytes(p, f, c, comments)
    header_end = good_ply.index(b"end_header\n") + len(b"end_header\n")
    cases: list[tuple[str, str]] = []

    def case(name: str, fault: str, **kwargs) -> None:
        session_case(out, base, name, fault, **kwargs)
        cases.append((name + "/", fault))

    face_block = header_end + len(p) * 15  # 12 bytes of xyz and 3 of rgb per vertex
    case(
        "ply_truncated",
        "the scan PLY is cut off in the middle of its face list",
        scan=good_ply[: face_block + (len(good_ply) - face_block) // 2],
    )
    case("ply_garbage", "the scan PLY is 2 KB of random bytes", scan=rng.integers(0, 256, 2048, np.uint8).tobytes())
    case(
        "ply_no_colours", "the scan PLY has no red, green, blue vertex properties", scan=ply_bytes(p, f, None, comments)
    )
    # NaN vertices, zero-area and duplicate faces are mended, not refused (tests/test_mesh_repair.py); a scan
    # whose every face is defective is still bad input.
    flat = np.array(f).copy()
    flat[:, 2] = flat[:, 1]
    case(
        "ply_no_faces_left",
        f"every face of the scan repeats a corner (all {len(f)} have zero area)",
        scan=ply_bytes(p, flat, c, comments),
    )
    case(
        "units_mm_as_metres",
        'the scan is in millimetres but session.toml declares units = "m"',
        scan=ply_bytes(p * 1000, f, c, (*comments[:-1], "units mm")),
    )

    obj = obj_text(p, f, c)
    head, last = obj.rstrip("\n").rsplit("\n", 1)
    cut = head + "\n" + " ".join(last.split()[:3])  # the last face line loses its third corner
    case(
        "obj_truncated",
        "the scan OBJ is cut off inside its last face line, after the face's second corner",
        scan=cut,
        scan_name="reference.obj",
    )
    case(
        "obj_garbage",
        "the scan OBJ is 2 KB of random bytes",
        scan=rng.integers(0, 256, 2048, np.uint8).tobytes(),
        scan_name="reference.obj",
    )

    scan_file = "scans/reference.ply"
    case(
        "session_unknown_key",
        "session.toml has the unknown key scanner.pitch_mm",
        session=_with(_session(base, scan_file), ("scanner", "pitch_mm"), 6.0),
    )
    case(
        "session_wrong_type",
        "session.toml gives scanner.heads as a string",
        session=_with(_session(base, scan_file), ("scanner", "heads"), "4"),
    )
    case(
        "session_missing_scan",
        "session.toml lists scans/missing.ply, which is not there",
        session=_session(base, "scans/missing.ply"),
    )
    case(
        "session_scan_outside",
        "session.toml names the scan ../x.ply, outside the session folder",
        session=_session(base, "../x.ply"),
    )
    case(
        "session_scan_absolute",
        "session.toml names the scan by the absolute path /data/scans/reference.ply",
        session=_session(base, "/data/scans/reference.ply"),
    )
    case(
        "markerset_unknown_joint",
        "markerset.toml puts marker PELV01 on joint 'pelvis', not a skeleton joint",
        markerset=_with(base.markerset, ("markers", 0, "joint"), "pelvis"),
    )
    case(
        "labels_duplicate",
        f"labels/reference.csv labels {PATCH_MARKER} twice",
        labels=f"label,x,y,z\n{base.label_row}\n{base.label_row}\n",
    )

    # Motion files for 'posable bake'.
    lines = base.bvh.splitlines()
    motion = lines.index("MOTION")
    hierarchy = lines[:motion]
    frames = lines[motion + 3 : motion + 5]
    short = [*hierarchy, "MOTION", "Frames: 2", lines[motion + 2], *frames]
    shoulder = next(i for i, line in enumerate(short) if line.strip() == "JOINT LeftShoulder") + 3
    assert short[shoulder].strip().startswith("CHANNELS 3 "), short[shoulder]
    bad = list(short)
    bad[shoulder] = bad[shoulder].replace("CHANNELS 3", "CHANNELS 2")
    _write(out / "bvh_channel_count.bvh", "\n".join(bad) + "\n")
    cases.append(("bvh_channel_count.bvh", f"line {shoulder + 1} declares CHANNELS 2 but names 3 channels"))
    bad = [*short[:-2], *(" ".join(row.split()[:-3]) for row in frames)]
    _write(out / "bvh_frame_values.bvh", "\n".join(bad) + "\n")
    cases.append(("bvh_frame_values.bvh", "the frame lines have 3 values fewer than the hierarchy's channels"))

    from pipeline.formats.c3d import write_c3d
    from pipeline.formats.trc import format_trc, parse_trc, trajectories

    full = parse_trc(base.trc, "take.trc")
    traj = trajectories(full.labels[:3], full.positions[:20, :3], full.frame_rate, int(full.frames[0]))
    rows = format_trc(trajectories(traj.labels, traj.positions[:3], traj.frame_rate), "mm", "take.trc", 3)
    rows = rows.splitlines()
    rows[7] = rows[7].rsplit("\t", 1)[0]  # the second frame loses its last field (marker 3's Z)
    _write(out / "trc_missing_columns.trc", "\n".join(rows) + "\n")
    cases.append(("trc_missing_columns.trc", "data line 8 (frame 2) has 10 fields, the header needs 11"))
    with tempfile.TemporaryDirectory() as tmp:
        write_c3d(Path(tmp) / "take.c3d", traj)
        data = (Path(tmp) / "take.c3d").read_bytes()
    _write(out / "c3d_truncated.c3d", data[: len(data) - 400])
    cases.append(("c3d_truncated.c3d", f"a C3D of {traj.frame_count} frames with its last 400 bytes cut off"))
    return cases


def _write(path: Path, content: str | bytes) -> None:
    path.write_bytes(content) if isinstance(content, bytes) else path.write_text(content)


def main(argv: list[str]) -> int:
    out = Path(argv[0]) if argv else DEFAULT_OUT
    out.mkdir(parents=True, exist_ok=True)
    cases = write_cases(out, make_base())
    readme = [
        "# Bad-input corpus",
        "",
        "Written by `tools/make_bad_corpus.py` (do not edit by hand: rerun it);",
        "run by `tests/test_bad_input.py`.",
        "Session folders are run with `posable build`, motion files with `posable bake`.",
        "",
        "| case | fault |",
        "| --- | --- |",
        *(f"| `{name}` | {fault} |" for name, fault in cases),
    ]
    (out / "README.md").write_text("\n".join(readme) + "\n")
    total = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(f"wrote {len(cases)} cases to {out} ({total / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
