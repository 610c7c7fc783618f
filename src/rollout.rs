//! Closed-loop episodes: the worker's physics, the sensor model and a controller, in lockstep
//! over a batch of environments.

use crate::error::{Result, TriageError};
use crate::method::Recovery;
use crate::sensor::{wilson95, Draw, NoiseRow, SensorModel, SensorNoise};
use crate::worker::Physics;
use crate::ScoringBackend;
use serde::Serialize;

pub use crate::perturb::{Condition, EnvParams};

/// What a population's cell runs: its condition, its episodes, and (None: the controller's own)
/// its gates and their hysteresis.
#[derive(Debug, Clone)]
pub struct PopCell {
    pub condition: Condition,
    pub episodes: usize,
    pub gates: Option<(crate::method::Gates, Option<crate::method::Hysteresis>)>,
    /// Episodes whose cube height per step is kept (the first ones).
    pub trajectories: usize,
}

/// One environment of a round: its cell and its episode's index in that cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Slot {
    pub cell: usize,
    pub episode: u64,
}

/// Chooses the actions of one control step for the whole batch.
pub trait Controller {
    /// A new batch of episodes starts: environment i runs `slots[i]`, of `cells[slots[i].cell]`.
    fn begin(&mut self, cells: &[PopCell], slots: &[Slot]);
    /// `obs_phys` is the clean observation; `noise` the sensor model's per-environment streams;
    /// `valid` marks environments whose state is still finite.
    fn act(&mut self, t: usize, obs_phys: &[f32], valid: &[bool], noise: &mut SensorNoise, actions: &mut [f32]) -> Result<()>;
    /// As `act`, with the clean observation in the buffer the scoring backend shares with the
    /// physics (the `device` transport), and the actions left there for it.
    fn act_shared(&mut self, _t: usize, _valid: &[bool], _noise: &mut SensorNoise) -> Result<()> {
        Err(TriageError::Config("this controller needs the observations on the host: use --transport shm".into()))
    }
    /// The batch's episodes have ended, at this last observation.
    fn end(&mut self, _obs_phys: &[f32], _valid: &[bool]) {}
    /// The steps recorded for a cell so far, taken (None: this controller records none).
    fn take_record(&mut self, _cell: usize) -> Option<StepRecord> {
        None
    }
    /// Called while the physics of the next step runs: take that step's sensor draws now
    /// ([`SensorNoise::draw_ahead`]), so that `act` only adds them, and have the backend encode
    /// that step's work ([`ScoringBackend::prepare_step`]). Same bits either way.
    /// `physics_on_host_cores`: the physics runs on this host's cores (the draws would slow it).
    fn draw_ahead(&mut self, _noise: &mut SensorNoise, _physics_on_host_cores: bool) {}
}

/// Whether to draw ahead: as set, else only where the physics does not run on the host's cores
/// (MJX on a GPU: the host is idle while it steps; MuJoCo's thread pool would lose the cores).
fn draws_ahead(setting: Option<bool>, physics_on_host_cores: bool) -> bool {
    setting.unwrap_or(!physics_on_host_cores)
}

/// The frozen policy on raw (sensor) observations, with no intervention (Vanilla), or with
/// every action dampened (Dampen-only: [`PolicyOnly::dampened`]); no score is computed.
pub struct PolicyOnly<'a> {
    pub backend: &'a mut dyn ScoringBackend,
    /// Vanilla's gates, or Dampen-only's.
    gates: crate::method::Gates,
    /// Take each step's sensor draws while the physics runs (same bits; see
    /// [`Controller::draw_ahead`]); None: only where the physics is off the host's cores.
    pub draw_ahead: Option<bool>,
    raw: Vec<f32>,
    out: crate::backend::StepOutput,
}

impl<'a> PolicyOnly<'a> {
    pub fn new(backend: &'a mut dyn ScoringBackend) -> Self {
        PolicyOnly { backend, gates: crate::method::Gates::vanilla(), draw_ahead: None, raw: Vec::new(), out: Default::default() }
    }

    /// Dampen-only at `alpha` (every action scaled by 1 - alpha); alpha 0 is Vanilla.
    pub fn dampened(backend: &'a mut dyn ScoringBackend, alpha: f32) -> Self {
        let gates = if alpha == 0.0 { crate::method::Gates::vanilla() } else { crate::method::Gates::dampen_only(alpha) };
        PolicyOnly { gates, ..Self::new(backend) }
    }
}

