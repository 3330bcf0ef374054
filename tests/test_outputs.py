"""render / export / inspect of result files, and the log helpers.

A synthetic result: a half-cylinder "face" (nose ridge in the rigid upper
part) written with ResultWriter, whose chin region (free) moves forward
(−y) by up to 8 mm in two steps; the skull's jaw part moves 8 mm forward.
"""
import html
import io
import os
import shutil

import cv2
import numpy as np
import pytest

from facepetsc import cli, log
from facepetsc.errors import InputError
from facepetsc.outputs import export, mesh3d, render, views
from facepetsc.results import ResultWriter, write_xdmf

AMP = 8.0
Z_FREE = (110.0, 165.0)     # free band in z (the chin); rigid above


def synthetic_result(path, nu=40, nv=30, steps=2, amp=AMP):
    R, H = 80.0, 150.0
    cx, cy = 100.0, 130.0
    theta = np.linspace(0.0, np.pi, nu)
    zs = np.linspace(20.0, 20.0 + H, nv)
    T, Z = np.meshgrid(theta, zs)
    t, z = T.ravel(), Z.ravel()
    uv = np.stack([R * t, z], axis=1)
    r = R + 12.0 * np.exp(-((t - np.pi / 2) / 0.18) ** 2) * np.exp(-((z - 80.0) / 25.0) ** 2)
    skin = np.stack([cx + r * np.cos(t), cy - r * np.sin(t), z], axis=1)       # the face looks to -y
    skull = np.stack([cx + (R - 12) * np.cos(t), cy - (R - 12) * np.sin(t), z], axis=1)
    ij = np.arange(nu * nv).reshape(nv, nu)
    a, b, c, d = ij[:-1, :-1], ij[:-1, 1:], ij[1:, :-1], ij[1:, 1:]
    tri = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    free = (np.abs(t - np.pi / 2) < np.pi / 4) & (z > Z_FREE[0]) & (z < Z_FREE[1])
    bump = np.where(free, np.sin(np.pi * (z - Z_FREE[0]) / (Z_FREE[1] - Z_FREE[0])) ** 2
                    * np.cos((t - np.pi / 2) * 2) ** 2, 0.0)
    jaw = (z > Z_FREE[0]) & (np.abs(t - np.pi / 2) < np.pi / 3)
    ndof = 3 * len(uv)
    initial = {"mesh/uv": uv, "mesh/triangles": tri, "initial/skin": skin, "initial/skull": skull,
               "initial/dofs": np.zeros((ndof, 3)), "free/vertex": free.astype(np.uint8)}
    w = ResultWriter.create(path, initial,
                            dict(model_path="synthetic", model_sha256="0" * 64, plan="synthetic", petsc_options="",
                                 ranks=1, element="hct", steps=steps, spring_model="synthetic"),
                            {"amp": amp})
    for k in range(1, steps + 1):
        frac = k / steps
        disp = np.zeros_like(skin)
        disp[:, 1] = -amp * frac * bump
        sk = skull.copy()
        sk[jaw, 1] -= amp * frac
        w.write_step(k, {"displacement": disp, "skull": sk, "dofs": np.zeros((ndof, 3))},
                     {"fraction": frac, "ksp_reason": [4, 4, 4], "ksp_iterations": [1, 1, 1],
                      "assemble_s": 0.5 * k, "solve_s": 0.25 * k, "patches_recomputed": 10 * k})
    w.finish()
    return dict(uv=uv, tri=tri, skin=skin, skull=skull, free=free, bump=bump, jaw=jaw)


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    folder = tmp_path_factory.mktemp("result")
    path = folder / "result.h5"
    info = synthetic_result(str(path))
    return str(path), info


@pytest.fixture(scope="module")
def rendered(result):
    path, info = result
    png = os.path.join(os.path.dirname(path), "prediction.png")
    layout = render.render_result(path, png, size=(720, 480), skull=False)
    return png, layout, info


def _read_png(png):
    img = cv2.imread(png, cv2.IMREAD_COLOR)
    assert img is not None, png
    return img[..., ::-1].astype(int)


def _band_rows(layout, row, column, zlo, zhi):
    """Image rows showing z in [zlo, zhi] in that panel (screen up = -z)."""
    pts = np.array([[0.0, 0.0, zlo], [0.0, 0.0, zhi]])
    focal = layout.cameras[(row, column)][0]
    pts[:, :2] = focal[:2]
    r = layout.project(row, column, pts)[:, 1]
    return int(np.ceil(r.min())), int(np.floor(r.max()))


