"""Soft-tissue landmarks on the skin's mid-sagittal profile and their movement.

Everything is measured in the anatomical frame of the file (root attributes
`anterior`, `superior`; lateral = anterior x superior), in mm:

- mid-sagittal plane: through the nose tip, normal to the lateral direction
  (the tip: the top of a quadratic fitted to the skin within 8 mm of the most
  anterior vertex, or that vertex when the fit is poor);
- profile: the plane's cut through the skin, reduced to its anterior envelope
  a(h) (for each height h the most anterior cut point), sampled every 0.1 mm;
- below the subnasale the profile is measured against the chord from the
  subnasale to the end of the profile (so a receding face still shows its
  prominences), or to where it first lies UNDER_CHIN_MM behind its most
  anterior point below the subnasale (a mesh that goes on under the chin and
  down the neck); its local maxima and minima with a prominence of at least
  0.5 mm (profile smoothed over 0.5 mm) name the landmarks in order.

- pronasale: the profile point at the nose tip's height;
- subnasale: the first point below the pronasale where the profile, having
  run back faster than 45 degrees (the columella), turns steeper than 45
  degrees (the lip);
- labrale superius: the first prominence below the subnasale;
- stomion: the deepest point between the two lip prominences;
- labrale inferius: the second prominence (undefined when there are only
  two: the lips are not resolved);
- soft-tissue B point: the deepest point between the last lip and the chin;
- soft-tissue pogonion: the chin, the third prominence (the second when the
  lips are not resolved); undefined at the end of the profile (the chin
  continues outside the mesh);
- soft-tissue menton: where the chin turns under, the first point below the
  pogonion where the profile runs back faster than 45 degrees; undefined
  when the mesh stops before that (the cylinder chart; `preprocess --chart
  capsule` meshes the skin under the chin and down the neck);
- cervical point (C): the innermost point of the angle between the
  submental skin and the neck, the profile point below the menton farthest
  behind the chord from the menton to the profile's end; undefined without a
  menton, when the profile ends less than NECK_BELOW_MM below that point, or
  when it lies less than MIN_PROMINENCE_MM behind the chord (no angle).

Measures at the cervical point (the cervical_point row, before and after):
the cervicomental angle, in the mid-sagittal plane at C between the
submental line C -> Me' and the neck line C -> the profile's end; the
submental length |Me' - C|. After a mandibular advancement the literature
reports a more acute cervicomental angle and a longer submental line.

Bone landmarks (when the result holds the bone surface, `hard_landmarks`)
come from the bone's profile in the same plane, split into the upper and the
lower jaw by the bone's shape alone (`jaw_split`), in height windows set by
the soft-tissue landmarks; the plan plays no part in where they are. Each is
carried by one plan segment (`bone_segment_at`, `/bone/segment`) and moves by
that segment's rigid transform of the step (`/steps/NNNN/segment_transforms`).
Without a bone surface the bone movement under a landmark is that of the
skull attachment points of the same vertices.

A landmark is a material point: found on the skin before surgery, its
position after is the same combination of the same vertices on the moved
skin. Its bone counterpart is HARD_COUNTERPART; the ratio is soft over hard
movement along the face direction (anterior), undefined when the bone moved
less than `MIN_BONE_MOVE_MM`.
"""
import csv
import io
import json

import numpy as np

from facepetsc.errors import InputError

SOFT_LANDMARKS = ("pronasale", "subnasale", "labrale_superius", "stomion", "labrale_inferius",
                  "soft_b_point", "soft_pogonion", "soft_menton", "cervical_point")
LABELS = {"pronasale": "pronasale (Prn)", "subnasale": "subnasale (Sn)",
          "labrale_superius": "labrale superius (Ls)", "stomion": "stomion (Sto)",
          "labrale_inferius": "labrale inferius (Li)", "soft_b_point": "soft-tissue B point (B')",
          "soft_pogonion": "soft-tissue pogonion (Pog')", "soft_menton": "soft-tissue menton (Me')",
          "cervical_point": "cervical point (C)",
          "a_point": "A point", "upper_incisor": "upper incisor", "lower_incisor": "lower incisor",
          "b_point": "B point", "pogonion": "pogonion", "menton": "menton"}
# the bone landmark each soft-tissue landmark is compared with (None: no ratio)
HARD_COUNTERPART = {"pronasale": None, "subnasale": "a_point", "labrale_superius": "upper_incisor",
                    "stomion": None, "labrale_inferius": "lower_incisor", "soft_b_point": "b_point",
                    "soft_pogonion": "pogonion", "soft_menton": "menton", "cervical_point": None}
DEFAULT_ANTERIOR = (0.0, -1.0, 0.0)
DEFAULT_SUPERIOR = (0.0, 0.0, -1.0)
SAMPLE_MM = 0.1
MIN_PROMINENCE_MM = 0.5
SMOOTH_MM = 0.5
MIN_BONE_MOVE_MM = 0.1
CUT_NEARBY_MM = 2.0      # a bone landmark this close to bone of another segment gets a note
UNDEFINED = "undefined"
UNDER_CHIN_MM = 15.0     # the face's profile ends where it lies this far behind its front below Sn
NECK_BELOW_MM = 3.0      # the profile must go on this far below the cervical point (the neck line)
NECK_MEASURES = (("cervicomental_angle", "deg", "cervicomental angle (at C, Me'-C-neck)"),
                 ("submental_length", "mm", "submental length (Me'-C)"))


# ---------------------------------------------------------------- frame

