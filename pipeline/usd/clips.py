"""Baked takes as USD value clips: chunk layers, the stitched clip layer and the shot (the bake stage).

Layers of ``asset/anim/<take>/`` (docs/design.md, "Stages and the asset folder" and "USD facts posable relies
on"; docs/file-formats.md)::

    <take>.<first>-<last>.usdc  one chunk: time samples at frames first..last (time code = frame number) of
                                /Body/Rig/surface  points, normals (vertex), extent      the render mesh
                                /Body/Rig/ShotAnim rotations, translations (SkelAnimation; joints and scales
                                                   as defaults)                          the skeleton
                                and nothing else: a clip file holds no composition arcs, no variants and no
                                topology, only values that UsdUtils.StitchClips can gather
    <take>.usda                 UsdUtils.StitchClips' result: ``clips`` on /Body (clip set ``default``,
                                ``primPath`` /Body, one clip per chunk, active from its first frame) and
                                sublayered <take>.topology.usda (the chunks' prims and attribute declarations,
                                ShotAnim's joints and scales) and <take>.manifest.usda (the animated attributes)
    shot.usda                   the shot a DCC opens: sublayers <take>.usda, /Body references the asset
                                (@../../asset.usda@) and points the Skeleton's ``skel:animationSource`` at
                                /Body/Rig/ShotAnim, so the skinned proxy cage plays with the render mesh;
                                ``timeCodesPerSecond``/``framesPerSecond`` of the take, start and end authored

Why the paths: value clips apply to the prim they are anchored on and everything below it, in the namespace of the
clip files' ``primPath``. Anchoring them on /Body with ``primPath`` /Body makes a chunk's /Body/Rig/surface.points
land on the asset's render mesh, and its /Body/Rig/ShotAnim on a SkelAnimation that only the shot names. Clip
opinions are as strong as the layer that anchors them (the shot's layer stack), so they beat the pose variant's
points, which come through the asset's reference and payload. At the default time (no time code) the mesh shows
the asset's selected pose. Every layer authors ``metersPerUnit = 1`` and ``upAxis = "Y"``, and all of a take's
layers carry the take's frame rate as ``timeCodesPerSecond`` and ``framesPerSecond``, so nothing is retimed.
"""

from __future__ import annotations

import itertools
import os
import shutil
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.usd.composed import ROOT, SKELETON, SURFACE

CLIP_ROOT = ROOT
"""The prim the clips are anchored on, and their ``primPath`` in the chunk files."""
RIG = f"{ROOT}/Rig"
SHOT_ANIM = f"{RIG}/ShotAnim"
"""The take's SkelAnimation, which the shot's Skeleton plays."""
CLIP_SET = "default"
ASSET_FROM_TAKE = "../../asset.usda"
"""The asset's interface, relative to ``anim/<take>/``."""
BAKE_KEY = "posable:bake"
"""``customLayerData`` key of a chunk's description (take, frames, point count, extent)."""


def _root_metadata(layer: Any, frame_rate: float, start: float, end: float) -> None:
    layer.timeCodesPerSecond = float(frame_rate)
    layer.framesPerSecond = float(frame_rate)
    layer.startTimeCode = float(start)
    layer.endTimeCode = float(end)
    layer.pseudoRoot.SetInfo("metersPerUnit", 1.0)
    layer.pseudoRoot.SetInfo("upAxis", "Y")


