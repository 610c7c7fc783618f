//! Evaluation: methods x conditions cells from an experiment file, each cell written atomically,
//! with metrics, a summary table, CSV, JSON and SVG plots.

use crate::error::{Result, TriageError};
use crate::method::Method;
use crate::rollout::{Condition, TriageController};
use crate::worker::Physics;
use crate::ScoringBackend;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// An experiment file (`experiments/*.toml`).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    pub name: String,
    pub methods: Vec<Method>,
    /// Condition names (see `Condition::parse`).
    pub conditions: Vec<String>,
    #[serde(default = "d_episodes")]
    pub episodes: usize,
    /// Environments stepped at once (per group): the population. None: every episode of the
    /// cells to run, at most [`MAX_POPULATION`].
    #[serde(default)]
    pub envs: Option<usize>,
    #[serde(default = "d_steps")]
    pub steps: usize,
    #[serde(default = "d_seed")]
    pub seed: u64,
    /// Dampening factors; each alpha is its own set of cells.
    #[serde(default = "d_alphas")]
    pub alphas: Vec<f32>,
    #[serde(default = "d_ma")]
    pub m_a: f32,
    #[serde(default = "d_me")]
    pub m_e: f32,
    /// `oracle` (mean of n fresh sensor samples of the clean observation) or `filter`
    /// (per-environment exponential filter of raw observations, no clean state used).
    #[serde(default = "d_recovery")]
    pub recovery: String,
    #[serde(default = "d_samples")]
    pub recovery_samples: usize,
    /// The `filter` recovery's weight on the newest reading.
    #[serde(default = "d_filter_weight")]
    pub filter_weight: f32,
    /// Use the offline epistemic threshold instead of the runtime one.
    #[serde(default)]
    pub offline_threshold: bool,
    /// Episodes whose cube height trajectory is kept per cell.
    #[serde(default = "d_traj")]
    pub trajectories: usize,
    /// The method's variants to compare ([`crate::method::VARIANT_PARTS`]); each is its own set
    /// of cells.
    #[serde(default = "d_variants")]
    pub variants: Vec<String>,
    /// Gate hysteresis (variants with `hysteresis`): the least steps a gate stays on ...
    #[serde(default = "d_dwell")]
    pub dwell: u32,
    /// ... the steps below the threshold that turn it off ...
    #[serde(default = "d_release")]
    pub release: u32,
    /// ... and the steps it then stays off.
    #[serde(default = "d_refractory")]
    pub refractory: u32,
    /// The bundle: `paper` (calibrated on the policy's own nominal actions,
    /// experiments/bundles/default) or `aware` (with interventions, experiments/bundles/aware).
    #[serde(default = "d_calibration")]
    pub calibration: String,
}

fn d_variants() -> Vec<String> {
    vec!["paper".into()]
}
fn d_dwell() -> u32 {
    10
}
fn d_release() -> u32 {
    5
}
fn d_refractory() -> u32 {
    2
}
fn d_calibration() -> String {
    "paper".into()
}

fn d_episodes() -> usize {
    1000
}
fn d_steps() -> usize {
    250
}
fn d_seed() -> u64 {
    1
}
fn d_alphas() -> Vec<f32> {
    vec![0.3]
}
fn d_ma() -> f32 {
    1.0
}
fn d_me() -> f32 {
    1.5
}
fn d_recovery() -> String {
    "oracle".into()
}
fn d_samples() -> usize {
    5
}
fn d_filter_weight() -> f32 {
    0.3
}
fn d_traj() -> usize {
    4
}

/// The most environments an experiment steps at once by default (its `envs` left out): the
/// population's memory, host and GPU, stays within a workstation's (`--envs` sets another).
pub const MAX_POPULATION: usize = 32768;

/// The largest experiment seed: 2^53 - 1.
pub const MAX_SEED: u64 = (1 << 53) - 1;

/// The keys of an experiment file with their defaults, as `triage evaluate --help` prints them
/// (a test checks them against the defaults the loader applies).
pub const EXPERIMENT_KEYS: &str = "Experiment file keys (TOML), with the defaults of those that may be left out:
  name = \"table1\"             results folder name: letters, digits, '-' and '_' (required)
  methods = [...]             vanilla, recovery_only, dampen_only, total_u, decomposed (required)
  conditions = [...]          nominal, or perturbations with a severity (the list below): sensor<k>,
                              sensor-arm<k>, sensor-fingers<k>, sensor-cube<k>, occlusion<p>,
                              dropout<p>, blur<k>, bias<b>, saltpepper<p>, mass<k>, friction<k>,
                              gravity<k>, gain<k>, latency<k>, ood<s>; A+B; compound (required)
  episodes = 1000             episodes per cell
  envs = all                  environments stepped at once (the cells' episodes as one population):
                              all the episodes still to run, at most 32768; an episode's numbers
                              do not depend on it
  steps = 250                 control steps per episode
  seed = 1                    seed of resets and sensor noise
  alphas = [0.3]              dampening factors, each its own set of cells
  m_a = 1.0                   aleatoric threshold multiplier
  m_e = 1.5                   epistemic threshold multiplier
  recovery = \"oracle\"         oracle (n fresh sensor samples) or filter (raw observations only)
  recovery_samples = 5        n of the oracle recovery
  filter_weight = 0.3         the filter recovery's weight on the newest reading (it holds a sensed
                              entry's last valid value through a zero, a repeated or an end-of-range
                              reading)
  offline_threshold = false   the offline epistemic threshold instead of the runtime one
  variants = [\"paper\"]        the method's variants, each its own set of cells: paper, or parts
                              joined with '+': hysteresis (a gate stays on >= dwell steps, turns
                              off after release steps below its threshold, then stays off for
                              refractory steps), floor (an oracle: the epistemic threshold raised
                              by the sensor's noise floor)
  dwell = 10                  hysteresis: the least steps a gate stays on
  release = 5                 hysteresis: steps below the threshold that turn a gate off
  refractory = 2              hysteresis: steps a gate then stays off (its own switch's transient)
  calibration = \"paper\"       the bundle: paper (the policy's nominal actions) or aware (with
                              dampening at random onsets and durations, experiments/bundles/aware)
  trajectories = 4            episodes whose cube height trajectory each cell keeps";

/// `triage evaluate --help`'s epilogue: the experiment keys and the perturbations.
pub fn help() -> String {
    format!("{EXPERIMENT_KEYS}\n\n{}", crate::perturb::help())
}

/// An experiment's name names its results folder: a plain name of letters, digits, `-` and
/// `_`, so that the results stay under the results root.
pub fn check_name(name: &str) -> Result<()> {
    if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
        return Err(TriageError::Config(format!(
            "name = {name:?}: an experiment's name is a plain name of letters, digits, '-' and '_' (it names the results folder)"
        )));
    }
    Ok(())
}

/// Reads a TOML experiment file and checks it with `validate`; errors name the file.
pub fn load_toml<T: serde::de::DeserializeOwned>(path: &Path, validate: impl FnOnce(&T) -> Result<()>) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| TriageError::Io { path: path.display().to_string(), reason: e })?;
    let e: T = toml::from_str(&text).map_err(|e| TriageError::Config(format!("{}: {e}", path.display())))?;
    validate(&e).map_err(|err| TriageError::Config(format!("{}: {err}", path.display())))?;
    Ok(e)
}

