//! The GPU scoring backend: WGSL compute shaders through wgpu.
//!
//! Everything is allocated once at creation: the weights are uploaded once into a single
//! storage buffer, every intermediate has a buffer sized for the capacity, every dispatch has
//! its own bind group and parameter block. A step is one queue submission (the uploads, all
//! dispatches and one copy into a staging buffer) and one mapped readback.

use crate::backend::{check_aleatoric, check_epistemic, check_policy, check_rows, check_step, ScoringBackend, SharedStepInput, StepInput, StepOutput};
use crate::error::{Result, TriageError};
use crate::model::{EngineSpec, Mlp};
use bytemuck::{Pod, Zeroable};
use std::sync::mpsc;

const MLP_WGSL: &str = include_str!("../shaders/mlp.wgsl");
const DENSE_WGSL: &str = include_str!("../shaders/dense.wgsl");
const FUSED_WGSL: &str = include_str!("../shaders/fused.wgsl");
const COOP_SPLIT_WGSL: &str = include_str!("../shaders/coop_split.wgsl");
const COOP_WGSL: &str = include_str!("../shaders/coop.wgsl");
const COOP_HEAD_WGSL: &str = include_str!("../shaders/coop_head.wgsl");
const COOP_ENABLE: &str = "enable f16;\nenable wgpu_cooperative_matrix;";
const COMMON_WGSL: &str = include_str!("../shaders/common.wgsl");
const SCORES_WGSL: &str = include_str!("../shaders/scores.wgsl");
const GATES_WGSL: &str = include_str!("../shaders/gates.wgsl");
const SHARED_WGSL: &str = include_str!("../shaders/shared.wgsl");
const HEAD_WGSL: &str = include_str!("../shaders/head.wgsl");

/// The tensor-core dense kernel's module: the `enable` lines, mlp.wgsl and dense.wgsl (whose
/// reads, output map and stores it shares), the f16 split, coop.wgsl.
fn coop_source() -> String {
    format!("{COOP_ENABLE}\n{MLP_WGSL}\n{DENSE_WGSL}\n{COOP_SPLIT_WGSL}\n{COOP_WGSL}")
}

/// The tensor-core ensemble head's module: the `enable` lines, common.wgsl and head.wgsl (its
/// bindings and output), the f16 split, coop_head.wgsl.
fn coop_head_source() -> String {
    format!("{COOP_ENABLE}\n{COMMON_WGSL}\n{HEAD_WGSL}\n{COOP_SPLIT_WGSL}\n{COOP_HEAD_WGSL}")
}

/// The power of two the tensor-core kernels scale weights `w` by before their f16 split: the
/// largest magnitude to between 2^13 and 2^14 (f16 holds up to 65504), so that the lo halves of
/// all but the smallest weights stay normal; 1 for all-zero weights.
fn coop_scale(w: &[f32]) -> f32 {
    let max = w.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    if !(max.is_finite() && max > 0.0) {
        return 1.0;
    }
    2.0f32.powi((14 - max.log2().ceil() as i32).clamp(-60, 60))
}

/// Largest number of active dims the Mahalanobis kernel holds per invocation.
pub const MAX_ACTIVE_DIMS: usize = 64;
const TILE: u32 = 64;
const WIDE_TILE: u32 = 128;
/// Columns of the 128 x 256 vec4 kernel's tile (`dense_vec4w`).
const VEC4W_COLS: u32 = 256;
/// Rows of the tall vec4 kernel's tile (`dense_vec4_tall`, 256 x 128, 512 invocations).
const VEC4_TALL_ROWS: u32 = 256;
/// Invocations a workgroup of the tall vec4 kernel has (16 x 32).
const VEC4_TALL_INVOCATIONS: u32 = 512;
/// vec4s of the tall kernel's A tile in `wa` (`VT_K * VT_ROW` in dense.wgsl: 8 k rows of 256
/// rows / 4, padded by one).
const VEC4_TALL_A_VEC4S: u32 = 8 * 65;
/// The narrow kernel's tile (`dense_narrow`).
const NARROW_ROWS: u32 = 256;
const NARROW_COLS: u32 = 16;
/// The split-k kernel's tile (`dense_splitk`).
const SPLITK_ROWS: u32 = 16;
const SPLITK_COLS: u32 = 64;
/// `Tiles::Narrow` runs layers of at most this many outputs on the narrow kernel.
const NARROW_MAX_OUTPUTS: usize = 48;
/// Layers with at least this many outputs use the 128 x 128 tile kernel.
const WIDE_MIN_OUTPUTS: usize = 128;
/// The fused kernel (`mlp_fused`): rows per workgroup, the widest layer it holds (inputs and
/// outputs), the most layers, and its workgroup memory.
const FUSED_ROWS: u32 = 32;
const FUSED_MAX_WIDTH: usize = 256;
const FUSED_MAX_LAYERS: usize = 8;
const FUSED_SHARED_BYTES: u32 = 2048 * 16;
/// Workgroup memory of the double-buffered 128 x 128 kernel and the shallow-layer kernel
/// (`da` and `db` in `dense.wgsl`), and the most inputs the shallow one takes (its tiles there
/// are sized for it).
const DB_SHARED_BYTES: u32 = 2048 * 16;
/// The tensor-core kernels' workgroup memory (coop_split.wgsl): the A and B tiles as f16 pairs
/// and a 16 x 16 block of f32 for each of the 8 subgroups; the head's (coop_head.wgsl) adds one
/// f32 an invocation. The larger, the head's, is what the adapter must offer.
const COOP_SHARED_BYTES: u32 = 2 * (3072 + 2176) * 2 + 2048 * 4 + 256 * 4;
/// The tensor-core kernel's k-step (its matrices' k): layers whose k is a multiple of it.
const COOP_K: usize = 16;
/// Rows a workgroup of the tensor-core ensemble head (`ensemble_head_coop`), and the most output
/// quads it takes (3 blocks of 16 columns).
const COOP_HEAD_ROWS: u32 = 128;
const COOP_HEAD_MAX_QUADS: usize = 12;
const SHALLOW_MAX_K: usize = 48;
/// Floats of one environment's record in the step's packed output: alea, epis, the gate flags,
/// then a' (`act_dim`).
const fn packed_row(act_dim: usize) -> usize {
    3 + act_dim
}

/// Workgroup memory of the 128 x 128 vec4 kernel built at a k-step of `k` with `sets` sets of
/// tiles (`wa` and `wb` in `dense.wgsl`: 33 and 32 vec4s per k row and set). At k 16 or with two
/// sets it is a little over WebGPU's guaranteed 16 KiB.
const fn vec4_shared_bytes(k: u32, sets: u32) -> u32 {
    sets * k * (33 + 32) * 16
}
/// Floats of zeros after the packed weights: the fused kernel's narrow layers read up to 3
/// vec4s past a weight row (on padding quads whose sums are dropped).
const WEIGHT_TAIL: usize = 16;
/// Invocations of a workgroup of the element-wise gate kernels.
const LINEAR_GROUP: u32 = 64;
/// Environments per workgroup of the epistemic and lane Mahalanobis kernels (one lane per active dim each).
const SCORE_ROWS: u32 = 4;
/// Environments per workgroup of the per-environment Mahalanobis kernel (MROWS in scores.wgsl).
const MAHAL_ROWS: u32 = 64;
/// On a hardware adapter, the batch size from which the Mahalanobis score takes the
/// per-environment kernel (`mahalanobis`) instead of the lane kernel (`mahalanobis_lanes`, one
/// lane per active dim). Measured on an H200 (stop 17, one run each in turn): at 4096 rows the
/// lane kernel 11.8 us against 26.8-35.1, at 65536 the per-environment one 53.8-62.9 against
/// 80.8. On an H100 (stop 18, aleatoric pass, device us): lanes 14.2 / 22.6 / 39.2 at 8192 /
/// 16384 / 32768 rows, per-environment 27.0 / 26.8 / 39.9; so the two tie here. Software adapters
/// take the per-environment kernel at every size (lavapipe: 3-6x faster at 4096 and 16384).
pub const MAHAL_ROWS_FROM: usize = 32768;
/// Environments per workgroup of the ensemble head (`ensemble_head`), and its invocations.
const HEAD_ROWS: u32 = 16;
const HEAD_INVOCATIONS: usize = 256;
/// On a software adapter, the batch size from which the ensemble head takes the broadcast
/// kernel (`ensemble_head_bcast`) instead of the 16-row one: lavapipe measured it 27-30% faster
/// than the 128-row tiled head (`ensemble_head_tiled`, its default there before) at 4096 and
/// 16384 rows, and 25-31% faster than the 16-row head at 256 and 1024, 2-2.5x slower at 64
/// (stop 23, two or three rounds; `kernels-cpu-lavapipe.md`). Hardware adapters keep the
/// 16-row head: on an H100 the broadcast one took 118.8 / 136.4 / 453.2 us at 4096 / 16384 /
/// 65536 rows against 38.5 (stop 20) / 128.6 / 435.2 (stop 23; `kernels-h100.md`). The tiled
/// head, slower than the 16-row one on an H100 at every size (175 / 186 / 600 us at 4096 /
/// 16384 / 65536 rows against 39 / 124 / 435, stop 20), was removed (commit 8e0e3ad has it).
pub const HEAD_BCAST_ROWS_FROM_SOFTWARE: usize = 256;
/// Environments per workgroup of the broadcast head (`ensemble_head_bcast`), and the most
/// output quads it covers (4 groups of 9 columns).
const HEAD_BCAST_ROWS: u32 = 128;
const HEAD_BCAST_MAX_QUADS: usize = 9;
/// Workgroups of one dispatch of the striding kernels (Vulkan guarantees 65535 per dimension).
const MAX_GROUPS: u32 = 65535;

/// How to choose the adapter.
#[derive(Debug, Clone, Default)]
pub struct GpuOptions {
    /// Case-insensitive substring of the adapter's name (e.g. `H100`, `llvmpipe`).
    pub adapter: Option<String>,
    /// Accept a software adapter (lavapipe/llvmpipe, WARP) when no hardware one exists.
    pub allow_software: bool,
    /// At most this many ensemble members per dispatch (default: as many as the adapter's
    /// storage-binding limit allows at the capacity).
    pub members_per_dispatch: Option<usize>,
    /// The dense layers' kernels.
    pub tiles: Tiles,
    /// With `Tiles::H100`, the batch size from which layers switch to their large-batch kernel
    /// (default [`AUTO_VEC4_ROWS`]; the tests lower it to exercise the switch).
    pub auto_vec4_rows: Option<usize>,
    /// The adapter on this PCI bus id (any spelling [`normalise_pci_bus_id`] reads): how one
    /// host with several GPUs gives each its own backend.
    pub pci_bus_id: Option<String>,
    /// Build the shaders with wgpu's runtime checks (index clamping of workgroup and private
    /// arrays, loop bounding, integer-division checks). Off by default: every index is in
    /// range by construction, and the checks cost 1.2-1.8x in kernel time on an H100.
    pub checked_shaders: bool,
    /// Wait for each readback by polling in a busy loop instead of blocking (lower latency per
    /// call, one host core busy while the GPU works): 42 us instead of 70 us for an empty call on
    /// an H100.
    pub spin_wait: bool,
    /// Encode each step's work when the step is called, not ahead while the physics runs
    /// ([`prepare_step`](ScoringBackend::prepare_step) then does nothing): the build before
    /// stop 44, kept for comparison in benchmarks. Same results either way.
    pub encode_late: bool,
    /// At most this many workgroups per dispatch of the score and gate kernels, which then
    /// stride through the batch (default 65535, Vulkan's guaranteed minimum; the tests lower it
    /// to exercise the stride).
    pub max_groups: Option<u32>,
    /// A GPU timestamp after every dispatch, so that `last_profile` says where a call's device
    /// time goes. Needs an adapter with timestamps inside passes; each timestamp costs about
    /// 7 us of device time on an H100, so the dispatches' times come out that much high.
    pub profile: bool,
    /// Run the ensemble's last layer per member and the epistemic kernel after it, instead of
    /// the one-dispatch head (`ensemble_head`); for comparison in benchmarks and tests.
    pub split_head: bool,
    /// The ensemble head computes every output of the mean prediction on every call, as it must
    /// where the prediction is read; by default a call that wants only the epistemic score (the
    /// step, `scores`, `epistemic` without a prediction) computes only the outputs in G.
    pub head_all_outputs: bool,
    /// The batch size from which the Mahalanobis score runs one invocation per environment
    /// (below it: one lane per active dim). Default [`MAHAL_ROWS_FROM`] on a hardware adapter,
    /// 0 (always) on a software one.
    pub mahal_rows_from: Option<usize>,
    /// The 128 x 128 vec4 kernel's k-step: 8 (default: half the workgroup memory of 16, one
    /// vec4 of each tile per invocation and k-step; with `wide_unroll`, 12.5% faster on the
    /// 256x256 layer at 65536 rows on the H100) or 16.
    pub vec4_k_step: Option<u32>,
    /// Write out the 128 x 128 kernels' k loop over a tile instead of looping it (default on).
    pub wide_unroll: Option<bool>,
    /// The vec4 kernel reads each k-step's tiles at its start instead of during the previous
    /// k-step's products (fewer registers live across them).
    pub vec4_no_prefetch: bool,
    /// The vec4 kernel with two sets of tiles in workgroup memory (one barrier a k-step); with
    /// a k-step of 8 only, in the workgroup memory of one set of 16.
    pub vec4_double_buffer: bool,
    /// The batch size from which the ensemble head runs with its weights broadcast
    /// (`ensemble_head_bcast`: 128 rows a workgroup, each group of 32 invocations on 9 output
    /// columns; at most 36 outputs) instead of the 16-row head (default: never on a hardware
    /// adapter, [`HEAD_BCAST_ROWS_FROM_SOFTWARE`] on a software one; the tests lower it to run
    /// both head kernels).
    pub head_bcast_rows_from: Option<usize>,
    /// Write out (four at a time) the 64 x 64 vec4-read kernels' k loop over a tile.
    pub small4_unroll: bool,
    /// With `Tiles::H100`, the layers that take the 128 x 128 vec4 kernel take the 128 x 256 one
    /// (`dense_vec4w`, 8 x 16 outputs an invocation) instead, where it pads no more columns.
    pub vec4_wide_cols: bool,
    /// With `Tiles::H100`, the layers that take the 128 x 128 vec4 kernel (either build) take
    /// the tall one instead (`dense_vec4_tall`: 256 x 128 tiles, 512 invocations of the same 8 x 8
    /// block, so that the driver gives each at most 128 registers); needs 512 invocations a
    /// workgroup.
    pub vec4_tall: bool,
    /// With `Tiles::H100`, keep the single-set vec4 kernel at every size (by default layers
    /// that take it switch to its two-set build from [`AUTO_VEC4_DB_ROWS`] rows).
    pub vec4_single_buffer: bool,
    /// The 16-row ensemble head walks its inputs member by member, two vec4s a step with
    /// every read of a step issued before its products (`HEAD_UNROLL` in head.wgsl).
    pub head_unroll: bool,
    /// Build the pipelines without zeroing workgroup memory at each workgroup's start (every
    /// kernel writes its workgroup arrays before it reads them).
    pub no_workgroup_zeroing: bool,
    /// The batch size from which the ensemble's last hidden layer runs with the head's
    /// products on its tiles (`dense_vec4_head`, then `ensemble_head_partials` adds the tiles'
    /// partial sums), so that the hidden layer never goes to memory (default: never). Only where
    /// the head runs, the layer's inputs are whole vec4s and the partial sums fit one binding;
    /// 6% slower at 65536 rows on an H200 (stop 22, `kernels-h100.md`).
    pub head_fused_rows_from: Option<usize>,
    /// The batch size from which the layers that [`Tiles::H100`] sends to a vec4 kernel (64+
    /// inputs in whole vec4s, 128+ outputs) run on tensor cores instead (`dense_coop`,
    /// coop.wgsl: f16 cooperative matrices into f32, each operand split into two f16, the
    /// weights scaled by a power of two first), and so does the ensemble head where its
    /// members' hidden width is a multiple of 16 and it has at most 48 outputs
    /// (`ensemble_head_coop`). Needs the adapter's experimental cooperative matrices
    /// (16 x 16 x 16, f16 into f32), f16 and subgroups of 32; `None`: never.
    pub tensor_split_rows_from: Option<usize>,
    /// Build one pipeline per dense kernel for every activation, each reading its layer's
    /// activation from the layer's parameters, instead of a pipeline per kernel and activation
    /// with the activation a constant (`ACT` in mlp.wgsl; the default); for comparison.
    pub runtime_activation: bool,
}

