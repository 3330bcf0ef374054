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
CYLINDER_LOWEST_ROW_MM = 200.0   # the cylinder chart's lowest skin row on this CT (its automatic face range)


@pytest.fixture(scope="module")
def capsule():
    vol = read_volume(CTHEAD)
    model, info = pipeline.run_pipeline(vol, default_params(chart="capsule"))
    return vol, model, info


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
