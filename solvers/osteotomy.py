"""A plan said in the surgeon's terms, resolved on a model: osteotomy presets as cutting planes
placed from the model's bone landmarks, and moves along the patient's clinical axes.

The clinical frame (model.h5 root attributes `clinical_*`, facepetsc.schema.clinical_frame):
anterior A (the Frankfort horizontal, porion to orbitale), superior S, the patient's left L,
right R = -L. A segment's clinical move becomes the rigid transform the solvers apply:

- translation = advance_mm A + impact_mm S + shift_mm L (advance forward, impact up: negative is a
  set-back / a down-graft; shift to the patient's left: negative to the right);
- rotation: the one whose rotation vector is pitch_deg R + roll_deg A + yaw_deg S (degrees), about
  the pivot (a bone landmark, `condyles` the condylia's midpoint, `incisors` the incisal tips'
  midpoint, or pivot_mm). Seen from the patient's right with the face to the right (the profile
  pictures), a positive pitch is counter-clockwise: the front goes up, and what lies below and in
  front of the pivot (the chin, about the condyles) goes forward and up. A positive roll lowers the
  patient's right side, a positive yaw turns the front towards the patient's left. The rotation is
  applied first, then the translation (Segment.transform).

Presets (`preset`), each the bone of one part (the segment's `part`: the jaws as preprocess told
them apart, model.h5 /bone/part_voxels) inside half-spaces in the model's coordinates (PRESETS: the
rule of each, with the landmarks it needs; `cut_mm` and `back_mm` override the rule-of-thumb numbers):

- lefort1: the skull part below a plane parallel to the Frankfort horizontal cut_mm (25) above the
  upper incisal tip (the upper canine's apex lies 25-27 mm above its cusp: the cut runs above the
  apices), in front of a coronal plane through the PNS (the pterygomaxillary junction: the pterygoid
  plates stay; without a PNS, back_mm (50) behind the upper incisal tip), between sagittal planes
  LATERAL_MARGIN_MM (5) outside the upper teeth (the model's tooth vertices of the skull part in that
  region; the zygomas stay);
- bsso: the mandible part in front of a coronal plane cut_mm (12) in front of the gonia's midpoint
  (the split lines behind the last molars), below the occlusal plane raised by BSSO_TOP_MM (5) (the
  plane through the incisal tips' midpoint tilted to part the jaws' bone best: `occlusal_normal`),
  so the rami, the coronoid processes and the condyles stay;
- genioplasty: the mandible part below a plane parallel to the Frankfort horizontal cut_mm (10) above
  the menton (under the canine apices, which lie 25+ mm below the lower incisal tips), in front of a
  coronal plane back_mm (25) behind the pogonion (canine to canine);
- bimax: not a segment's preset; `facepetsc plan new --preset bimax` writes a lefort1 and a bsso
  segment.

On a model without a part map (preprocessed before it existed) the planes alone part the jaws, as
they did: lefort1 adds the occlusal plane below and sagittal planes 2 mm medial of the mandible's
rami where they rise above it, bsso has the occlusal plane itself on top and both bsso and
genioplasty the mandibular plane (gonia-menton) lowered by 3 mm below (the hyoid stays).

A segment's own box, half-spaces, label and part narrow a preset's region further. Resolution happens
once, before any work (solvers/job.py read_inputs); the resolved plan (its text is the result's
`plan` attribute) holds both what was asked and what it became (`resolved = true`, the
half-spaces, translation_mm, rotation_deg, rotation_axis, rotation_center_mm).
"""
from __future__ import annotations

import tomllib

import numpy as np

from facepetsc.errors import InputError
from facepetsc.log import get_logger
from facepetsc.schema import clinical_frame

log = get_logger(__name__)

__all__ = ["toml_value", "PRESETS", "PRESET_PARTS", "PIVOTS", "CLINICAL_KEYS", "landmarks_of", "preset_halfspaces",
           "occlusal_normal", "clinical_transform", "resolve_text", "segment_report", "toml_text"]

