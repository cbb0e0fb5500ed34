"""Labelling marker dots automatically, which the paper did by hand (§2.3).

Given the labelled marker positions of the reference scan and the dots found on another scan,
find which dot is which marker. Each marker rides on a body segment (its skeleton joint), and a
segment moves nearly rigidly, so the labeller fits one rigid motion per segment, parents first:

1. Hypotheses: the parent segment's motion (or no motion at the root), and every rigid motion
   that maps three of the segment's markers onto three dots of the same colours whose mutual
   distances agree (RANSAC over colour-compatible triplets, exhaustive while small).
2. Each hypothesis is scored by how many of the segment's markers land within ``gate`` of an
   unclaimed dot of their colour; a child segment must stay attached to its parent (its marker
   nearest the joint may not move more than ``attach`` from where the parent's motion carries it).
3. The best motion is refined: optimal colour-compatible assignment
   (``scipy.optimize.linear_sum_assignment``), Kabsch refit, repeated.
4. Every label gets a confidence from its residual and from how close the nearest alternative is
   (another marker of the same colour, or another dot); an ambiguous one is *doubtful*, never
   silently trusted. Segments whose motion fewer than four markers support give doubtful labels
   only (three markers fit any rigid motion exactly, so they verify nothing), unless the three
   keep the segment attached where its trusted parent carries it.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

GATE = 0.025
"""Largest distance (metres) between a predicted marker and the dot it is labelled with."""
ATTACH = 0.12
"""Largest move (metres) of a child segment's proximal markers relative to the parent's motion."""
DOUBT_RATIO = 0.5
"""A label is doubtful when its residual exceeds this share of the distance to the nearest alternative,
or when that alternative (a same-coloured marker or dot) is within the gate."""
MAX_TRIPLETS = 120
MIN_SUPPORT = 4
"""Markers a segment's motion must explain before its labels are trusted: three always fit a
rigid motion exactly (any three dots with the right colours and distances do), so only a fourth
verifies it, or (for three) the segment staying close to where its trusted parent carries it
(within :data:`ATTACH_TRUSTED`)."""
ATTACH_TRUSTED = 0.04
"""A three-marker fit is trusted when its marker nearest the joint moves at most this (metres)
relative to the parent's motion."""


@dataclass(frozen=True)
class Labelling:
    """Per dot: ``marker (D,) int`` index of its marker or -1, ``confidence (D,)`` 0-1,
    ``doubtful (D,) bool``; and per segment the fitted rigid motion ``rotations (G, 3, 3)``,
    ``translations (G, 3)`` and ``inliers (G,)`` (markers that support it)."""

    marker: NDArray[np.int64]
    confidence: NDArray[np.float64]
    doubtful: NDArray[np.bool_]
    rotations: NDArray[np.float64]
    translations: NDArray[np.float64]
    inliers: NDArray[np.int64]


