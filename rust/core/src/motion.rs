//! Initial pose hypotheses for frame tracking: an external prior (DDSO, seed paper eq. 17)
//! first, then DSO's motion models (paper eq. 15-16 and DSO's fallbacks).

use nalgebra::{Quaternion, UnitQuaternion, Vector6};

use crate::geometry::{Se3, So3};

/// What the motion models know about the recent past, all relative to the reference keyframe.
#[derive(Debug, Clone, Copy)]
pub struct MotionHistory {
    /// `T_last_ref`: the last tracked frame's pose relative to the reference keyframe.
    pub last_to_ref: Se3,
    /// `T_last_secondlast`: the last inter-frame motion (identity when unknown).
    pub last_motion: Se3,
}

/// The hypotheses as `T_new_ref`, in the order they are tried:
/// 1. the prior `T_new_last · T_last_ref` (when given);
/// 2. constant motion, 3. double motion (a dropped frame), 4. half motion, 5. no motion since the
///    last frame, 6. no motion since the keyframe;
/// 7.–32. (31 without a prior) the constant-motion pose rotated by small rotations about 1, 2 and 3 axes
///    (quaternion components ±δ), for rotations the motion model did not anticipate.
pub fn hypotheses(history: &MotionHistory, prior: Option<&Se3>, rotation_delta: f64) -> Vec<Se3> {
    let m = history.last_motion;
    let last = history.last_to_ref;
    let mut out = Vec::with_capacity(32);
    if let Some(p) = prior {
        out.push(*p * last);
    }
    let constant = m * last;
    out.push(constant);
    out.push(m * m * last);
    let half: Vector6<f64> = m.log() * 0.5;
    out.push(Se3::exp(&half) * last);
    out.push(last);
    out.push(Se3::identity());
    if rotation_delta > 0.0 {
        let d = rotation_delta;
        let mut deltas: Vec<[f64; 3]> = Vec::with_capacity(26);
        for axes in 1..=3usize {
            for x in [-1i32, 0, 1] {
                for y in [-1i32, 0, 1] {
                    for z in [-1i32, 0, 1] {
                        let nonzero = (x != 0) as usize + (y != 0) as usize + (z != 0) as usize;
                        if nonzero == axes {
                            deltas.push([x as f64 * d, y as f64 * d, z as f64 * d]);
                        }
                    }
                }
            }
        }
        for q in deltas {
            let rot = So3::from_quaternion(UnitQuaternion::new_normalize(Quaternion::new(1.0, q[0], q[1], q[2])));
            out.push(Se3::new(rot, nalgebra::Vector3::zeros()) * constant);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dso_has_31_hypotheses_and_the_prior_comes_first() {
        let m = Se3::exp(&Vector6::new(0.0, 0.0, 0.5, 0.0, 0.01, 0.0));
        let last = Se3::exp(&Vector6::new(0.1, 0.0, 1.0, 0.0, 0.02, 0.0));
        let h = MotionHistory { last_to_ref: last, last_motion: m };
        let plain = hypotheses(&h, None, 0.02);
        assert_eq!(plain.len(), 31);
        assert!(((plain[0].matrix()) - (m * last).matrix()).abs().max() < 1e-12);
        assert!((plain[3].matrix() - last.matrix()).abs().max() < 1e-12);
        assert!((plain[4].matrix() - Se3::identity().matrix()).abs().max() < 1e-12);
        let half = plain[2];
        let twice_half = Se3::exp(&(m.log() * 0.5)) * half;
        assert!((twice_half.matrix() - plain[0].matrix()).abs().max() < 1e-12);
        // The small rotations are about 2δ radians.
        let r = (plain[5] * plain[0].inverse()).rotation.angle();
        assert!((r - 0.04).abs() < 1e-3);
        let prior = Se3::exp(&Vector6::new(0.0, 0.0, 0.7, 0.0, 0.0, 0.0));
        let with = hypotheses(&h, Some(&prior), 0.02);
        assert_eq!(with.len(), 32);
        assert!((with[0].matrix() - (prior * last).matrix()).abs().max() < 1e-12);
    }
}
