"""Same input, same bytes: no delivered layer or texture carries a wall-clock figure.

The solve's minimiser time used to sit in the Skeleton's ``posable:solve`` report, so two solves of one session
wrote different ``rig/skeleton.usda`` files. Timings now live in the stage reports and ``posable.json``
(:func:`pipeline.asset.record_timings`). Here the shared small asset's solve, template and displace stages run again
into a second asset folder from the same markers, and every ``.usda``/``.usdc``/``.exr`` both folders hold is
compared whole, with no field skipped (``tests/test_determinism.py`` builds a whole session twice).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

DELIVERED = (".usda", ".usdc", ".exr")
RERUN = ("solve", "template", "displace")


@pytest.fixture(scope="module")
def rebuilt(composed_asset: Path, small_session: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A second asset from the same session: ``composed_asset``'s ingest and markers outputs, :data:`RERUN` rerun."""
    from pipeline.builder import build

    again = tmp_path_factory.mktemp("same_bytes") / "asset"
    again.mkdir()
    record = json.loads((composed_asset / "posable.json").read_text())
    record.pop("timings")
    (again / "posable.json").write_text(json.dumps(record))
    shutil.copytree(composed_asset / "scans", again / "scans")
    reports = build(small_session, again, stages=RERUN)
    assert [r.status for r in reports] == ["ran"] * len(RERUN)
    return again


def _delivered(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.suffix in DELIVERED and not p.name.startswith(".")}


def test_a_second_solve_writes_the_same_bytes(composed_asset: Path, rebuilt: Path) -> None:
    first, second = _delivered(composed_asset), _delivered(rebuilt)
    assert "rig/skeleton.usda" in second and "template/cage.usda" in second
    assert any(rel.startswith("displacement/") and rel.endswith(".exr") for rel in second)
    assert sorted(rel for rel in second if first.get(rel) != second[rel]) == []
    assert b"seconds" not in second["rig/skeleton.usda"]


def test_the_timings_are_in_posable_json(composed_asset: Path, rebuilt: Path) -> None:
    from pipeline.asset import AssetLayout, recorded_seconds

    timings = json.loads((rebuilt / "posable.json").read_text())["timings"]
    assert set(timings) == set(RERUN)  # the stages that ran here; ingest and markers ran in the first folder
    for root in (composed_asset, rebuilt):
        layout = AssetLayout(root)
        assert recorded_seconds(layout, "solve") >= recorded_seconds(layout, "solve", "seconds") > 0
    assert set(json.loads((composed_asset / "posable.json").read_text())["timings"]) >= {"ingest", "compose"}


def test_the_rig_round_trips_through_the_layer(composed_asset: Path) -> None:
    """Reading ``rig/skeleton.usda`` and writing the :class:`Rig` back gives the same text (the stamp aside)."""
    from pxr import Sdf

    from pipeline.usd.skeleton import read_skeleton, skeleton_stage

    path = composed_asset / "rig" / "skeleton.usda"
    rig = read_skeleton(path)
    assert rig.reference == "reference" and rig.scans[0] == "reference" and rig.joint_names[0] == "base"
    assert rig.parents[0] == -1 and all(rig.parents[j] < j for j in range(1, len(rig.parents)))
    np.testing.assert_array_equal(rig.bind, rig.poses["reference"].frames)
    stage = skeleton_stage(rig)  # held: the stage owns its root layer
    layer = stage.GetRootLayer()
    layer.customLayerData = Sdf.Layer.FindOrOpen(str(path)).customLayerData
    assert layer.ExportToString() == path.read_text()


def test_an_older_layer_with_the_solve_time_still_reads(composed_asset: Path, tmp_path: Path) -> None:
    """A layer written before the solve time left it: read as before, the time dropped, and written back without it."""
    from pxr import Sdf

    from pipeline.usd.skeleton import read_skeleton, skeleton_stage

    current = composed_asset / "rig" / "skeleton.usda"
    layer = Sdf.Layer.FindOrOpen(str(current))
    older = Sdf.Layer.CreateAnonymous(".usda")
    older.TransferContent(layer)
    skeleton = older.GetPrimAtPath("/Rig/Skeleton")
    data = dict(skeleton.customData)
    data["posable"] = dict(data["posable"]) | {"solve": dict(data["posable"]["solve"]) | {"seconds": 7.27}}
    skeleton.customData = data
    path = tmp_path / "skeleton.usda"
    older.Export(str(path))
    assert b"double seconds = 7.27" in path.read_bytes()
    rig, want = read_skeleton(path), read_skeleton(current)
    assert rig.report == want.report
    stage = skeleton_stage(rig)
    written = stage.GetRootLayer()
    written.customLayerData = layer.customLayerData
    assert written.ExportToString() == current.read_text()


def test_a_solve_report_key_without_a_field_is_refused() -> None:
    from pipeline.usd.skeleton import SolveReport

    assert SolveReport.from_mapping({"rms_mm": 1.5, "seconds": 3.0}, strict=True) == SolveReport(rms_mm=1.5)
    with pytest.raises(ValueError, match="no SolveReport field for elapsed"):
        SolveReport.from_mapping({"rms_mm": 1.5, "elapsed": 3.0}, strict=True)
    assert SolveReport.from_mapping({"rms_mm": 1.5, "elapsed": 3.0}) == SolveReport(rms_mm=1.5)
