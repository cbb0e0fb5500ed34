"""Scan-mesh defects mended by dropping faces, and counted (docs/design.md, "Ingest: defects mended").

Pure numpy: points and faces in, the faces kept and a count per defect out. Vertices are never removed,
welded or reordered (vertex identity is the contract of pipeline/formats/meshes.py): a defect costs faces
only, and a vertex no kept face uses stays in the point array, unreferenced.

Defects, in the order they are mended (each face is counted under the first that applies):

- ``nonFiniteFaces``: faces with a NaN or infinite corner (``nonFiniteVertices`` counts those vertices);
- ``zeroAreaFaces``: collinear or coincident corners, within the coordinates' precision;
- ``duplicateFaces``: the same three vertices as an earlier face, in any order or orientation;
- ``smallPieceFaces``: faces of pieces other than the body, when :func:`repair_faces` is asked to keep only the
  largest piece and the others are small (a turntable, a stool, a stray fragment) and, when asked, far from it;
  a piece is faces connected through shared vertices or lying within :data:`PIECE_REACH_EDGES` median edges of
  each other;

and, counted but not mended: ``nonManifoldEdges`` (edges of more than two kept faces) and
``unreferencedVertices`` (finite vertices no kept face uses, stray points included).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

ZERO_HEIGHT = 1e-6
"""A face lower than this times the largest coordinate has zero area (float32 resolves about 6e-8)."""
SMALL_PIECE_FRACTION = 0.1
"""Pieces other than the largest are dropped only when together they hold less than this fraction of the faces."""
PIECE_REACH_EDGES = 3.0
"""Faces within this many median edge lengths of each other are one piece (unwelded views, holes' rims)."""

COUNTS = ("nonFiniteVertices", "nonFiniteFaces", "zeroAreaFaces", "duplicateFaces", "smallPieceFaces",
          "smallPieces", "nonManifoldEdges", "unreferencedVertices")
"""The keys of :attr:`MeshRepair.counts`, in this order."""


@dataclass(frozen=True)
class MeshRepair:
    """``kept (F,) bool`` the input faces kept; ``faces (K, 3) int64`` those faces, in file order;
    ``counts`` one integer per key of :data:`COUNTS`."""

    kept: NDArray[np.bool_]
    faces: NDArray[np.int64]
    counts: dict[str, int]

    @property
    def dropped_faces(self) -> int:
        return int(len(self.kept) - self.kept.sum())


def zero_area(points: NDArray[np.float64], faces: NDArray[np.int64]) -> NDArray[np.bool_]:
    """``(F,) bool``: faces whose height (twice the area over the longest edge) is under :data:`ZERO_HEIGHT` times
    the largest finite coordinate: collinear or coincident corners, whose normal is noise."""
    finite = points[np.isfinite(points).all(axis=1)]
    scale = max(float(np.abs(finite).max()), 1e-30) if len(finite) else 1e-30
    corners = points[faces]
    with np.errstate(invalid="ignore"):
        area2 = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
        longest = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(axis=1)
        return ~(area2 > ZERO_HEIGHT * scale * longest)


def face_pieces(faces: NDArray[np.int64], n_points: int, points: NDArray[np.float64] | None = None,
                reach: float = 0.0) -> NDArray[np.int64]:
    """``(F,)`` the connected piece of each face, numbered from 0: faces sharing a vertex are connected, and with
    ``points`` and ``reach > 0`` also faces with vertices within ``reach`` of each other (a scan's views are not
    welded, and a hole's rim is near the other side: pieces of one body lie within a few samples of each other)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if len(faces) == 0:
        return np.zeros(0, np.int64)
    rows = np.repeat(np.arange(len(faces)), 3) + n_points
    cols = faces.ravel()
    if points is not None and reach > 0:
        used = np.unique(faces)
        pairs = cKDTree(points[used]).query_pairs(reach, output_type="ndarray")
        rows, cols = np.r_[rows, used[pairs[:, 0]]], np.r_[cols, used[pairs[:, 1]]]
    # vertices and faces as one graph of N + F nodes: a face's piece is its node's component
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(faces) + n_points, len(faces) + n_points))
    _, label = connected_components(graph, directed=False)
    _, piece = np.unique(label[n_points:], return_inverse=True)
    return piece.astype(np.int64)


def repair_faces(points: NDArray[np.float64], faces: NDArray[np.int64], keep_largest_piece: bool = False,
                 must_keep: NDArray[np.int64] | None = None, far: float = 0.0) -> MeshRepair:
    """The faces of a scan worth keeping, and what was wrong with the others.

    ``points (N, 3)`` in any units (NaN allowed), ``faces (F, 3)`` indices into ``points`` (checked in range by
    the caller). ``keep_largest_piece`` also drops the pieces other than the largest (by faces) when together
    they hold under :data:`SMALL_PIECE_FRACTION` of the faces; a piece holding a vertex of ``must_keep`` (say, a
    marker dot's samples) is never dropped, nor one with a vertex within ``far`` (the points' units) of the
    largest piece's vertices (a fragment of the body beside a hole, not a stool).
    """
    points = np.asarray(points, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    counts = dict.fromkeys(COUNTS, 0)
    bad_vertex = ~np.isfinite(points).all(axis=1)
    counts["nonFiniteVertices"] = int(bad_vertex.sum())
    kept = np.ones(len(faces), dtype=bool)

    non_finite = bad_vertex[faces].any(axis=1) if len(faces) else np.zeros(0, bool)
    counts["nonFiniteFaces"] = int(non_finite.sum())
    kept &= ~non_finite

    degenerate = kept & zero_area(points, faces)
    counts["zeroAreaFaces"] = int(degenerate.sum())
    kept &= ~degenerate

    candidates = np.flatnonzero(kept)
    if len(candidates):
        _, first = np.unique(np.sort(faces[candidates], axis=1), axis=0, return_index=True)
        duplicate = np.ones(len(candidates), dtype=bool)
        duplicate[first] = False
        counts["duplicateFaces"] = int(duplicate.sum())
        kept[candidates[duplicate]] = False

    if keep_largest_piece and kept.any():
        candidates = np.flatnonzero(kept)
        kept_faces = faces[candidates]
        edges = points[kept_faces] - points[np.roll(kept_faces, 1, axis=1)]
        reach = PIECE_REACH_EDGES * float(np.median(np.linalg.norm(edges, axis=2)))
        piece = face_pieces(kept_faces, len(points), points, reach)
        sizes = np.bincount(piece)
        largest = int(np.argmax(sizes))
        if len(sizes) > 1 and len(candidates) - sizes[largest] < SMALL_PIECE_FRACTION * len(candidates):
            keep_piece = np.zeros(len(sizes), dtype=bool)
            keep_piece[largest] = True
            if far > 0:
                from scipy.spatial import cKDTree

                body = np.unique(kept_faces[piece == largest])
                others = np.unique(kept_faces[piece != largest])
                gap, _ = cKDTree(points[body]).query(points[others], distance_upper_bound=far)
                near = np.zeros(len(points), dtype=bool)
                near[others[gap <= far]] = True
                keep_piece[np.unique(piece[near[kept_faces].any(axis=1)])] = True
            if must_keep is not None and len(must_keep):
                on = np.zeros(len(points), dtype=bool)
                on[np.asarray(must_keep, dtype=np.int64)] = True
                keep_piece[np.unique(piece[on[faces[candidates]].any(axis=1)])] = True
            drop = ~keep_piece[piece]
            counts["smallPieceFaces"] = int(drop.sum())
            counts["smallPieces"] = int((~keep_piece).sum())
            kept[candidates[drop]] = False

    out = faces[kept]
    if len(out):
        edges = np.sort(np.concatenate([out[:, [0, 1]], out[:, [1, 2]], out[:, [2, 0]]]), axis=1)
        _, uses = np.unique(edges, axis=0, return_counts=True)
        counts["nonManifoldEdges"] = int((uses > 2).sum())
    used = np.zeros(len(points), dtype=bool)
    used[out.ravel()] = True
    counts["unreferencedVertices"] = int((~used & ~bad_vertex).sum())
    return MeshRepair(kept, np.ascontiguousarray(out), counts)


def stand_ins(points: NDArray[np.float64]) -> NDArray[np.int64]:
    """``(N,)`` for each vertex, the vertex whose position (and colour) it takes in the scan layer: itself when
    finite, else the nearest finite vertex in file order (the earlier one on a tie), so a NaN vertex keeps its
    index but is a copy of a neighbouring sample in the range grid, not a made-up point. All NaN: itself."""
    finite = np.isfinite(np.asarray(points, dtype=np.float64)).all(axis=1)
    index = np.arange(len(points))
    if finite.all() or not finite.any():
        return index
    good = np.flatnonzero(finite)
    after = np.clip(np.searchsorted(good, index), 0, len(good) - 1)
    before = np.clip(after - 1, 0, len(good) - 1)
    pick = np.where(np.abs(good[before] - index) <= np.abs(good[after] - index), good[before], good[after])
    return np.where(finite, index, pick).astype(np.int64)


_DROPPED = (("zeroAreaFaces", "zero-area"), ("duplicateFaces", "duplicate"), ("nonFiniteFaces", "NaN-vertex"),
            ("smallPieceFaces", "small-piece"))


def dropped_faces(counts: dict[str, int]) -> str:
    """``22 zero-area and 3 duplicate faces`` (the faces dropped, by defect); "" when none were."""
    parts = [f"{counts.get(key, 0)} {word}" for key, word in _DROPPED if counts.get(key, 0)]
    if not parts:
        return ""
    return (parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]) + " faces"


def repair_summary(repairs: list[dict[str, int]]) -> str:
    """One line for a stage report, e.g. ``dropped 22 zero-area and 3 duplicate faces in 2 scans``, or ``dropped 192
    small-piece faces in 1 scan (1 piece apart from the body: a turntable, a stool)``; "" when nothing was
    dropped."""
    totals = {key: sum(r.get(key, 0) for r in repairs) for key, _ in _DROPPED}
    if not (listed := dropped_faces(totals)):
        return ""
    scans = sum(1 for r in repairs if dropped_faces(r))
    pieces = sum(r.get("smallPieces", 0) for r in repairs)
    apart = f" ({pieces} piece{'s' if pieces != 1 else ''} apart from the body: a turntable, a stool)" if pieces else ""
    return f"dropped {listed} in {scans} scan{'s' if scans != 1 else ''}{apart}"
