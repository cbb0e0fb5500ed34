"""The virtual session's truth folder: the only code that reads ``truth/`` (docs/file-formats.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError
from pipeline.formats.arrays import read_npz


def truth_index(truth_dir: Path) -> dict[str, Any]:
    """``truth/truth.json``: preset, seed, morph, joint and marker names, scans and held-out poses."""
    path = truth_dir / "truth.json"
    if not path.is_file():
        raise InputError(truth_dir, "not a truth folder (no truth.json); only virtual sessions have truth")
    return json.loads(path.read_text())


def mocap_marker_labels(index: dict[str, Any]) -> list[str]:
    """The labels of the held-out poses' and motion takes' markers (both arms: the scans' markers and their mirror
    twins), in the order of their ``markers`` arrays; a truth without ``mocap_marker_labels`` has the scans' labels."""
    return list(index.get("mocap_marker_labels", index["marker_labels"]))


def scan_truth(truth_dir: Path, scan: str) -> dict[str, np.ndarray]:
    """``truth/scans/<scan>.npz``: the true surface (V, 3), joint centres, markers and their visibility."""
    path = truth_dir / "scans" / f"{scan}.npz"
    if not path.is_file():
        raise InputError(path, f"no truth for scan '{scan}'")
    return read_npz(path)


def heldout_truth(truth_dir: Path, name: str) -> dict[str, np.ndarray]:
    """``truth/heldout/<name>.npz``: the true surface (V, 3), joint centres and markers of a held-out pose."""
    path = truth_dir / "heldout" / f"{name}.npz"
    if not path.is_file():
        raise InputError(path, f"no truth for held-out pose '{name}'")
    return read_npz(path)


def subject_truth(truth_dir: Path) -> dict[str, np.ndarray]:
    """``truth/subject.npz``: rest points, triangles (T, 3) and quads of the subject, marker placement."""
    path = truth_dir / "subject.npz"
    if not path.is_file():
        raise InputError(path, "no subject truth")
    return read_npz(path)


def motion_takes(truth_dir: Path) -> list[str]:
    """The virtual session's motion takes with a truth (``truth/motion/<take>.npz``), sorted."""
    folder = Path(truth_dir) / "motion"
    return sorted(p.stem for p in folder.glob("*.npz")) if folder.is_dir() else []


def motion_truth(truth_dir: Path, take: str) -> dict[str, np.ndarray]:
    """``truth/motion/<take>.npz``: per frame the true pose, markers and joint centres; ``surface_frames`` (S,)
    and their true ``surfaces`` (S, V, 3) (docs/file-formats.md)."""
    path = Path(truth_dir) / "motion" / f"{take}.npz"
    if not path.is_file():
        raise InputError(path, f"no truth for motion take '{take}'")
    return read_npz(path)
