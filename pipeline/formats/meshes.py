"""Range-scan meshes from PLY and OBJ files, through trimesh, exactly as the scanner wrote them.

Vertices are never welded or reordered (``process=False, maintain_order=True``): vertex
identity is the contract between a scan and everything derived from it. Polygons are split
into triangles by trimesh (fan order). Every failure is an :class:`~pipeline.errors.InputError`
naming the file.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.formats.files import read_input_text
from pipeline.formats.ply import check_ply_header, read_ply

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
    ply = path.suffix.lower() == ".ply"
    if ply:
        check_ply_header(path)  # before trimesh allocates what a damaged header claims
    else:
        _check_obj(path)  # trimesh drops or misreads short and damaged lines silently
    try:
        mesh = trimesh.load(str(path), file_type=path.suffix[1:].lower(), process=False, maintain_order=True)
        if isinstance(mesh, trimesh.Scene):  # an OBJ with groups: keep file order, never merge vertices
            mesh = trimesh.util.concatenate(list(mesh.geometry.values())) if mesh.geometry else trimesh.Trimesh()
        points = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
        colours = None
        visual = getattr(mesh, "visual", None)
        if visual is not None and visual.kind == "vertex":
            rgba = np.asarray(visual.vertex_colors)
            if rgba.shape[0] == len(points):
                colours = np.ascontiguousarray(rgba[:, :3], dtype=np.uint8)
    except Exception as exc:  # trimesh raises many types for a malformed file; all are bad input here
        if ply:  # posable's own reader says what is wrong (the element, the row) where it can
            try:
                read_ply(path)
            except InputError as err:
                raise InputError(path, f"cannot read mesh: {err.what}") from None
        raise InputError(path, f"cannot read mesh: {' '.join(str(exc).split()) or type(exc).__name__}") from None
    return ScanMesh(points, faces, colours)


_OBJ_VERTEX_VALUES = (3, 4, 6, 7)  # x y z, x y z w, x y z r g b, x y z r g b a


def _check_obj(path: Path) -> None:
    """Raise an InputError naming the line for what trimesh would misread or drop without a word.

    Every ``v`` line must have 3 coordinates (or 4, or 6 or 7 with colours; the same count on every
    line) and every ``f`` line at least 3 corners whose vertex indices exist: a file cut off inside a
    line, a damaged number or a stray index must not turn into a smaller, shifted or 2-D mesh.
    """
    text = read_input_text(path)
    vertices, values = 0, 0
    last_index, last_line = 0, 0  # the largest forward vertex index and where it is
    for number, line in enumerate(re.split(r"\r\n|\r|\n", text), start=1):
        words = line.split("#", 1)[0].split()
        if not words or words[0] not in ("v", "f"):
            continue
        where = f"{path}:{number}"
        if words[0] == "v":
            count = len(words) - 1
            if count not in _OBJ_VERTEX_VALUES:
                raise InputError(
                    where,
                    f"a vertex needs x y z (and optionally w, or r g b colours), got {count} "
                    "values (a damaged or cut-off line?)",
                )
            if values and count != values:
                raise InputError(
                    where,
                    f"this vertex has {count} values, the ones before it {values} (vertex colours "
                    "must be given on every vertex or none)",
                )
            values = count
            for word in words[1:]:
                try:
                    float(word)
                except ValueError:
                    raise InputError(where, f"vertex value {word[:40]!r} is not a number") from None
            vertices += 1
            continue
        if len(words) < 4:
            raise InputError(
                where, f"a face needs at least 3 corners, got {len(words) - 1} (a damaged or cut-off line?)"
            )
        for corner in words[1:]:
            try:
                index = int(corner.split("/", 1)[0])
            except ValueError:
                raise InputError(where, f"face corner {corner[:40]!r} does not start with a vertex index") from None
            if index == 0 or index < -vertices:
                raise InputError(
                    where,
                    f"face corner {corner[:40]!r}: no such vertex (indices count from 1; {vertices} vertices so far)",
                )
            if index > last_index:
                last_index, last_line = index, number
    if last_index > vertices:
        raise InputError(
            f"{path}:{last_line}", f"face corner index {last_index}, but the file has only {vertices} vertices"
        )
