"""Tests of the synthetic sequence renderer (ddso.datasets.synthetic).

The crucial one is the photometric consistency test: images, depth maps and poses must agree, so
that a pixel of frame i, back-projected with its depth and the ground-truth poses into frame j,
lands on the same surface point and the same intensity.
"""

from __future__ import annotations

import numpy as np
import pytest

from ddso.datasets.base import Frame
from ddso.datasets.synthetic import SyntheticSequence, load_synthetic, render_sequence
from ddso.errors import InvalidInput
from ddso.trajectory import Trajectory

#: Photometric effects off: what is left between frames is geometry (and 8-bit rounding).
CLEAN = dict(noise_sigma=0.0, vignetting=0.0, exposure_drift=0.0)


@pytest.fixture(scope="module")
def driving() -> SyntheticSequence:
    return render_sequence("driving", n_frames=4, width=320, height=96, seed=5, winding=True, **CLEAN)


@pytest.fixture(scope="module")
def room() -> SyntheticSequence:
    return render_sequence("room", n_frames=4, width=320, height=96, seed=5, **CLEAN)


def _bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    u0 = np.floor(u).astype(np.int64)
    v0 = np.floor(v).astype(np.int64)
    fu, fv = u - u0, v - v0
    a = image[v0, u0] * (1 - fu) + image[v0, u0 + 1] * fu
    b = image[v0 + 1, u0] * (1 - fu) + image[v0 + 1, u0 + 1] * fu
    return a * (1 - fv) + b * fv


