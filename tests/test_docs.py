"""The docs stay true to the code: the CLI reference is generated from the CLI itself."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_cli_reference_is_current():
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "cli_reference.py"), "--check"], cwd=ROOT)
    assert proc.returncode == 0, "docs/cli.md is stale: run .venv/bin/python tools/cli_reference.py"


def test_readme_shows_the_two_commands():
    text = (ROOT / "README.md").read_text()
    assert "make demo" in text and "make test" in text
    for link in ("docs/virtual-session.md", "docs/file-formats.md", "docs/design.md", "docs/cli.md"):
        assert link in text and (ROOT / link).is_file(), link
