"""`facepetsc studio BASIS --out studio.html`: an interactive planner in one offline HTML
file (docs/planning.md, "studio").

The page holds the skin (its initial C1 values and the basis's skin responses of the
free vertices), the skull's display mesh (the bone surface decimated, each vertex with
its segment) and plotly.js (embedded from the plotly package, so the file opens from
disk with no network). Per segment six controls in the patient's terms move it about
its pivot (the basis centre): advance (along anterior), up (superior), shift (lateral),
in mm; pitch (about the lateral axis), yaw (superior), roll (anterior), in degrees, in
the patient's clinical frame when the basis stores one (outputs/landmarks.py
`movement_frame`; else the file's anterior/superior). The
move is M = T(t) R, R = R_lat(pitch) R_sup(yaw) R_ant(roll) about the pivot
(`control_matrix`, the same in the page), and the skin is a_init's values + sum c phi
with c the basis coefficients of M (solvers/surface/basis.py); the colour is the
signed distance along the initial skin's normal, d . n (mm), and the landmark table
follows the skin (a landmark is fixed weights of mesh vertices, outputs/landmarks.py).

This module takes plain arrays (the CLI reads the basis): outputs/ does not import the
solvers.
"""
from __future__ import annotations

import base64
import html
import json
import math
import re

import numpy as np

from facepetsc import mesh as meshlib
from facepetsc.errors import InputError
from facepetsc.schema import atomic_write_text

from . import landmarks as lm

__all__ = ["landmark_points", "control_matrix", "CONTROLS", "write_studio", "studio_html"]

# (control, unit, range): the sliders' order and span
CONTROLS = (("advance", "mm", 15.0), ("up", "mm", 15.0), ("shift", "mm", 10.0),
            ("pitch", "deg", 20.0), ("yaw", "deg", 20.0), ("roll", "deg", 20.0))


def landmark_points(skin0, triangles, attrs):
    """{name: (vertices (4,), weights (4,))} of the soft-tissue landmarks found on the
    initial skin, each under its abbreviation (Pog', B', Li, Ls, Sn, Sto, Prn, Me') and its
    CSV name (soft_pogonion ...); those not found are left out."""
    frame = lm.anatomical_frame(attrs)
    prof = lm.mid_sagittal_profile(np.asarray(skin0, float), np.asarray(triangles), frame)
    found = lm.soft_landmarks(prof)
    out = {}
    for name, (idx, _) in found.items():
        if idx is None:
            continue
        entry = (np.asarray(prof.verts[idx]), np.asarray(prof.weights[idx], float))
        out[name] = entry
        abbr = re.search(r"\(([^)]+)\)\s*$", lm.LABELS[name])
        if abbr:
            out[abbr.group(1)] = entry
    return out


