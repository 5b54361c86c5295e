//! Loop closure: recognizing a revisited place and bending the trajectory to meet it.
//!
//! The sliding window forgets: after a loop its estimate of a place differs from the first one by
//! the drift accumulated in between (in pose and, monocular, in scale). Each keyframe leaving
//! the window is described by its map points ([`descriptor`]) and kept in a [`place`] database;
//! earlier keyframes that share its words are checked by matching, a 3D–3D Sim(3) RANSAC and a
//! photometric test ([`verify`]). An accepted loop adds one constraint to a Sim(3)
//! [`pose_graph`] over the segment's keyframes, which is solved with faer's sparse Cholesky.
//!
//! The window itself is not moved (its marginalization prior is linearized at its own
//! estimates): every keyframe gets a *correction* `W_k` — a similarity from the window's
//! frame to the corrected world — that the trajectory, the keyframes and the point cloud are
//! reported through. Keyframes still in the window, and those made later, share the correction
//! of the keyframe that closed the loop, so the odometry continues from the corrected place.

pub mod align;
pub mod descriptor;
pub mod place;
pub mod pose_graph;
pub mod verify;

use crate::camera::PinholeCamera;
use crate::error::Result;
use crate::geometry::{Matrix7, Se3, Sim3};
pub use place::{view_shift, Place, PlaceDatabase};
pub use pose_graph::{PoseGraph, PoseGraphOptions, PoseGraphReport};
pub use verify::{verify, Refusal, VerifiedLoop, VerifyOptions};

/// Places on each side in time a new keyframe is compared with, to tell whether it shows
/// anything new.
const NEIGHBOUR_PLACES: usize = 2;

/// A loop as reported to the user.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopEvent {
    /// The keyframe that closed the loop and the earlier one it revisits.
    pub query: usize,
    pub candidate: usize,
    /// The input frames those keyframes were made from (filled in by the odometry).
    pub query_frame: usize,
    pub candidate_frame: usize,
    pub inliers: usize,
    pub photometric_ratio: f64,
    /// Scale of the candidate's map relative to the query's (`S_qc`'s scale).
    pub scale: f64,
    /// The measured similarity `S_qc` (candidate camera → query camera, window units).
    pub s_qc: Sim3,
    /// Pose graph cost before and after the correction.
    pub cost_before: f64,
    pub cost_after: f64,
}

/// Place recognition and the accepted loops of the current map segment.
#[derive(Debug, Clone)]
pub struct LoopCloser {
    pub database: PlaceDatabase,
    pub loops: Vec<LoopEvent>,
    verified: Vec<VerifiedLoop>,
    pub options: VerifyOptions,
    /// Candidates must be at least this many keyframes older than the query.
    pub min_gap: usize,
    /// Candidates verified per query.
    pub shortlist: usize,
    /// Candidates that passed the shortlist but failed verification, or whose correction the
    /// pose graph refused.
    pub refused: usize,
    /// A keyframe becomes a place only if its view moved at least this far from those of the
    /// places nearest it in time ([`view_shift`], a fraction of the image diagonal).
    pub min_place_shift: f64,
    /// The places' keyframe poses (world to camera) by keyframe id.
    place_poses: std::collections::BTreeMap<usize, Se3>,
    /// Every keyframe of the segment handed over, places or not: the pose graph's nodes.
    pub keyframes: Vec<usize>,
    /// After a loop is closed (verified and kept by the pose graph), the places of this many
    /// keyframes that follow are not looked up: they see the same revisit, whose correction was
    /// just made (each further loop there cost a verification and a pose-graph solve for little
    /// change). They still join the database, as candidates for later revisits.
    pub rest_after_loop: usize,
    /// Places added since the last loop was closed.
    since_loop: usize,
}

impl LoopCloser {
    pub fn new(min_gap: usize, min_inliers: usize) -> Self {
        LoopCloser {
            database: PlaceDatabase::default(),
            loops: Vec::new(),
            verified: Vec::new(),
            options: VerifyOptions { min_inliers, ..VerifyOptions::default() },
            min_gap,
            shortlist: 2,
            refused: 0,
            min_place_shift: 0.0,
            place_poses: Default::default(),
            keyframes: Vec::new(),
            rest_after_loop: 2,
            since_loop: usize::MAX / 2,
        }
    }

    /// The loop closer the settings ask for.
    pub fn from_settings(settings: &crate::settings::Settings) -> Self {
        LoopCloser { min_place_shift: settings.loop_place_min_shift, ..Self::new(settings.loop_min_keyframe_gap, settings.loop_min_inliers) }
    }

