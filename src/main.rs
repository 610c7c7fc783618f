//! `triage`: the command-line front end of the TRIAGE engine.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;
use triage::bench::{self, Repeats};
use triage::gpu::{GpuOptions, Tiles};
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
    Evaluate {
        /// Experiment file.
        #[arg(long, default_value = "experiments/table1.toml")]
        experiment: PathBuf,
        /// Calibration bundle (created with default settings if missing).
        #[arg(long, default_value_os_t = triage::calibration::default_bundle_dir())]
        bundle: PathBuf,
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
        /// Override the experiment's parallel environments.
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
        /// Physics backend of the workers: mujoco (CPU) or mjx (JAX, for a GPU).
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
        /// Physics backend of the worker: mujoco (CPU) or mjx (JAX, for a GPU).
        #[arg(long, value_enum, default_value_t = PhysicsKind::Mujoco)]
        physics: PhysicsKind,
        #[command(flatten)]
        worker: WorkerArgs,
        #[command(flatten)]
        gpu: GpuArgs,
    },
    /// Run the frozen policy with no intervention over episodes under named conditions and
    /// report its success rate with a 95% Wilson interval.
    Rollout {
        /// Policy weights (its manifest `.json` must sit beside them).
        #[arg(long, default_value_os_t = triage::policy::default_path())]
        policy: PathBuf,
        /// Conditions: nominal; sensor<k> (noise at k x the task's sigmas; sensor = sensor1),
        /// sensor-arm<k>, sensor-fingers<k>, sensor-cube<k> (one group of entries); mass<k>
        /// (cube mass x k; mass = mass2), friction<k>; A+B, two of them from different groups
        /// (sensor0.45+mass5); compound (sensor+mass2), compound-<shift> (sensor+<shift>).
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
struct AdapterArgs {
    /// Use the adapter whose name contains this text (case-insensitive), e.g. H100 or llvmpipe.
    #[arg(long)]
    adapter: Option<String>,
    /// Accept a software adapter (Mesa lavapipe/llvmpipe) when no hardware GPU exists.
    #[arg(long, default_value_t = false)]
    allow_software: bool,
}

#[derive(Args, Clone)]
struct GpuArgs {
    #[command(flatten)]
    pick: AdapterArgs,
    /// The dense layers' kernels (each value is described below); auto picks per adapter: the
    /// H100's per-layer, per-batch rules (`h100`) on hardware, `software` on a software adapter.
    #[arg(long, value_enum, default_value_t = Tiles::Auto)]
    tiles: Tiles,
    /// Build the WGSL with wgpu's runtime checks (index clamping of workgroup and private
    /// arrays, loop bounding, integer-division checks). Off by default: the shaders' indices
    /// are in range by construction, and on an H100 the checks cost 1.2-1.8x in kernel time.
    #[arg(long, default_value_t = false)]
    checked_shaders: bool,
    /// Wait for each readback by polling in a busy loop instead of blocking (lower latency per
    /// call, one host core busy while the GPU works): 42 us instead of 70 us for an empty call
    /// on an H100, off by default because it takes a core from the CPU backend and the worker.
    #[arg(long, default_value_t = false)]
    spin_wait: bool,
    /// Encode each step's GPU work when the step is called, not ahead while the worker steps the
    /// physics (the build before stop 44, for comparison): the same results, with the encoding
    /// back on the loop's path (on an H100, submitting took 0.21-0.24 ms a step this way against
    /// 0.10-0.11 encoded ahead)
    #[arg(long, default_value_t = false)]
    encode_late: bool,
    /// A GPU timestamp after every dispatch: `bench kernels` then adds each dispatch's device
    /// time in the step (needs timestamps inside passes; Vulkan adapters usually have them).
    /// Each timestamp adds about 7 us of device time on an H100.
    #[arg(long, default_value_t = false)]
    profile: bool,
    /// Run the ensemble's last layer per member, then the epistemic kernel, instead of the
    /// one-dispatch head that folds both (the older path, kept for comparison and for MLPs the
    /// head cannot take).
    #[arg(long, default_value_t = false)]
    split_head: bool,
    /// The ensemble head computes every output of the mean prediction on every call (by
    /// default a call that wants only the scores computes the outputs in the reliable dims G,
    /// the only ones the epistemic score reads; the prediction, where asked for, has them all)
    #[arg(long, default_value_t = false)]
    head_all_outputs: bool,
    /// The batch size from which the Mahalanobis score runs one invocation per environment
    /// instead of one lane per active dim [default: 32768 on a hardware adapter (where an H100
    /// measured the two equal; the lane kernel is faster below, the other above), 0 on a software one]
    #[arg(long)]
    mahal_rows_from: Option<usize>,
    /// The 128 x 128 vec4 kernel's k-step: 8 (half the workgroup memory of 16, so more
    /// workgroups fit an SM; one vec4 of each tile per invocation and k-step; with the loop
    /// written out 12.5% faster on the 256x256 layer at 65536 rows on an H100), or 16
    #[arg(long, default_value_t = triage::gpu::VEC4_K_STEP, value_parser = clap::value_parser!(u32).range(8..=16))]
    vec4_k_step: u32,
    /// Write out the 128 x 128 kernels' k loop over a tile (calls with constant offsets)
    /// instead of leaving its unrolling to the driver's compiler; `false` keeps the loop
    #[arg(long, default_value_t = triage::gpu::WIDE_UNROLL, action = clap::ArgAction::Set)]
    wide_unroll: bool,
    /// The 128 x 128 vec4 kernel reads each k-step's tiles at the step's start instead of
    /// during the previous step's products (fewer registers held across them)
    #[arg(long, default_value_t = false)]
    vec4_no_prefetch: bool,
    /// The 128 x 128 vec4 kernel with two sets of tiles in workgroup memory, one barrier a
    /// k-step instead of two (needs --vec4-k-step 8)
    #[arg(long, default_value_t = false)]
    vec4_double_buffer: bool,
    /// Write out (four k at a time) the 64 x 64 vec4-read kernels' k loop over a tile
    #[arg(long, default_value_t = false)]
    small4_unroll: bool,
    /// With the h100 rules (--tiles auto on a hardware adapter, or h100): the layers they send
    /// to the 128 x 128 vec4 kernel go to the 128 x 256 one instead (8 x 16 outputs an
    /// invocation), where it pads no more columns (the ensemble's 256-wide layers); 1.9x slower
    /// on an H100, so off
    #[arg(long, default_value_t = false)]
    vec4_wide_cols: bool,
    /// With the h100 rules: the layers they send to the 128 x 128 vec4 kernel go to the tall one
    /// instead (256 x 128 tiles, 512 invocations of the same 8 x 8 block, so that the driver can
    /// give an invocation at most 128 registers); needs workgroups of 512 invocations. 4.5%
    /// slower on the 256x256 layer on an H200, which already runs two 128 x 128 workgroups an SM
    #[arg(long, default_value_t = false)]
    vec4_tall: bool,
    /// With the h100 rules: keep the single-set 128 x 128 vec4 kernel at every size (by default
    /// its layers take the two-set build, one barrier a k-step, from 65536 rows: 1.3% faster
    /// there on an H100, 18% slower at 16384)
    #[arg(long, default_value_t = false)]
    vec4_single_buffer: bool,
    /// The 16-row ensemble head walks its inputs member by member, two vec4s a step, every
    /// read of a step issued before its products (instead of one vec4 a step with a test for
    /// the member's end in each); 3% slower on an H200, so off
    #[arg(long, default_value_t = false)]
    head_unroll: bool,
    /// Build the kernels without zeroing their workgroup memory when each workgroup starts
    /// (WebGPU's rule, kept by default; every kernel writes its workgroup memory before it reads it)
    #[arg(long, default_value_t = false)]
    no_workgroup_zeroing: bool,
    /// The batch size from which the ensemble's last hidden layer runs with the head's products
    /// on its tiles (`dense_vec4_head`: the hidden layer never goes to memory; a second kernel
    /// adds the tiles' partial sums) [default: never: 6% slower at 65536 rows on an H200, 25%
    /// at 4096]
    #[arg(long)]
    head_fused_rows_from: Option<usize>,
    /// The batch size from which the ensemble head runs with its weights broadcast
    /// (`ensemble_head_bcast`: 128 rows a workgroup, hidden tile and weights staged in workgroup
    /// memory, each group of 32 invocations on 9 output columns, at most 36 outputs) [default: 256 on a software
    /// adapter (lavapipe measured it 25-31% faster there from 256 rows), never on a hardware one
    /// (on an H100 the scores pass was 1-2.5% slower with it at 16384-65536 rows, 39% at 4096)]
    #[arg(long)]
    head_bcast_rows_from: Option<usize>,
    /// The batch size from which the layers the h100 rules send to a vec4 kernel (64+ inputs,
    /// 128+ outputs: the ensemble's 256x256 layer, the policy's 256x128) and the ensemble head
    /// (hidden width a multiple of 16, at most 48 outputs) run on tensor cores (`dense_coop`,
    /// `ensemble_head_coop`: 16 x 16 x 16 cooperative matrices of f16 into f32, each f32 operand
    /// split into two f16, meant to keep float32-level accuracy; inputs beyond ±65504
    /// give non-finite outputs). Needs an adapter with wgpu's experimental cooperative matrices,
    /// f16 and subgroups of 32 (NVIDIA through Vulkan; `triage adapters` says); elsewhere it is an
    /// error. Experimental: on an H100 and an H200 (stop 40) its outputs missed the GPU parity
    /// test's float32 tolerance (errors about 5e-4 of the outputs' rms, 30-40x the tolerance),
    /// and on the H200 a variant of it ran slower than the default kernels (65536 rows: scores
    /// 2286 against 2052 us); with each k-step's products added outside the tensor cores (since
    /// stop 40) it still missed on an H100 (stop 41: 12x the tolerance) [default: never]
    #[arg(long)]
    tensor_split_rows_from: Option<usize>,
    /// Build one pipeline per dense kernel that reads each layer's activation at run time (a
    /// switch between every two outputs), instead of one per kernel and activation with the
    /// activation a constant of the build (the default); for comparison
    #[arg(long, default_value_t = false)]
    runtime_activation: bool,
}

impl GpuArgs {
    fn options(&self) -> GpuOptions {
        if self.tensor_split_rows_from.is_some() {
            static WARNED: std::sync::Once = std::sync::Once::new();
            WARNED.call_once(|| {
                eprintln!(
                    "warning: --tensor-split-rows-from is experimental: on an H100 and an H200 its outputs missed float32 \
                     parity with the CPU backend (errors about 5e-4 of the outputs' rms) and, where timed, ran slower than the \
                     default kernels (on an H100 it still missed with its accumulation changed, stop 41); use it to experiment, not for results"
                )
            });
        }
        GpuOptions {
            adapter: self.pick.adapter.clone(),
            allow_software: self.pick.allow_software,
            members_per_dispatch: None,
            tiles: self.tiles,
            auto_vec4_rows: None,
            pci_bus_id: None,
            checked_shaders: self.checked_shaders,
            spin_wait: self.spin_wait,
            encode_late: self.encode_late,
            max_groups: None,
            profile: self.profile,
            split_head: self.split_head,
            head_all_outputs: self.head_all_outputs,
            mahal_rows_from: self.mahal_rows_from,
            vec4_k_step: Some(self.vec4_k_step),
            wide_unroll: Some(self.wide_unroll),
            vec4_no_prefetch: self.vec4_no_prefetch,
            vec4_double_buffer: self.vec4_double_buffer,
            small4_unroll: self.small4_unroll,
            vec4_wide_cols: self.vec4_wide_cols,
            vec4_tall: self.vec4_tall,
            vec4_single_buffer: self.vec4_single_buffer,
            head_unroll: self.head_unroll,
            no_workgroup_zeroing: self.no_workgroup_zeroing,
            head_fused_rows_from: self.head_fused_rows_from,
            head_bcast_rows_from: self.head_bcast_rows_from,
            tensor_split_rows_from: self.tensor_split_rows_from,
            runtime_activation: self.runtime_activation,
        }
    }
}

#[derive(Subcommand)]
enum BenchCmd {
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
        /// Physics backend of the worker: mujoco (CPU) or mjx (JAX, for a GPU).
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
        #[command(flatten)]
        out: OutputArgs,
    },
}

