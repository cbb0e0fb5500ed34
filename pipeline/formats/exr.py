"""Displacement atlases: one OpenEXR image per example, one tile per control face.

The displace stage writes one per example scan, ``displacement/<scan>.exr``, and compose one per pose
(docs/design.md, "Stages and the asset folder").

Layout (:class:`AtlasLayout`). Control face ``f`` at level ``L`` carries ``S x S`` samples, ``S = 2^L + 1``
(:meth:`pipeline.core.subdivision.Subdivision.face_grids`: ``grid[f, i, j]`` at ``(u, v) = (i, j) / 2^L``). Its
tile is the ``S x S`` samples, one texel each, framed by ``gutter`` texels on every side that repeat the tile's
border (edge-replicated, corners included), so a bilinear lookup anywhere between the tile's outer sample
centres reads only that tile. Tiles sit in cells of ``C = S + 2 * gutter`` texels on a near-square grid of
``columns = ceil(sqrt(F))`` by ``rows = ceil(F / columns)`` cells, face ``f`` in column ``f % columns`` and row
``f // columns`` counted from the top of the image; unused cells are zero. Inside a tile ``u`` runs to the right
and ``v`` upwards, as ``s`` and ``t`` do, so a tile reads the right way round in an image viewer.

Texture coordinates follow USD: st ``(0, 0)`` is the lower-left corner of the image as displayed, while image
(OpenEXR, OpenImageIO, numpy) row 0 is the top row; so the sample at texel column ``x`` and image row ``y`` has
``st = ((x + 0.5) / W, 1 - (y + 0.5) / H)`` (docs/design.md, "USD facts posable relies on"). :func:`atlas_uv`
maps ``(face, u, v)`` to that st, and :func:`face_corner_st` gives the four corner st of every control face, for
authoring ``primvars:st`` (faceVarying, ``faceVaryingLinearInterpolation = "all"``) on the cage: st is then
bilinear in each face's ``(u, v)``, so at every level-``L`` vertex the renderer samples exactly that sample's
texel centre.

File (:func:`write_atlas`, :func:`read_atlas`): a single-part scanline OpenEXR, ZIP (lossless), float32
channels ``displacement`` (metres along the limit normal; 0 is on the template) and ``coverage`` (1 measured,
0 filled by the thin plate), and header attributes ``posable:*`` (format, version, level, tileSize, gutter,
tileColumns, tileRows, faceCount, scan, pose as JSON). Values round-trip bit-exactly. No NaN or infinity is
ever written: a texture filter would spread it.

Renderer copy (:func:`make_mipmapped`): OpenImageIO's texture maker writes a tiled, MIP-mapped OpenEXR that
holds the displacement alone, in a channel named ``Y``. OpenEXR stores channels sorted by name, so in the
atlas ``coverage`` is channel 0 and would be what a shader's ``outputs:r`` reads; and USD's Hio EXR reader maps
channels to r/g/b/a by name (``R``/``red``, ``Y`` as luminance, ...) and fills an unrecognised name with zeros.
A single ``Y`` channel is read as ``r`` (UsdUVTexture repeats one channel into r, g, b) by Hio, OpenImageIO and
every renderer. Gutters protect bilinear lookups at MIP level 0 only (coarser levels average neighbouring
tiles); Storm and per-vertex displacement evaluate level 0.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import OpenEXR
import OpenImageIO as oiio
from numpy.typing import ArrayLike, NDArray

from pipeline import __version__
from pipeline.asset import atomic_path
from pipeline.errors import InputError

EXR_FORMAT = 1
"""Version of the atlas layout and header; bumped when either changes."""

DEFAULT_GUTTER = 2
"""Texels of border copies around each tile: one suffices for bilinear filtering at level 0, two also cover a
renderer's half-texel rounding and a first MIP level's 2x2 box."""

CHANNELS = ("displacement", "coverage")

MAX_LEVEL = 16
"""The finest subdivision level an atlas may declare (65,537 samples a tile side; posable writes 3 to 6)."""

# Renderer copies get a fixed DateTime: make_texture stamps the current time otherwise, and the same atlas
# must give the same bytes (docs/design.md, "Conventions"). The date is the one arrays.py stamps into .npz entries.
_FIXED_DATETIME = "1980:01:01 00:00:00"

_ATTRS: dict[str, type] = {
    "posable:format": int,
    "posable:version": str,
    "posable:level": int,
    "posable:tileSize": int,
    "posable:gutter": int,
    "posable:tileColumns": int,
    "posable:tileRows": int,
    "posable:faceCount": int,
    "posable:scan": str,
    "posable:pose": str,
}


@dataclass(frozen=True)
class AtlasLayout:
    """Where each control face's tile lies in the atlas (module docstring); all sizes in texels.

    Parameters
    ----------
    face_count : number of control faces ``F`` (tiles), >= 1.
    level : subdivision level ``L`` of the samples, >= 0; a tile has ``tile_size = 2^L + 1`` samples a side.
    gutter : texels of border copies on each side of a tile, >= 1.
    """

    face_count: int
    level: int
    gutter: int = DEFAULT_GUTTER

    def __post_init__(self) -> None:
        for name, low in (("face_count", 1), ("level", 0), ("gutter", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
            object.__setattr__(self, name, int(value))

    @property
    def tile_size(self) -> int:
        """``S = 2^L + 1`` samples along a tile's side."""
        return 2**self.level + 1

    @property
    def cell_size(self) -> int:
        """``S + 2 * gutter`` texels along a cell's side."""
        return self.tile_size + 2 * self.gutter

    @property
    def columns(self) -> int:
        return math.isqrt(self.face_count - 1) + 1  # ceil(sqrt(F)) without floating point

    @property
    def rows(self) -> int:
        return -(-self.face_count // self.columns)

    @property
    def width(self) -> int:
        return self.columns * self.cell_size

    @property
    def height(self) -> int:
        return self.rows * self.cell_size

    def sample_texel(self, face: ArrayLike, i: ArrayLike, j: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Texel column ``x`` and image row ``y`` (row 0 at the top) of sample ``grid[face, i, j]``; broadcast."""
        f = np.asarray(face, dtype=np.int64)
        if f.size and (f.min() < 0 or f.max() >= self.face_count):
            raise ValueError(f"face: expected indices in [0, {self.face_count}), got {f.min()}..{f.max()}")
        last = self.tile_size - 1
        x = (f % self.columns) * self.cell_size + self.gutter + np.asarray(i, dtype=np.int64)
        y = (f // self.columns) * self.cell_size + self.gutter + last - np.asarray(j, dtype=np.int64)
        return x, y

    def pack(self, grids: NDArray[np.float32]) -> NDArray[np.float32]:
        """(F, S, S) sample grids -> (height, width) image with gutters; unused cells 0."""
        c, g = self.cell_size, self.gutter
        # Tile texel (row a, column b) holds grid[f, b, S-1-a]: u to the right, v upwards.
        tiles = np.pad(np.flip(np.swapaxes(grids, 1, 2), axis=1), ((0, 0), (g, g), (g, g)), mode="edge")
        cells = np.zeros((self.rows * self.columns, c, c), dtype=np.float32)
        cells[: self.face_count] = tiles
        return cells.reshape(self.rows, self.columns, c, c).swapaxes(1, 2).reshape(self.height, self.width)

    def unpack(self, image: NDArray[np.float32]) -> NDArray[np.float32]:
        """(height, width) image -> (F, S, S) sample grids (the inverse of :meth:`pack` without gutters)."""
        s, c, g = self.tile_size, self.cell_size, self.gutter
        cells = image.reshape(self.rows, c, self.columns, c).swapaxes(1, 2).reshape(-1, c, c)[: self.face_count]
        tiles = cells[:, g : g + s, g : g + s]
        return np.ascontiguousarray(np.swapaxes(np.flip(tiles, axis=1), 1, 2))


@dataclass(frozen=True)
class AtlasMeta:
    """What an atlas says about itself besides its layout.

    ``scan``: the example's scan name; ``level``: ``L``; ``pose``: any JSON value (typically joint name ->
    rotation), stored as sorted-key JSON; ``gutter``: texels (:data:`DEFAULT_GUTTER`); ``posable_version``: the
    writer's version (what :func:`read_atlas` found in the file; :func:`write_atlas` always writes its own).
    """

    scan: str
    level: int
    pose: Any = None
    gutter: int = DEFAULT_GUTTER
    posable_version: str = __version__


def atlas_uv(
    face: ArrayLike, u: ArrayLike, v: ArrayLike, layout: AtlasLayout
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """USD texture coordinates of parameter ``(u, v)`` of control face ``face``; arrays broadcast.

    ``u, v`` in [0, 1] (the face's ptex parameters, as :meth:`Subdivision.face_grids`); returns ``(s, t)``
    float64 with st (0, 0) at the image's lower-left. At ``(u, v) = (i, j) / 2^L`` this is the centre of the
    texel holding sample ``grid[face, i, j]``; in between it is affine in ``(u, v)``, so it stays inside the tile.
    """
    uu = np.asarray(u, dtype=np.float64)
    vv = np.asarray(v, dtype=np.float64)
    if ((uu < 0) | (uu > 1) | (vv < 0) | (vv > 1) | np.isnan(uu) | np.isnan(vv)).any():
        raise ValueError("u, v: expected values in [0, 1]")
    x0, y0 = layout.sample_texel(face, 0, 0)  # texel of (u, v) = (0, 0); y0 is its image row
    last = layout.tile_size - 1
    s = (x0 + uu * last + 0.5) / layout.width
    t = 1.0 - (y0 - vv * last + 0.5) / layout.height
    return s, t


def face_corner_st(layout: AtlasLayout) -> NDArray[np.float64]:
    """(F, 4, 2) float64 st of each control face's corners 0..3, in the face's vertex order.

    Corner ``k`` of face ``f`` is at ``(u, v) = (0, 0), (1, 0), (1, 1), (0, 1)`` (``grid[f, 0, 0]``,
    ``grid[f, -1, 0]``, ``grid[f, -1, -1]``, ``grid[f, 0, -1]``): the centres of the tile's corner samples. Flatten
    to ``(4 F, 2)`` for a faceVarying ``primvars:st`` of an all-quad cage.
    """
    faces = np.arange(layout.face_count)[:, None]
    u = np.array([[0.0, 1.0, 1.0, 0.0]])
    v = np.array([[0.0, 0.0, 1.0, 1.0]])
    s, t = atlas_uv(faces, u, v, layout)
    return np.stack([s, t], axis=-1)


def _grids(name: str, value: ArrayLike) -> NDArray[np.float32]:
    a = np.asarray(value)
    numeric = np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_
    if a.ndim != 3 or a.shape[1] != a.shape[2] or a.shape[0] == 0 or not numeric:
        raise ValueError(f"{name}: expected a numeric (F, S, S) array, got shape {a.shape} dtype {a.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):  # out-of-range values become inf, caught below
        a32 = a.astype(np.float32)
    if not np.isfinite(a32).all():
        bad = np.argwhere(~np.isfinite(a32))[0]
        raise ValueError(f"{name}: non-finite value {a[tuple(bad)]} at face {bad[0]}, sample ({bad[1]}, {bad[2]}); "
                         "no NaN or infinity may reach a texture")
    return a32


def write_atlas(path: str | os.PathLike[str], displacement: ArrayLike, coverage: ArrayLike, meta: AtlasMeta) -> None:
    """Write one example's atlas to ``path`` (an OpenEXR file), atomically.

    Parameters
    ----------
    displacement : (F, S, S) float, metres; ``displacement[f, i, j]`` at ``(u, v) = (i, j) / 2^L`` of control
        face ``f`` (index with :meth:`Subdivision.face_grids`); stored as float32.
    coverage : (F, S, S) float in [0, 1] (1 measured, 0 filled), or bool.
    meta : :class:`AtlasMeta`; ``S`` must be ``2^meta.level + 1``.

    Raises ``ValueError`` for wrong shapes, a NaN or infinity, coverage outside [0, 1], or a pose that JSON
    cannot hold; ``OSError`` if the file cannot be written.
    """
    d = _grids("displacement", displacement)
    c = _grids("coverage", coverage)
    if c.shape != d.shape:
        raise ValueError(f"coverage: expected the shape of displacement {d.shape}, got {c.shape}")
    if ((c < 0) | (c > 1)).any():
        raise ValueError("coverage: values must lie in [0, 1]")
    layout = AtlasLayout(d.shape[0], meta.level, meta.gutter)
    if d.shape[1] != layout.tile_size:
        raise ValueError(f"displacement: level {meta.level} needs {layout.tile_size} x {layout.tile_size} samples "
                         f"per face, got {d.shape[1]} x {d.shape[2]}")
    if not isinstance(meta.scan, str):
        raise ValueError(f"meta.scan: expected a string, got {meta.scan!r}")
    try:
        pose = json.dumps(meta.pose, sort_keys=True, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError) as err:
        raise ValueError(f"meta.pose: not representable as JSON ({err})") from None
    header: dict[str, Any] = {
        "compression": OpenEXR.ZIP_COMPRESSION,
        "type": OpenEXR.scanlineimage,
        "posable:format": EXR_FORMAT,
        "posable:version": __version__,
        "posable:level": layout.level,
        "posable:tileSize": layout.tile_size,
        "posable:gutter": layout.gutter,
        "posable:tileColumns": layout.columns,
        "posable:tileRows": layout.rows,
        "posable:faceCount": layout.face_count,
        "posable:scan": meta.scan,
        "posable:pose": pose,
    }
    channels = {"displacement": layout.pack(d), "coverage": layout.pack(c)}
    with atomic_path(path) as tmp:
        try:
            OpenEXR.File(header, channels).write(str(tmp))
        except RuntimeError as err:
            raise OSError(f"{path}: cannot write OpenEXR: {err}") from None


def _read(path: str | os.PathLike[str]) -> tuple[dict[str, Any], AtlasLayout, dict[str, NDArray[np.float32]]]:
    """Header, layout and full (height, width) channel images of an atlas; InputError for anything wrong."""
    where = Path(path)
    if not where.is_file():
        raise InputError(where, "no such displacement atlas")
    try:
        with OpenEXR.File(str(where), separate_channels=True) as exr:
            header = dict(exr.header())
            images = {name: np.asarray(ch.pixels) for name, ch in exr.channels().items()}
    except (RuntimeError, ValueError, OSError) as err:  # ValueError: a damaged header (bad UTF-8, no parts)
        raise InputError(where, f"not a readable OpenEXR file ({err})") from None
    for key, kind in _ATTRS.items():
        if not isinstance(header.get(key), kind):
            raise InputError(where, f"header attribute {key} missing or not {kind.__name__} "
                                    "(not a posable displacement atlas?)")
    if header["posable:format"] != EXR_FORMAT:
        raise InputError(where, f"atlas format {header['posable:format']}, this posable reads format {EXR_FORMAT}")
    if not 0 <= header["posable:level"] <= MAX_LEVEL:  # 2^level must not be computed for a damaged level
        raise InputError(where, f"header attribute posable:level is {header['posable:level']}, expected 0..{MAX_LEVEL}")
    try:
        layout = AtlasLayout(header["posable:faceCount"], header["posable:level"], header["posable:gutter"])
    except ValueError as err:
        raise InputError(where, f"bad layout attributes: {err}") from None
    stated = (header["posable:tileSize"], header["posable:tileColumns"], header["posable:tileRows"])
    expected = (layout.tile_size, layout.columns, layout.rows)
    if stated != expected:
        raise InputError(where, f"tileSize/tileColumns/tileRows {stated} disagree with level {layout.level} and "
                                f"{layout.face_count} faces, which need {expected}")
    for name in CHANNELS:
        image = images.get(name)
        if image is None:
            raise InputError(where, f"channel {name!r} missing (channels: {sorted(images)})")
        if image.dtype != np.float32:
            raise InputError(where, f"channel {name!r} is {image.dtype}, expected float32")
        if image.shape != (layout.height, layout.width):
            raise InputError(where, f"channel {name!r} is {image.shape[1]} x {image.shape[0]} texels, the layout "
                                    f"needs {layout.width} x {layout.height}")
        if not np.isfinite(image).all():
            raise InputError(where, f"channel {name!r} holds NaN or infinite values")
    return header, layout, images


def read_atlas(path: str | os.PathLike[str]) -> tuple[NDArray[np.float32], NDArray[np.float32], AtlasMeta]:
    """Read an atlas written by :func:`write_atlas`.

    Returns ``(displacement (F, S, S) float32 metres, coverage (F, S, S) float32, meta)``, the grids exactly
    as written (bit for bit). Raises :class:`~pipeline.errors.InputError` naming the file for a missing or
    unreadable file, a missing or inconsistent header attribute, a missing channel, a wrong size, or a NaN.
    """
    header, layout, images = _read(path)
    try:
        pose = json.loads(header["posable:pose"])
    except json.JSONDecodeError as err:
        raise InputError(path, f"header attribute posable:pose is not JSON ({err})") from None
    meta = AtlasMeta(scan=header["posable:scan"], level=layout.level, pose=pose, gutter=layout.gutter,
                     posable_version=header["posable:version"])
    return layout.unpack(images["displacement"]), layout.unpack(images["coverage"]), meta


def make_mipmapped(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Write a tiled, MIP-mapped OpenEXR texture of atlas ``src``'s displacement to ``dst``, atomically.

    The copy has one float32 channel named ``Y`` (the displacement, see the module docstring for why), 64 x 64
    tiles, box-filtered MIP levels down to 1 x 1, clamp wrap modes, ZIP compression and ``src``'s ``posable:*``
    attributes (plus ``posable:channel = "displacement"``); the same atlas always gives the same bytes. Raises
    :class:`~pipeline.errors.InputError` for a bad ``src`` (as :func:`read_atlas`) and ``OSError`` if
    OpenImageIO cannot write ``dst``.
    """
    header, layout, images = _read(src)
    spec = oiio.ImageSpec(layout.width, layout.height, 1, oiio.FLOAT)
    spec.channelnames = ("Y",)
    for key in _ATTRS:
        spec.attribute(key, header[key])
    spec.attribute("posable:channel", "displacement")
    spec.attribute("DateTime", _FIXED_DATETIME)
    buf = oiio.ImageBuf(spec)
    if not buf.set_pixels(oiio.ROI(), images["displacement"][:, :, None]):
        raise OSError(f"{dst}: cannot stage the texture: {buf.geterror()}")
    config = oiio.ImageSpec()
    config.tile_width = config.tile_height = 64
    config.attribute("maketx:fileformatname", "openexr")
    config.attribute("maketx:filtername", "box")
    config.attribute("compression", "zip")
    config.attribute("wrapmodes", "clamp,clamp")
    with atomic_path(dst) as tmp:
        if not oiio.ImageBufAlgo.make_texture(oiio.MakeTxTexture, buf, str(tmp), config):
            raise OSError(f"{dst}: cannot make the MIP-mapped texture: {oiio.geterror()}")
