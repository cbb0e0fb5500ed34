"""The posable body: the pose-space model of Allen et al. 2002 §5, evaluated fast (eq. 1, 2, 5, 6; Fig. 6-8).

A :class:`PosableBody` is loaded from a built asset (``rig/skeleton.usda``, ``template/cage.usda``,
``examples.usda`` and ``displacement/*.exr``; nothing else) and gives, for a pose ``q``, the surface

    x(u, q) = T(u, q) + d(u, q) n(u, q)                                        (eq. 1)

at the level-``L`` vertices ``u`` of the Catmull-Clark cage: ``T`` the limit surface of the cage posed by
dual-quaternion skinning, ``n`` its unit limit normal, ``d`` the displacement interpolated in pose space from
the examples (eq. 2). Everything that does not depend on the pose is built once per level and cached: the
limit and tangent operators as dense per-patch blocks (below), the examples' displacements stacked per data
set, the blend weights, the mirror maps. One pose then costs a skinning of the cage's ~100 points, a sparse
refinement, a few batched dense products, a weighted sum of ``k`` displacement maps per data set and a gather.

**Poses** are :class:`pipeline.core.kinematics.Poses` of length 1 (:meth:`PosableBody.evaluate`) or ``F``
(:meth:`PosableBody.evaluate_many`): the skeleton's per-joint rotations relative to the parent ``(J, 4)``
(``w, x, y, z``), the axis joints' angles ``(J,)`` radians and the base translation ``(3,)`` metres, in the
joint order of :attr:`PosableBody.joint_names` -- what ``read_skeleton`` holds per scan and what the IK
(:func:`pipeline.core.posesolve.solve_pose`, :meth:`PosableBody.solve_poses`) returns. Frames are computed
from the rotations; the arm's pose distance reads the angles. :meth:`PosableBody.make_pose` builds one from a
dict of joint rotations and angles, :func:`mirror_pose` mirrors one through the sagittal plane,
:func:`interpolate_poses` blends two.

**Methods** (``method=``): ``"template"`` (``d = 0``), ``"static"`` (the reference scan's displacement in every
pose: one scan, skinned; the red models of Fig. 7), ``"nearest"`` (the single nearest example of each data set),
``"knn"`` (eq. 5, ``k`` nearest, the paper's), ``"rbf"`` (cardinal radial basis functions of Sloan et al. 2001
over the naive coordinates, as the paper first tried).

**Data sets and sides.** Each example belongs to its scan's data set (arm, shoulder, torso); the reference scan
(the neutral pose, which every data set contains as its zero) belongs to all three. The arm and shoulder sets
were scanned on the left only (``cage.usda`` tags mirrored faces with the same data sets), so each gives two
*groups*: ``"arm.l"`` weighted by the left joints' pose, and ``"arm.r"`` weighted by the right joints' pose
mirrored into the left's convention (:func:`pipeline.core.posespace.mirror_features`), whose displacements are
read at the mirror sample (``mirror_sample_map``): ``d_r(u) = d_l(mirror(u))``. The torso is one group.

**Blending** (``blend=``, §5.2). ``"paper"`` is eq. 2 with ``w_i(u, q) = w^p_i(q) w^b_i(u)``: per group the
eq. 6 cosine weights ``w^b`` across the overlap of the groups' regions, normalised to sum one at every sample
(:func:`pipeline.core.posespace.blend_weights`); the left and right groups of a set split its region at the
sagittal plane with an overlap band of ``blend_width`` around it. ``"delta"`` (the default) blends the
*changes* from the reference instead::

    d(u, q) = d_ref(u) + sum_g a_g(u) sum_i w^p_gi(q) (d_i(s_g u) - d_ref(s_g u))

with ``a_g = 1`` on the group's region (its data set's faces on its side) falling to 0 with the eq. 6 cosine
over ``blend_width`` metres outside it, and ``s_g`` the mirror for right groups. Each data set's scans vary only
its own joints (the others are locked at the neutral pose), so each contributes what its joints change; where
regions overlap the changes add instead of being averaged, so an example's own pose reproduces its scan
(``"paper"`` halves the shoulder's effect wherever shoulder and torso overlap, and at the neutral pose shows
the mirrored reference on the right side), and a pose that moves several data sets at once combines them.
``interpolation`` in ``posable evaluate`` measures both (docs/posable-body.md).

**Editing** (§6, Fig. 8; ``edits=``): bone lengths (``{"forearm_length": -0.06}``, metres, left and right
together) and girth (``girth=0.8`` or ``{"arm": 1.2}``: control points scaled about their ring's centre). See
:func:`edit_rig` and docs/posable-body.md.

**Fast evaluation** (:class:`PatchSurface`). The level-``L`` vertices are grouped by the faces of a coarser
level ``k`` (1 by default). On a *regular* level-``k`` face (four interior corners of valence 4) Catmull-Clark's
limit is the uniform bicubic B-spline of the face's 4 x 4 neighbourhood of level-``k`` points, so the face's
``(2^(L-k) + 1)^2`` positions and both derivatives are one product with a fixed ``(16, 3 S^2)`` basis matrix:
all regular faces of a level together are one BLAS matrix product per chunk. Irregular faces are split into
their level-``k + 1`` children (B-splines again where regular); the faces left at extraordinary vertices or the
open boundary use their rows of ``Subdivision.limit_matrix``/``tangent_matrices`` as small dense blocks. The
result is checked against ``Subdivision.limit`` when built (1e-9 relative). Normals, the displacement (stored
per group and chunk, pre-multiplied by the blend weights) and ``T + d n`` follow in cache-sized chunks, then one
gather to vertex order (``engine="numpy"``, the reference). The default ``engine="numba"`` does all of it in
one compiled pass over the patches (:mod:`pipeline.core.surfacekernels`): per patch the positions and tangents
separably, the normal, the displacement summed from the examples' rows (zero pose weights skipped) and
``T + d n``, written straight to the vertices the patch owns; the posed cage and the k-NN weights are compiled
too. ``dtype=np.float32`` halves the memory traffic (positions to ~3e-7 m of float64: what USD stores
anyway). docs/posable-body.md has the timings.

Units: metres, radians. Pure numpy/scipy and numba (the compiled kernels, cached on disk after the first
call) except :func:`read_body_data` (USD, EXR).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from math import isqrt
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from pipeline.core import posespace as ps
from pipeline.core import surfacekernels as sk
from pipeline.core.cage import influence_matrix, mirror_sample_map, skinning_transforms
from pipeline.core.kinematics import Kinematics, Poses
from pipeline.core.kinematics import frames as kinematic_frames
from pipeline.core.rotations import hamilton_product, quat_canonical, quat_from_axis_angle, quat_slerp
from pipeline.core.skinning import dual_quaternion
from pipeline.core.subdivision import Subdivision
from pipeline.errors import InputError

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

METHODS = ("template", "static", "nearest", "knn", "rbf")
"""The displacement models of :meth:`PosableBody.evaluate` (module docstring)."""
BLENDS = ("delta", "paper")
"""How the data sets' displacements are combined (module docstring)."""
DATASETS = ("arm", "shoulder", "torso")
"""The data sets, as ``cage.usda``'s face tags and ``examples.usda`` name them."""
REFERENCE_DATASET = "reference"
"""The data set ``examples.usda`` gives the reference scan."""
DEFAULT_BLEND_WIDTH = 0.05
"""Metres along the surface: the width ``x`` of eq. 6's cosine ramp."""
DEFAULT_BASE_LEVEL = 1
"""The level whose faces are the patches of :class:`PatchSurface`."""
ENGINES = ("numba", "numpy")
"""How :class:`PatchSurface` evaluates: compiled kernels (:mod:`pipeline.core.surfacekernels`, the default) or
numpy's batched products and element-wise passes (the reference)."""

BONES: Mapping[str, tuple[str, bool]] = {
    "clavicle": ("shoulder", True),
    "upper_arm": ("elbow", True),
    "forearm": ("wrist", True),
    "hand": ("hand", True),
    "spine": ("abdomen", False),
}
"""Editable bones (``edits={"<bone>_length": metres}``): the joint at the bone's end, whose translation from its
parent is the bone, and whether it is sided (``l_``/``r_``, edited together)."""
GIRTH_REGIONS = DATASETS
"""Keys of a per-region ``girth``: a control point takes the mean factor of its faces' data sets."""

_RBF_MERGE = 0.02
"""Examples closer than this in RBF coordinates (~2 degrees) share one centre: near-coincident poses (the
reference and a data set's own neutral scan) would make the cardinal system singular."""


# ----------------------------------------------------------------------------------------------
# Poses


def single_pose(pose: Poses) -> Poses:
    """``pose`` checked to hold exactly one pose (``len(pose) == 1``)."""
    if not isinstance(pose, Poses) or len(pose) != 1:
        raise ValueError(f"pose: expected a Poses of length 1, got {type(pose).__name__} of length "
                         f"{len(pose) if isinstance(pose, Poses) else '?'} (use evaluate_many for several)")
    return pose


def stack_poses(poses: Sequence[Poses]) -> Poses:
    """One ``Poses`` of all ``poses`` in order (each of any length)."""
    if not poses:
        raise ValueError("poses: expected at least one")
    return Poses(np.concatenate([p.base_translation for p in poses]), np.concatenate([p.rotations for p in poses]),
                 np.concatenate([p.angles for p in poses]))


def mirror_joint_index(joint_names: Sequence[str]) -> IntArray:
    """``(J,)`` the index of each joint's mirror (``l_x`` <-> ``r_x``; others are their own)."""
    from pipeline.cage import mirror_joint

    names = list(joint_names)
    out = np.arange(len(names))
    for j, name in enumerate(names):
        other = mirror_joint(name)
        if other not in names:
            raise ValueError(f"joint_names: {name!r} has no mirror joint {other!r}")
        out[j] = names.index(other)
    return out


def mirror_pose(pose: Poses, joint_names: Sequence[str]) -> Poses:
    """The pose mirrored through the sagittal plane ``x -> -x``: left and right joints swap, every rotation
    ``R`` becomes ``M R M`` (quaternion ``(w, x, -y, -z)``), axis angles keep their value (the skeleton mirrors
    each axis as ``-M a``), the base translation's ``x`` is negated. An involution."""
    mm = mirror_joint_index(joint_names)
    rot = ps.mirror_quaternions(pose.rotations[:, mm])
    t = pose.base_translation * np.array([-1.0, 1.0, 1.0])
    return Poses(t, rot, pose.angles[:, mm].copy())


def interpolate_poses(a: Poses, b: Poses, t: ArrayLike) -> Poses:
    """Poses between single poses ``a`` (t = 0) and ``b`` (t = 1): rotations by slerp, angles and the base
    translation linearly; ``t`` a scalar or ``(F,)`` gives ``F`` poses."""
    a, b = single_pose(a), single_pose(b)
    tt = np.atleast_1d(np.asarray(t, dtype=np.float64))
    rot = quat_slerp(a.rotations[0][None], b.rotations[0][None], tt[:, None])
    ang = (1.0 - tt[:, None]) * a.angles + tt[:, None] * b.angles
    base = (1.0 - tt[:, None]) * a.base_translation + tt[:, None] * b.base_translation
    return Poses(base, rot, ang)


