"""The shipped real CT (Stanford CThead, University of North Carolina): preprocessing works on it.

The model is the default's: the capsule chart. Its ordinary rows are CT slices
(`info["rows"]` >= 0) and are checked slice by slice; its fan rows under the
chin (row -1) are checked along their own rays and as a mesh against the CT's
skin isosurface."""
import os

import numpy as np
import pytest
from scipy import ndimage as ndi

from facepetsc.chart import CapsuleChart
from facepetsc.mesh import check_planar_mesh
from facepetsc.preprocess import pipeline
from facepetsc.preprocess.ct_io import read_volume
from facepetsc.preprocess.defaults import default_params

CTHEAD = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "cthead.npz")
pytestmark = pytest.mark.skipif(not os.path.exists(CTHEAD), reason="shipped CT not found")
LIPS = (74, 82)          # slice indices of the lips (data README)
METAL = (72, 85)         # dental-metal streaks
CHIN_SLICE = 95          # the chin (the mandible's lower end lies at slices ~85-105)


@pytest.fixture(scope="module")
def ct():
    vol = read_volume(CTHEAD)
    model, info = pipeline.run_pipeline(vol, default_params())
    return vol, model, info


def independent_skin(hu, spacing, axis_xy, theta, rows, thr=-400.0):
    """Outside-in rays, first bilinear sample above thr inside an independent body mask.

    Mask: the plain threshold mask's largest 3-D component (scipy, no
    opening, no Canny); samples every 0.1 px. It holds the head rest (which
    touches the head), but the face rays (within 50 deg of -y, from the axis
    out) never reach behind the head. An opened mask is no reference for the
    face: a radius-3 opening erases the nose's thin walls, and rays ran up to
    80 mm into the head at the nose tip.
    """
    m = hu > thr
    lab, _ = ndi.label(m)
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    m = lab == np.argmax(sizes)
    rs = np.arange(150.0, 20.0, -0.1)
    out = np.full((len(rows), len(theta)), np.nan)
    for i, k in enumerate(rows):
        X = axis_xy[0] / spacing[2] + np.cos(theta)[:, None] * rs
        Y = axis_xy[1] / spacing[1] + np.sin(theta)[:, None] * rs
        v = ndi.map_coordinates(hu[k], [Y, X], order=1, mode="constant", cval=-1000)
        inm = ndi.map_coordinates(m[k].astype(np.uint8), [Y, X], order=1, mode="constant") > 0
        ok = (v > thr) & inm
        j = np.argmax(ok, axis=1)
        out[i] = np.where(ok.any(1), rs[j] * spacing[2], np.nan)
    return out


def test_cthead_succeeds(ct):
    vol, model, info = ct
    check_planar_mesh(model["mesh/uv"], model["mesh/triangles"])
    assert info["mesh"]["deviation_max_mm"] <= 0.5 + 1e-9
    rows = info["rows"]
    slices = rows[rows >= 0]                        # the ordinary rows: CT slices; the fan's rows carry -1
    assert info["chart"]["chart"] == "capsule" and np.all(rows[len(slices):] == -1)
    assert slices[0] < 30 and slices[-1] > LIPS[1]  # forehead .. below the lips (the fan starts 25 mm above the chin)
    # the fan's rows carry the mesh past the chin (chin/mandible z index ~85-105) and under it
    assert model["range/z"][-1] > CHIN_SLICE * vol.spacing[0] + 20.0
    assert model["skull/hit"].mean() > 0.7


def _face(model, info):
    theta = model["range/theta"]
    d = np.angle(np.exp(1j * (theta + np.pi / 2)))   # face looks to -y
    return np.abs(d) < np.radians(50)


def test_cthead_skin_vs_independent_estimate(ct):
    vol, model, info = ct
    face = _face(model, info)
    theta, rows = model["range/theta"], info["rows"]
    slices = rows >= 0                              # the CT slices; the fan's rows: test_cthead_fan_rows_...
    rows = rows[slices]
    ind = independent_skin(vol.data, vol.spacing, info["axis_xy"], theta[face], rows)
    diff = model["range/skin"][slices][:, face] - ind
    assert np.isfinite(diff).mean() > 0.99
    metal = (rows >= METAL[0]) & (rows <= METAL[1])
    rms = np.sqrt(np.nanmean(diff[~metal] ** 2))
    rms_all = np.sqrt(np.nanmean(diff ** 2))
    print(f"face RMS {rms:.3f} mm outside the metal slices, {rms_all:.3f} mm with them; "
          f"metal rows RMS {np.sqrt(np.nanmean(diff[metal] ** 2)):.3f} mm")
    assert rms < 1.0, rms
    nose = (rows >= 44) & (rows <= 64)      # nose bridge to nostrils: thin walls, the nostrils seen end-on
    rms_nose = np.sqrt(np.nanmean(diff[nose] ** 2))
    print(f"nose rows RMS {rms_nose:.3f} mm")
    assert rms_nose < 1.0, rms_nose


def test_cthead_lip_spikes_bounded(ct):
    vol, model, info = ct
    face = _face(model, info)
    rows = info["rows"]
    lip = (rows >= LIPS[0] - 2) & (rows <= LIPS[1] + 3)
    r = model["range/skin"]
    med = ndi.median_filter(r, size=(3, 9), mode="nearest")
    resid = np.abs(r - med)[lip][:, face]
    raw = np.abs(info["skin_raw"] - ndi.median_filter(info["skin_raw"], size=(3, 9), mode="nearest"))[lip][:, face]
    fixed = info["streak_replaced"][lip][:, face].mean()
    print(f"lip region: max |r - local median| raw {raw.max():.2f} mm -> filtered {resid.max():.2f} mm; "
          f"{100 * fixed:.1f} % of its face rays interpolated")
    assert resid.max() <= 2.5
    assert raw.max() > resid.max()
    # the streak repair touches the metal slices only, and leaves most face rays there measured
    assert not info["streak_replaced"][~info["metal_rows"]].any()
    assert np.all(info["metal_rows"][(rows >= METAL[0] + 1) & (rows <= METAL[1] - 2)])
    assert fixed < 0.4


