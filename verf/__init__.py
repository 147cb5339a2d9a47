"""verf: is a camera's estimated position within epsilon of the truth?

The monitors take a sensor image, a ``world_from_cam`` pose estimate (OpenCV
camera frame), pinhole intrinsics, epsilon and a map that renders RGB at a pose.
"""

from verf.camera import Intrinsics
from verf.errors import (
    BackendUnavailableError, DatasetError, InvalidImageError, InvalidInputError, InvalidPoseError, MapLoadError, VerfError,
)
from verf.monitors import (
    DisparityCheck, DisparityConfig, LightConfig, PnPMonitorConfig, StageTimes, Verdict, VerfLight, VerfPnP,
)
from verf.monitoring import FrameResult, MonitoringConfig, TrajectoryMonitor

__version__ = "0.1.0"

__all__ = [
    "Intrinsics", "VerfLight", "VerfPnP", "DisparityCheck", "LightConfig", "PnPMonitorConfig", "DisparityConfig",
    "Verdict", "StageTimes", "VerfError", "InvalidInputError", "InvalidPoseError", "InvalidImageError", "MapLoadError",
    "DatasetError", "BackendUnavailableError", "TrajectoryMonitor", "FrameResult", "MonitoringConfig",
]