    /// Whether keyframe `id` with pose `t_kw` and these points (level-0 pixel, inverse depth)
    /// shows enough that the places nearest in time do not, to be described and looked up.
    pub fn is_new_place(&self, id: usize, t_kw: &Se3, points: &[([f64; 2], f64)], camera: &PinholeCamera) -> bool {
        if self.min_place_shift <= 0.0 {
            return true;
        }
        let inverse = t_kw.inverse();
        // Keyframes leave the window out of order: the nearest places may be on either side.
        let before = self.place_poses.range(..id).rev().take(NEIGHBOUR_PLACES);
        let after = self.place_poses.range(id + 1..).take(NEIGHBOUR_PLACES);
        let shift = before.chain(after).map(|(_, p)| view_shift(points, camera, &(*p * inverse), 4)).fold(f64::INFINITY, f64::min);
        if crate::diagnostics::enabled() {
            eprintln!("place shift {shift:.4}, {} points", points.len());
        }
        shift >= self.min_place_shift
    }

    /// Forget the segment's places and loops (a new map starts).
    pub fn clear(&mut self) {
        self.database = PlaceDatabase::default();
        self.verified.clear();
        self.place_poses.clear();
        self.keyframes.clear();
        self.since_loop = usize::MAX / 2;
    }

    /// Add a keyframe's place (its pose `t_kw`) and look for an earlier one it revisits.
    pub fn add(&mut self, place: Place, t_kw: &Se3, camera: &PinholeCamera) -> Option<VerifiedLoop> {
        self.place_poses.insert(place.keyframe, *t_kw);
        let mut found = None;
        self.since_loop += 1;
        if place.features.len() >= self.options.min_inliers && self.since_loop > self.rest_after_loop {
            let ranked = self.database.shortlist(&place, self.min_gap, self.shortlist);
            // Only candidates about as similar as the best one are worth the geometric check.
            let best = ranked.first().map_or(0.0, |r| r.1);
            for (slot, score) in ranked.into_iter().filter(|r| r.1 >= 0.8 * best) {
                let t0 = std::time::Instant::now();
                let verdict = verify(&place, &self.database.places[slot], camera, &self.options);
                if crate::diagnostics::enabled() {
                    eprintln!("loop kf {} vs kf {}: score {score:.3}, {} features, {:.2} ms: {verdict:?}", place.keyframe, self.database.places[slot].keyframe, place.features.len(), 1e3 * t0.elapsed().as_secs_f64());
                }
                match verdict {
                    Ok(v) => {
                        found = Some(v);
                        break;
                    }
                    Err(_) => self.refused += 1,
                }
            }
        }
        self.database.add(place);
        found
    }

