//! Buffers, shader modules, pipelines and bind groups: how every kernel is built and bound.

use crate::error::{Result, TriageError};

/// How the shaders are built: with or without wgpu's runtime checks (workgroup memory is
/// always zeroed at each workgroup's start, WebGPU's rule).
#[derive(Debug, Clone, Copy)]
pub(crate) struct ShaderBuild {
    pub(crate) unchecked: bool,
}

/// A storage buffer of `floats` f32, or an error naming the adapter's limit it exceeds.
pub(super) fn storage(device: &wgpu::Device, label: &str, floats: usize, limits: &wgpu::Limits) -> Result<wgpu::Buffer> {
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

/// A uniform buffer of `bytes`.
pub(super) fn uniform(device: &wgpu::Device, label: &str, bytes: u64) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes,
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

/// The compute pipeline of entry point `entry` in WGSL `source`.
pub(crate) fn pipeline(device: &wgpu::Device, source: &str, entry: &str, build: ShaderBuild) -> wgpu::ComputePipeline {
    pipeline_with(device, source, entry, build, &[])
}

/// [`pipeline`] with values for the shader's pipeline-overridable constants.
pub(super) fn pipeline_with(device: &wgpu::Device, source: &str, entry: &str, build: ShaderBuild, constants: &[(&str, f64)]) -> wgpu::ComputePipeline {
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
        compilation_options: wgpu::PipelineCompilationOptions { constants, zero_initialize_workgroup_memory: true },
        cache: None,
    })
}

/// A bind group of `pipe`'s group 0 with each binding's buffer.
pub(crate) fn bind(device: &wgpu::Device, pipe: &wgpu::ComputePipeline, entries: &[(u32, &wgpu::Buffer)]) -> wgpu::BindGroup {
    let layout = pipe.get_bind_group_layout(0);
    let e: Vec<wgpu::BindGroupEntry> = entries.iter().map(|(b, buf)| wgpu::BindGroupEntry { binding: *b, resource: buf.as_entire_binding() }).collect();
    device.create_bind_group(&wgpu::BindGroupDescriptor { label: None, layout: &layout, entries: &e })
}

/// Workgroups of `size` items that cover `n`.
pub(super) fn groups(n: usize, size: u32) -> u32 {
    (n as u32).div_ceil(size)
}
