"""Eq. 3 as one least-squares problem: which terms count, which DOFs move, the objective and its normal equations.

A :class:`Problem` is fixed data (the observations, the locks, the DOF scaling, the prior and the optional terms);
:func:`terms_at` evaluates the objective at a point of :class:`~pipeline.core.kinematics.Params`, with the Jacobian
when asked; :func:`normal_equations` and :func:`damped_step` give one Levenberg-Marquardt step with every scan's own
unknowns eliminated (a Schur complement: each scan's rows touch only its own pose), so only the kinematics and the
local markers meet in a dense system. The minimisers are :mod:`pipeline.core.solveminimisers`; the reasoning is
docs/design.md's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from pipeline.core import kinematics as kin
from pipeline.core.kinematics import KinematicModel, Params

Array = NDArray[np.float64]
NO_PAIRS = np.zeros((0, 2), dtype=np.int64)
METRE_RANGE = 1.0
"""Metres per unit of a scaled translation DOF: a body fits in [-1, 1] m around its base."""
RADIAN_RANGE = np.pi
"""Radians per unit of a scaled angle or rotation-vector DOF."""
CURVATURE_FLOOR = 0.1
"""The least curvature a robust loss keeps along a residual in the LM steps (:func:`loss_metric`), relative to
``rho'``: past the Cauchy loss's inflection (a marker more than one scale off) its curvature there is negative."""


def mirror_gaps(local: Array, pairs: Array | tuple[tuple[int, int], ...]) -> Array:
    """``(Q, 3)`` metres: each mirror pair's ``m_a - diag(-1, 1, 1) m_b`` for local positions ``local (M, 3)`` and
    marker index pairs ``(Q, 2)``; zero where the pair is exactly symmetric about its joint's midline."""
    a, b = np.asarray(pairs, dtype=np.int64).reshape(-1, 2).T
    return local[a] - local[b] @ kin.MIRROR


def dof_scales(model: KinematicModel, s_count: int) -> tuple[Array, Array, float]:
    """§3.3's DOF scaling ``(pose (P,), global (K,), local)``: range, then the transforms moved (times the scans, for
    globals), so that every scaled DOF ranges over about [-1, 1] and moves the cost alike."""
    moved = model.below.sum(axis=1).astype(np.float64)  # transforms at and below each joint
    pose_scale = np.empty(model.pose_size)
    for i, j in enumerate(model.pose_joint):
        unit = METRE_RANGE if i < 3 else RADIAN_RANGE
        pose_scale[i] = unit / moved[j]
    global_scale = np.empty(model.global_size)
    for i, (group, label) in enumerate(zip(model.global_joints, model.global_labels, strict=True)):
        unit = METRE_RANGE if ".translation." in label else RADIAN_RANGE
        global_scale[i] = unit / (sum(moved[j] for j in group) * s_count)
    return pose_scale, global_scale, METRE_RANGE / s_count


# ----------------------------------------------------------------------------------------------
# The problem and its objective.

@dataclass(frozen=True, kw_only=True)
class Problem:
    """One least-squares problem: which terms count and which DOFs move (all arrays fixed). Built by keyword; a step
    of the solve poses the next one with :func:`dataclasses.replace`."""

    model: KinematicModel
    marker_joint: NDArray[np.int64]  # (M,)
    observed: Array  # (S, M, 3), 0 where not seen
    active: NDArray[np.bool_]  # (S, M) terms of the objective
    pose_free: NDArray[np.bool_]  # (S, P)
    marker_free: NDArray[np.bool_]  # (M,)
    solve_globals: bool  # False: the kinematics are held (IK), and neither the gauge nor the bone prior counts
    pose_scale: Array  # (P,) metres or radians per scaled unit
    local_scale: float
    scan_groups: tuple[NDArray[np.int64], ...]  # scans that see the same markers (a data set's)
    global_scale: Array = field(default_factory=lambda: np.zeros(0))  # (K,); 0 holds a global DOF
    robust: str | None = None  # None: least squares
    robust_scale: float = 1.0  # metres
    # (R,) metres and (R, K) per metre: the bone prior's residual is prior_rows @ glob - prior_target
    prior_target: Array = field(default_factory=lambda: np.zeros(0))
    prior_rows: Array = field(default_factory=lambda: np.zeros((0, 0)))
    # (Q, 2) markers whose local positions mirror each other: residual sqrt(mirror_weight) (m_a - X m_b)
    mirror_pairs: NDArray[np.int64] = field(default_factory=NO_PAIRS.copy)
    mirror_weight: float = 0.0
    # (M, B) the skin blend weights that are solved (None: params.blend is held, and no blend columns);
    # each weight w adds the residual blend_prior * w (metres), a weak pull toward the rigid marker.
    blend_free: NDArray[np.bool_] | None = None
    blend_prior: float = 0.0
    # (R, 2) markers of one joint near each other on the skin, and (R,) metres per unit weight: each pair adds the
    # residual smooth * (w_a - w_b) per shared weight, so a weight the scans leave open follows its neighbours'.
    blend_pairs: NDArray[np.int64] = field(default_factory=NO_PAIRS.copy)
    blend_smooth: Array = field(default_factory=lambda: np.zeros(0))


