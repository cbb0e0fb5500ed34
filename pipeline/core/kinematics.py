"""The skeleton's kinematic model: parameter layout, forward kinematics, analytic Jacobian (§3, Table 2).

Pure numpy. A *model* (:func:`kinematic_model`) fixes the layout of three parameter blocks:

* **per-scan pose** ``q_i``, a vector of ``P`` entries per scan: the base translation (3, metres),
  the base rotation (3), each rotating ``quaternion`` joint's rotation (3) and each rotating
  ``axis`` joint's angle (1, radians), in joint order;
* **global kinematics** ``k``, ``K`` entries: each solved bone translation (3, metres, in the
  parent's frame), then each solved axis direction (2, radians: latitude and longitude on a sphere
  whose pole is perpendicular to the default axis, so the default sits at (0, 0), far from the
  pole). A mirrored joint (``SkeletonJoint.mirror``) shares its original's entries: its
  translation is ``M t`` and its axis ``-M a`` with ``M = diag(-1, 1, 1)``;
* **local marker positions** ``m``, ``(M, 3)`` metres, each marker in its joint's frame.

Rotations (the base and quaternion joints) are **rotation-vector increments on a chart**: the
joint's rotation is ``chart @ exp(w)`` with ``chart (3, 3)`` a rotation kept beside the
parameters and ``w (3,)`` radians. A solver re-centres the chart after each step (``w`` back to
0), so it never meets the exp map's singularity at ``|w| = pi`` and needs no unit-norm constraint;
the Jacobian (:func:`marker_jacobian`) is exact for any ``w`` through SO(3)'s right Jacobian. The
natural form, quaternions ``(w, x, y, z)`` with ``w >= 0`` (:class:`Poses`), is what callers see.

Frames: joint ``j``'s world frame is ``W_j = W_parent(j) Trans(t_j) Rot(L_j)`` with ``t_j`` its bone
translation and ``L_j`` its local rotation; the base is ``Trans(base translation) Rot(base
rotation)``. A marker on joint ``j`` with local position ``m`` is at ``c(m; q, k) = p_j + R_j m``.

**Skin-blended markers** (an extension of the paper's model, docs/design.md): a marker may also follow the joints
next to its own, as a point of skin would: its *influences* (:func:`skin_influences`) are its joint ``j``, ``j``'s
parent, ``j``'s children (not ``end`` joints, which add no rotation) and any joints the template says its skin also
follows (the clavicle's skin takes some of the lower spine's bend), and it carries a weight ``w_k`` in [0, 1] on
each of them but its own (which gets ``1 - sum w_k``). Influence ``k`` moves the marker's rest point ``p = r_j + m``
(``r`` the joints' origins with every rotation zero, the reference scan's layout) rigidly, ``A_k(p) = p_k + R_k (p -
r_k)``, and the marker is the dual-quaternion blend of those motions (:mod:`pipeline.core.dualquat`): so skin that
lags its joint's rotation (the shoulder cap), turns with a share of a limb's twist (the forearm near the elbow) or
bends with the spine on both sides of a joint (the waist) is modelled, not averaged into the joint centre. All
weights zero is the paper's rigid marker; :attr:`Params.blend` None means every marker is rigid.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from pipeline.core.dualquat import PointBlend, blend_points, blended_points
from pipeline.core.rotations import cross3, matrix_to_quat, quat_to_matrix

if TYPE_CHECKING:
    from pipeline.specs.skeleton import SkeletonSpec

Array = NDArray[np.float64]
MIRROR = np.diag([-1.0, 1.0, 1.0])
"""The mirror through the sagittal plane, x -> -x."""
BASE_TRANSLATION = slice(0, 3)
"""Where the base translation sits in every pose vector."""


def skew(v: Array) -> Array:
    """Cross-product matrices ``[v]x (..., 3, 3)`` of ``v (..., 3)``: ``[v]x u = v x u``."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([z, -w, y, w, z, -x, -y, x, z], axis=-1).reshape((*v.shape[:-1], 3, 3))


def so3_exp(w: Array) -> Array:
    """Rotation matrices ``exp([w]x) (..., 3, 3)`` of rotation vectors ``w (..., 3)`` (radians)."""
    theta2 = np.sum(w * w, axis=-1)[..., None, None]
    theta = np.sqrt(theta2)
    small = theta2 < 1e-12
    # Taylor series below 1e-6 rad: the closed form's ratios are 0/0 there.
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(theta) / np.where(small, 1.0, theta))
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(theta)) / np.where(small, 1.0, theta2))
    k = skew(w)
    return np.eye(3) + a * k + b * (k @ k)


