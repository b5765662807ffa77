"""The mission's report and recording, from its folder (tools.mission): `DIR/report.html`, one
self-contained page (figures embedded as PNG data) with the paper's figures for the run and a
table of the figures, and `DIR/mission.rrd`, one Rerun recording of the whole mission.

Both read only files of the mission folder (summary.json, each vehicle's TUM trajectories, the
map folder's figures and builds, cao/poses.json, the keyframe images the ground station
received), so they can be made again from a finished folder (`python -m tools.mission_report
DIR`). Everything is shown in the world frame: the map frame taken there by the one rigid
alignment of summary.json (`map_to_world`).
"""
from __future__ import annotations

import base64
import html
import json
import logging
import sys
from pathlib import Path

import numpy as np

from common.files import save_figure

log = logging.getLogger(__name__)

COLOURS = ("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink")
MAP_FIGURES = (("fig17_posegraphs.png", "Fig. 17: each vehicle's pose graph before merging"),
               ("fig18_merged.png", "Fig. 18: the merged map (keyframes and loop closures)"),
               ("fig19_heightmap.png", "Fig. 19: the height map"),
               ("fig10_top.png", "Fig. 10: the textured map, from above"),
               ("fig10_side.png", "Fig. 10: the textured map, from the side"))


def _read_tum(path: Path) -> np.ndarray:
    from tools.recorder import read_tum
    try:
        return read_tum(path)
    except (OSError, ValueError):
        return np.zeros((0, 8))


def _alignment(summary: dict) -> tuple[np.ndarray, np.ndarray]:
    a = summary.get("map_to_world")
    if not a:
        return np.eye(3), np.zeros(3)
    return np.asarray(a["R"], float), np.asarray(a["t"], float)


def vehicle_tracks(out: Path, summary: dict) -> dict:
    """name -> (truth world (t, p, q), estimate in the world (t, p), estimate local (t, p), truth local)."""
    R, t = _alignment(summary)
    tracks = {}
    for name in summary.get("per_vehicle", {}):
        f = out / name
        gt, est = _read_tum(f / "groundtruth.tum"), _read_tum(f / "estimate.tum")
        gtl, estl = _read_tum(f / "groundtruth_local.tum"), _read_tum(f / "estimate_local.tum")
        t0 = summary["per_vehicle"][name].get("aligned_s")
        if t0 is not None and len(est):
            est = est[est[:, 0] >= t0]                      # its global estimate: from its first alignment on
        ew = np.column_stack([est[:, 0], est[:, 1:4] @ R.T + t]) if len(est) else np.zeros((0, 4))
        tracks[name] = (gt, ew, estl, gtl)
    return tracks


