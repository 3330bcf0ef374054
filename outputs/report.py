"""`facepetsc report result.h5 --out report.html`: one self-contained HTML file
to file with the case.

Sections: the plan (name and moves), the pictures (prediction, profile; the
difference map when a reference is given), the landmark table (the same
cells as `facepetsc landmarks --csv`), the model and solver summary (mesh,
free region, steps, solver, times) with warnings, and with `--reference
other.h5` (e.g. the volumetric result) the comparison table. Pictures are
PNGs embedded as data: URIs; no file outside the HTML is needed.
"""
import base64
import datetime
import html
import json
import os
import tempfile

import numpy as np

from facepetsc.results import ResultFile, step_name
from facepetsc.schema import atomic_write_text

from . import compare
from . import landmarks as lm

CSS = """
body { font-family: sans-serif; margin: 24px; color: #222; max-width: 1400px; }
h1 { font-size: 22px; } h2 { font-size: 17px; border-bottom: 1px solid #ccc; margin-top: 28px; }
table { border-collapse: collapse; font-size: 12px; margin: 8px 0; }
th, td { border: 1px solid #bbb; padding: 2px 6px; text-align: right; white-space: nowrap; }
th { background: #eee; } td.text, th.text { text-align: left; }
img { max-width: 100%; border: 1px solid #ddd; margin: 4px 0; }
.warn { color: #a04000; } .small { font-size: 12px; color: #555; }
figure { margin: 8px 0; } figcaption { font-size: 12px; color: #555; }
"""


def _attr(attrs, key, default=""):
    v = attrs.get(key, default)
    if isinstance(v, bytes):
        v = v.decode(errors="replace")
    if isinstance(v, np.generic):
        v = v.item()
    return v


def _json_attr(value):
    if isinstance(value, bytes):
        value = value.decode(errors="replace")
    if isinstance(value, str):
        try:
            return json.loads(value)
        except ValueError:
            return value
    return value


def run_summary(path, step=None):
    """The model and solver facts of a result (dict) and its warnings (list)."""
    warnings = []
    with ResultFile(path) as res:
        attrs = res.attrs
        st = res.step(step)
        free = res.free
        steps = []
        for k in res.steps:
            g = res.h5[step_name(k)]
            a = {key: _json_attr(v) for key, v in g.attrs.items()}
            d = np.linalg.norm(g["displacement"][()], axis=1)
            reasons = _as_list(a.get("ksp_reason", []))
            bad = [r for r in reasons if isinstance(r, str) and not r.startswith("CONVERGED")]
            bad += [r for r in reasons if isinstance(r, (int, float)) and r < 0]
            if bad:
                warnings.append(f"step {k}: KSP did not converge ({', '.join(map(str, bad))})")
            steps.append({"step": k, "fraction": a.get("fraction"), "max_mm": float(d.max()),
                          "assemble_s": a.get("assemble_s"), "solve_s": a.get("solve_s"),
                          "ksp": ",".join(map(str, _as_list(a.get("ksp_iterations", [])))),
                          "reason": ", ".join(sorted(set(map(str, reasons))))})
        info = {
            "file": os.path.abspath(path), "model kind": res.model_kind,
            "model file": _attr(attrs, "model_path", _attr(attrs, "model", "")),
            "coordinate frame": _attr(attrs, "coordinate_frame", "CT-index-mm (assumed: attribute absent)"),
            "mesh": f"{res.nv} vertices, {len(res.triangles)} triangles",
            "free region": (f"{int(free.sum())} of {res.nv} vertices ({100.0 * free.mean():.1f} %)"
                            if free is not None else "not stored"),
            "element": _attr(attrs, "element", "-"), "spring model": _attr(attrs, "spring_model", "-"),
            "ranks": _attr(attrs, "ranks", "-"),
            "PETSc options": _attr(attrs, "petsc_options", "") or "(defaults)",
            "steps": (f"{len(res.steps)} written of {_attr(attrs, 'steps', len(res.steps))} planned; "
                      f"shown: step {st['step']}"),
            "total time": (f"{float(_attr(attrs, 'total_s')):.3g} s" if "total_s" in attrs else "-"),
            "bone surface": ("yes" if "bone/vertices" in res.h5
                             else "no (bone movement from the spring attachment points)"),
        }
        extra = _json_attr(attrs.get("warnings", "[]"))
        if isinstance(extra, list):
            warnings += [str(w) for w in extra]
        elif extra:
            warnings.append(str(extra))
        if "bone/vertices" not in res.h5:
            warnings.append("no bone surface in the result: hard-tissue landmarks are not located; "
                            "the soft/hard ratios use the bone movement at the spring attachment points")
    return info, steps, warnings


