"""The bone landmarks a model holds (preprocess/bone_landmarks.py): the table and CSV of
`facepetsc landmarks --bone MODEL`, each landmark also in the clinical frame
(mm from its origin along anterior, superior, left; docs/landmarks.md)."""
import csv
import io
import os

import numpy as np

from facepetsc.errors import InputError
from facepetsc.schema import MODEL_FORMAT, check_format, clinical_frame, open_h5

COLUMNS = ("landmark", "status", "confidence", "x", "y", "z", "anterior", "superior", "left")


def _text(v):
    return v.decode() if isinstance(v, bytes) else str(v)


def model_bone_landmarks(path):
    """(rows, frame): one dict per bone landmark of a model file, and its clinical frame
    (origin, anterior, superior, left, source)."""
    with open_h5(path) as h5:
        check_format(h5, MODEL_FORMAT, path)
        if "landmarks/bone_names" not in h5:
            raise InputError(f"{path}: the model holds no bone landmarks (preprocessed before they existed: "
                             f"run facepetsc preprocess again)")
        names = [_text(n) for n in h5["landmarks/bone_names"][()]]
        pos = np.asarray(h5["landmarks/bone_positions"][()], float)
        conf = np.asarray(h5["landmarks/bone_confidence"][()], float)
        status = [_text(s) for s in h5["landmarks/bone_status"][()]]
        frame = clinical_frame(h5.attrs)
    origin, ant, sup, left, _ = frame
    rows = []
    for name, p, c, st in zip(names, pos, conf, status):
        row = {"landmark": name, "status": st, "confidence": float(c)}
        if np.all(np.isfinite(p)):
            d = p - origin
            row.update(x=float(p[0]), y=float(p[1]), z=float(p[2]), anterior=float(d @ ant),
                       superior=float(d @ sup), left=float(d @ left))
        rows.append(row)
    return rows, frame


def _cell(row, col):
    v = row.get(col)
    if v is None:
        return ""
    return f"{v:z.2f}" if isinstance(v, float) else str(v)


def csv_text(rows):
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    w.writerows([[_cell(r, c) for c in COLUMNS] for r in rows])
    return buf.getvalue()


def text_table(rows, frame):
    origin, ant, sup, left, source = frame
    fmt = "  {:<20}{:>6}{:>9}{:>9}{:>9}{:>10}{:>10}{:>9}  {}"
    lines = [f"bone landmarks (mm; x y z in the model's coordinates; anterior, superior, left in the clinical "
             f"frame from {source}, origin ({', '.join(f'{v:z.1f}' for v in origin)})):",
             fmt.format("landmark", "conf", "x", "y", "z", "anterior", "superior", "left", "")]
    for r in rows:
        if r["status"] != "ok":
            lines.append(fmt.format(r["landmark"], "", "", "", "", "", "", "", r["status"]))
        else:
            lines.append(fmt.format(r["landmark"], f"{r['confidence']:.2f}", *(_cell(r, c) for c in COLUMNS[3:]), ""))
    return "\n".join(lines)


def landmark_picture(path, out, dpi=100):
    """The model's bone landmarks labelled (name and confidence) on its skull, profile and frontal views
    (outputs/plan_show.py's drawing, no segment): a PNG."""
    from facepetsc.schema import read_model

    from .plan_show import PlanPicture, draw_plan
    rows, frame = model_bone_landmarks(path)
    model = read_model(path)
    if "bone/vertices" not in model:
        raise InputError(f"{path}: the model holds no bone surface")
    # each labelled with its name and confidence (docs/landmarks.md)
    marks = {f"{r['landmark']} {r['confidence']:.2f}": np.array([r["x"], r["y"], r["z"]]) for r in rows if "x" in r}
    vertices = np.asarray(model["bone/vertices"], float)
    missing = [r["landmark"] for r in rows if "x" not in r]
    title = f"bone landmarks of {os.path.basename(str(path))} (clinical frame: {frame[4]})" + (
        f"\nnot found: {', '.join(missing)}" if missing else "")
    draw_plan(PlanPicture(vertices, np.full(len(vertices), -1), frame[:4], [], marks, title), out, dpi=dpi)
