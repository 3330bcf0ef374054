"""Bone-bone collision: a plan that drives one bone segment into another (or into the
fixed bone) is refused before any solve, for both models (solvers/job.py read_inputs).

The bodies are the model's bone voxels (/tissue/labels == bone), each in the plan's first
segment containing its centre (Plan.segment_of, with the --labels map for `label = N`
segments and the model's part map, /bone/part_voxels, for `part = ...` ones: the plan comes
from load_plan with the model) or in the fixed bone. At every fraction the job visits (each step's, and eighths
of the plan between, so a rotation cannot pass through bone between two steps), each moving
segment's voxel centres are taken into every other body's frame (its inverse move). A
centre inside the other body's bone voxels is penetrating; how deep is how far it has
travelled in the other body's frame since it went in (a centre that comes out again starts
afresh: rounding at a contact that slides puts centres in and out of the surface voxels),
plus one voxel for the sampling.

Two kinds of overlap are told apart. Bone that overlaps where the two bodies were joined
before the move (the osteotomy's cut faces: bone voxels of a and b touching, teeth excepted)
is an interference the surgeon trims at the cut (an impaction, a Le Fort I advanced along a
slanted cut, a BSSO's segments sliding past each other): it is reported (logged, and
returned with at_cut=True), never refused. A point counts as at the cut when, in b's frame,
it went into b within two voxels of those cut faces. Bone driven into bone it was not joined to (across a gap, or teeth
into teeth: occlusal contacts are not cuts) is a collision: the plan is refused when the
deepest exceeds `tolerance_mm` (default: MIN_TOLERANCE_MM or two of the CT's largest voxels,
the larger). Measured on the shipped head CT (1 x 1 x 2 mm voxels, tolerance 4 mm): the lower
jaw 4 / 8 / 12 mm forward and the upper jaw 5 mm find no collision; the presets, each its bone
part's (run/plans/cthead_*: Le Fort I advance 5 impact 2, BSSO advance 6, genioplasty advance 4
down 2, bimaxillary advance 3 pitch 3 about the condyles) overlap at their cuts by up to 7.2 mm
and drive bone into bone by at most 2.9 mm (single loose voxels the part map leaves `other`):
accepted; the mandible turned 10 degrees chin-up (the lower incisors through the upper ones):
refused.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from facepetsc.ct_frame import CTFrame
from facepetsc.errors import InputError
from facepetsc.log import get_logger
from facepetsc.schema import open_h5

__all__ = ["bone_collisions", "check_bone_collisions", "read_bone_voxels", "tooth_voxels", "MIN_TOLERANCE_MM"]

MIN_TOLERANCE_MM = 2.0
FIXED = -1
log = get_logger(__name__)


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


def tooth_voxels(model, frame, shape):
    """Voxels (nz, ny, nx) bool holding the model's tooth vertices (bone/teeth), grown by one
    voxel; None when the model has no teeth flags."""
    if "bone/teeth" not in model or "bone/vertices" not in model:
        return None
    teeth = np.asarray(model["bone/teeth"]).astype(bool)
    idx = frame.voxel_index(np.asarray(model["bone/vertices"], dtype=float)[teeth])
    idx = idx[np.all((idx >= 0) & (idx < shape), axis=1)]
    out = np.zeros(shape, dtype=bool)
    if not len(idx):
        return out
    # grown within the teeth's box and one voxel round it (the same voxels as over the whole grid)
    lo, hi = np.maximum(idx.min(axis=0) - 1, 0), np.minimum(idx.max(axis=0) + 2, shape)
    box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
    out[tuple(idx.T)] = True
    out[box] = ndimage.binary_dilation(out[box], structure=np.ones((3, 3, 3), dtype=bool))
    return out


def _fractions(plan):
    steps = plan.loading.steps
    return np.unique(np.concatenate([np.arange(1, steps + 1) / steps, np.arange(1, 9) / 8.0]))


def bone_collisions(bone, frame, plan, segment_labels=None, fractions=None, teeth=None):
    """Per pair of bodies (moving segment a, other body b: a segment index or FIXED) and kind
    (at_cut: overlap where they were joined; else a collision), the deepest penetration of a's
    bone into b's over the fractions: a list of dicts {a, b, depth_mm, fraction, point_mm (file
    frame), at_cut}, deepest first; pairs that never overlap are left out. teeth: voxels that
    are tooth (tooth_voxels), never cut faces."""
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
    body_masks = {}        # each body's voxels in its box grown by one voxel: 'inside b?'
    for b in others:
        at = kji[body == b]
        lo, hi = at.min(axis=0) - 1, at.max(axis=0) + 2
        mask = np.zeros(tuple(hi - lo), dtype=bool)
        mask[tuple((at - lo).T)] = True
        body_masks[b] = (lo, mask)
    grid = np.full(bone.shape, -2, dtype=np.int64)      # body of every bone voxel, -2 no bone
    grid[tuple(kji.T)] = body
    found = []
    layer = float(spacing.max())
    for a in moving:
        pa = points[body == a]
        for b in others:
            if b == a:
                continue
            lo, inside_b = body_masks[b]
            box = tuple(slice(int(l), int(l) + n) for l, n in zip(lo, inside_b.shape))
            to_cut = False          # the distance to the cut faces: made at the pair's first overlap only
            entered = np.full(len(pa), np.nan)          # the first fraction each point is inside b
            best = {True: None, False: None}
            for f in fractions:
                moved = plan.segments[a].transform(pa, f)
                back = moved if b == FIXED else _inverse_transform(plan.segments[b], moved, f)
                idx = frame.voxel_index(back) - lo
                ok = np.all((idx >= 0) & (idx < inside_b.shape), axis=1)
                inside = np.zeros(len(pa), dtype=bool)
                ii = idx[ok]
                inside[ok] = inside_b[ii[:, 0], ii[:, 1], ii[:, 2]]
                entered[~inside] = np.nan                   # out again (rounding at a sliding contact): reset
                entered[inside & np.isnan(entered)] = f
                if not inside.any():
                    continue
                at = np.flatnonzero(inside)
                travel = _travel(plan, a, b, pa[at], entered[at], f) + layer    # plus the sampling's step
                if to_cut is False:
                    to_cut = _cut_distance(grid, box, a, b, teeth, spacing)
                cut = np.zeros(len(at), dtype=bool)
                if to_cut is not None:      # went in through the cut: where it entered b is on the cut faces
                    ii = np.clip(frame.voxel_index(_entry(plan, a, b, pa[at], entered[at])) - lo, 0,
                                 np.array(to_cut.shape) - 1)
                    cut = to_cut[ii[:, 0], ii[:, 1], ii[:, 2]] <= 2.0 * layer
                for kind in (True, False):
                    sel = np.flatnonzero(cut == kind)
                    if not len(sel):
                        continue
                    k = sel[int(np.argmax(travel[sel]))]
                    if best[kind] is None or travel[k] > best[kind]["depth_mm"]:
                        best[kind] = {"a": a, "b": b, "depth_mm": float(travel[k]), "fraction": float(f),
                                      "point_mm": moved[at[k]], "at_cut": kind}
            found.extend(c for c in best.values() if c is not None)
    return sorted(found, key=lambda c: -c["depth_mm"])


def _cut_distance(grid, box, a, b, teeth, spacing):
    """Over b's box: the distance (mm) to b's cut faces with a (b's voxels touching a's, tooth
    voxels excepted), or None when the two bodies do not touch."""
    faces = ndimage.binary_dilation(_padded(grid, box) == a, structure=np.ones((3, 3, 3), dtype=bool)) & \
        (_padded(grid, box) == b)
    if teeth is not None:
        faces &= ~_padded(teeth, box, False)
    return ndimage.distance_transform_edt(~faces, sampling=spacing[::-1]) if faces.any() else None


def _padded(volume, box, fill=-2):
    """volume[box] for a box that may reach one voxel past the grid (the body masks' margin)."""
    out = np.full(tuple(s.stop - s.start for s in box), fill, dtype=volume.dtype)
    src = tuple(slice(max(s.start, 0), min(s.stop, n)) for s, n in zip(box, volume.shape))
    dst = tuple(slice(c.start - s.start, c.stop - s.start) for c, s in zip(src, box))
    out[dst] = volume[src]
    return out


def _entry(plan, a, b, points, entered):
    """Where each point of segment a was (b's frame) at the fraction it entered body b."""
    out = np.empty_like(points)
    for f0 in np.unique(entered):
        sel = entered == f0
        then = plan.segments[a].transform(points[sel], f0)
        out[sel] = then if b == FIXED else _inverse_transform(plan.segments[b], then, f0)
    return out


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
    found = bone_collisions(bone, frame, plan, segment_labels, teeth=tooth_voxels(model, frame, bone.shape))
    collisions = [c for c in found if not c["at_cut"]]
    if collisions and collisions[0]["depth_mm"] > tolerance_mm:
        c = collisions[0]
        raise InputError(f"plan: bone-bone collision: {_name(plan, c['a'])} is driven {c['depth_mm']:.1f} mm into "
                         f"{_name(plan, c['b'])} (at {_where(c)} mm, {c['fraction']:.3g} of the plan; more than the "
                         f"{tolerance_mm:g} mm a contact's sampling allows): change the move")
    for c in found:
        if c["at_cut"] and c["depth_mm"] > tolerance_mm:
            log.info("plan: %s overlaps %s by %.1f mm at their cut (at %s mm): bone the surgeon trims there",
                     _name(plan, c["a"]), _name(plan, c["b"]), c["depth_mm"], _where(c))
    return found


def _where(c):
    return np.array2string(np.asarray(c["point_mm"]), precision=1, separator=", ")
