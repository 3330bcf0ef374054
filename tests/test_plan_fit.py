"""Inverse planning (solvers/surface/plan_fit.py): targets taken from a forward run are
met by the bone move that made them (0.05 mm / 0.1 degrees), bounds and the allowed
segments hold, and `facepetsc plan fit` writes an ordinary plan whose simulation gives
the targets to the reported residual."""

import numpy as np
import pytest
from petsc4py import PETSc
from petsc_testing import petsc_options, shared_files
from scipy.spatial.transform import Rotation
from test_basis import BASIS_TWO, MANDIBLE, MAXILLA, TIGHT_RTOL, full_dofs, plan_text

from facepetsc import cli
from facepetsc.errors import InputError
from facepetsc.outputs import landmarks as lm
from facepetsc.outputs.studio import landmark_points
from facepetsc.schema import read_model
from facepetsc.solvers.plan import parse_plan
from facepetsc.solvers.surface import basis as basislib
from facepetsc.solvers.surface.plan_fit import Target, fit_plan, parse_targets

COMM = PETSc.COMM_WORLD.tompi4py()


@pytest.fixture(scope="module")
def model(model_path):
    return read_model(model_path)


@pytest.fixture(scope="module")
def tight_basis(model):
    with petsc_options(ksp_rtol=TIGHT_RTOL):
        return basislib.Basis(*basislib.compute_basis(model, parse_plan(BASIS_TWO))[:2])


def targets_from(basis, dofs, count=40, seed=1):
    """Vertex targets: the forward run's displacement at `count` free vertices."""
    nv = len(basis.skin0)
    free = np.flatnonzero(basis.free)
    pick = np.random.default_rng(seed).choice(free, size=min(count, len(free)), replace=False)
    d = dofs[0:3 * nv:3] - basis.skin0
    return [Target(f"vertex:{v}", np.array([v]), np.array([1.0]), d[v]) for v in pick]


def move_error(m_fit, m_true, pivot):
    """(translation error at the pivot mm, rotation error deg) of two rigid 4x4 maps."""
    angle = np.degrees(Rotation.from_matrix(m_fit[:3, :3].T @ m_true[:3, :3]).magnitude())
    at = lambda m: m[:3, :3] @ pivot + m[:3, 3]  # noqa: E731
    return float(np.linalg.norm(at(m_fit) - at(m_true))), float(angle)


def test_the_fit_recovers_the_move_of_a_forward_run(model, tight_basis):
    moves = [(MANDIBLE, (0.8, -5.0, 1.5), 7.0, (1, 0.2, 0.1)), (MAXILLA, (0.0, -3.0, -1.0), -4.0, (0, 0, 1))]
    text = plan_text(moves)
    with petsc_options(ksp_rtol=TIGHT_RTOL):
        dofs = full_dofs(model, text)
    fit = fit_plan(tight_basis, targets_from(tight_basis, dofs))
    true = basislib.plan_transforms(parse_plan(text))
    for name in ("mandible", "maxilla"):
        dt, da = move_error(fit.segments[name][2], true[name], tight_basis.centers[tight_basis.index(name)])
        assert dt < 0.05 and da < 0.1, (name, dt, da)
    assert np.abs(fit.residuals).max() < 0.01


def test_the_allowed_segments_and_bounds_hold(model, tight_basis):
    # the basis's own forward answer (a full job moving the mandible alone frees less skin)
    dofs = tight_basis.a_init + tight_basis.dof_displacement({"mandible": basislib.rigid_matrix(
        translation_mm=(0, -6, 0))})
    targets = targets_from(tight_basis, dofs, count=20)
    only = fit_plan(tight_basis, targets, segments=["mandible"])
    assert list(only.segments) == ["mandible"]
    dt, da = move_error(only.segments["mandible"][2], basislib.rigid_matrix(translation_mm=(0, -6, 0)),
                        tight_basis.centers[0])
    assert dt < 0.05 and da < 0.1
    bounded = fit_plan(tight_basis, targets, segments=["mandible"], max_translation_mm=2.0)
    assert np.abs(bounded.segments["mandible"][1]).max() <= 2.0 + 1e-9
    assert np.abs(bounded.residuals).max() > 1.0   # 6 mm cannot be met with 2 mm
    with pytest.raises(InputError, match="not in the basis"):
        fit_plan(tight_basis, targets, segments=["nose"])


def test_targets_are_read_by_abbreviation_csv_name_and_vertex(tight_basis):
    points = landmark_points(tight_basis.skin0, tight_basis.tris, tight_basis.attrs)
    t = parse_targets(["Ls=0,-2,0", "labrale_superius=0,-2,0@2", "vertex:5=1,0,0"], points, len(tight_basis.skin0))
    np.testing.assert_array_equal(t[0].vertices, t[1].vertices)
    assert t[1].weight == 2.0 and t[2].vertices.tolist() == [5]
    for bad, needle in (("Ls=0,-2", "three"), ("Xx=0,0,1", "no landmark 'Xx'"), ("vertex:99999=0,0,1", "outside"),
                        ("Ls=0,0,1@-1", "weight"), ("Ls", "expected NAME")):
        with pytest.raises(InputError, match=needle):
            parse_targets([bad], points, len(tight_basis.skin0))


def test_plan_fit_writes_a_plan_that_gives_the_target(model_path, tmp_path):
    model_path = COMM.bcast(model_path, root=0)
    plan, basis, fitted, result = shared_files(tmp_path, ("b.toml", "b.h5", "fit.toml", "r.h5"),
                                               {"b.toml": BASIS_TWO})
    assert cli.main(["basis", model_path, "--plan", plan, "--out", basis, "-q"]) == 0
    if COMM.rank == 0:
        assert cli.main(["plan", "fit", basis, "--frame", "model", "--target", "Ls=0,-2,0.5", "--segments", "maxilla",
                         "--out", fitted, "-q"]) == 0
    COMM.barrier()
    text = open(fitted).read()
    assert "residual" in text and parse_plan(text).segments[1].moves() and not parse_plan(text).segments[0].moves()
    assert cli.main(["simulate", model_path, "--plan", fitted, "--basis", basis, "--out", result, "-q"]) == 0
    rows, _ = lm.result_landmarks(result)
    ls = next(r for r in rows if r["landmark"] == "labrale_superius")
    got = np.array([ls["d_x"], ls["d_y"], ls["d_z"]])
    np.testing.assert_allclose(got, [0.0, -2.0, 0.5], atol=2e-3)
