"""The ground station live (the mission): the team's keyframes and images over the ground link
into one map as they arrive, every keyframe localised against the map of its time, and at the
end of the exploration the full map, CAO's surveillance poses and each vehicle's path there.

Stages with files between them, as offline (`sfly map`):

1. inbox: what each vehicle sends (groundstation.link: KEYFRAME, IMAGE) is written as it
   arrives into OUT/received/<vehicle>/, a EuRoC folder with the VO's vo0/ (the layout
   `sfly record` writes and `sfly map` reads): the keyframes, their cam0 images, the stereo
   pairs with cam0's VO pose at their stamps. Each stereo pair is matched once, on arrival.
2. builds: at simulation times T_1 = first_build_s, T_2 = T_1 + build_every_s, ... the sparse
   map (groundstation.mapper stages 2-6: closures, scale, pose graph, bundle adjustment) over
   everything that arrived stamped before T_j: one Mapper for the mission, the keyframes
   stamped in [T_(j-1), T_j) joining it in stamp order (their closures found then, against
   those before them, once), its sparse map copied into OUT/builds/<j>/; the last build, at the
   exploration's end, with the dense stages (height map, mesh, texture) into OUT itself.
3. localisation: a keyframe stamped t is localised (groundstation.localiser) against the
   latest build j with T_j + build_latency_s <= t; none yet: refused.
4. coverage: CAO (the `solve` given, tools.cao.solve, over the final height map, from the vehicles' positions in
   the map frame) and one path per vehicle (groundstation.paths), sent as PLANs; each due at
   its departure in the planner's order, the flights overlapped where they keep apart
   (groundstation.paths.stagger), the landing `hold_s` after the last should have arrived.

Time and reproducibility. Everything here is decided in simulation time: build j waits until
every vehicle still connected has told a clock past T_j (its HEARTBEAT; a vehicle's messages
arrive in order, each stamped no later than the clock it tells next), so it holds exactly what
was stamped before T_j whatever the wall time; a keyframe waits in its queue until its build is
there (GroundServer's `ready`), and the vehicle waits for its answer (companion.ground_nav), so
the same mission gives the same answers. A vehicle whose link closes drops out of the barrier.
"""
from __future__ import annotations

import functools
import json
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.errors import SflyError
from groundstation.mapper import Mapper

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LiveConfig:
    first_build_s: float = 30.0       # simulation time of the first sparse build
    build_every_s: float = 30.0       # then this often
    build_latency_s: float = 5.0      # a build is used for keyframes stamped this long after its T
    explore_end_s: float = math.inf   # the final build (dense, CAO) over everything before this
    plan_due_s: float = math.inf      # the first vehicle flies its CAO path from then
    hold_s: float = 10.0              # every vehicle at its pose this long before the landing
    plan_speed_mps: float = 2.0       # as the exploration's (2.5 m/s), a little slower: the poses are the goal
    plan_climb_mps: float | None = 0.7    # up and down along the paths (a downward camera's VO loses a fast climb)
    plan_margin_s: float = 4.0        # after the arrivals: before a vehicle that waits for them, and the hold
    vehicles: int = 3                 # CAO places this many (those that are still flying, at most)
    seed: int = 1


@dataclass
class Inbox:
    """One vehicle's data as it arrived (written to its EuRoC folder as well)."""
    name: str
    hello: object
    folder: Path
    writer: object
    kf_writer: object
    keyframes: list = field(default_factory=list)      # (t_msg_ns, KeyframeRecord)
    frame_poses: dict = field(default_factory=dict)    # stamp -> T_world_cam0 (VO)
    stereo_wait: dict = field(default_factory=dict)    # stamp -> {camera: image}
    clouds: list = field(default_factory=list)         # (t_msg_ns, stamp, points (N, 3), grey)
    clock_ns: int = 0                                  # all before it is stored
    gone: bool = False
    closed: bool = False                               # its folder is complete (the final build)
    localisations: list = field(default_factory=list)  # (stamp s, accepted, T_map_body or None, build)

    @functools.cached_property
    def stereo(self):
        from groundstation.link import Hello
        if len(self.hello.stereo) != 2:
            return None
        return tuple(Hello.camera_info(d) for d in self.hello.stereo)


@dataclass
class Build:
    index: int
    T_ns: int                          # over what was stamped before this
    use_ns: int                        # for keyframes stamped from this on
    folder: Path
    localiser: object | None = None
    result: object | None = None
    error: str | None = None
    wall_s: float = 0.0
    keyframes: int = 0
    done: bool = False


