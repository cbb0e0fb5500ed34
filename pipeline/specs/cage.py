"""The control-cage template: rings of control points in joint frames, joined into quads (§4.1, Fig. 3b).

``assets_templates/upper_body/cage.toml`` (format: ``docs/cage-format.md``) declares the rings (a frame of one joint
or blended halfway between two, a centre between joints of the skeleton, a direction per point), the bands of quads
that join them, the caps that close them, the cage's open boundaries and each face's data sets. Rings, bands and
caps on the subject's left (``side = "left"``) are mirrored through ``x -> -x`` into the right side.
:func:`load_cage` parses and validates it into a frozen :class:`CageSpec`: the control points in a fixed order,
the all-quad faces, the point and face mirror maps and the face tags. Every problem is an
:class:`~pipeline.errors.InputError` naming the file and the ring, band or cap.

:func:`bind_rings` places the rings on a solved skeleton (bind-pose world frames), the input of
:func:`pipeline.core.cage.fit_ring_sizes`; :meth:`CageSpec.influences` gives the UsdSkel joint indices and weights.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.core.rotations import matrix_to_quat, quat_slerp, quat_to_matrix
from pipeline.errors import InputError
from pipeline.specs.templates import UPPER_BODY_DIR, read_toml

CAGE_TEMPLATE = UPPER_BODY_DIR / "cage.toml"
CAGE_FORMAT = 1
SIDES = ("centre", "left")
DATASETS = ("arm", "shoulder", "torso")
"""The data sets a face can belong to (``pipeline.specs.poses.DATASETS`` without the reference)."""

_TOP_KEYS = {"format", "boundaries", "rings", "bands", "caps"}
_RING_KEYS = {"name", "side", "frame", "from", "to", "t", "axis", "radius", "points"}
_POINT_KEYS = {"name", "dir", "frame"}
_BAND_KEYS = {"side", "from", "to", "skip", "datasets"}
_CAP_KEYS = {"side", "ring", "datasets"}
_MIRROR_TOL = 1e-6


def mirror_joint(name: str) -> str:
    """The joint on the other side (``l_x`` <-> ``r_x``); a joint on the sagittal plane is its own mirror."""
    if name.startswith("l_"):
        return "r_" + name[2:]
    if name.startswith("r_"):
        return "l_" + name[2:]
    return name


@dataclass(frozen=True)
class CageRing:
    """One ring as placed: ``frame`` one or two joint names (two: blended halfway), the centre ``lerp(from, to, t)``
    of the joints' bind positions (a tuple of several joints means their mean), ``axis`` its normal in the frame,
    ``radius`` the fallback distance (metres), and its control points' indices in ring order."""

    name: str
    side: str  # "centre", "left" or "right"
    frame: tuple[str, ...]
    from_joints: tuple[str, ...]
    to_joints: tuple[str, ...]
    t: float
    axis: tuple[float, float, float]
    radius: float
    points: tuple[int, ...]


@dataclass(frozen=True)
class CageSpec:
    """A validated cage template.

    Points are ordered ring by ring in file order, each left ring followed by its mirror; faces band by band (and
    cap by cap) in file order, each left band's quads followed by their mirrors. ``point_frames[i]`` is one joint
    or two (blended halfway); ``point_dirs`` ``(N, 3)`` unit directions in the ring's frame (reference pose).
    ``faces`` ``(F, 4)`` wound outwards; ``face_datasets[f]`` the sorted data sets of face ``f``;
    ``point_mirror`` ``(N,)`` and ``face_mirror`` ``(F,)`` involutions; ``boundaries`` the open rings.
    """

    path: Path
    rings: tuple[CageRing, ...]
    point_names: tuple[str, ...]  # "ring.point"
    point_ring: NDArray[np.int64]
    point_frames: tuple[tuple[str, ...], ...]
    point_dirs: NDArray[np.float64]
    faces: NDArray[np.int64]
    face_datasets: tuple[tuple[str, ...], ...]
    point_mirror: NDArray[np.int64]
    face_mirror: NDArray[np.int64]
    boundaries: tuple[str, ...]

    @property
    def n_points(self) -> int:
        return len(self.point_names)

    def joints_used(self) -> tuple[str, ...]:
        """Every joint a ring frame, a point frame or a ring centre names."""
        names = {j for f in self.point_frames for j in f}
        for r in self.rings:
            names.update(r.frame, r.from_joints, r.to_joints)
        return tuple(sorted(names))

    def influences(self, joint_names: Sequence[str]) -> tuple[NDArray[np.int32], NDArray[np.float32]]:
        """UsdSkel influences ``(N, 2)`` per point: one joint at weight 1 (padded with joint 0 at weight 0, as
        ``UsdSkel.ResizeInfluences`` pads) or two joints at 0.5, indices ascending (UsdSkel's DQS pivot is the first
        of equal weights; ours is the lowest index: the same joint)."""
        index = _joint_index(joint_names, self.joints_used(), self.path)
        idx = np.zeros((self.n_points, 2), dtype=np.int32)
        w = np.zeros((self.n_points, 2), dtype=np.float32)
        for i, frame in enumerate(self.point_frames):
            if len(frame) == 1:
                idx[i] = (index[frame[0]], 0)
                w[i] = (1.0, 0.0)
            else:
                idx[i] = sorted(index[j] for j in frame)
                w[i] = (0.5, 0.5)
        return idx, w


