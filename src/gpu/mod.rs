//! The GPU scoring backend: WGSL compute shaders through wgpu.
//!
//! Everything is allocated once at creation: the weights are uploaded once into a single
//! storage buffer, every intermediate has a buffer sized for the capacity, every dispatch has
//! its own bind group and parameter block. A step is one queue submission (the uploads, all
//! dispatches and one copy into a staging buffer) and one mapped readback.
//!
//! - [`adapter`]: listing and choosing adapters, opening a device;
//! - [`kernels`]: the dense kernels and the rules that choose one per layer and batch size;
//! - [`layers`]: each MLP layer's dispatch, with the kernels it may run on;
//! - [`pack`]: the weights in one buffer and the kernels' parameter blocks;
//! - [`pipelines`]: buffers, pipelines and bind groups;
//! - [`encode`]: a call's dispatches, its submission and readback;
//! - [`shared`]: the buffers shared with the physics worker.

mod adapter;
mod encode;
mod kernels;
mod layers;
mod pack;
mod pipelines;
mod shared;

pub use adapter::{gpu_devices, gpu_devices_from, list_adapters, normalise_pci_bus_id, select_adapter, AdapterSummary, GpuDevice, VENDOR_NVIDIA};
pub(crate) use adapter::{map_for_reading, open_device, summary, Faults};
pub use kernels::{Tiles, AUTO_VEC4_ROWS, HEAD_BCAST_ROWS_FROM_SOFTWARE, MAHAL_ROWS_FROM};
pub(crate) use pipelines::{bind, pipeline, ShaderBuild};
pub use shared::SharedTap;

use crate::backend::{check_aleatoric, check_epistemic, check_policy, check_rows, check_step, ScoringBackend, SharedStepInput, StepInput, StepOutput};
use crate::error::{Result, TriageError};
use crate::model::{EngineSpec, Mlp};
use encode::{Encoded, Timer, TIMESTAMP_BYTES};
use kernels::DB_SHARED_BYTES;
use layers::{LayerBuilder, LayerPass};
use pack::{head_fits, pack_head, stack_layers, HeadParams, HeadWeights, MiscParams, Packer, WEIGHT_TAIL};
use pipelines::{storage, uniform};

const MLP_WGSL: &str = include_str!("../../shaders/mlp.wgsl");
const DENSE_WGSL: &str = include_str!("../../shaders/dense.wgsl");
const COMMON_WGSL: &str = include_str!("../../shaders/common.wgsl");
const SCORES_WGSL: &str = include_str!("../../shaders/scores.wgsl");
const GATES_WGSL: &str = include_str!("../../shaders/gates.wgsl");
const SHARED_WGSL: &str = include_str!("../../shaders/shared.wgsl");
const HEAD_WGSL: &str = include_str!("../../shaders/head.wgsl");

/// Largest number of active dims the Mahalanobis kernel holds per invocation.
pub const MAX_ACTIVE_DIMS: usize = 64;
/// Invocations of a workgroup of the element-wise gate kernels.
const LINEAR_GROUP: u32 = 64;
/// Environments per workgroup of the epistemic and lane Mahalanobis kernels (one lane per active dim each).
const SCORE_ROWS: u32 = 4;
/// Environments per workgroup of the per-environment Mahalanobis kernel (MROWS in scores.wgsl).
const MAHAL_ROWS: u32 = 64;
/// Environments per workgroup of the 16-row ensemble head (`ensemble_head`).
const HEAD_ROWS: u32 = 16;
/// Environments per workgroup of the broadcast head (`ensemble_head_bcast`), and the most
/// output quads it covers (4 groups of 9 columns).
const HEAD_BCAST_ROWS: u32 = 128;
const HEAD_BCAST_MAX_QUADS: usize = 9;
/// Workgroups of one dispatch of the striding kernels (Vulkan guarantees 65535 per dimension).
const MAX_GROUPS: u32 = 65535;
/// With `profile`, at most this many dispatches of one call get their own timestamp.
const MAX_MARKS: u32 = 255;

/// Floats of one environment's record in the step's packed output: alea, epis, the gate flags,
/// then a' (`act_dim`).
const fn packed_row(act_dim: usize) -> usize {
    3 + act_dim
}

