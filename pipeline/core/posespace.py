"""Pose-space interpolation weights (Allen et al. 2002, §5): distances, k-NN and cardinal RBF weights,
cosine blending across data sets, mirroring through the sagittal plane.

The displacement at a sample ``u`` in a pose ``q`` is ``sum_i w_i(u, q) d_i(u)`` with ``w_i = w^p_i(q) w^b_i(u)``
(eq. 2, §5). This module computes both factors and nothing else; it knows no files, no USD and no skeleton file.

**Pose features** (:class:`PoseFeatures`). Each data set interpolates over its own joints (§5.1,
:data:`DATASET_JOINTS`): the arm over the single-axis angles of the elbow bend, the forearm (elbow) twist and the
wrist; the shoulder over the clavicle and shoulder quaternions; the torso over the waist and abdomen quaternions.
A pose is the quaternions ``(J, 4)`` of its ball joints and the angles ``(A,)`` of its axis joints, each relative
to the parent joint (as in :class:`pipeline.core.kinematics.Poses`).

**Distance** (:func:`pose_distances`). The geodesic distance on the product of the joints' spaces: the
root-sum-square of the per-joint distances, which are the great-arc length ``arccos |<q, q_i>|`` on the unit
3-sphere for a quaternion joint (radians, in [0, pi/2], half the relative rotation angle; sign-invariant) and the
angle difference wrapped to [-pi, pi] for an axis joint (radians; the plain difference of the paper's
``sqrt(d elbow^2 + d twist^2 + d wrist^2)`` whenever it is below pi, which joint limits ensure). So the arm's
distance is Euclidean over its angles, the shoulder's and torso's the combined great-arc length.

**Pose weights** (:func:`knn_weights`, eq. 5, Buhler et al. 2001). ``w_i = max(0, 1/D_i - 1/D_t)``, normalised
to sum to one, with ``D_t`` the distance of the **(k+1)-th** nearest example (the paper's "t is the index of the
kth closest example" would give the k-th itself weight zero, leaving k - 1 contributors; taking the next one
makes the k nearest examples contribute, which is what "choose the k closest example points" asks). With
``n <= k`` examples ``1/D_t = 0``: inverse-distance (Shepard) weights over all of them. The weights are
non-negative, continuous in the query (each is a continuous function of the distances divided by a sum that is
positive unless the k + 1 nearest examples are all at the same distance, see :func:`knn_weights`), and one at an
example, zero at the others. :func:`cardinal_rbf` gives the cardinal radial basis weights of Sloan et al. 2001
that the paper tried first, over the naive coordinates of :func:`rbf_coordinates`; they can be negative.

**Blend weights** (:func:`cosine_blend`, eq. 6; :func:`blend_weights`). Per data set, over the level-``L``
samples of the surface: one where only that set covers a sample, and across an overlap of sets the cosine ramp
``(1 + cos(pi (b / x - 1))) / 2`` of the distance ``b`` from the set's region boundary, normalised to sum one.

**Mirroring** (§5.2; :func:`mirror_quaternions`, :func:`mirror_features`, :func:`mirror_samples`). The right
side is the left mirrored through the sagittal plane ``x -> -x`` (``M = diag(-1, 1, 1)``): a rotation ``R``
becomes ``M R M``, whose quaternion is ``(w, x, -y, -z)``; an axis joint keeps its angle because its axis is
mirrored as ``-M a`` (``assets_templates/upper_body/skeleton.toml``); a per-sample value moves to the mirror
sample. To evaluate the right arm or shoulder: build the right side's features with :func:`dataset_features`
(``side="r"``), mirror them with :func:`mirror_features`, weight the (left-side) examples with them, and move the
blended left displacements to the right with :func:`mirror_samples`.

Conventions: quaternions ``(w, x, y, z)`` unit, stored canonical (``w >= 0``) as in
:mod:`pipeline.core.rotations`; angles radians; every function validates its arguments and raises
``ValueError`` naming the argument.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray
from scipy.sparse.csgraph import dijkstra
from scipy.spatial.distance import cdist

from pipeline.core.rotations import quat_canonical

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

DEFAULT_K = 8
"""The paper's k for its upper-body model (§5.1)."""


# ----------------------------------------------------------------------------------------------
# Pose features and distances (§5.1)

