"""Cephalometric bone landmarks found automatically on the CT, and the jaws told apart.

Every step works on the bone mask (HU above the bone threshold) in the
pipeline's internal millimetres; nothing here knows a plan. In order:

1. `split_jaws`: the mandible is the bone that comes apart from the skull
   when the threshold is raised (the condyles and the teeth touch the skull
   at the bone threshold, not at a denser one): the first level, in 100 HU
   steps, with a second component of at least MANDIBLE_MIN_CM3 below the
   skull's centre, spanning at least 40 mm across; the bone-threshold voxels
   are then given to the nearer of the two pieces (the mandible's within 10 mm
   of it), so the mandible keeps its whole cortex. Bone joined to neither (the
   hyoid, a loose fragment) is `other`. For the plans (model.h5's part map,
   `part_voxels`) other bone within FRAGMENT_JOIN_MM of a jaw is that jaw's
   (thin walls and streaked teeth broken off at the threshold); the landmarks
   are found on the parts as split.
2. `mid_sagittal_plane`: the skull's plane of mirror symmetry, by mirror-ICP
   (its surface voxels reflected, registered back onto themselves, trimmed to the
   best 80 %; the symmetry is the reflection composed with the registration).
3. A provisional frame: left = the plane's normal, anterior = the scanner's
   face direction in the plane; the orbitales (pits of the skull's frontal
   depth map) and porions (the ear canals' air) are found in it, and the
   clinical frame (clinical_frame.py) is built from them.
4. In the clinical frame: the midline landmarks on the mid-sagittal slab
   (|left| <= 1.5 mm) of the skull and of the mandible, the mandible's
   bilateral ones on each side of it; each rule is in LANDMARKS.

Each landmark is found (a position and a confidence in (0, 1]: how clearly the
rule picked it, LANDMARKS' notes) or not (NaN, confidence 0, the reason).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage as ndi
from scipy.spatial import cKDTree

from facepetsc.log import get_logger

from .clinical_frame import clinical_frame

log = get_logger(__name__)

MANDIBLE_MIN_CM3 = 4.0
SPLIT_STEP_HU = 100.0
SPLIT_MAX_HU = 1500.0          # above the bone threshold
FACE_DEPTH_MM = 40.0          # the midline profile: bone within this of the skull's front
SLAB_MM = 1.5                  # half width of the mid-sagittal slab
BIN_MM = 1.0                   # the slab pictures' pixel
ANS_SPINE_MM = 2.0             # the ANS: its tip at least this in front of the profile 3-8 mm above it
FALLBACK_CONFIDENCE = 0.2      # the rule's point where the shape check failed (ANS, A/B)
CONDYLE_RISE_MM = 10.0         # the condyle: this far above the side's mandible 40 mm or more in front of it
GONIAL_DEG = (100.0, 150.0)    # the condylion-gonion-menton angle of a mandible with a ramus
FRAGMENT_JOIN_MM = 3.0         # other bone within this of a jaw's bone is that jaw's, broken at the threshold
PART_REACH_MM = 4.0            # /bone/part_voxels: a voxel this near a part's bone takes its part

# name, label, definition (the rule as found here), source of the anatomical definition
LANDMARKS = (
    ("nasion", "N", "the deepest point of the anterior bone profile in the mid-sagittal plane between the glabella "
     "and the nasal bones (searched from 2 to 40 mm above the orbitales' height)",
     "Jacobson, Radiographic Cephalometry (1995): the most anterior point of the frontonasal suture"),
    ("orbitale_right", "Or R", "the lowest point of the right orbit's margin: the lowest point of the orbit's "
     "opening seen from the front (bone more than 8 mm behind the closing of the frontal depth map), followed "
     "down to the rim (within 1.5 mm of it)", "Frankfort plane, Frankfurt 1884; Jacobson 1995"),
    ("orbitale_left", "Or L", "as orbitale_right, on the left", "Jacobson 1995"),
    ("porion_right", "Po R", "the highest point of the right external acoustic meatus where it runs in bone: the "
     "air tunnel into the head (outside air a 5 mm closing of the head fills) within 3 mm of bone, 50-120 mm "
     "behind the orbitale", "Frankfort plane, Frankfurt 1884 (anatomical porion); Jacobson 1995"),
    ("porion_left", "Po L", "as porion_right, on the left", "Jacobson 1995"),
    ("ans", "ANS", "the tip of the anterior nasal spine: the most anterior skull point in the slab joined to the upper "
     "incisal tip, 8-40 mm above it; a spine if it stands at least 2 mm in front of the profile 3-8 mm above it (the "
     "piriform aperture's edge), else the same point with confidence 0.2", "Jacobson 1995"),
    ("pns", "PNS", "the posterior tip of the hard palate: the most posterior slab bone joined to the ANS within "
     "the palate's band (8 mm below to 6 mm above the ANS), at most 65 mm behind it", "Jacobson 1995"),
    ("a_point", "A", "the deepest point of the anterior maxillary profile behind the chord from the ANS to the "
     "upper incisal tip (subspinale)", "Downs 1948"),
    ("upper_incisal_tip", "UIT", "the lowest skull point in the slab within 15 mm behind the front of the mandible",
     "Jacobson 1995 (upper incisor incisal edge)"),
    ("lower_incisal_tip", "LIT", "the highest mandible point in the slab within 15 mm behind its front",
     "Jacobson 1995 (lower incisor incisal edge)"),
    ("b_point", "B", "the deepest point of the anterior mandibular profile behind the chord from the lower "
     "incisal tip to the pogonion (supramentale)", "Downs 1948"),
    ("pogonion", "Pog", "the most anterior mandible point in the slab more than a third of the symphysis' height "
     "below its top", "Downs 1948"),
    ("gnathion", "Gn", "the symphysis point furthest along the bisector of anterior and inferior (between "
     "pogonion and menton on the contour)", "Jacobson 1995"),
    ("menton", "Me", "the lowest mandible point in the slab within 25 mm behind the pogonion", "Downs 1948"),
    ("gonion_right", "Go R", "the right mandible point furthest along the bisector of posterior and inferior "
     "(the angle's constructed gonion); not found without a condylar process (no ramus) or where the "
     "condylion-gonion-menton angle is outside 100-150 degrees", "Jacobson 1995"),
    ("gonion_left", "Go L", "as gonion_right, on the left", "Jacobson 1995"),
    ("condylion_right", "Co R", "the highest point of the right mandible within 20 mm of its most posterior point "
     "(the condyle's head; the coronoid process lies further forward); not found unless it rises at least "
     "10 mm above the side's mandible 40 mm or more in front of it (a condylar process)", "Jacobson 1995"),
    ("condylion_left", "Co L", "as condylion_right, on the left", "Jacobson 1995"),
)
NAMES = tuple(row[0] for row in LANDMARKS)
MIDLINE = ("nasion", "ans", "a_point", "upper_incisal_tip", "lower_incisal_tip", "b_point", "pogonion", "gnathion",
           "menton", "pns")
PAIRS = (("orbitale_left", "orbitale_right"), ("porion_left", "porion_right"), ("gonion_left", "gonion_right"),
         ("condylion_left", "condylion_right"))
PART_NAMES = ("none", "skull", "mandible", "other")


@dataclass
class Frame:
    """An orthonormal frame: origin and unit anterior, superior, left (internal mm)."""
    origin: np.ndarray
    anterior: np.ndarray
    superior: np.ndarray
    left: np.ndarray

    def coords(self, p):
        """(a, h, l) coordinates of points (..., 3)."""
        d = np.asarray(p, float) - self.origin
        return np.stack([d @ self.anterior, d @ self.superior, d @ self.left], axis=-1)

    def point(self, a, h, l=0.0):
        return self.origin + a * self.anterior + h * self.superior + l * self.left


@dataclass
class BoneLandmarks:
    """The landmarks (internal mm), the jaws' voxel labels and the mid-sagittal plane."""
    positions: dict = field(default_factory=dict)    # name -> (3,) or None
    confidence: dict = field(default_factory=dict)   # name -> float in [0, 1]
    status: dict = field(default_factory=dict)       # name -> "ok" or the reason
    parts: np.ndarray | None = None                  # (z, y, x) uint8: PART_NAMES index per voxel
    plane_point: np.ndarray | None = None
    plane_normal: np.ndarray | None = None           # towards the patient's left
    plane_rms_mm: float = float("nan")
    frame: Frame | None = None                       # the clinical frame (clinical_frame.py)
    frame_source: str = ""
    info: dict = field(default_factory=dict)

    def found(self, name):
        return self.positions.get(name) is not None

    def set(self, name, position, confidence):
        self.positions[name] = np.asarray(position, float)
        self.confidence[name] = float(np.clip(confidence, 0.01, 1.0))
        self.status[name] = "ok"

    def miss(self, name, reason):
        self.positions[name] = None
        self.confidence[name] = 0.0
        self.status[name] = f"not found: {reason}"