def _joint_index(joint_names: Sequence[str], needed: Sequence[str], path: Path) -> dict[str, int]:
    """Base joint name -> index in ``joint_names`` (which may be UsdSkel paths ``a/b/c``)."""
    index = {str(n).rsplit("/", 1)[-1]: k for k, n in enumerate(joint_names)}
    missing = [j for j in needed if j not in index]
    if missing:
        raise InputError(path, f"the skeleton has no joint '{missing[0]}' (cage frames need {', '.join(missing)})")
    return index


# ----------------------------------------------------------------------------------------------
# parsing


def _unknown(entry: Mapping[str, Any], allowed: set[str], where: str) -> None:
    extra = sorted(set(entry) - allowed)
    if extra:
        raise InputError(where, f"unknown key '{extra[0]}' (known: {', '.join(sorted(allowed))})")


def _vector(value: Any, where: str, key: str, unit: bool = False) -> tuple[float, float, float]:
    if not (isinstance(value, list) and len(value) == 3 and all(isinstance(v, int | float) for v in value)):
        raise InputError(where, f"{key} must be a list of 3 numbers, got {value!r}")
    v = np.asarray(value, dtype=np.float64)
    if unit:
        norm = float(np.linalg.norm(v))
        if norm < 1e-9:
            raise InputError(where, f"{key} must not be zero")
        v = v / norm
    return (float(v[0]), float(v[1]), float(v[2]))


def _joints(value: Any, where: str, key: str, most: int | None = None) -> tuple[str, ...]:
    names = [value] if isinstance(value, str) else value
    if not (isinstance(names, list) and names and all(isinstance(n, str) and n.isidentifier() for n in names)):
        raise InputError(where, f"{key} must be a joint name or a list of joint names, got {value!r}")
    if most is not None and len(names) > most:
        raise InputError(where, f"{key} names {len(names)} joints; a frame is one joint or two blended halfway")
    if len(set(names)) != len(names):
        raise InputError(where, f"{key} names a joint twice: {names}")
    return tuple(names)


def _side(entry: Mapping[str, Any], where: str) -> str:
    side = entry.get("side", "centre")
    if side not in SIDES:
        raise InputError(where, f"side must be one of {', '.join(SIDES)}, got {side!r}")
    return side


def _datasets(entry: Mapping[str, Any], where: str) -> tuple[str, ...]:
    value = entry.get("datasets")
    if not (isinstance(value, list) and value and all(v in DATASETS for v in value)) or len(set(value)) != len(value):
        raise InputError(where, f"datasets must be a non-empty list of distinct {', '.join(DATASETS)}, got {value!r}")
    return tuple(sorted(value))


@dataclass
class _Builder:
    path: Path
    names: list[str]
    ring_of: list[int]
    frames: list[tuple[str, ...]]
    dirs: list[tuple[float, float, float]]
    rings: list[CageRing]
    ring_index: dict[str, int]

    def point(self, ref: str, where: str) -> int:
        if ref not in self.names:
            raise InputError(where, f"no control point '{ref}' (write 'ring.point')")
        return self.names.index(ref)

    def loop(self, value: Any, where: str, key: str) -> list[int]:
        if isinstance(value, str):
            if value not in self.ring_index:
                raise InputError(where, f"{key}: no ring named '{value}'")
            return list(self.rings[self.ring_index[value]].points)
        if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
            return [self.point(v, where) for v in value]
        raise InputError(where, f"{key} must be a ring name or a list of 'ring.point' names, got {value!r}")