def anatomical_frame(attrs):
    """(anterior, superior, lateral) unit vectors from a file's root attributes
    (the npz convention when they are absent, CONTRACTS item 1)."""
    ant = np.asarray(attrs.get("anterior", DEFAULT_ANTERIOR), dtype=float).ravel()
    sup = np.asarray(attrs.get("superior", DEFAULT_SUPERIOR), dtype=float).ravel()
    if ant.shape != (3,) or sup.shape != (3,) or not np.all(np.isfinite(ant)) or not np.all(np.isfinite(sup)):
        raise InputError("root attributes anterior/superior must be finite 3-vectors")
    return _orthonormal(ant, sup, "root attributes anterior and superior")


def _orthonormal(ant, sup, what):
    """(anterior, superior, anterior x superior): anterior normalised, superior made orthogonal to it
    (Gram-Schmidt); an InputError naming `what` when the two are parallel."""
    ant = ant / np.linalg.norm(ant)
    sup = sup - (sup @ ant) * ant
    if np.linalg.norm(sup) < 1e-6:
        raise InputError(f"{what} are parallel")
    sup = sup / np.linalg.norm(sup)
    return ant, sup, np.cross(ant, sup)


def movement_frame(attrs):
    """(anterior, superior, lateral) unit vectors in which movements are said (the landmark table's
    d_anterior/d_superior/d_lateral, the plan's moves): the file's clinical frame
    (facepetsc.schema.clinical_frame: Frankfort horizontal and mid-sagittal plane) when it stores one,
    else the file's anterior/superior; lateral = anterior x superior (the patient's right, = -left)."""
    from facepetsc.schema import clinical_frame
    _, ant, sup, _, _ = clinical_frame(attrs)          # a SchemaError (an InputError) when malformed
    return _orthonormal(ant, sup, "the clinical frame's anterior and superior")


CLINICAL, FILE_FRAME = "clinical", "file_anterior_superior"     # the CSV's `frame` column


def movement_frame_name(attrs, words=False):
    """Which frame movement_frame(attrs) is: CLINICAL or FILE_FRAME (the CSV's `frame` column);
    words: said with its source (the tables' headers)."""
    if "clinical_anterior" not in attrs:
        return "the file's anterior/superior (no clinical frame stored)" if words else FILE_FRAME
    if not words:
        return CLINICAL
    src = attrs.get("clinical_frame_source", "")
    src = src.decode(errors="replace") if isinstance(src, bytes) else str(src)
    return "the clinical frame" + (f" ({src})" if src else "")


# ---------------------------------------------------------------- profile

class Profile:
    """The anterior envelope of a plane cut through a triangle mesh.

    h (n,) heights (superior coordinate, descending: index 0 is the top),
    a (n,) anterior coordinate, and for each sample the mesh vertices and
    weights that reproduce it (verts, weights (n, 4)): point = weights @
    vertices[verts], on any deformed copy of the mesh too."""

    def __init__(self, h, a, verts, weights, frame, origin):
        self.h, self.a, self.verts, self.weights = h, a, verts, weights
        self.frame, self.origin = frame, origin

    def __len__(self):
        return len(self.h)

    def points(self, vertices, index=None):
        """World positions of the samples (or of `index`) on `vertices`."""
        sel = slice(None) if index is None else index
        return np.einsum("...k,...kj->...j", self.weights[sel], np.asarray(vertices)[self.verts[sel]])


def plane_cut(vertices, triangles, normal, offset):
    """Segments of the cut of a mesh by the plane normal . x = offset.

    Returns (ends (ns, 2, 2) vertex pairs of the crossed edges, w (ns, 2)
    weight of the second vertex of each pair)."""
    _, ends, w = _cut(vertices, triangles, normal, offset)
    return ends, w


def _cut(vertices, triangles, normal, offset):
    """plane_cut with the index of the crossed triangle of each segment first."""
    d = vertices @ normal - offset
    d = np.where(np.abs(d) < 1e-9, 1e-9, d)        # no vertex exactly on the plane
    dt = d[triangles]                                # (nt, 3)
    pos = dt > 0
    crossed = np.flatnonzero(pos.any(axis=1) & ~pos.all(axis=1))
    tri, dt = triangles[crossed], dt[crossed]
    edges = np.array([[0, 1], [1, 2], [2, 0]])
    ends, weights = [], []
    e_cross = (dt[:, edges[:, 0]] > 0) != (dt[:, edges[:, 1]] > 0)     # (nc, 3): exactly two per row
    order = np.argsort(~e_cross, axis=1, kind="stable")[:, :2]          # the two crossed edges
    for k in range(2):
        e = edges[order[:, k]]                                          # (nc, 2)
        i = np.take_along_axis(tri, e[:, :1], 1)[:, 0]
        j = np.take_along_axis(tri, e[:, 1:], 1)[:, 0]
        di, dj = d[i], d[j]
        ends.append(np.stack([i, j], axis=1))
        weights.append(di / (di - dj))
    return crossed, np.stack(ends, axis=1), np.stack(weights, axis=1)


