"""A stage SIGKILLed at a random point, then run again, gives the bytes of an uninterrupted run, and no
temporary file is left (docs/reliability.md, "Killed runs").

Each stage runs as ``posable <stage> ASSET`` in a child process, on a tiny session (the reference scan, arm_05 and
torso_04) built up to the stage before. The child is killed with a real SIGKILL at its N-th atomic write (N drawn
from a seeded generator among the stage's writes): before the write starts, with the temporary file written but not
yet renamed, or with the temporary file torn in half. Stages with many writes are then killed once more after a
seeded random delay within the stage's measured duration, wherever it is, USD's and OpenImageIO's own writes
included. After each kill no file under a final name differs from the uninterrupted run's; the last run, not
interrupted, must leave the asset byte-identical to it (apart from the named provenance fields of
``tests/assetfiles.py``), with no temporary file anywhere.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from assetfiles import STAGES, asset_files, differences, stage_of, temporaries

SCANS = ("arm_05", "torso_04")
SEED = 11
MODES = ("before", "written", "torn")
TIMED = ("ingest", "displace", "compose")
"""Stages with many writes, which a kill at a random time can catch between or inside them."""
STARTUP_SECONDS = 1.0
"""About what a child process takes to import posable before the stage starts (added to the stage's time)."""

KILLER = textwrap.dedent("""
    import contextlib, os, signal, sys
    import pipeline.asset as asset

    original, count = asset.atomic_path, [0]
    at, mode = int(os.environ["POSABLE_TEST_KILL_AT"]), os.environ["POSABLE_TEST_KILL_MODE"]

    @contextlib.contextmanager
    def dying(path):
        count[0] += 1
        if count[0] == at and mode == "before":
            os.kill(os.getpid(), signal.SIGKILL)
        with original(path) as tmp:
            yield tmp
            if count[0] == at:
                if mode == "torn":
                    os.truncate(tmp, os.path.getsize(tmp) // 2)
                os.kill(os.getpid(), signal.SIGKILL)

    asset.atomic_path = dying  # before any module that writes imports it
    from pipeline.cli import main
    sys.exit(main(sys.argv[1:]))
""")


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, bytes], dict[str, float]]:
    """The tiny session, its asset built by one uninterrupted run of every stage, that asset's files, and the
    seconds each stage took."""
    from pipeline.builder import build
    from pipeline.synth.session import synthesize

    root = tmp_path_factory.mktemp("interrupt")
    synthesize(root / "session", "quick", seed=0, only=SCANS)
    reports = build(root / "session", root / "reference")
    assert [r.stage for r in reports] == list(STAGES) and {r.status for r in reports} == {"ran"}
    return root, asset_files(root / "reference"), {r.stage: r.seconds for r in reports}


def _built_before(reference: Path, asset: Path, stage: str) -> None:
    """``asset``: a copy of ``reference`` as the stages before ``stage`` left it."""
    later = set(STAGES[STAGES.index(stage):])

    def ignore(folder: str, names: list[str]) -> list[str]:
        rel = Path(folder).relative_to(reference)
        return [n for n in names if stage_of((rel / n).as_posix()) in later or n == ".posable.lock"]

    shutil.copytree(reference, asset, ignore=ignore)


def _posable(args: list[str], cwd: Path, kill: tuple[int, str] | None = None, **kwargs) -> subprocess.Popen:
    env = dict(os.environ)
    if kill is None:
        command = [sys.executable, "-m", "pipeline.cli", *args]
    else:
        command = [sys.executable, "-c", KILLER, *args]
        env |= {"POSABLE_TEST_KILL_AT": str(kill[0]), "POSABLE_TEST_KILL_MODE": kill[1]}
    return subprocess.Popen(command, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            **kwargs)


def _finish(proc: subprocess.Popen, timeout: float = 300) -> tuple[int, str]:
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def _no_partial_output(asset: Path, reference: dict[str, bytes]) -> dict[str, bytes]:
    """Assert that every file under a final name is complete (the uninterrupted run's); returns the files."""
    now = asset_files(asset)
    partial = [rel for rel, data in now.items() if ".tmp-" not in rel and reference.get(rel) != data]
    assert partial == [], f"files under their final names that are not the uninterrupted run's: {partial}"
    return now


@pytest.fixture(scope="module")
def killed(built, tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, int, str, int, str]]:
    """Every stage killed once at a drawn write, two children at a time: ``{stage: (asset, write, mode, exit
    status, stderr)}``, each asset a copy of the uninterrupted one as the stages before ``stage`` left it."""
    root, reference, _ = built
    plans = []
    for stage in STAGES:
        asset = tmp_path_factory.mktemp(f"killed-{stage}") / "asset"
        _built_before(root / "reference", asset, stage)
        writes = sum(stage_of(rel) == stage for rel in reference)
        rng = random.Random(f"{SEED}:{stage}")
        plans.append((stage, asset, rng.randint(1, writes), rng.choice(MODES)))
    out, running = {}, []
    for stage, asset, at, mode in plans:
        running.append((stage, asset, at, mode, _posable([stage, str(asset)], asset.parent, kill=(at, mode))))
        while len(running) >= 2 or (running and stage == STAGES[-1]):
            stage_, asset_, at_, mode_, proc = running.pop(0)
            out[stage_] = (asset_, at_, mode_, *_finish(proc))
    return out


