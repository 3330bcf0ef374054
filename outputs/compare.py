"""`facepetsc compare A.h5 B.h5`: how far two predictions of the same face differ.

B's skin displacement is carried to A's skin vertices (closest point on B's
skin before surgery, barycentric within its triangle), so the two results
may come from different meshes (the surface model against the volumetric
one). The difference d_A - d_B is summarised over A's free skin and per face
region (outputs/regions.py, cut from A's landmarks) by its RMS, 90th
percentile and maximum length, in mm; `--png` draws |d_A - d_B| on A's
skin, profile and frontal, each with its colour bar.
"""
import json
import os

import numpy as np

from facepetsc.errors import InputError

from . import landmarks as lm
from .regions import LABELS as REGION_LABELS
from .regions import REGIONS, face_regions
from .step import as_result

# the volumetric model's choices that move its skin by 0.2-0.6 mm RMS each (DESIGN 2.7): shown beside a comparison
VOLUME_SETTINGS = ("voxel_mm", "poisson", "margin_mm", "moduli", "teeth", "cut")


def _plain(value):
    if isinstance(value, bytes):
        return value.decode(errors="replace")
    if isinstance(value, np.generic):
        return value.item()
    return value


def read_skin(source, step=None):
    """What compare needs from one result (a path, step 1-based, default the last; or a loaded
    step.Result): skin before, triangles, displacement, free, frame."""
    r = as_result(source, step)
    settings = {k: _plain(r.attrs[k]) for k in VOLUME_SETTINGS if k in r.attrs}
    return {"path": r.path, "kind": r.model_kind, "step": r.step, "settings": settings,
            "skin": r.skin_before, "triangles": r.triangles, "displacement": r.displacement,
            "free": r.free, "frame": r.frame, "plan": plan_summary(r.plan, r.move_frame)}


def plan_summary(text, frame=None, short=False):
    """(title, [move lines]) of a plan's TOML text (outputs/plan_terms.py: the title is
    the first sentence of its leading comment). Moves as the file gives them, or with
    the anatomical `frame` in the patient's terms (short: without the explanations)."""
    from .plan_terms import describe_plan, plan_title
    name, _ = plan_title(text)
    described = describe_plan(text, lm.anatomical_frame({}) if frame is None else frame, short)
    return name, [f"{seg}: {', '.join(terms) if frame is not None else raw}" for seg, terms, raw in described]


def closest_point_weights(points, triangles, targets):
    """(triangle index (n,), barycentric weights (n, 3)) of the closest point
    on the mesh to each target."""
    from vtkmodules.vtkCommonDataModel import vtkStaticCellLocator

    from .views import polydata
    mesh = polydata(points, triangles)
    loc = vtkStaticCellLocator()
    loc.SetDataSet(mesh)
    loc.BuildLocator()
    from vtkmodules.vtkCommonCore import reference
    cell = np.empty(len(targets), np.int64)
    closest = np.empty((len(targets), 3))
    cid, sub, d2 = reference(0), reference(0), reference(0.0)
    c = [0.0, 0.0, 0.0]
    for i, p in enumerate(np.asarray(targets, float)):     # VTK's locator answers one point per call
        loc.FindClosestPoint(p, c, cid, sub, d2)
        cell[i], closest[i] = int(cid), c
    tri = points[triangles[cell]]                           # (n, 3, 3)
    e1, e2, q = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], closest - tri[:, 0]
    d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    q1, q2 = (q * e1).sum(1), (q * e2).sum(1)
    det = np.where(np.abs(d11 * d22 - d12 ** 2) > 1e-30, d11 * d22 - d12 ** 2, 1.0)
    s = (d22 * q1 - d12 * q2) / det
    t = (d11 * q2 - d12 * q1) / det
    return cell, np.clip(np.stack([1 - s - t, s, t], axis=1), 0.0, 1.0)


def carry_displacement(src, targets):
    """src's displacement at the target points (closest point on src's skin)."""
    if (len(targets) == len(src["skin"]) and np.array_equal(targets, src["skin"])):
        return src["displacement"]
    cell, w = closest_point_weights(src["skin"], src["triangles"], targets)
    w = w / w.sum(axis=1, keepdims=True)
    return np.einsum("nk,nkj->nj", w, src["displacement"][src["triangles"][cell]])


def stats(values):
    """RMS, p90, max of lengths (mm) and their count; None values when empty."""
    v = np.asarray(values, float)
    if v.size == 0:
        return {"n": 0, "rms_mm": None, "p90_mm": None, "max_mm": None}
    return {"n": int(v.size), "rms_mm": float(np.sqrt(np.mean(v ** 2))),
            "p90_mm": float(np.percentile(v, 90)), "max_mm": float(v.max())}


