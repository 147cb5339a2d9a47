"""The RAFT network and its flow backend (Teed & Deng, ECCV 2020); needs torch. Configure it with
:class:`verf.flow.raft.RaftConfig`, whose ``setup()`` imports this module.

Why this file re-implements the network: torchvision's PyPI wheel does not import
beside the CPU build of torch that verf pins, so ``torchvision.models.optical_flow``
cannot be used here. This is a plain-torch rebuild of torchvision's ``raft_large``
and ``raft_small`` (``torchvision/models/optical_flow/raft.py`` and ``_utils.py``):
every module has torchvision's attribute name, layer order and channel counts, so
``state_dict()`` has exactly torchvision's keys and shapes and the official weight
files load unchanged:

* ``raft_large_C_T_SKHT_V2-ff5fadd5.pth`` (``variant="large"``, 5,257,536 parameters)
* ``raft_small_C_T_V2-01064c6d.pth`` (``variant="small"``, 990,162 parameters)

Nothing is downloaded at run time: the user passes the path of a local file, which
is read with ``torch.load(..., weights_only=True)`` (no arbitrary unpickling).

Memory: the all-pairs correlation volume holds (H/8 * W/8)^2 floats, e.g. 92 MB at
640x480 but about 4 GB at 1920x1080; downscale large images before calling.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

from verf.camera import check_image
from verf.errors import BackendUnavailableError, InvalidImageError, InvalidInputError, MapLoadError

try:
    import torch
    import torch.nn.functional as F
    from torch import Tensor, nn
except ImportError:  # torch is an optional dependency (verf[torch])
    raise BackendUnavailableError(
        "the RAFT flow backend needs torch; install it with: pip install 'verf[torch]'"
    ) from None

from verf.flow.raft import TORCHVISION_WEIGHTS, RaftVariant  # noqa: E402

__all__ = [
    "RAFT",
    "RaftFlow",
    "build_raft_model",
]

NormFactory = Callable[[int], nn.Module]


# ---------------------------------------------------------------------------
# Building blocks (names mirror torchvision so the state_dict keys match)
# ---------------------------------------------------------------------------


class ConvNormAct(nn.Sequential):
    """conv -> [norm] -> [ReLU], laid out like ``torchvision.ops.Conv2dNormActivation``.

    Children are numbered 0, 1, 2 as in torchvision, giving keys such as
    ``convnormrelu.0.weight``. As there, the conv has a bias only when there is no
    norm layer unless ``bias`` says otherwise, and padding keeps the size at stride 1.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        kernel_size: int,
        stride: int = 1,
        norm_layer: NormFactory | None = None,
        activation: bool = True,
        bias: bool | None = None,
    ) -> None:
        if bias is None:
            bias = norm_layer is None
        layers: list[nn.Module] = [
            nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding=(kernel_size - 1) // 2, bias=bias)
        ]
        if norm_layer is not None:
            layers.append(norm_layer(out_channels))
        if activation:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)


class ResidualBlock(nn.Module):
    """Two 3x3 conv-norm-relu with a (projected) skip; the block of raft_large."""

    def __init__(self, in_channels: int, out_channels: int, *, norm_layer: NormFactory | None, stride: int = 1) -> None:
        super().__init__()
        # bias=True even with a norm layer: torchvision (and the original RAFT) freeze
        # BatchNorm after the first dataset, so the bias is trained and stored.
        self.convnormrelu1 = ConvNormAct(
            in_channels, out_channels, kernel_size=3, stride=stride, norm_layer=norm_layer, bias=True
        )
        self.convnormrelu2 = ConvNormAct(out_channels, out_channels, kernel_size=3, norm_layer=norm_layer, bias=True)
        self.downsample: nn.Module
        if stride == 1:
            self.downsample = nn.Identity()
        else:
            self.downsample = ConvNormAct(
                in_channels, out_channels, kernel_size=1, stride=stride, norm_layer=norm_layer, activation=False, bias=True
            )
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        y = self.convnormrelu2(self.convnormrelu1(x))
        return self.relu(self.downsample(x) + y)


