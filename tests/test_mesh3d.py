"""Signed distance between skins, and the glTF / VTP exports read back by VTK."""
import os

import numpy as np
import pytest
import synthetic_face as sf

from facepetsc.outputs import mesh3d, views


def _sphere(radius=50.0, res=160):
    pv = views.pyvista()
    s = pv.Sphere(radius=radius, center=(10.0, 20.0, 30.0), theta_resolution=res, phi_resolution=res)
    return np.asarray(s.points, float), s.faces.reshape(-1, 4)[:, 1:]


@pytest.mark.parametrize("flip", [False, True], ids=["outward", "inward-ordered"])
def test_signed_distance_of_a_translated_sphere(flip):
    pts, tri = _sphere()
    tri = tri[:, ::-1] if flip else tri
    t = np.array([0.0, -4.0, 0.0])
    sd = views.signed_distance(pts, tri, pts + t)
    centre = np.array([10.0, 20.0, 30.0])
    expected = np.linalg.norm(pts + t - centre, axis=1) - 50.0
    assert np.abs(sd - expected).max() < 0.02
    front = np.argmin(pts[:, 1])                     # the -y pole moves 4 mm outward, the +y pole 4 mm in
    back = np.argmax(pts[:, 1])
    assert abs(sd[front] - 4.0) < 0.02 and abs(sd[back] + 4.0) < 0.02


def test_signed_distance_of_a_grown_sphere_and_of_the_face():
    pts, tri = _sphere()
    centre = np.array([10.0, 20.0, 30.0])
    grown = centre + (pts - centre) * 52.0 / 50.0
    assert np.abs(views.signed_distance(pts, tri, grown) - 2.0).max() < 0.02
    # the analytic face moved 3 mm forward: its front (midline, lips) reads +3 cos(angle of the normal)
    verts, ftri, hl = sf.face_mesh()
    ant = sf.frame()[0]
    sd = views.signed_distance(verts, ftri, verts + 3.0 * ant)
    flat = (np.abs(hl[:, 1]) < 1.0) & (hl[:, 0] < -40.0) & (hl[:, 0] > -47.0)    # chin front, slope 1/3
    assert np.allclose(sd[flat], 3.0 / np.sqrt(1 + (1 / 3) ** 2), atol=0.05)


@pytest.fixture(scope="module")
def face_result(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("mesh3d") / "face.h5")
    info = sf.write_face_result(path, move_mm=8.0, soft_ratio=0.9, bone=True)
    return path, info


def _read_mesh(path):
    pv = views.pyvista()
    m = pv.read(path)
    while hasattr(m, "n_blocks"):
        m = m[0]
    return m


def test_vtp_read_back_by_vtk(face_result, tmp_path):
    path, info = face_result
    files = mesh3d.export_3d(path, "vtp", out=str(tmp_path) + "/")
    assert set(files) == {"skin_before", "skin_after", "bone_before", "bone_after"}
    before, after = _read_mesh(files["skin_before"]), _read_mesh(files["skin_after"])
    assert np.allclose(before.points, info["skin"], atol=1e-4)
    assert np.allclose(after.points, info["skin"] + info["displacement"], atol=1e-4)
    assert np.allclose(after.point_data["displacement_mm"], info["displacement"], atol=1e-5)
    sd = after.point_data["signed_distance_mm"]
    assert sd.max() > 5.0 and np.all(np.isfinite(sd))
    assert str(after.field_data["coordinate_frame"][0]) == "CT-index-mm"
    bone = _read_mesh(files["bone_after"])
    seg = bone.point_data["segment"]
    d = bone.point_data["displacement_mm"]
    assert np.allclose(d[seg == 0] @ info["frame"][0], 8.0) and np.allclose(d[seg == -1], 0.0)


def test_glb_read_back_by_vtk(face_result, tmp_path):
    path, info = face_result
    files = mesh3d.export_3d(path, "glb", out=str(tmp_path / "x"))
    assert files["skin_after"].endswith("x_skin_after.glb")
    after = _read_mesh(files["skin_after"])
    T = mesh3d.gltf_transform(info["frame"])
    want = (info["skin"] + info["displacement"]) @ T[:3, :3].T
    assert np.allclose(after.points, want, atol=1e-6)
    assert np.allclose(after.point_data["_DISPLACEMENT_MM"], info["displacement"], atol=1e-5)
    assert "_SIGNED_DISTANCE_MM" in after.point_data and "_FREE" in after.point_data
    # the viewer frame: +Y is the top of the head, +Z the face direction
    assert np.allclose(T[:3, :3] @ info["frame"][1], [0, 0.001, 0])
    assert np.allclose(T[:3, :3] @ info["frame"][0], [0, 0, 0.001])


def test_glb_is_not_a_mirror_image(tmp_path):
    """A DICOM (LPS) result: the patient's left is +x, anterior -y, superior +z. glTF's +X
    (Y x Z, right-handed with the face towards +Z) must be the patient's left."""
    lps = sf.frame(anterior=(0.0, -1.0, 0.0), superior=(0.0, 0.0, 1.0))
    path = str(tmp_path / "lps.h5")
    info = sf.write_face_result(path, fr=lps)
    T = mesh3d.gltf_transform(lps)[:3, :3]
    assert np.linalg.det(T) > 0
    after = _read_mesh(mesh3d.export_3d(path, "glb", out=str(tmp_path) + "/")["skin_before"])
    skin = info["skin"]
    mid = np.abs(info["hl"][:, 1]) < 1e-9
    left = skin[:, 0] > skin[mid, 0].max() + 20.0          # markers on the patient's left cheek (LPS +x)
    x = np.asarray(after.points)[:, 0]
    assert left.sum() > 10 and x[left].min() > x[mid].max() + 0.02      # ... at glTF +X, 20 mm (0.02 m) out
    assert np.allclose(x, 0.001 * skin[:, 0], atol=1e-6)


def test_export_without_bone_and_bad_format(tmp_path):
    from facepetsc.errors import InputError
    path = str(tmp_path / "nobone.h5")
    sf.write_face_result(path, with_skull=False)
    files = mesh3d.export_3d(path, "vtp", out=str(tmp_path) + "/")
    assert set(files) == {"skin_before", "skin_after"}
    with pytest.raises(InputError, match="choose one of"):
        mesh3d.export_3d(path, "fbx")


def test_export_command_glb_vtp(face_result, tmp_path):
    from facepetsc import cli
    path, _ = face_result
    for fmt in ("glb", "vtp"):
        assert cli.main(["export", path, "--format", fmt, "--skull", "--out", str(tmp_path) + "/"]) == 0
    names = sorted(os.listdir(tmp_path))
    assert names == sorted(f"face_{s}_{w}.{f}" for s in ("skin", "bone") for w in ("before", "after")
                           for f in ("glb", "vtp"))


def test_render_draws_the_bone_surface_with_the_moving_segment_coloured(face_result, tmp_path):
    import cv2

    from facepetsc.outputs import render
    path, _ = face_result
    png = str(tmp_path / "bone.png")
    layout = render.render_result(path, png, size=(900, 600), skull=True)
    img = cv2.imread(png)[..., ::-1].astype(int)

    def coloured(col):
        """pixels of the first segment's orange (shaded): red well above green and blue"""
        x0, y0, x1, y1 = layout.panels[("skull", col)]
        p = img[y0:y1, x0:x1]
        return int(((p[..., 0] - p[..., 1] > 40) & (p[..., 0] - p[..., 2] > 60)).sum())
    assert coloured("after") > 100 and coloured("before") < 10
