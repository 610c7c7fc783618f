//! Calibration: nominal data, the aleatoric model, the dynamics ensemble, reliable dims and
//! thresholds, saved as a versioned bundle directory and loaded back with every check.

use crate::aleatoric;
use crate::epistemic::{self, EnsembleTraining};
use crate::error::{Result, TriageError};
use crate::method::Gates;
use crate::model::{EngineSpec, Mlp, ObservationModel};
use crate::policy::Policy;
use crate::rollout::{run_episodes, Condition, Controller, TriageController};
use crate::sensor::{SensorModel, SensorNoise};
use crate::tensors;
use crate::worker::Physics;
use crate::ScoringBackend;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const BUNDLE_FORMAT: &str = "triage-bundle";
pub const BUNDLE_VERSION: u32 = 3;
const ALEATORIC_FILE: &str = "aleatoric.safetensors";
const ENSEMBLE_FILE: &str = "ensemble.safetensors";
const DATA_FILE: &str = "data.safetensors";

/// Calibration transitions (o_t, a_t, o_{t+1}), row-major.
#[derive(Debug, Clone, Default)]
pub struct CalData {
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub next_obs: Vec<f32>,
}

impl CalData {
    pub fn len(&self, obs_dim: usize) -> usize {
        self.obs.len() / obs_dim
    }

    /// Writes `obs`, `act`, `next_obs` (the format `triage score` reads).
    pub fn save(&self, path: &Path, obs_dim: usize, act_dim: usize) -> Result<()> {
        let n = self.len(obs_dim);
        let mut t = BTreeMap::new();
        t.insert("obs".into(), (self.obs.clone(), vec![n, obs_dim]));
        t.insert("act".into(), (self.act.clone(), vec![n, act_dim]));
        t.insert("next_obs".into(), (self.next_obs.clone(), vec![n, obs_dim]));
        tensors::write_f32(path, &t)
    }

    /// Reads transitions, checking their widths.
    pub fn load(path: &Path, obs_dim: usize, act_dim: usize) -> Result<Self> {
        let bytes = tensors::read_bytes(path)?;
        let st = tensors::parse(&bytes, path)?;
        let (obs, os) = tensors::f32_tensor(&st, "obs", path)?;
        let (act, as_) = tensors::f32_tensor(&st, "act", path)?;
        let (next_obs, ns) = tensors::f32_tensor(&st, "next_obs", path)?;
        let n = os.first().copied().unwrap_or(0);
        if os != [n, obs_dim] || as_ != [n, act_dim] || ns != [n, obs_dim] {
            return Err(TriageError::Shape(format!(
                "{}: obs {os:?}, act {as_:?}, next_obs {ns:?}; expected [N, {obs_dim}], [N, {act_dim}], [N, {obs_dim}]",
                path.display()
            )));
        }
        Ok(CalData { obs, act, next_obs })
    }

    fn select(&self, idx: &[usize], od: usize, ad: usize) -> CalData {
        let mut c = CalData::default();
        for &i in idx {
            c.obs.extend_from_slice(&self.obs[i * od..(i + 1) * od]);
            c.act.extend_from_slice(&self.act[i * ad..(i + 1) * ad]);
            c.next_obs.extend_from_slice(&self.next_obs[i * od..(i + 1) * od]);
        }
        c
    }
}

/// Records nominal transitions while the policy drives (with dampened stretches where a
/// schedule is given: intervention-aware calibration).
struct Recorder<'a> {
    backend: &'a mut dyn ScoringBackend,
    schedule: Option<crate::method::InterventionSchedule>,
    data: CalData,
    prev_obs: Vec<f32>,
    prev_act: Vec<f32>,
    prev_valid: Vec<bool>,
}

impl Recorder<'_> {
    fn push(&mut self, obs: &[f32], valid: &[bool]) {
        let (od, ad) = (self.backend.spec().obs_dim, self.backend.spec().act_dim);
        for i in 0..valid.len() {
            if valid[i] && self.prev_valid[i] {
                self.data.obs.extend_from_slice(&self.prev_obs[i * od..(i + 1) * od]);
                self.data.act.extend_from_slice(&self.prev_act[i * ad..(i + 1) * ad]);
                self.data.next_obs.extend_from_slice(&obs[i * od..(i + 1) * od]);
            }
        }
    }
}

