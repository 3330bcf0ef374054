"""`facepetsc landmarks`, `facepetsc compare`, `facepetsc report`: what a surgeon
reads (facepetsc.outputs.landmarks, .compare, .report)."""
from __future__ import annotations

import argparse

# the outputs (VTK, OpenCV) are imported by the handlers: other commands start without them


def cmd_landmarks(args: argparse.Namespace) -> int:
    from facepetsc.outputs import landmarks
    from facepetsc.schema import atomic_write_text
    if args.png and not args.bone:
        from facepetsc.errors import InputError
        raise InputError("--png draws the bone landmarks of a model: give --bone")
    if args.bone:
        from facepetsc.outputs import bone_landmarks
        rows, frame = bone_landmarks.model_bone_landmarks(args.file)
        if args.png:
            bone_landmarks.landmark_picture(args.file, args.png)
        text = bone_landmarks.csv_text(rows) if args.csv else bone_landmarks.text_table(rows, frame) + "\n"
        if args.csv and args.out:
            atomic_write_text(args.out, text)
        else:
            print(text, end="")
        return 0
    rows, info = landmarks.result_landmarks(args.file, step=args.step)
    if not args.csv:
        print(landmarks.text_table(rows, info))
    elif args.out:
        atomic_write_text(args.out, landmarks.csv_text(rows))
    else:
        print(landmarks.csv_text(rows), end="")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from facepetsc.outputs import compare
    result = compare.compare_results(args.a, args.b, args.step_a, args.step_b)
    print(compare.json_text(result) if args.json else compare.text_table(result))
    if args.png:
        compare.render_difference(result, args.png)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from facepetsc.outputs import report
    from facepetsc.outputs.render import parse_size
    report.build_report(args.file, args.out, reference=args.reference, step=args.step, size=parse_size(args.size),
                        case_label=args.case_label)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("landmarks", help="soft-tissue landmark movements (mm) and soft/hard ratios")
    p.add_argument("file", help="result.h5 (with --bone: model.h5)")
    p.add_argument("--bone", action="store_true", help="the bone landmarks a model holds, in the model's "
                   "coordinates and the clinical frame (docs/landmarks.md)")
    p.add_argument("--png", default=None, help="with --bone: the landmarks labelled on the skull, profile and "
                   "frontal views (PNG)")
    p.add_argument("--step", type=int, default=None, help="step K (1-based; default the last)")
    p.add_argument("--csv", action="store_true", help="CSV instead of the text table")
    p.add_argument("--out", default=None, help="with --csv: write the CSV to this file instead of stdout")
    p.set_defaults(func=cmd_landmarks)

    p = subparsers.add_parser("compare", help="difference of two results over the free skin and per face region")
    p.add_argument("a", help="result A (its skin is the reference mesh)")
    p.add_argument("b", help="result B (its displacement is carried onto A's skin)")
    p.add_argument("--step-a", type=int, default=None, help="step of A (default the last)")
    p.add_argument("--step-b", type=int, default=None, help="step of B (default the last)")
    p.add_argument("--json", action="store_true", help="JSON instead of the text table")
    p.add_argument("--png", default=None, help="also draw the difference map into this PNG (its folder must exist)")
    p.set_defaults(func=cmd_compare)

    p = subparsers.add_parser("report", help="one self-contained HTML report of a result (pictures embedded)")
    p.add_argument("file", help="result.h5")
    p.add_argument("--out", required=True, help="HTML file to write (e.g. report.html)")
    p.add_argument("--step", type=int, default=None, help="step K (1-based; default the last)")
    p.add_argument("--size", default="1500x1000", help="prediction picture WIDTHxHEIGHT (default 1500x1000)")
    p.add_argument("--reference", default=None,
                   help="a second result (e.g. the volumetric one) to compare with: adds the comparison table")
    p.add_argument("--case-label", default=None,
                   help="a label for the case shown in the title (none by default: nothing names the patient)")
    p.set_defaults(func=cmd_report)
