"""`facepetsc plan new|show`: plan tools in the surgeon's terms (docs/plan.md).

`plan new MODEL --preset lefort1 --advance 5 --impact 2 --out plan.toml` writes a commented plan a
user edits (the preset's segment(s), the moves in clinical words, what they become on this model as
comments), checked on the model first; `plan show MODEL PLAN --out plan.png` draws it on the skull
(outputs/plan_show.py). The group takes more sub-commands: each registers in `register`'s `sub`.
"""
from __future__ import annotations

import argparse
import os

import numpy as np

PRESET_SEGMENTS = {"lefort1": (("maxilla", "lefort1"),), "bsso": (("mandible", "bsso"),),
                   "genioplasty": (("chin", "genioplasty"),), "bimax": (("maxilla", "lefort1"), ("mandible", "bsso"))}
TITLES = {"lefort1": "Le Fort I", "bsso": "BSSO", "genioplasty": "Genioplasty",
          "bimax": "Bimaxillary (Le Fort I + BSSO)"}
MOVES = (("advance", "advance_mm", "mm", "forward along the Frankfort horizontal; negative: set back"),
         ("impact", "impact_mm", "mm", "up; negative: down (a down-graft)"),
         ("shift", "shift_mm", "mm", "to the patient's left; negative: to the right"),
         ("pitch", "pitch_deg", "degree", "counter-clockwise seen from the patient's right, face to the right "
                                          "(about the condyles: the chin forward and up)"),
         ("yaw", "yaw_deg", "degree", "the front towards the patient's left"),
         ("roll", "roll_deg", "degree", "the patient's right side down"))


def _num(v):
    return f"{float(v):.6g}" if float(v) != int(float(v)) else f"{float(v):.1f}"


def _vec(v):
    return "[" + ", ".join(f"{float(x):.3f}" for x in v) + "]"


def plan_new_text(args, model) -> str:
    """The commented TOML of `plan new`, checked to resolve on the model."""
    from facepetsc.errors import InputError
    from facepetsc.solvers.osteotomy import PRESETS
    from facepetsc.solvers.plan import parse_plan, resolve_plan
    asked = [(key, getattr(args, opt)) for opt, key, _, _ in MOVES if getattr(args, opt)]
    rotates = any(k.endswith("_deg") for k, _ in asked)
    if not asked:
        raise InputError("plan new: give a move (--advance, --impact, --shift, --pitch, --yaw or --roll)")
    if rotates and args.pivot is None:
        raise InputError("plan new: a rotation (--pitch, --yaw, --roll) needs --pivot (a bone landmark, condyles or "
                         "incisors)")
    said = ", ".join(f"{opt} {_num(getattr(args, opt))} {'mm' if unit == 'mm' else 'degrees'}"
                     for opt, _, unit, _ in MOVES if getattr(args, opt))
    lines = [f"# {TITLES[args.preset]}: {said}.",
             f"# Written by `facepetsc plan new` for {os.path.basename(args.model)}; edit any value (every key,",
             "# its unit, range, default and sign: docs/plan.md). The moves are in the patient's clinical frame",
             "# (the Frankfort horizontal and the mid-sagittal plane), whatever the scanner did; the presets'",
             "# planes come from the model's bone landmarks (facepetsc landmarks --bone MODEL).",
             "# Check it: facepetsc plan show MODEL PLAN --out plan.png",
             ""]
    if args.preset == "bimax":
        lines += ["# Bimaxillary: both segments get the same move here (the jaws moved as one); edit each.", ""]
    for name, preset in PRESET_SEGMENTS[args.preset]:
        rule, _, cut0, back0 = PRESETS[preset]
        lines += ["[[segment]]", f'name = "{name}"', f'preset = "{preset}"    # {rule}']
        cut = args.cut_mm if args.cut_mm is not None else cut0
        lines.append(f"cut_mm = {_num(cut)}" + ("" if args.cut_mm is not None else "    # the rule of thumb; move the "
                                                 "cut by editing it"))
        if back0 is not None or args.back_mm is not None:
            back = args.back_mm if args.back_mm is not None else back0
            lines.append(("" if args.back_mm is not None or preset != "lefort1" else "# ") + f"back_mm = {_num(back)}"
                         + ("    # without it: the plane through the PNS (this many mm behind the upper incisal tip "
                            "when the model has no PNS)" if preset == "lefort1" and args.back_mm is None else ""))
        for opt, key, unit, sign in MOVES:
            value = getattr(args, opt)
            lines.append(("" if value else "# ") + f"{key} = {_num(value or 0.0)}    # {unit}: {sign}")
        if args.pivot is not None:
            lines.append(f'pivot = "{args.pivot}"    # the rotations\' centre')
        lines.append("")
    margin = 30.0 if args.preset in ("lefort1", "bimax") else 20.0
    lines += ["[boundary]", 'mode = "auto"', f"margin_mm = {margin:.1f}    # the free skin reaches this far beyond "
              "the moving bone", "", "[loading]", "steps = 1", 'spring_model = "tissue"', ""]
    text = "\n".join(lines)
    # checked on the model now, and what it becomes said as comments
    plan = resolve_plan(parse_plan(text), model)
    plan.check_moves()
    notes = ["# On this model the presets and moves become (the job resolves them again, the same way):"]
    for seg in plan.segments:
        part = f"the {seg.part} part's bone in " if seg.part else ""
        notes.append(f"#   {seg.name}: {part}half-spaces " + "; ".join(
            f"(p - {_vec(h.point_mm)}) . {_vec(h.unit_normal)} >= 0" for h in seg.halfspaces))
        move = f"#   {seg.name}: translation_mm = {_vec(seg.translation_mm)}"
        if seg.angle:
            move += (f", rotation_deg = {np.degrees(seg.angle):.3f} about {_vec(seg.axis)} through "
                     f"{_vec(seg.rotation_center_mm)}")
        notes.append(move)
    return text + "\n".join(notes) + "\n"


