"""Labelling marker dots automatically, which the paper did by hand (§2.3).

Given the labelled marker positions of the reference scan and the dots found on another scan,
find which dot is which marker. Each marker rides on a body segment (its skeleton joint), and a
segment moves nearly rigidly, so the labeller fits one rigid motion per segment, parents first:

1. Hypotheses: the parent segment's motion (or no motion at the root), and every rigid motion
   that maps three of the segment's markers onto three dots of the same colours whose mutual
   distances agree (RANSAC over colour-compatible triplets, exhaustive while small). Where that
   finds no motion explaining :data:`MIN_SUPPORT` markers and the segment's joint is known
   (``joints``, :func:`estimate_joints`), also the rotations about the joint, carried by the
   parent, that map two markers onto two dots (:func:`_hinge_hypotheses`): skin stretched over
   a strongly bent joint can break every triplet's distances.
2. Each hypothesis is scored by how many of the segment's markers land within ``gate`` of an
   unclaimed dot of their colour; a child of a fitted parent must stay attached to it (its joint,
   or without a known joint its marker nearest the joint, may not move more than ``attach`` from
   where the parent's motion carries it). A segment whose parent could not be fitted stands on
   its own markers.
3. The best motion is refined: optimal colour-compatible assignment
   (``scipy.optimize.linear_sum_assignment``), Kabsch refit, repeated (a weakly supported segment
   refits with its joint as one more point).
4. Every label gets a confidence from its residual and from how close the nearest alternative is
   (another marker of the same colour, or another dot); an ambiguous one is *doubtful*, never
   silently trusted. Segments whose motion fewer than four markers support give doubtful labels
   only (three markers fit any rigid motion exactly, so they verify nothing), unless the segment
   stays attached where its trusted parent carries it and either its other end is held as well
   (its joint with a child that its own markers verify) or no marker the reference did not see
   could be one of its dots; and no other motion as attached explains the dots otherwise
   (:func:`_verified`, :func:`_rival`). Two markers need both ends held.

Across a session (:mod:`pipeline.stages.markers`): :func:`label_unreferenced` names dots of
markers the reference did not see, :func:`learn_reference` turns those into reference positions,
:func:`estimate_joints` finds the joints, and every scan is labelled again with both.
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
MAX_HINGE = 400
"""Most hypotheses drawn from pairs of markers and the joint (:func:`_hinge_hypotheses`)."""
MIN_SUPPORT = 4
"""Markers a segment's motion must explain before its labels are trusted: three always fit a
rigid motion exactly (any three dots with the right colours and distances do), so only a fourth
verifies it, or (for two or three) the kinematic chain: see :func:`_verified`."""
ATTACH_TRUSTED = 0.04
"""A three-marker fit is trusted when its marker nearest the joint moves at most this (metres)
relative to the parent's motion (where the joint itself is not known)."""
JOINT_TRUSTED = 0.03
"""A fit of two or three markers is trusted when it keeps the joint (estimated across scans,
:func:`estimate_joints`) within this (metres) of where the trusted parent's motion carries it."""
CONTEST_REACH = 0.10
"""How far (metres) from its segment's labelled markers a marker the reference did not see may be."""


@dataclass(frozen=True)
class Labelling:
    """Per dot: ``marker (D,) int`` index of its marker or -1, ``confidence (D,)`` 0-1,
    ``doubtful (D,) bool``; and per segment the fitted rigid motion ``rotations (G, 3, 3)``,
    ``translations (G, 3)``, ``inliers (G,)`` (markers that support it) and ``trusted (G,)`` (whether
    its labels are: see :data:`MIN_SUPPORT`)."""

    marker: NDArray[np.int64]
    confidence: NDArray[np.float64]
    doubtful: NDArray[np.bool_]
    rotations: NDArray[np.float64]
    translations: NDArray[np.float64]
    inliers: NDArray[np.int64]
    trusted: NDArray[np.bool_]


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
    combos = np.array(list(itertools.combinations(range(len(ref)), 3)), dtype=np.int64).reshape(-1, 3)
    a, b, c = (ref[combos[:, k]] for k in range(3))
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    triplets = [tuple(int(k) for k in t) for t in combos[area > 2e-4]]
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