# ----------------------------------------------------------------------------------------------
# The asset's data as arrays


@dataclass(frozen=True)
class Example:
    """One example scan: its name, data set, solved pose (``rotations (J, 4)``, ``angles (J,)`` radians,
    ``base_translation (3,)`` metres) and ``displacement (N,)`` float64 metres along the limit normal at the
    level-``atlas_level`` vertices."""

    scan: str
    dataset: str
    rotations: Array
    angles: Array
    displacement: Array
    base_translation: Array = field(default_factory=lambda: np.zeros(3))


@dataclass(frozen=True)
class BodyData:
    """Everything a :class:`PosableBody` is built from, as arrays (what :func:`read_body_data` reads).

    Skeleton: ``joint_names (J,)`` base names parents first, ``parents (J,)`` (-1 at the root), ``kinematics``
    (bone translations, axes; metres), ``bind (J, 4, 4)`` world frames of the bind (reference) pose, column
    vectors, ``reference_pose`` (the reference scan's pose, length 1). Cage: ``cage_points (C, 3)`` bind pose,
    metres; ``cage_faces (F, 4)``; UsdSkel influences ``joint_indices``/``joint_weights (C, K)``;
    ``point_mirror (C,)``, ``face_mirror (F,)``; ``face_datasets`` per face; ``point_names`` ``ring.point``;
    ``atlas_level``. ``examples``: the reference scan's among them (data set ``"reference"``). Markers (for
    :meth:`PosableBody.solve_poses`, optional): ``marker_labels``, ``marker_joints``, ``local_markers (M, 3)``,
    ``marker_blend (M, B)`` (skin blend weights on each marker's influences, the rig's ``skinWeights``;
    None: rigid markers).
    ``underdetermined``: ``(scan, joint)`` pairs the solve could not determine from the markers (its report).
    """

    joint_names: tuple[str, ...]
    parents: IntArray
    kinematics: Kinematics
    bind: Array
    reference_pose: Poses
    cage_points: Array
    cage_faces: IntArray
    joint_indices: IntArray
    joint_weights: Array
    point_mirror: IntArray
    face_mirror: IntArray
    face_datasets: tuple[tuple[str, ...], ...]
    point_names: tuple[str, ...]
    atlas_level: int
    examples: tuple[Example, ...]
    marker_labels: tuple[str, ...] = ()
    marker_joints: tuple[str, ...] = ()
    local_markers: Array = field(default_factory=lambda: np.zeros((0, 3)))
    marker_blend: Array | None = None
    underdetermined: tuple[tuple[str, str], ...] = ()

    @property
    def reference(self) -> str:
        """The reference scan's name."""
        refs = [e.scan for e in self.examples if e.dataset == REFERENCE_DATASET]
        if len(refs) != 1:
            raise ValueError(f"examples: expected exactly one example of data set {REFERENCE_DATASET!r}, "
                             f"got {len(refs)}")
        return refs[0]


def read_body_data(asset_dir: str | Path) -> BodyData:
    """Read a built asset's layers into a :class:`BodyData`: ``rig/skeleton.usda``, ``template/cage.usda``,
    ``examples.usda`` and the EXR atlases it lists. Raises :class:`~pipeline.errors.InputError` naming a
    missing layer or an example without a solved pose."""
    from pipeline.asset import AssetLayout
    from pipeline.formats.exr import read_atlas
    from pipeline.stages.displace import read_examples
    from pipeline.usd.cage import read_cage
    from pipeline.usd.skeleton import read_skeleton

    layout = AssetLayout(Path(asset_dir).resolve())
    for path, stage in ((layout.skeleton_layer, "solve"), (layout.cage_layer, "template"),
                        (layout.examples_layer, "displace")):
        if not path.is_file():
            raise InputError(path, f"missing: run the {stage} stage first")
    rig = read_skeleton(layout.skeleton_layer)
    cage = read_cage(layout.cage_layer)
    paths = list(rig["joint_paths"])
    names = tuple(p.rsplit("/", 1)[-1] for p in paths)
    parents = np.array([paths.index(p.rsplit("/", 1)[0]) if "/" in p else -1 for p in paths], dtype=np.int64)
    if tuple(cage.joint_paths) != tuple(paths):
        raise InputError(layout.cage_layer, "the cage is bound to other joints than rig/skeleton.usda has")
    sub = Subdivision(np.full(len(cage.faces), 4), cage.faces.ravel(), len(cage.points))
    grids = sub.face_grids(cage.atlas_level)
    examples = []
    for entry in read_examples(layout):
        scan = entry["scan"]
        if scan not in rig["scans"]:
            raise InputError(layout.skeleton_layer, f"no solved pose for example '{scan}'")
        disp, _, meta = read_atlas(layout.root / entry["texture"])
        if meta.level != cage.atlas_level or disp.shape[0] != len(cage.faces):
            raise InputError(layout.root / entry["texture"], f"atlas level {meta.level} with {disp.shape[0]} tiles "
                                                             f"does not match the cage (level {cage.atlas_level}, "
                                                             f"{len(cage.faces)} faces)")
        d = np.zeros(sub.vertex_count(cage.atlas_level))
        d[grids] = disp
        solved = rig["scans"][scan]
        examples.append(Example(scan, entry["dataset"], quat_canonical(solved["rotations"]),
                                np.asarray(solved["angles"], dtype=np.float64), d,
                                np.asarray(solved["base_translation"], dtype=np.float64)))
    refs = [e.scan for e in examples if e.dataset == REFERENCE_DATASET]
    if len(refs) != 1:
        raise InputError(layout.examples_layer, f"expected one example of data set '{REFERENCE_DATASET}' (the "
                                                f"reference scan), got {len(refs)}")
    ref = rig["scans"][refs[0]]
    reference_pose = Poses(ref["base_translation"][None], quat_canonical(ref["rotations"])[None],
                           np.asarray(ref["angles"], dtype=np.float64)[None])
    return BodyData(
        joint_names=names, parents=parents,
        kinematics=Kinematics(np.asarray(rig["bone_translations"], dtype=np.float64),
                              np.asarray(rig["axes"], dtype=np.float64)),
        bind=np.asarray(cage.bind, dtype=np.float64), reference_pose=reference_pose,
        cage_points=cage.points, cage_faces=cage.faces, joint_indices=cage.joint_indices,
        joint_weights=cage.joint_weights, point_mirror=cage.point_mirror, face_mirror=cage.face_mirror,
        face_datasets=cage.face_datasets, point_names=cage.point_names, atlas_level=cage.atlas_level,
        examples=tuple(examples), marker_labels=tuple(rig["marker_labels"]),
        marker_joints=tuple(rig["marker_joints"]),
        local_markers=np.asarray(rig["local_markers"], dtype=np.float64), marker_blend=rig["marker_blend"],
        underdetermined=underdetermined_pairs(rig["report"].get("underdetermined", ())))


def underdetermined_pairs(entries: Any) -> tuple[tuple[str, str], ...]:
    """``"scan:joint"`` strings of the solve report as pairs."""
    out = []
    for entry in entries or ():
        scan, _, joint = str(entry).partition(":")
        if joint:
            out.append((scan, joint))
    return tuple(out)


# ----------------------------------------------------------------------------------------------
# Editing (§6, Fig. 8)


@dataclass(frozen=True)
class EditedRig:
    """What :func:`edit_rig` returns: ``kinematics``, ``bind (J, 4, 4)`` and ``cage_points (C, 3)`` edited."""

    kinematics: Kinematics
    bind: Array
    cage_points: Array


def _subtree(parents: IntArray, j: int) -> NDArray[np.bool_]:
    below = np.zeros(len(parents), dtype=bool)
    below[j] = True
    for i in range(len(parents)):  # parents precede children
        if parents[i] >= 0 and below[parents[i]]:
            below[i] = True
    return below


def edit_rig(data: BodyData, edits: Mapping[str, float] | None = None,
             girth: float | Mapping[str, float] | None = None) -> EditedRig:
    """The skeleton and cage with bones lengthened and the body made thinner or fatter (paper Fig. 8).

    ``edits``: ``{"<bone>_length": delta}``, metres added to the bone's length (negative shortens), for the bones
    of :data:`BONES`; a sided bone changes on both sides. The bone's translation keeps its direction. Control
    points ride along: a point whose joints all hang below the bone's end joint moves by ``delta`` along the bone
    (the hand with the wrist); a point on the joints the bone hangs from (through zero-length bones: the forearm
    twist sits on the elbow) moves by ``delta`` times its position along the bone, clipped to [0, 1] (the
    forearm's rings stretch evenly); other points stay. ``girth``: a factor (``0.8``: 20 % thinner) for every
    control point, or ``{"arm": f, "shoulder": f, "torso": f}`` (missing regions 1): each point's offset from its
    ring's centre (the mean of the ring's points, after the bone edits) is scaled by the mean factor of its
    faces' data sets. Displacements are kept: they are detail along the normal of the edited template.
    """
    edits = dict(edits or {})
    names = list(data.joint_names)
    parents = data.parents
    trans = data.kinematics.bone_translations.copy()
    bind_pos = data.bind[:, :3, 3]
    shifts = np.zeros_like(data.cage_points)
    w = influence_matrix(data.joint_indices, data.joint_weights, len(names)).toarray() > 0  # (C, J)
    for key, value in edits.items():
        bone = key.removesuffix("_length")
        if not key.endswith("_length") or bone not in BONES:
            raise ValueError(f"edits: unknown key {key!r} (known: {', '.join(b + '_length' for b in BONES)})")
        delta = float(value)
        if not np.isfinite(delta):
            raise ValueError(f"edits: {key} must be a finite number of metres, got {value!r}")
        joint, sided = BONES[bone]
        for name in ([f"l_{joint}", f"r_{joint}"] if sided else [joint]):
            b = names.index(name)
            length = float(np.linalg.norm(trans[b]))
            if length + delta <= 1e-6:
                raise ValueError(f"edits: {key} = {delta} m would make the {length:.3f} m bone {name} vanish")
            trans[b] *= (length + delta) / length
            a = int(parents[b])
            direction = bind_pos[b] - bind_pos[a]
            direction /= np.linalg.norm(direction)
            top = a  # climb zero-length bones: what the bone hangs from
            while parents[top] >= 0 and np.linalg.norm(data.kinematics.bone_translations[top]) < 1e-6:
                top = int(parents[top])
            below_b, below_top = _subtree(parents, b), _subtree(parents, top)
            rigid = ~(w & ~below_b[None, :]).any(axis=1)
            along = ~(w & ~below_top[None, :]).any(axis=1) & ~rigid
            s = np.clip((data.cage_points - bind_pos[a]) @ direction / length, 0.0, 1.0)
            shifts += delta * direction * np.where(rigid, 1.0, np.where(along, s, 0.0))[:, None]
    kin = Kinematics(trans, data.kinematics.axes.copy())
    # New bind frames: the reference pose's frames with the new bones, applied relative to the old ones.
    old = kinematic_frames(parents, data.kinematics, data.reference_pose)[0]
    new = kinematic_frames(parents, kin, data.reference_pose)[0]
    bind = np.einsum("jab,jbc,jcd->jad", new, np.linalg.inv(old), data.bind)
    points = data.cage_points + shifts
    if girth is not None:
        factors = _girth_factors(data, girth)
        rings = [n.split(".", 1)[0] for n in data.point_names]
        out = points.copy()
        for ring in sorted(set(rings)):
            members = np.array([r == ring for r in rings])
            centre = points[members].mean(axis=0)
            out[members] = centre + factors[members, None] * (points[members] - centre)
        points = out
    return EditedRig(kin, bind, points)


