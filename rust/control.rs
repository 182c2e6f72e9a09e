//! The local controller of each drone (eqs. 20–22, SPEC §3) and the X-configuration mixer
//! (SPEC §2): position loop → desired force → desired attitude → attitude PD → motor thrusts.
//!
//! Like the integrator, the controller runs on packs of drones (one per SIMD lane); the
//! single-drone functions run the same code on one lane. Branches of the scalar law (floors,
//! saturations, the quaternion sign flip) are lane-wise selects.

use nalgebra::{Quaternion, Vector3, Vector4};

use crate::dynamics::{value_row, value_rows, Pack, PackPoint, PackWrench, RigidState, Wrench};
use crate::params::{DroneParams, Gains, G};
use crate::simd::{array, Lanes, MAX_LANES, X2};

/// The per-drone constants of the controller and mixer, packed.
#[derive(Debug, Clone, Copy)]
pub struct PackCtrl<V> {
    pub mass: V,
    pub thrust_max: V,
    pub tan_tilt: V,
    pub motor_max: V,
    pub k_att: [V; 3],
    pub k_rate: [V; 3],
    pub inertia: [V; 3],
    /// Motor lever arm/√2, m, and its mixer inverse 1/(4·arm/√2).
    pub arm: V,
    pub unmix_arm: V,
    /// Yaw torque per newton km/kf, m, and 1/(4·km/kf).
    pub yaw: V,
    pub unmix_yaw: V,
    /// cos and sin of half the desired heading ψ/2 (SPEC §3: q_d = q_tilt ⊗ q_z(ψ)).
    pub heading: [V; 2],
}

/// How many values per drone a [`PackCtrl`] holds.
pub const CTRL_VALUES: usize = 19;

impl<V: Lanes> PackCtrl<V> {
    /// One drone's values, in the order [`PackCtrl::from_values`] reads them.
    #[inline(always)]
    pub fn values(d: &DroneParams) -> [f64; CTRL_VALUES] {
        [
            d.mass,
            d.thrust_max,
            d.tan_tilt,
            d.motor_max,
            d.k_att.x,
            d.k_att.y,
            d.k_att.z,
            d.k_rate.x,
            d.k_rate.y,
            d.k_rate.z,
            d.inertia.x,
            d.inertia.y,
            d.inertia.z,
            0.25 / d.unmix_arm,
            d.unmix_arm,
            0.25 / d.unmix_yaw,
            d.unmix_yaw,
            d.heading_half[0],
            d.heading_half[1],
        ]
    }

    /// The pack of the drones' values transposed, value r of lane k at `rows[r·stride + k]`
    /// (in the order of [`PackCtrl::values`]).
    #[inline(always)]
    pub fn from_values(rows: &[f64], stride: usize) -> Self {
        // A macro, not a closure: a closure may stay a call outside the level's kernel.
        macro_rules! row {
            ($r:expr) => {
                value_row(rows, stride, $r)
            };
        }
        Self {
            mass: row!(0),
            thrust_max: row!(1),
            tan_tilt: row!(2),
            motor_max: row!(3),
            k_att: [row!(4), row!(5), row!(6)],
            k_rate: [row!(7), row!(8), row!(9)],
            inertia: [row!(10), row!(11), row!(12)],
            arm: row!(13),
            unmix_arm: row!(14),
            yaw: row!(15),
            unmix_yaw: row!(16),
            heading: [row!(17), row!(18)],
        }
    }

    /// Pack up to `V::N` drones' parameters (missing lanes repeat the first).
    #[inline(always)]
    pub fn gather(dp: &[&DroneParams]) -> Self {
        let rows = value_rows(dp, Self::values);
        Self::from_values(rows.as_flattened(), MAX_LANES)
    }
}