@dataclass(frozen=True)
class DatasetJoints:
    """The joints whose pose a data set's distance measures (§5.1, Table 1).

    ``quaternion``: ball joints, compared by great-arc length; ``axis``: single-axis joints, compared by angle.
    ``sided``: the names are per side, prefixed ``l_`` or ``r_`` (the skeleton's convention).
    """

    quaternion: tuple[str, ...]
    axis: tuple[str, ...]
    sided: bool


DATASET_JOINTS: Mapping[str, DatasetJoints] = MappingProxyType({
    "arm": DatasetJoints(quaternion=(), axis=("elbow", "forearm", "wrist"), sided=True),
    "shoulder": DatasetJoints(quaternion=("clavicle", "shoulder"), axis=(), sided=True),
    "torso": DatasetJoints(quaternion=("waist", "abdomen"), axis=(), sided=False),
})
"""Per data set of :data:`pipeline.specs.poses.DATASETS`, its joints (base names; see :class:`DatasetJoints`)."""


def _readonly(a: Array) -> Array:
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class PoseFeatures:
    """The pose-space coordinates of ``S`` poses of one data set (validated and normalised on construction).

    ``quaternions (S, J, 4)``: the rotations of the set's ``J`` ball joints relative to their parents, unit and
    canonical (``w >= 0``; any non-zero quaternion given is normalised). ``angles (S, A)``: the angles of its
    ``A`` axis joints, radians. Either of ``J``, ``A`` may be 0. The arrays are read-only copies.
    Use :func:`pose_features` to build one from a single pose or from batches.
    """

    quaternions: Array
    angles: Array

    def __post_init__(self) -> None:
        q = np.array(self.quaternions, dtype=np.float64)
        a = np.array(self.angles, dtype=np.float64)
        if q.ndim != 3 or q.shape[-1] != 4:
            raise ValueError(f"quaternions: expected shape (S, J, 4), got {q.shape}")
        if a.ndim != 2 or a.shape[0] != q.shape[0]:
            raise ValueError(f"angles: expected shape (S, A) with S = {q.shape[0]} (as quaternions), got {a.shape}")
        if q.shape[1] + a.shape[1] == 0:
            raise ValueError("quaternions, angles: a pose needs at least one joint (J + A > 0)")
        if not (np.isfinite(q).all() and np.isfinite(a).all()):
            raise ValueError("quaternions, angles: expected finite values")
        if q.size and (np.linalg.norm(q, axis=-1) == 0.0).any():
            raise ValueError("quaternions: a zero quaternion is not a rotation")
        q = quat_canonical(q) if q.size else q
        object.__setattr__(self, "quaternions", _readonly(q))
        object.__setattr__(self, "angles", _readonly(a))

    def __len__(self) -> int:
        return self.quaternions.shape[0]

    @property
    def joint_count(self) -> int:
        """``J``, the number of ball joints."""
        return self.quaternions.shape[1]

    @property
    def angle_count(self) -> int:
        """``A``, the number of axis joints."""
        return self.angles.shape[1]


def pose_features(quaternions: ArrayLike | None = None, angles: ArrayLike | None = None) -> PoseFeatures:
    """Features of one pose (``quaternions (J, 4)``, ``angles (A,)``) or of ``S`` poses (``(S, J, 4)``, ``(S, A)``).

    A missing part means no joints of that kind (the arm has no ball joints, shoulder and torso no axis joints).
    Quaternions ``(w, x, y, z)`` need not be unit or canonical; angles are radians.
    """
    if quaternions is None and angles is None:
        raise ValueError("quaternions, angles: give at least one")
    q = None if quaternions is None else np.asarray(quaternions, dtype=np.float64)
    a = None if angles is None else np.asarray(angles, dtype=np.float64)
    single = (q is not None and q.ndim == 2) or (a is not None and a.ndim == 1)
    if single:
        if q is not None and q.ndim != 2:
            raise ValueError(f"quaternions: expected shape (J, 4) for one pose (angles is (A,)), got {q.shape}")
        if a is not None and a.ndim != 1:
            raise ValueError(f"angles: expected shape (A,) for one pose (quaternions is (J, 4)), got {a.shape}")
        q = None if q is None else q[None]
        a = None if a is None else a[None]
    s_count = q.shape[0] if q is not None and q.ndim == 3 else (a.shape[0] if a is not None and a.ndim == 2 else 0)
    if q is None:
        q = np.zeros((s_count, 0, 4))
    if a is None:
        a = np.zeros((s_count, 0))
    return PoseFeatures(q, a)


