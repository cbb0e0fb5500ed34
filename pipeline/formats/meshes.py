"""Range-scan meshes from PLY, OBJ and glTF files, exactly as the scanner wrote them.

Vertices are never welded or reordered (trimesh with ``process=False, maintain_order=True``): vertex
identity is the contract between a scan and everything derived from it. Polygons are split
into triangles in fan order. Colours are the vertex colours, or sampled from a texture at the vertices'
UVs (OBJ + MTL ``map_Kd``, PLY with texcoords and ``comment TextureFile``, glTF's base colour: read
line by line, with plyfile, or by :mod:`pipeline.formats.gltf`, since trimesh splits vertices at UV seams
and by material). Every failure is an :class:`~pipeline.errors.InputError` naming the file.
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

SUFFIXES = (".ply", ".obj", ".glb", ".gltf")


@dataclass(frozen=True)
class ScanMesh:
    """A scan as read: ``points (N, 3) float64`` in the file's units, ``faces (F, 3) int64``,
    ``colours (N, 3) uint8`` sRGB (the vertex colours, or the texture sampled at the vertices) or ``None`` when
    the file has neither."""

    points: np.ndarray
    faces: np.ndarray
    colours: np.ndarray | None


def read_scan_mesh(path: str | os.PathLike[str]) -> ScanMesh:
    """Read a PLY, OBJ, GLB or glTF range scan without changing vertex order."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise InputError(path, f"unsupported scan format '{path.suffix}' (expected {', '.join(SUFFIXES)})")
    if not path.is_file():
        raise InputError(path, "file not found")
    if path.suffix.lower() in (".glb", ".gltf"):
        from pipeline.formats.gltf import read_gltf

        return ScanMesh(*read_gltf(path))
    ply = path.suffix.lower() == ".ply"
    if ply:
        check_ply_header(path)  # before trimesh allocates what a damaged header claims
    else:
        _check_obj(path)  # trimesh drops or misreads short and damaged lines silently
        if _is_textured_obj(read_input_text(path)):
            return _read_textured_obj(path)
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
        if colours is None and ply and (textured := _read_textured_ply(path)) is not None:
            points, faces, colours = textured  # trimesh splits vertices at per-corner UVs
    except InputError:
        raise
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


# ----------------------------------------------------------------------------------------------
# textured scans: OBJ + MTL (map_Kd), PLY with texcoords (docs/design.md, "Textured scans")


def _obj_index(word: str, count: int) -> int:
    """A 0-based index from an OBJ index (1-based, or negative: relative to the ``count`` read so far)."""
    index = int(word)
    return index - 1 if index > 0 else count + index


def _is_textured_obj(text: str) -> bool:
    """An OBJ whose colours come from its materials: it names an MTL file and has no vertex colours."""
    has_mtl = re.search(r"^[ \t]*mtllib[ \t]", text, re.MULTILINE) is not None
    first_v = re.search(r"^[ \t]*v[ \t]+(.*)$", text, re.MULTILINE)
    coloured = first_v is not None and len(first_v.group(1).split("#", 1)[0].split()) >= 6
    return has_mtl and not coloured


