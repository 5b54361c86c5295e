//! Lie groups of rigid and similarity motion: SO(3), SE(3) and Sim(3), in f64.
//!
//! Conventions (the same everywhere in ddso):
//! - An SE(3) tangent vector is `ξ = (ρ, ω)`: translation part first, rotation part second.
//!   A Sim(3) tangent vector is `(ρ, ω, σ)` with `σ = ln(scale)`.
//! - `T_ab` maps a point from frame b's coordinates into frame a's: `p_a = T_ab · p_b`.
//! - Increments are applied on the left, `T ← exp(δ) · T`, which is why the relative-pose
//!   derivative with respect to a host frame is `-Ad(T_th)` (see [`Se3::adjoint`]).
//!
//! The exponential and logarithm are written out by hand (with series expansions near zero and
//! a stable branch near π), because nalgebra's `Isometry3::new` is not the SE(3) exponential.

use nalgebra::{Matrix3, Matrix4, Matrix6, Quaternion, SMatrix, UnitQuaternion, Vector3, Vector6};

use crate::error::{Error, Result};

/// 7-vector: a Sim(3) tangent `(ρ, ω, σ)`.
pub type Vector7 = SMatrix<f64, 7, 1>;
/// 7×7 matrix: the Sim(3) adjoint.
pub type Matrix7 = SMatrix<f64, 7, 7>;

/// Below this angle the trigonometric coefficients switch to their Taylor series.
const SMALL_ANGLE: f64 = 1e-4;

/// How far a matrix given as a rotation may be from orthonormal (`max |RᵀR − I|`): poses read
/// from text files carry a few digits, and priors computed in single precision drift. Every
/// place that accepts a rotation (the core, and the Python checks of a prior's output) uses
/// this one tolerance.
pub const ROTATION_TOLERANCE: f64 = 1e-4;

/// The skew-symmetric matrix `[v]×` with `[v]× u = v × u`.
pub fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The inverse of [`hat`]: the vector of a skew-symmetric matrix.
pub fn vee(m: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(
        0.5 * (m[(2, 1)] - m[(1, 2)]),
        0.5 * (m[(0, 2)] - m[(2, 0)]),
        0.5 * (m[(1, 0)] - m[(0, 1)]),
    )
}

/// Rotation in 3-D, stored as a unit quaternion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct So3 {
    q: UnitQuaternion<f64>,
}

impl Default for So3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl So3 {
    pub fn identity() -> Self {
        So3 { q: UnitQuaternion::identity() }
    }

    pub fn from_quaternion(q: UnitQuaternion<f64>) -> Self {
        So3 { q }
    }

    pub fn quaternion(&self) -> &UnitQuaternion<f64> {
        &self.q
    }

    /// A rotation from a 3×3 matrix. The matrix must be orthonormal with determinant +1 to within
    /// [`ROTATION_TOLERANCE`]; it is replaced by the nearest rotation.
    pub fn from_matrix(r: &Matrix3<f64>) -> Result<Self> {
        if r.iter().any(|x| !x.is_finite()) {
            return Err(Error::input("rotation matrix contains NaN or infinity"));
        }
        let err = (r.transpose() * r - Matrix3::identity()).abs().max();
        if !(err <= ROTATION_TOLERANCE) || r.determinant() < 0.0 {
            return Err(Error::input(format!(
                "matrix is not a rotation (|RᵀR − I| = {err:.2e}, det = {:.4}); pass an orthonormal \
                 rotation with determinant +1",
                r.determinant()
            )));
        }
        // The nearest rotation in the Frobenius norm, U Vᵀ of the SVD R = U Σ Vᵀ (the polar
        // factor), not a quaternion read off a slightly skewed matrix.
        let svd = r.svd(true, true);
        let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
            return Err(Error::numerical("SVD of a rotation matrix failed"));
        };
        let nearest = nalgebra::Rotation3::from_matrix_unchecked(u * v_t);
        Ok(So3 { q: UnitQuaternion::from_rotation_matrix(&nearest) })
    }

    /// Exponential map: the rotation by angle |ω| about axis ω/|ω|.
    pub fn exp(omega: &Vector3<f64>) -> Self {
        let theta_sq = omega.norm_squared();
        let theta = theta_sq.sqrt();
        let half = 0.5 * theta;
        let (w, k) = if theta < SMALL_ANGLE {
            // sin(θ/2)/θ = 1/2 − θ²/48 + …
            (1.0 - theta_sq / 8.0, 0.5 - theta_sq / 48.0)
        } else {
            (half.cos(), half.sin() / theta)
        };
        let q = Quaternion::new(w, k * omega.x, k * omega.y, k * omega.z);
        So3 { q: UnitQuaternion::new_normalize(q) }
    }

    /// Logarithm: the rotation vector with angle in [0, π].
    pub fn log(&self) -> Vector3<f64> {
        let q = self.q.quaternion();
        // q and −q are the same rotation; take w ≥ 0 so the angle is at most π.
        let (w, v) = if q.w < 0.0 { (-q.w, -q.imag()) } else { (q.w, q.imag()) };
        let n = v.norm();
        if n < 1e-10 {
            // θ ≈ 2n/w; the quaternion is normalized so w ≈ 1 here.
            v * (2.0 / w)
        } else {
            let theta = 2.0 * n.atan2(w);
            v * (theta / n)
        }
    }

    pub fn matrix(&self) -> Matrix3<f64> {
        self.q.to_rotation_matrix().into_inner()
    }

    pub fn inverse(&self) -> Self {
        So3 { q: self.q.inverse() }
    }

    pub fn rotate(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.q.transform_vector(p)
    }

    /// Rotation angle in radians, in [0, π].
    pub fn angle(&self) -> f64 {
        self.log().norm()
    }
}

