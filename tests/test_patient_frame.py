"""Issue 11: a label map names bone segments; a DICOM input's model, result, XDMF and exported meshes are
in the scanner's patient coordinates (LPS) and overlay the CT."""

import numpy as np
import pytest
from ct_inputs import PHANTOM_ORIGIN, phantom_affine, to_lps, variant
from petsc4py import PETSc

from facepetsc import cli
from facepetsc.errors import InputError
from facepetsc.preprocess.dicom import write_dicom
from facepetsc.preprocess.formats import write_itk_volume
from facepetsc.preprocess.phantom import Phantom
from facepetsc.results import ResultFile
from facepetsc.schema import read_model
from facepetsc.solvers.plan import parse_plan
from facepetsc.solvers.surface.scene import Scene
from facepetsc.solvers.surface.simulate import run_simulation

SPACING = (2.0, 1.0, 1.0)
SHAPE = (40, 80, 80)
ROOT = PETSc.COMM_WORLD.rank == 0   # only rank 0 writes result files

PLAN = """
[[segment]]
name = "jaw"
{region}
translation_mm = [0.0, -4.0, 0.0]
[boundary]
mode = "auto"
margin_mm = 10.0
[loading]
steps = 1
"""


def jaw_labels(ph, vol):
    """Bone voxels labelled from the phantom's own geometry: 2 below the jaw gap (mandible), 1 above."""
    z = np.arange(vol.shape[0])[:, None, None] * ph.spacing[0]
    bone = vol > 300
    below = np.broadcast_to(z > ph.z_jaw + ph.jaw_gap / 2, vol.shape)
    return (np.where(bone & below, 2, 0) + np.where(bone & ~below, 1, 0)).astype(np.uint8)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """The phantom as a head-first axial DICOM series (usual slice order) with a NIfTI label map of
    the same geometry, preprocessed with --labels."""
    folder = tmp_path_factory.mktemp("lps")
    ph = Phantom(SHAPE, SPACING)
    vol = ph.volume()
    a0 = phantom_affine(SPACING)
    stored, a = variant(vol, a0, (0, 1, 2), (0, 2))
    labels_stored, _ = variant(jaw_labels(ph, vol), a0, (0, 1, 2), (0, 2))
    write_dicom(folder / "ct", stored, a)
    write_itk_volume(folder / "labels.nii.gz", labels_stored, a)
    model = folder / "model.h5"
    assert cli.main(["preprocess", str(folder / "ct"), "--out", str(model), "--labels",
                     str(folder / "labels.nii.gz"), "--triangles", "1200"]) == 0
    return {"folder": folder, "phantom": ph, "vol": vol, "a0": a0, "model_path": str(model),
            "model": read_model(model), "labels": jaw_labels(ph, vol)}


def _internal(points, a0):
    """LPS -> internal mm through the phantom's affine (the inverse of ct_inputs.to_lps)."""
    inv = np.linalg.inv(a0)
    idx = np.asarray(points) @ inv[:3, :3].T + inv[:3, 3]
    return idx[:, ::-1] * np.array(SPACING)[::-1]


def test_labels_travel_into_the_model(case):
    m = case["model"]
    assert np.array_equal(m["labels/volume"], case["labels"])
    hit = m["skull/hit"].astype(bool)
    z = _internal(m["skull/vertices"], case["a0"])[:, 2]
    ph = case["phantom"]
    truth = np.where(z > ph.z_jaw + ph.jaw_gap / 2, 2, 1)
    assert np.array_equal(m["skull/label"][hit], truth[hit])
    assert {1, 2} <= set(np.unique(m["skull/label"][hit]).tolist())