def so3_right_jacobian(w: Array) -> Array:
    """SO(3)'s right Jacobian ``(..., 3, 3)``: ``exp(w + d) = exp(w) exp(J_r(w) d)`` to first order in ``d``."""
    theta2 = np.sum(w * w, axis=-1)[..., None, None]
    theta = np.sqrt(theta2)
    small = theta2 < 1e-10
    safe = np.where(small, 1.0, theta)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(theta)) / (safe * safe))
    c = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (theta - np.sin(theta)) / (safe * safe * safe))
    k = skew(w)
    return np.eye(3) - b * k + c * (k @ k)


def axis_rotation(axis: Array, angle: Array) -> Array:
    """Rodrigues: rotations ``(..., 3, 3)`` by ``angle (...)`` radians about unit ``axis (3,)`` or ``(..., 3)``."""
    angle = np.asarray(angle, dtype=np.float64)[..., None, None]
    k = skew(np.asarray(axis, dtype=np.float64))
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def sphere_point(lat: Array, lon: Array) -> tuple[Array, Array]:
    """Unit vector ``(..., 3)`` at latitude/longitude (radians) and its derivatives ``(..., 3, 2)``."""
    cl, sl, co, so = np.cos(lat), np.sin(lat), np.cos(lon), np.sin(lon)
    point = np.stack([cl * co, cl * so, sl], axis=-1)
    d_lat = np.stack([-sl * co, -sl * so, cl], axis=-1)
    d_lon = np.stack([-cl * so, cl * co, np.zeros_like(cl)], axis=-1)
    return point, np.stack([d_lat, d_lon], axis=-1)


def _basis_with_first(axis: Array) -> Array:
    """A rotation matrix whose first column is the unit vector ``axis (3,)``."""
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    e2 = np.cross(axis, helper)
    e2 /= np.linalg.norm(e2)
    return np.stack([axis, e2, np.cross(axis, e2)], axis=1)


@dataclass(frozen=True)
class KinematicModel:
    """The parameter layout of a skeleton; built once by :func:`kinematic_model`.

    Per joint (``J`` of them, parents first): ``parents (J,)`` (-1 at the root), ``kinds``,
    ``below (J, J)`` bool (``below[i, j]``: ``j`` is ``i`` or a joint under it). Pose layout:
    ``rot_offset (J,)`` first pose entry of the joint's rotation (-1: none, identity),
    ``rot_size (J,)`` 3, 1 or 0. Global layout: ``trans_offset (J,)`` (-1: the translation is
    fixed at ``default_translations (J, 3)``), ``trans_map (J, 3, 3)`` with ``t_j = trans_map[j] @
    k[off:off+3]``; ``axis_offset (J,)`` (-1: fixed at ``default_axes (J, 3)``), ``axis_map (J, 3, 3)``
    with ``a_j = axis_map[j] @ sphere_point(k[off], k[off+1])``. ``pose_joint (P,)`` and
    ``global_joints`` say which joint(s) each entry moves; ``pose_labels`` / ``global_labels``
    name the entries (``"l_elbow.angle"``, ``"l_clavicle.translation.x"``). ``skin_follows``: per joint, the
    joints besides its parent and children that its skin-blended markers follow (the template's ``skin_follows``).
    """

    names: tuple[str, ...]
    kinds: tuple[str, ...]
    parents: NDArray[np.int64]
    below: NDArray[np.bool_]
    rot_offset: NDArray[np.int64]
    rot_size: NDArray[np.int64]
    pose_size: int
    pose_joint: NDArray[np.int64]
    pose_labels: tuple[str, ...]
    trans_offset: NDArray[np.int64]
    trans_map: Array
    default_translations: Array
    axis_offset: NDArray[np.int64]
    axis_map: Array
    default_axes: Array
    global_size: int
    global_joints: tuple[tuple[int, ...], ...]
    global_labels: tuple[str, ...]
    skin_follows: tuple[tuple[int, ...], ...]

    @property
    def joint_count(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)


