"""``posable bake``: a take baked through the posable body into chunked USD caches and value clips.

A take (BVH through a retarget map, or TRC/C3D markers solved by IK: :func:`pipeline.motion.takes.load_motion`) is a
pose per frame of the solved skeleton. Each frame's pose goes through :class:`pipeline.body.model.PosableBody` with
the model the asset was composed with (``knn``, k = 8, at the asset's surface level, as recorded in the payload), each
pose evaluated on its own (so a frame's points never depend on how the take was cut into chunks), and the frames are
written, with their normals and extents from one compiled pass (:mod:`pipeline.core.meshkernels`), as
time samples into one layer per chunk, ``anim/<take>/<take>.<first>-<last>.usdc``, atomically. Then
``UsdUtils.StitchClips`` gathers the chunks into ``anim/<take>/<take>.usda`` (value clips) and ``shot.usda``
references the asset and plays them (:mod:`pipeline.usd.clips`; docs/design.md, "Stages and the asset folder").

Three ways to run (docs/baking.md):

- ``posable bake ASSET MOTION --take T``: every chunk that is missing or stale (``--chunk N`` frames each,
  aligned on the take's first frame), then the stitch; finished chunks are skipped.
- ``--frames A-B``: the chunk ``A-B`` and nothing else (one farm task). ``--chunk N`` with it cuts ``A-B`` into
  chunks of ``N``.
- ``--stitch``: no baking; assembles the chunks that exist and are current, or exits with status 2 naming the
  frame ranges that are still missing.

Chunks run on an executor (:mod:`pipeline.executor`): in this process, or on a Dask cluster (``--scheduler local``
or ``tcp://host:port``), where each worker process loads the body once (:data:`_BAKERS`) and bakes whole chunks.
A worker lost mid-chunk leaves at most a temporary file (writes are atomic); Dask reruns the chunk elsewhere.

Skipping: every chunk carries a provenance stamp (``customLayerData["posable"]``): the identities of the asset
layers it was baked from (skeleton, cage, examples, the composed interface and payload), the digests of the
motion file and of the retarget map, the body's settings and its own frame range. A chunk whose stamp matches is
not baked again; a chunk of the same range whose inputs changed is rebaked; ``--stitch`` treats it as missing.

Locking: the asset's own lock (``.posable.lock``), shared, for the whole bake: bakes run side by side, but no stage
(a ``posable compose``) rewrites the asset they read, or removes their temporary files, until they end (either
side is refused with exit status 3 naming the other, or waits with ``--wait``). Then ``anim/<take>/.bake.lock``
(``flock``). A full bake or a stitch holds it exclusively; a ``--frames``
task holds it shared plus its own chunk's lock, so farm tasks of one take run side by side while a second full
bake (or a stitch during farm tasks) is refused with :class:`~pipeline.errors.BusyError` (exit status 3), or
waits with ``wait=True``. Stale temporary files and chunk locks are removed under the exclusive lock.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import shutil
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.asset import (
    AssetLayout,
    Provenance,
    asset_lock,
    file_digest,
    layer_identity,
    layer_is_current,
    lock_holders,
    open_asset,
    read_layer_stamp,
    remove_stale_temporaries,
    save_stage_atomically,
)
from pipeline.errors import BusyError, InputError
from pipeline.executor import Executor, failures, make_executor

NAME = "bake"
DEFAULT_CHUNK = 25
"""Frames per chunk when ``--chunk`` is not given."""
CHUNK_THREADS = 1
"""BLAS/OpenMP threads while a chunk is evaluated. A frame is many small matrix products, which threads only slow
down; parallelism is across chunks, one worker process each."""
EVALUATE_BATCH = 4
"""Frames per ``PosableBody.evaluate_many`` call in a chunk: ~10 MB of float64 points at level 5, within the
batch sizes that cost no more a frame than single frames (docs/results.md)."""
LOCK_NAME = ".bake.lock"
_TEMP_MARK = ".tmp-"
"""The marker :func:`pipeline.asset.atomic_path` puts in temporary names (so stale ones are found)."""


# --------------------------------------------------------------------------------------------
# frame ranges


def parse_frames(text: str) -> tuple[int, int]:
    """``"A-B"`` (or ``"A"``) as ``(A, B)``, frame numbers ``A <= B``; InputError otherwise."""
    m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", str(text))
    if not m:
        raise InputError("--frames", f"expected FIRST-LAST frame numbers, e.g. 1001-1100, got {text!r}")
    a = int(m.group(1))
    b = int(m.group(2)) if m.group(2) is not None else a
    if b < a:
        raise InputError("--frames", f"the last frame {b} is before the first {a}")
    return a, b


def chunk_ranges(first: int, last: int, size: int, origin: int | None = None) -> list[tuple[int, int]]:
    """Frames ``first..last`` cut into chunks of ``size``, aligned on ``origin`` (``first`` when None)."""
    if size < 1:
        raise InputError("--chunk", f"expected at least 1 frame per chunk, got {size}")
    origin = first if origin is None else origin
    out = []
    a = first
    while a <= last:
        b = min(last, origin + ((a - origin) // size + 1) * size - 1)
        out.append((a, b))
        a = b + 1
    return out


def format_ranges(ranges: Sequence[tuple[int, int]]) -> str:
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in ranges)


def chunk_name(take: str, first: int, last: int) -> str:
    return f"{take}.{first}-{last}.usdc"


def find_chunks(folder: Path, take: str) -> list[tuple[int, int, Path]]:
    """The chunk files of ``take`` in ``folder``, as ``(first, last, path)`` in frame order."""
    pattern = re.compile(rf"^{re.escape(take)}\.(\d+)-(\d+)\.usdc$")
    out = []
    if folder.is_dir():
        for path in folder.iterdir():
            m = pattern.match(path.name)
            if m and path.is_file():
                out.append((int(m.group(1)), int(m.group(2)), path))
    return sorted(out, key=lambda c: (c[0], -c[1]))


def cover(chunks: Sequence[tuple[int, int, Path]], first: int, last: int
          ) -> tuple[list[tuple[int, int, Path]], list[tuple[int, int]]]:
    """Chunks that tile ``first..last`` back to back (at each frame, the longest chunk starting there), and the
    frame ranges no chosen chunk covers."""
    chosen: list[tuple[int, int, Path]] = []
    missing: list[tuple[int, int]] = []
    cursor = first
    while cursor <= last:
        starting = [c for c in chunks if c[0] == cursor]
        if starting:
            c = max(starting, key=lambda c: c[1])
            chosen.append(c)
            cursor = c[1] + 1
            continue
        later = [c[0] for c in chunks if cursor < c[0] <= last]
        gap_end = min(later) - 1 if later else last
        missing.append((cursor, gap_end))
        cursor = gap_end + 1
    return chosen, missing


# --------------------------------------------------------------------------------------------
# locks


@contextlib.contextmanager
def _flock(path: Path, exclusive: bool, wait: bool, busy: str) -> Iterator[Any]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as handle:
        mode = fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH
        try:
            fcntl.flock(handle, mode | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            raise BusyError(f"{busy} ({lock_holders(handle)}); wait for it (--wait) or stop it") from None
        if exclusive:
            handle.seek(0)
            handle.truncate()
            handle.write(f"pid {os.getpid()}")
            handle.flush()
        try:
            yield handle
        finally:
            if exclusive:
                handle.seek(0)
                handle.truncate()
            fcntl.flock(handle, fcntl.LOCK_UN)


def _clean(folder: Path) -> None:
    """Remove what killed bakes left in ``folder``: temporary files and stitch folders, chunk locks. Only call
    it with the take's lock held exclusively."""
    remove_stale_temporaries(folder)
    for p in folder.glob(f".stitch{_TEMP_MARK}*"):
        shutil.rmtree(p, ignore_errors=True)
    for p in folder.glob(".*.chunk.lock"):
        p.unlink(missing_ok=True)


