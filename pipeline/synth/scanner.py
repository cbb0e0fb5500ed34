"""The virtual whole-body scanner: a stand-in for the Cyberware WB4 of the paper (§2.1, §2.3).

Scanner frame (the subject's frame, metres): Y is up and is the scanner's vertical axis, the
subject faces +Z and its left is +X. ``heads`` scan heads sit at azimuths ``360 k / heads``
degrees around Y, measured from +Z towards +X, at ``head_distance`` from the axis (head 0 in front
of the subject, head 1 on its left, head 2 behind, head 3 on its right for the default 4).

Each head moves vertically in steps of ``pitch_vertical`` from ``y_min`` to ``y_max``. At every
height its laser sends a horizontal fan of rays from the head towards the axis; the rays cross
the vertical plane through the axis (perpendicular to the head's view) at lateral spacing
``pitch_horizontal``, over ``±fan_half_width``. One view is therefore a range image with one row
per height (bottom row first) and one column per fan ray (left to right as the head sees it).

A ray's first hit is recorded only if

* it is not grazing: the angle between the ray and the surface normal is below
  ``grazing_max_deg``; from ``grazing_soft_deg`` on the return is lost with a probability that
  rises smoothly from 0 to 1 (a weak, smeared laser spot);
* the head's camera, ``camera_baseline`` above the laser (the triangulation baseline), sees the
  spot: the segment from the spot to the camera is unoccluded and the camera looks at the lit
  side of the surface.

The range along the laser ray gets Gaussian noise of ``noise_sigma``, truncated at
``noise_truncation`` sigmas (a triangulation sensor's error is bounded by its detector window).
The colour camera sees ``skin_colour`` with marker dots of ``dot_radius`` painted on (§2.3): a
sample whose true surface point lies within ``dot_radius`` of a marker takes that marker's
colour; then every channel gets Gaussian noise of ``colour_noise`` (8-bit levels).

Each view's range image is triangulated like a scanner's own export: a grid cell with 4 (or 3)
valid corners becomes 2 (or 1) triangles, except that a triangle with an edge longer than
``max_edge_ratio`` times the local horizontal sample spacing (times √2 for diagonals) is dropped,
so depth jumps become holes rather than skins. Faces are wound so that their normals face the
head that saw them.

Randomness comes only from the ``numpy.random.Generator`` passed to :func:`scan`, drawn in a
fixed order, so the same inputs and seed give the same bytes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from pipeline.core.raycast import SURFACE_EPSILON, RayCaster


@dataclass(frozen=True)
class ScannerConfig:
    """Geometry and sensor model of the virtual scanner. Lengths in metres, angles in degrees.

    ``y_min`` and ``y_max`` bound the heights scanned (for the paper's upper body: hips to the
    top of the head); the caller gives them.
    """

    y_min: float
    y_max: float
    heads: int = 4
    head_distance: float = 1.2
    fan_half_width: float = 0.9
    pitch_horizontal: float = 0.005
    pitch_vertical: float = 0.002
    noise_sigma: float = 0.0005
    noise_truncation: float = 4.0
    camera_baseline: float = 0.25
    grazing_soft_deg: float = 60.0
    grazing_max_deg: float = 80.0
    max_edge_ratio: float = 4.0
    dot_radius: float = 0.005
    skin_colour: tuple[int, int, int] = (224, 172, 150)
    colour_noise: float = 2.0

    def __post_init__(self) -> None:
        for name in ("y_min", "y_max", "camera_baseline"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"ScannerConfig.{name} must be finite, got {getattr(self, name)!r}")
        if not self.y_max > self.y_min:
            raise ValueError(f"ScannerConfig needs y_max > y_min, got {self.y_min!r}..{self.y_max!r}")
        if not (isinstance(self.heads, int) and self.heads >= 1):
            raise ValueError(f"ScannerConfig.heads must be a positive int, got {self.heads!r}")
        for name in (
            "head_distance",
            "fan_half_width",
            "pitch_horizontal",
            "pitch_vertical",
            "noise_truncation",
            "max_edge_ratio",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ScannerConfig.{name} must be > 0, got {value!r}")
        for name in ("noise_sigma", "dot_radius", "colour_noise"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"ScannerConfig.{name} must be >= 0, got {value!r}")
        if self.fan_half_width >= self.head_distance:
            raise ValueError("ScannerConfig.fan_half_width must be below head_distance")
        if not 0 <= self.grazing_soft_deg <= self.grazing_max_deg <= 90:
            raise ValueError(
                "ScannerConfig needs 0 <= grazing_soft_deg <= grazing_max_deg <= 90, got "
                f"{self.grazing_soft_deg!r}, {self.grazing_max_deg!r}"
            )
        skin = self.skin_colour
        if not (len(skin) == 3 and all(isinstance(c, int) and 0 <= c <= 255 for c in skin)):
            raise ValueError(f"ScannerConfig.skin_colour must be 3 ints in 0..255, got {skin!r}")

    @property
    def rows(self) -> int:
        """Heights per view (range-image rows)."""
        return math.floor((self.y_max - self.y_min) / self.pitch_vertical + 1e-9) + 1

    @property
    def columns(self) -> int:
        """Fan rays per height (range-image columns); odd, so one ray aims at the axis."""
        return 2 * math.floor(self.fan_half_width / self.pitch_horizontal + 1e-9) + 1

    def heights(self) -> NDArray[np.float64]:
        """(rows,) float64, metres: the Y of each range-image row, bottom first."""
        return self.y_min + self.pitch_vertical * np.arange(self.rows)

    def lateral_offsets(self) -> NDArray[np.float64]:
        """(columns,) float64, metres: where each fan ray crosses the axis plane, head's left first."""
        return (np.arange(self.columns) - (self.columns - 1) / 2) * self.pitch_horizontal

    def azimuths_deg(self) -> tuple[float, ...]:
        """Azimuth of each head around +Y, from +Z towards +X, degrees."""
        return tuple(360.0 * k / self.heads for k in range(self.heads))

    def comments(self) -> tuple[str, ...]:
        """One ``scanner.<field>=<value>`` line per field, for a PLY header (deterministic)."""
        lines = ["posable virtual scanner (Cyberware WB4 stand-in), metres and degrees"]
        for f in fields(self):
            value = getattr(self, f.name)
            text = " ".join(str(c) for c in value) if isinstance(value, tuple) else repr(value)
            lines.append(f"scanner.{f.name}={text}")
        return tuple(lines)


