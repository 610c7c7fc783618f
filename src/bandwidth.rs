//! Memory bandwidth of a GPU through wgpu (`triage bench memory`): plain streaming kernels
//! (write, read, copy), the dense kernels' store pattern and the queue's own buffer copy, over
//! buffers as large as the scoring kernels' hidden layers, timed with GPU timestamps. Each
//! kernel's output is checked against its closed form once per size, so a figure never comes
//! from a kernel that skipped its work.

use crate::bench::Repeats;
use crate::error::{Result, TriageError};
use crate::gpu::{bind, map_for_reading, open_device, pipeline, select_adapter, summary, Faults, GpuOptions, ShaderBuild};
use serde::Serialize;
use std::time::Instant;

const BANDWIDTH_WGSL: &str = include_str!("../shaders/bandwidth.wgsl");

/// vec4s per invocation of the 1-D kernels (`ITEMS` in bandwidth.wgsl).
const ITEMS: u64 = 4;
/// Bytes of one row of `probe_tile_store` (64 vec4s: one member's 256-float hidden row).
const ROW_BYTES: u64 = 1024;

/// What a probe does; each moves `bytes_moved` per repetition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Probe {
    /// Every vec4 of the buffer written (4 per invocation, grid-strided).
    Write,
    /// Every vec4 read, summed per workgroup.
    Read,
    /// The buffer copied into a second one by a kernel.
    Copy,
    /// The dense kernels' `store_block` pattern: 8 rows x 2 vec4s an invocation.
    TileStore,
    /// The queue's `copy_buffer_to_buffer` (the driver's copy).
    QueueCopy,
}

impl Probe {
    pub const ALL: [Probe; 5] = [Probe::Write, Probe::Read, Probe::Copy, Probe::TileStore, Probe::QueueCopy];

    pub fn name(self) -> &'static str {
        match self {
            Probe::Write => "write",
            Probe::Read => "read",
            Probe::Copy => "copy",
            Probe::TileStore => "tile-store",
            Probe::QueueCopy => "queue-copy",
        }
    }

    /// Bytes that go to or from memory per repetition over a buffer of `size` bytes.
    pub fn bytes_moved(self, size: u64) -> u64 {
        match self {
            Probe::Copy | Probe::QueueCopy => 2 * size,
            _ => size,
        }
    }
}

/// One measured (probe, size) cell.
#[derive(Debug, Clone, Serialize)]
pub struct BandwidthRow {
    pub adapter: String,
    pub probe: String,
    pub mib: u64,
    pub bytes_moved: u64,
    /// Repetitions timed (each submission holds `per_submission` of them).
    pub reps: usize,
    pub per_submission: usize,
    /// Median GPU time of one repetition (timestamps around a submission's repetitions).
    pub device_median_us: Option<f64>,
    pub device_gb_s: Option<f64>,
    /// Median wall time of one repetition (submission to completion, divided by the count).
    pub wall_median_us: f64,
    pub wall_gb_s: f64,
}

/// The vec4 pattern of `probe_write` (bandwidth.wgsl `pattern`): lane c of vec4 i.
fn pattern(i: u64, c: u64) -> f32 {
    (((i % 7) * 4 + c) % 7) as f32
}

/// The closed-form total of the pattern over `n4` vec4s.
fn pattern_total(n4: u64) -> u64 {
    // a period of 7 vec4s holds each of 0..7 four times: 4 * 21 = 84
    let full = n4 / 7;
    let mut t = full * 84;
    for i in full * 7..n4 {
        t += (0..4).map(|c| pattern(i, c) as u64).sum::<u64>();
    }
    t
}

/// `probe_tile_store`'s vec4 q of row r.
fn tile_value(r: u64, q: u64) -> [f32; 4] {
    [(r & 0xffff) as f32, q as f32, (r >> 16) as f32, 1.0]
}

/// Checks a window of vec4s read back from `first` against `expect`; the error names the first
/// mismatch.
pub fn check_window(what: &str, first: u64, got: &[f32], expect: impl Fn(u64) -> [f32; 4]) -> Result<()> {
    for (k, v) in got.chunks_exact(4).enumerate() {
        let i = first + k as u64;
        let e = expect(i);
        if v != e {
            return Err(TriageError::Gpu(format!("bench memory: {what} wrote {v:?} at vec4 {i}, expected {e:?}: the kernel is wrong")));
        }
    }
    Ok(())
}

/// Checks the read probe's per-workgroup sums against the pattern's closed-form total.
pub fn check_sums(sums: &[f32], n4: u64) -> Result<()> {
    let got: u64 = sums.iter().map(|&s| s as u64).sum();
    let want = pattern_total(n4);
    if got != want || sums.iter().any(|s| s.fract() != 0.0) {
        return Err(TriageError::Gpu(format!("bench memory: read summed {got} over {n4} vec4s, expected {want}: the kernel is wrong")));
    }
    Ok(())
}