impl Controller for Recorder<'_> {
    fn begin(&mut self, _cells: &[crate::rollout::PopCell], slots: &[crate::rollout::Slot]) {
        if let Some(s) = self.schedule.as_mut() {
            s.begin(slots.len());
        }
    }
    fn act(&mut self, t: usize, obs: &[f32], valid: &[bool], _noise: &mut SensorNoise, actions: &mut [f32]) -> Result<()> {
        if t > 0 {
            self.push(obs, valid);
        }
        self.backend.policy(obs, actions)?;
        if let Some(s) = self.schedule.as_mut() {
            let ad = self.backend.spec().act_dim;
            for (row, &k) in actions.chunks_exact_mut(ad).zip(s.step()) {
                row.iter_mut().for_each(|a| *a *= k);
            }
        }
        self.prev_obs = obs.to_vec();
        self.prev_act = actions.to_vec();
        self.prev_valid = valid.to_vec();
        Ok(())
    }
    fn end(&mut self, obs: &[f32], valid: &[bool]) {
        self.push(obs, valid);
    }
}

/// Settings of a calibration run (every default is shown by `triage calibrate --help`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CalibrationConfig {
    pub transitions: usize,
    pub envs: usize,
    pub steps: usize,
    pub seed: u64,
    pub m_a: f32,
    pub m_e: f32,
    pub runtime_steps: usize,
    pub heldout_fraction: f64,
    pub val_fraction: f64,
    pub ensemble: EnsembleTraining,
    /// Intervention-aware: the data collection dampens at random onsets and durations
    /// ([`crate::method::InterventionSchedule`], alphas 0.15 / 0.3 / 0.5), and so do the runtime
    /// threshold's rollouts (alpha 0.3), so that the ensemble learns the plant's response to
    /// dampened and switched actions and the threshold is the deployed controller's.
    #[serde(default)]
    pub interventions: bool,
}

impl Default for CalibrationConfig {
    /// The defaults `triage calibrate` shows.
    fn default() -> Self {
        CalibrationConfig {
            transitions: 256_000,
            envs: 1024,
            steps: 250,
            seed: 0,
            m_a: 1.0,
            m_e: 1.5,
            runtime_steps: 300,
            heldout_fraction: 0.1,
            val_fraction: 0.05,
            ensemble: EnsembleTraining::default(),
            interventions: false,
        }
    }
}

/// Thresholds and the nominal trigger rates that come with them.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Thresholds {
    pub q95_alea: f32,
    pub m_a: f32,
    pub tau_alea: f32,
    pub m_e: f32,
    /// Runtime: Q95 of sigma_epis over the nominal closed-loop rollout.
    pub q95_epis_runtime: f32,
    pub tau_epis: f32,
    /// Offline: Q95 of sigma_epis over the held-out calibration transitions.
    pub q95_epis_offline: f32,
    pub tau_epis_offline: f32,
    /// Share of nominal closed-loop steps over each threshold.
    pub nominal_rate_alea: f64,
    pub nominal_rate_epis_runtime: f64,
    pub nominal_rate_epis_offline: f64,
    pub runtime_steps: usize,
    pub runtime_envs: usize,
}

/// One output dim of the ensemble.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DimR2 {
    /// Index into A.
    pub a_index: usize,
    /// Index into the observation.
    pub obs_index: usize,
    /// None where the target is constant (R^2 undefined).
    pub r2: Option<f64>,
    pub reliable: bool,
}

/// `manifest.json` of a bundle.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BundleManifest {
    pub format: String,
    pub format_version: u32,
    pub triage_version: String,
    pub python_requirements_sha256: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub active: Vec<usize>,
    pub dims: Vec<DimR2>,
    pub reliable: Vec<usize>,
    pub lambda: f64,
    pub thresholds: Thresholds,
    pub sensor_sigma: Vec<f32>,
    pub policy_sha256: String,
    pub policy_path: String,
    /// The task model the calibration ran on; a run on another refuses the bundle.
    pub task_model: crate::worker::TaskModel,
    pub data_sha256: String,
    pub transitions: usize,
    pub ensemble: EnsembleTraining,
    pub config: CalibrationConfig,
    pub files: BTreeMap<String, String>,
    /// The integrity record of every number that decides an intervention: the sha256 of each
    /// [`DECISION_FIELDS`] entry's JSON, as written.
    #[serde(default)]
    pub decisions: BTreeMap<String, String>,
    pub seconds: BTreeMap<String, f64>,
}

/// The manifest's fields (JSON pointers) whose values decide the interventions: the active dims,
/// the dims' R^2 and G, lambda, the sensor model, the multipliers, percentiles and thresholds.
pub const DECISION_FIELDS: [&str; 14] = [
    "/task_model",
    "/active",
    "/dims",
    "/reliable",
    "/lambda",
    "/sensor_sigma",
    "/thresholds/q95_alea",
    "/thresholds/m_a",
    "/thresholds/tau_alea",
    "/thresholds/m_e",
    "/thresholds/q95_epis_runtime",
    "/thresholds/tau_epis",
    "/thresholds/q95_epis_offline",
    "/thresholds/tau_epis_offline",
];

