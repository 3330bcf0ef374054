"""`facepetsc render`, `facepetsc export` and `facepetsc inspect`: result files made
visible, exported and summarised (facepetsc.outputs)."""
from __future__ import annotations

import argparse

from facepetsc.outputs.export import FORMATS

# render (OpenCV, VTK) and inspect are imported by their handlers: other commands start without them


def cmd_render(args: argparse.Namespace) -> int:
    from facepetsc.outputs.render import parse_size, render_result
    render_result(args.file, args.out, step=args.step, size=parse_size(args.size), skull=args.skull)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from facepetsc.outputs.export import export_result
    source = args.file
    if args.full_bone:  # the whole bone surface instead of its display mesh (outputs/step.py)
        from facepetsc.outputs.step import load_result
        source = load_result(args.file, args.step, skull=args.skull, full_bone=True)
    export_result(source, args.format, step=args.step, out=args.out, skull=args.skull)
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from facepetsc.outputs.inspect import summarise
    for line in summarise(args.file):
        print(line)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("render", help="PNG of the face before/after (profile, frontal), "
                                             "the signed distance and the mid-sagittal profile")
    p.add_argument("file", help="result.h5")
    p.add_argument("--out", required=True, help="PNG to write (e.g. prediction.png)")
    p.add_argument("--step", type=int, default=None, help="step K (1-based; default the last)")
    p.add_argument("--size", default="1800x1200", help="image WIDTHxHEIGHT in pixels (default 1800x1200)")
    p.add_argument("--skull", action="store_true",
                   help="add a row with the bone surface before/after (the attachment points when no bone is stored)")
    p.set_defaults(func=cmd_render)

    p = subparsers.add_parser("export", help="skin (and bone) before/after as PLY, OBJ, STL, glTF (.glb) or VTP")
    p.add_argument("file", help="result.h5")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("--step", type=int, default=None, help="step K (1-based; default the last)")
    p.add_argument("--out", default=None,
                   help="an existing folder (DIR or DIR/: a missing one is refused, never made) or a file-name "
                        "prefix in an existing folder; default beside the result")
    p.add_argument("--skull", action="store_true",
                   help="the bone surface too (ply/obj/stl: the attachment points when no bone is stored); a "
                        "display mesh of at most 50k triangles unless --full-bone")
    p.add_argument("--full-bone", action="store_true", help="with --skull: the whole bone surface, not decimated")
    p.set_defaults(func=cmd_export)

    p = subparsers.add_parser("inspect", help="human summary of a model.h5 / result.h5 (any project HDF5 file)")
    p.add_argument("file", help="HDF5 file")
    p.set_defaults(func=cmd_inspect)
