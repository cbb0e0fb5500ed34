"""glTF 2.0 scans (``.glb``, or ``.gltf`` with its buffers), read without welding, coloured by their base-colour
texture (docs/design.md, "Textured scans").

trimesh reads glTF, but without Pillow it drops the materials (and with them the UVs), and posable reads images
with OpenImageIO; this reader takes what a scan needs: the default scene's triangle primitives, in node order,
with their nodes' transforms; ``POSITION``, ``TEXCOORD_0`` and the material's ``baseColorTexture`` (or its
``baseColorFactor``). Vertices are the accessors' in order, concatenated, never welded. Every failure is an
:class:`~pipeline.errors.InputError` naming the file.
"""

from __future__ import annotations

import base64
import json
import struct
import tempfile
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
_MIME_SUFFIX = {"image/png": ".png", "image/jpeg": ".jpg", "image/tiff": ".tif", "image/x-exr": ".exr"}
_TRIANGLES = 4


def _split_glb(path: Path, data: bytes) -> tuple[dict, bytes | None]:
    if len(data) < 20:
        raise InputError(path, "not a GLB file (shorter than its header)")
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF" or version != 2:
        raise InputError(path, "not a glTF 2.0 binary file")
    if length > len(data):
        raise InputError(path, f"the file is cut off ({len(data)} bytes, the header says {length})")
    offset, header, binary = 12, None, None
    while offset + 8 <= length:
        size, kind = struct.unpack_from("<I4s", data, offset)
        chunk = data[offset + 8 : offset + 8 + size]
        if len(chunk) != size:
            raise InputError(path, "a GLB chunk runs past the end of the file")
        if kind == b"JSON":
            header = _json(path, chunk)
        elif kind == b"BIN\x00" and binary is None:
            binary = chunk
        offset += 8 + size
    if header is None:
        raise InputError(path, "the GLB file has no JSON chunk")
    return header, binary


def _json(path: Path, text: bytes) -> dict:
    try:
        header = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(path, f"the glTF JSON is damaged ({exc})") from None
    if not isinstance(header, dict):
        raise InputError(path, "the glTF JSON is not an object")
    return header


def _uri_bytes(path: Path, uri: str) -> bytes:
    if uri.startswith("data:"):
        try:
            return base64.b64decode(uri.split(",", 1)[1])
        except (IndexError, ValueError):
            raise InputError(path, "a data: URI is damaged") from None
    target = path.parent / uri
    if not target.is_file():
        raise InputError(path, f"buffer or image '{uri}' not found (looked for {target})")
    return target.read_bytes()


class _Reader:
    def __init__(self, path: Path) -> None:
        self.path = path
        data = path.read_bytes()
        if path.suffix.lower() == ".glb":
            self.header, binary = _split_glb(path, data)
        else:
            self.header, binary = _json(path, data), None
        self.buffers = []
        for i, buffer in enumerate(self.header.get("buffers", [])):
            if "uri" in buffer:
                self.buffers.append(_uri_bytes(path, buffer["uri"]))
            elif binary is not None and i == 0:
                self.buffers.append(binary)
            else:
                raise InputError(path, f"buffer {i} has no data")

    def _get(self, kind: str, index) -> dict:
        items = self.header.get(kind, [])
        if not isinstance(index, int) or not 0 <= index < len(items) or not isinstance(items[index], dict):
            raise InputError(self.path, f"{kind}[{index}] does not exist")
        return items[index]

    def view(self, index: int) -> bytes:
        view = self._get("bufferViews", index)
        buffer = view.get("buffer", 0)
        if not isinstance(buffer, int) or not 0 <= buffer < len(self.buffers):
            raise InputError(self.path, f"bufferViews[{index}] names buffer {buffer}, which does not exist")
        start, size = int(view.get("byteOffset", 0)), int(view.get("byteLength", 0))
        data = self.buffers[buffer][start : start + size]
        if len(data) != size:
            raise InputError(self.path, f"bufferViews[{index}] runs past the end of its buffer")
        return data

    def accessor(self, index: int) -> np.ndarray:
        acc = self._get("accessors", index)
        if "sparse" in acc:
            raise InputError(self.path, f"accessors[{index}] is sparse (not supported)")
        dtype = _COMPONENTS.get(acc.get("componentType"))
        width = _WIDTH.get(acc.get("type"))
        count = acc.get("count")
        if dtype is None or width is None or not isinstance(count, int) or count < 0:
            raise InputError(self.path, f"accessors[{index}]: unsupported type or count")
        if "bufferView" not in acc:
            return np.zeros((count, width), dtype=np.float64)
        view = self.view(acc["bufferView"])
        item = np.dtype(dtype).itemsize
        stride = int(self._get("bufferViews", acc["bufferView"]).get("byteStride", 0)) or width * item
        start = int(acc.get("byteOffset", 0))
        need = start + (count - 1) * stride + width * item if count else 0
        if need > len(view):
            raise InputError(self.path, f"accessors[{index}] runs past the end of its buffer view")
        rows = np.ndarray((count, width), dtype=np.dtype(dtype).newbyteorder("<"), buffer=view, offset=start,
                          strides=(stride, item)) if count else np.zeros((0, width), dtype)
        out = rows.astype(np.float64)
        if acc.get("normalized") and np.dtype(dtype).kind in "iu":
            out = out / float(np.iinfo(dtype).max)
        return out

    def image_file(self, index: int, workdir: Path) -> tuple[Path, str]:
        image = self._get("images", index)
        if "uri" in image and not str(image["uri"]).startswith("data:"):
            return self.path.parent / image["uri"], f"{self.path}: images[{index}] '{image['uri']}'"
        blob = self.view(image["bufferView"]) if "bufferView" in image else _uri_bytes(self.path, image.get("uri", ""))
        mime = image.get("mimeType") or (str(image.get("uri", "")).split(";", 1)[0][5:] or "image/png")
        target = workdir / f"image{index}{_MIME_SUFFIX.get(mime, '.png')}"
        target.write_bytes(blob)
        return target, f"{self.path}: images[{index}]"