class Vec3fFrames:
    """``frames`` new ``Vt.Vec3fArray`` of ``count`` points each (``arrays``) and writable float32 numpy views of
    their storage (``views[i]``, ``(count, 3)``): what a chunk's per-frame points or normals are computed into, so
    that :func:`chunk_layer` stores them with no copy (``Vt.Vec3fArray.FromNumpy`` converts element by element,
    which costs more than evaluating the points).

    USD's Python buffer of a ``VtArray`` is read-only (arrays are copy-on-write and may share storage); these
    arrays are new and unshared, so writing their storage in place is what ``VtArray::data()`` would allow in C++.
    Write the views before the arrays are authored (a layer then shares their storage), and not after.
    """

    def __init__(self, frames: int, count: int) -> None:
        import ctypes

        from pxr import Vt

        self.arrays = [Vt.Vec3fArray(count) for _ in range(frames)]
        self.views: list[NDArray[np.float32]] = []
        for a in self.arrays:
            read_only = np.asarray(a)
            if read_only.shape != (count, 3) or read_only.dtype != np.float32:
                raise TypeError(f"Vt.Vec3fArray exposes a {read_only.dtype} buffer of shape {read_only.shape}")
            if count == 0:
                self.views.append(np.zeros((0, 3), dtype=np.float32))
                continue
            if np.asarray(a).ctypes.data != read_only.ctypes.data:  # a buffer that moves is no storage to write
                raise RuntimeError("Vt.Vec3fArray's buffer is not its storage")
            storage = (ctypes.c_float * (3 * count)).from_address(read_only.ctypes.data)
            self.views.append(np.ctypeslib.as_array(storage).reshape(count, 3))

    def __len__(self) -> int:
        return len(self.arrays)


def _frame_values(values: Any, f_count: int, convert: Any) -> list[Any]:
    """Per frame the Vt array of ``values``: a :class:`Vec3fFrames` as is, an ``(F, ...)`` numpy array converted."""
    if isinstance(values, Vec3fFrames):
        if len(values) != f_count:
            raise ValueError("points and normals need one entry per frame")
        return values.arrays
    if values.shape[0] != f_count:
        raise ValueError("points, rotations and translations need one entry per frame")
    return [convert(np.ascontiguousarray(values[i], np.float32)) for i in range(f_count)]