impl std::ops::Mul for So3 {
    type Output = So3;
    /// Composition, renormalized: the inverse of a unit quaternion is its conjugate, which
    /// only holds at unit norm, so a rounding error in the norm would otherwise compound through
    /// `A · B⁻¹ · C …` chains (it grew fourfold per keyframe in the odometry before this).
    fn mul(self, rhs: So3) -> So3 {
        So3 { q: UnitQuaternion::new_normalize(self.q.into_inner() * rhs.q.into_inner()) }
    }
}

/// Coefficients `(a, b)` of `I + a·W + b·W²` for the SO(3) left Jacobian and the SE(3) V matrix:
/// `a = (1 − cos θ)/θ²`, `b = (θ − sin θ)/θ³`.
fn left_jacobian_coefficients(theta: f64) -> (f64, f64) {
    let t2 = theta * theta;
    if theta < SMALL_ANGLE {
        (0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0)
    } else {
        ((1.0 - theta.cos()) / t2, (theta - theta.sin()) / (t2 * theta))
    }
}

/// The coefficient `c` of `I − ½W + c·W²`, the inverse SO(3) left Jacobian:
/// `c = (1 − (θ/2)·cot(θ/2)) / θ²`. Well defined on [0, π].
fn inverse_left_jacobian_coefficient(theta: f64) -> f64 {
    if theta < SMALL_ANGLE {
        1.0 / 12.0 + theta * theta / 720.0
    } else {
        let half = 0.5 * theta;
        (1.0 - half * half.cos() / half.sin()) / (theta * theta)
    }
}

/// SO(3) left Jacobian `J_l(ω)`: `exp(ω + δ) ≈ exp(J_l(ω) δ) · exp(ω)`.
pub fn so3_left_jacobian(omega: &Vector3<f64>) -> Matrix3<f64> {
    let w = hat(omega);
    let (a, b) = left_jacobian_coefficients(omega.norm());
    Matrix3::identity() + w * a + w * w * b
}

/// Inverse of the SO(3) left Jacobian.
pub fn so3_left_jacobian_inverse(omega: &Vector3<f64>) -> Matrix3<f64> {
    let w = hat(omega);
    let c = inverse_left_jacobian_coefficient(omega.norm());
    Matrix3::identity() - w * 0.5 + w * w * c
}

/// SO(3) right Jacobian `J_r(ω) = J_l(−ω)`: `exp(ω + δ) ≈ exp(ω) · exp(J_r(ω) δ)`.
pub fn so3_right_jacobian(omega: &Vector3<f64>) -> Matrix3<f64> {
    so3_left_jacobian(&(-omega))
}

/// Inverse of the SO(3) right Jacobian.
pub fn so3_right_jacobian_inverse(omega: &Vector3<f64>) -> Matrix3<f64> {
    so3_left_jacobian_inverse(&(-omega))
}

