"""CT volume readers: DICOM series (pydicom), .npz and HDF5 volumes.

Every reader returns a :class:`Volume` whose ``data`` is float32 in Hounsfield
units (raw values + intensity offset), axis order (z, y, x), spacing in mm.
Bad input raises :class:`VolumeError` (an InputError: one clear CLI line).
"""
import hashlib
import os
from dataclasses import dataclass, field

import h5py
import numpy as np
import pydicom
from pydicom.errors import InvalidDicomError

from facepetsc.errors import InputError
from facepetsc.schema import sha256_file


class VolumeError(InputError):
    """A CT input that cannot be used."""


# Files whose intensity offset is known and documented (docs/preprocess.md).
# cthead.npz: Stanford CThead set, courtesy of North Carolina Memorial Hospital,
# University of North Carolina; raw values behave like HU + 1024 (uncalibrated).
KNOWN_OFFSETS = {
    "90b47d0d46774415cd2d060b462a232e95a8ad6e568a1b2e8f01f23bfe814c7d":
        (-1024.0, "shipped cthead.npz (University of North Carolina), raw = HU + 1024 roughly"),
}


@dataclass
class Volume:
    data: np.ndarray            # (z, y, x) float32, HU
    spacing: np.ndarray         # (z, y, x) mm
    source: str
    sha256: str
    intensity_offset: float
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (z, y, x) mm
    note: str = ""

    @property
    def shape(self):
        return self.data.shape


