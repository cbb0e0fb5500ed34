"""The bad-input corpus through the real command line (docs/reliability.md): every fault is exit status 2 and one line.

``tests/data/bad/`` (written by ``tools/make_bad_corpus.py``, listed in its README) holds one minimal session
folder per session, scan, marker-set or labels fault, run with ``posable build``, and one motion file per take
fault, run with ``posable bake`` on the composed asset of conftest.py. For every case: the status is 2; stderr
is exactly one line naming the offending file (and the line or key) and what is wrong; no traceback anywhere;
nothing of the failing item is written into the asset; the inputs are byte for byte what they were. The CLI
runs two at a time in one module fixture, beside the asset's build.
"""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import pytest

CORPUS = (Path(__file__).parent / "data" / "bad").resolve()
PARALLEL = 2


@dataclass(frozen=True)
class Case:
    """A corpus entry: the file the message must name (relative to the case folder, or the motion file itself,
    ``""``), what the message must say, and which stage outputs may exist afterwards."""

    file: str
    says: tuple[str, ...]
    written: tuple[str, ...] = ()  # what a build writes before it fails (posable.json, the lock and these)


BOUND = ("posable.json", ".posable.lock")  # a session that validates binds the asset before any stage runs

SESSION_CASES = {
    "ply_truncated": Case("scans/reference.ply", ("cannot read mesh", "element 'face'", "early end-of-file"), BOUND),
    "ply_garbage": Case("scans/reference.ply", ("not a PLY file",), BOUND),
    "ply_no_colours": Case("scans/reference.ply", ("no vertex colours",), BOUND),
    "ply_no_faces_left": Case("scans/reference.ply", ("no faces left: all 241 are defective (241 zero-area faces)",),
                              BOUND),  # NaN vertices, zero-area and duplicate faces alone are mended
    "units_mm_as_metres": Case(
        "scans/reference.ply", ("in the declared units 'm'", "millimetres", "fix 'units' in session.toml"), BOUND
    ),
    "obj_truncated": Case("scans/reference.obj:{last}", ("a face needs at least 3 corners, got 2",), BOUND),
    "obj_garbage": Case("scans/reference.obj:", ("not UTF-8 text",), BOUND),
    "session_unknown_key": Case("session.toml", ("key 'scanner.pitch_mm': unknown key",)),
    "session_wrong_type": Case("session.toml", ("key 'scanner.heads'", "valid integer", "'4'")),
    "session_missing_scan": Case("session.toml", ("key 'scans[0].file'", "'scans/missing.ply' not found")),
    "session_scan_outside": Case("session.toml", ("key 'scans[0].file'", "inside the session folder", "'../x.ply'")),
    "session_scan_absolute": Case(
        "session.toml", ("key 'scans[0].file'", "inside the session folder", "'/data/scans/reference.ply'")
    ),
    "markerset_unknown_joint": Case("markerset.toml", ("key 'markers[0].joint'", "unknown joint 'pelvis'")),
    "labels_duplicate": Case(
        "labels/reference.csv:3", ("marker 'PELV01' is labelled twice",), BOUND
    ),  # ingest reads the reference labels first (the scanner's frame, docs/design.md): nothing written
}

BAKE_CASES = {
    "bvh_channel_count.bvh": Case(":31", ("CHANNELS declares 2 channels for joint 'LeftShoulder' but names 3",)),
    "bvh_frame_values.bvh": Case(":{last_but_one}", ("frame 1 has", "values, the hierarchy declares")),
    "trc_missing_columns.trc": Case(":8", ("10 columns, the header needs 11", "missing columns")),
    "c3d_truncated.c3d": Case("", ("truncated file", "20 frames declared")),
}


@dataclass(frozen=True)
class Run:
    returncode: int
    stdout: str
    stderr: str
    before: dict[str, str]  # input file -> digest, before and after the run
    after: dict[str, str]
    listing: tuple[str, ...]  # the asset's files afterwards
    listing_before: tuple[str, ...] = ()


def _digests(root: Path) -> dict[str, str]:
    paths = sorted(p for p in root.rglob("*") if p.is_file()) if root.is_dir() else [root]
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}


def _listing(root: Path) -> tuple[str, ...]:
    return (
        tuple(sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())) if root.exists() else ()
    )


def _cli(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pipeline.cli", *map(str, args)], capture_output=True, text=True, timeout=120
    )


