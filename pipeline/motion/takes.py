"""Motion in: a take (BVH, TRC or C3D) as poses of the solved skeleton, frame by frame, for the bake stage.

Two routes, both ending in :class:`pipeline.core.kinematics.Poses` of the solved rig (one per
frame) with the take's frame rate and frame numbers, which the bake stage evaluates (docs/design.md, "Stages
and the asset folder"):

- **BVH** (another skeleton's joint angles) goes through a retarget map
  (:mod:`pipeline.motion.retarget`), as the paper drove its model with another person's motion capture;
- **TRC / C3D** (marker trajectories) are solved by inverse kinematics with the rig's kinematics
  and local marker positions held fixed (:func:`pipeline.core.posesolve.solve_pose`, eq. 3 over
  one frame), frame by frame, each frame starting from the previous frame's solution (the first
  from the solver's joint-by-joint rigid fit). Markers the rig does not know are ignored; a joint
  with no marker seen on or below it in a frame keeps the previous frame's rotation.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from pipeline.core.kinematics import Poses
from pipeline.errors import InputError
from pipeline.motion.retarget import RetargetMap, TargetSkeleton, load_retarget
from pipeline.motion.retarget import retarget as retarget_poses

if TYPE_CHECKING:
    from pipeline.core.posesolve import LocalMarkers
    from pipeline.formats.trc import MarkerTrajectories
    from pipeline.specs.skeleton import SkeletonSpec

Array = NDArray[np.float64]
MOTION_SUFFIXES = (".bvh", ".trc", ".c3d")


@dataclass(frozen=True)
class Rig(TargetSkeleton):
    """The solved rig as motion needs it: the :class:`~pipeline.motion.retarget.TargetSkeleton` fields (names,
    parents, kinds, solved kinematics, the reference scan's base translation) plus the skeleton
    template ``spec`` (kinds, locks) and the solved ``local_markers``."""

    spec: SkeletonSpec
    local_markers: LocalMarkers


def load_rig(skeleton_layer: str | os.PathLike[str]) -> Rig:
    """The solved rig of an asset (``rig/skeleton.usda``, :func:`pipeline.usd.skeleton.read_skeleton`)."""
    from pipeline.specs.skeleton import SKELETON_TEMPLATE, load_skeleton
    from pipeline.usd.skeleton import read_skeleton

    path = Path(skeleton_layer)
    if not path.is_file():
        raise InputError(path, "missing: run the solve stage first")
    solved = read_skeleton(path)
    spec = load_skeleton(SKELETON_TEMPLATE, solved.marker_map)
    names = solved.joint_names
    if names != spec.names:
        raise InputError(path, f"the rig's joints ({', '.join(names)}) are not the skeleton template's "
                               f"({', '.join(spec.names)})")
    parents = np.array([-1 if j.parent is None else names.index(j.parent) for j in spec.joints], dtype=np.int64)
    return Rig(names, parents, tuple(j.kind for j in spec.joints), solved.kinematics, solved.bind[0][:3, 3].copy(),
               spec, solved.markers)


@dataclass(frozen=True)
class MarkerFit:
    """:func:`solve_markers`' answer: ``poses`` (one per frame), ``residual (F,)`` RMS metres over the
    rig's markers seen in each frame (NaN where none), ``seen (F,)`` how many, ``locked`` (frame,
    joint) pairs that kept the previous frame's rotation, ``iterations`` over all frames."""

    poses: Poses
    residual: Array
    seen: NDArray[np.int64]
    locked: tuple[tuple[int, str], ...]
    iterations: int


