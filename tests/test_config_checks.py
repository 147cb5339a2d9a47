"""Every config dataclass refuses a field of the wrong type when it is built (verf.config_checks.check_types)."""

from __future__ import annotations

import dataclasses
import importlib
import pkgutil
import re
import typing
from pathlib import Path

import numpy as np
import pytest

import verf
from verf.config_checks import _field_types, check_types, matches
from verf.errors import InvalidInputError

CONFIG_NAME = re.compile(r".*(Config|Settings|Options)$|^(MonitorSet|DriftPlan|SensorModel)$")


def _config_classes() -> list[type]:
    found = {}
    for mod in pkgutil.walk_packages(verf.__path__, "verf."):
        try:
            m = importlib.import_module(mod.name)
        except Exception:  # an optional dependency missing (torch, rerun): its configs are checked where it is
            continue
        for obj in vars(m).values():
            if (isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__module__.startswith("verf.")
                    and CONFIG_NAME.match(obj.__name__)):
                found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return [found[k] for k in sorted(found)]


CONFIGS = _config_classes()
FIELDS = [(cls, f.name) for cls in CONFIGS for f in dataclasses.fields(cls)
          if f.init and _field_types(cls).get(f.name, typing.Any) is not typing.Any]


def test_the_config_classes_are_found():
    names = {c.__name__ for c in CONFIGS}
    assert {"FlowSettings", "LightConfig", "PnPMonitorConfig", "DisparityConfig", "DISConfig", "MonitorSet",
            "EvaluateConfig", "MPIFitConfig", "MonitoringConfig", "AlertConfig", "SensorGateConfig"} <= names


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_defaults_build_and_post_init_checks_types(cls):
    config = cls()
    check_types(config)
    src = Path(importlib.import_module(cls.__module__).__file__).read_text()
    owner = next(k for k in cls.__mro__ if "__post_init__" in vars(k))  # a subclass may inherit its base's
    assert "check_types(self)" in src or "check_types(self)" in Path(
        importlib.import_module(owner.__module__).__file__).read_text(), cls


@pytest.mark.parametrize("cls,name", FIELDS, ids=lambda x: x.__name__ if isinstance(x, type) else x)
def test_a_wrong_typed_field_is_an_invalid_input_error(cls, name):
    with pytest.raises(InvalidInputError, match=rf"{cls.__name__}\.{name} must be"):
        dataclasses.replace(cls(), **{name: object()})


def test_the_string_an_earlier_version_took_for_a_flow_backend():
    from verf.monitors import FlowSettings

    with pytest.raises(InvalidInputError, match="FlowSettings.backend must be DISConfig, FarnebackConfig or RaftConfig"):
        FlowSettings(backend="dis-fast")


@pytest.mark.parametrize("make", [
    lambda: __import__("verf.monitors", fromlist=["LightConfig"]).LightConfig(min_features=10.5),  # int: no float
    lambda: __import__("verf.monitors", fromlist=["LightConfig"]).LightConfig(compensate_rotation=1),  # bool: no int
    lambda: __import__("verf.monitors", fromlist=["LightConfig"]).LightConfig(cutoff="0.5"),  # float: no str
    lambda: __import__("verf.flow", fromlist=["DISConfig"]).DISConfig("fastest"),  # Literal: only its values
    lambda: __import__("verf.evaluation", fromlist=["EvaluateConfig"]).EvaluateConfig(variants=("translation", "roll")),
    lambda: __import__("verf.evaluation", fromlist=["EvaluateConfig"]).EvaluateConfig(variants="translation"),
    lambda: __import__("verf.evaluation", fromlist=["EvaluateConfig"]).EvaluateConfig(monitors=None),  # nested config
    lambda: __import__("verf.maps.mpi_fit", fromlist=["MPIFitConfig"]).MPIFitConfig(near="1"),  # Optional[float]
])
def test_wrong_kinds_of_value(make):
    with pytest.raises(InvalidInputError, match="must be"):
        make()


def test_right_values_of_other_kinds_are_kept():
    from verf.evaluation import EvaluateConfig
    from verf.maps.mpi_fit import MPIFitConfig
    from verf.monitors import LightConfig

    LightConfig(cutoff=1, sigma_px=np.float32(1.5), min_features=np.int64(20))  # int for float, numpy scalars
    MPIFitConfig(near=None, far=2.0)
    EvaluateConfig(variants=("rotation",), ray_address=None)
    assert matches((1, 2.5), tuple[float, ...]) and not matches((1, "a"), tuple[float, ...])
    assert matches([1, 2], tuple[int, int]) and not matches((1,), tuple[int, int])
    assert matches("x", typing.Literal["x", "y"]) and not matches(1, typing.Literal["x"])
    assert matches(Path("a"), Path) and matches("a", Path)
    assert matches({"a": 1}, dict[str, int]) and not matches({"a": "b"}, dict[str, int])
