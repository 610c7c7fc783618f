//! Helpers shared by the integration tests: backend construction per device and seeds.
#![allow(dead_code)]

pub use triage::gpu::Tiles;
use triage::gpu::{GpuBackend, GpuOptions};
use triage::model::EngineSpec;
use triage::{ScoringBackend, TriageError};

/// Which backend a generic test body runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Device {
    Cpu,
    Gpu,
}

/// A fresh seed per run (printed, and overridable with TRIAGE_TEST_SEED to reproduce).
pub fn seed(test: &str) -> u64 {
    let s = std::env::var("TRIAGE_TEST_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64);
    eprintln!("{test}: seed {s} (TRIAGE_TEST_SEED={s} reproduces it)");
    s
}

/// Whether CI demands a real adapter: then a missing one fails the test instead of skipping.
pub fn gpu_required() -> bool {
    std::env::var("TRIAGE_REQUIRE_GPU").map(|v| v == "1").unwrap_or(false)
}

/// The GPU backend on any adapter (software allowed), or `None` (skip) when there is none and
/// TRIAGE_REQUIRE_GPU is not set.
pub fn gpu(spec: EngineSpec, capacity: usize) -> Option<GpuBackend> {
    gpu_with(spec, capacity, None, Tiles::Auto, false)
}

/// The GPU options of the tests: the adapter from `TRIAGE_TEST_ADAPTER`, software allowed, the
/// vec4 switch from 64 rows (so that the parity sizes run every kernel of `H100`), and few
/// workgroups per score and gate dispatch (so that the larger batches stride).
pub fn gpu_options() -> GpuOptions {
    GpuOptions {
        adapter: std::env::var("TRIAGE_TEST_ADAPTER").ok(),
        allow_software: true,
        auto_vec4_rows: Some(64),
        // batches of 1 and 63 on the lane Mahalanobis kernel, 64 and more on the per-environment one
        mahal_rows_from: Some(64),
        // and the head likewise: the 16-row kernel below 64 rows, the broadcast one from there
        head_bcast_rows_from: Some(64),
        max_groups: Some(7),
        ..Default::default()
    }
}

/// As [`gpu`], with at most `members` ensemble members per dispatch, the dense layers on the
/// given kernels, optionally with wgpu's shader runtime checks.
pub fn gpu_with(spec: EngineSpec, capacity: usize, members: Option<usize>, tiles: Tiles, checked_shaders: bool) -> Option<GpuBackend> {
    gpu_from(spec, capacity, &GpuOptions { members_per_dispatch: members, tiles, checked_shaders, ..gpu_options() })
}

/// The GPU backend with these options, or `None` (skipped) when no adapter exists and none is
/// required.
pub fn gpu_from(spec: EngineSpec, capacity: usize, opts: &GpuOptions) -> Option<GpuBackend> {
    match GpuBackend::new(spec, capacity, opts) {
        Ok(b) => {
            eprintln!("GPU test adapter: {}", b.adapter());
            Some(b)
        }
        Err(TriageError::NoAdapter(why)) if !gpu_required() => {
            eprintln!("SKIPPED: no GPU adapter ({why}); set TRIAGE_REQUIRE_GPU=1 to make this a failure");
            None
        }
        Err(e) => panic!("GPU backend could not be created: {e}"),
    }
}

/// The backend for a generic test body, or `None` when the GPU is absent and not required.
pub fn backend(device: Device, spec: EngineSpec, capacity: usize) -> Option<Box<dyn ScoringBackend>> {
    match device {
        Device::Cpu => Some(Box::new(triage::cpu::CpuBackend::new(spec, capacity).expect("cpu backend"))),
        Device::Gpu => gpu(spec, capacity).map(|b| Box::new(b) as Box<dyn ScoringBackend>),
    }
}

/// Instantiates each generic test body `fn name(Device)` once per device.
#[macro_export]
macro_rules! per_device_tests {
    ($($name:ident),* $(,)?) => {
        mod on_cpu {
            $( #[test] fn $name() { super::$name($crate::common::Device::Cpu) } )*
        }
        mod on_gpu {
            $( #[test] fn $name() { super::$name($crate::common::Device::Gpu) } )*
        }
    };
}

/// Largest error of `got` against `want`, in units of `rtol * |want| + atol * rms(want)`;
/// a value above 1 fails. NaN anywhere fails.
pub fn check_close(what: &str, got: &[f32], want: &[f32], rtol: f32, atol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: lengths differ");
    let rms = (want.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / want.len().max(1) as f64).sqrt() as f32;
    let mut worst = (0.0f32, 0usize);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(g.is_finite() && w.is_finite(), "{what}[{i}]: got {g}, want {w} (not finite)");
        let e = (g - w).abs() / (rtol * w.abs() + atol * rms.max(f32::MIN_POSITIVE));
        if e > worst.0 {
            worst = (e, i);
        }
    }
    let i = worst.1;
    assert!(worst.0 <= 1.0, "{what}[{i}]: got {}, want {} (error {:.2} x tolerance rtol={rtol} atol={atol}*rms {rms})", got[i], want[i], worst.0);
}
