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
            PoseLink::Keyframe { kf, .. } => {
                let t_cw = self.frame_pose(rec)?;
                Some(match self.keyframe_corrections.get(kf) {
                    Some(w) if *w != Sim3::identity() => corrected_camera_to_world(&t_cw, w),
                    _ => t_cw.inverse(),
                })
            }
        }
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
