"""Linear against neo-Hookean volume model (issue 21's benchmark; docs/volume_benchmark.md).

Every job is a `facepetsc simulate` under mpirun (bench/volume.py's runner: its own process,
its own peak memory). Parts (--parts):

- compare: per case and nu, the linear and the neo-Hookean job at --voxel-mm; |u_nh - u_lin|
  over the free skin moving > 0.5 mm (RMS, p90, max), the soft-tissue landmarks of both (soft
  over hard ratio, and how far the two put each landmark), Green strain, J, Newton and KSP
  iterations, wall time and peak memory of both (one run each);
- surface: the default surface model on the same plans against both references of the
  compare part (free skin), and its landmark ratios;
- convergence: the neo-Hookean 8 mm plan at --conv-sizes voxels, skin displacement differences
  between the grids at the model's free skin vertices (the same points for every grid);
- speed: the 8 mm plan at --speed-mm, linear and neo-Hookean interleaved --repeat times on
  --ranks ranks (medians, min, max), and one job of each material per --scaling MM:RANKS
  (the 1 mm cluster estimate in docs/volume_benchmark.md comes from these rows);
- newton: the neo-Hookean job of each --newton-cases plan at --newton-mm with each option set of
  NEWTON_VARIANTS (--newton-variants: the thin-layer rule and the MINRES retry off, as last
  session's model, -snes_lag_preconditioner 2, the secant predictor, ...): increments, retries,
  Newton and KSP iterations, CPU seconds against the linear job's, the skin against the default's.

    source run/env.sh
    python -m facepetsc.bench.volume_nonlinear --model out/demo/cthead_model.h5 --out out/bench_nl \
        [--parts compare surface convergence speed] [--voxel-mm 2] [--poisson 0.45 0.49] \
        [--cases mandible_4mm ...] [--conv-sizes 3 2 1.5] [--repeat 3] [--scaling 3:1 3:2] \
        [--parts newton --newton-mm 4 --newton-cases mandible_8mm] [--reuse [--tables-only]]

Writes in --out: volume_nonlinear.csv (compare), volume_nonlinear_surface.csv,
volume_nonlinear_convergence.csv, volume_nonlinear_speed.csv, volume_nonlinear_newton.csv,
volume_nonlinear.png, and
prints each table. Each job's wall time and the load average before and after it go to a
JSON beside its result; --reuse reads results (and those JSONs) already in --out instead of
running the jobs again (the tables of a matrix run in pieces; with --tables-only no job is
started). A job that fails (a refused plan, a Newton failure) is a row with its error line.
"""
import argparse
import json
import os
import resource
import statistics
import subprocess
import time

import h5py
import numpy as np

from facepetsc.outputs.landmarks import result_landmarks
from facepetsc.schema import atomic_write_text

from . import volume as vb
from .tables import csv_text

PLANS = os.path.join(os.path.dirname(__file__), "..", "run", "plans")
MANDIBLE_8MM = "translation_mm = [0.0, -8.0, 0.0]"
# name: (plan file in run/plans and its text edit) or a `facepetsc plan new` command line's options
CASES = {
    "mandible_4mm": ("cthead_mandible_8mm.toml", (MANDIBLE_8MM, "translation_mm = [0.0, -4.0, 0.0]")),
    "mandible_8mm": ("cthead_mandible_8mm.toml", None),
    "mandible_12mm": ("cthead_mandible_8mm.toml", (MANDIBLE_8MM, "translation_mm = [0.0, -12.0, 0.0]")),
    "maxilla_5mm": ("cthead_maxilla_5mm.toml", None),
    # the 8 mm plan's mandible turned 10 degrees chin down and back about the condyles, no translation
    "mandible_rot10_condyles": ("cthead_mandible_8mm.toml", (MANDIBLE_8MM,
                                                             'pitch_deg = -10.0\npivot = "condyles"')),
    # issue 21's rotation: about the transverse axis through (128, 110, 158) mm (the occlusal plane)
    "mandible_rot10_occlusal": ("cthead_mandible_8mm.toml", (
        MANDIBLE_8MM,
        "rotation_deg = -10.0\nrotation_axis = [1.0, 0.0, 0.0]\nrotation_center_mm = [128.0, 110.0, 158.0]")),
    # genioplasty: the preset's chin advanced 4 mm and turned 5 degrees chin up about the pogonion
    "genioplasty_4mm_pitch5": ("plan new", ["--preset", "genioplasty", "--advance", "4", "--pitch", "5",
                                            "--pivot", "pogonion"]),
}
DEFAULT_CASES = ["mandible_4mm", "mandible_8mm", "mandible_12mm", "maxilla_5mm", "mandible_rot10_condyles",
                 "genioplasty_4mm_pitch5"]
