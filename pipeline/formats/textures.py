"""Colour textures of scans (PNG, JPEG, TIFF, EXR, through OpenImageIO), sampled at the vertices' UVs.

A textured scan's colours are taken at its vertices (docs/design.md, "Textured scans"): each corner's UV is
sampled bilinearly, a vertex gets the mean of its corners' samples, in sRGB 0-255 as
:class:`pipeline.formats.meshes.ScanMesh` holds vertex colours. UVs follow the OBJ convention: ``(0, 0)`` is the
image's bottom-left corner, ``(1, 1)`` its top-right, and a UV outside ``[0, 1]`` repeats the texture.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError

MAX_TEXELS = 1 << 28
"""A texture larger than this (268 M texels, 3 GiB as float32 RGB) is refused before it is read."""


def _srgb_encode(linear: NDArray[np.float64]) -> NDArray[np.float64]:
    c = np.clip(linear, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)


def read_texture(path: Path, where: str | Path | None = None) -> NDArray[np.float32]:
    """``(H, W, 3) float32`` sRGB values 0-255 of an image file; a grey image gives three equal channels.

    Integer images (8 or 16 bit) are taken as sRGB-encoded, as cameras and photogrammetry packages write them;
    float images (EXR, float TIFF) as linear, and encoded. ``where`` names what asked for the texture (an MTL
    line), for the error when the file is missing.
    """
    import OpenImageIO as oiio

    path = Path(path)
    if not path.is_file():
        raise InputError(where or path, f"texture file '{path}' not found")
    image = oiio.ImageInput.open(str(path))
    if image is None:
        raise InputError(path, f"cannot read texture: {' '.join(oiio.geterror().split()) or 'unknown format'}")
    try:
        spec = image.spec()
        if spec.width <= 0 or spec.height <= 0 or spec.width * spec.height > MAX_TEXELS:
            raise InputError(path, f"texture is {spec.width} x {spec.height} texels (at most {MAX_TEXELS})")
        floating = spec.format.basetype in (oiio.HALF, oiio.FLOAT, oiio.DOUBLE)
        pixels = image.read_image(0, 0, 0, min(spec.nchannels, 3), oiio.FLOAT)
        if pixels is None:
            raise InputError(path, f"cannot read texture: {' '.join(image.geterror().split()) or 'damaged'}")
    finally:
        image.close()
    pixels = np.asarray(pixels, dtype=np.float64).reshape(spec.height, spec.width, -1)
    if not np.isfinite(pixels).all():
        raise InputError(path, "texture holds NaN or infinite values")
    if pixels.shape[2] < 3:
        pixels = np.repeat(pixels[:, :, :1], 3, axis=2)
    if floating:
        pixels = _srgb_encode(pixels)
    return (np.clip(pixels, 0.0, 1.0) * 255.0).astype(np.float32)


def sample_bilinear(image: NDArray[np.float32], uv: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(K, 3)`` the texture ``image (H, W, 3)`` sampled bilinearly at ``uv (K, 2)`` (texel centres at half
    integers, the texture repeating beyond ``[0, 1]``)."""
    h, w = image.shape[:2]
    uv = np.asarray(uv, dtype=np.float64)
    x = np.mod(uv[:, 0], 1.0) * w - 0.5
    y = (1.0 - np.mod(uv[:, 1], 1.0)) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    xs = np.clip([x0, x0 + 1], 0, w - 1)
    ys = np.clip([y0, y0 + 1], 0, h - 1)
    top = image[ys[0], xs[0]] * (1 - fx) + image[ys[0], xs[1]] * fx
    bottom = image[ys[1], xs[0]] * (1 - fx) + image[ys[1], xs[1]] * fx
    return top * (1 - fy) + bottom * fy


def corner_colours(n_points: int, corner_vertex: NDArray[np.int64], corner_rgb: NDArray[np.float64]
                   ) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """``(N, 3) uint8`` each vertex's colour, the mean of its corners' samples (``corner_vertex (K,)``,
    ``corner_rgb (K, 3)`` 0-255, NaN rows for corners without a sample), and ``(N,) bool`` the vertices that had
    one (the others are 0)."""
    ok = np.isfinite(corner_rgb).all(axis=1)
    v, rgb = np.asarray(corner_vertex)[ok], corner_rgb[ok]
    count = np.bincount(v, minlength=n_points).astype(np.float64)
    total = np.stack([np.bincount(v, rgb[:, c], minlength=n_points) for c in range(3)], axis=1)
    has = count > 0
    mean = np.zeros((n_points, 3))
    mean[has] = total[has] / count[has, None]
    return np.clip(np.rint(mean), 0, 255).astype(np.uint8), has


def texture_colours(n_points: int, faces: NDArray[np.int64], corner_uv: NDArray[np.float64],
                    face_texture: NDArray[np.int64], textures: list[NDArray[np.float32] | NDArray[np.float64]]
                    ) -> NDArray[np.uint8]:
    """``(N, 3) uint8`` vertex colours of a textured mesh.

    ``faces (F, 3)``, ``corner_uv (F, 3, 2)`` (NaN where a corner has no UV), ``face_texture (F,)`` an index
    into ``textures`` or -1 for an untextured face; an entry of ``textures`` is an image ``(H, W, 3)`` or a
    constant colour ``(3,)`` (a material's ``Kd``), sRGB 0-255.
    """
    rgb = np.full((len(faces), 3, 3), np.nan)
    for t, texture in enumerate(textures):
        on = face_texture == t
        if not on.any():
            continue
        if np.ndim(texture) == 1:
            rgb[on] = np.asarray(texture, dtype=np.float64)
            continue
        uv = corner_uv[on].reshape(-1, 2)
        ok = np.isfinite(uv).all(axis=1)
        samples = np.full((len(uv), 3), np.nan)
        samples[ok] = sample_bilinear(texture, uv[ok])
        rgb[on] = samples.reshape(-1, 3, 3)
    colours, _ = corner_colours(n_points, faces.ravel(), rgb.reshape(-1, 3))
    return colours
