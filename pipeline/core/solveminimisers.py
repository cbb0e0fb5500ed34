"""Minimisers of one :class:`~pipeline.core.solveproblem.Problem`: Levenberg-Marquardt and the paper's L-BFGS-B.

``"lm"`` takes block-sparse Gauss-Newton steps (:func:`pipeline.core.solveproblem.normal_equations`) damped by
Marquardt's diagonal; under a robust loss its curvature carries the loss's own second derivative (Triggs' correction,
:func:`pipeline.core.solveproblem.loss_metric`), and a step that falls far short of the minimum along its line is
lengthened (:func:`_longer_step`). ``"lbfgsb"`` is scipy's L-BFGS-B with the analytic gradient, ``"lbfgsb-fd"`` with
finite differences (a benchmark baseline). Rotation vectors are folded into their charts after every step.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import scipy.optimize

from pipeline.core.kinematics import Params
from pipeline.core.solveproblem import (
    Array,
    Problem,
    Terms,
    cost_gradient,
    damped_step,
    marker_width,
    normal_equations,
    recentred,
    split_shared,
    stepped,
    terms_at,
)

LONG_STEP_GAIN = 1.5
"""An accepted LM step whose actual decrease is this many times the predicted one is tried longer
(:func:`_longer_step`)."""
LONG_STEP_LIMIT = 100.0
"""The longest multiple of an LM step :func:`_longer_step` tries."""


# ----------------------------------------------------------------------------------------------
# Levenberg-Marquardt on the block-sparse normal equations.

def _at_bounds_held(problem: Problem, terms: Terms) -> Problem:
    """``problem`` with the blend weights that sit at 0 or 1 and that the gradient pushes further out held for one
    step (an active set): a Gauss-Newton step taken through them and clipped back would be one its quadratic model
    did not predict, and Levenberg-Marquardt would shrink every other unknown's step for it."""
    if problem.blend_free is None or terms.blend is None:
        return problem
    gradient = cost_gradient(problem, terms)[2][:, 3:]
    w = terms.blend
    pushed = ((w <= 0.0) & (gradient > 0.0)) | ((w >= 1.0) & (gradient < 0.0))
    return replace(problem, blend_free=problem.blend_free & ~pushed)


def _longer_step(problem: Problem, step_problem: Problem, params: Params, step: tuple[Array, Array, Array],
                 cost: float, g_dot: float, trial: Params, trial_cost: float) -> tuple[Params, float]:
    """``(params, cost)``: the accepted ``trial`` (``params`` plus ``step``) and its cost, or a longer multiple of the
    step (at most :data:`LONG_STEP_LIMIT`) where the cost is lower still (``g_dot``: the gradient along the step;
    ``cost``: the cost at ``params``).

    A gain near 2 says the Gauss-Newton model overstates the curvature along the step by far, so the step fell short
    of the minimum along its line: in a flat valley of skin markers the residuals' own second derivatives, which the
    model leaves out, are negative. The cost along the line, fitted by the parabola through ``cost``, ``g_dot`` and
    ``trial_cost``, says how far to go.
    """
    curve = 2.0 * (trial_cost - cost - g_dot)
    if not curve > 0.0:
        return trial, trial_cost
    scale = min(-g_dot / curve, LONG_STEP_LIMIT)
    if scale <= 1.0:
        return trial, trial_cost
    d_pose, d_glob, d_local = step
    far = stepped(step_problem, params, scale * d_pose, scale * d_glob, scale * d_local)
    far_cost = terms_at(problem, far, jacobian=False).cost
    return (far, far_cost) if far_cost < trial_cost else (trial, trial_cost)