# the soft-tissue landmarks with a bone counterpart (outputs/landmarks.py HARD_COUNTERPART), short names
LANDMARKS = {"subnasale": "Sn", "labrale_superius": "Ls", "labrale_inferius": "Li", "soft_b_point": "B'",
             "soft_pogonion": "Pog'"}
MOVING_MM = 0.5          # the skin compared: free and moved more than this by the linear model
PARTS = ("compare", "surface", "convergence", "speed", "newton")
# the newton part: the neo-Hookean job with these PETSc options (docs/volume.md), against the default
NEWTON_VARIANTS = {
    "default": [],
    "before": ["-facepetsc_bridge_shear", "0", "-facepetsc_newton_retry", "none"],   # last session's model
    "no_retry": ["-facepetsc_newton_retry", "none"],
    "no_thin_layers": ["-facepetsc_bridge_shear", "0"],
    "lag_pc_2": ["-snes_lag_preconditioner", "2"],
    "secant": ["-facepetsc_newton_predictor", "secant"],
    "secant_lag_pc_2": ["-facepetsc_newton_predictor", "secant", "-snes_lag_preconditioner", "2"],
}


def case_plan(name, model, out):
    """The case's plan file in `out` (written once; a `plan new` case is resolved on `model`)."""
    source, edit = CASES[name]
    plan = os.path.join(out, f"{name}.toml")
    if source == "plan new":
        if not os.path.exists(plan):
            vb.sh(["facepetsc", "plan", "new", model, *edit, "--out", plan])
        return plan
    text = open(os.path.join(PLANS, source)).read()
    if edit is not None:
        if edit[0] not in text:
            raise ValueError(f"{source}: no {edit[0]!r} to edit")
        text = text.replace(*edit)
    atomic_write_text(plan, f"# bench/volume_nonlinear.py case {name}: {source}, edited\n" + text)
    return plan


def job_path(out, case, nu, voxel_mm, material, ranks, run=0):
    """The one name of a job's result: the parts share jobs (the compare part's 8 mm job is the
    convergence part's and the speed part's first run)."""
    return os.path.join(out, f"{case}_nu{nu:g}_{voxel_mm:g}mm_{material}_{ranks}r" + (f"_{run}" if run else "") + ".h5")


DONE = {}     # path: figures of the jobs run by this process
TABLES_ONLY = False     # --tables-only: a job not in --out is a "not run" row, never started


class JobFailed(Exception):
    """A job that ended with an error; args[0] its figures with "failed": the error line."""


def error_line(text):
    """The line of a failed job's output that says why (the command's `error:` line, else its last line)."""
    lines = [line.strip() for line in text.splitlines() if line.strip() and not set(line.strip()) <= set("-")]
    errors = [line for line in lines if "error:" in line]
    return errors[-1] if errors else lines[-1]


