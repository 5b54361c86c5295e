//! The trajectory store: every input frame's record and every keyframe's latest pose.
//!
//! It is shared between the tracking side (which records frames and links them to their
//! reference keyframe), the mapping side (which makes keyframes and refines their poses) and
//! readers of the trajectory, behind one `RwLock`: in concurrent mapping those are different
//! threads.

use crate::geometry::{Se3, Sim3};
use crate::loops::corrected_camera_to_world;

use super::{FrameStatus, KeyframeEntry, TrajectoryEntry};

/// How a frame's pose is known.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum PoseLink {
    /// No pose (yet).
    None,
    /// `T_frame_kf` relative to keyframe `kf`.
    Keyframe { kf: usize, t_frame_kf: Se3 },
    /// A world-to-camera pose of its own: a rotation-only estimate of a frame that arrived
    /// before its segment had a map (see [`crate::track::rotation`]).
    World { t_cw: Se3 },
}

#[derive(Debug, Clone)]
pub(crate) struct FrameRecord {
    pub index: usize,
    pub timestamp: f64,
    pub status: FrameStatus,
    pub is_keyframe: bool,
    pub segment: usize,
    pub link: PoseLink,
    /// The pose came from the initializer's estimates (frames before the map existed).
    pub from_initializer: bool,
    /// World-to-camera rotation-only estimate, for frames before the segment's map had
    /// matured (kept when a young map is dropped).
    pub rotation_pose: Option<Se3>,
}

/// Frame records and keyframe poses.
#[derive(Debug, Clone, Default)]
pub(crate) struct TrajectoryStore {
    pub frames: Vec<FrameRecord>,
    /// Latest `T_kw` of every keyframe ever made, by id.
    pub keyframe_poses: Vec<Se3>,
    /// The frame each keyframe was made from, by id.
    pub keyframe_frames: Vec<usize>,
    /// Loop-closure correction of every keyframe, by id (identity without loops): the
    /// similarity from the window's world frame to the corrected one that the keyframe and the
    /// frames linked to it are reported in (see [`crate::loops`]).
    pub keyframe_corrections: Vec<Sim3>,
    /// The correction new keyframes get: the latest loop's, until the map segment ends.
    pub current_correction: Sim3,
    /// Every map's first two keyframes as the initializer left them (see [`InitialPair`]).
    pub initial_pairs: Vec<InitialPair>,
}

/// A map's first two keyframes when it was made: the frames in between were tracked against the
/// first keyframe's initial depths, which the first window optimizations then move (scale
/// included), together with the second keyframe. Reported poses of those frames follow the
/// second keyframe's change (see [`TrajectoryStore::reported_pose`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct InitialPair {
    pub first_keyframe: usize,
    pub first_frame: usize,
    pub second_frame: usize,
    /// `T_second_first` when the map was made.
    pub second_from_first: Se3,
}

impl TrajectoryStore {
    /// A new keyframe id for frame `frame_index` with world-to-camera pose `pose`.
    pub fn new_keyframe(&mut self, frame_index: usize, pose: Se3) -> usize {
        let id = self.keyframe_poses.len();
        self.keyframe_poses.push(pose);
        self.keyframe_frames.push(frame_index);
        self.keyframe_corrections.push(self.current_correction);
        id
    }

    /// World-to-camera pose of a frame from its link.
    pub fn frame_pose(&self, rec: &FrameRecord) -> Option<Se3> {
        match rec.link {
            PoseLink::None => None,
            PoseLink::Keyframe { kf, t_frame_kf } => self.keyframe_poses.get(kf).map(|t_kw| t_frame_kf * *t_kw),
            PoseLink::World { t_cw } => Some(t_cw),
        }
    }

    /// World-to-camera pose of frame `index`.
    pub fn pose_of(&self, index: usize) -> Option<Se3> {
        self.frames.get(index).and_then(|r| self.frame_pose(r))
    }