def levenberg_marquardt(problem: Problem, params: Params, max_iterations: int, deadline: float,
                        ftol: float = 1e-10, xtol: float = 1e-12) -> tuple[Params, int, bool]:
    """Minimise the problem's cost from ``params``; returns (params, iterations, converged).

    Stops when an accepted step lowers the cost by less than ``ftol`` times its value, or moves no
    scaled DOF by more than ``xtol``, or the cost is zero to rounding (converged); or at
    ``max_iterations`` or ``deadline`` (``time.perf_counter()`` seconds; not converged).
    """
    model = problem.model
    terms = terms_at(problem, params, jacobian=True)
    lam, nu = 1e-3, 2.0
    for iteration in range(1, max_iterations + 1):
        step_problem = _at_bounds_held(problem, terms)
        normal = normal_equations(step_problem, terms, exact_loss=True)
        while True:
            step = damped_step(normal, lam)
            if step is None:
                lam, nu = lam * nu, nu * 2.0
                continue
            d_pose, d_shared, predicted, g_dot = step
            if predicted <= 1e-300 or terms.cost <= 1e-30:
                return params, iteration, True
            d_glob, d_local = split_shared(step_problem, d_shared)
            trial = stepped(step_problem, params, d_pose, d_glob, d_local)
            trial_cost = terms_at(problem, trial, jacobian=False).cost
            gain = (terms.cost - trial_cost) / predicted
            if gain > 0.0:
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
                nu = 2.0
                if gain > LONG_STEP_GAIN:
                    trial, trial_cost = _longer_step(problem, step_problem, params, (d_pose, d_glob, d_local),
                                                     terms.cost, g_dot, trial, trial_cost)
                break
            lam, nu = lam * nu, nu * 2.0
            if lam > 1e20:  # no descent left at rounding level
                return params, iteration, True
        decrease = terms.cost - trial_cost
        params = recentred(model, trial)
        terms = terms_at(problem, params, jacobian=True)
        biggest = max(np.abs(d_pose).max(initial=0.0), np.abs(d_shared).max(initial=0.0))
        if decrease <= ftol * terms.cost or biggest <= xtol:
            return params, iteration, True
        if time.perf_counter() > deadline:
            return params, iteration, False
    return params, max_iterations, False


# ----------------------------------------------------------------------------------------------
# L-BFGS-B (the paper's minimiser).

def lbfgsb(problem: Problem, params: Params, max_iterations: int, deadline: float,
           numeric: bool) -> tuple[Params, int, bool]:
    """Minimise with scipy's L-BFGS-B over the free DOFs in scaled units; the analytic gradient unless
    ``numeric``. The objective is divided by its starting value so L-BFGS-B's tolerances, which
    are relative to max(|f|, 1), mean the same for any data."""
    free_pose = problem.pose_free
    free_local = np.broadcast_to(problem.marker_free[:, None], (len(problem.marker_joint), marker_width(problem)))
    if problem.blend_free is not None:
        free_local = free_local.copy()
        free_local[:, 3:] &= problem.blend_free
    k_count = problem.model.global_size if problem.solve_globals else 0
    sizes = (int(free_pose.sum()), k_count, int(free_local.sum()))

    def unpack(y: Array) -> Params:
        d_pose = np.zeros_like(params.pose)
        d_pose[free_pose] = y[:sizes[0]]
        d_glob = np.zeros(problem.model.global_size)
        d_glob[:k_count] = y[sizes[0]:sizes[0] + k_count]
        d_local = np.zeros(free_local.shape)
        d_local[free_local] = y[sizes[0] + k_count:]
        return stepped(problem, params, d_pose, d_glob, d_local)

    scale = max(terms_at(problem, params, jacobian=False).cost, 1e-300)

    def value_and_gradient(y: Array) -> tuple[float, Array]:
        terms = terms_at(problem, unpack(y), jacobian=True)
        g_pose, g_glob, g_local = cost_gradient(problem, terms)
        grad = np.concatenate([g_pose[free_pose], g_glob[:k_count], g_local[free_local]])
        return terms.cost / scale, grad / scale

    def value(y: Array) -> float:
        return terms_at(problem, unpack(y), jacobian=False).cost / scale

    def stop_at_deadline(intermediate_result: scipy.optimize.OptimizeResult) -> None:
        if time.perf_counter() > deadline:
            raise StopIteration

    y0 = np.zeros(sum(sizes))
    options = {"maxiter": max_iterations, "maxfun": 50 * max_iterations, "ftol": 1e-15, "gtol": 1e-12,
               "maxcor": 30}
    if numeric:
        out = scipy.optimize.minimize(value, y0, jac="2-point", method="L-BFGS-B", options=options,
                                      callback=stop_at_deadline)
    else:
        out = scipy.optimize.minimize(value_and_gradient, y0, jac=True, method="L-BFGS-B", options=options,
                                      callback=stop_at_deadline)
    converged = bool(out.success) or "ABNORMAL" in str(out.message)  # line search stuck at rounding level
    return recentred(problem.model, unpack(out.x)), int(out.nit), converged


def minimise(method: str, problem: Problem, params: Params, max_iterations: int, deadline: float,
             ftol: float) -> tuple[Params, int, bool]:
    """``(params, iterations, converged)``: the problem minimised from ``params`` by ``method`` (``"lm"``,
    ``"lbfgsb"`` or ``"lbfgsb-fd"``); ``ftol`` is LM's, L-BFGS-B keeps its own tolerances."""
    if method == "lm":
        return levenberg_marquardt(problem, params, max_iterations, deadline, ftol=ftol)
    return lbfgsb(problem, params, max_iterations, deadline, numeric=method == "lbfgsb-fd")