def robust_loss(name: str | None, z: Array) -> tuple[Array, Array, Array]:
    """``rho(z)``, ``rho'(z)`` and ``rho''(z)`` of scipy's robust losses (``z`` the squared distance over the scale
    squared)."""
    if name is None:
        return z, np.ones_like(z), np.zeros_like(z)
    if name == "soft_l1":
        s = np.sqrt(1.0 + z)
        return 2.0 * (s - 1.0), 1.0 / s, -0.5 / (s * s * s)
    if name == "huber":
        big = z > 1.0
        root = np.sqrt(np.where(big, z, 1.0))
        return (np.where(big, 2.0 * root - 1.0, z), np.where(big, 1.0 / root, 1.0),
                np.where(big, -0.5 / (root * root * root), 0.0))
    if name == "cauchy":
        return np.log1p(z), 1.0 / (1.0 + z), -1.0 / (1.0 + z) ** 2
    return np.arctan(z), 1.0 / (1.0 + z * z), -2.0 * z / (1.0 + z * z) ** 2  # arctan


@dataclass(frozen=True)
class Terms:
    """The objective at one point: value, weighted residuals and (optionally) the Jacobian."""

    cost: float
    residual: Array  # (S, M, 3) model minus observed, 0 for inactive terms
    weight: Array  # (S, M) rho'(z), 0 for inactive terms
    bend: Array  # (S, M) 2 z rho''(z) / rho'(z): the loss's own curvature along each residual (0: least squares)
    jacobian: kin.MarkerJacobian | None
    side: Array  # (G,) residuals besides the markers: the gauge, then the bone prior
    side_jacobian: Array  # (G, K)
    mirror: Array  # (Q, 3) the mirror pairs' residuals, sqrt(weight) (m_a - X m_b), metres
    blend: Array | None  # (M, B) the blend weights the terms were evaluated at
    smooth: Array  # (R, B) the blend pairs' residuals, smooth (w_a - w_b), metres


def terms_at(problem: Problem, params: Params, jacobian: bool) -> Terms:
    """The objective's terms at ``params``, with the markers' Jacobian where ``jacobian`` (the steps need it, the
    trial points' costs do not)."""
    if jacobian:
        jac = kin.marker_jacobian(problem.model, params, problem.marker_joint, with_global=problem.solve_globals)
        positions = jac.positions
    else:
        jac = None
        positions = kin.marker_positions(problem.model, params, problem.marker_joint)
    residual = np.where(problem.active[..., None], positions - problem.observed, 0.0)
    f2 = problem.robust_scale ** 2 if problem.robust else 1.0
    z = np.sum(residual * residual, axis=-1) / f2
    rho, weight_all, curve = robust_loss(problem.robust, z)
    weight = np.where(problem.active, weight_all, 0.0)
    bend = np.where(problem.active, 2.0 * z * curve / weight_all, 0.0)  # rho' > 0 for every loss
    if problem.solve_globals:
        gauge, gauge_jac = kin.gauge_residuals(problem.model, params.glob)
        side = np.concatenate([gauge, problem.prior_rows @ params.glob - problem.prior_target])
        side_jac = np.vstack([gauge_jac, problem.prior_rows])
    else:
        side, side_jac = np.zeros(0), np.zeros((0, problem.model.global_size))
    mirror = np.sqrt(problem.mirror_weight) * mirror_gaps(params.local, problem.mirror_pairs)
    cost = 0.5 * f2 * float(np.sum(np.where(problem.active, rho, 0.0))) + 0.5 * float(side @ side) \
        + 0.5 * float(np.sum(mirror * mirror))
    smooth = np.zeros((0, 0))
    if problem.blend_free is not None and params.blend is not None:
        cost += 0.5 * problem.blend_prior ** 2 * float(np.sum(params.blend * params.blend))
        a, b = problem.blend_pairs.T  # one joint's markers: the same columns are solved for both, the others 0
        smooth = problem.blend_smooth[:, None] * (params.blend[a] - params.blend[b])
        cost += 0.5 * float(np.sum(smooth * smooth))
    return Terms(cost, residual, weight, bend, jac, side, side_jac, mirror, params.blend, smooth)