    /// Camera-to-world pose of a frame as reported: through its keyframe's loop correction.
    pub fn reported_pose(&self, rec: &FrameRecord) -> Option<Se3> {
        match rec.link {
            PoseLink::None => None,
            PoseLink::World { t_cw } => Some(t_cw.inverse()),
            PoseLink::Keyframe { kf, t_frame_kf } => {
                let t_cw = match self.initial_blend(rec, kf) {
                    Some(update) => update * t_frame_kf * *self.keyframe_poses.get(kf)?,
                    None => self.frame_pose(rec)?,
                };
                Some(match self.frame_correction(rec, kf) {
                    Some(w) if w != Sim3::identity() => corrected_camera_to_world(&t_cw, &w),
                    _ => t_cw.inverse(),
                })
            }
        }
    }

    /// For a frame the initializer posed between a map's first two keyframes: the part of the
    /// second keyframe's change since the map was made that the frame shares. With `Δ` the
    /// left update that carries `T_second_first` then to now, the frame at fraction `α` of the
    /// way gets `exp(α · log Δ)` (a map the window rescaled by `k` moves the second keyframe by
    /// `(k − 1) t` and a frame halfway by half of it, as tracking it again would).
    fn initial_blend(&self, rec: &FrameRecord, kf: usize) -> Option<Se3> {
        if !rec.from_initializer {
            return None;
        }
        let pair = self.initial_pairs.iter().rev().find(|p| p.first_keyframe == kf && p.first_frame < rec.index && rec.index < p.second_frame)?;
        let second = kf + 1;
        if self.keyframe_frames.get(second) != Some(&pair.second_frame) || !self.frames.get(pair.second_frame)?.is_keyframe {
            return None;
        }
        let now = self.keyframe_poses[second] * self.keyframe_poses[kf].inverse();
        let update = now * pair.second_from_first.inverse();
        let alpha = (rec.index - pair.first_frame) as f64 / (pair.second_frame - pair.first_frame) as f64;
        Some(Se3::exp(&(update.log() * alpha)))
    }

    /// The loop correction of a frame linked to keyframe `kf`. A frame made between `kf` and
    /// the next keyframe lies on the stretch of the chain between them, whose correction the pose
    /// graph spread from `W_kf` to `W_next`: it gets the geodesic blend
    /// `W_kf · exp(α · log(W_kf⁻¹ W_next))` at its place in time `α`. Taking `W_kf` alone would
    /// leave it behind where that stretch was bent.
    fn frame_correction(&self, rec: &FrameRecord, kf: usize) -> Option<Sim3> {
        let w = *self.keyframe_corrections.get(kf)?;
        let next = kf + 1;
        if let (Some(&w_next), Some(&f_next), Some(&f_kf)) =
            (self.keyframe_corrections.get(next), self.keyframe_frames.get(next), self.keyframe_frames.get(kf))
        {
            let same_stretch = self.frames.get(f_next).is_some_and(|n| n.is_keyframe && n.segment == rec.segment);
            if w_next != w && same_stretch && f_kf < rec.index && rec.index < f_next {
                let alpha = (rec.index - f_kf) as f64 / (f_next - f_kf) as f64;
                return Some(w * Sim3::exp(&((w.inverse() * w_next).log() * alpha)));
            }
        }
        Some(w)
    }

    pub fn trajectory(&self) -> Vec<TrajectoryEntry> {
        self.frames
            .iter()
            .map(|r| TrajectoryEntry {
                index: r.index,
                timestamp: r.timestamp,
                pose: self.reported_pose(r),
                status: r.status,
                is_keyframe: r.is_keyframe,
                segment: r.segment,
                from_initializer: r.from_initializer,
            })
            .collect()
    }

    /// Keyframes (those of abandoned initializations excluded), with their latest poses.
    pub fn keyframes(&self) -> Vec<KeyframeEntry> {
        self.keyframe_poses
            .iter()
            .enumerate()
            .filter_map(|(id, t)| {
                let rec = &self.frames[self.keyframe_frames[id]];
                let pose = match self.keyframe_corrections.get(id) {
                    Some(w) if *w != Sim3::identity() => corrected_camera_to_world(t, w),
                    _ => t.inverse(),
                };
                rec.is_keyframe.then_some(KeyframeEntry { id, frame_index: rec.index, timestamp: rec.timestamp, pose })
            })
            .collect()
    }
}
