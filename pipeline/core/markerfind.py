"""Finding coloured marker dots on a range scan (paper §2.3), as pure array functions.

The paper applies "a broad Laplacian convolution filter to the color data" so the dots stand
out from the skin, groups neighbouring pixels of similar colour, rejects clusters that are too
large, too small or too near the edge, and takes the 3D centroid. Here the filter runs over the
scan surface itself (samples within a radius, Gaussian weights), so it needs no range grid and
works on any mesh with vertex colours:

1. ``response = colour - gaussian_mean(colour)`` over a radius of three dot radii: skin, which
   varies slowly, cancels; a dot, smaller than the window, keeps most of its contrast.
2. A sample is a dot candidate when its response is strong and its colour is near one of the
   marker colours (and nearer to it than to the local skin colour).
3. Candidates of one colour that share a mesh edge form a group; a group is kept if its sample
   count fits a dot of the given radius at the scan's sampling density. A group touching a mesh
   boundary (a dot cut by a hole or by the edge of a view) is kept only if it still has most of
   its samples, with half the confidence.
4. The centre of each dot is fitted, not averaged: a disc of the known radius in the local
   tangent plane that contains the dot's samples and excludes the skin samples around it
   (:func:`fit_disc_centre`). With a few samples per dot the plain centroid is off by a good
   fraction of the sampling pitch; the fit uses the skin samples as well. A cut dot's centre
   may move less from its centroid: on the side of the hole nothing bounds the fit.
5. Groups of one colour closer than a dot radius (the same dot seen by two scanner heads) merge,
   weighted by samples and confidence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

LAPLACIAN_RADII = 3.0
"""Filter radius in dot radii."""
MIN_RESPONSE = 35.0
"""Minimum |response| (RGB 0-255 units) for a candidate sample."""
MAX_COLOUR_DISTANCE = 70.0
"""Largest RGB distance from a sample to its marker colour."""
SIZE_RANGE = (0.3, 2.5)
"""Accepted group size as a multiple of the expected samples per dot."""
BOUNDARY_MIN_SIZE = 0.5
"""A group touching a boundary needs at least this multiple of the expected samples."""


@dataclass(frozen=True)
class Dots:
    """Dots found on one scan; arrays share their first axis (D).

    ``positions (D, 3)`` centroids in the scan's units; ``colour (D,) int`` index into the
    palette; ``rgb (D, 3)`` mean colour 0-255; ``samples (D,) int``; ``confidence (D,)`` in 0-1.
    """

    positions: NDArray[np.float64]
    colour: NDArray[np.int64]
    rgb: NDArray[np.float64]
    samples: NDArray[np.int64]
    confidence: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.positions)


def laplacian_response(points: NDArray[np.float64], colours: NDArray[np.uint8], radius: float
                       ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The broad surface Laplacian of the colour signal.

    ``points (N, 3)``, ``colours (N, 3)`` 0-255, ``radius`` in the units of ``points``.
    Returns ``(response (N, 3), local_mean (N, 3))``: colour minus its Gaussian-weighted mean
    (sigma = radius / 2) over the samples within ``radius``, and that mean.
    """
    tree = cKDTree(points)
    pairs = tree.sparse_distance_matrix(tree, radius, output_type="coo_matrix")
    sigma = radius / 2.0
    w = np.exp(-0.5 * (pairs.data / sigma) ** 2)
    weights = sp.coo_matrix((w, (pairs.row, pairs.col)), shape=pairs.shape).tocsr()
    weights = weights + sp.identity(len(points), format="csr")  # each sample weighs itself too (d = 0)
    c = colours.astype(np.float64)
    mean = (weights @ c) / np.asarray(weights.sum(axis=1))
    return c - mean, mean


def sample_spacing_area(points: NDArray[np.float64], faces: NDArray[np.int64]) -> float:
    """Surface area per sample (median over triangles, x 2 since a grid has two triangles per sample)."""
    corners = points[faces]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    return 2.0 * float(np.median(area))


