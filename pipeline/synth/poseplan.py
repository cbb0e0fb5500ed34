"""Which poses a virtual session scans: the paper's Table 1, held-out poses, and named poses.

Angles are degrees, relative to the neutral pose (:mod:`pipeline.specs.poses`). The three data sets
each vary one group of joints and hold the rest neutral, as the paper's subject did:

* arm (36 scans): elbow bend {0, 60, 90, 130} x elbow twist {0, 60, 130} x wrist {-45, 0, 30};
* shoulder (33): flexion {-40, 0, 60} x abduction {-45, 0, 45} x rotation {-45, 0, 45}, plus
  shrug, depression, protraction, retraction and two combined girdle poses;
* torso (27): twist {-30, 0, 30} x lateral flexion {-20, 0, 20} x flexion {-15, 0, 30}
  (Table 1's third torso motion, "rotation", is read as forward flexion: axial rotation is
  already the twist).

Only the left arm and shoulder are scanned (§2.2); the right arm stays neutral throughout.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from pipeline.specs.poses import validated_pose

ARM_GRID = {"l_elbow_bend": (0, 60, 90, 130), "l_elbow_twist": (0, 60, 130), "l_wrist_flexion": (-45, 0, 30)}
SHOULDER_GRID = {
    "l_shoulder_flexion": (-40, 0, 60),
    "l_shoulder_abduction": (-45, 0, 45),
    "l_shoulder_rotation": (-45, 0, 45),
}
SHOULDER_EXTRAS = (
    {"l_clavicle_elevation": 20},  # shrug
    {"l_clavicle_elevation": -10},  # depression
    {"l_clavicle_protraction": 20},
    {"l_clavicle_protraction": -15},  # retraction
    {"l_clavicle_elevation": 15, "l_shoulder_abduction": 45},
    {"l_clavicle_protraction": 15, "l_shoulder_flexion": 60},
)
TORSO_GRID = {"torso_twist": (-30, 0, 30), "torso_lateral_flexion": (-20, 0, 20), "torso_flexion": (-15, 0, 30)}

# The quick preset keeps the extremes and the neutral value of each motion, on fewer combinations.
QUICK_ARM_GRID = {"l_elbow_bend": (0, 90, 130), "l_elbow_twist": (0, 130), "l_wrist_flexion": (-45, 30)}
QUICK_SHOULDER = (
    {},
    {"l_shoulder_flexion": 60},
    {"l_shoulder_flexion": -40},
    {"l_shoulder_abduction": 45},
    {"l_shoulder_abduction": -45},
    {"l_shoulder_rotation": 45},
    {"l_shoulder_rotation": -45},
    {"l_clavicle_elevation": 20},
    {"l_clavicle_protraction": 20},
)

SESSION_POSES = {
    "reach": {"l_shoulder_flexion": 50, "l_shoulder_abduction": 20, "l_elbow_bend": 30, "l_clavicle_protraction": 10},
    "shrug": {"l_clavicle_elevation": 18, "r_clavicle_elevation": 18},
    "twist": {"torso_twist": 25, "torso_lateral_flexion": 8},
}
"""Named poses written to ``[poses.*]`` of session.toml (variants of the composed asset)."""


@dataclass(frozen=True)
class PlannedScan:
    """A scan to take: its name, data set and full pose (every parameter, degrees)."""

    name: str
    dataset: str
    pose: dict[str, float]


def _grid(grid: dict[str, tuple[int, ...]]) -> list[dict[str, float]]:
    keys = list(grid)
    return [dict(zip(keys, map(float, values), strict=True)) for values in itertools.product(*grid.values())]


def _latin_square(grid: dict[str, tuple[int, ...]]) -> list[dict[str, float]]:
    """9 of the 27 combinations of three 3-valued motions, each pair of values seen once."""
    (a, av), (b, bv), (c, cv) = grid.items()
    return [{a: float(av[i]), b: float(bv[j]), c: float(cv[(i + j) % 3])} for i in range(3) for j in range(3)]


def dataset_poses(preset: str) -> dict[str, list[dict[str, float]]]:
    """The partial poses (only the varied parameters) of each data set for ``preset``."""
    if preset == "paper":
        shoulder = _grid(SHOULDER_GRID) + [dict(p) for p in SHOULDER_EXTRAS]
        return {"arm": _grid(ARM_GRID), "shoulder": shoulder, "torso": _grid(TORSO_GRID)}
    if preset == "quick":
        return {"arm": _grid(QUICK_ARM_GRID), "shoulder": [dict(p) for p in QUICK_SHOULDER],
                "torso": _latin_square(TORSO_GRID)}
    raise ValueError(f"unknown preset {preset!r}")


def scan_plan(preset: str) -> list[PlannedScan]:
    """Every scan of a preset: the reference scan (neutral, all markers) first, then the data sets."""
    plan = [PlannedScan("reference", "reference", validated_pose({}))]
    for dataset, poses in dataset_poses(preset).items():
        for i, pose in enumerate(poses, start=1):
            plan.append(PlannedScan(f"{dataset}_{i:02d}", dataset, validated_pose(pose)))
    return plan


def parameter_ranges(preset: str) -> dict[str, dict[str, tuple[float, float]]]:
    """Per data set, the sampled range (min, max) of each varied parameter, degrees."""
    ranges: dict[str, dict[str, tuple[float, float]]] = {}
    for dataset, poses in dataset_poses(preset).items():
        keys = sorted({k for p in poses for k in p})
        ranges[dataset] = {k: (min(p.get(k, 0.0) for p in poses), max(p.get(k, 0.0) for p in poses)) for k in keys}
    return ranges


def heldout_poses(preset: str, count: int, rng: np.random.Generator) -> list[tuple[str, dict[str, float]]]:
    """``count`` poses inside the sampled ranges but off the grid, for measuring interpolation.

    Three quarters vary one data set's joints (split evenly over arm, shoulder, torso); the
    rest combine all three, which exercises the blending of data sets (eq. 6). A sample closer
    than 5 degrees (max-norm over the varied parameters) to any scanned pose is redrawn.
    """
    ranges = parameter_ranges(preset)
    scanned = [(s.dataset, s.pose) for s in scan_plan(preset)]
    single = (3 * count) // 4
    kinds = [("arm", "shoulder", "torso")[i % 3] for i in range(single)] + ["mixed"] * (count - single)
    out = []
    for i, kind in enumerate(kinds, start=1):
        datasets = ("arm", "shoulder", "torso") if kind == "mixed" else (kind,)
        while True:
            pose: dict[str, float] = {}
            for ds in datasets:
                for key, (lo, hi) in ranges[ds].items():
                    pose[key] = round(float(rng.uniform(lo, hi)), 2)
            full = validated_pose(pose)
            near = any(
                ds in datasets and max(abs(full[k] - p[k]) for k in ranges[ds]) < 5.0 for ds, p in scanned
            )
            if not near:
                break
        out.append((f"heldout_{i:02d}", full))
    return out