    /// Solve the segment's pose graph with `candidate` added, for the keyframes `nodes`
    /// (ascending ids, each with its window pose `T_kw` and its current correction). Returns
    /// the new corrections in the same order, or `None` when the loop disagrees with the
    /// odometry (then it is not kept).
    pub fn correct(&mut self, candidate: VerifiedLoop, nodes: &[(usize, Se3, Sim3)]) -> Result<Option<Vec<Sim3>>> {
        let slot = |id: usize| nodes.binary_search_by_key(&id, |n| n.0).ok();
        let (Some(_), Some(_)) = (slot(candidate.candidate), slot(candidate.query)) else { return Ok(None) };
        let odometry: Vec<Sim3> = nodes.iter().map(|(_, p, _)| Sim3::from_se3(p)).collect();
        // Current corrected poses: S_k = P_k W_k⁻¹ (world → camera).
        let mut graph = PoseGraph::new(odometry.iter().zip(nodes).map(|(p, (_, _, w))| *p * w.inverse()).collect());
        let steps: Vec<Sim3> = odometry.windows(2).map(|w| w[1] * w[0].inverse()).collect();
        let mut lengths: Vec<f64> = steps.iter().map(|z| z.translation.norm()).collect();
        lengths.sort_by(f64::total_cmp);
        let typical = lengths.get(lengths.len() / 2).copied().unwrap_or(1.0).max(1e-6);
        // Per consecutive edge: σ = 10 % of a typical keyframe step in translation, 0.001 rad
        // in rotation and 0.1 % in scale. The window's estimates are good locally (the drift is
        // their sum, a few degrees and per cent over hundreds of keyframes); with a looser scale
        // the chain's scale bends to every loop's own scale error (about 1 %, the weakest part of
        // a loop's measurement: it rests on both maps' depths), which on the street loops of
        // `benchmarks/bench_loops.py` left the trajectory worse than without loops.
        let sigma = [0.1 * typical, 0.1 * typical, 0.1 * typical, 0.001, 0.001, 0.001, 0.001];
        let information = Matrix7::from_diagonal(&crate::geometry::Vector7::from_fn(|k, _| 1.0 / (sigma[k] * sigma[k])));
        for (k, z) in steps.iter().enumerate() {
            graph.add(k, k + 1, *z, information);
        }
        let loop_edges: Vec<VerifiedLoop> = self.verified.iter().copied().chain(std::iter::once(candidate)).collect();
        for l in &loop_edges {
            if let (Some(c), Some(q)) = (slot(l.candidate), slot(l.query)) {
                graph.add(c, q, l.s_qc, l.edge_information().unwrap_or(information));
            }
        }
        let before = graph.cost();
        // The graph starts from the last solution, which the new edge moves a little: a relative
        // decrease of 1e-3 is converged for poses (tighter, down to 1e-6, took a third more
        // iterations and left the benchmark loops' APE as it was, some better, some worse).
        let t0 = std::time::Instant::now();
        let report = graph.optimize(&PoseGraphOptions { tolerance: 1e-3, ..PoseGraphOptions::default() })?;
        if crate::diagnostics::enabled() {
            let ms = 1e3 * t0.elapsed().as_secs_f64();
            eprintln!("pose graph over {} keyframes: {} iterations in {ms:.2} ms, cost {:.1} -> {:.1}", nodes.len(), report.iterations, report.initial_cost, report.final_cost);
        }
        // Consistency: after the solve, the new loop edge and every odometry edge must be
        // explained within a few σ (a wrong loop that slipped through verification cannot be
        // met without tearing the chain somewhere).
        let residuals = graph.residuals();
        let chi = |k: usize| (residuals[k].transpose() * graph.constraints[k].information * residuals[k])[(0, 0)].sqrt();
        let worst = (0..graph.constraints.len()).map(chi).fold(0.0, f64::max);
        if !(worst < 25.0) || !graph.poses.iter().all(|s| s.scale.is_finite() && s.scale > 0.0) {
            self.refused += 1;
            return Ok(None);
        }
        self.verified.push(candidate);
        self.since_loop = 0;
        self.loops.push(LoopEvent {
            query: candidate.query,
            candidate: candidate.candidate,
            query_frame: 0,
            candidate_frame: 0,
            inliers: candidate.inliers,
            photometric_ratio: candidate.photometric_ratio,
            scale: candidate.s_qc.scale,
            s_qc: candidate.s_qc,
            cost_before: before,
            cost_after: report.final_cost,
        });
        // W_k = S_k⁻¹ P_k: the window's camera-to-world, carried into the corrected world.
        Ok(Some(graph.poses.iter().zip(&odometry).map(|(s, p)| s.inverse() * *p).collect()))
    }
}

