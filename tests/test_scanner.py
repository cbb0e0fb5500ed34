"""The ray caster and the virtual WB4, against analytic shapes (sphere, box, cylinders)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.core.raycast import RayCaster
from pipeline.synth.scanner import (
    RangeScan,
    ScannerConfig,
    grazing_dropout_probability,
    head_frame,
    laser_rays,
    scan,
)

NO_MARKERS = (np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8))


def sphere(radius: float, centre, subdivisions: int = 5) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    mesh.apply_translation(centre)
    return mesh


def box(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    mesh = trimesh.creation.box(extents=hi - lo)
    mesh.apply_translation((lo + hi) / 2)
    return mesh


def plane_residual(result: RangeScan, vertices, triangles) -> np.ndarray:
    """Signed distance of each sample from the plane of the triangle it came from."""
    corners = np.asarray(vertices)[np.asarray(triangles)[result.triangle]]
    return np.einsum("ij,ij->i", result.points - corners[:, 0], result.normals_true)


def sample_rays(result: RangeScan, view_of_sample: np.ndarray):
    """The laser ray (origin, unit direction) behind each sample."""
    origins = np.empty((len(view_of_sample), 3))
    directions = np.empty((len(view_of_sample), 3))
    cols = result.grid_shape[1]
    for view in np.unique(result.view[view_of_sample]):
        o, d = laser_rays(result.config, int(view))
        mine = result.view[view_of_sample] == view
        flat = result.pixel[view_of_sample][mine, 0] * cols + result.pixel[view_of_sample][mine, 1]
        origins[mine], directions[mine] = o[flat], d[flat]
    return origins, directions


# --------------------------------------------------------------------------------------------
# ray caster


def test_raycast_hits_sphere_at_analytic_distance_and_misses_are_inf():
    centre, radius = np.array([0.1, 1.0, -0.2]), 0.3
    mesh = sphere(radius, centre)
    caster = RayCaster(mesh.vertices, mesh.faces)
    # The icosphere is inscribed: its surface lies between the sphere and the sphere through
    # its face planes' nearest points.
    r_in = np.min(
        np.abs(np.einsum("ij,ij->i", mesh.vertices[mesh.faces[:, 0]] - centre, caster.face_normals))
    )
    rng = np.random.default_rng(7)
    n = 20000
    origins = centre + rng.normal(size=(n, 3)) * 0.05 + [0.0, 0.0, 2.0]
    targets = centre + rng.uniform(-0.45, 0.45, size=(n, 3))
    directions = targets - origins
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)

    t, tri = caster.first_hits(origins, directions)

    rel = origins - centre
    b = np.einsum("ij,ij->i", rel, directions)
    closest2 = np.einsum("ij,ij->i", rel, rel) - b * b
    outer = closest2 < radius**2
    inner = closest2 < r_in**2
    assert inner.sum() > 5000 and (~outer).sum() > 2000
    assert np.all(tri[~outer] == -1) and np.all(np.isinf(t[~outer]))
    assert np.all(tri[inner] >= 0)
    hit = tri >= 0
    assert np.all(outer[hit])
    t_outer = -b[hit] - np.sqrt(radius**2 - closest2[hit])
    assert np.all(t[hit] >= t_outer - 1e-9)
    t_inner = -b[inner] - np.sqrt(r_in**2 - closest2[inner])
    assert np.all(t[inner] <= t_inner + 1e-9)
    # float64 re-intersection: the hit lies on its triangle's plane to round-off, inside it to
    # Embree's float32 error.
    points = origins[hit] + t[hit, None] * directions[hit]
    v0 = caster.vertices[caster.triangles[tri[hit], 0]]
    assert np.abs(np.einsum("ij,ij->i", points - v0, caster.face_normals[tri[hit]])).max() < 1e-9
    bary = caster.barycentric(points, tri[hit])
    assert bary.min() > -1e-5 and bary.max() < 1 + 1e-5
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-12)
    assert t.dtype == np.float64 and tri.dtype == np.int64


def test_raycast_bounds_and_occlusion_agree_with_first_hits():
    mesh = sphere(0.3, [0.0, 0.0, 0.0], subdivisions=4)
    caster = RayCaster(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(3)
    directions = rng.normal(size=(2000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    origins = np.zeros_like(directions)  # inside: every ray leaves through the shell once
    t, tri = caster.first_hits(origins, directions)
    assert np.all(tri >= 0) and np.all((t > 0.28) & (t <= 0.3 + 1e-9))
    # A secondary ray starting on the surface must not see its own triangle with t_min.
    exits = origins + t[:, None] * directions
    _, tri2 = caster.first_hits(exits, directions, t_min=1e-5)
    assert np.all(tri2 == -1)
    t3, tri3 = caster.first_hits(exits, -directions, t_min=1e-5)
    assert np.all(tri3 >= 0) and np.all(np.abs(t3 - 2 * 0.3) < 0.03)
    # t_max cuts hits off; occluded() answers the same question without the distance.
    t_max = rng.uniform(0.1, 0.5, size=len(t))
    clear = (t_max < t - 1e-6) | (t_max > t + 1e-6)
    _, tri4 = caster.first_hits(origins, directions, t_max=t_max)
    assert np.array_equal((tri4 >= 0)[clear], (t <= t_max)[clear])
    assert np.array_equal(caster.occluded(origins, directions, t_max=t_max)[clear], (t <= t_max)[clear])
    with pytest.raises(ValueError, match="origins"):
        caster.first_hits(np.zeros((3, 2)), np.zeros((3, 2)))


# --------------------------------------------------------------------------------------------
# scanner geometry


def test_sphere_samples_lie_on_the_surface_exactly_without_noise_and_within_4_sigma_with():
    centre, radius = np.array([0.0, 1.2, 0.0]), 0.25
    mesh = sphere(radius, centre)
    exact_cfg = ScannerConfig(y_min=0.9, y_max=1.5, noise_sigma=0.0)
    exact = scan(mesh.vertices, mesh.faces, *NO_MARKERS, exact_cfg, np.random.default_rng(0))
    assert len(exact.points) > 30000
    assert set(np.unique(exact.view)) == {0, 1, 2, 3}
    assert np.abs(plane_residual(exact, mesh.vertices, mesh.faces)).max() < 1e-9
    caster = RayCaster(mesh.vertices, mesh.faces)
    bary = caster.barycentric(exact.points, exact.triangle)
    assert bary.min() > -1e-5

    cfg = ScannerConfig(y_min=0.9, y_max=1.5)
    noisy = scan(mesh.vertices, mesh.faces, *NO_MARKERS, cfg, np.random.default_rng(0))
    sigma = cfg.noise_sigma
    assert np.abs(plane_residual(noisy, mesh.vertices, mesh.faces)).max() <= 4 * sigma + 1e-9
    # The noise is along the laser ray, with the configured spread.
    origins, directions = sample_rays(noisy, np.arange(len(noisy.points)))
    corners = mesh.vertices[mesh.faces[noisy.triangle]]
    t_true = np.einsum("ij,ij->i", corners[:, 0] - origins, noisy.normals_true) / np.einsum(
        "ij,ij->i", directions, noisy.normals_true
    )
    along = noisy.points - origins
    off_ray = np.linalg.norm(along - np.einsum("ij,ij->i", along, directions)[:, None] * directions, axis=1)
    assert off_ray.max() < 1e-9
    residual = np.einsum("ij,ij->i", along, directions) - t_true
    assert 0.95 < residual.std() / sigma < 1.05
    assert abs(residual.mean()) < 0.05 * sigma
    # Analytic sphere: within the tessellation's sagitta plus the noise bound.
    assert np.abs(np.linalg.norm(noisy.points - centre, axis=1) - radius).max() < 4e-5 + 4 * sigma


def test_pitch_is_5mm_horizontally_at_the_axis_and_2mm_vertically():
    # A box whose front face is the axis plane z = 0, seen square-on by head 0.
    mesh = box([-0.3, 1.0, -0.3], [0.3, 1.3, 0.0])
    for sigma, tol in ((0.0, 1e-9), (0.0005, 2e-4)):
        cfg = ScannerConfig(y_min=1.05, y_max=1.25, noise_sigma=sigma)
        result = scan(mesh.vertices, mesh.faces, *NO_MARKERS, cfg, np.random.default_rng(1))
        front = (result.view == 0) & (result.normals_true[:, 2] > 0.99)
        grid = np.full(result.grid_shape, -1)
        grid[result.pixel[front, 0], result.pixel[front, 1]] = np.flatnonzero(front)
        right = (grid[:, :-1] >= 0) & (grid[:, 1:] >= 0)
        up = (grid[:-1] >= 0) & (grid[1:] >= 0)
        p = result.points
        horizontal = np.linalg.norm(p[grid[:, 1:][right]] - p[grid[:, :-1][right]], axis=1)
        vertical = np.linalg.norm(p[grid[1:][up]] - p[grid[:-1][up]], axis=1)
        assert len(horizontal) > 10000 and len(vertical) > 10000
        assert abs(np.median(horizontal) - 0.005) < tol
        assert abs(np.median(vertical) - 0.002) < tol
        # 0.6 m across at 5 mm: 121 samples per row on the face.
        assert abs(int(right.sum(axis=1).max()) + 1 - 121) <= 1


def test_view_geometry_heads_around_the_vertical_axis():
    cfg = ScannerConfig(y_min=0.0, y_max=0.1)
    positions = [head_frame(cfg, k)[0] for k in range(4)]
    np.testing.assert_allclose(positions, [[0, 0, 1.2], [1.2, 0, 0], [0, 0, -1.2], [-1.2, 0, 0]], atol=1e-12)
    origins, directions = laser_rays(cfg, 1)
    assert origins.shape == (cfg.rows * cfg.columns, 3)
    assert cfg.rows == 51 and cfg.columns % 2 == 1
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0)
    assert np.all(directions[:, 1] == 0)  # horizontal fans
    np.testing.assert_allclose(np.unique(origins[:, 1]), cfg.heights())


def _body_with_arm_in_front():
    """A torso-like box with an arm-like horizontal cylinder 5 cm in front of it."""
    body = box([-0.2, 0.9, -0.15], [0.2, 1.5, 0.1])
    arm = trimesh.creation.cylinder(radius=0.05, height=0.7, sections=96)
    arm.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    arm.apply_translation([0.0, 1.25, 0.2])
    mesh = trimesh.util.concatenate([body, arm])
    return mesh, len(body.faces), np.array([1.25, 0.2]), 0.05


def test_triangulation_shadow_leaves_holes_where_the_camera_cannot_see_the_laser_spot():
    mesh, n_body, arm_yz, arm_r = _body_with_arm_in_front()
    cfg = ScannerConfig(y_min=1.0, y_max=1.3, heads=1, noise_sigma=0.0)
    result = scan(mesh.vertices, mesh.faces, *NO_MARKERS, cfg, np.random.default_rng(2))

    # Analytic: every laser ray of head 0 that reaches the body's front face z = 0.1 ...
    origins, directions = laser_rays(cfg, 0)
    t = (0.1 - origins[:, 2]) / directions[:, 2]
    spot = origins + t[:, None] * directions
    on_face = (np.abs(spot[:, 0]) < 0.18) & (spot[:, 1] > 0.92) & (spot[:, 1] < 1.48)
    laser_clear = np.abs(spot[:, 1] - arm_yz[0]) > 1.03 * arm_r
    # ... and the distance, in the Y-Z plane, from the arm's axis to the spot -> camera segment.
    camera = origins + np.array([0.0, cfg.camera_baseline, 0.0])
    a, b = spot[:, 1:], camera[:, 1:]
    u = np.clip(np.einsum("ij,ij->i", arm_yz - a, b - a) / np.einsum("ij,ij->i", b - a, b - a), 0, 1)
    clearance = np.linalg.norm(a + u[:, None] * (b - a) - arm_yz, axis=1)
    shadowed = on_face & laser_clear & (clearance < 0.97 * arm_r)
    lit = on_face & laser_clear & (clearance > 1.03 * arm_r)
    assert shadowed.sum() > 500 and lit.sum() > 5000

    cols = result.grid_shape[1]
    recorded = np.zeros(len(origins), dtype=bool)
    recorded[result.pixel[:, 0] * cols + result.pixel[:, 1]] = True
    assert not recorded[shadowed].any()
    assert recorded[lit].all()

    # With the camera at the laser (no baseline) the same spots come back: the holes are the
    # camera's, not the laser's.
    no_baseline = ScannerConfig(y_min=1.0, y_max=1.3, heads=1, noise_sigma=0.0, camera_baseline=0.0)
    again = scan(mesh.vertices, mesh.faces, *NO_MARKERS, no_baseline, np.random.default_rng(2))
    recorded[:] = False
    recorded[again.pixel[:, 0] * cols + again.pixel[:, 1]] = True
    assert recorded[shadowed].all()

    # Depth jumps are holes, not skins: no face joins the arm to the body, and faces face the head.
    on_body = result.triangle < n_body
    faces = result.faces
    assert len(faces) > 20000
    assert np.all(on_body[faces].all(axis=1) | (~on_body[faces]).all(axis=1))
    p = result.points
    normals = np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])
    assert np.all(normals[:, 2] > 0)


def test_grazing_returns_fade_out_and_stop_at_the_limit():
    cyl = trimesh.creation.cylinder(radius=0.2, height=0.6, sections=720)
    cyl.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    cyl.apply_translation([0.0, 1.2, 0.0])
    cfg = ScannerConfig(y_min=1.0, y_max=1.4, heads=1, noise_sigma=0.0)
    result = scan(cyl.vertices, cyl.faces, *NO_MARKERS, cfg, np.random.default_rng(4))

    origins, directions = laser_rays(cfg, 0)
    caster = RayCaster(cyl.vertices, cyl.faces)
    _, tri = caster.first_hits(origins, directions)
    hit = tri >= 0
    incidence = np.degrees(
        np.arccos(np.abs(np.einsum("ij,ij->i", directions[hit], caster.face_normals[tri[hit]])))
    )
    cols = result.grid_shape[1]
    recorded = np.zeros(len(origins), dtype=bool)
    recorded[result.pixel[:, 0] * cols + result.pixel[:, 1]] = True
    kept = recorded[hit]

    sample_dirs = directions[result.pixel[:, 0] * cols + result.pixel[:, 1]]
    sample_angle = np.degrees(np.arccos(np.abs(np.einsum("ij,ij->i", sample_dirs, result.normals_true))))
    assert sample_angle.max() < cfg.grazing_max_deg

    steep = incidence < cfg.grazing_soft_deg
    assert kept[steep].all()
    beyond = incidence >= cfg.grazing_max_deg
    assert beyond.sum() > 200 and not kept[beyond].any()
    band = ~steep & ~beyond
    expected = (1 - grazing_dropout_probability(incidence[band], cfg)).sum()
    spread = np.sqrt(
        (
            grazing_dropout_probability(incidence[band], cfg)
            * (1 - grazing_dropout_probability(incidence[band], cfg))
        ).sum()
    )
    assert 0 < kept[band].sum() < band.sum()
    assert abs(kept[band].sum() - expected) < 5 * spread
    # Fewer returns the closer to the limit.
    inner_band = band & (incidence < 70)
    outer_band = band & (incidence >= 70)
    assert kept[inner_band].mean() > kept[outer_band].mean() + 0.3


def test_every_visible_marker_shows_its_colour_within_the_dot_radius():
    centre, radius = np.array([0.0, 1.2, 0.0]), 0.25
    mesh = sphere(radius, centre)
    rng = np.random.default_rng(11)
    # Markers on the tessellated surface, at least 4 dot radii apart.
    markers = []
    while len(markers) < 80:
        f = rng.integers(len(mesh.faces))
        w = rng.dirichlet([1, 1, 1])
        p = w @ mesh.vertices[mesh.faces[f]]
        if all(np.linalg.norm(p - q) > 0.02 for q in markers):
            markers.append(p)
    markers = np.array(markers)
    palette = np.array(
        [
            [255, 0, 0],
            [0, 200, 0],
            [0, 0, 255],
            [255, 255, 0],
            [255, 0, 255],
            [0, 255, 255],
            [20, 20, 20],
            [255, 128, 0],
        ],
        dtype=np.uint8,
    )
    colours = palette[np.arange(len(markers)) % len(palette)]
    cfg = ScannerConfig(y_min=0.9, y_max=1.5)
    result = scan(mesh.vertices, mesh.faces, markers, colours, cfg, rng)

    caster = RayCaster(mesh.vertices, mesh.faces)
    normals = (markers - centre) / radius
    tol = 6 * cfg.colour_noise + 1  # far from any other palette colour or the skin
    checked = 0
    for view in range(cfg.heads):
        position, _, _ = head_frame(cfg, view)
        heads = position + markers * [0, 1, 0]
        to_head = heads - markers
        cos = np.einsum("ij,ij->i", to_head / np.linalg.norm(to_head, axis=1, keepdims=True), normals)
        cams = heads + np.array([0.0, cfg.camera_baseline, 0.0])
        rng_cam = np.linalg.norm(cams - markers, axis=1)
        cam_free = ~caster.occluded(
            markers, (cams - markers) / rng_cam[:, None], t_max=rng_cam - 1e-5, t_min=1e-4
        )
        visible = (
            (cos > np.cos(np.radians(45)))
            & cam_free
            & (markers[:, 1] > cfg.y_min + 0.01)
            & (markers[:, 1] < cfg.y_max - 0.01)
        )
        for m in np.flatnonzero(visible):
            near = (result.view == view) & (
                np.linalg.norm(result.points - markers[m], axis=1) <= cfg.dot_radius
            )
            match = np.abs(result.colours[near].astype(int) - colours[m]).max(axis=1) <= tol
            assert match.any(), f"marker {m} not seen by head {view}"
            checked += 1
    assert checked >= 25
    # Colour is decided on the true surface: well inside a dot it is the dot's, well outside skin.
    dist = np.linalg.norm(result.points[:, None, :] - markers[None, :, :], axis=2)
    nearest = dist.argmin(axis=1)
    inside = dist.min(axis=1) < cfg.dot_radius - 4 * cfg.noise_sigma
    outside = dist.min(axis=1) > cfg.dot_radius + 4 * cfg.noise_sigma
    diff_in = np.abs(result.colours[inside].astype(int) - colours[nearest[inside]]).max(axis=1)
    diff_out = np.abs(result.colours[outside].astype(int) - np.array(cfg.skin_colour)).max(axis=1)
    assert inside.sum() > 100 and diff_in.max() <= tol
    assert diff_out.max() <= tol
    assert 1.0 < np.abs(result.colours[outside].astype(float) - cfg.skin_colour).std() < 3.0


def test_same_seed_same_bytes_different_seed_different_noise():
    mesh = sphere(0.2, [0.0, 1.0, 0.0], subdivisions=4)
    markers = mesh.vertices[[0, 50, 100]]
    colours = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], dtype=np.uint8)
    cfg = ScannerConfig(y_min=0.85, y_max=1.15, pitch_horizontal=0.01, pitch_vertical=0.005)
    a = scan(mesh.vertices, mesh.faces, markers, colours, cfg, np.random.default_rng(5))
    b = scan(mesh.vertices, mesh.faces, markers, colours, cfg, np.random.default_rng(5))
    c = scan(mesh.vertices, mesh.faces, markers, colours, cfg, np.random.default_rng(6))
    for name in ("points", "colours", "faces", "view", "pixel", "triangle", "normals_true"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
    assert a.points.dtype == np.float64 and a.colours.dtype == np.uint8 and a.faces.dtype == np.int64
    assert a.view.dtype == np.int8 and a.triangle.dtype == np.int64
    assert not a.points.flags.writeable
    common = min(len(a.points), len(c.points))
    assert not np.array_equal(a.points[:common], c.points[:common])
    # Only the grazing fringe depends on the seed; the bulk of the samples is the same.
    key_a = set(map(tuple, np.column_stack([a.view, a.pixel])))
    key_c = set(map(tuple, np.column_stack([c.view, c.pixel])))
    assert len(key_a & key_c) > 0.9 * len(key_a)


def test_upper_body_sized_box_at_paper_pitch_gives_paper_sized_scan():
    # A torso-sized block over the paper's upper-body height range.
    mesh = box([-0.25, 0.8, -0.15], [0.25, 1.7, 0.15])
    cfg = ScannerConfig(y_min=0.8, y_max=1.7)
    result = scan(mesh.vertices, mesh.faces, *NO_MARKERS, cfg, np.random.default_rng(0))
    assert 100_000 <= len(result.points) <= 300_000
    assert result.grid_shape == (451, 361)
    # Closed faces: every view's range image is a near-complete triangulated sheet.
    assert len(result.faces) > 1.8 * len(result.points) * 0.9
    assert result.faces.max() < len(result.points)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="y_max"):
        ScannerConfig(y_min=1.0, y_max=0.5)
    with pytest.raises(ValueError, match="pitch_horizontal"):
        ScannerConfig(y_min=0.0, y_max=1.0, pitch_horizontal=0.0)
    with pytest.raises(ValueError, match="grazing"):
        ScannerConfig(y_min=0.0, y_max=1.0, grazing_soft_deg=85.0)
    mesh = sphere(0.2, [0, 1, 0], subdivisions=2)
    cfg = ScannerConfig(y_min=0.9, y_max=1.1)
    with pytest.raises(ValueError, match="marker_colours"):
        scan(mesh.vertices, mesh.faces, np.zeros((2, 3)), np.zeros((2, 3)), cfg, np.random.default_rng(0))
    with pytest.raises(TypeError, match="Generator"):
        scan(mesh.vertices, mesh.faces, *NO_MARKERS, cfg, 0)
    assert all("=" in line for line in cfg.comments()[1:])
