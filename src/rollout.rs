//! Closed-loop episodes: the worker's physics, the sensor model and a controller, in lockstep
//! over a batch of environments.

use crate::error::{Result, TriageError};
use crate::method::Recovery;
use crate::sensor::{wilson95, Draw, SensorGroups, SensorModel, SensorNoise};
use crate::worker::Physics;
use crate::ScoringBackend;
use serde::{Deserialize, Serialize};

/// A perturbation condition: sensor noise and dynamics shift.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Condition {
    pub name: String,
    /// Multipliers of the task's sensor sigmas per group (0 = clean).
    pub sensor: SensorGroups,
    pub mass_scale: f32,
    pub friction_scale: f32,
}

/// The condition names `Condition::parse` accepts, for error messages and `--help`.
pub const CONDITION_FORMS: &str = "nominal; sensor<k> (noise at k x the task's sigmas; sensor = sensor1), \
sensor-arm<k>, sensor-fingers<k>, sensor-cube<k> (one group of entries); mass<k> (cube mass x k; mass = mass2), \
friction<k> (cube friction x k); A+B, two of them from different groups (e.g. sensor0.45+mass5, mass2+friction0.5); \
compound (sensor+mass2) and compound-<shift> (sensor+<shift>)";

/// One part of a condition's name.
enum Part {
    Sensor(SensorGroups),
    Mass(f32),
    Friction(f32),
}

/// A severity after a prefix: empty gives `default`; else a finite number at least 0.
fn severity(v: &str, default: Option<f32>) -> Option<f32> {
    if v.is_empty() {
        return default;
    }
    v.parse::<f32>().ok().filter(|k| k.is_finite() && *k >= 0.0)
}

fn part(s: &str) -> Option<Part> {
    let groups: [(&str, fn(f32) -> SensorGroups); 4] = [
        ("sensor-arm", |k| SensorGroups { arm: k, fingers: 0.0, cube: 0.0 }),
        ("sensor-fingers", |k| SensorGroups { arm: 0.0, fingers: k, cube: 0.0 }),
        ("sensor-cube", |k| SensorGroups { arm: 0.0, fingers: 0.0, cube: k }),
        ("sensor", SensorGroups::all),
    ];
    for (prefix, make) in groups {
        if let Some(v) = s.strip_prefix(prefix) {
            return severity(v, Some(1.0)).map(|k| Part::Sensor(make(k)));
        }
    }
    if let Some(v) = s.strip_prefix("mass") {
        return severity(v, Some(2.0)).filter(|k| *k > 0.0).map(Part::Mass);
    }
    if let Some(v) = s.strip_prefix("friction") {
        return severity(v, None).filter(|k| *k > 0.0).map(Part::Friction);
    }
    None
}

impl Condition {
    /// A condition from its name (see [`CONDITION_FORMS`]).
    pub fn parse(name: &str) -> Result<Self> {
        let bad = |why: &str| TriageError::Config(format!("condition '{name}' {why}: the accepted forms are {CONDITION_FORMS}"));
        let spelled = match name {
            "compound" => "sensor+mass2".to_string(),
            n if n.starts_with("compound-") => format!("sensor+{}", &n["compound-".len()..]),
            n => n.to_string(),
        };
        let mut c = Condition { name: name.to_string(), sensor: SensorGroups::all(0.0), mass_scale: 1.0, friction_scale: 1.0 };
        if spelled == "nominal" {
            return Ok(c);
        }
        let parts: Vec<&str> = spelled.split('+').collect();
        if parts.len() > 2 {
            return Err(bad("combines more than two perturbations"));
        }
        let (mut sensor, mut mass, mut friction) = (false, false, false);
        for p in parts {
            let seen = match part(p).ok_or_else(|| bad(&format!("has an unknown or malformed part '{p}'")))? {
                Part::Sensor(g) => {
                    c.sensor = g;
                    &mut sensor
                }
                Part::Mass(k) => {
                    c.mass_scale = k;
                    &mut mass
                }
                Part::Friction(k) => {
                    c.friction_scale = k;
                    &mut friction
                }
            };
            if std::mem::replace(seen, true) {
                return Err(bad("combines two perturbations of one group"));
            }
        }
        Ok(c)
    }

