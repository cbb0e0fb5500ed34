"""The skeleton-driven control cage: posing, refitting, fitting to a scan, mirror maps (Allen et al. 2002, §4.1, §4.3).

**Posing** (:func:`posed_cage`). Every control point lives in a frame of the skeleton: one joint's frame, or a
frame blended halfway between two joints (the paper's abdomen frame, "a rotation halfway between the lower spine's
orientation and the upper spine's"). A point is written as UsdSkel writes skinning: joint indices and weights, one
joint at weight 1, or two joints at 0.5 each, with dual-quaternion skinning (``skel:skinningMethod =
"dualQuaternion"``). The joint ``j``'s skinning transform is ``S_j = F_j B_j^-1`` (posed world frame times the
inverse bind frame, column vectors), and a point moves by the normalised blend of the ``S_j`` as unit dual
quaternions (Kavan et al. 2007), exactly what ``UsdSkel.BakeSkinning`` computes. For two joints at 0.5 the blended
rotation is ``slerp(r_a, r_b, 1/2)`` of the skinning rotations (normalising ``q_a + q_b`` *is* the half-way slerp),
and since a child joint's origin ``c`` is moved to the same place ``c'`` by its own and its parent's ``S``, the
blend is the half-way rotation about ``c'``: the paper's frame centred at the joint with the half-way rotation. It
is not "slerp the frames' rotations, interpolate their origins": that frame sits between the two joint origins and
moves points differently as soon as the joints bend (``tests/test_cage.py`` measures both against UsdSkel).

**Refitting** (§4.3, :func:`refit_cage`). New control points ``A`` whose limit positions at the control vertices
are given targets ``V``: ``M A = V`` with ``M`` the limit stencils of the level-0 vertices
(:meth:`pipeline.core.subdivision.Subdivision.limit_matrix` at level 0), square and in practice invertible
(solved by sparse LU, least squares if singular). The paper solves it in a chosen "average" pose: pose the cage
with :func:`posed_cage`, refit, and bring the result back with :func:`unposed_cage`.

**Fitting to the reference scan** (:func:`fit_ring_sizes`, :func:`fit_cage`). The template's rings get their sizes
from rays cast from each ring's centre along each point's direction to the scan; then all control points are
fitted so that the limit surface lies on the scan: a few Gauss-Newton (ICP) steps of point-to-plane distances from
limit samples to their closest scan points, with a membrane term on the cage that keeps the shape where the scan
has holes, optionally left/right symmetric.

**Mirror maps** (:func:`face_mirror_map`, :func:`mirror_face_corners`, :func:`mirror_sample_map`): the mirror
image through ``x -> -x`` of each control point (given), face, face corner and level-``L`` sample, for mirroring
displacements from the left side to the right (§5.2).

Units: metres. Matrices are column-vector ``(4, 4)``. Pure numpy/scipy: no files, no USD.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from pipeline.core.closest import MeshProximity
from pipeline.core.raycast import RayCaster
from pipeline.core.rotations import matrix_to_quat
from pipeline.core.skinning import dual_quaternion
from pipeline.core.subdivision import Subdivision

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

MIRROR = np.array([-1.0, 1.0, 1.0])
"""The sagittal mirror ``x -> -x`` as a diagonal."""


# ----------------------------------------------------------------------------------------------
# Posing


def influence_matrix(joint_indices: ArrayLike, joint_weights: ArrayLike, n_joints: int) -> sp.csr_array:
    """The ``(N, J)`` sparse weight matrix of per-point influences ``(N, K)`` (UsdSkel's ``elementSize = K``).

    Zero weights are dropped (UsdSkel skips them too); a joint listed twice for one point has its weights summed.
    """
    idx = np.asarray(joint_indices)
    w = np.asarray(joint_weights, dtype=np.float64)
    if idx.ndim != 2 or w.shape != idx.shape or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"joint_indices, joint_weights: expected equal (N, K) integer and float arrays, got "
                         f"{idx.shape} {idx.dtype} and {w.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= n_joints):
        raise ValueError(f"joint_indices: expected values in [0, {n_joints}), got [{idx.min()}, {idx.max()}]")
    rows = np.repeat(np.arange(len(idx)), idx.shape[1])
    m = sp.csr_array((w.ravel(), (rows, idx.ravel())), shape=(len(idx), n_joints))
    m.sum_duplicates()
    m.eliminate_zeros()
    return m


def skinning_transforms(bind: ArrayLike, frames: ArrayLike) -> tuple[Array, Array]:
    """Each joint's rest-to-posed rigid motion ``S_j = F_j B_j^-1`` as ``(rotations (J, 4) wxyz, translations (J, 3))``.

    ``bind``, ``frames``: ``(J, 4, 4)`` rigid world frames of the joints in the bind (reference) pose and in the
    pose, column-vector convention, metres.
    """
    b = np.asarray(bind, dtype=np.float64)
    f = np.asarray(frames, dtype=np.float64)
    if b.ndim != 3 or b.shape[1:] != (4, 4) or f.shape != b.shape:
        raise ValueError(f"bind, frames: expected equal (J, 4, 4) arrays, got {b.shape} and {f.shape}")
    # A rigid inverse (R^T, -R^T t) keeps S orthonormal to rounding; np.linalg.inv would not be more exact.
    rt = np.transpose(b[:, :3, :3], (0, 2, 1))
    rot = f[:, :3, :3] @ rt
    trans = f[:, :3, 3] - np.einsum("jab,jb->ja", rot, b[:, :3, 3])
    return matrix_to_quat(rot), trans


def posed_cage(rest_points: ArrayLike, joint_indices: ArrayLike, joint_weights: ArrayLike, bind: ArrayLike,
               frames: ArrayLike) -> Array:
    """Control points ``(N, 3)`` in a pose: dual-quaternion skinning of the bind-pose points (module docstring).

    Parameters
    ----------
    rest_points : (N, 3) float, metres; the control points in the bind pose (``geomBindTransform`` identity).
    joint_indices, joint_weights : (N, K); each point's joints and weights (one joint at 1, or two at 0.5).
    bind, frames : (J, 4, 4); the joints' world frames in the bind pose and in the pose.

    Returns
    -------
    (N, 3) float64, metres: what ``UsdSkel.BakeSkinning`` writes for the same prim and pose, up to float32.
    """
    rot, trans = skinning_transforms(bind, frames)
    return dual_quaternion(rest_points, influence_matrix(joint_indices, joint_weights, len(rot)), rot, trans)


def point_transforms(joint_indices: ArrayLike, joint_weights: ArrayLike, bind: ArrayLike, frames: ArrayLike) -> Array:
    """``(N, 4, 4)`` the rigid motion that :func:`posed_cage` applies to each point.

    Dual-quaternion skinning moves a point by one rigid motion that depends on its weights only, not on where the
    point is; so it is read off the skinning of the origin and the three unit vectors with the same weights.
    """
    rot, trans = skinning_transforms(bind, frames)
    w = influence_matrix(joint_indices, joint_weights, len(rot))
    n = w.shape[0]
    probes = np.tile(np.vstack([np.zeros(3), np.eye(3)]), (n, 1))
    moved = dual_quaternion(probes, sp.csr_array(sp.kron(w, np.ones((4, 1)))), rot, trans).reshape(n, 4, 3)
    out = np.zeros((n, 4, 4))
    out[:, :3, 3] = moved[:, 0]
    out[:, :3, :3] = np.transpose(moved[:, 1:] - moved[:, :1], (0, 2, 1))
    out[:, 3, 3] = 1.0
    return out


def unposed_cage(posed_points: ArrayLike, joint_indices: ArrayLike, joint_weights: ArrayLike, bind: ArrayLike,
                 frames: ArrayLike) -> Array:
    """The inverse of :func:`posed_cage`: the bind-pose points ``(N, 3)`` that ``frames`` moves to ``posed_points``."""
    p = np.asarray(posed_points, dtype=np.float64)
    t = point_transforms(joint_indices, joint_weights, bind, frames)
    if p.shape != (len(t), 3):
        raise ValueError(f"posed_points: expected shape ({len(t)}, 3), got {p.shape}")
    return np.einsum("nba,nb->na", t[:, :3, :3], p - t[:, :3, 3])


# ----------------------------------------------------------------------------------------------
# Refitting (§4.3)


def refit_cage(subdivision: Subdivision, cage_points: ArrayLike, target_limit_positions: ArrayLike) -> Array:
    """New control points whose limit positions at the control vertices are the targets: ``M A = V`` (§4.3).

    Parameters
    ----------
    subdivision : the cage's topology (all quads).
    cage_points : (N, 3) float, metres; the current control points, in the same pose as the targets.
    target_limit_positions : (N, 3) float, metres; where the limit surface should pass at each control vertex's
        limit point; a row of NaN keeps that vertex's current limit position.

    Returns
    -------
    (N, 3) float64 ``A`` with ``M A = V``, ``M`` the ``(N, N)`` limit stencils of the level-0 vertices; solved
    exactly (sparse LU), or in the least-squares sense if ``M`` is singular.
    """
    p = np.asarray(cage_points, dtype=np.float64)
    v = np.array(target_limit_positions, dtype=np.float64)
    n = subdivision.n_points
    if p.shape != (n, 3) or v.shape != (n, 3):
        raise ValueError(f"cage_points, target_limit_positions: expected ({n}, 3), got {p.shape} and {v.shape}")
    m = subdivision.limit_matrix(0).tocsc()
    keep = ~np.isfinite(v).all(axis=1)
    v[keep] = (m @ p)[keep]
    try:
        a = spla.splu(m).solve(v)
    except RuntimeError:  # exactly singular: the minimum-norm least-squares answer
        a = np.stack([spla.lsqr(m, v[:, k], atol=1e-14, btol=1e-14)[0] for k in range(3)], axis=1)
    return a


# ----------------------------------------------------------------------------------------------
# Fitting the template to the reference scan


def _ring_inflation(n: int) -> float:
    """How much bigger than a circle the control ring of ``n`` points must be for its cubic B-spline limit
    (``(v_{-1} + 4 v_0 + v_1) / 6`` at a vertex) to pass through the circle at the vertices."""
    return 1.0 / (2.0 / 3.0 + np.cos(2.0 * np.pi / n) / 3.0)


def fit_ring_sizes(centres: ArrayLike, axes: ArrayLike, point_ring: ArrayLike, directions: ArrayLike,
                   fallback_radius: ArrayLike, scan_vertices: ArrayLike, scan_triangles: ArrayLike,
                   recentre: ArrayLike | None = None, slab: float = 0.01) -> tuple[Array, Array, NDArray[np.bool_]]:
    """Initial control points: each ring recentred on the scan's cross-section, each point at the scan along its ray.

    Parameters
    ----------
    centres, axes : (R, 3) float; each ring's nominal centre (metres) and its normal (unit; the limb's direction).
    point_ring : (N,) int; the ring of each control point.
    directions : (N, 3) float; each point's direction from its ring's centre (unit, world).
    fallback_radius : (R,) float, metres; the distance used where a point's ray misses the scan (a hole).
    scan_vertices, scan_triangles : the reference scan, metres.
    recentre : (R, 3) float or None; which components of the centre may move (1) and which stay (0), e.g.
        ``(0, 1, 1)`` for a ring on the sagittal plane; None lets every ring move within its plane.
    slab : metres; half-thickness of the scan slice around a ring's plane used to recentre it.

    Returns
    -------
    points (N, 3) float64 metres, centres (R, 3) float64 metres, hit (N,) bool (the ray met the scan).

    A ring's centre moves, within its plane, to the middle of the bounding box of the scan points within ``slab``
    of that plane and within twice the ring's largest fallback distance. Each point's distance ``r`` is its ray's
    first hit (within three times the fallback radius), the ring's median hit where it misses, or the fallback;
    the point goes to ``r`` times the inflation that puts an ``n``-point ring's B-spline limit on the circle.
    """
    c = np.array(centres, dtype=np.float64)
    ax = np.asarray(axes, dtype=np.float64)
    ax = ax / np.linalg.norm(ax, axis=1, keepdims=True)
    ring = np.asarray(point_ring, dtype=np.int64)
    d = np.asarray(directions, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    fallback = np.asarray(fallback_radius, dtype=np.float64)
    sv = np.asarray(scan_vertices, dtype=np.float64)
    mask = np.ones_like(c) if recentre is None else np.asarray(recentre, dtype=np.float64)
    tree = cKDTree(sv)
    for r in range(len(c)):
        near = np.asarray(tree.query_ball_point(c[r], 2.0 * fallback[r]), dtype=np.int64)
        if len(near) == 0:
            continue
        rel = sv[near] - c[r]
        near = near[np.abs(rel @ ax[r]) < slab]
        if len(near) < 8:
            continue
        mid = 0.5 * (sv[near].min(axis=0) + sv[near].max(axis=0)) - c[r]
        shift = (mid - (mid @ ax[r]) * ax[r]) * mask[r]  # stay in the ring's plane
        c[r] += shift
    caster = RayCaster(sv, scan_triangles)
    t, _ = caster.first_hits(c[ring], d, t_max=3.0 * fallback[ring])
    hit = np.isfinite(t)
    dist = t.copy()
    for r in range(len(c)):
        members = ring == r
        good = members & hit
        dist[members & ~hit] = np.median(t[good]) if good.any() else fallback[r]
    counts = np.bincount(ring, minlength=len(c))
    inflate = np.array([_ring_inflation(int(k)) for k in counts[ring]])
    return c[ring] + d * (dist * inflate)[:, None], c, hit


@dataclass(frozen=True)
class CageFit:
    """What :func:`fit_cage` did: per iteration the median and 90th-percentile distance (metres) from the limit
    samples that found a valid scan match, and the fraction of samples that did."""

    iterations: int
    median: tuple[float, ...]
    p90: tuple[float, ...]
    matched: tuple[float, ...]


def _symmetry_basis(n: int, point_mirror: ArrayLike | None, points: Array) -> tuple[sp.csr_array, Array]:
    """``(3N, Z)`` basis ``B`` with ``vec(P) = B z`` for left/right symmetric cages, and the starting ``z``.

    ``vec`` stacks x, y, z columns. A mirror pair shares one point's coordinates (x negated for its partner); a
    point that is its own mirror keeps x = 0. Without a mirror map ``B`` is the identity.
    """
    if point_mirror is None:
        return sp.csr_array(sp.identity(3 * n, format="csr")), points.T.ravel()
    mm = np.asarray(point_mirror, dtype=np.int64)
    if mm.shape != (n,) or (mm[mm] != np.arange(n)).any():
        raise ValueError("point_mirror: expected an involution of shape (N,)")
    rows, cols, vals, z0 = [], [], [], []
    for i in range(n):
        j = int(mm[i])
        if j < i:
            continue
        for k in range(3):
            if k == 0 and i == j:
                continue
            z = len(z0)
            # The pair's shared value is the average of the two (sign-corrected), so a nearly symmetric start
            # becomes its symmetric part.
            sign = MIRROR[k]
            z0.append(0.5 * (points[i, k] + sign * points[j, k]))
            rows.append(k * n + i)
            cols.append(z)
            vals.append(1.0)
            if j != i:
                rows.append(k * n + j)
                cols.append(z)
                vals.append(sign)
    basis = sp.csr_array((vals, (rows, cols)), shape=(3 * n, len(z0)))
    return basis, np.asarray(z0)


def _umbrella(subdivision: Subdivision) -> sp.csr_array:
    """The cage's uniform graph Laplacian ``(N, N)``: each point minus the mean of its edge neighbours."""
    n = subdivision.n_points
    quads = subdivision.faces(0)
    a = quads.ravel()
    b = np.roll(quads, -1, axis=1).ravel()
    adj = sp.csr_array((np.ones(2 * len(a)), (np.concatenate([a, b]), np.concatenate([b, a]))), shape=(n, n))
    adj.data[:] = 1.0  # an edge shared by two faces counted once
    deg = np.asarray(adj.sum(axis=1)).ravel()
    return sp.csr_array(sp.identity(n) - sp.diags(1.0 / deg) @ adj)