impl Controller for PolicyOnly<'_> {
    fn begin(&mut self, _cells: &[PopCell], _slots: &[Slot]) {}
    fn act(&mut self, _t: usize, obs_phys: &[f32], _valid: &[bool], noise: &mut SensorNoise, actions: &mut [f32]) -> Result<()> {
        self.raw.resize(obs_phys.len(), 0.0);
        noise.corrupt(obs_phys, &mut self.raw)?;
        self.backend.policy(&self.raw, actions)?;
        if self.gates.dampen == crate::method::GateRule::Always {
            let ad = self.backend.spec().act_dim;
            crate::method::dampen(actions, std::iter::repeat((true, self.gates.keep())), ad);
        }
        Ok(())
    }
    fn act_shared(&mut self, t: usize, valid: &[bool], noise: &mut SensorNoise) -> Result<()> {
        let n = valid.len();
        // the fused step with no gate: its policy reads o_used = o_raw, as `policy` would
        noise.offsets(None, &mut self.raw)?;
        let input =
            crate::backend::SharedStepInput { n, noise_raw: &self.raw, noise_recovered: &[], has_prev: t > 0, gates: self.gates, rows: &[], staged: false };
        self.backend.step_shared(&input, &mut self.out)
    }
    fn draw_ahead(&mut self, noise: &mut SensorNoise, physics_on_host_cores: bool) {
        if draws_ahead(self.draw_ahead, physics_on_host_cores) {
            noise.draw_ahead(&[Draw::Corrupt]);
        }
    }
}

/// Outcome of a set of episodes (one cell's).
#[derive(Debug, Clone, Serialize)]
pub struct Outcome {
    pub condition: String,
    /// Dampening factor applied to every action (0: none).
    pub alpha: f32,
    pub episodes: usize,
    pub successes: usize,
    pub invalid: usize,
    pub success_rate: f64,
    pub ci95: (f64, f64),
    /// Seconds from the cell's first reset to its last step; in a population the cells of a
    /// round share its time, each in proportion to its environments.
    pub wall_s: f64,
    pub env_steps_per_s: f64,
    /// Seconds the worker reported inside physics (stepping and observation assembly).
    pub physics_s: f64,
    /// Seconds of the host's step calls to the worker (physics plus both transfers).
    pub worker_call_s: f64,
    /// Seconds inside the controller (sensor model, scoring, policy, gates, bookkeeping).
    pub controller_s: f64,
    /// Seconds taking sensor draws ahead, while the worker stepped the physics.
    pub ahead_s: f64,
    /// Seconds of the batches' resets (the worker's reset and the controllers' set-up), which
    /// bare stepping benchmarks leave out of their time.
    pub reset_s: f64,
    /// Each episode's result, in episode order: `1` success, `0` failure, invalid: `x` (a
    /// non-finite state or action) or `e` (the solver threw the cube). Episode e of every method of a condition starts from the
    /// same state and sees the same sensor noise, so two methods' strings pair up.
    pub per_episode: String,
    /// The cube's height per step of the first episodes (the cell's `trajectories`).
    #[serde(skip)]
    pub heights: Vec<Vec<f32>>,
    /// The controllers' record of the cell's steps (None where they record none).
    #[serde(skip)]
    pub record: Option<StepRecord>,
}

/// The frozen policy's episodes under `cond`: Vanilla, or Dampen-only at `alpha` > 0 (every
/// action scaled by 1 - alpha), as [`run_episodes`] runs them.
#[allow(clippy::too_many_arguments)]
pub fn run_policy(
    physics: &mut dyn Physics,
    backend: &mut dyn ScoringBackend,
    cond: &Condition,
    alpha: f32,
    episodes: usize,
    envs: usize,
    steps: usize,
    seed: u64,
    progress: impl FnMut(usize, usize),
) -> Result<Outcome> {
    if !(0.0..1.0).contains(&alpha) {
        return Err(TriageError::Config(format!("alpha {alpha} is outside [0, 1): a' = (1 - alpha) a")));
    }
    let mut ctl = PolicyOnly::dampened(backend, alpha);
    let mut o = run_episodes(physics, &mut ctl, cond, episodes, envs, steps, seed, progress)?;
    o.alpha = alpha;
    Ok(o)
}

/// Runs `episodes` episodes of `steps` control steps under `cond`, in batches of up to `envs`.
/// Episode e starts from the state the worker draws for (seed, e), and draws that episode's
/// sensor streams of the condition (the same for every method: a paired design).
#[allow(clippy::too_many_arguments)]
pub fn run_episodes(
    physics: &mut dyn Physics,
    controller: &mut dyn Controller,
    cond: &Condition,
    episodes: usize,
    envs: usize,
    steps: usize,
    seed: u64,
    progress: impl FnMut(usize, usize),
) -> Result<Outcome> {
    run_episodes_grouped(&mut [physics], &mut [controller], cond, episodes, envs, steps, seed, progress)
}

/// As [`run_episodes`], with G groups of environments in flight at once (see
/// [`run_population`]).
#[allow(clippy::too_many_arguments)]
pub fn run_episodes_grouped(
    physics: &mut [&mut dyn Physics],
    controllers: &mut [&mut dyn Controller],
    cond: &Condition,
    episodes: usize,
    envs: usize,
    steps: usize,
    seed: u64,
    progress: impl FnMut(usize, usize),
) -> Result<Outcome> {
    let cells = [PopCell { condition: cond.clone(), episodes, gates: None, trajectories: 0 }];
    let mut out = None;
    run_population(
        physics,
        controllers,
        &cells,
        envs,
        steps,
        seed,
        |_, o| {
            out = Some(o);
            Ok(())
        },
        progress,
    )?;
    out.ok_or_else(|| TriageError::Config("the run ended before its cell".into()))
}

/// An environment's action latency: the actions chosen, applied `steps` control steps later
/// (zero actions before the first arrives).
struct Delay {
    row: usize,
    steps: usize,
    queue: std::collections::VecDeque<Vec<f32>>,
}

