//! The sensor model: Gaussian noise on chosen observation dims, and the other corruptions of the
//! perturbation suite (occlusion, dropout, blur, bias, salt-and-pepper: `crate::perturb`), with
//! seeded RNG streams per environment so that results do not depend on how environments are
//! batched, and so that every method of an experiment sees the same noise (common random
//! numbers: a paired design).

use crate::error::{Result, TriageError};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Factors on the task's sensor sigmas per group of observation entries.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorGroups {
    /// The 7 arm joints' positions and velocities.
    pub arm: f32,
    /// The 2 fingers' positions and velocities.
    pub fingers: f32,
    /// The cube's position.
    pub cube: f32,
}

impl SensorGroups {
    /// Every group at `k`.
    pub fn all(k: f32) -> Self {
        SensorGroups { arm: k, fingers: k, cube: k }
    }

    pub fn is_clean(&self) -> bool {
        self.arm == 0.0 && self.fingers == 0.0 && self.cube == 0.0
    }
}

/// The sensor's corruptions besides Gaussian noise (`crate::perturb` defines each); zero: none.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Corruption {
    /// Share of steps each group of entries is occluded (reads its last value before).
    pub occlusion: f32,
    /// Probability an entry reads zero at a step.
    pub dropout: f32,
    /// Steps of the moving average (0 or 1: none).
    pub blur: u32,
    /// The sd of each entry's per-episode offset, in task sigmas.
    pub bias: f32,
    /// Probability an entry reads an end of its range at a step.
    pub saltpepper: f32,
}

impl Corruption {
    pub fn is_none(&self) -> bool {
        self.occlusion == 0.0 && self.dropout == 0.0 && self.blur <= 1 && self.bias == 0.0 && self.saltpepper == 0.0
    }
}

/// The task's sensed entries (the 36-dim layout): the 9 joint positions, the 9 joint
/// velocities and the cube's position; the target command and the previous action are the
/// controller's own.
pub const SENSED: std::ops::Range<usize> = 0..21;

/// The group of a sensed entry for occlusion: 0 the arm's joints (positions and velocities),
/// 1 the fingers', 2 the cube's position.
pub fn sensor_group(dim: usize) -> Option<usize> {
    match dim {
        0..=6 | 9..=15 => Some(0),
        7..=8 | 16..=17 => Some(1),
        18..=20 => Some(2),
        _ => None,
    }
}

/// The Panda's joint limits (rad; the fingers' travel in m) and the default pose the
/// observation's joint positions are measured from (the worker's `Q_DEFAULT`).
const JOINT_LIMITS: [(f32, f32); 9] = [
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
    (0.0, 0.04),
    (0.0, 0.04),
];
const Q_DEFAULT: [f32; 9] = [0.0, -0.569, 0.0, -2.810, 0.0, 3.037, 0.741, 0.04, 0.04];
/// The Panda's joint velocity limits (rad/s; the fingers' m/s).
const VELOCITY_LIMITS: [f32; 9] = [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61, 0.05, 0.05];
/// The cube tracker's volume in the base frame (m): x, y, z.
const TRACKED: [(f32, f32); 3] = [(0.2, 0.8), (-0.5, 0.5), (0.0, 0.6)];

/// A sensed entry's measurement range (salt-and-pepper's two ends): the joint encoders' travel
/// less the default pose, the velocity sensors' limits, the cube tracker's volume.
pub fn measurement_range(dim: usize) -> (f32, f32) {
    match dim {
        0..=8 => (JOINT_LIMITS[dim].0 - Q_DEFAULT[dim], JOINT_LIMITS[dim].1 - Q_DEFAULT[dim]),
        9..=17 => (-VELOCITY_LIMITS[dim - 9], VELOCITY_LIMITS[dim - 9]),
        18..=20 => TRACKED[dim - 18],
        _ => (0.0, 0.0),
    }
}

/// Per-dimension noise standard deviations of the sensor model, and its other corruptions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SensorModel {
    /// sigma per observation dim (0 = clean).
    pub sigma: Vec<f32>,
    #[serde(default)]
    pub corruption: Corruption,
}

impl SensorModel {
    /// The task's sensor perturbation: joint positions 0.05, joint velocities 0.1, cube
    /// position 0.05, everything else clean (36-dim layout).
    pub fn lift_task(scale: f32) -> Self {
        Self::lift_task_groups(SensorGroups::all(scale))
    }

