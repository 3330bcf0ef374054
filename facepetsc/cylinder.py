"""The cylinder map (DESIGN.md 2.2), written once: parameter u <-> ray angle theta,
(r, theta, z) <-> points, and the range-map surface S(u, v) of the extracted skin.

u = R (theta - theta_seam), v = z, with R the reference radius and
theta_seam the angle of the cut opposite the face; the axis is parallel to z
through axis_xy. Preprocess builds the mesh with it, the solvers' surface
initialisations evaluate S(u, v) with it. These live in preprocess's internal
frame; `/range` attribute `to_model_frame` (4x4) maps them to the model's
coordinate frame (LPS for DICOM/NIfTI/NRRD inputs; identity, or absent, for
.npz/.h5), and CylinderSurface returns points and derivatives through it.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from .chart import CapsuleChart
from .errors import InputError


def theta_of_u(u, radius: float, seam: float) -> np.ndarray:
    """Ray angle of parameter u."""
    return seam + np.asarray(u, dtype=float) / radius


def u_of_theta(theta, radius: float, seam: float) -> np.ndarray:
    """Parameter u of ray angle theta."""
    return radius * (np.asarray(theta, dtype=float) - seam)


def cylinder_points(axis_xy, r, theta, z) -> np.ndarray:
    """Points (..., 3) at radius r, angle theta and height z (broadcast together)."""
    r, theta, z = np.broadcast_arrays(np.asarray(r, float), np.asarray(theta, float), np.asarray(z, float))
    return np.stack([axis_xy[0] + r * np.cos(theta), axis_xy[1] + r * np.sin(theta), z], axis=-1)


class CylinderSurface:
    """The extracted skin as a function of (u, v), from the range map r(theta, z), in the model's frame."""

    def __init__(self, model: Mapping[str, Any]):
        ra = model["range_attrs"]
        self.theta = np.asarray(model["range/theta"], dtype=float)
        self.z = np.asarray(model["range/z"], dtype=float)
        r = np.asarray(model["range/skin"], dtype=float)
        if np.any(~np.isfinite(r)):
            raise InputError("model: range/skin has NaN values; cannot evaluate the surface")
        self.radius = float(ra["reference_radius"])
        self.seam = float(ra["theta_seam"])
        self.axis_xy = np.asarray(ra["axis_xy"], dtype=float)
        # the capsule chart's rows below fan_start_mm turn under the chin (facepetsc/chart.py)
        self.chart = CapsuleChart.from_attrs(ra, self.axis_xy)
        frame = ra.get("to_model_frame")
        self.to_frame = np.eye(4) if frame is None else np.asarray(frame, dtype=float).reshape(4, 4)
        # the cylinder axis (the direction v grows in) in the model's frame
        self.axis = self.to_frame[:3, :3] @ np.array([0.0, 0.0, 1.0])
        self.r = r
        self.dtheta = float(np.mean(np.diff(self.theta)))
        self.dz = float(np.mean(np.diff(self.z))) if len(self.z) > 1 else 1.0
        self.r_theta = np.gradient(r, self.dtheta, axis=1)
        self.r_z = np.gradient(r, self.dz, axis=0) if len(self.z) > 1 else np.zeros_like(r)

    def _interp(self, field, th, z):
        fi = (th - self.theta[0]) / self.dtheta
        fj = (z - self.z[0]) / self.dz
        fi = np.clip(fi, 0, len(self.theta) - 1 - 1e-9)
        fj = np.clip(fj, 0, len(self.z) - 1 - 1e-9)
        i0, j0 = np.floor(fi).astype(int), np.floor(fj).astype(int)
        a, b = fi - i0, fj - j0
        i1 = np.minimum(i0 + 1, len(self.theta) - 1)
        j1 = np.minimum(j0 + 1, len(self.z) - 1)
        return ((1 - a) * (1 - b) * field[j0, i0] + a * (1 - b) * field[j0, i1]
                + (1 - a) * b * field[j1, i0] + a * b * field[j1, i1])

    def theta_of(self, u) -> np.ndarray:
        return theta_of_u(u, self.radius, self.seam)

    def evaluate(self, uv) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points (n, 3) and derivatives dS/du, dS/dv (n, 3) at (u, v)."""
        uv = np.asarray(uv, dtype=float)
        th = self.theta_of(uv[:, 0])
        z = uv[:, 1]
        r = self._interp(self.r, th, z)
        rt = self._interp(self.r_theta, th, z)
        rz = self._interp(self.r_z, th, z)
        if self.chart is not None:
            p, dt, dv = self.chart.derivatives(r, rt, rz, th, z)
            du = dt / self.radius
        else:
            c, s = np.cos(th), np.sin(th)
            p = cylinder_points(self.axis_xy, r, th, z)
            du = np.stack([rt * c - r * s, rt * s + r * c, np.zeros_like(r)], axis=1) / self.radius
            dv = np.stack([rz * c, rz * s, np.ones_like(r)], axis=1)
        lin = self.to_frame[:3, :3]
        return p @ lin.T + self.to_frame[:3, 3], du @ lin.T, dv @ lin.T
