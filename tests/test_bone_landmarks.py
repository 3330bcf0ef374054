"""Bone landmarks found on the CT (preprocess/bone_landmarks.py) and the clinical frame built from them
(preprocess/clinical_frame.py): on a phantom that has some of them where the test knows, and on the shipped CT."""
import os

import numpy as np
import pytest
from skull_phantom import SkullPhantom

from facepetsc.preprocess import bone_landmarks as bl
from facepetsc.preprocess.clinical_frame import FRANKFORT, clinical_frame

CTHEAD = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "cthead.npz")
HAS = ("upper_incisal_tip", "lower_incisal_tip", "menton", "orbitale_left", "orbitale_right", "porion_left",
       "porion_right", "ans", "a_point", "b_point", "pogonion", "gnathion", "gonion_left", "gonion_right",
       "condylion_left", "condylion_right")
LACKS = {"nasion": "no concavity", "pns": "palate"}       # the phantom's convex forehead, no palate
# the plain ellipsoid shell (no spine, recesses, chin or rami): the rules that need a shape fall back (their point,
# confidence at most FALLBACK_CONFIDENCE) or, for the gonia and condylia, are not found with the reason
FALLBACK = ("ans", "a_point", "b_point")
NO_SHAPE = {"condylion_left": "no condylar process", "condylion_right": "no condylar process",
            "gonion_left": "no ramus", "gonion_right": "no ramus"}
ANTERIOR, SUPERIOR = np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, -1.0])


@pytest.fixture(scope="module")
def skull():
    sp = SkullPhantom()
    hu = sp.volume()
    return sp, hu, bl.find_bone_landmarks(hu, sp.ph.spacing, 300.0, ANTERIOR, SUPERIOR)


def test_phantom_landmarks_within_2_mm(skull):
    sp, _, found = skull
    expected = sp.expected()
    assert set(expected) == set(HAS) and set(HAS) | set(LACKS) == set(bl.NAMES)
    for name in HAS:
        assert found.found(name), (name, found.status[name])
        err = np.linalg.norm(found.positions[name] - expected[name])
        assert err <= 2.0, (name, found.positions[name], expected[name], err)
        assert 0 < found.confidence[name] <= 1
    for name, why in LACKS.items():
        assert not found.found(name) and why in found.status[name] and found.confidence[name] == 0


def test_phantom_shape_rules_see_the_features(skull):
    """The rules' shape checks on the phantom's features: the spine stands out by its construction (5 mm, less the
    ellipsoid's curve over 8 mm), the condyles rise above the body, the gonial angle is the construction's."""
    sp, _, found = skull
    e = sp.expected()
    assert found.info["ans_spine_mm"] >= bl.ANS_SPINE_MM and found.confidence["ans"] > bl.FALLBACK_CONFIDENCE
    assert found.confidence["a_point"] > bl.FALLBACK_CONFIDENCE and found.confidence["b_point"] > bl.FALLBACK_CONFIDENCE
    for side in ("left", "right"):
        assert found.info[f"condyle_rise_{side}_mm"] >= bl.CONDYLE_RISE_MM
        u = (e[f"condylion_{side}"] - e[f"gonion_{side}"])[1:]
        v = (e["menton"] - e[f"gonion_{side}"])[1:]
        want = np.degrees(np.arccos(u @ v / np.linalg.norm(u) / np.linalg.norm(v)))
        assert bl.GONIAL_DEG[0] < want < bl.GONIAL_DEG[1]
        assert abs(found.info[f"gonial_angle_{side}_deg"] - want) < 3.0, (side, want)


