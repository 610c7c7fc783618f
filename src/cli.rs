//! Every flag of `triage`, in one place: the commands, their options and defaults (what
//! `--help` shows), and the option groups several commands share.

use anyhow::{bail, Result};
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;
use triage::gpu::{GpuOptions, Tiles};
use triage::worker::{PhysicsKind, WorkerOptions};
use triage::BackendKind;

#[derive(Parser)]
#[command(name = "triage", version, about = "TRIAGE engine: batched aleatoric/epistemic uncertainty scoring and routing around a frozen robot policy")]
pub(crate) struct Cli {
    #[command(subcommand)]
    pub(crate) cmd: Cmd,
}

#[derive(Subcommand)]
pub(crate) enum Cmd {
    /// List the GPU adapters wgpu finds (honours WGPU_BACKEND=vulkan|gl|...).
    Adapters,
    /// Benchmarks; each prints a table and can write JSON.
    #[command(subcommand)]
    Bench(BenchCmd),
    /// Calibrate the uncertainty layer for a policy: nominal data, the Mahalanobis model, the
    /// noise-augmented dynamics ensemble (trained in python_env/), reliable dims, runtime and
    /// offline thresholds; writes a bundle directory.
    Calibrate {
        /// Policy weights; the manifest (.json) must sit beside them.
        #[arg(long, default_value_os_t = triage::policy::default_path())]
        policy: PathBuf,
        /// Bundle directory to write.
        #[arg(long, default_value_os_t = triage::calibration::default_bundle_dir())]
        out: PathBuf,
        /// Nominal transitions to collect (N_cal).
        #[arg(long, default_value_t = 256_000)]
        transitions: usize,
        /// Parallel environments for collection and the runtime calibration.
        #[arg(long, default_value_t = 1024)]
        envs: usize,
        /// Control steps per collection episode.
        #[arg(long, default_value_t = 250)]
        steps: usize,
        /// Seed of resets, sensor noise and actions.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Aleatoric threshold multiplier m_a.
        #[arg(long, default_value_t = 1.0)]
        m_a: f32,
        /// Epistemic threshold multiplier m_e.
        #[arg(long, default_value_t = 1.5)]
        m_e: f32,
        /// Closed-loop nominal steps of the runtime calibration (T_cal).
        #[arg(long, default_value_t = 300)]
        runtime_steps: usize,
        /// Ensemble members K.
        #[arg(long, default_value_t = 5)]
        members: usize,
        /// Hidden widths of each member.
        #[arg(long, value_delimiter = ',', default_value = "256,256")]
        hidden: Vec<usize>,
        /// Hidden activation of the members (silu, elu, relu, tanh).
        #[arg(long, default_value = "silu")]
        activation: String,
        /// Most training epochs (early stopping on the validation split ends sooner).
        #[arg(long, default_value_t = 12)]
        epochs: usize,
        /// Batch size.
        #[arg(long, default_value_t = 1024)]
        batch: usize,
        /// Adam learning rate of the ensemble.
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        /// Epochs without validation improvement before a member stops.
        #[arg(long, default_value_t = 3)]
        patience: usize,
        /// Train on clean inputs only (no noise augmentation), for comparisons.
        #[arg(long, default_value_t = false)]
        no_augmentation: bool,
        /// Intervention-aware calibration: the data collection dampens at random onsets and
        /// durations (alphas 0.15, 0.3, 0.5; a stretch every 40 steps on average, 1 to 40 steps
        /// long), and so do the runtime threshold's rollouts (alpha 0.3). Write it to
        /// experiments/bundles/aware for experiments with `calibration = "aware"`.
        #[arg(long, default_value_t = false)]
        interventions: bool,
        /// Scoring backend: cpu, gpu, or auto (the GPU when a hardware adapter exists).
        #[arg(long, value_enum, default_value_t = BackendKind::Auto)]
        backend: BackendKind,
        #[command(flatten)]
        worker: WorkerArgs,
        #[command(flatten)]
        gpu: GpuArgs,
    },
    /// Run an experiment: methods x conditions (x alphas) cells of episodes, each written
    /// atomically under the results folder, then summary.md, cells.csv, metrics.json and plots.
    /// Calibrates first when the bundle does not exist.
    #[command(after_long_help = triage::evaluate::help())]
    Evaluate {
        /// Experiment file.
        #[arg(long, default_value = "experiments/table1.toml")]
        experiment: PathBuf,
        /// Calibration bundle, created with the defaults of `triage calibrate` if missing
        /// [default: experiments/bundles/default; experiments/bundles/aware, intervention-aware,
        /// for an experiment with calibration = "aware"].
        #[arg(long)]
        bundle: Option<PathBuf>,
        /// Policy weights; the manifest (.json) must sit beside them.
        #[arg(long, default_value_os_t = triage::policy::default_path())]
        policy: PathBuf,
        /// Results root: outputs go to <root>/<experiment name>/.
        #[arg(long, default_value = "experiments/results")]
        results: PathBuf,
        /// Keep finished cells of an earlier, interrupted run and run only the others.
        #[arg(long, default_value_t = false)]
        resume: bool,
        /// Run only shard I of N (cells k with k mod N = I, 0-based), writing its cells and no
        /// report; combine the shards with `triage merge`. Shards are independent processes,
        /// e.g. the tasks of a Slurm job array (experiments/slurm/evaluate_array.sh).
        #[arg(long, value_parser = parse_shard)]
        shard: Option<(usize, usize)>,
        /// Override the experiment's episodes per cell.
        #[arg(long)]
        episodes: Option<usize>,
        /// Environments stepped at once per group: the population that the cells' episodes
        /// fill, each environment with its cell's method, alpha and condition (default: the
        /// experiment's `envs`, else every episode still to run, at most 32768). An episode's
        /// numbers do not depend on it.
        #[arg(long)]
        envs: Option<usize>,
        /// Override the experiment's steps per episode.
        #[arg(long)]
        steps: Option<usize>,
        /// A label for the machine, written into the reports.
        #[arg(long, default_value_t = default_machine())]
        machine: String,
        /// Scoring backend: cpu, gpu, or auto (the GPU when a hardware adapter exists).
        #[arg(long, value_enum, default_value_t = BackendKind::Auto)]
        backend: BackendKind,
        /// Physics backend of the workers: mujoco (CPU), or MJX for a GPU: mjx (Warp's
        /// implementation where warp-lang and a CUDA GPU are found, else JAX's), mjx-jax or
        /// mjx-warp. MJX keeps its compiled programs in ~/.cache/triage/{xla,warp}
        /// ($XDG_CACHE_HOME/triage), so a second run skips the compile.
        #[arg(long, value_enum, default_value_t = PhysicsKind::Mujoco)]
        physics: PhysicsKind,
        #[command(flatten)]
        place: PlaceArgs,
        #[command(flatten)]
        worker: WorkerArgs,
        #[command(flatten)]
        gpu: GpuArgs,
    },
    /// Combine the cells of sharded runs (`evaluate --shard I/N`) into the reports an unsharded
    /// run writes; refuses missing or conflicting cells.
    Merge {
        /// Experiment file the shards ran.
        #[arg(long, default_value = "experiments/table1.toml")]
        experiment: PathBuf,
        /// Results roots of the shards (each holds <name>/cells/).
        #[arg(long = "from", required = true, num_args = 1..)]
        from: Vec<PathBuf>,
        /// Results root to write the merged outputs to.
        #[arg(long, default_value = "experiments/results")]
        results: PathBuf,
        #[arg(long, default_value_t = default_machine())]
        machine: String,
    },
    /// Print a calibration bundle for a person.
    Inspect {
        /// Bundle directory.
        dir: PathBuf,
    },
    /// Score recorded transitions (safetensors with obs, act, next_obs): writes alea (of
    /// next_obs) and epis (of obs, act -> next_obs) per row.
    Score {
        /// Calibration bundle directory (`triage calibrate` writes it).
        #[arg(long)]
        bundle: PathBuf,
        /// Transitions to score: safetensors with obs, act, next_obs.
        #[arg(long)]
        input: PathBuf,
        /// Scoring backend: cpu, gpu, or auto (the GPU when a hardware adapter exists).
        #[arg(long, value_enum, default_value_t = BackendKind::Cpu)]
        backend: BackendKind,
        /// Output safetensors file with alea and epis.
        #[arg(long)]
        out: PathBuf,
        /// Batch size for scoring.
        #[arg(long, default_value_t = 4096)]
        batch: usize,
        #[command(flatten)]
        gpu: GpuArgs,
    },
    /// The frozen policies' robustness curves: Vanilla's success against sensor noise, cube mass
    /// and friction severities, and Dampen-only's against alpha, one curve per policy of the
    /// experiment file; writes robustness.json, robustness.csv, summary.md and one SVG per axis
    /// to <results>/<name>/.
    Robustness {
        /// Experiment file (policies by path, the axes' values, episodes per point).
        #[arg(long, default_value = "experiments/robustness.toml")]
        experiment: PathBuf,
        /// Results root: outputs go to <root>/<experiment name>/.
        #[arg(long, default_value = "experiments/results")]
        results: PathBuf,
        /// Override the experiment's episodes per point.
        #[arg(long)]
        episodes: Option<usize>,
        /// Override the experiment's parallel environments.
        #[arg(long)]
        envs: Option<usize>,
        /// A label for the machine, written into the reports.
        #[arg(long, default_value_t = default_machine())]
        machine: String,
        /// Scoring backend running the policy: cpu, gpu, or auto.
        #[arg(long, value_enum, default_value_t = BackendKind::Auto)]
        backend: BackendKind,
        /// Physics backend of the worker: mujoco (CPU), mjx (for a GPU: Warp's implementation
        /// where it runs, else JAX's), mjx-jax or mjx-warp.
        #[arg(long, value_enum, default_value_t = PhysicsKind::Mujoco)]
        physics: PhysicsKind,
        #[command(flatten)]
        worker: WorkerArgs,
        #[command(flatten)]
        gpu: GpuArgs,
    },
    /// Run the frozen policy with no intervention over episodes under named conditions and
    /// report its success rate with a 95% Wilson interval.
    #[command(after_long_help = triage::perturb::help())]
    Rollout {
        /// Policy weights (its manifest `.json` must sit beside them).
        #[arg(long, default_value_os_t = triage::policy::default_path())]
        policy: PathBuf,
        /// Conditions: nominal, a perturbation with its severity (listed below: sensor<k>,
        /// occlusion<p>, dropout<p>, blur<k>, bias<b>, saltpepper<p>, mass<k>, friction<k>,
        /// gravity<k>, gain<k>, latency<k>, ood<s>, ...), two joined by '+' (sensor0.45+mass5),
        /// compound (sensor+mass2).
        #[arg(long, value_delimiter = ',', default_value = "nominal,sensor,mass2")]
        conditions: Vec<String>,
        /// Dampening factors: each condition also runs Dampen-only at each alpha > 0 (every
        /// action scaled by 1 - alpha); 0 is Vanilla.
        #[arg(long, value_delimiter = ',', default_value = "0")]
        alphas: Vec<f32>,
        /// Episodes per condition.
        #[arg(long, default_value_t = 1000)]
        episodes: usize,
        /// Parallel environments.
        #[arg(long, default_value_t = 500)]
        envs: usize,
        /// Control steps per episode.
        #[arg(long, default_value_t = 250)]
        steps: usize,
        /// Seed of resets, sensor noise and actions.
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
        #[command(flatten)]
        out: OutputArgs,
    },
}

