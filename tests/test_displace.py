"""displace: per-scan displacement atlases and examples.usda, checked against the virtual session's truth.

The fixture builds the quick session's reference, arm_05 and torso_04 (seed 0) through the displace stage, the
template refitted to the three scans (§4.3). Displaced samples that hit the scan lie within 0.5 mm (mean) of the
true surface; filled samples within a few millimetres (the worst at the hands, which the cage's hand cannot follow,
and the arm's open ends). The whole sessions' figures are in docs/results.md, their keys in docs/metrics.md.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from pipeline.asset import AssetLayout
from pipeline.builder import StageContext
from pipeline.errors import InputError
from pipeline.executor import SerialExecutor
from pipeline.session import load_session

STAGES = ("ingest", "markers", "solve", "template", "displace")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    from pipeline.builder import build
    from pipeline.synth.session import synthesize

    root = tmp_path_factory.mktemp("displace")
    synthesize(root / "session", "quick", seed=0, only=("arm_05", "torso_04"))
    reports = build(root / "session", root / "asset", stages=STAGES)
    return root, AssetLayout(root / "asset"), load_session(root / "session"), reports


def _jobs(layout: AssetLayout, session):
    from pipeline.stages.displace import DisplaceConfig, DisplaceJob
    from pipeline.usd.cage import read_cage
    from pipeline.usd.skeleton import read_skeleton

    cage = read_cage(layout.cage_layer)
    rig = read_skeleton(layout.skeleton_layer)
    return [DisplaceJob(s.name, s.dataset, layout.scan_layer(s.name), Path("unused.exr"), cage.points, cage.faces,
                        cage.joint_indices, cage.joint_weights, cage.bind, rig.poses[s.name].frames, {},
                        cage.atlas_gutter, DisplaceConfig(level=cage.atlas_level)) for s in session.scans]


def test_stage_ran(built):
    _, _, _, reports = built
    assert reports[-1].stage == "displace" and reports[-1].status == "ran"


def test_atlases_exist_finite_with_binary_coverage(built):
    from pipeline.formats.exr import read_atlas

    _, layout, session, _ = built
    for scan in session.scans:
        path = layout.displacement_texture(scan.name)
        assert path.is_file(), path
        d, c, meta = read_atlas(path)
        assert meta.scan == scan.name and meta.level == 5  # the cage's atlas level
        assert np.isfinite(d).all() and np.isfinite(c).all()
        assert set(np.unique(c)) <= {0.0, 1.0}
        assert 0.3 <= c.mean() <= 1.0


def test_examples_layer_lists_every_scan(built):
    from pxr import Usd

    _, layout, session, _ = built
    stage = Usd.Stage.Open(str(layout.examples_layer))
    prims = {p.GetAttribute("posable:example:scan").Get(): p for p in stage.GetPrimAtPath("/Examples").GetChildren()}
    assert set(prims) == {s.name for s in session.scans}
    for scan in session.scans:
        prim = prims[scan.name]
        assert prim.GetAttribute("posable:example:dataset").Get() == scan.dataset
        assert prim.GetAttribute("posable:example:texture").Get().path == f"./displacement/{scan.name}.exr"
        assert 0.3 <= prim.GetAttribute("posable:example:coverage").Get() <= 1.0
        assert prim.GetAttribute("posable:example:level").Get() == 5
        assert prim.GetAttribute("posable:example:coverage").IsCustom()
    assert stage.GetRootLayer().customLayerData["posable"]["stage"] == "displace"


def test_displaced_surface_matches_truth(built):
    from pipeline.core.closest import distance_to_mesh
    from pipeline.stages.displace import displace_scan

    _, layout, session, _ = built
    triangles = np.load(session.truth_dir / "subject.npz")["triangles"]
    for job in _jobs(layout, session):
        truth = np.load(session.truth_dir / "scans" / f"{job.scan}.npz")["surface"]
        filled, measured, positions, normals = displace_scan(job)
        assert np.isfinite(filled).all()
        displaced = positions + filled[:, None] * normals
        near, _ = distance_to_mesh(displaced[measured], truth, triangles)
        far, _ = distance_to_mesh(displaced[~measured], truth, triangles)
        assert near.mean() < 1.5e-3 and np.percentile(near, 95) < 3e-3, (job.scan, near.mean())
        assert far.mean() < 6e-3, (job.scan, far.mean())


def test_job_pickles(built):
    from pipeline.stages.displace import _displace_one

    _, layout, session, _ = built
    job = _jobs(layout, session)[0]
    assert pickle.loads(pickle.dumps(job)).scan == job.scan
    assert pickle.loads(pickle.dumps(_displace_one)) is _displace_one


def test_low_coverage_stops_naming_the_scan(built):
    from pipeline.stages import displace

    _, layout, session, _ = built
    before = layout.examples_layer.read_bytes()
    context = StageContext(layout, session, SerialExecutor())
    with pytest.raises(InputError, match=r"scan '\w+'.*coverage 0\.\d+"):
        displace.run(context, displace.DisplaceConfig(min_coverage=0.99))
    assert layout.examples_layer.read_bytes() == before


def test_rerun_skips(built):
    from pipeline.builder import build

    root, _, _, _ = built
    reports = build(root / "session", root / "asset", stages=STAGES)
    assert all(r.status == "skipped" for r in reports), [(r.stage, r.status) for r in reports]


def test_template_was_refitted_to_every_scan(built):
    from pipeline.asset import read_layer_stamp
    from pipeline.usd.cage import read_cage

    _, layout, session, _ = built
    cage = read_cage(layout.cage_layer)
    r = cage.report
    assert r["refit"] and r["refitExamples"] == len(session.scans) and r["refitLevel"] == 3
    shift = np.linalg.norm(cage.points - cage.fit_points, axis=1)
    assert shift.max() > 1e-4  # the refit moved the cage (posable:cage:fitPoints keeps where it was)
    # A few-scan session moves single control points by centimetres (the bounds; a blow-up moves them metres).
    assert 0 < r["refitShiftMeanMm"] < 10 and r["refitShiftMaxMm"] < 60
    # Three scans give each control vertex at most six measurements (with the mirror's), and the hands' are the least
    # sure: the wrist's and hand's control points move most, and the mean |d| may rise a little, hence 1.1x; the whole
    # quick and paper sessions' refits lower it (docs/results.md).
    assert r["refitMeanAbsDisplacementAfterMm"] <= 1.1 * r["refitMeanAbsDisplacementBeforeMm"]
    assert 0.3 < r["refitCoverageAfter"] <= 1.0
    np.testing.assert_allclose(cage.points[cage.point_mirror] * [-1, 1, 1], cage.points, atol=1e-6)  # float32
    inputs = read_layer_stamp(layout.cage_layer)["inputs"]
    assert {f"scans/{s.name}.usdc" for s in session.scans} <= set(inputs)


def test_evaluation_section_against_truth(built):
    from pipeline.metrics import displacement

    _, layout, session, _ = built
    assert displacement.needs(layout, session) == layout.examples_layer
    result = displacement.section(layout, session, session.truth_dir)
    assert set(result["per_scan"]) == {s.name for s in session.scans}
    assert 0.3 <= result["coverage"]["min"] <= result["coverage"]["mean"] <= 1.0
    assert result["measured_error_mm"]["mean"] < 0.5 and result["measured_error_mm"]["p95"] < 1.5
    assert 0 < result["filled_error_mm"]["mean"] < 6.0
    assert all(len(row) == 2 for row in displacement.rows(result))


def test_pictures_are_written_with_their_sizes(built, tmp_path):
    import OpenImageIO as oiio

    from pipeline.pictures.displacement import displacement_pictures

    _, layout, _, _ = built
    paths = displacement_pictures(layout.root, tmp_path, "arm_05", width=160)
    assert [p.name for p in paths] == ["displacement_arm_05.png", "displacement_arm_05_measured.png",
                                       "displacement_arm_05_filled.png", "displacement_arm_05_surface.png"]
    sizes = []
    for path in paths:
        spec = oiio.ImageInput.open(str(path)).spec()
        sizes.append((spec.width, spec.height, spec.nchannels))
    panel = sizes[1]
    assert panel[0] == 160 and sizes[2] == sizes[3] == panel
    assert sizes[0][0] == 8 + 3 * (160 + 8) and sizes[0][1] > panel[1]  # three captioned panels in a row
    default = displacement_pictures(layout.root, tmp_path / "default", width=120)  # first non-reference example
    assert default[0].name == "displacement_arm_05.png"


def _srgb_to_linear(c):
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def test_picture_colours_on_a_known_field(built, tmp_path):
    import shutil

    from pipeline.asset import AssetLayout
    from pipeline.formats.exr import AtlasMeta, read_atlas, write_atlas
    from pipeline.pictures.displacement import (
        NEGATIVE,
        POSITIVE,
        ZERO,
        colour_scale,
        displacement_colours,
        displacement_panels,
    )
    from pipeline.pictures.render import BACKGROUND

    _, layout, _, _ = built
    np.testing.assert_array_equal(displacement_colours(np.array([0.0, -0.01, 0.01, 0.5]), 0.01),
                                  np.array([ZERO, NEGATIVE, POSITIVE, POSITIVE], dtype=np.uint8))
    copy = AssetLayout(tmp_path / "asset")
    for part in ("template", "rig"):
        shutil.copytree(layout.root / part, copy.root / part)
    d, c, meta = read_atlas(layout.displacement_texture("arm_05"))
    for value in (0.0, 0.004, -0.001):  # 4 mm is past the 2 mm floor of the scale
        write_atlas(copy.displacement_texture("arm_05"), np.full_like(d, value), np.ones_like(c),
                    AtlasMeta("arm_05", meta.level))
        stored = float(np.float32(value))
        colour = displacement_colours(np.array([stored]), colour_scale(np.array([stored]), np.array([True])))[0]
        assert np.argmax(colour) == 2 and (colour[1] > 150 if value > 0 else colour[0] > 100 if value < 0 else True)
        panels, captions = displacement_panels(copy.root, "arm_05", width=160)
        image = panels[1].reshape(-1, 3).astype(float)
        surface = np.abs(image - BACKGROUND).sum(axis=1) > 30
        surface[-(160 // 8):] = False  # not the colour bar's rows
        assert surface.mean() > 0.05
        # Shading scales the albedo in linear light: every surface pixel has the colour's linear channel ratios.
        linear = _srgb_to_linear(image[surface] / 255)
        hue = linear / linear.sum(axis=1, keepdims=True)
        expected = _srgb_to_linear(colour.astype(float) / 255)
        np.testing.assert_allclose(np.median(hue, axis=0), expected / expected.sum(), atol=0.02)
        assert "100 % measured" in captions[1]


def test_holes_have_a_colour_of_their_own_before_filling(built):
    from pipeline.pictures.displacement import HOLE, ZERO, displacement_colours, example_surface, measured_colours

    _, layout, _, _ = built
    ex = example_surface(layout.root, "arm_05")
    d, measured = ex["displacement"], ex["measured"]
    assert 0 < measured.mean() < 1  # arm_05 has holes
    colours = measured_colours(d, measured, 0.01)
    np.testing.assert_array_equal(colours[~measured], np.tile(HOLE.astype(np.uint8), ((~measured).sum(), 1)))
    np.testing.assert_array_equal(colours[measured], displacement_colours(d[measured], 0.01))
    # Grey is far from every colour of the scale, a measured zero's blue included.
    scale = displacement_colours(np.linspace(-0.01, 0.01, 201), 0.01).astype(float)
    assert np.abs(scale - HOLE).sum(axis=1).min() > 100 and np.abs(ZERO - HOLE).sum() > 100


def test_a_cage_layer_without_fit_points_reads_back_its_points(built, tmp_path):
    import shutil

    from pipeline.usd.cage import cage_stage, read_cage

    _, layout, _, _ = built
    cage = read_cage(layout.cage_layer)
    shutil.copytree(layout.skeleton_layer.parent, tmp_path / "rig")
    layer = cage_stage(cage.points, cage.faces, cage.joint_indices, cage.joint_weights, cage.st, cage.point_mirror,
                       cage.face_mirror, cage.face_datasets, cage.point_names, cage.atlas_level, cage.atlas_gutter,
                       {"refit": False})
    path = tmp_path / "template" / "cage.usda"
    path.parent.mkdir()
    assert layer.Export(str(path))
    again = read_cage(path)
    assert not again.report["refit"]
    np.testing.assert_array_equal(again.fit_points, again.points)
    np.testing.assert_array_equal(again.points, cage.points)
    with pytest.raises(ValueError, match="fit_points"):
        cage_stage(cage.points, cage.faces, cage.joint_indices, cage.joint_weights, cage.st, cage.point_mirror,
                   cage.face_mirror, cage.face_datasets, cage.point_names, cage.atlas_level, cage.atlas_gutter, {},
                   fit_points=cage.points[:3])