def kabsch(source: NDArray[np.float64], target: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """Rigid motion ``(R (..., 3, 3), t (..., 3))`` minimising ``|R source + t - target|^2``; inputs ``(..., n, 3)``."""
    cs, ct = source.mean(axis=-2), target.mean(axis=-2)
    h = np.swapaxes(source - cs[..., None, :], -1, -2) @ (target - ct[..., None, :])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
    fix = np.ones((*h.shape[:-2], 3))
    fix[..., 2] = d
    r = np.swapaxes(vt, -1, -2) @ (fix[..., :, None] * np.swapaxes(u, -1, -2))
    return r, ct - np.einsum("...ij,...j->...i", r, cs)


def _hypotheses(ref: NDArray, colours: NDArray, dots: NDArray, dot_colours: NDArray, tolerance: float,
                rng: np.random.Generator) -> tuple[NDArray, NDArray]:
    """Rigid motions from colour- and distance-consistent triplets: ``(R (H,3,3), t (H,3))``."""
    n = len(ref)
    triplets = [t for t in itertools.combinations(range(n), 3)
                if np.linalg.norm(np.cross(ref[t[1]] - ref[t[0]], ref[t[2]] - ref[t[0]])) > 2e-4]
    if len(triplets) > MAX_TRIPLETS:
        triplets = [triplets[i] for i in rng.choice(len(triplets), MAX_TRIPLETS, replace=False)]
    src, dst = [], []
    for a, b, c in triplets:
        da, db, dc = (np.flatnonzero(dot_colours == colours[k]) for k in (a, b, c))
        if not (len(da) and len(db) and len(dc)):
            continue
        ab = np.abs(np.linalg.norm(dots[da][:, None] - dots[db][None], axis=2) - np.linalg.norm(ref[a] - ref[b]))
        ia, ib = np.nonzero(ab < tolerance)
        if not len(ia):
            continue
        ac = np.abs(np.linalg.norm(dots[da[ia]][:, None] - dots[dc][None], axis=2) - np.linalg.norm(ref[a] - ref[c]))
        bc = np.abs(np.linalg.norm(dots[db[ib]][:, None] - dots[dc][None], axis=2) - np.linalg.norm(ref[b] - ref[c]))
        pair, ic = np.nonzero((ac < tolerance) & (bc < tolerance))
        for p, q in zip(pair, ic, strict=True):
            trio = (da[ia[p]], db[ib[p]], dc[q])
            if len(set(trio)) == 3:
                src.append(ref[[a, b, c]])
                dst.append(dots[list(trio)])
    if not src:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    return kabsch(np.array(src), np.array(dst))


def _assign(predicted: NDArray, colours: NDArray, dots: NDArray, dot_colours: NDArray, free: NDArray,
            gate: float) -> tuple[NDArray, NDArray]:
    """Optimal colour-compatible assignment of predicted markers to free dots within ``gate``.

    Returns ``(marker rows (k,), dot indices (k,))``.
    """
    cost = np.linalg.norm(predicted[:, None, :] - dots[None, :, :], axis=2)
    allowed = (colours[:, None] == dot_colours[None, :]) & free[None, :] & (cost <= gate)
    big = 1e6
    rows, cols = linear_sum_assignment(np.where(allowed, cost, big))
    keep = allowed[rows, cols]
    return rows[keep], cols[keep]


def label_dots(reference: NDArray[np.float64], marker_colour: NDArray[np.int64], marker_segment: NDArray[np.int64],
               segment_parent: NDArray[np.int64], painted: NDArray[np.bool_], dots: NDArray[np.float64],
               dot_colour: NDArray[np.int64], rng: np.random.Generator, gate: float = GATE,
               attach: float = ATTACH) -> Labelling:
    """Label the dots of one scan.

    ``reference (M, 3)`` marker positions in the reference scan (NaN where unseen), metres;
    ``marker_colour (M,)`` palette index; ``marker_segment (M,)`` index of the segment (joint)
    each marker rides on; ``segment_parent (G,)`` the nearest ancestor segment that carries
    markers, or -1; segments are ordered parents first. ``painted (M,)`` the markers this scan
    carries. ``dots (D, 3)``, ``dot_colour (D,)`` what the finder found.
    """
    n_seg = len(segment_parent)
    rotations = np.tile(np.eye(3), (n_seg, 1, 1))
    translations = np.zeros((n_seg, 3))
    inliers = np.zeros(n_seg, dtype=np.int64)
    fitted = np.zeros(n_seg, dtype=bool)
    trusted = np.zeros(n_seg, dtype=bool)
    assigned = np.full(len(dots), -1, dtype=np.int64)
    weak = np.zeros(len(dots), dtype=bool)
    usable = painted & np.isfinite(reference).all(axis=1)

    for g in range(n_seg):
        members = np.flatnonzero(usable & (marker_segment == g))
        if not len(members):
            continue
        parent = segment_parent[g]
        base_r, base_t = (rotations[parent], translations[parent]) if parent >= 0 else (np.eye(3), np.zeros(3))
        ref = reference[members]
        free = assigned < 0
        candidates_r, candidates_t = _hypotheses(ref, marker_colour[members], dots[free], dot_colour[free],
                                                 0.5 * gate, rng)
        all_r = np.concatenate([base_r[None], candidates_r])
        all_t = np.concatenate([base_t[None], candidates_t])
        predicted = np.einsum("hij,mj->hmi", all_r, ref) + all_t[:, None, :]  # (H, m, 3)
        free_dots, free_colours = dots[free], dot_colour[free]
        distance = np.linalg.norm(predicted[:, :, None, :] - free_dots[None, None], axis=3)
        distance = np.where(marker_colour[members][None, :, None] == free_colours[None, None, :], distance, np.inf)
        nearest = distance.min(axis=2) if free_dots.size else np.full(predicted.shape[:2], np.inf)
        support = (nearest <= gate).sum(axis=1).astype(np.float64)
        residual = np.where(nearest <= gate, nearest, gate).sum(axis=1) / gate
        score = support - 0.01 * residual
        if parent >= 0:
            # Attached to the parent: rotating about a joint, the marker nearest the joint moves least
            # relative to where the parent's motion carries it.
            carried = ref @ base_r.T + base_t
            moved = np.linalg.norm(predicted - carried[None], axis=2).min(axis=1)
            score = np.where(moved <= attach, score - 0.5 * moved / attach, -np.inf)
        best = int(np.argmax(score))
        r, t = all_r[best], all_t[best]

        rows, cols = np.zeros(0, np.int64), np.zeros(0, np.int64)
        for _ in range(4):  # refine: assign, refit
            predicted_m = ref @ r.T + t
            rows, cols = _assign(predicted_m, marker_colour[members], dots, dot_colour, assigned < 0, gate)
            if len(rows) < 3:
                break
            r, t = kabsch(ref[rows], dots[cols])
        rotations[g], translations[g], inliers[g], fitted[g] = r, t, len(rows), len(rows) >= 3
        assigned[cols] = members[rows]
        attached = parent >= 0 and trusted[parent] and np.min(np.linalg.norm(
            (ref @ r.T + t) - (ref @ base_r.T + base_t), axis=1)) <= ATTACH_TRUSTED
        trusted[g] = len(rows) >= MIN_SUPPORT or (len(rows) == 3 and attached)
        weak[cols] = not trusted[g]

    confidence, doubtful = _confidence(reference, marker_colour, marker_segment, usable, rotations, translations,
                                       dots, dot_colour, assigned, gate)
    doubtful |= weak & (assigned >= 0)
    return Labelling(assigned, confidence, doubtful, rotations, translations, inliers)


def _confidence(reference, marker_colour, marker_segment, usable, rotations, translations, dots, dot_colour,
                assigned, gate) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Confidence 0-1 and doubt per dot, from its residual and its nearest alternative."""
    predicted = np.full(reference.shape, np.nan)
    idx = np.flatnonzero(usable)
    predicted[idx] = np.einsum("mij,mj->mi", rotations[marker_segment[idx]], reference[idx]) \
        + translations[marker_segment[idx]]
    confidence = np.zeros(len(dots))
    doubtful = np.zeros(len(dots), dtype=bool)
    for d in np.flatnonzero(assigned >= 0):
        k = assigned[d]
        d1 = float(np.linalg.norm(dots[d] - predicted[k]))
        same_markers = np.flatnonzero(usable & (marker_colour == marker_colour[k]))
        same_markers = same_markers[same_markers != k]
        alt_marker = np.min(np.linalg.norm(predicted[same_markers] - dots[d], axis=1), initial=np.inf)
        same_dots = np.flatnonzero(dot_colour == dot_colour[d])
        same_dots = same_dots[same_dots != d]
        alt_dot = np.min(np.linalg.norm(dots[same_dots] - predicted[k], axis=1), initial=np.inf)
        ratio = d1 / max(min(alt_marker, alt_dot), 1e-9)
        confidence[d] = float(np.clip(1.0 - ratio, 0.0, 1.0) * np.exp(-((d1 / gate) ** 2)))
        # Ambiguous: the alternative is within reach of the gate, or not much farther than the choice.
        doubtful[d] = ratio > DOUBT_RATIO or min(alt_marker, alt_dot) < gate
    return confidence, doubtful


@dataclass(frozen=True)
class ScanLabels:
    """One scan as :func:`label_unreferenced` needs it: its dots ``(D, 3)``, their colours ``(D,)``,
    the markers it carries ``painted (M,)``, and what :func:`label_dots` made of them."""

    dots: NDArray[np.float64]
    dot_colour: NDArray[np.int64]
    painted: NDArray[np.bool_]
    result: Labelling


NEIGHBOUR = 0.10
"""An unlabelled dot belongs to the segment of the nearest labelled dot within this distance (metres)."""


def label_unreferenced(reference: NDArray[np.float64], marker_colour: NDArray[np.int64],
                       marker_segment: NDArray[np.int64], segment_parent: NDArray[np.int64],
                       scans: list[ScanLabels], gate: float = GATE) -> list[NDArray[np.int64]]:
    """Label dots of markers the reference scan did not see, from their agreement across scans.

    An unlabelled dot is carried back into the reference pose by the rigid motion of the segment
    its nearest labelled neighbour rides on. Dots of one colour that land within ``gate`` of each
    other there, from at least two scans, are one marker's track. A track is labelled only when
    the marker set leaves no choice: exactly one track of that colour on that segment, and exactly
    one marker of that colour on that segment that the reference did not see, and the track does
    not land together under a neighbouring segment's motions as well (a dot near a joint that
    never bent could ride on either side). Returns the new ``marker`` array of every scan.
    """
    unknown = ~np.isfinite(reference).all(axis=1)
    records = []  # (scan, dot, segment, colour, position in the reference pose)
    for s, scan in enumerate(scans):
        known = np.flatnonzero((scan.result.marker >= 0) & ~scan.result.doubtful)
        if not len(known):
            continue
        for d in np.flatnonzero(scan.result.marker < 0):
            gaps = np.linalg.norm(scan.dots[known] - scan.dots[d], axis=1)
            nearest = int(np.argmin(gaps))
            g = int(marker_segment[scan.result.marker[known[nearest]]])
            if gaps[nearest] > NEIGHBOUR or scan.result.inliers[g] < 3:
                continue
            back = scan.result.rotations[g].T @ (scan.dots[d] - scan.result.translations[g])
            records.append((s, int(d), g, int(scan.dot_colour[d]), back))
    neighbours = {g: [int(p) for p in (segment_parent[g],) if p >= 0]
                  + [int(c) for c in np.flatnonzero(segment_parent == g)] for g in range(len(segment_parent))}

    out = [scan.result.marker.copy() for scan in scans]
    keys = sorted({(r[2], r[3]) for r in records})
    for g, c in keys:
        group = [r for r in records if r[2] == g and r[3] == c]
        points = np.array([r[4] for r in group])
        pairs = np.array(sorted(cKDTree(points).query_pairs(gate)), dtype=np.int64).reshape(-1, 2)
        tracks = _components(len(group), pairs)
        tracks = [t for t in tracks if len({group[i][0] for i in t}) == len(t) >= 2]  # one dot per scan
        candidates = np.flatnonzero(unknown & (marker_segment == g) & (marker_colour == c))
        if len(tracks) != 1 or len(candidates) != 1:
            continue
        # A dot near a joint may agree across scans under two segments' motions (where the joint
        # hardly moved): then which segment it rides on, and so which marker it is, is open.
        if any(_possibly_consistent([group[i] for i in tracks[0]], scans, other, gate) for other in neighbours[g]):
            continue
        m = int(candidates[0])
        for i in tracks[0]:
            s, d = group[i][0], group[i][1]
            if scans[s].painted[m]:
                out[s][d] = m
    return out


def _possibly_consistent(track: list, scans: list[ScanLabels], segment: int, gate: float) -> bool:
    """Could a track's dots also land together when carried back by ``segment``'s motions?

    True when they do, and when ``segment`` was not fitted in some of the track's scans (then it
    cannot be ruled out).
    """
    points = []
    for s, d, *_ in track:
        scan = scans[s]
        if scan.result.inliers[segment] < MIN_SUPPORT:
            return True
        points.append(scan.result.rotations[segment].T @ (scan.dots[d] - scan.result.translations[segment]))
    points = np.array(points)
    return bool(np.linalg.norm(points - points.mean(axis=0), axis=1).max() < gate)


def _components(n: int, pairs: NDArray[np.int64]) -> list[list[int]]:
    """Connected components of ``n`` nodes joined by ``pairs``, each sorted, in order of first node."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    groups: dict[int, list[int]] = {}
    for i, lab in enumerate(label):
        groups.setdefault(int(lab), []).append(i)
    return list(groups.values())