def dataset_features(dataset: str, joint_names: Sequence[str], rotations: ArrayLike, angles: ArrayLike,
                     side: Literal["l", "r"] = "l") -> PoseFeatures:
    """The features of ``dataset`` picked from whole-skeleton poses.

    ``joint_names (J_all,)``: the skeleton's joints in the order of the arrays (e.g. ``SkeletonSpec.names``);
    ``rotations (S, J_all, 4)`` or ``(J_all, 4)``: each joint's rotation relative to its parent, ``(w, x, y, z)``;
    ``angles (S, J_all)`` or ``(J_all,)``: each axis joint's angle, radians (other entries ignored), as in
    :class:`pipeline.core.kinematics.Poses`. ``side`` picks the ``l_`` or ``r_`` joints of a sided data set
    (ignored for the torso). The right side's features are in its own (mirrored) convention: pass them through
    :func:`mirror_features` to compare them with left-side examples.
    """
    if dataset not in DATASET_JOINTS:
        raise ValueError(f"dataset: expected one of {', '.join(DATASET_JOINTS)}, got {dataset!r}")
    if side not in ("l", "r"):
        raise ValueError(f"side: expected 'l' or 'r', got {side!r}")
    spec = DATASET_JOINTS[dataset]
    names = list(joint_names)
    rot = np.asarray(rotations, dtype=np.float64)
    ang = np.asarray(angles, dtype=np.float64)
    single = rot.ndim == 2
    if single:
        rot, ang = rot[None], ang[None]
    if rot.ndim != 3 or rot.shape[1:] != (len(names), 4):
        raise ValueError(f"rotations: expected shape (S, {len(names)}, 4) or ({len(names)}, 4), "
                         f"got {np.shape(rotations)}")
    if ang.shape != rot.shape[:2]:
        raise ValueError(f"angles: expected shape {rot.shape[:2] if not single else (len(names),)}, "
                         f"got {np.shape(angles)}")

    def columns(base: tuple[str, ...]) -> list[int]:
        out = []
        for b in base:
            name = f"{side}_{b}" if spec.sided else b
            if name not in names:
                raise ValueError(f"joint_names: data set {dataset!r} needs joint {name!r}, which is missing")
            out.append(names.index(name))
        return out

    return PoseFeatures(rot[:, columns(spec.quaternion)], ang[:, columns(spec.axis)])


def _pairwise_great_arc(a: Array, b: Array) -> Array:
    """Great-arc lengths ``(Q, n)`` between unit quaternions ``a (Q, 4)`` and ``b (n, 4)``, radians.

    ``atan2(|vec(conj(a) b)|, |<a, b>|)``, the relative rotation's sine and cosine of its half angle, so the
    result is accurate to rounding near 0, where ``arccos`` of the dot product loses half the digits. Each
    component of the vector part is summed as two antisymmetric pairs of outer products
    (``w_a x_b - x_a w_b`` ...), which cancel exactly when ``b = +-a``: a pose is at distance exactly 0 from
    itself, which is what makes the k-NN weights exactly one at an example.
    """
    aw, ax, ay, az = (a[:, i, None] for i in range(4))
    bw, bx, by, bz = (b[None, :, i] for i in range(4))
    sx = (aw * bx - ax * bw) + (az * by - ay * bz)
    sy = (aw * by - ay * bw) + (ax * bz - az * bx)
    sz = (aw * bz - az * bw) + (ay * bx - ax * by)
    sin = np.sqrt(sx * sx + sy * sy + sz * sz)
    return np.arctan2(sin, np.abs(a @ b.T))


def pose_distances(queries: PoseFeatures, examples: PoseFeatures) -> Array:
    """Distances ``(Q, n)`` from each of ``Q`` query poses to each of ``n`` example poses, radians (§5.1).

    ``D = sqrt(sum_j arc(q_j, e_j)^2 + sum_a wrap(angle_a - e_a)^2)`` over the features' ball joints ``j``
    (great-arc length, sign-invariant, [0, pi/2] each) and axis joints ``a`` (angle difference wrapped to
    [-pi, pi]): the geodesic distance on the product of the joints' spaces. Both feature sets must have the
    same joints.
    """
    if (queries.joint_count, queries.angle_count) != (examples.joint_count, examples.angle_count):
        raise ValueError(f"queries: expected {examples.joint_count} quaternions and {examples.angle_count} angles "
                         f"per pose (as examples), got {queries.joint_count} and {queries.angle_count}")
    sq = np.zeros((len(queries), len(examples)))
    for j in range(queries.joint_count):
        sq += _pairwise_great_arc(queries.quaternions[:, j], examples.quaternions[:, j]) ** 2
    for k in range(queries.angle_count):
        diff = queries.angles[:, k, None] - examples.angles[None, :, k]
        sq += (np.remainder(diff + np.pi, 2.0 * np.pi) - np.pi) ** 2
    return np.sqrt(sq)