def marker_width(problem: Problem) -> int:
    """Unknowns per free marker: its local position, and its blend weights where the weights are solved."""
    return 3 if problem.blend_free is None else 3 + problem.blend_free.shape[1]


def stepped(problem: Problem, params: Params, d_pose: Array, d_glob: Array, d_local: Array) -> Params:
    """``params`` plus a step given in scaled units (locked DOFs do not move); ``d_local (M, L)``: local positions,
    then blend weights (:func:`marker_width`), which stay in [0, 1] and sum to at most 1 (the own joint's share)."""
    pose = params.pose + np.where(problem.pose_free, d_pose * problem.pose_scale, 0.0)
    glob = params.glob + (d_glob * problem.global_scale if problem.solve_globals else 0.0)
    local = params.local + np.where(problem.marker_free[:, None], d_local[:, :3] * problem.local_scale, 0.0)
    blend = params.blend
    if problem.blend_free is not None and blend is not None:
        free = problem.marker_free[:, None] & problem.blend_free
        blend = np.clip(blend + np.where(free, d_local[:, 3:] * problem.local_scale, 0.0), 0.0, 1.0)
        blend = blend / np.maximum(blend.sum(axis=1, keepdims=True), 1.0)
    return Params(pose, glob, local, params.chart, blend)


def recentred(model: KinematicModel, params: Params) -> Params:
    """The same point with every rotation vector folded into its chart (vectors back to zero)."""
    chart = params.chart.copy()
    pose = params.pose.copy()
    for j in np.flatnonzero(model.rot_size == 3):
        o = model.rot_offset[j]
        chart[:, j] = chart[:, j] @ kin.so3_exp(pose[:, o:o + 3])
        pose[:, o:o + 3] = 0.0
    return Params(pose, params.glob, params.local, chart, params.blend)


def cost_gradient(problem: Problem, terms: Terms) -> tuple[Array, Array, Array]:
    """Gradient of the cost in scaled units: per-scan ``(S, P)``, global ``(K,)``, local ``(M, L)``
    (:func:`marker_width`)."""
    jac = terms.jacobian
    assert jac is not None
    wr = terms.residual * terms.weight[..., None]
    g_pose = np.einsum("smip,smi->sp", jac.d_pose, wr) * problem.pose_scale
    g_pose = np.where(problem.pose_free, g_pose, 0.0)
    if problem.solve_globals:
        g_glob = (np.einsum("smik,smi->k", jac.d_global, wr) + terms.side_jacobian.T @ terms.side) \
            * problem.global_scale
    else:
        g_glob = np.zeros(problem.model.global_size)
    g_local = np.einsum("smij,smi->mj", jac.d_local, wr)
    a, b = problem.mirror_pairs.T
    root = np.sqrt(problem.mirror_weight)
    np.add.at(g_local, a, root * terms.mirror)
    np.add.at(g_local, b, -root * terms.mirror @ kin.MIRROR)
    if problem.blend_free is not None:
        g_blend = np.einsum("smib,smi->mb", jac.d_blend, wr) + problem.blend_prior ** 2 * terms.blend
        a, b = problem.blend_pairs.T
        np.add.at(g_blend, a, problem.blend_smooth[:, None] * terms.smooth)
        np.add.at(g_blend, b, -problem.blend_smooth[:, None] * terms.smooth)
        g_local = np.hstack([g_local, np.where(problem.blend_free, g_blend, 0.0)])
    g_local = np.where(problem.marker_free[:, None], g_local * problem.local_scale, 0.0)
    return g_pose, g_glob, g_local


# ----------------------------------------------------------------------------------------------
# The Gauss-Newton normal equations, block-sparse.

