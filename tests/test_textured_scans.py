"""Textured scans (OBJ + MTL + image, PLY with texcoords, GLB): colours sampled at the vertices, the marker stage
unchanged (pipeline/formats/textures.py, pipeline/formats/meshes.py; docs/design.md, "Textured scans").

The virtual session's PLY scans carry vertex colours; here they are rewritten as textured files whose texture
reproduces those colours at every face corner (each triangle its own 4 x 4 texel cell, one 2 x 2 block a corner,
so a bilinear sample at the block's first texel centre sees that colour only: :mod:`pipeline.synth.textured`, which
``posable synth --export studio`` writes with), and read back."""

from __future__ import annotations

import json
import shutil
import struct
import tomllib

import numpy as np
import pytest
import tomli_w

from pipeline.errors import InputError
from pipeline.formats.meshes import read_scan_mesh
from pipeline.formats.ply import read_ply
from pipeline.synth.textured import atlas, write_textured_obj


def _write_image(path, pixels: np.ndarray) -> None:
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(str(path))
    dtype = oiio.FLOAT if pixels.dtype.kind == "f" else oiio.UINT8
    assert out.open(str(path), oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], dtype))
    assert out.write_image(np.ascontiguousarray(pixels))
    out.close()


@pytest.fixture(scope="module")
def reference(small_session):
    points, faces, colours, _ = read_ply(small_session / "scans" / "reference.ply")
    return np.asarray(points, np.float64), np.asarray(faces, np.int64), np.asarray(colours, np.uint8)


def test_obj_with_uv_atlas_reproduces_the_vertex_colours(reference, tmp_path):
    points, faces, colours = reference
    write_textured_obj(tmp_path / "scan.obj", points, faces, colours, materials=2)
    mesh = read_scan_mesh(tmp_path / "scan.obj")
    np.testing.assert_allclose(mesh.points, points, atol=1e-6)
    in_file = np.concatenate([np.flatnonzero(np.arange(len(faces)) % 2 == m) for m in range(2)])
    np.testing.assert_array_equal(mesh.faces, faces[in_file])  # the file's order: material by material
    used = np.unique(faces)
    diff = np.abs(mesh.colours[used].astype(int) - colours[used].astype(int))
    assert diff.max() <= 1, diff.max()


def test_missing_texture_names_the_mtl_and_the_texture(tmp_path):
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    faces = np.array([[0, 1, 2]])
    write_textured_obj(tmp_path / "s.obj", points, faces, np.full((3, 3), 100, np.uint8))
    (tmp_path / "s_0.png").unlink()
    with pytest.raises(InputError) as err:
        read_scan_mesh(tmp_path / "s.obj")
    assert "s.mtl:3" in str(err.value) and "s_0.png" in str(err.value) and "not found" in str(err.value)
    (tmp_path / "s.mtl").unlink()
    with pytest.raises(InputError, match=r"s.obj:1: material library 's.mtl' not found"):
        read_scan_mesh(tmp_path / "s.obj")


