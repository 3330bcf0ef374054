"""Linear against neo-Hookean volume model (issue 21; docs/volume.md): skin displacement
differences over the free skin for the lower jaw 4 / 8 / 12 mm forward, the upper jaw 5 mm,
the mandible turned 10 degrees chin-down, at nu 0.45 and 0.49; speed and memory of both
(each a `facepetsc simulate --model volume` job under mpirun, bench/volume.py's runner).

    source run/env.sh
    python -m facepetsc.bench.volume_nonlinear --model out/demo/cthead_model.h5 --out out/bench_nl \
        --voxel-mm 4 [--poisson 0.45 0.49] [--ranks 2] [--repeat 1]

Writes volume_nonlinear.csv and volume_nonlinear.png in --out (one row per case and nu):
|u_nh - u_lin| over the free skin (RMS, p90, max, mm), the skin's own RMS movement, the
largest Green strain and smallest J of the neo-Hookean answer, Newton iterations and
increments, wall times (median of --repeat, min, max) and peak memory of both.
"""
import argparse
import os
import statistics

import h5py
import numpy as np

from facepetsc.schema import atomic_write_text

from . import volume as vb
from .tables import csv_text

PLANS = "run/plans"
CASES = {   # name: (plan file, its edit)
    "mandible_4mm": ("cthead_mandible_8mm.toml", ("translation_mm = [0.0, -8.0, 0.0]",
                                                  "translation_mm = [0.0, -4.0, 0.0]")),
    "mandible_8mm": ("cthead_mandible_8mm.toml", None),
    "mandible_12mm": ("cthead_mandible_8mm.toml", ("translation_mm = [0.0, -8.0, 0.0]",
                                                   "translation_mm = [0.0, -12.0, 0.0]")),
    "maxilla_5mm": ("cthead_maxilla_5mm.toml", None),
    "mandible_rot10_chin_down": ("cthead_mandible_8mm.toml", (
        "translation_mm = [0.0, -8.0, 0.0]",
        "rotation_deg = -10.0\nrotation_axis = [1.0, 0.0, 0.0]\nrotation_center_mm = [128.0, 110.0, 158.0]")),
}


def case_plan(name, out):
    path, edit = CASES[name]
    text = open(os.path.join(PLANS, path)).read()
    if edit is not None:
        if edit[0] not in text:
            raise ValueError(f"{path}: no {edit[0]!r} to edit")
        text = text.replace(*edit)
    plan = os.path.join(out, f"{name}.toml")
    atomic_write_text(plan, text)
    return plan


def nonlinear_figures(path):
    with h5py.File(path) as h5:
        g, step = h5["volume"], h5["steps/0001"]
        element = g["element"][()].astype(bool)
        strain = g["green_strain"][()][element].astype(float)
        e = np.zeros((len(strain), 3, 3))
        for c, (i, j) in enumerate(((0, 0), (1, 1), (2, 2), (0, 1), (1, 2), (2, 0))):
            e[:, i, j] = e[:, j, i] = strain[:, c]
        principal = np.linalg.eigvalsh(e)[:, -1]
        return {"max_green_strain": float(principal.max()), "share_above_0.1": float(np.mean(principal > 0.1)),
                "min_j": float(step.attrs["min_j"]), "newton_iterations": int(step.attrs["newton_iterations"]),
                "increments": int(step.attrs["increments"])}


def run(model, out, voxel_mm, poissons, ranks, repeat, cases):
    rows = []
    for name in cases:
        plan = case_plan(name, out)
        for nu in poissons:
            row = {"case": name, "poisson": nu, "voxel_mm": voxel_mm, "ranks": ranks}
            paths = {}
            for material in ("linear", "neo-hookean"):
                path = os.path.join(out, f"{name}_nu{nu}_{material}.h5")
                runs = [vb.volume_run(model, plan, path, ranks=ranks, voxel_mm=voxel_mm, poisson=nu,
                                      material=material) for _ in range(repeat)]
                walls = [r["wall_s"] for r in runs]
                tag = "lin" if material == "linear" else "nh"
                row.update({f"{tag}_wall_s": statistics.median(walls), f"{tag}_wall_min_s": min(walls),
                            f"{tag}_wall_max_s": max(walls), f"{tag}_peak_mb_max": runs[-1]["peak_mb_max"],
                            f"{tag}_load": runs[-1]["load"]})
                paths[material] = path
            _, d_lin, free = vb.skin_of(paths["linear"])
            _, d_nh, _ = vb.skin_of(paths["neo-hookean"])
            moving = free & (np.linalg.norm(d_lin, axis=1) > 0.5)
            diff = vb.difference(d_nh, d_lin, moving)
            row.update({f"diff_{k}": v for k, v in diff.items()})
            row["skin_rms_mm"] = float(np.sqrt(np.mean(np.sum(d_lin[moving] ** 2, axis=1))))
            row["skin_vertices"] = int(moving.sum())
            row.update(nonlinear_figures(paths["neo-hookean"]))
            row["speed_ratio"] = row["nh_wall_s"] / row["lin_wall_s"]
            rows.append(row)
            print(", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()),
                  flush=True)
    return rows


def picture(rows, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cases = list(dict.fromkeys(r["case"] for r in rows))
    poissons = sorted({r["poisson"] for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8))
    width = 0.8 / len(poissons)
    for k, nu in enumerate(poissons):
        sel = [next(r for r in rows if r["case"] == c and r["poisson"] == nu) for c in cases]
        x = np.arange(len(cases)) + k * width
        axes[0].bar(x, [r["diff_rms_mm"] for r in sel], width, label=f"RMS, nu {nu}")
        axes[0].plot(x, [r["diff_p90_mm"] for r in sel], "k^", ms=5, label="p90" if k == 0 else None)
        axes[0].plot(x, [r["diff_max_mm"] for r in sel], "kv", ms=5, label="max" if k == 0 else None)
        axes[1].bar(x, [r["speed_ratio"] for r in sel], width, label=f"nu {nu}")
    for ax in axes:
        ax.set_xticks(np.arange(len(cases)) + 0.4 - width / 2)
        ax.set_xticklabels([c.replace("_", "\n") for c in cases], fontsize=8)
        ax.legend(fontsize=8)
    axes[0].set_yscale("log")
    axes[0].set_ylabel("|u_neo-Hookean - u_linear| over the free skin, mm")
    axes[0].set_title(f"neo-Hookean against linear ({rows[0]['voxel_mm']:g} mm voxels)")
    axes[1].set_ylabel("wall time neo-Hookean / linear")
    axes[1].set_title(f"speed, {rows[0]['ranks']} ranks (median of runs)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m facepetsc.bench.volume_nonlinear", description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, help="model.h5 of the shipped head CT (run/demo writes one)")
    p.add_argument("--out", required=True, help="an existing folder for the results, CSV and PNG")
    p.add_argument("--voxel-mm", type=float, default=4.0)
    p.add_argument("--poisson", type=float, nargs="+", default=[0.45, 0.49])
    p.add_argument("--ranks", type=int, default=2)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    args = p.parse_args(argv)
    if not os.path.isdir(args.out):
        p.error(f"--out {args.out}: no such folder")
    rows = run(args.model, args.out, args.voxel_mm, args.poisson, args.ranks, args.repeat, args.cases)
    atomic_write_text(os.path.join(args.out, "volume_nonlinear.csv"), csv_text(list(rows[0]), rows))
    picture(rows, os.path.join(args.out, "volume_nonlinear.png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