def _add_ring(b: _Builder, entry: Mapping[str, Any], where: str, side: str, mirrored: bool) -> None:
    flip = mirror_joint if mirrored else (lambda j: j)
    name = str(entry["name"])
    if mirrored:
        name = mirror_joint(name)
    if name in b.ring_index:
        raise InputError(where, f"ring '{name}' is declared twice")
    frame = tuple(flip(j) for j in _joints(entry.get("frame"), where, "frame", most=2))
    from_j = tuple(flip(j) for j in _joints(entry.get("from"), where, "from"))
    to_j = tuple(flip(j) for j in _joints(entry.get("to"), where, "to"))
    t = entry.get("t")
    radius = entry.get("radius")
    if not isinstance(t, int | float):
        raise InputError(where, f"t must be a number, got {t!r}")
    if not isinstance(radius, int | float) or radius <= 0:
        raise InputError(where, f"radius must be a positive number of metres, got {radius!r}")
    axis = _vector(entry.get("axis"), where, "axis", unit=True)
    m = np.array([-1.0, 1.0, 1.0]) if mirrored else np.ones(3)
    if mirrored:
        axis = (-axis[0], axis[1], axis[2])
    points = entry.get("points")
    if not isinstance(points, list) or len(points) < 3:
        raise InputError(where, "points must be a list of at least 3 {name, dir} tables")
    first = len(b.names)
    seen: set[str] = set()
    for k, p in enumerate(points):
        pw = f"{where}.points[{k}]"
        if not isinstance(p, dict):
            raise InputError(pw, "expected a table {name, dir[, frame]}")
        _unknown(p, _POINT_KEYS, pw)
        pname = p.get("name")
        if not isinstance(pname, str) or not pname.isidentifier() or pname in seen:
            raise InputError(pw, f"point name must be a unique identifier within the ring, got {pname!r}")
        seen.add(pname)
        d = np.asarray(_vector(p.get("dir"), pw, "dir", unit=True)) * m
        pframe = tuple(flip(j) for j in _joints(p["frame"], pw, "frame", most=2)) if "frame" in p else frame
        b.names.append(f"{name}.{pname}")
        b.ring_of.append(len(b.rings))
        b.frames.append(pframe)
        b.dirs.append((float(d[0]), float(d[1]), float(d[2])))
    ring = CageRing(name, "right" if mirrored else side, frame, from_j, to_j, float(t), axis, float(radius),
                    tuple(range(first, len(b.names))))
    b.ring_index[name] = len(b.rings)
    b.rings.append(ring)


def _point_mirror(b: _Builder) -> NDArray[np.int64]:
    """Mirror of each point: the same point of the mirrored ring; in a centre ring, the point with the mirrored
    direction (whose frame must be the mirrored frame)."""
    n = len(b.names)
    out = np.full(n, -1, dtype=np.int64)
    dirs = np.asarray(b.dirs)
    for i, ref in enumerate(b.names):
        ring = b.rings[b.ring_of[i]]
        if ring.side != "centre":
            ring_name, point = ref.split(".", 1)
            out[i] = b.names.index(f"{mirror_joint(ring_name)}.{point}")
            continue
        target = dirs[i] * np.array([-1.0, 1.0, 1.0])
        members = np.asarray(ring.points)
        near = members[np.linalg.norm(dirs[members] - target, axis=1) < _MIRROR_TOL]
        if len(near) != 1:
            raise InputError(b.path, f"point '{ref}' of centre ring '{ring.name}' has no mirror image: the ring needs "
                                     f"exactly one point with dir {np.round(target, 6).tolist()}")
        j = int(near[0])
        if tuple(sorted(mirror_joint(f) for f in b.frames[i])) != tuple(sorted(b.frames[j])):
            raise InputError(b.path, f"point '{ref}' (frame {list(b.frames[i])}) and its mirror image "
                                     f"'{b.names[j]}' (frame {list(b.frames[j])}) must have mirrored frames")
        out[i] = j
    return out