def _rotation(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = math.radians(deg)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(t) * k + (1 - math.cos(t)) * (k @ k)


def control_matrix(values, frame, pivot):
    """4x4 move of a segment from its controls {advance, up, shift (mm), pitch, yaw, roll
    (deg)} in `frame` (anterior, superior, lateral = anterior x superior: the studio passes
    landmarks.movement_frame, the clinical frame when the basis has one), about `pivot`."""
    ant, sup, lat = (np.asarray(v, float) for v in frame)
    v = {name: float(values.get(name, 0.0)) for name, _, _ in CONTROLS}
    R = _rotation(lat, v["pitch"]) @ _rotation(sup, v["yaw"]) @ _rotation(ant, v["roll"])
    t = v["advance"] * ant + v["up"] * sup + v["shift"] * lat
    m = np.eye(4)
    m[:3, :3] = R
    m[:3, 3] = pivot - R @ pivot + t
    return m


def _b64(array, dtype):
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode("ascii")


def _display_skull(bone, names, segment_index, faces):
    """The bone surface decimated to about `faces` triangles (VTK's quadric decimation),
    each display vertex carrying the basis segment of its nearest bone vertex (-1 fixed)."""
    if not bone or "bone/vertices" not in bone or len(bone["bone/triangles"]) == 0:
        return None
    import pyvista as pv
    from scipy.spatial import cKDTree
    v = np.asarray(bone["bone/vertices"], float)
    t = np.asarray(bone["bone/triangles"], np.int64)
    seg = np.asarray(bone.get("bone/segment", np.full(len(v), -1)), np.int64)
    to_basis = {int(p): i for i, p in enumerate(segment_index)}
    seg = np.array([to_basis.get(int(s), -1) for s in seg], np.int64)
    if len(t) > faces:
        poly = pv.PolyData(v, np.hstack([np.full((len(t), 1), 3), t]).ravel())
        dec = poly.decimate(1.0 - faces / len(t))
        dv = np.asarray(dec.points, float)
        dt = np.asarray(dec.faces).reshape(-1, 4)[:, 1:]
        _, near = cKDTree(v).query(dv)
        v, t, seg = dv, dt, seg[near]
    return {"vertices": v, "triangles": t, "segment": seg}


def studio_html(arrays, points, skull_faces=8000, title="facepetsc studio"):
    """The page's text. arrays: names, centers (nseg, 3), skin_basis (nseg, 12, nv, 3),
    skin_init (nv, 3) a_init's values, skin0 (nv, 3), triangles, free (nv,), bone (dict),
    attrs (the frame); points: landmark_points."""
    from plotly.offline import get_plotlyjs
    names = list(arrays["names"])
    if not names:
        raise InputError("studio: the basis has no segments")
    frame = lm.movement_frame(arrays["attrs"])           # the controls: the clinical frame when stored
    skin_init = np.asarray(arrays["skin_init"], float)
    skin0 = np.asarray(arrays["skin0"], float)
    tris = np.asarray(arrays["triangles"], np.int64)
    free = np.flatnonzero(np.asarray(arrays["free"]).astype(bool))
    phi = np.asarray(arrays["skin_basis"], float)[:, :, free, :]      # (nseg, 12, nfree, 3)
    normals = meshlib.vertex_normals(skin0, tris)
    # the landmarks: abbreviations only, in the order of the table
    table = []
    for name in lm.SOFT_LANDMARKS:
        if name in points:
            abbr = re.search(r"\(([^)]+)\)\s*$", lm.LABELS[name]).group(1)
            verts, w = points[name]
            table.append({"name": abbr, "label": lm.LABELS[name], "vertices": [int(i) for i in verts],
                          "weights": [float(x) for x in w],
                          "before": [float(x) for x in np.asarray(w) @ skin0[np.asarray(verts)]]})
    skull = _display_skull(arrays.get("bone"), names, arrays.get("segment_index", range(len(names))), skull_faces)
    data = {
        "names": names, "centers": np.asarray(arrays["centers"], float).tolist(),
        "frame": [list(map(float, v)) for v in frame], "controls": [list(c) for c in CONTROLS],
        "nv": len(skin_init), "free": _b64(free, np.int32), "nfree": len(free),
        "init": _b64(skin_init, np.float64), "tris": _b64(tris, np.int32), "normals": _b64(normals, np.float64),
        "phi": _b64(phi, np.float32), "landmarks": table,
        "skull": None if skull is None else {"vertices": _b64(skull["vertices"], np.float64),
                                             "triangles": _b64(skull["triangles"], np.int32),
                                             "segment": _b64(skull["segment"], np.int32),
                                             "nv": len(skull["vertices"])},
    }
    return (_TEMPLATE.replace("{{TITLE}}", html.escape(title)).replace("{{PLOTLY}}", get_plotlyjs())
            .replace("{{DATA}}", json.dumps(data)).replace("{{APP}}", _APP))


def write_studio(path, arrays, points, skull_faces=8000):
    """studio.html, written atomically; returns its size in bytes."""
    text = studio_html(arrays, points, skull_faces)
    atomic_write_text(path, text)
    return len(text.encode("utf-8"))


_TEMPLATE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{{TITLE}}</title>
<style>
body { font-family: sans-serif; margin: 0; display: flex; height: 100vh; }
#side { width: 360px; overflow-y: auto; padding: 8px; box-sizing: border-box; border-right: 1px solid #ccc; }
#view { flex: 1; }
fieldset { margin-bottom: 8px; } label { display: flex; align-items: center; font-size: 13px; }
label span.n { width: 60px; } label input[type=range] { flex: 1; } label span.v { width: 64px; text-align: right; }
table { border-collapse: collapse; font-size: 12px; } td, th { border: 1px solid #ccc; padding: 2px 4px; }
td.num { text-align: right; }
</style>
<script>{{PLOTLY}}</script>
</head><body>
<div id="side"><h3>{{TITLE}}</h3>
<p style="font-size:12px">Moves about each segment's pivot in the patient's frame; the face follows the
response basis (the surface model, linear: exact for one-step plans). Colour: signed distance along the
skin's normal, mm.</p>
<div id="controls"></div>
<table id="landmarks"><thead><tr><th>landmark</th><th>ant</th><th>sup</th><th>lat</th><th>|d| mm</th></tr>
</thead><tbody></tbody></table>
<p id="timing" style="font-size:11px"></p>
</div>
<div id="view"></div>
<script>const STUDIO_DATA = {{DATA}};</script>
<script>{{APP}}</script>
</body></html>
"""

_APP = r"""
(function () {
const D = STUDIO_DATA;
function decode(b64, Type) {
  const bin = atob(b64), n = bin.length, buf = new ArrayBuffer(n), u8 = new Uint8Array(buf);
  for (let i = 0; i < n; i++) u8[i] = bin.charCodeAt(i);
  return new Type(buf);
}
const nv = D.nv, nseg = D.names.length, free = decode(D.free, Int32Array), nfree = D.nfree;
const init = decode(D.init, Float64Array), tris = decode(D.tris, Int32Array), normals = decode(D.normals, Float64Array);
const phi = decode(D.phi, Float32Array);  // (nseg, 12, nfree, 3)
const [ANT, SUP, LAT] = D.frame;
const values = D.names.map(() => Object.fromEntries(D.controls.map(c => [c[0], 0])));
const X = new Float64Array(nv), Y = new Float64Array(nv), Z = new Float64Array(nv), C = new Float64Array(nv);
const I = [], J = [], K = [];
for (let t = 0; t < tris.length; t += 3) { I.push(tris[t]); J.push(tris[t + 1]); K.push(tris[t + 2]); }

function rot(axis, deg) {
  const t = deg * Math.PI / 180, s = Math.sin(t), c = 1 - Math.cos(t);
  const n = Math.hypot(axis[0], axis[1], axis[2]), a = axis.map(v => v / n);
  const k = [[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]];
  const R = [[1, 0, 0], [0, 1, 0], [0, 0, 1]];
  for (let i = 0; i < 3; i++) for (let j = 0; j < 3; j++) {
    let kk = 0; for (let m = 0; m < 3; m++) kk += k[i][m] * k[m][j];
    R[i][j] += s * k[i][j] + c * kk;
  }
  return R;
}
function mul(A, B) {
  const R = [[0, 0, 0], [0, 0, 0], [0, 0, 0]];
  for (let i = 0; i < 3; i++) for (let j = 0; j < 3; j++) for (let m = 0; m < 3; m++) R[i][j] += A[i][m] * B[m][j];
  return R;
}
// the same move as outputs/studio.py control_matrix: R = R_lat(pitch) R_sup(yaw) R_ant(roll) about the pivot, then t
function move(s) {
  const v = values[s], p = D.centers[s];
  const R = mul(mul(rot(LAT, v.pitch), rot(SUP, v.yaw)), rot(ANT, v.roll));
  const t = [0, 1, 2].map(i => v.advance * ANT[i] + v.up * SUP[i] + v.shift * LAT[i]);
  const off = [0, 1, 2].map(i => p[i] - (R[i][0] * p[0] + R[i][1] * p[1] + R[i][2] * p[2]) + t[i]);
  return {R, t: off};
}
// basis coefficients: E = R - I row by row, t' = t + E c
function coefficients() {
  const c = new Float64Array(nseg * 12);
  for (let s = 0; s < nseg; s++) {
    const {R, t} = move(s), p = D.centers[s];
    for (let i = 0; i < 3; i++) {
      let ec = 0;
      for (let j = 0; j < 3; j++) { const e = R[i][j] - (i === j ? 1 : 0); c[s * 12 + 3 * i + j] = e; ec += e * p[j]; }
      c[s * 12 + 9 + i] = t[i] + ec;
    }
  }
  return c;
}
function evaluate() {
  const c = coefficients();
  for (let v = 0; v < nv; v++) { X[v] = init[3 * v]; Y[v] = init[3 * v + 1]; Z[v] = init[3 * v + 2]; C[v] = 0; }
  const d = new Float64Array(3 * nfree);
  for (let k = 0; k < nseg * 12; k++) {
    const ck = c[k]; if (ck === 0) continue;
    const base = k * nfree * 3;
    for (let q = 0; q < 3 * nfree; q++) d[q] += ck * phi[base + q];
  }
  for (let f = 0; f < nfree; f++) {
    const v = free[f];
    X[v] += d[3 * f]; Y[v] += d[3 * f + 1]; Z[v] += d[3 * f + 2];
    C[v] = d[3 * f] * normals[3 * v] + d[3 * f + 1] * normals[3 * v + 1] + d[3 * f + 2] * normals[3 * v + 2];
  }
}
let skull = null;
if (D.skull) {
  const sv = decode(D.skull.vertices, Float64Array), st = decode(D.skull.triangles, Int32Array);
  const sg = decode(D.skull.segment, Int32Array);
  skull = {v: sv, seg: sg, n: D.skull.nv, X: new Float64Array(D.skull.nv), Y: new Float64Array(D.skull.nv),
           Z: new Float64Array(D.skull.nv), I: [], J: [], K: []};
  for (let t = 0; t < st.length; t += 3) { skull.I.push(st[t]); skull.J.push(st[t + 1]); skull.K.push(st[t + 2]); }
}
function moveSkull() {
  if (!skull) return;
  const M = D.names.map((_, s) => move(s));
  for (let v = 0; v < skull.n; v++) {
    const x = skull.v[3 * v], y = skull.v[3 * v + 1], z = skull.v[3 * v + 2], s = skull.seg[v];
    if (s < 0) { skull.X[v] = x; skull.Y[v] = y; skull.Z[v] = z; continue; }
    const {R, t} = M[s];
    skull.X[v] = R[0][0] * x + R[0][1] * y + R[0][2] * z + t[0];
    skull.Y[v] = R[1][0] * x + R[1][1] * y + R[1][2] * z + t[1];
    skull.Z[v] = R[2][0] * x + R[2][1] * y + R[2][2] * z + t[2];
  }
}
function landmarkRows() {
  return D.landmarks.map(l => {
    const p = [0, 0, 0];
    l.vertices.forEach((v, i) => {
      p[0] += l.weights[i] * X[v]; p[1] += l.weights[i] * Y[v]; p[2] += l.weights[i] * Z[v];
    });
    const d = p.map((x, i) => x - l.before[i]);
    const dot = a => d[0] * a[0] + d[1] * a[1] + d[2] * a[2];
    return {name: l.name, d, ant: dot(ANT), sup: dot(SUP), lat: dot(LAT), norm: Math.hypot(d[0], d[1], d[2])};
  });
}
function drawTable() {
  const body = document.querySelector('#landmarks tbody');
  body.innerHTML = landmarkRows().map(r => `<tr><td>${r.name}</td><td class="num">${r.ant.toFixed(2)}</td>` +
    `<td class="num">${r.sup.toFixed(2)}</td><td class="num">${r.lat.toFixed(2)}</td>` +
    `<td class="num">${r.norm.toFixed(2)}</td></tr>`).join('');
}
const view = document.getElementById('view');
const traces = [{type: 'mesh3d', x: X, y: Y, z: Z, i: I, j: J, k: K, intensity: C, intensitymode: 'vertex',
                 colorscale: 'RdBu', reversescale: true, cmin: -8, cmax: 8, name: 'skin', flatshading: false,
                 colorbar: {title: {text: 'mm'}}, lighting: {ambient: 0.6, diffuse: 0.6}}];
if (skull) traces.push({type: 'mesh3d', x: skull.X, y: skull.Y, z: skull.Z, i: skull.I, j: skull.J, k: skull.K,
                        color: '#e8dcc0', opacity: 1.0, name: 'skull', showscale: false});
// the camera in front of the face and to its side, the head upright
const eye = [0, 1, 2].map(i => 1.6 * ANT[i] + 1.2 * LAT[i]);
const layout = {margin: {l: 0, r: 0, t: 0, b: 0}, uirevision: 'keep',
                // orbit: plotly's default turntable keeps +z up, and a CT's superior may be -z
                scene: {aspectmode: 'data', dragmode: 'orbit', camera: {eye: {x: eye[0], y: eye[1], z: eye[2]},
                                                     up: {x: SUP[0], y: SUP[1], z: SUP[2]}}}};
// the axes fixed around everything the controls can reach, so nothing moves out of the box
const pad = 25, span3 = [0, 1, 2].map(c => {
  let lo = Infinity, hi = -Infinity;
  for (let v = 0; v < nv; v++) { lo = Math.min(lo, init[3 * v + c]); hi = Math.max(hi, init[3 * v + c]); }
  return [lo - pad, hi + pad];
});
['xaxis', 'yaxis', 'zaxis'].forEach((ax, i) => { layout.scene[ax] = {range: span3[i], autorange: false}; });
// plotly's own update (Plotly.restyle) recomputes the whole figure (hundreds of ms); the fast path hands
// the new arrays to the scene's mesh objects and redraws the WebGL scene once, as plotly itself does at
// the end of a restyle. Plotly.restyle stays the fallback should the scene's objects not be there.
function fastUpdate(index, x, y, z, intensity) {
  const gd = view, scene = gd._fullLayout && gd._fullLayout.scene && gd._fullLayout.scene._scene;
  const full = gd._fullData && gd._fullData[index];
  if (!scene || !full || !scene.traces[full.uid]) return false;
  full.x = x; full.y = y; full.z = z; gd.data[index].x = x; gd.data[index].y = y; gd.data[index].z = z;
  if (intensity) { full.intensity = intensity; gd.data[index].intensity = intensity; }
  scene.traces[full.uid].update(full);
  return true;
}
function redraw() {
  evaluate(); moveSkull(); drawTable();
  const fast = fastUpdate(0, X, Y, Z, C) && (!skull || fastUpdate(1, skull.X, skull.Y, skull.Z, null));
  if (fast) {
    view._fullLayout.scene._scene.glplot.redraw();
    return Promise.resolve();
  }
  const p = Plotly.restyle(view, {x: [X], y: [Y], z: [Z], intensity: [C]}, [0]);
  return skull ? p.then(() => Plotly.restyle(view, {x: [skull.X], y: [skull.Y], z: [skull.Z]}, [1])) : p;
}
const controls = document.getElementById('controls'), outputs = {};
function onControl(s, c, value) {
  values[s][c] = value;
  const [out, unit] = outputs[`${s}/${c}`];
  out.textContent = `${value.toFixed(1)} ${unit}`;
  return redraw();
}
D.names.forEach((name, s) => {
  const fs = document.createElement('fieldset');
  fs.innerHTML = `<legend>${name}</legend>`;
  D.controls.forEach(([c, unit, span]) => {
    const lab = document.createElement('label');
    lab.innerHTML = `<span class="n">${c}</span><input type="range" min="${-span}" max="${span}" step="0.1" value="0"` +
      ` data-segment="${s}" data-control="${c}"><span class="v">0.0 ${unit}</span>`;
    const input = lab.querySelector('input'), out = lab.querySelector('span.v');
    input.addEventListener('input', () => onControl(s, c, parseFloat(input.value)));
    outputs[`${s}/${c}`] = [out, unit];
    fs.appendChild(lab);
  });
  controls.appendChild(fs);
});
evaluate(); moveSkull(); drawTable();
const ready = Plotly.newPlot(view, traces, layout, {responsive: true});
// the test hook: set a control (as the slider does), read back what the plot holds
window.studio = {
  ready,
  set(segment, control, value) {
    const s = typeof segment === 'number' ? segment : D.names.indexOf(segment);
    const input = controls.querySelector(`input[data-segment="${s}"][data-control="${control}"]`);
    input.value = value;
    return onControl(s, control, value);  // the exact value (a slider would round it to its step)
  },
  // the positions the WebGL mesh draws (its vertex array, in data units: divided by the scene's scale)
  displayed() {
    const scene = view._fullLayout.scene._scene, mesh = scene.traces[view._fullData[0].uid].mesh;
    const s = scene.dataScale, p = mesh.positions;
    return {x: p.map(q => q[0] / s[0]), y: p.map(q => q[1] / s[1]), z: p.map(q => q[2] / s[2])};
  },
  landmarks: landmarkRows,
  ranges() { const sc = view._fullLayout.scene; return [sc.xaxis.range, sc.yaxis.range, sc.zaxis.range]; },
  // input-to-redraw time (ms): set a control, wait for plotly and two animation frames
  async timeRedraw(segment, control, values_, frames) {
    const times = [];
    for (const v of values_) {
      const t0 = performance.now();
      await this.set(segment, control, v);
      view._fullLayout.scene._scene.glplot.gl.finish();   // the GPU (or SwiftShader) has drawn it
      for (let f = 0; f < (frames || 1); f++) await new Promise(r => requestAnimationFrame(r));
      times.push(performance.now() - t0);
    }
    return times;
  },
};
})();
"""
