//! The CPU scoring backend (nalgebra): the reference every other backend is checked against.
//!
//! The Mahalanobis distance is computed in f64 by forward substitution with the Cholesky factor;
//! the MLPs in f32 through matrixmultiply's products (the kernel nalgebra uses).

use crate::backend::{check_aleatoric, check_epistemic, check_policy, check_step, ScoringBackend, StepInput, StepOutput};
use crate::error::Result;
use crate::model::{Dense, EngineSpec, Mlp};

/// Rows of one pass through a whole MLP (so that a pass's intermediates stay in the caches).
const PASS_ROWS: usize = 2048;
/// Fewer rows than this per thread are not worth a thread.
const MIN_ROWS_PER_THREAD: usize = 512;

/// One thread's intermediate buffers.
#[derive(Default)]
struct Scratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

/// The ensemble's members cut down to the distinct outputs in G ([`EngineSpec::reliable_outputs`]).
struct OutputsInG {
    members: Vec<Mlp>,
    /// For each entry of G, its column among those outputs.
    col: Vec<usize>,
}

/// The nalgebra backend. The MLPs run on blocks of rows in parallel, one block per core (each
/// row's arithmetic is the same whatever the blocking, so results do not depend on the core
/// count); scratch buffers grow to the largest batch seen and are reused.
pub struct CpuBackend {
    spec: EngineSpec,
    capacity: usize,
    scratch: Vec<Scratch>,
    ens_in: Vec<f32>,
    /// The ensemble over G's outputs alone, for calls that read only the scores; `None` where
    /// G takes every active dim.
    ensemble_g: Option<OutputsInG>,
    /// The last mean prediction: `n x |A|`, or `n x` G's distinct outputs (see `predict`).
    pred: Vec<f32>,
    used: Vec<f32>,
    policy_out: Vec<f32>,
}

impl CpuBackend {
    /// Validates the spec and creates the backend for batches of up to `capacity`, using every
    /// core this process may run on.
    pub fn new(spec: EngineSpec, capacity: usize) -> Result<Self> {
        let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        Self::with_threads(spec, capacity, threads)
    }

    /// As [`CpuBackend::new`] with at most `threads` threads (at least 1).
    pub fn with_threads(spec: EngineSpec, capacity: usize, threads: usize) -> Result<Self> {
        spec.validate()?;
        let cols = spec.reliable_outputs();
        let ensemble_g = (cols.len() < spec.obs_model.dim()).then(|| OutputsInG {
            members: spec.ensemble.iter().map(|m| m.select_outputs(&cols)).collect(),
            col: spec.reliable.iter().map(|j| cols.partition_point(|c| c < j)).collect(),
        });
        Ok(CpuBackend {
            ensemble_g,
            spec,
            capacity,
            scratch: (0..threads.max(1)).map(|_| Scratch::default()).collect(),
            ens_in: Vec::new(),
            pred: Vec::new(),
            used: Vec::new(),
            policy_out: Vec::new(),
        })
    }

    /// Threads this backend uses for large batches.
    pub fn threads(&self) -> usize {
        self.scratch.len()
    }

    fn aleatoric_into(&self, obs: &[f32], alea: &mut [f32]) {
        let m = &self.spec.obs_model;
        let d = m.dim();
        let od = self.spec.obs_dim;
        let mut z = vec![0.0f64; d];
        for (row, out) in obs.chunks_exact(od).zip(alea.iter_mut()) {
            let mut acc = 0.0f64;
            for i in 0..d {
                let mut s = row[m.active[i]] as f64 - m.mean[i];
                for (l, zj) in m.chol[i * d..i * d + i].iter().zip(&z) {
                    s -= l * zj;
                }
                z[i] = s / m.chol[i * d + i];
                acc += z[i] * z[i];
            }
            *out = acc.sqrt() as f32;
        }
    }

    /// Ensemble-mean prediction of Delta o_A into `self.pred` (`n x |A|`), or with `only_g`
    /// over G's distinct outputs alone where they are fewer; returns whether it was the latter.
    fn predict(&mut self, prev_obs: &[f32], prev_act: &[f32], n: usize, only_g: bool) -> bool {
        let spec = &self.spec;
        let active = &spec.obs_model.active;
        let d = active.len();
        let width = d + spec.act_dim;
        self.ens_in.resize(n * width, 0.0);
        for i in 0..n {
            let o = &prev_obs[i * spec.obs_dim..(i + 1) * spec.obs_dim];
            let a = &prev_act[i * spec.act_dim..(i + 1) * spec.act_dim];
            let dst = &mut self.ens_in[i * width..(i + 1) * width];
            for (j, &aj) in active.iter().enumerate() {
                dst[j] = o[aj];
            }
            dst[d..].copy_from_slice(a);
        }
        let cut = self.ensemble_g.as_ref().filter(|_| only_g);
        let members = cut.map_or(&spec.ensemble, |g| &g.members);
        self.pred.clear();
        self.pred.resize(n * members[0].outputs(), 0.0);
        let inv_k = 1.0 / members.len() as f32;
        forward_sum(members, inv_k, &self.ens_in, n, &mut self.pred, &mut self.scratch);
        cut.is_some()
    }