def cut_pieces(ends):
    """Connected piece of the cut (plane_cut's ends) each segment belongs to (ns,):
    two segments are in one piece when they cross the same mesh edge."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    ns = len(ends)
    if ns == 0:
        return np.zeros(0, np.int64)
    keys = np.sort(ends.reshape(-1, 2), axis=1)                        # (2 ns, 2) the crossed edges
    _, edge = np.unique(keys, axis=0, return_inverse=True)
    edge = edge.ravel()
    seg = np.repeat(np.arange(ns), 2)
    n = ns + int(edge.max()) + 1
    graph = coo_matrix((np.ones(2 * ns), (seg, ns + edge)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    return label[:ns]


def nose_tip(vertices, frame, radii=(3.0, 5.0, 8.0), max_rms=0.15):
    """(lateral, height) of the most anterior point of the skin: the top of a
    quadratic a(l, h) fitted to the vertices near the most anterior vertex
    (the smallest radius holding 10 vertices whose fit has an RMS residual
    <= max_rms mm, is concave and tops out within the radius), else that
    vertex itself (a sharp or coarsely meshed tip)."""
    ant, sup, lat = frame
    a, h, l = vertices @ ant, vertices @ sup, vertices @ lat
    top = int(np.argmax(a))
    dist = np.linalg.norm(vertices - vertices[top], axis=1)
    for radius in radii:
        near = dist <= radius
        if near.sum() < 10:
            continue
        dl, dh = l[near] - l[top], h[near] - h[top]
        basis = np.column_stack([np.ones_like(dl), dl, dh, dl * dl, dl * dh, dh * dh])
        c, *_ = np.linalg.lstsq(basis, a[near], rcond=None)
        rms = np.sqrt(np.mean((basis @ c - a[near]) ** 2))
        hess = np.array([[2 * c[3], c[4]], [c[4], 2 * c[5]]])
        if rms <= max_rms and np.all(np.linalg.eigvalsh(hess) < 0):
            x = np.linalg.solve(hess, -c[1:3])
            if np.linalg.norm(x) <= radius:
                return float(l[top] + x[0]), float(h[top] + x[1])
    return float(l[top]), float(h[top])


def mid_sagittal_profile(vertices, triangles, frame, lateral_origin=None, sample=SAMPLE_MM):
    """The Profile of the skin in the mid-sagittal plane (through the nose
    tip, `nose_tip`, unless `lateral_origin` is given)."""
    ant, sup, lat = frame
    vertices = np.asarray(vertices, dtype=float)
    tip_h = None
    if lateral_origin is None:
        lateral_origin, tip_h = nose_tip(vertices, frame)
    ends, w = plane_cut(vertices, np.asarray(triangles), lat, lateral_origin)
    if len(ends) == 0:
        raise InputError("the mid-sagittal plane does not cut the skin mesh")
    p = vertices[ends[..., 0]] * (1 - w[..., None]) + vertices[ends[..., 1]] * w[..., None]   # (ns, 2, 3)
    hs, as_ = p @ sup, p @ ant                                                             # (ns, 2)
    grid = np.arange(hs.max(), hs.min(), -sample)
    lo, hi = hs.min(axis=1), hs.max(axis=1)
    best_a = np.full(len(grid), -np.inf)
    best_s = np.full(len(grid), -1)
    best_t = np.zeros(len(grid))
    for start in range(0, len(grid), 512):        # blocks of samples x all segments
        g = grid[start:start + 512]
        inside = (g[None, :] >= lo[:, None]) & (g[None, :] <= hi[:, None])
        dh = hs[:, 1] - hs[:, 0]
        t = np.where(np.abs(dh)[:, None] > 1e-12, (g[None, :] - hs[:, :1]) / np.where(dh == 0, 1, dh)[:, None], 0.5)
        av = as_[:, :1] + t * (as_[:, 1] - as_[:, 0])[:, None]
        av = np.where(inside, av, -np.inf)
        s = np.argmax(av, axis=0)
        best_s[start:start + 512] = s
        best_a[start:start + 512] = av[s, np.arange(len(g))]
        best_t[start:start + 512] = t[s, np.arange(len(g))]
    ok = np.isfinite(best_a)
    # the run of samples around the nose tip without a gap
    tip = int(np.argmax(np.where(ok, best_a, -np.inf)))
    gaps = np.flatnonzero(~ok)
    first = gaps[gaps < tip].max() + 1 if np.any(gaps < tip) else 0
    last = gaps[gaps > tip].min() - 1 if np.any(gaps > tip) else len(grid) - 1
    sel = slice(first, last + 1)
    s, t = best_s[sel], best_t[sel][:, None]
    e = ends[s]                                          # (n, 2, 2)
    we = w[s]                                            # (n, 2)
    verts = e.reshape(-1, 4)
    weights = np.concatenate([(1 - t) * (1 - we[:, :1]), (1 - t) * we[:, :1],
                              t * (1 - we[:, 1:]), t * we[:, 1:]], axis=1)
    prof = Profile(grid[sel], best_a[sel], verts, weights, frame, lateral_origin)
    prof.tip_h = tip_h
    return prof


# ---------------------------------------------------------------- landmarks on a profile

def _extrema(d, prominence):
    """Indices of the local maxima and minima of d (prominence >= `prominence`)."""
    from scipy.signal import find_peaks
    maxima, _ = find_peaks(d, prominence=prominence)
    minima, _ = find_peaks(-d, prominence=prominence)
    return maxima, minima


def soft_landmarks(profile, prominence=MIN_PROMINENCE_MM, smooth=SMOOTH_MM):
    """{name: (sample index, None) or (None, reason)} on a Profile (definitions
    in the module docstring)."""
    from scipy.ndimage import gaussian_filter1d
    h, a = profile.h, profile.a
    n = len(h)
    out = {name: (None, "not found") for name in SOFT_LANDMARKS}
    edge = int(round(1.0 / SAMPLE_MM))           # 1 mm from the end of the profile

    def undefined(first, reason):
        for nm in SOFT_LANDMARKS[SOFT_LANDMARKS.index(first):]:
            out[nm] = (None, reason)
        return out

    tip = int(np.argmax(a))
    if getattr(profile, "tip_h", None) is not None and abs(profile.tip_h - h[tip]) <= 8.0:
        tip = int(np.argmin(np.abs(h - profile.tip_h)))
    out["pronasale"] = (tip, None)
    a_s = gaussian_filter1d(a, smooth / SAMPLE_MM, mode="nearest")
    # slope da/d(depth below): the columella runs backwards faster than 45 degrees
    slope = np.gradient(a_s, -h)
    after = np.flatnonzero(slope[tip:] > -1.0)
    steep = np.flatnonzero(slope[tip:] <= -1.0)
    if steep.size == 0:
        return undefined("subnasale", "no columella below the nose tip")
    after = after[after > steep[0]]
    if after.size == 0 or tip + after[0] >= n - edge:
        return undefined("subnasale", "the profile ends (edge of the mesh) below the nose")
    sn = tip + int(after[0])
    out["subnasale"] = (sn, None)
    # below Sn: the profile relative to the chord from Sn to the end of the face's profile: the
    # profile's end, or where it first lies UNDER_CHIN_MM behind its most anterior point below Sn
    # (the chin has turned under: a mesh that goes on down the neck)
    behind = np.flatnonzero(a_s[sn:] < np.maximum.accumulate(a_s[sn:]) - UNDER_CHIN_MM)
    end = sn + int(behind[0]) if behind.size else n - 1
    x = -h[sn:end + 1]
    trend = a[sn] + (a[end] - a[sn]) * (x - x[0]) / max(x[-1] - x[0], 1e-9)
    d_raw = a[sn:end + 1] - trend
    d = a_s[sn:end + 1] - trend
    maxima, minima = _extrema(d, prominence)
    window = int(round(2.0 / SAMPLE_MM))

    def refine(k, sign):
        lo, hi = max(k - window, 0), min(k + window + 1, len(d))
        return sn + lo + int(np.argmax(sign * d_raw[lo:hi]))

    if maxima.size == 0:
        return undefined("labrale_superius", "no prominence below the subnasale")
    if maxima.size == 1:
        out["labrale_superius"] = (refine(maxima[0], 1), None)
        return undefined("stomion", "only one prominence below the subnasale (lips and chin not resolved)")
    if maxima.size == 2:
        lip, chin = maxima
        out["labrale_superius"] = (refine(lip, 1), None)
        out["stomion"] = (None, "the lips are not resolved as two prominences")
        out["labrale_inferius"] = (None, "the lips are not resolved as two prominences")
    else:
        lip, lower, chin = maxima[0], maxima[1], maxima[2 + int(np.argmax(d[maxima[2:]]))]
        out["labrale_superius"] = (refine(lip, 1), None)
        out["labrale_inferius"] = (refine(lower, 1), None)
        between = minima[(minima > lip) & (minima < lower)]
        out["stomion"] = ((refine(between[np.argmin(d[between])], -1), None) if between.size
                          else (None, "no concavity between the lips"))
        lip = lower
    between = minima[(minima > lip) & (minima < chin)]
    if between.size == 0:
        return undefined("soft_b_point", "no concavity between the lower lip and the chin")
    out["soft_b_point"] = (refine(between[np.argmin(d[between])], -1), None)
    pog = refine(chin, 1)
    if pog >= n - edge:
        return undefined("soft_pogonion", "the profile ends (edge of the mesh) at the chin")
    out["soft_pogonion"] = (pog, None)
    # menton: where the chin turns under, the first point below Pog' where the
    # profile runs back faster than 45 degrees (the submental surface)
    under = np.flatnonzero(slope[pog:] <= -1.0)
    if under.size == 0 or pog + under[0] >= n - edge:
        out["soft_menton"] = (None, "the mesh stops before the chin turns under")
    else:
        # the corner itself: the first sample whose step to the next (unsmoothed) is that steep
        k0 = pog + int(under[0])
        lo, hi = max(k0 - window, pog), min(k0 + window, n - 1)
        step = np.diff(a[lo:hi + 1]) / np.maximum(np.diff(-h[lo:hi + 1]), 1e-12)
        steep_step = np.flatnonzero(step <= -1.0)
        out["soft_menton"] = ((lo + int(steep_step[0])) if steep_step.size else k0, None)
    out["cervical_point"] = _cervical_point(h, a, out["soft_menton"][0], prominence)
    return out


def _cervical_point(h, a, me, prominence):
    """(index, None) or (None, reason): the profile point below Me' farthest behind the chord from
    Me' to the profile's end (the submental-neck angle's innermost point)."""
    if me is None:
        return None, "no soft-tissue menton"
    if me >= len(h) - 2:
        return None, "the mesh stops at the soft-tissue menton"
    x, y = -h[me:], a[me:]                   # depth below, anterior
    chord = np.array([x[-1] - x[0], y[-1] - y[0]])
    chord /= max(np.linalg.norm(chord), 1e-12)
    behind = (x - x[0]) * chord[1] - (y - y[0]) * chord[0]      # > 0: behind-above the chord (concave side)
    k = int(np.argmax(behind))
    if behind[k] < prominence:
        return None, "no angle between the submental skin and the neck (the mesh stops under the chin)"
    if x[-1] - x[k] < NECK_BELOW_MM:
        return None, f"the mesh stops less than {NECK_BELOW_MM:g} mm below the cervical point"
    return me + k, None


def neck_measures(prof, found, skin):
    """{cervicomental_angle (deg), submental_length (mm)} on the skin `skin` (any deformed copy of
    the profile's mesh), or None without a menton and a cervical point."""
    me, c = found["soft_menton"][0], found.get("cervical_point", (None, None))[0]
    if me is None or c is None:
        return None
    ant, sup, _ = prof.frame
    pm, pc, pe = (prof.points(skin, i) for i in (me, c, len(prof) - 1))

    def plane(v):
        return np.array([v @ ant, v @ sup])
    s, n = plane(pm - pc), plane(pe - pc)
    cos = s @ n / max(np.linalg.norm(s) * np.linalg.norm(n), 1e-12)
    return {"cervicomental_angle": float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))),
            "submental_length": float(np.linalg.norm(pm - pc))}


