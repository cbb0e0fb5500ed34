"""The weak bone prior of eq. 3's solve: where the markers decide the bones, and what holds the rest.

The prior starts at the template's bone translations (:func:`pipeline.core.posesolve.solve`'s first minimisations)
and is then re-centred round by round (:func:`recentred_prior`) along the combinations of bone translations the
markers pin to within :data:`PRIOR_SPREAD` (the eigen-directions of their curvature, each with its standard error,
:func:`prior_directions`), so the template decides only where the markers cannot, not where they merely decide weakly;
along the others it holds the template scaled to the subject (:func:`subject_scale`). A translation the template gives
a ``translation_spread`` has a prior of its own beside these, never loosened (:func:`spread_rows`). docs/design.md and
docs/solve-accuracy.md give the reasoning.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import null_space

from pipeline.core.kinematics import KinematicModel, Params
from pipeline.core.solveproblem import Array, Problem, normal_equations, schur_reduced, terms_at

if TYPE_CHECKING:
    from pipeline.specs.skeleton import SkeletonSpec

PRIOR_FLOOR = 0.01
"""The bone prior's weight never drops below this share of ``bone_prior`` in the re-centred rounds, so the template
still breaks a tie the markers leave exactly flat."""
SCALE_SHARE = 0.5
"""The least share of the template's squared bone length that the decided directions must hold for the subject's
scale to be read from them (:func:`subject_scale`): less says nothing about the subject's size."""
SUBJECT_SCALES = (0.5, 2.0)
"""The range of the subject's scale relative to the template (:func:`subject_scale`): no adult is half or twice its
size."""
PRIOR_SPREAD = 0.01
"""Metres: the bone prior is loosened only along combinations of bone translations the markers leave at
most this uncertain (a standard error, :func:`prior_directions`); along the others it stays at the
template scaled to the subject (:func:`subject_scale`), full weight, since a centimetre-uncertain direction is better
held at a subject-sized template than left to noise."""


def _marker_curvature(problem: Problem, params: Params) -> tuple[Array, float]:
    """The marker term's Gauss-Newton curvature reduced to the globals ``(K, K)`` (scaled units),
    and the residual's RMS per coordinate (metres).

    Every scan's pose and every free local marker is eliminated, so a direction the poses or the
    markers' local positions can absorb has no curvature: the markers do not decide it.
    """
    data = replace(problem, prior_rows=np.zeros((0, problem.model.global_size)), prior_target=np.zeros(0))
    terms = terms_at(data, params, jacobian=True)
    normal = normal_equations(data, terms)
    k_count = problem.model.global_size
    u_inv = np.linalg.pinv(normal.u, hermitian=True)
    reduced = schur_reduced(normal, normal.v, u_inv)
    h = reduced[:k_count, :k_count] - reduced[:k_count, k_count:] @ np.linalg.pinv(
        reduced[k_count:, k_count:], hermitian=True) @ reduced[k_count:, :k_count]
    sigma = float(np.sqrt(np.sum(terms.residual ** 2) / max(3 * int(problem.active.sum()), 1)))
    return h, sigma


def prior_directions(problem: Problem, params: Params, translation: NDArray[np.bool_], limit: float
                     ) -> tuple[Array, NDArray[np.bool_], float]:
    """``(V (K, T), decided (T,), sigma)``: orthonormal combinations of the ``T`` bone translation DOFs (columns of
    ``V``, unit in metres), whether the markers pin each to within ``limit`` metres, and the markers' RMS misfit per
    coordinate (metres).

    The marker term's curvature (:func:`_marker_curvature`, poses and local markers eliminated) is reduced to
    the translations by eliminating the axes too (they have no prior), and split into its eigen-directions:
    direction ``v`` with curvature ``lambda`` per square metre has the standard error ``sigma / sqrt(lambda)``
    (``sigma`` the residual's RMS per coordinate). The directions are independent, so each is judged on its
    own: two bones that trade against each other (the clavicle's and the shoulder's lateral offsets, whose sum
    the arm's rotation fixes) are decided in their sum and undecided in their difference. Exact markers leave
    no spread wherever they decide at all; a session with one arm scan leaves most of the arm centimetres
    uncertain.
    """
    h, sigma = _marker_curvature(problem, params)
    scale = problem.global_scale
    h = h / np.outer(scale, scale)  # per metre (or per radian of an axis' coordinates)
    t, a = np.flatnonzero(translation), np.flatnonzero(~translation)
    h_t = h[np.ix_(t, t)]
    if len(a):
        h_t = h_t - h[np.ix_(t, a)] @ np.linalg.pinv(h[np.ix_(a, a)], hermitian=True) @ h[np.ix_(a, t)]
    curvature, vectors = np.linalg.eigh(0.5 * (h_t + h_t.T))
    with np.errstate(divide="ignore", invalid="ignore"):
        spread = np.where(curvature > 0.0, sigma / np.sqrt(np.where(curvature > 0.0, curvature, 1.0)), np.inf)
    basis = np.zeros((problem.model.global_size, len(t)))
    basis[t] = vectors
    return basis, spread <= limit, sigma


