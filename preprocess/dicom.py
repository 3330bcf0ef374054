"""DICOM CT in and out: a series of slices or multi-frame (enhanced) CT files.

The volume's geometry comes from the tags, never from file names or slice
order: ImagePositionPatient, ImageOrientationPatient and PixelSpacing (or
their functional-group equivalents in multi-frame files) give the 4x4 affine
from array index (k, j, i) to DICOM patient coordinates (LPS, mm). k follows
the slice normal (row x column direction cosines), j the rows, i the columns.
Compressed transfer syntaxes are decoded by pydicom's plugins (pyjpegls,
pylibjpeg-libjpeg, pylibjpeg-openjpeg, ...); a missing plugin is named.

Refused with one line naming the file and the problem: files that carry a
DICOM marker but do not parse, truncated pixel data, missing geometry tags,
oblique or mixed orientation, gantry tilt, several series (unless one is
chosen), modalities other than CT (unless allowed), gaps and uneven steps.
Files without a DICOM marker that pydicom cannot read (notes, thumbnails)
are skipped and counted.
"""
from __future__ import annotations

import hashlib
import io
import os
import warnings
from dataclasses import dataclass

import numpy as np
import pydicom
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.errors import InvalidDicomError
from pydicom.pixels.decoders.base import get_decoder
from pydicom.sequence import Sequence
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

from facepetsc.errors import InputError
from facepetsc.schema import atomic_path

# Direction cosines: tolerated deviation between slices, and from unit length / orthogonality.
ORIENTATION_TOL = 1e-4
ORTHONORMAL_TOL = 1e-3
# Gantry tilt: a slice position moving sideways by more than this fraction of the step.
TILT_TOL = 1e-3
CT_IMAGE = "1.2.840.10008.5.1.4.1.1.2"
ENHANCED_CT_IMAGE = "1.2.840.10008.5.1.4.1.1.2.1"


class DicomError(InputError):
    """A DICOM input that cannot be used."""


@dataclass
class ImagePlane:
    """One image of a series: a classic slice or one frame of a multi-frame file."""

    path: str
    frame: int
    position: np.ndarray      # ImagePositionPatient (3,) mm, LPS
    orientation: np.ndarray   # ImageOrientationPatient (6,): row then column direction cosines
    pixel_spacing: tuple      # (between rows, between columns) mm
    slope: float
    intercept: float
    shape: tuple              # (rows, columns)
    series: str


@dataclass
class DicomVolume:
    data: np.ndarray          # (k, j, i) float32 HU
    affine: np.ndarray        # 4x4 index (k, j, i, 1) -> LPS mm
    sha256: str
    note: str
    planes: int


def _name(path):
    return os.path.basename(path)


def _one_line(exc):
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _floats(value, n, tag, path):
    try:
        vals = np.array([float(v) for v in value], float)
    except (TypeError, ValueError):
        raise DicomError(f"{_name(path)}: {tag} is not a list of numbers ({value!r})") from None
    if vals.shape != (n,) or not np.all(np.isfinite(vals)):
        raise DicomError(f"{_name(path)}: {tag} must hold {n} finite numbers, got {value!r}")
    return vals


def _required(item, keyword, tag, path, what=""):
    if keyword not in item or item.get(keyword) in (None, ""):
        raise DicomError(f"{_name(path)}: no {keyword} {tag}{what}; the image cannot be placed in the volume")
    return item.get(keyword)


def _group(ds, per_frame, sequence):
    """The item of functional-group `sequence` for one frame (per-frame first, then shared)."""
    for source in (per_frame, ds.get("SharedFunctionalGroupsSequence", [None])[0]):
        if source is not None and sequence in source and len(source[sequence].value):
            return source[sequence].value[0]
    return None


