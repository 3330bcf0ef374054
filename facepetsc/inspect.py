"""`facepetsc inspect FILE.h5`: a human summary of any HDF5 file the project writes.

Root attributes (format, version, provenance; JSON attributes such as
`parameters` and `software` pretty-printed), then every group with its
attributes and every dataset with shape, dtype, units, min/max; for result
files the list of steps with their attributes.
"""
import json
import os

import numpy as np

from .errors import InputError


def _fmt_value(v, width=100):
    if isinstance(v, bytes):
        v = v.decode(errors="replace")
    if isinstance(v, np.ndarray):
        if v.size <= 8:
            return np.array2string(v, precision=6, separator=", ")
        return f"array{v.shape} {v.dtype} [{v.ravel()[0]} … {v.ravel()[-1]}]"
    if isinstance(v, np.generic):
        v = v.item()
    s = str(v)
    return s if len(s) <= width else s[:width - 1] + "…"


def _try_json(v):
    if isinstance(v, bytes):
        v = v.decode(errors="replace")
    if isinstance(v, str) and v[:1] in "{[":
        try:
            return json.loads(v)
        except ValueError:
            return None
    return None


def _stats(dset):
    if dset.size == 0:
        return "empty"
    kind = dset.dtype.kind
    if kind in "iufb":
        data = dset[()]
        if kind == "f":
            fin = np.isfinite(data)
            nan = int((~fin).sum())
            if not fin.any():
                return f"all non-finite ({nan})"
            data = data[fin]
            s = f"min {data.min():.6g}, max {data.max():.6g}"
            return s + (f", {nan} NaN/Inf" if nan else "")
        return f"min {data.min()}, max {data.max()}"
    if kind in "OSU":
        vals = dset[()]
        vals = [x.decode() if isinstance(x, bytes) else str(x) for x in np.ravel(vals)]
        text = ", ".join(vals[:8]) + (" …" if len(vals) > 8 else "")
        return f"[{text}]"
    return ""


def summarise(path):
    """The summary as a list of lines."""
    import h5py
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"{path}: not a readable HDF5 file ({exc})") from None
    lines = []
    with h5:
        size = os.path.getsize(path)
        fmt = h5.attrs.get("format", "(no format attribute)")
        fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
        lines.append(f"{path}: {fmt}, version {_fmt_value(h5.attrs.get('format_version', '?'))}, {size / 1e6:.2f} MB")
        lines.append("root attributes:")
        for key in sorted(h5.attrs):
            val = h5.attrs[key]
            js = _try_json(val)
            if js is not None and isinstance(js, dict):
                lines.append(f"  {key}:")
                for k2 in sorted(js):
                    lines.append(f"    {k2} = {_fmt_value(js[k2])}")
            else:
                lines.append(f"  {key} = {_fmt_value(val)}")
        lines.append("datasets:")
        steps = []

        def visit(name, obj):
            if isinstance(obj, h5py.Group):
                if name.startswith("steps/") and name.count("/") == 1:
                    steps.append((name, obj))
                    return
                if obj.attrs:
                    attrs = ", ".join(f"{k}={_fmt_value(v, 60)}" for k, v in sorted(obj.attrs.items()))
                    lines.append(f"  /{name}/  ({attrs})")
                return
            if name.startswith("steps/"):
                return
            units = obj.attrs.get("units", "?")
            units = units.decode() if isinstance(units, bytes) else units
            lines.append(f"  /{name}: {obj.shape} {obj.dtype}, units {units}, {_stats(obj)}")
            desc = obj.attrs.get("description")
            if desc is not None:
                lines.append(f"      {_fmt_value(desc)}")

        h5.visititems(visit)
        if "steps" in h5:
            names = sorted(h5["steps"].keys())
            lines.append(f"steps: {len(names)}")
            for n in names:
                g = h5["steps"][n]
                attrs = ", ".join(f"{k}={_fmt_value(v, 40)}" for k, v in sorted(g.attrs.items()))
                extra = ""
                if "displacement" in g:
                    d = g["displacement"][()]
                    extra = f", max |displacement| {np.linalg.norm(d, axis=1).max():.4g} mm"
                lines.append(f"  {n}: datasets {sorted(g.keys())}{extra}")
                if attrs:
                    lines.append(f"      {attrs}")
    return lines


def cmd_inspect(args):
    for line in summarise(args.file):
        print(line)
    return 0


def register(subparsers):
    p = subparsers.add_parser("inspect", help="human summary of a model.h5 / result.h5 (any project HDF5 file)")
    p.add_argument("file", help="HDF5 file")
    p.set_defaults(func=cmd_inspect)
