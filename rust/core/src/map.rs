//! The point cloud: points that left the window well constrained, in world coordinates.

use std::collections::VecDeque;

use crate::camera::PinholeCamera;
use crate::geometry::Se3;
use crate::window::WindowPoint;

/// One map point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapPoint {
    pub position: [f64; 3],
    /// Host intensity at the pattern centre (0..255).
    pub intensity: f32,
    /// Host keyframe id.
    pub keyframe: usize,
    /// Map segment (a new one starts at each reinitialization).
    pub segment: usize,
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

    /// World position of a window point whose host has world-to-camera pose `t_hw`.
    pub fn world_position(point: &WindowPoint, t_hw: &Se3, camera: &PinholeCamera) -> [f64; 3] {
        let p_h = camera.ray(point.patch.u, point.patch.v) / point.idepth;
        let p = t_hw.inverse().transform(&p_h);
        [p.x, p.y, p.z]
    }

    /// Add a marginalized point.
    pub fn add(&mut self, point: &WindowPoint, t_hw: &Se3, camera: &PinholeCamera, segment: usize) {
        if !(point.idepth > 0.0 && point.idepth.is_finite()) {
            return;
        }
        let centre = point.patch.offsets[..point.patch.len].iter().position(|o| *o == [0.0, 0.0]).unwrap_or(0);
        self.points.push_back(MapPoint {
            position: Self::world_position(point, t_hw, camera),
            intensity: point.patch.intensity[centre] as f32,
            keyframe: point.host,
            segment,
        });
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