def kinematic_model(spec: SkeletonSpec, rotating: frozenset[str] | None = None,
                    observed: frozenset[str] | None = None, fixed: Kinematics | None = None) -> KinematicModel:
    """The parameter layout of ``spec``.

    ``rotating``: the rotation joints that get per-scan DOFs (default: all); the others stay at
    the identity. ``observed``: the joints that carry markers (default: all). A bone translation
    is solved unless fixed in the template or no marker rides on or below it (or its mirror);
    an axis direction is solved when the joint or its mirror rotates. ``fixed``: hold these
    kinematics instead (no global DOFs at all; inverse kinematics with a solved skeleton).
    """
    names = spec.names
    n = len(names)
    parents = np.array([-1 if j.parent is None else names.index(j.parent) for j in spec.joints], dtype=np.int64)
    below = np.eye(n, dtype=bool)
    for j in range(n - 1, 0, -1):  # parents precede children: sweep children into their parents
        below[parents[j]] |= below[j]
    rotating = frozenset(j.name for j in spec.joints if j.kind in ("quaternion", "axis")) if rotating is None \
        else rotating
    observed = frozenset(names) if observed is None else observed
    carries = np.array([name in observed for name in names])

    rot_offset = np.full(n, -1, dtype=np.int64)
    rot_size = np.zeros(n, dtype=np.int64)
    pose_joint: list[int] = [0, 0, 0]
    pose_labels = [f"{names[0]}.translation.{c}" for c in "xyz"]
    for j, joint in enumerate(spec.joints):
        size = 3 if joint.kind == "free" or (joint.kind == "quaternion" and joint.name in rotating) else \
            1 if joint.kind == "axis" and joint.name in rotating else 0
        if size:
            rot_offset[j], rot_size[j] = len(pose_joint), size
            pose_joint += [j] * size
            pose_labels += [f"{joint.name}.rotation.{c}" for c in "xyz"] if size == 3 else [f"{joint.name}.angle"]

    members: dict[str, list[int]] = {}  # original joint -> itself and its mirror
    for j, joint in enumerate(spec.joints):
        members.setdefault(joint.mirror or joint.name, []).append(j)
    trans_offset = np.full(n, -1, dtype=np.int64)
    trans_map = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    axis_offset = np.full(n, -1, dtype=np.int64)
    axis_map = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    default_axes = np.zeros((n, 3))
    global_joints: list[tuple[int, ...]] = []
    global_labels: list[str] = []
    for original, group in members.items():
        joint = spec.joints[group[0]]
        if (fixed is not None or joint.parent is None or joint.translation_fixed
                or not any(carries[below[j]].any() for j in group)):
            continue
        for j in group:
            trans_offset[j] = len(global_labels)
            trans_map[j] = np.eye(3) if spec.joints[j].mirror is None else MIRROR
        global_joints += [tuple(group)] * 3
        global_labels += [f"{original}.translation.{c}" for c in "xyz"]
    for original, group in members.items():
        joint = spec.joints[group[0]]
        if joint.kind != "axis":
            continue
        basis = _basis_with_first(np.asarray(joint.axis, dtype=np.float64))
        for j in group:
            axis_map[j] = basis if spec.joints[j].mirror is None else -MIRROR @ basis
            default_axes[j] = axis_map[j][:, 0]
        if fixed is None and any(rot_size[j] for j in group):
            for j in group:
                axis_offset[j] = len(global_labels)
            global_joints += [tuple(group)] * 2
            global_labels += [f"{original}.axis.latitude", f"{original}.axis.longitude"]

    defaults = np.array([j.translation for j in spec.joints], dtype=np.float64)
    if fixed is not None:
        defaults = np.asarray(fixed.bone_translations, dtype=np.float64).copy()
        default_axes = np.asarray(fixed.axes, dtype=np.float64).copy()
    return KinematicModel(
        names=names, kinds=tuple(j.kind for j in spec.joints), parents=parents, below=below,
        rot_offset=rot_offset, rot_size=rot_size, pose_size=len(pose_joint),
        pose_joint=np.array(pose_joint, dtype=np.int64), pose_labels=tuple(pose_labels),
        trans_offset=trans_offset, trans_map=trans_map,
        default_translations=defaults,
        axis_offset=axis_offset, axis_map=axis_map, default_axes=default_axes,
        global_size=len(global_labels), global_joints=tuple(global_joints), global_labels=tuple(global_labels),
        skin_follows=tuple(tuple(names.index(f) for f in j.skin_follows) for j in spec.joints),
    )


