"""Nothing written where it does not belong (docs/reliability.md, "What posable writes, where, and what it refuses").

- Every name that becomes a path (a take, an edit, a scan, a pose, a variant) follows one rule
  (:func:`pipeline.asset.name_problem`); a bad one is refused with exit status 2 before anything is written. The
  test walks every option of every command: each is classified here as a name, a path or neither, so a new option
  cannot slip past unclassified.
- Commands that write a whole folder or file refuse one that holds someone else's work unless ``--force``.
- A session's files resolve inside its folder unless it says ``allow_outside = true``.
"""

from __future__ import annotations

import argparse
import hashlib
import shutil
from pathlib import Path

import pytest

from pipeline.asset import checked_name, checked_output_folder, is_asset_folder, name_problem
from pipeline.cli import build_parser, main
from pipeline.errors import InputError

BAD_NAMES = ("../evil", "..", "/tmp/evil", "", "a/b", "a\\b", "-rf", "x" * 65, "two words", "nul\x00")
NAMES = {("bake", "take"), ("render", "take"), ("render", "scan"), ("render", "truth"), ("compose", "as_name"),
         ("compose", "selection")}
"""Options whose value becomes part of a file or folder name (or selects a variant named like one)."""
PATHS = {("synth", "session"), ("build", "session"), ("build", "asset"), ("evaluate", "asset"), ("evaluate", "truth"),
         ("evaluate", "json"), ("bake", "asset"), ("bake", "motion"), ("bake", "retarget"), ("render", "source"),
         ("render", "out"), ("report", "asset"), ("report", "out"), ("report", "truth"), ("report", "metrics"),
         ("report", "pictures"), ("compose", "asset"), ("validate", "asset"), ("demo", "out"),
         *((stage, "asset") for stage in ("ingest", "markers", "template", "displace", "solve"))}
"""Options that name a file or folder by its path (anywhere the user chooses)."""
OTHER = {"preset", "seed", "morph", "workers", "scheduler", "wait", "force", "method", "robust", "markers", "hold",
         "frames", "chunk", "stitch", "no_normals", "count", "view", "width", "no_markers", "cage", "k", "edit",
         "usdz", "export"}
"""Options that name no file (numbers, choices, flags)."""


def _options() -> set[tuple[str, str]]:
    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {(name, a.dest) for name, sub in commands.choices.items() for a in sub._actions if a.dest != "help"}