def test_render_size_panels_and_change(rendered):
    png, layout, info = rendered
    assert os.path.getsize(png) > 1000
    img = _read_png(png)
    assert img.shape == (480, 720, 3)
    assert set(layout.panels) == {(r, c) for r in ("profile", "frontal") for c in render.COLUMNS}
    for view in ("profile", "frontal"):
        bx0, _, bx1, _ = layout.panels[(view, "before")]
        ax0, _, ax1, _ = layout.panels[(view, "after")]
        width = min(bx1 - bx0, ax1 - ax0)
        # rigid band (forehead, nose): the same pixels before and after
        r0, r1 = _band_rows(layout, view, "before", 30.0, 95.0)
        before = img[r0:r1, bx0:bx0 + width]
        after = img[r0:r1, ax0:ax0 + width]
        assert np.abs(before - after).max(axis=2).mean() < 0.5, view
        # it is a lit surface, not a flat silhouette: shading varies across the skin
        skin = before[before.sum(axis=2) < 740]
        assert len(skin) > 1000 and skin.sum(axis=1).std() > 10, view
        # moving band (chin): many pixels change
        r0, r1 = _band_rows(layout, view, "before", 125.0, 150.0)
        diff = np.abs(img[r0:r1, bx0:bx0 + width] - img[r0:r1, ax0:ax0 + width]).max(axis=2)
        assert (diff > 30).sum() > 100, view
    # the profile silhouette moved forward (screen right = anterior = -y) where the chin moved
    moved = info["bump"] > 0.9
    before_px = layout.project("profile", "before", info["skin"][moved])
    after_px = layout.project("profile", "after", info["skin"][moved] + [0.0, -AMP, 0.0])
    assert np.all(after_px[:, 0] - layout.panels[("profile", "after")][0]
                  > before_px[:, 0] - layout.panels[("profile", "before")][0] + 5)
    # the pre-operative outline (blue) on both profile panels; where the chin moved,
    # the new skin reaches beyond it
    blue = np.array([int(round(255 * c)) for c in render.OUTLINE_RGB])
    r0, r1 = _band_rows(layout, "profile", "before", 130.0, 145.0)
    for col in ("before", "after"):
        x0, _, x1, _ = layout.panels[("profile", col)]
        band = img[r0:r1, x0:x1]
        is_blue = np.abs(band - blue).max(axis=2) < 60
        is_skin = (band.sum(axis=2) < 740) & ~is_blue
        assert is_blue.any(), col
        right_blue = np.nonzero(is_blue.any(axis=0))[0].max()
        right_skin = np.nonzero(is_skin.any(axis=0))[0].max()
        if col == "before":
            assert right_skin <= right_blue + 2          # anti-aliased edge
        else:
            assert right_skin > right_blue + 5
    # the signed-distance panel (diverging map): red where the chin moved forward, neutral grey where rigid
    x0, _, x1, _ = layout.panels[("frontal", "signed_distance")]
    chin = layout.project("frontal", "signed_distance", info["skin"][moved]).round().astype(int)
    colours = img[chin[:, 1], chin[:, 0]]
    # red, forward (positive); the top of RdBu_r is dark red (103, 0, 31), shaded darker
    assert np.median(colours[:, 0] - colours[:, 2]) > 40 and np.median(colours[:, 0] - colours[:, 1]) > 40
    r0, r1 = _band_rows(layout, "frontal", "signed_distance", 30.0, 60.0)
    cx = (x0 + x1) // 2
    forehead = img[r0:r1, cx - 10:cx + 10].reshape(-1, 3)
    assert np.median(np.abs(forehead[:, 0] - forehead[:, 2])) < 25   # white shaded grey: no change
    # the header names the plan and the profile plot sits right of the grid
    assert layout.extra["header"][3] == layout.panels[("profile", "before")][1]
    px0, py0, px1, py1 = layout.extra["profile_plot"]
    assert px0 >= layout.panels[("profile", "signed_distance")][2] and px1 == img.shape[1]
    plot = img[py0:py1, px0:px1]
    assert (np.abs(plot - [0x1f, 0x4f, 0xbf]).max(axis=2) < 40).sum() > 20      # the blue "before" line


