"""The preprocess parameters, written once: default, command-line flag and help.

`facepetsc preprocess` builds its options from PARAMETERS, run_pipeline reads
the same defaults through default_params(): a default changes in one place.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from facepetsc.errors import InputError

from . import tissue

# where the face looks -> its ray angle theta (x = cos, y = sin)
FACE_DIRECTIONS = {"-y": -np.pi / 2, "+y": np.pi / 2, "-x": np.pi, "+x": 0.0}


@dataclass(frozen=True)
class Parameter:
    """One pipeline parameter. `text` parameters are given on the command line as
    text and turned into their value by `parse`; `flag=False`: not an option."""
    default: Any
    help: str
    type: Callable = float
    text: bool = False
    flag: bool = True
    choices: tuple | None = None


def parse_numbers(text: str, n: int, what: str) -> list[float]:
    try:
        vals = [float(s) for s in str(text).split(",")]
    except ValueError:
        raise InputError(f"{what}: not a comma-separated list of numbers: {text!r}") from None
    if len(vals) != n:
        raise InputError(f"{what}: expected {n} numbers, got {len(vals)} ({text!r})")
    return vals


PARAMETERS: dict[str, Parameter] = {
    "intensity_offset": Parameter(
        None, "added to raw values to get HU (default: 0 for DICOM after rescale, the file's own "
        "'intensity_offset' if present, -1024 for the shipped cthead.npz of the University of "
        "North Carolina; otherwise required)"),
    "slice_tol": Parameter(0.01, "DICOM: tolerated relative slice-step deviation"),
    "series": Parameter(None, "DICOM: the SeriesInstanceUID to read from a folder that holds several", type=str),
    "allow_modality": Parameter(None, "DICOM: also read images of this modality (e.g. OT) as HU; CT always",
                                type=str),
    "labels": Parameter(None, "label map on the CT grid (NIfTI/NRRD with the CT's geometry, e.g. from 3D "
                              "Slicer; .npz 'labels' for an .npz/.h5 CT): plan segments can name a label",
                        type=str),
    "air_threshold": Parameter(-400.0, "air/tissue HU threshold (body mask, skin)"),
    "bone_threshold": Parameter(300.0, "bone HU threshold"),
    "thresholds": Parameter(None, "5 increasing HU upper bounds of air,dark_fat,bright_fat,muscle,skin "
                                  "(default: histogram GMM)", text=True),
    "stiffness": Parameter(None, "e.g. skin=200,muscle=100,bright_fat=20,dark_fat=10 (default: seed Table 1)",
                           text=True),
    "body_opening_mm": Parameter(3.0, "radius of the body-mask opening"),
    "face_reconstruct_mm": Parameter(30.0, "on the face side, give back the thin tissue the opening removed "
                                           "within this distance of the opened mask (0: off)"),
    "dtheta_deg": Parameter(None, "ray angular step (default: ~0.77 voxel at the mean radius)"),
    "face_direction": Parameter("-y", "where the face looks in an .npz/.h5 volume (DICOM, NIfTI, NRRD: "
                                      "from their orientation)", type=str, choices=tuple(sorted(FACE_DIRECTIONS))),
    "z_range_mm": Parameter(None, "ZMIN,ZMAX mm of the meshed slices along the model's z (LPS z for DICOM, "
                                  "NIfTI, NRRD; slice index x spacing for .npz/.h5; default: automatic "
                                  "chin..forehead)", text=True),
    "spike_mm": Parameter(2.0, "spike filter: max distance from the local median"),
    "spike_window": Parameter((3, 9), "spike filter window (slices, rays)", text=True),
    "metal_hu": Parameter(2000.0, "metal (streak source) HU threshold"),
    "metal_min_voxels": Parameter(20, "a slice with at least this many metal voxels gets the streak repair "
                                      "of its skin rays", type=int),
    "max_deviation_mm": Parameter(0.5, "mesh thinning threshold"),
    "triangles": Parameter(None, "mesh triangle budget instead of --max-deviation-mm (e.g. 2500, 7000, 39000)",
                           type=int),
    "coarse": Parameter(8, "initial grid stride of the mesh refinement", type=int),
    "max_spring_length_mm": Parameter(40.0, "farthest bone a skin vertex attaches to: beyond it, a miss "
                                            "(the vertex is held by the surface alone)"),
    "enamel_hu": Parameter(1900.0, "teeth: enamel HU threshold (cortical bone stays below it)"),
    "teeth_depth_mm": Parameter(90.0, "teeth: enamel counts only within this depth behind the most anterior "
                                      "bone (the petrous bone is dense too)"),
    "stiffness_step_mm": Parameter(None, "stiffness sampling (default quarter voxel)"),
    "canny": Parameter((40, 120), "Canny low,high thresholds on the 8-bit soft-tissue window", text=True),
    "chart": Parameter("capsule", "the skin's (u, v) chart: 'capsule' (the cylinder's rays down to the chin, then "
                                  "rays fanning down under the chin and the front of the neck: docs/preprocess.md) "
                                  "or 'cylinder' (rays about the axis, chin to forehead); with --z-range the "
                                  "cylinder's rows over that range, no fan", type=str,
                       choices=("capsule", "cylinder")),
    "neck_rise_mm": Parameter(25.0, "capsule chart: the rays start to turn this far above the chin's end"),
    "neck_pivot_back_mm": Parameter(20.0, "capsule chart: the fan's pivot lies this far behind the axis (away from "
                                          "the face), so the rays in front reach down the neck"),
    "neck_ramp_mm": Parameter(10.0, "capsule chart: length in v of the rays' C1 turn from horizontal to the fan"),
    "neck_max_tilt_deg": Parameter(60.0, "capsule chart: the fan's largest tilt below the horizontal (it also ends "
                                         "at the last row whose every ray meets skin inside the scan)"),
}

# command-line spelling where it is not the parameter name with dashes
FLAGS = {"z_range_mm": "--z-range"}


def flag(name: str) -> str:
    return FLAGS.get(name, "--" + name.replace("_", "-"))


def default_params(**over: Any) -> dict[str, Any]:
    """The parameter dict run_pipeline takes: the defaults with `over` applied."""
    unknown = set(over) - set(PARAMETERS)
    if unknown:
        raise InputError(f"preprocess: unknown parameters {sorted(unknown)}")
    p = {name: par.default for name, par in PARAMETERS.items()}
    p.update(over)
    if p["face_direction"] not in FACE_DIRECTIONS:
        raise InputError(f"--face-direction must be one of {sorted(FACE_DIRECTIONS)}")
    return p


def parse_text(name: str, text: str) -> Any:
    """The value of a `text` parameter given on the command line."""
    what = flag(name)
    if name == "thresholds":
        return tissue.parse_thresholds(text)
    if name == "stiffness":
        return tissue.parse_stiffness(text)
    if name == "z_range_mm":
        zr = parse_numbers(text, 2, what)
        if zr[1] <= zr[0]:
            raise InputError(f"{what}: need ZMIN < ZMAX, got {text}")
        return zr
    if name == "spike_window":
        return tuple(int(v) for v in parse_numbers(text, 2, what))
    if name == "canny":
        return tuple(parse_numbers(text, 2, what))
    raise InputError(f"preprocess: {name} is not a text parameter")


# lengths, steps and counts: > 0 (POSITIVE) or >= 0 (NON_NEGATIVE); a bad one is named before any work
POSITIVE = ("dtheta_deg", "spike_mm", "max_deviation_mm", "coarse", "max_spring_length_mm", "trace_step_mm",
            "stiffness_step_mm", "slice_tol")
NON_NEGATIVE = ("body_opening_mm", "face_reconstruct_mm", "metal_min_voxels", "teeth_depth_mm")


def check_ranges(values: Mapping[str, Any]) -> None:
    """InputError for a NaN/Inf number or one outside its range (POSITIVE, NON_NEGATIVE, --triangles >= 2)."""
    for name, v in values.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        if not math.isfinite(v):
            raise InputError(f"{flag(name)}: must be a finite number, got {v}")
        if name in POSITIVE and not v > 0:
            raise InputError(f"{flag(name)}: must be > 0, got {v:g}")
        if name in NON_NEGATIVE and not v >= 0:
            raise InputError(f"{flag(name)}: must be >= 0, got {v:g}")
        if name == "triangles" and v < 2:
            raise InputError(f"{flag(name)}: a triangle budget must be >= 2, got {v}")


def params_from_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """Parameters from command-line values (None = not given: the default)."""
    given = {name: options[name] for name in PARAMETERS if options.get(name) is not None}
    if "triangles" in given and "max_deviation_mm" in given:
        raise InputError("give either --max-deviation-mm or --triangles, not both")
    check_ranges(given)
    over = {name: parse_text(name, v) if PARAMETERS[name].text else v for name, v in given.items()}
    if over.get("thresholds") is not None:
        over["bone_threshold"] = float(over["thresholds"][-1])
    return default_params(**over)