# preset -> (rule, landmarks needed, default cut_mm, default back_mm)
PRESETS = {
    "lefort1": ("the skull part below a Frankfort-parallel plane cut_mm above the upper incisal tip, in front of a "
                "coronal plane through the PNS (without one: back_mm behind the upper incisal tip), within 5 mm "
                "outside the upper teeth (the model's tooth vertices; none without them)",
                ("upper_incisal_tip", "lower_incisal_tip"), 25.0, 50.0),
    "bsso": ("the mandible part in front of a coronal plane cut_mm in front of the gonia's midpoint, below the "
             "occlusal plane raised by 5 mm (the coronoid processes stay with the rami)",
             ("upper_incisal_tip", "lower_incisal_tip", "gonion_left", "gonion_right", "menton"), 12.0, None),
    "genioplasty": ("the mandible part below a Frankfort-parallel plane cut_mm above the menton, in front of a "
                    "coronal plane back_mm behind the pogonion",
                    ("menton", "pogonion", "gonion_left", "gonion_right"), 10.0, 25.0),
}
MANDIBULAR_PLANE_DROP_MM = 3.0
LATERAL_MARGIN_MM = 5.0        # lefort1: the sagittal planes this far outside the upper teeth
BSSO_TOP_MM = 5.0              # bsso: the top plane this far above the occlusal plane (the lower teeth stay below)
PRESET_PARTS = {"lefort1": "skull", "bsso": "mandible", "genioplasty": "mandible"}
PIVOTS = ("condyles", "incisors")
CLINICAL_KEYS = ("preset", "cut_mm", "back_mm", "advance_mm", "impact_mm", "shift_mm", "pitch_deg", "yaw_deg",
                 "roll_deg", "pivot", "pivot_mm")
RAW_KEYS = ("translation_mm", "rotation_deg", "rotation_axis", "rotation_center_mm")


def _text(v):
    return v.decode() if isinstance(v, bytes) else str(v)


def landmarks_of(model):
    """{name: position} of a model's found bone landmarks (model.h5 /landmarks/*), {} without them."""
    if "landmarks/bone_names" not in model:
        return {}
    names = [_text(n) for n in np.asarray(model["landmarks/bone_names"]).ravel()]
    pos = np.asarray(model["landmarks/bone_positions"], float).reshape(-1, 3)
    return {n: p for n, p in zip(names, pos) if np.all(np.isfinite(p))}


def _need(marks, names, what):
    missing = [n for n in names if n not in marks]
    if missing:
        raise InputError(f"plan: {what} needs the bone landmark(s) {', '.join(missing)}, which the model does not "
                         f"have (facepetsc landmarks --bone MODEL says why); give the segment's region as "
                         f"halfspaces/box instead")


def _hs(point, normal):
    return {"point_mm": [float(x) for x in point], "normal": [float(x) for x in normal]}


def occlusal_normal(marks, frame, bone=None):
    """The occlusal plane's upward normal: through the incisal tips' midpoint, parallel to the left-right axis,
    tilted (pitch, 1 degree steps within 30) to leave the fewest mandible vertices above it and skull vertices
    below it (/bone/part) in front of the rami and under the upper incisal tip + 25 mm; the least tilt of the
    best (Frankfort-parallel when the jaws part cleanly, or without /bone/part)."""
    _, ant, sup, left, _ = frame
    if bone is None:
        return sup
    vertices, part = bone
    uit, lit = marks["upper_incisal_tip"], marks["lower_incisal_tip"]
    mid = 0.5 * (uit + lit)
    d = np.asarray(vertices, float) - mid
    a, h, lt = d @ ant, d @ sup, d @ left
    near = (np.abs(lt) <= 30.0) & (a >= (uit - mid) @ ant - 50.0) & (h <= 25.0) & (h >= -15.0)
    upper, lower = near & (part == 1), near & (part == 2)
    best = (np.inf, 0.0)
    for deg in sorted(range(-30, 31), key=abs):
        t = np.radians(deg)
        above = h * np.cos(t) - a * np.sin(t) > 0
        wrong = int(np.sum(lower & above) + np.sum(upper & ~above))
        if wrong < best[0]:
            best = (wrong, t)
    t = best[1]
    return np.cos(t) * sup - np.sin(t) * ant


