"""Preprocessing on the synthetic phantom: surfaces, stiffness, mesh, DICOM, bad inputs."""
import os
import shutil

import numpy as np
import pytest

from facepetsc import cli
from facepetsc.mesh import check_planar_mesh
from facepetsc.preprocess import meshing, pipeline, springs, tissue
from facepetsc.preprocess.ct_io import Volume, read_volume
from facepetsc.preprocess.defaults import default_params
from facepetsc.preprocess.phantom import HU, Phantom, write_dicom_series, write_phantom
from facepetsc.schema import read_model

MID = [0.5 * (HU[a] + HU[b]) for a, b in zip(tissue.NAMES[:-1], tissue.NAMES[1:])]


@pytest.fixture(scope="module")
def phantom():
    ph = Phantom((48, 96, 96), (2.0, 1.0, 1.0), ramp_mm=2.0)
    return ph, ph.volume()


@pytest.fixture(scope="module")
def result(phantom):
    ph, vol = phantom
    v = Volume(vol.astype(np.float32), ph.spacing, "phantom", "0" * 64, 0.0)
    params = default_params(thresholds=MID, z_range_mm=(0.0, 94.0), max_deviation_mm=0.3)
    return pipeline.run_pipeline(v, params)


def test_skin_and_skull_within_half_voxel(phantom, result):
    ph, _ = phantom
    model, info = result
    theta, z = model["range/theta"], model["range/z"]
    voxel = ph.spacing[1]
    true_skin = ph.true_range(info["axis_xy"], theta, z, "skin")
    err = model["range/skin"] - true_skin
    rms = np.sqrt(np.mean(err ** 2))
    assert rms < 0.5 * voxel, rms
    true_skull = ph.true_range(info["axis_xy"], theta, z, "skull")
    T, Z = np.meshgrid(theta, z)
    ybone = info["axis_xy"][1] + true_skull * np.sin(T)
    far = ((np.abs(Z - ph.z_jaw) > 6) & (np.abs(Z - ph.z_jaw - ph.jaw_gap) > 6)
           & ~(np.abs(ybone - ph.centre[1]) < 4))
    skull_range = info["skull_range"]
    both = far & np.isfinite(true_skull) & np.isfinite(skull_range)
    agree = far & (np.isfinite(true_skull) == np.isfinite(skull_range))
    assert agree.sum() > 0.97 * far.sum()
    rms_b = np.sqrt(np.mean((skull_range[both] - true_skull[both]) ** 2))
    assert rms_b < 0.5 * voxel, rms_b


def test_stiffness_through_known_layers(phantom):
    """Lateral rays through the phantom's layers (skin, dark fat, bright fat, muscle) to bone.

    The reference is the harmonic mean of the phantom's exact (continuous)
    intensity profile along the ray, classified with the same thresholds and
    integrated at 1 micrometre: the layers as built, including their
    partial-volume ramps. The result must match within 1 %.
    """
    ph, vol = phantom
    c, y, zc = ph.centre
    p0 = np.array([[c + ph.radii[0], y, zc], [c - ph.radii[0], y, zc]])
    depth = ph.depth["bone"][0]
    p1 = p0 + np.array([[-depth, 0, 0], [depth, 0, 0]])
    got = springs.series_stiffness(vol.astype(np.float32), ph.spacing, p0, p1, MID, tissue.DEFAULT_STIFFNESS)
    t = np.linspace(0, 1, 13001)
    inv_c = tissue.inverse_stiffness(tissue.DEFAULT_STIFFNESS)
    for k in range(2):
        pts = (p0[k] + t[:, None] * (p1[k] - p0[k]))[None]
        prof = ph._slice(pts, 0, False, None, 0.0)[0]
        inv = inv_c[np.searchsorted(MID, prof, side="right")]
        inv = inv[np.isfinite(inv)]
        want = 1.0 / np.mean(inv)
        assert abs(got[k] - want) < 0.01 * want, (got[k], want)
    # sharp layers would give this; the ramps (2 mm) between skin and dark fat pass
    # through the muscle and bright-fat HU ranges, which the reference includes
    S, L = tissue.DEFAULT_STIFFNESS, ph.layers
    sharp = depth / sum(L[n] / S[n] for n in ("skin", "dark_fat", "bright_fat", "muscle"))
    assert 0.85 * sharp < got[0] < 1.0 * sharp