/// The integrity record of a manifest's JSON: each decision field's sha256 (None for a field
/// that is missing).
fn decision_record(v: &serde_json::Value) -> BTreeMap<String, Option<String>> {
    DECISION_FIELDS.iter().map(|f| (f.to_string(), v.pointer(f).map(|x| tensors::sha256_hex(x.to_string().as_bytes())))).collect()
}

/// Checks a manifest's decision fields against its integrity record and its thresholds against
/// their formula ([`crate::method::thresholds`]); the error names the first field that differs.
fn check_decisions(dir: &Path, v: &serde_json::Value, m: &BundleManifest) -> Result<()> {
    let rebuild = format!("rebuild the bundle with `triage calibrate --out {}`", dir.display());
    for (field, got) in decision_record(v) {
        let name = field.trim_start_matches('/').replace('/', ".");
        match (got, m.decisions.get(&field)) {
            (Some(g), Some(want)) if &g == want => {}
            (None, _) => return Err(TriageError::Config(format!("{}/manifest.json has no `{name}`; {rebuild}", dir.display()))),
            (_, None) => return Err(TriageError::Config(format!("{}/manifest.json has no integrity record of `{name}`; {rebuild}", dir.display()))),
            _ => {
                return Err(TriageError::Config(format!(
                    "{}/manifest.json: `{name}` was edited (it no longer matches the bundle's integrity record); {rebuild}",
                    dir.display()
                )))
            }
        }
    }
    let t = &m.thresholds;
    let tau = crate::method::tau;
    for (name, stored, formula) in [
        ("tau_alea", t.tau_alea, tau(t.q95_alea, t.m_a)),
        ("tau_epis", t.tau_epis, tau(t.q95_epis_runtime, t.m_e)),
        ("tau_epis_offline", t.tau_epis_offline, tau(t.q95_epis_offline, t.m_e)),
    ] {
        if stored != formula {
            return Err(TriageError::Config(format!(
                "{}/manifest.json: `thresholds.{name}` is {stored}, its percentile times its multiplier gives {formula}; {rebuild}",
                dir.display()
            )));
        }
    }
    if m.reliable.iter().any(|&j| j >= m.active.len()) || m.lambda <= 0.0 {
        return Err(TriageError::Config(format!("{}/manifest.json: G or lambda out of range; {rebuild}", dir.display())));
    }
    Ok(())
}

/// A loaded bundle: its manifest and the models as an engine spec (with the policy).
#[derive(Debug, Clone)]
pub struct Bundle {
    pub manifest: BundleManifest,
    pub obs_model: ObservationModel,
    pub ensemble: Vec<Mlp>,
}

impl Bundle {
    /// The engine spec of this bundle with a policy.
    pub fn spec(&self, policy: &Mlp) -> EngineSpec {
        EngineSpec {
            obs_dim: self.manifest.obs_dim,
            act_dim: self.manifest.act_dim,
            obs_model: self.obs_model.clone(),
            ensemble: self.ensemble.clone(),
            reliable: self.manifest.reliable.clone(),
            policy: policy.clone(),
        }
    }
}

fn save_aleatoric(path: &Path, m: &ObservationModel) -> Result<()> {
    let d = m.dim();
    let mut t = BTreeMap::new();
    t.insert("active".into(), (m.active.iter().map(|a| *a as f64).collect(), vec![d]));
    t.insert("mean".into(), (m.mean.clone(), vec![d]));
    t.insert("chol".into(), (m.chol.clone(), vec![d, d]));
    tensors::write_f64(path, &t)
}

fn load_aleatoric(path: &Path) -> Result<ObservationModel> {
    let bytes = tensors::read_bytes(path)?;
    let st = tensors::parse(&bytes, path)?;
    let get = |n: &str| tensors::f64_tensor(&st, n, path).map(|x| x.0);
    let active: Vec<usize> = get("active")?.iter().map(|a| *a as usize).collect();
    let m = ObservationModel { active, mean: get("mean")?, chol: get("chol")? };
    if m.mean.len() != m.dim() || m.chol.len() != m.dim() * m.dim() {
        return Err(TriageError::Shape(format!("{}: aleatoric model tensors of inconsistent sizes", path.display())));
    }
    Ok(m)
}

/// Ensemble inputs x = [o_A, a] and targets y = Delta o_A for a set of transitions.
pub fn ensemble_xy(data: &CalData, active: &[usize], od: usize, ad: usize) -> (Vec<f32>, Vec<f32>) {
    let n = data.len(od);
    let mut x = Vec::with_capacity(n * (active.len() + ad));
    let mut y = Vec::with_capacity(n * active.len());
    for i in 0..n {
        let o = &data.obs[i * od..(i + 1) * od];
        let o2 = &data.next_obs[i * od..(i + 1) * od];
        x.extend(active.iter().map(|&a| o[a]));
        x.extend_from_slice(&data.act[i * ad..(i + 1) * ad]);
        y.extend(active.iter().map(|&a| o2[a] - o[a]));
    }
    (x, y)
}

