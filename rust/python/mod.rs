//! The only pyo3 code: the private `uav_env._core` module. One crossing per batch step: actions
//! in, results written into preallocated C-contiguous numpy buffers with the GIL released.

use numpy::{
    PyArray1, PyArray2, PyArray3, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn,
    PyReadwriteArrayDyn, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use pyo3::types::PyType;
use serde_json::Value;

use crate::batch::{AutoReset, Batch};
use crate::error::Error;
use crate::outputs::{Dims, ObsTap, Outputs, N_METRICS, OUTPUTS};
use crate::params::Config;
use crate::planner::{PlannerConfig, PlannerKind};
use crate::scenario;

/// The one conversion from the core's error to Python: each variant raises the matching class
/// of the `uav_env.errors` tree (which also subclass ValueError / RuntimeError).
impl From<Error> for PyErr {
    fn from(e: Error) -> Self {
        let class = match &e {
            Error::Config(_) => "ConfigError",
            Error::UnknownScenario { .. } => "UnknownScenarioError",
            Error::Shape { .. } => "ShapeError",
            Error::NonFinite { .. } => "NonFiniteError",
            Error::State(_) => "StateError",
            Error::Memory(_) => "MemoryLimitError",
            Error::Internal(_) => "InternalError",
            Error::Interrupted => {
                // The signal handler's own exception (KeyboardInterrupt), kept when the check
                // ran; this thread is the one that checked.
                if let Some(err) = PENDING.with(|p| p.borrow_mut().take()) {
                    return err;
                }
                return pyo3::exceptions::PyKeyboardInterrupt::new_err("interrupted");
            }
        };
        let msg = e.to_string();
        Python::attach(|py| {
            match py
                .import("uav_env.errors")
                .and_then(|m| m.getattr(class))
                .and_then(|c| c.cast_into::<PyType>().map_err(PyErr::from))
            {
                Ok(t) => PyErr::from_type(t, msg),
                Err(_) => PyRuntimeError::new_err(msg),
            }
        })
    }
}

thread_local! {
    /// The exception a signal check raised, until the interrupted call returns it.
    static PENDING: std::cell::RefCell<Option<PyErr>> = const { std::cell::RefCell::new(None) };
}

/// The core's interruption check ([`crate::batch::Interrupt`]): run Python's signal handlers
/// (briefly taking the GIL back) between chunks of a long call, so Ctrl-C stops it.
fn python_interrupted() -> bool {
    Python::attach(|py| match py.check_signals() {
        Ok(()) => false,
        Err(e) => {
            PENDING.with(|p| *p.borrow_mut() = Some(e));
            true
        }
    })
}

/// Run `f` (the core's work, with the GIL released), turning a panic into
/// [`Error::Internal`]: a panic must never reach Python as `PanicException`, a
/// `BaseException` that `except Exception` misses.
fn guarded<R>(f: impl FnOnce() -> R) -> crate::Result<R> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|p| {
        let msg = p
            .downcast_ref::<&str>()
            .map(|s| (*s).to_string())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic without a message".into());
        Error::Internal(msg)
    })
}

