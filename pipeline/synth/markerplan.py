"""Where the virtual subject's skin markers go, and what colour each is (paper §2.3).

The paper placed 48 markers for the arm and shoulder data sets and 90 for the torso, aiming at
three visible per body part and placing about four times that many. Here each marker is a point
on a body triangle (barycentric coordinates), so it moves with the skin, non-rigidly, as on a
person. Markers are spread by farthest-point sampling, at least two dot diameters apart (so dots
never merge even in the reference scan, which carries them all), over the skin that one skeleton
joint carries: where that joint's bones hold at least :attr:`Region.min_share` of the skin weight
and the bones of the neighbouring segment at most :attr:`Region.max_other`.

That is where a studio puts tracking markers: on the middle of a segment and on bony landmarks,
not across a joint where skin stretches between two bones. It matters for the skeleton
(docs/solve-accuracy.md, "What moved the shoulder"): MakeHuman's skin over the clavicle and acromion
follows the upper arm in part, so markers there, treated as riding the clavicle, drag the solved shoulder
centre toward the neck. No skin of the rig is carried more than half by the clavicle, so the
girdle gets a few markers where the arm's share is smallest, and the chest the markers it gives up.
The torso's and the chest's markers go in mirror pairs (:attr:`Region.paired`), as a studio paints the trunk: they pin
the skeleton's midline, which one-sided skin slide would otherwise shift, and the shoulder width by twice that
(docs/design.md, "Virtual trunk markers in mirror pairs").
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
    horizontal heads see while the arms are out with the palms down); ``paired``: placed in mirror pairs, half
    on the left (``x > 0``) and each one's mirror image on the right, as a studio places markers on the
    midline's segments (the torso's markers pin where the skeleton's midline lies, and one-sided skin slide
    shifts it: see the module docstring); ``also_painted``: data sets it is painted for besides its own
    group's (the chest and the girdle stay painted for the torso scans: see the module docstring)."""

    joint: str
    bones: tuple[str, ...]
    prefix: str
    count: int
    min_share: float = 0.3
    other: tuple[str, ...] = ()
    max_other: float = 1.0
    dominant: bool = True
    max_flat_cos: float = 1.0
    paired: bool = False
    also_painted: tuple[str, ...] = ()