impl Experiment {
    /// Reads and checks an experiment file.
    pub fn load(path: &Path) -> Result<Self> {
        load_toml(path, Self::validate)
    }

    pub fn validate(&self) -> Result<()> {
        check_name(&self.name)?;
        let bad = |key: &str, value: String, range: &str| Err(TriageError::Config(format!("{key} = {value}: {range}")));
        for (key, v) in [("episodes", self.episodes), ("envs", self.envs.unwrap_or(1)), ("recovery_samples", self.recovery_samples)] {
            if v == 0 {
                return bad(key, v.to_string(), "must be at least 1");
            }
        }
        if self.steps < 2 {
            return bad("steps", self.steps.to_string(), "must be at least 2 (the epistemic score needs a previous step)");
        }
        // batch b resets with seed + b: every seed of the run must stay exact in the JSON reports
        if self.seed > MAX_SEED {
            return bad(
                "seed",
                self.seed.to_string(),
                &format!("must be at most {MAX_SEED} (2^53 - 1: exact in the JSON reports and the tools that read them)"),
            );
        }
        for (key, v) in [("m_a", self.m_a), ("m_e", self.m_e)] {
            if !(v.is_finite() && v > 0.0) {
                return bad(key, v.to_string(), "must be a finite number above 0");
            }
        }
        if let Some(a) = self.alphas.iter().find(|a| !(0.0..1.0).contains(*a)) {
            return bad("alphas", format!("{:?}", self.alphas), &format!("{a} is outside [0, 1)"));
        }
        for (key, len) in [("methods", self.methods.len()), ("conditions", self.conditions.len()), ("alphas", self.alphas.len())] {
            if len == 0 {
                return bad(key, "[]".into(), "must list at least one");
            }
        }
        let twice = |names: Vec<String>| names.iter().enumerate().find(|(i, n)| names[..*i].contains(n)).map(|(_, n)| n.clone());
        if let Some(m) = twice(self.methods.iter().map(|m| m.key().to_string()).collect()) {
            return bad("methods", format!("{:?}", self.methods.iter().map(|m| m.key()).collect::<Vec<_>>()), &format!("{m} is listed twice"));
        }
        if let Some(c) = twice(self.conditions.clone()) {
            return bad("conditions", format!("{:?}", self.conditions), &format!("{c} is listed twice"));
        }
        if let Some(a) = twice(self.alphas.iter().map(|a| a.to_string()).collect()) {
            return bad("alphas", format!("{:?}", self.alphas), &format!("{a} is listed twice"));
        }
        for c in &self.conditions {
            Condition::parse(c).map_err(|e| e.context(&format!("conditions: {c:?}")))?;
        }
        crate::method::Recovery::parse(&self.recovery, self.recovery_samples, self.filter_weight)?;
        if self.variants.is_empty() {
            return bad("variants", "[]".into(), "must list at least one (paper is the design's form)");
        }
        if let Some(v) = twice(self.variants.clone()) {
            return bad("variants", format!("{:?}", self.variants), &format!("{v} is listed twice"));
        }
        for v in &self.variants {
            crate::method::Variant::parse(v, self.dwell, self.release, self.refractory).map_err(|e| e.context(&format!("variants: {v:?}")))?;
        }
        if !["paper", "aware"].contains(&self.calibration.as_str()) {
            return bad("calibration", format!("{:?}", self.calibration), "must be paper or aware");
        }
        Ok(())
    }

    /// Every cell in a fixed order. A variant other than the paper's form runs only the methods
    /// whose gates read a score (Total-U, Decomposed): the others' cells would be the paper's.
    pub fn cells(&self) -> Vec<CellKey> {
        let mut v = Vec::new();
        for variant in &self.variants {
            for &alpha in &self.alphas {
                for c in &self.conditions {
                    for &m in self.methods.iter().filter(|m| m.runs_in(variant)) {
                        v.push(CellKey { variant: variant.clone(), method: m, condition: c.clone(), alpha });
                    }
                }
            }
        }
        v
    }
}