def _hinge_hypotheses(ref: NDArray, colours: NDArray, dots: NDArray, dot_colours: NDArray, pivot: NDArray,
                      carried: NDArray, tolerance: float, rng: np.random.Generator) -> tuple[NDArray, NDArray]:
    """Rigid motions of a segment hinged at ``pivot`` (reference pose), which its parent carries to ``carried``.

    Each maps two of the segment's markers onto two dots of their colours and the pivot onto
    ``carried``: the two dots must lie as far from each other, and from the carried pivot, as the
    markers do in the reference (within ``tolerance``). Returns ``(R (H,3,3), t (H,3))``.
    """
    reach = np.linalg.norm(ref - pivot, axis=1)
    radial = np.linalg.norm(dots - carried, axis=1)
    near = [np.flatnonzero((dot_colours == colours[k]) & (np.abs(radial - reach[k]) < tolerance))
            for k in range(len(ref))]
    src, dst = [], []
    for a, b in itertools.combinations(range(len(ref)), 2):
        if not (len(near[a]) and len(near[b])) or \
                np.linalg.norm(np.cross(ref[a] - pivot, ref[b] - pivot)) <= 2e-4:
            continue
        gap = np.abs(np.linalg.norm(dots[near[a]][:, None] - dots[near[b]][None], axis=2)
                     - np.linalg.norm(ref[a] - ref[b]))
        for i, j in zip(*np.nonzero(gap < tolerance), strict=True):
            if near[a][i] != near[b][j]:
                src.append((ref[a], ref[b], pivot))
                dst.append((dots[near[a][i]], dots[near[b][j]], carried))
    if len(src) > MAX_HINGE:
        keep = rng.choice(len(src), MAX_HINGE, replace=False)
        src, dst = [src[i] for i in keep], [dst[i] for i in keep]
    if not src:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    return kabsch(np.array(src), np.array(dst))