def chunk_layer(frames: Sequence[int], points: NDArray[np.float32] | Vec3fFrames,
                normals: NDArray[np.float32] | Vec3fFrames | None, joint_paths: Sequence[str],
                rotations: NDArray[np.float32], translations: NDArray[np.float32], frame_rate: float,
                info: Mapping[str, Any], extents: NDArray[np.float32] | None = None) -> Any:
    """One chunk as an anonymous ``Sdf.Layer`` (crate), time samples at ``frames`` (module docstring).

    ``points``/``normals (F, N, 3)`` float32 metres and unit normals of the render mesh, or :class:`Vec3fFrames`
    already holding them (stored without a copy); ``rotations (F, J, 4)`` float32 joint-local quaternions stored
    as USD holds them, ``(x, y, z, w)``; ``translations (F, J, 3)`` float32 joint-local translations in metres, in
    the order of ``joint_paths`` (the Skeleton's joints); ``info``: what the chunk is, kept in
    ``customLayerData["posable:bake"]`` (numbers, strings, and 1-D arrays stored as ``double[]``); ``extents
    (F, 2, 3)`` float32: each frame's minimum and maximum point (computed from ``points`` when None). Authored in
    one ``Sdf.ChangeBlock``.
    """
    from pxr import Gf, Sdf, Vt

    frames = [int(f) for f in frames]
    if not frames or any(b != a + 1 for a, b in itertools.pairwise(frames)):
        raise ValueError(f"frames must be consecutive, got {frames[:3]}...")
    f_count = len(frames)
    if rotations.shape[0] != f_count or translations.shape[0] != f_count:
        raise ValueError("points, rotations and translations need one entry per frame")
    if extents is None:
        if isinstance(points, Vec3fFrames):
            raise ValueError("extents: needed with points already in Vt arrays")
        extents = np.array([[[p[:, k].min() for k in range(3)], [p[:, k].max() for k in range(3)]]
                            for p in points], dtype=np.float32).reshape(f_count, 2, 3)
    point_values = _frame_values(points, f_count, Vt.Vec3fArray.FromNumpy)
    normal_values = None if normals is None else _frame_values(normals, f_count, Vt.Vec3fArray.FromNumpy)
    layer = Sdf.Layer.CreateAnonymous(".usdc")
    with Sdf.ChangeBlock():
        _root_metadata(layer, frame_rate, frames[0], frames[-1])
        layer.customLayerData = {BAKE_KEY: {k: Vt.DoubleArray.FromNumpy(v) if isinstance(v, np.ndarray) else v
                                            for k, v in info.items()}}
        body = Sdf.PrimSpec(layer, ROOT.strip("/"), Sdf.SpecifierOver)
        rig = Sdf.PrimSpec(body, "Rig", Sdf.SpecifierOver)
        surface = Sdf.PrimSpec(rig, SURFACE.rsplit("/", 1)[1], Sdf.SpecifierOver)
        p_attr = Sdf.AttributeSpec(surface, "points", Sdf.ValueTypeNames.Point3fArray)
        e_attr = Sdf.AttributeSpec(surface, "extent", Sdf.ValueTypeNames.Float3Array)
        n_attr = None
        if normal_values is not None:
            n_attr = Sdf.AttributeSpec(surface, "normals", Sdf.ValueTypeNames.Normal3fArray)
            n_attr.SetInfo("interpolation", "vertex")
        anim = Sdf.PrimSpec(rig, SHOT_ANIM.rsplit("/", 1)[1], Sdf.SpecifierDef, "SkelAnimation")
        joints = Sdf.AttributeSpec(anim, "joints", Sdf.ValueTypeNames.TokenArray, Sdf.VariabilityUniform)
        joints.default = Vt.TokenArray(list(joint_paths))
        scales = Sdf.AttributeSpec(anim, "scales", Sdf.ValueTypeNames.Half3Array)
        scales.default = Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * len(joint_paths))
        r_attr = Sdf.AttributeSpec(anim, "rotations", Sdf.ValueTypeNames.QuatfArray)
        t_attr = Sdf.AttributeSpec(anim, "translations", Sdf.ValueTypeNames.Float3Array)
        boxes = np.ascontiguousarray(extents, dtype=np.float32)
        rotations = np.ascontiguousarray(rotations, dtype=np.float32)
        translations = np.ascontiguousarray(translations, dtype=np.float32)
        for i, frame in enumerate(frames):
            t = float(frame)
            layer.SetTimeSample(p_attr.path, t, point_values[i])
            if n_attr is not None:
                layer.SetTimeSample(n_attr.path, t, normal_values[i])
            layer.SetTimeSample(e_attr.path, t, Vt.Vec3fArray.FromNumpy(boxes[i]))
            layer.SetTimeSample(r_attr.path, t, Vt.QuatfArray.FromNumpy(rotations[i]))
            layer.SetTimeSample(t_attr.path, t, Vt.Vec3fArray.FromNumpy(translations[i]))
    return layer


