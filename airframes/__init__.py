"""Vehicle descriptions: JSBSim models plus the typed figures the autopilot and sensors use."""
from airframes.spec import Airframe
from common.errors import SflyError


class AirframeError(SflyError):
    """An airframe that does not exist or does not load."""


def load(name: str) -> Airframe:
    if name == "firefly":
        from airframes.firefly import FIREFLY
        return FIREFLY
    raise AirframeError(f"unknown airframe '{name}' (known: firefly)")