class _ScanMatcher:
    """Closest points on a triangle mesh (a k-d tree over triangle centroids, built once), with the triangle's
    normal and whether it touches the scan's boundary (a hole or the scanner's cut)."""

    def __init__(self, vertices: Array, triangles: IntArray, candidates: int = 12) -> None:
        self.mesh = MeshProximity(vertices, triangles, candidates)
        self.corners = self.mesh.corners
        n = np.cross(self.corners[:, 1] - self.corners[:, 0], self.corners[:, 2] - self.corners[:, 0])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        self.normals = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
        edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
        uniq, count = np.unique(edges, axis=0, return_counts=True)
        on_boundary = np.zeros(len(vertices), dtype=bool)
        on_boundary[uniq[count == 1].ravel()] = True
        self.at_boundary = on_boundary[triangles].any(axis=1)

    def __call__(self, points: Array) -> tuple[Array, IntArray]:
        return self.mesh.closest(points)


def fit_cage(subdivision: Subdivision, points: ArrayLike, scan_vertices: ArrayLike, scan_triangles: ArrayLike,
             point_mirror: ArrayLike | None = None, level: int = 3, iterations: int = 8, max_distance: float = 0.03,
             min_normal_cosine: float = 0.5, point_weight: float = 0.1, membrane: float = 0.3) -> tuple[Array, CageFit]:
    """Control points whose limit surface lies on a scan: point-to-plane ICP over the limit samples.

    Parameters
    ----------
    subdivision : the cage's topology (all quads); points : (N, 3) float, metres, the starting cage.
    scan_vertices, scan_triangles : the scan (metres), with holes and open cuts.
    point_mirror : (N,) int or None; keeps the cage symmetric under ``x -> -x`` with this point map.
    level : the level of the limit samples that are matched (level 3: 81 per control face).
    iterations : Gauss-Newton steps; each re-matches the samples to their closest scan points.
    max_distance : metres; a sample farther than this from the scan is not matched (a hole, or another limb).
    min_normal_cosine : a match whose scan triangle's normal is more than ``arccos`` of this away from the sample's
        limit normal (either orientation) is not used; neither is one on a triangle at the scan's boundary.
    point_weight : weight of the point-to-point distance beside the point-to-plane one (keeps sliding in check).
    membrane : weight of the cage's umbrella Laplacian relative to the starting cage's, per control point
        against the mean sample; it shapes the cage where the scan has no data.

    Returns
    -------
    (N, 3) float64 fitted control points, metres, and a :class:`CageFit`.

    Each step minimises ``mean_s [(m_s . (x_s - c_s))^2 + w_p |x_s - c_s|^2] + membrane^2 mean_i |L (P - P_0)|_i^2``
    over the (symmetric) control points, ``x_s`` a matched limit sample (linear in the points), ``c_s`` its closest
    scan point with normal ``m_s``, ``L`` the umbrella operator.
    """
    p0 = np.asarray(points, dtype=np.float64)
    n = subdivision.n_points
    if p0.shape != (n, 3):
        raise ValueError(f"points: expected shape ({n}, 3), got {p0.shape}")
    matcher = _ScanMatcher(np.asarray(scan_vertices, dtype=np.float64), np.asarray(scan_triangles, dtype=np.int64))
    limit = subdivision.limit_matrix(level).tocsr()
    basis, z = _symmetry_basis(n, point_mirror, p0)
    lap = _umbrella(subdivision)
    lap3 = sp.block_diag([lap, lap, lap], format="csr")
    lap_b = (lap3 @ basis).toarray()
    lap_rhs = lap3 @ np.concatenate([p0[:, 0], p0[:, 1], p0[:, 2]])
    medians, p90s, matched = [], [], []
    p = p0
    for _ in range(iterations):
        x, normals, _ = subdivision.limit(p, level)
        c, tri = matcher(x)
        m = matcher.normals[tri]
        gap = np.linalg.norm(x - c, axis=1)
        ok = (gap < max_distance) & ~matcher.at_boundary[tri]
        ok &= np.abs(np.nan_to_num(np.einsum("ij,ij->i", m, normals))) >= min_normal_cosine
        s = np.flatnonzero(ok)
        matched.append(float(ok.mean()))
        medians.append(float(np.median(gap[s])) if len(s) else float("nan"))
        p90s.append(float(np.percentile(gap[s], 90)) if len(s) else float("nan"))
        if len(s) == 0:
            break
        ls = limit[s]
        plane = sp.hstack([sp.diags(m[s, k]) @ ls for k in range(3)], format="csr")
        point = sp.block_diag([ls, ls, ls], format="csr")
        a_data = sp.vstack([plane, np.sqrt(point_weight) * point], format="csr") @ basis
        b_data = np.concatenate([np.einsum("ij,ij->i", m[s], c[s]), np.sqrt(point_weight) * c[s].T.ravel()])
        wd, wr = 1.0 / len(s), membrane**2 / n
        normal = (a_data.T @ a_data).toarray() * wd + lap_b.T @ lap_b * wr
        rhs = a_data.T @ b_data * wd + lap_b.T @ lap_rhs * wr
        z = np.linalg.solve(normal, rhs)
        vec = basis @ z
        p = np.stack([vec[:n], vec[n:2 * n], vec[2 * n:]], axis=1)
    return p, CageFit(len(medians), tuple(medians), tuple(p90s), tuple(matched))


