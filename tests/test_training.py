"""Tests of the TrajNet training code (training/): geometry, losses, models, data, the training
loop (one process and two gloo processes), export to ONNX.

Everything runs on the CPU with one thread and tiny inputs. Skipped when torch is missing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `training` is a top-level folder of the checkout, not installed
    sys.path.insert(0, str(ROOT))

from ddso.datasets.synthetic import render_sequence  # noqa: E402
from ddso.priors import CanonicalCamera, CanonicalWarp, to_canonical  # noqa: E402
from training import losses  # noqa: E402
from training.canonical import canonical_intrinsics, flip_intrinsics, to_canonical_torch  # noqa: E402
from training.data import Augmentation, SnippetDataset, collate, discover_sequences, from_synthetic, load_sequence  # noqa: E402
from training.geometry import (  # noqa: E402
    axis_angle_to_matrix,
    invert_pose,
    inverse_warp,
    mat_to_pose_vec,
    matrix_to_axis_angle,
    pose_vec_to_mat,
)
from training.models import DepthNet, TrajNet, disp_to_depth  # noqa: E402
from training.objective import Objective, ObjectiveConfig  # noqa: E402
from training.ssim import ssim  # noqa: E402
from training.validation import evaluate_sequence, integrate  # noqa: E402

torch.set_num_threads(1)

#: Photometric effects off except a little noise: what remains between frames is geometry.
CLEAN = dict(noise_sigma=1.0, vignetting=0.0, exposure_drift=0.0)


@pytest.fixture(scope="module")
def driving():
    return render_sequence("driving", n_frames=3, width=320, height=96, seed=3, **CLEAN)


@pytest.fixture(scope="module")
def room():
    return render_sequence("room", n_frames=3, width=320, height=96, seed=4, **CLEAN)


def _t(a, dtype=torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)


def _image(seq, i) -> torch.Tensor:
    return _t(seq.images[i].astype(np.float32))[None, None]


def _depth(seq, i, sky: float = 1e4) -> torch.Tensor:
    d = seq.depths[i].copy()
    d[~np.isfinite(d)] = sky  # the sky: far enough that only rotation moves it
    return _t(d)[None, None]


def _relative(seq, target: int, source: int) -> torch.Tensor:
    """T_{source,target} = T_{source,w} · T_{w,target} (maps target-camera points into source)."""
    return _t(np.linalg.inv(seq.poses[source]) @ seq.poses[target])[None]


def _K(camera) -> torch.Tensor:
    return _t(camera.K)[None]


# ----------------------------------------------------------------------------------------------
# Geometry
# ----------------------------------------------------------------------------------------------


def test_axis_angle_round_trip_and_small_angles():
    g = torch.Generator().manual_seed(0)
    r = torch.randn(64, 3, generator=g, dtype=torch.float64)
    r = r * (torch.rand(64, 1, generator=g, dtype=torch.float64) * 3.0 / r.norm(dim=1, keepdim=True))  # |r| < 3 < π
    R = axis_angle_to_matrix(r)
    eye = torch.eye(3, dtype=torch.float64).expand_as(R)
    torch.testing.assert_close(R @ R.transpose(1, 2), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(64, dtype=torch.float64))
    torch.testing.assert_close(matrix_to_axis_angle(R), r, atol=1e-9, rtol=0)
    # Zero and tiny angles: exact values and finite gradients (TrajNet starts at ~0).
    z = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    Rz = axis_angle_to_matrix(z)
    Rz.sum().backward()
    assert torch.isfinite(z.grad).all()
    torch.testing.assert_close(Rz.detach(), torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    tiny = torch.tensor([[1e-6, -2e-6, 3e-6]], dtype=torch.float64)
    torch.testing.assert_close(matrix_to_axis_angle(axis_angle_to_matrix(tiny)), tiny, atol=1e-15, rtol=1e-6)
    # Pose vectors: the matrix round trip and the inverse.
    vec = torch.cat([r[:4], torch.randn(4, 3, generator=g, dtype=torch.float64)], dim=1)
    T = pose_vec_to_mat(vec)
    torch.testing.assert_close(mat_to_pose_vec(T), vec, atol=1e-9, rtol=0)
    torch.testing.assert_close(invert_pose(T) @ T, torch.eye(4, dtype=torch.float64).expand(4, 4, 4), atol=1e-12, rtol=0)


@pytest.mark.parametrize("kind", ["driving", "room"])
def test_warp_with_true_pose_and_depth_reconstructs_neighbour(kind, driving, room):
    seq = driving if kind == "driving" else room
    target = _image(seq, 1)
    for source in (0, 2):
        warp = inverse_warp(_image(seq, source), _depth(seq, 1), _relative(seq, 1, source), _K(seq.camera))
        # Outside occlusions: the point must be the surface the source camera sees there.
        seen = warp.sample(_depth(seq, source), mode="nearest")
        visible = ((warp.projected_depth - seen).abs() / warp.projected_depth) < 0.02
        mask = (warp.valid > 0) & visible & torch.isfinite(_t(seq.depths[1]))[None, None]
        assert mask.float().mean() > 0.5
        err = (warp.image - target).abs()[mask]
        # Noise σ = 1 in both frames: |difference| ~ 1.1 on average; resampling adds a little.
        assert err.median() < 2.5, f"median |ΔI| {err.median():.2f}"
        assert err.mean() < 4.0
        # Control: a wrong motion (translation reversed and doubled) must be clearly worse.
        wrong = _relative(seq, 1, source).clone()
        wrong[:, :3, 3] *= -2.0
        bad = inverse_warp(_image(seq, source), _depth(seq, 1), wrong, _K(seq.camera))
        bad_err = (bad.image - target).abs()[(bad.valid > 0) & mask]
        assert bad_err.median() > 2 * err.median() + 1.0


def test_flip_intrinsics_keeps_warping_exact(driving):
    """A flipped snippet with flipped intrinsics (cx ↦ W − 1 − cx) and the mirrored motion
    reconstructs as well as the original: the rule the augmentation applies is right."""
    seq = driving
    K = _t(flip_intrinsics(seq.camera.K, seq.camera.width))[None]
    mirror = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))
    T = mirror @ _relative(seq, 1, 2) @ mirror
    flip = lambda x: torch.flip(x, dims=[-1])  # noqa: E731
    warp = inverse_warp(flip(_image(seq, 2)), flip(_depth(seq, 1)), T, K)
    target = flip(_image(seq, 1))
    mask = (warp.valid > 0) & torch.isfinite(flip(_t(seq.depths[1])[None, None]))
    assert (warp.image - target).abs()[mask].median() < 2.5


# ----------------------------------------------------------------------------------------------
# Losses
# ----------------------------------------------------------------------------------------------


def test_ssim_of_identical_images_is_one_and_lower_otherwise():
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 1, 24, 40, generator=g)
    torch.testing.assert_close(ssim(x, x), torch.ones_like(x))
    y = 0.5 * x + 0.5 * torch.rand(x.shape, generator=g)  # half the structure replaced by noise
    assert ssim(x, y).mean() < 0.8
    assert ssim(x, 0.9 * x + 0.05).mean() > ssim(x, y).mean()  # a brightness change is mild
    # The photometric error (eq. 3) of identical images is 0.
    assert losses.photometric_error(x, x).abs().max() < 1e-6


def test_smoothness_of_constant_depth_is_zero_and_scale_free():
    g = torch.Generator().manual_seed(2)
    image = torch.rand(2, 1, 16, 32, generator=g)
    assert losses.smoothness_loss(torch.full((2, 1, 16, 32), 0.3), image) == 0
    ramp = torch.linspace(0.1, 1.0, 32).expand(2, 1, 16, 32)
    a = losses.smoothness_loss(ramp, image)
    assert a > 0
    # Mean-normalized: scaling the inverse depth does not change the loss.
    torch.testing.assert_close(losses.smoothness_loss(5.0 * ramp, image), a)
    # Edge-aware: the same depth edge costs less where the image has an edge.
    step = torch.zeros(1, 1, 16, 32)
    step[..., 16:] = 1.0
    disp = 0.5 + 0.5 * step
    assert losses.smoothness_loss(disp, step) < losses.smoothness_loss(disp, torch.zeros_like(step))


def test_view_reconstruction_is_lowest_for_the_true_motion(driving):
    seq = driving
    t = lambda i: _image(seq, i) / 255.0  # noqa: E731
    K, depth = _K(seq.camera), _depth(seq, 1)
    true = [_relative(seq, 1, 0), _relative(seq, 1, 2)]
    l_true = losses.view_reconstruction_loss(t(1), [t(0), t(2)], depth, true, K)
    # The sum of the two directions (eq. 5) equals the two one-direction losses added.
    one = [losses.view_reconstruction_loss(t(1), [t(s)], depth, [p], K) for s, p in zip((0, 2), true)]
    torch.testing.assert_close(l_true, one[0] + one[1])
    for factor in (0.5, 1.5):
        off = [p.clone() for p in true]
        for p in off:
            p[:, :3, 3] *= factor
        assert losses.view_reconstruction_loss(t(1), [t(0), t(2)], depth, off, K) > l_true + 0.01
    # The per-pixel minimum variant is never above the mean of the two directions.
    l_min = losses.view_reconstruction_loss(t(1), [t(0), t(2)], depth, true, K, combine="min")
    assert l_min <= l_true / 2 + 1e-6


def test_depth_alignment_is_small_for_consistent_depths_and_grows_with_scale(driving):
    seq = driving
    K = _K(seq.camera)
    # Inverse depth 0 for the sky is not a depth: use a finite far plane consistently.
    d1, d2 = _depth(seq, 1, sky=300.0), _depth(seq, 2, sky=300.0)
    T = _relative(seq, 1, 2)
    good = losses.depth_alignment_loss(d1, d2, T, K)
    assert good < 0.02
    for scale in (1.3, 2.0):
        assert losses.depth_alignment_loss(d1, scale * d2, T, K) > good + 0.05


def _random_motion(g, rot=0.03, trans=0.5) -> torch.Tensor:
    return pose_vec_to_mat(torch.cat([rot * torch.randn(1, 3, generator=g), trans * torch.randn(1, 3, generator=g)], 1))


def test_pose_to_trajectory_is_zero_for_consistent_poses_and_grows_with_scale_mismatch(driving):
    seq = driving
    g = torch.Generator().manual_seed(3)
    image_3 = _image(seq, 2) / 255.0
    depth_1 = _depth(seq, 0)
    K = _K(seq.camera)
    T21, T32 = _random_motion(g), _random_motion(g)
    T31 = losses.compose(T32, T21)
    assert losses.pose_to_trajectory_loss(image_3, depth_1, T31, T31, K) < 1e-7
    # The direct T_31 has another scale than the chained poses: the loss grows with the mismatch.
    previous = 0.0
    for scale in (1.1, 1.3, 1.6, 2.0):
        direct = T31.clone()
        direct[:, :3, 3] *= scale
        value = float(losses.pose_to_trajectory_loss(image_3, depth_1, direct, T31, K))
        assert value > previous
        previous = value
    assert previous > 0.02
    # A rotation inconsistency is caught too.
    rotated = losses.compose(pose_vec_to_mat(torch.tensor([[0.0, 0.02, 0.0, 0.0, 0.0, 0.0]])), T31)
    assert losses.pose_to_trajectory_loss(image_3, depth_1, rotated, T31, K) > 0.02


def test_total_loss_weights():
    terms = {k: torch.tensor(v) for k, v in
             dict(photometric=1.0, smooth=2.0, depth_alignment=3.0, pose_to_trajectory=4.0).items()}
    assert float(losses.total_loss(terms, losses.LossWeights())) == pytest.approx(1 + 0.5 * (2 + 3 + 4))
    w = losses.LossWeights(smooth=0.1, depth_alignment=0.0, pose_to_trajectory=1.0)
    assert float(losses.total_loss(terms, w)) == pytest.approx(1 + 0.2 + 4)


# ----------------------------------------------------------------------------------------------
# Models and the objective
# ----------------------------------------------------------------------------------------------


def _tiny_objective(**weights) -> Objective:
    torch.manual_seed(0)
    cfg = ObjectiveConfig(weights=losses.LossWeights(**weights), num_scales=2)
    return Objective(TrajNet(), DepthNet(width=0.25, num_scales=2), cfg)


@pytest.fixture(scope="module")
def tiny_batch():
    """Two snippets (one driving, one room) on a 96×32 canonical camera."""
    canonical = CanonicalCamera(96, 32)
    seqs = [from_synthetic(render_sequence(kind, n_frames=3, width=192, height=64, seed=7 + k, noise_sigma=0.5), canonical)
            for k, kind in enumerate(("driving", "room"))]
    ds = SnippetDataset(seqs, augment=None)
    return collate([ds[0], ds[1]])


def test_models_shapes_and_output_convention():
    net = TrajNet()
    x = torch.rand(3, 2, 64, 208) * 255
    out = net(x)
    assert out.shape == (3, 6)
    assert out.abs().max() < 0.5  # scaled by 0.01: training starts near the identity
    T = net.pair(x[:, :1], x[:, 1:])
    torch.testing.assert_close(T, pose_vec_to_mat(out))
    depth = DepthNet(width=0.25)
    with torch.no_grad():
        disps = depth(torch.rand(2, 1, 64, 208) * 255)
    assert [tuple(d.shape) for d in disps] == [(2, 1, 64, 208), (2, 1, 32, 104), (2, 1, 16, 52), (2, 1, 8, 26)]
    inv, d = disp_to_depth(disps[0])
    assert float(d.min()) >= 0.1 - 1e-6 and float(d.max()) <= 100.0 + 1e-3
    torch.testing.assert_close(inv * d, torch.ones_like(d))


class _FixedPoses(torch.nn.Module):
    """Stands in for TrajNet: returns given pose vectors for the pairs the objective asks for."""

    def __init__(self, vecs: torch.Tensor):
        super().__init__()
        self.vecs = vecs
        self.dummy = torch.nn.Parameter(torch.zeros(()))

    def forward(self, pairs: torch.Tensor) -> torch.Tensor:
        assert pairs.shape[0] == self.vecs.shape[0]
        return self.vecs + 0 * self.dummy


class _FixedDepth(torch.nn.Module):
    """Stands in for DepthNet: the sigmoid output that gives the given depth maps."""

    num_scales = 1

    def __init__(self, depths: torch.Tensor, lo=0.01, hi=10.0):
        super().__init__()
        self.sig = ((1.0 / depths) - lo) / (hi - lo)
        self.dummy = torch.nn.Parameter(torch.zeros(()))

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        return [self.sig.clamp(0, 1) + 0 * self.dummy]


def test_objective_wiring_true_motion_beats_inverted_motion(driving):
    """The objective with TrajNet replaced by the true T_{t,t−1} of each pair (the documented
    output convention) and DepthNet by the true depth has small losses and a zero L_p2t; the
    inverted convention (the paper's T_{t→t−1}) is clearly worse."""
    seq = driving
    frames = _t(seq.images.astype(np.float32))[None]
    depths = torch.cat([_depth(seq, i, sky=100.0) for i in range(3)], 0)
    K = _K(seq.camera)
    gt = lambda a, b: _relative(seq, a, b)  # T_{b,a}: maps camera a into camera b  # noqa: E731
    true = mat_to_pose_vec(torch.cat([gt(0, 1), gt(1, 2), gt(0, 2)], 0))  # T21, T32, T31
    inverted = mat_to_pose_vec(torch.cat([gt(1, 0), gt(2, 1), gt(2, 0)], 0))
    results = {}
    for name, vecs in (("true", true), ("inverted", inverted)):
        obj = Objective(_FixedPoses(vecs), _FixedDepth(depths), ObjectiveConfig(num_scales=1))  # type: ignore[arg-type]
        with torch.no_grad():
            results[name] = {k: float(v) for k, v in obj(frames, K).items()}
    assert results["true"]["pose_to_trajectory"] < 1e-3
    assert results["true"]["depth_alignment"] < 0.05
    assert results["true"]["photometric"] < 0.5 * results["inverted"]["photometric"]


@pytest.mark.parametrize("term", ["photometric", "depth_alignment", "pose_to_trajectory", "smooth"])
def test_every_loss_has_a_gradient_into_the_networks(term, tiny_batch):
    """L_c, L_da and L_p2t reach both networks; L_smooth depends on depth only, so it reaches
    DepthNet (and, by definition, not TrajNet)."""
    obj = _tiny_objective()
    terms = obj(tiny_batch["frames"], tiny_batch["K"], tiny_batch["valid"])
    obj.zero_grad()
    terms[term].backward()

    def grad_norm(module):
        return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)

    assert grad_norm(obj.depthnet) > 0
    if term == "smooth":
        assert grad_norm(obj.trajnet) == 0
    else:
        assert grad_norm(obj.trajnet) > 0


