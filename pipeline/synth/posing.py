"""Ground-truth posing of the virtual subject for any pose of :mod:`pipeline.specs.poses`.

The posed body is ``dual_quaternion(rest + correctives(pose), bone_transforms(pose))``: MakeHuman's
skeleton and skin weights, driven by the paper's Table 1 joint angles, plus smooth
pose-dependent correctives (muscle bulges, the olecranon, torso folds) that no skeleton-driven
skinning can express, so the Allen et al. pose-space displacements have something to learn.

Frames and units: metres, degrees in poses, radians nowhere in the public API. World axes are
the subject's (+Y up, +Z front, +X the subject's left).

Neutral pose
    A fixed set of bone rotations from MakeHuman's rest A-pose: each upper arm is turned at the
    shoulder (``upperarm01``) in its own vertical plane until it is horizontal (about 48 degrees),
    and each elbow (``lowerarm01``) is straightened about the rest flexion axis
    ``normalize(upper_arm x forearm)`` (about 43 degrees), so the arms point straight out to the
    sides, palms down (within about 11 degrees of roll, MakeHuman's own forearm twist). The torso,
    neck and legs stay at rest (upright). The zero pose (every angle 0) is the neutral pose.

Pose parameters (left side; degrees; each a rotation about an axis fixed in the parent segment's
neutral frame, right-hand rule, through the joint centre). In the neutral pose let ``d`` be the
unit direction of the left upper arm (shoulder centre to elbow centre; also the forearm's,
horizontal, ~+X) and ``up = +Y``:

- ``l_clavicle_elevation``: about ``+Z`` at the clavicle head; + lifts the lateral end (shrug).
- ``l_clavicle_protraction``: about ``-Y`` at the clavicle head; + moves the lateral end forward.
- ``l_shoulder_abduction``: about ``normalize(d x up)`` (~+Z) at the shoulder; + raises the arm
  (negative values lower it toward the body).
- ``l_shoulder_flexion``: about ``-Y`` at the shoulder; + swings the arm forward (+Z).
- ``l_shoulder_rotation``: about ``d`` at the shoulder; + is medial (internal) rotation.
- ``l_elbow_bend``: about ``e`` at the elbow; + flexes (the forearm swings forward).
- ``l_elbow_twist``: about ``-d`` at the elbow; + supinates (the palm turns forward, then up).
- ``l_wrist_flexion``: about ``normalize(d x palm)`` (~-Z) at the wrist; + flexes the hand toward
  the palm (negative values extend it).
- ``torso_twist``: about ``+Y``; + turns the chest to the subject's left.
- ``torso_lateral_flexion``: about ``-Z``; + bends to the subject's left.
- ``torso_flexion``: about ``+X``; + bends forward.

``e`` is the rest flexion axis carried into the neutral pose (nearly ``-Y``, so the elbow flexes
the forearm forward); ``palm`` is the neutral palm normal (out of the palm, nearly ``-Y``). The
shoulder is ``R = R_flexion R_abduction R_rotation`` (rotation about the humerus first; the arm's
direction is then at elevation ``abduction`` and azimuth ``flexion``), the clavicle
``R_protraction R_elevation``, the elbow ``R_bend R_twist``. Twists are spread over two bones so
the limb twists smoothly: ``shoulder_rotation`` half on ``upperarm01``, half on ``upperarm02``,
both about the line through the shoulder centre along ``d``; ``elbow_twist`` half on
``lowerarm01``, half on ``lowerarm02``, about the line through the elbow centre along ``d``. The
torso angles are spread evenly over ``spine04``, ``spine03``, ``spine02`` and ``spine01`` (a
quarter each, about each bone's head), each quarter ``R_twist R_lateral R_flexion``.

The right side mirrors the left: a right-side parameter's rotation is ``M R M`` with
``M = diag(-1, 1, 1)`` and ``R`` the left rotation for the same number, about the mirrored pivot,
so ``posed_points(mirror(pose))`` is the mirror image of ``posed_points(pose)``.

Correctives: see :func:`corrective_components`.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.core.rotations import matrix_to_quat, quat_from_axis_angle, quat_to_matrix
from pipeline.core.skinning import dual_quaternion
from pipeline.specs.poses import validated_pose
from pipeline.synth.subject import Subject, dominant_bones

Array = NDArray[np.float64]
MIRROR = np.diag([-1.0, 1.0, 1.0])
_UP = np.array([0.0, 1.0, 0.0])
SPINE = ("spine04", "spine03", "spine02", "spine01")

JOINT_CENTRES: tuple[str, ...] = (
    "spine05", "spine04", "spine03", "spine02", "spine01", "neck01", "head",
    *(f"{b}.{s}" for s in ("L", "R") for b in ("clavicle", "shoulder01", "upperarm01", "upperarm02",
                                               "lowerarm01", "lowerarm02", "wrist", "hand_tip")),
)
"""Keys of :func:`joint_centres`: bone names (their heads) plus ``hand_tip.{L,R}``, the tip of the
middle finger (tail of ``finger3-3``). ``spine05`` is the pelvis, ``upperarm01`` the shoulder
(glenohumeral) centre, ``lowerarm01`` the elbow, ``wrist`` the wrist; ``upperarm02`` and
``lowerarm02`` are MakeHuman's mid-limb twist joints."""

