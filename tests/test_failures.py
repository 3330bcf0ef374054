"""Honest failures (issue 12): a table of bad inputs across every command, each
refused with exit code 2 and one line naming the problem, no traceback, no
output or `.partial` left, the inputs unchanged; and the job-level faults:
two runs on one --out, --out = input, an exception or SIGINT on one rank of
a 2-rank job, a resumable `.partial` after it, the element round trip.

Run in-process through facepetsc.cli.main (under mpirun every rank runs the
same case; collective commands speak on rank 0 only). The tests that start
their own mpirun run from the 1-rank pass and bound their time."""
import hashlib
import os
import re
import shutil
import subprocess
import sys
import textwrap
import time

import h5py
import numpy as np
import pytest
from petsc4py import PETSc
from petsc_testing import petsc_options

from facepetsc import cli, fem
from facepetsc.results import OutputLock, ResultFile, partial_path
from facepetsc.solvers.surface.simulate import run_simulation

RANK = PETSc.COMM_WORLD.rank
SIZE = PETSc.COMM_WORLD.size
TIGHT_RTOL = 1e-12
PLAN = """
[[segment]]
name = "mandible"
box_min_mm = [0.0, 0.0, 66.0]
box_max_mm = [96.0, 47.5, 96.0]
translation_mm = [0.0, -8.0, 0.0]
[boundary]
mode = "auto"
margin_mm = 15.0
[material]
alpha = {alpha}
beta = {beta}
[loading]
steps = {steps}
element = "{element}"
"""


def plan_text(alpha=0.01, beta=0.02, steps=2, element="paper"):
    return PLAN.format(alpha=alpha, beta=beta, steps=steps, element=element)


def run_main(argv):
    """cli.main's exit code (argparse's SystemExit included)."""
    try:
        return cli.main(argv)
    except SystemExit as exc:
        return exc.code


class World:
    """The good inputs (a small phantom CT, its model, a plan, a result) and
    helpers that make bad ones in a case's own folder."""

    def __init__(self, root):
        self.root = root
        self.ct = str(root / "ct.npz")
        self.model = str(root / "model.h5")
        self.plan = str(root / "plan.toml")
        self.result = str(root / "result.h5")
        assert run_main(["phantom", "--out", self.ct, "--shape", "40,80,80", "--spacing", "2.4,1.2,1.2", "-q"]) == 0
        assert run_main(["preprocess", self.ct, "--out", self.model, "--triangles", "600", "-q"]) == 0
        with open(self.plan, "w") as f:
            f.write(plan_text())
        # every rank its own result (under mpirun `simulate` writes on rank 0 only); the
        # spring CG to rounding, so a resumed job can be compared with it to 1e-9
        with petsc_options(ksp_rtol=TIGHT_RTOL):
            run_simulation(self.model, self.plan, self.result, comm=PETSc.COMM_SELF)
        self.dir = None

    def case(self, name):
        self.dir = self.root / name
        self.dir.mkdir()
        return self

    def path(self, name):
        return str(self.dir / name)

    def write(self, name, data):
        p = self.path(name)
        with open(p, "wb" if isinstance(data, bytes) else "w") as f:
            f.write(data)
        return p

    def plan_file(self, text):
        return self.write("plan.toml", text)

    def npz(self, **arrays):
        p = self.path("ct.npz")
        np.savez(p, **arrays)
        return p

    def ct_like(self, **changes):
        """The good CT's arrays with `changes` (e.g. spacing_mm=...), as a case's ct.npz."""
        with np.load(self.ct) as z:
            arrays = {k: z[k] for k in z.files}
        arrays.update(changes)
        return self.npz(**arrays)

    def model_with(self, edit):
        """A copy of the model with edit(h5) applied."""
        p = self.path("model.h5")
        shutil.copy(self.model, p)
        with h5py.File(p, "a") as h5:
            edit(h5)
        return p

    def result_with(self, edit, name="result.h5"):
        p = self.path(name)
        shutil.copy(self.result, p)
        with h5py.File(p, "a") as h5:
            edit(h5)
        return p

    def partial_with(self, edit):
        """An unfinished run (steps_done 1 of 2) with edit(h5) applied; returns its --out."""
        out = self.path("r.h5")
        shutil.copy(self.result, partial_path(out))
        with h5py.File(partial_path(out), "a") as h5:
            h5.attrs["steps_done"] = 1
            edit(h5)
        return out


def replace(name, value):
    def edit(h5):
        data = np.asarray(value(h5[name][()]) if callable(value) else value)
        del h5[name]
        h5[name] = data
    return edit


def set_at(name, index, value):
    def edit(h5):
        a = h5[name][()]
        a[index] = value
        h5[name][...] = a
    return edit


def set_attr(group, key, value):
    def edit(h5):
        h5[group].attrs[key] = value
    return edit


def sim(w, model=None, plan=None, out=None, *extra):
    return ["simulate", model or w.model, "--plan", plan or w.plan, "--out", out or w.path("r.h5"), "-q", *extra]


def pre(w, *extra, ct=None, out=None):
    return ["preprocess", ct or w.ct, "--out", out or w.path("m.h5"), "-q", *extra]