def _band_faces(b: _Builder, entry: Mapping[str, Any], where: str) -> list[list[int]]:
    lo = b.loop(entry.get("from"), where, "from")
    hi = b.loop(entry.get("to"), where, "to")
    if len(lo) != len(hi):
        raise InputError(where, f"from has {len(lo)} points and to has {len(hi)}; a band joins equal loops")
    skip = entry.get("skip", [])
    if not (isinstance(skip, list) and all(isinstance(k, int) and 0 <= k < len(lo) for k in skip)):
        raise InputError(where, f"skip must be a list of quad numbers in [0, {len(lo)}), got {skip!r}")
    n = len(lo)
    return [[lo[k], lo[(k + 1) % n], hi[(k + 1) % n], hi[k]] for k in range(n) if k not in skip]


def load_cage(path: Path = CAGE_TEMPLATE) -> CageSpec:
    """Parse and validate a cage template (``docs/cage-format.md``) into a :class:`CageSpec`."""
    from pipeline.core.cage import face_mirror_map
    from pipeline.core.subdivision import Subdivision

    path = Path(path)
    doc = read_toml(path)
    _unknown(doc, _TOP_KEYS, str(path))
    if doc.get("format") != CAGE_FORMAT:
        raise InputError(f"{path}: format", f"expected format = {CAGE_FORMAT}, got {doc.get('format')!r}")
    b = _Builder(path, [], [], [], [], [], {})
    rings = doc.get("rings")
    if not isinstance(rings, list) or not rings:
        raise InputError(f"{path}: rings", "expected a non-empty [[rings]] array")
    for i, entry in enumerate(rings):
        where = f"{path}: rings[{i}]"
        if not isinstance(entry, dict):
            raise InputError(where, "expected a table")
        _unknown(entry, _RING_KEYS, where)
        if not isinstance(entry.get("name"), str) or not entry["name"].isidentifier():
            raise InputError(where, f"ring name must be an identifier, got {entry.get('name')!r}")
        side = _side(entry, where)
        if side == "left" and not entry["name"].startswith("l_"):
            raise InputError(where, f"left ring '{entry['name']}' must be named l_... (its mirror is r_...)")
        _add_ring(b, entry, where, side, mirrored=False)
        if side == "left":
            _add_ring(b, entry, where, side, mirrored=True)
    point_mirror = _point_mirror(b)

    faces: list[list[int]] = []
    tags: list[tuple[str, ...]] = []

    def mirrored(quads: list[list[int]]) -> list[list[int]]:
        return [[int(point_mirror[v]) for v in reversed(q)] for q in quads]

    for key in ("bands", "caps"):
        entries = doc.get(key, [])
        if not isinstance(entries, list):
            raise InputError(f"{path}: {key}", f"expected a [[{key}]] array")
        for i, entry in enumerate(entries):
            where = f"{path}: {key}[{i}]"
            if not isinstance(entry, dict):
                raise InputError(where, "expected a table")
            _unknown(entry, _BAND_KEYS if key == "bands" else _CAP_KEYS, where)
            datasets = _datasets(entry, where)
            if key == "bands":
                quads = _band_faces(b, entry, where)
            else:
                loop = b.loop(entry.get("ring"), where, "ring")
                if len(loop) != 4:
                    raise InputError(where, f"a cap closes a 4-point ring with one quad; this ring has {len(loop)}")
                # Wind the cap against the band that reaches the ring: it must use the ring's edges the other way.
                used = {(q[k], q[(k + 1) % 4]) for q in faces for k in range(4)}
                quads = [loop[::-1] if (loop[0], loop[1]) in used else loop]
            faces.extend(quads)
            tags.extend([datasets] * len(quads))
            if _side(entry, where) == "left":
                faces.extend(mirrored(quads))
                tags.extend([datasets] * len(quads))

    boundaries = doc.get("boundaries", [])
    if not (isinstance(boundaries, list) and all(isinstance(r, str) and r in b.ring_index for r in boundaries)):
        raise InputError(f"{path}: boundaries", f"expected a list of ring names, got {boundaries!r}")
    quads = np.asarray(faces, dtype=np.int64)
    try:
        Subdivision(np.full(len(quads), 4), quads.ravel(), len(b.names))
    except ValueError as exc:
        raise InputError(path, f"the cage is not a valid manifold: {exc}") from None
    _check_boundaries(path, quads, b, boundaries)
    try:
        face_mirror = face_mirror_map(quads, point_mirror)
    except ValueError as exc:
        raise InputError(path, f"the cage is not mirror-symmetric: {exc}") from None
    return CageSpec(path, tuple(b.rings), tuple(b.names), np.asarray(b.ring_of, dtype=np.int64), tuple(b.frames),
                    np.asarray(b.dirs, dtype=np.float64), quads, tuple(tags), point_mirror, face_mirror,
                    tuple(boundaries))