impl Delay {
    /// Takes the action just chosen and leaves in its place the one to apply now.
    fn apply(&mut self, action: &mut [f32]) {
        self.queue.push_back(action.to_vec());
        if self.queue.len() > self.steps {
            let due = self.queue.pop_front().expect("longer than steps");
            action.copy_from_slice(&due);
        } else {
            action.fill(0.0);
        }
    }
}

/// A cell's results while its episodes run.
#[derive(Default)]
struct CellTally {
    done: usize,
    per_episode: Vec<u8>,
    heights: Vec<(u64, Vec<f32>)>,
    wall_s: f64,
    physics_s: f64,
    worker_call_s: f64,
    controller_s: f64,
    ahead_s: f64,
    reset_s: f64,
}

/// Where a population run's time went.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct PopulationTimes {
    pub wall_s: f64,
    /// The first round's reset and first control step (MJX compiles its programs there).
    pub startup_s: f64,
    /// Of the start-up: the first round's reset (host and workers), the workers' own part of
    /// it, and the workers' own time of the first control step (the compile or its cache's load).
    pub first_reset_s: f64,
    pub first_reset_worker_s: f64,
    pub first_step_worker_s: f64,
    /// The later rounds' resets.
    pub reset_s: f64,
    /// The rest: stepping (physics, scoring, policy and bookkeeping), and the env-steps in it.
    pub stepping_s: f64,
    pub stepping_env_steps: usize,
}

impl PopulationTimes {
    /// Env-steps per second of the stepping (startup and resets left out).
    pub fn stepping_rate(&self) -> f64 {
        self.stepping_env_steps as f64 / self.stepping_s.max(1e-12)
    }
}

