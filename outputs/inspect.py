"""`facepetsc inspect FILE.h5`: a human summary of any HDF5 file the project writes.

Root attributes (format, version, provenance; JSON attributes such as
`parameters` and `software` pretty-printed), then every group with its
attributes and every dataset with shape, dtype, units, min/max; for result
files the list of steps with their attributes, then a result summary: free
region size, and per step the maximum and mean displacement, timings and the
KSP reasons (result_summary).
"""
from __future__ import annotations

import json
import os

import h5py
import numpy as np

from facepetsc.errors import InputError
from facepetsc.results import ResultFile
from facepetsc.schema import RESULT_FORMAT, open_h5

from .landmarks import text_table
from .step import read_result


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


def summarise(path: str | os.PathLike) -> list[str]:
    """The summary as a list of lines."""
    h5 = open_h5(path)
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
        lines.extend(_external_links(h5))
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
    if fmt == RESULT_FORMAT:
        lines.extend(result_summary(path))
    return lines


def _external_links(h5) -> list[str]:
    """One line per external link (visititems does not follow them): where it points and, when the target
    opens, its shape, dtype and units."""
    lines = []

    def walk(group, prefix):
        for key in group:
            link = group.get(key, getlink=True)
            name = f"{prefix}{key}"
            if isinstance(link, h5py.ExternalLink):
                try:
                    obj = group[key]
                    units = obj.attrs.get("units", "?")
                    units = units.decode() if isinstance(units, bytes) else units
                    what = f"{obj.shape} {obj.dtype}, units {units}"
                except (KeyError, OSError):
                    what = "target not found"
                lines.append(f"  /{name} -> {link.filename}:{link.path} (external link): {what}")
            elif isinstance(link, h5py.HardLink) and isinstance(group[key], h5py.Group):
                walk(group[key], f"{name}/")

    walk(h5, "")
    return lines


# PETSc 3.18 KSPConvergedReason values
KSP_REASONS = {
    0: "ITERATING", 1: "CONVERGED_RTOL_NORMAL", 9: "CONVERGED_ATOL_NORMAL", 2: "CONVERGED_RTOL",
    3: "CONVERGED_ATOL", 4: "CONVERGED_ITS", 5: "CONVERGED_NEG_CURVE", 6: "CONVERGED_STEP_LENGTH",
    7: "CONVERGED_HAPPY_BREAKDOWN", -2: "DIVERGED_NULL", -3: "DIVERGED_ITS", -4: "DIVERGED_DTOL",
    -5: "DIVERGED_BREAKDOWN", -6: "DIVERGED_BREAKDOWN_BICG", -7: "DIVERGED_NONSYMMETRIC",
    -8: "DIVERGED_INDEFINITE_PC", -9: "DIVERGED_NANORINF", -10: "DIVERGED_INDEFINITE_MAT",
    -11: "DIVERGED_PC_FAILED",
}


def _attr(g, key):
    """A step attribute as a Python value (JSON strings decoded), or None."""
    if key not in g.attrs:
        return None
    v = g.attrs[key]
    if isinstance(v, bytes):
        v = v.decode(errors="replace")
    js = _try_json(v)
    if js is not None:
        return js
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


def _reasons(v):
    if v is None:
        return "?"
    vals = v if isinstance(v, (list, tuple)) else [v]
    names = []
    for x in vals:
        try:
            names.append(KSP_REASONS.get(int(x), str(x)))
        except (TypeError, ValueError):
            names.append(str(x))
    if len(set(names)) == 1 and len(names) > 1:
        return f"{names[0]} x{len(names)}"
    return ",".join(names)


def _num(v, fmt="{:.3g}"):
    if v is None:
        return "-"
    if isinstance(v, (list, tuple)):
        return ",".join(_num(x, fmt) for x in v)
    try:
        return fmt.format(float(v))
    except (TypeError, ValueError):
        return str(v)


def result_summary(path: str | os.PathLike) -> list[str]:
    """Lines summarising a result file's free region and steps."""
    lines = ["result summary:"]
    try:
        result = ResultFile(path)
    except InputError as exc:
        return lines + [f"  not a readable result: {exc}"]
    with result:
        planned = result.attrs.get("steps")
        lines.append(f"  model {result.model_kind}; steps written {len(result.written)}, "
                     f"steps_done {result.steps_done}, planned {_fmt_value(planned) if planned is not None else '?'}")
        free = result.free
        nv = result.nv
        if free is not None and free.shape == (nv,):
            tri = result.triangles
            touch = int(free[tri].any(axis=1).sum())
            lines.append(f"  free region: {int(free.sum())} of {nv} vertices ({100.0 * free.sum() / max(nv, 1):.1f} %)"
                         f", {touch} of {len(tri)} triangles touch a free vertex")
        else:
            free = None
            lines.append("  free region: unknown (no /free/vertex)")
        if not result.written:
            return lines
        mean_label = "mean|d| free" if free is not None else "mean|d| all"
        header = ["step", "fraction", "max|d| mm", mean_label, "assemble s", "solve s",
                  "ksp its", "patches", "ksp reason (x, y, z)"]
        rows = []
        total_a = total_s = 0.0
        for k in result.written:
            g = result.h5["steps"][f"{k:04d}"]
            dmax = dmean = None
            try:
                mag = np.linalg.norm(result.step(k)["displacement"], axis=1) if k in result.steps else None
            except InputError:
                mag = None
            if mag is not None:
                dmax = float(mag.max()) if mag.size else 0.0
                sel = mag[free] if (free is not None and free.any()) else mag
                dmean = float(sel.mean()) if sel.size else 0.0
            a, s = _attr(g, "assemble_s"), _attr(g, "solve_s")
            total_a += float(a) if isinstance(a, (int, float)) else 0.0
            total_s += float(s) if isinstance(s, (int, float)) else 0.0
            rows.append([f"{k:04d}", _num(_attr(g, "fraction")), _num(dmax, "{:.4g}"), _num(dmean, "{:.4g}"),
                         _num(a), _num(s), _num(_attr(g, "ksp_iterations"), "{:.0f}"),
                         _num(_attr(g, "patches_recomputed"), "{:.0f}"), _reasons(_attr(g, "ksp_reason"))])
        landmarks = landmark_summary(result)
    widths = [max(len(r[i]) for r in rows + [header]) for i in range(len(header))]
    lines.append("  " + "  ".join(h.rjust(w) for h, w in zip(header, widths)))
    for r in rows:
        lines.append("  " + "  ".join(c.rjust(w) for c, w in zip(r, widths)))
    lines.append(f"  total: assemble {total_a:.3g} s, solve {total_s:.3g} s")
    return lines + landmarks


def landmark_summary(res: ResultFile) -> list[str]:
    """The landmark table of the last step of an open result (outputs/landmarks.py), or why there is none."""
    try:
        rows, info = read_result(res).landmarks
    except InputError as exc:
        return [f"landmarks: not available ({exc})"]
    return text_table(rows, info).splitlines()
