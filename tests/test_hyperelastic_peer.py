"""The neo-Hookean voxel model against an independent peer, FElupe (hexahedra, the u-p-J
three-field variation with a constant pressure and dilatation per cell), with exactly the
same strain energy: mu/2 (J^(-2/3) tr C - 3) + kappa/2 (Jbar - 1)^2 (FElupe's
`ThreeFieldVariation(NeoHooke(mu, bulk))`, solvers/volume/hyperelastic.py). A block of two
tissue layers with a stiff inclusion, its bottom clamped, its top moved 30 % of its height
up and 30 % sideways (stretch and shear), the sides free."""
import numpy as np
import pytest
from petsc4py import PETSc
from petsc_testing import petsc_options
from test_volume import shape_nodes

from facepetsc import hex8
from facepetsc.solvers.volume.hyperelastic import VoxelHyperelastic

fem = pytest.importorskip("felupe")

SHAPE = (6, 5, 5)          # elements along z, y, x
H = 1.0


def block_moduli():
    young = np.ones(SHAPE)
    young[SHAPE[0] // 2:] = 3.0        # the upper layer
    young[2:4, 2:4, 2:4] = 30.0        # the inclusion
    return young


def top_move():
    height = SHAPE[0] * H
    return np.array([0.3 * height, 0.0, 0.3 * height])


def ours(poisson, comm=None):
    prescribed = np.zeros(shape_nodes(SHAPE), dtype=bool)
    prescribed[0] = prescribed[-1] = True
    values = np.zeros(shape_nodes(SHAPE) + (3,))
    values[-1] = top_move()
    model = VoxelHyperelastic(block_moduli(), (H, H, H), poisson=poisson, comm=comm)
    with petsc_options(ksp_rtol=1e-12, snes_rtol=1e-12):
        u = model.solve_path(prescribed, lambda f: f * values, 0.0, 1.0)
    model.destroy()
    return u


def peer(poisson, three_field=True, increments=4):
    """FElupe's answer on the same grid, as a node array (nnz, nny, nnx, 3)."""
    nz, ny, nx = SHAPE
    mesh = fem.Cube(a=(0, 0, 0), b=(nx * H, ny * H, nz * H), n=(nx + 1, ny + 1, nz + 1))
    region = fem.RegionHexahedron(mesh)
    cell = np.floor(mesh.points[mesh.cells].mean(axis=1) / H).astype(int)
    mu, kappa = hex8.shear_bulk(block_moduli()[cell[:, 2], cell[:, 1], cell[:, 0]], poisson)
    if three_field:
        fields = fem.FieldsMixed(region, n=3)
        material = fem.ThreeFieldVariation(fem.NeoHooke(mu=mu, bulk=kappa))
    else:   # the displacement-only element (J at each Gauss point): a different discrete energy
        fields = fem.FieldContainer([fem.Field(region, dim=3)])
        material = fem.NeoHooke(mu=mu, bulk=kappa)
    solid = fem.SolidBody(material, fields)
    u = fields[0]
    height = nz * H
    bounds = {"bottom": fem.Boundary(u, fz=0.0),
              "x": fem.Boundary(u, fz=height, skip=(0, 1, 1)),
              "y": fem.Boundary(u, fz=height, skip=(1, 0, 1)),
              "z": fem.Boundary(u, fz=height, skip=(1, 1, 0))}
    ramp = np.linspace(0.0, 1.0, increments + 1)[1:]
    move = top_move()
    step = fem.Step(items=[solid], ramp={bounds["x"]: move[0] * ramp, bounds["z"]: move[2] * ramp},
                    boundaries=bounds)
    fem.Job(steps=[step]).evaluate(tol=1e-12, verbose=0)
    node = np.rint(mesh.points / H).astype(int)
    out = np.zeros(shape_nodes(SHAPE) + (3,))
    out[node[:, 2], node[:, 1], node[:, 0]] = u.values
    return out


@pytest.mark.parametrize("poisson", [0.45, 0.49])
def test_agrees_with_felupe_three_field(poisson):
    """1e-3 relative in displacement is asked; the two minimise the same discrete energy, so
    they agree to the Newton tolerances (measured: 1e-14)."""
    u = ours(poisson, PETSc.COMM_WORLD)
    reference = peer(poisson)
    scale = np.abs(reference).max()
    assert scale > 1.7
    assert np.abs(u - reference).max() < 1e-6 * scale
    # the free sides moved (the comparison is not of prescribed values only)
    free = np.ones(shape_nodes(SHAPE), dtype=bool)
    free[0] = free[-1] = False
    assert np.abs(reference[free]).max() > 0.5


def test_the_comparison_can_fail():
    """FElupe's displacement-only element (J at every Gauss point, a stiffer energy as nu -> 1/2)
    differs by far more than the tolerance: the agreement above is the formulation's."""
    u = ours(0.49)
    other = peer(0.49, three_field=False)
    assert np.abs(u - other).max() > 1e-3 * np.abs(other).max()
