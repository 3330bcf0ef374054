"""CT read speed: `facepetsc bench ct-read [--shape 300,512,512] [--repeat 3] [--csv out.csv]`.

Writes a phantom (upsampled from a coarse one, so writing is quick) as a
DICOM series in the usual scanner order (slices feet to head, shuffled file
names), as one Enhanced CT multi-frame file, as a JPEG-LS compressed series
and as NIfTI, then times the whole read into the internal frame
(facepetsc.preprocess.ct_io.read_volume: tags, checks, decode, HU, hash,
reorientation). Prints the median of the repeats; the target for the
512 x 512 x 300 series is under 5 s.

`--cthead` instead checks issue 11's headline case: the shipped CT written
as a CT series in true HU, slices ordered with +z towards the head (the
usual DICOM order), columns towards the patient's left, file names
shuffled; preprocessed with the defaults beside the .npz, it must give the
same face range and vertex count.
"""
from __future__ import annotations

import argparse
import csv
import io
import os
import shutil
import tempfile
import time

import numpy as np

from facepetsc.preprocess.ct_io import read_volume
from facepetsc.preprocess.defaults import default_params
from facepetsc.preprocess.dicom import write_dicom
from facepetsc.preprocess.formats import write_itk_volume
from facepetsc.preprocess.orientation import internal_affine
from facepetsc.preprocess.phantom import Phantom
from facepetsc.preprocess.pipeline import run_pipeline
from facepetsc.schema import atomic_write_text

# the shipped CT beside the checkout (../shared/data); FACEPETSC_CT overrides
CTHEAD = os.environ.get("FACEPETSC_CT", os.path.join(os.getcwd(), "..", "shared", "data", "cthead.npz"))


def synthetic_ct(shape):
    """A phantom of `shape` (z, y, x), upsampled 4x from a coarse one (the content is realistic HU)."""
    nz, ny, nx = shape
    coarse = Phantom((max(8, -(-nz // 4)), max(8, -(-ny // 4)), max(8, -(-nx // 4))), (4.0, 2.0, 2.0)).volume()
    vol = coarse.repeat(4, 0).repeat(4, 1).repeat(4, 2)[:nz, :ny, :nx]
    return np.ascontiguousarray(vol)


def scanner_affine(shape, spacing=(1.0, 0.5, 0.5), origin=(-128.0, -150.0, -40.0)):
    """Slices feet to head (k -> S), rows posterior, columns to the patient's left (k, j, i)."""
    sz, sy, sx = spacing
    a = np.diag([0.0, 0.0, 0.0, 1.0])
    a[:3, 0] = (0.0, 0.0, sz)
    a[:3, 1] = (0.0, sy, 0.0)
    a[:3, 2] = (sx, 0.0, 0.0)
    a[:3, 3] = origin
    return a


def _size_mb(path):
    if os.path.isfile(path):
        return os.path.getsize(path) / 1e6
    return sum(os.path.getsize(os.path.join(path, n)) for n in os.listdir(path)) / 1e6


def run_cthead(args: argparse.Namespace) -> int:
    """The shipped CT as .npz and as a usual-order DICOM series: the same model (issue 11)."""
    npz = read_volume(CTHEAD)
    hu = np.clip(np.round(npz.data), -1024, 3071).astype(np.int16)
    # internal frame -> slices feet to head (k -> S), columns to the patient's left (i -> L)
    stored = np.ascontiguousarray(hu[::-1, :, ::-1])
    flip = np.array([[-1.0, 0, 0, hu.shape[0] - 1], [0, 1, 0, 0], [0, 0, -1, hu.shape[2] - 1], [0, 0, 0, 1]])
    affine = internal_affine(npz.spacing, (-75.7, -179.0, -158.0)) @ flip
    names = [f"IM{v:05d}" for v in np.random.default_rng(0).permutation(hu.shape[0])]
    work = tempfile.mkdtemp(prefix="facepetsc-cthead-dicom-")
    rows = []
    try:
        folder = write_dicom(os.path.join(work, "series"), stored, affine, names=names)
        for label, source in (("cthead.npz", CTHEAD), ("DICOM series (+z to the head, shuffled)", folder)):
            t = time.perf_counter()
            model, info = run_pipeline(source, default_params())
            face = info["params"]["face_range"]
            z = model["skin/vertices"][:, 2]     # run_pipeline's positions are internal (head to neck)
            rows.append({"input": label, "frame": info["geometry"].frame, "vertices": len(model["skin/vertices"]),
                         "face_z_mm": round(float(np.ptp(z)), 1), "nose_tip_z_mm": face["nose_tip_z_mm"],
                         "chin_end_z_mm": face["chin_end_z_mm"], "forehead_end_z_mm": face["forehead_end_z_mm"],
                         "seconds": round(time.perf_counter() - t, 1)})
    finally:
        shutil.rmtree(work, ignore_errors=True)
    _table(rows, args.csv)
    return 0


def _table(rows, path):
    head = list(rows[0])
    print("  ".join(f"{h:>17s}" for h in head))
    for r in rows:
        print("  ".join(f"{str(r[h]):>17s}" for h in head))
    if path:
        buf = io.StringIO(newline="")
        w = csv.DictWriter(buf, fieldnames=head)
        w.writeheader()
        w.writerows(rows)
        atomic_write_text(path, buf.getvalue())
        print(f"wrote {path}")


def run_ct_read(args: argparse.Namespace) -> int:
    from pydicom.uid import JPEGLSLossless
    if args.cthead:
        return run_cthead(args)
    shape = tuple(int(v) for v in args.shape.split(","))
    vol = synthetic_ct(shape)
    # the reader sees the usual scanner order: feet-to-head slices
    stored = np.ascontiguousarray(vol[::-1, :, ::-1])
    aff = scanner_affine(shape)
    rng = np.random.default_rng(0)
    names = [f"IM{v:06d}" for v in rng.permutation(shape[0])]
    work = tempfile.mkdtemp(prefix="facepetsc-ct-read-")
    rows = []
    try:
        cases = [("DICOM series", os.path.join(work, "series"), lambda p: write_dicom(p, stored, aff, names=names)),
                 ("DICOM multi-frame", os.path.join(work, "enhanced"),
                  lambda p: write_dicom(p, stored, aff, multiframe=True))]
        if args.all:
            cases += [("DICOM JPEG-LS", os.path.join(work, "jpegls"),
                       lambda p: write_dicom(p, stored, aff, names=names, transfer_syntax=JPEGLSLossless)),
                      ("NIfTI .nii", os.path.join(work, "ct.nii"), lambda p: write_itk_volume(p, stored, aff))]
        for label, path, write in cases:
            t = time.perf_counter()
            write(path)
            t_write = time.perf_counter() - t
            times = []
            for _ in range(args.repeat):
                t = time.perf_counter()
                got = read_volume(path)
                times.append(time.perf_counter() - t)
            if not np.array_equal(got.data, vol.astype(np.float32)):
                raise AssertionError(f"{label}: read back different voxels")
            mb = _size_mb(path)
            med = float(np.median(times))
            rows.append({"case": label, "shape": "x".join(map(str, shape)), "files": 1 if os.path.isfile(path)
                         else len(os.listdir(path)), "size_mb": round(mb, 1), "write_s": round(t_write, 2),
                         "read_median_s": round(med, 3), "read_min_s": round(min(times), 3),
                         "mb_per_s": round(mb / med, 1), "repeats": args.repeat})
            shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    _table(rows, args.csv)
    return 0
