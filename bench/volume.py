"""The volumetric reference: voxel-size convergence, sensitivity, solvers and
speed, and the surface model measured against it (docs/benchmarks.md,
docs/surgery.md). Every run is a `facepetsc simulate` job under mpirun (its
own process: its own peak memory); prints tables, writes CSV and PNG.

    source run/env.sh
    facepetsc bench volume                          # everything (~30 min on 2 cores)
    facepetsc bench volume --parts convergence speed

Differences are over the free skin (the surface model's `free/vertex` of the
mesh compared): RMS, 90th percentile and max of |d_A - d_B| per vertex. The
volume field is interpolated at any mesh's vertices from `/volume` of its
result (solvers/volume/scene.py, interpolate_nodes).
"""
import json
import os
import re
import shutil
import subprocess
import time

import h5py
import numpy as np

from facepetsc.ct_frame import CTFrame
from facepetsc.results import ResultFile
from facepetsc.solvers.volume.scene import interpolate_nodes

from .tables import write_rows as emit

CT = os.environ.get("FACEPETSC_CT", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data",
                                                 "cthead.npz"))
PLANS = {"cthead_mandible_8mm": "cthead", "cthead_maxilla_5mm": "cthead", "phantom_mandible_8mm": "phantom"}
BUDGETS = (2500, 7000, 39000)
SPRING_MODELS = ("tissue", "coupled", "paper")
TEETH_RAW = 2800      # cthead raw intensity above which bone is enamel/dentine (HU ~1780; docs/surgery.md)
LIP_Z = (158.0, 172.0)   # cthead: the lower lip's band (the mouth slit at ~156 mm, 6 mm above it counted too)


def sh(cmd, ranks=1, env=None):
    """Run a facepetsc command (under mpirun for ranks > 1); returns wall seconds."""
    full = (["mpirun", "-n", str(ranks)] if ranks > 1 else []) + cmd
    t0 = time.perf_counter()
    # Python's copy of the environment: the C one of this process holds the MPI
    # singleton's variables once petsc4py is initialised, and a child mpirun then fails
    proc = subprocess.run(full, capture_output=True, text=True, env=dict(os.environ) if env is None else env)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(full)} failed:\n{proc.stderr[-2000:]}")
    return time.perf_counter() - t0


REUSE = False   # --reuse: results already on disk are read, not run again (tables and pictures only)


def volume_run(model, plan, out, ranks=2, petsc=(), **options):
    """One volume job; returns its figures."""
    cmd = ["facepetsc", "simulate", model, "--plan", plan, "--model", "volume", "--out", out, "--overwrite"]
    for key, value in options.items():
        cmd += [f"--{key.replace('_', '-')}", str(value)]
    load = os.getloadavg()[0]
    wall = float("nan") if REUSE and os.path.exists(out) else sh(cmd + list(petsc), ranks)
    with h5py.File(out) as h5:
        a = h5.attrs
        step = h5["steps/0001"].attrs
        row = {"wall_s": wall, "total_s": float(a["total_s"]), "scene_s": float(a["scene_s"]),
               "assemble_s": float(step["assemble_s"]), "pc_setup_s": float(step["pc_setup_s"]),
               "solve_s": float(step["solve_s"]), "iterations": int(step["ksp_iterations"]),
               "free_dofs": int(a["free_dofs"]), "elements": int(a["elements"]),
               "peak_mb_max": float(np.max(a["peak_rss_mb"])), "peak_mb_sum": float(np.sum(a["peak_rss_mb"])),
               "ranks": ranks, "load": load}
    return row


def volume_field(path):
    """Everything needed to interpolate a volume result at other points."""
    with h5py.File(path) as h5:
        g = h5["volume"]
        frame = CTFrame.__new__(CTFrame)
        frame.rotation, frame.translation = g.attrs["rotation"], g.attrs["translation_mm"]
        return {"u": g["displacement"][()].astype(float), "carries": g["carries"][()].astype(bool),
                "lo": g.attrs["origin_mm"], "h": float(g.attrs["voxel_mm"]), "frame": frame}


