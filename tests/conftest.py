"""Fixtures shared by the end-to-end tests: one small virtual session and its composed asset, built once per run.

Three example scans (one per data set) plus the reference: the smallest session every stage can run on. Tests
that modify an asset copy it first (or write only into folders of their own, such as ``edits/<name>/``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

SMALL_SCANS = ("arm_05", "shoulder_03", "torso_04")


@pytest.fixture(scope="session")
def small_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A quick virtual session (seed 0) with :data:`SMALL_SCANS` and the reference scan; never modified."""
    from pipeline.synth.session import synthesize

    root = tmp_path_factory.mktemp("small") / "session"
    synthesize(root, "quick", seed=0, only=SMALL_SCANS)
    return root


@pytest.fixture(scope="session")
def composed_asset(small_session: Path) -> Path:
    """:func:`small_session` built through every stage, compose included (level 5 atlases)."""
    from pipeline.builder import build

    asset = small_session.parent / "asset"
    build(small_session, asset)
    return asset