/// One cell's identity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellKey {
    /// The method's variant (`paper`: the design's form).
    #[serde(default = "d_variant")]
    pub variant: String,
    pub method: Method,
    pub condition: String,
    pub alpha: f32,
}

fn d_variant() -> String {
    "paper".into()
}

impl CellKey {
    /// `<method>__<condition>__a<alpha>.json` for the paper's form, prefixed by
    /// `<variant>__` for the others.
    pub fn file_name(&self) -> String {
        let base = format!("{}__{}__a{:.2}.json", self.method.key(), self.condition, self.alpha);
        if self.variant == "paper" {
            base
        } else {
            format!("{}__{base}", self.variant)
        }
    }
}

/// One finished cell.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Cell {
    pub key: CellKey,
    pub episodes: usize,
    pub successes: usize,
    pub invalid: usize,
    pub success_rate: f64,
    pub ci95: (f64, f64),
    /// Share of steps with alea > tau_alea / epis > tau_epis (t >= 1 for epis).
    pub alea_trigger_rate: f64,
    pub epis_trigger_rate: f64,
    pub recovery_rate: f64,
    pub dampening_rate: f64,
    /// Pearson r between alea and epis over this cell's steps (t >= 1).
    pub pearson_r: f64,
    pub steps_recorded: usize,
    /// Sums for pooling r over cells: n, sx, sy, sxx, syy, sxy.
    pub moments: [f64; 6],
    /// A coarse 2-D histogram of (alea, epis) on fixed log-spaced bins.
    pub hist2d: Vec<Vec<u32>>,
    /// Cube height per step of the first few episodes.
    pub heights: Vec<Vec<f32>>,
    pub wall_s: f64,
    pub env_steps_per_s: f64,
    pub tau_alea: f32,
    pub tau_epis: f32,
    /// Each episode's result in episode order (`1` success, `0` failure, `x` invalid: a
    /// non-finite state or action, `e` invalid: the cube thrown by the solver); the
    /// methods of one condition ran the same episodes, so their strings pair up
    /// ([`crate::report::paired`]).
    #[serde(default)]
    pub per_episode: String,
    /// Steps (t >= 2) right after the dampening gate switched at t - 1, and the share of them
    /// on which epis exceeded tau_epis; the same for the other steps.
    #[serde(default)]
    pub after_switch_steps: usize,
    #[serde(default)]
    pub epis_rate_after_switch: f64,
    #[serde(default)]
    pub no_switch_steps: usize,
    #[serde(default)]
    pub epis_rate_no_switch: f64,
    /// RMS error against the clean observation over the sensed entries of the raw reading and
    /// of the recovered one (cells whose recovery can fire, on the host's observations).
    #[serde(default)]
    pub raw_rms_error: Option<f64>,
    #[serde(default)]
    pub recovered_rms_error: Option<f64>,
}

/// Histogram bins: log10 from -3 to 2 in 25 bins for both scores.
pub const HIST_BINS: usize = 25;
pub fn hist_bin(v: f32) -> usize {
    let l = (v.max(1e-6) as f64).log10();
    (((l + 3.0) / 5.0 * HIST_BINS as f64).floor().max(0.0) as usize).min(HIST_BINS - 1)
}

#[cfg(test)]
fn moments(x: &[f32], y: &[f32]) -> [f64; 6] {
    let mut m = [0.0; 6];
    for (a, b) in x.iter().zip(y) {
        if !(a.is_finite() && b.is_finite()) {
            continue;
        }
        let (a, b) = (*a as f64, *b as f64);
        m[0] += 1.0;
        m[1] += a;
        m[2] += b;
        m[3] += a * a;
        m[4] += b * b;
        m[5] += a * b;
    }
    m
}

/// Pearson r from pooled moments.
pub fn pearson(m: &[f64; 6]) -> f64 {
    let n = m[0];
    if n < 2.0 {
        return f64::NAN;
    }
    let cov = m[5] / n - (m[1] / n) * (m[2] / n);
    let vx = m[3] / n - (m[1] / n).powi(2);
    let vy = m[4] / n - (m[2] / n).powi(2);
    cov / (vx * vy).sqrt()
}

/// The `floor` variant's epistemic threshold for a method under a condition: tau_epis with the
/// sensor's noise floor over G taken out ([`crate::method::noise_floor`]). The previous used
/// observation counts as recovered (1/n of the variance) where the method can recover with the
/// oracle, as raw otherwise.
fn floor_tau(spec: &crate::model::EngineSpec, cond: &Condition, method: Method, recovery: crate::method::Recovery, tau_epis: f32) -> f32 {
    let sigma = cond.sensor(spec.obs_dim).sigma;
    let g_obs: Vec<usize> = spec.reliable.iter().map(|&g| spec.obs_model.active[g]).collect();
    let prev_share = match (method.gates(0.0, 0.0, 0.0).recover, recovery) {
        (crate::method::GateRule::Never, _) => 1.0,
        (_, crate::method::Recovery::Oracle { samples }) => 1.0 / samples as f32,
        (_, crate::method::Recovery::Filter { .. }) => 1.0,
    };
    crate::method::floor_threshold(tau_epis, crate::method::noise_floor(&sigma, &g_obs, prev_share))
}

