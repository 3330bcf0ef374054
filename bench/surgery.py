"""Surgery benchmarks: plausibility of the 8 mm lower-jaw advancement, and
predicted-displacement error against wall time (triangle budget, automatic
region margin, step count). One rank; prints tables, writes CSV and a PNG.

    source run/env.sh
    facepetsc bench surgery                 # shipped CT and the phantom
    facepetsc bench surgery --quick         # smaller budgets, for a look

Error = displacement of a run minus that of a fine reference run, evaluated
at the reference mesh's skin vertices in (u, v) (every model of one CT shares
the (u, v) parameterisation), RMS and max over the vertices the reference
moves by more than 0.1 mm.
"""
import argparse
import csv
import os
import time

import numpy as np
from scipy.spatial import cKDTree

from facepetsc import fem
from facepetsc.preprocess.defaults import default_params
from facepetsc.preprocess.phantom import Phantom, write_phantom
from facepetsc.preprocess.pipeline import run_pipeline, write_model
from facepetsc.results import ResultFile
from facepetsc.solvers.surface.simulate import run_simulation

from .preprocess import CTHEAD as CT


def read_last_step(path):
    """The mesh, initial state, root attributes and last step of a result file."""
    with ResultFile(path) as r:
        steps = [r.step(k) for k in r.steps]
        return {"mesh/uv": r.dataset("mesh/uv"), "mesh/triangles": r.triangles,
                "initial/skin": r.initial_skin, "initial/dofs": r.dataset("initial/dofs"),
                "attrs": r.attrs, "element": r.element, "steps": steps}

PLANS = {
    # mandible boxes: cthead (University of North Carolina) and the phantom of preprocess/phantom.py
    "cthead": {"box_min": [0.0, 0.0, 158.0], "box_max": [256.0, 110.0, 226.0],
               "chin_z": (186.0, 204.0), "lip_z": (160.0, 170.0)},
    "phantom": {"box_min": [0.0, 0.0, 78.0], "box_max": [120.0, 59.5, 120.0],
                "chin_z": (84.0, 100.0), "lip_z": None},
}


def plan_toml(scene, margin=20.0, steps=1, model="coupled", kc=None, alpha=0.01, beta=0.02, advance=8.0):
    p = PLANS[scene]
    kc_line = "" if kc is None else f"force_scale = {kc}\n"
    return (f"[[segment]]\nname = \"mandible\"\nbox_min_mm = {p['box_min']}\nbox_max_mm = {p['box_max']}\n"
            f"translation_mm = [0.0, {-advance}, 0.0]\n[boundary]\nmode = \"auto\"\nmargin_mm = {margin}\n"
            f"[material]\nalpha = {alpha}\nbeta = {beta}\n[loading]\nsteps = {steps}\n"
            f"spring_model = \"{model}\"\n{kc_line}")


def locate(uv, tris, points):
    """(triangle, barycentric) of each point; nearest triangle for points outside."""
    cent = uv[tris].mean(axis=1)
    _, cand = cKDTree(cent).query(points, k=min(16, len(tris)))
    p = uv[tris[cand]]                                   # (n, k, 3, 2)
    v0, v1 = p[..., 1, :] - p[..., 0, :], p[..., 2, :] - p[..., 0, :]
    w = points[:, None, :] - p[..., 0, :]
    det = v0[..., 0] * v1[..., 1] - v0[..., 1] * v1[..., 0]
    l1 = (w[..., 0] * v1[..., 1] - w[..., 1] * v1[..., 0]) / det
    l2 = (v0[..., 0] * w[..., 1] - v0[..., 1] * w[..., 0]) / det
    lam = np.stack([1 - l1 - l2, l1, l2], axis=-1)
    best = np.argmax(lam.min(axis=-1), axis=1)
    rows = np.arange(len(points))
    lam = np.clip(lam[rows, best], 0.0, 1.0)
    return cand[rows, best], lam / lam.sum(axis=1, keepdims=True)


def displacement_at(result, points):
    """FEM displacement field of a result's last step at (u, v) points."""
    uv, tris = result["mesh/uv"], result["mesh/triangles"]
    dm = fem.DofMap(uv, tris)
    d = result["steps"][-1]["dofs"] - result["initial/dofs"]
    tri, lam = locate(uv, tris, points)
    geo = fem.Geometry(dm, result["element"], cells=tri)  # the element the result was computed with
    el = geo.element
    val, _, _ = el.span(lam)                            # (n, 12)
    coef = np.einsum("nij,njc->nic", geo.transform, d[dm.cell_dofs[tri]])
    return np.einsum("nj,njc->nc", val, coef)


def landmark(result, zrange):
    """Forward (-y) displacement of the most anterior skin vertex near the
    mid-sagittal plane with z in zrange."""
    skin = result["initial/skin"]
    xmid = 0.5 * (skin[:, 0].min() + skin[:, 0].max())
    sel = np.flatnonzero((skin[:, 2] >= zrange[0]) & (skin[:, 2] <= zrange[1]) & (np.abs(skin[:, 0] - xmid) < 15))
    if len(sel) == 0:
        return float("nan")
    i = sel[np.argmin(skin[sel, 1])]
    return float(-result["steps"][-1]["displacement"][i, 1])


