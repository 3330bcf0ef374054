"""Calibrate the tissue spring model against the volumetric reference (issue 10).

The surface model's free parameters, k_c (`force_scale`) and the transverse
ratio tau, are fitted on one shipped-CT plan (the 8 mm lower-jaw advance) by
the RMS over the free skin of (surface - volume) displacement, then checked
on the other CT plan (5 mm upper-jaw advance) and on the phantom. Prints
tables, writes CSV and a PNG (RMS against k_c per tau and plan).

    source run/env.sh
    facepetsc bench calibrate-springs                 # volume references at 2 mm (cached), the fit, checks
    facepetsc bench calibrate-springs --voxel-mm 3    # a coarser, faster reference

The references are `facepetsc simulate --model volume` jobs (two ranks, their
own processes), cached in --out; the surface runs are in-process scenes on
the same model, one rank, so the skin vertices are the same and the
difference is taken vertex by vertex over the reference's `free/vertex`.
Tissue on teeth is tied the same way in both (bonded: no sliding) unless
--teeth slip.
"""
import argparse
import csv
import os
import subprocess
import time

import numpy as np

from facepetsc.preprocess.defaults import default_params
from facepetsc.preprocess.phantom import Phantom, write_phantom
from facepetsc.preprocess.pipeline import run_pipeline, write_model
from facepetsc.results import ResultFile
from facepetsc.schema import read_model
from facepetsc.solvers.plan import load_plan, parse_plan
from facepetsc.solvers.scene import Scene

from .preprocess import CTHEAD

PLANS_DIR = os.path.join(os.path.dirname(__file__), "..", "run", "plans")
FIT, CHECKS = "cthead_mandible_8mm", ("cthead_maxilla_5mm", "phantom_mandible_8mm")
FORCE_SCALES = (1e-6, 2e-6, 5e-6, 1e-5, 2e-5, 5e-5, 1e-4, 1e-3)
TRANSVERSE = (0.1, 0.35, 1.0)


def models(out, budget):
    """The shipped CT and the phantom preprocessed at `budget` triangles (cached)."""
    paths = {"cthead": os.path.join(out, f"cthead_{budget}.h5"), "phantom": os.path.join(out, f"phantom_{budget}.h5")}
    if not os.path.exists(paths["cthead"]):
        model, info = run_pipeline(CTHEAD, default_params(triangles=budget, intensity_offset=-1024.0))
        write_model(paths["cthead"], model, info)
    if not os.path.exists(paths["phantom"]):
        ct = os.path.join(out, "phantom_ct.npz")
        if not os.path.exists(ct):
            write_phantom(ct, Phantom((60, 120, 120)))
        model, info = run_pipeline(ct, default_params(triangles=min(budget, 2500)))
        write_model(paths["phantom"], model, info)
    return paths


def reference(out, model, tag, voxel_mm, teeth):
    """The volume result of a plan (run once, then read from the cache)."""
    path = os.path.join(out, f"volume_{tag}_{voxel_mm:g}mm_{teeth}.h5")
    wall = None
    if not os.path.exists(path):
        cmd = ["mpirun", "-n", "2", "facepetsc", "simulate", model, "--plan", os.path.join(PLANS_DIR, f"{tag}.toml"),
               "--model", "volume", "--voxel-mm", str(voxel_mm), "--teeth", teeth, "--out", path, "--overwrite"]
        t0 = time.perf_counter()
        # Python's copy of the environment: this process's C environment holds the MPI
        # singleton's variables once petsc4py is initialised, and a child mpirun then fails
        proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
        wall = time.perf_counter() - t0
    with ResultFile(path) as r:
        step = r.step()
        return {"displacement": step["displacement"], "free": np.asarray(r.free, bool),
                "wall_s": wall if wall is not None else float(r.attrs.get("total_s", np.nan))}


def surface(model, plan_text, kc, tau, sliding):
    """One in-process surface run: (skin displacement (nv, 3), FEM seconds, CG iterations)."""
    text = plan_text + f"\nforce_scale = {kc}\ntransverse_ratio = {tau}\nsliding_teeth = {str(sliding).lower()}\n"
    plan = parse_plan(text)
    scene = Scene(model, plan)
    d = np.zeros((scene.dofmap.ndof, 3))
    skull, factor, fem_s = scene.skull0.copy(), None, 0.0
    for k in range(1, plan.loading["steps"] + 1):
        d, skull, factor, info = scene.run_step(k, d, skull, factor)
        fem_s += info["assemble_s"] + info["solve_s"]
    scene.close()
    return d[0:3 * scene.dofmap.nv:3], fem_s, int(np.sum(info["ksp_iterations"]))