class LiveStation:
    """The ground station of the mission: a GroundServer, the inbox, the builds, CAO."""

    def __init__(self, out: Path | str, listen: str, names: list[str], cfg: LiveConfig = LiveConfig(),
                 mapper_conf: dict | None = None, vocabulary=None, *, solve=None, on_final=None):
        """`solve(heightmap, M, out, start=, cfg=)`: CAO and the paths (tools.cao.solve), giving
        poses.json's dict; `on_final(result, folder)`: after the final build (the figures, say)."""
        from groundstation.link import GroundServer
        self.solve, self.on_final = solve, on_final
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.cfg = cfg
        self.names = list(names)
        self.mapper_conf = mapper_conf or {}
        self.vocabulary = vocabulary
        self.inbox: dict[str, Inbox] = {}
        self.builds: list[Build] = []
        self.final: Build | None = None
        self.cao: dict | None = None
        self.plans: dict[str, object] = {}
        self.errors: list[str] = []
        self._cams: dict[str, tuple] = {}
        self._mapper = None                   # one for the whole mission (the builder thread's)
        self._vi: dict[str, int] = {}         # vehicle name -> its index in the mapper
        self._joined: dict[str, int] = {}     # vehicle name -> keyframes of its inbox in the mapper
        self._lock = threading.Condition()
        self._q: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self.latency_s: list[float] = []
        self.server = GroundServer(listen, self.handle, queue=100_000, ready=self.ready,
                                   on_keyframe=lambda n, r, t: self._q.put(("kf", n, r, t)),
                                   on_image=lambda n, f, t: self._q.put(("img", n, f, t)),
                                   on_clock=lambda n, t: self._q.put(("clock", n, None, t)),
                                   out_queue=100_000)       # every answer is awaited: none may be dropped
        self._store = threading.Thread(target=self._store_loop, name="live-inbox", daemon=True)
        self._builder = threading.Thread(target=self._build_loop, name="live-builds", daemon=True)
        self._store.start()
        self._builder.start()

    @property
    def url(self) -> str:
        return self.server.url

    # ------------------------------------------------------------------ 1. inbox
    def _open(self, name: str) -> Inbox | None:
        from companion.euroc import EurocWriter
        from companion.keyframes import KeyframeFolderWriter
        from groundstation.link import Hello
        box = self.inbox.get(name)
        if box is not None:
            return box
        hello = self.server.hello(name)
        if hello is None:
            return None
        folder = self.out / "received" / name
        w = EurocWriter(folder)
        w.add_camera(Hello.camera_info(hello.camera))
        for d in hello.stereo:
            w.add_camera(Hello.camera_info(d))
        box = Inbox(name, hello, folder, w, KeyframeFolderWriter(folder / "mav0", hello.camera["name"]))
        with self._lock:
            self.inbox[name] = box
        return box

    def _store_loop(self) -> None:
        while not self._stop.is_set():
            try:
                kind, name, item, t = self._q.get(timeout=0.25)
            except queue.Empty:
                continue
            try:
                box = self._open(name)
                if box is None:
                    continue
                if kind == "kf":
                    if not box.closed:
                        box.kf_writer.write_keyframe(item)
                    with self._lock:
                        box.keyframes.append((t, item))
                elif kind == "img":
                    if not box.closed:
                        self._store_image(box, item, t)
                else:
                    with self._lock:
                        if t is None:
                            box.gone = True
                            log.warning("ground station: %s's link closed: it leaves the map's clock", name)
                        else:
                            box.clock_ns = max(box.clock_ns, t)
                            box.gone = False
                        self._lock.notify_all()
            except Exception as exc:        # noqa: BLE001 (a bad frame must not stop the inbox)
                self.errors.append(f"{name}: {type(exc).__name__}: {exc}")
                log.warning("ground station: %s: %s", name, exc)

    def _store_image(self, box: Inbox, f, t_msg: int) -> None:
        from groundstation.link import LinkError
        try:
            img = f.image()
        except LinkError as exc:
            self.errors.append(str(exc))
            return
        box.writer.write_frame(f.camera, f.t_ns, img)
        if f.camera == box.hello.camera["name"]:
            box.frame_poses[f.t_ns] = f.T_world_cam0
            box.kf_writer.write_pose(f.t_ns, "keyframe", f.T_world_cam0)
            return
        st = box.stereo
        if st is None or f.camera not in (st[0].name, st[1].name):
            return
        pair = box.stereo_wait.setdefault(f.t_ns, {})
        pair[f.camera] = img
        if len(pair) < 2:
            return
        del box.stereo_wait[f.t_ns]
        from groundstation.mapping.stereo import stereo_rig
        c = stereo_rig(*st).cloud(pair[st[0].name], pair[st[1].name])
        box.frame_poses[f.t_ns] = f.T_world_cam0
        box.kf_writer.write_pose(f.t_ns, "stereo", f.T_world_cam0)
        with self._lock:
            box.clouds.append((t_msg, f.t_ns, c.points_m, c.grey))

    # ------------------------------------------------------------------ 2. builds
    def _build_times(self):
        c = self.cfg
        T = c.first_build_s
        while T < c.explore_end_s - 1e-9:
            yield T, False
            T += c.build_every_s
        if math.isfinite(c.explore_end_s):
            yield c.explore_end_s, True

    def _wait_clocks(self, T_ns: int) -> bool:
        """Until every vehicle expected and still connected has stored everything before T_ns."""
        with self._lock:
            while not self._stop.is_set():
                boxes = [self.inbox.get(n) for n in self.names]
                if all(b is not None and (b.gone or b.clock_ns > T_ns) for b in boxes) \
                        or (all(b is None or b.gone for b in boxes) and any(b is not None for b in boxes)):
                    return True
                self._lock.wait(0.25)
        return False

    def _build_loop(self) -> None:
        for j, (T_s, final) in enumerate(self._build_times(), start=1):
            T_ns = int(round(T_s * 1e9))
            if not self._wait_clocks(T_ns):
                return
            if final:
                use_ns = int(round(self.cfg.plan_due_s * 1e9)) if math.isfinite(self.cfg.plan_due_s) else T_ns
                b = Build(j, T_ns, use_ns, self.out)
            else:
                b = Build(j, T_ns, T_ns + int(round(self.cfg.build_latency_s * 1e9)), self.out / "builds" / str(j))
            with self._lock:
                self.builds.append(b)
            w0 = time.monotonic()
            try:
                if final:
                    self._close_writers()
                b.result = self._build(b, dense=final)
                b.localiser = self._localiser(b.folder)
            except SflyError as exc:
                b.error = str(exc)
                log.warning("ground station: map build %d at %.0f s: %s", j, T_s, exc)
            if final:
                self.final = b
                if self.on_final is not None and b.result is not None:
                    try:
                        self.on_final(b.result, b.folder)
                    except Exception as exc:   # noqa: BLE001 (figures must not stop the mission)
                        self.errors.append(f"after the final map: {type(exc).__name__}: {exc}")
                try:
                    self._coverage(b)
                except SflyError as exc:
                    self.errors.append(f"coverage: {exc}")
                    log.warning("ground station: coverage: %s", exc)
            b.wall_s = time.monotonic() - w0
            with self._lock:
                b.done = True
                self._lock.notify_all()
            self.server.notify()
            if self._stop.is_set():
                return

    def _close_writers(self) -> None:
        for box in self.inbox.values():
            if box.closed:
                continue
            box.closed = True
            try:
                box.writer.close()
                box.kf_writer.close()
            except Exception as exc:   # noqa: BLE001 (the map is built from memory; the folder is a record)
                self.errors.append(f"{box.name}: closing its folder: {exc}")

    def _build(self, b: Build, dense: bool):
        """Build b over everything stamped before b.T_ns: one mapper for the whole mission, the
        keyframes joining it in stamp order (each one's closures found against those before it, as
        offline), then its stages; the sparse map copied into b.folder for the localiser."""
        from groundstation.keyframes import VehicleData
        from groundstation.link import Hello
        if self._mapper is None:
            conf = {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.mapper_conf.items()}
            self._mapper = _LiveMapper(self.out, conf, self.vocabulary)
        mapper = self._mapper
        mapper.conf["dense"]["enabled"] = dense
        with self._lock:
            new = []
            for name in self.names:
                box = self.inbox.get(name)
                if box is None:
                    continue
                k = n0 = self._joined.get(name, 0)
                while k < len(box.keyframes) and box.keyframes[k][0] < b.T_ns:
                    k += 1
                if name not in self._vi and (k < 3 or box.stereo is None
                                             or sum(1 for c in box.clouds if c[0] < b.T_ns) < 2):
                    continue                  # joins the map once it can be scaled
                new += [(t, name, r) for t, r in box.keyframes[n0:k]]
                self._joined[name] = k
            snap = {name: ([(s, P, g) for t, s, P, g in box.clouds if t < b.T_ns], dict(box.frame_poses))
                    for name, box in self.inbox.items()}
        for t, name, rec in sorted(new, key=lambda x: (x[0], x[1])):
            vi = self._vi.get(name)
            if vi is None:
                box = self.inbox[name]
                v = VehicleData(name, None, Hello.camera_info(box.hello.camera), box.stereo, [])
                vi = self._vi[name] = mapper.add_vehicle(v)
            mapper.add_keyframes(vi, [rec])
        mapper.index.commit()
        for name, vi in self._vi.items():
            v = mapper.vehicles[vi]
            clouds, poses = snap[name]
            t = np.array(sorted(poses), np.int64)
            T = np.array([poses[k] if poses[k] is not None else np.full((4, 4), np.nan) for k in t], float)
            v.frame_t_ns, v.frame_T_world_cam = t, T.reshape(-1, 4, 4)
            v.folder = self.inbox[name].folder if dense else None
            mapper.clouds_of[vi] = clouds
        b.keyframes = sum(len(v.keyframes) for v in mapper.vehicles)
        if not mapper.vehicles:
            raise SflyError("nothing to map yet (no vehicle with keyframes and stereo pairs)")
        res = mapper.build()
        if b.folder != self.out:
            import sqlite3
            b.folder.mkdir(parents=True, exist_ok=True)
            dst = sqlite3.connect(b.folder / "map.sqlite")
            with dst:
                mapper.db.backup(dst)
            dst.close()
            import shutil
            shutil.copytree(self.out / "keyframes", b.folder / "keyframes", dirs_exist_ok=True)
        return res

    def _localiser(self, folder: Path):
        from groundstation.localiser import Localiser
        return Localiser(folder)

    # ------------------------------------------------------------------ 3. localisation
    def build_for(self, t_ns: int) -> Build | None:
        """The build a keyframe stamped t_ns is localised against (None: none is due yet; index -1:
        due but not begun)."""
        due = None
        for T_s, final in self._build_times():
            T = int(round(T_s * 1e9))
            if final:
                use = int(round(self.cfg.plan_due_s * 1e9)) if math.isfinite(self.cfg.plan_due_s) else T
            else:
                use = T + int(round(self.cfg.build_latency_s * 1e9))
            if use > t_ns:
                break
            due = T
        if due is None:
            return None
        with self._lock:
            for b in self.builds:
                if b.T_ns == due:
                    return b
        return Build(-1, due, 0, self.out)

    def ready(self, name: str, rec, t_msg: int) -> bool:
        b = self.build_for(t_msg)
        return b is None or b.done

    def camera(self, hello):
        from companion.vo.features import PinholeCamera
        got = self._cams.get(hello.vehicle)
        if got is None:
            c = hello.camera
            fx, fy, cx, cy = c["intrinsics"]
            got = (PinholeCamera(c["width"], c["height"], fx, fy, cx, cy, c["distortion"]),
                   np.asarray(c["T_body_cam"], float).reshape(4, 4))
            self._cams[hello.vehicle] = got
        return got

    def handle(self, hello, rec, t_msg: int):
        from groundstation.link import POSE_ACCEPTED, POSE_REFUSED, PoseUpdate
        b = self.build_for(t_msg)
        box = self.inbox.get(hello.vehicle)
        if b is None or b.localiser is None:
            if box is not None:
                box.localisations.append((rec.t_ns * 1e-9, False, None, None if b is None else b.index))
            return PoseUpdate(rec.id, rec.t_ns, POSE_REFUSED, 0)
        cam, T_bc = self.camera(hello)
        loc = b.localiser.localise(rec, cam, T_bc)
        self.latency_s.append(loc.seconds)
        if box is not None:
            box.localisations.append((rec.t_ns * 1e-9, bool(loc.accepted),
                                      None if not loc.accepted else np.asarray(loc.T_map_body), b.index))
        if not loc.accepted:
            return PoseUpdate(rec.id, rec.t_ns, POSE_REFUSED, loc.inliers)
        return PoseUpdate(rec.id, rec.t_ns, POSE_ACCEPTED, loc.inliers, loc.T_map_body, loc.cov, loc.T_map_vo)

    # ------------------------------------------------------------------ 4. coverage
    def positions(self, T_ns: int) -> dict[str, np.ndarray]:
        """Each vehicle's last accepted position in the map frame stamped before T_ns."""
        out = {}
        for name in self.names:
            box = self.inbox.get(name)
            if box is None or box.gone:
                continue
            acc = [(t, T) for t, ok, T, _ in box.localisations if ok and t * 1e9 < T_ns]
            if acc:
                out[name] = acc[-1][1][:3, 3].copy()
        return out

    def _coverage(self, b: Build) -> None:
        from groundstation.link import Plan
        if self.solve is None:
            raise SflyError("no coverage planner given")
        if b.result is None or b.result.heightmap is None:
            raise SflyError("the final map has no height map: no surveillance poses")
        pos = self.positions(b.T_ns)
        if not pos:
            raise SflyError("no vehicle is localised in the map: no surveillance poses")
        names = sorted(pos)[: self.cfg.vehicles]
        from groundstation.cao import CaoConfig
        start = np.array([pos[n] for n in names])
        # CAO from where the vehicles are (repaired into the constraints if it breaks one)
        poses = self.solve(b.result.heightmap, len(names), self.out.parent / "cao", start=start,
                      cfg=CaoConfig(seed=self.cfg.seed))
        poses["vehicle_names"] = names
        self.cao = poses
        due = self.cfg.plan_due_s
        from companion.trajectory import Waypoints
        from groundstation.coverage import CoverageParams
        from groundstation.paths import PathConfig, stagger
        paths, flights = [], []
        for k in range(len(names)):
            path = np.asarray(poses["paths"][k], float).reshape(-1, 3)
            # its flight as the vehicle will fly it: minimum snap from where it is through the path
            yaw = np.full(len(path), np.nan)
            yaw[-1] = 0.0
            paths.append(path)
            flights.append(Waypoints(path, yaw, self.cfg.plan_speed_mps, self.cfg.plan_climb_mps).trajectory(
                np.asarray(poses["start"][k], float), 0.0))
        params = CoverageParams(**poses["params"]) if isinstance(poses.get("params"), dict) else CoverageParams()
        order = [names[i - 1] for i in poses["order"]]
        order_k = [names.index(name) for name in order]
        departs = stagger(flights, order_k, keep_m=params.min_separation_m + PathConfig().margin_m,
                          margin_s=self.cfg.plan_margin_s)
        schedule = [(name, k, paths[k], due + departs[k]) for name, k in zip(order, order_k)]
        arrive = due + max(departs[k] + flights[k].duration_s for k in order_k)
        land_s = arrive + self.cfg.plan_margin_s + self.cfg.hold_s
        poses["departures_s"] = [round(due + departs[k], 3) for k in range(len(names))]
        poses["land_s"] = round(land_s, 3)
        (self.out.parent / "cao" / "poses.json").write_text(json.dumps(poses, indent=1) + "\n")
        for name, k, path, due_s in schedule:
            goal = poses["vehicles"][k]
            p = Plan(k + 1, "cao", int(round(due_s * 1e9)), path, 0.0, self.cfg.plan_speed_mps,
                     land_ns=int(round(land_s * 1e9)), climb_mps=self.cfg.plan_climb_mps)
            self.plans[name] = p
            if not self.server.send_plan(name, p):
                self.errors.append(f"{name}: no link to send its plan")
            log.info("ground station: %s to (%.1f, %.1f, %.1f) from %.1f s", name, goal["north_m"], goal["east_m"],
                     goal["down_m"], due_s)

    # ------------------------------------------------------------------ end
    def wait_final(self, timeout_s: float) -> bool:
        t_end = time.monotonic() + timeout_s
        with self._lock:
            while self.final is None or not self.final.done:
                if time.monotonic() > t_end:
                    return False
                self._lock.wait(0.25)
        return True

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        self.server.close()
        self._store.join(timeout=10.0)
        self._builder.join(timeout=5.0)
        if self.final is None:
            self._close_writers()
        for b in self.builds:
            if b.localiser is not None:
                b.localiser.close()

    def summary(self) -> dict:
        s = self.server.summary()
        out = {"link": s, "builds": [{"index": b.index, "T_s": b.T_ns * 1e-9, "used_from_s": b.use_ns * 1e-9,
                                      "keyframes": b.keyframes, "wall_s": round(b.wall_s, 2), "error": b.error}
                                     for b in self.builds],
               "errors": self.errors[:20],
               "localisations": {n: {"queries": len(box.localisations),
                                     "accepted": sum(1 for x in box.localisations if x[1])}
                                 for n, box in self.inbox.items()}}
        if self.latency_s:
            out["localisation_ms_median"] = float(np.median(self.latency_s) * 1e3)
        if self.cao is not None:
            out["cao"] = {k: self.cao[k] for k in ("J", "visible_share", "start_visible_share", "order", "evaluations",
                                                   "departures_s", "land_s")
                          if k in self.cao}
        return out


class _LiveMapper(Mapper):
    """groundstation.mapper.Mapper with each stereo pair matched once, on arrival."""

    def __init__(self, out, conf, vocabulary):
        super().__init__(out, conf, vocabulary)
        self.clouds_of: dict[int, list] = {}

    def _stereo_clouds(self) -> None:
        self.clouds = {vi: list(self.clouds_of.get(vi, [])) for vi in range(len(self.vehicles))}