/// The dense layers' kernels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Tiles {
    /// `h100` on a hardware adapter; `software` on a software one (lavapipe: fastest there at
    /// every measured size, `experiments/results/kernels-cpu-lavapipe.md`), or `small4` where
    /// it lacks 32 KiB of workgroup memory.
    #[default]
    Auto,
    /// Per layer and call, the kernel the H100 measured fastest for that layer's shape and the
    /// batch size: split-k where its grid is small (at most 256 workgroups), else layers of 64+
    /// inputs on vec4-read 64 x 64 tiles below 16384 rows and, where they have 128+ outputs, on
    /// the 128 x 128 vec4 kernel from there (its two-set build from 65536 rows); the others on
    /// scalar 64 x 64 tiles.
    H100,
    /// 64 x 64 tiles, scalar reads.
    Small,
    /// 128 x 128 tiles, scalar reads.
    Wide,
    /// 128 x 128 tiles, vec4 reads and the next k-step read during the current one (layers
    /// whose inputs are whole vec4s; others keep 64 x 64 tiles).
    Vec4,
    /// 64 x 64 tiles read from workgroup memory as vec4s (4 rows x 4 consecutive columns per
    /// invocation), for every layer; layers whose inputs are whole vec4s also read global
    /// memory as vec4s, the next k-step during the current one.
    Small4,
    /// Layers of at most 48 outputs on 256 x 16 tiles (less of each tile wasted on the 35- and
    /// 8-column output layers), the others on scalar 64 x 64 tiles. Slower than 64 x 64 tiles
    /// on the H100 (faster on lavapipe).
    Narrow,
    /// Layers whose inputs are whole vec4s on 16 x 64 tiles with the k range split over four
    /// groups of invocations, summed in workgroup memory (for layers bound by latency: small
    /// batches, few outputs); the others on scalar 64 x 64 tiles.
    Splitk,
    /// As `vec4`, with two sets of tiles in workgroup memory (one barrier a k-step instead of
    /// two); needs 32 KiB of workgroup memory. Faster on lavapipe, 1.5x slower on the H100.
    Vec4db,
    /// Wide layers whose inputs are whole vec4s on the double-buffered 128 x 128 kernel (as
    /// `vec4db`), the others as `small4`; needs 32 KiB of workgroup memory.
    Software,
    /// Layers of at most 48 inputs that are whole vec4s (the first layers) on 64 x 64 tiles
    /// that take the whole k range at once (one barrier); the others on scalar 64 x 64 tiles.
    /// Needs 32 KiB of workgroup memory. Slower than scalar 64 x 64 tiles on the H100.
    Shallow,
    /// Wide layers (128+ outputs) whose inputs are whole vec4s on 128 x 256 tiles, each
    /// invocation 8 rows x 16 columns (six vec4 reads of workgroup memory per 128 products,
    /// against four per 64 on the 128 x 128 kernel); the others on scalar 64 x 64 tiles. 1.9x
    /// slower than the 128 x 128 vec4 kernel on the H100's 256x256 layer.
    Vec4w,
    /// Each MLP (the ensemble, all members at once, and the policy) in one dispatch: 32 rows of
    /// one member a workgroup through every layer, the activations kept in workgroup memory.
    /// For MLPs of at most 8 layers of at most 256 inputs and outputs, on adapters with 32 KiB
    /// of workgroup memory; other MLPs run per layer as with `h100`.
    Fused,
}

/// With `Tiles::H100`, batches of at least this many rows run deep wide layers on the 128 x 128
/// vec4 kernel.
pub const AUTO_VEC4_ROWS: usize = 16384;

/// The 128 x 128 vec4 kernel's default k-step ([`GpuOptions::vec4_k_step`]): with the k loop
/// written out ([`WIDE_UNROLL`]), 12.5% faster than 16 on the 256x256 layer at 65536 rows on the
/// H100 (stop 18).
pub const VEC4_K_STEP: u32 = 8;
/// Whether the 128 x 128 kernels' k loop over a tile is written out by default
/// ([`GpuOptions::wide_unroll`]).
pub const WIDE_UNROLL: bool = true;

/// With `Tiles::H100`, batches of at least this many rows run shallow wide layers (the
/// ensemble's first: 44 inputs, 256 outputs) on the 128 x 128 vec4 kernel too: 450 us against
/// 493 on the scalar 64 x 64 kernel at 65536 rows on the H100 (stop 18; k-step 8, unrolled).
/// A multiple of [`AUTO_VEC4_ROWS`], and it scales with that switch where the tests lower it.
pub const AUTO_SHALLOW_VEC4_ROWS: usize = 65536;

/// With `Tiles::H100`, batches of at least this many rows run the layers that take the 128 x 128
/// vec4 kernel on its two-set build (`VEC4_SETS = 2`: one barrier a k-step): on the H100 the
/// ensemble pass at 65536 rows took 2199.7-2200.9 us against 2228.9-2229.7 in three alternating
/// rounds (stop 21), at 16384 743 against 628 (stop 20). A multiple of [`AUTO_VEC4_ROWS`], and it
/// scales with that switch where the tests lower it.
pub const AUTO_VEC4_DB_ROWS: usize = 65536;

/// With `Tiles::H100`, layers reading at least this many inputs per row (and whole vec4s) run on
/// the vec4-read kernels; shallower ones (the first layers: 36 and 44 inputs) on the scalar
/// 64 x 64 kernel, which the H100 measured fastest for them at every batch size.
const AUTO_MIN_K: usize = 64;

/// With `Tiles::H100`, a layer whose split-k grid (16-row x 64-column tiles times members) has
/// at most this many workgroups runs on the split-k kernel: such a grid leaves the H100's 132
/// SMs mostly idle with one k range per workgroup (per-dispatch times on the H100, stop 12: it
/// won in every measured case with at most 256 workgroups and lost in every one above).
const SPLITK_MAX_GROUPS: usize = 256;

/// The facts about a layer that `Tiles::H100` decides on.
#[derive(Debug, Clone, Copy)]
struct AutoShape {
    k: usize,
    n: usize,
    members: usize,
    whole_vec4s: bool,
    /// Whether layers that take the 128 x 128 vec4 kernel take the 128 x 256 one instead where
    /// it pads no more columns ([`GpuOptions::vec4_wide_cols`]).
    vec4w: bool,
    /// Whether layers that take the 128 x 128 vec4 kernel take its two-set build
    /// ([`Kernel::Vec4Sets2`]) from [`AUTO_VEC4_DB_ROWS`] rows.
    vec4_db: bool,
    /// Whether layers that take the 128 x 128 vec4 kernel take the tall one instead
    /// ([`GpuOptions::vec4_tall`]).
    vec4_tall: bool,
    /// From how many rows the layer runs on the tensor-core kernel ([`Kernel::Coop`]), where
    /// its shape allows ([`GpuOptions::tensor_split_rows_from`]; [`AutoShape::coop_able`]).
    coop_from: Option<usize>,
}

impl AutoShape {
    /// Whether this layer would take the 128 x 256 vec4 kernel in place of the 128 x 128 one.
    fn takes_vec4w(&self) -> bool {
        self.vec4w && self.n.div_ceil(VEC4W_COLS as usize) * VEC4W_COLS as usize <= self.n.div_ceil(WIDE_TILE as usize) * WIDE_TILE as usize
    }

    /// Whether this layer may run on the tensor-core kernel at some batch size.
    fn coop_able(&self) -> bool {
        self.coop_from.is_some() && self.whole_vec4s && self.k >= AUTO_MIN_K && self.k.is_multiple_of(COOP_K) && self.n >= WIDE_MIN_OUTPUTS
    }
}

/// `Tiles::H100`'s kernel for a layer at a batch of `rows` (per-dispatch times on the H100,
/// `experiments/results/kernels-h100.md`): split-k where its grid is small (at most
/// [`SPLITK_MAX_GROUPS`] workgroups); else below `vec4_rows` rows 64 x 64 tiles with vec4 reads
/// for deep layers and scalar reads for shallow ones; from there the 128 x 128 vec4 kernel for
/// deep wide layers (and from [`AUTO_SHALLOW_VEC4_ROWS`] for shallow wide ones too; its two-set
/// build from [`AUTO_VEC4_DB_ROWS`]) and scalar 64 x 64 tiles for the rest.
fn auto_kernel(l: AutoShape, rows: usize, vec4_rows: usize) -> Kernel {
    let splitk_groups = rows.div_ceil(SPLITK_ROWS as usize) * l.n.div_ceil(SPLITK_COLS as usize) * l.members;
    let deep = l.whole_vec4s && l.k >= AUTO_MIN_K;
    let shallow_vec4_rows = vec4_rows.saturating_mul(AUTO_SHALLOW_VEC4_ROWS / AUTO_VEC4_ROWS);
    let db_rows = vec4_rows.saturating_mul(AUTO_VEC4_DB_ROWS / AUTO_VEC4_ROWS);
    if l.whole_vec4s && splitk_groups <= SPLITK_MAX_GROUPS {
        Kernel::SplitK
    } else if l.coop_able() && l.coop_from.is_some_and(|from| rows >= from) {
        Kernel::Coop
    } else if rows >= vec4_rows {
        if (deep || (l.whole_vec4s && rows >= shallow_vec4_rows)) && l.n >= WIDE_MIN_OUTPUTS {
            if l.takes_vec4w() {
                Kernel::Vec4W
            } else if l.vec4_tall {
                Kernel::Vec4Tall
            } else if l.vec4_db && rows >= db_rows {
                Kernel::Vec4Sets2
            } else {
                Kernel::Vec4
            }
        } else {
            Kernel::Tile64
        }
    } else if deep {
        Kernel::Small4V
    } else {
        Kernel::Tile64
    }
}

/// Every kernel [`auto_kernel`] may pick for a layer, at any batch size.
fn auto_choices(l: AutoShape) -> Vec<Kernel> {
    let mut v = vec![Kernel::Tile64];
    if l.coop_able() {
        v.push(Kernel::Coop);
    }
    if l.whole_vec4s {
        v.push(Kernel::SplitK);
        if l.k >= AUTO_MIN_K {
            v.push(Kernel::Small4V);
        }
        if l.n >= WIDE_MIN_OUTPUTS {
            if l.takes_vec4w() {
                v.push(Kernel::Vec4W);
            } else if l.vec4_tall {
                v.push(Kernel::Vec4Tall);
            } else {
                v.push(Kernel::Vec4);
                if l.vec4_db {
                    v.push(Kernel::Vec4Sets2);
                }
            }
        }
    }
    v
}

/// What was found: one line per adapter.
#[derive(Debug, Clone)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub software: bool,
    /// `dddd:bb:dd.f`, or empty where the driver does not say.
    pub pci_bus_id: String,
    /// The PCI vendor id (0x10de for NVIDIA).
    pub vendor: u32,
}

impl std::fmt::Display for AdapterSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({}, {}, driver {}", self.name, self.backend, self.device_type, self.driver)?;
        if !self.pci_bus_id.is_empty() {
            write!(f, ", PCI {}", self.pci_bus_id)?;
        }
        write!(f, ")")
    }
}

pub(crate) fn summary(info: &wgpu::AdapterInfo) -> AdapterSummary {
    AdapterSummary {
        name: info.name.clone(),
        backend: format!("{:?}", info.backend),
        device_type: format!("{:?}", info.device_type),
        driver: format!("{} {}", info.driver, info.driver_info).trim().to_string(),
        software: info.device_type == wgpu::DeviceType::Cpu,
        pci_bus_id: normalise_pci_bus_id(&info.device_pci_bus_id).unwrap_or_default(),
        vendor: info.vendor,
    }
}

/// A PCI bus id in the one spelling this crate compares: `dddd:bb:dd.f`, lower-case hex.
/// Reads Vulkan's `0000:18:00.0`, nvidia-smi's `00000000:18:00.0` and a bare `18:00.0`.
pub fn normalise_pci_bus_id(s: &str) -> Option<String> {
    let s = s.trim();
    let (head, func) = s.rsplit_once('.')?;
    let parts: Vec<&str> = head.split(':').collect();
    let (domain, bus, dev) = match parts.as_slice() {
        [d, b, v] => (*d, *b, *v),
        [b, v] => ("0", *b, *v),
        _ => return None,
    };
    let hex = |x: &str, max: u64| u64::from_str_radix(x, 16).ok().filter(|v| *v <= max && !x.is_empty());
    Some(format!("{:04x}:{:02x}:{:02x}.{:x}", hex(domain, u32::MAX as u64)?, hex(bus, 0xff)?, hex(dev, 0x1f)?, hex(func, 7)?))
}

/// One hardware GPU of this host, as wgpu sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct GpuDevice {
    pub name: String,
    pub pci_bus_id: String,
    /// The index CUDA gives this GPU under `CUDA_DEVICE_ORDER=PCI_BUS_ID` (NVIDIA GPUs only):
    /// its rank by bus id among the host's NVIDIA GPUs.
    pub cuda_index: Option<usize>,
}

/// NVIDIA PCI vendor id.
pub const VENDOR_NVIDIA: u32 = 0x10de;

/// The host's hardware GPUs, one per PCI bus id (an adapter seen through several APIs counts
/// once), in bus-id order. GPUs whose driver reports no bus id are left out.
pub fn gpu_devices_from(adapters: &[AdapterSummary]) -> Vec<GpuDevice> {
    let mut seen: Vec<&AdapterSummary> = Vec::new();
    for a in adapters.iter().filter(|a| !a.software && !a.pci_bus_id.is_empty()) {
        if !seen.iter().any(|b| b.pci_bus_id == a.pci_bus_id) {
            seen.push(a);
        }
    }
    seen.sort_by(|a, b| a.pci_bus_id.cmp(&b.pci_bus_id));
    let mut cuda = 0;
    seen.into_iter()
        .map(|a| {
            let cuda_index = (a.vendor == VENDOR_NVIDIA).then(|| {
                cuda += 1;
                cuda - 1
            });
            GpuDevice { name: a.name.clone(), pci_bus_id: a.pci_bus_id.clone(), cuda_index }
        })
        .collect()
}

/// [`gpu_devices_from`] the adapters wgpu finds.
pub fn gpu_devices() -> Vec<GpuDevice> {
    gpu_devices_from(&list_adapters())
}

/// The process's one wgpu instance. Each backend used to make its own; on the NVIDIA Vulkan
/// driver a process that had made about 15 of them (the parity tests) then found no adapter
/// at all, so every backend and listing now shares this one.
fn instance() -> (&'static wgpu::Instance, wgpu::Backends) {
    static INSTANCE: std::sync::OnceLock<(wgpu::Instance, wgpu::Backends)> = std::sync::OnceLock::new();
    let (inst, backends) = INSTANCE.get_or_init(|| {
        // The GL backend's EGL probe (WGPU_BACKEND=gl) complains on stderr when XDG_RUNTIME_DIR
        // is unset (headless servers, CI); point it at the temp dir rather than print a spurious
        // error.
        if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
            std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir());
        }
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        // GL only where WGPU_BACKEND asks for it: its EGL context, shared by the instance's GL
        // adapters, is made current per thread, and dropping the adapters not chosen on one
        // test thread while another thread held it made wgpu-hal panic (EGL BadAccess), the
        // enumeration lock notwithstanding
        if std::env::var_os("WGPU_BACKEND").is_none() {
            desc.backends = wgpu::Backends::PRIMARY;
        }
        let backends = desc.backends;
        (wgpu::Instance::new(desc), backends)
    });
    (inst, *backends)
}

