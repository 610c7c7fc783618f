//! Benchmarks (`triage bench ...`): medians of repeated runs after warm-up, as JSON and a table.

use crate::backend::{ScoringBackend, StepInput, StepOutput};
use crate::error::Result;
use crate::method::{GateRule, Gates};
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
    /// Median GPU time of the call's compute pass (timestamp queries), without the host's
    /// packing, the uploads, the submission and the readback; None on the CPU or without
    /// timestamp support.
    pub device_median_us: Option<f64>,
    pub device_gflops: Option<f64>,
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

/// A wall time per [`time_it`], and the median of the device times (us) the backend reported
/// for the timed calls (None where it reports none).
struct Timed {
    wall: (f64, f64, usize),
    device_median_us: Option<f64>,
    /// Median device time (us) of each profiled dispatch, in order (empty without profiling).
    dispatches: Vec<(String, f64)>,
}

/// One dispatch's median device time within a pass (`bench kernels --profile`).
#[derive(Debug, Clone, Serialize)]
pub struct DispatchRow {
    pub backend: String,
    pub n: usize,
    pub pass: String,
    /// Position of the dispatch in the pass (1-based).
    pub index: usize,
    pub dispatch: String,
    pub device_median_us: f64,
}

/// Everything `bench kernels` measured for one backend at one batch size.
pub struct BackendBench {
    pub rows: Vec<KernelRow>,
    pub dispatches: Vec<DispatchRow>,
}

/// The median (upper middle) of `v`.
pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Times `call` on `backend` per the policy, with the backend's device time of each timed call.
fn time_backend(rep: Repeats, backend: &mut dyn ScoringBackend, mut call: impl FnMut(&mut dyn ScoringBackend) -> Result<()>) -> Result<Timed> {
    let mut device: Vec<Option<f64>> = Vec::new();
    let mut profiles: Vec<Vec<(String, f64)>> = Vec::new();
    let wall = time_it(rep, || {
        call(&mut *backend)?;
        device.push(backend.last_device_seconds());
        profiles.push(backend.last_profile());
        Ok(())
    })?;
    // the last `reps` entries are the timed calls (the first ones are the warm-up)
    let timed: Option<Vec<f64>> = device[device.len() - wall.2..].iter().map(|d| d.map(|s| s * 1e6)).collect();
    let device_median_us = timed.map(median);
    let timed = &profiles[profiles.len() - wall.2..];
    let dispatches = match timed.first() {
        Some(first) if timed.iter().all(|p| p.len() == first.len()) => {
            (0..first.len()).map(|i| (first[i].0.clone(), median(timed.iter().map(|p| p[i].1 * 1e6).collect()))).collect()
        }
        _ => Vec::new(),
    };
    Ok(Timed { wall, device_median_us, dispatches })
}

fn random_rows(rng: &mut impl Rng, n: usize, width: usize) -> Vec<f32> {
    (0..n * width).map(|_| rng.gen_range(-1.0f32..1.0)).collect()
}

/// The default benchmark shapes' spec (seeded).
pub fn default_spec(seed: u64) -> EngineSpec {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    EngineSpec::random(&SpecShape::default(), &mut rng)
}

/// The random inputs of a benchmark step at one batch size: raw and recovered observations,
/// the previous observation and action (seeded by `seed` and the batch size).
struct BenchInputs {
    obs: Vec<f32>,
    rec: Vec<f32>,
    prev: Vec<f32>,
    act: Vec<f32>,
}

impl BenchInputs {
    fn new(spec: &EngineSpec, n: usize, seed: u64) -> Self {
        let (od, ad) = (spec.obs_dim, spec.act_dim);
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ n as u64);
        let obs = random_rows(&mut rng, n, od);
        let rec = random_rows(&mut rng, n, od);
        let prev = random_rows(&mut rng, n, od);
        let act = random_rows(&mut rng, n, ad);
        BenchInputs { obs, rec, prev, act }
    }

    /// A whole step on these inputs, with fixed gates (both scores against a threshold).
    fn step(&self) -> StepInput<'_> {
        let gates = Gates { recover: GateRule::AleaAbove, dampen: GateRule::EpisAbove, tau_alea: 6.0, tau_epis: 0.5, alpha: 0.3 };
        StepInput {
            obs_raw: &self.obs,
            obs_recovered: &self.rec,
            prev_obs: &self.prev,
            prev_act: &self.act,
            has_prev: true,
            prev_is_last_step: false,
            gates,
            rows: &[],
        }
    }
}

