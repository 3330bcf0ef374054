"""A phantom head CT with the bone landmarks it has placed where the test knows them.

Built from preprocess/phantom.py's own parameters (its ellipsoid cranium and mandible shell,
z_jaw and jaw_gap), on a larger grid so the shell reaches the orbits' and ears' distances
from the midline, with three features added here: two orbits (spheres cut out of the
cranium's front), two ear canals (air cylinders along x through the skin and the bone) and a
chin underside (the mandible ends at z_menton). Landmarks it has, with their exact
positions (internal mm, x y z): the upper and lower incisal tips (the cranium's and the
mandible's front edges), menton, both orbitales and both porions; it has no nasion (its
forehead is convex), no rami (no gonion, no condylion), and its ellipsoid front has no
spine, palate or chin prominence (ANS, PNS, A and B point, pogonion: not known).
"""
import numpy as np
from scipy import ndimage as ndi

from facepetsc.preprocess.phantom import HU, Phantom

SHAPE = (64, 176, 176)
ORBIT_LATERAL_MM = 30.0
ORBIT_RADIUS_MM = 15.0
CANAL_RADIUS_MM = 4.0
CHIN_BELOW_JAW_MM = 24.0


class SkullPhantom:
    def __init__(self, shape=SHAPE):
        ph = Phantom(shape=shape)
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
        self.canal_y = np.round(c[1] + 15.0)           # on a voxel column: the roof is one row of voxels
        self.canal_z = self.canal_top_z + CANAL_RADIUS_MM
        self.z_menton = sz * np.round((ph.z_jaw + ph.jaw_gap + CHIN_BELOW_JAW_MM) / sz)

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
        return {k: np.array(v, float) for k, v in out.items()}
