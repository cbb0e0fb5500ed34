"""The asset folder: its layout, atomic writes, provenance stamps and the build lock.

This module is the only place that knows where things live inside an asset (ARCHITECTURE §1)::

    asset/
    ├─ posable.json              which session the asset is built from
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
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.errors import BusyError, InputError

ASSET_FORMAT = 1
_TEMP_MARK = ".tmp-"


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
    """Delete temporary files that a killed process left in ``folder`` (recursively).

    Only names made by :func:`atomic_path` are touched. Call it while holding the asset lock, so
    no live writer's temporary file is removed. Returns the removed paths.
    """
    removed = []
    root = Path(folder)
    if not root.is_dir():
        return removed
    for candidate in sorted(root.rglob(f".*{_TEMP_MARK}*")):
        if candidate.is_file():
            candidate.unlink()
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


def read_layer_stamp(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The provenance stamp of a USD layer, read from its header only; ``None`` if absent."""
    from pxr import Sdf

    if not Path(path).is_file():
        return None
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path), metadataOnly=True)
    except Exception:  # an unreadable layer is simply not current; the stage rewrites it
        return None
    if layer is None:
        return None
    stamp = dict(layer.customLayerData).get("posable")
    return dict(stamp) if stamp else None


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
        return self.scans_dir / f"{scan}.usdc"

    def markers_layer(self, scan: str) -> Path:
        """The markers of a scan; sublayers :meth:`scan_layer`."""
        return self.scans_dir / f"{scan}.markers.usda"

    @property
    def skeleton_layer(self) -> Path:
        return self.root / "rig" / "skeleton.usda"

    @property
    def cage_layer(self) -> Path:
        return self.root / "template" / "cage.usda"

    def displacement_texture(self, scan: str) -> Path:
        return self.root / "displacement" / f"{scan}.exr"

    @property
    def examples_layer(self) -> Path:
        return self.root / "examples.usda"

    @property
    def asset_layer(self) -> Path:
        return self.root / "asset.usda"

    def anim_dir(self, take: str) -> Path:
        return self.root / "anim" / take

    @property
    def pictures_dir(self) -> Path:
        return self.root / "pictures"


def init_asset(root: str | os.PathLike[str], session_dir: str | os.PathLike[str]) -> AssetLayout:
    """Create (or reopen) an asset folder bound to ``session_dir``; returns its layout.

    An existing asset built from a different session is refused, so two sessions never mix
    in one folder.
    """
    layout = AssetLayout(Path(root).resolve())
    session = Path(session_dir).resolve()
    if layout.root == session or session in layout.root.parents:
        raise InputError(layout.root, "the asset folder must not be inside the session folder (inputs are read-only)")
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
    if record.get("format") != ASSET_FORMAT or "session" not in record:
        raise InputError(layout.record, f"unsupported asset record (format {record.get('format')!r})")
    return record


def open_asset(root: str | os.PathLike[str]) -> tuple[AssetLayout, Path]:
    """The layout of an existing asset and the session folder it was built from."""
    layout = AssetLayout(Path(root).resolve())
    return layout, Path(read_asset_record(layout)["session"])


@contextlib.contextmanager
def asset_lock(layout: AssetLayout, wait: bool = False) -> Iterator[None]:
    """Hold an exclusive lock on the asset for a build; a second build fails with BusyError.

    The lock is an ``flock`` on ``.posable.lock``: the kernel releases it when the process dies,
    so a crashed build never leaves the asset locked. With ``wait`` the caller blocks instead.
    Stale temporary files are removed once the lock is held.
    """
    layout.root.mkdir(parents=True, exist_ok=True)
    with open(layout.lock, "a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            raise BusyError(f"{layout.root}: another posable run holds the asset ({holder}); "
                            "wait for it or stop it") from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()}")
        handle.flush()
        try:
            remove_stale_temporaries(layout.root)
            yield
        finally:
            handle.seek(0)
            handle.truncate()
            fcntl.flock(handle, fcntl.LOCK_UN)