    pub fn sensor(&self, obs_dim: usize) -> SensorModel {
        if self.sensor.is_clean() {
            SensorModel::clean(obs_dim)
        } else {
            SensorModel::lift_task_groups(self.sensor)
        }
    }
}

/// Chooses the actions of one control step for the whole batch.
pub trait Controller {
    /// A new batch of episodes starts.
    fn begin(&mut self, n: usize);
    /// `obs_phys` is the clean observation; `noise` the sensor model's per-environment streams;
    /// `valid` marks environments whose state is still finite.
    fn act(&mut self, t: usize, obs_phys: &[f32], valid: &[bool], noise: &mut SensorNoise, actions: &mut [f32]) -> Result<()>;
    /// As `act`, with the clean observation in the buffer the scoring backend shares with the
    /// physics (the `device` transport), and the actions left there for it; `height`: the cube's.
    fn act_shared(&mut self, _t: usize, _height: &[f32], _valid: &[bool], _noise: &mut SensorNoise) -> Result<()> {
        Err(TriageError::Config("this controller needs the observations on the host: use --transport shm".into()))
    }
    /// The batch's last observation, after its last step.
    fn end(&mut self, _obs_phys: &[f32], _valid: &[bool]) {}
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
    fn begin(&mut self, _n: usize) {}
    fn act(&mut self, _t: usize, obs_phys: &[f32], _valid: &[bool], noise: &mut SensorNoise, actions: &mut [f32]) -> Result<()> {
        self.raw.resize(obs_phys.len(), 0.0);
        noise.corrupt(obs_phys, &mut self.raw)?;
        self.backend.policy(&self.raw, actions)?;
        if self.gates.dampen == crate::method::GateRule::Always {
            let ad = self.backend.spec().act_dim;
            crate::method::dampen(actions, std::iter::repeat(true), ad, self.gates.keep());
        }
        Ok(())
    }
    fn act_shared(&mut self, t: usize, height: &[f32], _valid: &[bool], noise: &mut SensorNoise) -> Result<()> {
        let n = height.len();
        // the fused step with no gate: its policy reads o_used = o_raw, as `policy` would
        noise.offsets(None, &mut self.raw)?;
        let input =
            crate::backend::SharedStepInput { n, noise_raw: &self.raw, noise_recovered: &[], has_prev: t > 0, gates: self.gates, hold: &[], staged: false };
        self.backend.step_shared(&input, &mut self.out)
    }
    fn draw_ahead(&mut self, noise: &mut SensorNoise, physics_on_host_cores: bool) {
        if draws_ahead(self.draw_ahead, physics_on_host_cores) {
            noise.draw_ahead(&[Draw::Corrupt]);
        }
    }
}

/// Outcome of a set of episodes.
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
    /// Each episode's result, in episode order: `1` success, `0` failure, `x` invalid (a
    /// non-finite state or action). Episode e of every method of a condition starts from the
    /// same state and sees the same sensor noise, so two methods' strings pair up.
    pub per_episode: String,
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

/// Runs `episodes` episodes of `steps` control steps in batches of up to `envs`.
/// Batch b resets with seed `seed + b`; environment i of it is episode `b * envs + i`, and draws
/// that episode's sensor streams of the condition (the same for every method: a paired design).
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

