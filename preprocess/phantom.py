"""A synthetic head CT with known geometry (HU), for tests and benchmarks.

Geometry (mm, CT coordinates x = col*sx, y = row*sy, z = slice*sz; as in the
shipped CT, small y is the face and z grows towards the neck):

- head: ellipsoid, centre at the volume centre, radii (a, b, c) = (0.36 FOVx,
  0.42 FOVy, 0.75 FOVz) so every slice cuts it;
- nose: a smaller ellipsoid on the front (small y) in the middle third of z,
  united with the head; its inside (below the skin layer) is muscle;
- layers inward from the head surface (offset ellipsoids, radii minus depth):
  skin, dark fat, bright fat, muscle, then bone (cranium in the upper part,
  a separate mandible in the front half of the lower part, a soft-tissue gap
  between them, no bone in the back of the lower part: springs there miss),
  brain (soft tissue) inside.

`Phantom(neck=True)` (tests/test_neck.py) is a variant with a chin that turns
under: the head ellipsoid shorter in z (centre at 0.36, radius 0.42 of the
z field of view), its bottom outside the volume's end, and a neck, an
elliptic cylinder behind the chin from the head's centre down to the
volume's end, joined to the head by a smooth minimum (a fillet of
`NECK_FILLET_MM`: the cervical angle). The skin is the zero set of
`d_skin`; without `neck` nothing changes.

Partial volume is modelled: each boundary is a linear ramp `w` mm wide
(first-order signed distance), as a real scanner's blur gives, so thresholds
locate surfaces to a fraction of a voxel. Along a ray through the centre
parallel to x, y the layer boundaries are exactly at radius (a - depth).
"""
import os

import h5py
import numpy as np

from facepetsc.errors import InputError
from facepetsc.schema import atomic_path, write_root_attrs

from .dicom import write_dicom
from .formats import is_itk_volume, write_itk_volume
from .orientation import internal_affine

HU = {"air": -1000.0, "dark_fat": -120.0, "bright_fat": -60.0, "muscle": 40.0,
      "skin": 90.0, "bone": 1200.0}
LAYERS_MM = {"skin": 3.0, "dark_fat": 3.0, "bright_fat": 3.0, "muscle": 4.0, "bone": 5.0}
NECK_FILLET_MM = 8.0


