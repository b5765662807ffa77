"""The companion's monocular keyframe visual odometry (see odometry.py)."""
from companion.vo.features import PinholeCamera
from companion.vo.odometry import Keyframe, MapPoint, VisualOdometry, VoConfig, VoResult, VoState

__all__ = ["Keyframe", "MapPoint", "PinholeCamera", "VisualOdometry", "VoConfig", "VoResult", "VoState"]