/// What [`settle`] did: steps run, seconds taken, and the median step time (device time where
/// the backend has it, else wall time) of its first and last windows.
#[derive(Debug, Clone, Copy)]
pub struct Settled {
    pub steps: usize,
    pub seconds: f64,
    pub first_us: f64,
    pub last_us: f64,
}

/// Length of one of [`settle`]'s windows.
const SETTLE_WINDOW: Duration = Duration::from_millis(250);

/// Runs whole steps of `n` rows, so that a GPU that was idle has reached its clocks before
/// anything is timed: for at least `min` (in windows of at least 250 ms and 3 steps), then for
/// as long as a window's median step time is still more than 2% below the one before, up to
/// `max` in all (and at least one step).
pub fn settle(backend: &mut dyn ScoringBackend, n: usize, seed: u64, min: Duration, max: Duration) -> Result<Settled> {
    let inputs = BenchInputs::new(backend.spec(), n, seed);
    let input = inputs.step();
    let mut out = StepOutput::default();
    let start = Instant::now();
    let (mut steps, mut first, mut last) = (0, None, f64::INFINITY);
    loop {
        let w = Instant::now();
        let mut times = Vec::new();
        // at least one step; three and 250 ms unless the steps are so slow that `max` is up
        while times.is_empty() || ((times.len() < 3 || w.elapsed() < SETTLE_WINDOW) && start.elapsed() < max) {
            let t = Instant::now();
            backend.step(&input, &mut out)?;
            times.push(backend.last_device_seconds().unwrap_or_else(|| t.elapsed().as_secs_f64()) * 1e6);
        }
        steps += times.len();
        let m = median(times);
        let improving = m < 0.98 * last;
        first.get_or_insert(m);
        last = m;
        let elapsed = start.elapsed();
        if elapsed >= max || (elapsed >= min && !improving) {
            return Ok(Settled { steps, seconds: elapsed.as_secs_f64(), first_us: first.unwrap_or(m), last_us: m });
        }
    }
}

/// Times the four passes of one backend at one batch size (and the step's dispatches, where the
/// backend profiles them).
pub fn bench_backend_at(backend: &mut dyn ScoringBackend, n: usize, rep: Repeats, seed: u64) -> Result<BackendBench> {
    let spec = backend.spec().clone();
    let ad = spec.act_dim;
    let inputs = BenchInputs::new(&spec, n, seed);
    let (obs, prev, act) = (&inputs.obs, &inputs.prev, &inputs.act);
    let (m_alea, m_ens, m_pol) = spec.macs_per_env();
    let name = backend.name();
    let mut rows = Vec::new();
    let mut dispatches = Vec::new();
    let mut push = |pass: &str, macs: usize, t: Timed| {
        let flops = 2.0 * macs as f64 * n as f64;
        for (i, (label, us)) in t.dispatches.iter().enumerate() {
            dispatches.push(DispatchRow { backend: name.clone(), n, pass: pass.into(), index: i + 1, dispatch: label.clone(), device_median_us: *us });
        }
        rows.push(KernelRow {
            backend: name.clone(),
            n,
            pass: pass.into(),
            median_us: t.wall.0,
            min_us: t.wall.1,
            reps: t.wall.2,
            gflops: flops / (t.wall.0 * 1e3),
            device_median_us: t.device_median_us,
            // none for the empty round trip (no arithmetic: 0 / 0)
            device_gflops: t.device_median_us.filter(|_| flops > 0.0).map(|d| flops / (d * 1e3)),
        })
    };
    push("round trip (empty pass, 4-byte readback)", 0, time_backend(rep, backend, |b| b.round_trip())?);
    let mut alea = vec![0.0; n];
    push("aleatoric", m_alea, time_backend(rep, backend, |b| b.aleatoric(obs, &mut alea))?);
    let mut epis = vec![0.0; n];
    push("ensemble+epistemic", m_ens, time_backend(rep, backend, |b| b.epistemic(prev, act, obs, &mut epis, None))?);
    // both scores in one call (one submission on the GPU): what JAX's scoring step computes
    let (mut alea2, mut epis2) = (vec![0.0; n], vec![0.0; n]);
    push("scores (aleatoric + ensemble+epistemic)", m_alea + m_ens, time_backend(rep, backend, |b| b.scores(prev, act, obs, &mut alea2, &mut epis2))?);
    let mut actions = vec![0.0; n * ad];
    push("policy", m_pol, time_backend(rep, backend, |b| b.policy(obs, &mut actions))?);
    let input = inputs.step();
    let mut out = StepOutput::default();
    push("step", m_alea + m_ens + m_pol, time_backend(rep, backend, |b| b.step(&input, &mut out))?);
    // the closed loop's step: the previous o_used and a' already on the device (the values
    // differ from a real loop's, the work does not)
    let looped = StepInput { prev_is_last_step: true, ..input };
    backend.step(&input, &mut out)?;
    push("step in the loop", m_alea + m_ens + m_pol, time_backend(rep, backend, |b| b.step(&looped, &mut out))?);
    Ok(BackendBench { rows, dispatches })
}