@contextlib.contextmanager
def take_lock(folder: Path, take: str, exclusive: bool = True, wait: bool = False) -> Iterator[None]:
    """Hold ``anim/<take>/.bake.lock``: exclusively for a full bake or a stitch, shared for a farm task."""
    busy = (f"{folder}: another bake of take '{take}' holds its lock" if exclusive else
            f"{folder}: a full bake or stitch of take '{take}' holds its lock")
    with _flock(folder / LOCK_NAME, exclusive, wait, busy):
        if exclusive:
            _clean(folder)
        yield


@contextlib.contextmanager
def chunk_lock(folder: Path, take: str, first: int, last: int, wait: bool = False) -> Iterator[None]:
    """A farm task's lock on its own chunk (with the take's lock held shared): one task per chunk at a time."""
    name = chunk_name(take, first, last)
    with _flock(folder / f".{name}.chunk.lock", True, wait,
                f"{folder / name}: another task is baking this chunk"):
        stem = name[: -len(".usdc")]
        for p in folder.glob(f".{stem}{_TEMP_MARK}*"):  # this chunk's own leftovers only
            p.unlink(missing_ok=True)
        yield


# --------------------------------------------------------------------------------------------
# the work of one chunk (runs on executor workers)


@dataclass(frozen=True, eq=False)
class ChunkTask:
    """One chunk to bake: where, which frames, their poses (``base (F, 3)``, ``rotations (F, J, 4)``,
    ``angles (F, J)``) and how (the body's settings, the Skeleton's joints, the chunk's provenance)."""

    asset: str
    take: str
    first: int
    last: int
    base: NDArray[np.float64]
    rotations: NDArray[np.float64]
    angles: NDArray[np.float64]
    frame_rate: float
    method: str
    k: int
    level: int
    joint_paths: tuple[str, ...]
    normals: bool
    body_key: str
    provenance: Provenance
    surface_points: int = 0

    @property
    def frames(self) -> int:
        return self.last - self.first + 1

    @property
    def path(self) -> Path:
        return AssetLayout(Path(self.asset)).anim_dir(self.take) / chunk_name(self.take, self.first, self.last)


