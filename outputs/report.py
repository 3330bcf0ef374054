"""`facepetsc report result.h5 --out report.html`: one self-contained HTML file
to file with the case.

Sections: the title (the plan's title, an optional case label), what the
figures are (a model's prediction with its stated accuracy), the plan (each
segment's move in the patient's terms, outputs/plan_terms.py, with the plan
file's vector), the pictures (prediction, profile; the difference map when a
reference is given), the landmark tables (soft tissue, the bone landmarks
with their segments, and the same cells as `facepetsc landmarks --csv`), the
model and solver summary (mesh, free region, steps, solver, the PETSc
options one per row, times) with warnings, and with `--reference other.h5`
(e.g. the volumetric result) the comparison table. Pictures are PNGs
embedded as data: URIs; no file outside the HTML is needed. Files are named
by their base names only and nothing from the scan's headers is read: the
patient is not named unless `case_label` says so.
"""
import base64
import contextlib
import datetime
import html
import json
import logging
import os
import tempfile

import numpy as np

from facepetsc.log import get_logger
from facepetsc.results import ResultFile, step_name
from facepetsc.schema import atomic_write_text

from . import compare
from . import landmarks as lm
from .plan_terms import describe_plan, plan_title, vector_text
from .step import read_result

log = get_logger(__name__)