# ---------------------------------------------------------------- the jaws

def _voxel_points(mask, spacing, jitter=False):
    """Internal mm (x, y, z) of the voxels of a (z, y, x) mask; with `jitter`, each voxel as points spread over
    its extent along z (one per mm), so 1 mm bins of a coarse-slice CT have no holes."""
    k, j, i = np.nonzero(mask)
    sz, sy, sx = spacing
    p = np.column_stack([i * sx, j * sy, k * sz]).astype(float)
    if jitter and sz > 1.0:
        n = int(np.ceil(sz))
        offs = (np.arange(n) + 0.5) / n * sz - 0.5 * sz
        p = np.concatenate([p + [0.0, 0.0, o] for o in offs])
    return p


def split_jaws(hu, spacing, threshold, superior, lateral_span_axis):
    """(parts (z, y, x) uint8 PART_NAMES, info): skull 1, mandible 2, other bone 3 (rule: the module's 1.)."""
    spacing = np.asarray(spacing, float)
    voxel_mm3 = float(np.prod(spacing))
    base = hu > threshold
    parts = np.zeros(hu.shape, np.uint8)
    info = {"split_hu": None}
    lab, n = ndi.label(base)
    if n == 0:
        return parts, info
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    skull0 = lab == np.argmax(sizes)
    mandible0 = None
    for t in np.arange(threshold, threshold + SPLIT_MAX_HU + 1, SPLIT_STEP_HU):
        lab, n = ndi.label(hu > t)
        if n < 2:
            continue
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        order = np.argsort(sizes)[::-1]
        big = order[0]
        objs = ndi.find_objects(lab)
        cbig = np.array(ndi.center_of_mass(lab == big))[::-1] * spacing[::-1]
        for c in order[1:6]:
            if sizes[c] * voxel_mm3 < MANDIBLE_MIN_CM3 * 1000:
                break
            sl = objs[c - 1]
            pts = _voxel_points(lab[sl] == c, spacing) + np.array([sl[2].start, sl[1].start, sl[0].start]) * \
                spacing[::-1]
            cc = pts.mean(axis=0)
            span = np.ptp(pts @ lateral_span_axis)
            if (cc - cbig) @ superior < -20.0 and span >= 40.0:
                mandible0 = np.zeros(hu.shape, bool)
                mandible0[sl] = lab[sl] == c
                skull0 = lab == big
                info["split_hu"] = float(t)
                break
        if mandible0 is not None:
            break
    if mandible0 is None:
        lab, _ = ndi.label(base)
        parts[base] = 3
        parts[np.isin(lab, np.unique(lab[skull0]))] = 1
        info["mandible"] = f"the mandible does not come apart from the skull at any threshold up to " \
                           f"{threshold + SPLIT_MAX_HU:g} HU"
        return parts, info
    # both grown back into the bone mask: a voxel of their bone goes to the nearer of the two (the mandible's
    # within 10 mm of its seed), bone joined to neither is other
    lab, _ = ndi.label(base)
    joined = np.isin(lab, np.unique(lab[skull0 | mandible0]))
    parts[base] = 3
    parts[joined] = 1
    box = ndi.find_objects(mandible0.astype(np.uint8))[0]
    grow = np.ceil(12.0 / spacing).astype(int)
    box = tuple(slice(max(b.start - g, 0), min(b.stop + g, n)) for b, g, n in zip(box, grow, hu.shape))
    d_mand = ndi.distance_transform_edt(~mandible0[box], sampling=spacing)
    d_skull = ndi.distance_transform_edt(~(skull0[box] & ~mandible0[box]), sampling=spacing)
    mand = np.zeros(hu.shape, bool)
    mand[box] = joined[box] & (d_mand < d_skull) & (d_mand <= 10.0)
    parts[mand] = 2
    info["mandible_cm3"] = float(mand.sum() * voxel_mm3 / 1000)
    info["other_cm3"] = float((parts == 3).sum() * voxel_mm3 / 1000)
    return parts, info


