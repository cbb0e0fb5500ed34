"""Displacement atlases (pipeline.formats.exr): layout, USD st convention, bit-exact round trip, renderer copy."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenEXR
import OpenImageIO as oiio
import pytest

from pipeline import __version__
from pipeline.errors import InputError
from pipeline.formats.exr import (
    AtlasLayout,
    AtlasMeta,
    atlas_uv,
    face_corner_st,
    make_mipmapped,
    read_atlas,
    write_atlas,
)

FACES, LEVEL = 7, 3
SIZE = 2**LEVEL + 1
OIIOTOOL = Path(sys.executable).with_name("oiiotool")
META = AtlasMeta(scan="arm_017", level=LEVEL, pose={"elbow": [0.25, -1.5], "shoulder": [1.0, 0.0, 0.0, 0.0]})


def grids(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Distinct random displacements (so a texel identifies its sample) and a 0/1 coverage."""
    rng = np.random.default_rng(seed)
    displacement = rng.normal(0.0, 0.01, (FACES, SIZE, SIZE)).astype(np.float32)
    coverage = (rng.random((FACES, SIZE, SIZE)) < 0.8).astype(np.float32)
    return displacement, coverage


def raw_channels(path: Path) -> dict[str, np.ndarray]:
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        return {name: np.asarray(ch.pixels) for name, ch in exr.channels().items()}


def sha1(path: Path) -> str:
    return hashlib.sha1(path.read_bytes()).hexdigest()


@pytest.fixture()
def atlas(tmp_path: Path) -> Path:
    path = tmp_path / "displacement" / "arm_017.exr"
    write_atlas(path, *grids(), META)
    return path


def test_round_trip_is_bit_exact(atlas: Path, tmp_path: Path) -> None:
    displacement, coverage = grids()
    displacement[0, 0, :4] = [-0.0, 1e-45, 3.0e38, -7.5e-3]  # signed zero, subnormal, huge
    write_atlas(atlas, displacement, coverage, META)
    d, c, meta = read_atlas(atlas)
    assert d.dtype == np.float32 and c.dtype == np.float32
    np.testing.assert_array_equal(d.view(np.uint32), displacement.view(np.uint32))
    np.testing.assert_array_equal(c.view(np.uint32), coverage.view(np.uint32))
    assert meta == AtlasMeta(scan="arm_017", level=LEVEL, pose=META.pose, gutter=2, posable_version=__version__)
    # Same input, same bytes; and no temporary files left beside the atlas.
    again = tmp_path / "again.exr"
    write_atlas(again, displacement, coverage, META)
    assert sha1(again) == sha1(atlas)
    assert sorted(p.name for p in atlas.parent.iterdir()) == ["arm_017.exr"]


def test_layout_is_a_near_square_grid_of_tiles_with_gutters() -> None:
    for faces, shape in [(1, (1, 1)), (2, (2, 1)), (5, (3, 2)), (9, (3, 3)), (65, (9, 8))]:
        layout = AtlasLayout(faces, 5)
        assert (layout.columns, layout.rows) == shape
    layout = AtlasLayout(65, 5, gutter=2)
    assert (layout.tile_size, layout.cell_size, layout.width, layout.height) == (33, 37, 333, 296)
    with pytest.raises(ValueError, match="gutter"):
        AtlasLayout(3, 2, gutter=0)


def test_gutters_repeat_the_tile_borders(atlas: Path) -> None:
    displacement, coverage = grids()
    layout = AtlasLayout(FACES, LEVEL)
    g, c = layout.gutter, layout.cell_size
    for name, values in raw_channels(atlas).items():
        expected = displacement if name == "displacement" else coverage
        assert values.shape == (layout.height, layout.width)
        for f in range(layout.rows * layout.columns):
            row, col = divmod(f, layout.columns)
            cell = values[row * c : (row + 1) * c, col * c : (col + 1) * c]
            if f >= FACES:
                assert (cell == 0).all()  # unused cells
                continue
            tile = cell[g:-g, g:-g]
            np.testing.assert_array_equal(cell, np.pad(tile, g, mode="edge"))
            # The tile itself is the face's grid, u to the right and v upwards.
            np.testing.assert_array_equal(tile[-1, :], expected[f, :, 0])  # bottom row: v = 0
            np.testing.assert_array_equal(tile[:, 0], expected[f, 0, ::-1])  # left column: u = 0


