"""The delivered asset: ``asset.usda`` (interface), ``payload.usdc`` (body) and ``poses/<pose>.usdc`` (per pose).

Layers and prim tree (compose; docs/design.md, "Stages and the asset folder" and "USD facts posable relies on")::

    asset.usda      the interface a DCC or a layout opens: light, ascii
      /Body             Xform, default prim, kind component, assetInfo, extentsHint over every pose,
                        variantSet "pose" lofted (empty variants + the selection), payload @./payload.usdc@
    payload.usdc    the body, shared by every pose
      /Body
        /Rig            SkelRoot; references @./template/cage.usda@</Template>, which brings
          /Skeleton         the solved Skeleton (from rig/skeleton.usda) and its per-scan animations,
          /cage             the skinned Catmull-Clark cage: purpose proxy, bound to /Body/mtl/DisplacedSkin
          /surface          the level-L displaced surface: Mesh (subdivisionScheme none), purpose render, the
                            topology here; points, normals and extent come from the selected pose
          /PoseAnim         SkelAnimation of the selected pose (from its pose layer)
        /mtl/DisplacedSkin  UsdPreviewSurface whose displacement reads the pose's displacement texture
                            (UsdUVTexture, raw, clamp, ``outputs:r`` of a one-channel MIP-mapped EXR)
        /mtl/Skin           the same surface without displacement, bound to /surface (already displaced)
      variantSet "pose" on /Body: per pose, /Rig/PoseAnim and /Rig/surface reference the pose layer,
                        the Skeleton's animationSource points at /Rig/PoseAnim, the texture file is the pose's
    poses/<pose>.usdc   /Anim (SkelAnimation: local translations, rotations, scales) and /Surface (points,
                        normals, extent), opened only when that pose is selected
    poses/<pose>.exr    the pose's blended displacement atlas (pipeline.formats.exr), the source of truth
    poses/<pose>.tex.exr  its tiled MIP-mapped copy for renderers (channel Y), what the material reads

Why per-pose layers: a new or re-baked pose writes one file (compose skips poses whose layer is current, so a
rerun after a crash resumes), and a stage opens only the selected variant's layer. Opening is slower than
one flat crate layer holding every pose (crate reads arrays lazily; ``make bench`` ``compose.open_seconds``,
docs/results.md); the layout is for writing incrementally, not for reading.
Points are only authored inside the variants (in pose layers), never on the base prim, which would win over
every variant (docs/design.md, "USD facts posable relies on"). Every path is anchored and relative, so
the folder can move. ``metersPerUnit = 1``, ``upAxis = "Y"`` on every layer.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.usd.stage import new_stage

ROOT = "/Body"
RIG = "/Body/Rig"
SKELETON = "/Body/Rig/Skeleton"
CAGE = "/Body/Rig/cage"
SURFACE = "/Body/Rig/surface"
POSE_ANIM = "/Body/Rig/PoseAnim"
DISPLACED_MATERIAL = "/Body/mtl/DisplacedSkin"
PLAIN_MATERIAL = "/Body/mtl/Skin"
TEXTURE_SHADER = "/Body/mtl/DisplacedSkin/DisplacementTexture"
VARIANT_SET = "pose"
CAGE_REFERENCE = "./template/cage.usda"
CAGE_PRIM = "/Template"
PAYLOAD = "./payload.usdc"
SKIN_COLOUR = (0.72, 0.56, 0.48)


@dataclass(frozen=True)
class PoseVariant:
    """One variant of the asset: its name and the paths (relative to the asset folder, ``./`` anchored) of its
    pose layer and of its renderer texture."""

    name: str
    layer: str
    texture: str


def pose_layer(joint_paths: Sequence[str], local: NDArray[np.float64], points: NDArray[np.floating],
               normals: NDArray[np.floating], pose: Mapping[str, Any]) -> Any:
    """One pose's layer: ``/Anim`` (SkelAnimation) and ``/Surface`` (render points), as an ``Sdf.Layer``.

    ``local (J, 4, 4)``: every joint's parent-relative transform (column vectors, metres) in this pose, as
    UsdSkel wants them; ``points``/``normals (N, 3)``: the displaced level-L surface in this pose (metres, unit
    normals); ``pose``: what the pose is (scan name or joint angles), kept in ``customData["posable:pose"]``.
    """
    from pxr import Gf, Sdf, UsdGeom, UsdSkel, Vt

    stage, root = new_stage("Pose", "Scope")
    anim = UsdSkel.Animation.Define(stage, "/Pose/Anim")
    anim.CreateJointsAttr(Vt.TokenArray(list(joint_paths)))
    quats = [Gf.Quatf(Gf.Matrix4d(*m.T.ravel().tolist()).ExtractRotationQuat()) for m in local]
    anim.CreateTranslationsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(local[:, :3, 3], np.float32)))
    anim.CreateRotationsAttr(Vt.QuatfArray(quats))
    anim.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * len(joint_paths)))
    surface = UsdGeom.Mesh(stage.OverridePrim("/Pose/Surface"))
    p = np.ascontiguousarray(points, dtype=np.float32)
    surface.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(p))
    surface.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(normals, dtype=np.float32)))
    surface.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    surface.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*p.min(axis=0).tolist()), Gf.Vec3f(*p.max(axis=0).tolist())]))
    root.SetCustomDataByKey("posable:pose", dict(pose))
    layer = Sdf.Layer.CreateAnonymous(".usdc")
    layer.TransferContent(stage.GetRootLayer())
    return layer


def _preview_surface(stage: Any, path: str, displacement_texture: bool) -> Any:
    from pxr import Gf, Sdf, UsdShade

    material = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, f"{path}/PreviewSurface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*SKIN_COLOUR))
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.6)
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    if displacement_texture:
        reader = UsdShade.Shader.Define(stage, f"{path}/stReader")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        texture = UsdShade.Shader.Define(stage, TEXTURE_SHADER)
        texture.CreateIdAttr("UsdUVTexture")
        texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("raw")
        texture.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("clamp")
        texture.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("clamp")
        texture.CreateInput("fallback", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(0, 0, 0, 1))
        texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
        out = texture.CreateOutput("r", Sdf.ValueTypeNames.Float)
        shader.CreateInput("displacement", Sdf.ValueTypeNames.Float).ConnectToSource(out)
        material.CreateDisplacementOutput().ConnectToSource(shader.ConnectableAPI(), "displacement")
    return material


def payload_layer(surface_faces: NDArray[np.integer], variants: Sequence[PoseVariant], report: Mapping[str, Any]
                  ) -> Any:
    """``payload.usdc`` as an ``Sdf.Layer``: the rig and cage (referenced), the render surface's topology, the
    materials, and the ``pose`` variant set (module docstring).

    ``surface_faces (F_L, 4)``: the level-L quads; ``variants``: every pose, in order; ``report``: the compose
    figures, kept in ``customData["posable:compose"]`` on ``/Body``.
    """
    from pxr import Sdf, UsdGeom, UsdShade, UsdSkel, Vt

    stage, body = new_stage(ROOT.strip("/"), "Xform")
    UsdSkel.Root.Define(stage, RIG)
    surface = UsdGeom.Mesh.Define(stage, SURFACE)
    faces = np.asarray(surface_faces)
    surface.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), faces.shape[1], dtype=np.int32)))
    surface.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces.ravel(), np.int32)))
    surface.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    surface.CreatePurposeAttr(UsdGeom.Tokens.render)
    cage = UsdGeom.Mesh(stage.OverridePrim(CAGE))
    cage.CreatePurposeAttr(UsdGeom.Tokens.proxy)
    surface.SetProxyPrim(cage.GetPrim())
    displaced = _preview_surface(stage, DISPLACED_MATERIAL, displacement_texture=True)
    plain = _preview_surface(stage, PLAIN_MATERIAL, displacement_texture=False)
    UsdShade.MaterialBindingAPI.Apply(cage.GetPrim()).Bind(displaced)
    UsdShade.MaterialBindingAPI.Apply(surface.GetPrim()).Bind(plain)
    body.SetCustomDataByKey("posable:compose", dict(report))

    layer = Sdf.Layer.CreateAnonymous(".usdc")
    layer.TransferContent(stage.GetRootLayer())
    # References and variants are authored on the layer: an in-memory stage cannot resolve relative paths.
    layer.GetPrimAtPath(RIG).referenceList.Prepend(Sdf.Reference(CAGE_REFERENCE, Sdf.Path(CAGE_PRIM)))
    body_spec = layer.GetPrimAtPath(ROOT)
    vset = Sdf.VariantSetSpec(body_spec, VARIANT_SET)
    for v in variants:
        variant = Sdf.VariantSpec(vset, v.name)
        root = variant.primSpec
        rig_spec = Sdf.PrimSpec(root, "Rig", Sdf.SpecifierOver)
        anim = Sdf.PrimSpec(rig_spec, "PoseAnim", Sdf.SpecifierDef, "SkelAnimation")
        anim.referenceList.Prepend(Sdf.Reference(v.layer, Sdf.Path("/Pose/Anim")))
        surf = Sdf.PrimSpec(rig_spec, "surface", Sdf.SpecifierOver)
        surf.referenceList.Prepend(Sdf.Reference(v.layer, Sdf.Path("/Pose/Surface")))
        skel = Sdf.PrimSpec(rig_spec, "Skeleton", Sdf.SpecifierOver)
        source = Sdf.RelationshipSpec(skel, UsdSkel.Tokens.skelAnimationSource, custom=False)
        source.targetPathList.explicitItems = [Sdf.Path(POSE_ANIM)]
        mtl = Sdf.PrimSpec(root, "mtl", Sdf.SpecifierOver)
        material = Sdf.PrimSpec(mtl, "DisplacedSkin", Sdf.SpecifierOver)
        shader = Sdf.PrimSpec(material, TEXTURE_SHADER.rsplit("/", 1)[1], Sdf.SpecifierOver)
        attr = Sdf.AttributeSpec(shader, "inputs:file", Sdf.ValueTypeNames.Asset)
        attr.default = Sdf.AssetPath(v.texture)
    body_spec.variantSetNameList.Prepend(VARIANT_SET)
    return layer


def interface_layer(asset_name: str, variants: Sequence[str], selection: str,
                    extents: NDArray[np.floating], version: str,
                    scanner_to_posable: NDArray[np.floating] | None = None) -> Any:
    """``asset.usda`` as an ``Sdf.Layer``: ``/Body`` with kind, assetInfo, extentsHint ``(2, 3)`` metres, the
    lofted ``pose`` variant set with ``selection``, and the payload. ``scanner_to_posable (4, 4)``: the transform
    ingest applied to the session's scans (scanner units in, metres out, column vectors), recorded as
    ``customLayerData["scannerToPosable"]``, 16 doubles row-major."""
    from pxr import Gf, Kind, Sdf, Usd, UsdGeom, Vt

    if selection not in variants:
        raise ValueError(f"selection {selection!r} is not one of the variants")
    stage, body = new_stage(ROOT.strip("/"), "Xform")
    model = Usd.ModelAPI(body)
    model.SetKind(Kind.Tokens.component)
    model.SetAssetName(asset_name)
    model.SetAssetVersion(version)
    model.SetAssetIdentifier(Sdf.AssetPath("./asset.usda"))
    e = np.asarray(extents, dtype=np.float32)
    UsdGeom.ModelAPI.Apply(body).SetExtentsHint(Vt.Vec3fArray([Gf.Vec3f(*e[0].tolist()), Gf.Vec3f(*e[1].tolist())]))
    layer = Sdf.Layer.CreateAnonymous(".usda")
    layer.TransferContent(stage.GetRootLayer())
    if scanner_to_posable is not None:
        data = dict(layer.customLayerData)
        data["scannerToPosable"] = Vt.DoubleArray([float(v) for v in np.ravel(scanner_to_posable)])
        layer.customLayerData = data
    spec = layer.GetPrimAtPath(ROOT)
    spec.payloadList.Prepend(Sdf.Payload(PAYLOAD))
    vset = Sdf.VariantSetSpec(spec, VARIANT_SET)
    for name in variants:
        Sdf.VariantSpec(vset, name)
    spec.variantSetNameList.Prepend(VARIANT_SET)
    spec.variantSelections[VARIANT_SET] = selection
    return layer