@dataclass(frozen=True)
class RangeScan:
    """One scan: every head's samples and range-image triangulation, concatenated view by view.

    Attributes
    ----------
    points : (N, 3) float64, metres, the measured (noisy) samples.
    colours : (N, 3) uint8 sRGB seen by the colour camera.
    faces : (F, 3) int64 indices into ``points``; never join two views; wound to face the head.
    view : (N,) int8, the head that measured each sample.
    pixel : (N, 2) int32, (row, column) of each sample in its view's range image.
    triangle : (N,) int64, ground truth: the source-mesh triangle the laser hit.
    normals_true : (N, 3) float64, ground truth: that triangle's unit normal (in its winding).
    grid_shape : (rows, columns) of every view's range image.
    config : the scanner that made it.

    The arrays are read-only.
    """

    points: NDArray[np.float64]
    colours: NDArray[np.uint8]
    faces: NDArray[np.int64]
    view: NDArray[np.int8]
    pixel: NDArray[np.int32]
    triangle: NDArray[np.int64]
    normals_true: NDArray[np.float64]
    grid_shape: tuple[int, int]
    config: ScannerConfig


def head_frame(
    config: ScannerConfig, view: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Horizontal frame of head ``view``: (position at height 0, inward unit axis, rightward unit axis).

    Each is (3,) float64; the head at height y is ``position + (0, y, 0)``, it looks along the
    inward axis and its range-image columns run along the rightward axis.
    """
    if not 0 <= view < config.heads:
        raise ValueError(f"view must be in [0, {config.heads}), got {view}")
    a = math.radians(config.azimuths_deg()[view])
    sin_a, cos_a = math.sin(a), math.cos(a)
    position = np.array([config.head_distance * sin_a, 0.0, config.head_distance * cos_a])
    inward = np.array([-sin_a, 0.0, -cos_a])
    right = np.array([cos_a, 0.0, -sin_a])
    return position, inward, right


def laser_rays(config: ScannerConfig, view: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Every laser ray of one view, in range-image order (row-major, bottom row first).

    Returns origins (rows * columns, 3) float64, metres, and unit directions (rows * columns, 3).
    """
    position, inward, right = head_frame(config, view)
    heights = config.heights()
    targets = config.head_distance * inward + config.lateral_offsets()[:, None] * right
    directions = targets / np.linalg.norm(targets, axis=1, keepdims=True)
    origins = np.repeat(position[None, :], len(heights), axis=0)
    origins[:, 1] = heights
    rows, cols = len(heights), len(directions)
    return (
        np.repeat(origins, cols, axis=0),
        np.tile(directions, (rows, 1)),
    )


def grazing_dropout_probability(incidence_deg: ArrayLike, config: ScannerConfig) -> NDArray[np.float64]:
    """Probability that a return at ``incidence_deg`` (ray to normal, degrees) is lost.

    0 below ``grazing_soft_deg``, a smoothstep up to 1 at ``grazing_max_deg``, 1 beyond.
    """
    angle = np.asarray(incidence_deg, dtype=np.float64)
    span = config.grazing_max_deg - config.grazing_soft_deg
    if span <= 0:
        return (angle >= config.grazing_max_deg).astype(np.float64)
    s = np.clip((angle - config.grazing_soft_deg) / span, 0.0, 1.0)
    return np.where(angle >= config.grazing_max_deg, 1.0, s * s * (3.0 - 2.0 * s))


def grid_faces(
    valid: NDArray[np.bool_], points: NDArray[np.float64], depth: NDArray[np.float64], config: ScannerConfig
) -> NDArray[np.int64]:
    """Triangulate one range image like a scanner's export.

    Parameters
    ----------
    valid : (R, C) bool, samples present.
    points : (R, C, 3) float64, metres (ignored where not valid).
    depth : (R, C) float64, metres, distance from the head along its inward axis.

    Returns
    -------
    (F, 3) int64 indices into the valid samples in row-major order, cell by cell, wound so that
    (column step) x (row step) gives the normal: towards the head.
    """
    rows, cols = valid.shape
    index = np.full(valid.shape, -1, dtype=np.int64)
    index[valid] = np.arange(int(valid.sum()))
    ok = valid.ravel()
    flat = np.arange(rows * cols).reshape(rows, cols)[:-1, :-1].ravel()
    corners = (ok[flat].astype(np.int64) + ok[flat + 1] + ok[flat + cols] + ok[flat + cols + 1]) >= 3
    a = flat[corners]  # cells with a triangle at all, in row-major order
    b, c, d = a + 1, a + cols, a + cols + 1
    va, vb, vc, vd = ok[a], ok[b], ok[c], ok[d]
    p = points.reshape(-1, 3)
    full = va & vb & vc & vd
    split_ad = full & (
        np.einsum("ij,ij->i", p[a] - p[d], p[a] - p[d]) <= np.einsum("ij,ij->i", p[b] - p[c], p[b] - p[c])
    )
    # Two triangle slots per cell, each wound column-step x row-step: a full cell is split along
    # its shorter diagonal, a cell with one corner missing keeps the triangle of the other three.
    first = np.stack([a, b, c], axis=1)
    second = np.stack([b, d, c], axis=1)
    first[split_ad] = np.stack([a, b, d], axis=1)[split_ad]
    second[split_ad] = np.stack([a, d, c], axis=1)[split_ad]
    first[~vc] = np.stack([a, b, d], axis=1)[~vc]
    first[~vb] = np.stack([a, d, c], axis=1)[~vb]
    first[~va] = np.stack([b, d, c], axis=1)[~va]
    slots = np.stack([first, second], axis=1)  # (cells, 2, 3)
    present = np.stack([np.ones_like(full), full], axis=1)
    tris = slots[present]
    if len(tris) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    corner_p = p[tris]  # (K, 3, 3)
    corner_r, corner_c = np.divmod(tris, cols)
    corner_depth = depth.reshape(-1)[tris]
    keep = np.ones(len(tris), dtype=bool)
    spacing = config.pitch_horizontal / config.head_distance  # horizontal spacing per metre of depth
    for i, j in ((0, 1), (1, 2), (2, 0)):
        edge = corner_p[:, i] - corner_p[:, j]
        steps2 = (corner_r[:, i] - corner_r[:, j]) ** 2 + (corner_c[:, i] - corner_c[:, j]) ** 2
        limit = config.max_edge_ratio * spacing * 0.5 * (corner_depth[:, i] + corner_depth[:, j])
        keep &= np.einsum("ij,ij->i", edge, edge) <= limit * limit * steps2
    return index.reshape(-1)[tris[keep]]


def _marker_colours(
    surface: NDArray[np.float64],
    markers: NDArray[np.float64],
    marker_colours: NDArray[np.uint8],
    config: ScannerConfig,
) -> NDArray[np.float64]:
    base = np.tile(np.asarray(config.skin_colour, dtype=np.float64), (len(surface), 1))
    if len(markers) and len(surface) and config.dot_radius > 0:
        dist, nearest = cKDTree(markers).query(surface, distance_upper_bound=config.dot_radius)
        painted = np.isfinite(dist) & (dist <= config.dot_radius)
        base[painted] = marker_colours[nearest[painted]]
    return base


def _check_inputs(
    vertices: ArrayLike, triangles: ArrayLike, markers: ArrayLike, marker_colours: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64], NDArray[np.uint8]]:
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles)
    m = np.asarray(markers, dtype=np.float64)
    mc = np.asarray(marker_colours)
    if m.size == 0 and mc.size == 0:  # no markers, however the caller shaped the empty arrays
        m, mc = np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
    if t.ndim != 2 or t.shape[1] != 3 or not np.issubdtype(t.dtype, np.integer):
        raise ValueError(f"triangles must be (T, 3) integers, got {t.shape} {t.dtype}")
    if m.ndim != 2 or m.shape[1] != 3 or not np.isfinite(m).all():
        raise ValueError(f"markers must be finite, shape (M, 3), got {m.shape}")
    if mc.shape != m.shape or mc.dtype != np.uint8:
        raise ValueError(f"marker_colours must be uint8 of shape {m.shape}, got {mc.shape} {mc.dtype}")
    return v, t.astype(np.int64), m, mc