@dataclass(frozen=True)
class Normal:
    """Gauss-Newton normal equations in scaled units, split into per-scan and shared blocks.

    ``u (S, P, P)`` and ``g_pose (S, P)``: each scan's own block (locked DOFs: identity row, zero
    gradient); ``w (S, P, G)``: scan-to-shared coupling; ``v (G, G)`` and ``g_shared (G,)``: the
    shared unknowns, global kinematics first, then the free markers' local positions. ``groups``:
    (scans, shared columns their rows touch) per group of scans: a data set sees only its own
    markers, so the Schur complement is summed group by group over those columns only.
    """

    u: Array
    g_pose: Array
    w: Array
    v: Array
    g_shared: Array
    groups: tuple[tuple[NDArray[np.int64], NDArray[np.int64]], ...]


def loss_metric(terms: Terms, exact_loss: bool) -> tuple[Array, Array]:
    """``(A (S, M, 3, 3) or (S, M, 1, 1), r' (S, M, 3))``: each marker's Jacobian rows become ``A J`` and its residual
    ``r'``, so that ``J^T A^T r'`` is the cost's gradient and ``J^T A^T A J`` the Gauss-Newton curvature.

    Least squares and ``exact_loss`` False: ``A = sqrt(rho')``, ``r' = sqrt(rho') r`` (iteratively reweighted least
    squares: the loss's weights held for the step). ``exact_loss``: Triggs' correction, the loss's own curvature
    along the residual too, ``A^T A = rho' I + 2 rho'' r r^T / f^2``; that direction's eigenvalue ``rho' (1 + bend)``
    is held at :data:`CURVATURE_FLOOR` of ``rho'`` or more (it is negative past a redescending loss's inflection),
    so ``A = sqrt(rho') (I + (beta - 1) u u^T)`` with ``u`` the residual's direction and ``r' = sqrt(rho') r / beta``.
    """
    root = np.sqrt(terms.weight)
    if not exact_loss or not np.any(terms.bend):
        return root[..., None, None], terms.residual * root[..., None]
    beta = np.sqrt(np.maximum(1.0 + terms.bend, CURVATURE_FLOOR))
    length = np.linalg.norm(terms.residual, axis=-1, keepdims=True)
    unit = terms.residual / np.where(length > 0.0, length, 1.0)
    along = unit[..., :, None] * unit[..., None, :]  # (S, M, 3, 3) the projection onto each residual's direction
    metric = root[..., None, None] * (np.eye(3) + (beta - 1.0)[..., None, None] * along)
    return metric, terms.residual * (root / beta)[..., None]


