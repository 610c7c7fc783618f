//! Where each group of environments runs: its physics worker and its scoring backend. On a
//! host with several GPUs each GPU gets its own worker (pinned with `CUDA_VISIBLE_DEVICES`)
//! and its own wgpu adapter (matched by PCI bus id), and the host merges the groups' results.

use crate::error::{Result, TriageError};
use crate::gpu::{GpuDevice, GpuOptions};
use crate::model::EngineSpec;
use crate::worker::{Worker, WorkerOptions};
use crate::{BackendKind, ScoringBackend};

/// One group's place: the adapter's bus id (None: the default adapter) and the worker's extra
/// environment.
#[derive(Debug, Clone, PartialEq)]
pub struct Placement {
    /// For people: `default`, or the GPU's name and bus id.
    pub label: String,
    pub pci_bus_id: Option<String>,
    pub worker_env: Vec<(String, String)>,
}

/// Reads `--gpus`: `all`, or a comma list of indices into `found` (bus-id order, as
/// `triage adapters` lists them) and PCI bus ids.
pub fn parse_gpus(arg: &str, found: &[GpuDevice]) -> Result<Vec<GpuDevice>> {
    let listing = || {
        if found.is_empty() {
            "none: wgpu reports no hardware GPU with a PCI bus id".to_string()
        } else {
            found.iter().enumerate().map(|(i, g)| format!("{i}: {} at {}", g.name, g.pci_bus_id)).collect::<Vec<_>>().join("; ")
        }
    };
    let arg = arg.trim();
    if arg == "all" {
        if found.is_empty() {
            return Err(TriageError::NoAdapter(format!("--gpus all: {}; run without --gpus for one device", listing())));
        }
        return Ok(found.to_vec());
    }
    let mut out: Vec<GpuDevice> = Vec::new();
    for item in arg.split(',').map(str::trim) {
        let dev = if item.contains(':') {
            let bus = crate::gpu::normalise_pci_bus_id(item)
                .ok_or_else(|| TriageError::Config(format!("--gpus: '{item}' is not a PCI bus id (e.g. 0000:18:00.0)")))?;
            found.iter().find(|g| g.pci_bus_id == bus)
        } else {
            let i: usize = item
                .parse()
                .map_err(|_| TriageError::Config(format!("--gpus: '{item}' is neither an index nor a PCI bus id; use all, 0,1 or 0000:18:00.0")))?;
            found.get(i)
        };
        let dev = dev.ok_or_else(|| TriageError::NoAdapter(format!("--gpus: no GPU '{item}' (found {})", listing())))?;
        if out.iter().any(|g| g.pci_bus_id == dev.pci_bus_id) {
            return Err(TriageError::Config(format!("--gpus names {} twice", dev.pci_bus_id)));
        }
        out.push(dev.clone());
    }
    Ok(out)
}

/// `groups` groups on each GPU (an empty `gpus`: `groups` groups on the default device).
/// Workers are pinned to their GPU; where several JAX workers share one GPU, each may take only
/// its share of the GPU's memory (JAX otherwise takes 75% of it per process).
pub fn placements(gpus: &[GpuDevice], groups: usize) -> Vec<Placement> {
    let share = |env: &mut Vec<(String, String)>| {
        if groups > 1 {
            env.push(("XLA_PYTHON_CLIENT_MEM_FRACTION".into(), format!("{:.3}", 0.6 / groups as f64)));
        }
    };
    if gpus.is_empty() {
        let mut env = Vec::new();
        share(&mut env);
        return (0..groups).map(|_| Placement { label: "default".into(), pci_bus_id: None, worker_env: env.clone() }).collect();
    }
    let mut out = Vec::new();
    for g in gpus {
        let mut env = vec![("CUDA_DEVICE_ORDER".to_string(), "PCI_BUS_ID".to_string())];
        if let Some(i) = g.cuda_index {
            env.push(("CUDA_VISIBLE_DEVICES".into(), i.to_string()));
        }
        share(&mut env);
        for _ in 0..groups {
            out.push(Placement { label: format!("{} at {}", g.name, g.pci_bus_id), pci_bus_id: Some(g.pci_bus_id.clone()), worker_env: env.clone() });
        }
    }
    out
}

/// For people and reports: the backend's name, with the group count where there are several.
pub fn groups_label(backends: &[Box<dyn ScoringBackend>]) -> String {
    match backends {
        [one] => one.name(),
        _ => format!("{} x{} groups", backends[0].name(), backends.len()),
    }
}

/// The backends and workers of the groups, index for index.
pub type Groups = (Vec<Box<dyn ScoringBackend>>, Vec<Worker>);