def children_cpu_s():
    """User + system CPU seconds of this process's finished children (mpirun and its ranks)."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def job(model, plan, path, reuse, ranks=2, **options):
    """One volume job (bench/volume.py volume_run) and its Newton figures; its wall time and the
    load average before and after in <path>.json (read back, not re-run, with `reuse`; a job this
    process ran already is not run again)."""
    side = path + ".json"
    if path in DONE:
        return DONE[path]
    if reuse and os.path.exists(side):
        with open(side) as f:
            row = json.load(f)
        if "failed" in row:
            raise JobFailed(row)
        if os.path.exists(path):
            return row
    if TABLES_ONLY:
        raise JobFailed({"failed": "not run", "wall_s": None, "cpu_s": None, "load": None})
    cpu0, load, t0 = children_cpu_s(), os.getloadavg()[0], time.perf_counter()
    try:
        row = vb.volume_run(model, plan, path, ranks=ranks, **options)
    except RuntimeError as exc:       # the job refused the plan or failed: said in the tables, not fatal
        row = {"failed": error_line(str(exc)), "wall_s": time.perf_counter() - t0,
               "cpu_s": children_cpu_s() - cpu0, "load": load, "load_after": os.getloadavg()[0]}
        atomic_write_text(side, json.dumps(row))
        raise JobFailed(row) from None
    row["cpu_s"] = children_cpu_s() - cpu0       # all ranks' CPU seconds: less load-dependent than wall time
    row["load_after"] = os.getloadavg()[0]
    with h5py.File(path) as h5:
        step = h5["steps/0001"].attrs
        if "newton_iterations" in step:
            row.update({"newton_iterations": int(step["newton_iterations"]), "increments": int(step["increments"]),
                        "newton_retries": int(step.get("newton_retries", 0))})
    atomic_write_text(side, json.dumps(row))
    DONE[path] = row
    return row


def surface_job(model, plan, path, reuse, ranks=2):
    side = path + ".json"
    if reuse and os.path.exists(path) and os.path.exists(side):
        with open(side) as f:
            return json.load(f)
    if TABLES_ONLY:
        raise JobFailed({"failed": "not run"})
    load = os.getloadavg()[0]
    wall = vb.sh(["facepetsc", "simulate", model, "--plan", plan, "--out", path, "--overwrite", "-q"], ranks)
    row = {"wall_s": wall, "load": load, "load_after": os.getloadavg()[0]}
    atomic_write_text(side, json.dumps(row))
    return row


def strain_figures(path):
    """The largest principal Green strain over the elements in the equations, the share above 0.1,
    and the smallest J (of the last step)."""
    with h5py.File(path) as h5:
        element = h5["volume/element"][()].astype(bool)
        strain = h5["volume/green_strain"][()][element].astype(float)
        min_j = float(h5["steps/0001"].attrs.get("min_j", np.nan))
    e = np.zeros((len(strain), 3, 3))
    for c, (i, j) in enumerate(((0, 0), (1, 1), (2, 2), (0, 1), (1, 2), (2, 0))):
        e[:, i, j] = e[:, j, i] = strain[:, c]
    principal = np.linalg.eigvalsh(e)[:, -1]
    return {"max_green_strain": float(principal.max()), "share_above_0.1": float(np.mean(principal > 0.1)),
            "min_j": min_j}


def landmark_moves(path):
    """{short name: (soft-tissue position after (3,), soft/hard ratio or None)} for LANDMARKS found."""
    rows, _ = result_landmarks(path)
    found = {}
    for r in rows:
        if r["landmark"] in LANDMARKS and r["status"] == "ok":
            after = np.array([r[f"after_{a}"] for a in "xyz"], float)
            found[LANDMARKS[r["landmark"]]] = (after, r.get("ratio"))
    return found


def ratio_columns(tag, moves):
    return {f"{tag}_{name}_ratio": (moves[name][1] if name in moves else None) for name in LANDMARKS.values()}


def skin_moving(lin_path):
    """The linear answer's skin displacement and the free skin it moves more than MOVING_MM."""
    _, d_lin, free = vb.skin_of(lin_path)
    return d_lin, free & (np.linalg.norm(d_lin, axis=1) > MOVING_MM)


