"""The skeleton template with its solve parameters: bone translations, axes, mirror pairs, locks (§3.1, §3.3).

``assets_templates/upper_body/skeleton.toml`` (format: ``docs/skeleton-format.md``) declares the
joint graph that :func:`pipeline.specs.templates.load_joint_graph` reads, plus, per joint, the default
bone translation from its parent, the default axis of single-axis joints and the joint it mirrors,
and per data set the joints whose rotations are locked at zero. :func:`load_skeleton` parses and
validates all of it into a frozen :class:`SkeletonSpec`, the input of
:mod:`pipeline.core.kinematics` and :mod:`pipeline.core.posesolve`. Every problem is an
:class:`~pipeline.errors.InputError` that names the file and the joint (or the lock entry).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

from pipeline.errors import InputError
from pipeline.specs.templates import SKELETON_TEMPLATE, load_joint_graph, read_toml

SKELETON_FORMAT = 1
ROTATION_KINDS = ("quaternion", "axis")
"""Joint kinds with a per-scan rotation that a lock can fix (the base is always solved)."""
ALL_ROTATIONS = "*"
"""In a lock list: every joint with a rotation."""
EVERY_DATASET = "all"
"""The lock entry that applies to every scan, whatever its data set."""

_TOP_KEYS = {"format", "joints", "locks"}
_BONE_KEYS = {"translation", "translation_fixed", "translation_spread", "axis"}
"""The keys that describe a joint's own bone: neither the base (per-scan) nor a mirror (derived) takes them."""
_JOINT_KEYS = {"name", "parent", "kind", "mirror", "skin_follows"} | _BONE_KEYS
MIRROR_DIAGONAL = (-1.0, 1.0, 1.0)
"""The mirror through the sagittal plane, x -> -x, as a diagonal matrix."""
SIDE_PREFIXES = ("L", "R")
"""Marker labels of the left and right sides start with these letters (``LUPA01`` and its twin ``RUPA01``)."""


def twin_label(label: str) -> str | None:
    """The label of a left-side marker's mirror twin (``LFRM03`` -> ``RFRM03``), or None for a label that does
    not start with the left prefix (:data:`SIDE_PREFIXES`)."""
    left, right = SIDE_PREFIXES
    return right + label[len(left):] if label.startswith(left) and len(label) > len(left) else None


@dataclass(frozen=True)
class SkeletonJoint:
    """One joint with its solve parameters; mirrored joints carry their derived defaults.

    ``translation``: default bone translation from the parent joint, in the parent's frame, metres
    ((0, 0, 0) for the root, whose translation is per scan). ``translation_fixed``: the translation
    is not solved (always true for ``end`` joints and the root). ``axis``: unit default axis of an
    ``axis`` joint in the parent's frame, else None. ``mirror``: the joint this one mirrors (whose
    DOFs it shares), else None. ``skin_follows``: joints besides its parent and children whose motion the skin of its
    skin-blended markers shares (:func:`pipeline.core.kinematics.skin_influences`); a mirrored joint's are the
    mirror images of its original's.
    """

    name: str
    parent: str | None
    kind: str
    translation: tuple[float, float, float]
    translation_fixed: bool
    axis: tuple[float, float, float] | None
    mirror: str | None
    skin_follows: tuple[str, ...] = ()
    translation_spread: float | None = None