/// Rigid motion: `p ↦ R p + t`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Se3 {
    pub rotation: So3,
    pub translation: Vector3<f64>,
}

impl Se3 {
    pub fn identity() -> Self {
        Se3 { rotation: So3::identity(), translation: Vector3::zeros() }
    }

    pub fn new(rotation: So3, translation: Vector3<f64>) -> Self {
        Se3 { rotation, translation }
    }

    /// A pose from a 4×4 homogeneous matrix (bottom row must be 0 0 0 1).
    pub fn from_matrix(m: &Matrix4<f64>) -> Result<Self> {
        if m.iter().any(|x| !x.is_finite()) {
            return Err(Error::input("pose matrix contains NaN or infinity"));
        }
        let bottom = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
        if (bottom[0].abs() + bottom[1].abs() + bottom[2].abs() + (bottom[3] - 1.0).abs()) > 1e-9 {
            return Err(Error::input(format!(
                "pose matrix bottom row must be [0, 0, 0, 1], got {bottom:?}"
            )));
        }
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let t: Vector3<f64> = m.fixed_view::<3, 1>(0, 3).into_owned();
        Ok(Se3 { rotation: So3::from_matrix(&r)?, translation: t })
    }

    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.rotation.matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// Exponential map of `ξ = (ρ, ω)`: rotation `exp(ω)`, translation `V(ω) ρ`.
    pub fn exp(xi: &Vector6<f64>) -> Self {
        let rho = Vector3::new(xi[0], xi[1], xi[2]);
        let omega = Vector3::new(xi[3], xi[4], xi[5]);
        let v = so3_left_jacobian(&omega);
        Se3 { rotation: So3::exp(&omega), translation: v * rho }
    }

    /// Logarithm: `(V(ω)⁻¹ t, ω)`.
    pub fn log(&self) -> Vector6<f64> {
        let omega = self.rotation.log();
        let rho = so3_left_jacobian_inverse(&omega) * self.translation;
        Vector6::new(rho.x, rho.y, rho.z, omega.x, omega.y, omega.z)
    }

    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.inverse();
        Se3 { rotation: r_inv, translation: -r_inv.rotate(&self.translation) }
    }

    /// Apply to a point.
    pub fn transform(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.rotate(p) + self.translation
    }

    /// Adjoint in the `(ρ, ω)` ordering: `exp(Ad_T ξ) = T exp(ξ) T⁻¹`,
    /// `Ad_T = [[R, [t]× R], [0, R]]`.
    pub fn adjoint(&self) -> Matrix6<f64> {
        let r = self.rotation.matrix();
        let mut ad = Matrix6::zeros();
        ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        ad.fixed_view_mut::<3, 3>(0, 3).copy_from(&(hat(&self.translation) * r));
        ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
        ad
    }
}

impl std::ops::Mul for Se3 {
    type Output = Se3;
    fn mul(self, rhs: Se3) -> Se3 {
        Se3 {
            rotation: self.rotation * rhs.rotation,
            translation: self.rotation.rotate(&rhs.translation) + self.translation,
        }
    }
}

/// `M_k(σ) = ∫₀¹ u^k e^{σu} du` for k = 0..=4, the building blocks of the Sim(3) W matrix.
fn exponential_moments(sigma: f64) -> [f64; 5] {
    let mut m = [0.0; 5];
    if sigma.abs() < 1.0 {
        // Series Σ_j σ^j / (j! (j + k + 1)); 25 terms reach machine precision for |σ| < 1.
        let mut term = 1.0; // σ^j / j!
        for j in 0..25 {
            for (k, mk) in m.iter_mut().enumerate() {
                *mk += term / (j + k + 1) as f64;
            }
            term *= sigma / (j + 1) as f64;
        }
    } else {
        // Integration by parts: M_k = (e^σ − k M_{k−1}) / σ.
        let e = sigma.exp();
        m[0] = (e - 1.0) / sigma;
        for k in 1..5 {
            m[k] = (e - k as f64 * m[k - 1]) / sigma;
        }
    }
    m
}

