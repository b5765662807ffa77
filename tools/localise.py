"""`sfly localise MAP DATA --out poses.tum`: every VO keyframe of a recorded EuRoC folder
localised against a map (groundstation.localiser), offline.

DATA is a vehicle's folder (holding mav0/, with the onboard VO's keyframes in mav0/vo0/, as
`sfly record` writes it). The keyframes are taken in order, as the ground link would deliver
them, so the vehicle's track (its VO-to-map similarity) builds up as it would in flight. The
accepted global poses go to the TUM file: body (IMU) poses T_map_body in the map frame (NED,
metres), stamped with the keyframe's simulation time (s), as the ground truth is; refused
keyframes are left out. Prints the accepted and refused counts and the refusals by reason.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("localise", help="localise a recorded flight's keyframes against a map (TUM out)")
    p.add_argument("map", help="a map folder (sfly map) or its map.sqlite")
    p.add_argument("data", help="a vehicle's EuRoC folder (holding mav0/ with vo0/ keyframes)")
    p.add_argument("--out", required=True, help="TUM file of the accepted global poses")
    p.add_argument("--json", help="also write every query's outcome here (JSON lines)")
    p.set_defaults(func=cmd_localise)


def write_poses_tum(path: Path, locs) -> int:
    from common.rotations import dcm_to_quat
    from companion.euroc import ns_to_seconds_text
    lines = ["# global localisation: T_map_body (map frame NED, metres; body FRD); simulation time, s\n"
             "# timestamp tx ty tz qx qy qz qw\n"]
    n = 0
    for loc in locs:
        if not loc.accepted:
            continue
        T = loc.T_map_body
        w, x, y, z = dcm_to_quat(T[:3, :3])
        lines.append(f"{ns_to_seconds_text(loc.t_ns)} {T[0, 3]:.6f} {T[1, 3]:.6f} {T[2, 3]:.6f} "
                     f"{x:.9f} {y:.9f} {z:.9f} {w:.9f}\n")
        n += 1
    Path(path).write_text("".join(lines))
    return n


def localise_folder(map_path, data, vehicle: str | None = None, localiser=None, conf=None) -> list:
    """Localisations of every keyframe of `data` (a vehicle's folder), in order."""
    from companion.vo.features import PinholeCamera
    from groundstation.keyframes import load_vehicle
    from groundstation.localiser import Localiser, LocaliserConfig
    v = load_vehicle(data, vehicle)
    loc = localiser or Localiser(map_path, conf or LocaliserConfig())
    cam = PinholeCamera.from_info(v.cam0)
    T_bc = v.T_body_cam0
    try:
        return [loc.localise(kf, cam, T_bc) for kf in v.keyframes]
    finally:
        if localiser is None:
            loc.close()


def cmd_localise(args) -> int:
    from groundstation.localiser import Localiser
    loc = Localiser(args.map)
    try:
        name = Path(args.data).resolve().name
        locs = localise_folder(args.map, args.data, name, localiser=loc)
    finally:
        loc.close()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    n = write_poses_tum(out, locs)
    if args.json:
        with open(args.json, "w") as f:
            for lc in locs:
                f.write(json.dumps({"keyframe": lc.keyframe_id, "t_ns": lc.t_ns, "accepted": lc.accepted,
                                    "reason": lc.reason, "inliers": lc.inliers, "candidates": lc.candidates,
                                    "map_keyframe": lc.map_keyframe, "seconds": round(lc.seconds, 4)}) + "\n")
    refused: dict[str, int] = {}
    for lc in locs:
        if not lc.accepted:
            k = lc.reason.split(":")[0]
            refused[k] = refused.get(k, 0) + 1
    why = "; ".join(f"{k} {v}" for k, v in sorted(refused.items(), key=lambda kv: -kv[1]))
    ms = np.median([lc.seconds for lc in locs]) * 1e3 if locs else 0.0
    print(f"localised {n} of {len(locs)} keyframes, refused {len(locs) - n}{f' ({why})' if why else ''}; "
          f"{ms:.0f} ms per query (median); {out}")
    return 0