    /// The RMS residual over G from `self.pred`, as `predict` left it (`by_g`: its return).
    fn epis_from_pred(&self, prev_obs: &[f32], obs: &[f32], epis: &mut [f32], by_g: bool) {
        let spec = &self.spec;
        let active = &spec.obs_model.active;
        let od = spec.obs_dim;
        let g = spec.reliable.len() as f32;
        let cut = self.ensemble_g.as_ref().filter(|_| by_g);
        let width = cut.map_or(active.len(), |g| g.members[0].outputs());
        for (i, e) in epis.iter_mut().enumerate() {
            let mut s = 0.0f32;
            for (c, &j) in spec.reliable.iter().enumerate() {
                let a = active[j];
                let observed = obs[i * od + a] - prev_obs[i * od + a];
                let r = self.pred[i * width + cut.map_or(j, |g| g.col[c])] - observed;
                s += r * r;
            }
            *e = (s / g).sqrt();
        }
    }
}

/// One dense layer through nalgebra: `y = act(x W + b)`, `x` row-major `n x inputs`.
fn dense_forward(layer: &Dense, x: &[f32], n: usize, y: &mut Vec<f32>) {
    let (k, m) = (layer.inputs, layer.outputs);
    y.resize(n * m, 0.0);
    assert!(x.len() >= n * k && layer.weight.len() == k * m, "dense layer shapes");
    // y (n x m) = x (n x k) W (k x m), all row-major; every batch size takes the same kernel,
    // so each row's bits do not depend on its batch
    // SAFETY: the three slices hold the n x k, k x m and n x m row-major matrices (checked
    // above and by the resize), with the strides given.
    unsafe {
        matrixmultiply::sgemm(n, k, m, 1.0, x.as_ptr(), k as isize, 1, layer.weight.as_ptr(), m as isize, 1, 0.0, y.as_mut_ptr(), m as isize, 1);
    }
    for row in y.chunks_exact_mut(layer.outputs) {
        for (v, b) in row.iter_mut().zip(&layer.bias) {
            *v = layer.activation.apply(*v + b);
        }
    }
}

/// `out = sum over mlps of scale * mlp(x)` (added in the order of `mlps` to `out`, which the
/// caller zeroes), row blocks in parallel, one per scratch (thread), each in passes of
/// `PASS_ROWS` rows.
fn forward_sum(mlps: &[Mlp], scale: f32, x: &[f32], n: usize, out: &mut [f32], scratch: &mut [Scratch]) {
    let (wi, wo) = (mlps[0].inputs(), mlps[0].outputs());
    let threads = scratch.len().min(n.div_ceil(MIN_ROWS_PER_THREAD)).max(1);
    let block = n.div_ceil(threads).max(1);
    let run = |rows: usize, x: &[f32], out: &mut [f32], s: &mut Scratch| {
        let mut r0 = 0;
        while r0 < rows {
            let r1 = (r0 + PASS_ROWS).min(rows);
            for mlp in mlps {
                mlp_forward(mlp, &x[r0 * wi..r1 * wi], r1 - r0, &mut s.a, &mut s.b);
                for (o, y) in out[r0 * wo..r1 * wo].iter_mut().zip(&s.a) {
                    *o += y * scale;
                }
            }
            r0 = r1;
        }
    };
    if threads == 1 {
        run(n, &x[..n * wi], &mut out[..n * wo], &mut scratch[0]);
        return;
    }
    std::thread::scope(|sc| {
        for ((o, s), t) in out[..n * wo].chunks_mut(block * wo).zip(scratch.iter_mut()).zip(0..) {
            let rows = o.len() / wo;
            let xs = &x[t * block * wi..(t * block + rows) * wi];
            let run = &run;
            sc.spawn(move || run(rows, xs, o, s));
        }
    });
}

/// A whole MLP: the result ends in `a`; `b` is scratch.
fn mlp_forward(mlp: &Mlp, x: &[f32], n: usize, a: &mut Vec<f32>, b: &mut Vec<f32>) {
    let width = mlp.inputs();
    a.clear();
    match &mlp.input_norm {
        Some(norm) => a.extend(x[..n * width].iter().enumerate().map(|(i, &v)| norm.apply(i % width, v))),
        None => a.extend_from_slice(&x[..n * width]),
    }
    for layer in &mlp.layers {
        dense_forward(layer, a, n, b);
        std::mem::swap(a, b);
    }
    if let Some(dn) = &mlp.output_denorm {
        let w = mlp.outputs();
        for (i, v) in a.iter_mut().enumerate() {
            *v = *v * dn.scale[i % w] + dn.shift[i % w];
        }
    }
}