# ----------------------------------------------------------------------------------------------
# Pose weights (§5.1)

def knn_weights(distances: ArrayLike, k: int = DEFAULT_K) -> Array:
    """k-nearest-neighbour interpolation weights ``(..., n)`` from distances ``(..., n)`` (eq. 5, Buhler et al.).

    ``w_i = max(0, 1/D_i - 1/D_t) / sum``, ``D_t`` the **(k+1)-th** smallest distance (so exactly the ``k``
    nearest examples get positive weight; ties at ``D_t`` get zero, which is also the limit from either side, so
    which of the tied examples is "the k-th" does not matter). With ``n <= k`` examples, ``1/D_t = 0``
    (inverse-distance weights over all). Each row is non-negative and sums to one. At an example (``D_i = 0``)
    its weight is exactly one and all others exactly zero; examples at the same pose share equally.

    Computed as ``D_min/D_i - D_min/D_t`` (the same ratio, bounded by 1), so the weights near an example do not
    overflow. The one configuration without a limit is a query at the same non-zero distance from its ``k + 1``
    nearest examples (every unnormalised weight is 0 there, and the limit depends on the direction of approach;
    with ``k = 8`` this needs 9 equidistant examples, which examples in general position never have): there the
    weights are shared equally among the nearest examples.

    ``distances``: any leading shape (one query ``(n,)`` or a batch ``(Q, n)``), non-negative, ``inf`` allowed
    for an example that must not contribute. ``k``: the number of contributing examples, >= 1.
    """
    d = np.asarray(distances, dtype=np.float64)
    if isinstance(k, bool) or int(k) != k or k < 1:
        raise ValueError(f"k: expected a positive integer, got {k!r}")
    k = int(k)
    if d.ndim == 0 or d.shape[-1] == 0:
        raise ValueError(f"distances: expected shape (..., n) with n >= 1, got {d.shape}")
    if np.isnan(d).any() or (d < 0.0).any():
        raise ValueError("distances: expected non-negative values, got a negative or NaN one")
    n = d.shape[-1]
    d_min = d.min(axis=-1, keepdims=True)
    if np.isinf(d_min).any():
        raise ValueError("distances: every example of a query is at infinite distance")
    d_t = np.partition(d, k, axis=-1)[..., k:k + 1] if n > k else np.full_like(d_min, np.inf)
    positive = d_min > 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        # Where D_min = 0 the coinciding examples get 1 and every other 0, whatever D_t is.
        ratio = np.where(d > 0.0, d_min / d, 1.0)
        offset = np.where(positive, d_min / d_t, 0.0)
    u = np.maximum(ratio - offset, 0.0)
    total = u.sum(axis=-1, keepdims=True)
    degenerate = total == 0.0
    if degenerate.any():
        u = np.where(degenerate, (d == d_min).astype(np.float64), u)
        total = u.sum(axis=-1, keepdims=True)
    return u / total


def rbf_coordinates(features: PoseFeatures) -> Array:
    """Naive coordinates ``(S, 4 J + A)`` for radial basis interpolation: canonical quaternion components, then
    angles (radians), treated as independent linear dimensions, as the paper's first attempt did (§5.1).

    The hemisphere choice ``w >= 0`` makes the coordinates jump where a rotation crosses 180 degrees; that is
    part of why the paper calls this naive.
    """
    return np.concatenate([features.quaternions.reshape(len(features), -1), features.angles], axis=1)


_KERNELS = {"linear": lambda r: r, "cubic": lambda r: r ** 3}


