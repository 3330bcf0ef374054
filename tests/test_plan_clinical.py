"""Plans in the surgeon's terms (solvers/osteotomy.py): clinical moves along the patient's axes with their
signs, presets as cutting planes from the model's landmarks, the same prediction as the equivalent raw plan,
and the segments' bone reported before the solve."""
import math

import h5py
import numpy as np
import pytest

from facepetsc import cli
from facepetsc.errors import InputError
from facepetsc.results import ResultFile
from facepetsc.schema import clinical_frame, read_model
from facepetsc.solvers import osteotomy
from facepetsc.solvers.plan import LANDMARK_NAMES, load_plan, parse_plan, resolve_plan


def _rotation(axis, deg):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * kx + (1 - math.cos(t)) * kx @ kx


TILT = _rotation([1, 2, 3], 17.0)


def synthetic_model(tilt=TILT, origin=(10.0, -20.0, 30.0)):
    """A model dict holding only a clinical frame (LPS's axes turned by `tilt`) and landmarks placed in it
    (mm along anterior, superior, left): what resolution reads."""
    ant, sup, left = tilt @ [0, -1.0, 0], tilt @ [0, 0, 1.0], tilt @ [1.0, 0, 0]
    origin = np.asarray(origin, float)
    where = {"condylion_left": (15, -2, 50), "condylion_right": (15, -2, -50), "pogonion": (80, -68, 0),
             "menton": (72, -90, 0), "gonion_left": (15, -56, 45), "gonion_right": (15, -56, -45),
             "upper_incisal_tip": (95, -50, 0), "lower_incisal_tip": (88, -54, 0), "pns": (55, -25, 0),
             "ans": (92, -40, 0)}
    names = list(where)
    pos = np.array([origin + a * ant + h * sup + lt * left for a, h, lt in where.values()])
    attrs = {"clinical_origin_mm": origin, "clinical_anterior": ant, "clinical_superior": sup,
             "clinical_left": left, "clinical_frame_source": "test"}
    return {"attrs": attrs, "landmarks/bone_names": np.array(names), "landmarks/bone_positions": pos}


def resolved_segment(model, body):
    plan = resolve_plan(parse_plan("[[segment]]\nbox_min_mm = [-1e4, -1e4, -1e4]\n" + body), model)
    return plan.segments[0]


def test_pivot_names_are_the_landmarks():
    from facepetsc.preprocess.bone_landmarks import NAMES
    assert tuple(LANDMARK_NAMES) == tuple(NAMES)


def test_translations_along_the_clinical_axes():
    model = synthetic_model()
    _, ant, sup, left, _ = clinical_frame(model["attrs"])
    seg = resolved_segment(model, "advance_mm = 5\nimpact_mm = 2\nshift_mm = -1.5\n")
    t = seg.translation_mm
    assert np.allclose([t @ ant, t @ sup, t @ left], [5.0, 2.0, -1.5], atol=1e-12)
    assert seg.resolved and seg.angle == 0.0 and seg.advance_mm == 5.0      # what was asked stays
    # advance moves the chin forward, impact up (a down-graft: negative)
    pog = model["landmarks/bone_positions"][2]
    assert (resolved_segment(model, "advance_mm = 6\n").transform(pog[None])[0] - pog) @ ant == pytest.approx(6)
    assert (resolved_segment(model, "impact_mm = -3\n").transform(pog[None])[0] - pog) @ sup == pytest.approx(-3)