def _placeholders(case: Case, path: Path) -> str:
    """``case.file`` with ``{last}`` / ``{last_but_one}`` as the line numbers of ``path``'s last lines."""
    if "{" not in case.file:
        return case.file
    lines = path.read_text().splitlines()
    return case.file.format(last=len(lines), last_but_one=len(lines) - 1)


@pytest.fixture(scope="module")
def runs(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Run]:
    """Every case through the CLI, two at a time: ``posable build CASE ASSET`` for the session cases (started
    first, so they run while the composed asset is built in this process), then ``posable bake ASSET MOTION
    --take NAME`` on :func:`composed_asset` (conftest.py: shared, never modified) for the take cases."""
    root = tmp_path_factory.mktemp("bad_assets")
    before = {name: _digests(CORPUS / name) for name in (*SESSION_CASES, *BAKE_CASES)}

    def build(name: str) -> Run:
        asset = root / name
        proc = _cli("build", CORPUS / name, asset)
        return Run(proc.returncode, proc.stdout, proc.stderr, before[name], _digests(CORPUS / name), _listing(asset))

    def bake(name: str, asset: Path) -> Run:
        proc = _cli("bake", asset, CORPUS / name, "--take", name.split(".")[0])
        return Run(proc.returncode, proc.stdout, proc.stderr, before[name], _digests(CORPUS / name), ())

    with ThreadPoolExecutor(PARALLEL) as pool:
        futures = {name: pool.submit(build, name) for name in SESSION_CASES}
        asset = request.getfixturevalue("composed_asset")
        listing = _listing(asset)
        futures |= {name: pool.submit(bake, name, asset) for name in BAKE_CASES}
        out = {name: future.result() for name, future in futures.items()}
    after = _listing(asset)
    for name in BAKE_CASES:  # the asset as a whole, before and after all the bakes
        out[name] = replace(out[name], listing=after, listing_before=listing)
    return out


def _one_line_naming(run: Run, command: str, where: str, says: tuple[str, ...]) -> str:
    assert "Traceback" not in run.stdout + run.stderr, run.stderr
    assert run.returncode == 2, (run.returncode, run.stderr)
    lines = run.stderr.splitlines()
    assert len(lines) == 1, lines
    line = lines[0]
    assert line.startswith(f"posable {command}: error: {where}"), line
    for fragment in says:
        assert fragment in line, (fragment, line)
    return line


@pytest.mark.parametrize("name", list(SESSION_CASES))
def test_bad_session_input_is_one_line_and_status_2(runs, name):
    case, run = SESSION_CASES[name], runs[name]
    where = CORPUS / name / _placeholders(case, CORPUS / name / case.file.split(":")[0])
    _one_line_naming(run, "build", str(where), case.says)
    assert run.after == run.before  # the session is read-only input
    assert set(run.listing) == set(case.written), run.listing  # nothing of the failing item


@pytest.mark.parametrize("name", list(BAKE_CASES))
def test_bad_take_is_one_line_and_status_2(runs, name):
    case, run = BAKE_CASES[name], runs[name]
    where = f"{CORPUS / name}{_placeholders(case, CORPUS / name)}"
    _one_line_naming(run, "bake", where, case.says)
    assert run.after == run.before
    assert run.listing == run.listing_before and not any(p.startswith("anim/") for p in run.listing)


def test_a_scan_symlinked_out_of_the_session_is_refused(tmp_path):
    """A scan path inside the folder whose symlink leads out of it: refused after resolving, as ``../x.ply``."""
    session = tmp_path / "session"
    shutil.copytree(CORPUS / "labels_duplicate", session)
    outside = tmp_path / "elsewhere.ply"
    (session / "scans" / "reference.ply").rename(outside)
    (session / "scans" / "reference.ply").symlink_to(outside)
    before = _digests(session) | _digests(outside)
    proc = _cli("build", session, tmp_path / "asset")
    run = Run(proc.returncode, proc.stdout, proc.stderr, before, _digests(session) | _digests(outside), ())
    where = session.resolve() / "session.toml"
    _one_line_naming(run, "build", str(where), ("key 'scans[0].file'", "'scans/reference.ply' leaves the session"))
    assert run.after == run.before and not (tmp_path / "asset").exists()


def test_the_corpus_is_complete_and_small():
    """Every case of the corpus is tested, and the corpus stays commit-sized."""
    entries = {p.name for p in CORPUS.iterdir()} - {"README.md"}
    assert entries == set(SESSION_CASES) | set(BAKE_CASES)
    sizes = [p.stat().st_size for p in CORPUS.rglob("*") if p.is_file()]
    assert max(sizes) < 16_000 and sum(sizes) < 256_000
