//! One kernel of the tracker, run `ITERS` times on a fixed synthetic scene, single-threaded:
//! what `benchmarks/instruction_counts.sh` counts instructions of under callgrind. On a shared,
//! noisy machine, instruction counts are exactly repeatable where wall time varies by ±30 %, so
//! they are how a kernel's change is judged (then checked in `benchmarks/bench_speed.py`).
//!
//! ```text
//! ITERS=5 cargo run --release -p ddso-core --example stage_instructions --features testing -- linearize
//! ```
//! Stages: `linearize`, `reduce`, `energies` (the 7-keyframe test window, 104×80), `track` (one
//! coarse-to-fine alignment, 320×240 corridor), `trace` (3000 candidates' epipolar searches).

use ddso_core::camera::PinholeCamera;
use ddso_core::geometry::{Se3, So3};
use ddso_core::image::Pyramid;
use ddso_core::points::{ImmaturePoint, TraceProjection, TraceSettings};
use ddso_core::residual::{AffineBrightness, BrightnessTransfer, RobustCost};
use ddso_core::select::{select_pixels, SelectionSettings};
use ddso_core::settings::Settings;
use ddso_core::testing::{corridor_window_with, render_corridor};
use ddso_core::track::{DepthSample, FrameTracker, TrackingReference};
use ddso_core::window::hessian::{linearize, residual_energies};
use ddso_core::window::schur::reduce;
use ddso_core::window::WindowOptions;
use nalgebra::Vector3;
use std::hint::black_box;

fn main() {
    let iters: usize = std::env::var("ITERS").ok().and_then(|v| v.parse().ok()).unwrap_or(10);
    let stage = std::env::args().nth(1).unwrap_or_else(|| "linearize".into());
    let start: std::time::Instant;
    match stage.as_str() {
        "linearize" | "reduce" | "energies" => {
            let cam = PinholeCamera::new(75.0, 75.0, 51.5, 39.5, 104, 80).unwrap();
            let scene = corridor_window_with(cam, 7, 290, 0.05, 0.3, 0.02, 1);
            let options = WindowOptions { parallel: false, ..WindowOptions::default() };
            let lin = linearize(&scene.window, &options);
            start = std::time::Instant::now();
            for _ in 0..iters {
                match stage.as_str() {
                    "reduce" => drop(black_box(reduce(&lin, 1e-4, false))),
                    "energies" => drop(black_box(residual_energies(&scene.window, &options))),
                    _ => drop(black_box(linearize(&scene.window, &options))),
                }
            }
        }
        "track" | "trace" => {
            let cam = PinholeCamera::new(300.0, 300.0, 159.5, 119.5, 320, 240).unwrap();
            let (img, depth) = render_corridor(&cam, &Se3::identity(), 1.0);
            let host = Pyramid::new(&img, 4);
            let t_wc = Se3::new(So3::exp(&Vector3::new(0.0, 0.02, 0.0)), Vector3::new(0.05, 0.0, 0.1));
            let target = Pyramid::new(&render_corridor(&cam, &t_wc.inverse(), 1.0).0, 4);
            let cost = RobustCost::default();
            if stage == "track" {
                let sel = select_pixels(&host, 0, 4000, SelectionSettings::default(), 1);
                let samples: Vec<DepthSample> =
                    sel.iter().map(|p| DepthSample { u: p.x as f64, v: p.y as f64, idepth: 1.0 / depth[p.y * cam.width + p.x], weight: 1.0 }).collect();
                let reference = TrackingReference::new(&host, &cam, &samples, AffineBrightness::default(), 1.0, &cost).unwrap();
                let settings = Settings { threads: 1, ..Settings::default() };
                let tracker = FrameTracker::new(&settings, reference);
                start = std::time::Instant::now();
                for _ in 0..iters {
                    black_box(tracker.align(&target, &Se3::identity(), AffineBrightness::default(), 1.0, &[f64::INFINITY; 5]));
                }
            } else {
                let sel = select_pixels(&host, 0, 3000, SelectionSettings::default(), 1);
                let points: Vec<ImmaturePoint> = sel.iter().filter_map(|p| ImmaturePoint::new(0, host.level(0), p.x as f64, p.y as f64, p.kind, &cost)).collect();
                let pair = TraceProjection::new(&t_wc.inverse(), &cam);
                let transfer = BrightnessTransfer::new(AffineBrightness::default(), 1.0, AffineBrightness::default(), 1.0);
                let settings = TraceSettings::default();
                start = std::time::Instant::now();
                for _ in 0..iters {
                    for p in &points {
                        let mut q = p.clone();
                        black_box(q.trace(target.level(0), &pair, &transfer, &cost, &settings));
                    }
                }
            }
        }
        other => {
            eprintln!("unknown stage {other}: linearize, reduce, energies, track or trace");
            std::process::exit(2);
        }
    }
    println!("{stage}: {:.3} ms per iteration (wall, setup excluded)", start.elapsed().as_secs_f64() * 1e3 / iters.max(1) as f64);
}