/// A cell as a population runs it: its condition and episodes, its gates with their
/// thresholds (the floor variant's own tau_epis) and hysteresis.
fn pop_cell(exp: &Experiment, key: &CellKey, spec: &crate::model::EngineSpec, tau_alea: f32, tau_epis: f32) -> Result<crate::rollout::PopCell> {
    let cond = Condition::parse(&key.condition)?;
    let variant = crate::method::Variant::parse(&key.variant, exp.dwell, exp.release, exp.refractory)?;
    let recovery = crate::method::Recovery::parse(&exp.recovery, exp.recovery_samples, exp.filter_weight)?;
    let tau_epis = if variant.floor { floor_tau(spec, &cond, key.method, recovery, tau_epis) } else { tau_epis };
    let gates = key.method.gates(tau_alea, tau_epis, key.alpha);
    Ok(crate::rollout::PopCell { condition: cond, episodes: exp.episodes, gates: Some((gates, variant.hysteresis)), trajectories: exp.trajectories })
}

impl Cell {
    /// A finished cell from its outcome (with the controllers' record) and its gates' thresholds.
    fn from_outcome(key: &CellKey, o: crate::rollout::Outcome, tau_alea: f32, tau_epis: f32) -> Cell {
        let r = o.record.unwrap_or_default();
        let mo = r.moments();
        let mut hist = vec![vec![0u32; HIST_BINS]; HIST_BINS];
        for (a, e) in r.alea_at_epis.iter().zip(&r.epis) {
            if a.is_finite() && e.is_finite() {
                hist[hist_bin(*e)][hist_bin(*a)] += 1;
            }
        }
        let steps = r.steps.max(1) as f64;
        let errors = r.recovery_errors();
        Cell {
            key: key.clone(),
            episodes: o.episodes,
            successes: o.successes,
            invalid: o.invalid,
            success_rate: o.success_rate,
            ci95: o.ci95,
            alea_trigger_rate: r.alea_fired as f64 / r.alea.len().max(1) as f64,
            epis_trigger_rate: r.epis_fired as f64 / r.epis.len().max(1) as f64,
            recovery_rate: r.recovered as f64 / steps,
            dampening_rate: r.dampened as f64 / steps,
            pearson_r: pearson(&mo),
            steps_recorded: r.steps,
            moments: mo,
            hist2d: hist,
            heights: o.heights,
            wall_s: o.wall_s,
            env_steps_per_s: o.env_steps_per_s,
            tau_alea,
            tau_epis,
            per_episode: o.per_episode,
            after_switch_steps: r.after_switch,
            epis_rate_after_switch: r.after_switch_fired as f64 / r.after_switch.max(1) as f64,
            no_switch_steps: r.no_switch,
            epis_rate_no_switch: r.no_switch_fired as f64 / r.no_switch.max(1) as f64,
            raw_rms_error: errors.map(|e| e.0),
            recovered_rms_error: errors.map(|e| e.1),
        }
    }
}

/// Runs cells of an experiment as one population, `envs` environments at a time in each group
/// (each environment carries its cell's method, alpha, condition and episode), and gives each
/// cell to `on_cell` as its last episode ends. Every episode's numbers are those of a run of its
/// cell alone, whatever `envs` and the other cells.
#[allow(clippy::too_many_arguments)]
pub fn run_cells(
    exp: &Experiment,
    keys: &[CellKey],
    backends: &mut [&mut dyn ScoringBackend],
    physics: &mut [&mut dyn Physics],
    tau_alea: f32,
    tau_epis: f32,
    envs: usize,
    mut on_cell: impl FnMut(usize, Cell) -> Result<()>,
    progress: impl FnMut(usize, usize),
) -> Result<crate::rollout::PopulationTimes> {
    let spec = backends.first().ok_or_else(|| TriageError::Config("no scoring backend".into()))?.spec().clone();
    let cells: Vec<crate::rollout::PopCell> = keys.iter().map(|k| pop_cell(exp, k, &spec, tau_alea, tau_epis)).collect::<Result<_>>()?;
    let recovery = crate::method::Recovery::parse(&exp.recovery, exp.recovery_samples, exp.filter_weight)?;
    let mut ctls: Vec<TriageController<'_>> = backends.iter_mut().map(|b| TriageController::new(&mut **b, crate::method::Gates::vanilla(), recovery)).collect();
    let mut refs: Vec<&mut dyn crate::rollout::Controller> = ctls.iter_mut().map(|c| c as &mut dyn crate::rollout::Controller).collect();
    crate::rollout::run_population(
        physics,
        &mut refs,
        &cells,
        envs,
        exp.steps,
        exp.seed,
        |c, o| {
            let tau_e = cells[c].gates.map_or(tau_epis, |(g, _)| g.tau_epis);
            on_cell(c, Cell::from_outcome(&keys[c], o, tau_alea, tau_e))
        },
        progress,
    )
}

/// Runs one cell, `exp.envs` environments at a time (all its episodes where unset).
pub fn run_cell(
    exp: &Experiment,
    key: &CellKey,
    backends: &mut [&mut dyn ScoringBackend],
    physics: &mut [&mut dyn Physics],
    tau_alea: f32,
    tau_epis: f32,
    progress: impl FnMut(usize, usize),
) -> Result<Cell> {
    let mut out = None;
    let envs = exp.envs.unwrap_or(exp.episodes);
    run_cells(
        exp,
        std::slice::from_ref(key),
        backends,
        physics,
        tau_alea,
        tau_epis,
        envs,
        |_, c| {
            out = Some(c);
            Ok(())
        },
        progress,
    )?;
    out.ok_or_else(|| TriageError::Config("the run ended before its cell".into()))
}

/// The population an experiment steps at once for `cells` cells still to run (per group of
/// `groups`): its `envs`, or every episode of them up to [`MAX_POPULATION`].
pub fn population(exp: &Experiment, cells: usize, groups: usize) -> usize {
    exp.envs.unwrap_or_else(|| (cells * exp.episodes).div_ceil(groups.max(1)).clamp(1, MAX_POPULATION))
}

