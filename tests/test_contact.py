"""Frictionless contact in the neo-Hookean voxel model (solvers/volume/hyperelastic.py): tissue
on a rigid plate (the teeth's contact: slide and separate, no penetration) and a block cut
along a slit (duplicated nodes in contact). Against FElupe (a pressed block: the same energy,
its bottom's normal displacement prescribed, an independent code) and a symmetry argument
(the slit block pushed is two plate problems of half the move)."""
import numpy as np
import pytest
from petsc4py import PETSc
from petsc_testing import petsc_options
from test_volume import shape_nodes

from facepetsc import hex8
from facepetsc.solvers.volume.hyperelastic import VoxelHyperelastic, element_strains

SHAPE = (4, 3, 3)       # tissue voxels along z, y, x; the plate under z = 0
H = 1.0
POISSON = 0.45
PRESS = 0.2             # mm the plate goes up into the block (5 % of its height)


@pytest.fixture(autouse=True)
def no_solver_defaults_left():
    opts = PETSc.Options()
    for key in ("ksp_type", "pc_type", "pc_factor_mat_solver_type", "snes_type", "facepetsc_contact_penalty"):
        if opts.hasName(key):
            opts.delValue(key)
    yield


def plate_block(move, shape=SHAPE, penalty=1e2, contact=True, bonded=False, comm=None):
    """A block clamped on top (z = nz H) on a rigid plate under it that moves by `move`: its
    bottom nodes in frictionless contact (contact), tied normally (slip, contact=False) or
    bonded. Returns (u, contact_state, model's P)."""
    nodes = shape_nodes(shape)
    prescribed = np.zeros(nodes, dtype=bool)
    prescribed[-1] = True
    values = np.zeros(nodes + (3,))
    values[0] = move
    normals = np.zeros(nodes + (3,))
    normals[0, ..., 2] = 1.0                      # out of the plate, into the tissue
    if bonded:
        prescribed[0] = True
    with petsc_options(ksp_rtol=1e-10, snes_rtol=1e-10, facepetsc_contact_penalty=penalty):
        model = VoxelHyperelastic(np.ones(shape), (H, H, H), poisson=POISSON, comm=comm, contact=contact)
        model.set_loads(slip_normals=None if bonded else normals)
        u = model.solve_path(prescribed, lambda f: f * values, 0.0, 1.0,
                             slip_values_at=None if bonded else (lambda f: f * values))
        state = model.contact_state()
        scale = model._contact_scale() if contact else None
    model.destroy()
    return u, state, scale


def felupe_pressed_block(press, shape=SHAPE):
    """FElupe's three-field neo-Hookean block, top clamped, bottom's u_z = press, its x, y free:
    (node displacement (nnz, nny, nnx, 3), the bottom's total reaction force)."""
    fem = pytest.importorskip("felupe")
    nz, ny, nx = shape
    mesh = fem.Cube(a=(0, 0, 0), b=(nx * H, ny * H, nz * H), n=(nx + 1, ny + 1, nz + 1))
    region = fem.RegionHexahedron(mesh)
    mu, kappa = hex8.shear_bulk(np.ones(1), POISSON)
    fields = fem.FieldsMixed(region, n=3)
    solid = fem.SolidBody(fem.ThreeFieldVariation(fem.NeoHooke(mu=mu[0], bulk=kappa[0])), fields)
    u = fields[0]
    bounds = {"top": fem.Boundary(u, fz=nz * H),
              "bottom": fem.Boundary(u, fz=0.0, skip=(1, 1, 0))}
    ramp = np.linspace(0.0, press, 3)[1:]
    step = fem.Step(items=[solid], ramp={bounds["bottom"]: ramp}, boundaries=bounds)
    fem.Job(steps=[step]).evaluate(tol=1e-12, verbose=0)
    force = solid.assemble.vector().toarray().ravel()[:u.values.size].reshape(-1, 3)
    bottom = np.isclose(mesh.points[:, 2], 0.0)
    out = np.zeros(shape_nodes(shape) + (3,))
    node = np.rint(mesh.points / H).astype(int)
    out[node[:, 2], node[:, 1], node[:, 0]] = u.values
    return out, float(force[bottom, 2].sum())


# ---------------------------------------------------------------- a block on a rigid plate

