"""The prediction band (solvers/surface/band.py): the default member is the ordinary
prediction exactly; the band widens with a parameter's range and collapses to zero when
every range is a point; 1 and 2 ranks give the same band; `simulate --band N` adds the
documented /band datasets to an ordinary result."""
import os

import h5py
import numpy as np
import pytest
from petsc4py import PETSc
from petsc_testing import shared_files
from test_basis import MANDIBLE, plan_text

from facepetsc import cli
from facepetsc.errors import InputError
from facepetsc.results import ResultFile
from facepetsc.schema import read_model
from facepetsc.solvers.plan import parse_plan
from facepetsc.solvers.surface import band
from facepetsc.solvers.surface.scene import Scene

COMM = PETSc.COMM_WORLD.tompi4py()
PLAN = plan_text([(MANDIBLE, (0.0, -8.0, 0.0), 0.0, (1, 0, 0))])
POINTS = {"force_scale": band.Range("factor", 1.0, 1.0), "alpha": band.Range("factor", 1.0, 1.0),
          "beta": band.Range("factor", 1.0, 1.0), "transverse_ratio": band.Range("value", 0.1, 0.1),
          "ray_share": band.Range("value", 0.75, 0.75), "sliding_teeth": band.Range("choice", None),
          **{f"modulus_{c}": band.Range("factor", 1.0, 1.0) for c in band.TISSUE_CLASSES}}
FAT = ("modulus_dark_fat", "modulus_bright_fat")


@pytest.fixture(scope="module")
def model(model_path):
    return read_model(model_path)


def ordinary(model, plan, comm):
    scene = Scene(model, plan, comm)
    try:
        last = [s for s in scene.steps()][-1]
        return last.dofs[0:3 * len(scene.uv):3] - scene.skin0
    finally:
        scene.close()


def test_the_default_member_is_the_ordinary_prediction_exactly(model):
    plan = parse_plan(PLAN)
    want = ordinary(model, plan, PETSc.COMM_SELF)
    e = band.Ensemble(model, plan, PETSc.COMM_SELF)
    try:
        first = e.displacement(band.DEFAULT_MEMBER)
        other = e.displacement(band.draw_members(1, seed=3)[0])
        again = e.displacement(band.DEFAULT_MEMBER)       # after another member: nothing of it is kept
    finally:
        e.close()
    np.testing.assert_array_equal(first, want)
    np.testing.assert_array_equal(again, want)
    assert np.abs(other - want).max() > 0.05               # a member with other parameters differs


def test_the_band_widens_with_a_range_and_collapses_to_a_point(model):
    plan = parse_plan(PLAN)
    narrow = band.run_band(model, plan, 6, seed=1, ranges={**POINTS, "force_scale": band.Range("factor", 0.8, 1.25)},
                           comm=PETSc.COMM_SELF)[0]
    wide = band.run_band(model, plan, 6, seed=1, ranges={**POINTS, "force_scale": band.Range("factor", 0.5, 2.0)},
                         comm=PETSc.COMM_SELF)[0]
    point = band.run_band(model, plan, 4, seed=1, ranges=POINTS, comm=PETSc.COMM_SELF)[0]
    moving = np.linalg.norm(wide["default"], axis=1) > 0.5
    assert np.median(wide["radius_90"][moving]) > 1.5 * np.median(narrow["radius_90"][moving]) > 0.0
    assert np.all(wide["radius_90"] >= narrow["radius_90"] - 1e-9)
    assert point["radius_90"].max() == 0.0 and point["std"].max() == 0.0
    np.testing.assert_array_equal(point["p05"], point["default"])
    np.testing.assert_array_equal(point["p95"], point["default"])
    # the default member is the same in all three
    np.testing.assert_array_equal(wide["default"], point["default"])


