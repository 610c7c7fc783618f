//! Which dense kernel each layer runs on: the kernels, their tiles and workgroup memory, and the
//! rules that choose among them, with every threshold in one table below.
//!
//! The figures behind each rule are in `docs/performance.md`; the variants that lost there were
//! removed from the tree.

/// The dense layers' kernels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Tiles {
    /// `h100` on a hardware adapter; `software` on a software one (lavapipe: fastest there at
    /// every measured size), or `small4` where it lacks 32 KiB of workgroup memory.
    #[default]
    Auto,
    /// Per layer and call, the kernel the H100 measured fastest for that layer's shape and the
    /// batch size: split-k where its grid is small (at most 256 workgroups), else layers of 64+
    /// inputs on vec4-read 64 x 64 tiles below 16384 rows and, where they have 128+ outputs, on
    /// the 128 x 128 vec4 kernel from there (its two-set build from 65536 rows); the others on
    /// scalar 64 x 64 tiles.
    H100,
    /// Wide layers whose inputs are whole vec4s on the double-buffered 128 x 128 kernel, the
    /// others on 64 x 64 tiles with vec4 reads; needs 32 KiB of workgroup memory.
    Software,
    /// 64 x 64 tiles with vec4 reads of workgroup memory for every layer (WebGPU's guaranteed
    /// 16 KiB of workgroup memory suffices).
    Small4,
}

// ---- the thresholds of the choice (measured on an H100 and on lavapipe: docs/performance.md)

/// With `Tiles::H100`, batches of at least this many rows run deep wide layers on the 128 x 128
/// vec4 kernel.
pub const AUTO_VEC4_ROWS: usize = 16384;
/// With `Tiles::H100`, batches of at least this many rows run shallow wide layers (the
/// ensemble's first: 44 inputs, 256 outputs) on the 128 x 128 vec4 kernel too. A multiple of
/// [`AUTO_VEC4_ROWS`], and it scales with that switch where the tests lower it.
pub const AUTO_SHALLOW_VEC4_ROWS: usize = 65536;
/// With `Tiles::H100`, batches of at least this many rows run the layers that take the
/// 128 x 128 vec4 kernel on its two-set build (one barrier a k-step). A multiple of
/// [`AUTO_VEC4_ROWS`], scaled likewise.
pub const AUTO_VEC4_DB_ROWS: usize = 65536;
/// With `Tiles::H100`, layers reading at least this many inputs per row (and whole vec4s) run on
/// the vec4-read kernels; shallower ones on the scalar 64 x 64 kernel.
const AUTO_MIN_K: usize = 64;
/// With `Tiles::H100`, a layer whose split-k grid (16-row x 64-column tiles times members) has
/// at most this many workgroups runs on the split-k kernel.
const SPLITK_MAX_GROUPS: usize = 256;
/// Layers with at least this many outputs are wide (the 128 x 128 kernels').
const WIDE_MIN_OUTPUTS: usize = 128;
/// On a hardware adapter, the batch size from which the Mahalanobis score takes the
/// per-environment kernel (`mahalanobis`) instead of the lane kernel (`mahalanobis_lanes`).
/// Software adapters take the per-environment kernel at every size.
pub const MAHAL_ROWS_FROM: usize = 32768;
/// On a software adapter, the batch size from which the ensemble head takes the broadcast
/// kernel (`ensemble_head_bcast`) instead of the 16-row one; hardware adapters keep the 16-row
/// head at every size.
pub const HEAD_BCAST_ROWS_FROM_SOFTWARE: usize = 256;

// ---- the kernels

const TILE: u32 = 64;
pub(super) const WIDE_TILE: u32 = 128;
const SPLITK_ROWS: u32 = 16;
const SPLITK_COLS: u32 = 64;
/// The 128 x 128 vec4 kernel's k-step (`VEC4_K` in dense.wgsl).
const VEC4_K: u32 = 8;
/// Workgroup memory of the double-buffered 128 x 128 kernel (`da` and `db` in dense.wgsl).
pub(super) const DB_SHARED_BYTES: u32 = 2048 * 16;

/// Workgroup memory of the 128 x 128 vec4 kernel with `sets` sets of tiles (`wa` and `wb` in
/// dense.wgsl: 33 and 32 vec4s per k row and set).
const fn vec4_shared_bytes(sets: u32) -> u32 {
    sets * VEC4_K * (33 + 32) * 16
}