/// Which adapter a GPU command takes.
#[derive(Args, Clone)]
pub(crate) struct AdapterArgs {
    /// Use the adapter whose name contains this text (case-insensitive), e.g. H100 or llvmpipe.
    #[arg(long)]
    pub(crate) adapter: Option<String>,
    /// Accept a software adapter (Mesa lavapipe/llvmpipe) when no hardware GPU exists.
    #[arg(long, default_value_t = false)]
    pub(crate) allow_software: bool,
}

#[derive(Args, Clone)]
pub(crate) struct GpuArgs {
    #[command(flatten)]
    pub(crate) pick: AdapterArgs,
    /// The dense layers' kernels (each value is described below); auto picks per adapter: the
    /// H100's per-layer, per-batch rules (`h100`) on hardware, `software` on a software adapter.
    #[arg(long, value_enum, default_value_t = Tiles::Auto)]
    pub(crate) tiles: Tiles,
    /// Build the WGSL with wgpu's runtime checks (index clamping of workgroup and private
    /// arrays, loop bounding, integer-division checks). Off by default: the shaders' indices
    /// are in range by construction, and on an H100 the checks cost 1.2-1.8x in kernel time.
    #[arg(long, default_value_t = false)]
    pub(crate) checked_shaders: bool,
    /// Wait for each readback by polling in a busy loop instead of blocking (lower latency per
    /// call, one host core busy while the GPU works): 42 us instead of 70 us for an empty call
    /// on an H100, off by default because it takes a core from the CPU backend and the worker.
    #[arg(long, default_value_t = false)]
    pub(crate) spin_wait: bool,
    /// A GPU timestamp after every dispatch: `bench kernels` then adds each dispatch's device
    /// time in the step (needs timestamps inside passes; Vulkan adapters usually have them).
    /// Each timestamp adds about 7 us of device time on an H100.
    #[arg(long, default_value_t = false)]
    pub(crate) profile: bool,
}

