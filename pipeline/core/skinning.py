"""Skinning kernels: linear blend (LBS) and dual-quaternion (DQS) skinning, pure and sparse.

Both take the rest points, a sparse ``(V, B)`` weight matrix (CSR; each row a vertex, each
column a bone) and per-bone rigid transforms that map *rest* positions to *posed* positions
(world frame, metres). Bone ``b`` moves a rest point ``p`` to ``R_b p + t_b``.

- :func:`linear_blend`: ``p' = (sum_b w_b T_b) p``, the skinning the paper's §4 subtracts out.
- :func:`dual_quaternion`: Kavan, Collins, Zara, O'Sullivan 2007, "Skinning with dual
  quaternions": the bones' unit dual quaternions are blended linearly after aligning each to
  the vertex's dominant bone's hemisphere, normalised, and applied as one rigid motion, so a
  twisted limb keeps its volume instead of collapsing ("candy wrapper").

The blends are one sparse-times-dense product each: 13k vertices and 163 bones take a few ms.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from pipeline.core.rotations import cross3, hamilton_product

Array = NDArray[np.float64]


def _check(points: ArrayLike, weights: sp.sparray | sp.spmatrix, n_bones: int) -> tuple[Array, sp.csr_array]:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: expected shape (V, 3), got {p.shape}")
    if not sp.issparse(weights):
        raise ValueError(f"weights: expected a scipy.sparse (V, B) matrix, got {type(weights).__name__}")
    w = sp.csr_array(weights)
    if w.shape != (p.shape[0], n_bones):
        raise ValueError(f"weights: expected shape ({p.shape[0]}, {n_bones}), got {w.shape}")
    if not w.has_canonical_format:  # duplicates summed and indices sorted, on a copy
        w = w.copy()
        w.sum_duplicates()
    return p, w


def linear_blend(points: ArrayLike, weights: sp.sparray | sp.spmatrix, transforms: ArrayLike) -> Array:
    """Linear blend skinning.

    Parameters
    ----------
    points : (V, 3) float64, metres; rest positions.
    weights : scipy.sparse (V, B); used as given (rows are expected to sum to 1).
    transforms : (B, 4, 4) float64; rigid (or affine) rest -> posed transform of each bone.

    Returns
    -------
    (V, 3) float64, metres; ``sum_b w_vb (T_b p_v)``.
    """
    t = np.asarray(transforms, dtype=np.float64)
    if t.ndim != 3 or t.shape[1:] != (4, 4):
        raise ValueError(f"transforms: expected shape (B, 4, 4), got {t.shape}")
    p, w = _check(points, weights, t.shape[0])
    blended = (w @ t[:, :3, :].reshape(t.shape[0], 12)).reshape(-1, 3, 4)
    return np.einsum("vij,vj->vi", blended[:, :, :3], p) + blended[:, :, 3]


def dual_quaternion(points: ArrayLike, weights: sp.sparray | sp.spmatrix, rotations: ArrayLike,
                    translations: ArrayLike) -> Array:
    """Dual-quaternion skinning (Kavan et al. 2007) with per-vertex hemisphere alignment.

    Parameters
    ----------
    points : (V, 3) float64, metres; rest positions.
    weights : scipy.sparse (V, B); every row needs at least one positive weight.
    rotations : (B, 4) float64; unit quaternions ``(w, x, y, z)``, either sign.
    translations : (B, 3) float64, metres; bone ``b`` maps ``p`` to ``R_b p + t_b``.

    Returns
    -------
    (V, 3) float64, metres.

    Each bone's dual quaternion ``q + eps (1/2) t q`` is flipped, per vertex, to the hemisphere of
    the vertex's largest-weight bone (``<q_b, q_pivot> >= 0``) before blending, so antipodal
    representations of nearby rotations do not cancel. With a single bone per vertex the result
    equals that bone's rigid transform (and LBS) to rounding.
    """
    q = np.asarray(rotations, dtype=np.float64)
    tr = np.asarray(translations, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"rotations: expected shape (B, 4), got {q.shape}")
    if tr.shape != (q.shape[0], 3):
        raise ValueError(f"translations: expected shape ({q.shape[0]}, 3), got {tr.shape}")
    p, w = _check(points, weights, q.shape[0])
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    dual = 0.5 * hamilton_product(np.concatenate([np.zeros((len(tr), 1)), tr], axis=1), q)
    dq = np.concatenate([q, dual], axis=1)  # (B, 8)

    # 1. Pivot = each vertex's largest-weight bone (the first one on ties), from the rows padded
    # to the largest influence count.
    counts = np.diff(w.indptr)
    if np.any(counts == 0):
        raise ValueError(f"weights: vertex {int(np.flatnonzero(counts == 0)[0])} has no bone")
    rows = np.repeat(np.arange(w.shape[0]), counts)
    slot = np.arange(len(w.data)) - w.indptr[rows]
    padded = np.full((w.shape[0], int(counts.max())), -np.inf)
    padded[rows, slot] = w.data
    pivot = w.indices[w.indptr[:-1] + np.argmax(padded, axis=1)]
    # 2. Hemisphere alignment: flip each influence whose rotation is on the far side of the pivot's.
    gram = (q @ q.T).ravel()
    signs = np.where(gram[w.indices * len(q) + pivot[rows]] < 0.0, -1.0, 1.0)
    aligned = sp.csr_array((w.data * signs, w.indices, w.indptr), shape=w.shape)
    # 3. Blend and normalise by the real part's norm.
    b = aligned @ dq
    norm = np.sqrt(np.einsum("ij,ij->i", b[:, :4], b[:, :4]))
    if np.any(norm == 0.0):
        raise ValueError("weights: a vertex's blended dual quaternion vanished (non-positive weights?)")
    b /= norm[:, None]
    # 4. Apply: rotation by the real part, translation 2 (dual real*).vec. Writing the translation
    # this way (not 2 dual q* after re-orthogonalising) is Kavan's closed form for a blended dq.
    w0, v0 = b[:, :1], b[:, 1:4]
    we, ve = b[:, 4:5], b[:, 5:]
    t = 2.0 * (w0 * ve - we * v0 + cross3(v0, ve))
    c = 2.0 * cross3(v0, p)
    return p + w0 * c + cross3(v0, c) + t
