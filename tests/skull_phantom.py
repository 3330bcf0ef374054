"""A phantom head CT with the bone landmarks it has placed where the test knows them.

Built from preprocess/phantom.py's own parameters (its ellipsoid cranium and mandible shell,
z_jaw and jaw_gap), on a larger grid so the shell reaches the orbits' and ears' distances
from the midline (adult sizes: the bone's outer radii about 50 x 61 x 83 mm), with features
added here from analytic primitives, unioned into (or cut out of) the voxel volume:

- two orbits (spheres cut out of the cranium's front), two ear canals (air cylinders along x
  through the skin and the bone), a chin underside (the mandible ends at z_menton);
- `features=True` (the default) adds, in the midline band |x - centre| <= BAND_MM, an offset
  of the bone's front surface along y as a function of z (`offset`): an anterior nasal spine
  (a 5 mm triangle ANS_ABOVE_UIT_MM above the upper incisal tip), the A point's recess (a
  sine arch between the spine and the tip), on the mandible (12 mm thick there: the
  symphysis) the B point's recess below the lower tip, the chin's prominence (a triangle)
  and a 2 mm bevel at its lower border; and on each side a ramus: a tube continuing the
  body's back to the gonial corner and a tube from there up and back to a condyle (a ball),
  in front of the ear canal and clear of the cranium (the mandible stays its own part).

Landmarks it has (internal mm, x y z): the incisal tips, menton, orbitales, porions and, with
`features`, ANS, A and B point, pogonion, gnathion, gonia and condylia — `expected()` computes
them from the construction (the midline ones by their definitions, docs/landmarks.md, applied
to the analytic profile in the phantom's Frankfort frame). It has no nasion (its forehead is
convex) and no palate (no PNS). Without `features` its front is the plain ellipsoid: no spine,
no concavity, no ramus.
"""
import numpy as np
from scipy import ndimage as ndi

from facepetsc.preprocess.phantom import HU, Phantom

SHAPE = (64, 176, 176)
ORBIT_LATERAL_MM = 30.0
ORBIT_RADIUS_MM = 15.0
CANAL_RADIUS_MM = 4.0
CHIN_BELOW_JAW_MM = 24.0
BAND_MM = 6.0                # half width (x) of the midline features
# the midline features: anterior offset (mm, + in front of the bone's ellipsoid, - behind) as a function of
# z relative to the upper incisal tip (z_jaw; the cranium) or the lower one (z_jaw + jaw_gap; the mandible)
ANS_ABOVE_UIT_MM, ANS_MM, ANS_HALF_MM = 18.0, 5.0, 3.0           # the spine: a 5 mm triangle, 6 mm high
A_ABOVE_UIT_MM, A_DEPTH_MM, A_HALF_MM = 8.0, 2.5, 6.0            # the recesses: a sine arch, 12 mm high
B_BELOW_LIT_MM, B_DEPTH_MM, B_HALF_MM = 8.0, 2.0, 5.0
CHIN_BELOW_LIT_MM, CHIN_MM, CHIN_HALF_MM = 14.0, 4.0, 5.0        # the chin: a triangle
SYMPHYSIS_MM = 12.0          # the symphysis' bone behind the mandible's front surface (the shell: 5 mm)
CHIN_BEVEL_MM, CHIN_BEVEL_SLOPE = 2.0, 2.0    # the chin's front-inferior corner: a bevel over the last 2 mm
# each side's ramus (mm from the centre: lateral, posterior, inferior): the body's back continued by a tube to the
# gonion's corner, the ramus a tube from there up and back to the condyle, a ball; the canal behind the condyle
BODY_BACK = (41.0, -17.5, 41.0)
GONIAL = (40.0, 9.5, 37.0)
CONDYLE = (34.0, 17.5, 5.0)
TUBE_MM, CONDYLE_MM = 3.0, 4.0
CANAL_BEHIND_MM = 30.0       # the ear canals' axis behind the centre


def _segment_distance(p, a, b):
    """Distance of points p (..., 3) from the segment a-b."""
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - a - t[..., None] * ab, axis=-1)


