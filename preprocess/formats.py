"""NIfTI (.nii, .nii.gz) and NRRD (.nrrd, .nhdr) volumes through SimpleITK.

SimpleITK reads both formats with one call and hands back the geometry in
DICOM's LPS patient frame (it converts NIfTI's RAS sform/qform itself), so
the NIfTI, NRRD and DICOM inputs share one convention; nibabel reads NIfTI
only. The array comes back as (k, j, i) = ITK's (z, y, x) index order, and
the affine maps that index to LPS mm.
"""
from __future__ import annotations

import os

import numpy as np

from facepetsc.errors import InputError
from facepetsc.schema import atomic_path

EXTENSIONS = (".nii", ".nii.gz", ".nrrd", ".nhdr")


class FormatError(InputError):
    """A NIfTI or NRRD file that cannot be used."""


def is_itk_volume(path) -> bool:
    return os.fspath(path).lower().endswith(EXTENSIONS)


def _itk_message(exc):
    """The one line of an ITK exception that says what went wrong."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    for ln in lines:
        low = ln.lower()
        if low.startswith(("description:", "itk::error", "reason:")) or "could not create io object" in low:
            return ln.split(":", 1)[-1].strip() if low.startswith("description:") else ln
    return lines[-1] if lines else type(exc).__name__


def read_itk_volume(path) -> tuple[np.ndarray, np.ndarray]:
    """(array (k, j, i), 4x4 affine index (k, j, i, 1) -> LPS mm) of a NIfTI or NRRD file."""
    import SimpleITK as sitk  # late: a large library that only these two formats need
    path = os.fspath(path)
    try:
        image = sitk.ReadImage(path)
    except RuntimeError as exc:
        raise FormatError(f"{path}: cannot read as NIfTI/NRRD ({_itk_message(exc)})") from None
    if image.GetDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 1:
        raise FormatError(f"{path}: need a 3-D scalar volume, got {image.GetDimension()}-D with "
                          f"{image.GetNumberOfComponentsPerPixel()} component(s) per voxel")
    data = sitk.GetArrayFromImage(image)
    direction = np.array(image.GetDirection(), float).reshape(3, 3)   # columns: ITK index axes i, j, k
    spacing = np.array(image.GetSpacing(), float)
    affine = np.eye(4)
    for a in range(3):           # array axis a (k, j, i) is ITK index axis 2 - a
        affine[:3, a] = direction[:, 2 - a] * spacing[2 - a]
    affine[:3, 3] = image.GetOrigin()
    if not np.all(np.isfinite(affine)):
        raise FormatError(f"{path}: geometry has NaN/Inf")
    return data, affine


def write_itk_volume(path, data, affine) -> None:
    """Write a (k, j, i) array with index -> LPS `affine` as NIfTI or NRRD (by extension), atomically."""
    import SimpleITK as sitk
    path = os.fspath(path)
    affine = np.asarray(affine, float)
    lin = affine[:3, :3]
    spacing = np.linalg.norm(lin, axis=0)
    direction = np.zeros((3, 3))
    for a in range(3):
        direction[:, 2 - a] = lin[:, a] / spacing[a]
    image = sitk.GetImageFromArray(np.ascontiguousarray(data))
    image.SetSpacing([float(s) for s in spacing[::-1]])
    image.SetDirection([float(v) for v in direction.ravel()])
    image.SetOrigin([float(v) for v in affine[:3, 3]])
    suffix = next(e for e in EXTENSIONS if path.lower().endswith(e))
    with atomic_path(path) as tmp:
        # ITK picks the writer by extension: keep it on the temporary name
        tmp_named = tmp + suffix
        try:
            sitk.WriteImage(image, tmp_named, True)
            os.replace(tmp_named, tmp)
        finally:
            if os.path.exists(tmp_named):
                os.remove(tmp_named)