/// A Markdown table of the profiled dispatches of one pass: one row per dispatch, one column per
/// batch size (device us, median).
pub fn dispatch_table(rows: &[DispatchRow], pass: &str) -> String {
    let rows: Vec<&DispatchRow> = rows.iter().filter(|r| r.pass == pass).collect();
    let mut sizes: Vec<usize> = rows.iter().map(|r| r.n).collect();
    sizes.sort_unstable();
    sizes.dedup();
    let mut backends: Vec<&str> = rows.iter().map(|r| r.backend.as_str()).collect();
    backends.dedup();
    let mut s = String::new();
    for b in backends {
        s.push_str(&format!("\n{b}, pass \"{pass}\": device us per dispatch (GPU timestamps, median)\n\n| # | dispatch |"));
        for n in &sizes {
            s.push_str(&format!(" N = {n} |"));
        }
        s.push_str("\n|---:|---|");
        s.push_str(&"---:|".repeat(sizes.len()));
        s.push('\n');
        let mine: Vec<&&DispatchRow> = rows.iter().filter(|r| r.backend == b).collect();
        let mut seen: Vec<(usize, &str)> = mine.iter().map(|r| (r.index, r.dispatch.as_str())).collect();
        seen.sort_unstable();
        seen.dedup();
        for (index, label) in seen {
            s.push_str(&format!("| {index} | {label} |"));
            for n in &sizes {
                match mine.iter().find(|r| r.n == *n && r.index == index && r.dispatch == label) {
                    Some(r) => s.push_str(&format!(" {:.1} |", r.device_median_us)),
                    None => s.push_str(" - |"),
                }
            }
            s.push('\n');
        }
    }
    s
}

/// A Markdown table of kernel rows.
pub fn kernel_table(rows: &[KernelRow]) -> String {
    let mut s = String::from(
        "| backend | N | pass | median us/step | min us | reps | GFLOP/s | device us (GPU timestamps) | device GFLOP/s |\n|---|---:|---|---:|---:|---:|---:|---:|---:|\n",
    );
    let opt = |v: Option<f64>| v.map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into());
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {:.1} | {:.1} | {} | {:.1} | {} | {} |\n",
            r.backend,
            r.n,
            r.pass,
            r.median_us,
            r.min_us,
            r.reps,
            r.gflops,
            opt(r.device_median_us),
            opt(r.device_gflops)
        ));
    }
    s
}

/// One measured (physics backend, N) cell of `bench physics`.
#[derive(Debug, Clone, Serialize)]
pub struct PhysicsRow {
    pub backend: String,
    pub n: usize,
    pub steps: usize,
    /// Seconds of the first reset plus warm-up steps (MJX compiles here).
    pub warmup_s: f64,
    pub wall_s: f64,
    /// Seconds the worker reported inside physics (stepping and observation assembly).
    pub physics_s: f64,
    /// Environment control steps per second through the protocol (wall clock).
    pub env_steps_per_s: f64,
    /// The same counting only the worker's physics time.
    pub physics_env_steps_per_s: f64,
    pub invalid_envs: usize,
    pub successes: usize,
}

