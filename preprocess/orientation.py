"""The pipeline's internal frame, and exact reorientation of a CT array into it.

Every preprocess stage works on an array in one frame (the one the shipped
.npz has): axes (z, y, x), z index growing from the head towards the neck,
y index from the face backwards, x index towards the patient's right;
internal millimetres are index x spacing. In DICOM's LPS patient
coordinates the internal directions (x, y, z) are (-L, +P, -S), so the map
internal mm -> LPS is a rotation (180 degrees about the y axis) plus an
offset, never a mirror: normals made by cross products keep their sense
when positions are mapped back to the patient.

An input with a 4x4 affine (array index (k, j, i) -> LPS mm) is brought into
the internal frame by transposes and flips only (exact, no resampling);
its affine is carried along so that every stored position can be mapped to
the patient frame. Oblique directions are refused: they would need
resampling.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facepetsc.errors import InputError

# internal array axis -> (LPS component, sign of that component along the axis)
INTERNAL_AXES = ((2, -1.0), (1, +1.0), (0, -1.0))
# largest off-axis direction cosine accepted as axis-aligned (0.11 degrees)
OBLIQUE_TOL = 2e-3

# The frames a model's positions can be in (docs/schema.md).
FRAME_LPS = "LPS"
FRAME_INDEX_MM = "CT-index-mm"


class OrientationError(InputError):
    """An orientation the pipeline cannot use without resampling."""


@dataclass(frozen=True)
class Reorientation:
    """Which source axis becomes each internal axis, and which internal axes are flipped."""

    order: tuple[int, int, int]
    flip: tuple[bool, bool, bool]

    def apply(self, array: np.ndarray) -> np.ndarray:
        """The array in the internal frame (a contiguous copy unless nothing moves)."""
        if self.is_identity:
            return array
        out = np.transpose(array, self.order)
        flips = tuple(a for a in range(3) if self.flip[a])
        if flips:
            out = np.flip(out, flips)
        return np.ascontiguousarray(out)

    @property
    def is_identity(self) -> bool:
        return self.order == (0, 1, 2) and not any(self.flip)

    def index_map(self, source_shape) -> np.ndarray:
        """4x4 from internal index (k, j, i, 1) to source index."""
        m = np.zeros((4, 4))
        m[3, 3] = 1.0
        for t, a in enumerate(self.order):
            if self.flip[t]:
                m[a, t] = -1.0
                m[a, 3] = source_shape[a] - 1
            else:
                m[a, t] = 1.0
        return m


def axis_directions(affine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit direction (3, 3: one column per array axis) and spacing of an index->LPS affine."""
    lin = np.asarray(affine, float)[:3, :3]
    spacing = np.linalg.norm(lin, axis=0)
    if not np.all(np.isfinite(lin)) or np.any(spacing <= 0):
        raise OrientationError(f"degenerate geometry: voxel axes {lin.T.tolist()}")
    return lin / spacing, spacing


def reorientation(affine: np.ndarray, what: str = "volume", tol: float = OBLIQUE_TOL) -> Reorientation:
    """The transposes and flips that bring an array with `affine` into the internal frame."""
    dirs, _ = axis_directions(affine)
    dominant = np.argmax(np.abs(dirs), axis=0)
    off = np.abs(dirs).copy()
    off[dominant, np.arange(3)] = 0.0
    worst = float(off.max())
    if worst > tol or len(set(dominant.tolist())) != 3:
        angle = np.degrees(np.arcsin(min(1.0, worst)))
        raise OrientationError(
            f"{what}: oblique orientation (voxel axes {np.round(dirs.T, 4).tolist()} in LPS, {angle:.2f} deg off "
            f"the patient axes); resample it to an axis-aligned grid first")
    order, flip = [], []
    for comp, sign in INTERNAL_AXES:
        a = int(np.flatnonzero(dominant == comp)[0])
        order.append(a)
        flip.append(bool(np.sign(dirs[comp, a]) != sign))
    return Reorientation(tuple(order), tuple(flip))


