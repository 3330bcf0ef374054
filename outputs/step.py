"""The step of a result file that render and export show, read through
facepetsc.results.ResultFile and checked."""
from __future__ import annotations

import os
from typing import Any

from facepetsc.results import ResultFile


def load_step(path: str | os.PathLike, step: int | None = None, skull: bool = False) -> dict[str, Any]:
    """What render/export need from a result file, validated.

    step: 1-based step number, default the last one written. Returns a dict:
    triangles, skin_before, skin_after, displacement, step, steps_done,
    free (or None), fraction, skull_before/skull_after (when skull)."""
    with ResultFile(path) as result:
        st = result.step(step, skull=skull)
        out = {"triangles": result.triangles, "skin_before": result.initial_skin, "skin_after": st["skin"],
               "displacement": st["displacement"], "step": st["step"], "steps_done": result.steps_done,
               "free": result.free, "fraction": st["fraction"]}
        if skull:
            out["skull_before"], out["skull_after"] = st["skull_before"], st["skull"]
    return out