class BottleneckBlock(nn.Module):
    """1x1 -> 3x3 -> 1x1 bottleneck (width out/4) with a skip; the block of raft_small."""

    def __init__(self, in_channels: int, out_channels: int, *, norm_layer: NormFactory | None, stride: int = 1) -> None:
        super().__init__()
        mid = out_channels // 4
        self.convnormrelu1 = ConvNormAct(in_channels, mid, kernel_size=1, norm_layer=norm_layer, bias=True)
        self.convnormrelu2 = ConvNormAct(mid, mid, kernel_size=3, stride=stride, norm_layer=norm_layer, bias=True)
        self.convnormrelu3 = ConvNormAct(mid, out_channels, kernel_size=1, norm_layer=norm_layer, bias=True)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module
        if stride == 1:
            self.downsample = nn.Identity()
        else:
            self.downsample = ConvNormAct(
                in_channels, out_channels, kernel_size=1, stride=stride, norm_layer=norm_layer, activation=False, bias=True
            )

    def forward(self, x: Tensor) -> Tensor:
        y = self.convnormrelu3(self.convnormrelu2(self.convnormrelu1(x)))
        return self.relu(self.downsample(x) + y)


class FeatureEncoder(nn.Module):
    """Image -> features at 1/8 resolution; used as both feature and context encoder."""

    def __init__(
        self,
        *,
        block: type[ResidualBlock] | type[BottleneckBlock],
        layers: Sequence[int],
        norm_layer: NormFactory | None,
        strides: Sequence[int] = (2, 1, 2, 2),
    ) -> None:
        super().__init__()
        if len(layers) != 5 or len(strides) != 4:
            raise ValueError(f"need 5 layer widths and 4 strides, got {layers} and {strides}")
        self.convnormrelu = ConvNormAct(3, layers[0], kernel_size=7, stride=strides[0], norm_layer=norm_layer, bias=True)
        self.layer1 = self._two_blocks(block, layers[0], layers[1], norm_layer, strides[1])
        self.layer2 = self._two_blocks(block, layers[1], layers[2], norm_layer, strides[2])
        self.layer3 = self._two_blocks(block, layers[2], layers[3], norm_layer, strides[3])
        self.conv = nn.Conv2d(layers[3], layers[4], kernel_size=1)
        self.output_dim = layers[4]

        # Same initialisation as torchvision (matters only without loaded weights).
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, (nn.BatchNorm2d, nn.InstanceNorm2d)):
                if m.weight is not None:
                    nn.init.constant_(m.weight, 1)
                if m.bias is not None:
                    nn.init.constant_(m.bias, 0)

    @staticmethod
    def _two_blocks(
        block: type[ResidualBlock] | type[BottleneckBlock],
        in_channels: int,
        out_channels: int,
        norm_layer: NormFactory | None,
        first_stride: int,
    ) -> nn.Sequential:
        return nn.Sequential(
            block(in_channels, out_channels, norm_layer=norm_layer, stride=first_stride),
            block(out_channels, out_channels, norm_layer=norm_layer, stride=1),
        )

    def forward(self, x: Tensor) -> Tensor:
        x = self.convnormrelu(x)
        x = self.layer3(self.layer2(self.layer1(x)))
        return self.conv(x)


class MotionEncoder(nn.Module):
    """Encodes (current flow, correlation features) for the update block."""

    def __init__(
        self, *, in_channels_corr: int, corr_layers: Sequence[int], flow_layers: Sequence[int], out_channels: int
    ) -> None:
        super().__init__()
        if len(corr_layers) not in (1, 2) or len(flow_layers) != 2:
            raise ValueError(f"need 1 or 2 corr layers and 2 flow layers, got {corr_layers}, {flow_layers}")
        self.convcorr1 = ConvNormAct(in_channels_corr, corr_layers[0], kernel_size=1)
        self.convcorr2: nn.Module = (
            ConvNormAct(corr_layers[0], corr_layers[1], kernel_size=3) if len(corr_layers) == 2 else nn.Identity()
        )
        self.convflow1 = ConvNormAct(2, flow_layers[0], kernel_size=7)
        self.convflow2 = ConvNormAct(flow_layers[0], flow_layers[1], kernel_size=3)
        # out_channels - 2: the raw flow is concatenated to the output.
        self.conv = ConvNormAct(corr_layers[-1] + flow_layers[-1], out_channels - 2, kernel_size=3)
        self.out_channels = out_channels

    def forward(self, flow: Tensor, corr_features: Tensor) -> Tensor:
        corr = self.convcorr2(self.convcorr1(corr_features))
        flo = self.convflow2(self.convflow1(flow))
        out = self.conv(torch.cat([corr, flo], dim=1))
        return torch.cat([out, flow], dim=1)


