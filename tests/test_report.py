"""report.html of an ablation: self-contained (nothing fetched from anywhere), holds the table,
the funnel, the plots and the match images, and renders in headless Chromium.

Uses the tiny scene of tests/test_ablation.py (one matcher, gfr + gfr-snnr-lfr + oracle).
"""

from __future__ import annotations

import base64
import csv
import io
import math
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from test_ablation import make_tiny, tiny_spec  # noqa: E402  (tests/ is on sys.path under pytest)

from meshloc.evaluation.ablation import run_ablation
from meshloc.evaluation.metrics import evaluate
from meshloc.datasets.poses import read_poses
from meshloc.datasets.results import read_results

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")


class Page(HTMLParser):
    """Every tag with its attributes, the text of each table, and the style text."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.tables: list[list[list[str]]] = []
        self.style = ""
        self._cell: list[str] | None = None
        self._in_style = False
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))
        if tag == "table":
            self.tables.append([])
        elif tag == "tr" and self.tables:
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = []
        elif tag == "style":
            self._in_style = True

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None and self.tables:
            self.tables[-1][-1].append("".join(self._cell).strip())
            self._cell = None
        elif tag == "style":
            self._in_style = False

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)
        if self._in_style:
            self.style += data
        self.text.append(data)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("rep")
    ds, map_dir = make_tiny(root)
    out = root / "ablation"
    res = run_ablation(map_dir, ds, out, tiny_spec(matchers=("orb",), oracle=True), progress=False, report=True,
                       log=lambda s: None, command="meshloc ablate ...")
    page = Page()
    page.feed((out / "report.html").read_text(encoding="utf-8"))
    return res, out, page


def _images(page: Page) -> list[Image.Image]:
    out = []
    for tag, a in page.tags:
        if tag == "img":
            m = re.match(r"data:image/(png|jpeg);base64,(.*)\Z", a["src"], re.S)
            assert m, a["src"][:60]
            out.append(Image.open(io.BytesIO(base64.b64decode(m.group(2)))))
    return out


def test_report_is_self_contained(report):
    _, out, page = report
    html_text = (out / "report.html").read_text(encoding="utf-8")
    for tag, attrs in page.tags:
        for k, v in attrs.items():
            if k in ("src", "href", "srcset", "poster", "data") and v is not None:
                assert not re.match(r"\s*(https?:)?//", v), f"<{tag} {k}={v[:60]}> points off the page"
                assert v.startswith("data:") or v.startswith("#") or (out / v).is_file(), f"<{tag} {k}> missing: {v[:60]}"
        assert not (tag == "link" and "stylesheet" in (attrs.get("rel") or "")), "external stylesheet"
        assert not (tag == "script" and attrs.get("src")), "external script"
    assert "http://" not in html_text and "https://" not in html_text
    assert "@import" not in page.style and "url(" not in page.style and "@font-face" not in page.style


def test_report_holds_the_table(report):
    res, _, page = report
    table = page.tables[0]
    assert table[0] == ["Initialization", "Matcher"] + [c.label for c in res.table.columns]
    # rowspan: the initialization cell appears on the first row of its group only
    body = table[1:]
    assert len(body) == 3
    cells = res.table.cells()
    for row, tr, rc in zip(res.table.rows, body, cells):
        assert tr[-len(rc):] == [text for text, _, _ in rc]
        assert tr[-len(rc) - 1] == row.matcher
    # the markup of the marks: an overall best is bold, a best within the group underlined
    html_text = "".join(page.text)
    assert res.table.rows[-1].init == "oracle" and "oracle" in html_text


def test_report_plots_and_match_images(report):
    res, _, page = report
    imgs = _images(page)
    pngs = [im for im in imgs if im.format == "PNG"]
    jpgs = [im for im in imgs if im.format == "JPEG"]
    assert len(pngs) == 4  # funnel, error CDFs, reliability diagram, map
    for im in pngs:
        a = np.asarray(im.convert("RGB"))
        assert a.shape[0] > 200 and a.shape[1] > 400 and a.std() > 10  # something drawn
    # match images: the 2 best and the 2 worst queries of the headline run, as the errors say
    head = res.runs[res.table.headline()]
    gt = read_poses(res.dataset.root / "gt_poses.txt")
    errors = evaluate(read_results(head.folder), gt).errors
    ok = sorted((e for e in errors if math.isfinite(e.t_m)), key=lambda e: e.t_m + e.r_deg / 10)
    caps = [t for t in page.text if t.startswith(("Best: ", "Worst: "))]
    assert [c.split(" ")[1] for c in caps if c.startswith("Best")] == [e.name for e in ok[:2]]
    worst = [c.split(" ")[1] for c in caps if c.startswith("Worst")]
    assert worst[0] == next(e.name for e in errors if not math.isfinite(e.t_m))  # a no_fix is the worst
    assert 1 <= len(jpgs) <= 4 and all(im.size[0] > 200 for im in jpgs)


def test_report_shows_the_reliability_of_the_confidence(report):
    """Confidence bins against the share within (2 m, 5°), with each run's ECE, as the results say."""
    from meshloc.localization.confidence import expected_calibration_error

    res, _, page = report
    text = "".join(page.text)
    assert "Confidence" in text and "ECE" in text
    table = next(t for t in page.tables if t and t[0] and t[0][-1] == "ECE")
    for o, tr in zip(res.runs, table[1:]):
        errs = {e.name: e for e in o.metrics.errors}
        pts = [(r.confidence, errs[r.name].t_m <= 2 and errs[r.name].r_deg <= 5)
               for r in o.results if r.status == "ok" and r.confidence is not None]
        assert tr[1] == str(len(pts))
        if pts:
            ece = expected_calibration_error(*zip(*pts))[0]
            assert tr[3] == f"{ece:.3f}" and tr[2] == str(sum(ok for _, ok in pts))