/// As [`run_episodes`], with G groups of environments in flight at once, each with its own
/// worker and controller: while one group's worker steps its physics, the host runs the
/// controllers of the others. Batch b (same seeds and sensor streams as in `run_episodes`)
/// goes to group b mod G, so the results equal `run_episodes` with the same `envs`.
#[allow(clippy::too_many_arguments)]
pub fn run_episodes_grouped(
    physics: &mut [&mut dyn Physics],
    controllers: &mut [&mut dyn Controller],
    cond: &Condition,
    episodes: usize,
    envs: usize,
    steps: usize,
    seed: u64,
    mut progress: impl FnMut(usize, usize),
) -> Result<Outcome> {
    let groups = physics.len();
    if envs == 0 || episodes == 0 || groups == 0 || controllers.len() != groups {
        return Err(TriageError::Config("episodes, environments and groups must be positive, one controller per group".into()));
    }
    let (od, ad) = (physics[0].info().obs_dim, physics[0].info().act_dim);
    let t0 = std::time::Instant::now();
    let (mut done, mut successes, mut invalid, mut batch) = (0usize, 0usize, 0usize, 0u64);
    let (mut physics_s, mut worker_call_s, mut controller_s, mut ahead_s) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let mut reset_s = 0.0f64;
    let mut per_episode: Vec<u8> = Vec::with_capacity(episodes);
    while done < episodes {
        // one round: up to one batch per group
        let tr = std::time::Instant::now();
        let mut live = Vec::new();
        for g in 0..groups {
            let n = envs.min(episodes - done);
            if n == 0 {
                break;
            }
            let mass = vec![cond.mass_scale; n];
            let fric = vec![cond.friction_scale; n];
            let o = physics[g].reset(seed.wrapping_add(batch), &mass, &fric)?;
            let noise = SensorNoise::new(cond.sensor(od), crate::sensor::stream_seed(seed, &cond.name), batch * envs as u64, n);
            controllers[g].begin(n);
            live.push((g, o, noise, vec![0.0f32; n * ad]));
            per_episode.resize(done + n, b'0');
            done += n;
            batch += 1;
        }
        reset_s += tr.elapsed().as_secs_f64();
        for t in 0..steps {
            for (g, o, noise, actions) in live.iter_mut() {
                if t > 0 {
                    let tw = std::time::Instant::now();
                    *o = physics[*g].recv_step()?;
                    worker_call_s += tw.elapsed().as_secs_f64();
                    physics_s += o.physics_seconds as f64;
                }
                let tc = std::time::Instant::now();
                if o.on_device {
                    controllers[*g].act_shared(t, &o.height, &o.valid, noise)?;
                } else {
                    controllers[*g].act(t, &o.obs, &o.valid, noise, actions)?;
                }
                let tw = std::time::Instant::now();
                controller_s += (tw - tc).as_secs_f64();
                if o.on_device {
                    physics[*g].send_step_shared()?;
                } else {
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
        let mut first = done - live.iter().map(|(_, _, noise, _)| noise.len()).sum::<usize>();
        for (g, o, noise, _) in live.iter_mut() {
            let tw = std::time::Instant::now();
            *o = physics[*g].recv_step()?;
            worker_call_s += tw.elapsed().as_secs_f64();
            physics_s += o.physics_seconds as f64;
            controllers[*g].end(&o.obs, &o.valid);
            successes += o.success.iter().zip(&o.valid).filter(|(s, v)| **s && **v).count();
            invalid += physics[*g].invalid_count();
            for (i, (s, v)) in o.success.iter().zip(&o.valid).take(noise.len()).enumerate() {
                per_episode[first + i] = match (*v, *s) {
                    (false, _) => b'x',
                    (true, true) => b'1',
                    (true, false) => b'0',
                };
            }
            first += noise.len();
        }
        progress(done, episodes);
    }
    let wall_s = t0.elapsed().as_secs_f64();
    let valid = episodes - invalid;
    Ok(Outcome {
        condition: cond.name.clone(),
        alpha: 0.0,
        episodes,
        successes,
        invalid,
        success_rate: successes as f64 / valid.max(1) as f64,
        ci95: wilson95(successes, valid),
        wall_s,
        env_steps_per_s: (episodes * steps) as f64 / wall_s,
        physics_s,
        worker_call_s,
        controller_s,
        ahead_s,
        reset_s,
        per_episode: String::from_utf8(per_episode).expect("ascii"),
    })
}

/// Scores recorded per step: alea, epis (t >= 1), and the gates, over valid environments.
#[derive(Debug, Clone, Default)]
pub struct StepRecord {
    pub alea: Vec<f32>,
    /// Paired with `alea_at_epis`: epis where defined (t >= 1).
    pub epis: Vec<f32>,
    pub alea_at_epis: Vec<f32>,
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
}

impl StepRecord {
    /// The records of several groups as one (the groups' steps one after another).
    pub fn merge(records: impl IntoIterator<Item = StepRecord>) -> StepRecord {
        let mut out = StepRecord::default();
        for r in records {
            out.alea.extend(r.alea);
            out.epis.extend(r.epis);
            out.alea_at_epis.extend(r.alea_at_epis);
            out.steps += r.steps;
            out.recovered += r.recovered;
            out.dampened += r.dampened;
            out.after_switch += r.after_switch;
            out.after_switch_fired += r.after_switch_fired;
            out.no_switch += r.no_switch;
            out.no_switch_fired += r.no_switch_fired;
        }
        out
    }
}

/// The TRIAGE loop (DESIGN.md's order of operations) on a scoring backend with a method's gates.
pub struct TriageController<'a> {
    pub backend: &'a mut dyn ScoringBackend,
    pub gates: crate::method::Gates,
    pub recovery: Recovery,
    /// Gate hysteresis (None: the paper's gates, which read the step's scores only).
    pub hysteresis: Option<crate::method::Hysteresis>,
    /// Dampening at random onsets and durations, held on whatever the gates say (the
    /// intervention-aware calibration's runtime rollouts; the stretches' alpha is the gates').
    pub schedule: Option<crate::method::InterventionSchedule>,
    pub record: StepRecord,
    /// Take each step's sensor draws while the physics runs (same bits; see
    /// [`Controller::draw_ahead`]); None: only where the physics is off the host's cores.
    pub draw_ahead: Option<bool>,
    /// Cube heights (obs dim 20) per step of the first `keep_heights` environments of the first batch.
    pub heights: Vec<Vec<f32>>,
    pub keep_heights: usize,
    /// Seconds spent in the sensor model (corruption and recovery) and in the backend's step.
    pub sensor_s: f64,
    pub score_s: f64,
    /// Of `score_s`, the device's own time (GPU timestamps); None where the backend has none.
    pub device_s: Option<f64>,
    /// Of `score_s`, the host's stages (GPU backend: uploads, submission, wait, readback).
    pub host_split: Option<crate::backend::HostSplit>,
    batches: usize,
    filter: Vec<f32>,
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
    /// Per environment, the recovery and dampening gates' memories (hysteresis).
    memory: Vec<[crate::method::GateMemory; 2]>,
    /// The step's hold flags (empty without hysteresis).
    hold: Vec<u8>,
    /// Per environment, the dampening gate at t - 1 and t - 2.
    damp_hist: Vec<[bool; 2]>,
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
            record: StepRecord::default(),
            heights: vec![],
            keep_heights: 0,
            sensor_s: 0.0,
            score_s: 0.0,
            device_s: Some(0.0),
            host_split: Some(Default::default()),
            batches: 0,
            filter: vec![],
            raw: vec![],
            rec: vec![],
            prev_used: vec![],
            prev_act: vec![],
            out: Default::default(),
            offsets: Default::default(),
            on_device: None,
            prepared: false,
            staged: false,
            memory: vec![],
            hold: vec![],
            damp_hist: vec![],
        }
    }
}