/// Runs the episodes of several cells as one population: the cells' episodes in order (cell
/// by cell, episode by episode), up to `envs` at a time in each of G groups (a worker and a
/// controller each: while one group's worker steps its physics, the host runs the controllers
/// of the others). Each environment carries its cell's condition (sensor model, mass and
/// friction), gates and episode index, so an episode's numbers do not depend on which others
/// share its batch. `on_cell` gets each cell as its last episode ends; `progress` the episodes
/// done of all.
#[allow(clippy::too_many_arguments)]
pub fn run_population(
    physics: &mut [&mut dyn Physics],
    controllers: &mut [&mut dyn Controller],
    cells: &[PopCell],
    envs: usize,
    steps: usize,
    seed: u64,
    mut on_cell: impl FnMut(usize, Outcome) -> Result<()>,
    mut progress: impl FnMut(usize, usize),
) -> Result<PopulationTimes> {
    let t_run = std::time::Instant::now();
    let mut times = PopulationTimes::default();
    let groups = physics.len();
    let total: usize = cells.iter().map(|c| c.episodes).sum();
    if envs == 0 || groups == 0 || controllers.len() != groups || cells.is_empty() || cells.iter().any(|c| c.episodes == 0) {
        return Err(TriageError::Config("episodes, environments and groups must be positive, one controller per group".into()));
    }
    let od = physics[0].info().obs_dim;
    let ad = physics[0].info().act_dim;
    let models: Vec<SensorModel> = cells.iter().map(|c| c.condition.sensor(od)).collect();
    let streams: Vec<u64> = cells.iter().map(|c| crate::sensor::stream_seed(seed, &c.condition.name)).collect();
    let slots: Vec<Slot> = cells.iter().enumerate().flat_map(|(c, cell)| (0..cell.episodes as u64).map(move |e| Slot { cell: c, episode: e })).collect();
    let mut tally: Vec<CellTally> = cells.iter().map(|c| CellTally { per_episode: vec![b'0'; c.episodes], ..Default::default() }).collect();
    let mut next = 0usize;
    while next < slots.len() {
        // one round: up to one batch per group
        let tr = std::time::Instant::now();
        let mut live = Vec::new();
        let first_round = next == 0;
        for g in 0..groups {
            let batch = &slots[next..(next + envs).min(slots.len())];
            if batch.is_empty() {
                break;
            }
            next += batch.len();
            let params: Vec<EnvParams> = batch.iter().map(|s| cells[s.cell].condition.env_params()).collect();
            let episodes: Vec<u64> = batch.iter().map(|s| s.episode).collect();
            let o = physics[g].reset(seed, &episodes, &params)?;
            if first_round {
                times.first_reset_worker_s += o.physics_seconds as f64;
            }
            let rows: Vec<NoiseRow> = batch.iter().map(|s| NoiseRow { model: s.cell, seed: streams[s.cell], episode: s.episode }).collect();
            let noise = SensorNoise::rows(models.clone(), &rows)?;
            controllers[g].begin(cells, batch);
            let kept: Vec<(usize, Vec<f32>)> = batch
                .iter()
                .enumerate()
                .filter(|(_, s)| (s.episode as usize) < cells[s.cell].trajectories)
                .map(|(i, _)| (i, Vec::with_capacity(steps)))
                .collect();
            let delays: Vec<Delay> = batch
                .iter()
                .enumerate()
                .filter(|(_, s)| cells[s.cell].condition.latency > 0)
                .map(|(i, s)| Delay { row: i, steps: cells[s.cell].condition.latency as usize, queue: Default::default() })
                .collect();
            if o.on_device && !delays.is_empty() {
                return Err(TriageError::Config("an action latency needs the actions on the host: use --transport shm".into()));
            }
            live.push((g, batch, o, noise, vec![0.0f32; batch.len() * ad], kept, delays));
        }
        let round_n = live.iter().map(|l| l.1.len()).sum::<usize>();
        let (mut physics_s, mut worker_call_s, mut controller_s, mut ahead_s) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        let reset_s = tr.elapsed().as_secs_f64();
        let before = next - round_n;
        if first_round {
            times.first_reset_s = reset_s;
        } else {
            times.reset_s += reset_s;
        }
        for t in 0..steps {
            if t > 0 && t % 10 == 0 {
                // the round's episodes counted by the share of their steps taken
                progress(before + (round_n * t) / steps, total);
            }
            for (k, (g, _, o, noise, actions, kept, delays)) in live.iter_mut().enumerate() {
                if t > 0 {
                    let tw = std::time::Instant::now();
                    *o = physics[*g].recv_step()?;
                    worker_call_s += tw.elapsed().as_secs_f64();
                    physics_s += o.physics_seconds as f64;
                    if t == 1 && first_round {
                        times.first_step_worker_s += o.physics_seconds as f64;
                    }
                    if t == 1 && k == 0 && first_round {
                        times.startup_s = tr.elapsed().as_secs_f64();
                    } else {
                        times.stepping_env_steps += o.n;
                    }
                }
                for (i, h) in kept.iter_mut() {
                    h.push(o.height[*i]);
                }
                let tc = std::time::Instant::now();
                if o.on_device {
                    controllers[*g].act_shared(t, &o.valid, noise)?;
                } else {
                    controllers[*g].act(t, &o.obs, &o.valid, noise, actions)?;
                }
                let tw = std::time::Instant::now();
                controller_s += (tw - tc).as_secs_f64();
                if o.on_device {
                    physics[*g].send_step_shared()?;
                } else {
                    for d in delays.iter_mut() {
                        d.apply(&mut actions[d.row * ad..(d.row + 1) * ad]);
                    }
                    physics[*g].send_step(actions)?;
                }
                let ta = std::time::Instant::now();
                worker_call_s += (ta - tw).as_secs_f64();
                if t + 1 < steps {
                    controllers[*g].draw_ahead(noise, physics[*g].on_host_cores());
                    ahead_s += ta.elapsed().as_secs_f64();
                }
            }
        }
        for (g, batch, o, _, _, kept, _) in live.iter_mut() {
            let tw = std::time::Instant::now();
            *o = physics[*g].recv_step()?;
            worker_call_s += tw.elapsed().as_secs_f64();
            physics_s += o.physics_seconds as f64;
            times.stepping_env_steps += o.n;
            controllers[*g].end(&o.obs, &o.valid);
            for (i, s) in batch.iter().enumerate() {
                tally[s.cell].per_episode[s.episode as usize] = match (o.valid[i], o.success[i]) {
                    (false, _) if o.thrown[i] => b'e',
                    (false, _) => b'x',
                    (true, true) => b'1',
                    (true, false) => b'0',
                };
                tally[s.cell].done += 1;
            }
            for (i, h) in kept.drain(..) {
                tally[batch[i].cell].heights.push((batch[i].episode, h));
            }
        }
        // the round's time, shared among its cells by their environments
        let round_s = tr.elapsed().as_secs_f64();
        let share = 1.0 / round_n as f64;
        for (_, batch, ..) in &live {
            for s in batch.iter() {
                let k = &mut tally[s.cell];
                k.wall_s += round_s * share;
                k.physics_s += physics_s * share;
                k.worker_call_s += worker_call_s * share;
                k.controller_s += controller_s * share;
                k.ahead_s += ahead_s * share;
                k.reset_s += reset_s * share;
            }
        }
        progress(next, total);
        // a reported cell's tally is taken (done 0 again), so it is reported once
        let finished: Vec<usize> = (0..cells.len()).filter(|&c| tally[c].done == cells[c].episodes).collect();
        for c in finished {
            let mut k = std::mem::take(&mut tally[c]);
            let records: Vec<StepRecord> = controllers.iter_mut().filter_map(|ctl| ctl.take_record(c)).collect();
            let record = (!records.is_empty()).then(|| StepRecord::merge(records));
            let invalid = k.per_episode.iter().filter(|&&b| b == b'x' || b == b'e').count();
            let successes = k.per_episode.iter().filter(|&&b| b == b'1').count();
            let episodes = cells[c].episodes;
            let valid = episodes - invalid;
            k.heights.sort_by_key(|(e, _)| *e);
            on_cell(
                c,
                Outcome {
                    condition: cells[c].condition.name.clone(),
                    alpha: 0.0,
                    episodes,
                    successes,
                    invalid,
                    success_rate: successes as f64 / valid.max(1) as f64,
                    ci95: wilson95(successes, valid),
                    wall_s: k.wall_s,
                    env_steps_per_s: (episodes * steps) as f64 / k.wall_s.max(1e-12),
                    physics_s: k.physics_s,
                    worker_call_s: k.worker_call_s,
                    controller_s: k.controller_s,
                    ahead_s: k.ahead_s,
                    reset_s: k.reset_s,
                    per_episode: String::from_utf8(k.per_episode).expect("ascii"),
                    heights: k.heights.into_iter().map(|(_, h)| h).collect(),
                    record,
                },
            )?;
        }
    }
    times.wall_s = t_run.elapsed().as_secs_f64();
    if times.startup_s == 0.0 {
        // episodes of one step: no step after the first
        times.startup_s = times.wall_s - times.reset_s;
    }
    times.stepping_s = (times.wall_s - times.startup_s - times.reset_s).max(0.0);
    Ok(times)
}