/// Which dense kernel a layer runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(super) enum Kernel {
    /// 64 x 64 tiles, scalar reads.
    Tile64,
    /// 128 x 128 tiles, vec4 reads, register prefetch.
    Vec4,
    /// `Vec4` built with two sets of tiles (one barrier a k-step).
    Vec4Sets2,
    /// 64 x 64 tiles, vec4 reads of workgroup memory.
    Small4,
    /// 64 x 64 tiles, vec4 reads of global and workgroup memory, register prefetch.
    Small4V,
    /// 16 x 64 tiles, k split over four groups, vec4 reads, register prefetch.
    SplitK,
    /// 128 x 128 tiles, vec4 reads, two sets of tiles in 32 KiB (the software adapters' kernel).
    Vec4Db,
}

impl Kernel {
    /// The kernel's entry point in `dense.wgsl`.
    pub(super) fn entry(self) -> &'static str {
        match self {
            Kernel::Tile64 => "dense",
            Kernel::Vec4 | Kernel::Vec4Sets2 => "dense_vec4",
            Kernel::Small4 => "dense_small4",
            Kernel::Small4V => "dense_small4v",
            Kernel::SplitK => "dense_splitk",
            Kernel::Vec4Db => "dense_vec4db",
        }
    }

    /// The pipeline constants the kernel is built with (besides the activation).
    pub(super) fn constants(self) -> Vec<(&'static str, f64)> {
        match self {
            Kernel::Vec4 => vec![("VEC4_K", VEC4_K as f64), ("VEC4_SETS", 1.0)],
            Kernel::Vec4Sets2 => vec![("VEC4_K", VEC4_K as f64), ("VEC4_SETS", 2.0)],
            _ => Vec::new(),
        }
    }

    /// Whether the kernel reads its input and weights as vec4 arrays (bindings 4 and 5).
    pub(super) fn reads_vec4(self) -> bool {
        !matches!(self, Kernel::Tile64 | Kernel::Small4)
    }

    /// The kernel's workgroup memory in bytes, where it needs more than WebGPU's guaranteed
    /// 16 KiB (the adapter's limit decides whether it is built).
    fn large_shared(self) -> Option<u32> {
        match self {
            Kernel::Vec4Db => Some(DB_SHARED_BYTES),
            Kernel::Vec4Sets2 => Some(vec4_shared_bytes(2)),
            _ => None,
        }
    }

    /// Whether the kernel's workgroup memory fits an adapter with `limits`.
    pub(super) fn fits(self, limits: &wgpu::Limits) -> bool {
        self.large_shared().is_none_or(|b| b <= limits.max_compute_workgroup_storage_size)
    }

    /// Rows and columns of one workgroup's tile.
    pub(super) fn tile(self) -> (u32, u32) {
        match self {
            Kernel::Tile64 | Kernel::Small4 | Kernel::Small4V => (TILE, TILE),
            Kernel::Vec4 | Kernel::Vec4Db | Kernel::Vec4Sets2 => (WIDE_TILE, WIDE_TILE),
            Kernel::SplitK => (SPLITK_ROWS, SPLITK_COLS),
        }
    }
}

/// The facts about a layer that the choice decides on.
#[derive(Debug, Clone, Copy)]
pub(super) struct LayerShape {
    pub k: usize,
    pub n: usize,
    pub members: usize,
    /// Whether the layer's input rows and weight rows are whole vec4s.
    pub whole_vec4s: bool,
    /// Whether the adapter has the two-set vec4 kernel's workgroup memory.
    pub sets2: bool,
}

/// The one kernel of a fixed choice (`software`, `small4`) for a layer.
pub(super) fn fixed_kernel(tiles: Tiles, l: LayerShape) -> Kernel {
    let small4 = if l.whole_vec4s { Kernel::Small4V } else { Kernel::Small4 };
    match tiles {
        Tiles::Software if l.whole_vec4s && l.n >= WIDE_MIN_OUTPUTS => Kernel::Vec4Db,
        _ => small4,
    }
}

