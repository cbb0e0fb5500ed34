"""CPU rendering and PNG output: pictures of an analytic sphere measured against geometry."""

from __future__ import annotations

import math

import numpy as np
import OpenImageIO as oiio
import pytest
import trimesh

from pipeline.formats.images import contact_sheet, write_png
from pipeline.pictures.render import (
    BACKGROUND,
    VIEWS,
    depth_image,
    frame_bounds,
    look_at,
    overlay_points,
    render_mesh,
)

RADIUS = 0.3
DISTANCE = 2.0


@pytest.fixture(scope="module")
def ball():
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)
    return mesh.vertices, mesh.faces


def camera(width=160, height=120):
    return look_at([0.0, 0.0, DISTANCE], [0.0, 0.0, 0.0], fov_deg=30.0, width=width, height=height)


def test_sphere_render_is_lit_in_the_middle_background_in_the_corners_and_the_right_size(ball):
    cam = camera()
    image = render_mesh(*ball, cam)
    assert image.shape == (120, 160, 3) and image.dtype == np.uint8
    centre = image[60, 80].astype(int)
    assert np.all(image[0, 0] == BACKGROUND) and np.all(image[-1, -1] == BACKGROUND)
    assert np.any(centre != BACKGROUND) and centre.min() > 100
    # The silhouette: a disc of angular radius asin(r / d).
    covered = np.any(image != np.asarray(BACKGROUND, dtype=np.uint8), axis=2).sum()
    radius_px = math.tan(math.asin(RADIUS / DISTANCE)) / math.tan(math.radians(15.0)) * 60
    assert abs(covered / (math.pi * radius_px**2) - 1) < 0.03
    # The key light comes from the upper left: that side is brighter than the lower right.
    assert image[45, 65].astype(int).sum() > image[75, 95].astype(int).sum()


def test_per_vertex_and_per_face_colours_tint_the_surface(ball):
    vertices, faces = ball
    cam = camera()
    red_v = np.tile(np.array([[220, 30, 30]], dtype=np.uint8), (len(vertices), 1))
    blue_f = np.tile(np.array([[30, 30, 220]], dtype=np.uint8), (len(faces), 1))
    red = render_mesh(vertices, faces, cam, red_v)[60, 80].astype(int)
    blue = render_mesh(vertices, faces, cam, blue_f, colours_on="faces", smooth=False)[60, 80].astype(int)
    assert red[0] > 2 * red[2] and blue[2] > 2 * blue[0]
    with pytest.raises(ValueError, match="rows"):
        render_mesh(vertices, faces, cam, red_v[:10])


def test_depth_and_marker_overlay_hide_points_behind_the_surface(ball):
    cam = camera()
    depth = depth_image(*ball, cam)
    assert np.isinf(depth[0, 0])
    assert abs(depth[60, 80] - (DISTANCE - RADIUS)) < 1e-3
    front = np.array([[0.0, 0.0, RADIUS], [0.1, 0.1, math.sqrt(RADIUS**2 - 0.02)]])
    back = np.array([[0.0, 0.05, -RADIUS]])
    image = render_mesh(*ball, cam)
    marked = overlay_points(
        image, cam, np.vstack([front, back]), [[0, 255, 0], [0, 255, 0], [255, 0, 255]], depth=depth
    )
    xy, _, _ = cam.project(np.vstack([front, back]))
    for x, y in np.rint(xy[:2]).astype(int):
        assert tuple(marked[y, x]) == (0, 255, 0)
    x, y = np.rint(xy[2]).astype(int)
    assert tuple(marked[y, x]) == tuple(image[y, x])  # hidden behind the sphere
    assert not np.any(np.all(marked == [255, 0, 255], axis=2))
    # Discs have the requested radius.
    single = overlay_points(image, cam, front[:1], [0, 255, 0], radius_px=5.0)
    area = np.all(single == [0, 255, 0], axis=2).sum()
    assert abs(area - math.pi * 25) < 12


def test_frame_bounds_keeps_the_box_in_the_picture_from_every_view():
    lo, hi = np.array([-0.3, 0.8, -0.15]), np.array([0.3, 1.7, 0.15])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    for view in VIEWS:
        cam = frame_bounds(lo, hi, view, width=200, height=300)
        xy, _, in_front = cam.project(corners)
        assert in_front.all()
        assert np.all((xy[:, 0] >= 0) & (xy[:, 0] <= 199) & (xy[:, 1] >= 0) & (xy[:, 1] <= 299)), view
        # ... and fills it: some corner is near an edge.
        margin = np.minimum.reduce([xy[:, 0], 199 - xy[:, 0], xy[:, 1], 299 - xy[:, 1]])
        assert margin.min() < 20, view
    front = frame_bounds(lo, hi, "front")
    assert front.eye[2] > 1.0 and abs(front.eye[0]) < 1e-9


def test_png_written_atomically_reads_back_with_the_right_size_and_pixels(tmp_path, ball):
    image = render_mesh(*ball, camera(96, 64))
    path = tmp_path / "pictures" / "ball.png"
    write_png(path, image)
    write_png(tmp_path / "again.png", image)
    assert path.read_bytes() == (tmp_path / "again.png").read_bytes()
    reader = oiio.ImageInput.open(str(path))
    spec = reader.spec()
    pixels = reader.read_image(oiio.UINT8)
    reader.close()
    assert (spec.width, spec.height, spec.nchannels) == (96, 64, 3)
    assert np.array_equal(pixels, image)
    assert sorted(p.name for p in path.parent.iterdir()) == ["ball.png"]
    with pytest.raises(ValueError, match="uint8"):
        write_png(tmp_path / "bad.png", image.astype(np.float32))


def test_contact_sheet_tiles_and_labels(ball):
    tiles = [np.full((40, 60, 3), v, dtype=np.uint8) for v in (50, 100, 150)]
    sheet = contact_sheet(tiles, columns=2, gap=4)
    assert sheet.shape == (4 + 2 * (40 + 4), 4 + 2 * (60 + 4), 3)
    assert np.all(sheet[4:44, 68:128] == 100) and np.all(sheet[48:88, 4:64] == 150)
    labelled = contact_sheet(tiles, columns=2, gap=4, labels=["front", "back", "left"])
    assert labelled.shape[0] > sheet.shape[0]
    strip = labelled[44:66, 4:64]
    assert strip.min() < 128  # dark text in the label strip under the first tile
