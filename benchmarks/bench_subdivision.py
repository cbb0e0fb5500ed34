"""Posed-cage throughput of pipeline.core.subdivision against OpenSubdiv's own CPU evaluation.

A 68-point, 66-quad closed cage (the surface of a 3 x 4 x 3 lattice box, eight valence-3 corners, jittered) is
evaluated at level 5 (67,586 limit points) with new control points each time, as a posed cage would be:
limit positions and unit normals, the work of ``Subdivision.limit`` once its operators are cached. OpenSubdiv
does the same in tests/osd/osd_limit.cpp (``time`` mode): ``Far::LimitStencilTableReal<double>`` built at the
same (face, u, v) of every level-5 vertex, ``UpdateValues`` + ``UpdateDerivs`` + normalised ``du x dv``; the
harness also times ``PrimvarRefiner`` (``Interpolate`` per level + ``Limit``).

    .venv/bin/python -m benchmarks.bench_subdivision    # prints the result as JSON

``run()`` returns ``evals_per_second`` and ``ratio_vs_opensubdiv`` (ours over OpenSubdiv's stencil table; > 1 is
faster), plus the details. OpenSubdiv needs g++ and ``apt-get install -y libosd-dev``; without them the ratio
is ``None`` and ``opensubdiv`` says why.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.core.subdivision import Subdivision

HARNESS = Path(__file__).resolve().parents[1] / "tests" / "osd" / "osd_limit.cpp"


def cage() -> tuple[np.ndarray, list[int], list[int]]:
    """(points (68, 3), face_vertex_counts, face_vertex_indices) of the benchmark cage, outward wound."""
    dims = (3, 4, 3)
    ids: dict[tuple[int, ...], int] = {}
    points: list[list[float]] = []
    faces: list[list[int]] = []
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        for side in (0, 1):
            for u in range(dims[a]):
                for w in range(dims[b]):
                    quad = []
                    for du, dw in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        ijk = [0, 0, 0]
                        ijk[a], ijk[b], ijk[c] = u + du, w + dw, side * dims[c]
                        key = tuple(ijk)
                        if key not in ids:
                            ids[key] = len(points)
                            points.append([2.0 * ijk[k] / dims[k] - 1.0 for k in range(3)])
                        quad.append(ids[key])
                    faces.append(quad if side else quad[::-1])
    rng = np.random.default_rng(0)
    p = np.array(points) + 0.05 * rng.standard_normal((len(points), 3))
    return p, [4] * len(faces), [i for f in faces for i in f]


def _opensubdiv_seconds(points: np.ndarray, counts: list[int], indices: list[int], sub: Subdivision, level: int,
                        repeats: int) -> tuple[float, float]:
    """(stencil-table seconds, PrimvarRefiner seconds) per evaluation in the C++ harness."""
    grids = sub.face_grids(level)
    n_faces, s, _ = grids.shape
    f, i, j = np.meshgrid(np.arange(n_faces), np.arange(s), np.arange(s), indexing="ij")
    _, first = np.unique(grids.reshape(-1), return_index=True)  # every level-L vertex once
    lines = [f"{len(points)} {len(counts)}"] + [" ".join(f"{x:.17g}" for x in p) for p in points]
    o = 0
    for c in counts:
        lines.append(" ".join(str(k) for k in [c, *indices[o:o + c]]))
        o += c
    lines.append(str(len(first)))
    lines += [f"{f.flat[k]} {i.flat[k] / (s - 1):.17g} {j.flat[k] / (s - 1):.17g}" for k in first]
    with tempfile.TemporaryDirectory() as tmp:
        exe = Path(tmp) / "osd_limit"
        subprocess.run(["g++", "-O2", "-std=c++14", "-o", str(exe), str(HARNESS), "-losdCPU"], check=True,
                       capture_output=True, text=True)
        out = subprocess.run([str(exe), str(level), "1", "time", str(repeats)], input="\n".join(lines) + "\n",
                             check=True, capture_output=True, text=True).stdout
    values = dict(line.split() for line in out.splitlines())
    return float(values["stencil_seconds"]), float(values["primvar_seconds"])


def run(level: int = 5, seconds: float = 2.0) -> dict:
    """Measure; ``seconds`` is the minimum timed duration of our loop."""
    points, counts, indices = cage()
    rng = np.random.default_rng(1)
    poses = [points + 0.02 * rng.standard_normal(points.shape) for _ in range(8)]

    t0 = time.perf_counter()
    sub = Subdivision(counts, indices, len(points))
    positions, _, _ = sub.limit(poses[0], level)  # builds and caches the operators
    build = time.perf_counter() - t0

    n = 0
    t0 = time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds or n < 10:
        sub.limit(poses[n % len(poses)], level)
        n += 1
    ours = n / elapsed

    result: dict = {
        "evals_per_second": ours,
        "ratio_vs_opensubdiv": None,
        "level": level,
        "n_points": len(points),
        "n_faces": len(counts),
        "n_limit_points": len(positions),
        "build_seconds": build,
        "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS", "unset"),
    }
    if shutil.which("g++") is None or not Path("/usr/include/opensubdiv/far/stencilTable.h").exists():
        result["opensubdiv"] = "unavailable: needs g++ and apt-get install -y libosd-dev"
        return result
    repeats = max(10, int(seconds * ours))  # about as long as our loop, assuming similar speed
    stencil, primvar = _opensubdiv_seconds(points, counts, indices, sub, level, repeats)
    result.update({
        "ratio_vs_opensubdiv": ours * stencil,
        "opensubdiv_stencil_evals_per_second": 1.0 / stencil,
        "opensubdiv_primvar_evals_per_second": 1.0 / primvar,
        "opensubdiv": "Far::LimitStencilTableReal<double>, g++ -O2, one thread",
    })
    return result


if __name__ == "__main__":
    result = run()
    print(json.dumps(result, indent=2))
    if result["ratio_vs_opensubdiv"] is not None:
        print(f"ratio vs OpenSubdiv stencils: {result['ratio_vs_opensubdiv']:.2f}")