def test_oiiotool_lists_both_channels(atlas: Path) -> None:
    info = subprocess.run([str(OIIOTOOL), "--info", "-v", str(atlas)], capture_output=True, text=True, check=True)
    assert "channel list: coverage, displacement" in info.stdout
    assert "2 channel, float openexr" in info.stdout
    assert 'posable:scan: "arm_017"' in info.stdout
    assert "posable:level: 3" in info.stdout


def test_non_finite_values_never_reach_a_texture(tmp_path: Path) -> None:
    displacement, coverage = grids()
    path = tmp_path / "bad.exr"
    for bad in (np.nan, np.inf, -np.inf):
        d = displacement.copy()
        d[2, 3, 4] = bad
        with pytest.raises(ValueError, match="face 2, sample \\(3, 4\\)"):
            write_atlas(path, d, coverage, META)
    with pytest.raises(ValueError, match="non-finite"):
        write_atlas(path, displacement.astype(np.float64) * 1e300, coverage, META)  # overflows float32
    with pytest.raises(ValueError, match="coverage"):
        write_atlas(path, displacement, coverage * 2, META)
    with pytest.raises(ValueError, match="level 4 needs 17"):
        write_atlas(path, displacement, coverage, AtlasMeta("x", 4))
    with pytest.raises(ValueError, match="pose"):
        write_atlas(path, displacement, coverage, AtlasMeta("x", LEVEL, pose={"a": float("nan")}))
    assert not path.exists()


def test_st_of_every_sample_is_its_texel_centre(atlas: Path) -> None:
    displacement, _ = grids()
    layout = AtlasLayout(FACES, LEVEL)
    image = raw_channels(atlas)["displacement"]
    f, i, j = np.meshgrid(np.arange(FACES), np.arange(SIZE), np.arange(SIZE), indexing="ij")
    s, t = atlas_uv(f, i / (SIZE - 1), j / (SIZE - 1), layout)
    # USD: t = 0 at the bottom of the image; image row 0 is the top.
    x = s * layout.width - 0.5
    y = (1.0 - t) * layout.height - 0.5
    np.testing.assert_allclose(x, np.round(x), atol=1e-9)
    np.testing.assert_allclose(y, np.round(y), atol=1e-9)
    np.testing.assert_array_equal(image[np.round(y).astype(int), np.round(x).astype(int)], displacement)
    # The cage's faceVarying corner st, bilinear in (u, v) as faceVaryingLinearInterpolation = "all" makes
    # it, land on the same texel centres.
    corners = face_corner_st(layout)
    assert corners.shape == (FACES, 4, 2)
    u, v = (i / (SIZE - 1))[..., None], (j / (SIZE - 1))[..., None]
    c = corners[:, None, None]
    bilinear = (1 - u) * (1 - v) * c[..., 0, :] + u * (1 - v) * c[..., 1, :] + u * v * c[..., 2, :] \
        + (1 - u) * v * c[..., 3, :]
    np.testing.assert_allclose(bilinear, np.stack([s, t], axis=-1), atol=1e-12)
    with pytest.raises(ValueError, match="face"):
        atlas_uv(FACES, 0.5, 0.5, layout)