impl TriageController<'_> {
    /// The next shared step's sensor offsets (raw, and recovered where the gate can fire).
    fn shared_offsets(&mut self, noise: &mut SensorNoise) -> Result<()> {
        let (raw, rec) = &mut self.offsets;
        noise.offsets(None, raw)?;
        match self.recovery {
            _ if self.gates.recover == crate::method::GateRule::Never => rec.clear(),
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

    /// The hold flags of the coming step from the gates' memories (hysteresis; none without).
    fn prepare_hold(&mut self, n: usize) {
        self.hold.clear();
        if let Some(h) = self.hysteresis {
            use crate::method::{BLOCK_DAMPEN, BLOCK_RECOVER, HOLD_DAMPEN, HOLD_RECOVER};
            self.memory.resize(n, Default::default());
            let bit = |on: bool, b: u8| if on { b } else { 0 };
            self.hold.extend(
                self.memory.iter().map(|[r, d]| {
                    bit(h.holds(r), HOLD_RECOVER) | bit(h.blocks(r), BLOCK_RECOVER) | bit(h.holds(d), HOLD_DAMPEN) | bit(h.blocks(d), BLOCK_DAMPEN)
                }),
            );
        }
        if let Some(sch) = self.schedule.as_mut() {
            self.hold.resize(n, 0);
            for (h, &k) in self.hold.iter_mut().zip(sch.step()) {
                if k < 1.0 {
                    *h |= crate::method::HOLD_DAMPEN;
                }
            }
        }
    }

    /// The gates' memories after the step just taken: whether each rule fired on the step's
    /// scores, and whether each gate was on.
    fn update_memory(&mut self) {
        if self.hysteresis.is_none() {
            return;
        }
        let g = self.gates;
        for (i, [r, d]) in self.memory.iter_mut().enumerate() {
            let (a, e) = (self.out.alea[i], self.out.epis[i]);
            crate::method::Hysteresis::update(r, g.recover.fires(a, e, g.tau_alea, g.tau_epis), self.out.recovered[i]);
            crate::method::Hysteresis::update(d, g.dampen.fires(a, e, g.tau_alea, g.tau_epis), self.out.dampened[i]);
        }
    }

    /// Adds the last step's scores and gates of the valid environments to the record.
    fn keep_record(&mut self, t: usize, valid: &[bool]) {
        let r = &mut self.record;
        self.damp_hist.resize(valid.len(), [false; 2]);
        for (i, _) in valid.iter().enumerate().filter(|(_, v)| **v) {
            r.alea.push(self.out.alea[i]);
            if t > 0 {
                r.epis.push(self.out.epis[i]);
                r.alea_at_epis.push(self.out.alea[i]);
            }
            if t > 1 {
                let fired = (self.out.epis[i] > self.gates.tau_epis) as usize;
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
    fn begin(&mut self, n: usize) {
        self.on_device = None;
        self.prepared = false;
        self.staged = false;
        self.memory = vec![Default::default(); n];
        self.damp_hist = vec![[false; 2]; n];
        if let Some(sch) = self.schedule.as_mut() {
            sch.begin(n);
        }
        if self.batches == 0 {
            self.heights = vec![Vec::new(); self.keep_heights.min(n)];
        }
        self.batches += 1;
    }

    fn act(&mut self, t: usize, obs_phys: &[f32], valid: &[bool], noise: &mut SensorNoise, actions: &mut [f32]) -> Result<()> {
        let (od, ad) = (self.backend.spec().obs_dim, self.backend.spec().act_dim);
        let n = obs_phys.len() / od;
        self.raw.resize(obs_phys.len(), 0.0);
        self.rec.resize(obs_phys.len(), 0.0);
        let t_sensor = std::time::Instant::now();
        noise.corrupt(obs_phys, &mut self.raw)?;
        match self.recovery {
            _ if self.gates.recover == crate::method::GateRule::Never => self.rec.copy_from_slice(&self.raw),
            Recovery::Oracle { samples } => noise.recover(obs_phys, samples, &mut self.rec)?,
            Recovery::Filter { weight } => self.rec.copy_from_slice(Recovery::filter_step(weight, t == 0, &self.raw, &mut self.filter)),
        }
        self.sensor_s += t_sensor.elapsed().as_secs_f64();
        if self.batches == 1 {
            for (i, h) in self.heights.iter_mut().enumerate() {
                h.push(obs_phys[i * od + 20]);
            }
        }
        if t == 0 {
            self.prev_used = self.raw.clone();
            self.prev_act = vec![0.0; n * ad];
        }
        self.prepare_hold(n);
        let input = crate::backend::StepInput {
            obs_raw: &self.raw,
            obs_recovered: &self.rec,
            prev_obs: &self.prev_used,
            prev_act: &self.prev_act,
            has_prev: t > 0,
            // prev_used and prev_act were set from this backend's previous step (below)
            prev_is_last_step: t > 0,
            gates: self.gates,
            hold: &self.hold,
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

    fn act_shared(&mut self, t: usize, height: &[f32], valid: &[bool], noise: &mut SensorNoise) -> Result<()> {
        let n = height.len();
        self.on_device = Some(n);
        if self.batches == 1 {
            for (h, &z) in self.heights.iter_mut().zip(height) {
                h.push(z);
            }
        }
        let staged = std::mem::take(&mut self.staged);
        if !std::mem::take(&mut self.prepared) {
            let t_sensor = std::time::Instant::now();
            self.shared_offsets(noise)?;
            self.sensor_s += t_sensor.elapsed().as_secs_f64();
        }
        self.prepare_hold(n);
        let (raw, rec) = &self.offsets;
        let input = crate::backend::SharedStepInput { n, noise_raw: raw, noise_recovered: rec, has_prev: t > 0, gates: self.gates, hold: &self.hold, staged };
        let t_score = std::time::Instant::now();
        self.backend.step_shared(&input, &mut self.out)?;
        self.add_step_times(t_score);
        self.update_memory();
        self.keep_record(t, valid);
        Ok(())
    }

    fn draw_ahead(&mut self, noise: &mut SensorNoise, physics_on_host_cores: bool) {
        // the next step's work encoded now, off the loop's path (the GPU's; nothing on the CPU)
        let n = self.on_device.unwrap_or(self.raw.len() / self.backend.spec().obs_dim.max(1));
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
            Recovery::Oracle { samples } if self.gates.recover != crate::method::GateRule::Never => noise.draw_ahead(&[Draw::Corrupt, Draw::Recover(samples)]),
            _ => noise.draw_ahead(&[Draw::Corrupt]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_ahead_by_default_only_off_the_host_cores() {
        assert!(draws_ahead(None, false), "mjx: the host is idle while the GPU steps");
        assert!(!draws_ahead(None, true), "mujoco: the draws would take its cores");
        assert!(draws_ahead(Some(true), true) && !draws_ahead(Some(false), false), "a setting wins");
    }

    /// The task's sigmas written out per dim: the reference the parsed conditions are checked against.
    fn task_sigma(dim: usize) -> f32 {
        match dim {
            0..=8 | 18..=20 => 0.05,
            9..=17 => 0.1,
            _ => 0.0,
        }
    }

    #[test]
    fn sensor_severities_scale_the_task_sigmas_per_group() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(rand::random());
        for _ in 0..20 {
            let k: f32 = (rng.gen_range(0.0f32..3.0) * 100.0).round() / 100.0;
            let groups: [(&str, fn(usize) -> bool); 4] = [
                ("sensor", |_| true),
                ("sensor-arm", |j| j < 7 || (9..16).contains(&j)),
                ("sensor-fingers", |j| (7..9).contains(&j) || (16..18).contains(&j)),
                ("sensor-cube", |j| (18..21).contains(&j)),
            ];
            for (prefix, member) in groups {
                let c = Condition::parse(&format!("{prefix}{k}")).unwrap();
                let sigma = c.sensor(36).sigma;
                for (j, s) in sigma.iter().enumerate() {
                    let want = if member(j) { k * task_sigma(j) } else { 0.0 };
                    assert!((s - want).abs() <= 1e-6 * want.max(1.0), "{prefix}{k} dim {j}: {s} against {want}");
                }
                assert_eq!((c.mass_scale, c.friction_scale), (1.0, 1.0));
            }
        }
        assert_eq!(Condition::parse("sensor").unwrap().sensor(36), SensorModel::lift_task(1.0));
        assert!(Condition::parse("sensor0").unwrap().sensor(36).is_clean());
    }

    #[test]
    fn dynamics_and_compound_forms() {
        let c = |n: &str| {
            let c = Condition::parse(n).unwrap();
            (c.sensor.arm, c.sensor.cube, c.mass_scale, c.friction_scale)
        };
        assert_eq!(c("nominal"), (0.0, 0.0, 1.0, 1.0));
        assert_eq!(c("mass"), (0.0, 0.0, 2.0, 1.0));
        assert_eq!(c("mass5"), (0.0, 0.0, 5.0, 1.0));
        assert_eq!(c("friction0.2"), (0.0, 0.0, 1.0, 0.2));
        assert_eq!(c("compound"), (1.0, 1.0, 2.0, 1.0));
        assert_eq!(c("compound-friction0.5"), (1.0, 1.0, 1.0, 0.5));
        assert_eq!(c("sensor0.45+mass10"), (0.45, 0.45, 10.0, 1.0));
        assert_eq!(c("mass5+sensor-cube2"), (0.0, 2.0, 5.0, 1.0));
        assert_eq!(c("mass2+friction0.5"), (0.0, 0.0, 2.0, 0.5));
        assert_eq!(Condition::parse("sensor0.45+mass10").unwrap().name, "sensor0.45+mass10");
    }

    #[test]
    fn malformed_conditions_are_refused_with_the_accepted_forms() {
        for bad in [
            "",
            "sensors",
            "massive",
            "friction",
            "mass0",
            "friction-1",
            "sensor-2",
            "sensornan",
            "sensor+sensor-cube",
            "mass2+mass5",
            "sensor+mass2+friction0.5",
            "compound-sensor",
            "nominal+mass2",
            "+mass2",
        ] {
            let e = Condition::parse(bad).unwrap_err().to_string();
            assert!(e.contains(&format!("'{bad}'")) && e.contains("sensor<k>") && e.contains("friction<k>"), "{bad}: {e}");
        }
    }
}