/// A (x, y) grid of at most 65535 x 65535 workgroups covering `groups`.
fn grid(groups: u64) -> (u32, u32) {
    let x = groups.clamp(1, 65535);
    (x as u32, groups.div_ceil(x) as u32)
}

struct Gpu {
    device: wgpu::Device,
    queue: wgpu::Queue,
    faults: Faults,
    /// Timestamp queries and the buffer they resolve into (None without timestamps).
    stamps: Option<(wgpu::QuerySet, wgpu::Buffer, f64)>,
    /// Where the two timestamps are read back.
    stamp_read: wgpu::Buffer,
}

impl Gpu {
    /// Maps `buf` (MAP_READ) and returns its floats.
    fn read(&self, buf: &wgpu::Buffer, bytes: u64) -> Result<Vec<f32>> {
        let slice = buf.slice(0..bytes);
        map_for_reading(&self.device, &self.faults, &slice, false)?;
        let out = {
            let view = slice.get_mapped_range().map_err(|e| TriageError::Gpu(format!("readback: {e}")))?;
            bytemuck::cast_slice::<u8, f32>(&view).to_vec()
        };
        buf.unmap();
        Ok(out)
    }

    /// Runs `count` repetitions in one submission and waits: the device microseconds between
    /// a timestamp before the first and one after the last (empty passes around them, so that
    /// dispatches and copies are timed alike; they come back in the same submission), and the
    /// wall microseconds from encoding to the GPU's end of the submission.
    fn submit(&self, count: usize, encode: &dyn Fn(&mut wgpu::CommandEncoder)) -> Result<(Option<f64>, f64)> {
        let start = Instant::now();
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("bench memory") });
        let mark = |enc: &mut wgpu::CommandEncoder, index: u32| {
            if let Some((set, _, _)) = &self.stamps {
                let (b, e) = if index == 0 { (None, Some(0)) } else { (Some(1), None) };
                let tw = wgpu::ComputePassTimestampWrites { query_set: set, beginning_of_pass_write_index: b, end_of_pass_write_index: e };
                drop(enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("mark"), timestamp_writes: Some(tw) }));
            }
        };
        mark(&mut enc, 0);
        for _ in 0..count {
            encode(&mut enc);
        }
        mark(&mut enc, 1);
        if let Some((set, resolve, _)) = &self.stamps {
            enc.resolve_query_set(set, 0..2, resolve, 0);
            enc.copy_buffer_to_buffer(resolve, 0, &self.stamp_read, 0, 16);
        }
        self.queue.submit([enc.finish()]);
        self.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| TriageError::Gpu(format!("waiting for the GPU failed: {e}")))?;
        let wall = start.elapsed().as_secs_f64() * 1e6;
        let device = match &self.stamps {
            Some((_, _, period)) => {
                let v = self.read(&self.stamp_read, 16)?;
                let t: &[u64] = bytemuck::cast_slice(&v);
                Some(t[1].saturating_sub(t[0]) as f64 * period / 1e3)
            }
            None => None,
        };
        Ok((device, wall))
    }
}