HAND = ("wrist.L", "metacarpal1.L", "metacarpal2.L", "metacarpal3.L", "metacarpal4.L")
UPPER_ARM = ("upperarm01.L", "upperarm02.L")
FOREARM = ("lowerarm01.L", "lowerarm02.L")
ARM_CHAIN = ("clavicle.L", "shoulder01.L", *UPPER_ARM)
# Counts sum to 48 (arm and shoulder) and 90 (torso), as in §2.3; the chest's and the girdle's 16 stay painted for
# the torso scans (106 markers there).
ARM_SHOULDER_REGIONS = (
    Region("l_wrist", HAND, "LHND", 8, other=FOREARM, max_other=0.1, max_flat_cos=0.6),
    Region("l_forearm", FOREARM, "LFRM", 12, min_share=0.9),
    Region("l_shoulder", UPPER_ARM, "LUPA", 12, min_share=0.9),
    Region("l_clavicle", ("clavicle.L", "shoulder01.L"), "LCLV", 4, min_share=0.25,
           other=UPPER_ARM + FOREARM, max_other=0.1, dominant=False, also_painted=("torso",)),
    Region("abdomen", ("spine01", "spine02"), "CHST", 12, min_share=0.5, other=UPPER_ARM, max_other=0.1,
           paired=True, also_painted=("torso",)),
)
TORSO_REGIONS = (
    Region("base", ("spine05", "root", "pelvis.L", "pelvis.R"), "PELV", 24, paired=True),
    Region("waist", ("spine04", "spine03"), "WAIS", 34, paired=True),
    # The torso scans hold the arms still: skin the arm's chain carries (the armpit, the top of the chest) would
    # follow an arm the solve never sees it follow, so it gets no torso marker, as the chest's get none.
    Region("abdomen", ("spine02", "spine01", "breast.L", "breast.R"), "ABDO", 32, other=ARM_CHAIN, max_other=0.1,
           paired=True),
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
    the marker is painted for) are per marker, in the same order. ``mirrors``: the label of the marker painted at
    each one's mirror image across the midline (a :attr:`Region.paired` region's), None for the others.
    """

    labels: tuple[str, ...]
    joints: tuple[str, ...]
    colours: tuple[str, ...]
    sets: tuple[tuple[str, ...], ...]
    triangle: np.ndarray
    barycentric: np.ndarray
    mirrors: tuple[str | None, ...] | None = None

    def positions(self, points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
        """Marker positions ``(M, 3)`` on a surface with the subject's topology posed at ``points (V, 3)``."""
        corners = points[triangles[self.triangle]]  # (M, 3, 3)
        return np.einsum("mk,mkd->md", self.barycentric, corners)

    def with_mirrored_twins(self, triangles: np.ndarray, mirror: np.ndarray) -> MarkerPlacement:
        """The markers a motion-capture actor wears: these, then the mirror twin of each marker on a left
        joint (``l_*``, label ``L*``: :func:`pipeline.specs.skeleton.twin_label`), on the other side's joint, on the
        mirror-image triangle with the same weight on each mirrored corner, painted for no data set (scans
        never carry them). ``mirror (V,)``: the subject's vertex at the mirror image of each vertex."""
        from pipeline.specs.cage import mirror_joint
        from pipeline.specs.skeleton import twin_label

        twin_triangle, corner = mirror_triangles(triangles, mirror)
        rows = []
        for m, (label, joint) in enumerate(zip(self.labels, self.joints, strict=True)):
            twin = twin_label(label)
            if twin is None or not joint.startswith("l_") or twin in self.labels:
                continue
            t = int(twin_triangle[self.triangle[m]])
            if t < 0:
                raise ValueError(f"marker {label}: its triangle has no mirror image in the subject's triangulation")
            rows.append((twin, mirror_joint(joint), self.colours[m], t, self.barycentric[m][corner[self.triangle[m]]]))
        return MarkerPlacement(
            self.labels + tuple(r[0] for r in rows), self.joints + tuple(r[1] for r in rows),
            self.colours + tuple(r[2] for r in rows), self.sets + tuple(() for _ in rows),
            np.concatenate([self.triangle, np.array([r[3] for r in rows], dtype=self.triangle.dtype)]),
            np.concatenate([self.barycentric, np.array([r[4] for r in rows]).reshape(-1, 3)]))