def preset_halfspaces(preset, marks, frame, cut_mm=None, back_mm=None, bone=None, teeth=None, by_part=False):
    """The half-spaces ({point_mm, normal} dicts) of a preset's region (the module's rules); bone: the model's
    (bone vertices, /bone/part), which places the occlusal plane; by_part: the segment holds only the preset's
    part (PRESET_PARTS; the model has a part map), so the planes need not part the jaws; teeth: the skull
    part's tooth vertices (the Le Fort I's sides), None for none. Without by_part, the planes alone part the
    jaws (the module's last paragraph on presets)."""
    if preset not in PRESETS:
        raise InputError(f"plan: preset must be one of {sorted(PRESETS)}, got {preset!r}")
    _, needs, cut0, back0 = PRESETS[preset]
    _need(marks, needs, f"preset {preset!r}")
    cut = cut0 if cut_mm is None else float(cut_mm)
    back = back0 if back_mm is None else float(back_mm)
    _, ant, sup, left, _ = frame
    out = []
    if preset in ("lefort1", "bsso"):
        uit, lit = marks["upper_incisal_tip"], marks["lower_incisal_tip"]
        occlusal = 0.5 * (uit + lit)
        n_occ = occlusal_normal(marks, frame, bone)
    if preset == "lefort1":
        out.append(_hs(uit + cut * sup, -sup))                     # below the cut
        if not by_part:
            out.append(_hs(occlusal, n_occ))                        # above the occlusal plane
        back_at = marks["pns"] if "pns" in marks and back_mm is None else uit - back * ant
        out.append(_hs(back_at, ant))                               # in front of the PNS
        if by_part:
            # within LATERAL_MARGIN_MM outside the upper teeth in the segment, each side
            t = np.zeros((0, 3)) if teeth is None else np.asarray(teeth, float).reshape(-1, 3)
            t = t[((t - back_at) @ ant > 0) & ((t - uit) @ sup <= cut)]
            for sign in (1.0, -1.0):
                if len(t):
                    edge = float(np.max(sign * (t - uit) @ left)) + LATERAL_MARGIN_MM
                    out.append(_hs(uit + sign * edge * left, -sign * left))
        elif bone is not None:
            # beside the mandible's rami and coronoid processes where they rise above the occlusal plane in the
            # segment: sagittal planes 2 mm medial of them, each side
            vertices = np.asarray(bone[0], float)
            d = vertices - occlusal
            inside = ((bone[1] == 2) & (d @ n_occ > 0) & ((vertices - back_at) @ ant > 0)
                      & ((vertices - uit) @ sup <= cut))
            for sign in (1.0, -1.0):
                side = inside & (sign * ((vertices - occlusal) @ left) > 10.0)
                if side.any():
                    edge = float(np.min(sign * (vertices[side] - occlusal) @ left)) - 2.0
                    out.append(_hs(occlusal + sign * edge * left, -sign * left))
        return out
    gonia = 0.5 * (marks["gonion_left"] + marks["gonion_right"])
    me = marks["menton"]
    if preset == "bsso":
        out.append(_hs(gonia + cut * ant, ant))                     # in front of the split
        top = BSSO_TOP_MM if by_part else 0.0
        out.append(_hs(occlusal + top * n_occ, -n_occ))             # below the (raised) occlusal plane
    else:                                                           # genioplasty
        out.append(_hs(me + cut * sup, -sup))                       # below the cut
        out.append(_hs(marks["pogonion"] - back * ant, ant))        # the chin's back
    if not by_part:
        # the mandibular plane through both gonia and the menton, lowered; its normal upwards
        n_mp = np.cross(marks["gonion_left"] - me, marks["gonion_right"] - me)
        n_mp = n_mp if n_mp @ sup > 0 else -n_mp
        n_mp = n_mp / np.linalg.norm(n_mp)
        out.append(_hs(me - MANDIBULAR_PLANE_DROP_MM * n_mp, n_mp))   # above the lowered mandibular plane
    return out


