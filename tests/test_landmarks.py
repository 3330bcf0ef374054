"""Landmarks on the analytic face (known corners) and on the phantom (known nose tip);
their movements, ratios, the CSV and the `landmarks` command."""
import csv
import io

import numpy as np
import pytest
import synthetic_face as sf

from facepetsc.outputs import landmarks as lm

TILTED = sf.frame(anterior=(0.6, -0.8, 0.0), superior=(0.0, 0.0, -1.0))


def _positions(verts, tri, fr):
    prof = lm.mid_sagittal_profile(verts, tri, fr)
    found = lm.soft_landmarks(prof)
    return {name: (prof.points(verts, i) if i is not None else None) for name, (i, _) in found.items()}


@pytest.mark.parametrize("fr", [sf.frame(), TILTED], ids=["npz-frame", "tilted-frame"])
def test_soft_landmarks_within_1mm_of_the_corners(fr):
    verts, tri, _ = sf.face_mesh(fr)
    got = _positions(verts, tri, fr)
    known = sf.known_landmarks(fr)
    for name in lm.SOFT_LANDMARKS:
        assert got[name] is not None, name
        err = np.linalg.norm(got[name] - known[name])
        assert err < 1.0, (name, err)


def test_a_moved_lip_moves_its_landmark():
    """Sensitivity: push the upper lip's corner 3 mm forward, Ls follows, Prn does not."""
    corners = list(sf.PROFILE)
    h, a = corners[4]
    corners[4] = (h, a + 3.0)
    verts, tri, _ = sf.face_mesh(corners=corners)
    got = _positions(verts, tri, sf.frame())
    ant = sf.frame()[0]
    base = sf.known_landmarks()
    assert abs((got["labrale_superius"] - base["labrale_superius"]) @ ant - 3.0) < 0.5
    assert np.linalg.norm(got["pronasale"] - base["pronasale"]) < 0.5


def test_mesh_that_stops_at_the_chin_has_no_menton():
    verts, tri, _ = sf.face_mesh(drop=-51.0)
    prof = lm.mid_sagittal_profile(verts, tri, sf.frame())
    found = lm.soft_landmarks(prof)
    assert found["soft_pogonion"][0] is not None
    assert found["soft_menton"][0] is None and "mesh stops" in found["soft_menton"][1]


def test_flat_face_gives_reasons_not_landmarks():
    corners = [(60.0, 0.0), (0.0, 1.0), (-60.0, 0.0)]
    verts, tri, _ = sf.face_mesh(corners=corners)
    found = lm.soft_landmarks(lm.mid_sagittal_profile(verts, tri, sf.frame()))
    assert found["pronasale"][0] is not None
    assert all(found[n][0] is None and found[n][1] for n in lm.SOFT_LANDMARKS[1:])


def test_plane_cut_points_lie_on_the_plane_and_the_mesh():
    verts, tri, _ = sf.face_mesh(sf.frame())
    ant, sup, lat = sf.frame()
    offset = float(verts.mean(axis=0) @ lat) + 3.3
    ends, w = lm.plane_cut(verts, tri, lat, offset)
    p = verts[ends[..., 0]] * (1 - w[..., None]) + verts[ends[..., 1]] * w[..., None]
    assert len(p) > 10 and np.allclose(p @ lat, offset, atol=1e-9)
    assert np.all((w >= 0) & (w <= 1))


@pytest.fixture(scope="module")
def face_results(tmp_path_factory):
    folder = tmp_path_factory.mktemp("landmarks")
    out = {}
    for key, kw in {"advance": dict(move_mm=8.0, soft_ratio=0.9, bone=True),
                    "advance_attach": dict(move_mm=8.0, soft_ratio=0.9),
                    "softer": dict(move_mm=8.0, soft_ratio=0.6, bone=True),
                    "nothing": dict(move_mm=0.0, bone=True),
                    "tilted": dict(move_mm=8.0, soft_ratio=0.9, bone=True, fr=TILTED)}.items():
        path = str(folder / f"{key}.h5")
        sf.write_face_result(path, **kw)
        out[key] = path
    return out