@dataclass(frozen=True)
class CardinalRBF:
    """Cardinal radial basis functions of ``n`` examples (Sloan et al. 2001), built by :func:`cardinal_rbf`.

    ``centres (n, d)``: the examples' coordinates; ``coefficients (n + m, n)``: column ``i`` holds example
    ``i``'s cardinal function, ``n`` radial weights then ``m`` polynomial coefficients (constant, then the ``d``
    linear ones when ``degree == 1``); ``kernel``: ``phi(r)``, ``"linear"`` (``r``) or ``"cubic"`` (``r^3``).
    """

    centres: Array
    coefficients: Array
    kernel: str
    degree: int

    def weights(self, points: ArrayLike) -> Array:
        """Weights ``(Q, n)`` at ``points (Q, d)`` (or ``(n,)`` at one point ``(d,)``); each row sums to one.

        Exactly the identity at the examples (to rounding); may be negative, and large, between them.
        """
        p = np.asarray(points, dtype=np.float64)
        single = p.ndim == 1
        p = p[None] if single else p
        d = self.centres.shape[1]
        if p.ndim != 2 or p.shape[1] != d:
            raise ValueError(f"points: expected shape (Q, {d}) or ({d},), got {np.shape(points)}")
        basis = np.hstack([_KERNELS[self.kernel](cdist(p, self.centres)), _polynomial(p, self.degree)])
        w = basis @ self.coefficients
        return w[0] if single else w


def _polynomial(p: Array, degree: int) -> Array:
    return np.hstack([np.ones((len(p), 1)), p]) if degree == 1 else np.ones((len(p), 1))


def cardinal_rbf(examples: ArrayLike, kernel: Literal["linear", "cubic"] = "cubic",
                 degree: Literal[0, 1] = 1) -> CardinalRBF:
    """Cardinal RBF interpolants of ``examples (n, d)`` (e.g. :func:`rbf_coordinates` of the example poses).

    Each example's weight is ``sum_j c_j phi(|p - p_j|) + poly(p)`` with value 1 at itself and 0 at the others,
    the ``c_j`` orthogonal to the polynomials (the usual side conditions). ``degree``: 1 adds Sloan et al.'s
    linear term (the weights then reproduce linear functions, ``sum_i w_i(p) p_i = p``); 0 keeps only the
    constant. A constant is always included, because it is what makes the weights sum to one everywhere (the
    interpolant of the constant 1 is then exactly 1); without it they would not. ``kernel="cubic"`` is
    conditionally positive definite of order 2 and so needs ``degree=1``; ``"linear"`` (order 1) works with
    either. Raises ``ValueError`` for coincident examples and, with ``degree=1``, for examples lying in a
    hyperplane of the coordinates (the linear term is then not determined; use ``degree=0``).
    """
    x = np.asarray(examples, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"examples: expected shape (n, d) with n, d >= 1, got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("examples: expected finite values")
    if kernel not in _KERNELS:
        raise ValueError(f"kernel: expected one of {', '.join(_KERNELS)}, got {kernel!r}")
    if degree not in (0, 1):
        raise ValueError(f"degree: expected 0 or 1, got {degree!r}")
    if kernel == "cubic" and degree != 1:
        raise ValueError("degree: the cubic kernel needs the linear term (degree=1) to be solvable")
    n = len(x)
    r = cdist(x, x)
    r[np.diag_indices(n)] = np.inf
    i, j = np.unravel_index(np.argmin(r), r.shape)
    if n > 1 and r[i, j] == 0.0:
        raise ValueError(f"examples: examples {min(i, j)} and {max(i, j)} coincide; cardinal functions need "
                         f"distinct examples")
    r[np.diag_indices(n)] = 0.0
    poly = _polynomial(x, degree)
    if np.linalg.matrix_rank(poly) < poly.shape[1]:
        raise ValueError(f"examples: the {n} examples lie in a hyperplane of their {x.shape[1]} coordinates, so "
                         f"the linear term is not determined; use degree=0")
    m = poly.shape[1]
    system = np.block([[_KERNELS[kernel](r), poly], [poly.T, np.zeros((m, m))]])
    rhs = np.vstack([np.eye(n), np.zeros((m, n))])
    try:
        coefficients = scipy.linalg.solve(system, rhs, assume_a="sym")
    except np.linalg.LinAlgError as exc:
        raise ValueError(f"examples: the interpolation system is singular ({exc})") from exc
    return CardinalRBF(_readonly(x.copy()), _readonly(coefficients), kernel, int(degree))


# ----------------------------------------------------------------------------------------------
# Blending across data sets (§5.2)

def cosine_blend(b: ArrayLike, width: float) -> Array:
    """Eq. 6: ``(1 + cos(pi (b / x - 1))) / 2`` of the distance ``b (...)`` from a region's boundary, ``x = width``.

    0 at ``b <= 0`` (the boundary and outside), 1 at ``b >= width``, the cosine wave between: C1, with zero slope
    at both ends, and ``w(b) + w(width - b) = 1``, so two sets whose ramps face each other across an overlap of
    exactly ``width`` sum to one before any normalisation. ``b`` and ``width`` in the same units.
    """
    if not np.isfinite(width) or width <= 0.0:
        raise ValueError(f"width: expected a positive overlap width, got {width!r}")
    t = np.clip(np.asarray(b, dtype=np.float64) / width, 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * (t - 1.0)))


