"""Two complete builds of one session, compose included, give the same bytes (docs/reliability.md, "Determinism").

Every layer and texture is compared byte for byte, the solve's included (it holds no wall time), and
``posable.json`` apart from the fields that ``tests/assetfiles.py`` names and skips (``RUN_FIELDS``: the stages'
wall-clock timings). The second build
differs in everything that must not matter: it runs through the command line in another process, with another hash
seed, time zone and locale, from another working directory with relative paths, and with two worker processes
instead of none.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from assetfiles import RUN_FIELDS, asset_files, differences

SCANS = ("arm_05", "shoulder_03", "torso_04")


@pytest.fixture(scope="module")
def builds(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from pipeline.builder import build
    from pipeline.synth.session import synthesize

    root = tmp_path_factory.mktemp("determinism")
    session = root / "session"
    synthesize(session, "quick", seed=2, only=SCANS)
    build(session, root / "a")  # in this process, serially
    elsewhere = root / "elsewhere"
    elsewhere.mkdir()
    # b also gets one OpenBLAS thread where a has the machine's default: the solve's sums must not depend on it.
    env = dict(os.environ, PYTHONHASHSEED="4242", TZ="Pacific/Chatham", LC_ALL="C.UTF-8", LANG="C.UTF-8",
               OPENBLAS_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "build", "../session", "../b", "--workers", "2"],
                          cwd=elsewhere, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return root / "a", root / "b"


def test_two_builds_are_byte_identical(builds) -> None:
    a, b = (asset_files(p) for p in builds)
    assert any(rel.endswith(".usda") for rel in a) and any(rel.endswith(".usdc") for rel in a)
    assert {rel.rsplit("/", 1)[0] for rel in a if rel.endswith(".exr")} == {"displacement", "poses"}
    assert "asset.usda" in a and set(RUN_FIELDS) <= set(a)
    assert differences(a, b) == []


def test_a_usdz_package_does_not_depend_on_file_times(builds, tmp_path) -> None:
    from pipeline.stages.compose import package_usdz

    asset = builds[0]
    package_usdz(asset / "asset.usda", tmp_path / "first.usdz")
    for path in asset.rglob("*"):  # USD's zip writer dates each entry by its file's modification time
        os.utime(path, (1.0e9, 1.0e9))
    package_usdz(asset / "asset.usda", tmp_path / "second.usdz")
    assert (tmp_path / "first.usdz").read_bytes() == (tmp_path / "second.usdz").read_bytes()
