"""`facepetsc report`: one self-contained HTML file; its landmark table equals the CSV,
read from the file and from the DOM of a real headless browser (Debian's chromium)."""
import csv
import html.parser
import io
import os
import shutil
import subprocess

import cv2
import numpy as np
import pytest
import synthetic_face as sf

from facepetsc import cli
from facepetsc.outputs import landmarks as lm

SIZE = "750x500"          # small pictures: the tests check the structure, the demo the looks
BROWSER = next((shutil.which(b) for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None)


class Tables(html.parser.HTMLParser):
    """{table id: [[cell text]]} and the src of every <img>."""

    def __init__(self):
        super().__init__()
        self.tables, self.images, self._id, self._row, self._cell = {}, [], None, None, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self._id = a.get("id")
            self.tables[self._id] = []
        elif tag == "tr" and self._id is not None:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = ""
        elif tag == "img":
            self.images.append(a.get("src", ""))

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append(self._cell.strip())
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self.tables[self._id].append(self._row)
            self._row = None
        elif tag == "table":
            self._id = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data


def parse(text):
    p = Tables()
    p.feed(text)
    return p


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    folder = tmp_path_factory.mktemp("report")
    result, reference = str(folder / "face.h5"), str(folder / "volume.h5")
    sf.write_face_result(result, soft_ratio=0.9, bone=True, plan_name="chin forward 8 mm")
    sf.write_face_result(reference, soft_ratio=0.7, model="volume", with_skull=False, dh=0.4, dl=1.0,
                         volume_field=True)
    out = str(folder / "report.html")
    assert cli.main(["report", result, "--out", out, "--reference", reference, "--size", SIZE]) == 0
    csv_path = str(folder / "landmarks.csv")
    assert cli.main(["landmarks", result, "--csv", "--out", csv_path]) == 0
    return dict(result=result, reference=reference, html=out, csv=csv_path, folder=folder)


def _csv_rows(path):
    with open(path) as f:
        return list(csv.reader(f))


def test_report_is_self_contained_with_the_sections(case):
    text = open(case["html"]).read()
    p = parse(text)
    assert len(p.images) >= 3 and all(src.startswith("data:image/png;base64,") for src in p.images)
    assert "http://" not in text and "https://" not in text and "file:" not in text
    assert "chin forward 8 mm" in text and "mandible: translate" in text
    assert {"landmarks", "comparison", "summary", "steps"} <= set(p.tables)
    summary = dict(p.tables["summary"][1:])
    assert summary["model kind"] == "surface" and "free region" in summary
    comparison = {row[0]: row for row in p.tables["comparison"][1:]}
    # the reference follows 0.7 instead of 0.9: 1.6 mm apart on the chin's midline
    assert abs(float(comparison["chin"][4]) - 1.6) < 0.05


def test_report_landmark_table_equals_the_csv(case):
    table = parse(open(case["html"]).read()).tables["landmarks"]
    assert table == _csv_rows(case["csv"])


def test_report_of_a_volume_result_has_the_slice(case):
    out = str(case["folder"] / "volume.html")
    assert cli.main(["report", case["reference"], "--out", out, "--size", SIZE]) == 0
    p = parse(open(out).read())
    assert dict(p.tables["summary"][1:])["model kind"] == "volume"
    assert "mid-sagittal slice" in open(out).read() or len(p.images) == 3


def test_volume_slice_equals_the_field(case):
    from facepetsc.outputs import profile
    fr = sf.frame()
    ant, sup, lat = fr
    skin, _, _ = sf.face_mesh(fr)
    a_range = (float((skin @ ant).min()), float((skin @ ant).max()))
    h_range = (float((skin @ sup).min()), float((skin @ sup).max()))
    sl, reason = profile.volume_slice(case["reference"], fr, 100.0, a_range, h_range, step_mm=1.0)
    assert reason is None
    A, H, value = sl
    world = (A[..., None] * ant + H[..., None] * sup + 100.0 * lat).reshape(-1, 3)
    expected = sf.volume_field(world, fr) @ ant
    ok = np.isfinite(value.ravel())
    assert ok.mean() > 0.9
    assert np.abs(value.ravel()[ok] - expected[ok]).max() <= 0.1 + 1e-6      # nearest node: 1 mm x 0.1 mm/mm


def test_report_without_reference_and_bad_input(case, capsys):
    out = str(case["folder"] / "plain.html")
    assert cli.main(["report", case["result"], "--out", out, "--size", SIZE]) == 0
    p = parse(open(out).read())
    assert "comparison" not in p.tables and "landmarks" in p.tables
    bad = str(case["folder"] / "bad.html")
    assert cli.main(["report", str(case["folder"] / "missing.h5"), "--out", bad]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not os.path.exists(bad)


@pytest.mark.skipif(BROWSER is None, reason="no headless browser installed (apt-get install chromium)")
def test_report_in_a_headless_browser(case):
    """The browser's own DOM holds the same landmark table; the screenshot is not blank."""
    flags = [BROWSER, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
             f"--user-data-dir={case['folder'] / 'chromium-profile'}"]
    url = "file://" + os.path.abspath(case["html"])
    env = dict(os.environ, HOME=str(case["folder"]))
    dom = subprocess.run(flags + ["--dump-dom", url], capture_output=True, text=True, timeout=120, env=env)
    assert dom.returncode == 0, dom.stderr[-2000:]
    p = parse(dom.stdout)
    assert p.tables["landmarks"] == _csv_rows(case["csv"])
    shot = str(case["folder"] / "report.png")
    run = subprocess.run(flags + ["--window-size=1400,2600", f"--screenshot={shot}", url],
                         capture_output=True, text=True, timeout=120, env=env)
    assert run.returncode == 0 and os.path.exists(shot), run.stderr[-2000:]
    img = cv2.imread(shot)
    assert img.shape[:2] == (2600, 1400)
    # text, tables and pictures drawn: many non-white pixels, some of them in colour (the maps)
    inked = (img.min(axis=2) < 200).mean()
    colourful = (np.ptp(img.astype(int), axis=2) > 40).mean()
    assert inked > 0.02 and colourful > 0.005, (inked, colourful)     # a blank page: 0 and 0


def test_landmark_csv_matches_the_rows(case):
    rows, _ = lm.result_landmarks(case["result"])
    assert _csv_rows(case["csv"])[1:] == lm.table_cells(rows)
    assert list(csv.reader(io.StringIO(lm.csv_text(rows))))[0] == list(lm.CSV_COLUMNS)