impl GpuArgs {
    pub(crate) fn options(&self) -> GpuOptions {
        GpuOptions {
            adapter: self.pick.adapter.clone(),
            allow_software: self.pick.allow_software,
            tiles: self.tiles,
            checked_shaders: self.checked_shaders,
            spin_wait: self.spin_wait,
            profile: self.profile,
            ..Default::default()
        }
    }
}

#[derive(Subcommand)]
pub(crate) enum BenchCmd {
    /// Microseconds per step of the aleatoric, ensemble+epistemic, both scores in one call
    /// (one submission on the GPU), policy passes and the whole fused step (upload to
    /// readback), with GFLOP/s, for the default shapes (36-dim observation,
    /// 35 active dims, 8-dim action, K = 5 members 2 x 256 SiLU, policy 36-256-128-64-8 ELU).
    Kernels {
        /// Batch sizes (environments); refused at once where the largest one's host buffers (about
        /// 1 KB a row in the default shapes) exceed the memory available.
        #[arg(long, value_delimiter = ',', default_value = "256,1024,4096,16384,65536")]
        sizes: Vec<usize>,
        /// Backends to measure: cpu, gpu (each must be available) or auto (every one present).
        #[arg(long, value_delimiter = ',', default_value = "auto")]
        backends: Vec<BackendKind>,
        /// Warm-up runs before timing.
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        /// Seconds of whole steps at the largest size before the first timed cell of each
        /// backend, so that a GPU that was idle reaches its clocks first (an H100 idles at 345
        /// MHz; without this the first sizes measured after a cold start came out up to 4x slow,
        /// and after 1 s of it still 20-40% slow); the steps then go on, in windows of 250 ms,
        /// while a window's median step time is more than 2% below the one before (0: none).
        #[arg(long, default_value_t = 1.0)]
        settle_s: f64,
        /// The most seconds the settling steps may take in all.
        #[arg(long, default_value_t = 10.0)]
        settle_max_s: f64,
        /// Minimum timed repetitions per cell.
        #[arg(long, default_value_t = 5)]
        min_reps: usize,
        /// Time budget per cell in seconds (repetitions continue up to 200 within it).
        #[arg(long, default_value_t = 1.5)]
        budget_s: f64,
        /// Seed of the random weights and inputs.
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Score this calibration bundle's models (with --policy's policy) instead of random
        /// weights of the default shapes: its reliable dims G and weights, as the JAX
        /// reference's scoring step loads them (the inputs stay random)
        #[arg(long)]
        bundle: Option<PathBuf>,
        /// The policy that goes with --bundle (its sha256 must be the bundle's)
        #[arg(long, default_value_os_t = triage::policy::default_path())]
        policy: PathBuf,
        /// With --profile: also write each dispatch's device time (JSON rows) here.
        #[arg(long)]
        dispatches_json: Option<PathBuf>,
        #[command(flatten)]
        out: OutputArgs,
        #[command(flatten)]
        gpu: GpuArgs,
    },
    /// The whole evaluation loop (Decomposed, compound condition) per stage: physics in the
    /// worker, transfer both ways, sensor model, scoring+policy (one fused backend step), and
    /// bookkeeping, with host memory and device buffer sizes.
    Pipeline {
        /// Batch sizes (environments).
        #[arg(long, value_delimiter = ',', default_value = "256,1024,4096,16384")]
        sizes: Vec<usize>,
        /// Control steps per measured episode.
        #[arg(long, default_value_t = 100)]
        steps: usize,
        /// Calibration bundle directory (`triage calibrate` writes it).
        #[arg(long, default_value_os_t = triage::calibration::default_bundle_dir())]
        bundle: PathBuf,
        /// Policy weights; the manifest (.json) must sit beside them.
        #[arg(long, default_value_os_t = triage::policy::default_path())]
        policy: PathBuf,
        /// Scoring backend: cpu, gpu, or auto (the GPU when a hardware adapter exists).
        #[arg(long, value_enum, default_value_t = BackendKind::Auto)]
        backend: BackendKind,
        /// Physics backend of the worker: mujoco (CPU), mjx (for a GPU: Warp's implementation
        /// where it runs, else JAX's), mjx-jax or mjx-warp.
        #[arg(long, value_enum, default_value_t = PhysicsKind::Mujoco)]
        physics: PhysicsKind,
        /// Seed of resets, sensor noise and actions.
        #[arg(long, default_value_t = 11)]
        seed: u64,
        /// Take each step's sensor draws while the worker steps the physics (same bits as
        /// drawing them on use). Default: yes for mjx (the host is idle while the GPU steps),
        /// no for mujoco (the draws would take cores from its thread pool).
        #[arg(long, action = clap::ArgAction::Set)]
        draw_ahead: Option<bool>,
        #[command(flatten)]
        place: PlaceArgs,
        #[command(flatten)]
        worker: WorkerArgs,
        #[command(flatten)]
        gpu: GpuArgs,
        #[command(flatten)]
        out: OutputArgs,
    },
    /// Memory bandwidth of the GPU through wgpu: plain kernels that write, read and copy one
    /// large buffer, the dense kernels' store pattern, and the queue's own copy, timed with GPU
    /// timestamps (GB/s counts the bytes read plus written). Each probe's output is checked
    /// against its closed form first. Tells what the card and driver give through wgpu from what
    /// the scoring kernels' access patterns give.
    Memory {
        /// Buffer sizes in MiB (320 MiB is the ensemble's hidden layer at 65536 rows: 5 members x
        /// 256 floats a row).
        #[arg(long, value_delimiter = ',', default_value = "64,320")]
        sizes_mib: Vec<u64>,
        /// Probes to run.
        #[arg(long, value_enum, value_delimiter = ',', default_value = "write,read,copy,tile-store,queue-copy")]
        probes: Vec<triage::bandwidth::Probe>,
        /// Repetitions of a probe in one submission (its time is the submission's over this).
        #[arg(long, default_value_t = 10)]
        per_submission: usize,
        /// Warm-up submissions before timing.
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        /// Minimum timed submissions per cell.
        #[arg(long, default_value_t = 5)]
        min_reps: usize,
        /// Time budget per cell in seconds (submissions continue up to 200 within it).
        #[arg(long, default_value_t = 1.0)]
        budget_s: f64,
        #[command(flatten)]
        pick: AdapterArgs,
        /// Build the probes with wgpu's runtime checks (index clamping, loop bounding).
        #[arg(long, default_value_t = false)]
        checked_shaders: bool,
        #[command(flatten)]
        out: OutputArgs,
    },
    /// Environment steps per second of the physics worker: full episodes of random actions
    /// (a moving arm), through the binary protocol, for each physics backend and batch size.
    Physics {
        /// Physics backends: mujoco (CPU thread pool), mjx, mjx-jax, mjx-warp (for a GPU).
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
        #[command(flatten)]
        out: OutputArgs,
    },
    /// Fuzzes the files a user hands over: random mutations of an experiment file, of a bundle's
    /// manifest (loaded as the whole bundle, from a temporary copy) and of a safetensors file
    /// (the shipped policy's weights); every case must be refused with an error or accepted as
    /// valid, and a panic is a failure (non-zero exit).
    Fuzz {
        /// Cases per parser.
        #[arg(long, default_value_t = 10_000)]
        cases: usize,
        /// Seed of the mutations.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// The experiment file to mutate.
        #[arg(long, default_value = "experiments/table1.toml")]
        experiment: PathBuf,
        /// The bundle whose manifest to mutate.
        #[arg(long, default_value_os_t = triage::calibration::default_bundle_dir())]
        bundle: PathBuf,
        /// The safetensors file to mutate.
        #[arg(long, default_value_os_t = triage::policy::default_path())]
        safetensors: PathBuf,
        #[command(flatten)]
        out: OutputArgs,
    },
}

