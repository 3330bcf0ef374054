"""The skin under the chin and down the neck (--chart capsule) on the phantom with a chin that
turns under (Phantom(neck=True)): the mesh holds it, within 0.5 mm of the phantom's known skin."""
import numpy as np
import pytest

from facepetsc import cli
from facepetsc.cylinder import CylinderSurface
from facepetsc.mesh import check_planar_mesh
from facepetsc.preprocess import pipeline
from facepetsc.preprocess.defaults import default_params
from facepetsc.preprocess.phantom import Phantom, write_phantom
from facepetsc.schema import read_model

SHAPE = (64, 96, 96)


@pytest.fixture(scope="module")
def neck(tmp_path_factory):
    ph = Phantom(shape=SHAPE, neck=True)
    ct = tmp_path_factory.mktemp("neck") / "ct.npz"
    write_phantom(ct, ph)
    cyl = pipeline.run_pipeline(str(ct), default_params(chart="cylinder", triangles=1500))
    cap = pipeline.run_pipeline(str(ct), default_params(chart="capsule", triangles=1500))
    return ph, ct, cyl, cap


def below_cylinder(cyl, cap):
    """The capsule mesh's vertices (bool) the cylinder cannot hold: below the cylinder mesh's lowest
    vertex, or on the fan's rows facing down (towards +z, the neck: the chin's underside)."""
    model, info = cap
    P, n, v = model["skin/vertices"], model["skin/normals"], model["mesh/uv"][:, 1]
    return (P[:, 2] > cyl[0]["skin/vertices"][:, 2].max() + 1e-6) | ((v > info["chart"]["fan_start_mm"])
                                                                   & (n[:, 2] > 0.5))


def test_phantom_without_neck_is_unchanged():
    """The variant leaves the suite's phantom alone: the skin is still the head and nose ellipsoids."""
    ph = Phantom()
    p = np.random.default_rng(1).uniform(0, 96, (200, 3))
    assert np.array_equal(ph.d_skin(p), np.minimum(ph.d_head(p), ph.d_nose(p)))


def chin_underside(ph, n=12):
    """Points (n, 3) of the phantom's known skin under the chin, in the mid-sagittal plane: going down
    from inside the head at y in front of the neck, where the skin is first left (bisection)."""
    y = np.linspace(ph.centre[1] - 0.45 * ph.radii[1], ph.neck_axis[1] - ph.neck_radii[1] - 4.0, n)
    lo, hi = np.full(n, ph.centre[2]), np.full(n, ph.shape[0] * ph.spacing[0])

    def pts(z):
        return np.stack([np.full(n, ph.centre[0]), y, z], axis=-1)
    assert np.all(ph.d_skin(pts(lo)) < 0) and np.all(ph.d_skin(pts(hi)) > 0)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        inside = ph.d_skin(pts(mid)) < 0
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    return pts(0.5 * (lo + hi))


def mesh_distance(vertices, triangles, points, k=12):
    """Distance (mm) of points to a triangle mesh, through dense samples of its triangles."""
    from scipy.spatial import cKDTree
    a, b = np.meshgrid(np.linspace(0, 1, k + 1), np.linspace(0, 1, k + 1))
    keep = a + b <= 1 + 1e-12
    bary = np.stack([1 - a[keep] - b[keep], a[keep], b[keep]], axis=1)
    samples = np.einsum("sm,tmj->tsj", bary, vertices[triangles]).reshape(-1, 3)
    return cKDTree(samples).query(points)[0]