def normal_equations(problem: Problem, terms: Terms, exact_loss: bool = False) -> Normal:
    """The normal equations at ``terms`` (``exact_loss``: with the robust loss's curvature, :func:`loss_metric`)."""
    jac = terms.jacobian
    assert jac is not None
    s_count, m_count = terms.weight.shape
    metric, rw = loss_metric(terms, exact_loss)

    def lift(rows: Array, markers: NDArray[np.int64] | slice = slice(None)) -> Array:
        # Jacobian rows (S, M', 3, N) of the markers ``markers`` into the loss's metric.
        m = metric[:, markers]
        return m @ rows if m.shape[-1] == 3 else rows * m

    jq = lift(jac.d_pose * problem.pose_scale)
    jq = np.where(problem.pose_free[:, None, None, :], jq, 0.0)  # (S, M, 3, P)
    p = problem.model.pose_size
    jq2 = jq.reshape(s_count, 3 * m_count, p)
    r2 = rw.reshape(s_count, 3 * m_count)
    u = np.swapaxes(jq2, 1, 2) @ jq2
    g_pose = (np.swapaxes(jq2, 1, 2) @ r2[..., None])[..., 0]
    # Locked DOFs have zero columns in jq: an identity row keeps their step at zero.
    u[:, np.arange(p), np.arange(p)] += ~problem.pose_free

    blocks_w, grads = [], []
    k_count = problem.model.global_size if problem.solve_globals else 0
    free_m = np.flatnonzero(problem.marker_free)
    if k_count:
        jk = lift(jac.d_global * problem.global_scale)
        jk2 = jk.reshape(s_count, 3 * m_count, k_count)
        blocks_w.append(np.swapaxes(jq2, 1, 2) @ jk2)
        gj = terms.side_jacobian * problem.global_scale
        jk_flat = jk2.reshape(-1, k_count)
        grads.append(jk_flat.T @ r2.ravel() + gj.T @ terms.side)
    width = marker_width(problem)
    if free_m.size:
        jm = lift(jac.d_local[:, free_m] * problem.local_scale, free_m)  # (S, F, 3, 3)
        if width > 3:  # the blend weights' columns (zero where a weight is held)
            jb = jac.d_blend[:, free_m] * np.where(problem.blend_free[free_m], problem.local_scale, 0.0)[:, None]
            jm = np.concatenate([jm, lift(jb, free_m)], axis=3)  # (S, F, 3, 3 + B)
        blocks_w.append(np.einsum("smip,smij->spmj", jq[:, free_m], jm, optimize=True)
                        .reshape(s_count, p, width * free_m.size))
        g_m = np.einsum("smij,smi->mj", jm, rw[:, free_m])
        if width > 3:
            g_m[:, 3:] += problem.blend_prior ** 2 * problem.local_scale * terms.blend[free_m]
        grads.append(g_m.ravel())
    g_count = k_count + width * free_m.size
    v = np.zeros((g_count, g_count))
    if k_count:
        v[:k_count, :k_count] = jk_flat.T @ jk_flat + gj.T @ gj
        # Held globals (scale 0) have zero columns: an identity row keeps their step at zero.
        v[np.arange(k_count), np.arange(k_count)] += problem.global_scale == 0.0
    if free_m.size:
        mm = np.einsum("smij,smil->mjl", jm, jm)
        if width > 3:
            # The prior on each weight; a held weight's zero column gets an identity row (its step stays zero).
            held = ~problem.blend_free[free_m]
            diagonal = np.arange(3, width)
            mm[:, diagonal, diagonal] += np.where(held, 1.0, problem.blend_prior ** 2 * problem.local_scale ** 2)
        for i in range(free_m.size):
            a = k_count + width * i
            v[a:a + width, a:a + width] = mm[i]
        if k_count:
            km = np.einsum("smik,smij->kmj", jk[:, free_m], jm, optimize=True).reshape(k_count, width * free_m.size)
            v[:k_count, k_count:] = km
            v[k_count:, :k_count] = km.T
    w = np.concatenate(blocks_w, axis=2) if blocks_w else np.zeros((s_count, p, 0))
    g_shared = np.concatenate(grads) if grads else np.zeros(0)
    _add_mirror_terms(problem, terms, free_m, k_count, v, g_shared)
    _add_smooth_terms(problem, terms, free_m, k_count, v, g_shared)
    columns = ((scans, np.flatnonzero(np.any(w[scans] != 0.0, axis=(0, 1)))) for scans in problem.scan_groups)
    # A group whose rows touch no shared column (nothing global solved, its markers held) adds nothing.
    return Normal(u, g_pose, w, v, g_shared, tuple((scans, cols) for scans, cols in columns if cols.size))


def _local_columns(problem: Problem, free_m: NDArray[np.int64], k_count: int) -> NDArray[np.int64]:
    """``(M,)``: the first shared column of each free marker's local block (-1 for a marker that is not free)."""
    column = np.full(len(problem.marker_joint), -1)
    column[free_m] = k_count + marker_width(problem) * np.arange(free_m.size)
    return column


def _add_mirror_terms(problem: Problem, terms: Terms, free_m: NDArray[np.int64], k_count: int, v: Array,
                      g_shared: Array) -> None:
    """Add the mirror pairs' rows to the shared normal equations ``v`` and ``g_shared`` (in place).

    Each pair's residual ``sqrt(weight) (m_a - X m_b)`` couples two markers' local blocks and nothing else; a
    marker that is not free contributes no column (its position is a constant of the row).
    """
    column = _local_columns(problem, free_m, k_count)
    weight = problem.mirror_weight * problem.local_scale ** 2
    root = np.sqrt(problem.mirror_weight) * problem.local_scale
    for (a, b), r in zip(problem.mirror_pairs, terms.mirror, strict=True):
        ca, cb = column[a], column[b]
        if ca >= 0:
            v[ca:ca + 3, ca:ca + 3] += weight * np.eye(3)
            g_shared[ca:ca + 3] += root * r
        if cb >= 0:
            v[cb:cb + 3, cb:cb + 3] += weight * np.eye(3)
            g_shared[cb:cb + 3] -= root * (kin.MIRROR @ r)
        if ca >= 0 and cb >= 0:
            v[ca:ca + 3, cb:cb + 3] -= weight * kin.MIRROR
            v[cb:cb + 3, ca:ca + 3] -= weight * kin.MIRROR


