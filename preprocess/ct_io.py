"""CT volume readers: DICOM (series or multi-frame), NIfTI/NRRD, .npz and HDF5 volumes.

Every reader returns a :class:`Volume` whose ``data`` is float32 in Hounsfield
units (raw values + intensity offset), in the pipeline's internal frame
(preprocess/orientation.py: axes (z, y, x), z from the head towards the neck,
small y the face), spacing in mm, and its ``geometry``: where that array sits
in the frame the model's positions are written in. DICOM, NIfTI and NRRD are
placed from their own geometry (LPS patient coordinates; reoriented by flips
and transposes only); .npz and .h5 volumes keep their documented convention
(already the internal frame; positions are index x spacing, "CT-index-mm").
Bad input raises an InputError (one clear CLI line).
"""
import os
from dataclasses import dataclass, field

import h5py
import numpy as np

from facepetsc.errors import InputError
from facepetsc.schema import sha256_file

from .formats import EXTENSIONS as ITK_EXTENSIONS
from .formats import is_itk_volume, read_itk_volume
from .labels import check_labels, place_on_grid
from .orientation import InternalGeometry, describe, index_mm_geometry, to_internal


class VolumeError(InputError):
    """A CT input that cannot be used."""


# Files whose intensity offset is known and documented (docs/preprocess.md).
# cthead.npz: Stanford CThead set, courtesy of North Carolina Memorial Hospital,
# University of North Carolina; raw values behave like HU + 1024 (uncalibrated).
KNOWN_OFFSETS = {
    "90b47d0d46774415cd2d060b462a232e95a8ad6e568a1b2e8f01f23bfe814c7d":
        (-1024.0, "shipped cthead.npz (University of North Carolina), raw = HU + 1024 roughly"),
}
# a CT's voxel spacing, mm: cone-beam CTs reach 0.075 mm, thick-slice CTs 10 mm; outside this range the
# numbers are in another unit (m, um) or broken, and every length of the pipeline would be wrong
SPACING_RANGE_MM = (0.01, 20.0)
# NIfTI/NRRD carry no modality: data whose darkest percent is above this is not HU (no air around the head)
NOT_HU_BELOW = -500.0


@dataclass
class Volume:
    data: np.ndarray            # (z, y, x) float32, HU, internal frame
    spacing: np.ndarray         # (z, y, x) mm
    source: str
    sha256: str
    intensity_offset: float
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (z, y, x) mm, npz/h5 only
    note: str = ""
    geometry: InternalGeometry = None       # default: CT-index-mm from spacing and origin
    source_affine: np.ndarray = None        # index -> LPS of the array as stored in the file (LPS inputs)

    def __post_init__(self):
        lo, hi = SPACING_RANGE_MM
        sp = np.asarray(self.spacing, dtype=float)
        if np.any(sp < lo) or np.any(sp > hi):
            raise VolumeError(f"{self.source}: voxel spacing {np.round(sp, 6).tolist()} mm (z, y, x) is outside "
                              f"the plausible range {lo:g}-{hi:g} mm of a CT; is it in mm?")
        if self.geometry is None:
            self.geometry = index_mm_geometry(self.spacing, self.origin)

    @property
    def shape(self):
        return self.data.shape


