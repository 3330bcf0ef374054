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
    assert "chin forward 8 mm" in text
    assert "<b>mandible</b>: advance 8.0 mm" in text and "(as written in the plan: translate (0, -8, 0) mm)" in text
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


# ---------------------------------------------------------------- the report, read by a surgeon

def _h1(text):
    import re
    inner = re.search(r"<h1>(.*?)</h1>", text, re.S).group(1)
    return html.unescape(re.sub(r"<[^>]+>", "", inner))


def _report(path, out, *extra, pictures=True):
    """The report's text, through the command (or, for the text alone, build_report without pictures)."""
    if pictures:
        assert cli.main(["report", str(path), "--out", str(out), "--size", SIZE, *extra]) == 0
    else:
        from facepetsc.outputs.report import build_report
        build_report(str(path), str(out), pictures=False)
    return open(out).read()


def test_report_shows_the_plans_whole_title(tmp_path):
    """Colons and semicolons do not end the title; its first sentence does."""
    title = "Genioplasty: chin 4 mm forward; turned 8 degrees: test case"
    result = tmp_path / "r.h5"
    sf.write_face_result(str(result), plan_name=f"{title}. The rest of the comment describes the plan.")
    text = _report(result, tmp_path / "r.html")
    assert _h1(text) == f"Predicted face: {title}"
    assert f"<title>facepetsc report: {html.escape(title)}</title>" in text
    assert "The rest of the comment describes the plan." in text          # the description, below


def test_report_lists_the_petsc_options_one_per_row(tmp_path):
    import json
    options = {f"facepetsc_check_{k}": str(10.0 ** -k) for k in range(8)}
    options.update({"ksp_type": "preonly", "pc_type": "cholesky", "pc_factor_mat_solver_type": "mumps",
                    "mat_mumps_icntl_7": "2"})
    result = tmp_path / "r.h5"
    sf.write_plan_result(str(result), BIMAX_SEGMENTS, root={"petsc_options": json.dumps(options)})
    p = parse(_report(result, tmp_path / "r.html", pictures=False))
    table = p.tables["petsc_options"]
    assert table[0] == ["option", "value"]
    assert table[1:] == [[f"-{k}", v] for k, v in sorted(options.items())]
    summary = dict(p.tables["summary"][1:])
    assert "ksp_type" not in summary["PETSc options"]               # not one long JSON line
    assert max(len(c) for row in p.tables["summary"] + table for c in row) < 60


BIMAX_SEGMENTS = """
[[segment]]
name = "maxilla"
box_min_mm = [0.0, 0.0, 128.0]
box_max_mm = [300.0, 300.0, 140.5]
translation_mm = [0.0, -5.0, -2.0]       # 5 mm forward and 2 mm up (z grows towards the neck)
[[segment]]
name = "mandible"
box_min_mm = [0.0, 0.0, 140.5]
box_max_mm = [300.0, 300.0, 300.0]
translation_mm = [0.0, 3.0, 0.0]         # 3 mm back
[[segment]]
name = "chin"
box_min_mm = [0.0, 0.0, 400.0]
box_max_mm = [300.0, 300.0, 500.0]
rotation_deg = 8.0
rotation_axis = [1.0, 0.0, 0.0]
rotation_center_mm = [100.0, 135.0, 160.0]
"""


def test_report_says_the_plan_in_the_patients_terms(tmp_path):
    result = tmp_path / "r.h5"
    sf.write_plan_result(str(result), BIMAX_SEGMENTS, plan_name="bimaxillary")
    text = _report(result, tmp_path / "r.html", pictures=False)
    assert "<b>maxilla</b>: advance 5.0 mm, impact 2.0 mm (up)" in text
    assert "(as written in the plan: translate (0, -5, -2) mm)" in text
    assert "<b>mandible</b>: set back 3.0 mm" in text
    assert "<b>chin</b>: rotate 8.0° counter-clockwise in profile" in text
    assert "rotate 8° about axis (1, 0, 0) through (100, 135, 160) mm" in text


FRAMES = {"npz": ((0.0, -1.0, 0.0), (0.0, 0.0, -1.0)), "LPS": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
          "tilted": ((0.6, -0.8, 0.0), (0.0, 0.0, 1.0))}


