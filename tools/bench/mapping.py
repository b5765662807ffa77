"""The mapper against the world's truth: `python -m tools.bench.mapping [DIR] [--map MAP] [--seed N]`.

DIR is a team recording (`sfly record --vehicles 3 --out DIR`; made here with the default
command if it does not exist), MAP the map built from it (`sfly map DIR --out MAP`, built
here unless given). Prints:

- keyframe position error of the merged map after one similarity (Umeyama) alignment of the
  whole map to the world frame, RMS and max, beside each vehicle's VO alone (each aligned
  on its own, with scale);
- loop closures within and between vehicles, and the false ones: a closure whose keyframes'
  true relative pose differs from it by more than 0.5 m or 5 deg;
- height map against the true DEM (the world the recording flew over, rebuilt from its
  seed): RMS and 95th percentile over the observed cells inside the 42 x 32 m area, against
  the DEM at each cell's centre and against the highest DEM point inside the cell (what a
  column's top is), and the share of the area observed;
- texture: mean absolute difference of the mesh's grey value against the true orthophoto
  over the observed area, raw and after one gain and offset fit (the cameras' exposure is
  not the orthophoto's);
- wall time of each stage (summary.json of the map).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
AREA_N, AREA_E = (-3.0, 39.0), (-3.0, 29.0)


def keyframe_figures(m) -> dict:
    from groundstation.mapping.truth import true_body_poses, umeyama
    est, true, per = [], [], {}
    for vi, v in enumerate(m.vehicles):
        t = np.array([k.t_ns for k in v.keyframes])
        Tt = true_body_poses(v, t)
        idx = list(m.indices(vi))
        p_map = np.array([m.T_map_body(g)[:3, 3] for g in idx])
        T_bc = v.T_body_cam0
        c_vo = np.array([k.T_world_cam[:3, 3] for k in v.keyframes])
        c_true = np.array([T @ T_bc for T in Tt])[:, :3, 3]
        R, tt, s = umeyama(c_vo, c_true)
        e_vo = np.linalg.norm(s * c_vo @ R.T + tt - c_true, axis=1)
        per[v.name] = {"vo_rms_m": float(np.sqrt(np.mean(e_vo ** 2))), "vo_max_m": float(e_vo.max())}
        est.append(p_map)
        true.append(Tt[:, :3, 3])
    comp = m.component
    main = int(np.bincount(comp).argmax())
    keep = comp == main
    P, Q = np.vstack(est), np.vstack(true)
    R, t, s = umeyama(P[keep], Q[keep])
    e = np.linalg.norm(s * P[keep] @ R.T + t - Q[keep], axis=1)
    for vi, v in enumerate(m.vehicles):
        sel = np.array([g for g in m.indices(vi) if keep[g]], int)
        if len(sel):
            ev = np.linalg.norm(s * P[sel] @ R.T + t - Q[sel], axis=1)
            per[v.name] |= {"merged_rms_m": float(np.sqrt(np.mean(ev ** 2))), "merged_max_m": float(ev.max())}
    return {"merged_rms_m": float(np.sqrt(np.mean(e ** 2))), "merged_max_m": float(e.max()), "sim3_scale": s,
            "per_vehicle": per, "_align": (R, t, s)}


def closure_figures(m) -> dict:
    from groundstation.mapping.truth import relative_error, true_body_poses
    cam_true = {}
    for vi, v in enumerate(m.vehicles):
        t = np.array([k.t_ns for k in v.keyframes])
        for g, T in zip(m.indices(vi), true_body_poses(v, t)):
            cam_true[g] = T @ v.T_body_cam0
    out = {"within": 0, "between": 0, "false_within": 0, "false_between": 0, "worst_m": 0.0, "worst_deg": 0.0}
    for c in m.closures:
        kind = "within" if m.vehicle_of(c.ref) == m.vehicle_of(c.query) else "between"
        out[kind] += 1
        dt, dr = relative_error(np.linalg.inv(cam_true[c.ref]) @ cam_true[c.query], c.T_ref_query)
        out["worst_m"], out["worst_deg"] = max(out["worst_m"], dt), max(out["worst_deg"], dr)
        if dt > 0.5 or dr > 5.0:
            out[f"false_{kind}"] += 1
    return out


def height_figures(hm, world, align, texture=None) -> dict:
    R, t, s = align
    ii, jj = np.nonzero(hm.observed)
    P = np.column_stack([hm.north0_m + hm.cell_m * ii, hm.east0_m + hm.cell_m * jj,
                         hm.datum_down_m - hm.height_m[ii, jj].astype(float)])
    W = s * P @ R.T + t
    inside = (W[:, 0] >= AREA_N[0]) & (W[:, 0] <= AREA_N[1]) & (W[:, 1] >= AREA_E[0]) & (W[:, 1] <= AREA_E[1])
    W, ii, jj = W[inside], ii[inside], jj[inside]
    h_est = -W[:, 2]
    h_centre = world.height_at(W[:, 0], W[:, 1])
    # the highest DEM point within the cell (its footprint in the world, scaled)
    half = 0.5 * hm.cell_m * s
    r = np.round((W[:, 0:1] + np.linspace(-half, half, 5)[None, :] - world.north0_m) / world.m_per_px).astype(int)
    c = np.round((W[:, 1:2] + np.linspace(-half, half, 5)[None, :] - world.east0_m) / world.m_per_px).astype(int)
    r = np.clip(r, 0, world.shape[0] - 1)
    c = np.clip(c, 0, world.shape[1] - 1)
    block = world.height_m[r[:, :, None], c[:, None, :]].reshape(len(W), -1)
    h_top, h_low = block.max(axis=1), block.min(axis=1)
    e_c, e_t = h_est - h_centre, h_est - h_top
    # against the range of the DEM within the cell: a cell across a wall holds both the roof and the
    # ground, and either is right for it (the centre's value flips with a millimetre's offset)
    e_r = np.where(h_est > h_top, h_est - h_top, np.where(h_est < h_low, h_est - h_low, 0.0))
    step = (h_top - h_low) > 0.3                       # cells across a step of the DEM (a wall, a roof edge)
    area = (AREA_N[1] - AREA_N[0]) * (AREA_E[1] - AREA_E[0])
    out = {"observed_share": float(len(W) * (hm.cell_m * s) ** 2 / area),
           "rms_vs_centre_m": float(np.sqrt(np.mean(e_c ** 2))), "p95_vs_centre_m": float(np.percentile(np.abs(e_c), 95)),
           "rms_vs_cell_top_m": float(np.sqrt(np.mean(e_t ** 2))), "p95_vs_cell_top_m": float(np.percentile(np.abs(e_t), 95)),
           "rms_vs_cell_range_m": float(np.sqrt(np.mean(e_r ** 2))),
           "p95_vs_cell_range_m": float(np.percentile(np.abs(e_r), 95)),
           "step_cells_share": float(step.mean()),
           "rms_vs_centre_off_steps_m": float(np.sqrt(np.mean(e_c[~step] ** 2))) if (~step).any() else float("nan"),
           "rms_vs_centre_on_steps_m": float(np.sqrt(np.mean(e_c[step] ** 2))) if step.any() else float("nan"),
           "bias_m": float(np.median(e_c))}
    if texture is not None and hasattr(texture, "cell_grey"):
        g = texture.cell_grey[ii, jj].astype(float)
        ok = np.isfinite(g)
        truth = world.texture[np.clip(np.round((W[:, 0] - world.north0_m) / world.m_per_px).astype(int), 0,
                                      world.shape[0] - 1),
                              np.clip(np.round((W[:, 1] - world.east0_m) / world.m_per_px).astype(int), 0,
                                      world.shape[1] - 1)].astype(float)
        A = np.column_stack([g[ok], np.ones(ok.sum())])
        coef, *_ = np.linalg.lstsq(A, truth[ok], rcond=None)
        out["texture_mad"] = float(np.mean(np.abs(g[ok] - truth[ok])))
        out["texture_mad_fitted"] = float(np.mean(np.abs(A @ coef - truth[ok])))
        out["texture_share"] = float(ok.mean())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", default="runs/bench-team", help="team recording (made if absent)")
    ap.add_argument("--map", help="map folder built from it (built if absent)")
    ap.add_argument("--seed", type=int, help="the recording's world seed (default: its record.json, else 1)")
    args = ap.parse_args(argv)
    data = Path(args.data)
    sfly = [sys.executable, "-m", "tools.cli"]
    if not data.exists():
        t0 = time.perf_counter()
        subprocess.run([*sfly, "record", "--vehicles", "3", "--out", str(data)], check=True, cwd=ROOT)
        print(f"recorded {data} in {time.perf_counter() - t0:.0f} s")
    out = Path(args.map) if args.map else data.with_name(data.name + "-map")
    res = None
    t0 = time.perf_counter()
    from groundstation.mapper import map_recording
    res = map_recording(data, out)
    wall = time.perf_counter() - t0
    from bridge.worldgen import firefighter_area
    seed = args.seed
    meta = data / "record.json"
    if seed is None and meta.is_file():
        seed = json.loads(meta.read_text()).get("seed")
    world = firefighter_area(seed if seed is not None else 1)
    m = res.sparse
    kf = keyframe_figures(m)
    align = kf.pop("_align")
    cl = closure_figures(m)
    print(f"map of {data}: {len(m.vehicles)} vehicles, {m.n} keyframes, components {res.components}")
    print(f"keyframes: merged map RMS {kf['merged_rms_m'] * 100:.1f} cm, max {kf['merged_max_m'] * 100:.1f} cm "
          f"(one Sim3 to the world, scale {kf['sim3_scale']:.4f})")
    for name, f in kf["per_vehicle"].items():
        print(f"  {name}: VO alone RMS {f['vo_rms_m'] * 100:.1f} cm max {f['vo_max_m'] * 100:.1f} cm; in the merged map "
              f"RMS {f.get('merged_rms_m', float('nan')) * 100:.1f} cm max {f.get('merged_max_m', float('nan')) * 100:.1f} cm")
    print(f"loop closures: {cl['within']} within vehicles ({cl['false_within']} false), {cl['between']} between "
          f"({cl['false_between']} false); worst {cl['worst_m'] * 100:.1f} cm / {cl['worst_deg']:.2f} deg; "
          f"pairs merged {res.stats['closures']['pairs']}")
    hf = {}
    if res.heightmap is not None:
        hf = height_figures(res.heightmap, world, align, res.texture)
        print(f"height map: {hf['observed_share'] * 100:.1f} % of the 42 x 32 m area observed; error vs the DEM at "
              f"cell centres RMS {hf['rms_vs_centre_m'] * 100:.1f} cm p95 {hf['p95_vs_centre_m'] * 100:.1f} cm; vs the "
              f"cell's highest point RMS {hf['rms_vs_cell_top_m'] * 100:.1f} cm p95 {hf['p95_vs_cell_top_m'] * 100:.1f} cm;"
              f" median bias {hf['bias_m'] * 100:.1f} cm")
        print(f"  against the DEM's range within each cell: RMS {hf['rms_vs_cell_range_m'] * 100:.1f} cm p95 "
              f"{hf['p95_vs_cell_range_m'] * 100:.1f} cm; {hf['step_cells_share'] * 100:.1f} % of the cells lie across a "
              f"step of the DEM (> 0.3 m within the cell): at their centres RMS "
              f"{hf['rms_vs_centre_on_steps_m'] * 100:.0f} cm, at the other cells' RMS "
              f"{hf['rms_vs_centre_off_steps_m'] * 100:.1f} cm")
        if "texture_mad" in hf:
            print(f"texture: mean abs difference to the orthophoto {hf['texture_mad']:.1f} grey levels "
                  f"({hf['texture_mad_fitted']:.1f} after one gain/offset fit) over {hf['texture_share'] * 100:.0f} % "
                  "of the observed cells")
    print("wall time per stage: " + ", ".join(f"{k} {v:.1f} s" for k, v in res.timings_s.items())
          + f"; total {wall:.1f} s")
    (out / "bench.json").write_text(json.dumps({"keyframes": kf, "closures": cl, "heightmap": hf,
                                                "timings_s": res.timings_s, "wall_s": wall}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
