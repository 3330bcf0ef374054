"""`facepetsc preprocess` (CT -> model.h5) and `facepetsc phantom` (synthetic CT).

The pipeline (docs/preprocess.md): read -> body mask -> tissue thresholds ->
range maps (Canny + outside-in rays) -> spike filter -> face z-range ->
adaptive (u, v) mesh -> normals, skull points along inward normals ->
springs with series stiffness -> model.h5 (facepetsc.schema, atomic write).
"""
import json
import time

import numpy as np

from facepetsc.errors import InputError
from facepetsc.schema import MODEL_FORMAT, atomic_path, write_dataset, write_root_attrs

from . import meshing, springs, surface, tissue
from .volume import read_volume

FACE_DIRECTIONS = {"-y": -np.pi / 2, "+y": np.pi / 2, "-x": np.pi, "+x": 0.0}


def default_params(**over):
    p = {"intensity_offset": None, "slice_tol": 0.01, "air_threshold": -400.0, "bone_threshold": 300.0,
         "thresholds": None, "stiffness": None, "body_opening_mm": 3.0, "face_reconstruct_mm": 30.0, "dtheta_deg": None,
         "face_direction": "-y", "z_range_mm": None, "spike_mm": 2.0, "spike_window": (3, 9),
         "metal_hu": 2000.0, "metal_min_voxels": 20,
         "max_deviation_mm": 0.5, "triangles": None, "coarse": 8, "max_spring_length_mm": 40.0,
         "trace_step_mm": None, "stiffness_step_mm": None, "canny": (40, 120)}
    unknown = set(over) - set(p)
    if unknown:
        raise InputError(f"preprocess: unknown parameters {sorted(unknown)}")
    p.update(over)
    return p


