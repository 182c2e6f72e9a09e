//! Rigid-body quadrotor dynamics (eq. 19) and its RK4 integrator (SPEC §2). Pure functions of
//! state, parameters and inputs.
//!
//! ```text
//! ṗ = v
//! v̇ = q ⊗ (b·F_th/m) ⊗ q* + g + f_ext/m
//! q̇ = ½ q ⊗ (0, ω)
//! ω̇ = J⁻¹ (τ − ω × Jω)
//! ```
//!
//! The integrator works on packs of drones, one per SIMD lane of a [`Lanes`] vector (the
//! batch's hot path, compiled for each SIMD level, `crate::simd`); the single-drone
//! [`rk4_step`] runs the same code on a baseline pack holding one drone, so there is one
//! implementation of the equations.

use nalgebra::{Quaternion, Vector3};

use crate::params::{DroneParams, G};
use crate::simd::{array, Lanes, MAX_LANES, X2};

/// One drone's rigid-body state. `q` is a Hamilton unit quaternion (w, x, y, z) rotating body
/// vectors into the world frame; `w` is the body-frame angular velocity.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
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

/// Cosine of the tilt (angle between body z and world z).
#[inline]
pub fn cos_tilt(q: &Quaternion<f64>) -> f64 {
    1.0 - 2.0 * (q.i * q.i + q.j * q.j)
}

/// The states of a pack of drones, flat as (p, v, q = (w, x, y, z), ω), one drone per lane.
///
/// With narrow (f32) lanes a component is the pair `x + lo`: `x` at the lanes' precision,
/// which the equations read, and in `lo` what rounding to it dropped, accumulated exactly by
/// [`rk4_pack`]'s two-sum. The state therefore keeps ~48 bits however small an increment is
/// against its value (a position's 5 ms step against its tens of metres, a fall's velocity),
/// while every derivative and the controller are f32 arithmetic. With f64 lanes `lo` is zero
/// and never read.
#[derive(Debug, Clone, Copy)]
pub struct Pack<V> {
    pub x: [V; 13],
    pub lo: [V; 13],
}

impl RigidState {
    /// The state flat as (p, v, q = (w, x, y, z), ω): a [`Pack`]'s layout.
    #[inline(always)]
    pub fn flat(&self) -> [f64; 13] {
        let s = self;
        [
            s.p.x, s.p.y, s.p.z, s.v.x, s.v.y, s.v.z, s.q.w, s.q.i, s.q.j, s.q.k, s.w.x, s.w.y,
            s.w.z,
        ]
    }
}

impl RigidState {
    /// Column k of states flat as [`RigidState::flat`] and transposed (component i at
    /// `rows[i][k]`, as [`Pack::rows_into`] writes them).
    #[inline(always)]
    pub fn from_column(rows: &[[f64; MAX_LANES]; 13], k: usize) -> Self {
        let f = |i: usize| rows[i][k];
        Self {
            p: Vector3::new(f(0), f(1), f(2)),
            v: Vector3::new(f(3), f(4), f(5)),
            q: Quaternion::new(f(6), f(7), f(8), f(9)),
            w: Vector3::new(f(10), f(11), f(12)),
        }
    }
}

impl<V: Lanes> Pack<V> {
    /// Pack up to `V::N` states; missing lanes repeat the first state, so every lane holds
    /// finite, well-conditioned numbers.
    #[inline(always)]
    pub fn gather(states: &[RigidState]) -> Self {
        let mut rows = [[0.0; MAX_LANES]; 13];
        for k in 0..V::N {
            let s = states.get(k).unwrap_or(&states[0]);
            for (row, x) in rows.iter_mut().zip(s.flat()) {
                row[k] = x;
            }
        }
        let mut pack = Self {
            x: [V::ZERO; 13],
            lo: [V::ZERO; 13],
        };
        pack.set_rows(&rows);
        pack
    }