    /// The task's sensor perturbation with each group's sigmas scaled by its own factor.
    pub fn lift_task_groups(g: SensorGroups) -> Self {
        let mut sigma = vec![0.0; 36];
        let mut set = |range: std::ops::Range<usize>, value: f32| sigma[range].iter_mut().for_each(|s| *s = value);
        set(0..7, 0.05 * g.arm); // arm joint positions
        set(7..9, 0.05 * g.fingers); // finger positions
        set(9..16, 0.1 * g.arm); // arm joint velocities
        set(16..18, 0.1 * g.fingers); // finger velocities
        set(18..21, 0.05 * g.cube); // cube position
        SensorModel { sigma, corruption: Corruption::default() }
    }

    /// No noise at all.
    pub fn clean(dim: usize) -> Self {
        SensorModel { sigma: vec![0.0; dim], corruption: Corruption::default() }
    }

    pub fn is_clean(&self) -> bool {
        self.sigma.iter().all(|s| *s == 0.0) && self.corruption.is_none()
    }
}

/// Which draws one use of the sensor model takes from every environment's stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Draw {
    /// One standard normal per noisy dim ([`SensorNoise::corrupt`]).
    Corrupt,
    /// `k` standard normals per noisy dim, summed ([`SensorNoise::recover`]).
    Recover(usize),
}

impl Draw {
    /// Standard normals summed per noisy dim.
    fn samples(self) -> usize {
        match self {
            Draw::Corrupt => 1,
            Draw::Recover(k) => k,
        }
    }
}

/// Two RNG streams per environment: one for the corruption, one for the recovery's samples.
/// The corruption of step t is the t-th draw of its stream whatever the method, so every
/// method of a condition sees the same raw observations of the same episode (the recovery
/// draws, which only some methods take, come from the other stream). Draws depend only on the
/// stream, never on the observation, so they can be taken ahead of time
/// ([`SensorNoise::draw_ahead`]), while the physics of the step that will use them runs, with
/// the same bits as drawing them on use. Each environment has its own model (a population's
/// environments run several conditions), and draws one value per noisy dim of it.
pub struct SensorNoise {
    /// The models of the environments, each with its noisy dims (sigma > 0).
    models: Vec<(SensorModel, Vec<usize>)>,
    /// Per environment, the index of its model.
    row_model: Vec<u32>,
    corrupt: Vec<rand::rngs::StdRng>,
    recover: Vec<rand::rngs::StdRng>,
    /// Values per environment in a draw: the most noisy dims of any model.
    width: usize,
    /// Draws taken ahead, oldest first: per environment, `width` values (its noisy dims first).
    ahead: std::collections::VecDeque<(Draw, Vec<f32>)>,
    spare: Vec<Vec<f32>>,
    /// Per environment, its corruptions' state (empty where no model has any).
    state: Vec<RowState>,
    /// The true values of the step, blurred where a model blurs.
    blurred: Vec<f32>,
}

/// One environment's corruptions in flight: their own event stream (the uniforms that decide
/// occlusions, dropouts and salt-and-pepper readings, a fixed number a step), its episode's
/// bias, the blur's last true values, which groups are occluded and what they last read.
#[derive(Debug, Clone, Default)]
struct RowState {
    events: Option<rand::rngs::StdRng>,
    bias: Vec<f32>,
    history: std::collections::VecDeque<Vec<f32>>,
    occluded: [bool; 3],
    stale: Vec<f32>,
    steps: usize,
}

/// An occlusion goes on for another step with this probability: stretches of 5 steps on average.
pub const OCCLUSION_STAYS: f32 = 0.8;

/// One environment of a [`SensorNoise`]: its model, its stream seed ([`stream_seed`]) and its
/// episode's index.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NoiseRow {
    pub model: usize,
    pub seed: u64,
    pub episode: u64,
}

/// An environment's stream: a function of (seed, episode) and the stream's salt only.
fn stream(seed: u64, salt: u64, episode: u64) -> rand::rngs::StdRng {
    rand::rngs::StdRng::seed_from_u64((seed ^ salt).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ episode.wrapping_mul(0xD1B5_4A32_D192_ED03))
}

impl SensorNoise {
    /// Streams for `n` environments of one model; environment i's streams depend only on
    /// (seed, first + i): `first + i` is the episode's index in its condition, `seed` the run's
    /// seed mixed with the condition ([`stream_seed`]).
    pub fn new(model: SensorModel, seed: u64, first: u64, n: usize) -> Self {
        let rows: Vec<NoiseRow> = (0..n as u64).map(|i| NoiseRow { model: 0, seed, episode: first + i }).collect();
        Self::rows(vec![model], &rows).expect("one model, every row on it")
    }

