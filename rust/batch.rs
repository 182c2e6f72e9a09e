//! Many fleets stepped together (SPEC §2–§7). A fleet is its state ([`FleetState`], a value
//! that can be saved and restored), the last step's results and scratch; one env step runs the
//! stages of `stages.rs` on it:
//!
//! ```text
//! act → disturb → integrate → events → broadcast → observe → metrics → reward → terminate
//!     (→ autoreset)
//! ```
//!
//! Fleets are independent and own their seeded streams, so the batch runs them in parallel on a
//! dedicated rayon pool and the result is bit-identical for any thread count.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::metrics::Metrics;
use crate::outputs::{final_info_dim, v3_final_info_dim, Dims, Outputs, N_METRICS};
use crate::params::{ActionMode, Config, DroneParams};
use crate::planner::{self, LocalView, Planner, PlannerKind};
use crate::stages::{self, Flight, PackCache, Scratch, Shared};
use crate::state::FleetState;

pub use crate::state::Status;

/// What happens to a fleet whose episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AutoReset {
    /// The next `step` resets it and returns the first observation (Gymnasium's default).
    NextStep,
    /// The same `step` resets it; the final observation is kept in `final_obs` (SB3's contract).
    SameStep,
    /// Never: the caller resets.
    Disabled,
}