def test_label_segment_moves_exactly_the_bone_it_labels(case, tmp_path):
    """label = 2 selects the mandible's attachment points: those the phantom's geometry puts below the
    jaw gap; a box around them (LPS) gives the same scene and the same face; label = 1 moves the cranium."""
    m, ph = case["model"], case["phantom"]
    zcut = PHANTOM_ORIGIN[2] - (ph.z_jaw + ph.jaw_gap / 2)          # LPS z of the middle of the jaw gap
    by_label = Scene(m, parse_plan(PLAN.format(region="label = 2")))
    by_box = Scene(m, parse_plan(PLAN.format(region=f"box_min_mm = [-1e4, -1e4, -1e4]\n"
                                                    f"box_max_mm = [1e4, 1e4, {zcut}]")))
    hit = m["skull/hit"].astype(bool)
    below = hit & (m["skull/vertices"][:, 2] < zcut)
    assert np.array_equal(by_label.moving_skull, below)
    assert np.array_equal(by_box.moving_skull, below)
    cranium = Scene(m, parse_plan(PLAN.format(region="label = 1")))
    assert np.array_equal(cranium.moving_skull, hit & ~below)
    # cut by a plane: only the mandible's left half (LPS +x is the patient's left)
    centre_x = m["skull/vertices"][below, 0].mean()
    half = Scene(m, parse_plan(PLAN.format(region=f"label = 2\nhalfspaces = [{{point_mm = [{centre_x}, 0, 0], "
                                                  f"normal = [1, 0, 0]}}]")))
    assert np.array_equal(half.moving_skull, below & (m["skull/vertices"][:, 0] >= centre_x))
    results = {}
    for name, region in (("label", "label = 2"), ("box", f"box_max_mm = [1e4, 1e4, {zcut}]")):
        plan = tmp_path / f"{name}.toml"
        plan.write_text(PLAN.format(region=region))
        results[name] = run_simulation(case["model_path"], str(plan), str(tmp_path / f"{name}.h5"))
    assert np.abs(results["label"]).max() > 1.0
    # the same scene solved twice: equal to the solver's rounding (a parallel MUMPS solve and the
    # spring CG are not bit-reproducible across runs on 2 ranks)
    np.testing.assert_allclose(results["label"], results["box"], rtol=0, atol=1e-9)


def test_label_segment_without_label_map_refused(case, tmp_path):
    m = dict(case["model"])
    del m["skull/label"]
    with pytest.raises(InputError, match="names label 2, but the model has no label map"):
        Scene(m, parse_plan(PLAN.format(region="label = 2")))
    with pytest.raises(InputError, match="label must be a label value"):
        parse_plan(PLAN.format(region="label = 0"))



def test_teeth_named_by_a_label(case):
    """[[teeth]] label = 2: exactly the attachments (main springs and rays) on the bone
    the map labels 2 slide, besides the model's enamel teeth; the face changes; a
    model without a label map is refused in one line."""
    m = case["model"]
    segment = PLAN.format(region="label = 2")
    plain = Scene(m, parse_plan(segment))
    named = Scene(m, parse_plan(segment + '[[teeth]]\nlabel = 2\n'))
    hit = m["skull/hit"].astype(bool)
    want = plain.skull_teeth | (hit & (m["skull/label"] == 2))
    assert np.array_equal(named.skull_teeth, want) and want.sum() > plain.skull_teeth.sum() + 20
    assert named.springs.rays["teeth"].sum() > plain.springs.rays["teeth"].sum() + 20
    disp = []
    for scene in (plain, named):
        disp.append(next(scene.steps()).skin_displacement)
        scene.close()
    assert np.abs(disp[1] - disp[0]).max() > 0.1
    bare = dict(m)
    del bare["skull/label"]
    with pytest.raises(InputError, match=r"a \[\[teeth\]\] region names label 2, but the model has no label map"):
        Scene(bare, parse_plan(PLAN.format(region="box_min_mm = [-1e4, -1e4, -1e4]") + "[[teeth]]\nlabel = 2\n"))

def test_bad_label_maps(case, tmp_path, capsys):
    f = case["folder"]
    out = tmp_path / "m.h5"
    small = tmp_path / "small.nii.gz"
    write_itk_volume(small, np.ones((4, 8, 8), np.uint8), np.eye(4))
    npz = tmp_path / "labels.npz"
    np.savez(npz, labels=case["labels"])
    frac = tmp_path / "frac.nrrd"
    write_itk_volume(frac, np.full((4, 8, 8), 0.5, np.float32), np.eye(4))
    for labels, needle in ((small, "not on the CT's grid"), (npz, "an .npz label map has no geometry"),
                           (tmp_path / "none.nii", "no such file")):
        rc = cli.main(["preprocess", str(f / "ct"), "--out", str(out), "--labels", str(labels)])
        err = capsys.readouterr().err
        assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err
        assert not out.exists()
    ct = tmp_path / "ct.npz"
    np.savez(ct, volume=case["vol"], spacing_mm=SPACING, intensity_offset=0.0)
    np.savez(npz, labels=case["labels"][:-1])
    rc = cli.main(["preprocess", str(ct), "--out", str(out), "--labels", str(npz)])
    assert rc == 2 and "differs from the CT's" in capsys.readouterr().err
    np.savez(npz, labels=case["labels"] * 0.5)
    rc = cli.main(["preprocess", str(ct), "--out", str(out), "--labels", str(npz)])
    assert rc == 2 and "whole numbers" in capsys.readouterr().err