def read_file(path):
    """(dataset, raw bytes) of one file; (None, None) for a file that is not DICOM at all.

    pydicom reads damaged files leniently (a partial dataset and a warning):
    a file with the DICOM marker whose image it cannot reach is refused here.
    """
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as exc:
        raise DicomError(f"{_name(path)}: cannot read ({exc.strerror})") from None
    marked = raw[128:132] == b"DICM"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            ds = pydicom.dcmread(io.BytesIO(raw))
            # every element parsed now, so a garbled header fails here and not later
            for elem in ds.iterall():
                elem.value  # noqa: B018
        except InvalidDicomError:
            if marked:
                raise DicomError(f"{_name(path)}: has a DICOM marker but is not readable as DICOM") from None
            return None, None
        except Exception as exc:
            if marked or path.lower().endswith(".dcm"):
                raise DicomError(f"{_name(path)}: unreadable DICOM file ({_one_line(exc)})") from None
            return None, None
    if marked and "PixelData" not in ds:
        sop = ds.file_meta.get("MediaStorageSOPClassUID") if hasattr(ds, "file_meta") else None
        if (sop is not None and "Image Storage" in getattr(sop, "name", "")) or "ImagePositionPatient" in ds:
            why = f" (pydicom: {' '.join(str(caught[0].message).split())})" if caught else ""
            raise DicomError(f"{_name(path)}: damaged DICOM image: no pixel data could be read{why}")
    return ds, raw


def image_planes(ds, path):
    """The ImagePlanes of a dataset (one for a classic slice, one per frame for multi-frame)."""
    series = str(ds.get("SeriesInstanceUID", ""))
    nframes = int(ds.get("NumberOfFrames", 1) or 1)
    rows = int(_required(ds, "Rows", "(0028,0010)", path))
    cols = int(_required(ds, "Columns", "(0028,0011)", path))
    if "PerFrameFunctionalGroupsSequence" in ds:
        per = ds.PerFrameFunctionalGroupsSequence
        if len(per) != nframes:
            raise DicomError(f"{_name(path)}: {nframes} frames but {len(per)} per-frame functional groups")
        planes = []
        for f in range(nframes):
            where = f" in frame {f + 1}"
            pos = _group(ds, per[f], "PlanePositionSequence")
            ori = _group(ds, per[f], "PlaneOrientationSequence")
            mea = _group(ds, per[f], "PixelMeasuresSequence")
            if pos is None:
                raise DicomError(f"{_name(path)}: no PlanePositionSequence{where}; the frame cannot be placed")
            if ori is None:
                raise DicomError(f"{_name(path)}: no PlaneOrientationSequence{where}")
            if mea is None:
                raise DicomError(f"{_name(path)}: no PixelMeasuresSequence{where}")
            vt = _group(ds, per[f], "PixelValueTransformationSequence") or ds
            planes.append(ImagePlane(
                path, f, _floats(_required(pos, "ImagePositionPatient", "(0020,0032)", path, where), 3,
                                 "ImagePositionPatient", path),
                _floats(_required(ori, "ImageOrientationPatient", "(0020,0037)", path, where), 6,
                        "ImageOrientationPatient", path),
                tuple(_floats(_required(mea, "PixelSpacing", "(0028,0030)", path, where), 2, "PixelSpacing", path)),
                float(vt.get("RescaleSlope", 1.0)), float(vt.get("RescaleIntercept", 0.0)), (rows, cols), series))
        return planes
    if nframes > 1:
        raise DicomError(f"{_name(path)}: {nframes} frames without per-frame positions "
                         f"(PerFrameFunctionalGroupsSequence); cannot place the frames")
    pos = _floats(_required(ds, "ImagePositionPatient", "(0020,0032)", path), 3, "ImagePositionPatient", path)
    ori = _floats(_required(ds, "ImageOrientationPatient", "(0020,0037)", path), 6, "ImageOrientationPatient", path)
    sp = tuple(_floats(_required(ds, "PixelSpacing", "(0028,0030)", path), 2, "PixelSpacing", path))
    return [ImagePlane(path, 0, pos, ori, sp, float(ds.get("RescaleSlope", 1.0)),
                       float(ds.get("RescaleIntercept", 0.0)), (rows, cols), series)]