def _neighbour_graph(faces: ArrayLike, n: int, positions: Array | None) -> sp.csr_matrix:
    """Symmetric ``(N, N)`` CSR graph joining every two samples that share a face (edges and quad diagonals),
    weighted by their distance (or 1 without positions)."""
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] < 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces: expected an integer array of shape (F, K), K >= 3, got shape {f.shape} "
                         f"dtype {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= n):
        raise ValueError(f"faces: vertex indices must lie in [0, {n}), got [{f.min()}, {f.max()}]")
    a, b = np.triu_indices(f.shape[1], k=1)
    pairs = np.sort(np.stack([f[:, a].ravel(), f[:, b].ravel()], axis=1), axis=1).astype(np.int64)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    key = np.unique(pairs[:, 0] * n + pairs[:, 1])  # unique rows in row order, as one int64 key
    pairs = np.stack([key // n, key % n], axis=1)
    if positions is None:
        weight = np.ones(len(pairs))
    else:
        weight = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1)
        # csgraph reads an explicit 0 as "no edge"; coincident samples are joined at a negligible length.
        weight = np.maximum(weight, np.finfo(np.float64).tiny)
    g = sp.coo_matrix((weight, (pairs[:, 0], pairs[:, 1])), shape=(n, n)).tocsr()
    return (g + g.T).tocsr()


def _membership(membership: ArrayLike) -> BoolArray:
    m = np.asarray(membership)
    if m.ndim != 2 or m.shape[0] < 1 or m.dtype != np.bool_:
        raise ValueError(f"membership: expected a boolean array of shape (D, N), got shape {m.shape} dtype {m.dtype}")
    return m


def boundary_distances(membership: ArrayLike, faces: ArrayLike, positions: ArrayLike | None = None,
                       limit: float = np.inf) -> Array:
    """Distance ``b (D, N)`` of each sample from the boundary of each data set's region, for eq. 6.

    ``membership (D, N)`` bool: sample ``v`` lies in data set ``d``'s region (its patches, including their
    border samples); ``faces (F, K)`` int: the level-``L`` faces over the ``N`` samples (``Subdivision.faces``);
    ``positions (N, 3)``: the samples' positions, metres, or None to count steps between samples (rings).

    Two samples are neighbours when they share a face (edges and quad diagonals: with positions, a path at 45
    degrees to a regular grid is then measured to within 8 % instead of 41 % by edges alone). The boundary of
    region ``d`` are its samples with a neighbour outside it that another data set covers: the region ramps down
    only where another set takes over, not at an uncovered border. ``b[d, v]`` is the graph distance from ``v``
    to that boundary along paths inside the region (an approximation of the geodesic on the surface), ``inf``
    in a region with no such boundary, and 0 outside the region. ``limit``: distances beyond it are not
    searched and come back as ``inf`` (what eq. 6 needs is within the overlap width; this bounds the work).
    """
    m = _membership(membership)
    n = m.shape[1]
    pos = None
    if positions is not None:
        pos = np.asarray(positions, dtype=np.float64)
        if pos.shape != (n, 3) or not np.isfinite(pos).all():
            raise ValueError(f"positions: expected finite values of shape ({n}, 3), got {pos.shape}")
    graph = _neighbour_graph(faces, n, pos).tocoo()
    covered = m.sum(axis=0)
    out = np.zeros(m.shape)
    for d in range(m.shape[0]):
        inside = m[d]
        # A neighbour outside d that some other set covers: the edge crosses into another set's territory.
        crossing = inside[graph.row] & ~inside[graph.col] & (covered[graph.col] > 0)
        seeds = np.unique(graph.row[crossing])
        if seeds.size == 0:
            out[d, inside] = np.inf
            continue
        keep = inside[graph.row] & inside[graph.col]
        sub = sp.csr_matrix((graph.data[keep], (graph.row[keep], graph.col[keep])), shape=(n, n))
        dist = dijkstra(sub, directed=False, indices=seeds, min_only=True, limit=limit)
        out[d, inside] = dist[inside]
    return out


def blend_weights(membership: ArrayLike, faces: ArrayLike, width: float, positions: ArrayLike | None = None) -> Array:
    """Per-sample blend weights ``w^b (D, N)`` of ``D`` data sets over ``N`` level-``L`` samples (§5.2, eq. 6).

    ``width``: the overlap width ``x``, in metres along the surface when ``positions (N, 3)`` are given, else in
    steps between neighbouring samples (rings of samples). See :func:`boundary_distances` for ``membership``,
    ``faces`` and how the distance ``b`` is measured.

    Each set's raw weight is :func:`cosine_blend` of ``b`` inside its region and 0 outside; the weights of a
    sample are then divided by their sum, so they sum to one at every covered sample and stay C1 across an
    overlap (a ratio of C1 functions with a positive denominator). Where one set alone covers a sample its
    weight is 1. Where two regions meet without overlapping, so that every raw weight is 0, the covering sets
    share equally (a step: there is no overlap to blend across). Uncovered samples get 0 for every set.
    """
    m = _membership(membership)
    # Beyond the width eq. 6 is 1 whatever the distance: the search stops there (a bound above width).
    raw = np.where(m, cosine_blend(boundary_distances(m, faces, positions, limit=2.0 * width), width), 0.0)
    total = raw.sum(axis=0)
    abutting = (total == 0.0) & m.any(axis=0)
    raw[:, abutting] = m[:, abutting]
    total = raw.sum(axis=0)
    return np.divide(raw, total, out=np.zeros_like(raw), where=total > 0.0)


# ----------------------------------------------------------------------------------------------
# Mirroring through the sagittal plane (§5.2)

def mirror_quaternions(q: ArrayLike) -> Array:
    """The rotations ``M R M`` (``M = diag(-1, 1, 1)``) of quaternions ``q (..., 4)``: ``(w, x, -y, -z)``.

    A rotation about axis ``a`` by ``theta`` becomes the rotation about ``-M a = (a_x, -a_y, -a_z)`` by the same
    ``theta``; ``w`` is kept, so canonical quaternions stay canonical. An involution.
    """
    arr = np.asarray(q, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 4:
        raise ValueError(f"q: expected quaternions of shape (..., 4), got {arr.shape}")
    return arr * np.array([1.0, 1.0, -1.0, -1.0])


def mirror_features(features: PoseFeatures) -> PoseFeatures:
    """The features of the mirrored side: quaternions through :func:`mirror_quaternions`, angles unchanged.

    Angles keep their value because the skeleton mirrors each axis as ``-M a`` (so the same angle is the
    mirrored motion). Maps a left-side pose to the right side's and back (an involution).
    """
    return PoseFeatures(mirror_quaternions(features.quaternions), features.angles)


def mirror_samples(values: ArrayLike, mirror_map: ArrayLike) -> Array:
    """Per-sample data ``values (N, ...)`` moved to the mirror samples: ``out[v] = values[mirror_map[v]]``.

    ``mirror_map (N,)`` int: the sample at the mirror image through ``x -> -x`` of each sample (itself on the
    sagittal plane); it must be an involution (``mirror_map[mirror_map[v]] == v``). For scalars attached to the
    surface, such as displacements along the normal or blend weights, and for masks; vector data would also
    need ``x`` negated.
    """
    v = np.asarray(values)
    mm = np.asarray(mirror_map)
    if mm.ndim != 1 or not np.issubdtype(mm.dtype, np.integer):
        raise ValueError(f"mirror_map: expected a 1-D integer array, got shape {mm.shape} dtype {mm.dtype}")
    n = len(mm)
    if v.ndim == 0 or v.shape[0] != n:
        raise ValueError(f"values: expected shape ({n}, ...) (one row per sample of mirror_map), got {v.shape}")
    if n and (mm.min() < 0 or mm.max() >= n):
        raise ValueError(f"mirror_map: indices must lie in [0, {n}), got [{mm.min()}, {mm.max()}]")
    bad = np.flatnonzero(mm[mm] != np.arange(n))
    if bad.size:
        raise ValueError(f"mirror_map: not an involution: sample {bad[0]} maps to {mm[bad[0]]}, which maps to "
                         f"{mm[mm[bad[0]]]}")
    return v[mm]
