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

/// q̇ = ½ q ⊗ (0, ω), written out: the pure-vector factor saves a quarter of the products.
#[inline]
fn half_q_omega(q: &Quaternion<f64>, w: &Vector3<f64>) -> Quaternion<f64> {
    let (qw, qx, qy, qz) = (q.w, q.i, q.j, q.k);
    Quaternion::new(
        -0.5 * (qx * w.x + qy * w.y + qz * w.z),
        0.5 * (qw * w.x + qy * w.z - qz * w.y),
        0.5 * (qw * w.y + qz * w.x - qx * w.z),
        0.5 * (qw * w.z + qx * w.y - qy * w.x),
    )
}

/// The state as one flat array (p, v, q, ω), so that RK4's stage sums are plain loops.
type Flat = [f64; 13];

#[inline]
fn flatten(s: &RigidState) -> Flat {
    [
        s.p.x, s.p.y, s.p.z, s.v.x, s.v.y, s.v.z, s.q.w, s.q.i, s.q.j, s.q.k, s.w.x, s.w.y, s.w.z,
    ]
}

/// Everything in eq. 19 that is constant over one step, folded once per step.
struct StepConsts {
    /// F_th / m, m/s².
    thrust_accel: f64,
    /// Drag coefficient / m per axis, 1/s.
    drag_rate: [f64; 3],
    /// g + (f_ext + c_d ⊙ wind)/m: the velocity-independent acceleration, m/s².
    accel: [f64; 3],
    /// τ ⊘ J, rad/s².
    torque_accel: [f64; 3],
    /// Euler's coefficients for diagonal J: ω̇_x = τ_x/J_x + ω_y ω_z (J_y − J_z)/J_x, etc.
    euler: [f64; 3],
}

impl StepConsts {
    #[inline]
    fn new(u: &Wrench, f_ext: &Vector3<f64>, wind: &Vector3<f64>, dp: &DroneParams) -> Self {
        let im = dp.inv_mass;
        let j = &dp.inertia;
        let a = |k: usize| (f_ext[k] + dp.drag[k] * wind[k]) * im;
        Self {
            thrust_accel: u.thrust * im,
            drag_rate: [dp.drag.x * im, dp.drag.y * im, dp.drag.z * im],
            accel: [a(0), a(1), a(2) - G],
            torque_accel: [
                u.torque.x * dp.inv_inertia.x,
                u.torque.y * dp.inv_inertia.y,
                u.torque.z * dp.inv_inertia.z,
            ],
            euler: [
                (j.y - j.z) * dp.inv_inertia.x,
                (j.z - j.x) * dp.inv_inertia.y,
                (j.x - j.y) * dp.inv_inertia.z,
            ],
        }
    }
}

/// Eq. 19 on the flat state, with linear drag on the air-relative velocity (SPEC §2, f_ext).
#[inline]
fn derivative(x: &Flat, c: &StepConsts) -> Flat {
    let q = Quaternion::new(x[6], x[7], x[8], x[9]);
    let w = Vector3::new(x[10], x[11], x[12]);
    let bz = body_z(&q);
    let dq = half_q_omega(&q, &w);
    [
        x[3],
        x[4],
        x[5],
        bz.x * c.thrust_accel - c.drag_rate[0] * x[3] + c.accel[0],
        bz.y * c.thrust_accel - c.drag_rate[1] * x[4] + c.accel[1],
        bz.z * c.thrust_accel - c.drag_rate[2] * x[5] + c.accel[2],
        dq.w,
        dq.i,
        dq.j,
        dq.k,
        c.torque_accel[0] + c.euler[0] * w.y * w.z,
        c.torque_accel[1] + c.euler[1] * w.z * w.x,
        c.torque_accel[2] + c.euler[2] * w.x * w.y,
    ]
}

#[inline]
fn axpy(x: &Flat, k: &Flat, h: f64) -> Flat {
    let mut y = *x;
    for i in 0..13 {
        y[i] += h * k[i];
    }
    y
}

/// One classical RK4 step of eq. 19 with the wrench and external force held constant, then
/// the quaternion renormalised (SPEC §2). J is diagonal (principal axes), so ω × Jω is
/// written as Euler's equations.
#[inline]
pub fn rk4_step(
    s: &RigidState,
    u: &Wrench,
    f_ext: &Vector3<f64>,
    wind: &Vector3<f64>,
    dp: &DroneParams,
    dt: f64,
) -> RigidState {
    let c = StepConsts::new(u, f_ext, wind, dp);
    let x = flatten(s);
    let k1 = derivative(&x, &c);
    let k2 = derivative(&axpy(&x, &k1, 0.5 * dt), &c);
    let k3 = derivative(&axpy(&x, &k2, 0.5 * dt), &c);
    let k4 = derivative(&axpy(&x, &k3, dt), &c);
    let h6 = dt / 6.0;
    let mut y = x;
    for i in 0..13 {
        y[i] += h6 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]);
    }
    let q = Quaternion::new(y[6], y[7], y[8], y[9]);
    RigidState {
        p: Vector3::new(y[0], y[1], y[2]),
        v: Vector3::new(y[3], y[4], y[5]),
        // One division, four products: cheaper than dividing each component.
        q: q * (1.0 / q.norm()),
        w: Vector3::new(y[10], y[11], y[12]),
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
    fn quaternion_rate_matches_product() {
        let q = *nalgebra::UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1).quaternion();
        let w = Vector3::new(0.7, -1.3, 2.1);
        let full = q * Quaternion::from_imag(w) * 0.5;
        assert!((half_q_omega(&q, &w) - full).norm() < 1e-15);
    }

    #[test]
    fn body_z_matches_full_rotation() {
        let q = nalgebra::UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
        let bz = body_z(q.quaternion());
        let full = q * Vector3::z();
        assert!((bz - full).norm() < 1e-12);
    }
}