def run_pipeline(source, params):
    """Everything up to the file write; returns (model dict, info dict)."""
    p = params
    times = {}
    t0 = time.perf_counter()

    from facepetsc.log import get_logger
    log = get_logger(__name__)

    def lap(name):
        nonlocal t0
        t = time.perf_counter()
        times[name] = t - t0
        log.info("%s: %.2f s", name, t - t0)
        t0 = t

    vol = source if hasattr(source, "data") else read_volume(source, p["intensity_offset"], p["slice_tol"])
    hu, sp = vol.data, np.asarray(vol.spacing, float)
    lap("read")
    if not np.all(np.isfinite(hu)):
        raise InputError(f"{vol.source}: volume contains NaN/Inf")
    if p["face_direction"] not in FACE_DIRECTIONS:
        raise InputError(f"--face-direction must be one of {sorted(FACE_DIRECTIONS)}")
    face_theta = FACE_DIRECTIONS[p["face_direction"]]
    mask = surface.body_mask(hu, sp, p["air_threshold"], p["body_opening_mm"], face_theta, p["face_reconstruct_mm"])
    lap("body_mask")
    if p["thresholds"] is not None:
        thresholds = np.asarray(p["thresholds"], float)
        gmm = {}
    else:
        thresholds, gmm = tissue.histogram_thresholds(hu, mask, p["air_threshold"], p["bone_threshold"])
    table = tissue.DEFAULT_STIFFNESS if p["stiffness"] is None else p["stiffness"]
    bone_thr = float(thresholds[-1])
    lap("tissue")
    axis_xy = surface.axis_from_mask(mask, sp)
    theta_seam = float(np.mod(face_theta + np.pi, 2 * np.pi))
    area = mask.sum(axis=(1, 2))
    r_est = float(np.sqrt(area[area > 0].mean() / np.pi) * sp[2])
    if p["dtheta_deg"]:
        nt = int(round(360.0 / float(p["dtheta_deg"])))
    else:
        nt = int(np.ceil(2 * np.pi * r_est * 1.3 / sp[2]))
    if nt < 16:
        raise InputError(f"angular step too coarse: {nt} rays")
    theta = theta_seam + np.arange(nt) * (2 * np.pi / nt)
    z_all = np.arange(hu.shape[0]) * sp[0]
    if p["z_range_mm"] is not None:
        zlo, zhi = (float(v) for v in p["z_range_mm"])
        rows = np.flatnonzero((z_all >= zlo - 1e-9) & (z_all <= zhi + 1e-9))
        if len(rows) < 2:
            raise InputError(f"--z-range {zlo:g},{zhi:g} mm holds fewer than 2 slices (scan z 0..{z_all[-1]:g} mm)")
    else:
        rows = np.arange(hu.shape[0])
    metal = surface.metal_slices(hu, p["metal_hu"], p["metal_min_voxels"])
    skin_raw, skull_r = surface.range_maps(hu, mask, sp, axis_xy, theta, p["air_threshold"], bone_thr,
                                           p["max_spring_length_mm"], canny=p["canny"], slices=rows)
    lap("range_maps")
    skin_r, spikes = surface.despike(skin_raw, p["spike_mm"], tuple(p["spike_window"]))
    mrows = metal[rows]
    skin_r, holes = surface.restore_holes(hu, sp, axis_xy, theta, rows, skin_raw, skin_r, p["air_threshold"],
                                          keep_rows=~mrows)
    spikes &= ~holes
    corrupt = np.zeros(skin_raw.shape, bool)
    corrupt[mrows] = surface.streak_rays(hu, sp, axis_xy, theta, rows[mrows], skin_raw[mrows], p["air_threshold"],
                                         p["metal_hu"])
    skin_r, streaks = surface.streak_repair(skin_r, corrupt, mrows, p["spike_mm"], tuple(p["spike_window"]))
    spikes |= streaks
    if p["z_range_mm"] is None:
        lo, hi, nose = surface.face_z_range(skin_r, z_all[rows], theta, face_theta)
        sl = slice(lo, hi + 1)
        rows, skin_r, skin_raw, skull_r, spikes = rows[sl], skin_r[sl], skin_raw[sl], skull_r[sl], spikes[sl]
        streaks, mrows = streaks[sl], mrows[sl]
    lap("despike")
    z = z_all[rows]
    bad = ~np.isfinite(skin_r)
    if bad.any():
        k = np.flatnonzero(bad.any(axis=1))
        raise InputError(f"no skin found on {int(bad.sum())} rays in slices z = {z[k[0]]:g}..{z[k[-1]]:g} mm; "
                         f"give a --z-range inside the body")
    R = float(np.median(skin_r))
    U = R * np.arange(nt) * (2 * np.pi / nt)
    cos, sin = np.cos(theta), np.sin(theta)
    P = np.stack([axis_xy[0] + skin_r * cos, axis_xy[1] + skin_r * sin,
                  np.broadcast_to(z[:, None], skin_r.shape)], axis=-1)
    uv, tris, sel, minfo = meshing.adaptive_mesh(U, z, P, max_dev=None if p["triangles"] else p["max_deviation_mm"],
                                                 budget=p["triangles"], coarse=p["coarse"])
    skin_v = P.reshape(-1, 3)[sel]
    lap("mesh")
    normals = springs.vertex_normals(skin_v, tris, axis_xy)
    skull_v, hit, _ = springs.trace_to_bone(hu, sp, skin_v, -normals, bone_thr, p["max_spring_length_mm"],
                                            step=p["trace_step_mm"])
    lap("skull")
    spr = springs.build_springs(hu, sp, skin_v, skull_v, hit, tris, thresholds, table, step=p["stiffness_step_mm"])
    kw = springs.area_weights(skin_v, tris)
    lap("springs")
    model = {
        "mesh/uv": uv, "mesh/triangles": tris.astype(np.int64), "skin/vertices": skin_v, "skin/normals": normals,
        "skin/area_weight": kw, "skull/vertices": skull_v, "skull/hit": hit.astype(np.uint8),
        "range/theta": theta, "range/z": z, "range/skin": skin_r, "range/skull": skull_r,
        "tissue/names": np.array(tissue.NAMES),
        "tissue/stiffness": np.array([table[n] for n in tissue.NAMES], float),
        "tissue/thresholds": thresholds,
    }
    for key, val in spr.items():
        model[f"springs/{key}"] = val
    used = dict(p)
    used.update({"thresholds_used": thresholds, "stiffness_table": {n: table[n] for n in tissue.NAMES},
                 "ntheta": nt, "z_rows": [int(rows[0]), int(rows[-1])], **{k: v for k, v in gmm.items()}})
    info = {"volume": vol, "times": times, "mesh": minfo, "axis_xy": axis_xy, "R": R, "theta_seam": theta_seam,
            "params": used, "spikes_replaced": int(spikes.sum()), "holes_kept": int(holes.sum()),
            "streak_replaced": streaks,
            "metal_rows": mrows, "skin_raw": skin_raw, "rows": rows,
            "mask": mask, "misses": int((~hit).sum())}
    return model, info