def at_points(field, points):
    return interpolate_nodes(field["u"], field["carries"], field["lo"], field["h"], field["frame"], points)[0]


def skin_of(path):
    with ResultFile(path) as r:
        step = r.step()
        return r.initial_skin, step["displacement"], r.free


def difference(a, b, mask):
    d = np.linalg.norm(a - b, axis=1)[mask]
    return {"rms_mm": float(np.sqrt(np.mean(d ** 2))), "p90_mm": float(np.percentile(d, 90)),
            "max_mm": float(d.max())}


def prepare(out):
    """The models: the shipped CT at the three triangle budgets (+ one with teeth flags), the phantom."""
    models = {}
    for budget in BUDGETS:
        path = os.path.join(out, f"cthead_{budget}.h5")
        if not os.path.exists(path):
            sh(["facepetsc", "preprocess", CT, "--intensity-offset", "-1024", "--triangles", str(budget),
                "--out", path])
        models[("cthead", budget)] = path
    ph = os.path.join(out, "phantom.npz")
    if not os.path.exists(ph):
        sh(["facepetsc", "phantom", "--out", ph])
    for budget in BUDGETS:
        path = os.path.join(out, f"phantom_{budget}.h5")
        if not os.path.exists(path):
            sh(["facepetsc", "preprocess", ph, "--triangles", str(budget), "--out", path])
        models[("phantom", budget)] = path
    teeth = os.path.join(out, "cthead_7000_teeth.h5")
    if not os.path.exists(teeth):
        shutil.copy(models[("cthead", 7000)], teeth)
        with h5py.File(teeth, "a") as h5:
            if "bone/teeth" not in h5:
                raw = np.load(CT)["volume"]
                k, j, i = np.nonzero(raw > TEETH_RAW)
                sp = h5.attrs["spacing_mm"]
                pts = np.stack([i * sp[2], j * sp[1], k * sp[0]], axis=1).astype(float)
                h5.create_dataset("bone/vertices", data=pts).attrs.update(
                    {"units": "mm", "description": f"bench: CT voxels brighter than raw {TEETH_RAW} (teeth)"})
                h5.create_dataset("bone/teeth", data=np.ones(len(pts), np.uint8)).attrs.update(
                    {"units": "1", "description": "bench: all of these are teeth"})
    models["teeth"] = teeth
    return models


def part_convergence(out, models, plan, sizes):
    rows, paths = [], {}
    for h in sizes:
        path = os.path.join(out, f"vol_{h:g}mm.h5")
        row = volume_run(models[("cthead", 7000)], plan, path, voxel_mm=h)
        rows.append({"voxel_mm": h, **row})
        paths[h] = path
    # the skin displacement from each stored field (one interpolation rule for all)
    skin, _, free = skin_of(paths[min(sizes)])
    lips = free & (skin[:, 2] >= LIP_Z[0] - 6.0) & (skin[:, 2] <= LIP_Z[1])
    field = {h: at_points(volume_field(p), skin) for h, p in paths.items()}
    finest = field[min(sizes)]
    ref2 = field.get(2.0)
    for row in rows:
        d = field[row["voxel_mm"]]
        row.update({f"vs_finest_off_lips_{k}": v for k, v in difference(d, finest, free & ~lips).items()})
        row.update({f"vs_finest_{k}": v for k, v in difference(d, finest, free).items()})
        if ref2 is not None:
            row.update({f"vs_2mm_{k}": v for k, v in difference(d, ref2, free).items()})
    emit(rows, os.path.join(out, "convergence.csv"), "voxel-size convergence, 8 mm mandible, 2 ranks")
    return rows, paths


