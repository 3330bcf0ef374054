"""The capsule chart: the cylinder's rays down to the chin, then a fan of rays turning under it.

One (u, v) chart for the face, the skin under the chin and the front of the
neck. Above v = z0 it is the cylinder map (facepetsc/cylinder.py): the ray of
(theta, v) leaves the axis at height v, horizontally. Below, the rays turn
down: the ray's tilt phi(v) below the horizontal grows with a rate
phi'(v) = w(v) / R_f, w the smoothstep from 0 at z0 to 1 at z0 + L, and the
ray's origin q(v) slows down with speed 1 - w along the direction
perpendicular to the ray, to stop at the pivot q(z0 + L). Beyond z0 + L the
rays fan out from that pivot (a spherical chart, tilt phi = (v - v_p) / R_f
plus the ramp's), so the skin under the chin, which turns back and is no
graph over the cylinder, is one over the fan.

In the ray's meridian (rho along e_r(theta), zeta along z):
  P(theta, v) = axis + (q_rho(v) + r cos phi) e_r + (q_zeta(v) + r sin phi) e_z,
  dP/dv = q' + r phi' (-sin phi e_r + cos phi e_z) + r_v (cos phi e_r + sin phi e_z),
with q' = (1 - w)(-sin phi, cos phi). w is C1, so q, phi and dP/dv are
continuous across z0 and z0 + L: the chart is C1 (tests/test_chart.py), and
at r = R_f the speed |dP/dv| stays 1 as on the cylinder. The origins also move
sideways (the same for every ray) by shift w(v) s, s a horizontal vector
(`shift_xy`, mm): a pivot behind the throat lets the rays in front reach down
the neck before those behind the neck (shorter) leave the scan; w is C1 with
w' = 0 at both ends, so this keeps the chart C1 too.
"""
from __future__ import annotations

import numpy as np

_GL_X, _GL_W = np.polynomial.legendre.leggauss(24)