/// A backend and a worker per placement. The mujoco workers share the host's cores (unless
/// `worker.threads` says otherwise).
pub fn spawn_groups(places: &[Placement], kind: BackendKind, spec: &EngineSpec, capacity: usize, gpu: &GpuOptions, worker: &WorkerOptions) -> Result<Groups> {
    if places.iter().any(|p| p.pci_bus_id.is_some()) && kind == BackendKind::Cpu {
        return Err(TriageError::Config("--gpus places GPU backends: use --backend gpu or auto, or drop --gpus".into()));
    }
    // a placement on a named GPU must not fall back to the CPU as `auto` otherwise would
    let kind = if kind == BackendKind::Auto && places.iter().any(|p| p.pci_bus_id.is_some()) { BackendKind::Gpu } else { kind };
    let mut backends = Vec::with_capacity(places.len());
    let mut workers = Vec::with_capacity(places.len());
    for p in places {
        let opts = GpuOptions { pci_bus_id: p.pci_bus_id.clone(), ..gpu.clone() };
        backends.push(crate::make_backend(kind, spec.clone(), capacity, &opts)?);
        let mut w = worker.clone();
        if places.len() > 1 && w.threads == 0 {
            w.threads = (std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1) / places.len()).max(1);
        }
        w.env.extend(p.worker_env.iter().cloned());
        if w.transport == crate::worker::Transport::Device {
            // the worker maps the buffers of its group's backend, on the same card
            let export = backends.last_mut().expect("pushed above").share_with_physics()?;
            workers.push(Worker::spawn_shared(&w, export)?);
        } else {
            workers.push(Worker::spawn(&w)?);
        }
    }
    Ok((backends, workers))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dev(name: &str, bus: &str, cuda: Option<usize>) -> GpuDevice {
        GpuDevice { name: name.into(), pci_bus_id: bus.into(), cuda_index: cuda }
    }

    #[test]
    fn bus_ids_in_every_spelling_compare_equal() {
        use crate::gpu::normalise_pci_bus_id as n;
        assert_eq!(n("0000:18:00.0").as_deref(), Some("0000:18:00.0"));
        assert_eq!(n("00000000:AF:00.0").as_deref(), Some("0000:af:00.0"));
        assert_eq!(n("af:00.0").as_deref(), Some("0000:af:00.0"));
        assert_eq!(n(" 0001:3b:1f.7 ").as_deref(), Some("0001:3b:1f.7"));
        for bad in ["", "18:00", "zz:00.0", "0000:100:00.0", "0000:18:20.0", "0000:18:00.8", "1:2:3:4.0"] {
            assert_eq!(n(bad), None, "{bad}");
        }
    }

    #[test]
    fn devices_are_one_per_bus_id_in_bus_order_with_cuda_ranks() {
        use crate::gpu::{gpu_devices_from, AdapterSummary, VENDOR_NVIDIA};
        let a = |name: &str, backend: &str, bus: &str, vendor: u32, software: bool| AdapterSummary {
            name: name.into(),
            backend: backend.into(),
            device_type: "DiscreteGpu".into(),
            driver: String::new(),
            software,
            pci_bus_id: bus.into(),
            vendor,
        };
        let found = gpu_devices_from(&[
            a("H100 b", "Vulkan", "0000:b8:00.0", VENDOR_NVIDIA, false),
            a("H100 a", "Vulkan", "0000:18:00.0", VENDOR_NVIDIA, false),
            a("H100 a", "Gl", "0000:18:00.0", VENDOR_NVIDIA, false),
            a("other", "Vulkan", "0000:40:00.0", 0x1002, false),
            a("llvmpipe", "Vulkan", "", 0x10005, true),
        ]);
        assert_eq!(found, vec![dev("H100 a", "0000:18:00.0", Some(0)), dev("other", "0000:40:00.0", None), dev("H100 b", "0000:b8:00.0", Some(1))]);
    }

    #[test]
    fn gpus_argument_and_placements() {
        let found = vec![dev("A", "0000:18:00.0", Some(0)), dev("B", "0000:2a:00.0", Some(1)), dev("C", "0000:3b:00.0", Some(2))];
        assert_eq!(parse_gpus("all", &found).unwrap(), found);
        assert_eq!(parse_gpus("2,0", &found).unwrap(), vec![found[2].clone(), found[0].clone()]);
        assert_eq!(parse_gpus("00000000:2A:00.0", &found).unwrap(), vec![found[1].clone()]);
        for (bad, says) in [("3", "no GPU '3'"), ("0,0", "twice"), ("x", "neither"), ("0000:99:00.0", "no GPU"), ("1:2", "not a PCI")] {
            let e = parse_gpus(bad, &found).unwrap_err().to_string();
            assert!(e.contains(says), "{bad}: {e}");
        }
        assert!(parse_gpus("all", &[]).unwrap_err().to_string().contains("no hardware GPU"));

        let p = placements(&found[..2], 2);
        assert_eq!(p.len(), 4);
        assert_eq!(p[2].pci_bus_id.as_deref(), Some("0000:2a:00.0"));
        let env = |p: &Placement, k: &str| p.worker_env.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone());
        assert_eq!(env(&p[3], "CUDA_VISIBLE_DEVICES").as_deref(), Some("1"));
        assert_eq!(env(&p[0], "CUDA_DEVICE_ORDER").as_deref(), Some("PCI_BUS_ID"));
        assert_eq!(env(&p[0], "XLA_PYTHON_CLIENT_MEM_FRACTION").as_deref(), Some("0.300"));
        let one = placements(&[], 1);
        assert_eq!(one, vec![Placement { label: "default".into(), pci_bus_id: None, worker_env: vec![] }]);
    }
}
