//! Rigid-body quadrotor dynamics (eq. 19) and its RK4 integrator (SPEC §2). Pure functions of
//! state, parameters and inputs.
//!
//! ```text
//! ṗ = v
//! v̇ = q ⊗ (b·F_th/m) ⊗ q* + g + f_ext/m
//! q̇ = ½ q ⊗ (0, ω)
//! ω̇ = J⁻¹ (τ − ω × Jω)
//! ```

use nalgebra::{Quaternion, Vector3};

use crate::params::{DroneParams, G};

/// One drone's rigid-body state. `q` is a Hamilton unit quaternion (w, x, y, z) rotating body
/// vectors into the world frame; `w` is the body-frame angular velocity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidState {
    /// Position, world, m.
    pub p: Vector3<f64>,
    /// Velocity, world, m/s.
    pub v: Vector3<f64>,
    /// Attitude, body → world.
    pub q: Quaternion<f64>,
    /// Angular velocity, body, rad/s.
    pub w: Vector3<f64>,
}

impl RigidState {
    pub fn at_rest(p: Vector3<f64>, yaw: f64) -> Self {
        let (s, c) = (0.5 * yaw).sin_cos();
        Self {
            p,
            v: Vector3::zeros(),
            q: Quaternion::new(c, 0.0, 0.0, s),
            w: Vector3::zeros(),
        }
    }
}

/// Time derivative of a [`RigidState`].
#[derive(Debug, Clone, Copy)]
struct Deriv {
    dp: Vector3<f64>,
    dv: Vector3<f64>,
    dq: Quaternion<f64>,
    dw: Vector3<f64>,
}

/// Inputs held constant over one integration step.
#[derive(Debug, Clone, Copy)]
pub struct Wrench {
    /// Collective thrust along body +z, N.
    pub thrust: f64,
    /// Body torque, N·m.
    pub torque: Vector3<f64>,
}

/// Body +z axis in the world frame: the third column of R(q). This is q ⊗ b ⊗ q* for
/// b = (0, 0, 1) written out, which is all eq. 19 needs of the rotation.
#[inline]
pub fn body_z(q: &Quaternion<f64>) -> Vector3<f64> {
    let (w, x, y, z) = (q.w, q.i, q.j, q.k);
    Vector3::new(
        2.0 * (x * z + w * y),
        2.0 * (y * z - w * x),
        1.0 - 2.0 * (x * x + y * y),
    )
}

#[inline]
fn derivative(
    s: &RigidState,
    u: &Wrench,
    f_ext: &Vector3<f64>,
    wind: &Vector3<f64>,
    dp: &DroneParams,
) -> Deriv {
    let inv_m = 1.0 / dp.mass;
    // Linear drag on the air-relative velocity (SPEC §2, f_ext).
    let drag = -dp.drag.component_mul(&(s.v - wind));
    let mut dv = body_z(&s.q) * (u.thrust * inv_m) + (f_ext + drag) * inv_m;
    dv.z -= G;
    // q̇ = ½ q ⊗ (0, ω)
    let dq = s.q * Quaternion::from_imag(s.w) * 0.5;
    let jw = dp.inertia.component_mul(&s.w);
    let dw = (u.torque - s.w.cross(&jw)).component_mul(&dp.inv_inertia);
    Deriv {
        dp: s.v,
        dv,
        dq,
        dw,
    }
}

#[inline]
fn advance(s: &RigidState, d: &Deriv, h: f64) -> RigidState {
    RigidState {
        p: s.p + d.dp * h,
        v: s.v + d.dv * h,
        q: s.q + d.dq * h,
        w: s.w + d.dw * h,
    }
}

/// One classical RK4 step of eq. 19 with the wrench and external force held constant, then
/// the quaternion renormalised (SPEC §2).
#[inline]
pub fn rk4_step(
    s: &RigidState,
    u: &Wrench,
    f_ext: &Vector3<f64>,
    wind: &Vector3<f64>,
    dp: &DroneParams,
    dt: f64,
) -> RigidState {
    let k1 = derivative(s, u, f_ext, wind, dp);
    let k2 = derivative(&advance(s, &k1, 0.5 * dt), u, f_ext, wind, dp);
    let k3 = derivative(&advance(s, &k2, 0.5 * dt), u, f_ext, wind, dp);
    let k4 = derivative(&advance(s, &k3, dt), u, f_ext, wind, dp);
    let c = dt / 6.0;
    let mut q = s.q + (k1.dq + (k2.dq + k3.dq) * 2.0 + k4.dq) * c;
    let norm = q.norm();
    q /= norm;
    RigidState {
        p: s.p + (k1.dp + (k2.dp + k3.dp) * 2.0 + k4.dp) * c,
        v: s.v + (k1.dv + (k2.dv + k3.dv) * 2.0 + k4.dv) * c,
        q,
        w: s.w + (k1.dw + (k2.dw + k3.dw) * 2.0 + k4.dw) * c,
    }
}

