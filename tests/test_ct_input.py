"""CT as scanners and research tools write it (issue 11): DICOM geometry from the tags in every
orientation and slice order, multi-frame and compressed DICOM, NIfTI and NRRD, bad inputs."""
import json
import os
import shutil

import numpy as np
import pytest
from ct_inputs import PHANTOM_ORIGIN, VARIANTS, phantom_affine, shuffled_names, to_lps, variant

from facepetsc import cli
from facepetsc.preprocess.dicom import DicomError, read_dicom, write_dicom
from facepetsc.preprocess.formats import FormatError, read_itk_volume, write_itk_volume
from facepetsc.preprocess.orientation import OrientationError, to_internal
from facepetsc.preprocess.phantom import Phantom
from facepetsc.schema import read_model

SPACING = (2.0, 1.0, 1.0)


@pytest.fixture(scope="module")
def small():
    """A small phantom (internal frame) and its affine to LPS."""
    return Phantom((10, 28, 24), SPACING).volume(), phantom_affine(SPACING)


def _sitk_affine(image):
    """Index (k, j, i) -> LPS from SimpleITK's own reading: the independent reference."""
    direction = np.array(image.GetDirection()).reshape(3, 3)
    spacing = np.array(image.GetSpacing())
    a = np.eye(4)
    for ax in range(3):
        a[:3, ax] = direction[:, 2 - ax] * spacing[2 - ax]
    a[:3, 3] = image.GetOrigin()
    return a


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_dicom_geometry_from_tags(tmp_path, small, name):
    """Every orientation and slice order, shuffled file names: the tags give the affine SimpleITK
    (GDCM) reads, and reorientation gives back the phantom's voxels and affine exactly."""
    import SimpleITK as sitk
    vol, a0 = small
    v, a = variant(vol, a0, *VARIANTS[name])
    folder = tmp_path / "series"
    write_dicom(folder, v, a, names=shuffled_names(v.shape[0]))
    got = read_dicom(folder)
    if not np.allclose(got.affine[:3, 0], a[:3, 0]):
        # the reader orders slices along row x column, whatever order they were written in
        v, a = variant(v, a, (0, 1, 2), (0,))
    assert np.array_equal(got.data, v.astype(np.float32))
    assert np.allclose(got.affine, a, atol=1e-9)
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(folder)))
    image = reader.Execute()
    assert np.allclose(_sitk_affine(image), got.affine, atol=1e-6)
    assert np.array_equal(sitk.GetArrayFromImage(image), v)
    data, geo, _ = to_internal(got.data, got.affine)
    assert np.array_equal(data, vol.astype(np.float32))
    assert np.allclose(geo.ct_affine, a0, atol=1e-9)
    assert np.allclose(geo.spacing, SPACING)
    assert np.allclose(geo.anterior, [0, -1, 0]) and np.allclose(geo.superior, [0, 0, 1])
    # internal mm -> LPS is a rotation (no mirror) plus the origin
    assert np.isclose(np.linalg.det(geo.mm_to_frame[:3, :3]), 1.0)
    assert np.allclose(geo.to_frame([0.0, 0.0, 0.0]), a0[:3, 3])


def test_orientation_moves_the_affine(small):
    """Sensitivity: a different flip gives a different affine and the same internal voxels."""
    vol, a0 = small
    v1, a1 = variant(vol, a0, (0, 1, 2), (0,))
    v2, a2 = variant(vol, a0, (0, 1, 2), (1,))
    assert not np.allclose(a1, a2)
    d1, g1, _ = to_internal(v1, a1)
    d2, g2, _ = to_internal(v2, a2)
    assert np.array_equal(d1, d2) and np.allclose(g1.ct_affine, g2.ct_affine)
    # the same array under a wrong affine lands elsewhere
    d3, g3, _ = to_internal(v1, a2)
    assert not np.array_equal(d3, vol)


def test_multiframe_and_compressed_read_the_same(tmp_path, small):
    from pydicom.uid import JPEGLSLossless, RLELossless
    vol, a0 = small
    v, a = variant(vol, a0, *VARIANTS["coronal"])
    ref = None
    for label, kw in (("series", {}), ("enhanced", {"multiframe": True}),
                      ("jpegls", {"transfer_syntax": JPEGLSLossless}), ("rle", {"transfer_syntax": RLELossless}),
                      ("enhanced-jpegls", {"multiframe": True, "transfer_syntax": JPEGLSLossless})):
        got = read_dicom(write_dicom(tmp_path / label, v, a, **kw))
        if ref is None:
            ref = got
        assert np.array_equal(got.data, ref.data), label
        assert np.allclose(got.affine, ref.affine, atol=1e-9), label
    assert "multi-frame" in got.note


