"""Peak memory: a whole build of a session and a level-5 bake of its take, each in a child process of its own.

The stable keys: ``memory.build_peak_mib`` and ``memory.bake_peak_mib`` (docs/design.md, "Benchmarks and their
stable keys").

- ``build``: every stage of ``posable build`` (serial, as by default) of the session into a new asset
  (``WORK/memory/<preset>-asset``), in one child process: its peak resident set size (``VmHWM``, MiB; not
  ``ru_maxrss``, which a child inherits from its parent across fork and exec) over the whole build
  (``peak_mib``), the running peak after each stage (``peak_after_mib``: where it is reached) and the seconds;
- ``bake``: ``posable bake`` of the session's 120-frame take through that asset (level 5, the atlas level it was
  composed at; chunks of 25 frames, serial): peak resident set size and seconds;
- the baseline, in the same run: ``floor_mib``, a child that only imports what those two import (Python, numpy,
  scipy, USD, OpenImageIO, numba and posable's stages), so ``over_floor_mib`` is what the data costs.

``goal_mib`` is 4096 (4 GiB each); ``ratio_vs_goal`` is the larger of the two peaks over it (below 1: met).
Worker processes (``--workers N``, Dask) each hold their own items' data; these figures are the one-process ones.

The session: ``preset="quick"`` (31 scans at 6 x 2.5 mm, ``WORK/quick/session``, which bench_bake and
bench_posespace share) in the default run; the paper session (97 scans at 5 x 2 mm, ``WORK/paper``, which
bench_scans makes) when asked: ``run(work, preset="paper")``, ``POSABLE_BENCH_MEMORY_PRESET=paper make bench``, or

    .venv/bin/python -m benchmarks.bench_memory [WORK] [--preset quick|paper]    # prints the result as JSON

Either session is synthesised where missing.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GOAL_MIB = 4096.0
TAKE = "reach_wave_twist"
REPO = Path(__file__).resolve().parents[1]

_PEAK = '''
def peak_mib():  # VmHWM: this process's own peak; ru_maxrss would carry the parent's across fork + exec
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
'''
_BUILD = _PEAK + """
import json, sys, time
from pathlib import Path
from pipeline.builder import STAGE_MODULES, build
session, asset = Path(sys.argv[1]), Path(sys.argv[2])
peaks, started = {}, time.perf_counter()
for stage in STAGE_MODULES:  # as one `posable build`: one process, the stages in order
    build(session, asset, stages=(stage,))
    peaks[stage] = peak_mib()
print(json.dumps({"peak_after_mib": peaks, "seconds": time.perf_counter() - started}))
"""
_BAKE = _PEAK + """
import json, sys, time
from pipeline.cli import main
started = time.perf_counter()
code = main(sys.argv[1:])
seconds = time.perf_counter() - started
print(json.dumps({"code": code, "seconds": seconds,
                  "peak_mib": peak_mib()}))
sys.exit(code)
"""
_FLOOR = _PEAK + """
import json
import numpy, scipy.optimize, scipy.sparse, OpenImageIO, numba
from pxr import Usd, UsdGeom, UsdSkel
import pipeline.stages.bake, pipeline.body.model, pipeline.builder, pipeline.cli
from pipeline.stages import ingest, markers, solve, template, displace, compose
print(json.dumps({"peak_mib": peak_mib()}))
"""


def session_folder(work: Path, preset: str) -> Path:
    """The session the other benchmarks use for ``preset`` (synthesised here where missing)."""
    from pipeline.executor import ProcessExecutor
    from pipeline.synth.session import synthesize

    if preset not in ("quick", "paper"):
        raise ValueError(f"preset: 'quick' or 'paper', got {preset!r}")
    session = work / "quick" / "session" if preset == "quick" else work / "paper"
    if not (session / "session.toml").is_file():
        synthesize(session, preset, seed=0, executor=ProcessExecutor(2))
    return session


def _child(code: str, *args: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", code, *args], cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"child failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run(work: Path | None = None, preset: str = "quick") -> dict:
    work = Path(work) if work is not None else Path(tempfile.mkdtemp(prefix="posable-bench-"))
    session = session_folder(work, preset)
    asset = work / "memory" / f"{preset}-asset"  # not WORK/*/asset: bench_posespace and bench_compose glob those
    shutil.rmtree(asset, ignore_errors=True)
    floor = _child(_FLOOR)["peak_mib"]
    started = time.perf_counter()
    built = _child(_BUILD, str(session), str(asset))
    built["peak_mib"] = max(built["peak_after_mib"].values())
    baked = _child(_BAKE, "bake", str(asset), str(session / "motion" / f"{TAKE}.bvh"), "--take", "memory")
    from pipeline.asset import AssetLayout
    from pipeline.formats.bvh import read_bvh
    from pipeline.stages.bake import asset_settings

    settings = asset_settings(AssetLayout(asset.resolve()))
    frames = read_bvh(session / "motion" / f"{TAKE}.bvh").frame_count
    scans = sum(1 for _ in (session / "scans").glob("*.ply"))
    out = {
        "preset": preset, "scans": scans, "goal_mib": GOAL_MIB, "floor_mib": floor,
        "build": built | {"over_floor_mib": built["peak_mib"] - floor},
        "bake": {"peak_mib": baked["peak_mib"], "seconds": baked["seconds"], "level": settings["level"],
                 "points": settings["points"], "frames": frames, "over_floor_mib": baked["peak_mib"] - floor},
        "seconds": time.perf_counter() - started,
    }
    out["build_peak_mib"], out["bake_peak_mib"] = built["peak_mib"], baked["peak_mib"]  # the stable keys
    out["ratio_vs_goal"] = max(built["peak_mib"], baked["peak_mib"]) / GOAL_MIB
    out["ratio_vs_floor"] = max(built["peak_mib"], baked["peak_mib"]) / floor
    print(f"memory ({preset}, {scans} scans): build peak {built['peak_mib']:.0f} MiB, level-{settings['level']} bake "
          f"peak {baked['peak_mib']:.0f} MiB: {out['ratio_vs_goal']:.2f}x the {GOAL_MIB / 1024:.0f} GiB goal; "
          f"{out['ratio_vs_floor']:.1f}x the {floor:.0f} MiB of the imports alone", file=sys.stderr)
    shutil.rmtree(asset, ignore_errors=True)
    return out


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("work", nargs="?", help="work folder (default: a new temporary one)")
    parser.add_argument("--preset", choices=("quick", "paper"), default=os.environ.get("POSABLE_BENCH_MEMORY_PRESET",
                                                                                         "quick"))
    ns = parser.parse_args()
    print(json.dumps(run(Path(ns.work) if ns.work else None, ns.preset), indent=2, sort_keys=True))
