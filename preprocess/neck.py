"""The `neck` stage (--chart capsule): the skin under the chin and down the front of the neck.

The cylinder's rays are horizontal: under the chin the skin turns back and is
no graph over them, so the cylinder's mesh stops where the chin turns under.
The capsule chart (facepetsc/chart.py) keeps the cylinder's rows down to
z0 = chin end - `neck_rise_mm` and below them turns the rays down, C1, into a
fan about a pivot inside the neck, `neck_pivot_back_mm` behind the axis; rows of the fan are spaced like the slices
in v and traced in 3-D (surface.fan_range_map). The fan ends at
`neck_max_tilt_deg`, or at the last row whose every ray still meets skin inside
the scan (the rows below are the scan's end, not anatomy).
"""
from __future__ import annotations

import numpy as np

from facepetsc.chart import CapsuleChart
from facepetsc.errors import InputError
from facepetsc.log import get_logger

from . import surface

log = get_logger(__name__)

CHARTS = ("cylinder", "capsule")


def fan_wanted(p, face_range) -> bool:
    """Whether the fan's rows are added: the capsule chart, and a face range found automatically.
    --z-range names the slices to mesh, and the skin ends there: the cylinder's rows over that
    range, whatever the chart (the fan starts from the automatic chin end)."""
    if p["chart"] not in CHARTS:
        raise InputError(f"--chart must be one of {list(CHARTS)}, got {p['chart']!r}")
    if p["chart"] == "cylinder":
        return False
    if face_range is None:
        log.info("neck: --z-range gives the slices to mesh, so the skin ends there: cylinder rows only, no fan")
        return False
    return True


def capsule_rows(hu, sp, mask, ranges, face, p):
    """(the face's maps with the fan's rows appended, the rows' v (mm), the chart, a report dict).

    `ranges`, `face`: the pipeline's RangeMaps and FaceMaps (its namedtuple is
    rebuilt with the cylinder rows above z0 and the fan rows below: fan rows
    carry row index -1, no skull range, no metal)."""
    if p["chart"] not in CHARTS:
        raise InputError(f"--chart must be one of {list(CHARTS)}, got {p['chart']!r}")
    if not p["neck_ramp_mm"] > 0 or not 0 < p["neck_max_tilt_deg"] < 90 or not p["neck_rise_mm"] >= 0:
        raise InputError("--neck-ramp-mm must be > 0, --neck-rise-mm >= 0 and --neck-max-tilt-deg in (0, 90)")
    z = ranges.z_all[face.rows]
    dz = float(sp[0])
    k0 = int(np.searchsorted(z, z[-1] - p["neck_rise_mm"] + 1e-9))
    k0 = max(1, min(k0, len(z) - 1))
    keep = slice(0, k0 + 1)                               # the cylinder's rows down to z0 (its last row)
    z0 = float(z[k0])
    radius = float(np.median(face.skin_r[keep]))
    back = float(p["neck_pivot_back_mm"]) * np.array([np.cos(ranges.theta_seam), np.sin(ranges.theta_seam)])
    chart = CapsuleChart(z0, float(p["neck_ramp_mm"]), radius, ranges.axis_xy, back)
    # the fan's rows: v from z0 on, at the slices' spacing, to the largest tilt
    v_end = z0 + p["neck_ramp_mm"] / 2 + radius * np.radians(p["neck_max_tilt_deg"])
    v = z0 + dz * np.arange(1, int(np.floor((v_end - z0) / dz)) + 1)
    if len(v) < 2:
        raise InputError("capsule chart: the fan has fewer than 2 rows; raise --neck-max-tilt-deg")
    k_lo = max(0, int(np.floor(z0 / dz)) - 1)             # the fan only looks below z0
    sub = hu[k_lo:].astype(np.float32)
    chart_sub = CapsuleChart(z0 - k_lo * dz, chart.ramp, chart.radius, chart.axis_xy, back)
    fan = surface.fan_range_map(sub, mask[k_lo:], sp, chart_sub, ranges.theta, v - k_lo * dz, p["air_threshold"])
    whole = np.isfinite(fan).all(axis=1)
    n = int(np.argmin(whole)) if not whole.all() else len(v) + 1
    if n < 2:
        raise InputError(f"capsule chart: rays below z = {z0:g} mm leave the scan before meeting the skin; "
                         "the scan ends too close under the chin for the capsule chart")
    fan, v = fan[:n], v[:n]
    fan_r, spikes = surface.despike(fan, p["spike_mm"], tuple(p["spike_window"]))
    phi_end = float(np.degrees(chart.tilt(v[-1])[0]))
    log.info("neck: capsule chart, rays turn from z = %.1f mm (ramp %.1f mm, fan radius %.1f mm); %d fan rows to "
             "a tilt of %.1f deg; %d spikes replaced", z0, chart.ramp, radius, n, phi_end, int(spikes.sum()))
    nt = len(ranges.theta)
    nanrows = np.full((n, nt), np.nan)
    none = np.zeros((n, nt), bool)
    new = face._replace(
        rows=np.r_[face.rows[keep], np.full(n, -1, dtype=face.rows.dtype)],
        skin_r=np.vstack([face.skin_r[keep], fan_r]), skin_raw=np.vstack([face.skin_raw[keep], fan]),
        skull_r=np.vstack([face.skull_r[keep], nanrows]), spikes=np.vstack([face.spikes[keep], spikes]),
        streaks=np.vstack([face.streaks[keep], none]),
        metal_rows=np.r_[face.metal_rows[keep], np.zeros(n, bool)])
    report = {"fan_start_mm": z0, "fan_rows": n, "fan_end_tilt_deg": phi_end, "fan_spikes": int(spikes.sum())}
    return new, np.r_[z[keep], v], chart, report