def test_render_cli_skull_and_step(result, tmp_path, capsys):
    path, info = result
    png = tmp_path / "skull.png"
    assert cli.main(["render", path, "--out", str(png), "--step", "1", "--size", "450x450", "--skull"]) == 0
    img = _read_png(str(png))
    assert img.shape == (450, 450, 3)
    # three rows: the skull row's after panel differs from before in the jaw band only
    again = tmp_path.parent / "skull_again.png"
    layout = render.render_result(path, str(again), step=1, size=(450, 450), skull=True)
    assert np.abs(_read_png(str(again)) - img).max() <= 1          # the CLI draws what the function draws
    os.remove(again)
    bx0, by0, bx1, by1 = layout.panels[("skull", "before")]
    ax0, ay0, ax1, ay1 = layout.panels[("skull", "after")]
    w = min(bx1 - bx0, ax1 - ax0)
    h = min(by1 - by0, ay1 - ay0)
    diff = np.abs(img[by0:by0 + h, bx0:bx0 + w] - img[ay0:ay0 + h, ax0:ax0 + w]).max(axis=2)
    diff[:int(0.12 * h)] = 0                       # the titles differ: "skull before" / "skull after"
    rows = np.nonzero((diff > 30).sum(axis=1) > 0)[0]
    assert len(rows) > 5
    # jaw is the lower part (z > 110 of 20..170): changed rows lie in the lower half of the panel
    assert rows.min() > 0.45 * h
    assert [f for f in os.listdir(tmp_path) if f != "skull.png"] == []     # no temporary left


@pytest.mark.parametrize("argv_extra, message", [
    (["--step", "3"], "step 3 out of range"),
    (["--step", "0"], "step 0 out of range"),
    (["--size", "12x"], "--size"),
])
def test_render_bad_arguments(result, tmp_path, capsys, argv_extra, message):
    path, _ = result
    png = tmp_path / "p.png"
    assert cli.main(["render", path, "--out", str(png)] + argv_extra) != 0
    assert message in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


def test_bad_files(tmp_path, capsys):
    png = tmp_path / "p.png"
    assert cli.main(["render", str(tmp_path / "missing.h5"), "--out", str(png)]) != 0
    assert "no such file" in capsys.readouterr().err
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    assert cli.main(["render", str(junk), "--out", str(png)]) != 0
    assert "not a readable HDF5" in capsys.readouterr().err
    import h5py
    other = tmp_path / "model.h5"
    with h5py.File(other, "w") as h5:
        h5.attrs["format"] = "facepetsc-model"
        h5.attrs["format_version"] = 1
    for cmd in (["render", str(other), "--out", str(png)], ["export", str(other), "--format", "ply"]):
        assert cli.main(cmd) != 0
        assert "not a facepetsc-result" in capsys.readouterr().err
    assert sorted(os.listdir(tmp_path)) == ["junk.h5", "model.h5"]


def _pv_read(path):
    pv = views.pyvista()
    mesh = pv.read(path)
    faces = mesh.faces.reshape(-1, 4)
    assert np.all(faces[:, 0] == 3)
    return np.asarray(mesh.points, dtype=float), faces[:, 1:]


@pytest.mark.parametrize("fmt", export.MESH_FORMATS)      # glb, vtp: tests/test_mesh3d.py
def test_export_round_trip(result, tmp_path, fmt):
    path, info = result
    assert cli.main(["export", path, "--format", fmt, "--out", str(tmp_path) + os.sep, "--skull", "--step", "1"]) == 0
    expected = {
        "skin_before": info["skin"],
        "skin_after": info["skin"] + np.stack([0 * info["bump"], -AMP / 2 * info["bump"], 0 * info["bump"]], 1),
        "skull_before": info["skull"],
        "skull_after": info["skull"] - np.outer(info["jaw"], [0.0, AMP / 2, 0.0]),
    }
    assert sorted(os.listdir(tmp_path)) == sorted(f"result_{k}.{fmt}" for k in expected)
    tri = info["tri"]
    for key, pts in expected.items():
        got, faces = _pv_read(str(tmp_path / f"result_{key}.{fmt}"))
        assert len(faces) == len(tri), key
        if fmt == "stl":
            # no shared vertices in STL: compare the triangles' corner coordinates
            np.testing.assert_allclose(got[faces], pts[tri], atol=1e-4)
        else:
            assert len(got) == len(pts)
            np.testing.assert_allclose(got, pts, atol=1e-4)
            np.testing.assert_array_equal(faces, tri)