    /// Set the pack to states given transposed, component i of lane k at `rows[i][k]`; with
    /// narrow lanes each value is split into its rounded part and the exact f64 remainder.
    /// Each lane vector converts from one contiguous row. In place: the kernel's arrays are
    /// large enough that a returned one is a memcpy.
    #[inline(always)]
    pub fn set_rows(&mut self, rows: &[[f64; MAX_LANES]; 13]) {
        split_rows_into(rows, &mut self.x, &mut self.lo);
    }

    /// Every lane's state, transposed into `r`: `r[i][k]` is component i of lane k. With narrow
    /// lanes the f64 sum of each pair, and the quaternion renormalised in f64 (see
    /// [`rk4_pack`]).
    #[inline(always)]
    pub fn rows_into(&self, r: &mut [[f64; MAX_LANES]; 13]) {
        for (i, row) in r.iter_mut().enumerate() {
            let x = self.x[i].lanes();
            if V::NARROW {
                let lo = self.lo[i].lanes();
                for k in 0..V::N {
                    row[k] = x[k] + lo[k];
                }
            } else {
                *row = x;
            }
        }
        if V::NARROW {
            let mut inv = [0.0; MAX_LANES];
            for (k, v) in inv.iter_mut().enumerate().take(V::N) {
                let (w, x, y, z) = (r[6][k], r[7][k], r[8][k], r[9][k]);
                *v = 1.0 / (w * w + x * x + y * y + z * z).sqrt();
            }
            for row in &mut r[6..10] {
                for (q, v) in row.iter_mut().zip(inv).take(V::N) {
                    *q *= v;
                }
            }
        }
    }

    /// The state in lane `k`: column k of [`Pack::rows_into`], the same sums and the same
    /// renormalisation for one lane. Its own code, not a call of `rows_into`: it sits in the
    /// substep loop (the floor-contact check), where a 1.6 KB array cost the loop 40
    /// instructions per pack-substep of spills even when no drone touches the floor.
    #[inline(always)]
    pub fn lane(&self, k: usize) -> RigidState {
        let v = |i: usize| {
            if V::NARROW {
                self.x[i].lane(k) + self.lo[i].lane(k)
            } else {
                self.x[i].lane(k)
            }
        };
        let mut q = Quaternion::new(v(6), v(7), v(8), v(9));
        if V::NARROW {
            let inv = 1.0 / (q.w * q.w + q.i * q.i + q.j * q.j + q.k * q.k).sqrt();
            q = Quaternion::new(q.w * inv, q.i * inv, q.j * inv, q.k * inv);
        }
        RigidState {
            p: Vector3::new(v(0), v(1), v(2)),
            v: Vector3::new(v(3), v(4), v(5)),
            q,
            w: Vector3::new(v(10), v(11), v(12)),
        }
    }
}

/// A point per lane (a position reference), split like a [`Pack`]'s components.
#[derive(Debug, Clone, Copy)]
pub struct PackPoint<V> {
    pub x: [V; 3],
    pub lo: [V; 3],
}

impl<V: Lanes> PackPoint<V> {
    /// Pack up to `V::N` points; missing lanes repeat the first.
    #[inline(always)]
    pub fn gather(points: &[Vector3<f64>]) -> Self {
        Self::from_fn(|k| *points.get(k).unwrap_or(&points[0]))
    }

    /// Lane k holds `f(k)`.
    #[inline(always)]
    pub fn from_fn(mut f: impl FnMut(usize) -> Vector3<f64>) -> Self {
        let mut rows = [[0.0; MAX_LANES]; 3];
        for k in 0..V::N {
            let p = f(k);
            for (c, row) in rows.iter_mut().enumerate() {
                row[k] = p[c];
            }
        }
        Self::from_rows(&rows)
    }

