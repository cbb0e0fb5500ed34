"""posable bake: chunked USD caches, value clips and the shot (pipeline.stages.bake, pipeline.usd.clips), Dask.

The fixture is a small real asset: a quick virtual session with three example scans, built through compose with
the displacement atlas at level 3 (6,352 surface points), and the session's BVH take (120 frames at 30 fps)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.stages.bake import BakeOptions, bake, make_plan, take_lock

REPO = Path(__file__).resolve().parents[1]
SCANS = ("arm_05", "shoulder_03", "torso_04")
TAKE = "reach_wave_twist"
ATLAS_LEVEL = 3


@pytest.fixture(scope="module")
def asset(small_session: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from pipeline.builder import build
    from pipeline.stages.template import TemplateConfig

    root = tmp_path_factory.mktemp("bake")
    shutil.copytree(small_session, root / "session")  # the tests expect the session beside the asset
    build(root / "session", root / "asset", stages=("ingest", "markers", "solve", "template", "displace", "compose"),
          configs={"template": TemplateConfig(atlas_level=ATLAS_LEVEL)})
    return root / "asset"


@pytest.fixture(scope="module")
def session(asset: Path) -> Path:
    return asset.parent / "session"


@pytest.fixture(scope="module")
def bvh(session: Path) -> Path:
    return session / "motion" / f"{TAKE}.bvh"


@pytest.fixture(scope="module")
def body(asset: Path):
    from pipeline.body.model import PosableBody

    return PosableBody.load(asset, method="knn", k=8)


@pytest.fixture(scope="module")
def poses(asset: Path, bvh: Path):
    from pipeline.motion.retarget import MOCAP_RETARGET
    from pipeline.motion.takes import load_motion, load_rig

    return load_motion(bvh, load_rig(asset / "rig" / "skeleton.usda"), MOCAP_RETARGET).poses


@pytest.fixture(scope="module")
def dask_executor():
    from pipeline.executor import DaskExecutor

    with DaskExecutor(workers=2) as executor:
        executor.start()
        yield executor


def _frame_pose(poses, frame: int):
    from pipeline.core.kinematics import Poses

    i = frame - 1
    return Poses(poses.base_translation[i:i + 1], poses.rotations[i:i + 1], poses.angles[i:i + 1])


def _bake(asset: Path, motion: Path, take: str, *args: str) -> int:
    return main(["bake", str(asset), str(motion), "--take", take, *args])


def _files(folder: Path) -> dict[str, bytes]:
    """Every visible file of a take's folder and its bytes (hidden ones are locks)."""
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file() and not p.name.startswith(".")}


def _stray(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if ".tmp-" in p.name)


def _open(path: Path):
    from pipeline.usd.schemas import register_schemas

    register_schemas()
    from pxr import Usd

    return Usd.Stage.Open(str(path))


def _points(stage, t: float) -> np.ndarray:
    return np.asarray(stage.GetPrimAtPath("/Body/Rig/surface").GetAttribute("points").Get(t))


# --------------------------------------------------------------------------------------------
# pure helpers


def test_frame_ranges_and_cover() -> None:
    from pipeline.errors import InputError
    from pipeline.stages.bake import chunk_ranges, cover, format_ranges, parse_frames

    assert parse_frames("1001-1100") == (1001, 1100) and parse_frames("7") == (7, 7)
    for bad in ("10-2", "a-b", "1-", ""):
        with pytest.raises(InputError, match="--frames"):
            parse_frames(bad)
    assert chunk_ranges(1, 40, 7) == [(1, 7), (8, 14), (15, 21), (22, 28), (29, 35), (36, 40)]
    assert chunk_ranges(5, 12, 7, origin=1) == [(5, 7), (8, 12)]
    p = Path("x")
    chosen, missing = cover([(1, 7, p), (8, 14, p), (1, 3, p), (22, 30, p)], 1, 40)
    assert [(a, b) for a, b, _ in chosen] == [(1, 7), (8, 14), (22, 30)]
    assert missing == [(15, 21), (31, 40)] and format_ranges(missing) == "15-21, 31-40"