def surface_distances(subdivision: Subdivision, points: ArrayLike, query: ArrayLike, level: int = 3
                      ) -> tuple[Array, NDArray[np.bool_]]:
    """Distance from each query point ``(Q, 3)`` to the cage's limit surface (level-``L`` triangulation), metres.

    Returns ``(distance (Q,), inside (Q,) bool)``: ``inside`` is False where the nearest surface triangle touches
    the surface's boundary (an open edge of the cage), where the query lies beyond the cage, not on it (the head
    above the neck ring, the legs below the hips).
    """
    x, _, quads = subdivision.limit(points, level)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    edges = np.sort(np.stack([quads, np.roll(quads, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    boundary = np.zeros(len(x), dtype=bool)
    boundary[uniq[count == 1].ravel()] = True
    matcher = _ScanMatcher(x, tris)
    q = np.asarray(query, dtype=np.float64)
    closest, which = matcher(q)
    return np.linalg.norm(q - closest, axis=1), ~boundary[tris[which]].any(axis=1)


# ----------------------------------------------------------------------------------------------
# Mirror maps


def face_mirror_map(faces: ArrayLike, point_mirror: ArrayLike) -> IntArray:
    """``(F,)`` the face whose corners are the mirror images of each face's, in reversed winding (a mirror flips
    orientation). Raises ``ValueError`` naming a face that has no mirror image in the cage."""
    f = np.asarray(faces, dtype=np.int64)
    mm = np.asarray(point_mirror, dtype=np.int64)
    index = {tuple(sorted(face.tolist())): i for i, face in enumerate(f)}
    out = np.empty(len(f), dtype=np.int64)
    for i, face in enumerate(f):
        image = mm[face][::-1]
        j = index.get(tuple(sorted(image.tolist())))
        if j is None:
            raise ValueError(f"face {i} {face.tolist()}: its mirror image {image.tolist()} is not a face")
        rolled = [np.roll(image, k).tolist() for k in range(len(image))]
        if f[j].tolist() not in rolled:
            raise ValueError(f"face {i}: its mirror image {image.tolist()} is face {j} {f[j].tolist()} with the same "
                             "winding; a mirror image must wind the other way")
        out[i] = j
    return out


def mirror_face_corners(faces: ArrayLike, point_mirror: ArrayLike, face_mirror: ArrayLike) -> IntArray:
    """``(F, 4)`` for corner ``k`` of face ``f``, the corner of the mirror face that holds the mirror point."""
    f = np.asarray(faces, dtype=np.int64)
    mm = np.asarray(point_mirror, dtype=np.int64)
    g = f[np.asarray(face_mirror, dtype=np.int64)]
    match = g[:, None, :] == mm[f][:, :, None]  # (F, corner of f, corner of mirror face)
    if not (match.sum(axis=2) == 1).all():
        raise ValueError("face_mirror: a face's mirror does not hold the mirror images of its corners")
    return np.argmax(match, axis=2)


def mirror_sample_map(subdivision: Subdivision, level: int, point_mirror: ArrayLike, face_mirror: ArrayLike
                      ) -> IntArray:
    """``(N_L,)`` the level-``L`` sample at the mirror image of each sample (an involution), from the face grids.

    Sample ``grid[f, i, j]`` (:meth:`Subdivision.face_grids`) maps into the mirror face's grid by the symmetry of
    the square that takes each corner of ``f`` to the corner holding its mirror point.
    """
    grids = subdivision.face_grids(level)
    faces = subdivision.faces(0)
    corners = mirror_face_corners(faces, point_mirror, face_mirror)
    s = grids.shape[1] - 1
    square = np.array([[0, 0], [s, 0], [s, s], [0, s]])  # grid index (i, j) of corners 0..3
    origin = square[corners[:, 0]]
    du = (square[corners[:, 1]] - origin) // s
    dv = (square[corners[:, 3]] - origin) // s
    i, j = np.meshgrid(np.arange(s + 1), np.arange(s + 1), indexing="ij")
    ii = origin[:, 0, None, None] + du[:, 0, None, None] * i + dv[:, 0, None, None] * j
    jj = origin[:, 1, None, None] + du[:, 1, None, None] * i + dv[:, 1, None, None] * j
    target = grids[np.asarray(face_mirror)[:, None, None], ii, jj]
    out = np.full(subdivision.vertex_count(level), -1, dtype=np.int64)
    out[grids.ravel()] = target.ravel()
    if (out < 0).any() or (out[out] != np.arange(len(out))).any():
        raise ValueError("point_mirror, face_mirror: the samples' mirror map is not an involution (the cage is not "
                         "mirror-symmetric in its topology)")
    return out