    /// Points given transposed, coordinate c of lane k at `rows[c][k]`.
    #[inline(always)]
    pub fn from_rows(rows: &[[f64; MAX_LANES]; 3]) -> Self {
        let mut p = Self {
            x: [V::ZERO; 3],
            lo: [V::ZERO; 3],
        };
        split_rows_into(rows, &mut p.x, &mut p.lo);
        p
    }
}

/// The compensated pairs of [`Pack`] and [`PackPoint`] from transposed values, value i of lane
/// k at `rows[i][k]`, into `x` and `lo` (with narrow lanes the exact f64 remainder of rounding
/// each value to the lanes' precision; zeros with f64 lanes). Each row is contiguous, so its
/// conversion is a few vector instructions.
#[inline(always)]
fn split_rows_into<V: Lanes, const M: usize>(
    rows: &[[f64; MAX_LANES]; M],
    x: &mut [V; M],
    lo: &mut [V; M],
) {
    for (i, row) in rows.iter().enumerate() {
        x[i] = V::from_row(row);
        lo[i] = if V::NARROW {
            let mut r = [0.0; MAX_LANES];
            for (d, &v) in r.iter_mut().zip(row).take(V::N) {
                *d = v - V::round(v);
            }
            V::from_row(&r)
        } else {
            V::ZERO
        };
    }
}

impl<V: Lanes> Pack<V> {
    /// The position error p − p_d the controller acts on (eq. 20). With narrow lanes the
    /// difference of the rounded parts is exact wherever p and p_d are within a factor of two
    /// of each other (Sterbenz), and the remainders' difference is added to it: the error is
    /// that of the f64 positions to f32's relative precision *of the error*, so the flight
    /// does not depend on where in the arena it happens (at 50 m an f32 position alone is
    /// rounded to 4 µm).
    #[inline(always)]
    pub fn position_error(&self, p_d: &PackPoint<V>) -> [V; 3] {
        if V::NARROW {
            array(|c| (self.x[c] - p_d.x[c]) + (self.lo[c] - p_d.lo[c]))
        } else {
            array(|c| self.x[c] - p_d.x[c])
        }
    }
}

/// A pack's wrench (one per lane).
#[derive(Debug, Clone, Copy)]
pub struct PackWrench<V> {
    pub thrust: V,
    pub torque: [V; 3],
}

/// The per-drone constants eq. 19 needs, packed.
#[derive(Debug, Clone, Copy)]
pub struct PackParams<V> {
    pub inv_mass: V,
    pub drag: [V; 3],
    pub inv_inertia: [V; 3],
    /// Euler's coefficients for diagonal J: ω̇_x = τ_x/J_x + ω_y ω_z (J_y − J_z)/J_x, etc.
    pub euler: [V; 3],
}

/// How many values per drone a [`PackParams`] holds.
pub const DYN_VALUES: usize = 10;

impl<V: Lanes> PackParams<V> {
    /// One drone's values, in the order [`PackParams::from_values`] reads them.
    #[inline(always)]
    pub fn values(d: &DroneParams) -> [f64; DYN_VALUES] {
        [
            d.inv_mass,
            d.drag.x,
            d.drag.y,
            d.drag.z,
            d.inv_inertia.x,
            d.inv_inertia.y,
            d.inv_inertia.z,
            (d.inertia.y - d.inertia.z) * d.inv_inertia.x,
            (d.inertia.z - d.inertia.x) * d.inv_inertia.y,
            (d.inertia.x - d.inertia.y) * d.inv_inertia.z,
        ]
    }

    /// The pack of the drones' values transposed, value r of lane k at `rows[r·stride + k]`
    /// (in the order of [`PackParams::values`]).
    #[inline(always)]
    pub fn from_values(rows: &[f64], stride: usize) -> Self {
        // A macro, not a closure: a closure may stay a call outside the level's kernel.
        macro_rules! row {
            ($r:expr) => {
                value_row(rows, stride, $r)
            };
        }
        Self {
            inv_mass: row!(0),
            drag: [row!(1), row!(2), row!(3)],
            inv_inertia: [row!(4), row!(5), row!(6)],
            euler: [row!(7), row!(8), row!(9)],
        }
    }