@dataclass(frozen=True)
class Params:
    """A point in parameter space (see the module docstring).

    ``pose (S, P)``: per-scan entries (metres, radians); ``glob (K,)``: global kinematics;
    ``local (M, 3)``: marker positions in their joints' frames, metres; ``chart (S, J, 3, 3)``: the
    rotation each base/quaternion rotation vector is measured from (identity for other joints); ``blend (M, B)``:
    each marker's skin weights on its influences after its own joint, in :func:`skin_influences` order (the module
    docstring; None: all rigid; 0 in the padding columns).
    """

    pose: Array
    glob: Array
    local: Array
    chart: Array
    blend: Array | None = None


def bone_translations(model: KinematicModel, glob: Array) -> Array:
    """Bone translations ``(J, 3)`` metres, each in its parent's frame (zero at the root)."""
    t = model.default_translations.copy()
    for j in np.flatnonzero(model.trans_offset >= 0):
        o = model.trans_offset[j]
        t[j] = model.trans_map[j] @ glob[o:o + 3]
    return t


def joint_axes(model: KinematicModel, glob: Array) -> tuple[Array, Array]:
    """Unit axes ``(J, 3)`` of the axis joints (zero rows for others), parent frame, and their
    derivatives ``(J, 3, 2)`` with respect to (latitude, longitude) (zero where not solved)."""
    axes = model.default_axes.copy()
    d_axes = np.zeros((model.joint_count, 3, 2))
    for j in np.flatnonzero(model.axis_offset >= 0):
        o = model.axis_offset[j]
        point, d_point = sphere_point(glob[o], glob[o + 1])
        axes[j], d_axes[j] = model.axis_map[j] @ point, model.axis_map[j] @ d_point
    return axes, d_axes


def local_rotations(model: KinematicModel, params: Params, axes: Array | None = None) -> Array:
    """Each joint's rotation relative to its parent, ``(S, J, 3, 3)`` (the base's relative to the world)."""
    pose = params.pose
    if axes is None:
        axes = joint_axes(model, params.glob)[0]
    rot = np.broadcast_to(np.eye(3), (pose.shape[0], model.joint_count, 3, 3)).copy()
    for j in np.flatnonzero(model.rot_size > 0):
        o = model.rot_offset[j]
        if model.rot_size[j] == 3:
            rot[:, j] = params.chart[:, j] @ so3_exp(pose[:, o:o + 3])
        else:
            rot[:, j] = axis_rotation(axes[j], pose[:, o])
    return rot


def joint_frames(model: KinematicModel, params: Params) -> tuple[Array, Array]:
    """World rotations ``(S, J, 3, 3)`` and origins ``(S, J, 3)`` (metres) of every joint in every scan."""
    local = local_rotations(model, params)
    t = bone_translations(model, params.glob)
    rot = np.empty_like(local)
    origin = np.empty((local.shape[0], model.joint_count, 3))
    for j in range(model.joint_count):
        parent = model.parents[j]
        if parent < 0:
            rot[:, j], origin[:, j] = local[:, j], params.pose[:, BASE_TRANSLATION]
        else:
            rot[:, j] = rot[:, parent] @ local[:, j]
            origin[:, j] = origin[:, parent] + rot[:, parent] @ t[j]
    return rot, origin


def marker_positions(model: KinematicModel, params: Params, marker_joint: NDArray[np.int64]) -> Array:
    """Eq. 3's ``c(m_j; q_i, k)``: world positions ``(S, M, 3)`` of markers on joints ``marker_joint (M,)``
    (skin-blended where ``params.blend`` says so)."""
    rot, origin = joint_frames(model, params)
    if params.blend is None:
        return origin[:, marker_joint] + np.einsum("smij,mj->smi", rot[:, marker_joint], params.local)
    return _skin_blend(model, params, marker_joint, rot, origin, derivatives=False)[0]