# ---------------------------------------------------------------- bone landmarks

HARD_LANDMARKS = ("a_point", "upper_incisor", "lower_incisor", "b_point", "pogonion", "menton")


def _window(prof, top, bottom):
    """Sample indices of a Profile with bottom <= h <= top."""
    return np.flatnonzero((prof.h <= top) & (prof.h >= bottom))


def _deepest(prof, idx):
    """The sample of idx (a run of a Profile, top to bottom) deepest behind the
    chord from its first to its last sample (the chord's ends when none is)."""
    h, a = prof.h[idx], prof.a[idx]
    span = h[-1] - h[0]
    chord = a[0] + (a[-1] - a[0]) * ((h - h[0]) / span if abs(span) > 1e-12 else 0.0)
    return int(idx[np.argmax(chord - a)])


def jaw_split(bone_vertices, bone_triangles, frame, lateral_origin, sn, sto, bp):
    """(upper, lower): the bone triangles (indices) whose mid-sagittal cut is the
    upper and the lower jaw's, found from the bone's shape alone (not the plan).

    The cut falls into connected pieces (two cut segments are in one piece when
    they cross the same mesh edge). The lower jaw is the piece holding the most
    anterior cut point between B' and 20 mm below it (the chin's bone; not from
    the stomion down, which on lips apart can lie above the upper incisors' edge);
    the upper jaw is everything else. When that piece reaches above the subnasale
    (the teeth touch in the scan, so the jaws are one piece) it is split at the
    occlusal level: below the steepest step back of its anterior envelope
    within 5 mm of the stomion's height (the upper incisors' edge), where the
    envelope stops running back faster than 45 degrees; at the stomion's
    height when there is no such step."""
    ant, sup, lat = frame
    crossed, ends, w = _cut(bone_vertices, bone_triangles, lat, lateral_origin)
    if len(crossed) == 0:
        return None, None
    p = bone_vertices[ends[..., 0]] * (1 - w[..., None]) + bone_vertices[ends[..., 1]] * w[..., None]
    hs, as_ = p @ sup, p @ ant                                          # (nc, 2)
    low = (hs < bp) & (hs > bp - 20.0)
    if not low.any():
        return crossed, None
    piece = cut_pieces(ends)
    lower = piece == piece[np.unravel_index(np.argmax(np.where(low, as_, -np.inf)), low.shape)[0]]
    if hs[lower].max() > sn:
        prof = mid_sagittal_profile(bone_vertices, bone_triangles[crossed[lower]], frame, lateral_origin)
        near = _window(prof, sto + 5.0, sto - 5.0)
        split = sto
        if near.size > 2:
            slope = np.diff(prof.a[near]) / np.maximum(np.diff(-prof.h[near]), 1e-12)     # per mm downwards
            k = int(np.argmin(slope))
            if slope[k] <= -1.0:
                # the step back: the upper incisors' edge, down to where the envelope stops running
                # back faster than 45 degrees (the lower incisors' face)
                flat = np.flatnonzero(slope[k:] > -1.0)
                split = prof.h[near[k + flat[0]]] if flat.size else prof.h[near[-1]]
        lower &= hs.mean(axis=1) < split
    # the upper jaw near the windows only (the envelope is the gap-free run round its most anterior point)
    upper = ~lower & (hs.max(axis=1) >= sto - 10.0) & (hs.min(axis=1) <= sn + 20.0)
    return crossed[upper], crossed[lower]


