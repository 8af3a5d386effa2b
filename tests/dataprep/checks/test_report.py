"""`dataprep report`: one self-contained HTML page about a dataset, loaded in a real headless
browser (Debian's chromium driven by Playwright; skipped where either is missing).

The dataset: the ci_tiny job over two synthetic people, a scan whose OBJ is broken, an empty
scan folder, an HDRI that does not decode and a text file in the HDRI folder."""
from __future__ import annotations

import json
import os
import re
from html.parser import HTMLParser
from pathlib import Path

import pytest
from PIL import Image

from dataprep import cli as dataprep_cli
from dataprep.jobs.execute import run_job
from dataprep.jobs.spec import load_job
from dataprep.checks.report import SECTIONS, evenly_spaced, write_report
from dataprep.format.sizes import format_bytes
from dataprep.synth.procedural import write_synth_hdri, write_synth_person

ROOT = Path(__file__).resolve().parents[3]
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("report")
    scans, hdris = root / "scans", root / "hdri"
    write_synth_person(scans / "person_a", seed=0)
    write_synth_person(scans / "person_b", seed=1)
    (scans / "broken").mkdir()
    (scans / "broken" / "broken.obj").write_text("v 0 0 0\nf 1 2 3\n")   # a face of missing vertices
    (scans / "empty").mkdir()                                              # an interrupted download
    write_synth_hdri(hdris / "sky.exr", seed=0)
    (hdris / "bad.exr").write_bytes(b"not an exr")
    (hdris / "notes.txt").write_text("not an HDRI\n")
    for k in range(24):       # a long table (the skipped files): it must show whole, not in a scroll box
        (hdris / f"readme_{k:02d}.txt").write_text("not an HDRI\n")
    out = root / "dataset"
    run_job(load_job(ROOT / "render_jobs" / "ci_tiny.toml"), scans, hdris, out, workers=0, progress=False)
    return out


@pytest.fixture(scope="module")
def manifest(dataset) -> dict:
    return json.loads((dataset / "manifest.json").read_text())