def part_compare(model, out, cases, poissons, voxel_mm, ranks, reuse):
    rows, refs = [], {}
    for name in cases:
        plan = case_plan(name, model, out)
        for nu in poissons:
            row = {"case": name, "poisson": nu, "voxel_mm": voxel_mm, "ranks": ranks}
            paths = {}
            for material, tag in (("linear", "lin"), ("neo-hookean", "nh")):
                path = job_path(out, name, nu, voxel_mm, material, ranks)
                try:
                    r = job(model, plan, path, reuse, ranks=ranks, voxel_mm=voxel_mm, poisson=nu, material=material)
                except JobFailed as exc:
                    f = exc.args[0]
                    row.update({"failed": f"{material}: {f['failed']}", f"{tag}_wall_s": f["wall_s"],
                                f"{tag}_cpu_s": f["cpu_s"], f"{tag}_load": f["load"]})
                    break
                row.update({f"{tag}_wall_s": r["wall_s"], f"{tag}_cpu_s": r.get("cpu_s"),
                            f"{tag}_peak_mb_max": r["peak_mb_max"],
                            f"{tag}_ksp_iterations": r["iterations"], f"{tag}_load": r["load"]})
                paths[tag] = path
            if "failed" in row:
                rows.append(row)
                print(f"# {name} nu {nu:g}: {row['failed']}", flush=True)
                continue
            row["free_dofs"] = r["free_dofs"]
            row["newton_iterations"], row["increments"] = r.get("newton_iterations"), r.get("increments")
            d_lin, moving = skin_moving(paths["lin"])
            _, d_nh, _ = vb.skin_of(paths["nh"])
            row.update({f"diff_{k}": v for k, v in vb.difference(d_nh, d_lin, moving).items()})
            row["skin_rms_mm"] = float(np.sqrt(np.mean(np.sum(d_lin[moving] ** 2, axis=1))))
            row["skin_vertices"] = int(moving.sum())
            row.update(strain_figures(paths["nh"]))
            lm = {tag: landmark_moves(p) for tag, p in paths.items()}
            row.update(ratio_columns("lin", lm["lin"]))
            row.update(ratio_columns("nh", lm["nh"]))
            for short in LANDMARKS.values():    # how far apart the two models put each landmark
                both = short in lm["lin"] and short in lm["nh"]
                row[f"lm_{short}_diff_mm"] = (float(np.linalg.norm(lm["nh"][short][0] - lm["lin"][short][0]))
                                             if both else None)
            row["speed_ratio"] = row["nh_wall_s"] / row["lin_wall_s"]
            if row["lin_cpu_s"] and row["nh_cpu_s"]:
                row["cpu_ratio"] = row["nh_cpu_s"] / row["lin_cpu_s"]
            rows.append(row)
            refs[(name, nu)] = paths
    return rows, refs


def part_surface(model, out, refs, voxel_mm, ranks, reuse):
    """The surface model on each case's plan (one job per plan) against its linear and neo-Hookean
    references (one row per reference pair: per case and nu)."""
    rows, jobs = [], {}
    for (name, nu), paths in refs.items():
        plan = os.path.join(out, f"{name}.toml")
        path = os.path.join(out, f"{name}_surface.h5")
        if name not in jobs:
            try:
                jobs[name] = surface_job(model, plan, path, reuse, ranks)
            except JobFailed:
                continue
        r = jobs[name]
        _, d_s, free = vb.skin_of(path)
        d_lin, moving = skin_moving(paths["lin"])
        _, d_nh, _ = vb.skin_of(paths["nh"])
        row = {"case": name, "poisson": nu, "voxel_mm": voxel_mm,
               "free_vertices": int(free.sum()), "surface_wall_s": r["wall_s"]}
        for tag, d in (("lin", d_lin), ("nh", d_nh)):
            row.update({f"vs_{tag}_{k}": v for k, v in vb.difference(d_s, d, free).items()})
            row.update({f"vs_{tag}_moving_{k}": v for k, v in vb.difference(d_s, d, moving).items()})
        row.update(ratio_columns("surface", landmark_moves(path)))
        rows.append(row)
    return rows