def part_sensitivity(out, models, plan, base):
    variants = [("poisson 0.40", {"poisson": 0.40}, ()), ("poisson 0.49", {"poisson": 0.49}, ()),
                ("homogeneous moduli", {"moduli": "homogeneous"}, ()),
                ("margin 10 mm", {"margin_mm": 10}, ()), ("margin 40 mm", {"margin_mm": 40}, ()),
                ("cut faces free", {"cut": "free"}, ()),
                ("rtol 1e-4", {}, ("-ksp_rtol", "1e-4")), ("rtol 1e-8", {}, ("-ksp_rtol", "1e-8"))]
    skin, _, free = skin_of(base)
    d0 = at_points(volume_field(base), skin)
    lips = free & (skin[:, 2] >= LIP_Z[0] - 6.0) & (skin[:, 2] <= LIP_Z[1])
    rows = []
    for name, options, petsc in variants:
        path = os.path.join(out, f"sens_{name.replace(' ', '_')}.h5")
        row = volume_run(models[("cthead", 7000)], plan, path, petsc=petsc, voxel_mm=2.0, **options)
        d = at_points(volume_field(path), skin)
        rows.append({"variant": name, **difference(d, d0, free),
                     **{f"lips_{k}": v for k, v in difference(d, d0, lips).items()},
                     "iterations": row["iterations"], "total_s": row["total_s"]})
    # slip needs teeth: the model copy with the CT's brightest bone flagged as teeth
    bonded = os.path.join(out, "sens_teeth_bonded.h5")
    volume_run(models["teeth"], plan, bonded, voxel_mm=2.0)
    slip = os.path.join(out, "sens_teeth_slip.h5")
    row = volume_run(models["teeth"], plan, slip, voxel_mm=2.0, teeth="slip")
    db, ds = at_points(volume_field(bonded), skin), at_points(volume_field(slip), skin)
    rows.append({"variant": "teeth slip (vs bonded)", **difference(ds, db, free),
                 **{f"lips_{k}": v for k, v in difference(ds, db, lips).items()},
                 "iterations": row["iterations"], "total_s": row["total_s"]})
    emit(rows, os.path.join(out, "sensitivity.csv"), "sensitivity of the 2 mm reference (vs its default)")
    return rows


def part_speed(out, models, plan, repeat, voxel_mm=2.0):
    """GAMG as shipped (unsmoothed aggregates, rtol 3e-5) against smoothed aggregation at rtol 1e-4
    (the default before) and geometric MG (DMDA grid layout), 1 and 2 ranks: speed against the
    skin's error from a tight solve (rtol 1e-8), over the free skin."""
    mg = ("-pc_type", "mg", "-pc_mg_levels", "4", "-pc_mg_galerkin", "both", "-mg_levels_ksp_type", "chebyshev",
          "-mg_levels_pc_type", "jacobi", "-mg_coarse_pc_type", "gamg", "-ksp_rtol", "1e-4")
    smoothed = ("-pc_gamg_agg_nsmooths", "1", "-ksp_rtol", "1e-4")
    configs = [("gamg", 2, ()), ("gamg smoothed", 2, smoothed), ("mg", 2, mg), ("gamg", 1, ())]
    model = models[("cthead", 7000)]
    tight = os.path.join(out, f"speed_tight_{voxel_mm:g}mm.h5")
    volume_run(model, plan, tight, 2, ("-ksp_rtol", "1e-8"), voxel_mm=voxel_mm)
    skin, _, free = skin_of(tight)
    reference = at_points(volume_field(tight), skin)
    rows = []
    for _ in range(repeat):       # interleaved, so that the load of the shared machine hits all alike
        for name, ranks, petsc in configs:
            path = os.path.join(out, f"speed_{name.replace(' ', '_')}_{ranks}_{voxel_mm:g}mm_{_}.h5")
            row = volume_run(model, plan, path, ranks, petsc, voxel_mm=voxel_mm)
            error = difference(at_points(volume_field(path), skin), reference, free)
            rows.append({"solver": name, "voxel_mm": voxel_mm, **row,
                         **{f"vs_rtol1e-8_{k}": v for k, v in error.items()}})
    medians = []
    for name, ranks, _ in configs:
        sel = [r for r in rows if r["solver"] == name and r["ranks"] == ranks]
        med = {k: float(np.median([r[k] for r in sel])) for k in sel[0] if isinstance(sel[0][k], (int, float))}
        spread = {f"{k}_{f.__name__}": float(f([r[k] for r in sel])) for k in ("wall_s", "total_s")
                  for f in (np.min, np.max)}
        medians.append({"solver": name, **med, **spread, "runs": len(sel)})
    emit(medians, os.path.join(out, f"speed_{voxel_mm:g}mm.csv"), f"{voxel_mm:g} mm reference, medians of {repeat}")
    return medians