def _as_list(value):
    """An attribute as a list: JSON lists stay, arrays become lists, a scalar a one-item list."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return [value.item()]
    return value if isinstance(value, list) else [value]


def _img(png_path, caption):
    with open(png_path, "rb") as f:
        data = base64.b64encode(f.read()).decode()
    return (f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">'
            f'<figcaption>{html.escape(caption)}</figcaption></figure>')


def _table(table_id, header, rows, text_cols=(0,)):
    out = [f'<table id="{table_id}"><thead><tr>']
    out += [f'<th class="{"text" if i in text_cols else ""}">{html.escape(str(h))}</th>' for i, h in enumerate(header)]
    out.append("</tr></thead><tbody>")
    for row in rows:
        out.append("<tr>" + "".join(f'<td class="{"text" if i in text_cols else ""}">{html.escape(str(c))}</td>'
                                    for i, c in enumerate(row)) + "</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def build_report(path, out, reference=None, step=None, pictures=True, size=(1500, 1000)):
    """Write the HTML report (atomically); returns its path. size: of the prediction picture."""
    from .profile import profile_picture, volume_slice_picture
    from .render import render_result
    rows, lm_info = lm.result_landmarks(path, step)
    info, steps, warnings = run_summary(path, step)
    with ResultFile(path) as res:
        plan_name, moves = compare.plan_summary(res.attrs.get("plan", ""))
        plan_text = _attr(res.attrs, "plan", "")
        # the bone row when there is bone (or attachment points) to draw
        skull = "bone/vertices" in res.h5 or ("initial/skull" in res.h5
                                              and "skull" in res.h5[step_name(lm_info["step"])])
    for row in rows:
        if row["status"] != "ok":
            warnings.append(f"{row['label']}: {row['status']}")
    parts = [f"<h1>Predicted face: {html.escape(plan_name)}</h1>",
             f'<p class="small">{html.escape(info["file"])}, step {lm_info["step"]}; report made '
             f'{datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}</p>',
             "<h2>Plan</h2><ul>" + "".join(f"<li>{html.escape(m)}</li>" for m in moves) + "</ul>",
             f"<details><summary>plan file</summary><pre>{html.escape(str(plan_text))}</pre></details>"]
    comparison = None
    with tempfile.TemporaryDirectory() as tmp:
        if pictures:
            parts.append("<h2>Pictures</h2>")
            png = os.path.join(tmp, "prediction.png")
            render_result(path, png, step=lm_info["step"], size=size, skull=skull)
            parts.append(_img(png, "before, after and the signed distance after - before (mm, + = forward/outward)"))
            png = os.path.join(tmp, "profile.png")
            note = profile_picture(path, png, step=lm_info["step"], size=(int(0.47 * size[0]), int(0.9 * size[1])))
            parts.append(_img(png, "mid-sagittal profile, landmarks and their movement (mm, along the face direction)"
                              + (f"; {note}" if note else "")))
            if info["model kind"] == "volume":
                png = os.path.join(tmp, "slice.png")
                reason = volume_slice_picture(path, png, size=(int(0.53 * size[0]), int(0.9 * size[1])))
                if reason is None:
                    parts.append(_img(png, "volumetric model: forward tissue displacement through the "
                                           "mid-sagittal plane (mm, last step)"))
                else:
                    warnings.append(f"no volume slice picture: {reason}")
        if reference is not None:
            comparison = compare.compare_results(path, reference, step, None)
            if pictures:
                png = os.path.join(tmp, "difference.png")
                compare.render_difference(comparison, png, size=(size[0], int(0.47 * size[1])))
                parts.append(_img(png, f"|d - d_reference| against {os.path.basename(os.fspath(reference))}"))
        parts.append("<h2>Landmarks</h2>")
        parts.append(f'<p class="small">mm; d_anterior is the movement along the face direction; bone movement '
                     f'from {html.escape(lm_info["bone_source"])}; ratio = soft / bone movement along the face '
                     f'direction, undefined when the bone moved less than {lm.MIN_BONE_MOVE_MM:g} mm. '
                     f'Definitions: docs/outputs.md.</p>')
        parts.append(_table("landmark_summary", SUMMARY_COLUMNS, summary_rows(rows), text_cols=(0, 6)))
        text_cols = (0, 1, lm.CSV_COLUMNS.index("bone_source"))
        parts.append('<details><summary>all columns (the CSV: positions before and after, every component)'
                     '</summary><div style="overflow-x:auto">'
                     + _table("landmarks", lm.CSV_COLUMNS, lm.table_cells(rows), text_cols) + "</div></details>")
        if comparison is not None:
            parts.append("<h2>Comparison with the reference</h2>")
            ref = comparison["b"]
            parts.append(f'<p class="small">reference: {html.escape(ref["path"])} '
                         f'({html.escape(ref["model"])}, step {ref["step"]}{html.escape(compare.settings_text(ref))}); '
                         f'|d - d_reference| over the free skin and per region (regions from the landmarks). '
                         f'The volumetric reference has its own uncertainty: its voxel size, where its region is '
                         f'cut, Poisson ratio and stiffness map each move the skin by 0.2-0.6 mm RMS.</p>')
            parts.append(_table("comparison", compare.COLUMNS, compare.comparison_rows(comparison)))
    parts.append("<h2>Model and solver</h2>")
    parts.append(_table("summary", ("item", "value"), list(info.items()), text_cols=(0, 1)))
    parts.append(_table("steps", ("step", "fraction", "max |d| mm", "assemble s", "solve s", "KSP its", "KSP reason"),
                        [(s["step"], s["fraction"], f"{s['max_mm']:.3f}", _num(s["assemble_s"]), _num(s["solve_s"]),
                          s["ksp"], s["reason"]) for s in steps], text_cols=(6,)))
    parts.append("<h2>Warnings</h2>")
    parts.append("<ul>" + "".join(f'<li class="warn">{html.escape(w)}</li>' for w in warnings) + "</ul>"
                 if warnings else "<p>none</p>")
    doc = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
           f"<title>facepetsc report: {html.escape(plan_name)}</title><style>{CSS}</style></head><body>"
           + "\n".join(parts) + "</body></html>\n")
    atomic_write_text(out, doc)
    return out


SUMMARY_COLUMNS = ("landmark", "forward mm", "up mm", "|d| mm", "bone forward mm", "soft/bone", "note")


def summary_rows(rows):
    """The short landmark table: movement along the face direction first."""
    out = []
    for row in rows:
        if row["status"] != "ok":
            out.append((row["label"], "", "", "", "", "", row["status"]))
            continue
        bone = "bone_d_anterior" in row
        note = (f"bone moved < {lm.MIN_BONE_MOVE_MM:g} mm" if bone and row.get("ratio") is None
                else "" if bone else "no bone counterpart" if lm.HARD_COUNTERPART[row["landmark"]] is None
                else "no bone movement stored")
        out.append((row["label"], lm.fmt(row["d_anterior"]), lm.fmt(row["d_superior"]), lm.fmt(row["d_norm"]),
                    lm.fmt(row["bone_d_anterior"]) if bone else "", lm.fmt(row.get("ratio")) if bone else "", note))
    return out


def _num(v):
    return "-" if v is None else f"{float(v):.3g}"