/// How to choose the adapter and run on it. The fields after `profile` move the kernels'
/// switch points, so that the tests run every kernel at small batch sizes.
#[derive(Debug, Clone, Default)]
pub struct GpuOptions {
    /// Case-insensitive substring of the adapter's name (e.g. `H100`, `llvmpipe`).
    pub adapter: Option<String>,
    /// Accept a software adapter (lavapipe/llvmpipe, WARP) when no hardware one exists.
    pub allow_software: bool,
    /// The adapter on this PCI bus id (any spelling [`normalise_pci_bus_id`] reads): how one
    /// host with several GPUs gives each its own backend.
    pub pci_bus_id: Option<String>,
    /// At most this many ensemble members per dispatch (default: as many as the adapter's
    /// storage-binding limit allows at the capacity).
    pub members_per_dispatch: Option<usize>,
    /// The dense layers' kernels.
    pub tiles: Tiles,
    /// Build the shaders with wgpu's runtime checks (index clamping of workgroup and private
    /// arrays, loop bounding, integer-division checks). Off by default: every index is in
    /// range by construction, and the checks cost 1.2-1.8x in kernel time on an H100.
    pub checked_shaders: bool,
    /// Wait for each readback by polling in a busy loop instead of blocking (lower latency per
    /// call, one host core busy while the GPU works).
    pub spin_wait: bool,
    /// A GPU timestamp after every dispatch, so that `last_profile` says where a call's device
    /// time goes. Needs an adapter with timestamps inside passes; each timestamp costs about
    /// 7 us of device time on an H100, so the dispatches' times come out that much high.
    pub profile: bool,
    /// Run the ensemble's last layer per member and the epistemic kernel after it, instead of
    /// the one-dispatch head (`ensemble_head`): the path of ensembles split over dispatches.
    pub split_head: bool,
    /// With `Tiles::H100`, the batch size from which layers switch to their large-batch kernel
    /// (default [`AUTO_VEC4_ROWS`]).
    pub auto_vec4_rows: Option<usize>,
    /// At most this many workgroups per dispatch of the score and gate kernels, which then
    /// stride through the batch (default 65535, Vulkan's guaranteed minimum).
    pub max_groups: Option<u32>,
    /// The batch size from which the Mahalanobis score runs one invocation per environment
    /// (below it: one lane per active dim). Default [`MAHAL_ROWS_FROM`] on a hardware adapter,
    /// 0 (always) on a software one.
    pub mahal_rows_from: Option<usize>,
    /// The batch size from which the ensemble head runs with its weights broadcast
    /// (`ensemble_head_bcast`; at most 36 outputs) instead of the 16-row head (default: never on
    /// a hardware adapter, [`HEAD_BCAST_ROWS_FROM_SOFTWARE`] on a software one).
    pub head_bcast_rows_from: Option<usize>,
}

/// The kernel that ends the ensemble's pass: `epistemic` after the last layer's dispatches, or
/// `ensemble_head` in their place.
struct EnsembleEnd {
    pipe: wgpu::ComputePipeline,
    /// Environments per workgroup.
    rows: u32,
    /// The kernels bound to every output of the mean prediction.
    all: EndBinds,
    /// With the head, where G has fewer outputs than A: the same kernels bound to G's outputs
    /// alone, for calls that read only the epistemic score.
    scores_only: Option<Box<EndBinds>>,
}

/// The ensemble's last kernels bound to one set of the head's folded weights (or the epistemic
/// kernel's bindings, without a head).
struct EndBinds {
    bind: wgpu::BindGroup,
    label: String,
    /// `ensemble_head`'s parameters (kept alive with the bind group).
    _params: Option<wgpu::Buffer>,
    /// With the head: the broadcast head (`ensemble_head_bcast`), for batches from its `from` rows.
    bcast: Option<BcastHead>,
}

/// The broadcast head's pipeline, bind group, label and the batch size it runs from.
#[derive(Clone)]
struct BcastHead {
    pipe: wgpu::ComputePipeline,
    bind: wgpu::BindGroup,
    label: String,
    from: usize,
}

/// The profile's label of an ensemble head kernel.
fn head_label(h: &HeadWeights, a: usize, k: usize, kernel: &str) -> String {
    match h.cols == a {
        true => format!("ensemble head ({}x{a}, {k} members, {kernel})", h.kin),
        false => format!("ensemble head ({}x{} of {a}, the outputs in G, {k} members, {kernel})", h.kin, h.cols),
    }
}

