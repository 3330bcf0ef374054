"""`facepetsc preprocess` (CT -> model.h5) and `facepetsc phantom` (synthetic CT).

The options come from facepetsc.preprocess.defaults.PARAMETERS (the one table
of defaults); the pipeline is facepetsc.preprocess.pipeline."""
from __future__ import annotations

import argparse
import ast
import importlib.util

import numpy as np

from facepetsc.preprocess.defaults import PARAMETERS, flag, params_from_options, parse_numbers

# the pipeline (pydicom, VTK, scikit-image: half a second to import) is imported by the
# commands that run it, so `facepetsc simulate` and the others do not pay for it


def module_doc(name: str) -> str | None:
    """A module's docstring without importing it (for --help)."""
    with open(importlib.util.find_spec(name).origin, encoding="utf-8") as f:
        return ast.get_docstring(ast.parse(f.read()))


def cmd_preprocess(args: argparse.Namespace) -> int:
    from facepetsc.preprocess import pipeline
    params = params_from_options(vars(args))
    model, info = pipeline.run_pipeline(args.input, params)
    pipeline.write_model(args.out, model, info)
    m = info["mesh"]
    print(f"{args.out}: {len(model['mesh/uv'])} vertices, {len(model['mesh/triangles'])} triangles "
          f"(deviation RMS {m['deviation_rms_mm']:.3f} mm, max {m['deviation_max_mm']:.3f} mm, "
          f"min angle {m['min_angle_deg']:.1f} deg), {len(model['springs/stiffness'])} springs, "
          f"{info['misses']} skull misses; {info['volume'].note}")
    face = info["params"].get("face_range")
    if face:
        print(f"face range (automatic, from the frontal profile): nose tip at z = {face['nose_tip_z_mm']:.1f} mm, "
              f"chin end {face['chin_end_z_mm']:.1f} mm, forehead end {face['forehead_end_z_mm']:.1f} mm "
              f"({face['frame']}, {face['slices']} slices)")
    print("stage seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in info["times"].items()))
    return 0


def cmd_phantom(args: argparse.Namespace) -> int:
    from facepetsc.preprocess import pipeline
    from facepetsc.preprocess.phantom import Phantom, write_phantom
    shape = [int(v) for v in parse_numbers(args.shape, 3, "--shape")]
    spacing = parse_numbers(args.spacing, 3, "--spacing")
    # the volume and the float temporaries of its surfaces (~16 bytes a voxel)
    pipeline.check_memory(16.0 * float(np.prod(np.asarray(shape, dtype=float))), f"--shape {args.shape}")
    write_phantom(args.out, Phantom(shape, spacing), noise_hu=args.noise, metal=args.metal, seed=args.seed)
    print(f"{args.out}: phantom {shape[0]}x{shape[1]}x{shape[2]} (z, y, x), spacing {spacing} mm, HU")
    return 0


def _default_text(value) -> str:
    if isinstance(value, (tuple, list)):
        return ",".join(f"{v:g}" for v in value)
    return str(value)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("preprocess", help="CT volume (DICOM dir, NIfTI, NRRD, .npz, .h5) -> model.h5",
                              description=module_doc("facepetsc.preprocess.pipeline"))
    p.add_argument("input", help="DICOM directory (a series or multi-frame CT), .nii/.nii.gz/.nrrd/.nhdr, "
                                 ".npz (volume, spacing_mm) or .h5 (volume)")
    p.add_argument("--out", required=True, help="model file to write (HDF5)")
    # every option defaults to None (= not given): the table's default applies
    for name, par in PARAMETERS.items():
        help_text = par.help
        if par.default is not None and "default" not in help_text:
            help_text += f" (default {_default_text(par.default)})"
        p.add_argument(flag(name), dest=name, default=None, type=str if par.text else par.type,
                       choices=par.choices, help=help_text)
    p.set_defaults(func=cmd_preprocess)

    q = subparsers.add_parser("phantom", help="write a synthetic head CT with known surfaces")
    q.add_argument("--out", required=True, help="ct.npz, ct.h5, ct.nii(.gz), ct.nrrd or a directory (DICOM series)")
    q.add_argument("--shape", default="48,96,96", help="nz,ny,nx")
    q.add_argument("--spacing", default="2,1,1", help="sz,sy,sx mm")
    q.add_argument("--noise", type=float, default=0.0, help="Gaussian noise sigma (HU)")
    q.add_argument("--metal", action="store_true", help="add metal-like streaks at the jaw")
    q.add_argument("--seed", type=int, default=0)
    q.set_defaults(func=cmd_phantom)