def smooth_min(a, b, k):
    """Polynomial smooth minimum of a and b, blending over |a - b| < k (C1)."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k / 4.0


class Phantom:
    def __init__(self, shape=(48, 96, 96), spacing=(2.0, 1.0, 1.0), layers=None, ramp_mm=None, neck=False):
        self.shape = tuple(int(s) for s in shape)
        self.spacing = np.asarray(spacing, dtype=float)
        if len(self.shape) != 3 or min(self.shape) < 8 or np.any(self.spacing <= 0):
            raise InputError(f"phantom: shape must be 3 sizes >= 8 and spacing positive, got {shape}, {spacing}")
        nz, ny, nx = self.shape
        sz, sy, sx = self.spacing
        self.layers = dict(LAYERS_MM if layers is None else layers)
        self.centre = np.array([(nx - 1) / 2 * sx, (ny - 1) / 2 * sy, (nz - 1) / 2 * sz])  # x, y, z
        self.radii = np.array([0.36 * nx * sx, 0.42 * ny * sy, 0.75 * nz * sz])
        self.neck = bool(neck)
        if self.neck:   # a shorter head and, behind the chin, the neck down to the volume's end
            self.centre[2], self.radii[2] = 0.36 * nz * sz, 0.42 * nz * sz
            self.neck_axis = self.centre[:2] + np.array([0.0, 0.20 * ny * sy])
            self.neck_radii = np.array([0.24 * nx * sx, 0.22 * ny * sy])
        self.ramp = float(ramp_mm) if ramp_mm else 1.5 * float(self.spacing[1:].max())
        fz = nz * sz
        self.nose_centre = self.centre + np.array([0.0, -self.radii[1] + 0.04 * ny * sy, -0.08 * fz])
        self.nose_radii = np.array([0.07 * nx * sx, 0.12 * ny * sy, 0.14 * fz])
        # lower part (large z): jaw below z_jaw + gap, cranium above z_jaw
        self.z_jaw = self.centre[2] + 0.12 * fz
        self.jaw_gap = max(4.0, 2.5 * sz)
        self.depth = {}
        d = 0.0
        for name in ("skin", "dark_fat", "bright_fat", "muscle", "bone"):
            self.depth[name] = (d, d + self.layers[name])
            d += self.layers[name]

    # -- implicit geometry: first-order signed distances (mm, < 0 inside) --
    @staticmethod
    def _ell_dist(p, centre, radii, offset=0.0):
        """Approximate signed distance to the ellipsoid with radii - offset."""
        r = radii - offset
        q = (p - centre) / r
        n = np.sqrt(np.sum(q * q, axis=-1))
        g = np.sqrt(np.sum(((p - centre) / r ** 2) ** 2, axis=-1)) / np.maximum(n, 1e-12)
        return (n - 1.0) / np.maximum(g, 1e-12)

    def d_head(self, p, depth=0.0):
        return self._ell_dist(p, self.centre, self.radii, depth)

    def d_nose(self, p, depth=0.0):
        return self._ell_dist(p, self.nose_centre, self.nose_radii, depth)

    def d_neck(self, p):
        """Approximate signed distance to the neck: the elliptic cylinder below the head's centre."""
        q = (p[..., :2] - self.neck_axis) / self.neck_radii
        n = np.sqrt(np.sum(q * q, axis=-1))
        g = np.sqrt(np.sum(((p[..., :2] - self.neck_axis) / self.neck_radii ** 2) ** 2, axis=-1))
        d = (n - 1.0) / np.maximum(g / np.maximum(n, 1e-12), 1e-12)
        return np.maximum(d, self.centre[2] - p[..., 2])

    def d_skin(self, p):
        d = np.minimum(self.d_head(p), self.d_nose(p))
        return smooth_min(d, self.d_neck(p), NECK_FILLET_MM) if self.neck else d

    def skin_distance(self, p, h=1e-3):
        """Distance (mm, signed, < 0 inside) of points (..., 3) to the skin: d_skin / |grad d_skin|
        (central differences), to second order in the distance."""
        p = np.asarray(p, float)
        g = np.stack([(self.d_skin(p + h * e) - self.d_skin(p - h * e)) / (2 * h) for e in np.eye(3)], axis=-1)
        return self.d_skin(p) / np.maximum(np.linalg.norm(g, axis=-1), 1e-12)

    def bone_present(self, p):
        """Cranium above z_jaw; mandible in the front half below z_jaw + gap."""
        z = p[..., 2]
        front = p[..., 1] < self.centre[1]
        return (z < self.z_jaw) | ((z > self.z_jaw + self.jaw_gap) & front)

    def d_bone_outer(self, p):
        return self.d_head(p, self.depth["bone"][0])

    def _ramp(self, d):
        return np.clip(0.5 - d / self.ramp, 0.0, 1.0)

    def volume(self, noise_hu=0.0, metal=False, seed=0, dtype=np.int16):
        """The CT (z, y, x) in HU; optional Gaussian noise and metal streaks."""
        nz, ny, nx = self.shape
        sz, sy, sx = self.spacing
        out = np.empty(self.shape, dtype=dtype)
        y, x = np.meshgrid(np.arange(ny) * sy, np.arange(nx) * sx, indexing="ij")
        rng = np.random.default_rng(seed)
        for k in range(nz):
            p = np.stack([x, y, np.full_like(x, k * sz)], axis=-1)
            out[k] = np.round(self._slice(p, k, metal, rng, noise_hu)).astype(dtype)
        return out

    def _slice(self, p, k, metal, rng, noise_hu):
        def lerp(img, val, f):
            return img + (val - img) * f

        img = np.full(p.shape[:2], HU["air"])
        img = lerp(img, HU["skin"], self._ramp(self.d_skin(p)))
        img = lerp(img, HU["muscle"], self._ramp(self.d_nose(p, self.layers["skin"])))
        for name in ("dark_fat", "bright_fat", "muscle"):
            img = lerp(img, HU[name], self._ramp(self.d_head(p, self.depth[name][0])))
        bone = self._ramp(self.d_head(p, self.depth["bone"][0]))
        z = p[..., 2]
        # soft edges of the bone cuts too (jaw gap, back of the lower part)
        zf = np.clip(0.5 - (z - self.z_jaw) / self.ramp, 0, 1)
        zj = np.clip(0.5 + (z - self.z_jaw - self.jaw_gap) / self.ramp, 0, 1)
        yf = np.clip(0.5 - (p[..., 1] - self.centre[1]) / self.ramp, 0, 1)
        bone = bone * np.maximum(zf, zj * yf)
        img = lerp(img, HU["bone"], bone)
        img = lerp(img, HU["muscle"], self._ramp(self.d_head(p, self.depth["bone"][1])) * np.maximum(zf, zj * yf))
        if metal and abs(k * self.spacing[0] - (self.z_jaw + self.jaw_gap / 2)) < 3 * self.spacing[0]:
            # streaks radiating from a 'filling' in the front: bright and dark lines
            c = self.centre + np.array([0.0, -self.radii[1] + self.depth["bone"][1] + 2, 0])
            ang = np.arctan2(p[..., 1] - c[1], p[..., 0] - c[0])
            streak = np.cos(ang * 9) ** 40 - np.cos(ang * 9 + 0.7) ** 40
            img = img + 900.0 * streak * (np.hypot(p[..., 0] - c[0], p[..., 1] - c[1]) < 0.4 * self.radii[0] * 2)
        if noise_hu:
            img = img + rng.normal(0.0, noise_hu, img.shape)
        return np.clip(img, -1024, 3071)

    # -- exact surfaces along outside-in rays --
    def true_range(self, axis_xy, theta, z, what="skin", rmax=None, step=None):
        """r(theta, z) where an outside-in ray first meets the skin / outer bone.

        NaN where the ray meets no bone (skull) before the axis.
        """
        theta = np.asarray(theta, float)
        z = np.asarray(z, float)
        rmax = rmax or float(np.hypot(*(self.spacing[1:] * self.shape[1:])))
        step = step or 0.1 * float(self.spacing[1:].min())
        rs = np.arange(rmax, 0.0, -step)
        T, Z = np.meshgrid(theta, z)
        out = np.full(T.shape, np.nan)

        def pts(r):
            return np.stack([axis_xy[0] + r * np.cos(T), axis_xy[1] + r * np.sin(T), Z], axis=-1)

        def inside(r):
            p = pts(r)
            if what == "skin":
                return self.d_skin(p) < 0
            return (self.d_bone_outer(p) < 0) & (self.d_head(p, self.depth["bone"][1]) > 0) & self.bone_present(p)

        found = np.zeros(T.shape, bool)
        lo = np.zeros(T.shape)
        for r in rs:
            hit = inside(np.full(T.shape, r)) & ~found
            lo[hit] = r
            found |= hit
            if found.all():
                break
        hi = lo + step
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            ins = inside(mid)
            lo = np.where(ins, mid, lo)
            hi = np.where(ins, hi, mid)
        out[found] = 0.5 * (lo + hi)[found]
        return out


