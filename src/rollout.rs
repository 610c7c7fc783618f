//! Closed-loop episodes: the worker's physics, the sensor model and a controller, in lockstep
//! over a batch of environments.

use crate::error::{Result, TriageError};
use crate::sensor::{wilson95, Draw, SensorModel, SensorNoise};
use crate::worker::Physics;
use crate::ScoringBackend;
use serde::{Deserialize, Serialize};

/// A perturbation condition: sensor noise and dynamics shift.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Condition {
    pub name: String,
    /// Multiplier of the task's sensor sigmas (0 = clean).
    pub sensor_scale: f32,
    pub mass_scale: f32,
    pub friction_scale: f32,
}

impl Condition {
    /// Named conditions: nominal, sensor, mass2 (or massX.Y), friction0.5 ..., and
    /// compound-<shift> (sensor plus the shift); `compound` is sensor + mass x2.
    pub fn parse(name: &str) -> Result<Self> {
        let bad = || TriageError::Config(format!("unknown condition '{name}': use nominal, sensor, mass<k>, friction<k>, compound or compound-<shift>"));
        let shift = |s: &str| -> Result<(f32, f32)> {
            if let Some(v) = s.strip_prefix("mass") {
                let k: f32 = if v.is_empty() { 2.0 } else { v.parse().map_err(|_| bad())? };
                Ok((k, 1.0))
            } else if let Some(v) = s.strip_prefix("friction") {
                let k: f32 = v.parse().map_err(|_| bad())?;
                Ok((1.0, k))
            } else {
                Err(bad())
            }
        };
        let (sensor, (m, f)) = match name {
            "nominal" => (0.0, (1.0, 1.0)),
            "sensor" => (1.0, (1.0, 1.0)),
            "compound" => (1.0, (2.0, 1.0)),
            n if n.starts_with("compound-") => (1.0, shift(&n["compound-".len()..])?),
            n => (0.0, shift(n)?),
        };
        if !(m > 0.0 && f > 0.0 && m.is_finite() && f.is_finite()) {
            return Err(bad());
        }
        Ok(Condition { name: name.to_string(), sensor_scale: sensor, mass_scale: m, friction_scale: f })
    }

    pub fn sensor(&self, obs_dim: usize) -> SensorModel {
        if self.sensor_scale == 0.0 {
            SensorModel::clean(obs_dim)
        } else {
            SensorModel::lift_task(self.sensor_scale)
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

/// The frozen policy on raw (sensor) observations, with no intervention.
pub struct PolicyOnly<'a> {
    pub backend: &'a mut dyn ScoringBackend,
    /// Take each step's sensor draws while the physics runs (same bits; see
    /// [`Controller::draw_ahead`]); None: only where the physics is off the host's cores.
    pub draw_ahead: Option<bool>,
    raw: Vec<f32>,
    out: crate::backend::StepOutput,
}

impl<'a> PolicyOnly<'a> {
    pub fn new(backend: &'a mut dyn ScoringBackend) -> Self {
        PolicyOnly { backend, draw_ahead: None, raw: Vec::new(), out: Default::default() }
    }
}

impl Controller for PolicyOnly<'_> {
    fn begin(&mut self, _n: usize) {}
    fn act(&mut self, _t: usize, obs_phys: &[f32], _valid: &[bool], noise: &mut SensorNoise, actions: &mut [f32]) -> Result<()> {
        self.raw.resize(obs_phys.len(), 0.0);
        noise.corrupt(obs_phys, &mut self.raw)?;
        self.backend.policy(&self.raw, actions)
    }
    fn act_shared(&mut self, t: usize, height: &[f32], _valid: &[bool], noise: &mut SensorNoise) -> Result<()> {
        let n = height.len();
        // the fused step with no gate: its policy reads o_used = o_raw, as `policy` would
        noise.offsets(None, &mut self.raw)?;
        let input = crate::backend::SharedStepInput {
            n,
            noise_raw: &self.raw,
            noise_recovered: &[],
            has_prev: t > 0,
            gates: crate::controller::Gates::vanilla(),
            staged: false,
        };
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
}

/// Runs `episodes` episodes of `steps` control steps in batches of up to `envs`.
/// Batch b resets with seed `seed + b`; environment i of it draws sensor stream `b * envs + i`.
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
            let noise = SensorNoise::new(cond.sensor(od), seed, batch * envs as u64, n);
            controllers[g].begin(n);
            live.push((g, o, noise, vec![0.0f32; n * ad]));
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
        for (g, o, _, _) in live.iter_mut() {
            let tw = std::time::Instant::now();
            *o = physics[*g].recv_step()?;
            worker_call_s += tw.elapsed().as_secs_f64();
            physics_s += o.physics_seconds as f64;
            controllers[*g].end(&o.obs, &o.valid);
            successes += o.success.iter().zip(&o.valid).filter(|(s, v)| **s && **v).count();
            invalid += physics[*g].invalid_count();
        }
        progress(done, episodes);
    }
    let wall_s = t0.elapsed().as_secs_f64();
    let valid = episodes - invalid;
    Ok(Outcome {
        condition: cond.name.clone(),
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
        }
        out
    }
}

