//! Benchmark of the window optimizer: milliseconds per optimization (6 Gauss-Newton iterations)
//! and per keyframe marginalization, dense vs. sparse reduced solves, 1 vs. 2 threads, for the
//! 7-keyframe sliding window (2000 points) and a 30-keyframe window; first the costs of one
//! linearization, one energy pass and one Schur reduction of the 7-keyframe window.
//!
//! ```text
//! cargo run --release -p ddso-core --example bench_window --features testing
//! ```

use std::time::Instant;

use ddso_core::testing::corridor_window;
use ddso_core::window::hessian::{linearize, residual_energies};
use ddso_core::window::marginalize::marginalize_keyframe;
use ddso_core::window::schur::reduce;
use ddso_core::window::solve::{ReducedSolver, SolverChoice};
use ddso_core::window::{optimize, Window, WindowOptions};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn time_optimize(window: &Window, solver: SolverChoice, threads: usize, repeats: usize) -> (f64, usize, f64) {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    let options = WindowOptions { iterations: 6, parallel: threads > 1, solver, sparse_min_frames: 0, ..WindowOptions::default() };
    let mut times = Vec::new();
    let mut iterations = 0;
    let mut rmse = 0.0;
    for _ in 0..repeats {
        let mut w = window.clone();
        let mut s = ReducedSolver::new(solver, 0);
        let t0 = Instant::now();
        let report = pool.install(|| optimize(&mut w, &options, &mut s).unwrap());
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        iterations = report.iterations;
        rmse = report.rmse;
    }
    (median(times), iterations, rmse)
}

fn time_marginalization(window: &Window, threads: usize, repeats: usize) -> f64 {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    let options = WindowOptions { parallel: threads > 1, ..WindowOptions::default() };
    let mut times = Vec::new();
    for _ in 0..repeats {
        let mut w = window.clone();
        for p in &mut w.points {
            p.idepth_hessian = 1e9;
        }
        let id = w.keyframes[0].id;
        let t0 = Instant::now();
        pool.install(|| marginalize_keyframe(&mut w, id, &options, 50.0));
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    median(times)
}

/// Milliseconds of one linearization (residuals, Jacobians, accumulation), one energy-only pass
/// and one Schur reduction of the 7-keyframe window, single-threaded: the window's inner costs.
fn stage_times(window: &Window, repeats: usize) {
    let options = WindowOptions { parallel: false, ..WindowOptions::default() };
    let time = |f: &dyn Fn()| {
        median(
            (0..repeats)
                .map(|_| {
                    let t0 = Instant::now();
                    f();
                    t0.elapsed().as_secs_f64() * 1e3
                })
                .collect(),
        )
    };
    let lin = linearize(window, &options);
    let lin_ms = time(&|| drop(linearize(window, &options)));
    let energy_ms = time(&|| drop(residual_energies(window, &options)));
    let reduce_ms = time(&|| drop(reduce(&lin, 1e-4, false)));
    println!("| linearization | {lin_ms:.2} ms ({:.1} ns per residual pixel) |", lin_ms * 1e6 / lin.pixels as f64);
    println!("| energies only | {energy_ms:.2} ms |");
    println!("| Schur reduction | {reduce_ms:.2} ms |");
    println!();
}

fn main() {
    {
        let scene = corridor_window(7, 290, 0.05, 0.3, 0.02, 1);
        println!("| 7-keyframe window, one thread | |");
        println!("|---|---|");
        stage_times(&scene.window, 15);
    }
    println!("| window | points | residuals | solver | threads | ms / optimization | iterations | final RMSE | ms / marginalization |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for (keyframes, per_frame, repeats) in [(7usize, 290usize, 5usize), (30, 70, 3)] {
        let scene = corridor_window(keyframes, per_frame, 0.05, 0.3, 0.02, 1);
        let w = &scene.window;
        let residuals: usize = w.points.iter().map(|p| p.residuals.len()).sum();
        for solver in [SolverChoice::Dense, SolverChoice::Sparse] {
            for threads in [1, 2] {
                let (ms, it, rmse) = time_optimize(w, solver, threads, repeats);
                let marg = time_marginalization(w, threads, repeats);
                println!(
                    "| {keyframes} keyframes | {} | {residuals} | {:?} | {threads} | {ms:.1} | {it} | {rmse:.2} | {marg:.1} |",
                    w.points.len(),
                    solver
                );
            }
        }
    }
}
