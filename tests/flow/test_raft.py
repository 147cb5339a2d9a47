"""Tests of the RAFT backend with random (seeded) weights; no download, no GPU.

Set VERF_RAFT_WEIGHTS_SMALL / VERF_RAFT_WEIGHTS_LARGE to official torchvision
files to also run the accuracy check on a known shift.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from verf.errors import BackendUnavailableError, InvalidImageError, InvalidInputError, MapLoadError  # noqa: E402
from verf.flow.base import FlowBackend  # noqa: E402
from verf.flow.raft import (  # noqa: E402
    CorrBlock,
    RaftConfig,
    RaftFlow,
    build_raft_model,
    upsample_flow,
)

torch.set_num_threads(1)

# Key names and shapes read from torchvision/models/optical_flow/raft.py (raft_small):
# Conv2dNormActivation is a Sequential (0 = conv, 1 = norm, 2 = ReLU); InstanceNorm2d
# (feature encoder) has no parameters and the small context encoder has no norm.
TORCHVISION_SMALL_KEYS = {
    "feature_encoder.convnormrelu.0.weight": (32, 3, 7, 7),
    "feature_encoder.layer1.0.convnormrelu1.0.weight": (8, 32, 1, 1),
    "feature_encoder.layer2.0.downsample.0.weight": (64, 32, 1, 1),
    "feature_encoder.layer3.1.convnormrelu3.0.bias": (96,),
    "feature_encoder.conv.weight": (128, 96, 1, 1),
    "context_encoder.conv.weight": (160, 96, 1, 1),
    "update_block.motion_encoder.convcorr1.0.weight": (96, 196, 1, 1),
    "update_block.motion_encoder.convflow1.0.weight": (64, 2, 7, 7),
    "update_block.motion_encoder.conv.0.weight": (80, 128, 3, 3),
    "update_block.recurrent_block.convgru1.convz.weight": (96, 242, 3, 3),  # 96 + 82 + (160 - 96)
    "update_block.recurrent_block.convgru1.convq.bias": (96,),
    "update_block.flow_head.conv1.weight": (128, 96, 3, 3),
    "update_block.flow_head.conv2.weight": (2, 128, 3, 3),
}
TORCHVISION_LARGE_KEYS = {
    "context_encoder.convnormrelu.1.running_var": (64,),  # BatchNorm2d in the large context encoder
    "context_encoder.layer2.0.downsample.1.weight": (96,),
    "update_block.motion_encoder.convcorr2.0.weight": (192, 256, 3, 3),
    "update_block.recurrent_block.convgru1.convz.weight": (128, 384, 1, 5),
    "update_block.recurrent_block.convgru2.convr.weight": (128, 384, 5, 1),
    "mask_predictor.convrelu.0.weight": (256, 128, 3, 3),
    "mask_predictor.conv.weight": (576, 256, 1, 1),
}
# "num_params" in torchvision's Raft_Small_Weights / Raft_Large_Weights metadata.
TORCHVISION_NUM_PARAMS = {"small": 990_162, "large": 5_257_536}


def _save_random(path: Path, variant: str, seed: int = 0) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)
    state = build_raft_model(variant).state_dict()
    torch.save(state, path)
    return state


@pytest.fixture(scope="module")
def small_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("raft") / "w.pth"
    _save_random(path, "small")
    return path


@pytest.fixture(scope="module")
def small_flow(small_weights: Path) -> RaftFlow:
    return RaftFlow(small_weights, variant="small", iterations=2, device="cpu")


def _images(h: int, w: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    im0 = rng.random((h, w, 3), dtype=np.float32)
    im1 = np.roll(im0, 2, axis=1)
    return im0, im1


# --- architecture / state_dict compatibility --------------------------------


def test_small_keys_match_torchvision_sample() -> None:
    state = build_raft_model("small").state_dict()
    for key, shape in TORCHVISION_SMALL_KEYS.items():
        assert key in state, key
        assert tuple(state[key].shape) == shape, key
    # raft_small has no mask predictor, one GRU, no norm parameters in either encoder.
    assert not any(k.startswith("mask_predictor.") for k in state)
    assert not any("convgru2" in k for k in state)
    assert not any(k.startswith("feature_encoder.") and ".1.weight" in k for k in state)


def test_large_keys_match_torchvision_sample() -> None:
    state = build_raft_model("large").state_dict()
    for key, shape in TORCHVISION_LARGE_KEYS.items():
        assert key in state, key
        assert tuple(state[key].shape) == shape, key


@pytest.mark.parametrize("variant", ["small", "large"])
def test_parameter_count_matches_torchvision(variant: str) -> None:
    model = build_raft_model(variant)  # type: ignore[arg-type]
    assert sum(p.numel() for p in model.parameters()) == TORCHVISION_NUM_PARAMS[variant]


def test_upsample_constant_flow_is_scaled_by_8() -> None:
    flow = torch.zeros(1, 2, 3, 4)
    flow[:, 0] = 1.5
    flow[:, 1] = -0.5
    mask = torch.randn(1, 8 * 8 * 9, 3, 4)
    for up in (upsample_flow(flow), upsample_flow(flow, mask)):
        assert up.shape == (1, 2, 24, 32)
    # Convex combination of a constant is the constant, away from the zero-padded border.
    convex = upsample_flow(flow, mask)[0, :, 8:16, 8:24]
    torch.testing.assert_close(convex[0], torch.full_like(convex[0], 12.0))
    torch.testing.assert_close(convex[1], torch.full_like(convex[1], -4.0))


def test_corr_lookup_centre_is_the_dot_product() -> None:
    torch.manual_seed(0)
    block = CorrBlock(num_levels=2, radius=1)
    f1, f2 = torch.randn(1, 5, 4, 6), torch.randn(1, 5, 4, 6)
    pyramid = block.build_pyramid(f1, f2)
    coords = torch.stack(torch.meshgrid(torch.arange(4.0), torch.arange(6.0), indexing="ij")[::-1])[None]
    feats = block.index_pyramid(pyramid, coords)
    assert feats.shape == (1, block.out_channels, 4, 6)
    centre = feats[0, 4]  # level 0, window (1, 1) of 3x3
    torch.testing.assert_close(centre, (f1[0] * f2[0]).sum(0) / np.sqrt(5.0))
    # Window axis 0 offsets x: channel (i=2, j=1) = 7 looks at x + 1.
    torch.testing.assert_close(feats[0, 7, :, :-1], (f1[0, :, :, :-1] * f2[0, :, :, 1:]).sum(0) / np.sqrt(5.0))


# --- the backend ----------------------------------------------------------------


def test_flow_shape_dtype_finite(small_flow: RaftFlow) -> None:
    assert isinstance(small_flow, FlowBackend)
    assert small_flow.name == "raft"
    im0, im1 = _images(64, 96)
    flow = small_flow.flow(im0, im1)
    assert flow.shape == (64, 96, 2)
    assert flow.dtype == np.float32
    assert np.all(np.isfinite(flow))


def test_odd_size_is_padded(small_flow: RaftFlow) -> None:
    im0, im1 = _images(45, 61)
    flow = small_flow.flow(im0, im1)
    assert flow.shape == (45, 61, 2)
    assert np.all(np.isfinite(flow))


def test_same_file_twice_gives_identical_flow(small_weights: Path, small_flow: RaftFlow) -> None:
    again = RaftConfig(weights_path=small_weights, variant="small", iterations=2, device="cpu").setup()
    im0, im1 = _images(64, 96)
    np.testing.assert_array_equal(small_flow.flow(im0, im1), again.flow(im0, im1))


@pytest.mark.parametrize("wrapper", ["state_dict", "model"])
def test_wrapped_checkpoint_loads(tmp_path: Path, small_weights: Path, wrapper: str) -> None:
    state = torch.load(small_weights, weights_only=True)
    path = tmp_path / "ckpt.pth"
    torch.save({wrapper: state, "epoch": 3}, path)
    RaftFlow(path, variant="small", iterations=1, device="cpu")


def test_large_variant_forward(tmp_path: Path) -> None:
    path = tmp_path / "large.pth"
    _save_random(path, "large")
    flow = RaftFlow(path, variant="large", iterations=1, device="cpu").flow(*_images(64, 64))
    assert flow.shape == (64, 64, 2) and flow.dtype == np.float32
    assert np.all(np.isfinite(flow))


# --- errors -----------------------------------------------------------------------


@pytest.mark.parametrize(("variant", "file"), [("large", "raft_large_C_T_SKHT_V2"), ("small", "raft_small_C_T_V2")])
def test_no_weights_path(variant: str, file: str) -> None:
    with pytest.raises(BackendUnavailableError, match="local weights file") as info:
        RaftFlow(None, variant=variant)  # type: ignore[arg-type]
    assert file in str(info.value)
    with pytest.raises(BackendUnavailableError):
        RaftConfig().setup()


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(BackendUnavailableError, match="not found"):
        RaftFlow(tmp_path / "nope.pth", variant="small", device="cpu")


def test_truncated_file(tmp_path: Path, small_weights: Path) -> None:
    data = small_weights.read_bytes()
    path = tmp_path / "cut.pth"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(MapLoadError, match="truncated"):
        RaftFlow(path, variant="small", device="cpu")


def test_garbage_and_non_state_dict_files(tmp_path: Path) -> None:
    text = tmp_path / "text.pth"
    text.write_text("not a checkpoint")
    with pytest.raises(MapLoadError):
        RaftFlow(text, variant="small", device="cpu")
    tensor = tmp_path / "tensor.pth"
    torch.save(torch.zeros(3), tensor)
    with pytest.raises(MapLoadError, match="state_dict"):
        RaftFlow(tensor, variant="small", device="cpu")


class _Pickled:
    pass


def test_arbitrary_pickle_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "obj.pth"
    torch.save({"x": _Pickled()}, path)
    with pytest.raises(MapLoadError, match="weights_only"):
        RaftFlow(path, variant="small", device="cpu")


def test_missing_and_unexpected_keys(tmp_path: Path, small_weights: Path) -> None:
    state = torch.load(small_weights, weights_only=True)
    del state["update_block.flow_head.conv2.weight"]
    state["extra.weight"] = torch.zeros(1)
    path = tmp_path / "bad.pth"
    torch.save(state, path)
    with pytest.raises(MapLoadError) as info:
        RaftFlow(path, variant="small", device="cpu")
    msg = str(info.value)
    assert "update_block.flow_head.conv2.weight" in msg and "extra.weight" in msg


def test_wrong_variant_is_named(small_weights: Path) -> None:
    with pytest.raises(MapLoadError, match="variant='small'"):
        RaftFlow(small_weights, variant="large", device="cpu")


def test_bad_arguments(small_weights: Path) -> None:
    with pytest.raises(InvalidInputError):
        RaftFlow(small_weights, variant="medium", device="cpu")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError):
        RaftFlow(small_weights, variant="small", iterations=0, device="cpu")


def test_invalid_images(small_flow: RaftFlow) -> None:
    im0, im1 = _images(64, 96)
    with pytest.raises(InvalidImageError):
        small_flow.flow(im0, im1[:32])
    with pytest.raises(InvalidImageError):
        small_flow.flow(im0[..., 0], im1[..., 0])
    bad = im1.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(InvalidImageError):
        small_flow.flow(im0, bad)


# --- optional: official weights ------------------------------------------------------


@pytest.mark.parametrize("variant", ["small", "large"])
def test_official_weights_recover_a_shift(variant: str) -> None:
    path = os.environ.get(f"VERF_RAFT_WEIGHTS_{variant.upper()}")
    if not path:
        pytest.skip(f"set VERF_RAFT_WEIGHTS_{variant.upper()} to a torchvision raft_{variant} file")
    rng = np.random.default_rng(0)
    base = rng.random((40, 56, 3)).astype(np.float32)
    texture = np.kron(base, np.ones((4, 4, 1), np.float32))  # 160x224, 4x4-pixel blocks
    im0 = texture[:, 8:-8]
    im1 = texture[:, 5:-11]  # content moves 3 px right: image0(x) = image1(x + 3)
    flow = RaftFlow(path, variant=variant, iterations=12, device="cpu").flow(im0, im1)  # type: ignore[arg-type]
    inner = flow[16:-16, 16:-16]
    assert abs(float(np.median(inner[..., 0])) - 3.0) < 0.5
    assert abs(float(np.median(inner[..., 1]))) < 0.5