def test_mipmapped_copy_is_tiled_and_samples_right(atlas: Path, tmp_path: Path) -> None:
    texture = tmp_path / "textures" / "arm_017.tx.exr"
    make_mipmapped(atlas, texture)
    buf = oiio.ImageBuf(str(texture))
    spec = buf.spec()
    assert spec.tile_width == 64 and spec.tile_height == 64
    assert buf.nmiplevels >= 4
    assert spec.channelnames == ("Y",)
    assert spec.getattribute("posable:scan") == "arm_017"
    assert spec.getattribute("wrapmodes") == "clamp,clamp"
    info = subprocess.run([str(OIIOTOOL), "--info", "-v", str(texture)], capture_output=True, text=True, check=True)
    assert "MIP-map levels: 39x39 19x19 9x9 4x4 2x2 1x1" in info.stdout
    again = tmp_path / "again.tx.exr"
    make_mipmapped(atlas, again)
    assert sha1(again) == sha1(texture)

    # A renderer's view: OpenImageIO's texture system, bilinear at MIP level 0. OIIO's t runs down the image,
    # USD's up, so t_oiio = 1 - t_usd.
    displacement, _ = grids()
    layout = AtlasLayout(FACES, LEVEL)
    system = oiio.TextureSystem(False)
    option = oiio.TextureOpt()
    option.interpmode = oiio.InterpMode.Bilinear
    option.mipmode = oiio.MipMode.NoMIP

    def lookup(s: float, t: float) -> float:
        return system.texture(str(texture), option, s, 1.0 - t, 0.0, 0.0, 0.0, 0.0, 1)[0]

    for f in range(FACES):
        for i, j in [(0, 0), (SIZE - 1, 3), (4, SIZE - 1), (5, 6)]:
            s, t = atlas_uv(f, i / (SIZE - 1), j / (SIZE - 1), layout)
            assert lookup(float(s), float(t)) == pytest.approx(float(displacement[f, i, j]), abs=1e-7)
        # Up to one texel outside the tile's outer sample centres reads the border, never the next tile.
        for i, j, ds, dt in [(0, 4, -1, 0), (SIZE - 1, 4, 1, 0), (4, 0, 0, -1), (4, SIZE - 1, 0, 1)]:
            s, t = atlas_uv(f, i / (SIZE - 1), j / (SIZE - 1), layout)
            shifted = lookup(float(s) + 0.95 * ds / layout.width, float(t) + 0.95 * dt / layout.height)
            assert shifted == pytest.approx(float(displacement[f, i, j]), abs=1e-7)
    system.close(str(texture))  # release the file handle before tmp_path goes


def test_bad_files_are_input_errors(tmp_path: Path, atlas: Path) -> None:
    garbage = tmp_path / "garbage.exr"
    garbage.write_bytes(b"not an image at all")
    truncated = tmp_path / "truncated.exr"
    truncated.write_bytes(atlas.read_bytes()[:400])
    plain = tmp_path / "plain.exr"
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"Z": np.zeros((4, 4), np.float32)}).write(str(plain))
    for path, reason in [(tmp_path / "missing.exr", "no such"), (garbage, "not a readable OpenEXR"),
                         (truncated, "OpenEXR"), (plain, "posable:format")]:
        with pytest.raises(InputError, match=reason) as err:
            read_atlas(path)
        assert err.value.where == str(path)

    layout = AtlasLayout(FACES, LEVEL)
    with OpenEXR.File(str(atlas), separate_channels=True) as exr:
        header = dict(exr.header())
        channels = {name: np.asarray(ch.pixels) for name, ch in exr.channels().items()}
    header = {k: v for k, v in header.items() if k.startswith("posable:") or k in ("compression", "type")}

    def tampered(name: str, head: dict, chans: dict) -> Path:
        path = tmp_path / f"{name}.exr"
        OpenEXR.File(head, chans).write(str(path))
        return path

    cases = [
        (tampered("columns", {**header, "posable:tileColumns": 4}, channels), "tileColumns"),
        (tampered("format", {**header, "posable:format": 99}, channels), "format 99"),
        (tampered("nochannel", header, {"displacement": channels["displacement"]}), "'coverage' missing"),
        (tampered("nan", header, {**channels, "coverage": np.full((layout.height, layout.width), np.nan,
                                                                   np.float32)}), "NaN"),
        (tampered("pose", {**header, "posable:pose": "{oops"}, channels), "not JSON"),
    ]
    for path, reason in cases:
        with pytest.raises(InputError, match=reason):
            read_atlas(path)
    with pytest.raises(InputError, match="no such"):
        make_mipmapped(tmp_path / "missing.exr", tmp_path / "out.exr")
    assert not (tmp_path / "out.exr").exists()
