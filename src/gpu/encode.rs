//! Encoding a call's dispatches, submitting them and reading their results back.

use super::kernels::h100_kernel;
use super::layers::LayerPass;
use super::pipelines::groups;
use super::{adapter::map_for_reading, packed_row, GpuBackend, HEAD_BCAST_ROWS, LINEAR_GROUP, MAHAL_ROWS, MAX_MARKS, SCORE_ROWS};
use crate::backend::StepOutput;
use crate::error::{Result, TriageError};

/// Two u64 timestamps: the start and end of a submission's compute pass.
pub(super) const TIMESTAMP_BYTES: u64 = 16;

/// The query set and resolve buffer of the GPU pass timer.
pub(super) struct Timer {
    pub(super) set: wgpu::QuerySet,
    pub(super) resolve: wgpu::Buffer,
    /// Nanoseconds per timestamp tick.
    pub(super) period_ns: f64,
    /// Bytes of timestamps a call reads back: 2 per pass, or 1 + one per dispatch when profiling.
    pub(super) bytes: u64,
}

/// A call's work encoded and not yet submitted: its command buffer, the bytes of data it copies
/// to staging and the timestamps after them.
pub(super) struct Encoded {
    commands: wgpu::CommandBuffer,
    bytes: u64,
    stamps: u32,
}

impl GpuBackend {
    pub(super) fn set_batch(&mut self, n: usize) {
        if n == self.last_n {
            return;
        }
        for passes in [&mut self.ens_passes, &mut self.pol_passes_used, &mut self.pol_passes_raw] {
            for p in passes.iter_mut() {
                p.params.m = n as u32;
                self.queue.write_buffer(&p.uniform, 0, bytemuck::bytes_of(&p.params));
            }
        }
        self.last_n = n;
    }

    /// The step's parameter block; `has_rec`: the shared step's recovered sensor offsets were
    /// given (its `sense` kernel then writes o_rec, whichever gates, global or per row, use it).
    pub(super) fn write_misc(&self, n: usize, has_prev: bool, gates: Option<&crate::method::Gates>, has_rows: bool, has_rec: bool) {
        let mut m = self.misc_template;
        m.n = n as u32;
        m.has_prev = has_prev as u32;
        m.has_rows = has_rows as u32;
        m.has_rec = has_rec as u32;
        if let Some(g) = gates {
            m.recover_rule = g.recover.code();
            m.dampen_rule = g.dampen.code();
            m.tau_alea = g.tau_alea;
            m.tau_epis = g.tau_epis;
            m.keep = g.keep();
        }
        self.queue.write_buffer(&self.misc, 0, bytemuck::bytes_of(&m));
    }

    /// Uploads a step's per-row gates (one per environment, or none: false).
    pub(super) fn upload_rows(&mut self, rows: &[crate::method::RowGates], n: usize) -> crate::error::Result<bool> {
        if rows.is_empty() {
            return Ok(false);
        }
        if rows.len() != n {
            return Err(crate::error::TriageError::Shape(format!("{} rows of gates for a step of {n} environments", rows.len())));
        }
        self.queue.write_buffer(&self.rows, 0, bytemuck::cast_slice(rows));
        Ok(true)
    }