#[derive(Args, Clone)]
struct OutputArgs {
    /// Write the rows as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write the Markdown table here as well as printing it.
    #[arg(long)]
    markdown: Option<PathBuf>,
}

#[derive(Args, Clone)]
struct PlaceArgs {
    /// Groups of environments in flight at once (per GPU with --gpus), each with its own worker
    /// and backend: one group's physics runs while the host scores another (1: the plain loop).
    /// Batch b goes to group b mod G, so results equal the plain loop's. With several groups
    /// the per-stage times overlap and add up to more than the wall time.
    #[arg(long, default_value_t = 1)]
    groups: usize,
    /// Spread the groups over several GPUs of this host: `all`, or a comma list of indices
    /// (as `triage adapters` numbers the GPUs) or PCI bus ids. Each GPU gets its own worker
    /// (CUDA_VISIBLE_DEVICES) and wgpu adapter (matched by bus id); results are merged here.
    #[arg(long)]
    gpus: Option<String>,
}

impl PlaceArgs {
    fn placements(&self) -> Result<Vec<triage::placement::Placement>> {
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
    /// How observations and actions cross: shm (a file both processes map, under /dev/shm;
    /// falls back to pipe where it cannot be made), pipe (in the frames), or device (GPU
    /// buffers the scoring backend exports and the MJX worker maps through CUDA, so that
    /// neither array reaches host memory: --backend gpu on Vulkan, --physics mjx, an NVIDIA
    /// card; the grouped commands only: evaluate and bench pipeline).
    #[arg(long, value_enum, default_value_t = triage::worker::Transport::Shm)]
    transport: triage::worker::Transport,
}

impl WorkerArgs {
    /// Options of a worker for `physics` that applies `action_mode` (the policy's).
    fn options(&self, physics: PhysicsKind, action_mode: triage::worker::ActionMode) -> WorkerOptions {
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

/// Vanilla (alpha 0) or Dampen-only episodes of the policy on `backend` under `c`, with a
/// progress line and a result line on stderr; `run` is (episodes, envs, steps, seed).
fn policy_run(
    w: &mut Worker,
    b: &mut dyn triage::ScoringBackend,
    c: &triage::rollout::Condition,
    alpha: f32,
    run: (usize, usize, usize, u64),
    prefix: &str,
) -> Result<triage::rollout::Outcome> {
    let (episodes, envs, steps, seed) = run;
    let label = if alpha == 0.0 { c.name.clone() } else { format!("{}, dampened {alpha}", c.name) };
    let o = triage::rollout::run_policy(w, b, c, alpha, episodes, envs, steps, seed, |d, t| eprint!("\r  {prefix}{label}: {d}/{t} episodes"))
        .with_context(|| format!("condition {label}"))?;
    eprintln!(
        "\r  {prefix}{label}: success {:.1}% [{:.1}, {:.1}] over {} episodes ({} invalid), {:.0} env-steps/s",
        100.0 * o.success_rate,
        100.0 * o.ci95.0,
        100.0 * o.ci95.1,
        o.episodes,
        o.invalid,
        o.env_steps_per_s
    );
    Ok(o)
}

/// The task's policy (36 observations, 8 actions) at `path`.
fn load_policy(path: &std::path::Path) -> Result<triage::policy::Policy> {
    triage::policy::load(path, 36, 8).with_context(|| format!("loading the policy {}", path.display()))
}

/// The policy at `policy` and the calibration bundle at `bundle` made with it (its sha256 checked).
fn load_calibrated(policy: &std::path::Path, bundle: &std::path::Path) -> Result<(triage::policy::Policy, triage::calibration::Bundle)> {
    let pol = load_policy(policy)?;
    let b = triage::calibration::load_bundle(bundle, 36, 8, Some(&pol.sha256))
        .with_context(|| format!("loading {} (run `triage calibrate` first)", bundle.display()))?;
    Ok((pol, b))
}

/// Prints to stdout; a closed pipe (e.g. `| head`) ends the output quietly instead of panicking.
fn emit(text: &str) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{text}").and_then(|_| out.flush());
}

/// Prints a table and writes it, and the rows as JSON, where asked.
fn report<T: serde::Serialize>(rows: &T, table: &str, out: OutputArgs) -> Result<()> {
    emit(table);
    if let Some(p) = out.json {
        std::fs::write(&p, serde_json::to_string_pretty(rows)?).with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(p) = out.markdown {
        std::fs::write(&p, table).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// Reports the rows a loop measured (`run`: how the loop ended). Where it stopped on an error
/// after some rows, those rows are printed and written as usual, the table saying where the loop
/// stopped, and the error is returned with where they went: nothing measured is lost.
fn report_rows<R: serde::Serialize>(rows: &[R], table: impl Fn(&[R]) -> String, out: OutputArgs, run: Result<()>) -> Result<()> {
    let e = match run {
        Ok(()) => return report(&rows, &table(rows), out),
        Err(e) if rows.is_empty() => return Err(e),
        Err(e) => e,
    };
    let written: Vec<String> = [&out.json, &out.markdown].into_iter().flatten().map(|p| p.display().to_string()).collect();
    let done = format!("{} row{}", rows.len(), if rows.len() == 1 { "" } else { "s" });
    let t = format!("{}\nStopped early, after {done}: {e:#}\n", table(rows));
    report(&rows, &t, out).context("writing the rows measured before the error")?;
    let at = if written.is_empty() {
        "printed above (add --json PATH to keep them)".to_string()
    } else {
        format!("printed and written to {}", written.join(" and "))
    };
    Err(e.context(format!("stopped after {done}, {at}")))
}

/// The Markdown table of `rollout`'s conditions.
fn rollout_table(rows: &[triage::rollout::Outcome]) -> String {
    let mut table = String::from(
        "| condition | alpha | episodes | success % | 95% Wilson interval | invalid | env-steps/s | wall s |\n|---|---:|---:|---:|---|---:|---:|---:|\n",
    );
    for o in rows {
        table.push_str(&format!(
            "| {} | {} | {} | {:.1} | [{:.1}, {:.1}] | {} | {:.0} | {:.1} |\n",
            o.condition,
            o.alpha,
            o.episodes,
            100.0 * o.success_rate,
            100.0 * o.ci95.0,
            100.0 * o.ci95.1,
            o.invalid,
            o.env_steps_per_s,
            o.wall_s
        ));
    }
    table
}

fn parse_shard(s: &str) -> std::result::Result<(usize, usize), String> {
    let (i, n) = s.split_once('/').ok_or_else(|| format!("'{s}': write the shard as I/N, e.g. 0/4"))?;
    let (i, n): (usize, usize) =
        (i.trim().parse().map_err(|_| format!("'{i}' is not a number"))?, n.trim().parse().map_err(|_| format!("'{n}' is not a number"))?);
    if n == 0 || i >= n {
        return Err(format!("shard {i}/{n}: need 0 <= I < N"));
    }
    Ok((i, n))
}

fn default_machine() -> String {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let host = std::fs::read_to_string("/etc/hostname").unwrap_or_default().trim().to_string();
    format!("{cores}-core CPU host {host}")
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
                emit(&format!("no adapters found (WGPU_BACKEND={})", std::env::var("WGPU_BACKEND").unwrap_or_else(|_| "unset".into())));
            }
            for a in &list {
                emit(&format!("{a}{}", if a.software { "  [software]" } else { "" }));
            }
            let gpus = triage::gpu::gpu_devices_from(&list);
            if !gpus.is_empty() {
                emit("GPUs for --gpus (index: name, PCI bus id, CUDA index under CUDA_DEVICE_ORDER=PCI_BUS_ID):");
                for (i, g) in gpus.iter().enumerate() {
                    emit(&format!("  {i}: {}, {}, CUDA {}", g.name, g.pci_bus_id, g.cuda_index.map(|c| c.to_string()).unwrap_or_else(|| "-".into())));
                }
            }
            if !list.is_empty() {
                let offer = GpuOptions { allow_software: true, ..Default::default() };
                match triage::gpu::tensor_cores_offered(&offer) {
                    Ok(()) => emit("tensor cores (--tensor-split-rows-from): offered by the default adapter"),
                    Err(e) => emit(&format!("tensor cores: not offered ({e})")),
                }
            }
            Ok(())
        }
        Cmd::Bench(BenchCmd::Kernels {
            sizes,
            backends,
            warmup,
            settle_s,
            settle_max_s,
            min_reps,
            budget_s,
            seed,
            bundle,
            policy,
            dispatches_json,
            out,
            gpu,
        }) => {
            if sizes.is_empty() || sizes.contains(&0) {
                bail!("--sizes needs positive batch sizes");
            }
            for (flag, v) in [("--budget-s", budget_s), ("--settle-s", settle_s), ("--settle-max-s", settle_max_s)] {
                if !(v.is_finite() && (0.0..=86400.0).contains(&v)) {
                    bail!("{flag} must be a number of seconds from 0 to 86400, not {v}");
                }
            }
            let rep = Repeats { warmup, min_reps: min_reps.max(1), max_reps: 200, budget: std::time::Duration::from_secs_f64(budget_s) };
            let cap = *sizes.iter().max().unwrap();
            let spec = match &bundle {
                None => bench::default_spec(seed),
                Some(dir) => {
                    let (pol, b) = load_calibrated(&policy, dir).context("--bundle (leave it out for random weights of the default shapes)")?;
                    eprintln!("bench: the models of {}: {} reliable dims of {} active", dir.display(), b.manifest.reliable.len(), b.obs_model.dim());
                    b.spec(&pol.mlp)
                }
            };
            let need = cap as u64 * bench::kernels_host_bytes_per_row(&spec) as u64;
            if let Some(avail) = bench::available_memory_bytes().filter(|&a| need > a) {
                let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
                bail!(
                    "--sizes: {cap} rows need at least {:.1} GiB of host memory for the benchmark's buffers, and {:.1} GiB is available; use smaller sizes",
                    gib(need),
                    gib(avail)
                );
            }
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
            let mut dispatches = Vec::new();
            let run = (|| -> Result<()> {
                for kind in kinds {
                    let spec = spec.clone();
                    let o = if kind == BackendKind::Gpu && opts.adapter.is_none() { GpuOptions { allow_software: true, ..opts.clone() } } else { opts.clone() };
                    let mut backend = triage::make_backend(kind, spec, cap, &o).with_context(|| format!("creating the {kind:?} backend"))?;
                    eprintln!("bench: {}", backend.name());
                    if settle_s > 0.0 {
                        let secs = |s: f64| std::time::Duration::from_secs_f64(s);
                        let s = bench::settle(backend.as_mut(), cap, seed, secs(settle_s), secs(settle_max_s.max(settle_s)))
                            .context("settling before the first cell")?;
                        eprintln!(
                            "bench: settled with {} steps of {cap} rows in {:.1} s: median step {:.1} us in the first window, {:.1} us in the last",
                            s.steps, s.seconds, s.first_us, s.last_us
                        );
                    }
                    for &n in &sizes {
                        let r = bench::bench_backend_at(backend.as_mut(), n, rep, seed).with_context(|| format!("N = {n}"))?;
                        for x in &r.rows {
                            eprintln!("  N={:>6} {:<20} {:>12.1} us  {:>8.1} GFLOP/s", x.n, x.pass, x.median_us, x.gflops);
                        }
                        rows.extend(r.rows);
                        dispatches.extend(r.dispatches);
                    }
                }
                Ok(())
            })();
            if gpu.profile && dispatches.is_empty() && run.is_ok() {
                eprintln!("bench: --profile gave no per-dispatch times (no GPU backend ran, or its adapter has no timestamps)");
            }
            // a failing write of the dispatches is reported beside the run's (or the rows') own
            // error, never in place of it; the kernel rows are still printed and written, and a
            // run that finished is not reported as stopped early
            let write_error = dispatches_json.filter(|_| run.is_ok() || !dispatches.is_empty()).and_then(|p| {
                serde_json::to_string_pretty(&dispatches)
                    .map_err(anyhow::Error::from)
                    .and_then(|s| std::fs::write(&p, s).map_err(anyhow::Error::from))
                    .with_context(|| format!("writing the per-dispatch times to {}", p.display()))
                    .err()
            });
            let table = |rows: &[bench::KernelRow]| {
                let mut table = bench::kernel_table(rows);
                if !dispatches.is_empty() {
                    table.push_str(&bench::dispatch_table(&dispatches, "step in the loop"));
                }
                table
            };
            match (write_error, report_rows(&rows, table, out, run)) {
                // the run or the rows' writes failed too: the dispatches' error is shown, that one returned
                (Some(w), Err(e)) => {
                    eprintln!("bench: {w:#}");
                    Err(e)
                }
                (Some(w), Ok(())) => Err(w.context("the kernel rows were printed and written as asked")),
                (None, reported) => reported,
            }
        }
        Cmd::Calibrate {
            policy,
            out,
            transitions,
            envs,
            steps,
            seed,
            m_a,
            m_e,
            runtime_steps,
            members,
            hidden,
            activation,
            epochs,
            batch,
            lr,
            patience,
            no_augmentation,
            backend,
            worker,
            gpu,
        } => {
            if transitions == 0 || envs == 0 || steps == 0 || runtime_steps < 2 || members == 0 {
                bail!("--transitions, --envs, --steps, --members must be positive and --runtime-steps at least 2");
            }
            triage::model::Activation::parse(&activation)?;
            let pol = load_policy(&policy)?;
            let cfg = triage::calibration::CalibrationConfig {
                transitions,
                envs,
                steps,
                seed,
                m_a,
                m_e,
                runtime_steps,
                heldout_fraction: 0.1,
                val_fraction: 0.05,
                ensemble: triage::epistemic::EnsembleTraining {
                    members,
                    hidden,
                    activation,
                    epochs,
                    batch,
                    lr,
                    patience,
                    seed,
                    augmentation: !no_augmentation,
                },
            };
            let mut w = Worker::spawn(&worker.options(PhysicsKind::Mujoco, pol.action_mode())).context("starting the worker")?;
            let python = triage::worker::resolve_python(worker.python.as_deref())?;
            let opts = gpu.options();
            let mut mk = |spec: triage::model::EngineSpec, cap: usize| triage::make_backend(backend, spec, cap, &opts);
            let b = triage::calibration::calibrate(&cfg, &pol, &mut w, &python, &mut mk, &out).context("calibration")?;
            w.close().context("closing the worker")?;
            emit(&triage::calibration::describe(&out, &b));
            Ok(())
        }
        Cmd::Merge { experiment, from, results, machine } => {
            let exp = triage::evaluate::Experiment::load(&experiment)?;
            let cells = triage::evaluate::merge_shards(&exp, &from, &results)?;
            let dir = triage::evaluate::results_dir(&results, &exp);
            triage::report::write_all(&dir, &exp, &cells, &format!("{machine} (merged from {} shard results)", from.len()))?;
            eprintln!("merge: {} cells into {}", cells.len(), dir.display());
            emit(&std::fs::read_to_string(dir.join("summary.md"))?);
            Ok(())
        }
        Cmd::Evaluate { experiment, bundle, policy, results, resume, shard, episodes, envs, steps, machine, backend, physics, place, worker, gpu } => {
            let mut exp = triage::evaluate::Experiment::load(&experiment)?;
            if let Some(e) = episodes {
                exp.episodes = e;
            }
            if let Some(e) = envs {
                exp.envs = e;
            }
            if let Some(e) = steps {
                exp.steps = e;
            }
            exp.validate()?;
            let places = place.placements()?;
            let pol = load_policy(&policy)?;
            if !bundle.join("manifest.json").exists() {
                eprintln!("evaluate: no calibration bundle at {}; calibrating first with the defaults of `triage calibrate`", bundle.display());
                let status = std::process::Command::new(std::env::current_exe()?)
                    .args(["calibrate", "--out"])
                    .arg(&bundle)
                    .arg("--policy")
                    .arg(&policy)
                    .args([
                        "--backend",
                        match backend {
                            BackendKind::Cpu => "cpu",
                            BackendKind::Gpu => "gpu",
                            BackendKind::Auto => "auto",
                        },
                    ])
                    .status()
                    .context("running triage calibrate")?;
                if !status.success() {
                    bail!("calibration failed ({status})");
                }
            }
            let b = triage::calibration::load_bundle(&bundle, 36, 8, Some(&pol.sha256)).with_context(|| format!("loading {}", bundle.display()))?;
            let t = &b.manifest.thresholds;
            let tau_alea = t.q95_alea * exp.m_a;
            let tau_epis = if exp.offline_threshold { t.q95_epis_offline } else { t.q95_epis_runtime } * exp.m_e;
            let (mut bes, mut ws) =
                triage::placement::spawn_groups(&places, backend, &b.spec(&pol.mlp), exp.envs, &gpu.options(), &worker.options(physics, pol.action_mode()))
                    .context("creating the groups' backends and workers")?;
            let scoring = triage::placement::groups_label(&bes);
            eprintln!("evaluate: {} on {scoring}, {} physics; tau_alea {tau_alea:.4}, tau_epis {tau_epis:.5}", exp.name, physics.as_str());
            let dir = triage::evaluate::results_dir(&results, &exp);
            let cdir = dir.join("cells");
            std::fs::create_dir_all(&cdir).with_context(|| format!("creating {}", cdir.display()))?;
            let all = exp.cells();
            let keys: Vec<_> = match shard {
                Some((i, n)) => all.into_iter().enumerate().filter(|(k, _)| k % n == i).map(|(_, c)| c).collect(),
                None => all,
            };
            let t0 = std::time::Instant::now();
            for (i, k) in keys.iter().enumerate() {
                let path = cdir.join(k.file_name());
                if resume && path.exists() {
                    eprintln!("  cell {}/{} {} / {} / alpha {}: finished earlier, kept", i + 1, keys.len(), k.method.key(), k.condition, k.alpha);
                    continue;
                }
                let ts = std::time::Instant::now();
                let mut brefs: Vec<&mut dyn triage::ScoringBackend> = bes.iter_mut().map(|b| b.as_mut() as &mut dyn triage::ScoringBackend).collect();
                let mut wrefs: Vec<&mut dyn triage::worker::Physics> = ws.iter_mut().map(|w| w as &mut dyn triage::worker::Physics).collect();
                let cell = triage::evaluate::run_cell(&exp, k, &mut brefs, &mut wrefs, tau_alea, tau_epis, |d, n| {
                    eprint!(
                        "\r  cell {}/{} {} / {} / alpha {}: {d}/{n} episodes, {:.1} episodes/s   ",
                        i + 1,
                        keys.len(),
                        k.method.key(),
                        k.condition,
                        k.alpha,
                        d as f64 / ts.elapsed().as_secs_f64().max(1e-9)
                    );
                })
                .with_context(|| format!("cell {} / {}", k.method.key(), k.condition))?;
                eprintln!(
                    "\r  cell {}/{} {} / {} / alpha {}: success {:.1}%, alea trig {:.1}%, epis trig {:.1}%, {:.0} s            ",
                    i + 1,
                    keys.len(),
                    k.method.key(),
                    k.condition,
                    k.alpha,
                    100.0 * cell.success_rate,
                    100.0 * cell.alea_trigger_rate,
                    100.0 * cell.epis_trigger_rate,
                    cell.wall_s
                );
                triage::evaluate::write_atomic(&path, serde_json::to_string(&cell)?.as_bytes())?;
            }
            for w in ws {
                w.close().context("closing a worker")?;
            }
            if let Some((i, n)) = shard {
                eprintln!(
                    "evaluate: shard {i}/{n} wrote {} cells to {} in {:.0} s; combine the shards with `triage merge`",
                    keys.len(),
                    cdir.display(),
                    t0.elapsed().as_secs_f64()
                );
                return Ok(());
            }
            let cells = triage::evaluate::load_cells(&dir, &exp);
            triage::report::write_all(&dir, &exp, &cells, &format!("{machine}, scoring on {scoring}"))?;
            eprintln!("evaluate: {} cells in {:.0} s; wrote {}", cells.len(), t0.elapsed().as_secs_f64(), dir.display());
            emit(&std::fs::read_to_string(dir.join("summary.md"))?);
            Ok(())
        }
        Cmd::Inspect { dir } => {
            let b = triage::calibration::load_bundle(&dir, 36, 8, None).with_context(|| format!("loading {}", dir.display()))?;
            emit(&triage::calibration::describe(&dir, &b));
            Ok(())
        }
        Cmd::Score { bundle, input, backend, out, batch, gpu } => {
            let b = triage::calibration::load_bundle(&bundle, 36, 8, None).with_context(|| format!("loading {}", bundle.display()))?;
            let data = triage::calibration::CalData::load(&input, 36, 8).with_context(|| format!("reading {}", input.display()))?;
            let n = data.len(36);
            if data.obs.iter().chain(&data.act).chain(&data.next_obs).any(|v| !v.is_finite()) {
                bail!("{} contains NaN or infinite values; remove those rows first", input.display());
            }
            let probe = triage::model::Mlp::random(
                &[36, 1, 8],
                triage::model::Activation::Identity,
                triage::model::Activation::Identity,
                &mut <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0),
            );
            let mut be = triage::make_backend(backend, b.spec(&probe), batch.max(1).min(n.max(1)), &gpu.options())?;
            eprintln!("score: {n} transitions on {}", be.name());
            let (alea, epis) = triage::calibration::score(be.as_mut(), &data)?;
            let mut t = std::collections::BTreeMap::new();
            t.insert("alea".to_string(), (alea, vec![n]));
            t.insert("epis".to_string(), (epis, vec![n]));
            triage::tensors::write_f32(&out, &t).with_context(|| format!("writing {}", out.display()))?;
            eprintln!("score: wrote {}", out.display());
            Ok(())
        }
        Cmd::Robustness { experiment, results, episodes, envs, machine, backend, physics, worker, gpu } => {
            let mut exp = triage::robustness::RobustnessExperiment::load(&experiment)?;
            exp.episodes = episodes.unwrap_or(exp.episodes);
            exp.envs = envs.unwrap_or(exp.envs);
            exp.validate().with_context(|| format!("{} with the overrides", experiment.display()))?;
            let runs = exp.runs()?;
            let dir = results.join(&exp.name);
            let command = format!("triage robustness --experiment {} --physics {} --episodes {}", experiment.display(), physics.as_str(), exp.episodes);
            let mut rows = Vec::new();
            for entry in &exp.policies {
                let pol = load_policy(&entry.path)?;
                let spec = triage::model::EngineSpec::policy_only(pol.mlp.clone());
                let mut b = triage::make_backend(backend, spec, exp.envs, &gpu.options()).context("creating the scoring backend")?;
                eprintln!(
                    "robustness: {} ({}, {} mode, sha256 {}), backend {}",
                    entry.label,
                    entry.path.display(),
                    pol.action_mode().as_str(),
                    &pol.sha256[..12],
                    b.name()
                );
                let mut w = Worker::spawn(&worker.options(physics, pol.action_mode())).context("starting the worker")?;
                let mut outcomes = Vec::new();
                for (i, (c, alpha)) in runs.iter().enumerate() {
                    let o = policy_run(&mut w, b.as_mut(), c, *alpha, (exp.episodes, exp.envs, exp.steps, exp.seed), &format!("[{}/{}] ", i + 1, runs.len()))
                        .with_context(|| entry.label.clone())?;
                    outcomes.push((c.clone(), *alpha, o));
                }
                w.close().context("closing the worker")?;
                rows.extend(triage::robustness::measured(&exp, &entry.label, &outcomes));
                // what is measured so far stays written, should a later policy fail
                triage::robustness::write_all(&dir, &exp, &rows, &machine, &command).with_context(|| format!("writing {}", dir.display()))?;
            }
            emit(&triage::robustness::summary(&exp, &rows, &machine, &command));
            eprintln!("robustness: wrote {}", dir.display());
            Ok(())
        }
        Cmd::Rollout { policy, conditions, alphas, episodes, envs, steps, seed, backend, physics, worker, gpu, out } => {
            let conds = conditions.iter().map(|c| triage::rollout::Condition::parse(c)).collect::<Result<Vec<_>, _>>()?;
            let pol = load_policy(&policy)?;
            let spec = triage::model::EngineSpec::policy_only(pol.mlp.clone());
            let mut b = triage::make_backend(backend, spec, envs, &gpu.options()).context("creating the scoring backend")?;
            eprintln!("rollout: policy {} (sha256 {}), backend {}", policy.display(), &pol.sha256[..12], b.name());
            let mut w = Worker::spawn(&worker.options(physics, pol.action_mode())).context("starting the worker")?;
            let mut rows = Vec::new();
            let run = (|| -> Result<()> {
                for c in &conds {
                    for &alpha in &alphas {
                        rows.push(policy_run(&mut w, b.as_mut(), c, alpha, (episodes, envs, steps, seed), "")?);
                    }
                }
                w.close().context("closing the worker")
            })();
            report_rows(&rows, rollout_table, out, run)
        }
        Cmd::Bench(BenchCmd::Pipeline { sizes, steps, bundle, policy, backend, physics, seed, draw_ahead, place, worker, gpu, out }) => {
            if sizes.is_empty() || sizes.contains(&0) || steps < 2 {
                bail!("--sizes needs positive batch sizes and --steps at least 2");
            }
            let places = place.placements()?;
            let (pol, b) = load_calibrated(&policy, &bundle)?;
            let t = &b.manifest.thresholds;
            let cap = sizes.iter().max().unwrap().div_ceil(places.len());
            let (mut bes, mut ws) =
                triage::placement::spawn_groups(&places, backend, &b.spec(&pol.mlp), cap, &gpu.options(), &worker.options(physics, pol.action_mode()))
                    .context("creating the groups' backends and workers")?;
            eprintln!("bench pipeline: {} group(s) of {} with {} workers", places.len(), bes[0].name(), physics.as_str());
            for p in places.iter().filter(|p| p.pci_bus_id.is_some()) {
                eprintln!("  group on {}", p.label);
            }
            let mut rows = Vec::new();
            let run = (|| -> Result<()> {
                for &n in &sizes {
                    let mut wr: Vec<&mut dyn triage::worker::Physics> = ws.iter_mut().map(|w| w as &mut dyn triage::worker::Physics).collect();
                    // an untimed short run first (MJX compiles per batch size)
                    bench::bench_pipeline_at(&mut wr, &mut bes, t.tau_alea, t.tau_epis, n, 2, seed, draw_ahead)
                        .with_context(|| format!("N = {n} (warm-up)"))?;
                    let mut r =
                        bench::bench_pipeline_at(&mut wr, &mut bes, t.tau_alea, t.tau_epis, n, steps, seed, draw_ahead).with_context(|| format!("N = {n}"))?;
                    r.placements = places.iter().map(|p| p.label.clone()).collect();
                    r.transport = ws[0].transport().as_str().to_string();
                    eprintln!("  N={:>6} {:>9.0} env-steps/s, {:.0} without resets (physics {:.2} ms, transfer {:.2} ms, sensor {:.2} ms (+{:.2} ahead), scoring+policy {:.2} ms per step)", n, r.env_steps_per_s, r.stepping_env_steps_per_s, r.physics_ms, r.transfer_ms, r.sensor_ms, r.sensor_ahead_ms, r.scoring_policy_ms);
                    rows.push(r);
                }
                for w in ws.drain(..) {
                    w.close().context("closing a worker")?;
                }
                Ok(())
            })();
            report_rows(&rows, bench::pipeline_table, out, run)
        }
        Cmd::Bench(BenchCmd::Memory { sizes_mib, probes, per_submission, warmup, min_reps, budget_s, pick, checked_shaders, out }) => {
            if sizes_mib.is_empty() || sizes_mib.contains(&0) {
                bail!("--sizes-mib needs positive sizes");
            }
            if probes.is_empty() || per_submission == 0 {
                bail!("--probes needs at least one probe and --per-submission at least 1");
            }
            if !(budget_s.is_finite() && (0.0..=86400.0).contains(&budget_s)) {
                bail!("--budget-s must be a number of seconds from 0 to 86400, not {budget_s}");
            }
            let rep = Repeats { warmup, min_reps: min_reps.max(1), max_reps: 200, budget: std::time::Duration::from_secs_f64(budget_s) };
            let opts = GpuOptions { adapter: pick.adapter, allow_software: pick.allow_software, checked_shaders, ..Default::default() };
            let rows = triage::bandwidth::bench_memory(&opts, &sizes_mib, &probes, rep, per_submission).context("bench memory")?;
            report(&rows, &triage::bandwidth::bandwidth_table(&rows), out)
        }
        Cmd::Bench(BenchCmd::Physics { physics, sizes, steps, warmup_steps, seed, worker, out }) => {
            if sizes.is_empty() || sizes.contains(&0) || steps == 0 {
                bail!("--sizes needs positive batch sizes and --steps a positive count");
            }
            let mut rows = Vec::new();
            let run = (|| -> Result<()> {
                for kind in physics {
                    let mut w = Worker::spawn(&worker.options(kind, Default::default())).with_context(|| format!("starting the {} worker", kind.as_str()))?;
                    eprintln!("bench physics: worker {} ({} threads)", kind.as_str(), triage::worker::Physics::info(&w).threads);
                    for &n in &sizes {
                        let r = bench::bench_physics_at(&mut w, n, steps, warmup_steps, seed).with_context(|| format!("{} at N = {n}", kind.as_str()))?;
                        eprintln!("  N={:>6} {:>10.0} env-steps/s (warm-up {:.1} s, {} invalid)", n, r.env_steps_per_s, r.warmup_s, r.invalid_envs);
                        rows.push(r);
                    }
                    w.close().context("closing the worker")?;
                }
                Ok(())
            })();
            report_rows(&rows, bench::physics_table, out, run)
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// The defaults that `--help` states in words are the library's constants.
    #[test]
    fn help_states_the_library_defaults() {
        let mut cli = super::Cli::command();
        let kernels = cli.find_subcommand_mut("bench").and_then(|b| b.find_subcommand_mut("kernels")).expect("bench kernels exists");
        let help = kernels.render_long_help().to_string();
        for (what, v) in [("--mahal-rows-from", triage::gpu::MAHAL_ROWS_FROM), ("--head-bcast-rows-from", triage::gpu::HEAD_BCAST_ROWS_FROM_SOFTWARE)] {
            let at = help.find(what).unwrap_or_else(|| panic!("{what} missing from the help"));
            let text = &help[at..help[at..].find("\n\n").map_or(help.len(), |e| at + e)];
            assert!(text.contains(&format!("[default: {v} ")), "{what}'s help does not state {v}: {text}");
        }
    }
}
