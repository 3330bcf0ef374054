"""Tissue classes by intensity (seed Table 1) and their spring stiffness.

Classes, by increasing HU: air, dark_fat, bright_fat, muscle, skin, bone.
Thresholds (upper HU bound of each class but the last) are either given or
found from the histogram: air/tissue and bone thresholds are fixed HU values
(options), the four soft-tissue classes are a 1-D Gaussian mixture fitted by
EM to the histogram of the soft-tissue voxels, with the thresholds where the
weighted densities of neighbouring components cross.
"""
import numpy as np

from facepetsc.errors import InputError

NAMES = ["air", "dark_fat", "bright_fat", "muscle", "skin", "bone"]
# the label volume's classes (model.h5 /tissue/labels, /tissue/names): air split into
# the air around the head (connected to the scan's border) and enclosed air
LABEL_NAMES = ["outside_air", "inner_air", "dark_fat", "bright_fat", "muscle", "skin", "bone"]
# seed Table 1 (relative); air: no tissue (left out of the line integral), bone: spring end (rigid)
DEFAULT_STIFFNESS = {"air": 0.0, "dark_fat": 10.0, "bright_fat": 20.0, "muscle": 100.0, "skin": 200.0,
                     "bone": np.inf}
GMM_INIT = np.array([-120.0, -60.0, 30.0, 80.0])


class TissueError(InputError):
    pass


def parse_stiffness(text):
    """'skin=200,muscle=100' -> dict over NAMES (defaults for the rest)."""
    table = dict(DEFAULT_STIFFNESS)
    if not text:
        return table
    for item in text.split(","):
        if "=" not in item:
            raise TissueError(f"--stiffness: expected name=value, got {item!r}")
        name, value = item.split("=", 1)
        name = name.strip()
        if name not in NAMES or name in ("air", "bone"):
            raise TissueError(f"--stiffness: unknown or fixed class {name!r} (settable: {NAMES[1:5]})")
        try:
            v = float(value)
        except ValueError:
            raise TissueError(f"--stiffness: {item!r} is not a number") from None
        if not v > 0:
            raise TissueError(f"--stiffness: {name} must be > 0, got {v}")
        table[name] = v
    return table


def parse_thresholds(text):
    if not text:
        return None
    try:
        t = np.array([float(s) for s in text.split(",")])
    except ValueError:
        raise TissueError(f"--thresholds: not a comma-separated list of numbers: {text!r}") from None
    if t.shape != (len(NAMES) - 1,) or np.any(np.diff(t) <= 0):
        raise TissueError(f"--thresholds: need {len(NAMES) - 1} increasing HU values "
                          f"(upper bounds of {', '.join(NAMES[:-1])}), got {text!r}")
    return t


def gmm_1d(values, means, iters=60, weights=None):
    """EM for a 1-D Gaussian mixture on (binned) values; returns (w, mu, sigma)."""
    x = np.asarray(values, float)
    wts = np.ones_like(x) if weights is None else np.asarray(weights, float)
    k = len(means)
    mu = np.array(means, float)
    sig = np.full(k, max(np.ptp(x) / (4 * k), 1.0))
    pi = np.full(k, 1.0 / k)
    for _ in range(iters):
        like = pi * np.exp(-0.5 * ((x[:, None] - mu) / sig) ** 2) / sig
        resp = like / np.maximum(like.sum(1, keepdims=True), 1e-300)
        resp *= wts[:, None]
        nk = resp.sum(0) + 1e-12
        mu = (resp * x[:, None]).sum(0) / nk
        sig = np.sqrt((resp * (x[:, None] - mu) ** 2).sum(0) / nk)
        sig = np.maximum(sig, 3.0)
        pi = nk / nk.sum()
    order = np.argsort(mu)
    return pi[order], mu[order], sig[order]


def histogram_thresholds(hu, body_mask=None, air_threshold=-400.0, bone_threshold=300.0,
                         soft_range=(-250.0, 250.0)):
    """Thresholds (5,) from the histogram of the volume (inside the body mask)."""
    vals = hu[body_mask] if body_mask is not None else hu.ravel()
    lo, hi = soft_range
    bins = np.arange(lo, hi + 2.0, 2.0)
    hist, edges = np.histogram(vals, bins=bins)
    centres = 0.5 * (edges[1:] + edges[:-1])
    if hist.sum() < 100:
        raise TissueError("tissue: too few soft-tissue voxels for a histogram fit; give --thresholds")
    pi, mu, sig = gmm_1d(centres, GMM_INIT, weights=hist.astype(float))
    cuts = []
    xs = np.linspace(lo, hi, 4001)
    for a in range(3):
        b = a + 1
        fa = pi[a] * np.exp(-0.5 * ((xs - mu[a]) / sig[a]) ** 2) / sig[a]
        fb = pi[b] * np.exp(-0.5 * ((xs - mu[b]) / sig[b]) ** 2) / sig[b]
        between = (xs > mu[a]) & (xs < mu[b])
        if between.any():
            diff = np.where(between, np.abs(np.log(fa + 1e-300) - np.log(fb + 1e-300)), np.inf)
            cuts.append(xs[np.argmin(diff)])
        else:
            cuts.append(0.5 * (mu[a] + mu[b]))
    t = np.array([air_threshold] + sorted(cuts) + [bone_threshold])
    if np.any(np.diff(t) <= 0):
        raise TissueError(f"tissue: histogram thresholds not increasing ({t}); give --thresholds")
    return t, {"gmm_weights": pi, "gmm_means": mu, "gmm_sigmas": sig}


def label_volume(hu, thresholds):
    """Tissue class per voxel (uint8, index into LABEL_NAMES) by the intensity thresholds.

    Air is outside air where it connects to the scan's border (26-connected
    flood through air, as binary_fill_holes does), inner air where enclosed."""
    cls = np.searchsorted(np.asarray(thresholds, float), hu, side="right")   # 0 air .. 5 bone
    air = cls == 0
    labels = (cls + 1).astype(np.uint8)
    labels[air] = LABEL_NAMES.index("outside_air")
    from scipy import ndimage  # here: `facepetsc simulate` imports this module (via the CLI's options) for nothing
    labels[air & ndimage.binary_fill_holes(~air)] = LABEL_NAMES.index("inner_air")
    return labels


def label_stiffness(table):
    """The stiffness table over LABEL_NAMES (both airs: 0)."""
    return np.array([0.0 if name.endswith("air") else table[name] for name in LABEL_NAMES], float)


def inverse_stiffness(table):
    """1/c per class; air is NaN (left out), bone 0 (rigid)."""
    inv = np.empty(len(NAMES))
    for i, name in enumerate(NAMES):
        c = table[name]
        inv[i] = np.nan if name == "air" else (0.0 if not np.isfinite(c) else 1.0 / c)
    return inv