    /// Streams for environments of several models (a population): row i draws as
    /// `SensorNoise::new(models[rows[i].model], rows[i].seed, rows[i].episode, 1)` would.
    pub fn rows(models: Vec<SensorModel>, rows: &[NoiseRow]) -> Result<Self> {
        let dims: Vec<usize> = models.iter().map(|m| m.sigma.len()).collect();
        if dims.windows(2).any(|w| w[0] != w[1]) || rows.iter().any(|r| r.model >= models.len()) {
            return Err(TriageError::Shape(format!("sensor models of {dims:?} dims for rows of models up to {}", models.len())));
        }
        let models: Vec<(SensorModel, Vec<usize>)> = models
            .into_iter()
            .map(|m| {
                let noisy = (0..m.sigma.len()).filter(|&j| m.sigma[j] > 0.0).collect();
                (m, noisy)
            })
            .collect();
        let width = models.iter().map(|(_, n)| n.len()).max().unwrap_or(0);
        let task = SensorModel::lift_task(1.0).sigma;
        let state = if models.iter().all(|(m, _)| m.corruption.is_none()) {
            vec![]
        } else {
            rows.iter()
                .map(|r| {
                    let c = models[r.model].0.corruption;
                    if c.is_none() {
                        return RowState::default();
                    }
                    let mut bias_rng = stream(r.seed, BIAS_SALT, r.episode);
                    let bias = if c.bias > 0.0 {
                        SENSED
                            .map(|j| {
                                let z: f32 = StandardNormal.sample(&mut bias_rng);
                                c.bias * task[j] * z
                            })
                            .collect()
                    } else {
                        vec![]
                    };
                    RowState { events: Some(stream(r.seed, EVENT_SALT, r.episode)), bias, stale: vec![0.0; SENSED.len()], ..Default::default() }
                })
                .collect()
        };
        Ok(SensorNoise {
            models,
            row_model: rows.iter().map(|r| r.model as u32).collect(),
            corrupt: rows.iter().map(|r| stream(r.seed, 0, r.episode)).collect(),
            recover: rows.iter().map(|r| stream(r.seed, RECOVER_SALT, r.episode)).collect(),
            width,
            ahead: Default::default(),
            spare: vec![],
            state,
            blurred: vec![],
        })
    }

    /// Whether some environment's sensor does more than add Gaussian noise (its observation
    /// then needs the host: the device transport adds offsets only).
    pub fn corrupts(&self) -> bool {
        !self.state.is_empty()
    }

    /// Environments served.
    pub fn len(&self) -> usize {
        self.corrupt.len()
    }

    pub fn is_empty(&self) -> bool {
        self.corrupt.is_empty()
    }

    /// The model of environment i.
    pub fn model(&self, i: usize) -> &SensorModel {
        &self.models[self.row_model[i] as usize].0
    }

    fn dim(&self) -> usize {
        self.models.first().map_or(0, |(m, _)| m.sigma.len())
    }

    /// Takes the draws of the next uses, in order, from every stream now, on every core; the
    /// next calls of [`corrupt`](Self::corrupt) and [`recover`](Self::recover) use them. A
    /// call that does not match the plan is an error (the streams have moved on).
    pub fn draw_ahead(&mut self, plan: &[Draw]) {
        for &d in plan {
            if d == Draw::Recover(0) || self.width == 0 {
                continue;
            }
            let vals = self.draw(d);
            self.ahead.push_back((d, vals));
        }
    }

    /// Draws taken ahead and not yet used.
    pub fn pending(&self) -> usize {
        self.ahead.len()
    }

    fn draw(&mut self, d: Draw) -> Vec<f32> {
        let m = self.width;
        let mut vals = self.spare.pop().unwrap_or_default();
        vals.resize(self.corrupt.len() * m, 0.0);
        let k = d.samples();
        let rngs = match d {
            Draw::Corrupt => &mut self.corrupt,
            Draw::Recover(_) => &mut self.recover,
        };
        let (models, row_model) = (&self.models, &self.row_model);
        rows_in_parallel(&mut vals, m, rngs, |i, row, rng| {
            let count = models[row_model[i] as usize].1.len();
            for v in row[..count].iter_mut() {
                let mut acc: f32 = StandardNormal.sample(rng);
                for _ in 1..k {
                    let z: f32 = StandardNormal.sample(rng);
                    acc += z;
                }
                *v = acc;
            }
        });
        vals
    }

    /// The draws for `d`: taken ahead, or now.
    fn take(&mut self, d: Draw) -> Result<Vec<f32>> {
        match self.ahead.pop_front() {
            None => Ok(self.draw(d)),
            Some((want, vals)) if want == d => Ok(vals),
            Some((want, _)) => Err(TriageError::Config(format!(
                "sensor noise was drawn ahead for {want:?} but {d:?} was asked: the controller's draw plan does not match its calls"
            ))),
        }
    }

    /// `out = clean + scale * draws` on the noisy dims, where the draws are sums of `k` normals.
    fn apply(&mut self, d: Draw, clean: &[f32], out: &mut [f32]) -> Result<()> {
        out.copy_from_slice(clean);
        self.add_draws(d, clean.len(), out)
    }