def hard_landmarks(bone_vertices, bone_triangles, frame, lateral_origin, soft_heights):
    """{name: (Profile, sample index) or (None, reason)} on the bone surface.

    Found on the bone's shape alone (the plan's segments play no part): the
    bone's mid-sagittal cut is split into the upper and the lower jaw
    (jaw_split); each part's anterior envelope in the mid-sagittal plane gives,
    with height windows from the soft-tissue landmarks (soft_heights: name ->
    h or None):
    upper incisor = most anterior upper bone between the subnasale and 5 mm
    below the stomion; A point = upper bone deepest behind the chord from its
    point at the subnasale's height to the upper incisor; lower incisor = most
    anterior lower bone between B' and 5 mm above the stomion; pogonion = most
    anterior lower bone more than 3 mm below B'; B point = lower bone deepest
    behind the chord from the lower incisor to the pogonion; menton = lowest
    lower bone less than 15 mm behind the pogonion."""
    out = {name: (None, "no bone surface") for name in HARD_LANDMARKS}
    sn, sto, bp = (soft_heights.get(k) for k in ("subnasale", "stomion", "soft_b_point"))
    if sn is None or bp is None:
        for name in HARD_LANDMARKS:
            out[name] = (None, "needs the subnasale and soft-tissue B point")
        return out
    sto = sto if sto is not None else 0.5 * (sn + bp)
    upper, lower = jaw_split(bone_vertices, bone_triangles, frame, lateral_origin, sn, sto, bp)
    prof = {}
    for key, tri in (("upper", upper), ("lower", lower)):
        try:
            prof[key] = (mid_sagittal_profile(bone_vertices, bone_triangles[tri], frame, lateral_origin)
                         if tri is not None and len(tri) else None)
        except InputError:
            prof[key] = None
    up, lo = prof["upper"], prof["lower"]
    if up is None:
        out["upper_incisor"] = out["a_point"] = (None, "no upper-jaw bone in the mid-sagittal plane")
    else:
        w = _window(up, sn, sto - 5.0)
        if w.size:
            u1 = w[np.argmax(up.a[w])]
            out["upper_incisor"] = (up, int(u1))
            out["a_point"] = (up, _deepest(up, _window(up, sn, up.h[u1])))
        else:
            out["upper_incisor"] = out["a_point"] = (None, "no bone between the subnasale and the stomion")
    w = _window(lo, sto + 5.0, bp) if lo is not None else np.zeros(0, int)
    wp = _window(lo, bp - 3.0, -np.inf) if lo is not None else np.zeros(0, int)
    if w.size and wp.size:
        l1 = w[np.argmax(lo.a[w])]
        pog = wp[np.argmax(lo.a[wp])]
        out["lower_incisor"], out["pogonion"] = (lo, int(l1)), (lo, int(pog))
        out["b_point"] = (lo, _deepest(lo, _window(lo, lo.h[l1], lo.h[pog])))
        below = np.flatnonzero((lo.h < lo.h[pog]) & (lo.a >= lo.a[pog] - 15.0))
        out["menton"] = ((lo, int(below[np.argmin(lo.h[below])])) if below.size
                         else (None, "no bone below the pogonion"))
    else:
        for name in ("lower_incisor", "b_point", "pogonion", "menton"):
            out[name] = (None, "no lower-jaw bone in the mid-sagittal plane")
    return out