def test_a_few_training_steps_reduce_the_loss(tiny_batch):
    obj = _tiny_objective()
    opt = torch.optim.Adam(obj.parameters(), lr=1e-3)
    history = []
    for _ in range(25):
        terms = obj(tiny_batch["frames"], tiny_batch["K"], tiny_batch["valid"])
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
        history.append(float(terms["loss"].detach()))
    assert np.mean(history[-5:]) < 0.9 * history[0], history


# ----------------------------------------------------------------------------------------------
# Canonical camera and data
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("padding", ["edge", "zero"])
@pytest.mark.parametrize(
    "camera",
    [
        (718.856, 718.856, 607.1928, 185.2157, 1241, 376),  # KITTI: 5×5 pooling, ~full coverage
        (525.0, 525.0, 320.0, 240.0, 640, 480),  # Kinect-like: padding left and right
        (100.0, 110.0, 50.3, 30.1, 120, 64),  # a small camera: upsampling, fx ≠ fy
    ],
)
def test_canonical_warp_numpy_and_torch_agree(camera, padding):
    class Cam:
        fx, fy, cx, cy, width, height = camera

    warp = CanonicalWarp.plan(Cam, CanonicalCamera(padding=padding))
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, size=(camera[5], camera[4])).astype(np.uint8)
    ref = to_canonical(image, warp)
    got = to_canonical_torch(torch.from_numpy(image.astype(np.float32))[None, None], warp)[0, 0].numpy()
    assert ref.shape == got.shape == (64, 208)
    np.testing.assert_allclose(got, ref, atol=2e-3, rtol=0)