def _err(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(t, |estimate - truth|) over the estimate's times inside the truth's."""
    if not len(est) or not len(truth):
        return np.zeros((0, 2))
    sel = (est[:, 0] >= truth[0, 0]) & (est[:, 0] <= truth[-1, 0])
    e = est[sel]
    g = np.column_stack([np.interp(e[:, 0], truth[:, 0], truth[:, 1 + i]) for i in range(3)])
    return np.column_stack([e[:, 0], np.linalg.norm(e[:, 1:4] - g, axis=1)])


# --------------------------------------------------------------------------- figures
def plot_errors(path: Path, tracks: dict, summary: dict) -> Path:
    """Drift per vehicle (the onboard estimate in its own first frame against the truth) and the
    global pose error (the estimate in the map frame, aligned once, against the world truth)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    sched = summary.get("schedule", {})
    for k, (name, (gt, ew, estl, gtl)) in enumerate(sorted(tracks.items())):
        c = COLOURS[k % len(COLOURS)]
        d = _err(estl, gtl)
        if len(d):
            axes[0].plot(d[:, 0], d[:, 1], color=c, lw=1.0, label=name)
        g = _err(ew, gt)
        if len(g):
            axes[1].plot(g[:, 0], g[:, 1], color=c, lw=1.0, label=name)
    for ax in axes:
        for (key, label), y in zip((("explore_end_s", "exploration ends"), ("plan_due_s", "CAO paths")), (0.95, 0.85)):
            if key in sched:
                ax.axvline(sched[key], color="grey", ls="--", lw=0.8)
                ax.text(sched[key], ax.get_ylim()[1] * y if ax.get_ylim()[1] > 0 else 0, " " + label,
                        fontsize=7, color="grey", va="top")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="upper left")
    axes[0].set_ylabel("drift (m)\nonboard estimate vs truth")
    axes[0].set_title("Drift per vehicle, in its first local frame (global updates re-anchor it)")
    axes[1].set_ylabel("global pose error (m)")
    axes[1].set_title("Global pose error: the map frame aligned once to the world, the same for every vehicle")
    axes[1].set_xlabel("simulation time (s)")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def plot_team(path: Path, tracks: dict, summary: dict, poses: dict | None) -> Path:
    """The team from above in the world frame: true tracks, estimates, CAO poses."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    R, t = _alignment(summary)
    fig, ax = plt.subplots(figsize=(7, 7))
    for k, (name, (gt, ew, _, _)) in enumerate(sorted(tracks.items())):
        c = COLOURS[k % len(COLOURS)]
        if len(gt):
            ax.plot(gt[:, 2], gt[:, 1], color=c, lw=1.2, label=f"{name} truth")
        if len(ew):
            ax.plot(ew[:, 2], ew[:, 1], color=c, lw=0.8, ls="--", label=f"{name} estimate (map, aligned)")
    if poses:
        for v in poses.get("vehicles", []):
            p = np.array([v["north_m"], v["east_m"], v["down_m"]]) @ R.T + t
            ax.plot(p[1], p[0], "r*", ms=14)
        for path_k in poses.get("paths", []):
            P = np.asarray(path_k, float).reshape(-1, 3) @ R.T + t
            ax.plot(P[:, 1], P[:, 0], "r:", lw=1.0)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best")
    ax.set_title("The team in the world frame (red stars: CAO's surveillance poses)")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- the page
def _img(path: Path, caption: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return (f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>\n")


def _fmt(x) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.3f}"
    return html.escape(str(x))


def figure_rows(summary: dict) -> list[tuple[str, str]]:
    s = summary
    rows = [("vehicles", s.get("vehicles")), ("simulated time (s)", s.get("sim_time_s")),
            ("wall time (s)", s.get("wall_time_s")), ("real-time factor", s.get("real_time_factor")),
            ("global pose error RMS (m)", s.get("global_pose_error_rms_m")),
            ("global pose error max (m)", s.get("global_pose_error_max_m")),
            ("worst distance to its CAO pose (m)", s.get("cao_pose_error_max_m")),
            ("all at their CAO poses (0.3 m)", s.get("all_at_cao_poses"))]
    m = s.get("map") or {}
    rows += [("map keyframes", m.get("keyframes")), ("map components", m.get("components")),
             ("loop closures", (m.get("closures") or {}).get("between")),
             ("final map build (s, wall)", m.get("wall_s"))]
    c = s.get("cao") or {}
    rows += [("CAO visible share", c.get("visible_share")), ("CAO start visible share", c.get("start_visible_share")),
             ("CAO J", c.get("J")), ("CAO order", c.get("order"))]
    return [(k, _fmt(v)) for k, v in rows]


def write_report(out: Path, summary: dict | None = None) -> Path:
    out = Path(out)
    summary = summary or json.loads((out / "summary.json").read_text())
    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    tracks = vehicle_tracks(out, summary)
    poses = None
    if (out / "cao" / "poses.json").is_file():
        poses = json.loads((out / "cao" / "poses.json").read_text())
    parts = [plot_errors(figs / "errors.png", tracks, summary), plot_team(figs / "team.png", tracks, summary, poses)]
    body = ["<h2>Navigation</h2>\n", _img(parts[0], "Drift per vehicle and global pose error"),
            _img(parts[1], "The team in the world frame")]
    missing = []
    body.append("<h2>The map</h2>\n")
    for name, caption in MAP_FIGURES:
        p = out / "map" / name
        if p.is_file():
            body.append(_img(p, caption))
        else:
            missing.append(f"map/{name}")
    body.append("<h2>Coverage</h2>\n")
    p = out / "cao" / "fig20_coverage.png"
    if p.is_file():
        body.append(_img(p, "Fig. 20: the coverage of CAO's surveillance poses"))
    else:
        missing.append("cao/fig20_coverage.png")
    table = "".join(f"<tr><th>{k}</th><td>{v}</td></tr>\n" for k, v in figure_rows(summary))
    pv = summary.get("per_vehicle", {})
    cols = ("landed", "final_drift_local_m", "global_pose_error_rms_m", "cao_pose_error_m", "path_length_m",
            "keyframes_sent", "localised", "vo_losses", "real_time_factor")
    vt = "<tr><th>vehicle</th>" + "".join(f"<th>{c}</th>" for c in cols) + "</tr>\n"
    for name, v in sorted(pv.items()):
        vt += f"<tr><th>{name}</th>" + "".join(f"<td>{_fmt(v.get(c))}</td>" for c in cols) + "</tr>\n"
    notes = ""
    if missing or summary.get("missing") or summary.get("failures"):
        items = [f"missing: {m}" for m in missing + list(summary.get("missing", []))]
        items += [f"{k}: {v}" for k, v in (summary.get("failures") or {}).items()]
        notes = "<h2>What is missing</h2><ul>" + "".join(f"<li>{html.escape(i)}</li>" for i in items) + "</ul>\n"
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>sfly-hil mission</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}}
table{{border-collapse:collapse;margin:1em 0;font-size:85%}}td,th{{border:1px solid #ccc;padding:3px 6px;text-align:left}}
.wide{{overflow-x:auto}}
figure{{margin:1em 0}}img{{max-width:100%}}figcaption{{font-size:90%;color:#555}}</style></head>
<body><h1>sfly-hil mission: {summary.get('vehicles')} vehicles, seed {summary.get('seed')}</h1>
<p>Three FireFlies explore on vision alone, the ground station localises them in one map and maps the
area from their keyframes, CAO places them for surveillance (Scaramuzza et al. 2014, Figs. 16-20).</p>
<h2>Figures</h2><table>{table}</table>
<h2>Per vehicle</h2><div class="wide"><table>{vt}</table></div>
{notes}{''.join(body)}
</body></html>
"""
    path = out / "report.html"
    path.write_text(page)
    return path