/// Times every probe at each size (MiB) on the adapter `opts` picks; checks each probe's output
/// once per size before its timing. `per_submission` repetitions go into one submission.
pub fn bench_memory(opts: &GpuOptions, sizes_mib: &[u64], probes: &[Probe], rep: Repeats, per_submission: usize) -> Result<Vec<BandwidthRow>> {
    let adapter = select_adapter(opts)?;
    let info = summary(&adapter.get_info());
    let limits = adapter.limits();
    let room = limits.max_storage_buffer_binding_size.min(limits.max_buffer_size);
    let (fit, over): (Vec<u64>, Vec<u64>) = sizes_mib.iter().partition(|&&m| m << 20 <= room);
    if fit.is_empty() {
        return Err(TriageError::Config(format!("--sizes-mib {over:?}: {info} binds at most {} MiB a buffer: ask for smaller sizes", room >> 20)));
    }
    if !over.is_empty() {
        eprintln!("bench memory: skipping {over:?} MiB: {info} binds at most {} MiB a buffer", room >> 20);
    }
    let timestamps = adapter.features().contains(wgpu::Features::TIMESTAMP_QUERY);
    let features = if timestamps { wgpu::Features::TIMESTAMP_QUERY } else { wgpu::Features::empty() };
    let (device, queue, faults) = open_device(&adapter, &info, features)?;
    let buffer = |device: &wgpu::Device, label: &str, size: u64, usage: wgpu::BufferUsages| {
        device.create_buffer(&wgpu::BufferDescriptor { label: Some(label), size, usage, mapped_at_creation: false })
    };
    let stamps = timestamps.then(|| {
        let set = device.create_query_set(&wgpu::QuerySetDescriptor { label: Some("bench memory"), ty: wgpu::QueryType::Timestamp, count: 2 });
        let resolve = buffer(&device, "stamps", 16, wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC);
        (set, resolve, queue.get_timestamp_period() as f64)
    });
    let stamp_read = buffer(&device, "stamps read", 16, wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST);
    let gpu = Gpu { device, queue, faults, stamps, stamp_read };
    let build = ShaderBuild { unchecked: !opts.checked_shaders };
    let pipe = |entry: &str| pipeline(&gpu.device, BANDWIDTH_WGSL, entry, build);
    let (p_write, p_read, p_copy, p_tile) = (pipe("probe_write"), pipe("probe_read"), pipe("probe_copy"), pipe("probe_tile_store"));
    let storage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST;

    let mut rows = Vec::new();
    for &mib in &fit {
        let size = mib << 20;
        let n4 = size / 16;
        let threads = n4.div_ceil(ITEMS);
        let (gx, gy) = grid(threads.div_ceil(256));
        let groups = gx as u64 * gy as u64;
        let scope = gpu.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let src = buffer(&gpu.device, "source", size, storage);
        let dst = buffer(&gpu.device, "destination", size, storage);
        let sums = buffer(&gpu.device, "sums", groups * 4, storage);
        if let Some(e) = pollster::block_on(scope.pop()) {
            let why = format!("two buffers of {mib} MiB do not fit the memory of {info} ({e}): ask for smaller sizes");
            if rows.is_empty() {
                return Err(TriageError::Gpu(why));
            }
            // keep the sizes measured so far
            eprintln!("bench memory: stopping at {mib} MiB: {why}");
            break;
        }
        let rows_t = size / ROW_BYTES;
        let params = wgpu::util::DeviceExt::create_buffer_init(
            &gpu.device,
            &wgpu::util::BufferInitDescriptor {
                label: Some("probe"),
                contents: bytemuck::cast_slice(&[n4 as u32, rows_t as u32, 0, 0]),
                usage: wgpu::BufferUsages::UNIFORM,
            },
        );
        let b_write_src = bind(&gpu.device, &p_write, &[(0, &params), (2, &src)]);
        let b_write_dst = bind(&gpu.device, &p_write, &[(0, &params), (2, &dst)]);
        let b_read = bind(&gpu.device, &p_read, &[(0, &params), (1, &src), (3, &sums)]);
        let b_copy = bind(&gpu.device, &p_copy, &[(0, &params), (1, &src), (2, &dst)]);
        let b_tile = bind(&gpu.device, &p_tile, &[(0, &params), (2, &dst)]);
        let dispatch = |enc: &mut wgpu::CommandEncoder, p: &wgpu::ComputePipeline, b: &wgpu::BindGroup, x: u32, y: u32| {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("probe"), timestamp_writes: None });
            pass.set_pipeline(p);
            pass.set_bind_group(0, b, &[]);
            pass.dispatch_workgroups(x, y, 1);
        };
        // the source holds the pattern from here on
        gpu.submit(1, &|enc| dispatch(enc, &p_write, &b_write_src, gx, gy))?;
        for &probe in probes {
            let encode: Box<dyn Fn(&mut wgpu::CommandEncoder)> = match probe {
                Probe::Write => Box::new(|enc| dispatch(enc, &p_write, &b_write_dst, gx, gy)),
                Probe::Read => Box::new(|enc| dispatch(enc, &p_read, &b_read, gx, gy)),
                Probe::Copy => Box::new(|enc| dispatch(enc, &p_copy, &b_copy, gx, gy)),
                Probe::TileStore => Box::new(|enc| dispatch(enc, &p_tile, &b_tile, 2, rows_t.div_ceil(128) as u32)),
                Probe::QueueCopy => Box::new(|enc| enc.copy_buffer_to_buffer(&src, 0, &dst, 0, size)),
            };
            // a destination that does not already hold the answer: zeros
            let mut enc = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("clear") });
            enc.clear_buffer(&dst, 0, None);
            enc.clear_buffer(&sums, 0, None);
            gpu.queue.submit([enc.finish()]);
            gpu.submit(1, &*encode)?;
            check(&gpu, probe, &dst, &sums, size, groups)?;
            let (mut dev, mut walls) = (Vec::new(), Vec::new());
            let (_, _, reps) = crate::bench::time_it(rep, || {
                let (d, w) = gpu.submit(per_submission, &*encode)?;
                dev.extend(d);
                walls.push(w);
                Ok(())
            })?;
            // time_it's warm-up calls are in both too: keep the timed ones
            let dev = &dev[dev.len().saturating_sub(reps)..];
            let per = per_submission as f64;
            let device_median_us = (!dev.is_empty()).then(|| crate::bench::median(dev.to_vec()) / per);
            let wall_us = crate::bench::median(walls[walls.len() - reps..].to_vec()) / per;
            let moved = probe.bytes_moved(size);
            let gbs = |us: f64| moved as f64 / (us * 1e3);
            let row = BandwidthRow {
                adapter: info.to_string(),
                probe: probe.name().into(),
                mib,
                bytes_moved: moved,
                reps,
                per_submission,
                device_median_us,
                device_gb_s: device_median_us.map(gbs),
                wall_median_us: wall_us,
                wall_gb_s: gbs(wall_us),
            };
            eprintln!(
                "  {:>5} MiB {:<10} device {:>10} us {:>8} GB/s   wall {:>10.1} us {:>8.1} GB/s",
                mib,
                row.probe,
                row.device_median_us.map(|v| format!("{v:.1}")).unwrap_or_else(|| "-".into()),
                row.device_gb_s.map(|v| format!("{v:.1}")).unwrap_or_else(|| "-".into()),
                row.wall_median_us,
                row.wall_gb_s
            );
            rows.push(row);
        }
    }
    Ok(rows)
}