/// Overlay the user's JSON object on the scenario's defaults. Plain sub-objects (gains, cost,
/// disturbance, ...) merge field by field; a tagged one (with "kind", i.e. `target`) or any
/// non-object value replaces the default whole.
fn overlay(base: &mut Value, user: Value) {
    match (base, user) {
        (Value::Object(b), Value::Object(u)) => {
            for (k, v) in u {
                match b.get_mut(&k) {
                    Some(slot @ Value::Object(_)) if v.is_object() && v.get("kind").is_none() => {
                        overlay(slot, v);
                    }
                    _ => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (b, u) => *b = u,
    }
}

/// Move the flat keys of the configuration before it had sections into their sections
/// (`sim_dt` → `sim.sim_dt`, see `params::LEGACY_KEYS`), so old keyword arguments keep working.
fn sectioned(user: Value) -> crate::Result<Value> {
    let Value::Object(mut map) = user else {
        return Ok(user);
    };
    // The cost's l is the communication range (one parameter): `cost.neighbour_range` from
    // before the `comm` section means `comm.range`.
    let moved_range = match map.get_mut("cost") {
        Some(Value::Object(cost)) => cost.remove("neighbour_range"),
        _ => None,
    };
    if let Some(r) = moved_range {
        let comm = match map.remove("comm") {
            Some(Value::Object(mut c)) => {
                if c.contains_key("range") {
                    return Err(Error::config(
                        "comm.range is given twice (also as cost.neighbour_range)",
                    ));
                }
                c.insert("range".into(), r);
                Value::Object(c)
            }
            None => serde_json::json!({ "range": r }),
            Some(other) => other,
        };
        map.insert("comm".into(), comm);
    }
    let mut out = serde_json::Map::new();
    let mut moved: Vec<(&str, &str, Value)> = Vec::new();
    for (k, v) in map {
        match crate::params::LEGACY_KEYS
            .iter()
            .find(|(old, _, _)| *old == k)
        {
            Some((_, section, field)) => moved.push((section, field, v)),
            None => {
                out.insert(k, v);
            }
        }
    }
    for (section, field, v) in moved {
        let slot = out
            .entry(section.to_string())
            .or_insert_with(|| Value::Object(Default::default()));
        let Value::Object(sec) = slot else {
            return Err(Error::config(format!(
                "{section} must be a mapping of field names"
            )));
        };
        if sec.contains_key(field) {
            return Err(Error::config(format!(
                "{section}.{field} is given twice (also as a top-level keyword)"
            )));
        }
        sec.insert(field.to_string(), v);
    }
    Ok(Value::Object(out))
}

/// `cfg` with the planner sections of `overrides` (a JSON object with any of `pso`, `apf`,
/// `mpc`) overlaid and validated.
fn with_planner_overrides(cfg: &Config, overrides: &str) -> crate::Result<Config> {
    let user: Value = serde_json::from_str(overrides)
        .map_err(|e| Error::config(format!("planner config is not valid JSON: {e}")))?;
    let Value::Object(map) = &user else {
        return Err(Error::config("planner overrides must be a mapping"));
    };
    if let Some(k) = map
        .keys()
        .find(|k| !["pso", "apf", "mpc"].contains(&k.as_str()))
    {
        return Err(Error::config(format!(
            "planner overrides take the sections pso, apf and mpc, not {k:?}; the cost and the \
             rest of the configuration are set when the env is built (one cost serves the \
             reward, the metrics and every planner)"
        )));
    }
    let mut v = serde_json::to_value(cfg).map_err(|e| Error::config(e.to_string()))?;
    overlay(&mut v, user);
    let out = config_from_value(v)?;
    out.validate()?;
    Ok(out)
}

/// Deserialize a full configuration JSON value, naming the offending field path.
fn config_from_value(v: Value) -> crate::Result<Config> {
    serde_path_to_error::deserialize(v).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        if path == "." {
            Error::config(inner.to_string())
        } else {
            Error::config(format!("{path}: {inner}"))
        }
    })
}

/// Resolve a scenario name and the user's overrides (a JSON object) into a validated config.
pub fn resolve_config(
    scenario_name: &str,
    n_agents: usize,
    overrides: &str,
) -> crate::Result<Config> {
    let base = scenario::config(scenario_name, n_agents)?;
    let user: Value = if overrides.trim().is_empty() {
        Value::Object(Default::default())
    } else {
        serde_json::from_str(overrides)
            .map_err(|e| Error::config(format!("config is not valid JSON: {e}")))?
    };
    if !user.is_object() {
        return Err(Error::config(
            "config overrides must be a mapping of field names to values",
        ));
    }
    let user = sectioned(user)?;
    let settle_given = user.pointer("/pso/settle").is_some();
    let mut v = serde_json::to_value(&base).map_err(|e| Error::config(e.to_string()))?;
    overlay(&mut v, user);
    // The path names the offending field (e.g. `gains.zeta: invalid type ...`).
    let mut cfg = config_from_value(v)?;
    if cfg.sim.planning_3d && !settle_given {
        // SPEC §4 [choice]: in 3-D the formation's plane is free to tilt about the target, and
        // a tilted triangle rests against the floor clearance short of its spacing; stopping on
        // entering the dead-band (the paper's n ≤ 3 rule) then leaves it there, so 3-D fleets
        // of any size settle as swarms do.
        cfg.pso.settle = crate::params::SWARM_SETTLE;
    }
    cfg.validate()?;
    Ok(cfg)
}

macro_rules! define_buffers {
    ($($name:ident : $t:ty [$($d:tt),*]),* $(,)?) => {
        /// Preallocated output arrays (one per row of the output table), reused every step.
        struct Buffers {
            $($name: Py<PyArrayDyn<$t>>,)*
        }

        impl Buffers {
            fn new(py: Python<'_>, e: usize, d: Dims) -> Self {
                Self {
                    $($name: PyArrayDyn::<$t>::zeros(
                        py,
                        vec![e $(, $crate::output_dim!(d, $d))*],
                        false,
                    )
                    .unbind(),)*
                }
            }

            /// Borrow every buffer mutably and run `f` on the flat slices with the GIL
            /// released.
            fn with<R: Send>(
                &self,
                py: Python<'_>,
                f: impl FnOnce(&mut Outputs<'_>) -> R + Send,
            ) -> PyResult<R> {
                self.with_tap(py, None, f)
            }

            /// [`Self::with`], the observations also written to `tap`.
            fn with_tap<R: Send>(
                &self,
                py: Python<'_>,
                tap: Option<ObsTap<'_>>,
                f: impl FnOnce(&mut Outputs<'_>) -> R + Send,
            ) -> PyResult<R> {
                $(let mut $name = self.$name.bind(py).try_readwrite()?;)*
                let err = |e: numpy::AsSliceError| PyRuntimeError::new_err(e.to_string());
                let mut out = Outputs {
                    $($name: $name.as_slice_mut().map_err(err)?,)*
                    tap,
                };
                Ok(py.detach(move || guarded(|| f(&mut out)))?)
            }

            /// The buffer called `name`.
            fn get(&self, py: Python<'_>, name: &str) -> Option<Py<PyAny>> {
                match name {
                    $(stringify!($name) => Some(self.$name.clone_ref(py).into_any()),)*
                    _ => None,
                }
            }
        }
    };
}

crate::for_each_output!(define_buffers);

/// E fleets × n drones, stepped in Rust. Use the `uav_env.FleetBatch` facade rather than this
/// class directly: it converts inputs and documents the API.
#[pyclass(module = "uav_env._core", name = "FleetBatch")]
pub struct PyFleetBatch {
    batch: Batch,
    bufs: Buffers,
    scenario: String,
    overrides: String,
}

impl PyFleetBatch {
    /// The result of a call that changes the fleets: a panic inside leaves them inconsistent,
    /// so the batch refuses to step until it is reset.
    fn settle(&mut self, r: PyResult<crate::Result<()>>) -> PyResult<()> {
        match r {
            Ok(r) => Ok(r?),
            Err(e) => {
                self.batch.poison("the last call failed inside the core");
                Err(e)
            }
        }
    }
}

#[pymethods]
impl PyFleetBatch {
    #[new]
    // The constructor mirrors the Python signature, one argument per documented option.
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (num_fleets, scenario, n_agents, seed, num_threads=None, autoreset="next_step", config="{}"))]
    fn new(
        py: Python<'_>,
        num_fleets: usize,
        scenario: &str,
        n_agents: usize,
        seed: u64,
        num_threads: Option<usize>,
        autoreset: &str,
        config: &str,
    ) -> PyResult<Self> {
        let cfg = resolve_config(scenario, n_agents, config)?;
        let mode = AutoReset::by_name(autoreset)?;
        let mut batch =
            py.detach(|| guarded(|| Batch::new(cfg, num_fleets, seed, num_threads, mode)))??;
        batch.interrupt = python_interrupted;
        let bufs = Buffers::new(py, num_fleets, batch.dims());
        let mut s = Self {
            batch,
            bufs,
            scenario: scenario.to_string(),
            overrides: config.to_string(),
        };
        s.reset(py, Some(seed))?;
        Ok(s)
    }

    /// Reseed (when `seed` is given) and reset every fleet; returns the observation buffer.
    #[pyo3(signature = (seed=None))]
    fn reset(&mut self, py: Python<'_>, seed: Option<u64>) -> PyResult<Py<PyArrayDyn<f32>>> {
        let b = &mut self.batch;
        let r = match seed {
            Some(s) => self.bufs.with(py, |out| b.reset(s, out)),
            None => {
                let mask = vec![true; b.num_fleets()];
                self.bufs.with(py, |out| b.reset_mask(&mask, out))
            }
        };
        self.settle(r)?;
        Ok(self.bufs.obs.clone_ref(py))
    }

    /// Reset the fleets where `mask` is true, continuing their streams.
    fn reset_fleets(
        &mut self,
        py: Python<'_>,
        mask: PyReadonlyArrayDyn<'_, bool>,
    ) -> PyResult<Py<PyArrayDyn<f32>>> {
        let m = mask
            .as_slice()
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?
            .to_vec();
        let b = &mut self.batch;
        let r = self.bufs.with(py, |out| b.reset_mask(&m, out));
        self.settle(r)?;
        Ok(self.bufs.obs.clone_ref(py))
    }

    /// One step of every fleet. `actions` is float32, C-contiguous, shape (E, n, A).
    ///
    /// With `obs_into`, a float32 C-contiguous (E, T, n, O) trajectory, the observations are
    /// also written to `obs_into[:, t]` by the workers, as a rollout stores them.
    #[allow(clippy::type_complexity)]
    ///
    /// With `only`, a bool (E,) mask, only those fleets step ([`Batch::step_some`]).
    #[pyo3(signature = (actions, obs_into=None, t=0, only=None))]
    fn step(
        &mut self,
        py: Python<'_>,
        actions: PyReadonlyArrayDyn<'_, f32>,
        mut obs_into: Option<PyReadwriteArrayDyn<'_, f32>>,
        t: usize,
        only: Option<PyReadonlyArrayDyn<'_, bool>>,
    ) -> PyResult<(
        Py<PyArrayDyn<f32>>,
        Py<PyArrayDyn<f32>>,
        Py<PyArrayDyn<bool>>,
        Py<PyArrayDyn<bool>>,
    )> {
        let (e, n, a) = (
            self.batch.num_fleets(),
            self.batch.shared.n(),
            self.batch.shared.act_dim,
        );
        let shape = actions.shape();
        if shape != [e, n, a] {
            return Err(Error::Shape {
                what: "actions".into(),
                expected: format!("({e}, {n}, {a})"),
                got: format!("{shape:?}").replace('[', "(").replace(']', ")"),
            }
            .into());
        }
        let acts = actions
            .as_slice()
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        let o = self.batch.shared.layout.dim();
        let tap = match obs_into.as_mut() {
            None => None,
            Some(traj) => {
                let steps = match traj.shape() {
                    [ae, steps, an, ao] if (*ae, *an, *ao) == (e, n, o) => *steps,
                    got => {
                        return Err(Error::Shape {
                            what: "observation trajectory obs_into".into(),
                            expected: format!("({e}, T, {n}, {o})"),
                            got: format!("{got:?}").replace('[', "(").replace(']', ")"),
                        }
                        .into())
                    }
                };
                Some(ObsTap {
                    traj: traj
                        .as_slice_mut()
                        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?,
                    t,
                    steps,
                    row: n * o,
                })
            }
        };
        let only = match only.as_ref() {
            Some(m) => Some(
                m.as_slice()
                    .map_err(|e| PyRuntimeError::new_err(e.to_string()))?,
            ),
            None => None,
        };
        let b = &mut self.batch;
        let r = self
            .bufs
            .with_tap(py, tap, |out| b.step_some(acts, only, out));
        self.settle(r)?;
        Ok((
            self.bufs.obs.clone_ref(py),
            self.bufs.reward.clone_ref(py),
            self.bufs.terminated.clone_ref(py),
            self.bufs.truncated.clone_ref(py),
        ))
    }

    /// The named expert's actions (E, n, A) for the current observations.
    fn expert_actions<'py>(
        &mut self,
        py: Python<'py>,
        name: &str,
    ) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let kind = PlannerKind::by_name(name)?;
        let (e, n, a) = (
            self.batch.num_fleets(),
            self.batch.shared.n(),
            self.batch.shared.act_dim,
        );
        let arr = PyArray3::<f32>::zeros(py, [e, n, a], false);
        {
            let mut w = arr.try_readwrite()?;
            let s = w
                .as_slice_mut()
                .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
            let b = &mut self.batch;
            py.detach(|| guarded(|| b.expert_actions(kind, s)))??;
        }
        Ok(arr)
    }

    /// Override the configuration's planner sections (a JSON object with any of `pso`, `apf`,
    /// `mpc`); validated before anything changes.
    fn set_planner_config(&mut self, config: &str) -> PyResult<()> {
        let cfg = with_planner_overrides(&self.batch.shared.cfg, config)?;
        self.batch.set_planner_sections(cfg)?;
        Ok(())
    }

    /// Every fleet's state and last results as versioned, self-describing bytes (CBOR).
    fn get_state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let b = &self.batch;
        let bytes = py.detach(|| b.get_state())?;
        Ok(PyBytes::new(py, &bytes))
    }

    /// Restore every fleet from `get_state` bytes of a batch with the same configuration and
    /// number of fleets.
    fn set_state(&mut self, py: Python<'_>, state: &[u8]) -> PyResult<()> {
        let b = &mut self.batch;
        self.bufs.with(py, |out| b.set_state(state, out))??;
        Ok(())
    }

    /// Fleet `i`'s state and last results as bytes.
    fn get_fleet_state<'py>(&self, py: Python<'py>, i: usize) -> PyResult<Bound<'py, PyBytes>> {
        let bytes = self.batch.get_fleet_state(i)?;
        Ok(PyBytes::new(py, &bytes))
    }

    /// Restore fleet `i` from `get_fleet_state` bytes (of any fleet with the same
    /// configuration).
    fn set_fleet_state(&mut self, py: Python<'_>, i: usize, state: &[u8]) -> PyResult<()> {
        let b = &mut self.batch;
        self.bufs
            .with(py, |out| b.set_fleet_state(i, state, out))??;
        Ok(())
    }

    /// The output buffers of the output table (`obs`, `reward`, `position`, ... see
    /// `_core.OUTPUTS`), as attributes.
    fn __getattr__(&self, py: Python<'_>, name: &str) -> PyResult<Py<PyAny>> {
        self.bufs.get(py, name).ok_or_else(|| {
            pyo3::exceptions::PyAttributeError::new_err(format!(
                "'FleetBatch' object has no attribute '{name}'"
            ))
        })
    }

    /// Centralised state (E, n·14 + 6).
    fn global_state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let arr =
            PyArray2::<f32>::zeros(py, [self.batch.num_fleets(), self.batch.state_dim()], false);
        {
            let mut w = arr.try_readwrite()?;
            let s = w
                .as_slice_mut()
                .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
            self.batch.global_state(s)?;
        }
        Ok(arr)
    }

    #[getter]
    fn num_fleets(&self) -> usize {
        self.batch.num_fleets()
    }
    #[getter]
    fn n_agents(&self) -> usize {
        self.batch.shared.n()
    }
    #[getter]
    fn obs_dim(&self) -> usize {
        self.batch.shared.obs_dim()
    }
    #[getter]
    fn action_dim(&self) -> usize {
        self.batch.shared.act_dim
    }
    #[getter]
    fn state_dim(&self) -> usize {
        self.batch.state_dim()
    }
    #[getter]
    fn neighbour_slots(&self) -> usize {
        self.batch.shared.layout.slots
    }
    #[getter]
    fn num_threads(&self) -> usize {
        self.batch.num_threads()
    }
    #[getter]
    fn max_steps(&self) -> usize {
        self.batch.shared.timing.max_steps
    }
    #[getter]
    fn substeps(&self) -> usize {
        self.batch.shared.timing.substeps
    }
    #[getter]
    fn seed(&self) -> u64 {
        self.batch.seed
    }
    #[getter]
    fn scenario(&self) -> &str {
        &self.scenario
    }
    #[getter]
    fn overrides(&self) -> &str {
        &self.overrides
    }
    #[getter]
    fn autoreset(&self) -> &'static str {
        self.batch.autoreset.name()
    }
    /// The resolved configuration as JSON.
    #[getter]
    fn config_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.batch.shared.cfg)
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }
    /// The planner configuration as JSON.
    #[getter]
    fn planner_config_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.batch.shared.planner)
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }
    /// Desired pairwise distances d_ij (n, n).
    #[getter]
    fn pair_distances<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArrayDyn<f64>>> {
        let n = self.batch.shared.n();
        PyArray1::from_vec(py, self.batch.shared.desired.clone()).reshape(vec![n, n])
    }
    /// Warnings about the configuration (e.g. inconsistent geometry).
    #[getter]
    fn warnings(&self) -> Vec<String> {
        self.batch.shared.cfg.warnings()
    }
    /// Named slices (name, start, stop) of one observation row.
    #[getter]
    fn obs_fields(&self) -> Vec<(String, usize, usize)> {
        self.batch.shared.layout.fields()
    }
}