/// Held while adapters are enumerated or dropped: the shared instance's GL backend makes its EGL
/// context current on the calling thread, and two threads doing so at once made wgpu-hal panic
/// (seen with the tests' parallel backends on lavapipe).
static ENUMERATION: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn enumeration_lock() -> std::sync::MutexGuard<'static, ()> {
    ENUMERATION.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Lists the adapters wgpu finds (honouring `WGPU_BACKEND`).
pub fn list_adapters() -> Vec<AdapterSummary> {
    let _only_us = enumeration_lock();
    let (inst, backends) = instance();
    pollster::block_on(inst.enumerate_adapters(backends)).iter().map(|a| summary(&a.get_info())).collect()
}

fn rank(info: &wgpu::AdapterInfo) -> (u32, u32) {
    let t = match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    };
    let b = match info.backend {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
        _ => 1,
    };
    (t, b)
}

/// Picks an adapter per `opts`; the error lists what exists and how to choose.
pub fn select_adapter(opts: &GpuOptions) -> Result<wgpu::Adapter> {
    // declared first, so that it is released after the adapters not chosen are dropped
    let _only_us = enumeration_lock();
    let (inst, backends) = instance();
    let mut adapters = pollster::block_on(inst.enumerate_adapters(backends));
    let found: Vec<String> = adapters.iter().map(|a| summary(&a.get_info()).to_string()).collect();
    let listing = if found.is_empty() { "none".to_string() } else { found.join("; ") };
    if let Some(bus) = &opts.pci_bus_id {
        let want = normalise_pci_bus_id(bus).ok_or_else(|| TriageError::Config(format!("'{bus}' is not a PCI bus id (expected e.g. 0000:18:00.0)")))?;
        adapters.retain(|a| normalise_pci_bus_id(&a.get_info().device_pci_bus_id).as_deref() == Some(want.as_str()));
        if adapters.is_empty() {
            return Err(TriageError::NoAdapter(format!(
                "no adapter on PCI bus {want} (found: {listing}); run `triage adapters` to list them with their bus ids"
            )));
        }
    }
    if let Some(want) = &opts.adapter {
        let w = want.to_ascii_lowercase();
        adapters.retain(|a| a.get_info().name.to_ascii_lowercase().contains(&w));
        if adapters.is_empty() {
            return Err(TriageError::NoAdapter(format!("no adapter's name contains '{want}' (found: {listing}); run `triage adapters` to list them")));
        }
    } else if !opts.allow_software {
        adapters.retain(|a| a.get_info().device_type != wgpu::DeviceType::Cpu);
        if adapters.is_empty() {
            return Err(TriageError::NoAdapter(format!(
                "no hardware GPU adapter (found: {listing}). Use `--backend cpu`, or accept a software \
                 adapter with `--allow-software` (install Mesa's lavapipe: apt-get install mesa-vulkan-drivers), \
                 or pick one by name with `--adapter NAME`; WGPU_BACKEND=vulkan|gl restricts the APIs tried"
            )));
        }
    }
    adapters.sort_by_key(|a| rank(&a.get_info()));
    adapters.into_iter().next().ok_or_else(|| {
        TriageError::NoAdapter(format!(
            "wgpu found no adapter at all (WGPU_BACKEND={}: unset tries Vulkan, Metal and DX12). Install a \
             Vulkan driver (for software: apt-get install mesa-vulkan-drivers), try OpenGL with \
             WGPU_BACKEND=gl, or use `--backend cpu`",
            std::env::var("WGPU_BACKEND").unwrap_or_else(|_| "unset".into())
        ))
    })
}

/// What the tensor-core kernel needs of `adapter` (described by `info`): wgpu's experimental
/// cooperative matrices with 16 x 16 x 16 f16 inputs into f32, f16 in shaders, subgroups of 32
/// (its subgroups split the tile by invocation index) and its workgroup memory. The features to
/// ask for, or an error naming what is missing.
fn coop_features(adapter: &wgpu::Adapter, info: &AdapterSummary) -> Result<wgpu::Features> {
    let want = wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX | wgpu::Features::SHADER_F16;
    let missing = want - adapter.features();
    let no = |what: String| TriageError::Config(format!("--tensor-split-rows-from: {info} {what}; run without it"));
    if !missing.is_empty() {
        let mut lacks = Vec::new();
        if missing.contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX) {
            lacks.push("cooperative matrices (wgpu's EXPERIMENTAL_COOPERATIVE_MATRIX: Vulkan's VK_KHR_cooperative_matrix with its memory model)");
        }
        if missing.contains(wgpu::Features::SHADER_F16) {
            lacks.push("f16 in shaders (SHADER_F16)");
        }
        return Err(no(format!("lacks {}", lacks.join(" and "))));
    }
    let offered = adapter.cooperative_matrix_properties();
    let f16_into_f32 = offered.iter().any(|c| {
        (c.m_size, c.n_size, c.k_size) == (16, 16, 16)
            && c.ab_type == wgpu::wgt::CooperativeScalarType::F16
            && c.cr_type == wgpu::wgt::CooperativeScalarType::F32
    });
    if !f16_into_f32 {
        let list: Vec<String> = offered.iter().map(|c| format!("{}x{}x{} {:?} into {:?}", c.m_size, c.n_size, c.k_size, c.ab_type, c.cr_type)).collect();
        return Err(no(format!("offers no 16 x 16 x 16 cooperative matrices of f16 into f32 (it offers: {})", list.join(", "))));
    }
    let raw = adapter.get_info();
    if (raw.subgroup_min_size, raw.subgroup_max_size) != (32, 32) {
        return Err(no(format!("has subgroups of {}-{} invocations, not 32", raw.subgroup_min_size, raw.subgroup_max_size)));
    }
    let shared = adapter.limits().max_compute_workgroup_storage_size;
    if shared < COOP_SHARED_BYTES {
        return Err(no(format!("offers {shared} bytes of workgroup memory, not {COOP_SHARED_BYTES}")));
    }
    Ok(want)
}

/// Whether the adapter `opts` choose offers what the tensor-core kernel needs
/// ([`GpuOptions::tensor_split_rows_from`]); the error says what is missing.
pub fn tensor_cores_offered(opts: &GpuOptions) -> Result<()> {
    let adapter = select_adapter(opts)?;
    coop_features(&adapter, &summary(&adapter.get_info())).map(|_| ())
}

/// Opens a device on `adapter` (described by `info`) with its own limits and `features`.
pub(crate) fn open_device(adapter: &wgpu::Adapter, info: &AdapterSummary, features: wgpu::Features) -> Result<(wgpu::Device, wgpu::Queue)> {
    // the tensor-core kernel's cooperative matrices are one of wgpu's experimental features
    let experimental = if features.contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX) {
        // SAFETY: asked for only with --tensor-split-rows-from, whose kernel the GPU parity
        // tests check against the CPU backend on the adapters that offer it
        unsafe { wgpu::ExperimentalFeatures::enabled() }
    } else {
        wgpu::ExperimentalFeatures::disabled()
    };
    pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("triage"),
        required_limits: adapter.limits(),
        required_features: features,
        experimental_features: experimental,
        ..Default::default()
    }))
    .map_err(|e| TriageError::Gpu(format!("could not open a device on {info}: {e}")))
}

/// Maps `slice` of a MAP_READ buffer and waits until it is mapped: blocking, or with `spin`
/// polling in a busy loop (no sleep and wake-up of this thread between the GPU finishing and
/// the host reading; costs a busy core).
pub(crate) fn map_for_reading(device: &wgpu::Device, slice: &wgpu::BufferSlice<'_>, spin: bool) -> Result<()> {
    let (tx, rx) = mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    let mapped = if spin {
        loop {
            device.poll(wgpu::PollType::Poll).map_err(|e| TriageError::Gpu(format!("polling the GPU failed: {e}")))?;
            match rx.try_recv() {
                Ok(r) => break r,
                Err(mpsc::TryRecvError::Empty) => std::hint::spin_loop(),
                Err(mpsc::TryRecvError::Disconnected) => return Err(TriageError::Gpu("the readback callback was dropped".into())),
            }
        }
    } else {
        device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| TriageError::Gpu(format!("waiting for the GPU failed: {e}")))?;
        rx.recv().map_err(|_| TriageError::Gpu("the readback callback never ran".into()))?
    };
    mapped.map_err(|e| TriageError::Gpu(format!("mapping the readback buffer failed: {e}")))
}

/// Two u64 timestamps: the start and end of a submission's compute pass.
const TIMESTAMP_BYTES: u64 = 16;
/// With `profile`, at most this many dispatches of one call get their own timestamp.
const MAX_MARKS: u32 = 255;

/// The query set and resolve buffer of the GPU pass timer.
struct Timer {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    /// Nanoseconds per timestamp tick.
    period_ns: f64,
    /// Bytes of timestamps a call reads back: 2 per pass, or 1 + one per dispatch when profiling.
    bytes: u64,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default, Debug)]
struct DenseParams {
    m: u32,
    k: u32,
    n: u32,
    act: u32,
    x_stride: u32,
    x_member: u32,
    y_stride: u32,
    y_member: u32,
    w_off: u32,
    w_member: u32,
    b_off: u32,
    b_member: u32,
    in_shift_off: u32,
    in_scale_off: u32,
    in_member: u32,
    flags: u32,
    out_scale_off: u32,
    out_shift_off: u32,
    out_member: u32,
    clip: f32,
    y_off: u32,
    w_stride: u32,
    /// `dense_vec4_head`: the head's output quads, and its folded weights' offset in vec4s.
    head_quads: u32,
    head_w4: u32,
    /// `dense_coop`: the power of two its weights are scaled by before their f16 split.
    coop_scale: f32,
    _pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default, Debug)]
struct MiscParams {
    n: u32,
    obs_dim: u32,
    a_dim: u32,
    act_dim: u32,
    members: u32,
    g_count: u32,
    active_off: u32,
    mean_off: u32,
    whiten_off: u32,
    g_mult_off: u32,
    ens_stride: u32,
    has_prev: u32,
    recover_rule: u32,
    dampen_rule: u32,
    tau_alea: f32,
    tau_epis: f32,
    keep: f32,
    out_stride: u32,
    _pad0: u32,
    _pad1: u32,
}

/// The ensemble head's parameter block (`Head` in head.wgsl), fixed for the run.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default, Debug)]
struct HeadParams {
    kin: u32,
    members: u32,
    quads: u32,
    slices: u32,
    x_stride4: u32,
    x_member4: u32,
    w_off4: u32,
    b_off: u32,
    /// `ensemble_head_coop`: the power of two the folded weights are scaled by before their split.
    coop_scale: f32,
    /// The head's outputs (columns of the folded weights).
    cols: u32,
    /// Where, in the weight buffer, column c's active dim (its index in A) lies, as a float.
    cols_off: u32,
    _pad: u32,
}

/// Where the ensemble head's folded weights lie in the weight buffer, and which of the mean
/// prediction's outputs (indices into A) their columns are.
struct HeadWeights {
    kin: usize,
    quads: usize,
    w_off: u32,
    b_off: u32,
    cols: usize,
    cols_off: u32,
}

impl HeadWeights {
    /// The head kernels' parameters for these weights (`slices` for `ensemble_head`).
    fn params(&self, members: usize, cap: usize, data: &[f32]) -> HeadParams {
        let w = &data[self.w_off as usize..self.w_off as usize + members * self.kin * self.quads * 4];
        HeadParams {
            kin: self.kin as u32,
            members: members as u32,
            quads: self.quads as u32,
            slices: (HEAD_INVOCATIONS / (4 * self.quads)) as u32,
            x_stride4: (self.kin / 4) as u32,
            x_member4: (cap * self.kin / 4) as u32,
            w_off4: self.w_off / 4,
            b_off: self.b_off,
            coop_scale: coop_scale(w),
            cols: self.cols as u32,
            cols_off: self.cols_off,
            _pad: 0,
        }
    }
}

/// Whether the ensemble head (`ensemble_head`) can stand for the last layer of these members
/// and the epistemic kernel: a hidden layer before it whose width is whole vec4s, an identity
/// last activation, and at most [`MAX_ACTIVE_DIMS`] outputs.
fn head_fits(members: &[&Mlp]) -> bool {
    let first = members[0];
    let Some(last) = first.layers.last() else { return false };
    first.layers.len() >= 2 && last.activation == crate::model::Activation::Identity && last.inputs.is_multiple_of(4) && last.outputs <= MAX_ACTIVE_DIMS
}

/// Packs the ensemble head's folded weights (f64 on the host, then f32): the members' last
/// layers stacked by input, each scaled by its output scale and 1/K, columns padded to whole
/// vec4s; and the bias, the mean over members of `b_z * s_z + t_z`. Only the outputs `cols`
/// (indices into A), in that order: every output for the mean prediction, the distinct reliable
/// dims G where only the epistemic score is wanted.
fn pack_head(p: &mut Packer, members: &[&Mlp], cols: &[usize]) -> HeadWeights {
    let kf = members.len() as f64;
    // each member cut down to the outputs `cols`, in their order (the CPU backend's cut)
    let members: Vec<Mlp> = members.iter().map(|m| m.select_outputs(cols)).collect();
    let kin = members[0].layers.last().expect("head_fits: at least two layers").inputs;
    let n = cols.len();
    let quads = n.div_ceil(4);
    let mut w = vec![0.0f32; members.len() * kin * quads * 4];
    let mut c = vec![0.0f64; n];
    for (z, m) in members.iter().enumerate() {
        let l = m.layers.last().expect("head_fits: at least two layers");
        let scale = |j: usize| m.output_denorm.as_ref().map_or(1.0, |d| d.scale[j] as f64);
        let shift = |j: usize| m.output_denorm.as_ref().map_or(0.0, |d| d.shift[j] as f64);
        for kk in 0..kin {
            for j in 0..n {
                w[(z * kin + kk) * quads * 4 + j] = (l.weight[kk * n + j] as f64 * scale(j) / kf) as f32;
            }
        }
        for (j, cj) in c.iter_mut().enumerate() {
            *cj += (l.bias[j] as f64 * scale(j) + shift(j)) / kf;
        }
    }
    let w_off = p.push_aligned(&w);
    let b_off = p.push(&c.iter().map(|&v| v as f32).collect::<Vec<_>>());
    let cols_off = p.push(&cols.iter().map(|&j| j as f32).collect::<Vec<_>>());
    HeadWeights { kin, quads, w_off, b_off, cols: n, cols_off }
}

/// The kernel that ends the ensemble's pass: `epistemic` after the last layer's dispatches, or
/// `ensemble_head` in their place.
struct EnsembleEnd {
    pipe: wgpu::ComputePipeline,
    /// Environments per workgroup.
    rows: u32,
    /// The kernels bound to every output of the mean prediction.
    all: EndBinds,
    /// With the head: the last hidden layer and the head fused, for batches of at least its
    /// `from` rows.
    fused: Option<FusedHead>,
    /// With the head, where G has fewer outputs than A: the same kernels bound to G's outputs
    /// alone, for calls that read only the epistemic score (not with `fused`).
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
    bcast: Option<LargeHead>,
    /// With the head: the tensor-core head (`ensemble_head_coop`), for batches from its `from`
    /// rows (before the broadcast head).
    coop: Option<LargeHead>,
}

/// The profile's label of an ensemble head kernel.
fn head_label(h: &HeadWeights, a: usize, k: usize, kernel: &str) -> String {
    match h.cols == a {
        true => format!("ensemble head ({}x{a}, {k} members, {kernel})", h.kin),
        false => format!("ensemble head ({}x{} of {a}, the outputs in G, {k} members, {kernel})", h.kin, h.cols),
    }
}

/// A large-batch kernel of the ensemble head: its pipeline, bind group, label and the batch
/// size it runs from.
#[derive(Clone)]
struct LargeHead {
    pipe: wgpu::ComputePipeline,
    bind: wgpu::BindGroup,
    label: String,
    from: usize,
}

