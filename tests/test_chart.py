"""The capsule chart (facepetsc/chart.py): C1 across its seams, its derivatives, the cylinder above."""
import numpy as np
import pytest

from facepetsc.chart import CapsuleChart
from facepetsc.cylinder import CylinderSurface, cylinder_points

Z0, RAMP, RADIUS, AXIS, SHIFT = 150.0, 10.0, 80.0, (100.0, 120.0), (3.0, 17.0)


def smooth_range(theta, v):
    """A smooth range r(theta, v) and its derivatives (r, r_theta, r_v)."""
    r = 80.0 + 6.0 * np.sin(2 * theta) * np.cos(v / 23.0) + 0.01 * (v - 140.0) ** 2
    return r, 12.0 * np.cos(2 * theta) * np.cos(v / 23.0), -6.0 / 23.0 * np.sin(2 * theta) * np.sin(v / 23.0) \
        + 0.02 * (v - 140.0)


def surface(chart, theta, v):
    r, rt, rv = smooth_range(theta, v)
    return chart.derivatives(r, rt, rv, theta, v)


@pytest.mark.parametrize("seam", [Z0, Z0 + RAMP])
def test_chart_is_c1_across_its_seams(seam):
    """Values and first derivatives of S(theta, v) agree on both sides of each seam to 1e-10 mm."""
    chart = CapsuleChart(Z0, RAMP, RADIUS, AXIS, SHIFT)
    theta = np.linspace(0.0, 2 * np.pi, 13)
    eps = 1e-12                          # mm: the two sides, 36 ulps apart at v = 150
    below = surface(chart, theta, np.full(13, seam - eps))
    above = surface(chart, theta, np.full(13, seam + eps))
    for b, a in zip(below, above):
        assert np.max(np.abs(a - b)) < 1e-10
    # ... while the rays do turn: a kinked chart (no ramp) would jump in dS/dv at the seam
    assert np.max(np.abs(surface(chart, theta, np.full(13, Z0 + 3 * RAMP))[2][:, 2]
                         - surface(chart, theta, np.full(13, Z0 - 1.0))[2][:, 2])) > 0.05


@pytest.mark.parametrize("v", [Z0 - 7.0, Z0 + 0.3 * RAMP, Z0 + 0.8 * RAMP, Z0 + 4 * RAMP])
def test_chart_derivatives_are_the_maps(v):
    """dS/dtheta and dS/dv against central differences of the points (cylinder, ramp, fan)."""
    chart = CapsuleChart(Z0, RAMP, RADIUS, AXIS, SHIFT)
    theta = np.linspace(0.1, 6.0, 7)
    vv = np.full(7, v)
    _, pt, pv = surface(chart, theta, vv)
    h = 1e-5

    def pts(t, w):
        return chart.points(smooth_range(t, w)[0], t, w)
    assert np.allclose(pt, (pts(theta + h, vv) - pts(theta - h, vv)) / (2 * h), atol=1e-6)
    assert np.allclose(pv, (pts(theta, vv + h) - pts(theta, vv - h)) / (2 * h), atol=1e-6)


def test_chart_is_the_cylinder_above_the_turn_and_a_fan_below():
    chart = CapsuleChart(Z0, RAMP, RADIUS, AXIS, SHIFT)
    theta = np.linspace(0, 2 * np.pi, 9)
    v = np.full(9, Z0 - 20.0)
    r = np.full(9, 70.0)
    assert np.allclose(chart.points(r, theta, v), cylinder_points(AXIS, r, theta, v), atol=1e-12)
    # beyond the ramp all rays leave one pivot; the tilt grows by 1/R_f per mm of v
    o1, d1 = chart.rays(theta, np.full(9, Z0 + 2 * RAMP))
    o2, d2 = chart.rays(theta, np.full(9, Z0 + 2 * RAMP + 8.0))
    assert np.allclose(o1, o1[0], atol=0.1) and np.allclose(o2, o1, atol=1e-9)   # within the ramp's small circle
    assert np.allclose(o1[0, :2], np.asarray(AXIS) + SHIFT, atol=1.5)
    tilt = np.arcsin(d2[:, 2]) - np.arcsin(d1[:, 2])
    assert np.allclose(tilt, 8.0 / RADIUS, atol=1e-12)


def test_cylinder_surface_evaluates_the_capsule_chart():
    """CylinderSurface (the solvers' S(u, v)) follows a model's capsule chart."""
    chart = CapsuleChart(Z0, RAMP, RADIUS, AXIS, SHIFT)
    theta = np.linspace(0.5, 0.5 + 2 * np.pi, 721)[:-1]
    z = np.arange(120.0, 200.0, 1.0)
    r = smooth_range(theta[None, :], z[:, None])[0]
    R = 75.0
    model = {"range/theta": theta, "range/z": z, "range/skin": r,
             "range_attrs": {"reference_radius": R, "theta_seam": 0.5, "axis_xy": np.asarray(AXIS), **chart.attrs()}}
    surf = CylinderSurface(model)
    t = np.array([1.0, 2.5, 4.0])
    v = np.array([130.0, Z0 + 4.0, 185.0])
    p, du, dv = surf.evaluate(np.c_[R * (t - 0.5), v])
    pe, pte, pve = surface(chart, t, v)
    assert np.allclose(p, pe, atol=0.02)
    assert np.allclose(du * R, pte, atol=0.5) and np.allclose(dv, pve, atol=0.05)
