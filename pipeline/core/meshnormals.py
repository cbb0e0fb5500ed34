"""Vertex normals of polygon meshes (pure numpy)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def vertex_normals(points: ArrayLike, faces: ArrayLike) -> NDArray[np.float64]:
    """Area-weighted unit vertex normals ``(V, 3)`` of a mesh of triangles ``(F, 3)`` or quads ``(F, 4)``.

    A quad's area vector is half the cross product of its diagonals, which (unlike any fixed triangulation) is
    mirror-consistent: the mirror image of a quad gets the mirrored normal. Outward for faces listed
    counter-clockwise seen from outside. A vertex that no face uses gets a zero normal, never NaN.
    """
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: expected shape (V, 3), got {p.shape}")
    if f.ndim != 2 or f.shape[1] not in (3, 4):
        raise ValueError(f"faces: expected shape (F, 3) or (F, 4), got {f.shape}")
    corners = p[f]
    if f.shape[1] == 4:
        face_n = np.cross(corners[:, 2] - corners[:, 0], corners[:, 3] - corners[:, 1])
    else:
        face_n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    idx = f.ravel()
    weights = np.repeat(face_n, f.shape[1], axis=0)
    normals = np.stack([np.bincount(idx, weights[:, k], minlength=len(p)) for k in range(3)], axis=1)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