/// Cosine of the tilt (angle between body z and world z).
#[inline]
pub fn cos_tilt(q: &Quaternion<f64>) -> f64 {
    1.0 - 2.0 * (q.i * q.i + q.j * q.j)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::{Airframe, Gains};

    fn params(af: &Airframe) -> DroneParams {
        DroneParams::new(af, &Gains::default(), 0.0, 1.0, 1.0, 1.0)
    }

    fn no_drag() -> Airframe {
        Airframe {
            drag: [0.0; 3],
            ..Airframe::ardrone2()
        }
    }

    #[test]
    fn hover_thrust_holds_position() {
        let dp = params(&Airframe::ardrone2());
        let mut s = RigidState::at_rest(Vector3::new(1.0, 2.0, 1.0), 0.3);
        let u = Wrench {
            thrust: dp.hover_thrust(),
            torque: Vector3::zeros(),
        };
        let z = Vector3::zeros();
        let p0 = s.p;
        for _ in 0..2000 {
            s = rk4_step(&s, &u, &z, &z, &dp, 0.005);
        }
        let drift = (s.p - p0).norm();
        assert!(drift < 1e-3, "hover drifted {drift} m in 10 s");
    }

    #[test]
    fn free_fall_matches_half_g_t_squared() {
        let dp = params(&no_drag());
        let mut s = RigidState::at_rest(Vector3::new(0.0, 0.0, 100.0), 0.0);
        let u = Wrench {
            thrust: 0.0,
            torque: Vector3::zeros(),
        };
        let z = Vector3::zeros();
        let steps = 400;
        let dt = 0.005;
        for _ in 0..steps {
            s = rk4_step(&s, &u, &z, &z, &dp, dt);
        }
        let t = steps as f64 * dt;
        let fall = 100.0 - s.p.z;
        let expected = 0.5 * G * t * t;
        assert!(
            ((fall - expected) / expected).abs() < 1e-6,
            "fell {fall} m, expected {expected}"
        );
        assert!(((s.v.z + G * t) / (G * t)).abs() < 1e-6);
    }

    #[test]
    fn quaternion_norm_stays_unit() {
        let dp = params(&Airframe::ardrone2());
        let mut s = RigidState::at_rest(Vector3::zeros(), 0.0);
        s.w = Vector3::new(3.0, -2.0, 5.0);
        let u = Wrench {
            thrust: dp.hover_thrust(),
            torque: Vector3::new(1e-4, -2e-4, 5e-5),
        };
        let z = Vector3::zeros();
        let mut worst: f64 = 0.0;
        for _ in 0..100_000 {
            s = rk4_step(&s, &u, &z, &z, &dp, 0.005);
            worst = worst.max((s.q.norm() - 1.0).abs());
        }
        assert!(worst < 1e-6, "quaternion norm deviated by {worst}");
    }

    #[test]
    fn torque_free_spin_conserves_momentum_and_energy() {
        let dp = params(&no_drag());
        let mut s = RigidState::at_rest(Vector3::zeros(), 0.0);
        // Asymmetric J with a spin off every principal axis: the motion is non-trivial.
        s.w = Vector3::new(2.0, 1.0, -3.0);
        let u = Wrench {
            thrust: 0.0,
            torque: Vector3::zeros(),
        };
        let z = Vector3::zeros();
        let l = |s: &RigidState| dp.inertia.component_mul(&s.w).norm();
        let e = |s: &RigidState| 0.5 * s.w.dot(&dp.inertia.component_mul(&s.w));
        let (l0, e0) = (l(&s), e(&s));
        // World-frame angular momentum R(q)·Jω is conserved as a vector too.
        let lw = |s: &RigidState| {
            let jw = dp.inertia.component_mul(&s.w);
            let r = nalgebra::UnitQuaternion::from_quaternion(s.q);
            r * jw
        };
        let lw0 = lw(&s);
        for _ in 0..2000 {
            s = rk4_step(&s, &u, &z, &z, &dp, 0.005);
        }
        assert!(((l(&s) - l0) / l0).abs() < 1e-6, "|Jω| drift");
        assert!(((e(&s) - e0) / e0).abs() < 1e-6, "energy drift");
        assert!(
            (lw(&s) - lw0).norm() / lw0.norm() < 1e-6,
            "world momentum drift"
        );
        // The spin really did move: ω changed direction.
        assert!((s.w - Vector3::new(2.0, 1.0, -3.0)).norm() > 0.1);
    }

    #[test]
    fn body_z_matches_full_rotation() {
        let q = nalgebra::UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
        let bz = body_z(q.quaternion());
        let full = q * Vector3::z();
        assert!((bz - full).norm() < 1e-12);
    }
}
