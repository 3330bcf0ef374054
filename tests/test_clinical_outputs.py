"""Movements said in the patient's clinical frame (issues 22/23): a result whose clinical frame is
turned 15 degrees from its anterior/superior reports a pure clinical advance as pure forward
(landmark table, CSV, plan text, render header), while the landmarks are found as before; the
studio's controls and `plan fit --frame clinical` targets are in the clinical frame; `plan new
--advance 3` on the phantom is reported as 3 mm forward."""
import csv
import io
import json
import math
import os
import re

import numpy as np
import pytest
import synthetic_face as sf
from petsc4py import PETSc
from petsc_testing import shared_files

from facepetsc import cli
from facepetsc.errors import InputError
from facepetsc.outputs import landmarks as lm
from facepetsc.outputs.compare import plan_summary
from facepetsc.outputs.plan_terms import describe_plan
from facepetsc.outputs.step import load_result
from facepetsc.schema import clinical_frame
from facepetsc.solvers.surface.plan_fit import parse_targets, target_frame

COMM = PETSc.COMM_WORLD.tompi4py()
TURN = 15.0


def turned_frame(deg=TURN):
    """(anterior, superior, left) of the synthetic face's frame turned `deg` about its left-right axis."""
    ant, sup, lat = sf.frame()
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    a, h = c * ant + s * sup, -s * ant + c * sup
    return a, h, np.cross(h, a)


def clinical_attrs(deg=TURN):
    a, h, left = turned_frame(deg)
    return {"clinical_origin_mm": np.array([100.0, 120.0, 120.0]), "clinical_anterior": a,
            "clinical_superior": h, "clinical_left": left, "clinical_frame_source": "test: turned 15 degrees"}


def advance_plan(mm=3.0, deg=TURN):
    """Both jaws (the synthetic face's boxes) moved `mm` along the turned anterior."""
    t = mm * turned_frame(deg)[0]
    move = f"translation_mm = [{t[0]!r}, {t[1]!r}, {t[2]!r}]\n"
    return ('[[segment]]\nname = "maxilla"\nbox_min_mm = [0.0, 0.0, 128.0]\nbox_max_mm = [300.0, 300.0, 140.5]\n'
            + move + '[[segment]]\nname = "mandible"\nbox_min_mm = [0.0, 0.0, 140.5]\n'
            'box_max_mm = [300.0, 300.0, 300.0]\n' + move)


@pytest.fixture(scope="module")
def turned(tmp_path_factory):
    """The same clinical advance written twice: with the turned clinical frame, and without one."""
    folder = tmp_path_factory.mktemp("clinical_outputs")
    out = {}
    for key, root in (("clinical", clinical_attrs()), ("old", {})):
        path = str(folder / f"{key}.h5")
        sf.write_plan_result(path, advance_plan(), plan_name="clinical advance", root=root)
        out[key] = path
    return out


def _row(rows, name):
    return next(r for r in rows if r["landmark"] == name)


def test_movement_frame_is_the_clinical_frame_or_the_files():
    a, h, left = turned_frame()
    ant, sup, lat = lm.movement_frame(clinical_attrs())
    np.testing.assert_allclose([ant, sup, lat], [a, h, -left], atol=1e-12)   # lateral: the patient's right
    old = lm.movement_frame({"anterior": sf.frame()[0], "superior": sf.frame()[1]})
    np.testing.assert_allclose(old, lm.anatomical_frame({"anterior": sf.frame()[0], "superior": sf.frame()[1]}))
    assert lm.movement_frame_name(clinical_attrs()) == "clinical"
    assert lm.movement_frame_name({}) == lm.FILE_FRAME