def test_capsule_mesh_holds_the_chin_underside(neck):
    ph, _, cyl, cap = neck
    model, info = cap
    check_planar_mesh(model["mesh/uv"], model["mesh/triangles"])
    under = chin_underside(ph)
    # the chin's underside: known skin facing down (towards +z, the neck)
    h = 1e-3
    grad = np.stack([(ph.d_skin(under + h * e) - ph.d_skin(under - h * e)) / (2 * h) for e in np.eye(3)], axis=-1)
    assert np.all(grad[:, 2] / np.linalg.norm(grad, axis=1) > 0.7)
    d_cap = mesh_distance(model["skin/vertices"], model["mesh/triangles"], under)
    d_cyl = mesh_distance(cyl[0]["skin/vertices"], cyl[0]["mesh/triangles"], under)
    assert d_cap.max() < 0.75, d_cap          # the capsule mesh holds it
    assert d_cyl.min() > 2.0, d_cyl           # the cylinder's stops before the chin turns under
    # and the capsule mesh goes on down the front of the neck, >= 15 mm below the cylinder's lowest row
    P = model["skin/vertices"]
    assert P[:, 2].max() >= cyl[0]["skin/vertices"][:, 2].max() + 15.0


def test_capsule_new_region_on_the_known_skin(neck):
    """The new region's vertices and triangle centroids within 0.5 mm RMS of the phantom's skin."""
    ph, _, cyl, cap = neck
    model, _ = cap
    new = below_cylinder(cyl, cap)
    P, tri = model["skin/vertices"], model["mesh/triangles"]
    t = new[tri].all(axis=1)
    assert new.sum() > 50 and t.sum() > 50
    dv = ph.skin_distance(P[new])
    dc = ph.skin_distance(P[tri[t]].mean(axis=1))
    assert np.sqrt(np.mean(dv ** 2)) < 0.5 and np.sqrt(np.mean(dc ** 2)) < 0.5
    assert np.abs(dc).max() < 1.5


@pytest.mark.parametrize("suffix", [".npz", ".nii.gz"])
def test_capsule_model_file_evaluates_its_chart(neck, tmp_path, suffix):
    """The written model names its chart; the solvers' S(u, v) reproduces the mesh's vertices, in the
    file's frame too (NIfTI: LPS, the chart's internal millimetres through /range to_model_frame)."""
    ph, ct, _, _ = neck
    if suffix != ".npz":
        ct = tmp_path / f"ct{suffix}"
        write_phantom(ct, ph)
    out = tmp_path / "model.h5"
    assert cli.main(["preprocess", str(ct), "--chart", "capsule", "--triangles", "1500", "--out", str(out),
                     "-q"]) == 0
    model = read_model(out)
    assert model["range_attrs"]["chart"] == "capsule"
    p, du, dv = CylinderSurface(model).evaluate(model["mesh/uv"])
    assert np.max(np.linalg.norm(p - model["skin/vertices"], axis=1)) < 1e-6
    assert np.all(np.isfinite(du)) and np.all(np.isfinite(dv))


def test_capsule_chart_bad_option_is_one_line(neck, tmp_path, capsys):
    _, ct, _, _ = neck
    assert cli.main(["preprocess", str(ct), "--chart", "capsule", "--neck-ramp-mm", "0",
                     "--out", str(tmp_path / "m.h5"), "-q"]) == 2
    assert not (tmp_path / "m.h5").exists()
    assert "--neck-ramp-mm" in capsys.readouterr().err