/// Scores transitions: alea of `next_obs`, epis of (obs, act) -> next_obs.
pub fn score(backend: &mut dyn ScoringBackend, data: &CalData) -> Result<(Vec<f32>, Vec<f32>)> {
    let (od, ad) = (backend.spec().obs_dim, backend.spec().act_dim);
    let n = data.len(od);
    let cap = backend.capacity();
    let (mut alea, mut epis) = (vec![0.0; n], vec![0.0; n]);
    let mut start = 0;
    while start < n {
        let end = (start + cap).min(n);
        let (o, a, o2) = (&data.obs[start * od..end * od], &data.act[start * ad..end * ad], &data.next_obs[start * od..end * od]);
        backend.scores(o, a, o2, &mut alea[start..end], &mut epis[start..end])?;
        start = end;
    }
    Ok((alea, epis))
}

fn sha_file(path: &Path) -> Result<String> {
    Ok(tensors::sha256_hex(&tensors::read_bytes(path)?))
}

fn rate_above(v: &[f32], tau: f32) -> f64 {
    v.iter().filter(|x| **x > tau).count() as f64 / v.len().max(1) as f64
}

/// The bundle at `dir` for `policy`, calibrated first with [`CalibrationConfig::default`] (on
/// MuJoCo's C engine, scoring on `kind`) where `dir` holds none.
pub fn ensure_bundle(
    dir: &Path,
    policy: &Policy,
    interventions: bool,
    kind: crate::BackendKind,
    gpu: &crate::gpu::GpuOptions,
    worker: &crate::worker::WorkerOptions,
) -> Result<Bundle> {
    if !dir.join("manifest.json").exists() {
        eprintln!("calibrate: no calibration bundle at {}; calibrating it with the defaults of `triage calibrate`", dir.display());
        let opts = crate::worker::WorkerOptions { physics: crate::worker::PhysicsKind::Mujoco, ..worker.clone() };
        let mut w = crate::worker::Worker::spawn(&opts)?;
        let python = crate::worker::resolve_python(opts.python.as_deref())?;
        let mut mk = |spec: EngineSpec, cap: usize| crate::make_backend(kind, spec, cap, gpu);
        let cfg = CalibrationConfig { interventions, ..CalibrationConfig::default() };
        calibrate(&cfg, policy, &mut w, &python, &mut mk, dir).map_err(|e| e.context("calibrating the missing bundle"))?;
        w.close()?;
    }
    let b = load_bundle(dir, policy.mlp.layers[0].inputs, policy.mlp.layers.last().map_or(0, |l| l.outputs), Some(&policy.sha256))?;
    if b.manifest.config.interventions != interventions {
        let (want, got) = if interventions { ("intervention-aware", "without interventions") } else { ("without interventions", "intervention-aware") };
        return Err(TriageError::Config(format!(
            "the experiment wants a bundle calibrated {want}, and {} was calibrated {got}: name another --bundle, or set calibration = {:?} in the experiment file",
            dir.display(),
            if b.manifest.config.interventions { "aware" } else { "paper" }
        )));
    }
    Ok(b)
}

/// Refuses a worker whose task model (the model file, the solver's iteration counts) is not
/// the one the bundle at `dir` was calibrated on: its thresholds would not hold.
pub fn check_task_model(dir: &Path, m: &BundleManifest, worker: &crate::worker::Handshake) -> Result<()> {
    let w = task_model(worker)?;
    if *w == m.task_model {
        return Ok(());
    }
    // only the solver's counts differ: the override may be what changed them
    let hint = if w.sha256 == m.task_model.sha256 { " (or unset TRIAGE_SOLVER_ITERATIONS, which overrides the model's solver)" } else { "" };
    Err(TriageError::Config(format!(
        "{} was calibrated on the task model with {}, and the {} worker loaded {w}; recalibrate with `triage calibrate --out {}`{hint}",
        dir.display(),
        m.task_model,
        worker.backend,
        dir.display()
    )))
}

/// The task model a worker reports; an error for a worker too old to report it.
fn task_model(worker: &crate::worker::Handshake) -> Result<&crate::worker::TaskModel> {
    worker.model.as_ref().ok_or_else(|| {
        TriageError::Worker(format!("the {} worker does not say which task model it loaded: python_env/ is older than this triage; update it", worker.backend))
    })
}