def test_series_stiffness_exact_on_linear_profile():
    # 1-D slab volume: HU linear between samples, classes by thresholds
    hu = np.zeros((3, 3, 41), np.float32)
    hu[:, :, :10] = HU["skin"]
    hu[:, :, 10:20] = HU["dark_fat"]
    hu[:, :, 20:] = HU["muscle"]
    sp = np.array([1.0, 1.0, 1.0])
    p0 = np.array([[2.0, 1.0, 1.0]])
    p1 = np.array([[30.0, 1.0, 1.0]])
    got = springs.series_stiffness(hu, sp, p0, p1, MID, tissue.DEFAULT_STIFFNESS)[0]
    # boundaries where the linear profile crosses the mid thresholds: 9.5 and 19.5 (+ mid of ramp)
    lengths = {"skin": 9.5 - 2.0, "dark_fat": 10.0, "muscle": 30.0 - 19.5}
    # the skin->dark fat ramp passes through bright_fat and muscle HU ranges over a 1-voxel ramp
    x = np.linspace(2, 30, 200001)
    prof = np.interp(x, np.arange(41), hu[1, 1])
    cls = np.searchsorted(MID, prof, side="right")
    inv = np.array([np.nan, 1 / 10, 1 / 20, 1 / 100, 1 / 200, 0])[cls]
    want = 1.0 / np.mean(inv)
    assert abs(got - want) < 1e-3 * want
    assert lengths  # documented expectation


def test_mesh_valid_and_within_deviation(result):
    model, info = result
    uv, tri = model["mesh/uv"], model["mesh/triangles"]
    check_planar_mesh(uv, tri)
    # independent check of the deviation with matplotlib's linear interpolator
    mtri = pytest.importorskip("matplotlib.tri")
    T = mtri.Triangulation(uv[:, 0], uv[:, 1], tri)
    R = info["R"]
    theta, z, r = model["range/theta"], model["range/z"], model["range/skin"]
    U = R * np.arange(len(theta)) * (2 * np.pi / len(theta))
    UU, ZZ = np.meshgrid(U, z)
    P = np.stack([info["axis_xy"][0] + r * np.cos(theta), info["axis_xy"][1] + r * np.sin(theta),
                  np.broadcast_to(z[:, None], r.shape)], -1)
    interp = [np.asarray(mtri.LinearTriInterpolator(T, model["skin/vertices"][:, k])(UU, ZZ).filled(np.nan))
              for k in range(3)]
    dev = np.linalg.norm(np.stack(interp, -1) - P, axis=-1)
    assert np.isfinite(dev).mean() > 0.999
    assert np.nanmax(dev) <= 0.3 + 1e-6
    assert info["mesh"]["deviation_max_mm"] <= 0.3 + 1e-9


@pytest.mark.parametrize("budget", [300, 900])
def test_mesh_budget(result, budget):
    model, info = result
    theta, z, r = model["range/theta"], model["range/z"], model["range/skin"]
    U = info["R"] * np.arange(len(theta)) * (2 * np.pi / len(theta))
    P = np.stack([np.cos(theta) * r, np.sin(theta) * r, np.broadcast_to(z[:, None], r.shape)], -1)
    uv, tri, sel, minfo = meshing.adaptive_mesh(U, z, P, budget=budget)
    check_planar_mesh(uv, tri)
    assert abs(len(tri) - budget) <= 0.1 * budget


def test_model_contents(result):
    model, info = result
    nv = len(model["mesh/uv"])
    assert model["skin/normals"].shape == (nv, 3)
    assert np.allclose(np.linalg.norm(model["skin/normals"], axis=1), 1.0)
    # outward: normals point away from the axis
    rad = model["skin/vertices"][:, :2] - info["axis_xy"]
    assert np.mean(np.einsum("ij,ij->i", rad, model["skin/normals"][:, :2]) > 0) > 0.95
    hit = model["skull/hit"].astype(bool)
    assert hit.mean() > 0.5          # nearest bone: the back of the lower part reaches the cranium or the jaw
    st = model["springs/stiffness"]
    main = np.arange(nv)                                    # the first nv springs: i -> i
    assert np.all(model["springs/skin_vertex"][main] == main)
    assert np.all(model["springs/skull_vertex"][main] == main)
    assert np.all(st[main][~hit] == 0)
    assert np.all(st[main][hit] > 0)
    # a main spring (skin -> its own skull point) is at most the maximum spring length; a miss is beyond it
    length = np.linalg.norm(model["skin/vertices"] - model["skull/vertices"], axis=1)
    assert np.all(length[hit] <= 40.0 + 1e-6)
    assert np.all(length[~hit] > 40.0)


