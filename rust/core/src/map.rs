//! The point cloud: points that left the window well constrained, in world coordinates.

use std::collections::VecDeque;

use crate::camera::PinholeCamera;
use crate::geometry::Se3;
use crate::window::{ResidualState, WindowPoint, MIN_IDEPTH};

/// Most keyframes besides the host a map point records as observers (the window holds at most
/// a handful of keyframes, so this is never the limit with DSO's settings).
pub const MAX_OBSERVERS: usize = 8;

/// One map point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapPoint {
    /// World position, from the host keyframe's latest pose when the map is read.
    pub position: [f64; 3],
    /// Host intensity at the pattern centre (0..255).
    pub intensity: f32,
    /// Host keyframe id.
    pub keyframe: usize,
    /// Map segment (a new one starts at each reinitialization).
    pub segment: usize,
    /// Host pixel (level 0; pixel centres at integer coordinates) …
    pub pixel: [f64; 2],
    /// … and its inverse depth in the host camera.
    pub idepth: f64,
    observers: [u32; MAX_OBSERVERS],
    observer_count: u8,
}

impl MapPoint {
    /// The map point of a window point whose host has world-to-camera pose `t_hw`, or `None`
    /// when its inverse depth is not finite or lies at the window's floor.
    pub fn of_window_point(point: &WindowPoint, t_hw: &Se3, camera: &PinholeCamera, segment: usize) -> Option<Self> {
        // A point the optimization pushed down to the floor (each step may quarter an inverse
        // depth, so it fell for several) wanted to go behind infinity: an outlier whose depth
        // is no measurement. In the map it would sit a million scene units out (5 of 32,835
        // map points on the loop tests' orbit, first 200 frames) and ruin every bounding box
        // and similarity fit of the cloud.
        if !(point.idepth > 10.0 * MIN_IDEPTH && point.idepth.is_finite()) {
            return None;
        }
        let centre = point.patch.offsets[..point.patch.len].iter().position(|o| *o == [0.0, 0.0]).unwrap_or(0);
        let mut m = MapPoint {
            position: [0.0; 3],
            intensity: point.patch.intensity[centre] as f32,
            keyframe: point.host,
            segment,
            pixel: [point.patch.u, point.patch.v],
            idepth: point.idepth,
            observers: [0; MAX_OBSERVERS],
            observer_count: 0,
        };
        // The keyframes whose residual on the point the last optimization used.
        for r in point.residuals.iter().filter(|r| r.state == ResidualState::Inlier) {
            if (m.observer_count as usize) < MAX_OBSERVERS && r.target != point.host {
                m.observers[m.observer_count as usize] = r.target as u32;
                m.observer_count += 1;
            }
        }
        m.place(&t_hw.inverse(), camera);
        Some(m)
    }

    /// Keyframe ids (other than the host) in which the point was an inlier when it left the
    /// window: its photometric track.
    pub fn observers(&self) -> impl Iterator<Item = usize> + '_ {
        self.observers[..self.observer_count as usize].iter().map(|&k| k as usize)
    }

    /// Recompute the world position for the host's camera-to-world pose `t_wh`.
    pub fn place(&mut self, t_wh: &Se3, camera: &PinholeCamera) {
        let p = t_wh.transform(&(camera.ray(self.pixel[0], self.pixel[1]) / self.idepth));
        self.position = [p.x, p.y, p.z];
    }
}

/// The map, optionally capped (oldest points dropped first).
#[derive(Debug, Clone, Default)]
pub struct PointMap {
    points: VecDeque<MapPoint>,
    /// Most points kept (0 = no limit).
    pub max_points: usize,
}

impl PointMap {
    pub fn new(max_points: usize) -> Self {
        PointMap { points: VecDeque::new(), max_points }
    }

    /// Add a marginalized point (skipped when its inverse depth is not positive and finite).
    pub fn add(&mut self, point: &WindowPoint, t_hw: &Se3, camera: &PinholeCamera, segment: usize) {
        let Some(m) = MapPoint::of_window_point(point, t_hw, camera, segment) else {
            return;
        };
        self.points.push_back(m);
        if self.max_points > 0 {
            while self.points.len() > self.max_points {
                self.points.pop_front();
            }
        }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub fn iter(&self) -> impl Iterator<Item = &MapPoint> {
        self.points.iter()
    }

    pub fn clear(&mut self) {
        self.points.clear();
    }
}
