"""compose (paper §5, §6): the delivered USD asset, its pose variants baked by k-NN blending.

Reads the rig, the cage and the examples (through :class:`pipeline.body.model.PosableBody`), and writes the layers of
:mod:`pipeline.usd.composed` into the asset folder (docs/design.md, "Stages and the asset folder"): one pose
layer and one blended displacement atlas (plus its MIP-mapped renderer copy) per variant, ``payload.usdc``, and
last ``asset.usda``, the interface: a run interrupted before the end leaves the previous ``asset.usda`` (or
none), never one that names missing files.

Variants, in this order: ``reference`` (the neutral pose), every other example scan (its solved pose, where the
subject stood in the scanner), and the poses of ``session.toml``'s ``[poses.<name>]`` (Table-1 joint angles in
degrees, :func:`pipeline.core.namedpose.skeleton_poses`, at the reference scan's place). Each variant's
surface is ``PosableBody.evaluate`` of its pose with the stage's method (``knn`` by default, k = 8); its atlas
holds ``PosableBody.displacement`` of that pose, with ``coverage`` = the example's own coverage for a scan's
variant (its displacement is that scan's) and 0 for a named pose (interpolated, nothing measured).

Edits (paper Fig. 8): with ``edits``/``girth`` and ``edit_name``, the stage writes the same layout into
``edits/<name>/`` instead: its own ``rig/skeleton.usda`` (the edited bones, the reference pose only) and
``template/cage.usda`` (the edited cage), then poses, payload and interface, so the edited body is an asset
of its own that the unedited one never sees.

Each pose layer is stamped with the stage's provenance, the pose and the digests of its atlas and texture, so a
rerun after a crash re-bakes only the poses that are missing or stale, and a pose whose files a stopped run with
other inputs rewrote is never taken for current (docs/reliability.md).
"""

from __future__ import annotations

import struct
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.asset import (
    AssetLayout,
    Provenance,
    checked_name,
    file_digest,
    layer_identity,
    layer_is_current,
    remove_stale_temporaries,
    save_stage_atomically,
)
from pipeline.builder import StageContext, StageReport
from pipeline.core.posespace import DEFAULT_K
from pipeline.errors import InputError
from pipeline.executor import progress_bar

NAME = "compose"
REFERENCE_VARIANT = "reference"


@dataclass(frozen=True)
class ComposeConfig:
    """The compose stage's options.

    ``method``/``k``: the pose-space model of :class:`~pipeline.body.model.PosableBody` that bakes every variant;
    ``selection``: the variant the interface selects; ``edits`` (``{"forearm_length": -0.06}``, metres) and
    ``girth`` (a factor): an edited body (:func:`pipeline.body.edits.edit_rig`), written under ``edits/<edit_name>/``;
    ``usdz``: also package the asset as ``<folder>.usdz`` (variants kept).
    """

    method: str = "knn"
    k: int = DEFAULT_K
    selection: str = REFERENCE_VARIANT
    edits: dict[str, float] = field(default_factory=dict)
    girth: float | None = None
    edit_name: str | None = None
    usdz: bool = False

    def __post_init__(self) -> None:
        # The edit's name is checked where it becomes a folder (AssetLayout.edit_dir); a selection only looks one up.
        checked_name(self.selection, "--selection", identifier=True)

    def as_dict(self) -> dict[str, Any]:
        """The provenance stamp's config: every field."""
        return asdict(self)


@dataclass(frozen=True)
class PoseToBake:
    """A variant's name, its pose (``Poses`` of length 1), what it is (for the pose layer) and its coverage value
    source (the example scan, or None for a named pose)."""

    name: str
    pose: Any
    description: dict[str, Any]
    example: str | None


def output_folder(layout: AssetLayout, config: ComposeConfig) -> Path:
    """Where the stage writes: the asset folder, or ``edits/<edit_name>/`` for an edited body."""
    if config.edits or config.girth is not None:
        if config.edit_name is None:
            raise InputError("--as", "an edited body needs a name for its folder (posable compose --as NAME)")
        return layout.edit_dir(config.edit_name)
    return layout.root


def _provenance(context: StageContext, config: ComposeConfig) -> Provenance:
    layout = context.layout
    inputs = {"rig/skeleton.usda": layer_identity(layout.skeleton_layer),
              "template/cage.usda": layer_identity(layout.cage_layer),
              "examples.usda": layer_identity(layout.examples_layer)}
    for scan in context.session.scans:
        inputs[f"displacement/{scan.name}.exr"] = file_digest(layout.displacement_texture(scan.name))
    config_dict = config.as_dict() | {"session_poses": context.session.poses}
    return Provenance(NAME, config_dict, inputs)