    /// Adds draw `d`'s `sigma * sum / k` to the noisy dims of `out`, rows of the model's dims
    /// for every stream (`len` values): what `apply` adds to the clean observation.
    fn add_draws(&mut self, d: Draw, len: usize, out: &mut [f32]) -> Result<()> {
        let k = d.samples();
        let dim = self.dim();
        if len != self.corrupt.len() * dim || out.len() != len {
            return Err(TriageError::Shape(format!("sensor model for {} environments of {dim} dims got {len} values", self.corrupt.len())));
        }
        if self.width == 0 || k == 0 {
            return Ok(());
        }
        let vals = self.take(d)?;
        // with k = 1 the factor is exactly 1.0, so corrupt's `s * z` keeps its bits
        let inv = 1.0 / k as f32;
        let m = self.width;
        for (i, (row, z)) in out.chunks_exact_mut(dim).zip(vals.chunks_exact(m)).enumerate() {
            let (model, noisy) = &self.models[self.row_model[i] as usize];
            for (&j, &acc) in noisy.iter().zip(z) {
                row[j] += model.sigma[j] * acc * inv;
            }
        }
        self.spare.push(vals);
        Ok(())
    }

    /// The offsets that [`corrupt`](Self::corrupt) (`recover_samples` None) or
    /// [`recover`](Self::recover) would add to a clean observation, `n x dim` (zeros on the clean
    /// dims): for adding on the device, where the observation is (the same draws, and the same
    /// bits once added: one f32 addition either way).
    pub fn offsets(&mut self, recover_samples: Option<usize>, out: &mut Vec<f32>) -> Result<()> {
        if self.corrupts() {
            return Err(TriageError::Config("occlusion, dropout, blur, bias and salt-and-pepper need the observation on the host: use --transport shm".into()));
        }
        let len = self.corrupt.len() * self.dim();
        out.clear();
        out.resize(len, 0.0);
        self.add_draws(recover_samples.map_or(Draw::Corrupt, Draw::Recover), len, out)
    }

    /// The sensor's reading of `clean`, row by row: blurred, plus the Gaussian noise, plus the
    /// episode's bias, then occluded groups, dropped entries and salt-and-pepper readings (each
    /// as its model has it; `crate::perturb` defines them).
    pub fn corrupt(&mut self, clean: &[f32], out: &mut [f32]) -> Result<()> {
        if !self.corrupts() {
            return self.apply(Draw::Corrupt, clean, out);
        }
        let dim = self.dim();
        if clean.len() != self.corrupt.len() * dim {
            return Err(TriageError::Shape(format!("sensor model for {} environments of {dim} dims got {} values", self.corrupt.len(), clean.len())));
        }
        // the blur: the mean of each sensed entry's last k true values
        let mut blurred = std::mem::take(&mut self.blurred);
        blurred.clear();
        blurred.extend_from_slice(clean);
        for (i, st) in self.state.iter_mut().enumerate() {
            let k = self.models[self.row_model[i] as usize].0.corruption.blur as usize;
            if k <= 1 {
                continue;
            }
            let row = &mut blurred[i * dim..(i + 1) * dim];
            if st.history.len() == k {
                st.history.pop_front();
            }
            st.history.push_back(row[SENSED].to_vec());
            let n = st.history.len() as f32;
            for (j, v) in row[SENSED].iter_mut().enumerate() {
                *v = st.history.iter().map(|h| h[j]).sum::<f32>() / n;
            }
        }
        let res = self.apply(Draw::Corrupt, &blurred, out);
        self.blurred = blurred;
        res?;
        for (i, st) in self.state.iter_mut().enumerate() {
            let Some(events) = st.events.as_mut() else { continue };
            let c = self.models[self.row_model[i] as usize].0.corruption;
            let row = &mut out[i * dim..(i + 1) * dim];
            for (v, b) in row[SENSED].iter_mut().zip(&st.bias) {
                *v += b;
            }
            if c.occlusion > 0.0 {
                let start = c.occlusion * (1.0 - OCCLUSION_STAYS) / (1.0 - c.occlusion);
                for g in 0..3 {
                    let u: f32 = rand::Rng::gen(events);
                    st.occluded[g] = if st.steps == 0 {
                        u < c.occlusion
                    } else if st.occluded[g] {
                        u < OCCLUSION_STAYS
                    } else {
                        u < start
                    };
                }
                for j in SENSED {
                    let g = sensor_group(j).expect("a sensed entry has a group");
                    if st.occluded[g] {
                        row[j] = st.stale[j];
                    } else {
                        st.stale[j] = row[j];
                    }
                }
            }
            if c.dropout > 0.0 {
                for v in row[SENSED].iter_mut() {
                    let u: f32 = rand::Rng::gen(events);
                    if u < c.dropout {
                        *v = 0.0;
                    }
                }
            }
            if c.saltpepper > 0.0 {
                for j in SENSED {
                    let (u, end): (f32, f32) = (rand::Rng::gen(events), rand::Rng::gen(events));
                    if u < c.saltpepper {
                        let (lo, hi) = measurement_range(j);
                        row[j] = if end < 0.5 { lo } else { hi };
                    }
                }
            }
            st.steps += 1;
        }
        Ok(())
    }