def bone_segment_at(prof, index, segment):
    """The plan segment carrying a bone Profile sample: that of the bone vertex
    with the largest weight in it (`/bone/segment`; -1 fixed, also without one)."""
    if segment is None:
        return -1
    v = prof.verts[index][int(np.argmax(prof.weights[index]))]
    return int(np.asarray(segment)[v])


def segment_transform(transforms, s):
    """The 4x4 rigid transform of segment s (-1: the identity) from a step's
    `segment_transforms` (array, list or JSON text; None: nothing moves)."""
    if s < 0 or transforms is None:
        return np.eye(4)
    if isinstance(transforms, (str, bytes)):
        transforms = json.loads(transforms)
    T = np.asarray(transforms, float).reshape(-1, 4, 4)
    if s >= len(T):
        raise InputError(f"/bone/segment names segment {s}, but the step stores {len(T)} segment transforms")
    return T[s]


def moved_bone(vertices, segment, transforms):
    """Bone vertices after the step: transform @ vertex for the moving segments."""
    moved = np.array(vertices, dtype=float)
    if segment is None or transforms is None:
        return moved
    if isinstance(transforms, (str, bytes)):
        transforms = json.loads(transforms)
    T = np.asarray(transforms, float).reshape(-1, 4, 4)
    seg = np.asarray(segment)
    for s in np.unique(seg[seg >= 0]):
        m = seg == s
        moved[m] = vertices[m] @ T[s, :3, :3].T + T[s, :3, 3]
    return moved


# ---------------------------------------------------------------- movements

def movement_rows(skin_before, skin_after, triangles, frame, bone=None, attach=None, move_frame=None):
    """One dict per soft-tissue landmark (with its bone counterpart) holding
    the positions before/after, the movement (x, y, z, anterior, superior,
    lateral, |d|) and the soft/hard ratio along the face direction.

    frame: the frame the landmarks are found in (anatomical_frame); move_frame:
    the one the movement's anterior/superior/lateral and the ratio are in
    (movement_frame; default `frame`).

    bone: optional dict vertices, triangles, segment (per vertex, or None),
    transforms (the step's segment_transforms, or None), names (the plan's
    segment names); attach: optional (before, after) (nv, 3) skull
    attachment points, used for the bone movement under a landmark when
    there is no bone surface."""
    move_frame = frame if move_frame is None else move_frame
    ant = move_frame[0]
    prof = mid_sagittal_profile(skin_before, triangles, frame)
    found = soft_landmarks(prof)
    hard, names = {}, []
    if bone is not None:
        heights = {k: (float(prof.h[i]) if i is not None else None) for k, (i, _) in found.items()}
        hard = hard_landmarks(bone["vertices"], bone["triangles"], frame, prof.origin, heights)
        names = list(bone.get("names") or [])
    rows = []
    for name in SOFT_LANDMARKS:
        idx, reason = found[name]
        row = {"landmark": name, "label": LABELS[name], "status": "ok" if idx is not None else reason}
        if idx is not None:
            p0, p1 = prof.points(skin_before, idx), prof.points(skin_after, idx)
            row.update(_move_fields("", p0, p1, move_frame))
            counterpart = HARD_COUNTERPART[name]
            h0 = h1 = None
            if counterpart is not None and bone is not None:
                bprof, bidx = hard[counterpart]
                if bprof is not None:
                    # a point of the segment that carries it: moved by that segment's rigid transform
                    s = bone_segment_at(bprof, bidx, bone.get("segment"))
                    T = segment_transform(bone.get("transforms"), s)
                    h0 = bprof.points(bone["vertices"], bidx)
                    h1 = T[:3, :3] @ h0 + T[:3, 3]
                    row["bone_source"] = counterpart
                    row["bone_segment"] = segment_label(s, names)
                    note = _cut_nearby(bone, s, h0, h1, names)
                    if note:
                        row["bone_note"] = note
                else:
                    row["bone_source"] = f"{counterpart}: {bidx}"
            elif counterpart is not None and attach is not None:
                h0, h1 = prof.points(attach[0], idx), prof.points(attach[1], idx)
                row["bone_source"] = "attachment"
            if name == "cervical_point":
                m0, m1 = neck_measures(prof, found, skin_before), neck_measures(prof, found, skin_after)
                for key, _, _ in NECK_MEASURES:
                    row[f"{key}_before"], row[f"{key}_after"] = m0[key], m1[key]
                    row[f"{key}_change"] = m1[key] - m0[key]
            if h0 is not None:
                row.update(_move_fields("bone_", h0, h1, move_frame))
                hard_move = float((h1 - h0) @ ant)
                row["ratio"] = (row["d_anterior"] / hard_move if abs(hard_move) >= MIN_BONE_MOVE_MM
                                else None)
        rows.append(row)
    return rows, prof, found


