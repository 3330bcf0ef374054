"""The capsule chart on the shipped real CT (Stanford CThead, University of North Carolina):
the mesh reaches under the chin and down the front of the neck, close to the CT's own skin."""
import os

import numpy as np
import pytest
from scipy import ndimage as ndi

from facepetsc.mesh import check_planar_mesh
from facepetsc.outputs.landmarks import anatomical_frame, mid_sagittal_profile
from facepetsc.preprocess import pipeline
from facepetsc.preprocess.ct_io import read_volume
from facepetsc.preprocess.defaults import default_params

CTHEAD = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "cthead.npz")
pytestmark = pytest.mark.skipif(not os.path.exists(CTHEAD), reason="shipped CT not found")
PLAN = os.path.join(os.path.dirname(__file__), "..", "run", "plans", "cthead_mandible_8mm.toml")
CYLINDER_LOWEST_ROW_MM = 200.0   # the cylinder chart's lowest skin row on this CT (its automatic face range)
TRIANGLES = 6000                 # a budget (the demo's 0.5 mm deviation gives ~13000): the tests stay cheap


@pytest.fixture(scope="module")
def capsule():
    vol = read_volume(CTHEAD)
    model, info = pipeline.run_pipeline(vol, default_params(chart="capsule", triangles=TRIANGLES))
    return vol, model, info


@pytest.fixture(scope="module")
def capsule_file(capsule, tmp_path_factory):
    """The capsule model written (each rank its own copy, in its own folder) and read back: (path, model)."""
    from facepetsc.schema import read_model
    vol, model, info = capsule
    path = str(tmp_path_factory.mktemp("capsule") / "model.h5")
    pipeline.write_model(path, model, info)
    return path, read_model(path)


def surface_displacement(m, poisson=None):
    """The shipped 8 mm lower-jaw plan's skin displacement (nv, 3) on model m (surface model, all
    ranks; loading.poisson as given, else the plan's), and the scene's free skin."""
    import dataclasses

    from facepetsc.solvers.plan import load_plan
    from facepetsc.solvers.surface.scene import Scene
    plan = load_plan(PLAN)
    if poisson is not None:
        plan = dataclasses.replace(plan, loading=dataclasses.replace(plan.loading, poisson=poisson))
    scene = Scene(m, plan)
    try:
        d = [step.skin_displacement.copy() for step in scene.steps()][-1]
    finally:
        scene.close()
    return d, scene.free_vertex.copy()


@pytest.fixture(scope="module")
def advanced(capsule, capsule_file):
    """The shipped 8 mm lower-jaw plan on the capsule model (surface model, all ranks):
    (model as read back, skin before, skin after, frame, free skin)."""
    from facepetsc.outputs.landmarks import anatomical_frame
    vol = capsule[0]
    m = capsule_file[1]
    d, free = surface_displacement(m)
    geo = vol.geometry
    frame = anatomical_frame({"anterior": geo.anterior, "superior": geo.superior})
    P = np.asarray(m["skin/vertices"], float)
    return m, P, P + d, frame, free


def iso_distance(hu, spacing, points, thr=-400.0, z_from=140.0):
    """Unsigned distance (mm) of points (n, 3) to the CT's skin: VTK's flying-edges isosurface at
    `thr` of the plain threshold mask's largest component (no opening, no Canny, no rays), below z_from."""
    import pyvista as pv
    k0 = int(z_from / spacing[0])
    sub = hu[k0:].astype(np.float32)
    lab, _ = ndi.label(sub > thr)
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    sub = np.where(ndi.binary_dilation(lab == np.argmax(sizes)), sub, -1000.0).astype(np.float32)
    grid = pv.ImageData(dimensions=sub.shape[::-1], spacing=tuple(spacing[::-1]), origin=(0.0, 0.0, k0 * spacing[0]))
    grid.point_data["hu"] = sub.ravel()
    iso = grid.contour([thr], scalars="hu", method="flying_edges")
    return np.abs(pv.PolyData(np.asarray(points, float)).compute_implicit_distance(iso)["implicit_distance"])


