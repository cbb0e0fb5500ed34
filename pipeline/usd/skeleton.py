"""The solved skeleton as UsdSkel: ``rig/skeleton.usda`` (paper §3, Table 2).

Prim tree::

    /Rig                      SkelRoot, default prim
        /Skeleton             Skeleton: joints (path tokens), restTransforms (local, reference
                              pose), bindTransforms (world, reference pose); posable:kinematics:*
                              (bone translations, axes), posable:markers:* (local marker
                              positions); customData posable:solve = the solve report
            skel:animationSource -> /Rig/Animations/<reference scan>
        /Animations/<scan>    SkelAnimation per scan: local translations, rotations, scales;
                              posable:pose:* (base translation, joint quaternions, axis angles,
                              world frames in double precision)

Matrices follow USD's row-vector convention (translation in the last row); the kernels use
column vectors, so every matrix is transposed on the way in and out.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError
from pipeline.usd.stage import new_stage


def _usd_matrices(frames: np.ndarray) -> Any:
    from pxr import Gf, Vt

    return Vt.Matrix4dArray([Gf.Matrix4d(*np.asarray(f, dtype=np.float64).T.ravel().tolist()) for f in frames])


def _local(frames: np.ndarray, parents: Sequence[int]) -> np.ndarray:
    """Parent-relative 4x4 matrices ``(J, 4, 4)`` from world frames ``(J, 4, 4)``."""
    out = np.empty_like(frames)
    for j, p in enumerate(parents):
        out[j] = frames[j] if p < 0 else np.linalg.solve(frames[p], frames[j])
    return out


def _typed(value: Any) -> Any:
    """``value`` with lists of strings as ``Vt.StringArray``: customData cannot hold an empty untyped list."""
    from pxr import Vt

    if isinstance(value, dict):
        return {k: _typed(v) for k, v in value.items()}
    if isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
        return Vt.StringArray(list(value))
    return value


def skeleton_stage(joint_paths: Sequence[str], parents: Sequence[int], scans: Sequence[str], reference: int,
                   frames: np.ndarray, bone_translations: np.ndarray, axes: np.ndarray,
                   base_translation: np.ndarray, rotations: np.ndarray, angles: np.ndarray,
                   marker_labels: Sequence[str], marker_joints: Sequence[str], local_markers: np.ndarray,
                   report: dict[str, Any], marker_blend: np.ndarray | None = None,
                   marker_skin_joints: Sequence[Sequence[str]] | None = None) -> Any:
    """An in-memory stage holding the solved rig.

    ``frames (S, J, 4, 4)`` world frames of every joint in every scan (column-vector
    convention, metres); ``bone_translations``/``axes (J, 3)``; ``base_translation (S, 3)``,
    ``rotations (S, J, 4)`` (w, x, y, z), ``angles (S, J)`` radians; ``local_markers (M, 3)``;
    ``marker_blend (M, B)`` each marker's skin weights on the joints ``marker_skin_joints (M, B)`` (its joint's
    parent, children and ``skin_follows``, :func:`pipeline.core.kinematics.skin_influences`; None: rigid markers, no
    attributes), written flat, row by row, as ``posable:markers:skinWeights`` and ``posable:markers:skinJoints``.
    """
    from pxr import Gf, Sdf, UsdSkel, Vt

    stage, root = new_stage("Rig", "SkelRoot")
    skel = UsdSkel.Skeleton.Define(stage, "/Rig/Skeleton")
    skel.CreateJointsAttr(Vt.TokenArray(list(joint_paths)))
    skel.CreateBindTransformsAttr(_usd_matrices(frames[reference]))
    skel.CreateRestTransformsAttr(_usd_matrices(_local(frames[reference], parents)))
    prim = skel.GetPrim()
    vec3 = Sdf.ValueTypeNames.Vector3dArray
    prim.CreateAttribute("posable:kinematics:boneTranslations", vec3, custom=True).Set(
        Vt.Vec3dArray.FromNumpy(np.ascontiguousarray(bone_translations, dtype=np.float64)))
    prim.CreateAttribute("posable:kinematics:axes", vec3, custom=True).Set(
        Vt.Vec3dArray.FromNumpy(np.ascontiguousarray(axes, dtype=np.float64)))
    prim.CreateAttribute("posable:markers:labels", Sdf.ValueTypeNames.TokenArray, custom=True).Set(
        Vt.TokenArray(list(marker_labels)))
    prim.CreateAttribute("posable:markers:joints", Sdf.ValueTypeNames.TokenArray, custom=True).Set(
        Vt.TokenArray(list(marker_joints)))
    prim.CreateAttribute("posable:markers:positions", Sdf.ValueTypeNames.Point3dArray, custom=True).Set(
        Vt.Vec3dArray.FromNumpy(np.ascontiguousarray(local_markers, dtype=np.float64)))
    if marker_blend is not None:
        weights = np.asarray(marker_blend, dtype=np.float64)
        names = [str(n) for row in (marker_skin_joints or ()) for n in row]
        if weights.ndim != 2 or weights.shape[0] != len(marker_labels) or len(names) != weights.size:
            raise ValueError(f"marker_blend: expected ({len(marker_labels)}, B) weights and as many skin joints, got "
                             f"{weights.shape} and {len(names)}")
        prim.CreateAttribute("posable:markers:skinWeights", Sdf.ValueTypeNames.DoubleArray, custom=True).Set(
            Vt.DoubleArray(weights.ravel().tolist()))
        prim.CreateAttribute("posable:markers:skinJoints", Sdf.ValueTypeNames.TokenArray, custom=True).Set(
            Vt.TokenArray(names))
    prim.SetCustomDataByKey("posable:solve", _typed(report))

    UsdSkel.BindingAPI.Apply(prim)
    anims = stage.DefinePrim("/Rig/Animations", "Scope")
    for s, scan in enumerate(scans):
        anim = UsdSkel.Animation.Define(stage, anims.GetPath().AppendChild(scan))
        anim.CreateJointsAttr(Vt.TokenArray(list(joint_paths)))
        local = _local(frames[s], parents)
        quats = [Gf.Quatf(Gf.Matrix4d(*m.T.ravel().tolist()).ExtractRotationQuat()) for m in local]
        anim.CreateTranslationsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(local[:, :3, 3], np.float32)))
        anim.CreateRotationsAttr(Vt.QuatfArray(quats))
        anim.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * len(joint_paths)))
        p = anim.GetPrim()
        p.CreateAttribute("posable:pose:baseTranslation", Sdf.ValueTypeNames.Double3, custom=True).Set(
            Gf.Vec3d(*base_translation[s].tolist()))
        p.CreateAttribute("posable:pose:rotations", Sdf.ValueTypeNames.QuatdArray, custom=True).Set(
            Vt.QuatdArray([Gf.Quatd(float(q[0]), Gf.Vec3d(*q[1:].tolist())) for q in rotations[s]]))
        p.CreateAttribute("posable:pose:angles", Sdf.ValueTypeNames.DoubleArray, custom=True).Set(
            Vt.DoubleArray(angles[s].tolist()))
        # World frames in double precision: the animation's float rotations lose ~1e-7.
        p.CreateAttribute("posable:pose:frames", Sdf.ValueTypeNames.Matrix4dArray, custom=True).Set(
            _usd_matrices(frames[s]))
    UsdSkel.BindingAPI(prim).CreateAnimationSourceRel().SetTargets(
        [anims.GetPath().AppendChild(scans[reference])])
    del root
    return stage


def _optional_array(prim: Any, name: str) -> np.ndarray | None:
    attribute = prim.GetAttribute(name)
    value = attribute.Get() if attribute else None
    return None if value is None else np.asarray(value, dtype=np.float64)


def read_skeleton(path: str | Path) -> dict[str, Any]:
    """The solved rig as arrays: joint paths, kinematics, local markers (``marker_blend (M, B)``: their skin blend
    weights on the joints ``marker_skin_joints`` (M lists of B names), both None for a rig of rigid markers), and
    per scan its pose and ``frames (J, 4, 4)`` (world frames, column-vector convention, double precision)."""
    from pxr import Usd, UsdSkel

    stage = Usd.Stage.Open(str(path))
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath("/Rig/Skeleton"))
    prim = skel.GetPrim()
    out: dict[str, Any] = {
        "joint_paths": [str(t) for t in skel.GetJointsAttr().Get()],
        "bone_translations": np.asarray(prim.GetAttribute("posable:kinematics:boneTranslations").Get()),
        "axes": np.asarray(prim.GetAttribute("posable:kinematics:axes").Get()),
        "marker_labels": [str(t) for t in prim.GetAttribute("posable:markers:labels").Get()],
        "marker_joints": [str(t) for t in prim.GetAttribute("posable:markers:joints").Get()],
        "local_markers": np.asarray(prim.GetAttribute("posable:markers:positions").Get()),
        "marker_blend": None, "marker_skin_joints": None,
        "report": dict(prim.GetCustomDataByKey("posable:solve") or {}),
        "bind": np.array([np.array(m).T for m in skel.GetBindTransformsAttr().Get()]),
        "scans": {},
    }
    weights = _optional_array(prim, "posable:markers:skinWeights")
    if weights is not None:
        count = len(out["marker_labels"])
        names = [str(t) for t in prim.GetAttribute("posable:markers:skinJoints").Get() or ()]
        if count == 0 or weights.size % count or len(names) != weights.size:
            raise InputError(path, f"posable:markers:skinWeights holds {weights.size} weights and skinJoints "
                                   f"{len(names)} names for {count} markers: expected B of each per marker")
        width = weights.size // count
        out["marker_blend"] = weights.reshape(count, width)
        out["marker_skin_joints"] = [names[m * width:(m + 1) * width] for m in range(count)]
    for anim_prim in stage.GetPrimAtPath("/Rig/Animations").GetChildren():
        rot = anim_prim.GetAttribute("posable:pose:rotations").Get()
        out["scans"][anim_prim.GetName()] = {
            "frames": np.array([np.array(m).T for m in anim_prim.GetAttribute("posable:pose:frames").Get()]),
            "base_translation": np.array(anim_prim.GetAttribute("posable:pose:baseTranslation").Get()),
            "rotations": np.array([[q.GetReal(), *q.GetImaginary()] for q in rot]),
            "angles": np.asarray(anim_prim.GetAttribute("posable:pose:angles").Get()),
        }
    return out