/// The Sim(3) matrix `W(ω, σ) = ∫₀¹ e^{σu} exp(u[ω]×) du = c₀ I + c₁ W + c₂ W²`,
/// which maps ρ to the translation in the Sim(3) exponential.
fn sim3_w_matrix(omega: &Vector3<f64>, sigma: f64) -> Matrix3<f64> {
    let theta = omega.norm();
    let m = exponential_moments(sigma);
    let (c1, c2) = if theta < 1e-3 {
        // sin(θu)/θ = u − θ²u³/6 + O(θ⁴),  (1 − cos θu)/θ² = u²/2 − θ²u⁴/24 + O(θ⁴)
        let t2 = theta * theta;
        (m[1] - t2 * m[3] / 6.0, 0.5 * m[2] - t2 * m[4] / 24.0)
    } else {
        let (s, c) = theta.sin_cos();
        let e = sigma.exp();
        let denom = sigma * sigma + theta * theta;
        let int_sin = (e * (sigma * s - theta * c) + theta) / denom;
        let int_cos = (e * (sigma * c + theta * s) - sigma) / denom;
        (int_sin / theta, (m[0] - int_cos) / (theta * theta))
    };
    let w = hat(omega);
    Matrix3::identity() * m[0] + w * c1 + w * w * c2
}

/// Similarity motion: `p ↦ s R p + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sim3 {
    pub scale: f64,
    pub rotation: So3,
    pub translation: Vector3<f64>,
}

impl Default for Sim3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Sim3 {
    pub fn identity() -> Self {
        Sim3 { scale: 1.0, rotation: So3::identity(), translation: Vector3::zeros() }
    }

    pub fn new(scale: f64, rotation: So3, translation: Vector3<f64>) -> Self {
        Sim3 { scale, rotation, translation }
    }

    pub fn from_se3(t: &Se3) -> Self {
        Sim3 { scale: 1.0, rotation: t.rotation, translation: t.translation }
    }

    /// Exponential of `(ρ, ω, σ)`: scale `e^σ`, rotation `exp(ω)`, translation `W(ω, σ) ρ`.
    pub fn exp(x: &Vector7) -> Self {
        let rho = Vector3::new(x[0], x[1], x[2]);
        let omega = Vector3::new(x[3], x[4], x[5]);
        let sigma = x[6];
        Sim3 {
            scale: sigma.exp(),
            rotation: So3::exp(&omega),
            translation: sim3_w_matrix(&omega, sigma) * rho,
        }
    }

    pub fn log(&self) -> Vector7 {
        let omega = self.rotation.log();
        let sigma = self.scale.ln();
        let w = sim3_w_matrix(&omega, sigma);
        // W is invertible for every rotation angle below 2π, and log keeps the angle ≤ π.
        let rho = w.lu().solve(&self.translation).unwrap_or_else(Vector3::zeros);
        Vector7::from_column_slice(&[rho.x, rho.y, rho.z, omega.x, omega.y, omega.z, sigma])
    }

    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.inverse();
        let s_inv = 1.0 / self.scale;
        Sim3 { scale: s_inv, rotation: r_inv, translation: -r_inv.rotate(&self.translation) * s_inv }
    }

    pub fn transform(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.rotate(p) * self.scale + self.translation
    }

    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(self.rotation.matrix() * self.scale));
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// Adjoint in the `(ρ, ω, σ)` ordering:
    /// `Ad = [[sR, [t]× R, −t], [0, R, 0], [0, 0, 1]]`.
    pub fn adjoint(&self) -> Matrix7 {
        let r = self.rotation.matrix();
        let mut ad = Matrix7::zeros();
        ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&(r * self.scale));
        ad.fixed_view_mut::<3, 3>(0, 3).copy_from(&(hat(&self.translation) * r));
        ad.fixed_view_mut::<3, 1>(0, 6).copy_from(&(-self.translation));
        ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
        ad[(6, 6)] = 1.0;
        ad
    }
}

impl std::ops::Mul for Sim3 {
    type Output = Sim3;
    fn mul(self, rhs: Sim3) -> Sim3 {
        Sim3 {
            scale: self.scale * rhs.scale,
            rotation: self.rotation * rhs.rotation,
            translation: self.rotation.rotate(&rhs.translation) * self.scale + self.translation,
        }
    }
}

/// The 4×4 generator (hat) of an SE(3) tangent vector.
pub fn se3_hat(xi: &Vector6<f64>) -> Matrix4<f64> {
    let mut m = Matrix4::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&hat(&Vector3::new(xi[3], xi[4], xi[5])));
    m[(0, 3)] = xi[0];
    m[(1, 3)] = xi[1];
    m[(2, 3)] = xi[2];
    m
}

