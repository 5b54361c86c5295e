//! End-to-end tests of the odometry on the rendered test corridor.

use nalgebra::Vector3;

use super::*;
use crate::map::PointMap;
use crate::geometry::So3;
use crate::testing::render_corridor;

fn camera() -> PinholeCamera {
    PinholeCamera::new(300.0, 300.0, 207.5, 159.5, 416, 320).unwrap()
}

/// World-to-camera pose of frame i: forward along the corridor with a gentle sway.
fn gt_pose(i: usize) -> Se3 {
    let f = i as f64;
    let t_wc = Se3::new(
        So3::exp(&Vector3::new(0.0, 0.004 * (0.2 * f).sin(), 0.0)),
        Vector3::new(0.05 * (0.15 * f).sin(), 0.0, 0.15 * f),
    );
    t_wc.inverse()
}

fn run(frames: usize, settings: Settings) -> (Odometry, Vec<Se3>) {
    let cam = camera();
    let mut odo = Odometry::new(cam, settings).unwrap();
    let gts: Vec<Se3> = (0..frames).map(gt_pose).collect();
    for (i, gt) in gts.iter().enumerate() {
        let (img, _) = render_corridor(&cam, gt, 1.0);
        odo.track(&img, i as f64 * 0.1, None, None).unwrap();
    }
    (odo, gts)
}

#[test]
fn tracks_the_corridor_with_accurate_relative_poses() {
    let (odo, gts) = run(36, Settings::default());
    let traj = odo.trajectory();
    assert!(odo.initialized_at().is_some_and(|i| i < 20), "initialized at {:?}", odo.initialized_at());
    assert_eq!(odo.lost_events(), 0);
    let first = odo.initialized_at().unwrap();
    // Every frame from the initialization on has a pose; relative motions are accurate up to
    // the global scale, fitted over all of them.
    let poses: Vec<Se3> = traj.iter().map(|e| e.pose.expect("pose")).collect();
    let (mut num, mut den) = (0.0, 0.0);
    for i in first..poses.len() {
        let e = (poses[i].inverse() * poses[0]).translation; // frame i in frame 0's coordinates
        let g = (gts[i] * gts[0].inverse()).translation;
        num += e.dot(&g);
        den += e.norm_squared();
    }
    let scale = num / den;
    for i in first..poses.len() {
        let e = poses[0].inverse() * poses[i];
        let g = gts[0] * gts[i].inverse();
        let rot = (e.rotation * g.rotation.inverse()).angle().to_degrees();
        let trans = (e.translation * scale - g.translation).norm();
        assert!(rot < 0.3, "frame {i}: rotation error {rot}°");
        assert!(trans < 0.03 + 0.02 * g.translation.norm(), "frame {i}: position error {trans} m");
    }
    assert!(odo.point_cloud(true).len() > 500);
}

#[test]
fn same_input_gives_identical_trajectories() {
    let (a, _) = run(14, Settings::default());
    let (b, _) = run(14, Settings { threads: 1, ..Settings::default() });
    let pa: Vec<_> = a.trajectory().iter().map(|e| e.pose.map(|p| p.matrix())).collect();
    let pb: Vec<_> = b.trajectory().iter().map(|e| e.pose.map(|p| p.matrix())).collect();
    assert_eq!(pa, pb);
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let cam = camera();
    let mut odo = Odometry::new(cam, Settings::default()).unwrap();
    let wrong = Image::from_fn(100, 100, |_, _| 0.0);
    assert!(matches!(odo.track(&wrong, 0.0, None, None), Err(Error::Calibration(_))));
    let (img, _) = render_corridor(&cam, &Se3::identity(), 1.0);
    odo.track(&img, 1.0, None, None).unwrap();
    assert!(matches!(odo.track(&img, 1.0, None, None), Err(Error::InvalidInput(_))), "repeated timestamp");
    assert!(matches!(odo.track(&img, f64::NAN, None, None), Err(Error::InvalidInput(_))));
    assert!(matches!(odo.track(&img, 2.0, Some(-1.0), None), Err(Error::InvalidInput(_))));
    assert!(Odometry::new(cam, Settings { window_max_keyframes: 1, ..Settings::default() }).is_err());
}

