"""Scenario files: typed, validated, written back into every run folder.

A scenario is TOML. Unknown keys are errors (a typo must not silently fall back
to a default). Figures without a key in the file take the defaults below.
"""
from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.errors import SflyError


class ScenarioError(SflyError):
    """A scenario file that cannot be read or does not validate."""


@dataclass(frozen=True)
class Origin:
    lat_deg: float = 47.397742       # PX4 SITL's default home (Zurich)
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0


@dataclass(frozen=True)
class SensorSwitches:
    noise: bool = True               # white noise and bias walk on every sensor
    mocap: bool = True               # motion-capture pose to the FCU (ODOMETRY)
    gps: bool = False                # HIL_GPS


@dataclass(frozen=True)
class PlanStep:
    """One scripted ground-station command, sent over MAVLink at a simulation time."""
    t_s: float
    command: str                     # arm | disarm | takeoff | land
    altitude_m: float = math.nan     # takeoff: height above home; NaN = the autopilot's default

    COMMANDS = ("arm", "disarm", "takeoff", "land")


@dataclass(frozen=True)
class FailureStep:
    """A failure the world suffers at a simulation time (the FCU is not told)."""
    t_s: float
    motor: int                       # 1..n, 0 = all
    type: str = "off"                # off | stuck | ok

    TYPES = {"ok": 0, "off": 1, "stuck": 2}   # MAVLink FAILURE_TYPE_*


@dataclass(frozen=True)
class FaultStep:
    """A fault of the team mission (`sfly mission`), to one vehicle at a simulation time."""
    kind: str                        # ground_link_cut | rotor | companion_stop
    vehicle: int                     # 1..N
    t_s: float
    duration_s: float = 20.0         # ground_link_cut: for this long
    motor: int = 1                   # rotor: which (1..n), cut off

    KINDS = ("ground_link_cut", "rotor", "companion_stop")


@dataclass(frozen=True)
class LinkFaultStep:
    """A faulty link (`sfly faultproxy --scenario`): a proxy listening where a node connects,
    passing to the node it stands for, with these faults each way (tools/faultproxy.py)."""
    listen: str                      # udpin:HOST:PORT or tcpin:HOST:PORT
    to: str                          # udpout:HOST:PORT or tcp:HOST:PORT
    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    cuts: tuple = ()                 # [[start_s, duration_s], ...] after the proxy started
    seed: int = 0                    # added to the scenario's seed