def _node_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T  # column-major in the file
    x, y, z, w = node.get("rotation", (0.0, 0.0, 0.0, 1.0))
    rotation = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = rotation * np.asarray(node.get("scale", (1.0, 1.0, 1.0)), dtype=np.float64)
    m[:3, 3] = node.get("translation", (0.0, 0.0, 0.0))
    return m


def read_gltf(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(points (N, 3), faces (F, 3), colours (N, 3) uint8)`` of a glTF scan (see the module's docstring)."""
    from pipeline.formats.textures import read_texture, texture_colours

    try:
        return _read(path, read_texture, texture_colours)
    except InputError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, struct.error) as exc:
        raise InputError(path, f"cannot read glTF: {' '.join(str(exc).split()) or type(exc).__name__}") from None


def _read(path, read_texture, texture_colours):
    reader = _Reader(path)
    header = reader.header
    scenes = header.get("scenes") or [{"nodes": list(range(len(header.get("nodes", []))))}]
    scene = scenes[header.get("scene", 0)]
    points, faces, uvs, material_of = [], [], [], []
    stack = [(n, np.eye(4)) for n in reversed(scene.get("nodes", []))]
    while stack:
        index, parent = stack.pop()
        node = reader._get("nodes", index)
        world = parent @ _node_matrix(node)
        if "mesh" in node:
            for prim in reader._get("meshes", node["mesh"]).get("primitives", []):
                if prim.get("mode", _TRIANGLES) != _TRIANGLES:
                    continue
                attributes = prim.get("attributes", {})
                if "POSITION" not in attributes:
                    raise InputError(path, "a primitive has no POSITION")
                p = reader.accessor(attributes["POSITION"])[:, :3]
                base = sum(len(x) for x in points)
                f = (reader.accessor(prim["indices"]).astype(np.int64).reshape(-1, 3) if "indices" in prim
                     else np.arange(len(p) - len(p) % 3, dtype=np.int64).reshape(-1, 3))
                if len(f) and (f.min() < 0 or f.max() >= len(p)):
                    raise InputError(path, f"a primitive's indices are outside its {len(p)} vertices")
                uv = (reader.accessor(attributes["TEXCOORD_0"])[:, :2] if "TEXCOORD_0" in attributes
                      else np.full((len(p), 2), np.nan))
                points.append(p @ world[:3, :3].T + world[:3, 3])
                faces.append(f + base)
                uvs.append(np.c_[uv[:, 0], 1.0 - uv[:, 1]])  # glTF's origin is the image's top left
                material_of.append(np.full(len(f), prim.get("material", -1), dtype=np.int64))
        stack.extend((child, world) for child in reversed(node.get("children", [])))
    if not points:
        raise InputError(path, "the glTF file has no triangle meshes")
    point_array, face_array = np.vstack(points), np.vstack(faces)
    uv_array, materials = np.vstack(uvs), np.concatenate(material_of)
    textures, face_texture = [], np.full(len(face_array), -1, dtype=np.int64)
    with tempfile.TemporaryDirectory(prefix="posable-gltf-") as workdir:
        for m in np.unique(materials[materials >= 0]):
            pbr = reader._get("materials", int(m)).get("pbrMetallicRoughness", {})
            if "baseColorTexture" in pbr:
                texture = reader._get("textures", pbr["baseColorTexture"]["index"])
                file, where = reader.image_file(texture["source"], Path(workdir))
                textures.append(read_texture(file, where))
            else:  # a constant colour, linear in glTF
                linear = np.clip(np.asarray(pbr.get("baseColorFactor", (1, 1, 1, 1))[:3], dtype=np.float64), 0, 1)
                textures.append(255.0 * np.where(linear <= 0.0031308, 12.92 * linear,
                                                 1.055 * np.power(linear, 1 / 2.4) - 0.055))
            face_texture[materials == m] = len(textures) - 1
    if not textures:
        raise InputError(path, "the scan has no material with a base colour (needed to find the markers)")
    colours = texture_colours(len(point_array), face_array, uv_array[face_array], face_texture, textures)
    return point_array, face_array, colours
