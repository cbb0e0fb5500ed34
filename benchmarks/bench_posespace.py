"""Posable-body throughput at level 5 on one core, against UsdSkel's C++ skinning of as many points.

``PosableBody.evaluate`` (one pose per call) and ``PosableBody.evaluate_many`` (batches) of the quick asset's
k-NN body at level 5 (all of eq. 1-2: skinning the cage, the pose weights, the limit surface and its normals,
the weighted displacement maps, the result in vertex order), in float64 and float32, with the default compiled
engine (``engine="numba"``, :mod:`pipeline.core.surfacekernels`) and, as the baseline in the same process, the
numpy reference engine (``engine="numpy"``); and ``UsdSkel.BakeSkinning`` of a linear-blend-skinned mesh with
the same number of points (the level-5 samples in the bind pose, each skinned to the four joints that move its
cage neighbourhood most), baking the same poses as time samples in memory. Everything runs in a child process
limited to one CPU (``sched_setaffinity``, ``OPENBLAS_NUM_THREADS=1``, ``Work.SetConcurrencyLimit(1)``) and is
timed in that process's CPU time, the best of repeated calls (the development machine is shared: wall time
measures the neighbours too).

The compiled kernels are compiled on their first call (or loaded from numba's on-disk cache): each body is
warmed up with one ``evaluate`` and one ``evaluate_many`` before anything is timed, so the figures exclude
compilation (``compile_excluded``); ``first_call_seconds`` is what that warm-up took.

    .venv/bin/python -m benchmarks.bench_posespace [WORK]    # prints the result as JSON

``run(work)`` takes the first built asset under ``work`` (``*/asset/examples.usda``), or synthesises the quick
session into ``work/quick`` and builds it. Returns ``poses_per_second`` (float64, batched), ``ratio_vs_usdskel``
(that over UsdSkel's poses per second), ``poses_per_second_single``, the float32 figures,
``usdskel_lbs_poses_per_second`` (also as ``usdskel_poses_per_second``), the numpy engine's figures
(``numpy_engine``), the speed-ups over it and the largest differences to it and (float32) to float64, in metres,
over the 64 poses, and details.
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

LEVEL = 5
POSES = 64
BATCH = 16


def find_asset(work: Path) -> Path:
    """A built asset under ``work``, or the quick session built into ``work/quick/asset``."""
    for examples in sorted(Path(work).glob("*/asset/examples.usda")):
        return examples.parent
    from pipeline.builder import build
    from pipeline.synth.session import synthesize

    session, asset = Path(work) / "quick" / "session", Path(work) / "quick" / "asset"
    if not (session / "session.toml").is_file():
        synthesize(session, "quick", seed=0)
    for _ in build(session, asset):
        pass
    return asset


def _poses(body, count: int):
    """``count`` poses between pairs of examples (arm, shoulder and torso motions), as a take would sweep."""
    from pipeline.body.poses import interpolate_poses, stack_poses

    rng = np.random.default_rng(0)
    scans = [s for s in body.examples if s not in body.dropped]
    out = []
    while len(out) < count:
        a, b = rng.choice(len(scans), 2, replace=False)
        pa, pb = body.example_pose(scans[a], rebase=True), body.example_pose(scans[b], rebase=True)
        out.append(interpolate_poses(pa, pb, rng.uniform(0.1, 0.9)))
    return stack_poses(out)


def _rates(calls: list[tuple], seconds: float, rounds: int = 4) -> list[float]:
    """Items per second of each ``(fn, items)`` (``fn`` handles ``items`` per call), in CPU time of this process
    (``time.process_time``: on a shared machine the time the process was not running does not count), the best
    call over ``rounds`` rounds that take turns."""
    best = [np.inf] * len(calls)
    for fn, _ in calls:
        fn()
    for _ in range(rounds):
        for k, (fn, _) in enumerate(calls):
            started = time.perf_counter()
            while time.perf_counter() - started < seconds / rounds:
                t0 = time.process_time()
                fn()
                best[k] = min(best[k], time.process_time() - t0)
    return [items / b for (_, items), b in zip(calls, best, strict=True)]


def _usdskel_stage(body, poses, level: int, normals: bool = False):
    """An in-memory stage: the body's skeleton, one SkelAnimation with a time sample per pose, and an LBS mesh
    of the level-``level`` bind-pose samples (4 influences each); with ``normals``, also its bind-pose vertex
    normals, which ``UsdSkel.BakeSkinning`` then skins and bakes with the points (what the posable bake writes)."""
    from pxr import Gf, Usd, UsdGeom, UsdSkel, Vt

    from pipeline.core.cage import influence_matrix

    names = list(body.joint_names)
    parents = body.data.parents
    paths = []
    for j, n in enumerate(names):
        paths.append(n if parents[j] < 0 else f"{paths[parents[j]]}/{n}")
    frames = body.frames(poses)  # (F, J, 4, 4)
    stage = Usd.Stage.CreateInMemory()
    root = UsdSkel.Root.Define(stage, "/Body")
    skel = UsdSkel.Skeleton.Define(stage, "/Body/Skel")
    skel.CreateJointsAttr(Vt.TokenArray(paths))

    def matrices(m):
        return Vt.Matrix4dArray([Gf.Matrix4d(*np.asarray(x, dtype=np.float64).T.ravel().tolist()) for x in m])

    def local(f):
        return np.array([f[j] if parents[j] < 0 else np.linalg.solve(f[parents[j]], f[j]) for j in range(len(f))])

    skel.CreateBindTransformsAttr(matrices(body.bind))
    skel.CreateRestTransformsAttr(matrices(local(body.bind)))
    anim = UsdSkel.Animation.Define(stage, "/Body/Skel/Anim")
    anim.CreateJointsAttr(Vt.TokenArray(paths))
    anim.CreateScalesAttr().Set(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * len(names)))
    rot, trans = anim.CreateRotationsAttr(), anim.CreateTranslationsAttr()
    for t, f in enumerate(frames):
        loc = local(f)
        rot.Set(Vt.QuatfArray([Gf.Quatf(Gf.Matrix4d(*m.T.ravel().tolist()).ExtractRotationQuat()) for m in loc]), t)
        trans.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(loc[:, :3, 3], dtype=np.float32)), t)
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    points, _, quads = body.subdivision.limit(body.cage_points, level)
    # Each sample's joints: the cage's influences carried through the limit stencil, the 4 largest, normalised.
    w = (body.subdivision.limit_matrix(level) @ influence_matrix(body.data.joint_indices, body.data.joint_weights,
                                                                 len(names))).toarray()
    top = np.argsort(-w, axis=1)[:, :4]
    tw = np.take_along_axis(w, top, axis=1)
    tw = np.maximum(tw, 0.0)
    tw /= tw.sum(axis=1, keepdims=True)
    mesh = UsdGeom.Mesh.Define(stage, "/Body/Surface")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points, dtype=np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(quads), 4, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(quads.ravel(), dtype=np.int32)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    if normals:
        from pipeline.core.meshnormals import vertex_normals

        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(vertex_normals(points, quads).astype(np.float32)))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    binding.CreateJointIndicesPrimvar(False, 4).Set(Vt.IntArray.FromNumpy(top.astype(np.int32).ravel()))
    binding.CreateJointWeightsPrimvar(False, 4).Set(Vt.FloatArray.FromNumpy(tw.astype(np.float32).ravel()))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    binding.CreateSkinningMethodAttr().Set(UsdSkel.Tokens.classicLinear)
    return stage, root, mesh, len(points)


def measure(asset: Path, seconds: float = 2.0) -> dict:
    """The figures, measured in this process (meant to run on one CPU: see :func:`run`)."""
    from pxr import Gf, UsdSkel, Work

    from pipeline.body.data import read_body_data
    from pipeline.body.model import PosableBody
    from pipeline.body.poses import stack_poses

    Work.SetConcurrencyLimit(1)
    out: dict = {"level": LEVEL, "poses": POSES, "batch": BATCH, "engine": "numba", "compile_excluded": True,
                 "numpy_engine": {}}
    data = read_body_data(asset)
    for dtype in (np.float64, np.float32):
        name = np.dtype(dtype).name
        for engine in ("numba", "numpy"):
            t0 = time.perf_counter()
            body = PosableBody.from_data(data, level=LEVEL, dtype=dtype, engine=engine)
            poses = _poses(body, POSES)
            body.faces(LEVEL)  # builds and caches the level's operators (the asset's data is read once)
            build = time.perf_counter() - t0
            batches = [stack_poses([poses.scan(j) for j in range(b, b + BATCH)]) for b in range(0, POSES, BATCH)]
            t0 = time.perf_counter()
            body.evaluate(poses.scan(0))  # the warm-up: compiles the kernels (or loads them from the cache)
            body.evaluate_many(batches[0])
            first = time.perf_counter() - t0
            counter = itertools.count()
            single, batched = _rates([
                (lambda body=body, poses=poses, c=counter: body.evaluate(poses.scan(next(c) % POSES)), 1),
                (lambda body=body, batches=batches, c=counter: body.evaluate_many(batches[next(c) % len(batches)]),
                 BATCH)], (2.0 if engine == "numba" else 1.0) * seconds)
            figures = {"poses_per_second_single": single, "poses_per_second_batched": batched,
                       "build_seconds": build, "first_call_seconds": first}
            if engine == "numba":
                out[name] = figures
                out["n_points"] = body.sample_count(LEVEL)
                out["n_cage_points"] = len(body.cage_points)
                out["method"], out["k"] = body.method, body.k
                fast = body
            else:
                out["numpy_engine"][name] = figures
                worst = max(float(np.abs(fast.evaluate_many(b).astype(np.float64) - body.evaluate_many(b)).max())
                            for b in batches)
                out[name]["max_difference_to_numpy_m"] = worst
                if name == "float64":
                    exact = [fast.evaluate_many(b) for b in batches]
                else:
                    out[name]["max_difference_to_float64_m"] = max(
                        float(np.abs(fast.evaluate_many(b).astype(np.float64) - x).max())
                        for b, x in zip(batches, exact, strict=True))
        body = fast
    rates = []
    for _ in range(5):
        _stage, root, mesh, n = _usdskel_stage(body, poses, LEVEL)  # the stage must stay alive
        t0 = time.process_time()
        ok = UsdSkel.BakeSkinning(root, Gf.Interval(0, POSES - 1))
        rates.append(POSES / (time.process_time() - t0))
        if not ok or len(mesh.GetPointsAttr().GetTimeSamples()) != POSES:
            raise RuntimeError("UsdSkel.BakeSkinning did not bake every pose")
    out["usdskel_poses_per_second"] = out["usdskel_lbs_poses_per_second"] = max(rates)
    out["usdskel_points"] = n
    f64, f32 = out["float64"], out["float32"]
    out["poses_per_second"] = f64["poses_per_second_batched"]
    out["poses_per_second_single"] = f64["poses_per_second_single"]
    out["poses_per_second_float32"] = f32["poses_per_second_batched"]
    out["poses_per_second_float32_single"] = f32["poses_per_second_single"]
    usd = out["usdskel_poses_per_second"]
    out["ratio_vs_usdskel"] = out["poses_per_second"] / usd
    out["ratio_single_vs_usdskel"] = out["poses_per_second_single"] / usd
    out["ratio_float32_vs_usdskel"] = out["poses_per_second_float32"] / usd
    out["ratio_float32_single_vs_usdskel"] = out["poses_per_second_float32_single"] / usd
    for name in ("float64", "float32"):
        ref = out["numpy_engine"][name]
        for kind in ("single", "batched"):
            out[name][f"speedup_{kind}_vs_numpy"] = (out[name][f"poses_per_second_{kind}"]
                                                    / ref[f"poses_per_second_{kind}"])
    return out


def run(work: Path | None = None, seconds: float = 2.0) -> dict:
    """Measure in a child process pinned to one CPU; ``work``: where to find (or build) the asset."""
    import tempfile

    work = Path(work) if work is not None else Path(tempfile.mkdtemp(prefix="posable-bench-"))
    asset = find_asset(work)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               PXR_WORK_THREAD_LIMIT="1")
    cpu = min(os.sched_getaffinity(0))
    code = (f"import json, os, sys; os.sched_setaffinity(0, {{{cpu}}}); "
            "from benchmarks.bench_posespace import measure; "
            "print(json.dumps(measure(sys.argv[1], float(sys.argv[2]))))")
    proc = subprocess.run([sys.executable, "-c", code, str(asset), str(seconds)], env=env, check=True,
                          capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["asset"] = str(asset)
    result["cpu"] = cpu
    return result


if __name__ == "__main__":
    print(json.dumps(run(Path(sys.argv[1]) if len(sys.argv) > 1 else None), indent=2, sort_keys=True))