/// Reads back what `probe` wrote (three windows of the destination, or every workgroup sum)
/// and compares with the closed form.
fn check(gpu: &Gpu, probe: Probe, dst: &wgpu::Buffer, sums: &wgpu::Buffer, size: u64, groups: u64) -> Result<()> {
    let back = |buf: &wgpu::Buffer, off: u64, bytes: u64| -> Result<Vec<f32>> {
        let tmp = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("check"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("check") });
        enc.copy_buffer_to_buffer(buf, off, &tmp, 0, bytes);
        gpu.queue.submit([enc.finish()]);
        gpu.read(&tmp, bytes)
    };
    if probe == Probe::Read {
        return check_sums(&back(sums, 0, groups * 4)?, size / 16);
    }
    let win = (64u64 << 10).min(size);
    // the first, a middle and the last window, each on a row boundary
    for off in [0, (size / 2 / ROW_BYTES) * ROW_BYTES, size - win] {
        let got = back(dst, off, win)?;
        let first = off / 16;
        if probe == Probe::TileStore {
            check_window(probe.name(), first, &got, |i| tile_value(i / 64, i % 64))?;
        } else {
            check_window(probe.name(), first, &got, |i| [0, 1, 2, 3].map(|c| pattern(i, c)))?;
        }
    }
    Ok(())
}

/// The rows as a Markdown table.
pub fn bandwidth_table(rows: &[BandwidthRow]) -> String {
    let mut s = String::new();
    if let Some(r) = rows.first() {
        s.push_str(&format!("Adapter: {}\n\n", r.adapter));
    }
    s.push_str("| probe | MiB | bytes moved | device us | device GB/s | wall us | wall GB/s | reps |\n|---|---:|---:|---:|---:|---:|---:|---:|\n");
    for r in rows {
        let opt = |v: Option<f64>| v.map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into());
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:.1} | {:.1} | {} x {} |\n",
            r.probe,
            r.mib,
            r.bytes_moved,
            opt(r.device_median_us),
            opt(r.device_gb_s),
            r.wall_median_us,
            r.wall_gb_s,
            r.reps,
            r.per_submission
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pattern_total_is_the_sum_of_the_pattern() {
        for n4 in [1u64, 6, 7, 8, 13, 700, 1001] {
            let direct: u64 = (0..n4).flat_map(|i| (0..4).map(move |c| pattern(i, c) as u64)).sum();
            assert_eq!(pattern_total(n4), direct, "n4 = {n4}");
        }
    }

    #[test]
    fn checks_catch_a_wrong_value() {
        let good: Vec<f32> = (5..9u64).flat_map(|i| [0, 1, 2, 3].map(|c| pattern(i, c))).collect();
        check_window("write", 5, &good, |i| [0, 1, 2, 3].map(|c| pattern(i, c))).unwrap();
        let mut bad = good.clone();
        bad[9] += 1.0;
        assert!(check_window("write", 5, &bad, |i| [0, 1, 2, 3].map(|c| pattern(i, c))).is_err());
        let sums = vec![pattern_total(100) as f32];
        check_sums(&sums, 100).unwrap();
        assert!(check_sums(&[sums[0] - 1.0], 100).is_err());
    }
}