def boundary_edges(faces: NDArray[np.int64]) -> set[tuple[int, int]]:
    """Edges ``(a, b)``, ``a < b``, that belong to exactly one quad of ``faces (F, 4)``."""
    edges = np.sort(np.stack([faces, np.roll(faces, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    return {(int(a), int(c)) for a, c in uniq[count == 1]}


def _check_boundaries(path: Path, faces: NDArray[np.int64], b: _Builder, boundaries: Sequence[str]) -> None:
    declared: set[tuple[int, int]] = set()
    for name in boundaries:
        pts = b.rings[b.ring_index[name]].points
        declared.update(tuple(sorted((pts[k], pts[(k + 1) % len(pts)]))) for k in range(len(pts)))
    actual = boundary_edges(faces)
    if actual != declared:
        extra = sorted(actual - declared)
        missing = sorted(declared - actual)
        edge = extra[0] if extra else missing[0]
        what = "is open but not declared in boundaries" if extra else "is declared open but has two faces"
        raise InputError(f"{path}: boundaries", f"edge {b.names[edge[0]]}-{b.names[edge[1]]} {what}")


# ----------------------------------------------------------------------------------------------
# placing the rings on a skeleton


@dataclass(frozen=True)
class BoundRings:
    """The rings on a skeleton in its bind pose: ``centres (R, 3)`` metres, ``axes (R, 3)`` unit world normals,
    ``directions (N, 3)`` unit world directions of the points, ``recentre (R, 3)`` which centre components the scan
    may move (x stays 0 on centre rings, which lie on the sagittal plane)."""

    centres: NDArray[np.float64]
    axes: NDArray[np.float64]
    directions: NDArray[np.float64]
    recentre: NDArray[np.float64]
    radius: NDArray[np.float64]


def frame_rotation(frame: Sequence[str], index: Mapping[str, int], frames: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(3, 3)`` rotation of a point frame in world frames ``(J, 4, 4)``: one joint's, or the half-way slerp."""
    if len(frame) == 1:
        return frames[index[frame[0]], :3, :3]
    qa, qb = (matrix_to_quat(frames[index[j], :3, :3]) for j in frame)
    return quat_to_matrix(quat_slerp(qa, qb, 0.5))


def bind_rings(spec: CageSpec, joint_names: Sequence[str], bind: NDArray[np.float64]) -> BoundRings:
    """Place ``spec``'s rings on a skeleton whose joints ``joint_names`` have bind world frames ``bind (J, 4, 4)``."""
    index = _joint_index(joint_names, spec.joints_used(), spec.path)
    pos = bind[:, :3, 3]
    centres, axes, recentre, radius = [], [], [], []
    directions = np.empty_like(spec.point_dirs)
    for ring in spec.rings:
        a = pos[[index[j] for j in ring.from_joints]].mean(axis=0)
        c = pos[[index[j] for j in ring.to_joints]].mean(axis=0)
        rot = frame_rotation(ring.frame, index, bind)
        centre = a + ring.t * (c - a)
        if ring.side == "centre":
            centre[0] = 0.0  # on the sagittal plane, the mirror plane of the cage
        centres.append(centre)
        axes.append(rot @ np.asarray(ring.axis))
        recentre.append((0.0, 1.0, 1.0) if ring.side == "centre" else (1.0, 1.0, 1.0))
        radius.append(ring.radius)
        directions[list(ring.points)] = spec.point_dirs[list(ring.points)] @ rot.T
    return BoundRings(np.asarray(centres), np.asarray(axes), directions, np.asarray(recentre), np.asarray(radius))