/// Scores recorded per step: alea, epis (t >= 1), and the gates, over valid environments.
#[derive(Debug, Clone, Default)]
pub struct StepRecord {
    pub alea: Vec<f32>,
    /// Paired with `alea_at_epis`: epis where defined (t >= 1).
    pub epis: Vec<f32>,
    pub alea_at_epis: Vec<f32>,
    /// Steps on which alea exceeded tau_alea, and (t >= 1) epis tau_epis: each environment's
    /// own thresholds.
    pub alea_fired: usize,
    pub epis_fired: usize,
    pub steps: usize,
    pub recovered: usize,
    pub dampened: usize,
    /// Steps (t >= 2) right after the dampening gate switched (on to off or off to on at t - 1),
    /// and of those, the steps whose epis exceeded tau_epis.
    pub after_switch: usize,
    pub after_switch_fired: usize,
    /// The other steps (t >= 2), and of those, the steps whose epis exceeded tau_epis.
    pub no_switch: usize,
    pub no_switch_fired: usize,
    /// Per episode (its index), the sums n, alea, epis, alea^2, epis^2, alea x epis over its
    /// steps with both scores finite (t >= 1), in step order: summed in episode order they give
    /// the cell's moments whatever the batching ([`StepRecord::moments`]).
    pub episode_moments: Vec<(u64, [f64; 6])>,
    /// Per episode (its index), over its steps and sensed entries: the count, and the sums of
    /// squared errors against the clean observation of the raw reading and of the recovered one
    /// (steps of environments whose recovery can fire; the host's observations only).
    pub episode_errors: Vec<(u64, [f64; 3])>,
}

impl StepRecord {
    /// The records of several groups as one (the groups' steps one after another).
    pub fn merge(records: impl IntoIterator<Item = StepRecord>) -> StepRecord {
        let mut out = StepRecord::default();
        for r in records {
            out.alea.extend(r.alea);
            out.epis.extend(r.epis);
            out.alea_at_epis.extend(r.alea_at_epis);
            out.alea_fired += r.alea_fired;
            out.epis_fired += r.epis_fired;
            out.steps += r.steps;
            out.recovered += r.recovered;
            out.dampened += r.dampened;
            out.after_switch += r.after_switch;
            out.after_switch_fired += r.after_switch_fired;
            out.no_switch += r.no_switch;
            out.no_switch_fired += r.no_switch_fired;
            out.episode_moments.extend(r.episode_moments);
            out.episode_errors.extend(r.episode_errors);
        }
        out
    }

    /// The RMS errors against the clean observation of the raw and of the recovered readings,
    /// over every recorded sensed entry (summed episode by episode in episode order); None where
    /// none was recorded.
    pub fn recovery_errors(&self) -> Option<(f64, f64)> {
        let m = sum_in_episode_order(&self.episode_errors);
        (m[0] > 0.0).then(|| ((m[1] / m[0]).sqrt(), (m[2] / m[0]).sqrt()))
    }

    /// The moments of (alea, epis) over every recorded step, summed episode by episode in
    /// episode order.
    pub fn moments(&self) -> [f64; 6] {
        sum_in_episode_order(&self.episode_moments)
    }
}

/// Per-episode sums added up in episode order: the same bits whatever order the episodes ran in.
fn sum_in_episode_order<const N: usize>(per_episode: &[(u64, [f64; N])]) -> [f64; N] {
    let mut by_episode = per_episode.to_vec();
    by_episode.sort_by_key(|(e, _)| *e);
    let mut m = [0.0; N];
    for (_, em) in by_episode {
        for (a, b) in m.iter_mut().zip(em) {
            *a += b;
        }
    }
    m
}