    /// Pack up to `V::N` drones' parameters (missing lanes repeat the first).
    #[inline(always)]
    pub fn gather(dp: &[&DroneParams]) -> Self {
        let rows = value_rows(dp, Self::values);
        Self::from_values(rows.as_flattened(), MAX_LANES)
    }
}

/// Lane k holds `rows[r·stride + k]`.
#[inline(always)]
pub fn value_row<V: Lanes>(rows: &[f64], stride: usize, r: usize) -> V {
    let row = &rows[r * stride..r * stride + V::N];
    V::from_fn(|k| row[k])
}

/// `f` of up to [`MAX_LANES`] items, transposed: value r of lane k at `[r][k]` (missing lanes
/// repeat the first item).
#[inline(always)]
pub fn value_rows<T, const M: usize>(
    items: &[&T],
    f: impl Fn(&T) -> [f64; M],
) -> [[f64; MAX_LANES]; M] {
    let mut rows = [[0.0; MAX_LANES]; M];
    for k in 0..MAX_LANES {
        let v = f(items.get(k).unwrap_or(&items[0]));
        for (row, x) in rows.iter_mut().zip(v) {
            row[k] = x;
        }
    }
    rows
}

/// Everything in eq. 19 that is constant over one step, folded once per step.
struct StepConsts<V> {
    /// F_th / m, m/s².
    thrust_accel: V,
    /// Drag coefficient / m per axis, 1/s.
    drag_rate: [V; 3],
    /// g + (f_ext + c_d ⊙ wind)/m: the velocity-independent acceleration, m/s².
    accel: [V; 3],
    /// τ ⊘ J, rad/s².
    torque_accel: [V; 3],
    euler: [V; 3],
}

impl<V: Lanes> StepConsts<V> {
    #[inline(always)]
    fn new(u: &PackWrench<V>, f_ext: &[V; 3], wind: &[V; 3], p: &PackParams<V>) -> Self {
        let im = p.inv_mass;
        let a = |k: usize| (f_ext[k] + p.drag[k] * wind[k]) * im;
        Self {
            thrust_accel: u.thrust * im,
            drag_rate: [p.drag[0] * im, p.drag[1] * im, p.drag[2] * im],
            accel: [a(0), a(1), a(2) - V::splat(G)],
            torque_accel: [
                u.torque[0] * p.inv_inertia[0],
                u.torque[1] * p.inv_inertia[1],
                u.torque[2] * p.inv_inertia[2],
            ],
            euler: p.euler,
        }
    }
}

/// Eq. 19 on a pack, with linear drag on the air-relative velocity (SPEC §2, f_ext). The
/// rotation enters only through body z (the third column of R(q)), and q̇ = ½ q ⊗ (0, ω) is
/// written out (the pure-vector factor saves a quarter of the products).
#[inline(always)]
fn derivative<V: Lanes>(x: &[V; 13], c: &StepConsts<V>) -> [V; 13] {
    let (qw, qx, qy, qz) = (x[6], x[7], x[8], x[9]);
    let (wx, wy, wz) = (x[10], x[11], x[12]);
    let two = V::splat(2.0);
    let half = V::splat(0.5);
    let bz = [
        two * (qx * qz + qw * qy),
        two * (qy * qz - qw * qx),
        V::ONE - two * (qx * qx + qy * qy),
    ];
    [
        x[3],
        x[4],
        x[5],
        bz[0] * c.thrust_accel - c.drag_rate[0] * x[3] + c.accel[0],
        bz[1] * c.thrust_accel - c.drag_rate[1] * x[4] + c.accel[1],
        bz[2] * c.thrust_accel - c.drag_rate[2] * x[5] + c.accel[2],
        -half * (qx * wx + qy * wy + qz * wz),
        half * (qw * wx + qy * wz - qz * wy),
        half * (qw * wy + qz * wx - qx * wz),
        half * (qw * wz + qx * wy - qy * wx),
        c.torque_accel[0] + c.euler[0] * wy * wz,
        c.torque_accel[1] + c.euler[1] * wz * wx,
        c.torque_accel[2] + c.euler[2] * wx * wy,
    ]
}