/// Position loop (eq. 20) and thrust direction (eq. 21) on a pack: the desired force
/// V = m(a_c − g) with a_c = −K_p(p − p_d) − K_v v (v_d = 0, SPEC §3), its vertical part at least
/// 5 % of the weight (a quadrotor cannot push down, and the direction must stay defined), its
/// horizontal part saturated at the tilt limit (the vertical component has priority), its norm
/// within T_max. `e_p` is the position error p − p_d ([`Pack::position_error`]).
#[inline(always)]
pub fn desired_force_pack<V: Lanes>(
    x: &[V; 13],
    e_p: &[V; 3],
    kp: V,
    kv: V,
    c: &PackCtrl<V>,
) -> [V; 3] {
    let mut f: [V; 3] = array(|k| (-e_p[k] * kp - x[3 + k] * kv) * c.mass);
    let weight = c.mass * V::splat(G);
    f[2] = (f[2] + weight).max(V::splat(0.05) * weight);
    // Compared squared so the unsaturated case needs no square root.
    let fxy2 = f[0] * f[0] + f[1] * f[1];
    let fxy_max = f[2] * c.tan_tilt;
    let tilted = fxy2.gt(fxy_max * fxy_max);
    if V::any(tilted) {
        let k = V::blend(tilted, fxy_max / fxy2.sqrt(), V::ONE);
        f[0] *= k;
        f[1] *= k;
    }
    let n2 = f[0] * f[0] + f[1] * f[1] + f[2] * f[2];
    let over = n2.gt(c.thrust_max * c.thrust_max);
    if V::any(over) {
        let k = V::blend(over, c.thrust_max / n2.sqrt(), V::ONE);
        for fk in &mut f {
            *fk *= k;
        }
    }
    f
}

/// Desired tilt (eq. 21) before the heading: the shortest rotation taking b = (0, 0, 1) onto
/// V/‖V‖. q' = (1 + b·f̂, b × f̂) with b × f̂ = (−f̂_y, f̂_x, 0) is, up to the factor 1/‖V‖ that
/// normalisation removes, (n + F_z, −F_y, F_x, 0), whose norm is √(2n(n + F_z)); F_z > 0, so this
/// never divides by zero. Returns (w, x, y) (z = 0).
#[inline(always)]
fn tilt_attitude_pack<V: Lanes>(f: &[V; 3], n: V) -> [V; 3] {
    let w = n + f[2];
    let k = V::ONE / (V::splat(2.0) * n * w).sqrt();
    [w * k, -f[1] * k, f[0] * k]
}

/// Attitude loop (eq. 22) on a pack, for q_d = (dw, dx, dy, dz): PD on the rotation-vector
/// error q_e = q_d* ⊗ q (sign flipped to the short way), τ = −K_q·2·vec(q_e) − K_ω·ω. The error
/// is in the body frame, so the roll/pitch torques act on the right axes at any yaw.
#[inline(always)]
fn attitude_torque_pack<V: Lanes>(x: &[V; 13], qd: &[V; 4], c: &PackCtrl<V>) -> [V; 3] {
    // q_d* = (a, b, cc, d)
    let (a, b, cc, d) = (qd[0], -qd[1], -qd[2], -qd[3]);
    let (w, qx, qy, qz) = (x[6], x[7], x[8], x[9]);
    // Hamilton product (a, b, cc, d) ⊗ (w, qx, qy, qz).
    let ew = a * w - b * qx - cc * qy - d * qz;
    let ex = a * qx + b * w + cc * qz - d * qy;
    let ey = a * qy + cc * w + d * qx - b * qz;
    let ez = a * qz + d * w + b * qy - cc * qx;
    // Sign flip to the short way round: the error's sign follows ew.
    let s = V::blend(ew.lt(V::ZERO), V::splat(-2.0), V::splat(2.0));
    let e = [ex * s, ey * s, ez * s];
    array(|k| -c.k_att[k] * e[k] - c.k_rate[k] * x[10 + k])
}

/// The desired attitude q_d = q_tilt ⊗ q_z(ψ) (eq. 21) from the tilt (w, x, y, 0) and the
/// heading's half-angle (cos, sin): the body z axis stays on the thrust direction.
#[inline(always)]
fn with_heading_pack<V: Lanes>(t: &[V; 3], h: &[V; 2]) -> [V; 4] {
    let (ch, sh) = (h[0], h[1]);
    [
        t[0] * ch,
        t[1] * ch + t[2] * sh,
        t[2] * ch - t[1] * sh,
        t[0] * sh,
    ]
}

