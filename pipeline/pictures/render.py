"""Pictures for the docs and the README: CPU ray casting with Embree, no GPU, no window.

:func:`render_mesh` shades a triangle mesh (per-vertex or per-face sRGB colours, or a neutral
grey) with a headlight and a key light from the upper left, Lambert only, two-sided so open
range scans look right from behind too; :func:`overlay_points` draws 3D points (markers) as
filled discs, hidden where the mesh is in front of them (:func:`depth_image`).

Cameras are pinhole perspective, in the subject's frame (Y up, the subject faces +Z, its left
is +X): :func:`look_at`, or :func:`frame_bounds` to fit a bounding box from a named view. Image
row 0 is the top; pixel ``(row, col)`` has its centre at ``x = col, y = row`` in the continuous
pixel coordinates that :meth:`Camera.project` returns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pipeline.core.raycast import RayCaster

BACKGROUND = (236, 236, 236)
"""sRGB of empty pixels: a light neutral grey."""
SURFACE = (190, 190, 196)
"""sRGB of a mesh rendered without colours."""

VIEWS: dict[str, tuple[float, float, float]] = {
    "front": (0.0, 0.0, 1.0),
    "back": (0.0, 0.0, -1.0),
    "left": (1.0, 0.0, 0.0),  # the subject's left side (+X)
    "right": (-1.0, 0.0, 0.0),
    "three-quarter": (0.70, 0.25, 0.70),  # front-left, slightly from above
}
"""Direction from the target towards the camera for each named view (normalised on use)."""

_AMBIENT, _HEADLIGHT, _KEY = 0.12, 0.55, 0.45


@dataclass(frozen=True)
class Camera:
    """A pinhole camera. ``eye`` in metres; ``forward``, ``up``, ``right`` orthonormal (3,) float64;
    ``fov_deg`` the vertical field of view; ``width`` x ``height`` pixels."""

    eye: NDArray[np.float64]
    forward: NDArray[np.float64]
    up: NDArray[np.float64]
    right: NDArray[np.float64]
    fov_deg: float
    width: int
    height: int

    @property
    def _tan_half(self) -> tuple[float, float]:
        tan_v = math.tan(math.radians(self.fov_deg) / 2)
        return tan_v * self.width / self.height, tan_v

    def rays(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """One ray per pixel centre, row-major from the top-left: origins and unit directions,
        each (height * width, 3) float64."""
        tan_h, tan_v = self._tan_half
        x = ((np.arange(self.width) + 0.5) / self.width * 2 - 1) * tan_h
        y = (1 - (np.arange(self.height) + 0.5) / self.height * 2) * tan_v
        d = (
            self.forward[None, None, :]
            + x[None, :, None] * self.right[None, None, :]
            + y[:, None, None] * self.up[None, None, :]
        ).reshape(-1, 3)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.eye, d.shape).copy(), d

    def project(
        self, points: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
        """Project (N, 3) points, metres.

        Returns ``xy`` (N, 2) float64 continuous pixel coordinates (column, row; integers at pixel
        centres), ``distance`` (N,) float64 metres from the eye (what :func:`depth_image` holds),
        and ``in_front`` (N,) bool (in front of the eye; ``xy`` is meaningless otherwise).
        """
        rel = np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.eye
        z = rel @ self.forward
        in_front = z > 1e-9
        safe = np.where(in_front, z, 1.0)
        tan_h, tan_v = self._tan_half
        col = ((rel @ self.right) / safe / tan_h + 1) / 2 * self.width - 0.5
        row = (1 - (rel @ self.up) / safe / tan_v) / 2 * self.height - 0.5
        return np.stack([col, row], axis=1), np.linalg.norm(rel, axis=1), in_front


def look_at(
    eye: ArrayLike,
    target: ArrayLike,
    up: ArrayLike = (0.0, 1.0, 0.0),
    fov_deg: float = 30.0,
    width: int = 640,
    height: int = 480,
) -> Camera:
    """A camera at ``eye`` looking at ``target`` (metres), ``up`` roughly upwards in the image."""
    e = np.asarray(eye, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - e
    if e.shape != (3,) or f.shape != (3,) or not np.linalg.norm(f) > 0:
        raise ValueError("eye and target must be distinct 3-vectors")
    if not (0 < fov_deg < 180) or width < 1 or height < 1:
        raise ValueError(f"need 0 < fov_deg < 180 and a positive size, got {fov_deg}, {width}x{height}")
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, dtype=np.float64))
    if not np.linalg.norm(r) > 1e-9:
        raise ValueError("up must not be parallel to the viewing direction")
    r /= np.linalg.norm(r)
    return Camera(e, f, np.cross(r, f), r, float(fov_deg), int(width), int(height))


def frame_bounds(
    lo: ArrayLike,
    hi: ArrayLike,
    view: str = "front",
    fov_deg: float = 30.0,
    width: int = 640,
    height: int = 480,
    margin: float = 1.08,
) -> Camera:
    """A camera that sees the whole box ``lo``..``hi`` (metres) from a named view of :data:`VIEWS`.

    The camera looks at the box centre along the view's direction and stands just far enough
    back that every corner lies inside the image shrunk by ``margin``.
    """
    if view not in VIEWS:
        raise ValueError(f"unknown view {view!r} (known: {', '.join(VIEWS)})")
    lo_, hi_ = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    centre = (lo_ + hi_) / 2
    back = np.asarray(VIEWS[view])
    back = back / np.linalg.norm(back)
    probe = look_at(centre + back, centre, fov_deg=fov_deg, width=width, height=height)
    tan_h, tan_v = probe._tan_half
    corners = np.array(
        [[x, y, z] for x in (lo_[0], hi_[0]) for y in (lo_[1], hi_[1]) for z in (lo_[2], hi_[2])]
    )
    rel = corners - centre
    along = rel @ back  # how far each corner sticks out towards the camera
    need = np.maximum(np.abs(rel @ probe.right) * margin / tan_h, np.abs(rel @ probe.up) * margin / tan_v)
    distance = max(float((along + need).max()), 1e-3)
    return look_at(centre + distance * back, centre, fov_deg=fov_deg, width=width, height=height)


def _srgb_to_linear(c: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _linear_to_srgb8(c: NDArray[np.float64]) -> NDArray[np.uint8]:
    c = np.clip(c, 0.0, 1.0)
    s = np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)
    return np.rint(s * 255).astype(np.uint8)


def _background(camera: Camera, background: tuple[int, int, int]) -> NDArray[np.uint8]:
    return np.broadcast_to(np.asarray(background, dtype=np.uint8), (camera.height, camera.width, 3)).copy()


def depth_image(vertices: ArrayLike, triangles: ArrayLike, camera: Camera) -> NDArray[np.float64]:
    """(height, width) float64: distance in metres from the eye to the mesh at each pixel; inf where empty."""
    origins, directions = camera.rays()
    t, _ = RayCaster(vertices, triangles).first_hits(origins, directions)
    return t.reshape(camera.height, camera.width)


def render_mesh(
    vertices: ArrayLike,
    triangles: ArrayLike,
    camera: Camera,
    colours: ArrayLike | None = None,
    colours_on: Literal["auto", "vertices", "faces"] = "auto",
    smooth: bool = True,
    background: tuple[int, int, int] = BACKGROUND,
) -> NDArray[np.uint8]:
    """Shade a triangle mesh as seen by ``camera``.

    Parameters
    ----------
    vertices : (V, 3) float, metres; triangles : (T, 3) int.
    colours : (V, 3) or (T, 3) uint8 sRGB, or None for :data:`SURFACE` grey. ``colours_on``
        says which; ``"auto"`` decides by length and refuses when V == T.
    smooth : interpolate area-weighted vertex normals (Gouraud-like); else flat facets.

    Returns
    -------
    (height, width, 3) uint8 sRGB image; empty pixels are ``background``.
    """
    caster = RayCaster(vertices, triangles)
    v, f = caster.vertices, caster.triangles
    base, on = _albedo(colours, colours_on, len(v), len(f))
    origins, directions = camera.rays()
    t, tri = caster.first_hits(origins, directions)
    image = _background(camera, background).reshape(-1, 3)
    hit = np.flatnonzero(tri >= 0)
    if len(hit) == 0:
        return image.reshape(camera.height, camera.width, 3)
    tri_hit = tri[hit]
    points = origins[hit] + t[hit, None] * directions[hit]
    bary = np.nan_to_num(caster.barycentric(points, tri_hit), nan=1.0 / 3.0)

    if smooth:
        area_normals = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        vertex_normals = np.zeros_like(v)
        for k in range(3):
            np.add.at(vertex_normals, f[:, k], area_normals)
        normals = np.einsum("ij,ijk->ik", bary, vertex_normals[f[tri_hit]])
        # A vertex whose faces cancel (a fold) falls back to the facet normal.
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = np.where(length > 1e-12, normals / np.maximum(length, 1e-300), caster.face_normals[tri_hit])
    else:
        normals = caster.face_normals[tri_hit]
    view_dir = directions[hit]
    normals = np.where((np.einsum("ij,ij->i", normals, view_dir) > 0)[:, None], -normals, normals)

    key = -0.55 * camera.right + 0.75 * camera.up - 0.35 * camera.forward
    key /= np.linalg.norm(key)
    light = (
        _AMBIENT
        + _HEADLIGHT * np.clip(-np.einsum("ij,ij->i", normals, view_dir), 0, 1)
        + _KEY * np.clip(normals @ key, 0, 1)
    )
    if on == "vertices":
        albedo = np.einsum("ij,ijk->ik", bary, base[f[tri_hit]])
    elif on == "faces":
        albedo = base[tri_hit]
    else:
        albedo = np.broadcast_to(base[0], (len(hit), 3))
    image[hit] = _linear_to_srgb8(albedo * light[:, None])
    return image.reshape(camera.height, camera.width, 3)


def _albedo(
    colours: ArrayLike | None, colours_on: str, n_vertices: int, n_faces: int
) -> tuple[NDArray[np.float64], str]:
    """Linear-light albedo ((V, 3), (T, 3) or (1, 3) float64) and what it is on."""
    if colours_on not in ("auto", "vertices", "faces"):
        raise ValueError(f"colours_on must be 'auto', 'vertices' or 'faces', got {colours_on!r}")
    if colours is None:
        return _srgb_to_linear(np.asarray([SURFACE], dtype=np.float64) / 255), "none"
    c = np.asarray(colours)
    if c.dtype != np.uint8 or c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"colours must be (V, 3) or (T, 3) uint8, got {c.shape} {c.dtype}")
    on = colours_on
    if on == "auto":
        if n_vertices == n_faces:
            raise ValueError("colours_on='auto' is ambiguous when V == T; say 'vertices' or 'faces'")
        on = "vertices" if len(c) == n_vertices else "faces"
    expected = n_vertices if on == "vertices" else n_faces
    if len(c) != expected:
        raise ValueError(f"colours has {len(c)} rows; {expected} {on} need colours")
    return _srgb_to_linear(c.astype(np.float64) / 255), on


def overlay_points(
    image: ArrayLike,
    camera: Camera,
    points: ArrayLike,
    colours: ArrayLike,
    radius_px: float = 4.0,
    depth: ArrayLike | None = None,
    depth_tolerance: float = 0.01,
) -> NDArray[np.uint8]:
    """Draw 3D points as filled discs on a copy of ``image`` (height, width, 3) uint8.

    Parameters
    ----------
    points : (N, 3) float, metres; colours : (N, 3) uint8 sRGB (or one (3,) colour for all).
    radius_px : disc radius in pixels.
    depth : (height, width) metres from :func:`depth_image`; a point farther than the surface
        at its centre pixel plus ``depth_tolerance`` (metres) is hidden. None draws every point.

    Nearer discs cover farther ones.
    """
    out = np.array(image, dtype=np.uint8, copy=True)
    if out.shape != (camera.height, camera.width, 3):
        raise ValueError(f"image must be {(camera.height, camera.width, 3)} uint8, got {out.shape}")
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    c = np.broadcast_to(np.asarray(colours, dtype=np.uint8), (len(p), 3))
    xy, distance, ok = camera.project(p)
    ok &= np.isfinite(xy).all(axis=1)
    ok &= (xy[:, 0] > -radius_px - 1) & (xy[:, 0] < camera.width + radius_px)
    ok &= (xy[:, 1] > -radius_px - 1) & (xy[:, 1] < camera.height + radius_px)
    if depth is not None:
        d = np.asarray(depth, dtype=np.float64)
        if d.shape != (camera.height, camera.width):
            raise ValueError(f"depth must be {(camera.height, camera.width)}, got {d.shape}")
        centre = np.rint(xy).astype(np.int64)
        inside = ok & (centre[:, 0] >= 0) & (centre[:, 0] < camera.width)
        inside &= (centre[:, 1] >= 0) & (centre[:, 1] < camera.height)
        surface = np.full(len(p), np.inf)
        surface[inside] = d[centre[inside, 1], centre[inside, 0]]
        ok &= distance <= surface + depth_tolerance
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return out
    reach = math.ceil(radius_px)
    dy, dx = np.mgrid[-reach - 1 : reach + 2, -reach - 1 : reach + 2]
    base = np.floor(xy[idx]).astype(np.int64)
    cols = base[:, 0, None] + dx.ravel()[None, :]
    rows = base[:, 1, None] + dy.ravel()[None, :]
    covered = (cols - xy[idx, 0, None]) ** 2 + (rows - xy[idx, 1, None]) ** 2 <= radius_px**2
    covered &= (cols >= 0) & (cols < camera.width) & (rows >= 0) & (rows < camera.height)
    owner = np.broadcast_to(idx[:, None], cols.shape)[covered]
    pixel = rows[covered] * camera.width + cols[covered]
    # Each covered pixel takes the colour of its nearest point (ties: the lower index).
    order = np.lexsort((owner, distance[owner], pixel))
    pixel, owner = pixel[order], owner[order]
    first = np.concatenate([[True], pixel[1:] != pixel[:-1]])
    flat = out.reshape(-1, 3)
    flat[pixel[first]] = c[owner[first]]
    return out