# name -> make(world) -> (argv, pattern the error line must match)
CASES = {
    # ---- CT files (preprocess)
    "ct-missing": lambda w: (pre(w, ct=w.path("none.npz")), r"none\.npz"),
    "ct-not-npz": lambda w: (pre(w, ct=w.write("ct.npz", b"not a zip")), r"ct\.npz"),
    "ct-no-volume": lambda w: (pre(w, ct=w.npz(spacing_mm=np.ones(3), intensity_offset=0)), r"volume"),
    "ct-2d-volume": lambda w: (pre(w, ct=w.ct_like(volume=np.zeros((8, 8)))), r"volume|3"),
    "ct-empty-volume": lambda w: (pre(w, ct=w.ct_like(volume=np.zeros((0, 8, 8)))), r"volume|empty"),
    "ct-nan-volume": lambda w: (pre(w, ct=w.ct_like(volume=np.full((8, 8, 8), np.nan))), r"NaN"),
    "ct-no-intensity-offset": lambda w: (pre(w, ct=w.npz(volume=np.zeros((8, 8, 8)), spacing_mm=np.ones(3))),
                                         r"--intensity-offset"),
    "ct-spacing-negative": lambda w: (pre(w, ct=w.ct_like(spacing_mm=-np.ones(3))), r"spacing"),
    "ct-spacing-tiny": lambda w: (pre(w, ct=w.ct_like(spacing_mm=np.full(3, 1e-6))),
                                  r"voxel spacing \[1e-06, 1e-06, 1e-06\] mm \(z, y, x\) is outside the plausible "
                                  r"range 0.01-20 mm of a CT; is it in mm\?"),
    "ct-spacing-huge": lambda w: (pre(w, ct=w.ct_like(spacing_mm=np.array([1e6, 1.2, 1.2]))),
                                  r"voxel spacing \[1000000.0, 1.2, 1.2\] mm .* outside the plausible range"),
    "ct-spacing-nan": lambda w: (pre(w, ct=w.ct_like(spacing_mm=np.array([1, np.nan, 1]))), r"spacing"),
    "ct-spacing-strings": lambda w: (pre(w, ct=w.ct_like(spacing_mm=np.array(["2mm", "1", "1"]))), r"spacing_mm"),
    "ct-h5-no-volume": lambda w: (pre(w, ct=w.model), r"volume|CT"),
    "ct-out-is-input": lambda w: (pre(w, out=w.ct), r"input of this command"),
    "ct-out-is-folder": lambda w: (pre(w, out=str(w.dir)), r"existing folder"),
    "ct-out-readonly": lambda w: (pre(w, out="/proc/facepetsc/m.h5"), r"cannot write"),
    # ---- preprocess options
    "pre-opening-huge": lambda w: (pre(w, "--body-opening-mm", "1e6"),
                                   r"kernel; is the spacing in mm\?\) would need ~[\d.e+]+ GiB"),
    "pre-dtheta-tiny": lambda w: (pre(w, "--dtheta-deg", "1e-7"), r"3600000000 rays .* would need ~[\d.e+]+ GiB"),
    "pre-dtheta-negative": lambda w: (pre(w, "--dtheta-deg", "-1"), r"dtheta"),
    "pre-spring-length-negative": lambda w: (pre(w, "--max-spring-length-mm", "-1"),
                                             r"--max-spring-length-mm: must be > 0, got -1"),
    "pre-spike-nan": lambda w: (pre(w, "--spike-mm", "nan"), r"--spike-mm: must be a finite number"),
    "pre-thresholds-count": lambda w: (pre(w, "--thresholds", "-400,-150,40"), r"thresholds"),
    "pre-thresholds-text": lambda w: (pre(w, "--thresholds", "a,b,c,d,e"), r"thresholds"),
    "pre-thresholds-order": lambda w: (pre(w, "--thresholds", "-400,-60,-150,40,90"), r"thresholds|increasing"),
    "pre-z-range-reversed": lambda w: (pre(w, "--z-range", "50,-10"), r"z-range"),
    "pre-z-range-outside": lambda w: (pre(w, "--z-range", "-500,-400"), r"z-range|z range|slices"),
    "pre-triangles-and-deviation": lambda w: (pre(w, "--triangles", "500", "--max-deviation-mm", "0.5"),
                                              r"either"),
    "pre-triangles-negative": lambda w: (pre(w, "--triangles", "-5"), r"--triangles: a triangle budget"),
    "pre-unknown-option": lambda w: (pre(w, "--no-such-option", "1"), r"unrecognised arguments: --no-such-option"),
    "pre-face-direction": lambda w: (pre(w, "--face-direction", "up"), r"face-direction"),
    "pre-canny-text": lambda w: (pre(w, "--canny", "low,high"), r"canny"),
    # ---- phantom
    "phantom-shape-zero": lambda w: (["phantom", "--out", w.path("p.npz"), "--shape", "0,10,10", "-q"], r"shape"),
    "phantom-shape-text": lambda w: (["phantom", "--out", w.path("p.npz"), "--shape", "a,b,c", "-q"], r"shape"),
    "phantom-shape-huge": lambda w: (["phantom", "--out", w.path("p.npz"), "--shape", "100000,100000,100000", "-q"],
                                     r"shape|memory|GiB"),
    "phantom-spacing-negative": lambda w: (["phantom", "--out", w.path("p.npz"), "--spacing", "-1,1,1", "-q"],
                                           r"spacing"),
    "phantom-out-readonly": lambda w: (["phantom", "--out", "/proc/facepetsc/p.npz", "-q"], r"cannot write"),
    # ---- models (simulate)
    "model-missing": lambda w: (sim(w, model=w.path("none.h5")), r"none\.h5: no such file"),
    "model-not-hdf5": lambda w: (sim(w, model=w.write("m.h5", b"not hdf5")), r"not a readable HDF5 file"),
    "model-is-a-result": lambda w: (sim(w, model=w.result), r"not a facepetsc-model file"),
    "model-nan-skin": lambda w: (sim(w, model=w.model_with(set_at("skin/vertices", (3, 1), np.nan))),
                                 r"/skin/vertices holds NaN/Inf \(first at row 3"),
    "model-nan-skull": lambda w: (sim(w, model=w.model_with(set_at("skull/vertices", (5, 0), np.inf))),
                                  r"/skull/vertices holds NaN/Inf"),
    "model-nan-normals": lambda w: (sim(w, model=w.model_with(set_at("skin/normals", (4, 2), np.nan))),
                                    r"/skin/normals holds NaN/Inf"),
    "model-nan-uv": lambda w: (sim(w, model=w.model_with(set_at("mesh/uv", (0, 0), np.nan))), r"/mesh/uv holds NaN"),
    "model-nan-stiffness": lambda w: (sim(w, model=w.model_with(set_at("springs/stiffness", 7, np.nan))),
                                      r"/springs/stiffness holds NaN"),
    "model-negative-stiffness": lambda w: (sim(w, model=w.model_with(set_at("springs/stiffness", 7, -1.0))),
                                           r"/springs/stiffness row 7 is negative"),
    "model-skull-index-minus-one": lambda w: (sim(w, model=w.model_with(set_at("springs/skull_vertex", 0, -1))),
                                              r"/springs/skull_vertex row 0 is -1, outside"),
    "model-skin-index-too-big": lambda w: (sim(w, model=w.model_with(set_at("springs/skin_vertex", 2, 10 ** 6))),
                                           r"/springs/skin_vertex row 2 is 1000000, outside"),
    "model-index-float": lambda w: (sim(w, model=w.model_with(replace("springs/skin_vertex",
                                                                      lambda a: a.astype(float)))),
                                    r"not integer indices"),
    "model-springs-lengths": lambda w: (sim(w, model=w.model_with(replace("springs/stiffness", lambda a: a[:-1]))),
                                        r"spring arrays differ in length"),
    "model-triangles-out-of-range": lambda w: (sim(w, model=w.model_with(set_at("mesh/triangles", (0, 0), 10 ** 6))),
                                               r"mesh/triangles"),
    "model-missing-springs": lambda w: (sim(w, model=w.model_with(lambda h5: h5.__delitem__("springs/stiffness"))),
                                        r"missing datasets \['springs/stiffness'\]"),
    "model-radius-zero": lambda w: (sim(w, model=w.model_with(set_attr("range", "reference_radius", 0.0))),
                                    r"reference_radius = 0.0 must be > 0"),
    "model-radius-nan": lambda w: (sim(w, model=w.model_with(set_attr("range", "reference_radius", np.nan))),
                                   r"reference_radius holds NaN"),
    "model-axis-nan": lambda w: (sim(w, model=w.model_with(set_attr("range", "axis_xy", [np.nan, 1.0]))),
                                 r"axis_xy holds NaN"),
    # ---- plans
    "plan-missing": lambda w: (sim(w, plan=w.path("none.toml")), r"plan: cannot read"),
    "plan-not-toml": lambda w: (sim(w, plan=w.plan_file("[[[ nonsense")), r"plan: not valid TOML"),
    "plan-unknown-key": lambda w: (sim(w, plan=w.plan_file(plan_text() + "\n[extra]\nx = 1\n")), r"unknown key"),
    "plan-nested-deep": lambda w: (sim(w, plan=w.plan_file("a = " + "[" * 100000 + "]" * 100000)),
                                   r"nested too deeply"),
    "plan-steps-zero": lambda w: (sim(w, plan=w.plan_file(plan_text(steps=0))), r"loading.steps must be in 1\.\.1000"),
    "plan-steps-huge": lambda w: (sim(w, plan=w.plan_file(plan_text(steps=10000))), r"got 10000"),
    "plan-element": lambda w: (sim(w, plan=w.plan_file(plan_text(element="argyris"))), r"loading.element"),
    "plan-alpha-negative": lambda w: (sim(w, plan=w.plan_file(plan_text(alpha=-1))), r"material.alpha"),
    "plan-alpha-beta-zero": lambda w: (sim(w, plan=w.plan_file(plan_text(alpha=0, beta=0))),
                                       r"alpha = beta = 0 on every free triangle"),
    "plan-translation-nan": lambda w: (sim(w, plan=w.plan_file(plan_text().replace("[0.0, -8.0, 0.0]",
                                                                                   "[0.0, nan, 0.0]"))),
                                       r"translation_mm contains NaN"),
    "plan-moves-nothing": lambda w: (sim(w, plan=w.plan_file(plan_text().replace("[0.0, -8.0, 0.0]",
                                                                                 "[0.0, 0.0, 0.0]"))),
                                     r"segment\(s\) 'mandible' move nothing .*: there is nothing to predict"),
    "plan-no-segment": lambda w: (sim(w, plan=w.plan_file("[loading]\nsteps = 1\n")),
                                  r"no \[\[segment\]\]: nothing moves"),
    "plan-map-missing": lambda w: (sim(w, plan=w.plan_file(plan_text().replace(
        'mode = "auto"', 'mode = "map"\nmap = "nothere.png"'))), r"nothere\.png"),
    # ---- maps
    "map-not-png": lambda w: (sim(w, plan=w.plan_file(plan_text().replace(
        'mode = "auto"', f'mode = "map"\nmap = "{w.write("bc.png", b"not an image")}"'))), r"bc\.png"),
    "map-too-small": lambda w: (sim(w, plan=w.plan_file(plan_text().replace(
        'mode = "auto"', f'mode = "map"\nmap = "{tiny_png(w)}"'))), r"tiny\.png"),
    # ---- PETSc options
    "ksp-type-nonsense": lambda w: (sim(w, None, None, None, "-ksp_type", "nonsense"), r"-ksp_type nonsense"),
    "pc-type-nonsense": lambda w: (sim(w, None, None, None, "-pc_type", "nonsense"), r"-pc_type nonsense"),
    "solver-package-nonsense": lambda w: (sim(w, None, None, None, "-pc_factor_mat_solver_type", "nonsense"),
                                          r"-pc_factor_mat_solver_type nonsense"),
    "scalar-ksp-type-nonsense": lambda w: (sim(w, None, None, None, "-scalar_ksp_type", "nonsense"),
                                           r"-scalar_ksp_type nonsense: not a PETSc KSP type"),
    "ksp-factor-of-the-tissue-cg": lambda w: (sim(w, None, None, None, "-pc_type", "cholesky"),
                                              r"-pc_type cholesky reaches the tissue model's Krylov solve, whose "
                                              r"operator is matrix-free: its preconditioner is the scalar solve, "
                                              r"-scalar_pc_type cholesky"),
    "max-steps-negative": lambda w: (sim(w, None, None, None, "--max-steps", "-1"), r"--max-steps: must be >= 1"),
    "max-steps-text": lambda w: (sim(w, None, None, None, "--max-steps", "two"), r"--max-steps"),
    # ---- resume
    "resume-nothing": lambda w: (sim(w, None, None, None, "--resume"), r"no unfinished run"),
    "resume-truncated": lambda w: (sim(w, None, None, truncated_partial(w), "--resume"), r"damaged"),
    "resume-steps-negative": lambda w: (sim(w, None, None, w.partial_with(
        lambda h5: h5.attrs.__setitem__("steps_done", -5)), "--resume"), r"steps_done = -5 is outside"),
    "resume-steps-huge": lambda w: (sim(w, None, None, w.partial_with(
        lambda h5: h5.attrs.__setitem__("steps_done", 999999)), "--resume"), r"steps_done = 999999 is outside"),
    "resume-other-plan": lambda w: (sim(w, None, w.plan_file(plan_text(alpha=0.02)), w.partial_with(lambda h5: None),
                                        "--resume"), r"another model or plan"),
    # ---- outputs of simulate
    "out-is-model": lambda w: (sim(w, out=copy_of(w, w.model, "m.h5"), model=w.path("m.h5")), r"input of this command"),
    "out-is-plan": lambda w: (sim(w, plan=copy_of(w, w.plan, "p.toml"), out=w.path("p.toml")),
                              r"input of this command"),
    "out-is-folder": lambda w: (sim(w, out=str(w.dir)), r"existing folder"),
    "out-readonly": lambda w: (sim(w, out="/proc/facepetsc/r.h5"), r"cannot write"),
    "out-exists": lambda w: (sim(w, out=copy_of(w, w.result, "r.h5")), r"exists; --overwrite replaces it"),
    "out-partial-exists": lambda w: (sim(w, out=w.partial_with(lambda h5: None)), r"unfinished run"),
    "out-locked": lambda w: (sim(w, out=locked(w)), r"being written by another run"),
    # ---- render, export, inspect, landmarks
    "render-missing": lambda w: (["render", w.path("none.h5"), "--out", w.path("p.png")], r"no such file"),
    "render-bad-suffix": lambda w: (["render", w.result, "--out", w.path("p.xyz")], r"unsupported file type '\.xyz'"),
    "render-out-is-input": lambda w: (["render", copy_of(w, w.result, "r.png"), "--out", w.path("r.png")],
                                      r"input of this command"),
    "render-step-out-of-range": lambda w: (["render", w.result, "--out", w.path("p.png"), "--step", "99"],
                                           r"step 99 out of range"),
    "render-size-text": lambda w: (["render", w.result, "--out", w.path("p.png"), "--size", "big"], r"size"),
    "render-model-file": lambda w: (["render", w.model, "--out", w.path("p.png")], r"not a facepetsc-result file"),
    "render-nan-displacement": lambda w: (["render", w.result_with(set_at("steps/0002/displacement", (0, 0), np.nan)),
                                           "--out", w.path("p.png")], r"NaN"),
    "render-bad-element": lambda w: (["render", w.result_with(lambda h5: h5.attrs.__setitem__("element", "argyris")),
                                      "--out", w.path("p.png")], r"element 'argyris'"),
    "export-bad-format": lambda w: (["export", w.result, "--format", "dxf", "--out", w.path("x/")], r"--format"),
    "export-step": lambda w: (["export", w.result, "--format", "ply", "--step", "-3", "--out", w.path("")],
                              r"step -3"),
    "export-not-hdf5": lambda w: (["export", w.write("r.h5", b"junk"), "--format", "ply", "--out", w.path("")],
                                  r"not a readable HDF5"),
    "inspect-missing": lambda w: (["inspect", w.path("none.h5")], r"no such file"),
    "inspect-not-hdf5": lambda w: (["inspect", w.write("f.h5", b"junk")], r"not a readable HDF5"),
    # ---- the output policy, every command (issue 19): the folder must exist (never made) ...
    "preprocess-out-folder-missing": lambda w: (pre(w, out=w.path("none/m.h5")), NO_FOLDER),
    "phantom-out-folder-missing": lambda w: (["phantom", "--out", w.path("none/p.npz"), "-q"], NO_FOLDER),
    "phantom-dicom-folder-missing": lambda w: (["phantom", "--out", w.path("none/series"), "-q"], NO_FOLDER),
    "simulate-out-folder-missing": lambda w: (sim(w, out=w.path("none/sub/r.h5")), NO_FOLDER),
    "volume-out-folder-missing": lambda w: (vol(w, out=w.path("none/r.h5")), NO_FOLDER),
    "render-out-folder-missing": lambda w: (["render", w.result, "--out", w.path("none/p.png")], NO_FOLDER),
    "export-out-folder-missing": lambda w: (["export", w.result, "--format", "ply", "--out", w.path("none") + os.sep],
                                            NO_FOLDER),
    "export-prefix-folder-missing": lambda w: (["export", w.result, "--format", "glb", "--out",
                                                w.path("none/face")], NO_FOLDER),
    "landmarks-out-folder-missing": lambda w: (["landmarks", w.result, "--csv", "--out", w.path("none/l.csv")],
                                               NO_FOLDER),
    "compare-png-folder-missing": lambda w: (["compare", w.result, w.result, "--png", w.path("none/d.png")],
                                             NO_FOLDER),
    "report-out-folder-missing": lambda w: (["report", w.result, "--out", w.path("none/r.html")], NO_FOLDER),
    "landmarks-png-is-file": lambda w: (["landmarks", "--bone", copy_of(w, w.model, "m.png"), "--png",
                                         w.path("m.png")], IS_INPUT),
    "plan new-out-folder-missing": lambda w: (["plan", "new", w.model, "--preset", "lefort1", "--advance", "3",
                                               "--out", w.path("none/p.toml")], NO_FOLDER_SPACED),
    "plan show-out-folder-missing": lambda w: (["plan", "show", w.model, w.plan, "--out", w.path("none/p.png")],
                                               NO_FOLDER_SPACED),
    "plan new-out-is-model": lambda w: (["plan", "new", copy_of(w, w.model, "m.toml"), "--preset", "lefort1",
                                         "--advance", "3", "--out", w.path("m.toml")], IS_INPUT),
    "plan show-out-is-model": lambda w: (["plan", "show", copy_of(w, w.model, "m.png"), w.plan, "--out",
                                          w.path("m.png")], IS_INPUT),
    "plan show-out-is-plan": lambda w: (["plan", "show", w.model, copy_of(w, w.plan, "p.png"), "--out",
                                         w.path("p.png")], IS_INPUT),
    "plan-new-preset-needs-landmarks": lambda w: (["plan", "new", w.model, "--preset", "genioplasty", "--advance",
                                                   "3"], r"needs the bone landmark\(s\) menton"),
    "plan-clinical-move-needs-model-landmarks": lambda w: (sim(w, plan=w.plan_file(
        '[[segment]]\npreset = "bsso"\nadvance_mm = 4\n')), r"preset 'bsso' needs the bone landmark\(s\)"),
    "bench-csv-folder-missing": lambda w: (["bench", "plate", "--levels", "1", "--csv", w.path("none/b.csv")],
                                           NO_FOLDER),
    # ... no output is an input (by any name: a copy named like the output) ...
    "preprocess-out-is-labels": lambda w: (pre(w, "--labels", copy_of(w, w.model, "l.h5"), out=w.path("l.h5")),
                                           IS_INPUT),
    "volume-out-is-model": lambda w: (vol(w, model=copy_of(w, w.model, "m.h5"), out=w.path("m.h5")), IS_INPUT),
    "volume-out-is-plan": lambda w: (vol(w, plan=copy_of(w, w.plan, "p.toml"), out=w.path("p.toml")), IS_INPUT),
    "volume-xdmf-is-plan": lambda w: (vol(w, plan=copy_of(w, w.plan, "r_volume.xdmf"), out=w.path("r.h5")),
                                      IS_INPUT),
    "export-out-is-file": lambda w: (["export", copy_of(w, w.result, "x_skin_after.ply"), "--format", "ply",
                                      "--out", w.path("x")], IS_INPUT),
    "landmarks-out-is-file": lambda w: (["landmarks", copy_of(w, w.result, "r.csv"), "--csv", "--out",
                                         w.path("r.csv")], IS_INPUT),
    "compare-png-is-a": lambda w: (["compare", copy_of(w, w.result, "a.png"), w.result, "--png", w.path("a.png")],
                                   IS_INPUT),
    "compare-png-is-b": lambda w: (["compare", w.result, copy_of(w, w.result, "b.png"), "--png", w.path("b.png")],
                                   IS_INPUT),
    "compare-png-bad-suffix": lambda w: (["compare", w.result, w.result, "--png", w.path("d.h5")],
                                         r"unsupported file type '\.h5'"),
    "report-out-is-file": lambda w: (["report", copy_of(w, w.result, "r.html"), "--out", w.path("r.html")],
                                     IS_INPUT),
    "report-out-is-reference": lambda w: (["report", w.result, "--out", copy_of(w, w.result, "ref.h5"),
                                           "--reference", w.path("ref.h5")], IS_INPUT),
    # the planning commands (docs/planning.md): the result stands in for a basis (refused before it is read)
    "basis-out-folder-missing": lambda w: (["basis", w.model, "--plan", w.plan, "--out", w.path("none/b.h5")],
                                           NO_FOLDER),
    "basis-out-is-model": lambda w: (["basis", copy_of(w, w.model, "b.h5"), "--plan", w.plan, "--out",
                                      w.path("b.h5")], IS_INPUT),
    "basis-out-is-plan": lambda w: (["basis", w.model, "--plan", copy_of(w, w.plan, "b.h5"), "--out",
                                     w.path("b.h5")], IS_INPUT),
    "plan fit-out-folder-missing": lambda w: (["plan", "fit", w.result, "--target", "Pog'=1,0,0", "--out",
                                               w.path("none/p.toml")], r"cannot write in .*/none: no such folder"),
    "plan fit-out-is-basis": lambda w: (["plan", "fit", copy_of(w, w.result, "p.toml"), "--target", "Pog'=1,0,0",
                                         "--out", w.path("p.toml")], IS_INPUT),
    "studio-out-folder-missing": lambda w: (["studio", w.result, "--out", w.path("none/s.html")], NO_FOLDER),
    "studio-out-is-basis": lambda w: (["studio", copy_of(w, w.result, "s.html"), "--out", w.path("s.html")],
                                      IS_INPUT),
    "simulate-basis-not-a-basis": lambda w: (sim(w, None, None, None, "--basis", w.result),
                                             r"not a facepetsc-basis file"),
    # ... and an output being written is locked: a second job is refused
    "render-out-locked": lambda w: (["render", w.result, "--out", locked(w, "p.png", every_rank=True)], LOCKED),
    "report-out-locked": lambda w: (["report", w.result, "--out", locked(w, "r.html", every_rank=True)], LOCKED),
    "volume-out-locked": lambda w: (vol(w, out=locked(w)), LOCKED),
    # the volume job keeps an existing result or an unfinished .partial without --overwrite
    "volume-out-exists": lambda w: (vol(w, out=copy_of(w, w.result, "r.h5")), r"exists; --overwrite replaces it"),
    "volume-partial-exists": lambda w: (vol(w, out=w.partial_with(lambda h5: None)),
                                        r"unfinished run: start again with --overwrite"),
    # the volume job checks its model as the surface job does (solvers/inputs.py): no NaN result, no traceback
    "volume-model-skin-nan": lambda w: (vol(w, model=w.model_with(set_at("skin/vertices", (0, 0), np.nan))),
                                        r"/skin/vertices holds NaN/Inf"),
    "volume-model-spring-index": lambda w: (vol(w, model=w.model_with(set_at("springs/skull_vertex", 0, 10 ** 6))),
                                            r"/springs/skull_vertex row 0 is 1000000, outside 0\.\.\d+"),
}
NO_FOLDER = r"cannot write in \S*/none\S*: no such folder"
NO_FOLDER_SPACED = r"cannot write in .*/none: no such folder"     # a case of a two-word command: a space in its path
IS_INPUT = r"is an input of this command"
LOCKED = r"being written by another run"
# the CASES that hold a rule of the output policy under an older name: command-option-is-input -> case
POLICY_ALIASES = {"preprocess-out-is-input": "ct-out-is-input", "simulate-out-is-model": "out-is-model",
                  "simulate-out-is-plan": "out-is-plan", "render-out-is-file": "render-out-is-input"}


