"""The patient's clinical frame: the Frankfort horizontal and the mid-sagittal plane.

left = the mid-sagittal plane's normal, towards the patient's left; anterior =
the direction from the porions' midpoint to the orbitales' midpoint, in the
mid-sagittal plane (the Frankfort horizontal, Frankfurt 1884: porion to
orbitale); superior = anterior x left, so (anterior, superior, left) is
right-handed as LPS's (-y, +z, +x) is. The origin: the porions' midpoint on the
mid-sagittal plane. Without both porions and both orbitales the frame falls
back to the scanner's face and head directions in the mid-sagittal plane (said
so in `source`); without a mid-sagittal plane, to the scanner's axes.
"""
from __future__ import annotations

import numpy as np

FRANKFORT = "Frankfort horizontal (porion-orbitale) and the mid-sagittal plane"


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def clinical_frame(left, plane_point, orbitales, porions, anterior_guess, superior_guess):
    """(origin, anterior, superior, left, source) in the landmarks' coordinates.

    left: the mid-sagittal plane's normal (None: no plane); orbitales, porions: the two sides' positions
    (None where not found); anterior_guess, superior_guess: the scanner's directions."""
    a0, s0 = _unit(anterior_guess), _unit(superior_guess)
    no_plane = left is None
    if no_plane:
        left, plane_point = np.cross(s0, a0), np.zeros(3)
    left = _unit(left)
    ok = all(p is not None for p in (*orbitales, *porions))
    if ok:
        po = 0.5 * (np.asarray(porions[0]) + np.asarray(porions[1]))
        orb = 0.5 * (np.asarray(orbitales[0]) + np.asarray(orbitales[1]))
        fh = orb - po
        fh = fh - (fh @ left) * left
        if np.linalg.norm(fh) > 20.0 and _unit(fh) @ a0 > 0.5:
            anterior = _unit(fh)
            origin = po - ((po - plane_point) @ left) * left
            return origin, anterior, np.cross(anterior, left), left, FRANKFORT
        reason = "the Frankfort line is implausible"
    else:
        reason = "porions or orbitales not found"
    source = ("the scanner's axes (no mid-sagittal plane)" if no_plane
              else f"the scanner's face direction in the mid-sagittal plane ({reason})")
    anterior = _unit(a0 - (a0 @ left) * left)
    return np.asarray(plane_point, float), anterior, np.cross(anterior, left), left, source


def angles_between(frame_a, frame_b):
    """Degrees between the matching axes of two frames ((anterior, superior, left) each)."""
    return [float(np.degrees(np.arccos(np.clip(np.dot(_unit(x), _unit(y)), -1, 1)))) for x, y in zip(frame_a, frame_b)]