@pytest.mark.parametrize("stage", STAGES)
def test_a_killed_stage_resumes_to_the_uninterrupted_bytes(stage, built, killed) -> None:
    from pipeline.builder import build

    root, reference, seconds = built
    asset, at, mode, code, err = killed[stage]
    done = {*STAGES[: STAGES.index(stage) + 1], None}
    want = {rel: data for rel, data in reference.items() if stage_of(rel) in done}
    outputs = {rel for rel in reference if stage_of(rel) == stage}
    assert code == -signal.SIGKILL, f"write {at} of {len(outputs)} ({mode}) was never reached: {err}"
    now = _no_partial_output(asset, reference)
    finished = {rel: (asset / rel).stat().st_mtime_ns for rel in now if stage_of(rel) == stage}
    assert len(finished) == at - 1, (at, sorted(finished))  # every write before the kill, none after
    if mode != "before":
        assert temporaries(asset), "the dead writer's temporary file"

    if stage in TIMED:  # once more, at a seeded random time within what the stage takes
        rng = random.Random(f"{SEED}:{stage}:timed")
        proc = _posable([stage, str(asset)], asset.parent)
        time.sleep(rng.uniform(0.0, STARTUP_SECONDS + seconds[stage]))
        proc.send_signal(signal.SIGKILL)
        code, err = _finish(proc)
        assert code in (0, -signal.SIGKILL), err
        _no_partial_output(asset, reference)

    complete = {rel for rel in asset_files(asset) if stage_of(rel) == stage} == set(outputs)  # the timed run ended
    (report,) = build(root / "session", asset, stages=(stage,))  # the rerun, to the end
    assert report.status == ("skipped" if complete else "ran")
    assert temporaries(asset) == []
    assert differences(asset_files(asset), want) == []
    if stage in ("ingest", "compose"):  # per-item stages resume: what was finished is not written again
        assert {rel: (asset / rel).stat().st_mtime_ns for rel in finished} == finished


class _Stop(Exception):
    """Stands for the end of a run (a crash, or bad input in one scan) after some of its writes."""


def test_a_run_with_other_inputs_stopped_midway_does_not_pass_for_current(built, tmp_path, monkeypatch) -> None:
    """Inputs X, then a run with inputs Y that rewrote some of a stage's files and stopped, then X again: the
    stage must notice that its files are no longer X's, although its last layer still carries X's stamp."""
    import pipeline.formats.exr as exr
    import pipeline.stages.compose as compose
    from pipeline.builder import build
    from pipeline.stages.displace import DisplaceConfig

    root, reference, _ = built
    asset = tmp_path / "asset"
    shutil.copytree(root / "reference", asset, ignore=shutil.ignore_patterns(".posable.lock"))

    # displace: one texture rewritten with another maximum distance, then the run stops at the next scan.
    real_atlas, atlases = exr.write_atlas, []

    def stopping_atlas(path, *args, **kwargs):
        atlases.append(path)
        if len(atlases) > 1:
            raise _Stop(path)
        return real_atlas(path, *args, **kwargs)

    monkeypatch.setattr(exr, "write_atlas", stopping_atlas)
    with pytest.raises(_Stop):
        build(root / "session", asset, stages=("displace",), configs={"displace": DisplaceConfig(
            max_distance_fraction=0.35)})
    monkeypatch.setattr(exr, "write_atlas", real_atlas)
    assert differences(asset_files(asset), reference) == [atlases[0].relative_to(asset).as_posix()]
    (report,) = build(root / "session", asset, stages=("displace",))
    assert report.status == "ran" and differences(asset_files(asset), reference) == []

    # compose: the nearest example's displacements instead of k-NN re-bake the poses (the scans' own variants
    # are the same either way, reach is not) until the run stops before the layer of the fourth pose (reach),
    # whose atlas and texture are written by then.
    real_save, saved = compose.save_stage_atomically, []

    def stopping_save(layer, path, provenance):
        saved.append(path)
        if len(saved) == 4:
            raise _Stop(path)
        return real_save(layer, path, provenance)

    monkeypatch.setattr(compose, "save_stage_atomically", stopping_save)
    with pytest.raises(_Stop):
        build(root / "session", asset, stages=("compose",), configs={"compose": compose.ComposeConfig(
            method="nearest")})
    monkeypatch.setattr(compose, "save_stage_atomically", real_save)
    changed = differences(asset_files(asset), reference)
    assert saved[-1] == asset.resolve() / "poses" / "reach.usdc"
    assert {"poses/reach.exr", "poses/reach.tex.exr"} <= set(changed), changed  # beside the old reach.usdc
    assert all(rel.startswith("poses/") and rel != "poses/reach.usdc" for rel in changed), changed
    (report,) = build(root / "session", asset, stages=("compose",))
    assert report.status == "ran" and differences(asset_files(asset), reference) == []
    assert temporaries(asset) == []