def test_rotation_signs_as_docs_plan_md_says():
    """Positive pitch about the condyles: the chin forward and up (counter-clockwise seen from the patient's
    right); positive yaw: the front to the patient's left; positive roll: the right side down."""
    model = synthetic_model()
    _, ant, sup, left, _ = clinical_frame(model["attrs"])
    names = list(model["landmarks/bone_names"])
    pos = dict(zip(names, model["landmarks/bone_positions"]))
    pitch = resolved_segment(model, 'pitch_deg = 5\npivot = "condyles"\n')
    d = pitch.transform(pos["pogonion"][None])[0] - pos["pogonion"]
    assert d @ ant > 0.5 and d @ sup > 0.5
    centre = 0.5 * (pos["condylion_left"] + pos["condylion_right"])
    assert np.allclose(pitch.rotation_center_mm, centre)
    # the profile picture looks at the patient's right side, face to the right: x = anterior, y = superior
    r = pos["pogonion"] - centre
    r2 = pitch.transform(pos["pogonion"][None])[0] - centre
    turn = math.degrees(math.atan2(r2 @ sup, r2 @ ant) - math.atan2(r @ sup, r @ ant))
    assert turn == pytest.approx(5.0, abs=1e-9)                      # counter-clockwise, 5 degrees
    yaw = resolved_segment(model, 'yaw_deg = 4\npivot = "condyles"\n')
    assert (yaw.transform(pos["pogonion"][None])[0] - pos["pogonion"]) @ left > 0.5
    roll = resolved_segment(model, 'roll_deg = 3\npivot = "incisors"\n')
    assert (roll.transform(pos["gonion_right"][None])[0] - pos["gonion_right"]) @ sup < -0.5
    assert (roll.transform(pos["gonion_left"][None])[0] - pos["gonion_left"]) @ sup > 0.5
    # pivot_mm instead of a name; a rotation without a pivot is refused
    at = resolved_segment(model, "pitch_deg = 2\npivot_mm = [1, 2, 3]\n")
    assert np.allclose(at.rotation_center_mm, [1, 2, 3]) and at.rotation_deg == pytest.approx(2.0)
    with pytest.raises(InputError, match="names no pivot"):
        resolved_segment(model, "pitch_deg = 2\n")
    with pytest.raises(InputError, match="both in clinical words"):
        resolved_segment(model, "advance_mm = 2\ntranslation_mm = [0, 1, 0]\n")


def test_presets_are_their_rules():
    """Each preset's half-spaces are the documented planes: the Le Fort I cut 25 mm above the upper incisal
    tip and parallel to the Frankfort plane, through the PNS behind; the BSSO split 12 mm in front of the
    gonia; the genioplasty cut 10 mm above the menton (cut_mm overrides)."""
    model = synthetic_model()
    _, ant, sup, left, _ = clinical_frame(model["attrs"])
    pos = dict(zip(list(model["landmarks/bone_names"]), model["landmarks/bone_positions"]))
    lf = resolved_segment(model, 'preset = "lefort1"\nadvance_mm = 1\n')
    cut = lf.halfspaces[0]
    assert np.allclose(cut.unit_normal, -sup) and (cut.point_mm - pos["upper_incisal_tip"]) @ sup == pytest.approx(25)
    assert np.allclose(lf.halfspaces[2].point_mm, pos["pns"]) and np.allclose(lf.halfspaces[2].unit_normal, ant)
    assert lf.contains(pos["ans"][None])[0] and not lf.contains(pos["menton"][None])[0]
    assert not lf.contains((pos["pns"] - 2 * ant)[None])[0]
    higher = resolved_segment(model, 'preset = "lefort1"\ncut_mm = 30\nadvance_mm = 1\n')
    assert (higher.halfspaces[0].point_mm - pos["upper_incisal_tip"]) @ sup == pytest.approx(30)
    bsso = resolved_segment(model, 'preset = "bsso"\nadvance_mm = 1\n')
    assert bsso.contains(pos["pogonion"][None])[0] and not bsso.contains(pos["ans"][None])[0]
    assert not bsso.contains(pos["condylion_left"][None])[0] and not bsso.contains((pos["menton"] - 5 * sup)[None])[0]
    gonia = 0.5 * (pos["gonion_left"] + pos["gonion_right"])
    assert (bsso.halfspaces[0].point_mm - gonia) @ ant == pytest.approx(12)
    genio = resolved_segment(model, 'preset = "genioplasty"\nadvance_mm = 1\n')
    assert (genio.halfspaces[0].point_mm - pos["menton"]) @ sup == pytest.approx(10)
    assert genio.contains((pos["menton"] + 2 * sup)[None])[0] and not genio.contains(pos["lower_incisal_tip"][None])[0]
    del left


def test_a_preset_needs_its_landmarks(model_path):
    model = read_model(model_path)                                    # the phantom: no gonia, no menton
    with pytest.raises(InputError, match="gonion"):
        resolve_plan(parse_plan('[[segment]]\npreset = "bsso"\nadvance_mm = 3\n'), model)
    with pytest.raises(InputError, match="needs the model"):
        load_plan_text('[[segment]]\npreset = "lefort1"\nadvance_mm = 3\n')


def load_plan_text(text, tmp=None):
    import os
    import tempfile
    folder = tmp or tempfile.mkdtemp()
    path = os.path.join(folder, "p.toml")
    with open(path, "w") as f:
        f.write(text)
    return load_plan(path)