def _pivot(segment, marks, where):
    if segment.get("pivot_mm") is not None:
        return np.asarray(segment["pivot_mm"], float)
    name = segment.get("pivot")
    if name is None:
        raise InputError(f"plan: {where} rotates (pitch_deg/yaw_deg/roll_deg) but names no pivot "
                         f"(pivot = a bone landmark, {' or '.join(repr(p) for p in PIVOTS)}, or pivot_mm)")
    if name == "condyles":
        _need(marks, ("condylion_left", "condylion_right"), f"{where}'s pivot 'condyles'")
        return 0.5 * (marks["condylion_left"] + marks["condylion_right"])
    if name == "incisors":
        _need(marks, ("upper_incisal_tip", "lower_incisal_tip"), f"{where}'s pivot 'incisors'")
        return 0.5 * (marks["upper_incisal_tip"] + marks["lower_incisal_tip"])
    _need(marks, (name,), f"{where}'s pivot")
    return marks[name]


def clinical_transform(segment, marks, frame, where="segment"):
    """{translation_mm, rotation_deg, rotation_axis, rotation_center_mm} of a segment table's clinical move
    (the module's convention), in the model's coordinates."""
    _, ant, sup, left, _ = frame
    t = (float(segment.get("advance_mm", 0.0)) * ant + float(segment.get("impact_mm", 0.0)) * sup
         + float(segment.get("shift_mm", 0.0)) * left)
    omega = (float(segment.get("pitch_deg", 0.0)) * -left + float(segment.get("roll_deg", 0.0)) * ant
             + float(segment.get("yaw_deg", 0.0)) * sup)
    out = {"translation_mm": [float(x) for x in t]}
    angle = float(np.linalg.norm(omega))
    if angle > 0.0:
        out.update(rotation_deg=angle, rotation_axis=[float(x) for x in omega / angle],
                   rotation_center_mm=[float(x) for x in _pivot(segment, marks, where)])
    return out


# ---------------------------------------------------------------- the resolved plan's text

def toml_value(v):
    """One value of a plan table as TOML (booleans, numbers, strings, inline tables, arrays
    including numpy's); the plan writers' one formatter (toml_text, plan fit)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise InputError(f"plan: cannot write {v!r} as TOML")


def toml_text(data, comments=None):
    """A plan's tables (dict as tomllib reads it) as TOML text; comments: {(table, index or None, key): text}."""
    comments = comments or {}
    lines = []
    for name, value in data.items():
        tables = value if isinstance(value, list) else [value]
        for i, table in enumerate(tables):
            if lines:
                lines.append("")
            lines.append(f"[[{name}]]" if isinstance(value, list) else f"[{name}]")
            for k, v in table.items():
                note = comments.get((name, i if isinstance(value, list) else None, k))
                lines.append(f"{k} = {toml_value(v)}" + (f"    # {note}" if note else ""))
    return "\n".join(lines) + "\n"


def _leading_comments(text):
    head = []
    for line in text.splitlines():
        if line.strip().startswith("#") or not line.strip():
            head.append(line)
            continue
        break
    return "\n".join(head).rstrip() + "\n\n" if any(h.strip() for h in head) else ""


