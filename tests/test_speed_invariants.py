"""What the speed work of issue 24 must not change (accuracy, not time: no timed tests).

The tissue model's answer on the shipped plans (run/plans/cthead_*.toml, on the
shipped CT) against an independent solve of the same block-3 system: the
system (K (x) I_3 + S) d = f gathered from the scene and solved by SciPy's
SuperLU, no PETSc solver, no CG, no factor kept across steps; the result
file's bone surface referenced in the model (identical arrays, refused when
the model is gone or changed); the bone's display mesh made of the surface's
own vertices with their own movement; the ray ends' bone normals computed
around the wanted vertices only, bit for bit the whole surface's.
"""
import os
import shutil

import h5py
import numpy as np
import pytest
import scipy.sparse as sp
from mpi4py import MPI
from scipy.sparse.linalg import spsolve

from facepetsc import mesh as meshlib
from facepetsc.errors import InputError
from facepetsc.results import ResultFile
from facepetsc.schema import read_model
from facepetsc.solvers.plan import load_plan
from facepetsc.solvers.surface.scene import Scene
from facepetsc.solvers.surface.simulate import run_simulation

HERE = os.path.dirname(__file__)
CTHEAD = os.path.join(HERE, "..", "..", "shared", "data", "cthead.npz")
PLANS = [os.path.join(HERE, "..", "run", "plans", f"cthead_{name}.toml") for name in ("mandible_8mm", "maxilla_5mm")]
needs_ct = pytest.mark.skipif(not os.path.exists(CTHEAD), reason="shipped CT not found")
# the accuracy the speed work keeps (issue 24: within 1e-3 mm of the answer)
TOL_MM = 1e-3


@pytest.fixture(scope="module")
def cthead_model(tmp_path_factory):
    """The shipped CT preprocessed once (3000 triangles) by rank 0, read by every rank."""
    comm = MPI.COMM_WORLD
    path = None
    if comm.rank == 0:
        from facepetsc.preprocess.defaults import default_params
        from facepetsc.preprocess.pipeline import run_pipeline, write_model
        path = str(tmp_path_factory.mktemp("cthead") / "model.h5")
        model, info = run_pipeline(CTHEAD, default_params(triangles=3000, intensity_offset=-1024.0))
        write_model(path, model, info)
    return comm.bcast(path, root=0)


def _global_rows(mpicomm, local):
    return np.concatenate(mpicomm.allgather(np.asarray(local)), axis=0)


class Recorder:
    """Wraps the tissue model's solve: keeps each step's system (P, the spring rows'
    excess S - s_bar I, the right-hand side) and CG's answer, gathered on every rank."""

    def __init__(self, springs):
        self.springs, self.inner, self.steps = springs, springs.solve, []
        springs.solve = self

    def __call__(self, system, terms, rhs, k, d_prev):
        x, reasons, its = self.inner(system, terms, rhs, k, d_prev)
        solver, comm = self.springs.block_solver, system.mpicomm
        ai, aj, av = system.mat.getValuesCSR()
        P = sp.vstack(comm.allgather(sp.csr_matrix((av, aj, ai), shape=(system.nlocal, system.nfree)))).tocsr()
        rows = _global_rows(comm, system.rstart + solver.rows)
        excess = _global_rows(comm, solver.excess.reshape(-1, 3, 3))
        self.steps.append({"P": P, "rows": rows, "excess": excess, "rhs": _global_rows(comm, rhs),
                           "x": _global_rows(comm, x), "its": sum(its), "columns": self.springs.columns,
                           "blocks": terms.blocks[0], "free_dofs": system.free_dofs})
        return x, reasons, its