def write_phantom(out, phantom=None, noise_hu=0.0, metal=False, seed=0):
    """Write the phantom as .npz, .h5/.hdf5 (internal frame, CT-index-mm), NIfTI/NRRD or a DICOM
    series (a directory; both placed in LPS by scanner_affine)."""
    ph = phantom or Phantom()
    vol = ph.volume(noise_hu=noise_hu, metal=metal, seed=seed)
    out = os.fspath(out)
    low = out.lower()
    if low.endswith(".npz"):
        with atomic_path(out) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, volume=vol, spacing_mm=ph.spacing, intensity_offset=np.float64(0.0))
    elif low.endswith((".h5", ".hdf5")):
        with atomic_path(out) as tmp:
            with h5py.File(tmp, "w") as h5:
                write_root_attrs(h5, "facepetsc-volume", {"shape": ph.shape, "spacing_mm": ph.spacing,
                                                          "noise_hu": noise_hu, "metal": metal, "seed": seed},
                                 source="facepetsc phantom", spacing_mm=ph.spacing, intensity_offset=0.0)
                d = h5.create_dataset("volume", data=vol, compression="gzip", compression_opts=1)
                d.attrs["units"] = "HU"
                d.attrs["description"] = "synthetic head CT (z, y, x)"
                d.attrs["spacing_mm"] = ph.spacing
                d.attrs["intensity_offset"] = 0.0
    elif is_itk_volume(out):
        write_itk_volume(out, np.ascontiguousarray(vol[:, :, ::-1]), scanner_affine(vol.shape, ph.spacing))
    else:
        write_dicom_series(out, vol, ph.spacing)
    return vol


def scanner_affine(shape, spacing):
    """Where write_phantom puts the phantom in LPS: the volume's centre at the origin, stored as a
    head-first supine axial series (columns towards the patient's left, rows posterior)."""
    a = internal_affine(spacing)
    a = a @ np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, shape[2] - 1], [0, 0, 0, 1]])  # columns to the left
    a[:3, 3] = -a[:3, :3] @ ((np.asarray(shape, float) - 1) / 2)
    return a


def write_dicom_series(folder, vol, spacing, series_uid=None, positions=None, intercept=-1024.0):
    """Write an internal-frame (z, y, x) HU volume as a head-first supine CT series (one file per
    slice, uint16 with an intercept), its geometry in the tags (scanner_affine); `positions` (mm from
    the first slice towards the neck) replace the regular slice steps."""
    return write_dicom(folder, np.ascontiguousarray(np.asarray(vol)[:, :, ::-1]), scanner_affine(vol.shape, spacing),
                       series_uid=series_uid, positions=positions, intercept=intercept)