def test_pressed_block_does_not_penetrate_and_its_force_is_felupes():
    """The plate pushed 0.2 mm up: the bottom nodes stay on it to the penalty's tolerance
    (penetration = force / P), the penetration falls as 1/P, and the contact force is FElupe's
    reaction force for the same block with the bottom's normal displacement prescribed."""
    move = np.array([0.0, 0.0, PRESS])
    reference, reaction = felupe_pressed_block(PRESS)
    assert reaction > 0.0       # FElupe's internal force on the bottom: what the plate pushes up with
    penetrations, forces = [], []
    for penalty in (1e1, 1e2, 1e3):
        u, state, scale = plate_block(move, penalty=penalty, comm=PETSc.COMM_WORLD)
        nodes, gap, force = state["teeth"]
        assert len(nodes) == np.prod(shape_nodes(SHAPE)[1:])
        assert np.all(force >= 0.0) and np.all(gap <= 0.0)       # every bottom node in contact
        np.testing.assert_allclose(force, -scale * gap, rtol=1e-12)
        penetrations.append(-gap.min())
        forces.append(force.sum())
        # the stated tolerance: the penetration is the node's contact force over P
        assert -gap.min() <= force.max() / scale * (1 + 1e-9)
        # against FElupe: the penalty's field is the prescribed one, to the penetration's order
        assert np.abs(u - reference).max() < 20 * penetrations[-1]
    assert penetrations[0] < 0.02 * PRESS
    for a, b in zip(penetrations, penetrations[1:]):
        assert 8.0 < a / b < 12.0                                 # 1/P
    # the contact force converges to FElupe's reaction as P grows
    errors = [abs(f - reaction) / reaction for f in forces]
    assert errors[-1] < 2e-3 and errors[0] > 3 * errors[-1]


def test_pulled_away_plate_separates():
    """The plate moved 0.2 mm down: no contact force, the block unstressed (u = 0); with the
    bilateral slip tie instead (contact off) the plate pulls the block down: sensitivity."""
    move = np.array([0.0, 0.0, -PRESS])
    u, state, _ = plate_block(move, comm=PETSc.COMM_WORLD)
    nodes, gap, force = state["teeth"]
    assert np.all(force == 0.0)
    np.testing.assert_allclose(gap, PRESS, atol=1e-9)
    assert np.abs(u).max() < 1e-9
    tied, _, _ = plate_block(move, contact=False, comm=PETSc.COMM_WORLD)
    assert tied[0, ..., 2].mean() < -0.9 * PRESS


def test_sliding_plate_leaves_the_tissue_unsheared():
    """Pressed and slid 1 mm along x: frictionless, the block takes no tangential load, its
    field is the pressed-only one; a bonded bottom is sheared by the slide."""
    pressed, _, _ = plate_block(np.array([0.0, 0.0, PRESS]), comm=PETSc.COMM_WORLD)
    slid, state, _ = plate_block(np.array([1.0, 0.0, PRESS]), comm=PETSc.COMM_WORLD)
    assert np.abs(slid - pressed).max() < 1e-8
    strain, _ = element_strains(slid, np.ones(SHAPE, bool), H)
    # E_zx: the clamped top's barrelling only (antisymmetric in x, mean 0); bonded: the slide's shear
    assert abs(strain[..., 5].mean()) < 1e-9
    bonded, _, _ = plate_block(np.array([1.0, 0.0, PRESS]), bonded=True, comm=PETSc.COMM_WORLD)
    strain_b, _ = element_strains(bonded, np.ones(SHAPE, bool), H)
    assert strain_b[..., 5].mean() < -0.05 or strain_b[..., 5].mean() > 0.05
    assert np.abs(bonded - pressed).max() > 0.5


# ---------------------------------------------------------------- a block cut along a slit

SLIT_SHAPE = (8, 3, 3)
SLIT_LEVEL = 4          # the node plane z = 4 H: the slit


def slit_block(top_move, slit=True, penalty=1e3, comm=None):
    """Bottom clamped, top clamped and moved; the node plane SLIT_LEVEL cut (duplicated)."""
    nodes = shape_nodes(SLIT_SHAPE)
    prescribed = np.zeros(nodes, dtype=bool)
    prescribed[0] = prescribed[-1] = True
    values = np.zeros(nodes + (3,))
    values[-1] = top_move
    cut = np.zeros(nodes, dtype=bool)
    cut[SLIT_LEVEL] = True
    with petsc_options(ksp_rtol=1e-10, snes_rtol=1e-10, facepetsc_contact_penalty=penalty):
        model = VoxelHyperelastic(np.ones(SLIT_SHAPE), (H, H, H), poisson=POISSON, comm=comm,
                                  slit=cut if slit else None)
        u = model.solve_path(prescribed, lambda f: f * values, 0.0, 1.0)
        state = model.contact_state()
        copies = model.dup_state.copy(), model.dup_nodes.copy()
    model.destroy()
    return u, state, copies


