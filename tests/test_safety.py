"""What posable writes, reads and listens on (docs/reliability.md, "Safety").

- A build writes nothing outside its asset folder: the session folder is read-only, and HOME, TMPDIR and the working
  directory are empty folders that stay empty; under ``strace`` (where it can run) every file the build and its
  workers open for writing, create, rename or remove lies in the asset, or is one of a short list of system and code
  caches (named below). Temporary files live inside the asset, next to their targets.
- Inputs are never modified: the session's files (names, modes and SHA-256) are the same after the build.
- A Dask cluster that posable starts (``--scheduler local``) listens on 127.0.0.1 only, keeps its scratch space in
  the asset folder and removes it; given an address, posable starts no scheduler and opens no port.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from assetfiles import STAGES, asset_files, differences, stage_of, temporaries

SCANS = ("arm_05", "torso_04")
REPO = Path(__file__).resolve().parents[1]
TRACED = ("open,openat,creat,mkdir,mkdirat,rename,renameat,renameat2,unlink,unlinkat,rmdir,link,linkat,symlink,"
          "symlinkat,truncate")
WRITE_FLAGS = re.compile(r"O_WRONLY|O_RDWR|O_CREAT|O_TRUNC|O_APPEND|O_TMPFILE")
CALL = re.compile(r"^\d+\s+(\w+)\((.*)\)\s+=\s+(-?\d+)")


def _tree(root: Path) -> dict[str, tuple[int, str]]:
    """Every entry under ``root``: its mode and, for files, the SHA-256 of its bytes."""
    out = {}
    for path in sorted(root.rglob("*")):
        info = path.lstat()
        digest = hashlib.sha256(path.read_bytes()).hexdigest() if stat.S_ISREG(info.st_mode) else ""
        out[path.relative_to(root).as_posix()] = (stat.S_IMODE(info.st_mode), digest)
    return out


def _chmod_tree(root: Path, writable: bool) -> None:
    for path in [*sorted(root.rglob("*"), reverse=True), root]:
        mode = path.stat().st_mode
        if writable:
            path.chmod(mode | stat.S_IWUSR)
        else:
            path.chmod(mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))


def _strace() -> list[str] | None:
    """The strace command prefix, or None where strace is missing or may not trace here."""
    strace = shutil.which("strace")
    if strace is None:
        return None
    probe = subprocess.run([strace, "-f", "-qq", "-e", f"trace={TRACED}", "-o", os.devnull, "true"],
                           capture_output=True)
    return [strace, "-f", "-qq", "-y", "-e", f"trace={TRACED}"] if probe.returncode == 0 else None


def _written(log: Path, cwd: Path) -> set[Path]:
    """Paths that the traced processes opened for writing, created, renamed, linked or removed (successfully).

    ``strace -y`` writes a directory descriptor with its path (``3</a/b>``): a relative name after one is
    resolved in that folder (``shutil.rmtree`` removes by descriptor), after ``AT_FDCWD`` or none in ``cwd``.
    """
    out, pending = set(), {}
    for line in log.read_text(errors="replace").splitlines():
        pid = line.split(" ", 1)[0]
        if line.endswith("<unfinished ...>"):  # with -f, a call another process interrupted ends on a later line
            pending[pid] = line[: -len("<unfinished ...>")]
            continue
        resumed = re.match(r"^\d+\s+<\.\.\. \w+ resumed>(.*)$", line)
        if resumed:
            line = pending.pop(pid, "") + resumed.group(1)
        m = CALL.match(line)
        if not m or int(m.group(3)) < 0:
            continue
        call, args = m.group(1), m.group(2)
        if call in ("open", "openat") and not WRITE_FLAGS.search(args):
            continue
        folder = cwd
        for at_cwd, fd_path, name in re.findall(r'(AT_FDCWD)|\d+<([^>]*)>|"((?:[^"\\]|\\.)*)"', args):
            if at_cwd or fd_path:
                folder = Path(fd_path) if fd_path else cwd
            else:
                out.add(Path(os.path.normpath(folder / name)))  # an absolute name stays as it is
                folder = cwd
    return out


def _allowed(path: Path, asset: Path, tmpdir: Path) -> bool:
    """Outside the asset, only: /dev/null and the like, POSIX semaphores (/dev/shm), the socket folder of
    multiprocessing's forkserver (``--workers N``: ``TMPDIR/pymp-*``, removed at exit) and the file that
    ``tempfile`` creates and removes at once to see that TMPDIR is writable (8 random letters), and code caches
    beside the code (``__pycache__``: Python's bytecode and numba's compiled kernels)."""
    if path == asset or asset in path.parents:
        return True
    if str(path) in ("/dev/null", "/dev/tty") or Path("/dev/shm") in path.parents:
        return True
    if tmpdir in path.parents:
        top = path.relative_to(tmpdir).parts[0]
        return top.startswith("pymp-") or (path.parent == tmpdir and re.fullmatch(r"[a-z0-9_]{8}", top) is not None)
    return "__pycache__" in path.parts and (REPO in path.parents or Path(sys.prefix) in path.parents)


@pytest.fixture(scope="module")
def sealed(tmp_path_factory: pytest.TempPathFactory):
    """A build of a read-only session with HOME, TMPDIR and the working directory empty, traced where possible:
    ``(root, session tree before, exit status, stderr, paths written or None)``."""
    from pipeline.synth.session import synthesize

    root = tmp_path_factory.mktemp("safety")
    session = root / "session"
    synthesize(session, "quick", seed=0, only=SCANS)
    for name in ("home", "tmp", "cwd"):
        (root / name).mkdir()
    before = _tree(session)
    env = {k: v for k, v in os.environ.items() if not k.startswith("XDG_")}
    env |= {"HOME": str(root / "home"), "TMPDIR": str(root / "tmp"), "TEMP": str(root / "tmp"),
            "TMP": str(root / "tmp")}
    trace = _strace()
    log = root / "strace.log"
    command = [sys.executable, "-m", "pipeline.cli", "build", str(session), str(root / "asset"), "--workers", "2"]
    _chmod_tree(session, writable=False)
    try:
        proc = subprocess.run([*trace, "-o", str(log), *command] if trace else command, cwd=root / "cwd", env=env,
                              capture_output=True, text=True)
    finally:
        _chmod_tree(session, writable=True)
    written = _written(log, root / "cwd") if trace else None
    return root, before, proc.returncode, proc.stderr, written


def test_a_build_writes_only_inside_its_asset(sealed) -> None:
    root, _, code, err, written = sealed
    assert code == 0, err
    for name in ("home", "tmp", "cwd"):
        assert list((root / name).iterdir()) == [], f"the build left files in {name}"
    asset = root / "asset"
    assert temporaries(asset) == []
    unexpected = [rel for rel in asset_files(asset) if stage_of(rel) is None and rel != "posable.json"]
    assert unexpected == []
    assert {stage_of(rel) for rel in asset_files(asset)} >= set(STAGES)
    if written is None:
        pytest.skip("strace is not available here: the empty folders were checked, not every write")
    outside = sorted(str(p) for p in written if not _allowed(p, asset.resolve(), (root / "tmp").resolve()))
    assert outside == [], f"written outside the asset: {outside}"


def test_the_session_is_not_modified(sealed) -> None:
    root, before, code, err, _ = sealed
    assert code == 0, err
    assert _tree(root / "session") == before


def _listening(pid: int) -> list[tuple[int, str, int]]:
    import psutil

    out = []
    for p in [psutil.Process(pid), *psutil.Process(pid).children(recursive=True)]:
        for c in p.net_connections(kind="inet"):
            if c.status == psutil.CONN_LISTEN:
                out.append((p.pid, c.laddr.ip, c.laddr.port))
    return out


def test_a_local_dask_cluster_listens_on_loopback_only_and_cleans_up(sealed, tmp_path) -> None:
    from pipeline.builder import build
    from pipeline.executor import DaskExecutor, close_executor, make_executor

    root, *_ = sealed
    asset = tmp_path / "asset"
    shutil.copytree(root / "asset", asset, ignore=lambda d, names: [n for n in names if n.endswith(".usdc")
                                                                  and Path(d).name == "scans"])
    executor = make_executor(None, "local", scratch=asset)  # what `posable ingest ASSET --scheduler local` makes
    assert isinstance(executor, DaskExecutor)
    try:
        (report,) = build(root / "session", asset, workers=executor, stages=("ingest",))
        assert report.status == "ran"
        info = executor.client.scheduler_info(n_workers=-1)
        addresses = [executor.cluster.scheduler_address, *info["workers"],
                     *(w.get("nanny") for w in info["workers"].values() if w.get("nanny"))]
        assert addresses and all(a.startswith("tcp://127.0.0.1:") for a in addresses), addresses
        sockets = _listening(os.getpid())
        assert sockets and all(ip == "127.0.0.1" for _, ip, _ in sockets), sockets
        assert 8787 not in {port for _, _, port in sockets}  # no dashboard on its well-known port
        scratch = [p for p in asset.iterdir() if p.name.startswith(".dask.tmp-")]
        assert len(scratch) == 1 and any(scratch[0].rglob("worker-*"))  # the workers' scratch space is here
    finally:
        close_executor(executor)
    assert temporaries(asset) == []  # the scratch space went with the cluster
    assert differences(asset_files(asset), asset_files(root / "asset")) == []


def test_given_an_address_posable_starts_no_scheduler(tmp_path) -> None:
    from pipeline.errors import InputError
    from pipeline.executor import DaskExecutor, make_executor

    before = _listening(os.getpid())
    executor = make_executor(None, "tcp://127.0.0.1:9", scratch=tmp_path)  # port 9 (discard): nothing listens
    assert isinstance(executor, DaskExecutor) and executor.address == "tcp://127.0.0.1:9"
    executor.connect_timeout = 1.0
    with pytest.raises(InputError, match="cannot reach the Dask scheduler"):
        executor.start()
    assert executor.cluster is None and _listening(os.getpid()) == before
    assert list(tmp_path.iterdir()) == []


def test_a_cli_run_on_a_local_cluster_leaves_nothing_in_home_or_tmpdir(sealed, tmp_path) -> None:
    root, *_ = sealed
    asset = tmp_path / "asset"
    shutil.copytree(root / "asset", asset, ignore=lambda d, names: [n for n in names if n.endswith(".usdc")
                                                                  and Path(d).name == "scans"])
    home, tmp = tmp_path / "home", tmp_path / "tmp"
    home.mkdir()
    tmp.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("XDG_")}
    env |= {"HOME": str(home), "TMPDIR": str(tmp), "TEMP": str(tmp), "TMP": str(tmp)}
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "ingest", str(asset), "--scheduler", "local",
                           "--workers", "1"], cwd=tmp, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert list(home.iterdir()) == [] and list(tmp.iterdir()) == []
    assert temporaries(asset) == []
    assert differences(asset_files(asset), asset_files(root / "asset")) == []