/// The wgpu backend.
pub struct GpuBackend {
    spec: EngineSpec,
    capacity: usize,
    adapter: AdapterSummary,
    device: wgpu::Device,
    queue: wgpu::Queue,
    /// The device's loss and uncaptured errors, returned by the next readback.
    faults: Faults,
    mahalanobis: wgpu::ComputePipeline,
    mahal_lanes: wgpu::ComputePipeline,
    /// Batches of at least this many rows take `mahalanobis`, smaller ones `mahal_lanes`.
    mahal_rows_from: usize,
    select: wgpu::ComputePipeline,
    finalize: wgpu::ComputePipeline,
    misc_template: MiscParams,
    misc: wgpu::Buffer,
    obs_raw: wgpu::Buffer,
    obs_rec: wgpu::Buffer,
    /// A step's per-row gates ([`crate::method::RowGates`]), four words per environment.
    rows: wgpu::Buffer,
    ens_in: wgpu::Buffer,
    used: wgpu::Buffer,
    alea: wgpu::Buffer,
    epis: wgpu::Buffer,
    pred: wgpu::Buffer,
    pol_out: wgpu::Buffer,
    out: wgpu::Buffer,
    staging: wgpu::Buffer,
    timer: Option<Timer>,
    last_device_s: std::cell::Cell<Option<f64>>,
    /// Host seconds of the last step, by stage.
    last_split: std::cell::Cell<crate::backend::HostSplit>,
    scratch: Vec<wgpu::Buffer>,
    mahal_bind: wgpu::BindGroup,
    mahal_lanes_bind: wgpu::BindGroup,
    /// The kernel after the ensemble's layers: `epistemic`, or `ensemble_head` in place of the
    /// last layer.
    ens_end: EnsembleEnd,
    select_bind: wgpu::BindGroup,
    finalize_bind: wgpu::BindGroup,
    ens_passes: Vec<LayerPass>,
    /// Policy layers reading the selected observation (the step).
    pol_passes_used: Vec<LayerPass>,
    /// Policy layers reading `obs_raw` (the stand-alone policy call); shares outputs.
    pol_passes_raw: Vec<LayerPass>,
    last_n: usize,
    /// The batch size of the last successful `step`, whose [o_used, a'] the ensemble input
    /// buffer now holds (None after any other call writes that buffer).
    carried: Option<usize>,
    tiles: Tiles,
    auto_vec4_rows: usize,
    checked: bool,
    spin_wait: bool,
    split_head: bool,
    max_groups: u32,
    profile: bool,
    /// With `profile`: the labels of the current call's dispatches, then their device times.
    marks: std::cell::RefCell<Vec<String>>,
    /// The next step's work encoded ahead ([`prepare_step`](ScoringBackend::prepare_step)), with
    /// the (n, has_prev, shared) it was encoded for.
    ahead: Option<((usize, bool, bool), Encoded)>,
    last_profile: std::cell::RefCell<Vec<(String, f64)>>,
    host_in: Vec<f32>,
    weight_bytes: u64,
    buffer_bytes: u64,
    build: ShaderBuild,
    /// The device transport's buffers, once made.
    shared: Option<shared::SharedIo>,
    /// The batch size whose sensor offsets the shared buffers hold for the next shared step
    /// (and whether with the recovered ones).
    staged_noise: Option<(usize, bool)>,
}

