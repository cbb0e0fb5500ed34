"""Retargeting: another skeleton's joint angles (a BVH take) as poses of the solved skeleton.

As the paper drove its model with another person's motion capture, a *retarget map*
(``assets_templates/upper_body/retarget_<source>.toml``, format in docs/file-formats.md) says
which source joint drives which joints of the solved skeleton and how the two skeletons' rest
poses differ. Everything here is numpy; the file reading is :func:`load_retarget`.

Conventions. The solved skeleton's neutral pose (the reference scan) has every joint frame
world-aligned (posable's world: Y up, the subject facing +Z, +X the subject's left). A BVH's
joint frames are parallel to its own world in its rest pose. Per source joint ``s`` the map
gives ``rest`` ``R_s``: the world rotation of ``s`` (in the source's world axes) when the source
skeleton stands in the target's neutral pose (identity when the source's rest pose is that pose;
a 45-degree A-pose arm has 45 degrees about +Z); the map's ``world`` ``C`` turns source world axes
into posable's. With ``G_s`` the world rotation of ``s`` in a frame and ``p`` the nearest mapped
source ancestor of ``s`` (``G_p = I``, ``R_p = I`` when there is none), the rotation the target
chain of ``s`` must make relative to its parent is

    T = C R_p (G_p^-1 G_s) R_s^-1 C^-1

which is the source's joint-angle change measured from the neutral pose, carried into the
target's frames (at the neutral pose ``T = I``; no world error accumulates down the chain). A
chain is one ball joint (``T`` itself; the base is one), or one or more single-axis joints
(``l_elbow`` then ``l_forearm``): each takes, by swing-twist, the twist about its solved axis of
what the others leave of ``T``, sweeping until the angles settle (:func:`chain_angles`: the
nearest rotation the chain can make; exact when ``T`` is one it can make). The base translation
is the reference scan's plus ``scale C (P_root - neutral_position)``, ``P_root`` the world
position of the map's root joint.

:func:`to_source` is the inverse (target poses to BVH channels), exact for every pose the chains
can make: what the virtual session uses to write its take as BVH.
"""

from __future__ import annotations

import itertools
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.core.kinematics import Kinematics, Poses
from pipeline.core.rotations import matrix_to_quat, quat_from_axis_angle, quat_to_matrix
from pipeline.errors import InputError
from pipeline.formats.bvh import POSITION_CHANNELS, ROTATION_CHANNELS, Bvh, BvhJoint, euler_angles
from pipeline.specs.templates import UPPER_BODY_DIR, read_toml

Array = NDArray[np.float64]
RETARGET_FORMAT = 1
MOCAP_RETARGET = UPPER_BODY_DIR / "retarget_mocap.toml"
"""The map for the generic mocap hierarchy (Hips, Spine, Spine1, LeftShoulder, LeftArm, ...) the virtual
session's take uses."""
_TOP_KEYS = {"format", "source", "description", "translation_scale", "world", "root", "joints"}
_ENTRY_KEYS = {"source", "targets", "rest", "channels"}
_ROOT_KEYS = {"source", "neutral_position"}
_ROTATION_KEYS = {"axis", "degrees"}
BALL_KINDS = ("free", "quaternion")


@dataclass(frozen=True)
class TargetSkeleton:
    """The skeleton poses are made for: ``names (J)`` parents first, ``parents (J,)`` (-1 at the root),
    ``kinds (J)`` (``free``, ``quaternion``, ``axis``, ``end``), its ``kinematics`` (bone translations,
    unit axes, parent frames) and ``base_translation (3,)`` metres, where the base stands in the
    neutral (reference) pose."""

    names: tuple[str, ...]
    parents: NDArray[np.int64]
    kinds: tuple[str, ...]
    kinematics: Kinematics
    base_translation: Array

    def index(self, name: str) -> int:
        return self.names.index(name)