#[inline(always)]
fn axpy<V: Lanes>(x: &[V; 13], k: &[V; 13], h: V) -> [V; 13] {
    array(|i| x[i] + h * k[i])
}

/// One classical RK4 step of eq. 19 for a pack, with the wrench and external force held
/// constant, then each quaternion renormalised (SPEC §2). J is diagonal (principal axes), so
/// ω × Jω is written as Euler's equations.
///
/// Narrow (f32) lanes add each increment to the state with Knuth's two-sum, which yields the
/// rounding error of `x + Δ` exactly, and accumulate that error in `lo` (see [`Pack`]); their
/// quaternion is renormalised once per env step, in f64, by [`Pack::lane`]. Renormalising the
/// f32 quaternion every substep would round each component on its own and turn the attitude by
/// ~1e-7 rad each time: over 2 000 substeps more than the momentum-conservation tolerance. RK4
/// itself drifts the norm by O((ω·dt)⁵) per substep, ~1e-9 at 3 rad/s.
#[inline(always)]
pub fn rk4_pack<V: Lanes>(
    s: &Pack<V>,
    u: &PackWrench<V>,
    f_ext: &[V; 3],
    wind: &[V; 3],
    p: &PackParams<V>,
    dt: f64,
) -> Pack<V> {
    let c = StepConsts::new(u, f_ext, wind, p);
    let x = &s.x;
    let (h, h2, h6) = (V::splat(dt), V::splat(0.5 * dt), V::splat(dt / 6.0));
    let k1 = derivative(x, &c);
    let k2 = derivative(&axpy(x, &k1, h2), &c);
    let k3 = derivative(&axpy(x, &k2, h2), &c);
    let k4 = derivative(&axpy(x, &k3, h), &c);
    let two = V::splat(2.0);
    let inc: [V; 13] = array(|i| h6 * (k1[i] + two * (k2[i] + k3[i]) + k4[i]));
    if V::NARROW {
        let mut y = *s;
        for i in 0..13 {
            // Two-sum: hi + err == x + inc exactly (no operation here may be fused or
            // reordered, and none is: every lane operation is one IEEE instruction).
            let hi = x[i] + inc[i];
            let b = hi - x[i];
            let err = (x[i] - (hi - b)) + (inc[i] - b);
            y.x[i] = hi;
            y.lo[i] = s.lo[i] + err;
        }
        return y;
    }
    let mut y: [V; 13] = array(|i| x[i] + inc[i]);
    // One division, four products per lane.
    let inv = V::ONE / (y[6] * y[6] + y[7] * y[7] + y[8] * y[8] + y[9] * y[9]).sqrt();
    for q in &mut y[6..10] {
        *q *= inv;
    }
    Pack { x: y, lo: s.lo }
}

/// One RK4 step of a single drone (the pack code on one f64 lane).
pub fn rk4_step(
    s: &RigidState,
    u: &Wrench,
    f_ext: &Vector3<f64>,
    wind: &Vector3<f64>,
    dp: &DroneParams,
    dt: f64,
) -> RigidState {
    rk4_substeps::<X2>(s, u, f_ext, wind, dp, dt, 1)
}