def _read_mtl(path: Path, where: str) -> dict[str, tuple[Path | None, np.ndarray | None, str]]:
    """``{material: (map_Kd file or None, Kd colour 0-255 or None, the MTL line naming the texture)}``."""
    if not path.is_file():
        raise InputError(where, f"material library '{path.name}' not found (looked for {path})")
    materials: dict[str, tuple[Path | None, np.ndarray | None, str]] = {}
    name = None
    for number, line in enumerate(re.split(r"\r\n|\r|\n", read_input_text(path)), start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        here = f"{path}:{number}"
        if words[0] == "newmtl":
            name = " ".join(words[1:])
            materials[name] = (None, None, here)
        elif name is not None and words[0] == "map_Kd" and len(words) > 1:
            _, kd, _ = materials[name]
            materials[name] = ((path.parent / words[-1].replace("\\", "/")), kd, here)  # options first, file last
        elif name is not None and words[0] == "Kd" and len(words) >= 4:
            texture, _, line_where = materials[name]
            try:
                kd = np.clip(np.array([float(w) for w in words[1:4]]), 0.0, 1.0) * 255.0
            except ValueError:
                raise InputError(here, f"Kd needs three numbers, got {' '.join(words[1:4])[:60]!r}") from None
            materials[name] = (texture, kd, line_where)
    return materials


def _read_textured_obj(path: Path) -> ScanMesh:
    """An OBJ textured through its MTL's ``map_Kd``, read line by line (trimesh splits a mesh by material and
    keeps one UV per vertex, so neither vertex order nor per-corner UVs would survive it)."""
    from pipeline.formats.textures import read_texture, texture_colours

    text = read_input_text(path)
    points: list[list[float]] = []
    uvs: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    corner_uv: list[tuple[int, int, int]] = []
    face_material: list[int] = []
    materials: dict[str, tuple[Path | None, np.ndarray | None, str]] = {}
    used: dict[str, int] = {}
    current = -1
    for number, line in enumerate(re.split(r"\r\n|\r|\n", text), start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        key, where = words[0], f"{path}:{number}"
        if key == "v":
            points.append([float(w) for w in words[1:4]])
        elif key == "vt":
            try:
                uv = [float(w) for w in words[1:3]]
            except ValueError:
                raise InputError(where, f"texture coordinate {' '.join(words[1:3])[:40]!r} is not a number") from None
            if len(uv) < 2:
                uv.append(0.0)
            uvs.append(uv)
        elif key == "mtllib":
            materials.update(_read_mtl(path.parent / " ".join(words[1:]).replace("\\", "/"), where))
        elif key == "usemtl":
            name = " ".join(words[1:])
            if name not in materials:
                raise InputError(where, f"material '{name}' is not in the material library")
            current = used.setdefault(name, len(used))
        elif key == "f":
            v_idx, t_idx = [], []
            for corner in words[1:]:
                parts = corner.split("/")
                v_idx.append(_obj_index(parts[0], len(points)))
                try:
                    t = _obj_index(parts[1], len(uvs)) if len(parts) > 1 and parts[1] else -1
                except ValueError:
                    raise InputError(where, f"face corner {corner[:40]!r}: bad texture index") from None
                if t >= len(uvs) or t < -1:
                    raise InputError(where, f"face corner {corner[:40]!r}: no such texture coordinate "
                                            f"({len(uvs)} so far)")
                t_idx.append(t)
            for i in range(1, len(v_idx) - 1):  # fan order, as trimesh splits polygons
                faces.append((v_idx[0], v_idx[i], v_idx[i + 1]))
                corner_uv.append((t_idx[0], t_idx[i], t_idx[i + 1]))
                face_material.append(current)
    point_array = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    face_array = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    uv_table = np.vstack([np.asarray(uvs, dtype=np.float64).reshape(-1, 2), [[np.nan, np.nan]]])
    corner = uv_table[np.asarray(corner_uv, dtype=np.int64).reshape(-1, 3)]  # index -1: the NaN row
    textures: list = []
    for name in used:
        texture, kd, where = materials[name]
        if texture is not None:
            textures.append(read_texture(texture, where))
        elif kd is not None:
            textures.append(kd)
        else:
            raise InputError(where, f"material '{name}' has neither map_Kd nor Kd (no colour to find markers by)")
    if not used or (not np.isfinite(corner).any() and not any(np.ndim(t) == 1 for t in textures)):
        raise InputError(path, "the scan names a material library but no face uses a textured material with UVs")
    colours = texture_colours(len(point_array), face_array, corner, np.asarray(face_material, np.int64), textures)
    return ScanMesh(point_array, face_array, colours)


_PLY_FACE_LISTS = ("vertex_indices", "vertex_index")
_PLY_UV_NAMES = (("s", "t"), ("u", "v"), ("texture_u", "texture_v"), ("texture_s", "texture_t"))


def _read_textured_ply(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(points, faces, colours)`` of a PLY textured the way MeshLab and scanner packages write it:
    ``comment TextureFile <image>`` header lines (relative to the PLY), UVs per vertex (``s, t`` or ``u, v`` ...)
    or per face corner (a ``texcoord`` list, 2 values a corner, ``texnumber`` choosing the texture); None when the
    file has no UVs. Read with plyfile, since trimesh splits vertices at per-corner UVs."""
    import plyfile

    from pipeline.formats.textures import read_texture, texture_colours

    data = plyfile.PlyData.read(str(path))
    names = {element.name: element for element in data.elements}
    vertex, face = names.get("vertex"), names.get("face")
    per_vertex = next((pair for pair in _PLY_UV_NAMES
                       if vertex is not None and all(n in vertex.data.dtype.names for n in pair)), None)
    per_face = face is not None and "texcoord" in face.data.dtype.names
    if per_vertex is None and not per_face:
        return None
    points = np.stack([np.asarray(vertex.data[n], dtype=np.float64) for n in "xyz"], axis=1)
    face_list = next(n for n in _PLY_FACE_LISTS if n in face.data.dtype.names)
    vertex_lists = face.data[face_list]
    fans = [np.asarray(c, dtype=np.int64) for c in vertex_lists]
    faces = np.array([c[[0, i, i + 1]] for c in fans for i in range(1, len(c) - 1)], dtype=np.int64).reshape(-1, 3)
    if len(faces) and (faces.min() < 0 or faces.max() >= len(points)):
        raise InputError(path, f"face indices out of range 0..{len(points) - 1}")
    files = [c.split(None, 1)[1].strip() for c in data.comments if c.split(None, 1)[:1] == ["TextureFile"]
             and len(c.split(None, 1)) == 2]
    if not files:
        raise InputError(path, "the scan has texture coordinates but no texture file (a 'comment TextureFile "
                               "<image>' header line) and no vertex colours")
    textures = [read_texture(path.parent / f.replace("\\", "/"), f"{path}: comment TextureFile {f}") for f in files]
    if per_face:
        corner_rows = []
        for number, (corners, uv) in enumerate(zip(fans, face.data["texcoord"], strict=True)):
            uv = np.asarray(uv, dtype=np.float64)
            if len(uv) != 2 * len(corners):
                raise InputError(path, f"face {number} has {len(corners)} corners but {len(uv)} texcoord values "
                                       "(2 a corner)")
            uv = uv.reshape(-1, 2)
            corner_rows += [uv[[0, i, i + 1]] for i in range(1, len(corners) - 1)]  # fan order, as the faces
        corner = np.asarray(corner_rows, dtype=np.float64).reshape(-1, 3, 2)
        counts = np.array([max(len(c) - 2, 0) for c in fans], dtype=np.int64)
        number = (np.repeat(np.asarray(face.data["texnumber"], dtype=np.int64), counts)
                  if "texnumber" in face.data.dtype.names else np.zeros(len(faces), np.int64))
    else:
        uv = np.stack([np.asarray(vertex.data[n], dtype=np.float64) for n in per_vertex], axis=1)
        corner = uv[faces]
        number = np.zeros(len(faces), np.int64)
    if number.min(initial=0) < 0 or number.max(initial=0) >= len(textures):
        raise InputError(path, f"a face's texnumber is outside 0..{len(textures) - 1} (the TextureFile lines)")
    return points, faces, texture_colours(len(points), faces, corner, number, textures)