def _join_fragments(parts, spacing):
    """Bone joined to neither jaw but within FRAGMENT_JOIN_MM of one (thin walls and streaked teeth the bone
    threshold broke off: the conchae, the septum, a root) given to the nearer jaw, in place; the number of
    fragments joined. Bone further away (the hyoid, the vertebrae below the skull's bone) stays other."""
    other = parts == 3
    jaws = (parts == 1) | (parts == 2)
    if not other.any() or not jaws.any():
        return 0
    lab, n = ndi.label(other, structure=np.ones((3, 3, 3), bool))
    shell = jaws & ~ndi.binary_erosion(jaws)                           # a jaw's nearest voxel is on its surface
    surface = _voxel_points(shell, spacing)
    dist, idx = cKDTree(surface).query(_voxel_points(other, spacing), distance_upper_bound=FRAGMENT_JOIN_MM + 1e-6)
    near = np.isfinite(dist)
    frag = lab[other]
    best = np.full(n + 1, np.inf)
    np.minimum.at(best, frag[near], dist[near])
    give = np.zeros(n + 1, np.uint8)
    at = near & (dist <= best[frag])                                    # each fragment's voxel nearest a jaw
    give[frag[at]] = parts[shell][idx[at]]
    joined = give[lab] > 0
    parts[joined] = give[lab][joined]
    return int(np.count_nonzero(give))


# ---------------------------------------------------------------- the mid-sagittal plane

def _kabsch(src, dst):
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cd - r @ cs


def _mirror_icp(p, tree, n0, c0, iterations, keep):
    """(point, normal, trimmed RMS) of mirror-ICP from the plane through c0 with normal n0."""
    m_lin = np.eye(3) - 2 * np.outer(n0, n0)
    m_t = 2 * (c0 @ n0) * n0
    q = p @ m_lin.T + m_t                                  # reflected
    r, t = np.eye(3), np.zeros(3)
    rms = np.inf
    for _ in range(iterations):
        dist, idx = tree.query(q @ r.T + t, workers=-1)      # threads: the same answers, half the time on 2 cores
        sel = dist <= np.quantile(dist, keep)
        r, t = _kabsch(q[sel], p[idx[sel]])
        new_rms = float(np.sqrt(np.mean(dist[sel] ** 2)))
        if abs(rms - new_rms) < 1e-4:
            rms = new_rms
            break
        rms = new_rms
    s_lin, s_t = r @ m_lin, r @ m_t + t
    _, v = np.linalg.eigh(0.5 * (s_lin + s_lin.T))
    n = v[:, 0]
    mid = 0.5 * (p + p @ s_lin.T + s_t)
    return mid.mean(axis=0), n, rms