@dataclass(frozen=True)
class Scenario:
    name: str = "hover"
    seed: int = 1
    vehicles: int = 1
    airframe: str = "firefly"
    jsbsim_model: str = ""           # another JSBSim XML for the airframe's physics ("" = its own)
    hil_rate_hz: int = 1000          # HIL exchange rate; 250 = PX4's
    physics_rate_hz: int = 1000      # JSBSim tick and LLP rate
    duration_s: float | None = None  # None: run until stopped
    spacing_m: float = 3.0           # vehicles start in a row along east
    origin: Origin = field(default_factory=Origin)
    sensors: SensorSwitches = field(default_factory=SensorSwitches)
    plan: tuple[PlanStep, ...] = (
        PlanStep(1.0, "arm"),
        PlanStep(1.5, "takeoff", 2.0),
        PlanStep(38.0, "land"),
    )
    failures: tuple[FailureStep, ...] = ()
    faults: tuple[FaultStep, ...] = ()             # the team mission's ([[faults]]; sfly mission)
    link_faults: tuple[LinkFaultStep, ...] = ()    # faulty links ([[link_faults]]; sfly faultproxy --scenario)
    params: dict = field(default_factory=dict)     # FCU parameters set at start, e.g. {SYS_FAILURE_EN = 1}
    world: str = ""                  # "" flat ground, no cameras; "firefighter" (generated from seed); a world folder
    world_margin_m: float = 10.0     # "firefighter": open ground around the area (24 m for 20 m views at its corners)
    cameras: tuple[str, ...] = ("cam0",)   # the airframe's cameras the bridge renders when there is a world
    camera_time_offset_s: float | None = None   # camera minus IMU stamp offset for every camera (None: the airframe's)

    WORLDS = ("firefighter", "firefighter-hazards")

    def validate(self) -> "Scenario":
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
            raise ScenarioError(f"seed = {self.seed!r}: must be an integer >= 0")
        if self.vehicles < 1 or self.vehicles > 32:
            raise ScenarioError(f"vehicles = {self.vehicles}: must be 1..32")
        for rate in (self.hil_rate_hz, self.physics_rate_hz):
            if rate <= 0:
                raise ScenarioError(f"rate {rate} Hz: must be positive")
        if self.physics_rate_hz % self.hil_rate_hz:
            raise ScenarioError(f"hil_rate_hz = {self.hil_rate_hz} must divide physics_rate_hz = {self.physics_rate_hz}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ScenarioError(f"duration_s = {self.duration_s}: must be positive")
        for step in self.plan:
            if step.command not in PlanStep.COMMANDS:
                raise ScenarioError(f"plan: unknown command {step.command!r} (known: {', '.join(PlanStep.COMMANDS)})")
        for f in self.failures:
            if f.type not in FailureStep.TYPES:
                raise ScenarioError(f"failures: unknown type {f.type!r} (known: {', '.join(FailureStep.TYPES)})")
            if not isinstance(f.motor, int) or f.motor < 0:
                raise ScenarioError(f"failures: motor {f.motor!r} must be 1..n or 0 for all")
        for f in self.faults:
            if f.kind not in FaultStep.KINDS:
                raise ScenarioError(f"faults: unknown kind {f.kind!r} (known: {', '.join(FaultStep.KINDS)})")
            if isinstance(f.vehicle, bool) or not isinstance(f.vehicle, int) or f.vehicle < 1:
                raise ScenarioError(f"faults: vehicle {f.vehicle!r} must be 1..N")
            if not (f.t_s >= 0 and f.duration_s > 0 and math.isfinite(f.t_s) and math.isfinite(f.duration_s)):
                raise ScenarioError(f"faults: t_s {f.t_s} must be >= 0 and duration_s {f.duration_s} positive")
            if isinstance(f.motor, bool) or not isinstance(f.motor, int) or f.motor < 1:
                raise ScenarioError(f"faults: motor {f.motor!r} must be 1..n")
        if not (self.world_margin_m >= 0 and math.isfinite(self.world_margin_m)):
            raise ScenarioError(f"world_margin_m = {self.world_margin_m}: must be >= 0")
        off = self.camera_time_offset_s
        if off is not None and (isinstance(off, bool) or not isinstance(off, (int, float)) or abs(off) >= 1.0):
            raise ScenarioError(f"camera_time_offset_s = {off!r}: must be seconds, |offset| < 1")
        if not all(isinstance(c, str) for c in self.cameras):
            raise ScenarioError(f"cameras = {list(self.cameras)!r}: must be camera names such as \"cam0\"")
        return self

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["plan"] = [dataclasses.asdict(s) for s in self.plan]
        d["failures"] = [dataclasses.asdict(f) for f in self.failures]
        d["faults"] = [dataclasses.asdict(f) for f in self.faults]
        return d


def _build(cls, data: dict, where: str):
    """Construct dataclass `cls` from a TOML table, refusing unknown keys."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{where}: expected a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ScenarioError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(fields)})")
    kwargs = {}
    for name, value in data.items():
        sub = {"origin": Origin, "sensors": SensorSwitches}.get(name) if cls is Scenario else None
        if sub is not None:
            kwargs[name] = _build(sub, value, f"{where}[{name}]")
        elif cls is Scenario and name in ("plan", "failures", "faults", "link_faults"):
            if not isinstance(value, list):
                raise ScenarioError(f"{where}: {name} must be an array of tables ([[{name}]])")
            item = {"plan": PlanStep, "failures": FailureStep, "faults": FaultStep, "link_faults": LinkFaultStep}[name]
            kwargs[name] = tuple(_build(item, s, f"{where}[[{name}]] #{i + 1}") for i, s in enumerate(value))
        elif cls is Scenario and name == "cameras":
            if not isinstance(value, list):
                raise ScenarioError(f"{where}: cameras must be an array of names, e.g. [\"cam0\"]")
            kwargs[name] = tuple(value)
        elif cls is Scenario and name == "params":
            if not isinstance(value, dict):
                raise ScenarioError(f"{where}: params must be a table ([params])")
            kwargs[name] = dict(value)
        else:
            kwargs[name] = value
    try:
        obj = cls(**kwargs)
    except TypeError as exc:
        raise ScenarioError(f"{where}: {exc}") from None
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        expect = {"int": int, "float": (int, float), "float | None": (int, float, type(None)), "bool": bool,
                  "str": str}.get(str(f.type))
        if expect is not None and (not isinstance(v, expect) or (expect is int and isinstance(v, bool))):
            raise ScenarioError(f"{where}: {f.name} = {v!r} must be of type {f.type}")
    return obj


def load_scenario(path: str | Path | None) -> Scenario:
    if path is None:
        return Scenario().validate()
    p = Path(path)
    try:
        data = tomllib.loads(p.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ScenarioError(f"scenario file {p} not found") from None
    except OSError as exc:
        raise ScenarioError(f"scenario file {p}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"scenario file {p}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario file {p}: {exc}") from None
    except RecursionError:
        raise ScenarioError(f"scenario file {p}: arrays or tables nested too deeply") from None
    data.setdefault("name", p.stem)
    world = data.get("world")
    if isinstance(world, str) and world not in ("",) + Scenario.WORLDS and not Path(world).is_absolute():
        data["world"] = str(p.parent / world)          # a world folder is named relative to the scenario file
    return _build(Scenario, data, str(p)).validate()


def write_effective(scenario: Scenario, extra: dict, path: Path) -> None:
    from common.files import atomic_write
    atomic_write(path, json.dumps({"scenario": scenario.to_dict(), **extra}, indent=2, default=str) + "\n",
                 fsync=False)
