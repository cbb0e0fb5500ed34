"""The composed asset: variants equal the body, UsdSkel + the EXR reproduce the render points, validation,
relocation, unloaded payloads, usdz, edits, and a real DCC (Blender) reading it."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL_SCANS

from pipeline.asset import AssetLayout
from pipeline.builder import StageContext, run_stage
from pipeline.executor import make_executor
from pipeline.session import load_session
from pipeline.stages.compose import ComposeConfig

REPO = Path(__file__).resolve().parents[1]
BLENDER = REPO / ".venv-blender" / "bin" / "python"
SCANS = SMALL_SCANS


@pytest.fixture(scope="module")
def asset(composed_asset: Path) -> Path:
    return composed_asset


def _open(path: Path, variant: str | None = None):
    from pxr import Usd

    stage = Usd.Stage.Open(str(path))
    if variant is not None:
        stage.SetEditTarget(stage.GetSessionLayer())
        stage.GetDefaultPrim().GetVariantSets().GetVariantSet("pose").SetVariantSelection(variant)
    return stage


def _variants(stage) -> list[str]:
    return list(stage.GetDefaultPrim().GetVariantSets().GetVariantSet("pose").GetVariantNames())


def _render_points(stage) -> np.ndarray:
    return np.asarray(stage.GetPrimAtPath("/Body/Rig/surface").GetAttribute("points").Get(), dtype=np.float64)


def test_every_variant_is_the_body_evaluated_at_its_pose(asset: Path) -> None:
    from pipeline.body.model import PosableBody
    from pipeline.stages.compose import poses_to_bake

    stage = _open(asset / "asset.usda")
    names = _variants(stage)
    session = load_session(json.loads((asset / "posable.json").read_text())["session"])
    assert set(names) == {"reference", *SCANS, *session.poses}
    assert stage.GetDefaultPrim().GetVariantSets().GetVariantSet("pose").GetVariantSelection() == "reference"
    body = PosableBody.load(asset, method="knn")
    context = StageContext(AssetLayout(asset), session, make_executor(1))
    for item in poses_to_bake(context, body):
        got = _render_points(_open(asset / "asset.usda", item.name))
        np.testing.assert_array_equal(got, body.evaluate(item.pose).astype(np.float32))


def test_usdskel_skinning_of_the_cage_plus_the_exr_gives_the_render_points(asset: Path) -> None:
    from pxr import Gf, UsdSkel

    from pipeline.core.subdivision import Subdivision
    from pipeline.formats.exr import read_atlas

    for variant in ("shoulder_03", "reach"):
        stage = _open(asset / "asset.usda", variant)
        UsdSkel.BakeSkinning(stage.Traverse(), Gf.Interval(0, 0))
        cage = stage.GetPrimAtPath("/Body/Rig/cage")
        points = np.asarray(cage.GetAttribute("points").Get(), dtype=np.float64)
        faces = np.asarray(cage.GetAttribute("faceVertexIndices").Get()).reshape(-1, 4)
        sub = Subdivision(np.full(len(faces), 4), faces.ravel(), len(points))
        disp, _, meta = read_atlas(asset / "poses" / f"{variant}.exr")
        d = np.zeros(sub.vertex_count(meta.level))
        d[sub.face_grids(meta.level)] = disp
        position, normal, _ = sub.limit(points, meta.level)
        np.testing.assert_allclose(position + d[:, None] * normal, _render_points(stage), atol=1e-5)


def test_validate_passes_and_names_each_breakage(asset: Path, tmp_path: Path) -> None:
    from pxr import Sdf

    from pipeline.usd.validation import validate_asset

    assert [f for f in validate_asset(asset / "asset.usda") if f.severity == "error"] == []

    def broken(name: str, edit) -> list[str]:
        copy = tmp_path / name
        shutil.copytree(asset, copy)
        edit(copy)
        return [f"{f.validator}: {f.message}" for f in validate_asset(copy / "asset.usda") if f.severity == "error"]

    def missing_texture(folder: Path) -> None:
        (folder / "poses" / "arm_05.tex.exr").unlink()

    def wrong_point_count(folder: Path) -> None:
        layer = Sdf.Layer.FindOrOpen(str(folder / "poses" / "torso_04.usdc"))
        attr = layer.GetAttributeAtPath("/Pose/Surface.points")
        attr.default = attr.default[:-7]
        layer.Save()

    def no_default_prim(folder: Path) -> None:
        layer = Sdf.Layer.FindOrOpen(str(folder / "asset.usda"))
        layer.defaultPrim = ""
        layer.Save()

    def wrong_units(folder: Path) -> None:
        layer = Sdf.Layer.FindOrOpen(str(folder / "asset.usda"))
        layer.pseudoRoot.ClearInfo("metersPerUnit")
        layer.Save()

    def broken_binding(folder: Path) -> None:
        layer = Sdf.Layer.FindOrOpen(str(folder / "payload.usdc"))
        rel = layer.GetRelationshipAtPath("/Body{pose=shoulder_03}Rig/Skeleton.skel:animationSource")
        rel.targetPathList.explicitItems = [Sdf.Path("/Body/Rig/Nowhere")]
        layer.Save()

    def machine_path(folder: Path) -> None:  # a provenance naming its file as the build machine sees it
        layer = Sdf.Layer.FindOrOpen(str(folder / "poses" / "arm_05.usdc"))
        data = dict(layer.customLayerData)
        data["source"] = str(folder / "poses" / "arm_05.exr")
        layer.customLayerData = data
        layer.Save()

    def absolute_reference(folder: Path) -> None:
        layer = Sdf.Layer.FindOrOpen(str(folder / "asset.usda"))
        layer.GetPrimAtPath("/Body").referenceList.Prepend(Sdf.Reference(str(folder / "payload.usdc")))
        layer.Save()

    cases = {"missing_texture": (missing_texture, "arm_05"), "point_count": (wrong_point_count, "torso_04"),
             "default_prim": (no_default_prim, "efault"), "units": (wrong_units, "etersPerUnit"),
             "binding": (broken_binding, "shoulder_03"),
             "machine_path": (machine_path, "customLayerData.source"),
             "absolute_reference": (absolute_reference, "composition arc: @/")}
    for name, (edit, expected) in cases.items():
        errors = broken(name, edit)
        assert any(expected in e for e in errors), (name, errors)


def test_the_folder_can_move_and_payloads_stay_unloaded(asset: Path, tmp_path: Path) -> None:
    from pxr import Usd

    from pipeline.usd.validation import validate_asset

    moved = tmp_path / "elsewhere" / "body"
    shutil.copytree(asset, moved)
    assert [f for f in validate_asset(moved / "asset.usda") if f.severity == "error"] == []
    np.testing.assert_array_equal(_render_points(_open(moved / "asset.usda", "arm_05")),
                                  _render_points(_open(asset / "asset.usda", "arm_05")))
    unloaded = Usd.Stage.Open(str(moved / "asset.usda"), Usd.Stage.LoadNone)
    assert "torso_04" in _variants(unloaded)
    assert not unloaded.GetPrimAtPath("/Body/Rig/surface")  # behind the payload
    assert Usd.ModelAPI(unloaded.GetDefaultPrim()).GetKind() == "component"


def test_usdz_package_keeps_the_variants(asset: Path, tmp_path: Path) -> None:
    from pipeline.stages.compose import package_usdz

    target = tmp_path / "body.usdz"
    package_usdz(asset / "asset.usda", target)
    stage = _open(target, "torso_04")
    assert set(_variants(stage)) == set(_variants(_open(asset / "asset.usda")))
    np.testing.assert_array_equal(_render_points(stage), _render_points(_open(asset / "asset.usda", "torso_04")))


def test_an_edited_body_is_an_asset_of_its_own(asset: Path) -> None:
    from pipeline.body.model import PosableBody
    from pipeline.usd.skeleton import read_skeleton
    from pipeline.usd.validation import validate_asset

    layout = AssetLayout(asset)
    session = load_session(json.loads((asset / "posable.json").read_text())["session"])
    context = StageContext(layout, session, make_executor(1))
    config = ComposeConfig(edits={"forearm_length": -0.06}, girth=1.2, edit_name="short_arms")
    run_stage("compose", context, config)
    folder = asset / "edits" / "short_arms"
    assert [f for f in validate_asset(folder / "asset.usda") if f.severity == "error"] == []
    source, edited = read_skeleton(layout.skeleton_layer), read_skeleton(folder / "rig" / "skeleton.usda")
    wrist = source.joint_names.index("l_wrist")
    before, after = source.bone_translations[wrist], edited.bone_translations[wrist]
    assert edited.report.edited and edited.scans == (edited.reference,) and edited.marker_map == source.marker_map
    np.testing.assert_allclose(np.linalg.norm(after), np.linalg.norm(before) - 0.06, atol=1e-9)
    body = PosableBody.load(asset, edits={"forearm_length": -0.06}, girth=1.2)
    np.testing.assert_array_equal(_render_points(_open(folder / "asset.usda", "reach")),
                                  body.evaluate(_named_pose(body, session, "reach")).astype(np.float32))


def _named_pose(body, session, name: str):
    from pipeline.core.namedpose import skeleton_poses

    return skeleton_poses([session.poses[name]], body.joint_names, [int(p) for p in body.data.parents],
                          body.kinematics, body.rest_pose().base_translation[0])


@pytest.mark.skipif(not BLENDER.is_file(), reason="Blender's venv is missing: run 'make blender' (make test does)")
def test_blender_imports_the_asset(asset: Path, tmp_path: Path) -> None:
    from pxr import UsdSkel

    report_path = tmp_path / "blender.json"
    subprocess.run([str(BLENDER), str(REPO / "tools" / "blender_inspect.py"), str(asset / "asset.usda"),
                    str(report_path), "--variant", "shoulder_03"], check=True, capture_output=True, timeout=600)
    report = json.loads(report_path.read_text())
    stage = _open(asset / "asset.usda", "shoulder_03")
    joints = [str(j).rsplit("/", 1)[-1] for j in UsdSkel.Skeleton(stage.GetPrimAtPath("/Body/Rig/Skeleton"))
              .GetJointsAttr().Get()]
    assert list(report["armatures"].values()) == [joints]
    cage = report["meshes"]["cage"]
    assert {"ARMATURE", "SUBSURF"} <= set(cage["modifiers"])
    images = [Path(i).resolve() for m in cage["materials"] for i in m["displacement_images"]]
    assert images == [(asset / "poses" / "shoulder_03.tex.exr").resolve()]
    surface = np.load(report["meshes"]["surface"]["points_file"])
    np.testing.assert_allclose(surface, _render_points(stage), atol=1e-6)