def mirror_triangles(triangles: np.ndarray, mirror: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(twin (T,), corner (T, 3))``: each triangle's mirror image in the same triangulation (``-1`` where it
    has none) and, for each corner of the twin, which corner of the original it mirrors, so that a point with
    barycentric weights ``b`` on triangle ``t`` mirrors to ``b[corner[t]]`` on ``twin[t]``.
    ``mirror (V,)``: the vertex at the mirror image of each vertex."""
    tri = np.asarray(triangles, dtype=np.int64)
    by_corners = {tuple(sorted(t)): i for i, t in enumerate(tri.tolist())}
    twin = np.full(len(tri), -1, dtype=np.int64)
    corner = np.tile(np.arange(3), (len(tri), 1))
    mirrored = np.asarray(mirror)[tri]
    for i, corners in enumerate(mirrored.tolist()):
        t = by_corners.get(tuple(sorted(corners)))
        if t is None:
            continue
        twin[i] = t
        corner[i] = [corners.index(v) for v in tri[t].tolist()]
    return twin, corner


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
                  visible: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                  mirror: np.ndarray | None = None) -> MarkerPlacement:
    """Place the torso markers, then the arm-and-shoulder markers, on the subject at rest.

    ``rest_points (V, 3)`` metres, ``triangles (T, 3)``, ``weights`` (V, B) skin weights (sparse
    or dense), ``min_height`` the lowest height a marker may have (metres), ``dot_radius`` metres.
    Markers are chosen among area-uniform random surface samples, at least ``4 * dot_radius``
    apart. ``visible(triangle (C,), barycentric (C, 3)) -> (C,) bool``: the samples the reference scan will
    see (:func:`pipeline.synth.session.reference_visibility`), preferred in every region (the reference scan
    is where a person labels the markers, and a marker it misses is rarely named anywhere); a region takes
    unseen samples only when the seen ones run out. ``mirror (V,)``: the vertex at the mirror image of each vertex
    (the subject is symmetric about ``x = 0``); a :attr:`Region.paired` region then places half its markers on the
    left, at least half the gap from the midline, and the mirror image of each on the right (labels alternate
    left, right); without it every region is placed as a whole.
    """
    corners = rest_points[triangles]
    edges = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    area = 0.5 * np.linalg.norm(edges, axis=1)
    tri = rng.choice(len(triangles), size=CANDIDATES, p=area / area.sum())
    bary = rng.dirichlet((1.0, 1.0, 1.0), size=CANDIDATES)
    positions = np.einsum("nk,nkd->nd", bary, corners[tri])
    normals = edges[tri] / np.maximum(2.0 * area[tri], 1e-300)[:, None]
    seen = np.ones(CANDIDATES, dtype=bool) if visible is None else np.asarray(visible(tri, bary), dtype=bool)
    # Each candidate's mirror image (where its triangle has one), for the paired regions.
    if mirror is not None:
        twin_triangle, corner = mirror_triangles(triangles, mirror)
        twin_tri = twin_triangle[tri]
        has_twin = twin_tri >= 0
        twin_bary = np.take_along_axis(bary, corner[tri], axis=1)
        twin_tri = np.where(has_twin, twin_tri, tri)
        twin_seen = np.ones(CANDIDATES, dtype=bool) if visible is None else \
            np.asarray(visible(twin_tri, twin_bary), dtype=bool)
        seen_pair = seen & twin_seen & has_twin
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

    labels, joints, sets, out_tri, out_bary, mirrors = [], [], [], [], [], []
    taken = np.zeros((0, 3))
    for regions, painted in ((TORSO_REGIONS, ("torso",)), (ARM_SHOULDER_REGIONS, ("arm", "shoulder"))):
        for r in regions:
            k = joint_index[r.joint]
            paired = r.paired and mirror is not None
            ok = (share(r.bones) >= r.min_share) & (positions[:, 1] > min_height)
            if r.dominant:
                ok &= owner == k
            if r.other:
                ok &= share(r.other) <= r.max_other
            edge = _edge_of_flat(positions, normals, ok, r.max_flat_cos) if r.max_flat_cos < 1.0 else ok
            visible_here = seen_pair if paired else seen
            count = (r.count + 1) // 2 if paired else r.count
            # A small body (a low height morph) may not have room: dots one diameter apart still
            # separate, and a flat segment's markers may then go on its faces too.
            tries = [(ok & edge, min_gap), (ok & edge, 0.75 * min_gap), (ok, min_gap), (ok, 0.75 * min_gap)]
            for n, (mask, gap) in enumerate(tries):
                # A pair's two markers are at least the gap apart: the left one half the gap from the midline.
                side = has_twin & (positions[:, 0] >= 0.5 * gap) if paired else True
                try:
                    # As many as fit where the reference scan sees them (on the region's edges first, then
                    # anywhere on it), then the rest wherever they fit.
                    chosen: list[int] = []
                    pools = ((mask & visible_here, False), (ok & visible_here, False), (mask & ~visible_here, True))
                    for pool, last in pools:
                        near = np.vstack([taken, positions[chosen]])
                        chosen += _farthest_points(np.flatnonzero(pool & side), positions, near, count - len(chosen),
                                                   gap, partial=not last)
                    break
                except ValueError:
                    if n == len(tries) - 1:
                        raise
            placed = [(tri[c], bary[c]) for c in chosen]
            if paired:  # left, right, left, right ...; an odd count drops the last right one
                placed = [p for c, left in zip(chosen, placed, strict=True)
                          for p in (left, (twin_tri[c], twin_bary[c]))]
                placed = placed[:r.count]
            for k, (t, b) in enumerate(placed, start=1):
                labels.append(f"{r.prefix}{k:02d}")
                twin = k + 1 if k % 2 else k - 1  # left k (odd) and right k + 1 are one pair
                mirrors.append(f"{r.prefix}{twin:02d}" if paired and twin <= len(placed) else None)
                joints.append(r.joint)
                sets.append(painted + r.also_painted)
                out_tri.append(t)
                out_bary.append(b)
            taken = np.vstack([taken, [b @ rest_points[triangles[t]] for t, b in placed]])
    triangle = np.array(out_tri, dtype=np.int64)
    barycentric = np.array(out_bary, dtype=np.float64)
    colours = _assign_colours(np.einsum("mk,mkd->md", barycentric, rest_points[triangles[triangle]]))
    return MarkerPlacement(tuple(labels), tuple(joints), tuple(colours), tuple(sets), triangle, barycentric,
                           tuple(mirrors))