def test_canonical_intrinsics():
    c = CanonicalCamera()
    K = canonical_intrinsics(c)
    assert K[0, 0] == pytest.approx(124.8) and K[1, 1] == pytest.approx(124.8)
    assert (K[0, 2], K[1, 2]) == (103.5, 31.5)
    np.testing.assert_array_equal(canonical_intrinsics(c, flipped=True), K)  # centred: a flip keeps it
    Kf = flip_intrinsics(np.array([[100.0, 0, 10.0], [0, 100.0, 20.0], [0, 0, 1]]), 64)
    assert Kf[0, 2] == 53.0 and Kf[1, 2] == 20.0


def test_augmentation_is_consistent_within_a_snippet():
    rng = np.random.default_rng(0)
    frames = rng.uniform(20, 230, size=(3, 16, 24)).astype(np.float32)
    valid = np.ones_like(frames, dtype=bool)
    aug = Augmentation(brightness=0.3, contrast=0.3, flip_prob=1.0, frame_gain=0.1)
    out, net, v, flipped = aug(frames, valid, False, np.random.default_rng(5))
    assert flipped
    # One affine map (the same brightness and contrast) for all three frames, after the flip.
    src = frames[:, :, ::-1].reshape(3, -1)
    coeffs = [np.polyfit(src[k], out[k].reshape(-1), 1) for k in range(3)]
    np.testing.assert_allclose(coeffs[0], coeffs[1], atol=1e-4)
    np.testing.assert_allclose(coeffs[0], coeffs[2], atol=1e-4)
    # The networks' inputs get a gain per frame on top.
    gains = (net.reshape(3, -1) / np.maximum(out.reshape(3, -1), 1e-3)).mean(1)
    assert np.ptp(gains) > 1e-3 and np.all(np.abs(gains - 1) <= 0.1 + 1e-4)