/// Full episodes of uniformly random actions (a moving arm) at batch size `n`.
pub fn bench_physics_at(physics: &mut dyn crate::worker::Physics, n: usize, steps: usize, warmup_steps: usize, seed: u64) -> Result<PhysicsRow> {
    let ad = physics.info().act_dim;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut actions = vec![0.0f32; n * ad];
    let t0 = Instant::now();
    let episodes: Vec<u64> = (0..n as u64).collect();
    let params = vec![crate::perturb::EnvParams::default(); n];
    physics.reset(seed, &episodes, &params)?;
    for _ in 0..warmup_steps {
        actions.iter_mut().for_each(|a| *a = rng.gen_range(-1.0..1.0));
        physics.step(&actions)?;
    }
    let warmup_s = t0.elapsed().as_secs_f64();
    physics.reset(seed + 1, &episodes, &params)?;
    let mut physics_s = 0.0;
    let t1 = Instant::now();
    let mut last = None;
    for _ in 0..steps {
        actions.iter_mut().for_each(|a| *a = rng.gen_range(-1.0..1.0));
        let o = physics.step(&actions)?;
        physics_s += o.physics_seconds as f64;
        last = Some(o);
    }
    let wall_s = t1.elapsed().as_secs_f64();
    let successes = last.map(|o| o.success.iter().filter(|s| **s).count()).unwrap_or(0);
    Ok(PhysicsRow {
        backend: physics.info().backend.clone(),
        n,
        steps,
        warmup_s,
        wall_s,
        physics_s,
        env_steps_per_s: (n * steps) as f64 / wall_s,
        physics_env_steps_per_s: (n * steps) as f64 / physics_s.max(1e-12),
        invalid_envs: physics.invalid_count(),
        successes,
    })
}

/// A Markdown table of physics rows.
pub fn physics_table(rows: &[PhysicsRow]) -> String {
    let mut s = String::from(
        "| backend | N | steps | warm-up s | wall s | env-steps/s (wall) | env-steps/s (physics only) | invalid envs |\n|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {:.2} | {:.2} | {:.0} | {:.0} | {} |\n",
            r.backend, r.n, r.steps, r.warmup_s, r.wall_s, r.env_steps_per_s, r.physics_env_steps_per_s, r.invalid_envs
        ));
    }
    s
}

/// One measured N of `bench pipeline`: the evaluation loop (Decomposed, compound) per stage.
#[derive(Debug, Clone, Serialize)]
pub struct PipelineRow {
    pub backend: String,
    pub physics: String,
    pub n: usize,
    pub steps: usize,
    pub wall_s: f64,
    pub env_steps_per_s: f64,
    /// Environment steps per second of the stepping alone: the wall time less the resets, as
    /// `bench physics` and the JAX reference time theirs (the figure to compare with them).
    pub stepping_env_steps_per_s: f64,
    /// Milliseconds per control step in each stage.
    pub physics_ms: f64,
    /// Both transfers and the worker's work around the physics: from sending the actions to the
    /// observation's arrival, less the physics.
    pub transfer_ms: f64,
    /// The sensor model in the step (adding the draws, and the draws not taken ahead).
    pub sensor_ms: f64,
    /// Sensor draws taken ahead, while the worker stepped the physics: inside physics +
    /// transfer, hidden where shorter than them.
    pub sensor_ahead_ms: f64,
    pub scoring_policy_ms: f64,
    /// Of scoring+policy, the GPU's own time in the compute pass (timestamps; None on the CPU).
    pub scoring_device_ms: Option<f64>,
    /// Of scoring+policy, the host's stages in ms (GPU): uploads, submission, the wait for the
    /// readback, copying it out.
    pub scoring_upload_ms: Option<f64>,
    pub scoring_submit_ms: Option<f64>,
    pub scoring_wait_ms: Option<f64>,
    pub scoring_read_ms: Option<f64>,
    pub bookkeeping_ms: f64,
    /// Of reset/other: the resets, spread over the steps.
    pub reset_ms: f64,
    pub reset_other_ms: f64,
    pub host_rss_mib: f64,
    pub host_peak_mib: f64,
    pub device_buffers_mib: f64,
    /// Where each group ran (`default`, or a GPU's name and PCI bus id); set by the caller.
    pub placements: Vec<String>,
    /// How the arrays crossed to the workers (`shm` or `pipe`); set by the caller.
    pub transport: String,
    /// Whether the sensor draws were taken while the physics ran.
    pub draw_ahead: bool,
    /// What the loop decided, for comparing transports and groupings on the same seeds:
    /// successful episodes, recovered and dampened environment-steps, and a SHA-256 of every
    /// recorded score's bits (alea, then epis).
    pub successes: usize,
    pub recovered: usize,
    pub dampened: usize,
    pub scores_sha256: String,
}

