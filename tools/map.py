"""`sfly map DIR --out MAP`: the ground station's mapper over a recorded team (DIR/mav1, mav2, ...,
each a EuRoC folder with its VO keyframes in mav0/vo0/), or over one vehicle's folder.

Writes into MAP (docs/formats.md): map.sqlite (the sparse map and the word index),
keyframes/<vehicle>.tum, heightmap.npy + heightmap.json + heightmap.png, the textured mesh
(mesh.obj, mesh.mtl, texture.png), the paper's figures (fig17_posegraphs.png,
fig18_merged.png, fig19_heightmap.png, fig10_top.png, fig10_side.png), map.rrd (points, mesh,
cameras) and summary.json; prints one line.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from common.files import atomic_write, save_figure, write_manifest

log = logging.getLogger(__name__)

COLOURS = ("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink")


def register(sub) -> None:
    p = sub.add_parser("map", help="build the 3-D map of a recorded team (ground station, offline)")
    p.add_argument("folder", help="a recording: DIR/mav1, DIR/mav2, ... (sfly record --vehicles N), or one vehicle's")
    p.add_argument("--out", required=True, help="map folder to write")
    p.add_argument("--no-dense", action="store_true", help="the sparse map only (no height map, mesh, texture)")
    p.set_defaults(func=cmd_map)


def cmd_map(args) -> int:
    import time
    from groundstation.mapper import map_recording
    t0 = time.perf_counter()
    out = Path(args.out)
    conf = {"dense": {"enabled": False}} if args.no_dense else None
    res = map_recording(args.folder, out, conf)
    with _timed(res, "figures"):
        write_figures(res, out)
    with _timed(res, "rerun"):
        write_rerun(res, out / "map.rrd")
    summary = summarise(res, time.perf_counter() - t0)
    atomic_write(out / "summary.json", json.dumps(summary, indent=1) + "\n", fsync=False)
    write_manifest(out, command="map")
    for w in res.warnings:
        log.warning(w)
    print(summary_line(summary))
    return 0


class _timed:
    def __init__(self, res, name):
        self.res, self.name = res, name

    def __enter__(self):
        import time
        self.t0 = time.perf_counter()

    def __exit__(self, *exc):
        import time
        self.res.timings_s[self.name] = time.perf_counter() - self.t0


def summarise(res, wall_s: float) -> dict:
    m = res.sparse
    s = {"vehicles": [v.name for v in m.vehicles], "keyframes": {v.name: len(v.keyframes) for v in m.vehicles},
         "components": res.components, "closures": res.stats["closures"],
         "landmarks": len(m.landmarks or {}), "scale_m_per_unit": res.stats["scale_m_per_unit"],
         "timings_s": {k: round(v, 2) for k, v in res.timings_s.items()}, "wall_s": round(wall_s, 1),
         "warnings": list(res.warnings)}
    if res.heightmap is not None:
        hm = res.heightmap
        s["heightmap"] = {"shape": list(hm.shape), "cell_m": hm.cell_m, "observed_cells": int(hm.observed.sum()),
                          "observed_m2": float(hm.observed.sum() * hm.cell_m ** 2)}
    if "dense" in res.stats:
        s["dense"] = res.stats["dense"]
    return s


def summary_line(s: dict) -> str:
    kf = sum(s["keyframes"].values())
    merged = max(s["components"], key=len)
    alone = [c for c in s["components"] if c is not merged]
    text = (f"map: {len(s['vehicles'])} vehicles, {kf} keyframes, {s['landmarks']} landmarks; "
            f"{s['closures']['within']} loop closures within vehicles, {s['closures']['between']} between; "
            f"merged {'+'.join(merged)}")
    if alone:
        text += "; not merged (no overlap found): " + ", ".join("+".join(c) for c in alone)
    if "heightmap" in s:
        text += f"; height map {s['heightmap']['observed_m2']:.0f} m2"
    return text + f"; {s['wall_s']:.0f} s"


# ---------------------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------------------

def write_figures(res, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    m = res.sparse
    # Fig. 17: each vehicle's pose graph after VO (gravity-aligned, metric), its loop closures
    n = len(m.vehicles)
    fig, axes = plt.subplots(1, n, figsize=(4.5 * n, 4.5), squeeze=False)
    for vi, (ax, v) in enumerate(zip(axes[0], m.vehicles)):
        idx = list(m.indices(vi))
        p = m.T_init[idx][:, :3, 3]
        ax.plot(p[:, 1], p[:, 0], ".-", ms=2, lw=0.6, color=COLOURS[vi % len(COLOURS)])
        for c in m.closures:
            if m.vehicle_of(c.ref) == vi and m.vehicle_of(c.query) == vi:
                a, b = m.T_init[c.ref][:3, 3], m.T_init[c.query][:3, 3]
                ax.plot([a[1], b[1]], [a[0], b[0]], "k-", lw=0.5)
        ax.plot(p[0, 1], p[0, 0], "r^", ms=8, label="start")
        ax.plot(p[-1, 1], p[-1, 0], "rv", ms=8, label="end")
        ax.set_title(f"{v.name}: VO keyframes and loop closures")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_aspect("equal")
        ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    save_figure(fig, out / "fig17_posegraphs.png", dpi=110)
    plt.close(fig)
    # Fig. 18: the merged graph after the bundle adjustment, top and front views
    fig, (top, front) = plt.subplots(1, 2, figsize=(12, 5))
    for vi, v in enumerate(m.vehicles):
        p = m.T_map_cam[list(m.indices(vi))][:, :3, 3]
        top.plot(p[:, 1], p[:, 0], ".-", ms=2, lw=0.6, color=COLOURS[vi % len(COLOURS)], label=v.name)
        front.plot(p[:, 1], -p[:, 2], ".-", ms=2, lw=0.6, color=COLOURS[vi % len(COLOURS)])
    for c in m.closures:
        if m.vehicle_of(c.ref) != m.vehicle_of(c.query) and m.component[c.ref] == m.component[c.query]:
            a, b = m.T_map_cam[c.ref][:3, 3], m.T_map_cam[c.query][:3, 3]
            top.plot([a[1], b[1]], [a[0], b[0]], "k-", lw=0.6)
            front.plot([a[1], b[1]], [-a[2], -b[2]], "k-", lw=0.6)
    top.set(title="merged map: keyframes after global BA (black: closures between vehicles)", xlabel="east (m)",
            ylabel="north (m)")
    top.set_aspect("equal")
    top.legend(fontsize=8)
    front.set(title="front view", xlabel="east (m)", ylabel="up (m)")
    fig.tight_layout()
    save_figure(fig, out / "fig18_merged.png", dpi=110)
    plt.close(fig)
    if res.heightmap is not None:
        from groundstation.mapping.heightmap import save_heightmap_png
        save_heightmap_png(res.heightmap, out / "heightmap.png", title="height map (m)")
        save_heightmap_png(res.heightmap, out / "fig19_heightmap.png", title="Fig. 19: height map of the area (m)")
    if res.texture is not None:
        _texture_views(res, out)


def _texture_views(res, out: Path) -> None:
    """Fig. 10: the textured map from above (the atlas, an orthophoto) and from the side, rendered by
    the bridge's own ray caster over a World made of the height map and its texture."""
    import cv2
    from bridge.camera import HeightFieldRenderer
    from bridge.world import World
    hm, tex = res.heightmap, res.texture
    atlas = tex.atlas[..., 0] if tex.atlas.ndim == 3 else tex.atlas
    k = atlas.shape[0] // hm.shape[0]
    cv2.imwrite(str(out / "fig10_top.png"), np.flipud(atlas))               # north up
    h = cv2.resize(np.nan_to_num(hm.height_m, nan=0.0), (atlas.shape[1], atlas.shape[0]),
                   interpolation=cv2.INTER_NEAREST).astype(np.float32)
    cell = hm.cell_m / k
    world = World(height_m=h, texture=np.where(tex.atlas_valid, atlas, 0).astype(np.uint8), m_per_px=cell,
                  north0_m=hm.north0_m - hm.cell_m / 2 + cell / 2, east0_m=hm.east0_m - hm.cell_m / 2 + cell / 2)
    r = HeightFieldRenderer(world)
    ii, jj = np.nonzero(hm.observed)
    n0, n1 = hm.north0_m + hm.cell_m * ii.min(), hm.north0_m + hm.cell_m * ii.max()
    e0, e1 = hm.east0_m + hm.cell_m * jj.min(), hm.east0_m + hm.cell_m * jj.max()
    W, H, f = 1200, 800, 700.0
    span = max(n1 - n0, e1 - e0)
    back, up = 0.75 * span, 0.45 * span               # south of the observed area, looking north and down
    target = np.array([0.5 * (n0 + n1), 0.5 * (e0 + e1), hm.datum_down_m])
    p = target + np.array([-back, 0.0, -up])
    z = (target - p) / np.linalg.norm(target - p)
    x = np.array([0.0, 1.0, 0.0])
    R = np.column_stack([x, np.cross(z, x), z])      # camera axes in the map frame (OpenCV: x right, y down)
    u, v = np.meshgrid(np.arange(W) + 0.5 - W / 2, np.arange(H) + 0.5 - H / 2)
    rays = np.stack([u / f, v / f, np.ones_like(u)], axis=2)
    rays = (rays / np.linalg.norm(rays, axis=2, keepdims=True)).astype(np.float32)
    img, _ = r.render(R, p, rays)
    cv2.imwrite(str(out / "fig10_side.png"), img)