/// The bound on the stream indices [`PyExpert::act`] takes (2²² agent rows).
const MAX_EXPERT_STREAMS: usize = 1 << 22;

/// A planner acting from observation rows, batched over rayon. Row b draws from the planner
/// stream of (fleet b / n_agents, agent b % n_agents) under `seed`, so on the same seed it
/// reproduces `FleetBatch.expert_actions` exactly.
#[pyclass(module = "uav_env._core", name = "Expert")]
pub struct PyExpert {
    kind: PlannerKind,
    planner: Box<dyn crate::planner::Planner>,
    config: PlannerConfig,
    layout: crate::observe::ObsLayout,
    act_dim: usize,
    n_agents: usize,
    seed: u64,
    rngs: Vec<crate::rng::Rng>,
    pool: Option<rayon::ThreadPool>,
}

impl PyExpert {
    fn grow(&mut self, rows: usize) {
        while self.rngs.len() < rows {
            let b = self.rngs.len();
            self.rngs.push(crate::rng::stream(
                self.seed,
                (b / self.n_agents) as u64,
                (b % self.n_agents) as u64,
                crate::rng::Stream::Planner,
            ));
        }
    }
}

#[pymethods]
impl PyExpert {
    #[new]
    #[pyo3(signature = (name, planner_config, slots, act_dim, n_agents, seed, num_threads=None))]
    fn new(
        name: &str,
        planner_config: &str,
        slots: usize,
        act_dim: usize,
        n_agents: usize,
        seed: u64,
        num_threads: Option<usize>,
    ) -> PyResult<Self> {
        let kind = PlannerKind::by_name(name)?;
        let config: PlannerConfig = serde_json::from_str(planner_config)
            .map_err(|e| Error::config(format!("planner config: {e}")))?;
        let planner = crate::planner::build(kind, &config)?;
        crate::limits::check_count("geometry.neighbour_slots", slots)?;
        crate::limits::check_count("n_agents", n_agents)?;
        if !(2..=3).contains(&act_dim) {
            return Err(Error::config(format!(
                "experts output displacement actions of dimension 2 or 3, not {act_dim}"
            ))
            .into());
        }
        let pool = crate::batch::thread_pool(num_threads)?;
        Ok(Self {
            kind,
            planner,
            config,
            layout: crate::observe::ObsLayout { slots },
            act_dim,
            n_agents: n_agents.max(1),
            seed,
            rngs: Vec::new(),
            pool,
        })
    }

