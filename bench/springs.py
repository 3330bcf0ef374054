"""The figures of issue 10 on the shipped CT: attachments, plausibility (soft/hard
landmark ratios), sensitivity, stepping, self-convergence and speed of the
tissue spring model (docs/surgery.md). Prints tables, writes CSV.

    source run/env.sh
    python -m facepetsc.bench.springs                   # everything (~10 min on 2 loaded cores)
    python -m facepetsc.bench.springs --parts speed

Models: the shipped CT (University of North Carolina) preprocessed to 7k and
39k triangles and at the default 0.5 mm deviation (the seed's scene), cached
in --out. Plans: run/plans/cthead_mandible_8mm.toml, cthead_maxilla_5mm.toml.
Landmarks and their soft/hard ratios come from outputs/landmarks.py on the
result files (bone counterparts on the bone surface).
"""
import argparse
import json
import os
import subprocess
import sys
import time

import h5py
import numpy as np

from facepetsc.errors import NumericalError
from facepetsc.mesh import edges
from facepetsc.outputs.landmarks import result_landmarks
from facepetsc.preprocess import bone as bonelib
from facepetsc.preprocess.defaults import default_params
from facepetsc.preprocess.pipeline import run_pipeline, write_model
from facepetsc.schema import read_model
from facepetsc.solvers.plan import DEFAULT_FORCE_SCALE
from facepetsc.solvers.surface.simulate import run_simulation

from .preprocess import CTHEAD
from .surgery import displacement_at, read_last_step
from .tables import write_rows as emit

PLANS_DIR = os.path.join(os.path.dirname(__file__), "..", "run", "plans")
PLANS = ("cthead_mandible_8mm", "cthead_maxilla_5mm")
LANDMARKS = {"cthead_mandible_8mm": ("soft_pogonion", "soft_b_point", "labrale_inferius"),
             "cthead_maxilla_5mm": ("pronasale", "subnasale", "labrale_superius")}


def model_path(out, budget):
    path = os.path.join(out, f"cthead_{budget or 'default'}.h5")
    if not os.path.exists(path):
        model, info = run_pipeline(CTHEAD, default_params(triangles=budget, intensity_offset=-1024.0))
        write_model(path, model, info)
    return path


def plan_file(out, tag, name, **loading):
    """The example plan with [loading] keys replaced/added (margin_mm via `margin`)."""
    lines = open(os.path.join(PLANS_DIR, f"{tag}.toml")).read().splitlines()
    margin = loading.pop("margin", None)
    keys = set(loading)
    text = []
    for ln in lines:
        key = ln.split("=")[0].strip()
        if key in keys:
            continue
        if margin is not None and key == "margin_mm":
            ln = f"margin_mm = {margin}"
        text.append(ln)
        if ln.strip() == "[loading]":
            text += [f"{k} = {v!r}".replace("'", '"').replace("True", "true").replace("False", "false")
                     for k, v in loading.items()]
    path = os.path.join(out, f"plan_{tag}_{name}.toml")
    with open(path, "w") as f:
        f.write("\n".join(text) + "\n")
    return path


def simulate(model, plan, out):
    run_simulation(model, plan, out, overwrite=True)  # a re-run of the bench replaces its own results
    return out


def part_anatomy(out):
    rows = []
    for budget in (7000, 39000):
        m = read_model(model_path(out, budget))
        skin, att, hit, tris = m["skin/vertices"], m["skull/vertices"], m["skull/hit"].astype(bool), m["mesh/triangles"]
        face = skin[:, 2] >= 100.0
        rep = bonelib.attachment_smoothness(skin, att, hit, tris[face[tris].all(axis=1)])
        nv = len(skin)
        c = m["springs/stiffness"]
        ev, _ = edges(tris)
        rows.append({"triangles": len(tris), "bone_vertices": len(m["bone/vertices"]),
                     "teeth_vertices": int(m["bone/teeth"].sum()), "skin_on_teeth": int(m["skull/teeth"].sum()),
                     "face_misses": int((~hit & face).sum()), "reversed_fraction": rep["reversed_fraction"],
                     "length_jump_p90_mm": rep["length_jump_p90_mm"], "edge_median_mm": rep["edge_length_median_mm"],
                     "stretch_p90": rep["stretch_p90"],
                     # the main spring ends at the nearest bone point; its bone entry (sampled HU) sooner?
                     "entry_before_attachment": float(np.mean(m["springs/length"][:nv][hit]
                                                              < 0.9 * np.linalg.norm(skin - att, axis=1)[hit])),
                     "springs_above_skin_200": int((c > 200.0 * (1 + 1e-6)).sum()), "stiffness_max": float(c.max()),
                     "main_length_p50_mm": float(np.median(m["springs/length"][:nv][hit])),
                     "main_length_p99_mm": float(np.percentile(m["springs/length"][:nv][hit], 99))})
    emit(rows, os.path.join(out, "anatomy.csv"), "attachments over the face (z >= 100 mm)")


