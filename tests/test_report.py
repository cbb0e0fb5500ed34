"""``posable report``: the static HTML page, opened in headless Chromium (every picture loads, the tables are there),
escaped, without network resources, and readable when stages have not run."""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from pipeline.pictures.report import write_report

pytestmark = pytest.mark.slow  # one asset built through compose, measured and drawn

SCANS = ("arm_05", "shoulder_03", "torso_04")
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--hide-scrollbars", "--virtual-time-budget=10000")
"""Without the background-networking flags Chromium tries (refused) connections of its own."""
PICTURES = ("subject.png", "reference_scan.png", "scans.png", "cage.png", "displacement_arm_05.png",
            "body_blend_weights.png", "body_interpolation.png", "body_error.png", "body_edits.png")
"""What a virtual session's asset through compose shows (Fig. 2c, 3, 5, 6, 7, 8 and the error heat map)."""
SECTIONS = ("summary", "markers", "solve", "template", "displacement", "interpolation", "pictures")

PROBE = """<script>
window.addEventListener("load", () => {
  const images = [...document.images].map(i => ({src: i.getAttribute("src"), ok: i.complete && i.naturalWidth > 0,
                                                  width: i.naturalWidth}));
  const tables = [...document.querySelectorAll("section")].map(s => ({id: s.id,
                                                                      tables: s.querySelectorAll("table").length}));
  const out = document.createElement("pre");
  out.id = "posable-probe";
  out.textContent = JSON.stringify({images, tables, errors: document.querySelectorAll(".error").length});
  document.body.appendChild(out);
});
</script>"""
"""Appended to a copy of the page beside it: writes each image's load state and the tables into the DOM, which
``--dump-dom`` prints after the load event. It fetches nothing."""


def chromium() -> str:
    found = shutil.which("chromium") or next((p for p in ("/usr/bin/chromium",) if Path(p).is_file()), None)
    if found is None:
        pytest.skip("Debian's chromium is not installed (make test installs it: apt-get install chromium)")
    return found


def _run_chromium(args: list[str], profile: Path) -> subprocess.CompletedProcess[str]:
    profile.mkdir(parents=True, exist_ok=True)
    return subprocess.run([chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args], capture_output=True,
                          text=True, timeout=180, check=False)


def probe_page(index: Path, profile: Path) -> dict:
    """Open ``index`` in headless Chromium: ``{images: [{src, ok, width}], tables: [{id, tables}], errors}``."""
    copy = index.with_name(".probe-" + index.name)
    copy.write_text(index.read_text().replace("</body>", PROBE + "\n</body>"))
    try:
        done = _run_chromium(["--dump-dom", copy.as_uri()], profile)
    finally:
        copy.unlink()
    match = re.search(r'<pre id="posable-probe">(.*?)</pre>', done.stdout, re.S)
    assert match, f"chromium printed no probe (exit {done.returncode}): {done.stderr[-2000:]}"
    return json.loads(html.unescape(match.group(1)))


def assert_page_loads(index: Path, profile: Path, pictures: tuple[str, ...] = PICTURES) -> dict:
    """Every <img> loaded (naturalWidth > 0), every expected picture is among them, every section has a table."""
    result = probe_page(index, profile)
    broken = [i["src"] for i in result["images"] if not i["ok"]]
    assert not broken, f"images that did not load: {broken}"
    shown = {Path(i["src"]).name for i in result["images"]}
    assert set(pictures) <= shown, f"pictures missing from the page: {sorted(set(pictures) - shown)}"
    tables = {s["id"]: s["tables"] for s in result["tables"]}
    assert [s["id"] for s in result["tables"]] == list(SECTIONS)
    assert all(tables[s] > 0 for s in SECTIONS if s != "pictures"), tables
    assert result["errors"] == 0, "a section or picture reports an error"
    return result


def screenshot(index: Path, png: Path, profile: Path, size: tuple[int, int] = (1280, 2400)) -> Path:
    done = _run_chromium([f"--window-size={size[0]},{size[1]}", f"--screenshot={png}", index.as_uri()], profile)
    assert png.is_file() and png.stat().st_size > 10_000, f"no screenshot (exit {done.returncode}): {done.stderr}"
    return png


@pytest.fixture(scope="module")
def built(composed_asset: Path) -> Path:
    return composed_asset.parent


@pytest.fixture(scope="module")
def report(built: Path) -> Path:
    """The report as ``posable report ASSET --out DIR`` writes it: the truth found, measured and drawn here."""
    return write_report(built / "asset", built / "report")


def _html(index: Path) -> str:
    return index.read_text(encoding="utf-8")