    /// Restart the streams from `seed`.
    fn reset(&mut self, seed: u64) {
        self.seed = seed;
        self.rngs.clear();
    }

    /// Actions (B, A) for observation rows (B, O), float32 C-contiguous. Row b draws from
    /// stream b, or from stream `streams[b]` (distinct indices, one per row) when given: the
    /// stream of (fleet s / n_agents, agent s % n_agents), so an agent keeps its own stream
    /// when the rows of others are absent (PettingZoo drops the agents that are done).
    #[pyo3(signature = (obs, streams=None))]
    fn act<'py>(
        &mut self,
        py: Python<'py>,
        obs: PyReadonlyArrayDyn<'_, f32>,
        streams: Option<Vec<usize>>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let o = self.layout.dim();
        let shape = obs.shape().to_vec();
        if shape.len() != 2 || shape[1] != o {
            return Err(Error::Shape {
                what: "observations".into(),
                expected: format!("(B, {o})"),
                got: format!("{shape:?}").replace('[', "(").replace(']', ")"),
            }
            .into());
        }
        let rows = shape[0];
        let x = obs
            .as_slice()
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        if let Some(index) = x.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite {
                what: "observations".into(),
                index,
            }
            .into());
        }
        if let Some(ix) = &streams {
            if ix.len() != rows {
                return Err(Error::Shape {
                    what: "stream indices".into(),
                    expected: format!("({rows},): one per observation row"),
                    got: format!("({},)", ix.len()),
                }
                .into());
            }
            let mut seen = std::collections::HashSet::with_capacity(rows);
            for &i in ix {
                if i >= MAX_EXPERT_STREAMS || !seen.insert(i) {
                    return Err(Error::config(format!(
                        "stream index {i} is repeated or not below {MAX_EXPERT_STREAMS}; \
                         expected distinct indices, one per row"
                    ))
                    .into());
                }
            }
        }
        // The rows' streams: the first `rows` in place, or copies of the indexed ones that are
        // written back after planning.
        let mut picked: Vec<crate::rng::Rng> = Vec::new();
        match &streams {
            Some(ix) => {
                self.grow(ix.iter().max().map_or(0, |m| m + 1));
                picked.extend(ix.iter().map(|&i| self.rngs[i].clone()));
            }
            None => self.grow(rows),
        }
        let a = self.act_dim;
        let out = PyArray2::<f32>::zeros(py, [rows, a], false);
        {
            let mut w = out.try_readwrite()?;
            let dst = w
                .as_slice_mut()
                .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
            let (planner, layout) = (&*self.planner, &self.layout);
            let (h_box, h_max) = (self.config.cost.h_box, self.config.cost.h_max);
            let rngs: &mut [crate::rng::Rng] = if streams.is_some() {
                &mut picked
            } else {
                &mut self.rngs[..rows]
            };
            let run = move |((row, act), rng): ((&[f32], &mut [f32]), &mut crate::rng::Rng)| {
                let view = crate::planner::LocalView::from_obs(row, layout);
                let h = planner.plan(&view, rng);
                crate::planner::action_of(&h, h_box, h_max, act);
            };
            let pool = self.pool.as_ref();
            // Rows per chunk between interruption checks: ~10⁶ cost evaluations.
            let per_row = match self.kind {
                PlannerKind::Pso => self.config.pso.particles * self.config.pso.iterations,
                PlannerKind::Apf => 1,
                PlannerKind::Mpc => self.config.mpc.scp_iterations * self.config.mpc.horizon * 1000,
            } * (layout.slots + 1);
            let chunk = (1_000_000 / per_row.max(1)).max(1);
            py.detach(|| {
                guarded(|| {
                    use rayon::prelude::*;
                    for (k, ((x, dst), rngs)) in x
                        .chunks(chunk * o)
                        .zip(dst.chunks_mut(chunk * a))
                        .zip(rngs.chunks_mut(chunk))
                        .enumerate()
                    {
                        if k > 0 && python_interrupted() {
                            return Err(Error::Interrupted);
                        }
                        match pool {
                            Some(pool) if rngs.len() >= 8 => pool.install(|| {
                                x.par_chunks(o)
                                    .zip(dst.par_chunks_mut(a))
                                    .zip(rngs.par_iter_mut())
                                    .for_each(run);
                            }),
                            _ => x
                                .chunks(o)
                                .zip(dst.chunks_mut(a))
                                .zip(rngs.iter_mut())
                                .for_each(run),
                        }
                    }
                    Ok(())
                })
            })??;
        }
        if let Some(ix) = &streams {
            for (&i, rng) in ix.iter().zip(picked) {
                self.rngs[i] = rng;
            }
        }
        Ok(out)
    }

    /// The position of every stream used so far (JSON), for pickling.
    fn streams_json(&self) -> PyResult<String> {
        serde_json::to_string(&(self.seed, &self.rngs))
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// Restore what [`Self::streams_json`] returned.
    fn set_streams_json(&mut self, state: &str) -> PyResult<()> {
        let (seed, rngs): (u64, Vec<crate::rng::Rng>) = serde_json::from_str(state)
            .map_err(|e| Error::config(format!("expert stream state: {e}")))?;
        self.seed = seed;
        self.rngs = rngs;
        Ok(())
    }

    #[getter]
    fn name(&self) -> &'static str {
        PlannerKind::NAMES[self.kind as usize]
    }
    #[getter]
    fn obs_dim(&self) -> usize {
        self.layout.dim()
    }
    #[getter]
    fn action_dim(&self) -> usize {
        self.act_dim
    }
    #[getter]
    fn config_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.config).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }
}