def test_sequences_on_disk_snippets_and_validation(tmp_path):
    seq = render_sequence("driving", n_frames=6, width=192, height=64, seed=2)
    seq.write_kitti(tmp_path / "nested" / "a")
    render_sequence("room", n_frames=4, width=96, height=48, seed=2).write_kitti(tmp_path / "b")
    found = discover_sequences([tmp_path])
    assert sorted(p.name for p in found) == ["a", "b"]
    assert [p.name for p in discover_sequences([tmp_path], exclude=["b"])] == ["a"]
    found = [tmp_path / "nested" / "a"]
    canonical = CanonicalCamera(96, 32)
    data = load_sequence(found[0], canonical)
    assert data.images.shape == (6, 32, 96) and data.poses.shape == (6, 4, 4)
    ds = SnippetDataset([data], Augmentation(), seed=1)
    assert len(ds) == 4
    item = ds[0]
    assert item["frames"].shape == item["inputs"].shape == item["valid"].shape == (3, 32, 96)
    assert item["K"].shape == (3, 3)
    torch.testing.assert_close(ds[0]["frames"], item["frames"])  # seeded: reproducible
    ds.set_epoch(1)
    assert not torch.equal(ds[0]["inputs"], item["inputs"])

    # Validation: the true motions integrate back to the true trajectory, with zero error.
    motions = np.linalg.inv(data.poses[1:]) @ data.poses[:-1]
    np.testing.assert_allclose(integrate(motions), data.poses, atol=1e-9)

    class Oracle(torch.nn.Module):
        def forward(self, pairs):
            idx = [int(np.argmin([np.abs(data.images[i].astype(np.float32) - p[1].numpy()).sum() for i in range(len(data))]))
                   for p in pairs]
            return mat_to_pose_vec(torch.as_tensor(motions[np.array(idx) - 1])).float()

    result = evaluate_sequence(Oracle(), data)  # type: ignore[arg-type]
    assert result["rot_err_deg"] < 1e-3 and result["t_err"] < 0.1 and result["scale_cv"] < 1e-4