@dataclass(frozen=True)
class ChunkResult:
    """What became of a chunk: ``status`` ``baked`` or ``skipped`` (already current)."""

    first: int
    last: int
    path: str
    status: str
    bytes: int
    seconds: float = 0.0
    pid: int = 0

    @property
    def frames(self) -> int:
        return self.last - self.first + 1


class _Baker:
    """A body and what every frame reuses: the render surface's quads (for the normals) and the skeleton's
    parents."""

    def __init__(self, task: ChunkTask) -> None:
        from pipeline.body.model import PosableBody

        self.body = PosableBody.load(task.asset, method=task.method, k=task.k, level=task.level)
        self.faces = np.ascontiguousarray(self.body.faces(task.level), dtype=np.int64)
        if self.faces.ndim != 2 or self.faces.shape[1] != 4:
            raise ValueError(f"the render surface's faces: expected quads, got shape {self.faces.shape}")
        self.parents = np.asarray(self.body.data.parents, dtype=np.int64)


_BAKERS: dict[tuple[str, str, str, int, int], _Baker] = {}
"""Per process (so per Dask worker): the body of the asset being baked, loaded once and reused by every chunk."""


def _baker(task: ChunkTask) -> _Baker:
    key = (task.asset, task.body_key, task.method, task.k, task.level)
    if key not in _BAKERS:
        _BAKERS.clear()  # one asset at a time: a worker does not hoard bodies
        _BAKERS[key] = _Baker(task)
    return _BAKERS[key]


def local_transforms(world: NDArray[np.float64], parents: NDArray[np.int64]) -> NDArray[np.float64]:
    """Parent-relative transforms ``(F, J, 4, 4)`` from world frames ``(F, J, 4, 4)`` (column vectors)."""
    out = world.copy()
    for j, p in enumerate(parents):
        if p >= 0:
            out[:, j] = np.linalg.solve(world[:, p], world[:, j])
    return out


