"""Stage-by-stage preprocessing times: `python bench/bench_preprocess.py [--big] [--csv out.csv]`.

Cases: the shipped CT (Stanford CThead, University of North Carolina) and a
phantom (256x256x150; with --big 512x512x300). Prints a table, writes CSV.
"""
import argparse
import csv
import os
import resource
import time

import numpy as np

from preprocess import commands
from preprocess.phantom import Phantom
from preprocess.volume import Volume, read_volume

CTHEAD = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "cthead.npz")


def run(name, src, out):
    t = time.perf_counter()
    model, info = commands.run_pipeline(src, commands.default_params())
    commands.write_model(out, model, info)
    total = time.perf_counter() - t
    row = {"case": name, **{k: round(v, 3) for k, v in info["times"].items()}, "total": round(total, 3),
           "triangles": len(model["mesh/triangles"]),
           "maxrss_MiB": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
    print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--big", action="store_true")
    ap.add_argument("--csv", default="bench_preprocess.csv")
    a = ap.parse_args()
    rows = [run("cthead 256x256x113", read_volume(CTHEAD), "/tmp/bench_cthead_model.h5")]
    shape = (300, 512, 512) if a.big else (150, 256, 256)
    sp = (0.6, 0.5, 0.5) if a.big else (1.0, 0.8, 0.8)
    ph = Phantom(shape, sp)
    t = time.perf_counter()
    vol = Volume(ph.volume().astype(np.float32), np.array(sp), "phantom", "0" * 64, 0.0)
    print(f"phantom generation {time.perf_counter() - t:.1f} s (not counted)")
    rows.append(run(f"phantom {shape[2]}x{shape[1]}x{shape[0]}", vol, "/tmp/bench_phantom_model.h5"))
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(a.csv, "w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main()