def test_a_clinical_advance_is_pure_forward_in_the_table_and_csv(turned):
    rows, info = lm.result_landmarks(turned["clinical"])
    old_rows, _ = lm.result_landmarks(turned["old"])
    bone = [r for r in rows if "bone_segment" in r and r["bone_segment"] != "fixed"]
    assert len(bone) >= 3, [r.get("bone_segment") for r in rows]
    for r in bone:                      # the bone moved 3 mm along the clinical anterior: all of it forward
        assert abs(r["bone_d_anterior"] - 3.0) < 1e-9 and abs(r["bone_d_superior"]) < 1e-9, r
    moved = [r for r in rows if r["status"] == "ok" and r["d_norm"] > 0.5]
    assert moved
    for r in moved:                     # the skin follows the bone: forward only, no "up"/"impact"
        assert abs(r["d_superior"]) < 1e-9 and abs(r["d_lateral"]) < 1e-9 and r["d_anterior"] > 0.5, r
    # the old frame (the file's anterior/superior, 15 degrees off) would have said 3 sin 15 = 0.78 mm up/down
    old = _row(old_rows, bone[0]["landmark"])
    assert abs(abs(old["bone_d_superior"]) - 3.0 * math.sin(math.radians(TURN))) < 1e-6
    # detection is unchanged: the same landmarks at the same places
    for r, o in zip(rows, old_rows):
        assert r["status"] == o["status"]
        if r["status"] == "ok":
            assert all(r[f"before_{a}"] == o[f"before_{a}"] for a in "xyz")
            assert abs(r["d_norm"] - o["d_norm"]) < 1e-12
    # the CSV says its frame, the text table too
    table = list(csv.DictReader(io.StringIO(lm.csv_text(rows))))
    assert {t["frame"] for t in table} == {"clinical"}
    assert {t["frame"] for t in csv.DictReader(io.StringIO(lm.csv_text(old_rows)))} == {lm.FILE_FRAME}
    pog = next(t for t in table if t["landmark"] == "soft_pogonion")
    assert float(pog["d_superior"]) == 0.0 and float(pog["d_anterior"]) > 0.5
    text = lm.text_table(rows, info)
    assert "the clinical frame (test: turned 15 degrees)" in text.splitlines()[0]


def test_a_clinical_advance_is_said_as_advance_only(turned):
    result = load_result(turned["clinical"])
    moves = describe_plan(result.plan, result.move_frame)
    assert [terms for _, terms, _ in moves] == [["advance 3.0 mm"], ["advance 3.0 mm"]]
    name, header = plan_summary(result.plan, result.move_frame, short=True)     # the render header's moves
    assert header == ["maxilla: advance 3.0 mm", "mandible: advance 3.0 mm"]
    old = load_result(turned["old"])
    said = ", ".join(describe_plan(old.plan, old.move_frame)[0][1])
    assert "impact 0.8 mm" in said or "down-graft 0.8 mm" in said           # what the old frame said


def test_the_report_says_the_clinical_moves(turned, tmp_path):
    from facepetsc.outputs.report import build_report
    out = tmp_path / "report.html"
    build_report(turned["clinical"], str(out), pictures=False)
    text = out.read_text()
    moves = re.search(r'<ul id="plan_moves">(.*?)</ul>', text, re.S).group(1)
    assert "advance 3.0 mm" in moves and "impact" not in moves and "down-graft" not in moves
    assert "the clinical frame (test: turned 15 degrees)" in text


def studio_arrays(attrs):
    """The studio's plain arrays for the synthetic face: one segment, a zero basis (the page is built,
    not evaluated)."""
    skin, tri, _ = sf.face_mesh(sf.frame())
    nv = len(skin)
    return {"names": ["mandible"], "centers": np.array([[100.0, 110.0, 150.0]]),
            "skin_basis": np.zeros((1, 12, nv, 3)), "skin_init": skin, "skin0": skin, "triangles": tri,
            "free": np.ones(nv, bool), "bone": {}, "segment_index": np.array([0]),
            "attrs": {"anterior": sf.frame()[0], "superior": sf.frame()[1], **attrs}}


@pytest.mark.parametrize("attrs", [clinical_attrs(), {}], ids=["clinical", "old"])
def test_the_studio_controls_are_in_the_clinical_frame(attrs):
    from facepetsc.outputs.studio import control_matrix, studio_html
    arrays = studio_arrays(attrs)
    page = studio_html(arrays, {})
    data = json.loads(re.search(r"const STUDIO_DATA = (\{.*?\});</script>", page, re.S).group(1))
    _, a, h, left, _ = clinical_frame(arrays["attrs"])
    np.testing.assert_allclose(data["frame"], [a, h, np.cross(a, h)], atol=1e-12)
    pivot = arrays["centers"][0]
    m = control_matrix({"advance": 3.0}, data["frame"], pivot)
    np.testing.assert_allclose(m[:3, 3], 3.0 * a, atol=1e-12)
    m = control_matrix({"pitch": 5.0}, data["frame"], pivot)       # about the patient's right through the pivot
    np.testing.assert_allclose(m[:3, :3] @ np.cross(a, h), np.cross(a, h), atol=1e-12)
    np.testing.assert_allclose(m[:3, :3] @ pivot + m[:3, 3], pivot, atol=1e-12)
    # positive pitch: the front goes up (counter-clockwise seen from the patient's right)
    assert (m[:3, :3] @ a) @ h > 0.08


