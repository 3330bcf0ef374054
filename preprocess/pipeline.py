"""CT in, model.h5 out: the preprocess pipeline (`facepetsc preprocess`).

The pipeline (docs/preprocess.md): read -> body mask -> tissue thresholds ->
range maps (Canny + outside-in rays) -> spike filter -> face z-range ->
(--chart capsule: the rows under the chin, preprocess/neck.py) -> adaptive (u, v) mesh ->
normals -> bone surface (flying edges), teeth ->
attachments at the nearest bone -> springs with series stiffness through the
soft tissue -> model.h5 (facepetsc.schema, atomic write).
"""
from __future__ import annotations

import json
import os
import time
from typing import Any, NamedTuple

import h5py
import numpy as np

from facepetsc.chart import CapsuleChart
from facepetsc.cylinder import cylinder_points, u_of_theta
from facepetsc.errors import InputError
from facepetsc.log import get_logger
from facepetsc.schema import (
    MODEL_DIRECTIONS,
    MODEL_FORMAT,
    MODEL_POSITIONS,
    atomic_path,
    write_dataset,
    write_root_attrs,
)

from . import bone, bone_landmarks, meshing, neck, springs, surface, tissue
from .ct_io import Volume, read_labels, read_volume
from .defaults import FACE_DIRECTIONS
from .labels import label_points
from .orientation import FRAME_INDEX_MM, InternalGeometry, describe

log = get_logger(__name__)

COMPRESSED = {"compression": "gzip", "compression_opts": 4, "shuffle": True}


def available_memory() -> float:
    """Bytes this process could allocate now (MemAvailable; the physical memory otherwise)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def check_memory(need_bytes: float, what: str) -> None:
    """InputError with the estimate when `what` would need more memory than there is."""
    have = available_memory()
    if need_bytes > have:
        raise InputError(f"{what} would need ~{need_bytes / 2 ** 30:.3g} GiB, more than the "
                         f"{have / 2 ** 30:.3g} GiB available")


class RangeMaps(NamedTuple):
    """The range maps over (slice, ray) of the `range_maps` stage, and the cylinder they are measured on."""
    axis_xy: np.ndarray      # (2,) the cylinder's axis, internal (x, y) mm
    theta_seam: float        # the angle of the mesh's seam (behind the head)
    theta: np.ndarray        # (nt,) the rays' angles, from the seam
    z_all: np.ndarray        # (nz,) internal z of every slice, mm
    z_frame: np.ndarray      # (nz,) the model frame's z of every slice, mm
    rows: np.ndarray         # the slices mapped (indices into z_all)
    metal: np.ndarray        # (nz,) slices with metal streaks
    skin_raw: np.ndarray     # (rows, nt) the skin's radius, mm, before any repair
    skull_r: np.ndarray      # (rows, nt) the skull's radius, mm


class FaceMaps(NamedTuple):
    """The `despike` stage's skin radius over the face's slices, and what it repaired."""
    rows: np.ndarray         # the face's slices (indices into RangeMaps.z_all)
    skin_r: np.ndarray       # (rows, nt) the repaired skin radius, mm
    skin_raw: np.ndarray     # (rows, nt) before repair
    skull_r: np.ndarray      # (rows, nt)
    spikes: np.ndarray       # (rows, nt) bool: spikes and metal streaks replaced
    holes: np.ndarray        # (rows, nt) bool: real openings kept (nostrils, lips)
    streaks: np.ndarray      # (rows, nt) bool: rays a metal streak corrupted, replaced
    metal_rows: np.ndarray   # (rows,) bool: slices with metal
    face_range: dict | None  # where the automatic z-range found the face (None with --z-range)


class SkinMesh(NamedTuple):
    """The `mesh` stage's adaptive (u, v) mesh of the skin."""
    uv: np.ndarray           # (nv, 2) parameter coordinates, mm
    triangles: np.ndarray    # (nt, 3)
    vertices: np.ndarray     # (nv, 3) internal mm
    info: dict               # meshing.adaptive_mesh's report (deviation, angles, target)
    radius: float            # the reference radius R of the u <-> theta map, mm
    z: np.ndarray            # (rows,) internal z of the face's slices, mm


