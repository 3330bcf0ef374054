"""Calibrate the tissue spring model against the volumetric reference (issue 10).

The surface model's free parameters, k_c (`force_scale`), the transverse
ratio tau and the share of the stiffness on rays through the tissue
(`ray_share`, solvers/surface/tissue_rays.py), are fitted on one shipped-CT plan (the
8 mm lower-jaw advance) by the RMS over the free skin of (surface - volume)
displacement, then checked on the other CT plan (5 mm upper-jaw advance) and
on the phantom. Prints tables, writes CSV and a PNG (RMS against k_c per
ray_share at the fitted tau, per plan).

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

from facepetsc.errors import NumericalError
from facepetsc.preprocess.defaults import default_params
from facepetsc.preprocess.phantom import Phantom, write_phantom
from facepetsc.preprocess.pipeline import run_pipeline, write_model
from facepetsc.results import ResultFile
from facepetsc.schema import read_model
from facepetsc.solvers.plan import (
    DEFAULT_FORCE_SCALE,
    DEFAULT_RAY_SHARE,
    DEFAULT_TRANSVERSE_RATIO,
    load_plan,
    parse_plan,
)
from facepetsc.solvers.surface.scene import Scene

from .preprocess import CTHEAD

PLANS_DIR = os.path.join(os.path.dirname(__file__), "..", "run", "plans")
FIT, CHECKS = "cthead_mandible_8mm", ("cthead_maxilla_5mm", "phantom_mandible_8mm")
FORCE_SCALES = (1e-5, 2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3)
TRANSVERSE = (0.1, 0.35, 1.0)
RAY_SHARES = (0.0, 0.5, 0.75, 1.0)
SOFTEST_WITHIN_MM = 0.05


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


def surface(model, plan_text, kc, tau, sliding, ray_share):
    """One in-process surface run: (skin displacement (nv, 3), FEM seconds, CG iterations)."""
    text = plan_text + (f"\nforce_scale = {kc}\ntransverse_ratio = {tau}\nsliding_teeth = {str(sliding).lower()}\n"
                        f"ray_share = {ray_share}\n")
    scene = Scene(model, parse_plan(text))
    steps = list(scene.steps())
    scene.close()
    fem_s = sum(step.info["assemble_s"] + step.info["solve_s"] for step in steps)
    return steps[-1].skin_displacement, fem_s, int(np.sum(steps[-1].info["ksp_iterations"]))


def tissue_plan(tag):
    """The example plan's text with the tissue model and without its own k_c/tau keys."""
    load_plan(os.path.join(PLANS_DIR, f"{tag}.toml"))        # refuses a broken plan with its own message
    lines = open(os.path.join(PLANS_DIR, f"{tag}.toml")).read().splitlines()
    keep = [ln for ln in lines if not ln.strip().startswith(("spring_model", "force_scale", "transverse_ratio",
                                                              "sliding_teeth", "ray_share"))]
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
        for share in RAY_SHARES:
            for tau in TRANSVERSE:
                for kc in FORCE_SCALES:
                    try:
                        d, fem_s, its = surface(model, text, kc, tau, sliding, share)
                        err, worst = rms(d, refs[tag]["displacement"], refs[tag]["free"])
                    except NumericalError as exc:  # recorded, not fitted: one corner must not end the grid
                        print(f"# {tag} ray_share {share:g} tau {tau:g} k_c {kc:g}: {exc}", flush=True)
                        d, fem_s, its, err, worst = None, np.nan, -1, np.nan, np.nan
                    rows.append({"plan": tag, "ray_share": share, "force_scale": kc, "transverse_ratio": tau,
                                 "rms_mm": err, "max_mm": worst, "fem_s": fem_s, "cg_iterations": its,
                                 "volume_s": refs[tag]["wall_s"]})
                    print("  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                    for k, v in rows[-1].items()), flush=True)
    fit = [r for r in rows if r["plan"] == FIT]
    key = ("ray_share", "force_scale", "transverse_ratio")
    fit = [r for r in fit if np.isfinite(r["rms_mm"])]
    best = min(fit, key=lambda r: r["rms_mm"])
    # the default: the softest k_c within SOFTEST_WITHIN_MM of the fit's minimum (the surface keeps its weight)
    chosen = min((r for r in fit if r["rms_mm"] <= best["rms_mm"] + SOFTEST_WITHIN_MM),
                 key=lambda r: (r["force_scale"], r["rms_mm"]))
    shipped = [r for r in fit if (r["ray_share"], r["force_scale"], r["transverse_ratio"])
               == (DEFAULT_RAY_SHARE, DEFAULT_FORCE_SCALE["tissue"], DEFAULT_TRANSVERSE_RATIO)]
    picks = [("best fit", best), (f"softest within {SOFTEST_WITHIN_MM:g} mm", chosen)]
    picks += [("the shipped default (solvers/plan.py)", shipped[0])] if shipped else []
    for label, pick in picks:
        print(f"\n## {label} on {FIT}: " + ", ".join(f"{k} = {pick[k]:g}" for k in key)
              + f": {pick['rms_mm']:.3f} mm RMS over the free skin")
        for tag in CHECKS:
            same = [r for r in rows if r["plan"] == tag and all(r[k] == pick[k] for k in key)][0]
            own = min((r for r in rows if r["plan"] == tag and np.isfinite(r["rms_mm"])), key=lambda r: r["rms_mm"])
            print(f"   check {tag}: {same['rms_mm']:.3f} mm RMS with it (its own best {own['rms_mm']:.3f} mm at "
                  + ", ".join(f"{k} {own[k]:g}" for k in key) + f"); surface {same['fem_s']:.3f} s against volume "
                  f"{same['volume_s']:.0f} s")
    path = os.path.join(args.out, "calibrate_springs.csv")
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"# wrote {path}")
    png = os.path.join(args.out, "calibrate_springs.png")
    plot(rows, chosen, args.voxel_mm, png)
    print(f"# wrote {png}")
    return 0