@pytest.mark.parametrize("ext", [".nii", ".nii.gz", ".nrrd"])
@pytest.mark.parametrize("name", ["RAS canonical (NIfTI)", "LPS canonical (ITK)", "coronal", "internal"])
def test_nifti_nrrd_geometry(tmp_path, small, ext, name):
    vol, a0 = small
    v, a = variant(vol, a0, *VARIANTS[name])
    path = tmp_path / f"ct{ext}"
    write_itk_volume(path, v, a)
    data, aff = read_itk_volume(path)
    assert np.array_equal(data, v)
    assert np.allclose(aff, a, atol=1e-9)
    internal, geo, _ = to_internal(data, aff)
    assert np.array_equal(internal, vol) and np.allclose(geo.ct_affine, a0, atol=1e-9)


def test_nifti_affine_is_ras_on_disk(tmp_path, small):
    """Independent of SimpleITK's conversion: the NIfTI header's sform is the LPS affine with x, y negated."""
    vol, a0 = small
    path = tmp_path / "ct.nii"
    write_itk_volume(path, vol, a0)
    raw = path.read_bytes()
    srow = np.frombuffer(raw[280:328], "<f4").reshape(3, 4).astype(float)   # srow_x, srow_y, srow_z
    # NIfTI indexes (i, j, k) = array (x, y, z): columns reversed against our (k, j, i)
    want = np.diag([-1.0, -1.0, 1.0]) @ a0[:3]
    assert np.allclose(srow[:, :3], want[:, [2, 1, 0]]) and np.allclose(srow[:, 3], want[:, 3])


def _series(tmp_path, vol, a, name="s", **kw):
    return write_dicom(tmp_path / name, vol, a, **kw)


def _edit(folder, index, **tags):
    import pydicom
    path = os.path.join(folder, sorted(os.listdir(folder))[index])
    ds = pydicom.dcmread(path)
    for key, value in tags.items():
        if value is None:
            delattr(ds, key)
        else:
            setattr(ds, key, value)
    ds.save_as(path)


def _damage(folder, index, how):
    path = os.path.join(folder, sorted(os.listdir(folder))[index])
    raw = bytearray(open(path, "rb").read())
    if how == "truncate":
        raw = raw[: len(raw) - 300]
    elif how == "garble":
        raw[300:340] = b"\xff" * 40
    with open(path, "wb") as f:
        f.write(bytes(raw))


def _tilted(a, deg):
    t = a.copy()
    t[:3, 0] = t[:3, 0] + np.array([0.0, np.tan(np.radians(deg)) * np.linalg.norm(a[:3, 0]), 0.0])
    return t