def read_volume(path, intensity_offset=None, slice_tol=0.01, series=None, modalities=("CT",)):
    """Read a DICOM directory, a NIfTI/NRRD file, a .npz or an HDF5 volume (see module doc)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise VolumeError(f"{path}: no such file or directory")
    if os.path.isdir(path):
        return read_dicom_series(path, intensity_offset, slice_tol, series, modalities)
    low = path.lower()
    if is_itk_volume(path):
        return read_itk(path, intensity_offset)
    if low.endswith(".npz"):
        return read_npz(path, intensity_offset)
    if low.endswith((".h5", ".hdf5")):
        return read_h5(path, intensity_offset)
    raise VolumeError(f"{path}: unknown input type (expected a DICOM directory, "
                      f"{', '.join(ITK_EXTENSIONS)}, .npz, .h5 or .hdf5)")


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
    try:
        spacing = np.asarray(spacing, dtype=float).ravel()
    except (TypeError, ValueError):
        raise VolumeError(f"{path}: spacing_mm must be 3 positive numbers (z, y, x), got {spacing!r}") from None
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


def read_dicom_series(folder, intensity_offset=None, slice_tol=0.01, series=None, modalities=("CT",)):
    """One DICOM series (slices or multi-frame files) placed from its tags (preprocess/dicom.py).

    `slice_tol` is the tolerated relative deviation of a slice step from the
    median step. HU = slope * stored + intercept (+ intensity_offset if given).
    """
    from .dicom import read_dicom  # late: pydicom and its codecs take a while to import, and only DICOM needs them
    dv = read_dicom(folder, slice_tol=slice_tol, series=series, modalities=modalities)
    data, geo, _ = to_internal(dv.data, dv.affine, str(folder))
    offset = 0.0 if intensity_offset is None else float(intensity_offset)
    if offset:
        data += np.float32(offset)
    return Volume(data, geo.spacing, str(folder), dv.sha256, offset, note=f"{dv.note}, offset {offset:g}, stored "
                  f"as {describe(dv.affine)}", geometry=geo, source_affine=dv.affine)


def read_itk(path, intensity_offset=None):
    """A NIfTI or NRRD volume, placed from its header's geometry (LPS through SimpleITK)."""
    raw, affine = read_itk_volume(path)
    _check_array(raw, np.linalg.norm(affine[:3, :3], axis=0), path)
    data, geo, _ = to_internal(raw, affine, path)
    offset = 0.0 if intensity_offset is None else float(intensity_offset)
    data = data.astype(np.float32) + np.float32(offset)
    if intensity_offset is None and float(np.percentile(data, 1)) > NOT_HU_BELOW:
        raise VolumeError(f"{path}: intensities do not look like HU (1 % of voxels below "
                          f"{float(np.percentile(data, 1)):g}, no air); give --intensity-offset")
    return Volume(data, geo.spacing, path, sha256_file(path), offset, geometry=geo, source_affine=affine,
                  note=f"intensity offset {offset:g} ({'given' if intensity_offset is not None else 'HU assumed'})"
                       f", stored as {describe(affine)}")


def read_labels(path, volume):
    """A label map on `volume`'s grid (NIfTI/NRRD with the CT's geometry, or .npz 'labels' for an
    .npz/.h5 CT), in the internal frame, uint16."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise VolumeError(f"--labels {path}: no such file")
    low = path.lower()
    if is_itk_volume(path):
        raw, affine = read_itk_volume(path)
        if volume.source_affine is None:
            raise VolumeError(f"--labels {path}: a NIfTI/NRRD label map needs a CT with patient geometry "
                              f"(DICOM, NIfTI or NRRD); for an .npz/.h5 CT give the labels as .npz")
        labels, geo, _ = to_internal(raw, affine, path)
        if labels.shape != volume.shape or not np.allclose(geo.ct_affine, volume.geometry.ct_affine, atol=1e-3):
            labels = place_on_grid(labels, geo.ct_affine, volume.geometry.ct_affine, volume.shape, f"--labels {path}")
        if labels is None:
            raise VolumeError(f"--labels {path}: not on the CT's grid (shape {raw.shape} at {describe(affine)}, "
                              f"origin {np.round(affine[:3, 3], 3).tolist()}; the CT: "
                              f"shape {volume.shape} origin {np.round(volume.source_affine[:3, 3], 3).tolist()})")
    elif low.endswith(".npz"):
        if volume.source_affine is not None:
            raise VolumeError(f"--labels {path}: an .npz label map has no geometry; for a DICOM/NIfTI/NRRD CT "
                              f"give the labels as NIfTI or NRRD (e.g. 3D Slicer's export)")
        try:
            with np.load(path) as npz:
                if "labels" not in npz.files:
                    raise VolumeError(f"--labels {path}: .npz lacks array 'labels' (has {sorted(npz.files)})")
                labels = npz["labels"]
        except (OSError, ValueError) as exc:
            raise VolumeError(f"--labels {path}: cannot read as .npz ({exc})") from None
        if labels.shape != volume.shape:
            raise VolumeError(f"--labels {path}: shape {labels.shape} differs from the CT's {volume.shape}")
    else:
        raise VolumeError(f"--labels {path}: unknown label map type (expected {', '.join(ITK_EXTENSIONS)} or .npz)")
    return check_labels(labels, f"--labels {path}")