def direct_block_solve(step):
    """(P (x) I_3 + (S - s_bar I) on the spring rows) d = f by SuperLU, DOF i component c at 3 i + c."""
    n = step["P"].shape[0]
    rows = step["rows"]
    r = (3 * rows[:, None, None] + np.arange(3)[None, :, None]) * np.ones((1, 1, 3), int)
    c = (3 * rows[:, None, None] + np.arange(3)[None, None, :]) * np.ones((1, 3, 1), int)
    E = sp.csr_matrix((step["excess"].ravel(), (r.ravel(), c.ravel())), shape=(3 * n, 3 * n))
    A = (sp.kron(step["P"], sp.identity(3)) + E).tocsc()
    if step["columns"] is not None:
        A = (A - column_load_matrix(step, n)).tocsc()
    return spsolve(A, step["rhs"].ravel()).reshape(n, 3)


def column_load_matrix(step, n):
    """The tissue columns' load S_i delta_i(d) (solvers/surface/tissue_columns.py) as a matrix on
    the free DOFs (3 i + c), assembled from its parts: a load linear in the answer, which the
    tissue model applies in its GMRES operator (tissue_columns.ColumnLoad) and this test as a matrix."""
    cols, blocks = step["columns"], step["blocks"]
    nv = cols.nv
    # delta (nv, 3) = N d: row 3 r + c of N is -factor_r n_rc (mean @ strain)[r]
    ms = (cols.mean @ cols.strain).tocoo()
    k = np.repeat(np.arange(3), len(ms.data))
    N = sp.csr_matrix((np.tile(-cols.factor[ms.row] * ms.data, 3) * cols.normals[np.tile(ms.row, 3), k],
                       (3 * cols.rows[np.tile(ms.row, 3)] + k, np.tile(ms.col, 3))), shape=(3 * nv, 3 * nv))
    B = sp.block_diag(list(blocks), format="csr")
    M = (B @ N).tocoo()                                   # vertex DOFs (3 v + c) -> loads (3 v + c)
    free = np.full(3 * nv, -1, np.int64)                  # vertex v's value DOF 3 v -> its free row
    fd = np.asarray(step["free_dofs"])
    value = (fd < 3 * nv) & (fd % 3 == 0)
    free[3 * (fd[value] // 3)] = np.flatnonzero(value)
    fr, fc = free[3 * (M.row // 3)], free[3 * (M.col // 3)]
    keep = (fr >= 0) & (fc >= 0)
    return sp.csr_matrix((M.data[keep], (3 * fr[keep] + M.row[keep] % 3, 3 * fc[keep] + M.col[keep] % 3)),
                         shape=(3 * n, 3 * n))


def run_scene(model_path, plan_path, steps=None, options=()):
    """The plan's loading steps on a Scene, each step's system recorded; (scene's Steps, recorder)."""
    from petsc4py import PETSc
    plan = load_plan(plan_path)
    if steps is not None:
        import dataclasses
        plan = dataclasses.replace(plan, loading=dataclasses.replace(plan.loading, steps=steps))
    opts = PETSc.Options()
    for key, value in options:
        opts.setValue(key, value)
    try:
        scene = Scene(read_model(model_path), plan)
        rec = Recorder(scene.springs)
        out = list(scene.steps())
        scene.close()
    finally:
        for key, _ in options:
            opts.delValue(key)
    return out, rec


@needs_ct
@pytest.mark.parametrize("plan", PLANS, ids=["mandible", "maxilla"])
def test_tissue_answer_matches_an_independent_direct_solve(cthead_model, plan):
    """One step and a 3-step job (its later steps keep step 1's factor and start from the
    last answer): every step's skin within 1e-3 mm of SuperLU's solve of that step's system."""
    for steps in (1, 3):
        out, rec = run_scene(cthead_model, plan, steps=steps)
        assert len(rec.steps) == steps
        for k, step in enumerate(rec.steps):
            exact = direct_block_solve(step)
            err = np.abs(step["x"] - exact).max()
            assert np.abs(exact).max() > 0.5            # the plan moves the face (mm)
            assert err < TOL_MM, f"step {k + 1}/{steps}: CG differs from the direct solve by {err:.2e} mm"
        if steps == 3:
            assert rec.steps[2]["its"] < rec.steps[0]["its"]   # later steps start close (and keep the factor)


@needs_ct
def test_tissue_answer_without_the_second_level_or_factor_reuse_is_the_same(cthead_model):
    """The preconditioner's options change the iteration count, not the answer (1e-3 mm)."""
    base, rec = run_scene(cthead_model, PLANS[0], steps=2)
    other, rec2 = run_scene(cthead_model, PLANS[0], steps=2, options=[("facepetsc_spring_local_ratio", "0"),
                                                                      ("facepetsc_spring_reuse_factor", "false")])
    assert rec2.steps[0]["its"] > rec.steps[0]["its"]     # the second level does cut iterations
    for a, b in zip(base, other):
        assert np.abs(a.skin_displacement - b.skin_displacement).max() < TOL_MM


@needs_ct
def test_result_references_the_models_bone(cthead_model, tmp_path):
    """The result links the model's bone (the same arrays, a small file), keeps its own per-vertex
    segment and teeth, and is refused with one line once the model is gone or changed."""
    comm = MPI.COMM_WORLD
    folder = comm.bcast(str(tmp_path), root=0)
    model = os.path.join(folder, "model.h5")
    if comm.rank == 0:
        shutil.copy(cthead_model, model)
    comm.Barrier()
    out = os.path.join(folder, "result.h5")
    run_simulation(model, PLANS[0], out, overwrite=True)
    comm.Barrier()
    if comm.rank == 0:
        m = read_model(model)
        with ResultFile(out) as res:
            link = res.h5.get("bone/vertices", getlink=True)
            assert isinstance(link, h5py.ExternalLink)
            np.testing.assert_array_equal(res.h5["bone/vertices"][()], m["bone/vertices"])
            np.testing.assert_array_equal(res.h5["bone/triangles"][()], m["bone/triangles"])
            seg = res.h5["bone/segment"][()]
            assert seg.shape == (len(m["bone/vertices"]),) and (seg == 0).any() and (seg == -1).any()
        bone_bytes = m["bone/vertices"].nbytes + m["bone/triangles"].nbytes
        assert os.path.getsize(out) < bone_bytes / 4
        # the exports: the display mesh by default, the whole surface with --full-bone
        from facepetsc import cli
        from facepetsc.outputs.step import DISPLAY_TRIANGLES
        faces = {}
        for name, extra in (("display", []), ("full", ["--full-bone"])):
            assert cli.main(["export", out, "--format", "ply", "--skull", *extra, "--out",
                             os.path.join(folder, name), "-q"]) == 0
            with open(os.path.join(folder, f"{name}_bone_after.ply"), "rb") as f:
                head = f.read(2048).decode("latin-1")
            faces[name] = int(head.split("element face ")[1].split()[0])
        assert faces["full"] == len(m["bone/triangles"]) > DISPLAY_TRIANGLES >= faces["display"] > 1000
        # the folder moved whole (model and result together): the link is relative, still read
        moved = os.path.join(folder, "moved")
        os.mkdir(moved)
        for name in ("model.h5", "result.h5"):
            os.rename(os.path.join(folder, name), os.path.join(moved, name))
        with ResultFile(os.path.join(moved, "result.h5")) as res:
            np.testing.assert_array_equal(res.h5["bone/vertices"][()], m["bone/vertices"])
        for name in ("model.h5", "result.h5"):
            os.rename(os.path.join(moved, name), os.path.join(folder, name))
        with h5py.File(model, "a") as h5:   # the model changes: its checksum no longer matches
            h5.attrs["note"] = "edited"
        with pytest.raises(InputError, match="changed since the run"):
            ResultFile(out)
        os.remove(model)
        with pytest.raises(InputError, match="which is gone"):
            ResultFile(out)
    comm.Barrier()


def test_display_bone_keeps_the_surfaces_own_vertices():
    """Bone.display: at most DISPLAY_TRIANGLES triangles on vertices of the surface itself, each
    with its own segment and movement; a small surface is shown whole."""
    import pyvista

    from facepetsc.outputs import step as stepmod
    sphere = pyvista.Sphere(radius=30.0, theta_resolution=400, phi_resolution=400).triangulate()
    v = np.asarray(sphere.points, float)
    t = np.asarray(sphere.faces).reshape(-1, 4)[:, 1:].astype(np.int64)
    assert len(t) > stepmod.DISPLAY_TRIANGLES
    seg = np.where(v[:, 2] > 0, 0, -1)
    moved = v + np.where(seg[:, None] == 0, [0.0, -8.0, 0.0], 0.0)
    bone = stepmod.Bone(v, t, seg, None, moved)
    shown = bone.display
    assert 1000 < len(shown.triangles) <= stepmod.DISPLAY_TRIANGLES
    _, idx = meshlib_nearest(v, shown.vertices)
    np.testing.assert_array_equal(shown.vertices, v[idx])
    np.testing.assert_array_equal(shown.segment, seg[idx])
    np.testing.assert_array_equal(shown.moved, moved[idx])
    small = stepmod.Bone(v[:3], np.array([[0, 1, 2]]), seg[:3], None, moved[:3])
    assert small.display is small


def meshlib_nearest(points, query):
    from scipy.spatial import cKDTree
    return cKDTree(points).query(query)


def test_ray_end_normals_on_the_wanted_vertices_are_the_whole_surfaces():
    """The ray ends' bone normals from the triangles around them alone equal vertex_normals of
    the whole surface, bit for bit."""
    from facepetsc.solvers.surface.springs import _normals_at
    rng = np.random.default_rng(3)
    v = rng.normal(size=(2000, 3))
    t = rng.integers(0, 2000, size=(6000, 3))
    which = rng.integers(0, 2000, size=300)
    np.testing.assert_array_equal(_normals_at(v, t, which), meshlib.vertex_normals(v, t)[which])


def _teeth_whole_box(hu, spacing, vertices, front, enamel_hu, radius_mm=3.0, min_voxels=20):
    """tooth_vertices as it was: the distance transform over the whole crop, SciPy's centres of mass."""
    import scipy.ndimage as ndi

    from facepetsc.preprocess import bone
    lo, hi = bone._crop(hu.shape, spacing, vertices, radius_mm + 2 * spacing.max())
    enamel = hu[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] > enamel_hu
    lab, n = ndi.label(enamel)
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    ok = sizes >= min_voxels
    if front is not None:
        centres = np.asarray(ndi.center_of_mass(enamel, lab, np.arange(1, n + 1))).reshape(-1, 3)
        ahead = ((centres + lo)[:, ::-1] * spacing[::-1]) @ front[0]
        ok[1:] &= ahead >= (vertices @ front[0]).max() - front[1]
    ok[0] = False
    dist = ndi.distance_transform_edt(~ok[lab], sampling=spacing)
    idx = vertices[:, ::-1] / spacing - lo
    return ndi.map_coordinates(dist, idx.T, order=1, mode="nearest") <= radius_mm


@pytest.mark.parametrize("depth", [None, 200.0, 60.0])
def test_teeth_flags_are_the_whole_box_computation(depth):
    """tooth_vertices (the distance only near the enamel, centres by bincount) flags the same
    bone vertices as the whole-box distance transform, with and without the depth rule."""
    import scipy.ndimage as ndi

    from facepetsc.preprocess import bone
    rng = np.random.default_rng(7)
    spacing = np.array([2.0, 1.0, 1.0])
    hu = ndi.gaussian_filter(rng.normal(size=(40, 90, 90)), 2.0)
    hu = 1000.0 + 2500.0 * hu / hu.max()         # a few blobs above 1900 "HU"
    vertices = rng.uniform([5, 5, 10], [85, 85, 70], size=(4000, 3))
    front = None if depth is None else (np.array([0.0, -1.0, 0.0]), depth)
    expect = _teeth_whole_box(hu, spacing, vertices, front, 1900.0)
    got = bone.tooth_vertices(hu, spacing, vertices, front=front, enamel_hu=1900.0)
    assert 0 < expect.sum() < len(vertices)
    np.testing.assert_array_equal(got, expect)