def write_model(path, model, info):
    import h5py
    vol = info["volume"]
    t = time.perf_counter()
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as h5:
            write_root_attrs(h5, MODEL_FORMAT, info["params"], source=str(vol.source), source_sha256=vol.sha256,
                             intensity_offset=float(vol.intensity_offset), spacing_mm=np.asarray(vol.spacing, float),
                             volume_shape=np.asarray(vol.shape, np.int64), origin_mm=np.asarray(vol.origin, float),
                             input_note=vol.note, stage_seconds=json.dumps(info["times"]))
            for name, data in model.items():
                write_dataset(h5, name, data)
            g = h5["range"]
            g.attrs["axis_xy"] = np.asarray(info["axis_xy"], float)
            g.attrs["reference_radius"] = float(info["R"])
            g.attrs["theta_seam"] = float(info["theta_seam"])
            g.attrs["axis"] = np.array([0.0, 0.0, 1.0])
            g.attrs["spikes_replaced"] = info["spikes_replaced"]
            m = h5["mesh"]
            for key in ("deviation_rms_mm", "deviation_max_mm", "min_angle_deg", "target"):
                m.attrs[key] = info["mesh"][key]
            h5["skull"].attrs["misses"] = info["misses"]
    info["times"]["write"] = time.perf_counter() - t


def _floats(text, n, what):
    try:
        vals = [float(s) for s in text.split(",")]
    except ValueError:
        raise InputError(f"{what}: not a comma-separated list of numbers: {text!r}") from None
    if len(vals) != n:
        raise InputError(f"{what}: expected {n} numbers, got {len(vals)} ({text!r})")
    return vals


def params_from_args(args):
    over = {}
    for key in ("intensity_offset", "slice_tol", "air_threshold", "bone_threshold", "body_opening_mm",
                "face_reconstruct_mm", "metal_hu", "metal_min_voxels", "dtheta_deg",
                "face_direction", "spike_mm", "coarse", "max_spring_length_mm", "trace_step_mm", "stiffness_step_mm",
                "triangles"):
        over[key] = getattr(args, key)
    over["max_deviation_mm"] = args.max_deviation_mm if args.max_deviation_mm is not None else 0.5
    if args.triangles is not None and args.max_deviation_mm is not None:
        raise InputError("give either --max-deviation-mm or --triangles, not both")
    over["thresholds"] = tissue.parse_thresholds(args.thresholds)
    if over["thresholds"] is not None:
        over["bone_threshold"] = float(over["thresholds"][-1])
    over["stiffness"] = tissue.parse_stiffness(args.stiffness)
    if args.z_range:
        zr = _floats(args.z_range, 2, "--z-range")
        if zr[1] <= zr[0]:
            raise InputError(f"--z-range: need ZMIN < ZMAX, got {args.z_range}")
        over["z_range_mm"] = zr
    over["spike_window"] = tuple(int(v) for v in _floats(args.spike_window, 2, "--spike-window"))
    over["canny"] = tuple(_floats(args.canny, 2, "--canny"))
    return default_params(**over)