class ConvGRU(nn.Module):
    """Convolutional GRU cell."""

    def __init__(
        self, *, input_size: int, hidden_size: int, kernel_size: int | tuple[int, int], padding: int | tuple[int, int]
    ) -> None:
        super().__init__()
        c = hidden_size + input_size
        self.convz = nn.Conv2d(c, hidden_size, kernel_size=kernel_size, padding=padding)
        self.convr = nn.Conv2d(c, hidden_size, kernel_size=kernel_size, padding=padding)
        self.convq = nn.Conv2d(c, hidden_size, kernel_size=kernel_size, padding=padding)

    def forward(self, h: Tensor, x: Tensor) -> Tensor:
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.convz(hx))
        r = torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)))
        return (1 - z) * h + z * q


class RecurrentBlock(nn.Module):
    """One or two ConvGRUs in sequence (large: separable 1x5 then 5x1; small: one 3x3)."""

    def __init__(
        self,
        *,
        input_size: int,
        hidden_size: int,
        kernel_size: Sequence[int | tuple[int, int]],
        padding: Sequence[int | tuple[int, int]],
    ) -> None:
        super().__init__()
        if len(kernel_size) != len(padding) or len(kernel_size) not in (1, 2):
            raise ValueError(f"need 1 or 2 GRU kernels with matching paddings, got {kernel_size}, {padding}")
        self.convgru1 = ConvGRU(
            input_size=input_size, hidden_size=hidden_size, kernel_size=kernel_size[0], padding=padding[0]
        )
        self.convgru2: ConvGRU | None = None
        if len(kernel_size) == 2:
            self.convgru2 = ConvGRU(
                input_size=input_size, hidden_size=hidden_size, kernel_size=kernel_size[1], padding=padding[1]
            )
        self.hidden_size = hidden_size

    def forward(self, h: Tensor, x: Tensor) -> Tensor:
        h = self.convgru1(h, x)
        if self.convgru2 is not None:
            h = self.convgru2(h, x)
        return h


class FlowHead(nn.Module):
    """Hidden state -> delta flow (2 channels)."""

    def __init__(self, *, in_channels: int, hidden_size: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, hidden_size, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden_size, 2, 3, padding=1)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv2(self.relu(self.conv1(x)))


class UpdateBlock(nn.Module):
    """Motion encoder + recurrent block + flow head: one refinement step."""

    def __init__(self, *, motion_encoder: MotionEncoder, recurrent_block: RecurrentBlock, flow_head: FlowHead) -> None:
        super().__init__()
        self.motion_encoder = motion_encoder
        self.recurrent_block = recurrent_block
        self.flow_head = flow_head
        self.hidden_state_size = recurrent_block.hidden_size

    def forward(self, hidden_state: Tensor, context: Tensor, corr_features: Tensor, flow: Tensor) -> tuple[Tensor, Tensor]:
        motion = self.motion_encoder(flow, corr_features)
        hidden_state = self.recurrent_block(hidden_state, torch.cat([context, motion], dim=1))
        return hidden_state, self.flow_head(hidden_state)


class MaskPredictor(nn.Module):
    """Predicts the 8x8x9 convex-upsampling weights from the hidden state (large only)."""

    def __init__(self, *, in_channels: int, hidden_size: int, multiplier: float = 0.25) -> None:
        super().__init__()
        self.convrelu = ConvNormAct(in_channels, hidden_size, kernel_size=3)
        self.conv = nn.Conv2d(hidden_size, 8 * 8 * 9, 1, padding=0)
        # 0.25 as in the original code ("down-weights the gradients"); part of the trained model.
        self.multiplier = multiplier

    def forward(self, x: Tensor) -> Tensor:
        return self.multiplier * self.conv(self.convrelu(x))