/// The cells a run of `exp` runs: this shard's, less those finished earlier with `resume`.
pub fn cells_to_run(exp: &Experiment, results: &Path, resume: bool, shard: Option<(usize, usize)>) -> Vec<CellKey> {
    let cdir = results_dir(results, exp).join("cells");
    exp.cells()
        .into_iter()
        .enumerate()
        .filter(|(k, _)| shard.is_none_or(|(i, n)| k % n == i))
        .map(|(_, c)| c)
        .filter(|k| !(resume && cdir.join(k.file_name()).exists()))
        .collect()
}

/// This host's name (Linux: the kernel's), or `unknown`.
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_string()).unwrap_or_else(|_| "unknown".into())
}

/// A results folder held by one run: the lock file `<dir>/.lock` names the holder's pid and
/// host, and goes when the holder does (dropped, or found dead on this host by the next run).
#[derive(Debug)]
pub struct ResultsLock {
    path: PathBuf,
}

impl ResultsLock {
    /// Takes `dir`'s lock, or refuses where another live run holds it.
    pub fn acquire(dir: &Path) -> Result<ResultsLock> {
        std::fs::create_dir_all(dir).map_err(|e| TriageError::Io { path: dir.display().to_string(), reason: e })?;
        let path = dir.join(".lock");
        let me = format!("pid {} host {}\n", std::process::id(), host_name());
        for _ in 0..2 {
            match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(mut f) => {
                    use std::io::Write;
                    f.write_all(me.as_bytes()).map_err(|e| TriageError::Io { path: path.display().to_string(), reason: e })?;
                    return Ok(ResultsLock { path });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let holder = std::fs::read_to_string(&path).unwrap_or_default();
                    let mut words = holder.split_whitespace();
                    let pid = words.nth(1).and_then(|p| p.parse::<u32>().ok());
                    let host = words.nth(1).unwrap_or("unknown").to_string();
                    // a holder on this host whose process is gone left the lock behind
                    let gone = host == host_name() && pid.is_some_and(|p| !Path::new(&format!("/proc/{p}")).exists()) && Path::new("/proc/self").exists();
                    if !gone {
                        return Err(TriageError::Config(format!(
                            "{} is being written by another run ({}, lock file {}); wait for it to finish, use another --results folder, \
                             or remove the lock file if that run is gone",
                            dir.display(),
                            holder.trim(),
                            path.display()
                        )));
                    }
                    eprintln!("evaluate: removing the lock file {} of a run that is gone ({})", path.display(), holder.trim());
                    let _ = std::fs::remove_file(&path);
                }
                Err(e) => return Err(TriageError::Io { path: path.display().to_string(), reason: e }),
            }
        }
        Err(TriageError::Config(format!("could not take the lock file {}; remove it if no run is writing {}", path.display(), dir.display())))
    }
}

impl Drop for ResultsLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// How [`run_experiment`] runs an experiment's cells and where it writes them.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Results root: the cells go to `<root>/<experiment name>/cells/`, the reports beside them.
    pub results: PathBuf,
    /// Keep the finished cells of an earlier run and run only the others.
    pub resume: bool,
    /// Run only shard I of N (cells k with k mod N = I) and write no report.
    pub shard: Option<(usize, usize)>,
    /// The machine's label in the reports.
    pub machine: String,
    /// The process's set-up before the run (bundle, backends, workers), for `timing.json`.
    pub setup: Option<Setup>,
}

/// Where a run's set-up went: when the process began it, and its stages in seconds.
#[derive(Debug, Clone)]
pub struct Setup {
    pub began: std::time::Instant,
    /// The stages as a JSON object (`bundle_s`, `scoring_backends_s`, `workers`: each worker's
    /// [`Worker::startup`](crate::worker::Worker::startup), `total_s`).
    pub stages: serde_json::Value,
}

/// What [`run_experiment`] did: the results folder, the cells it ran (or kept), and whether it
/// wrote the reports (not for a shard).
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub dir: PathBuf,
    pub cells: usize,
    pub wall_s: f64,
    pub reported: bool,
    /// Where the population's time went (None where every cell was finished earlier).
    pub times: Option<crate::rollout::PopulationTimes>,
}