# ---------------------------------------------------------------------------------------
# Rerun
# ---------------------------------------------------------------------------------------

def write_rerun(res, path: Path) -> None:
    import rerun as rr
    m = res.sparse
    rec = rr.RecordingStream("sfly-hil-map")
    rec.save(str(path))
    rec.log("map", rr.ViewCoordinates.FRD, static=True)
    if m.landmarks:
        P = np.array(list(m.landmarks.values()))
        rec.log("map/landmarks", rr.Points3D(P, radii=0.03, colors=[200, 200, 200]), static=True)
    for vi, v in enumerate(m.vehicles):
        T = m.T_map_cam[list(m.indices(vi))]
        rgb = [int(255 * x) for x in __import__("matplotlib.colors").colors.to_rgb(COLOURS[vi % len(COLOURS)])]
        rec.log(f"map/{v.name}/path", rr.LineStrips3D([T[:, :3, 3]], colors=[rgb]), static=True)
        c = v.cam0
        fx, fy, cx, cy = c.intrinsics
        for k in range(0, len(T), 10):
            q = _quat_xyzw(T[k][:3, :3])
            ent = f"map/{v.name}/keyframe{k}"
            rec.log(ent, rr.Transform3D(translation=T[k][:3, 3], quaternion=q), static=True)
            rec.log(ent, rr.Pinhole(focal_length=[fx, fy], principal_point=[cx, cy], resolution=[c.width, c.height],
                                    image_plane_distance=0.4, camera_xyz=rr.ViewCoordinates.RDF), static=True)
    for c in m.closures:
        a, b = m.T_map_cam[c.ref][:3, 3], m.T_map_cam[c.query][:3, 3]
        rec.log(f"map/closures/{c.ref}_{c.query}", rr.LineStrips3D([[a, b]], colors=[[0, 0, 0]]), static=True)
    if res.mesh is not None:
        me = res.mesh
        colours = None
        if res.texture is not None and hasattr(res.texture, "cell_grey"):
            g = res.texture.cell_grey[me.vertex_cell[:, 0], me.vertex_cell[:, 1]]
            colours = np.repeat(np.nan_to_num(g, nan=128).astype(np.uint8)[:, None], 3, axis=1)
        rec.log("map/mesh", rr.Mesh3D(vertex_positions=me.vertices_m.astype(np.float32),
                                      triangle_indices=me.faces.astype(np.uint32), vertex_colors=colours), static=True)
    rec.flush()
    rec.disconnect()


def _quat_xyzw(R: np.ndarray) -> list[float]:
    from common.rotations import dcm_to_quat
    w, x, y, z = dcm_to_quat(R)
    return [float(x), float(y), float(z), float(w)]
