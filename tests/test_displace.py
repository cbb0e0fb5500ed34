"""displace: per-scan displacement atlases and examples.usda, checked against the virtual session's truth.

Measured on the quick session (seed 0, arm_05 + torso_04 + reference, level 5): displaced samples that hit the
scan lie 0.24-0.28 mm (mean) / 0.62-0.70 mm (95 %) from the true surface; filled samples 1.4-4.3 mm (mean) /
5.8-23 mm (95 %; the worst in the arm's armpit and open ends); coverage about 0.75-0.77.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from pipeline.asset import AssetLayout
from pipeline.build import StageContext
from pipeline.errors import InputError
from pipeline.executor import SerialExecutor
from pipeline.session import load_session

STAGES = ("ingest", "markers", "solve", "template", "displace")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    from pipeline.build import build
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
                        cage.joint_indices, cage.joint_weights, cage.bind, rig["scans"][s.name]["frames"], {},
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
    from pipeline.build import build

    root, _, _, _ = built
    reports = build(root / "session", root / "asset", stages=STAGES)
    assert all(r.status == "skipped" for r in reports), [(r.stage, r.status) for r in reports]