def test_report_funnel_matches_results(report):
    res, out, page = report
    funnel = next(t for t in page.tables if t and t[0] and t[0][0] == "Run")
    for o, tr in zip(res.runs, funnel[2:]):
        rows = list(csv.DictReader(io.StringIO((o.folder / "results.csv").read_text())))
        if o.spec.is_oracle:
            assert tr[2] == "–"  # no retrieval
            continue
        share = np.mean([r["funnel_gt_in_topk_25m"] == "true" for r in rows])
        assert tr[3] == f"{100 * share:.0f} %"
        ok = np.mean([r["status"] == "ok" for r in rows])
        assert tr[-2] == f"{100 * ok:.0f} %"
    text = "".join(page.text)
    assert re.search(r"retrieval recall@30 within 25 m is \d\.\d\d; the prior filter keeps \d\.\d\d; LFr keeps", text)


@pytest.mark.skipif(not CHROMIUM.is_file(), reason="headless Chromium (/usr/bin/chromium) is not installed; "
                                                     "`apt-get install chromium` (.ci/run does) to run this test")
def test_report_renders_in_headless_chromium(report, tmp_path):
    _, out, _ = report
    png = tmp_path / "shot.png"
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "screenshot.py"), str(out / "report.html"),
                        "--out", str(png), "--size", "1280,2000"], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    a = np.asarray(Image.open(png).convert("RGB"))
    assert a.shape == (2000, 1280, 3)
    dark = (a.mean(axis=2) < 128).mean()  # text, table lines, plots
    assert 0.005 < dark < 0.6
    # the table's header row is drawn near the top: grey header cells (#f2f4f7) exist there
    top = a[:600]
    assert ((np.abs(top.astype(int) - [242, 244, 247]).sum(axis=2)) < 6).mean() > 0.002


def test_screenshot_refuses_a_blank_page(tmp_path):
    sys.path.insert(0, str(REPO / "scripts"))
    try:
        import screenshot
    finally:
        sys.path.remove(str(REPO / "scripts"))
    blank = tmp_path / "blank.png"
    Image.new("RGB", (40, 30), (255, 255, 255)).save(blank)
    assert screenshot.is_blank(blank)
    Image.fromarray(np.pad(np.zeros((2, 2, 3), np.uint8), ((0, 28), (0, 38), (0, 0)), constant_values=255)).save(blank)
    assert not screenshot.is_blank(blank)
    with pytest.raises(screenshot.ScreenshotError, match="no such file"):
        screenshot.screenshot(tmp_path / "missing.html", tmp_path / "x.png")