#[derive(Args, Clone)]
pub(crate) struct OutputArgs {
    /// Write the rows as JSON here.
    #[arg(long)]
    pub(crate) json: Option<PathBuf>,
    /// Write the Markdown table here as well as printing it.
    #[arg(long)]
    pub(crate) markdown: Option<PathBuf>,
}

#[derive(Args, Clone)]
pub(crate) struct PlaceArgs {
    /// Groups of environments in flight at once (per GPU with --gpus), each with its own worker
    /// and backend: one group's physics runs while the host scores another (1: the plain loop).
    /// Batch b goes to group b mod G, so results equal the plain loop's. With several groups
    /// the per-stage times overlap and add up to more than the wall time.
    #[arg(long, default_value_t = 1)]
    pub(crate) groups: usize,
    /// Spread the groups over several GPUs of this host: `all`, or a comma list of indices
    /// (as `triage adapters` numbers the GPUs) or PCI bus ids. Each GPU gets its own worker
    /// (CUDA_VISIBLE_DEVICES) and wgpu adapter (matched by bus id); results are merged here.
    #[arg(long)]
    pub(crate) gpus: Option<String>,
}

impl PlaceArgs {
    pub(crate) fn placements(&self) -> Result<Vec<triage::placement::Placement>> {
        if self.groups == 0 {
            bail!("--groups must be at least 1");
        }
        let gpus = match &self.gpus {
            Some(arg) => triage::placement::parse_gpus(arg, &triage::gpu::gpu_devices())?,
            None => Vec::new(),
        };
        Ok(triage::placement::placements(&gpus, self.groups))
    }
}

