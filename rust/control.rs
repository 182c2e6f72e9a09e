//! The local controller of each drone (eqs. 20–22, SPEC §3) and the X-configuration mixer
//! (SPEC §2): position loop → desired force → desired attitude → attitude PD → motor thrusts.

use nalgebra::{Quaternion, Vector3, Vector4};

use crate::dynamics::{RigidState, Wrench};
use crate::params::{DroneParams, Gains, G};

/// Position loop (eq. 20) and thrust direction (eq. 21): the desired force
/// F = m(a_c − g) with a_c = −K_p(p − p_d) − K_v(v − v_d), its horizontal part saturated so that
/// the tilt stays within the airframe's limit and its norm within T_max.
#[inline]
pub fn desired_force(
    s: &RigidState,
    p_d: &Vector3<f64>,
    v_d: &Vector3<f64>,
    kp: f64,
    kv: f64,
    dp: &DroneParams,
) -> Vector3<f64> {
    let a_c = -(s.p - p_d) * kp - (s.v - v_d) * kv;
    let mut f = a_c * dp.mass;
    f.z += dp.mass * G;
    // A quadrotor cannot push down: keep a small upward component so the direction is defined.
    let fz_min = 0.05 * dp.mass * G;
    if f.z < fz_min {
        f.z = fz_min;
    }
    // Tilt saturation: |F_xy| ≤ F_z·tan(tilt_max), the vertical component has priority.
    // Compared squared so the common, unsaturated case needs no square root.
    let fxy2 = f.x * f.x + f.y * f.y;
    let fxy_max = f.z * dp.tan_tilt;
    if fxy2 > fxy_max * fxy_max {
        let k = fxy_max / fxy2.sqrt();
        f.x *= k;
        f.y *= k;
    }
    let n = f.norm();
    if n > dp.thrust_max {
        f *= dp.thrust_max / n;
    }
    f
}

/// Desired attitude (eq. 21): the shortest rotation taking b = (0, 0, 1) onto F/‖F‖, composed
/// with the desired yaw ψ about the body z axis: q_d = q_tilt ⊗ q_z(ψ).
#[inline]
pub fn desired_attitude(f: &Vector3<f64>, yaw: f64) -> Quaternion<f64> {
    desired_attitude_with_norm(f, f.norm(), yaw)
}

/// [`desired_attitude`] given ‖F‖ = `n`. q' = (1 + b·f̂, b × f̂) with b × f̂ = (−f̂_y, f̂_x, 0) is,
/// up to the factor 1/n that normalisation removes, (n + F_z, −F_y, F_x, 0), whose norm is
/// √(2n(n + F_z)); F_z > 0 by construction, so this never divides by zero.
#[inline]
pub fn desired_attitude_with_norm(f: &Vector3<f64>, n: f64, yaw: f64) -> Quaternion<f64> {
    let w = n + f.z;
    let k = 1.0 / (2.0 * n * w).sqrt();
    let qt = Quaternion::new(w * k, -f.y * k, f.x * k, 0.0);
    if yaw == 0.0 {
        return qt;
    }
    let (sy, cy) = (0.5 * yaw).sin_cos();
    qt * Quaternion::new(cy, 0.0, 0.0, sy)
}

/// Attitude loop (eq. 22): PD on the rotation-vector error,
/// q_e = q_d* ⊗ q (sign flipped to the short way), τ = −K_q·2·vec(q_e) − K_ω·ω.
#[inline]
pub fn attitude_torque(
    q: &Quaternion<f64>,
    w: &Vector3<f64>,
    q_d: &Quaternion<f64>,
    dp: &DroneParams,
) -> Vector3<f64> {
    let mut qe = q_d.conjugate() * q;
    if qe.w < 0.0 {
        qe = -qe;
    }
    let e = qe.imag() * 2.0;
    -dp.k_att.component_mul(&e) - dp.k_rate.component_mul(w)
}

/// Body-rate loop of the `thrust_rates` action mode: τ = J·k·(ω_d − ω) + ω × Jω, i.e. a
/// first-order rate response of bandwidth k with the gyroscopic term cancelled.
#[inline]
pub fn rate_torque(w: &Vector3<f64>, w_d: &Vector3<f64>, k: f64, dp: &DroneParams) -> Vector3<f64> {
    let jw = dp.inertia.component_mul(w);
    dp.inertia.component_mul(&(w_d - w)) * k + w.cross(&jw)
}