/// The 4×4 generator of a Sim(3) tangent vector.
pub fn sim3_hat(x: &Vector7) -> Matrix4<f64> {
    let mut m = Matrix4::zeros();
    let w = hat(&Vector3::new(x[3], x[4], x[5])) + Matrix3::identity() * x[6];
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&w);
    m[(0, 3)] = x[0];
    m[(1, 3)] = x[1];
    m[(2, 3)] = x[2];
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    use crate::testing::TestRng;

    /// Matrix exponential by scaling and squaring of a Taylor series: an independent reference.
    fn expm(a: &Matrix4<f64>) -> Matrix4<f64> {
        let norm = a.abs().max();
        let squarings = (norm.max(1e-12).log2().ceil() + 4.0).max(0.0) as i32;
        let scaled = a / 2f64.powi(squarings);
        let mut result = Matrix4::identity();
        let mut term = Matrix4::identity();
        for k in 1..30 {
            term = term * scaled / k as f64;
            result += term;
        }
        for _ in 0..squarings {
            result = result * result;
        }
        result
    }

    fn random_se3(rng: &mut TestRng, angle: f64, trans: f64) -> Se3 {
        let axis = rng.vec3(1.0).normalize();
        Se3::new(So3::exp(&(axis * rng.range(0.0, angle))), rng.vec3(trans))
    }

    #[test]
    fn so3_exp_log_round_trip_over_all_angles() {
        let mut rng = TestRng::new(1);
        let mut angles = vec![0.0, 1e-12, 1e-8, 1e-5, 1e-3, 0.5, 2.0, PI - 1e-3, PI - 1e-7, PI];
        for _ in 0..200 {
            angles.push(rng.range(0.0, PI));
        }
        for &angle in &angles {
            let axis = rng.vec3(1.0).normalize();
            let w = axis * angle;
            let back = So3::exp(&w).log();
            if angle < PI - 1e-6 {
                assert!((back - w).norm() <= 1e-10 * angle.max(1e-3), "angle {angle}: {back} vs {w}");
            } else {
                // At π the axis sign is ambiguous; the rotation must still match.
                let d = (So3::exp(&back).matrix() - So3::exp(&w).matrix()).abs().max();
                assert!(d < 1e-9, "angle {angle}: matrices differ by {d}");
                assert!((back.norm() - angle).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn so3_exp_matches_matrix_exponential() {
        let mut rng = TestRng::new(2);
        for _ in 0..50 {
            let w = rng.vec3(2.0);
            let mut xi = Vector6::zeros();
            xi.fixed_rows_mut::<3>(3).copy_from(&w);
            let reference = expm(&se3_hat(&xi));
            let ours = So3::exp(&w).matrix();
            let d = (reference.fixed_view::<3, 3>(0, 0) - ours).abs().max();
            assert!(d < 1e-12, "{d}");
        }
    }

    #[test]
    fn se3_exp_matches_matrix_exponential_and_round_trips() {
        let mut rng = TestRng::new(3);
        for i in 0..200 {
            let angle = match i % 4 {
                0 => 1e-9,
                1 => 1e-4,
                2 => PI - 1e-4,
                _ => rng.range(0.0, PI),
            };
            let w = rng.vec3(1.0).normalize() * angle;
            let rho = rng.vec3(3.0);
            let xi = Vector6::new(rho.x, rho.y, rho.z, w.x, w.y, w.z);
            let t = Se3::exp(&xi);
            let d = (expm(&se3_hat(&xi)) - t.matrix()).abs().max();
            assert!(d < 1e-10, "exp differs from expm by {d} at angle {angle}");
            let back = t.log();
            assert!((back - xi).norm() < 1e-8 * (1.0 + xi.norm()), "log(exp) {back} vs {xi}");
        }
    }

    #[test]
    fn sim3_exp_matches_matrix_exponential_and_round_trips() {
        let mut rng = TestRng::new(4);
        for i in 0..300 {
            let angle = match i % 5 {
                0 => 0.0,
                1 => 1e-6,
                2 => 2e-3,
                3 => PI - 1e-3,
                _ => rng.range(0.0, PI),
            };
            let sigma = match i % 3 {
                0 => 0.0,
                1 => rng.range(-1e-3, 1e-3),
                _ => rng.range(-2.0, 2.0),
            };
            let w = rng.vec3(1.0).normalize() * angle;
            let rho = rng.vec3(2.0);
            let x = Vector7::from_column_slice(&[rho.x, rho.y, rho.z, w.x, w.y, w.z, sigma]);
            let t = Sim3::exp(&x);
            let d = (expm(&sim3_hat(&x)) - t.matrix()).abs().max();
            assert!(d < 1e-9 * (1.0 + t.matrix().abs().max()), "exp differs by {d}: {x}");
            let back = t.log();
            assert!((back - x).norm() < 1e-8 * (1.0 + x.norm()), "log(exp) {back} vs {x}");
        }
    }

    #[test]
    fn composition_and_inverse() {
        let mut rng = TestRng::new(5);
        for _ in 0..50 {
            let a = random_se3(&mut rng, PI, 5.0);
            let b = random_se3(&mut rng, PI, 5.0);
            let d = ((a * b).matrix() - a.matrix() * b.matrix()).abs().max();
            assert!(d < 1e-12);
            let d = ((a * a.inverse()).matrix() - Matrix4::identity()).abs().max();
            assert!(d < 1e-12);
            let s = Sim3::new(rng.range(0.2, 5.0), a.rotation, a.translation);
            let u = Sim3::new(rng.range(0.2, 5.0), b.rotation, b.translation);
            let d = ((s * u).matrix() - s.matrix() * u.matrix()).abs().max();
            assert!(d < 1e-11);
            let d = ((s * s.inverse()).matrix() - Matrix4::identity()).abs().max();
            assert!(d < 1e-12);
            let p = rng.vec3(4.0);
            let ph = s.matrix() * nalgebra::Vector4::new(p.x, p.y, p.z, 1.0);
            assert!((s.transform(&p) - ph.xyz()).norm() < 1e-12);
        }
    }

    #[test]
    fn adjoint_identity_holds() {
        let mut rng = TestRng::new(6);
        for _ in 0..100 {
            let t = random_se3(&mut rng, PI, 3.0);
            let w = rng.vec3(0.8);
            let r = rng.vec3(2.0);
            let xi = Vector6::new(r.x, r.y, r.z, w.x, w.y, w.z);
            let lhs = Se3::exp(&(t.adjoint() * xi)).matrix();
            let rhs = (t * Se3::exp(&xi) * t.inverse()).matrix();
            assert!((lhs - rhs).abs().max() < 1e-10);

            let s = Sim3::new(rng.range(0.3, 3.0), t.rotation, t.translation);
            let x = Vector7::from_column_slice(&[r.x, r.y, r.z, w.x, w.y, w.z, rng.range(-1.0, 1.0)]);
            let lhs = Sim3::exp(&(s.adjoint() * x)).matrix();
            let rhs = (s * Sim3::exp(&x) * s.inverse()).matrix();
            assert!((lhs - rhs).abs().max() < 1e-9, "{}", (lhs - rhs).abs().max());
        }
    }

    /// Central finite difference of a vector function along each coordinate.
    fn numeric_jacobian<const N: usize, const M: usize>(
        f: impl Fn(&SMatrix<f64, N, 1>) -> SMatrix<f64, M, 1>,
        x: &SMatrix<f64, N, 1>,
        h: f64,
    ) -> SMatrix<f64, M, N> {
        let mut j = SMatrix::<f64, M, N>::zeros();
        for k in 0..N {
            let mut xp = *x;
            let mut xm = *x;
            xp[k] += h;
            xm[k] -= h;
            j.set_column(k, &((f(&xp) - f(&xm)) / (2.0 * h)));
        }
        j
    }

    #[test]
    fn so3_jacobians_match_finite_differences() {
        let mut rng = TestRng::new(7);
        for i in 0..50 {
            let w = if i == 0 { Vector3::new(1e-7, 0.0, 0.0) } else { rng.vec3(1.5) };
            let r0 = So3::exp(&w);
            // Left Jacobian: log(exp(w + δ) exp(w)⁻¹) ≈ J_l δ.
            let jl = numeric_jacobian(|d: &Vector3<f64>| (So3::exp(&(w + d)) * r0.inverse()).log(), &Vector3::zeros(), 1e-6);
            assert!((jl - so3_left_jacobian(&w)).abs().max() < 1e-8);
            let jr = numeric_jacobian(|d: &Vector3<f64>| (r0.inverse() * So3::exp(&(w + d))).log(), &Vector3::zeros(), 1e-6);
            assert!((jr - so3_right_jacobian(&w)).abs().max() < 1e-8);
            assert!((so3_left_jacobian_inverse(&w) * so3_left_jacobian(&w) - Matrix3::identity()).abs().max() < 1e-12);
            assert!((so3_right_jacobian_inverse(&w) * so3_right_jacobian(&w) - Matrix3::identity()).abs().max() < 1e-12);
        }
    }

    #[test]
    fn point_action_derivative_matches_finite_differences() {
        // d/dξ (exp(ξ) T p) at ξ = 0 is [I, −[Tp]×].
        let mut rng = TestRng::new(8);
        for _ in 0..30 {
            let t = random_se3(&mut rng, 2.0, 3.0);
            let p = rng.vec3(5.0);
            let num = numeric_jacobian(|xi: &Vector6<f64>| (Se3::exp(xi) * t).transform(&p), &Vector6::zeros(), 1e-6);
            let q = t.transform(&p);
            let mut ana = SMatrix::<f64, 3, 6>::zeros();
            ana.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::identity());
            ana.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-hat(&q)));
            assert!((num - ana).abs().max() < 1e-8);
        }
    }

    #[test]
    fn host_increment_is_negative_adjoint() {
        // T_th = T_tw T_hw⁻¹; a left increment on T_hw changes T_th by exp(−Ad(T_th) δ).
        let mut rng = TestRng::new(9);
        for _ in 0..30 {
            let t_tw = random_se3(&mut rng, 2.0, 3.0);
            let t_hw = random_se3(&mut rng, 2.0, 3.0);
            let t_th = t_tw * t_hw.inverse();
            let num = numeric_jacobian(
                |d: &Vector6<f64>| (t_tw * (Se3::exp(d) * t_hw).inverse() * t_th.inverse()).log(),
                &Vector6::zeros(),
                1e-6,
            );
            assert!((num + t_th.adjoint()).abs().max() < 1e-7);
        }
    }

    #[test]
    fn long_composition_chains_stay_unit() {
        let mut rng = TestRng::new(10);
        let mut t = random_se3(&mut rng, 1.0, 1.0);
        for _ in 0..10_000 {
            let a = random_se3(&mut rng, 0.1, 0.1);
            t = a * t * a.inverse() * a;
        }
        assert!((t.rotation.quaternion().norm() - 1.0).abs() < 1e-14);
        let r = t.rotation.matrix();
        assert!((r.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn from_matrix_rejects_non_rotations() {
        let mut m = Matrix4::identity();
        m[(0, 0)] = 2.0;
        assert!(Se3::from_matrix(&m).is_err());
        let mut m = Matrix4::identity();
        m[(0, 0)] = -1.0; // reflection
        assert!(Se3::from_matrix(&m).is_err());
        let mut m = Matrix4::identity();
        m[(3, 0)] = 1.0;
        assert!(Se3::from_matrix(&m).is_err());
        let mut m = Matrix4::identity();
        m[(1, 3)] = f64::NAN;
        assert!(Se3::from_matrix(&m).is_err());
        let t = Se3::exp(&Vector6::new(1.0, 2.0, 3.0, 0.3, -0.2, 0.1));
        let back = Se3::from_matrix(&t.matrix()).unwrap();
        assert!((back.matrix() - t.matrix()).abs().max() < 1e-12);
    }

    #[test]
    fn nearly_orthonormal_matrices_become_the_nearest_rotation() {
        let exact = So3::exp(&Vector3::new(0.4, -1.1, 0.7)).matrix();
        // A symmetric stretch keeps the nearest rotation exactly `exact`.
        let stretch = |e: f64| exact * Matrix3::from_diagonal(&Vector3::new(1.0 + e, 1.0 - e, 1.0 + 0.5 * e));
        let inside = stretch(0.4 * ROTATION_TOLERANCE);
        let r = So3::from_matrix(&inside).unwrap().matrix();
        assert!((r - exact).abs().max() < 1e-12, "{:e}", (r - exact).abs().max());
        assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-14);
        assert!(So3::from_matrix(&stretch(0.6 * ROTATION_TOLERANCE)).is_err());
    }
}
