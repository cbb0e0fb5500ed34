"""Atomic writes, provenance stamps, stale temporaries and the asset lock."""

from __future__ import annotations

import multiprocessing
import os
import time

import pytest

from pipeline.asset import (
    AssetLayout,
    Provenance,
    asset_lock,
    atomic_path,
    init_asset,
    layer_is_current,
    read_layer_stamp,
    remove_stale_temporaries,
    save_stage_atomically,
)
from pipeline.errors import BusyError, InputError
from pipeline.usd.stage import new_stage


def test_atomic_path_leaves_old_file_on_failure(tmp_path):
    target = tmp_path / "x" / "data.bin"
    with atomic_path(target) as tmp:
        tmp.write_bytes(b"first")
    assert target.read_bytes() == b"first"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("crash mid-write")
    assert target.read_bytes() == b"first"
    assert sorted(p.name for p in target.parent.iterdir()) == ["data.bin"]


def test_provenance_digest_is_order_independent_and_sensitive():
    a = Provenance("ingest", {"b": 1, "a": [1, 2]}, {"x.ply": "sha256:1", "y.ply": "sha256:2"})
    b = Provenance("ingest", {"a": [1, 2], "b": 1}, {"y.ply": "sha256:2", "x.ply": "sha256:1"})
    assert a.digest() == b.digest()
    assert a.digest() != Provenance("ingest", {"b": 2, "a": [1, 2]}, a.inputs).digest()
    assert a.digest() != Provenance("ingest", a.config, {"x.ply": "sha256:9", "y.ply": "sha256:2"}).digest()


def test_stamped_layer_is_current_and_bytes_are_reproducible(tmp_path):
    prov = Provenance("test", {"k": 1}, {"in": "sha256:0"})
    paths = [tmp_path / "a.usda", tmp_path / "b.usda"]
    for path in paths:
        stage, _ = new_stage("Thing")
        save_stage_atomically(stage, path, prov)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert read_layer_stamp(paths[0])["digest"] == prov.digest()
    assert layer_is_current(paths[0], prov)
    assert not layer_is_current(paths[0], Provenance("test", {"k": 2}, {"in": "sha256:0"}))
    assert not layer_is_current(tmp_path / "missing.usda", prov)


def test_remove_stale_temporaries_only_touches_ours(tmp_path):
    (tmp_path / "scans").mkdir()
    stale = tmp_path / "scans" / ".ref.tmp-123-abcd.usdc"
    stale.write_text("partial")
    keep = tmp_path / "scans" / "ref.usdc"
    keep.write_text("done")
    assert remove_stale_temporaries(tmp_path) == [stale]
    assert keep.exists() and not stale.exists()


def _hold_lock(root, ready, release):
    with asset_lock(AssetLayout(root)):
        ready.set()
        release.wait(10)


def test_second_run_on_same_asset_is_refused(tmp_path):
    ctx = multiprocessing.get_context("spawn")
    ready, release = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold_lock, args=(tmp_path, ready, release))
    holder.start()
    try:
        assert ready.wait(30)
        with pytest.raises(BusyError, match=f"pid {holder.pid}"), asset_lock(AssetLayout(tmp_path)):
            pass
    finally:
        release.set()
        holder.join(10)
    with asset_lock(AssetLayout(tmp_path)):  # free again once the holder is gone
        pass


def test_lock_is_released_when_holder_is_killed(tmp_path):
    ctx = multiprocessing.get_context("spawn")
    ready, release = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold_lock, args=(tmp_path, ready, release))
    holder.start()
    assert ready.wait(30)
    os.kill(holder.pid, 9)
    holder.join(10)
    time.sleep(0.1)
    with asset_lock(AssetLayout(tmp_path)):
        pass


def test_asset_is_bound_to_one_session(tmp_path):
    (tmp_path / "s1").mkdir()
    (tmp_path / "s2").mkdir()
    init_asset(tmp_path / "asset", tmp_path / "s1")
    init_asset(tmp_path / "asset", tmp_path / "s1")
    with pytest.raises(InputError, match="was built from session"):
        init_asset(tmp_path / "asset", tmp_path / "s2")
    with pytest.raises(InputError, match="must not be inside the session"):
        init_asset(tmp_path / "s1" / "asset", tmp_path / "s1")