def _girth_factors(data: BodyData, girth: float | Mapping[str, float]) -> Array:
    if isinstance(girth, Mapping):
        unknown = sorted(set(girth) - set(GIRTH_REGIONS))
        if unknown:
            raise ValueError(f"girth: unknown region {unknown[0]!r} (known: {', '.join(GIRTH_REGIONS)})")
        table = {r: float(girth.get(r, 1.0)) for r in GIRTH_REGIONS}
    else:
        table = dict.fromkeys(GIRTH_REGIONS, float(girth))
    if not all(np.isfinite(v) and v > 0 for v in table.values()):
        raise ValueError(f"girth: factors must be positive, got {girth!r}")
    face_factor = np.array([np.mean([table[d] for d in sets]) for sets in data.face_datasets])
    total = np.zeros(len(data.cage_points))
    count = np.zeros(len(data.cage_points))
    np.add.at(total, data.cage_faces.ravel(), np.repeat(face_factor, 4))
    np.add.at(count, data.cage_faces.ravel(), 1.0)
    return total / np.maximum(count, 1.0)


# ----------------------------------------------------------------------------------------------
# Fast limit surface


def _bspline(s: int) -> tuple[Array, Array]:
    """Uniform cubic B-spline basis ``(s + 1, 4)`` at ``t = i / s`` and its derivative in ``t``."""
    t = np.arange(s + 1) / s
    basis = np.stack([(1 - t) ** 3, 3 * t**3 - 6 * t**2 + 4, -3 * t**3 + 3 * t**2 + 3 * t + 1, t**3], axis=1) / 6
    deriv = np.stack([-3 * (1 - t) ** 2, 9 * t**2 - 12 * t, -9 * t**2 + 6 * t + 3, 3 * t**2], axis=1) / 6
    return basis, deriv


def _child_cells(n_faces: int, k: int) -> IntArray:
    """``(F0, 2^k, 2^k)`` the level-``k`` face covering each cell of each control quad (Far's child order: child
    ``j`` of a quad at its corner ``j``, with the parent's orientation)."""
    cells = np.arange(n_faces, dtype=np.int64)[:, None, None]
    for _ in range(k):
        first = 4 * cells
        side = cells.shape[1]
        nxt = np.empty((n_faces, 2 * side, 2 * side), dtype=np.int64)
        nxt[:, 0::2, 0::2] = first
        nxt[:, 1::2, 0::2] = first + 1
        nxt[:, 1::2, 1::2] = first + 2
        nxt[:, 0::2, 1::2] = first + 3
        cells = nxt
    return cells


def _regular_grid(faces: IntArray, n_verts: int, corners: IntArray, subset: IntArray
                  ) -> tuple[NDArray[np.bool_], IntArray]:
    """Which quads of ``subset`` are regular (four interior corners of valence 4) and, for those, the
    ``(n, 4, 4)`` grid of their B-spline control points ``[a, b]`` (``a`` along ``u``: corner 0 -> 1, ``b`` along
    ``v``: 0 -> 3); ``corners (F, 4)`` are each quad's corners in ``(u, v)`` order ``00, 10, 11, 01``."""
    valence = np.bincount(faces.ravel(), minlength=n_verts)
    edge_face: dict[tuple[int, int], int] = {}
    for f, q in enumerate(faces.tolist()):
        for e in range(4):
            edge_face[(q[e], q[(e + 1) % 4])] = f
    boundary = np.zeros(n_verts, dtype=bool)
    for a, b in edge_face:
        if (b, a) not in edge_face:
            boundary[a] = boundary[b] = True
    regular = ((valence[faces[subset]] == 4) & ~boundary[faces[subset]]).all(axis=1)

    def neighbour(a: int, b: int, not_face: int) -> int:
        for key in ((a, b), (b, a)):
            g = edge_face.get(key)
            if g is not None and g != not_face:
                return g
        raise AssertionError("an interior edge has one face")  # excluded by the regularity test

    def far_ends(g: int, a: int, b: int) -> tuple[int, int]:
        """In quad ``g`` holding edge ``a``-``b``: the other neighbour of ``a``, the other neighbour of ``b``."""
        q = faces[g].tolist()
        i, j = q.index(a), q.index(b)
        na = q[(i + 1) % 4] if q[(i + 1) % 4] != b else q[(i - 1) % 4]
        nb = q[(j + 1) % 4] if q[(j + 1) % 4] != a else q[(j - 1) % 4]
        return na, nb

    idx = subset[regular]
    grid = np.empty((len(idx), 4, 4), dtype=np.int64)
    for r, f in enumerate(idx):
        c00, c10, c11, c01 = (int(x) for x in corners[f])
        g = grid[r]
        g[1, 1], g[2, 1], g[2, 2], g[1, 2] = c00, c10, c11, c01
        below = neighbour(c00, c10, f)
        g[1, 0], g[2, 0] = far_ends(below, c00, c10)
        above = neighbour(c01, c11, f)
        g[1, 3], g[2, 3] = far_ends(above, c01, c11)
        g[0, 1], g[0, 2] = far_ends(neighbour(c00, c01, f), c00, c01)
        g[3, 1], g[3, 2] = far_ends(neighbour(c10, c11, f), c10, c11)
        g[0, 0] = far_ends(neighbour(c00, int(g[1, 0]), below), c00, int(g[1, 0]))[1]
        g[3, 0] = far_ends(neighbour(c10, int(g[2, 0]), below), c10, int(g[2, 0]))[1]
        g[0, 3] = far_ends(neighbour(c01, int(g[1, 3]), above), c01, int(g[1, 3]))[1]
        g[3, 3] = far_ends(neighbour(c11, int(g[2, 3]), above), c11, int(g[2, 3]))[1]
    return regular, grid


@dataclass(frozen=True)
class _PatchSet:
    """Patches of one level ``j`` evaluated one way: ``regular`` (B-splines of ``grid (n, 16)``, level-``j``
    vertex ids, with the basis ``kron (16, 3 R)``) or dense (``support (n, K)`` control points, ``weights
    (n, K, 3 R)``); ``rows`` ``R`` samples each; ``first``: the first patch's index in the patch layout."""

    level: int
    rows: int
    regular: bool
    first: int
    count: int
    grid: IntArray | None = None
    kron: Array | None = None
    support: IntArray | None = None
    weights: Array | None = None
    support_count: IntArray | None = None


@dataclass(frozen=True)
class PatchRows:
    """Displacement rows in a :class:`PatchSurface`'s patch layout, per group ``g``: ``group_count[g]`` rows
    (examples) of ``group_stride[g]`` samples each, the patch-layout samples ``columns[g]`` (whole patches),
    starting at ``rows[group_offset[g]]`` (one flat array, the surface's dtype); per patch ``i`` the groups
    that touch it, ``part_ptr[i]:part_ptr[i + 1]`` into ``part_group`` and ``part_col`` (the column of the
    patch's first sample in its group's rows). The displacement is ``base + sum_g w_g @ rows_g`` at
    ``columns[g]`` for pose weights ``w_g (F, group_count[g])``."""

    part_ptr: IntArray
    part_group: IntArray
    part_col: IntArray
    group_offset: IntArray
    group_stride: IntArray
    group_count: IntArray
    rows: Array
    columns: tuple[IntArray, ...]

    @classmethod
    def empty(cls, n_patches: int, dtype: Any) -> PatchRows:
        """No groups."""
        none = np.zeros(0, dtype=np.int64)
        return cls(np.zeros(n_patches + 1, dtype=np.int64), none, none, none, none, none,
                   np.zeros(0, dtype=dtype), ())

    @classmethod
    def build(cls, surface: PatchSurface, touched: Sequence[NDArray[np.bool_]], values: Any, dtype: Any) -> PatchRows:
        """``touched[g] (P,)``: the patches whose samples group ``g`` changes; ``values(g, columns)``: its rows
        ``(E_g, len(columns))`` at those patch-layout samples."""
        first, size = surface.patch_first, surface.patch_rows
        parts, blocks, offsets, strides, counts, columns = [], [], [], [], [], []
        offset = 0
        for g, mask in enumerate(touched):
            patches = np.flatnonzero(mask)
            cols = (np.concatenate([np.arange(first[i], first[i] + size[i]) for i in patches]) if len(patches)
                    else np.zeros(0, dtype=np.int64))
            block = np.ascontiguousarray(values(g, cols), dtype=dtype)
            starts = np.concatenate([[0], np.cumsum(size[patches])[:-1]]).astype(np.int64)
            parts += [(int(i), g, int(c)) for i, c in zip(patches, starts, strict=True)]
            blocks.append(block.ravel())
            offsets.append(offset)
            strides.append(len(cols))
            counts.append(block.shape[0])
            columns.append(cols)
            offset += block.size
        parts.sort(key=lambda t: t[0])  # stable: groups in order within a patch
        patch = np.array([t[0] for t in parts], dtype=np.int64)
        ptr = np.searchsorted(patch, np.arange(len(first) + 1)).astype(np.int64)
        return cls(ptr, np.array([t[1] for t in parts], dtype=np.int64), np.array([t[2] for t in parts],
                                                                                   dtype=np.int64),
                   np.array(offsets, dtype=np.int64), np.array(strides, dtype=np.int64),
                   np.array(counts, dtype=np.int64),
                   np.ascontiguousarray(np.concatenate(blocks) if blocks else np.zeros(0), dtype=dtype),
                   tuple(columns))

    def group(self, g: int) -> Array:
        """``(group_count[g], group_stride[g])`` the rows of group ``g`` (a view)."""
        o = int(self.group_offset[g])
        return self.rows[o:o + int(self.group_count[g]) * int(self.group_stride[g])].reshape(
            int(self.group_count[g]), int(self.group_stride[g]))