def read_volume(path, intensity_offset=None, slice_tol=0.01):
    """Read a DICOM directory, a .npz or an HDF5 volume (see module doc)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise VolumeError(f"{path}: no such file or directory")
    if os.path.isdir(path):
        return read_dicom_series(path, intensity_offset=intensity_offset, slice_tol=slice_tol)
    low = path.lower()
    if low.endswith(".npz"):
        return read_npz(path, intensity_offset)
    if low.endswith((".h5", ".hdf5")):
        return read_h5(path, intensity_offset)
    raise VolumeError(f"{path}: unknown input type (expected a DICOM directory, .npz, .h5 or .hdf5)")


def _resolve_offset(given, stored, sha, path):
    if given is not None:
        return float(given), "given"
    if stored is not None:
        return float(stored), "stored in the file"
    if sha in KNOWN_OFFSETS:
        value, what = KNOWN_OFFSETS[sha]
        return value, f"default for the {what}"
    raise VolumeError(f"{path}: intensities are not known to be HU; give --intensity-offset "
                      f"(value added to the raw data to get HU, e.g. -1024 for data stored as HU+1024)")


def _check_array(vol, spacing, path):
    vol = np.asarray(vol)
    spacing = np.asarray(spacing, dtype=float).ravel()
    if vol.ndim != 3 or min(vol.shape) < 2:
        raise VolumeError(f"{path}: volume must be 3-D (z, y, x) with at least 2 voxels per axis, "
                          f"got shape {vol.shape}")
    if vol.dtype.kind not in "iuf":
        raise VolumeError(f"{path}: volume has non-numeric dtype {vol.dtype}")
    if spacing.shape != (3,) or not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
        raise VolumeError(f"{path}: spacing_mm must be 3 positive numbers (z, y, x), got {spacing}")
    return vol, spacing


def read_npz(path, intensity_offset=None):
    try:
        npz = np.load(path)
    except Exception as exc:
        raise VolumeError(f"{path}: cannot read as .npz ({exc})") from None
    with npz:
        for key in ("volume", "spacing_mm"):
            if key not in npz.files:
                raise VolumeError(f"{path}: .npz lacks array {key!r} (has {sorted(npz.files)})")
        vol, spacing = _check_array(npz["volume"], npz["spacing_mm"], path)
        stored = float(npz["intensity_offset"]) if "intensity_offset" in npz.files else None
    sha = sha256_file(path)
    offset, how = _resolve_offset(intensity_offset, stored, sha, path)
    data = vol.astype(np.float32) + np.float32(offset)
    return Volume(data, spacing, path, sha, offset, note=f"intensity offset {offset:g} ({how})")


def read_h5(path, intensity_offset=None):
    try:
        h5 = h5py.File(path, "r")
    except Exception as exc:
        raise VolumeError(f"{path}: cannot open as HDF5 ({exc})") from None
    with h5:
        if "volume" not in h5:
            raise VolumeError(f"{path}: HDF5 file has no 'volume' dataset")
        dset = h5["volume"]
        spacing = dset.attrs.get("spacing_mm", h5.attrs.get("spacing_mm"))
        if spacing is None and "spacing_mm" in h5:
            spacing = h5["spacing_mm"][()]
        if spacing is None:
            raise VolumeError(f"{path}: no spacing_mm (attribute of /volume or root, or dataset)")
        vol, spacing = _check_array(dset[()], spacing, path)
        stored = dset.attrs.get("intensity_offset", h5.attrs.get("intensity_offset"))
    sha = sha256_file(path)
    offset, how = _resolve_offset(intensity_offset, stored, sha, path)
    data = vol.astype(np.float32) + np.float32(offset)
    return Volume(data, spacing, path, sha, offset, note=f"intensity offset {offset:g} ({how})")


def read_dicom_series(folder, intensity_offset=None, slice_tol=0.01):
    """Read one DICOM series from `folder`; refuse mixed, gapped or irregular series.

    `slice_tol` is the tolerated relative deviation of a slice step from the
    median step. HU = slope * stored + intercept (+ intensity_offset if given).
    """
    names = sorted(os.listdir(folder))
    slices = []
    for name in names:
        full = os.path.join(folder, name)
        if not os.path.isfile(full):
            continue
        try:
            ds = pydicom.dcmread(full)
        except (InvalidDicomError, EOFError, OSError):
            continue
        if "PixelData" not in ds:
            continue
        slices.append((full, ds))
    if not slices:
        raise VolumeError(f"{folder}: no DICOM image files found")
    series = {str(getattr(ds, "SeriesInstanceUID", "")) for _, ds in slices}
    if len(series) > 1:
        raise VolumeError(f"{folder}: several DICOM series mixed in one folder ({len(series)} SeriesInstanceUIDs); "
                          f"put each series in its own folder")
    if len(slices) < 2:
        raise VolumeError(f"{folder}: a DICOM series needs at least 2 slices, found {len(slices)}")
    shapes = {(int(ds.Rows), int(ds.Columns)) for _, ds in slices}
    if len(shapes) > 1:
        raise VolumeError(f"{folder}: slices differ in shape {sorted(shapes)}")
    spacings = {tuple(round(float(s), 6) for s in ds.PixelSpacing) for _, ds in slices}
    if len(spacings) > 1:
        raise VolumeError(f"{folder}: slices differ in PixelSpacing {sorted(spacings)}")
    orient = np.array([float(v) for v in slices[0][1].ImageOrientationPatient])
    normal = np.cross(orient[:3], orient[3:])
    pos = np.array([np.dot(normal, [float(v) for v in ds.ImagePositionPatient]) for _, ds in slices])
    order = np.argsort(pos)
    pos = pos[order]
    slices = [slices[i] for i in order]
    steps = np.diff(pos)
    if np.any(steps <= 1e-6 * max(1.0, abs(pos).max())):
        k = int(np.argmin(steps))
        raise VolumeError(f"{folder}: two slices at the same position {pos[k]:.3f} mm "
                          f"({os.path.basename(slices[k][0])}, {os.path.basename(slices[k + 1][0])})")
    step = float(np.median(steps))
    rel = np.abs(steps - step) / step
    if np.any(rel > slice_tol):
        k = int(np.argmax(rel))
        ratio = steps[k] / step
        if abs(ratio - round(ratio)) < slice_tol and round(ratio) >= 2:
            raise VolumeError(f"{folder}: missing slice(s): gap of {steps[k]:.3f} mm between positions "
                              f"{pos[k]:.3f} and {pos[k + 1]:.3f} mm (slice step {step:.3f} mm)")
        raise VolumeError(f"{folder}: non-uniform slice spacing: step {steps[k]:.3f} mm between positions "
                          f"{pos[k]:.3f} and {pos[k + 1]:.3f} mm differs from the median {step:.3f} mm "
                          f"by more than {100 * slice_tol:g} %")
    data = np.empty((len(slices),) + shapes.pop(), dtype=np.float32)
    h = hashlib.sha256()
    for k, (full, ds) in enumerate(slices):
        slope = float(getattr(ds, "RescaleSlope", 1.0))
        intercept = float(getattr(ds, "RescaleIntercept", 0.0))
        data[k] = ds.pixel_array.astype(np.float32) * slope + intercept
        with open(full, "rb") as f:
            h.update(f.read())
    offset = 0.0 if intensity_offset is None else float(intensity_offset)
    if offset:
        data += np.float32(offset)
    row, col = (float(s) for s in slices[0][1].PixelSpacing)
    first = np.array([float(v) for v in slices[0][1].ImagePositionPatient])
    return Volume(data, np.array([step, row, col]), folder, h.hexdigest(), offset,
                  origin=np.array([pos[0], first[1], first[0]]),
                  note=f"DICOM series of {len(slices)} slices, rescale applied (HU), offset {offset:g}")