def boundary_vertices(faces: NDArray[np.int64], n_points: int) -> NDArray[np.bool_]:
    """``(N,) bool``: vertices on an edge used by only one triangle."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    out = np.zeros(n_points, dtype=bool)
    out[unique[counts == 1].ravel()] = True
    return out


def classify_samples(colours: NDArray[np.uint8], response: NDArray[np.float64], local_mean: NDArray[np.float64],
                     palette: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Per sample, the palette index of its marker colour or -1, and the colour distance.

    A sample is a candidate when ``|response| >= MIN_RESPONSE``, its colour is within
    ``MAX_COLOUR_DISTANCE`` of a palette colour, and nearer to that colour than to the local mean.
    """
    c = colours.astype(np.float64)
    distance = np.linalg.norm(c[:, None, :] - palette[None, :, :], axis=2)  # (N, K)
    best = np.argmin(distance, axis=1)
    best_distance = distance[np.arange(len(c)), best]
    to_skin = np.linalg.norm(c - local_mean, axis=1)
    ok = (np.linalg.norm(response, axis=1) >= MIN_RESPONSE) & (best_distance <= MAX_COLOUR_DISTANCE) \
        & (best_distance < to_skin)
    return np.where(ok, best, -1), best_distance


def fit_disc_centre(inside: NDArray[np.float64], outside: NDArray[np.float64], radius: float,
                    window: float = 0.6, steps: int = 41) -> NDArray[np.float64]:
    """The centre of a disc of ``radius`` that best holds ``inside (n, 3)`` and excludes ``outside (m, 3)``.

    The samples are projected on their best-fit plane. Among centres on a fine grid within
    ``window`` radii of the inside centroid, the one with the largest margin wins: the margin is the
    smallest of ``radius - |p - c|`` over inside samples and ``|p - c| - radius`` over outside
    samples (the middle of the region the samples leave possible; a Chebyshev centre). Ties go
    to the centre nearest the centroid. Returned on the plane, in 3D.
    """
    centroid = inside.mean(axis=0)
    _, _, axes = np.linalg.svd(np.vstack([inside, outside]) - centroid, full_matrices=False)
    basis = axes[:2]  # (2, 3) tangent directions
    p_in, p_out = (inside - centroid) @ basis.T, (outside - centroid) @ basis.T
    offsets = np.linspace(-window * radius, window * radius, steps)
    grid = np.stack(np.meshgrid(offsets, offsets), axis=-1).reshape(-1, 2)  # (K, 2)
    d_in = np.linalg.norm(p_in[None, :, :] - grid[:, None, :], axis=2)
    margin = np.min(radius - d_in, axis=1)
    if len(p_out):
        d_out = np.linalg.norm(p_out[None, :, :] - grid[:, None, :], axis=2)
        margin = np.minimum(margin, np.min(d_out - radius, axis=1))
    feasible = margin >= 0
    if feasible.sum() >= 3:  # the posterior mean of a centre uniform over the region the samples allow
        return centroid + grid[feasible].mean(axis=0) @ basis
    score = margin - 1e-3 * np.linalg.norm(grid, axis=1)
    return centroid + grid[int(np.argmax(score))] @ basis


