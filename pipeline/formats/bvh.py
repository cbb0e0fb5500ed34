"""BVH (Biovision hierarchy), the motion-capture exchange format: reader, writer, Euler angles.

Posable's own parser (docs/design.md, "Motion formats", says why not a library). A file is::

    HIERARCHY
    ROOT Hips
    {
        OFFSET 0 0 0
        CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
        JOINT Spine
        {
            OFFSET 0 10 0
            CHANNELS 3 Zrotation Xrotation Yrotation
            End Site
            {
                OFFSET 0 20 0
            }
        }
    }
    MOTION
    Frames: 2
    Frame Time: 0.0333333
    0 100 0 0 0 0 0 0 0
    0 100 0 0 0 0 5 0 0

Semantics (the common reading, as MotionBuilder, Blender and the CMU files use it): every joint's
frame is parallel to the world's in the rest pose (all channels zero); joint ``j``'s transform
relative to its parent is ``Translate(offset + position channels) Rotate(rotation channels)``, the
rotation channels composed in the order listed (``Zrotation Xrotation Yrotation`` is ``Rz Rx Ry``
acting on column vectors: intrinsic Z, then X, then Y), angles in degrees, lengths in the file's
own unit. ``Frame Time`` is seconds per frame.

Every problem in a file is an :class:`~pipeline.errors.InputError` whose ``where`` is
``"<file>:<line>"`` and whose message names the column (the value) where there is one: unknown
keywords, braces that do not match, a ``CHANNELS`` count that disagrees with the names after it,
a frame line with the wrong number of values, a value that is not a finite number, fewer frame
lines than ``Frames:`` declares (a truncated file), duplicate joint names. Never another
exception type, whatever the bytes (tests/test_motion_formats.py fuzzes it).
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.formats.files import read_input_text

Array = NDArray[np.float64]

ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
CHANNELS = POSITION_CHANNELS + ROTATION_CHANNELS
_AXIS = {"X": 0, "Y": 1, "Z": 2}


@dataclass(frozen=True)
class BvhJoint:
    """One joint of a BVH hierarchy.

    ``parent``: index of the parent joint (-1 for the root); ``offset (3,)`` from the parent in
    the file's length unit; ``channels``: the channel names in file order; ``end_site``: the
    ``End Site`` offset below this joint, or None. ``line``: where the joint is declared (1-based,
    0 when not read from a file; not compared).
    """

    name: str
    parent: int
    offset: tuple[float, float, float]
    channels: tuple[str, ...]
    end_site: tuple[float, float, float] | None = None
    line: int = field(default=0, compare=False)

    @property
    def rotation_order(self) -> str:
        """The rotation channels' axes in file order, e.g. ``"ZXY"``."""
        return "".join(c[0] for c in self.channels if c in ROTATION_CHANNELS)