def _rotated(a, deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    r = np.eye(4)
    r[:2, :2] = [[c, -s], [s, c]]
    return r @ a


BAD_SERIES = {
    "gantry tilt": (lambda tp, v, a: _series(tp, v, _tilted(a, 15.0)), "gantry tilt of 15.0 deg"),
    "tilt tag": (lambda tp, v, a: _edit(_series(tp, v, a), 0, GantryDetectorTilt=15.0) or tp / "s",
                 "GantryDetectorTilt"),
    "oblique": (lambda tp, v, a: _series(tp, v, _rotated(a, 10.0)), "oblique orientation"),
    "mixed orientation": (lambda tp, v, a: _edit(_series(tp, v, a), 3, ImageOrientationPatient=[1, 0, 0, 0, 0, -1])
                          or tp / "s", "mixed ImageOrientationPatient"),
    "MR": (lambda tp, v, a: _series(tp, v, a, modality="MR"), "modality MR, not CT"),
    "truncated slice": (lambda tp, v, a: _damage(_series(tp, v, a), 4, "truncate") or tp / "s", "truncated"),
    "no ImagePositionPatient": (lambda tp, v, a: _edit(_series(tp, v, a), 2, ImagePositionPatient=None) or tp / "s",
                                "no ImagePositionPatient"),
    "garbled header": (lambda tp, v, a: _damage(_series(tp, v, a), 5, "garble") or tp / "s", "slice0005.dcm"),
    "no PixelSpacing": (lambda tp, v, a: _edit(_series(tp, v, a), 1, PixelSpacing=None) or tp / "s",
                        "no PixelSpacing"),
}


def _read_internal(path):
    got = read_dicom(path)
    return to_internal(got.data, got.affine)


@pytest.mark.parametrize("case", sorted(BAD_SERIES))
def test_bad_dicom_refused_in_one_line(tmp_path, small, case):
    vol, a0 = small
    make, needle = BAD_SERIES[case]
    folder = make(tmp_path, vol, a0)
    with pytest.raises((DicomError, OrientationError)) as err:
        _read_internal(folder)
    msg = str(err.value)
    assert needle in msg and "\n" not in msg, msg


def test_missing_codec_named(tmp_path, small, monkeypatch):
    from pydicom.pixels.decoders.base import get_decoder
    from pydicom.uid import JPEGLSLossless
    vol, a0 = small
    folder = _series(tmp_path, vol, a0, transfer_syntax=JPEGLSLossless)
    decoder = get_decoder(JPEGLSLossless)
    monkeypatch.setattr(decoder, "_available", {})
    monkeypatch.setattr(decoder, "_unavailable", {"pyjpegls": ("pyjpegls",)})
    with pytest.raises(DicomError, match="JPEG-LS Lossless.*no decoder installed.*pyjpegls"):
        read_dicom(folder)


def test_series_choice_and_modality_override(tmp_path, small):
    import pydicom
    vol, a0 = small
    s = _series(tmp_path, vol, a0)
    o = _series(tmp_path, vol[:, :20, :20], a0, name="o")
    shutil.copy(os.path.join(o, "slice0000.dcm"), os.path.join(s, "other.dcm"))
    with pytest.raises(DicomError, match="several DICOM series.*--series"):
        read_dicom(s)
    uid = pydicom.dcmread(os.path.join(s, "slice0001.dcm")).SeriesInstanceUID
    assert np.array_equal(read_dicom(s, series=uid).data, vol.astype(np.float32)[::1])
    mr = _series(tmp_path, vol, a0, name="mr", modality="MR")
    assert read_dicom(mr, modalities=("CT", "MR")).data.shape == vol.shape


def test_bad_itk_files(tmp_path):
    bad = tmp_path / "ct.nii"
    bad.write_bytes(b"not a nifti" * 40)
    with pytest.raises(FormatError, match="cannot read as NIfTI/NRRD"):
        read_itk_volume(bad)
    import SimpleITK as sitk
    flat = tmp_path / "flat.nrrd"
    sitk.WriteImage(sitk.Image(8, 8, sitk.sitkInt16), str(flat))
    with pytest.raises(FormatError, match="3-D scalar"):
        read_itk_volume(flat)


# ---- the whole preprocess on every input kind (CLI) ----

MODEL_SHAPE = (32, 64, 64)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The phantom as .npz (CT-index-mm) preprocessed with the automatic face range."""
    folder = tmp_path_factory.mktemp("ref")
    ph = Phantom(MODEL_SHAPE, SPACING)
    np.savez(folder / "ct.npz", volume=ph.volume(), spacing_mm=ph.spacing, intensity_offset=0.0)
    assert cli.main(["preprocess", str(folder / "ct.npz"), "--out", str(folder / "model.h5")]) == 0
    return ph, read_model(folder / "model.h5")


def _assert_same_model(model, ref, affine):
    """Same mesh, springs and vertex positions after mapping CT-index-mm -> LPS by `affine`."""
    ph, m0 = ref
    assert model["attrs"]["coordinate_frame"] == "LPS" and m0["attrs"]["coordinate_frame"] == "CT-index-mm"
    assert len(model["skin/vertices"]) == len(m0["skin/vertices"])
    assert np.array_equal(model["mesh/triangles"], m0["mesh/triangles"])
    assert np.array_equal(model["springs/stiffness"], m0["springs/stiffness"])
    for key in ("skin/vertices", "skull/vertices"):
        want = to_lps(m0[key], affine, SPACING)
        assert np.abs(model[key] - want).max() < 1e-6, key
    assert np.allclose(model["skin/normals"], m0["skin/normals"] * [-1, 1, -1], atol=1e-12)
    assert np.allclose(model["attrs"]["anterior"], [0, -1, 0]) and np.allclose(model["attrs"]["superior"], [0, 0, 1])
    assert np.allclose(m0["attrs"]["superior"], [0, 0, -1])
    assert np.allclose(model["attrs"]["ct_affine"], affine, atol=1e-9)
    # the automatic face range, found in the internal frame, reported in each model's z
    lps, idx = (json.loads(m["attrs"]["parameters"])["face_range"] for m in (model, m0))
    for key in ("nose_tip_z_mm", "chin_end_z_mm", "forehead_end_z_mm"):
        assert abs(lps[key] - (affine[2, 3] - idx[key])) < 1e-9, key


@pytest.mark.parametrize("name", sorted(set(VARIANTS) - {"internal"}))
def test_same_model_in_every_orientation(tmp_path, reference, name):
    """DICOM in every orientation and slice order (shuffled names): the model of the .npz, mapped to LPS."""
    ph, _ = reference
    a0 = phantom_affine(SPACING)
    v, a = variant(ph.volume(), a0, *VARIANTS[name])
    write_dicom(tmp_path / "ct", v, a, names=shuffled_names(v.shape[0], seed=len(name)))
    assert cli.main(["preprocess", str(tmp_path / "ct"), "--out", str(tmp_path / "model.h5")]) == 0
    _assert_same_model(read_model(tmp_path / "model.h5"), reference, a0)


@pytest.mark.parametrize("ext", [".nii.gz", ".nrrd"])
@pytest.mark.parametrize("name", ["RAS canonical (NIfTI)", "coronal"])
def test_nifti_nrrd_give_the_npz_model(tmp_path, reference, ext, name):
    ph, _ = reference
    a0 = phantom_affine(SPACING)
    v, a = variant(ph.volume(), a0, *VARIANTS[name])
    write_itk_volume(tmp_path / f"ct{ext}", v, a)
    assert cli.main(["preprocess", str(tmp_path / f"ct{ext}"), "--out", str(tmp_path / "model.h5")]) == 0
    _assert_same_model(read_model(tmp_path / "model.h5"), reference, a0)


def test_origin_moves_the_model(tmp_path, reference):
    """Sensitivity: another origin moves every vertex by the same offset, nothing else."""
    ph, _ = reference
    shift = np.array([12.5, -3.25, 40.0])
    a = phantom_affine(SPACING, np.asarray(PHANTOM_ORIGIN) + shift)
    write_dicom(tmp_path / "ct", ph.volume(), a)
    assert cli.main(["preprocess", str(tmp_path / "ct"), "--out", str(tmp_path / "model.h5")]) == 0
    m = read_model(tmp_path / "model.h5")
    want = to_lps(reference[1]["skin/vertices"], phantom_affine(SPACING), SPACING) + shift
    assert np.abs(m["skin/vertices"] - want).max() < 1e-6


def test_z_range_in_patient_coordinates(tmp_path, reference):
    """--z-range is read along the model's z: LPS z for DICOM."""
    ph, _ = reference
    a0 = phantom_affine(SPACING)
    write_dicom(tmp_path / "ct", ph.volume(), a0)
    top = PHANTOM_ORIGIN[2]                                 # internal slice 0 is the top of the head
    npz = tmp_path / "ct.npz"
    np.savez(npz, volume=ph.volume(), spacing_mm=ph.spacing, intensity_offset=0.0)
    # negative numbers: the = form, so argparse does not take them for an option
    assert cli.main(["preprocess", str(tmp_path / "ct"), "--out", str(tmp_path / "a.h5"),
                     f"--z-range={top - 50},{top - 10}"]) == 0
    assert cli.main(["preprocess", str(npz), "--out", str(tmp_path / "b.h5"), "--z-range", "10,50"]) == 0
    a, b = read_model(tmp_path / "a.h5"), read_model(tmp_path / "b.h5")
    assert np.abs(a["skin/vertices"] - to_lps(b["skin/vertices"], a0, SPACING)).max() < 1e-6
    z = a["skin/vertices"][:, 2]
    assert z.min() >= top - 50 - 1e-9 and z.max() <= top - 10 + 1e-9


def _cli_refuses(tmp_path, capsys, argv, needle):
    out = tmp_path / "refused.h5"
    rc = cli.main(["preprocess"] + [str(a) for a in argv] + ["--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert needle in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert not out.exists() and not [f for f in os.listdir(tmp_path) if f.startswith(".refused")]


@pytest.mark.parametrize("case", sorted(BAD_SERIES))
def test_bad_dicom_cli_exit_2(tmp_path, capsys, small, case):
    vol, a0 = small
    make, needle = BAD_SERIES[case]
    _cli_refuses(tmp_path, capsys, [make(tmp_path, vol, a0)], needle)


def test_missing_codec_cli_exit_2(tmp_path, capsys, small, monkeypatch):
    from pydicom.pixels.decoders.base import get_decoder
    from pydicom.uid import JPEGLSLossless
    vol, a0 = small
    folder = _series(tmp_path, vol, a0, transfer_syntax=JPEGLSLossless)
    decoder = get_decoder(JPEGLSLossless)
    monkeypatch.setattr(decoder, "_available", {})
    monkeypatch.setattr(decoder, "_unavailable", {"pyjpegls": ("pyjpegls",), "pylibjpeg": ("pylibjpeg-libjpeg",)})
    _cli_refuses(tmp_path, capsys, [folder],
                 "no decoder installed (pydicom's plugins for it: pyjpegls - requires pyjpegls")


def test_unreadable_file_among_good_ones_named(tmp_path, capsys, small):
    vol, a0 = small
    folder = _series(tmp_path, vol, a0)
    path = os.path.join(folder, "slice0004.dcm")
    raw = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(raw[:128] + b"XXXX" + raw[132:])              # the DICOM marker garbled
    _cli_refuses(tmp_path, capsys, [folder], "not readable as DICOM here: slice0004.dcm")
    # a stray non-DICOM file beside a complete series is skipped
    _series(tmp_path, vol, a0, name="ok")
    (tmp_path / "ok" / "README.txt").write_text("scanner notes")
    from facepetsc.preprocess.ct_io import read_volume
    assert "1 non-image file(s) skipped" in read_volume(tmp_path / "ok").note


def test_face_direction_refused_for_oriented_input(tmp_path, capsys, small):
    vol, a0 = small
    _cli_refuses(tmp_path, capsys, [_series(tmp_path, vol, a0), "--face-direction", "+x"], "carries its orientation")


def test_not_hu_nifti_needs_offset(tmp_path, capsys, small):
    vol, a0 = small
    write_itk_volume(tmp_path / "raw.nii", (vol + 1024).astype(np.int16), a0)
    _cli_refuses(tmp_path, capsys, [tmp_path / "raw.nii"], "--intensity-offset")


def test_signed_pixels_and_nested_folder(tmp_path, small):
    """Signed stored values (HU stored directly, intercept 0) read the same; a parent folder is named."""
    import pydicom
    vol, a0 = small
    folder = _series(tmp_path / "study", vol, a0)
    for name in os.listdir(folder):
        path = os.path.join(folder, name)
        ds = pydicom.dcmread(path)
        ds.PixelRepresentation = 1
        ds.RescaleIntercept = 0
        ds.PixelData = vol[int(ds.InstanceNumber) - 1].astype("<i2").tobytes()
        ds.save_as(path)
    data, _, _ = _read_internal(folder)
    assert np.array_equal(data, vol.astype(np.float32))
    with pytest.raises(DicomError, match="sub-folders are not searched"):
        read_dicom(tmp_path / "study")


def test_tiny_obliquity_kept_exactly(tmp_path, small):
    """Direction cosines a hair off the axes (rounding in real headers) are accepted, and the map to LPS
    is the file's own affine, not the snapped one."""
    vol, a0 = small
    a = _rotated(a0, 0.05)
    got = read_dicom(write_dicom(tmp_path / "s", vol, a))
    data, geo, _ = to_internal(got.data, got.affine)
    assert np.array_equal(data, vol.astype(np.float32))
    idx = np.array([[3.0, 5.0, 7.0], [9.0, 27.0, 1.0]])
    mm = idx[:, ::-1] * np.array(SPACING)[::-1]
    np.testing.assert_allclose(geo.to_frame(mm), idx @ a[:3, :3].T + a[:3, 3], atol=1e-9)
    with pytest.raises(OrientationError, match="oblique"):
        to_internal(got.data, _rotated(a0, 0.2))