# Corrective amplitudes, metres, at the Table 1 extreme of the driving angle, and the angles (deg)
# at which each drive saturates.
BICEPS_M, OLECRANON_M = 0.012, 0.008
FOREARM_FLEX_M, FOREARM_EXT_M = 0.008, 0.006
DELTOID_M, PECTORAL_M = 0.010, 0.010
TORSO_LATERAL_M, TORSO_FRONT_M, TORSO_BACK_M = 0.012, 0.012, 0.008
ELBOW_FULL, WRIST_FLEX_FULL, WRIST_EXT_FULL, SHOULDER_FULL, TORSO_FULL = 130.0, 30.0, 45.0, 60.0, 30.0


def _smoothstep(x: Array | float) -> Array:
    """``3x^2 - 2x^3`` on [0, 1], 0 below, 1 above: C1, with zero slope at both ends."""
    t = np.clip(x, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _ramp(angle: float, full: float) -> float:
    """Drive of a one-sided corrective: 0 for ``angle <= 0``, 1 from ``full`` on, C1 in between."""
    return float(_smoothstep(angle / full))


def _wendland(r: Array) -> Array:
    """Wendland's C2 compactly supported bump ``(1 - r)^4 (4r + 1)``: 1 at r = 0, 0 for r >= 1."""
    t = np.clip(1.0 - r, 0.0, None)
    return t**4 * (4.0 * np.clip(r, 0.0, None) + 1.0)


def _rot(axis: Array, degrees: float) -> Array:
    """3x3 rotation by ``degrees`` about ``axis`` (right-hand rule); exactly the identity for 0."""
    return quat_to_matrix(quat_from_axis_angle(axis, np.radians(degrees)))


def _unit(v: Array) -> Array:
    """``v`` scaled to unit length."""
    return v / np.linalg.norm(v)


def _about(rotation: Array, pivot: Array) -> Array:
    """4x4 rigid transform rotating by ``rotation`` (3, 3) about the point ``pivot`` (3,)."""
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = pivot - rotation @ pivot
    return out


def _sparse(field: Array) -> tuple[NDArray[np.int64], Array]:
    """(V, 3) field -> (indices of its non-zero rows, those rows)."""
    idx = np.flatnonzero(np.any(field != 0.0, axis=1))
    return idx, field[idx]


@dataclass(frozen=True, eq=False)
class _Rig:
    """What posing needs of a subject, computed once per subject (see :func:`_rig`)."""

    neutral: Array  # (B, 4, 4) neutral world transforms relative to rest
    centres: Array  # (B, 3) neutral bone heads, metres
    arm_dir: Array  # d, left neutral upper-arm (= forearm) direction
    elbow_axis: Array  # e, left neutral elbow flexion axis
    palm: Array  # left neutral palm normal
    index: dict[str, int]
    hand_tip: tuple[int, Array]  # (finger3-3.L bone, its rest tail)
    mirror_bone: NDArray[np.int64]
    mirror_vertex: NDArray[np.int64]
    left_fields: dict[str, tuple[NDArray[np.int64], Array]]  # left-side unit-drive corrective fields
    torso_fields: dict[str, tuple[NDArray[np.int64], Array]]


def vertex_normals(points: Array, faces: NDArray[np.int64]) -> Array:
    """Area-weighted unit vertex normals (V, 3) of a closed mesh of triangles (F, 3) or quads (F, 4).

    A quad's area vector is half the cross product of its diagonals, which (unlike any fixed
    triangulation) is mirror-consistent: the mirror image of a quad gets the mirrored normal.
    Outward for faces listed counter-clockwise seen from outside.
    """
    corners = points[faces]
    if faces.shape[1] == 4:
        face_n = np.cross(corners[:, 2] - corners[:, 0], corners[:, 3] - corners[:, 1])
    else:
        face_n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(points)
    for k in range(faces.shape[1]):
        np.add.at(normals, faces[:, k], face_n)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def _symmetric(subject: Subject, field: Array) -> Array:
    """``(field + its mirror image) / 2``: exactly mirror-symmetric (V, 3) field."""
    return 0.5 * (field + field[subject.mirror] * np.array([-1.0, 1.0, 1.0]))


@functools.lru_cache(maxsize=16)
def _rig(subject: Subject) -> _Rig:
    """Neutral pose, anatomical axes and corrective fields of ``subject`` (cached per subject)."""
    index = {n: i for i, n in enumerate(subject.bone_names)}
    heads = subject.bone_heads
    n_bones = len(heads)
    shoulder, elbow, wrist = (heads[index[f"{b}.L"]] for b in ("upperarm01", "lowerarm01", "wrist"))
    u = _unit(elbow - shoulder)
    f = _unit(wrist - elbow)
    e_rest = _unit(np.cross(u, f))
    bend_rest = np.degrees(np.arccos(np.clip(u @ f, -1.0, 1.0)))
    d = _unit(np.array([u[0], 0.0, u[2]]))  # horizontal, in the upper arm's rest vertical plane
    lift = np.degrees(np.arccos(np.clip(u @ d, -1.0, 1.0)))
    r_shoulder = _rot(np.cross(u, d), lift)
    r_elbow = _rot(e_rest, -bend_rest)

    # Neutral world transforms: the left arm's two rotations, mirrored for the right.
    local = {
        index["upperarm01.L"]: _about(r_shoulder, shoulder),
        index["lowerarm01.L"]: _about(r_elbow, elbow),
    }
    flip = np.eye(4)
    flip[:3, :3] = MIRROR
    for b in list(local):
        local[int(subject.bone_mirror[b])] = flip @ local[b] @ flip
    neutral = np.empty((n_bones, 4, 4))
    for b, parent in enumerate(subject.bone_parents):
        base = neutral[parent] if parent >= 0 else np.eye(4)
        neutral[b] = base @ local[b] if b in local else base
    centres = np.einsum("bij,bj->bi", neutral[:, :3, :3], heads) + neutral[:, :3, 3]

    # Palm normal: the hand's thinnest principal axis, signed toward the side the fingers curl to.
    points = subject.rest_points
    hand_bones = {index["wrist.L"]}
    for b, parent in enumerate(subject.bone_parents):
        if parent in hand_bones:
            hand_bones.add(b)
    hand = points[np.isin(dominant_bones(subject), sorted(hand_bones))]
    _, vecs = np.linalg.eigh(np.cov((hand - hand.mean(axis=0)).T))
    palm_rest = vecs[:, 0]
    knuckles = np.mean([heads[index[f"finger{k}-1.L"]] for k in range(2, 6)], axis=0)
    tips = np.mean([subject.bone_tails[index[f"finger{k}-3.L"]] for k in range(2, 6)], axis=0)
    if palm_rest @ (tips - knuckles) < 0.0:
        palm_rest = -palm_rest
    wrist_rot = neutral[index["wrist.L"], :3, :3]
    palm = wrist_rot @ palm_rest
    elbow_axis = r_shoulder @ e_rest

    for a in (neutral, centres, d, elbow_axis, palm):
        a.setflags(write=False)
    return _Rig(
        neutral=neutral, centres=centres, arm_dir=d, elbow_axis=elbow_axis, palm=palm, index=index,
        hand_tip=(index["finger3-3.L"], subject.bone_tails[index["finger3-3.L"]]),
        mirror_bone=subject.bone_mirror, mirror_vertex=subject.mirror,
        left_fields=_left_fields(subject, index, u, f, palm_rest),
        torso_fields=_torso_fields(subject, index),
    )


def _scaled(field: Array, amplitude: float) -> Array:
    """``field`` scaled so its largest vertex offset is ``amplitude`` metres."""
    return field * (amplitude / np.max(np.linalg.norm(field, axis=1)))


def _segment_mask(subject: Subject, index: dict[str, int], bones: tuple[str, ...]) -> Array:
    """(V,) smooth mask of the body segment skinned to ``bones``: smoothstep of their summed skin
    weight from 0.5 (0 there and below, so vertices mostly on other bones stay still) to 0.9."""
    cols = [index[b] for b in bones]
    total = np.asarray(subject.weights[:, cols].sum(axis=1)).ravel()
    return _smoothstep((total - 0.5) / 0.4)


def _side_mask(points: Array, origin: Array, axis: Array, toward: Array, lo: float, hi: float) -> Array:
    """Smooth mask of the side of a limb facing ``toward``: smoothstep of the cosine between the
    vertex's radial direction about the line (``origin``, ``axis``) and ``toward``, from lo to hi."""
    rel = points - origin
    radial = rel - np.outer(rel @ axis, axis)
    cos = (radial @ toward) / np.maximum(np.linalg.norm(radial, axis=1), 1e-12)
    return _smoothstep((cos - lo) / (hi - lo))


def _left_fields(subject: Subject, index: dict[str, int], u: Array, f: Array,
                 palm_rest: Array) -> dict[str, tuple[NDArray[np.int64], Array]]:
    """Left-arm corrective fields in the rest frame at full drive, (V, 3) metres, sparse."""
    points = subject.rest_points
    heads = subject.bone_heads
    shoulder, elbow = heads[index["upperarm01.L"]], heads[index["lowerarm01.L"]]
    upper_len = np.linalg.norm(elbow - shoulder)
    targets = subject.muscle_targets
    normals = vertex_normals(points, subject.faces)
    out: dict[str, Array] = {}

    # Biceps: the upper-arm muscle target on the flexion (anterior) side, faded out toward the
    # armpit so the chest does not move with the elbow.
    anterior = _unit(f - (f @ u) * u)
    along = ((points - shoulder) @ u) / upper_len
    mask = (_side_mask(points, shoulder, u, anterior, -0.4, 0.6) * _smoothstep((along - 0.15) / 0.25)
            * _segment_mask(subject, index, ("upperarm01.L", "upperarm02.L", "lowerarm01.L")))
    out["biceps"] = _scaled(targets["l-upperarm-muscle-incr"] * mask[:, None], BICEPS_M)

    # Olecranon: a bump along the normal at the back of the elbow (the point the bent elbow
    # points to, u - f), compact support of 4 cm.
    tip_dir = _unit(u - f)
    near = np.flatnonzero(np.linalg.norm(points - elbow, axis=1) < 0.06)
    tip = points[near[np.argmax((points[near] - elbow) @ tip_dir)]]
    bump = _wendland(np.linalg.norm(points - tip, axis=1) / 0.04)
    out["olecranon"] = _scaled(normals * bump[:, None], OLECRANON_M)

    # Forearm: the forearm muscle target, palm side for flexion and back of the forearm for
    # extension (flexor and extensor groups).
    palm_side = _unit(palm_rest - (palm_rest @ f) * f)
    forearm = targets["l-lowerarm-muscle-incr"] * _segment_mask(
        subject, index, ("lowerarm01.L", "lowerarm02.L", "upperarm02.L"))[:, None]
    out["forearm_flexion"] = _scaled(forearm * _side_mask(points, elbow, f, palm_side, -0.4, 0.6)[:, None],
                                     FOREARM_FLEX_M)
    out["forearm_extension"] = _scaled(
        forearm * _side_mask(points, elbow, f, -palm_side, -0.4, 0.6)[:, None], FOREARM_EXT_M)

    # Deltoid and (left half of the) pectoral muscle targets.
    out["deltoid"] = _scaled(targets["l-upperarm-shoulder-muscle-incr"], DELTOID_M)
    left_half = _smoothstep((points[:, 0] + 0.02) / 0.04)  # left + right halves sum to 1
    out["pectoral"] = _scaled(targets["torso-muscle-pectoral-incr"] * left_half[:, None], PECTORAL_M)
    return {k: _sparse(v) for k, v in out.items()}


def _torso_fields(subject: Subject, index: dict[str, int]) -> dict[str, tuple[NDArray[np.int64], Array]]:
    """Torso fold fields in the rest frame at full drive, (V, 3) metres, sparse: bulges along the
    normal on the concave side, windowed in height around the bending spine joints."""
    points = subject.rest_points
    heads = subject.bone_heads
    normals = vertex_normals(points, subject.faces)
    spine = _segment_mask(subject, index, ("spine05", "spine04", "spine03", "spine02", "spine01"))
    axis_z = heads[index["spine03"], 2]
    horiz = np.stack([points[:, 0], points[:, 2] - axis_z], axis=1)
    radius = np.maximum(np.linalg.norm(horiz, axis=1), 1e-12)
    side, front = horiz[:, 0] / radius, horiz[:, 1] / radius

    def fold(y0: float, half_height: float, facing: Array, amplitude: float) -> Array:
        window = _wendland(np.abs(points[:, 1] - y0) / half_height)
        mask = window * _smoothstep((facing - 0.2) / 0.7) * spine
        return _scaled(normals * mask[:, None], amplitude)

    waist = heads[index["spine03"], 1]
    lower_back = heads[index["spine04"], 1]
    return {
        "lateral_left": _sparse(fold(waist, 0.12, side, TORSO_LATERAL_M)),
        "front": _sparse(_symmetric(subject, fold(waist, 0.10, front, TORSO_FRONT_M))),
        "back": _sparse(_symmetric(subject, fold(lower_back, 0.08, -front, TORSO_BACK_M))),
    }


def _side_rotations(rig: _Rig, pose: Mapping[str, float], s: str) -> dict[str, tuple[Array, Array]]:
    """Left-frame local rotations and pivots for one side's angles: bone -> (R (3, 3), pivot (3,))."""
    def a(name: str) -> float:
        return pose[f"{s}_{name}"]

    idx = rig.index
    d, e = rig.arm_dir, rig.elbow_axis
    down = -_UP
    shoulder = rig.centres[idx["upperarm01.L"]]
    elbow = rig.centres[idx["lowerarm01.L"]]
    wrist = rig.centres[idx["wrist.L"]]
    clavicle = rig.centres[idx["clavicle.L"]]
    abduction_axis = _unit(np.cross(d, _UP))
    wrist_axis = _unit(np.cross(d, rig.palm))
    half_rot = _rot(d, 0.5 * a("shoulder_rotation"))
    half_twist = _rot(-d, 0.5 * a("elbow_twist"))
    clavicle_rot = _rot(down, a("clavicle_protraction")) @ _rot(np.array([0.0, 0.0, 1.0]), a("clavicle_elevation"))
    swing = _rot(down, a("shoulder_flexion")) @ _rot(abduction_axis, a("shoulder_abduction"))
    return {
        "clavicle.L": (clavicle_rot, clavicle),
        "upperarm01.L": (swing @ half_rot, shoulder),
        "upperarm02.L": (half_rot, shoulder),
        "lowerarm01.L": (_rot(e, a("elbow_bend")) @ half_twist, elbow),
        "lowerarm02.L": (half_twist, elbow),
        "wrist.L": (_rot(wrist_axis, a("wrist_flexion")), wrist),
    }


def _local_transforms(rig: _Rig, pose: Mapping[str, float]) -> dict[int, Array]:
    """Bone index -> 4x4 local transform relative to neutral (in the neutral world frame)."""
    flip = np.eye(4)
    flip[:3, :3] = MIRROR
    local: dict[int, Array] = {}
    for s in ("l", "r"):
        for bone, (rotation, pivot) in _side_rotations(rig, pose, s).items():
            if np.array_equal(rotation, np.eye(3)):
                continue
            t = _about(rotation, pivot)
            b = rig.index[bone]
            if s == "r":
                t = flip @ t @ flip
                b = int(rig.mirror_bone[b])
            local[b] = t
    quarter = {k: 0.25 * pose[k] for k in ("torso_twist", "torso_lateral_flexion", "torso_flexion")}
    rotation = (_rot(_UP, quarter["torso_twist"])
                @ _rot(np.array([0.0, 0.0, -1.0]), quarter["torso_lateral_flexion"])
                @ _rot(np.array([1.0, 0.0, 0.0]), quarter["torso_flexion"]))
    if not np.array_equal(rotation, np.eye(3)):
        for bone in SPINE:
            b = rig.index[bone]
            local[b] = _about(rotation, rig.centres[b])
    return local


def mirrored_pose(pose: Mapping[str, float]) -> dict[str, float]:
    """The mirror-image pose: left and right angles swapped, torso twist and lateral flexion negated.

    ``posed_points(subject, mirrored_pose(p))[i]`` is ``posed_points(subject, p)[mirror[i]]`` with x
    negated. Validates ``pose`` (:class:`~pipeline.errors.InputError`).
    """
    out: dict[str, float] = {}
    for key, value in validated_pose(pose).items():
        if key.startswith(("l_", "r_")):
            out[{"l": "r", "r": "l"}[key[0]] + key[1:]] = value
        elif key in ("torso_twist", "torso_lateral_flexion"):
            out[key] = -value
        else:
            out[key] = value
    return out


def bone_transforms(subject: Subject, pose: Mapping[str, float]) -> Array:
    """World transforms of every bone relative to rest, (B, 4, 4) float64 (metres).

    Bone ``b`` moves a rest point ``p`` to ``T[b, :3, :3] @ p + T[b, :3, 3]``. The zero pose gives
    :func:`neutral_transforms`. Raises :class:`~pipeline.errors.InputError` for a bad pose.
    """
    pose = validated_pose(pose)
    rig = _rig(subject)
    local = _local_transforms(rig, pose)
    posed = np.empty_like(rig.neutral)  # relative to neutral
    for b, parent in enumerate(subject.bone_parents):
        base = posed[parent] if parent >= 0 else np.eye(4)
        posed[b] = base @ local[b] if b in local else base
    return posed @ rig.neutral


def neutral_transforms(subject: Subject) -> Array:
    """The neutral pose's world transforms relative to rest, (B, 4, 4) float64, read-only."""
    return _rig(subject).neutral


def joint_centres(subject: Subject, pose: Mapping[str, float]) -> dict[str, Array]:
    """Posed joint centres, name -> (3,) float64 metres, for the names in :data:`JOINT_CENTRES`."""
    transforms = bone_transforms(subject, pose)
    rig = _rig(subject)
    out: dict[str, Array] = {}
    for name in JOINT_CENTRES:
        if name.startswith("hand_tip."):
            b, point = rig.hand_tip
            if name.endswith(".R"):
                b, point = int(rig.mirror_bone[b]), point * np.array([-1.0, 1.0, 1.0])
        else:
            b = rig.index[name]
            point = subject.bone_heads[b]
        out[name] = transforms[b, :3, :3] @ point + transforms[b, :3, 3]
    return out


def corrective_components(subject: Subject, pose: Mapping[str, float]) -> dict[str, Array]:
    """Each pose corrective on its own, name -> (V, 3) float64 rest-frame offsets, metres.

    Every component is ``drive(angles) * field``: the field is fixed on the rest mesh, the drive a
    C1 function of one or two angles that is 0 (with zero slope) at the neutral pose and saturates
    at 1 at the Table 1 extreme; the amplitudes below are the largest vertex offsets at drive 1.

    - ``{l,r}_biceps``: MakeHuman ``l-upperarm-muscle-incr`` on the anterior half of the upper arm;
      drive ``smoothstep(elbow_bend / 130)``; 12 mm.
    - ``{l,r}_olecranon``: a Wendland bump (radius 4 cm) along the normal at the back of the elbow;
      drive ``smoothstep(elbow_bend / 130)``; 8 mm.
    - ``{l,r}_forearm``: ``l-lowerarm-muscle-incr`` on the palm side, drive
      ``smoothstep(wrist_flexion / 30)``, 8 mm; plus on the back of the forearm, drive
      ``smoothstep(-wrist_flexion / 45)``, 6 mm.
    - ``{l,r}_deltoid``: ``l-upperarm-shoulder-muscle-incr``; drive
      ``1 - (1 - smoothstep(abduction / 60)) (1 - 0.6 smoothstep(|flexion| / 60))``; 10 mm.
    - ``{l,r}_pectoral``: that side's half of ``torso-muscle-pectoral-incr``; drive
      ``1 - (1 - smoothstep(flexion / 60)) (1 - 0.7 smoothstep(-abduction / 60))``; 10 mm.
    - ``torso_lateral``: a bulge along the normal on the concave flank at the waist (spine03 height,
      +-12 cm); drive ``smoothstep(|torso_lateral_flexion| / 30)``, left flank for +, right for -;
      12 mm.
    - ``torso_flexion``: a belly bulge at the waist (+-10 cm) for +, drive ``smoothstep(torso_flexion
      / 30)``, 12 mm; a lower-back bulge (spine04 height, +-8 cm) for -, ``smoothstep(-torso_flexion
      / 30)``, 8 mm.

    The right side's components are the mirror images of the left's for the right's angles.
    """
    pose = validated_pose(pose)
    rig = _rig(subject)
    n = len(subject.rest_points)
    out: dict[str, Array] = {}
    for name, mirrored, drive, (idx, val) in _corrective_terms(rig, pose):
        field = out.setdefault(name, np.zeros((n, 3)))
        if drive != 0.0:
            _accumulate(field, rig, mirrored, drive, idx, val)
    return out


def _accumulate(field: Array, rig: _Rig, mirrored: bool, drive: float, idx: NDArray[np.int64],
                val: Array) -> None:
    """``field += drive * f`` for the sparse field ``f``, or its mirror image ``M f[mirror]``."""
    if mirrored:
        field[rig.mirror_vertex[idx]] += drive * val * np.array([-1.0, 1.0, 1.0])
    else:
        field[idx] += drive * val


def _corrective_terms(rig: _Rig, pose: Mapping[str, float]
                      ) -> list[tuple[str, bool, float, tuple[NDArray[np.int64], Array]]]:
    """(component, mirrored, drive, sparse left/torso field) for every corrective term of a pose."""
    terms: list[tuple[str, bool, float, tuple[NDArray[np.int64], Array]]] = []
    lf = rig.left_fields
    for s in ("l", "r"):
        mirrored = s == "r"
        bend = _ramp(pose[f"{s}_elbow_bend"], ELBOW_FULL)
        wrist = pose[f"{s}_wrist_flexion"]
        abd, flex = pose[f"{s}_shoulder_abduction"], pose[f"{s}_shoulder_flexion"]
        deltoid = 1.0 - (1.0 - _ramp(abd, SHOULDER_FULL)) * (1.0 - 0.6 * _ramp(abs(flex), SHOULDER_FULL))
        pectoral = 1.0 - (1.0 - _ramp(flex, SHOULDER_FULL)) * (1.0 - 0.7 * _ramp(-abd, SHOULDER_FULL))
        terms += [
            (f"{s}_biceps", mirrored, bend, lf["biceps"]),
            (f"{s}_olecranon", mirrored, bend, lf["olecranon"]),
            (f"{s}_forearm", mirrored, _ramp(wrist, WRIST_FLEX_FULL), lf["forearm_flexion"]),
            (f"{s}_forearm", mirrored, _ramp(-wrist, WRIST_EXT_FULL), lf["forearm_extension"]),
            (f"{s}_deltoid", mirrored, deltoid, lf["deltoid"]),
            (f"{s}_pectoral", mirrored, pectoral, lf["pectoral"]),
        ]
    tf = rig.torso_fields
    lateral, flexion = pose["torso_lateral_flexion"], pose["torso_flexion"]
    terms += [
        ("torso_lateral", False, _ramp(lateral, TORSO_FULL), tf["lateral_left"]),
        ("torso_lateral", True, _ramp(-lateral, TORSO_FULL), tf["lateral_left"]),
        ("torso_flexion", False, _ramp(flexion, TORSO_FULL), tf["front"]),
        ("torso_flexion", False, _ramp(-flexion, TORSO_FULL), tf["back"]),
    ]
    return terms


def correctives(subject: Subject, pose: Mapping[str, float]) -> Array:
    """Sum of :func:`corrective_components`, (V, 3) float64 rest-frame offsets, metres.

    Exactly 0 at the neutral pose, smooth (C1) in the angles, non-zero only near the driving joints.
    """
    pose = validated_pose(pose)
    rig = _rig(subject)
    out = np.zeros((len(subject.rest_points), 3))
    for _, mirrored, drive, (idx, val) in _corrective_terms(rig, pose):
        if drive != 0.0:
            _accumulate(out, rig, mirrored, drive, idx, val)
    return out


def posed_points(subject: Subject, pose: Mapping[str, float]) -> Array:
    """The ground-truth posed body, (V, 3) float64 metres: DQS of ``rest + correctives`` (Kavan 2007).

    Raises :class:`~pipeline.errors.InputError` for an unknown pose parameter or a non-finite angle.
    """
    transforms = bone_transforms(subject, pose)
    rest = subject.rest_points + correctives(subject, pose)
    return dual_quaternion(rest, subject.weights, matrix_to_quat(transforms[:, :3, :3]), transforms[:, :3, 3])
