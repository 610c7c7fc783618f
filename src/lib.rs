//! TRIAGE engine: batched aleatoric/epistemic uncertainty scoring and routing around a frozen
//! robot policy, with a CPU (nalgebra) and a GPU (wgpu/WGSL) scoring backend.

pub mod aleatoric;
pub mod backend;
pub mod bandwidth;
pub mod bench;
pub mod calibration;
pub mod cpu;
pub mod epistemic;
pub mod error;
pub mod evaluate;
pub mod fuzz;
pub mod gpu;
pub mod interop;
pub mod method;
pub mod model;
pub mod perturb;
pub mod placement;
pub mod policy;
pub mod report;
pub mod robustness;
pub mod rollout;
pub mod sensor;
pub mod suite;
pub mod tensors;
pub mod worker;

pub use backend::{Instrumented, ScoringBackend, SharedStepInput, StepInput, StepOutput};
pub use error::{Result, TriageError};

/// Which scoring backend to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    /// nalgebra on the CPU.
    Cpu,
    /// WGSL through wgpu (a hardware GPU, or a software adapter with --allow-software).
    Gpu,
    /// The GPU when a hardware adapter exists, else the CPU.
    Auto,
}

/// Creates the requested backend; `auto` says on stderr what it picked and why.
pub fn make_backend(kind: BackendKind, spec: model::EngineSpec, capacity: usize, opts: &gpu::GpuOptions) -> Result<Box<dyn ScoringBackend>> {
    match kind {
        BackendKind::Cpu => Ok(Box::new(cpu::CpuBackend::new(spec, capacity)?)),
        BackendKind::Gpu => Ok(Box::new(gpu::GpuBackend::new(spec, capacity, opts)?)),
        BackendKind::Auto => {
            let hw = gpu::GpuOptions { allow_software: false, ..opts.clone() };
            match gpu::GpuBackend::new(spec.clone(), capacity, &hw) {
                Ok(b) => {
                    eprintln!("backend auto: using the GPU, {}", b.adapter());
                    Ok(Box::new(b))
                }
                Err(TriageError::NoAdapter(why)) => {
                    eprintln!("backend auto: using the CPU ({why})");
                    Ok(Box::new(cpu::CpuBackend::new(spec, capacity)?))
                }
                Err(e) => Err(e),
            }
        }
    }
}