def test_chunk_layer_stores_vt_frames_written_in_place_as_it_stores_numpy_arrays(tmp_path) -> None:
    from pipeline.usd.clips import Vec3fFrames, chunk_layer

    rng = np.random.default_rng(7)
    points, normals = rng.normal(size=(2, 3, 5, 3)).astype(np.float32)
    rotations = rng.normal(size=(3, 2, 4)).astype(np.float32)
    translations = rng.normal(size=(3, 2, 3)).astype(np.float32)
    frames = Vec3fFrames(3, 5), Vec3fFrames(3, 5)
    for vt, values in zip(frames, (points, normals), strict=True):
        for view, frame in zip(vt.views, values, strict=True):
            view[:] = frame  # written in place: the Vt array holds it, no copy
        assert all(np.array_equal(np.asarray(a), f) for a, f in zip(vt.arrays, values, strict=True))
    extents = np.stack([points.min(axis=1), points.max(axis=1)], axis=1)
    args = (("/Body/Rig/Skeleton/a", "/Body/Rig/Skeleton/a/b"), rotations, translations, 30.0, {"take": "t"})
    chunk_layer(range(4, 7), points, normals, *args).Export(str(tmp_path / "numpy.usdc"))
    chunk_layer(range(4, 7), *frames, *args, extents=extents).Export(str(tmp_path / "vt.usdc"))
    assert (tmp_path / "numpy.usdc").read_bytes() == (tmp_path / "vt.usdc").read_bytes()


# --------------------------------------------------------------------------------------------
# what the stitched clips play


def test_stitched_clips_play_the_body_exactly_at_every_frame_and_subframe(asset, bvh, body, poses) -> None:
    from pxr import Usd, UsdSkel

    from pipeline.usd.validation import validate_asset

    assert _bake(asset, bvh, "c7", "--frames", "1-40", "--chunk", "7") == 0
    assert _bake(asset, bvh, "c7", "--stitch", "--frames", "1-40") == 0
    assert _bake(asset, bvh, "one", "--frames", "1-40") == 0
    assert _bake(asset, bvh, "one", "--stitch", "--frames", "1-40") == 0
    folder = asset / "anim" / "c7"
    chunks = sorted(p.name for p in folder.glob("c7.*-*.usdc"))
    assert chunks == sorted(f"c7.{a}-{b}.usdc" for a, b in ((1, 7), (8, 14), (15, 21), (22, 28), (29, 35),
                                                              (36, 40)))
    chunked, single = _open(folder / "shot.usda"), _open(asset / "anim" / "one" / "shot.usda")
    for stage in (chunked, single):
        assert (stage.GetTimeCodesPerSecond(), stage.GetFramesPerSecond()) == (30.0, 30.0)
        assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1.0, 40.0)
    faces = body.faces()
    from pipeline.core.meshnormals import vertex_normals

    for frame in range(1, 41):
        want = body.evaluate_many(_frame_pose(poses, frame))[0]
        got = _points(chunked, frame)
        np.testing.assert_array_equal(got, want.astype(np.float32), err_msg=f"frame {frame}")
        np.testing.assert_array_equal(_points(single, frame), got)
        normals = np.asarray(chunked.GetPrimAtPath("/Body/Rig/surface").GetAttribute("normals").Get(frame))
        np.testing.assert_allclose(normals, vertex_normals(want, faces), atol=1e-6)
    for t in (3.5, 7.5, 7.25, 14.5, 21.75, 35.5, 39.9):  # across chunk boundaries (7|8, 14|15, ...) and inside
        a, b = _points(chunked, t), _points(single, t)
        np.testing.assert_array_equal(a, b, err_msg=f"time {t}")
        lo, hi = _points(single, np.floor(t)), _points(single, np.floor(t) + 1)
        assert np.all(np.minimum(lo, hi) - 1e-6 <= a) and np.all(a <= np.maximum(lo, hi) + 1e-6)  # in between

    # The skeleton plays too: UsdSkel skins the proxy cage with the take's animation, as the body poses it.
    skel = chunked.GetPrimAtPath("/Body/Rig/Skeleton")
    assert [str(p) for p in UsdSkel.BindingAPI(skel).GetAnimationSourceRel().GetTargets()] == ["/Body/Rig/ShotAnim"]
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(chunked.GetPrimAtPath("/Body/Rig")), Usd.PrimDefaultPredicate)
    query, cage = cache.GetSkelQuery(UsdSkel.Skeleton(skel)), chunked.GetPrimAtPath("/Body/Rig/cage")
    for frame in (1, 8, 25, 40):
        points = cage.GetAttribute("points").Get(frame)
        assert cache.GetSkinningQuery(cage).ComputeSkinnedPoints(query.ComputeSkinningTransforms(frame), points,
                                                                 frame)
        np.testing.assert_allclose(np.asarray(points), body.posed_cage(_frame_pose(poses, frame)), atol=1e-5)
    del chunked, single, cache, query, skel, cage
    errors = [f for f in validate_asset(folder / "shot.usda") if f.severity == "error"]
    assert errors == []