/// Runs an experiment: its cells (this shard's, those not finished earlier with `resume`), each
/// written atomically as it finishes, then the reports over every finished cell. The thresholds
/// follow from the bundle's percentiles and the experiment's multipliers
/// ([`crate::method::thresholds`]); `backends` and `physics` are the groups the episodes are
/// spread over. Progress goes to stderr.
pub fn run_experiment(
    exp: &Experiment,
    thresholds: &crate::calibration::Thresholds,
    backends: &mut [Box<dyn ScoringBackend>],
    physics: &mut [&mut dyn Physics],
    opts: &RunOptions,
) -> Result<RunSummary> {
    let t = thresholds;
    let (tau_alea, tau_epis) = crate::method::thresholds(t.q95_alea, t.q95_epis_runtime, t.q95_epis_offline, exp.m_a, exp.m_e, exp.offline_threshold);
    let scoring = crate::placement::groups_label(backends);
    eprintln!("evaluate: {} on {scoring}; tau_alea {tau_alea:.4}, tau_epis {tau_epis:.5}", exp.name);
    let dir = results_dir(&opts.results, exp);
    let _lock = ResultsLock::acquire(&dir)?;
    let cdir = dir.join("cells");
    std::fs::create_dir_all(&cdir).map_err(|e| TriageError::Io { path: cdir.display().to_string(), reason: e })?;
    let all = cells_to_run(exp, &opts.results, false, opts.shard).len();
    let keys = cells_to_run(exp, &opts.results, opts.resume, opts.shard);
    if keys.len() < all {
        eprintln!("  {} of {all} cells finished earlier, kept", all - keys.len());
    }
    let t0 = std::time::Instant::now();
    let mut times = None;
    if !keys.is_empty() {
        let envs = backends.iter().map(|b| b.capacity()).min().unwrap_or(1).min(population(exp, keys.len(), backends.len()));
        let total = keys.len() * exp.episodes;
        eprintln!("  {} cells, {total} episodes as one population of {envs} environments per group ({} groups)", keys.len(), backends.len());
        let mut brefs: Vec<&mut dyn ScoringBackend> = backends.iter_mut().map(|b| b.as_mut() as &mut dyn ScoringBackend).collect();
        let mut written = 0usize;
        let t = run_cells(
            exp,
            &keys,
            &mut brefs,
            physics,
            tau_alea,
            tau_epis,
            envs,
            |c, cell| {
                let k = &keys[c];
                written += 1;
                crate::report::progress_done(&format!(
                    "  cell {written}/{} {} / {} / {} / alpha {}: success {:.1}%, alea trig {:.1}%, epis trig {:.1}%",
                    keys.len(),
                    k.variant,
                    k.method.key(),
                    k.condition,
                    k.alpha,
                    100.0 * cell.success_rate,
                    100.0 * cell.alea_trigger_rate,
                    100.0 * cell.epis_trigger_rate,
                ));
                let json = serde_json::to_string(&cell).map_err(|e| TriageError::Config(format!("cell {}: {e}", k.file_name())))?;
                write_atomic(&cdir.join(k.file_name()), json.as_bytes())
            },
            |d, n| {
                let secs = t0.elapsed().as_secs_f64().max(1e-9);
                crate::report::progress(&format!("  {d}/{n} episodes, {:.0} env-steps/s", (d * exp.steps) as f64 / secs));
            },
        )?;
        eprintln!(
            "  {total} episodes in {:.1} s: start-up (the first reset and step, MJX's compile) {:.1} s (reset {:.1} s, of it the workers' {:.1} s; the workers' first step {:.1} s), later resets {:.1} s, stepping {:.1} s at {:.0} env-steps/s",
            t.wall_s,
            t.startup_s,
            t.first_reset_s,
            t.first_reset_worker_s,
            t.first_step_worker_s,
            t.reset_s,
            t.stepping_s,
            t.stepping_rate()
        );
        let mut timing = serde_json::json!({
            "what": "the wall time of the run that made this folder's cells (`triage evaluate`), split by stage; setup: before the run; end_to_end_s: from the set-up to the reports written",
            "date": crate::report::utc_date(),
            "machine": opts.machine,
            "scoring": scoring,
            "physics": physics.first().map(|p| p.info().backend.clone()),
            "groups": backends.len(),
            "population_per_group": envs,
            "cells": keys.len(),
            "episodes": total,
            "env_steps": total * exp.steps,
            "wall_s": t.wall_s,
            "startup_s": t.startup_s,
            "startup": {
                "first_reset_s": t.first_reset_s,
                "first_reset_worker_s": t.first_reset_worker_s,
                "first_step_worker_s": t.first_step_worker_s,
            },
            "later_resets_s": t.reset_s,
            "stepping_s": t.stepping_s,
            "stepping_env_steps_per_s": t.stepping_rate(),
            "env_steps_per_s": (total * exp.steps) as f64 / t.wall_s.max(1e-12),
        });
        if let Some(s) = &opts.setup {
            timing["setup"] = s.stages.clone();
        }
        write_timing(&dir, &timing)?;
        times = Some((t, timing));
    }
    let wall_s = t0.elapsed().as_secs_f64();
    if opts.shard.is_some() {
        return Ok(RunSummary { dir, cells: keys.len(), wall_s, reported: false, times: times.map(|t| t.0) });
    }
    let cells = load_cells(&dir, exp);
    let written = std::time::Instant::now();
    let stepped = physics.first().map(|p| format!(", physics {}", p.info().backend)).unwrap_or_default();
    crate::report::write_all(&dir, exp, &cells, &format!("{}, scoring on {scoring}{stepped}", opts.machine))?;
    let reports_s = written.elapsed().as_secs_f64();
    eprintln!("  reports written in {reports_s:.1} s");
    if let Some((_, timing)) = times.as_mut() {
        // written again with the whole process to here: set-up, the run and the reports
        timing["reports_s"] = reports_s.into();
        if let Some(s) = &opts.setup {
            timing["end_to_end_s"] = s.began.elapsed().as_secs_f64().into();
        }
        write_timing(&dir, timing)?;
    }
    Ok(RunSummary { dir, cells: cells.len(), wall_s, reported: true, times: times.map(|t| t.0) })
}

/// Writes a run's `timing.json` into its results folder `dir`.
fn write_timing(dir: &Path, timing: &serde_json::Value) -> Result<()> {
    write_atomic(&dir.join("timing.json"), serde_json::to_string_pretty(timing).unwrap_or_default().as_bytes())
}

/// Writes `value` as JSON to `path` atomically (temp file, then rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| TriageError::Io { path: tmp.display().to_string(), reason: e })?;
    std::fs::rename(&tmp, path).map_err(|e| TriageError::Io { path: path.display().to_string(), reason: e })
}

/// The output folder of an experiment.
pub fn results_dir(root: &Path, exp: &Experiment) -> PathBuf {
    root.join(&exp.name)
}

/// Loads the finished cells of an experiment (for `--resume` and reports).
pub fn load_cells(dir: &Path, exp: &Experiment) -> Vec<Cell> {
    exp.cells()
        .iter()
        .filter_map(|k| std::fs::read(dir.join("cells").join(k.file_name())).ok())
        .filter_map(|b| serde_json::from_slice::<Cell>(&b).ok())
        .collect()
}

