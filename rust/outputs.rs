//! The per-step outputs, listed once. [`for_each_output!`] is the table; the batch's buffers
//! ([`Outputs`], [`OwnedOutputs`]), the Python binding's numpy buffers and attributes, and the
//! list `_core.OUTPUTS` (which the stubs' test checks `_core.pyi` against) are all generated
//! from it, so an output is added in one place.

use crate::error::{Error, Result};

/// Number of metrics per fleet in the output: D_T, D_I, d_min, collisions, E_F.
pub const N_METRICS: usize = 5;

/// Length of one fleet's packed final info: per agent position (3), Λ_i (1), status (1); then
/// the metrics and the episode time; then per agent velocity (3) and the target (3). The last
/// two came later (state version 4): an older state's prefix keeps its layout.
pub fn final_info_dim(n: usize) -> usize {
    v3_final_info_dim(n) + 3 * n + 3
}

/// [`final_info_dim`] in state versions 2 and 3.
pub fn v3_final_info_dim(n: usize) -> usize {
    5 * n + N_METRICS + 1
}

/// The output table: `name: element type [per-fleet shape]`, with the shape in n (agents),
/// o (observation size), f ([`final_info_dim`]), m ([`N_METRICS`]) or literals; the batch
/// axis E comes first. Meanings: obs (E, n, O) observation rows; reward, terminated,
/// truncated (E, n); position (m), velocity (m/s) (E, n, 3) world frame; target_position (E, 3);
/// cost Λ_i(0) and dead_band (Λ_i(0) inside the agent's dead-band) (E, n); alive, status (`Status` codes) (E, n); metrics D_T, D_I, d_min,
/// collisions, E_F (E, 5); time (s) and done (E,); final_obs, final_info: the ending step's
/// observation and infos of episodes that ended on this step (same-step autoreset).
#[macro_export]
macro_rules! for_each_output {
    ($m:ident) => {
        $m! {
            obs: f32 [n, o],
            reward: f32 [n],
            terminated: bool [n],
            truncated: bool [n],
            position: f64 [n, 3],
            velocity: f64 [n, 3],
            target_position: f64 [3],
            cost: f64 [n],
            dead_band: bool [n],
            alive: bool [n],
            status: u8 [n],
            metrics: f64 [m],
            time: f64 [],
            done: bool [],
            final_obs: f32 [n, o],
            final_info: f64 [f],
        }
    };
}

/// One dimension of the table's shapes.
#[macro_export]
macro_rules! output_dim {
    ($d:ident, n) => {
        $d.n
    };
    ($d:ident, o) => {
        $d.o
    };
    ($d:ident, f) => {
        $d.f
    };
    ($d:ident, m) => {
        $crate::outputs::N_METRICS
    };
    ($d:ident, $k:literal) => {
        $k
    };
}

/// The sizes the shapes are written in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    pub n: usize,
    pub o: usize,
    pub f: usize,
}

impl Dims {
    pub fn new(n: usize, obs_dim: usize) -> Self {
        Self {
            n,
            o: obs_dim,
            f: final_info_dim(n),
        }
    }
}

macro_rules! define_bytes {
    ($($name:ident : $t:ty [$($d:tt),*]),* $(,)?) => {
        impl Dims {
            /// Bytes of one fleet's share of every output buffer.
            pub fn output_bytes(&self) -> usize {
                let d = *self;
                0 $(+ std::mem::size_of::<$t>() * (1 $(* $crate::output_dim!(d, $d))*))*
            }
        }
    };
}

crate::for_each_output!(define_bytes);

/// numpy's name for an element type.
pub trait Elem: Copy + Default {
    const DTYPE: &'static str;
}
impl Elem for f32 {
    const DTYPE: &'static str = "float32";
}
impl Elem for f64 {
    const DTYPE: &'static str = "float64";
}
impl Elem for bool {
    const DTYPE: &'static str = "bool";
}
impl Elem for u8 {
    const DTYPE: &'static str = "uint8";
}

/// Another destination of a step's observations: the (E, T, n·O) observation trajectory of
/// a rollout, flat and C-ordered. The step writes fleet e's observations to `traj[e, t]` from
/// the worker that computed them, while they are in its cache and in parallel: copied
/// afterwards from Python, the rows (one per fleet, T rows apart) cost a second pass over
/// memory on one thread.
pub struct ObsTap<'a> {
    pub traj: &'a mut [f32],
    /// The step's index in the trajectory, < `steps`.
    pub t: usize,
    /// T, the trajectory's length.
    pub steps: usize,
    /// n·O, one fleet's observations.
    pub row: usize,
}

