"""The asset folder: its layout, atomic writes, provenance stamps and the build lock.

This module is the only place that knows where things live inside an asset
(docs/design.md, "Stages and the asset folder")::

    asset/
    ├─ posable.json              which session the asset is built from; each stage's wall-clock timings
    ├─ scans/<scan>.usdc         ingest
    ├─ scans/<scan>.markers.usda markers (sublayers the scan)
    ├─ rig/skeleton.usda         solve
    ├─ template/cage.usda        template
    ├─ displacement/<scan>.exr   displace
    ├─ examples.usda             displace
    ├─ asset.usda                compose
    └─ anim/<take>/...           bake

Every file is written through :func:`atomic_path` (a temporary file in the same folder, then
``os.replace``), so a reader or a rerun after a crash sees either the old file or the new one,
never half of one. Every USD layer carries a :class:`Provenance` stamp in its
``customLayerData["posable"]``; a stage whose stamp matches what it would write now is skipped.
Stamps hold no timestamps or host names, so two builds of the same session are byte-identical.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.errors import BusyError, InputError

ASSET_FORMAT = 1
_TEMP_MARK = ".tmp-"


# --------------------------------------------------------------------------------------------
# names that become paths, folders that hold someone's work

NAME_RULE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_-]{0,63}$")
"""A name that becomes a file or folder name (a take, an edit, a scan, a pose): letters, digits, ``_`` and ``-``,
not starting with ``-`` (it would read as an option), at most 64 characters. No ``.``, no separator: such a name
can never leave the folder it names something in."""
IDENTIFIER_RULE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")
"""A name that also becomes a USD prim or variant name (a scan, a pose): :data:`NAME_RULE` without ``-`` and not
starting with a digit."""


def name_problem(value: object, identifier: bool = False) -> str | None:
    """Why ``value`` cannot be a name (:data:`NAME_RULE`, or :data:`IDENTIFIER_RULE` with ``identifier``), as a
    clause; None when it can."""
    rule = IDENTIFIER_RULE if identifier else NAME_RULE
    if not isinstance(value, str) or not rule.match(value):
        allowed = ("letters, digits and '_', starting with a letter or '_'" if identifier else
                   "letters, digits, '_' and '-', not starting with '-'")
        return f"{value!r} is not a name: {allowed}, at most 64 characters (it becomes a file name)"
    return None


def checked_name(value: object, what: str, identifier: bool = False) -> str:
    """``value`` if it is a name (:func:`name_problem`), else an InputError naming ``what`` (an option such as
    ``--take``, or a file and key)."""
    problem = name_problem(value, identifier)
    if problem:
        raise InputError(what, problem)
    return str(value)


def checked_output_folder(folder: str | os.PathLike[str], recognised: Callable[[Path], bool], what: str,
                          force: bool = False) -> Path:
    """``folder`` resolved, if a command may write into it: it does not exist, is empty, or ``recognised(folder)``
    says it holds what this command writes (``what``, e.g. "a virtual session"). Anything else is someone's work:
    an InputError unless ``force``. A file where the folder should be is refused even with ``force``."""
    path = Path(folder).resolve()
    if not str(folder).strip():
        raise InputError("''", f"expected a folder for {what}, got an empty name")
    if path.exists() and not path.is_dir():
        raise InputError(path, f"is a file, not a folder for {what}")
    if force or not path.is_dir() or not any(path.iterdir()) or recognised(path):
        return path
    shown = ", ".join(sorted(e.name for e in path.iterdir())[:4])
    raise InputError(path, f"holds files that are not {what} ({shown}, ...): name an empty or new folder, or pass "
                           "--force to write into it anyway")


def checked_output_file(path: str | os.PathLike[str], recognised: Callable[[Path], bool], what: str,
                        force: bool = False) -> Path:
    """``path`` resolved, if a command may write it: it does not exist, or ``recognised(path)`` says this command
    wrote it (``what``, e.g. "a picture of posable's"). An existing file of someone else's is refused unless
    ``force``; a folder, or an empty name, always."""
    if not str(path).strip():
        raise InputError("''", f"expected a file name for {what}, got an empty name")
    out = Path(path).resolve()
    if out.is_dir():
        raise InputError(out, f"is a folder, not a file for {what}")
    if out.exists() and not force and not recognised(out):
        raise InputError(out, f"exists and is not {what}: name a new file, or pass --force to replace it")
    return out


def folder_record(folder: str | os.PathLike[str], command: str) -> Path:
    """The file by which a command that writes a whole folder (``report``, ``demo``) marks the folder as its own:
    ``.posable-<command>``, written before anything else, so a rerun after a crash recognises it."""
    return Path(folder) / f".posable-{command}"


def claim_folder(folder: str | os.PathLike[str], command: str) -> None:
    """Create ``folder`` (if new) and write its :func:`folder_record` for ``command``."""
    record = folder_record(folder, command)
    if not record.is_file():
        write_text_atomically(record, json.dumps({"command": f"posable {command}", "posable": __version__}) + "\n")


def is_claimed_by(command: str) -> Callable[[Path], bool]:
    """A recogniser for :func:`checked_output_folder`: the folder holds ``command``'s :func:`folder_record`."""
    return lambda folder: folder_record(folder, command).is_file()