def template_skeleton(spec=None, base_translation: Array | tuple[float, float, float] = (0.0, 1.0, 0.0)
                      ) -> TargetSkeleton:
    """The skeleton template's own defaults (bone translations, axes) as a :class:`TargetSkeleton`."""
    from pipeline.specs.skeleton import load_skeleton

    spec = spec or load_skeleton()
    names = spec.names
    return TargetSkeleton(
        names, np.array([-1 if j.parent is None else names.index(j.parent) for j in spec.joints], dtype=np.int64),
        tuple(j.kind for j in spec.joints),
        Kinematics(np.array([j.translation for j in spec.joints], dtype=np.float64),
                   np.array([j.axis or (0.0, 0.0, 0.0) for j in spec.joints], dtype=np.float64)),
        np.asarray(base_translation, dtype=np.float64))


@dataclass(frozen=True)
class RetargetEntry:
    """One ``[[joints]]`` entry: the ``source`` joint, the ``targets`` chain it drives (parent first),
    ``rest (3, 3)`` (module docstring), ``channels``: the source rotation channels used (None: all),
    ``line``: where the entry starts in the file (0 if unknown)."""

    source: str
    targets: tuple[str, ...]
    rest: Array
    channels: tuple[str, ...] | None
    line: int


@dataclass(frozen=True)
class RetargetMap:
    """A retarget map (module docstring; docs/file-formats.md). ``world (3, 3)``: ``C``;
    ``translation_scale``: metres per source length unit; ``root``/``neutral_position (3,)``: the source
    joint whose position drives the base translation and where it is (source units, source axes)
    in the target's neutral pose, or None for a fixed base."""

    path: str
    source: str
    translation_scale: float
    world: Array
    root: str | None
    neutral_position: Array | None
    entries: tuple[RetargetEntry, ...]
    root_line: int = 0

    def where(self, entry: RetargetEntry) -> str:
        return f"{self.path}:{entry.line}" if entry.line else self.path


# ----------------------------------------------------------------------------------------------
# The file.

def _entry_lines(text: str) -> list[int]:
    """1-based line of each ``[[joints]]`` header, in order."""
    return [i + 1 for i, line in enumerate(text.splitlines()) if re.match(r"\s*\[\[\s*joints\s*\]\]", line)]


def _key_line(text: str, start: int, key: str) -> int:
    """The line of ``key = ...`` in the table starting at line ``start`` (``start`` itself if not found)."""
    lines = text.splitlines()
    for i in range(start, len(lines)):
        if lines[i].lstrip().startswith("["):
            break
        if re.match(rf"\s*{re.escape(key)}\s*=", lines[i]):
            return i + 1
    return start