def part_convergence(model, out, sizes, nu, ranks, reuse):
    plan = case_plan("mandible_8mm", model, out)
    paths, rows = {}, []
    for h in sizes:
        path = job_path(out, "mandible_8mm", nu, h, "neo-hookean", ranks)
        try:
            r = job(model, plan, path, reuse, ranks=ranks, voxel_mm=h, poisson=nu, material="neo-hookean")
        except JobFailed as exc:
            f = exc.args[0]
            rows.append({"voxel_mm": h, "poisson": nu, "ranks": ranks, "failed": f["failed"], "wall_s": f["wall_s"],
                         "cpu_s": f["cpu_s"], "load": f["load"]})
            continue
        paths[h] = path
        rows.append({"voxel_mm": h, "poisson": nu, "ranks": ranks, "free_dofs": r["free_dofs"],
                     "elements": r["elements"], "wall_s": r["wall_s"], "cpu_s": r.get("cpu_s"),
                     "peak_mb_max": r["peak_mb_max"],
                     "newton_iterations": r.get("newton_iterations"), "increments": r.get("increments"),
                     "ksp_iterations": r["iterations"], "load": r["load"]})
    if not paths:
        return rows
    skin = {h: vb.skin_of(p) for h, p in paths.items()}
    finest = min(paths)
    free = np.logical_and.reduce([s[2] for s in skin.values()])      # free on every grid: the same vertices
    done = [row for row in rows if "failed" not in row]
    for k, row in enumerate(done):
        h = row["voxel_mm"]
        row.update({f"vs_finest_{key}": v for key, v in vb.difference(skin[h][1], skin[finest][1], free).items()})
        if k + 1 < len(done):
            nxt = done[k + 1]["voxel_mm"]
            row["next_voxel_mm"] = nxt
            row.update({f"vs_next_{key}": v for key, v in vb.difference(skin[h][1], skin[nxt][1], free).items()})
    return rows


def attempt(*args, **kwargs):
    """job(), or the figures of a job that failed (with "failed": why)."""
    try:
        return job(*args, **kwargs)
    except JobFailed as exc:
        return exc.args[0]


def part_speed(model, out, voxel_mm, nu, ranks, repeat, scaling, reuse):
    plan = case_plan("mandible_8mm", model, out)
    runs = []
    for k in range(repeat):      # interleaved: the shared machine's load hits both alike
        for material in ("linear", "neo-hookean"):
            path = job_path(out, "mandible_8mm", nu, voxel_mm, material, ranks, k)
            runs.append({"material": material, "voxel_mm": voxel_mm, "ranks": ranks,
                         **attempt(model, plan, path, reuse, ranks=ranks, voxel_mm=voxel_mm, poisson=nu,
                                   material=material)})
    for h, n in scaling:
        if (h, n) == (voxel_mm, ranks):
            continue     # the interleaved runs above
        for material in ("linear", "neo-hookean"):
            path = job_path(out, "mandible_8mm", nu, h, material, n)
            runs.append({"material": material, "voxel_mm": h, "ranks": n,
                         **attempt(model, plan, path, reuse, ranks=n, voxel_mm=h, poisson=nu, material=material)})
    rows = []
    for key in dict.fromkeys((r["material"], r["voxel_mm"], r["ranks"]) for r in runs):
        sel = [r for r in runs if (r["material"], r["voxel_mm"], r["ranks"]) == key]
        walls = [r["wall_s"] for r in sel]
        rows.append({"material": key[0], "voxel_mm": key[1], "ranks": key[2], "runs": len(sel),
                     "wall_median_s": statistics.median(walls), "wall_min_s": min(walls), "wall_max_s": max(walls),
                     "cpu_median_s": statistics.median(r.get("cpu_s", float("nan")) for r in sel),
                     "scene_s": sel[0].get("scene_s"), "peak_mb_max": sel[0].get("peak_mb_max"),
                     "peak_mb_sum": sel[0].get("peak_mb_sum"), "free_dofs": sel[0].get("free_dofs"),
                     "newton_iterations": sel[0].get("newton_iterations"), "increments": sel[0].get("increments"),
                     "ksp_iterations": sel[0].get("iterations"),
                     "failed": "; ".join(r["failed"] for r in sel if "failed" in r) or None,
                     "load_min": min(r["load"] for r in sel),
                     "load_max": max(r.get("load_after", r["load"]) for r in sel)})
    lin = {(r["voxel_mm"], r["ranks"]): r for r in rows if r["material"] == "linear"}
    for r in rows:
        twin = lin.get((r["voxel_mm"], r["ranks"]))
        if r["material"] == "neo-hookean" and twin is not None:
            r["vs_linear"] = r["wall_median_s"] / twin["wall_median_s"]
            r["cpu_vs_linear"] = r["cpu_median_s"] / twin["cpu_median_s"]
    return rows