def _score(all_r: NDArray, all_t: NDArray, ref: NDArray, colours: NDArray, dots: NDArray, dot_colours: NDArray,
           gate: float, attach: float, parent: tuple[NDArray, NDArray] | None, pivot: NDArray | None
           ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Score rigid motions ``(R (H,3,3), t (H,3))`` of a segment's markers ``ref (m, 3)`` against free dots.

    Returns ``(predicted (H, m, 3), support (H,), score (H,), moved (H,))``: support counts the
    markers within ``gate`` of a dot of their colour. A segment hinged on its fitted ``parent``
    motion must stay attached: its joint (``pivot``, where known) must stay within ``attach`` of
    where the parent carries it, or without one its marker nearest the joint (the one that moves
    least relative to the parent) must; ``moved`` is that distance, and beyond ``attach`` the score
    is ``-inf``.
    """
    predicted = np.einsum("hij,mj->hmi", all_r, ref) + all_t[:, None, :]  # (H, m, 3)
    distance = np.linalg.norm(predicted[:, :, None, :] - dots[None, None], axis=3)
    distance = np.where(colours[None, :, None] == dot_colours[None, None, :], distance, np.inf)
    nearest = distance.min(axis=2) if dots.size else np.full(predicted.shape[:2], np.inf)
    support = (nearest <= gate).sum(axis=1).astype(np.float64)
    residual = np.where(nearest <= gate, nearest, gate).sum(axis=1) / gate
    score = support - 0.01 * residual
    moved = np.zeros(len(all_r))
    if parent is not None:
        base_r, base_t = parent
        if pivot is not None:
            moved = np.linalg.norm(all_r @ pivot + all_t - (base_r @ pivot + base_t), axis=1)
        else:
            carried = ref @ base_r.T + base_t
            moved = np.linalg.norm(predicted - carried[None], axis=2).min(axis=1)
        score = np.where(moved <= attach, score - 0.5 * moved / attach, -np.inf)
    return predicted, support, score, moved


def _pairs(predicted: NDArray, colours: NDArray, dots: NDArray, dot_colours: NDArray, gate: float) -> NDArray:
    """Per hypothesis ``predicted (H, m, 3)``, the dot each marker lands on (nearest of its colour within
    ``gate``), or -1: ``(H, m)``."""
    if not len(dots):
        return np.full(predicted.shape[:2], -1)
    distance = np.linalg.norm(predicted[:, :, None, :] - dots[None, None], axis=3)
    distance = np.where(colours[None, :, None] == dot_colours[None, None, :], distance, np.inf)
    return np.where(distance.min(axis=2) <= gate, distance.argmin(axis=2), -1)


def label_dots(reference: NDArray[np.float64], marker_colour: NDArray[np.int64], marker_segment: NDArray[np.int64],
               segment_parent: NDArray[np.int64], painted: NDArray[np.bool_], dots: NDArray[np.float64],
               dot_colour: NDArray[np.int64], rng: np.random.Generator, gate: float = GATE,
               attach: float = ATTACH, joints: NDArray[np.float64] | None = None) -> Labelling:
    """Label the dots of one scan.

    ``reference (M, 3)`` marker positions in the reference scan (NaN where unseen), metres;
    ``marker_colour (M,)`` palette index; ``marker_segment (M,)`` index of the segment (joint)
    each marker rides on; ``segment_parent (G,)`` the nearest ancestor segment that carries
    markers, or -1; segments are ordered parents first. ``painted (M,)`` the markers this scan
    carries. ``dots (D, 3)``, ``dot_colour (D,)`` what the finder found. ``joints (G, 3)``, if
    given: where each segment hinges on its parent, in the reference pose (NaN where unknown;
    :func:`estimate_joints`).
    """
    n_seg = len(segment_parent)
    joints = np.full((n_seg, 3), np.nan) if joints is None else np.asarray(joints, dtype=np.float64)
    rotations = np.tile(np.eye(3), (n_seg, 1, 1))
    translations = np.zeros((n_seg, 3))
    inliers = np.zeros(n_seg, dtype=np.int64)
    fitted = np.zeros(n_seg, dtype=bool)
    trusted = np.zeros(n_seg, dtype=bool)
    assigned = np.full(len(dots), -1, dtype=np.int64)
    weak = np.zeros(len(dots), dtype=bool)
    usable = painted & np.isfinite(reference).all(axis=1)
    unseen = painted & ~usable
    pending = []  # weakly supported segments: (segment, members, rows, dots, free dots, rival motions)

    for g in range(n_seg):
        members = np.flatnonzero(usable & (marker_segment == g))
        if not len(members):
            continue
        parent = int(segment_parent[g])
        # A segment hangs on its parent only where the parent was fitted; otherwise the motion of
        # the nearest fitted ancestor is merely a first guess, and the segment stands on its own.
        hinged = parent >= 0 and fitted[parent]
        anchor = parent
        while anchor >= 0 and not fitted[anchor]:
            anchor = int(segment_parent[anchor])
        base_r, base_t = (rotations[anchor], translations[anchor]) if anchor >= 0 else (np.eye(3), np.zeros(3))
        pivot = joints[g] if hinged and np.isfinite(joints[g]).all() else None
        carried_pivot = base_r @ pivot + base_t if pivot is not None else None
        ref, colours = reference[members], marker_colour[members]
        free = assigned < 0
        free_dots, free_colours = dots[free], dot_colour[free]
        candidates_r, candidates_t = _hypotheses(ref, colours, free_dots, free_colours, 0.5 * gate, rng)
        all_r, all_t = np.concatenate([base_r[None], candidates_r]), np.concatenate([base_t[None], candidates_t])
        predicted, support, score, moved = _score(all_r, all_t, ref, colours, free_dots, free_colours, gate, attach,
                                                  (base_r, base_t) if hinged else None, pivot)
        if pivot is not None and support[np.isfinite(score)].max(initial=0) < MIN_SUPPORT:
            # Too few markers for a verified motion of their own: try rotations about the joint.
            hinge_r, hinge_t = _hinge_hypotheses(ref, colours, free_dots, free_colours, pivot, carried_pivot, gate, rng)
            all_r, all_t = np.concatenate([all_r, hinge_r]), np.concatenate([all_t, hinge_t])
            predicted, support, score, moved = _score(all_r, all_t, ref, colours, free_dots, free_colours, gate,
                                                      attach, (base_r, base_t), pivot)
        best = int(np.argmax(score))
        r, t = all_r[best], all_t[best]

        rows, cols = np.zeros(0, np.int64), np.zeros(0, np.int64)
        for _ in range(4):  # refine: assign, refit (a weakly supported hinged segment keeps its joint)
            predicted_m = ref @ r.T + t
            rows, cols = _assign(predicted_m, colours, dots, dot_colour, assigned < 0, gate)
            if pivot is not None and 2 <= len(rows) < MIN_SUPPORT:
                r, t = kabsch(np.vstack([ref[rows], pivot]), np.vstack([dots[cols], carried_pivot]))
            elif len(rows) >= 3:
                r, t = kabsch(ref[rows], dots[cols])
            else:
                break
        n = len(rows)
        rotations[g], translations[g], inliers[g] = r, t, n
        fitted[g] = n >= 3 or (pivot is not None and n >= 2)
        assigned[cols] = members[rows]
        trusted[g] = n >= MIN_SUPPORT
        weak[cols] = not trusted[g]
        if fitted[g] and not trusted[g] and hinged:
            # Motions that keep the segment as attached as a trusted one must be, explaining as many
            # markers: if one of them explains them differently, the labels are open.
            near = (moved <= (JOINT_TRUSTED if pivot is not None else ATTACH_TRUSTED)) & (support >= n)
            pending.append((g, members, rows, cols, free, all_r[near], all_t[near]))

    # Weakly supported segments, once every segment has its motion: parents first.
    for g, members, rows, cols, free, rival_r, rival_t in pending:
        trusted[g] = _verified(g, members[rows], cols, reference, marker_colour, marker_segment, segment_parent,
                               unseen, joints, dots, rotations, translations, inliers, fitted, trusted)
        if trusted[g]:
            # Motions as attached, explaining as many markers: if one explains them otherwise, they are open.
            for c in _held(g, segment_parent, joints, inliers, trusted):
                keep = np.linalg.norm(rival_r @ joints[c] + rival_t - (rotations[c] @ joints[c] + translations[c]),
                                      axis=1) <= JOINT_TRUSTED
                rival_r, rival_t = rival_r[keep], rival_t[keep]
            ref = reference[members]
            predicted = np.einsum("hij,mj->hmi", rival_r, ref) + rival_t[:, None, :]
            trusted[g] = not _rival(predicted, ref @ rotations[g].T + translations[g], marker_colour[members], dots,
                                    dot_colour, free, rows, cols, gate)
        weak[cols] = not trusted[g]

    confidence, doubtful = _confidence(reference, marker_colour, marker_segment, usable, rotations, translations,
                                       dots, dot_colour, assigned, gate)
    doubtful |= weak & (assigned >= 0)
    return Labelling(assigned, confidence, doubtful, rotations, translations, inliers, trusted)


def _verified(g: int, markers: NDArray, labelled: NDArray, reference: NDArray, marker_colour: NDArray,
              marker_segment: NDArray, segment_parent: NDArray, unseen: NDArray, joints: NDArray, dots: NDArray,
              rotations: NDArray, translations: NDArray, inliers: NDArray, fitted: NDArray, trusted: NDArray) -> bool:
    """Are the labels of a segment fitted to two or three markers (``markers`` on dots ``labelled``) trusted?

    Two or three markers verify little on their own. The segment must stay attached to its
    trusted parent: its joint within :data:`JOINT_TRUSTED` of where the parent carries it (without
    a known joint, its marker nearest the joint within :data:`ATTACH_TRUSTED`). Then either its
    distal joints are attached as well to every child that its own markers verify (so both ends
    of it are held), or no label could be a marker the reference did not see: of this segment or a
    neighbour, of the same colour, where that neighbour could have it (within :data:`CONTEST_REACH`
    of its markers, or anywhere if the neighbour was not fitted). Two markers need both ends held.
    """
    parent = int(segment_parent[g])
    if parent < 0 or not trusted[parent]:
        return False

    def carried(segment: int, points: NDArray) -> NDArray:
        return points @ rotations[segment].T + translations[segment]

    if np.isfinite(joints[g]).all():
        attached = np.linalg.norm(carried(g, joints[g]) - carried(parent, joints[g])) <= JOINT_TRUSTED
    else:
        own = reference[np.isfinite(reference).all(axis=1) & (marker_segment == g)]
        attached = np.linalg.norm(carried(g, own) - carried(parent, own), axis=1).min() <= ATTACH_TRUSTED
    if not attached:
        return False
    children = np.flatnonzero(segment_parent == g)
    held = _held(g, segment_parent, joints, inliers, trusted)
    if held:
        if not all(np.linalg.norm(carried(g, joints[c]) - carried(c, joints[c])) <= JOINT_TRUSTED for c in held):
            return False
        return True
    if len(markers) < 3:
        return False
    known = np.isfinite(reference).all(axis=1)
    for m, d in zip(markers, labelled, strict=True):
        for h in (g, parent, *children):
            if not (unseen & (marker_segment == h) & (marker_colour == marker_colour[m])).any():
                continue
            if h == g or not fitted[h]:
                return False
            others = carried(h, reference[known & (marker_segment == h)])
            if np.linalg.norm(others - dots[d], axis=1).min() <= CONTEST_REACH:
                return False
    return True


def _held(g: int, segment_parent: NDArray, joints: NDArray, inliers: NDArray, trusted: NDArray) -> list[int]:
    """The children of segment ``g`` whose own markers verify them and whose joint is known."""
    return [int(c) for c in np.flatnonzero(segment_parent == g)
            if trusted[c] and inliers[c] >= MIN_SUPPORT and np.isfinite(joints[c]).all()]


def _rival(predicted: NDArray, chosen: NDArray, colours: NDArray, dots: NDArray, dot_colours: NDArray, free: NDArray,
           rows: NDArray, cols: NDArray, gate: float) -> bool:
    """Does one of the motions ``predicted (H, m, 3)`` explain the dots otherwise than the chosen one?

    The chosen motion puts the segment's markers at ``chosen (m, 3)`` and labels marker row
    ``rows[i]`` with dot ``cols[i]``. A rival puts one of those markers on another dot, or another
    marker on one of those dots; or it leaves one of those labels out while it moves those markers
    by more than twice the gate (another explanation, not the same one seen with slightly
    different skin stretch).
    """
    if not len(predicted):
        return False
    index = np.flatnonzero(free)
    on = _pairs(predicted, colours, dots[free], dot_colours[free], gate)  # (H, m) into the free dots
    on = np.where(on >= 0, index[np.maximum(on, 0)], -1)
    label = np.full(len(colours), -1)
    label[rows] = cols
    other_dot = (on >= 0) & (label[None] >= 0) & (on != label[None])
    other_marker = np.isin(on, cols) & (on != label[None])
    apart = np.linalg.norm(predicted[:, rows] - chosen[rows][None], axis=2).max(axis=1) > 2.0 * gate
    leaves = (on[:, rows] != cols[None, :]).any(axis=1)
    return bool((other_dot.any(axis=1) | other_marker.any(axis=1) | (apart & leaves)).any())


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

    A marker riding on ``segment`` lands together under its motion in every scan where that motion
    is well verified (:data:`MIN_SUPPORT`), so any two such scans that disagree rule it out. True
    when those scans agree, and when fewer than two of the track's scans have such a motion (then
    it cannot be ruled out).
    """
    points = []
    for s, d, *_ in track:
        scan = scans[s]
        if scan.result.inliers[segment] >= MIN_SUPPORT:
            points.append(scan.result.rotations[segment].T @ (scan.dots[d] - scan.result.translations[segment]))
    if len(points) < 2:
        return True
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


JOINT_RESIDUAL = 0.015
"""A joint estimate is kept when it stays within this (metres, RMS) of where the parent's motion
carries it, over the scans it was estimated from."""
JOINT_MIN_TURN = 20.0
"""Degrees the child must have turned relative to its parent, in some scan, for its joint to be estimated."""


def estimate_joints(reference: NDArray[np.float64], marker_segment: NDArray[np.int64],
                    segment_parent: NDArray[np.int64], results: list[Labelling]) -> NDArray[np.float64]:
    """Where each segment hinges on its parent, in the reference pose ``(G, 3)`` (NaN where unknown).

    A segment rotates about its joint relative to its parent: in every scan where both motions
    are well verified (each supported by :data:`MIN_SUPPORT` markers), the relative motion
    ``(A, b)`` leaves the joint in place, ``A p + b = p``. ``p`` is their least-squares solution,
    drawn gently towards the middle of the two segments' reference markers along the directions
    the scans leave open (a hinge's axis, where any point will do). A joint is known only where
    the scans turned the child by :data:`JOINT_MIN_TURN` (or smaller turns adding up to as much)
    and the estimate fits them within :data:`JOINT_RESIDUAL`; up to two scans that fit it badly
    (beyond twice that) are dropped first.
    """
    n_seg = len(segment_parent)
    joints = np.full((n_seg, 3), np.nan)
    known = np.isfinite(reference).all(axis=1)
    turn = 2.0 * (1.0 - np.cos(np.radians(JOINT_MIN_TURN)))  # |(A - I) v|^2 of a unit v across that turn
    for g in range(n_seg):
        parent = int(segment_parent[g])
        if parent < 0 or not (known & (marker_segment == g)).any() or not (known & (marker_segment == parent)).any():
            continue
        prior = 0.5 * (reference[known & (marker_segment == g)].mean(axis=0)
                       + reference[known & (marker_segment == parent)].mean(axis=0))
        a, b = [], []
        for res in results:
            if res.trusted[g] and res.trusted[parent] and min(res.inliers[g], res.inliers[parent]) >= MIN_SUPPORT:
                rp = res.rotations[parent].T
                a.append(rp @ res.rotations[g] - np.eye(3))
                b.append(rp @ (res.translations[g] - res.translations[parent]))
        if not a:
            continue
        a, b = np.array(a), np.array(b)
        keep = np.ones(len(a), dtype=bool)
        for _ in range(2):
            p = _fixed_point(a[keep], b[keep], prior)
            off = np.linalg.norm(a @ p + b, axis=1)
            worst = int(np.argmax(np.where(keep, off, -1.0)))
            if off[worst] <= 2.0 * JOINT_RESIDUAL or keep.sum() <= 2:
                break
            keep[worst] = False
        p = _fixed_point(a[keep], b[keep], prior)
        info = np.linalg.eigvalsh(np.einsum("sji,sjk->ik", a[keep], a[keep]))
        rms = float(np.sqrt(np.mean(np.sum((a[keep] @ p + b[keep]) ** 2, axis=1))))
        if info[-1] >= turn and rms <= JOINT_RESIDUAL:
            joints[g] = p
    return joints


def _fixed_point(a: NDArray, b: NDArray, prior: NDArray, weight: float = 1e-3) -> NDArray:
    """The point ``p`` minimising ``sum |a_s p + b_s|^2 + weight * len(a) * |p - prior|^2``."""
    lam = weight * len(a)
    lhs = np.einsum("sji,sjk->ik", a, a) + lam * np.eye(3)
    rhs = -np.einsum("sji,sj->i", a, b) + lam * prior
    return np.linalg.solve(lhs, rhs)


def learn_reference(reference: NDArray[np.float64], marker_segment: NDArray[np.int64], scans: list[ScanLabels],
                    markers: list[NDArray[np.int64]]) -> NDArray[np.float64]:
    """``reference`` with the markers it did not see filled in where :func:`label_unreferenced` labelled them.

    Each labelled dot is carried back into the reference pose by its segment's motion in its scan;
    the marker's reference position is the median over its scans (at least two).
    """
    out = reference.copy()
    for m in np.flatnonzero(~np.isfinite(reference).all(axis=1)):
        g = int(marker_segment[m])
        back = [scan.result.rotations[g].T @ (scan.dots[d] - scan.result.translations[g])
                for scan, marker in zip(scans, markers, strict=True) for d in np.flatnonzero(marker == m)
                if scan.result.inliers[g] >= 3]
        if len(back) >= 2:
            out[m] = np.median(np.array(back), axis=0)
    return out