def _finite(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _vector(value: object, where: str, what: str) -> Array:
    if not isinstance(value, list) or len(value) != 3 or not all(_finite(v) for v in value):
        raise InputError(where, f"{what} must be three finite numbers, got {value!r}"[:200])
    return np.array(value, dtype=np.float64)


def _rotation(value: object, where: str, what: str) -> Array:
    """``{ axis = [x, y, z], degrees = a }`` as a rotation matrix."""
    if not isinstance(value, dict):
        raise InputError(where, f"{what} must be a table {{ axis = [x, y, z], degrees = angle }}, got {value!r}"[:200])
    if unknown := sorted(set(value) - _ROTATION_KEYS):
        raise InputError(where, f"{what}: unknown key '{unknown[0]}' (known: axis, degrees)")
    if "axis" not in value or "degrees" not in value:
        raise InputError(where, f"{what} needs both axis and degrees")
    axis = _vector(value["axis"], where, f"{what}.axis")
    scale = float(np.abs(axis).max())  # divided out first: the norm of a huge axis must not overflow
    if scale == 0.0 or scale * float(np.linalg.norm(axis / scale)) < 1e-9:
        raise InputError(where, f"{what}.axis must not be zero")
    axis = axis / scale
    if not _finite(value["degrees"]):
        raise InputError(where, f"{what}.degrees must be a finite number, got {value['degrees']!r}"[:200])
    return quat_to_matrix(quat_from_axis_angle(axis, math.radians(float(value["degrees"]))))


def load_retarget(path: str | os.PathLike[str] = MOCAP_RETARGET) -> RetargetMap:
    """Read and check a retarget map (docs/file-formats.md). Problems are InputErrors naming the file
    and line; the joints are checked against a BVH and a skeleton by :func:`retarget`."""
    path = Path(path)
    doc = read_toml(path)
    text = path.read_text(encoding="utf-8", errors="replace")
    src = str(path)
    if unknown := sorted(set(doc) - _TOP_KEYS):
        raise InputError(f"{src}:{_key_line(text, 0, unknown[0])}",
                         f"unknown key '{unknown[0]}' (known: {', '.join(sorted(_TOP_KEYS))})")
    if doc.get("format") != RETARGET_FORMAT:
        raise InputError(f"{src}:{_key_line(text, 0, 'format')}",
                         f"expected format = {RETARGET_FORMAT}, got {doc.get('format')!r}")
    scale = doc.get("translation_scale", 1.0)
    if not _finite(scale) or scale <= 0:
        raise InputError(f"{src}:{_key_line(text, 0, 'translation_scale')}",
                         f"translation_scale (metres per source unit) must be a positive number, got {scale!r}")
    world = np.eye(3) if "world" not in doc else _rotation(doc["world"], f"{src}:{_key_line(text, 0, 'world')}",
                                                           "world")
    source = doc.get("source", path.stem)
    if not isinstance(source, str):
        raise InputError(f"{src}:{_key_line(text, 0, 'source')}", "source must be a string (the source's name)")
    root, neutral, header = None, None, 0
    if "root" in doc:
        table = doc["root"]
        header = next((i + 1 for i, line in enumerate(text.splitlines()) if re.match(r"\s*\[\s*root\s*\]", line)), 0)
        where = f"{src}:{header}" if header else f"{src}: root"
        if not isinstance(table, dict):
            raise InputError(where, "root must be a table")
        if unknown := sorted(set(table) - _ROOT_KEYS):
            raise InputError(where, f"root: unknown key '{unknown[0]}' (known: {', '.join(sorted(_ROOT_KEYS))})")
        root = table.get("source")
        if not isinstance(root, str) or not root:
            raise InputError(where, "root.source must name the source joint whose position moves the base")
        neutral = _vector(table.get("neutral_position"), where, "root.neutral_position")
    raw = doc.get("joints")
    if not isinstance(raw, list) or not raw:
        raise InputError(src, "expected a non-empty [[joints]] array")
    starts = _entry_lines(text)
    entries: list[RetargetEntry] = []
    seen_sources: dict[str, int] = {}
    seen_targets: dict[str, int] = {}
    for i, entry in enumerate(raw):
        line = starts[i] if len(starts) == len(raw) else 0
        where = f"{src}:{line}" if line else f"{src}: joints[{i}]"
        if not isinstance(entry, dict):
            raise InputError(where, "expected a table")
        if unknown := sorted(set(entry) - _ENTRY_KEYS):
            raise InputError(where, f"unknown key '{unknown[0]}' (known: {', '.join(sorted(_ENTRY_KEYS))})")
        name = entry.get("source")
        if not isinstance(name, str) or not name:
            raise InputError(where, "source must name a joint of the source skeleton")
        if name in seen_sources:
            raise InputError(where, f"source joint '{name}' is mapped twice (first at line {seen_sources[name]})")
        seen_sources[name] = line
        targets = entry.get("targets")
        if (not isinstance(targets, list) or not targets
                or not all(isinstance(t, str) and t for t in targets)):
            raise InputError(where, f"targets must be a non-empty list of skeleton joint names, got {targets!r}"[:200])
        for t in targets:
            if t in seen_targets:
                raise InputError(where, f"target joint '{t}' is driven twice (first at line {seen_targets[t]})")
            seen_targets[t] = line
        rest = np.eye(3) if "rest" not in entry else _rotation(
            entry["rest"], f"{src}:{_key_line(text, line, 'rest')}" if line else where, "rest")
        channels = entry.get("channels")
        if channels is not None:
            if (not isinstance(channels, list) or not channels
                    or not all(isinstance(c, str) and c in ROTATION_CHANNELS for c in channels)
                    or len(set(channels)) != len(channels)):
                raise InputError(f"{src}:{_key_line(text, line, 'channels')}" if line else where,
                                 f"channels must list distinct rotation channels ({', '.join(ROTATION_CHANNELS)}), "
                                 f"got {channels!r}"[:200])
            channels = tuple(channels)
        entries.append(RetargetEntry(name, tuple(targets), rest, channels, line))
    return RetargetMap(src, source, float(scale), world, root, neutral, tuple(entries), header)


# ----------------------------------------------------------------------------------------------
# Binding a map to a source hierarchy and a target skeleton.

@dataclass(frozen=True)
class _Plan:
    source: NDArray[np.int64]  # (E,) source joint of each entry
    above: NDArray[np.int64]  # (E,) the entry of the nearest mapped source ancestor, -1 if none
    chains: tuple[NDArray[np.int64], ...]  # target joints of each entry, parent first
    rest: Array  # (E, 3, 3)
    root: int  # source joint driving the base translation, -1 if none
    only: dict[int, tuple[str, ...]]


def _bind(mapping: RetargetMap, joints: tuple[BvhJoint, ...], target: TargetSkeleton, bvh_name: str) -> _Plan:
    names = [j.name for j in joints]
    parents = [j.parent for j in joints]
    entry_of: dict[int, int] = {}
    source, chains, only = [], [], {}
    driven: dict[int, int] = {}  # target joint -> entry
    for e, entry in enumerate(mapping.entries):
        where = mapping.where(entry)
        if entry.source not in names:
            raise InputError(where, f"unknown source joint '{entry.source}': {bvh_name} has "
                                    f"{', '.join(names)}"[:400])
        s = names.index(entry.source)
        if entry.channels is not None:
            missing = [c for c in entry.channels if c not in joints[s].channels]
            if missing:
                raise InputError(where, f"source joint '{entry.source}' has no channel {missing[0]} in {bvh_name}")
            only[s] = entry.channels
        entry_of[s] = e
        source.append(s)
        chain = []
        for t in entry.targets:
            if t not in target.names:
                raise InputError(where, f"unknown target joint '{t}' (skeleton joints: {', '.join(target.names)})")
            chain.append(target.index(t))
        for a, b in itertools.pairwise(chain):
            if target.parents[b] != a:
                raise InputError(where, f"targets must be a parent-to-child chain: '{target.names[b]}' does not hang "
                                        f"from '{target.names[a]}'")
        kinds = [target.kinds[t] for t in chain]
        if "end" in kinds:
            raise InputError(where, f"'{target.names[chain[kinds.index('end')]]}' is an end joint: it has no rotation")
        if any(k in BALL_KINDS for k in kinds[1:]) or (kinds[0] in BALL_KINDS and len(chain) > 1):
            raise InputError(where, "a chain is one ball joint, or single-axis joints only (a rotation cannot be "
                                    "split between two ball joints)")
        for t in chain:
            driven[t] = e
        chains.append(np.array(chain, dtype=np.int64))
    above = []
    for e, s in enumerate(source):
        p = parents[s]
        while p >= 0 and p not in entry_of:
            p = parents[p]
        above.append(entry_of[p] if p >= 0 else -1)
        # The target chain must hang below the target chain of that source ancestor.
        t = int(target.parents[chains[e][0]])
        while t >= 0 and t not in driven:
            t = int(target.parents[t])
        expected = int(chains[above[-1]][-1]) if above[-1] >= 0 else -1
        if t != expected:
            entry = mapping.entries[e]
            got = f"'{target.names[t]}'" if t >= 0 else "no driven joint"
            want = f"'{target.names[expected]}'" if expected >= 0 else "no driven joint"
            raise InputError(mapping.where(entry), f"'{entry.targets[0]}' hangs from {got} in the skeleton, but source "
                                                   f"joint '{entry.source}' hangs from the joint that drives {want}")
    root = -1
    if mapping.root is not None:
        if mapping.root not in names:
            where = f"{mapping.path}:{mapping.root_line}" if mapping.root_line else mapping.path
            raise InputError(where, f"root.source: unknown source joint '{mapping.root}' in {bvh_name}")
        root = names.index(mapping.root)
    rest = np.array([entry.rest for entry in mapping.entries]).reshape(-1, 3, 3)
    return _Plan(np.array(source, dtype=np.int64), np.array(above, dtype=np.int64), tuple(chains), rest, root, only)


# ----------------------------------------------------------------------------------------------
# Source to target.

def twist_angle(rotation: Array, axis: Array) -> Array:
    """The angle ``(...)`` radians in (-pi, pi] of the twist of ``rotation (..., 3, 3)`` about unit
    ``axis (3,)``: ``rotation = swing R(axis, angle)`` with ``swing`` turning about an axis
    perpendicular to ``axis`` (0 when the rotation is a half turn about such an axis)."""
    q = matrix_to_quat(rotation)
    along = q[..., 1:] @ np.asarray(axis, dtype=np.float64)
    angle = 2.0 * np.arctan2(along, q[..., 0])
    return np.where(angle <= -np.pi, angle + 2.0 * np.pi, angle)


def chain_angles(rotation: Array, axes: Array, sweeps: int = 50, tolerance: float = 1e-13) -> Array:
    """Angles ``(..., n)`` radians of a chain of single-axis joints, ``axes (n, 3)`` unit, parent first,
    whose product ``R(a_1, t_1) ... R(a_n, t_n)`` is nearest ``rotation (..., 3, 3)``.

    Swing-twist, joint by joint: each angle is the twist about its axis of what the others leave
    (``R_before^T rotation R_after^T``), the nearest rotation about that axis; sweeps repeat from
    the first joint until no angle moves by ``tolerance`` (each sweep can only bring the chain
    nearer, on the quaternion sphere). One joint: the twist itself. Exact, in the first sweep,
    for a rotation the chain can make with perpendicular neighbouring axes (the template's elbow).
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    n = len(axes)
    theta = np.zeros((*rotation.shape[:-2], n))
    factors = np.broadcast_to(np.eye(3), (*rotation.shape[:-2], n, 3, 3)).copy()
    for _ in range(sweeps if n > 1 else 1):
        moved = 0.0
        for k in range(n):
            before = np.eye(3)
            for i in range(k):
                before = before @ factors[..., i, :, :]
            after = np.eye(3)
            for i in range(k + 1, n):
                after = after @ factors[..., i, :, :]
            new = twist_angle(np.swapaxes(before, -1, -2) @ rotation @ np.swapaxes(after, -1, -2), axes[k])
            step = np.abs(np.remainder(new - theta[..., k] + np.pi, 2.0 * np.pi) - np.pi)
            moved = max(moved, float(np.max(step, initial=0.0)))
            theta[..., k] = new
            factors[..., k, :, :] = quat_to_matrix(quat_from_axis_angle(axes[k], new))
        if moved < tolerance:
            break
    return theta


def _source_world(bvh: Bvh, plan: _Plan) -> Array:
    local = bvh.local_rotations(plan.only or None)
    world = np.empty_like(local)
    for j, joint in enumerate(bvh.joints):
        world[:, j] = local[:, j] if joint.parent < 0 else world[:, joint.parent] @ local[:, j]
    return world


def retarget(bvh: Bvh, mapping: RetargetMap, target: TargetSkeleton) -> Poses:
    """Poses of ``target`` for every frame of ``bvh`` through ``mapping`` (module docstring).

    Target joints no entry drives keep the identity (angle 0); ``angles`` of single-axis joints
    are the twist about their axes in ``target.kinematics`` and ``rotations`` those rotations.
    Raises :class:`~pipeline.errors.InputError` naming the map's line for a joint the BVH or the
    skeleton lacks, a chain that is not parent-to-child or hangs elsewhere than its source joint.
    """
    plan = _bind(mapping, bvh.joints, target, bvh.source or "the BVH")
    f_count, j_count = bvh.frame_count, len(target.names)
    world = _source_world(bvh, plan)
    c = mapping.world
    axes = np.asarray(target.kinematics.axes, dtype=np.float64)
    local = np.broadcast_to(np.eye(3), (f_count, j_count, 3, 3)).copy()
    angles = np.zeros((f_count, j_count))
    for e, s in enumerate(plan.source):
        a = plan.above[e]
        if a >= 0:
            relative = np.swapaxes(world[:, plan.source[a]], -1, -2) @ world[:, s]
            outer = c @ plan.rest[a]
        else:
            relative, outer = world[:, s], c
        t = outer @ relative @ plan.rest[e].T @ c.T
        chain = plan.chains[e]
        if target.kinds[chain[0]] == "axis":
            chain_axes = axes[chain] / np.linalg.norm(axes[chain], axis=1, keepdims=True)
            theta = chain_angles(t, chain_axes)
            angles[:, chain] = theta
            local[:, chain] = quat_to_matrix(quat_from_axis_angle(chain_axes[None], theta))
        else:
            local[:, chain[0]] = t
    base = np.tile(np.asarray(target.base_translation, dtype=np.float64), (f_count, 1))
    if plan.root >= 0:
        assert mapping.neutral_position is not None
        position = bvh.world_frames()[:, plan.root, :3, 3]
        base = base + mapping.translation_scale * (position - mapping.neutral_position) @ c.T
    rotations = matrix_to_quat(local)
    return Poses(base, rotations, angles)


# ----------------------------------------------------------------------------------------------
# Target to source.

def to_source(mapping: RetargetMap, joints: tuple[BvhJoint, ...], target: TargetSkeleton, poses: Poses,
              frame_time: float, source: str = "") -> Bvh:
    """The BVH take whose retargeting through ``mapping`` gives ``poses`` of ``target``.

    ``joints``: the source hierarchy (offsets, channel orders). Joints no entry names get zero
    rotations; each mapped joint's rotation channels (all three) get the Euler angles of its
    rotation; the root's position channels carry the base translation. Exact (to rounding) for
    poses the target chains can make, e.g. any pose :func:`retarget` or
    :func:`pipeline.core.namedpose.skeleton_poses` produces.
    """
    plan = _bind(mapping, joints, target, source or "the BVH")
    f_count = len(poses)
    local_t = quat_to_matrix(poses.rotations)
    c = mapping.world
    world_goal = {}  # source joint -> world rotation (source axes)
    for e, s in enumerate(plan.source):
        t = np.broadcast_to(np.eye(3), (f_count, 3, 3)).copy()
        for j in plan.chains[e]:
            t = t @ local_t[:, j]
        a = plan.above[e]
        outer = c @ plan.rest[a] if a >= 0 else c
        relative = outer.T @ t @ c @ plan.rest[e]
        world_goal[int(s)] = world_goal[int(plan.source[a])] @ relative if a >= 0 else relative
    motion = np.zeros((f_count, sum(len(j.channels) for j in joints)))
    world = np.empty((f_count, len(joints), 3, 3))
    column = 0
    for j, joint in enumerate(joints):
        parent_world = world[:, joint.parent] if joint.parent >= 0 else np.broadcast_to(np.eye(3), (f_count, 3, 3))
        if j in world_goal:
            world[:, j] = world_goal[j]
            order = joint.rotation_order
            if len(order) != 3:
                raise ValueError(f"source joint '{joint.name}' needs three rotation channels, has {order!r}")
            relative = np.swapaxes(parent_world, -1, -2) @ world[:, j]
            values = dict(zip(order, np.moveaxis(euler_angles(order, relative), -1, 0), strict=True))
        else:
            world[:, j] = parent_world
            values = {}
        for k, channel in enumerate(joint.channels):
            if channel in ROTATION_CHANNELS:
                motion[:, column + k] = values.get(channel[0], 0.0)
        column += len(joint.channels)
    if plan.root >= 0:
        if joints[plan.root].parent != -1:
            raise ValueError("to_source moves the base through the BVH root's position channels only")
        assert mapping.neutral_position is not None
        position = mapping.neutral_position + ((poses.base_translation - np.asarray(target.base_translation)) @ c
                                               / mapping.translation_scale)
        channels = joints[plan.root].channels
        for k, channel in enumerate(channels):
            if channel in POSITION_CHANNELS:
                axis = "XYZ".index(channel[0])
                motion[:, k] = position[:, axis] - joints[plan.root].offset[axis]
    return Bvh(tuple(joints), float(frame_time), motion, source)