def find_dots(points: NDArray[np.float64], faces: NDArray[np.int64], colours: NDArray[np.uint8],
              palette: NDArray[np.float64], dot_radius: float) -> Dots:
    """Marker dots on a scan: ``points (N, 3)``, ``faces (F, 3)``, ``colours (N, 3) uint8``,
    ``palette (K, 3)`` the marker colours (0-255), ``dot_radius`` in the units of ``points``."""
    palette = np.asarray(palette, dtype=np.float64)
    response, local_mean = laplacian_response(points, colours, LAPLACIAN_RADII * dot_radius)
    label, colour_distance = classify_samples(colours, response, local_mean, palette)

    # Groups: candidates of one colour joined by mesh edges.
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    same = (label[edges[:, 0]] >= 0) & (label[edges[:, 0]] == label[edges[:, 1]])
    e = edges[same]
    graph = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(points), len(points)))
    _, component = connected_components(graph, directed=False)
    candidate = np.flatnonzero(label >= 0)
    groups = component[candidate]
    order = np.argsort(groups, kind="stable")
    candidate, groups = candidate[order], groups[order]
    starts = np.flatnonzero(np.r_[True, groups[1:] != groups[:-1]])

    expected = np.pi * dot_radius**2 / sample_spacing_area(points, faces)
    on_boundary = boundary_vertices(faces, len(points))
    adjacency = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=graph.shape).tocsr()
    adjacency = adjacency + adjacency.T
    found_pos, found_colour, found_rgb, found_n, found_score, found_cut = [], [], [], [], [], []
    for start, stop in zip(starts, np.r_[starts[1:], len(candidate)], strict=True):
        members = candidate[start:stop]
        n = len(members)
        cut = bool(on_boundary[members].any())
        low = (BOUNDARY_MIN_SIZE if cut else SIZE_RANGE[0]) * expected
        if not low <= n <= SIZE_RANGE[1] * expected:
            continue
        # The skin around the dot, in the same view: two rings of mesh neighbours.
        ring = np.zeros(len(points))
        ring[members] = 1.0
        for _ in range(2):
            ring = ring + adjacency @ ring
        around = np.setdiff1d(np.flatnonzero(ring), members)
        around = around[label[around] != label[members[0]]]
        # A cut dot leaves the centre free on the side of the hole: let it move less.
        window = 0.25 if cut else 0.6
        found_pos.append(fit_disc_centre(points[members], points[around], dot_radius, window) if len(around)
                         else points[members].mean(axis=0))
        found_colour.append(label[members[0]])
        found_rgb.append(colours[members].astype(np.float64).mean(axis=0))
        found_n.append(n)
        size_score = min(1.0, n / expected)
        colour_score = 1.0 - float(np.mean(colour_distance[members])) / MAX_COLOUR_DISTANCE
        found_score.append(size_score * colour_score * (0.5 if cut else 1.0))
        found_cut.append(cut)
    if not found_pos:
        return Dots(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0))
    return _merge_views(np.array(found_pos), np.array(found_colour, np.int64), np.array(found_rgb),
                        np.array(found_n, np.int64), np.array(found_score), np.array(found_cut), dot_radius)


def _merge_views(positions, colour, rgb, samples, score, cut, dot_radius: float) -> Dots:
    """Merge groups of one colour closer than ``dot_radius``: one dot seen by several heads.

    Within a merged dot, views that cut it are ignored when another view saw it whole.
    """
    pairs = cKDTree(positions).query_pairs(dot_radius, output_type="ndarray")
    pairs = pairs[colour[pairs[:, 0]] == colour[pairs[:, 1]]] if len(pairs) else pairs
    graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])) if len(pairs) else
                          (np.zeros(0), (np.zeros(0, int), np.zeros(0, int))), shape=(len(positions),) * 2)
    n, component = connected_components(graph, directed=False)
    has_whole = np.bincount(component, weights=~cut, minlength=n) > 0
    w = samples.astype(np.float64) * np.where(cut & has_whole[component], 0.0, 1.0)
    total = np.bincount(component, weights=w, minlength=n)

    def weighted(values: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.stack([np.bincount(component, weights=w * values[:, k], minlength=n) for k in range(3)], 1) \
            / total[:, None]

    first = np.full(n, -1)
    first[component[::-1]] = np.arange(len(component))[::-1]
    confidence = np.minimum(1.0, np.bincount(component, weights=w * score, minlength=n) / total)
    return Dots(weighted(positions), colour[first], weighted(rgb),
                np.bincount(component, weights=w, minlength=n).astype(np.int64), confidence)
