//! Test and benchmark support: a deterministic random number generator and a ray-traced
//! textured corridor with exact depth. Compiled for the unit tests and with the `testing`
//! feature (the benchmark examples); not part of the stable API.

use nalgebra::Vector3;

/// Deterministic pseudo-random numbers for tests (no dependency on a rand crate).
pub struct TestRng(u64);
impl TestRng {
    pub fn new(seed: u64) -> Self {
        TestRng(seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407))
    }
    pub fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64) / ((1u64 << 53) as f64)
    }
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
    pub fn vec3(&mut self, scale: f64) -> Vector3<f64> {
        Vector3::new(self.range(-scale, scale), self.range(-scale, scale), self.range(-scale, scale))
    }
}

use crate::camera::PinholeCamera;
use crate::geometry::Se3;
use crate::image::Image;

/// A textured plane `n·x = d` of a test scene, with two in-plane axes for texture coordinates.
struct Plane {
    normal: Vector3<f64>,
    d: f64,
    axis_s: Vector3<f64>,
    axis_t: Vector3<f64>,
    phase: f64,
}

/// Smooth multi-scale texture (intensity about 30..200) at plane coordinates (s, t) in metres.
fn texture(s: f64, t: f64, phase: f64) -> f64 {
    let mut v = 115.0;
    let terms = [(1.3, 0.7, 30.0), (3.1, 2.3, 22.0), (6.7, 5.1, 16.0), (11.0, 13.0, 10.0)];
    for (k, &(fs, ft, a)) in terms.iter().enumerate() {
        let p = phase + k as f64 * 1.7;
        v += a * (fs * s + p).sin() * (ft * t - 0.5 * p).cos();
    }
    v + 12.0 * ((2.0 * s + 0.8 * t + phase).sin() * 4.0).tanh()
}

/// A corridor along +z: floor at y = 1.5, ceiling at y = −2.5, walls at x = ±3, an end wall at
/// z = 40. Camera coordinates: x right, y down, z forward.
fn corridor() -> Vec<Plane> {
    let x = Vector3::x();
    let y = Vector3::y();
    let z = Vector3::z();
    vec![
        Plane { normal: y, d: 1.5, axis_s: x, axis_t: z, phase: 0.0 },
        Plane { normal: y, d: -2.5, axis_s: x, axis_t: z, phase: 1.0 },
        Plane { normal: x, d: -3.0, axis_s: z, axis_t: y, phase: 2.0 },
        Plane { normal: x, d: 3.0, axis_s: z, axis_t: y, phase: 3.0 },
        Plane { normal: z, d: 40.0, axis_s: x, axis_t: y, phase: 4.0 },
    ]
}

/// Ray-trace the corridor seen from a camera with world-to-camera pose `t_cw`, 3×3
/// supersampled. Returns the image (scaled by `gain`, clamped to 0..255) and the z-depth map.
///
/// Most odometry tests replay the same corridor frames, and the ray tracing (about ten sines per
/// ray) was nine tenths of the slowest tests' time: frames are remembered per process, keyed by the
/// exact camera, pose and gain, so each is traced once. A remembered frame is bit-identical to a
/// fresh one.
pub fn render_corridor(cam: &PinholeCamera, t_cw: &Se3, gain: f64) -> (Image, Vec<f64>) {
    let frame = remembered_frame(cam, t_cw, gain);
    (frame.0.clone(), frame.1.clone())
}

type CorridorFrame = Arc<(Image, Vec<f64>)>;
type FrameSlot = Arc<std::sync::OnceLock<CorridorFrame>>;

/// At most this many frames are remembered (≈ 1.6 MB each at the tests' 416×320); later ones
/// are traced every time.
const REMEMBERED_FRAMES: usize = 256;

fn remembered_frame(cam: &PinholeCamera, t_cw: &Se3, gain: f64) -> CorridorFrame {
    use std::collections::HashMap;
    use std::sync::{Mutex, OnceLock};
    static FRAMES: OnceLock<Mutex<HashMap<Vec<u64>, FrameSlot>>> = OnceLock::new();
    let m = t_cw.matrix();
    let key: Vec<u64> = [cam.fx, cam.fy, cam.cx, cam.cy, cam.width as f64, cam.height as f64, gain]
        .into_iter()
        .chain(m.iter().copied())
        .map(f64::to_bits)
        .collect();
    let slot = {
        let mut frames = FRAMES.get_or_init(Default::default).lock().unwrap_or_else(|e| e.into_inner());
        match frames.get(&key) {
            Some(slot) => slot.clone(),
            None if frames.len() < REMEMBERED_FRAMES => frames.entry(key).or_default().clone(),
            None => return Arc::new(trace_corridor(cam, t_cw, gain)),
        }
    };
    // Traced outside the lock: another thread asking for the same frame waits for this one.
    slot.get_or_init(|| Arc::new(trace_corridor(cam, t_cw, gain))).clone()
}