/// Runs a whole calibration and writes the bundle to `out`.
#[allow(clippy::too_many_arguments)]
pub fn calibrate(
    cfg: &CalibrationConfig,
    policy: &Policy,
    physics: &mut dyn Physics,
    python: &Path,
    make_backend: &mut dyn FnMut(EngineSpec, usize) -> Result<Box<dyn ScoringBackend>>,
    out: &Path,
) -> Result<Bundle> {
    let (od, ad) = (physics.info().obs_dim, physics.info().act_dim);
    let task_model = task_model(physics.info())?.clone();
    std::fs::create_dir_all(out).map_err(|e| TriageError::Io { path: out.display().to_string(), reason: e })?;
    let mut seconds = BTreeMap::new();
    let clock = std::time::Instant::now();

    // 1. nominal data
    let episodes = cfg.transitions.div_ceil(cfg.steps);
    let how = if cfg.interventions { ", dampened at random onsets and durations" } else { "" };
    eprintln!("calibrate: collecting {} nominal transitions ({episodes} episodes of {} steps on {} environments{how})", cfg.transitions, cfg.steps, cfg.envs);
    let mut pb = make_backend(EngineSpec::policy_only(policy.mlp.clone()), cfg.envs)?;
    let t0 = std::time::Instant::now();
    let schedule = cfg.interventions.then(|| crate::method::InterventionSchedule::new(cfg.seed ^ 0xDA4E, &crate::method::INTERVENTION_ALPHAS));
    let mut rec = Recorder { backend: pb.as_mut(), schedule, data: CalData::default(), prev_obs: vec![], prev_act: vec![], prev_valid: vec![] };
    let nominal = Condition::parse("nominal")?;
    run_episodes(physics, &mut rec, &nominal, episodes, cfg.envs, cfg.steps, cfg.seed, |d, t| {
        let secs = t0.elapsed().as_secs_f64();
        crate::report::progress(&format!("  {d}/{t} episodes, {:.0} transitions/s", (d * cfg.steps) as f64 / secs.max(1e-9)));
    })?;
    crate::report::progress_done(&format!("  {episodes} episodes collected"));
    let mut data = rec.data;
    let n_all = data.len(od);
    if n_all > cfg.transitions {
        data.obs.truncate(cfg.transitions * od);
        data.act.truncate(cfg.transitions * ad);
        data.next_obs.truncate(cfg.transitions * od);
    }
    let n = data.len(od);
    if n < 100 {
        return Err(TriageError::Numeric(format!("only {n} valid calibration transitions were collected")));
    }
    let data_path = out.join(DATA_FILE);
    data.save(&data_path, od, ad)?;
    seconds.insert("collect".into(), t0.elapsed().as_secs_f64());

    // 2. aleatoric model on all nominal observations
    let obs_model = aleatoric::fit(&data.obs, od, aleatoric::LAMBDA)?;
    let active = obs_model.active.clone();
    eprintln!("calibrate: {} active dims of {od} (dropped constant dims {:?})", active.len(), (0..od).filter(|j| !active.contains(j)).collect::<Vec<_>>());

    // 3. splits and the ensemble
    let mut idx: Vec<usize> = (0..n).collect();
    idx.shuffle(&mut rand::rngs::StdRng::seed_from_u64(cfg.seed ^ 0x5EED));
    let n_held = ((n as f64) * cfg.heldout_fraction).round() as usize;
    let n_val = ((n as f64) * cfg.val_fraction).round().max(1.0) as usize;
    let held = data.select(&idx[..n_held], od, ad);
    let val = data.select(&idx[n_held..n_held + n_val], od, ad);
    let train = data.select(&idx[n_held + n_val..], od, ad);
    let sensor = SensorModel::lift_task(1.0);
    let mut sigma: Vec<f32> = active.iter().map(|&a| sensor.sigma[a]).collect();
    sigma.extend(std::iter::repeat_n(0.0, ad));
    let dx = active.len() + ad;
    let tmp = out.join("tmp");
    std::fs::create_dir_all(&tmp).map_err(|e| TriageError::Io { path: tmp.display().to_string(), reason: e })?;
    let (xt, yt) = ensemble_xy(&train, &active, od, ad);
    let (xv, yv) = ensemble_xy(&val, &active, od, ad);
    epistemic::write_split(&tmp.join("train.safetensors"), xt, yt, sigma.clone(), dx, active.len())?;
    epistemic::write_split(&tmp.join("val.safetensors"), xv, yv, sigma, dx, active.len())?;
    eprintln!(
        "calibrate: training {} ensemble members ({:?}, {}) on {} transitions (x3 with noise augmentation), {} for early stopping, {} held out",
        cfg.ensemble.members,
        cfg.ensemble.hidden,
        cfg.ensemble.activation,
        train.len(od),
        val.len(od),
        held.len(od)
    );
    let t1 = std::time::Instant::now();
    let ens_path = out.join(ENSEMBLE_FILE);
    epistemic::train(python, &tmp.join("train.safetensors"), &tmp.join("val.safetensors"), &ens_path, &cfg.ensemble)?;
    let _ = std::fs::remove_dir_all(&tmp);
    seconds.insert("ensemble".into(), t1.elapsed().as_secs_f64());
    let ensemble = epistemic::load(&ens_path)?;

    // 4. reliable dims on the held-out split
    let all_dims: Vec<usize> = (0..active.len()).collect();
    let spec_all =
        EngineSpec { obs_dim: od, act_dim: ad, obs_model: obs_model.clone(), ensemble: ensemble.clone(), reliable: all_dims, policy: policy.mlp.clone() };
    let mut b = make_backend(spec_all, cfg.envs.max(1024))?;
    let hn = held.len(od);
    let mut pred = vec![0.0; hn * active.len()];
    let mut tmp_e = vec![0.0; hn];
    let cap = b.capacity();
    let mut s = 0;
    while s < hn {
        let e = (s + cap).min(hn);
        b.epistemic(
            &held.obs[s * od..e * od],
            &held.act[s * ad..e * ad],
            &held.next_obs[s * od..e * od],
            &mut tmp_e[s..e],
            Some(&mut pred[s * active.len()..e * active.len()]),
        )?;
        s = e;
    }
    let (_, yh) = ensemble_xy(&held, &active, od, ad);
    let r2 = epistemic::r2_per_dim(&pred, &yh, active.len());
    let reliable = epistemic::reliable_dims(&r2, epistemic::R2_MIN);
    if reliable.is_empty() {
        return Err(TriageError::Numeric("no output dim of the ensemble reaches the R^2 threshold: the epistemic score is undefined".into()));
    }
    let dims: Vec<DimR2> = r2
        .iter()
        .enumerate()
        .map(|(j, r)| DimR2 { a_index: j, obs_index: active[j], r2: r.is_finite().then_some(*r), reliable: reliable.contains(&j) })
        .collect();
    eprintln!("calibrate: {} reliable dims of {} (held-out R^2 > {})", reliable.len(), active.len(), epistemic::R2_MIN);

    // 5. thresholds
    let spec = EngineSpec {
        reliable: reliable.clone(),
        ..EngineSpec { obs_dim: od, act_dim: ad, obs_model: obs_model.clone(), ensemble: ensemble.clone(), reliable: vec![0], policy: policy.mlp.clone() }
    };
    let mut b = make_backend(spec, cfg.envs.max(1024))?;
    let (alea_cal, _) = score(b.as_mut(), &data)?;
    let (_, epis_held) = score(b.as_mut(), &held)?;
    let q95_alea = aleatoric::quantile(&alea_cal, 0.95)?;
    let q95_epis_offline = aleatoric::quantile(&epis_held, 0.95)?;
    eprintln!("calibrate: runtime calibration, {} nominal closed-loop steps on {} environments", cfg.runtime_steps, cfg.envs);
    let t2 = std::time::Instant::now();
    let mut ctl = if cfg.interventions {
        // the gates never fire; the schedule holds the dampening gate on in its stretches
        let mut c = TriageController::new(b.as_mut(), Gates { alpha: 0.3, ..Gates::vanilla() }, crate::method::Recovery::Oracle { samples: 5 });
        c.schedule = Some(crate::method::InterventionSchedule::new(cfg.seed ^ 0x0E71, &[0.3]));
        c
    } else {
        TriageController::new(b.as_mut(), Gates::vanilla(), crate::method::Recovery::Oracle { samples: 5 })
    };
    let o = run_episodes(physics, &mut ctl, &nominal, cfg.envs, cfg.envs, cfg.runtime_steps, cfg.seed.wrapping_add(1 << 20), |_, _| {})?;
    seconds.insert("runtime".into(), t2.elapsed().as_secs_f64());
    let rec = o.record.unwrap_or_default();
    let q95_epis_runtime = aleatoric::quantile(&rec.epis, 0.95)?;
    let tau_alea = crate::method::tau(q95_alea, cfg.m_a);
    let tau_epis = crate::method::tau(q95_epis_runtime, cfg.m_e);
    let tau_epis_offline = crate::method::tau(q95_epis_offline, cfg.m_e);
    let thresholds = Thresholds {
        q95_alea,
        m_a: cfg.m_a,
        tau_alea,
        m_e: cfg.m_e,
        q95_epis_runtime,
        tau_epis,
        q95_epis_offline,
        tau_epis_offline,
        nominal_rate_alea: rate_above(&rec.alea, tau_alea),
        nominal_rate_epis_runtime: rate_above(&rec.epis, tau_epis),
        nominal_rate_epis_offline: rate_above(&rec.epis, tau_epis_offline),
        runtime_steps: cfg.runtime_steps,
        runtime_envs: cfg.envs,
    };

    // 6. the manifest
    let mut files = BTreeMap::new();
    let al_path = out.join(ALEATORIC_FILE);
    save_aleatoric(&al_path, &obs_model)?;
    for f in [ALEATORIC_FILE, ENSEMBLE_FILE, DATA_FILE] {
        files.insert(f.to_string(), sha_file(&out.join(f))?);
    }
    seconds.insert("total".into(), clock.elapsed().as_secs_f64());
    let req = crate::worker::python_env_dir().join("requirements.txt");
    let mut manifest = BundleManifest {
        format: BUNDLE_FORMAT.into(),
        format_version: BUNDLE_VERSION,
        triage_version: env!("CARGO_PKG_VERSION").into(),
        python_requirements_sha256: sha_file(&req).unwrap_or_else(|_| "unknown".into()),
        obs_dim: od,
        act_dim: ad,
        active,
        dims,
        reliable,
        lambda: aleatoric::LAMBDA,
        thresholds,
        sensor_sigma: sensor.sigma,
        policy_sha256: policy.sha256.clone(),
        policy_path: policy.weights_path.display().to_string(),
        task_model,
        data_sha256: files[DATA_FILE].clone(),
        transitions: n,
        ensemble: cfg.ensemble.clone(),
        config: cfg.clone(),
        files,
        decisions: BTreeMap::new(),
        seconds,
    };
    // the integrity record from the JSON as it is written (and as `load_bundle` reads it)
    let written: serde_json::Value = serde_json::from_str(&serde_json::to_string_pretty(&manifest).expect("serialisable")).expect("valid JSON");
    manifest.decisions = decision_record(&written).into_iter().filter_map(|(f, h)| h.map(|h| (f, h))).collect();
    let mp = out.join("manifest.json");
    std::fs::write(&mp, serde_json::to_string_pretty(&manifest).expect("serialisable"))
        .map_err(|e| TriageError::Io { path: mp.display().to_string(), reason: e })?;
    Ok(Bundle { manifest, obs_model, ensemble })
}

