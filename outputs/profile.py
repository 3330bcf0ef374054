"""The mid-sagittal profile before and after, with the landmarks' movements
and, where the model holds the CT's tissue labels, the body outline of the
scan in the same plane (it shows the chin-throat contour below the mesh).

Axes: anterior to the right, superior up (the file's anatomical frame), mm.
"""
import contextlib
import os

import h5py
import numpy as np

from facepetsc.ct_frame import CTFrame
from facepetsc.schema import open_h5

from .step import as_result

SHORT = {"pronasale": "Prn", "subnasale": "Sn", "labrale_superius": "Ls", "stomion": "Sto",
         "labrale_inferius": "Li", "soft_b_point": "B'", "soft_pogonion": "Pog'", "soft_menton": "Me'",
         "cervical_point": "C"}


def ct_outline(model_path, frame, lateral_origin, a_range, h_range, step_mm=1.0):
    """(A, H, mask) of the scanned body (tissue label > 0) on a grid in the
    mid-sagittal plane, or None with the reason when the model has no labels."""
    if not model_path or not os.path.exists(model_path):
        return None, "no CT outline: the model file is not at hand"
    ant, sup, lat = frame
    with open_h5(model_path) as h5:
        if "tissue/labels" not in h5:
            return None, "no CT outline: the model holds no tissue labels"
        labels = h5["tissue/labels"]
        shape = labels.shape
        ct = CTFrame(h5.attrs.get("spacing_mm", (1.0, 1.0, 1.0)), h5.attrs.get("ct_affine"), h5.attrs.get("origin_mm"))
        A, H = np.meshgrid(np.arange(a_range[0], a_range[1], step_mm), np.arange(h_range[0], h_range[1], step_mm))
        world = A[..., None] * ant + H[..., None] * sup + lateral_origin * lat
        idx = ct.voxel_index(world.reshape(-1, 3))
        inside = np.all((idx >= 0) & (idx < np.array(shape)), axis=1)
        mask = np.zeros(len(idx), bool)
        if inside.any():
            # read the bounding box of the plane's voxels, then pick (h5py reads boxes fast)
            lo, hi = idx[inside].min(axis=0), idx[inside].max(axis=0) + 1
            box = labels[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
            k = idx[inside] - lo
            mask[inside] = box[k[:, 0], k[:, 1], k[:, 2]] > 0
    return (A, H, mask.reshape(A.shape)), None


def outer_contour(mask, seal_px=3):
    """(n, 2) (column, row) indices of the outer boundary of the largest body
    region of a 2-D mask (openings up to ~2 seal_px wide, nostrils and lips,
    closed first so the airways do not show), or None."""
    import cv2
    from scipy import ndimage
    if not mask.any() or mask.all():
        return None
    padded = np.pad(mask, seal_px)
    closed = ndimage.binary_closing(padded, iterations=seal_px)[seal_px:-seal_px, seal_px:-seal_px]
    filled = ndimage.binary_fill_holes(closed | mask).astype(np.uint8)
    contours, _ = cv2.findContours(filled, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    c = max(contours, key=cv2.contourArea)[:, 0, :]
    return np.vstack([c, c[:1]])


def mm_per_point(ax):
    """Data units (mm, equal aspect) per typographic point in the axes as drawn."""
    ax.apply_aspect()
    (x0, y0), (x1, y1) = ax.transData.transform([(0.0, 0.0), (0.0, 1.0)])
    pixels_per_mm = abs(y1 - y0)
    return ax.figure.dpi / 72.0 / max(pixels_per_mm, 1e-9)


def spread_labels(heights, gap):
    """Label heights at least `gap` apart, each as near its own height as that allows
    (the order kept: top to bottom)."""
    heights = np.asarray(heights, float)
    order = np.argsort(-heights)
    want = heights[order]
    # shift so the constraint y_k <= y_(k-1) - gap becomes monotone, project, shift back
    offset = gap * np.arange(len(want))
    y = want + offset
    # isotonic (non-increasing) fit by pooling adjacent violators: the least-squares placement
    blocks = []
    for v in y:
        blocks.append([v, 1])
        while len(blocks) > 1 and blocks[-2][0] / blocks[-2][1] < blocks[-1][0] / blocks[-1][1]:
            v2, n2 = blocks.pop()
            blocks[-1][0] += v2
            blocks[-1][1] += n2
    fitted = np.concatenate([np.full(n, v / n) for v, n in blocks]) - offset
    out = np.empty_like(heights)
    out[order] = fitted
    return out


def draw_profile(ax, rows, info, skin_after, model_path=None, font=8.0):
    """The profile plot into a matplotlib axes; returns a note on the CT outline."""
    prof = info["profile"]
    ant, sup, lat = info["frame"]
    after = prof.points(skin_after)
    pad = 25.0
    a_range = (prof.a.min() - 60.0, prof.a.max() + pad)
    h_range = (prof.h.min() - 60.0, prof.h.max() + pad)
    outline, note = ct_outline(model_path, info["frame"], prof.origin, a_range, h_range)
    if outline is not None:
        A, H, mask = outline
        line = outer_contour(mask)
        if line is not None:
            ax.plot(A[0, line[:, 0]], H[line[:, 1], 0], color="0.55", lw=1.0, label="body outline in the CT")
            note = None
        else:
            note = "the CT outline does not cross this plane"
    ax.plot(prof.a, prof.h, color="#1f4fbf", lw=1.6, label="skin before")
    ax.plot(after @ ant, after @ sup, color="#c0392b", lw=1.6, label="skin after")
    ax.axhline(prof.h.min(), color="0.3", lw=0.8, ls=":")
    ax.text(prof.a.min() - 55.0, prof.h.min() - 1.0, "mesh ends", fontsize=font, va="top", color="0.3")
    ax.set_xlim(*a_range)
    ax.set_ylim(*h_range)
    ax.set_aspect("equal")
    labels = []
    for row in rows:
        if row["status"] != "ok":
            continue
        p0 = np.array([row[f"before_{k}"] for k in "xyz"])
        p1 = np.array([row[f"after_{k}"] for k in "xyz"])
        ax.plot(p0 @ ant, p0 @ sup, "o", color="#1f4fbf", ms=4)
        if row["d_norm"] > 0.05:
            ax.annotate("", xy=(p1 @ ant, p1 @ sup), xytext=(p0 @ ant, p0 @ sup),
                        arrowprops=dict(arrowstyle="->", color="#c0392b", lw=1.2))
        labels.append((max(p0 @ ant, p1 @ ant) + 3.0, p0 @ sup,
                       f"{SHORT[row['landmark']]} {row['d_anterior']:+z.1f}"))
    if labels:
        at = spread_labels(np.array([h for _, h, _ in labels]), 1.3 * font * mm_per_point(ax))
        for (a, h, text), y in zip(labels, at):
            ax.text(a, y, text, fontsize=font, va="center")
            if abs(y - h) > 0.5:
                ax.plot([a - 2.5, a - 0.5], [h, y], color="0.4", lw=0.6)
    ax.set_xlabel("anterior (mm)")
    ax.set_ylabel("superior (mm)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=font)
    return note


def profile_picture(source, out, step=None, size=(700, 900)):
    """PNG of the profile of one step of a result (a path, step 1-based, default the last; or a
    loaded step.Result); returns the note on the CT outline (or None)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .views import save_figure
    result = as_result(source, step)
    rows, info = result.landmarks
    fig, ax = plt.subplots(figsize=(size[0] / 100, size[1] / 100), dpi=100)
    note = draw_profile(ax, rows, info, result.skin_after, result.model_path)
    ax.set_title(f"mid-sagittal profile, step {info['step']}" + (f"\n({note})" if note else ""), fontsize=10)
    fig.tight_layout()
    save_figure(fig, out)
    return note


def volume_slice(source, frame, lateral_origin, a_range, h_range, step_mm=1.0):
    """(A, H, forward displacement (mm, NaN outside the tissue)) of a volumetric
    result's node displacement (`/volume/displacement`, the last step) in the
    plane lateral = lateral_origin, or (None, reason). source: the result's
    path, or the result open (an h5py.File, left open)."""
    ant, sup, lat = frame
    with (contextlib.nullcontext(source) if isinstance(source, h5py.File) else open_h5(source)) as h5:
        if "volume/displacement" not in h5:
            return None, "the result holds no volume displacement"
        g = h5["volume"]
        origin = np.asarray(g.attrs["origin_mm"], float)
        voxel = float(g.attrs["voxel_mm"])
        rot = np.asarray(g.attrs.get("rotation", np.eye(3)), float).reshape(3, 3)
        shift = np.asarray(g.attrs.get("translation_mm", np.zeros(3)), float)
        disp = g["displacement"]                      # (nk, nj, ni, 3) nodes, grid frame
        A, H = np.meshgrid(np.arange(a_range[0], a_range[1], step_mm), np.arange(h_range[0], h_range[1], step_mm))
        world = (A[..., None] * ant + H[..., None] * sup + lateral_origin * lat).reshape(-1, 3)
        q = (world - shift) @ rot                     # q = R^T (p - t), row vectors
        node = np.rint((q - origin) / voxel).astype(np.int64)[:, ::-1]       # (k, j, i)
        cell = np.floor((q - origin) / voxel).astype(np.int64)[:, ::-1]
        shape = np.array(disp.shape[:3])
        ok = np.all((node >= 0) & (node < shape), axis=1) & np.all((cell >= 0) & (cell < shape - 1), axis=1)
        value = np.full(len(world), np.nan)
        if ok.any():
            lo, hi = node[ok].min(axis=0), node[ok].max(axis=0) + 1
            box = disp[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
            k = node[ok] - lo
            d_world = box[k[:, 0], k[:, 1], k[:, 2]].astype(float) @ rot.T
            tissue = np.ones(int(ok.sum()), bool)
            if "element" in g:
                clo, chi = cell[ok].min(axis=0), cell[ok].max(axis=0) + 1
                ebox = g["element"][clo[0]:chi[0], clo[1]:chi[1], clo[2]:chi[2]]
                c = cell[ok] - clo
                tissue = ebox[c[:, 0], c[:, 1], c[:, 2]] > 0
            value[np.flatnonzero(ok)[tissue]] = (d_world @ ant)[tissue]
    return (A, H, value.reshape(A.shape)), None


def volume_slice_picture(source, out, size=(800, 900), volume=None):
    """PNG: the forward tissue displacement of a volumetric result through the
    mid-sagittal plane (last step), the skin profile before/after and the
    landmarks on top; returns None or the reason there is no picture.

    source: a result path, or its last step loaded (step.Result: /volume holds
    the last step's displacement); volume: the result open (an h5py.File) to
    read /volume from, default its path (volume_slice)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .views import save_figure
    result = as_result(source)
    rows, info = result.landmarks
    prof = info["profile"]
    a_range = (prof.a.min() - 90.0, prof.a.max() + 15.0)
    h_range = (prof.h.min() - 40.0, prof.h.max() + 10.0)
    sl, reason = volume_slice(result.path if volume is None else volume, info["frame"], prof.origin, a_range, h_range,
                              step_mm=0.5)
    if sl is None:
        return reason
    A, H, value = sl
    after, last = result.skin_after, result.steps[-1]
    fig, ax = plt.subplots(figsize=(size[0] / 100, size[1] / 100), dpi=100)
    vmax = max(float(np.nanmax(np.abs(value))) if np.isfinite(value).any() else 0.0, 1e-6)
    mesh = ax.pcolormesh(A, H, np.ma.masked_invalid(value), cmap="RdBu_r", vmin=-vmax, vmax=vmax, shading="auto")
    fig.colorbar(mesh, ax=ax, fraction=0.046, pad=0.02, label="tissue displacement forward (mm)")
    ant, sup, _ = info["frame"]
    ax.plot(prof.a, prof.h, color="#1f4fbf", lw=1.4, label="skin before")
    p1 = prof.points(after)
    ax.plot(p1 @ ant, p1 @ sup, color="0.1", lw=1.2, ls="--", label="skin after")
    for row in rows:
        if row["status"] == "ok":
            p0 = np.array([row[f"before_{k}"] for k in "xyz"])
            ax.plot(p0 @ ant, p0 @ sup, "o", color="#1f4fbf", ms=3)
            ax.text(p0 @ ant + 2.0, p0 @ sup, SHORT[row["landmark"]], fontsize=7, va="center")
    ax.set_aspect("equal")
    ax.set_xlim(*a_range)
    ax.set_ylim(*h_range)
    ax.set_xlabel("anterior (mm)")
    ax.set_ylabel("superior (mm)")
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title(f"volumetric model: mid-sagittal slice, step {last}", fontsize=10)
    fig.tight_layout()
    save_figure(fig, out)
    return None