def mid_sagittal_plane(points, normal0, n_points=6000, iterations=40, keep=0.8, seed=0):
    """(point, unit normal (the sign of normal0), trimmed RMS mm) of the points' mirror plane: mirror-ICP from
    the guess and from the three best of the normals within 20 degrees of it (5 degree steps, by the mirror
    image's median distance), the one of least RMS; so it starts near the plane however the head lies."""
    rng = np.random.default_rng(seed)
    p = points[rng.choice(len(points), min(n_points, len(points)), replace=False)]
    n_guess = np.asarray(normal0, float) / np.linalg.norm(normal0)
    c0 = p.mean(axis=0)
    tree = cKDTree(p)
    u = np.cross(n_guess, [1.0, 0.0, 0.0] if abs(n_guess[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(n_guess, u)
    probe = p[:: max(1, len(p) // 1500)]
    scored = []
    for ta in np.radians(np.arange(-20, 21, 5)):
        for tb in np.radians(np.arange(-20, 21, 5)):
            n = n_guess + np.tan(ta) * u + np.tan(tb) * w
            n /= np.linalg.norm(n)
            q = probe - 2 * ((probe - c0) @ n)[:, None] * n
            scored.append((float(np.median(tree.query(q, workers=-1)[0])), tuple(n)))
    starts = [n_guess] + [np.array(n) for _, n in sorted(scored)[:3]]
    point, n, rms = min((_mirror_icp(p, tree, s, c0, iterations, keep) for s in starts), key=lambda f: f[2])
    return point, (n if n @ n_guess >= 0 else -n), rms


# ---------------------------------------------------------------- pictures in the frame

class Slab:
    """A 1 mm picture (a, h) of the points of a mask in the frame's slab |l| <= SLAB_MM."""

    def __init__(self, ahl):
        sel = np.abs(ahl[:, 2]) <= SLAB_MM
        ah = ahl[sel, :2]
        self.empty = len(ah) == 0
        if self.empty:
            return
        self.a0, self.h0 = np.floor(ah.min(axis=0)) - 1
        ij = np.floor((ah - [self.a0, self.h0]) / BIN_MM).astype(int)
        self.img = np.zeros(ij.max(axis=0) + 2, bool)
        self.img[ij[:, 0], ij[:, 1]] = True
        self.img = ndi.binary_closing(self.img, np.ones((1, 3))) | self.img   # 2 mm slices: no lone gaps in h

    def a(self, i):
        return self.a0 + (np.asarray(i) + 0.5) * BIN_MM

    def h(self, j):
        return self.h0 + (np.asarray(j) + 0.5) * BIN_MM

    def pixels(self, mask=None):
        """(a, h) of the picture's pixels (within `mask`)."""
        i, j = np.nonzero(self.img if mask is None else self.img & mask)
        return self.a(i), self.h(j)

    def envelope(self, depth_mm=np.inf):
        """(h, a): for each height the most anterior pixel, of those within depth_mm of the picture's front
        (heights without one left out: a gap)."""
        img = self.img.copy()
        if np.isfinite(depth_mm):
            img[self.a(np.arange(img.shape[0])) < self.a(img.shape[0] - 1) - depth_mm - 1.0, :] = False
            front = np.flatnonzero(img.any(axis=1))
            if front.size:
                img[self.a(np.arange(img.shape[0])) < self.a(front.max()) - depth_mm, :] = False
        has = img.any(axis=0)
        j = np.flatnonzero(has)
        i = img.shape[0] - 1 - np.argmax(img[::-1, :], axis=0)
        return self.h(j), self.a(i[j])


def _deepest(h, a, top, bottom):
    """(h, a, depth) of the envelope point deepest behind the chord between heights top and bottom."""
    sel = (h <= top) & (h >= bottom)
    if sel.sum() < 3:
        return None
    hs, as_ = h[sel], a[sel]
    i0, i1 = np.argmax(hs), np.argmin(hs)
    span = hs[i1] - hs[i0]
    chord = as_[i0] + (as_[i1] - as_[i0]) * (hs - hs[i0]) / (span if abs(span) > 1e-9 else 1.0)
    k = int(np.argmax(chord - as_))
    return hs[k], as_[k], float(chord[k] - as_[k])


# ---------------------------------------------------------------- the landmarks

def find_bone_landmarks(hu, spacing, threshold, anterior, superior, air_threshold=-400.0):
    """BoneLandmarks of a CT (z, y, x, HU) in internal mm; `anterior`, `superior`: the scanner's face and head
    directions (internal), the provisional frame's start."""
    spacing = np.asarray(spacing, float)
    out = BoneLandmarks()
    anterior = np.asarray(anterior, float) / np.linalg.norm(anterior)
    superior = np.asarray(superior, float) - (np.asarray(superior, float) @ anterior) * anterior
    superior /= np.linalg.norm(superior)
    left0 = np.cross(superior, anterior)
    parts, info = split_jaws(hu, spacing, threshold, superior, left0)
    out.parts, out.info = parts, info
    skull = parts == 1
    skull_pts = _voxel_points(skull & ~ndi.binary_erosion(skull), spacing)     # its surface voxels
    if len(skull_pts) < 100:
        for name in NAMES:
            out.miss(name, "no skull bone above the bone threshold")
        origin, a1, s1, l1, out.frame_source = clinical_frame(None, None, [None] * 2, [None] * 2, anterior, superior)
        out.frame = Frame(origin, a1, s1, l1)
        return out
    point, normal, rms = mid_sagittal_plane(skull_pts, left0)
    out.plane_point, out.plane_normal, out.plane_rms_mm = point, normal, rms
    ant = anterior - (anterior @ normal) * normal
    ant /= np.linalg.norm(ant)
    frame = Frame(point, ant, np.cross(ant, normal), normal)
    skull_vox = _voxel_points(parts == 1, spacing, jitter=True)
    mand_vox = _voxel_points(parts == 2, spacing, jitter=True) if (parts == 2).any() else np.zeros((0, 3))
    _lateral(out, hu, spacing, frame, frame.coords(skull_vox), air_threshold, parts)
    # the clinical frame from the Frankfort line; the midline and the mandible's landmarks in it
    sides = ("left", "right")
    origin, a1, s1, l1, source = clinical_frame(normal, point, [out.positions[f"orbitale_{s}"] for s in sides],
                                                [out.positions[f"porion_{s}"] for s in sides], anterior, superior)
    frame = Frame(origin, a1, s1, l1)
    out.frame, out.frame_source = frame, source
    near_edge = _scan_edges(hu.shape, spacing, frame)
    _midline(out, frame, frame.coords(skull_vox), frame.coords(mand_vox), near_edge)
    _mandible_sides(out, frame, frame.coords(mand_vox), near_edge)
    return out


def _scan_edges(shape, spacing, frame):
    """A test of whether frame points (a, h, l) lie within 2 mm of the scan's first or last slice."""
    sz = spacing[0]
    zmax = (shape[0] - 1) * sz

    def near(ahl):
        p = frame.point(ahl[..., 0:1], ahl[..., 1:2], ahl[..., 2:3])
        z = p[..., 2]
        return (z <= 2.0 + 1e-9) | (z >= zmax - 2.0 - 1e-9)
    return near


def _lateral(out, hu, spacing, frame, skull, air_threshold, parts):
    """Orbitales (the frontal depth map's pits) and porions (the ear canals)."""
    if len(skull) == 0:
        for name in ("orbitale_left", "orbitale_right", "porion_left", "porion_right"):
            out.miss(name, "no skull")
        return
    lo = np.floor(skull[:, [1, 2]].min(axis=0)) - 1
    ij = np.floor(skull[:, [1, 2]] - lo).astype(int)                    # (h, l) bins
    depth = np.full(ij.max(axis=0) + 1, -np.inf)
    np.maximum.at(depth, (ij[:, 0], ij[:, 1]), skull[:, 0])
    valid = np.isfinite(depth)
    floor = depth[valid].min() if valid.any() else 0.0
    d = np.where(valid, depth, floor)
    closed = ndi.grey_closing(d, size=(41, 41))
    pit = (closed - d > 8.0) & valid
    lab, n = ndi.label(pit)
    hv = lo[0] + np.arange(depth.shape[0]) + 0.5
    lv = lo[1] + np.arange(depth.shape[1]) + 0.5
    # the orbits: pits 15-50 mm to each side with skull bone under them (the rim; the gap between the jaws and
    # the bone's edges have none), as the pair that mirror each other best
    cands = {1.0: [], -1.0: []}
    for c in range(1, n + 1):
        jj, kk = np.nonzero(lab == c)
        lc = lv[kk].mean()
        side = 1.0 if lc > 0 else -1.0
        area = len(jj)
        if not (15.0 <= abs(lc) <= 50.0 and area >= 150 and np.ptp(hv[jj]) >= 12 and np.ptp(lv[kk]) >= 12):
            continue
        k_mid = int(np.round(np.median(kk)))
        j_low = int(jj[kk == k_mid].min()) if np.any(kk == k_mid) else int(jj.min())
        if not valid[max(j_low - 8, 0):j_low, k_mid].any():
            continue
        cands[side].append(((jj, kk), area * float(np.mean((closed - d)[jj, kk])), hv[jj].mean(), lc))
    pair, best_score = {1.0: None, -1.0: None}, 0.0
    for cl in cands[1.0] or [None]:
        for cr in cands[-1.0] or [None]:
            if cl is not None and cr is not None:
                if abs(cl[2] - cr[2]) > 15.0 or abs(cl[3] + cr[3]) > 15.0:
                    continue
                score = min(cl[1], cr[1]) * 2
            else:
                score = (cl or cr)[1] if (cl or cr) is not None else 0.0
            if score > best_score:
                pair, best_score = {1.0: cl, -1.0: cr}, score
    for side, sign in (("left", 1.0), ("right", -1.0)):
        best = pair[sign][0] if pair[sign] is not None else None
        name = f"orbitale_{side}"
        if best is None:
            out.miss(name, f"no orbit: no pit of at least 150 mm^2 and 8 mm depth with bone under it in the "
                           f"frontal bone 15-50 mm to the {side} of the mid-sagittal plane")
            continue
        jj, kk = best
        k = int(np.argmin(jj))
        j0, k0 = jj[k], kk[k]
        # the lowest point of a round margin: the vertex of a parabola fitted to the pit's lowest pixel of each
        # column within 12 mm of its middle column
        cols = np.unique(kk)
        cols = cols[np.abs(cols - np.median(kk)) <= 12]
        jmin = np.array([jj[kk == c].min() for c in cols])
        k0 = int(cols[np.argmin(jmin)])
        if len(cols) >= 5:
            c2, c1, _ = np.polyfit(cols.astype(float), jmin.astype(float), 2)
            if c2 > 0:
                k0 = int(np.clip(np.round(-c1 / (2 * c2)), cols.min(), cols.max()))
        j0 = int(jj[kk == k0].min()) if np.any(kk == k0) else int(jmin.min())
        j = j0
        while j - 1 >= 0 and valid[j - 1, k0] and closed[j - 1, k0] - d[j - 1, k0] > 1.5:
            j -= 1
        j_rim = max(j - 1, 0)
        a_rim = depth[j_rim, k0] if valid[j_rim, k0] else closed[j_rim, k0]
        depth_mm = float(np.mean((closed - d)[jj, kk]))
        out.set(name, frame.point(a_rim, hv[j_rim], lv[k0]), min(1.0, depth_mm / 20.0))
    _porions(out, hu, spacing, frame, air_threshold, parts)


def _porions(out, hu, spacing, frame, air_threshold, parts):
    """The ear canals: outside air a 5 mm closing of the head fills, near bone, in each side's search box."""
    for side, sign in (("left", 1.0), ("right", -1.0)):
        name = f"porion_{side}"
        orb = out.positions.get(f"orbitale_{side}")
        if orb is None:
            out.miss(name, f"needs the {side} orbitale to place its search")
            continue
        a_o, h_o, _ = frame.coords(orb)
        # the search box in the frame -> a voxel crop
        corners = np.array([frame.point(a, h, sign * ll) for a in (a_o - 130, a_o - 40) for h in (h_o - 35, h_o + 20)
                            for ll in (30.0, 95.0)])
        lo = np.clip(np.floor(corners.min(axis=0)[::-1] / spacing).astype(int), 0, hu.shape)
        hi = np.clip(np.ceil(corners.max(axis=0)[::-1] / spacing).astype(int) + 1, 0, hu.shape)
        if np.any(hi - lo < 3):
            out.miss(name, "its search box lies outside the scan")
            continue
        sl = tuple(slice(a, b) for a, b in zip(lo, hi))
        sub = hu[sl]
        head = sub > air_threshold
        # outside air: air joined to the sides of the box facing away from the mid-sagittal plane
        air = ~head
        lab, _ = ndi.label(air)
        pts_all = _voxel_points(np.ones(sub.shape, bool), spacing) + lo[::-1] * spacing[::-1]
        ahl = frame.coords(pts_all).reshape(sub.shape + (3,))
        lat = ahl[..., 2] * sign
        outer = lat >= np.quantile(lat, 0.97)
        outside_labels = np.unique(lab[outer & air])
        outside = np.isin(lab, outside_labels[outside_labels > 0])
        r = np.maximum(1, np.round(5.0 / spacing).astype(int))
        ball = _ellipsoid(r)
        closed = ndi.binary_closing(head, ball, border_value=1)
        canal = closed & outside
        bone = parts[sl] > 0
        dist = ndi.distance_transform_edt(~bone, sampling=spacing)
        near = canal & (dist <= 1.5) & (lat >= 30.0)          # canal air touching bone
        lab2, n2 = ndi.label(canal)
        counts = np.bincount(lab2[near], minlength=n2 + 1)
        counts[0] = 0
        if n2 == 0 or counts.max() < 3:
            out.miss(name, f"no air tunnel into the bone 30-95 mm to the {side} of the mid-sagittal plane, "
                           f"40-130 mm behind the orbitale")
            continue
        # the meatus: of the tunnels touching bone (3 voxels at least), the one reaching deepest into the head
        reach = ndi.minimum(lat, lab2, index=np.arange(n2 + 1))
        reach = np.where(counts >= 3, reach, np.inf)
        best_id = int(np.argmin(reach))
        score = int(counts[best_id])
        # steps from the open air along the tunnel: its bony part's first 3 mm is the meatus' opening (the mastoid
        # cells and the middle ear, which the air may join, lie further in)
        tunnel = lab2 == best_id
        steps = np.full(sub.shape, np.inf)
        front = tunnel & ndi.binary_dilation(outside & ~closed)
        n_step = 0
        while front.any() and n_step < 120:
            steps[front] = n_step
            n_step += 1
            front = ndi.binary_dilation(front) & tunnel & ~np.isfinite(steps)
        touch = near & tunnel & np.isfinite(steps)
        if not touch.any():
            out.miss(name, "the air tunnel does not reach bone")
            continue
        first = steps[touch].min()
        mm_per_step = float(spacing.min())
        top = ahl[touch & (steps <= first + 3.0 / mm_per_step)]
        top = top[top[:, 1] >= top[:, 1].max() - 0.5]
        p = top[int(np.argmax(top[:, 2] * sign))].copy()         # its roof, at its lateral end,
        p[0] = np.median(top[:, 0])                              # in the middle of the roof's run
        volume = float(score * np.prod(spacing))
        out.set(name, frame.point(*p), min(1.0, volume / 50.0))


def _ellipsoid(r):
    z, y, x = np.ogrid[-r[0]:r[0] + 1, -r[1]:r[1] + 1, -r[2]:r[2] + 1]
    return (z / max(r[0], 1)) ** 2 + (y / max(r[1], 1)) ** 2 + (x / max(r[2], 1)) ** 2 <= 1.0


def _extreme(a, h, sel, sign):
    """Index of the highest (sign +1) or lowest (-1) selected pixel; of those within 1 mm of it, the most
    anterior (a flat edge's front corner)."""
    hs = np.where(sel, sign * h, -np.inf)
    near = hs >= hs.max() - 1.0
    return int(np.argmax(np.where(near, a, -np.inf)))


def _midline(out, frame, skull, mand, near_edge):
    s_slab, m_slab = Slab(skull), Slab(mand)
    # the mandible first: its front places the upper incisal tip's window
    if m_slab.empty:
        for name in ("lower_incisal_tip", "b_point", "pogonion", "gnathion", "menton", "upper_incisal_tip"):
            out.miss(name, out.info.get("mandible", "no mandible in the mid-sagittal plane"))
        a_front = None
    else:
        a, h = m_slab.pixels()
        a_front = a.max()
        front = a >= a_front - 8.0
        k = _extreme(a, h, front, +1)
        lit = frame.point(a[k], h[k])
        if near_edge(np.array([a[k], h[k], 0.0])):
            out.miss("lower_incisal_tip", "the mandible reaches the edge of the scan")
        else:
            out.set("lower_incisal_tip", lit, 0.8)
        eh, ea = m_slab.envelope()
        top, bottom = h[k], eh.min()
        low = eh <= top - (top - bottom) / 3.0
        if low.sum() == 0:
            out.miss("pogonion", "the symphysis is too short")
        else:
            kp = int(np.argmax(np.where(low, ea, -np.inf)))
            hp, ap = eh[kp], ea[kp]
            out.set("pogonion", frame.point(ap, hp), min(1.0, 0.5 + (ap - ea[low].mean()) / 10.0))
            d = _deepest(eh, ea, h[k], hp)
            if d is None:
                out.miss("b_point", "no contour between the lower incisal tip and the pogonion")
            elif d[2] < 0.5:
                # a straight or convex contour: its point at the middle height, said by the confidence
                mid = 0.5 * (h[k] + hp)
                j = int(np.argmin(np.abs(eh - mid)))
                out.set("b_point", frame.point(ea[j], eh[j]), FALLBACK_CONFIDENCE)
            else:
                out.set("b_point", frame.point(d[1], d[0]), min(1.0, d[2] / 4.0))
            sym = a >= ap - 25.0
            km = _extreme(a, h, sym, -1)
            if near_edge(np.array([a[km], h[km], 0.0])):
                out.miss("menton", "the chin runs out of the scan (the mandible reaches its last slice)")
                out.miss("gnathion", "needs the menton")
            else:
                out.set("menton", frame.point(a[km], h[km]), 0.8)
                kg = int(np.argmax(np.where(sym & (h <= hp), a - h, -np.inf)))
                out.set("gnathion", frame.point(a[kg], h[kg]), 0.8)
    if s_slab.empty:
        for name in ("nasion", "ans", "pns", "a_point", "upper_incisal_tip"):
            out.miss(name, "no skull in the mid-sagittal plane")
        return
    a, h = s_slab.pixels()
    eh, ea = s_slab.envelope(FACE_DEPTH_MM)
    uit = None
    if a_front is not None:
        win = (a >= a_front - 15.0) & (a <= a_front + 10.0)
        if win.any():
            k = _extreme(a, h, win, -1)
            uit = (a[k], h[k])
            out.set("upper_incisal_tip", frame.point(*uit), 0.8)
        else:
            out.miss("upper_incisal_tip", "no skull bone above the front of the mandible")
    # nasion: between glabella and nasal bones, above the orbitales
    orbs = [frame.coords(out.positions[n])[1] for n in ("orbitale_left", "orbitale_right") if out.found(n)]
    nasion = None
    if not orbs:
        out.miss("nasion", "needs an orbitale (its search starts at the orbitales' height)")
    else:
        h_or = float(np.mean(orbs))
        d = _deepest(eh, ea, h_or + 40.0, h_or + 2.0)
        win = np.sort(eh[(eh <= h_or + 40.0) & (eh >= h_or + 2.0)])
        gap = np.flatnonzero(np.diff(win) > 2.5 * BIN_MM)
        if d is not None and d[2] >= 1.0:
            nasion = (d[1], d[0])
            out.set("nasion", frame.point(d[1], d[0]), min(1.0, d[2] / 5.0))
        elif win.size and (gap.size or win[0] > h_or + 4.0):
            # the nasal bones are not in the slab: the frontal bone's lower end, where they join it
            top = win[gap[-1] + 1] if gap.size else win[0]
            k = int(np.flatnonzero(eh == top)[0])
            nasion = (ea[k], eh[k])
            out.set("nasion", frame.point(ea[k], eh[k]), 0.3)
        else:
            out.miss("nasion", "no concavity of the anterior bone profile 2-40 mm above the orbitales")
    # the maxilla's front: the slab bone joined to the upper incisal tip, from it up to 10 mm below the nasion
    if uit is None:
        for name in ("ans", "a_point", "pns"):
            out.miss(name, "needs the upper incisal tip")
        return
    top_h = (nasion[1] - 10.0) if nasion is not None else uit[1] + 40.0
    hs, as_ = s_slab.h(np.arange(s_slab.img.shape[1])), s_slab.a(np.arange(s_slab.img.shape[0]))
    region = s_slab.img & ((hs >= uit[1] - 1.0) & (hs <= top_h))[None, :] & (as_ >= uit[0] - 70.0)[:, None]
    lab, _ = ndi.label(region, np.ones((3, 3)))
    i0 = int(np.floor((uit[0] - s_slab.a0) / BIN_MM))
    j0 = int(np.floor((uit[1] - s_slab.h0) / BIN_MM))
    win = lab[max(i0 - 2, 0):i0 + 3, max(j0 - 2, 0):j0 + 3]
    ids = np.unique(win[win > 0])
    if ids.size == 0:
        for name in ("ans", "a_point", "pns"):
            out.miss(name, "no maxillary bone joined to the upper incisal tip")
        return
    maxilla = np.isin(lab, ids)
    front = maxilla & (as_ >= uit[0] - 30.0)[:, None]
    fa, fh = s_slab.pixels(front)
    above = fh >= uit[1] + 8.0
    if not above.any():
        for name in ("ans", "a_point", "pns"):
            out.miss(name, "the maxilla joined to the upper incisal tip ends within 8 mm above it")
        return
    k = int(np.argmax(np.where(above, fa + 1e-3 * fh, -np.inf)))
    ans = (fa[k], fh[k])
    # a spine: the tip stands in front of the profile just above it (the piriform aperture's edge)
    over = (eh >= ans[1] + 3.0) & (eh <= ans[1] + 8.0)
    spine = ans[0] - ea[over].max() if over.any() else np.inf
    out.info["ans_spine_mm"] = float(spine)
    if spine >= ANS_SPINE_MM:
        out.set("ans", frame.point(*ans), min(1.0, 0.4 + (ans[1] - uit[1]) / 30.0))
    else:
        # no spine stands out (a smooth maxilla, or the spine lost in the slab): the most anterior point, said
        # by the confidence
        out.set("ans", frame.point(*ans), FALLBACK_CONFIDENCE)
    fe_h = np.unique(fh)
    fe_a = np.array([fa[fh == x].max() for x in fe_h])
    d = _deepest(fe_h, fe_a, ans[1], uit[1])
    if d is None:
        out.miss("a_point", "no contour between the ANS and the upper incisal tip")
    elif d[2] < 0.3:
        # a straight or convex contour: its point at the middle height, said by the confidence
        j = int(np.argmin(np.abs(fe_h - 0.5 * (ans[1] + uit[1]))))
        out.set("a_point", frame.point(fe_a[j], fe_h[j]), FALLBACK_CONFIDENCE)
    else:
        out.set("a_point", frame.point(d[1], d[0]), min(1.0, d[2] / 3.0))
    # PNS: the back of that bone in the palate's band (3 mm above the upper incisal tip to 15 mm above the ANS)
    pal = maxilla & ((hs >= uit[1] + 3.0) & (hs <= ans[1] + 15.0))[None, :]
    pa, ph = s_slab.pixels(pal)
    k = int(np.argmin(pa))
    length = ans[0] - pa[k]
    if length < 25.0:
        out.miss("pns", f"the palate joined to the ANS is only {length:.0f} mm long")
        return
    out.set("pns", frame.point(pa[k], ph[k]), min(1.0, length / 45.0) * (0.5 if length > 65.0 else 1.0))


def _mandible_sides(out, frame, mand, near_edge):
    me = frame.coords(out.positions["menton"])[:2] if out.found("menton") else None
    for side, sign in (("left", 1.0), ("right", -1.0)):
        pts = mand[mand[:, 2] * sign >= 25.0] if len(mand) else mand
        if len(pts) < 50:
            reason = out.info.get("mandible", f"no mandible 25 mm or more to the {side} of the mid-sagittal plane")
            out.miss(f"gonion_{side}", reason)
            out.miss(f"condylion_{side}", reason)
            continue
        a, h = pts[:, 0], pts[:, 1]
        back = a <= a.min() + 20.0
        found = {}
        for name, score in ((f"condylion_{side}", np.where(back, h, -np.inf)), (f"gonion_{side}", -a - h)):
            # the extreme, as the mean of the points within 1 mm of it (a 2 mm slice's points spread 1 mm)
            top = score >= score.max() - 1.0
            found[name] = pts[top].mean(axis=0)
            if near_edge(pts[int(np.argmax(score))]):
                found[name] = "the mandible reaches the edge of the scan"
        co, go = found[f"condylion_{side}"], found[f"gonion_{side}"]
        weak = {}                      # name -> why the shape check failed: not found, for that reason
        if not isinstance(co, str):
            # a condylar process: the back's top rises above the mandible further forward (the body, the teeth)
            ahead = a >= co[0] + 40.0
            rise = co[1] - h[ahead].max() if ahead.any() else np.inf
            out.info[f"condyle_rise_{side}_mm"] = float(rise)
            if rise < CONDYLE_RISE_MM:
                weak[f"condylion_{side}"] = (f"no condylar process: the top of the mandible's back rises {rise:.1f} "
                                             f"mm above its part 40 mm or more in front (at least "
                                             f"{CONDYLE_RISE_MM:g} mm)")
        if not isinstance(go, str):
            if isinstance(co, str) or f"condylion_{side}" in weak:
                weak[f"gonion_{side}"] = "no ramus: needs the condylion"
            elif me is None:
                weak[f"gonion_{side}"] = "no gonial angle: needs the menton"
            else:
                u, v = co[:2] - go[:2], me - go[:2]
                angle = float(np.degrees(np.arccos(np.clip(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)), -1, 1))))
                out.info[f"gonial_angle_{side}_deg"] = angle
                if not GONIAL_DEG[0] <= angle <= GONIAL_DEG[1]:
                    weak[f"gonion_{side}"] = (f"no mandibular angle: condylion-gonion-menton {angle:.0f} degrees "
                                              f"(a ramus and body make {GONIAL_DEG[0]:g}-{GONIAL_DEG[1]:g})")
        for name, p in ((f"condylion_{side}", co), (f"gonion_{side}", go)):
            if isinstance(p, str):
                out.miss(name, p)
            elif name in weak:
                # the shape is not a ramus' (a shell's edge): its extreme is no gonion or condylion
                out.miss(name, weak[name])
            else:
                out.set(name, frame.point(*p), 0.7)


# ---------------------------------------------------------------- into the model

def part_voxels(parts, spacing, reach_mm=None):
    """(z, y, x) uint8, the parts as plans read them at any point (solvers/plan.py PartMap): split_jaws' parts with
    the fragments near a jaw joined to it (_join_fragments), then every voxel within reach_mm (PART_REACH_MM) of a
    part's voxel given the part of its nearest one, 0 beyond; so a point on the bone surface, a spring's
    attachment and a bone voxel's centre all get their bone's part."""
    reach = PART_REACH_MM if reach_mm is None else float(reach_mm)
    spacing = np.asarray(spacing, float)
    out = np.zeros(parts.shape, np.uint8)
    if not np.any(parts):
        return out
    parts = parts.copy()
    _join_fragments(parts, spacing)
    grow = np.ceil(reach / spacing).astype(int)
    box = ndi.find_objects((parts > 0).astype(np.uint8))[0]
    box = tuple(slice(max(b.start - g, 0), min(b.stop + g, n)) for b, g, n in zip(box, grow, parts.shape))
    sub = parts[box]
    dist, nearest = ndi.distance_transform_edt(sub == 0, sampling=spacing, return_indices=True)
    grown = sub[tuple(nearest)]
    grown[dist > reach] = 0
    out[box] = grown
    return out


def bone_parts(part_map, spacing, bone_vertices):
    """PART_NAMES index (uint8) of each bone-surface vertex (internal mm): the part map's (part_voxels) at the
    voxel holding it, 0 outside the grid."""
    v = np.asarray(bone_vertices, float).reshape(-1, 3)
    if part_map is None or not len(v):
        return np.zeros(len(v), np.uint8)
    idx = np.rint(v / np.asarray(spacing, float)[::-1]).astype(np.int64)[:, ::-1]
    ok = np.all((idx >= 0) & (idx < part_map.shape), axis=1)
    out = np.zeros(len(v), np.uint8)
    out[ok] = part_map[tuple(idx[ok].T)]
    return out


def model_entries(result, spacing, bone_vertices):
    """(datasets, points, vectors, attrs) for model.h5, in internal mm: the landmark tables, /bone/part and
    /bone/part_voxels (datasets), the frame's and the plane's points and vectors (mapped to the file's frame by
    the writer)."""
    pos = np.array([result.positions[n] if result.found(n) else [np.nan] * 3 for n in NAMES], float)
    part_map = part_voxels(result.parts, spacing) if result.parts is not None else None
    datasets = {"landmarks/bone_names": np.array(NAMES), "landmarks/bone_positions": pos,
                "landmarks/bone_confidence": np.array([result.confidence[n] for n in NAMES], float),
                "landmarks/bone_status": np.array([result.status[n] for n in NAMES]),
                "bone/part": bone_parts(part_map, spacing, bone_vertices)}
    if part_map is not None:
        datasets["bone/part_voxels"] = part_map
    f = result.frame
    points = {"clinical_origin_mm": f.origin}
    vectors = {"clinical_anterior": f.anterior, "clinical_superior": f.superior, "clinical_left": f.left}
    if result.plane_normal is not None:
        points["mid_sagittal_point_mm"] = result.plane_point
        vectors["mid_sagittal_normal"] = result.plane_normal
    attrs = {"clinical_frame_source": result.frame_source, "mid_sagittal_rms_mm": float(result.plane_rms_mm)}
    return datasets, points, vectors, attrs


# ---------------------------------------------------------------- the reference

def landmark_reference() -> str:
    """docs/landmarks.md: every bone landmark's rule and source, from LANDMARKS
    (``python -m facepetsc.preprocess.bone_landmarks > docs/landmarks.md``; a test keeps the two equal)."""
    lines = ["# Bone landmarks", "",
             "Generated from `preprocess/bone_landmarks.py` (`python -m facepetsc.preprocess.bone_landmarks > "
             "docs/landmarks.md`; `tests/test_bone_landmarks.py` checks the two agree). `facepetsc preprocess` "
             "finds them on the CT's bone (above the bone threshold) and stores them in model.h5 "
             "(`/landmarks/*`, docs/schema.md); `facepetsc landmarks --bone MODEL` prints them (`--csv`: a CSV) in "
             "the model's coordinates and in the clinical frame. Nothing here knows a plan.", "",
             "## How", ""]
    doc = __doc__.split("\n\n", 1)[1]
    lines += [doc.strip(), "",
              "The clinical frame (`preprocess/clinical_frame.py`): left = the mid-sagittal plane's normal, anterior "
              "= porions' midpoint to orbitales' midpoint in that plane (the Frankfort horizontal), superior = "
              "anterior x left, origin the porions' midpoint on the plane; without both porions and orbitales, the "
              "scanner's face direction in the mid-sagittal plane (model.h5 says which: `clinical_frame_source`). "
              "The midline and mandible landmarks are found in it.", "",
              "Confidence: 1 for a clear find; lower where the rule's evidence was weak (a shallow pit, a short "
              "palate, a straight contour where a concavity was expected: A and B point then take the contour's "
              "point at the middle height, confidence 0.2; ANS without a spine standing 2 mm out: the most anterior "
              "point, 0.2; nasion without the nasal bones in the midline slab: the frontal bone's lower end, 0.3). 0 "
              "and a reason: not found; so are the gonia and condylia of a mandible without a condylar process or a "
              "gonial angle of 100-150 degrees (the reason says which).",
              "",
              "Measured (tests/test_bone_landmarks.py): on a phantom (tests/skull_phantom.py) with orbits, ear "
              "canals, an anterior nasal spine, A and B point recesses, a chin, rami and condyles at known places, "
              "every landmark it has within 2 mm; on the same phantom without the spine, recesses, chin and rami "
              "(an ellipsoid shell) ANS, A and B point fall back (confidence 0.2) and the gonia and condylia are not "
              "found, with the reason; "
              "on the shipped CT (2 mm slices, dental metal) the midline order holds "
              "and each left/right pair mirrors within 5 mm; the CT turned 10 degrees about each axis "
              "(tests/test_clinical_frame.py) moves the clinical frame with it within 3.5 degrees (a 2 mm slice is "
              "1.4 degrees on the porion-orbitale line) and a clinical move (advance 5, impact 2, shift 1, pitch 3 "
              "about the condyles) moves the chin by the same vector in the clinical frame within 0.6 mm; the "
              "landmarks themselves move by 2-10 mm (the 2 mm slices resampled; the weak ones, B point and nasion, "
              "more).", "",
              "On the shipped CT (`facepetsc landmarks --bone cthead_model.h5 --png docs/landmarks_cthead.png`):", "",
              "![bone landmarks on the shipped CT](landmarks_cthead.png)", "",
              "## The landmarks", "", "| name | label | rule | source |", "|---|---|---|---|"]
    for name, label, rule, source in LANDMARKS:
        lines.append(f"| `{name}` | {label} | {rule} | {source} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(landmark_reference(), end="")
