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

Units: metres, radians. Pure numpy/scipy and numba (the compiled kernels, cached on disk after the first
call) except :func:`read_body_data` (USD, EXR).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from pipeline.body import BLENDS, METHODS
from pipeline.body.data import DATASETS, BodyData, read_body_data
from pipeline.body.edits import EditedRig, edit_rig
from pipeline.body.poses import mirror_pose, single_pose
from pipeline.core import posespace as ps
from pipeline.core import surfacekernels as sk
from pipeline.core.cage import influence_matrix, mirror_sample_map, skinning_transforms
from pipeline.core.kinematics import Poses
from pipeline.core.kinematics import frames as kinematic_frames
from pipeline.core.patchsurface import DEFAULT_BASE_LEVEL, ENGINES, PatchRows, PatchSurface
from pipeline.core.rotations import hamilton_product, quat_canonical, quat_from_axis_angle
from pipeline.core.skinning import dual_quaternion
from pipeline.core.subdivision import Subdivision

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

DEFAULT_BLEND_WIDTH = 0.05
"""Metres along the surface: the width ``x`` of eq. 6's cosine ramp."""
_RBF_MERGE = 0.02
"""Examples closer than this in RBF coordinates (~2 degrees) share one centre: near-coincident poses (the
reference and a data set's own neutral scan) would make the cardinal system singular."""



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
        from pipeline.specs.skeleton import SKELETON_TEMPLATE, load_skeleton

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

