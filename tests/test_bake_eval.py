"""posable evaluate's ``bake`` section (pipeline.metrics.bake): baked takes against the motion take's true surfaces.

The fixture is a copy of the small composed asset (tests/conftest.py, level 5), so the takes baked here never reach
the tests that share the original. A few frames of the session's BVH take are baked (frames 1-31: the true surfaces
at 1 and 31)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main

TAKE = "reach_wave_twist"
FRAMES = (1, 31)
"""The baked range; the truth has surfaces at 1, 31, 61 and 91."""


@pytest.fixture(scope="module")
def asset(composed_asset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("bake_eval") / "asset"
    shutil.copytree(composed_asset, root, ignore=shutil.ignore_patterns("anim"))
    return root


@pytest.fixture(scope="module")
def session(small_session: Path):
    from pipeline.session import load_session

    return load_session(small_session)


def _section(asset: Path, session) -> dict:
    from pipeline.asset import open_asset
    from pipeline.metrics import bake as bake_section

    layout, _ = open_asset(asset)
    return bake_section.section(layout, session, session.truth_dir)


def test_without_a_baked_take_the_section_says_why(asset, session) -> None:
    from pipeline.asset import open_asset
    from pipeline.metrics import bake as bake_section
    from pipeline.metrics import sections

    assert "bake" in [m.NAME for m in sections()]
    layout, _ = open_asset(asset)
    assert bake_section.needs(layout, session).is_file()  # a composed asset: the section runs, and says why
    assert not (asset / "anim").exists()
    s = _section(asset, session)
    assert s["takes"] == {} and "no take of the asset was baked from the virtual take reach_wave_twist" in s["skipped"]
    assert bake_section.rows(s) == [("baked take vs truth", f"skipped: {s['skipped']}")]


def test_the_section_measures_the_shot_as_the_body_at_the_solved_poses(asset, session, small_session) -> None:
    from pipeline.body.model import PosableBody
    from pipeline.core.kinematics import Poses
    from pipeline.metrics.interpolation import TrueSurface, distance_stats, sample_regions
    from pipeline.metrics.truth import motion_truth, subject_truth
    from pipeline.motion.retarget import MOCAP_RETARGET
    from pipeline.motion.takes import load_motion, load_rig

    bvh = small_session / "motion" / f"{TAKE}.bvh"
    a, b = FRAMES
    assert main(["bake", str(asset), str(bvh), "--take", "few", "--frames", f"{a}-{b}"]) == 0
    assert main(["bake", str(asset), str(bvh), "--take", "few", "--stitch", "--frames", f"{a}-{b}"]) == 0
    assert main(["bake", str(asset), str(bvh), "--take", "farm", "--frames", "50-52"]) == 0  # never stitched
    clean = _section(asset, session)
    assert "skipped" not in clean and sorted(clean["takes"]) == ["few"]
    assert clean["not_measured"] == {"farm": "not stitched (no shot.usda): run 'posable bake ... --stitch'"}
    got = clean["takes"]["few"]
    assert (got["motion"], got["kind"], got["frames"], got["frame_numbers"]) == (TAKE, "bvh", 2, list(FRAMES))

    # Independently: the body at the poses the bake solved (the BVH retargeted), against the same true surfaces.
    body = PosableBody.load(asset, method="knn", k=8)
    poses = load_motion(bvh, load_rig(asset / "rig" / "skeleton.usda"), MOCAP_RETARGET).poses
    truth = motion_truth(session.truth_dir, TAKE)
    triangles = np.asarray(subject_truth(session.truth_dir)["triangles"], dtype=np.int64)
    distances = {}
    for frame in FRAMES:
        i = frame - 1  # BVH frames count from 1
        x = body.evaluate_many(Poses(poses.base_translation[i:i + 1], poses.rotations[i:i + 1],
                                     poses.angles[i:i + 1]))[0]
        j = list(truth["surface_frames"]).index(frame)
        surface = TrueSurface(np.asarray(truth["surfaces"][j], dtype=np.float64), triangles)
        distances[frame] = surface.distance(x.astype(np.float32).astype(np.float64))  # as USD stores the points
    want = distance_stats(np.concatenate(list(distances.values())))
    for key in ("mean_mm", "p95_mm", "max_mm"):
        assert got[key] == pytest.approx(want[key], rel=1e-9, abs=1e-9), key
    for frame in FRAMES:
        assert got["per_frame"][str(frame)] == pytest.approx(distances[frame].mean() * 1000.0, rel=1e-9)
    regions = sample_regions(body, body.level)
    assert sorted(got["regions"]) == sorted(regions)
    for region, mask in regions.items():
        want_r = distance_stats(np.concatenate([d[mask] for d in distances.values()]))
        assert got["regions"][region]["mean_mm"] == pytest.approx(want_r["mean_mm"], rel=1e-9), region
    assert 0.5 < got["mean_mm"] < 10.0  # the take plays: the rest pose is tens of millimetres off at these frames

    # A corrupted bake: every point of the chunk pushed 5 mm out along its normal. At frame 1 (the rest pose,
    # where the body lies within a millimetre of the truth) that is 5 mm more; at 31, where the body is off by
    # several millimetres either way, it moves points inside the truth closer, so less.
    from pxr import Sdf, Vt

    chunk = asset / "anim" / "few" / f"few.{a}-{b}.usdc"
    layer = Sdf.Layer.FindOrOpen(str(chunk))
    points, normals = (Sdf.Path(f"/Body/Rig/surface.{n}") for n in ("points", "normals"))
    for t in layer.ListTimeSamplesForPath(points):
        p = np.asarray(layer.QueryTimeSample(points, t)) + 0.005 * np.asarray(layer.QueryTimeSample(normals, t))
        layer.SetTimeSample(points, t, Vt.Vec3fArray.FromNumpy(p.astype(np.float32)))
    assert layer.Save()
    del layer
    bad = _section(asset, session)["takes"]["few"]
    rise = {f: bad["per_frame"][f] - got["per_frame"][f] for f in got["per_frame"]}
    print(f"clean {got['per_frame']} mm, offset by 5 mm: {bad['per_frame']} mm (rise {rise})")
    assert got["per_frame"]["1"] < 1.5 and 4.0 < rise["1"] < 5.1, rise
    assert bad["mean_mm"] > got["mean_mm"] + 1.0 and rise["31"] > 0.5, rise