def test_cli_phantom_preprocess_inspect(tmp_path, capsys):
    ct = tmp_path / "ct.h5"
    assert cli.main(["phantom", "--out", str(ct), "--shape", "40,80,80", "--noise", "5"]) == 0
    out = tmp_path / "model.h5"
    assert cli.main(["preprocess", str(ct), "--out", str(out), "--triangles", "600"]) == 0
    m = read_model(out)
    assert abs(len(m["mesh/triangles"]) - 600) <= 60
    for key in ("axis_xy", "reference_radius", "theta_seam", "axis"):
        assert key in m["range_attrs"]
    assert m["attrs"]["source_sha256"] and "parameters" in m["attrs"]
    assert cli.main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    assert "/springs/stiffness" in text and "source_sha256" in text


def test_dicom_round_trip(tmp_path):
    ph = Phantom((12, 40, 40), (2.5, 0.8, 0.8))
    d = tmp_path / "dicom"
    vol = write_phantom(str(d), ph)
    got = read_volume(str(d))
    assert np.array_equal(got.data, vol.astype(np.float32))
    assert np.allclose(got.spacing, ph.spacing)
    assert len(os.listdir(d)) == 12


def _bad(tmp_path, capsys, src, needle):
    out = tmp_path / "bad_model.h5"
    rc = cli.main(["preprocess", str(src), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc != 0
    assert needle in err, err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".bad_model")]


@pytest.fixture
def series(tmp_path):
    vol = Phantom((8, 24, 24), (2.0, 1.0, 1.0)).volume()
    d = tmp_path / "s1"
    write_dicom_series(str(d), vol, (2.0, 1.0, 1.0))
    return d, vol