def smoothstep(x):
    """3x^2 - 2x^3 on [0, 1], 0 below, 1 above (C1)."""
    x = np.clip(np.asarray(x, float), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


class CapsuleChart:
    """Ray origins and directions of the capsule chart (internal mm).

    z0: where the rays start to turn; ramp: L, the turn's length in v; radius: R_f (mm),
    the fan's radius (v-speed 1 at r = R_f); axis_xy: the cylinder's axis.
    """

    def __init__(self, z0: float, ramp: float, radius: float, axis_xy, shift_xy=(0.0, 0.0)):
        if not (ramp > 0 and radius > 0):
            raise ValueError(f"capsule chart: ramp {ramp} and radius {radius} must be > 0")
        self.z0, self.ramp, self.radius = float(z0), float(ramp), float(radius)
        self.axis_xy = np.asarray(axis_xy, float)
        self.shift_xy = np.asarray(shift_xy, float).reshape(2)

    def shift(self, v):
        """(the origins' sideways shift (..., 2), its v-derivative (..., 2))."""
        x = np.clip((np.asarray(v, float) - self.z0) / self.ramp, 0.0, 1.0)
        return smoothstep(x)[..., None] * self.shift_xy, (6.0 * x * (1.0 - x) / self.ramp)[..., None] * self.shift_xy

    # -- the meridian's ray family, piece by piece (each usable on either side of a seam) --
    def weight(self, v):
        return smoothstep((np.asarray(v, float) - self.z0) / self.ramp)

    def tilt(self, v):
        """(phi, phi') of the rays at v: 0 above z0, (L/R_f)(x^3 - x^4/2) on the ramp, linear beyond."""
        x = (np.asarray(v, float) - self.z0) / self.ramp
        xc = np.clip(x, 0.0, 1.0)
        W = xc ** 3 - 0.5 * xc ** 4 + np.maximum(x - 1.0, 0.0)
        return self.ramp * W / self.radius, self.weight(v) / self.radius

    def origin(self, v):
        """(q_rho, q_zeta, q_rho', q_zeta') of the ray origin at v in its meridian."""
        v = np.asarray(v, float)
        end = np.clip(v, self.z0, self.z0 + self.ramp)
        half = 0.5 * (end - self.z0)
        s = self.z0 + half[..., None] * (1.0 + _GL_X)                     # Gauss-Legendre on [z0, end]
        phi_s, _ = self.tilt(s)
        speed = 1.0 - self.weight(s)
        q_rho = half * np.sum(_GL_W * speed * -np.sin(phi_s), axis=-1)
        q_zeta = self.z0 + half * np.sum(_GL_W * speed * np.cos(phi_s), axis=-1)
        q_zeta = np.where(v < self.z0, v, q_zeta)
        q_rho = np.where(v < self.z0, 0.0, q_rho)
        phi, _ = self.tilt(v)
        w = self.weight(v)
        return q_rho, q_zeta, -(1.0 - w) * np.sin(phi), (1.0 - w) * np.cos(phi)

    def rays(self, theta, v):
        """Ray origins (..., 3) and unit directions (..., 3) of (theta, v) (broadcast)."""
        theta, v = np.broadcast_arrays(np.asarray(theta, float), np.asarray(v, float))
        q_rho, q_zeta, _, _ = self.origin(v)
        phi, _ = self.tilt(v)
        c, s = np.cos(theta), np.sin(theta)
        b, _ = self.shift(v)
        o = np.stack([self.axis_xy[0] + b[..., 0] + q_rho * c, self.axis_xy[1] + b[..., 1] + q_rho * s, q_zeta],
                     axis=-1)
        d = np.stack([np.cos(phi) * c, np.cos(phi) * s, np.sin(phi)], axis=-1)
        return o, d

    def points(self, r, theta, v):
        """Points (..., 3) at range r along the ray of (theta, v)."""
        o, d = self.rays(theta, v)
        return o + np.asarray(r, float)[..., None] * d

    def derivatives(self, r, r_theta, r_v, theta, v):
        """(P, dP/dtheta, dP/dv) (each (..., 3)) for the range r(theta, v) and its derivatives."""
        theta, v, r, r_theta, r_v = np.broadcast_arrays(*(np.asarray(a, float) for a in (theta, v, r, r_theta, r_v)))
        q_rho, q_zeta, dq_rho, dq_zeta = self.origin(v)
        phi, dphi = self.tilt(v)
        c, s = np.cos(theta), np.sin(theta)
        er = np.stack([c, s, np.zeros_like(c)], axis=-1)
        et = np.stack([-s, c, np.zeros_like(c)], axis=-1)
        ez = np.zeros_like(er)
        ez[..., 2] = 1.0
        cp, sp = np.cos(phi)[..., None], np.sin(phi)[..., None]
        n = cp * er + sp * ez
        rr = r[..., None]
        b, db = self.shift(v)
        base = np.stack([self.axis_xy[0] + b[..., 0], self.axis_xy[1] + b[..., 1], 0 * c], axis=-1)
        dbase = np.stack([db[..., 0], db[..., 1], 0 * c], axis=-1)
        p = base + q_rho[..., None] * er + q_zeta[..., None] * ez + rr * n
        p_theta = (q_rho[..., None] + rr * cp) * et + r_theta[..., None] * n
        p_v = (dbase + dq_rho[..., None] * er + dq_zeta[..., None] * ez + rr * dphi[..., None] * (-sp * er + cp * ez)
               + r_v[..., None] * n)
        return p, p_theta, p_v

    def attrs(self) -> dict:
        """The chart's /range attributes (docs/schema.md)."""
        return {"chart": "capsule", "fan_start_mm": self.z0, "fan_ramp_mm": self.ramp, "fan_radius_mm": self.radius,
                "fan_shift_mm": self.shift_xy.copy()}

    @classmethod
    def from_attrs(cls, ra, axis_xy):
        """The chart a model's /range attributes name, or None for the cylinder."""
        if str(ra.get("chart", "cylinder")) != "capsule":
            return None
        return cls(float(ra["fan_start_mm"]), float(ra["fan_ramp_mm"]), float(ra["fan_radius_mm"]), axis_xy,
                   np.asarray(ra.get("fan_shift_mm", (0.0, 0.0)), float))