/// A camera-to-world pose from the window's world-to-camera `t_cw` and a correction `w`:
/// `W · T_cw⁻¹` as a rigid motion (the similarity's scale moves the centre, not the rotation).
pub fn corrected_camera_to_world(t_cw: &Se3, w: &Sim3) -> Se3 {
    let t_wc = t_cw.inverse();
    Se3::new(w.rotation * t_wc.rotation, w.transform(&t_wc.translation))
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use crate::geometry::So3;
    use crate::image::Pyramid;
    use crate::select::{select_pixels, SelectionSettings};
    use crate::testing::render_corridor;

    pub(super) fn camera() -> PinholeCamera {
        PinholeCamera::new(300.0, 300.0, 207.5, 159.5, 416, 320).unwrap()
    }

    /// The corridor seen from `t_cw`, described as a keyframe whose map has `depth_scale` times
    /// the true depths (a map of another scale), its image's brightness scaled by `gain`.
    pub(super) fn place(id: usize, t_cw: &Se3, depth_scale: f64, gain: f64) -> Place {
        let cam = camera();
        let (img, depth) = render_corridor(&cam, t_cw, gain);
        let pyramid = Pyramid::new(&img, 4);
        let points: Vec<([f64; 2], f64)> = select_pixels(&pyramid, 0, 1500, SelectionSettings::default(), 1)
            .iter()
            .map(|p| ([p.x as f64, p.y as f64], 1.0 / (depth[p.y * cam.width + p.x] * depth_scale)))
            .collect();
        Place::new(id, 0, &pyramid, &points)
    }

    /// A camera `z` metres down the corridor, `x` to the side, turned by `yaw_deg`.
    pub(super) fn pose(z: f64, yaw_deg: f64, x: f64) -> Se3 {
        Se3::new(So3::exp(&Vector3::new(0.0, yaw_deg.to_radians(), 0.0)), Vector3::new(x, 0.0, z)).inverse()
    }

    #[test]
    fn a_revisit_is_verified_with_the_right_similarity_and_a_wrong_place_is_refused() {
        let cam = camera();
        let (t_c, t_q) = (pose(2.0, 0.0, 0.0), pose(2.4, 6.0, 0.3));
        // The candidate's map is 1.25× larger: the similarity must carry that scale.
        let candidate = place(0, &t_c, 1.25, 1.0);
        let query = place(40, &t_q, 1.0, 1.0);
        let found = verify(&query, &candidate, &cam, &VerifyOptions::default()).expect("a true revisit");
        // Well above the 30 a loop needs, from places thinned to `place::MAX_FEATURES`.
        assert!(found.inliers >= 45, "{found:?}");
        // S_qc maps the candidate camera's (scaled) points into the query camera.
        let truth = Sim3::from_se3(&(t_q * t_c.inverse())) * Sim3::new(1.0 / 1.25, So3::identity(), Vector3::zeros());
        // The photometric refinement takes it to a small fraction of the matches' pixel error.
        assert!(found.information.is_some(), "the photometric refinement ran");
        let err = (found.s_qc.inverse() * truth).log();
        assert!(err.fixed_rows::<3>(3).norm() < 0.002, "rotation off by {} rad", err.fixed_rows::<3>(3).norm());
        assert!((found.s_qc.scale - 0.8).abs() < 0.005, "scale {}", found.s_qc.scale);
        assert!((found.s_qc.translation - truth.translation).norm() < 0.01, "{:?} vs {:?}", found.s_qc.translation, truth.translation);

        // Far down the corridor, turned: another place with the same kind of texture.
        let elsewhere = place(0, &pose(14.0, -10.0, -0.8), 1.0, 1.0);
        let refused = verify(&query, &elsewhere, &cam, &VerifyOptions::default());
        assert!(refused.is_err(), "a wrong place was accepted: {refused:?}");
    }

    #[test]
    fn a_keyframe_that_shows_what_a_place_shows_is_not_a_new_place() {
        let cam = camera();
        let mut closer = LoopCloser { min_place_shift: 0.025, ..LoopCloser::new(20, 30) };
        let first = pose(2.0, 0.0, 0.0);
        assert!(closer.is_new_place(0, &first, &[], &cam), "the first keyframe is a place");
        closer.add(place(0, &first, 1.0, 1.0), &first, &cam);
        let points_at = |t: &Se3| -> Vec<([f64; 2], f64)> { place(1, t, 1.0, 1.0).features.iter().map(|f| (f.pixel, f.idepth)).collect() };
        // 2 cm on, or half a degree turned: the same view.
        for near in [pose(2.02, 0.0, 0.0), pose(2.0, 0.5, 0.0)] {
            assert!(!closer.is_new_place(1, &near, &points_at(&near), &cam));
        }
        // 1.5 m on down the corridor, or turned by 8°: the view has moved.
        for far in [pose(3.5, 0.0, 0.0), pose(2.0, 8.0, 0.0)] {
            assert!(closer.is_new_place(1, &far, &points_at(&far), &cam));
        }
    }

    #[test]
    fn the_loop_closer_finds_the_revisit_and_its_correction_removes_the_drift() {
        let cam = camera();
        // Keyframes down the corridor and back (world-to-camera truths); the odometry's estimate
        // drifts by a growing offset, so the last keyframe (back at the start) is off.
        let truth: Vec<Se3> = (0..30).map(|k| pose(if k < 15 { 0.3 * k as f64 } else { 0.3 * (29 - k) as f64 }, 0.0, 0.05 * (k % 3) as f64)).collect();
        let drifted: Vec<Se3> = truth
            .iter()
            .enumerate()
            .map(|(k, t)| Se3::new(So3::identity(), Vector3::new(0.0, 0.0, 0.01 * (k * k) as f64 / 30.0)) * *t)
            .collect();
        let mut closer = LoopCloser::new(20, 30);
        let mut found = None;
        for (k, t) in truth.iter().enumerate() {
            if let Some(l) = closer.add(place(k, t, 1.0, 1.0), t, &cam) {
                found = Some(l);
                break;
            }
        }
        let found = found.expect("the return to the start is recognized");
        assert!(found.query >= 20 && found.candidate + 20 <= found.query, "{found:?}");
        let nodes: Vec<(usize, Se3, Sim3)> = (0..=found.query).map(|k| (k, drifted[k], Sim3::identity())).collect();
        let corrections = closer.correct(found, &nodes).unwrap().expect("consistent with the odometry");
        let centre = |t: &Se3, w: &Sim3| corrected_camera_to_world(t, w).translation;
        let before = (drifted[found.query].inverse().translation - truth[found.query].inverse().translation).norm();
        let after = (centre(&drifted[found.query], &corrections[found.query]) - truth[found.query].inverse().translation).norm();
        assert!(before > 0.1 && after < 0.3 * before, "query keyframe off by {before} → {after}");
        assert_eq!(closer.loops.len(), 1);
    }
}
