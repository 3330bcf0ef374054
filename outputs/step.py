"""The step of a result file that render and export show, read through
facepetsc.results.ResultFile and checked."""
from __future__ import annotations

import os
from typing import Any

import numpy as np

from facepetsc.results import ResultFile, step_name
from facepetsc.schema import coordinate_frame

from .landmarks import anatomical_frame, moved_bone


def _text(value: Any) -> str:
    return value.decode(errors="replace") if isinstance(value, bytes) else str(value or "")


def load_step(path: str | os.PathLike, step: int | None = None, skull: bool = False) -> dict[str, Any]:
    """What render/export need from a result file, validated.

    step: 1-based step number, default the last one written. Returns a dict:
    triangles, skin_before, skin_after, displacement, step, steps_done,
    free (or None), fraction, frame (anterior, superior, lateral), coordinate_frame
    ((name, words): schema.coordinate_frame), plan (TOML
    text), model_path; with skull: bone (vertices, triangles, segment, moved)
    when the result holds the bone surface, else skull_before/skull_after
    (the spring attachment points)."""
    with ResultFile(path) as result:
        has_bone = "bone/vertices" in result.h5 and "bone/triangles" in result.h5
        st = result.step(step, skull=skull and not has_bone)
        out = {"triangles": result.triangles, "skin_before": result.initial_skin, "skin_after": st["skin"],
               "displacement": st["displacement"], "step": st["step"], "steps_done": result.steps_done,
               "free": result.free, "fraction": st["fraction"], "frame": anatomical_frame(result.attrs),
               "coordinate_frame": coordinate_frame(result.attrs),
               "plan": _text(result.attrs.get("plan", "")), "model_path": _text(result.attrs.get("model_path", "")),
               "bone": None}
        if skull and has_bone:
            g = result.h5[step_name(st["step"])]
            bv = result.h5["bone/vertices"][()].astype(float)
            seg = result.h5["bone/segment"][()].astype(np.int64) if "bone/segment" in result.h5 else None
            transforms = g["segment_transforms"][()] if "segment_transforms" in g else g.attrs.get("segment_transforms")
            out["bone"] = {"vertices": bv, "triangles": result.h5["bone/triangles"][()].astype(np.int64),
                           "segment": seg, "moved": moved_bone(bv, seg, transforms)}
        elif skull:
            out["skull_before"], out["skull_after"] = st["skull_before"], st["skull"]
    return out