def is_asset_folder(folder: str | os.PathLike[str]) -> bool:
    """True for a folder that ``posable build`` made: its ``posable.json`` reads as an asset record, or it holds
    only the lock of a build that stopped before writing one."""
    layout = AssetLayout(Path(folder).resolve())
    if {e.name for e in layout.root.iterdir()} <= {layout.lock.name}:
        return True
    try:
        read_asset_record(layout)
    except InputError:
        return False
    return True


# --------------------------------------------------------------------------------------------
# atomic writes


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it over ``path``.

    The temporary name keeps the final suffix (``.<stem>.tmp-<id>.usdc``) because USD and
    OpenImageIO choose the file format from it. On an exception the temporary file is removed
    and ``path`` is untouched. The parent folder is created if missing.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.stem}{_TEMP_MARK}{os.getpid()}-{uuid.uuid4().hex[:8]}{final.suffix}")
    try:
        yield tmp
        with open(tmp, "rb+") as handle:  # flush to disk before the rename makes it visible
            os.fsync(handle.fileno())
        os.replace(tmp, final)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def write_bytes_atomically(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` through :func:`atomic_path`."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomically(path: str | os.PathLike[str], text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` through :func:`atomic_path`."""
    write_bytes_atomically(path, text.encode("utf-8"))


def remove_stale_temporaries(folder: str | os.PathLike[str]) -> list[Path]:
    """Delete temporary files and folders that a killed process left in ``folder`` (recursively).

    Only names made by :func:`atomic_path` (and by USD and OpenImageIO beside them, which keep its
    prefix) and private scratch folders named the same way (``.<what>.tmp-<pid>-<id>``: a stitch, a
    Dask cluster's scratch space) are touched, except this process's own (a local cluster it started
    for an earlier stage). Call it while holding the asset lock, so no live writer's temporary file is
    removed. Returns the removed paths.
    """
    removed: list[Path] = []
    root = Path(folder)
    if not root.is_dir():
        return removed
    own = re.compile(rf"{re.escape(_TEMP_MARK)}{os.getpid()}-")
    for candidate in sorted(root.rglob(f".*{_TEMP_MARK}*")):
        if any(parent in removed for parent in candidate.parents) or own.search(candidate.name):
            continue  # inside a scratch folder removed already, or this process's own
        if candidate.is_dir() and not candidate.is_symlink():
            shutil.rmtree(candidate, ignore_errors=True)
        elif candidate.is_file() or candidate.is_symlink():
            candidate.unlink(missing_ok=True)
        else:
            continue
        removed.append(candidate)
    return removed


# --------------------------------------------------------------------------------------------
# provenance


def file_digest(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a file's bytes, as ``"sha256:<hex>"``."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return f"sha256:{digest.hexdigest()}"


def _canonical(value: Any) -> Any:
    """A JSON-ready copy with sorted keys and tuples as lists, so digests do not depend on order."""
    if isinstance(value, Mapping):
        return {str(k): _canonical(value[k]) for k in sorted(value, key=str)}
    if isinstance(value, list | tuple):
        return [_canonical(v) for v in value]
    if isinstance(value, Path):
        return value.as_posix()
    return value


@dataclass(frozen=True)
class Provenance:
    """What a layer was made from: the stage, its config and the digests of its inputs.

    ``inputs`` maps a name (a path relative to the session or asset folder) to
    :func:`file_digest` of that file, or to any string that identifies an input's content.
    """

    stage: str
    config: Mapping[str, Any] = field(default_factory=dict)
    inputs: Mapping[str, str] = field(default_factory=dict)
    version: str = __version__

    def digest(self) -> str:
        """SHA-256 over stage, config, inputs and posable version: equal digests, equal output."""
        body = json.dumps(
            _canonical({"stage": self.stage, "config": self.config, "inputs": self.inputs,
                        "version": self.version}),
            sort_keys=True, separators=(",", ":"),
        )
        return "sha256:" + hashlib.sha256(body.encode()).hexdigest()

    def as_dict(self) -> dict[str, Any]:
        """The stamp as written into ``customLayerData["posable"]`` (JSON-compatible)."""
        return {
            "stage": self.stage,
            "version": self.version,
            "config": json.dumps(_canonical(self.config), sort_keys=True),
            "inputs": dict(sorted(self.inputs.items())),
            "digest": self.digest(),
        }


def read_layer_header(path: str | os.PathLike[str], key: str) -> dict[str, Any] | None:
    """``customLayerData[key]`` of a USD layer, read from its header only; ``None`` if absent or unreadable."""
    from pxr import Sdf

    if not Path(path).is_file():
        return None
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path), metadataOnly=True)
    except Exception:  # an unreadable layer is simply not current; its writer rewrites it
        return None
    if layer is None:
        return None
    value = dict(layer.customLayerData).get(key)
    return dict(value) if value else None


def read_layer_stamp(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The provenance stamp of a USD layer, read from its header only; ``None`` if absent."""
    return read_layer_header(path, "posable")


def layer_identity(path: str | os.PathLike[str]) -> str:
    """What a downstream stage records as this posable layer's content: its provenance digest.

    A layer's bytes also hold measurements that differ between identical runs (the solve's wall
    time); its stamp digest names what it was made from, so downstream stamps do not change when
    only such a measurement did. Layers without a stamp fall back to their file digest.
    """
    stamp = read_layer_stamp(path)
    return stamp["digest"] if stamp and "digest" in stamp else file_digest(path)


def layer_is_current(path: str | os.PathLike[str], provenance: Provenance) -> bool:
    """True when ``path`` exists and carries exactly this provenance (the stage may skip it)."""
    stamp = read_layer_stamp(path)
    return stamp is not None and stamp.get("digest") == provenance.digest()


def save_stage_atomically(stage: Any, path: str | os.PathLike[str], provenance: Provenance) -> None:
    """Stamp ``stage``'s root layer with ``provenance`` and export it to ``path`` atomically.

    ``stage`` is a ``Usd.Stage`` (usually in memory) or an ``Sdf.Layer``; the file format
    follows the suffix.
    """
    layer = stage.GetRootLayer() if hasattr(stage, "GetRootLayer") else stage
    data = dict(layer.customLayerData)
    data["posable"] = provenance.as_dict()
    layer.customLayerData = data
    with atomic_path(path) as tmp:
        if not layer.Export(str(tmp)):
            raise OSError(f"{path}: USD could not write the layer")


# --------------------------------------------------------------------------------------------
# layout


@dataclass(frozen=True)
class AssetLayout:
    """Paths inside one asset folder. Nothing else in posable builds an asset path by hand."""

    root: Path

    @property
    def record(self) -> Path:
        """``posable.json``: the asset's format and the session it is built from."""
        return self.root / "posable.json"

    @property
    def lock(self) -> Path:
        return self.root / ".posable.lock"

    @property
    def scans_dir(self) -> Path:
        return self.root / "scans"

    def scan_layer(self, scan: str) -> Path:
        return self.scans_dir / f"{checked_name(scan, 'scan')}.usdc"

    def markers_layer(self, scan: str) -> Path:
        """The markers of a scan; sublayers :meth:`scan_layer`."""
        return self.scans_dir / f"{checked_name(scan, 'scan')}.markers.usda"

    @property
    def skeleton_layer(self) -> Path:
        return self.root / "rig" / "skeleton.usda"

    @property
    def cage_layer(self) -> Path:
        return self.root / "template" / "cage.usda"

    def displacement_texture(self, scan: str) -> Path:
        return self.root / "displacement" / f"{checked_name(scan, 'scan')}.exr"

    @property
    def examples_layer(self) -> Path:
        return self.root / "examples.usda"

    @property
    def asset_layer(self) -> Path:
        return self.root / "asset.usda"

    def anim_dir(self, take: str) -> Path:
        return self.root / "anim" / checked_name(take, "--take")

    def edit_dir(self, name: str) -> Path:
        """An edited body's folder (``posable compose --edit ... --as NAME``)."""
        return self.root / "edits" / checked_name(name, "--as")

    @property
    def pictures_dir(self) -> Path:
        return self.root / "pictures"


def checked_layout(root: str | os.PathLike[str], session_dir: str | os.PathLike[str]) -> AssetLayout:
    """The layout of asset folder ``root`` for ``session_dir``, refused (InputError) inside the session folder.

    Writes nothing, so it can run before the asset's lock is taken (the lock file lives in the asset folder).
    """
    layout = AssetLayout(Path(root).resolve())
    session = Path(session_dir).resolve()
    if layout.root == session or session in layout.root.parents:
        raise InputError(layout.root, "the asset folder must not be inside the session folder (inputs are read-only)")
    return layout


def init_asset(root: str | os.PathLike[str], session_dir: str | os.PathLike[str]) -> AssetLayout:
    """Create (or reopen) an asset folder bound to ``session_dir``; returns its layout.

    An existing asset built from a different session is refused, so two sessions never mix
    in one folder.
    """
    layout = checked_layout(root, session_dir)
    session = Path(session_dir).resolve()
    if layout.record.is_file():
        bound = Path(read_asset_record(layout)["session"])
        if bound != session:
            raise InputError(layout.record, f"asset was built from session {bound}, not {session}")
        return layout
    layout.root.mkdir(parents=True, exist_ok=True)
    record = {"format": ASSET_FORMAT, "posable": __version__, "session": session.as_posix()}
    write_text_atomically(layout.record, json.dumps(record, indent=2, sort_keys=True) + "\n")
    return layout


def read_asset_record(layout: AssetLayout) -> dict[str, Any]:
    """The parsed ``posable.json`` of an asset; an InputError names what is wrong with it."""
    if not layout.record.is_file():
        raise InputError(layout.root, "not a posable asset (no posable.json); run 'posable build SESSION ASSET'")
    try:
        record = json.loads(layout.record.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(layout.record, f"unreadable asset record: {exc}") from None
    if not isinstance(record, dict):
        raise InputError(layout.record, f"unreadable asset record: expected a JSON object, got {type(record).__name__}")
    if record.get("format") != ASSET_FORMAT or not isinstance(record.get("session"), str):
        raise InputError(layout.record, f"unsupported asset record (format {record.get('format')!r})")
    return record


TIMINGS = "timings"
"""``posable.json``'s key of each stage's wall-clock figures (:func:`record_timings`)."""


def _wall_clock(details: Any) -> dict[str, Any]:
    """The figures of a stage report's ``details`` named ``seconds`` or ``*_seconds``, nested as they are there."""
    out: dict[str, Any] = {}
    for key, value in (details.items() if isinstance(details, Mapping) else ()):
        if isinstance(value, Mapping):
            if inner := _wall_clock(value):
                out[str(key)] = inner
        elif (key == "seconds" or str(key).endswith("_seconds")) and isinstance(value, int | float) \
                and not isinstance(value, bool):
            out[str(key)] = round(float(value), 3)
    return out


def record_timings(layout: AssetLayout, stage: str, seconds: float, details: Mapping[str, Any] | None = None
                   ) -> None:
    """Record a stage run's wall-clock figures in ``posable.json`` (``timings.<stage>``): ``seconds``, its wall time,
    and ``details``, the figures of its report's details that :func:`_wall_clock` picks (the solve's minimiser
    time, each displaced scan's). The layers carry no such figure, so one session built twice gives the same
    layers; only this record differs. Called under the asset lock (:func:`pipeline.builder.build`)."""
    record = read_asset_record(layout)
    timings = record.get(TIMINGS)
    timings = dict(timings) if isinstance(timings, Mapping) else {}
    entry: dict[str, Any] = {"seconds": round(float(seconds), 3)}
    if inner := _wall_clock(details):
        entry["details"] = inner
    timings[stage] = entry
    record[TIMINGS] = timings
    write_text_atomically(layout.record, json.dumps(record, indent=2, sort_keys=True) + "\n")


def recorded_seconds(layout: AssetLayout, stage: str, detail: str | None = None) -> float | None:
    """The wall time ``posable.json`` records for ``stage``'s last run (:func:`record_timings`), or with ``detail``
    the figure of that name in its report's details (``recorded_seconds(layout, "solve", "seconds")``: the
    solve's minimiser time); None when not recorded (an asset built before timings were, a stage run outside
    :func:`pipeline.builder.build`) or the record is unreadable."""
    try:
        timings = read_asset_record(layout).get(TIMINGS)
    except InputError:
        return None
    entry = timings.get(stage) if isinstance(timings, Mapping) else None
    if isinstance(entry, Mapping) and detail is not None:
        entry = entry.get("details")
    value = entry.get(detail or "seconds") if isinstance(entry, Mapping) else None
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def open_asset(root: str | os.PathLike[str]) -> tuple[AssetLayout, Path]:
    """The layout of an existing asset and the session folder it was built from."""
    layout = AssetLayout(Path(root).resolve())
    return layout, Path(read_asset_record(layout)["session"])


@contextlib.contextmanager
def asset_lock(layout: AssetLayout, wait: bool = False, shared: bool = False,
               holder: str = "posable") -> Iterator[None]:
    """Hold the asset's lock: exclusively for a stage (a second run fails with BusyError), or ``shared``.

    The lock is an ``flock`` on ``.posable.lock``: the kernel releases it when the process dies,
    so a crashed build never leaves the asset locked. With ``wait`` the caller blocks instead.
    Stages hold it exclusively; bakes hold it ``shared`` (they read the composed asset and write only
    ``anim/<take>/``, which has its own locks), so bakes of several takes, and a farm's tasks, run side by
    side, while no stage rewrites what a bake reads, nor removes a bake's temporary files. ``holder`` says
    what the exclusive holder runs (e.g. ``posable compose``); a refused run names it with its pid.
    Stale temporary files are removed once the exclusive lock is held.
    """
    layout.root.mkdir(parents=True, exist_ok=True)
    with open(layout.lock, "a+") as handle:
        try:
            fcntl.flock(handle, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            raise BusyError(f"{layout.root}: another posable run holds the asset ({lock_holders(handle)}); "
                            "wait for it (--wait) or stop it") from None
        if not shared:
            handle.seek(0)
            handle.truncate()
            handle.write(f"pid {os.getpid()} ({holder})")
            handle.flush()
        try:
            if not shared:
                remove_stale_temporaries(layout.root)
            yield
        finally:
            if not shared:
                handle.seek(0)
                handle.truncate()
            fcntl.flock(handle, fcntl.LOCK_UN)


def lock_holders(handle: Any) -> str:
    """Who holds the ``flock`` of the open lock file ``handle``: ``"pid N: what it runs"``, comma-separated.

    The holders are read from ``/proc/locks`` (Linux), which is right even for shared holders and after a holder
    was killed; what each runs is the description an exclusive holder wrote into the file, or its command line.
    Elsewhere, the file's description alone, or ``"another process"``.
    """
    handle.seek(0)
    recorded = handle.read().strip()
    pids = _flock_pids(os.fstat(handle.fileno()))
    if pids is None:
        return recorded or "another process"
    described = []
    for pid in pids:
        m = re.fullmatch(rf"pid {pid}(?: \((.*)\))?", recorded)
        described.append(f"pid {pid}: {m.group(1) if m and m.group(1) else _command_line(pid)}")
    return ", ".join(described) or recorded or "another process"


def _flock_pids(st: os.stat_result) -> list[int] | None:
    """Pids holding an ``flock`` on the file of ``st`` (waiters excluded), from ``/proc/locks``; None without it."""
    try:
        text = Path("/proc/locks").read_text()
    except OSError:
        return None
    device = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    exact, same_inode = [], []
    for line in text.splitlines():
        fields = line.split()
        if len(fields) < 6 or fields[1] != "FLOCK":  # "N: -> FLOCK ..." lines are waiters
            continue
        try:
            pid, where = int(fields[4]), fields[5]
        except ValueError:
            continue
        if where == device:
            exact.append(pid)
        elif where.rsplit(":", 1)[-1] == str(st.st_ino):  # a file system that reports another device number
            same_inode.append(pid)
    return list(dict.fromkeys(exact or same_inode))


def _command_line(pid: int) -> str:
    """A short form of process ``pid``'s command line (``posable bake ASSET ...``), or ``"running"``."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return "running"
    argv = [a for a in argv if a]
    if len(argv) > 1 and Path(argv[0]).name.startswith("python"):
        argv = argv[1:]
        if argv[:2] == ["-m", "pipeline.cli"]:
            argv = ["posable", *argv[2:]]
    if argv:
        argv[0] = Path(argv[0]).name
    text = " ".join(argv) or "running"
    return text if len(text) <= 160 else text[:157] + "..."