def test_slit_block_pushed_transmits_the_plate_blocks_force():
    """The top pushed down 0.4 mm: by symmetry the slit stays a plane moving 0.2 mm down and each
    half is the plate problem of half the move (test above; FElupe's reaction): the slit carries
    that force, its faces do not pass each other (to the penalty's tolerance). The nodes of the
    slit plane belong to the lower half, their copies to the upper one."""
    u, state, (dups, where) = slit_block(np.array([0.0, 0.0, -2 * PRESS]), comm=PETSc.COMM_WORLD)
    nodes, gap, force = state["slit"]
    assert len(nodes) == 16 and np.all(nodes[:, 0] == SLIT_LEVEL)
    assert np.all(gap <= 0.0) and -gap.min() < 1e-3 * PRESS
    _, reaction = felupe_pressed_block(PRESS, shape=(SLIT_LEVEL,) + SLIT_SHAPE[1:])
    assert abs(force.sum() - reaction) < 5e-3 * reaction
    # the copies (lower half's top) and the nodes (upper half's bottom) both 0.2 mm down
    np.testing.assert_allclose(dups[:, 2], -PRESS, atol=2e-3 * PRESS)
    np.testing.assert_allclose(u[SLIT_LEVEL, ..., 2], -PRESS, atol=2e-3 * PRESS)


def test_slit_block_pulled_apart_separates_and_fused_stretches():
    """The top pulled up 0.4 mm: the slit opens (no force), the lower half stays, the upper half
    moves up rigidly; the same block without the slit stretches (the cut matters)."""
    move = np.array([0.0, 0.0, 2 * PRESS])
    u, state, (dups, _) = slit_block(move, comm=PETSc.COMM_WORLD)
    nodes, gap, force = state["slit"]
    assert np.all(force == 0.0)
    np.testing.assert_allclose(gap, 2 * PRESS, atol=1e-8)
    # the lower half (with the slit's nodes) stays, the upper half (with their copies) goes up
    assert np.abs(u[:SLIT_LEVEL + 1]).max() < 1e-8
    np.testing.assert_allclose(u[SLIT_LEVEL + 1:], np.broadcast_to(move, u[SLIT_LEVEL + 1:].shape), atol=1e-8)
    np.testing.assert_allclose(dups, np.broadcast_to(move, dups.shape), atol=1e-8)
    fused, _, _ = slit_block(move, slit=False, comm=PETSc.COMM_WORLD)
    assert abs(fused[SLIT_LEVEL, 1, 1, 2] - PRESS) < 0.1 * PRESS     # the middle plane half way
    assert np.abs(fused - u).max() > 0.1


# ---------------------------------------------------------------- the lip slit on a voxel grid

def mouth_grid():
    """Voxels (z down, the face towards -y, 1 mm): upper and lower incisors (bone) with a gap
    between their tips at z 5..6, lips in front of them fused across it, a tongue behind them,
    (tissue, bone, teeth points at the bone voxels' front faces)."""
    shape = (12, 12, 9)
    tissue = np.zeros(shape, dtype=bool)
    bone = np.zeros(shape, dtype=bool)
    bone[1:5, 4:6, 2:7] = True          # upper incisors, tips at z = 5
    bone[6:11, 4:6, 2:7] = True         # lower incisors, tips at z = 6
    tissue[0:12, 1:4, 0:9] = True       # the lips, fused at the incisal gap's level
    tissue[3:9, 7:11, 1:8] = True       # a tongue behind the teeth
    k, j, i = np.nonzero(bone)
    teeth = np.stack([i + 0.5, j * 1.0, k + 0.5], axis=1)
    return tissue, bone, teeth


def test_lip_slit_is_the_plane_between_the_incisal_tips_in_front_of_the_teeth():
    from facepetsc.solvers.volume.scene import lip_slit
    tissue, bone, teeth = mouth_grid()
    faces, level, z = lip_slit(tissue, bone, np.zeros(3), 1.0, teeth, (0.0, -1.0, 0.0))
    assert 5.0 <= z <= 6.0 and level in (5, 6)
    want = np.zeros(faces.shape, dtype=bool)
    want[1:4, 2:7] = True                  # the lips, over the teeth's width; not the tongue behind
    assert np.array_equal(faces, want)
    # a face whose lips are apart (air between) is no part of it: an open mouth cuts nothing
    tissue[level - 1, 1:4] = False
    faces, _, _ = lip_slit(tissue, bone, np.zeros(3), 1.0, teeth, (0.0, -1.0, 0.0))
    assert not faces.any()