def test_plain_ellipsoid_has_no_spine_concavity_or_ramus(skull):
    """The featureless phantom (the ellipsoid shell): ANS, A and B point are the rules' fallbacks (confidence at most
    FALLBACK_CONFIDENCE: the ANS's spine under ANS_SPINE_MM) and the gonia and condylia are not found (no condylar
    process, so no ramus for the gonion: the reason in the status) where the featured phantom's are confident; the
    landmarks it does have are still found within 2 mm."""
    sp = SkullPhantom(features=False)
    found = bl.find_bone_landmarks(sp.volume(), sp.ph.spacing, 300.0, ANTERIOR, SUPERIOR)
    featured = skull[2]
    assert found.info["ans_spine_mm"] < bl.ANS_SPINE_MM
    for name in FALLBACK + tuple(NO_SHAPE):
        assert featured.found(name) and featured.confidence[name] > bl.FALLBACK_CONFIDENCE, (name, featured.status)
    for name in FALLBACK:
        assert found.found(name) and found.confidence[name] <= bl.FALLBACK_CONFIDENCE, (name, found.confidence[name])
    for name, why in NO_SHAPE.items():
        assert not found.found(name) and found.confidence[name] == 0, (name, found.status[name])
        assert found.status[name].startswith("not found: ") and why in found.status[name], (name, found.status[name])
    expected = sp.expected()
    assert set(expected) == set(HAS[:7])
    for name in expected:
        assert found.found(name) and np.linalg.norm(found.positions[name] - expected[name]) <= 2.0, name


def test_phantom_mid_sagittal_plane_and_jaws(skull):
    sp, _, found = skull
    c = sp.ph.centre
    assert abs(abs(found.plane_normal[0]) - 1.0) < 1e-3                  # within 2.6 degrees of x
    assert abs((c - found.plane_point) @ found.plane_normal) < 0.5
    # the mandible came apart at the bone threshold (the phantom's jaw gap), the cranium is the skull
    assert found.info["split_hu"] == 300.0 and 15.0 < found.info["mandible_cm3"] < 40.0
    k_jaw = int(np.ceil((sp.ph.z_jaw + sp.ph.jaw_gap) / sp.ph.spacing[0])) + 2
    front = found.parts[k_jaw:k_jaw + 3, : int(c[1]) - 5]
    assert (front == 2).sum() > 0 and (front == 1).sum() == 0


def test_phantom_clinical_frame_is_the_frankfort_one(skull):
    sp, _, found = skull
    e = sp.expected()
    origin, ant, sup, left, source = clinical_frame(found.plane_normal, found.plane_point,
                                                    [e["orbitale_left"], e["orbitale_right"]],
                                                    [e["porion_left"], e["porion_right"]], ANTERIOR, SUPERIOR)
    assert found.frame_source == source == FRANKFORT
    for got, want in ((found.frame.anterior, ant), (found.frame.superior, sup), (found.frame.left, left)):
        assert np.degrees(np.arccos(np.clip(got @ want, -1, 1))) < 2.0
    # internal x points to the patient's right: left is -x
    assert found.frame.left[0] < -0.99


def test_pitched_head_gives_the_same_landmarks_in_the_clinical_frame(skull):
    """The head pitched 10 degrees in the scanner: the clinical frame turns with it (within 2.5 degrees), and
    every landmark's coordinates in it stay within 4 mm (the 2 mm slices resampled: an edge moves by up to a
    slice, and the 1 mm pictures add one). About the other two axes the phantom's ellipsoid cranium is nearly
    symmetric, so its mid-sagittal plane is weakly held: that test is on the shipped CT
    (test_clinical_frame.py)."""
    from scipy import ndimage as ndi
    sp, hu, found = skull
    spacing = sp.ph.spacing
    centre = sp.ph.centre
    ref = {n: found.frame.coords(found.positions[n]) for n in HAS}
    for axis in (0,):
        k = np.zeros(3)
        k[axis] = 1.0
        t = np.radians(10.0)
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rot = np.eye(3) + np.sin(t) * kx + (1 - np.cos(t)) * kx @ kx          # (x, y, z) mm
        # output voxel (z, y, x) -> input voxel: p_in = R^T (p_out - c) + c in mm
        s = spacing                                                          # (z, y, x)
        r_zyx = rot.T[::-1, ::-1]
        m = np.diag(1 / s) @ r_zyx @ np.diag(s)
        c_zyx = centre[::-1] / s
        moved = ndi.affine_transform(hu, m, offset=c_zyx - m @ c_zyx, order=1, cval=-1000.0)
        turned = bl.find_bone_landmarks(moved, spacing, 300.0, ANTERIOR, SUPERIOR)
        assert turned.frame_source == FRANKFORT
        assert np.degrees(np.arccos(np.clip((rot @ found.frame.anterior) @ turned.frame.anterior, -1, 1))) < 2.5
        assert np.degrees(np.arccos(np.clip((rot @ found.frame.superior) @ turned.frame.superior, -1, 1))) < 2.5
        for name in HAS:
            assert turned.found(name), (axis, name, turned.status[name])
            err = np.linalg.norm(turned.frame.coords(turned.positions[name]) - ref[name])
            assert err <= 4.0, (axis, name, err)