def test_the_report_opens_in_chromium_with_every_picture_and_table(report: Path, tmp_path: Path) -> None:
    result = assert_page_loads(report, tmp_path / "profile")
    assert all(i["width"] > 100 for i in result["images"])
    shot = screenshot(report, tmp_path / "report.png", tmp_path / "profile")
    import OpenImageIO as oiio

    pixels = np.asarray(oiio.ImageBuf(str(shot)).get_pixels(oiio.UINT8))
    assert pixels.shape[:2] == (2400, 1280) and pixels.std() > 10  # something drawn, not a blank page


def test_a_broken_or_missing_picture_fails_the_check(report: Path, tmp_path: Path) -> None:
    copy = tmp_path / "report"
    shutil.copytree(report.parent, copy)
    (copy / "pictures" / "cage.png").write_bytes(b"\x89PNG\r\n\x1a\n not a picture")
    with pytest.raises(AssertionError, match=r"did not load: \['pictures/cage.png'\]"):
        assert_page_loads(copy / "index.html", tmp_path / "profile")
    shutil.copyfile(report.parent / "pictures" / "cage.png", copy / "pictures" / "cage.png")
    (copy / "pictures" / "body_edits.png").unlink()
    with pytest.raises(AssertionError, match=r"did not load: \['pictures/body_edits.png'\]"):
        assert_page_loads(copy / "index.html", tmp_path / "profile")


def test_the_page_is_static_and_its_links_resolve(report: Path) -> None:
    page = _html(report)
    assert "<script" not in page.lower() and "@import" not in page and "url(" not in page
    assert "<link" not in page.lower() and "@font-face" not in page
    refs = re.findall(r'(?:src|href)="([^"]*)"', page)
    assert refs and not [r for r in refs if re.match(r"[a-z]+:|//", r)], "absolute or network references"
    files = [r for r in refs if not r.startswith("#")]
    for ref in files:
        from urllib.parse import unquote

        assert (report.parent / unquote(html.unescape(ref))).exists(), ref
    assert any(r.endswith("/asset.usda") for r in files)
    assert {Path(r).name for r in re.findall(r'<img src="([^"]*)"', page)} >= set(PICTURES)
    for figure in ("Fig. 2c", "Fig. 3", "Fig. 5", "Fig. 6", "Fig. 7", "Fig. 8"):
        assert figure in page
    for table in ("dots per scan", "marker residual per scan", "coverage per scan", "held-out poses per region",
                  "skin blend weights on the next joints"):
        assert table in page
    for method in ("template", "static", "nearest", "knn", "rbf"):
        assert f"<td>{method}</td>" in page


def test_every_string_is_escaped(built: Path, report: Path, tmp_path: Path) -> None:
    hostile = '<img src=x onerror="alert(1)">&'
    metrics = {"markers": {"recall": 1.0, "precision": 1.0, "position_error_mm": {"mean": 0.5, "p95": 1.0},
                           "label_accuracy": 1.0, "doubtful": 0, "labelled": 1, "unlabelled": 0, "wrong_labels": 0,
                           "per_scan": {}},
               "interpolation": {"methods": {hostile: {"mean_mm": 1.0, "p95_mm": 2.0, "max_mm": 3.0}},
                                 "per_pose": {hostile: {"knn": 1.0}}, "poses": 1, "ik_rms_mm": 1.0}}
    index = write_report(built / "asset", tmp_path / "out", metrics=metrics, pictures_dir=report.parent / "pictures")
    page = _html(index)
    assert hostile not in page and html.escape(hostile) in page
    assert "onerror" not in re.sub(r"&lt;.*?&gt;", "", page)


def test_stages_not_run_read_not_run(built: Path, tmp_path: Path) -> None:
    asset = tmp_path / "asset"
    asset.mkdir()
    shutil.copy(built / "asset" / "posable.json", asset)
    shutil.copytree(built / "asset" / "scans", asset / "scans")  # ingest and markers only
    index = write_report(asset, tmp_path / "out", metrics={}, pictures_dir=tmp_path / "no-pictures")
    page = _html(index)
    for key in ("solve", "template", "displacement", "interpolation"):
        section = re.search(rf'<section id="{key}">(.*?)</section>', page, re.S).group(1)
        assert 'class="notrun">not run' in section, key
    assert 'class="error"' not in page
    assert "<img" not in page and "asset.usda not written yet" in page
    assert "dots per scan" in page  # the stages that ran still have their tables
    result = probe_page(index, tmp_path / "profile")
    assert result["images"] == [] and result["errors"] == 0
