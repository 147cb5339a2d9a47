"""The monitors: VERF-Light, VERF-PnP and the Disparity Check baseline."""

from verf.monitors.base import Monitor, StageTimes, Verdict
from verf.monitors.common import FlowSettings, Observation, ObservingMonitor, SensorGateConfig, check_frame
from verf.monitors.disparity import DisparityCheck, DisparityConfig
from verf.monitors.light import LightConfig, VerfLight
from verf.monitors.pnp import PnPMonitorConfig, VerfPnP

__all__ = [
    "Monitor", "StageTimes", "Verdict", "FlowSettings", "Observation", "ObservingMonitor", "SensorGateConfig", "check_frame", "DisparityCheck", "DisparityConfig", "LightConfig", "VerfLight",
    "PnPMonitorConfig", "VerfPnP",
]
