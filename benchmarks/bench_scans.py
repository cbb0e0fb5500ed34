"""The virtual session and the per-scan stages: `posable synth --preset paper`, ingest + markers.

    .venv/bin/python -m benchmarks.bench_scans [WORKDIR]

``synth``: seconds for the whole paper preset with two worker processes, files and sizes, and
a baseline in the same run: the same first scans serially, so the ratio says what the second
process buys. ``scans``: ingest + markers per scan on a subset of the paper session, serial
against two processes (same inputs, same outputs).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

SUBSET = ("arm_01", "arm_20", "arm_36", "shoulder_01", "shoulder_17", "shoulder_33", "torso_01", "torso_14",
          "torso_27", "arm_10", "shoulder_10")


def _folder_size(path: Path) -> tuple[int, int]:
    files = [p for p in path.rglob("*") if p.is_file()]
    return len(files), sum(p.stat().st_size for p in files)


def bench_synth(work: Path) -> dict:
    from pipeline.executor import ProcessExecutor, SerialExecutor
    from pipeline.synth.session import synthesize

    started = time.perf_counter()
    summary = synthesize(work / "paper", "paper", seed=0, executor=ProcessExecutor(2))
    parallel = time.perf_counter() - started
    files, size = _folder_size(work / "paper")
    started = time.perf_counter()
    synthesize(work / "paper_serial", "paper", seed=0, executor=SerialExecutor(), only=SUBSET)
    serial_subset = time.perf_counter() - started
    started = time.perf_counter()
    synthesize(work / "paper_parallel", "paper", seed=0, executor=ProcessExecutor(2), only=SUBSET)
    parallel_subset = time.perf_counter() - started
    points = sorted(summary["points_per_scan"].values())
    return {
        "paper_seconds_2workers": parallel,
        "scans": summary["scans"],
        "files": files,
        "megabytes": size / 1e6,
        "points_per_scan": {"min": points[0], "median": points[len(points) // 2], "max": points[-1]},
        "subset_scans": len(SUBSET) + 1,
        "subset_seconds_serial": serial_subset,
        "subset_seconds_2workers": parallel_subset,
        "speedup_2workers": serial_subset / parallel_subset,
    }


def bench_scans(work: Path) -> dict:
    from pipeline.builder import build

    session = work / "paper_serial"
    out = {}
    for label, workers in (("serial", 1), ("2workers", 2)):
        asset = work / f"asset_{label}"
        started = time.perf_counter()
        reports = build(session, asset, workers=workers, stages=("ingest", "markers"))
        out[f"seconds_{label}"] = time.perf_counter() - started
        out[f"per_stage_{label}"] = {r.stage: r.seconds for r in reports}
    n = len(SUBSET) + 1
    out["scans"] = n
    out["seconds_per_scan_serial"] = out["seconds_serial"] / n
    out["seconds_per_scan_2workers"] = out["seconds_2workers"] / n
    out["speedup_2workers"] = out["seconds_serial"] / out["seconds_2workers"]
    return out


def run(work: Path | None = None) -> dict:
    if work is None:
        work = Path(tempfile.mkdtemp(prefix="posable-bench-"))
    return {"synth": bench_synth(work), "scans": bench_scans(work)}


if __name__ == "__main__":
    print(json.dumps(run(Path(sys.argv[1]) if len(sys.argv) > 1 else None), indent=2))