def cmd_preprocess(args):
    params = params_from_args(args)
    model, info = run_pipeline(args.input, params)
    write_model(args.out, model, info)
    m = info["mesh"]
    print(f"{args.out}: {len(model['mesh/uv'])} vertices, {len(model['mesh/triangles'])} triangles "
          f"(deviation RMS {m['deviation_rms_mm']:.3f} mm, max {m['deviation_max_mm']:.3f} mm, "
          f"min angle {m['min_angle_deg']:.1f} deg), {len(model['springs/stiffness'])} springs, "
          f"{info['misses']} skull misses; {info['volume'].note}")
    print("stage seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in info["times"].items()))
    return 0


def cmd_phantom(args):
    from .phantom import Phantom, write_phantom
    shape = [int(v) for v in _floats(args.shape, 3, "--shape")]
    spacing = _floats(args.spacing, 3, "--spacing")
    ph = Phantom(shape, spacing)
    write_phantom(args.out, ph, noise_hu=args.noise, metal=args.metal, seed=args.seed)
    print(f"{args.out}: phantom {shape[0]}x{shape[1]}x{shape[2]} (z, y, x), spacing {spacing} mm, HU")
    return 0


def register(subparsers):
    p = subparsers.add_parser("preprocess", help="CT volume (DICOM dir, .npz, .h5) -> model.h5",
                              description=__doc__)
    p.add_argument("input", help="DICOM series directory, .npz (volume, spacing_mm) or .h5 (volume)")
    p.add_argument("--out", required=True, help="model file to write (HDF5)")
    p.add_argument("--intensity-offset", type=float, default=None,
                   help="added to raw values to get HU (default: 0 for DICOM after rescale, the file's own "
                        "'intensity_offset' if present, -1024 for the shipped cthead.npz of the University of "
                        "North Carolina; otherwise required)")
    p.add_argument("--slice-tol", type=float, default=0.01, help="DICOM: tolerated relative slice-step deviation")
    p.add_argument("--air-threshold", type=float, default=-400.0, help="air/tissue HU threshold (body mask, skin)")
    p.add_argument("--bone-threshold", type=float, default=300.0, help="bone HU threshold")
    p.add_argument("--thresholds", default=None,
                   help="5 increasing HU upper bounds of air,dark_fat,bright_fat,muscle,skin (default: histogram GMM)")
    p.add_argument("--stiffness", default=None, help="e.g. skin=200,muscle=100,bright_fat=20,dark_fat=10 (seed Table 1)")
    p.add_argument("--body-opening-mm", type=float, default=3.0, help="radius of the body-mask opening")
    p.add_argument("--face-reconstruct-mm", type=float, default=30.0,
                   help="on the face side, give back the thin tissue the opening removed within this distance "
                        "of the opened mask (0: off)")
    p.add_argument("--dtheta-deg", type=float, default=None, help="ray angular step (default: ~0.77 voxel at the mean radius)")
    p.add_argument("--face-direction", default="-y", choices=sorted(FACE_DIRECTIONS), help="where the face looks")
    p.add_argument("--z-range", default=None, help="ZMIN,ZMAX mm of the meshed slices (default: automatic chin..forehead)")
    p.add_argument("--spike-mm", type=float, default=2.0, help="spike filter: max distance from the local median")
    p.add_argument("--metal-hu", type=float, default=2000.0, help="metal (streak source) HU threshold")
    p.add_argument("--metal-min-voxels", type=int, default=20,
                   help="a slice with at least this many metal voxels gets the streak repair of its skin rays")
    p.add_argument("--spike-window", default="3,9", help="spike filter window (slices, rays)")
    p.add_argument("--max-deviation-mm", type=float, default=None, help="mesh thinning threshold (default 0.5)")
    p.add_argument("--triangles", type=int, default=None, help="mesh triangle budget instead (e.g. 2500, 7000, 39000)")
    p.add_argument("--coarse", type=int, default=8, help="initial grid stride of the mesh refinement")
    p.add_argument("--max-spring-length-mm", type=float, default=40.0, help="longest spring: beyond it, a miss")
    p.add_argument("--trace-step-mm", type=float, default=None, help="skull tracing step (default half a voxel)")
    p.add_argument("--stiffness-step-mm", type=float, default=None, help="stiffness sampling (default quarter voxel)")
    p.add_argument("--canny", default="40,120", help="Canny low,high thresholds on the 8-bit soft-tissue window")
    p.set_defaults(func=cmd_preprocess)

    q = subparsers.add_parser("phantom", help="write a synthetic head CT with known surfaces")
    q.add_argument("--out", required=True, help="ct.npz, ct.h5 or a directory (DICOM series)")
    q.add_argument("--shape", default="48,96,96", help="nz,ny,nx")
    q.add_argument("--spacing", default="2,1,1", help="sz,sy,sx mm")
    q.add_argument("--noise", type=float, default=0.0, help="Gaussian noise sigma (HU)")
    q.add_argument("--metal", action="store_true", help="add metal-like streaks at the jaw")
    q.add_argument("--seed", type=int, default=0)
    q.set_defaults(func=cmd_phantom)