/// The TRIAGE loop (DESIGN.md's order of operations) on a scoring backend with a method's gates
/// (each environment its cell's, in a population).
pub struct TriageController<'a> {
    pub backend: &'a mut dyn ScoringBackend,
    /// The gates of the cells that bring none (a run of one method).
    pub gates: crate::method::Gates,
    pub recovery: Recovery,
    /// Gate hysteresis (None: the paper's gates, which read the step's scores only), for the
    /// cells that bring no gates.
    pub hysteresis: Option<crate::method::Hysteresis>,
    /// Dampening at random onsets and durations, held on whatever the gates say (the
    /// intervention-aware calibration's runtime rollouts; the stretches' alpha is the gates').
    pub schedule: Option<crate::method::InterventionSchedule>,
    /// Per cell, its steps so far (taken by the loop as the cell ends).
    pub records: Vec<StepRecord>,
    /// Take each step's sensor draws while the physics runs (same bits; see
    /// [`Controller::draw_ahead`]); None: only where the physics is off the host's cores.
    pub draw_ahead: Option<bool>,
    /// Seconds spent in the sensor model (corruption and recovery) and in the backend's step.
    pub sensor_s: f64,
    pub score_s: f64,
    /// Of `score_s`, the device's own time (GPU timestamps); None where the backend has none.
    pub device_s: Option<f64>,
    /// Of `score_s`, the host's stages (GPU backend: uploads, submission, wait, readback).
    pub host_split: Option<crate::backend::HostSplit>,
    filter: crate::method::FilterState,
    raw: Vec<f32>,
    rec: Vec<f32>,
    prev_used: Vec<f32>,
    prev_act: Vec<f32>,
    out: crate::backend::StepOutput,
    /// The sensor offsets of a shared step (raw, recovered).
    offsets: (Vec<f32>, Vec<f32>),
    /// The device transport's batch size, once a shared step ran (draws ahead then stage the
    /// next step's offsets on the GPU).
    on_device: Option<usize>,
    /// The next shared step's offsets are made, and on the GPU already.
    prepared: bool,
    staged: bool,
    /// The batch: per environment its cell and episode, its gates (without hold flags) and
    /// their hysteresis.
    slots: Vec<Slot>,
    row_gates: Vec<crate::method::RowGates>,
    row_hysteresis: Vec<Option<crate::method::Hysteresis>>,
    /// Every environment has `gates` and no hysteresis: the backend is given no rows.
    uniform: bool,
    /// Some environment's recovery gate can fire.
    may_recover: bool,
    /// Per environment, the recovery and dampening gates' memories (hysteresis).
    memory: Vec<[crate::method::GateMemory; 2]>,
    /// The step's gates per environment, with their hold flags (empty: uniform).
    rows: Vec<crate::method::RowGates>,
    /// Per environment, the dampening gate at t - 1 and t - 2.
    damp_hist: Vec<[bool; 2]>,
    /// Per environment, the moments of its episode so far.
    moments: Vec<[f64; 6]>,
    /// Per environment, its episode's recovery errors so far ([`StepRecord::episode_errors`]).
    errors: Vec<[f64; 3]>,
}

impl<'a> TriageController<'a> {
    pub fn new(backend: &'a mut dyn ScoringBackend, gates: crate::method::Gates, recovery: Recovery) -> Self {
        TriageController {
            backend,
            gates,
            recovery,
            hysteresis: None,
            schedule: None,
            draw_ahead: None,
            records: vec![],
            sensor_s: 0.0,
            score_s: 0.0,
            device_s: Some(0.0),
            host_split: Some(Default::default()),
            filter: Default::default(),
            raw: vec![],
            rec: vec![],
            prev_used: vec![],
            prev_act: vec![],
            out: Default::default(),
            offsets: Default::default(),
            on_device: None,
            prepared: false,
            staged: false,
            slots: vec![],
            row_gates: vec![],
            row_hysteresis: vec![],
            uniform: true,
            may_recover: false,
            memory: vec![],
            rows: vec![],
            damp_hist: vec![],
            moments: vec![],
            errors: vec![],
        }
    }
}