/// The planner configuration (JSON) of a full configuration (`FleetBatch.config_json`) with
/// planner-section overrides applied: what an expert built for that env with those
/// overrides uses.
#[pyfunction]
#[pyo3(signature = (config, overrides="{}"))]
fn planner_config(config: &str, overrides: &str) -> PyResult<String> {
    let v: Value = serde_json::from_str(config)
        .map_err(|e| Error::config(format!("config is not valid JSON: {e}")))?;
    let cfg = with_planner_overrides(&config_from_value(v)?, overrides)?;
    serde_json::to_string(&cfg.planner_config()).map_err(|e| PyRuntimeError::new_err(e.to_string()))
}

/// Named slices (name, start, stop) of an observation row with `slots` neighbour slots: the
/// layout of `rust/observe.rs`, for code that only knows the row's size.
#[pyfunction]
fn obs_layout(slots: usize) -> Vec<(String, usize, usize)> {
    crate::observe::ObsLayout { slots }.fields()
}

/// Resolve a scenario's configuration (JSON) without building a batch.
#[pyfunction]
#[pyo3(signature = (scenario, n_agents, config="{}"))]
fn resolved_config(scenario: &str, n_agents: usize, config: &str) -> PyResult<String> {
    let cfg = resolve_config(scenario, n_agents, config)?;
    serde_json::to_string(&cfg).map_err(|e| PyRuntimeError::new_err(e.to_string()))
}