class Skull(NamedTuple):
    """The `skull` stage: the bone surface, its teeth, and each skin vertex's attachment on it."""
    normals: np.ndarray          # (nv, 3) outward skin normals
    bone_vertices: np.ndarray    # (nb, 3) bone surface, internal mm
    bone_triangles: np.ndarray   # (mb, 3)
    bone_teeth: np.ndarray       # (nb,) bool
    attachment: dict             # bone.attach: points, hit, normals, teeth per skin vertex
    smoothness: dict             # bone.attachment_smoothness's report


def _stopwatch() -> tuple[dict[str, float], Any]:
    """(times, lap): lap(name) logs and stores the seconds since the previous lap (or the start)."""
    times = {}
    t0 = time.perf_counter()

    def lap(name):
        nonlocal t0
        t = time.perf_counter()
        times[name] = t - t0
        log.info("%s: %.2f s", name, t - t0)
        t0 = t
    return times, lap


def run_pipeline(source: Volume | str | os.PathLike, params: dict[str, Any]) -> tuple[dict, dict]:
    """Everything up to the file write; returns (model dict, info dict).

    source: a Volume or a CT path; params: preprocess.defaults.default_params().
    The stages, each timed under its name in info["times"]: read, body_mask,
    tissue, range_maps, despike, mesh, skull, springs."""
    p = params
    times, lap = _stopwatch()
    vol, labels = read_ct(source, p)
    lap("read")
    hu, sp = vol.data, np.asarray(vol.spacing, float)
    mask, face_theta = face_body_mask(vol, p)
    lap("body_mask")
    thresholds, gmm, table = tissue_thresholds(hu, mask, p)
    bone_thr = float(thresholds[-1])
    lap("tissue")
    ranges = skin_range_maps(hu, sp, vol.geometry, mask, face_theta, bone_thr, p)
    lap("range_maps")
    face = despiked_face(hu, sp, vol.geometry, ranges, face_theta, p)
    lap("despike")
    z_rows, chart, neck_report = ranges.z_all[face.rows], None, None
    if neck.fan_wanted(p, face.face_range):   # the capsule chart: the rows under the chin (preprocess/neck.py)
        face, z_rows, chart, neck_report = neck.capsule_rows(hu, sp, mask, ranges, face, p)
        lap("neck")
    mesh = skin_mesh(face.skin_r, z_rows, ranges, p, chart)
    lap("mesh")
    skull = skull_attachments(hu, sp, mesh.vertices, mesh.triangles, ranges.axis_xy, face_theta, bone_thr, p)
    lap("skull")
    att = skull.attachment
    spr = springs.build_springs(hu, sp, mesh.vertices, att["points"], att["hit"], mesh.triangles, thresholds, table,
                                step=p["stiffness_step_mm"])
    lap("springs")
    model = model_tables(mesh, skull, ranges.theta, face.skin_r, thresholds, table, spr, labels, sp, p)
    frame_attrs = landmark_tables(hu, sp, face_theta, bone_thr, skull.bone_vertices, model, p)
    lap("bone_landmarks")
    used = dict(p)
    used.update({"thresholds_used": thresholds, "stiffness_table": {n: table[n] for n in tissue.NAMES},
                 "ntheta": len(ranges.theta), "z_rows": [int(face.rows[0]), int(face.rows[-1])],
                 **{k: v for k, v in gmm.items()}})
    if face.face_range is not None:
        used["face_range"] = face.face_range
    if neck_report is not None:
        used["neck"] = neck_report
    info = {"volume": vol, "geometry": vol.geometry, "times": times, "mesh": mesh.info, "axis_xy": ranges.axis_xy,
            "R": mesh.radius, "theta_seam": ranges.theta_seam, "clinical_frame": frame_attrs,
            "params": used, "spikes_replaced": int(face.spikes.sum()), "holes_kept": int(face.holes.sum()),
            "streak_replaced": face.streaks,
            "metal_rows": face.metal_rows, "skin_raw": face.skin_raw, "rows": face.rows,
            "mask": mask, "misses": int((~att["hit"]).sum()), "skull_range": face.skull_r,
            "labels": tissue.label_volume(hu, thresholds), "attachment": skull.smoothness,
            "chart": chart.attrs() if chart is not None else None}
    return model, info


