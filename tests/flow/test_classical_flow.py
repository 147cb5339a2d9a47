import numpy as np
import pytest

from verf.errors import InvalidImageError, InvalidInputError
from verf.flow import DISConfig, DISFlow, FarnebackConfig, FarnebackFlow, RaftConfig, flow_preset, sample_flow
from verf.scenes.textures import detail_texture


def shifted_pair(dx: float, dy: float):
    import cv2

    tex = detail_texture(256, np.random.default_rng(0))
    img = np.clip(0.5 + 1.5 * tex, 0, 1)[:120, :160].copy()
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    moved = cv2.warpAffine(img, M, (160, 120), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return img, moved


@pytest.mark.parametrize("backend", [DISFlow(DISConfig("medium")), DISFlow(DISConfig("fast")), FarnebackFlow()],
                         ids=["dis-medium", "dis-fast", "farneback"])
def test_flow_recovers_a_known_shift(backend):
    img0, img1 = shifted_pair(3.25, -1.5)
    f = backend.flow(img0, img1)
    assert f.shape == (120, 160, 2) and f.dtype == np.float32
    inner = f[20:-20, 20:-20].reshape(-1, 2)
    np.testing.assert_allclose(np.median(inner, axis=0), [3.25, -1.5], atol=0.15)


def test_sample_flow_is_bilinear():
    u, v = np.meshgrid(np.arange(8, dtype=np.float32), np.arange(6, dtype=np.float32))
    field = np.stack([u * 2, v * 3], -1)
    pts = np.array([[2.5, 1.25], [0.0, 0.0], [6.75, 4.5]])
    np.testing.assert_allclose(sample_flow(field, pts), np.column_stack([pts[:, 0] * 2, pts[:, 1] * 3]), atol=1e-4)
    assert sample_flow(field, np.zeros((0, 2))).shape == (0, 2)


def test_backend_names_and_errors():
    assert DISConfig().setup().name == "dis" and FarnebackConfig().setup().name == "farneback"
    assert flow_preset("dis-fast") == DISConfig("fast") and flow_preset("farneback").setup().name == "farneback"
    assert DISConfig(variational_iterations=2).setup()._dis().getVariationalRefinementIterations() == 2
    dis = DISConfig(variational_alpha=10, variational_delta=4.5, variational_gamma=0).setup()._dis()
    assert (dis.getVariationalRefinementAlpha(), dis.getVariationalRefinementDelta(),
            dis.getVariationalRefinementGamma()) == (10.0, 4.5, 0.0)
    for bad in (dict(variational_alpha=-1.0), dict(variational_gamma=float("nan")), dict(variational_delta="5"),
                dict(variational_alpha=True)):
        with pytest.raises(InvalidInputError, match="DISConfig.variational"):
            DISConfig(**bad)
    with pytest.raises(InvalidInputError, match="unknown flow backend"):
        flow_preset("lucas")
    with pytest.raises(InvalidImageError):
        DISFlow().flow(np.zeros((10, 10, 3), np.float32), np.zeros((11, 10, 3), np.float32))


def test_flow_settings_hold_a_typed_backend_that_sets_up():
    from verf.errors import BackendUnavailableError
    from verf.monitors import FlowSettings

    assert isinstance(FlowSettings().setup(), DISFlow)
    assert isinstance(FlowSettings(backend=FarnebackConfig(levels=3)).setup(), FarnebackFlow)
    assert hash(FlowSettings(backend=RaftConfig(variant="small")))  # hashable: monitors share observations by it
    with pytest.raises(BackendUnavailableError, match="weights"):
        FlowSettings(backend=RaftConfig()).setup()


def test_choosing_raft_does_not_import_torch():
    import subprocess
    import sys

    code = "import sys, verf.flow, verf.monitors; verf.flow.RaftConfig(variant='small'); print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"
