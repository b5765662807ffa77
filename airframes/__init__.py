"""Vehicle descriptions: JSBSim models plus the typed figures the autopilot and sensors use."""
import dataclasses
from pathlib import Path

from airframes.spec import Airframe
from common.errors import SflyError


class AirframeError(SflyError):
    """An airframe that does not exist or does not load."""


def load(name: str, jsbsim_model: str | None = None) -> Airframe:
    """The named airframe; `jsbsim_model` points its physics at another JSBSim XML file."""
    if name != "firefly":
        raise AirframeError(f"unknown airframe '{name}' (known: firefly)")
    from airframes.firefly import FIREFLY
    if not jsbsim_model:
        return FIREFLY
    path = Path(jsbsim_model).resolve()
    if path.suffix != ".xml" or not path.is_file():
        raise AirframeError(f"JSBSim model {jsbsim_model} not found (expected an existing .xml file)")
    return dataclasses.replace(FIREFLY, folder=path.parent, jsbsim_model=path.stem)