def new_region(model, info):
    """(triangle centroids, vertices) of the skin the cylinder could not hold: the fan's rows
    (v beyond the turn) in front of the axis, below the cylinder's lowest row."""
    uv, tri, P = model["mesh/uv"], model["mesh/triangles"], model["skin/vertices"]
    front = P[:, 1] < info["axis_xy"][1]
    below = front & (P[:, 2] > CYLINDER_LOWEST_ROW_MM) & (uv[:, 1] > info["chart"]["fan_start_mm"])
    t = below[tri].all(axis=1)
    return P[tri[t]].mean(axis=1), P[below]


def test_capsule_mesh_reaches_the_neck(capsule):
    vol, model, info = capsule
    check_planar_mesh(model["mesh/uv"], model["mesh/triangles"])
    P = model["skin/vertices"]
    geo = vol.geometry
    frame = anatomical_frame({"anterior": geo.anterior, "superior": geo.superior})
    prof = mid_sagittal_profile(P, model["mesh/triangles"], frame)
    lowest = -prof.h.min()                      # superior is -z on this CT
    print(f"\nthe mid-sagittal profile reaches z = {lowest:.1f} mm ({lowest - CYLINDER_LOWEST_ROW_MM:.1f} mm "
          f"below the cylinder's lowest row)")
    assert lowest >= CYLINDER_LOWEST_ROW_MM + 15.0, lowest
    mid = np.abs(P @ frame[2] - prof.origin) < 5.0
    front = P[:, 1] < info["axis_xy"][1] - 30.0
    # skin facing down (the chin's underside) is meshed: normals with a large +z (towards the neck)
    n = model["skin/normals"]
    assert np.sum(mid & front & (n[:, 2] > 0.7)) >= 3


def test_capsule_new_region_on_the_ct_skin(capsule):
    vol, model, info = capsule
    cent, verts = new_region(model, info)
    assert len(cent) > 50
    hu = vol.data
    dc = iso_distance(hu, np.asarray(vol.spacing, float), cent)
    dv = iso_distance(hu, np.asarray(vol.spacing, float), verts)
    print(f"\nnew region: {len(verts)} vertices, {len(cent)} triangles; distance to the CT's skin isosurface: "
          f"vertices RMS {np.sqrt(np.mean(dv ** 2)):.3f} mm, max {dv.max():.3f} mm; triangle centroids RMS "
          f"{np.sqrt(np.mean(dc ** 2)):.3f} mm, max {dc.max():.3f} mm; lowest z {verts[:, 2].max():.1f} mm")
    assert np.sqrt(np.mean(dv ** 2)) < 0.5 and np.sqrt(np.mean(dc ** 2)) < 0.75
    assert dc.max() < 3.0


def test_capsule_neck_landmarks_on_the_ct(capsule):
    """Soft-tissue menton, cervical point and the neck measures are found on the shipped CT."""
    from facepetsc.outputs import landmarks as lm
    vol, model, _ = capsule
    geo = vol.geometry
    frame = lm.anatomical_frame({"anterior": geo.anterior, "superior": geo.superior})
    P = model["skin/vertices"]
    rows, prof, found = lm.movement_rows(P, P, model["mesh/triangles"], frame)
    me, c = found["soft_menton"][0], found["cervical_point"][0]
    assert me is not None and c is not None, (found["soft_menton"], found["cervical_point"])
    pm, pc = prof.points(P, me), prof.points(P, c)
    assert 195.0 < pm[2] < 206.0 and pc[2] > pm[2] + 3.0 and pc @ frame[0] < pm @ frame[0] - 20.0
    m = lm.neck_measures(prof, found, P)
    print(f"\nMe' {pm.round(1)}, C {pc.round(1)}: cervicomental angle {m['cervicomental_angle']:.1f} deg, "
          f"submental length {m['submental_length']:.1f} mm")
    assert 90.0 < m["cervicomental_angle"] < 150.0 and 20.0 < m["submental_length"] < 60.0
    row = next(r for r in rows if r["landmark"] == "cervical_point")
    assert row["status"] == "ok" and row["cervicomental_angle_change"] == 0.0