def tiny_png(w):
    from facepetsc.texture import write_rgb
    p = w.path("tiny.png")
    write_rgb(p, np.zeros((2, 2, 3), dtype=np.uint8))
    return p


def truncated_partial(w):
    out = w.path("r.h5")
    with open(w.result, "rb") as f:
        data = f.read()
    with open(partial_path(out), "wb") as f:
        f.write(data[:len(data) // 2])
    return out


def copy_of(w, src, name):
    dst = w.path(name)
    shutil.copy(src, dst)
    return dst


LOCKS = []


def locked(w, name="r.h5", every_rank=False):
    """--out held by a live run (this process holds its lock): a collective command's
    on rank 0 (the rank that writes), another command's on every rank (each its own)."""
    out = w.path(name)
    if RANK == 0 or every_rank:
        LOCKS.append(OutputLock(out))
    return out


def vol(w, model=None, plan=None, out=None, *extra):
    """simulate --model volume (the voxel model of the world's phantom, small)."""
    return sim(w, model, plan, out, "--model", "volume", "--voxel-mm", "4", *extra)


# bench: the cases run plate (collective)
COLLECTIVE = {"simulate", "bench", "basis"}


def tree(folder):
    """{relative path: sha256} of every file under folder."""
    out = {}
    for dirpath, _, files in os.walk(folder):
        for name in files:
            p = os.path.join(dirpath, name)
            with open(p, "rb") as f:
                out[os.path.relpath(p, folder)] = hashlib.sha256(f.read()).hexdigest()
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return World(tmp_path_factory.mktemp("failures"))


def test_the_table_covers_every_command():
    assert len(CASES) >= 60, len(CASES)
    for prefix in ("ct-", "pre-", "phantom-", "model-", "plan-", "map-", "ksp-", "resume-", "out-", "render-",
                   "export-", "inspect-", "landmarks-", "compare-", "report-", "volume-", "bench-"):
        assert any(name.startswith(prefix) for name in CASES), prefix


def output_options(parser, name=""):
    """{command name: {dest of each option that takes an output path}} over every sub-command
    (the options named --out, --png, --picture or a --csv that takes a value)."""
    import argparse
    found = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub, p in action.choices.items():
                found.update(output_options(p, f"{name} {sub}".strip()))
        elif action.option_strings and action.nargs != 0 and action.dest in ("out", "png", "picture", "csv"):
            found.setdefault(name, set()).add(action.dest)
    return found


def test_every_output_of_every_command_follows_the_output_policy():
    """A command that takes an output path is in cli.OUTPUT_RULES (the one output policy),
    each of its output options declared; every declared one exists."""
    found = output_options(cli.build_parser())
    assert {"render", "export", "landmarks", "compare", "report", "simulate", "bench plate"} <= set(found)
    declared = {cmd: {rule.option for rule in rules} for cmd, rules in cli.OUTPUT_RULES.items()}
    assert found == declared


def test_every_output_command_has_its_refusals_in_the_table():
    """For each command of the output policy: a case with its output folder missing, and
    one per input with the output naming that input (tests that fail without the policy)."""
    for cmd, rules in cli.OUTPUT_RULES.items():
        if cmd.startswith("bench"):
            continue
        assert f"{cmd}-{rules[0].option}-folder-missing" in CASES, cmd
        for rule in rules:
            for source in rule.inputs:
                case = f"{cmd}-{rule.option}-is-{source}"
                assert POLICY_ALIASES.get(case, case) in CASES, case


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input_is_refused_in_one_line(name, world, capsys):
    w = world.case(name)
    argv, pattern = CASES[name](w)
    before_case, before_world = tree(w.dir), {k: v for k, v in tree(w.root).items() if os.sep not in k}
    capsys.readouterr()
    try:
        code = run_main(argv)
        after_case = tree(w.dir)
    finally:
        while LOCKS:
            LOCKS.pop().close()
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    if argv[0] in COLLECTIVE and RANK != 0:
        assert lines == []
    else:
        assert len(lines) == 1, err
        assert lines[0].startswith(f"facepetsc {argv[0]}: error: "), lines[0]
        assert re.search(pattern, lines[0]), lines[0]
    # no output, .partial or lock left; the inputs byte-identical
    assert after_case == before_case
    assert {k: v for k, v in tree(w.root).items() if os.sep not in k} == before_world


# ---------------------------------------------------------------- the files


def test_out_naming_the_input_leaves_it_byte_identical(world, tmp_path):
    model = str(tmp_path / "m.h5")
    shutil.copy(world.model, model)
    digest = tree(tmp_path)
    assert run_main(["simulate", model, "--plan", world.plan, "--out", model, "-q"]) == 2
    assert run_main(["preprocess", world.ct, "--out", world.ct, "-q"]) == 2
    assert tree(tmp_path) == digest


def test_existing_result_is_kept_unless_overwrite(world, tmp_path):
    out = str(tmp_path / "r.h5")
    assert run_main(["simulate", world.model, "--plan", world.plan, "--out", out, "-q"]) == 0
    first = tree(tmp_path)
    assert run_main(["simulate", world.model, "--plan", world.plan, "--out", out, "-q"]) == 2
    assert tree(tmp_path) == first
    assert run_main(["simulate", world.model, "--plan", world.plan, "--out", out, "-q", "--overwrite"]) == 0
    if RANK == 0:
        with ResultFile(out) as r:
            assert r.steps == [1, 2]
        assert sorted(os.listdir(tmp_path)) == ["r.h5", "r.xdmf"]


def test_the_volume_result_is_kept_unless_overwrite(world, tmp_path):
    """The surface job's rule for the volume job too (rank 0 writes its own tmp_path's file)."""
    out = str(tmp_path / "r.h5")
    argv = ["simulate", world.model, "--plan", world.plan, "--model", "volume", "--voxel-mm", "4", "--out", out, "-q"]
    assert run_main(argv) == 0
    first = tree(tmp_path)
    assert run_main(argv) == 2
    assert tree(tmp_path) == first
    assert run_main(argv + ["--overwrite"]) == 0
    if RANK == 0:
        with ResultFile(out) as r:
            assert r.model_kind == "volume" and r.steps == [1, 2]
        assert sorted(os.listdir(tmp_path)) == ["r.h5", "r.xdmf", "r_volume.xdmf"]


def test_a_failed_volume_run_removes_only_what_it_wrote(world, tmp_path, monkeypatch):
    """Its clean-up removes its own .partial, never a file it did not write (here a
    foreign file at its .xdmf's name; once it deleted the winner's of a concurrent run)."""
    from facepetsc.solvers.volume import simulate as simulate_volume

    def fault(*args, **kwargs):
        raise RuntimeError("injected fault after the last step")

    monkeypatch.setattr(simulate_volume, "write_volume", fault)
    foreign = tmp_path / "r.xdmf"
    foreign.write_text("not the volume job's")
    out = str(tmp_path / "r.h5")
    assert run_main(["simulate", world.model, "--plan", world.plan, "--model", "volume", "--voxel-mm", "4",
                     "--out", out, "-q"]) == 2
    assert os.listdir(tmp_path) == ["r.xdmf"]
    assert foreign.read_text() == "not the volume job's"


def test_no_writer_makes_a_missing_folder(tmp_path):
    """The atomic write, the lock and the result writer refuse a missing folder (the
    commands refuse it before any work, tests above); nothing is made."""
    from facepetsc.results import ResultWriter
    from facepetsc.schema import atomic_write_text
    missing = tmp_path / "none" / "deeper"
    with pytest.raises(OSError):
        atomic_write_text(str(missing / "x.txt"), "x")
    with pytest.raises(OSError):
        OutputLock(str(missing / "r.h5"))
    with pytest.raises(OSError):
        ResultWriter.create(str(missing / "r.h5"), {"free/vertex": np.zeros(3, np.uint8)}, {}, {})
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("element", ["paper", "hct"])
def test_the_recorded_element_is_the_one_readers_use(world, tmp_path, element):
    """A result computed with an element is evaluated with that element's basis
    (bench.surgery's displacement_at); the two bases differ inside triangles."""
    from facepetsc.bench.surgery import displacement_at, read_last_step
    plan = tmp_path / "plan.toml"
    plan.write_text(plan_text(element=element))
    out = str(tmp_path / "r.h5")
    assert run_main(["simulate", world.model, "--plan", str(plan), "--out", out, "-q"]) == 0
    if RANK != 0:
        return
    res = read_last_step(out)
    assert res["element"] == element
    with ResultFile(out) as r:
        assert r.element == element
    uv, tris = res["mesh/uv"], res["mesh/triangles"]
    dm = fem.DofMap(uv, tris)
    d = res["steps"][-1]["dofs"] - res["initial/dofs"]
    lam = np.array([[0.2, 0.3, 0.5]])
    values = {}
    for name in ("paper", "hct"):
        val, _, _ = fem.Geometry(dm, name).evaluate(d[dm.cell_dofs], lam)
        values[name] = val[:, 0]
    points = np.einsum("k,tkd->td", lam[0], uv[tris])
    got = displacement_at(res, points)
    assert np.abs(got - values[element]).max() <= 1e-9 * np.abs(values[element]).max()
    assert np.abs(values["paper"] - values["hct"]).max() > 1e-6 * np.abs(values[element]).max()


# ---------------------------------------------------------------- jobs under mpirun

MPIRUN_ENV = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
                  OMPI_MCA_rmaps_base_oversubscribe="1", PYTHONDONTWRITEBYTECODE="1")
# a step of the simulation that fails (or is interrupted) on one rank
FAULT = textwrap.dedent("""
    import os, signal, sys, time
    from mpi4py import MPI
    from facepetsc.solvers.surface import scene
    step = scene.Scene.run_step
    def run_step(self, k, *args):
        if k == 2 and MPI.COMM_WORLD.rank == int(os.environ["FAULT_RANK"]):
            with open(os.environ["FAULT_STAMP"], "w") as f:   # when the fault happens (a system-wide clock)
                f.write(repr(time.monotonic()))
            if os.environ["FAULT"] == "sigint":
                os.kill(os.getpid(), signal.SIGINT)
            raise RuntimeError("injected fault")
        return step(self, k, *args)
    scene.Scene.run_step = run_step
    from facepetsc import cli
    sys.exit(cli.main(sys.argv[1:]))
""")
only_one_rank = pytest.mark.skipif(SIZE > 1, reason="starts its own mpirun; run from the 1-rank pass")


def mpirun(args, timeout=60, **env):
    return subprocess.run(["mpirun", "-n", "2", *args], env=dict(MPIRUN_ENV, **env), capture_output=True,
                          text=True, timeout=timeout)


@only_one_rank
@pytest.mark.parametrize("fault", ["exception", "sigint"])
def test_a_fault_on_one_rank_ends_the_two_rank_job(world, tmp_path, fault):
    script = tmp_path / "fault.py"
    script.write_text(FAULT)
    out = str(tmp_path / "r.h5")
    stamp = tmp_path / "fault_at"
    tight = ["-ksp_rtol", str(TIGHT_RTOL)]
    proc = mpirun([sys.executable, str(script), "simulate", world.model, "--plan", world.plan, "--out", out, "-q",
                   *tight], timeout=60, FAULT=fault, FAULT_RANK="1", FAULT_STAMP=str(stamp))
    after_fault = time.monotonic() - float(stamp.read_text())
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.splitlines() if line.startswith("facepetsc simulate:")]
    what = ("interrupted" if fault == "sigint"
            else "internal error: RuntimeError: injected fault (--verbose shows the traceback)")
    assert lines == [f"facepetsc simulate: {what} (rank 1; ending the job)"], proc.stderr
    # said first: before anything OpenMPI adds
    assert proc.stderr.lstrip().startswith(lines[0]), proc.stderr
    # the .partial holds step 1 and a resume finishes the job like an uninterrupted run
    assert os.path.exists(partial_path(out)) and not os.path.exists(out)
    # "quickly": from the fault on rank 1 to the end of the whole job (CLOCK_MONOTONIC is one clock for
    # every process of the machine), however long step 1 took before it: the 5 s the other rank is
    # waited for, the abort and OpenMPI's teardown, nothing near a hang (which the 60 s timeout catches)
    assert 0.0 < after_fault < 5 + 5, after_fault
    proc = mpirun(["facepetsc", "simulate", world.model, "--plan", world.plan, "--out", out, "-q", "--resume",
                   *tight])
    assert proc.returncode == 0, proc.stderr
    with ResultFile(out) as a, ResultFile(world.result) as b:
        assert a.steps == b.steps == [1, 2]
        np.testing.assert_allclose(a.step(2)["displacement"], b.step(2)["displacement"], rtol=0, atol=1e-9)


