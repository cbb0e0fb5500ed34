"""Range-scan meshes from PLY and OBJ files, through trimesh, exactly as the scanner wrote them.

Vertices are never welded or reordered (``process=False, maintain_order=True``): vertex
identity is the contract between a scan and everything derived from it. Polygons are split
into triangles by trimesh (fan order). Every failure is an :class:`~pipeline.errors.InputError`
naming the file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

SUFFIXES = (".ply", ".obj")


@dataclass(frozen=True)
class ScanMesh:
    """A scan as read: ``points (N, 3) float64`` in the file's units, ``faces (F, 3) int64``,
    ``colours (N, 3) uint8`` or ``None`` when the file has no vertex colours."""

    points: np.ndarray
    faces: np.ndarray
    colours: np.ndarray | None


def read_scan_mesh(path: str | os.PathLike[str]) -> ScanMesh:
    """Read a PLY or OBJ range scan without changing vertex order."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise InputError(path, f"unsupported scan format '{path.suffix}' (expected {' or '.join(SUFFIXES)})")
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        mesh = trimesh.load(str(path), file_type=path.suffix[1:].lower(), process=False, maintain_order=True)
        if isinstance(mesh, trimesh.Scene):  # an OBJ with groups: keep file order, never merge vertices
            mesh = trimesh.util.concatenate(list(mesh.geometry.values())) if mesh.geometry else trimesh.Trimesh()
    except Exception as exc:  # trimesh raises many types for a malformed file; all are bad input here
        raise InputError(path, f"cannot read mesh: {' '.join(str(exc).split()) or type(exc).__name__}") from None
    points = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    colours = None
    visual = getattr(mesh, "visual", None)
    if visual is not None and visual.kind == "vertex":
        rgba = np.asarray(visual.vertex_colors)
        if rgba.shape[0] == len(points):
            colours = np.ascontiguousarray(rgba[:, :3], dtype=np.uint8)
    return ScanMesh(points, faces, colours)