def _sample(image_array, image, points):
    """Trilinear HU of SimpleITK's image at LPS points (its own index <-> physical mapping)."""
    from scipy.ndimage import map_coordinates
    idx = np.array([image.TransformPhysicalPointToContinuousIndex([float(v) for v in p]) for p in points])
    return map_coordinates(image_array, idx[:, ::-1].T, order=1, mode="nearest")


def test_result_and_exports_in_patient_coordinates(case, tmp_path):
    """The result, its XDMF and the exported PLY lie on the CT as SimpleITK (GDCM) places it."""
    import SimpleITK as sitk
    import vtk
    from vtkmodules.util.numpy_support import vtk_to_numpy
    m = case["model"]
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN.format(region="label = 2"))
    out = tmp_path / "result.h5"
    run_simulation(case["model_path"], str(plan), str(out))
    if not ROOT:
        return
    with ResultFile(out) as r:
        assert r.attrs["coordinate_frame"] == "LPS"
        assert np.allclose(r.attrs["ct_affine"], m["attrs"]["ct_affine"])
        assert np.allclose(r.attrs["anterior"], [0, -1, 0]) and np.allclose(r.attrs["superior"], [0, 0, 1])
        np.testing.assert_array_equal(r.initial_skin, m["skin/vertices"])
        after = r.step()["skin"]
    assert cli.main(["export", str(out), "--format", "ply", "--out", str(tmp_path / "face")]) == 0
    import pyvista
    before = pyvista.read(str(tmp_path / "face_skin_before.ply")).points
    moved = pyvista.read(str(tmp_path / "face_skin_after.ply")).points
    np.testing.assert_allclose(before, m["skin/vertices"], atol=1e-4)
    np.testing.assert_allclose(moved, after, atol=1e-4)
    # the exported skin sits on the CT's skin where GDCM puts the CT: air just outside, tissue just inside
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(case["folder"] / "ct")))
    image = reader.Execute()
    hu = sitk.GetArrayFromImage(image).astype(float)
    n = m["skin/normals"]
    outside = _sample(hu, image, before + 2.5 * n)
    inside = _sample(hu, image, before - 2.5 * n)
    assert np.mean(outside < -700) > 0.97 and np.mean(inside > -300) > 0.97, (np.mean(outside < -700),
                                                                              np.mean(inside > -300))
    # sensitivity (the phantom is an ellipsoid, nearly symmetric under mirrors: shifts are what show): the
    # mesh at index x spacing (the old frame) or 5 mm off along the face direction does not
    index_mm = _internal(before, case["a0"])
    for wrong, normals in ((index_mm, n * [-1, 1, -1]), (before + [0, -5, 0], n)):
        assert np.mean((_sample(hu, image, wrong + 2.5 * normals) < -700)
                       & (_sample(hu, image, wrong - 2.5 * normals) > -300)) < 0.8
    # the XDMF shows the same LPS positions
    xdmf = vtk.vtkXdmfReader()
    xdmf.SetFileName(str(tmp_path / "result.xdmf"))
    xdmf.UpdateInformation()
    xdmf.UpdateTimeStep(1.0)
    pts = vtk_to_numpy(xdmf.GetOutputDataObject(0).GetPoints().GetData())
    np.testing.assert_allclose(pts, after, atol=1e-9)


def test_npz_model_keeps_its_frame(tmp_path):
    """An .npz input writes CT-index-mm positions and the npz anatomical vectors, as before."""
    ph = Phantom((24, 48, 48), SPACING)
    np.savez(tmp_path / "ct.npz", volume=ph.volume(), spacing_mm=ph.spacing, intensity_offset=0.0)
    assert cli.main(["preprocess", str(tmp_path / "ct.npz"), "--out", str(tmp_path / "m.h5"),
                     "--z-range", "10,36"]) == 0
    m = read_model(tmp_path / "m.h5")
    assert m["attrs"]["coordinate_frame"] == "CT-index-mm"
    assert np.allclose(m["attrs"]["anterior"], [0, -1, 0]) and np.allclose(m["attrs"]["superior"], [0, 0, -1])
    z = m["skin/vertices"][:, 2]
    assert z.min() >= 10 - 1e-9 and z.max() <= 36 + 1e-9
    assert np.allclose(m["range_attrs"]["to_model_frame"], np.eye(4))
    assert np.allclose(to_lps(m["skin/vertices"], phantom_affine(SPACING), SPACING)[:, 2],
                       PHANTOM_ORIGIN[2] - z)