impl GpuBackend {
    /// Chooses an adapter, creates the device, uploads the weights and allocates every buffer
    /// for batches of up to `capacity` environments.
    pub fn new(spec: EngineSpec, capacity: usize, opts: &GpuOptions) -> Result<Self> {
        spec.validate()?;
        if spec.obs_model.dim() > MAX_ACTIVE_DIMS {
            return Err(TriageError::Shape(format!("{} active dims; the GPU Mahalanobis kernel holds at most {MAX_ACTIVE_DIMS}", spec.obs_model.dim())));
        }
        if capacity == 0 {
            return Err(TriageError::Config("capacity must be at least 1 environment".into()));
        }
        let adapter = select_adapter(opts)?;
        let info = summary(&adapter.get_info());
        let limits = adapter.limits();
        let shared_bytes = limits.max_compute_workgroup_storage_size;
        // auto: the H100's per-layer rules on hardware; on a software adapter (a CPU running
        // the shaders) the software kernels, or vec4-read 64 x 64 tiles throughout where the
        // adapter lacks their workgroup memory
        let tiles = match opts.tiles {
            Tiles::Auto if info.software && shared_bytes >= DB_SHARED_BYTES => Tiles::Software,
            Tiles::Auto if info.software => Tiles::Small4,
            Tiles::Auto => Tiles::H100,
            t => t,
        };
        if tiles == Tiles::Software && shared_bytes < DB_SHARED_BYTES {
            return Err(TriageError::Config(format!(
                "--tiles software needs {DB_SHARED_BYTES} bytes of workgroup memory; {info} offers {shared_bytes}; use --tiles small4"
            )));
        }
        // GPU timestamps around each submission's compute pass, where the adapter has them
        let timestamps = adapter.features().contains(wgpu::Features::TIMESTAMP_QUERY);
        let mut features = if timestamps { wgpu::Features::TIMESTAMP_QUERY } else { wgpu::Features::empty() };
        if opts.profile {
            let inside = wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES;
            if !adapter.features().contains(inside) {
                return Err(TriageError::Config(format!(
                    "--profile needs timestamp queries inside compute passes, which {info} does not offer; run without --profile"
                )));
            }
            features |= inside;
        }
        let (device, queue, faults) = open_device(&adapter, &info, features)?;
        let stamps = if opts.profile { MAX_MARKS + 1 } else { 2 };
        let timer = timestamps.then(|| Timer {
            set: device.create_query_set(&wgpu::QuerySetDescriptor { label: Some("pass time"), ty: wgpu::QueryType::Timestamp, count: stamps }),
            resolve: device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("pass time"),
                size: stamps as u64 * 8,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            }),
            period_ns: queue.get_timestamp_period() as f64,
            bytes: stamps as u64 * 8,
        });

        let od = spec.obs_dim;
        let ad = spec.act_dim;
        let a = spec.obs_model.dim();
        let k = spec.ensemble.len();
        let cap = capacity;

        // Weights, once.
        let mut pack = Packer::default();
        let active_f: Vec<f32> = spec.obs_model.active.iter().map(|&x| x as f32).collect();
        let active_off = pack.push(&active_f);
        let mean_off = pack.push(&spec.obs_model.mean.iter().map(|&x| x as f32).collect::<Vec<_>>());
        // W = L^-1 transposed (column r of W is row r here), so that the lanes of a row read
        // adjacent floats
        let w = spec.obs_model.whitening();
        let whiten_t: Vec<f32> = (0..a * a).map(|e| w[(e % a) * a + e / a] as f32).collect();
        let whiten_off = pack.push(&whiten_t);
        // how many times each active dim is one of G
        let mut g_mult = vec![0.0f32; a];
        for &j in &spec.reliable {
            g_mult[j] += 1.0;
        }
        let g_mult_off = pack.push(&g_mult);
        let members: Vec<&Mlp> = spec.ensemble.iter().collect();
        let ens_layers = stack_layers(&mut pack, &members, Some((&spec.obs_model.active_then_actions(od, ad), od + ad)));
        let pol_layers = stack_layers(&mut pack, &[&spec.policy], None);
        // how many members each of the ensemble's dispatches takes: a chunk's hidden buffers
        // must fit the adapter's storage-binding limit (lavapipe: 128 MiB)
        let widest = ens_layers.iter().map(|l| l.n).max().unwrap_or(1);
        let limit = (limits.max_storage_buffer_binding_size as u64).min(limits.max_buffer_size);
        let per_member = (cap * widest * 4) as u64;
        if per_member > limit {
            return Err(TriageError::Gpu(format!(
                "one member's hidden layer at capacity {cap} needs {} MiB, over this adapter's {} MiB storage-binding limit; use a smaller capacity",
                per_member >> 20,
                limit >> 20
            )));
        }
        let chunk_members = ((limit / per_member) as usize).min(opts.members_per_dispatch.unwrap_or(k)).clamp(1, k);
        // the ensemble head's folded weights, where it stands for the last layer (it needs every
        // member's last hidden layer in one binding)
        let head_weights = (!opts.split_head && chunk_members == k && head_fits(&members)).then(|| pack_head(&mut pack, &members, &(0..a).collect::<Vec<_>>()));
        // the head of the scores alone: the outputs in G only, where those are fewer
        let g_cols = spec.reliable_outputs();
        let head_g = head_weights.as_ref().filter(|_| g_cols.len() < a).map(|_| pack_head(&mut pack, &members, &g_cols));
        pack.push_aligned(&[0.0; WEIGHT_TAIL]);
        let weights = storage(&device, "weights", pack.data.len(), &limits)?;
        queue.write_buffer(&weights, 0, bytemuck::cast_slice(&pack.data));
        let weight_bytes = (pack.data.len() * 4) as u64;

        let misc_template = MiscParams {
            n: 0,
            obs_dim: od as u32,
            a_dim: a as u32,
            act_dim: ad as u32,
            members: k as u32,
            g_count: spec.reliable.len() as u32,
            active_off,
            mean_off,
            whiten_off,
            g_mult_off,
            ens_stride: (cap * a) as u32,
            out_stride: packed_row(ad) as u32,
            ..Default::default()
        };

        let build = ShaderBuild { unchecked: !opts.checked_shaders };
        let scores_src = format!("{COMMON_WGSL}\n{SCORES_WGSL}");
        let gates_src = format!("{COMMON_WGSL}\n{GATES_WGSL}");
        let mahal_pipe = pipeline(&device, &scores_src, "mahalanobis", build);
        let mahal_lanes_pipe = pipeline(&device, &scores_src, "mahalanobis_lanes", build);
        let mahal_rows_from = opts.mahal_rows_from.unwrap_or(if info.software { 0 } else { MAHAL_ROWS_FROM });
        let select_pipe = pipeline(&device, &gates_src, "select_obs", build);
        let finalize_pipe = pipeline(&device, &gates_src, "finalize", build);

        let buffer_bytes = std::cell::Cell::new(weight_bytes);
        let mk = |label: &str, floats: usize| -> Result<wgpu::Buffer> {
            buffer_bytes.set(buffer_bytes.get() + (floats * 4) as u64);
            storage(&device, label, floats, &limits)
        };
        let obs_raw = mk("obs_raw", cap * od)?;
        let obs_rec = mk("obs_rec", cap * od)?;
        let ens_in = mk("ens_in", cap * (od + ad))?;
        let used = mk("used", cap * od)?;
        let alea = mk("alea", cap)?;
        let epis = mk("epis", cap)?;
        let flags = mk("flags", cap)?;
        let rows = mk("rows", 4 * cap)?;
        let pred = mk("pred", cap * a)?;
        let out = mk("out", cap * packed_row(ad))?;
        // the largest readback (the step's packed output, or the prediction with the epistemic
        // score), then room for the timestamps at an 8-byte boundary
        let staging_bytes = (cap * packed_row(ad).max(a + 1)) as u64 * 4 + 8 + timer.as_ref().map_or(TIMESTAMP_BYTES, |t| t.bytes);
        buffer_bytes.set(buffer_bytes.get() + staging_bytes);
        let staging = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("staging"),
            size: staging_bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let misc = uniform(&device, "misc", std::mem::size_of::<MiscParams>() as u64);

        let mut layers = LayerBuilder {
            device: &device,
            limits: limits.clone(),
            weights: &weights,
            cap,
            tiles,
            build,
            dense_src: format!("{MLP_WGSL}\n{DENSE_WGSL}"),
            built: Default::default(),
        };
        let mut scratch = Vec::new();
        // each member's output, read by the epistemic kernel (not used with the head)
        let ens_out = mk("ens_out", if head_weights.is_some() { 1 } else { k * cap * a })?;
        let mut head_input = None;
        let ens_passes = if head_weights.is_some() {
            // every layer but the last, all members in one dispatch each
            let body = &ens_layers[..ens_layers.len() - 1];
            let outs = body.iter().enumerate().map(|(i, l)| mk(&format!("ens_h{i}"), k * cap * l.n)).collect::<Result<Vec<_>>>()?;
            let passes = layers.passes(body, &ens_in, od + ad, &outs, None, (0, k));
            head_input = outs.last().cloned();
            scratch.extend(outs);
            passes
        } else {
            let mut passes = Vec::new();
            let mut start = 0;
            while start < k {
                let members = chunk_members.min(k - start);
                let mut outs = Vec::new();
                for (i, l) in ens_layers.iter().enumerate() {
                    let floats = if i + 1 == ens_layers.len() { 1 } else { members * cap * l.n };
                    outs.push(mk(&format!("ens_h{i}_m{start}"), floats)?);
                }
                let mut chunk = layers.passes(&ens_layers, &ens_in, od + ad, &outs, Some((&ens_out, cap * a)), (start, members));
                if chunk_members < k {
                    chunk.iter_mut().for_each(|p| p.member_range = Some((start + 1, start + members)));
                }
                passes.extend(chunk);
                scratch.extend(outs);
                start += members;
            }
            passes
        };
        let pol_bufs = pol_layers.iter().enumerate().map(|(i, l)| mk(&format!("pol_h{i}"), cap * l.n)).collect::<Result<Vec<_>>>()?;
        let pol_out = pol_bufs[pol_bufs.len() - 1].clone();
        let pol_passes_used = layers.passes(&pol_layers, &used, od, &pol_bufs, None, (0, 1));
        let pol_passes_raw = layers.passes(&pol_layers, &obs_raw, od, &pol_bufs, None, (0, 1));
        drop(layers);
        // the step's dispatches: 4 score and gate kernels, the ensemble's and the policy's layers
        let dispatches = 4 + ens_passes.len() + pol_passes_used.len();
        if opts.profile && dispatches > MAX_MARKS as usize {
            return Err(TriageError::Config(format!(
                "--profile times at most {MAX_MARKS} dispatches a call; this configuration's step has {dispatches} (members split over many dispatches); run without --profile"
            )));
        }
        scratch.extend(pol_bufs);
        scratch.push(ens_out.clone());

        // W for `mahalanobis`, in a uniform buffer: column c's rows 4q..4q+3 at vec4 c * 16 + q
        let w_quads: Vec<f32> = (0..MAX_ACTIVE_DIMS * MAX_ACTIVE_DIMS)
            .map(|e| {
                let (c, r) = (e / MAX_ACTIVE_DIMS, e % MAX_ACTIVE_DIMS);
                if r < a && c <= r {
                    w[r * a + c] as f32
                } else {
                    0.0
                }
            })
            .collect();
        let whiten_quads = uniform(&device, "whitening", (w_quads.len() * 4) as u64);
        queue.write_buffer(&whiten_quads, 0, bytemuck::cast_slice(&w_quads));
        let mahal_bind = bind(&device, &mahal_pipe, &[(0, &misc), (1, &weights), (2, &obs_raw), (3, &alea), (8, &whiten_quads)]);
        let mahal_lanes_bind = bind(&device, &mahal_lanes_pipe, &[(0, &misc), (1, &weights), (2, &obs_raw), (3, &alea)]);
        let ens_end = match (&head_weights, &head_input) {
            (Some(h), Some(hidden)) => {
                let head_src = format!("{COMMON_WGSL}\n{HEAD_WGSL}");
                let pipe = pipeline(&device, &head_src, "ensemble_head", build);
                // a head's parameters and the bind entries of its kernels
                let head_uniform = |hw: &HeadWeights| {
                    let ubuf = uniform(&device, "head params", std::mem::size_of::<HeadParams>() as u64);
                    queue.write_buffer(&ubuf, 0, bytemuck::bytes_of(&hw.params(k, cap)));
                    ubuf
                };
                let head_entries =
                    |ubuf| [(0, &misc), (1, &weights), (2, &weights), (3, hidden), (4, &obs_raw), (5, &ens_in), (6, &epis), (7, &pred), (8, ubuf)];
                let ubuf = head_uniform(h);
                let ubuf_g = head_g.as_ref().map(head_uniform);
                let entries = head_entries(&ubuf);
                let bind_small = bind(&device, &pipe, &entries);
                let label = head_label(h, a, k, "ensemble_head");
                // the broadcast head is built only where some batch size takes it, and covers
                // at most 36 outputs
                let bcast_from = opts.head_bcast_rows_from.unwrap_or(if info.software { HEAD_BCAST_ROWS_FROM_SOFTWARE } else { usize::MAX });
                let bcast = (bcast_from != usize::MAX && h.quads <= HEAD_BCAST_MAX_QUADS).then(|| {
                    let pipe = pipeline(&device, &head_src, "ensemble_head_bcast", build);
                    let bind = bind(&device, &pipe, &entries);
                    BcastHead { pipe, bind, label: head_label(h, a, k, "ensemble_head_bcast"), from: bcast_from }
                });
                // the same kernels over G's outputs alone, for the calls that want only the score
                let scores_only = head_g.as_ref().zip(ubuf_g.as_ref()).map(|(g, ubuf)| {
                    let entries = head_entries(ubuf);
                    Box::new(EndBinds {
                        bind: bind(&device, &pipe, &entries),
                        label: head_label(g, a, k, "ensemble_head"),
                        bcast: bcast.as_ref().map(|l| BcastHead {
                            bind: bind(&device, &l.pipe, &entries),
                            label: head_label(g, a, k, "ensemble_head_bcast"),
                            ..l.clone()
                        }),
                        _params: Some(ubuf.clone()),
                    })
                });
                EnsembleEnd { pipe, rows: HEAD_ROWS, all: EndBinds { bind: bind_small, label, _params: Some(ubuf), bcast }, scores_only }
            }
            _ => {
                let pipe = pipeline(&device, &scores_src, "epistemic", build);
                let bind = bind(&device, &pipe, &[(0, &misc), (1, &weights), (2, &obs_raw), (4, &ens_out), (5, &ens_in), (6, &epis), (7, &pred)]);
                let all = EndBinds { bind, label: "epistemic".into(), _params: None, bcast: None };
                EnsembleEnd { pipe, rows: SCORE_ROWS, all, scores_only: None }
            }
        };
        let select_bind =
            bind(&device, &select_pipe, &[(0, &misc), (1, &alea), (2, &epis), (3, &obs_raw), (4, &obs_rec), (5, &used), (6, &flags), (11, &rows)]);
        let finalize_bind =
            bind(&device, &finalize_pipe, &[(0, &misc), (1, &alea), (2, &epis), (5, &used), (7, &flags), (8, &pol_out), (9, &out), (10, &ens_in), (11, &rows)]);

        Ok(GpuBackend {
            spec,
            capacity,
            adapter: info,
            device,
            queue,
            faults,
            mahalanobis: mahal_pipe,
            mahal_lanes: mahal_lanes_pipe,
            mahal_rows_from,
            select: select_pipe,
            finalize: finalize_pipe,
            misc_template,
            misc,
            obs_raw,
            obs_rec,
            rows,
            ens_in,
            used,
            alea,
            epis,
            pred,
            pol_out,
            out,
            staging,
            timer,
            last_device_s: std::cell::Cell::new(None),
            last_split: Default::default(),
            scratch,
            mahal_bind,
            mahal_lanes_bind,
            ens_end,
            select_bind,
            finalize_bind,
            ens_passes,
            pol_passes_used,
            pol_passes_raw,
            last_n: usize::MAX,
            carried: None,
            tiles,
            auto_vec4_rows: opts.auto_vec4_rows.unwrap_or(AUTO_VEC4_ROWS),
            checked: opts.checked_shaders,
            spin_wait: opts.spin_wait,
            split_head: opts.split_head,
            max_groups: opts.max_groups.unwrap_or(MAX_GROUPS).clamp(1, MAX_GROUPS),
            // (refused above unless the adapter has timestamps inside passes)
            profile: opts.profile,
            marks: Default::default(),
            ahead: None,
            last_profile: Default::default(),
            host_in: Vec::with_capacity(cap * (od + ad)),
            weight_bytes,
            buffer_bytes: buffer_bytes.get(),
            build,
            shared: None,
            staged_noise: None,
        })
    }

    /// The adapter in use.
    pub fn adapter(&self) -> &AdapterSummary {
        &self.adapter
    }

    /// Whether the adapter has timestamp queries (then every call reports its device time).
    pub fn has_timer(&self) -> bool {
        self.timer.is_some()
    }

    /// Bytes of weights and of all device buffers (weights included).
    pub fn memory(&self) -> (u64, u64) {
        (self.weight_bytes, self.buffer_bytes)
    }

    /// Destroys the device, as a driver reset or a GPU taken away would: every later call returns
    /// [`TriageError::DeviceLost`] (the fault tests).
    pub fn destroy_device(&self) {
        self.device.destroy();
    }

    /// Fills every intermediate and output buffer with NaN (tests: a value not written shows).
    pub fn poison(&mut self) {
        let bufs: Vec<&wgpu::Buffer> = [&self.used, &self.alea, &self.epis, &self.pred, &self.out].into_iter().chain(self.scratch.iter()).collect();
        for b in bufs {
            let nan = vec![f32::NAN; (b.size() / 4) as usize];
            self.queue.write_buffer(b, 0, bytemuck::cast_slice(&nan));
        }
        self.queue.submit([]);
    }
}