/// Copies the cells of shard results (`<root>/<name>/cells/`) into `out` and returns them in
/// the experiment's order; a cell missing from every shard, or present twice with different
/// numbers, is an error that names it.
pub fn merge_shards(exp: &Experiment, roots: &[PathBuf], out: &Path) -> Result<Vec<Cell>> {
    let _lock = ResultsLock::acquire(&results_dir(out, exp))?;
    let odir = results_dir(out, exp).join("cells");
    std::fs::create_dir_all(&odir).map_err(|e| TriageError::Io { path: odir.display().to_string(), reason: e })?;
    let mut cells = Vec::new();
    let mut missing = Vec::new();
    for k in exp.cells() {
        let mut found: Option<(Vec<u8>, Cell)> = None;
        for r in roots {
            let p = results_dir(r, exp).join("cells").join(k.file_name());
            let Ok(bytes) = std::fs::read(&p) else { continue };
            let cell: Cell =
                serde_json::from_slice(&bytes).map_err(|e| TriageError::Config(format!("{}: not a cell file of this version ({e})", p.display())))?;
            if let Some((_, prev)) = &found {
                if prev.successes != cell.successes || prev.moments != cell.moments {
                    return Err(TriageError::Config(format!("cell {} was run by two shards with different results", k.file_name())));
                }
            } else {
                found = Some((bytes, cell));
            }
        }
        match found {
            Some((bytes, cell)) => {
                write_atomic(&odir.join(k.file_name()), &bytes)?;
                cells.push(cell);
            }
            None => missing.push(k.file_name()),
        }
    }
    if !missing.is_empty() {
        return Err(TriageError::Config(format!(
            "{} cells are in none of the shard results: {}; run the missing shards (or `evaluate --resume`)",
            missing.len(),
            missing.join(", ")
        )));
    }
    Ok(cells)
}

#[cfg(test)]
mod tests {