def read_ct(source: Volume | str | os.PathLike, p: dict[str, Any]) -> tuple[Volume, np.ndarray | None]:
    """The `read` stage: (the CT in the internal frame, the label map on its grid or None)."""
    modalities = ("CT",) + ((str(p["allow_modality"]).upper(),) if p["allow_modality"] else ())
    vol = source if isinstance(source, Volume) else read_volume(source, p["intensity_offset"], p["slice_tol"],
                                                                p["series"], modalities)
    geo = vol.geometry
    if geo.frame != FRAME_INDEX_MM and p["face_direction"] != "-y":
        raise InputError(f"--face-direction: {vol.source} carries its orientation (the face looks "
                         f"{np.round(geo.anterior, 3).tolist()} in {geo.frame}); the option is for .npz/.h5 volumes")
    labels = read_labels(p["labels"], vol) if p["labels"] else None
    return vol, labels


def face_body_mask(vol: Volume, p: dict[str, Any]) -> tuple[np.ndarray, float]:
    """The `body_mask` stage: (the body's mask (z, y, x) bool, the face's angle about the axis, rad),
    after the checks of the volume and of the morphology kernels' memory."""
    hu, sp, geo = vol.data, np.asarray(vol.spacing, float), vol.geometry
    if not np.all(np.isfinite(hu)):
        raise InputError(f"{vol.source}: volume contains NaN/Inf")
    if p["face_direction"] not in FACE_DIRECTIONS:
        raise InputError(f"--face-direction must be one of {sorted(FACE_DIRECTIONS)}")
    if vol.source_affine is not None:
        log.info("orientation: stored as %s, read into the internal frame (k->I j->P i->R); face looks %s, "
                 "top of the head %s in %s", describe(vol.source_affine), np.round(geo.anterior, 3).tolist(),
                 np.round(geo.superior, 3).tolist(), geo.frame)
    face_theta = FACE_DIRECTIONS[p["face_direction"]]
    px = float(min(sp[1], sp[2]))
    for key in ("body_opening_mm", "face_reconstruct_mm"):
        side = 2 * int(np.ceil(p[key] / px)) + 1  # the morphology kernel, pixels per side
        check_memory(float(side) ** 2, f"the {key.replace('_mm', '').replace('_', ' ')} ({p[key]:g} mm at "
                                      f"{px:g} mm pixels: a {side}x{side} kernel; is the spacing in mm?)")
    mask = surface.body_mask(hu, sp, p["air_threshold"], p["body_opening_mm"], face_theta, p["face_reconstruct_mm"])
    return mask, face_theta


def tissue_thresholds(hu: np.ndarray, mask: np.ndarray, p: dict[str, Any]) -> tuple[np.ndarray, dict, dict]:
    """The `tissue` stage: (the tissue classes' HU thresholds (the last: bone), the histogram fit's
    report ({} when --thresholds gives them), the stiffness table)."""
    if p["thresholds"] is not None:
        thresholds = np.asarray(p["thresholds"], float)
        gmm = {}
    else:
        thresholds, gmm = tissue.histogram_thresholds(hu, mask, p["air_threshold"], p["bone_threshold"])
    table = tissue.DEFAULT_STIFFNESS if p["stiffness"] is None else p["stiffness"]
    return thresholds, gmm, table