impl crate::model::ObservationModel {
    /// Column in `[o (obs_dim), a (act_dim)]` of each ensemble input `[o_A, a]`.
    pub fn active_then_actions(&self, obs_dim: usize, act_dim: usize) -> Vec<usize> {
        self.active.iter().copied().chain((0..act_dim).map(|j| obs_dim + j)).collect()
    }
}

impl crate::backend::Instrumented for GpuBackend {
    fn device_bytes(&self) -> u64 {
        self.buffer_bytes
    }

    fn last_device_seconds(&self) -> Option<f64> {
        self.last_device_s.get()
    }

    fn last_host_split(&self) -> Option<crate::backend::HostSplit> {
        Some(self.last_split.get())
    }

    fn last_profile(&self) -> Vec<(String, f64)> {
        self.last_profile.borrow().clone()
    }

    fn round_trip(&mut self) -> Result<()> {
        let mut one = [0.0f32];
        self.run_and_read(|_| {}, &self.alea, &mut one)
    }
}

impl ScoringBackend for GpuBackend {
    fn name(&self) -> String {
        let tiles = match self.tiles {
            Tiles::Auto | Tiles::H100 => "",
            Tiles::Software => ", double-buffered 128x128 vec4 tiles for wide layers, 64x64 vec4 reads for the others",
            Tiles::Small4 => ", 64x64 tiles with vec4 workgroup reads",
        };
        let checks = if self.checked { ", checked shaders" } else { "" };
        let spin = if self.spin_wait { ", spin wait" } else { "" };
        let head = if self.split_head { ", split head" } else { "" };
        format!("gpu ({}{tiles}{checks}{spin}{head})", self.adapter)
    }