def test_bad_no_dicom(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("not dicom")
    _bad(tmp_path, capsys, tmp_path / "empty", "no DICOM image files")


def test_bad_mixed_series(tmp_path, capsys, series):
    d, vol = series
    d2 = tmp_path / "s2"
    write_dicom_series(str(d2), vol, (2.0, 1.0, 1.0))
    shutil.copy(d2 / "slice0000.dcm", d / "other.dcm")
    _bad(tmp_path, capsys, d, "several DICOM series")


def test_bad_missing_slice(tmp_path, capsys, series):
    d, _ = series
    os.remove(d / "slice0003.dcm")
    _bad(tmp_path, capsys, d, "missing slice")


def test_bad_nonuniform(tmp_path, capsys):
    vol = Phantom((8, 24, 24), (2.0, 1.0, 1.0)).volume()
    d = tmp_path / "nu"
    write_dicom_series(str(d), vol, (2.0, 1.0, 1.0), positions=[0, 2, 4, 6.7, 8.7, 10.7, 12.7, 14.7])
    _bad(tmp_path, capsys, d, "non-uniform slice spacing")


def test_bad_shapes(tmp_path, capsys, series):
    d, vol = series
    d2 = tmp_path / "small"
    import pydicom
    uid = pydicom.dcmread(d / "slice0000.dcm").SeriesInstanceUID
    write_dicom_series(str(d2), vol[:, :20, :20], (2.0, 1.0, 1.0), series_uid=uid)
    os.remove(d / "slice0005.dcm")
    shutil.copy(d2 / "slice0005.dcm", d / "slice0005.dcm")
    _bad(tmp_path, capsys, d, "differ in shape")


def test_bad_npz(tmp_path, capsys):
    p = tmp_path / "x.npz"
    np.savez(p, volume=np.zeros((4, 4, 4)))
    _bad(tmp_path, capsys, p, "spacing_mm")
    q = tmp_path / "y.npz"
    np.savez(q, volume=np.zeros((4, 4, 4)), spacing_mm=[1, 1, 1])
    _bad(tmp_path, capsys, q, "--intensity-offset")
    _bad(tmp_path, capsys, tmp_path / "nothere.npz", "no such file")
    r = tmp_path / "z.txt"
    r.write_text("x")
    _bad(tmp_path, capsys, r, "unknown input type")


def test_bad_options(tmp_path, capsys):
    ct = tmp_path / "ct.npz"
    write_phantom(str(ct), Phantom((16, 48, 48), (2.0, 1.0, 1.0)))
    out = tmp_path / "m.h5"
    for argv, needle in ((["--thresholds", "1,2"], "--thresholds"), (["--stiffness", "bone=3"], "--stiffness"),
                         (["--z-range", "500,600"], "--z-range")):
        rc = cli.main(["preprocess", str(ct), "--out", str(out)] + argv)
        assert rc != 0 and needle in capsys.readouterr().err
        assert not out.exists()


def test_gmm_thresholds_recover_classes():
    rng = np.random.default_rng(1)
    means = [-120, -60, 30, 80]
    vals = np.concatenate([rng.normal(m, 8, 20000) for m in means])
    t, info = tissue.histogram_thresholds(vals, None)
    assert np.allclose(info["gmm_means"], means, atol=3)
    for k in range(3):
        assert means[k] < t[k + 1] < means[k + 1]


def test_streak_repair_and_holes():
    """Streak repair fills a corrupted block from clean neighbours; a see-through hole survives the filter."""
    from facepetsc.preprocess import surface
    nz, nt = 30, 120
    th = np.linspace(0, 2 * np.pi, nt, endpoint=False)
    zz = np.arange(nz)[:, None]
    true = 80.0 + 5.0 * np.cos(th)[None, :] + 0.2 * zz
    r = true.copy()
    r[10:16, 30:50] += 12.0 * (np.arange(20) % 3 == 0)      # streak wedges over several slices
    r[12, 60] -= 9.0
    rows = np.zeros(nz, bool)
    rows[9:17] = True
    bad = np.zeros(r.shape, bool)
    bad[10:16, 30:40] = True                                  # half the wedge flagged by its HU pattern
    out, rep = surface.streak_repair(r, bad, rows, spike_mm=2.0)
    assert np.abs(out - true).max() < 1.0
    assert not rep[~rows].any()
    # a hole: air in front of the raw value -> the raw value is kept
    hu = np.full((3, 64, 64), -1000.0, np.float32)
    yy, xx = np.mgrid[:64, :64]
    hu[1][np.hypot(yy - 32, xx - 32) < 20] = 40.0
    hu[1][(np.abs(yy - 32) < 2) & (xx > 40)] = -1000.0       # slit along theta = 0 down to r = 8 px
    theta = np.array([0.0, np.pi / 2])
    raw = np.array([[9.0, 20.0]])
    filt = np.array([[20.0, 20.0]])
    out, kept = surface.restore_holes(hu, np.ones(3), np.array([32.0, 32.0]), theta, [1], raw, filt, -400.0)
    assert kept[0, 0] and out[0, 0] == 9.0 and out[0, 1] == 20.0


def test_fan_rays_are_sampled_over_their_whole_run_in_the_scan():
    """fan_range_map samples a ray only from _samples_in_box's first to last index: every sample
    inside the scan's box lies in that range (random rays, some missing the box)."""
    from facepetsc.preprocess.surface import _samples_in_box
    rng = np.random.default_rng(3)
    origin = rng.uniform(-50.0, 250.0, size=(400, 3))
    direction = rng.normal(size=(400, 3))
    direction[:20, 1:] = 0.0                                  # along x only
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    ts = np.arange(300.0, 0.0, -0.25)
    top = np.array([230.0, 200.0, 150.0])
    first, last = _samples_in_box(origin, direction, ts, 0.25, *top)
    points = origin[:, None, :] + ts[None, :, None] * direction[:, None, :]
    inside = np.all((points >= 0.0) & (points <= top), axis=2)
    index = np.arange(len(ts))[None, :]
    assert inside.any(axis=1).sum() > 100 and (~inside.any(axis=1)).sum() > 20
    assert not np.any(inside & ((index < first[:, None]) | (index > last[:, None])))
    # and the range is tight: at most the one sample of margin each way outside the box
    span = np.where(first <= last, last - first + 1, 0)
    assert np.all(span <= inside.sum(axis=1) + 4)