/// Mixer: the desired wrench to four motor thrusts, each clipped to [0, T_max/4].
#[inline]
pub fn motor_commands(thrust: f64, torque: &Vector3<f64>, dp: &DroneParams) -> Vector4<f64> {
    let f = dp.unmix * Vector4::new(thrust, torque.x, torque.y, torque.z);
    f.map(|fi| fi.clamp(0.0, dp.motor_max))
}

/// The wrench the (clipped) motor thrusts actually produce.
#[inline]
pub fn applied_wrench(motors: &Vector4<f64>, dp: &DroneParams) -> Wrench {
    let w = dp.mix * motors;
    Wrench {
        thrust: w[0],
        torque: Vector3::new(w[1], w[2], w[3]),
    }
}

/// Mixer round trip in one go: the wrench that the motors produce for a desired wrench, and
/// the motor thrusts. When no motor saturates the desired wrench is produced exactly and the
/// second matrix product is skipped (the common case in flight).
#[inline]
pub fn mix_wrench(thrust: f64, torque: &Vector3<f64>, dp: &DroneParams) -> (Vector4<f64>, Wrench) {
    // The unmix matrix written out (motor order and signs as in `DroneParams::new`).
    let t0 = 0.25 * thrust;
    let tx = torque.x * dp.unmix_arm;
    let ty = torque.y * dp.unmix_arm;
    let tz = torque.z * dp.unmix_yaw;
    let f = Vector4::new(
        t0 - tx - ty + tz,
        t0 + tx + ty + tz,
        t0 + tx - ty - tz,
        t0 - tx + ty - tz,
    );
    if f.iter().all(|&fi| (0.0..=dp.motor_max).contains(&fi)) {
        return (
            f,
            Wrench {
                thrust,
                torque: *torque,
            },
        );
    }
    let m = f.map(|fi| fi.clamp(0.0, dp.motor_max));
    (m, applied_wrench(&m, dp))
}

/// First-order motor lag over `dt` (exact for a held command): f ← f + (f_cmd − f)(1 − e^{−dt/τ}).
#[inline]
pub fn motor_lag(actual: &Vector4<f64>, cmd: &Vector4<f64>, tau: f64, dt: f64) -> Vector4<f64> {
    if tau <= 0.0 {
        return *cmd;
    }
    let k = 1.0 - (-dt / tau).exp();
    actual + (cmd - actual) * k
}