# --------------------------------------------------------------------------- the recording
def write_recording(out: Path, summary: dict | None = None) -> Path:
    """DIR/mission.rrd: every vehicle (true pose, estimate, keyframe images), the map as its builds
    grew it, the final map's landmarks and mesh, CAO's poses and paths; world frame."""
    import rerun as rr
    out = Path(out)
    summary = summary or json.loads((out / "summary.json").read_text())
    R, t = _alignment(summary)
    path = out / "mission.rrd"
    rec = rr.RecordingStream("sfly-hil-mission")
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.FRD, static=True)
    for k, (name, (gt, ew, _, _)) in enumerate(sorted(vehicle_tracks(out, summary).items())):
        ent = f"world/{name}"
        if len(gt):
            rec.send_columns(ent, indexes=[rr.TimeColumn("sim_time", duration=gt[:, 0])],
                             columns=rr.Transform3D.columns(translation=gt[:, 1:4], quaternion=gt[:, [5, 6, 7, 4]]))
            rec.log(f"{ent}/body", rr.Boxes3D(half_sizes=[[0.25, 0.25, 0.05]]), static=True)
            rec.log(f"world/truth/{name}", rr.LineStrips3D([gt[::10, 1:4]]), static=True)
        if len(ew):
            rec.send_columns(f"world/estimate/{name}", indexes=[rr.TimeColumn("sim_time", duration=ew[:, 0])],
                             columns=rr.Points3D.columns(positions=ew[:, 1:4]))
        _keyframe_images(rec, out / "map" / "received" / name, ent)
    _map_builds(rec, out / "map", R, t)
    poses_path = out / "cao" / "poses.json"
    if poses_path.is_file():
        poses = json.loads(poses_path.read_text())
        P = np.array([[v["north_m"], v["east_m"], v["down_m"]] for v in poses["vehicles"]], float) @ R.T + t
        rec.set_time("sim_time", duration=float(summary.get("schedule", {}).get("plan_due_s", 0.0)))
        rec.log("world/cao/poses", rr.Points3D(P, colors=[[255, 0, 0]], radii=0.4,
                                               labels=[f"pose {k + 1}" for k in range(len(P))]))
        for k, pth in enumerate(poses.get("paths", [])):
            rec.log(f"world/cao/paths/{k + 1}", rr.LineStrips3D([np.asarray(pth, float).reshape(-1, 3) @ R.T + t]))
    rec.flush()
    rec.disconnect()
    return path