#[test]
fn a_blackout_is_lost_and_tracking_recovers() {
    let cam = camera();
    let mut odo = Odometry::new(cam, Settings::default()).unwrap();
    let black = Image::from_fn(cam.width, cam.height, |_, _| 0.0);
    let mut statuses = Vec::new();
    for i in 0..40 {
        let img = if (18..21).contains(&i) { black.clone() } else { render_corridor(&cam, &gt_pose(i), 1.0).0 };
        statuses.push(odo.track(&img, i as f64 * 0.1, None, None).unwrap().status);
    }
    assert_eq!(statuses[18], FrameStatus::Lost, "{statuses:?}");
    assert!(statuses[..18].iter().filter(|s| **s == FrameStatus::Tracking).count() > 5);
    assert!(statuses[21..].contains(&FrameStatus::Reinitialized), "{statuses:?}");
    assert_eq!(odo.lost_events(), 1, "{statuses:?}");
    // Poses tracked before the blackout are kept.
    let traj = odo.trajectory();
    assert!(traj[10].pose.is_some() && traj[17].pose.is_some());
    assert!(traj[30].segment > traj[10].segment);
    // Both map segments are accurate on their own (each has its own frame and scale).
    let gts: Vec<Se3> = (0..40).map(gt_pose).collect();
    for segment in [traj[10].segment, traj[39].segment] {
        let frames: Vec<usize> = traj.iter().filter(|e| e.segment == segment && e.pose.is_some()).map(|e| e.index).collect();
        assert!(frames.len() >= 8, "segment {segment}: {frames:?}");
        let (rot, trans) = relative_pose_errors(&traj, &gts, &frames);
        assert!(rot < 0.3 && trans < 0.05, "segment {segment}: rotation {rot}°, position {trans} m");
    }
}

/// Largest rotation (degrees) and position error (m, after fitting the scale) of the frames'
/// poses relative to the first of them.
fn relative_pose_errors(traj: &[TrajectoryEntry], gts: &[Se3], frames: &[usize]) -> (f64, f64) {
    let pose = |i: usize| traj[i].pose.expect("posed");
    let f0 = frames[0];
    let (mut num, mut den) = (0.0, 0.0);
    for &i in frames {
        let e = (pose(f0).inverse() * pose(i)).translation;
        let g = (gts[f0] * gts[i].inverse()).translation;
        num += e.dot(&g);
        den += e.norm_squared();
    }
    let scale = if den > 0.0 { num / den } else { 1.0 };
    let (mut rot, mut trans) = (0.0f64, 0.0f64);
    for &i in frames {
        let e = pose(f0).inverse() * pose(i);
        let g = gts[f0] * gts[i].inverse();
        rot = rot.max((e.rotation * g.rotation.inverse()).angle().to_degrees());
        trans = trans.max((e.translation * scale - g.translation).norm());
    }
    (rot, trans)
}

fn run_with_exposure(frames: usize, exposure: f64) -> Odometry {
    let cam = camera();
    let mut odo = Odometry::new(cam, Settings::default()).unwrap();
    for i in 0..frames {
        let (img, _) = render_corridor(&cam, &gt_pose(i), 1.0);
        odo.track(&img, i as f64 * 0.1, Some(exposure), None).unwrap();
    }
    odo
}

fn keyframe_indices(odo: &Odometry) -> Vec<usize> {
    odo.trajectory().iter().filter(|e| e.is_keyframe).map(|e| e.index).collect()
}

#[test]
fn a_constant_exposure_does_not_change_the_keyframes() {
    // Exposure times come in any unit (TUM monoVO gives milliseconds): only their ratios
    // between frames mean something.
    let reference = keyframe_indices(&run_with_exposure(30, 1.0));
    assert!(reference.len() >= 4 && reference.len() < 25, "keyframes {reference:?}");
    // Milliseconds instead of seconds (TUM monoVO's unit); one unit change is the whole claim.
    assert_eq!(keyframe_indices(&run_with_exposure(30, 1000.0)), reference);
}

