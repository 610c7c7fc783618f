//! `triage`: the command-line front end of the TRIAGE engine.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;
use triage::bench::{self, Repeats};
use triage::gpu::GpuOptions;
use triage::worker::{PhysicsKind, Worker, WorkerOptions};
use triage::BackendKind;

#[derive(Parser)]
#[command(name = "triage", version, about = "TRIAGE engine: batched aleatoric/epistemic uncertainty scoring and routing around a frozen robot policy")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// List the GPU adapters wgpu finds (honours WGPU_BACKEND=vulkan|gl|...).
    Adapters,
    /// Benchmarks; each prints a table and can write JSON.
    #[command(subcommand)]
    Bench(BenchCmd),
    /// Run the frozen policy with no intervention over episodes under named conditions and
    /// report its success rate with a 95% Wilson interval.
    Rollout {
        /// Policy weights (its manifest `.json` must sit beside them).
        #[arg(long, default_value_os_t = triage::policy::default_path())]
        policy: PathBuf,
        /// Conditions: nominal, sensor, mass<k> (mass2), friction<k>, compound, compound-<shift>.
        #[arg(long, value_delimiter = ',', default_value = "nominal,sensor,mass2")]
        conditions: Vec<String>,
        /// Episodes per condition.
        #[arg(long, default_value_t = 1000)]
        episodes: usize,
        /// Parallel environments.
        #[arg(long, default_value_t = 500)]
        envs: usize,
        /// Control steps per episode.
        #[arg(long, default_value_t = 250)]
        steps: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Scoring backend running the policy.
        #[arg(long, value_enum, default_value_t = BackendKind::Auto)]
        backend: BackendKind,
        /// Physics backend of the worker.
        #[arg(long, value_enum, default_value_t = PhysicsKind::Mujoco)]
        physics: PhysicsKind,
        #[command(flatten)]
        worker: WorkerArgs,
        #[command(flatten)]
        gpu: GpuArgs,
        /// Write the outcomes as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write a Markdown table here.
        #[arg(long)]
        markdown: Option<PathBuf>,
    },
}

#[derive(Args, Clone)]
struct GpuArgs {
    /// Use the adapter whose name contains this text (case-insensitive), e.g. H100 or llvmpipe.
    #[arg(long)]
    adapter: Option<String>,
    /// Accept a software adapter (Mesa lavapipe/llvmpipe) when no hardware GPU exists.
    #[arg(long, default_value_t = false)]
    allow_software: bool,
    /// Run every MLP layer with the 64 x 64 tile kernel (default: 128 x 128 tiles for layers
    /// of 128 or more outputs).
    #[arg(long, default_value_t = false)]
    narrow_tiles: bool,
}

impl GpuArgs {
    fn options(&self) -> GpuOptions {
        GpuOptions { adapter: self.adapter.clone(), allow_software: self.allow_software, members_per_dispatch: None, narrow_only: self.narrow_tiles }
    }
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Microseconds per step of the aleatoric, ensemble+epistemic, policy passes and the whole
    /// fused step (upload to readback), with GFLOP/s, for the default shapes (36-dim observation,
    /// 35 active dims, 8-dim action, K = 5 members 2 x 256 SiLU, policy 36-256-128-64-8 ELU).
    Kernels {
        /// Batch sizes (environments).
        #[arg(long, value_delimiter = ',', default_value = "256,1024,4096,16384,65536")]
        sizes: Vec<usize>,
        /// Backends to measure: cpu, gpu (each must be available) or auto (every one present).
        #[arg(long, value_delimiter = ',', default_value = "auto")]
        backends: Vec<BackendKind>,
        /// Warm-up runs before timing.
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        /// Minimum timed repetitions per cell.
        #[arg(long, default_value_t = 5)]
        min_reps: usize,
        /// Time budget per cell in seconds (repetitions continue up to 200 within it).
        #[arg(long, default_value_t = 1.5)]
        budget_s: f64,
        /// Seed of the random weights and inputs.
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Write the rows as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write the Markdown table here as well as printing it.
        #[arg(long)]
        markdown: Option<PathBuf>,
        #[command(flatten)]
        gpu: GpuArgs,
    },
    /// Environment steps per second of the physics worker: full episodes of random actions
    /// (a moving arm), through the binary protocol, for each physics backend and batch size.
    Physics {
        /// Physics backends: mujoco (CPU thread pool) and/or mjx (JAX; meant for a GPU).
        #[arg(long, value_delimiter = ',', default_value = "mujoco")]
        physics: Vec<PhysicsKind>,
        /// Batch sizes (environments).
        #[arg(long, value_delimiter = ',', default_value = "256,1024,4096")]
        sizes: Vec<usize>,
        /// Control steps per timed episode (250 = one full 5 s episode).
        #[arg(long, default_value_t = 250)]
        steps: usize,
        /// Untimed steps first (MJX compiles its step for each batch size here).
        #[arg(long, default_value_t = 5)]
        warmup_steps: usize,
        /// Seed of the resets and the random actions.
        #[arg(long, default_value_t = 7)]
        seed: u64,
        #[command(flatten)]
        worker: WorkerArgs,
        /// Write the rows as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write the Markdown table here as well as printing it.
        #[arg(long)]
        markdown: Option<PathBuf>,
    },
}