def test_clinical_targets_are_the_model_targets_turned():
    attrs = clinical_attrs()
    a, h, left = turned_frame()
    name, m = target_frame(attrs)
    assert name == "clinical"
    clinical = parse_targets(["vertex:3=2,-1,0.5", "vertex:4=3,0,0"], {}, 10, (name, m))
    want = 2 * a - 1 * h + 0.5 * left
    model = parse_targets([f"vertex:3={want[0]!r},{want[1]!r},{want[2]!r}"], {}, 10, target_frame(attrs, "model"))
    np.testing.assert_allclose(clinical[0].vector, model[0].vector, atol=1e-12)
    np.testing.assert_allclose(clinical[1].vector, 3 * a, atol=1e-12)
    assert target_frame({})[0] == "model"          # no clinical frame: the default is the model's
    with pytest.raises(InputError, match="no clinical frame"):
        target_frame({}, "clinical")


def _fit_transforms(text):
    from facepetsc.solvers.plan import parse_plan
    from facepetsc.solvers.surface.basis import plan_transforms
    return plan_transforms(parse_plan(text))


def test_plan_fit_in_the_clinical_frame_equals_the_turned_model_fit(model_path, tmp_path):
    """On the phantom: the basis carries the model's clinical frame, `plan fit` defaults to it, and a target
    given there fits the same move as that target turned into the model's frame."""
    from test_basis import BASIS_TWO

    from facepetsc.solvers.surface.basis import read_basis
    model_path = COMM.bcast(model_path, root=0)
    plan, basis = shared_files(tmp_path, ("b.toml", "b.h5"), {"b.toml": BASIS_TWO})
    assert cli.main(["basis", model_path, "--plan", plan, "--out", basis, "-q"]) == 0
    b = read_basis(basis)
    assert "clinical_anterior" in b.attrs
    _, a, h, left, _ = clinical_frame(b.attrs)
    g = 2.0 * a - 0.5 * h + 0.3 * left
    outs = {}
    if COMM.rank == 0:
        for key, args in (("default", ["--target", "Ls=2,-0.5,0.3"]),
                          ("clinical", ["--frame", "clinical", "--target", "Ls=2,-0.5,0.3"]),
                          ("model", ["--frame", "model", "--target", f"Ls={g[0]!r},{g[1]!r},{g[2]!r}"])):
            out = os.path.join(tmp_path, f"{key}.toml")   # rank 0: its own folder
            assert cli.main(["plan", "fit", basis, *args, "--segments", "maxilla", "--out", out, "-q"]) == 0
            outs[key] = _fit_transforms(open(out).read())["maxilla"]
        for key in ("default", "clinical"):
            np.testing.assert_allclose(outs[key], outs["model"], atol=1e-6)
        assert np.abs(outs["model"] - np.eye(4)).max() > 0.1
        assert "clinical forward, up, left [2, -0.5, 0.3]" in open(os.path.join(tmp_path, "clinical.toml")).read()
    COMM.barrier()


def test_plan_new_advance_3_is_reported_3_mm_forward(model_path, tmp_path, capsys):
    """`plan new --advance 3` on the phantom, simulated: the segment's translation and every bone landmark it
    carries are 3 mm forward and 0 up in the clinical frame; the plan text says advance 3.0 mm only."""
    model_path = COMM.bcast(model_path, root=0)
    plan, result = shared_files(tmp_path, ("p.toml", "r.h5"))
    if COMM.rank == 0:
        assert cli.main(["plan", "new", model_path, "--preset", "lefort1", "--advance", "3", "--out", plan,
                         "-q"]) == 0
    COMM.barrier()
    assert cli.main(["simulate", model_path, "--plan", plan, "--out", result, "-q"]) == 0
    res = load_result(result)
    assert "clinical_anterior" in res.attrs
    ant, sup, lat = res.move_frame
    T = np.asarray(json.loads(res.bone.transforms) if isinstance(res.bone.transforms, (str, bytes))
                   else res.bone.transforms, float).reshape(-1, 4, 4)[0]
    assert abs(T[:3, 3] @ ant - 3.0) < 1e-9 and abs(T[:3, 3] @ sup) < 1e-9 and abs(T[:3, 3] @ lat) < 1e-9
    assert [terms for _, terms, _ in describe_plan(res.plan, res.move_frame)] == [["advance 3.0 mm"]]
    rows, info = res.landmarks
    carried = [r for r in rows if r.get("bone_segment") not in (None, "fixed")]
    for r in carried:
        assert abs(r["bone_d_anterior"] - 3.0) < 1e-6 and abs(r["bone_d_superior"]) < 1e-6, r
    assert {r["frame"] for r in rows} == {"clinical"}
    capsys.readouterr()
    if COMM.rank == 0:
        assert cli.main(["landmarks", result, "--csv"]) == 0
        table = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
        assert {t["frame"] for t in table} == {"clinical"}
    COMM.barrier()