@dataclass(frozen=True, eq=False)
class Bvh:
    """A BVH file: the hierarchy (joints parents first, in file order), the frame time and the
    channel values ``motion (F, C)`` float64, one row per frame, columns in file order (each
    joint's channels in turn); degrees for rotations. ``source`` names the file it was read from.
    """

    joints: tuple[BvhJoint, ...]
    frame_time: float
    motion: Array
    source: str = ""

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def parents(self) -> NDArray[np.int64]:
        return np.array([j.parent for j in self.joints], dtype=np.int64)

    @property
    def frame_count(self) -> int:
        return int(self.motion.shape[0])

    @property
    def frame_rate(self) -> float:
        return 1.0 / self.frame_time

    @property
    def channel_count(self) -> int:
        return sum(len(j.channels) for j in self.joints)

    def index(self, name: str) -> int:
        for i, joint in enumerate(self.joints):
            if joint.name == name:
                return i
        raise KeyError(name)

    def columns(self, joint: int) -> range:
        """The motion columns of joint ``joint``'s channels."""
        start = sum(len(j.channels) for j in self.joints[:joint])
        return range(start, start + len(self.joints[joint].channels))

    def local_rotations(self, only: dict[int, tuple[str, ...]] | None = None) -> Array:
        """Each joint's rotation relative to its parent, ``(F, J, 3, 3)``.

        ``only``: per joint index, the rotation channels to use (the others count as zero); a
        retarget map's ``channels``.
        """
        f_count = self.frame_count
        out = np.broadcast_to(np.eye(3), (f_count, len(self.joints), 3, 3)).copy()
        for j, joint in enumerate(self.joints):
            keep = None if only is None else only.get(j)
            for column, channel in zip(self.columns(j), joint.channels, strict=True):
                if channel in ROTATION_CHANNELS and (keep is None or channel in keep):
                    out[:, j] = out[:, j] @ axis_matrix(_AXIS[channel[0]], np.radians(self.motion[:, column]))
        return out

    def local_translations(self) -> Array:
        """Each joint's translation from its parent, ``(F, J, 3)``: the offset plus its position channels."""
        out = np.tile(np.array([j.offset for j in self.joints], dtype=np.float64), (self.frame_count, 1, 1))
        for j, joint in enumerate(self.joints):
            for column, channel in zip(self.columns(j), joint.channels, strict=True):
                if channel in POSITION_CHANNELS:
                    out[:, j, _AXIS[channel[0]]] += self.motion[:, column]
        return out

    def world_frames(self) -> Array:
        """World frames ``(F, J, 4, 4)`` of every joint (column vectors, the file's length unit)."""
        rot, trans = self.local_rotations(), self.local_translations()
        out = np.zeros((self.frame_count, len(self.joints), 4, 4))
        out[..., 3, 3] = 1.0
        for j, joint in enumerate(self.joints):
            if joint.parent < 0:
                out[:, j, :3, :3], out[:, j, :3, 3] = rot[:, j], trans[:, j]
            else:
                p = out[:, joint.parent]
                out[:, j, :3, :3] = p[:, :3, :3] @ rot[:, j]
                out[:, j, :3, 3] = p[:, :3, 3] + np.einsum("fij,fj->fi", p[:, :3, :3], trans[:, j])
        return out


# ----------------------------------------------------------------------------------------------
# Euler angles in any of the six Tait-Bryan orders.