/// Loads a bundle, refusing another format version, other dims, another policy (when
/// `policy_sha256` is given) or any file whose checksum differs from the manifest's. The
/// calibration data file may be absent (a slim copy); the model files may not.
pub fn load_bundle(dir: &Path, obs_dim: usize, act_dim: usize, policy_sha256: Option<&str>) -> Result<Bundle> {
    let mp = dir.join("manifest.json");
    let bytes = std::fs::read(&mp)
        .map_err(|e| TriageError::Config(format!("{} has no readable manifest.json ({e}); run `triage calibrate --out {}`", dir.display(), dir.display())))?;
    let v: serde_json::Value = serde_json::from_slice(&bytes).map_err(|e| TriageError::Config(format!("{}: not valid JSON: {e}", mp.display())))?;
    if v.get("format").and_then(|f| f.as_str()) != Some(BUNDLE_FORMAT) {
        return Err(TriageError::Config(format!("{} is not a TRIAGE calibration bundle", dir.display())));
    }
    let ver = v.get("format_version").and_then(|f| f.as_u64());
    if ver != Some(BUNDLE_VERSION as u64) {
        return Err(TriageError::Config(format!(
            "{}: bundle format version {}, this triage reads version {BUNDLE_VERSION}; rebuild it with `triage calibrate --out {}`",
            dir.display(),
            ver.map_or("missing".to_string(), |v| v.to_string()),
            dir.display()
        )));
    }
    let manifest: BundleManifest = serde_json::from_value(v.clone()).map_err(|e| TriageError::Config(format!("{}: {e}", mp.display())))?;
    check_decisions(dir, &v, &manifest)?;
    if manifest.obs_dim != obs_dim || manifest.act_dim != act_dim {
        return Err(TriageError::Shape(format!(
            "{}: bundle for {} observations and {} actions, the task has {obs_dim} and {act_dim}",
            dir.display(),
            manifest.obs_dim,
            manifest.act_dim
        )));
    }
    if let Some(sha) = policy_sha256 {
        if sha != manifest.policy_sha256 {
            return Err(TriageError::Config(format!(
                "{}: calibrated for the policy with sha256 {}, not this one ({sha}); recalibrate for this policy",
                dir.display(),
                manifest.policy_sha256
            )));
        }
    }
    for (f, sha) in &manifest.files {
        let p = dir.join(f);
        if f == DATA_FILE && !p.exists() {
            // the calibration transitions are a record, not needed for scoring: a copy of the
            // bundle without them (e.g. shipped to a GPU machine) still loads
            continue;
        }
        let got = sha_file(&p)?;
        if &got != sha {
            return Err(TriageError::Config(format!("{}: checksum differs from the manifest (truncated or modified); recalibrate", p.display())));
        }
    }
    let obs_model = load_aleatoric(&dir.join(ALEATORIC_FILE))?;
    if obs_model.active != manifest.active {
        return Err(TriageError::Config(format!("{}: the aleatoric model's active dims differ from the manifest's", dir.display())));
    }
    let ensemble = epistemic::load(&dir.join(ENSEMBLE_FILE))?;
    let b = Bundle { manifest, obs_model, ensemble };
    // every shape against every other
    let probe =
        Mlp::random(&[obs_dim, 1, act_dim], crate::model::Activation::Identity, crate::model::Activation::Identity, &mut rand::rngs::StdRng::seed_from_u64(0));
    b.spec(&probe).validate()?;
    Ok(b)
}

