"""RAFT optical flow (Teed & Deng, ECCV 2020): its configuration, importable without torch.

``RaftConfig(weights_path=...).setup()`` builds the backend, :class:`verf.flow.raft_net.RaftFlow`
(the network, a plain-torch rebuild of torchvision's ``raft_large`` / ``raft_small`` that loads
the official weight files unchanged). torch is imported only then, so choosing RAFT in a config
or on the command line costs nothing until it is used. The network's names (``RaftFlow``,
``RAFT``, ``build_raft_model``, ...) can also be imported from here; that imports torch.

Nothing is downloaded at run time: the user passes the path of a local weights file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from verf.config_checks import check_types

if TYPE_CHECKING:
    from verf.flow.raft_net import RaftFlow

__all__ = ["RaftConfig", "RaftVariant", "TORCHVISION_WEIGHTS", "RaftFlow", "RAFT", "build_raft_model"]

RaftVariant = Literal["large", "small"]

#: Official torchvision weight files for each variant (default weights of
#: ``raft_large`` / ``raft_small``); download one by hand and pass its path.
TORCHVISION_WEIGHTS: dict[str, str] = {
    "large": "https://download.pytorch.org/models/raft_large_C_T_SKHT_V2-ff5fadd5.pth",
    "small": "https://download.pytorch.org/models/raft_small_C_T_V2-01064c6d.pth",
}


@dataclass(frozen=True)
class RaftConfig:
    """RAFT (Teed and Deng 2020), torchvision's weights, run by torch on CPU or CUDA."""

    weights_path: Path | None = None
    """Local torchvision RAFT weights file, e.g. raft_large_C_T_SKHT_V2-ff5fadd5.pth (large) or
    raft_small_C_T_V2-01064c6d.pth (small), from https://download.pytorch.org/models/. Required."""
    variant: RaftVariant = "large"
    """Network size: 'large' (5.3M parameters, convex upsampling) or 'small' (1.0M, bilinear)."""
    iterations: int = 12
    """Number of recurrent flow updates; more is slower and usually more accurate."""
    device: str | None = None
    """Torch device, e.g. 'cpu' or 'cuda:0'; None picks CUDA when available, else CPU."""

    def __post_init__(self) -> None:
        check_types(self)

    def setup(self) -> "RaftFlow":
        """The backend: loads the weights (raises BackendUnavailableError without torch or a weights file)."""
        from verf.flow.raft_net import RaftFlow

        return RaftFlow(self.weights_path, variant=self.variant, iterations=self.iterations, device=self.device)


def __getattr__(name: str):
    # The network lives in raft_net (it needs torch); its public names stay importable from here.
    if name.startswith("__"):
        raise AttributeError(name)
    from verf.flow import raft_net

    try:
        return getattr(raft_net, name)
    except AttributeError:
        raise AttributeError(f"module 'verf.flow.raft' has no attribute {name!r}") from None