def surface_runs(out, model, plan_path, scene, tag, field, budget):
    rows = []
    text = open(plan_path).read()
    cases = [(spring, 20.0, 1) for spring in SPRING_MODELS]
    if budget == 7000:
        cases += [("tissue", 10.0, 1), ("tissue", 40.0, 1), ("tissue", 20.0, 4), ("paper", 20.0, 4)]
    for spring, margin, steps in cases:
        plan = os.path.join(out, f"plan_{tag}_{spring}_{margin:g}_{steps}.toml")
        t = re.sub(r'spring_model\s*=\s*"[^"]*"', f'spring_model = "{spring}"', text)
        t = re.sub(r"margin_mm\s*=\s*[0-9.]+", f"margin_mm = {margin}", t)
        t = re.sub(r"(?m)^steps\s*=\s*\d+", f"steps = {steps}", t)
        if f'spring_model = "{spring}"' not in t or f"steps = {steps}" not in t:
            raise RuntimeError(f"{plan_path}: cannot set spring_model/steps (needs [loading] with both)")
        with open(plan, "w") as f:
            f.write(t)
        res = os.path.join(out, f"surf_{tag}_{budget}_{spring}_{margin:g}_{steps}.h5")
        wall = float("nan") if REUSE and os.path.exists(res) else sh(
            ["facepetsc", "simulate", model, "--plan", plan, "--out", res, "--overwrite"], ranks=2)
        skin, d, free = skin_of(res)
        with h5py.File(res) as h5:
            total = float(h5.attrs["total_s"])
        ref = at_points(field, skin)
        rows.append({"plan": tag, "triangles": budget, "spring_model": spring, "margin_mm": margin, "steps": steps,
                     **difference(d, ref, free), "total_s": total, "wall_s": wall, "free_vertices": int(free.sum())})
    return rows


def part_surface(out, models):
    rows = []
    for tag, scene in PLANS.items():
        plan = os.path.join(os.path.dirname(__file__), "..", "run", "plans", f"{tag}.toml")
        ref = os.path.join(out, f"ref_{tag}.h5")
        volume_run(models[(scene, 7000)], plan, ref, voxel_mm=2.0)
        field = volume_field(ref)
        for budget in BUDGETS:
            rows += surface_runs(out, models[(scene, budget)], plan, scene, tag, field, budget)
    emit(rows, os.path.join(out, "surface_vs_volume.csv"), "surface model against the 2 mm volume reference")
    return rows