def part_newton(model, out, cases, variants, voxel_mm, nu, ranks, reuse):
    """Each case's neo-Hookean job with each NEWTON_VARIANTS option set: increments, retries,
    Newton and KSP iterations, CPU seconds against the linear job's (run in the same window)
    and the skin against the default variant's."""
    rows = []
    for name in cases:
        plan = case_plan(name, model, out)
        lin = attempt(model, plan, job_path(out, name, nu, voxel_mm, "linear", ranks), reuse, ranks=ranks,
                      voxel_mm=voxel_mm, poisson=nu, material="linear")
        ref = job_path(out, name, nu, voxel_mm, "neo-hookean", ranks)
        for variant in variants:
            path = ref if variant == "default" else ref.replace(".h5", f"_{variant}.h5")
            r = attempt(model, plan, path, reuse, ranks=ranks, voxel_mm=voxel_mm, poisson=nu, material="neo-hookean",
                        petsc=tuple(NEWTON_VARIANTS[variant]))
            row = {"case": name, "variant": variant, "options": " ".join(NEWTON_VARIANTS[variant]) or "(defaults)",
                   "voxel_mm": voxel_mm, "poisson": nu, "ranks": ranks, "increments": r.get("increments"),
                   "newton_retries": r.get("newton_retries"), "newton_iterations": r.get("newton_iterations"),
                   "ksp_iterations": r.get("iterations"), "cpu_s": r.get("cpu_s"), "wall_s": r.get("wall_s"),
                   "lin_cpu_s": lin.get("cpu_s"), "load": r.get("load"), "failed": r.get("failed")}
            if row["cpu_s"] and row["lin_cpu_s"]:
                row["cpu_vs_linear"] = row["cpu_s"] / row["lin_cpu_s"]
            if "failed" not in r and os.path.exists(ref) and not (DONE.get(ref) or {}).get("failed"):
                _, d_ref, free = vb.skin_of(ref)
                _, d, _ = vb.skin_of(path)
                if "failed" not in lin:
                    _, moving = skin_moving(job_path(out, name, nu, voxel_mm, "linear", ranks))
                    free = moving
                row.update({f"vs_default_{k}": v for k, v in vb.difference(d, d_ref, free).items()})
            rows.append(row)
    return rows


def table(rows, path, title, columns=None):
    """Rows (dicts) to a CSV at `path` and a `|` table of `columns` (default all) on stdout."""
    if not rows:
        return
    keys = list(dict.fromkeys(k for r in rows for k in r))
    atomic_write_text(path, csv_text(keys, rows, restval=""))
    shown = [k for k in (columns or keys) if k in keys]
    print(f"\n## {title} ({path})")
    print("| " + " | ".join(shown) + " |")
    print("|" + "---|" * len(shown))
    for r in rows:
        print("| " + " | ".join(fmt(r.get(k)) for k in shown) + " |")


def fmt(value):
    if value is None:
        return "–"
    return f"{value:.3g}" if isinstance(value, float) else str(value)


COMPARE_COLUMNS = (["case", "poisson", "diff_rms_mm", "diff_p90_mm", "diff_max_mm", "skin_rms_mm",
                    "max_green_strain", "share_above_0.1", "min_j", "increments", "newton_iterations",
                    "nh_ksp_iterations", "lin_wall_s", "nh_wall_s", "speed_ratio", "cpu_ratio", "lin_peak_mb_max",
                    "nh_peak_mb_max", "lin_load"]
                   + [f"{t}_{n}_ratio" for n in LANDMARKS.values() for t in ("lin", "nh")]
                   + [f"lm_{n}_diff_mm" for n in LANDMARKS.values()] + ["failed"])