def axis_matrix(axis: int, angle: Array) -> Array:
    """Rotations ``(..., 3, 3)`` by ``angle (...)`` radians about the coordinate axis 0, 1 or 2."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros((*angle.shape, 3, 3))
    i, j = (axis + 1) % 3, (axis + 2) % 3
    out[..., axis, axis] = 1.0
    out[..., i, i], out[..., j, j] = c, c
    out[..., j, i], out[..., i, j] = s, -s
    return out


def _order(order: str) -> tuple[int, int, int]:
    axes = tuple(_AXIS.get(a, -1) for a in order.upper())
    if len(axes) != 3 or sorted(axes) != [0, 1, 2]:
        raise ValueError(f"rotation order must be a permutation of XYZ, got {order!r}")
    return axes  # type: ignore[return-value]


def euler_matrix(order: str, degrees: Array) -> Array:
    """Rotations ``(..., 3, 3)`` of Euler angles ``degrees (..., 3)`` in ``order`` (e.g. ``"ZXY"``:
    ``Rz(a) Rx(b) Ry(c)``, the BVH reading of ``Zrotation Xrotation Yrotation``)."""
    axes = _order(order)
    radians = np.radians(np.asarray(degrees, dtype=np.float64))
    return (axis_matrix(axes[0], radians[..., 0]) @ axis_matrix(axes[1], radians[..., 1])
            @ axis_matrix(axes[2], radians[..., 2]))


def euler_angles(order: str, matrix: Array) -> Array:
    """Euler angles ``(..., 3)`` degrees in ``order`` of rotations ``(..., 3, 3)``, the inverse of
    :func:`euler_matrix`: the middle angle in [-90, 90], the others in (-180, 180]. At gimbal lock
    (middle angle +-90) the last angle is 0."""
    i, j, k = _order(order)
    m = np.asarray(matrix, dtype=np.float64)
    s = 1.0 if (j - i) % 3 == 1 else -1.0  # even (cyclic) or odd permutation
    cos_b = np.hypot(m[..., i, i], m[..., i, j])
    b = np.arctan2(s * m[..., i, k], cos_b)
    locked = cos_b < 1e-12
    a = np.where(locked, np.arctan2(s * m[..., k, j], m[..., j, j]), np.arctan2(-s * m[..., j, k], m[..., k, k]))
    c = np.where(locked, 0.0, np.arctan2(-s * m[..., i, j], m[..., i, i]))
    out = np.degrees(np.stack([a, b, c], axis=-1))
    return np.where(out <= -180.0, out + 360.0, out)


# ----------------------------------------------------------------------------------------------
# Reading.

def _number(token: str, where: str, what: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise InputError(where, f"{what}: {token[:40]!r} is not a number") from None
    if not math.isfinite(value):
        raise InputError(where, f"{what}: {token[:40]!r} is not a finite number")
    return value


class _Node:
    """A joint (or end site) being read: what has been seen of its block so far."""

    def __init__(self, name: str | None, parent: int, line: int) -> None:
        self.name, self.parent, self.line = name, parent, line
        self.opened = False
        self.offset: tuple[float, float, float] | None = None
        self.channels: tuple[str, ...] | None = None
        self.index = -1  # position in the joint list (joints only)

    @property
    def is_end(self) -> bool:
        return self.name is None


def parse_bvh(text: str, source: str = "<bvh>") -> Bvh:
    """Parse BVH ``text``; ``source`` names it in errors (``"<source>:<line>"``)."""
    lines = re.split(r"\r\n|\r|\n", text)  # as editors count lines
    if lines and not lines[-1]:
        lines.pop()  # the end of the last line
    joints: list[dict] = []
    stack: list[_Node] = []
    n = 0  # current line index (0-based)

    def where(i: int) -> str:
        return f"{source}:{i + 1}"

    def next_content(i: int) -> int:
        while i < len(lines) and not lines[i].split():
            i += 1
        return i

    n = next_content(0)
    if n >= len(lines):
        raise InputError(source, "empty file: expected 'HIERARCHY'")
    if lines[n].split() != ["HIERARCHY"]:
        raise InputError(where(n), f"expected 'HIERARCHY' on a line of its own, got {lines[n].strip()[:40]!r}")
    n += 1
    pending: _Node | None = None  # a ROOT/JOINT/End Site whose '{' is still to come
    names: dict[str, int] = {}
    root_seen = False
    while True:
        n = next_content(n)
        if n >= len(lines):
            open_ = pending or (stack[-1] if stack else None)
            what = (f"'{open_.name or 'End Site'}' (line {open_.line + 1}) is not closed" if open_
                    else "no MOTION section")
            raise InputError(where(len(lines) - 1), f"truncated file: {what}")
        tokens = lines[n].split()
        t = 0
        if tokens == ["MOTION"]:
            if pending is not None or stack:
                open_ = pending or stack[-1]
                raise InputError(where(n), f"'MOTION' before '{open_.name or 'End Site'}' (line {open_.line + 1}) "
                                           "is closed")
            if not root_seen:
                raise InputError(where(n), "'MOTION' before any ROOT joint")
            break
        while t < len(tokens):
            tok = tokens[t]
            if pending is not None and tok != "{":
                raise InputError(where(n), f"expected '{{' to open '{pending.name or 'End Site'}', got {tok[:40]!r}")
            if tok in ("ROOT", "JOINT"):
                rest = tokens[t + 1:]
                if rest and rest[-1] == "{":
                    rest = rest[:-1]
                    t = len(tokens) - 1  # the '{' is handled below
                else:
                    t = len(tokens)
                name = " ".join(rest)
                if not name or "{" in name or "}" in name:
                    raise InputError(where(n), f"{tok} needs a joint name")
                if tok == "ROOT":
                    if root_seen:
                        raise InputError(where(n), f"a second ROOT '{name}': only one hierarchy per file is supported")
                    if stack:
                        raise InputError(where(n), "ROOT inside another joint")
                    parent = -1
                    root_seen = True
                else:
                    if not stack:
                        raise InputError(where(n), f"JOINT '{name}' outside the ROOT joint's braces")
                    top = stack[-1]
                    if top.is_end:
                        raise InputError(where(n), f"JOINT '{name}' inside an End Site")
                    if top.channels is None:
                        raise InputError(where(n), f"joint '{top.name}' needs OFFSET and CHANNELS before its children")
                    parent = top.index
                if name in names:
                    raise InputError(where(n), f"joint '{name}' is declared twice (first at line "
                                               f"{joints[names[name]]['line']})")
                pending = _Node(name, parent, n)
                continue
            if tok == "End":
                if t + 1 >= len(tokens) or tokens[t + 1] != "Site":
                    raise InputError(where(n), "expected 'End Site'")
                if not stack or stack[-1].is_end:
                    raise InputError(where(n), "End Site outside a joint")
                top = stack[-1]
                if top.channels is None:
                    raise InputError(where(n), f"joint '{top.name}' needs OFFSET and CHANNELS before its End Site")
                if joints[top.index]["end_site"] is not None:
                    raise InputError(where(n), f"joint '{top.name}' has a second End Site")
                pending = _Node(None, top.index, n)
                t += 2
                continue
            if tok == "{":
                if pending is None:
                    raise InputError(where(n), "unexpected '{'")
                pending.opened = True
                if not pending.is_end:
                    pending.index = len(joints)
                    names[pending.name] = pending.index  # type: ignore[index]
                    joints.append({"name": pending.name, "parent": pending.parent, "offset": None, "channels": None,
                                   "end_site": None, "line": pending.line + 1})
                stack.append(pending)
                pending = None
                t += 1
                continue
            if tok == "}":
                if not stack:
                    raise InputError(where(n), "unexpected '}': no joint is open")
                node = stack.pop()
                if node.offset is None:
                    raise InputError(where(n), f"'{node.name or 'End Site'}' (line {node.line + 1}) has no OFFSET")
                if node.is_end:
                    joints[node.parent]["end_site"] = node.offset
                else:
                    if node.channels is None:
                        raise InputError(where(n), f"joint '{node.name}' (line {node.line + 1}) has no CHANNELS")
                t += 1
                continue
            if tok == "OFFSET":
                if not stack:
                    raise InputError(where(n), "OFFSET outside a joint")
                node = stack[-1]
                if node.offset is not None:
                    raise InputError(where(n), f"a second OFFSET for '{node.name or 'End Site'}'")
                values = tokens[t + 1:t + 4]
                if len(values) != 3 or (len(tokens) > t + 4 and tokens[t + 4] != "}"):
                    got = len(tokens) - t - 1
                    raise InputError(where(n), f"OFFSET needs 3 numbers on its line, got {got}")
                offset = tuple(_number(v, where(n), f"OFFSET value {k + 1}") for k, v in enumerate(values))
                node.offset = offset  # type: ignore[assignment]
                if not node.is_end:
                    joints[node.index]["offset"] = offset
                t += 4
                continue
            if tok == "CHANNELS":
                if not stack or stack[-1].is_end:
                    raise InputError(where(n), "CHANNELS outside a joint (an End Site has none)")
                node = stack[-1]
                if node.offset is None:
                    raise InputError(where(n), f"joint '{node.name}': OFFSET must come before CHANNELS")
                if node.channels is not None:
                    raise InputError(where(n), f"a second CHANNELS for joint '{node.name}'")
                if t + 1 >= len(tokens):
                    raise InputError(where(n), "CHANNELS needs a count and the channel names")
                try:
                    count = int(tokens[t + 1])
                except ValueError:
                    raise InputError(where(n), f"CHANNELS count {tokens[t + 1][:40]!r} is not an integer") from None
                given = tokens[t + 2:]
                if count != len(given):
                    raise InputError(where(n), f"CHANNELS declares {count} channels for joint '{node.name}' but "
                                               f"names {len(given)}")
                for channel in given:
                    if channel not in CHANNELS:
                        raise InputError(where(n), f"unknown channel {channel[:40]!r} (known: {', '.join(CHANNELS)})")
                if len(set(given)) != len(given):
                    raise InputError(where(n), f"joint '{node.name}' lists a channel twice")
                node.channels = tuple(given)
                joints[node.index]["channels"] = node.channels
                t = len(tokens)
                continue
            raise InputError(where(n), f"unexpected {tok[:40]!r} in the hierarchy (expected ROOT, JOINT, End Site, "
                                       "OFFSET, CHANNELS, braces or MOTION)")
        n += 1

    # MOTION
    n = next_content(n + 1)
    if n >= len(lines):
        raise InputError(where(len(lines) - 1), "truncated file: expected 'Frames: N' after MOTION")
    tokens = lines[n].split()
    if len(tokens) != 2 or tokens[0] != "Frames:":
        raise InputError(where(n), f"expected 'Frames: N', got {lines[n].strip()[:40]!r}")
    try:
        frame_count = int(tokens[1])
    except ValueError:
        raise InputError(where(n), f"frame count {tokens[1][:40]!r} is not an integer") from None
    if frame_count < 0:
        raise InputError(where(n), f"frame count must not be negative, got {frame_count}")
    frames_line = n
    n = next_content(n + 1)
    if n >= len(lines):
        raise InputError(where(len(lines) - 1), "truncated file: expected 'Frame Time: SECONDS'")
    tokens = lines[n].split()
    if len(tokens) != 3 or tokens[:2] != ["Frame", "Time:"]:
        raise InputError(where(n), f"expected 'Frame Time: SECONDS', got {lines[n].strip()[:40]!r}")
    frame_time = _number(tokens[2], where(n), "frame time")
    if frame_time <= 0.0:
        raise InputError(where(n), f"frame time must be positive, got {tokens[2][:40]!r}")

    width = sum(len(j["channels"]) for j in joints)
    rows: list[list[float]] = []
    last = n
    for i in range(n + 1, len(lines)):
        tokens = lines[i].split()
        if not tokens:
            continue
        if len(rows) == frame_count:
            raise InputError(where(i), f"more frame lines than 'Frames: {frame_count}' (line {frames_line + 1}) "
                                       "declares")
        if len(tokens) != width:
            raise InputError(where(i), f"frame {len(rows) + 1} has {len(tokens)} values, the hierarchy declares "
                                       f"{width} channels")
        try:
            rows.append([float(v) for v in tokens])
        except ValueError:
            bad = next(k for k, v in enumerate(tokens) if not _is_float(v))
            raise InputError(where(i), f"frame {len(rows) + 1}, value {bad + 1} (column {_column(lines[i], bad)}): "
                                       f"{tokens[bad][:40]!r} is not a number") from None
        if not all(map(math.isfinite, rows[-1])):
            bad = next(k for k, v in enumerate(rows[-1]) if not math.isfinite(v))
            raise InputError(where(i), f"frame {len(rows)}, value {bad + 1} (column {_column(lines[i], bad)}): "
                                       f"{tokens[bad][:40]!r} is not a finite number")
        last = i
    if len(rows) != frame_count:
        raise InputError(where(last), f"truncated file: 'Frames: {frame_count}' (line {frames_line + 1}) but only "
                                      f"{len(rows)} frame lines")
    motion = np.array(rows, dtype=np.float64).reshape(frame_count, width)
    out = tuple(BvhJoint(j["name"], j["parent"], j["offset"], j["channels"], j["end_site"], j["line"]) for j in joints)
    return Bvh(out, frame_time, motion, source)


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _column(line: str, token_index: int) -> int:
    """1-based character column where the ``token_index``-th whitespace-separated token of ``line`` starts."""
    pos = 0
    for k, tok in enumerate(line.split()):
        pos = line.index(tok, pos)
        if k == token_index:
            return pos + 1
        pos += len(tok)
    return 0


def read_bvh(path: str | os.PathLike[str]) -> Bvh:
    """Read a BVH file (UTF-8 or ASCII). Every problem is an InputError naming the file and line."""
    path = Path(path)
    text = read_input_text(path)
    if "\x00" in text:
        line = text[:text.index("\x00")].count("\n") + 1
        raise InputError(f"{path}:{line}", "a NUL byte: not a BVH text file")
    return parse_bvh(text, str(path))


# ----------------------------------------------------------------------------------------------
# Writing.

def _fmt(value: float, precision: int | None) -> str:
    if precision is not None:
        text = f"{value:.{precision}f}"
        return text.lstrip("-") if float(text) == 0.0 else text  # no "-0.000000"
    # Shortest digits that read back to the same float, never in exponent notation (some readers
    # only take plain decimals).
    return np.format_float_positional(float(value), unique=True, trim="-")


def format_bvh(bvh: Bvh, precision: int | None = None) -> str:
    """The text of ``bvh``: tab-indented hierarchy, then one line per frame.

    ``precision``: decimals of every number (None: the shortest that reads back exactly, so
    :func:`parse_bvh` of the text gives the same arrays). Joints are written depth first,
    children in index order; the motion columns follow.
    """
    if not bvh.joints or bvh.joints[0].parent != -1 or any(j.parent < 0 for j in bvh.joints[1:]):
        raise ValueError("a BVH needs exactly one root, first")
    if any(not (0 <= j.parent < i) for i, j in enumerate(bvh.joints) if i):
        raise ValueError("joints must be listed parents first")
    if bvh.motion.ndim != 2 or bvh.motion.shape[1] != bvh.channel_count:
        raise ValueError(f"motion must be (F, {bvh.channel_count}), got {bvh.motion.shape}")
    if not (math.isfinite(bvh.frame_time) and bvh.frame_time > 0):
        raise ValueError(f"frame time must be positive, got {bvh.frame_time}")
    children: dict[int, list[int]] = {}
    for i, joint in enumerate(bvh.joints):
        children.setdefault(joint.parent, []).append(i)
    out = ["HIERARCHY"]
    order: list[int] = []

    def vec(v: tuple[float, float, float]) -> str:
        return " ".join(_fmt(x, precision) for x in v)

    # Depth first without recursion (a long chain must not hit Python's recursion limit).
    work: list[tuple[int, int, bool]] = [(0, 0, False)]
    while work:
        j, depth, closing = work.pop()
        joint = bvh.joints[j]
        pad = "\t" * depth
        if closing:
            if joint.end_site is not None:
                out.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {vec(joint.end_site)}", f"{pad}\t}}"])
            out.append(f"{pad}}}")
            continue
        order.append(j)
        out.append(f"{pad}{'ROOT' if joint.parent < 0 else 'JOINT'} {joint.name}")
        out.append(f"{pad}{{")
        out.append(f"{pad}\tOFFSET {vec(joint.offset)}")
        out.append(f"{pad}\tCHANNELS {len(joint.channels)}" + "".join(f" {c}" for c in joint.channels))
        work.append((j, depth, True))
        work.extend((child, depth + 1, False) for child in reversed(children.get(j, [])))
    columns = [c for j in order for c in bvh.columns(j)]
    out += ["MOTION", f"Frames: {bvh.frame_count}", f"Frame Time: {_fmt(bvh.frame_time, None)}"]
    motion = bvh.motion[:, columns]
    for row in motion:
        out.append(" ".join(_fmt(v, precision) for v in row))
    return "\n".join(out) + "\n"


def write_bvh(path: str | os.PathLike[str], bvh: Bvh, precision: int | None = None) -> None:
    """Write ``bvh`` to ``path`` atomically (:func:`format_bvh`)."""
    from pipeline.asset import write_text_atomically

    write_text_atomically(path, format_bvh(bvh, precision))
