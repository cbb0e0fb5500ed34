"""Pictures of one example's displacement (paper Fig. 5): before filling, after filling, the displaced surface.

:func:`displacement_pictures` reads an example's atlas (``displacement/<scan>.exr``), poses the template of
``template/cage.usda`` in the scan's solved pose, and draws three panels of the level-``L`` limit surface (the
atlas level) from the front:

1. the measured displacement on the template: blue is zero, magenta negative (the scan lies inside the template),
   cyan positive (outside), saturating at the colour scale given in the caption; the holes (samples no ray
   measured) are grey, a colour of their own, so they never read as a measured zero,
2. the same after the thin-plate hole filling of eq. 4,
3. the displaced surface (limit position + d * limit normal) in grey.

The panels are written side by side with captions (:func:`pipeline.formats.images.contact_sheet`), and each on
its own. A colour bar in each colour panel's lower-left corner shows the scale. Shading is
:func:`pipeline.pictures.render.render_mesh` (CPU ray casting).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.errors import InputError
from pipeline.formats.images import contact_sheet, write_png
from pipeline.pictures.render import frame_bounds, render_mesh

ZERO = np.array([40.0, 70.0, 235.0])
"""sRGB of a zero displacement: blue."""
NEGATIVE = np.array([235.0, 40.0, 225.0])
"""sRGB of a displacement at minus the scale (or below): magenta."""
POSITIVE = np.array([40.0, 230.0, 235.0])
"""sRGB of a displacement at the scale (or above): cyan."""
HOLE = np.array([150.0, 150.0, 150.0])
"""sRGB of a sample no ray measured (before filling): grey, outside the blue-magenta-cyan scale."""

MIN_SCALE_M = 0.002
"""The colour scale never drops below 2 mm, so a nearly perfect fit does not show its noise at full saturation."""


def displacement_colours(d: ArrayLike, scale: float) -> NDArray[np.uint8]:
    """``(N, 3) uint8`` sRGB of displacements ``d`` (metres): blue at 0, towards magenta below, cyan above.

    ``scale > 0`` metres is where the colour saturates; the blend is linear in ``|d| / scale``.
    """
    if not scale > 0:
        raise ValueError(f"scale: expected a value > 0, got {scale!r}")
    t = np.clip(np.asarray(d, dtype=np.float64) / scale, -1.0, 1.0)
    a = np.abs(t)[:, None]
    end = np.where((t < 0)[:, None], NEGATIVE, POSITIVE)
    return np.rint((1.0 - a) * ZERO + a * end).astype(np.uint8)


def measured_colours(d: ArrayLike, measured: ArrayLike, scale: float) -> NDArray[np.uint8]:
    """``(N, 3) uint8`` sRGB of displacements ``d`` (metres) where ``measured (N,) bool``, :data:`HOLE` elsewhere:
    the "before filling" panel of Fig. 5."""
    out = displacement_colours(d, scale)
    out[~np.asarray(measured, dtype=bool)] = HOLE.astype(np.uint8)
    return out


def colour_scale(d: ArrayLike, measured: ArrayLike) -> float:
    """The colour scale (metres) for an example: the 95th percentile of ``|d|`` where measured, rounded up to
    a whole millimetre, at least :data:`MIN_SCALE_M`."""
    d = np.asarray(d, dtype=np.float64)
    m = np.asarray(measured, dtype=bool)
    p = float(np.percentile(np.abs(d[m]), 95)) if m.any() else 0.0
    return max(MIN_SCALE_M, np.ceil(p * 1000.0) / 1000.0)


def _colour_bar(image: NDArray[np.uint8], scale: float) -> NDArray[np.uint8]:
    """Draw a horizontal colour bar (minus scale .. 0 .. plus scale, left to right) in the lower-left corner."""
    out = image.copy()
    h, w = out.shape[:2]
    bar_w, bar_h, margin = max(40, w // 4), max(6, h // 40), max(4, w // 60)
    ramp = displacement_colours(np.linspace(-scale, scale, bar_w), scale)
    top, left = h - margin - bar_h, margin
    out[top - 1:top + bar_h + 1, left - 1:left + bar_w + 1] = 60  # a dark frame
    out[top:top + bar_h, left:left + bar_w] = ramp[None, :, :]
    return out


def _default_scan(layout, session) -> str:
    """The first example that is not the reference scan (its displacements are the most telling), else the
    reference."""
    names = [s.name for s in session.scans if layout.displacement_texture(s.name).is_file()]
    if not names:
        raise InputError(layout.root / "displacement", "no displacement atlases: run the displace stage first")
    others = [n for n in names if n != session.reference_scan]
    return others[0] if others else names[0]


def example_surface(asset_dir: str | Path, scan: str) -> dict[str, np.ndarray]:
    """One example on its posed template at the atlas level: ``positions``, ``normals`` (N_L, 3), ``triangles``
    (T, 3), ``displacement`` (N_L,) metres and ``measured`` (N_L,) bool, read from the asset."""
    from pipeline.asset import AssetLayout
    from pipeline.core.subdivision import Subdivision
    from pipeline.formats.exr import read_atlas
    from pipeline.pictures.cage import posed_example_cage

    layout = AssetLayout(Path(asset_dir).resolve())
    cage, points = posed_example_cage(layout, scan, (layout.displacement_texture(scan), "displace"))
    d_grids, c_grids, meta = read_atlas(layout.displacement_texture(scan))
    subdivision = Subdivision(np.full(len(cage.faces), 4), cage.faces.ravel(), len(cage.points))
    grids = subdivision.face_grids(meta.level)
    if d_grids.shape != grids.shape:
        raise InputError(layout.displacement_texture(scan), f"atlas of {d_grids.shape} samples does not fit the "
                                                           f"cage's level-{meta.level} grids {grids.shape}")
    n = subdivision.vertex_count(meta.level)
    d = np.zeros(n)
    covered = np.zeros(n, dtype=bool)
    d[grids.ravel()] = d_grids.ravel()
    covered[grids.ravel()] = c_grids.ravel() > 0.5
    positions, normals, quads = subdivision.limit(points, meta.level)
    normals = np.nan_to_num(normals)
    triangles = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return {"positions": positions, "normals": normals, "triangles": triangles, "displacement": d,
            "measured": covered}


def displacement_panels(asset_dir: str | Path, scan: str, width: int = 560
                        ) -> tuple[list[NDArray[np.uint8]], list[str]]:
    """The three panels of :func:`displacement_pictures` as ``(H, W, 3) uint8`` images, and their captions."""
    ex = example_surface(asset_dir, scan)
    pos, nor, tri = ex["positions"], ex["normals"], ex["triangles"]
    d, measured = ex["displacement"], ex["measured"]
    displaced = pos + d[:, None] * nor
    scale = colour_scale(d, measured)
    both = np.concatenate([pos, displaced])
    lo, hi = both.min(axis=0), both.max(axis=0)
    aspect = float(np.clip((hi[1] - lo[1]) / max(hi[0] - lo[0], 1e-9), 0.45, 1.4))
    camera = frame_bounds(lo, hi, "front", width=width, height=round(width * aspect))
    before = render_mesh(pos, tri, camera, colours=measured_colours(d, measured, scale),
                         colours_on="vertices")
    after = render_mesh(pos, tri, camera, colours=displacement_colours(d, scale), colours_on="vertices")
    surface = render_mesh(displaced, tri, camera)
    mm = f"{scale * 1000:.0f} mm"
    captions = [f"{scan}: before filling (holes grey), cyan +{mm}, magenta -{mm}",
                f"after filling ({100 * measured.mean():.0f} % measured)",
                "displaced surface"]
    return [_colour_bar(before, scale), _colour_bar(after, scale), surface], captions


def displacement_pictures(asset_dir: Path, out_dir: Path, scan: str | None = None, width: int = 560) -> list[Path]:
    """Write the Fig. 5 pictures of one example to ``out_dir``; returns the paths written.

    ``asset_dir``: a built asset (displace stage done); ``scan``: the example (default: the first scan that is not
    the reference); ``width``: pixels per panel. Files: ``displacement_<scan>.png`` (the three panels side by
    side, captioned), and ``displacement_<scan>_measured.png``, ``_filled.png``, ``_surface.png`` (each panel).
    """
    from pipeline.asset import AssetLayout, open_asset
    from pipeline.session import load_session

    layout, session_dir = open_asset(asset_dir)
    layout = AssetLayout(layout.root)
    if scan is None:
        scan = _default_scan(layout, load_session(session_dir))
    panels, captions = displacement_panels(layout.root, scan, width)
    out = Path(out_dir)
    paths = [out / f"displacement_{scan}.png"] + [out / f"displacement_{scan}_{k}.png"
                                                  for k in ("measured", "filled", "surface")]
    write_png(paths[0], contact_sheet(panels, columns=3, labels=captions))
    for path, panel in zip(paths[1:], panels, strict=True):
        write_png(path, panel)
    return paths
