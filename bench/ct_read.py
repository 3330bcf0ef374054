"""CT read speed: `facepetsc bench ct-read [--shape 300,512,512] [--repeat 3] [--csv out.csv]`.

Writes a phantom (upsampled from a coarse one, so writing is quick) as a
DICOM series in the usual scanner order (slices feet to head, shuffled file
names), as one Enhanced CT multi-frame file, as a JPEG-LS compressed series
and as NIfTI, then times the whole read into the internal frame
(facepetsc.preprocess.ct_io.read_volume: tags, checks, decode, HU, hash,
reorientation). Prints the median of the repeats; the target for the
512 x 512 x 300 series is under 5 s.
"""
from __future__ import annotations

import argparse
import csv
import os
import shutil
import tempfile
import time

import numpy as np

from facepetsc.preprocess.ct_io import read_volume
from facepetsc.preprocess.dicom import write_dicom
from facepetsc.preprocess.formats import write_itk_volume
from facepetsc.preprocess.phantom import Phantom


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


def run_ct_read(args: argparse.Namespace) -> int:
    from pydicom.uid import JPEGLSLossless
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
    head = ["case", "shape", "files", "size_mb", "write_s", "read_median_s", "read_min_s", "mb_per_s"]
    print("  ".join(f"{h:>17s}" for h in head))
    for r in rows:
        print("  ".join(f"{str(r[h]):>17s}" for h in head))
    if args.csv:
        os.makedirs(os.path.dirname(os.path.abspath(args.csv)), exist_ok=True)
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        print(f"wrote {args.csv}")
    return 0
