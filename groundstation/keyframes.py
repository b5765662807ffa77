"""The ground station's keyframe store: every vehicle's VO keyframes as they arrive, with the
calibration they were taken with.

Offline (`sfly map DIR`) a vehicle's keyframes come from its recorded folder
(`mavN/mav0/vo0/`, written by the companion in flight); online (the mission) from the ground
link. Either way a stage takes an iterator of companion.keyframes.KeyframeRecord and the store
keeps them per vehicle, in arrival order, refusing what it cannot use with a counted drop
(a repeated or out-of-order id, a record for an unknown vehicle) rather than an exception.

A vehicle's calibration is what its EuRoC folder says (cam0, the stereo pair, imu0); the
store checks that the keyframes fit it (camera name, pixels inside the image).
"""
from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.errors import SflyError
from companion.euroc import CameraInfo, EurocError, EurocReader
from companion.keyframes import KeyframeError, KeyframeRecord, read_frame_poses, read_keyframes

log = logging.getLogger(__name__)


class MapInputError(SflyError):
    """A vehicle folder the mapper cannot use (not EuRoC, no keyframes, no cam0)."""


@dataclass
class VehicleData:
    name: str                                   # mav1, ... (the data folder's name)
    folder: Path | None                         # the vehicle's folder (holding mav0/), None when live
    cam0: CameraInfo
    stereo: tuple[CameraInfo, CameraInfo] | None = None
    keyframes: list[KeyframeRecord] = field(default_factory=list)
    frame_t_ns: np.ndarray | None = None        # every cam0 frame the VO saw (vo0/data.csv)
    frame_T_world_cam: np.ndarray | None = None  # ... its VO pose, NaN where not tracking
    dropped: dict[str, int] = field(default_factory=dict)

    @property
    def T_body_cam0(self) -> np.ndarray:
        return np.asarray(self.cam0.T_BS, float)

    def reader(self) -> EurocReader:
        if self.folder is None:
            raise MapInputError(f"{self.name}: live vehicle, no recorded folder")
        return EurocReader(self.folder)

    def drop(self, why: str) -> None:
        self.dropped[why] = self.dropped.get(why, 0) + 1

    def add(self, records: Iterable[KeyframeRecord]) -> int:
        """Append keyframes in order; returns how many were taken (the rest counted in `dropped`)."""
        n = 0
        for r in records:
            last = self.keyframes[-1] if self.keyframes else None
            if r.camera != self.cam0.name:
                self.drop("wrong camera")
            elif last is not None and (r.id <= last.id or r.t_ns < last.t_ns):
                self.drop("out of order")
            elif len(r.px) and (np.any(r.px < -0.5) or np.any(r.px[:, 0] > self.cam0.width - 0.5)
                                or np.any(r.px[:, 1] > self.cam0.height - 0.5)):
                self.drop("pixels outside the image")
            else:
                self.keyframes.append(r)
                n += 1
        return n


def load_vehicle(folder: Path | str, name: str | None = None) -> VehicleData:
    """A recorded vehicle: `folder` holds mav0/ (EuRoC) with cam0 and vo0/; cam1 + cam2 if it has them."""
    folder = Path(folder)
    name = name or folder.name
    try:
        reader = EurocReader(folder)
    except EurocError as exc:
        raise MapInputError(f"{name}: not a EuRoC folder ({exc})") from None
    if "cam0" not in reader.cameras:
        raise MapInputError(f"{name}: {folder / 'mav0'} has no cam0")
    stereo = None
    if "cam1" in reader.cameras and "cam2" in reader.cameras:
        stereo = (reader.cameras["cam1"], reader.cameras["cam2"])
    v = VehicleData(name, folder, reader.cameras["cam0"], stereo)
    try:
        v.add(read_keyframes(folder / "mav0", vehicle=name))
        v.frame_t_ns, _, v.frame_T_world_cam = read_frame_poses(folder / "mav0")
    except KeyframeError as exc:
        raise MapInputError(f"{name}: {exc}") from None
    if not v.keyframes:
        raise MapInputError(f"{name}: {folder / 'mav0' / 'vo0'} holds no keyframes")
    return v


def find_vehicles(root: Path | str) -> list[Path]:
    """The vehicle folders of a recording: `root/mav*/mav0` (sorted by name), or `root` itself
    when it is one vehicle's folder."""
    root = Path(root)
    if not root.is_dir():
        raise MapInputError(f"{root}: no such folder")
    if (root / "mav0").is_dir():
        return [root]
    found = sorted((p for p in root.iterdir() if p.is_dir() and (p / "mav0").is_dir()), key=lambda p: p.name)
    if not found:
        raise MapInputError(f"{root}: not a EuRoC folder (no mav0/, and no vehicle folders mav*/mav0 in it)")
    return found


def calibration_differences(vehicles: list[VehicleData]) -> list[str]:
    """One line per vehicle whose cam0 calibration differs from the first vehicle's (the mapper maps
    each with its own; a team usually flies one camera type, so a difference is worth a word)."""
    if not vehicles:
        return []
    ref = vehicles[0].cam0
    out = []
    for v in vehicles[1:]:
        c = v.cam0
        if (c.width, c.height) != (ref.width, ref.height) or not np.allclose(c.intrinsics, ref.intrinsics, rtol=1e-3) \
                or not np.allclose(c.distortion, ref.distortion, atol=1e-4):
            out.append(f"{v.name}: cam0 calibration differs from {vehicles[0].name}'s "
                       f"(fx {c.intrinsics[0]:.1f} vs {ref.intrinsics[0]:.1f}, {c.width}x{c.height} vs "
                       f"{ref.width}x{ref.height})")
    return out