def compare_results(source_a, source_b, step_a=None, step_b=None):
    """The comparison as a dict (JSON-ready but for the arrays under 'fields'); each source a
    result path (with its step) or a loaded step.Result."""
    a, b = read_skin(source_a, step_a), read_skin(source_b, step_b)
    extent = np.ptp(a["skin"], axis=0).max()
    centre_gap = np.linalg.norm(a["skin"].mean(axis=0) - b["skin"].mean(axis=0))
    if centre_gap > 0.25 * extent:
        raise InputError(f"{a['path']} and {b['path']}: the skins lie {centre_gap:.0f} mm apart: not the same face")
    d_b = carry_displacement(b, a["skin"])
    diff = a["displacement"] - d_b
    length = np.linalg.norm(diff, axis=1)
    free = a["free"] if a["free"] is not None else np.ones(len(length), bool)
    prof = lm.mid_sagittal_profile(a["skin"], a["triangles"], a["frame"])
    found = lm.soft_landmarks(prof)
    heights = {k: (float(prof.h[i]) if i is not None else None) for k, (i, _) in found.items()}
    tip = prof.points(a["skin"], found["pronasale"][0])
    masks = face_regions(a["skin"], a["frame"], heights, prof.origin, tip)
    regions = {}
    for name in REGIONS:
        if name not in masks:
            regions[name] = dict(stats([]), note="region bounds (landmarks) not found")
            continue
        m = masks[name] & free
        regions[name] = dict(stats(length[m]), mean_a_mm=float(np.linalg.norm(a["displacement"][m], axis=1).mean())
                             if m.any() else None)
    out = {"a": {"path": a["path"], "model": a["kind"], "step": a["step"], "plan": a["plan"][0],
                 "settings": a["settings"]},
           "b": {"path": b["path"], "model": b["kind"], "step": b["step"], "plan": b["plan"][0],
                 "settings": b["settings"]},
           "free_skin": dict(stats(length[free]),
                             mean_a_mm=float(np.linalg.norm(a["displacement"][free], axis=1).mean())
                             if free.any() else None),
           "regions": regions,
           "fields": {"skin": a["skin"], "after": a["skin"] + a["displacement"], "triangles": a["triangles"],
                      "difference": diff, "masks": masks, "frame": a["frame"]}}
    return out


def _f(v):
    return "-" if v is None else f"{v:.3f}"


def comparison_rows(result):
    """[(label, n, rms, p90, max, mean |d_A|)] as strings: free skin, then the regions."""
    rows = []
    for label, s in [("free skin", result["free_skin"])] + [(REGION_LABELS[k], result["regions"][k]) for k in REGIONS]:
        rows.append((label, str(s["n"]), _f(s["rms_mm"]), _f(s["p90_mm"]), _f(s["max_mm"]), _f(s.get("mean_a_mm"))))
    return rows


COLUMNS = ("region", "vertices", "RMS mm", "p90 mm", "max mm", "mean |d_A| mm")


def text_table(result):
    a, b = result["a"], result["b"]
    lines = [f"A: {a['path']} ({a['model']}, step {a['step']}, plan: {a['plan']}){settings_text(a)}",
             f"B: {b['path']} ({b['model']}, step {b['step']}, plan: {b['plan']}){settings_text(b)}",
             "|d_A - d_B| over A's free skin vertices, mm:",
             "  " + "".join(f"{c:>14}" if i else f"{c:<12}" for i, c in enumerate(COLUMNS))]
    for row in comparison_rows(result):
        lines.append("  " + "".join(f"{c:>14}" if i else f"{c:<12}" for i, c in enumerate(row)))
    return "\n".join(lines)


def settings_text(side):
    """'; voxel_mm 2, poisson 0.45 ...' for a volumetric result, '' otherwise."""
    items = side.get("settings") or {}
    return ("; " + ", ".join(f"{k} {v}" for k, v in items.items())) if items else ""


def json_text(result):
    return json.dumps({k: v for k, v in result.items() if k != "fields"}, indent=2, sort_keys=True)


def render_difference(result, out, size=(1500, 700)):
    """PNG: |d_A - d_B| on A's skin after surgery, profile and frontal, a colour bar on each."""
    from .views import render_scalar_panels
    f = result["fields"]
    length = np.linalg.norm(f["difference"], axis=1)
    a, b = result["a"], result["b"]
    title = (f"|d_A - d_B| mm   A: {os.path.basename(a['path'])} ({a['model']}, {a['plan']})\n"
             f"B: {os.path.basename(b['path'])} ({b['model']}, {b['plan']})")
    render_scalar_panels(out, f["after"], f["triangles"], length, f["frame"], size=size, cmap="magma_r",
                         clim=(0.0, max(float(length.max()), 1e-6)), bar_title="|d_A - d_B| mm", title=title)
