"""The solved skeleton as UsdSkel: ``rig/skeleton.usda`` (paper §3, Table 2), and :class:`Rig`, what it holds.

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

:func:`skeleton_stage` writes a :class:`Rig`, :func:`read_skeleton` reads one back. The layer holds no
wall-clock figure (:data:`WALL_CLOCK_KEYS`): one session solved twice gives the same bytes; the solve's
seconds are in its stage report and ``posable.json`` (:func:`pipeline.asset.read_timings`).

Matrices follow USD's row-vector convention (translation in the last row); the kernels use
column vectors, so every matrix is transposed on the way in and out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.usd.stage import new_stage

if TYPE_CHECKING:
    from pipeline.core.kinematics import Kinematics
    from pipeline.core.posesolve import LocalMarkers

Array = NDArray[np.float64]

WALL_CLOCK_KEYS: frozenset[str] = frozenset({"seconds"})
"""Keys of the solve stage's report that measure the run, not the rig (its minimiser's wall time): never written
into the layer, so two solves of one session give the same bytes, and dropped when an older layer still has them.
They stay in the stage's :class:`~pipeline.builder.StageReport` and ``posable.json``'s timings."""


def _floats(values: Any) -> dict[str, float]:
    return {str(k): float(v) for k, v in dict(values or {}).items()}


def _names(values: Any) -> tuple[str, ...]:
    return tuple(str(v) for v in (values or ()))


@dataclass(frozen=True)
class SolveReport:
    """The solve's account of its fit: customData ``posable:solve`` of the Skeleton prim (docs/file-formats.md).

    Lengths in millimetres; ``scan:joint`` strings name a joint in a scan. A field a layer lacks (one written before
    the field existed) reads as its default. ``edited``: the rig of an edited body (``compose --edit``), which no solve
    made: its layer records only that, and every other field has its default.
    """

    method: str = ""
    """The minimiser (``lm``, ``lbfgsb``, ...)."""
    robust: str = "none"
    """The robust loss (``none``: least squares)."""
    robust_scale_mm: float = 0.0
    """The robust loss's scale (0 for least squares)."""
    markers: str = "rigid"
    """The marker model: ``blended`` (skin-blended markers) or ``rigid`` (the paper's)."""
    rms_mm: float = math.nan
    """Residual RMS over every observed marker of every scan."""
    iterations: int = 0
    converged: bool = False
    residual_scan_mm: Mapping[str, float] = field(default_factory=dict)
    """Residual RMS per scan."""
    residual_dataset_mm: Mapping[str, float] = field(default_factory=dict)
    """Residual RMS per data set."""
    residual_marker_mm: Mapping[str, float] = field(default_factory=dict)
    """Residual RMS per marker label (the markers seen in some scan)."""
    outliers: tuple[str, ...] = ()
    """``scan:label:<distance>mm`` of each marker observation the robust loss set aside."""
    underdetermined: tuple[str, ...] = ()
    """``scan:joint`` pairs whose rotation the scan's markers did not determine."""
    hold_mm: float = 0.0
    """The hold tolerance (0: off)."""
    held: tuple[str, ...] = ()
    """``scan:joint`` pairs whose rotation the markers did not need, held at the reference pose."""
    unused_markers: tuple[str, ...] = ()
    """Labels of the marker set that no scan observed."""
    mirror_pairs: int = 0
    """How many of the marker set's mirror pairs the solve used."""
    mirror_asymmetry_mm: float = 0.0
    """RMS distance between a paired marker and its mirror's mirror image (0 without pairs)."""
    mirrored_twins: int = 0
    """How many mirror twins follow the solved markers in the rig."""
    blend_by_joint: Mapping[str, Mapping[str, tuple[float, float]]] = field(default_factory=dict)
    """Per joint, per joint its markers' skin follows: the median and the largest blend weight (empty: rigid)."""
    edited: bool = False

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], strict: bool = False) -> SolveReport:
        """A report from the solve stage's dictionary or a layer's customData; :data:`WALL_CLOCK_KEYS` are dropped.

        ``strict``: refuse (ValueError) a key that is not a field, so a figure the solve adds is never dropped on the
        way into the layer; reading a layer (``strict=False``) ignores such keys.
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known - WALL_CLOCK_KEYS)
        if strict and unknown:
            raise ValueError(f"solve report: no SolveReport field for {', '.join(unknown)}")
        given = {k: v for k, v in values.items() if k in known}
        out: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in given:
                continue
            value = given[f.name]
            if f.name == "blend_by_joint":
                out[f.name] = {str(j): {str(k): (float(v[0]), float(v[1])) for k, v in dict(shares).items()}
                               for j, shares in dict(value).items()}
            elif f.name.startswith("residual_"):
                out[f.name] = _floats(value)
            elif isinstance(f.default, tuple):
                out[f.name] = _names(value)
            elif isinstance(f.default, bool):
                out[f.name] = bool(value)
            elif isinstance(f.default, int):
                out[f.name] = int(value)
            elif isinstance(f.default, float):
                out[f.name] = float(value)
            else:
                out[f.name] = str(value)
        return cls(**out)

    def custom_data(self) -> dict[str, Any]:
        """The layer's ``posable:solve`` dictionary: every field (an edited body's rig: ``{"edited": True}`` only)."""
        if self.edited:
            return {"edited": True}
        out: dict[str, Any] = {}
        for f in fields(self):
            if f.name == "edited":
                continue
            value = getattr(self, f.name)
            if f.name == "blend_by_joint":
                value = {j: {k: [float(v[0]), float(v[1])] for k, v in shares.items()} for j, shares in value.items()}
            elif isinstance(value, Mapping):
                value = dict(value)
            elif isinstance(value, tuple):
                value = list(value)
            out[f.name] = value
        return out


@dataclass(frozen=True, eq=False)
class ScanPose:
    """One scan's solved pose (``/Rig/Animations/<scan>``), for ``J`` joints in :attr:`Rig.joint_paths` order.

    ``frames (J, 4, 4)``: every joint's world frame (column-vector convention, metres, double precision);
    ``base_translation (3,)`` metres, the root's translation; ``rotations (J, 4)`` unit quaternions ``(w, x, y, z)``,
    each joint's rotation relative to its parent; ``angles (J,)`` radians, the angle of each axis joint (0 elsewhere).
    """

    frames: Array
    base_translation: Array
    rotations: Array
    angles: Array

    def __post_init__(self) -> None:
        for name in ("frames", "base_translation", "rotations", "angles"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        j = len(self.frames)
        if (self.frames.shape != (j, 4, 4) or self.base_translation.shape != (3,) or self.rotations.shape != (j, 4)
                or self.angles.shape != (j,)):
            raise ValueError(f"scan pose: expected frames (J, 4, 4), base_translation (3,), rotations (J, 4) and "
                             f"angles (J,), got {self.frames.shape}, {self.base_translation.shape}, "
                             f"{self.rotations.shape} and {self.angles.shape}")


@dataclass(frozen=True, eq=False)
class Rig:
    """The solved rig, ``rig/skeleton.usda``: what :func:`skeleton_stage` writes and :func:`read_skeleton` reads.

    ``J`` joints, ``M`` markers, ``B`` skin joints per marker; metres, radians, column-vector 4x4 matrices.

    - ``joint_paths (J)``: UsdSkel joint tokens, parents first (``"base/waist/abdomen"``); they encode the hierarchy
      (:attr:`joint_names`, :attr:`parents`).
    - ``bone_translations (J, 3)``: each joint's translation from its parent, in the parent's frame (zero at the root);
      ``axes (J, 3)``: the unit axis of each axis joint in its parent's frame (zero rows elsewhere).
    - ``marker_labels (M)``, ``marker_joints (M)`` (joint names), ``local_markers (M, 3)``: each marker's position in
      its joint's frame: the solved markers, then their mirror twins (docs/file-formats.md).
    - ``marker_blend (M, B)``: each marker's skin weights on the joints ``marker_skin_joints (M)`` (B names each: its
      joint's parent, children and ``skin_follows``, :func:`pipeline.core.kinematics.skin_influences`); both None for
      rigid markers.
    - ``report``: the solve's :class:`SolveReport`.
    - ``poses``: the :class:`ScanPose` of every scan, in the layer's order; ``reference``: the scan whose pose is the
      bind pose (the Skeleton's ``skel:animationSource``).
    """

    joint_paths: tuple[str, ...]
    bone_translations: Array
    axes: Array
    marker_labels: tuple[str, ...]
    marker_joints: tuple[str, ...]
    local_markers: Array
    report: SolveReport
    poses: Mapping[str, ScanPose]
    reference: str
    marker_blend: Array | None = None
    marker_skin_joints: tuple[tuple[str, ...], ...] | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "joint_paths", tuple(str(p) for p in self.joint_paths))
        set_(self, "marker_labels", tuple(str(m) for m in self.marker_labels))
        set_(self, "marker_joints", tuple(str(j) for j in self.marker_joints))
        set_(self, "poses", dict(self.poses))
        for name in ("bone_translations", "axes", "local_markers"):
            set_(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        j, m = len(self.joint_paths), len(self.marker_labels)
        if self.bone_translations.shape != (j, 3) or self.axes.shape != (j, 3):
            raise ValueError(f"rig: expected ({j}, 3) bone translations and axes for {j} joints, got "
                             f"{self.bone_translations.shape} and {self.axes.shape}")
        if len(self.marker_joints) != m or self.local_markers.reshape(-1, 3).shape != (m, 3):
            raise ValueError(f"rig: expected {m} marker joints and ({m}, 3) local markers for {m} labels, got "
                             f"{len(self.marker_joints)} and {self.local_markers.shape}")
        set_(self, "local_markers", self.local_markers.reshape(m, 3))
        if self.reference not in self.poses:
            raise ValueError(f"rig: the reference scan '{self.reference}' has no pose")
        for scan, pose in self.poses.items():
            if len(pose.frames) != j:
                raise ValueError(f"rig: scan '{scan}' has {len(pose.frames)} joint frames, the rig {j} joints")
        if (self.marker_blend is None) != (self.marker_skin_joints is None):
            raise ValueError("rig: marker_blend and marker_skin_joints are given together or not at all")
        if self.marker_blend is not None:
            blend = np.asarray(self.marker_blend, dtype=np.float64)
            names = tuple(tuple(str(n) for n in row) for row in self.marker_skin_joints or ())
            if blend.ndim != 2 or blend.shape[0] != m or len(names) != m or any(len(r) != blend.shape[1]
                                                                                for r in names):
                raise ValueError(f"marker_blend: expected ({m}, B) weights and as many skin joints, got "
                                 f"{blend.shape} and {sum(len(r) for r in names)}")
            set_(self, "marker_blend", blend)
            set_(self, "marker_skin_joints", names)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """``(J)`` each joint's name, the last element of its path (``"l_elbow"``)."""
        return tuple(p.rsplit("/", 1)[-1] for p in self.joint_paths)

    @property
    def parents(self) -> NDArray[np.int64]:
        """``(J,)`` each joint's parent index, from its path (-1 for the root)."""
        index = {p: j for j, p in enumerate(self.joint_paths)}
        return np.array([index[p.rsplit("/", 1)[0]] if "/" in p else -1 for p in self.joint_paths], dtype=np.int64)

    @property
    def scans(self) -> tuple[str, ...]:
        """The scans with a solved pose, in the layer's order."""
        return tuple(self.poses)

    @property
    def bind(self) -> Array:
        """``(J, 4, 4)`` the bind transforms: every joint's world frame in the reference scan's pose."""
        return self.poses[self.reference].frames

    @property
    def kinematics(self) -> Kinematics:
        """The solved :class:`~pipeline.core.kinematics.Kinematics` (bone translations and axes)."""
        from pipeline.core.kinematics import Kinematics

        return Kinematics(self.bone_translations, self.axes)

    @property
    def marker_map(self) -> dict[str, str]:
        """Marker label -> the name of the joint it rides on (what ``load_skeleton``'s ``markers`` takes)."""
        return dict(zip(self.marker_labels, self.marker_joints, strict=True))

    @property
    def markers(self) -> LocalMarkers:
        """The local markers as :class:`~pipeline.core.posesolve.LocalMarkers` (labels, joints, positions, blend)."""
        from pipeline.core.posesolve import LocalMarkers

        return LocalMarkers(self.marker_labels, self.marker_joints, self.local_markers, self.marker_blend)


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


def skeleton_stage(rig: Rig) -> Any:
    """An in-memory stage holding ``rig``: the Skeleton bound to the reference scan's animation, one SkelAnimation
    per scan in ``rig.poses`` order. The marker skin weights (``rig.marker_blend``, when not None) are written flat,
    row by row, as ``posable:markers:skinWeights`` and ``posable:markers:skinJoints``."""
    from pxr import Gf, Sdf, UsdSkel, Vt

    parents = rig.parents
    stage, root = new_stage("Rig", "SkelRoot")
    skel = UsdSkel.Skeleton.Define(stage, "/Rig/Skeleton")
    skel.CreateJointsAttr(Vt.TokenArray(list(rig.joint_paths)))
    skel.CreateBindTransformsAttr(_usd_matrices(rig.bind))
    skel.CreateRestTransformsAttr(_usd_matrices(_local(rig.bind, parents)))
    prim = skel.GetPrim()
    vec3 = Sdf.ValueTypeNames.Vector3dArray
    prim.CreateAttribute("posable:kinematics:boneTranslations", vec3, custom=True).Set(
        Vt.Vec3dArray.FromNumpy(np.ascontiguousarray(rig.bone_translations, dtype=np.float64)))
    prim.CreateAttribute("posable:kinematics:axes", vec3, custom=True).Set(
        Vt.Vec3dArray.FromNumpy(np.ascontiguousarray(rig.axes, dtype=np.float64)))
    prim.CreateAttribute("posable:markers:labels", Sdf.ValueTypeNames.TokenArray, custom=True).Set(
        Vt.TokenArray(list(rig.marker_labels)))
    prim.CreateAttribute("posable:markers:joints", Sdf.ValueTypeNames.TokenArray, custom=True).Set(
        Vt.TokenArray(list(rig.marker_joints)))
    prim.CreateAttribute("posable:markers:positions", Sdf.ValueTypeNames.Point3dArray, custom=True).Set(
        Vt.Vec3dArray.FromNumpy(np.ascontiguousarray(rig.local_markers, dtype=np.float64)))
    if rig.marker_blend is not None:
        prim.CreateAttribute("posable:markers:skinWeights", Sdf.ValueTypeNames.DoubleArray, custom=True).Set(
            Vt.DoubleArray(rig.marker_blend.ravel().tolist()))
        prim.CreateAttribute("posable:markers:skinJoints", Sdf.ValueTypeNames.TokenArray, custom=True).Set(
            Vt.TokenArray([n for row in rig.marker_skin_joints or () for n in row]))
    prim.SetCustomDataByKey("posable:solve", _typed(rig.report.custom_data()))

    UsdSkel.BindingAPI.Apply(prim)
    anims = stage.DefinePrim("/Rig/Animations", "Scope")
    for scan, pose in rig.poses.items():
        anim = UsdSkel.Animation.Define(stage, anims.GetPath().AppendChild(scan))
        anim.CreateJointsAttr(Vt.TokenArray(list(rig.joint_paths)))
        local = _local(pose.frames, parents)
        quats = [Gf.Quatf(Gf.Matrix4d(*m.T.ravel().tolist()).ExtractRotationQuat()) for m in local]
        anim.CreateTranslationsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(local[:, :3, 3], np.float32)))
        anim.CreateRotationsAttr(Vt.QuatfArray(quats))
        anim.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * len(rig.joint_paths)))
        p = anim.GetPrim()
        p.CreateAttribute("posable:pose:baseTranslation", Sdf.ValueTypeNames.Double3, custom=True).Set(
            Gf.Vec3d(*pose.base_translation.tolist()))
        p.CreateAttribute("posable:pose:rotations", Sdf.ValueTypeNames.QuatdArray, custom=True).Set(
            Vt.QuatdArray([Gf.Quatd(float(q[0]), Gf.Vec3d(*q[1:].tolist())) for q in pose.rotations]))
        p.CreateAttribute("posable:pose:angles", Sdf.ValueTypeNames.DoubleArray, custom=True).Set(
            Vt.DoubleArray(pose.angles.tolist()))
        # World frames in double precision: the animation's float rotations lose ~1e-7.
        p.CreateAttribute("posable:pose:frames", Sdf.ValueTypeNames.Matrix4dArray, custom=True).Set(
            _usd_matrices(pose.frames))
    UsdSkel.BindingAPI(prim).CreateAnimationSourceRel().SetTargets([anims.GetPath().AppendChild(rig.reference)])
    del root
    return stage