def run(model, text, out, tag):
    plan = out + f".{tag}.toml"
    with open(plan, "w") as f:
        f.write(text)
    path = out + f".{tag}.h5"
    t0 = time.perf_counter()
    run_simulation(model, plan, path, overwrite=True)  # a re-run of the bench replaces its own results
    wall = time.perf_counter() - t0
    res = read_last_step(path)
    st = [s["attrs"] for s in res["steps"]]
    res["fem_s"] = float(sum(a["assemble_s"] + a["solve_s"] for a in st))
    res["wall_s"] = wall
    return res


def error(res, ref):
    pts = ref["mesh/uv"]
    dref = ref["steps"][-1]["displacement"]
    moving = np.linalg.norm(dref, axis=1) > 0.1
    diff = np.linalg.norm(displacement_at(res, pts[moving]) - dref[moving], axis=1)
    return float(np.sqrt(np.mean(diff ** 2))), float(diff.max())


def run_surgery(args: argparse.Namespace) -> int:
    """The studies of the scenes (tables, CSV, PNG); one rank."""
    os.makedirs(args.out, exist_ok=True)
    budgets = [2500, 7000] if args.quick else [2500, 7000, 39000]
    rows = []
    for scene in args.scenes:
        base = os.path.join(args.out, scene)
        if scene == "cthead":
            src, extra = CT, {"intensity_offset": -1024.0}
        else:
            src, extra = base + "_ct.npz", {}
            if not os.path.exists(src):
                write_phantom(src, Phantom((60, 120, 120), (2.0, 1.0, 1.0)))
        models = {}
        for b in budgets:
            models[b] = f"{base}_model_{b}.h5"
            if not os.path.exists(models[b]):
                model, info = run_pipeline(src, default_params(triangles=b, **extra))
                write_model(models[b], model, info)
        fine, mid = budgets[-1], budgets[1]
        ref = run(models[fine], plan_toml(scene, margin=20.0), base, f"ref_{fine}")

        def add(study, setting, res, reference):
            rms, mx = error(res, reference) if res is not reference else (0.0, 0.0)
            row = {"scene": scene, "study": study, "setting": setting,
                   "triangles": len(res["mesh/triangles"]), "free_triangles": int(res["attrs"]["free_triangles"]),
                   "fem_s": res["fem_s"], "wall_s": res["wall_s"], "err_rms_mm": rms, "err_max_mm": mx,
                   "chin_ratio": landmark(res, PLANS[scene]["chin_z"]) / 8.0,
                   "lip_ratio": landmark(res, PLANS[scene]["lip_z"]) / 8.0 if PLANS[scene]["lip_z"] else float("nan")}
            rows.append(row)
            print("  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)

        for b in budgets:
            res = ref if b == fine else run(models[b], plan_toml(scene, margin=20.0), base, f"budget_{b}")
            add("budget", b, res, ref)
        ref_all = run(models[mid], plan_toml(scene, margin=1000.0), base, "margin_all")
        for margin in (10.0, 20.0, 40.0):
            res = run(models[mid], plan_toml(scene, margin=margin), base, f"margin_{margin:g}")
            add("margin", margin, res, ref_all)
        add("margin", "all", ref_all, ref_all)
        ref_steps = run(models[mid], plan_toml(scene, steps=16), base, "steps_16")
        for n in (1, 2, 4, 8):
            add("steps", n, run(models[mid], plan_toml(scene, steps=n), base, f"steps_{n}"), ref_steps)
        ref_steps_p = run(models[mid], plan_toml(scene, steps=16, model="paper"), base, "psteps_16")
        for n in (1, 2, 4, 8):
            add("steps-paper", n, run(models[mid], plan_toml(scene, steps=n, model="paper"), base, f"psteps_{n}"),
                ref_steps_p)
        # plausibility: spring model and its parameters
        for model, kc in (("coupled", 1e-5), ("coupled", 1e-4), ("coupled", 1e-3), ("coupled", None),
                          ("paper", 4.1e-8), ("paper", None), ("paper", 1.64e-7)):
            res = run(models[mid], plan_toml(scene, model=model, kc=kc), base, f"plaus_{model}_{kc}")
            add(f"plausibility-{model}", "default" if kc is None else kc, res, res)
        for alpha, beta in ((0.1, 0.02), (0.01, 0.2)):
            res = run(models[mid], plan_toml(scene, alpha=alpha, beta=beta), base, f"plaus_ab_{alpha}_{beta}")
            add("plausibility-coupled-alpha-beta", f"{alpha}/{beta}", res, res)
    path = os.path.join(args.out, "bench_surgery.csv")
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"# wrote {path}")
    try:
        # matplotlib only for this figure: a late import keeps the other benchmarks free of it
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, axes = plt.subplots(1, 3, figsize=(13, 4))
        for ax, study in zip(axes, ("budget", "margin", "steps")):
            for scene in args.scenes:
                sel = [r for r in rows if r["scene"] == scene and r["study"] == study and r["err_rms_mm"] > 0]
                ax.loglog([r["fem_s"] for r in sel], [r["err_rms_mm"] for r in sel], "o-", label=scene)
                for r in sel:
                    ax.annotate(str(r["setting"]), (r["fem_s"], r["err_rms_mm"]), fontsize=7)
            ax.set_title(f"{study}: error vs FEM time")
            ax.set_xlabel("assemble + solve [s]")
            ax.set_ylabel("displacement error RMS [mm]")
            ax.legend()
        fig.tight_layout()
        png = os.path.join(args.out, "bench_surgery.png")
        fig.savefig(png, dpi=110)
        print(f"# wrote {png}")
    except ImportError:
        pass
    return 0