def skin_influences(model: KinematicModel, marker_joint: NDArray[np.int64]) -> NDArray[np.int64]:
    """``(M, B)`` the joints a skin-blended marker follows besides its own (:attr:`Params.blend`'s columns): its
    joint's parent, then its joint's children that are not ``end`` joints, in joint order, then the joints the
    template names in its ``skin_follows``; padded with the marker's own joint (a column that changes nothing). ``B``
    is the most any joint of the skeleton has, so the columns of a marker set and of its mirror twins
    (:func:`pipeline.core.posesolve.with_mirrored_twins`) line up."""
    kinds = np.array(model.kinds)
    rows = [([int(model.parents[j])] if model.parents[j] >= 0 else [])
            + [int(c) for c in np.flatnonzero((model.parents == j) & (kinds != "end"))]
            + list(model.skin_follows[j])
            for j in range(model.joint_count)]
    width = max(max(len(r) for r in rows), 1)
    table = np.array([r + [j] * (width - len(r)) for j, r in enumerate(rows)], dtype=np.int64)
    return table[np.asarray(marker_joint, dtype=np.int64)]


def rest_origins(model: KinematicModel, glob: Array) -> Array:
    """Every joint's origin ``(J, 3)`` metres with all rotations zero and the base at the world origin: the
    layout skin-blended markers' rest points live in."""
    t = bone_translations(model, glob)
    out = np.zeros((model.joint_count, 3))
    for j in range(1, model.joint_count):
        out[j] = out[model.parents[j]] + t[j]
    return out


def _skin_blend(model: KinematicModel, params: Params, marker_joint: NDArray[np.int64], rot: Array, origin: Array,
                derivatives: bool = True) -> tuple[PointBlend | Array, NDArray[np.int64], Array]:
    """The dual-quaternion blend of skin-blended markers (the module docstring): the
    :class:`~pipeline.core.dualquat.PointBlend` over influences ``(M, 1 + B)`` (own joint first; without
    ``derivatives``, the positions ``(S, M, 3)`` alone), those influences, and the rest origins ``(J, 3)``."""
    rest = rest_origins(model, params.glob)
    influence = np.concatenate([marker_joint[:, None], skin_influences(model, marker_joint)], axis=1)
    quats = matrix_to_quat(rot)  # (S, J, 4)
    moved = origin - np.einsum("sjik,jk->sji", rot, rest)  # (S, J, 3): A_k(p) = R_k p + moved_k
    blend = np.asarray(params.blend, dtype=np.float64)
    weights = np.concatenate([1.0 - blend.sum(axis=1, keepdims=True), blend], axis=1)
    points = rest[marker_joint] + params.local
    kernel = blend_points if derivatives else blended_points
    return kernel(quats[:, influence], moved[:, influence], weights, points), influence, rest


@dataclass(frozen=True)
class MarkerJacobian:
    """Marker positions and their derivatives, block by block (the Jacobian's sparsity, explicitly).

    ``positions (S, M, 3)`` metres. ``d_pose (S, M, 3, P)``: with respect to scan ``s``'s own pose
    entries (a scan's markers depend on no other scan's pose). ``d_global (S, M, 3, K)``: with
    respect to the global kinematics. ``d_local (S, M, 3, 3)``: with respect to the marker's own
    local position (no other marker's). ``d_blend (S, M, 3, B)``: with respect to the marker's own blend weights
    (None when the markers are rigid, ``Params.blend`` None).
    """

    positions: Array
    d_pose: Array
    d_global: Array
    d_local: Array
    d_blend: Array | None = None


def marker_jacobian(model: KinematicModel, params: Params, marker_joint: NDArray[np.int64],
                    with_global: bool = True) -> MarkerJacobian:
    """Marker positions and their analytic derivatives with respect to ``q``, ``k``, ``m`` (and the blend weights).

    Every entry turns and moves the joint frames under it (:func:`_frame_rates`); a marker carried rigidly by joint
    ``j`` moves with ``j``'s frame, ``d c = phi_j x (c - p_j) + d p_j`` (:func:`_carried`). A skin-blended marker is
    the chain rule through its blend (:func:`_skin_jacobian`). ``with_global`` False: the global block is left zero
    (a solve that holds the kinematics does not read it).
    """
    axes, d_axes = joint_axes(model, params.glob)
    rot, origin = joint_frames(model, params)
    if params.blend is not None:
        return _skin_jacobian(model, params, marker_joint, rot, origin, axes, d_axes, with_global)
    rot_m = rot[:, marker_joint]
    offset = np.einsum("smij,mj->smi", rot_m, params.local)  # the marker from its joint's origin, world axes
    turn_p, move_p, turn_g, move_g = _frame_rates(model, params, rot, origin, axes, d_axes, with_global)
    d_pose = _carried(turn_p[:, marker_joint], move_p[:, marker_joint], offset)
    d_global = (_carried(turn_g[:, marker_joint], move_g[:, marker_joint], offset) if with_global
                else np.zeros((*d_pose.shape[:3], model.global_size)))
    return MarkerJacobian(origin[:, marker_joint] + offset, d_pose, d_global, rot_m)