/// The ensemble's last hidden layer with the head's products on its tiles (`dense_vec4_head`),
/// and the kernel that adds up their partial sums (`ensemble_head_partials`).
struct FusedHead {
    pipe: wgpu::ComputePipeline,
    params: DenseParams,
    uniform: wgpu::Buffer,
    bind: wgpu::BindGroup,
    members: u32,
    label: String,
    finish_pipe: wgpu::ComputePipeline,
    finish_bind: wgpu::BindGroup,
    finish_label: String,
    _finish_params: wgpu::Buffer,
    from: usize,
}

/// One layer of the fused kernel's parameter block (`FusedLayer` in fused.wgsl).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default, Debug)]
struct FusedLayerParams {
    k: u32,
    n: u32,
    act: u32,
    w_stride: u32,
    w_off: u32,
    w_member: u32,
    b_off: u32,
    b_member: u32,
}

/// The fused kernel's parameter block (`Fused` in fused.wgsl).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default, Debug)]
struct FusedParams {
    m: u32,
    layers: u32,
    x_stride: u32,
    flags: u32,
    in_shift_off: u32,
    in_scale_off: u32,
    in_member: u32,
    clip: f32,
    out_scale_off: u32,
    out_shift_off: u32,
    out_member: u32,
    y_off: u32,
    y_stride: u32,
    y_member: u32,
    _pad0: u32,
    _pad1: u32,
    layer: [FusedLayerParams; FUSED_MAX_LAYERS],
}

/// A whole MLP in one dispatch of `mlp_fused`, all members at once.
struct FusedPass {
    params: FusedParams,
    uniform: wgpu::Buffer,
    bind: wgpu::BindGroup,
    members: u32,
}

/// A step's work encoded and not yet submitted: its command buffer, the bytes of data it copies
/// to staging and the timestamps after them.
struct Encoded {
    commands: wgpu::CommandBuffer,
    bytes: u64,
    stamps: u32,
}

/// One MLP's dispatches: one per layer (per chunk of members), or the whole MLP fused.
enum MlpPasses {
    Layers(Vec<LayerPass>),
    Fused(Box<FusedPass>),
}

impl MlpPasses {
    /// Sets the batch size in every parameter block and uploads them.
    fn set_rows(&mut self, queue: &wgpu::Queue, n: usize) {
        match self {
            MlpPasses::Layers(layers) => {
                for p in layers {
                    p.params.m = n as u32;
                    queue.write_buffer(&p.uniform, 0, bytemuck::bytes_of(&p.params));
                }
            }
            MlpPasses::Fused(f) => {
                f.params.m = n as u32;
                queue.write_buffer(&f.uniform, 0, bytemuck::bytes_of(&f.params));
            }
        }
    }

    fn dispatches(&self) -> usize {
        match self {
            MlpPasses::Layers(l) => l.len(),
            MlpPasses::Fused(_) => 1,
        }
    }
}

/// Whether the fused kernel holds an MLP of these stacked layers.
fn fused_fits(layers: &[StackedLayer]) -> bool {
    layers.len() <= FUSED_MAX_LAYERS && layers.iter().all(|l| l.k <= FUSED_MAX_WIDTH && l.n <= FUSED_MAX_WIDTH)
}

/// The fused kernel's parameters for `layers` reading rows `x_stride` floats apart (the same
/// input for every member) and writing member z's row r at `z * y_member + r * n`.
fn fused_params(layers: &[StackedLayer], x_stride: usize, y_member: usize) -> FusedParams {
    let mut p = FusedParams { layers: layers.len() as u32, x_stride: x_stride as u32, y_member: y_member as u32, ..Default::default() };
    for (d, l) in p.layer.iter_mut().zip(layers) {
        *d = FusedLayerParams {
            k: l.k as u32,
            n: l.n as u32,
            act: l.act,
            w_stride: l.w_stride as u32,
            w_off: l.w_off,
            w_member: (l.k * l.w_stride) as u32,
            b_off: l.b_off,
            b_member: l.n as u32,
        };
    }
    // the input map is the first layer's, the output map the last's
    let (first, last) = (&layers[0], &layers[layers.len() - 1]);
    let (i, o) = (first.maps(0), last.maps(0));
    p.flags = (i.flags & (FLAG_IN_NORM | FLAG_CLIP)) | (o.flags & FLAG_OUT_AFFINE);
    (p.in_shift_off, p.in_scale_off, p.in_member, p.clip) = (i.in_shift, i.in_scale, first.k as u32, i.clip);
    (p.out_scale_off, p.out_shift_off, p.out_member) = (o.out_scale, o.out_shift, last.n as u32);
    p.y_stride = last.n as u32;
    p
}

/// One dense-layer dispatch (possibly batched over members).
struct LayerPass {
    params: DenseParams,
    uniform: wgpu::Buffer,
    out_cols: u32,
    members: u32,
    /// The kernels the layer may run on, each with its pipeline (built for the layer's
    /// activation) and bind group: one, or with `Tiles::H100` every kernel [`auto_kernel`] may
    /// pick for it.
    kernels: Vec<(Kernel, wgpu::ComputePipeline, wgpu::BindGroup)>,
    /// With `Tiles::H100`: the layer's shape, from which the kernel is chosen per call.
    auto: Option<AutoShape>,
    /// The layer's place in its MLP (1 for the first), for the profile's labels.
    layer: usize,
    /// Where the ensemble's members are split over dispatches: the first and last member (from
    /// 1) this one runs, for the profile's labels.
    member_range: Option<(usize, usize)>,
}

/// Which dense kernel a layer runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Kernel {
    /// 64 x 64 tiles, scalar reads.
    Tile64,
    /// 128 x 128 tiles, scalar reads.
    Wide,
    /// 128 x 128 tiles, vec4 reads, register prefetch.
    Vec4,
    /// 64 x 64 tiles, vec4 reads of workgroup memory.
    Small4,
    /// 64 x 64 tiles, vec4 reads of global and workgroup memory, register prefetch.
    Small4V,
    /// 256 rows x 16 columns, for layers of few outputs.
    Narrow,
    /// 16 x 64 tiles, k split over four groups, vec4 reads, register prefetch.
    SplitK,
    /// 128 x 128 tiles, vec4 reads, register prefetch, two sets of tiles (one barrier a k-step).
    Vec4Db,
    /// 64 x 64 tiles over the whole k range at once, for shallow layers.
    Shallow,
    /// 128 x 256 tiles, vec4 reads, register prefetch, 8 x 16 outputs an invocation.
    Vec4W,
    /// `Vec4` built with two sets of tiles at a k-step of 8 (one barrier a k-step).
    Vec4Sets2,
    /// 256 x 128 tiles of 512 invocations, vec4 reads, register prefetch, k-step 8.
    Vec4Tall,
    /// 128 x 128 tiles on tensor cores: f16 cooperative matrices into f32, each operand split
    /// into two f16 (coop.wgsl); built only with [`GpuOptions::tensor_split_rows_from`].
    Coop,
}

impl Kernel {
    /// The kernel's entry point in `dense.wgsl`.
    fn entry(self) -> &'static str {
        match self {
            Kernel::Tile64 => "dense",
            Kernel::Wide => "dense_wide",
            Kernel::Vec4 => "dense_vec4",
            Kernel::Small4 => "dense_small4",
            Kernel::Small4V => "dense_small4v",
            Kernel::Narrow => "dense_narrow",
            Kernel::SplitK => "dense_splitk",
            Kernel::Vec4Db => "dense_vec4db",
            Kernel::Shallow => "dense_shallow",
            Kernel::Vec4W => "dense_vec4w",
            Kernel::Vec4Sets2 => "dense_vec4",
            Kernel::Vec4Tall => "dense_vec4_tall",
            Kernel::Coop => "dense_coop",
        }
    }

    /// The kernel's workgroup memory in bytes, where it needs more than WebGPU's guaranteed
    /// 16 KiB (the adapter's limit decides whether it is built).
    fn large_shared(self) -> Option<u32> {
        match self {
            Kernel::Vec4Db | Kernel::Shallow => Some(DB_SHARED_BYTES),
            Kernel::Vec4Sets2 => Some(vec4_shared_bytes(8, 2)),
            Kernel::Coop => Some(COOP_SHARED_BYTES),
            _ => None,
        }
    }

    /// The kernel's workgroup size (x, y), where it is larger than 16 x 16.
    fn large_workgroup(self) -> Option<(u32, u32)> {
        match self {
            Kernel::Vec4Tall => Some((16, VEC4_TALL_INVOCATIONS / 16)),
            _ => None,
        }
    }

    /// Whether the kernel's workgroup memory and workgroup size fit an adapter with `limits`.
    fn fits(self, limits: &wgpu::Limits) -> bool {
        self.large_shared().is_none_or(|b| b <= limits.max_compute_workgroup_storage_size)
            && self.large_workgroup().is_none_or(|(x, y)| {
                x * y <= limits.max_compute_invocations_per_workgroup && x <= limits.max_compute_workgroup_size_x && y <= limits.max_compute_workgroup_size_y
            })
    }

    /// Rows and columns of one workgroup's tile.
    fn tile(self) -> (u32, u32) {
        match self {
            Kernel::Tile64 | Kernel::Small4 | Kernel::Small4V => (TILE, TILE),
            Kernel::Wide | Kernel::Vec4 | Kernel::Vec4Db | Kernel::Vec4Sets2 | Kernel::Coop => (WIDE_TILE, WIDE_TILE),
            Kernel::Shallow => (TILE, TILE),
            Kernel::Vec4W => (WIDE_TILE, VEC4W_COLS),
            Kernel::Vec4Tall => (VEC4_TALL_ROWS, WIDE_TILE),
            Kernel::Narrow => (NARROW_ROWS, NARROW_COLS),
            Kernel::SplitK => (SPLITK_ROWS, SPLITK_COLS),
        }
    }
}

/// Packs all weights into one f32 array and remembers offsets.
#[derive(Default)]
struct Packer {
    data: Vec<f32>,
}

impl Packer {
    /// Pushes `v` at an offset that is a multiple of 4 floats (a whole vec4).
    fn push_aligned(&mut self, v: &[f32]) -> u32 {
        while !self.data.len().is_multiple_of(4) {
            self.data.push(0.0);
        }
        self.push(v)
    }

    fn push(&mut self, v: &[f32]) -> u32 {
        let off = self.data.len() as u32;
        self.data.extend_from_slice(v);
        off
    }
}

/// Offsets of one stacked layer (all members) in the weight buffer.
struct StackedLayer {
    k: usize,
    n: usize,
    /// Floats between weight rows: `n` rounded up to a multiple of 4 (zero columns after `n`).
    w_stride: usize,
    act: u32,
    w_off: u32,
    b_off: u32,
    norm: Option<(u32, u32, Option<f32>)>,
    denorm: Option<(u32, u32)>,
}

/// The layer flags of mlp.wgsl: input standardisation, output affine map, input clipping, vec4
/// output stores (dense.wgsl).
const FLAG_IN_NORM: u32 = 1;
const FLAG_OUT_AFFINE: u32 = 2;
const FLAG_CLIP: u32 = 4;
const FLAG_OUT_VEC4: u32 = 8;

/// A stacked layer's input standardisation and output map, as a dispatch starting at member
/// `start` reads them: the flags, and the offsets of member `start`'s shift and scale vectors.
struct LayerMaps {
    flags: u32,
    in_shift: u32,
    in_scale: u32,
    clip: f32,
    out_scale: u32,
    out_shift: u32,
}

impl StackedLayer {
    fn maps(&self, start: u32) -> LayerMaps {
        let mut m = LayerMaps { flags: 0, in_shift: 0, in_scale: 0, clip: 0.0, out_scale: 0, out_shift: 0 };
        if let Some((sh, sc, clip)) = self.norm {
            m.flags |= FLAG_IN_NORM;
            m.in_shift = sh + start * self.k as u32;
            m.in_scale = sc + start * self.k as u32;
            if let Some(c) = clip {
                m.flags |= FLAG_CLIP;
                m.clip = c;
            }
        }
        if let Some((sc, sh)) = self.denorm {
            m.flags |= FLAG_OUT_AFFINE;
            m.out_scale = sc + start * self.n as u32;
            m.out_shift = sh + start * self.n as u32;
        }
        m
    }
}

/// Stacks the same layer of several same-shaped MLPs. `expand` maps member input columns
/// to wider ones (zero rows elsewhere), used to feed the full observation to the ensemble.
fn stack_layers(p: &mut Packer, members: &[&Mlp], expand: Option<(&[usize], usize)>) -> Vec<StackedLayer> {
    let first = members[0];
    let mut out = Vec::new();
    for (li, layer0) in first.layers.iter().enumerate() {
        let k_native = layer0.inputs;
        let (k, map): (usize, Vec<usize>) = match (li, expand) {
            (0, Some((cols, width))) => (width, cols.to_vec()),
            _ => (k_native, (0..k_native).collect()),
        };
        let n = layer0.outputs;
        let ws = n.div_ceil(4) * 4;
        let mut w = Vec::with_capacity(members.len() * k * ws);
        let mut b = Vec::with_capacity(members.len() * n);
        for m in members {
            let l = &m.layers[li];
            let mut wm = vec![0.0f32; k * ws];
            for (src, &dst) in map.iter().enumerate() {
                wm[dst * ws..dst * ws + n].copy_from_slice(&l.weight[src * n..(src + 1) * n]);
            }
            w.extend(wm);
            b.extend_from_slice(&l.bias);
        }
        let w_off = p.push_aligned(&w);
        let b_off = p.push(&b);
        let norm = if li == 0 {
            first.input_norm.as_ref().map(|n0| {
                let mut sh = Vec::new();
                let mut sc = Vec::new();
                for m in members {
                    let nm = m.input_norm.as_ref().expect("validated: all members alike");
                    let mut s = vec![0.0f32; k];
                    let mut c = vec![0.0f32; k];
                    for (src, &dst) in map.iter().enumerate() {
                        s[dst] = nm.shift[src];
                        c[dst] = nm.scale[src];
                    }
                    sh.extend(s);
                    sc.extend(c);
                }
                (p.push(&sh), p.push(&sc), n0.clip)
            })
        } else {
            None
        };
        let denorm = if li + 1 == first.layers.len() {
            first.output_denorm.as_ref().map(|_| {
                let mut sc = Vec::new();
                let mut sh = Vec::new();
                for m in members {
                    let d = m.output_denorm.as_ref().expect("validated: all members alike");
                    sc.extend_from_slice(&d.scale);
                    sh.extend_from_slice(&d.shift);
                }
                (p.push(&sc), p.push(&sh))
            })
        } else {
            None
        };
        out.push(StackedLayer { k, n, w_stride: ws, act: layer0.activation.code(), w_off, b_off, norm, denorm });
    }
    out
}

/// The wgpu backend.
pub struct GpuBackend {
    spec: EngineSpec,
    capacity: usize,
    adapter: AdapterSummary,
    device: wgpu::Device,
    queue: wgpu::Queue,
    /// `mlp_fused`, with `Tiles::Fused`.
    fused: Option<wgpu::ComputePipeline>,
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
    ens_passes: MlpPasses,
    /// Policy layers reading the selected observation (fused step).
    pol_passes_used: MlpPasses,
    /// Policy layers reading `obs_raw` (the stand-alone policy call); shares outputs.
    pol_passes_raw: MlpPasses,
    last_n: usize,
    /// The batch size of the last successful `step`, whose [o_used, a'] the ensemble input
    /// buffer now holds (None after any other call writes that buffer).
    carried: Option<usize>,
    tiles: Tiles,
    auto_vec4_rows: usize,
    checked: bool,
    spin_wait: bool,
    encode_late: bool,
    split_head: bool,
    /// The shader-build choices that differ from the defaults, for the name.
    build_note: String,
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
    shared: Option<SharedIo>,
    /// The batch size whose sensor offsets the shared buffers hold for the next shared step.
    /// (and whether with the recovered ones).
    staged_noise: Option<(usize, bool)>,
}