def cmd_plan_new(args: argparse.Namespace) -> int:
    from facepetsc.schema import atomic_write_text, read_model
    text = plan_new_text(args, read_model(args.model))
    if args.out:
        atomic_write_text(args.out, text)
    else:
        print(text, end="")
    return 0


def plan_picture(model, plan, title):
    """outputs.plan_show.PlanPicture of a resolved plan on the model."""
    from facepetsc.errors import InputError
    from facepetsc.outputs.plan_show import PlanPicture, SegmentPicture
    from facepetsc.outputs.plan_terms import patient_terms
    from facepetsc.preprocess.bone_landmarks import LANDMARKS
    from facepetsc.schema import clinical_frame
    from facepetsc.solvers.osteotomy import landmarks_of
    if "bone/vertices" not in model:
        raise InputError("plan show: the model holds no bone surface")
    frame = clinical_frame(model.get("attrs", {}))
    vertices = np.asarray(model["bone/vertices"], float)
    segment = plan.segment_of(vertices, model.get("bone/label"))
    marks = landmarks_of(model)
    labels = {name: label for name, label, _, _ in LANDMARKS}
    mark_seg = plan.segment_of(np.array(list(marks.values())).reshape(-1, 3), None) if marks else []
    segments = []
    for s, seg in enumerate(plan.segments):
        inside = [p for p, m in zip(marks.values(), mark_seg) if m == s]
        if not inside and np.any(segment == s):
            inside = [vertices[segment == s].mean(axis=0)]
        arrows = [(p, seg.transform(np.asarray(p)[None])[0]) for p in inside]
        words = ", ".join(patient_terms(seg, (frame[1], frame[2], -frame[3]), short=True))
        segments.append(SegmentPicture(seg.name, words, [(h.point_mm, h.unit_normal) for h in seg.halfspaces],
                                       seg.rotation_center_mm if seg.angle else None, arrows))
    return PlanPicture(vertices, segment, frame[:4], segments, {labels[k]: v for k, v in marks.items()}, title)


def cmd_plan_show(args: argparse.Namespace) -> int:
    from facepetsc.outputs.plan_show import draw_plan
    from facepetsc.outputs.plan_terms import plan_title
    from facepetsc.schema import read_model
    from facepetsc.solvers.plan import load_plan
    model = read_model(args.model)
    plan = load_plan(args.plan, model)
    title = plan_title(plan.text)[0]
    draw_plan(plan_picture(model, plan, title), args.out)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    from facepetsc.solvers.plan import LANDMARK_NAMES as NAMES
    p = subparsers.add_parser("plan", help="plan tools: a new plan in clinical words, the plan on the skull")
    sub = p.add_subparsers(dest="plan_command", metavar="PLAN_COMMAND", required=True)
    q = sub.add_parser("new", help="a commented plan from a preset and moves in the patient's terms (docs/plan.md)")
    q.add_argument("model", help="model.h5 (its bone landmarks place the preset's cuts)")
    q.add_argument("--preset", required=True, choices=sorted(PRESET_SEGMENTS), help="the osteotomy")
    for opt, key, unit, sign in MOVES:
        q.add_argument(f"--{opt}", type=float, default=0.0, metavar="MM" if unit == "mm" else "DEG",
                       help=f"{key}: {sign}")
    q.add_argument("--pivot", default=None, choices=list(NAMES) + ["condyles", "incisors"],
                   help="the rotations' centre: a bone landmark, condyles or incisors")
    q.add_argument("--cut-mm", dest="cut_mm", type=float, default=None, help="the preset's cut_mm (docs/plan.md)")
    q.add_argument("--back-mm", dest="back_mm", type=float, default=None, help="the preset's back_mm")
    q.add_argument("--out", default=None, help="plan.toml (default: printed)")
    q.set_defaults(func=cmd_plan_new)
    q = sub.add_parser("show", help="the plan on the skull: segments coloured, cut planes, pivot, moves (PNG)")
    q.add_argument("model", help="model.h5")
    q.add_argument("plan", help="plan.toml")
    q.add_argument("--out", required=True, help="plan.png")
    q.set_defaults(func=cmd_plan_show)