def _carried(turn: Array, move: Array, offset: Array) -> Array:
    """Rates ``(..., 3, N)`` of points at ``offset (..., 3)`` from frames that turn at ``turn (..., 3, N)`` and whose
    origins move at ``move (..., 3, N)``: ``move + turn x offset``, column by column."""
    return move + cross3(turn, offset[..., None], axis=-2)


def _frame_rates(model: KinematicModel, params: Params, rot: Array, origin: Array, axes: Array, d_axes: Array,
                 with_global: bool = True) -> tuple[Array, Array, Array, Array]:
    """How every joint's frame moves with every parameter: its world rotation rate (radians per unit) and origin
    rate (metres per unit), ``(S, J, 3, P)`` each for the pose entries, then ``(S, J, 3, K)`` each for the global
    ones (left zero without ``with_global``)."""
    s_count, j_count = rot.shape[:2]
    turn_p = np.zeros((s_count, j_count, 3, model.pose_size))
    move_p = np.zeros_like(turn_p)
    move_p[..., BASE_TRANSLATION] = np.eye(3)
    turn_g = np.zeros((s_count, j_count, 3, model.global_size))
    move_g = np.zeros_like(turn_g)

    def turning(under: NDArray[np.int64], j: int, rates: Array, turn: Array, move: Array, cols: slice) -> None:
        # rates (S, 3, n): world rotation rates of joint j's frame, which turn everything under j about j's origin.
        turn[:, under, :, cols] += rates[:, None]
        rel = origin[:, under] - origin[:, j, None]  # (S, H, 3)
        move[:, under, :, cols] += cross3(rates[:, None], rel[..., None], axis=-2)

    for j in range(j_count):
        under = np.flatnonzero(model.below[j])
        parent = model.parents[j]
        o = model.rot_offset[j]
        if model.rot_size[j] == 3:
            turning(under, j, rot[:, j] @ so3_right_jacobian(params.pose[:, o:o + 3]), turn_p, move_p,
                    slice(o, o + 3))
        elif model.rot_size[j] == 1:
            turning(under, j, (rot[:, parent] @ axes[j])[..., None], turn_p, move_p, slice(o, o + 1))
        if with_global and model.trans_offset[j] >= 0:
            o = model.trans_offset[j]
            move_g[:, under, :, o:o + 3] += (rot[:, parent] @ model.trans_map[j])[:, None]
        if with_global and model.axis_offset[j] >= 0 and model.rot_size[j] == 1:
            # d/da of R(a, theta) for a tangent d_a: the left rotation rate sin(theta) d_a + (1 - cos(theta)) a x d_a.
            o = model.axis_offset[j]
            theta = params.pose[:, model.rot_offset[j]][:, None, None]
            d_a = d_axes[j]  # (3, 2)
            local = np.sin(theta) * d_a + (1.0 - np.cos(theta)) * np.cross(axes[j], d_a.T).T
            turning(under, j, rot[:, parent] @ local, turn_g, move_g, slice(o, o + 2))
    return turn_p, move_p, turn_g, move_g


