"""Where the virtual subject's skin markers go, and what colour each is (paper §2.3).

The paper placed 48 markers for the arm and shoulder data sets and 90 for the torso, aiming at
three visible per body part and placing about four times that many. Here each marker is a point
on a body triangle (barycentric coordinates), so it moves with the skin, non-rigidly, as on a
person. Markers are spread by farthest-point sampling, at least two dot diameters apart (so dots
never merge even in the reference scan, which carries them all), over the skin that one skeleton
joint carries: where that joint's bones hold at least :attr:`Region.min_share` of the skin weight
and the bones of the neighbouring segment at most :attr:`Region.max_other`.

That is where a studio puts tracking markers: on the middle of a segment and on bony landmarks,
not across a joint where skin stretches between two bones. It matters for the skeleton (measured
in ``docs/solve-accuracy.md``): MakeHuman's skin over the clavicle and acromion follows the upper
arm by 20-40 %, so markers there, treated as riding the clavicle, drag the solved shoulder centre
about 10 mm toward the neck. No skin of the rig is carried more than half by the clavicle, so the
girdle gets a few markers where the arm's share is smallest, and the chest the markers it gives up.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Region:
    """The markers of one joint: the MakeHuman ``bones`` whose skin it carries, the label
    ``prefix`` and ``count``; candidates need at least ``min_share`` of their skin weight on
    ``bones``, at most ``max_other`` on the ``other`` bones (the neighbouring segment),
    (``dominant``) more on ``bones`` than any other joint's region has there, and a surface
    normal whose cosine with the region's thinnest axis is at most ``max_flat_cos`` in magnitude
    (below 1: the edges of a flat segment, such as the sides of the hand, which the scanner's
    horizontal heads see while the arms are out with the palms down)."""

    joint: str
    bones: tuple[str, ...]
    prefix: str
    count: int
    min_share: float = 0.3
    other: tuple[str, ...] = ()
    max_other: float = 1.0
    dominant: bool = True
    max_flat_cos: float = 1.0


HAND = ("wrist.L", "metacarpal1.L", "metacarpal2.L", "metacarpal3.L", "metacarpal4.L")
UPPER_ARM = ("upperarm01.L", "upperarm02.L")
FOREARM = ("lowerarm01.L", "lowerarm02.L")
# Counts sum to 48 (arm and shoulder) and 90 (torso), as in §2.3.
ARM_SHOULDER_REGIONS = (
    Region("l_wrist", HAND, "LHND", 8, other=FOREARM, max_other=0.1, max_flat_cos=0.6),
    Region("l_forearm", FOREARM, "LFRM", 12, min_share=0.9),
    Region("l_shoulder", UPPER_ARM, "LUPA", 12, min_share=0.9),
    Region("l_clavicle", ("clavicle.L", "shoulder01.L"), "LCLV", 4, min_share=0.25,
           other=UPPER_ARM + FOREARM, max_other=0.1, dominant=False),
    Region("abdomen", ("spine01", "spine02"), "CHST", 12, min_share=0.5, other=UPPER_ARM, max_other=0.1),
)
TORSO_REGIONS = (
    Region("base", ("spine05", "root", "pelvis.L", "pelvis.R"), "PELV", 24),
    Region("waist", ("spine04", "spine03"), "WAIS", 33),
    Region("abdomen", ("spine02", "spine01", "breast.L", "breast.R"), "ABDO", 33),
)

MARKER_COLOURS = {
    "red": (205, 30, 35),
    "green": (30, 160, 60),
    "blue": (35, 70, 210),
    "yellow": (235, 215, 40),
    "magenta": (200, 40, 175),
    "cyan": (35, 190, 205),
    "black": (25, 25, 30),
    "white": (245, 245, 240),
}
"""The eight make-up colours (§2.3) as the scanner's colour camera records them, RGB 0-255."""

CANDIDATES = 40000
"""Surface samples the markers are chosen from (area-uniform over the body)."""