fn still_alignment() -> crate::track::Alignment {
    crate::track::Alignment {
        pose: Se3::identity(),
        affine: AffineBrightness::default(),
        rmse: [4.0; 5],
        iterations: [0; 5],
        points: [1000; 5],
        saturated_fraction: 0.0,
        flow: crate::track::FlowIndicators { full: 0.0, translation: 0.0, rotation: 0.0 },
        aborted: false,
    }
}

#[test]
fn keyframe_criterion_weighs_flow_brightness_and_rmse() {
    let cam = camera();
    let s = Settings::default();
    let pyramid = Arc::new(Pyramid::new(&render_corridor(&cam, &Se3::identity(), 1.0).0, 5));
    let reference = |exposure: f64, affine: AffineBrightness| Keyframe::new(0, 0, 0.0, pyramid.clone(), exposure, Se3::identity(), affine);
    let kf = reference(10.0, AffineBrightness::default());
    let still = still_alignment();
    let needed = |a: &crate::track::Alignment, exposure: f64, first_rmse: Option<f64>| {
        let jump = first_rmse.is_some_and(|f| a.rmse[0] > s.keyframe_rmse_factor * f);
        keyframe_score(&s, &cam, (kf.affine, kf.exposure), (a.affine, exposure), &a.flow, jump) > 1.0
    };
    assert!(!needed(&still, 10.0, Some(4.0)));
    // Weights at 640×480 scale: translational flow 0.04·(w+h) px … (here w+h = 736).
    let scale = 1120.0 / 736.0;
    let mut a = still.clone();
    a.flow.translation = 0.98 / (s.keyframe_translation_weight * scale);
    assert!(!needed(&a, 10.0, None));
    a.flow.translation = 1.02 / (s.keyframe_translation_weight * scale);
    assert!(needed(&a, 10.0, None));
    // … full flow 0.02·(w+h) …
    let mut a = still.clone();
    a.flow.full = 1.02 / (s.keyframe_flow_weight * scale);
    assert!(needed(&a, 10.0, None));
    // … and the brightness change, exposure included: twice the exposure explained by the affine
    // a is no change; the same exposure with a changed by ln 2 is (2 · ln 2 > 1).
    let mut a = still.clone();
    a.affine = AffineBrightness::new(-(2.0f64).ln(), 0.0);
    assert!(!needed(&a, 20.0, None));
    assert!(needed(&a, 10.0, None));
    // A tracking RMSE that doubled against the first frame on this reference.
    let mut a = still.clone();
    a.rmse[0] = 8.1;
    assert!(needed(&a, 10.0, Some(4.0)));
    assert!(!needed(&a, 10.0, Some(4.1)));
}

/// A mapper holding a rendered window of `n` keyframes, each with its points recorded as
/// created.
fn odometry_with_window(n: usize) -> Mapper {
    mapper_and_store(n, Settings::default()).0
}

/// [`odometry_with_window`] with the given settings, and the trajectory store it shares.
fn mapper_and_store(n: usize, settings: Settings) -> (Mapper, Arc<RwLock<TrajectoryStore>>) {
    let sc = crate::testing::corridor_window(n, 200, 0.0, 0.0, 0.0, 3);
    let store = Arc::new(RwLock::new(TrajectoryStore::default()));
    let mut odo = Mapper::new(&settings, sc.window.camera, store.clone());
    for (i, kf) in sc.window.keyframes.iter().enumerate() {
        odo.new_keyframe_id(i, kf.pose);
    }
    odo.window = sc.window;
    for kf in &odo.window.keyframes {
        odo.keyframe_stats[kf.id].points_created = odo.window.points.iter().filter(|p| p.host == kf.id).count();
    }
    (odo, store)
}

/// A pose one step further along the window's path than its newest keyframe.
fn next_pose(odo: &Mapper) -> Se3 {
    let k = &odo.window.keyframes;
    let (a, b) = (k[k.len() - 2].pose, k[k.len() - 1].pose);
    (b * a.inverse()) * b
}

