//! Vulkan buffers that another API on the same card can map: the `device` transport's
//! observation and action buffers, exported as opaque file descriptors that the MJX worker
//! imports into CUDA (`python_env/triage_worker/cuda_interop.py`), so that neither array
//! crosses to host memory.

use crate::error::{Result, TriageError};
use std::os::fd::{FromRawFd, OwnedFd};

/// One exported allocation: the descriptor the other API imports and the allocation's size
/// (what it must be imported with; at least the buffer's).
#[derive(Debug)]
pub struct ExportedBuffer {
    pub fd: OwnedFd,
    pub allocation_bytes: u64,
}

/// The buffers a GPU backend shares with its physics worker: the observation rows the worker
/// writes (`n x (obs_dim + 1)`: the observation, then the cube height) and the actions it reads
/// (`n x act_dim`), for up to `capacity` environments, on the card of UUID `device_uuid`.
#[derive(Debug)]
pub struct SharedExport {
    pub obs: ExportedBuffer,
    pub act: ExportedBuffer,
    pub capacity: usize,
    pub device_uuid: [u8; 16],
}

impl SharedExport {
    /// The UUID as 32 hex digits (what `cuDeviceGetUuid` gives on the same card).
    pub fn uuid_hex(&self) -> String {
        self.device_uuid.iter().map(|b| format!("{b:02x}")).collect()
    }
}

fn vk_err(what: &str) -> impl Fn(ash::vk::Result) -> TriageError + '_ {
    move |e| TriageError::Gpu(format!("{what} failed for the device transport's shared buffer: {e}"))
}

const NO_TRANSPORT: &str = "use --transport shm (observations through host memory)";

/// A storage buffer of `bytes` whose memory (device-local, a dedicated allocation) is exported
/// as an opaque fd. Needs wgpu's Vulkan backend on a driver with VK_KHR_external_memory_fd.
pub fn exportable_buffer(device: &wgpu::Device, label: &str, bytes: u64) -> Result<(wgpu::Buffer, ExportedBuffer)> {
    use ash::vk;
    use wgpu::hal::api::Vulkan;
    // SAFETY: the raw handles are used only here, while `hal` (and so the device) is alive;
    // every object made here is handed to wgpu-hal, which destroys it with the wgpu buffer.
    unsafe {
        let hal = device
            .as_hal::<Vulkan>()
            .ok_or_else(|| TriageError::Gpu(format!("the device transport needs wgpu's Vulkan backend (WGPU_BACKEND=vulkan), or {NO_TRANSPORT}")))?;
        if !hal.enabled_device_extensions().contains(&ash::khr::external_memory_fd::NAME) {
            return Err(TriageError::Gpu(format!(
                "this adapter's Vulkan driver does not offer VK_KHR_external_memory_fd, which the device transport needs; {NO_TRANSPORT}"
            )));
        }
        let raw = hal.raw_device();
        let instance = hal.shared_instance().raw_instance();
        let handle = vk::ExternalMemoryHandleTypeFlags::OPAQUE_FD;
        let mut ext = vk::ExternalMemoryBufferCreateInfo::default().handle_types(handle);
        let info = vk::BufferCreateInfo::default()
            .size(bytes)
            .usage(vk::BufferUsageFlags::STORAGE_BUFFER | vk::BufferUsageFlags::TRANSFER_SRC | vk::BufferUsageFlags::TRANSFER_DST)
            .sharing_mode(vk::SharingMode::EXCLUSIVE)
            .push_next(&mut ext);
        let buffer = raw.create_buffer(&info, None).map_err(vk_err("vkCreateBuffer"))?;
        let req = raw.get_buffer_memory_requirements(buffer);
        let props = instance.get_physical_device_memory_properties(hal.raw_physical_device());
        let Some(type_index) = (0..props.memory_type_count)
            .find(|&i| req.memory_type_bits & (1 << i) != 0 && props.memory_types[i as usize].property_flags.contains(vk::MemoryPropertyFlags::DEVICE_LOCAL))
        else {
            raw.destroy_buffer(buffer, None);
            return Err(TriageError::Gpu(format!("no device-local memory type can hold the device transport's buffers; {NO_TRANSPORT}")));
        };
        let mut export = vk::ExportMemoryAllocateInfo::default().handle_types(handle);
        let mut dedicated = vk::MemoryDedicatedAllocateInfo::default().buffer(buffer);
        let alloc = vk::MemoryAllocateInfo::default().allocation_size(req.size).memory_type_index(type_index).push_next(&mut export).push_next(&mut dedicated);
        let memory = match raw.allocate_memory(&alloc, None) {
            Ok(m) => m,
            Err(e) => {
                raw.destroy_buffer(buffer, None);
                return Err(vk_err("vkAllocateMemory")(e));
            }
        };
        let fail = |e| {
            raw.destroy_buffer(buffer, None);
            raw.free_memory(memory, None);
            e
        };
        raw.bind_buffer_memory(buffer, memory, 0).map_err(vk_err("vkBindBufferMemory")).map_err(fail)?;
        let fd_fn = ash::khr::external_memory_fd::Device::new(instance, raw);
        let fd =
            fd_fn.get_memory_fd(&vk::MemoryGetFdInfoKHR::default().memory(memory).handle_type(handle)).map_err(vk_err("vkGetMemoryFdKHR")).map_err(fail)?;
        let hal_buffer = wgpu::hal::vulkan::Buffer::from_raw_managed(buffer, memory, 0, req.size);
        drop(hal);
        let buf = device.create_buffer_from_hal::<Vulkan>(
            hal_buffer,
            &wgpu::BufferDescriptor {
                label: Some(label),
                size: bytes,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            },
        );
        Ok((buf, ExportedBuffer { fd: OwnedFd::from_raw_fd(fd), allocation_bytes: req.size }))
    }
}

/// The card's UUID as Vulkan gives it (VkPhysicalDeviceIDProperties::deviceUUID), which the
/// worker checks against CUDA's before it maps the buffers.
pub fn device_uuid(device: &wgpu::Device) -> Result<[u8; 16]> {
    use ash::vk;
    // SAFETY: a query on the live device's physical device
    unsafe {
        let hal = device
            .as_hal::<wgpu::hal::api::Vulkan>()
            .ok_or_else(|| TriageError::Gpu(format!("the device transport needs wgpu's Vulkan backend; {NO_TRANSPORT}")))?;
        let mut id = vk::PhysicalDeviceIDProperties::default();
        let mut props = vk::PhysicalDeviceProperties2::default().push_next(&mut id);
        hal.shared_instance().raw_instance().get_physical_device_properties2(hal.raw_physical_device(), &mut props);
        Ok(id.device_uuid)
    }
}