def _row(rows, name):
    return next(r for r in rows if r["landmark"] == name)


@pytest.mark.parametrize("key", ["advance", "tilted"])
def test_hard_landmarks_within_1mm_and_ratios(face_results, key):
    rows, info = lm.result_landmarks(face_results[key])
    assert info["bone_source"] == "bone surface"
    fr = TILTED if key == "tilted" else sf.frame()
    known = sf.known_landmarks(fr)
    for row in rows:
        hard = lm.HARD_COUNTERPART[row["landmark"]]
        if hard is None:
            continue
        got = np.array([row[f"bone_before_{a}"] for a in "xyz"])
        assert np.linalg.norm(got - known[hard]) < 1.0, (hard, got, known[hard])
        moves = 8.0 if hard in ("lower_incisor", "b_point", "pogonion", "menton") else 0.0
        assert abs(row["bone_d_anterior"] - moves) < 1e-9, hard
    # below the jaw line the skin moves 0.9 x 8 mm forward (the ramp is 1 below h = -20)
    for name in ("labrale_inferius", "soft_b_point", "soft_pogonion", "soft_menton"):
        r = _row(rows, name)
        assert abs(r["d_anterior"] - 7.2) < 0.05 and abs(r["ratio"] - 0.9) < 0.01, r
    assert abs(_row(rows, "pronasale")["d_norm"]) < 1e-9
    assert _row(rows, "subnasale")["ratio"] is None          # the upper jaw stays


def test_a_stomion_above_the_upper_incisors_edge_still_finds_the_lower_jaw(face_results):
    """Lips apart (the shipped CT): the profile's stomion can lie above the upper incisors' edge.
    The lower jaw is still the piece under the chin's skin (B'), so its landmarks are found
    where they are, not left 'no lower-jaw bone' (the old rule took the upper incisors' tip)."""
    from facepetsc.outputs.step import load_result
    r = load_result(face_results["advance"])
    prof = lm.mid_sagittal_profile(r.skin_before, r.triangles, r.frame)
    heights = {k: (float(prof.h[i]) if i is not None else None) for k, (i, _) in lm.soft_landmarks(prof).items()}
    known = sf.known_landmarks(sf.frame())
    edge = float(known["upper_incisor"] @ r.frame[1])    # the upper incisor's height
    for sto in (heights["stomion"], edge + 1.0, 0.5 * (edge + heights["labrale_superius"])):
        hard = lm.hard_landmarks(r.bone.vertices, r.bone.triangles, r.frame, prof.origin, dict(heights, stomion=sto))
        for name in ("lower_incisor", "pogonion", "upper_incisor"):
            p, i = hard[name]
            assert p is not None, (sto, name, i)
            got = p.points(r.bone.vertices, i)
            assert np.linalg.norm(got - known[name]) < 1.0, (sto, name, got, known[name])


def test_ratio_follows_the_tissue(face_results):
    """Sensitivity: a softer response gives a smaller ratio, from the same bone move."""
    r9 = _row(lm.result_landmarks(face_results["advance"])[0], "soft_pogonion")
    r6 = _row(lm.result_landmarks(face_results["softer"])[0], "soft_pogonion")
    assert abs(r6["ratio"] - 0.6) < 0.01 and abs(r9["ratio"] - 0.9) < 0.01


def test_without_bone_surface_the_attachments_give_the_bone_move(face_results):
    rows, info = lm.result_landmarks(face_results["advance_attach"])
    assert info["bone_source"] == "attachment points"
    r = _row(rows, "soft_pogonion")
    assert r["bone_source"] == "attachment" and abs(r["ratio"] - 0.9) < 0.01


def test_plan_that_moves_nothing_zero_movement_undefined_ratio(face_results):
    rows, info = lm.result_landmarks(face_results["nothing"])
    for row in rows:
        assert row["status"] == "ok"
        assert row["d_norm"] == 0.0
        if lm.HARD_COUNTERPART[row["landmark"]] is not None:
            assert row["ratio"] is None
    text = lm.text_table(rows, info)
    assert not any(word in text.lower().split() for word in ("inf", "-inf", "nan"))
    assert "undefined" in text
    table = list(csv.DictReader(io.StringIO(lm.csv_text(rows))))
    assert [t["landmark"] for t in table] == list(lm.SOFT_LANDMARKS)
    assert table[lm.SOFT_LANDMARKS.index("soft_pogonion")]["ratio"] == "undefined"