#[test]
fn a_queued_keyframe_request_is_aligned_and_asked_again_on_the_newest_keyframe() {
    let settings = Settings { concurrent_mapping: true, mapping_wait_score: 4.0, ..Settings::default() };
    let (mut odo, store) = mapper_and_store(5, settings.clone());
    let newest = odo.window.keyframes.last().unwrap().clone();
    let older = odo.window.keyframes[3].id;
    let reference = odo.reference_input().unwrap().build().unwrap();
    odo.newest_tracker = Some((newest.id, FrameTracker::new(&settings, reference)));
    // Frame 0 is the newest keyframe's image, frame 1 the corridor six path steps beyond it.
    // Both were tracked against the keyframe before, and their poses relative to the newest
    // are off by a small shift that the alignment takes out.
    let step = newest.pose * odo.window.keyframes[3].pose.inverse();
    let far = (0..6).fold(Se3::identity(), |acc, _| step * acc);
    let off = Se3::new(So3::exp(&Vector3::new(0.0, 0.002, 0.0)), Vector3::new(0.01, -0.01, 0.0));
    let far_image = Arc::new(Pyramid::new(&render_corridor(&odo.window.camera, &(far * newest.pose), 1.0).0, 5));
    {
        let mut st = store.write().unwrap();
        let to_older = newest.pose * st.keyframe_poses[older].inverse();
        for (index, t_frame_kf) in [off, off * far].into_iter().enumerate() {
            st.frames.push(FrameRecord {
                index,
                timestamp: index as f64,
                status: FrameStatus::Tracking,
                is_keyframe: false,
                segment: 0,
                link: PoseLink::Keyframe { kf: older, t_frame_kf: t_frame_kf * to_older },
                from_initializer: false,
                rotation_pose: None,
            });
        }
    }
    let job = |index: usize, pyramid: &Arc<Pyramid>, tracked_against: Option<usize>| KeyframeJob {
        index,
        timestamp: index as f64,
        pyramid: pyramid.clone(),
        exposure: newest.exposure,
        affine: newest.affine,
        tracked_against,
    };
    assert!(odo.requeued_keyframe(&job(0, &newest.pyramid, Some(older))).is_none(), "no flow relative to the newest keyframe");
    let again = odo.requeued_keyframe(&job(1, &far_image, Some(older))).expect("far beyond the newest keyframe");
    assert_eq!(again.tracked_against, Some(newest.id));
    // Both frames now hang off the newest keyframe at their aligned poses (most of the shift
    // removed; the far frame shares fewer points with the keyframe).
    let st = store.read().unwrap();
    for (index, truth) in [(0, Se3::identity()), (1, far)] {
        let PoseLink::Keyframe { kf, t_frame_kf } = st.frames[index].link else { panic!("frame {index} lost its pose") };
        assert_eq!(kf, newest.id);
        let err = (t_frame_kf * truth.inverse()).translation.norm();
        assert!(err < 0.25 * off.translation.norm(), "frame {index}: {err} from the truth");
    }
    drop(st);
    // Requests made against the newest keyframe, and the initializer's, are not asked again.
    assert_eq!(odo.requeued_keyframe(&job(0, &newest.pyramid, Some(newest.id))).map(|j| j.index), Some(0));
    assert!(odo.requeued_keyframe(&job(0, &newest.pyramid, None)).is_some());
    // Nor when the kept tracker is not the newest keyframe's.
    odo.newest_tracker.as_mut().unwrap().0 = older;
    assert!(odo.requeued_keyframe(&job(0, &newest.pyramid, Some(older))).is_some());
}

#[test]
fn marginalization_flags_a_full_window_once_and_never_the_newest() {
    let s = Settings::default();
    // Below the maximum with every keyframe well observed: nothing goes.
    let odo = odometry_with_window(s.window_max_keyframes - 1);
    assert!(odo.flag_keyframes_for_marginalization(&next_pose(&odo), AffineBrightness::default(), 1.0).is_empty());
    // A full window: exactly one, not the newest, chosen by DSO's distance score.
    let odo = odometry_with_window(s.window_max_keyframes);
    let flagged = odo.flag_keyframes_for_marginalization(&next_pose(&odo), AffineBrightness::default(), 1.0);
    assert_eq!(flagged.len(), 1, "{flagged:?}");
    let newest = odo.window.keyframes.last().unwrap().id;
    assert_ne!(flagged[0], newest);
    // On a path of evenly spaced keyframes the score is largest far from the new frame: the
    // oldest ones.
    assert!(flagged[0] <= 1, "flagged {flagged:?}");
}

