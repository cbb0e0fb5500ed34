"""Two posable runs on one asset at once: the second waits (``--wait``) or exits with status 3 and one line naming
the asset and the holder; the asset is never a mix of the two (docs/reliability.md, "Two runs at once").

The asset is the tiny session's (the reference scan, arm_05 and torso_04), built once by one uninterrupted run;
each test works on a copy and compares it, file by file, with that run (``tests/assetfiles.py``).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from assetfiles import STAGES, asset_files, differences, stage_of, temporaries

SCANS = ("arm_05", "torso_04")
TAKE = "reach_wave_twist"


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, bytes]]:
    from pipeline.builder import build
    from pipeline.synth.session import synthesize

    root = tmp_path_factory.mktemp("concurrency")
    synthesize(root / "session", "quick", seed=0, only=SCANS)
    build(root / "session", root / "reference")
    return root, asset_files(root / "reference")


def _copy(reference: Path, asset: Path, without: tuple[str, ...] = ()) -> None:
    """``asset``: a copy of ``reference`` without the outputs of the stages ``without``."""
    def ignore(folder: str, names: list[str]) -> list[str]:
        rel = Path(folder).relative_to(reference)
        return [n for n in names if stage_of((rel / n).as_posix()) in without or n == ".posable.lock"]

    shutil.copytree(reference, asset, ignore=ignore)


def _start(*args: str, cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pipeline.cli", *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen, timeout: float = 300) -> tuple[int, str]:
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def _wait_for(condition: Callable[[], bool], proc: subprocess.Popen, what: str, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert proc.poll() is None, f"the first run ended before {what}: {proc.communicate()}"
        assert time.monotonic() < deadline, f"timed out waiting until {what}"
        time.sleep(0.02)


def _holds(asset: Path, proc: subprocess.Popen) -> Callable[[], bool]:
    """True once ``proc`` holds the asset's lock exclusively (it writes its pid into the lock file)."""
    lock = asset / ".posable.lock"
    return lambda: lock.is_file() and lock.read_text().startswith(f"pid {proc.pid} ")


def _busy_line(err: str, asset: Path, holder: subprocess.Popen, what: str) -> None:
    """``err`` is one line that names the asset, the holder's pid and what the holder runs."""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "busy" in lines[0] and str(asset.resolve()) in lines[0], err
    assert f"(pid {holder.pid}: {what}" in lines[0], err


def test_a_second_run_of_a_stage_is_refused_or_waits(built, tmp_path) -> None:
    root, reference = built
    asset = tmp_path / "asset"
    _copy(root / "reference", asset, without=("compose",))
    first = _start("compose", str(asset), cwd=tmp_path)
    _wait_for(_holds(asset, first), first, "it held the lock")
    code, err = _finish(_start("compose", str(asset), cwd=tmp_path))
    assert code == 3, err
    _busy_line(err, asset, first, "posable compose")
    waiting = _start("compose", str(asset), "--wait", cwd=tmp_path)
    assert _finish(first)[0] == 0
    code, err = _finish(waiting)
    assert code == 0, err
    assert differences(asset_files(asset), reference) == [] and temporaries(asset) == []


@pytest.mark.parametrize("stage", ("ingest", "markers", "displace", "compose"))  # one file or many, per scan or not
def test_two_runs_of_a_stage_started_together_never_mix(stage, built, tmp_path) -> None:
    root, reference = built
    asset = tmp_path / "asset"
    _copy(root / "reference", asset, without=STAGES[STAGES.index(stage):])
    procs = [_start(stage, str(asset), cwd=tmp_path) for _ in range(2)]
    results = [_finish(p) for p in procs]
    codes = sorted(code for code, _ in results)
    assert codes in ([0, 0], [0, 3]), results  # the second was refused, or started after the first had ended
    for proc, (code, err) in zip(procs, results, strict=True):
        if code == 3:
            _busy_line(err, asset, next(p for p in procs if p is not proc), f"posable {stage}")
    done = {*STAGES[: STAGES.index(stage) + 1], None}
    want = {rel: data for rel, data in reference.items() if stage_of(rel) in done}
    assert differences(asset_files(asset), want) == [] and temporaries(asset) == []


def test_a_bake_and_a_compose_exclude_each_other(built, tmp_path) -> None:
    """A bake reads the composed asset for its whole run (and its chunks' stamps name the layers it read); a
    compose rewrites them and, holding the lock, removes temporary files. So either waits for the other, or is
    refused naming it."""
    root, reference = built
    asset = tmp_path / "asset"
    _copy(root / "reference", asset)
    motion = root / "session" / "motion" / f"{TAKE}.bvh"
    take = asset / "anim" / "t"

    # A compose while a bake runs: refused, and the bake's chunks are those of the asset as it stands.
    bake = _start("bake", str(asset), str(motion), "--take", "t", "--chunk", "20", cwd=tmp_path)
    _wait_for(lambda: (take / ".bake.lock").exists(), bake, "the bake held the asset")  # after the asset's lock
    code, err = _finish(_start("compose", str(asset), "-k", "4", cwd=tmp_path))
    assert code == 3, err
    _busy_line(err, asset, bake, "posable bake")
    code, err = _finish(bake)
    assert code == 0, err
    from pipeline.stages.bake import BakeOptions
    from pipeline.stages.bake import bake as run_bake

    again = run_bake(asset, motion, BakeOptions("t", chunk=20))  # every chunk and the stitch still current
    assert {c.status for c in again.chunks} == {"skipped"} and again.stitched.status == "skipped"
    baked = {rel: data for rel, data in asset_files(asset).items() if rel.startswith("anim/")}
    assert baked and differences({r: d for r, d in asset_files(asset).items() if r not in baked}, reference) == []

    # A bake while a compose runs: refused naming the compose; the compose's asset is a single run's.
    shutil.rmtree(asset / "poses")
    (asset / "asset.usda").unlink()
    compose = _start("compose", str(asset), cwd=tmp_path)
    _wait_for(_holds(asset, compose), compose, "the compose held the lock")
    code, err = _finish(_start("bake", str(asset), str(motion), "--take", "u", cwd=tmp_path))
    assert code == 3, err
    _busy_line(err, asset, compose, "posable compose")
    waiting = _start("bake", str(asset), str(motion), "--take", "t", "--chunk", "20", "--wait", cwd=tmp_path)
    assert _finish(compose)[0] == 0
    code, err = _finish(waiting)  # the asset has the same bytes again, so the chunks are current again
    assert code == 0, err
    assert differences(asset_files(asset), reference | baked) == [] and temporaries(asset) == []
    assert not (asset / "anim" / "u").exists()