    /// Oracle recovery: the mean of `k` fresh sensor samples of the clean observation.
    pub fn recover(&mut self, clean: &[f32], k: usize, out: &mut [f32]) -> Result<()> {
        self.apply(Draw::Recover(k), clean, out)
    }
}

/// Mixed into the seed of the recovery's streams, so that they never coincide with the
/// corruption's.
const RECOVER_SALT: u64 = 0x5245_434F_5645_5259;
/// Mixed into the seeds of the corruptions' event streams and of the episodes' biases.
const EVENT_SALT: u64 = 0x4556_454E_5453_2121;
const BIAS_SALT: u64 = 0x4249_4153_4249_4153;

/// The run's seed mixed with a condition's name (FNV-1a), so that two conditions draw
/// different noise while every method of one condition draws the same.
pub fn stream_seed(seed: u64, condition: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in condition.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    seed ^ h
}

/// Fewer rows than this per thread are not worth a thread.
const MIN_ROWS_PER_THREAD: usize = 512;

/// Runs `f(i, row, stream)` on each row i of `out` (rows of `d`) with that row's environment
/// stream, in row blocks on every core the process may use. Each row only touches its own
/// stream, so the result is the same bits whatever the number of threads.
fn rows_in_parallel<F>(out: &mut [f32], d: usize, rngs: &mut [rand::rngs::StdRng], f: F)
where
    F: Fn(usize, &mut [f32], &mut rand::rngs::StdRng) + Sync,
{
    let n = rngs.len().min(out.len() / d.max(1));
    let cores = std::thread::available_parallelism().map(|c| c.get()).unwrap_or(1);
    let threads = cores.min(n.div_ceil(MIN_ROWS_PER_THREAD)).max(1);
    let run = |first: usize, rows: &mut [f32], streams: &mut [rand::rngs::StdRng]| {
        for (k, (row, rng)) in rows.chunks_exact_mut(d).zip(streams.iter_mut()).enumerate() {
            f(first + k, row, rng);
        }
    };
    if threads == 1 {
        run(0, &mut out[..n * d], &mut rngs[..n]);
        return;
    }
    let block = n.div_ceil(threads);
    std::thread::scope(|sc| {
        for (b, (rows, streams)) in out[..n * d].chunks_mut(block * d).zip(rngs[..n].chunks_mut(block)).enumerate() {
            let run = &run;
            sc.spawn(move || run(b * block, rows, streams));
        }
    });
}