def _cut_nearby(bone, s, p0, p1, names):
    """A note when bone of another segment, which would move the point otherwise,
    lies within CUT_NEARBY_MM of a bone landmark (the plan's cut runs next to it)."""
    seg = bone.get("segment")
    if seg is None:
        return None
    seg = np.asarray(seg)
    other = np.flatnonzero(seg != s)
    if other.size == 0:
        return None
    dist = np.linalg.norm(bone["vertices"][other] - p0, axis=1)
    k = int(np.argmin(dist))
    if dist[k] > CUT_NEARBY_MM:
        return None
    s2 = int(seg[other[k]])
    T = segment_transform(bone.get("transforms"), s2)
    moved = T[:3, :3] @ p0 + T[:3, 3]
    if np.linalg.norm(moved - p1) < MIN_BONE_MOVE_MM:
        return None
    return (f"{dist[k]:.1f} mm from bone of segment {segment_label(s2, names)!r} (which would move it "
            f"{np.linalg.norm(moved - p0):.2f} mm): the plan's cut runs next to this landmark")


def _move_fields(prefix, p0, p1, frame):
    ant, sup, lat = frame
    d = p1 - p0
    out = {}
    for k, axis in enumerate("xyz"):
        out[f"{prefix}before_{axis}"] = float(p0[k])
        out[f"{prefix}after_{axis}"] = float(p1[k])
    for k, axis in enumerate("xyz"):
        out[f"{prefix}d_{axis}"] = float(d[k])
    out[f"{prefix}d_anterior"] = float(d @ ant)
    out[f"{prefix}d_superior"] = float(d @ sup)
    out[f"{prefix}d_lateral"] = float(d @ lat)
    out[f"{prefix}d_norm"] = float(np.linalg.norm(d))
    return out


# ---------------------------------------------------------------- reading a result

def segment_names(plan_text):
    """The plan's segment names in order (`segment1` … where a segment has none),
    from a result's `plan` attribute; [] when the text is not a plan."""
    from .plan_terms import plan_segments
    return [seg.name for seg in plan_segments(plan_text) or []]


def segment_label(s, names):
    """How a table names segment s: its plan name, `fixed` for -1."""
    if s < 0:
        return "fixed"
    return names[s] if s < len(names) else f"segment{s + 1}"


def step_landmarks(result):
    """(rows, info) of movement_rows for one loaded step (outputs/step.py Result): the landmarks on
    its skin before, their bone counterparts on its bone surface (or the attachment points)."""
    bone = None
    if result.bone is not None:
        b = result.bone
        bone = {"vertices": b.vertices, "triangles": b.triangles, "segment": b.segment, "transforms": b.transforms,
                "names": segment_names(result.plan)}
    move_frame = getattr(result, "move_frame", None) or movement_frame(result.attrs)
    frame_name = movement_frame_name(result.attrs)
    frame_words = movement_frame_name(result.attrs, words=True)
    rows, prof, found = movement_rows(result.skin_before, result.skin_after, result.triangles, result.frame,
                                      bone=bone, attach=result.attach, move_frame=move_frame)
    for row in rows:
        row["frame"] = frame_name
    info = {"path": result.path, "step": result.step, "fraction": result.fraction, "frame": result.frame,
            "move_frame": move_frame, "move_frame_name": frame_words,
            "bone_source": ("bone surface" if bone else "attachment points" if result.attach
                            else "nowhere: the result stores no moved bone"),
            "profile": prof, "found": found}
    return rows, info


def result_landmarks(path, step=None):
    """(rows, info) for one step of a result file (default the last): its loaded Result's landmarks."""
    # step.py loads through this module's frame and bone helpers: imported here, not at the top
    from .step import load_result
    return load_result(path, step).landmarks


# ---------------------------------------------------------------- tables