CSS = """
body { font-family: sans-serif; margin: 24px; color: #222; max-width: 1400px; }
h1 { font-size: 22px; } h2 { font-size: 17px; border-bottom: 1px solid #ccc; margin-top: 28px; }
table { border-collapse: collapse; font-size: 12px; margin: 8px 0; }
th, td { border: 1px solid #bbb; padding: 2px 6px; text-align: right; white-space: nowrap; }
th { background: #eee; } td.text, th.text { text-align: left; }
img { max-width: 100%; border: 1px solid #ddd; margin: 4px 0; }
.warn { color: #a04000; } .small { font-size: 12px; color: #555; }
td.wrap { white-space: normal; overflow-wrap: anywhere; max-width: 60em; }
.note { font-size: 13px; background: #f6f6f0; border-left: 3px solid #b0a060; padding: 6px 10px; max-width: 70em; }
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


def run_summary(res, result):
    """The model and solver facts of a result (dict) and its warnings (list): res the open
    ResultFile (every step's attributes), result its loaded step (step.Result)."""
    warnings = []
    attrs = res.attrs
    free = result.free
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
        # file names only: a folder may be named after the patient
        "file": os.path.basename(result.path), "model kind": res.model_kind,
        "model file": os.path.basename(str(_attr(attrs, "model_path", _attr(attrs, "model", "")))),
        "coordinate frame": _attr(attrs, "coordinate_frame", "CT-index-mm (assumed: attribute absent)"),
        "mesh": f"{res.nv} vertices, {len(res.triangles)} triangles",
        "free region": (f"{int(free.sum())} of {res.nv} vertices ({100.0 * free.mean():.1f} %)"
                        if free is not None else "not stored"),
        "element": _attr(attrs, "element", "-"), "spring model": _attr(attrs, "spring_model", "-"),
        "ranks": _attr(attrs, "ranks", "-"),
        "PETSc options": "below",
        "steps": (f"{len(res.steps)} written of {_attr(attrs, 'steps', len(res.steps))} planned; "
                  f"shown: step {result.step}"),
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


def _table(table_id, header, rows, text_cols=(0,), wrap_cols=()):
    def cls(i):
        return " ".join(c for c, on in (("text", i in text_cols), ("wrap", i in wrap_cols)) if on)
    out = [f'<table id="{table_id}"><thead><tr>']
    out += [f'<th class="{cls(i)}">{html.escape(str(h))}</th>' for i, h in enumerate(header)]
    out.append("</tr></thead><tbody>")
    for row in rows:
        out.append("<tr>" + "".join(f'<td class="{cls(i)}">{html.escape(str(c))}</td>'
                                    for i, c in enumerate(row)) + "</tr>")
    out.append("</tbody></table>")
    return "".join(out)


# What the figures are worth: the surface model's distance from the volumetric reference on
# the shipped CT's plans (docs/surgery.md, "Calibration against the volumetric reference",
# the calibrated default; the reference's own spread: docs/surgery.md, "What it says").
ACCURACY = {"lower_mm": 0.75, "upper_mm": 0.50, "reference_spread": "0.2-0.6 mm"}


def accuracy_text(model_kind, spring_model):
    """The line saying what the report's figures are (a model's prediction, its stated accuracy)."""
    a = ACCURACY
    text = ("These figures are a computer model's prediction of the face after the planned bone moves, "
            "not a guarantee of the outcome. ")
    if model_kind == "volume":
        return text + (f"This result is facepetsc's volumetric reference itself (linear elasticity on the CT's "
                       f"voxels): its own voxel size, Poisson ratio and stiffness map move the skin by "
                       f"{a['reference_spread']} RMS (docs/surgery.md), and it has not been compared with "
                       f"post-operative scans.")
    text += (f"Stated accuracy: with its calibrated tissue springs the surface model is {a['lower_mm']:.2f} mm "
             f"RMS over the free skin from facepetsc's volumetric reference on the shipped head CT's 8 mm "
             f"lower-jaw advance and {a['upper_mm']:.2f} mm on its 5 mm upper-jaw advance (docs/surgery.md, "
             f"\"Calibration against the volumetric reference\"); the reference is itself a model (its "
             f"settings move the skin by {a['reference_spread']} RMS) and neither has been compared with "
             f"post-operative scans. Other plans and patients have no measured accuracy.")
    if spring_model and spring_model != "tissue":
        text += (f" This result uses the {spring_model!r} spring model, not the calibrated 'tissue' one the "
                 f"figures are for (docs/surgery.md measures it further from the reference).")
    return text


def petsc_option_rows(value):
    """(option, value) rows of a result's `petsc_options` attribute (JSON object, or an options string)."""
    v = _json_attr(value)
    if isinstance(v, dict):
        return [(f"-{k}" if not str(k).startswith("-") else str(k), "" if x is None else str(x))
                for k, x in sorted(v.items())]
    rows = []
    for token in str(v or "").split():
        if token.startswith("-") and not _is_number(token):
            rows.append([token, ""])
        elif rows:
            rows[-1][1] = (rows[-1][1] + " " + token).strip()
        else:
            rows.append(["", token])
    return [tuple(r) for r in rows] or [("(defaults)", "")]


def _is_number(text):
    try:
        float(text)
    except ValueError:
        return False
    return True


@contextlib.contextmanager
def _muted(name):
    """The logger `name` at warnings only for a while (the report's pictures go to a temporary folder)."""
    logger = logging.getLogger(name)
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(level)


def _plan_html(plan_text, frame, frame_name=""):
    """The plan section: its description, each segment's move in the patient's terms with the plan
    file's vector beside it, how the directions are meant, and the plan file."""
    title, description = plan_title(plan_text)
    ant, sup, lat = frame
    moves = describe_plan(plan_text, frame)
    out = ["<h2>Plan</h2>"]
    if description:
        out.append(f'<p class="small">{html.escape(description)}</p>')
    out.append('<ul id="plan_moves">' + "".join(
        f'<li><b>{html.escape(name)}</b>: {html.escape(", ".join(terms))} '
        f'<span class="small">(as written in the plan: {html.escape(raw)})</span></li>' for name, terms, raw in moves)
        + ("" if moves else "<li>no segment moves (or the plan text is not readable)</li>") + "</ul>")
    out.append(f'<p class="small">Directions in the patient\'s frame stored with the result '
               f'({html.escape(frame_name or "its anterior/superior")}): anterior '
               f'{vector_text(ant)}, superior {vector_text(sup)}, the patient\'s right = anterior × superior '
               f'{vector_text(lat)} '
               '(file coordinates). Rotations in profile are as the profile pictures show the face: seen from '
               'the patient\'s right, the face to the right (counter-clockwise: what lies in front of the '
               'centre moves up, what lies below it forward).</p>')
    out.append(f"<details><summary>plan file</summary><pre>{html.escape(str(plan_text))}</pre></details>")
    return out



BONE_COLUMNS = ("bone landmark", "of", "segment", "before x, y, z mm", "after x, y, z mm", "forward mm", "|d| mm",
                "note")


def bone_landmark_rows(rows):
    """The report's bone landmark table: each located bone landmark, its segment, before and after."""
    return [(name, soft, seg, lm._xyz(p0), lm._xyz(p1), lm.fmt(row["bone_d_anterior"]), lm.fmt(row["bone_d_norm"]),
             row.get("bone_note", "")) for name, soft, seg, p0, p1, row in lm.bone_rows(rows)]


def build_report(path, out, reference=None, step=None, pictures=True, size=(1500, 1000), case_label=None):
    """Write the HTML report (atomically); returns its path. size: of the prediction picture;
    case_label: an optional label shown in the title (nothing names the patient otherwise).

    The result is opened once: its step is loaded once (step.Result, the landmarks computed
    once) and handed to every picture and table; each picture is drawn once."""
    with ResultFile(path) as res:
        result = read_result(res, step, skull=None)
        rows, lm_info = result.landmarks
        info, steps, warnings = run_summary(res, result)
        for row in rows:
            if row["status"] != "ok":
                warnings.append(f"{row['label']}: {row['status']}")
            if "bone_note" in row:
                warnings.append(f"{lm.LABELS[row['bone_source']]}: {row['bone_note']}")
        plan_name, _ = plan_title(result.plan)
        label = str(case_label).strip() if case_label else ""
        parts = _title_html(label, plan_name, info, lm_info["step"], _attr(result.attrs, "spring_model", ""))
        parts += _plan_html(result.plan, result.move_frame, lm_info.get("move_frame_name", ""))
        comparison = compare.compare_results(result, reference) if reference is not None else None
        if pictures:
            parts += _pictures_html(res, result, comparison, reference, size, warnings)
    parts += _landmarks_html(rows, lm_info)
    if comparison is not None:
        parts += _comparison_html(comparison)
    parts += _summary_html(info, petsc_option_rows(result.attrs.get("petsc_options", "")), steps, warnings)
    doc = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
           f"<title>facepetsc report: {html.escape(label + ' · ' if label else '')}{html.escape(plan_name)}</title>"
           f"<style>{CSS}</style></head><body>" + "\n".join(parts) + "</body></html>\n")
    atomic_write_text(out, doc)
    log.info("wrote %s", out)
    return out