# --------------------------------------------------------------------------------------------
# farm tasks, stitching, skipping


def test_frames_alone_bakes_one_chunk_and_nothing_else(asset, bvh) -> None:
    assert _bake(asset, bvh, "farm", "--frames", "11-20", "--chunk", "4") == 0  # --chunk cuts the task's range
    assert _bake(asset, bvh, "farm", "--frames", "21-30") == 0
    folder = asset / "anim" / "farm"
    assert sorted(_files(folder)) == ["farm.11-14.usdc", "farm.15-18.usdc", "farm.19-20.usdc", "farm.21-30.usdc"]


def test_stitch_names_the_missing_frame_ranges(asset, bvh, capsys) -> None:
    assert _bake(asset, bvh, "gap", "--frames", "1-10") == 0
    assert _bake(asset, bvh, "gap", "--frames", "21-40") == 0
    capsys.readouterr()
    assert _bake(asset, bvh, "gap", "--stitch", "--frames", "1-40") == 2
    err = capsys.readouterr().err
    assert "missing frames 11-20" in err and "--frames 11-20" in err and err.count("\n") == 1
    assert _bake(asset, bvh, "gap", "--stitch") == 2  # the whole take
    assert "missing frames 11-20, 41-120" in capsys.readouterr().err
    assert not (asset / "anim" / "gap" / "shot.usda").exists()
    assert _bake(asset, bvh, "gap", "--frames", "11-20") == 0
    assert _bake(asset, bvh, "gap", "--stitch", "--frames", "1-40") == 0
    assert (asset / "anim" / "gap" / "shot.usda").is_file()


def test_rerun_skips_finished_chunks_and_rebakes_changed_ones(asset, bvh) -> None:
    assert _bake(asset, bvh, "rerun", "--chunk", "50") == 0
    folder = asset / "anim" / "rerun"
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in folder.glob("rerun*")}
    assert sorted(before) == ["rerun.1-50.usdc", "rerun.101-120.usdc", "rerun.51-100.usdc", "rerun.manifest.usda",
                              "rerun.topology.usda", "rerun.usda"]
    report = bake(asset, bvh, BakeOptions("rerun", chunk=50))
    assert [c.status for c in report.chunks] == ["skipped"] * 3 and report.stitched.status == "skipped"
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in folder.glob("rerun*")} == before
    # A chunk whose inputs change (here the config: no normals) is baked again, the others stay.
    report = bake(asset, bvh, BakeOptions("rerun", frames=(51, 100), normals=False))
    assert [c.status for c in report.chunks] == ["baked"]
    assert _bake(asset, bvh, "rerun", "--stitch") == 2  # a stale chunk counts as missing for the stitch