def landmark_ratios(path, tag):
    rows, _ = result_landmarks(path)
    by = {r["landmark"]: r for r in rows}
    return {name: (by[name].get("ratio") if name in by else None) for name in LANDMARKS[tag]}


def part_plausibility(out):
    model = model_path(out, 7000)
    kc = DEFAULT_FORCE_SCALE["tissue"]
    cases = [("default", {}), ("k_c/2", {"force_scale": kc / 2}), ("k_c/10", {"force_scale": kc / 10}),
             ("k_c x10", {"force_scale": kc * 10}), ("alpha x10", "alpha"),
             ("tau 1 (isotropic)", {"transverse_ratio": 1.0}),
             ("no rays (k_c 5e-5)", {"ray_share": 0.0, "force_scale": 5e-5}),
             ("rays only", {"ray_share": 1.0}), ("no sliding", {"sliding_teeth": False}),
             ("margin 40", {"margin": 40.0}),
             ("coupled (old default)", {"spring_model": "coupled"}), ("paper", {"spring_model": "paper"})]
    rows = []
    for tag in PLANS:
        base = None
        for name, loading in cases:
            slug = "".join(ch if ch.isalnum() else "_" for ch in name)
            if loading == "alpha":
                plan = plan_file(out, tag, "alpha")
                text = open(plan).read()
                text = text.replace("[loading]", "[material]\nalpha = 0.1\n[loading]") if "[material]" not in text \
                    else text.replace("alpha = 0.01", "alpha = 0.1")
                open(plan, "w").write(text)
            else:
                plan = plan_file(out, tag, slug, **loading)
            try:
                res = simulate(model, plan, os.path.join(out, f"plaus_{tag}_{slug}.h5"))
            except NumericalError as exc:     # e.g. the tissue columns feeding back at stiff springs: a row
                rows.append({"plan": tag, "case": name, "refused": str(exc)})
                continue
            r = read_last_step(res)
            d = r["steps"][-1]["displacement"]
            if base is None:
                base = d
            row = {"plan": tag, "case": name, **landmark_ratios(res, tag),
                   "max_lateral_mm": float(np.abs(d[:, 0]).max()), "max_vertical_mm": float(np.abs(d[:, 2]).max()),
                   "rms_change_from_default_mm": float(np.sqrt(np.mean(np.sum((d - base) ** 2, axis=1))))}
            rows.append(row)
    emit(rows, os.path.join(out, "plausibility.csv"), "soft/hard ratios along the face direction (7k triangles)")


def part_steps(out):
    model = model_path(out, 7000)
    rows = []
    for spring in ("tissue", "paper"):
        finals = {}
        for n in (1, 2, 4, 8, 16):
            res = simulate(model, plan_file(out, PLANS[0], f"{spring}_{n}", steps=n, spring_model=spring),
                           os.path.join(out, f"steps_{spring}_{n}.h5"))
            finals[n] = read_last_step(res)["steps"][-1]["displacement"]
        for n in (1, 2, 4, 8):
            diff = np.linalg.norm(finals[n] - finals[16], axis=1)
            rows.append({"spring_model": spring, "steps": n, "max_vs_16_mm": float(diff.max()),
                         "rms_vs_16_mm": float(np.sqrt(np.mean(diff ** 2)))})
    emit(rows, os.path.join(out, "steps.csv"), "step count against 16 steps (mandible, 7k)")


def part_convergence(out):
    rows = []
    for tag in PLANS:
        res = {b: read_last_step(simulate(model_path(out, b), plan_file(out, tag, "default"),
                                          os.path.join(out, f"conv_{tag}_{b}.h5"))) for b in (7000, 39000)}
        with h5py.File(os.path.join(out, f"conv_{tag}_39000.h5")) as h5:
            free = h5["free/vertex"][()].astype(bool)
        fine = res[39000]
        ref = fine["steps"][-1]["displacement"][free]
        got = displacement_at(res[7000], fine["mesh/uv"][free])
        diff = np.linalg.norm(got - ref, axis=1)
        rows.append({"plan": tag, "free_vertices_39k": int(free.sum()), "rms_mm": float(np.sqrt(np.mean(diff ** 2))),
                     "p90_mm": float(np.percentile(diff, 90)), "max_mm": float(diff.max())})
    emit(rows, os.path.join(out, "convergence.csv"), "7k against 39k triangles over the 39k free skin")