def test_the_kept_class_lengths_give_a_fresh_ray_cast_with_other_moduli(model):
    """A member's per-class moduli through the rays' kept per-class lengths = the rays cast
    again on a model whose /tissue/stiffness has those moduli (on every rank's gathered rays)."""
    factors = {"dark_fat": 0.5, "bright_fat": 1.7, "muscle": 2.0, "skin": 0.6}
    scene = Scene(model, parse_plan(PLAN), PETSc.COMM_WORLD)
    try:
        springs = scene.springs
        names = [n.decode() for n in model["tissue/names"]]
        scaled = dict(model)
        scaled["tissue/stiffness"] = np.array([c * factors.get(n, 1.0)
                                               for n, c in zip(names, model["tissue/stiffness"])])
        fresh = springs.tissue_rays(scaled, COMM)
        kept = springs.ray_class_stiffness(factors)
        np.testing.assert_array_equal(fresh["vertex"], springs.rays["vertex"])
        np.testing.assert_array_equal(fresh["class_length"], springs.rays["class_length"])
        np.testing.assert_allclose(kept, fresh["stiffness"], rtol=1e-12, atol=0)
        assert np.abs(kept / springs.rays["stiffness"] - 1).max() > 0.2     # the moduli moved the stiffness
        np.testing.assert_array_equal(springs.ray_class_stiffness({}), springs.rays["stiffness"])
        np.testing.assert_allclose(springs.rays["class_length"].sum(axis=1), springs.rays["length"], rtol=1e-12)
        one = springs.ray_class_stiffness({"muscle": 2.0})      # one class: only the rays through it change
        through = springs.rays["class_length"][:, names.index("muscle")] > 0
        assert np.all(one[through] > springs.rays["stiffness"][through])
        np.testing.assert_array_equal(one[~through], springs.rays["stiffness"][~through])
    finally:
        scene.close()


