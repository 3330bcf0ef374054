"""Signed distance between skins, and the glTF / VTP exports read back by VTK."""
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


def test_export_without_bone_and_bad_format(tmp_path):
    from facepetsc.errors import InputError
    path = str(tmp_path / "nobone.h5")
    sf.write_face_result(path, with_skull=False)
    files = mesh3d.export_3d(path, "vtp", out=str(tmp_path) + "/")
    assert set(files) == {"skin_before", "skin_after"}
    with pytest.raises(InputError, match="choose one of"):
        mesh3d.export_3d(path, "fbx")