@dataclass(frozen=True)
class SkeletonSpec:
    """A validated skeleton template: joints parents-first, and the locks of each data set.

    ``locks`` pairs each lock entry (a data set, or ``"all"``) with the names of the joints whose
    rotations it locks, ``"*"`` already expanded. ``source`` names the file it was read from.
    """

    joints: tuple[SkeletonJoint, ...]
    locks: tuple[tuple[str, tuple[str, ...]], ...]
    source: str

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def datasets(self) -> tuple[str, ...]:
        """The data sets the template declares locks for (without ``"all"``)."""
        return tuple(key for key, _ in self.locks if key != EVERY_DATASET)

    def index(self, name: str) -> int:
        for i, joint in enumerate(self.joints):
            if joint.name == name:
                return i
        raise KeyError(name)

    def joint(self, name: str) -> SkeletonJoint:
        return self.joints[self.index(name)]

    def subtree(self, name: str) -> tuple[str, ...]:
        """``name`` and every joint below it, in file order."""
        below = {name}
        for joint in self.joints:
            if joint.parent in below:
                below.add(joint.name)
        return tuple(j.name for j in self.joints if j.name in below)

    def locked(self, dataset: str) -> frozenset[str]:
        """Joints whose rotation is locked at zero in every scan of ``dataset`` (``"all"`` included).

        An undeclared data set is an InputError naming the template.
        """
        table = dict(self.locks)
        if dataset not in table or dataset == EVERY_DATASET:
            raise InputError(f"{self.source}: locks", f"no locks declared for data set '{dataset}' "
                                                      f"(declared: {', '.join(self.datasets)})")
        return frozenset(table.get(EVERY_DATASET, ())) | frozenset(table[dataset])