CSV_COLUMNS = (["landmark", "status"]
               + [f"before_{a}" for a in "xyz"] + [f"after_{a}" for a in "xyz"]
               + [f"d_{a}" for a in "xyz"] + ["d_anterior", "d_superior", "d_lateral", "d_norm"]
               + ["bone_source", "bone_d_anterior", "bone_d_superior", "bone_d_norm", "ratio"]
               + ["bone_segment"] + [f"bone_before_{a}" for a in "xyz"] + [f"bone_after_{a}" for a in "xyz"]
               + [f"{key}_{when}" for key, _, _ in NECK_MEASURES for when in ("before", "after", "change")]
               + ["frame"])
TEXT_COLUMNS = ("landmark", "status", "bone_source", "bone_segment", "frame")


def fmt(value, digits=2):
    """The one text form of a table cell (CSV, inspect and report agree); a number that
    rounds to zero has no sign (z), so the text does not depend on how the BLAS rounded."""
    if value is None:
        return UNDEFINED
    if isinstance(value, float):
        return f"{value:z.{digits}f}"
    return str(value)


def table_cells(rows):
    """Rows of strings over CSV_COLUMNS; missing values are 'undefined'."""
    out = []
    for row in rows:
        cells = []
        for col in CSV_COLUMNS:
            if col in TEXT_COLUMNS:
                cells.append(str(row.get(col, "")))
            elif col == "ratio":
                cells.append(fmt(row.get("ratio")) if "ratio" in row else "")
            else:
                cells.append(fmt(row[col]) if col in row else "")
        out.append(cells)
    return out


def csv_text(rows):
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    writer.writerows(table_cells(rows))
    return buf.getvalue()


def text_table(rows, info=None):
    """The table `facepetsc inspect` and `facepetsc landmarks` print."""
    lines = []
    if info is not None:
        lines.append(f"landmarks (step {info['step']}; mm; ant/sup/lat in "
                     f"{info.get('move_frame_name', 'the anatomical frame')}, lat = the patient's right; "
                     f"bone movement from {info['bone_source']}):")
    head = f"  {'landmark':<28}{'d_ant':>8}{'d_sup':>8}{'d_lat':>8}{'|d|':>8}{'bone_ant':>10}{'ratio':>10}  note"
    lines.append(head)
    for row in rows:
        if row["status"] != "ok":
            lines.append(f"  {row['label']:<28}{'':>8}{'':>8}{'':>8}{'':>8}{'':>10}{'':>10}  {row['status']}")
            continue
        bone = fmt(row["bone_d_anterior"]) if "bone_d_anterior" in row else ""
        ratio = fmt(row.get("ratio")) if "bone_d_anterior" in row else ""
        note = ""
        if "bone_d_anterior" in row and row.get("ratio") is None:
            note = f"ratio undefined: bone moved < {MIN_BONE_MOVE_MM:g} mm"
        elif HARD_COUNTERPART[row["landmark"]] is None:
            note = "no bone counterpart"
        lines.append(f"  {row['label']:<28}{row['d_anterior']:z8.2f}{row['d_superior']:z8.2f}"
                     f"{row['d_lateral']:z8.2f}{row['d_norm']:z8.2f}{bone:>10}{ratio:>10}  {note}")
    lines.extend(measure_lines(rows))
    lines.extend(bone_table(rows))
    return "\n".join(lines)


def measure_rows(rows):
    """(label, unit, before, after, change) of each neck measure (NECK_MEASURES); values None
    (undefined) when the cervical point is not found, with its reason as the last item."""
    row = next((r for r in rows if r["landmark"] == "cervical_point"), None)
    out = []
    for key, unit, label in NECK_MEASURES:
        if row is not None and f"{key}_before" in row:
            out.append((label, unit, row[f"{key}_before"], row[f"{key}_after"], row[f"{key}_change"], ""))
        else:
            out.append((label, unit, None, None, None, row["status"] if row is not None else "not measured"))
    return out


def measure_lines(rows):
    """The neck measures' lines of the text table."""
    lines = ["  neck measures (mid-sagittal profile):"]
    for label, unit, b, a, c, reason in measure_rows(rows):
        lines.append(f"  {label:<40} before {fmt(b):>9} {unit}, after {fmt(a):>9} {unit}, change {fmt(c):>8} {unit}"
                     + (f"  ({reason})" if reason else ""))
    return lines


def bone_rows(rows):
    """(bone landmark, its soft-tissue landmark, segment, before, after, d) per located bone landmark."""
    out = []
    for row in rows:
        if "bone_segment" not in row:
            continue
        p0 = np.array([row[f"bone_before_{a}"] for a in "xyz"])
        p1 = np.array([row[f"bone_after_{a}"] for a in "xyz"])
        out.append((LABELS[row["bone_source"]], LABELS[row["landmark"]], row["bone_segment"], p0, p1, row))
    return out


def _xyz(p):
    return "(" + ", ".join(fmt(float(x)) for x in p) + ")"


def bone_table(rows):
    """The bone landmarks' lines of the text table: where each is before and after, and its segment."""
    found = bone_rows(rows)
    if not found:
        return []
    lines = ["  bone landmarks (x, y, z mm; each moves with the plan segment that carries it):",
             f"  {'bone landmark':<16}{'of':<28}{'segment':<12}{'before':<28}{'after':<28}{'d_ant':>7}{'|d|':>7}"]
    for name, soft, seg, p0, p1, row in found:
        lines.append(f"  {name:<16}{soft:<28}{seg:<12}{_xyz(p0):<28}{_xyz(p1):<28}"
                     f"{row['bone_d_anterior']:z7.2f}{row['bone_d_norm']:z7.2f}"
                     + (f"  note: {row['bone_note']}" if "bone_note" in row else ""))
    return lines