def tissue_plan(tag):
    """The example plan's text with the tissue model and without its own k_c/tau keys."""
    load_plan(os.path.join(PLANS_DIR, f"{tag}.toml"))        # refuses a broken plan with its own message
    lines = open(os.path.join(PLANS_DIR, f"{tag}.toml")).read().splitlines()
    keep = [ln for ln in lines if not ln.strip().startswith(("spring_model", "force_scale", "transverse_ratio",
                                                              "sliding_teeth"))]
    text = "\n".join(keep)
    return text.replace("[loading]", '[loading]\nspring_model = "tissue"')


def rms(a, b, mask):
    d = np.linalg.norm(a - b, axis=1)[mask]
    return float(np.sqrt(np.mean(d ** 2))), float(d.max())


def run_calibrate(args: argparse.Namespace) -> int:
    os.makedirs(args.out, exist_ok=True)
    paths = models(args.out, args.triangles)
    sliding = args.teeth == "slip"
    rows = []
    refs = {}
    for tag in (FIT,) + CHECKS:
        scene = "phantom" if tag.startswith("phantom") else "cthead"
        t0 = time.perf_counter()
        refs[tag] = reference(args.out, paths[scene], tag, args.voxel_mm, args.teeth)
        print(f"# reference {tag}: {args.voxel_mm:g} mm voxels, {refs[tag]['free'].sum()} free skin vertices "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
        model = read_model(paths[scene])
        text = tissue_plan(tag)
        for tau in TRANSVERSE:
            for kc in FORCE_SCALES:
                d, fem_s, its = surface(model, text, kc, tau, sliding)
                err, worst = rms(d, refs[tag]["displacement"], refs[tag]["free"])
                rows.append({"plan": tag, "force_scale": kc, "transverse_ratio": tau, "rms_mm": err, "max_mm": worst,
                             "fem_s": fem_s, "cg_iterations": its, "volume_s": refs[tag]["wall_s"]})
                print("  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in rows[-1].items()),
                      flush=True)
    fit = [r for r in rows if r["plan"] == FIT]
    best = min(fit, key=lambda r: r["rms_mm"])
    print(f"\n## best fit on {FIT}: force_scale = {best['force_scale']:g}, transverse_ratio = "
          f"{best['transverse_ratio']:g}: {best['rms_mm']:.3f} mm RMS over the free skin")
    for tag in CHECKS:
        same = [r for r in rows if r["plan"] == tag and r["force_scale"] == best["force_scale"]
                and r["transverse_ratio"] == best["transverse_ratio"]][0]
        own = min((r for r in rows if r["plan"] == tag), key=lambda r: r["rms_mm"])
        print(f"   check {tag}: {same['rms_mm']:.3f} mm RMS with the fit (its own best {own['rms_mm']:.3f} mm at "
              f"force_scale {own['force_scale']:g}, tau {own['transverse_ratio']:g}); surface {same['fem_s']:.3f} s "
              f"against volume {same['volume_s']:.0f} s")
    path = os.path.join(args.out, "calibrate_springs.csv")
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"# wrote {path}")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tags = (FIT,) + CHECKS
    fig, axes = plt.subplots(1, len(tags), figsize=(4.5 * len(tags), 3.8), sharey=True)
    for ax, tag in zip(axes, tags):
        for tau in TRANSVERSE:
            sel = [r for r in rows if r["plan"] == tag and r["transverse_ratio"] == tau]
            ax.semilogx([r["force_scale"] for r in sel], [r["rms_mm"] for r in sel], "o-", label=f"tau = {tau:g}")
        ax.axvline(best["force_scale"], color="0.6", lw=0.8, ls="--")
        ax.set_title(f"{tag} ({'fit' if tag == FIT else 'check'})", fontsize=9)
        ax.set_xlabel("force_scale k_c")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"RMS surface - volume ({args.voxel_mm:g} mm), free skin [mm]")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    png = os.path.join(args.out, "calibrate_springs.png")
    fig.savefig(png, dpi=110)
    print(f"# wrote {png}")
    return 0