def _title_html(label, plan_name, info, step, spring_model):
    """The heading (case label, plan), the file and step line, and what the figures are worth."""
    heading = (f'<span id="case_label">{html.escape(label)}</span> · ' if label else "")
    return [f"<h1>{heading}Predicted face: {html.escape(plan_name)}</h1>",
            f'<p class="small">{html.escape(os.path.basename(info["file"]))}, step {step}; report made '
            f'{datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}</p>',
            f'<p id="accuracy" class="note">{html.escape(accuracy_text(info["model kind"], spring_model))}</p>']


def _pictures_html(res, result, comparison, reference, size, warnings):
    """The pictures section, each picture drawn once into a temporary folder and embedded: the
    prediction (with the bone row when there is bone or attachment points to draw; the profile plot
    not beside it: it has its own picture), the profile, the volume slice of a volumetric result
    (a missing one adds a warning), the difference from the reference."""
    from .profile import profile_picture, volume_slice_picture
    from .render import render_result
    parts = ["<h2>Pictures</h2>"]
    with tempfile.TemporaryDirectory() as tmp, _muted("facepetsc.outputs.render"):
        png = os.path.join(tmp, "prediction.png")
        skull = result.bone is not None or result.attach is not None
        render_result(result, png, size=size, skull=skull, profile=False)
        parts.append(_img(png, "before, after and the signed distance after - before (mm, + = forward/outward)"))
        png = os.path.join(tmp, "profile.png")
        note = profile_picture(result, png, size=(int(0.47 * size[0]), int(0.9 * size[1])))
        parts.append(_img(png, "mid-sagittal profile, landmarks and their movement (mm, along the face direction)"
                          + (f"; {note}" if note else "")))
        if result.model_kind == "volume":
            png = os.path.join(tmp, "slice.png")
            # /volume holds the last step: the slice is drawn with the last step's skin and landmarks
            last = result if result.step == res.steps[-1] else read_result(res)
            reason = volume_slice_picture(last, png, size=(int(0.53 * size[0]), int(0.9 * size[1])), volume=res.h5)
            if reason is None:
                parts.append(_img(png, "volumetric model: forward tissue displacement through the "
                                       "mid-sagittal plane (mm, last step)"))
            else:
                warnings.append(f"no volume slice picture: {reason}")
        band = _band_of(result)
        if band is not None:
            from .render import render_band
            png = os.path.join(tmp, "band.png")
            render_band(result, png, size=(size[0], int(0.55 * size[1])))
            parts.append(_img(png, f"prediction band: radius_90 (mm), within which 90 % of the "
                                   f"{band['members_count']} ensemble members lie (docs/planning.md)"))
        if comparison is not None:
            png = os.path.join(tmp, "difference.png")
            compare.render_difference(comparison, png, size=(size[0], int(0.47 * size[1])))
            parts.append(_img(png, f"|d - d_reference| against {os.path.basename(os.fspath(reference))}"))
    return parts