@pytest.fixture(scope="module")
def cthead():
    if not os.path.exists(CTHEAD):
        pytest.skip("shipped CT not found")
    d = np.load(CTHEAD)
    hu = d["volume"].astype(np.float32) - 1024.0                # not HU: the README's offset
    return bl.find_bone_landmarks(hu, d["spacing_mm"], 300.0, ANTERIOR, SUPERIOR)


def test_cthead_midline_order(cthead):
    """N above ANS above A above the upper incisal tip above the lower above B above pogonion above menton,
    along the clinical superior; every one found, on the mid-sagittal plane."""
    order = ("nasion", "ans", "a_point", "upper_incisal_tip", "lower_incisal_tip", "b_point", "pogonion", "menton")
    assert cthead.frame_source == FRANKFORT
    h = []
    for name in order:
        assert cthead.found(name), (name, cthead.status[name])
        a, s, lt = cthead.frame.coords(cthead.positions[name])
        assert abs(lt) <= bl.SLAB_MM + 0.5
        h.append(s)
    assert all(x > y for x, y in zip(h, h[1:])), dict(zip(order, np.round(h, 1)))
    # the gnathion between pogonion and menton (the PNS is not asserted: on this scan the palate's back is
    # found or not depending on a millimetre, docs/landmarks.md)
    c = {n: cthead.frame.coords(cthead.positions[n]) for n in ("pogonion", "menton", "gnathion")}
    assert c["menton"][1] <= c["gnathion"][1] <= c["pogonion"][1]


def test_cthead_pairs_mirror_symmetric(cthead):
    for left, right in bl.PAIRS:
        assert cthead.found(left) and cthead.found(right), (cthead.status[left], cthead.status[right])
        pl, pr = cthead.frame.coords(cthead.positions[left]), cthead.frame.coords(cthead.positions[right])
        assert pl[2] > 15 and pr[2] < -15                              # each on its side
        mirrored = pl * [1, 1, -1]
        assert np.linalg.norm(mirrored - pr) <= 5.0, (left, pl, pr)
    # the Frankfort plane through them: the orbitales in front of the porions, the condyles below them
    c = {n: cthead.frame.coords(cthead.positions[n]) for n in bl.NAMES if cthead.found(n)}
    assert c["orbitale_left"][0] > c["porion_left"][0] + 60
    assert c["condylion_left"][1] < 5 and c["gonion_left"][1] < c["condylion_left"][1] - 30
    # the mandible is its own part; the hyoid and loose fragments are other bone
    assert 40 < cthead.info["mandible_cm3"] < 90 and cthead.info["other_cm3"] > 0.5


def _cthead_model(found, spacing):
    """A model dict of the shipped CT's landmarks, clinical frame, bone parts and part map, in internal mm
    (what resolving a preset reads), and the bone voxels' (points, parts)."""
    pts = bl._voxel_points(found.parts > 0, spacing)
    datasets, _, _, _ = bl.model_entries(found, spacing, pts)
    part = datasets["bone/part_voxels"][found.parts > 0]
    f = found.frame
    attrs = {"clinical_origin_mm": f.origin, "clinical_anterior": f.anterior, "clinical_superior": f.superior,
             "clinical_left": f.left, "clinical_frame_source": found.frame_source,
             "spacing_mm": np.asarray(spacing, float)}
    return {"attrs": attrs, "bone/vertices": pts, **datasets}, pts, part