def poses_to_bake(context: StageContext, body: Any) -> list[PoseToBake]:
    """Every variant of the asset (module docstring), validated: names are unique and valid USD identifiers."""
    from pipeline.core.namedpose import skeleton_poses

    out = [PoseToBake(REFERENCE_VARIANT, body.rest_pose(), {"kind": "reference", "scan": body.reference},
                      body.reference)]
    for scan in body.examples:
        if scan != body.reference:
            out.append(PoseToBake(scan, body.example_pose(scan), {"kind": "scan", "scan": scan}, scan))
    session_file = context.session.root / "session.toml"
    names = {p.name for p in out}
    rest = body.rest_pose()
    for name, angles in sorted(context.session.poses.items()):
        if name in names:
            raise InputError(f"{session_file}: poses.{name}", f"pose name '{name}' is already a variant "
                                                              "(a scan or 'reference'); rename it")
        pose = skeleton_poses([{k: float(v) for k, v in angles.items()}], body.joint_names,
                              [int(p) for p in body.data.parents], body.kinematics, rest.base_translation[0])
        out.append(PoseToBake(name, pose, {"kind": "named", "degrees": dict(sorted(angles.items()))}, None))
    return out


def _local_transforms(frames: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Parent-relative ``(J, 4, 4)`` from world frames ``(J, 4, 4)`` (column vectors)."""
    out = np.empty_like(frames)
    for j, p in enumerate(parents):
        out[j] = frames[j] if p < 0 else np.linalg.solve(frames[p], frames[j])
    return out


def _write_edited_rig(source: AssetLayout, folder: Path, body: Any, prov: Provenance) -> None:
    """``rig/skeleton.usda`` and ``template/cage.usda`` of an edited body, under ``folder``."""
    from pipeline.usd.cage import cage_stage, read_cage
    from pipeline.usd.skeleton import ScanPose, SolveReport, read_skeleton, skeleton_stage

    rig = read_skeleton(source.skeleton_layer)
    cage = read_cage(source.cage_layer)
    rest = body.rest_pose()
    pose = ScanPose(body.frames(rest)[0], rest.base_translation[0], rest.rotations[0], rest.angles[0])
    # The edited kinematics, the reference pose alone (its rest pose), the source rig's markers; no solve report.
    stage = skeleton_stage(replace(rig, bone_translations=body.kinematics.bone_translations,
                                   axes=body.kinematics.axes, report=SolveReport(edited=True),
                                   poses={body.reference: pose}, reference=body.reference))
    edited = AssetLayout(folder)
    save_stage_atomically(stage, edited.skeleton_layer, prov)
    layer = cage_stage(body.cage_points, cage.faces, cage.joint_indices, cage.joint_weights, cage.st,
                       cage.point_mirror, cage.face_mirror, cage.face_datasets, cage.point_names, cage.atlas_level,
                       cage.atlas_gutter, dict(cage.report) | {"edits": str(body.edits), "girth": str(body.girth)})
    save_stage_atomically(layer, edited.cage_layer, prov)


def _bake_pose(folder: Path, body: Any, joint_paths: tuple[str, ...], item: PoseToBake, faces: np.ndarray,
               grids: np.ndarray, gutter: int, coverage: dict[str, np.ndarray], prov: Provenance) -> np.ndarray:
    """Write one variant's atlas, renderer texture and pose layer; returns its surface extent ``(2, 3)``."""
    from pipeline.core.meshnormals import vertex_normals
    from pipeline.formats.exr import AtlasMeta, make_mipmapped, write_atlas
    from pipeline.usd.composed import pose_layer

    layer_path, atlas_path, texture_path = _pose_files(folder, item.name)
    if _pose_is_current(folder, item.name, prov):
        from pxr import Sdf

        layer = Sdf.Layer.OpenAsAnonymous(str(layer_path))  # held: a spec does not keep its layer alive
        return np.array(layer.GetAttributeAtPath("/Pose/Surface.extent").default, dtype=np.float64)
    d = body.displacement(item.pose)[0]
    points = body.evaluate(item.pose)
    normals = vertex_normals(points, faces)
    cover = coverage[item.example] if item.example in coverage else np.zeros(len(d))
    pose_json = {"variant": item.name} | item.description
    write_atlas(atlas_path, d[grids], cover[grids].astype(np.float32), AtlasMeta(item.name, body.level, pose_json,
                                                                                 gutter))
    make_mipmapped(atlas_path, texture_path)
    local = _local_transforms(body.frames(item.pose)[0], body.data.parents)
    save_stage_atomically(pose_layer(joint_paths, local, points, normals, pose_json), layer_path,
                          _pose_provenance(folder, item.name, prov))
    return np.array([points.min(axis=0), points.max(axis=0)])


def _pose_files(folder: Path, name: str) -> tuple[Path, Path, Path]:
    """A variant's pose layer, displacement atlas and renderer texture (the layer is written last)."""
    poses = folder / "poses"
    name = checked_name(name, f"variant {name!r}", identifier=True)
    return poses / f"{name}.usdc", poses / f"{name}.exr", poses / f"{name}.tex.exr"


def _pose_provenance(folder: Path, name: str, prov: Provenance) -> Provenance:
    """A pose layer's stamp: the stage's, the pose, and the digests of the atlas and texture beside it.

    With the digests, a pose layer is current only next to the very files it was written with: a run that
    re-baked the atlas and was killed before the layer leaves a layer that is no longer current, even when a
    later run has the first run's inputs again.
    """
    _, atlas, texture = _pose_files(folder, name)
    return Provenance(f"{NAME}:pose", {"pose": name, "stage": prov.digest()},
                      {"atlas": file_digest(atlas), "texture": file_digest(texture)})


def _pose_is_current(folder: Path, name: str, prov: Provenance) -> bool:
    layer, atlas, texture = _pose_files(folder, name)
    return (layer.is_file() and atlas.is_file() and texture.is_file()
            and layer_is_current(layer, _pose_provenance(folder, name, prov)))


def usdz_path(layout: AssetLayout, folder: Path) -> Path:
    """Where ``ComposeConfig.usdz`` packages the asset written into ``folder``."""
    return folder.with_suffix(".usdz") if folder != layout.root else layout.root / "asset.usdz"


def composed_is_current(layout: AssetLayout, folder: Path, prov: Provenance, usdz: Path | None = None) -> bool:
    """True when everything the stage writes into ``folder`` carries ``prov``: the interface, the payload, the
    edited rig and cage of an edited body, and every variant the interface names (its pose layer, atlas and
    texture); and the ``usdz`` package exists when one is asked for (a run removes it before it writes the
    interface). ``asset.usda`` alone is not enough: a run with other inputs that was killed after re-baking a
    pose or the payload leaves the older interface in place, current for the first inputs."""
    if usdz is not None and not usdz.is_file():
        return False
    from pxr import Sdf

    from pipeline.usd.composed import ROOT, VARIANT_SET

    interface = folder / "asset.usda"
    layers = [interface, folder / "payload.usdc"]
    if folder != layout.root:
        edited = AssetLayout(folder)
        layers += [edited.skeleton_layer, edited.cage_layer]
    if not all(layer_is_current(p, prov) for p in layers):
        return False
    layer = Sdf.Layer.OpenAsAnonymous(str(interface))  # held: a spec does not keep its layer alive
    body = layer.GetPrimAtPath(ROOT)
    names = list(body.variantSets[VARIANT_SET].variants.keys()) if body and VARIANT_SET in body.variantSets else []
    return bool(names) and all(_pose_is_current(folder, name, prov) for name in names)


def _coverages(layout: AssetLayout, examples: list[str], level: int, n_samples: int, grids: np.ndarray
               ) -> dict[str, np.ndarray]:
    from pipeline.formats.exr import read_atlas

    out = {}
    for scan in examples:
        _, cover, _ = read_atlas(layout.displacement_texture(scan))
        c = np.zeros(n_samples)
        c[grids] = cover
        out[scan] = c
    return out


def run(context: StageContext, config: ComposeConfig | None = None) -> StageReport:
    from pipeline import __version__
    from pipeline.body.model import PosableBody
    from pipeline.usd.cage import read_cage
    from pipeline.usd.composed import PoseVariant, interface_layer, payload_layer

    config = config or ComposeConfig()
    layout = context.layout
    for path, stage in ((layout.skeleton_layer, "solve"), (layout.cage_layer, "template"),
                        (layout.examples_layer, "displace")):
        if not path.is_file():
            raise InputError(path, f"missing: run the {stage} stage first")
    folder = output_folder(layout, config)
    prov = _provenance(context, config)
    interface = folder / "asset.usda"
    if composed_is_current(layout, folder, prov, usdz_path(layout, folder) if config.usdz else None):
        return StageReport(NAME, "skipped", f"{interface.relative_to(layout.root)} up to date")

    started = time.perf_counter()
    remove_stale_temporaries(folder / "poses")
    body = PosableBody.load(layout.root, method=config.method, k=config.k, edits=config.edits or None,
                            girth=config.girth)
    cage = read_cage(layout.cage_layer)
    items = poses_to_bake(context, body)
    names = [i.name for i in items]
    if config.selection not in names:
        raise InputError("selection", f"no variant '{config.selection}' (variants: {', '.join(names)})")
    if folder != layout.root:
        _write_edited_rig(layout, folder, body, prov)
    faces = body.faces()
    grids = body.subdivision.face_grids(body.level)
    coverage = _coverages(layout, list(body.examples), body.level, body.sample_count(), grids)
    extents = []
    with progress_bar(f"compose {len(items)} poses", len(items)) as progress:
        for item in items:  # one process: the body's operators are built once and shared by every pose
            extents.append(_bake_pose(folder, body, tuple(cage.joint_paths), item, faces, grids, cage.atlas_gutter,
                                      coverage, prov))
            progress.advance(progress.task_ids[0])
    lo = np.min([e[0] for e in extents], axis=0)
    hi = np.max([e[1] for e in extents], axis=0)
    variants = [PoseVariant(n, f"./poses/{n}.usdc", f"./poses/{n}.tex.exr") for n in names]
    report = {"poses": len(items), "method": config.method, "k": config.k, "level": int(body.level)}
    save_stage_atomically(payload_layer(faces, variants, report), folder / "payload.usdc", prov)
    usdz = usdz_path(layout, folder) if config.usdz else None
    if usdz is not None:  # a package is current only when made after the interface it holds (composed_is_current)
        usdz.unlink(missing_ok=True)
    to_posable = _scanner_to_posable(layout.scan_layer(context.session.reference_scan))
    save_stage_atomically(interface_layer(context.session.name, names, config.selection, np.array([lo, hi]),
                                          __version__, to_posable), interface, prov)
    if usdz is not None:
        package_usdz(interface, usdz)
    report["seconds"] = round(time.perf_counter() - started, 2)  # in the report only: layers stay deterministic
    return StageReport(NAME, "ran", f"{len(items)} pose variants baked by {config.method} (k = {config.k}) at level "
                                    f"{body.level} into {interface.relative_to(layout.root)}", details=report)


def _scanner_to_posable(reference_layer: Path) -> np.ndarray | None:
    """The ``(4, 4)`` transform ingest applied to the scans, as it recorded it in the reference scan's layer (None:
    a layer from before it was recorded)."""
    from pipeline.usd.scans import read_scan_metadata

    recorded = read_scan_metadata(reference_layer).get("scannerToPosable")
    return None if recorded is None else np.array(list(recorded), dtype=np.float64).reshape(4, 4)


def package_usdz(interface: Path, target: Path) -> None:
    """``target``: a usdz package of the asset (``UsdUtils.CreateNewUsdzPackage`` keeps the variants), atomically."""
    from pxr import Sdf, UsdUtils

    from pipeline.asset import atomic_path

    with atomic_path(target) as tmp:
        usdz = Path(str(tmp)).with_suffix(".usdz")
        if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(interface)), str(usdz)):
            raise OSError(f"{target}: UsdUtils could not package {interface}")
        fix_zip_dates(usdz)
        usdz.replace(tmp)


