"""End-to-end tests of plain DSO through ddso.Tracker (issue: complete DSO odometry).

Seeds 201-299 are reserved for these tests and are used nowhere in development or training.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import ddso
from ddso.evaluation import evaluate
from tests.conftest import first_frames, rendered, shared_sequence


# Rendering is most of this file's cost: the shorter tests run on the first frames of the long
# drives and room (one rendering each per test process) instead of rendering their own.
def drive_frames(seed: int, n_frames: int = 200):
    return first_frames(rendered("driving", 200, seed, ramp_frames=30), n_frames)


def room_frames(n_frames: int = 200):
    return first_frames(rendered("room", 200, 204), n_frames)


def track_all(seq, **kwargs) -> ddso.Tracker:
    tracker = ddso.Tracker(seq.camera, **kwargs)
    for frame in seq:
        tracker.track(frame.image, frame.timestamp)
    return tracker


def check_accuracy(seq, tracker: ddso.Tracker, ape_percent_bound: float = 1.0) -> dict:
    traj = tracker.trajectory()
    assert len(traj) == len(seq), "every input frame has a trajectory row"
    assert tracker.initialized_at_frame is not None, "never initialized"
    assert tracker.lost_events == 0, f"lost tracking {tracker.lost_events} times"
    # Every frame from the initialization on has a pose; earlier ones are marked.
    first = tracker.initialized_at_frame
    assert traj.valid[first:].all()
    assert all(s in ddso.tracker.STATUSES for s in traj.status)
    res = evaluate(traj, seq.groundtruth, align="sim3")
    length = seq.groundtruth.path_length()
    ape_percent = 100.0 * res["ape"]["rmse"] / length
    assert ape_percent <= ape_percent_bound, f"APE RMSE {res['ape']['rmse']:.3f} = {ape_percent:.2f} % of {length:.1f}"
    assert res["t_err"] <= 3.0, f"t_err {res['t_err']:.2f} %"
    return res


@pytest.mark.parametrize("seed", [201, 202, 203])
def test_plain_dso_on_synthetic_driving(seed: int) -> None:
    # 200 frames (about 140 keyframes, every one marginalized in turn); rendering is most of the
    # cost. The drives measure 0.005-0.019 % APE at this length (76b7a41): 0.2 % leaves 10x room.
    seq = drive_frames(seed)
    tracker = track_all(seq)
    check_accuracy(seq, tracker, ape_percent_bound=0.2)


def test_plain_dso_on_synthetic_room() -> None:
    seq = room_frames()  # 0.38 % APE, t_err 1.4 % at 76b7a41
    tracker = track_all(seq)
    check_accuracy(seq, tracker)


def test_same_input_gives_identical_trajectory_files(tmp_path) -> None:
    seq = drive_frames(202, 60)
    paths = []
    for run in range(2):
        tracker = track_all(seq)
        p = tmp_path / f"run{run}.txt"
        tracker.trajectory().save(p, format="kitti")
        paths.append(p)
    assert paths[0].read_bytes() == paths[1].read_bytes()


def test_trackers_in_parallel_threads_track_as_one_alone() -> None:
    """Sequential trackers with the default ``threads=0`` share the core's worker pool; run from
    three Python threads at once, each gives the poses a tracker alone gives, bit for bit."""
    import threading

    seq = drive_frames(202, 60)
    alone = np.asarray(track_all(seq).trajectory().poses)
    results: dict[int, np.ndarray] = {}

    def run(k: int) -> None:
        results[k] = np.asarray(track_all(seq).trajectory().poses)

    threads = [threading.Thread(target=run, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    assert sorted(results) == [0, 1, 2], "a tracker thread did not finish"
    for k in range(3):
        assert np.array_equal(results[k], alone, equal_nan=True), f"thread {k} tracked differently"


def test_real_kitti_frames_track_to_the_end() -> None:
    from ddso.datasets import KittiOdometry

    seq = KittiOdometry(shared_sequence("kitti00-0000-0159"))
    tracker = track_all(seq)
    traj = tracker.trajectory()
    assert tracker.lost_events == 0
    assert tracker.initialized_at_frame is not None
    assert traj.valid[tracker.initialized_at_frame:].all()
    res = evaluate(traj, seq.groundtruth, align="sim3")
    # No bound was set for real data; the honest number is in the issue note. This catches a
    # breakdown (the path is 117 m).
    assert res["ape"]["rmse"] < 5.0


def test_tracker_results_and_point_cloud(tmp_path) -> None:
    seq = room_frames(40)
    tracker = track_all(seq)
    results = tracker.results()
    assert [r.index for r in results] == list(range(40))
    # The first frame, before any map, already has its pose: the origin (rotation-only poses).
    assert results[0].status == "initializing" and np.allclose(results[0].pose, np.eye(4))
    tracked = [r for r in results if r.tracked]
    assert tracked and all(r.pose.shape == (4, 4) for r in tracked)
    cloud = tracker.point_cloud()
    assert cloud.points.shape[1] == 3 and len(cloud.points) > 100
    assert np.isfinite(cloud.points).all()
    tracker.save_point_cloud(str(tmp_path / "p.ply"))
    back = ddso.io.load_ply(tmp_path / "p.ply")
    assert len(back.points) == len(cloud.points)
    kf = tracker.keyframes()
    assert len(kf) >= 2 and kf.valid.all()
    tracker.reset()
    assert tracker.frame_count == 0 and len(tracker.trajectory()) == 0


def test_bad_input_raises_clear_errors() -> None:
    seq = rendered("room", 3, 207)
    tracker = ddso.Tracker(seq.camera)
    with pytest.raises(ddso.CalibrationError, match="calibrated for"):
        tracker.track(np.zeros((10, 10), np.uint8), 0.0)
    with pytest.raises(ddso.InvalidInput, match="grayscale"):
        tracker.track(np.zeros((seq.camera.height, seq.camera.width, 3), np.uint8), 0.0)
    with pytest.raises(ddso.InvalidInput, match="dtype"):
        tracker.track(np.zeros((seq.camera.height, seq.camera.width), np.int32), 0.0)
    img = seq.images[0].astype(np.float32)
    img[3, 3] = np.nan
    with pytest.raises(ddso.InvalidInput, match="NaN"):
        tracker.track(img, 0.0)
    tracker.track(seq.images[0], 1.0)
    with pytest.raises(ddso.InvalidInput, match="increase"):
        tracker.track(seq.images[1], 1.0)
    with pytest.raises(ddso.InvalidInput, match="prior"):
        bad = ddso.Tracker(seq.camera, prior=lambda a, b: np.eye(3))
        bad.track(seq.images[0], 0.0)
        bad.track(seq.images[1], 0.1)


# ----------------------------------------------------------------------------------------------
# Review defects (issue 16): each test below failed on 9dd02e6
# ----------------------------------------------------------------------------------------------


def test_exposure_units_do_not_change_the_keyframes() -> None:
    # Exposure times in any unit (TUM monoVO gives milliseconds): only their ratios matter.
    seq = rendered("room", 60, 208, exposure_jumps=((35, 1.6),))
    runs = {}
    for unit in (1.0, 10.0, 1000.0):
        tracker = ddso.Tracker(seq.camera)
        for frame, e in zip(seq, seq.exposures):
            tracker.track(frame.image, frame.timestamp, exposure=float(e) * unit)
        runs[unit] = tracker
    keyframes = {u: list(t.keyframes().frame_indices) for u, t in runs.items()}
    assert keyframes[10.0] == keyframes[1.0] == keyframes[1000.0], keyframes
    assert 4 <= len(keyframes[1.0]) < 40, keyframes[1.0]
    assert runs[1.0].initialized_at_frame is not None and runs[1.0].lost_events == 0
    # The exposure ratios agree to the last bit of a double, not always of a float: the tracker
    # accumulates in single precision, and a one-ulp difference in the brightness transfer moves
    # the poses by a few 1e-4 (of a path of 0.6) over 60 frames.
    for unit in (10.0, 1000.0):
        np.testing.assert_allclose(runs[unit].trajectory().poses, runs[1.0].trajectory().poses, atol=2e-3)


def test_concurrent_calls_are_serialized_not_refused() -> None:
    import threading

    seq = room_frames(40)
    reference = track_all(seq).trajectory().poses
    tracker = ddso.Tracker(seq.camera)
    errors: list[BaseException] = []
    done = threading.Event()

    def feed() -> None:
        try:
            for frame in seq:
                tracker.track(frame.image, frame.timestamp)
        except BaseException as e:  # noqa: BLE001 - any failure is the test's failure
            errors.append(e)
        finally:
            done.set()

    def watch() -> None:
        try:
            while not done.is_set():
                t = tracker.trajectory()
                assert len(t) <= tracker.frame_count  # frames may have been tracked since
                tracker.point_cloud()
                tracker.stats()
                tracker.keyframes()
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=feed), threading.Thread(target=watch), threading.Thread(target=watch)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert not errors, errors
    # Readers in between change nothing: the same trajectory as a run alone.
    np.testing.assert_array_equal(tracker.trajectory().poses, reference)
    # The raw core object too: readers wait for the frame in progress instead of failing.
    odo = ddso._core.Odometry(seq.camera)
    finished = threading.Event()
    seen: list[int] = []

    def read_core() -> None:
        try:
            while not finished.is_set():
                seen.append(len(odo.trajectory()["index"]))
                odo.stats()
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    reader = threading.Thread(target=read_core)
    reader.start()
    for frame in list(seq)[:20]:
        odo.track(frame.image, frame.timestamp)
    finished.set()
    reader.join(timeout=300)
    assert not errors, errors
    assert odo.stats()["frames"] == 20 and seen == sorted(seen)


def test_float_images_in_0_1_and_12_bit_data_are_caught_and_scaled() -> None:
    seq = rendered("room", 40, 210)
    with pytest.warns(ddso.IntensityWarning, match="intensity_scale=255"):
        tracker = ddso.Tracker(seq.camera)
        for frame in seq:
            tracker.track(frame.image.astype(np.float32) / 255.0, frame.timestamp)
    assert tracker.initialized_at_frame is None  # what the warning predicts
    # The fix it names works, for floats and for 12-bit data in uint16.
    as_float = track_all_scaled(seq, lambda im: im.astype(np.float32) / 255.0, 255.0)
    twelve_bit = track_all_scaled(seq, lambda im: (im.astype(np.uint16) * 16), 255.0 / 4095.0)
    for tracker in (as_float, twelve_bit):
        check_accuracy(seq, tracker)
    np.testing.assert_allclose(as_float.trajectory().poses, track_all(seq).trajectory().poses, atol=1e-4)
    # Full-range 16-bit data needs nothing, and ordinary frames never warn.
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", ddso.IntensityWarning)
        sixteen = ddso.Tracker(seq.camera)
        for frame in list(seq)[:12]:
            sixteen.track(frame.image.astype(np.uint16) * 257, frame.timestamp)
    with pytest.raises(ddso.InvalidInput, match="intensity_scale"):
        ddso.Tracker(seq.camera, intensity_scale=-1.0)


def track_all_scaled(seq, convert, scale: float) -> ddso.Tracker:
    tracker = ddso.Tracker(seq.camera, intensity_scale=scale)
    for frame in seq:
        tracker.track(convert(frame.image), frame.timestamp)
    return tracker


def test_a_shared_prior_is_bound_per_tracker_and_never_mutated(tmp_path) -> None:
    from ddso.priors import BUNDLED_MODEL, TrajNetPrior

    if not BUNDLED_MODEL.is_file():
        pytest.skip("no bundled TrajNet model")
    room, street = rendered("room", 4, 211), rendered("driving", 4, 212)
    shared = TrajNetPrior()
    a = ddso.Tracker(room.camera, prior=shared)
    b = ddso.Tracker(street.camera, prior=shared)
    assert shared.camera is None, "the tracker must not change the prior it was given"
    assert a.prior.camera == room.camera and b.prior.camera == street.camera
    assert a.prior._session is shared._session, "the loaded model is shared, not loaded again"
    for i in range(1, 4):
        a.track(room.images[i - 1], i - 1.0) if i == 1 else None
        b.track(street.images[i - 1], i - 1.0) if i == 1 else None
        a.track(room.images[i], float(i))
        b.track(street.images[i], float(i))
    # Each tracker's prior sees its own camera: the same as a prior built for that camera.
    np.testing.assert_allclose(a.prior(room.images[0], room.images[1]), TrajNetPrior(camera=room.camera)(room.images[0], room.images[1]))
    np.testing.assert_allclose(b.prior(street.images[0], street.images[1]), TrajNetPrior(camera=street.camera)(street.images[0], street.images[1]))
    # A prior already set up for another camera is refused at once.
    with pytest.raises(ddso.CalibrationError, match="camera"):
        ddso.Tracker(street.camera, prior=TrajNetPrior(camera=room.camera))


def test_a_refused_frame_costs_no_prior_call_and_keeps_indices_aligned() -> None:
    seq = rendered("room", 30, 213)
    calls: list[int] = []

    def counting(previous, current):
        calls.append(1)
        return None

    tracker = ddso.Tracker(seq.camera, prior=counting)
    stamps = []
    for i, frame in enumerate(seq):
        tracker.track(frame.image, frame.timestamp)
        stamps.append(frame.timestamp)
        before = len(calls)
        with pytest.raises(ddso.InvalidInput, match="increase"):
            tracker.track(frame.image, frame.timestamp)  # repeated timestamp
        with pytest.raises(ddso.InvalidInput, match="exposure"):
            tracker.track(frame.image, frame.timestamp + 0.001, exposure=-1.0)
        with pytest.raises(ddso.InvalidInput, match="exposure"):
            tracker.track(frame.image, frame.timestamp + 0.001, exposure="long")
        assert len(calls) == before, "the prior ran for a refused frame"
        assert tracker.frame_count == i + 1 == len(tracker.trajectory())
    assert len(calls) == len(seq) - 1
    traj = tracker.trajectory()
    np.testing.assert_array_equal(traj.timestamps, stamps)
    assert [r.index for r in tracker.results()] == list(range(len(seq)))
    np.testing.assert_array_equal(traj.poses, track_all(seq).trajectory().poses)


def test_a_prior_the_python_check_accepts_is_accepted_by_the_core() -> None:
    # One rotation tolerance for both: a slightly skewed rotation (float32 arithmetic, printed
    # digits) passes; one beyond the tolerance is refused before tracking.
    seq = rendered("room", 3, 214)
    skew = np.eye(4)
    skew[:3, :3] = np.diag([1 + 0.45 * ddso._core.ROTATION_TOLERANCE, 1.0, 1.0])
    tracker = ddso.Tracker(seq.camera, prior=lambda a, b: skew)
    for frame in seq:
        tracker.track(frame.image, frame.timestamp)
    assert tracker.frame_count == 3
    skew[0, 0] = 1 + 0.55 * ddso._core.ROTATION_TOLERANCE
    with pytest.raises(ddso.InvalidInput, match="rigid"):
        tracker.track(seq.images[0], 10.0)
    assert tracker.frame_count == 3


def test_absurd_camera_sizes_are_calibration_errors() -> None:
    for w, h in ((10**6, 10**6), (2**40, 2**40), (8193, 8192)):
        with pytest.raises(ddso.CalibrationError, match="pixels"):
            ddso.Camera(500.0, 500.0, w / 2, h / 2, w, h)
    ddso.Camera(500.0, 500.0, 4096.0, 4096.0, 8192, 8192)


# ----------------------------------------------------------------------------------------------
# Concurrent mapping (issue 12)
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["driving", "room"])
def test_concurrent_mapping_is_as_accurate_as_sequential(kind) -> None:
    seq = drive_frames(203, 120) if kind == "driving" else room_frames(120)
    runs = {}
    for mode in ("sequential", "concurrent"):
        tracker = ddso.Tracker(seq.camera, mapping=mode)
        assert tracker.mapping == mode
        for frame in seq:
            tracker.track(frame.image, frame.timestamp)
        tracker.flush()
        assert tracker.initialized_at_frame is not None and tracker.lost_events == 0, mode
        res = evaluate(tracker.trajectory(), seq.groundtruth, align="sim3")
        assert res["ape"]["rmse"] <= 0.02 * seq.groundtruth.path_length(), (mode, res["ape"]["rmse"])
        runs[mode] = (tracker, res)
    seq_t, con_t = runs["sequential"][0], runs["concurrent"][0]
    # The map is the same kind of map: keyframe counts within a fifth, accuracy within a bound.
    n_seq, n_con = len(seq_t.keyframes()), len(con_t.keyframes())
    assert abs(n_con - n_seq) <= 0.2 * n_seq + 2, (n_seq, n_con)
    ape_seq, ape_con = (runs[m][1]["ape"]["rmse"] for m in ("sequential", "concurrent"))
    assert ape_con <= 2.0 * ape_seq + 0.002 * seq.groundtruth.path_length(), (ape_seq, ape_con)
    # After a flush the point cloud and the trajectory are complete and stable.
    before = con_t.trajectory().poses.copy()
    con_t.flush()
    np.testing.assert_array_equal(con_t.trajectory().poses, before)
    assert len(con_t.point_cloud().points) > 100
    with pytest.raises(ddso.InvalidInput, match="mapping"):
        ddso.Tracker(seq.camera, mapping="parallel")


@pytest.mark.slow
def test_concurrent_mapping_on_a_drive_with_a_keyframe_every_frame() -> None:
    """Drive 305 of ``ddso bench`` (1.3 m per frame: every frame asks to be a keyframe, so the
    tracking side waits for the mapper on each) from frame 8, DDSO. A frame tracked against the
    keyframe before the newest is tracked again on the newest before it becomes a keyframe:
    without that the window started each keyframe from a pose estimated across twice the motion,
    and this run drifted to 7.5 m APE against 0.034 m sequentially."""
    from ddso.bench import benchmark_sequence
    from ddso.priors import TrajNetPrior

    seq = benchmark_sequence(4, progress=False)
    apes = {}
    for mapping in ("sequential", "concurrent"):
        tracker = ddso.Tracker(seq.camera, prior=TrajNetPrior(), mapping=mapping)
        for frame in list(seq)[8:]:
            tracker.track(frame.image, frame.timestamp)
        tracker.flush()
        assert tracker.lost_events == 0, mapping
        trajectory = tracker.trajectory()
        apes[mapping] = evaluate(trajectory.subset(trajectory.valid), seq.groundtruth, align="sim3")["ape"]["rmse"]
    assert apes["concurrent"] <= 0.2 and apes["concurrent"] <= 2.0 * apes["sequential"] + 0.05, apes


def test_queued_keyframe_candidates_keep_tracking_accurate() -> None:
    """With ``mapping_wait_score`` above 1 the tracking side queues keyframe requests while the
    mapping thread is busy instead of waiting: every frame still gets a pose, nothing is lost,
    and the trajectory stays within the accuracy bound of the default concurrent mapping."""
    seq = drive_frames(203, 120)
    tracker = ddso.Tracker(seq.camera, mapping="concurrent", settings={"mapping_wait_score": 3.0})
    t0 = time.perf_counter()
    for frame in seq:
        tracker.track(frame.image, frame.timestamp)
    tracker.flush()
    wall = time.perf_counter() - t0
    assert tracker.initialized_at_frame is not None and tracker.lost_events == 0
    traj = tracker.trajectory()
    assert np.isfinite(traj.poses[tracker.initialized_at_frame:]).all()
    res = evaluate(traj, seq.groundtruth, align="sim3")
    assert res["ape"]["rmse"] <= 0.02 * seq.groundtruth.path_length(), res["ape"]["rmse"]
    waited = tracker.stats()["mapping_wait_seconds"]
    assert 0.0 <= waited <= wall
    with pytest.raises(ddso.InvalidInput, match="mapping_wait_score"):
        ddso.Tracker(seq.camera, settings={"mapping_wait_score": 0.5})
