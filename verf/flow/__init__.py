"""Dense optical flow backends and sparse sampling.

DIS (default) and Farneback come from OpenCV; RAFT (``verf.flow.raft``) needs
torch and a local weights file and is imported lazily.
"""

from verf.flow.base import FlowBackend
from verf.flow.classical import DISConfig, DISFlow, FarnebackConfig, FarnebackFlow
from verf.flow.features import FeatureConfig, good_features, sample_flow

__all__ = [
    "FlowBackend", "DISConfig", "DISFlow", "FarnebackConfig", "FarnebackFlow", "FeatureConfig", "good_features",
    "sample_flow", "make_flow",
]


def make_flow(name: str, raft_weights: str | None = None) -> FlowBackend:
    """A flow backend by name: 'dis', 'dis-fast', 'dis-ultrafast', 'farneback' or 'raft' (needs weights)."""
    from verf.errors import InvalidInputError

    if name in ("dis", "dis-medium"):
        return DISFlow(DISConfig("medium"))
    if name.startswith("dis-"):
        preset = name.split("-", 1)[1]
        if preset not in ("ultrafast", "fast", "medium"):
            raise InvalidInputError(f"unknown DIS preset {preset!r}; use ultrafast, fast or medium")
        return DISFlow(DISConfig(preset))  # type: ignore[arg-type]
    if name == "farneback":
        return FarnebackFlow()
    if name in ("raft", "raft-large", "raft-small"):
        from verf.flow.raft import RaftFlow

        return RaftFlow(raft_weights, variant="small" if name == "raft-small" else "large")
    raise InvalidInputError(f"unknown flow backend {name!r}; choose dis, dis-fast, dis-ultrafast, farneback or raft")
