"""A session of the reference scan alone builds through compose: the body is the reference's displacement in
every pose (the ``static`` model), not a crash for want of data sets to blend."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def reference_only(tmp_path_factory):
    from pipeline.builder import build
    from pipeline.synth.session import synthesize

    root = tmp_path_factory.mktemp("reference_only")
    synthesize(root / "session", "quick", seed=0, only=())
    reports = build(root / "session", root / "asset")
    return root / "asset", reports


def test_builds_and_validates(reference_only):
    from pipeline.usd.validation import validate_asset

    asset, reports = reference_only
    assert reports[-1].stage == "compose" and reports[-1].status == "ran"
    errors = [f for f in validate_asset(asset / "asset.usda") if f.severity == "error"]
    assert not errors, errors


def test_every_pose_carries_the_reference_displacement(reference_only):
    from pipeline.body.model import PosableBody
    from pipeline.formats.exr import read_atlas

    asset, _ = reference_only
    body = PosableBody.load(asset, method="knn")
    static = PosableBody.load(asset, method="static")
    reference, _, _ = read_atlas(asset / "displacement" / "reference.exr")
    half = np.sqrt(0.5)
    bent = body.make_pose(rotations={"l_shoulder": (half, 0.0, 0.0, half)}, angles={"l_elbow": 1.0})
    for pose in (body.rest_pose(), bent):
        np.testing.assert_array_equal(body.evaluate(pose, level=3), static.evaluate(pose, level=3))
    posed, _, _ = read_atlas(asset / "poses" / "reach.exr")
    np.testing.assert_array_equal(posed, reference)