/// `substeps` RK4 steps of a single drone in lane 0 of a `V` pack, the state read back once
/// at the end: what the batch kernel does over one env step (for narrow lanes, one f64
/// renormalisation of the quaternion per call).
pub fn rk4_substeps<V: Lanes>(
    s: &RigidState,
    u: &Wrench,
    f_ext: &Vector3<f64>,
    wind: &Vector3<f64>,
    dp: &DroneParams,
    dt: f64,
    substeps: usize,
) -> RigidState {
    let splat3 = |v: &Vector3<f64>| [V::splat(v.x), V::splat(v.y), V::splat(v.z)];
    let u = PackWrench {
        thrust: V::splat(u.thrust),
        torque: splat3(&u.torque),
    };
    let (f_ext, wind) = (splat3(f_ext), splat3(wind));
    let p = PackParams::gather(&[dp]);
    let mut pack = Pack::<V>::gather(std::slice::from_ref(s));
    for _ in 0..substeps {
        pack = rk4_pack(&pack, &u, &f_ext, &wind, &p, dt);
    }
    pack.lane(0)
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

    /// The physics tests run on both kernels' arithmetic: f64 lanes one substep a call, and
    /// f32 lanes 20 substeps a call (one env step of the default physics, as the batch runs
    /// them), with the same tolerances.
    fn both(
        mut f: impl FnMut(&dyn Fn(&RigidState, &Wrench, &DroneParams, usize) -> RigidState, usize),
    ) {
        let z = Vector3::zeros();
        f(
            &|s, u, dp, n| {
                let mut s = *s;
                for _ in 0..n {
                    s = rk4_step(&s, u, &z, &z, dp, 0.005);
                }
                s
            },
            1,
        );
        f(
            &|s, u, dp, n| {
                assert_eq!(n % 20, 0, "whole env steps");
                let mut s = *s;
                for _ in 0..n / 20 {
                    s = rk4_substeps::<crate::simd::F4>(&s, u, &z, &z, dp, 0.005, 20);
                }
                s
            },
            20,
        );
    }

    #[test]
    fn hover_thrust_holds_position() {
        both(|run, _| {
            let dp = params(&Airframe::ardrone2());
            let s = RigidState::at_rest(Vector3::new(1.0, 2.0, 1.0), 0.3);
            let u = Wrench {
                thrust: dp.hover_thrust(),
                torque: Vector3::zeros(),
            };
            let drift = (run(&s, &u, &dp, 2000).p - s.p).norm();
            assert!(drift < 1e-3, "hover drifted {drift} m in 10 s");
        });
    }

    #[test]
    fn free_fall_matches_half_g_t_squared() {
        both(|run, _| {
            let dp = params(&no_drag());
            let s = RigidState::at_rest(Vector3::new(0.0, 0.0, 100.0), 0.0);
            let u = Wrench {
                thrust: 0.0,
                torque: Vector3::zeros(),
            };
            let steps = 400;
            let s = run(&s, &u, &dp, steps);
            let t = steps as f64 * 0.005;
            let fall = 100.0 - s.p.z;
            let expected = 0.5 * G * t * t;
            assert!(
                ((fall - expected) / expected).abs() < 1e-6,
                "fell {fall} m, expected {expected}"
            );
            assert!(((s.v.z + G * t) / (G * t)).abs() < 1e-6);
        });
    }

    #[test]
    fn quaternion_norm_stays_unit() {
        both(|run, per_call| {
            let dp = params(&Airframe::ardrone2());
            let mut s = RigidState::at_rest(Vector3::zeros(), 0.0);
            s.w = Vector3::new(3.0, -2.0, 5.0);
            let u = Wrench {
                thrust: dp.hover_thrust(),
                torque: Vector3::new(1e-4, -2e-4, 5e-5),
            };
            let mut worst: f64 = 0.0;
            for _ in 0..100_000 / per_call {
                s = run(&s, &u, &dp, per_call);
                worst = worst.max((s.q.norm() - 1.0).abs());
            }
            assert!(worst < 1e-6, "quaternion norm deviated by {worst}");
        });
    }

    #[test]
    fn torque_free_spin_conserves_momentum_and_energy() {
        both(|run, _| {
            let dp = params(&no_drag());
            let mut s = RigidState::at_rest(Vector3::zeros(), 0.0);
            // Asymmetric J with a spin off every principal axis: the motion is non-trivial.
            s.w = Vector3::new(2.0, 1.0, -3.0);
            let u = Wrench {
                thrust: 0.0,
                torque: Vector3::zeros(),
            };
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
            let s = run(&s, &u, &dp, 2000);
            assert!(((l(&s) - l0) / l0).abs() < 1e-6, "|Jω| drift");
            assert!(((e(&s) - e0) / e0).abs() < 1e-6, "energy drift");
            assert!(
                (lw(&s) - lw0).norm() / lw0.norm() < 1e-6,
                "world momentum drift"
            );
            // The spin really did move: ω changed direction.
            assert!((s.w - Vector3::new(2.0, 1.0, -3.0)).norm() > 0.1);
        });
    }

    /// Sixteen different drones in packs of `V::N` lanes: each lane's result is the drone's
    /// alone (the single-drone step on baseline lanes `S` of the same precision), bit for bit.
    #[inline(always)]
    fn lanes_are_independent<V: Lanes, S: Lanes>() {
        let dp = params(&Airframe::ardrone2());
        let states: Vec<RigidState> = (0..16)
            .map(|k| {
                let mut s = RigidState::at_rest(Vector3::new(k as f64, 1.0, 2.0), 0.3 * k as f64);
                s.w = Vector3::new(0.1 * k as f64, -0.2, 0.3);
                s.v = Vector3::new(0.5, -0.1 * k as f64, 0.2);
                s
            })
            .collect();
        let thrust = |k: usize| 3.0 + k as f64;
        let yaw_torque = |k: usize| 1e-4 * k as f64;
        for (c, chunk) in states.chunks(V::N).enumerate() {
            let at = |k: usize| c * V::N + k;
            let u = PackWrench {
                thrust: V::from_fn(|k| thrust(at(k))),
                torque: [
                    V::splat(1e-3),
                    V::splat(-2e-3),
                    V::from_fn(|k| yaw_torque(at(k))),
                ],
            };
            let z = [V::ZERO; 3];
            let pack = rk4_pack(
                &Pack::<V>::gather(chunk),
                &u,
                &z,
                &z,
                &PackParams::gather(&[&dp; 16][..chunk.len()]),
                0.005,
            );
            for (k, s) in chunk.iter().enumerate() {
                let alone = rk4_substeps::<S>(
                    s,
                    &Wrench {
                        thrust: thrust(at(k)),
                        torque: Vector3::new(1e-3, -2e-3, yaw_torque(at(k))),
                    },
                    &Vector3::zeros(),
                    &Vector3::zeros(),
                    &dp,
                    0.005,
                    1,
                );
                assert_eq!(pack.lane(k), alone, "lane {k} of {}", V::N);
            }
        }
    }

    #[test]
    fn pack_lanes_are_independent_at_every_level() {
        use crate::simd::F4;
        lanes_are_independent::<X2, X2>();
        lanes_are_independent::<F4, F4>();
        #[cfg(target_arch = "x86_64")]
        {
            use crate::simd::{Level, F16, F8, X4, X8};
            #[target_feature(enable = "avx2")]
            fn avx2() {
                lanes_are_independent::<X4, X2>();
                lanes_are_independent::<F8, F4>();
            }
            #[target_feature(enable = "avx512f")]
            fn avx512() {
                lanes_are_independent::<X8, X2>();
                lanes_are_independent::<F16, F4>();
            }
            if Level::Avx2.available() {
                // SAFETY: the CPU has the level's features.
                unsafe { avx2() };
            }
            if Level::Avx512.available() {
                // SAFETY: as above.
                unsafe { avx512() };
            }
        }
    }

    #[test]
    fn body_z_matches_full_rotation() {
        let q = nalgebra::UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
        let bz = body_z(q.quaternion());
        let full = q * Vector3::z();
        assert!((bz - full).norm() < 1e-12);
    }
}