/// Full position controller (eqs. 20–22): reference position (and velocity) to the desired
/// wrench, before the mixer.
#[inline]
pub fn position_control(
    s: &RigidState,
    p_d: &Vector3<f64>,
    v_d: &Vector3<f64>,
    yaw_d: f64,
    gains: &Gains,
    dp: &DroneParams,
) -> Wrench {
    let f = desired_force(s, p_d, v_d, gains.kp(), gains.kv(), dp);
    // F_th = ‖F‖ (eq. 21), already within T_max.
    let thrust = f.norm();
    let q_d = desired_attitude_with_norm(&f, thrust, yaw_d);
    Wrench {
        thrust,
        torque: attitude_torque(&s.q, &s.w, &q_d, dp),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::rk4_step;
    use crate::params::Airframe;

    /// Fly a 1 m step in x (and separately z) and return (settling time to 5 %, overshoot).
    fn step_response(af: &Airframe, axis: usize) -> (f64, f64) {
        let gains = Gains::default();
        let dp = DroneParams::new(af, &gains, 0.0, 1.0, 1.0, 1.0);
        let mut s = RigidState::at_rest(Vector3::new(0.0, 0.0, 1.0), 0.0);
        let mut target = s.p;
        target[axis] += 1.0;
        let dt = 0.005;
        let zero = Vector3::zeros();
        let mut settle = 0.0;
        let mut peak: f64 = 0.0;
        for k in 0..2000 {
            let w = position_control(&s, &target, &zero, 0.0, &gains, &dp);
            let (_, u) = mix_wrench(w.thrust, &w.torque, &dp);
            s = rk4_step(&s, &u, &zero, &zero, &dp, dt);
            let x = s.p[axis] - (target[axis] - 1.0);
            peak = peak.max(x);
            if (x - 1.0).abs() > 0.05 {
                settle = (k + 1) as f64 * dt;
            }
        }
        (settle, peak - 1.0)
    }

    #[test]
    fn position_step_settles_for_both_airframes() {
        for af in [Airframe::ardrone2(), Airframe::cf2x()] {
            for axis in [0, 2] {
                let (ts, os) = step_response(&af, axis);
                assert!(ts <= 4.0, "axis {axis}: settling {ts} s > 4 s");
                assert!(os <= 0.10, "axis {axis}: overshoot {os} > 10 %");
                assert!(ts > 0.5, "axis {axis}: settled implausibly fast ({ts} s)");
            }
        }
    }

    #[test]
    fn desired_attitude_points_body_z_along_force() {
        let f = Vector3::new(0.3, -0.2, 1.0);
        for yaw in [0.0, 0.7, -2.0] {
            let q = desired_attitude(&f, yaw);
            let bz = crate::dynamics::body_z(&q);
            assert!((bz - f.normalize()).norm() < 1e-12);
            assert!((q.norm() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn tilt_is_saturated() {
        let dp = DroneParams::new(&Airframe::ardrone2(), &Gains::default(), 0.0, 1.0, 1.0, 1.0);
        let s = RigidState::at_rest(Vector3::zeros(), 0.0);
        let far = Vector3::new(100.0, 0.0, 0.0);
        let f = desired_force(&s, &far, &Vector3::zeros(), 4.0, 3.2, &dp);
        let tilt = (f.x.hypot(f.y) / f.z).atan().to_degrees();
        assert!((tilt - 20.0).abs() < 1e-9, "tilt {tilt}");
        assert!(f.norm() <= dp.thrust_max + 1e-12);
    }

    #[test]
    fn mixer_round_trips_and_clips() {
        let dp = DroneParams::new(&Airframe::ardrone2(), &Gains::default(), 0.0, 1.0, 1.0, 1.0);
        let tau = Vector3::new(0.01, -0.02, 0.003);
        let m = motor_commands(dp.hover_thrust(), &tau, &dp);
        let w = applied_wrench(&m, &dp);
        assert!((w.thrust - dp.hover_thrust()).abs() < 1e-12);
        assert!((w.torque - tau).norm() < 1e-12);
        let (m2, w2) = mix_wrench(dp.hover_thrust(), &tau, &dp);
        assert!(
            (m2 - m).norm() < 1e-12,
            "closed form differs from the matrix inverse"
        );
        assert!((w2.torque - tau).norm() < 1e-12);
        // Saturated: the produced wrench is the clipped motors', not the desired one.
        let (m3, w3) = mix_wrench(10.0 * dp.thrust_max, &Vector3::zeros(), &dp);
        assert!(m3.iter().all(|&f| (f - dp.motor_max).abs() < 1e-12));
        assert!((w3.thrust - dp.thrust_max).abs() < 1e-9);
        let big = motor_commands(10.0 * dp.thrust_max, &Vector3::zeros(), &dp);
        assert!(big.iter().all(|&f| (f - dp.motor_max).abs() < 1e-12));
        let neg = motor_commands(-1.0, &Vector3::zeros(), &dp);
        assert!(neg.iter().all(|&f| f == 0.0));
    }

    #[test]
    fn attitude_loop_recovers_from_tilt() {
        let gains = Gains::default();
        let dp = DroneParams::new(&Airframe::ardrone2(), &gains, 0.0, 1.0, 1.0, 1.0);
        let mut s = RigidState::at_rest(Vector3::new(0.0, 0.0, 5.0), 0.0);
        s.q = *nalgebra::UnitQuaternion::from_euler_angles(0.4, -0.3, 0.0).quaternion();
        let zero = Vector3::zeros();
        let hold = s.p;
        for _ in 0..400 {
            let w = position_control(&s, &hold, &zero, 0.0, &gains, &dp);
            let (_, u) = mix_wrench(w.thrust, &w.torque, &dp);
            s = rk4_step(&s, &u, &zero, &zero, &dp, 0.005);
        }
        assert!(crate::dynamics::cos_tilt(&s.q) > (1.0f64).to_radians().cos());
    }

    #[test]
    fn motor_lag_converges_to_command() {
        let cmd = Vector4::new(1.0, 2.0, 0.0, 0.5);
        let mut m = Vector4::zeros();
        for _ in 0..200 {
            m = motor_lag(&m, &cmd, 0.02, 0.005);
        }
        assert!((m - cmd).norm() < 1e-9);
        let one = motor_lag(&Vector4::zeros(), &cmd, 0.02, 0.02);
        assert!((one[0] - (1.0 - (-1.0f64).exp())).abs() < 1e-12);
    }
}
