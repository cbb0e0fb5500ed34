"""The skinned control cage as UsdSkel: ``template/cage.usda`` (paper §4.1).

The template stage writes it (docs/design.md, "Stages and the asset folder").

Prim tree::

    /Template                 SkelRoot, default prim; references @../rig/skeleton.usda@</Rig>, which brings
        /Skeleton             the solved Skeleton (bind = reference pose) and
        /Animations/<scan>    one SkelAnimation per scan, so a DCC poses the cage by picking an animationSource
        /cage                 Mesh: the control cage in the bind pose, Catmull-Clark, skinned

The Skeleton is referenced, not copied: the rig layer stays the one source of the skeleton and its poses (a copy
would have to be kept in step with every re-solve, and the template's provenance already names the rig's digest,
so a new rig re-runs this stage anyway). The reference path is relative to this layer, so the asset folder can move.

The mesh: ``subdivisionScheme = "catmullClark"``, ``interpolateBoundary = "edgeAndCorner"``, points (float, metres)
in the bind pose, ``primvars:st`` faceVarying with ``faceVaryingLinearInterpolation = "all"`` (one atlas tile per
control face, :func:`pipeline.formats.exr.face_corner_st`), UsdSkel binding with ``primvars:skel:jointIndices`` /
``jointWeights`` (vertex, ``elementSize`` 2), ``geomBindTransform`` identity and ``skel:skinningMethod =
"dualQuaternion"``; and custom attributes:

- ``posable:cage:mirrorPoints`` int[N], ``posable:cage:mirrorFaces`` int[F]: the mirror image through ``x -> -x``
  of each control point and face (involutions),
- ``posable:cage:faceDatasets`` token[F]: the data sets each face belongs to, ``+``-joined (``"arm"``,
  ``"arm+shoulder"``, ``"shoulder+torso"`` ...), for the blending of §5.2,
- ``posable:cage:pointNames`` token[N]: ``ring.point`` of each control point (``upper_body/cage.toml``),
- ``posable:cage:atlasLevel``, ``posable:cage:atlasGutter`` int: the atlas layout ``st`` was made for;
- ``posable:cage:fitPoints`` point3f[N]: the control points as fitted to the reference scan, before the refit to
  every scan (§4.3; the paper's Fig. 3(b), the points being Fig. 3(c)), bind pose, metres; absent when the cage was
  not refitted;

and ``customData["posable:template"]``, the fit report.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.usd.stage import new_stage

ROOT = "Template"
MESH = "cage"
RIG_REFERENCE = "../rig/skeleton.usda"
"""The rig layer, relative to ``template/cage.usda`` (``AssetLayout``: ``rig/skeleton.usda``)."""
RIG_PRIM = "/Rig"
DATASET_SEPARATOR = "+"


@dataclass(frozen=True)
class CageLayer:
    """The cage as read back from ``template/cage.usda``: bind-pose ``points (N, 3)`` float64 (the layer's float32
    values), ``faces (F, 4)``, UsdSkel influences ``joint_indices``/``joint_weights (N, 2)``, the skeleton's
    ``joint_paths`` and ``bind (J, 4, 4)`` world frames (column vectors), ``st (F, 4, 2)``, the mirror maps, the
    face data sets, the point names, the atlas layout, the fit report, and ``fit_points (N, 3)``: the points before
    the refit (``posable:cage:fitPoints``; equal to ``points`` when the layer has none)."""

    points: NDArray[np.float64]
    faces: NDArray[np.int64]
    joint_indices: NDArray[np.int64]
    joint_weights: NDArray[np.float64]
    joint_paths: tuple[str, ...]
    bind: NDArray[np.float64]
    st: NDArray[np.float64]
    point_mirror: NDArray[np.int64]
    face_mirror: NDArray[np.int64]
    face_datasets: tuple[tuple[str, ...], ...]
    point_names: tuple[str, ...]
    atlas_level: int
    atlas_gutter: int
    report: dict[str, Any]
    fit_points: NDArray[np.float64] | None = None


def cage_stage(points: NDArray[np.float64], faces: NDArray[np.int64], joint_indices: NDArray[np.integer],
               joint_weights: NDArray[np.floating], st: NDArray[np.float64], point_mirror: NDArray[np.integer],
               face_mirror: NDArray[np.integer], face_datasets: Sequence[Sequence[str]], point_names: Sequence[str],
               atlas_level: int, atlas_gutter: int, report: Mapping[str, Any],
               fit_points: NDArray[np.float64] | None = None) -> Any:
    """The cage layer as an ``Sdf.Layer`` (module docstring), ready for :func:`pipeline.asset.save_stage_atomically`.

    ``points (N, 3)`` metres in the bind pose; ``faces (F, 4)`` outward-wound quads; ``joint_indices``/
    ``joint_weights (N, 2)``; ``st (F, 4, 2)``; ``point_mirror (N,)``, ``face_mirror (F,)``; ``fit_points (N, 3)``
    or None: the points before the refit (``posable:cage:fitPoints``, written only when given). The reference to the
    rig is added to a copy of the layer that no stage composes: an in-memory stage could not resolve its relative
    path (it resolves once the layer is saved as ``template/cage.usda``).
    """
    from pxr import Gf, Sdf, UsdGeom, UsdSkel, Vt

    stage, root = new_stage(ROOT, "SkelRoot")
    mesh = UsdGeom.Mesh.Define(stage, root.GetPath().AppendChild(MESH))
    vt_points = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points, dtype=np.float32))
    mesh.CreatePointsAttr(vt_points)
    mesh.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(vt_points))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 4, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces.ravel(), dtype=np.int32)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.catmullClark)
    mesh.CreateInterpolateBoundaryAttr(UsdGeom.Tokens.edgeAndCorner)
    mesh.CreateFaceVaryingLinearInterpolationAttr(UsdGeom.Tokens.all)
    uv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
    uv.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(st.reshape(-1, 2), dtype=np.float32)))

    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([root.GetPath().AppendChild("Skeleton")])
    binding.CreateJointIndicesPrimvar(constant=False, elementSize=joint_indices.shape[1]).Set(
        Vt.IntArray.FromNumpy(np.ascontiguousarray(joint_indices.ravel(), dtype=np.int32)))
    binding.CreateJointWeightsPrimvar(constant=False, elementSize=joint_weights.shape[1]).Set(
        Vt.FloatArray.FromNumpy(np.ascontiguousarray(joint_weights.ravel(), dtype=np.float32)))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    binding.CreateSkinningMethodAttr().Set(UsdSkel.Tokens.dualQuaternion)

    prim = mesh.GetPrim()
    ints = Sdf.ValueTypeNames.IntArray
    prim.CreateAttribute("posable:cage:mirrorPoints", ints, custom=True).Set(
        Vt.IntArray.FromNumpy(np.ascontiguousarray(point_mirror, dtype=np.int32)))
    prim.CreateAttribute("posable:cage:mirrorFaces", ints, custom=True).Set(
        Vt.IntArray.FromNumpy(np.ascontiguousarray(face_mirror, dtype=np.int32)))
    prim.CreateAttribute("posable:cage:faceDatasets", Sdf.ValueTypeNames.TokenArray, custom=True).Set(
        Vt.TokenArray([DATASET_SEPARATOR.join(d) for d in face_datasets]))
    prim.CreateAttribute("posable:cage:pointNames", Sdf.ValueTypeNames.TokenArray, custom=True).Set(
        Vt.TokenArray(list(point_names)))
    prim.CreateAttribute("posable:cage:atlasLevel", Sdf.ValueTypeNames.Int, custom=True).Set(int(atlas_level))
    prim.CreateAttribute("posable:cage:atlasGutter", Sdf.ValueTypeNames.Int, custom=True).Set(int(atlas_gutter))
    if fit_points is not None:
        fit = np.ascontiguousarray(fit_points, dtype=np.float32)
        if fit.shape != (len(points), 3):
            raise ValueError(f"fit_points: expected shape ({len(points)}, 3), got {fit.shape}")
        prim.CreateAttribute("posable:cage:fitPoints", Sdf.ValueTypeNames.Point3fArray, custom=True).Set(
            Vt.Vec3fArray.FromNumpy(fit))
    root.SetCustomDataByKey("posable:template", dict(report))

    # A copy of the authored layer that no stage composes: the reference is added there.
    layer = Sdf.Layer.CreateAnonymous(".usda")
    layer.TransferContent(stage.GetRootLayer())
    layer.GetPrimAtPath(root.GetPath()).referenceList.Prepend(Sdf.Reference(RIG_REFERENCE, Sdf.Path(RIG_PRIM)))
    return layer


def read_cage(path: str | Path) -> CageLayer:
    """Read ``template/cage.usda`` (composed with the rig it references) into a :class:`CageLayer`."""
    from pxr import Usd, UsdGeom, UsdSkel

    stage = Usd.Stage.Open(str(path))
    root = stage.GetDefaultPrim()
    mesh = UsdGeom.Mesh(root.GetChild(MESH))
    prim = mesh.GetPrim()
    binding = UsdSkel.BindingAPI(prim)
    idx_pv, w_pv = binding.GetJointIndicesPrimvar(), binding.GetJointWeightsPrimvar()
    k = idx_pv.GetElementSize()
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath(binding.GetSkeletonRel().GetTargets()[0]))
    faces = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64).reshape(-1, 4)
    tags = prim.GetAttribute("posable:cage:faceDatasets").Get()
    datasets = tuple(tuple(str(t).split(DATASET_SEPARATOR)) for t in tags)
    st = np.asarray(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st").Get(), dtype=np.float64).reshape(len(faces), 4, 2)
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    fit_attr = prim.GetAttribute("posable:cage:fitPoints")
    fit = fit_attr.Get() if fit_attr.IsValid() else None
    return CageLayer(
        points=points,
        faces=faces,
        joint_indices=np.asarray(idx_pv.Get(), dtype=np.int64).reshape(-1, k),
        joint_weights=np.asarray(w_pv.Get(), dtype=np.float64).reshape(-1, k),
        joint_paths=tuple(str(j) for j in skel.GetJointsAttr().Get()),
        bind=np.array([np.array(m).T for m in skel.GetBindTransformsAttr().Get()]),
        st=st,
        point_mirror=np.asarray(prim.GetAttribute("posable:cage:mirrorPoints").Get(), dtype=np.int64),
        face_mirror=np.asarray(prim.GetAttribute("posable:cage:mirrorFaces").Get(), dtype=np.int64),
        face_datasets=datasets,
        point_names=tuple(str(t) for t in prim.GetAttribute("posable:cage:pointNames").Get()),
        atlas_level=int(prim.GetAttribute("posable:cage:atlasLevel").Get()),
        atlas_gutter=int(prim.GetAttribute("posable:cage:atlasGutter").Get()),
        report=dict(root.GetCustomDataByKey("posable:template") or {}),
        fit_points=np.asarray(fit, dtype=np.float64) if fit is not None else points.copy(),
    )