def _vector(value: object, where: str, what: str) -> tuple[float, float, float]:
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        raise InputError(where, f"{what} must be three finite numbers, got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def _mirrored(v: tuple[float, float, float], sign: float) -> tuple[float, float, float]:
    # "+ 0.0" turns the -0.0 of a mirrored zero into 0.0, so printed templates read cleanly.
    return (sign * MIRROR_DIAGONAL[0] * v[0] + 0.0, sign * MIRROR_DIAGONAL[1] * v[1] + 0.0,
            sign * MIRROR_DIAGONAL[2] * v[2] + 0.0)


def load_skeleton(path: str | Path = SKELETON_TEMPLATE, markers: Mapping[str, str] | None = None) -> SkeletonSpec:
    """Read and validate a skeleton template; with ``markers`` (label -> joint) also check the markers.

    The joint graph is checked by :func:`pipeline.specs.templates.load_joint_graph` (unknown parent,
    cycle, duplicate, second root, bad kind); then: the root is the only ``free`` joint; every
    other joint has a translation (3 numbers, metres) unless it mirrors another; every ``axis``
    joint an axis (non-zero) and no other joint one; a mirror names an earlier joint of the same
    kind whose parent is the mirror image of this joint's parent; nothing hangs below an ``end``;
    lock lists name joints with a rotation (or ``"*"``); ``skin_follows`` names joints (not ends) that are not
    the joint itself, its parent or its children, and is not given for a mirrored joint; ``translation_spread`` is a
    positive number of metres on a solved translation (not the base's, an end's, a fixed one or a mirror's). See
    :func:`check_markers` for ``markers``.
    """
    path = Path(path)
    graph = load_joint_graph(path)
    doc = read_toml(path)
    src = str(path)
    if unknown := sorted(set(doc) - _TOP_KEYS):
        raise InputError(f"{src}: {unknown[0]}", f"unknown key (known: {', '.join(sorted(_TOP_KEYS))})")
    if doc.get("format") != SKELETON_FORMAT:
        raise InputError(f"{src}: format", f"expected format = {SKELETON_FORMAT}, got {doc.get('format')!r}")

    joints: dict[str, SkeletonJoint] = {}
    mirrored_by: dict[str, str] = {}
    for i, (entry, node) in enumerate(zip(doc["joints"], graph, strict=True)):
        where = f"{src}: joint '{node.name}'"
        if unknown := sorted(set(entry) - _JOINT_KEYS):
            raise InputError(where, f"unknown key '{unknown[0]}' (known: {', '.join(sorted(_JOINT_KEYS))})")
        if (node.kind == "free") != (i == 0):
            raise InputError(where, "the root, and only the root, must be of kind 'free' (the base)")
        if node.parent is not None and joints[node.parent].kind == "end":
            raise InputError(where, f"parent '{node.parent}' is an end joint: nothing may hang below an end")
        fixed = entry.get("translation_fixed", False)
        if not isinstance(fixed, bool):
            raise InputError(where, f"translation_fixed must be true or false, got {fixed!r}")
        if i == 0:
            if present := sorted(set(entry) & (_BONE_KEYS | {"mirror"})):
                raise InputError(where, f"the base takes no '{present[0]}': its translation and rotation are per scan")
            joints[node.name] = SkeletonJoint(node.name, None, node.kind, (0.0, 0.0, 0.0), True, None, None)
            continue
        if "mirror" in entry:
            joints[node.name] = _mirror_joint(entry, node.name, node.parent, node.kind, joints, mirrored_by, where)
            continue
        if "translation" not in entry:
            raise InputError(where, "needs a translation (from its parent, in the parent's frame, metres)")
        translation = _vector(entry["translation"], where, "translation")
        axis = None
        if node.kind == "axis":
            if "axis" not in entry:
                raise InputError(where, "an axis joint needs an axis (its default direction, parent frame)")
            raw = _vector(entry["axis"], where, "axis")
            scale = max(abs(c) for c in raw)  # divided out first: the norm of a huge axis must not overflow
            unit = [c / scale for c in raw] if scale else [0.0, 0.0, 0.0]
            norm = math.hypot(*unit)
            if scale * norm < 1e-9:
                raise InputError(where, "axis must not be zero")
            axis = (unit[0] / norm, unit[1] / norm, unit[2] / norm)
        elif "axis" in entry:
            raise InputError(where, f"only axis joints take an axis (this one is '{node.kind}')")
        joints[node.name] = SkeletonJoint(node.name, node.parent, node.kind, translation,
                                          fixed or node.kind == "end", axis, None,
                                          translation_spread=_translation_spread(entry, node.kind, fixed, where))

    for entry, node in zip(doc["joints"], graph, strict=True):
        if "skin_follows" in entry:
            joints[node.name] = replace(joints[node.name], skin_follows=_skin_follows(entry, node.name, joints, src))
    image = {j.mirror: j.name for j in joints.values() if j.mirror is not None}  # original -> its mirror
    for joint in list(joints.values()):
        if joint.mirror is not None:
            follows = joints[joint.mirror].skin_follows
            joints[joint.name] = replace(joint, skin_follows=tuple(image.get(n, n) for n in follows))
    spec = SkeletonSpec(tuple(joints.values()), _locks(doc.get("locks", {}), joints, src), src)
    if markers is not None:
        check_markers(spec, markers)
    return spec


def _mirror_joint(entry: dict, name: str, parent: str | None, kind: str, joints: dict[str, SkeletonJoint],
                  mirrored_by: dict[str, str], where: str) -> SkeletonJoint:
    target = entry["mirror"]
    if not isinstance(target, str) or target not in joints:
        raise InputError(where, f"mirror '{target}' is not a joint declared before it")
    source = joints[target]
    if source.mirror is not None or source.parent is None:
        raise InputError(where, f"mirror '{target}' must be an original joint (not the base, not itself a mirror)")
    if source.kind != kind:
        raise InputError(where, f"is '{kind}' but its mirror '{target}' is '{source.kind}'")
    if target in mirrored_by:
        raise InputError(where, f"'{target}' is already mirrored by '{mirrored_by[target]}'")
    assert parent is not None  # only the root has none, and the root was handled before
    parent_image = joints[parent].mirror or parent
    if parent_image != source.parent:
        raise InputError(where, f"its parent '{parent}' is not the mirror image of '{target}''s parent "
                                f"'{source.parent}'")
    if present := sorted(set(entry) & (_BONE_KEYS | {"skin_follows"})):
        raise InputError(where, f"a mirrored joint takes no '{present[0]}': it is derived from '{target}'")
    mirrored_by[target] = name
    axis = None if source.axis is None else _mirrored(source.axis, -1.0)
    return SkeletonJoint(name, parent, kind, _mirrored(source.translation, 1.0), source.translation_fixed, axis,
                         target, translation_spread=source.translation_spread)


def _translation_spread(entry: dict, kind: str, fixed: bool, where: str) -> float | None:
    if "translation_spread" not in entry:
        return None
    spread = entry["translation_spread"]
    if isinstance(spread, bool) or not isinstance(spread, (int, float)) or not 0.0 < spread < math.inf:
        raise InputError(where, f"translation_spread must be a positive number of metres, got {spread!r}")
    if fixed or kind == "end":
        raise InputError(where, "translation_spread is for a solved translation (this one is fixed: "
                                + ("an end joint's" if kind == "end" else "translation_fixed = true") + ")")
    return float(spread)


def _skin_follows(entry: dict, name: str, joints: dict[str, SkeletonJoint], src: str) -> tuple[str, ...]:
    where = f"{src}: joint '{name}': skin_follows"
    names = entry["skin_follows"]
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise InputError(where, f"expected a list of joint names, got {names!r}")
    neighbours = {name, joints[name].parent} | {j.name for j in joints.values() if j.parent == name}
    for n in names:
        if n not in joints:
            raise InputError(where, f"unknown joint '{n}' (joints: {', '.join(joints)})")
        if n in neighbours:
            raise InputError(where, f"'{n}' is the joint itself, its parent or a child: those it follows already")
        if joints[n].kind == "end":
            raise InputError(where, f"'{n}' is an end joint: it has no rotation for the skin to follow")
    return tuple(dict.fromkeys(names))


def _locks(table: object, joints: dict[str, SkeletonJoint], src: str) -> tuple[tuple[str, tuple[str, ...]], ...]:
    if not isinstance(table, dict):
        raise InputError(f"{src}: locks", "expected a table of data set = [joint names]")
    rotating = tuple(j.name for j in joints.values() if j.kind in ROTATION_KINDS)
    out = []
    for key, names in table.items():
        where = f"{src}: locks.{key}"
        if not key.isidentifier():
            raise InputError(where, "a data set name must be an identifier")
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise InputError(where, f"expected a list of joint names, got {names!r}")
        expanded: list[str] = []
        for n in names:
            if n == ALL_ROTATIONS:
                expanded.extend(rotating)
            elif n not in joints:
                raise InputError(where, f"unknown joint '{n}' (joints: {', '.join(joints)})")
            elif joints[n].kind == "free":
                raise InputError(where, f"joint '{n}': the base is solved in every scan and cannot be locked")
            elif joints[n].kind not in ROTATION_KINDS:
                raise InputError(where, f"joint '{n}' is an end joint and has no rotation to lock")
            else:
                expanded.append(n)
        out.append((key, tuple(dict.fromkeys(expanded))))
    return tuple(out)


def check_markers(spec: SkeletonSpec, markers: Mapping[str, str], where: str = "markerset") -> None:
    """Check a marker set (label -> joint) against the skeleton.

    Every marker must name a joint, and every joint that is solved in some data set (the base,
    and every rotation not in the ``"all"`` lock) must carry markers on it or on a joint below
    it, or its rotation could not be found. ``where`` names the marker set in the error.
    """
    names = set(spec.names)
    carrying: set[str] = set()
    for label, joint in markers.items():
        if joint not in names:
            raise InputError(f"{where}: marker '{label}'", f"names unknown joint '{joint}' "
                                                          f"(skeleton joints: {', '.join(spec.names)})")
        carrying.add(joint)
    always_locked = set(dict(spec.locks).get(EVERY_DATASET, ()))
    for joint in spec.joints:
        solved = joint.kind == "free" or (joint.kind in ROTATION_KINDS and joint.name not in always_locked)
        if solved and not carrying.intersection(spec.subtree(joint.name)):
            raise InputError(f"{spec.source}: joint '{joint.name}'",
                             f"is solved but no marker of {where} rides on it or on a joint below it")