@pytest.fixture(scope="module")
def report(dataset, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("report_html") / "report.html"
    assert dataprep_cli.main(["report", str(dataset), "--out", str(path)]) == 0
    return path


class _Collect(HTMLParser):
    def __init__(self):
        super().__init__()
        self.urls, self.headings, self._in_h2 = [], [], False

    def handle_starttag(self, tag, attrs):
        self.urls += [v for k, v in attrs if k in ("src", "href") and v]
        self._in_h2 = tag == "h2"

    def handle_data(self, data):
        if self._in_h2:
            self.headings.append(data)
            self._in_h2 = False


def test_the_page_is_self_contained_with_every_section(report):
    page = _Collect()
    page.feed(report.read_text())
    assert page.headings == list(SECTIONS)
    assert page.urls and all(url.startswith("data:") for url in page.urls), "a link or image outside the page"
    assert not re.search(r"<script|@import|url\(", report.read_text())


def test_evenly_spaced_keeps_the_ends_and_the_bound():
    assert evenly_spaced(list(range(10)), 3) == [0, 4, 9]     # positions 0, 4.5, 9 rounded half to even
    assert evenly_spaced(list(range(5)), 10) == list(range(5)) and evenly_spaced([1, 2], 0) == []
    assert len(evenly_spaced(list(range(450_000)), 2000)) == 2000


def test_max_decoded_bounds_the_exrs_read_and_the_page_says_so(dataset, manifest, tmp_path):
    stats = write_report(dataset, tmp_path / "r.html", max_decoded=3, thumbnails=2)
    assert stats.examples == manifest["num_examples"] == 4
    keys = [k for s in manifest["shards"] for k in s["examples"]]
    assert [d["key"] for d in stats.decoded] == [keys[0], keys[2], keys[3]]   # positions 0, 1.5, 3
    assert [key for key, _ in stats.thumbnails] == [keys[0], keys[3]]
    assert "Decoded 3 of 4 examples" in (tmp_path / "r.html").read_text()


def test_unreadable_shards_are_listed_not_fatal(dataset, tmp_path, capsys):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(dataset, broken)
    (broken / "shard-000001.tar").write_bytes((broken / "shard-000001.tar").read_bytes()[:20000])
    (broken / "shard-000002.tar").unlink()
    html = tmp_path / "r.html"
    assert dataprep_cli.main(["report", str(broken), "--out", str(html)]) == 0
    assert capsys.readouterr().out.strip().endswith("2 unreadable)")
    page = html.read_text()
    assert "shard-000001.tar: unreadable tar after key &#x27;person_a_v000&#x27;" in page
    assert "shard-000002.tar: listed in the manifest but missing (not read)" in page


def test_a_missing_manifest_exits_2(tmp_path, capsys):
    assert dataprep_cli.main(["report", str(tmp_path), "--out", str(tmp_path / "r.html")]) == 2
    assert capsys.readouterr().err.strip() == f"dataprep: {tmp_path / 'manifest.json'}: missing"


def _table(page, name: str) -> list[list[str]]:
    return page.eval_on_selector(f"#{name}", "t => [...t.tBodies[0].rows].map(r => [...r.cells].map(c => c.innerText))")


@pytest.fixture
def sync_api():
    """Playwright's sync API, or a skip saying what is missing (before any dataset is rendered)."""
    api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
    if not CHROMIUM.is_file():
        pytest.skip(f"no chromium at {CHROMIUM} (apt-get install chromium; scripts/setup.sh does)")
    return api


def test_report_in_a_headless_browser(sync_api, report, manifest, tmp_path):
    screenshot = Path(os.environ.get("REPORT_SCREENSHOT") or tmp_path / "report.png")
    errors, failed, requests = [], [], []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("requestfailed", lambda r: failed.append(f"{r.url}: {r.failure}"))
            page.on("request", lambda r: requests.append(r.url))
            page.goto(report.as_uri(), wait_until="load")

            assert page.locator("h2").all_inner_texts() == list(SECTIONS)
            images = page.eval_on_selector_all("img", "els => els.map(e => [e.alt, e.complete, e.naturalWidth])")
            assert len(images) == 3 + manifest["num_examples"]   # 3 figures, a thumbnail per example (<= 24)
            assert all(complete and width > 0 for _, complete, width in images), images

            summary = dict(_table(page, "summary-table"))
            assert summary["examples (manifest)"] == str(manifest["num_examples"]) == "4"
            assert summary["examples decoded (EXR)"] == "4 of 4"
            scans = {row[0]: row for row in _table(page, "scans")}
            for scan_id in ("person_a", "person_b"):
                expected = sum(k.startswith(scan_id + "_v") for s in manifest["shards"] for k in s["examples"])
                assert scans[scan_id][2] == str(expected) == "2" and scans[scan_id][3] == "ok"
            failure = next(f for f in manifest["failures"] if f["scan_id"] == "broken")
            assert failure["reason"] in page.inner_text("#failed") and scans["broken"][2] == "0"
            assert scans["broken"][3] == f"failed: {failure['reason']}"
            for hdri in [f for f in manifest["failures"] if f.get("hdri")]:   # HDRIs refused before planning
                assert ["hdri", hdri["hdri"], hdri["path"], hdri["reason"], "0"] in _table(page, "failed")
            for skipped in manifest["inputs"].get("skipped", []):
                assert [skipped["kind"], skipped["path"], skipped["reason"]] in _table(page, "skipped")
            shards = _table(page, "shard-table")
            assert [[s["name"], str(s["count"]), format_bytes(s["bytes"])] for s in manifest["shards"]] == \
                [r[:3] for r in shards]
            assert summary["size"] == format_bytes(sum(s["bytes"] for s in manifest["shards"]))
            # Every section whole: no element clips its content (a scrolling box would hide rows
            # from a full-page screenshot or a print), and the screenshot is the page's height.
            clipped = page.evaluate("""() => [...document.querySelectorAll('body *')]
                .filter(e => e.scrollHeight > e.clientHeight + 1 && getComputedStyle(e).overflowY !== 'visible')
                .map(e => e.tagName + '#' + e.id)""")
            assert clipped == []
            page_height = page.evaluate("document.documentElement.scrollHeight")
            assert _table(page, "hdris") == [["sky", "sky.exr", "4"]]
            assert dict(_table(page, "versions")) == {k: str(v) for k, v in manifest["software"].items()}

            screenshot.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(screenshot), full_page=True)
            with Image.open(screenshot) as shot:
                assert shot.height == page_height
        finally:
            browser.close()
    assert errors == [] and failed == []
    assert all(url.startswith(("file:", "data:")) for url in requests), requests
    print(f"screenshot: {screenshot}")
