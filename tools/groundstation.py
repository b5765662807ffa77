"""`sfly groundstation --map MAP --listen URL`: the ground station on its own.

Loads the map (the mapper's MAP/map.sqlite), listens for vehicles on the ground link
(groundstation.link, `tcpin:HOST:PORT`), localises every keyframe they stream against the map
(groundstation.localiser) and sends back each one's global pose or refusal. Quiet while it
serves: one line when it is ready, warnings for bad input, one summary line when it stops
(Ctrl-C, or after `--duration` seconds of wall time).
"""
from __future__ import annotations

import logging
import time

import numpy as np

log = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("groundstation", help="run the ground station: global localisation over the ground link")
    p.add_argument("--map", required=True, help="a map folder (sfly map) or its map.sqlite")
    p.add_argument("--listen", default="tcpin:127.0.0.1:14600", help="ground-link URL to listen on "
                   "(default tcpin:127.0.0.1:14600; tcpin:0.0.0.0:PORT for every interface)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: until Ctrl-C)")
    p.set_defaults(func=cmd_groundstation)


class GroundStation:
    """The localiser behind a ground-link server: answers each keyframe with a POSE."""

    def __init__(self, map_path, listen: str, conf=None):
        from groundstation.link import GroundServer
        from groundstation.localiser import Localiser, LocaliserConfig
        self.localiser = Localiser(map_path, conf or LocaliserConfig())
        self._cams: dict[str, tuple] = {}
        self.latency_s: list[float] = []
        try:
            self.server = GroundServer(listen, self.handle)
        except BaseException:
            self.localiser.close()
            raise

    @property
    def url(self) -> str:
        return self.server.url

    def camera(self, hello):
        from companion.vo.features import PinholeCamera
        key = (hello.vehicle, repr(hello.camera))
        got = self._cams.get(hello.vehicle)
        if got is None or got[0] != key:
            c = hello.camera
            fx, fy, cx, cy = c["intrinsics"]
            cam = PinholeCamera(c["width"], c["height"], fx, fy, cx, cy, c["distortion"])
            got = (key, cam, np.asarray(c["T_body_cam"], float).reshape(4, 4))
            self._cams[hello.vehicle] = got
        return got[1], got[2]

    def handle(self, hello, rec):
        from groundstation.link import POSE_ACCEPTED, POSE_REFUSED, PoseUpdate
        cam, T_bc = self.camera(hello)
        loc = self.localiser.localise(rec, cam, T_bc)     # (only the server's localiser thread calls this)
        self.latency_s.append(loc.seconds)
        if not loc.accepted:
            return PoseUpdate(rec.id, rec.t_ns, POSE_REFUSED, loc.inliers)
        return PoseUpdate(rec.id, rec.t_ns, POSE_ACCEPTED, loc.inliers, loc.T_map_body, loc.cov, loc.T_map_vo)

    def close(self) -> None:
        self.server.close()
        self.localiser.close()

    def summary_line(self) -> str:
        s = self.server.summary()
        st = self.localiser.stats
        bad = sum(s[k] for k in ("bad_hellos", "bad_keyframes", "unknown_vehicle", "future_keyframes",
                                 "stale_keyframes")) + sum(s["parser_drops"].values())
        ms = f", {np.median(self.latency_s) * 1e3:.0f} ms median per query" if self.latency_s else ""
        return (f"ground station: {len(s['vehicles'])} vehicles, {s['keyframes']} keyframes, {st['accepted']} localised, "
                f"{st['queries'] - st['accepted']} refused, {s['dropped_behind']} dropped behind, {bad} bad messages{ms}")


def cmd_groundstation(args) -> int:
    gs = GroundStation(args.map, args.listen)
    print(f"ground station: map {gs.localiser.path} ({len(gs.localiser.map)} keyframes), listening on {args.listen}",
          flush=True)
    try:
        t_end = None if args.duration is None else time.monotonic() + args.duration
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.2 if t_end is None else max(0.0, min(0.2, t_end - time.monotonic())))
    except KeyboardInterrupt:
        pass
    finally:
        line = gs.summary_line()
        gs.close()
        print(line)
    return 0