fn trace_corridor(cam: &PinholeCamera, t_cw: &Se3, gain: f64) -> (Image, Vec<f64>) {
    use rayon::prelude::*;
    let planes = corridor();
    let t_wc = t_cw.inverse();
    let r = t_wc.rotation.matrix();
    let o = t_wc.translation;
    let (w, h) = (cam.width, cam.height);
    // Depth of the nearest plane along the ray through (u, v) and its texture: only the nearest
    // plane's texture is evaluated (it is the costly part).
    let trace = |u: f64, v: f64| -> (f64, f64) {
        let ray_c = cam.ray(u, v);
        let dir = r * ray_c;
        let mut best: (f64, Option<&Plane>) = (f64::INFINITY, None);
        for p in &planes {
            let denom = p.normal.dot(&dir);
            if denom.abs() < 1e-12 {
                continue;
            }
            let lambda = (p.d - p.normal.dot(&o)) / denom;
            if lambda > 1e-6 && lambda < best.0 {
                best = (lambda, Some(p));
            }
        }
        let value = best.1.map_or(0.0, |p| {
            let x = o + dir * best.0;
            texture(p.axis_s.dot(&x), p.axis_t.dot(&x), p.phase)
        });
        (best.0, value)
    };
    let mut data = vec![0.0f32; w * h];
    let mut depth = vec![0.0f64; w * h];
    data.par_chunks_mut(w).zip(depth.par_chunks_mut(w)).enumerate().for_each(|(y, (row, depth_row))| {
        for x in 0..w {
            let mut acc = 0.0;
            for sy in [-1.0 / 3.0, 0.0, 1.0 / 3.0] {
                for sx in [-1.0 / 3.0, 0.0, 1.0 / 3.0] {
                    let (lambda, value) = trace(x as f64 + sx, y as f64 + sy);
                    acc += value;
                    if sx == 0.0 && sy == 0.0 {
                        depth_row[x] = lambda; // ray has z = 1: λ is the z-depth
                    }
                }
            }
            row[x] = ((acc / 9.0) * gain).clamp(0.0, 255.0) as f32;
        }
    });
    (Image { width: w, height: h, data }, depth)
}

// --- windows for the optimizer's tests and benchmarks ---

use std::sync::Arc;

use crate::geometry::So3;
use crate::image::Pyramid;
use crate::residual::{evaluate_patch, AffineBrightness, BrightnessTransfer, HostPatch, PairGeometry, RobustCost, PATTERN8};
use crate::select::{select_pixels, SelectionSettings};
use crate::window::{Keyframe, PointResidual, ResidualState, Window, WindowPoint};

fn window_camera() -> PinholeCamera {
    PinholeCamera::new(300.0, 300.0, 207.5, 159.5, 416, 320).unwrap()
}

/// World-to-camera pose of keyframe i on a gently turning forward path.
fn gt_pose(i: usize) -> Se3 {
    let i = i as f64;
    let t_wc = Se3::new(So3::exp(&Vector3::new(0.0, (0.8 * i).to_radians(), 0.0)), Vector3::new(0.03 * i, -0.01 * i, 0.35 * i));
    t_wc.inverse()
}

/// A window rendered from the corridor, with its ground-truth poses.
pub struct Scene {
    pub window: Window,
    pub gt: Vec<Se3>,
}

/// A window of `n` keyframes with `per_frame` points each; depths multiplied by
/// `1 + depth_noise·u` (u uniform in [−1, 1]), poses after the first perturbed by
/// `rot_deg` degrees and `trans_frac` of their translation.
pub fn corridor_window(n: usize, per_frame: usize, depth_noise: f64, rot_deg: f64, trans_frac: f64, seed: u64) -> Scene {
    corridor_window_with(window_camera(), n, per_frame, depth_noise, rot_deg, trans_frac, seed)
}

/// [`corridor_window`] seen through another camera (e.g. at KITTI's size, for benchmarks).
pub fn corridor_window_with(cam: PinholeCamera, n: usize, per_frame: usize, depth_noise: f64, rot_deg: f64, trans_frac: f64, seed: u64) -> Scene {
    let cost = RobustCost::default();
    let mut rng = TestRng::new(seed);
    let mut window = Window::new(cam);
    let mut depths = Vec::new();
    let gt: Vec<Se3> = (0..n).map(gt_pose).collect();
    for (i, pose) in gt.iter().enumerate() {
        let (img, depth) = render_corridor(&cam, pose, 1.0);
        let pyr = Arc::new(Pyramid::new(&img, 5));
        let mut est = *pose;
        if i > 0 {
            let axis = rng.vec3(1.0).normalize();
            let dir = rng.vec3(1.0).normalize();
            let t_wc = pose.inverse();
            let moved = Se3::new(So3::exp(&(axis * rot_deg.to_radians())) * t_wc.rotation, t_wc.translation + dir * (trans_frac * t_wc.translation.norm()));
            est = moved.inverse();
        }
        let mut kf = Keyframe::new(i, i, i as f64 * 0.1, pyr, 1.0, est, AffineBrightness::default());
        kf.pose_fej = est;
        kf.anchored = i == 0;
        window.keyframes.push(kf);
        depths.push(depth);
    }
    for h in 0..n {
        let pyr = window.keyframes[h].pyramid.clone();
        let sel = select_pixels(&pyr, 0, per_frame, SelectionSettings::default(), h as u64);
        for p in sel {
            let d = depths[h][p.y * cam.width + p.x];
            let Some(patch) = HostPatch::new(pyr.level(0), p.x as f64, p.y as f64, &PATTERN8, &cost) else { continue };
            let noisy = d * (1.0 + depth_noise * rng.range(-1.0, 1.0));
            let mut point = WindowPoint::new(h, patch, 1.0 / noisy);
            for t in 0..n {
                if t == h {
                    continue;
                }
                // Visible in the target with the true geometry.
                let rel = gt[t] * gt[h].inverse();
                let geom = PairGeometry::new(&rel, &cam);
                let ok = evaluate_patch::<_, false>(&geom, window.keyframes[t].pyramid.level(0), &point.patch, 1.0 / d, &BrightnessTransfer::identity(), 4.0).is_ok();
                if ok {
                    point.residuals.push(PointResidual { target: t, state: ResidualState::Inlier, energy: 0.0 });
                }
            }
            if !point.residuals.is_empty() {
                window.points.push(point);
            }
        }
    }
    Scene { window, gt }
}