/// Host bytes that one row of `bench kernels` holds at the least: the benchmark's inputs and
/// outputs and the CPU backend's per-row buffers (a lower bound, for refusing sizes that cannot
/// fit before allocating them).
pub fn kernels_host_bytes_per_row(spec: &EngineSpec) -> usize {
    let (od, ad, d) = (spec.obs_dim, spec.act_dim, spec.obs_model.dim());
    // inputs (obs, recovered, prev, act); the passes' outputs (alea and epis twice, actions);
    // the step's (alea, epis, actions); the CPU backend's (ensemble input, prediction, used
    // observation, policy output); the step's two flags
    let floats = (3 * od + ad) + (4 + ad) + (2 + ad) + (d + ad) + d + od + ad;
    4 * floats + 2
}

/// A "Key:  value kB" field of a Linux /proc file's text, in kB.
fn proc_kb(text: &str, key: &str) -> Option<u64> {
    text.lines().find(|l| l.starts_with(key))?.split_whitespace().nth(1)?.parse().ok()
}

/// Memory available to new allocations without swapping (Linux's MemAvailable), bytes; `None`
/// where it cannot be read.
pub fn available_memory_bytes() -> Option<u64> {
    proc_kb(&std::fs::read_to_string("/proc/meminfo").ok()?, "MemAvailable:").map(|kb| kb * 1024)
}

/// Resident and peak resident memory of this process, MiB (Linux; 0 elsewhere).
pub fn host_memory_mib() -> (f64, f64) {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let mib = |k: &str| proc_kb(&s, k).map_or(0.0, |kb| kb as f64 / 1024.0);
    (mib("VmRSS:"), mib("VmHWM:"))
}

