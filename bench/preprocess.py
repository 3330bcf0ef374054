"""Stage-by-stage preprocessing times: `facepetsc bench preprocess [--big] [--csv out.csv]`.

`--picture docs/preprocess_cthead.png` also draws the cthead skin and skull
meshes; `--cthead-only` skips the phantom.

Cases: the shipped CT (Stanford CThead, University of North Carolina) and a
phantom (256x256x150; with --big 512x512x300). Prints a table, writes CSV.
"""
import argparse
import csv
import io
import os
import resource
import time

import numpy as np

from facepetsc.preprocess.ct_io import Volume, read_volume
from facepetsc.preprocess.defaults import default_params
from facepetsc.preprocess.phantom import Phantom
from facepetsc.preprocess.pipeline import run_pipeline, write_model
from facepetsc.schema import atomic_path, atomic_write_text

# the shipped CT beside the checkout (../shared/data); FACEPETSC_CT overrides
CTHEAD = os.environ.get("FACEPETSC_CT", os.path.join(os.getcwd(), "..", "shared", "data", "cthead.npz"))


def picture(model, path):
    # matplotlib only for this figure: a late import keeps the other benchmarks free of it
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    tris = model["mesh/triangles"]
    fig = plt.figure(figsize=(11, 5.5))
    for n, (key, colour, title) in enumerate([("skin/vertices", (0.85, 0.75, 0.55), "skin"),
                                              ("skull/vertices", (0.8, 0.8, 0.8), "skull (attachment points)")]):
        ax = fig.add_subplot(1, 2, n + 1, projection="3d")
        v = model[key].copy()
        v[:, 2] *= -1.0                       # z grows towards the neck: draw the vertex up
        p = v[tris]
        nrm = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        shade = 0.35 + 0.65 * np.abs(nrm @ np.array([0.4, -0.8, 0.45]) / np.linalg.norm([0.4, -0.8, 0.45]))
        pc = Poly3DCollection(p, facecolors=np.clip(np.outer(shade, colour), 0, 1), edgecolors="none")
        ax.add_collection3d(pc)
        c, h = v.mean(0), 0.36 * np.ptp(v, axis=0).max()
        ax.set_xlim(c[0] - h, c[0] + h)
        ax.set_ylim(c[1] - h, c[1] + h)
        ax.set_zlim(c[2] - h, c[2] + h)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=10, azim=-65)           # from the face side (small y), three-quarter view
        ax.set_axis_off()
        ax.set_title(f"cthead.npz {title}: {len(tris)} triangles", fontsize=9)
    fig.text(0.5, 0.02, "CT: Stanford CThead, courtesy of North Carolina Memorial Hospital, "
             "University of North Carolina", ha="center", fontsize=8)
    fig.subplots_adjust(left=0, right=1, bottom=0.04, top=0.96, wspace=0)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def run(name, src, out, pic=None):
    t = time.perf_counter()
    model, info = run_pipeline(src, default_params())
    write_model(out, model, info)
    total = time.perf_counter() - t
    if pic:
        picture(model, pic)
    row = {"case": name, **{k: round(v, 3) for k, v in info["times"].items()}, "total": round(total, 3),
           "triangles": len(model["mesh/triangles"]),
           "maxrss_MiB": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
    print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    return row


def run_preprocess(a: argparse.Namespace) -> int:
    """The stage table of the cases (and CSV)."""
    rows = [run("cthead 256x256x113", read_volume(CTHEAD), "/tmp/bench_cthead_model.h5", a.picture)]
    if a.cthead_only:
        return 0
    shape = (300, 512, 512) if a.big else (150, 256, 256)
    sp = (0.6, 0.5, 0.5) if a.big else (1.0, 0.8, 0.8)
    ph = Phantom(shape, sp)
    t = time.perf_counter()
    vol = Volume(ph.volume().astype(np.float32), np.array(sp), "phantom", "0" * 64, 0.0)
    print(f"phantom generation {time.perf_counter() - t:.1f} s (not counted)")
    rows.append(run(f"phantom {shape[2]}x{shape[1]}x{shape[0]}", vol, "/tmp/bench_phantom_model.h5"))
    keys = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, keys)
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(a.csv, buf.getvalue())
    return 0