impl TriageController<'_> {
    /// The next shared step's sensor offsets (raw, and recovered where the gate can fire).
    fn shared_offsets(&mut self, noise: &mut SensorNoise) -> Result<()> {
        let (raw, rec) = &mut self.offsets;
        noise.offsets(None, raw)?;
        match self.recovery {
            _ if !self.may_recover => rec.clear(),
            Recovery::Oracle { samples } => noise.offsets(Some(samples), rec)?,
            Recovery::Filter { .. } => {
                return Err(TriageError::Config("the filter recovery needs the raw observations on the host: use --recovery oracle or --transport shm".into()))
            }
        }
        Ok(())
    }

    /// Adds the backend's step since `t_score` to the step's timings (wall, device, host stages).
    fn add_step_times(&mut self, t_score: std::time::Instant) {
        self.score_s += t_score.elapsed().as_secs_f64();
        self.device_s = self.device_s.zip(self.backend.last_device_seconds()).map(|(a, b)| a + b);
        self.host_split = self.host_split.zip(self.backend.last_host_split()).map(|(a, b)| a + b);
    }

    /// The coming step's gates per environment, with the hold flags from the gates' memories
    /// (hysteresis) and the schedule; none where every environment has `gates` unheld.
    fn prepare_rows(&mut self) {
        self.rows.clear();
        let n = self.slots.len();
        if self.uniform && self.schedule.is_none() {
            return;
        }
        use crate::method::{BLOCK_DAMPEN, BLOCK_RECOVER, HOLD_DAMPEN, HOLD_RECOVER};
        let bit = |on: bool, b: u8| if on { b } else { 0 };
        self.rows.extend((0..n).map(|i| {
            let hold = match self.row_hysteresis[i] {
                Some(h) => {
                    let [r, d] = &self.memory[i];
                    bit(h.holds(r), HOLD_RECOVER) | bit(h.blocks(r), BLOCK_RECOVER) | bit(h.holds(d), HOLD_DAMPEN) | bit(h.blocks(d), BLOCK_DAMPEN)
                }
                None => 0,
            };
            self.row_gates[i].with_hold(hold)
        }));
        if let Some(sch) = self.schedule.as_mut() {
            for (r, &k) in self.rows.iter_mut().zip(sch.step()) {
                if k < 1.0 {
                    *r = r.with_hold(r.hold() | HOLD_DAMPEN);
                }
            }
        }
    }

    /// The gates' memories after the step just taken: whether each rule fired on the step's
    /// scores, and whether each gate was on.
    fn update_memory(&mut self) {
        for (i, [r, d]) in self.memory.iter_mut().enumerate() {
            if self.row_hysteresis[i].is_none() {
                continue;
            }
            let g = self.row_gates[i];
            let (a, e) = (self.out.alea[i], self.out.epis[i]);
            crate::method::Hysteresis::update(r, g.recover_rule().fires(a, e, g.tau_alea, g.tau_epis), self.out.recovered[i]);
            crate::method::Hysteresis::update(d, g.dampen_rule().fires(a, e, g.tau_alea, g.tau_epis), self.out.dampened[i]);
        }
    }

    /// Adds the last step's scores and gates of the valid environments to their cells' records.
    fn keep_record(&mut self, t: usize, valid: &[bool]) {
        for (i, _) in valid.iter().enumerate().filter(|(_, v)| **v) {
            let g = &self.row_gates[i];
            let r = &mut self.records[self.slots[i].cell];
            let (a, e) = (self.out.alea[i], self.out.epis[i]);
            r.alea.push(a);
            r.alea_fired += (a > g.tau_alea) as usize;
            if t > 0 {
                r.epis.push(e);
                r.alea_at_epis.push(a);
                r.epis_fired += (e > g.tau_epis) as usize;
                if a.is_finite() && e.is_finite() {
                    let (x, y) = (a as f64, e as f64);
                    let m = &mut self.moments[i];
                    for (k, v) in [1.0, x, y, x * x, y * y, x * y].into_iter().enumerate() {
                        m[k] += v;
                    }
                }
            }
            if t > 1 {
                let fired = (e > g.tau_epis) as usize;
                if self.damp_hist[i][0] != self.damp_hist[i][1] {
                    r.after_switch += 1;
                    r.after_switch_fired += fired;
                } else {
                    r.no_switch += 1;
                    r.no_switch_fired += fired;
                }
            }
            r.steps += 1;
            r.recovered += self.out.recovered[i] as usize;
            r.dampened += self.out.dampened[i] as usize;
        }
        for (h, &d) in self.damp_hist.iter_mut().zip(&self.out.dampened) {
            *h = [d, h[0]];
        }
    }
}