def test_export_prefix_default_and_errors(result, tmp_path, capsys):
    path, info = result
    prefix = tmp_path / "sub" / "face"
    (tmp_path / "sub").mkdir()  # an export's folder must exist (README, Errors: it is never made)
    paths = export.export_result(path, "obj", out=str(prefix))
    assert sorted(paths.values()) == [f"{prefix}_skin_after.obj", f"{prefix}_skin_before.obj"]
    text = open(paths["skin_after"]).read()
    assert "step 2" in text and text.count("\nv ") == len(info["skin"]) and text.count("\nf ") == len(info["tri"])
    with pytest.raises(InputError, match="--format"):
        export.export_result(path, "3ds", out=str(tmp_path / "x"))
    assert cli.main(["export", path, "--format", "ply", "--step", "9", "--out", str(tmp_path / "y")]) != 0
    assert "step 9 out of range" in capsys.readouterr().err
    assert sorted(os.listdir(tmp_path)) == ["sub"]


def test_every_export_names_its_coordinate_frame(result, tmp_path):
    """PLY/OBJ/STL headers, the VTP's field data and the XDMF say which frame the mm are in
    (an LPS result and a CT-index-mm one: the words follow the file's attribute)."""
    import h5py

    from facepetsc.schema import COORDINATE_FRAMES
    path, _ = result
    lps = str(tmp_path / "lps.h5")
    shutil.copy(path, lps)
    with h5py.File(lps, "r+") as h5:
        h5.attrs["coordinate_frame"] = "LPS"
        write_xdmf(lps, h5)
    for source, name in ((path, "CT-index-mm"), (lps, "LPS")):
        out = tmp_path / name
        out.mkdir()
        words = COORDINATE_FRAMES[name]
        ply = export.export_result(source, "ply", out=str(out) + "/")["skin_after"]
        header = open(ply, "rb").read().split(b"end_header")[0].decode()
        assert words in header
        obj = export.export_result(source, "obj", out=str(out) + "/")["skin_after"]
        assert words in open(obj).readline()
        stl = export.export_result(source, "stl", out=str(out) + "/")["skin_after"]
        assert f"{name} mm".encode() in open(stl, "rb").read(80)
        vtp = mesh3d.export_3d(source, "vtp", out=str(out) + "/")["skin_after"]
        mesh = views.pyvista().read(vtp)
        assert str(mesh.field_data["coordinate_frame"][0]) == name
        assert str(mesh.field_data["coordinate_frame_description"][0]) == words
        xdmf = open(os.path.splitext(source)[0] + ".xdmf").read()
        assert f'<Information Name="coordinate_frame" Value="{html.escape(f"{name}: {words}")}"/>' in xdmf


def test_xdmf_opens_in_vtk(result):
    """The XDMF beside the result is what ParaView reads: vtkXdmfReader (the reader behind
    ParaView's "XDMF Reader") gives time 0 with zero displacement and each step at its
    fraction of the planned move, with every field at every time."""
    import vtk
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline as SDDP
    path, info = result
    reader = vtk.vtkXdmfReader()
    reader.SetFileName(os.path.splitext(path)[0] + ".xdmf")
    reader.UpdateInformation()
    assert tuple(reader.GetOutputInformation(0).Get(SDDP.TIME_STEPS())) == (0.0, 0.5, 1.0)
    for time, frac in ((0.0, 0.0), (0.5, 0.5), (1.0, 1.0)):
        reader.UpdateTimeStep(time)
        grid = reader.GetOutputDataObject(0)
        assert grid.GetNumberOfCells() == len(info["tri"])
        disp = np.zeros_like(info["skin"])
        disp[:, 1] = -AMP * frac * info["bump"]
        pd = grid.GetPointData()
        assert {pd.GetArrayName(i) for i in range(pd.GetNumberOfArrays())} == {
            "displacement_mm", "free", "skull_displacement_mm"}, time
        np.testing.assert_allclose(vtk_to_numpy(grid.GetPoints().GetData()), info["skin"] + disp, atol=1e-9)
        np.testing.assert_allclose(vtk_to_numpy(pd.GetArray("displacement_mm")), disp, atol=1e-9)
        np.testing.assert_array_equal(vtk_to_numpy(pd.GetArray("free")), info["free"].astype(np.uint8))
        skull = np.outer(info["jaw"], [0.0, -AMP * frac, 0.0])
        np.testing.assert_allclose(vtk_to_numpy(pd.GetArray("skull_displacement_mm")), skull, atol=1e-9)