/// The buffers a backend shares with its physics worker (the `device` transport) and the
/// kernels at the two ends of a shared step (`shaders/shared.wgsl`).
struct SharedIo {
    /// `capacity x (obs_dim + 1)`: the worker's observation rows and cube heights.
    phys: wgpu::Buffer,
    /// `capacity x act_dim`: the applied actions, for the worker.
    act: wgpu::Buffer,
    /// The sensor offsets of a step: raw's `n x obs_dim`, then recovery's.
    noise: wgpu::Buffer,
    sense: wgpu::ComputePipeline,
    sense_bind: wgpu::BindGroup,
    emit: wgpu::ComputePipeline,
    emit_bind: wgpu::BindGroup,
    /// What these buffers add to the backend's buffer bytes (taken off again when replaced).
    bytes: u64,
}

fn storage(device: &wgpu::Device, label: &str, floats: usize, limits: &wgpu::Limits) -> Result<wgpu::Buffer> {
    let bytes = (floats.max(1) * 4) as u64;
    if bytes > limits.max_storage_buffer_binding_size || bytes > limits.max_buffer_size {
        return Err(TriageError::Gpu(format!(
            "buffer '{label}' needs {} MiB, over this adapter's limit of {} MiB per storage buffer; \
             use a smaller capacity (--envs) or split the run",
            bytes >> 20,
            limits.max_storage_buffer_binding_size.min(limits.max_buffer_size) >> 20
        )));
    }
    Ok(device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes,
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC,
        mapped_at_creation: false,
    }))
}

fn uniform(device: &wgpu::Device, label: &str, bytes: u64) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes,
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

/// How the shaders are built: without wgpu's runtime checks, with workgroup memory zeroed at
/// each workgroup's start (WebGPU's rule).
#[derive(Debug, Clone, Copy)]
pub(crate) struct ShaderBuild {
    pub(crate) unchecked: bool,
    pub(crate) zero_workgroup: bool,
}

pub(crate) fn pipeline(device: &wgpu::Device, source: &str, entry: &str, build: ShaderBuild) -> wgpu::ComputePipeline {
    pipeline_with(device, source, entry, build, &[])
}

/// [`pipeline`] with values for the shader's pipeline-overridable constants.
fn pipeline_with(device: &wgpu::Device, source: &str, entry: &str, build: ShaderBuild, constants: &[(&str, f64)]) -> wgpu::ComputePipeline {
    let desc = wgpu::ShaderModuleDescriptor { label: Some(entry), source: wgpu::ShaderSource::Wgsl(source.into()) };
    let module = if build.unchecked {
        // SAFETY: every index into workgroup and private arrays in shaders/ is in range by
        // construction (tile offsets below the tile sizes), every global read and write is
        // guarded by an explicit row/column test against the uniform sizes the host checked
        // against the buffers it allocated, and every loop is bounded by a uniform size.
        unsafe { device.create_shader_module_trusted(desc, wgpu::ShaderRuntimeChecks::unchecked()) }
    } else {
        device.create_shader_module(desc)
    };
    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(entry),
        layout: None,
        module: &module,
        entry_point: Some(entry),
        compilation_options: wgpu::PipelineCompilationOptions { constants, zero_initialize_workgroup_memory: build.zero_workgroup },
        cache: None,
    })
}

/// [`pipeline`] for the experimental tensor-core kernels: a shader or pipeline the driver
/// rejects (validation or an internal compile error) comes back as a configuration error that
/// names the option, not as wgpu's uncaptured-error panic.
fn checked_pipeline(device: &wgpu::Device, source: &str, entry: &str, build: ShaderBuild, info: &AdapterSummary) -> Result<wgpu::ComputePipeline> {
    let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let internal = device.push_error_scope(wgpu::ErrorFilter::Internal);
    let pipe = pipeline(device, source, entry, build);
    let errors = [pollster::block_on(internal.pop()), pollster::block_on(validation.pop())];
    match errors.into_iter().flatten().next() {
        None => Ok(pipe),
        Some(e) => Err(TriageError::Config(format!("--tensor-split-rows-from: {info} rejected the tensor-core kernel {entry} ({e}); run without it"))),
    }
}

pub(crate) fn bind(device: &wgpu::Device, pipe: &wgpu::ComputePipeline, entries: &[(u32, &wgpu::Buffer)]) -> wgpu::BindGroup {
    let layout = pipe.get_bind_group_layout(0);
    let e: Vec<wgpu::BindGroupEntry> = entries.iter().map(|(b, buf)| wgpu::BindGroupEntry { binding: *b, resource: buf.as_entire_binding() }).collect();
    device.create_bind_group(&wgpu::BindGroupDescriptor { label: None, layout: &layout, entries: &e })
}