def _warp_difference(seq: SyntheticSequence, i: int, j: int, relative: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Absolute intensity differences between the pixels of frame i (with finite depth) and
    their projections into frame j, on pixels not occluded in j; and the visible fraction."""
    cam = seq.camera
    depth = seq.depths[i].astype(np.float64)
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    ok = np.isfinite(depth)
    u, v, d = u[ok].astype(np.float64), v[ok].astype(np.float64), depth[ok]
    points = np.stack([(u - cam.cx) / cam.fx * d, (v - cam.cy) / cam.fy * d, d], axis=1)
    if relative is None:
        relative = np.linalg.inv(seq.poses[j]) @ seq.poses[i]  # T_{j,i} = T_jw · T_wi
    q = points @ relative[:3, :3].T + relative[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uj = cam.fx * q[:, 0] / q[:, 2] + cam.cx
        vj = cam.fy * q[:, 1] / q[:, 2] + cam.cy
    inside = (q[:, 2] > 0.1) & (uj >= 0) & (uj < w - 1) & (vj >= 0) & (vj < h - 1)
    uj, vj, zj = uj[inside], vj[inside], q[inside, 2]
    # Occlusion test: the point must be the surface frame j sees there. Inverse depth is affine
    # in pixel coordinates on a plane, so its bilinear interpolation is exact away from edges.
    with np.errstate(divide="ignore"):
        inverse_j = 1.0 / seq.depths[j].astype(np.float64)
    visible = np.abs(_bilinear(inverse_j, uj, vj) * zj - 1.0) < 0.02
    image_i = seq.images[i].astype(np.float64)
    image_j = seq.images[j].astype(np.float64)
    diff = np.abs(_bilinear(image_j, uj[visible], vj[visible]) - image_i[v[inside][visible].astype(int), u[inside][visible].astype(int)])
    return diff, float(visible.mean()) if len(visible) else 0.0


@pytest.mark.parametrize("kind", ["driving", "room"])
@pytest.mark.parametrize("step", [1, 2])
def test_depth_and_poses_are_photometrically_consistent(kind, step, driving, room):
    seq = driving if kind == "driving" else room
    for i in range(len(seq) - step):
        diff, visible = _warp_difference(seq, i, i + step)
        assert len(diff) > 0.3 * seq.images[i].size, "too few pixels project into the next frame"
        assert visible > 0.8
        assert np.median(diff) < 2.5, f"frames {i}->{i + step}: median |ΔI| {np.median(diff):.2f}"
        assert np.mean(diff) < 5.0
        # Control: a wrong pose (the motion over twice the baseline, mirrored) must be much worse,
        # so the check above does measure the geometry.
        wrong = np.linalg.inv(seq.poses[i + step]) @ seq.poses[i]
        wrong[:3, 3] *= -2.0
        bad, _ = _warp_difference(seq, i, i + step, relative=wrong)
        assert np.median(bad) > 2 * np.median(diff) + 1.0


def test_same_seed_same_sequence_other_seed_other_sequence():
    for kind in ("driving", "room"):
        a = render_sequence(kind, n_frames=3, width=96, height=48, seed=11)
        b = render_sequence(kind, n_frames=3, width=96, height=48, seed=11)
        c = render_sequence(kind, n_frames=3, width=96, height=48, seed=12)
        np.testing.assert_array_equal(a.images, b.images)
        np.testing.assert_array_equal(a.poses, b.poses)
        np.testing.assert_array_equal(a.depths, b.depths)
        np.testing.assert_array_equal(a.exposures, b.exposures)
        assert not np.array_equal(a.images, c.images)
        assert not np.allclose(a.poses, c.poses)


def test_shapes_types_and_dataset_protocol(driving):
    n, h, w = 4, 96, 320
    seq = driving
    assert len(seq) == n
    assert seq.images.shape == (n, h, w) and seq.images.dtype == np.uint8
    assert seq.depths.shape == (n, h, w) and seq.depths.dtype == np.float32
    assert seq.irradiance.shape == (n, h, w) and seq.irradiance.dtype == np.float32
    assert seq.poses.shape == (n, 4, 4) and seq.poses.dtype == np.float64
    np.testing.assert_array_equal(seq.poses[0], np.eye(4))
    for pose in seq.poses:
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_array_equal(pose[3], [0, 0, 0, 1])
    assert (seq.camera.width, seq.camera.height) == (w, h)
    assert isinstance(seq.groundtruth, Trajectory)
    np.testing.assert_array_equal(seq.groundtruth.poses, seq.poses)
    np.testing.assert_allclose(seq.timestamps, np.arange(n) / 10.0)
    frames = list(seq)
    assert all(isinstance(f, Frame) for f in frames)
    assert [f.index for f in frames] == list(range(n))
    assert frames[2].image.dtype == np.uint8 and frames[2].image.shape == (h, w)
    np.testing.assert_array_equal(seq[-1].image, seq.images[-1])
    assert seq.exposures.shape == (n,) and np.all(seq.exposures > 0)
    # Depth is positive where finite; inf marks the sky (and only the sky: upper image part).
    d = seq.depths
    assert np.all(d[np.isfinite(d)] > 0)
    assert np.isinf(d).any()
    assert not np.isinf(d[:, -h // 4:]).any()
    floaty = render_sequence("room", n_frames=1, width=64, height=32, quantize=False)
    assert floaty.images.dtype == np.float32


def test_room_is_closed_and_camera_keeps_away_from_surfaces(room):
    assert np.all(np.isfinite(room.depths))
    assert room.depths.min() > 0.3


def test_kitti_layout_round_trip(tmp_path, driving):
    root = driving.write_kitti(tmp_path / "seq")
    n = len(driving)
    assert sorted(p.name for p in (root / "image_0").iterdir()) == [f"{i:06d}.png" for i in range(n)]
    assert (root / "depth" / "000000.npy").exists()
    calib = (root / "calib.txt").read_text().splitlines()
    p0 = [line for line in calib if line.startswith("P0:")][0].split()[1:]
    assert len(p0) == 12
    assert [float(x) for x in p0] == [driving.camera.fx, 0, driving.camera.cx, 0, 0, driving.camera.fy,
                                      driving.camera.cy, 0, 0, 0, 1, 0]
    assert len((root / "times.txt").read_text().split()) == n
    rows = np.loadtxt(root / "poses.txt")
    assert rows.shape == (n, 12)

    back = load_synthetic(root)
    np.testing.assert_array_equal(back.poses, driving.poses)
    np.testing.assert_array_equal(back.timestamps, driving.timestamps)
    np.testing.assert_array_equal(back.images, driving.images)
    np.testing.assert_array_equal(back.depths, driving.depths)
    np.testing.assert_array_equal(back.exposures, driving.exposures)
    assert back.camera == driving.camera
    again = SyntheticSequence.read(root)
    np.testing.assert_array_equal(again.groundtruth.poses, driving.groundtruth.poses)


def test_timestamps_round_trip_at_awkward_rates(tmp_path):
    seq = render_sequence("room", n_frames=5, width=32, height=16, fps=29.97)
    back = load_synthetic(seq.write_kitti(tmp_path / "r"))
    np.testing.assert_array_equal(back.timestamps, seq.timestamps)
    np.testing.assert_allclose(seq.timestamps, np.arange(5) / 29.97, rtol=1e-6)


def test_exposure_jump_scales_intensity():
    common = dict(n_frames=4, width=160, height=64, seed=3, noise_sigma=0.0, vignetting=0.0)
    ref = render_sequence("room", **common)
    jump = render_sequence("room", exposure_jumps=[(2, 1.6)], **common)
    np.testing.assert_array_equal(jump.images[:2], ref.images[:2])
    np.testing.assert_allclose(jump.exposures / ref.exposures, [1, 1, 1.6, 1.6])
    for k in (2, 3):
        a, b = jump.images[k].astype(float), ref.images[k].astype(float)
        unsaturated = (a < 250) & (b > 5)
        assert unsaturated.mean() > 0.7
        assert abs(a[unsaturated].sum() / b[unsaturated].sum() - 1.6) < 0.03
    # Within the sequence: the mean over unsaturated pixels jumps by about the factor.
    before, after = jump.images[1].astype(float), jump.images[2].astype(float)
    keep = (after < 250) & (before > 5)
    assert abs(after[keep].mean() / before[keep].mean() - 1.6) < 0.15


def test_photometric_model_matches_recorded_irradiance_and_exposure():
    seq = render_sequence("driving", n_frames=3, width=96, height=48, seed=1, noise_sigma=0.0, vignetting=0.3,
                          gamma=2.2, exposure_drift=0.2)
    assert np.ptp(seq.exposures) > 0
    v = seq.vignette
    assert v.max() <= 1.0 and abs(v.min() - 0.7) < 0.02
    for k in range(3):
        x = np.clip(seq.irradiance[k] * v * seq.exposures[k], 0, 1)
        expected = 255.0 * x ** (1 / 2.2)
        assert np.abs(seq.images[k] - expected).max() <= 0.51
    noisy = render_sequence("driving", n_frames=1, width=96, height=48, seed=1, noise_sigma=2.0, vignetting=0.3,
                            gamma=2.2, exposure_drift=0.2, quantize=False)
    residual = noisy.images[0] - 255.0 * np.clip(noisy.irradiance[0] * v * noisy.exposures[0], 0, 1) ** (1 / 2.2)
    inside = (noisy.images[0] > 10) & (noisy.images[0] < 245)
    assert 1.7 < residual[inside].std() < 2.3


@pytest.mark.parametrize("kind", ["driving", "room"])
def test_images_are_textured(kind, driving, room):
    from scipy.ndimage import binary_erosion

    seq = driving if kind == "driving" else room
    sky_pixels = 0
    for image, depth in zip(seq.images, seq.depths):
        gy, gx = np.gradient(image.astype(np.float64))
        grad = np.hypot(gx, gy)
        surface = np.isfinite(depth)
        assert np.median(grad[surface]) > 3.0
        # No large flat areas on surfaces: 16×16 blocks fully on surfaces have contrast.
        h, w = image.shape
        blocks = image[: h // 16 * 16, : w // 16 * 16].reshape(h // 16, 16, w // 16, 16).astype(float)
        on_surface = surface[: h // 16 * 16, : w // 16 * 16].reshape(h // 16, 16, w // 16, 16).all(axis=(1, 3))
        std = blocks.std(axis=(1, 3))[on_surface]
        assert (std < 2.0).mean() < 0.02
        # The sky (away from its edges) is a smooth gradient, brighter than the surfaces.
        sky = binary_erosion(~surface, iterations=2)
        sky_pixels += sky.sum()
        if sky.sum() > 100:
            assert np.median(grad[sky]) < min(1.5, np.median(grad[surface]) / 3)
            assert np.median(image[sky]) > np.median(image[surface])
    if kind == "driving":
        assert sky_pixels > 0.02 * seq.images.size
    else:
        assert sky_pixels == 0


def test_driving_speed_and_turns():
    for speed, fps in ((10.0, 10.0), (15.0, 10.0), (8.0, 20.0)):
        seq = render_sequence("driving", n_frames=6, width=48, height=24, speed=speed, fps=fps, samples=1)
        steps = np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1)
        np.testing.assert_allclose(steps, speed / fps, rtol=0.01)
        np.testing.assert_allclose(np.diff(seq.timestamps), 1 / fps, rtol=1e-5)

    def heading_change(seq: SyntheticSequence) -> float:
        forward = seq.poses[-1][:3, 2]
        return float(np.degrees(np.arccos(np.clip(forward[2], -1, 1))))

    straight = render_sequence("driving", n_frames=60, width=48, height=24, seed=4, samples=1)
    winding = render_sequence("driving", n_frames=60, width=48, height=24, seed=4, winding=True,
                              turn_angle_deg=70.0, samples=1)
    assert heading_change(straight) < 8.0
    assert 60.0 < heading_change(winding) < 80.0
    # Camera height stays about 1.5 m above the road (road plane: y = +1.5 in the first camera).
    heights = seq.poses[:, 1, 3]
    assert np.all(np.abs(heights) < 0.2)


def test_block_loop_comes_back_to_its_start_and_the_ground_has_no_seam():
    # 3.4 m per frame, a little more than one lap (the lane's lap is 315 m ± 10 m: the right lane
    # is outside left corners and inside right ones).
    seq = render_sequence("driving", block_loop=True, n_frames=100, speed=34.0, width=160, height=48, seed=13,
                          samples=1, **CLEAN)
    centres = seq.poses[:, :3, 3]
    extent = centres.max(0) - centres.min(0)
    # Flat (the first camera's pitch jitter tilts the frame by a few tenths of a degree).
    assert 60.0 < extent[0] < 110.0 and 60.0 < extent[2] < 110.0 and extent[1] < 1.0
    # The path closes: a frame of the second lap passes the start within half a step.
    back = 80 + int(np.argmin(np.linalg.norm(centres[80:] - centres[0], axis=1)))
    assert np.linalg.norm(centres[back] - centres[0]) < 1.7
    # Four corners of 90°: the heading has turned a full circle by then.
    forward = seq.poses[:, :3, 2]
    turned = np.unwrap(np.arctan2(forward[:, 0], forward[:, 2]))
    assert abs(abs(turned[back] - turned[0]) - 2 * np.pi) < 0.05
    # Back at the start, the camera sees the same street, far more alike than a view elsewhere.
    same = np.median(np.abs(seq.images[back].astype(float) - seq.images[0]))
    other = np.median(np.abs(seq.images[back - 40].astype(float) - seq.images[0]))
    assert same < 0.5 * other, (same, other)
    with pytest.raises(InvalidInput):
        render_sequence("room", block_loop=True, n_frames=2, width=32, height=16)


def test_room_motion_matches_request():
    seq = render_sequence("room", n_frames=40, width=48, height=24, seed=2, speed=0.9, fps=30.0,
                          rotation_speed=45.0, samples=1)
    steps = np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.03, rtol=0.02)
    rel = np.einsum("nji,njk->nik", seq.poses[:-1, :3, :3], seq.poses[1:, :3, :3])
    angles = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert abs(angles.mean() - 1.5) < 0.15
    assert angles.max() < 5.0
    still = render_sequence("room", n_frames=3, width=48, height=24, speed=0.0, rotation_speed=0.0, samples=1)
    np.testing.assert_allclose(still.poses, np.tile(np.eye(4), (3, 1, 1)), atol=1e-12)


def test_shadow_map_blocks_the_sun_behind_a_box_only():
    from ddso.datasets.synthetic import Layer, Material, Scene, box_quads

    # A 2 m cube standing on the ground at z = 9..11 under a sun 45° high straight ahead (+z):
    # its shadow falls on the ground toward the camera, over z = 7..9 and x = -1..1.
    light = np.array([0.0, -1.0, 1.0]) / np.sqrt(2.0)
    quads = box_quads([0.0, -1.0, 10.0], 0.0, [1.0, 1.0, 1.0], Material((Layer("brick", 2.0, 1.0),)), np.random.default_rng(0))
    scene = Scene(quads, None, light=light, ambient=0.2, sky=False)
    scene.cast_shadows(0.05)
    shadows = scene.shadow_map
    ground = np.array([[0.0, 0.0, 8.0], [0.5, 0.0, 7.3], [0.0, 0.0, 5.0], [3.0, 0.0, 8.0], [0.0, 0.0, 12.0]])
    lit = shadows.lit(ground, np.full(len(ground), float(-light[1])))
    np.testing.assert_allclose(lit, [0.0, 0.0, 1.0, 1.0, 1.0])
    # The faces that see the sun do not shadow themselves: the top and the back (+z) face.
    faces = np.array([[0.3, -2.0, 10.2], [-0.4, -1.2, 11.0]])
    np.testing.assert_allclose(shadows.lit(faces, np.full(2, 1.0 / np.sqrt(2.0))), [1.0, 1.0])


def test_hard_light_shadows_are_fixed_in_the_scene():
    kw = dict(n_frames=3, width=320, height=96, seed=5, sun_elevation_deg=30.0, sun_azimuth_deg=60.0, ambient=0.15,
              samples=1, blur_sigma=0.0, **CLEAN)
    hard = render_sequence("driving", shadows=True, **kw)
    soft = render_sequence("driving", shadows=False, **kw)
    np.testing.assert_array_equal(hard.depths, soft.depths)
    # Ground: lit by the sun except in shadows (without shadows: the ambient term alone), so
    # the ratio is 1 in shadow and (a + (1 - a) cos) / a in the sun, with both present.
    # Road pixels: more than 1.4 m below the camera (which rides 1.5 m above it), within 20 m
    # (nothing else is that low: car bodies start 0.25 m above the road).
    cam, depth = hard.camera, hard.depths[0].astype(np.float64)
    rows = np.arange(depth.shape[0])[:, None]
    below = (rows - cam.cy) / cam.fy * depth
    ground = np.isfinite(depth) & (depth < 20.0) & (below > 1.4)
    assert ground.mean() > 0.1
    ratio = hard.irradiance[0][ground] / soft.irradiance[0][ground]
    full = (0.15 + 0.85 * np.sin(np.radians(30.0))) / 0.15
    assert ratio.min() > 1.0 - 1e-4 and ratio.max() < full + 1e-3
    assert np.mean(ratio > full - 1e-3) > 0.05 and np.mean(ratio < 1.0 + 1e-3) > 0.05, "sun and shadow on the road"
    # Façades: dimmed where shadowed (a / (a + (1 - a) cos) at the least), never brightened.
    walls = np.isfinite(depth) & ~ground & (below < 1.0)
    ratio = hard.irradiance[0][walls] / soft.irradiance[0][walls]
    assert ratio.min() > 0.15 - 1e-4 and ratio.max() < 1.0 + 1e-4 and np.mean(ratio < 0.9) > 0.02
    sky = ~np.isfinite(hard.depths[0])
    np.testing.assert_array_equal(hard.irradiance[0][sky], soft.irradiance[0][sky])
    # The shadows stay where the geometry puts them: frames warp onto each other as well as
    # without shadows, and much better than with a wrong pose.
    for i in range(len(hard) - 1):
        diff, visible = _warp_difference(hard, i, i + 1)
        assert visible > 0.8 and np.median(diff) < 2.5, f"frames {i}->{i + 1}: median |ΔI| {np.median(diff):.2f}"


def test_motion_blur_smears_along_the_motion_only():
    kw = dict(n_frames=3, width=160, height=96, seed=9, rotation_speed=90.0, **CLEAN)
    sharp = render_sequence("room", **kw)
    blurred = render_sequence("room", motion_blur=0.8, **kw)
    # Poses, timestamps and depth maps are those of mid-exposure.
    np.testing.assert_array_equal(sharp.poses, blurred.poses)
    np.testing.assert_array_equal(sharp.depths, blurred.depths)
    # 3° per frame at 80 % exposure smears the image: less gradient energy, about the same mean.
    def energy(im):
        return float(np.mean(np.abs(np.diff(im.astype(np.float64), axis=1))))
    for i in range(3):
        assert energy(blurred.images[i]) < 0.8 * energy(sharp.images[i])
        assert abs(float(blurred.images[i].mean()) - float(sharp.images[i].mean())) < 5.0
    # A camera that does not move is not blurred.
    still = dict(kw, rotation_speed=0.0, speed=0.0)
    np.testing.assert_allclose(render_sequence("room", motion_blur=1.0, **still).irradiance,
                               render_sequence("room", **still).irradiance, rtol=1e-5, atol=1e-6)


def test_invalid_arguments_raise_invalid_input():
    bad = [
        dict(kind="forest"),
        dict(n_frames=0),
        dict(width=4),
        dict(samples=3),
        dict(noise_sigma=-1.0),
        dict(gamma=0.0),
        dict(vignetting=1.5),
        dict(exposure_jumps=[(7, 1.5)]),
        dict(exposure_jumps=[(1, -1.0)]),
        dict(exposure_jumps=[1.5]),
        dict(fps=0.0),
        dict(kind="room", shadows=True),
        dict(kind="room", ambient=0.2),
        dict(ambient=0.0),
        dict(sun_elevation_deg=0.0),
        dict(sun_azimuth_deg=float("nan")),
        dict(motion_blur=1.5),
        dict(motion_blur=0.5, motion_blur_samples=1),
    ]
    for kwargs in bad:
        kind = kwargs.pop("kind", "driving")
        with pytest.raises(InvalidInput):
            render_sequence(kind, n_frames=kwargs.pop("n_frames", 3), width=kwargs.pop("width", 32), height=16, **kwargs)


def test_kitti_odometry_reads_a_rendered_sequence_back(tmp_path, driving):
    from ddso.datasets import KittiOdometry

    root = driving.write_kitti(tmp_path / "seq")
    seq = KittiOdometry(root)
    assert len(seq) == len(driving)
    assert seq.camera == driving.camera  # 640x192 is already pyramid-friendly: no crop
    # Poses as written (17 significant digits); KittiOdometry snaps each rotation to the nearest
    # exact rotation, which moves nothing beyond rounding.
    np.testing.assert_allclose(seq.groundtruth.poses, driving.poses, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(seq.timestamps, driving.timestamps)
    np.testing.assert_array_equal(seq[3].image, driving.images[3])