#[test]
fn marginalization_flags_keyframes_that_lost_their_points_or_their_light() {
    let s = Settings::default();
    let mut odo = odometry_with_window(s.window_max_keyframes - 1);
    // Keyframe 2 keeps fewer than 5 % of the points it created.
    odo.keyframe_stats[2].points_created = 100 * odo.window.points.iter().filter(|p| p.host == 2).count().max(1);
    // Keyframe 1 saw the scene e^{-1} as bright as the new frame will: |ln(e^{Δa})| = 1 > 0.7.
    odo.window.keyframes[1].affine = AffineBrightness::new(-1.0, 0.0);
    let flagged = odo.flag_keyframes_for_marginalization(&next_pose(&odo), AffineBrightness::default(), 1.0);
    assert_eq!(flagged, vec![1, 2]);
    // No reason when keyframe 1's exposure time was as much longer (e^{a}·t is the same).
    odo.window.keyframes[1].exposure = (1.0f64).exp();
    let flagged = odo.flag_keyframes_for_marginalization(&next_pose(&odo), AffineBrightness::default(), 1.0);
    assert_eq!(flagged, vec![2]);
    // Never below the minimum window: with every keyframe starved, enough stay.
    for id in 0..odo.keyframe_stats.len() {
        odo.keyframe_stats[id].points_created = 1_000_000;
    }
    let flagged = odo.flag_keyframes_for_marginalization(&next_pose(&odo), AffineBrightness::default(), 1.0);
    assert_eq!(odo.window.keyframes.len() + 1 - flagged.len(), s.window_min_keyframes, "{flagged:?}");
    assert!(!flagged.contains(&odo.window.keyframes.last().unwrap().id));
}

#[test]
fn a_reference_that_cannot_be_built_loses_the_frame_and_tracking_recovers() {
    // Fault injection: the tracking reference of the next keyframe fails to build. The frame is
    // reported lost (not an error), later frames start a new map, and the odometry's frame
    // records stay one per accepted frame.
    let cam = camera();
    let mut odo = Odometry::new(cam, Settings::default()).unwrap();
    let mut statuses = Vec::new();
    for i in 0..45 {
        if i == 20 {
            odo.mapping.with(|m| m.fail_next_reference = true);
        }
        let (img, _) = render_corridor(&cam, &gt_pose(i), 1.0);
        let r = odo.track(&img, i as f64 * 0.1, None, None).expect("a frame is never refused for an internal failure");
        assert_eq!(r.index, i);
        statuses.push(r.status);
    }
    assert_eq!(odo.frame_count(), 45);
    let lost = statuses.iter().position(|s| *s == FrameStatus::Lost).expect("the failure ends the map");
    assert!(lost >= 20 && odo.trajectory()[lost].is_keyframe, "{statuses:?}");
    assert_eq!(odo.lost_events(), 1);
    assert!(statuses[lost + 1..].contains(&FrameStatus::Reinitialized), "{statuses:?}");
    assert_eq!(*statuses.last().unwrap(), FrameStatus::Tracking, "{statuses:?}");
}

#[test]
fn a_refused_frame_changes_nothing() {
    let cam = camera();
    let mut odo = Odometry::new(cam, Settings::default()).unwrap();
    let mut twin = Odometry::new(cam, Settings::default()).unwrap();
    for i in 0..16 {
        let (img, _) = render_corridor(&cam, &gt_pose(i), 1.0);
        odo.track(&img, i as f64 * 0.1, None, None).unwrap();
        twin.track(&img, i as f64 * 0.1, None, None).unwrap();
        // Refused frames in between: a repeated timestamp, a wrong size, a bad exposure.
        assert!(odo.track(&img, i as f64 * 0.1, None, None).is_err());
        assert!(odo.track(&Image::from_fn(64, 64, |_, _| 0.0), 100.0 + i as f64, None, None).is_err());
        assert!(odo.track(&img, 100.0 + i as f64, Some(f64::NAN), None).is_err());
        assert_eq!(odo.frame_count(), i + 1);
    }
    let poses = |o: &Odometry| o.trajectory().iter().map(|e| e.pose.map(|p| p.matrix())).collect::<Vec<_>>();
    assert_eq!(poses(&odo), poses(&twin));
}

