//! Adapters: listing what wgpu finds, choosing one, opening a device on it, and waiting for a
//! readback.

use super::GpuOptions;
use crate::error::{Result, TriageError};
use std::sync::{mpsc, Arc, Mutex};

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

/// What wgpu reports of a device outside any call's result: its loss (a driver reset, a GPU
/// removed or hung, [`wgpu::Device::destroy`]) and errors no error scope caught. wgpu's own
/// handler panics on the second; these are kept here instead, and the next readback returns
/// them. The first fault stays: a device that failed once is not trusted again.
#[derive(Clone, Default)]
pub(crate) struct Faults(Arc<Mutex<Option<Fault>>>);

#[derive(Clone)]
enum Fault {
    Lost(String),
    Error(String),
}

impl Faults {
    fn record(&self, fault: Fault) {
        let mut slot = self.0.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if slot.is_none() {
            *slot = Some(fault);
        }
    }

    /// The first fault recorded, as the error a caller returns; Ok where there is none.
    pub(crate) fn check(&self) -> Result<()> {
        match &*self.0.lock().unwrap_or_else(|poisoned| poisoned.into_inner()) {
            None => Ok(()),
            Some(Fault::Lost(why)) => Err(TriageError::DeviceLost(why.clone())),
            Some(Fault::Error(why)) => Err(TriageError::Gpu(format!("{why} (a fault of this program: please report it with the command that gave it)"))),
        }
    }

    /// Sends `device`'s loss and uncaptured errors here.
    fn watch(&self, device: &wgpu::Device, info: &AdapterSummary) {
        let (lost, name) = (self.clone(), info.name.clone());
        device.set_device_lost_callback(move |reason, msg| {
            let why = match msg.trim() {
                "" => format!("{name}: {reason:?}"),
                m => format!("{name}: {reason:?}, {m}"),
            };
            lost.record(Fault::Lost(why));
        });
        let errors = self.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            // an operation on a lost device fails with the loss as its cause: the loss is what to report
            let text = e.to_string();
            errors.record(if text.to_ascii_lowercase().contains("lost") { Fault::Lost(text) } else { Fault::Error(text) });
        }));
    }
}

/// Opens a device on `adapter` (described by `info`) with its own limits and `features`, its
/// loss and uncaptured errors sent to the [`Faults`] returned with it.
pub(crate) fn open_device(adapter: &wgpu::Adapter, info: &AdapterSummary, features: wgpu::Features) -> Result<(wgpu::Device, wgpu::Queue, Faults)> {
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("triage"),
        required_limits: adapter.limits(),
        required_features: features,
        ..Default::default()
    }))
    .map_err(|e| TriageError::Gpu(format!("could not open a device on {info}: {e}")))?;
    let faults = Faults::default();
    faults.watch(&device, info);
    Ok((device, queue, faults))
}

/// Maps `slice` of a MAP_READ buffer and waits until it is mapped: blocking, or with `spin`
/// polling in a busy loop (no sleep and wake-up of this thread between the GPU finishing and
/// the host reading; costs a busy core). A fault of the device (`faults`), before or during
/// the wait, is the error returned.
pub(crate) fn map_for_reading(device: &wgpu::Device, faults: &Faults, slice: &wgpu::BufferSlice<'_>, spin: bool) -> Result<()> {
    // a lost device never maps: its fault is the answer, not a wait for a callback
    faults.check()?;
    let mapped = wait_mapped(device, slice, spin);
    faults.check()?;
    mapped
}

fn wait_mapped(device: &wgpu::Device, slice: &wgpu::BufferSlice<'_>, spin: bool) -> Result<()> {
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
