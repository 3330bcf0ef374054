"""Planning benchmarks (docs/planning.md): the response basis against one step's solve,
a plan from the basis, the prediction band, the studio's input-to-redraw time, and the
band's calibration against the volumetric reference. Ratios within one run, medians of
>= 3 with min and max (the machine is shared).

    source run/env.sh
    mpirun -n 2 python -m facepetsc.bench.basis --model M7K.h5 --plan run/plans/cthead_mandible_8mm.toml \
        [--big M39K.h5] [--reference VOL.h5 ...] [--out out/bench_basis]

Parts: `speed` (basis, plan, band: on every rank of the job), `studio` (rank 0: headless
chromium, skipped without it), `calibration` (rank 0, from volumetric results given with
--reference MODEL:PLAN:VOLUME_RESULT). Prints a table and writes bench_basis.csv beside.
"""
from __future__ import annotations

import argparse
import csv
import os
import tempfile
import time

import numpy as np


def _stats(times):
    t = np.asarray(times, float)
    return float(np.median(t)), float(t.min()), float(t.max())


def bench_speed(model_path, plan_path, repeats=3, members=32):
    """Rows (what, median, min, max, unit, note): one step's solve, the basis, a plan from it, the band."""
    from petsc4py import PETSc

    from facepetsc.schema import read_model
    from facepetsc.solvers.plan import load_plan
    from facepetsc.solvers.surface import band as bandlib
    from facepetsc.solvers.surface import basis as basislib
    from facepetsc.solvers.surface.scene import Scene
    comm = PETSc.COMM_WORLD
    model, plan = read_model(model_path), load_plan(plan_path)
    step_solve, step_job, basis_solve, basis_total, free = [], [], [], [], 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        scene = Scene(model, plan, comm)
        last = [s for s in scene.steps()][-1]
        step_job.append(time.perf_counter() - t0)
        step_solve.append(last.info["solve_s"])
        free = scene.free_triangles
        scene.close()
        t0 = time.perf_counter()
        arrays, attrs, timings = basislib.compute_basis(model, plan, comm)
        basis_total.append(time.perf_counter() - t0)
        basis_solve.append(timings["solve_s"])
    b = basislib.Basis(arrays, attrs)
    moves = basislib.plan_transforms(plan)
    evals = []
    for _ in range(200):
        t0 = time.perf_counter()
        b.dof_displacement(moves)
        evals.append(time.perf_counter() - t0)
    skin_evals = []
    for _ in range(200):
        t0 = time.perf_counter()
        b.skin_displacement(moves)
        skin_evals.append(time.perf_counter() - t0)
    band_s = []
    for _ in range(1 if members > 8 else repeats):
        band_s.append(bandlib.run_band(model, plan, members, comm=comm)[3])
    ranks = comm.size
    s_med = _stats(step_solve)[0]
    rows = [("one step's solve", *_stats(step_solve), "s", f"{free} free triangles, {ranks} rank(s)"),
            ("the full job in memory (scene + step)", *_stats(step_job), "s", ""),
            ("basis: its 12 solves per segment", *_stats(basis_solve), "s",
             f"{_stats(basis_solve)[0] / s_med:.1f} x one step's solve (target <= 12)"),
            ("basis: total (scene, assembly, solves)", *_stats(basis_total), "s",
             f"{_stats(basis_total)[0] / _stats(step_job)[0]:.1f} x the full job in memory"),
            ("a plan from the basis (every DOF)", *(1e3 * v for v in _stats(evals)), "ms", "target <= 5"),
            ("a plan from the basis (the skin)", *(1e3 * v for v in _stats(skin_evals)), "ms", ""),
            (f"band of {members} members", *_stats(band_s), "s", f"{ranks} rank(s); target <= 10 s on 2")]
    return rows


def bench_studio(model_path, plan_path, folder, label, repeats=15):
    """Rows: the studio's input-to-redraw time (ms) in headless chromium."""
    from petsc4py import PETSc

    from facepetsc.outputs.studio import landmark_points, write_studio
    from facepetsc.schema import read_model
    from facepetsc.solvers.plan import load_plan
    from facepetsc.solvers.surface import basis as basislib

    from .headless import BROWSER, HeadlessPage
    if BROWSER is None:
        return [(f"studio {label}: no chromium", 0, 0, 0, "", "skipped")]
    model, plan = read_model(model_path), load_plan(plan_path)
    arrays, attrs, _ = basislib.compute_basis(model, plan, PETSc.COMM_SELF)
    b = basislib.Basis(arrays, attrs)
    page = os.path.join(folder, f"studio_{label}.html")
    size = write_studio(page, {"names": b.names, "centers": b.centers, "skin_basis": b.skin_basis,
                               "skin_init": b.skin(None), "skin0": b.skin0, "triangles": b.tris, "free": b.free,
                               "bone": b.bone, "segment_index": b.arrays["basis/segment_index"], "attrs": b.attrs},
                        landmark_points(b.skin0, b.tris, b.attrs))
    profile = os.path.join(folder, "chromium")
    os.makedirs(profile, exist_ok=True)
    with HeadlessPage("file://" + os.path.abspath(page), profile) as p:
        p.evaluate("studio.ready.then(() => 1)")
        values = [round(0.5 + 0.37 * i, 2) for i in range(repeats)]
        name = b.names[0]
        js = p.evaluate(f"""(async () => {{ const t = [];
            for (const v of {values}) {{ const t0 = performance.now(); await studio.set({name!r}, 'pitch', v);
              document.getElementById('view')._fullLayout.scene._scene.glplot.gl.finish();
              t.push(performance.now() - t0); }} return t; }})()""")
        frame = p.evaluate(f"studio.timeRedraw({name!r}, 'advance', {values}, 1)")
    nv = len(b.skin0)
    return [(f"studio {label} ({nv} vertices): input to drawn (JS + WebGL)", *_stats(js), "ms",
             f"target <= 50 on the 7k mesh; page {size / 1e6:.1f} MB"),
            (f"studio {label}: input to the next frame", *_stats(frame), "ms",
             "headless chromium composits in software (SwiftShader)")]


