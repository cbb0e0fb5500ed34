"""Dual-quaternion blending of a few rigid motions at one point, with its exact derivatives: pure numpy.

:func:`pipeline.core.skinning.dual_quaternion` skins a mesh; this kernel skins single points (skin markers,
:mod:`pipeline.core.kinematics`) and also returns how the blended point moves when any of its rigid motions,
its weights or its rest position move, which a Gauss-Newton solve needs.

Influence ``k`` moves a rest point ``p`` to ``R_k p + u_k``: unit quaternion ``q_k (w, x, y, z)`` and translation
``u_k`` (metres), dual part ``e_k = 1/2 (0, u_k) q_k``. With weights ``w_k`` (Kavan et al. 2007), each ``q_k``
first flipped onto the hemisphere of influence 0's:

    b = sum_k w_k q_k,   e = sum_k w_k e_k,   c = vec[(b (0, p) + 2 e) b*] / (b . b)

which is ``R(b/|b|) p + 2 vec(e b*) / |b|^2``, the normalised dual quaternion's motion of ``p`` (the rotation
``b p b* / |b|^2`` and the translation ``2 e b* / |b|^2``, whose scalar part DQS drops). One influence of weight 1
gives the rigid ``R_0 p + u_0`` exactly.

Perturbations (what the derivatives are with respect to): influence ``k`` turned by a small world-frame rotation
vector ``phi`` (``q_k -> exp(phi / 2) q_k``, ``R_k -> (I + [phi]x) R_k``) and translated by ``delta`` (``u_k -> u_k +
delta``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from pipeline.core.rotations import hamilton_product

Array = NDArray[np.float64]
_CONJUGATE = np.diag([1.0, -1.0, -1.0, -1.0])


def left_matrix(a: Array) -> Array:
    """``(..., 4, 4)`` matrices ``L(a)`` with ``a x = L(a) x`` (Hamilton product) for quaternions ``a (..., 4)``."""
    w, x, y, z = np.moveaxis(a, -1, 0)
    return np.stack([np.stack([w, -x, -y, -z], -1), np.stack([x, w, -z, y], -1),
                     np.stack([y, z, w, -x], -1), np.stack([z, -y, x, w], -1)], -2)


def right_matrix(a: Array) -> Array:
    """``(..., 4, 4)`` matrices ``R(a)`` with ``x a = R(a) x`` (Hamilton product) for quaternions ``a (..., 4)``."""
    w, x, y, z = np.moveaxis(a, -1, 0)
    return np.stack([np.stack([w, -x, -y, -z], -1), np.stack([x, w, z, -y], -1),
                     np.stack([y, -z, w, x], -1), np.stack([z, y, -x, w], -1)], -2)


def _pure(v: Array) -> Array:
    """Vectors ``(..., 3)`` as pure quaternions ``(..., 4)``."""
    return np.concatenate([np.zeros((*v.shape[:-1], 1)), v], axis=-1)


@dataclass(frozen=True)
class PointBlend:
    """A dual-quaternion blend at points, and its derivatives (the module docstring's perturbations).

    ``position (..., 3)`` metres. ``d_rotation (..., K, 3, 3)``: with respect to influence ``k``'s rotation vector
    ``phi``; ``d_translation (..., K, 3, 3)``: to its translation ``delta``; ``d_weight (..., 3, K)``: to each raw
    weight ``w_k`` (the weights are not renormalised: a caller keeping them summing to 1 combines columns);
    ``d_point (..., 3, 3)``: to the rest point ``p``.
    """

    position: Array
    d_rotation: Array
    d_translation: Array
    d_weight: Array
    d_point: Array


def _blend_parts(rotations: Array, translations: Array, weights: Array, points: Array) -> tuple[Array, ...]:
    """The blend's pieces: aligned ``q (..., K, 4)``, pure ``u (..., K, 4)``, ``e_k``, ``w``, ``b``, ``e``, pure
    ``p``, ``b . b (..., 1)``, ``h = b p + 2 e`` and ``g = h b*``."""
    q = np.asarray(rotations, dtype=np.float64)
    sign = np.where(np.sum(q * q[..., :1, :], axis=-1) < 0.0, -1.0, 1.0)
    q = q * sign[..., None]  # onto influence 0's hemisphere: the short way round between them
    pure_u = _pure(np.asarray(translations, dtype=np.float64))
    w = np.asarray(weights, dtype=np.float64)
    e_k = 0.5 * hamilton_product(pure_u, q)
    b = np.einsum("...k,...kq->...q", w, q)
    e = np.einsum("...k,...kq->...q", w, e_k)
    p = _pure(np.asarray(points, dtype=np.float64))
    b, e, p = np.broadcast_arrays(b, e, p)
    n2 = np.sum(b * b, axis=-1)[..., None]
    h = hamilton_product(b, p) + 2.0 * e
    g = hamilton_product(h, b * np.array([1.0, -1.0, -1.0, -1.0]))
    return q, pure_u, e_k, w, b, p, n2, h, g


def blended_points(rotations: Array, translations: Array, weights: Array, points: Array) -> Array:
    """The positions ``(..., 3)`` metres of :func:`blend_points`, without the derivatives."""
    *_, n2, _, g = _blend_parts(rotations, translations, weights, points)
    return g[..., 1:] / n2


def blend_points(rotations: Array, translations: Array, weights: Array, points: Array) -> PointBlend:
    """Dual-quaternion blend of ``K`` rigid motions at each point (the module docstring), with derivatives.

    ``rotations (..., K, 4)`` unit quaternions, ``translations (..., K, 3)`` metres, ``weights (..., K)`` (any real
    weights whose blended quaternion is not zero; skinning uses non-negative ones summing to 1), ``points (..., 3)``
    rest positions, metres; leading dimensions broadcast.
    """
    q, pure_u, e_k, w, b, p, n2, h, g = _blend_parts(rotations, translations, weights, points)
    position = g[..., 1:] / n2
    right_bc = right_matrix(b * np.array([1.0, -1.0, -1.0, -1.0]))
    # dc/db and dc/de, (..., 3, 4): g = h b*, h = b p + 2 e, c = vec(g) / (b . b).
    dg_db = right_bc @ right_matrix(p) + left_matrix(h) @ _CONJUGATE
    dc_db = dg_db[..., 1:, :] / n2[..., None] - 2.0 * position[..., :, None] * b[..., None, :] / n2[..., None]
    dc_de = 2.0 * right_bc[..., 1:, :] / n2[..., None]
    d_point = (right_bc @ left_matrix(b))[..., 1:, 1:] / n2[..., None]

    # Influence k's perturbations: dq_k = 1/2 (0, phi) q_k; de_k = 1/2 (0, delta) q_k + 1/2 (0, u_k) dq_k.
    half_rq = 0.5 * right_matrix(q)[..., :, 1:]  # (..., K, 4, 3)
    wk = w[..., None, None]
    dc_db_k, dc_de_k = dc_db[..., None, :, :], dc_de[..., None, :, :]
    d_translation = wk * (dc_de_k @ half_rq)
    d_rotation = wk * (dc_db_k @ half_rq + dc_de_k @ (0.5 * left_matrix(pure_u)) @ half_rq)
    d_weight = np.swapaxes(dc_db_k @ q[..., None] + dc_de_k @ e_k[..., None], -3, -2)[..., 0]
    return PointBlend(position, d_rotation, d_translation, d_weight, d_point)