def test_a_bake_killed_mid_write_leaves_no_chunk_and_resumes_to_the_same_bytes(asset, bvh) -> None:
    # The child bakes 1-30, then SIGKILLs itself halfway through writing 31-60's temporary file.
    code = textwrap.dedent("""
        import os, signal, sys
        import pipeline.stages.bake as bake
        from pipeline.asset import atomic_path
        original, calls = bake.save_stage_atomically, []
        def dying(layer, path, provenance):
            calls.append(path)
            if len(calls) < 2:
                return original(layer, path, provenance)
            with atomic_path(path) as tmp:
                layer.Export(str(tmp))
                os.truncate(tmp, os.path.getsize(tmp) // 2)
                os.kill(os.getpid(), signal.SIGKILL)
        bake.save_stage_atomically = dying
        from pipeline.cli import main
        sys.exit(main(sys.argv[1:]))
    """)
    args = ["bake", str(asset), str(bvh), "--take", "kill", "--chunk", "30"]
    proc = subprocess.run([sys.executable, "-c", code, *args], cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    folder = asset / "anim" / "kill"
    assert sorted(_files(folder)) == ["kill.1-30.usdc"]  # no partial chunk under a chunk's name
    assert len(_stray(folder)) == 1  # the dead writer's temporary file
    first = (folder / "kill.1-30.usdc").stat().st_mtime_ns
    assert _bake(asset, bvh, "kill", "--chunk", "30") == 0
    assert _stray(folder) == [] and (folder / "kill.1-30.usdc").stat().st_mtime_ns == first
    resumed = _files(folder)
    shutil.rmtree(folder)
    assert _bake(asset, bvh, "kill", "--chunk", "30") == 0
    clean = _files(folder)
    assert sorted(resumed) == sorted(clean) == ["kill.1-30.usdc", "kill.31-60.usdc", "kill.61-90.usdc",
                                                "kill.91-120.usdc", "kill.manifest.usda", "kill.topology.usda",
                                                "kill.usda", "shot.usda"]
    assert all(resumed[name] == clean[name] for name in clean)  # byte for byte, provenance included


def test_a_second_bake_of_a_take_is_refused_or_waits(asset, bvh) -> None:
    folder = asset / "anim" / "busy"
    cmd = [sys.executable, "-m", "pipeline.cli", "bake", str(asset), str(bvh), "--take", "busy", "--chunk", "60"]
    with take_lock(folder, "busy"):  # what a running bake of the take holds
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        assert proc.returncode == 3, proc.stderr
        assert "another bake of take 'busy'" in proc.stderr and f"pid {os.getpid()}" in proc.stderr
        farm = subprocess.run([*cmd, "--frames", "1-10"], cwd=REPO, capture_output=True, text=True)
        assert farm.returncode == 3 and "full bake or stitch of take 'busy'" in farm.stderr
    assert not list(folder.glob("busy.*.usdc"))

    held = threading.Event()

    def hold() -> None:
        with take_lock(folder, "busy"):
            held.set()
            time.sleep(3.0)

    holder = threading.Thread(target=hold)
    holder.start()
    held.wait()
    started = time.perf_counter()
    waited = subprocess.run([*cmd, "--wait"], cwd=REPO, capture_output=True, text=True)
    holder.join()
    assert waited.returncode == 0, waited.stderr
    assert (folder / "shot.usda").is_file() and time.perf_counter() - started > 2.0

    # Farm tasks of one take run side by side; the same chunk twice does not.
    from pipeline.stages.bake import chunk_lock

    with take_lock(folder, "busy", exclusive=False), chunk_lock(folder, "busy", 1, 10):
        other = subprocess.run([*cmd, "--frames", "11-20"], cwd=REPO, capture_output=True, text=True)
        same = subprocess.run([*cmd, "--frames", "1-10"], cwd=REPO, capture_output=True, text=True)
    assert other.returncode == 0, other.stderr
    assert same.returncode == 3 and "another task is baking this chunk" in same.stderr


# --------------------------------------------------------------------------------------------
# Dask


def _listening(pids: list[int]) -> list[tuple[int, str, int]]:
    import psutil

    out = []
    for pid in pids:
        with_children = [psutil.Process(pid), *psutil.Process(pid).children(recursive=True)]
        for p in with_children:
            for c in p.net_connections(kind="inet"):
                if c.status == psutil.CONN_LISTEN:
                    out.append((p.pid, c.laddr.ip, c.laddr.port))
    return out


def test_local_cluster_listens_on_loopback_only(dask_executor) -> None:
    sockets = _listening([os.getpid()])
    assert dask_executor.cluster.scheduler_address.startswith("tcp://127.0.0.1:")
    assert len(dask_executor.client.scheduler_info()["workers"]) == 2
    assert sockets and all(ip == "127.0.0.1" for _, ip, _ in sockets), sockets
    assert 8787 not in {port for _, _, port in sockets}  # no dashboard on its well-known port


def _square_or_reject(x: int) -> int:
    from pipeline.errors import InputError

    if x == 3:
        raise InputError(f"item{x}", "bad item")
    return x * x


def _crash(x: int) -> int:
    raise RuntimeError("internal")


def test_dask_executor_keeps_order_isolates_bad_items_and_propagates_crashes(dask_executor) -> None:
    import cloudpickle

    from pipeline.executor import failures, make_executor

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module
    try:
        outcomes = dask_executor.map(_square_or_reject, list(range(6)), label="t", weights=[1, 2, 3, 4, 5, 6])
        assert [o.item for o in outcomes] == list(range(6))
        assert [o.value for o in outcomes if o.ok] == [0, 1, 4, 16, 25]
        assert [str(e) for e in failures(outcomes)] == ["item3: bad item"]
        with pytest.raises(RuntimeError, match="internal"):
            dask_executor.map(_crash, [1, 2], label="t")
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert make_executor(dask_executor) is dask_executor
    assert make_executor("2", "local").address is None and make_executor(None, "tcp://10.0.0.1:8786").address
    from pipeline.errors import InputError

    with pytest.raises(InputError, match="--scheduler"):
        make_executor(None, "no address")


def test_local_dask_bake_equals_the_serial_bake_byte_for_byte(asset, bvh, dask_executor) -> None:
    folder = asset / "anim" / "dask"
    serial = bake(asset, bvh, BakeOptions("dask", chunk=25))
    assert {c.status for c in serial.chunks} == {"baked"}
    expected = _files(folder)
    shutil.rmtree(folder)
    report = bake(asset, bvh, BakeOptions("dask", chunk=25), dask_executor)
    assert {c.status for c in report.chunks} == {"baked"} and len(report.chunks) == 5
    assert len({c.pid for c in report.chunks}) == 2  # both workers baked chunks
    assert _files(folder) == expected


def _die_once(task):
    """Bake a chunk, except the first call anywhere: it half-writes the chunk's temporary file and kills its
    own worker process, as a machine lost mid-chunk."""
    import signal as signals

    from pipeline.stages.bake import bake_chunk

    marker = task.path.parent / "died-once"
    try:  # created exclusively: when two workers start at once, exactly one of them dies
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        fd = None
    if fd is not None:
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        stem = task.path.name[: -len(".usdc")]
        (task.path.parent / f".{stem}.tmp-{os.getpid()}-deadbeef.usdc").write_bytes(b"PXR-USDC half")
        os.kill(os.getpid(), signals.SIGKILL)
    return bake_chunk(task)


def test_a_worker_lost_mid_chunk_is_retried_elsewhere(asset, bvh, dask_executor) -> None:
    import cloudpickle

    folder = asset / "anim" / "lost"
    bake(asset, bvh, BakeOptions("lost", chunk=40))
    expected = _files(folder)
    shutil.rmtree(folder)
    folder.mkdir(parents=True)
    plan = make_plan(asset, bvh, BakeOptions("lost", chunk=40))
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    try:
        outcomes = dask_executor.map(_die_once, plan.tasks, label="lost")
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    dead = int((folder / "died-once").read_text())
    (folder / "died-once").unlink()
    assert all(o.ok for o in outcomes) and dead not in {o.value.pid for o in outcomes}
    assert len(_stray(folder)) == 1  # what the lost worker left; never a file under a chunk's name
    report = bake(asset, bvh, BakeOptions("lost", chunk=40))  # skips the chunks, removes the stray, stitches
    assert {c.status for c in report.chunks} == {"skipped"} and _stray(folder) == []
    assert _files(folder) == expected


def test_an_existing_scheduler_with_separate_dask_processes_gives_the_same_bake(asset, bvh, tmp_path) -> None:
    dask = Path(sys.executable).with_name("dask")
    folder = asset / "anim" / "remote"
    assert _bake(asset, bvh, "remote", "--chunk", "60") == 0
    expected = _files(folder)
    shutil.rmtree(folder)
    scheduler_file = tmp_path / "scheduler.json"
    logs = tmp_path / "dask.log"
    with open(logs, "w") as log:
        scheduler = subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                      "--scheduler-file", str(scheduler_file)], stdout=log, stderr=log)
        worker = None
        try:
            deadline = time.monotonic() + 60
            while not scheduler_file.is_file() and time.monotonic() < deadline:
                time.sleep(0.2)
            import json

            address = json.loads(scheduler_file.read_text())["address"]
            assert address.startswith("tcp://127.0.0.1:")
            worker = subprocess.Popen([str(dask), "worker", address, "--nworkers", "1", "--nthreads", "1",
                                       "--host", "127.0.0.1", "--no-dashboard"], stdout=log, stderr=log)
            assert _bake(asset, bvh, "remote", "--chunk", "60", "--scheduler", address) == 0
        finally:
            for p in (worker, scheduler):
                if p is not None:
                    p.terminate()
                    try:
                        p.wait(timeout=20)
                    except subprocess.TimeoutExpired:
                        p.kill()
    assert _files(folder) == expected