def _grid_sample_abs(img: Tensor, coords: Tensor) -> Tensor:
    """``F.grid_sample`` with absolute pixel coordinates (x, y) in the last dim, align_corners=True."""
    h, w = img.shape[-2:]
    x, y = coords.split([1, 1], dim=-1)
    grid = torch.cat([2 * x / (w - 1) - 1, 2 * y / (h - 1) - 1], dim=-1)
    return F.grid_sample(img, grid, mode="bilinear", align_corners=True)


class CorrBlock(nn.Module):
    """All-pairs correlation pyramid and its lookup within an (inf-norm) radius.

    Unlike torchvision, which keeps the pyramid on the module between the two calls,
    ``build_pyramid`` returns it and ``index_pyramid`` takes it (no state; same maths).
    """

    def __init__(self, *, num_levels: int = 4, radius: int = 4) -> None:
        super().__init__()
        self.num_levels = num_levels
        self.radius = radius
        self.out_channels = num_levels * (2 * radius + 1) ** 2

    def build_pyramid(self, fmap1: Tensor, fmap2: Tensor) -> list[Tensor]:
        b, c, h, w = fmap1.shape
        corr = torch.matmul(fmap1.reshape(b, c, h * w).transpose(1, 2), fmap2.reshape(b, c, h * w))
        corr = corr.reshape(b * h * w, 1, h, w) / torch.sqrt(torch.tensor(float(c), device=corr.device))
        pyramid = [corr]
        for _ in range(self.num_levels - 1):
            corr = F.avg_pool2d(corr, kernel_size=2, stride=2)
            pyramid.append(corr)
        return pyramid

    def index_pyramid(self, pyramid: list[Tensor], centroids_coords: Tensor) -> Tensor:
        side = 2 * self.radius + 1
        d = torch.linspace(-self.radius, self.radius, side, device=centroids_coords.device)
        # As in torchvision/original RAFT: the first window axis offsets x, the second y.
        # The trained weights depend on this channel order, so keep it.
        delta = torch.stack(torch.meshgrid(d, d, indexing="ij"), dim=-1).view(1, side, side, 2)
        b, _, h, w = centroids_coords.shape
        centroids = centroids_coords.permute(0, 2, 3, 1).reshape(b * h * w, 1, 1, 2)
        features = []
        for corr in pyramid:
            features.append(_grid_sample_abs(corr, centroids + delta).view(b, h, w, -1))
            centroids = centroids / 2
        return torch.cat(features, dim=-1).permute(0, 3, 1, 2).contiguous()


def make_coords_grid(batch_size: int, h: int, w: int, device: torch.device | str | None = None) -> Tensor:
    """(B, 2, h, w) pixel coordinates, channel 0 = x (column), channel 1 = y (row)."""
    ys, xs = torch.meshgrid(
        torch.arange(h, device=device, dtype=torch.float32),
        torch.arange(w, device=device, dtype=torch.float32),
        indexing="ij",
    )
    return torch.stack([xs, ys], dim=0)[None].repeat(batch_size, 1, 1, 1)


def upsample_flow(flow: Tensor, up_mask: Tensor | None = None) -> Tensor:
    """Upsample a 1/8-resolution flow by 8: convex combination of 3x3 neighbours, or bilinear."""
    b, _, h, w = flow.shape
    if up_mask is None:
        return 8 * F.interpolate(flow, size=(8 * h, 8 * w), mode="bilinear", align_corners=True)
    weights = torch.softmax(up_mask.view(b, 1, 9, 8, 8, h, w), dim=2)
    neighbours = F.unfold(8 * flow, kernel_size=3, padding=1).view(b, 2, 9, 1, 1, h, w)
    up = torch.sum(weights * neighbours, dim=2)  # (b, 2, 8, 8, h, w)
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, 2, 8 * h, 8 * w)