class SkullPhantom:
    def __init__(self, shape=SHAPE, features=True):
        ph = Phantom(shape=shape)
        self.features = features
        self.ph = ph
        c, r = ph.centre, ph.radii
        d_out = ph.depth["bone"][0]
        self.outer = r - d_out                              # the bone's outer ellipsoid radii
        # orbits: centred on the bone's outer surface, 20 mm above the centre, ORBIT_LATERAL_MM to each side
        self.orbit_z = c[2] - 20.0
        self.orbits = [c + np.array([s * ORBIT_LATERAL_MM, 0.0, -20.0]) for s in (1.0, -1.0)]
        for o in self.orbits:
            o[1] = self._surface_y(o[0], o[2])
        # ear canals along x, 15 mm behind the centre; their roof on a slice centre (z = 2k mm)
        sz = ph.spacing[0]
        self.canal_top_z = sz * np.round((c[2] - 8.0) / sz)
        self.canal_y = np.round(c[1] + CANAL_BEHIND_MM)           # on a voxel column: the roof is one row of voxels
        self.canal_z = self.canal_top_z + CANAL_RADIUS_MM
        self.z_menton = sz * np.round((ph.z_jaw + ph.jaw_gap + CHIN_BELOW_JAW_MM) / sz)
        self.z_ans = sz * np.round((ph.z_jaw - ANS_ABOVE_UIT_MM) / sz)      # on a slice
        self.z_chin = sz * np.round((ph.z_jaw + ph.jaw_gap + CHIN_BELOW_LIT_MM) / sz)
        self.z_a = ph.z_jaw - A_ABOVE_UIT_MM
        self.z_b = ph.z_jaw + ph.jaw_gap + B_BELOW_LIT_MM
        self.rami = {}           # side -> (body's back, gonial corner, condyle's centre), internal mm
        for side, sgn in (("left", -1.0), ("right", 1.0)):          # internal x points to the patient's right
            self.rami[side] = [c + np.array([sgn * p[0], p[1], p[2]]) for p in (BODY_BACK, GONIAL, CONDYLE)]

    def offset(self, z):
        """The midline features' anterior offset (mm) at heights z (the module's docstring)."""
        z = np.asarray(z, float)
        off = ANS_MM * np.clip(1.0 - np.abs(z - self.z_ans) / ANS_HALF_MM, 0.0, None)
        for at, depth, half in ((self.z_a, A_DEPTH_MM, A_HALF_MM), (self.z_b, B_DEPTH_MM, B_HALF_MM)):
            off = off - depth * np.cos(0.5 * np.pi * np.clip((z - at) / half, -1.0, 1.0))
        off = off + CHIN_MM * np.clip(1.0 - np.abs(z - self.z_chin) / CHIN_HALF_MM, 0.0, None)
        return off - CHIN_BEVEL_SLOPE * np.clip(z - self.z_menton + CHIN_BEVEL_MM, 0.0, None)

    def profile(self, z):
        """y of the midline's anterior bone profile at heights z (internal mm)."""
        return self._surface_y(self.ph.centre[0], z) - self.offset(z)

    def _surface_y(self, x, z):
        """y of the bone's outer surface in front (small y) at (x, z)."""
        c, o = self.ph.centre, self.outer
        return c[1] - o[1] * np.sqrt(1.0 - ((x - c[0]) / o[0]) ** 2 - ((z - c[2]) / o[2]) ** 2)

    def _surface_x(self, y, z, sign):
        c, o = self.ph.centre, self.outer
        return c[0] + sign * o[0] * np.sqrt(1.0 - ((y - c[1]) / o[1]) ** 2 - ((z - c[2]) / o[2]) ** 2)

    def volume(self):
        ph = self.ph
        hu = ph.volume().astype(np.float32)
        nz, ny, nx = ph.shape
        sz, sy, sx = ph.spacing
        z, y, x = np.meshgrid(np.arange(nz) * sz, np.arange(ny) * sy, np.arange(nx) * sx, indexing="ij")
        bone = hu > 600
        for o in self.orbits:
            hole = (x - o[0]) ** 2 + (y - o[1]) ** 2 + (z - o[2]) ** 2 <= ORBIT_RADIUS_MM ** 2
            hu[hole & bone] = HU["muscle"]
        canal = ((y - self.canal_y) ** 2 + (z - self.canal_z) ** 2 <= CANAL_RADIUS_MM ** 2 + 1e-9) & \
            (np.abs(x - ph.centre[0]) >= self.outer[0] - 25.0)
        hu[canal] = HU["air"]
        if self.features:   # the midline's spine, recesses and chin, on the bone's own front surface
            band = np.abs(x - ph.centre[0]) <= BAND_MM
            with np.errstate(invalid="ignore"):
                ys = self._surface_y(x, z)
            off = self.offset(z)
            symphysis = band & (z > ph.z_jaw + ph.jaw_gap) & (z <= self.z_menton)
            add = band & (((z < ph.z_jaw) & (off > 0) & (y < ys + 1.0)) | (symphysis & (y < ys + SYMPHYSIS_MM)))
            hu[add & (y >= ys - off)] = HU["bone"]
            hu[band & (off < 0) & (y >= ys - 1.0) & (y < ys - off)] = HU["muscle"]
            p = np.stack([x, y, z], axis=-1)
            for back, corner, condyle in self.rami.values():
                ramus = (_segment_distance(p, back, corner) <= TUBE_MM) | \
                    (_segment_distance(p, corner, condyle) <= TUBE_MM) | \
                    (np.linalg.norm(p - condyle, axis=-1) <= CONDYLE_MM)
                hu[ramus] = HU["bone"]
        chin = (z > self.z_menton) & (y < ph.centre[1])
        hu[chin & (hu > HU["muscle"])] = HU["muscle"]
        return ndi.gaussian_filter(hu, 0.3)

    def expected(self):
        """{name: (x, y, z)} of the landmarks the phantom has (the module's docstring)."""
        ph, c = self.ph, self.ph.centre
        out = {"upper_incisal_tip": (c[0], self._surface_y(c[0], ph.z_jaw), ph.z_jaw),
               "lower_incisal_tip": (c[0], self._surface_y(c[0], ph.z_jaw + ph.jaw_gap), ph.z_jaw + ph.jaw_gap),
               "menton": (c[0], self._surface_y(c[0], self.z_menton), self.z_menton)}
        for side, s in (("left", -1.0), ("right", 1.0)):   # internal x points to the patient's right
            o = self.orbits[0] if s > 0 else self.orbits[1]
            # the orbit's lowest rim point as seen from the front: below the lowest point (x, z) where a ray
            # along y passes the bone shell inside the sphere, the shell's outer surface
            xs, zs = np.meshgrid(np.linspace(o[0] - ORBIT_RADIUS_MM, o[0] + ORBIT_RADIUS_MM, 301),
                                 np.linspace(o[2], o[2] + ORBIT_RADIUS_MM, 301))
            passes = np.ones(xs.shape, bool)
            for t in np.linspace(0.0, 1.0, 11):                  # through the shell's thickness
                radii = self.outer - t * self.ph.layers["bone"]
                arg = 1.0 - ((xs - c[0]) / radii[0]) ** 2 - ((zs - c[2]) / radii[2]) ** 2
                ys = c[1] - radii[1] * np.sqrt(np.clip(arg, 0, None))
                passes &= (arg > 0) & ((xs - o[0]) ** 2 + (ys - o[1]) ** 2 + (zs - o[2]) ** 2 <= ORBIT_RADIUS_MM ** 2)
            k = np.argmax(np.where(passes, zs, -np.inf))
            x0, z0 = xs.flat[k], zs.flat[k]
            out[f"orbitale_{side}"] = (x0, self._surface_y(x0, z0), z0)
            out[f"porion_{side}"] = (self._surface_x(self.canal_y, self.canal_top_z, s), self.canal_y,
                                     self.canal_top_z)
        if self.features:
            out.update(self._midline_expected([out["orbitale_left"], out["orbitale_right"]],
                                              [out["porion_left"], out["porion_right"]]))
            for side, (_, corner, condyle) in self.rami.items():
                # gonion: the tubes' point furthest posterior-inferior (+y +z), the gonial corner's ball;
                # condylion: the condyle's top (-z)
                out[f"gonion_{side}"] = corner + TUBE_MM * np.array([0.0, 1.0, 1.0]) / np.sqrt(2.0)
                out[f"condylion_{side}"] = condyle - [0.0, 0.0, CONDYLE_MM]
        return {k: np.array(v, float) for k, v in out.items()}

    def _midline_expected(self, orbitales, porions):
        """The midline landmarks of the features, by their definitions (docs/landmarks.md) applied to the
        analytic profile in the Frankfort frame of the phantom's own orbitales and porions."""
        ph, x0 = self.ph, self.ph.centre[0]
        z_lit = ph.z_jaw + ph.jaw_gap
        d = (np.mean(orbitales, axis=0) - np.mean(porions, axis=0))[1:]
        ant = d / np.linalg.norm(d)                               # (y, z) of the anterior
        sup = np.array([-ant[1], ant[0]])                         # (y, z) of the superior: -z when level

        def curve(z_top, z_bottom):                               # (z, y, a, h) along the profile
            z = np.linspace(z_top, z_bottom, 4001)
            y = self.profile(z)
            return z, y, np.column_stack([y, z]) @ ant, np.column_stack([y, z]) @ sup

        def deepest(z_top, z_bottom):                             # the point furthest behind the chord
            z, y, a, h = curve(z_top, z_bottom)
            chord = a[0] + (a[-1] - a[0]) * (h - h[0]) / (h[-1] - h[0])
            k = int(np.argmax(chord - a))
            return x0, y[k], z[k]

        out = {"ans": (x0, self.profile(self.z_ans), self.z_ans),
               "menton": (x0, self.profile(self.z_menton), self.z_menton),
               "a_point": deepest(self.z_ans, ph.z_jaw)}
        z, y, a, h = curve(z_lit + (self.z_menton - z_lit) / 3.0, self.z_menton)
        k = int(np.argmax(a))
        out["pogonion"] = (x0, y[k], z[k])
        out["b_point"] = deepest(z_lit, z[k])
        z, y, a, h = curve(z[k], self.z_menton)
        k = int(np.argmax(a - h))
        out["gnathion"] = (x0, y[k], z[k])
        return out