def test_cthead_head_rest_not_skin(ct):
    vol, model, info = ct
    skin = model["skin/vertices"]
    # the head rest / table line lies at y >= 240 (row index * 1 mm); the head presses into the cushion up to y ~ 237
    assert skin[:, 1].max() < 240.0
    # at the back of the head, the skin stays within a scalp's thickness of the skull
    theta = model["range/theta"]
    back = np.abs(np.angle(np.exp(1j * (theta - np.pi / 2)))) < np.radians(40)
    cranium = (info["rows"] >= 0) & (info["rows"] < 60)
    gap = (model["range/skin"] - info["skull_range"])[cranium][:, back]
    gap = gap[np.isfinite(gap)]
    assert gap.size > 100
    assert np.percentile(gap, 99) < 12.0, np.percentile(gap, [50, 99, 100])


def independent_fan_skin(hu, spacing, chart, theta, v, thr=-400.0):
    """The skin's range (len(v), len(theta)) along the capsule chart's rays, found independently of
    the pipeline's: outside-in, first trilinear sample above thr inside the plain threshold mask's
    largest 3-D component (scipy, no opening, no dilation, no despike), every 0.1 mm; NaN where the
    ray leaves the scan before."""
    m = hu > thr
    lab, _ = ndi.label(m)
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    m = (lab == np.argmax(sizes)).astype(np.uint8)
    rs = np.arange(200.0, 0.0, -0.1)
    hu = hu.astype(np.float32)
    out = np.full((len(v), len(theta)), np.nan)
    for i, vi in enumerate(v):                                          # one row at a time: (nt, nr) samples
        o, d = chart.rays(theta, np.full(len(theta), vi))
        P = o[:, None, :] + rs[:, None] * d[:, None, :]
        idx = [P[..., 2] / spacing[0], P[..., 1] / spacing[1], P[..., 0] / spacing[2]]
        inside = np.all([(c >= 0) & (c <= n - 1) for c, n in zip(idx, hu.shape)], axis=0)
        val = ndi.map_coordinates(hu, idx, order=1, mode="constant", cval=-1000.0)
        inm = ndi.map_coordinates(m, idx, order=1, mode="constant") > 0
        ok = (val > thr) & inm & inside
        j = np.argmax(ok, axis=1)
        before = inside[np.arange(len(j)), np.maximum(j - 1, 0)]
        out[i] = np.where(ok.any(1) & before & (j > 0), rs[j], np.nan)
    return out


def test_cthead_fan_rows_vs_independent_estimate(ct):
    """The fan's rows (under the chin, down the neck) against the CT's skin: along their own rays
    (an independent trace, as the slices above), and the mesh there against the isosurface."""
    from test_neck_cthead import iso_distance
    vol, model, info = ct
    fan = info["rows"] < 0
    assert fan.sum() >= 10
    face = _face(model, info)
    chart = CapsuleChart.from_attrs(info["chart"], info["axis_xy"])
    v = model["range/z"][fan]
    ind = independent_fan_skin(vol.data, np.asarray(vol.spacing, float), chart, model["range/theta"][face], v)
    diff = model["range/skin"][fan][:, face] - ind
    per_row = np.sqrt(np.nanmean(diff ** 2, axis=1))
    rms = np.sqrt(np.nanmean(diff ** 2))
    print(f"\nfan rows ({fan.sum()}, z = {v[0]:.0f}..{v[-1]:.0f} mm of v): face RMS {rms:.3f} mm, "
          f"per row max {per_row.max():.3f} mm, |diff| p99 {np.nanpercentile(np.abs(diff), 99):.3f} mm")
    assert np.isfinite(diff).mean() > 0.99
    assert rms < 1.0, rms                           # the slices' bound
    assert per_row.max() < 1.5, per_row
    # the mesh in the fan's region in front (v past the turn's start, within the face's 50 degrees)
    uv, tri, P = model["mesh/uv"], model["mesh/triangles"], model["skin/vertices"]
    ang = np.angle(np.exp(1j * (np.arctan2(P[:, 1] - info["axis_xy"][1], P[:, 0] - info["axis_xy"][0]) + np.pi / 2)))
    region = (uv[:, 1] > info["chart"]["fan_start_mm"]) & (np.abs(ang) < np.radians(50))
    t = region[tri].all(axis=1)
    assert region.sum() > 100 and t.sum() > 100
    sp = np.asarray(vol.spacing, float)
    dv = iso_distance(vol.data, sp, P[region], z_from=info["chart"]["fan_start_mm"] - 20.0)
    dc = iso_distance(vol.data, sp, P[tri[t]].mean(axis=1), z_from=info["chart"]["fan_start_mm"] - 20.0)
    print(f"fan region in front: {region.sum()} vertices, {t.sum()} triangles, down to z = {P[region, 2].max():.1f}"
          f" mm; distance to the CT's skin isosurface: vertices RMS {np.sqrt(np.mean(dv ** 2)):.3f} / max "
          f"{dv.max():.3f} mm, triangle centroids RMS {np.sqrt(np.mean(dc ** 2)):.3f} / max {dc.max():.3f} mm")
    assert np.sqrt(np.mean(dv ** 2)) < 0.5 and dv.max() < 1.5
    assert np.sqrt(np.mean(dc ** 2)) < 0.75 and dc.max() < 3.0
