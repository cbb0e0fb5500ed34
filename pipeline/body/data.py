"""A built asset's layers as the arrays a :class:`pipeline.body.model.PosableBody` is built from.

:func:`read_body_data` reads ``rig/skeleton.usda``, ``template/cage.usda``, ``examples.usda`` and the EXR atlases
it lists into a :class:`BodyData`; nothing else of the asset. Units: metres, radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.core.kinematics import Kinematics, Poses
from pipeline.core.rotations import quat_canonical
from pipeline.core.subdivision import Subdivision
from pipeline.errors import InputError

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

DATASETS = ("arm", "shoulder", "torso")
"""The data sets, as ``cage.usda``'s face tags and ``examples.usda`` name them."""
REFERENCE_DATASET = "reference"
"""The data set ``examples.usda`` gives the reference scan."""


@dataclass(frozen=True)
class Example:
    """One example scan: its name, data set, solved pose (``rotations (J, 4)``, ``angles (J,)`` radians,
    ``base_translation (3,)`` metres) and ``displacement (N,)`` float64 metres along the limit normal at the
    level-``atlas_level`` vertices."""

    scan: str
    dataset: str
    rotations: Array
    angles: Array
    displacement: Array
    base_translation: Array = field(default_factory=lambda: np.zeros(3))


@dataclass(frozen=True)
class BodyData:
    """Everything a :class:`PosableBody` is built from, as arrays (what :func:`read_body_data` reads).

    Skeleton: ``joint_names (J,)`` base names parents first, ``parents (J,)`` (-1 at the root), ``kinematics``
    (bone translations, axes; metres), ``bind (J, 4, 4)`` world frames of the bind (reference) pose, column
    vectors, ``reference_pose`` (the reference scan's pose, length 1). Cage: ``cage_points (C, 3)`` bind pose,
    metres; ``cage_faces (F, 4)``; UsdSkel influences ``joint_indices``/``joint_weights (C, K)``;
    ``point_mirror (C,)``, ``face_mirror (F,)``; ``face_datasets`` per face; ``point_names`` ``ring.point``;
    ``atlas_level``. ``examples``: the reference scan's among them (data set ``"reference"``). Markers (for
    :meth:`PosableBody.solve_poses`, optional): ``marker_labels``, ``marker_joints``, ``local_markers (M, 3)``,
    ``marker_blend (M, B)`` (skin blend weights on each marker's influences, the rig's ``skinWeights``;
    None: rigid markers).
    ``underdetermined``: ``(scan, joint)`` pairs the solve could not determine from the markers (its report).
    """

    joint_names: tuple[str, ...]
    parents: IntArray
    kinematics: Kinematics
    bind: Array
    reference_pose: Poses
    cage_points: Array
    cage_faces: IntArray
    joint_indices: IntArray
    joint_weights: Array
    point_mirror: IntArray
    face_mirror: IntArray
    face_datasets: tuple[tuple[str, ...], ...]
    point_names: tuple[str, ...]
    atlas_level: int
    examples: tuple[Example, ...]
    marker_labels: tuple[str, ...] = ()
    marker_joints: tuple[str, ...] = ()
    local_markers: Array = field(default_factory=lambda: np.zeros((0, 3)))
    marker_blend: Array | None = None
    underdetermined: tuple[tuple[str, str], ...] = ()

    @property
    def reference(self) -> str:
        """The reference scan's name."""
        refs = [e.scan for e in self.examples if e.dataset == REFERENCE_DATASET]
        if len(refs) != 1:
            raise ValueError(f"examples: expected exactly one example of data set {REFERENCE_DATASET!r}, "
                             f"got {len(refs)}")
        return refs[0]


def read_body_data(asset_dir: str | Path) -> BodyData:
    """Read a built asset's layers into a :class:`BodyData`: ``rig/skeleton.usda``, ``template/cage.usda``,
    ``examples.usda`` and the EXR atlases it lists. Raises :class:`~pipeline.errors.InputError` naming a
    missing layer or an example without a solved pose."""
    from pipeline.asset import AssetLayout
    from pipeline.formats.exr import read_atlas
    from pipeline.stages.displace import read_examples
    from pipeline.usd.cage import read_cage
    from pipeline.usd.skeleton import read_skeleton

    layout = AssetLayout(Path(asset_dir).resolve())
    for path, stage in ((layout.skeleton_layer, "solve"), (layout.cage_layer, "template"),
                        (layout.examples_layer, "displace")):
        if not path.is_file():
            raise InputError(path, f"missing: run the {stage} stage first")
    rig = read_skeleton(layout.skeleton_layer)
    cage = read_cage(layout.cage_layer)
    if tuple(cage.joint_paths) != rig.joint_paths:
        raise InputError(layout.cage_layer, "the cage is bound to other joints than rig/skeleton.usda has")
    sub = Subdivision(np.full(len(cage.faces), 4), cage.faces.ravel(), len(cage.points))
    grids = sub.face_grids(cage.atlas_level)
    examples = []
    for entry in read_examples(layout):
        scan = entry["scan"]
        if scan not in rig.poses:
            raise InputError(layout.skeleton_layer, f"no solved pose for example '{scan}'")
        disp, _, meta = read_atlas(layout.root / entry["texture"])
        if meta.level != cage.atlas_level or disp.shape[0] != len(cage.faces):
            raise InputError(layout.root / entry["texture"], f"atlas level {meta.level} with {disp.shape[0]} tiles "
                                                             f"does not match the cage (level {cage.atlas_level}, "
                                                             f"{len(cage.faces)} faces)")
        d = np.zeros(sub.vertex_count(cage.atlas_level))
        d[grids] = disp
        solved = rig.poses[scan]
        examples.append(Example(scan, entry["dataset"], quat_canonical(solved.rotations), solved.angles, d,
                                solved.base_translation))
    refs = [e.scan for e in examples if e.dataset == REFERENCE_DATASET]
    if len(refs) != 1:
        raise InputError(layout.examples_layer, f"expected one example of data set '{REFERENCE_DATASET}' (the "
                                                f"reference scan), got {len(refs)}")
    ref = rig.poses[refs[0]]
    reference_pose = Poses(ref.base_translation[None], quat_canonical(ref.rotations)[None], ref.angles[None])
    return BodyData(
        joint_names=rig.joint_names, parents=rig.parents, kinematics=rig.kinematics,
        bind=np.asarray(cage.bind, dtype=np.float64), reference_pose=reference_pose,
        cage_points=cage.points, cage_faces=cage.faces, joint_indices=cage.joint_indices,
        joint_weights=cage.joint_weights, point_mirror=cage.point_mirror, face_mirror=cage.face_mirror,
        face_datasets=cage.face_datasets, point_names=cage.point_names, atlas_level=cage.atlas_level,
        examples=tuple(examples), marker_labels=rig.marker_labels, marker_joints=rig.marker_joints,
        local_markers=rig.local_markers, marker_blend=rig.marker_blend,
        underdetermined=underdetermined_pairs(rig.report.underdetermined))


def underdetermined_pairs(entries: Any) -> tuple[tuple[str, str], ...]:
    """``"scan:joint"`` strings of the solve report as pairs."""
    out = []
    for entry in entries or ():
        scan, _, joint = str(entry).partition(":")
        if joint:
            out.append((scan, joint))
    return tuple(out)