def discrepancy_radius(radius_90, delta):
    """The band's radius with a model-discrepancy term: sqrt(radius_90^2 + delta^2), delta (mm)
    the same over the free skin (a term proportional to |u_0| was tried: the misses lie where
    the skin moves least, at the free region's edge, so it needed kappa = 1.9 and a median
    radius of 8 mm on the lower-jaw plan)."""
    return np.sqrt(radius_90 ** 2 + delta ** 2)


def fit_delta(radius_90, miss, free, coverage=0.9):
    """The smallest delta (mm) for which discrepancy_radius covers `coverage` of the free skin."""
    need = np.sqrt(np.maximum(miss[free] ** 2 - radius_90[free] ** 2, 0.0))
    return float(np.quantile(need, coverage))


def calibration(reference_specs, members=32):
    """Rows: for each (model, plan, volume result), how often the volumetric reference lies
    inside the surface model's band (covered: |u_ref - u_default| <= radius), on the free
    skin and on the skin the reference moves by > 0.5 mm, and the band's median radius;
    the parameter band alone, then with a model-discrepancy term kappa |u_0| fitted on the
    first reference (90 % coverage of its free skin) and checked on the others."""
    from petsc4py import PETSc

    from facepetsc.results import ResultFile
    from facepetsc.schema import read_model
    from facepetsc.solvers.plan import load_plan
    from facepetsc.solvers.surface import band as bandlib
    rows, cases = [], []
    for spec in reference_specs:
        model_path, plan_path, ref_path = spec.split(":")
        model, plan = read_model(model_path), load_plan(plan_path)
        stats = bandlib.run_band(model, plan, members, comm=PETSc.COMM_SELF)[0]
        with ResultFile(ref_path) as r:
            u_ref = r.step()["displacement"]
            free = r.free.astype(bool)
        u0 = stats["default"]
        cases.append((os.path.basename(plan_path), stats, free & (np.linalg.norm(u_ref, axis=1) > 0.5), free,
                      np.linalg.norm(u_ref - u0, axis=1)))
    delta = fit_delta(cases[0][1]["radius_90"], cases[0][4], cases[0][3])
    for name, stats, moving, free, miss in cases:
        for label, radius in (("parameters", stats["radius_90"]),
                              (f"+ discrepancy {delta:.2f} mm (fit on {cases[0][0]})",
                               discrepancy_radius(stats["radius_90"], delta))):
            covered = miss <= radius
            rows.append((f"calibration {name} {label}: covered", float(covered[free].mean()),
                         float(covered[moving].mean()), 0.0, "fraction", "free skin / skin the reference moves > 0.5"))
            rows.append((f"calibration {name} {label}: median radius", float(np.median(radius[free])),
                         float(np.median(radius[moving])), 0.0, "mm", "free skin / moving skin"))
        rows.append((f"calibration {name}: median |u_ref - u_default|", float(np.median(miss[free])),
                     float(np.median(miss[moving])), 0.0, "mm", "free skin / moving skin"))
    return rows


def main(argv=None):
    from petsc4py import PETSc
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--plan", required=True)
    parser.add_argument("--big", default=None, help="a second (39k) model for the studio's time")
    parser.add_argument("--reference", nargs="*", default=[], help="MODEL:PLAN:VOLUME_RESULT for the calibration")
    parser.add_argument("--parts", nargs="+", default=["speed", "studio", "calibration"])
    parser.add_argument("--members", type=int, default=32)
    parser.add_argument("--out", default="out/bench_basis")
    args = parser.parse_args(argv)
    rank = PETSc.COMM_WORLD.rank
    rows = []
    if "speed" in args.parts:
        rows += bench_speed(args.model, args.plan, members=args.members)
    if rank == 0:
        os.makedirs(args.out, exist_ok=True)
        folder = tempfile.mkdtemp(dir=args.out)
        if "studio" in args.parts:
            rows += bench_studio(args.model, args.plan, folder, "model")
            if args.big:
                rows += bench_studio(args.big, args.plan, folder, "big")
        if "calibration" in args.parts and args.reference:
            rows += calibration(args.reference)
        print(f"{'what':58s} {'median':>10s} {'min':>10s} {'max':>10s} unit  note")
        for what, med, lo, hi, unit, note in rows:
            print(f"{what:58s} {med:10.4g} {lo:10.4g} {hi:10.4g} {unit:5s} {note}")
        with open(os.path.join(args.out, "bench_basis.csv"), "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["what", "median", "min", "max", "unit", "note"])
            w.writerows(rows)
        print(f"wrote {os.path.join(args.out, 'bench_basis.csv')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