def test_a_wider_fat_modulus_range_widens_the_band_where_the_fat_is(model):
    """The fat's modulus range widened: the band widens; on a model whose fat is relabelled
    muscle on one side, it widens where the rays cross fat and not where they cross none,
    whereas the muscle's range widens it on both sides."""
    plan = parse_plan(PLAN)

    def fat_band(model, low, high, keys=FAT):
        return band.run_band(model, plan, 6, seed=4, comm=PETSc.COMM_SELF,
                             ranges={**POINTS, **{k: band.Range("factor", low, high) for k in keys}})[0]

    narrow, wide = fat_band(model, 0.8, 1.25), fat_band(model, 0.5, 2.0)
    moving = np.linalg.norm(wide["default"], axis=1) > 0.5
    assert np.median(wide["radius_90"][moving]) > 1.5 * np.median(narrow["radius_90"][moving]) > 0.0

    names = [n.decode() for n in model["tissue/names"]]
    fat_labels = [names.index("dark_fat"), names.index("bright_fat")]
    one_side = dict(model)
    labels = np.array(model["tissue/labels"])
    half = labels[:, :, :labels.shape[2] // 2]                   # (z, y, x): the fat of x < middle becomes muscle
    half[np.isin(half, fat_labels)] = names.index("muscle")
    one_side["tissue/labels"] = labels
    scene = Scene(one_side, plan, PETSc.COMM_SELF)
    try:
        r, nv = scene.springs.rays, len(scene.uv)
        fat = np.bincount(r["vertex"], weights=r["class_length"][:, fat_labels].sum(axis=1), minlength=nv)
        rays = np.bincount(r["vertex"], minlength=nv)
    finally:
        scene.close()
    fat_band_one_side = fat_band(one_side, 0.5, 2.0)
    muscle_band = fat_band(one_side, 0.5, 2.0, keys=("modulus_muscle",))
    moving = np.linalg.norm(fat_band_one_side["default"], axis=1) > 0.5
    fatty, lean = moving & (rays > 0) & (fat > 0), moving & (rays > 0) & (fat == 0)
    assert fatty.sum() > 10 and lean.sum() > 10
    r_fat, r_muscle = fat_band_one_side["radius_90"], muscle_band["radius_90"]
    assert np.median(r_fat[fatty]) > 20 * np.median(r_fat[lean]) and np.median(r_fat[fatty]) > 0.02
    assert np.median(r_muscle[lean]) > 0.3 * np.median(r_muscle[fatty]) > 0.0


def test_one_and_two_ranks_give_the_same_band(model):
    plan = parse_plan(PLAN)
    world = band.run_band(model, plan, 4, seed=2, comm=PETSc.COMM_WORLD)[0]
    alone = band.run_band(model, plan, 4, seed=2, comm=PETSc.COMM_SELF)[0]
    for key in ("radius_90", "p05", "p95", "std", "default"):
        np.testing.assert_array_equal(world[key], alone[key])
    assert world["radius_90"].max() > 0.05


def test_the_members_are_drawn_from_their_ranges():
    members = band.draw_members(200, seed=0)
    kc = np.array([m["force_scale"] for m in members])
    tr = np.array([m["transverse_ratio"] for m in members])
    assert 0.5 <= kc.min() < 0.6 and 1.8 < kc.max() <= 2.0 and abs(np.median(np.log(kc))) < 0.15
    assert 0.05 <= tr.min() and tr.max() <= 0.2
    assert 60 < sum(m["sliding_teeth"] for m in members) < 140
    for c in band.TISSUE_CLASSES:                      # each class's modulus on its own, log-uniform x0.5..2
        f = np.array([m[f"modulus_{c}"] for m in members])
        assert 0.5 <= f.min() < 0.6 and 1.8 < f.max() <= 2.0 and abs(np.median(np.log(f))) < 0.15
        assert abs(np.corrcoef(np.log(f), np.log(kc))[0, 1]) < 0.25     # drawn apart from k_c
    assert band.draw_members(5, seed=0) == members[:5]
    with pytest.raises(InputError, match="unknown parameter"):
        band.draw_members(2, ranges={"poisson": band.Range("value", 0.4, 0.49)})


def test_simulate_band_adds_the_band_to_an_ordinary_result(model_path, tmp_path):
    model_path = COMM.bcast(model_path, root=0)
    plan, plain, banded = shared_files(tmp_path, ("p.toml", "plain.h5", "band.h5"), {"p.toml": PLAN})
    assert cli.main(["simulate", model_path, "--plan", plan, "--out", plain, "-q"]) == 0
    assert cli.main(["simulate", model_path, "--plan", plan, "--band", "3", "--out", banded, "-q"]) == 0
    with ResultFile(plain) as a, ResultFile(banded) as b:
        # the ordinary job, as without --band (two 2-rank runs agree to rounding, not bit for bit)
        np.testing.assert_allclose(a.step()["displacement"], b.step()["displacement"], atol=1e-9)
        nv = b.nv
    with h5py.File(banded, "r") as h5:
        assert h5["band"].attrs["members"] == 3
        assert h5["band/radius_90"].shape == (nv,) and h5["band/p05"].shape == (nv, 3)
        for name in ("radius_90", "radius_90_total", "p05", "p95", "std", "default", "members"):
            assert h5[f"band/{name}"].attrs["units"] == "mm"
        r90, total = h5["band/radius_90"][()], h5["band/radius_90_total"][()]
        np.testing.assert_allclose(total, np.hypot(r90, h5["band"].attrs["model_discrepancy_mm"]))
        assert np.all(h5["band/p05"][()] <= h5["band/p95"][()])


def test_the_report_shows_the_band_map_and_the_landmark_intervals(model_path, tmp_path):
    import re
    model_path = COMM.bcast(model_path, root=0)
    plan, banded, page = shared_files(tmp_path, ("p.toml", "band.h5", "r.html"), {"p.toml": PLAN})
    assert cli.main(["simulate", model_path, "--plan", plan, "--band", "4", "--out", banded, "-q"]) == 0
    if COMM.rank == 0:
        assert cli.main(["report", banded, "--out", page, "-q"]) == 0
        text = open(page, encoding="utf-8").read()
        assert "prediction band: radius_90" in text and 'id="landmark_band"' in text
        intervals = re.findall(r"(-?\d+\.\d)–(-?\d+\.\d) mm", text)
        assert intervals and all(float(lo) <= float(hi) for lo, hi in intervals)
    COMM.barrier()


def test_a_result_without_a_band_has_no_band_map(model_path, tmp_path):
    from facepetsc.outputs.render import render_band
    model_path = COMM.bcast(model_path, root=0)
    plan, plain = shared_files(tmp_path, ("p.toml", "plain.h5"), {"p.toml": PLAN})
    assert cli.main(["simulate", model_path, "--plan", plan, "--out", plain, "-q"]) == 0
    with pytest.raises(InputError, match="no /band"):
        render_band(plain, os.path.join(str(tmp_path), "b.png"))
