"""Bake throughput: the quick asset's take baked to chunked USD caches, serial against a local Dask cluster.

For the quick asset composed at level 5 and again at level 4 (the same session, the template's atlas at level 4),
the session's 120-frame BVH take is baked with :func:`pipeline.stages.bake.bake` in chunks of 30 frames (all of it: the
retarget, ``PosableBody.evaluate_many`` per frame, normals, the skeleton animation, writing the ``.usdc`` chunks,
``UsdUtils.StitchClips`` and the shot):

- ``1worker``: in this process (the serial executor), from a cold start (the body's operators built first);
- ``2workers``: on a ``distributed.LocalCluster`` of two worker processes on 127.0.0.1, started beforehand (as a
  farm's cluster stands), each worker loading the body once; the chunks must equal the serial ones byte for byte;
- ``_warm``: the same again with the bodies already loaded (what a long take costs per frame), best of 2.

Baseline, in the same run: ``UsdSkel.BakeSkinning`` of a linear-blend-skinned mesh with the same point count (the
level-L samples in the bind pose, 4 influences each; :func:`benchmarks.bench_posespace._usdskel_stage`) over the
same frames, baked in memory and exported to ``.usdc`` (``usdskel_frames_per_second``; ``ratio_vs_usdskel_*``: the
bake's frames per second over it, cold with two workers, and warm with one and two); and the same mesh with vertex
normals, which UsdSkel skins and bakes too, so that it writes what the posable bake writes, points and normals
(``usdskel_normals_frames_per_second``, ``ratio_vs_usdskel_normals_*``). Also the bytes per baked
frame and the peak resident memory of a serial bake in a child process (``memory_peak_mib``). Wall times on
a shared machine: the neighbours' load counts too.

    .venv/bin/python -m benchmarks.bench_bake [WORK]    # prints the result as JSON
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

CHUNK = 30
REPEAT = 2
"""Warm runs and the UsdSkel baseline: the best of this many (the machine is shared)."""
TAKE = "bench"
REPO = Path(__file__).resolve().parents[1]


def quick_assets(work: Path) -> dict[int, Path]:
    """The quick session's asset composed at level 5 (``work/quick/asset``, shared with bench_posespace) and a copy
    re-templated at level 4 (``work/quick4/asset``), built where missing."""
    from pipeline.builder import build
    from pipeline.stages.template import TemplateConfig
    from pipeline.synth.session import synthesize

    session, asset5 = work / "quick" / "session", work / "quick" / "asset"
    if not (session / "session.toml").is_file():
        synthesize(session, "quick", seed=0)
    stages = ("ingest", "markers", "solve", "template", "displace", "compose")
    build(session, asset5, stages=stages)
    asset4 = work / "quick4" / "asset"
    if not asset4.is_dir():  # the scans, markers and solve are the same: copy them, redo template onwards
        shutil.copytree(asset5, asset4, ignore=shutil.ignore_patterns("anim", "poses", "pictures"))
    build(session, asset4, stages=stages, configs={"template": TemplateConfig(atlas_level=4)})
    return {5: asset5, 4: asset4}


def _chunk_bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob(f"{TAKE}.*-*.usdc"))}


def _timed_bake(asset: Path, motion: Path, executor=None) -> tuple[float, object]:
    from pipeline.stages.bake import BakeOptions, bake

    shutil.rmtree(asset / "anim" / TAKE, ignore_errors=True)
    started = time.perf_counter()
    report = bake(asset, motion, BakeOptions(TAKE, chunk=CHUNK), executor)
    return time.perf_counter() - started, report


def _usdskel(asset: Path, motion: Path, level: int, folder: Path, normals: bool = False) -> dict:
    """UsdSkel.BakeSkinning of an LBS mesh with the level's point count over the take's frames, then its export;
    ``normals``: the mesh has vertex normals, baked with the points."""
    from pxr import Gf, UsdSkel

    from benchmarks.bench_posespace import _usdskel_stage
    from pipeline.body.model import PosableBody
    from pipeline.motion.retarget import MOCAP_RETARGET
    from pipeline.motion.takes import load_motion, load_rig

    body = PosableBody.load(asset, level=level)
    poses = load_motion(motion, load_rig(asset / "rig" / "skeleton.usda"), MOCAP_RETARGET).poses
    stage, root, mesh, n = _usdskel_stage(body, poses, level, normals)
    frames = len(poses)
    started = time.perf_counter()
    if not UsdSkel.BakeSkinning(root, Gf.Interval(0, frames - 1)):
        raise RuntimeError("UsdSkel.BakeSkinning failed")
    baked = time.perf_counter()
    out = folder / f"usdskel_level{level}.usdc"
    stage.GetRootLayer().Export(str(out))
    done = time.perf_counter()
    if len(mesh.GetPointsAttr().GetTimeSamples()) != frames or (
            normals and len(mesh.GetNormalsAttr().GetTimeSamples()) != frames):
        raise RuntimeError("UsdSkel.BakeSkinning did not bake every frame")
    result = {"frames_per_second": frames / (done - started), "frames_per_second_in_memory": frames / (baked - started),
              "points": n, "bytes_per_frame": out.stat().st_size / frames}
    out.unlink()
    return result


def _peak_memory(asset: Path, motion: Path) -> float:
    """MiB: peak resident set of a serial ``posable bake`` of the take in a child process."""
    # VmHWM, the child's own peak: ru_maxrss carries the parent's across fork and exec (benchmarks/bench_memory.py).
    code = ("import sys; from pipeline.cli import main; rc = main(sys.argv[1:]); "
            "print(next(int(line.split()[1]) for line in open('/proc/self/status') if line.startswith('VmHWM:'))); "
            "sys.exit(rc)")
    shutil.rmtree(asset / "anim" / "memory", ignore_errors=True)
    proc = subprocess.run([sys.executable, "-c", code, "bake", str(asset), str(motion), "--take", "memory",
                           "--chunk", str(CHUNK)], cwd=REPO, capture_output=True, text=True, check=True)
    shutil.rmtree(asset / "anim" / "memory", ignore_errors=True)
    return int(proc.stdout.strip().splitlines()[-1]) / 1024.0


def run(work: Path) -> dict:
    from pipeline.executor import DaskExecutor
    from pipeline.stages import bake as bake_module

    work = Path(work)
    assets = quick_assets(work)
    motion = work / "quick" / "session" / "motion" / "reach_wave_twist.bvh"
    out: dict = {"chunk": CHUNK, "take": motion.name}
    with DaskExecutor(workers=2) as dask:
        dask.start()
        for level, asset in sorted(assets.items(), reverse=True):
            bake_module._BAKERS.clear()  # cold: the body's operators are built inside the timing
            cold, report = _timed_bake(asset, motion)
            frames = report.frames_baked
            serial = _chunk_bytes(report.folder)
            warm = min(_timed_bake(asset, motion)[0] for _ in range(REPEAT))
            cold2, report2 = _timed_bake(asset, motion, dask)
            same = _chunk_bytes(report2.folder) == serial
            warm2 = min(_timed_bake(asset, motion, dask)[0] for _ in range(REPEAT))
            skel = max((_usdskel(asset, motion, level, work) for _ in range(REPEAT)),
                       key=lambda r: r["frames_per_second"])
            skel_n = max((_usdskel(asset, motion, level, work, normals=True) for _ in range(REPEAT)),
                         key=lambda r: r["frames_per_second"])
            key = f"level{level}"
            out[f"frames_per_second_{key}_1worker"] = frames / cold
            out[f"frames_per_second_{key}_1worker_warm"] = frames / warm
            out[f"frames_per_second_{key}_2workers"] = frames / cold2
            out[f"frames_per_second_{key}_2workers_warm"] = frames / warm2
            out[f"bytes_per_frame_{key}"] = sum(len(b) for b in serial.values()) / frames
            out[f"usdskel_frames_per_second_{key}"] = skel["frames_per_second"]
            out[f"ratio_vs_usdskel_{key}"] = frames / cold2 / skel["frames_per_second"]
            out[f"ratio_vs_usdskel_{key}_1worker_warm"] = frames / warm / skel["frames_per_second"]
            out[f"ratio_vs_usdskel_{key}_2workers_warm"] = frames / warm2 / skel["frames_per_second"]
            # The same output as the bake's (points and normals, about the same bytes per frame).
            out[f"usdskel_normals_frames_per_second_{key}"] = skel_n["frames_per_second"]
            out[f"ratio_vs_usdskel_normals_{key}_1worker_warm"] = frames / warm / skel_n["frames_per_second"]
            out[f"ratio_vs_usdskel_normals_{key}_2workers_warm"] = frames / warm2 / skel_n["frames_per_second"]
            out[key] = {"frames": frames, "points": skel["points"], "seconds_1worker": cold,
                        "seconds_1worker_warm": warm, "seconds_2workers": cold2, "seconds_2workers_warm": warm2,
                        "dask_equals_serial": same, "usdskel": skel, "usdskel_normals": skel_n}
            shutil.rmtree(asset / "anim" / TAKE, ignore_errors=True)
    out["ratio_vs_usdskel"] = out["ratio_vs_usdskel_level5"]
    out["memory_peak_mib"] = _peak_memory(assets[5], motion)
    return out


if __name__ == "__main__":
    import tempfile

    where = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="posable-bench-"))
    print(json.dumps(run(where), indent=2, sort_keys=True, default=float))
