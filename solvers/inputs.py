"""What `simulate` checks in a model before any work: every number finite, every
index array inside its target, the range-map geometry usable. A bad model is
one line naming the dataset (InputError), not NaN in the result or a traceback.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from facepetsc.errors import InputError

__all__ = ["validate_model"]

# datasets (when present) that must be finite: positions, parameters, stiffness
FINITE = ("mesh/uv", "skin/vertices", "skull/vertices", "skin/normals", "skin/area_weight", "springs/stiffness",
          "range/theta", "range/z", "bone/vertices")
# index arrays: dataset -> (the dataset whose first axis they index)
INDEX = {"mesh/triangles": "mesh/uv", "springs/skin_vertex": "skin/vertices",
         "springs/skull_vertex": "skull/vertices", "bone/triangles": "bone/vertices"}
RANGE_ATTRS = ("reference_radius", "theta_seam", "axis_xy")


def _first_bad(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask.reshape(len(mask), -1).any(axis=1))[0])


def validate_model(model: Mapping[str, Any], path: str = "model") -> None:
    """InputError naming the first problem of a model dict (schema.read_model's)."""
    for name in FINITE:
        if name in model:
            a = np.asarray(model[name])
            if a.dtype.kind not in "fiu":
                raise InputError(f"{path}: /{name} holds {a.dtype} values, not numbers")
            bad = ~np.isfinite(a.astype(float))
            if bad.any():
                raise InputError(f"{path}: /{name} holds NaN/Inf (first at row {_first_bad(bad)}, "
                                 f"{int(bad.sum())} values in all)")
    for name, target in INDEX.items():
        if name not in model or target not in model:
            continue
        idx = np.asarray(model[name])
        n = len(model[target])
        if idx.dtype.kind not in "iu":
            raise InputError(f"{path}: /{name} holds {idx.dtype} values, not integer indices")
        outside = (idx < 0) | (idx >= n)
        if outside.any():
            i = _first_bad(outside)
            raise InputError(f"{path}: /{name} row {i} is {idx[i].tolist()}, outside 0..{n - 1} "
                             f"(/{target} has {n} rows; {int(outside.sum())} bad in all)")
    springs = [name for name in ("springs/skin_vertex", "springs/skull_vertex", "springs/stiffness") if name in model]
    lengths = {name: len(model[name]) for name in springs}
    if len(set(lengths.values())) > 1:
        raise InputError(f"{path}: the spring arrays differ in length: {lengths}")
    if "springs/stiffness" in model and (np.asarray(model["springs/stiffness"]) < 0).any():
        i = int(np.flatnonzero(np.asarray(model["springs/stiffness"]) < 0)[0])
        raise InputError(f"{path}: /springs/stiffness row {i} is negative ({model['springs/stiffness'][i]})")
    ra = model.get("range_attrs") or {}
    if "range/skin" in model:
        missing = [k for k in RANGE_ATTRS if k not in ra]
        if missing:
            raise InputError(f"{path}: /range lacks the attribute(s) {missing}")
    for key in RANGE_ATTRS:
        if key in ra:
            try:
                v = np.asarray(ra[key], dtype=float)
            except (TypeError, ValueError):
                raise InputError(f"{path}: /range attribute {key} = {ra[key]!r} is not a number") from None
            if not np.all(np.isfinite(v)):
                raise InputError(f"{path}: /range attribute {key} holds NaN/Inf")
    if "reference_radius" in ra and not float(np.asarray(ra["reference_radius"], dtype=float)) > 0:
        raise InputError(f"{path}: /range attribute reference_radius = {ra['reference_radius']} must be > 0 "
                         "(u = R theta)")
    if "axis_xy" in ra and np.asarray(ra["axis_xy"]).shape != (2,):
        raise InputError(f"{path}: /range attribute axis_xy must hold 2 numbers")
