"""Bone-bone collision: a plan that drives one bone segment into another (or into the
fixed bone) is refused before any solve, for both models (solvers/job.py read_inputs).

The bodies are the model's bone voxels (/tissue/labels == bone), each in the plan's first
segment containing its centre (Plan.segment_of, with the --labels map for `label = N`
segments) or in the fixed bone. At every fraction the job visits (each step's, and eighths
of the plan between, so a rotation cannot pass through bone between two steps), each moving
segment's voxel centres are taken into every other body's frame (its inverse move). A
centre inside the other body's bone voxels is penetrating; how deep is how far it has
travelled in the other body's frame since it went in (a centre that comes out again starts
afresh: rounding at a contact that slides puts centres in and out of the surface voxels),
plus one voxel for the sampling. The plan is refused when the deepest exceeds
`tolerance_mm` (default: MIN_TOLERANCE_MM or two of the CT's largest voxels, the larger).
Measured on the shipped head CT (1 x 1 x 2 mm voxels, tolerance 4 mm): the lower jaw 4 / 8 /
12 mm forward and the upper jaw 5 mm find nothing; the mandible turned 3 degrees chin-up or
10 degrees chin-down 3.1-3.2 mm (the front teeth touching, the box's cut at the axis);
10 degrees chin-up 8.5 mm (the lower incisors through the upper ones): refused.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from facepetsc.ct_frame import CTFrame
from facepetsc.errors import InputError
from facepetsc.schema import open_h5

__all__ = ["bone_collisions", "check_bone_collisions", "read_bone_voxels", "MIN_TOLERANCE_MM"]

MIN_TOLERANCE_MM = 2.0
FIXED = -1


def read_bone_voxels(path):
    """(bone mask (nz, ny, nx) bool, the --labels map or None) of a model.h5; (None, None)
    when the model has no label volume (it predates them: nothing to check)."""
    with open_h5(path) as h5:
        if "tissue/labels" not in h5:
            return None, None
        labels = h5["tissue/labels"]
        names = labels.attrs.get("names")
        if names is None:
            names = h5["tissue/names"][()]
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in names]
        if "bone" not in names:
            return None, None
        bone = labels[()] == names.index("bone")
        segment_labels = h5["labels/volume"][()] if "labels/volume" in h5 else None
    return bone, segment_labels


def _fractions(plan):
    steps = plan.loading.steps
    return np.unique(np.concatenate([np.arange(1, steps + 1) / steps, np.arange(1, 9) / 8.0]))


def bone_collisions(bone, frame, plan, segment_labels=None, fractions=None):
    """Per pair of bodies (moving segment a, other body b: a segment index or FIXED), the deepest
    penetration of a's bone into b's over the fractions: a list of dicts {a, b, depth_mm,
    fraction, point_mm} (file frame), deepest first; pairs that never overlap are left out."""
    kji = np.argwhere(bone)
    if len(kji) == 0:
        return []
    spacing = frame.spacing                                        # x y z
    points = frame.from_grid(kji[:, ::-1] * spacing)
    labels = None if segment_labels is None else segment_labels[kji[:, 0], kji[:, 1], kji[:, 2]]
    body = plan.segment_of(points, labels)
    moving = [s for s, seg in enumerate(plan.segments) if seg.moves() and np.any(body == s)]
    if not moving:
        return []
    fractions = _fractions(plan) if fractions is None else fractions
    others = sorted(set(body.tolist()))
    depth_maps = {}
    for b in others:
        at = kji[body == b]
        lo, hi = at.min(axis=0) - 1, at.max(axis=0) + 2
        mask = np.zeros(tuple(hi - lo), dtype=bool)
        mask[tuple((at - lo).T)] = True
        depth_maps[b] = (lo, ndimage.distance_transform_edt(mask, sampling=spacing[::-1]))
    found = []
    layer = float(spacing.max())
    for a in moving:
        pa = points[body == a]
        for b in others:
            if b == a:
                continue
            lo, depth = depth_maps[b]
            entered = np.full(len(pa), np.nan)          # the first fraction each point is inside b
            best = None
            for f in fractions:
                moved = plan.segments[a].transform(pa, f)
                back = moved if b == FIXED else _inverse_transform(plan.segments[b], moved, f)
                idx = frame.voxel_index(back) - lo
                ok = np.all((idx >= 0) & (idx < depth.shape), axis=1)
                inside = np.zeros(len(pa), dtype=bool)
                ii = idx[ok]
                inside[ok] = depth[ii[:, 0], ii[:, 1], ii[:, 2]] > 0.0
                entered[~inside] = np.nan                   # out again (rounding at a sliding contact): reset
                entered[inside & np.isnan(entered)] = f
                if not inside.any():
                    continue
                at = np.flatnonzero(inside)
                travel = _travel(plan, a, b, pa[at], entered[at], f) + layer    # plus the sampling's step
                k = int(np.argmax(travel))
                if best is None or travel[k] > best["depth_mm"]:
                    best = {"a": a, "b": b, "depth_mm": float(travel[k]), "fraction": float(f),
                            "point_mm": moved[at[k]]}
            if best is not None:
                found.append(best)
    return sorted(found, key=lambda c: -c["depth_mm"])


def _travel(plan, a, b, points, entered, fraction):
    """How far each point of segment a has moved inside body b (b's frame) since it entered it."""
    out = np.zeros(len(points))
    for f0 in np.unique(entered):
        sel = entered == f0
        here = plan.segments[a].transform(points[sel], fraction)
        then = plan.segments[a].transform(points[sel], f0)
        if b != FIXED:
            here = _inverse_transform(plan.segments[b], here, fraction)
            then = _inverse_transform(plan.segments[b], then, f0)
        out[sel] = np.linalg.norm(here - then, axis=1)
    return out


def _inverse_transform(segment, points, fraction):
    m = np.linalg.inv(segment.matrix(fraction))
    return points @ m[:3, :3].T + m[:3, 3]


def _name(plan, s):
    return "the fixed bone" if s == FIXED else f"segment {plan.segments[s].name or f'segment{s}'!r}"


def check_bone_collisions(model_path, model, plan, tolerance_mm=None):
    """InputError (one line: the segments, the depth, where and when) if the plan drives bone
    into bone deeper than tolerance_mm; returns the collisions found (below the tolerance)."""
    bone, segment_labels = read_bone_voxels(model_path)
    if bone is None:
        return []
    frame = CTFrame.from_attrs(model["attrs"])
    if tolerance_mm is None:
        tolerance_mm = max(MIN_TOLERANCE_MM, 2.0 * float(frame.spacing.max()))
    found = bone_collisions(bone, frame, plan, segment_labels)
    if found and found[0]["depth_mm"] > tolerance_mm:
        c = found[0]
        where = np.array2string(np.asarray(c["point_mm"]), precision=1, separator=", ")
        raise InputError(f"plan: bone-bone collision: {_name(plan, c['a'])} is driven {c['depth_mm']:.1f} mm into "
                         f"{_name(plan, c['b'])} (at {where} mm, {c['fraction']:.3g} of the plan; more than the "
                         f"{tolerance_mm:g} mm a cut's sliding allows): change the move")
    return found