def test_landmarks_command_csv(face_results, tmp_path, capsys):
    from facepetsc import cli
    out = tmp_path / "lm.csv"
    assert cli.main(["landmarks", face_results["advance"], "--csv", "--out", str(out)]) == 0
    table = list(csv.DictReader(open(out)))
    rows, _ = lm.result_landmarks(face_results["advance"])
    assert [list(t.values()) for t in table] == lm.table_cells(rows)
    assert cli.main(["landmarks", face_results["advance"], "--step", "1"]) == 0
    text = capsys.readouterr().out
    assert "soft-tissue pogonion" in text and "step 1" in text
    assert cli.main(["landmarks", face_results["advance"], "--step", "7"]) == 2
    assert "step 7 out of range" in capsys.readouterr().err
    assert not (tmp_path / "none.csv").exists()


def test_inspect_shows_the_landmarks(face_results, capsys):
    from facepetsc import cli
    assert cli.main(["inspect", face_results["advance"]]) == 0
    text = capsys.readouterr().out
    assert "landmarks" in text and "labrale inferius" in text


def test_phantom_pronasale_is_the_nose_tip(tmp_path):
    """The phantom's nose is an ellipsoid: its tip is its centre minus its y radius.
    The mesh is thinned to 0.2 mm (at the default 0.5 mm its flat facets cut
    the curved tip ~1 mm behind the surface, which no landmark rule can undo)."""
    from facepetsc import cli
    from facepetsc.preprocess.phantom import Phantom
    from facepetsc.schema import read_model
    ct, model = str(tmp_path / "ph.npz"), str(tmp_path / "ph_model.h5")
    assert cli.main(["phantom", "--out", ct, "--shape", "48,96,96", "--quiet"]) == 0
    assert cli.main(["preprocess", ct, "--out", model, "--quiet", "--max-deviation-mm", "0.2"]) == 0
    m = read_model(model)
    fr = lm.anatomical_frame(m["attrs"])
    prof = lm.mid_sagittal_profile(m["skin/vertices"], m["mesh/triangles"], fr)
    found = lm.soft_landmarks(prof)
    tip = prof.points(m["skin/vertices"], found["pronasale"][0])
    ph = Phantom(shape=(48, 96, 96))
    expected = ph.nose_centre - np.array([0.0, ph.nose_radii[1], 0.0])
    assert np.linalg.norm(tip - expected) < 1.0, (tip, expected)


def test_profile_labels_are_spread_apart_but_stay_near_their_points():
    from facepetsc.outputs.profile import spread_labels
    heights = np.array([-115.0, -164.0, -166.0, -129.0, -165.0])
    at = spread_labels(heights, 4.0)
    order = np.argsort(-heights)
    assert np.all(np.diff(at[order]) <= -4.0 + 1e-9)          # top to bottom, at least the gap apart
    np.testing.assert_array_equal(at[[0, 3]], heights[[0, 3]])  # labels with room stay put
    # the crowded three are centred on their own mean, one gap apart
    np.testing.assert_allclose(np.sort(at[[1, 2, 4]]), [-169.0, -165.0, -161.0])


# ---------------------------------------------------------------- bone landmarks under any plan
# The face's world: x = 100 + lateral, y = 120 - anterior, z = 120 - height (mm). The upper
# jaw ends at h = -20 (z 140), the lower jaw starts at h = -21 (z 141).

BIMAX = """
[[segment]]
name = "maxilla"
box_min_mm = [0.0, 0.0, 128.0]       # a Le Fort I cut 2 mm below the subnasale's height (z 126)
box_max_mm = [300.0, 300.0, 140.5]
translation_mm = [0.0, -5.0, 0.0]    # 5 mm forward
[[segment]]
name = "mandible"
box_min_mm = [0.0, 0.0, 140.5]
box_max_mm = [300.0, 300.0, 300.0]
translation_mm = [0.0, 3.0, 0.0]     # 3 mm back
"""