def _keyframe_images(rec, folder: Path, ent: str) -> None:
    import rerun as rr
    import yaml
    cam = folder / "mav0" / "cam0"
    if not (cam / "data.csv").is_file():
        return
    try:
        y = yaml.safe_load((cam / "sensor.yaml").read_text())
        fx, fy, cx, cy = y["intrinsics"]
        w, h = y["resolution"]
        T = np.asarray(y["T_BS"]["data"], float).reshape(4, 4)
        rec.log(f"{ent}/cam0", rr.Pinhole(image_from_camera=[[fx, 0, cx], [0, fy, cy], [0, 0, 1]], resolution=[w, h],
                                          camera_xyz=rr.ViewCoordinates.RDF), static=True)
        rec.log(f"{ent}/cam0", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError):
        pass
    for line in (cam / "data.csv").read_text().splitlines():
        if line.startswith("#") or "," not in line:
            continue
        t_ns, name = line.split(",", 1)
        p = cam / "data" / name.strip()
        if p.is_file():
            rec.set_time("sim_time", duration=int(t_ns) * 1e-9)
            rec.log(f"{ent}/cam0", rr.EncodedImage(contents=p.read_bytes(), media_type="image/png"))


def _map_builds(rec, folder: Path, R: np.ndarray, t: np.ndarray) -> None:
    """Each build's keyframe positions at the time it was built over, then the final map."""
    import rerun as rr
    sj = folder / "summary.json"
    builds = sorted((int(p.name), p) for p in (folder / "builds").glob("*") if p.name.isdigit()) \
        if (folder / "builds").is_dir() else []
    times = {}
    try:
        times = {b["index"]: b["T_s"] for b in json.loads((folder.parent / "summary.json").read_text())
                 ["ground_station"]["builds"]}
    except (OSError, KeyError, TypeError, ValueError):
        pass
    for j, p in builds + [(max([j for j, _ in builds], default=0) + 1, folder)]:
        pts = []
        for tum in sorted((p / "keyframes").glob("*.tum")) if (p / "keyframes").is_dir() else []:
            d = _read_tum(tum)
            if len(d):
                pts.append(d[:, 1:4] @ R.T + t)
        if not pts:
            continue
        rec.set_time("sim_time", duration=float(times.get(j, 0.0)))
        rec.log("world/map/keyframes", rr.Points3D(np.vstack(pts), radii=0.08, colors=[[40, 120, 220]]))
    if sj.is_file():
        rec.log("world/map/summary", rr.TextDocument(sj.read_text(), media_type="text/plain"), static=True)
    mesh = folder / "mesh.obj"
    if mesh.is_file():
        V, F = [], []
        for line in mesh.read_text().splitlines():
            if line.startswith("v "):
                V.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                F.append([int(x.split("/")[0]) - 1 for x in line.split()[1:4]])
        if V and F:
            rec.log("world/map/mesh", rr.Mesh3D(vertex_positions=(np.asarray(V) @ R.T + t).astype(np.float32),
                                                triangle_indices=np.asarray(F, np.uint32)), static=True)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m tools.mission_report DIR", file=sys.stderr)
        return 2
    out = Path(argv[0])
    write_report(out)
    write_recording(out)
    print(f"{out / 'report.html'}, {out / 'mission.rrd'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