def read_chunk_info(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """A chunk's ``customLayerData["posable:bake"]``, read from its header only; None if unreadable (the bake
    rewrites it)."""
    from pipeline.asset import read_layer_header

    return read_layer_header(path, BAKE_KEY)


def stitch(take_layer: Path, chunks: Sequence[Path], start: int, end: int, frame_rate: float,
           stamp: Mapping[str, Any], temp_mark: str) -> list[Path]:
    """``UsdUtils.StitchClips`` of ``chunks`` (in frame order, all in ``take_layer``'s folder) into ``take_layer``,
    its ``.topology.usda`` and ``.manifest.usda``, each written atomically; returns the three paths.

    StitchClips writes its three layers itself, so it runs in a private folder beside the take
    (``.stitch<temp_mark>...``, removed afterwards, or by the next bake if this process dies); the layers are then
    exported to their final names (topology and manifest first, ``<take>.usda`` last) with the clip paths made
    relative (``./<chunk>``). ``stamp`` is the take layer's ``customLayerData["posable"]``.
    """
    from pxr import Sdf, UsdUtils

    from pipeline.asset import atomic_path

    folder = take_layer.parent
    for c in chunks:
        if c.parent.resolve() != folder.resolve():
            raise ValueError(f"{c}: chunks must be in {folder}")
    scratch = folder / f".stitch{temp_mark}{os.getpid()}-{uuid.uuid4().hex[:8]}"
    scratch.mkdir(parents=True)
    try:
        result = Sdf.Layer.CreateNew(str(scratch / take_layer.name))
        ok = UsdUtils.StitchClips(result, [str(c.resolve()) for c in chunks], Sdf.Path(CLIP_ROOT),
                                  startFrame=float(start), endFrame=float(end),
                                  interpolateMissingClipValues=False, clipSet=CLIP_SET)
        if not ok:
            raise OSError(f"{take_layer}: UsdUtils.StitchClips failed")
        stem = take_layer.name[: -len(take_layer.suffix)]
        topology = Sdf.Layer.FindOrOpen(str(scratch / f"{stem}.topology.usda"))
        manifest = Sdf.Layer.FindOrOpen(str(scratch / f"{stem}.manifest.usda"))
        spec = result.GetPrimAtPath(CLIP_ROOT)
        clips = {k: dict(v) for k, v in dict(spec.GetInfo("clips")).items()}
        clips[CLIP_SET]["assetPaths"] = Sdf.AssetPathArray([f"./{c.name}" for c in chunks])
        spec.SetInfo("clips", clips)
        _root_metadata(result, frame_rate, start, end)
        result.customLayerData = {"posable": dict(stamp)}
        for layer in (topology, manifest):  # the topology copies the first chunk's header: not its stamp
            layer.customLayerData = {"posable": dict(stamp)}
            layer.pseudoRoot.SetInfo("metersPerUnit", 1.0)
            layer.pseudoRoot.SetInfo("upAxis", "Y")
        written = []
        for layer, name in ((topology, f"{stem}.topology.usda"), (manifest, f"{stem}.manifest.usda"),
                            (result, take_layer.name)):
            with atomic_path(folder / name) as tmp:
                if not layer.Export(str(tmp)):
                    raise OSError(f"{folder / name}: USD could not write the layer")
            written.append(folder / name)
        return written
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def shot_layer(take: str, start: int, end: int, frame_rate: float, extent: NDArray[np.floating] | None) -> Any:
    """``shot.usda`` as an anonymous ``Sdf.Layer`` (module docstring); ``extent (2, 3)``: the take's bounds over
    every frame, authored as /Body's ``extentsHint``."""
    from pxr import Gf, Sdf, UsdSkel, Vt

    layer = Sdf.Layer.CreateAnonymous(".usda")
    _root_metadata(layer, frame_rate, start, end)
    layer.defaultPrim = ROOT.strip("/")
    layer.subLayerPaths.append(f"./{take}.usda")
    body = Sdf.PrimSpec(layer, ROOT.strip("/"), Sdf.SpecifierDef, "Xform")
    body.referenceList.Prepend(Sdf.Reference(ASSET_FROM_TAKE))
    if extent is not None:
        e = np.asarray(extent, dtype=np.float32)
        hint = Sdf.AttributeSpec(body, "extentsHint", Sdf.ValueTypeNames.Float3Array)
        hint.default = Vt.Vec3fArray([Gf.Vec3f(*e[0].tolist()), Gf.Vec3f(*e[1].tolist())])
    rig = Sdf.PrimSpec(body, "Rig", Sdf.SpecifierOver)
    skel = Sdf.PrimSpec(rig, SKELETON.rsplit("/", 1)[1], Sdf.SpecifierOver)
    source = Sdf.RelationshipSpec(skel, UsdSkel.Tokens.skelAnimationSource, custom=False)
    source.targetPathList.explicitItems = [Sdf.Path(SHOT_ANIM)]
    return layer