def skin_range_maps(hu: np.ndarray, sp: np.ndarray, geo: InternalGeometry, mask: np.ndarray, face_theta: float,
                    bone_thr: float, p: dict[str, Any]) -> RangeMaps:
    """The `range_maps` stage: the rays about the body's axis (as many as the mean radius needs, or
    --dtheta-deg), the slices (all, or --z-range), and the skin's and skull's radius along each ray."""
    axis_xy = surface.axis_from_mask(mask, sp)
    theta_seam = float(np.mod(face_theta + np.pi, 2 * np.pi))
    area = mask.sum(axis=(1, 2))
    r_est = float(np.sqrt(area[area > 0].mean() / np.pi) * sp[2])
    if p["dtheta_deg"]:
        nt = int(round(360.0 / float(p["dtheta_deg"])))
    else:
        nt = int(np.ceil(2 * np.pi * r_est * 1.3 / sp[2]))
    if nt < 16:
        raise InputError(f"--dtheta-deg: angular step too coarse: {nt} rays (at least 16)")
    # the range maps and their filtered copies: ~12 (slices x rays) float arrays; each ray's samples
    check_memory(12 * 8.0 * hu.shape[0] * nt + 32.0 * nt * (hu.shape[1] + hu.shape[2]),
                 f"{nt} rays x {hu.shape[0]} slices (--dtheta-deg {360.0 / nt:.3g})")
    theta = theta_seam + np.arange(nt) * (2 * np.pi / nt)
    z_all = np.arange(hu.shape[0]) * sp[0]
    # the model's z of each internal slice (the frame's third coordinate; internal z for npz/h5)
    z_frame = geo.mm_to_frame[2, 2] * z_all + geo.mm_to_frame[2, 3]
    if p["z_range_mm"] is not None:
        zlo, zhi = (float(v) for v in p["z_range_mm"])
        rows = np.flatnonzero((z_frame >= zlo - 1e-9) & (z_frame <= zhi + 1e-9))
        if len(rows) < 2:
            raise InputError(f"--z-range {zlo:g},{zhi:g} mm holds fewer than 2 slices (scan z "
                             f"{z_frame.min():g}..{z_frame.max():g} mm in {geo.frame})")
    else:
        rows = np.arange(hu.shape[0])
    metal = surface.metal_slices(hu, p["metal_hu"], p["metal_min_voxels"])
    skin_raw, skull_r = surface.range_maps(hu, mask, sp, axis_xy, theta, p["air_threshold"], bone_thr,
                                           p["max_spring_length_mm"], canny=p["canny"], slices=rows)
    return RangeMaps(axis_xy, theta_seam, theta, z_all, z_frame, rows, metal, skin_raw, skull_r)


def despiked_face(hu: np.ndarray, sp: np.ndarray, geo: InternalGeometry, ranges: RangeMaps, face_theta: float,
                  p: dict[str, Any]) -> FaceMaps:
    """The `despike` stage: the skin radius with spikes and metal streaks replaced (real openings
    kept), cut to the face's slices found on the frontal profile (unless --z-range chose them)."""
    axis_xy, theta, rows, skin_raw, skull_r = ranges.axis_xy, ranges.theta, ranges.rows, ranges.skin_raw, ranges.skull_r
    skin_r, spikes = surface.despike(skin_raw, p["spike_mm"], tuple(p["spike_window"]))
    mrows = ranges.metal[rows]
    skin_r, holes = surface.restore_holes(hu, sp, axis_xy, theta, rows, skin_raw, skin_r, p["air_threshold"],
                                          keep_rows=~mrows)
    spikes &= ~holes
    corrupt = np.zeros(skin_raw.shape, bool)
    corrupt[mrows] = surface.streak_rays(hu, sp, axis_xy, theta, rows[mrows], skin_raw[mrows], p["air_threshold"],
                                         p["metal_hu"])
    skin_r, streaks = surface.streak_repair(skin_r, corrupt, mrows, p["spike_mm"], tuple(p["spike_window"]))
    spikes |= streaks
    face_range = None
    if p["z_range_mm"] is None:
        lo, hi, nose = surface.face_z_range(skin_r, ranges.z_all[rows], theta, face_theta)
        zf = ranges.z_frame[rows]
        face_range = {"nose_tip_z_mm": float(zf[nose]), "chin_end_z_mm": float(zf[hi]),
                      "forehead_end_z_mm": float(zf[lo]), "frame": geo.frame, "slices": int(hi - lo + 1)}
        log.info("face range from the frontal profile: nose tip at z = %.1f mm, chin end at %.1f mm, forehead "
                 "end at %.1f mm (%s; %d of %d slices)", zf[nose], zf[hi], zf[lo], geo.frame, hi - lo + 1, len(rows))
        sl = slice(lo, hi + 1)
        rows, skin_r, skin_raw, skull_r, spikes = rows[sl], skin_r[sl], skin_raw[sl], skull_r[sl], spikes[sl]
        streaks, mrows = streaks[sl], mrows[sl]
    return FaceMaps(rows, skin_r, skin_raw, skull_r, spikes, holes, streaks, mrows, face_range)