def test_cropped_label_map_is_placed_on_the_ct_grid(case, tmp_path, capsys):
    """A label map cut to its labels' extent (as 3D Slicer exports segmentations) lands where it belongs;
    one half a voxel off is refused."""
    f = case["folder"]
    a0 = case["a0"]
    labels_stored, a = variant(case["labels"], a0, (0, 1, 2), (0, 2))
    nz = np.flatnonzero(labels_stored.any(axis=(1, 2)))
    ny = np.flatnonzero(labels_stored.any(axis=(0, 2)))
    k0, j0 = nz[0], ny[0]
    crop = labels_stored[k0:nz[-1] + 1, j0:ny[-1] + 1, :]
    a_crop = a.copy()
    a_crop[:3, 3] = a[:3, :3] @ [k0, j0, 0] + a[:3, 3]
    write_itk_volume(tmp_path / "crop.nrrd", crop, a_crop)
    out = tmp_path / "m.h5"
    assert cli.main(["preprocess", str(f / "ct"), "--out", str(out), "--labels", str(tmp_path / "crop.nrrd"),
                     "--triangles", "600"]) == 0
    assert np.array_equal(read_model(out)["labels/volume"], case["labels"])
    a_off = a_crop.copy()
    a_off[:3, 3] += 0.5 * a[:3, 0]
    write_itk_volume(tmp_path / "off.nrrd", crop, a_off)
    rc = cli.main(["preprocess", str(f / "ct"), "--out", str(tmp_path / "n.h5"), "--labels",
                   str(tmp_path / "off.nrrd")])
    assert rc == 2 and "not on the CT's grid" in capsys.readouterr().err


@pytest.fixture(scope="module")
def npz_model(case):
    """The same phantom as .npz (CT-index-mm), preprocessed with the same options."""
    folder = case["folder"]
    np.savez(folder / "ct.npz", volume=case["vol"], spacing_mm=SPACING, intensity_offset=0.0)
    assert cli.main(["preprocess", str(folder / "ct.npz"), "--out", str(folder / "npz.h5"),
                     "--triangles", "1200"]) == 0
    return read_model(folder / "npz.h5")


def _run(model, text):
    scene = Scene(model, parse_plan(text))
    *_, last = scene.steps()
    return scene, last.skin_displacement


@pytest.mark.parametrize("init, springs", [("lsq", "coupled"), ("seed", "paper"), ("range", "coupled")])
def test_surgery_is_the_same_in_patient_coordinates(case, npz_model, init, springs):
    """The solve in LPS (range-map surface evaluated through to_model_frame) equals the solve in
    CT-index-mm mapped by the rotation between them: the same plan, written in each frame."""
    m, m0, ph = case["model"], npz_model, case["phantom"]
    rot = m["range_attrs"]["to_model_frame"][:3, :3]
    assert np.allclose(rot, np.diag([-1.0, 1.0, -1.0]))
    z_int = ph.z_jaw + ph.jaw_gap / 2
    body = ("translation_mm = [{t}]\n[boundary]\nmode = \"auto\"\nmargin_mm = 10.0\n[loading]\nsteps = 2\n"
            f"initialisation = \"{init}\"\nspring_model = \"{springs}\"\n")
    plan_npz = ("[[segment]]\nname = \"jaw\"\nbox_min_mm = [-1e4, -1e4, %r]\nbox_max_mm = [1e4, 1e4, 1e4]\n" % z_int
                + body.format(t="1.0, -4.0, 2.0"))
    plan_lps = ("[[segment]]\nname = \"jaw\"\nbox_min_mm = [-1e4, -1e4, -1e4]\nbox_max_mm = [1e4, 1e4, %r]\n"
                % (PHANTOM_ORIGIN[2] - z_int) + body.format(t="-1.0, -4.0, -2.0"))
    s0, d0 = _run(m0, plan_npz)
    s1, d1 = _run(m, plan_lps)
    assert np.array_equal(s0.moving_skull, s1.moving_skull) and s0.moving_skull.any()
    for name in s0.init_report:
        np.testing.assert_allclose(s1.init_report[name], s0.init_report[name], rtol=1e-9, atol=1e-12)
    assert np.abs(d0).max() > 0.5
    np.testing.assert_allclose(d1, d0 @ rot.T, rtol=0, atol=1e-8 * np.abs(d0).max())