def pictures(out, conv, surf, base):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    if conv:
        h = [r["voxel_mm"] for r in conv[:-1]]
        for key, label in (("vs_finest_rms_mm", "RMS, free skin"), ("vs_finest_p90_mm", "p90, free skin"),
                           ("vs_finest_off_lips_rms_mm", "RMS, off the lips"),
                           ("vs_finest_off_lips_p90_mm", "p90, off the lips")):
            axes[0].loglog(h, [r[key] for r in conv[:-1]], "o-", label=label)
        axes[0].set_xlabel("voxel size (mm)")
        axes[0].set_ylabel(f"skin displacement vs {conv[-1]['voxel_mm']:g} mm (mm)")
        axes[0].set_title("voxel-size convergence (free skin)")
        axes[0].legend()
        axes[0].grid(True, which="both", alpha=0.3)
    for ax, rows, part in ((axes[0], conv, "convergence"), (axes[1], surf, "surface")):
        if not rows:          # the part did not run: say so rather than draw an empty frame
            ax.axis("off")
            ax.text(0.5, 0.5, f"--parts {part} not run", ha="center", va="center", transform=ax.transAxes)
    if surf:
        for tag, marker in zip(PLANS, "os^"):
            for spring, colour in (("tissue", "C2"), ("coupled", "C0"), ("paper", "C3")):
                sel = [r for r in surf if r["plan"] == tag and r["spring_model"] == spring]
                axes[1].scatter([r["total_s"] for r in sel], [r["rms_mm"] for r in sel], marker=marker,
                                color=colour, label=f"{tag} {spring}")
        axes[1].set_xscale("log")
        axes[1].set_xlabel("surface model wall time (s, 2 ranks)")
        axes[1].set_ylabel("RMS error vs volume reference (mm)")
        axes[1].set_title("speed against error (free skin)")
        axes[1].legend(fontsize=7)
        axes[1].grid(True, alpha=0.3)
    with h5py.File(base) as h5:
        u = h5["volume/displacement"][()]
        labels = h5["volume/labels"][()]
        lo, hv = h5["volume"].attrs["origin_mm"], float(h5["volume"].attrs["voxel_mm"])
    mid = int(np.clip(round((128.0 - lo[0]) / hv), 0, u.shape[2] - 1))    # the shipped CT's midline, x = 128 mm
    mag = np.linalg.norm(u[:, :, mid], axis=-1)
    tissue = np.isin(labels[:, :, min(mid, labels.shape[2] - 1)], [2, 3, 4, 5])
    tissue_nodes = np.zeros(mag.shape, bool)
    tissue_nodes[:-1, :-1] |= tissue
    tissue_nodes[1:, 1:] |= tissue
    bone = labels[:, :, min(mid, labels.shape[2] - 1)] == 6
    extent = [lo[1], lo[1] + hv * (u.shape[1] - 1), lo[2] + hv * (u.shape[0] - 1), lo[2]]
    im = axes[2].imshow(np.where(tissue_nodes, mag, np.nan), extent=extent, cmap="viridis")
    axes[2].contour(np.linspace(extent[0], extent[1], bone.shape[1]), np.linspace(extent[3], extent[2], bone.shape[0]),
                    bone.astype(float), levels=[0.5], colors="w", linewidths=0.8)
    axes[2].set_xlabel("y (mm, face at small y)")
    axes[2].set_ylabel("z (mm, down)")
    axes[2].set_title(f"2 mm reference: mid-sagittal |u|\n(x = {lo[0] + hv * mid:.0f} mm)")
    fig.colorbar(im, ax=axes[2], label="mm")
    fig.tight_layout()
    path = os.path.join(out, "bench_volume.png")
    fig.savefig(path, dpi=110)
    print(f"\nwrote {path}")


def run_volume(args):
    global REUSE
    REUSE = args.reuse
    out = args.out
    os.makedirs(out, exist_ok=True)
    models = prepare(out)
    plan = os.path.join(os.path.dirname(__file__), "..", "run", "plans", "cthead_mandible_8mm.toml")
    conv, surf = [], []
    base = os.path.join(out, "vol_2mm.h5")
    if "convergence" in args.parts:
        conv, _ = part_convergence(out, models, plan, sorted(args.sizes, reverse=True))
    if not os.path.exists(base):
        volume_run(models[("cthead", 7000)], plan, base, voxel_mm=2.0)
    if "sensitivity" in args.parts:
        part_sensitivity(out, models, plan, base)
    if "speed" in args.parts:
        part_speed(out, models, plan, args.repeat, args.speed_mm)
    if "surface" in args.parts:
        surf = part_surface(out, models)
    pictures(out, conv, surf, base)
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump({"convergence": conv, "surface": surf}, f, indent=1)
    return 0