impl ObsTap<'_> {
    /// Checks the buffer holds E·T rows and t < T.
    pub fn check(&self, e: usize) -> Result<()> {
        let want = e * self.steps * self.row;
        if self.traj.len() != want {
            return Err(Error::Shape {
                what: "observation trajectory".into(),
                expected: format!("{want} elements (E·T·n·O)"),
                got: format!("{} elements", self.traj.len()),
            });
        }
        if self.t >= self.steps {
            return Err(Error::Shape {
                what: "observation trajectory step t".into(),
                expected: format!("t < T = {}", self.steps),
                got: format!("t = {}", self.t),
            });
        }
        Ok(())
    }

    /// Per group of `group` fleets (the last may be shorter), its share of the trajectory.
    fn split_groups(&mut self, group: usize) -> Vec<ObsTap<'_>> {
        let (t, steps, row) = (self.t, self.steps, self.row);
        self.traj
            .chunks_mut(group * steps * row)
            .map(|traj| ObsTap {
                traj,
                t,
                steps,
                row,
            })
            .collect()
    }

    /// Fleet k's row of step t (k counted within these rows).
    pub fn row_of(&mut self, k: usize) -> &mut [f32] {
        let at = (k * self.steps + self.t) * self.row;
        &mut self.traj[at..at + self.row]
    }
}

macro_rules! define_outputs {
    ($($name:ident : $t:ty [$($d:tt),*]),* $(,)?) => {
        /// The caller's output buffers (numpy arrays on the Python side), flat and C-ordered,
        /// E fleets each.
        pub struct Outputs<'a> {
            $(pub $name: &'a mut [$t],)*
            /// Where else a step writes its observations (a rollout's trajectory), if anywhere.
            pub tap: Option<ObsTap<'a>>,
        }

        /// Owned output buffers, for Rust callers and tests.
        #[derive(Debug, Clone, PartialEq)]
        pub struct OwnedOutputs {
            $(pub $name: Vec<$t>,)*
        }

        /// (name, numpy dtype, per-fleet shape in the table's symbols) of every output.
        pub const OUTPUTS: &[(&str, &str, &str)] = &[
            $((stringify!($name), <$t as Elem>::DTYPE, stringify!($($d),*)),)*
        ];

        impl Outputs<'_> {
            /// Every buffer holds `e` fleets' worth.
            pub fn check(&self, e: usize, d: Dims) -> Result<()> {
                $(
                    let want = e * [1usize $(, $crate::output_dim!(d, $d))*].iter().product::<usize>();
                    if self.$name.len() != want {
                        return Err(Error::Shape {
                            what: format!("output buffer {}", stringify!($name)),
                            expected: format!("{want} elements"),
                            got: format!("{} elements", self.$name.len()),
                        });
                    }
                )*
                if let Some(tap) = &self.tap {
                    tap.check(e)?;
                    if tap.row != d.n * d.o {
                        return Err(Error::Shape {
                            what: "observation trajectory rows".into(),
                            expected: format!("{} values (n·O)", d.n * d.o),
                            got: format!("{} values", tap.row),
                        });
                    }
                }
                Ok(())
            }

            /// One [`Outputs`] per group of `group` consecutive fleets, the last holding
            /// what is left of `e` (lengths checked by [`Outputs::check`]): a step splits
            /// these per fleet inside its parallel tasks, so the per-fleet slicing is not serial
            /// work before them.
            pub fn split_groups(&mut self, group: usize, e: usize, d: Dims) -> Vec<Outputs<'_>> {
                $(
                    let mut $name = self.$name.chunks_mut(
                        group * [1usize $(, $crate::output_dim!(d, $d))*].iter().product::<usize>(),
                    );
                )*
                let mut taps = self
                    .tap
                    .as_mut()
                    .map(|t| t.split_groups(group))
                    .unwrap_or_default()
                    .into_iter();
                (0..e.div_ceil(group))
                    .map(|_| Outputs {
                        $($name: $name.next().expect("lengths checked by Outputs::check"),)*
                        tap: taps.next(),
                    })
                    .collect()
            }

        }

        impl OwnedOutputs {
            pub fn new(e: usize, d: Dims) -> Self {
                Self {
                    $($name: vec![
                        <$t>::default();
                        e * [1usize $(, $crate::output_dim!(d, $d))*].iter().product::<usize>()
                    ],)*
                }
            }

            pub fn view(&mut self) -> Outputs<'_> {
                Outputs { $($name: &mut self.$name,)* tap: None }
            }
        }
    };
}

for_each_output!(define_outputs);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_shapes_and_checks() {
        let d = Dims::new(3, 38);
        let mut o = OwnedOutputs::new(2, d);
        assert_eq!(o.obs.len(), 2 * 3 * 38);
        assert_eq!(o.final_info.len(), 2 * (8 * 3 + N_METRICS + 4));
        assert_eq!(o.time.len(), 2);
        assert_eq!(o.metrics.len(), 2 * N_METRICS);
        assert!(o.view().check(2, d).is_ok());
        let e = o.view().check(3, d).unwrap_err().to_string();
        assert!(e.contains("output buffer obs"), "{e}");
        let mut v = o.view();
        let groups = v.split_groups(2, 2, d);
        assert_eq!(groups.len(), 1);
        assert_eq!(groups[0].position.len(), 18);
        let mut v = o.view();
        let groups = v.split_groups(1, 2, d);
        assert_eq!(groups.len(), 2);
        assert_eq!(groups[1].position.len(), 9);
        let names: Vec<&str> = OUTPUTS.iter().map(|r| r.0).collect();
        assert_eq!(names.len(), 16);
        assert!(OUTPUTS.contains(&("obs", "float32", "n, o")));
        assert!(OUTPUTS.contains(&("done", "bool", "")));
    }
}
