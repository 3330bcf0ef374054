"""A plan said in the patient's terms: its title, and each segment's move as a
surgeon says it ("advance 8 mm", "impact 2 mm", "rotate 8 degrees
counter-clockwise in profile"), in the patient's clinical frame.

The frame (outputs/landmarks.py `movement_frame`: the file's clinical frame,
root attributes `clinical_anterior`, `clinical_superior` — the Frankfort
horizontal and the mid-sagittal plane — or, in a file without one, its
`anterior`, `superior`): lateral = anterior x superior, which in a
right-handed frame (LPS, and the npz convention) points to the patient's
right (the clinical frame's -left). A translation t is split into t.anterior (advance / set back),
t.superior (up / down; impact / down-graft for a maxilla) and t.lateral
(towards the patient's right / left). A rotation by angle theta about the
unit axis k is split into the components of its rotation vector theta k:
about the lateral axis (pitch), positive = counter-clockwise in the profile
pictures, which look at the patient's right side with the face to the right
(the front moves up, what is below the centre moves forward); about the
anterior axis (roll), positive = the patient's right side moves down; about
the superior axis (yaw), positive = the front turns towards the patient's
left. An axis along one of the three is described exactly; an oblique one
by its components (said so).
"""
import re
import tomllib

import numpy as np

MIN_MM = 0.05        # components below these are not said
MIN_DEG = 0.05


def _text(value):
    if isinstance(value, bytes):
        return value.decode(errors="replace")
    return str(value or "")


def plan_title(text):
    """(title, description) of a plan's TOML text: the title is the first sentence
    of the comment block the plan starts with (up to a full stop, ? or ! followed
    by a space or the end of the block; colons and semicolons do not end it), the
    description the rest of that block; ('unnamed plan', '') without one."""
    head = []
    for line in (s.strip() for s in _text(text).splitlines()):
        if not line.startswith("#"):
            if head or line:
                break
            continue
        head.append(line.lstrip("#").strip())
    block = " ".join(h for h in head if h)
    parts = re.split(r"(?<=[.!?])\s+", block, maxsplit=1)
    title = parts[0].strip()
    if title.endswith("."):
        title = title[:-1].rstrip()
    return (title or "unnamed plan"), (parts[1].strip() if len(parts) > 1 else "")


def _num(x, digits=3):
    return f"{round(float(x), digits):zg}"          # z: no "-0"


def vector_text(v):
    """A 3-vector as the report says it: (x, y, z) to 3 decimals, no "-0"."""
    return "(" + ", ".join(_num(x) for x in v) + ")"


class _Move:
    """A segment's name and rigid move as the plan file gives them (the attributes of
    facepetsc.solvers.plan.Segment that matter here; outputs do not import solvers)."""

    def __init__(self, n, table):
        self.name = str(table.get("name", f"segment{n + 1}"))
        self.translation_mm = _vector(table.get("translation_mm"), (0.0, 0.0, 0.0))
        self.angle = np.radians(float(table.get("rotation_deg", 0.0)))
        axis = _vector(table.get("rotation_axis"), (1.0, 0.0, 0.0))
        self.axis = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 0 else axis
        self.rotation_center_mm = _vector(table.get("rotation_center_mm"), (0.0, 0.0, 0.0))


def _vector(value, default):
    v = np.asarray(default if value is None else value, float).ravel()
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError("not a 3-vector")
    return v


def plan_segments(text):
    """The plan's segments (_Move), or None when the text is not a readable plan."""
    try:
        data = tomllib.loads(_text(text))
        tables = data.get("segment", [])
        return [_Move(n, t) for n, t in enumerate(tables)] if isinstance(tables, list) else None
    except (ValueError, TypeError, AttributeError):      # tomllib.TOMLDecodeError is a ValueError
        return None


def raw_move(seg):
    """The move as the plan file gives it (the file's coordinates)."""
    parts = []
    if np.any(seg.translation_mm != 0.0):
        parts.append(f"translate {vector_text(seg.translation_mm)} mm")
    if seg.angle != 0.0:
        parts.append(f"rotate {_num(np.degrees(seg.angle))}° about axis {vector_text(seg.axis)} "
                     f"through {vector_text(seg.rotation_center_mm)} mm")
    return "; ".join(parts) or "no move"


def patient_terms(seg, frame, short=False):
    """The move in the patient's terms (list of phrases; ['no move'] when it stays);
    short: without the explanations in brackets (a picture's header)."""
    ant, sup, lat = frame
    maxilla = "maxill" in seg.name.lower() or "le fort" in seg.name.lower()
    out = []
    t = np.asarray(seg.translation_mm, float)
    ta, ts, tl = float(t @ ant), float(t @ sup), float(t @ lat)
    if abs(ta) >= MIN_MM:
        out.append(f"advance {abs(ta):.1f} mm" if ta > 0 else f"set back {abs(ta):.1f} mm")
    if abs(ts) >= MIN_MM:
        if maxilla:
            out.append(f"impact {abs(ts):.1f} mm (up)" if ts > 0 else f"down-graft {abs(ts):.1f} mm (down)")
        else:
            out.append(f"up {abs(ts):.1f} mm" if ts > 0 else f"down {abs(ts):.1f} mm")
    if abs(tl) >= MIN_MM:
        out.append(f"shift {abs(tl):.1f} mm to the patient's {'right' if tl > 0 else 'left'}")
    if seg.angle != 0.0:
        rv = np.degrees(seg.angle) * np.asarray(seg.axis, float)
        pitch, roll, yaw = float(rv @ lat), float(rv @ ant), float(rv @ sup)
        said = []
        if abs(pitch) >= MIN_DEG:
            said.append(f"rotate {abs(pitch):.1f}° {'counter-clockwise' if pitch > 0 else 'clockwise'} in profile"
                        + ("" if short else " (seen from the patient's right, face to the right)"))
        if abs(roll) >= MIN_DEG:
            said.append(f"roll {abs(roll):.1f}° (the patient's {'right' if roll > 0 else 'left'} side down)")
        if abs(yaw) >= MIN_DEG:
            said.append(f"turn {abs(yaw):.1f}° (the front towards the patient's {'left' if yaw > 0 else 'right'})")
        if sum(abs(x) >= MIN_DEG for x in (pitch, roll, yaw)) > 1 and not short:
            said = [s + " (component of a rotation about an oblique axis)" for s in said]
        out += said
    return out or ["no move"]


def describe_plan(text, frame, short=False):
    """[(segment name, [patient's terms], raw move)] of a plan's TOML text; [] when it is not a plan."""
    segments = plan_segments(text)
    if segments is None:
        return []
    return [(seg.name, patient_terms(seg, frame, short), raw_move(seg)) for seg in segments]