@pytest.mark.parametrize("name", list(FRAMES))
def test_patient_terms_follow_the_frame_and_the_profile_picture(name):
    """Each phrase says what the segment's transform does in the file's frame, and a
    counter-clockwise rotation in profile is counter-clockwise on the profile panel
    (render's camera: outputs/views.frame_axes)."""
    from facepetsc.outputs.plan_terms import patient_terms
    from facepetsc.outputs.views import frame_axes
    from facepetsc.solvers.plan import parse_plan
    fr = sf.frame(*FRAMES[name])
    ant, sup, lat = fr

    def seg(name="chin", t=(0.0, 0.0, 0.0), axis=(1.0, 0.0, 0.0), deg=0.0):
        text = (f'[[segment]]\nname = "{name}"\nbox_min_mm = [0, 0, 0]\ntranslation_mm = {list(map(float, t))}\n'
                f"rotation_deg = {deg}\nrotation_axis = {list(map(float, axis))}\nrotation_center_mm = [0, 0, 0]\n")
        return parse_plan(text).segments[0]

    assert patient_terms(seg(t=8 * ant), fr) == ["advance 8.0 mm"]
    assert patient_terms(seg(t=-3 * ant), fr) == ["set back 3.0 mm"]
    assert patient_terms(seg("maxilla", t=2 * sup), fr) == ["impact 2.0 mm (up)"]
    assert patient_terms(seg("maxilla", t=-2 * sup), fr) == ["down-graft 2.0 mm (down)"]
    assert patient_terms(seg(t=-2 * sup), fr) == ["down 2.0 mm"]
    assert patient_terms(seg(t=1.5 * lat), fr) == ["shift 1.5 mm to the patient's right"]
    assert patient_terms(seg(), fr) == ["no move"]
    direction, up = frame_axes(fr, "profile")
    right = np.cross(-direction, up)                      # the profile panel's screen x
    for sign in (1.0, -1.0):
        s = seg(axis=sign * lat, deg=8.0)
        (phrase,) = patient_terms(s, fr)
        front, below = s.transform(np.array([10.0 * ant, -10.0 * sup]))
        # on the screen: (x, y) = (right, up) components; counter-clockwise = positive cross product
        p0 = np.array([[10.0 * ant @ right, 10.0 * ant @ up], [-10.0 * sup @ right, -10.0 * sup @ up]])
        p1 = np.array([[front @ right, front @ up], [below @ right, below @ up]])
        turn = np.cross(p0, p1)
        ccw = bool(np.all(turn > 0))
        assert np.all(np.sign(turn) == np.sign(turn[0]))
        assert phrase.startswith("rotate 8.0° " + ("counter-clockwise" if ccw else "clockwise") + " in profile")
        assert ccw == (sign > 0) and ((front - 10.0 * ant) @ sup > 0) == ccw and ((below + 10.0 * sup) @ ant > 0) == ccw
        s = seg(axis=sign * ant, deg=5.0)                 # roll: the patient's right side moves down or up
        side = "right" if ((s.transform((20.0 * lat)[None])[0] - 20.0 * lat) @ sup < 0) else "left"
        assert patient_terms(s, fr) == [f"roll 5.0° (the patient's {side} side down)"]
        s = seg(axis=sign * sup, deg=5.0)                 # yaw: the front turns to one side
        side = "left" if ((s.transform((20.0 * ant)[None])[0] - 20.0 * ant) @ lat < 0) else "right"
        assert patient_terms(s, fr) == [f"turn 5.0° (the front towards the patient's {side})"]


def test_report_says_what_the_figures_are(case, tmp_path):
    """A prediction with its stated accuracy against the volumetric reference (the figures
    docs/surgery.md states for the calibrated default), not a guarantee."""
    import re

    from facepetsc.outputs.report import ACCURACY
    docs = open(os.path.join(os.path.dirname(__file__), "..", "docs", "surgery.md")).read()
    row = re.search(r"\| 0\.75, 5e-4, 0\.1 with the tissue columns, ν 0\.45 \(\*\*default\*\*, capsule chart[^|]*\) \| "
                    r"\*\*([0-9.]+) mm\*\* \| \*\*([0-9.]+) mm\*\* \|", docs)
    assert row, "docs/surgery.md: the calibration table's default row moved; update outputs/report.py ACCURACY"
    assert (float(row.group(1)), float(row.group(2))) == (ACCURACY["lower_mm"], ACCURACY["upper_mm"])
    result = tmp_path / "tissue.h5"
    sf.write_plan_result(str(result), BIMAX_SEGMENTS)              # spring_model "tissue"
    for path, kind in ((result, "tissue"), (case["result"], "coupled"), (case["reference"], "volume")):
        text = _report(path, tmp_path / f"{kind}.html", pictures=False)
        note = html.unescape(re.search(r'<p id="accuracy"[^>]*>(.*?)</p>', text, re.S).group(1))
        assert "prediction" in note and "not a guarantee" in note and "post-operative" in note, note
        if kind == "volume":
            assert "volumetric reference itself" in note
        else:
            assert f"{ACCURACY['lower_mm']:.2f} mm" in note and f"{ACCURACY['upper_mm']:.2f} mm" in note
            assert "docs/surgery.md" in note and "volumetric reference" in note
            assert ("'coupled' spring model" in note) == (kind == "coupled")


