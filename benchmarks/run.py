"""``make bench``: every benchmark, in one process, written to ``benchmarks/results.json``.

Each benchmark runs its own baseline in the same process (serial vs processes, OpenSubdiv, the
paper's solver, ...) and reports the ratio, so the numbers mean something on a noisy machine.
Keys listed in docs/design.md, "Benchmarks and their stable keys", are stable.
"""

from __future__ import annotations

import datetime
import importlib
import inspect
import json
import os
import platform
import re
import sys
import tempfile
import time
import traceback
from pathlib import Path

from pipeline import __version__

RESULTS = Path(__file__).resolve().parent / "results.json"
BENCHMARKS = ("bench_scans", "bench_subdivision", "bench_solve", "bench_displace", "bench_posespace_weights",
              "bench_posespace", "bench_compose", "bench_bake", "bench_memory")
"""In order: ``bench_scans`` makes the paper session in the work folder that later benchmarks build on.
``bench_memory`` measures the paper session bench_scans made (the goal: a paper-session build and a level-5 bake
each under 4 GiB, docs/reliability.md), or the quick one with ``POSABLE_BENCH_MEMORY_PRESET=quick``."""


def machine() -> dict:
    return {"python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine()}


def nested(flat: dict) -> dict:
    """``{"solve.lm.seconds": 1}`` -> ``{"solve": {"lm": {"seconds": 1}}}`` (dotted keys become the stable paths)."""
    out: dict = {}
    for key, value in flat.items():
        parts = key.split(".")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = nested(value) if isinstance(value, dict) else value
    return out


def merge(results: dict, value: dict) -> None:
    """Merge a benchmark's figures into ``results``; a section named again inside itself is unwrapped."""
    for section, figures in nested(value).items():
        if isinstance(figures, dict) and set(figures) == {section}:
            figures = figures[section]
        results[section] = figures


def main(names: list[str]) -> int:
    work = Path(tempfile.mkdtemp(prefix="posable-bench-"))
    results = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    results.update({"date": datetime.date.today().isoformat(), "posable": __version__, "machine": machine()})
    for name in names:
        try:
            module = importlib.import_module(f"benchmarks.{name}")
        except ModuleNotFoundError:
            print(f"{name}: not available yet")
            continue
        started = time.perf_counter()
        try:
            if name == "bench_solve":  # on the paper session bench_scans made; L-BFGS-B cut off at 10 min
                value = module.run(work / "paper", fd_seconds=120.0, lbfgsb_seconds=600.0)
            elif name == "bench_memory":  # builds a whole session: the paper one unless asked
                value = module.run(work=work, preset=os.environ.get("POSABLE_BENCH_MEMORY_PRESET", "paper"))
            elif "work" in inspect.signature(module.run).parameters:  # builds on the work folder's sessions
                value = module.run(work=work)
            else:
                value = module.run()
        except Exception:  # one broken benchmark must not hide the others' figures
            traceback.print_exc()
            continue
        print(f"{name}: {time.perf_counter() - started:.0f} s")
        section = name.removeprefix("bench_")
        merge(results, value if name == "bench_scans" else {section: value})
        RESULTS.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    print(ratio_table(results))
    print(f"written: {RESULTS}")
    return 0


RATIO_KEY = re.compile(r"(^|_)(ratio|speedup)(_|$)")
"""A key that holds a ratio against a baseline (``ratio_vs_usdskel``, ``speedup_2workers``; not ``iterations``)."""


def ratios(results: dict, prefix: str = "") -> list[tuple[str, float]]:
    """Every ratio against a baseline in ``results`` (keys naming ``ratio`` or ``speedup``), as dotted paths."""
    out = []
    for key, value in sorted(results.items()):
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            out += ratios(value, path + ".")
        elif isinstance(value, (int, float)) and not isinstance(value, bool) and RATIO_KEY.search(key):
            out.append((path, float(value)))
    return out


def ratio_table(results: dict) -> str:
    """The table ``make bench`` ends with: each ratio against its baseline (>1: ours faster or larger)."""
    rows = ratios({k: v for k, v in results.items() if k not in ("machine", "date", "posable")})
    width = max((len(path) for path, _ in rows), default=10)
    lines = [f"{'ratio against the baseline':<{width}}  value", f"{'-' * width}  -----"]
    lines += [f"{path:<{width}}  {value:.3g}" for path, value in rows]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:] or list(BENCHMARKS)))