#[test]
fn map_points_lie_on_the_corridor_walls() {
    let (odo, gts) = run(36, Settings::default());
    // World = frame 0's camera (the first keyframe), up to scale: fit it on the trajectory.
    let traj = odo.trajectory();
    let (mut num, mut den) = (0.0, 0.0);
    for (e, g) in traj.iter().zip(&gts) {
        if let Some(p) = e.pose {
            let (pe, pg) = (p.translation, g.inverse().translation);
            num += pe.dot(&pg);
            den += pe.norm_squared();
        }
    }
    let scale = num / den;
    let cloud = odo.point_cloud(false);
    assert!(cloud.len() > 300, "{} map points", cloud.len());
    // Distance of each (scaled) point to the nearest surface of the corridor.
    let mut dist: Vec<f64> = cloud
        .iter()
        .map(|m| {
            let p = Vector3::new(m.position[0], m.position[1], m.position[2]) * scale;
            [(p.y - 1.5).abs(), (p.y + 2.5).abs(), (p.x + 3.0).abs(), (p.x - 3.0).abs(), (p.z - 40.0).abs()]
                .into_iter()
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    dist.sort_by(|a, b| a.total_cmp(b));
    let q = |f: f64| dist[((dist.len() - 1) as f64 * f) as usize];
    assert!(q(0.5) < 0.05 && q(0.9) < 0.3, "median {:.3} m, 90 % {:.3} m", q(0.5), q(0.9));
    assert!(cloud.iter().all(|m| (0.0..=255.0).contains(&m.intensity)));
}

#[test]
fn the_map_cap_drops_the_oldest_points() {
    let cam = camera();
    let patch = crate::residual::HostPatch::new(Pyramid::new(&render_corridor(&cam, &Se3::identity(), 1.0).0, 1).level(0), 200.0, 150.0, &PATTERN8, &RobustCost::default()).unwrap();
    let mut map = PointMap::new(3);
    let pose = Se3::new(So3::exp(&Vector3::new(0.1, 0.2, -0.1)), Vector3::new(1.0, -2.0, 0.5));
    for k in 0..5 {
        let mut p = WindowPoint::new(k, patch.clone(), 0.5);
        p.host = k;
        map.add(&p, &pose, &cam, 0);
    }
    // Invalid depths are not added.
    map.add(&WindowPoint::new(9, patch.clone(), 0.0), &pose, &cam, 0);
    map.add(&WindowPoint::new(9, patch.clone(), f64::NAN), &pose, &cam, 0);
    assert_eq!(map.iter().map(|m| m.keyframe).collect::<Vec<_>>(), vec![2, 3, 4]);
    // Positions: the host pixel back-projected at depth 1/ρ, mapped to the world.
    let m = map.iter().next().unwrap();
    let back = pose.transform(&Vector3::new(m.position[0], m.position[1], m.position[2]));
    let uv = cam.project(&back).unwrap();
    assert!((uv.x - 200.0).abs() < 1e-9 && (uv.y - 150.0).abs() < 1e-9 && (back.z - 2.0).abs() < 1e-9, "{uv:?} z {}", back.z);
}

#[test]
fn a_map_point_keeps_its_inlier_observers_and_follows_its_host() {
    use crate::map::MapPoint;
    use crate::window::{PointResidual, ResidualState};
    let cam = camera();
    let patch = crate::residual::HostPatch::new(Pyramid::new(&render_corridor(&cam, &Se3::identity(), 1.0).0, 1).level(0), 120.0, 90.0, &PATTERN8, &RobustCost::default()).unwrap();
    let mut p = WindowPoint::new(3, patch, 0.25);
    for (target, state) in [(4, ResidualState::Inlier), (5, ResidualState::Outlier), (6, ResidualState::Inlier), (7, ResidualState::OutOfBounds)] {
        p.residuals.push(PointResidual { target, state, energy: 0.0 });
    }
    let pose = Se3::new(So3::exp(&Vector3::new(0.05, -0.1, 0.2)), Vector3::new(0.5, 0.0, -1.0));
    let mut m = MapPoint::of_window_point(&p, &pose, &cam, 0).unwrap();
    assert_eq!(m.observers().collect::<Vec<_>>(), vec![4, 6], "only the residuals the optimizer used");
    assert_eq!((m.pixel, m.idepth, m.keyframe), ([120.0, 90.0], 0.25, 3));
    // Placed by a later host pose, the point still projects to its host pixel at depth 1/ρ.
    let later = Se3::new(So3::exp(&Vector3::new(0.0, 0.3, 0.0)), Vector3::new(-2.0, 1.0, 0.5));
    m.place(&later.inverse(), &cam);
    let back = later.transform(&Vector3::new(m.position[0], m.position[1], m.position[2]));
    let uv = cam.project(&back).unwrap();
    assert!((uv.x - 120.0).abs() < 1e-9 && (uv.y - 90.0).abs() < 1e-9 && (back.z - 4.0).abs() < 1e-9);
    assert!(MapPoint::of_window_point(&WindowPoint::new(3, p.patch.clone(), -1.0), &pose, &cam, 0).is_none());
    // Nor a point the window pushed down to its inverse-depth floor (an outlier, not a depth).
    assert!(MapPoint::of_window_point(&WindowPoint::new(3, p.patch.clone(), crate::window::MIN_IDEPTH), &pose, &cam, 0).is_none());
}

#[test]
fn a_runaway_pose_is_not_plausible() {
    // The pose a diverged window produced on room seed 221 after four dropped frames: a
    // translation of 1.2e14 map units, with which no later map could compose its poses.
    let rotation = So3::exp(&Vector3::new(0.0, 2.3, 0.0));
    assert!(!mapper::plausible_pose(&Se3::new(rotation, Vector3::new(1.2e14, 0.0, 0.0))));
    assert!(!mapper::plausible_pose(&Se3::new(rotation, Vector3::new(f64::NAN, 0.0, 0.0))));
    assert!(mapper::plausible_pose(&Se3::new(rotation, Vector3::new(350.0, -2.0, 1e4))));
}

/// RMS position error of `poses` (camera-to-world) against the ground truth from frame
/// `first` on, after the best scale (the corridor's world frame is frame 0's).
fn scaled_position_rmse(poses: &[Se3], gts: &[Se3], first: usize) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for i in first..poses.len() {
        let e = (poses[0].inverse() * poses[i]).translation;
        let g = (gts[0] * gts[i].inverse()).translation;
        num += e.dot(&g);
        den += e.norm_squared();
    }
    let scale = num / den;
    let sq: f64 = (first..poses.len())
        .map(|i| ((poses[0].inverse() * poses[i]).translation * scale - (gts[0] * gts[i].inverse()).translation).norm_squared())
        .sum();
    (sq / (poses.len() - first) as f64).sqrt()
}

#[test]
fn global_refinement_lowers_the_energy_and_keeps_the_trajectory() {
    let (mut plain, _) = run(8, Settings::default());
    assert!(matches!(plain.refinement(), Err(Error::State(_))), "refinement without kept images must be refused");

    let (mut odo, gts) = run(40, Settings { keep_keyframe_images: true, ..Settings::default() });
    let first = odo.initialized_at().expect("initialized");
    let online: Vec<Se3> = odo.trajectory().iter().map(|e| e.pose.expect("pose")).collect();
    let mut refinement = odo.refinement().unwrap();
    let (keyframes, points) = refinement.size();
    assert_eq!(keyframes, odo.keyframes().len(), "every keyframe is a variable");
    assert!(keyframes > 8 && points > 1000, "{keyframes} keyframes, {points} points");
    let mut last = f64::INFINITY;
    let mut lowest = refinement.photometric_energy();
    for _ in 0..12 {
        let it = refinement.step().unwrap();
        assert!(it.energy_after <= it.energy_before, "iteration {}: energy rose {} → {}", it.iteration, it.energy_before, it.energy_after);
        assert!(it.energy_before <= last * (1.0 + 1e-9));
        last = it.energy_after;
        lowest = lowest.min(refinement.photometric_energy());
        if it.done {
            break;
        }
    }
    let summary = refinement.finish();
    assert!(summary.final_photometric_energy <= summary.initial_photometric_energy);
    // The refinement answers with the lowest photometric state it passed through.
    assert!(summary.final_photometric_energy <= lowest * (1.0 + 1e-12), "{} vs lowest {lowest}", summary.final_photometric_energy);
    assert!((refinement.photometric_energy() - summary.final_photometric_energy).abs() <= 1e-9 * lowest);
    assert!(summary.final_photometric_energy < 0.999 * summary.initial_photometric_energy, "{summary:?}");
    let refined: Vec<Se3> = refinement.trajectory().iter().map(|e| e.pose.expect("pose")).collect();
    assert_eq!(refined.len(), online.len());
    let (e_online, e_refined) = (scaled_position_rmse(&online, &gts, first), scaled_position_rmse(&refined, &gts, first));
    eprintln!("refinement: {summary:?}; position RMSE online {e_online:.5} m, refined {e_refined:.5} m");
    assert!(e_refined <= e_online * 1.05 + 1e-4, "refined {e_refined} m vs online {e_online} m");
    assert!(refinement.points().len() >= points);
}

/// The corridor with frame 6 replaced by noise: the initializer fails on it and starts again
/// after it, so the map's first keyframe comes after frames 0-5, which the first attempt had.
fn run_with_noise_frame(frames: usize, settings: Settings) -> (Odometry, Vec<Se3>) {
    let cam = camera();
    let mut odo = Odometry::new(cam, settings).unwrap();
    let gts: Vec<Se3> = (0..frames).map(gt_pose).collect();
    let mut rng = crate::testing::TestRng::new(7);
    for (i, gt) in gts.iter().enumerate() {
        let (mut img, _) = render_corridor(&cam, gt, 1.0);
        if i == 6 {
            img.data.iter_mut().for_each(|v| *v = rng.range(0.0, 255.0) as f32);
        }
        odo.track(&img, i as f64 * 0.1, None, None).unwrap();
    }
    (odo, gts)
}

/// Position errors of the frames before `first` (None: no pose), in the map frame of `first`
/// scaled to the ground truth by the frames from `first` on.
fn premap_position_errors(odo: &Odometry, gts: &[Se3], first: usize) -> Vec<Option<f64>> {
    let traj = odo.trajectory();
    let poses: Vec<Option<Se3>> = traj.iter().map(|e| e.pose).collect();
    let p0 = poses[first].expect("the first keyframe has a pose");
    let (mut num, mut den) = (0.0, 0.0);
    for i in first..poses.len() {
        let Some(p) = poses[i] else { continue };
        let e = (p.inverse() * p0).translation;
        let g = (gts[i] * gts[first].inverse()).translation;
        num += e.dot(&g);
        den += e.norm_squared();
    }
    let scale = num / den;
    (0..first)
        .map(|i| poses[i].map(|p| ((p.inverse() * p0).translation * scale - (gts[i] * gts[first].inverse()).translation).norm()))
        .collect()
}

#[test]
fn frames_before_the_map_are_tracked_on_it() {
    // The noise frame's RMSE (about 22) fails the attempt.
    let settings = Settings { init_max_rmse: 15.0, ..Settings::default() };
    let (odo, gts) = run_with_noise_frame(24, settings.clone());
    let traj = odo.trajectory();
    let first = traj.iter().position(|e| e.is_keyframe).expect("a map");
    assert!(first > 6, "the noise frame should restart the initializer (first keyframe {first})");
    let errors = premap_position_errors(&odo, &gts, first);
    for (i, e) in errors.iter().enumerate().filter(|(i, _)| *i != 6) {
        let e = e.unwrap_or_else(|| panic!("frame {i} before the map has no pose"));
        assert!(e < 0.05, "frame {i}: position error {e:.3} m");
    }
    // Without it, those frames keep no pose or one far off (the test can fail).
    let off = Settings { premap_retrack_frames: 0, ..settings };
    let (odo, gts) = run_with_noise_frame(24, off);
    let errors = premap_position_errors(&odo, &gts, first);
    assert!(errors.iter().any(|e| e.is_none_or(|e| e >= 0.05)), "{errors:?}");
}