def _landmarks_html(rows, lm_info):
    """The landmark tables: the short one, the bone landmarks, and all the CSV's columns."""
    parts = ["<h2>Landmarks</h2>"]
    parts.append(f'<p class="small">mm; d_anterior, d_superior, d_lateral: the movement along the anterior, '
                 f'superior and the patient\'s right of {html.escape(lm_info.get("move_frame_name", "the file"))}; '
                 f'bone movement from {html.escape(lm_info["bone_source"])}; ratio = soft / bone movement along that '
                 f'anterior, undefined when the bone moved less than {lm.MIN_BONE_MOVE_MM:g} mm. '
                 f'Definitions: docs/outputs.md.</p>')
    parts.append(_table("landmark_summary", SUMMARY_COLUMNS, summary_rows(rows), text_cols=(0, 6)))
    band = _band_of(lm_info["path"])
    if band is not None:
        parts.append(f'<p class="small">The prediction band ({band["members_count"]} members over the unknown '
                     'parameters, docs/planning.md): 5th to 95th percentile of each landmark\'s movement.</p>')
        parts.append(_table("landmark_band", BAND_COLUMNS, band_interval_rows(rows, lm_info, band),
                            text_cols=(0, 2, 3)))
    bone = bone_landmark_rows(rows)
    if bone:
        parts.append('<p class="small">Bone landmarks (on the bone surface before surgery, the file\'s '
                     'coordinates in mm): each moves with the plan segment that carries it.</p>')
        parts.append(_table("bone_landmarks", BONE_COLUMNS, bone, text_cols=(0, 1, 2, 7), wrap_cols=(7,)))
    parts.append('<p class="small">The chin-throat contour on the mid-sagittal profile (the cervical point C: '
                 'the innermost point between the submental skin and the neck; docs/outputs.md).</p>')
    parts.append(_table("neck_measures", MEASURE_COLUMNS, [(label, lm.fmt(b), lm.fmt(a), lm.fmt(c), unit, note)
                                                           for label, unit, b, a, c, note in lm.measure_rows(rows)],
                        text_cols=(0, 4, 5)))
    text_cols = tuple(lm.CSV_COLUMNS.index(c) for c in lm.TEXT_COLUMNS)
    parts.append('<details><summary>all columns (the CSV: positions before and after, every component)'
                 '</summary><div style="overflow-x:auto">'
                 + _table("landmarks", lm.CSV_COLUMNS, lm.table_cells(rows), text_cols) + "</div></details>")
    return parts