@only_one_rank
def test_an_error_on_every_rank_ends_the_job_normally_said_once(world, tmp_path):
    proc = mpirun(["facepetsc", "simulate", world.model, "--plan", world.plan, "--out", str(tmp_path / "r.h5"), "-q",
                   "-ksp_type", "nonsense"])
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.startswith("facepetsc")]
    assert lines == ["facepetsc simulate: error: -ksp_type nonsense: not a PETSc KSP type "
                     "(e.g. bcgs, bcgsl, bicg, cg, cgls, cgne, cgs, chebyshev ...)"]
    assert proc.stderr.strip().startswith("facepetsc simulate: error:")  # first, before OpenMPI's lines
    assert "MPI_ABORT" not in proc.stderr
    assert os.listdir(tmp_path) == []


@only_one_rank
def test_two_runs_on_one_out_one_refuses_the_file_stays_whole(world, tmp_path):
    out = str(tmp_path / "r.h5")
    plan = tmp_path / "plan.toml"
    plan.write_text(plan_text(steps=6))
    cmd = ["facepetsc", "simulate", world.model, "--plan", str(plan), "--out", out, "-q"]
    runs = [subprocess.Popen(cmd, env=MPIRUN_ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for _ in range(2)]
    results = [(p.wait(timeout=120), p.stderr.read()) for p in runs]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    refused = [err for code, err in results if code == 2][0]
    assert re.search(r"being written by another run|exists; --overwrite replaces it", refused), refused
    with ResultFile(out) as r:
        assert r.steps == list(range(1, 7))
        assert np.all(np.isfinite(r.step()["displacement"]))
    assert sorted(os.listdir(tmp_path)) == ["plan.toml", "r.h5", "r.xdmf"]


@only_one_rank
def test_concurrent_volume_runs_one_wins_its_files_whole(world, tmp_path):
    """Five volume runs at once on one --out: one writes, the others are refused in one
    line (the lock, or the finished result), and the winner's files are all intact."""
    import xml.etree.ElementTree as ET
    out = str(tmp_path / "r.h5")
    plan = tmp_path / "plan.toml"
    plan.write_text(plan_text(steps=6))
    cmd = ["facepetsc", "simulate", world.model, "--plan", str(plan), "--model", "volume", "--voxel-mm", "3",
           "--out", out, "-q"]
    runs = [subprocess.Popen(cmd, env=MPIRUN_ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for _ in range(5)]
    results = [(p.communicate(timeout=180)[1], p.returncode) for p in runs]
    assert sorted(code for _, code in results) == [0, 2, 2, 2, 2], results
    for err, code in results:
        if code == 2:
            lines = err.strip().splitlines()
            assert len(lines) == 1 and re.search(r"being written by another run|exists; --overwrite replaces it",
                                                 lines[0]), err
    assert sorted(os.listdir(tmp_path)) == ["plan.toml", "r.h5", "r.xdmf", "r_volume.xdmf"]
    with ResultFile(out) as r:
        assert r.model_kind == "volume" and r.steps == list(range(1, 7))
        assert np.all(np.isfinite(r.step()["displacement"])) and "volume/displacement" in r.h5
    for xdmf in ("r.xdmf", "r_volume.xdmf"):
        text = ET.tostring(ET.parse(tmp_path / xdmf).getroot(), encoding="unicode")
        assert "r.h5:/" in text, xdmf


@only_one_rank
def test_petsc_help_log_stages_and_monitors_reach_petsc(world, tmp_path):
    """On the direct path (the coupled spring model: one scalar K, three right-hand sides)."""
    out = str(tmp_path / "r.h5")
    plan = tmp_path / "plan.toml"
    plan.write_text(plan_text().replace("[loading]", '[loading]\nspring_model = "coupled"'))
    proc = subprocess.run(["facepetsc", "simulate", world.model, "--plan", str(plan), "--out", out, "-q",
                           "-log_view", "-ksp_converged_reason", "-help"], env=MPIRUN_ENV, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "-ksp_type <now preonly" in proc.stdout        # -help: PETSc's option help
    for stage in ("facepetsc: set-up", "facepetsc: assembly", "facepetsc: factorisation", "facepetsc: solve",
                  "facepetsc: output"):
        assert stage in proc.stdout                        # -log_view's stages
    assert proc.stdout.count("Linear solve converged due to CONVERGED_ITS") == 6  # 2 steps x 3 coordinates


@only_one_rank
def test_the_command_line_loads_the_ct_readers_only_to_preprocess():
    """`facepetsc simulate` and the other commands do not import pydicom and the
    pipeline (half a second of every job); `preprocess --help` still shows the
    pipeline's stages."""
    code = ("import sys; from facepetsc import cli; cli.build_parser(); "
            "print(sorted(m for m in sys.modules if m.startswith(('pydicom', 'facepetsc.preprocess.pipeline'))))")
    proc = subprocess.run([sys.executable, "-c", code], env=MPIRUN_ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", (proc.stdout, proc.stderr)
    proc = subprocess.run(["facepetsc", "preprocess", "--help"], env=MPIRUN_ENV, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0 and "bone surface (flying edges)" in proc.stdout, proc.stderr


def test_resource_estimates_name_the_size(world, tmp_path, capsys):
    """Sensitivity: a fine but possible ray step is accepted, an absurd one refused with the estimate."""
    assert run_main(["preprocess", world.ct, "--out", str(tmp_path / "m.h5"), "-q", "--triangles", "300",
                     "--dtheta-deg", "0.5"]) == 0
    capsys.readouterr()
    assert run_main(["preprocess", world.ct, "--out", str(tmp_path / "m2.h5"), "-q", "--dtheta-deg", "1e-7"]) == 2
    assert re.search(r"\d+(\.\d+)? GiB", capsys.readouterr().err)