def test_cthead_presets_hold_their_part_and_no_other(cthead):
    """On the shipped CT (open bite, dental metal: no plane parts the jaws' teeth), each preset's segment holds
    all the bone of its part on its side of the cuts (the docs' planes, placed here from the landmarks) and
    none of another part: the BSSO all the mandible in front of the split within 25 mm of the midline (the
    lower teeth, which rise above any occlusal plane that keeps the upper ones above it), the Le Fort I all the
    skull below the cut in front of its back plane within 25 mm of the midline (the upper teeth), the
    genioplasty all the mandible below its cut in front of its back plane."""
    from facepetsc.solvers.plan import parse_plan, resolve_plan
    d = np.load(CTHEAD)
    model, pts, part = _cthead_model(cthead, d["spacing_mm"])
    f = cthead.frame
    a, h, lt = f.coords(pts).T
    m = {n: f.coords(cthead.positions[n]) for n in bl.NAMES if cthead.found(n)}
    gonia = 0.5 * (m["gonion_left"] + m["gonion_right"])
    near_midline = np.abs(lt) <= 25.0
    back = m["pns"][0] if "pns" in m else m["upper_incisal_tip"][0] - 50.0     # the PNS, or 50 mm behind the tip
    rules = {"bsso": ("mandible", 2, (a > gonia[0] + 12.5) & near_midline),
             "lefort1": ("skull", 1, (h < m["upper_incisal_tip"][1] + 24.5)
                         & (a > back + 0.5) & near_midline),
             "genioplasty": ("mandible", 2, (h < m["menton"][1] + 9.5) & (a > m["pogonion"][0] - 24.5))}
    for preset, (name, value, side) in rules.items():
        plan = resolve_plan(parse_plan(f'[[segment]]\npreset = "{preset}"\nadvance_mm = 3\n'), model)
        seg = plan.segments[0]
        assert seg.part == name
        inside = seg.contains(pts)
        want = side & (part == value)
        assert want.sum() > 500
        assert np.all(inside[want]), (preset, int(np.sum(want & ~inside)), "of", int(want.sum()), "left out")
        assert not np.any(inside & (part != value)), (preset, np.bincount(part[inside]))


def test_docs_landmarks_md_is_the_generated_reference():
    with open(os.path.join(os.path.dirname(__file__), "..", "docs", "landmarks.md")) as f:
        assert f.read() == bl.landmark_reference(), \
            "docs/landmarks.md is stale: python -m facepetsc.preprocess.bone_landmarks > docs/landmarks.md"
    for name in bl.NAMES:
        assert f"| `{name}` |" in bl.landmark_reference()


def test_landmarks_bone_command(model_path, tmp_path, capsys):
    """`facepetsc landmarks --bone MODEL`: the table, the CSV (to stdout and --out), every landmark a row; a
    model without landmarks is refused in one line."""
    import csv

    import h5py

    from facepetsc import cli
    assert cli.main(["landmarks", "--bone", model_path]) == 0
    text = capsys.readouterr().out
    assert all(name in text for name in bl.NAMES) and "clinical frame" in text
    out = tmp_path / "bone.csv"
    assert cli.main(["landmarks", "--bone", model_path, "--csv", "--out", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert [r["landmark"] for r in rows] == list(bl.NAMES)
    with h5py.File(model_path) as h5:
        status = [s.decode() for s in h5["landmarks/bone_status"][()]]
        pos = h5["landmarks/bone_positions"][()]
    for r, st, p in zip(rows, status, pos):
        assert r["status"] == st
        assert (r["x"] == "") == (not np.all(np.isfinite(p)))
        if r["x"]:
            assert abs(float(r["x"]) - p[0]) < 0.006
    png = tmp_path / "bone.png"
    assert cli.main(["landmarks", "--bone", model_path, "--png", str(png)]) == 0
    import cv2
    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] > 800 and (img < 60).all(axis=2).sum() > 100   # dark labels and dots
    assert cli.main(["landmarks", model_path, "--png", str(png)]) == 2
    assert "give --bone" in capsys.readouterr().err
    bare = tmp_path / "bare.h5"
    with h5py.File(model_path) as src, h5py.File(bare, "w") as dst:
        for k, v in src.attrs.items():
            dst.attrs[k] = v
        for name in ("mesh", "skin"):
            src.copy(name, dst)
    assert cli.main(["landmarks", "--bone", str(bare)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no bone landmarks" in err[0]
