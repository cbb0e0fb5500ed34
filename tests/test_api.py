"""The public API (``import pipeline``): lazy, complete, and the example of docs/api.md runs as written."""

from __future__ import annotations

import logging
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import pipeline

ROOT = Path(__file__).resolve().parent.parent


def test_import_pipeline_loads_neither_pxr_nor_numpy():
    code = "import sys, pipeline; print(sorted(m for m in ('pxr', 'numpy', 'scipy', 'numba') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_every_public_name_resolves_to_what_it_names():
    for name in pipeline.__all__:
        value = getattr(pipeline, name)
        assert value is not None, name
    assert pipeline.PosableBody.__name__ == "PosableBody"
    assert callable(pipeline.build) and callable(pipeline.evaluate) and callable(pipeline.bake)
    assert issubclass(pipeline.InputError, pipeline.PosableError)
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        _ = pipeline.no_such_name


def test_the_functions_stay_functions_after_their_modules_are_imported():
    # A public name equal to a submodule's would be replaced by the module once the submodule is imported.
    import pipeline.builder
    import pipeline.metrics

    for name in pipeline.__all__:
        assert not hasattr(getattr(pipeline, name), "__path__"), f"pipeline.{name} is a package"
        assert type(getattr(pipeline, name)).__name__ != "module", f"pipeline.{name} is a module"


def _api_example() -> str:
    text = (ROOT / "docs" / "api.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) == 1
    return blocks[0]


def test_the_api_example_is_under_30_lines():
    lines = [line for line in _api_example().splitlines() if line.strip()]
    assert len(lines) <= 30


def test_the_api_example_builds_evaluates_and_poses_a_body(composed_asset, small_session, tmp_path, capsys):
    asset = tmp_path / "asset"
    shutil.copytree(composed_asset, asset)  # built already: the example's build resumes (every stage skipped)
    shutil.rmtree(asset / "anim", ignore_errors=True)
    code = _api_example()
    assert 'Path("build/session"), Path("build/asset")' in code
    code = code.replace('Path("build/session"), Path("build/asset")',
                        f"Path({str(small_session)!r}), Path({str(asset)!r})")
    exec(compile(code, "docs/api.md", "exec"), {"__name__": "docs_api"})
    out = capsys.readouterr().out
    stages = [words[0] for words in map(str.split, out.splitlines()) if words and words[0] in pipeline.STAGE_MODULES]
    assert stages == list(pipeline.STAGE_MODULES)
    knn = float(re.search(r"held-out k-NN mean \(mm\): ([0-9.]+)", out).group(1))
    assert 0 < knn < 5
    moved = float(re.search(r"they move up to ([0-9.]+) m", out).group(1))
    assert 0.01 < moved < 0.5  # a forearm's reach, bent one side then the other


def test_verbose_logs_each_stage_and_item(composed_asset, small_session, tmp_path, caplog):
    from pipeline.cli import main

    asset = tmp_path / "asset"
    shutil.copytree(composed_asset, asset)
    with caplog.at_level(logging.INFO):
        assert main(["-v", "ingest", str(asset)]) == 0
    messages = [r.getMessage() for r in caplog.records]
    assert any(m.startswith("ingest: started on ") for m in messages)
    assert any(re.match(r"ingest: (ran|skipped) in [0-9.]+ s: ", m) for m in messages)


def test_verbose_logs_each_item_an_executor_finishes(caplog):
    from pipeline.errors import InputError
    from pipeline.executor import SerialExecutor

    def check(x: int) -> int:
        if x < 0:
            raise InputError(f"item{x}", "negative")
        return x

    with caplog.at_level(logging.INFO, logger="pipeline.executor"):
        SerialExecutor().map(check, [1, -2], label="checking")
    assert [r.getMessage() for r in caplog.records] == ["checking: item 1 of 2 done",
                                                       "checking: item 2 of 2 refused: item-2: negative"]


def test_every_folder_of_the_package_is_a_package():
    # setuptools installs only folders with an __init__.py: a namespace folder works in an editable install only.
    folders = {p.parent for p in (ROOT / "pipeline").rglob("*.py") if "__pycache__" not in p.parts}
    assert sorted(str(f.relative_to(ROOT)) for f in folders if not (f / "__init__.py").is_file()) == []