def evaluate_chunk(task: ChunkTask) -> dict[str, Any]:
    """The chunk's arrays: ``points``/``normals`` (:class:`~pipeline.usd.clips.Vec3fFrames`, float32, the normals
    None without ``task.normals``), ``extents (F, 2, 3)`` float32 (each frame's minimum and maximum point),
    ``rotations (F, J, 4)`` float32 ``(x, y, z, w)`` and ``translations (F, J, 3)`` float32, joint-local.

    The points are ``PosableBody.evaluate_many`` of the chunk's poses, :data:`EVALUATE_BATCH` frames a call (a
    frame's points do not depend on the poses evaluated with it: each pose is evaluated on its own, batching only
    shares the reading of the surface's operators), rounded to float32 straight into the Vt arrays the layer
    stores; the normals are the area-weighted vertex normals of the float64 points
    (:func:`pipeline.core.meshkernels.bake_frame`, the same pass)."""
    from pipeline.core.kinematics import Poses
    from pipeline.core.meshkernels import bake_frame
    from pipeline.core.rotations import matrix_to_quat
    from pipeline.usd.clips import Vec3fFrames

    baker = _baker(task)
    body = baker.body
    n_points = body.sample_count(task.level)
    if task.surface_points and n_points != task.surface_points:
        raise InputError(Path(task.asset) / "payload.usdc", f"the render surface has {task.surface_points} points "
                                                            f"but the body gives {n_points}: rerun 'posable compose'")
    points = Vec3fFrames(task.frames, n_points)
    normals = Vec3fFrames(task.frames, n_points) if task.normals else None
    no_normals = np.zeros((0, 3), dtype=np.float32)
    extents = np.empty((task.frames, 2, 3), dtype=np.float32)
    scratch = np.empty((n_points, 3), dtype=np.float64)
    for a in range(0, task.frames, EVALUATE_BATCH):
        b = min(task.frames, a + EVALUATE_BATCH)
        x = body.evaluate_many(Poses(task.base[a:b], task.rotations[a:b], task.angles[a:b]), task.level)
        x = np.ascontiguousarray(x, dtype=np.float64)
        for i in range(a, b):
            bake_frame(x[i - a], baker.faces, points.views[i], no_normals if normals is None else normals.views[i],
                       extents[i], scratch)
    poses = Poses(task.base, task.rotations, task.angles)
    local = local_transforms(body.frames(poses), baker.parents)
    q = matrix_to_quat(local[..., :3, :3])  # (w, x, y, z), w >= 0
    return {"points": points, "normals": normals, "extents": extents,
            "rotations": np.ascontiguousarray(q[..., [1, 2, 3, 0]], dtype=np.float32),
            "translations": np.ascontiguousarray(local[..., :3, 3], dtype=np.float32)}


def bake_chunk(task: ChunkTask) -> ChunkResult:
    """Bake one chunk into its layer, atomically, unless the layer is already current. Module-level, so it runs
    on any executor (a Dask worker imports it by name); the body is loaded once per process."""
    from pipeline.usd.clips import chunk_layer

    path = task.path
    if layer_is_current(path, task.provenance):
        return ChunkResult(task.first, task.last, str(path), "skipped", path.stat().st_size, 0.0, os.getpid())
    from threadpoolctl import threadpool_limits

    started = time.perf_counter()
    with threadpool_limits(limits=CHUNK_THREADS):
        arrays = evaluate_chunk(task)
    e = arrays["extents"]
    info = {"take": task.take, "first": task.first, "last": task.last, "points": len(arrays["points"].views[0]),
            "extent": np.concatenate([e[:, 0].min(axis=0), e[:, 1].max(axis=0)]).astype(np.float64)}
    layer = chunk_layer(range(task.first, task.last + 1), arrays["points"], arrays["normals"], task.joint_paths,
                        arrays["rotations"], arrays["translations"], task.frame_rate, info, extents=e)
    del arrays  # the layer holds the Vt arrays now: nothing may write their storage
    save_stage_atomically(layer, path, task.provenance)
    return ChunkResult(task.first, task.last, str(path), "baked", path.stat().st_size,
                       time.perf_counter() - started, os.getpid())


# --------------------------------------------------------------------------------------------
# planning


@dataclass(frozen=True)
class BakeOptions:
    """``take``: the take's name (``anim/<take>/``); ``frames``: one farm task's range (None: the whole take);
    ``chunk``: frames per chunk (default :data:`DEFAULT_CHUNK`; with ``frames``, the whole range is one chunk
    unless given); ``stitch_only``: assemble existing chunks, bake nothing; ``wait``: wait for the take's lock
    instead of failing; ``retarget``: the retarget map of a BVH take (default the project's mocap map);
    ``normals``: also bake the render mesh's normals."""

    take: str
    frames: tuple[int, int] | None = None
    chunk: int | None = None
    stitch_only: bool = False
    wait: bool = False
    retarget: Path | None = None
    normals: bool = True


@dataclass(frozen=True, eq=False)
class BakePlan:
    """What a bake will do: the take's frames and rate, the chunks to bake (``tasks``), the range to stitch
    (None: no stitch), and the provenance every chunk of this take is checked against."""

    layout: AssetLayout
    take: str
    folder: Path
    take_first: int
    take_last: int
    frame_rate: float
    tasks: list[ChunkTask]
    stitch: tuple[int, int] | None
    inputs: dict[str, str]
    config: dict[str, Any]
    motion_kind: str

    def provenance(self, first: int, last: int) -> Provenance:
        return chunk_provenance(self.config, self.inputs, first, last)