def _skin_jacobian(model: KinematicModel, params: Params, marker_joint: NDArray[np.int64], rot: Array,
                   origin: Array, axes: Array, d_axes: Array, with_global: bool) -> MarkerJacobian:
    """:func:`marker_jacobian` for skin-blended markers: the chain rule through the blend's derivatives.

    Influence ``k``'s motion ``A_k(p) = R_k p + (p_k - R_k r_k)`` turns at the rate ``phi`` of its frame and
    translates at ``dp_k - phi x (R_k r_k) - R_k dr_k`` (``r_k`` the rest origin, which the bone translations
    move); the rest point ``r_j + m`` moves with ``dr_j`` and ``dm``.
    """
    skin, influence, rest = _skin_blend(model, params, marker_joint, rot, origin)
    turn_p, move_p, turn_g, move_g = _frame_rates(model, params, rot, origin, axes, d_axes, with_global)
    rest_world = np.einsum("sjik,jk->sji", rot, rest)  # R_k r_k, (S, J, 3)
    # Rest-origin rates (J, 3, K): a bone translation moves the rest origins of every joint under it.
    d_rest = np.zeros((model.joint_count, 3, model.global_size))
    for j in np.flatnonzero(model.trans_offset >= 0):
        o = model.trans_offset[j]
        d_rest[model.below[j], :, o:o + 3] += model.trans_map[j]

    def chained(turn: Array, move: Array, d_r: Array | None) -> Array:
        shift = _carried(turn, move, -rest_world)  # the motion's translation, p_k - R_k r_k
        if d_r is not None:
            shift = shift - rot @ d_r[None]
        out = np.zeros((*skin.position.shape, turn.shape[-1]))
        for k in range(influence.shape[1]):
            joints = influence[:, k]
            out += skin.d_rotation[:, :, k] @ turn[:, joints] + skin.d_translation[:, :, k] @ shift[:, joints]
        if d_r is not None:
            out += skin.d_point @ d_r[marker_joint][None]
        return out

    d_pose = chained(turn_p, move_p, None)
    d_global = chained(turn_g, move_g, d_rest) if with_global else np.zeros((*d_pose.shape[:3], model.global_size))
    d_blend = skin.d_weight[..., 1:] - skin.d_weight[..., :1]
    return MarkerJacobian(skin.position, d_pose, d_global, np.broadcast_to(skin.d_point, (*d_pose.shape[:2], 3, 3)),
                          d_blend)


def gauge_residuals(model: KinematicModel, glob: Array) -> tuple[Array, Array]:
    """Residuals ``(G,)`` fixing the slide of single-axis joints along their axes, and ``d/dk (G, K)``.

    Moving an axis joint by ``s`` along its own axis (adding ``s a`` to its bone translation and
    taking it off whatever hangs below) changes no marker: eq. 3 cannot see it. One residual per
    such joint picks the position on the axis nearest to what the joint hangs from: for an axis
    joint below an axis joint ``p``, the foot of the common perpendicular of the two axis lines,
    ``r = a_j . P t_j`` with ``P = I - a_p a_p^T`` (the forearm twist nearest the elbow hinge, the
    wrist hinge nearest the forearm's line); below anything else, the point nearest the parent's
    origin, ``r = a_j . t_j`` (the elbow hinge nearest the shoulder centre). ``r`` is linear in
    ``s`` with slope ``|P a_j|^2 > 0`` (the two axes are not parallel), so at a minimum of eq. 3 it
    can always be made zero: it fixes the gauge without moving the minimum. One residual per
    original joint whose translation and axis are both solved (a mirror shares it). Metres.
    """
    axes, d_axes = joint_axes(model, glob)
    t = bone_translations(model, glob)
    rows, jac = [], []
    for group in sorted(set(model.global_joints)):
        j = group[0]
        if model.trans_offset[j] < 0 or model.axis_offset[j] < 0:
            continue
        a, tj = axes[j], t[j]
        p = model.parents[j]
        a_p = axes[p] if model.kinds[p] == "axis" else np.zeros(3)
        along = a_p @ tj
        cross = a @ a_p
        row = np.zeros(model.global_size)
        row[model.trans_offset[j]:model.trans_offset[j] + 3] = (a - cross * a_p) @ model.trans_map[j]
        row[model.axis_offset[j]:model.axis_offset[j] + 2] += (tj - along * a_p) @ d_axes[j]
        if model.axis_offset[p] >= 0:
            row[model.axis_offset[p]:model.axis_offset[p] + 2] -= (along * a + cross * tj) @ d_axes[p]
        rows.append(float(a @ tj - cross * along))
        jac.append(row)
    return np.array(rows), np.array(jac).reshape(len(rows), model.global_size)


# ----------------------------------------------------------------------------------------------
# The natural form: what callers read and write.

@dataclass(frozen=True)
class Kinematics:
    """The global kinematics ``k`` in natural form.

    ``bone_translations (J, 3)`` metres, each joint's translation from its parent in the parent's
    frame (zero at the root); ``axes (J, 3)`` the unit axis of each axis joint in its parent's
    frame (zero rows for other joints).
    """

    bone_translations: Array
    axes: Array