def test_per_scan_stages_run_on_dask(asset, session, dask_executor, tmp_path) -> None:
    from pipeline.builder import build

    (report,) = build(session, tmp_path / "asset", workers=dask_executor, stages=("ingest",))
    assert report.status == "ran"
    for scan in sorted((asset / "scans").glob("*.usdc")):
        assert (tmp_path / "asset" / "scans" / scan.name).read_bytes() == scan.read_bytes()
    assert main(["ingest", str(tmp_path / "asset"), "--scheduler", "local"]) == 0  # up to date: starts nothing


# --------------------------------------------------------------------------------------------
# truth and picture


@pytest.mark.parametrize("kind", ["bvh", "trc"])
def test_baked_surfaces_are_near_the_true_surfaces(asset, session, body, kind) -> None:
    from pipeline.formats.arrays import read_npz
    from pipeline.metrics.interpolation import TrueSurface
    from pipeline.metrics.truth import subject_truth

    take = f"truth_{kind}"
    assert _bake(asset, session / "motion" / f"{TAKE}.{kind}", take, "--chunk", "60") == 0
    truth = read_npz(session / "truth" / "motion" / f"{TAKE}.npz")
    triangles = np.asarray(subject_truth(session / "truth")["triangles"], dtype=np.int64)
    stage = _open(asset / "anim" / take / "shot.usda")
    rest = body.evaluate(body.rest_pose())  # what a bake that lost the motion would show
    means, still = {}, {}
    for frame, surface in zip(truth["surface_frames"], truth["surfaces"], strict=True):
        true = TrueSurface(np.asarray(surface, dtype=np.float64), triangles)
        means[int(frame)] = float(true.distance(_points(stage, float(frame))).mean() * 1000.0)
        still[int(frame)] = float(true.distance(rest).mean() * 1000.0)
    print(f"{kind}: mean distance to the true surface (mm) at frames {means}; the rest pose's: {still}")
    assert list(means) == [1, 31, 61, 91]
    # Loose bounds that a wrong pose mapping (frames, joints, axes) breaks: the rest pose is centimetres off here.
    assert np.mean(list(means.values())) < 10.0 and max(means.values()) < 15.0, means
    assert all(means[f] < still[f] / 3 for f in (31, 61, 91)), (means, still)