def chunk_provenance(config: dict[str, Any], inputs: dict[str, str], first: int, last: int) -> Provenance:
    return Provenance(f"{NAME}:chunk", dict(config) | {"first": int(first), "last": int(last)}, inputs)


def asset_settings(layout: AssetLayout) -> dict[str, Any]:
    """The composed asset's body settings (``method``, ``k``, ``level``) and surface point count, from the
    payload; InputError when the asset is not composed."""
    from pxr import Sdf

    for path in (layout.asset_layer, layout.root / "payload.usdc"):
        if not path.is_file():
            raise InputError(path, "missing: run 'posable compose' first (the bake plays the composed asset)")
    payload = Sdf.Layer.OpenAsAnonymous(str(layout.root / "payload.usdc"))
    body = payload.GetPrimAtPath("/Body") if payload else None
    report = dict(dict(body.customData).get("posable", {}).get("compose", {})) if body else {}
    surface = payload.GetAttributeAtPath("/Body/Rig/surface.faceVertexIndices") if payload else None
    if not report or surface is None:
        raise InputError(layout.root / "payload.usdc", "no compose report or render surface: rerun 'posable compose'")
    indices = np.asarray(surface.default, dtype=np.int64)
    return {"method": str(report["method"]), "k": int(report["k"]), "level": int(report["level"]),
            "points": int(indices.max()) + 1}


def asset_inputs(layout: AssetLayout) -> dict[str, str]:
    """The identities of the asset layers a chunk is baked from, as its provenance records them (``inputs``)."""
    return {"rig/skeleton.usda": layer_identity(layout.skeleton_layer),
            "template/cage.usda": layer_identity(layout.cage_layer),
            "examples.usda": layer_identity(layout.examples_layer),
            "asset.usda": layer_identity(layout.asset_layer),
            "payload.usdc": layer_identity(layout.root / "payload.usdc")}


def _motion_frames(path: Path, take: str) -> Any:
    """A take's frame numbers and rate (and kind) without its poses, read as :func:`load_motion` reads them."""
    from types import SimpleNamespace

    from pipeline.motion.takes import MOTION_SUFFIXES

    suffix = path.suffix.lower()
    if suffix == ".bvh":
        from pipeline.formats.bvh import read_bvh

        bvh = read_bvh(path)
        frames, rate = np.arange(1, 1 + bvh.frame_count, dtype=np.int64), bvh.frame_rate
    elif suffix in (".trc", ".c3d"):
        from pipeline.formats.c3d import read_c3d
        from pipeline.formats.trc import read_trc

        traj = read_trc(path) if suffix == ".trc" else read_c3d(path)
        frames, rate = np.asarray(traj.frames, dtype=np.int64), traj.frame_rate
    else:
        raise InputError(path, f"unknown motion format '{path.suffix}' (expected {', '.join(MOTION_SUFFIXES)})")
    return SimpleNamespace(take=take, kind=suffix[1:], frame_rate=float(rate), frames=frames, poses=None)