fn groups(n: usize, size: u32) -> u32 {
    (n as u32).div_ceil(size)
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
        // auto: the H100's per-layer rules on hardware; on a software adapter (a CPU running
        // the shaders) the double-buffered 128 x 128 kernel for wide layers and vec4-read
        // 64 x 64 tiles for the others, fastest there at every measured size (vec4-read 64 x 64
        // tiles throughout where the adapter lacks the first one's workgroup memory)
        let tiles = match opts.tiles {
            Tiles::Auto if info.software && limits.max_compute_workgroup_storage_size >= DB_SHARED_BYTES => Tiles::Software,
            Tiles::Auto if info.software => Tiles::Small4,
            Tiles::Auto => Tiles::H100,
            t => t,
        };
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
        if opts.tensor_split_rows_from.is_some() {
            if tiles != Tiles::H100 {
                return Err(TriageError::Config(
                    "--tensor-split-rows-from works with the h100 rules (--tiles auto on a hardware adapter, or --tiles h100)".into(),
                ));
            }
            features |= coop_features(&adapter, &info)?;
        }
        let (device, queue) = open_device(&adapter, &info, features)?;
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
        // how many members each of the ensemble's dispatches takes (see make_passes below)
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
        let ens_fused = tiles == Tiles::Fused && fused_fits(&ens_layers);
        // the ensemble head's folded weights, where it stands for the last layer (it needs every
        // member's last hidden layer in one binding)
        let head_weights =
            (!opts.split_head && !ens_fused && chunk_members == k && head_fits(&members)).then(|| pack_head(&mut pack, &members, &(0..a).collect::<Vec<_>>()));
        // the head of the scores alone: the outputs in G only, where those are fewer
        let g_cols = spec.reliable_outputs();
        let head_g = head_weights.as_ref().filter(|_| !opts.head_all_outputs && g_cols.len() < a).map(|_| pack_head(&mut pack, &members, &g_cols));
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

        let build = ShaderBuild { unchecked: !opts.checked_shaders, zero_workgroup: !opts.no_workgroup_zeroing };
        let dense_src = format!("{MLP_WGSL}\n{DENSE_WGSL}");
        let shared = limits.max_compute_workgroup_storage_size;
        let vec4_k = opts.vec4_k_step.unwrap_or(VEC4_K_STEP);
        let wide_unroll = opts.wide_unroll.unwrap_or(WIDE_UNROLL);
        if vec4_k != 8 && vec4_k != 16 {
            return Err(TriageError::Config(format!("--vec4-k-step {vec4_k}: the 128 x 128 vec4 kernel takes k-steps of 8 or 16")));
        }
        let flag = |b: bool| if b { 1.0 } else { 0.0 };
        if opts.vec4_double_buffer && vec4_k != 8 {
            return Err(TriageError::Config("--vec4-double-buffer needs --vec4-k-step 8 (two sets of 16 would need 33 KiB of workgroup memory)".into()));
        }
        let sets = if opts.vec4_double_buffer { 2 } else { 1 };
        let vec4_bytes = vec4_shared_bytes(vec4_k, sets);
        if vec4_bytes > shared {
            return Err(TriageError::Config(format!(
                "--vec4-k-step {vec4_k}{}: the 128 x 128 vec4 kernel needs {vec4_bytes} bytes of workgroup memory; {info} offers {shared}; use --vec4-k-step 8 without --vec4-double-buffer",
                if opts.vec4_double_buffer { " --vec4-double-buffer" } else { "" }
            )));
        }
        // the h100 rules' two-set vec4 kernel for large batches: at a k-step of 8 with the
        // prefetch, unless every size has it already or it was turned off, and where the
        // adapter has its workgroup memory
        let sets2_fits = Kernel::Vec4Sets2.fits(&limits);
        let vec4_db = vec4_k == 8 && !opts.vec4_no_prefetch && !opts.vec4_double_buffer && !opts.vec4_single_buffer && sets2_fits;
        let small4 = [("SMALL4_UNROLL", flag(opts.small4_unroll))];
        let vec4_build = |k: u32, prefetch: bool, sets: u32| {
            [("WIDE_UNROLL", flag(wide_unroll)), ("VEC4_K", k as f64), ("VEC4_PREFETCH", flag(prefetch)), ("VEC4_SETS", sets as f64)]
        };
        let wide = vec4_build(vec4_k, !opts.vec4_no_prefetch, sets);
        let sets2 = vec4_build(8, true, 2);
        // its own k-step of 8; only its part of the vec4 kernel's A tile
        let vec4w = [("VEC4_K", 8.0), ("VEC4_SETS", 1.0)];
        // its k-step of 8 and its taller A tile
        let tall = [("VEC4_K", 8.0), ("VEC4_SETS", 1.0), ("WA_LEN", VEC4_TALL_A_VEC4S as f64)];
        if opts.vec4_tall && !Kernel::Vec4Tall.fits(&limits) {
            return Err(TriageError::Config(format!(
                "--vec4-tall needs workgroups of {VEC4_TALL_INVOCATIONS} invocations (16 x 32); {info} offers {} ({} in y); run without it",
                limits.max_compute_invocations_per_workgroup, limits.max_compute_workgroup_size_y
            )));
        }
        let coop_src = coop_source();
        let coop_pipe = opts.tensor_split_rows_from.map(|_| checked_pipeline(&device, &coop_src, Kernel::Coop.entry(), build, &info)).transpose()?;
        // the dense kernels' pipelines, built as layers take them: one per kernel and
        // activation (the activation a constant of the build), or with `runtime_activation` one
        // per kernel; `None` where the adapter lacks the kernel's workgroup memory (or, for the
        // tall kernel, its 512 invocations)
        let dense_built = std::cell::RefCell::new(std::collections::HashMap::new());
        let dense_pipe = |k: Kernel, act: u32| -> Option<wgpu::ComputePipeline> {
            if k == Kernel::Coop {
                return coop_pipe.clone();
            }
            let act = (!opts.runtime_activation).then_some(act);
            let mut built = dense_built.borrow_mut();
            built
                .entry((k, act))
                .or_insert_with(|| {
                    let mut constants: Vec<(&str, f64)> = match k {
                        Kernel::Vec4 => wide.to_vec(),
                        Kernel::Vec4W => vec4w.to_vec(),
                        Kernel::Vec4Sets2 => sets2.to_vec(),
                        Kernel::Vec4Tall => tall.to_vec(),
                        Kernel::Wide => wide[..1].to_vec(),
                        Kernel::Small4 | Kernel::Small4V => small4.to_vec(),
                        _ => Vec::new(),
                    };
                    constants.extend(act.map(|a| ("ACT", a as f64)));
                    k.fits(&limits).then(|| pipeline_with(&device, &dense_src, k.entry(), build, &constants))
                })
                .clone()
        };
        if let (Tiles::Vec4db | Tiles::Shallow | Tiles::Software, false) = (tiles, DB_SHARED_BYTES <= shared) {
            return Err(TriageError::Config(format!(
                "--tiles {} needs {DB_SHARED_BYTES} bytes of workgroup memory; {info} offers {shared}; use another --tiles",
                clap::ValueEnum::to_possible_value(&tiles).map(|v| v.get_name().to_string()).unwrap_or_default()
            )));
        }
        let fused_pipe = if tiles == Tiles::Fused {
            if limits.max_compute_workgroup_storage_size < FUSED_SHARED_BYTES {
                return Err(TriageError::Config(format!(
                    "--tiles fused needs {FUSED_SHARED_BYTES} bytes of workgroup memory; {info} offers {}; use another --tiles",
                    limits.max_compute_workgroup_storage_size
                )));
            }
            Some(pipeline(&device, &format!("{MLP_WGSL}\n{FUSED_WGSL}"), "mlp_fused", build))
        } else {
            None
        };
        // MLPs the fused kernel cannot hold run per layer under the H100 rules
        let layer_tiles = if tiles == Tiles::Fused { Tiles::H100 } else { tiles };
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
        let pred = mk("pred", cap * a)?;
        let out = mk("out", cap * packed_row(ad))?;
        // the largest readback (the step's packed output, or the prediction with the epistemic
        // score), then room for the two timestamps at an 8-byte boundary
        let staging_bytes = (cap * packed_row(ad).max(a + 1)) as u64 * 4 + 8 + timer.as_ref().map_or(TIMESTAMP_BYTES, |t| t.bytes);
        buffer_bytes.set(buffer_bytes.get() + staging_bytes);
        let staging = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("staging"),
            size: staging_bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let misc = uniform(&device, "misc", std::mem::size_of::<MiscParams>() as u64);

        // One dispatch per layer per chunk of members; a chunk's hidden buffers must fit the
        // adapter's storage-binding limit (lavapipe: 128 MiB), so large batches use more chunks.
        let make_passes = |layers: &[StackedLayer],
                           first_in: &wgpu::Buffer,
                           first_stride: usize,
                           outs: &[wgpu::Buffer],
                           final_out: Option<(&wgpu::Buffer, usize)>,
                           chunk: (usize, usize)|
         -> Vec<LayerPass> {
            let (start, members) = chunk;
            let mut passes: Vec<LayerPass> = Vec::with_capacity(layers.len());
            for (i, l) in layers.iter().enumerate() {
                let last = i + 1 == layers.len();
                let (x, xs, xm) = if i == 0 { (first_in, first_stride, 0) } else { (&outs[i - 1], layers[i - 1].n, cap * layers[i - 1].n) };
                let (y, y_off) = match (last, final_out) {
                    (true, Some((buf, stride))) => (buf, start * stride),
                    _ => (&outs[i], 0),
                };
                let s = start as u32;
                let maps = l.maps(s);
                // the kernels that write 4 consecutive columns store them as one vec4 where
                // the output's rows and offset are whole vec4s
                let out_vec4 = if l.n % 4 == 0 && y_off % 4 == 0 { FLAG_OUT_VEC4 } else { 0 };
                let params = DenseParams {
                    m: 0,
                    k: l.k as u32,
                    n: l.n as u32,
                    act: l.act,
                    x_stride: xs as u32,
                    x_member: xm as u32,
                    y_stride: l.n as u32,
                    y_member: (cap * l.n) as u32,
                    w_off: l.w_off + s * (l.k * l.w_stride) as u32,
                    w_member: (l.k * l.w_stride) as u32,
                    w_stride: l.w_stride as u32,
                    b_off: l.b_off + s * l.n as u32,
                    b_member: l.n as u32,
                    in_shift_off: maps.in_shift,
                    in_scale_off: maps.in_scale,
                    in_member: l.k as u32,
                    flags: maps.flags | out_vec4,
                    clip: maps.clip,
                    out_scale_off: maps.out_scale,
                    out_shift_off: maps.out_shift,
                    out_member: l.n as u32,
                    y_off: y_off as u32,
                    // the tensor-core kernel's scale of this dispatch's weights
                    coop_scale: {
                        let w_first = (l.w_off + s * (l.k * l.w_stride) as u32) as usize;
                        coop_scale(&pack.data[w_first..w_first + members * l.k * l.w_stride])
                    },
                    ..Default::default()
                };
                let ubuf = uniform(&device, "dense params", std::mem::size_of::<DenseParams>() as u64);
                let wide = l.n >= WIDE_MIN_OUTPUTS;
                let whole_vec4s = l.k % 4 == 0 && xs % 4 == 0 && xm % 4 == 0;
                let small4 = if whole_vec4s { Kernel::Small4V } else { Kernel::Small4 };
                let kernel = match (wide, whole_vec4s, layer_tiles) {
                    (true, true, Tiles::Vec4) => Kernel::Vec4,
                    (true, true, Tiles::Vec4w) => Kernel::Vec4W,
                    (true, true, Tiles::Vec4db | Tiles::Software) => Kernel::Vec4Db,
                    (_, _, Tiles::Software) => small4,
                    (_, true, Tiles::Shallow) if l.k <= SHALLOW_MAX_K => Kernel::Shallow,
                    (true, _, Tiles::Wide) => Kernel::Wide,
                    (_, _, Tiles::Small4) => small4,
                    (_, _, Tiles::Narrow) if l.n <= NARROW_MAX_OUTPUTS => Kernel::Narrow,
                    (_, true, Tiles::Splitk) => Kernel::SplitK,
                    _ => Kernel::Tile64,
                };
                // the vec4 kernels read the weights and the input as vec4 arrays (bindings 4, 5)
                let bind_for = |k: Kernel| {
                    let pipe = &dense_pipe(k, l.act).expect("a kernel chosen only where its pipeline can be built");
                    // and all but the scalar 64 x 64 kernel may store vec4s (binding 6, y again)
                    let bind = match k {
                        Kernel::Vec4
                        | Kernel::Vec4W
                        | Kernel::Vec4Sets2
                        | Kernel::Vec4Tall
                        | Kernel::Small4V
                        | Kernel::SplitK
                        | Kernel::Vec4Db
                        | Kernel::Shallow
                        | Kernel::Coop => bind(&device, pipe, &[(0, &ubuf), (1, &weights), (4, &weights), (5, x), (3, y), (6, y)]),
                        Kernel::Tile64 => bind(&device, pipe, &[(0, &ubuf), (1, &weights), (2, x), (3, y)]),
                        Kernel::Wide | Kernel::Small4 | Kernel::Narrow => bind(&device, pipe, &[(0, &ubuf), (1, &weights), (2, x), (3, y), (6, y)]),
                    };
                    (k, pipe.clone(), bind)
                };
                let coop_from = opts.tensor_split_rows_from;
                let shape = AutoShape { k: l.k, n: l.n, members, whole_vec4s, vec4w: opts.vec4_wide_cols, vec4_db, vec4_tall: opts.vec4_tall, coop_from };
                let auto = (layer_tiles == Tiles::H100).then_some(shape);
                let kernels = auto.map_or_else(|| vec![kernel], auto_choices).into_iter().map(bind_for).collect();
                passes.push(LayerPass {
                    params,
                    uniform: ubuf,
                    out_cols: l.n as u32,
                    members: members as u32,
                    kernels,
                    auto,
                    layer: i + 1,
                    member_range: None,
                });
            }
            passes
        };
        let make_fused = |layers: &[StackedLayer], x: &wgpu::Buffer, x_stride: usize, y: &wgpu::Buffer, y_member: usize, members: usize| {
            let pipe = fused_pipe.as_ref().expect("built with Tiles::Fused");
            let ubuf = uniform(&device, "fused params", std::mem::size_of::<FusedParams>() as u64);
            let bind = bind(&device, pipe, &[(0, &ubuf), (1, &weights), (4, &weights), (2, x), (3, y)]);
            MlpPasses::Fused(Box::new(FusedPass { params: fused_params(layers, x_stride, y_member), uniform: ubuf, bind, members: members as u32 }))
        };
        let mut scratch = Vec::new();
        // each member's output, read by the epistemic kernel (not used with the head)
        let ens_out = mk("ens_out", if head_weights.is_some() { 1 } else { k * cap * a })?;
        let mut head_input = None;
        let mut last_hidden: Option<(wgpu::Buffer, DenseParams)> = None;
        let ens_passes = if ens_fused {
            make_fused(&ens_layers, &ens_in, od + ad, &ens_out, cap * a, k)
        } else if head_weights.is_some() {
            // every layer but the last, all members in one dispatch each
            let body = &ens_layers[..ens_layers.len() - 1];
            let outs = body.iter().enumerate().map(|(i, l)| mk(&format!("ens_h{i}"), k * cap * l.n)).collect::<Result<Vec<_>>>()?;
            let passes = make_passes(body, &ens_in, od + ad, &outs, None, (0, k));
            head_input = outs.last().cloned();
            // what the fused head's first kernel reads: the last hidden layer's input
            if let (Some(l), true) = (passes.last(), body.len() >= 2) {
                last_hidden = Some((outs[body.len() - 2].clone(), l.params));
            }
            scratch.extend(outs);
            MlpPasses::Layers(passes)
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
                let mut chunk = make_passes(&ens_layers, &ens_in, od + ad, &outs, Some((&ens_out, cap * a)), (start, members));
                if chunk_members < k {
                    chunk.iter_mut().for_each(|p| p.member_range = Some((start + 1, start + members)));
                }
                passes.extend(chunk);
                scratch.extend(outs);
                start += members;
            }
            MlpPasses::Layers(passes)
        };
        let pol_fused = fused_pipe.is_some() && fused_fits(&pol_layers);
        let mut pol_bufs = Vec::new();
        for (i, l) in pol_layers.iter().enumerate() {
            // fused, only the output has a buffer
            if !pol_fused || i + 1 == pol_layers.len() {
                pol_bufs.push(mk(&format!("pol_h{i}"), cap * l.n)?);
            }
        }
        let pol_out = pol_bufs[pol_bufs.len() - 1].clone();
        let (pol_passes_used, pol_passes_raw) = if pol_fused {
            (make_fused(&pol_layers, &used, od, &pol_out, 0, 1), make_fused(&pol_layers, &obs_raw, od, &pol_out, 0, 1))
        } else {
            (
                MlpPasses::Layers(make_passes(&pol_layers, &used, od, &pol_bufs, None, (0, 1))),
                MlpPasses::Layers(make_passes(&pol_layers, &obs_raw, od, &pol_bufs, None, (0, 1))),
            )
        };
        // the step's dispatches: 4 score and gate kernels, the ensemble's and the policy's layers
        let dispatches = 4 + ens_passes.dispatches() + pol_passes_used.dispatches();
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
                let pipe = pipeline_with(&device, &head_src, "ensemble_head", build, &[("HEAD_UNROLL", flag(opts.head_unroll))]);
                // a head's parameters and the bind entries of its kernels
                let head_uniform = |hw: &HeadWeights| {
                    let ubuf = uniform(&device, "head params", std::mem::size_of::<HeadParams>() as u64);
                    queue.write_buffer(&ubuf, 0, bytemuck::bytes_of(&hw.params(k, cap, &pack.data)));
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
                    LargeHead { pipe, bind, label: head_label(h, a, k, "ensemble_head_bcast"), from: bcast_from }
                });
                // the tensor-core head, where its 16-input steps and 48 columns hold the head
                let coop = opts
                    .tensor_split_rows_from
                    .filter(|_| h.kin % COOP_K == 0 && h.quads <= COOP_HEAD_MAX_QUADS)
                    .map(|from| {
                        let pipe = checked_pipeline(&device, &coop_head_source(), "ensemble_head_coop", build, &info)?;
                        let bind = bind(&device, &pipe, &entries);
                        Ok::<_, TriageError>(LargeHead { pipe, bind, label: head_label(h, a, k, "ensemble_head_coop"), from })
                    })
                    .transpose()?;
                // the same kernels over G's outputs alone, for the calls that want only the score
                let scores_only = head_g.as_ref().zip(ubuf_g.as_ref()).map(|(g, ubuf)| {
                    let entries = head_entries(ubuf);
                    let rebind =
                        |l: &LargeHead, kernel: &str| LargeHead { bind: bind(&device, &l.pipe, &entries), label: head_label(g, a, k, kernel), ..l.clone() };
                    Box::new(EndBinds {
                        bind: bind(&device, &pipe, &entries),
                        label: head_label(g, a, k, "ensemble_head"),
                        bcast: bcast.as_ref().map(|l| rebind(l, "ensemble_head_bcast")),
                        coop: coop.as_ref().map(|l| rebind(l, "ensemble_head_coop")),
                        _params: Some(ubuf.clone()),
                    })
                });
                let fused_from = opts.head_fused_rows_from.unwrap_or(usize::MAX);
                let fused = match (&last_hidden, fused_from) {
                    (_, usize::MAX) | (None, _) => None,
                    (Some((x, l)), _) => {
                        let slices = k * (l.n as usize).div_ceil(WIDE_TILE as usize);
                        let slice_floats = cap * h.quads * 4;
                        let whole_vec4s = l.k % 4 == 0 && l.x_stride % 4 == 0 && l.x_member % 4 == 0;
                        let fits = (slices * slice_floats * 4) as u64 <= limit;
                        (whole_vec4s && fits)
                            .then(|| -> Result<FusedHead> {
                                let partials = mk("head partials", slices * slice_floats)?;
                                // the two-set build of the vec4 kernel where the adapter has its
                                // workgroup memory (16-column rounds), else one set (8-column rounds)
                                let sets = if sets2_fits { 2 } else { 1 };
                                let pipe = pipeline_with(&device, &dense_src, "dense_vec4_head", build, &vec4_build(8, true, sets));
                                let params = DenseParams {
                                    y_off: 0,
                                    y_member: slice_floats as u32,
                                    flags: l.flags & !FLAG_OUT_VEC4,
                                    head_quads: h.quads as u32,
                                    head_w4: h.w_off / 4,
                                    ..*l
                                };
                                let ubuf = uniform(&device, "fused head params", std::mem::size_of::<DenseParams>() as u64);
                                let bind_l = bind(&device, &pipe, &[(0, &ubuf), (1, &weights), (4, &weights), (5, x), (6, &partials)]);
                                let finish_pipe = pipeline(&device, &head_src, "ensemble_head_partials", build);
                                let fp = HeadParams {
                                    quads: h.quads as u32,
                                    slices: slices as u32,
                                    x_member4: (slice_floats / 4) as u32,
                                    b_off: h.b_off,
                                    cols: h.cols as u32,
                                    cols_off: h.cols_off,
                                    ..Default::default()
                                };
                                let fbuf = uniform(&device, "head partials params", std::mem::size_of::<HeadParams>() as u64);
                                queue.write_buffer(&fbuf, 0, bytemuck::bytes_of(&fp));
                                let finish_bind = bind(
                                    &device,
                                    &finish_pipe,
                                    &[(0, &misc), (1, &weights), (3, &partials), (4, &obs_raw), (5, &ens_in), (6, &epis), (7, &pred), (8, &fbuf)],
                                );
                                scratch.push(partials);
                                Ok(FusedHead {
                                    pipe,
                                    params,
                                    uniform: ubuf,
                                    bind: bind_l,
                                    members: k as u32,
                                    label: format!("ensemble layer {} ({}x{}, {k} members, dense_vec4_head)", ens_layers.len() - 1, l.k, l.n),
                                    finish_pipe,
                                    finish_bind,
                                    finish_label: format!("ensemble head ({slices} partial sums x {a}, ensemble_head_partials)"),
                                    _finish_params: fbuf,
                                    from: fused_from,
                                })
                            })
                            .transpose()?
                    }
                };
                EnsembleEnd { pipe, rows: HEAD_ROWS, all: EndBinds { bind: bind_small, label, _params: Some(ubuf), bcast, coop }, fused, scores_only }
            }
            _ => {
                let pipe = pipeline(&device, &scores_src, "epistemic", build);
                let bind = bind(&device, &pipe, &[(0, &misc), (1, &weights), (2, &obs_raw), (4, &ens_out), (5, &ens_in), (6, &epis), (7, &pred)]);
                let all = EndBinds { bind, label: "epistemic".into(), _params: None, bcast: None, coop: None };
                EnsembleEnd { pipe, rows: SCORE_ROWS, all, fused: None, scores_only: None }
            }
        };
        let select_bind = bind(&device, &select_pipe, &[(0, &misc), (1, &alea), (2, &epis), (3, &obs_raw), (4, &obs_rec), (5, &used), (6, &flags)]);
        let finalize_bind =
            bind(&device, &finalize_pipe, &[(0, &misc), (1, &alea), (2, &epis), (5, &used), (7, &flags), (8, &pol_out), (9, &out), (10, &ens_in)]);

        let head_fused = ens_end.fused.is_some();
        let head_bcast = ens_end.all.bcast.is_some();
        Ok(GpuBackend {
            spec,
            capacity,
            adapter: info,
            device,
            queue,
            fused: fused_pipe,
            mahalanobis: mahal_pipe,
            mahal_lanes: mahal_lanes_pipe,
            mahal_rows_from,
            select: select_pipe,
            finalize: finalize_pipe,
            misc_template,
            misc,
            obs_raw,
            obs_rec,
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
            encode_late: opts.encode_late,
            split_head: opts.split_head,
            build_note: [
                (vec4_k != VEC4_K_STEP).then(|| format!(", vec4 k-step {vec4_k}")),
                (wide_unroll != WIDE_UNROLL).then(|| format!(", wide k loop {}", if wide_unroll { "written out" } else { "looped" })),
                opts.vec4_no_prefetch.then(|| ", vec4 without prefetch".to_string()),
                opts.vec4_double_buffer.then(|| ", vec4 double-buffered".to_string()),
                opts.small4_unroll.then(|| ", small4 k loop written out".to_string()),
                opts.vec4_wide_cols.then(|| ", 128x256 vec4 tiles where auto takes 128x128".to_string()),
                opts.vec4_tall.then(|| ", 256x128 vec4 tiles of 512 invocations where auto takes 128x128".to_string()),
                opts.vec4_single_buffer.then(|| ", vec4 single-buffered at every size".to_string()),
                opts.head_unroll.then(|| ", head unrolled".to_string()),
                opts.head_all_outputs.then(|| ", head computes every output on every call".to_string()),
                opts.head_fused_rows_from.map(|r| match head_fused {
                    true => format!(", last hidden layer and head fused from {r} rows"),
                    false => ", head fusion asked for but not possible here (no ensemble head, inputs not whole vec4s, or its partial sums over one binding)"
                        .to_string(),
                }),
                opts.head_bcast_rows_from.map(|r| match head_bcast {
                    true => format!(", broadcast head from {r} rows"),
                    false => format!(", broadcast head asked for but not possible here (no ensemble head, or over {} outputs)", 4 * HEAD_BCAST_MAX_QUADS),
                }),
                opts.no_workgroup_zeroing.then(|| ", no workgroup zeroing".to_string()),
                opts.tensor_split_rows_from.map(|r| format!(", tensor cores (f16 pairs) from {r} rows")),
            ]
            .into_iter()
            .flatten()
            .collect(),
            max_groups: opts.max_groups.unwrap_or(MAX_GROUPS).clamp(1, MAX_GROUPS),
            // (new() refused `profile` above unless the adapter has timestamps)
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

    /// Fills every intermediate and output buffer with NaN (tests: a value not written shows).
    pub fn poison(&mut self) {
        let bufs: Vec<&wgpu::Buffer> = [&self.used, &self.alea, &self.epis, &self.pred, &self.out].into_iter().chain(self.scratch.iter()).collect();
        for b in bufs {
            let nan = vec![f32::NAN; (b.size() / 4) as usize];
            self.queue.write_buffer(b, 0, bytemuck::cast_slice(&nan));
        }
        self.queue.submit([]);
    }

    fn set_batch(&mut self, n: usize) {
        if n == self.last_n {
            return;
        }
        for passes in [&mut self.ens_passes, &mut self.pol_passes_used, &mut self.pol_passes_raw] {
            passes.set_rows(&self.queue, n);
        }
        if let Some(f) = self.ens_end.fused.as_mut() {
            f.params.m = n as u32;
            self.queue.write_buffer(&f.uniform, 0, bytemuck::bytes_of(&f.params));
        }
        self.last_n = n;
    }

    fn write_misc(&self, n: usize, has_prev: bool, gates: Option<&crate::controller::Gates>) {
        let mut m = self.misc_template;
        m.n = n as u32;
        m.has_prev = has_prev as u32;
        if let Some(g) = gates {
            m.recover_rule = g.recover.code();
            m.dampen_rule = g.dampen.code();
            m.tau_alea = g.tau_alea;
            m.tau_epis = g.tau_epis;
            m.keep = g.keep();
        }
        self.queue.write_buffer(&self.misc, 0, bytemuck::bytes_of(&m));
    }

    fn pack_ens_in(&mut self, prev_obs: &[f32], prev_act: &[f32], n: usize) {
        let (od, ad) = (self.spec.obs_dim, self.spec.act_dim);
        self.host_in.clear();
        for i in 0..n {
            self.host_in.extend_from_slice(&prev_obs[i * od..(i + 1) * od]);
            self.host_in.extend_from_slice(&prev_act[i * ad..(i + 1) * ad]);
        }
        self.queue.write_buffer(&self.ens_in, 0, bytemuck::cast_slice(&self.host_in));
    }

    /// The uploads of a stand-alone epistemic score of `n` rows (`epistemic`, `scores`): the
    /// batch size, the per-step parameters, the observation and the ensemble's input (which no
    /// longer holds the last step's).
    fn stage_epistemic(&mut self, prev_obs: &[f32], prev_act: &[f32], obs: &[f32], n: usize) {
        self.set_batch(n);
        self.write_misc(n, true, None);
        self.queue.write_buffer(&self.obs_raw, 0, bytemuck::cast_slice(obs));
        self.carried = None;
        self.pack_ens_in(prev_obs, prev_act, n);
    }

    fn encode_dense(&self, pass: &mut wgpu::ComputePass<'_>, passes: &MlpPasses, n: usize, what: &str) {
        self.encode_dense_but(pass, passes, n, what, 0);
    }

    /// [`encode_dense`](Self::encode_dense) without the last `skip` layers.
    fn encode_dense_but(&self, pass: &mut wgpu::ComputePass<'_>, passes: &MlpPasses, n: usize, what: &str, skip: usize) {
        let layers = match passes {
            MlpPasses::Layers(layers) => layers,
            MlpPasses::Fused(f) => {
                pass.set_pipeline(self.fused.as_ref().expect("fused passes come with the pipeline"));
                pass.set_bind_group(0, &f.bind, &[]);
                pass.dispatch_workgroups(groups(n, FUSED_ROWS), f.members, 1);
                self.mark(pass, || {
                    let m = if f.members > 1 { format!(", {} members", f.members) } else { String::new() };
                    format!("{what} fused ({} layers{m}, mlp_fused)", f.params.layers)
                });
                return;
            }
        };
        for l in &layers[..layers.len().saturating_sub(skip)] {
            let (kernel, pipe, bind) = match l.auto {
                Some(shape) => {
                    let k = auto_kernel(shape, n, self.auto_vec4_rows);
                    l.kernels.iter().find(|(c, _, _)| *c == k).expect("auto_choices holds every kernel auto_kernel picks")
                }
                None => &l.kernels[0],
            };
            let (rows, cols) = kernel.tile();
            pass.set_pipeline(pipe);
            pass.set_bind_group(0, bind, &[]);
            pass.dispatch_workgroups(l.out_cols.div_ceil(cols), groups(n, rows), l.members);
            self.mark(pass, || {
                let m = match l.member_range {
                    Some((a, b)) if a < b => format!(", members {a}-{b}"),
                    Some((a, _)) => format!(", member {a}"),
                    None if l.members > 1 => format!(", {} members", l.members),
                    None => String::new(),
                };
                format!("{what} layer {} ({}x{}{m}, {})", l.layer, l.params.k, l.params.n, kernel.entry())
            });
        }
    }

    /// The ensemble's dispatches and the epistemic score (or the head, which does both ends);
    /// `pred`: the mean prediction is read after (the head then computes every output).
    fn encode_ensemble(&self, pass: &mut wgpu::ComputePass<'_>, n: usize, pred: bool) {
        let e = &self.ens_end;
        if let Some(f) = e.fused.as_ref().filter(|f| n >= f.from) {
            self.encode_dense_but(pass, &self.ens_passes, n, "ensemble", 1);
            pass.set_pipeline(&f.pipe);
            pass.set_bind_group(0, &f.bind, &[]);
            pass.dispatch_workgroups(f.params.n.div_ceil(WIDE_TILE), groups(n, WIDE_TILE), f.members);
            self.mark(pass, || f.label.clone());
            self.encode_linear(pass, (&f.finish_pipe, &f.finish_bind, &f.finish_label), n, HEAD_ROWS);
            return;
        }
        self.encode_dense(pass, &self.ens_passes, n, "ensemble");
        let b = e.scores_only.as_deref().filter(|_| !pred).unwrap_or(&e.all);
        if let Some(l) = b.coop.as_ref().filter(|l| n >= l.from) {
            self.encode_linear(pass, (&l.pipe, &l.bind, &l.label), n, COOP_HEAD_ROWS);
            return;
        }
        match b.bcast.as_ref().filter(|l| n >= l.from) {
            Some(l) => self.encode_linear(pass, (&l.pipe, &l.bind, &l.label), n, HEAD_BCAST_ROWS),
            None => self.encode_linear(pass, (&e.pipe, &b.bind, &b.label), n, e.rows),
        }
    }

    /// With `profile`: a timestamp after the dispatch just encoded, labelled.
    fn mark(&self, pass: &mut wgpu::ComputePass<'_>, label: impl FnOnce() -> String) {
        let Some(t) = self.timer.as_ref().filter(|_| self.profile) else { return };
        let mut marks = self.marks.borrow_mut();
        if (marks.len() as u32) < MAX_MARKS {
            marks.push(label());
            pass.write_timestamp(&t.set, marks.len() as u32);
        }
    }

    /// The Mahalanobis score of `n` rows, on the kernel for that batch size.
    fn encode_mahalanobis(&self, pass: &mut wgpu::ComputePass<'_>, n: usize) {
        if n >= self.mahal_rows_from {
            self.encode_linear(pass, (&self.mahalanobis, &self.mahal_bind, "mahalanobis"), n, MAHAL_ROWS);
        } else {
            self.encode_linear(pass, (&self.mahal_lanes, &self.mahal_lanes_bind, "mahalanobis (lanes)"), n, SCORE_ROWS);
        }
    }

    /// One dispatch of a kernel that strides through the batch: `items` work items of which a
    /// workgroup takes `per_group` at a time (at most `max_groups` workgroups; the kernel loops).
    fn encode_linear(&self, pass: &mut wgpu::ComputePass<'_>, kernel: (&wgpu::ComputePipeline, &wgpu::BindGroup, &str), items: usize, per_group: u32) {
        let (pipe, bg, label) = kernel;
        pass.set_pipeline(pipe);
        pass.set_bind_group(0, bg, &[]);
        pass.dispatch_workgroups(groups(items, per_group).clamp(1, self.max_groups), 1, 1);
        self.mark(pass, || label.to_string());
    }

    /// Submits `encode`'s work plus a copy of `dst.len()` values of `src` to staging, then reads them.
    fn run_and_read(&self, encode: impl FnOnce(&mut wgpu::ComputePass<'_>), src: &wgpu::Buffer, dst: &mut [f32]) -> Result<()> {
        self.run_and_read_parts(encode, &mut [(src, dst)])
    }

    /// As [`run_and_read`](Self::run_and_read), with the leading values of several buffers read
    /// back side by side in the one staging buffer (their total within its size).
    fn run_and_read_parts(&self, encode: impl FnOnce(&mut wgpu::ComputePass<'_>), parts: &mut [(&wgpu::Buffer, &mut [f32])]) -> Result<()> {
        let t_submit = std::time::Instant::now();
        let srcs: Vec<(&wgpu::Buffer, u64)> = parts.iter().map(|(b, d)| (*b, (d.len() * 4) as u64)).collect();
        let encoded = self.encode_with_readback(encode, &srcs);
        self.submit_and_read(encoded, t_submit, parts)
    }

    /// `encode`'s pass and the copies of the leading `len` bytes of each source buffer to
    /// staging (with the timestamps after them), as a command buffer not yet submitted.
    fn encode_with_readback(&self, encode: impl FnOnce(&mut wgpu::ComputePass<'_>), srcs: &[(&wgpu::Buffer, u64)]) -> Encoded {
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("step") });
        let bytes: u64 = srcs.iter().map(|(_, len)| len).sum();
        // the timestamps travel in the same readback, after the data
        let timer = self.timer.as_ref().filter(|_| bytes > 0);
        let ts_off = bytes.div_ceil(8) * 8;
        self.marks.borrow_mut().clear();
        {
            // profiling: a timestamp at the start and one after each dispatch (`mark`)
            let timestamp_writes = timer.filter(|_| !self.profile).map(|t| wgpu::ComputePassTimestampWrites {
                query_set: &t.set,
                beginning_of_pass_write_index: Some(0),
                end_of_pass_write_index: Some(1),
            });
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("triage"), timestamp_writes });
            if let Some(t) = timer.filter(|_| self.profile) {
                pass.write_timestamp(&t.set, 0);
            }
            encode(&mut pass);
        }
        let mut at = 0;
        for (src, len) in srcs {
            if *len > 0 {
                enc.copy_buffer_to_buffer(src, 0, &self.staging, at, *len);
            }
            at += len;
        }
        let stamps = if self.profile { self.marks.borrow().len() as u32 + 1 } else { 2 };
        if let Some(t) = timer {
            enc.resolve_query_set(&t.set, 0..stamps, &t.resolve, 0);
            enc.copy_buffer_to_buffer(&t.resolve, 0, &self.staging, ts_off, stamps as u64 * 8);
        }
        Encoded { commands: enc.finish(), bytes, stamps }
    }

    /// Submits `encoded` (after the queue's pending writes) and reads its staged values into
    /// `parts` (their lengths those it was encoded with); `t_submit`: when this call's host
    /// work began, for the host split.
    fn submit_and_read(&self, encoded: Encoded, t_submit: std::time::Instant, parts: &mut [(&wgpu::Buffer, &mut [f32])]) -> Result<()> {
        let Encoded { commands, bytes, stamps } = encoded;
        debug_assert_eq!(bytes, parts.iter().map(|(_, d)| (d.len() * 4) as u64).sum::<u64>());
        let timer = self.timer.as_ref().filter(|_| bytes > 0);
        let ts_off = bytes.div_ceil(8) * 8;
        let stamp_bytes = stamps as u64 * 8;
        self.queue.submit([commands]);
        let t_wait = std::time::Instant::now();
        if bytes == 0 {
            return Ok(());
        }
        let end = if timer.is_some() { ts_off + stamp_bytes } else { bytes };
        let slice = self.staging.slice(0..end);
        map_for_reading(&self.device, &slice, self.spin_wait)?;
        let t_read = std::time::Instant::now();
        {
            let view = slice.get_mapped_range().map_err(|e| TriageError::Gpu(format!("readback: {e}")))?;
            let mut at = 0;
            for (_, dst) in parts.iter_mut() {
                let len = dst.len() * 4;
                dst.copy_from_slice(bytemuck::cast_slice(&view[at..at + len]));
                at += len;
            }
            if let Some(t) = timer {
                let ts: &[u64] = bytemuck::cast_slice(&view[ts_off as usize..end as usize]);
                let secs = |a: u64, b: u64| b.saturating_sub(a) as f64 * t.period_ns * 1e-9;
                self.last_device_s.set(Some(secs(ts[0], ts[ts.len() - 1])));
                if self.profile {
                    let marks = self.marks.borrow();
                    *self.last_profile.borrow_mut() = marks.iter().zip(ts.windows(2)).map(|(m, w)| (m.clone(), secs(w[0], w[1]))).collect();
                }
            }
        }
        self.staging.unmap();
        let now = std::time::Instant::now();
        self.last_split.set(crate::backend::HostSplit {
            upload_s: 0.0,
            submit_s: (t_wait - t_submit).as_secs_f64(),
            wait_s: (t_read - t_wait).as_secs_f64(),
            read_s: (now - t_read).as_secs_f64(),
        });
        Ok(())
    }
}

