"""``posable validate``: posable's own USD validators, run with every validator usd-core ships.

The project's checks are stage validators registered with ``UsdValidation`` under the keyword
:data:`KEYWORD` (docs/design.md, "USD facts posable relies on"), so any tool that runs validators by keyword
runs them too:

- ``posable:PoseVariantTopology``: in every ``pose`` variant the render surface has as many points (and normals)
  as its topology addresses, all finite;
- ``posable:DisplacementTextures``: in every variant the displacement texture resolves, is an OpenEXR, and the
  pose's atlas beside it (``poses/<pose>.exr``) holds the ``displacement`` and ``coverage`` channels;
- ``posable:SkeletonBindings``: the cage's skeleton relationship names a Skeleton, its joint indices address
  that Skeleton's joints, and the Skeleton's animation source is a SkelAnimation over the same joints;
- ``posable:Provenance``: the root layer carries posable's provenance stamp;
- ``posable:NoMachinePaths``: no layer the asset uses (every variant's, its clips') names a file by an absolute path
  of the machine that built it: composition arcs and asset-valued attributes are relative, and no metadata string
  (provenance, custom data) is an absolute path that exists here or lies in the asset's folder.

Variants are visited on a second stage over the same root layer, with selections authored in that stage's
own session layer, so validating never edits the stage it was given.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

KEYWORD = "PosableValidators"
ROOT = "/Body"
VARIANT_SET = "pose"
SURFACE = "/Body/Rig/surface"
CAGE = "/Body/Rig/cage"
TEXTURE_SHADER = "/Body/mtl/DisplacedSkin/DisplacementTexture"
ATLAS_CHANNELS = ("coverage", "displacement")


@dataclass(frozen=True)
class Finding:
    """One validation result: ``severity`` is ``error``, ``warning`` or ``info``."""

    validator: str
    severity: str
    message: str
    where: str


def _error(name: str, stage: Any, path: str, message: str) -> Any:
    from pxr import Sdf
    from pxr import UsdValidation as V

    site = V.ValidationErrorSite(stage, Sdf.Path(path)) if stage.GetPrimAtPath(path) else V.ValidationErrorSite(
        stage, Sdf.Path.absoluteRootPath)
    return V.ValidationError(name, V.ValidationErrorType.Error, [site], message)


def is_composed_asset(stage: Any) -> bool:
    """True for a stage with posable's composed ``/Body`` (its payload loaded, or its ``pose`` variants): the
    validators below check only such stages, since usd-core runs every registered validator on every stage."""
    body = stage.GetPrimAtPath(ROOT)
    return bool(body) and (bool(stage.GetPrimAtPath(f"{ROOT}/Rig")) or body.GetVariantSets().HasVariantSet(
        VARIANT_SET))


def _variants(stage: Any) -> Iterator[tuple[str | None, Any]]:
    """``(variant name, stage with it selected)`` for every ``pose`` variant; nothing for a stage that is not a
    composed asset; ``(None, stage)`` for one without variants."""
    from pxr import Usd

    if not is_composed_asset(stage):
        return
    root = stage.GetPrimAtPath(ROOT)
    vset = root.GetVariantSets().GetVariantSet(VARIANT_SET) if root else None
    names = vset.GetVariantNames() if vset else []
    if not names:
        yield None, stage
        return
    probe = Usd.Stage.Open(stage.GetRootLayer(), Usd.Stage.LoadAll)
    probe.SetEditTarget(probe.GetSessionLayer())
    for name in names:
        probe.GetPrimAtPath(ROOT).GetVariantSets().GetVariantSet(VARIANT_SET).SetVariantSelection(name)
        yield name, probe


def _label(variant: str | None) -> str:
    return f"pose variant '{variant}'" if variant else "the stage"


def check_variant_topology(stage: Any, time_range: Any = None) -> list[Any]:
    from pxr import UsdGeom

    errors = []
    for variant, s in _variants(stage):
        prim = s.GetPrimAtPath(SURFACE)
        if not prim:
            errors.append(_error("MissingSurface", stage, "/", f"{_label(variant)}: no render surface at {SURFACE}"))
            continue
        mesh = UsdGeom.Mesh(prim)
        indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get() or [], dtype=np.int64)
        points = np.asarray(mesh.GetPointsAttr().Get() or np.zeros((0, 3)))
        normals = np.asarray(mesh.GetNormalsAttr().Get() or np.zeros((0, 3)))
        need = int(indices.max()) + 1 if len(indices) else 0
        if len(points) != need:
            errors.append(_error("PointCount", stage, SURFACE, f"{_label(variant)}: {len(points)} points but the "
                                                               f"topology addresses {need}"))
        elif len(normals) not in (0, len(points)):
            errors.append(_error("NormalCount", stage, SURFACE, f"{_label(variant)}: {len(normals)} normals for "
                                                                f"{len(points)} points"))
        elif not np.isfinite(points).all():
            errors.append(_error("NonFinitePoints", stage, SURFACE, f"{_label(variant)}: points hold NaN or inf"))
    return errors


def _exr_channels(path: str) -> list[str] | None:
    import OpenImageIO as oiio

    image = oiio.ImageInput.open(path)
    if image is None:
        oiio.geterror()
        return None
    try:
        if image.format_name() != "openexr":
            return None
        return list(image.spec().channelnames)
    finally:
        image.close()


def check_textures(stage: Any, time_range: Any = None) -> list[Any]:
    errors = []
    for variant, s in _variants(stage):
        shader = s.GetPrimAtPath(TEXTURE_SHADER)
        if not shader:
            errors.append(_error("MissingTextureShader", stage, "/", f"{_label(variant)}: no {TEXTURE_SHADER}"))
            continue
        value = shader.GetAttribute("inputs:file").Get()
        authored = value.path if value else ""
        resolved = value.resolvedPath if value else ""
        if not resolved or not Path(resolved).is_file():
            errors.append(_error("UnresolvedTexture", stage, TEXTURE_SHADER,
                                 f"{_label(variant)}: displacement texture {authored!r} does not resolve"))
            continue
        if _exr_channels(resolved) is None:
            errors.append(_error("NotExr", stage, TEXTURE_SHADER, f"{_label(variant)}: {resolved} is not an OpenEXR"))
            continue
        atlas = Path(resolved.removesuffix(".tex.exr") + ".exr" if resolved.endswith(".tex.exr") else resolved)
        channels = _exr_channels(str(atlas)) if atlas.is_file() else None
        if channels is None or sorted(channels) != list(ATLAS_CHANNELS):
            errors.append(_error("AtlasChannels", stage, TEXTURE_SHADER,
                                 f"{_label(variant)}: atlas {atlas} must hold channels "
                                 f"{', '.join(ATLAS_CHANNELS)}; found {channels}"))
    return errors


def check_skeleton_bindings(stage: Any, time_range: Any = None) -> list[Any]:
    from pxr import UsdSkel

    errors = []
    for variant, s in _variants(stage):
        cage = s.GetPrimAtPath(CAGE)
        if not cage or not cage.HasAPI(UsdSkel.BindingAPI):
            errors.append(_error("CageNotBound", stage, CAGE, f"{_label(variant)}: the cage has no SkelBindingAPI"))
            continue
        binding = UsdSkel.BindingAPI(cage)
        targets = binding.GetSkeletonRel().GetTargets()
        skel = UsdSkel.Skeleton(s.GetPrimAtPath(targets[0])) if targets else None
        if not skel:
            errors.append(_error("MissingSkeleton", stage, CAGE,
                                 f"{_label(variant)}: skel:skeleton {[str(t) for t in targets]} is not a Skeleton"))
            continue
        joints = list(skel.GetJointsAttr().Get() or [])
        indices = np.asarray(binding.GetJointIndicesPrimvar().Get() or [], dtype=np.int64)
        if len(indices) == 0 or indices.min() < 0 or indices.max() >= len(joints):
            errors.append(_error("JointIndices", stage, CAGE, f"{_label(variant)}: joint indices must address the "
                                                              f"{len(joints)} joints of {skel.GetPath()}"))
        sources = UsdSkel.BindingAPI(skel.GetPrim()).GetAnimationSourceRel().GetTargets()
        anim = UsdSkel.Animation(s.GetPrimAtPath(sources[0])) if sources else None
        if not anim:
            errors.append(_error("MissingAnimation", stage, str(skel.GetPath()),
                                 f"{_label(variant)}: the Skeleton's animation source is not a SkelAnimation"))
        elif list(anim.GetJointsAttr().Get() or []) != joints:
            errors.append(_error("AnimationJoints", stage, str(anim.GetPath()),
                                 f"{_label(variant)}: the animation's joints differ from the Skeleton's"))
    return errors


def check_provenance(stage: Any, time_range: Any = None) -> list[Any]:
    if not is_composed_asset(stage):
        return []
    stamp = dict(stage.GetRootLayer().customLayerData).get("posable")
    if not stamp or "digest" not in stamp:
        return [_error("MissingProvenance", stage, "/", f"{stage.GetRootLayer().identifier}: no posable "
                                                        "provenance in customLayerData")]
    return []


_ARC_KEYS = {"references", "payload", "inheritPaths", "specializes", "subLayers", "subLayerOffsets", "variantSetNames",
             "variantSelection"}
"""Prim metadata that composes (its asset paths are the layer's composition dependencies, checked whole)."""
_TEXT_TYPES = ("asset", "asset[]", "string", "string[]", "token[]")
"""Attribute value types whose values may name files (others, such as points, are never walked)."""


def _machine_path(text: str, roots: tuple[str, ...]) -> bool:
    """True for a string that is an absolute path of this machine: it exists here, or lies under one of ``roots``
    (the asset's folder), so a prim path such as ``/Body/Rig`` is not one."""
    return os.path.isabs(text) and text.rstrip("/") != "" and (os.path.exists(text) or text.startswith(roots))


def _absolute_paths(value: Any, where: str, roots: tuple[str, ...]) -> Iterator[str]:
    """``where: value`` for every absolute asset path or machine path (:func:`_machine_path`) in ``value``."""
    from pxr import Sdf

    if isinstance(value, Sdf.AssetPath):
        if value.path and os.path.isabs(value.path):
            yield f"{where}: @{value.path}@"
    elif isinstance(value, str):
        if _machine_path(value, roots):
            yield f"{where}: {value!r}"
    elif isinstance(value, dict):
        for key, item in value.items():
            yield from _absolute_paths(item, f"{where}.{key}", roots)
    elif isinstance(value, list | tuple) or type(value).__name__ in ("AssetPathArray", "StringArray", "TokenArray"):
        for i, item in enumerate(value):
            yield from _absolute_paths(item, f"{where}[{i}]", roots)


def layer_machine_paths(layer: Any, roots: tuple[str, ...]) -> list[str]:
    """Where an Sdf ``layer`` names a file by an absolute path of this machine (module docstring), as
    ``"<prim or key>: <value>"``; empty for a layer that travels to another machine whole."""
    from pxr import Sdf

    # The pseudo-root's metadata is the layer's own (customLayerData with the provenance, ...).
    found = [f"composition arc: @{d}@" for d in layer.GetCompositionAssetDependencies() if os.path.isabs(d)]

    def visit(path: Any) -> None:
        spec = layer.GetObjectAtPath(path)
        if isinstance(spec, Sdf.PrimSpec):
            for key in set(spec.ListInfoKeys()) - _ARC_KEYS:
                found.extend(_absolute_paths(spec.GetInfo(key), f"{path} {key}", roots))
        elif isinstance(spec, Sdf.AttributeSpec) and str(spec.typeName) in _TEXT_TYPES:
            if spec.HasDefaultValue():
                found.extend(_absolute_paths(spec.default, str(path), roots))
            for t in layer.ListTimeSamplesForPath(path):
                found.extend(_absolute_paths(layer.QueryTimeSample(path, t), f"{path} at {t}", roots))

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return found


def check_machine_paths(stage: Any, time_range: Any = None) -> list[Any]:
    from pxr import UsdUtils

    if not is_composed_asset(stage):
        return []
    root = stage.GetRootLayer()
    layers, _, _ = UsdUtils.ComputeAllDependencies(root.identifier)
    folder = os.path.realpath(os.path.dirname(root.realPath)) if root.realPath else ""
    roots = tuple(r for r in {folder, os.path.dirname(folder)} if r and r != "/")
    errors = []
    for layer in layers:
        for finding in layer_machine_paths(layer, roots):
            errors.append(_error("MachinePath", stage, "/", f"{layer.identifier}: {finding} (an absolute path of "
                                                              "this machine: the asset would not travel)"))
    return errors


VALIDATORS: dict[str, tuple[Callable[..., list[Any]], str]] = {
    "posable:PoseVariantTopology": (check_variant_topology, "render points match the topology in every pose"),
    "posable:DisplacementTextures": (check_textures, "every pose's displacement texture resolves, EXR atlases"),
    "posable:SkeletonBindings": (check_skeleton_bindings, "the cage's skeleton binding and animation are whole"),
    "posable:Provenance": (check_provenance, "the root layer carries posable's provenance"),
    "posable:NoMachinePaths": (check_machine_paths, "no layer names a file by an absolute path of this machine"),
}

_REGISTERED = False


def register_validators() -> None:
    """Register :data:`VALIDATORS` with ``UsdValidation`` under :data:`KEYWORD` (once per process)."""
    global _REGISTERED
    if _REGISTERED:
        return
    from pxr import UsdValidation as V

    registry = V.ValidationRegistry()
    for name, (check, doc) in VALIDATORS.items():
        if registry.HasValidator(name):
            continue
        meta = V.ValidatorMetadata(name=name, doc=doc, keywords=[KEYWORD], schemaTypes=[],
                                   isTimeDependent=False, isSuite=False)
        registry.RegisterStageValidator(meta, check)
    _REGISTERED = True


_SEVERITY = {"Error": "error", "Warn": "warning", "Info": "info"}


def validate_stage(stage: Any) -> list[Finding]:
    """Every finding of usd-core's validators and posable's on ``stage``, errors first."""
    from pxr import UsdValidation as V

    register_validators()
    registry = V.ValidationRegistry()
    validators = list(registry.GetOrLoadAllValidators())
    findings = []
    for e in V.ValidationContext(validators).Validate(stage):
        sites = [str(site.GetPrim().GetPath()) for site in e.GetSites() if site.IsPrim()]
        severity = _SEVERITY.get(str(e.GetType()).rsplit(".", 1)[-1], "error")
        findings.append(Finding(e.GetIdentifier(), severity, e.GetMessage(), ", ".join(sites)))
    order = {"error": 0, "warning": 1, "info": 2}
    return sorted(findings, key=lambda f: (order[f.severity], f.validator))


def validate_asset(path: str | Path) -> list[Finding]:
    """:func:`validate_stage` of the stage ``path`` opens, everything loaded."""
    from pipeline.usd.schemas import register_schemas

    register_schemas()
    from pxr import Usd

    stage = Usd.Stage.Open(str(path), Usd.Stage.LoadAll)
    if stage is None:
        return [Finding("posable:Open", "error", f"{path}: USD cannot open it", "")]
    return validate_stage(stage)