def test_render_take_writes_a_contact_sheet(asset, bvh, tmp_path) -> None:
    import OpenImageIO as oiio

    if not (asset / "anim" / "truth_bvh" / "shot.usda").is_file():
        assert _bake(asset, bvh, "truth_bvh", "--chunk", "60") == 0
    out = tmp_path / "take.png"
    assert main(["render", str(asset), "--take", "truth_bvh", "--count", "4", "--out", str(out)]) == 0
    image = oiio.ImageBuf(str(out))
    assert image.spec().width > 4 * 400 and image.spec().height > 250
    pixels = np.asarray(image.get_pixels(oiio.UINT8))
    cells = [pixels[8:258, 8 + k * 408:408 + k * 408] for k in range(4)]
    assert all((np.abs(c.astype(int) - 236).max(axis=-1) > 12).mean() > 0.02 for c in cells)  # a body in each panel
    assert not np.array_equal(cells[0], cells[2])  # and it moves
    assert main(["render", str(asset), "--take", "nope", "--out", str(out)]) == 2


BLENDER = REPO / ".venv-blender" / "bin" / "python"
BLENDER_SCRIPT = """
import sys
import bpy
import numpy as np
shot, out = sys.argv[1], sys.argv[2]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.wm.usd_import(filepath=shot)
scene = bpy.context.scene
surface = scene.objects["surface"]
points = {}
for frame in (1, 31, 61):
    scene.frame_set(frame)
    mesh = surface.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh()
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    points[str(frame)] = co.reshape(-1, 3)
np.savez(out, start=scene.frame_start, end=scene.frame_end,
         modifiers=np.array([m.type for m in surface.modifiers]), **points)
"""


@pytest.mark.skipif(not BLENDER.is_file(), reason="Blender's venv is missing: run 'make blender' (make test does)")
def test_blender_imports_the_shot_and_its_render_mesh_moves(asset, bvh, tmp_path) -> None:
    if not (asset / "anim" / "truth_bvh" / "shot.usda").is_file():
        assert _bake(asset, bvh, "truth_bvh", "--chunk", "60") == 0
    shot = asset / "anim" / "truth_bvh" / "shot.usda"
    script, out = tmp_path / "inspect_shot.py", tmp_path / "blender.npz"
    script.write_text(BLENDER_SCRIPT)
    subprocess.run([str(BLENDER), str(script), str(shot), str(out)], check=True, capture_output=True, timeout=600)
    report = np.load(out)
    assert (int(report["start"]), int(report["end"])) == (1, 120)
    assert "MESH_SEQUENCE_CACHE" in list(report["modifiers"])
    stage = _open(shot)
    for frame in (1, 31, 61):  # Blender's local vertex coordinates are USD's points (Y-up kept on the object)
        np.testing.assert_array_equal(report[str(frame)], _points(stage, frame))
    assert np.abs(report["31"] - report["1"]).max() > 0.05 and np.abs(report["61"] - report["31"]).max() > 0.05