    /// A results folder another live run holds is refused, naming its pid and host; a lock left
    /// by a run that is gone is taken over; the lock goes with its holder.
    #[test]
    fn a_results_folder_is_written_by_one_run_at_a_time() {
        let dir = std::env::temp_dir().join(format!("triage-lock-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let held = ResultsLock::acquire(&dir).unwrap();
        let err = ResultsLock::acquire(&dir).unwrap_err().to_string();
        assert!(err.contains(&format!("pid {} host {}", std::process::id(), host_name())) && err.contains(".lock"), "{err}");
        drop(held);
        assert!(!dir.join(".lock").exists());
        // a holder that is gone: a pid no process has
        std::fs::write(dir.join(".lock"), format!("pid {} host {}\n", u32::MAX - 1, host_name())).unwrap();
        let taken = ResultsLock::acquire(&dir).unwrap();
        assert!(std::fs::read_to_string(dir.join(".lock")).unwrap().contains(&format!("pid {}", std::process::id())));
        drop(taken);
        // a holder on another host is not second-guessed
        std::fs::write(dir.join(".lock"), "pid 1 host elsewhere\n").unwrap();
        assert!(ResultsLock::acquire(&dir).unwrap_err().to_string().contains("pid 1 host elsewhere"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Each bad value of an experiment file is refused before any work, with its key, its value
    /// and the accepted range.
    #[test]
    fn bad_values_name_their_key_value_and_range() {
        let base = "name = \"x\"\nmethods = [\"vanilla\", \"decomposed\"]\nconditions = [\"nominal\", \"sensor\"]\n";
        let ok: Experiment = toml::from_str(base).unwrap();
        ok.validate().unwrap();
        for (extra, want) in [
            ("episodes = 0", "episodes = 0: must be at least 1"),
            ("envs = 0", "envs = 0: must be at least 1"),
            ("recovery_samples = 0", "recovery_samples = 0: must be at least 1"),
            ("steps = 1", "steps = 1: must be at least 2"),
            ("seed = 9007199254740992", "seed = 9007199254740992: must be at most 9007199254740991"),
            ("variants = []", "variants = []: must list at least one"),
            ("variants = [\"paper\", \"paper\"]", "paper is listed twice"),
            ("variants = [\"hysterisis\"]", "unknown variant part 'hysterisis'"),
            ("variants = [\"hysteresis\"]\ndwell = 0", "dwell >= 1"),
            ("calibration = \"aware2\"", "calibration = \"aware2\": must be paper or aware"),
            ("m_a = 0.0", "m_a = 0: must be a finite number above 0"),
            ("m_e = -1.0", "m_e = -1: must be a finite number above 0"),
            ("alphas = [0.3, 1.0]", "alphas = [0.3, 1.0]: 1 is outside [0, 1)"),
            ("alphas = [-0.1]", "-0.1 is outside [0, 1)"),
            ("alphas = []", "alphas = []: must list at least one"),
            ("alphas = [0.3, 0.3]", "0.3 is listed twice"),
        ] {
            let e: Experiment = toml::from_str(&format!("{base}{extra}\n")).unwrap();
            let got = e.validate().unwrap_err().to_string();
            assert!(got.contains(want), "{extra}: {got}");
        }
        for (text, want) in [
            ("methods = []", "methods = []: must list at least one"),
            ("methods = [\"vanilla\", \"vanilla\"]", "vanilla is listed twice"),
            ("conditions = []", "conditions = []: must list at least one"),
            ("conditions = [\"sensor\", \"sensor\"]", "sensor is listed twice"),
            ("conditions = [\"mass-2\"]", "conditions: \"mass-2\""),
        ] {
            let key = text.split(" = ").next().unwrap();
            let body: String = base.lines().filter(|l| !l.starts_with(key)).map(|l| format!("{l}\n")).collect();
            let e: Experiment = toml::from_str(&format!("{body}{text}\n")).unwrap();
            let got = e.validate().unwrap_err().to_string();
            assert!(got.contains(want), "{text}: {got}");
        }
    }

    /// The key listing `--help` prints states the defaults the loader applies.
    #[test]
    fn the_key_listing_states_the_defaults() {
        let minimal = "name = \"x\"\nmethods = [\"vanilla\"]\nconditions = [\"nominal\"]\n";
        let e: Experiment = toml::from_str(minimal).unwrap();
        let value = |key: &str| {
            let line = EXPERIMENT_KEYS.lines().find(|l| l.trim_start().starts_with(&format!("{key} = "))).unwrap_or_else(|| panic!("{key} not listed"));
            line.split_once(" = ").unwrap().1.split_whitespace().next().unwrap().to_string()
        };
        assert_eq!(value("episodes"), e.episodes.to_string());
        assert_eq!((value("envs").as_str(), e.envs), ("all", None));
        assert!(EXPERIMENT_KEYS.contains(&format!("at most {MAX_POPULATION}")));
        assert_eq!(value("steps"), e.steps.to_string());
        assert_eq!(value("seed"), e.seed.to_string());
        assert_eq!(value("alphas"), format!("{:?}", e.alphas));
        assert_eq!(value("m_a").parse::<f32>().unwrap(), e.m_a);
        assert_eq!(value("m_e").parse::<f32>().unwrap(), e.m_e);
        assert_eq!(value("recovery"), format!("{:?}", e.recovery));
        assert_eq!(value("recovery_samples"), e.recovery_samples.to_string());
        assert_eq!(value("filter_weight").parse::<f32>().unwrap(), e.filter_weight);
        assert_eq!(value("offline_threshold"), e.offline_threshold.to_string());
        assert_eq!(value("trajectories"), e.trajectories.to_string());
        assert_eq!(value("variants"), format!("{:?}", e.variants));
        assert_eq!(value("dwell"), e.dwell.to_string());
        assert_eq!(value("release"), e.release.to_string());
        assert_eq!(value("refractory"), e.refractory.to_string());
        assert_eq!(value("calibration"), format!("{:?}", e.calibration));
    }

    use super::*;

    /// Hand-made score sequences through each method's gates (t = 0 has undefined epis).
    #[test]
    fn gate_table_on_hand_made_sequences() {
        let (ta, te) = (2.0, 0.5);
        // (alea, epis): t0 undefined epis; quiet; sensor-like; dynamics-like; both
        let seq = [(1.0, f32::NAN), (1.0, 0.1), (3.0, 0.1), (1.0, 0.9), (3.0, 0.9), (3.0, f32::NAN)];
        let expect: [(Method, [(bool, bool); 6]); 5] = [
            (Method::Vanilla, [(false, false); 6]),
            (Method::RecoveryOnly, [(true, false); 6]),
            (Method::DampenOnly, [(false, true); 6]),
            (Method::TotalU, [(false, false), (false, false), (true, true), (true, true), (true, true), (true, true)]),
            (Method::Decomposed, [(false, false), (false, false), (true, false), (false, true), (true, true), (true, false)]),
        ];
        for (m, want) in expect {
            let g = m.gates(ta, te, 0.3);
            for (i, ((a, e), (r, d))) in seq.iter().zip(want).enumerate() {
                assert_eq!(g.recover.fires(*a, *e, ta, te), r, "{m:?} recover at {i}");
                assert_eq!(g.dampen.fires(*a, *e, ta, te), d, "{m:?} dampen at {i}");
            }
        }
    }

    #[test]
    fn pooled_pearson_matches_direct() {
        let x: Vec<f32> = (0..100).map(|i| i as f32).collect();
        let y: Vec<f32> = x.iter().map(|v| 2.0 * v + ((v * 7.0) % 5.0)).collect();
        let all = pearson(&moments(&x, &y));
        let (a, b) = (moments(&x[..40], &y[..40]), moments(&x[40..], &y[40..]));
        let mut m = [0.0; 6];
        for i in 0..6 {
            m[i] = a[i] + b[i];
        }
        assert!((pearson(&m) - all).abs() < 1e-12);
        assert!(all > 0.99 && all < 1.0);
    }

    #[test]
    fn experiment_files_parse_and_bad_ones_are_refused() {
        for f in ["table1", "shifts", "alpha"] {
            let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("experiments/{f}.toml"));
            let e = Experiment::load(&p).unwrap();
            assert_eq!(e.episodes, 1000);
        }
        let bad = |t: &str| toml::from_str::<Experiment>(t).map_err(|e| e.to_string()).and_then(|e| e.validate().map_err(|e| e.to_string()));
        assert!(bad("name='x'\nmethods=['vanilla']\nconditions=['nominal']\nepisodes=0").is_err());
        assert!(bad("name='x'\nmethods=['nope']\nconditions=['nominal']").is_err());
        assert!(bad("name='x'\nmethods=['vanilla']\nconditions=['weird']").is_err());
        assert!(bad("name='x'\nmethods=['vanilla']\nconditions=['nominal']\nrecovery='magic'").is_err());
        let typo = bad("name='x'\nmethods=['vanilla']\nconditions=['nominal']\ntypo=1").unwrap_err();
        assert!(typo.contains("typo") && typo.contains("recovery_samples"), "the accepted keys are listed: {typo}");
        let escaped = bad("name='../escaped'\nmethods=['vanilla']\nconditions=['nominal']").unwrap_err();
        assert!(escaped.contains("plain name"), "{escaped}");
        assert!(bad("name='x'\nmethods=['vanilla']\nconditions=['nominal']").is_ok());
    }
}