def test_inspect_result_summary(result, capsys):
    path, info = result
    assert cli.main(["inspect", path]) == 0
    out = capsys.readouterr().out
    nfree = int(info["free"].sum())
    touch = int(info["free"][info["tri"]].any(axis=1).sum())
    assert f"free region: {nfree} of {len(info['skin'])} vertices" in out
    assert f"{touch} of {len(info['tri'])} triangles touch a free vertex" in out
    assert "steps written 2, steps_done 2, planned 2" in out
    lines = [l.split() for l in out.splitlines() if l.strip().startswith(("0001 ", "0002 "))]
    assert len(lines) == 2
    mag2 = AMP * info["bump"]
    assert float(lines[1][2]) == pytest.approx(mag2.max(), rel=1e-3)                # max |d|
    assert float(lines[1][3]) == pytest.approx(mag2[info["free"]].mean(), rel=1e-3)  # mean over free
    assert float(lines[0][2]) == pytest.approx(mag2.max() / 2, rel=1e-3)
    assert "CONVERGED_ITS x3" in out and "total: assemble 1.5 s, solve 0.75 s" in out


# ---------------------------------------------------------------- log

def test_log_levels_and_quiet(rank0, capsys):
    lg = log.get_logger("test")
    assert lg.name == "facepetsc.test" and log.get_logger("facepetsc.x").name == "facepetsc.x"
    lg.info("hello %d", 1)
    lg.debug("hidden")
    lg.warning("careful")
    err = capsys.readouterr().err
    assert "test: hello 1" in err and "hidden" not in err and "test: warning: careful" in err
    log.set_verbosity(True)
    lg.info("not shown")
    lg.error("shown")
    err = capsys.readouterr().err
    assert "not shown" not in err and "error: shown" in err
    assert list(log.progress(range(5), desc="quiet")) == list(range(5))
    assert capsys.readouterr().err == ""


def test_log_other_ranks_errors_only(monkeypatch, capsys):
    monkeypatch.setattr(log, "rank", lambda: 1)
    log.set_verbosity(False)
    try:
        lg = log.get_logger("test")
        lg.info("rank one info")
        lg.warning("rank one warning")
        lg.error("rank one error")
        assert list(log.progress(iter(range(3)), desc="steps")) == [0, 1, 2]
        err = capsys.readouterr().err
        assert err == "[rank 1] test: error: rank one error\n"
    finally:
        monkeypatch.setattr(log, "rank", lambda: 0)
        log.set_verbosity(False)


def test_progress_not_a_terminal_and_terminal(rank0, capsys, monkeypatch):
    assert list(log.progress(range(4), desc="steps")) == [0, 1, 2, 3]
    err = capsys.readouterr().err
    assert "steps: 4/4 done in" in err and "\r" not in err
    assert list(log.progress(range(4), desc="steps", quiet=True)) == [0, 1, 2, 3]
    assert capsys.readouterr().err == ""

    class TTY(io.StringIO):
        def isatty(self):
            return True
    tty = TTY()
    monkeypatch.setattr("sys.stderr", tty)
    assert list(log.progress(range(3), desc="steps")) == [0, 1, 2]
    text = tty.getvalue()
    assert text.startswith("\rsteps [") and "3/3" in text and text.endswith("\n")


def test_cli_quiet_flag(result, rank0, tmp_path, capsys):
    path, _ = result
    assert cli.main(["export", path, "--format", "stl", "--out", str(tmp_path / "a")]) == 0
    assert "wrote" in capsys.readouterr().err
    assert cli.main(["export", path, "--format", "stl", "--out", str(tmp_path / "b"), "--quiet"]) == 0
    assert capsys.readouterr().err == ""
    assert cli.main(["--quiet", "export", path, "--format", "stl", "--out", str(tmp_path / "c")]) == 0
    assert capsys.readouterr().err == ""