def _add_smooth_terms(problem: Problem, terms: Terms, free_m: NDArray[np.int64], k_count: int, v: Array,
                      g_shared: Array) -> None:
    """Add the blend pairs' rows (``Problem.blend_pairs``) to the shared normal equations (in place): each couples
    the same weight column of two markers' local blocks; a weight held in this step is a constant of the row."""
    if problem.blend_free is None or not len(problem.blend_pairs):
        return
    column = _local_columns(problem, free_m, k_count)
    offsets = 3 + np.arange(problem.blend_free.shape[1])
    # (M, B): each weight's shared column, -1 where the marker or the weight is held
    weight_column = np.where(problem.blend_free & (column[:, None] >= 0), column[:, None] + offsets, -1)
    for (a, b), smooth, r in zip(problem.blend_pairs, problem.blend_smooth, terms.smooth, strict=True):
        root = smooth * problem.local_scale
        ca, cb = weight_column[a], weight_column[b]
        for mine, other, sign in ((ca, cb, 1.0), (cb, ca, -1.0)):
            on = mine >= 0
            v[mine[on], mine[on]] += root ** 2
            g_shared[mine[on]] += sign * root * r[on]
            both = on & (other >= 0)
            v[mine[both], other[both]] -= root ** 2


def schur_reduced(normal: Normal, v: Array, u_inv: Array) -> Array:
    """``v - W^T U^-1 W`` ``(G, G)``: the shared block with every scan's own unknowns eliminated, ``u_inv (S, P, P)``
    the inverted per-scan blocks (damped, or a pseudo-inverse), summed group by group over the columns each group's
    rows touch (:class:`Normal`)."""
    reduced = v.copy()
    for scans, cols in normal.groups:
        w_g = normal.w[scans][:, :, cols]
        reduced[np.ix_(cols, cols)] -= w_g.reshape(-1, cols.size).T @ (u_inv[scans] @ w_g).reshape(-1, cols.size)
    return reduced


def damped_step(normal: Normal, lam: float) -> tuple[Array, Array, float, float] | None:
    """Solve ``(H + lam D) d = -g`` by eliminating the per-scan blocks; ``D`` is Marquardt's diag(H).

    Returns the per-scan step ``(S, P)``, the shared step ``(G,)``, the predicted decrease of the cost and the
    gradient along the step ``g . d``; None when the system is numerically singular (the caller raises ``lam``).
    """
    p = normal.u.shape[1]
    diag_u = np.maximum(normal.u[:, np.arange(p), np.arange(p)], 1e-12)
    ud = normal.u.copy()
    ud[:, np.arange(p), np.arange(p)] += lam * diag_u
    diag_v = np.maximum(np.diag(normal.v), 1e-12) if normal.v.size else np.zeros(0)
    vd = normal.v + np.diag(lam * diag_v)
    g_count = normal.v.shape[0]
    # H + lam D is positive definite for lam > 0. The blocks are inverted outright (21 x 21 at most) and the reduced
    # system solved by LU: at these sizes OpenBLAS's threaded Cholesky is far slower than its LU on shared cores.
    try:
        u_inv = np.linalg.inv(ud)
        a_g = (u_inv @ normal.g_pose[..., None])[..., 0]
        if g_count:
            reduced = schur_reduced(normal, vd, u_inv)
            rhs = -(normal.g_shared - normal.w.reshape(-1, g_count).T @ a_g.ravel())
            d_shared = np.linalg.solve(reduced, rhs)
        else:
            d_shared = np.zeros(0)
    except np.linalg.LinAlgError:
        return None
    if not (np.all(np.isfinite(d_shared)) and np.all(np.isfinite(a_g))):
        return None
    d_pose = -a_g - (u_inv @ (normal.w @ d_shared)[..., None])[..., 0]
    g_dot = float(np.sum(normal.g_pose * d_pose) + normal.g_shared @ d_shared)
    damping = float(np.sum(diag_u * d_pose * d_pose) + diag_v @ (d_shared * d_shared))
    return d_pose, d_shared, 0.5 * (lam * damping - g_dot), g_dot


def split_shared(problem: Problem, d_shared: Array) -> tuple[Array, Array]:
    """The shared step ``(G,)`` as ``(d_glob (K,), d_local (M, L))``, the layout :func:`stepped` takes (zero for the
    globals when they are held, and for markers that are not free)."""
    k_count = problem.model.global_size if problem.solve_globals else 0
    width = marker_width(problem)
    d_local = np.zeros((len(problem.marker_joint), width))
    d_local[problem.marker_free] = d_shared[k_count:].reshape(-1, width)
    return (d_shared[:k_count] if k_count else np.zeros(problem.model.global_size)), d_local