def make_plan(asset: str | os.PathLike[str], motion_path: str | os.PathLike[str], options: BakeOptions) -> BakePlan:
    """Read the asset and the take and decide the chunks (module docstring); nothing is written."""
    from pipeline.motion.retarget import MOCAP_RETARGET
    from pipeline.motion.takes import load_motion, load_rig
    from pipeline.usd.cage import read_cage

    take = options.take
    layout, _ = open_asset(asset)
    folder = layout.anim_dir(take)  # refuses a take name that is not a name (pipeline.asset.checked_name)
    settings = asset_settings(layout)
    motion_path = Path(motion_path)
    if not motion_path.is_file():
        raise InputError(motion_path, "missing: name a .bvh, .trc or .c3d take")
    retarget = Path(options.retarget) if options.retarget else Path(MOCAP_RETARGET)
    rig = load_rig(layout.skeleton_layer)
    is_bvh = motion_path.suffix.lower() == ".bvh"
    # A stitch needs the take's frames and rate only: no retarget, no IK (which a long marker take would pay).
    motion = _motion_frames(motion_path, take) if options.stitch_only else \
        load_motion(motion_path, rig, retarget if is_bvh else None, take=take)
    cage = read_cage(layout.cage_layer)
    joint_names = tuple(p.rsplit("/", 1)[-1] for p in cage.joint_paths)
    if joint_names != tuple(rig.names):
        raise InputError(layout.cage_layer, "the cage's joints are not the solved skeleton's; rerun the template stage")
    frames = np.asarray(motion.frames, dtype=np.int64)
    if len(frames) == 0 or np.any(np.diff(frames) != 1):
        raise InputError(motion_path, "the take's frames must be numbered consecutively")
    take_first, take_last = int(frames[0]), int(frames[-1])

    inputs = asset_inputs(layout) | {"motion": file_digest(motion_path)}
    if is_bvh:
        inputs["retarget"] = file_digest(retarget)
    config = {"take": take, "motion_kind": motion.kind, "frame_rate": float(motion.frame_rate),
              "method": settings["method"], "k": settings["k"], "level": settings["level"],
              "normals": bool(options.normals)}
    body_key = Provenance("body", {k: settings[k] for k in ("method", "k", "level")},
                          {k: inputs[k] for k in ("rig/skeleton.usda", "template/cage.usda", "examples.usda")}
                          ).digest()

    if options.frames is not None:
        a, b = options.frames
        if a < take_first or b > take_last:
            raise InputError("--frames", f"{a}-{b} is outside the take's frames {take_first}-{take_last} "
                                         f"({motion_path})")
        ranges = chunk_ranges(a, b, options.chunk) if options.chunk else [(a, b)]
    else:
        ranges = chunk_ranges(take_first, take_last, options.chunk or DEFAULT_CHUNK)
    stitch: tuple[int, int] | None = None
    if options.stitch_only:
        stitch, ranges = (options.frames or (take_first, take_last)), []
    elif options.frames is None:
        stitch = (take_first, take_last)

    tasks = []
    for a, b in ranges:
        i, j = a - take_first, b - take_first + 1
        tasks.append(ChunkTask(str(layout.root), take, a, b, motion.poses.base_translation[i:j].copy(),
                               motion.poses.rotations[i:j].copy(), motion.poses.angles[i:j].copy(),
                               float(motion.frame_rate), settings["method"], settings["k"], settings["level"],
                               tuple(cage.joint_paths), bool(options.normals), body_key,
                               chunk_provenance(config, inputs, a, b), settings["points"]))
    return BakePlan(layout, take, folder, take_first, take_last, float(motion.frame_rate), tasks, stitch, inputs,
                    config, motion.kind)


# --------------------------------------------------------------------------------------------
# stitching


@dataclass(frozen=True)
class StitchResult:
    """The stitched take: its layers, the chunks used, the frames, and whether it was already current."""

    take_layer: Path
    shot: Path
    chunks: tuple[Path, ...]
    first: int
    last: int
    status: str


def stitch_take(plan: BakePlan) -> StitchResult:
    """Assemble the current chunks of ``plan.stitch`` into ``<take>.usda`` and ``shot.usda`` (with the take's lock
    held). InputError naming the frame ranges still missing (and chunks that are stale) when they do not cover it.
    """
    from pipeline.usd.clips import read_chunk_info, shot_layer, stitch

    assert plan.stitch is not None
    first, last = plan.stitch
    current, stale = [], []
    for a, b, path in find_chunks(plan.folder, plan.take):
        stamp = read_layer_stamp(path)
        if stamp is not None and stamp.get("digest") == plan.provenance(a, b).digest():
            current.append((a, b, path))
        else:
            stale.append((a, b, path))
    chosen, missing = cover(current, first, last)
    if missing:
        hint = f"; stale (inputs changed): {', '.join(p.name for _, _, p in stale)}" if stale else ""
        tasks = " ".join(f"--frames {a}-{b}" for a, b in missing[:3])
        raise InputError(plan.folder, f"cannot stitch take '{plan.take}' frames {first}-{last}: missing frames "
                                      f"{format_ranges(missing)}{hint} (bake them: posable bake ... {tasks})")
    take_path = plan.folder / f"{plan.take}.usda"
    shot_path = plan.folder / "shot.usda"
    stamp_inputs = {p.name: read_layer_stamp(p)["digest"] for _, _, p in chosen}
    prov = Provenance(f"{NAME}:stitch", {"take": plan.take, "first": first, "last": last,
                                          "frame_rate": plan.frame_rate}, stamp_inputs)
    paths = tuple(p for _, _, p in chosen)
    topology = plan.folder / f"{plan.take}.topology.usda"
    manifest = plan.folder / f"{plan.take}.manifest.usda"
    if layer_is_current(take_path, prov) and layer_is_current(shot_path, prov) and topology.is_file() \
            and manifest.is_file():
        return StitchResult(take_path, shot_path, paths, first, last, "skipped")
    stitch(take_path, list(paths), first, last, plan.frame_rate, prov.as_dict(), _TEMP_MARK)
    extents = [read_chunk_info(p) for p in paths]
    extent = None
    if all(e and "extent" in e for e in extents):
        boxes = np.array([np.asarray(e["extent"], dtype=np.float64).reshape(2, 3) for e in extents])
        extent = np.array([boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)])
    save_stage_atomically(shot_layer(plan.take, first, last, plan.frame_rate, extent), shot_path, prov)
    return StitchResult(take_path, shot_path, paths, first, last, "ran")