def test_ply_with_vertex_and_corner_texcoords(reference, tmp_path):
    import plyfile

    points, faces, colours = reference
    image, uv = atlas(faces, colours)
    _write_image(tmp_path / "skin.png", image)
    vertex = np.empty(len(points), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    for i, axis in enumerate("xyz"):
        vertex[axis] = points[:, i]
    face = np.empty(len(faces), dtype=[("vertex_indices", "i4", (3,)), ("texcoord", "f4", (6,))])
    face["vertex_indices"] = faces
    face["texcoord"] = uv.reshape(-1, 6)
    data = plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex"), plyfile.PlyElement.describe(face, "face")],
                           comments=["TextureFile skin.png"])
    data.write(str(tmp_path / "corners.ply"))
    mesh = read_scan_mesh(tmp_path / "corners.ply")
    np.testing.assert_array_equal(mesh.faces, faces)
    used = np.unique(faces)
    assert np.abs(mesh.colours[used].astype(int) - colours[used].astype(int)).max() <= 1

    # per-vertex s, t: a 2 x 2 texture, each vertex at one texel's centre; an EXR, linear, encoded to sRGB
    small = np.array([[0, 0, 0], [0.5, 0, 0], [0, 0.5, 0], [0.5, 0.5, 0.1]])
    st = np.array([[0.25, 0.75], [0.75, 0.75], [0.25, 0.25], [0.75, 0.25]])
    vertex = np.empty(4, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("s", "f4"), ("t", "f4")])
    for i, axis in enumerate("xyz"):
        vertex[axis] = small[:, i]
    vertex["s"], vertex["t"] = st[:, 0], st[:, 1]
    face = np.empty(2, dtype=[("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = [[0, 1, 2], [1, 3, 2]]
    linear = np.array([[[1.0, 0, 0], [0, 1.0, 0]], [[0, 0, 1.0], [0.2, 0.2, 0.2]]], np.float32)
    _write_image(tmp_path / "skin.exr", linear)
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex"), plyfile.PlyElement.describe(face, "face")],
                    text=True, comments=["TextureFile skin.exr"]).write(str(tmp_path / "st.ply"))
    mesh = read_scan_mesh(tmp_path / "st.ply")
    np.testing.assert_array_equal(mesh.colours, [[255, 0, 0], [0, 255, 0], [0, 0, 255], [124, 124, 124]])


def test_markers_on_textured_obj_scans_match_the_ply_session(small_session, tmp_path):
    from pipeline.builder import build
    from pipeline.usd.markers import read_markers

    session = tmp_path / "session"
    shutil.copytree(small_session, session)
    doc = tomllib.loads((session / "session.toml").read_text())
    for scan in doc["scans"]:
        ply = session / scan["file"]
        points, faces, colours, _ = read_ply(ply)
        write_textured_obj(ply.with_suffix(".obj"), np.asarray(points, np.float64), np.asarray(faces), colours)
        ply.unlink()
        scan["file"] = scan["file"].replace(".ply", ".obj")
    (session / "session.toml").write_text(tomli_w.dumps(doc))
    build(small_session, tmp_path / "ply_asset", stages=("ingest", "markers"))
    build(session, tmp_path / "obj_asset", stages=("ingest", "markers"))
    for scan in doc["scans"]:
        name = scan["name"]
        ply = read_markers(tmp_path / "ply_asset" / "scans" / f"{name}.markers.usda")
        obj = read_markers(tmp_path / "obj_asset" / "scans" / f"{name}.markers.usda")
        assert len(obj) == len(ply) and len(ply) > 0
        assert [(r.label, r.status) for r in obj] == [(r.label, r.status) for r in ply]
        gap = np.linalg.norm(np.array([r.position for r in obj]) - np.array([r.position for r in ply]), axis=1)
        assert gap.max() < 0.5e-3, (name, gap.max())


def _glb(path, primitives, image_bytes: bytes) -> None:
    """A GLB: one node per ``(points, faces, uv (glTF convention), translation)`` primitive, one material
    with ``image_bytes`` (a PNG) as its base-colour texture, all in the BIN chunk."""
    blob, views, accessors, nodes, meshes = b"", [], [], [], []

    def add(array, component, kind):
        nonlocal blob
        data = np.ascontiguousarray(array).tobytes()
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)})
        blob += data + b"\0" * (-len(data) % 4)
        accessors.append({"bufferView": len(views) - 1, "componentType": component, "count": len(array),
                          "type": kind})
        return len(accessors) - 1

    for points, faces, uv, translation in primitives:
        position = add(points.astype(np.float32), 5126, "VEC3")
        accessors[-1].update(min=points.min(axis=0).tolist(), max=points.max(axis=0).tolist())
        texcoord = add(uv.astype(np.float32), 5126, "VEC2")
        indices = add(faces.astype(np.uint32).ravel(), 5125, "SCALAR")
        meshes.append({"primitives": [{"attributes": {"POSITION": position, "TEXCOORD_0": texcoord},
                                       "indices": indices, "material": 0}]})
        nodes.append({"mesh": len(meshes) - 1, "translation": list(translation)})
    views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(image_bytes)})
    blob += image_bytes + b"\0" * (-len(image_bytes) % 4)
    header = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": list(range(len(nodes)))}],
              "nodes": nodes, "meshes": meshes, "accessors": accessors, "bufferViews": views,
              "buffers": [{"byteLength": len(blob)}],
              "images": [{"bufferView": len(views) - 1, "mimeType": "image/png"}],
              "textures": [{"source": 0}], "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]}
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<I4s", len(text), b"JSON") + text + struct.pack("<I4s", len(blob), b"BIN\0") + blob
    path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)


def test_glb_with_base_colour_texture(reference, tmp_path):
    points, faces, colours = reference
    keep = faces[:2000]
    used, inverse = np.unique(keep, return_inverse=True)
    p, f = points[used], inverse.reshape(-1, 3)
    # vertices split at every UV seam, as glTF has them: one vertex per face corner
    corner_points = p[f].reshape(-1, 3)
    corner_faces = np.arange(3 * len(f)).reshape(-1, 3)
    image, uv = atlas(f, colours[used])
    _write_image(tmp_path / "skin.png", image)
    gl_uv = np.c_[uv.reshape(-1, 2)[:, 0], 1.0 - uv.reshape(-1, 2)[:, 1]]  # glTF: v down from the top
    half = 3 * (len(f) // 2)
    _glb(tmp_path / "scan.glb", [(corner_points[:half], corner_faces[: half // 3], gl_uv[:half], (0, 0, 0)),
                                 (corner_points[half:], corner_faces[half // 3 :] - half, gl_uv[half:], (0, 1, 0))],
         (tmp_path / "skin.png").read_bytes())
    mesh = read_scan_mesh(tmp_path / "scan.glb")
    expected = corner_points.copy()
    expected[half:, 1] += 1.0  # the second node's translation
    np.testing.assert_allclose(mesh.points, expected, atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, corner_faces)
    want = colours[used][f].reshape(-1, 3).astype(int)
    assert np.abs(mesh.colours.astype(int) - want).max() <= 1
    (tmp_path / "bad.glb").write_bytes((tmp_path / "scan.glb").read_bytes()[:-100])
    with pytest.raises(InputError, match=r"bad\.glb: the file is cut off"):
        read_scan_mesh(tmp_path / "bad.glb")


def test_damaged_texture_and_unknown_material_are_input_errors(tmp_path):
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    faces = np.array([[0, 1, 2]])
    write_textured_obj(tmp_path / "s.obj", points, faces, np.full((3, 3), 100, np.uint8))
    mesh = read_scan_mesh(tmp_path / "s.obj")
    np.testing.assert_array_equal(mesh.colours, np.full((3, 3), 100))
    (tmp_path / "s_0.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    with pytest.raises(InputError, match=r"s_0\.png: cannot read texture"):
        read_scan_mesh(tmp_path / "s.obj")
    text = (tmp_path / "s.obj").read_text().replace("usemtl skin0", "usemtl nosuch")
    (tmp_path / "s.obj").write_text(text)
    with pytest.raises(InputError, match=r"s\.obj:\d+: material 'nosuch' is not in the material library"):
        read_scan_mesh(tmp_path / "s.obj")