def scan(
    vertices: ArrayLike,
    triangles: ArrayLike,
    markers: ArrayLike,
    marker_colours: ArrayLike,
    config: ScannerConfig,
    rng: np.random.Generator,
) -> RangeScan:
    """Scan a triangle mesh with every head of the virtual WB4.

    Parameters
    ----------
    vertices : (V, 3) float, metres, in the scanner frame (Y up, subject facing +Z).
    triangles : (T, 3) int; outward winding gives meaningful ``normals_true``.
    markers : (M, 3) float, metres, marker centres on the surface (M may be 0).
    marker_colours : (M, 3) uint8 sRGB colour of each marker's dot.
    config : the scanner.
    rng : the only source of randomness (dropouts, range noise, colour noise).
    """
    v, t, m, mc = _check_inputs(vertices, triangles, markers, marker_colours)
    if not isinstance(config, ScannerConfig):
        raise TypeError(f"config must be a ScannerConfig, got {type(config).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    caster = RayCaster(v, t)
    views = [_scan_view(caster, m, mc, config, view, rng) for view in range(config.heads)]
    offsets = np.cumsum([0] + [len(vw["points"]) for vw in views])
    arrays = {key: np.concatenate([vw[key] for vw in views]) for key in views[0]}
    arrays["faces"] = np.concatenate([vw["faces"] + off for vw, off in zip(views, offsets, strict=False)])
    for a in arrays.values():
        a.flags.writeable = False
    return RangeScan(**arrays, grid_shape=(config.rows, config.columns), config=config)


def _scan_view(
    caster: RayCaster,
    markers: NDArray[np.float64],
    marker_colours: NDArray[np.uint8],
    config: ScannerConfig,
    view: int,
    rng: np.random.Generator,
) -> dict[str, np.ndarray]:
    """One head's samples (the fields of :class:`RangeScan`, faces indexing this view only)."""
    _, inward, _ = head_frame(config, view)
    origins, directions = laser_rays(config, view)
    dist, tri = caster.first_hits(origins, directions)

    # 1. Laser: a first hit that is not past the grazing limit.
    hit = np.flatnonzero(tri >= 0)
    cos_in = -np.einsum("ij,ij->i", directions[hit], caster.face_normals[tri[hit]])
    steep = np.abs(cos_in) > math.cos(math.radians(config.grazing_max_deg))
    hit, cos_in = hit[steep], cos_in[steep]
    normals = caster.face_normals[tri[hit]]
    lit_side = normals * np.sign(cos_in)[:, None]  # the side the laser lit, also for open meshes
    surface = origins[hit] + dist[hit, None] * directions[hit]

    # 2. Camera: triangulation needs the camera to see the laser spot on its lit side.
    to_camera = origins[hit] + np.array([0.0, config.camera_baseline, 0.0]) - surface
    camera_range = np.linalg.norm(to_camera, axis=1)
    to_camera /= camera_range[:, None]
    seen = np.einsum("ij,ij->i", to_camera, lit_side) > 0
    seen[seen] = ~caster.occluded(
        surface[seen],
        to_camera[seen],
        t_max=np.maximum(camera_range[seen] - SURFACE_EPSILON, SURFACE_EPSILON),
        t_min=SURFACE_EPSILON,
    )

    # 3. Soft grazing dropouts, then range noise along the laser ray.
    incidence = np.degrees(np.arccos(np.clip(np.abs(cos_in), 0.0, 1.0)))
    lost = rng.random(len(hit)) < grazing_dropout_probability(incidence, config)
    keep = seen & ~lost
    hit, surface, normals = hit[keep], surface[keep], normals[keep]
    bound = config.noise_truncation * config.noise_sigma
    noise = np.clip(rng.standard_normal(len(hit)) * config.noise_sigma, -bound, bound)
    measured = origins[hit] + (dist[hit] + noise)[:, None] * directions[hit]

    # 4. Colour camera: skin with painted dots, plus sensor noise.
    colour = _marker_colours(surface, markers, marker_colours, config)
    colour += rng.standard_normal(colour.shape) * config.colour_noise
    colour = np.clip(np.rint(colour), 0, 255).astype(np.uint8)

    # 5. The scanner's own triangulation of the range image.
    rows, cols = config.rows, config.columns
    valid = np.zeros(rows * cols, dtype=bool)
    valid[hit] = True
    grid_points = np.zeros((rows * cols, 3))
    grid_points[hit] = measured
    depth = np.zeros(rows * cols)
    depth[hit] = (measured - origins[hit]) @ inward
    faces = grid_faces(
        valid.reshape(rows, cols), grid_points.reshape(rows, cols, 3), depth.reshape(rows, cols), config
    )
    row, col = np.divmod(hit, cols)
    return {
        "points": measured,
        "colours": colour,
        "faces": faces,
        "view": np.full(len(hit), view, dtype=np.int8),
        "pixel": np.stack([row, col], axis=1).astype(np.int32),
        "triangle": tri[hit],
        "normals_true": normals,
    }
