"""The ground station's mapper: several vehicles' keyframes and stereo frames into one map.

Stages, in order (each a module of groundstation.mapping with its DEFAULT_CONF):

1. keyframes: each vehicle's VO keyframes into the store (groundstation.keyframes), in the
   order a live stream delivers them;
2. closures: each keyframe queries the place index of those before it, verified matches are
   loop closures (groundstation.mapping.closures); the index is the map file's `place_` tables;
3. scale: each vehicle's metres per VO unit from its stereo pair (groundstation.mapping.scale);
4. pose graph: vehicles gravity-aligned, scaled, joined by their closures, optimised
   (groundstation.mapping.posegraph);
5. bundle adjustment over every keyframe and landmark (groundstation.mapping.bundle);
6. the sparse map into MAP/map.sqlite (groundstation.mapdb), keyframe poses as TUM;
7. dense: every stereo frame's pose from its keyframe, SGBM points into the occupancy grid,
   the height map, its mesh, the texture (groundstation.mapping.stereo ... texture).

Offline (`sfly map DIR`) `map_recording` runs them over recorded folders; online a `Mapper`
takes keyframes as they arrive (`add_keyframes`) and builds on demand (`build`): the same code.
Nothing here plots or prints; tools/map.py does (figures, Rerun, the summary line).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.errors import SflyError
from groundstation import mapdb
from groundstation.keyframes import MapInputError, VehicleData, calibration_differences, find_vehicles, load_vehicle
from groundstation.mapping import bundle, closures, posegraph, scale

log = logging.getLogger(__name__)

DEFAULT_CONF = {
    "workers": 0,                     # processes for the stereo matching (0: one per core)
    "closures": {},
    "scale": {},
    "posegraph": {},
    "bundle": {},
    "dense": {
        "enabled": True,
        "cell_m": 0.1,
        "stereo_every": 1,            # every n-th stereo frame into the grid
        "margin_m": 14.0,             # the grid reaches this far beyond the keyframes' positions
        "threshold": 0.5,
        "min_hits": 5,
        "free_every": 4,
        "texture": True,
    },
}


def _stereo_job(job):
    """One stereo frame's points in the left camera's frame (in a worker process)."""
    from groundstation.mapping.stereo import stereo_rig
    left, right, lpath, rpath = job
    try:
        from companion.euroc import EurocReader
        L, R = EurocReader.load(lpath), EurocReader.load(rpath)
        c = stereo_rig(left, right).cloud(L, R)
    except SflyError as exc:
        return None, str(exc)
    return (c.points_m, c.grey), None


@dataclass
class MapResult:
    sparse: posegraph.SparseMap
    stats: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    heightmap: object | None = None
    mesh: object | None = None
    texture: object | None = None
    components: list = field(default_factory=list)   # lists of vehicle names mapped together


class _Timer:
    def __init__(self, out: dict):
        self.out = out

    def __call__(self, name: str):
        timer = self

        class _T:
            def __enter__(self):
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                timer.out[name] = timer.out.get(name, 0.0) + time.perf_counter() - self.t0
        return _T()


class Mapper:
    """The stages over vehicles whose keyframes arrive in any interleaving."""

    def __init__(self, out: Path | str, conf: dict | None = None, vocabulary=None):
        from groundstation.place.index import PlaceIndex
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.conf = {k: ({**v, **(conf or {}).get(k, {})} if isinstance(v, dict) else v)
                     for k, v in DEFAULT_CONF.items()}
        self.db = mapdb.create(self.out / "map.sqlite")
        self.index = PlaceIndex(self.db, vocabulary)
        self.detector = closures.ClosureDetector(self.index, self.conf["closures"])
        self.vehicles: list[VehicleData] = []
        self.timings: dict[str, float] = {}
        self._time = _Timer(self.timings)
        self.warnings: list[str] = []

    def add_vehicle(self, v: VehicleData) -> int:
        """A vehicle; its keyframes already in `v.keyframes` are not yet indexed (see add_keyframes)."""
        self.vehicles.append(v)
        return self.detector.add_vehicle(v)

    def add_keyframes(self, vi: int, records) -> int:
        """Keyframes of vehicle vi as they arrive: stored, queried for closures, indexed."""
        v = self.vehicles[vi]
        n = 0
        with self._time("closures"):
            for r in records:
                if v.add([r]):
                    self.detector.add(vi, len(v.keyframes) - 1)
                    n += 1
        return n

    def index_stored(self) -> None:
        """Offline: every vehicle's stored keyframes through the closure stage, in arrival order."""
        with self._time("closures"):
            for vi, k in closures.arrival_order(self.vehicles):
                self.detector.add(vi, k)
        self.index.commit()

    # ------------------------------------------------------------------ build
    def build(self) -> MapResult:
        conf = self.conf
        vs = self.vehicles
        offsets = list(np.cumsum([0] + [len(v.keyframes) for v in vs[:-1]]))
        with self._time("stereo"):
            self._stereo_clouds()
        with self._time("scale"):
            scales = [self._scale(vi) for vi in range(len(vs))]
        cl = closures.to_closures(self.detector.closures, offsets, lambda vi, k: scales[vi](vs[vi].keyframes[k].t_ns))
        with self._time("pose graph"):
            m = posegraph.initial_map(vs, scales, cl, offsets)
            pg = posegraph.optimise_pose_graph(m, conf["posegraph"])
        with self._time("bundle adjustment"):
            ba = bundle.bundle_adjust(m, conf["bundle"])
        res = MapResult(m, timings_s=self.timings, warnings=self.warnings)
        res.components = [[v.name for vi, v in enumerate(vs) if m.component[m.offsets[vi]] == c]
                          for c in sorted({int(m.component[o]) for o in m.offsets})]
        res.stats = {"posegraph": pg, "bundle": ba, "closures": self._closure_counts(m),
                     "closure_stats": vars(self.detector.stats),
                     "scale_m_per_unit": {v.name: float(np.median([scales[vi](k.t_ns) for k in v.keyframes]))
                                          for vi, v in enumerate(vs)}}
        with self._time("write sparse"):
            self._write_sparse(m)
        with self._time("dense"):
            self._dense(res)
        return res

    def _stereo_clouds(self) -> None:
        """Every vehicle's stereo frames matched once (in `workers` processes; the same points
        whatever their number): self.clouds[vi] = [(t_ns, points (N, 3) left camera frame, grey)]."""
        import os
        jobs, where = [], []
        for vi, v in enumerate(self.vehicles):
            if v.stereo is None:
                continue
            reader = v.reader()
            rights = dict(reader.frames(v.stereo[1].name))
            for t, lpath in reader.frames(v.stereo[0].name):
                if t in rights:
                    jobs.append((v.stereo[0], v.stereo[1], lpath, rights[t]))
                    where.append((vi, t))
        workers = int(self.conf["workers"]) or (os.cpu_count() or 1)
        if workers > 1 and len(jobs) > 8:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
                results = list(pool.map(_stereo_job, jobs, chunksize=4))
        else:
            results = [_stereo_job(j) for j in jobs]
        self.clouds = {vi: [] for vi in range(len(self.vehicles))}
        bad = []
        for (vi, t), (cloud, err) in zip(where, results):
            if cloud is None:
                bad.append(err)
            else:
                self.clouds[vi].append((t, *cloud))
        if bad:
            self.warnings.append(f"{len(bad)} stereo frames unreadable and skipped (first: {bad[0]})")

    def _scale(self, vi: int) -> scale.ScaleTrack:
        v = self.vehicles[vi]
        if v.stereo is None:
            raise MapInputError(f"{v.name}: no stereo pair (cam1 + cam2) in {v.folder}: the metric scale is unknown")
        try:
            return scale.vehicle_scale(v, ((t, P) for t, P, _ in self.clouds[vi]), self.conf["scale"])
        except scale.ScaleError as exc:
            raise MapInputError(str(exc)) from None

    def _closure_counts(self, m: posegraph.SparseMap) -> dict:
        within = sum(m.vehicle_of(c.ref) == m.vehicle_of(c.query) for c in m.closures)
        pairs = sorted({tuple(sorted((m.vehicles[m.vehicle_of(c.ref)].name, m.vehicles[m.vehicle_of(c.query)].name)))
                        for c in m.closures if m.vehicle_of(c.ref) != m.vehicle_of(c.query)})
        return {"within": int(within), "between": len(m.closures) - int(within), "pairs": [list(p) for p in pairs]}

    def _write_sparse(self, m: posegraph.SparseMap) -> None:
        from common.rotations import dcm_to_quat
        from companion.euroc import ns_to_seconds_text
        mapdb.write_sparse(self.db, m, lambda c: "within" if m.vehicle_of(c.ref) == m.vehicle_of(c.query) else "between")
        folder = self.out / "keyframes"
        folder.mkdir(exist_ok=True)
        for vi, v in enumerate(m.vehicles):
            lines = [f"# {v.name} keyframes after the bundle adjustment: T_map_body (map frame NED, metres; body "
                     "FRD); simulation time, s\n# timestamp tx ty tz qx qy qz qw\n"]
            for g in m.indices(vi):
                T = m.T_map_body(g)
                w, x, y, z = dcm_to_quat(T[:3, :3])
                lines.append(f"{ns_to_seconds_text(m.keyframe(g).t_ns)} {T[0, 3]:.6f} {T[1, 3]:.6f} {T[2, 3]:.6f} "
                             f"{x:.9f} {y:.9f} {z:.9f} {w:.9f}\n")
            (folder / f"{v.name}.tum").write_text("".join(lines))

    # ------------------------------------------------------------------ dense
    def frame_pose(self, m: posegraph.SparseMap, vi: int, t_ns: int) -> np.ndarray | None:
        """T_map_cam0 of vehicle vi's cam0 frame at t_ns: its VO pose relative to the nearest
        keyframe (in metres by that keyframe's scale), on the keyframe's map pose; None where the VO
        had no pose."""
        v = m.vehicles[vi]
        ft, fT = v.frame_t_ns, v.frame_T_world_cam
        j = int(np.clip(np.searchsorted(ft, t_ns), 0, len(ft) - 1))
        if ft[j] != t_ns or not np.all(np.isfinite(fT[j])):
            return None
        kf_t = self._kf_t.setdefault(vi, np.array([k.t_ns for k in v.keyframes]))
        k = int(np.argmin(np.abs(kf_t - t_ns)))
        g = m.offsets[vi] + k
        D = np.linalg.inv(v.keyframes[k].T_world_cam) @ fT[j]
        D[:3, 3] *= m.scale_m[g]
        return m.T_map_cam[g] @ D

    def _dense(self, res: MapResult) -> None:
        from groundstation.mapping import heightmap, mesh
        from groundstation.mapping.occupancy import GridSpec, OccupancyConfig, OccupancyGrid
        m, dc = res.sparse, self.conf["dense"]
        if not dc["enabled"]:
            return
        self._kf_t = {}
        main = int(m.component[0])
        frames = []                                       # (points in the map frame, origin)
        for vi, v in enumerate(m.vehicles):
            if int(m.component[m.offsets[vi]]) != main or v.stereo is None:
                continue
            T_c0_left = np.linalg.inv(v.T_body_cam0) @ np.asarray(v.stereo[0].T_BS, float)
            for n, (t, P, _grey) in enumerate(self.clouds.get(vi, [])):
                T0 = self.frame_pose(m, vi, t)
                if n % int(dc["stereo_every"]) or T0 is None or not len(P):
                    continue
                T = T0 @ T_c0_left
                frames.append((P @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32), T[:3, 3]))
        if not frames:
            self.warnings.append("no stereo frame has a pose: no height map")
            return
        centres = np.array([o for _, o in frames])
        # the datum: the ground, the lowest surface each frame sees (90th percentile of its points' down)
        ground = float(np.median([np.percentile(P[:, 2], 90) for P, _ in frames]))
        lo = centres[:, :2].min(axis=0) - dc["margin_m"]
        hi = centres[:, :2].max(axis=0) + dc["margin_m"]
        spec = GridSpec((float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1])),
                        (float(min(centres[:, 2].min(), ground - 12.0)), float(ground + 1.5)), dc["cell_m"])
        grid = OccupancyGrid(spec, OccupancyConfig(free_every=int(dc["free_every"])))
        for P, o in frames:
            grid.insert(P, o)
        hm = heightmap.extract_heightmap(grid, threshold=dc["threshold"], min_hits=dc["min_hits"], datum_down_m=ground)
        heightmap.save_heightmap(hm, self.out)
        res.heightmap = hm
        res.mesh = mesh.heightmap_mesh(hm)
        res.stats["dense"] = {"stereo_frames": len(frames), "grid_shape": list(spec.shape),
                              "observed_cells": int(hm.observed.sum()), "datum_down_m": ground}
        if dc["texture"]:
            self._texture(res, main)

    def _texture(self, res: MapResult, main: int) -> None:
        from companion.euroc import EurocReader
        from groundstation.mapping.texture import TextureBuilder, View, write_obj
        m = res.sparse
        b = TextureBuilder(res.heightmap, res.mesh)
        bad = 0
        for vi, v in enumerate(m.vehicles):
            if int(m.component[m.offsets[vi]]) != main:
                continue
            paths = dict(v.reader().frames(v.cam0.name))
            for g in m.indices(vi):
                path = paths.get(m.keyframe(g).t_ns)
                try:
                    img = EurocReader.load(path) if path is not None else None
                except SflyError:
                    img = None
                if img is None:
                    bad += 1
                    continue
                b.add(View(img, v.cam0, m.T_map_cam[g]))
        if bad:
            self.warnings.append(f"{bad} keyframe images missing or unreadable (not used for the texture)")
        res.texture = b.result()
        write_obj(res.texture, self.out, "mesh")


def map_recording(root: Path | str, out: Path | str, conf: dict | None = None, vocabulary=None) -> MapResult:
    """`sfly map DIR --out MAP`: every vehicle folder under DIR mapped into MAP."""
    folders = find_vehicles(root)
    mapper = Mapper(out, conf, vocabulary)
    with mapper._time("load"):
        for f in folders:
            mapper.add_vehicle(load_vehicle(f))
    mapper.warnings.extend(calibration_differences(mapper.vehicles))
    mapper.index_stored()
    return mapper.build()