def resolve_text(text, model):
    """The plan's TOML text with every segment's preset and clinical move resolved on the model (the raw
    keys added, `resolved = true`); the text itself when no segment needs it."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"plan: not valid TOML: {exc}") from None
    segments = data.get("segment", [])
    if not isinstance(segments, list) or not any(
            isinstance(s, dict) and not s.get("resolved", False) and any(k in s for k in CLINICAL_KEYS)
            for s in segments):
        return text
    frame = clinical_frame(model.get("attrs", {}))
    marks = landmarks_of(model)
    for n, seg in enumerate(segments):
        if not isinstance(seg, dict) or seg.get("resolved", False) or not any(k in seg for k in CLINICAL_KEYS):
            continue
        where = f"segment {n + 1}"
        moved = [k for k in ("advance_mm", "impact_mm", "shift_mm", "pitch_deg", "yaw_deg", "roll_deg") if k in seg]
        if moved and any(k in seg for k in RAW_KEYS):
            raise InputError(f"plan: {where} gives its move both in clinical words ({', '.join(moved)}) and raw "
                             f"({', '.join(k for k in RAW_KEYS if k in seg)}): give one")
        if "preset" in seg:
            preset = seg["preset"]
            bone = ((model["bone/vertices"], np.asarray(model["bone/part"])) if "bone/part" in model
                    and "bone/vertices" in model else None)
            by_part = "bone/part_voxels" in model
            teeth = None
            if by_part and bone is not None and "bone/teeth" in model:
                teeth = np.asarray(bone[0], float)[np.asarray(model["bone/teeth"]).astype(bool) & (bone[1] == 1)]
            hs = preset_halfspaces(preset, marks, frame, seg.get("cut_mm"), seg.get("back_mm"), bone, teeth,
                                   by_part)
            seg["halfspaces"] = hs + list(seg.get("halfspaces", []))
            if by_part and preset in PRESET_PARTS:
                seg.setdefault("part", PRESET_PARTS[preset])
        if moved:
            seg.update(clinical_transform(seg, marks, frame, where))
        seg["resolved"] = True
    log.debug("plan: presets and clinical moves resolved in the clinical frame from %s", frame[4])
    return _leading_comments(text) + "# resolved on the model (solvers/osteotomy.py): what was asked (preset, " \
        "advance_mm, ...) and what it became (part, halfspaces, translation_mm, rotation_*)\n" + toml_text(data)


# ---------------------------------------------------------------- which bone each segment holds

PART_NAMES = ("none", "skull", "mandible", "other")


def segment_report(plan, model):
    """(lines, problems): per segment its bone volume (cm^3 of the CT's bone voxels in its region, when the model
    has /tissue/labels) and which bone parts its bone surface holds (/bone/part); problems: the segments that
    hold no bone or bone of more than one part (the hyoid, the other jaw)."""
    from facepetsc.ct_frame import CTFrame
    lines, problems = [], []
    vol_cm3 = None
    if "tissue/labels" in model and "tissue/names" in model and "spacing_mm" in model.get("attrs", {}):
        names = [_text(n) for n in np.asarray(model["tissue/names"]).ravel()]
        if "bone" in names:
            labels = np.asarray(model["tissue/labels"])
            k, j, i = np.nonzero(labels == names.index("bone"))
            frame = CTFrame.from_attrs(model["attrs"])
            q = np.column_stack([i, j, k]) * frame.spacing
            pts = frame.from_grid(q)
            seg = plan.segment_of(pts, None)
            voxel = float(np.prod(frame.spacing)) / 1000.0
            vol_cm3 = np.bincount(seg + 1, minlength=len(plan.segments) + 1)[1:] * voxel
    part = np.asarray(model["bone/part"]) if "bone/part" in model else None
    bone_seg = plan.segment_of(np.asarray(model["bone/vertices"], float), model.get("bone/label")) \
        if "bone/vertices" in model else None
    for s, segment in enumerate(plan.segments):
        said = [f"segment {segment.name!r}:"]
        if vol_cm3 is not None:
            said.append(f"{vol_cm3[s]:.1f} cm^3 of bone")
        shares = {}
        if bone_seg is not None and part is not None:
            mine = part[bone_seg == s]
            if len(mine):
                shares = {PART_NAMES[p]: float(np.mean(mine == p)) for p in np.unique(mine)}
                said.append("its bone surface: " + ", ".join(f"{name} {100 * f:.0f} %" for name, f in
                                                             sorted(shares.items(), key=lambda x: -x[1])))
        lines.append(" ".join(said))
        empty = (vol_cm3 is not None and vol_cm3[s] == 0) or (bone_seg is not None and not np.any(bone_seg == s))
        if empty and segment.moves():
            problems.append(f"segment {segment.name!r} holds no bone")
        mixed = [p for p, f in shares.items() if p in ("skull", "mandible", "other") and f >= 0.02]
        if len(mixed) > 1:
            problems.append(f"segment {segment.name!r} holds bone of more than one part ("
                            + ", ".join(f"{p} {100 * shares[p]:.0f} %" for p in mixed)
                            + "): its region catches bone it should not (the hyoid, the other jaw?)")
    return lines, problems

