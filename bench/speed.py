"""Issue 24's speed table, today's code beside a baseline checkout, in one run:
`facepetsc bench speed [--base DIR] [--repeat 3] [--parts ...]` or `python bench/speed.py`.

Every figure comes from the command line a user runs (`facepetsc simulate`,
`preprocess`, `export`, `bench system`), once from this checkout and once from
the baseline's (`--base`, a second checkout with its own `.venv`, e.g. `git
worktree add --detach ../wt-base ed43780` and `FACEPETSC_VENV=../wt-base/.venv
../wt-base/run/setup`), round by round (each round runs every job of both
checkouts once, part by part, alternating which goes first), so a drift of
the shared machine's speed touches them alike: medians of --repeat rounds
with min and max (--parts volume adds the volumetric reference's job). The yardsticks run in the same
rounds: the coupled spring model (a scalar direct solve) and libigl's
biharmonic solve `igl.harmonic(V, F, b, bc, k=2)` on a 38.4k-triangle grid
(optional: skipped without the `igl` module, PyPI `libigl`).

Rows (scenes as in bench/springs.py): the tissue step against the coupled step
on the seed's scene (the shipped CT at the default mesh, lower-jaw plan, one
rank), each also against the springs alone (`poisson = 0`: no tissue columns,
what the columns cost), and on the whole 39k face (margin 1000 mm, two ranks; its later steps
from a 4-step job); the scalar C1 system at 40k triangles (`bench system`, two
ranks) against libigl; the whole `simulate` job of the seed's scene (one rank,
wall clock of the process); `preprocess` of the shipped CT (wall clock, the
sum of its stages, max RSS); the demo's result.h5 size; the bone exports (ply,
glb, vtp with --skull). Writes <out>/speed.csv (one row per quantity and
checkout: median, min, max, every value) and <out>/speed.png.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import textwrap
import time

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PLAN = os.path.join("run", "plans", "cthead_mandible_8mm.toml")
CTHEAD = os.environ.get("FACEPETSC_CT", os.path.join(HERE, "..", "shared", "data", "cthead.npz"))
PARTS = ("steps", "system", "job", "preprocess", "files")
# parts run only when asked (--parts volume): the volumetric reference (not changed by issue 24, measured)
OPTIONAL_PARTS = ("volume",)
# (key, what, unit, target text, target test on the new value(s))
ROWS = (
    ("seed_tissue_s", "tissue step, seed scene (1 rank)", "s"),
    ("seed_coupled_s", "coupled step, seed scene (1 rank)", "s"),
    ("seed_ratio", "tissue / coupled step, seed scene", "x"),
    ("seed_its", "tissue Krylov iterations (all of the step's solves), seed scene", ""),
    ("seed_alone_s", "tissue step, springs alone (poisson = 0), seed scene", "s"),
    ("seed_alone_its", "its iterations, springs alone, seed scene", ""),
    ("seed_columns_ratio", "tissue step / springs alone, seed scene (the columns' cost)", "x"),
    ("face_tissue_s", "tissue step 1, whole 39k face (2 ranks)", "s"),
    ("face_coupled_s", "coupled step, whole 39k face (2 ranks)", "s"),
    ("face_ratio", "tissue / coupled step, whole 39k face", "x"),
    ("face_its", "tissue Krylov iterations (all of the step's solves), whole 39k face", ""),
    ("face_alone_s", "tissue step 1, springs alone (poisson = 0), whole 39k face", "s"),
    ("face_alone_its", "its iterations, springs alone, whole 39k face", ""),
    ("face_columns_ratio", "tissue step / springs alone, whole 39k face (the columns' cost)", "x"),
    ("face_later_s", "tissue later steps (4-step job), whole 39k face", "s"),
    ("face_later_ratio", "later / first tissue step, whole 39k face", "x"),
    ("system_s", "scalar C1 system 40k triangles, assemble + factor + 3 solves (2 ranks)", "s"),
    ("igl_s", "libigl harmonic(k=2), 38.4k-triangle grid (1 process)", "s"),
    ("system_ratio", "scalar C1 system / libigl", "x"),
    ("job_s", "whole simulate job, seed scene (1 rank, wall)", "s"),
    ("job_step_s", "its step (assemble + solve)", "s"),
    ("preprocess_s", "preprocess of the shipped CT (wall)", "s"),
    ("preprocess_stages_s", "its stages summed", "s"),
    ("preprocess_rss_mb", "its max RSS", "MB"),
    ("volume_mandible_s", "volumetric reference 2 mm, lower-jaw plan, whole job (2 ranks, wall)", "s"),
    ("volume_mandible_rss_mb", "its max RSS (one rank)", "MB"),
    ("result_mb", "result.h5 of the demo (seed scene, lower-jaw plan)", "MB"),
    ("export_mb", "bone + skin exports (ply, glb, vtp, --skull)", "MB"),
    ("export_files", "exported files", ""),
    ("export_bone_triangles", "bone triangles in an export", ""),
)
TARGETS = {"seed_ratio": ("<= 1.3x", lambda v: v <= 1.3), "face_ratio": ("<= 1.3x", lambda v: v <= 1.3),
           "face_later_ratio": ("<= 0.5x", lambda v: v <= 0.5), "system_ratio": ("<= 2x", lambda v: v <= 2.0),
           "job_s": ("<= 0.8 s", lambda v: v <= 0.8), "preprocess_s": ("<= 4 s", lambda v: v <= 4.0),
           "result_mb": ("<= 5 MB", lambda v: v <= 5.0), "volume_mandible_s": ("<= 6 s", lambda v: v <= 6.0),
           "export_bone_triangles": ("<= 50k (display)", lambda v: v <= 50000)}


class Tree:
    """A checkout and its facepetsc command (its own venv's)."""

    def __init__(self, name, root):
        self.name, self.root = name, os.path.abspath(root)
        venv = os.path.join(self.root, ".venv", "bin")
        exe = os.path.join(venv, "facepetsc")
        if not os.path.exists(exe):
            exe = shutil.which("facepetsc") if self.root == HERE else None
        if exe is None:
            raise SystemExit(f"bench speed: no facepetsc in {venv} (run FACEPETSC_VENV={self.root}/.venv "
                             f"{self.root}/run/setup)")
        self.exe = exe
        self.env = dict(os.environ, PATH=os.path.dirname(exe) + os.pathsep + os.environ.get("PATH", ""),
                        VIRTUAL_ENV=os.path.dirname(os.path.dirname(exe)), OMP_NUM_THREADS="1",
                        OPENBLAS_NUM_THREADS="1", OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
                        OMPI_MCA_rmaps_base_oversubscribe="1")

    def run(self, args, ranks=1, timed=False):
        """Run `facepetsc args` in the checkout; (seconds, stdout, max RSS MB or None)."""
        cmd = [self.exe, *args]
        if ranks > 1:
            cmd = ["mpirun", "-n", str(ranks)] + cmd
        if timed and os.path.exists("/usr/bin/time"):
            cmd = ["/usr/bin/time", "-f", "RSS_KB=%M"] + cmd
        t0 = time.perf_counter()
        p = subprocess.run(cmd, cwd=self.root, env=self.env, capture_output=True, text=True)
        dt = time.perf_counter() - t0
        if p.returncode != 0:
            raise SystemExit(f"bench speed ({self.name}): {' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
        rss = re.search(r"RSS_KB=(\d+)", p.stderr)
        return dt, p.stdout + p.stderr, (int(rss.group(1)) / 1024 if rss else None)


def step_attrs(path):
    import h5py
    with h5py.File(path) as h5:
        return [dict(h5["steps"][k].attrs) for k in sorted(h5["steps"], key=int)]


def step_seconds(attrs):
    return float(attrs["assemble_s"]) + float(attrs["solve_s"])


def iterations(attrs):
    """The step's Krylov iterations over all of its solves (a baseline's tissue-columns fixed point
    made several, one entry each)."""
    its = attrs["ksp_iterations"]
    its = json.loads(its) if isinstance(its, (str, bytes)) else its
    return int(sum(its))


def plan_variant(out, name, **loading):
    """The lower-jaw plan with [loading] / margin_mm replaced."""
    text = open(os.path.join(HERE, PLAN)).read()
    margin = loading.pop("margin_mm", None)
    if margin is not None:
        text = re.sub(r"margin_mm = [0-9.]+", f"margin_mm = {margin}", text)
    for key, value in loading.items():
        text = re.sub(rf"(?m)^{key} = .*$", "", text)
        text = text.replace("[loading]", f"[loading]\n{key} = {json.dumps(value)}")
    path = os.path.join(out, f"plan_{name}.toml")
    with open(path, "w") as f:
        f.write(text)
    return path


def models(out, new):
    """The seed's model (default mesh) and the 39k model, made once by this checkout."""
    paths = {}
    for name, extra in (("seed", []), ("face39k", ["--triangles", "39000"])):
        path = os.path.join(out, f"{name}_model.h5")
        if not os.path.exists(path):
            new.run(["preprocess", CTHEAD, "--intensity-offset", "-1024", "--out", path, *extra])
        paths[name] = path
    return paths


def igl_seconds():
    """libigl's biharmonic solve on a face-like grid (38.4k triangles, rim fixed), None without igl."""
    try:
        import igl
        import numpy as np
    except ImportError:
        return None
    from facepetsc.bench.system import face_like_mesh
    pts, tris = face_like_mesh(38600)
    V = np.c_[pts, np.zeros(len(pts))]
    F = np.asarray(tris, np.int64)
    rim = np.flatnonzero((pts[:, 0] <= 0) | (pts[:, 0] >= 200) | (pts[:, 1] <= 0) | (pts[:, 1] >= 160))
    bc = np.c_[np.ones(len(rim)), 0.5 * np.ones(len(rim)), -np.ones(len(rim))]
    igl.harmonic(V, F, rim.astype(np.int64), bc, 2)  # warm-up
    t0 = time.perf_counter()
    igl.harmonic(V, F, rim.astype(np.int64), bc, 2)
    return time.perf_counter() - t0


def one_round(tree, out, paths, plans, parts, vals):
    """Every job of `parts` once in `tree`; appends to vals[key]."""
    work = os.path.join(out, tree.name)
    os.makedirs(work, exist_ok=True)

    def put(key, value):
        if value is not None:
            vals.setdefault(key, []).append(float(value))

    def simulate(model, plan, res, ranks=1, timed=False):
        return tree.run(["simulate", model, "--plan", plan, "--out", res, "--overwrite"], ranks, timed)

    if "steps" in parts:
        res = {}
        for name, model, plan, ranks in (("seed_tissue", paths["seed"], plans["seed_tissue"], 1),
                                         ("seed_coupled", paths["seed"], plans["seed_coupled"], 1),
                                         ("seed_alone", paths["seed"], plans["seed_alone"], 1),
                                         ("face_tissue", paths["face39k"], plans["face_tissue"], 2),
                                         ("face_coupled", paths["face39k"], plans["face_coupled"], 2),
                                         ("face_alone", paths["face39k"], plans["face_alone"], 2),
                                         ("face_stepped", paths["face39k"], plans["face_stepped"], 2)):
            res[name] = os.path.join(work, f"{name}.h5")
            simulate(model, plan, res[name], ranks)
        for scene in ("seed", "face"):
            tissue, coupled = step_attrs(res[f"{scene}_tissue"])[0], step_attrs(res[f"{scene}_coupled"])[0]
            put(f"{scene}_tissue_s", step_seconds(tissue))
            put(f"{scene}_coupled_s", step_seconds(coupled))
            put(f"{scene}_ratio", step_seconds(tissue) / step_seconds(coupled))
            put(f"{scene}_its", iterations(tissue))
            alone = step_attrs(res[f"{scene}_alone"])[0]
            put(f"{scene}_alone_s", step_seconds(alone))
            put(f"{scene}_alone_its", iterations(alone))
            put(f"{scene}_columns_ratio", step_seconds(tissue) / step_seconds(alone))
        stepped = step_attrs(res["face_stepped"])
        later = statistics.median(step_seconds(a) for a in stepped[1:])
        put("face_later_s", later)
        put("face_later_ratio", later / step_seconds(stepped[0]))
    if "system" in parts:
        _, text, _ = tree.run(["bench", "system", "--triangles", "40000", "--element", "paper", "--repeat", "1",
                               "--json", "--csv", os.path.join(work, "system.csv")], ranks=2)
        row = json.loads([ln for ln in text.splitlines() if ln.startswith("{")][-1])
        put("system_s", row["total_s"])
        igl_s = igl_seconds()
        put("igl_s", igl_s)
        if igl_s:
            put("system_ratio", row["total_s"] / igl_s)
    if "job" in parts:
        res = os.path.join(work, "job.h5")
        dt, _, _ = simulate(paths["seed"], plans["seed_tissue"], res)
        put("job_s", dt)
        put("job_step_s", step_seconds(step_attrs(res)[0]))
    if "preprocess" in parts:
        model = os.path.join(work, "pre_model.h5")
        if os.path.exists(model):
            os.remove(model)
        dt, text, rss = tree.run(["preprocess", CTHEAD, "--intensity-offset", "-1024", "--out", model], timed=True)
        put("preprocess_s", dt)
        put("preprocess_rss_mb", rss)
        stages = re.search(r"stage seconds: (.*)", text)
        if stages:
            put("preprocess_stages_s", sum(float(x.split()[-1]) for x in stages.group(1).split(",")))
        if os.path.exists(model):
            os.remove(model)
    if "volume" in parts:
        res = os.path.join(work, "volume.h5")
        dt, _, rss = tree.run(["simulate", paths["seed"], "--plan", os.path.join(HERE, PLAN), "--model", "volume",
                               "--voxel-mm", "2", "--out", res, "--overwrite"], ranks=2, timed=True)
        put("volume_mandible_s", dt)
        put("volume_mandible_rss_mb", rss)
    if "files" in parts:
        res = os.path.join(work, "demo_result.h5")
        simulate(paths["seed"], os.path.join(HERE, PLAN), res, ranks=2)
        put("result_mb", os.path.getsize(res) / 1e6)
        mesh = os.path.join(work, "mesh")
        shutil.rmtree(mesh, ignore_errors=True)
        os.makedirs(mesh)
        for fmt in ("ply", "glb", "vtp"):
            tree.run(["export", res, "--format", fmt, "--skull", "--out", mesh + os.sep])
        files = [os.path.join(mesh, f) for f in os.listdir(mesh)]
        put("export_mb", sum(os.path.getsize(f) for f in files) / 1e6)
        put("export_files", len(files))
        bone = [f for f in files if f.endswith(".ply") and ("bone" in os.path.basename(f)
                                                            or "skull" in os.path.basename(f))]
        if bone:
            put("export_bone_triangles", _ply_faces(bone[0]))


def _ply_faces(path):
    with open(path, "rb") as f:
        head = f.read(4096).decode("latin-1")
    m = re.search(r"element face (\d+)", head)
    return int(m.group(1)) if m else None


def summary(values):
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "n": len(values)}


def table(results, names):
    """The markdown table: one column per checkout (median, min-max), the target."""
    head = "| what | " + " | ".join(names) + " | target |"
    lines = [head, "|" + "---|" * (len(names) + 2)]
    for key, what, unit in ROWS:
        cells = []
        for name in names:
            v = results.get(name, {}).get(key)
            if v is None:
                cells.append("—")
                continue
            fmt = (lambda x: f"{x:.0f}") if key.endswith(("its", "files", "triangles")) else (lambda x: f"{x:.3g}")
            spread = f" ({fmt(v['min'])}–{fmt(v['max'])})" if v["n"] > 1 and v["min"] != v["max"] else ""
            cells.append(f"{fmt(v['median'])}{' ' + unit if unit else ''}{spread}")
        target = TARGETS.get(key)
        mark = ""
        if target and names[-1] in results and key in results[names[-1]]:
            mark = " met" if target[1](results[names[-1]][key]["median"]) else " not met"
        lines.append(f"| {what} | " + " | ".join(cells) + f" | {target[0] + mark if target else ''} |")
    return "\n".join(lines)


def picture(results, names, path):
    """Grouped bars: each quantity with a target, as a multiple of its target."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    limits = {"seed_ratio": 1.3, "face_ratio": 1.3, "face_later_ratio": 0.5, "system_ratio": 2.0, "job_s": 0.8,
              "preprocess_s": 4.0, "result_mb": 5.0, "export_bone_triangles": 50000}
    keys = [k for k in limits if any(k in results.get(n, {}) for n in names)]
    labels = {k: w for k, w, _ in ROWS}
    fig, ax = plt.subplots(figsize=(11, 5))
    width = 0.8 / max(1, len(names))
    for i, name in enumerate(names):
        med = [results.get(name, {}).get(k, {}).get("median", np.nan) / limits[k] for k in keys]
        lo = [results.get(name, {}).get(k, {}).get("min", np.nan) / limits[k] for k in keys]
        hi = [results.get(name, {}).get(k, {}).get("max", np.nan) / limits[k] for k in keys]
        x = np.arange(len(keys)) + (i - (len(names) - 1) / 2) * width
        ax.bar(x, med, width, label=name, yerr=[np.subtract(med, lo), np.subtract(hi, med)], capsize=3)
    ax.axhline(1.0, color="k", lw=1, ls="--", label="target")
    ax.set_xticks(np.arange(len(keys)))
    ax.set_xticklabels([textwrap.fill(labels[k], 22) for k in keys], fontsize=7)
    ax.set_yscale("log")
    ax.set_ylabel("median / target (log; bars: min–max)")
    ax.set_title("issue 24: each figure as a multiple of its target (below the dashed line: met)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def read_csv(path):
    """(results, names) from a speed.csv this bench wrote: --replot redraws its table and picture."""
    results, names = {}, []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            if row["checkout"] not in names:
                names.append(row["checkout"])
            values = [float(v) for v in row["values"].split()]
            results.setdefault(row["checkout"], {})[row["quantity"]] = summary(values)
    return results, names


def run_speed(args: argparse.Namespace) -> int:
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    if args.replot:
        results, names = read_csv(os.path.join(out, "speed.csv"))
        print(table(results, names))
        picture(results, names, os.path.join(out, "speed.png"))
        print(f"\n# wrote {out}/speed.png (from {out}/speed.csv)")
        return 0
    new = Tree("now", HERE)
    trees = ([Tree("base", args.base)] if args.base else []) + [new]
    paths = models(out, new)
    plans = {"seed_tissue": os.path.join(HERE, PLAN),
             "seed_coupled": plan_variant(out, "seed_coupled", spring_model="coupled"),
             "seed_alone": plan_variant(out, "seed_alone", poisson=0.0),
             "face_tissue": plan_variant(out, "face_tissue", margin_mm=1000.0),
             "face_coupled": plan_variant(out, "face_coupled", margin_mm=1000.0, spring_model="coupled"),
             "face_alone": plan_variant(out, "face_alone", margin_mm=1000.0, poisson=0.0),
             "face_stepped": plan_variant(out, "face_stepped", margin_mm=1000.0, steps=4)}
    vals = {t.name: {} for t in trees}
    t0 = time.perf_counter()
    for r in range(args.repeat):
        # part by part, the checkouts in turn (their order alternating by round): a drift of the
        # shared machine's speed touches both columns alike
        for part in args.parts:
            for tree in (trees if r % 2 == 0 else trees[::-1]):
                one_round(tree, out, paths, plans, [part], vals[tree.name])
        print(f"# round {r + 1}/{args.repeat} done ({time.perf_counter() - t0:.0f} s, load average "
              f"{os.getloadavg()[0]:.1f})", flush=True)
    results = {name: {k: summary(v) for k, v in kv.items()} for name, kv in vals.items()}
    names = [t.name for t in trees]
    print(f"\n## issue 24 speed table: medians of {args.repeat} interleaved rounds (min–max); "
          f"base = {args.base or '-'}\n")
    print(table(results, names))
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(["checkout", "quantity", "what", "unit", "median", "min", "max", "values"])
    for name in names:
        for key, what, unit in ROWS:
            if key in vals[name]:
                s = results[name][key]
                w.writerow([name, key, what, unit, s["median"], s["min"], s["max"],
                            " ".join(f"{v:.6g}" for v in vals[name][key])])
    with open(os.path.join(out, "speed.csv"), "w") as f:
        f.write(buf.getvalue())
    picture(results, names, os.path.join(out, "speed.png"))
    print(f"\n# wrote {out}/speed.csv, {out}/speed.png ({time.perf_counter() - t0:.0f} s)")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--base", default=None, help="a baseline checkout with its own .venv (today's column)")
    p.add_argument("--repeat", type=int, default=3, help="interleaved rounds (medians)")
    p.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS + OPTIONAL_PARTS)
    p.add_argument("--out", default=os.path.join("out", "bench_speed"), help="work folder")
    p.add_argument("--replot", action="store_true", help="only redraw the table and picture from <out>/speed.csv")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(ap)
    return run_speed(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