class RAFT(nn.Module):
    """The RAFT network; attribute names are torchvision's ``RAFT`` ones."""

    def __init__(
        self,
        *,
        feature_encoder: FeatureEncoder,
        context_encoder: FeatureEncoder,
        corr_block: CorrBlock,
        update_block: UpdateBlock,
        mask_predictor: MaskPredictor | None = None,
    ) -> None:
        super().__init__()
        self.feature_encoder = feature_encoder
        self.context_encoder = context_encoder
        self.corr_block = corr_block
        self.update_block = update_block
        self.mask_predictor = mask_predictor

    def forward(
        self, image1: Tensor, image2: Tensor, num_flow_updates: int = 12, *, only_last: bool = False
    ) -> list[Tensor]:
        """image1, image2: (B, 3, H, W) in [-1, 1], H and W multiples of 8.

        Returns the upsampled flow after every update, as torchvision does, or only
        the final one when ``only_last`` (cheaper; identical last element). Flow
        channel 0 is dx, channel 1 is dy, from image1's pixel to image2.
        """
        b, _, h, w = image1.shape
        if image2.shape != image1.shape:
            raise ValueError(f"input images must have the same shape, got {tuple(image1.shape)} and {tuple(image2.shape)}")
        if h % 8 or w % 8:
            raise ValueError(f"input height and width must be multiples of 8, got {h}x{w}")

        fmap1, fmap2 = torch.chunk(self.feature_encoder(torch.cat([image1, image2], dim=0)), chunks=2, dim=0)
        pyramid = self.corr_block.build_pyramid(fmap1, fmap2)

        context_out = self.context_encoder(image1)
        hidden_size = self.update_block.hidden_state_size
        hidden_state, context = torch.split(context_out, [hidden_size, context_out.shape[1] - hidden_size], dim=1)
        hidden_state = torch.tanh(hidden_state)
        context = F.relu(context)

        coords0 = make_coords_grid(b, h // 8, w // 8, device=fmap1.device)
        coords1 = coords0.clone()
        predictions: list[Tensor] = []
        for i in range(num_flow_updates):
            coords1 = coords1.detach()  # no gradient through the lookup position, as in the paper
            corr_features = self.corr_block.index_pyramid(pyramid, coords1)
            hidden_state, delta_flow = self.update_block(hidden_state, context, corr_features, coords1 - coords0)
            coords1 = coords1 + delta_flow
            if only_last and i < num_flow_updates - 1:
                continue
            up_mask = None if self.mask_predictor is None else self.mask_predictor(hidden_state)
            predictions.append(upsample_flow(coords1 - coords0, up_mask))
        return predictions


def build_raft_model(variant: RaftVariant = "large") -> RAFT:
    """An untrained RAFT with torchvision's ``raft_large`` or ``raft_small`` hyper-parameters."""
    if variant == "large":
        feature_encoder = FeatureEncoder(block=ResidualBlock, layers=(64, 64, 96, 128, 256), norm_layer=nn.InstanceNorm2d)
        context_encoder = FeatureEncoder(block=ResidualBlock, layers=(64, 64, 96, 128, 256), norm_layer=nn.BatchNorm2d)
        corr_block = CorrBlock(num_levels=4, radius=4)
        motion_encoder = MotionEncoder(
            in_channels_corr=corr_block.out_channels, corr_layers=(256, 192), flow_layers=(128, 64), out_channels=128
        )
        hidden, gru_kernels, gru_pads = 128, ((1, 5), (5, 1)), ((0, 2), (2, 0))
        flow_head_hidden, use_mask = 256, True
    elif variant == "small":
        feature_encoder = FeatureEncoder(block=BottleneckBlock, layers=(32, 32, 64, 96, 128), norm_layer=nn.InstanceNorm2d)
        context_encoder = FeatureEncoder(block=BottleneckBlock, layers=(32, 32, 64, 96, 160), norm_layer=None)
        corr_block = CorrBlock(num_levels=4, radius=3)
        motion_encoder = MotionEncoder(
            in_channels_corr=corr_block.out_channels, corr_layers=(96,), flow_layers=(64, 32), out_channels=82
        )
        hidden, gru_kernels, gru_pads = 96, (3,), (1,)
        flow_head_hidden, use_mask = 128, False
    else:
        raise InvalidInputError(f"RAFT variant must be 'large' or 'small', got {variant!r}")

    # The context encoder's output is split into the GRU's initial hidden state and the context.
    context_channels = context_encoder.output_dim - hidden
    recurrent_block = RecurrentBlock(
        input_size=motion_encoder.out_channels + context_channels,
        hidden_size=hidden,
        kernel_size=gru_kernels,
        padding=gru_pads,
    )
    update_block = UpdateBlock(
        motion_encoder=motion_encoder,
        recurrent_block=recurrent_block,
        flow_head=FlowHead(in_channels=hidden, hidden_size=flow_head_hidden),
    )
    mask_predictor = MaskPredictor(in_channels=hidden, hidden_size=256, multiplier=0.25) if use_mask else None
    return RAFT(
        feature_encoder=feature_encoder,
        context_encoder=context_encoder,
        corr_block=corr_block,
        update_block=update_block,
        mask_predictor=mask_predictor,
    )


# ---------------------------------------------------------------------------
# Weights loading
# ---------------------------------------------------------------------------


def _weights_hint(variant: str) -> str:
    url = TORCHVISION_WEIGHTS.get(variant, TORCHVISION_WEIGHTS["large"])
    return f"download torchvision's {url.rsplit('/', 1)[-1]} ({url}) and pass its path as weights_path"


def _short(exc: BaseException) -> str:
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {first[:200]}" if first else type(exc).__name__


def _read_state_dict(path: Path, variant: str) -> dict[str, Tensor]:
    if not path.exists():
        raise BackendUnavailableError(f"RAFT weights file not found: {path}; {_weights_hint(variant)}")
    if not path.is_file():
        raise BackendUnavailableError(f"RAFT weights path is not a file: {path}; {_weights_hint(variant)}")
    try:
        # Always CPU first: a file saved on a GPU must load on a CPU-only machine.
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # RuntimeError (bad zip), UnpicklingError (not plain tensors), EOFError, ...
        raise MapLoadError(
            f"cannot read RAFT weights {path}: the file is truncated, corrupt, or not a plain torch "
            f"state_dict (only weights_only=True files are accepted) ({_short(e)})"
        ) from None

    if isinstance(obj, Mapping):
        for key in ("state_dict", "model"):
            if isinstance(obj.get(key), Mapping):
                obj = obj[key]
                break
    if not isinstance(obj, Mapping) or not obj:
        raise MapLoadError(
            f"{path} does not hold a RAFT state_dict (got {type(obj).__name__}); "
            "expected a dict of tensors, or a dict with a 'state_dict' or 'model' entry"
        )
    bad = [k for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, Tensor)]
    if bad:
        raise MapLoadError(f"{path} is not a state_dict: entries {bad[:5]!r} are not named tensors")
    state = dict(obj)
    if all(k.startswith("module.") for k in state):  # saved from DataParallel/DDP
        state = {k[len("module.") :]: v for k, v in state.items()}
    return state