/// How the recovered observation is built.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Recovery {
    /// The mean of n fresh sensor samples of the clean observation (needs the simulator's state).
    Oracle { samples: usize },
    /// A per-environment exponential filter of raw observations with this weight on the newest
    /// one (uses raw observations only).
    Filter { weight: f32 },
}

impl Recovery {
    /// `oracle` (n = samples) or `filter`.
    pub fn parse(name: &str, samples: usize) -> Result<Self> {
        match name {
            "oracle" => Ok(Recovery::Oracle { samples }),
            "filter" => Ok(Recovery::Filter { weight: 0.3 }),
            other => Err(TriageError::Config(format!("unknown recovery mode '{other}': use oracle or filter"))),
        }
    }
}

/// The TRIAGE loop (DESIGN.md's order of operations) on a scoring backend with a method's gates.
pub struct TriageController<'a> {
    pub backend: &'a mut dyn ScoringBackend,
    pub gates: crate::controller::Gates,
    pub recovery: Recovery,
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
}

impl<'a> TriageController<'a> {
    pub fn new(backend: &'a mut dyn ScoringBackend, gates: crate::controller::Gates, recovery: Recovery) -> Self {
        TriageController {
            backend,
            gates,
            recovery,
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
        }
    }
}

impl TriageController<'_> {
    /// The next shared step's sensor offsets (raw, and recovered where the gate can fire).
    fn shared_offsets(&mut self, noise: &mut SensorNoise) -> Result<()> {
        let (raw, rec) = &mut self.offsets;
        noise.offsets(None, raw)?;
        match self.recovery {
            _ if self.gates.recover == crate::controller::GateRule::Never => rec.clear(),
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

    /// Adds the last step's scores and gates of the valid environments to the record.
    fn keep_record(&mut self, t: usize, valid: &[bool]) {
        let r = &mut self.record;
        for (i, _) in valid.iter().enumerate().filter(|(_, v)| **v) {
            r.alea.push(self.out.alea[i]);
            if t > 0 {
                r.epis.push(self.out.epis[i]);
                r.alea_at_epis.push(self.out.alea[i]);
            }
            r.steps += 1;
            r.recovered += self.out.recovered[i] as usize;
            r.dampened += self.out.dampened[i] as usize;
        }
    }
}

impl Controller for TriageController<'_> {
    fn begin(&mut self, n: usize) {
        self.on_device = None;
        self.prepared = false;
        self.staged = false;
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
            _ if self.gates.recover == crate::controller::GateRule::Never => self.rec.copy_from_slice(&self.raw),
            Recovery::Oracle { samples } => noise.recover(obs_phys, samples, &mut self.rec)?,
            Recovery::Filter { weight } => {
                if t == 0 || self.filter.len() != self.raw.len() {
                    self.filter = self.raw.clone();
                } else {
                    for (f, r) in self.filter.iter_mut().zip(&self.raw) {
                        *f = (1.0 - weight) * *f + weight * r;
                    }
                }
                self.rec.copy_from_slice(&self.filter);
            }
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
        let input = crate::backend::StepInput {
            obs_raw: &self.raw,
            obs_recovered: &self.rec,
            prev_obs: &self.prev_used,
            prev_act: &self.prev_act,
            has_prev: t > 0,
            // prev_used and prev_act were set from this backend's previous step (below)
            prev_is_last_step: t > 0,
            gates: self.gates,
        };
        let t_score = std::time::Instant::now();
        self.backend.step(&input, &mut self.out)?;
        self.add_step_times(t_score);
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
        let (raw, rec) = &self.offsets;
        let input = crate::backend::SharedStepInput { n, noise_raw: raw, noise_recovered: rec, has_prev: t > 0, gates: self.gates, staged };
        let t_score = std::time::Instant::now();
        self.backend.step_shared(&input, &mut self.out)?;
        self.add_step_times(t_score);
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
            Recovery::Oracle { samples } if self.gates.recover != crate::controller::GateRule::Never => {
                noise.draw_ahead(&[Draw::Corrupt, Draw::Recover(samples)])
            }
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
}