def test_report_draws_the_profile_once_and_logs_one_line(case, tmp_path, rank0, capsys, monkeypatch):
    from facepetsc.outputs import profile, render
    calls = {"render": 0, "profile": 0}
    real_render, real_profile = render.render_result, profile.draw_profile

    def counted(key, real):
        def f(*a, **k):
            calls[key] += 1
            return real(*a, **k)
        return f

    monkeypatch.setattr(render, "render_result", counted("render", real_render))
    monkeypatch.setattr(profile, "draw_profile", counted("profile", real_profile))
    out = tmp_path / "report.html"
    capsys.readouterr()
    _report(case["result"], out)
    err = capsys.readouterr().err.splitlines()
    assert err == [f"outputs.report: wrote {out}"], err
    assert calls == {"render": 1, "profile": 1}
    assert len(parse(open(out).read()).images) == 2                   # prediction and profile


def test_case_label_and_nothing_from_the_scan_names_the_patient(tmp_path):
    """A DICOM scan whose headers and folder name the patient: the report names neither,
    unless --case-label gives a label."""
    import re

    import pydicom
    from ct_inputs import phantom_affine
    from petsc4py import PETSc

    from facepetsc.preprocess.dicom import write_dicom
    from facepetsc.preprocess.phantom import Phantom
    from facepetsc.solvers.surface.simulate import run_simulation
    folder = tmp_path / "Doe_Jane_MRN4711"
    folder.mkdir()
    ph = Phantom((40, 80, 80), (2.0, 1.0, 1.0))
    write_dicom(folder / "ct", ph.volume(), phantom_affine((2.0, 1.0, 1.0)))
    tags = {"PatientName": "Doe^Jane", "PatientID": "MRN4711", "PatientBirthDate": "19700101",
            "InstitutionName": "Saint Example Hospital", "ReferringPhysicianName": "House^Gregory"}
    for f in sorted((folder / "ct").iterdir()):
        ds = pydicom.dcmread(f)
        for key, value in tags.items():
            setattr(ds, key, value)
        ds.save_as(f)
    model = folder / "model.h5"
    assert cli.main(["preprocess", str(folder / "ct"), "--out", str(model), "--triangles", "1200", "-q"]) == 0
    plan = folder / "plan.toml"
    plan.write_text("# Jaw forward 4 mm.\n[[segment]]\nname = \"jaw\"\nbox_min_mm = [-1000.0, -1000.0, -1000.0]\n"
                    "box_max_mm = [1000.0, 1000.0, 1000.0]\n"
                    "halfspaces = [{point_mm = [0.0, 0.0, %g], normal = [0.0, 0.0, -1.0]}]\n"
                    "translation_mm = [0.0, -4.0, 0.0]\n[boundary]\nmode = \"auto\"\nmargin_mm = 10.0\n"
                    "[loading]\nsteps = 1\nspring_model = \"coupled\"\n" % _jaw_plane(ph))
    result = folder / "result.h5"
    run_simulation(str(model), str(plan), str(result))
    if PETSc.COMM_WORLD.rank != 0:          # rank 0 writes the result
        return
    text = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", _report(result, folder / "plain.html"))
    words = ["Doe", "Jane", "MRN4711", "19700101", "Saint Example", "House", "Gregory"]
    assert not [w for w in words if w in text], [w for w in words if w in text]
    assert 'id="case_label"' not in text
    text = _report(result, folder / "label.html", "--case-label", "case 17 <left>")
    assert _h1(text).startswith("case 17 <left> · Predicted face: Jaw forward 4 mm")
    assert "case 17 &lt;left&gt;" in text and "<left>" not in text      # escaped
    assert "<title>facepetsc report: case 17 &lt;left&gt; · Jaw forward 4 mm</title>" in text


def _jaw_plane(ph):
    """LPS z of the phantom's jaw gap (phantom_affine: slice k at z = origin - k * spacing)."""
    from ct_inputs import PHANTOM_ORIGIN
    return float(PHANTOM_ORIGIN[2] - (ph.z_jaw + ph.jaw_gap / 2))