def _check_keys(model: RAFT, state: Mapping[str, Tensor], path: Path, variant: str) -> None:
    expected = model.state_dict()
    # BatchNorm's num_batches_tracked is not used at inference and older files may lack it.
    missing = sorted(k for k in expected.keys() - state.keys() if not k.endswith("num_batches_tracked"))
    unexpected = sorted(state.keys() - expected.keys())
    wrong_shape = [
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in expected.keys() & state.keys()
        if state[k].shape != expected[k].shape
    ]
    if not (missing or unexpected or wrong_shape):
        return
    parts = [f"{path} does not match RAFT variant={variant!r}"]
    if missing:
        parts.append(f"{len(missing)} missing keys, e.g. {missing[:5]}")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected keys, e.g. {unexpected[:5]}")
    if wrong_shape:
        parts.append(f"{len(wrong_shape)} shape mismatches, e.g. {wrong_shape[:3]}")
    file_is_large = "mask_predictor.conv.weight" in state
    other = "large" if file_is_large else "small"
    if other != variant and any(k.startswith("update_block.") for k in state):
        parts.append(f"the file looks like raft_{other} weights: use variant={other!r}")
    else:
        parts.append(f"expected torchvision's raft_{variant} weights; {_weights_hint(variant)}")
    raise MapLoadError("; ".join(parts))