def skin_mesh(skin_r: np.ndarray, z: np.ndarray, ranges: RangeMaps, p: dict[str, Any],
              chart: CapsuleChart | None = None) -> SkinMesh:
    """The `mesh` stage: the adaptive (u, v) mesh of the skin radius skin_r (slices at internal z, mm;
    with the capsule chart, rows at its v) on the rays of `ranges` (to --max-deviation, or to --triangles)."""
    bad = ~np.isfinite(skin_r)
    if bad.any():
        k = np.flatnonzero(bad.any(axis=1))
        raise InputError(f"no skin found on {int(bad.sum())} rays in slices z = {z[k[0]]:g}..{z[k[-1]]:g} mm; "
                         f"give a --z-range inside the body")
    R = float(np.median(skin_r))
    U = u_of_theta(ranges.theta, R, ranges.theta_seam)
    if chart is None:
        P = cylinder_points(ranges.axis_xy, skin_r, ranges.theta[None, :], z[:, None])
    else:
        P = chart.points(skin_r, ranges.theta[None, :], z[:, None])
    uv, tris, sel, minfo = meshing.adaptive_mesh(U, z, P, max_dev=None if p["triangles"] else p["max_deviation_mm"],
                                                 budget=p["triangles"], coarse=p["coarse"])
    return SkinMesh(uv, tris, P.reshape(-1, 3)[sel], minfo, R, z)


def skull_attachments(hu: np.ndarray, sp: np.ndarray, skin_v: np.ndarray, tris: np.ndarray, axis_xy: np.ndarray,
                      face_theta: float, bone_thr: float, p: dict[str, Any]) -> Skull:
    """The `skull` stage: the skin's normals, the bone surface near the skin (flying edges at the bone
    threshold), its teeth, and each skin vertex's attachment at the nearest bone."""
    normals = springs.vertex_normals(skin_v, tris, axis_xy)
    bone_v, bone_t = bone.bone_surface(hu, sp, bone_thr, near=skin_v, reach_mm=p["max_spring_length_mm"])
    anterior = np.array([np.cos(face_theta), np.sin(face_theta), 0.0])
    teeth = bone.tooth_vertices(hu, sp, bone_v, front=(anterior, p["teeth_depth_mm"]), enamel_hu=p["enamel_hu"])
    att = bone.attach(skin_v, bone_v, bone_t, teeth, p["max_spring_length_mm"])
    smooth = bone.attachment_smoothness(skin_v, att["points"], att["hit"], tris)
    log.info("attachments: %d of %d skin vertices without bone within %g mm (held by the surface alone), "
             "%.1f %% of edges reversed, length jump p90 %.1f mm, %d on teeth", smooth["misses"], len(skin_v),
             p["max_spring_length_mm"], 100 * smooth["reversed_fraction"], smooth["length_jump_p90_mm"],
             int(att["teeth"].sum()))
    return Skull(normals, bone_v, bone_t, teeth, att, smooth)


def landmark_tables(hu: np.ndarray, sp: np.ndarray, face_theta: float, bone_thr: float, bone_vertices: np.ndarray,
                    model: dict[str, np.ndarray], p: dict[str, Any]) -> tuple[dict, dict, dict]:
    """The `bone_landmarks` stage (preprocess/bone_landmarks.py): the bone landmarks, /bone/part and the
    clinical frame into `model`; returns the frame's (points, vectors, attrs) for the root attributes."""
    anterior = np.array([np.cos(face_theta), np.sin(face_theta), 0.0])
    found = bone_landmarks.find_bone_landmarks(hu, sp, bone_thr, anterior, np.array([0.0, 0.0, -1.0]),
                                               air_threshold=p["air_threshold"])
    datasets, points, vectors, attrs = bone_landmarks.model_entries(found, sp, bone_vertices)
    model.update(datasets)
    n_found = sum(found.found(n) for n in bone_landmarks.NAMES)
    log.info("bone landmarks: %d of %d found; clinical frame from %s; mid-sagittal plane mirror RMS %.2f mm",
             n_found, len(bone_landmarks.NAMES), found.frame_source, found.plane_rms_mm)
    return points, vectors, attrs


