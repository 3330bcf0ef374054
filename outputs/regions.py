"""Face regions (nose, upper lip, lower lip, chin, cheeks) from the landmarks.

Each region is a set of skin vertices, cut by heights (superior coordinate h)
taken from the soft-tissue landmarks, the lateral distance l from the
mid-sagittal plane, and a depth limit behind the pronasale (so the back of
the head never counts):

| region | heights | lateral | depth behind Prn |
|---|---|---|---|
| nose | subnasale .. pronasale + 30 mm | abs(l) <= 20 mm | 40 mm |
| upper lip | stomion .. subnasale | abs(l) <= 25 mm | 50 mm |
| lower lip | soft B point .. stomion | abs(l) <= 25 mm | 50 mm |
| chin | soft menton (or Pog' - 15 mm) .. soft B point | abs(l) <= 25 mm | 60 mm |
| cheeks | stomion - 10 mm .. pronasale + 20 mm | 25 < abs(l) <= 65 mm | 80 mm |

Where the stomion is undefined, the middle between labrale superius and
pogonion stands in; a region whose bounding landmarks are missing is absent.
"""
import numpy as np

REGIONS = ("chin", "lower_lip", "upper_lip", "cheeks", "nose")
LABELS = {"chin": "chin", "lower_lip": "lower lip", "upper_lip": "upper lip", "cheeks": "cheeks", "nose": "nose"}


def face_regions(vertices, frame, heights, lateral_origin, tip):
    """{region: bool mask (nv,)} from landmark heights ({name: h or None}),
    the mid-sagittal plane's lateral coordinate and the pronasale position."""
    ant, sup, lat = frame
    h = vertices @ sup
    lateral = np.abs(vertices @ lat - lateral_origin)
    depth = float(tip @ ant) - vertices @ ant
    get = heights.get
    prn, sn, ls, pog, bp, me = (get(k) for k in ("pronasale", "subnasale", "labrale_superius",
                                                 "soft_pogonion", "soft_b_point", "soft_menton"))
    sto = get("stomion")
    if sto is None and ls is not None and pog is not None:
        sto = 0.5 * (ls + pog)
    if me is None and pog is not None:
        me = pog - 15.0
    spec = {"nose": (sn, None if prn is None else prn + 30.0, 0.0, 20.0, 40.0),
            "upper_lip": (sto, sn, 0.0, 25.0, 50.0),
            "lower_lip": (bp, sto, 0.0, 25.0, 50.0),
            "chin": (me, bp, 0.0, 25.0, 60.0),
            "cheeks": (None if sto is None else sto - 10.0, None if prn is None else prn + 20.0, 25.0, 65.0, 80.0)}
    out = {}
    for name in REGIONS:
        lo, hi, lmin, lmax, dmax = spec[name]
        if lo is None or hi is None:
            continue
        lat_ok = (lateral <= lmax) & ((lateral > lmin) if lmin > 0 else True)
        out[name] = (h >= lo) & (h < hi) & lat_ok & (depth <= dmax)
    return out