# ---------------------------------------------------------------------------
# The backend
# ---------------------------------------------------------------------------


class RaftFlow:
    """Dense flow from RAFT with weights read from a local torchvision weights file.

    ``flow(image0, image1)`` returns F (H, W, 2) float32 with image0(x) ~ image1(x + F(x)),
    channel 0 = dx (columns), channel 1 = dy (rows): RAFT's own output convention.

    Images are mapped from [0, 1] to [-1, 1] (torchvision's ``OpticalFlow`` transform)
    and replicate-padded on the right and bottom to multiples of 8 and at least 128
    pixels a side (torchvision's documented ``min_size``: below it the coarsest
    correlation level is 1 pixel wide and its lookup divides by zero); the flow is
    cropped back to the input size.
    """

    name = "raft"

    def __init__(
        self,
        weights_path: str | Path | None,
        variant: RaftVariant = "large",
        iterations: int = 12,
        device: str | None = None,
    ) -> None:
        if variant not in ("large", "small"):
            raise InvalidInputError(f"RAFT variant must be 'large' or 'small', got {variant!r}")
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
            raise InvalidInputError(f"iterations must be an integer >= 1, got {iterations!r}")
        if weights_path is None:
            raise BackendUnavailableError(
                "RAFT needs a local weights file (verf never downloads weights at run time); "
                f"{_weights_hint(variant)}"
            )
        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        try:
            self.device = torch.device(device)
        except (RuntimeError, TypeError) as e:
            raise InvalidInputError(f"invalid torch device {device!r} ({_short(e)})") from None
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise BackendUnavailableError(f"device {device!r} was asked for but CUDA is not available")

        self.variant: RaftVariant = variant
        self.iterations = int(iterations)
        self.weights_path = Path(weights_path).expanduser()

        state = _read_state_dict(self.weights_path, variant)
        model = build_raft_model(variant)
        _check_keys(model, state, self.weights_path, variant)
        model.load_state_dict(state, strict=False)  # strictness checked above (num_batches_tracked optional)
        self.model = model.to(self.device).eval()
        self._min_side = 8 * 2 ** (model.corr_block.num_levels - 1) * 2  # coarsest level >= 2 px

    def __repr__(self) -> str:
        return f"RaftFlow(variant={self.variant!r}, iterations={self.iterations}, device='{self.device}', weights='{self.weights_path}')"

    def _to_tensor(self, image: np.ndarray, ph: int, pw: int) -> Tensor:
        t = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].to(self.device)
        t = t * 2.0 - 1.0  # [0, 1] -> [-1, 1], i.e. normalize(mean=0.5, std=0.5)
        if ph or pw:
            t = F.pad(t, (0, pw, 0, ph), mode="replicate")
        return t

    def flow(self, image0: np.ndarray, image1: np.ndarray) -> np.ndarray:
        """image0, image1: float32 RGB (H, W, 3) in [0, 1]. Returns flow (H, W, 2) float32."""
        im0 = check_image(image0, "image0")
        im1 = check_image(image1, "image1")
        if im0.shape != im1.shape:
            raise InvalidImageError(
                f"image0 and image1 must have the same shape, got {im0.shape} and {im1.shape}"
            )
        h, w = im0.shape[:2]
        ph = max(-(-h // 8) * 8, self._min_side) - h
        pw = max(-(-w // 8) * 8, self._min_side) - w
        with torch.inference_mode():
            t0 = self._to_tensor(im0, ph, pw)
            t1 = self._to_tensor(im1, ph, pw)
            out = self.model(t0, t1, num_flow_updates=self.iterations, only_last=True)[-1]
            flow = out[0, :, :h, :w].permute(1, 2, 0).float().cpu().numpy()
        return np.ascontiguousarray(flow, dtype=np.float32)