    fn spec(&self) -> &EngineSpec {
        &self.spec
    }

    fn capacity(&self) -> usize {
        self.capacity
    }

    fn aleatoric(&mut self, obs: &[f32], alea: &mut [f32]) -> Result<()> {
        let n = check_aleatoric(&self.spec, obs, alea, self.capacity)?;
        self.write_misc(n, false, None, false, false);
        self.queue.write_buffer(&self.obs_raw, 0, bytemuck::cast_slice(obs));
        self.run_and_read(|p| self.encode_mahalanobis(p, n), &self.alea, alea)
    }

    fn epistemic(&mut self, prev_obs: &[f32], prev_act: &[f32], obs: &[f32], epis: &mut [f32], pred: Option<&mut [f32]>) -> Result<()> {
        let n = check_epistemic(&self.spec, prev_obs, prev_act, obs, epis, pred.as_deref(), self.capacity)?;
        self.stage_epistemic(prev_obs, prev_act, obs, n);
        let with_pred = pred.is_some();
        let encode = |p: &mut wgpu::ComputePass<'_>| {
            self.encode_ensemble(p, n, with_pred);
        };
        match pred {
            None => self.run_and_read(encode, &self.epis, epis),
            Some(pred) => self.run_and_read_parts(encode, &mut [(&self.pred, pred), (&self.epis, epis)]),
        }
    }

    fn scores(&mut self, prev_obs: &[f32], prev_act: &[f32], obs: &[f32], alea: &mut [f32], epis: &mut [f32]) -> Result<()> {
        let n = check_epistemic(&self.spec, prev_obs, prev_act, obs, epis, None, self.capacity)?;
        check_aleatoric(&self.spec, obs, alea, self.capacity)?;
        self.stage_epistemic(prev_obs, prev_act, obs, n);
        // the Mahalanobis dispatch and the ensemble's first layer share no buffer they write,
        // so nothing orders them: the GPU may run them side by side
        self.run_and_read_parts(
            |p| {
                self.encode_mahalanobis(p, n);
                self.encode_ensemble(p, n, false);
            },
            &mut [(&self.alea, alea), (&self.epis, epis)],
        )
    }

    fn policy(&mut self, obs: &[f32], actions: &mut [f32]) -> Result<()> {
        let n = check_policy(&self.spec, obs, actions, self.capacity)?;
        self.set_batch(n);
        self.queue.write_buffer(&self.obs_raw, 0, bytemuck::cast_slice(obs));
        self.run_and_read(|p| self.encode_dense(p, &self.pol_passes_raw, n, "policy"), &self.pol_out, actions)
    }

    fn step(&mut self, input: &StepInput<'_>, out: &mut StepOutput) -> Result<()> {
        let n = check_step(&self.spec, input, self.capacity)?;
        let t_upload = std::time::Instant::now();
        self.set_batch(n);
        let has_rows = self.upload_rows(input.rows, n)?;
        self.write_misc(n, input.has_prev, Some(&input.gates), has_rows, false);
        self.queue.write_buffer(&self.obs_raw, 0, bytemuck::cast_slice(input.obs_raw));
        if crate::backend::may_recover(&input.gates, input.rows) {
            // read only where the recovery gate fires
            self.queue.write_buffer(&self.obs_rec, 0, bytemuck::cast_slice(input.obs_recovered));
        }
        if input.has_prev && !(input.prev_is_last_step && self.carried == Some(n)) {
            self.pack_ens_in(input.prev_obs, input.prev_act, n);
        }
        self.carried = None;
        let upload_s = t_upload.elapsed().as_secs_f64();
        self.run_step(n, input.has_prev, false, upload_s, out)
    }

    fn prepare_step(&mut self, n: usize, has_prev: bool, shared: bool) {
        // profiling labels each dispatch as it is encoded, for the step that reads them back
        if self.profile || n == 0 || n > self.capacity {
            return;
        }
        let shared = shared && self.shared.is_some();
        self.ahead = Some(((n, has_prev, shared), self.encode_step(n, has_prev, shared)));
    }

    fn share_with_physics(&mut self) -> Result<crate::interop::SharedExport> {
        self.make_shared(true)?.ok_or_else(|| TriageError::Gpu("the shared buffers were made without an export".into()))
    }

    fn step_shared(&mut self, input: &SharedStepInput<'_>, out: &mut StepOutput) -> Result<()> {
        let n = input.n;
        if input.has_prev && self.carried != Some(n) {
            return Err(TriageError::Config(format!(
                "a shared step at t > 0 needs this backend's previous step to have been the shared step of the same {n} environments"
            )));
        }
        let t_upload = std::time::Instant::now();
        if !input.staged {
            self.stage_sensor_offsets(n, input.noise_raw, input.noise_recovered)?;
        }
        match self.staged_noise {
            Some((m, _)) if m != n => return Err(TriageError::Config(format!("the staged sensor offsets are for {m} environments, this shared step has {n}"))),
            Some((_, false)) if crate::backend::may_recover(&input.gates, input.rows) => {
                return Err(TriageError::Config("the recovery gate can fire, and no recovered sensor offsets were given".into()))
            }
            Some(_) => {}
            None => return Err(TriageError::Config(format!("a shared step of {n} environments said its sensor offsets were staged, and they were not"))),
        }
        let has_rec = self.staged_noise.take().is_some_and(|(_, rec)| rec);
        self.set_batch(n);
        let has_rows = self.upload_rows(input.rows, n)?;
        self.write_misc(n, input.has_prev, Some(&input.gates), has_rows, has_rec);
        self.carried = None;
        let upload_s = t_upload.elapsed().as_secs_f64();
        self.run_step(n, input.has_prev, true, upload_s, out)
    }

    fn stage_sensor_offsets(&mut self, n: usize, noise_raw: &[f32], noise_recovered: &[f32]) -> Result<()> {
        let od = self.spec.obs_dim;
        let Some(io) = self.shared.as_ref() else {
            return Err(TriageError::Config("a shared step before the buffers shared with the physics were made (share_with_physics)".into()));
        };
        if n == 0 || n > self.capacity {
            return Err(TriageError::Capacity { requested: n, capacity: self.capacity });
        }
        check_rows("noise_raw", noise_raw, od, n, self.capacity)?;
        if !noise_recovered.is_empty() {
            check_rows("noise_recovered", noise_recovered, od, n, self.capacity)?;
        }
        // (the previous step's submission is done: its readback was waited for)
        self.queue.write_buffer(&io.noise, 0, bytemuck::cast_slice(noise_raw));
        self.queue.write_buffer(&io.noise, (n * od * 4) as u64, bytemuck::cast_slice(noise_recovered));
        self.staged_noise = Some((n, !noise_recovered.is_empty()));
        Ok(())
    }
}