def genioplasty(move_mm=4.0, angle_deg=8.0):
    """The chin below h = -40 (z 160, between B point and pogonion) moved forward and
    turned about the lateral axis through a point of the cut."""
    return f"""
[[segment]]
name = "chin"
box_min_mm = [0.0, 0.0, 160.0]
box_max_mm = [300.0, 300.0, 300.0]
translation_mm = [0.0, {-move_mm}, 0.0]
rotation_deg = {angle_deg}
rotation_axis = [1.0, 0.0, 0.0]
rotation_center_mm = [100.0, 135.0, 160.0]
"""


@pytest.fixture(scope="module")
def plan_results(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plans")
    out = {}
    for key, segments, kw in (("bimax", BIMAX, dict(upper=sf.SLOPED_UPPER_BONE, steps=2)),
                              ("genio", genioplasty(), {}),
                              ("genio_more", genioplasty(6.0, 12.0), {}),
                              ("merged", BIMAX, dict(merged=True))):
        path = str(folder / f"{key}.h5")
        plan, _ = sf.write_plan_result(path, segments, plan_name=key, **kw)
        out[key] = (path, plan)
    return out


def _rigid(plan, points, fraction=1.0):
    """Where the plan's own segments (first containing segment of each point) move the points."""
    s = plan.segment_of(points)
    moved = np.array(points, float)
    for k in np.unique(s[s >= 0]):
        moved[s == k] = plan.segments[k].transform(points[s == k], fraction)
    return s, moved


def _bone_rows(rows):
    out = {}
    for row in rows:
        if "bone_segment" in row:
            before = np.array([row[f"bone_before_{a}"] for a in "xyz"])
            after = np.array([row[f"bone_after_{a}"] for a in "xyz"])
            out[row["bone_source"]] = (row, before, after)
    return out


def _check_rigid(rows, plan, fraction=1.0):
    """Each bone landmark moves by its plan segment's rigid motion at its own 'before'
    position, is reported in that segment, and its soft/hard ratio uses that movement."""
    bone = _bone_rows(rows)
    for name, (row, before, after) in bone.items():
        s, moved = _rigid(plan, before[None], fraction)
        assert row["bone_segment"] == (plan.segments[s[0]].name if s[0] >= 0 else "fixed"), name
        np.testing.assert_allclose(after, moved[0], atol=1e-9, err_msg=name)
        ant = sf.frame()[0]
        assert abs(row["bone_d_anterior"] - (moved[0] - before) @ ant) < 1e-9
        if abs(row["bone_d_anterior"]) >= lm.MIN_BONE_MOVE_MM:
            assert row["ratio"] == pytest.approx(row["d_anterior"] / row["bone_d_anterior"], rel=1e-12)
        else:
            assert row["ratio"] is None
    return bone


def test_bimaxillary_plan_each_bone_landmark_moves_with_its_jaw(plan_results):
    path, plan = plan_results["bimax"]
    known = sf.known_landmarks()
    known["a_point"] = np.array([100.0, 127.5, 131.0])         # SLOPED_UPPER_BONE's concavity (-11, -7.5)
    for step, fraction in ((1, 0.5), (2, 1.0)):
        rows, _ = lm.result_landmarks(path, step)
        bone = _check_rigid(rows, plan, fraction)
        assert set(bone) == set(lm.HARD_LANDMARKS)
        for name, (row, before, _after) in bone.items():
            assert np.linalg.norm(before - known[name]) < 1.0, (name, before, known[name])
            jaw, move = (("maxilla", 5.0) if name in ("a_point", "upper_incisor") else ("mandible", -3.0))
            assert row["bone_segment"] == jaw and abs(row["bone_d_anterior"] - fraction * move) < 1e-9, name
    # the subnasale's bone counterpart is the A point on the maxilla: it moved 5 mm, so Sn has a ratio
    # (0 here: the synthetic skin follows its nearest bone, at Sn the fixed bone above the cut)
    sn = _row(rows, "subnasale")
    assert sn["bone_source"] == "a_point" and sn["bone_d_anterior"] == pytest.approx(5.0) and sn["ratio"] is not None


def test_genioplasty_the_chin_landmarks_move_with_the_chin(plan_results):
    path, plan = plan_results["genio"]
    rows, _ = lm.result_landmarks(path)
    bone = _check_rigid(rows, plan)
    assert {"pogonion", "menton", "b_point", "lower_incisor"} <= set(bone)
    for name in ("pogonion", "menton"):
        row, before, after = bone[name]
        assert row["bone_segment"] == "chin" and np.linalg.norm(after - before) > 4.0, name
    for name in ("b_point", "lower_incisor", "a_point", "upper_incisor"):
        assert bone[name][0]["bone_segment"] == "fixed" and bone[name][0]["bone_d_norm"] == 0.0, name
    pog = _row(rows, "soft_pogonion")
    assert pog["bone_d_anterior"] > 4.0 and pog["ratio"] == pytest.approx(pog["d_anterior"] / pog["bone_d_anterior"])


def test_genioplasty_bone_movement_follows_the_plan(plan_results):
    """Sensitivity: a larger chin move and turn moves the bony pogonion by the new transform."""
    rows4, _ = lm.result_landmarks(plan_results["genio"][0])
    rows6, _ = lm.result_landmarks(plan_results["genio_more"][0])
    bone6 = _check_rigid(rows6, plan_results["genio_more"][1])
    (r4, b4, a4), (r6, b6, a6) = _bone_rows(rows4)["pogonion"], bone6["pogonion"]
    np.testing.assert_allclose(b4, b6, atol=1e-12)           # the same point before surgery
    assert np.linalg.norm((a6 - b6) - (a4 - b4)) > 2.0
    assert r6["bone_d_anterior"] > r4["bone_d_anterior"] + 1.5


def test_jaws_touching_in_the_scan_are_split_at_the_incisors(plan_results):
    """One bone mesh from the upper jaw into the lower (teeth in occlusion): the bone
    landmarks are still the jaws' own, each moving with its segment."""
    path, plan = plan_results["merged"]
    rows, _ = lm.result_landmarks(path)
    bone = _check_rigid(rows, plan)
    known = sf.known_landmarks()
    for name in ("a_point", "upper_incisor", "lower_incisor", "b_point", "pogonion"):
        assert np.linalg.norm(bone[name][1] - known[name]) < 1.0, (name, bone[name][1], known[name])


def test_bone_landmark_positions_in_the_csv_and_the_text(plan_results, tmp_path, capsys):
    from facepetsc import cli
    path, plan = plan_results["genio"]
    out = tmp_path / "lm.csv"
    assert cli.main(["landmarks", path, "--csv", "--out", str(out)]) == 0
    table = {t["landmark"]: t for t in csv.DictReader(open(out))}
    rows, info = lm.result_landmarks(path)
    for row, before, after in _bone_rows(rows).values():
        t = table[row["landmark"]]
        assert t["bone_segment"] == row["bone_segment"]
        np.testing.assert_allclose([float(t[f"bone_before_{a}"]) for a in "xyz"], before, atol=0.006)
        np.testing.assert_allclose([float(t[f"bone_after_{a}"]) for a in "xyz"], after, atol=0.006)
    assert table["soft_pogonion"]["bone_segment"] == "chin"
    text = lm.text_table(rows, info)
    pog = next(line for line in text.splitlines() if line.strip().startswith("pogonion"))
    assert "chin" in pog and lm.fmt(_bone_rows(rows)["pogonion"][2][1]) in pog
    assert cli.main(["inspect", path]) == 0
    assert pog in capsys.readouterr().out


@pytest.mark.parametrize("value", [-1e-17, 1e-17, -0.0, -0.004])
def test_a_cell_that_rounds_to_zero_has_no_sign(value):
    """CSV, inspect and the report print lm.fmt: its text must not depend on the sign of rounding."""
    assert lm.fmt(value) == "0.00" and lm.fmt(value, 3) == ("0.000" if abs(value) < 5e-4 else "-0.004")
