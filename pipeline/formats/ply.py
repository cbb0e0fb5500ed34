"""Range scans as binary little-endian PLY with vertex colours, through plyfile.

The layout is what scanner software exports and what every mesh tool reads::

    ply
    format binary_little_endian 1.0
    comment <one line per comment>
    element vertex N
    property float x                       metres (float32)
    property float y
    property float z
    property uchar red                     sRGB, only when the scan has colours
    property uchar green
    property uchar blue
    element face F
    property list uchar int vertex_indices triangles only
    end_header

Vertex and face order are written and read back exactly (vertex identity is the contract
between a scan and everything derived from it). The bytes depend only on the arrays and the
comments: no timestamps or host names, so the same scan always gives the same file. Files are
written atomically through :func:`pipeline.asset.atomic_path`.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import plyfile
from numpy.typing import ArrayLike, NDArray

from pipeline.asset import atomic_path
from pipeline.errors import InputError

_VERTEX_XYZ = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
_VERTEX_RGB = [("red", "u1"), ("green", "u1"), ("blue", "u1")]
_FACE_LISTS = ("vertex_indices", "vertex_index")  # the first is written; both are common in the wild


def write_ply(
    path: str | os.PathLike[str],
    points: ArrayLike,
    faces: ArrayLike,
    colours: ArrayLike | None = None,
    comments: Sequence[str] = (),
) -> None:
    """Write a triangle mesh with optional vertex colours to ``path`` as binary PLY, atomically.

    Parameters
    ----------
    points : (N, 3) float, metres; stored as float32 (a 1 m coordinate keeps ~6e-8 m).
    faces : (F, 3) int indices into ``points`` (F may be 0 for a point cloud).
    colours : (N, 3) uint8 sRGB, or None for a file without colour properties.
    comments : header lines, each printable ASCII without line breaks.
    """
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    p32 = p.astype("<f4")
    if not np.isfinite(p32).all():
        raise ValueError("points must be finite and within float32 range")
    f = np.asarray(faces)
    if f.size == 0:
        f = np.zeros((0, 3), dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be (F, 3) integers, got {f.shape} {f.dtype}")
    if len(f) and (f.min() < 0 or f.max() >= len(p)):
        raise ValueError(f"faces index outside [0, {len(p)})")
    dtype = list(_VERTEX_XYZ)
    if colours is not None:
        c = np.asarray(colours)
        if c.shape != p.shape or c.dtype != np.uint8:
            raise ValueError(f"colours must be uint8 of shape {p.shape}, got {c.shape} {c.dtype}")
        dtype += _VERTEX_RGB
    lines = [str(line) for line in comments]
    for line in lines:
        if not (line.isascii() and line.isprintable()):
            raise ValueError(f"PLY comments must be one printable ASCII line each, got {line!r}")

    vertex = np.empty(len(p), dtype=dtype)
    for axis, (name, _) in enumerate(_VERTEX_XYZ):
        vertex[name] = p32[:, axis]
    if colours is not None:
        for channel, (name, _) in enumerate(_VERTEX_RGB):
            vertex[name] = c[:, channel]
    face = np.empty(len(f), dtype=[(_FACE_LISTS[0], "<i4", (3,))])
    face[_FACE_LISTS[0]] = f
    data = plyfile.PlyData(
        [
            plyfile.PlyElement.describe(vertex, "vertex"),
            plyfile.PlyElement.describe(
                face, "face", len_types={_FACE_LISTS[0]: "u1"}, val_types={_FACE_LISTS[0]: "i4"}
            ),
        ],
        text=False,
        byte_order="<",
        comments=lines,
    )
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        data.write(handle)


def read_ply(
    path: str | os.PathLike[str],
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.uint8] | None, tuple[str, ...]]:
    """Read a triangle-mesh PLY (binary or ASCII) in file order.

    Returns
    -------
    points : (N, 3) float64, the file's units (metres for posable's scans).
    faces : (F, 3) int64 (``(0, 3)`` when the file has no faces).
    colours : (N, 3) uint8, or None when the vertices have no red/green/blue.
    comments : the header comments, in order.

    Raises :class:`~pipeline.errors.InputError` naming the file for anything unreadable:
    missing, truncated or garbled files, polygons that are not triangles, indices out of range.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        # plyfile wraps a binary handle of an ASCII file in a text wrapper it never closes, so
        # ASCII files are opened in text mode here.
        ascii_format = check_ply_header(path) == b"ascii"
        with (
            open(path, encoding="ascii", newline="") if ascii_format else open(path, "rb") as handle,
            warnings.catch_warnings(),
        ):
            # numpy warns (on stderr) about an ASCII element of zero rows; an empty element is no problem here.
            warnings.filterwarnings("ignore", message="loadtxt: input contained no data", category=UserWarning)
            # Fixed-length lists let plyfile map the face block in one piece (and check that
            # every face really has three corners) instead of parsing it face by face.
            data = plyfile.PlyData.read(handle, known_list_len={"face": dict.fromkeys(_FACE_LISTS, 3)})
            points, faces, colours = _arrays(path, data)
    except plyfile.PlyElementParseError as exc:
        reason = "faces must be triangles" if "list length" in exc.message else str(exc)
        raise InputError(path, f"malformed PLY: {reason}") from None
    except (plyfile.PlyParseError, ValueError, TypeError, IndexError, OverflowError, OSError, MemoryError) as exc:
        # plyfile reports a garbled header or body through several exception types; all of
        # them mean the same thing here: this file is not a readable PLY.
        raise InputError(path, f"not a readable PLY file: {exc or type(exc).__name__}") from None
    return points, faces, colours, tuple(data.comments)