/// `Tiles::H100`'s kernel for a layer at a batch of `rows`: split-k where its grid is small
/// (at most [`SPLITK_MAX_GROUPS`] workgroups); else below `vec4_rows` rows 64 x 64 tiles with
/// vec4 reads for deep layers and scalar reads for shallow ones; from there the 128 x 128 vec4
/// kernel for deep wide layers (and from [`AUTO_SHALLOW_VEC4_ROWS`] for shallow wide ones too;
/// its two-set build from [`AUTO_VEC4_DB_ROWS`]) and scalar 64 x 64 tiles for the rest.
pub(super) fn h100_kernel(l: LayerShape, rows: usize, vec4_rows: usize) -> Kernel {
    let splitk_groups = rows.div_ceil(SPLITK_ROWS as usize) * l.n.div_ceil(SPLITK_COLS as usize) * l.members;
    let deep = l.whole_vec4s && l.k >= AUTO_MIN_K;
    let shallow_vec4_rows = vec4_rows.saturating_mul(AUTO_SHALLOW_VEC4_ROWS / AUTO_VEC4_ROWS);
    let db_rows = vec4_rows.saturating_mul(AUTO_VEC4_DB_ROWS / AUTO_VEC4_ROWS);
    if l.whole_vec4s && splitk_groups <= SPLITK_MAX_GROUPS {
        Kernel::SplitK
    } else if rows >= vec4_rows {
        if (deep || (l.whole_vec4s && rows >= shallow_vec4_rows)) && l.n >= WIDE_MIN_OUTPUTS {
            if l.sets2 && rows >= db_rows {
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

/// Every kernel [`h100_kernel`] may pick for a layer, at any batch size.
pub(super) fn h100_choices(l: LayerShape) -> Vec<Kernel> {
    let mut v = vec![Kernel::Tile64];
    if l.whole_vec4s {
        v.push(Kernel::SplitK);
        if l.k >= AUTO_MIN_K {
            v.push(Kernel::Small4V);
        }
        if l.n >= WIDE_MIN_OUTPUTS {
            v.push(Kernel::Vec4);
            if l.sets2 {
                v.push(Kernel::Vec4Sets2);
            }
        }
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every kernel the H100 rules pick, at any batch size, is one they prepared; and the picks
    /// follow the measured rules on the default shapes.
    #[test]
    fn h100_picks_only_prepared_kernels() {
        for k in [8, 36, 44, 63, 64, 100, 256] {
            for n in [1, 8, 35, 64, 65, 128, 256, 300] {
                for members in [1, 2, 5] {
                    for (whole_vec4s, sets2) in [(false, false), (true, false), (false, true), (true, true)] {
                        let l = LayerShape { k, n, members, whole_vec4s, sets2 };
                        let choices = h100_choices(l);
                        for rows in [1, 16, 255, 256, 1024, 4095, 4096, 16383, 16384, 65536] {
                            let pick = h100_kernel(l, rows, AUTO_VEC4_ROWS);
                            assert!(choices.contains(&pick), "{l:?} at {rows} rows: {pick:?} not in {choices:?}");
                        }
                    }
                }
            }
        }
        let ens = |k, n| LayerShape { k, n, members: 5, whole_vec4s: true, sets2: false };
        let pol = |k, n| LayerShape { k, n, members: 1, whole_vec4s: true, sets2: false };
        let db = |k, n| LayerShape { k, n, members: 5, whole_vec4s: true, sets2: true };
        assert_eq!(h100_kernel(ens(256, 35), 256, AUTO_VEC4_ROWS), Kernel::SplitK);
        assert_eq!(h100_kernel(ens(256, 35), 1024, AUTO_VEC4_ROWS), Kernel::Small4V);
        assert_eq!(h100_kernel(ens(44, 256), 256, AUTO_VEC4_ROWS), Kernel::Tile64);
        assert_eq!(h100_kernel(ens(256, 256), 65536, AUTO_VEC4_ROWS), Kernel::Vec4);
        assert_eq!(h100_kernel(db(256, 256), 65536, AUTO_VEC4_ROWS), Kernel::Vec4Sets2);
        assert_eq!(h100_kernel(db(44, 256), 65536, AUTO_VEC4_ROWS), Kernel::Vec4Sets2);
        assert_eq!(h100_kernel(db(256, 256), 32768, AUTO_VEC4_ROWS), Kernel::Vec4);
        assert_eq!(h100_kernel(db(256, 35), 65536, AUTO_VEC4_ROWS), Kernel::Tile64);
        assert_eq!(h100_kernel(pol(64, 8), 4096, AUTO_VEC4_ROWS), Kernel::SplitK);
        assert_eq!(h100_kernel(pol(64, 8), 16384, AUTO_VEC4_ROWS), Kernel::Tile64);
        assert_eq!(h100_kernel(pol(256, 128), 4096, AUTO_VEC4_ROWS), Kernel::Small4V);
    }

    /// The fixed choices: the software kernels for wide vec4 layers, vec4-read 64 x 64 tiles else.
    #[test]
    fn fixed_choices() {
        let l = |k, n, whole_vec4s| LayerShape { k, n, members: 5, whole_vec4s, sets2: true };
        assert_eq!(fixed_kernel(Tiles::Software, l(44, 256, true)), Kernel::Vec4Db);
        assert_eq!(fixed_kernel(Tiles::Software, l(256, 35, true)), Kernel::Small4V);
        assert_eq!(fixed_kernel(Tiles::Software, l(30, 256, false)), Kernel::Small4);
        assert_eq!(fixed_kernel(Tiles::Small4, l(44, 256, true)), Kernel::Small4V);
    }
}