# --------------------------------------------------------------------------------------------
# the whole bake


@dataclass
class BakeReport:
    """What a bake did: per chunk (:class:`ChunkResult`), the stitch (None for a farm task), wall seconds."""

    take: str
    folder: Path
    chunks: list[ChunkResult] = field(default_factory=list)
    stitched: StitchResult | None = None
    seconds: float = 0.0
    scheduler: str = "none"

    @property
    def frames_baked(self) -> int:
        return sum(c.frames for c in self.chunks if c.status == "baked")

    @property
    def bytes_baked(self) -> int:
        return sum(c.bytes for c in self.chunks if c.status == "baked")

    @property
    def frames_per_second(self) -> float:
        return self.frames_baked / self.seconds if self.seconds > 0 and self.frames_baked else 0.0


def run_tasks(plan: BakePlan, executor: Executor) -> list[ChunkResult]:
    """Bake ``plan.tasks`` that are not current on ``executor``; returns a result per task, in order."""
    results: dict[int, ChunkResult] = {}
    todo = []
    for i, task in enumerate(plan.tasks):
        if layer_is_current(task.path, task.provenance):  # checked here too, so finished chunks ship nowhere
            results[i] = ChunkResult(task.first, task.last, str(task.path), "skipped", task.path.stat().st_size)
        else:
            todo.append(i)
    if todo:
        items = [plan.tasks[i] for i in todo]
        outcomes = executor.map(bake_chunk, items, label=f"bake {plan.take} (frames)",
                                weights=[t.frames for t in items])
        bad = failures(outcomes)
        if bad:
            raise bad[0]
        for i, outcome in zip(todo, outcomes, strict=True):
            results[i] = outcome.value
    return [results[i] for i in range(len(plan.tasks))]


def bake(asset: str | os.PathLike[str], motion: str | os.PathLike[str], options: BakeOptions,
         executor: Executor | None = None) -> BakeReport:
    """Plan, bake and stitch a take (module docstring); ``executor``: where chunks run (this process when None)."""
    started = time.perf_counter()
    layout, _ = open_asset(asset)
    # Shared: bakes of other takes (and farm tasks) run beside this one, but no stage rewrites the composed asset
    # while it is read here and in the workers, nor cleans up this bake's temporary files (asset_lock).
    with asset_lock(layout, wait=options.wait, shared=True):
        plan = make_plan(layout.root, motion, options)
        executor = executor or make_executor(1)
        report = BakeReport(plan.take, plan.folder, scheduler=type(executor).__name__)
        farm_task = options.frames is not None and not options.stitch_only
        if farm_task:
            with take_lock(plan.folder, plan.take, exclusive=False, wait=options.wait), \
                    contextlib.ExitStack() as stack:
                for t in plan.tasks:
                    stack.enter_context(chunk_lock(plan.folder, plan.take, t.first, t.last, wait=options.wait))
                report.chunks = run_tasks(plan, executor)
        else:
            with take_lock(plan.folder, plan.take, exclusive=True, wait=options.wait):
                report.chunks = run_tasks(plan, executor)
                remove_stale_temporaries(plan.folder)  # what a worker lost mid-chunk left behind
                report.stitched = stitch_take(plan)
    report.seconds = time.perf_counter() - started
    return report