def step_times(out):
    """Per step of a result: (assemble_s + solve_s, CG iterations), arrays; and step 1's
    (assemble_s, solve_s)."""
    with h5py.File(out) as h5:
        steps = [h5["steps"][k].attrs for k in sorted(h5["steps"].keys())]
        its = [a["ksp_iterations"] for a in steps]
        its = [int(np.sum(json.loads(i) if isinstance(i, (str, bytes)) else i)) for i in its]
        fem = np.array([float(a["assemble_s"]) + float(a["solve_s"]) for a in steps])
        return fem, np.array(its), (float(steps[0]["assemble_s"]), float(steps[0]["solve_s"]))


def timed_rounds(jobs, repeat):
    """Per-step FEM time of each job (name -> (cmd, out)): `repeat` rounds, each
    running every job once in turn, so a drift of the shared machine's speed
    touches them alike; medians per job. Step 1 (it factorises) apart from the
    later steps of a stepped job (they keep the factor and start from the last
    answer)."""
    vals = {name: [] for name in jobs}
    for _ in range(repeat):
        for name, (cmd, out) in jobs.items():
            subprocess.run(cmd + ["--out", out, "--overwrite"], check=True, capture_output=True,
                           env=dict(os.environ))
            vals[name].append(step_times(out))
    rows = {}
    for name, runs in vals.items():
        first = np.array([fem[0] for fem, _, _ in runs])
        split = np.median(np.array([s for _, _, s in runs]), axis=0)
        later = [np.median(fem[1:]) for fem, _, _ in runs if len(fem) > 1]
        its = runs[0][1]
        rows[name] = {"steps": len(its), "assemble_s": split[0], "solve_s": split[1], "step_s": float(np.median(first)),
                      "step_s_min": float(first.min()), "step_s_max": float(first.max()), "cg_iterations": int(its[0]),
                      "later_step_s": float(np.median(later)) if later else float("nan"),
                      "later_cg_iterations": int(np.median(its[1:])) if len(its) > 1 else 0,
                      "mean_step_s": float(np.median([fem.mean() for fem, _, _ in runs]))}
    return rows


def part_speed(out, repeat):
    # the tissue model with and without its preconditioner's second level, and the isotropic model
    # and the tissue model in a stepped job (8 steps: within 0.012 mm of 16, docs/surgery.md "Stepping")
    configs = (("tissue", "tissue", [], 1),
               ("tissue, no second level", "tissue", ["-facepetsc_spring_local_ratio", "0"], 1),
               ("coupled", "coupled", [], 1), ("tissue, 8 steps", "tissue", [], 8))
    scenes = {"seed scene (default mesh, mandible)": (1, model_path(out, None), {}),
              "whole 39k face": (2, model_path(out, 39000), {"margin": 1000.0})}
    rows = []
    for scene, (ranks, model, extra) in scenes.items():
        jobs = {}
        for label, spring, options, steps in configs:
            tag = ("seed" if ranks == 1 else "39k") + "_" + label.replace(", ", "_").replace(" ", "_")
            plan = plan_file(out, PLANS[0], f"speed_{tag}", spring_model=spring, steps=steps, **extra)
            cmd = ["facepetsc", "simulate", model, "--plan", plan, *options]
            cmd = ["mpirun", "-n", str(ranks)] + cmd if ranks > 1 else cmd
            jobs[label] = (cmd, os.path.join(out, f"speed_{tag}.h5"))
        for label, row in timed_rounds(jobs, repeat).items():
            with h5py.File(jobs[label][1]) as h5:
                free_tri = int(h5.attrs["free_triangles"])
            rows.append({"scene": scene, "ranks": ranks, "spring_model": label, "free_triangles": free_tri, **row})
    emit(rows, os.path.join(out, "speed.csv"),
         f"per-step FEM time, medians of {repeat} interleaved rounds (load average {os.getloadavg()[0]:.1f})")


# --parts name -> the part, called with the output folder and --repeat (in this order by default)
PARTS = {"anatomy": lambda out, repeat: part_anatomy(out),
         "plausibility": lambda out, repeat: part_plausibility(out),
         "steps": lambda out, repeat: part_steps(out),
         "convergence": lambda out, repeat: part_convergence(out),
         "speed": part_speed}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/bench_springs")
    ap.add_argument("--parts", nargs="+", default=list(PARTS), choices=list(PARTS))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    for part in args.parts:
        PARTS[part](args.out, args.repeat)
    print(f"# {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