def picture(compare, surface, convergence, speed, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    failed_speed = [r for r in speed if r.get("failed")]
    compare, convergence, speed = ([r for r in rows if not r.get("failed")] for rows in (compare, convergence, speed))
    fig, axes = plt.subplots(2, 2, figsize=(14, 9.5))
    ax = axes[0, 0]
    cases = list(dict.fromkeys(r["case"] for r in compare))
    poissons = sorted({r["poisson"] for r in compare})
    width = 0.8 / max(1, len(poissons))
    for k, nu in enumerate(poissons):
        x = np.array([i for i, c in enumerate(cases) if any(r["case"] == c and r["poisson"] == nu for r in compare)])
        sel = [next(r for r in compare if r["case"] == cases[i] and r["poisson"] == nu) for i in x]
        ax.bar(x + k * width, [r["diff_rms_mm"] for r in sel], width, label=f"RMS, nu {nu:g}")
        ax.plot(x + k * width, [r["diff_p90_mm"] for r in sel], "k^", ms=5, label="p90" if k == 0 else None)
        ax.plot(x + k * width, [r["diff_max_mm"] for r in sel], "kv", ms=5, label="max" if k == 0 else None)
    ax.set_xticks(np.arange(len(cases)) + 0.4 - width / 2)
    ax.set_xticklabels([c.replace("_", "\n") for c in cases], fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("|u_neo-Hookean - u_linear|, mm")
    vox = sorted({r["voxel_mm"] for r in compare})
    ax.set_title(f"neo-Hookean against linear, free skin moving > {MOVING_MM:g} mm "
                 f"({', '.join(map(str, vox))} mm voxels)", fontsize=10)
    if compare:
        ax.legend(fontsize=8)
    ax.grid(True, axis="y", which="both", alpha=0.3)

    ax = axes[0, 1]
    if surface:
        names = [f"{r['case']}\nnu {r['poisson']:g}" for r in surface]
        x = np.arange(len(surface))
        ax.bar(x - 0.2, [r["vs_lin_rms_mm"] for r in surface], 0.4, label="vs linear reference")
        ax.bar(x + 0.2, [r["vs_nh_rms_mm"] for r in surface], 0.4, label="vs neo-Hookean reference")
        ax.set_xticks(x)
        ax.set_xticklabels(names, fontsize=7, rotation=40, ha="right")
        ax.set_ylabel("surface model error, RMS over the free skin (mm)")
        ax.legend(fontsize=8)
        ax.grid(True, axis="y", alpha=0.3)
    ax.set_title("the surface model (default simulate) against both references", fontsize=10)

    ax = axes[1, 0]
    pairs = [r for r in convergence if "next_voxel_mm" in r]
    if pairs:
        x = np.arange(len(pairs))
        ax.bar(x, [r["vs_next_rms_mm"] for r in pairs], 0.5, label="RMS")
        ax.plot(x, [r["vs_next_p90_mm"] for r in pairs], "k^", label="p90")
        ax.plot(x, [r["vs_next_max_mm"] for r in pairs], "kv", label="max")
        ax.set_xticks(x)
        ax.set_xticklabels([f"{r['voxel_mm']:g} vs {r['next_voxel_mm']:g} mm voxels" for r in pairs])
        ax.set_xlim(-1, len(pairs))
        ax.set_ylabel("skin displacement difference between grids (mm)")
        ax.legend(fontsize=8)
        ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.set_title("voxel convergence, neo-Hookean, lower jaw 8 mm (free skin)", fontsize=10)

    ax = axes[1, 1]
    if speed:
        for material, marker in (("linear", "o"), ("neo-hookean", "s")):
            for n, colour in ((1, "C0"), (2, "C1")):
                sel = [r for r in speed if r["material"] == material and r["ranks"] == n]
                if sel:
                    ax.plot([r["free_dofs"] for r in sel], [r["cpu_median_s"] for r in sel], marker, color=colour,
                            label=f"{material}, {n} rank(s)")
        for r in failed_speed:
            if r.get("free_dofs") and r.get("cpu_median_s"):
                ax.plot(r["free_dofs"], r["cpu_median_s"], "rx", ms=10, label=f"{r['material']}: failed (time spent)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("free DOFs")
        ax.set_ylabel("CPU seconds, all ranks (median of runs)")
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    ax.set_title("speed, lower jaw 8 mm (shared 2-core machine)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def grid_ranks(text):
    """'3:2' -> (3.0, 2): a voxel size in mm and a number of ranks."""
    try:
        h, n = text.split(":")
        return float(h), int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: not MM:RANKS (e.g. 3:2)") from None


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m facepetsc.bench.volume_nonlinear", description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, help="model.h5 of the shipped head CT (run/demo writes one)")
    p.add_argument("--out", required=True, help="an existing folder for the results, CSV and PNG")
    p.add_argument("--parts", nargs="+", default=["compare"], choices=PARTS)
    p.add_argument("--voxel-mm", type=float, default=2.0, help="compare part's voxel size")
    p.add_argument("--poisson", type=float, nargs="+", default=[0.45, 0.49], help="compare part's Poisson ratios")
    p.add_argument("--cases", nargs="+", default=DEFAULT_CASES, choices=list(CASES))
    p.add_argument("--ranks", type=int, default=2)
    p.add_argument("--conv-sizes", type=float, nargs="+", default=[3.0, 2.0, 1.5])
    p.add_argument("--conv-poisson", type=float, default=0.45)
    p.add_argument("--speed-mm", type=float, default=2.0)
    p.add_argument("--scaling", type=grid_ranks, nargs="*", default=[(3.0, 1), (3.0, 2), (2.0, 1)],
                   metavar="MM:RANKS", help="speed part: one job of each material per voxel size and ranks")
    p.add_argument("--repeat", type=int, default=3, help="speed part: interleaved runs of each job")
    p.add_argument("--newton-mm", type=float, default=4.0, help="newton part's voxel size")
    p.add_argument("--newton-cases", nargs="+", default=["mandible_8mm"], choices=list(CASES))
    p.add_argument("--newton-variants", nargs="+", default=list(NEWTON_VARIANTS), choices=list(NEWTON_VARIANTS),
                   help="newton part: option sets (NEWTON_VARIANTS) of the neo-Hookean job")
    p.add_argument("--reuse", action="store_true", help="read the jobs already in --out instead of running them")
    p.add_argument("--tables-only", action="store_true",
                   help="with --reuse: tables and picture of the jobs in --out only; a missing job is a 'not run' row")
    p.add_argument("--png", help="the picture (default --out/volume_nonlinear.png)")
    args = p.parse_args(argv)
    if not os.path.isdir(args.out):
        p.error(f"--out {args.out}: no such folder")
    if not os.path.isfile(args.model):
        p.error(f"--model {args.model}: no such file")
    if args.tables_only and not args.reuse:
        p.error("--tables-only reads the jobs in --out: give --reuse too")
    global TABLES_ONLY
    TABLES_ONLY = args.tables_only
    compare = surface = convergence = speed = newton = []
    try:
        if "compare" in args.parts or "surface" in args.parts:
            compare, refs = part_compare(args.model, args.out, args.cases, args.poisson, args.voxel_mm, args.ranks,
                                         args.reuse)
            table(compare, os.path.join(args.out, "volume_nonlinear.csv"),
                  f"neo-Hookean against linear, {args.voxel_mm:g} mm voxels, {args.ranks} ranks", COMPARE_COLUMNS)
        if "surface" in args.parts:
            surface = part_surface(args.model, args.out, refs, args.voxel_mm, args.ranks, args.reuse)
            table(surface, os.path.join(args.out, "volume_nonlinear_surface.csv"),
                  "the surface model against the linear and neo-Hookean references")
        if "convergence" in args.parts:
            convergence = part_convergence(args.model, args.out, sorted(args.conv_sizes, reverse=True),
                                           args.conv_poisson, args.ranks, args.reuse)
            table(convergence, os.path.join(args.out, "volume_nonlinear_convergence.csv"),
                  "voxel convergence of the neo-Hookean model, lower jaw 8 mm")
        if "speed" in args.parts:
            speed = part_speed(args.model, args.out, args.speed_mm, args.conv_poisson, args.ranks, args.repeat,
                               args.scaling, args.reuse)
            table(speed, os.path.join(args.out, "volume_nonlinear_speed.csv"),
                  f"speed, lower jaw 8 mm, medians of {args.repeat}")
        if "newton" in args.parts:
            newton = part_newton(args.model, args.out, args.newton_cases, args.newton_variants, args.newton_mm,
                                 args.conv_poisson, args.ranks, args.reuse)
            table(newton, os.path.join(args.out, "volume_nonlinear_newton.csv"),
                  f"Newton options, {args.newton_mm:g} mm voxels, {args.ranks} rank(s)")
    except (RuntimeError, subprocess.SubprocessError) as exc:     # a plan could not be written
        p.exit(2, f"{p.prog}: error: {error_line(str(exc))}\n")
    picture(compare, surface, convergence, speed, args.png or os.path.join(args.out, "volume_nonlinear.png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