OFF_SCALE_MM = 3.0   # the picture's RMS axis ends here; larger values are marked at its top with their figure


def plot(rows, chosen, voxel_mm, png):
    """RMS against k_c per ray_share at the chosen tau, one panel per plan (dashed: the shipped
    default k_c; dotted: the rule's pick if it differs); values beyond OFF_SCALE_MM at the top, labelled."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tags = (FIT,) + CHECKS
    fig, axes = plt.subplots(1, len(tags), figsize=(4.5 * len(tags), 3.8), sharey=True)
    for ax, tag in zip(axes, tags):
        for share in RAY_SHARES:
            sel = [r for r in rows if r["plan"] == tag and r["ray_share"] == share
                   and r["transverse_ratio"] == chosen["transverse_ratio"]]
            kc = np.array([r["force_scale"] for r in sel])
            err = np.array([r["rms_mm"] for r in sel])
            line, = ax.semilogx(kc, np.minimum(err, OFF_SCALE_MM), "o-", label=f"ray_share {share:g}")
            for k, e in zip(kc, err):
                if e > OFF_SCALE_MM:
                    ax.annotate(f"{e:.1f}", (k, OFF_SCALE_MM), textcoords="offset points", xytext=(-4, -12),
                                ha="right", fontsize=7, color=line.get_color())
        ax.axvline(DEFAULT_FORCE_SCALE["tissue"], color="0.4", lw=0.8, ls="--")   # the shipped default
        if chosen["force_scale"] != DEFAULT_FORCE_SCALE["tissue"]:
            ax.axvline(chosen["force_scale"], color="0.6", lw=0.8, ls=":")         # the rule's pick
        ax.axhline(1.0, color="0.8", lw=0.8)
        ax.set_ylim(0.0, OFF_SCALE_MM * 1.02)
        ax.set_title(f"{tag} ({'fit' if tag == FIT else 'check'})", fontsize=9)
        ax.set_xlabel("force_scale k_c")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"RMS surface - volume ({voxel_mm:g} mm), free skin [mm]\n"
                       f"(tau = {chosen['transverse_ratio']:g}; larger than {OFF_SCALE_MM:g}: at the top)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
