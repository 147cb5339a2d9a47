"""Dense optical flow backends and sparse sampling.

A backend is chosen by its config: ``FlowConfig`` is the union of every backend's config, and
``config.setup()`` returns the backend (a :class:`FlowBackend`). DIS (default) and Farneback come
from OpenCV; RAFT (``verf.flow.raft``) needs torch and a local weights file, and imports torch only
in ``setup()``. A new backend is one config dataclass with ``setup()`` and one member of the union;
on the command line each member is a subcommand (``...flow.backend:dis``, ``:farneback``, ``:raft``).
"""

from typing import Annotated, Literal, Union

import tyro

from verf.flow.base import FlowBackend
from verf.flow.classical import DISConfig, DISFlow, FarnebackConfig, FarnebackFlow
from verf.flow.features import FeatureConfig, good_features, sample_flow
from verf.flow.raft import RaftConfig

FlowConfig = Union[
    Annotated[DISConfig, tyro.conf.subcommand("dis")],
    Annotated[FarnebackConfig, tyro.conf.subcommand("farneback")],
    Annotated[RaftConfig, tyro.conf.subcommand("raft")],
]
"""Any flow backend's config (use it as a field type; the default is usually ``DISConfig()``)."""

FlowPreset = Literal["dis", "dis-fast", "dis-ultrafast", "farneback"]


def flow_preset(name: str) -> DISConfig | FarnebackConfig:
    """The config of a classical backend by short name (for commands that take a name, e.g. ``verf monitor --flow``)."""
    from verf.errors import InvalidInputError

    presets = {"dis": DISConfig("medium"), "dis-fast": DISConfig("fast"), "dis-ultrafast": DISConfig("ultrafast"),
               "farneback": FarnebackConfig()}
    if name not in presets:
        raise InvalidInputError(f"unknown flow backend {name!r}; choose one of {', '.join(presets)}")
    return presets[name]


__all__ = [
    "FlowBackend", "FlowConfig", "DISConfig", "DISFlow", "FarnebackConfig", "FarnebackFlow", "RaftConfig",
    "FeatureConfig", "good_features", "sample_flow", "flow_preset", "FlowPreset",
]