#[derive(Args, Clone)]
struct WorkerArgs {
    /// Python interpreter for the worker (default: TRIAGE_PYTHON, else python_env/.venv, created on first use).
    #[arg(long)]
    python: Option<PathBuf>,
    /// Threads of the mujoco backend's pool (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Seconds of silence after which the worker counts as hung.
    #[arg(long, default_value_t = 300.0)]
    worker_timeout: f64,
}

impl WorkerArgs {
    fn options(&self, physics: PhysicsKind) -> WorkerOptions {
        WorkerOptions {
            python: self.python.clone(),
            physics,
            threads: self.threads,
            timeout: std::time::Duration::from_secs_f64(self.worker_timeout),
        }
    }
}

fn main() {
    if let Err(e) = run() {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Adapters => {
            let list = triage::gpu::list_adapters();
            if list.is_empty() {
                println!("no adapters found (WGPU_BACKEND={})", std::env::var("WGPU_BACKEND").unwrap_or_else(|_| "unset".into()));
            }
            for a in list {
                println!("{a}{}", if a.software { "  [software]" } else { "" });
            }
            Ok(())
        }
        Cmd::Bench(BenchCmd::Kernels { sizes, backends, warmup, min_reps, budget_s, seed, json, markdown, gpu }) => {
            if sizes.is_empty() || sizes.contains(&0) {
                bail!("--sizes needs positive batch sizes");
            }
            let rep = Repeats { warmup, min_reps: min_reps.max(1), max_reps: 200, budget: std::time::Duration::from_secs_f64(budget_s) };
            let cap = *sizes.iter().max().unwrap();
            let opts = gpu.options();
            let mut kinds = Vec::new();
            for b in backends {
                match b {
                    BackendKind::Auto => {
                        kinds.push(BackendKind::Cpu);
                        let any = GpuOptions { allow_software: true, ..opts.clone() };
                        match triage::gpu::select_adapter(&any) {
                            Ok(a) => {
                                eprintln!("bench: GPU adapter present: {}", a.get_info().name);
                                kinds.push(BackendKind::Gpu)
                            }
                            Err(e) => eprintln!("bench: no GPU backend ({e})"),
                        }
                    }
                    k => kinds.push(k),
                }
            }
            kinds.dedup();
            let mut rows = Vec::new();
            for kind in kinds {
                let spec = bench::default_spec(seed);
                let o = if kind == BackendKind::Gpu && opts.adapter.is_none() {
                    GpuOptions { allow_software: true, ..opts.clone() }
                } else {
                    opts.clone()
                };
                let mut backend = triage::make_backend(kind, spec, cap, &o).with_context(|| format!("creating the {kind:?} backend"))?;
                eprintln!("bench: {}", backend.name());
                for &n in &sizes {
                    let r = bench::bench_backend_at(backend.as_mut(), n, rep, seed).with_context(|| format!("N = {n}"))?;
                    for x in &r {
                        eprintln!("  N={:>6} {:<20} {:>12.1} us  {:>8.1} GFLOP/s", x.n, x.pass, x.median_us, x.gflops);
                    }
                    rows.extend(r);
                }
            }
            let table = bench::kernel_table(&rows);
            println!("{table}");
            if let Some(p) = json {
                std::fs::write(&p, serde_json::to_string_pretty(&rows)?).with_context(|| format!("writing {}", p.display()))?;
            }
            if let Some(p) = markdown {
                std::fs::write(&p, &table).with_context(|| format!("writing {}", p.display()))?;
            }
            Ok(())
        }
        Cmd::Rollout { policy, conditions, episodes, envs, steps, seed, backend, physics, worker, gpu, json, markdown } => {
            let conds = conditions.iter().map(|c| triage::rollout::Condition::parse(c)).collect::<Result<Vec<_>, _>>()?;
            let pol = triage::policy::load(&policy, 36, 8).with_context(|| format!("loading the policy {}", policy.display()))?;
            let spec = triage::model::EngineSpec::policy_only(pol.mlp.clone());
            let mut b = triage::make_backend(backend, spec, envs, &gpu.options()).context("creating the scoring backend")?;
            eprintln!("rollout: policy {} (sha256 {}), backend {}", policy.display(), &pol.sha256[..12], b.name());
            let mut w = Worker::spawn(&worker.options(physics)).context("starting the worker")?;
            let mut rows = Vec::new();
            for c in &conds {
                let mut ctl = triage::rollout::PolicyOnly::new(b.as_mut());
                let o = triage::rollout::run_episodes(&mut w, &mut ctl, c, episodes, envs, steps, seed, |d, t| eprint!("\r  {}: {d}/{t} episodes", c.name))
                    .with_context(|| format!("condition {}", c.name))?;
                eprintln!("\r  {}: success {:.1}% [{:.1}, {:.1}] over {} episodes ({} invalid), {:.0} env-steps/s", c.name, 100.0 * o.success_rate, 100.0 * o.ci95.0, 100.0 * o.ci95.1, o.episodes, o.invalid, o.env_steps_per_s);
                rows.push(o);
            }
            w.close().context("closing the worker")?;
            let mut table = String::from("| condition | episodes | success % | 95% Wilson interval | invalid | env-steps/s | wall s |\n|---|---:|---:|---|---:|---:|---:|\n");
            for o in &rows {
                table.push_str(&format!("| {} | {} | {:.1} | [{:.1}, {:.1}] | {} | {:.0} | {:.1} |\n", o.condition, o.episodes, 100.0 * o.success_rate, 100.0 * o.ci95.0, 100.0 * o.ci95.1, o.invalid, o.env_steps_per_s, o.wall_s));
            }
            println!("{table}");
            if let Some(p) = json {
                std::fs::write(&p, serde_json::to_string_pretty(&rows)?).with_context(|| format!("writing {}", p.display()))?;
            }
            if let Some(p) = markdown {
                std::fs::write(&p, &table).with_context(|| format!("writing {}", p.display()))?;
            }
            Ok(())
        }
        Cmd::Bench(BenchCmd::Physics { physics, sizes, steps, warmup_steps, seed, worker, json, markdown }) => {
            if sizes.is_empty() || sizes.contains(&0) || steps == 0 {
                bail!("--sizes needs positive batch sizes and --steps a positive count");
            }
            let mut rows = Vec::new();
            for kind in physics {
                let mut w = Worker::spawn(&worker.options(kind)).with_context(|| format!("starting the {} worker", kind.as_str()))?;
                eprintln!("bench physics: worker {} ({} threads)", kind.as_str(), triage::worker::Physics::info(&w).threads);
                for &n in &sizes {
                    let r = bench::bench_physics_at(&mut w, n, steps, warmup_steps, seed).with_context(|| format!("{} at N = {n}", kind.as_str()))?;
                    eprintln!("  N={:>6} {:>10.0} env-steps/s (warm-up {:.1} s, {} invalid)", n, r.env_steps_per_s, r.warmup_s, r.invalid_envs);
                    rows.push(r);
                }
                w.close().context("closing the worker")?;
            }
            let table = bench::physics_table(&rows);
            println!("{table}");
            if let Some(p) = json {
                std::fs::write(&p, serde_json::to_string_pretty(&rows)?).with_context(|| format!("writing {}", p.display()))?;
            }
            if let Some(p) = markdown {
                std::fs::write(&p, &table).with_context(|| format!("writing {}", p.display()))?;
            }
            Ok(())
        }
    }
}