def check_ply_header(path: Path) -> bytes:
    """The word after ``format`` in the header (b"" if there is none in the first 64 KiB).

    Raises an InputError for a file that does not start with ``ply`` and for an element count that
    the file is too short to hold (every row takes at least a byte), before plyfile allocates it.
    """
    with open(path, "rb") as handle:
        head = handle.read(65536)
    if head.split(b"\n", 1)[0].rstrip(b"\r") != b"ply":
        raise InputError(path, "not a PLY file (the first line is not 'ply')")
    size = path.stat().st_size
    found = b""
    for line in head.split(b"end_header", 1)[0].splitlines():
        words = line.split()
        if len(words) >= 2 and words[0] == b"format":
            found = found or words[1]
        elif (
            len(words) == 3
            and words[0] == b"element"
            and words[2].isdigit()
            and (len(words[2]) > 20 or int(words[2]) > size)
        ):
            name, count = (w.decode("ascii", "replace")[:40] for w in words[1:])
            raise InputError(
                path,
                f"truncated or damaged PLY: the header declares {count} '{name}' elements, "
                f"more than its {size} bytes can hold",
            )
    return found


def _arrays(
    path: Path, data: plyfile.PlyData
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.uint8] | None]:
    names = [element.name for element in data.elements]
    if "vertex" not in names:
        raise InputError(path, "malformed PLY: no vertex element")
    vertex = data["vertex"].data
    fields = vertex.dtype.names or ()
    if not {"x", "y", "z"} <= set(fields):
        raise InputError(path, "malformed PLY: vertices lack x, y or z")
    points = np.stack([np.asarray(vertex[k], dtype=np.float64) for k in "xyz"], axis=1)
    if not np.isfinite(points).all():
        raise InputError(path, "vertex coordinates are NaN or infinite")

    colours = None
    rgb = [name for name, _ in _VERTEX_RGB]
    if set(rgb) <= set(fields):
        if any(vertex.dtype[k] != np.uint8 for k in rgb):
            raise InputError(path, "vertex colours must be uchar red, green, blue")
        colours = np.stack([np.asarray(vertex[k]) for k in rgb], axis=1).astype(np.uint8)

    faces = np.zeros((0, 3), dtype=np.int64)
    if "face" in names:
        face = data["face"].data
        lists = [k for k in _FACE_LISTS if k in (face.dtype.names or ())]
        if not lists:
            raise InputError(path, "malformed PLY: faces lack vertex_indices")
        column = face[lists[0]]
        if column.dtype == object:  # variable-length lists (ASCII files): check each face
            if any(len(corners) != 3 for corners in column):
                raise InputError(path, "faces must be triangles")
            column = np.array(column.tolist()).reshape(-1, 3)
        faces = np.asarray(column, dtype=np.int64).reshape(-1, 3)
        if len(faces) and (faces.min() < 0 or faces.max() >= len(points)):
            raise InputError(path, f"face indices outside 0..{len(points) - 1}")
    return points, faces, colours