def _tree(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*")) if p.name != ".posable.lock"}


def test_every_option_is_classified_as_a_name_a_path_or_neither():
    unclassified = {(c, d) for c, d in _options() if (c, d) not in NAMES | PATHS and d not in OTHER}
    assert unclassified == set(), f"classify these options in this test: {sorted(unclassified)}"
    assert NAMES | PATHS <= _options()


@pytest.mark.parametrize("bad", BAD_NAMES)
def test_the_name_rule_refuses_what_could_leave_a_folder(bad):
    assert name_problem(bad) is not None
    with pytest.raises(InputError, match=r"--take.*is not a name"):
        checked_name(bad, "--take")
    for good in ("arm_05", "take-2", "_x", "A1"):
        assert checked_name(good, "--take") == good
    assert name_problem("take-2", identifier=True) is not None  # a USD prim name has no '-'


@pytest.fixture(scope="module")
def asset_copy(composed_asset, tmp_path_factory) -> Path:
    copy = tmp_path_factory.mktemp("names") / "asset"
    shutil.copytree(composed_asset, copy)
    return copy


def _name_commands(asset: Path, session: Path, out: Path) -> dict[tuple[str, str], list[str]]:
    motion = str(session / "motion" / "reach_wave_twist.bvh")
    return {
        ("bake", "take"): ["bake", str(asset), motion, "--take", "{}"],
        ("render", "take"): ["render", str(asset), "--take", "{}", "--out", str(out / "take.png")],
        ("render", "scan"): ["render", str(session), "--scan", "{}", "--out", str(out / "scan.png")],
        ("render", "truth"): ["render", str(session), "--truth", "{}", "--out", str(out / "truth.png")],
        ("compose", "as_name"): ["compose", str(asset), "--edit", "girth=1.1", "--as", "{}"],
        ("compose", "selection"): ["compose", str(asset), "--selection", "{}"],
    }


def test_every_name_option_refuses_bad_names_before_writing(asset_copy, small_session, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    commands = _name_commands(asset_copy, small_session, out)
    assert set(commands) == NAMES
    before, session_before = _tree(asset_copy), _tree(small_session)
    for key, argv in commands.items():
        option = next(a for a in argv if a.startswith("--") and argv[argv.index(a) + 1] == "{}")
        for bad in ("../../evil", "/tmp/evil", "", "a/b"):
            code = main([bad if a == "{}" else a for a in argv])
            err = capsys.readouterr().err
            assert code == 2, (key, bad, err)
            assert option in err and "is not a name" in err, (key, bad, err)
    assert _tree(asset_copy) == before and _tree(small_session) == session_before
    assert list(out.iterdir()) == [] and not (tmp_path / "evil").exists()


def test_empty_paths_are_refused(asset_copy, small_session, tmp_path, capsys):
    cases = [["synth", ""], ["build", str(small_session), ""], ["render", str(small_session), "--scan", "reference",
                                                                   "--out", ""],
             ["report", str(asset_copy), "--out", ""], ["evaluate", str(asset_copy), "--json", ""], ["demo", ""]]
    for argv in cases:
        assert main(argv) == 2, argv
        assert "empty name" in capsys.readouterr().err, argv


def _someones_folder(tmp_path: Path, name: str) -> Path:
    folder = tmp_path / name
    folder.mkdir()
    (folder / "notes.txt").write_text("a scanning day's notes\n")
    return folder


def test_folder_writing_commands_refuse_someone_elses_folder(asset_copy, small_session, tmp_path, capsys):
    cases = {
        "synth": lambda f: ["synth", str(f), "--preset", "quick"],
        "build": lambda f: ["build", str(small_session), str(f)],
        "report": lambda f: ["report", str(asset_copy), "--out", str(f)],
        "demo": lambda f: ["demo", str(f)],
    }
    for command, argv in cases.items():
        folder = _someones_folder(tmp_path, command)
        assert main(argv(folder)) == 2, command
        err = capsys.readouterr().err
        assert "holds files that are not" in err and "--force" in err, (command, err)
        assert sorted(p.name for p in folder.iterdir()) == ["notes.txt"], command


def test_synth_refuses_a_real_session_and_recognises_its_own(small_session, tmp_path, capsys):
    from pipeline.synth.session import is_virtual_session

    real = tmp_path / "studio"
    shutil.copytree(small_session, real)
    text = (real / "session.toml").read_text()
    (real / "session.toml").write_text(text.replace("[synth]", "[studio]"))
    assert is_virtual_session(small_session) and not is_virtual_session(real)
    assert main(["synth", str(real)]) == 2
    assert "not a virtual session" in capsys.readouterr().err
    assert (real / "session.toml").read_text() == text.replace("[synth]", "[studio]")
    assert checked_output_folder(small_session, is_virtual_session, "a virtual session") == small_session.resolve()
    assert checked_output_folder(real, is_virtual_session, "a virtual session", force=True) == real.resolve()


def test_build_recognises_assets_and_force_writes_anyway(asset_copy, small_session, tmp_path):
    from pipeline.builder import build

    assert is_asset_folder(asset_copy) and not is_asset_folder(small_session)
    folder = _someones_folder(tmp_path, "shared")
    (report,) = build(small_session, folder, stages=("ingest",), force=True)
    assert report.status == "ran" and (folder / "notes.txt").is_file() and is_asset_folder(folder)


def test_files_are_overwritten_only_when_posable_wrote_them(asset_copy, small_session, tmp_path, capsys):
    notes = tmp_path / "picture.png"
    notes.write_text("not a picture of posable's")
    argv = ["render", str(small_session), "--scan", "reference", "--width", "64", "--out", str(notes)]
    assert main(argv) == 2 and "--force" in capsys.readouterr().err
    assert notes.read_text() == "not a picture of posable's"
    assert main([*argv, "--force"]) == 0
    assert main(argv) == 0  # now a picture posable wrote: rewritten without --force
    figures = tmp_path / "figures.json"
    figures.write_text('{"someone": "else"}')
    assert main(["evaluate", str(asset_copy), "--json", str(figures)]) == 2
    assert figures.read_text() == '{"someone": "else"}'


def _session_with_scan_file(small_session: Path, tmp_path: Path, file: str, extra: str = "") -> Path:
    copy = tmp_path / "session"
    shutil.copytree(small_session, copy)
    text = (copy / "session.toml").read_text()
    text = text.replace('file = "scans/arm_05.ply"', f"file = {file!r}".replace("'", '"'), 1)
    (copy / "session.toml").write_text(extra + text)
    return copy


def test_session_files_stay_inside_the_session_unless_allowed(small_session, tmp_path):
    from pipeline.session import load_session

    outside = tmp_path / "elsewhere" / "arm_05.ply"
    outside.parent.mkdir()
    shutil.copy(small_session / "scans" / "arm_05.ply", outside)
    session = _session_with_scan_file(small_session, tmp_path / "a", str(outside))
    with pytest.raises(InputError, match=r"scans\[\d+\]\.file.*relative path inside the session.*allow_outside"):
        load_session(session)
    allowed = _session_with_scan_file(small_session, tmp_path / "b", str(outside), "allow_outside = true\n")
    assert load_session(allowed).scan("arm_05").file == outside.resolve()
    linked = _session_with_scan_file(small_session, tmp_path / "c", "scans/link.ply")
    (linked / "scans" / "link.ply").symlink_to(outside)
    with pytest.raises(InputError, match=r"leaves the session folder.*allow_outside"):
        load_session(linked)