def test_capsule_submental_skin_follows_the_chin(advanced):
    """The 8 mm advancement: the free region reaches under the chin, the submental skin moves
    forward with the chin, less towards the throat, and the submental line gets longer."""
    from facepetsc.outputs import landmarks as lm
    m, before, after, frame, free = advanced
    rows, prof, found = lm.movement_rows(before, after, m["mesh/triangles"], frame)
    me, c = found["soft_menton"][0], found["cervical_point"][0]
    assert me is not None and c is not None
    assert free[prof.verts[me:c + 1]].all()                   # the automatic free region holds the submental skin
    fwd = (prof.points(after) - prof.points(before)) @ frame[0]
    assert abs(fwd[me] - 8.0) < 1.0                             # Me' with the chin
    mid = (me + c) // 2
    assert 2.0 < fwd[mid] < fwd[me] + 0.5 and 0.0 < fwd[c] < fwd[mid]   # the submental skin, decaying to C
    assert abs(fwd[-1]) < 0.5                                   # the neck at the scan's end hardly moves
    row = next(r for r in rows if r["landmark"] == "cervical_point")
    print(f"\nsurface model, 8 mm advancement: Me' {fwd[me]:.2f}, submental midpoint {fwd[mid]:.2f}, C {fwd[c]:.2f} "
          f"mm forward; cervicomental angle {row['cervicomental_angle_before']:.2f} -> "
          f"{row['cervicomental_angle_after']:.2f} deg, submental length {row['submental_length_before']:.2f} -> "
          f"{row['submental_length_after']:.2f} mm")
    assert row["submental_length_change"] > 2.0
    # the cervicomental angle moves; its sign against the volumetric model's in the next test
    assert abs(row["cervicomental_angle_change"]) > 1.0


def cervical_row(m, d, frame):
    from facepetsc.outputs import landmarks as lm
    P = np.asarray(m["skin/vertices"], float)
    rows, _, _ = lm.movement_rows(P, P + d, m["mesh/triangles"], frame)
    row = next(r for r in rows if r["landmark"] == "cervical_point")
    assert row["status"] == "ok", row["status"]
    return row


def test_capsule_cervicomental_angle_closes_as_in_the_volume_model(advanced, capsule_file, tmp_path, monkeypatch):
    """The 8 mm advancement closes the cervicomental angle, as the literature reports (Deshmukh,
    Rughwani et al., APOS Trends Orthod 2021) and the volumetric model (4 mm voxels, an independent
    model of the same tissue) computes: the stretched submental tissue keeps its volume and draws
    the skin at the cervical point up (solvers/surface/tissue_columns.py). The cervical point
    moves within 0.75 mm of the volumetric model's (2 mm against 4 mm voxels move it by 0.27 mm).
    Sensitivity: a more compressible tissue (nu 0.3) lifts C less; without the columns (nu 0, the
    springs alone) the angle opens."""
    from facepetsc.solvers.volume.simulate import run_volume_simulation
    m, before, after, frame, _ = advanced
    ref, _ = run_volume_simulation(capsule_file[0], PLAN, str(tmp_path / "volume.h5"), voxel_mm=4.0)
    surf = cervical_row(m, after - before, frame)
    vol = cervical_row(m, np.asarray(ref, float), frame)
    gap = np.array([surf[f"d_{a}"] - vol[f"d_{a}"] for a in "xyz"])
    print(f"\nC forward / up: surface {surf['d_anterior']:.2f} / {surf['d_superior']:.2f} mm, volume (4 mm) "
          f"{vol['d_anterior']:.2f} / {vol['d_superior']:.2f} mm, apart {np.linalg.norm(gap):.2f} mm; angle change "
          f"surface {surf['cervicomental_angle_change']:.2f} deg, volume {vol['cervicomental_angle_change']:.2f} deg")
    assert vol["cervicomental_angle_change"] < -1.0
    assert surf["cervicomental_angle_change"] < -0.5
    assert np.linalg.norm(gap) < 0.75
    rises = {}
    for nu in (0.3, 0.0):
        rises[nu] = cervical_row(m, surface_displacement(m, poisson=nu)[0], frame)
    print(f"C up: nu 0.45 {surf['d_superior']:.2f}, 0.3 {rises[0.3]['d_superior']:.2f}, "
          f"0 {rises[0.0]['d_superior']:.2f} mm; angle change without columns "
          f"{rises[0.0]['cervicomental_angle_change']:.2f} deg")
    assert surf["d_superior"] > rises[0.3]["d_superior"] + 0.3 > rises[0.0]["d_superior"] + 0.6
    assert rises[0.0]["cervicomental_angle_change"] > 0.0