/// Wilson score interval for `k` successes in `n` trials at 95%.
pub fn wilson95(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959963984540054f64;
    let n = n as f64;
    let p = k as f64 / n;
    let den = 1.0 + z * z / n;
    let c = (p + z * z / (2.0 * n)) / den;
    let h = z * ((p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt()) / den;
    ((c - h).max(0.0), (c + h).min(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_known_values() {
        // 95 of 100: (0.8882, 0.9785) by the closed form.
        let (lo, hi) = wilson95(95, 100);
        assert!((lo - 0.8882).abs() < 1e-3 && (hi - 0.9785).abs() < 1e-3, "{lo} {hi}");
        let (lo, hi) = wilson95(0, 10);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-3);
    }

    #[test]
    fn noise_has_the_model_sigma_and_recovery_divides_variance_by_k() {
        let m = SensorModel::lift_task(1.0);
        let n = 4000;
        let clean: Vec<f32> = (0..n * 36).map(|i| (i % 7) as f32 * 0.1).collect();
        let mut noise = SensorNoise::new(m.clone(), 5, 0, n);
        let mut raw = vec![0.0; n * 36];
        let mut rec = vec![0.0; n * 36];
        noise.corrupt(&clean, &mut raw).unwrap();
        noise.recover(&clean, 5, &mut rec).unwrap();
        for j in [0usize, 12, 19, 30] {
            let var = |x: &[f32]| (0..n).map(|i| ((x[i * 36 + j] - clean[i * 36 + j]) as f64).powi(2)).sum::<f64>() / n as f64;
            let s2 = (m.sigma[j] as f64).powi(2);
            let (vr, vc) = (var(&raw), var(&rec));
            if s2 == 0.0 {
                assert_eq!(vr, 0.0);
                assert_eq!(vc, 0.0);
            } else {
                // var estimate of n samples: relative sd sqrt(2/n) ~ 2.2%; allow 5 sd
                assert!((vr / s2 - 1.0).abs() < 0.12, "dim {j}: {vr} vs {s2}");
                assert!((vc * 5.0 / s2 - 1.0).abs() < 0.12, "dim {j}: recovered {vc} vs {}", s2 / 5.0);
            }
        }
    }

    #[test]
    fn threaded_rows_give_the_serial_bits() {
        // 5000 rows run in several blocks (where there are cores); the serial reference draws
        // each row's stream one environment at a time
        let m = SensorModel::lift_task(1.0);
        let n = 5000;
        let clean: Vec<f32> = (0..n * 36).map(|i| (i % 11) as f32 * 0.05).collect();
        let (mut raw, mut rec) = (vec![0.0; n * 36], vec![0.0; n * 36]);
        let mut noise = SensorNoise::new(m.clone(), 21, 3, n);
        noise.corrupt(&clean, &mut raw).unwrap();
        noise.recover(&clean, 4, &mut rec).unwrap();
        for i in [0usize, 1, 777, 2500, 4999] {
            let mut one = SensorNoise::new(m.clone(), 21, 3 + i as u64, 1);
            let (mut r1, mut c1) = (vec![0.0; 36], vec![0.0; 36]);
            one.corrupt(&clean[i * 36..(i + 1) * 36], &mut r1).unwrap();
            one.recover(&clean[i * 36..(i + 1) * 36], 4, &mut c1).unwrap();
            assert_eq!(&raw[i * 36..(i + 1) * 36], &r1[..], "row {i}");
            assert_eq!(&rec[i * 36..(i + 1) * 36], &c1[..], "row {i}");
        }
    }

    #[test]
    fn draws_taken_ahead_give_the_bits_of_draws_on_use() {
        let m = SensorModel::lift_task(1.0);
        let n = 1500;
        let mut rng = rand::rngs::StdRng::seed_from_u64(77);
        let steps: Vec<Vec<f32>> = (0..3).map(|_| (0..n * 36).map(|_| rand::Rng::gen_range(&mut rng, -1.0f32..1.0)).collect()).collect();
        let run = |ahead: bool| {
            let mut noise = SensorNoise::new(m.clone(), 4, 100, n);
            let mut outs = vec![];
            for clean in &steps {
                if ahead {
                    noise.draw_ahead(&[Draw::Corrupt, Draw::Recover(3)]);
                    assert_eq!(noise.pending(), 2);
                }
                let (mut raw, mut rec) = (vec![0.0; n * 36], vec![0.0; n * 36]);
                noise.corrupt(clean, &mut raw).unwrap();
                noise.recover(clean, 3, &mut rec).unwrap();
                outs.push((raw, rec));
            }
            outs
        };
        let (now, early) = (run(false), run(true));
        assert!(now[0].0 != now[1].0, "fresh draws each step");
        for (a, b) in now.iter().zip(&early) {
            assert_eq!(a.0, b.0);
            assert_eq!(a.1, b.1);
        }
        // a call that does not follow the plan is an error, not other noise
        let mut noise = SensorNoise::new(m, 4, 100, n);
        noise.draw_ahead(&[Draw::Recover(3)]);
        let mut raw = vec![0.0; n * 36];
        let err = noise.corrupt(&steps[0], &mut raw).unwrap_err().to_string();
        assert!(err.contains("drawn ahead"), "{err}");
        assert!(noise.corrupt(&steps[0][..36], &mut raw[..36]).is_err(), "wrong row count");
    }

    #[test]
    fn the_corruption_does_not_depend_on_the_recovery_draws() {
        // a method that recovers (corrupt, then recover, each step) and one that does not
        // (corrupt only) see the same raw observations at every step: the paired design
        let m = SensorModel::lift_task(1.0);
        let n = 64;
        let clean: Vec<f32> = (0..n * 36).map(|i| (i % 13) as f32 * 0.02).collect();
        let mut with = SensorNoise::new(m.clone(), stream_seed(3, "sensor"), 40, n);
        let mut without = SensorNoise::new(m.clone(), stream_seed(3, "sensor"), 40, n);
        let (mut a, mut b, mut rec) = (vec![0.0; n * 36], vec![0.0; n * 36], vec![0.0; n * 36]);
        for _ in 0..4 {
            with.corrupt(&clean, &mut a).unwrap();
            with.recover(&clean, 5, &mut rec).unwrap();
            without.corrupt(&clean, &mut b).unwrap();
            assert_eq!(a, b);
            assert_ne!(a, rec);
        }
        // another condition draws other noise
        let mut other = SensorNoise::new(m, stream_seed(3, "compound"), 40, n);
        other.corrupt(&clean, &mut b).unwrap();
        assert_ne!(a, b);
    }

    /// A population's rows of several models draw, row by row, what a one-model stream of
    /// their own would.
    #[test]
    fn rows_of_several_models_draw_as_their_own_streams() {
        use rand::Rng;
        let mut rng = rand::rngs::StdRng::seed_from_u64(rand::random());
        let models =
            vec![SensorModel::lift_task(1.0), SensorModel::clean(36), SensorModel::lift_task_groups(SensorGroups { arm: 0.0, fingers: 0.0, cube: 2.0 })];
        let n = 1200;
        let rows: Vec<NoiseRow> = (0..n).map(|_| NoiseRow { model: rng.gen_range(0..3), seed: rng.gen_range(0..4), episode: rng.gen_range(0..5000) }).collect();
        let clean: Vec<f32> = (0..n * 36).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
        let mut all = SensorNoise::rows(models.clone(), &rows).unwrap();
        let (mut raw, mut rec) = (vec![0.0; n * 36], vec![0.0; n * 36]);
        for _ in 0..2 {
            all.draw_ahead(&[Draw::Corrupt]);
            all.corrupt(&clean, &mut raw).unwrap();
            all.recover(&clean, 3, &mut rec).unwrap();
        }
        for (i, r) in rows.iter().enumerate().step_by(37) {
            let mut one = SensorNoise::new(models[r.model].clone(), r.seed, r.episode, 1);
            let (mut r1, mut c1) = (vec![0.0; 36], vec![0.0; 36]);
            for _ in 0..2 {
                one.corrupt(&clean[i * 36..(i + 1) * 36], &mut r1).unwrap();
                one.recover(&clean[i * 36..(i + 1) * 36], 3, &mut c1).unwrap();
            }
            assert_eq!(&raw[i * 36..(i + 1) * 36], &r1[..], "row {i}");
            assert_eq!(&rec[i * 36..(i + 1) * 36], &c1[..], "row {i}");
        }
        assert!(SensorNoise::rows(models, &[NoiseRow { model: 3, seed: 0, episode: 0 }]).is_err());
    }

    /// A model with only `c` of the corruptions, and the clean observations of `n` rows over
    /// `steps` steps: smooth and never zero, so that a corrupted reading can be told from them.
    fn corrupted(c: Corruption, n: usize, steps: usize) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
        let model = SensorModel { corruption: c, ..SensorModel::clean(36) };
        let mut noise = SensorNoise::new(model, rand::random(), 0, n);
        let mut cleans = vec![];
        let mut raws = vec![];
        for t in 0..steps {
            let clean: Vec<f32> = (0..n * 36).map(|i| 0.1 + 0.01 * ((i % 36) as f32) + 0.001 * (t as f32) + 1e-4 * ((i / 36) as f32)).collect();
            let mut raw = vec![0.0; n * 36];
            noise.corrupt(&clean, &mut raw).unwrap();
            cleans.push(clean);
            raws.push(raw);
        }
        (cleans, raws)
    }

    /// Whether k of n lies within five standard deviations of a binomial(n, p)'s mean: a
    /// correct rate fails it about once in 1.7 million checks (at 3.3 standard deviations,
    /// once in 1000, and the suite makes several such checks a run).
    fn within_binomial(k: usize, n: usize, p: f64) -> bool {
        let (mean, sd) = (n as f64 * p, (n as f64 * p * (1.0 - p)).sqrt());
        (k as f64 - mean).abs() <= 5.0 * sd
    }

    #[test]
    fn occlusion_covers_its_share_of_steps_in_stretches_and_reads_the_stale_value() {
        let (n, p) = (3000, 0.3);
        let (cleans, raws) = corrupted(Corruption { occlusion: p as f32, ..Default::default() }, n, 40);
        // an occluded group reads what it read at its last visible step (zero before any);
        // occlusion is told by a reading that is not the step's clean value
        let occluded = |t: usize, i: usize, g: usize| {
            let j = [0, 7, 18][g];
            raws[t][i * 36 + j] != cleans[t][i * 36 + j]
        };
        // at any one step each group of each environment is occluded with probability p
        for t in [0, 20, 39] {
            let k = (0..n).map(|i| (0..3).filter(|&g| occluded(t, i, g)).count()).sum::<usize>();
            assert!(within_binomial(k, 3 * n, p), "step {t}: {k} of {}", 3 * n);
        }
        // stretches last 1 / (1 - 0.8) = 5 steps on average; the entries outside the groups are clean
        let (mut stretches, mut steps) = (0usize, 0usize);
        for i in 0..n {
            for t in 1..40 {
                if occluded(t, i, 0) {
                    steps += 1;
                    if !occluded(t - 1, i, 0) {
                        stretches += 1;
                    }
                }
            }
            assert_eq!(raws[39][i * 36 + 30], cleans[39][i * 36 + 30]);
        }
        let mean = steps as f64 / stretches as f64;
        assert!((mean - 5.0).abs() < 0.5, "mean stretch {mean}");
        for i in 0..n {
            for t in 1..40 {
                if occluded(t, i, 2) && occluded(t - 1, i, 2) {
                    assert_eq!(raws[t][i * 36 + 19], raws[t - 1][i * 36 + 19], "a stretch reads one stale value");
                }
            }
        }
    }

    #[test]
    fn dropout_and_salt_and_pepper_hit_entries_at_their_rates() {
        let (n, p) = (2000, 0.1);
        let (cleans, raws) = corrupted(Corruption { dropout: p as f32, ..Default::default() }, n, 3);
        let zeros = raws[2].iter().enumerate().filter(|(i, v)| SENSED.contains(&(i % 36)) && **v == 0.0).count();
        assert!(within_binomial(zeros, n * 21, p), "{zeros} zeros of {}", n * 21);
        assert!(raws[2].iter().zip(&cleans[2]).all(|(r, c)| *r == 0.0 || r == c));
        let (cleans, raws) = corrupted(Corruption { saltpepper: p as f32, ..Default::default() }, n, 3);
        let (mut lo, mut hi) = (0, 0);
        for (i, (r, c)) in raws[1].iter().zip(&cleans[1]).enumerate() {
            if r != c {
                let (a, b) = measurement_range(i % 36);
                assert!(*r == a || *r == b, "entry {i}: {r}");
                if *r == a {
                    lo += 1;
                } else {
                    hi += 1;
                }
            }
        }
        assert!(within_binomial(lo + hi, n * 21, p) && within_binomial(lo, lo + hi, 0.5), "{lo} low, {hi} high");
    }

    #[test]
    fn the_bias_is_constant_within_an_episode_with_its_sd() {
        let (n, b) = (4000, 2.0);
        let (cleans, raws) = corrupted(Corruption { bias: b, ..Default::default() }, n, 5);
        let task = SensorModel::lift_task(1.0).sigma;
        let offset = |t: usize, i: usize, j: usize| raws[t][i * 36 + j] - cleans[t][i * 36 + j];
        for i in 0..n {
            for t in 1..5 {
                assert!((offset(t, i, 3) - offset(0, i, 3)).abs() < 1e-6);
            }
        }
        for j in [0usize, 12, 19] {
            let var = (0..n).map(|i| (offset(0, i, j) as f64).powi(2)).sum::<f64>() / n as f64;
            let want = (b as f64 * task[j] as f64).powi(2);
            // relative sd of a variance estimate of n normals: sqrt(2 / n), about 2.2%
            assert!((var / want - 1.0).abs() < 0.1, "dim {j}: {var} against {want}");
        }
    }

    #[test]
    fn blur_reads_the_mean_of_the_last_k_true_values() {
        let (n, k) = (5, 4);
        let (cleans, raws) = corrupted(Corruption { blur: k, ..Default::default() }, n, 9);
        for t in 0..9usize {
            let from = (t + 1).saturating_sub(k as usize);
            for i in 0..n {
                for j in [0usize, 10, 20, 30] {
                    let want = if SENSED.contains(&j) {
                        (from..=t).map(|s| cleans[s][i * 36 + j] as f64).sum::<f64>() / (t + 1 - from) as f64
                    } else {
                        cleans[t][i * 36 + j] as f64
                    };
                    assert!((raws[t][i * 36 + j] as f64 - want).abs() < 1e-6, "step {t} env {i} dim {j}");
                }
            }
        }
    }

    #[test]
    fn corruptions_are_refused_on_the_device_path() {
        let model = SensorModel { corruption: Corruption { dropout: 0.1, ..Default::default() }, ..SensorModel::lift_task(1.0) };
        let mut noise = SensorNoise::new(model, 1, 0, 4);
        let err = noise.offsets(None, &mut vec![]).unwrap_err().to_string();
        assert!(err.contains("--transport shm"), "{err}");
    }

    #[test]
    fn streams_do_not_depend_on_batching() {
        let m = SensorModel::lift_task(1.0);
        let clean = vec![0.0f32; 6 * 36];
        let mut all = vec![0.0; 6 * 36];
        SensorNoise::new(m.clone(), 9, 10, 6).corrupt(&clean, &mut all).unwrap();
        let mut tail = vec![0.0; 2 * 36];
        SensorNoise::new(m, 9, 14, 2).corrupt(&clean[..72], &mut tail).unwrap();
        assert_eq!(&all[4 * 36..], &tail[..]);
    }
}
