//! The shipped policy: Rust forward (CPU and GPU backends) against JAX's forward on a recorded
//! batch, and refusal of mismatched or damaged policy files.

mod common;

use common::{check_close, Device};
use std::path::{Path, PathBuf};
use triage::model::EngineSpec;
use triage::{policy, tensors};

fn shipped() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/policy/lift_policy.safetensors")
}

fn fixture() -> (Vec<f32>, Vec<f32>) {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/policy_forward.safetensors");
    let bytes = tensors::read_bytes(&p).unwrap();
    let st = tensors::parse(&bytes, &p).unwrap();
    (tensors::f32_tensor(&st, "obs", &p).unwrap().0, tensors::f32_tensor(&st, "actions", &p).unwrap().0)
}

fn forward_matches_jax(device: Device) {
    let pol = policy::load(&shipped(), 36, 8).expect("the shipped policy loads");
    let (obs, want) = fixture();
    let n = obs.len() / 36;
    let Some(mut b) = common::backend(device, EngineSpec::policy_only(pol.mlp), n) else { return };
    let mut got = vec![f32::NAN; n * 8];
    b.policy(&obs, &mut got).unwrap();
    check_close("policy vs JAX", &got, &want, 1e-4, 1e-4);
}

per_device_tests!(forward_matches_jax);

fn copy_policy(dir: &Path) -> PathBuf {
    let w = dir.join("p.safetensors");
    std::fs::copy(shipped(), &w).unwrap();
    std::fs::copy(policy::manifest_path(&shipped()), dir.join("p.json")).unwrap();
    w
}

fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("triage-policy-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn edit_manifest(w: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let m = policy::manifest_path(w);
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&m).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&m, serde_json::to_vec(&v).unwrap()).unwrap();
}

#[test]
fn damaged_or_mismatched_policies_are_refused() {
    let d = tmpdir("refuse");
    let w = copy_policy(&d);
    assert!(policy::load(&w, 36, 8).is_ok());
    let err = |w: &Path, o: usize, a: usize| policy::load(w, o, a).unwrap_err().to_string();
    // other task dims
    assert!(err(&w, 35, 8).contains("36 -> 8"), "{}", err(&w, 35, 8));
    // another format version
    edit_manifest(&w, |v| v["format_version"] = 99.into());
    assert!(err(&w, 36, 8).contains("format version"));
    // not a policy manifest at all
    edit_manifest(&w, |v| v["format"] = "something-else".into());
    assert!(err(&w, 36, 8).contains("not a TRIAGE policy manifest"));
    // missing manifest
    std::fs::remove_file(policy::manifest_path(&w)).unwrap();
    assert!(err(&w, 36, 8).contains("manifest"));
    // truncated weights
    let w = copy_policy(&d);
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    assert!(err(&w, 36, 8).contains("sha256"));
    // manifest architecture that does not match the tensors
    let w = copy_policy(&d);
    edit_manifest(&w, |v| {
        v["architecture"]["hidden"] = serde_json::json!([256, 128, 32]);
    });
    assert!(policy::load(&w, 36, 8).is_err());
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn the_manifest_names_the_action_mode() {
    use triage::worker::ActionMode;
    let d = tmpdir("mode");
    let w = copy_policy(&d);
    let mode = |w: &Path| policy::load(w, 36, 8).map(|p| p.action_mode()).map_err(|e| e.to_string());
    // version 1 predates the modes: absolute, whatever it says
    edit_manifest(&w, |v| {
        v["format_version"] = 1.into();
        v["action"].as_object_mut().unwrap().remove("mode");
    });
    assert_eq!(mode(&w), Ok(ActionMode::Absolute));
    // version 2 must name it
    edit_manifest(&w, |v| v["format_version"] = 2.into());
    assert!(mode(&w).unwrap_err().contains("action.mode"), "{:?}", mode(&w));
    for (name, want) in [("integral", ActionMode::Integral), ("absolute", ActionMode::Absolute)] {
        edit_manifest(&w, |v| v["action"]["mode"] = name.into());
        assert_eq!(mode(&w), Ok(want));
    }
    edit_manifest(&w, |v| v["action"]["mode"] = "relative".into());
    assert!(mode(&w).unwrap_err().contains("relative"), "{:?}", mode(&w));
    let _ = std::fs::remove_dir_all(&d);
}

/// The trainer, end to end at a small size: behaviour cloning and one DAgger round on 256
/// environments. Its output must pass the host's checks (manifest, checksum, shapes), the host's
/// forward pass must give the actions JAX wrote into the fixture, and the student must lift at
/// least 30% of the cubes of its own nominal check: an untrained network lifts none, the expert
/// all, and this short run lifted 54% (69 of 128) when it was written; the full recipe's
/// student lifts 99.8%.
#[test]
fn the_trainer_writes_a_policy_that_lifts_and_the_host_accepts() {
    let d = tmpdir("trainer");
    let python = triage::worker::resolve_python(None).expect("the worker's Python");
    let fixture = d.join("fixture.safetensors");
    let out = std::process::Command::new(&python)
        .current_dir(triage::worker::python_env_dir())
        .args(["-m", "triage_worker.train_policy", "--out"])
        .arg(&d)
        .arg("--fixture")
        .arg(&fixture)
        .args(["--envs", "256", "--rounds", "1", "--steps-per-round", "1500", "--batch", "1024", "--eval-envs", "128", "--threads", "2"])
        .output()
        .expect("the trainer starts");
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the trainer failed:\n{log}");
    let w = d.join("lift_policy.safetensors");
    let pol = policy::load(&w, 36, 8).expect("the host accepts the trainer's output");
    assert_eq!(pol.action_mode(), triage::worker::ActionMode::Integral);

    let bytes = tensors::read_bytes(&fixture).unwrap();
    let st = tensors::parse(&bytes, &fixture).unwrap();
    let obs = tensors::f32_tensor(&st, "obs", &fixture).unwrap().0;
    let want = tensors::f32_tensor(&st, "actions", &fixture).unwrap().0;
    let n = obs.len() / 36;
    let mut b = common::backend(Device::Cpu, EngineSpec::policy_only(pol.mlp), n).unwrap();
    let mut got = vec![f32::NAN; n * 8];
    b.policy(&obs, &mut got).unwrap();
    check_close("trained policy vs JAX", &got, &want, 1e-4, 1e-4);

    let man: serde_json::Value = serde_json::from_slice(&std::fs::read(policy::manifest_path(&w)).unwrap()).unwrap();
    let nominal = man["training_check"]["success"]["nominal"].as_f64().expect("the manifest's nominal check");
    assert!(nominal >= 0.3, "the short run's student lifted {nominal} of its nominal episodes (want >= 0.3)\n{log}");
    let _ = std::fs::remove_dir_all(&d);
}