/// The full position controller (eqs. 20–22) on a pack: reference positions to the desired
/// wrench, before the mixer. F_th = ‖V‖ (eq. 21).
#[inline(always)]
pub fn position_control_pack<V: Lanes>(
    x: &[V; 13],
    e_p: &[V; 3],
    kp: V,
    kv: V,
    c: &PackCtrl<V>,
) -> PackWrench<V> {
    let f = desired_force_pack(x, e_p, kp, kv, c);
    let n = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
    let qd = with_heading_pack(&tilt_attitude_pack(&f, n), &c.heading);
    PackWrench {
        thrust: n,
        torque: attitude_torque_pack(x, &qd, c),
    }
}

/// Body-rate loop of the `thrust_rates` action mode on a pack: τ = J·k·(ω_d − ω) + ω × Jω, a
/// first-order rate response of bandwidth k with the gyroscopic term cancelled.
#[inline(always)]
pub fn rate_torque_pack<V: Lanes>(x: &[V; 13], w_d: &[V; 3], k: V, c: &PackCtrl<V>) -> [V; 3] {
    let w = [x[10], x[11], x[12]];
    let jw: [V; 3] = array(|i| c.inertia[i] * w[i]);
    let cross = [
        w[1] * jw[2] - w[2] * jw[1],
        w[2] * jw[0] - w[0] * jw[2],
        w[0] * jw[1] - w[1] * jw[0],
    ];
    array(|i| c.inertia[i] * (w_d[i] - w[i]) * k + cross[i])
}

/// Mixer on a pack: the desired wrench to four motor thrusts, each clipped to [0, T_max/4]
/// (the X mixer's inverse written out: motor k at (±, ±)·arm/√2 with drag-torque sign ±, order
/// as in `DroneParams::new`).
#[inline(always)]
pub fn motor_commands_pack<V: Lanes>(u: &PackWrench<V>, c: &PackCtrl<V>) -> [V; 4] {
    let t0 = V::splat(0.25) * u.thrust;
    let tx = u.torque[0] * c.unmix_arm;
    let ty = u.torque[1] * c.unmix_arm;
    let tz = u.torque[2] * c.unmix_yaw;
    let clip = |f: V| f.max(V::ZERO).min(c.motor_max);
    [
        clip(t0 - tx - ty + tz),
        clip(t0 + tx + ty + tz),
        clip(t0 + tx - ty - tz),
        clip(t0 - tx + ty - tz),
    ]
}

/// The wrench that four motor thrusts produce (the X mixer written out).
#[inline(always)]
pub fn applied_wrench_pack<V: Lanes>(m: &[V; 4], c: &PackCtrl<V>) -> PackWrench<V> {
    PackWrench {
        thrust: m[0] + m[1] + m[2] + m[3],
        torque: [
            c.arm * (-m[0] + m[1] + m[2] - m[3]),
            -c.arm * (m[0] - m[1] + m[2] - m[3]),
            c.yaw * (m[0] + m[1] - m[2] - m[3]),
        ],
    }
}

/// First-order motor lag over one step with gain k = 1 − e^{−dt/τ} (exact for a held command).
#[inline(always)]
pub fn motor_lag_pack<V: Lanes>(actual: &[V; 4], cmd: &[V; 4], k: V) -> [V; 4] {
    array(|i| actual[i] + (cmd[i] - actual[i]) * k)
}

// --- single-drone forms: the pack code on one lane ------------------------------------------

type F = X2;

fn one(s: &RigidState) -> Pack<F> {
    Pack::gather(std::slice::from_ref(s))
}

fn splat3(v: &Vector3<f64>) -> [F; 3] {
    [F::splat(v.x), F::splat(v.y), F::splat(v.z)]
}

fn lane0(v: F) -> f64 {
    v.lane(0)
}