def test_neck_measures_on_the_analytic_face():
    """Cervical point, cervicomental angle and submental length against the synthetic face's corners."""
    import synthetic_face as sf

    from facepetsc.outputs import landmarks as lm
    fr = sf.frame()
    verts, tri, hl = sf.face_mesh(fr)
    prof = lm.mid_sagittal_profile(verts, tri, fr)
    found = lm.soft_landmarks(prof)
    (hm, am), (hc, ac), (he, ae) = (sf.PROFILE[i] for i in (9, 10, 11))
    s, n = np.array([am - ac, hm - hc]), np.array([ae - ac, he - hc])
    angle = np.degrees(np.arccos(s @ n / np.linalg.norm(s) / np.linalg.norm(n)))
    got = lm.neck_measures(prof, found, verts)
    assert abs(got["cervicomental_angle"] - angle) < 1.0, (got, angle)
    assert abs(got["submental_length"] - np.linalg.norm(s)) < 0.5
    # sensitivity: the chin 5 mm forward (C and the neck stay): a longer, flatter submental line
    h = np.asarray(hl)[:, 0]
    moved = verts + 5.0 * fr[0] * ((h > -55.0) & (h < -40.0))[:, None]
    after = lm.neck_measures(prof, found, moved)
    s5 = s + np.array([5.0, 0.0])
    angle5 = np.degrees(np.arccos(s5 @ n / np.linalg.norm(s5) / np.linalg.norm(n)))
    assert abs(after["submental_length"] - np.linalg.norm(s5)) < 0.5
    assert after["cervicomental_angle"] < got["cervicomental_angle"] - 0.3
    assert abs((after["cervicomental_angle"] - got["cervicomental_angle"]) - (angle5 - angle)) < 0.2


def test_mesh_that_stops_under_the_chin_has_no_cervical_point():
    import synthetic_face as sf

    from facepetsc.outputs import landmarks as lm
    verts, tri, _ = sf.face_mesh(drop=-58.0)
    found = lm.soft_landmarks(lm.mid_sagittal_profile(verts, tri, sf.frame()))
    assert found["soft_menton"][0] is not None
    assert found["cervical_point"][0] is None and found["cervical_point"][1]


NECK_MANDIBLE = """
[[segment]]
name = "mandible"
box_min_mm = [0.0, 0.0, {z}]
box_max_mm = [96.0, {y}, 128.0]
translation_mm = [0.0, -8.0, 0.0]
[boundary]
mode = "auto"
margin_mm = {margin}
[material]
alpha = 0.01
beta = 0.02
"""


@pytest.mark.parametrize("margin", [5.0, 10.0])
def test_free_region_follows_the_bone_under_the_chin(neck, tmp_path, margin):
    """The automatic free region holds the chin's underside (its springs reach the moving mandible)
    and stops down the neck `margin_mm` from the skin they reach: the neck below stays fixed."""
    from scipy.spatial import cKDTree

    from facepetsc.solvers.free_skin import surface_free_vertices
    from facepetsc.solvers.plan import parse_plan
    ph, ct, _, _ = neck
    out = tmp_path / "model.h5"
    # springs of at most 15 mm: the phantom's neck has no bone of its own, so its skin holds none
    assert cli.main(["preprocess", str(ct), "--chart", "capsule", "--triangles", "1500", "--out", str(out),
                     "--max-spring-length-mm", "15", "-q"]) == 0
    model = read_model(out)
    plan = parse_plan(NECK_MANDIBLE.format(z=ph.z_jaw + ph.jaw_gap, y=ph.centre[1], margin=margin))
    free = surface_free_vertices(model, plan)
    P = model["skin/vertices"]
    under = chin_underside(ph)
    near = cKDTree(P).query(under)[1]
    assert free[near].all()                                 # the chin's underside moves with the bone
    # the skin whose springs reach the moving bone, and the neck beyond the margin from it
    si, sj = model["springs/skin_vertex"], model["springs/skull_vertex"]
    skull = model["skull/vertices"]
    moving = (skull[:, 2] >= ph.z_jaw + ph.jaw_gap) & (skull[:, 1] <= ph.centre[1]) & model["skull/hit"].astype(bool)
    reach = np.zeros(len(P), bool)
    reach[si[moving[sj] & (model["springs/stiffness"] > 0)]] = True
    dist = cKDTree(P[reach]).query(P)[0]
    neck_front = (P[:, 1] < ph.neck_axis[1]) & (P[:, 2] > ph.centre[2] + ph.radii[2])
    assert np.any(neck_front & (dist > margin + 1.0))
    assert not free[neck_front & (dist > margin + 1e-6)].any()
    assert free[dist <= margin - 1e-6].all()
