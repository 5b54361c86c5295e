//! End-to-end tests of the odometry on the rendered test corridor.

use nalgebra::Vector3;

use super::*;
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
    // Poses tracked before the blackout are kept.
    let traj = odo.trajectory();
    assert!(traj[10].pose.is_some() && traj[17].pose.is_some());
    assert!(traj[30].segment > traj[10].segment);
}
