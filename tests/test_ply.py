"""Binary PLY of range scans: exact round trips, reproducible bytes, typed errors for bad files."""

from __future__ import annotations

import numpy as np
import plyfile
import pytest

from pipeline.errors import InputError
from pipeline.formats.ply import read_ply, write_ply


def random_mesh(seed: int = 0, n: int = 5000, f: int = 9000):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3)) * [0.3, 0.8, 0.2] + [0.0, 1.2, 0.0]
    faces = rng.integers(0, n, size=(f, 3))  # unsorted, so any reordering would show
    colours = rng.integers(0, 256, size=(n, 3)).astype(np.uint8)
    return points, faces, colours


def test_round_trip_is_bit_exact_in_float32_and_keeps_order(tmp_path):
    points, faces, colours = random_mesh()
    path = tmp_path / "scan.ply"
    write_ply(path, points, faces, colours, comments=("scan arm_01", "scanner.pitch_vertical=0.002"))
    p, f, c, comments = read_ply(path)
    assert p.dtype == np.float64 and f.dtype == np.int64 and c.dtype == np.uint8
    assert p.tobytes() == points.astype(np.float32).astype(np.float64).tobytes()
    assert np.array_equal(f, faces)
    assert np.array_equal(c, colours)
    assert comments == ("scan arm_01", "scanner.pitch_vertical=0.002")
    # A float32 value survives a second round trip unchanged.
    write_ply(path, p, f, c, comments)
    assert read_ply(path)[0].tobytes() == p.tobytes()
    assert [x.name for x in tmp_path.iterdir()] == ["scan.ply"]  # no temporary file left behind


def test_same_input_same_bytes_and_the_header_is_the_documented_one(tmp_path):
    points, faces, colours = random_mesh(1, n=10, f=4)
    write_ply(tmp_path / "a.ply", points, faces, colours, ["posable virtual scanner"])
    write_ply(tmp_path / "b.ply", points, faces, colours, ["posable virtual scanner"])
    data = (tmp_path / "a.ply").read_bytes()
    assert data == (tmp_path / "b.ply").read_bytes()
    header = data[: data.index(b"end_header\n") + len(b"end_header\n")].decode("ascii")
    assert header == (
        "ply\nformat binary_little_endian 1.0\ncomment posable virtual scanner\n"
        "element vertex 10\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "element face 4\nproperty list uchar int vertex_indices\nend_header\n"
    )
    # 10 vertices of 15 bytes, 4 faces of 1 + 12 bytes.
    assert len(data) == len(header) + 10 * 15 + 4 * 13


def test_colourless_files_read_with_colours_none(tmp_path):
    points, faces, _ = random_mesh(2, n=100, f=50)
    write_ply(tmp_path / "plain.ply", points, faces, None)
    p, f, c, _ = read_ply(tmp_path / "plain.ply")
    assert c is None and np.array_equal(f, faces) and len(p) == 100
    # An ASCII file from another tool, with no faces at all.
    vertex = np.array([(0.0, 1.0, 2.0), (3.0, 4.0, 5.0)], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")], text=True).write(
        str(tmp_path / "pts.ply")
    )
    p, f, c, comments = read_ply(tmp_path / "pts.ply")
    assert np.array_equal(p, [[0, 1, 2], [3, 4, 5]]) and f.shape == (0, 3) and c is None and comments == ()


@pytest.mark.parametrize("cut", [0.5, 0.999, 0.02])
def test_truncated_files_raise_input_error_naming_the_file(tmp_path, cut):
    points, faces, colours = random_mesh(3, n=2000, f=3000)
    path = tmp_path / "scan.ply"
    write_ply(path, points, faces, colours)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * cut)])
    with pytest.raises(InputError) as err:
        read_ply(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize(
    "content",
    [b"", b"garbage\x00\xff" * 20, b"ply\nformat binary_little_endian 1.0\nelement vertex x\nend_header\n"],
)
def test_garbage_raises_input_error(tmp_path, content):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(InputError, match=r"bad\.ply"):
        read_ply(path)


def test_non_triangles_bad_indices_and_missing_files_are_input_errors(tmp_path):
    vertex = np.zeros(4, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    quad = np.empty(1, dtype=[("vertex_indices", "i4", (4,))])
    quad["vertex_indices"] = [0, 1, 2, 3]
    plyfile.PlyData(
        [plyfile.PlyElement.describe(vertex, "vertex"), plyfile.PlyElement.describe(quad, "face")]
    ).write(str(tmp_path / "quad.ply"))
    with pytest.raises(InputError, match="triangles"):
        read_ply(tmp_path / "quad.ply")

    tri = np.empty(1, dtype=[("vertex_indices", "i4", (3,))])
    tri["vertex_indices"] = [0, 1, 7]
    plyfile.PlyData(
        [plyfile.PlyElement.describe(vertex, "vertex"), plyfile.PlyElement.describe(tri, "face")]
    ).write(str(tmp_path / "index.ply"))
    with pytest.raises(InputError, match="outside"):
        read_ply(tmp_path / "index.ply")

    with pytest.raises(InputError, match="not found"):
        read_ply(tmp_path / "missing.ply")


def test_writer_rejects_bad_arrays_and_leaves_the_old_file(tmp_path):
    points, faces, colours = random_mesh(4, n=20, f=10)
    path = tmp_path / "scan.ply"
    write_ply(path, points, faces, colours)
    before = path.read_bytes()
    with pytest.raises(ValueError, match="colours"):
        write_ply(path, points, faces, colours.astype(np.int32))
    with pytest.raises(ValueError, match="faces"):
        write_ply(path, points, faces + 100, colours)
    with pytest.raises(ValueError, match="comments"):
        write_ply(path, points, faces, colours, ["two\nlines"])
    assert path.read_bytes() == before