    pub(super) fn pack_ens_in(&mut self, prev_obs: &[f32], prev_act: &[f32], n: usize) {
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
    pub(super) fn stage_epistemic(&mut self, prev_obs: &[f32], prev_act: &[f32], obs: &[f32], n: usize) {
        self.set_batch(n);
        self.write_misc(n, true, None, false, false);
        self.queue.write_buffer(&self.obs_raw, 0, bytemuck::cast_slice(obs));
        self.carried = None;
        self.pack_ens_in(prev_obs, prev_act, n);
    }

    /// The dispatches of one MLP's layers.
    pub(super) fn encode_dense(&self, pass: &mut wgpu::ComputePass<'_>, layers: &[LayerPass], n: usize, what: &str) {
        for l in layers {
            let (kernel, pipe, bind) = match l.h100 {
                Some(shape) => {
                    let k = h100_kernel(shape, n, self.auto_vec4_rows);
                    l.kernels.iter().find(|(c, _, _)| *c == k).expect("h100_choices holds every kernel h100_kernel picks")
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
    pub(super) fn encode_ensemble(&self, pass: &mut wgpu::ComputePass<'_>, n: usize, pred: bool) {
        let e = &self.ens_end;
        self.encode_dense(pass, &self.ens_passes, n, "ensemble");
        let b = e.scores_only.as_deref().filter(|_| !pred).unwrap_or(&e.all);
        match b.bcast.as_ref().filter(|l| n >= l.from) {
            Some(l) => self.encode_linear(pass, (&l.pipe, &l.bind, &l.label), n, HEAD_BCAST_ROWS),
            None => self.encode_linear(pass, (&e.pipe, &b.bind, &b.label), n, e.rows),
        }
    }

    /// With `profile`: a timestamp after the dispatch just encoded, labelled.
    pub(super) fn mark(&self, pass: &mut wgpu::ComputePass<'_>, label: impl FnOnce() -> String) {
        let Some(t) = self.timer.as_ref().filter(|_| self.profile) else { return };
        let mut marks = self.marks.borrow_mut();
        if (marks.len() as u32) < MAX_MARKS {
            marks.push(label());
            pass.write_timestamp(&t.set, marks.len() as u32);
        }
    }

    /// The Mahalanobis score of `n` rows, on the kernel for that batch size.
    pub(super) fn encode_mahalanobis(&self, pass: &mut wgpu::ComputePass<'_>, n: usize) {
        if n >= self.mahal_rows_from {
            self.encode_linear(pass, (&self.mahalanobis, &self.mahal_bind, "mahalanobis"), n, MAHAL_ROWS);
        } else {
            self.encode_linear(pass, (&self.mahal_lanes, &self.mahal_lanes_bind, "mahalanobis (lanes)"), n, SCORE_ROWS);
        }
    }

    /// One dispatch of a kernel that strides through the batch: `items` work items of which a
    /// workgroup takes `per_group` at a time (at most `max_groups` workgroups; the kernel loops).
    pub(super) fn encode_linear(
        &self,
        pass: &mut wgpu::ComputePass<'_>,
        kernel: (&wgpu::ComputePipeline, &wgpu::BindGroup, &str),
        items: usize,
        per_group: u32,
    ) {
        let (pipe, bg, label) = kernel;
        pass.set_pipeline(pipe);
        pass.set_bind_group(0, bg, &[]);
        pass.dispatch_workgroups(groups(items, per_group).clamp(1, self.max_groups), 1, 1);
        self.mark(pass, || label.to_string());
    }

    /// Submits `encode`'s work plus a copy of `dst.len()` values of `src` to staging, then reads them.
    pub(super) fn run_and_read(&self, encode: impl FnOnce(&mut wgpu::ComputePass<'_>), src: &wgpu::Buffer, dst: &mut [f32]) -> Result<()> {
        self.run_and_read_parts(encode, &mut [(src, dst)])
    }

    /// As [`run_and_read`](Self::run_and_read), with the leading values of several buffers read
    /// back side by side in the one staging buffer (their total within its size).
    pub(super) fn run_and_read_parts(&self, encode: impl FnOnce(&mut wgpu::ComputePass<'_>), parts: &mut [(&wgpu::Buffer, &mut [f32])]) -> Result<()> {
        let t_submit = std::time::Instant::now();
        let srcs: Vec<(&wgpu::Buffer, u64)> = parts.iter().map(|(b, d)| (*b, (d.len() * 4) as u64)).collect();
        let encoded = self.encode_with_readback(encode, &srcs);
        self.submit_and_read(encoded, t_submit, parts)
    }

    /// `encode`'s pass and the copies of the leading `len` bytes of each source buffer to
    /// staging (with the timestamps after them), as a command buffer not yet submitted.
    pub(super) fn encode_with_readback(&self, encode: impl FnOnce(&mut wgpu::ComputePass<'_>), srcs: &[(&wgpu::Buffer, u64)]) -> Encoded {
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
    pub(super) fn submit_and_read(&self, encoded: Encoded, t_submit: std::time::Instant, parts: &mut [(&wgpu::Buffer, &mut [f32])]) -> Result<()> {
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
        map_for_reading(&self.device, &self.faults, &slice, self.spin_wait)?;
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

    /// The step's dispatches for `n` environments (the ensemble where `has_prev`; the
    /// `sense` and `emit` kernels where `shared`) and the readback of its packed results.
    pub(super) fn encode_step(&self, n: usize, has_prev: bool, shared: bool) -> Encoded {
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

    /// The step's dispatches after its uploads, its readback and unpacking into `out`;
    /// `shared`: the observation comes from the buffer shared with the physics (`sense`) and
    /// the actions go back to it (`emit`).
    pub(super) fn run_step(&mut self, n: usize, has_prev: bool, shared: bool, upload_s: f64, out: &mut StepOutput) -> Result<()> {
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
}
