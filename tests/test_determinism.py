"""Two builds of one session give the same bytes, apart from the solve's measured wall time."""

from __future__ import annotations

import re

from pipeline.build import build
from pipeline.synth.session import synthesize

TIMING = re.compile(rb"double seconds = [0-9.e+-]+")
"""The only field allowed to differ: the solve report's wall time (rig/skeleton.usda)."""


def test_two_builds_are_byte_identical(tmp_path):
    session = tmp_path / "session"
    synthesize(session, "quick", seed=2, only=("arm_05", "shoulder_03", "torso_04"))
    for asset in ("a", "b"):
        build(session, tmp_path / asset)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*")
                   if p.is_file() and p.name not in ("posable.json", ".posable.lock"))
    assert any(f.suffix == ".usda" for f in files) and any(f.suffix == ".usdc" for f in files)
    for rel in files:
        a, b = (tmp_path / "a" / rel).read_bytes(), (tmp_path / "b" / rel).read_bytes()
        assert TIMING.sub(b"", a) == TIMING.sub(b"", b), rel