# ----------------------------------------------------------------------------------------------
# The training script
# ----------------------------------------------------------------------------------------------

TINY = ["--height", "32", "--width", "96", "--depth-width", "0.25", "--num-scales", "2", "--batch-size", "2",
        "--threads", "1", "--no-progress", "--log-every", "1"]


def _render_data(root: Path) -> Path:
    for k, kind in enumerate(("driving", "room")):
        render_sequence(kind, n_frames=8, width=192, height=64, seed=20 + k).write_kitti(root / "data" / f"s{k}")
    render_sequence("driving", n_frames=8, width=192, height=64, seed=30).write_kitti(root / "val" / "v0")
    return root


def test_train_checkpoints_resumes_and_exports(tmp_path):
    from training import train
    from training.export import export_checkpoint

    _render_data(tmp_path)
    out = tmp_path / "run"
    base = ["--data", str(tmp_path / "data"), "--val", str(tmp_path / "val"), "--out", str(out), *TINY]
    s1 = train.main(base + ["--iterations", "2"])
    assert s1["iteration"] == 2 and s1["finished"]
    assert (out / "checkpoints" / "last.pt").exists()
    # A time limit of 0 minutes stops (and checkpoints) after one more iteration: a "chunk".
    s2 = train.main(base + ["--iterations", "10", "--resume", "--max-minutes", "0"])
    assert s2["iteration"] == 3 and not s2["finished"] and s2["stopped_by"] == "time limit"
    s3 = train.main(base + ["--iterations", "4", "--resume"])
    assert s3["iteration"] == 4 and s3["finished"]
    rows = (out / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("iteration,") and [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3", "4"]
    val = (out / "validation.csv").read_text().splitlines()
    assert "t_err" in val[0] and "rot_err_deg" in val[0] and len(val) == 3  # after runs 1 and 3
    assert json.loads((out / "summary.json").read_text())["iteration"] == 4
    # The validation sequence is never trained on, even when it is under --data too.
    state = train.load_checkpoint(out / "checkpoints" / "last.pt")
    assert sorted(state["training_sequences"]) == ["s0", "s1"]
    # Structural arguments cannot change on resume.
    with pytest.raises(SystemExit):
        train.main(base + ["--iterations", "5", "--resume", "--depth-width", "0.5"])
    result = export_checkpoint(out / "checkpoints" / "last.pt", tmp_path / "m.onnx")
    assert result["max_abs_diff"] < 1e-4
    # Resuming loses nothing: the same 4 iterations without interruption give the same weights
    # (data order and augmentation are functions of (seed, epoch, index); Adam's state is saved).
    straight = tmp_path / "straight"
    train.main([a if a != str(out) else str(straight) for a in base] + ["--iterations", "4"])
    other = train.load_checkpoint(straight / "checkpoints" / "last.pt")
    for key, value in state["trajnet"].items():
        torch.testing.assert_close(other["trajnet"][key], value, atol=1e-6, rtol=1e-5)


def test_two_process_gloo_training(tmp_path):
    """The torchrun path: DistributedDataParallel with gloo, 2 processes, 3 steps."""
    _render_data(tmp_path)
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "training.train", "--data", str(tmp_path / "data"), "--out", str(out), "--iterations", "3",
           "--device", "cpu", *TINY]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    state = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert state["iteration"] == 3 and state["world_size"] == 2
    assert len((out / "metrics.csv").read_text().splitlines()) == 4


# ----------------------------------------------------------------------------------------------
# Export
# ----------------------------------------------------------------------------------------------


def test_export_torch_and_onnxruntime_agree(tmp_path):
    import onnx
    import onnxruntime as ort

    from training.export import check_onnx, export_trajnet

    torch.manual_seed(0)
    net = TrajNet()
    # Larger weights than at initialization, so that the check sees non-trivial poses.
    with torch.no_grad():
        net.head.weight.mul_(50.0)
    canonical = CanonicalCamera(96, 32)
    result = export_trajnet(net, tmp_path / "t.onnx", canonical, {"note": "test"})
    assert result["exporter"] == "dynamo"
    assert result["max_abs_diff"] < 1e-4
    assert check_onnx(net, tmp_path / "t.onnx", canonical, trials=5, seed=3) < 1e-4
    model = onnx.load(str(tmp_path / "t.onnx"))
    assert any(o.domain in ("", "ai.onnx") and o.version == 18 for o in model.opset_import)
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["ddso.model"] == "trajnet" and meta["ddso.input_width"] == "96" and meta["ddso.input_height"] == "32"
    assert float(meta["ddso.focal"]) == pytest.approx(57.6)
    assert not list(tmp_path.glob("*.data"))  # one self-contained file
    session = ort.InferenceSession(str(tmp_path / "t.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["frames"] and session.get_inputs()[0].shape == [1, 2, 32, 96]
    x = (np.random.default_rng(0).random((1, 2, 32, 96)) * 255).astype(np.float32)
    pose, T = session.run(["pose", "T_cur_prev"], {"frames": x})
    torch.testing.assert_close(torch.from_numpy(T), pose_vec_to_mat(torch.from_numpy(pose)), atol=1e-6, rtol=0)