@dataclass
class InternalGeometry:
    """Where the internal array sits in the file's frame."""

    spacing: np.ndarray       # (z, y, x) mm of the internal array
    ct_affine: np.ndarray     # 4x4: internal index (k, j, i, 1) -> frame mm
    mm_to_frame: np.ndarray   # 4x4: internal mm (x, y, z, 1) -> frame mm
    frame: str

    @property
    def anterior(self) -> np.ndarray:
        """Unit vector in the frame: the way the face looks (internal -y)."""
        return _unit(self.mm_to_frame[:3, :3] @ np.array([0.0, -1.0, 0.0]))

    @property
    def superior(self) -> np.ndarray:
        """Unit vector in the frame: towards the top of the head (internal -z)."""
        return _unit(self.mm_to_frame[:3, :3] @ np.array([0.0, 0.0, -1.0]))

    def to_frame(self, points: np.ndarray) -> np.ndarray:
        """Internal mm points (..., 3) -> frame mm."""
        p = np.asarray(points, float)
        return p @ self.mm_to_frame[:3, :3].T + self.mm_to_frame[:3, 3]

    def vectors_to_frame(self, vectors: np.ndarray) -> np.ndarray:
        return np.asarray(vectors, float) @ self.mm_to_frame[:3, :3].T


def _unit(v):
    return v / np.linalg.norm(v)


def mm_from_index(spacing) -> np.ndarray:
    """4x4: internal index (k, j, i, 1) -> internal mm (x, y, z, 1)."""
    sz, sy, sx = (float(s) for s in spacing)
    return np.array([[0, 0, sx, 0], [0, sy, 0, 0], [sz, 0, 0, 0], [0, 0, 0, 1.0]])


def internal_affine(spacing, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    """4x4 index (k, j, i, 1) -> LPS mm of an array in the internal frame whose voxel (0, 0, 0) is at `origin`."""
    sz, sy, sx = (float(s) for s in spacing)
    a = np.array([[0.0, 0.0, -sx, 0.0], [0.0, sy, 0.0, 0.0], [-sz, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    a[:3, 3] = origin
    return a


def index_mm_geometry(spacing, origin_zyx=(0.0, 0.0, 0.0)) -> InternalGeometry:
    """The .npz/.h5 convention: positions are index x spacing (+ origin), nothing moves."""
    spacing = np.asarray(spacing, float)
    aff = mm_from_index(spacing)
    aff[:3, 3] = np.asarray(origin_zyx, float)[::-1]
    shift = np.eye(4)
    shift[:3, 3] = aff[:3, 3]
    return InternalGeometry(spacing, aff, shift, FRAME_INDEX_MM)


def to_internal(array: np.ndarray, affine: np.ndarray, what: str = "volume"
                ) -> tuple[np.ndarray, InternalGeometry, Reorientation]:
    """Reorient `array` (index -> LPS `affine`) into the internal frame, exactly."""
    affine = np.asarray(affine, float)
    reo = reorientation(affine, what)
    data = reo.apply(array)
    ct_affine = affine @ reo.index_map(array.shape)
    _, spacing = axis_directions(ct_affine)
    mm_to_frame = ct_affine @ np.linalg.inv(mm_from_index(spacing))
    return data, InternalGeometry(spacing, ct_affine, mm_to_frame, FRAME_LPS), reo


def describe(affine: np.ndarray) -> str:
    """Which patient direction each array axis points to, e.g. 'k->I j->P i->L'."""
    dirs, _ = axis_directions(affine)
    names = (("R", "L"), ("A", "P"), ("I", "S"))
    parts = []
    for a, label in enumerate("kji"):
        comp = int(np.argmax(np.abs(dirs[:, a])))
        parts.append(f"{label}->{names[comp][int(dirs[comp, a] > 0)]}")
    return " ".join(parts)