@dataclass(frozen=True)
class MarkerPlacement:
    """All markers of a virtual session.

    ``triangle (M,) int64`` and ``barycentric (M, 3) float64`` locate each marker on the
    subject's triangles; ``labels``, ``joints``, ``colours`` (names) and ``sets`` (data sets
    the marker is painted for) are per marker, in the same order.
    """

    labels: tuple[str, ...]
    joints: tuple[str, ...]
    colours: tuple[str, ...]
    sets: tuple[tuple[str, ...], ...]
    triangle: np.ndarray
    barycentric: np.ndarray

    def positions(self, points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
        """Marker positions ``(M, 3)`` on a surface with the subject's topology posed at ``points (V, 3)``."""
        corners = points[triangles[self.triangle]]  # (M, 3, 3)
        return np.einsum("mk,mkd->md", self.barycentric, corners)

    def with_mirrored_twins(self, triangles: np.ndarray, mirror: np.ndarray) -> MarkerPlacement:
        """The markers a motion-capture actor wears: these, then the mirror twin of each marker on a left
        joint (``l_*``, label ``L*``: :func:`pipeline.skeleton.twin_label`), on the other side's joint, on the
        mirror-image triangle with the same weight on each mirrored corner, painted for no data set (scans
        never carry them). ``mirror (V,)``: the subject's vertex at the mirror image of each vertex."""
        from pipeline.cage import mirror_joint
        from pipeline.skeleton import twin_label

        by_corners = {tuple(sorted(t)): i for i, t in enumerate(np.asarray(triangles).tolist())}
        rows = []
        for m, (label, joint) in enumerate(zip(self.labels, self.joints, strict=True)):
            twin = twin_label(label)
            if twin is None or not joint.startswith("l_") or twin in self.labels:
                continue
            corners = mirror[triangles[self.triangle[m]]]
            t = by_corners.get(tuple(sorted(corners.tolist())))
            if t is None:
                raise ValueError(f"marker {label}: its triangle has no mirror image in the subject's triangulation")
            # The twin triangle lists the mirrored corners in its own order; carry each weight to its corner.
            weight = dict(zip(corners.tolist(), self.barycentric[m], strict=True))
            rows.append((twin, mirror_joint(joint), self.colours[m], t, [weight[v] for v in triangles[t].tolist()]))
        return MarkerPlacement(
            self.labels + tuple(r[0] for r in rows), self.joints + tuple(r[1] for r in rows),
            self.colours + tuple(r[2] for r in rows), self.sets + tuple(() for _ in rows),
            np.concatenate([self.triangle, np.array([r[3] for r in rows], dtype=self.triangle.dtype)]),
            np.concatenate([self.barycentric, np.array([r[4] for r in rows]).reshape(-1, 3)]))


def _farthest_points(candidates: np.ndarray, points: np.ndarray, taken: np.ndarray, count: int,
                     min_gap: float, partial: bool = False) -> list[int]:
    """Greedy farthest-point sampling of ``count`` of ``candidates`` (indices into ``points``),
    away from the already ``taken`` positions ``(K, 3)``; ``partial``: stop short (instead of raising) when no
    candidate is ``min_gap`` from the others."""
    if count == 0 or (partial and len(candidates) == 0):
        return []
    pos = points[candidates]
    if len(taken):
        nearest = np.min(np.linalg.norm(pos[:, None, :] - taken[None, :, :], axis=2), axis=1)
    else:  # start from the candidate nearest the region's centroid: a reproducible seed
        nearest = np.full(len(candidates), np.inf)
        nearest[np.argmin(np.linalg.norm(pos - pos.mean(axis=0), axis=1))] = np.finfo(float).max
    chosen: list[int] = []
    for _ in range(count):
        best = int(np.argmax(nearest))
        if nearest[best] < min_gap:
            if partial:
                break
            raise ValueError(f"region too small for {count} markers {min_gap * 1000:.0f} mm apart")
        chosen.append(int(candidates[best]))
        nearest = np.minimum(nearest, np.linalg.norm(pos - pos[best], axis=1))
    return chosen


def _edge_of_flat(positions: np.ndarray, normals: np.ndarray, inside: np.ndarray, max_cos: float) -> np.ndarray:
    """Samples whose unit normal is within ``arccos(max_cos)`` of perpendicular to the thinnest
    principal axis of the ``inside`` samples (the edges of a flat region)."""
    pts = positions[inside]
    _, vecs = np.linalg.eigh(np.cov((pts - pts.mean(axis=0)).T))
    return np.abs(normals @ vecs[:, 0]) <= max_cos


def _assign_colours(positions: np.ndarray) -> list[str]:
    """Colour each marker so that same-coloured markers are as far apart as possible (greedy)."""
    names = list(MARKER_COLOURS)
    colours: list[str] = []
    for i, p in enumerate(positions):
        best, best_gap = names[i % len(names)], -1.0
        for name in names:
            same = [positions[j] for j, c in enumerate(colours) if c == name]
            gap = min((float(np.linalg.norm(p - q)) for q in same), default=np.inf)
            if gap > best_gap + 1e-12:
                best, best_gap = name, gap
        colours.append(best)
    return colours


def place_markers(rest_points: np.ndarray, triangles: np.ndarray, weights, bone_names: tuple[str, ...],
                  min_height: float, dot_radius: float, rng: np.random.Generator,
                  visible: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None) -> MarkerPlacement:
    """Place the torso markers, then the arm-and-shoulder markers, on the subject at rest.

    ``rest_points (V, 3)`` metres, ``triangles (T, 3)``, ``weights`` (V, B) skin weights (sparse
    or dense), ``min_height`` the lowest height a marker may have (metres), ``dot_radius`` metres.
    Markers are chosen among area-uniform random surface samples, at least ``4 * dot_radius``
    apart. ``visible(triangle (C,), barycentric (C, 3)) -> (C,) bool``: the samples the reference scan will
    see (:func:`pipeline.synth.session.reference_visibility`), preferred in every region (the reference scan
    is where a person labels the markers, and a marker it misses is rarely named anywhere); a region takes
    unseen samples only when the seen ones run out.
    """
    corners = rest_points[triangles]
    edges = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    area = 0.5 * np.linalg.norm(edges, axis=1)
    tri = rng.choice(len(triangles), size=CANDIDATES, p=area / area.sum())
    bary = rng.dirichlet((1.0, 1.0, 1.0), size=CANDIDATES)
    positions = np.einsum("nk,nkd->nd", bary, corners[tri])
    normals = edges[tri] / np.maximum(2.0 * area[tri], 1e-300)[:, None]
    seen = np.ones(CANDIDATES, dtype=bool) if visible is None else np.asarray(visible(tri, bary), dtype=bool)
    w = weights.tocsr() if hasattr(weights, "tocsr") else np.asarray(weights)
    index = {name: i for i, name in enumerate(bone_names)}
    min_gap = 4.0 * dot_radius

    def share(bones: tuple[str, ...]) -> np.ndarray:
        per_vertex = np.asarray(w[:, [index[b] for b in bones if b in index]].sum(axis=1)).ravel()
        return np.einsum("nk,nk->n", bary, per_vertex[triangles[tri]])

    # Partition the samples by the joint that carries most of their skin weight ("other" last).
    region_bones: dict[str, tuple[str, ...]] = {}
    for r in TORSO_REGIONS + ARM_SHOULDER_REGIONS:
        region_bones[r.joint] = tuple(dict.fromkeys(region_bones.get(r.joint, ()) + r.bones))
    shares = [share(bones) for bones in region_bones.values()]
    shares.append(1.0 - np.sum(shares, axis=0))
    owner = np.argmax(np.array(shares), axis=0)
    joint_index = {joint: k for k, joint in enumerate(region_bones)}

    labels, joints, sets, chosen_all = [], [], [], []
    taken = np.zeros((0, 3))
    for regions, painted in ((TORSO_REGIONS, ("torso",)), (ARM_SHOULDER_REGIONS, ("arm", "shoulder"))):
        for r in regions:
            k = joint_index[r.joint]
            ok = (share(r.bones) >= r.min_share) & (positions[:, 1] > min_height)
            if r.dominant:
                ok &= owner == k
            if r.other:
                ok &= share(r.other) <= r.max_other
            edge = _edge_of_flat(positions, normals, ok, r.max_flat_cos) if r.max_flat_cos < 1.0 else ok
            # A small body (a low height morph) may not have room: dots one diameter apart still
            # separate, and a flat segment's markers may then go on its faces too.
            tries = [(ok & edge, min_gap), (ok & edge, 0.75 * min_gap), (ok, min_gap), (ok, 0.75 * min_gap)]
            for n, (mask, gap) in enumerate(tries):
                try:
                    # As many as fit where the reference scan sees them (on the region's edges first, then
                    # anywhere on it), then the rest wherever they fit.
                    chosen: list[int] = []
                    for pool, last in ((mask & seen, False), (ok & seen, False), (mask & ~seen, True)):
                        near = np.vstack([taken, positions[chosen]])
                        chosen += _farthest_points(np.flatnonzero(pool), positions, near, r.count - len(chosen), gap,
                                                   partial=not last)
                    break
                except ValueError:
                    if n == len(tries) - 1:
                        raise
            taken = np.vstack([taken, positions[chosen]])
            for k, c in enumerate(chosen, start=1):
                labels.append(f"{r.prefix}{k:02d}")
                joints.append(r.joint)
                sets.append(painted)
                chosen_all.append(c)
    picked = np.array(chosen_all)
    colours = _assign_colours(positions[picked])
    return MarkerPlacement(tuple(labels), tuple(joints), tuple(colours), tuple(sets),
                           tri[picked].astype(np.int64), bary[picked])