/// A person's view of a bundle.
pub fn describe(dir: &Path, b: &Bundle) -> String {
    let m = &b.manifest;
    let t = &m.thresholds;
    let mut s = String::new();
    s.push_str(&format!("TRIAGE calibration bundle {}\n", dir.display()));
    s.push_str(&format!(
        "  format {} v{}, triage {}, python requirements sha256 {}\n",
        m.format,
        m.format_version,
        m.triage_version,
        &m.python_requirements_sha256[..12.min(m.python_requirements_sha256.len())]
    ));
    s.push_str(&format!("  policy {} (sha256 {})\n", m.policy_path, m.policy_sha256));
    s.push_str(&format!("  task model: {}\n", m.task_model));
    let slim = if dir.join(DATA_FILE).exists() { "" } else { "; the file is absent from this copy" };
    s.push_str(&format!("  data: {} nominal transitions (sha256 {}){slim}\n", m.transitions, m.data_sha256));
    s.push_str(&format!("  observation {} dims, action {} dims; active dims A ({}): {:?}\n", m.obs_dim, m.act_dim, m.active.len(), m.active));
    s.push_str(&format!("  aleatoric: Gaussian over A, 1/N covariance + {} I, Cholesky factor\n", m.lambda));
    s.push_str(&format!(
        "  ensemble: {} members, hidden {:?}, {}, noise augmentation {}, up to {} epochs (batch {}, lr {}, patience {}), seed {}\n",
        m.ensemble.members,
        m.ensemble.hidden,
        m.ensemble.activation,
        m.ensemble.augmentation,
        m.ensemble.epochs,
        m.ensemble.batch,
        m.ensemble.lr,
        m.ensemble.patience,
        m.ensemble.seed
    ));
    s.push_str(&format!("  reliable dims G ({} of {}), held-out R^2 per dim of Delta o_A:\n", m.reliable.len(), m.active.len()));
    for d in &m.dims {
        let r2 = d.r2.map(|r| format!("{r:>8.4}")).unwrap_or_else(|| "constant".into());
        s.push_str(&format!("    obs[{:>2}]  R^2 {r2:>8}  {}\n", d.obs_index, if d.reliable { "in G" } else { "dropped" }));
    }
    s.push_str(&format!("  thresholds:\n    tau_alea = Q95 {:.4} x m_a {} = {:.4}\n", t.q95_alea, t.m_a, t.tau_alea));
    s.push_str(&format!(
        "    tau_epis (runtime, {} steps x {} envs) = Q95 {:.5} x m_e {} = {:.5}\n",
        t.runtime_steps, t.runtime_envs, t.q95_epis_runtime, t.m_e, t.tau_epis
    ));
    s.push_str(&format!("    tau_epis (offline, held-out transitions) = Q95 {:.5} x m_e {} = {:.5}\n", t.q95_epis_offline, t.m_e, t.tau_epis_offline));
    s.push_str(&format!(
        "  nominal closed-loop trigger rates: alea {:.2}%, epis with runtime threshold {:.2}%, epis with offline threshold {:.2}%\n",
        100.0 * t.nominal_rate_alea,
        100.0 * t.nominal_rate_epis_runtime,
        100.0 * t.nominal_rate_epis_offline
    ));
    s.push_str(&format!("  sensor model sigma: {:?}\n", m.sensor_sigma));
    s.push_str(&format!("  seconds: {:?}\n", m.seconds));
    s
}

/// Where `triage evaluate` looks for a bundle by default.
pub fn default_bundle_dir() -> PathBuf {
    PathBuf::from("experiments/bundles/default")
}

/// Where `triage evaluate` finds the intervention-aware bundle (`calibration = "aware"`).
pub fn aware_bundle_dir() -> PathBuf {
    PathBuf::from("experiments/bundles/aware")
}