/// The Decomposed loop under the compound condition for `steps` steps on `n` environments,
/// split into one group per (worker, backend) pair, the groups' physics and scoring overlapped
/// (one group: the plain loop); `draw_ahead` takes the sensor draws while the physics runs
/// (None: only where the physics is off the host's cores).
#[allow(clippy::too_many_arguments)]
pub fn bench_pipeline_at(
    physics: &mut [&mut dyn crate::worker::Physics],
    backends: &mut [Box<dyn ScoringBackend>],
    tau_alea: f32,
    tau_epis: f32,
    n: usize,
    steps: usize,
    seed: u64,
    draw_ahead: Option<bool>,
) -> Result<PipelineRow> {
    use crate::method::Method;
    use crate::method::Recovery;
    use crate::rollout::{run_episodes_grouped, Condition, Controller, TriageController};
    let groups = backends.len();
    let name = crate::placement::groups_label(backends);
    let device: u64 = backends.iter().map(|b| b.device_bytes()).sum();
    let gates = Method::Decomposed.gates(tau_alea, tau_epis, 0.3);
    let mut ctls: Vec<TriageController<'_>> = backends.iter_mut().map(|b| TriageController::new(b.as_mut(), gates, Recovery::Oracle { samples: 5 })).collect();
    ctls.iter_mut().for_each(|c| c.draw_ahead = draw_ahead);
    let cond = Condition::parse("compound")?;
    let per_group = n.div_ceil(groups);
    let mut refs: Vec<&mut dyn Controller> = ctls.iter_mut().map(|c| c as &mut dyn Controller).collect();
    let o = run_episodes_grouped(physics, &mut refs, &cond, n, per_group, steps, seed, |_, _| {})?;
    drop(refs);
    let sensor_s: f64 = ctls.iter().map(|c| c.sensor_s).sum();
    let record = o.record.clone().unwrap_or_default();
    let score_s: f64 = ctls.iter().map(|c| c.score_s).sum();
    let device_s: Option<f64> = ctls.iter().map(|c| c.device_s).sum();
    let split: Option<crate::backend::HostSplit> = ctls.iter().map(|c| c.host_split).sum();
    let per = |s: f64| 1e3 * s / steps as f64;
    let (rss, peak) = host_memory_mib();
    Ok(PipelineRow {
        backend: name,
        physics: physics[0].info().backend.clone(),
        n,
        steps,
        wall_s: o.wall_s,
        env_steps_per_s: o.env_steps_per_s,
        stepping_env_steps_per_s: (n * steps) as f64 / (o.wall_s - o.reset_s).max(f64::MIN_POSITIVE),
        physics_ms: per(o.physics_s),
        // the worker stepped while the host drew ahead: from the send to the observation's
        // arrival is the worker call plus the draws ahead (an upper bound where the draws outlast
        // the physics)
        transfer_ms: per((o.worker_call_s + o.ahead_s - o.physics_s).max(0.0)),
        sensor_ms: per(sensor_s),
        sensor_ahead_ms: per(o.ahead_s),
        scoring_policy_ms: per(score_s),
        scoring_device_ms: device_s.map(per),
        scoring_upload_ms: split.map(|h| per(h.upload_s)),
        scoring_submit_ms: split.map(|h| per(h.submit_s)),
        scoring_wait_ms: split.map(|h| per(h.wait_s)),
        scoring_read_ms: split.map(|h| per(h.read_s)),
        bookkeeping_ms: per(o.controller_s - sensor_s - score_s),
        reset_ms: per(o.reset_s),
        reset_other_ms: per(o.wall_s - o.controller_s - o.worker_call_s - o.ahead_s),
        host_rss_mib: rss,
        host_peak_mib: peak,
        device_buffers_mib: device as f64 / (1 << 20) as f64,
        placements: Vec::new(),
        transport: String::new(),
        draw_ahead: draw_ahead.unwrap_or(!physics[0].on_host_cores()),
        successes: o.successes,
        recovered: record.recovered,
        dampened: record.dampened,
        scores_sha256: {
            use sha2::Digest;
            let mut h = sha2::Sha256::new();
            for v in record.alea.iter().chain(&record.epis) {
                h.update(v.to_bits().to_le_bytes());
            }
            h.finalize().iter().map(|b| format!("{b:02x}")).collect()
        },
    })
}

/// A Markdown table of pipeline rows.
pub fn pipeline_table(rows: &[PipelineRow]) -> String {
    let mut s = String::from(
        "| backend | physics | transport | draw ahead | N | env-steps/s | env-steps/s stepping (no resets) | physics ms | transfer ms | sensor ms | sensor drawn ahead ms | scoring+policy ms | of which GPU ms | host: upload / submit / wait / read ms | bookkeeping ms | reset/other ms (of which resets) | host RSS MiB (peak) | device buffers MiB | successes | recovered / dampened | scores SHA-256 |\n|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|\n",
    );
    for r in rows {
        let dev = r.scoring_device_ms.map(|d| format!("{d:.2}")).unwrap_or_else(|| "-".into());
        let host = match (r.scoring_upload_ms, r.scoring_submit_ms, r.scoring_wait_ms, r.scoring_read_ms) {
            (Some(u), Some(s), Some(w), Some(rd)) => format!("{u:.2} / {s:.2} / {w:.2} / {rd:.2}"),
            _ => "-".into(),
        };
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:.0} | {:.0} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {dev} | {host} | {:.2} | {:.2} ({:.2}) | {:.0} ({:.0}) | {:.1} | {} | {} / {} | {} |\n",
            r.backend, r.physics, r.transport, if r.draw_ahead { "yes" } else { "no" }, r.n, r.env_steps_per_s, r.stepping_env_steps_per_s, r.physics_ms, r.transfer_ms, r.sensor_ms, r.sensor_ahead_ms, r.scoring_policy_ms, r.bookkeeping_ms, r.reset_other_ms, r.reset_ms, r.host_rss_mib, r.host_peak_mib, r.device_buffers_mib,
            r.successes, r.recovered, r.dampened, &r.scores_sha256[..16.min(r.scores_sha256.len())]
        ));
    }
    s
}
