//! The buffers the GPU backend shares with its physics worker (the `device` transport), and a
//! stand-in for the worker's side of them (tests).

use super::pipelines::{bind, pipeline, storage};
use super::{adapter::map_for_reading, GpuBackend, COMMON_WGSL, SHARED_WGSL};
use crate::backend::check_rows;
use crate::error::{Result, TriageError};

/// The buffers a backend shares with its physics worker (the `device` transport) and the
/// kernels at the two ends of a shared step (`shaders/shared.wgsl`).
pub(super) struct SharedIo {
    /// `capacity x (obs_dim + 1)`: the worker's observation rows and cube heights.
    pub(super) phys: wgpu::Buffer,
    /// `capacity x act_dim`: the applied actions, for the worker.
    pub(super) act: wgpu::Buffer,
    /// The sensor offsets of a step: raw's `n x obs_dim`, then recovery's.
    pub(super) noise: wgpu::Buffer,
    pub(super) sense: wgpu::ComputePipeline,
    pub(super) sense_bind: wgpu::BindGroup,
    pub(super) emit: wgpu::ComputePipeline,
    pub(super) emit_bind: wgpu::BindGroup,
    /// What these buffers add to the backend's buffer bytes (taken off again when replaced).
    pub(super) bytes: u64,
}

impl GpuBackend {
    /// Makes the buffers shared with the physics and their kernels: exported as Vulkan external
    /// memory for the worker to map, or (`export` false) plain buffers that the caller writes in
    /// the worker's place ([`share_locally`](Self::share_locally)).
    pub(super) fn make_shared(&mut self, export: bool) -> Result<Option<crate::interop::SharedExport>> {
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
            faults: self.faults.clone(),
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
    faults: super::Faults,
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
        map_for_reading(&self.device, &self.faults, &slice, false)?;
        let v = bytemuck::cast_slice(&slice.get_mapped_range().map_err(|e| TriageError::Gpu(format!("readback: {e}")))?).to_vec();
        self.staging.unmap();
        Ok(v)
    }
}