impl Controller for TriageController<'_> {
    fn begin(&mut self, cells: &[PopCell], slots: &[Slot]) {
        let n = slots.len();
        self.on_device = None;
        self.prepared = false;
        self.staged = false;
        self.slots = slots.to_vec();
        let own = (self.gates, self.hysteresis);
        let plan = |s: &Slot| cells[s.cell].gates.unwrap_or(own);
        self.row_gates = slots.iter().map(|s| crate::method::RowGates::new(&plan(s).0, 0)).collect();
        self.row_hysteresis = slots.iter().map(|s| plan(s).1).collect();
        self.uniform = slots.iter().all(|s| plan(s).0 == self.gates && plan(s).1.is_none());
        self.may_recover = self.row_gates.iter().any(|g| g.may_recover());
        self.memory = vec![Default::default(); n];
        self.damp_hist = vec![[false; 2]; n];
        self.moments = vec![[0.0; 6]; n];
        self.errors = vec![[0.0; 3]; n];
        if self.records.len() < cells.len() {
            self.records.resize(cells.len(), StepRecord::default());
        }
        if let Some(sch) = self.schedule.as_mut() {
            sch.begin(n);
        }
    }

    fn end(&mut self, _obs_phys: &[f32], _valid: &[bool]) {
        for ((s, m), e) in self.slots.iter().zip(&self.moments).zip(&self.errors) {
            self.records[s.cell].episode_moments.push((s.episode, *m));
            if e[0] > 0.0 {
                self.records[s.cell].episode_errors.push((s.episode, *e));
            }
        }
    }

    fn take_record(&mut self, cell: usize) -> Option<StepRecord> {
        self.records.get_mut(cell).map(std::mem::take)
    }

    fn act(&mut self, t: usize, obs_phys: &[f32], valid: &[bool], noise: &mut SensorNoise, actions: &mut [f32]) -> Result<()> {
        let od = self.backend.spec().obs_dim;
        let n = obs_phys.len() / od;
        if n != self.slots.len() {
            return Err(TriageError::Shape(format!("a step of {n} environments in a batch of {} (begin first)", self.slots.len())));
        }
        self.raw.resize(obs_phys.len(), 0.0);
        self.rec.resize(obs_phys.len(), 0.0);
        let t_sensor = std::time::Instant::now();
        noise.corrupt(obs_phys, &mut self.raw)?;
        match self.recovery {
            _ if !self.may_recover => self.rec.copy_from_slice(&self.raw),
            Recovery::Oracle { samples } => noise.recover(obs_phys, samples, &mut self.rec)?,
            Recovery::Filter { weight } => self.rec.copy_from_slice(Recovery::filter_step(weight, t == 0, &self.raw, od, &mut self.filter)),
        }
        self.sensor_s += t_sensor.elapsed().as_secs_f64();
        for (i, e) in self.errors.iter_mut().enumerate() {
            if !valid[i] || !self.row_gates[i].may_recover() {
                continue;
            }
            for j in crate::sensor::SENSED {
                let (c, r, v) = (obs_phys[i * od + j] as f64, self.raw[i * od + j] as f64, self.rec[i * od + j] as f64);
                e[0] += 1.0;
                e[1] += (r - c) * (r - c);
                e[2] += (v - c) * (v - c);
            }
        }
        if t == 0 {
            self.prev_used = self.raw.clone();
            self.prev_act = vec![0.0; n * self.backend.spec().act_dim];
        }
        self.prepare_rows();
        let input = crate::backend::StepInput {
            obs_raw: &self.raw,
            obs_recovered: &self.rec,
            prev_obs: &self.prev_used,
            prev_act: &self.prev_act,
            has_prev: t > 0,
            // prev_used and prev_act were set from this backend's previous step (below)
            prev_is_last_step: t > 0,
            gates: self.gates,
            rows: &self.rows,
        };
        let t_score = std::time::Instant::now();
        self.backend.step(&input, &mut self.out)?;
        self.add_step_times(t_score);
        self.update_memory();
        for i in 0..n {
            let src = if self.out.recovered[i] { &self.rec } else { &self.raw };
            self.prev_used[i * od..(i + 1) * od].copy_from_slice(&src[i * od..(i + 1) * od]);
        }
        self.keep_record(t, valid);
        self.prev_act.copy_from_slice(&self.out.actions);
        actions.copy_from_slice(&self.out.actions);
        Ok(())
    }

    fn act_shared(&mut self, t: usize, valid: &[bool], noise: &mut SensorNoise) -> Result<()> {
        let n = valid.len();
        if n != self.slots.len() {
            return Err(TriageError::Shape(format!("a step of {n} environments in a batch of {} (begin first)", self.slots.len())));
        }
        self.on_device = Some(n);
        let staged = std::mem::take(&mut self.staged);
        if !std::mem::take(&mut self.prepared) {
            let t_sensor = std::time::Instant::now();
            self.shared_offsets(noise)?;
            self.sensor_s += t_sensor.elapsed().as_secs_f64();
        }
        self.prepare_rows();
        let (raw, rec) = &self.offsets;
        let input = crate::backend::SharedStepInput { n, noise_raw: raw, noise_recovered: rec, has_prev: t > 0, gates: self.gates, rows: &self.rows, staged };
        let t_score = std::time::Instant::now();
        self.backend.step_shared(&input, &mut self.out)?;
        self.add_step_times(t_score);
        self.update_memory();
        self.keep_record(t, valid);
        Ok(())
    }

    fn draw_ahead(&mut self, noise: &mut SensorNoise, physics_on_host_cores: bool) {
        // the next step's work encoded now, off the loop's path (the GPU's; nothing on the CPU)
        let n = self.slots.len();
        self.backend.prepare_step(n, true, self.on_device.is_some());
        if !draws_ahead(self.draw_ahead, physics_on_host_cores) {
            return;
        }
        if let Some(n) = self.on_device {
            // the device transport: the next step's offsets made and staged on the GPU now (the
            // same draws as made then); a failure is left for that step to find and report
            // (offsets made but not staged go to the step as they are, which stages them again)
            self.prepared = self.shared_offsets(noise).is_ok();
            self.staged = self.prepared && self.backend.stage_sensor_offsets(n, &self.offsets.0, &self.offsets.1).is_ok();
            return;
        }
        match self.recovery {
            Recovery::Oracle { samples } if self.may_recover => noise.draw_ahead(&[Draw::Corrupt, Draw::Recover(samples)]),
            _ => noise.draw_ahead(&[Draw::Corrupt]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A latency of k applies the action chosen k steps earlier (zeros before the first).
    #[test]
    fn a_latency_of_k_returns_the_action_from_k_steps_earlier() {
        for k in 1..4usize {
            let mut d = Delay { row: 0, steps: k, queue: Default::default() };
            for t in 0..10usize {
                let mut a = [t as f32 + 1.0, -(t as f32) - 1.0];
                d.apply(&mut a);
                let want = if t >= k { [(t - k) as f32 + 1.0, -((t - k) as f32) - 1.0] } else { [0.0, 0.0] };
                assert_eq!(a, want, "latency {k}, step {t}");
            }
        }
    }

    #[test]
    fn draws_ahead_by_default_only_off_the_host_cores() {
        assert!(draws_ahead(None, false), "mjx: the host is idle while the GPU steps");
        assert!(!draws_ahead(None, true), "mujoco: the draws would take its cores");
        assert!(draws_ahead(Some(true), true) && !draws_ahead(Some(false), false), "a setting wins");
    }
}