/// Desired force of eqs. 20–21 for one drone (v_d = 0).
pub fn desired_force(
    s: &RigidState,
    p_d: &Vector3<f64>,
    kp: f64,
    kv: f64,
    dp: &DroneParams,
) -> Vector3<f64> {
    let pack = one(s);
    let f = desired_force_pack(
        &pack.x,
        &pack.position_error(&PackPoint::gather(&[*p_d])),
        F::splat(kp),
        F::splat(kv),
        &PackCtrl::<F>::gather(&[dp]),
    );
    Vector3::new(lane0(f[0]), lane0(f[1]), lane0(f[2]))
}

/// Desired attitude (eq. 21): the shortest rotation taking b onto F/‖F‖, composed with the
/// desired yaw ψ about the body z axis: q_d = q_tilt ⊗ q_z(ψ).
pub fn desired_attitude(f: &Vector3<f64>, yaw: f64) -> Quaternion<f64> {
    let t = tilt_attitude_pack(&splat3(f), F::splat(f.norm()));
    let (sy, cy) = (0.5 * yaw).sin_cos();
    let q = with_heading_pack(&t, &[F::splat(cy), F::splat(sy)]);
    Quaternion::new(lane0(q[0]), lane0(q[1]), lane0(q[2]), lane0(q[3]))
}

/// The position controller (eqs. 20–22) of one drone, before the mixer.
pub fn position_control(
    s: &RigidState,
    p_d: &Vector3<f64>,
    gains: &Gains,
    dp: &DroneParams,
) -> Wrench {
    let pack = one(s);
    let u = position_control_pack(
        &pack.x,
        &pack.position_error(&PackPoint::gather(&[*p_d])),
        F::splat(gains.kp()),
        F::splat(gains.kv()),
        &PackCtrl::<F>::gather(&[dp]),
    );
    Wrench {
        thrust: lane0(u.thrust),
        torque: Vector3::new(lane0(u.torque[0]), lane0(u.torque[1]), lane0(u.torque[2])),
    }
}