def spread_rows(spec: SkeletonSpec, model: KinematicModel) -> tuple[Array, Array]:
    """``(D (R, K), spread (R,))``: unit rows over the globals, one per direction of a solved bone translation the
    template gives a ``translation_spread`` (metres): all three of a joint's, or for an axis joint the two across its
    default axis (along it the slide is the gauge's, :func:`pipeline.core.kinematics.gauge_residuals`)."""
    rows, spreads = [], []
    for j, joint in enumerate(spec.joints):
        o = model.trans_offset[j]
        if joint.translation_spread is None or joint.mirror is not None or o < 0:
            continue
        directions = np.eye(3) if joint.axis is None else null_space(np.asarray(joint.axis, dtype=np.float64)[None])
        for d in directions.T:
            row = np.zeros(model.global_size)
            row[o:o + 3] = d
            rows.append(row)
            spreads.append(joint.translation_spread)
    return np.array(rows).reshape(-1, model.global_size), np.array(spreads)


def subject_scale(template: Array, solved: Array, decided: NDArray[np.bool_]) -> float:
    """The scale of the template's skeleton that best matches the solution along the decided directions (least
    squares over ``template (T,)`` and ``solved (T,)``, coordinates in :func:`prior_directions`' basis, metres),
    within :data:`SUBJECT_SCALES`. A subject a third taller than the template has bones about a third longer, the
    ones the markers leave undecided too: the prior pulls those toward the template at the subject's size, not its
    own. 1 where the decided directions hold less than :data:`SCALE_SHARE` of the template's squared length: they
    do not say how large the subject is (a session of the reference scan alone decides one direction, across the
    bones, and a scale read from it is rounding)."""
    t, s = template[decided], solved[decided]
    held = float(t @ t)
    if held < SCALE_SHARE * float(template @ template):
        return 1.0
    return float(np.clip(float(t @ s) / held, *SUBJECT_SCALES))


def recentred_prior(problem: Problem, params: Params, template: Array, translation: NDArray[np.bool_],
                    loosened: float, full: float, across: Array, spreads: Array) -> tuple[Problem, NDArray[np.bool_]]:
    """``(problem, decided)``: ``problem`` with the bone prior of one round, and which of :func:`prior_directions`'
    directions the markers decide (``problem`` unchanged where they decide none).

    Along a decided direction the prior is centred on the solution ``params`` at weight ``loosened``, elsewhere on
    the ``template (K,)`` scaled to the subject at weight ``full``; the template's spreads (``across``, ``spreads``:
    :func:`spread_rows`) add rows at the weight that makes a standard error of ``spread`` count as much as the
    markers' misfit, centred on the template itself.
    """
    basis, decided, sigma = prior_directions(problem, params, translation, PRIOR_SPREAD)
    if not decided.any():
        return problem, decided
    weight = np.where(decided, loosened, full)
    solved, template_along = basis.T @ params.glob, basis.T @ template
    target = np.where(decided, solved, subject_scale(template_along, solved, decided) * template_along)
    spread_weight = sigma / spreads
    return replace(problem, prior_rows=np.vstack([weight[:, None] * basis.T, spread_weight[:, None] * across]),
                   prior_target=np.concatenate([weight * target, spread_weight * (across @ template)])), decided
