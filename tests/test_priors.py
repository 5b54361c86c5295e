"""Tests of ddso.priors: the PosePrior protocol, ConstantMotion, NoPrior, the canonical camera
and TrajNetPrior (ONNX through onnxruntime).

Most TrajNet tests use hand-made ONNX graphs (onnx.helper) with a known output, so they need no
torch; the ones that export a random-weight TrajNet with training.export skip without torch.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import ddso
from ddso.errors import CalibrationError, InvalidInput, ModelError
from ddso.priors import (
    BUNDLED_MODEL,
    CanonicalCamera,
    CanonicalWarp,
    ConstantMotion,
    NoPrior,
    PosePrior,
    TrajNetPrior,
    pose_vector_to_matrix,
    to_canonical,
)

ROOT = Path(__file__).resolve().parents[1]

KITTI = ddso.Camera(718.856, 718.856, 607.1928, 185.2157, 1241, 376)
KINECT = ddso.Camera(525.0, 525.0, 320.0, 240.0, 640, 480)


def _assert_rigid(T: np.ndarray) -> None:
    assert isinstance(T, np.ndarray) and T.shape == (4, 4) and T.dtype == np.float64
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


# ----------------------------------------------------------------------------------------------
# Protocol and simple priors
# ----------------------------------------------------------------------------------------------


def test_simple_priors_and_custom_callables_follow_the_protocol():
    image = np.zeros((8, 8), np.uint8)
    assert NoPrior()(image, image) is None
    cm = ConstantMotion()
    assert cm(image, image) is None
    motion = pose_vector_to_matrix([0.01, -0.02, 0.03, 0.1, 0.2, 1.0])
    cm.observe(motion)
    got = cm(image, image)
    np.testing.assert_array_equal(got, motion)
    got[0, 0] = 7.0  # a copy: the caller cannot change the prior's state
    np.testing.assert_array_equal(cm(image, image), motion)
    cm.reset()
    assert cm(image, image) is None
    with pytest.raises(InvalidInput):
        cm.observe(np.eye(3))
    with pytest.raises(InvalidInput):
        cm.observe(np.full((4, 4), np.nan))

    def yaw_prior(previous: np.ndarray, current: np.ndarray) -> np.ndarray:
        return pose_vector_to_matrix([0, 0.01, 0, 0, 0, 0])

    for prior in (NoPrior(), ConstantMotion(), yaw_prior):
        assert isinstance(prior, PosePrior)


def test_pose_vector_to_matrix():
    T = pose_vector_to_matrix([0.0, np.pi / 2, 0.0, 1.0, 2.0, 3.0])
    _assert_rigid(T)
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-12)  # yaw by 90°: z → x
    np.testing.assert_array_equal(T[:3, 3], [1, 2, 3])
    np.testing.assert_array_equal(pose_vector_to_matrix(np.zeros(6)), np.eye(4))
    _assert_rigid(pose_vector_to_matrix([1e-9, 0, -1e-9, 0, 0, 0]))
    with pytest.raises(InvalidInput):
        pose_vector_to_matrix([1, 2, 3])


# ----------------------------------------------------------------------------------------------
# Canonical camera
# ----------------------------------------------------------------------------------------------


def test_canonical_camera_definition_and_metadata_round_trip():
    c = CanonicalCamera()
    assert (c.width, c.height, c.focal, c.cx, c.cy) == (208, 64, pytest.approx(124.8), 103.5, 31.5)
    assert CanonicalCamera.from_metadata(c.metadata()) == c
    z = CanonicalCamera(320, 96, 0.5, "zero")
    assert CanonicalCamera.from_metadata(z.metadata()) == z
    cam = c.camera()
    assert (cam.width, cam.height) == (208, 64) and cam.fx == pytest.approx(124.8)
    with pytest.raises(InvalidInput):
        CanonicalCamera(padding="mirror")  # type: ignore[arg-type]


def test_kitti_fills_the_canonical_window_and_kinect_is_padded():
    kitti = CanonicalWarp.plan(KITTI)
    assert (kitti.pool_x, kitti.pool_y) == (5, 5)
    assert kitti.coverage() > 0.99
    kinect = CanonicalWarp.plan(KINECT)
    valid = kinect.valid_mask()
    assert valid.any(axis=1).all()  # every row sees the image: cropped top and bottom
    cols = np.flatnonzero(valid.all(axis=0))
    # 640 px at 124.8/525 → 152 canonical columns, centred: about 28 padded on each side.
    assert 148 <= len(cols) <= 154
    assert abs(cols[0] - (207 - cols[-1])) <= 1 and 26 <= cols[0] <= 30


@pytest.mark.parametrize("camera", [KITTI, KINECT, ddso.Camera(100.0, 110.0, 50.3, 30.1, 120, 64)])
def test_canonical_warp_maps_pixels_by_the_intrinsics(camera):
    """Images of the pixel coordinates (ramps u and v) come out as the source coordinates that
    the intrinsics transform predicts: u = cx + (u' − c'x)·fx/f', v likewise; so a 3-D point
    projects to matching pixels in the source and the canonical camera."""
    c = CanonicalCamera()
    warp = CanonicalWarp.plan(camera, c)
    h, w = camera.height, camera.width
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    cu, cv = to_canonical(u, warp), to_canonical(v, warp)
    # Compare inside the valid window, one pooled pixel away from its border (where edge
    # padding clamps).
    inner = warp.valid_mask()
    margin = 2
    inner[:margin], inner[-margin:], inner[:, :margin], inner[:, -margin:] = False, False, False, False
    xs, ys = np.meshgrid(np.arange(c.width), np.arange(c.height))
    exp_u = camera.cx + (xs - c.cx) * camera.fx / c.focal
    exp_v = camera.cy + (ys - c.cy) * camera.fy / c.focal
    ok = inner & (exp_u > warp.pool_x) & (exp_u < w - 1 - warp.pool_x) & (exp_v > warp.pool_y) & (exp_v < h - 1 - warp.pool_y)
    assert ok.mean() > 0.5
    np.testing.assert_allclose(cu[ok], exp_u[ok], atol=1e-2)
    np.testing.assert_allclose(cv[ok], exp_v[ok], atol=1e-2)
    # A 3-D point: projected by each camera's intrinsics, the same pixel content.
    X = np.array([0.3, -0.1, 2.0])
    p_src = camera.K @ X
    p_can = c.K @ X
    u_src, u_can = p_src[0] / p_src[2], p_can[0] / p_can[2]
    x0 = int(np.floor(u_can))
    y0 = int(round(p_can[1] / p_can[2]))
    interp = cu[y0, x0] + (u_can - x0) * (cu[y0, x0 + 1] - cu[y0, x0])
    assert interp == pytest.approx(u_src, abs=1e-2)


def test_canonical_padding_modes_and_errors():
    image = np.full((480, 640), 200, np.uint8)
    edge = to_canonical(image, CanonicalWarp.plan(KINECT, CanonicalCamera(padding="edge")))
    zero_warp = CanonicalWarp.plan(KINECT, CanonicalCamera(padding="zero"))
    zero = to_canonical(image, zero_warp)
    assert edge.dtype == np.float32 and edge.shape == (64, 208)
    np.testing.assert_allclose(edge, 200.0, atol=1e-3)
    valid = zero_warp.valid_mask()
    assert np.all(zero[:, :20] == 0) and np.all(zero[:, -20:] == 0)
    np.testing.assert_allclose(zero[:, 40:-40], 200.0, atol=1e-3)
    assert valid[:, 40:-40].all() and not valid[:, :20].any()
    with pytest.raises(CalibrationError):
        to_canonical(np.zeros((100, 100), np.uint8), zero_warp)
    with pytest.raises(InvalidInput):
        to_canonical(np.zeros((480, 640, 3), np.uint8), zero_warp)


@pytest.mark.parametrize("camera", [KITTI, KINECT, ddso.Camera(100.0, 110.0, 50.3, 30.1, 120, 64)])
@pytest.mark.parametrize("padding", ["edge", "zero"])
def test_the_core_resampler_is_the_numpy_warp(camera, padding):
    """The prior resamples in the core (``CanonicalWarp.resampler``): on uint8 frames the
    network input is bit-identical to the numpy reference, on float32 frames within rounding."""
    warp = CanonicalWarp.plan(camera, CanonicalCamera(padding=padding))
    rng = np.random.default_rng(7)
    image = rng.integers(0, 256, (camera.height, camera.width), dtype=np.uint8)
    resample = warp.resampler()
    assert resample.size == (warp.canonical.width, warp.canonical.height)
    got = resample(image)
    assert got.dtype == np.float32 and got.shape == (warp.canonical.height, warp.canonical.width)
    assert np.array_equal(got, to_canonical(image, warp))
    # A non-contiguous view of the same pixels, and float32 frames.
    wide = np.zeros((camera.height, 2 * camera.width), np.uint8)
    wide[:, ::2] = image
    assert np.array_equal(resample(wide[:, ::2]), got)
    floats = image.astype(np.float32) + np.float32(0.25)
    np.testing.assert_allclose(resample(floats), to_canonical(floats, warp), atol=1e-3)


def test_the_core_resampler_refuses_bad_frames_and_plans():
    resample = CanonicalWarp.plan(KINECT).resampler()
    with pytest.raises(InvalidInput, match="640×480"):
        resample(np.zeros((100, 100), np.uint8))
    with pytest.raises(InvalidInput, match="uint8 or float32"):
        resample(np.zeros((480, 640), np.int64))
    with pytest.raises(InvalidInput, match="padding"):
        ddso._core.Resampler(640, 480, 4, 4, 208, 64, 1.0, 0.0, 1.0, 0.0, "wrap")
    with pytest.raises(InvalidInput, match="block size"):
        ddso._core.Resampler(640, 480, 700, 4, 208, 64, 1.0, 0.0, 1.0, 0.0)


# ----------------------------------------------------------------------------------------------
# TrajNetPrior with hand-made ONNX graphs
# ----------------------------------------------------------------------------------------------

#: pose = (m_prev, m_cur) @ W + b with m the mean of each canonical frame: rotation about y of
#: 1e-3·(m_cur − m_prev), translation z of 1e-3·m_cur. Swapping the frames flips the rotation.
W = np.zeros((2, 6), np.float32)
W[0, 1], W[1, 1], W[1, 5] = -1e-3, 1e-3, 1e-3
B = np.array([0, 0, 0, 0.5, 0, 0], np.float32)


def _meta(width=208, height=64, **extra) -> dict[str, str]:
    meta = {"ddso.model": "trajnet", "ddso.format_version": "1"}
    meta.update(CanonicalCamera(width, height).metadata())
    meta.update(extra)
    return meta


def _mean_model(path: Path, shape=(1, 2, 64, 208), meta: dict[str, str] | None = None) -> Path:
    """A graph with the TrajNet contract whose pose is a known function of the frame means."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper
    weight = np.zeros((shape[1], 6), np.float32)
    weight[:2] = W
    nodes = [
        helper.make_node("Constant", [], ["axes"], value=helper.make_tensor("a", TensorProto.INT64, [2], [2, 3])),
        helper.make_node("ReduceMean", ["frames", "axes"], ["means"], keepdims=0),
        helper.make_node("Constant", [], ["W"], value=helper.make_tensor("w", TensorProto.FLOAT, list(weight.shape), weight.ravel().tolist())),
        helper.make_node("Constant", [], ["B"], value=helper.make_tensor("b", TensorProto.FLOAT, [6], B.tolist())),
        helper.make_node("MatMul", ["means", "W"], ["mw"]),
        helper.make_node("Add", ["mw", "B"], ["pose"]),
    ]
    graph = helper.make_graph(
        nodes, "mean_pose",
        [helper.make_tensor_value_info("frames", TensorProto.FLOAT, list(shape))],
        [helper.make_tensor_value_info("pose", TensorProto.FLOAT, [shape[0], 6])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    for k, v in (meta if meta is not None else _meta(shape[3], shape[2])).items():
        model.metadata_props.add(key=k, value=v)
    onnx.save(model, str(path))
    return path


def _failing_model(path: Path) -> Path:
    """A graph with the TrajNet contract's signature that loads but cannot run: it reshapes the
    two frame means into seven values."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper
    ints = lambda name, values: helper.make_tensor(name, TensorProto.INT64, [len(values)], values)  # noqa: E731
    nodes = [
        helper.make_node("Constant", [], ["axes"], value=ints("a", [2, 3])),
        helper.make_node("ReduceMean", ["frames", "axes"], ["means"], keepdims=0),
        helper.make_node("Constant", [], ["shape"], value=ints("s", [1, 7])),
        helper.make_node("Reshape", ["means", "shape"], ["seven"]),
        helper.make_node("Slice", ["seven", "start", "end", "axis"], ["pose"]),
    ]
    graph = helper.make_graph(
        nodes, "failing",
        [helper.make_tensor_value_info("frames", TensorProto.FLOAT, [1, 2, 64, 208])],
        [helper.make_tensor_value_info("pose", TensorProto.FLOAT, [1, 6])],
        initializer=[ints("start", [0]), ints("end", [6]), ints("axis", [1])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    for k, v in _meta().items():
        model.metadata_props.add(key=k, value=v)
    onnx.save(model, str(path))
    return path


def _frames(camera, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 256, size=(camera.height, camera.width)).astype(np.uint8)
    b = np.clip(a.astype(np.int32) + 40, 0, 255).astype(np.uint8)
    return a, b


def test_trajnet_prior_runs_the_contract(tmp_path):
    prior = TrajNetPrior(_mean_model(tmp_path / "m.onnx"), camera=KITTI)
    prev, cur = _frames(KITTI)
    T = prior(prev, cur)
    _assert_rigid(T)
    # Exactly what the graph computes from the canonical frames, channel 0 = previous.
    warp = CanonicalWarp.plan(KITTI, prior.canonical)
    m_prev, m_cur = to_canonical(prev, warp).mean(), to_canonical(cur, warp).mean()
    expected = pose_vector_to_matrix(np.array([m_prev, m_cur]) @ W.astype(np.float64) + B)
    np.testing.assert_allclose(T, expected, atol=1e-6)
    assert T[:3, :3][0, 2] > 0  # rotation +y because the current frame is brighter
    swapped = prior(cur, prev)
    np.testing.assert_allclose(swapped[:3, :3], T[:3, :3].T, atol=1e-6)
    # uint8 and float32 frames give the same; the one-frame cache does not change results.
    np.testing.assert_allclose(prior(prev.astype(np.float32), cur.astype(np.float32)), T, atol=1e-6)
    np.testing.assert_allclose(prior(prev, cur), T, atol=1e-12)
    prior.observe(T)
    prior.reset()
    np.testing.assert_allclose(prior(prev, cur), T, atol=1e-12)
    assert isinstance(prior, PosePrior)


def test_trajnet_prior_camera_handling(tmp_path):
    path = _mean_model(tmp_path / "m.onnx")
    prior = TrajNetPrior(path)
    prev, cur = _frames(KINECT)
    with pytest.raises(InvalidInput, match="camera"):
        prior(prev, cur)
    assert prior.with_camera(KINECT) is prior
    _assert_rigid(prior(prev, cur))
    with pytest.raises(CalibrationError):
        prior(*_frames(KITTI))  # frames of another camera
    with pytest.raises(InvalidInput):
        prior(np.zeros((480, 640, 3), np.uint8), cur)
    prior.camera = KITTI
    _assert_rigid(prior(*_frames(KITTI)))
    with pytest.raises(InvalidInput):
        TrajNetPrior(path, threads=0)


def test_trajnet_prior_model_errors(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        TrajNetPrior(tmp_path / "missing.onnx")
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\x08\x07this is not a protobuf" * 50)
    with pytest.raises(ModelError, match="cannot load"):
        TrajNetPrior(corrupt)
    # Input of the wrong shape: three channels, or another size than its metadata says.
    with pytest.raises(ModelError, match="input"):
        TrajNetPrior(_mean_model(tmp_path / "c3.onnx", shape=(1, 3, 64, 208), meta=_meta()))
    with pytest.raises(ModelError, match="input"):
        TrajNetPrior(_mean_model(tmp_path / "size.onnx", shape=(1, 2, 64, 208), meta=_meta(width=96, height=32)))
    with pytest.raises(ModelError, match="input"):
        TrajNetPrior(_mean_model(tmp_path / "batch.onnx", shape=(2, 2, 64, 208), meta=_meta()))
    # Not a ddso model, or missing / malformed canonical-camera metadata.
    with pytest.raises(ModelError, match="not a ddso TrajNet"):
        TrajNetPrior(_mean_model(tmp_path / "nometa.onnx", meta={}))
    bad = _meta()
    del bad["ddso.focal_fraction"]
    with pytest.raises(ModelError, match="metadata"):
        TrajNetPrior(_mean_model(tmp_path / "badmeta.onnx", meta=bad))
    with pytest.raises(ModelError, match="version"):
        TrajNetPrior(_mean_model(tmp_path / "v2.onnx", meta=_meta(**{"ddso.format_version": "2"})))
    # Loads, but fails on its first frame pair: refused at load, not on a frame.
    with pytest.raises(ModelError, match="fails on an input of shape"):
        TrajNetPrior(_failing_model(tmp_path / "failing.onnx"))


def test_bundled_model_loads_or_says_how_to_build_it():
    if BUNDLED_MODEL.exists():
        prior = TrajNetPrior(camera=KITTI)
        _assert_rigid(prior(*_frames(KITTI)))
    else:
        with pytest.raises(ModelError, match="train_shipped"):
            TrajNetPrior()


@pytest.mark.skipif(not BUNDLED_MODEL.exists(), reason="the bundled TrajNet is not built")
def test_trajnet_sees_dark_frames_brightened():
    """TrajNet was trained on well-exposed frames: a dark one (here 20 % of a rendered drive's
    brightness) reaches it lifted by the tracker's dark-frame rule, so its poses stay those of
    the bright frames; well-exposed frames are passed on untouched."""
    from tests.conftest import rendered

    seq = rendered("driving", 12, 259, width=480, height=160)
    bright = TrajNetPrior(camera=seq.camera)
    dark = TrajNetPrior(camera=seq.camera)
    canonical = bright.preprocess(seq[0].image)
    np.testing.assert_array_equal(canonical, bright._resampler(seq[0].image))
    for a, b in zip(seq, list(seq)[1:]):
        t_bright = bright(a.image, b.image)
        t_dark = dark(*(np.round(f.image.astype(np.float32) * 0.2).astype(np.uint8) for f in (a, b)))
        r = t_dark[:3, :3] @ t_bright[:3, :3].T
        angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
        rotation = np.degrees(np.arccos(np.clip((np.trace(t_bright[:3, :3]) - 1) / 2, -1, 1)))
        # Measured 0.006-0.02° against rotations of 0.1-0.46° (0.15-0.3° off unbrightened).
        assert angle < 0.2 * rotation + 0.02, (angle, rotation)


# ----------------------------------------------------------------------------------------------
# TrajNetPrior with a real (random-weight) TrajNet exported by training.export
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch = pytest.importorskip("torch")
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from training.export import export_trajnet
    from training.models import TrajNet

    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = TrajNet()
    with torch.no_grad():
        net.head.weight.mul_(20.0)  # visible poses from random weights
    path = tmp_path_factory.mktemp("trajnet") / "trajnet.onnx"
    export_trajnet(net, path, CanonicalCamera(), {"note": "random weights, for tests"})
    return path, net


def test_exported_trajnet_prior_matches_torch(exported):
    import torch

    from training.canonical import to_canonical_torch

    path, net = exported
    prior = TrajNetPrior(path, camera=KITTI, threads=1)
    prev, cur = _frames(KITTI, seed=4)
    T = prior(prev, cur)
    _assert_rigid(T)
    assert not np.allclose(T, np.eye(4), atol=1e-4)
    assert prior.training_info["note"].startswith("random")
    # The same numbers from torch, preprocessing with the torch twin of the canonical warp.
    warp = prior.warp
    x = torch.cat([to_canonical_torch(torch.from_numpy(f.astype(np.float32))[None, None], warp) for f in (prev, cur)], 1)
    with torch.no_grad():
        ref = net(x).double().numpy()[0]
    np.testing.assert_allclose(prior.predict(prev, cur), ref, atol=1e-4)


def test_exported_model_with_wrong_size_metadata_is_refused(exported, tmp_path):
    import onnx

    path, _ = exported
    model = onnx.load(str(path))
    for p in model.metadata_props:
        if p.key == "ddso.input_width":
            p.value = "416"
    onnx.save(model, str(tmp_path / "lying.onnx"))
    with pytest.raises(ModelError, match="input"):
        TrajNetPrior(tmp_path / "lying.onnx")