#[derive(Args, Clone)]
pub(crate) struct WorkerArgs {
    /// Python interpreter for the worker (default: TRIAGE_PYTHON, else python_env/.venv, created on first use).
    #[arg(long)]
    pub(crate) python: Option<PathBuf>,
    /// Threads of the mujoco backend's pool (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub(crate) threads: usize,
    /// Seconds of silence after which the worker counts as hung.
    #[arg(long, default_value_t = 300.0)]
    pub(crate) worker_timeout: f64,
    /// How observations and actions cross: shm (a file both processes map, under /dev/shm;
    /// falls back to pipe where it cannot be made), pipe (in the frames), or device (GPU
    /// buffers the scoring backend exports and the MJX worker maps through CUDA, so that
    /// neither array reaches host memory: --backend gpu on Vulkan, --physics mjx, an NVIDIA
    /// card; the grouped commands only: evaluate and bench pipeline).
    #[arg(long, value_enum, default_value_t = triage::worker::Transport::Shm)]
    pub(crate) transport: triage::worker::Transport,
}

impl WorkerArgs {
    /// Options of a worker for `physics` that applies `action_mode` (the policy's).
    pub(crate) fn options(&self, physics: PhysicsKind, action_mode: triage::worker::ActionMode) -> WorkerOptions {
        WorkerOptions {
            action_mode,
            python: self.python.clone(),
            physics,
            threads: self.threads,
            timeout: std::time::Duration::from_secs_f64(self.worker_timeout),
            env: Vec::new(),
            transport: self.transport,
        }
    }
}

pub(crate) fn parse_shard(s: &str) -> std::result::Result<(usize, usize), String> {
    let (i, n) = s.split_once('/').ok_or_else(|| format!("'{s}': write the shard as I/N, e.g. 0/4"))?;
    let (i, n): (usize, usize) =
        (i.trim().parse().map_err(|_| format!("'{i}' is not a number"))?, n.trim().parse().map_err(|_| format!("'{n}' is not a number"))?);
    if n == 0 || i >= n {
        return Err(format!("shard {i}/{n}: need 0 <= I < N"));
    }
    Ok((i, n))
}

pub(crate) fn default_machine() -> String {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    format!("{cores}-core CPU host {}", triage::evaluate::host_name())
}
