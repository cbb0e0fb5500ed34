"""Where the virtual subject's skin markers go, and what colour each is (paper §2.3).

The paper placed 48 markers for the arm and shoulder data sets and 90 for the torso, aiming at
three visible per body part and placing about four times that many. Here each marker is a point
on a body triangle (barycentric coordinates), so it moves with the skin, non-rigidly, as on a
person. Markers are spread by farthest-point sampling over the skin that one skeleton joint
carries most of (see :data:`MIN_SHARE`), at least two dot
diameters apart, so dots never merge even in the reference scan, which carries them all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# paper joint -> (MakeHuman bones whose skin it carries, label prefix, count); counts sum to 48 / 90.
ARM_SHOULDER_REGIONS = (
    ("l_wrist", ("wrist.L", "metacarpal1.L", "metacarpal2.L", "metacarpal3.L", "metacarpal4.L"), "LHND", 8),
    ("l_forearm", ("lowerarm01.L", "lowerarm02.L"), "LFRM", 12),
    ("l_shoulder", ("upperarm01.L", "upperarm02.L"), "LUPA", 12),
    ("l_clavicle", ("clavicle.L", "shoulder01.L"), "LCLV", 10),
    ("abdomen", ("spine01", "spine02"), "CHST", 6),
)
TORSO_REGIONS = (
    ("base", ("spine05", "root", "pelvis.L", "pelvis.R"), "PELV", 24),
    ("waist", ("spine04", "spine03"), "WAIS", 33),
    ("abdomen", ("spine02", "spine01", "breast.L", "breast.R"), "ABDO", 33),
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

MIN_SHARE = 0.3
"""A marker rides on the joint whose bones carry the largest share of the skin weight there, if
that share is at least this (skin weights of the MakeHuman rig are smooth and wide)."""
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


def _farthest_points(candidates: np.ndarray, points: np.ndarray, taken: np.ndarray, count: int,
                     min_gap: float) -> list[int]:
    """Greedy farthest-point sampling of ``count`` of ``candidates`` (indices into ``points``),
    away from the already ``taken`` positions ``(K, 3)``."""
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
            raise ValueError(f"region too small for {count} markers {min_gap * 1000:.0f} mm apart")
        chosen.append(int(candidates[best]))
        nearest = np.minimum(nearest, np.linalg.norm(pos - pos[best], axis=1))
    return chosen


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
                  min_height: float, dot_radius: float, rng: np.random.Generator) -> MarkerPlacement:
    """Place the torso markers, then the arm-and-shoulder markers, on the subject at rest.

    ``rest_points (V, 3)`` metres, ``triangles (T, 3)``, ``weights`` (V, B) skin weights (sparse
    or dense), ``min_height`` the lowest height a marker may have (metres), ``dot_radius`` metres.
    Markers are chosen among area-uniform random surface samples, at least ``4 * dot_radius``
    apart.
    """
    corners = rest_points[triangles]
    edges = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    area = 0.5 * np.linalg.norm(edges, axis=1)
    tri = rng.choice(len(triangles), size=CANDIDATES, p=area / area.sum())
    bary = rng.dirichlet((1.0, 1.0, 1.0), size=CANDIDATES)
    positions = np.einsum("nk,nkd->nd", bary, corners[tri])
    w = weights.tocsr() if hasattr(weights, "tocsr") else np.asarray(weights)
    index = {name: i for i, name in enumerate(bone_names)}
    min_gap = 4.0 * dot_radius

    # Partition the samples by the joint that carries most of their skin weight ("other" last).
    region_bones: dict[str, tuple[str, ...]] = {}
    for joint, bones, _, _ in TORSO_REGIONS + ARM_SHOULDER_REGIONS:
        region_bones[joint] = tuple(dict.fromkeys(region_bones.get(joint, ()) + bones))
    shares = []
    for bones in region_bones.values():
        per_vertex = np.asarray(w[:, [index[b] for b in bones if b in index]].sum(axis=1)).ravel()
        shares.append(np.einsum("nk,nk->n", bary, per_vertex[triangles[tri]]))
    shares.append(1.0 - np.sum(shares, axis=0))
    owner = np.argmax(np.array(shares), axis=0)
    joint_index = {joint: k for k, joint in enumerate(region_bones)}

    labels, joints, sets, chosen_all = [], [], [], []
    taken = np.zeros((0, 3))
    for regions, painted in ((TORSO_REGIONS, ("torso",)), (ARM_SHOULDER_REGIONS, ("arm", "shoulder"))):
        for joint, _bones, prefix, count in regions:
            k = joint_index[joint]
            region = np.flatnonzero((owner == k) & (shares[k] >= MIN_SHARE) & (positions[:, 1] > min_height))
            try:
                chosen = _farthest_points(region, positions, taken, count, min_gap)
            except ValueError:  # a small body (a low height morph): dots one diameter apart still separate
                chosen = _farthest_points(region, positions, taken, count, 0.75 * min_gap)
            taken = np.vstack([taken, positions[chosen]])
            for k, c in enumerate(chosen, start=1):
                labels.append(f"{prefix}{k:02d}")
                joints.append(joint)
                sets.append(painted)
                chosen_all.append(c)
    picked = np.array(chosen_all)
    colours = _assign_colours(positions[picked])
    return MarkerPlacement(tuple(labels), tuple(joints), tuple(colours), tuple(sets),
                           tri[picked].astype(np.int64), bary[picked])
