//! Benchmarks (`triage bench ...`): medians of repeated runs after warm-up, as JSON and a table.

use crate::backend::{ScoringBackend, StepInput, StepOutput};
use crate::controller::{GateRule, Gates};
use crate::error::Result;
use crate::model::{EngineSpec, SpecShape};
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::time::{Duration, Instant};

/// One measured (backend, N, pass) cell.
#[derive(Debug, Clone, Serialize)]
pub struct KernelRow {
    pub backend: String,
    pub n: usize,
    pub pass: String,
    pub median_us: f64,
    pub min_us: f64,
    pub reps: usize,
    pub gflops: f64,
}

/// Timing policy of a benchmark cell.
#[derive(Debug, Clone, Copy)]
pub struct Repeats {
    pub warmup: usize,
    pub min_reps: usize,
    pub max_reps: usize,
    pub budget: Duration,
}

impl Default for Repeats {
    fn default() -> Self {
        Repeats { warmup: 2, min_reps: 5, max_reps: 200, budget: Duration::from_secs_f64(1.5) }
    }
}

/// Runs `f` per the policy and returns (median, min) in microseconds and the repetitions.
pub fn time_it(rep: Repeats, mut f: impl FnMut() -> Result<()>) -> Result<(f64, f64, usize)> {
    for _ in 0..rep.warmup {
        f()?;
    }
    let start = Instant::now();
    let mut t = Vec::new();
    while t.len() < rep.min_reps || (t.len() < rep.max_reps && start.elapsed() < rep.budget) {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64() * 1e6);
    }
    t.sort_by(|a, b| a.partial_cmp(b).unwrap());
    Ok((t[t.len() / 2], t[0], t.len()))
}

fn random_rows(rng: &mut impl Rng, n: usize, width: usize) -> Vec<f32> {
    (0..n * width).map(|_| rng.gen_range(-1.0f32..1.0)).collect()
}

/// The default benchmark shapes' spec (seeded).
pub fn default_spec(seed: u64) -> EngineSpec {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    EngineSpec::random(&SpecShape::default(), &mut rng)
}

/// Times the four passes of one backend at one batch size.
pub fn bench_backend_at(backend: &mut dyn ScoringBackend, n: usize, rep: Repeats, seed: u64) -> Result<Vec<KernelRow>> {
    let spec = backend.spec().clone();
    let (od, ad, a) = (spec.obs_dim, spec.act_dim, spec.obs_model.dim());
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ n as u64);
    let obs = random_rows(&mut rng, n, od);
    let rec = random_rows(&mut rng, n, od);
    let prev = random_rows(&mut rng, n, od);
    let act = random_rows(&mut rng, n, ad);
    let (m_alea, m_ens, m_pol) = spec.macs_per_env();
    let name = backend.name();
    let mut rows = Vec::new();
    let mut push = |pass: &str, macs: usize, t: (f64, f64, usize)| {
        rows.push(KernelRow {
            backend: name.clone(),
            n,
            pass: pass.into(),
            median_us: t.0,
            min_us: t.1,
            reps: t.2,
            gflops: 2.0 * macs as f64 * n as f64 / (t.0 * 1e3),
        })
    };
    let mut alea = vec![0.0; n];
    push("aleatoric", m_alea, time_it(rep, || backend.aleatoric(&obs, &mut alea))?);
    let mut epis = vec![0.0; n];
    let _ = a;
    push("ensemble+epistemic", m_ens, time_it(rep, || backend.epistemic(&prev, &act, &obs, &mut epis, None))?);
    let mut actions = vec![0.0; n * ad];
    push("policy", m_pol, time_it(rep, || backend.policy(&obs, &mut actions))?);
    let gates = Gates { recover: GateRule::AleaAbove, dampen: GateRule::EpisAbove, tau_alea: 6.0, tau_epis: 0.5, alpha: 0.3 };
    let input = StepInput { obs_raw: &obs, obs_recovered: &rec, prev_obs: &prev, prev_act: &act, has_prev: true, gates };
    let mut out = StepOutput::default();
    push("step", m_alea + m_ens + m_pol, time_it(rep, || backend.step(&input, &mut out))?);
    Ok(rows)
}

/// A Markdown table of kernel rows.
pub fn kernel_table(rows: &[KernelRow]) -> String {
    let mut s = String::from("| backend | N | pass | median us/step | min us | reps | GFLOP/s |\n|---|---:|---|---:|---:|---:|---:|\n");
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {:.1} | {:.1} | {} | {:.1} |\n",
            r.backend, r.n, r.pass, r.median_us, r.min_us, r.reps, r.gflops
        ));
    }
    s
}