/// Mixer round trip of one drone: the (clipped) motor thrusts for a desired wrench, and the
/// wrench they produce.
pub fn mix_wrench(thrust: f64, torque: &Vector3<f64>, dp: &DroneParams) -> (Vector4<f64>, Wrench) {
    let c = PackCtrl::<F>::gather(&[dp]);
    let m = motor_commands_pack(
        &PackWrench {
            thrust: F::splat(thrust),
            torque: splat3(torque),
        },
        &c,
    );
    let u = applied_wrench_pack(&m, &c);
    (
        Vector4::new(lane0(m[0]), lane0(m[1]), lane0(m[2]), lane0(m[3])),
        Wrench {
            thrust: lane0(u.thrust),
            torque: Vector3::new(lane0(u.torque[0]), lane0(u.torque[1]), lane0(u.torque[2])),
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::rk4_step;
    use crate::params::Airframe;

    /// Fly a 1 m step along `axis` starting at yaw `yaw0` while the attitude loop holds
    /// `heading`; return (settling time to 5 %, overshoot), both measured along the step.
    /// Runs the batch kernel's pack code on lane 0 of `V` (f64 or f32 lanes), the state read
    /// back and re-packed every 20 substeps as the batch does once per env step.
    fn step_response_at<V: Lanes>(
        af: &Airframe,
        axis: usize,
        yaw0: f64,
        heading: f64,
    ) -> (f64, f64) {
        let gains = Gains::default();
        let dp = DroneParams::new(af, &gains, 0.0, 1.0, 1.0, 1.0).with_heading(heading);
        let s = RigidState::at_rest(Vector3::new(0.0, 0.0, 1.0), yaw0);
        let mut target = s.p;
        target[axis] += 1.0;
        let dt = 0.005;
        let c = PackCtrl::<V>::gather(&[&dp]);
        let pp = crate::dynamics::PackParams::<V>::gather(&[&dp]);
        let p_d = crate::dynamics::PackPoint::<V>::gather(&[target]);
        let (kp, kv) = (V::splat(gains.kp()), V::splat(gains.kv()));
        let zero = [V::ZERO; 3];
        let mut pack = Pack::<V>::gather(&[s]);
        let mut settle = 0.0;
        let mut peak: f64 = 0.0;
        for k in 0..2000 {
            let w = position_control_pack(&pack.x, &pack.position_error(&p_d), kp, kv, &c);
            let u = applied_wrench_pack(&motor_commands_pack(&w, &c), &c);
            pack = crate::dynamics::rk4_pack(&pack, &u, &zero, &zero, &pp, dt);
            let s = pack.lane(0);
            if (k + 1) % 20 == 0 {
                pack = Pack::gather(&[s]);
            }
            let x = s.p[axis] - (target[axis] - 1.0);
            // Off-axis drift counts too: a wrong-frame attitude error pushes sideways.
            let off = (s.p - target).norm() - (x - 1.0).abs();
            peak = peak.max(x);
            if (x - 1.0).abs() > 0.05 || off > 0.05 {
                settle = (k + 1) as f64 * dt;
            }
        }
        (settle, peak - 1.0)
    }

    /// `step_response_at` on f64 lanes and on f32 lanes, the physics tests' two kernels.
    fn both(af: &Airframe, axis: usize, yaw0: f64, heading: f64) -> [(f64, f64); 2] {
        [
            step_response_at::<X2>(af, axis, yaw0, heading),
            step_response_at::<crate::simd::F4>(af, axis, yaw0, heading),
        ]
    }

    #[test]
    fn position_step_is_the_same_at_any_yaw() {
        // SPEC §3: q_e = q_d* ⊗ q is the body-frame error, so a drone flies the same step
        // whatever way it faces: held at its own yaw, and while turning to heading 0.
        use std::f64::consts::PI;
        for af in [Airframe::ardrone2(), Airframe::cf2x()] {
            for axis in [0, 1] {
                let at0 = both(&af, axis, 0.0, 0.0);
                for yaw in [PI / 2.0, PI, -3.0 * PI / 4.0, 2.6] {
                    let held = both(&af, axis, yaw, yaw);
                    let turning = both(&af, axis, yaw, 0.0);
                    for (lanes, ((ts0, os0), ((ts, os), (tt, ot)))) in ["f64", "f32"]
                        .iter()
                        .zip(at0.iter().zip(held.iter().zip(turning.iter())))
                    {
                        // Held at its own yaw: the same response within 5 %.
                        assert!(
                            (ts - ts0).abs() <= 0.05 * ts0
                                && (os - os0).abs() <= 0.05 * os0.max(0.01),
                            "{lanes}, axis {axis}, yaw {yaw}: settles in {ts} s with overshoot \
                             {os}; at yaw 0: {ts0} s, {os0}"
                        );
                        // Turning to heading 0 while it steps: the yaw manoeuvre shares the
                        // motors, so it may take a little longer, but it must not fly off (the
                        // old q ⊗ q_d* error reversed roll and pitch near yaw π).
                        println!(
                            "{lanes} axis {axis} yaw {yaw:+.3} turning to 0: {tt:.3} s, {ot:.4}"
                        );
                        assert!(
                            *tt <= 1.2 * ts0 && *ot <= 0.02,
                            "{lanes}, axis {axis}, yaw {yaw} turning to 0: settles in {tt} s with \
                             overshoot {ot}; at yaw 0: {ts0} s, {os0}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn heading_is_reached_and_held() {
        let gains = Gains::default();
        let psi = 2.0;
        let dp =
            DroneParams::new(&Airframe::ardrone2(), &gains, 0.0, 1.0, 1.0, 1.0).with_heading(psi);
        let mut s = RigidState::at_rest(Vector3::new(0.0, 0.0, 1.0), -1.0);
        let hold = s.p;
        let zero = Vector3::zeros();
        for _ in 0..600 {
            let w = position_control(&s, &hold, &gains, &dp);
            let (_, u) = mix_wrench(w.thrust, &w.torque, &dp);
            s = rk4_step(&s, &u, &zero, &zero, &dp, 0.005);
        }
        let yaw = 2.0 * s.q.k.atan2(s.q.w);
        assert!((yaw - psi).abs() < 1e-3, "yaw {yaw}, wanted {psi}");
        assert!(
            (s.p - hold).norm() < 1e-3,
            "drifted {} m",
            (s.p - hold).norm()
        );
    }

    #[test]
    fn position_step_settles_for_both_airframes() {
        for af in [Airframe::ardrone2(), Airframe::cf2x()] {
            for axis in [0, 2] {
                let [(ts, os), (ts32, os32)] = both(&af, axis, 0.0, 0.0);
                assert!(ts <= 4.0, "axis {axis}: settling {ts} s > 4 s");
                assert!(os <= 0.10, "axis {axis}: overshoot {os} > 10 %");
                assert!(ts > 0.5, "axis {axis}: settled implausibly fast ({ts} s)");
                // The f32 kernel flies the same step: within a substep and 1e-4 of overshoot.
                assert!(
                    (ts32 - ts).abs() <= 0.005 + 1e-12 && (os32 - os).abs() < 1e-4,
                    "axis {axis}: f32 settles in {ts32} s with overshoot {os32}, f64 {ts} s, {os}"
                );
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
        let f = desired_force(&s, &far, 4.0, 3.2, &dp);
        let tilt = (f.x.hypot(f.y) / f.z).atan().to_degrees();
        assert!((tilt - 20.0).abs() < 1e-9, "tilt {tilt}");
        assert!(f.norm() <= dp.thrust_max + 1e-12);
    }

    #[test]
    fn mixer_round_trips_and_clips() {
        let dp = DroneParams::new(&Airframe::ardrone2(), &Gains::default(), 0.0, 1.0, 1.0, 1.0);
        let tau = Vector3::new(0.01, -0.02, 0.003);
        let (m, w) = mix_wrench(dp.hover_thrust(), &tau, &dp);
        assert!((w.thrust - dp.hover_thrust()).abs() < 1e-12);
        assert!((w.torque - tau).norm() < 1e-12);
        // The closed form is the inverse of the mixer matrix.
        let f = dp.unmix * Vector4::new(dp.hover_thrust(), tau.x, tau.y, tau.z);
        assert!(
            (f - m).norm() < 1e-12,
            "closed form differs from the matrix inverse"
        );
        let back = dp.mix * m;
        assert!((back[0] - w.thrust).abs() < 1e-12 && (back[3] - w.torque.z).abs() < 1e-12);
        // Saturated: the produced wrench is the clipped motors', not the desired one.
        let (m3, w3) = mix_wrench(10.0 * dp.thrust_max, &Vector3::zeros(), &dp);
        assert!(m3.iter().all(|&f| (f - dp.motor_max).abs() < 1e-12));
        assert!((w3.thrust - dp.thrust_max).abs() < 1e-9);
        let (neg, _) = mix_wrench(-1.0, &Vector3::zeros(), &dp);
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
            let w = position_control(&s, &hold, &gains, &dp);
            let (_, u) = mix_wrench(w.thrust, &w.torque, &dp);
            s = rk4_step(&s, &u, &zero, &zero, &dp, 0.005);
        }
        assert!(crate::dynamics::cos_tilt(&s.q) > (1.0f64).to_radians().cos());
    }

    #[test]
    fn motor_lag_converges_to_command() {
        let cmd = [1.0, 2.0, 0.0, 0.5].map(F::splat);
        let k = F::splat(1.0 - (-0.005f64 / 0.02).exp());
        let mut m = [F::ZERO; 4];
        for _ in 0..200 {
            m = motor_lag_pack(&m, &cmd, k);
        }
        assert!((0..4).all(|i| (lane0(m[i]) - lane0(cmd[i])).abs() < 1e-9));
        let one_tau = motor_lag_pack(&[F::ZERO; 4], &cmd, F::splat(1.0 - (-1.0f64).exp()));
        assert!((lane0(one_tau[0]) - (1.0 - (-1.0f64).exp())).abs() < 1e-12);
    }
}