def model_tables(mesh: SkinMesh, skull: Skull, theta: np.ndarray, skin_r: np.ndarray, thresholds: np.ndarray,
                 table: dict, spr: dict[str, np.ndarray], labels: np.ndarray | None, sp: np.ndarray,
                 p: dict[str, Any]) -> dict[str, np.ndarray]:
    """The model's datasets (docs/schema.md names, internal frame) from the stages' results."""
    att = skull.attachment
    model = {
        "mesh/uv": mesh.uv, "mesh/triangles": mesh.triangles.astype(np.int64), "skin/vertices": mesh.vertices,
        "skin/normals": skull.normals,
        "skull/vertices": att["points"], "skull/hit": att["hit"].astype(np.uint8), "skull/normals": att["normals"],
        "skull/teeth": att["teeth"].astype(np.uint8),
        "bone/vertices": skull.bone_vertices, "bone/triangles": skull.bone_triangles,
        "bone/teeth": skull.bone_teeth.astype(np.uint8),
        "range/theta": theta, "range/z": mesh.z, "range/skin": skin_r,
        "tissue/names": np.array(tissue.LABEL_NAMES),
        "tissue/stiffness": tissue.label_stiffness(table),
        "tissue/thresholds": thresholds,
    }
    for key, val in spr.items():
        model[f"springs/{key}"] = val
    if labels is not None:
        model["labels/volume"] = labels
        model["skull/label"] = label_points(labels, sp, att["points"])
        if "bone/vertices" in model:
            model["bone/label"] = label_points(labels, sp, model["bone/vertices"])
        found = np.unique(model["skull/label"][model["skull/label"] > 0]).tolist()
        log.info("labels: %s on the CT grid; attachment points carry labels %s", p["labels"], found)
    return model


def write_model(path: str | os.PathLike, model: dict[str, Any], info: dict[str, Any]) -> None:
    """Write model.h5 atomically (docs/schema.md)."""
    vol = info["volume"]
    t = time.perf_counter()
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as h5:
            geo = vol.geometry
            frame = {"coordinate_frame": geo.frame, "ct_affine": geo.ct_affine, "anterior": geo.anterior,
                     "superior": geo.superior}
            if vol.source_affine is not None:
                frame["source_affine"] = np.asarray(vol.source_affine, float)
                frame["source_orientation"] = describe(vol.source_affine)
            if "clinical_frame" in info:
                points, vectors, attrs = info["clinical_frame"]
                frame.update({k: geo.to_frame(v) for k, v in points.items()})
                frame.update({k: geo.vectors_to_frame(v) for k, v in vectors.items()})
                frame.update(attrs)
            write_root_attrs(h5, MODEL_FORMAT, info["params"], source=str(vol.source), source_sha256=vol.sha256,
                             intensity_offset=float(vol.intensity_offset), spacing_mm=np.asarray(vol.spacing, float),
                             volume_shape=np.asarray(vol.shape, np.int64), origin_mm=geo.ct_affine[:3, 3].copy(),
                             input_note=vol.note, stage_seconds=json.dumps(info["times"]), **frame)
            for name, data in model.items():
                # positions from the internal frame to the file's (identity for npz/h5)
                if name in MODEL_POSITIONS:
                    data = geo.to_frame(data)
                elif name in MODEL_DIRECTIONS:
                    data = geo.vectors_to_frame(data)
                # the bone surface is large (~0.3 M vertices on the shipped CT): compressed
                write_dataset(h5, name, data, data_options=COMPRESSED if name.startswith("bone/") else None)
            g = h5["range"]
            g.attrs["axis_xy"] = np.asarray(info["axis_xy"], float)
            g.attrs["reference_radius"] = float(info["R"])
            g.attrs["theta_seam"] = float(info["theta_seam"])
            g.attrs["axis"] = np.array([0.0, 0.0, 1.0])
            # the cylinder's (internal) millimetres -> the file's frame: S(u, v) is evaluated through it
            g.attrs["to_model_frame"] = geo.mm_to_frame
            g.attrs["spikes_replaced"] = info["spikes_replaced"]
            for key, value in (info.get("chart") or {}).items():   # the capsule chart (facepetsc/chart.py)
                g.attrs[key] = value
            m = h5["mesh"]
            for key in ("deviation_rms_mm", "deviation_max_mm", "min_angle_deg", "target"):
                m.attrs[key] = info["mesh"][key]
            h5["skull"].attrs["misses"] = info["misses"]
            for key, value in info.get("attachment", {}).items():
                h5["skull"].attrs[key] = value
            if "labels" in info:
                labels = info["labels"]
                write_dataset(h5, "tissue/labels", labels, data_options={
                    "compression": "gzip", "compression_opts": 4, "shuffle": True,
                    "chunks": tuple(min(n, 64) for n in labels.shape)})
    info["times"]["write"] = time.perf_counter() - t