_ZIP_DATE = struct.pack("<HH", 0, (1 << 5) | 1)
"""A zip entry's DOS modification time and date: 00:00:00, 1980-01-01 (as ``pipeline.formats.arrays`` writes)."""


def fix_zip_dates(path: Path) -> None:
    """Give every entry of the zip file ``path`` the fixed date :data:`_ZIP_DATE`, in place.

    USD's zip writer stamps each entry with its file's modification time, so two packages of the same bytes
    differed. Only the date fields change: sizes, offsets and usdz's 64-byte data alignment stay as written.
    """
    import zipfile

    with zipfile.ZipFile(path) as archive:
        offsets = [info.header_offset for info in archive.infolist()]
    data = bytearray(path.read_bytes())
    for offset in offsets:  # local file headers: time and date at bytes 10-13
        if data[offset:offset + 4] != b"PK\x03\x04":
            raise OSError(f"{path}: no local zip header at {offset}")
        data[offset + 10:offset + 14] = _ZIP_DATE
    end = data.rfind(b"PK\x05\x06")
    if end < 0:
        raise OSError(f"{path}: no end of the zip's central directory")
    (entries,) = struct.unpack_from("<H", data, end + 10)
    (cursor,) = struct.unpack_from("<I", data, end + 16)
    if entries == 0xFFFF or cursor == 0xFFFFFFFF:  # a zip64 directory (over 4 GB): left as USD wrote it
        return
    for _ in range(entries):  # central directory records: time and date at bytes 12-15
        if data[cursor:cursor + 4] != b"PK\x01\x02":
            raise OSError(f"{path}: no central zip header at {cursor}")
        data[cursor + 12:cursor + 16] = _ZIP_DATE
        name, extra, comment = struct.unpack_from("<HHH", data, cursor + 28)
        cursor += 46 + name + extra + comment
    path.write_bytes(bytes(data))