PHANTOM_TAIL = """
[boundary]
mode = "auto"
margin_mm = 15.0
[loading]
steps = 1
spring_model = "coupled"
"""


def _run(model_path, tmp_path, name, text):
    plan = tmp_path / f"{name}.toml"
    plan.write_text(text)
    out = tmp_path / f"{name}.h5"
    assert cli.main(["simulate", model_path, "--plan", str(plan), "--out", str(out), "-q", "--overwrite"]) == 0
    return str(out)


def test_preset_plan_equals_the_hand_written_plan(model_path, tmp_path, comm):
    """A Le Fort I preset with advance and impact, and the plan a user writes by hand from the landmarks
    (docs/plan.md's rule: planes through the landmarks, the translation along the clinical axes): the same
    prediction to 1e-9 mm. The result records what was asked and what it became; the soft tissue in front moves
    forward and up in the clinical frame."""
    model = read_model(model_path)
    _, ant, sup, left, _ = clinical_frame(model["attrs"])
    marks = osteotomy.landmarks_of(model)
    uit = marks["upper_incisal_tip"]
    assert "pns" not in marks                                          # the phantom's: the 50 mm rule applies
    # the skull part below the cut, in front of the back plane (the phantom has no teeth: no side planes)
    assert "bone/part_voxels" in model and not np.any(model["bone/teeth"])
    hs = [(uit + 25.0 * sup, -sup), (uit - 50.0 * ant, ant)]
    hand = "[[segment]]\nname = \"maxilla\"\npart = \"skull\"\nhalfspaces = [" + ", ".join(
        f"{{point_mm = {list(map(float, p))}, normal = {list(map(float, n))}}}" for p, n in hs) + "]\n" + \
        f"translation_mm = {list(map(float, 4.0 * ant + 2.0 * sup))}\n" + PHANTOM_TAIL
    preset = '# Le Fort I.\n[[segment]]\nname = "maxilla"\npreset = "lefort1"\nadvance_mm = 4\nimpact_mm = 2\n' + \
        PHANTOM_TAIL
    a = _run(model_path, tmp_path, "hand", hand)
    b = _run(model_path, tmp_path, "preset", preset)
    if comm is not None and comm.rank != 0:
        return
    with ResultFile(a) as ra, ResultFile(b) as rb:
        da, db = ra.step(ra.steps[-1])["displacement"], rb.step(rb.steps[-1])["displacement"]
    assert np.max(np.abs(da - db)) <= 1e-9 and np.max(np.linalg.norm(da, axis=1)) > 1.0
    moved = np.linalg.norm(db, axis=1) > 1.0
    assert np.mean(db[moved] @ ant) > 0.5 and np.mean(db[moved] @ sup) > 0.2
    with h5py.File(b) as h5:
        text = h5.attrs["plan"]
        assert np.allclose(h5.attrs["clinical_anterior"], ant)         # the result carries the clinical frame
    text = text.decode() if isinstance(text, bytes) else text
    assert text.startswith("# Le Fort I.") and "resolved = true" in text and "advance_mm = 4" in text
    assert "translation_mm" in text and "halfspaces" in text and 'part = "skull"' in text
    import json
    with h5py.File(b) as h5:                                              # the segment's bone, in the result
        report = json.loads(h5.attrs["segment_report"])
    assert len(report) == 1 and "'maxilla'" in report[0] and "cm^3 of bone" in report[0]
    segment = parse_plan(text).segments[0]
    assert np.allclose(segment.translation_mm, 4.0 * ant + 2.0 * sup) and not segment.unresolved


def test_segments_bone_is_reported(model_path, rank0, caplog):
    """A box over both jaws of the phantom is warned about (bone of two parts); a box with no bone too."""
    import logging
    model = read_model(model_path)
    both = parse_plan("[[segment]]\nname = \"jaws\"\nbox_min_mm = [0, 0, 40]\nbox_max_mm = [96, 47.5, 96]\n"
                      "translation_mm = [0, -1, 0]\n[[segment]]\nname = \"air\"\nbox_min_mm = [-50, -50, -50]\n"
                      "box_max_mm = [-40, -40, -40]\ntranslation_mm = [0, -1, 0]\n")
    lines, problems = osteotomy.segment_report(both, model)
    import dataclasses
    with caplog.at_level(logging.INFO):
        dataclasses.replace(both, report=(tuple(lines), tuple(problems))).say_report()
    assert any("more than one part" in p and "'jaws'" in p for p in problems)
    assert any("'air' holds no bone" in p for p in problems)
    assert "cm^3 of bone" in lines[0] and "skull" in lines[0] and "mandible" in lines[0]
    assert any("more than one part" in r.message for r in caplog.records)
    one = parse_plan("[[segment]]\nname = \"mandible\"\nbox_min_mm = [0, 0, 66]\nbox_max_mm = [96, 47.5, 96]\n"
                     "translation_mm = [0, -1, 0]\n")
    _, ok = osteotomy.segment_report(one, model)
    assert ok == []