impl AutoReset {
    pub const NAMES: [&'static str; 3] = ["next_step", "same_step", "disabled"];

    pub fn by_name(name: &str) -> Result<Self> {
        match name {
            "next_step" => Ok(Self::NextStep),
            "same_step" => Ok(Self::SameStep),
            "disabled" => Ok(Self::Disabled),
            _ => Err(Error::config(format!(
                "unknown autoreset mode {name:?}; valid modes are: {}",
                Self::NAMES.join(", ")
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }
}

/// The last step's results of one fleet: what the outputs are copied from. Not state (the
/// next step recomputes them), but kept in snapshots so a restored batch shows the same
/// buffers and its experts plan from the same observations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Results {
    pub obs: Vec<f32>,
    /// Λ_i(0) of each live agent (0 for the others).
    pub cost: Vec<f64>,
    /// Λ_i(0) is inside agent i's dead-band.
    pub dead_band: Vec<bool>,
    pub metrics: Metrics,
    pub collided: Vec<bool>,
    pub reward: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    pub final_obs: Vec<f32>,
    /// The ending step's infos, packed as [`final_info_dim`] (same-step mode).
    pub final_info: Vec<f64>,
}

impl Results {
    fn new(n: usize, o: usize) -> Self {
        Self {
            obs: vec![0.0; n * o],
            cost: vec![0.0; n],
            dead_band: vec![false; n],
            metrics: Metrics::UNDEFINED,
            collided: vec![false; n],
            reward: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            final_obs: vec![0.0; n * o],
            final_info: vec![0.0; final_info_dim(n)],
        }
    }
}

/// One fleet: its state, its drones' parameters (derived from the state), its last results.
#[derive(Debug, Clone)]
pub struct Fleet {
    /// Position in the batch; keys the streams on a reseed. Identity, not state: a state
    /// restored into another fleet keeps that fleet's index.
    pub index: u64,
    pub state: FleetState,
    /// Derived from the state whenever it changes wholesale; private so that every change
    /// takes a new `stamp`.
    params: Vec<DroneParams>,
    /// Identifies this derivation of `params` (`stages::next_stamp`).
    stamp: u64,
    pub res: Results,
    scratch: Scratch,
    /// The integrate stage's parameter packs of the group this fleet leads (see
    /// `stages::PackCache`); any content gives the same results.
    packs: PackCache,
    /// The streams are fresh (built or reseeded) and no episode has started on them: the next
    /// episode keeps the comm key of (seed, fleet); every other one moves it on.
    fresh_streams: bool,
}

impl Fleet {
    pub fn new(sh: &Shared, seed: u64, index: u64) -> Self {
        let n = sh.n();
        let mut f = Self {
            index,
            state: FleetState::new(n, seed, index),
            params: Vec::with_capacity(n),
            stamp: 0,
            res: Results::new(n, sh.obs_dim()),
            scratch: Scratch::new(n, sh.layout.slots),
            packs: PackCache::default(),
            fresh_streams: true,
        };
        f.reset(sh);
        f
    }

    /// Restart every stream of this fleet from `seed`.
    pub fn reseed(&mut self, seed: u64) {
        self.state.rng = crate::state::Streams::new(seed, self.index, self.state.n());
        self.fresh_streams = true;
    }

    /// Start a new episode (drawing from the fleet's continuing scenario stream) and clear the
    /// step's results.
    pub fn reset(&mut self, sh: &Shared) {
        self.start_episode(sh);
        let r = &mut self.res;
        r.reward.iter_mut().for_each(|x| *x = 0.0);
        r.terminated.iter_mut().for_each(|x| *x = false);
        r.truncated.iter_mut().for_each(|x| *x = false);
    }

    fn start_episode(&mut self, sh: &Shared) {
        // The step count restarts with the episode: with the same comm key every episode of
        // this fleet would lose the same links at the same steps. (Perfect communication draws
        // nothing; its key, part of snapshots, stays as it always was.)
        if !self.fresh_streams && sh.cfg.comm.draws() {
            self.state.rng.comm = crate::rng::next_episode(self.state.rng.comm);
        }
        self.fresh_streams = false;
        stages::reset_episode(sh, &mut self.state, &mut self.params);
        self.stamp = stages::next_stamp();
        self.observe(sh);
    }

    /// The observe and metrics stages: everything read off the current state.
    fn observe(&mut self, sh: &Shared) {
        let (st, r, sc) = (&self.state, &mut self.res, &mut self.scratch);
        stages::observe(sh, st, &mut r.obs, &mut r.cost, &mut r.dead_band, sc);
        r.metrics = stages::metrics(
            sh,
            &st.drones,
            &self.params,
            &st.world.target,
            &mut r.collided,
            sc,
        );
    }

    /// One env step of this fleet (actions already validated), with autoreset.
    pub fn step(&mut self, sh: &Shared, actions: &[f32], mode: AutoReset) {
        step_group(sh, std::slice::from_mut(self), &[actions], &[true], mode);
    }

    /// The stages before integrate (act, disturb); `false` when the fleet starts a new episode
    /// instead of stepping (its episode ended and autoreset is `NextStep`).
    fn step_begin(&mut self, sh: &Shared, actions: &[f32], mode: AutoReset) -> bool {
        if self.state.clock.done && mode == AutoReset::NextStep {
            self.reset(sh);
            return false;
        }
        let st = &mut self.state;
        let sc = &mut self.scratch;
        sc.was_active.clear();
        sc.was_active
            .extend(st.drones.status.iter().map(|s| *s == Status::Active));
        stages::act(sh, actions, &st.drones, &self.params, &mut st.cmd);
        stages::disturb(
            sh,
            &st.drones.status,
            &mut st.drones.rigid,
            &mut st.world.gusts,
            &mut st.rng.disturbance,
        );
        true
    }

    /// What the integrate stage reads and writes of this fleet.
    fn flight(&mut self) -> Flight<'_> {
        let st = &mut self.state;
        Flight {
            drones: &mut st.drones,
            params: &self.params,
            stamp: self.stamp,
            cmd: &st.cmd,
            world: &st.world,
        }
    }

    /// The stages after integrate: events → broadcast → observe → metrics → reward →
    /// terminate, and a same-step reset.
    fn step_end(&mut self, sh: &Shared, mode: AutoReset) {
        let st = &mut self.state;
        stages::events(
            sh,
            &mut st.clock,
            &mut st.drones,
            &mut st.cmd.reference,
            &mut st.world.target,
            &mut st.rng.scenario,
        );
        stages::broadcast(&st.drones, &mut st.heard);
        self.observe(sh);
        let (st, r, sc) = (&mut self.state, &mut self.res, &self.scratch);
        stages::reward(
            sh,
            st,
            &sc.was_active,
            &r.collided,
            &r.cost,
            &mut r.reward,
            &mut r.terminated,
        );
        st.clock.done = stages::terminate(sh, &st.clock, &r.terminated, &mut r.truncated);
        if st.clock.done && mode == AutoReset::SameStep {
            r.final_obs.copy_from_slice(&r.obs);
            self.pack_final_info();
            // The step's own reward, terminated and truncated stand; the observation is the
            // new episode's.
            self.start_episode(sh);
            self.state.clock.done = true;
        }
    }

    /// Keep the ending step's infos before a same-step reset overwrites them.
    fn pack_final_info(&mut self) {
        let n = self.state.n();
        let f = &mut self.res.final_info;
        for i in 0..n {
            f[3 * i..3 * i + 3].copy_from_slice(self.state.drones.rigid[i].p.as_slice());
            f[3 * n + i] = self.res.cost[i];
            f[4 * n + i] = f64::from(self.state.drones.status[i] as u8);
        }
        f[5 * n..5 * n + N_METRICS].copy_from_slice(&self.res.metrics.as_array());
        f[5 * n + N_METRICS] = self.state.clock.time;
        let kin = v3_final_info_dim(n);
        for i in 0..n {
            let v = self.state.drones.rigid[i].v.as_slice();
            f[kin + 3 * i..kin + 3 * i + 3].copy_from_slice(v);
        }
        f[kin + 3 * n..kin + 3 * n + 3]
            .copy_from_slice(self.state.world.target.position.as_slice());
    }

    /// The planner's actions for every agent of this fleet, from their observations.
    pub fn expert_actions(&mut self, sh: &Shared, p: &dyn Planner, out: &mut [f32]) {
        let o_dim = sh.obs_dim();
        let a_dim = sh.act_dim;
        for i in 0..sh.n() {
            let a = &mut out[i * a_dim..(i + 1) * a_dim];
            if self.state.drones.status[i] != Status::Active {
                a.iter_mut().for_each(|x| *x = 0.0);
                continue;
            }
            let view = LocalView::from_obs(&self.res.obs[i * o_dim..(i + 1) * o_dim], &sh.layout);
            let h = p.plan(&view, &mut self.state.rng.planner[i]);
            planner::action_of(&h, sh.cfg.cost.h_box, sh.cfg.cost.h_max, a);
        }
    }

    /// Write this fleet's results into fleet k's share of `out` (a group's outputs, their
    /// lengths checked by [`Outputs::check`]).
    fn emit(&self, out: &mut Outputs<'_>, k: usize, d: Dims, with_final: bool) {
        /// Fleet k's share of a buffer of `len` values per fleet.
        #[inline(always)]
        fn share<T>(buf: &mut [T], k: usize, len: usize) -> &mut [T] {
            &mut buf[k * len..(k + 1) * len]
        }
        let (st, r, n) = (&self.state, &self.res, d.n);
        share(out.obs, k, n * d.o).copy_from_slice(&r.obs);
        if let Some(tap) = out.tap.as_mut() {
            tap.row_of(k).copy_from_slice(&r.obs);
        }
        share(out.reward, k, n).copy_from_slice(&r.reward);
        share(out.terminated, k, n).copy_from_slice(&r.terminated);
        share(out.truncated, k, n).copy_from_slice(&r.truncated);
        let position = share(out.position, k, 3 * n);
        let velocity = share(out.velocity, k, 3 * n);
        let alive = share(out.alive, k, n);
        let status = share(out.status, k, n);
        for (i, (s, st)) in st.drones.rigid.iter().zip(&st.drones.status).enumerate() {
            position[3 * i..3 * i + 3].copy_from_slice(s.p.as_slice());
            velocity[3 * i..3 * i + 3].copy_from_slice(s.v.as_slice());
            alive[i] = *st == Status::Active;
            status[i] = *st as u8;
        }
        share(out.target_position, k, 3).copy_from_slice(st.world.target.position.as_slice());
        share(out.cost, k, n).copy_from_slice(&r.cost);
        share(out.dead_band, k, n).copy_from_slice(&r.dead_band);
        share(out.metrics, k, N_METRICS).copy_from_slice(&r.metrics.as_array());
        out.time[k] = st.clock.time;
        out.done[k] = st.clock.done;
        if with_final {
            share(out.final_obs, k, n * d.o).copy_from_slice(&r.final_obs);
            share(out.final_info, k, d.f).copy_from_slice(&r.final_info);
        }
    }
}

/// Identifies snapshot bytes.
pub const STATE_FORMAT: &str = "uav_env.state";
/// Bumped whenever [`FleetState`], [`Results`] or [`Config`] change shape, except for a field
/// added with a serde default that reproduces how older snapshots ran (`sim.precision`: absent
/// means the f64 kernel), which older snapshots still load with; and when the framing changes
/// (3: the checksum after the snapshot; 4: velocities and target in `final_info`).
pub const STATE_VERSION: u32 = 4;
/// Version 2 is version 3 without the checksum; version 3 is version 4 with a shorter
/// `final_info`. Both still restore, their values checked.
pub const OLDEST_STATE_VERSION: u32 = 2;

#[derive(Serialize, Deserialize)]
struct Header {
    format: String,
    version: u32,
}

/// A snapshot: self-describing CBOR (every f64 bit for bit, NaN included).
#[derive(Serialize, Deserialize)]
struct Snapshot {
    format: String,
    version: u32,
    /// The configuration the states belong to; a state only restores into the same one.
    config: Config,
    seed: u64,
    fleets: Vec<(FleetState, Results)>,
}

/// The snapshot, then the CRC-32 of its bytes as a second CBOR item (since version 3), so a
/// flipped or truncated byte is refused even where it would still decode to a valid state.
fn encode(s: &Snapshot) -> Result<Vec<u8>> {
    let fail = |e: &dyn std::fmt::Display| Error::State(format!("cannot encode the state: {e}"));
    let mut out = Vec::new();
    ciborium::into_writer(s, &mut out).map_err(|e| fail(&e))?;
    let crc = crc32fast::hash(&out);
    ciborium::into_writer(&crc, &mut out).map_err(|e| fail(&e))?;
    Ok(out)
}

fn decode(bytes: &[u8]) -> Result<Snapshot> {
    let bad = |e: &dyn std::fmt::Display| {
        Error::State(format!(
            "not a uav_env state (expected bytes from get_state/get_fleet_state): {e}"
        ))
    };
    let h: Header = ciborium::from_reader(bytes).map_err(|e| bad(&e))?;
    if h.format != STATE_FORMAT {
        return Err(bad(&format!("format {:?}", h.format)));
    }
    if !(OLDEST_STATE_VERSION..=STATE_VERSION).contains(&h.version) {
        return Err(Error::State(format!(
            "state version {} cannot be restored by this uav_env (it reads versions \
             {OLDEST_STATE_VERSION} to {STATE_VERSION})",
            h.version
        )));
    }
    let mut rest = bytes;
    let mut s: Snapshot = ciborium::from_reader(&mut rest).map_err(|e| bad(&e))?;
    if h.version >= 3 {
        let body = &bytes[..bytes.len() - rest.len()];
        let crc: u32 = ciborium::from_reader(&mut rest)
            .map_err(|_| bad(&"its checksum is missing (truncated bytes?)"))?;
        if crc != crc32fast::hash(body) || !rest.is_empty() {
            return Err(Error::State(
                "the state is corrupted: its checksum does not match its bytes (expected \
                 bytes from get_state or get_fleet_state, unedited)"
                    .into(),
            ));
        }
    }
    if h.version < 4 {
        // Their final_info ends before the velocities and the target, which restore as zeros.
        // Only a state taken right after a same-step reset held live values there (what
        // `final_infos` reads); no step reads them.
        let extra = 3 * s.config.n_agents + 3;
        for (_, r) in &mut s.fleets {
            r.final_info.resize(r.final_info.len() + extra, 0.0);
        }
    }
    Ok(s)
}

/// The first section where two configurations differ, for the error message.
fn config_difference(a: &Config, b: &Config) -> String {
    if a.n_agents != b.n_agents {
        return format!("n_agents = {} (this batch: {})", a.n_agents, b.n_agents);
    }
    let (va, vb) = (serde_json::to_value(a), serde_json::to_value(b));
    if let (Ok(serde_json::Value::Object(ma)), Ok(serde_json::Value::Object(mb))) = (va, vb) {
        for (k, x) in &ma {
            if mb.get(k) != Some(x) {
                return format!("its `{k}` section differs");
            }
        }
    }
    "its configuration differs".into()
}

/// Work of one agent's plan, in the units of [`CHUNK_WORK`] (roughly cost evaluations).
fn plan_work(kind: PlannerKind, sh: &Shared) -> usize {
    let p = &sh.cfg;
    let slots = sh.layout.slots + 1;
    match kind {
        PlannerKind::Pso => p.pso.particles * p.pso.iterations * slots,
        PlannerKind::Apf => slots,
        // One interior-point solve per SCP iteration, each some iterations over the horizon.
        PlannerKind::Mpc => p.mpc.scp_iterations * p.mpc.horizon * slots * 1000,
    }
}

/// `b` bytes in short form: 5.8 GB.
fn human_bytes(b: usize) -> String {
    // For display only.
    #[allow(clippy::cast_precision_loss)]
    let x = b as f64;
    if x >= 1e9 {
        format!("{:.1} GB", x / 1e9)
    } else {
        format!("{:.1} MB", x / 1e6)
    }
}

/// Below this many fleets a step runs on the calling thread: a rayon `install` costs more than
/// it saves for a handful of fleets (TOOLCHAIN.md).
const MIN_PARALLEL_FLEETS: usize = 4;

/// The one thread policy of the batch and the experts: `None` = one per core, `0` rejected,
/// at most 256; more than one thread gets a dedicated pool (`None` inside: run serially).
pub fn thread_pool(num_threads: Option<usize>) -> Result<Option<rayon::ThreadPool>> {
    let threads = match num_threads {
        Some(0) => return Err(Error::config("num_threads = 0 must be >= 1 (or None)")),
        Some(t) if t > 256 => {
            return Err(Error::config(format!("num_threads = {t} must be <= 256")))
        }
        Some(t) => t,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    if threads == 1 {
        return Ok(None);
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("uav_env-{i}"))
        .build()
        .map(Some)
        .map_err(|e| Error::config(format!("cannot start {threads} threads: {e}")))
}

/// Fleets stepped together: their flying drones share SIMD packs in the integrate stage.
/// `16 / gcd(n, 16)` fleets hold a whole number of packs at every level and precision (48
/// drones at n = 3: three 16-lane f32 packs on AVX-512, six 8-lane f64 ones); the grouping
/// changes no result (lanes never mix, see `stages::integrate`).
pub fn group_size(n: usize) -> usize {
    let (mut a, mut b) = (n.max(1), GROUP_MAX);
    while b != 0 {
        (a, b) = (b, a % b);
    }
    GROUP_MAX / a
}

/// The most fleets in a group.
const GROUP_MAX: usize = 16;

/// One env step of up to [`GROUP_MAX`] fleets, `actions[k]` for `fleets[k]`: each fleet's
/// stages up to integrate, one integrate for all of them, then each fleet's remaining stages.
pub fn step_group(
    sh: &Shared,
    fleets: &mut [Fleet],
    actions: &[&[f32]],
    live: &[bool],
    mode: AutoReset,
) {
    assert!(fleets.len() <= GROUP_MAX && actions.len() == fleets.len());
    assert!(live.len() == fleets.len());
    let mut go = [false; GROUP_MAX];
    for (k, fl) in fleets.iter_mut().enumerate() {
        // A fleet left out (`live[k]` false) does not step at all: state, streams, results.
        go[k] = live[k] && fl.step_begin(sh, actions[k], mode);
    }
    // The group's leader keeps its parameter packs from one step to the next.
    let mut packs = std::mem::take(&mut fleets[0].packs);
    {
        let len = fleets.len();
        let mut it = fleets.iter_mut().enumerate();
        let mut flights: [Option<Flight<'_>>; GROUP_MAX] = std::array::from_fn(|_| {
            let (k, fl) = it.next()?;
            go[k].then(|| fl.flight())
        });
        stages::integrate(sh, &mut flights[..len], &mut packs);
    }
    fleets[0].packs = packs;
    for (k, fl) in fleets.iter_mut().enumerate() {
        if go[k] {
            fl.step_end(sh, mode);
        }
    }
}

/// The most memory a batch may take, bytes (see [`Batch::memory_estimate`]): 64 GiB.
pub const MAX_BATCH_BYTES: usize = 64 << 30;

/// Bytes per drone besides the outputs: its state (≈ 400), parameters (≈ 460, two 4×4
/// mixers), step scratch (≈ 100) and its lane of a kept parameter pack (≈ 250, see
/// `stages::PackCache`), rounded up; `tests/test_hardening.py` checks the estimate against
/// the resident memory of a large batch, before and after it steps.
const BYTES_PER_DRONE: usize = 1280;

/// A long call checks for an interruption (Ctrl-C) between chunks of about this many
/// drone-substeps (≈ 10–50 ms of work).
const CHUNK_WORK: usize = 1_000_000;

/// Asked between chunks of a long call; `true` stops the call (`python/` checks for signals).
pub type Interrupt = fn() -> bool;

fn never() -> bool {
    false
}

/// E fleets × n agents.
pub struct Batch {
    pub shared: Shared,
    pub fleets: Vec<Fleet>,
    pub autoreset: AutoReset,
    pool: Option<rayon::ThreadPool>,
    planners: [Option<Box<dyn Planner>>; 3],
    pub seed: u64,
    /// Checked between chunks of fleets of a long step, reset or expert call.
    pub interrupt: Interrupt,
    /// Why the fleets are not at one consistent step (a step or reset was interrupted part-way,
    /// or failed inside); `step` and `expert_actions` refuse until `reset` or `set_state`.
    poisoned: Option<String>,
}

impl Batch {
    pub fn new(
        cfg: Config,
        num_fleets: usize,
        seed: u64,
        num_threads: Option<usize>,
        autoreset: AutoReset,
    ) -> Result<Self> {
        if num_fleets == 0 || num_fleets > 1 << 20 {
            return Err(Error::config(format!(
                "num_fleets = {num_fleets} must be in [1, 1048576]"
            )));
        }
        let shared = Shared::new(cfg)?;
        Self::reserve(num_fleets, &shared)?;
        let pool = thread_pool(num_threads)?;
        let mut fleets = Vec::new();
        fleets
            .try_reserve_exact(num_fleets)
            .map_err(|_| Self::too_big(num_fleets, &shared, "the system refused it"))?;
        fleets.extend((0..num_fleets as u64).map(|e| Fleet::new(&shared, seed, e)));
        Ok(Self {
            shared,
            fleets,
            autoreset,
            pool,
            planners: [None, None, None],
            seed,
            interrupt: never,
            poisoned: None,
        })
    }

    /// Estimated bytes of a batch of `num_fleets` fleets (the core's fleets and the output
    /// buffers of the Python binding).
    pub fn memory_estimate(num_fleets: usize, sh: &Shared) -> usize {
        let n = sh.n();
        let out = Dims::new(n, sh.obs_dim()).output_bytes();
        // The fleet's last results mirror the outputs; then the drones.
        // With latency k the state keeps k + 1 broadcasts (p, v, δ per drone).
        let heard = match sh.cfg.comm.latency {
            0 => 0,
            k => (k + 1) * n * (2 * std::mem::size_of::<nalgebra::Vector3<f64>>() + 1),
        };
        let per_fleet = std::mem::size_of::<Fleet>()
            + 2 * out
            + n * BYTES_PER_DRONE
            + heard
            + sh.layout.slots * std::mem::size_of::<crate::planner::Neighbour>();
        // The desired distances d_ij (n × n) are shared by every fleet.
        num_fleets
            .saturating_mul(per_fleet)
            .saturating_add(n * n * std::mem::size_of::<f64>())
    }

    fn too_big(num_fleets: usize, sh: &Shared, why: &str) -> Error {
        let est = Self::memory_estimate(num_fleets, sh);
        Error::Memory(format!(
            "a batch of {num_fleets} fleets × {} agents (obs {}) needs about {}; {why}",
            sh.n(),
            sh.obs_dim(),
            human_bytes(est)
        ))
    }

    /// Refuse a batch above [`MAX_BATCH_BYTES`], or one the system cannot give memory for
    /// (a trial reservation of the estimate, released at once: it fails under `ulimit -v` or
    /// beyond RAM and swap, where building would abort the process instead).
    fn reserve(num_fleets: usize, sh: &Shared) -> Result<()> {
        let est = Self::memory_estimate(num_fleets, sh);
        if est > MAX_BATCH_BYTES {
            return Err(Self::too_big(
                num_fleets,
                sh,
                &format!("the limit is {}", human_bytes(MAX_BATCH_BYTES)),
            ));
        }
        let mut probe: Vec<u8> = Vec::new();
        probe
            .try_reserve_exact(est)
            .map_err(|_| Self::too_big(num_fleets, sh, "the system cannot provide it"))?;
        Ok(())
    }

    /// Fleets per chunk of a long call: about [`CHUNK_WORK`] units of `work_per_fleet`.
    fn chunk(&self, work_per_fleet: usize) -> usize {
        (CHUNK_WORK / work_per_fleet.max(1)).max(1)
    }

    fn step_work(&self) -> usize {
        let n = self.shared.n();
        n * (self.shared.timing.substeps + n)
    }

    fn check_usable(&self) -> Result<()> {
        match &self.poisoned {
            Some(why) => Err(Error::State(format!(
                "{why}: the fleets are not at one consistent step; call reset() (or set_state)"
            ))),
            None => Ok(()),
        }
    }

    /// Mark the batch unusable until the next reset (a call failed part-way).
    pub fn poison(&mut self, why: impl Into<String>) {
        self.poisoned = Some(why.into());
    }

    pub fn num_fleets(&self) -> usize {
        self.fleets.len()
    }

    pub fn num_threads(&self) -> usize {
        self.pool
            .as_ref()
            .map_or(1, rayon::ThreadPool::current_num_threads)
    }

    pub fn dims(&self) -> Dims {
        Dims::new(self.shared.n(), self.shared.obs_dim())
    }

    /// Run `f` on every fleet with its output share, in parallel when it pays, in chunks of
    /// `chunk` fleets with an interruption check between them. Returns `Err(Interrupted)` when
    /// stopped (the fleets before the stop have run).
    fn for_each<G>(&mut self, out: &mut Outputs<'_>, chunk: usize, f: G) -> Result<()>
    where
        G: Fn(&Shared, &mut Fleet, &mut Outputs<'_>, usize, Dims) + Sync,
    {
        let d = self.dims();
        self.for_groups(out, chunk, 1, |sh, fleets, outs| {
            for (k, fl) in fleets.iter_mut().enumerate() {
                f(sh, fl, outs, k, d);
            }
        })
    }

    /// [`Batch::for_each`] on groups of `group` consecutive fleets (the last may be shorter).
    fn for_groups<G>(
        &mut self,
        out: &mut Outputs<'_>,
        chunk: usize,
        group: usize,
        f: G,
    ) -> Result<()>
    where
        G: Fn(&Shared, &mut [Fleet], &mut Outputs<'_>) + Sync,
    {
        let e = self.fleets.len();
        let d = self.dims();
        let sh = &self.shared;
        let interrupt = self.interrupt;
        let pool = self.pool.as_ref();
        // Whole groups per chunk, so a group is never split by an interruption check.
        let chunk = chunk.max(group).div_ceil(group).saturating_mul(group);
        let mut group_outs = out.split_groups(group, e, d);
        let run = |fl: &mut [Fleet], go: &mut Outputs<'_>| f(sh, fl, go);
        for (k, (fleets, gouts)) in self
            .fleets
            .chunks_mut(chunk)
            .zip(group_outs.chunks_mut(chunk / group))
            .enumerate()
        {
            if k > 0 && interrupt() {
                return Err(Error::Interrupted);
            }
            // Tasks of at most a sixteenth of the chunk's work: rayon's adaptive split hands
            // each thread a few big pieces, and with large fleets (16 of 192 drones) one piece
            // left at the end kept a thread idle for a tenth of the step; sixteen pieces also
            // let one thread take over when the other is slowed. A sixteenth of the fleets the
            // chunk really holds (a batch smaller than a chunk is one chunk). Tiny fleets keep
            // two per task, where a task costs more than their work.
            let max_len = (fleets.len() / (16 * group)).max(1);
            let min_len = 2usize.div_ceil(group).min(max_len);
            match pool {
                Some(pool) if fleets.len() >= MIN_PARALLEL_FLEETS => pool.install(|| {
                    fleets
                        .par_chunks_mut(group)
                        .zip(gouts.par_iter_mut())
                        .with_min_len(min_len)
                        .with_max_len(max_len)
                        .for_each(|(fl, go)| run(fl, go));
                }),
                _ => {
                    for (fl, go) in fleets.chunks_mut(group).zip(gouts.iter_mut()) {
                        run(fl, go);
                    }
                }
            }
        }
        Ok(())
    }

    /// [`Batch::for_each`] over a call that changes the fleets: an interruption part-way
    /// leaves them at different steps, so the batch refuses to step until it is reset.
    fn for_each_mut<G>(&mut self, out: &mut Outputs<'_>, what: &str, f: G) -> Result<()>
    where
        G: Fn(&Shared, &mut Fleet, &mut Outputs<'_>, usize, Dims) + Sync,
    {
        let chunk = self.chunk(self.step_work());
        let r = self.for_each(out, chunk, f);
        if r.is_err() {
            self.poison(format!("the last {what} was interrupted part-way"));
        }
        r
    }

    /// Reseed every stream from `seed` and start new episodes everywhere.
    pub fn reset(&mut self, seed: u64, out: &mut Outputs<'_>) -> Result<()> {
        out.check(self.fleets.len(), self.dims())?;
        self.seed = seed;
        self.poisoned = None;
        self.for_each_mut(out, "reset", |sh, fl, o, k, d| {
            fl.reseed(seed);
            fl.reset(sh);
            fl.emit(o, k, d, false);
        })
    }

    /// Start new episodes in the fleets where `mask` is true (their streams continue); the
    /// others are left as they are. All outputs are rewritten from the fleets' current state.
    pub fn reset_mask(&mut self, mask: &[bool], out: &mut Outputs<'_>) -> Result<()> {
        let e = self.fleets.len();
        if mask.len() != e {
            return Err(Error::Shape {
                what: "reset_mask".into(),
                expected: format!("({e},) booleans"),
                got: format!("({},)", mask.len()),
            });
        }
        out.check(e, self.dims())?;
        if mask.iter().all(|m| *m) {
            self.poisoned = None;
        }
        for (fl, &m) in self.fleets.iter_mut().zip(mask) {
            if m {
                fl.reset(&self.shared);
            }
        }
        self.for_each(out, usize::MAX, |_, fl, o, k, d| {
            fl.emit(o, k, d, false);
        })
    }

    /// Validate a batch of actions [E, n, A] without touching any state.
    pub fn check_actions(&self, actions: &[f32]) -> Result<()> {
        let (e, n, a) = (self.fleets.len(), self.shared.n(), self.shared.act_dim);
        if actions.len() != e * n * a {
            return Err(Error::Shape {
                what: "actions".into(),
                expected: format!("({e}, {n}, {a})"),
                got: format!("{} elements", actions.len()),
            });
        }
        if let Some(index) = actions.iter().position(|x| !x.is_finite()) {
            return Err(Error::NonFinite {
                what: "actions".into(),
                index,
            });
        }
        Ok(())
    }

    /// One env step of every fleet.
    pub fn step(&mut self, actions: &[f32], out: &mut Outputs<'_>) -> Result<()> {
        self.step_some(actions, None, out)
    }

    /// One env step of the fleets where `only` is true (every fleet when None): the others
    /// keep their state, streams and results, and their output rows show their last step
    /// again (TorchRL's partial steps). Their actions are checked like the others'.
    pub fn step_some(
        &mut self,
        actions: &[f32],
        only: Option<&[bool]>,
        out: &mut Outputs<'_>,
    ) -> Result<()> {
        self.check_usable()?;
        self.check_actions(actions)?;
        out.check(self.fleets.len(), self.dims())?;
        let e = self.fleets.len();
        if let Some(m) = only.filter(|m| m.len() != e) {
            return Err(Error::Shape {
                what: "the mask of the fleets to step".into(),
                expected: format!("({e},)"),
                got: format!("{} elements", m.len()),
            });
        }
        let mode = self.autoreset;
        let per = self.shared.n() * self.shared.act_dim;
        let same = mode == AutoReset::SameStep;
        let chunk = self.chunk(self.step_work());
        let group = group_size(self.shared.n());
        let d = self.dims();
        let r = self.for_groups(out, chunk, group, |sh, fleets, outs| {
            let mut acts: [&[f32]; GROUP_MAX] = [&[]; GROUP_MAX];
            let mut live = [true; GROUP_MAX];
            for (k, fl) in fleets.iter().enumerate() {
                let e = fl.index as usize;
                acts[k] = &actions[e * per..(e + 1) * per];
                live[k] = only.is_none_or(|m| m[e]);
            }
            let len = fleets.len();
            step_group(sh, fleets, &acts[..len], &live[..len], mode);
            for (k, fl) in fleets.iter_mut().enumerate() {
                fl.emit(outs, k, d, same && fl.state.clock.done);
            }
        });
        if r.is_err() {
            self.poison("the last step was interrupted part-way");
        }
        r
    }

    /// The named expert's actions [E, n, A] for the current observations, drawn from each
    /// agent's planner stream.
    pub fn expert_actions(&mut self, kind: PlannerKind, out: &mut [f32]) -> Result<()> {
        self.check_usable()?;
        let (e, n, a) = (self.fleets.len(), self.shared.n(), self.shared.act_dim);
        if self.shared.cfg.sim.action_mode != ActionMode::Displacement {
            return Err(Error::State(
                "experts output displacement actions; this env uses action_mode='thrust_rates'"
                    .into(),
            ));
        }
        if out.len() != e * n * a {
            return Err(Error::Shape {
                what: "expert action buffer".into(),
                expected: format!("({e}, {n}, {a})"),
                got: format!("{} elements", out.len()),
            });
        }
        let slot = kind as usize;
        if self.planners[slot].is_none() {
            self.planners[slot] = Some(planner::build(kind, &self.shared.planner)?);
        }
        let p: &dyn Planner = self.planners[slot].as_deref().expect("built above");
        let sh = &self.shared;
        let per = n * a;
        let chunk = (CHUNK_WORK / (n * plan_work(kind, sh)).max(1)).max(1);
        let run = |(fl, o): (&mut Fleet, &mut [f32])| fl.expert_actions(sh, p, o);
        for (k, (fleets, out)) in self
            .fleets
            .chunks_mut(chunk)
            .zip(out.chunks_mut(chunk * per))
            .enumerate()
        {
            // An interrupted expert call has advanced the planner streams of the fleets
            // before the stop; the fleets themselves are unchanged.
            if k > 0 && (self.interrupt)() {
                return Err(Error::Interrupted);
            }
            match &self.pool {
                Some(pool) if fleets.len() >= MIN_PARALLEL_FLEETS => pool.install(|| {
                    fleets
                        .par_iter_mut()
                        .zip(out.par_chunks_mut(per))
                        .for_each(run);
                }),
                _ => fleets.iter_mut().zip(out.chunks_mut(per)).for_each(run),
            }
        }
        Ok(())
    }

    /// Replace the configuration's planner sections (`pso`, `apf`, `mpc`); the rest of the
    /// configuration must be unchanged. Validated before anything changes.
    pub fn set_planner_sections(&mut self, cfg: Config) -> Result<()> {
        let cur = &self.shared.cfg;
        let same_rest = Config {
            pso: cur.pso.clone(),
            apf: cur.apf.clone(),
            mpc: cur.mpc.clone(),
            ..cfg.clone()
        } == *cur;
        if !same_rest {
            return Err(Error::config(
                "set_planner_config changes only the planner sections pso, apf and mpc; the \
                 cost and everything else are set when the env is built (one cost serves the \
                 reward, the metrics and every planner)",
            ));
        }
        cfg.validate()?;
        for k in [PlannerKind::Pso, PlannerKind::Apf, PlannerKind::Mpc] {
            planner::build(k, &cfg.planner_config())?;
        }
        self.shared.planner = cfg.planner_config();
        self.shared.cfg = cfg;
        self.planners = [None, None, None];
        Ok(())
    }

    /// Size of one fleet's global state row (see [`Batch::global_state`]).
    pub fn state_dim(&self) -> usize {
        self.shared.n() * 14 + 6
    }

    /// The centralised state of each fleet [E, n·14 + 6]: per agent p, v, q (w, x, y, z), ω,
    /// alive; then the target's position and velocity.
    pub fn global_state(&self, out: &mut [f32]) -> Result<()> {
        let d = self.state_dim();
        if out.len() != self.fleets.len() * d {
            return Err(Error::Shape {
                what: "state buffer".into(),
                expected: format!("({}, {d})", self.fleets.len()),
                got: format!("{} elements", out.len()),
            });
        }
        for (fl, row) in self.fleets.iter().zip(out.chunks_mut(d)) {
            let mut k = 0;
            let mut put = |x: f64| {
                row[k] = x as f32;
                k += 1;
            };
            let dr = &fl.state.drones;
            for (s, st) in dr.rigid.iter().zip(&dr.status) {
                s.p.iter().chain(s.v.iter()).for_each(|x| put(*x));
                [s.q.w, s.q.i, s.q.j, s.q.k].iter().for_each(|x| put(*x));
                s.w.iter().for_each(|x| put(*x));
                put(f64::from(u8::from(*st == Status::Active)));
            }
            let t = &fl.state.world.target;
            t.position
                .iter()
                .chain(t.velocity.iter())
                .for_each(|x| put(*x));
        }
        Ok(())
    }

    fn snapshot(&self, fleets: Vec<(FleetState, Results)>) -> Result<Vec<u8>> {
        encode(&Snapshot {
            format: STATE_FORMAT.into(),
            version: STATE_VERSION,
            config: self.shared.cfg.clone(),
            seed: self.seed,
            fleets,
        })
    }

    /// Every fleet's state and last results as self-describing bytes.
    pub fn get_state(&self) -> Result<Vec<u8>> {
        self.snapshot(
            self.fleets
                .iter()
                .map(|f| (f.state.clone(), f.res.clone()))
                .collect(),
        )
    }

    /// Fleet `i`'s state and last results.
    pub fn get_fleet_state(&self, i: usize) -> Result<Vec<u8>> {
        let f = self.fleet(i)?;
        self.snapshot(vec![(f.state.clone(), f.res.clone())])
    }

    fn fleet(&self, i: usize) -> Result<&Fleet> {
        self.fleets.get(i).ok_or_else(|| {
            Error::State(format!(
                "fleet index {i} is out of range for a batch of {} fleets",
                self.fleets.len()
            ))
        })
    }

    /// Decode and check a snapshot against this batch: same configuration, well-formed states.
    fn load(&self, bytes: &[u8], fleets: Option<usize>) -> Result<Snapshot> {
        let s = decode(bytes)?;
        if s.config != self.shared.cfg {
            return Err(Error::State(format!(
                "the state belongs to another configuration: {}",
                config_difference(&s.config, &self.shared.cfg)
            )));
        }
        if let Some(e) = fleets {
            if s.fleets.len() != e {
                return Err(Error::State(format!(
                    "the state holds {} fleets, this batch has {e} (use set_fleet_state for one \
                     fleet)",
                    s.fleets.len()
                )));
            }
        } else if s.fleets.len() != 1 {
            return Err(Error::State(format!(
                "set_fleet_state takes one fleet's state (get_fleet_state), this one holds {}",
                s.fleets.len()
            )));
        }
        let n = self.shared.n();
        let o = self.shared.obs_dim();
        for (st, r) in &s.fleets {
            let d = &st.drones;
            let ok = [
                d.rigid.len(),
                d.motors.len(),
                d.scales.len(),
                d.status.len(),
                st.cmd.reference.len(),
                st.cmd.last_h.len(),
                st.cmd.action_norm.len(),
                st.cmd.rate_cmd.len(),
                st.world.gusts.len(),
                st.rng.disturbance.len(),
                st.rng.planner.len(),
                r.cost.len(),
                r.dead_band.len(),
                r.collided.len(),
                r.reward.len(),
                r.terminated.len(),
                r.truncated.len(),
            ]
            .iter()
            .all(|&l| l == n)
                && r.obs.len() == n * o
                && r.final_obs.len() == n * o
                && r.final_info.len() == final_info_dim(n)
                && st.heard.len()
                    == if self.shared.cfg.comm.latency > 0 {
                        self.shared.cfg.comm.latency + 1
                    } else {
                        0
                    }
                && st
                    .heard
                    .iter()
                    .all(|b| b.p.len() == n && b.v.len() == n && b.active.len() == n);
            if !ok {
                return Err(Error::State(
                    "the state is corrupted: its arrays do not match the configuration".into(),
                ));
            }
            let t = &self.shared.timing;
            let bad = st
                .implausible(self.shared.cfg.sim.plan_dt, t.max_steps)
                .or_else(|| {
                    // Metrics and the final infos hold NaN for what is undefined (t_c before
                    // convergence); everything else a step writes is finite.
                    let f32s = r.obs.iter().chain(&r.final_obs).chain(&r.reward);
                    (!(f32s.into_iter().all(|x| x.is_finite())
                        && r.cost.iter().all(|x| x.is_finite())))
                    .then(|| "the last results: a non-finite observation, reward or cost".into())
                });
            if let Some(what) = bad {
                return Err(Error::State(format!(
                    "the state is corrupted: {what} (expected bytes from get_state or \
                     get_fleet_state, unedited)"
                )));
            }
        }
        Ok(s)
    }

    fn install(&mut self, i: usize, state: FleetState, res: Results) {
        let sh = &self.shared;
        let f = &mut self.fleets[i];
        f.state = state;
        f.res = res;
        // A restored state has had its episode: the next one moves its comm key on.
        f.fresh_streams = false;
        f.state
            .drones
            .params_into(&sh.cfg, &sh.airframe, &mut f.params);
        f.stamp = stages::next_stamp();
    }

    /// Restore every fleet from [`Batch::get_state`] bytes and rewrite the outputs.
    pub fn set_state(&mut self, bytes: &[u8], out: &mut Outputs<'_>) -> Result<()> {
        out.check(self.fleets.len(), self.dims())?;
        let s = self.load(bytes, Some(self.fleets.len()))?;
        self.seed = s.seed;
        for (i, (st, r)) in s.fleets.into_iter().enumerate() {
            self.install(i, st, r);
        }
        self.poisoned = None;
        self.emit_restored(out)
    }

    /// Restore fleet `i` from [`Batch::get_fleet_state`] bytes (of any fleet of a batch with
    /// the same configuration: the clone then replays its source) and rewrite the outputs.
    pub fn set_fleet_state(&mut self, i: usize, bytes: &[u8], out: &mut Outputs<'_>) -> Result<()> {
        self.fleet(i)?;
        out.check(self.fleets.len(), self.dims())?;
        let s = self.load(bytes, None)?;
        let (st, r) = s.fleets.into_iter().next().expect("checked: one fleet");
        self.install(i, st, r);
        self.emit_restored(out)
    }

    /// Rewrite every output from the fleets after a restore. In same-step mode that includes
    /// the final rows of the fleets whose episode did not just end: a step leaves such a row
    /// as it was (what the fleet's last ending wrote, kept in its `Results`), so a batch that
    /// never ran (a pickled copy, `set_state` into a fresh batch) showed zeros there while the
    /// uninterrupted run showed the last ending's values.
    fn emit_restored(&mut self, out: &mut Outputs<'_>) -> Result<()> {
        let same = self.autoreset == AutoReset::SameStep;
        self.for_each(out, usize::MAX, |_, fl, o, k, d| fl.emit(o, k, d, same))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::outputs::OwnedOutputs;
    use crate::rng::{self, Rng, Stream};
    use crate::simd::Precision;
    use rand::RngExt;

    fn batch(name: &str, n: usize, e: usize, threads: usize) -> (Batch, OwnedOutputs) {
        let cfg = crate::scenario::config(name, n).unwrap();
        let b = Batch::new(cfg, e, 11, Some(threads), AutoReset::SameStep).unwrap();
        let out = OwnedOutputs::new(e, b.dims());
        (b, out)
    }

    fn actions(b: &Batch, rng: &mut Rng) -> Vec<f32> {
        let k = b.num_fleets() * b.shared.n() * b.shared.act_dim;
        (0..k).map(|_| rng.random::<f32>() * 2.2 - 1.1).collect()
    }

    /// `steps` steps of random actions; every output of every step, concatenated.
    fn run(b: &mut Batch, out: &mut OwnedOutputs, steps: usize, rng: &mut Rng) -> Vec<u8> {
        let mut trace = Vec::new();
        for _ in 0..steps {
            let a = actions(b, rng);
            b.step(&a, &mut out.view()).unwrap();
            trace.extend(out.obs.iter().flat_map(|x| x.to_le_bytes()));
            trace.extend(out.reward.iter().flat_map(|x| x.to_le_bytes()));
            trace.extend(out.position.iter().flat_map(|x| x.to_le_bytes()));
            trace.extend(out.done.iter().map(|d| u8::from(*d)));
        }
        trace
    }

    #[test]
    fn a_restored_batch_continues_bit_identically() {
        let (mut b, mut out) = batch("disturbance", 3, 6, 1);
        let mut rng = rng::stream(5, 0, 0, Stream::Action);
        run(&mut b, &mut out, 137, &mut rng);
        let snap = b.get_state().unwrap();
        let at_snap = out.clone();
        let rng_at_snap = rng.clone();
        let first = run(&mut b, &mut out, 250, &mut rng);
        // Into the same batch, and into a fresh one on another thread count.
        for threads in [1, 2] {
            let (mut c, mut cout) = batch("disturbance", 3, 6, threads);
            c.set_state(&snap, &mut cout.view()).unwrap();
            assert_eq!(cout, at_snap, "restored outputs differ");
            let mut r = rng_at_snap.clone();
            assert_eq!(run(&mut c, &mut cout, 250, &mut r), first);
        }
        b.set_state(&snap, &mut out.view()).unwrap();
        let mut r = rng_at_snap.clone();
        assert_eq!(run(&mut b, &mut out, 250, &mut r), first);
    }

    #[test]
    fn a_masked_step_leaves_the_other_fleets_as_they_were() {
        // step_some steps the fleets of the mask only: the others' state, streams and
        // results stay, and their rows show their last step again (as after a restore).
        let (mut b, mut out) = batch("disturbance", 3, 5, 2);
        let mut rng = rng::stream(3, 0, 0, Stream::Action);
        run(&mut b, &mut out, 4, &mut rng);
        let (before, rows) = (b.get_state().unwrap(), out.clone());
        let (mut twin, mut out_t) = batch("disturbance", 3, 5, 2);
        twin.set_state(&before, &mut out_t.view()).unwrap();
        let a = actions(&b, &mut rng);
        let only = [true, false, true, false, false];
        b.step_some(&a, Some(&only), &mut out.view()).unwrap();
        twin.step(&a, &mut out_t.view()).unwrap();
        let old = decode(&before).unwrap();
        for (i, on) in only.iter().enumerate() {
            if *on {
                assert_eq!(b.fleets[i].state, twin.fleets[i].state);
            } else {
                assert_eq!(b.fleets[i].state, old.fleets[i].0, "fleet {i} moved");
                assert_eq!(b.fleets[i].res, old.fleets[i].1);
            }
        }
        let o = out.obs.len() / 5;
        assert_eq!(out.obs[o..2 * o], rows.obs[o..2 * o]);
        assert_eq!(out.obs[..o], out_t.obs[..o]);
        let e = b
            .step_some(&a, Some(&[true; 4]), &mut out.view())
            .unwrap_err();
        assert!(e.to_string().contains("(5,)"), "{e}");
    }

    #[test]
    fn a_restore_shows_the_final_rows_of_fleets_between_endings() {
        // Same-step mode writes a fleet's final rows when it ends; until its next ending they
        // show that one. A restore into a batch that never ran rewrote them only for fleets
        // that had just ended, so its outputs differed from the source's.
        let mut cfg = crate::scenario::config("disturbance", 3).unwrap();
        cfg.sim.episode_time = 1.0;
        let mut b = Batch::new(cfg.clone(), 3, 2, Some(1), AutoReset::SameStep).unwrap();
        let mut out = OwnedOutputs::new(3, b.dims());
        let mut rng = rng::stream(4, 0, 0, Stream::Action);
        run(&mut b, &mut out, 13, &mut rng); // an ending at step 10, then mid-episode
        assert!(!out.done.iter().any(|d| *d));
        assert!(out.final_obs.iter().any(|x| *x != 0.0));
        let (snap, one) = (b.get_state().unwrap(), b.get_fleet_state(2).unwrap());
        let mut c = Batch::new(cfg.clone(), 3, 9, Some(2), AutoReset::SameStep).unwrap();
        let mut cout = OwnedOutputs::new(3, c.dims());
        c.set_state(&snap, &mut cout.view()).unwrap();
        assert_eq!(cout, out);
        let mut d = Batch::new(cfg, 3, 9, Some(1), AutoReset::SameStep).unwrap();
        let mut dout = OwnedOutputs::new(3, d.dims());
        d.set_fleet_state(2, &one, &mut dout.view()).unwrap();
        let f = out.final_obs.len() / 3;
        assert_eq!(dout.final_obs[2 * f..], out.final_obs[2 * f..]);
        let fi = out.final_info.len() / 3;
        assert_eq!(dout.final_info[2 * fi..], out.final_info[2 * fi..]);
    }

    #[test]
    fn every_episode_of_a_fleet_draws_its_comm_from_another_key() {
        let keys = |cfg: &Config| {
            let mut b = Batch::new(cfg.clone(), 2, 5, Some(1), AutoReset::SameStep).unwrap();
            let mut out = OwnedOutputs::new(2, b.dims());
            let first = rng::key(5, 1, rng::FLEET, Stream::Comm);
            assert_eq!(
                b.fleets[1].state.rng.comm, first,
                "the first episode's is (seed, fleet)'s"
            );
            let mut seen = vec![first];
            // Autoresets (episodes of 5 steps) and resets that continue the streams.
            for _ in 0..12 {
                b.step(&vec![0.0; b.shared.n() * 2 * 2], &mut out.view())
                    .unwrap();
                seen.push(b.fleets[1].state.rng.comm);
            }
            b.reset_mask(&[true, true], &mut out.view()).unwrap();
            seen.push(b.fleets[1].state.rng.comm);
            // A reset with the seed restarts them: the first episode's key again.
            b.reset(5, &mut out.view()).unwrap();
            assert_eq!(b.fleets[1].state.rng.comm, first);
            seen.sort_unstable();
            seen.dedup();
            seen.len()
        };
        let mut cfg = crate::scenario::config("fixed_target", 3).unwrap();
        cfg.sim.episode_time = 0.5;
        // Perfect communication draws nothing: its key (in snapshots) never moves.
        assert_eq!(keys(&cfg), 1);
        for (dropout, noise) in [(0.2, 0.0), (0.0, 0.1)] {
            cfg.comm.dropout = dropout;
            cfg.comm.range_noise = noise;
            assert_eq!(
                keys(&cfg),
                1 + 2 + 1,
                "two autoresets and a reset: four episodes"
            );
        }
    }

    #[test]
    fn the_parameter_packs_kept_between_steps_change_no_result() {
        // Episodes of 4.5 s with a member failing at 3 s (its lane moves the others along) and
        // parameters randomised per episode; 7 fleets of 3, so the last group is short.
        let mut cfg = crate::scenario::config("member_failure", 3).unwrap();
        cfg.sim.episode_time = 4.5;
        cfg.randomize.mass = 0.2;
        cfg.randomize.inertia = 0.2;
        cfg.randomize.thrust = 0.1;
        for precision in [Precision::F32, Precision::F64] {
            cfg.sim.precision = precision;
            let trace = |fresh_packs: bool| {
                let mut b = Batch::new(cfg.clone(), 7, 3, Some(1), AutoReset::SameStep).unwrap();
                let mut out = OwnedOutputs::new(7, b.dims());
                let mut rng = rng::stream(9, 0, 0, Stream::Action);
                let mut trace = Vec::new();
                for _ in 0..130 {
                    if fresh_packs {
                        b.fleets
                            .iter_mut()
                            .for_each(|f| f.packs = PackCache::default());
                    }
                    trace.extend(run(&mut b, &mut out, 1, &mut rng));
                }
                trace
            };
            assert_eq!(trace(false), trace(true), "{precision:?}");
        }
    }

    #[test]
    fn a_cloned_fleet_replays_its_source() {
        let (mut b, mut out) = batch("disturbance", 3, 4, 1);
        let mut rng = rng::stream(6, 0, 0, Stream::Action);
        run(&mut b, &mut out, 20, &mut rng);
        let s0 = b.get_fleet_state(0).unwrap();
        b.set_fleet_state(3, &s0, &mut out.view()).unwrap();
        let per = 3 * b.shared.act_dim;
        for _ in 0..200 {
            let mut a = actions(&b, &mut rng);
            let (src, dst) = a.split_at_mut(3 * per);
            dst.copy_from_slice(&src[..per]);
            b.step(&a, &mut out.view()).unwrap();
            let obs = |f: usize| &out.obs[f * out.obs.len() / 4..(f + 1) * out.obs.len() / 4];
            assert_eq!(obs(0), obs(3));
            assert_eq!(out.reward[0..3], out.reward[9..12]);
        }
        assert_ne!(b.fleets[0].state, b.fleets[1].state);
    }

    #[test]
    fn foreign_or_broken_states_are_rejected_and_change_nothing() {
        let (mut b, mut out) = batch("fixed_target", 3, 2, 1);
        let before = b.get_state().unwrap();
        let (other_n, _) = batch("fixed_target", 4, 2, 1);
        let (other_sc, _) = batch("member_failure", 3, 2, 1);
        let (other_e, _) = batch("fixed_target", 3, 3, 1);
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (other_n.get_state().unwrap(), "n_agents = 4"),
            (other_sc.get_state().unwrap(), "`failures` section differs"),
            (other_e.get_state().unwrap(), "holds 3 fleets"),
            (b"not a state".to_vec(), "not a uav_env state"),
            (before[..before.len() / 2].to_vec(), "not a uav_env state"),
            (
                encode(&Snapshot {
                    format: STATE_FORMAT.into(),
                    version: 99,
                    config: b.shared.cfg.clone(),
                    seed: 0,
                    fleets: vec![],
                })
                .unwrap(),
                "state version 99",
            ),
        ];
        for (bytes, msg) in cases {
            let e = b
                .set_state(&bytes, &mut out.view())
                .unwrap_err()
                .to_string();
            assert!(e.contains(msg), "{e:?} should mention {msg:?}");
            assert_eq!(b.get_state().unwrap(), before);
        }
        let one = b.get_fleet_state(0).unwrap();
        assert!(b.set_state(&one, &mut out.view()).is_err());
        assert!(b
            .set_fleet_state(0, &before, &mut out.view())
            .unwrap_err()
            .to_string()
            .contains("one fleet"));
        assert!(b.get_fleet_state(2).is_err());
    }

    /// Fleet 0's snapshot of `b` with `edit` applied, encoded with a valid checksum.
    fn edited(b: &Batch, edit: impl Fn(&mut FleetState, &mut Results)) -> Vec<u8> {
        let mut s = decode(&b.get_state().unwrap()).unwrap();
        let (st, r) = &mut s.fleets[0];
        edit(st, r);
        encode(&s).unwrap()
    }

    #[test]
    fn corrupted_or_implausible_states_are_refused_and_change_nothing() {
        let (mut b, mut out) = batch("disturbance", 3, 2, 1);
        let mut rng = rng::stream(3, 0, 0, Stream::Scenario);
        for _ in 0..5 {
            let a = actions(&b, &mut rng);
            b.step(&a, &mut out.view()).unwrap();
        }
        let before = b.get_state().unwrap();
        let mut cases: Vec<(Vec<u8>, &str)> = vec![
            (
                edited(&b, |st, _| st.drones.rigid[1].p.x = f64::NAN),
                "drone 1: a non-finite position",
            ),
            (
                edited(&b, |st, _| st.drones.rigid[0].q.w *= 1.01),
                "drone 0: its attitude is not a unit quaternion",
            ),
            (
                edited(&b, |st, _| st.drones.scales[2][0] = 0.0),
                "drone 2: a randomisation factor",
            ),
            (
                edited(&b, |st, _| st.world.gusts[0].remaining = f64::INFINITY),
                "drone 0: a gust",
            ),
            (
                edited(&b, |st, _| st.world.wind.y = f64::NEG_INFINITY),
                "world: a non-finite",
            ),
            (edited(&b, |st, _| st.clock.time += 0.05), "clock: time"),
            (
                edited(&b, |st, _| {
                    st.clock.step_count = b.shared.timing.max_steps + 1
                }),
                "clock: time",
            ),
            (
                edited(&b, |_, r| r.obs[4] = f32::NAN),
                "a non-finite observation",
            ),
        ];
        // Any byte changed, dropped or added breaks the checksum (or the CBOR around it).
        for k in [0, 7, before.len() / 3, before.len() / 2, before.len() - 6] {
            let mut x = before.clone();
            x[k] ^= 0x10;
            cases.push((x, ""));
        }
        cases.push((before[..before.len() - 1].to_vec(), ""));
        cases.push((
            [before.as_slice(), &[0]].concat(),
            "checksum does not match",
        ));
        for (bytes, msg) in cases {
            let e = b
                .set_state(&bytes, &mut out.view())
                .unwrap_err()
                .to_string();
            assert!(e.contains(msg), "{e:?} should mention {msg:?}");
            assert_eq!(b.get_state().unwrap(), before);
        }
        let one = edited(&b, |st, _| st.drones.motors[0].x = f64::NAN);
        let one = {
            let mut s = decode(&one).unwrap();
            s.fleets.truncate(1);
            encode(&s).unwrap()
        };
        let e = b.set_fleet_state(1, &one, &mut out.view()).unwrap_err();
        assert!(e.to_string().contains("motor thrust"), "{e}");
        assert_eq!(b.get_state().unwrap(), before);
    }

    #[test]
    fn version_2_and_3_states_still_restore() {
        let (mut b, mut out) = batch("member_failure", 3, 2, 1);
        let mut rng = rng::stream(5, 0, 0, Stream::Scenario);
        let steps: Vec<Vec<f32>> = (0..40).map(|_| actions(&b, &mut rng)).collect();
        for a in &steps[..20] {
            b.step(a, &mut out.view()).unwrap();
        }
        let mut s = decode(&b.get_state().unwrap()).unwrap();
        s.version = 2;
        for (_, r) in &mut s.fleets {
            r.final_info.truncate(v3_final_info_dim(3)); // as versions 2 and 3 wrote it
        }
        let mut v2 = Vec::new();
        ciborium::into_writer(&s, &mut v2).unwrap();
        let (mut c, mut out_c) = batch("member_failure", 3, 2, 1);
        c.set_state(&v2, &mut out_c.view()).unwrap();
        // Version 3: version 2 with the checksum.
        s.version = 3;
        let (mut d, mut out_d) = batch("member_failure", 3, 2, 1);
        d.set_state(&encode(&s).unwrap(), &mut out_d.view())
            .unwrap();
        assert_eq!(d.get_state().unwrap(), c.get_state().unwrap());
        for a in &steps[20..] {
            b.step(a, &mut out.view()).unwrap();
            c.step(a, &mut out_c.view()).unwrap();
        }
        assert_eq!(b.fleets[0].state, c.fleets[0].state);
        assert_eq!(out.obs, out_c.obs);
    }

    #[test]
    fn planner_sections_are_part_of_the_config() {
        let (mut b, _) = batch("fixed_target", 3, 1, 1);
        let mut cfg = b.shared.cfg.clone();
        cfg.pso.particles = 12;
        b.set_planner_sections(cfg.clone()).unwrap();
        assert_eq!(b.shared.planner.pso.particles, 12);
        assert_eq!(b.shared.cfg.pso.particles, 12);
        cfg.cost.rho = 1.0;
        let e = b.set_planner_sections(cfg).unwrap_err().to_string();
        assert!(e.contains("one cost"), "{e}");
        assert_eq!(b.shared.cfg.cost.rho, 5.0);
    }
}