/// The estimated memory (bytes) of a batch of `num_fleets` fleets of this configuration: what
/// the limit of `batch::MAX_BATCH_BYTES` is applied to.
#[pyfunction]
#[pyo3(signature = (num_fleets, scenario, n_agents, config="{}"))]
fn memory_estimate(
    num_fleets: usize,
    scenario: &str,
    n_agents: usize,
    config: &str,
) -> PyResult<usize> {
    let cfg = resolve_config(scenario, n_agents, config)?;
    let sh = crate::stages::Shared::new(cfg)?;
    Ok(Batch::memory_estimate(num_fleets, &sh))
}

/// The SIMD level the hot path runs at: "baseline" (SSE2 on x86-64), "avx2" or "avx512":
/// the widest the CPU has unless `UAV_ENV_SIMD` forces one.
#[pyfunction]
fn simd_level() -> &'static str {
    crate::simd::level().name()
}

/// The SIMD levels this CPU can run, narrowest first (values `UAV_ENV_SIMD` accepts here).
#[pyfunction]
fn simd_levels() -> Vec<&'static str> {
    crate::simd::Level::ALL
        .into_iter()
        .filter(|l| l.available())
        .map(crate::simd::Level::name)
        .collect()
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // A bad UAV_ENV_SIMD fails the import with its reason, not the first step with a panic.
    crate::simd::Level::from_env().map_err(pyo3::exceptions::PyValueError::new_err)?;
    m.add_function(wrap_pyfunction!(simd_level, m)?)?;
    m.add_function(wrap_pyfunction!(simd_levels, m)?)?;
    m.add_class::<PyFleetBatch>()?;
    m.add_class::<PyExpert>()?;
    m.add_function(wrap_pyfunction!(resolved_config, m)?)?;
    m.add_function(wrap_pyfunction!(planner_config, m)?)?;
    m.add_function(wrap_pyfunction!(obs_layout, m)?)?;
    m.add_function(wrap_pyfunction!(memory_estimate, m)?)?;
    m.add("OUTPUTS", OUTPUTS.to_vec())?;
    m.add("LEGACY_KEYS", crate::params::LEGACY_KEYS.to_vec())?;
    m.add("STATE_VERSION", crate::batch::STATE_VERSION)?;
    m.add("SCENARIOS", scenario::NAMES.to_vec())?;
    m.add("EXPERTS", PlannerKind::NAMES.to_vec())?;
    m.add("AIRFRAMES", crate::params::Airframe::NAMES.to_vec())?;
    m.add("N_METRICS", N_METRICS)?;
    m.add(
        "LIMITS",
        crate::limits::LIMITS
            .iter()
            .map(|l| (l.path, l.lo, l.hi, l.open_lo, l.integer, l.why))
            .collect::<Vec<_>>(),
    )?;
    m.add("MAX_SUBSTEPS", crate::limits::MAX_SUBSTEPS)?;
    m.add("MAX_PSO_EVALUATIONS", crate::limits::MAX_PSO_EVALUATIONS)?;
    m.add("MAX_BATCH_BYTES", crate::batch::MAX_BATCH_BYTES)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panic_becomes_an_internal_error() {
        let r: crate::Result<()> = guarded(|| panic!("boom {}", 1));
        assert_eq!(r, Err(Error::Internal("boom 1".into())));
        assert_eq!(guarded(|| 5), Ok(5));
    }
}