def check_decodable(ds, path):
    """Refuse pixel data that no installed pydicom plugin decodes, naming what to install."""
    ts = ds.file_meta.get("TransferSyntaxUID") if hasattr(ds, "file_meta") else None
    if ts is None:
        raise DicomError(f"{_name(path)}: no TransferSyntaxUID in the file meta information")
    if not ts.is_compressed:
        nframes = int(ds.get("NumberOfFrames", 1) or 1)
        want = (int(ds.Rows) * int(ds.Columns) * nframes * int(ds.get("SamplesPerPixel", 1))
                * int(ds.get("BitsAllocated", 16)) // 8)
        have = len(ds.PixelData)
        if have < want:
            raise DicomError(f"{_name(path)}: truncated: pixel data holds {have} of {want} bytes")
        return
    try:
        decoder = get_decoder(ts)
    except NotImplementedError:
        raise DicomError(f"{_name(path)}: pixel data compressed as {ts.name} ({ts}), which pydicom cannot "
                         f"decode") from None
    if not decoder.is_available:
        missing = "; ".join(decoder.missing_dependencies) or "a decoding plugin"
        raise DicomError(f"{_name(path)}: pixel data compressed as {ts.name}: no decoder installed "
                         f"(pydicom's plugins for it: {missing})")


def pixels(ds, path):
    """Stored pixel values (frames, rows, columns) of a dataset."""
    check_decodable(ds, path)
    if int(ds.get("SamplesPerPixel", 1)) != 1:
        raise DicomError(f"{_name(path)}: {ds.SamplesPerPixel} samples per pixel; a CT slice is greyscale")
    try:
        arr = ds.pixel_array
    except Exception as exc:
        raise DicomError(f"{_name(path)}: cannot decode the pixel data ({_one_line(exc)})") from None
    return arr.reshape((-1,) + arr.shape[-2:])


def _check_series(planes, folder, series, modalities, datasets):
    uids = {}
    for pl in planes:
        uids[pl.series] = uids.get(pl.series, 0) + 1
    if series is not None:
        if series not in uids:
            raise DicomError(f"{folder}: no series {series} (found {', '.join(sorted(uids))})")
        planes = [pl for pl in planes if pl.series == series]
    elif len(uids) > 1:
        first = {}
        for pl in planes:
            first.setdefault(pl.series, _name(pl.path))
        listing = ", ".join(f"{u} ({n} images, e.g. {first[u]})" for u, n in sorted(uids.items()))
        raise DicomError(f"{folder}: several DICOM series mixed in one folder ({len(uids)} SeriesInstanceUIDs: "
                         f"{listing}); put each series in its own folder or choose one with --series UID")
    for pl in planes:
        ds = datasets[pl.path]
        modality = str(ds.get("Modality", "")).strip()
        if modality not in modalities:
            raise DicomError(f"{_name(pl.path)}: modality {modality or 'missing'}, not CT: facepetsc needs CT in "
                             f"Hounsfield units (--allow-modality {modality or 'NAME'} reads it anyway)")
    return planes


def _geometry(planes, folder, slice_tol, datasets, skipped=()):
    """Sorted planes and the index -> LPS affine; refuses what the affine cannot describe."""
    if len(planes) < 2:
        raise DicomError(f"{folder}: a DICOM series needs at least 2 slices, found {len(planes)}")
    shapes = {pl.shape for pl in planes}
    if len(shapes) > 1:
        raise DicomError(f"{folder}: slices differ in shape {sorted(shapes)}")
    spacings = {tuple(round(s, 6) for s in pl.pixel_spacing) for pl in planes}
    if len(spacings) > 1:
        raise DicomError(f"{folder}: slices differ in PixelSpacing {sorted(spacings)}")
    ori = np.array([pl.orientation for pl in planes])
    dev = np.abs(ori - ori[0]).max(axis=1)
    if dev.max() > ORIENTATION_TOL:
        k = int(np.argmax(dev))
        raise DicomError(f"{folder}: mixed ImageOrientationPatient: {_name(planes[k].path)} has "
                         f"{np.round(ori[k], 5).tolist()}, {_name(planes[0].path)} {np.round(ori[0], 5).tolist()}")
    row, col = ori[0, :3], ori[0, 3:]
    if (abs(np.linalg.norm(row) - 1) > ORTHONORMAL_TOL or abs(np.linalg.norm(col) - 1) > ORTHONORMAL_TOL
            or abs(row @ col) > ORTHONORMAL_TOL):
        raise DicomError(f"{folder}: ImageOrientationPatient {ori[0].tolist()} is not two orthonormal directions")
    row, col = row / np.linalg.norm(row), col / np.linalg.norm(col)
    normal = np.cross(row, col)
    normal /= np.linalg.norm(normal)
    pos = np.array([pl.position for pl in planes])
    s = pos @ normal
    order = np.argsort(s, kind="stable")
    planes = [planes[i] for i in order]
    pos, s = pos[order], s[order]
    steps = np.diff(s)
    if np.any(steps <= 1e-6 * max(1.0, np.abs(s).max())):
        k = int(np.argmin(steps))
        raise DicomError(f"{folder}: two slices at the same position {s[k]:.3f} mm "
                         f"({_name(planes[k].path)}, {_name(planes[k + 1].path)})")
    for pl in planes[:1]:
        tilt = float(datasets[pl.path].get("GantryDetectorTilt", 0.0) or 0.0)
        if abs(tilt) > 0.01:
            raise DicomError(f"{folder}: gantry tilt of {tilt:g} deg (GantryDetectorTilt); resample the series to "
                             f"untilted slices first")
    d = np.diff(pos, axis=0)
    lateral = np.linalg.norm(d - np.outer(d @ normal, normal), axis=1)
    if np.any(lateral > TILT_TOL * steps + 1e-4):
        k = int(np.argmax(lateral / steps))
        angle = np.degrees(np.arctan2(lateral[k], steps[k]))
        raise DicomError(f"{folder}: slices are sheared (gantry tilt of {angle:.1f} deg: each slice moves "
                         f"{lateral[k]:.3f} mm sideways per {steps[k]:.3f} mm step); resample the series to "
                         f"untilted slices first")
    step = float(np.median(steps))
    rel = np.abs(steps - step) / step
    if np.any(rel > slice_tol):
        k = int(np.argmax(rel))
        ratio = steps[k] / step
        if abs(ratio - round(ratio)) < slice_tol and round(ratio) >= 2:
            unread = (f"; not readable as DICOM here: {', '.join(skipped[:3])}{' ...' if len(skipped) > 3 else ''}"
                      if skipped else "")
            raise DicomError(f"{folder}: missing slice(s): gap of {steps[k]:.3f} mm between positions "
                             f"{s[k]:.3f} and {s[k + 1]:.3f} mm (slice step {step:.3f} mm){unread}")
        raise DicomError(f"{folder}: non-uniform slice spacing: step {steps[k]:.3f} mm between positions "
                         f"{s[k]:.3f} and {s[k + 1]:.3f} mm differs from the median {step:.3f} mm "
                         f"by more than {100 * slice_tol:g} %")
    mean_step = (s[-1] - s[0]) / (len(s) - 1)
    row_sp, col_sp = planes[0].pixel_spacing
    affine = np.eye(4)
    affine[:3, 0] = normal * mean_step
    affine[:3, 1] = col * row_sp
    affine[:3, 2] = row * col_sp
    affine[:3, 3] = pos[0]
    return planes, affine


def read_dicom(folder, slice_tol=0.01, series=None, modalities=("CT",)) -> DicomVolume:
    """Read the DICOM images under `folder` (one level) into HU and their index -> LPS affine."""
    folder = os.fspath(folder)
    names = sorted(n for n in os.listdir(folder) if not n.startswith("."))
    datasets, raws, planes, skipped = {}, {}, [], []
    for name in names:
        full = os.path.join(folder, name)
        if not os.path.isfile(full):
            continue
        ds, raw = read_file(full)
        if ds is None or "PixelData" not in ds:
            skipped.append(name)
            continue
        datasets[full], raws[full] = ds, raw
        planes.extend(image_planes(ds, full))
    if not planes:
        subs = [n for n in names if os.path.isdir(os.path.join(folder, n))]
        hint = (f" (sub-folders are not searched; give the series' own folder, e.g. {os.path.join(folder, subs[0])})"
                if subs else "")
        raise DicomError(f"{folder}: no DICOM image files found{hint}")
    planes = _check_series(planes, folder, series, tuple(modalities), datasets)
    planes, affine = _geometry(planes, folder, slice_tol, datasets, skipped)
    rows, cols = planes[0].shape
    data = np.empty((len(planes), rows, cols), dtype=np.float32)
    where = {}
    for k, pl in enumerate(planes):
        where.setdefault(pl.path, []).append((k, pl))
    h = hashlib.sha256()
    for path in sorted(where, key=lambda p: where[p][0][0]):
        stored = pixels(datasets[path], path)
        for k, pl in where[path]:
            np.multiply(stored[pl.frame], np.float32(pl.slope), out=data[k], casting="unsafe")
            data[k] += np.float32(pl.intercept)
        h.update(raws.pop(path))
        datasets.pop(path)
    files = len(where)
    note = (f"DICOM {'series' if files == len(planes) else 'multi-frame'} of {len(planes)} images in {files} "
            f"file(s), rescale applied (HU)" + (f", {len(skipped)} non-image file(s) skipped" if skipped else ""))
    return DicomVolume(data, affine, h.hexdigest(), note, len(planes))


def write_dicom(folder, vol, affine, *, names=None, series_uid=None, intercept=-1024.0, modality="CT",
                transfer_syntax=None, multiframe=False, positions=None):
    """Write a (k, j, i) HU volume with index -> LPS `affine` as CT DICOM (atomic, into a new folder).

    One file per slice (CT Image Storage), or one Enhanced CT multi-frame
    file; `names` are the file names (default slice0000.dcm, ...);
    `transfer_syntax` compresses through pydicom's encoders (e.g. RLE
    Lossless, JPEG-LS Lossless, JPEG 2000 Lossless); `positions` (mm along
    the slice direction from the affine's origin) replace the regular steps.
    """
    folder = os.fspath(folder)
    if os.path.exists(folder) and (not os.path.isdir(folder) or os.listdir(folder)):
        raise InputError(f"{folder}: exists and is not an empty directory")
    affine = np.asarray(affine, float)
    nk, nj, ni = vol.shape
    dirs = affine[:3, :3] / np.linalg.norm(affine[:3, :3], axis=0)
    row_sp, col_sp = (float(v) for v in np.linalg.norm(affine[:3, 1:3], axis=0))
    iop = [float(v) for v in np.concatenate([dirs[:, 2], dirs[:, 1]])]
    thickness = float(np.linalg.norm(affine[:3, 0]))
    steps = np.arange(nk) * thickness if positions is None else np.asarray(positions, float)
    positions = [affine[:3, 0] / thickness * steps[k] + affine[:3, 3] for k in range(nk)]
    stored = np.clip(np.round(np.asarray(vol, np.float64) - intercept), 0, 65535).astype(np.uint16)
    series_uid = series_uid or generate_uid()
    study_uid, frame_uid = generate_uid(), generate_uid()

    def base(sop_class):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = sop_class
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = Dataset()
        ds.file_meta = meta
        ds.SOPClassUID = sop_class
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.Modality = modality
        ds.PatientName = "Phantom^Facepetsc"
        ds.PatientPosition = "HFS"
        ds.StudyInstanceUID = study_uid
        ds.SeriesInstanceUID = series_uid
        ds.FrameOfReferenceUID = frame_uid
        ds.Rows, ds.Columns = nj, ni
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated = 16
        ds.BitsStored = 16
        ds.HighBit = 15
        ds.PixelRepresentation = 0
        return ds

    def save(ds, arr, name, tmp):
        ds.PixelData = arr.tobytes()
        if transfer_syntax is not None:
            ds.compress(transfer_syntax, arr)
        ds.save_as(os.path.join(tmp, name), enforce_file_format=True)

    with atomic_path(folder) as tmp:
        os.makedirs(tmp)
        if multiframe:
            ds = base(ENHANCED_CT_IMAGE)
            ds.NumberOfFrames = nk
            ds.InstanceNumber = 1
            shared = Dataset()
            mea = Dataset()
            mea.PixelSpacing = [row_sp, col_sp]
            mea.SliceThickness = thickness
            ori = Dataset()
            ori.ImageOrientationPatient = iop
            vt = Dataset()
            vt.RescaleIntercept = intercept
            vt.RescaleSlope = 1
            vt.RescaleType = "HU"
            shared.PixelMeasuresSequence = Sequence([mea])
            shared.PlaneOrientationSequence = Sequence([ori])
            shared.PixelValueTransformationSequence = Sequence([vt])
            ds.SharedFunctionalGroupsSequence = Sequence([shared])
            per = []
            for k in range(nk):
                item, pos = Dataset(), Dataset()
                pos.ImagePositionPatient = [float(v) for v in positions[k]]
                item.PlanePositionSequence = Sequence([pos])
                per.append(item)
            ds.PerFrameFunctionalGroupsSequence = Sequence(per)
            save(ds, stored, (names or ["volume.dcm"])[0], tmp)
        else:
            for k in range(nk):
                ds = base(CT_IMAGE)
                ds.InstanceNumber = k + 1
                ds.ImagePositionPatient = [float(v) for v in positions[k]]
                ds.ImageOrientationPatient = iop
                ds.PixelSpacing = [row_sp, col_sp]
                ds.SliceThickness = thickness
                ds.RescaleIntercept = intercept
                ds.RescaleSlope = 1
                save(ds, stored[k], names[k] if names else f"slice{k:04d}.dcm", tmp)
    return folder