class PatchSurface:
    """Limit positions, unit normals and displaced positions at the level-``L`` vertices of a cage, fast.

    Built once per topology and level (see the module docstring). The level-``L`` vertices are grouped into the
    ``(s + 1)^2`` grids (``s = 2^(L - j)``) of faces of level ``j``: starting at ``k = min(base_level, L)``, a
    regular face (four interior corners of valence 4) is a bicubic B-spline patch of its 4 x 4 level-``j``
    neighbourhood, evaluated with a fixed basis matrix (one matrix product for all patches of a level); an
    irregular face is split into its four children at level ``j + 1``, down to ``max_level`` (``k + 1`` by
    default), where the faces still irregular (at an extraordinary vertex or the open boundary) use their rows of
    the limit and tangent operators as small dense blocks. ``dtype``: float64 (to rounding of the sparse
    operators) or float32. ``order``: a sort key per control face, so that a caller can keep faces that share
    data together.

    ``engine`` (:data:`ENGINES`): ``"numba"`` evaluates patch by patch in one compiled pass
    (:mod:`pipeline.core.surfacekernels`, :meth:`run`: positions, tangents, normal and ``T + d n`` of a patch in
    registers and small buffers, each vertex written once by the patch that owns it); ``"numpy"`` is the
    reference: all regular patches of a level in one BLAS product per ``chunk`` patches, then numpy's
    element-wise passes over the chunk and one gather to vertex order. Both agree to rounding (1e-15 m in
    float64). Patches of more than 65 x 65 samples (``L - k > 6``) use numpy.

    The *patch layout* (``M`` samples) lists each patch's grid in turn; :attr:`patch_vertex` ``(M,)`` is the
    vertex at each position, :attr:`take` ``(N,)`` a position of each vertex (the first), :attr:`patch_first`
    and :attr:`patch_rows` ``(P,)`` each patch's first sample and sample count, :attr:`chunks` the numpy
    engine's ``(lo, hi)`` sample ranges. Checked against ``Subdivision.limit`` when built (with its engine).
    """

    def __init__(self, subdivision: Subdivision, level: int, base_level: int = DEFAULT_BASE_LEVEL,
                 dtype: type = np.float64, chunk: int = 40, order: ArrayLike | None = None,
                 max_level: int | None = None, engine: str = "numba") -> None:
        if engine not in ENGINES:
            raise ValueError(f"engine: expected one of {', '.join(ENGINES)}, got {engine!r}")
        self.engine = engine
        sd = subdivision
        if not sd.all_quads:
            raise ValueError("subdivision: PatchSurface needs an all-quad cage")
        L = int(level)
        k = max(0, min(int(base_level), L))
        last = min(L, k + 1 if max_level is None else max(k, int(max_level)))
        self.level, self.base_level, self.dtype, self.chunk = L, k, np.dtype(dtype), max(1, int(chunk))
        self.n_verts = sd.vertex_count(L)
        self.n_points = sd.n_points
        grids = sd.face_grids(L)
        n0 = len(grids)
        key0 = np.zeros(n0) if order is None else np.asarray(order, dtype=np.float64)
        if key0.shape != (n0,):
            raise ValueError(f"order: expected one key per control face ({n0}), got {key0.shape}")
        pos_op, tan1, tan2 = sd.limit_matrix(L), *sd.tangent_matrices(L)
        stacked = sp.vstack([pos_op, tan1, tan2], format="csr")
        sets: list[_PatchSet] = []
        layout: list[IntArray] = []
        self.refine: dict[int, sp.csr_matrix] = {}
        candidates = np.arange(len(sd.faces(k)), dtype=np.int64)
        first = 0
        for j in range(k, last + 1):
            s = 2 ** (L - j)
            size = s + 1
            faces_j = sd.faces(j)
            cells = _child_cells(n0, j)
            sub = np.empty((len(faces_j), size, size), dtype=np.int64)
            for a in range(2**j):
                for b in range(2**j):
                    sub[cells[:, a, b]] = grids[:, a * s:a * s + size, b * s:b * s + size]
            corners = np.stack([sub[:, 0, 0], sub[:, s, 0], sub[:, s, s], sub[:, 0, s]], axis=1)
            if not (np.sort(corners, axis=1) == np.sort(faces_j, axis=1)).all():
                raise AssertionError("level-j faces do not match their level-L grids")  # a topology bug
            regular, grid = _regular_grid(faces_j, sd.vertex_count(j), corners, candidates)
            key = key0[candidates // 4**j]
            reg = np.argsort(key[regular], kind="stable")
            if regular.any():
                basis, deriv = _bspline(s)
                kron = np.concatenate([np.kron(basis, basis), np.kron(deriv, basis), np.kron(basis, deriv)], axis=0)
                faces = candidates[regular][reg]
                sets.append(_PatchSet(j, size * size, True, first, len(faces),
                                      grid=np.ascontiguousarray(grid[reg].reshape(-1, 16)),
                                      kron=np.ascontiguousarray(kron.T, dtype=self.dtype)))
                self.refine[j] = sp.csr_matrix(sd.refinement_matrix(j))
                layout.append(sub[faces].reshape(-1))
                first += len(faces)
            rest = candidates[~regular]
            rest = rest[np.argsort(key[~regular], kind="stable")]
            if len(rest) == 0:
                break
            if j < last:
                candidates = (4 * rest[:, None] + np.arange(4)[None, :]).reshape(-1)
                continue
            rows = sub[rest].reshape(len(rest), -1)
            supports, blocks = [], []
            n = pos_op.shape[0]
            for r in rows:
                block = stacked[np.concatenate([r, r + n, r + 2 * n])]
                support = np.unique(block.indices)
                supports.append(support)
                blocks.append(block[:, support].toarray())  # (3R, K)
            width = max(len(x) for x in supports)
            support_arr = np.zeros((len(rest), width), dtype=np.int64)
            weights = np.zeros((len(rest), width, 3 * size * size), dtype=self.dtype)
            for i, (sup, block) in enumerate(zip(supports, blocks, strict=True)):
                support_arr[i, :len(sup)] = sup
                weights[i, :len(sup)] = block.T
            sets.append(_PatchSet(j, size * size, False, first, len(rest), support=support_arr, weights=weights,
                                  support_count=np.array([len(x) for x in supports], dtype=np.int64)))
            layout.append(rows.reshape(-1))
            first += len(rest)
        self.sets = tuple(sets)
        self.n_patches = first
        self.patch_vertex = np.concatenate(layout)  # (M,)
        _, at = np.unique(self.patch_vertex, return_index=True)
        if len(at) != self.n_verts:
            raise AssertionError("patches do not cover every vertex")
        self.take = at
        self._work = []  # (set, lo, hi patches within the set, sample offset)
        offset = 0
        for ps_ in self.sets:
            for lo in range(0, ps_.count, self.chunk):
                hi = min(lo + self.chunk, ps_.count)
                self._work.append((ps_, lo, hi, offset))
                offset += (hi - lo) * ps_.rows
        self.chunks = [(o, o + (hi - lo) * st.rows) for st, lo, hi, o in self._work]
        self.n_regular = sum(st.count for st in self.sets if st.regular)
        starts = np.cumsum([0] + [st.count * st.rows for st in self.sets])
        self.patch_first = np.concatenate([starts[i] + st.rows * np.arange(st.count, dtype=np.int64)
                                           for i, st in enumerate(self.sets)])  # (P,) each patch's first sample
        self.patch_rows = np.concatenate([np.full(st.count, st.rows, dtype=np.int64) for st in self.sets])
        side = max(isqrt(st.rows) for st in self.sets)
        if self.engine == "numba" and (side > sk.HS or side * side > sk.RS):
            self.engine = "numpy"  # patches larger than the kernels' buffers (2^(L - k) > 64)
        self._kernel = self._kernel_layout()
        self._probe = np.zeros(1, dtype=self.dtype)
        self._empty2 = np.zeros((1, 0), dtype=self.dtype)
        self._empty3 = np.zeros((1, 0, 3), dtype=self.dtype)
        self._no_rows = PatchRows.empty(self.n_patches, self.dtype)
        self._check(sd)

    def _kernel_layout(self) -> dict[str, Any]:
        """The arrays of :func:`pipeline.core.surfacekernels.evaluate_patches` (its docstring): the level points
        (the refinement rows that the B-spline patches read, restricted to those), the patches, the bases."""
        rows, grids, offset = [], [], self.n_points
        for j, r in self.refine.items():
            sets = [st for st in self.sets if st.regular and st.level == j]
            used = np.unique(np.concatenate([st.grid.ravel() for st in sets]))
            rows.append(r[used])
            for st in sets:
                grids.append(offset + np.searchsorted(used, st.grid))
            offset += len(used)
        refine = sp.csr_matrix(sp.vstack(rows, format="csr") if rows else sp.csr_matrix((0, self.n_points)))
        refine.sort_indices()
        kinds, items, sizes = [], [], []
        support_ptr, supports, dense_ptr, dense = [0], [], [0], []
        n_grid = 0
        for st in self.sets:
            side = isqrt(st.rows)
            sizes.append(np.full(st.count, side, dtype=np.int64))
            kinds.append(np.full(st.count, 0 if st.regular else 1, dtype=np.int64))
            if st.regular:
                items.append(n_grid + np.arange(st.count, dtype=np.int64))
                n_grid += st.count
                continue
            items.append(len(support_ptr) - 1 + np.arange(st.count, dtype=np.int64))
            for i in range(st.count):
                k = int(st.support_count[i])
                supports.append(st.support[i, :k])
                support_ptr.append(support_ptr[-1] + k)
                dense.append(st.weights[i, :k].ravel())
                dense_ptr.append(dense_ptr[-1] + dense[-1].size)
        s_max = int(max(np.concatenate(sizes))) if sizes else 1
        bases = np.zeros((s_max + 1, 2, s_max, 4), dtype=self.dtype)
        for side in np.unique(np.concatenate(sizes)) if sizes else ():
            basis, deriv = _bspline(int(side) - 1)
            bases[side, 0, :side], bases[side, 1, :side] = basis, deriv
        dest = np.full(len(self.patch_vertex), -1, dtype=np.int64)
        dest[self.take] = np.arange(self.n_verts)
        box = np.zeros((self.n_patches, 4), dtype=np.int64)  # (a0, a1, b0, b1): the samples a patch owns
        for i, (m0, rows) in enumerate(zip(self.patch_first, self.patch_rows, strict=True)):
            side = isqrt(int(rows))
            own = (dest[m0:m0 + rows] >= 0).reshape(side, side)
            a, b = np.flatnonzero(own.any(axis=1)), np.flatnonzero(own.any(axis=0))
            if len(a):
                box[i] = a[0], a[-1] + 1, b[0], b[-1] + 1

        def cat(parts: list[Array], dtype: Any) -> Array:
            return np.ascontiguousarray(np.concatenate(parts) if parts else np.zeros(0), dtype=dtype)

        return {
            "refine": (np.asarray(refine.indptr, dtype=np.int64), np.asarray(refine.indices, dtype=np.int64),
                       np.asarray(refine.data, dtype=np.float64)),
            "kind": cat(kinds, np.int64), "first": np.ascontiguousarray(self.patch_first, dtype=np.int64),
            "size": cat(sizes, np.int64), "box": box, "item": cat(items, np.int64), "bases": bases,
            "grid": np.ascontiguousarray(np.concatenate(grids) if grids else np.zeros((0, 16)), dtype=np.int64),
            "support_ptr": np.array(support_ptr, dtype=np.int64), "support": cat(supports, np.int64),
            "dense_ptr": np.array(dense_ptr, dtype=np.int64), "dense": cat(dense, self.dtype), "dest": dest,
        }

    def _check(self, sd: Subdivision) -> None:
        rng = np.random.default_rng(0)
        points = rng.standard_normal((self.n_points, 3))
        ref_x, ref_n, _ = sd.limit(points, self.level)
        x, nrm = self.limit(points)
        scale = np.abs(ref_x).max()
        tol = 1e-9 if self.dtype == np.float64 else 1e-4
        if np.abs(x - ref_x).max() > tol * scale or np.nanmax(np.abs(nrm - ref_n)) > 1e3 * tol:
            raise AssertionError("PatchSurface disagrees with Subdivision.limit")  # a bug, not bad input

    def _blocks(self, st: _PatchSet, lo: int, hi: int, points: Array, levels: dict[int, Array]) -> Array:
        """``(3 coordinates, C patches, 3 quantities, R)`` positions, d/du, d/dv of patches ``lo:hi`` of ``st``."""
        c = hi - lo
        if st.regular:
            g = levels[st.level][:, st.grid[lo:hi]].reshape(3 * c, 16)
            return (g @ st.kron).reshape(3, c, 3, st.rows)
        x = np.ascontiguousarray(points[:, st.support[lo:hi]].transpose(1, 0, 2))  # (C, 3, K)
        return np.matmul(x, st.weights[lo:hi]).reshape(c, 3, 3, st.rows).transpose(1, 0, 2, 3)

    def _prepare(self, points: ArrayLike) -> tuple[Array, dict[int, Array]]:
        p = np.asarray(points, dtype=np.float64)
        if p.shape != (self.n_points, 3):
            raise ValueError(f"points: expected shape ({self.n_points}, 3), got {p.shape}")
        levels = {j: np.ascontiguousarray((r @ p).T, dtype=self.dtype) for j, r in self.refine.items()}
        return np.ascontiguousarray(p.T, dtype=self.dtype), levels

    def _cages(self, points: ArrayLike) -> Array:
        p = np.asarray(points, dtype=np.float64)
        if p.shape[-2:] != (self.n_points, 3) or p.ndim not in (2, 3):
            raise ValueError(f"points: expected shape ({self.n_points}, 3), got {p.shape}")
        return np.ascontiguousarray(p.reshape(-1, self.n_points, 3))

    def run(self, cages: ArrayLike, mode: int, out: Array, normals: Array | None = None,
            base: Array | None = None, rows: PatchRows | None = None, weights: Array | None = None) -> Array:
        """The compiled evaluation (:func:`pipeline.core.surfacekernels.evaluate_patches`) of ``F`` poses into
        ``out (F, N, 3)`` (C-contiguous, the surface's dtype), vertex order.

        ``cages (F, C, 3)``: the control points; ``mode``: one of ``surfacekernels.MODE_*``; ``normals``: the
        ``(F, N, 3)`` unit normals' output of ``MODE_NORMALS``; ``base (1 or F, M)``: the displacement in the
        patch layout (``MODE_DISPLACED``), to which ``rows`` (:class:`PatchRows`) add ``weights (F, G, E)``
        times their rows. Returns ``out``."""
        k = self._kernel
        p = self._cages(cages)
        if out.shape != (len(p), self.n_verts, 3) or out.dtype != self.dtype or not out.flags.c_contiguous:
            raise ValueError(f"out: expected a C-contiguous {self.dtype} array of shape {(len(p), self.n_verts, 3)}")
        if normals is None:
            normals = self._empty3
        if base is None:
            base = self._empty2
        if rows is None:
            rows, weights = self._no_rows, self._empty3
        elif weights is None or weights.shape[:2] != (len(p), len(rows.group_count)):
            raise ValueError("weights: expected (F, G, E) pose weights for the rows' groups")
        pts = sk.level_points(p, *k["refine"], self._probe)
        sk.evaluate_patches(out, normals, mode, pts, k["kind"], k["first"], k["size"], k["box"], k["item"],
                            k["bases"], k["grid"], k["support_ptr"], k["support"], k["dense_ptr"], k["dense"],
                            k["dest"], np.ascontiguousarray(base, dtype=self.dtype), rows.part_ptr, rows.part_group,
                            rows.part_col, rows.group_offset, rows.group_stride, rows.group_count, rows.rows,
                            np.ascontiguousarray(weights, dtype=self.dtype))
        return out

    def limit(self, points: ArrayLike) -> tuple[Array, Array]:
        """``(positions (N, 3), unit normals (N, 3))`` of control points ``(C, 3)``, as ``Subdivision.limit``."""
        if self.engine == "numpy":
            return self._limit_numpy(points)
        p = np.asarray(points, dtype=np.float64)
        if p.shape != (self.n_points, 3):
            raise ValueError(f"points: expected shape ({self.n_points}, 3), got {p.shape}")
        out = np.empty((1, self.n_verts, 3), dtype=self.dtype)
        nrm = np.empty_like(out)
        self.run(p[None], sk.MODE_NORMALS, out, normals=nrm)
        return out[0].astype(np.float64), nrm[0].astype(np.float64)

    def _limit_numpy(self, points: ArrayLike) -> tuple[Array, Array]:
        p, levels = self._prepare(points)
        pos = np.empty((3, len(self.patch_vertex)), dtype=self.dtype)
        nrm = np.empty_like(pos)
        for st, lo, hi, offset in self._work:
            y = self._blocks(st, lo, hi, p, levels)
            a = slice(offset, offset + (hi - lo) * st.rows)
            pos[:, a] = y[:, :, 0].reshape(3, -1)
            n = np.stack(_cross(y[:, :, 1], y[:, :, 2]))
            with np.errstate(divide="ignore", invalid="ignore"):
                n /= np.sqrt((n * n).sum(axis=0))
            nrm[:, a] = n.reshape(3, -1)
        return pos[:, self.take].T.astype(np.float64), nrm[:, self.take].T.astype(np.float64)

    def _patch_displacement(self, displacement: ArrayLike | None, patch_layout: bool) -> Array | None:
        if displacement is None:
            return None
        d = np.asarray(displacement, dtype=self.dtype)
        n = len(self.patch_vertex) if patch_layout else self.n_verts
        if d.shape != (n,):
            raise ValueError(f"displacement: expected shape ({n},), got {d.shape}")
        return d if patch_layout else d[self.patch_vertex]

    def displaced(self, points: ArrayLike, displacement: ArrayLike | None, patch_layout: bool = False,
                  out: Array | None = None) -> Array:
        """``(N, 3)`` positions ``T + d n`` (eq. 1) for control points ``(C, 3)`` and ``displacement`` metres along
        the unit normal, ``(N,)`` per vertex or ``(M,)`` in the patch layout (``patch_layout=True``); None gives
        the limit surface ``T`` alone, without computing normals. ``out``: an ``(N, 3)`` array to write into."""
        if self.engine == "numpy":
            return self._displaced_numpy(points, displacement, patch_layout, out)
        p = self._cages(points)
        if p.shape[0] != 1 or np.ndim(points) != 2:
            raise ValueError(f"points: expected shape ({self.n_points}, 3), got {np.shape(points)}")
        d = self._patch_displacement(displacement, patch_layout)
        direct = out is not None and out.dtype == self.dtype and out.flags.c_contiguous
        result = out[None] if direct else np.empty((1, self.n_verts, 3), dtype=self.dtype)
        if d is None:
            self.run(p, sk.MODE_POSITIONS, result)
        else:
            self.run(p, sk.MODE_DISPLACED, result, base=d[None])
        if out is None:
            return result[0]
        if not direct:
            out[...] = result[0]
        return out

    def _displaced_numpy(self, points: ArrayLike, displacement: ArrayLike | None, patch_layout: bool = False,
                         out: Array | None = None) -> Array:
        p, levels = self._prepare(points)
        work = np.empty((3, len(self.patch_vertex)), dtype=self.dtype)
        d_patch = self._patch_displacement(displacement, patch_layout)
        for st, lo, hi, offset in self._work:
            y = self._blocks(st, lo, hi, p, levels)
            c = hi - lo
            a = slice(offset, offset + c * st.rows)
            o = work[:, a].reshape(3, c, st.rows)
            if d_patch is None:
                o[...] = y[:, :, 0]
                continue
            n = np.empty((3, c, st.rows), dtype=self.dtype)
            du, dv = y[:, :, 1], y[:, :, 2]
            for k, (i, j) in enumerate(((1, 2), (2, 0), (0, 1))):
                np.multiply(du[i], dv[j], out=n[k])
                n[k] -= du[j] * dv[i]
            t = np.einsum("i...,i...->...", n, n)
            np.sqrt(t, out=t)
            with np.errstate(divide="ignore", invalid="ignore"):
                np.divide(d_patch[a].reshape(c, st.rows), t, out=t)
            np.multiply(n, t, out=o)
            o += y[:, :, 0]
        result = np.empty((self.n_verts, 3), dtype=self.dtype) if out is None else out
        result.T[...] = np.take(work, self.take, axis=1)
        return result


def _cross(a: Array, b: Array) -> tuple[Array, Array, Array]:
    """The cross product of two ``(3, ...)`` coordinate-first arrays, as three arrays."""
    nx = a[1] * b[2]
    nx -= a[2] * b[1]
    ny = a[2] * b[0]
    ny -= a[0] * b[2]
    nz = a[0] * b[1]
    nz -= a[1] * b[0]
    return nx, ny, nz


# ----------------------------------------------------------------------------------------------
# Groups: one data set on one side


@dataclass(frozen=True)
class Group:
    """One data set on one side: ``name`` (``"arm.l"``, ``"torso"``), ``dataset``, ``side`` (``"l"``, ``"r"`` or
    None), ``examples (E_g,)`` indices into :attr:`PosableBody.examples` (the data set's scans and the reference)
    and their pose ``features`` (left-side convention)."""

    name: str
    dataset: str
    side: str | None
    examples: IntArray
    features: ps.PoseFeatures

    @property
    def mirrored(self) -> bool:
        """The right side: poses are mirrored onto the left examples, displacements read at mirror samples."""
        return self.side == "r"


@dataclass(frozen=True)
class _Rbf:
    model: ps.CardinalRBF
    members: IntArray  # (E_g,) the centre each group example belongs to
    counts: Array  # (centres,) examples per centre


@dataclass
class _Plan:
    """The displacement of one blend at one level, in the surface's patch layout (``M`` samples): ``base (M,)``
    (the reference's displacement, or 0), the groups' ``rows`` (:class:`PatchRows`: blend weight times
    displacement, or times its change from the reference, on the patches where the blend weight is not 0), and
    per group the columns ``keep (E'_g,)`` of its pose weights that the rows stand for."""

    base: Array
    rows: PatchRows
    keep: list[IntArray]


@dataclass
class _Level:
    level: int
    faces: IntArray
    mirror: IntArray
    bind_positions: Array
    displacement: Array  # (E, N)
    regions: dict[str, NDArray[np.bool_]]
    atlas_index: IntArray  # (N,) the same point's vertex at the atlas level
    surface: PatchSurface | None = None
    weights: dict[str, Array] = field(default_factory=dict)  # blend -> (G, N)
    static: Array | None = None  # (M,) the reference's displacement in the patch layout, surface dtype
    plans: dict[str, _Plan] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------
# The body



def undetermined_examples(datasets: Mapping[str, str], underdetermined: Sequence[tuple[str, str]]
                          ) -> dict[str, tuple[str, ...]]:
    """``scan -> joints``: the examples whose pose the solve could not determine on their own data set's joints.

    ``datasets``: each example scan's data set; ``underdetermined``: the solve report's ``(scan, joint)`` pairs.
    Such an example's pose there is a guess, so the body leaves it out of its data set (``drop_underdetermined``)
    and ``evaluate`` reports its displacement apart from the others'.
    """
    out: dict[str, tuple[str, ...]] = {}
    for scan, dataset in datasets.items():
        if dataset not in ps.DATASET_JOINTS:
            continue
        spec = ps.DATASET_JOINTS[dataset]
        own = {f"l_{j}" if spec.sided else j for j in spec.quaternion + spec.axis}
        bad = tuple(sorted(j for s, j in underdetermined if s == scan and j in own))
        if bad:
            out[scan] = bad
    return out


class PosableBody:
    """The posable model of an asset (module docstring). Build with :meth:`load` or :meth:`from_data`.

    ``method``: the default of :data:`METHODS`; ``k``: eq. 5's neighbours; ``level``: the default evaluation
    level (the atlas level when None; at most that); ``blend``: one of :data:`BLENDS`; ``blend_width``: eq. 6's
    overlap width ``x``, metres along the bind-pose surface; ``edits``, ``girth``: see :func:`edit_rig`;
    ``dtype``: float64 or float32 arithmetic for the surface (:class:`PatchSurface`); ``base_level``: its patches;
    ``drop_underdetermined``: leave out of its data set an example whose solve report lists one of the data set's
    joints as underdetermined (its pose there is a guess, so its shape would be interpolated at the wrong
    place in pose space); :attr:`dropped` names them. ``rbf``: the ``(kernel, degree)`` of the cardinal RBFs
    (:func:`pipeline.core.posespace.cardinal_rbf`): Sloan et al.'s cubic with a linear term by default, which
    gives the large weights the paper reports on quaternion coordinates; ``("linear", 0)`` is tamer.
    ``engine``: :class:`PatchSurface`'s (:data:`ENGINES`); with ``"numba"``, :meth:`evaluate` and
    :meth:`evaluate_many` also skin the cage and compute the k-NN weights compiled (equal to
    :meth:`posed_cages` and :meth:`pose_weights` to rounding); with ``"numpy"`` everything is the reference.
    """

    def __init__(self, data: BodyData, method: str = "knn", k: int = ps.DEFAULT_K, level: int | None = None, *,
                 blend: str = "delta", blend_width: float = DEFAULT_BLEND_WIDTH,
                 edits: Mapping[str, float] | None = None, girth: float | Mapping[str, float] | None = None,
                 dtype: type = np.float64, base_level: int = DEFAULT_BASE_LEVEL,
                 drop_underdetermined: bool = True, rbf: tuple[str, int] = ("cubic", 1),
                 engine: str = "numba") -> None:
        if method not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
        if blend not in BLENDS:
            raise ValueError(f"blend: expected one of {', '.join(BLENDS)}, got {blend!r}")
        if isinstance(k, bool) or int(k) != k or k < 1:
            raise ValueError(f"k: expected a positive integer, got {k!r}")
        if not np.isfinite(blend_width) or blend_width <= 0:
            raise ValueError(f"blend_width: expected a positive width in metres, got {blend_width!r}")
        if engine not in ENGINES:
            raise ValueError(f"engine: expected one of {', '.join(ENGINES)}, got {engine!r}")
        self.engine = engine
        self.data = data
        self.method, self.k, self.blend, self.blend_width = method, int(k), blend, float(blend_width)
        self.dtype, self.base_level = np.dtype(dtype), int(base_level)
        self.edits = dict(edits or {})
        self.girth = girth
        self.subdivision = Subdivision(np.full(len(data.cage_faces), 4), data.cage_faces.ravel(),
                                       len(data.cage_points))
        self.level = data.atlas_level if level is None else self._check_level(level)
        rig = edit_rig(data, edits, girth) if (edits or girth is not None) else \
            EditedRig(data.kinematics, data.bind, data.cage_points)
        self.kinematics, self.bind, self.cage_points = rig.kinematics, rig.bind, rig.cage_points
        self._influences = influence_matrix(data.joint_indices, data.joint_weights, len(data.joint_names))
        self.examples = tuple(e.scan for e in data.examples)
        self.reference = data.reference
        self._ref = self.examples.index(self.reference)
        self.drop_underdetermined = bool(drop_underdetermined)
        self.rbf = (str(rbf[0]), int(rbf[1]))
        self.dropped = self._dropped() if self.drop_underdetermined else {}
        self.groups = self._make_groups()
        self._geometries: dict[int, _Level] = {}
        self._rbf: dict[tuple[int, int], _Rbf] = {}
        self._kernel_inputs: dict[str, Any] | None = None

    # -- construction ---------------------------------------------------------------------------------

    @classmethod
    def load(cls, asset_dir: str | Path, method: str = "knn", k: int = ps.DEFAULT_K, level: int | None = None,
             **options: Any) -> PosableBody:
        """The body of a built asset (through the displace stage); ``options`` as the constructor's."""
        return cls(read_body_data(asset_dir), method, k, level, **options)

    @classmethod
    def from_data(cls, data: BodyData, method: str = "knn", k: int = ps.DEFAULT_K, level: int | None = None,
                  **options: Any) -> PosableBody:
        """The body of arrays already in memory (tests, synthetic assets)."""
        return cls(data, method, k, level, **options)

    def edited(self, edits: Mapping[str, float] | None = None,
               girth: float | Mapping[str, float] | None = None) -> PosableBody:
        """A new body with these edits (replacing this body's), sharing its data and options."""
        return PosableBody(self.data, self.method, self.k, self.level, blend=self.blend,
                           blend_width=self.blend_width, edits=edits, girth=girth, dtype=self.dtype,
                           base_level=self.base_level, drop_underdetermined=self.drop_underdetermined, rbf=self.rbf,
                           engine=self.engine)

    def _check_level(self, level: int) -> int:
        if isinstance(level, bool) or int(level) != level or not 0 <= level <= self.data.atlas_level:
            raise ValueError(f"level: expected an integer in [0, {self.data.atlas_level}] (the atlas level), "
                             f"got {level!r}")
        return int(level)

    def _dropped(self) -> dict[str, tuple[str, ...]]:
        """Examples whose pose the solve could not determine on their data set's joints, with those joints."""
        return undetermined_examples({e.scan: e.dataset for e in self.data.examples}, self.data.underdetermined)

    def _make_groups(self) -> tuple[Group, ...]:
        names = self.data.joint_names
        out = []
        for ds in DATASETS:
            members = [i for i, e in enumerate(self.data.examples) if e.dataset == ds and e.scan not in self.dropped]
            if not members:
                continue
            idx = np.array([self._ref, *members], dtype=np.int64)
            rot = np.stack([self.data.examples[i].rotations for i in idx])
            ang = np.stack([self.data.examples[i].angles for i in idx])
            feats = ps.dataset_features(ds, names, rot, ang, "l")
            sides = ("l", "r") if ps.DATASET_JOINTS[ds].sided else (None,)
            out += [Group(f"{ds}.{side}" if side else ds, ds, side, idx, feats) for side in sides]
        return tuple(out)

    # -- per-level data ---------------------------------------------------------------------------------

    def _geometry(self, L: int) -> _Level:
        """The pose-independent data of level ``L`` without its surface evaluator (cached)."""
        if L in self._geometries:
            return self._geometries[L]
        sd = self.subdivision
        faces = sd.faces(L)
        mirror = mirror_sample_map(sd, L, self.data.point_mirror, self.data.face_mirror)
        bind_positions, _, _ = sd.limit(self.data.cage_points, L)
        step = 2 ** (self.data.atlas_level - L)
        atlas_grids = sd.face_grids(self.data.atlas_level)[:, ::step, ::step]
        grids = sd.face_grids(L)
        index = np.zeros(sd.vertex_count(L), dtype=np.int64)
        index[grids] = atlas_grids
        displacement = np.stack([e.displacement[index] for e in self.data.examples])
        regions = {}
        for ds in DATASETS:
            inside = np.zeros(len(index), dtype=bool)
            tagged = np.array([ds in sets for sets in self.data.face_datasets])
            inside[grids[tagged].ravel()] = True
            regions[ds] = inside
        lv = _Level(L, faces, mirror, bind_positions, displacement, regions, index)
        self._geometries[L] = lv
        return lv

    def _level_data(self, level: int | None) -> _Level:
        L = self.level if level is None else self._check_level(level)
        lv = self._geometry(L)
        if lv.surface is None:
            # Patches in the order of the groups that touch their control face, so that chunks share groups.
            grids = self.subdivision.face_grids(L)
            touched = self._group_weights(lv, self.blend)[:, grids.reshape(len(grids), -1)] > 0  # (G, F0, R)
            code = (touched.any(axis=2) * (2 ** np.arange(len(self.groups)))[:, None]).sum(axis=0)
            lv.surface = PatchSurface(self.subdivision, L, self.base_level, self.dtype, order=code,
                                      engine=self.engine)
        return lv

    def _side_coordinate(self, lv: _Level) -> Array:
        """``x_sym (N,)``: half the difference of a sample's and its mirror's bind ``x``, exactly antisymmetric."""
        x = lv.bind_positions[:, 0]
        return 0.5 * (x - x[lv.mirror])

    def _group_weights(self, lv: _Level, blend: str) -> Array:
        """``(G, N)``: eq. 6 blend weights (``"paper"``) or the ramps ``a_g`` (``"delta"``), computed on the
        atlas level's samples (the finest, where distances along the surface are most accurate) and read at
        the same points on coarser levels, so that every level samples one surface."""
        if blend in lv.weights:
            return lv.weights[blend]
        if lv.level != self.data.atlas_level:
            w = self._group_weights(self._geometry(self.data.atlas_level), blend)[:, lv.atlas_index]
            lv.weights[blend] = w
            return w
        if not self.groups:  # the reference scan alone: no data set to blend, the reference everywhere
            lv.weights[blend] = np.zeros((0, len(lv.bind_positions)))
            return lv.weights[blend]
        xs = self._side_coordinate(lv)
        h = 0.5 * self.blend_width
        masks = []
        for g in self.groups:
            m = lv.regions[g.dataset].copy()
            if g.side == "l":
                m &= xs >= (-h if blend == "paper" else 0.0)
            elif g.side == "r":
                m &= xs <= (h if blend == "paper" else 0.0)
            masks.append(m)
        membership = np.stack(masks)
        if blend == "paper":
            w = ps.blend_weights(membership, lv.faces, self.blend_width, lv.bind_positions)
        else:
            # Each group's distance outside its region (row 2g), its region the other set (row 2g + 1): every
            # sample is covered by each pair, so one call over all pairs (one graph) gives each pair's own answer.
            pairs = np.stack([r for m in membership for r in (~m, m)])
            outside = ps.boundary_distances(pairs, lv.faces, lv.bind_positions, limit=2.0 * self.blend_width)[0::2]
            w = 1.0 - ps.cosine_blend(outside, self.blend_width)
        lv.weights[blend] = w
        return w

    def _plan(self, lv: _Level, blend: str) -> _Plan:
        if blend in lv.plans:
            return lv.plans[blend]
        weights = self._group_weights(lv, blend)
        surface = lv.surface
        pv = surface.patch_vertex
        ref = lv.displacement[self._ref]
        keep = [np.flatnonzero(g.examples != self._ref) if blend == "delta" else np.arange(len(g.examples))
                for g in self.groups]
        touched = [np.logical_or.reduceat(weights[gi, pv] > 0.0, surface.patch_first) for gi in
                   range(len(self.groups))]

        def values(gi: int, cols: IntArray) -> Array:
            g = self.groups[gi]
            v = pv[cols]
            src = lv.mirror[v] if g.mirrored else v
            d = lv.displacement[g.examples[keep[gi]]][:, src]
            if blend == "delta":
                d = d - ref[src]
            return weights[gi, v] * d

        rows = PatchRows.build(surface, touched, values, self.dtype)
        base = (ref[pv] if blend == "delta" else np.zeros(len(pv))).astype(self.dtype)
        plan = _Plan(base, rows, keep)
        lv.plans[blend] = plan
        return plan

    # -- pose-space weights ----------------------------------------------------------------------------

    def _features(self, g: Group, poses: Poses) -> ps.PoseFeatures:
        f = ps.dataset_features(g.dataset, self.data.joint_names, poses.rotations, poses.angles,
                                "r" if g.mirrored else "l")
        return ps.mirror_features(f) if g.mirrored else f

    def _rbf_model(self, g: Group, exclude: int) -> _Rbf:
        key = (self.groups.index(g), exclude)
        if key in self._rbf:
            return self._rbf[key]
        coords = ps.rbf_coordinates(g.features)
        keep = np.flatnonzero(g.examples != exclude)
        centres: list[Array] = []
        members = np.full(len(g.examples), -1, dtype=np.int64)
        for i in keep:
            dist = [np.linalg.norm(coords[i] - c) for c in centres]
            if dist and min(dist) < _RBF_MERGE:
                members[i] = int(np.argmin(dist))
            else:
                members[i] = len(centres)
                centres.append(coords[i])
        c = np.array(centres)
        try:
            model = ps.cardinal_rbf(c, self.rbf[0], self.rbf[1])  # type: ignore[arg-type]
        except ValueError:  # examples in a hyperplane of their coordinates: no linear term
            model = ps.cardinal_rbf(c, "linear", 0)
        counts = np.bincount(members[keep], minlength=len(c)).astype(np.float64)
        out = _Rbf(model, members, counts)
        self._rbf[key] = out
        return out

    def pose_weights(self, poses: Poses, method: str | None = None, exclude: str | None = None) -> list[Array]:
        """Per group of :attr:`groups`, the weights ``w^p (F, E_g)`` of its examples for ``F`` poses (eq. 5 or
        the RBF's), each row summing to one. ``exclude``: an example scan given weight 0 everywhere (leave one
        out). Not defined for ``"template"`` and ``"static"``, which use no pose weights."""
        method = self.method if method is None else method
        if method not in ("nearest", "knn", "rbf"):
            raise ValueError(f"method: pose weights exist for nearest, knn and rbf, not {method!r}")
        ex = -1 if exclude is None else self.examples.index(exclude)
        if ex == self._ref:
            raise ValueError(f"exclude: the reference scan {self.reference!r} anchors every data set")
        out = []
        for g in self.groups:
            feats = self._features(g, poses)
            if method == "rbf":
                r = self._rbf_model(g, ex)
                cw = r.model.weights(ps.rbf_coordinates(feats))
                w = np.zeros((len(poses), len(g.examples)))
                live = r.members >= 0
                w[:, live] = cw[:, r.members[live]] / r.counts[r.members[live]]
            else:
                d = ps.pose_distances(feats, g.features)
                d[:, g.examples == ex] = np.inf
                w = ps.knn_weights(d, 1 if method == "nearest" else self.k)
            out.append(w)
        return out

    def example_weights(self, pose: Poses, method: str | None = None) -> dict[str, dict[str, float]]:
        """For one pose: per group name, each example scan's pose weight (those with a non-zero weight)."""
        weights = self.pose_weights(single_pose(pose), method)
        return {g.name: {self.examples[i]: float(v) for i, v in zip(g.examples, w[0], strict=True) if v != 0.0}
                for g, w in zip(self.groups, weights, strict=True)}

    def blend_weights(self, level: int | None = None, blend: str | None = None) -> Array:
        """``(G, N)`` per group of :attr:`groups` and level-``L`` sample: eq. 6's normalised blend weights
        (``blend="paper"``) or the ramps ``a_g`` of the changes (``"delta"``); the body's blend when None."""
        return self._group_weights(self._level_data(level), self.blend if blend is None else blend).copy()

    def example_support(self, blend: str | None = None) -> NDArray[np.bool_]:
        """``(E, N_A)`` bool per example of :attr:`examples` and atlas-level sample: the displacements the body
        ever reads from that example's texture, at any pose. An example is read where a group of its data set
        weighs in (:meth:`blend_weights` ``> 0``), at the mirror sample for a right-side group; in the
        ``"delta"`` blend the reference everywhere (it is the base). Elsewhere an example's texture holds what
        the scan saw, but no pose of the body shows it: a torso scan's arms, the right arm of a left-arm scan.
        """
        blend = self.blend if blend is None else blend
        lv = self._geometry(self.data.atlas_level)
        weights = self._group_weights(lv, blend)
        support = np.zeros((len(self.examples), len(lv.bind_positions)), dtype=bool)
        for g, w in zip(self.groups, weights, strict=True):
            read = np.flatnonzero(w > 0.0)
            if g.mirrored:
                read = lv.mirror[read]
            support[np.ix_(g.examples, read)] = True
        if blend == "delta" or not self.groups:
            support[self._ref] = True
        return support

    # -- evaluation --------------------------------------------------------------------------------------

    def faces(self, level: int | None = None) -> IntArray:
        """``(F_L, 4)`` the level-``L`` quads over the samples that :meth:`evaluate` returns (for meshing)."""
        return self._level_data(level).faces

    def triangles(self, level: int | None = None) -> IntArray:
        """``(2 F_L, 3)`` the quads split along their 0-2 diagonals."""
        q = self.faces(level)
        return np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])

    def sample_count(self, level: int | None = None) -> int:
        """``N``, the number of level-``L`` samples."""
        return self.subdivision.vertex_count(self.level if level is None else self._check_level(level))

    def frames(self, poses: Poses) -> Array:
        """World frames ``(F, J, 4, 4)`` of every joint (column vectors, metres), with the edited bones."""
        return kinematic_frames(self.data.parents, self.kinematics, poses)

    def posed_cage(self, pose: Poses) -> Array:
        """``(C, 3)`` the control points in one pose (dual-quaternion skinning, as UsdSkel bakes the cage)."""
        f = self.frames(single_pose(pose))[0]
        rot, trans = skinning_transforms(self.bind, f)
        return dual_quaternion(self.cage_points, self._influences, rot, trans)

    def posed_cages(self, poses: Poses) -> Array:
        """``(F, C, 3)`` the control points in ``F`` poses: :meth:`posed_cage` for all poses at once (the dual
        quaternions of every pose blended in one product)."""
        frames = self.frames(poses)
        f_count, j_count = frames.shape[:2]
        rot, trans = skinning_transforms(np.broadcast_to(self.bind, frames.shape).reshape(-1, 4, 4),
                                         frames.reshape(-1, 4, 4))
        rot, trans = rot.reshape(f_count, j_count, 4), trans.reshape(f_count, j_count, 3)
        w = self._influences.toarray()  # (C, J)
        pivot = np.argmax(w, axis=1)  # each point's dominant joint (the first of equal weights), as DQS aligns
        dual = 0.5 * hamilton_product(np.concatenate([np.zeros((f_count, j_count, 1)), trans], axis=2), rot)
        sign = np.where(np.einsum("fja,fca->fcj", rot, rot[:, pivot]) < 0.0, -1.0, 1.0)  # (F, C, J)
        b = np.einsum("cj,fcj,fjk->fck", w, sign, np.concatenate([rot, dual], axis=2))  # (F, C, 8)
        b /= np.linalg.norm(b[..., :4], axis=2, keepdims=True)
        w0, v0, we, ve = b[..., :1], b[..., 1:4], b[..., 4:5], b[..., 5:]
        t = 2.0 * (w0 * ve - we * v0 + np.cross(v0, ve))
        c = 2.0 * np.cross(v0, self.cage_points[None])
        return self.cage_points[None] + w0 * c + np.cross(v0, c) + t

    def template(self, pose: Poses, level: int | None = None) -> tuple[Array, Array]:
        """``(T (N, 3), n (N, 3))``: the posed template's limit positions and unit normals (metres)."""
        lv = self._level_data(level)
        assert lv.surface is not None
        return lv.surface.limit(self.posed_cage(pose))

    def _patch_displacement(self, lv: _Level, poses: Poses, method: str, exclude: str | None) -> Array | None:
        """``(F, M)`` the displacement in the surface's patch layout (None for the template)."""
        if method not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
        if method == "template":
            return None
        pv = lv.surface.patch_vertex
        if method == "static":
            return np.broadcast_to(lv.displacement[self._ref][pv].astype(self.dtype), (len(poses), len(pv)))
        plan = self._plan(lv, self.blend)
        weights = [np.ascontiguousarray(w[:, keep], dtype=self.dtype)
                   for w, keep in zip(self.pose_weights(poses, method, exclude), plan.keep, strict=True)]
        d = np.empty((len(poses), len(pv)), dtype=self.dtype)
        d[:] = plan.base
        for gi, w in enumerate(weights):
            if w.any():  # a group at the reference pose changes nothing (delta)
                d[:, plan.rows.columns[gi]] += w @ plan.rows.group(gi)
        return d

    def _pose_inputs(self) -> dict[str, Any]:
        """The arrays of :func:`~pipeline.core.surfacekernels.pose_cages` and
        :func:`~pipeline.core.surfacekernels.knn_pose_weights` (built once)."""
        if self._kernel_inputs is not None:
            return self._kernel_inputs
        w = sp.csr_array(self._influences)
        counts = np.diff(w.indptr)
        rows = np.repeat(np.arange(w.shape[0]), counts)
        padded = np.full((w.shape[0], max(1, int(counts.max(initial=0)))), -np.inf)
        padded[rows, np.arange(len(w.data)) - w.indptr[rows]] = w.data
        pivot = w.indices[w.indptr[:-1] + np.argmax(padded, axis=1)]  # as skinning.dual_quaternion chooses
        names = list(self.data.joint_names)
        g_count = len(self.groups)
        e_max = max(len(g.examples) for g in self.groups) if self.groups else 1
        quat_cols = np.full((g_count, 2), -1, dtype=np.int64)
        angle_cols = np.full((g_count, 3), -1, dtype=np.int64)
        quats = np.zeros((g_count, e_max, 2, 4))
        angles = np.zeros((g_count, e_max, 3))
        for gi, g in enumerate(self.groups):
            spec = ps.DATASET_JOINTS[g.dataset]
            side = "r" if g.mirrored else "l"
            for cols, base in ((quat_cols, spec.quaternion), (angle_cols, spec.axis)):
                for c, b in enumerate(base):
                    cols[gi, c] = names.index(f"{side}_{b}" if spec.sided else b)
            quats[gi, :len(g.examples), :len(spec.quaternion)] = g.features.quaternions
            angles[gi, :len(g.examples), :len(spec.axis)] = g.features.angles
        self._kernel_inputs = {
            "cage": (np.ascontiguousarray(self.data.parents, dtype=np.int64),
                     np.ascontiguousarray(self.kinematics.bone_translations, dtype=np.float64),
                     np.ascontiguousarray(self.bind, dtype=np.float64),
                     np.ascontiguousarray(self.cage_points, dtype=np.float64),
                     np.ascontiguousarray(self.data.joint_indices, dtype=np.int64),
                     np.ascontiguousarray(self.data.joint_weights, dtype=np.float64),
                     np.ascontiguousarray(pivot, dtype=np.int64)),
            "groups": (quat_cols, angle_cols, np.array([g.mirrored for g in self.groups], dtype=np.bool_),
                       quats, angles, np.array([len(g.examples) for g in self.groups], dtype=np.int64)),
        }
        return self._kernel_inputs

    def _kernel_poses(self, poses: Poses) -> tuple[Array, Array, Array]:
        """The arrays of ``poses`` for the kernels, checked: ``rotations (F, J, 4)`` (finite, none zero),
        ``angles (F, J)``, ``base_translation (F, 3)``."""
        j_count = len(self.data.joint_names)
        rot = np.ascontiguousarray(poses.rotations, dtype=np.float64)
        ang = np.ascontiguousarray(poses.angles, dtype=np.float64)
        base = np.ascontiguousarray(poses.base_translation, dtype=np.float64)
        f_count = len(base)
        if rot.shape != (f_count, j_count, 4) or ang.shape != (f_count, j_count) or base.shape != (f_count, 3):
            raise ValueError(f"poses: expected rotations ({f_count}, {j_count}, 4), angles ({f_count}, {j_count}) "
                             f"and base translations ({f_count}, 3), got {rot.shape}, {ang.shape}, {base.shape}")
        if not (np.isfinite(rot).all() and np.isfinite(ang).all() and np.isfinite(base).all()):
            raise ValueError("poses: expected finite rotations, angles and translations")
        if (np.einsum("fjq,fjq->fj", rot, rot) == 0.0).any():
            raise ValueError("poses: a zero quaternion is not a rotation")
        return rot, ang, base

    def _kernel_cages(self, poses: Poses) -> Array:
        """``(F, C, 3)`` :meth:`posed_cages` compiled (:func:`~pipeline.core.surfacekernels.pose_cages`)."""
        rot, _, base = self._kernel_poses(poses)
        parents, bones, bind, points, joints, weights, pivot = self._pose_inputs()["cage"]
        return sk.pose_cages(parents, bones, rot, base, bind, points, joints, weights, pivot)

    def _kernel_weights(self, poses: Poses, method: str, exclude: str | None, keep: list[IntArray]) -> Array:
        """``(F, G, E)`` the pose weights of :meth:`pose_weights` in the columns ``keep`` of each group, in the
        body's dtype: compiled for ``"knn"`` and ``"nearest"``, through :meth:`pose_weights` otherwise."""
        e_max = max(1, max((len(x) for x in keep), default=1))
        out = np.zeros((len(poses), len(self.groups), e_max), dtype=self.dtype)
        if method not in ("knn", "nearest"):
            for gi, (w, cols) in enumerate(zip(self.pose_weights(poses, method, exclude), keep, strict=True)):
                out[:, gi, :len(cols)] = w[:, cols]
            return out
        ex = -1 if exclude is None else self.examples.index(exclude)
        if ex == self._ref:
            raise ValueError(f"exclude: the reference scan {self.reference!r} anchors every data set")
        rot, ang, _ = self._kernel_poses(poses)
        excluded = np.array([int(np.flatnonzero(g.examples == ex)[0]) if ex in g.examples else -1
                             for g in self.groups], dtype=np.int64)
        columns = np.full((len(self.groups), e_max), -1, dtype=np.int64)
        for gi, cols in enumerate(keep):
            columns[gi, :len(cols)] = cols
        quat_cols, angle_cols, mirrored, quats, angles, counts = self._pose_inputs()["groups"]
        sk.knn_pose_weights(out, rot, ang, quat_cols, angle_cols, mirrored, quats, angles, counts, excluded, columns,
                            1 if method == "nearest" else self.k)
        return out

    def _surface(self, lv: _Level, poses: Poses, method: str, exclude: str | None) -> Array:
        """``(F, N, 3)`` eq. 1-2 for ``F`` poses in one compiled pass (:meth:`PatchSurface.run`): the cages and
        the k-NN weights compiled too, the displacement summed patch by patch from the plan's rows."""
        if method not in METHODS:
            raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
        surface = lv.surface
        cages = self._kernel_cages(poses)
        out = np.empty((len(poses), surface.n_verts, 3), dtype=self.dtype)
        if method == "template":
            return surface.run(cages, sk.MODE_POSITIONS, out)
        if method == "static":
            if lv.static is None:
                lv.static = np.ascontiguousarray(lv.displacement[self._ref][surface.patch_vertex], dtype=self.dtype)
            return surface.run(cages, sk.MODE_DISPLACED, out, base=lv.static[None])
        plan = self._plan(lv, self.blend)
        weights = self._kernel_weights(poses, method, exclude, plan.keep)
        return surface.run(cages, sk.MODE_DISPLACED, out, base=plan.base[None], rows=plan.rows, weights=weights)

    def displacement(self, poses: Poses, level: int | None = None, method: str | None = None,
                     exclude: str | None = None) -> Array:
        """``(F, N)`` the interpolated displacement ``d(u, q)`` (eq. 2) at the level-``L`` samples, metres along
        the normal, for ``F`` poses; ``method`` and ``exclude`` as in :meth:`evaluate`."""
        lv = self._level_data(level)
        d = self._patch_displacement(lv, poses, self.method if method is None else method, exclude)
        if d is None:
            return np.zeros((len(poses), lv.displacement.shape[1]), dtype=self.dtype)
        return d[:, lv.surface.take]

    def evaluate(self, pose: Poses, level: int | None = None, *, method: str | None = None,
                 exclude: str | None = None) -> Array:
        """``(N, 3)`` the surface ``T(u, q) + d(u, q) n(u, q)`` (eq. 1-2) at the level-``L`` samples, metres.

        ``pose``: one pose (module docstring); ``level``: the body's when None; ``method``: one of
        :data:`METHODS` (the body's when None); ``exclude``: an example left out (leave-one-out).
        """
        pose = single_pose(pose)
        lv = self._level_data(level)
        method = self.method if method is None else method
        if lv.surface.engine == "numba":
            return self._surface(lv, pose, method, exclude)[0]
        d = self._patch_displacement(lv, pose, method, exclude)
        return lv.surface.displaced(self.posed_cage(pose), None if d is None else d[0], patch_layout=True)

    def evaluate_many(self, poses: Poses, level: int | None = None, *, method: str | None = None,
                      exclude: str | None = None) -> Array:
        """``(F, N, 3)`` :meth:`evaluate` for ``F`` poses: the cages and the weights for all poses at once, then
        one compiled pass over the patches that evaluates every pose on a patch in turn (numba; with the numpy
        engine, the displacements of all poses in one product per group, the surfaces pose by pose)."""
        lv = self._level_data(level)
        method = self.method if method is None else method
        if lv.surface.engine == "numba":
            return self._surface(lv, poses, method, exclude)
        d = self._patch_displacement(lv, poses, method, exclude)
        cages = self.posed_cages(poses)
        out = np.empty((len(poses), lv.displacement.shape[1], 3), dtype=self.dtype)
        for i in range(len(poses)):
            lv.surface.displaced(cages[i], None if d is None else d[i], patch_layout=True, out=out[i])
        return out

    # -- poses ---------------------------------------------------------------------------------------------

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The skeleton's joints (base names), in the order of a pose's arrays."""
        return self.data.joint_names

    def rest_pose(self) -> Poses:
        """The reference (neutral) pose."""
        p = self.data.reference_pose
        return Poses(p.base_translation.copy(), p.rotations.copy(), p.angles.copy())

    def example_pose(self, scan: str, rebase: bool = False) -> Poses:
        """The solved pose of example ``scan`` (where the subject stood in the scanner); ``rebase``: with the
        reference scan's base translation and rotation instead (the same body pose, in the reference's place)."""
        e = self.data.examples[self.examples.index(scan)]
        rot, base = e.rotations.copy(), e.base_translation.copy()
        if rebase:
            ref = self.rest_pose()
            rot[0], base = ref.rotations[0, 0], ref.base_translation[0]
        return Poses(base[None], rot[None], e.angles[None].copy())

    def make_pose(self, rotations: Mapping[str, ArrayLike] | None = None,
                  angles: Mapping[str, float] | None = None, base_translation: ArrayLike | None = None) -> Poses:
        """A pose from joint names: ``rotations`` quaternions ``(w, x, y, z)`` of ball joints (and the base),
        ``angles`` radians of axis joints (their rotations follow from the skeleton's axes); every other joint
        at the reference pose, the base translation the reference's unless given (metres)."""
        pose = self.rest_pose()
        names = list(self.joint_names)
        for name, q in (rotations or {}).items():
            if name not in names:
                raise ValueError(f"rotations: unknown joint {name!r}")
            pose.rotations[0, names.index(name)] = quat_canonical(q)
        for name, a in (angles or {}).items():
            if name not in names or not np.linalg.norm(self.kinematics.axes[names.index(name)]) > 0:
                raise ValueError(f"angles: {name!r} is not an axis joint")
            j = names.index(name)
            pose.angles[0, j] = float(a)
            pose.rotations[0, j] = quat_from_axis_angle(self.kinematics.axes[j], float(a))
        if base_translation is not None:
            pose = replace(pose, base_translation=np.asarray(base_translation, dtype=np.float64).reshape(1, 3))
        return pose

    def mirror_pose(self, pose: Poses) -> Poses:
        """:func:`mirror_pose` with this skeleton's joints."""
        return mirror_pose(pose, self.joint_names)

    def solve_poses(self, marker_positions: ArrayLike, labels: Sequence[str] | None = None) -> Any:
        """Poses for marker frames by IK with this asset's kinematics and local markers held fixed
        (:func:`pipeline.core.posesolve.solve_pose`; the unedited skeleton). ``marker_positions (F, M, 3)`` or
        ``(M, 3)`` metres, NaN where unseen, in the order of ``labels`` (the rig's marker order when None); a
        rig marker missing from ``labels`` is unseen (a scan-only marker set has no mirrored twins). Returns the
        :class:`~pipeline.core.posesolve.PoseFit` (``.poses``, ``.residual``)."""
        from pipeline.core.posesolve import LocalMarkers, frames_in_order, solve_pose
        from pipeline.skeleton import SKELETON_TEMPLATE, load_skeleton

        d = self.data
        if not d.marker_labels:
            raise ValueError("this body has no local markers (BodyData.marker_labels is empty)")
        pos = np.asarray(marker_positions, dtype=np.float64)
        if labels is not None:
            if not set(labels) & set(d.marker_labels):
                raise ValueError(f"labels: none of the {len(labels)} labels is a marker of the rig")
            pos = frames_in_order(labels, pos, d.marker_labels)
        spec = load_skeleton(SKELETON_TEMPLATE, dict(zip(d.marker_labels, d.marker_joints, strict=True)))
        local = LocalMarkers(d.marker_labels, d.marker_joints, d.local_markers, d.marker_blend)
        return solve_pose(spec, d.kinematics, local, pos)


def region_of_faces(face_datasets: Sequence[Sequence[str]]) -> list[str]:
    """A region per control face for reports: ``"arm"`` (any arm face), ``"shoulder"`` (shoulder, not arm) or
    ``"torso"`` (torso only)."""
    return ["arm" if "arm" in s else "shoulder" if "shoulder" in s else "torso" for s in face_datasets]