def _comparison_html(comparison):
    """The comparison with the reference: which it is, and |d - d_reference| by region."""
    ref = comparison["b"]
    return ["<h2>Comparison with the reference</h2>",
            f'<p class="small">reference: {html.escape(os.path.basename(ref["path"]))} '
            f'({html.escape(ref["model"])}, step {ref["step"]}{html.escape(compare.settings_text(ref))}); '
            f'|d - d_reference| over the free skin and per region (regions from the landmarks). '
            f'The volumetric reference has its own uncertainty: its voxel size, where its region is '
            f'cut, Poisson ratio and stiffness map each move the skin by 0.2-0.6 mm RMS.</p>',
            _table("comparison", compare.COLUMNS, compare.comparison_rows(comparison))]


def _summary_html(info, petsc, steps, warnings):
    """The model and solver summary, the PETSc options one per row, the steps, the warnings."""
    return ["<h2>Model and solver</h2>",
            _table("summary", ("item", "value"), list(info.items()), text_cols=(0, 1)),
            '<p class="small">PETSc options in effect (defaults included), one per line:</p>',
            _table("petsc_options", ("option", "value"), petsc, text_cols=(0, 1), wrap_cols=(1,)),
            _table("steps", ("step", "fraction", "max |d| mm", "assemble s", "solve s", "KSP its", "KSP reason"),
                   [(s["step"], s["fraction"], f"{s['max_mm']:.3f}", _num(s["assemble_s"]), _num(s["solve_s"]),
                     s["ksp"], s["reason"]) for s in steps], text_cols=(6,)),
            "<h2>Warnings</h2>",
            "<ul>" + "".join(f'<li class="warn">{html.escape(w)}</li>' for w in warnings) + "</ul>"
            if warnings else "<p>none</p>"]


MEASURE_COLUMNS = ("measure", "before", "after", "change", "unit", "note")
SUMMARY_COLUMNS = ("landmark", "forward mm", "up mm", "|d| mm", "bone forward mm", "soft/bone", "note")
BAND_COLUMNS = ("landmark", "forward mm", "forward, band 5-95 %", "|d|, band 5-95 %")


def _band_of(source):
    """The result's /band (render.read_band), or None."""
    from .render import read_band
    return read_band(source.path if hasattr(source, "path") else source)


def interval_text(lo, hi):
    """An interval as the tables write it: '7.6–8.0 mm'."""
    return f"{lo:.1f}–{hi:.1f} mm"


def band_interval_rows(rows, lm_info, band):
    """Per located landmark: its forward movement and the band's 5-95 % intervals of its forward
    movement and of |d| (the members' displacement at the landmark's vertices and weights)."""
    ant = lm_info.get("move_frame", lm_info["frame"])[0]
    prof, members = lm_info["profile"], np.asarray(band["members"], float)
    out = []
    for row in rows:
        idx, _ = lm_info["found"][row["landmark"]]
        if idx is None or row["status"] != "ok":
            continue
        d = np.einsum("k,mkc->mc", prof.weights[idx], members[:, prof.verts[idx], :])
        fwd, norm = d @ ant, np.linalg.norm(d, axis=1)
        out.append((row["label"], lm.fmt(row["d_anterior"]), interval_text(*np.percentile(fwd, [5, 95])),
                    interval_text(*np.percentile(norm, [5, 95]))))
    return out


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