def test_slit_nodes_are_duplicated_inside_its_faces_and_shared_at_its_front():
    """The slit's nodes to cut: its faces' corners, except where tissue across the plane goes
    on fused (the slit's front, here at the teeth's lateral ends) and prescribed nodes."""
    from types import SimpleNamespace

    from facepetsc.solvers.volume.scene import VolumeScene, lip_slit, voxels_to_nodes
    tissue, bone, teeth = mouth_grid()
    faces, level, _ = lip_slit(tissue, bone, np.zeros(3), 1.0, teeth, (0.0, -1.0, 0.0))
    prescribed = voxels_to_nodes(bone)
    scene = SimpleNamespace(young=tissue.astype(float), slit_level=level, slit_face=faces,
                            tissue_node=voxels_to_nodes(tissue), prescribed=prescribed)
    nodes = VolumeScene._slit_nodes(scene)
    assert np.all(nodes.sum(axis=(1, 2))[np.arange(13) != level] == 0)
    plane = nodes[level]
    # x nodes 2..7 span the faces' width: the outer ones (x 2 and 7) touch fused tissue beside it
    assert plane[1:4, 3:7].all() and not plane[:, 2].any() and not plane[:, 7].any()
    assert not plane[4].any()              # on the teeth: prescribed


def test_contact_and_slit_need_the_nonlinear_model(model_path, tmp_path, capsys):
    from test_volume import PHANTOM_PLAN

    from facepetsc import cli
    plan = tmp_path / "plan.toml"
    plan.write_text(PHANTOM_PLAN.format(t=[0.0, -8.0, 0.0]) + TEETH_REGION)
    for args in (["--teeth", "contact"], ["--lips", "slit"]):
        out = tmp_path / "bad.h5"
        code = cli.main(["simulate", model_path, "--plan", str(plan), "--model", "volume", "--out", str(out)]
                        + args)
        assert code == 2
        err = capsys.readouterr().err
        if PETSc.COMM_WORLD.rank == 0:
            assert "needs --material neo-hookean" in err and len(err.strip().splitlines()) == 1
        assert not out.exists() and not (tmp_path / "bad.h5.partial").exists()


TEETH_REGION = "[[teeth]]\nbox_min_mm = [0.0, 0.0, 66.0]\nbox_max_mm = [96.0, 47.5, 80.0]\n"


def test_teeth_contact_on_the_phantom_writes_its_nodes_and_differs_from_slip(model_path, tmp_path, comm):
    """`--teeth contact` on the phantom (its lower bone 2 mm forward, the plan's teeth region):
    the result holds the contact nodes (gap, pressure; some pressed, some separated, the
    penetration small), and the skin differs from the bilateral slip's, where the tissue
    behind the teeth is pulled along."""
    import h5py
    from test_volume import PHANTOM_PLAN

    from facepetsc import cli
    from facepetsc.results import ResultFile
    plan = tmp_path / "plan.toml"
    plan.write_text(PHANTOM_PLAN.format(t=[0.0, -2.0, 0.0]) + TEETH_REGION)
    skins = {}
    for teeth in ("slip", "contact"):
        out = tmp_path / f"{teeth}.h5"
        if comm is not None:
            out = type(tmp_path)(comm.bcast(str(out), root=0))
        assert cli.main(["simulate", model_path, "--plan", str(plan), "--model", "volume", "--voxel-mm", "4",
                         "--material", "neo-hookean", "--teeth", teeth, "--out", str(out),
                         "-ksp_rtol", "1e-8", "-snes_rtol", "1e-6"]) == 0
        with ResultFile(str(out)) as r:
            skins[teeth] = r.step()["displacement"]
        with h5py.File(str(out)) as h5:
            if teeth == "slip":
                assert "contact_gap" not in h5["volume"]
                continue
            gap, pressure = h5["volume/contact_gap"][()], h5["volume/contact_pressure"][()]
            assert np.all(h5["volume/contact_kind"][()] == 1) and len(gap) > 10
            assert (gap < 0).sum() > 0 and (gap > 1e-3).sum() > 0
            assert np.all(pressure[gap > 0] == 0) and np.all(pressure[gap < 0] > 0)
            assert -gap.min() < 0.05 * 2.0
            assert h5["steps/0001"].attrs["teeth_contact_nodes"] == (gap < 0).sum()
    assert np.linalg.norm(skins["contact"] - skins["slip"], axis=1).max() > 0.05


