"""``make bench``: the compose stage, and what its per-pose layers buy when a DCC opens the asset.

``compose.seconds``: the compose stage on the first built asset under the work folder (the paper session when
bench_scans and the displace benchmark built it, else the quick session, built here), every variant baked;
``compose.variants``, ``compose.bytes`` {``interface``, ``payload``, ``poses``}. The baseline is the naive layout:
every variant's render points authored inside the variant set of one flat layer (``flat.usdc``, the same
points). ``compose.open_seconds`` {``ours``, ``flat``} is opening the asset, selecting one variant and reading its
points; ``open_ratio`` = flat / ours, below 1 (docs/results.md): crate reads a flat layer's arrays lazily, so
the flat layout opens faster, and what the per-pose layers buy is incremental writes (a new or re-baked pose
rewrites one file) rather than opening speed.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from benchmarks.bench_posespace import find_asset


def _open_and_read(path: Path, variant: str) -> float:
    from pxr import Usd

    started = time.perf_counter()
    stage = Usd.Stage.Open(str(path))
    stage.GetPrimAtPath("/Body").GetVariantSets().GetVariantSet("pose").SetVariantSelection(variant)
    points = stage.GetPrimAtPath("/Body/Rig/surface").GetAttribute("points").Get()
    assert points is not None and len(points) > 0
    return time.perf_counter() - started  # the stage and its layers are released on return: each open is cold


def _flat_layer(asset: Path, target: Path, variants: list[str]) -> None:
    """The naive baseline: one layer whose ``pose`` variants hold every pose's points inline."""
    from pxr import Sdf, Usd, Vt

    layer = Sdf.Layer.CreateNew(str(target))
    body = Sdf.CreatePrimInLayer(layer, "/Body")
    body.specifier = Sdf.SpecifierDef
    layer.defaultPrim = "Body"
    vset = Sdf.VariantSetSpec(body, "pose")
    for name in variants:
        pose = Usd.Stage.Open(str(asset / "poses" / f"{name}.usdc"))
        points = pose.GetPrimAtPath("/Pose/Surface").GetAttribute("points").Get()
        spec = Sdf.VariantSpec(vset, name).primSpec
        rig = Sdf.PrimSpec(spec, "Rig", Sdf.SpecifierDef)
        surface = Sdf.PrimSpec(rig, "surface", Sdf.SpecifierDef, "Mesh")
        attr = Sdf.AttributeSpec(surface, "points", Sdf.ValueTypeNames.Point3fArray)
        attr.default = Vt.Vec3fArray(points)
    body.variantSetNameList.Prepend("pose")
    layer.Save()


def run(work: Path) -> dict:
    from pipeline.asset import open_asset
    from pipeline.builder import StageContext, run_stage
    from pipeline.executor import make_executor
    from pipeline.session import load_session

    source = find_asset(Path(work))
    asset = Path(work) / "compose_bench" / "asset"
    if asset.exists():
        shutil.rmtree(asset.parent)
    # The built asset without what compose writes (posable.json keeps pointing at the source's session).
    shutil.copytree(source, asset, ignore=shutil.ignore_patterns("poses", "anim", "edits", "asset.usda",
                                                                 "payload.usdc", "asset.usdz"))
    layout, session_dir = open_asset(asset)
    context = StageContext(layout, load_session(session_dir), make_executor(1))
    started = time.perf_counter()
    report = run_stage("compose", context)
    seconds = time.perf_counter() - started
    variants = sorted(p.stem for p in (asset / "poses").glob("*.usdc"))
    flat = asset.parent / "flat.usdc"
    _flat_layer(asset, flat, variants)
    pick = variants[len(variants) // 2]
    ours = float(np.median([_open_and_read(asset / "asset.usda", pick) for _ in range(3)]))
    naive = float(np.median([_open_and_read(flat, pick) for _ in range(3)]))
    out = {
        "seconds": seconds, "status": report.status, "variants": len(variants),
        "seconds_per_variant": seconds / max(len(variants), 1),
        "bytes": {"interface": (asset / "asset.usda").stat().st_size,
                  "payload": (asset / "payload.usdc").stat().st_size,
                  "poses": sum(p.stat().st_size for p in (asset / "poses").iterdir())},
        "flat_bytes": flat.stat().st_size,
        "open_seconds": {"ours": ours, "flat": naive}, "open_ratio": naive / ours,
    }
    print(f"compose: {len(variants)} variants in {seconds:.1f} s; open + read one variant {ours * 1000:.0f} ms vs "
          f"{naive * 1000:.0f} ms for one flat layer ({naive / ours:.1f}x)")
    return out


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(Path(sys.argv[1])), indent=2))