impl crate::model::ObservationModel {
    /// Column in `[o (obs_dim), a (act_dim)]` of each ensemble input `[o_A, a]`.
    pub fn active_then_actions(&self, obs_dim: usize, act_dim: usize) -> Vec<usize> {
        self.active.iter().copied().chain((0..act_dim).map(|j| obs_dim + j)).collect()
    }
}

impl ScoringBackend for GpuBackend {
    fn name(&self) -> String {
        let tiles = match self.tiles {
            Tiles::Auto | Tiles::H100 => "",
            Tiles::Small => ", 64x64 tiles only",
            Tiles::Wide => ", 128x128 tiles for wide layers",
            Tiles::Vec4 => ", 128x128 vec4 tiles for wide layers",
            Tiles::Vec4w => ", 128x256 vec4 tiles for wide layers",
            Tiles::Small4 => ", 64x64 tiles with vec4 workgroup reads",
            Tiles::Narrow => ", 256x16 tiles for narrow layers",
            Tiles::Splitk => ", split-k 16x64 tiles",
            Tiles::Vec4db => ", double-buffered 128x128 vec4 tiles for wide layers",
            Tiles::Shallow => ", whole-k 64x64 tiles for shallow layers",
            Tiles::Software => ", double-buffered 128x128 vec4 tiles for wide layers, 64x64 vec4 reads for the others",
            Tiles::Fused => ", fused MLPs",
        };
        let checks = if self.checked { ", checked shaders" } else { "" };
        let spin = if self.spin_wait { ", spin wait" } else { "" };
        let late = if self.encode_late { ", encoded on call" } else { "" };
        let head = if self.split_head { ", split head" } else { "" };
        format!("gpu ({}{tiles}{checks}{spin}{late}{head}{})", self.adapter, self.build_note)
    }

    fn spec(&self) -> &EngineSpec {
        &self.spec
    }

    fn capacity(&self) -> usize {
        self.capacity
    }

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