def solve_markers(labels: tuple[str, ...] | list[str], positions: Array, rig: Rig, dataset: str | None = None,
                  max_iterations: int = 50, where: str = "markers") -> MarkerFit:
    """Poses of ``rig`` for marker frames ``positions (F, M, 3)`` metres labelled ``labels (M)`` (NaN: not seen).

    Frame by frame with :func:`pipeline.core.posesolve.solve_pose` (kinematics and local markers
    fixed), each frame warm-started from the previous frame's solution. ``dataset``: apply that
    data set's locks (None: none; a joint with no marker seen on or below it keeps the previous frame's rotation).
    """
    from pipeline.core.posesolve import frames_in_order, solve_pose

    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 3 or positions.shape[1:] != (len(labels), 3):
        raise InputError(where, f"expected marker frames (F, {len(labels)}, 3), got {positions.shape}")
    if not set(labels) & set(rig.local_markers.labels):
        raise InputError(where, f"none of its {len(labels)} markers is a marker of the rig "
                                f"({', '.join(rig.local_markers.labels[:5])}, ...)")
    observed = frames_in_order(labels, positions, rig.local_markers.labels)
    f_count = positions.shape[0]
    seen = np.all(np.isfinite(observed), axis=-1)
    j_count = len(rig.names)
    base = np.zeros((f_count, 3))
    rotations = np.zeros((f_count, j_count, 4))
    angles = np.zeros((f_count, j_count))
    residual = np.full(f_count, np.nan)
    locked: list[tuple[int, str]] = []
    iterations = 0
    previous: Poses | None = None
    for f in range(f_count):
        fit = solve_pose(rig.spec, rig.kinematics, rig.local_markers, observed[f], dataset, initial=previous,
                         max_iterations=max_iterations)
        base[f], rotations[f], angles[f] = fit.poses.base_translation[0], fit.poses.rotations[0], fit.poses.angles[0]
        residual[f] = fit.residual[0] if seen[f].any() else np.nan
        locked += [(f, joint) for _, joint in fit.locked]
        iterations += fit.iterations
        previous = fit.poses
    return MarkerFit(Poses(base, rotations, angles), residual, seen.sum(axis=1), tuple(locked), iterations)


@dataclass(frozen=True, eq=False)
class Motion:
    """A take as poses of the solved rig: ``poses`` (one per frame, :class:`~pipeline.core.kinematics.Poses`
    in the rig's joint order), ``frames (F,)`` int64 frame numbers, ``frame_rate`` Hz, ``take`` its
    name (the file's stem), ``source`` the file, ``kind`` ``"bvh"``, ``"trc"`` or ``"c3d"``.
    ``residual (F,)``: for marker files, the IK's RMS marker distance per frame (metres); None for BVH."""

    take: str
    source: str
    kind: str
    frame_rate: float
    frames: NDArray[np.int64]
    poses: Poses
    residual: Array | None = None

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def times(self) -> Array:
        """Seconds from the first frame."""
        return (self.frames - self.frames[0]) / self.frame_rate


def motion_from_markers(traj: MarkerTrajectories, rig: Rig, dataset: str | None = None,
                        take: str | None = None, kind: str = "trc") -> Motion:
    """A :class:`Motion` from marker trajectories (:func:`solve_markers`)."""
    source = traj.source or "markers"
    fit = solve_markers(traj.labels, traj.positions, rig, dataset, where=source)
    return Motion(take or Path(source).stem, source, kind, float(traj.frame_rate), traj.frames.copy(), fit.poses,
                  fit.residual)


def load_motion(path: str | os.PathLike[str], rig: Rig, retarget: RetargetMap | str | os.PathLike[str] | None = None,
                *, take: str | None = None, dataset: str | None = None, first_frame: int = 1) -> Motion:
    """Read a take and turn it into poses of ``rig``, dispatching on the file's suffix.

    ``.bvh`` needs ``retarget`` (a :class:`~pipeline.motion.retarget.RetargetMap` or its file); its
    frames are numbered from ``first_frame``. ``.trc`` and ``.c3d`` are solved by IK
    (:func:`solve_markers`, ``dataset`` its locks) and keep the file's frame numbers. Raises
    :class:`~pipeline.errors.InputError` for an unknown suffix, a missing map, or any problem of
    the file or the map (naming the file and line).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    name = take or path.stem
    if suffix == ".bvh":
        from pipeline.formats.bvh import read_bvh

        if retarget is None:
            raise InputError(path, "a BVH take needs a retarget map (e.g. assets_templates/upper_body/"
                                   "retarget_mocap.toml)")
        mapping = retarget if isinstance(retarget, RetargetMap) else load_retarget(retarget)
        bvh = read_bvh(path)
        poses = retarget_poses(bvh, mapping, rig)
        frames = np.arange(first_frame, first_frame + bvh.frame_count, dtype=np.int64)
        return Motion(name, str(path), "bvh", bvh.frame_rate, frames, poses)
    if suffix == ".trc":
        from pipeline.formats.trc import read_trc

        return motion_from_markers(read_trc(path), rig, dataset, name, "trc")
    if suffix == ".c3d":
        from pipeline.formats.c3d import read_c3d

        return motion_from_markers(read_c3d(path), rig, dataset, name, "c3d")
    raise InputError(path, f"unknown motion format '{path.suffix}' (expected {', '.join(MOTION_SUFFIXES)})")