def test_plan_new_and_show(model_path, tmp_path, capsys):
    """`plan new` writes a commented plan that parses to what it says (and records what it becomes on the
    model); `plan show` draws it; a preset the model cannot place, or no move, is refused in one line."""
    out = tmp_path / "lf1.toml"
    assert cli.main(["plan", "new", model_path, "--preset", "lefort1", "--advance", "5", "--impact", "2",
                     "--out", str(out), "-q"]) == 0
    text = out.read_text()
    assert text.startswith("# Le Fort I: advance 5.0 mm, impact 2.0 mm.") and "docs/plan.md" in text
    assert "# pitch_deg = 0.0" in text and "On this model" in text
    model = read_model(model_path)
    plan = load_plan(str(out), model)
    seg = plan.segments[0]
    assert seg.preset == "lefort1" and seg.advance_mm == 5.0 and seg.impact_mm == 2.0 and seg.resolved
    _, ant, sup, _, _ = clinical_frame(model["attrs"])
    assert np.allclose(seg.translation_mm, 5 * ant + 2 * sup)
    png = tmp_path / "plan.png"
    assert cli.main(["plan", "show", model_path, str(out), "--out", str(png), "-q"]) == 0
    import cv2
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 800
    # the segment's colour is in the picture (tab:red, BGR about (40, 39, 214))
    red = np.all(np.abs(img.astype(int) - [40, 39, 214]) < 40, axis=2)
    assert red.sum() > 50
    capsys.readouterr()
    assert cli.main(["plan", "new", model_path, "--preset", "bsso", "--advance", "5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "gonion" in err[0]
    assert cli.main(["plan", "new", model_path, "--preset", "lefort1"]) == 2
    assert "give a move" in capsys.readouterr().err
    assert cli.main(["plan", "new", model_path, "--preset", "lefort1", "--pitch", "2"]) == 2
    assert "--pivot" in capsys.readouterr().err


def test_a_segment_holds_its_bone_part(model_path, tmp_path, comm):
    """`part = "mandible"`: the segment holds the mandible's bone (model.h5 /bone/part_voxels) and nothing else, the
    same bone surface /bone/part names; with a box, the part's bone in the box; the job moves it (the result's
    bone/segment). Without the model's part map it is refused in one line, as is an unknown part."""
    model = read_model(model_path)
    vertices, part = np.asarray(model["bone/vertices"]), np.asarray(model["bone/part"])
    assert np.any(part == 1) and np.any(part == 2)
    text = '[[segment]]\nname = "jaw"\npart = "mandible"\ntranslation_mm = [0, -3, 0]\n' + PHANTOM_TAIL
    plan = resolve_plan(parse_plan(text), model)
    assert np.array_equal(plan.segment_of(vertices) == 0, part == 2)
    half = vertices[part == 2, 0].mean()
    boxed = resolve_plan(parse_plan(text.replace('part = "mandible"\n', f'part = "mandible"\nbox_min_mm = [{half}, '
                                                 '-1e3, -1e3]\nbox_max_mm = [1e3, 1e3, 1e3]\n')), model)
    assert np.array_equal(boxed.segment_of(vertices) == 0, (part == 2) & (vertices[:, 0] >= half))
    with pytest.raises(InputError, match="read without its model"):
        parse_plan(text).segment_of(vertices)
    lacking = {k: v for k, v in model.items() if k != "bone/part_voxels"}
    with pytest.raises(InputError, match="no /bone/part_voxels"):
        resolve_plan(parse_plan(text), lacking)
    with pytest.raises(InputError, match="part must be"):
        parse_plan(text.replace('"mandible"', '"maxilla"'))
    out = _run(model_path, tmp_path, "part", text)
    if comm is not None and comm.rank != 0:
        return
    with h5py.File(out) as h5:
        assert np.array_equal(h5["bone/segment"][()] == 0, part == 2)
    with ResultFile(out) as r:
        assert np.max(np.linalg.norm(r.step(r.steps[-1])["displacement"], axis=1)) > 1.0