    fn aleatoric(&mut self, obs: &[f32], alea: &mut [f32]) -> Result<()> {
        let n = check_aleatoric(&self.spec, obs, alea, self.capacity)?;
        self.write_misc(n, false, None);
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
        self.write_misc(n, input.has_prev, Some(&input.gates));
        self.queue.write_buffer(&self.obs_raw, 0, bytemuck::cast_slice(input.obs_raw));
        if input.gates.recover != crate::controller::GateRule::Never {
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
        if self.encode_late || self.profile || n == 0 || n > self.capacity {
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
            Some((_, false)) if input.gates.recover != crate::controller::GateRule::Never => {
                return Err(TriageError::Config("the recovery gate can fire, and no recovered sensor offsets were given".into()))
            }
            Some(_) => {}
            None => return Err(TriageError::Config(format!("a shared step of {n} environments said its sensor offsets were staged, and they were not"))),
        }
        self.staged_noise = None;
        self.set_batch(n);
        self.write_misc(n, input.has_prev, Some(&input.gates));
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

impl GpuBackend {
    /// The fused step's dispatches for `n` environments (the ensemble where `has_prev`; the
    /// `sense` and `emit` kernels where `shared`) and the readback of its packed results.
    fn encode_step(&self, n: usize, has_prev: bool, shared: bool) -> Encoded {
        let io = self.shared.as_ref().filter(|_| shared);
        let bytes = (n * packed_row(self.spec.act_dim) * 4) as u64;
        self.encode_with_readback(
            |p| {
                if let Some(io) = io {
                    self.encode_linear(p, (&io.sense, &io.sense_bind, "sense"), n * self.spec.obs_dim, LINEAR_GROUP);
                }
                self.encode_mahalanobis(p, n);
                if has_prev {
                    self.encode_ensemble(p, n, false);
                }
                self.encode_linear(p, (&self.select, &self.select_bind, "select"), n * self.spec.obs_dim, LINEAR_GROUP);
                self.encode_dense(p, &self.pol_passes_used, n, "policy");
                self.encode_linear(p, (&self.finalize, &self.finalize_bind, "finalize"), n * (self.spec.obs_dim + self.spec.act_dim), LINEAR_GROUP);
                if let Some(io) = io {
                    self.encode_linear(p, (&io.emit, &io.emit_bind, "emit"), n * self.spec.act_dim, LINEAR_GROUP);
                }
            },
            &[(&self.out, bytes)],
        )
    }

    /// The fused step's dispatches after its uploads, its readback and unpacking into `out`;
    /// `shared`: the observation comes from the buffer shared with the physics (`sense`) and
    /// the actions go back to it (`emit`).
    fn run_step(&mut self, n: usize, has_prev: bool, shared: bool, upload_s: f64, out: &mut StepOutput) -> Result<()> {
        let ad = self.spec.act_dim;
        let stride = packed_row(ad);
        let mut packed = std::mem::take(&mut self.host_in);
        packed.resize(n * stride, 0.0);
        let shared = shared && self.shared.is_some();
        let t_submit = std::time::Instant::now();
        // the step's work as encoded ahead (`prepare_step`) where it was for this step
        let encoded = match self.ahead.take() {
            Some((key, e)) if key == (n, has_prev, shared) => e,
            _ => self.encode_step(n, has_prev, shared),
        };
        let res = self.submit_and_read(encoded, t_submit, &mut [(&self.out, &mut packed[..])]);
        let t_unpack = std::time::Instant::now();
        if res.is_ok() {
            out.resize(n, ad);
            for (i, rec) in packed.chunks_exact(stride).enumerate() {
                out.alea[i] = rec[0];
                out.epis[i] = rec[1];
                let f = rec[2] as u32;
                out.recovered[i] = f & 1 != 0;
                out.dampened[i] = f & 2 != 0;
                out.actions[i * ad..(i + 1) * ad].copy_from_slice(&rec[3..]);
            }
            self.carried = Some(n);
        }
        self.host_in = packed;
        let mut split = self.last_split.get();
        split.upload_s = upload_s;
        split.read_s += t_unpack.elapsed().as_secs_f64();
        self.last_split.set(split);
        res
    }

    /// Makes the buffers shared with the physics and their kernels: exported as Vulkan external
    /// memory for the worker to map, or (`export` false) plain buffers that the caller writes in
    /// the worker's place ([`share_locally`](Self::share_locally)).
    fn make_shared(&mut self, export: bool) -> Result<Option<crate::interop::SharedExport>> {
        use crate::interop;
        // work encoded ahead names the buffers replaced here
        self.ahead = None;
        let (cap, od, ad) = (self.capacity, self.spec.obs_dim, self.spec.act_dim);
        let limits = self.device.limits();
        let (phys_bytes, act_bytes) = ((cap * (od + 1) * 4) as u64, (cap * ad * 4) as u64);
        let (phys, act, exported) = if export {
            let (phys, pe) = interop::exportable_buffer(&self.device, "shared_obs", phys_bytes)?;
            let (act, ae) = interop::exportable_buffer(&self.device, "shared_act", act_bytes)?;
            let device_uuid = interop::device_uuid(&self.device)?;
            (phys, act, Some(interop::SharedExport { obs: pe, act: ae, capacity: cap, device_uuid }))
        } else {
            (storage(&self.device, "shared_obs", cap * (od + 1), &limits)?, storage(&self.device, "shared_act", cap * ad, &limits)?, None)
        };
        let noise = storage(&self.device, "sensor_offsets", 2 * cap * od, &limits)?;
        let src = format!("{COMMON_WGSL}\n{SHARED_WGSL}");
        let sense = pipeline(&self.device, &src, "sense", self.build);
        let emit = pipeline(&self.device, &src, "emit", self.build);
        let sense_bind = bind(&self.device, &sense, &[(0, &self.misc), (1, &phys), (2, &noise), (3, &self.obs_raw), (4, &self.obs_rec)]);
        let emit_bind = bind(&self.device, &emit, &[(0, &self.misc), (5, &self.out), (6, &act)]);
        let bytes = phys_bytes + act_bytes + (2 * cap * od * 4) as u64;
        // buffers made again (a second worker, a test) replace the earlier ones, which go when
        // the last handle to them does: counted once
        if let Some(old) = self.shared.take() {
            self.buffer_bytes -= old.bytes;
        }
        self.buffer_bytes += bytes;
        self.shared = Some(SharedIo { phys, act, noise, sense, sense_bind, emit, emit_bind, bytes });
        Ok(exported)
    }

    /// The shared buffers as plain device buffers, with no worker: a stand-in physics writes
    /// the worker's rows and reads its actions through [`shared_tap`](Self::shared_tap).
    pub fn share_locally(&mut self) -> Result<()> {
        self.make_shared(false).map(|_| ())
    }

    /// The worker's side of the shared buffers, for a stand-in physics (tests); None before
    /// they are made.
    pub fn shared_tap(&self) -> Option<SharedTap> {
        let io = self.shared.as_ref()?;
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("tap"),
            size: io.act.size(),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let (od, ad) = (self.spec.obs_dim, self.spec.act_dim);
        Some(SharedTap {
            device: self.device.clone(),
            queue: self.queue.clone(),
            phys: io.phys.clone(),
            act: io.act.clone(),
            staging,
            od,
            ad,
            capacity: self.capacity,
        })
    }
}

/// The physics' side of a backend's shared buffers, as the worker uses them: observation rows
/// `[o (obs_dim), height]` in, the actions out (tests' stand-in physics).
#[derive(Clone)]
pub struct SharedTap {
    device: wgpu::Device,
    queue: wgpu::Queue,
    phys: wgpu::Buffer,
    act: wgpu::Buffer,
    staging: wgpu::Buffer,
    od: usize,
    ad: usize,
    capacity: usize,
}

impl SharedTap {
    /// Writes observation rows `[o (obs_dim), height]` into the shared buffer.
    pub fn write_obs(&self, rows: &[f32]) -> Result<()> {
        check_rows("shared observation rows", rows, self.od + 1, rows.len() / (self.od + 1), self.capacity)?;
        // (applied before the queue's next submission: the backend's shared step)
        self.queue.write_buffer(&self.phys, 0, bytemuck::cast_slice(rows));
        Ok(())
    }

    /// The `n x act_dim` actions the last shared step left for the physics.
    pub fn read_actions(&self, n: usize) -> Result<Vec<f32>> {
        if n > self.capacity {
            return Err(TriageError::Capacity { requested: n, capacity: self.capacity });
        }
        let bytes = (n * self.ad * 4) as u64;
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("tap") });
        enc.copy_buffer_to_buffer(&self.act, 0, &self.staging, 0, bytes);
        self.queue.submit([enc.finish()]);
        let slice = self.staging.slice(0..bytes);
        map_for_reading(&self.device, &slice, false)?;
        let v = bytemuck::cast_slice(&slice.get_mapped_range().map_err(|e| TriageError::Gpu(format!("readback: {e}")))?).to_vec();
        self.staging.unmap();
        Ok(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every kernel auto picks, at any batch size, is one whose bind group it prepared; and the
    /// picks follow the measured rules on the default shapes.
    #[test]
    fn auto_picks_only_prepared_kernels() {
        for k in [8, 36, 44, 63, 64, 100, 256] {
            for n in [1, 8, 35, 64, 65, 128, 256, 300] {
                for members in [1, 2, 5] {
                    for (whole_vec4s, vec4w, vec4_db, vec4_tall) in [
                        (false, false, false, false),
                        (true, false, false, false),
                        (false, true, false, false),
                        (true, true, false, false),
                        (true, false, true, false),
                        (true, true, true, false),
                        (true, false, true, true),
                        (false, false, false, true),
                    ] {
                        for coop_from in [None, Some(0), Some(4096)] {
                            let l = AutoShape { k, n, members, whole_vec4s, vec4w, vec4_db, vec4_tall, coop_from };
                            let choices = auto_choices(l);
                            for rows in [1, 16, 255, 256, 1024, 4095, 4096, 16383, 16384, 65536] {
                                let pick = auto_kernel(l, rows, AUTO_VEC4_ROWS);
                                assert!(choices.contains(&pick), "{l:?} at {rows} rows: {pick:?} not in {choices:?}");
                            }
                        }
                    }
                }
            }
        }
        let ens = |k, n| AutoShape { k, n, members: 5, whole_vec4s: true, vec4w: false, vec4_db: false, vec4_tall: false, coop_from: None };
        let pol = |k, n| AutoShape { k, n, members: 1, whole_vec4s: true, vec4w: false, vec4_db: false, vec4_tall: false, coop_from: None };
        assert_eq!(auto_kernel(ens(256, 35), 256, AUTO_VEC4_ROWS), Kernel::SplitK);
        assert_eq!(auto_kernel(ens(256, 35), 1024, AUTO_VEC4_ROWS), Kernel::Small4V);
        assert_eq!(auto_kernel(ens(44, 256), 256, AUTO_VEC4_ROWS), Kernel::Tile64);
        assert_eq!(auto_kernel(ens(256, 256), 65536, AUTO_VEC4_ROWS), Kernel::Vec4);
        let w = |k, n| AutoShape { k, n, members: 5, whole_vec4s: true, vec4w: true, vec4_db: false, vec4_tall: false, coop_from: None };
        let db = |k, n| AutoShape { k, n, members: 5, whole_vec4s: true, vec4w: false, vec4_db: true, vec4_tall: false, coop_from: None };
        let tall = |k, n| AutoShape { k, n, members: 5, whole_vec4s: true, vec4w: false, vec4_db: true, vec4_tall: true, coop_from: None };
        assert_eq!(auto_kernel(tall(256, 256), 65536, AUTO_VEC4_ROWS), Kernel::Vec4Tall);
        assert_eq!(auto_kernel(tall(256, 256), 16384, AUTO_VEC4_ROWS), Kernel::Vec4Tall);
        assert_eq!(auto_kernel(tall(256, 256), 4096, AUTO_VEC4_ROWS), Kernel::Small4V);
        assert_eq!(auto_kernel(db(256, 256), 65536, AUTO_VEC4_ROWS), Kernel::Vec4Sets2);
        assert_eq!(auto_kernel(db(44, 256), 65536, AUTO_VEC4_ROWS), Kernel::Vec4Sets2);
        assert_eq!(auto_kernel(db(256, 256), 32768, AUTO_VEC4_ROWS), Kernel::Vec4);
        assert_eq!(auto_kernel(db(256, 35), 65536, AUTO_VEC4_ROWS), Kernel::Tile64);
        assert_eq!(auto_kernel(w(256, 256), 65536, AUTO_VEC4_ROWS), Kernel::Vec4W);
        assert_eq!(auto_kernel(w(256, 128), 65536, AUTO_VEC4_ROWS), Kernel::Vec4);
        assert_eq!(auto_kernel(w(256, 300), 65536, AUTO_VEC4_ROWS), Kernel::Vec4);
        assert_eq!(auto_kernel(w(256, 512), 65536, AUTO_VEC4_ROWS), Kernel::Vec4W);
        assert_eq!(auto_kernel(w(256, 256), 4096, AUTO_VEC4_ROWS), Kernel::Small4V);
        assert_eq!(auto_kernel(pol(64, 8), 4096, AUTO_VEC4_ROWS), Kernel::SplitK);
        assert_eq!(auto_kernel(pol(64, 8), 16384, AUTO_VEC4_ROWS), Kernel::Tile64);
        assert_eq!(auto_kernel(pol(256, 128), 4096, AUTO_VEC4_ROWS), Kernel::Small4V);
        // the tensor-core kernel from its row count, for deep wide layers with k a multiple of 16
        let coop = |k, n| AutoShape { k, n, members: 5, whole_vec4s: true, vec4w: false, vec4_db: true, vec4_tall: false, coop_from: Some(4096) };
        assert_eq!(auto_kernel(coop(256, 256), 65536, AUTO_VEC4_ROWS), Kernel::Coop);
        assert_eq!(auto_kernel(coop(256, 256), 4096, AUTO_VEC4_ROWS), Kernel::Coop);
        assert_eq!(auto_kernel(coop(256, 256), 4095, AUTO_VEC4_ROWS), Kernel::Small4V);
        assert_eq!(auto_kernel(coop(44, 256), 65536, AUTO_VEC4_ROWS), Kernel::Vec4Sets2);
        assert_eq!(auto_kernel(coop(256, 35), 65536, AUTO_VEC4_ROWS), Kernel::Tile64);
    }
}

#[cfg(test)]
mod coop_shader {
    use super::*;

    /// The tensor-core kernels' modules (what the host builds where the adapter offers them) parse,
    /// validates with every capability and translates to SPIR-V, on any machine.
    #[test]
    fn coop_modules_validate_and_translate() {
        for (src, entry) in [(coop_source(), "dense_coop"), (coop_head_source(), "ensemble_head_coop")] {
            validate_and_translate(&src, entry);
        }
    }

    fn validate_and_translate(src: &str, entry: &str) {
        let module = naga::front::wgsl::parse_str(src).unwrap_or_else(|e| panic!("{entry}: {}", e.emit_to_string(src)));
        let info = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all())
            .validate(&module)
            .unwrap_or_else(|e| panic!("{entry}: {}", e.emit_to_string(src)));
        assert!(module.entry_points.iter().any(|e| e.name == entry));
        let opts = naga::back::spv::Options { lang_version: (1, 3), ..Default::default() };
        let pipe = naga::back::spv::PipelineOptions { shader_stage: naga::ShaderStage::Compute, entry_point: entry.into() };
        let constants = naga::back::PipelineConstants::default();
        let (module, info) = naga::back::pipeline_constants::process_overrides(&module, &info, Some((naga::ShaderStage::Compute, entry)), &constants)
            .expect("the overrides' defaults");
        let words = naga::back::spv::write_vec(&module, &info, &opts, Some(&pipe)).expect("SPIR-V");
        assert!(words.len() > 100);
    }

    /// A module the device rejects comes back from `checked_pipeline` as a configuration error
    /// that names the kernel and the option (not wgpu's uncaptured-error panic), and a valid one
    /// builds; on the default adapter (lavapipe in CI; skipped where there is none, unless
    /// TRIAGE_REQUIRE_GPU=1).
    #[test]
    fn a_rejected_tensor_core_module_is_a_configuration_error() {
        let opts = GpuOptions { allow_software: true, ..Default::default() };
        let adapter = match select_adapter(&opts) {
            Ok(a) => a,
            Err(e) if std::env::var("TRIAGE_REQUIRE_GPU").as_deref() != Ok("1") => return eprintln!("SKIPPED: {e}"),
            Err(e) => panic!("TRIAGE_REQUIRE_GPU=1 but {e}"),
        };
        let info = summary(&adapter.get_info());
        let (device, _queue) = open_device(&adapter, &info, wgpu::Features::empty()).expect("a device");
        let build = ShaderBuild { unchecked: false, zero_workgroup: true };
        let good = "@group(0) @binding(0) var<storage, read_write> v: array<f32>;\n\
                    @compute @workgroup_size(64) fn k(@builtin(global_invocation_id) g: vec3<u32>) { v[g.x] = 2.0 * v[g.x]; }";
        assert!(checked_pipeline(&device, good, "k", build, &info).is_ok());
        // one undefined function: a shader-module error; then a type error: a validation error
        for bad in [good.replace("2.0 * v[g.x]", "undefined_fn(v[g.x])"), good.replace("2.0 * v[g.x]", "g.x")] {
            match checked_pipeline(&device, &bad, "k", build, &info) {
                Err(TriageError::Config(m)) => {
                    assert!(m.contains("--tensor-split-rows-from") && m.contains("rejected the tensor-core kernel k"), "{m}")
                }
                other => panic!("expected a configuration error, got {:?}", other.map(|_| ())),
            }
        }
    }

    /// The weights' scale is a power of two that takes their largest magnitude into
    /// [2^13, 2^14], for magnitudes on both sides of 1; all-zero weights keep 1.
    #[test]
    fn coop_scale_is_a_power_of_two_into_f16s_range() {
        for max in [3e-5f32, 0.01, 0.0625, 0.3, 1.0, 1.5, 255.0, 4000.0] {
            let w = [0.5 * max, -max, 0.0, 0.25 * max];
            let s = coop_scale(&w);
            assert_eq!(s.log2().fract(), 0.0, "{max}: {s}");
            let top = max * s;
            assert!((8192.0..=16384.0).contains(&top), "{max} x {s} = {top}");
        }
        assert_eq!(coop_scale(&[0.0, 0.0]), 1.0);
    }
}