def _optional_array(prim: Any, name: str) -> np.ndarray | None:
    attribute = prim.GetAttribute(name)
    value = attribute.Get() if attribute else None
    return None if value is None else np.asarray(value, dtype=np.float64)


def _matrices(value: Any) -> Array:
    return np.array([np.array(m).T for m in value], dtype=np.float64).reshape(-1, 4, 4)


def read_skeleton(path: str | Path) -> Rig:
    """The solved rig of ``rig/skeleton.usda`` (:class:`Rig`). A wall-clock figure an older layer's report still
    carries (:data:`WALL_CLOCK_KEYS`) is dropped. InputError for a layer that is not a rig."""
    from pxr import Usd, UsdSkel

    stage = Usd.Stage.Open(str(path))
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath("/Rig/Skeleton"))
    if not skel:
        raise InputError(path, "no Skeleton at /Rig/Skeleton: not a rig layer (run the solve stage)")
    prim = skel.GetPrim()
    labels = [str(t) for t in prim.GetAttribute("posable:markers:labels").Get()]
    blend, skin_joints = _optional_array(prim, "posable:markers:skinWeights"), None
    if blend is not None:
        count = len(labels)
        names = [str(t) for t in prim.GetAttribute("posable:markers:skinJoints").Get() or ()]
        if count == 0 or blend.size % count or len(names) != blend.size:
            raise InputError(path, f"posable:markers:skinWeights holds {blend.size} weights and skinJoints "
                                   f"{len(names)} names for {count} markers: expected B of each per marker")
        width = blend.size // count
        blend = blend.reshape(count, width)
        skin_joints = tuple(tuple(names[m * width:(m + 1) * width]) for m in range(count))
    poses = {}
    for anim_prim in stage.GetPrimAtPath("/Rig/Animations").GetChildren():
        rot = anim_prim.GetAttribute("posable:pose:rotations").Get()
        poses[anim_prim.GetName()] = ScanPose(
            frames=_matrices(anim_prim.GetAttribute("posable:pose:frames").Get()),
            base_translation=np.array(anim_prim.GetAttribute("posable:pose:baseTranslation").Get()),
            rotations=np.array([[q.GetReal(), *q.GetImaginary()] for q in rot], dtype=np.float64).reshape(-1, 4),
            angles=np.asarray(anim_prim.GetAttribute("posable:pose:angles").Get(), dtype=np.float64))
    targets = UsdSkel.BindingAPI(prim).GetAnimationSourceRel().GetTargets()
    reference = targets[0].name if targets else ""
    if reference not in poses:
        raise InputError(path, f"skel:animationSource names no scan of /Rig/Animations ({reference or 'none'})")
    try:
        return Rig(
            joint_paths=tuple(str(t) for t in skel.GetJointsAttr().Get()),
            bone_translations=np.asarray(prim.GetAttribute("posable:kinematics:boneTranslations").Get()),
            axes=np.asarray(prim.GetAttribute("posable:kinematics:axes").Get()),
            marker_labels=tuple(labels),
            marker_joints=tuple(str(t) for t in prim.GetAttribute("posable:markers:joints").Get()),
            local_markers=np.asarray(prim.GetAttribute("posable:markers:positions").Get()),
            report=SolveReport.from_mapping(dict(prim.GetCustomDataByKey("posable:solve") or {})),
            poses=poses, reference=reference, marker_blend=blend, marker_skin_joints=skin_joints)
    except ValueError as err:
        raise InputError(path, str(err)) from None