def mouth_scene(lips, comm=None):
    """A 1 mm label volume of a closed mouth (z down, the face towards -y): upper and lower
    jaw bone with a 2 mm bite between them, soft tissue around and in front (the lips fused
    across the bite), the lower jaw 2 mm forward; 2 mm voxels, teeth in contact."""
    from facepetsc.ct_frame import CTFrame
    from facepetsc.solvers.plan import parse_plan
    from facepetsc.solvers.volume.scene import LABEL_NAMES, VolumeScene
    bone, soft, air = (LABEL_NAMES.index(n) for n in ("bone", "muscle", "outside_air"))
    labels = np.full((40, 40, 40), air, np.uint8)
    labels[4:36, 8:34, 6:34] = soft
    labels[6:19, 16:30, 10:30] = bone          # upper jaw, incisal tips at z = 19
    labels[21:34, 16:30, 10:30] = bone         # lower jaw, tips at z = 21
    labels[19:21, 16:34, 6:34] = air           # the bite, behind the lips
    plan = parse_plan('[[segment]]\nname = "mandible"\nbox_min_mm = [0.0, 0.0, 20.0]\n'
                      'box_max_mm = [40.0, 40.0, 40.0]\ntranslation_mm = [0.0, -2.0, 0.0]\n'
                      '[boundary]\nmargin_mm = 2.0\n')
    k, j, i = np.nonzero(labels == bone)
    front = j == j.min()
    teeth = np.stack([i[front], j[front] - 0.5, k[front]], axis=1).astype(float)
    skin = np.array([[20.0, 8.2, 17.0], [20.0, 8.2, 23.0]])       # upper and lower lip
    return VolumeScene(labels, LABEL_NAMES, CTFrame((1.0, 1.0, 1.0)), plan, skin, np.ones(2, bool), voxel_mm=2.0,
                       teeth="contact", teeth_points=teeth, material="neo-hookean", lips=lips, fixed_faces=False,
                       comm=comm)


def test_lip_slit_frees_the_upper_lip_from_the_moving_lower_jaw(tmp_path):
    """The synthetic closed mouth: the slit is found at the bite and cut (its nodes duplicated);
    with it the upper lip follows the advanced lower jaw less than with fused lips (the slit
    matters), the lower lip (below the slit, from the copies) still follows it, the lips do not
    pass each other (gap >= -penalty tolerance) and the contact nodes go to /volume."""
    import h5py

    from facepetsc.solvers.volume.simulate import write_volume
    skins, states = {}, {}
    for lips in ("fused", "slit"):
        scene = mouth_scene(lips, PETSc.COMM_WORLD)
        with petsc_options(ksp_type="preonly", pc_type="lu", pc_factor_mat_solver_type="mumps", snes_rtol=1e-6):
            u, skins[lips] = scene.solve(1.0)
        states[lips] = scene.solver.contact_state()
        if lips == "slit":
            assert scene.slit_face.sum() > 10 and scene.slit_node.sum() > 10
            assert len(scene.solver.dup_nodes) == scene.slit_node.sum()

            class Writer:          # the result writer's part write_volume uses
                h5 = h5py.File(tmp_path / f"r{PETSc.COMM_WORLD.rank}.h5", "w")

                def write_volume(self, grid, fields):
                    self.h5.create_group("volume")
            writer = Writer()
            write_volume(writer, scene, u, states[lips])
            assert np.array_equal(np.unique(writer.h5["volume/contact_kind"][()]), [1, 2])
            assert writer.h5["volume/slit_displacement"].shape == (len(scene.solver.dup_nodes), 3)
            writer.h5.close()
        scene.destroy()
    assert states["fused"]["slit"] is None
    nodes, gap, force = states["slit"]["slit"]
    assert gap.min() > -1e-3 and gap.max() > 0.05          # no interpenetration; somewhere it opens
    upper_fused, upper_slit = -skins["fused"][0, 1], -skins["slit"][0, 1]
    assert upper_slit < upper_fused - 0.2                 # the upper lip lags the jaw more with the slit
    assert -skins["slit"][1, 1] > 1.5                     # the lower lip goes with it