impl crate::backend::Instrumented for CpuBackend {}

impl ScoringBackend for CpuBackend {
    fn name(&self) -> String {
        "cpu (nalgebra)".into()
    }

    fn spec(&self) -> &EngineSpec {
        &self.spec
    }

    fn capacity(&self) -> usize {
        self.capacity
    }

    fn aleatoric(&mut self, obs: &[f32], alea: &mut [f32]) -> Result<()> {
        check_aleatoric(&self.spec, obs, alea, self.capacity)?;
        self.aleatoric_into(obs, alea);
        Ok(())
    }

    fn epistemic(&mut self, prev_obs: &[f32], prev_act: &[f32], obs: &[f32], epis: &mut [f32], pred: Option<&mut [f32]>) -> Result<()> {
        let n = check_epistemic(&self.spec, prev_obs, prev_act, obs, epis, pred.as_deref(), self.capacity)?;
        let by_g = self.predict(prev_obs, prev_act, n, pred.is_none());
        self.epis_from_pred(prev_obs, obs, epis, by_g);
        if let Some(p) = pred {
            p.copy_from_slice(&self.pred);
        }
        Ok(())
    }

    fn policy(&mut self, obs: &[f32], actions: &mut [f32]) -> Result<()> {
        let n = check_policy(&self.spec, obs, actions, self.capacity)?;
        actions.fill(0.0);
        forward_sum(std::slice::from_ref(&self.spec.policy), 1.0, obs, n, actions, &mut self.scratch);
        Ok(())
    }

    fn step(&mut self, input: &StepInput<'_>, out: &mut StepOutput) -> Result<()> {
        let n = check_step(&self.spec, input, self.capacity)?;
        let (od, ad) = (self.spec.obs_dim, self.spec.act_dim);
        out.resize(n, ad);
        self.aleatoric_into(input.obs_raw, &mut out.alea);
        if input.has_prev {
            let by_g = self.predict(input.prev_obs, input.prev_act, n, true);
            self.epis_from_pred(input.prev_obs, input.obs_raw, &mut out.epis, by_g);
        } else {
            out.epis.fill(f32::NAN);
        }
        self.used.resize(n * od, 0.0);
        let row = |i: usize| crate::backend::row_gates(&input.gates, input.rows, i);
        for i in 0..n {
            let (r, d) = row(i).fire(out.alea[i], out.epis[i]);
            out.recovered[i] = r;
            out.dampened[i] = d;
            let src = if r { input.obs_recovered } else { input.obs_raw };
            self.used[i * od..(i + 1) * od].copy_from_slice(&src[i * od..(i + 1) * od]);
        }
        self.policy_out.clear();
        self.policy_out.resize(n * ad, 0.0);
        forward_sum(std::slice::from_ref(&self.spec.policy), 1.0, &self.used, n, &mut self.policy_out, &mut self.scratch);
        out.actions[..n * ad].copy_from_slice(&self.policy_out[..n * ad]);
        crate::method::dampen(&mut out.actions[..n * ad], out.dampened[..n].iter().enumerate().map(|(i, &d)| (d, row(i).keep)), ad);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::SpecShape;
    use rand::{Rng, SeedableRng};

    /// A row's scores and actions do not depend on the batch it is in (its size, its other
    /// rows): what lets a population of cells give each cell's own numbers.
    #[test]
    fn a_rows_numbers_do_not_depend_on_its_batch() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(rand::random());
        let spec = EngineSpec::random(&SpecShape::default(), &mut rng);
        let mut b = CpuBackend::with_threads(spec, 700, 2).unwrap();
        let big = 700;
        let x: Vec<f32> = (0..big * 36).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
        let a: Vec<f32> = (0..big * 8).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
        let y: Vec<f32> = x.iter().map(|v| v + rng.gen_range(-0.05f32..0.05)).collect();
        let run = |b: &mut CpuBackend, lo: usize, hi: usize| {
            let n = hi - lo;
            let (mut act, mut alea, mut epis) = (vec![0.0; n * 8], vec![0.0; n], vec![0.0; n]);
            b.policy(&x[lo * 36..hi * 36], &mut act).unwrap();
            b.scores(&x[lo * 36..hi * 36], &a[lo * 8..hi * 8], &y[lo * 36..hi * 36], &mut alea, &mut epis).unwrap();
            let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            (bits(&act), bits(&alea), bits(&epis))
        };
        let all = run(&mut b, 0, big);
        for (lo, hi) in [(0, 1), (3, 7), (10, 74), (600, 700), (5, 650)] {
            let part = run(&mut b, lo, hi);
            assert_eq!(part.0, all.0[lo * 8..hi * 8], "actions of rows {lo}..{hi}");
            assert_eq!(part.1, all.1[lo..hi], "alea of rows {lo}..{hi}");
            assert_eq!(part.2, all.2[lo..hi], "epis of rows {lo}..{hi}");
        }
    }
}