@dataclass(frozen=True)
class Poses:
    """Per-scan poses ``q_i`` in natural form, for ``S`` scans (or frames).

    ``base_translation (S, 3)`` metres; ``rotations (S, J, 4)`` each joint's rotation relative to
    its parent (the base's relative to the world) as canonical quaternions ``(w, x, y, z)``,
    ``w >= 0`` (identity where a joint does not rotate); ``angles (S, J)`` radians in (-pi, pi]
    for axis joints (0 elsewhere), the angle of the same rotation about the joint's axis.
    """

    base_translation: Array
    rotations: Array
    angles: Array

    def __len__(self) -> int:
        return self.base_translation.shape[0]

    def scan(self, i: int) -> Poses:
        """The ``i``-th pose alone, as ``Poses`` of length 1."""
        return Poses(self.base_translation[i:i + 1], self.rotations[i:i + 1], self.angles[i:i + 1])


def kinematics_of(model: KinematicModel, glob: Array) -> Kinematics:
    """The natural form of global parameters ``glob (K,)``."""
    return Kinematics(bone_translations(model, glob), joint_axes(model, glob)[0])


def poses_of(model: KinematicModel, params: Params) -> Poses:
    """The natural form of the per-scan parameters."""
    rot = local_rotations(model, params)
    angles = np.zeros((params.pose.shape[0], model.joint_count))
    for j in np.flatnonzero(model.rot_size == 1):
        theta = params.pose[:, model.rot_offset[j]]
        angles[:, j] = np.pi - np.remainder(np.pi - theta, 2.0 * np.pi)  # wrapped to (-pi, pi]
    return Poses(params.pose[:, BASE_TRANSLATION].copy(), matrix_to_quat(rot), angles)


def global_vector(model: KinematicModel, kinematics: Kinematics) -> Array:
    """The global parameters ``(K,)`` of natural kinematics (read from each pair's original joint)."""
    glob = np.zeros(model.global_size)
    for j in range(model.joint_count):
        o = model.trans_offset[j]
        if o >= 0 and model.global_joints[o][0] == j:
            glob[o:o + 3] = model.trans_map[j].T @ kinematics.bone_translations[j]
        o = model.axis_offset[j]
        if o >= 0 and model.global_joints[o][0] == j:
            s = model.axis_map[j].T @ (kinematics.axes[j] / np.linalg.norm(kinematics.axes[j]))
            glob[o], glob[o + 1] = np.arcsin(np.clip(s[2], -1.0, 1.0)), np.arctan2(s[1], s[0])
    return glob


def params_of(model: KinematicModel, kinematics: Kinematics, poses: Poses, local: Array) -> Params:
    """Parameters for a natural form (charts at the given rotations, rotation vectors zero).

    Solved translations and axes are read from the original (unmirrored) joint of each pair;
    axis joints' rotations are taken from ``poses.angles``.
    """
    glob = global_vector(model, kinematics)
    s_count = len(poses)
    pose = np.zeros((s_count, model.pose_size))
    pose[:, BASE_TRANSLATION] = poses.base_translation
    chart = np.broadcast_to(np.eye(3), (s_count, model.joint_count, 3, 3)).copy()
    for j in np.flatnonzero(model.rot_size == 3):
        chart[:, j] = quat_to_matrix(poses.rotations[:, j])
    for j in np.flatnonzero(model.rot_size == 1):
        pose[:, model.rot_offset[j]] = poses.angles[:, j]
    return Params(pose, glob, np.asarray(local, dtype=np.float64).reshape(-1, 3).copy(), chart)


def frames(parents: NDArray[np.int64], kinematics: Kinematics, poses: Poses) -> Array:
    """World frames ``(S, J, 4, 4)`` (rotation and origin, metres) of every joint for natural poses.

    Needs no model: ``parents (J,)`` (-1 at the root) with the bone translations and the
    quaternions of ``poses``; this is what a rig evaluates (UsdSkel's rest translations are
    ``kinematics.bone_translations``, its per-scan rotations ``poses.rotations``).
    """
    local = quat_to_matrix(poses.rotations)
    s_count, j_count = local.shape[:2]
    out = np.zeros((s_count, j_count, 4, 4))
    out[..., 3, 3] = 1.0
    for j in range(j_count):
        parent = parents[j]
        if parent < 0:
            out[:, j, :3, :3], out[:, j, :3, 3] = local[:, j], poses.base_translation
        else:
            out[:, j, :3, :3] = out[:, parent, :3, :3] @ local[:, j]
            out[:, j, :3, 3] = out[:, parent, :3, 3] + out[:, parent, :3, :3] @ kinematics.bone_translations[j]
    return out
