"""Monitoring a whole run: per-frame verdicts, k-of-n alerts with hysteresis, a blind state,
recorded runs from image folders, TUM files and ROS bags, built-in drift runs, and their scores."""

from verf.monitoring.alerts import AlertConfig, AlertState, AlertTracker
from verf.monitoring.frames import FrameResult, MonitoringConfig
from verf.monitoring.stream import RealtimeMonitor, RunRecorder, TrajectoryMonitor

__all__ = ["AlertConfig", "AlertState", "AlertTracker", "FrameResult", "MonitoringConfig", "RealtimeMonitor",
           "RunRecorder", "TrajectoryMonitor"]
