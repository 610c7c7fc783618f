//! Calibration: the aleatoric fit against closed forms, the ensemble on a synthetic linear
//! system (through the real Python trainer), and the bundle's round trip and refusals.

mod common;

use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use triage::aleatoric;
use triage::epistemic::{self, EnsembleTraining};
use triage::model::{Activation, EngineSpec, Mlp, ObservationModel};
use triage::ScoringBackend;

fn normal(rng: &mut impl Rng) -> f64 {
    StandardNormal.sample(rng)
}

#[test]
fn mahalanobis_of_a_known_gaussian_matches_chi_quantile() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("chi_q95"));
    // x = mu + L z in 5 dims, plus a constant dim (index 2) and an exact copy of dim 0 (index 6)
    let d = 5;
    let l = [[1.0, 0.0, 0.0, 0.0, 0.0], [0.5, 0.8, 0.0, 0.0, 0.0], [-0.3, 0.2, 0.4, 0.0, 0.0], [0.1, 0.0, 0.3, 2.0, 0.0], [0.0, 0.6, -0.2, 0.1, 0.05]];
    let mu = [0.3, -1.0, 2.0, 0.0, 0.5];
    let n = 40_000;
    let mut data = Vec::with_capacity(n * 7);
    for _ in 0..n {
        let z: Vec<f64> = (0..d).map(|_| normal(&mut rng)).collect();
        let x: Vec<f64> = (0..d).map(|i| mu[i] + (0..d).map(|j| l[i][j] * z[j]).sum::<f64>()).collect();
        data.extend([x[0], x[1], 7.0, x[2], x[3], x[4], x[0]].iter().map(|v| *v as f32));
    }
    let m = aleatoric::fit(&data, 7, aleatoric::LAMBDA).unwrap();
    assert_eq!(m.active, vec![0, 1, 3, 4, 5, 6], "the constant dim is dropped");
    assert!(m.chol.iter().all(|v| v.is_finite()), "the duplicated dim stays finite thanks to lambda");
    // Scores of the 5-dim part: a model without the duplicate, against the chi(5) distribution.
    let data5: Vec<f32> = data.chunks(7).flat_map(|r| [r[0], r[1], r[3], r[4], r[5]]).collect();
    let m5 = aleatoric::fit(&data5, 5, aleatoric::LAMBDA).unwrap();
    for i in 0..5 {
        assert!((m5.mean[i] - mu[[0, 1, 2, 3, 4][i]]).abs() < 0.05, "mean {i}");
    }
    let spec = EngineSpec { obs_dim: 5, act_dim: 1, ..EngineSpec::policy_only(Mlp::random(&[5, 3, 1], Activation::Tanh, Activation::Identity, &mut rng)) };
    let spec = EngineSpec { obs_model: m5, ..spec };
    let mut spec = spec;
    spec.ensemble = vec![Mlp::random(&[6, 5], Activation::Identity, Activation::Identity, &mut rng)];
    spec.reliable = vec![0];
    let mut cpu = triage::cpu::CpuBackend::new(spec, n).unwrap();
    let mut alea = vec![0.0; n];
    cpu.aleatoric(&data5, &mut alea).unwrap();
    let q95 = aleatoric::quantile(&alea, 0.95).unwrap() as f64;
    // chi(5) 0.95 quantile = sqrt(chi2(5) 0.95 = 11.0705)
    let chi = 11.0705f64.sqrt();
    // sampling sd of the 0.95 quantile: sqrt(p (1-p) / n) / density; chi(5) density at 3.327 ~ 0.0928
    let sd = (0.95f64 * 0.05 / n as f64).sqrt() / 0.0928;
    assert!((q95 - chi).abs() < 4.0 * sd, "Q95 {q95} vs chi(5) quantile {chi} (sd {sd})");
    // and the mean of the squared distance is the dimension
    let m2 = alea.iter().map(|a| (*a as f64).powi(2)).sum::<f64>() / n as f64;
    assert!((m2 - 5.0).abs() < 0.15, "E[d^2] = {m2}");
}

#[test]
fn quantile_is_exact_on_small_sets() {
    assert_eq!(aleatoric::quantile(&[3.0, 1.0, 2.0, 4.0, 5.0], 0.5).unwrap(), 3.0);
    assert!((aleatoric::quantile(&[0.0, 10.0], 0.95).unwrap() - 9.5).abs() < 1e-6);
    assert!(aleatoric::quantile(&[f32::NAN], 0.5).is_err());
}

/// A linear system: state s (4 dims) with Delta s = M s + N a, plus 2 dims of pure noise.
fn linear_system(rng: &mut impl Rng, n: usize, sigma_in: f32) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mm = [[-0.2, 0.1, 0.0, 0.05], [0.0, -0.1, 0.2, 0.0], [0.1, 0.0, -0.3, 0.1], [0.0, 0.2, 0.0, -0.15]];
    let nn = [[0.5, 0.0], [0.0, 0.4], [0.2, -0.3], [-0.1, 0.2]];
    let (mut obs, mut act, mut next) = (vec![], vec![], vec![]);
    for _ in 0..n {
        let s: Vec<f32> = (0..4).map(|_| normal(rng) as f32).collect();
        let a: Vec<f32> = (0..2).map(|_| normal(rng) as f32).collect();
        let noise: Vec<f32> = (0..2).map(|_| normal(rng) as f32).collect();
        let mut o = s.clone();
        o.extend([0.0, 0.0]);
        let mut o2: Vec<f32> = (0..4).map(|i| s[i] + (0..4).map(|j| mm[i][j] * s[j]).sum::<f32>() + (0..2).map(|j| nn[i][j] * a[j]).sum::<f32>()).collect();
        o2.extend(noise);
        // observed inputs carry sensor noise on the state dims when asked
        for v in o.iter_mut().take(4) {
            *v += sigma_in * normal(rng) as f32;
        }
        obs.extend(o);
        act.extend(a);
        next.extend(o2);
    }
    (obs, act, next)
}

fn train_linear(tag: &str, augmentation: bool, seed: u64) -> Vec<Mlp> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let dir = std::env::temp_dir().join(format!("triage-lin-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let active: Vec<usize> = (0..6).collect();
    let mk = |rng: &mut rand::rngs::StdRng, n: usize| {
        let (o, a, o2) = linear_system(rng, n, 0.0);
        let d = triage::calibration::CalData { obs: o, act: a, next_obs: o2 };
        triage::calibration::ensemble_xy(&d, &active, 6, 2)
    };
    let (xt, yt) = mk(&mut rng, 6000);
    let (xv, yv) = mk(&mut rng, 1000);
    let sigma = vec![0.5, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0];
    epistemic::write_split(&dir.join("t.safetensors"), xt, yt, sigma.clone(), 8, 6).unwrap();
    epistemic::write_split(&dir.join("v.safetensors"), xv, yv, sigma, 8, 6).unwrap();
    let python = triage::worker::resolve_python(None).unwrap();
    let opts =
        EnsembleTraining { members: 3, hidden: vec![32], activation: "elu".into(), epochs: 25, batch: 256, lr: 3e-3, patience: 5, seed: 1, augmentation };
    epistemic::train(&python, &dir.join("t.safetensors"), &dir.join("v.safetensors"), &dir.join("e.safetensors"), &opts).unwrap();
    let e = epistemic::load(&dir.join("e.safetensors")).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    e
}

fn backend_for(ensemble: Vec<Mlp>) -> triage::cpu::CpuBackend {
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let eye: Vec<f64> = (0..36).map(|i| if i % 7 == 0 { 1.0 } else { 0.0 }).collect();
    let spec = EngineSpec {
        obs_dim: 6,
        act_dim: 2,
        obs_model: ObservationModel { active: (0..6).collect(), mean: vec![0.0; 6], chol: eye },
        ensemble,
        reliable: vec![0, 1, 2, 3],
        policy: Mlp::random(&[6, 4, 2], Activation::Tanh, Activation::Identity, &mut rng),
    };
    triage::cpu::CpuBackend::new(spec, 5000).unwrap()
}

#[test]
fn ensemble_on_a_linear_system_finds_the_predictable_dims_and_augmentation_helps_under_noise() {
    let seed = common::seed("linear_ensemble");
    let aug = train_linear("aug", true, seed);
    let clean = train_linear("clean", false, seed);
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ 99);
    // R^2 on clean held-out data
    let (o, a, o2) = linear_system(&mut rng, 3000, 0.0);
    let mut b = backend_for(clean.clone());
    let (mut e, mut pred) = (vec![0.0; 3000], vec![0.0; 3000 * 6]);
    b.epistemic(&o, &a, &o2, &mut e, Some(&mut pred)).unwrap();
    let d = triage::calibration::CalData { obs: o.clone(), act: a.clone(), next_obs: o2.clone() };
    let (_, y) = triage::calibration::ensemble_xy(&d, &(0..6).collect::<Vec<_>>(), 6, 2);
    let r2 = epistemic::r2_per_dim(&pred, &y, 6);
    eprintln!("R^2 per dim: {r2:?}");
    for (j, r) in r2.iter().enumerate() {
        if j < 4 {
            assert!(*r > 0.95, "predictable dim {j}: R^2 {r}");
        } else {
            assert!(*r < 0.1, "pure-noise dim {j}: R^2 {r}");
        }
    }
    assert_eq!(epistemic::reliable_dims(&r2, epistemic::R2_MIN), vec![0, 1, 2, 3]);

    // Under input noise (sigma 0.5 on the state), the residual against the true change.
    let (on, an, o2n) = linear_system(&mut rand::rngs::StdRng::seed_from_u64(seed ^ 7), 3000, 0.5);
    let (oc, _, o2c) = linear_system(&mut rand::rngs::StdRng::seed_from_u64(seed ^ 7), 3000, 0.0);
    // the same draws: on = oc + noise; the true change is o2c - oc
    assert_eq!(o2n, o2c);
    // squared error per sample (over the predictable dims)
    let sq = |ens: Vec<Mlp>| {
        let mut b = backend_for(ens);
        let (mut e, mut p) = (vec![0.0; 3000], vec![0.0; 3000 * 6]);
        b.epistemic(&on, &an, &o2n, &mut e, Some(&mut p)).unwrap();
        (0..3000).map(|i| (0..4).map(|j| ((p[i * 6 + j] - (o2c[i * 6 + j] - oc[i * 6 + j])) as f64).powi(2)).sum::<f64>()).collect::<Vec<f64>>()
    };
    let (e_aug, e_clean) = (sq(aug), sq(clean));
    let rms = |v: &[f64]| (v.iter().sum::<f64>() / (4.0 * v.len() as f64)).sqrt();
    eprintln!("residual under input noise: augmented {:.4}, clean-only {:.4}", rms(&e_aug), rms(&e_clean));
    // "measurably lower": the paired mean difference exceeds 3 standard errors
    let d: Vec<f64> = e_clean.iter().zip(&e_aug).map(|(c, a)| c - a).collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    let sd = (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (d.len() - 1) as f64).sqrt();
    let se = sd / (d.len() as f64).sqrt();
    assert!(mean > 3.0 * se, "augmented is not measurably better: paired difference {mean} (standard error {se})");
}

/// A small bundle calibrated through the real worker and trainer (2 members, 3000 transitions).
fn small_bundle(tag: &str) -> (std::path::PathBuf, triage::policy::Policy, triage::calibration::Bundle) {
    small_bundle_with(tag, false)
}

/// As [`small_bundle`], intervention-aware where `interventions`.
fn small_bundle_with(tag: &str, interventions: bool) -> (std::path::PathBuf, triage::policy::Policy, triage::calibration::Bundle) {
    use triage::calibration::{calibrate, CalibrationConfig};
    let weights = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/policy/lift_policy.safetensors");
    let pol = triage::policy::load(&weights, 36, 8).unwrap();
    let mut w = triage::worker::Worker::spawn(&triage::worker::WorkerOptions::for_policy(&pol)).unwrap();
    let python = triage::worker::resolve_python(None).unwrap();
    let cfg = CalibrationConfig {
        transitions: 3000,
        envs: 40,
        steps: 100,
        seed: 3,
        m_a: 1.0,
        m_e: 1.5,
        runtime_steps: 20,
        heldout_fraction: 0.1,
        val_fraction: 0.05,
        ensemble: EnsembleTraining { members: 2, hidden: vec![32], epochs: 10, batch: 128, lr: 3e-3, ..Default::default() },
        interventions,
    };
    let dir = std::env::temp_dir().join(format!("triage-bundle-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut mk = |spec: EngineSpec, cap: usize| triage::make_backend(triage::BackendKind::Cpu, spec, cap, &Default::default());
    let made = calibrate(&cfg, &pol, &mut w, &python, &mut mk, &dir).unwrap();
    (dir, pol, made)
}

#[test]
fn bundle_round_trip_and_refusals() {
    use triage::calibration::load_bundle;
    let (dir, pol, made) = small_bundle("roundtrip");
    let t = &made.manifest.thresholds;
    assert!(t.tau_alea > 0.0 && t.tau_epis > 0.0 && t.tau_epis_offline > 0.0);
    assert_eq!(made.manifest.transitions, 3000);
    assert!(!made.manifest.active.contains(&24), "the target quaternion is constant and dropped");

    let back = load_bundle(&dir, 36, 8, Some(&pol.sha256)).unwrap();
    assert_eq!(back.manifest.thresholds, made.manifest.thresholds);
    assert_eq!(back.obs_model, made.obs_model, "the f64 model survives the round trip exactly");
    assert_eq!(back.ensemble, made.ensemble);

    // `triage score` on recorded transitions equals scoring them directly
    let data = triage::calibration::CalData::load(&dir.join("data.safetensors"), 36, 8).unwrap();
    let sub = triage::calibration::CalData { obs: data.obs[..50 * 36].to_vec(), act: data.act[..50 * 8].to_vec(), next_obs: data.next_obs[..50 * 36].to_vec() };
    let input = dir.join("input.safetensors");
    sub.save(&input, 36, 8).unwrap();
    let scored = dir.join("scored.safetensors");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_triage"))
        .args(["score", "--backend", "cpu", "--batch", "16", "--bundle"])
        .arg(&dir)
        .arg("--input")
        .arg(&input)
        .arg("--out")
        .arg(&scored)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let bytes = std::fs::read(&scored).unwrap();
    let st = triage::tensors::parse(&bytes, &scored).unwrap();
    let alea = triage::tensors::f32_tensor(&st, "alea", &scored).unwrap().0;
    let epis = triage::tensors::f32_tensor(&st, "epis", &scored).unwrap().0;
    let mut b = triage::cpu::CpuBackend::new(back.spec(&pol.mlp), 16).unwrap(); // the same batching as --batch 16
    let (a2, e2) = triage::calibration::score(&mut b, &sub).unwrap();
    assert_eq!(alea, a2);
    assert_eq!(epis, e2);

    // on a machine without a GPU (the Vulkan loader pointed at no driver): `--backend gpu` is
    // an error that suggests `--backend cpu`, never a panic; `--backend auto` scores on the CPU
    let no_gpu = |backend: &str, out: &std::path::Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_triage"))
            .args(["score", "--backend", backend, "--batch", "16", "--bundle"])
            .arg(&dir)
            .arg("--input")
            .arg(&input)
            .arg("--out")
            .arg(out)
            .env("VK_ICD_FILENAMES", dir.join("no-such-driver.json"))
            .env("VK_DRIVER_FILES", dir.join("no-such-driver.json"))
            .env_remove("WGPU_BACKEND")
            .output()
            .unwrap()
    };
    let refused = no_gpu("gpu", &dir.join("never.safetensors"));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && err.contains("no GPU adapter") && err.contains("--backend cpu") && !err.contains("panicked"), "{err}");
    assert!(!dir.join("never.safetensors").exists());
    let auto_out = dir.join("auto.safetensors");
    let auto = no_gpu("auto", &auto_out);
    let said = String::from_utf8_lossy(&auto.stderr);
    assert!(auto.status.success() && said.contains("backend auto: using the CPU"), "{said}");
    assert_eq!(std::fs::read(&auto_out).unwrap(), bytes, "auto on the CPU scores as --backend cpu");

    // `triage bench kernels --bundle` times this bundle's models (its active dims and G)
    let json = dir.join("kernels.json");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_triage"))
        .args(["bench", "kernels", "--backends", "cpu", "--sizes", "17", "--warmup", "0", "--min-reps", "1", "--budget-s", "0", "--settle-s", "0", "--bundle"])
        .arg(&dir)
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let said = format!("{} reliable dims of {} active", back.manifest.reliable.len(), back.obs_model.dim());
    assert!(err.contains(&said), "{said}: {err}");
    let rows: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!(rows.to_string().contains("ensemble+epistemic"), "{rows}");

    let msg = |r: triage::Result<triage::calibration::Bundle>| r.err().map(|e| e.to_string()).unwrap_or_else(|| "accepted".into());
    assert!(msg(load_bundle(&dir, 36, 8, Some("0000"))).contains("not this one"));
    assert!(msg(load_bundle(&dir, 35, 8, None)).contains("the task has 35"));
    // another format version
    let mp = dir.join("manifest.json");
    let orig = std::fs::read(&mp).unwrap();
    let mut v: serde_json::Value = serde_json::from_slice(&orig).unwrap();
    v["format_version"] = 7.into();
    std::fs::write(&mp, serde_json::to_vec(&v).unwrap()).unwrap();
    let m = msg(load_bundle(&dir, 36, 8, None));
    assert!(m.contains("format version 7, this triage reads version 3"), "{m}");
    std::fs::write(&mp, &orig).unwrap();
    // the task model: the model file's sha256 and the solver counts it sets, read here from the file
    let xml_path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("python_env/triage_worker/model/panda_lift.xml");
    let xml = std::fs::read(&xml_path).unwrap();
    let tm = &back.manifest.task_model;
    assert_eq!(tm.sha256, triage::tensors::sha256_hex(&xml));
    let text = String::from_utf8(xml).unwrap();
    let attr = |name: &str| -> u32 {
        let at = text.find(&format!(" {name}=\"")).unwrap() + name.len() + 3;
        text[at..].split('"').next().unwrap().parse().unwrap()
    };
    assert_eq!((tm.iterations, tm.ls_iterations), (attr("iterations"), attr("ls_iterations")));
    let hello = |model: Option<triage::worker::TaskModel>| -> triage::worker::Handshake {
        let mut v = serde_json::json!({
            "protocol": 3, "task": "franka_lift_cube", "backend": "mujoco", "threads": 1, "obs_dim": 36, "act_dim": 8,
            "layout": [], "substeps": 4, "timestep": 0.005, "episode_steps": 250, "success_height": 0.1,
            "action_scale": 1.0, "q_default": []
        });
        if let Some(m) = model {
            v["model"] = serde_json::to_value(m).unwrap();
        }
        serde_json::from_value(v).unwrap()
    };
    let check = |h: &triage::worker::Handshake| triage::calibration::check_task_model(&dir, &back.manifest, h).err().map(|e| e.to_string()).unwrap_or_default();
    assert_eq!(check(&hello(Some(tm.clone()))), "");
    let fewer = triage::worker::TaskModel { iterations: tm.iterations / 2, ..tm.clone() };
    let m = check(&hello(Some(fewer)));
    assert!(m.contains("recalibrate") && m.contains(&format!("{} iterations", tm.iterations / 2)) && m.contains("TRIAGE_SOLVER_ITERATIONS"), "{m}");
    let edited = triage::worker::TaskModel { sha256: "0".repeat(64), ..tm.clone() };
    let m = check(&hello(Some(edited)));
    assert!(m.contains("sha256 000000000000") && !m.contains("TRIAGE_SOLVER_ITERATIONS"), "{m}");
    assert!(check(&hello(None)).contains("older than this triage"));
    // every number that decides an intervention is covered: an edit of any one is refused, with
    // the field named; a threshold edited together with its record still breaks its formula
    for (field, edit) in [
        ("thresholds.tau_alea", serde_json::json!(0.5)),
        ("thresholds.q95_alea", serde_json::json!(1.0)),
        ("thresholds.m_e", serde_json::json!(3.0)),
        ("thresholds.tau_epis", serde_json::json!(0.01)),
        ("thresholds.tau_epis_offline", serde_json::json!(0.01)),
        ("reliable", serde_json::json!([0, 1])),
        ("active", serde_json::json!([0, 1, 2])),
        ("lambda", serde_json::json!(0.1)),
    ] {
        let mut v: serde_json::Value = serde_json::from_slice(&orig).unwrap();
        *v.pointer_mut(&format!("/{}", field.replace('.', "/"))).unwrap() = edit.clone();
        std::fs::write(&mp, serde_json::to_vec(&v).unwrap()).unwrap();
        let m = msg(load_bundle(&dir, 36, 8, None));
        assert!(m.contains(&format!("`{field}` was edited")) && m.contains("triage calibrate --out"), "{field}: {m}");
        if field == "thresholds.tau_alea" {
            let rec = triage::tensors::sha256_hex(edit.to_string().as_bytes());
            v["decisions"]["/thresholds/tau_alea"] = rec.into();
            std::fs::write(&mp, serde_json::to_vec(&v).unwrap()).unwrap();
            let m = msg(load_bundle(&dir, 36, 8, None));
            assert!(m.contains("`thresholds.tau_alea` is 0.5, its percentile times its multiplier gives"), "{m}");
        }
    }
    std::fs::write(&mp, &orig).unwrap();
    assert!(load_bundle(&dir, 36, 8, None).is_ok());
    // mutated manifests (a property test: truncations, flipped and spliced bytes) are refused or
    // load as a valid bundle, never a panic
    {
        use proptest::prelude::*;
        let mut runner = proptest::test_runner::TestRunner::new(proptest::test_runner::Config { cases: 200, ..Default::default() });
        runner
            .run(&any::<u64>(), |seed| {
                let input = triage::fuzz::mutate(&orig, &mut rand::rngs::StdRng::seed_from_u64(seed));
                let _ = triage::fuzz::manifest(&dir, &input);
                Ok(())
            })
            .unwrap();
        std::fs::write(&mp, &orig).unwrap();
    }
    // a truncated file
    let ep = dir.join("ensemble.safetensors");
    let bytes = std::fs::read(&ep).unwrap();
    std::fs::write(&ep, &bytes[..bytes.len() - 10]).unwrap();
    assert!(msg(load_bundle(&dir, 36, 8, None)).contains("checksum"));
    std::fs::write(&ep, &bytes).unwrap();
    assert!(load_bundle(&dir, 36, 8, None).is_ok());
    // a slim copy without the calibration data still loads; without the ensemble it does not
    std::fs::remove_file(dir.join("data.safetensors")).unwrap();
    assert!(load_bundle(&dir, 36, 8, None).is_ok());
    std::fs::rename(&ep, dir.join("moved")).unwrap();
    assert!(msg(load_bundle(&dir, 36, 8, None)).contains("ensemble.safetensors"));
    std::fs::rename(dir.join("moved"), &ep).unwrap();
    // no manifest
    std::fs::remove_file(&mp).unwrap();
    assert!(msg(load_bundle(&dir, 36, 8, None)).contains("manifest"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The pure-JAX reference (`python_env/triage_worker/jax_reference.py`, the benchmarks'
/// comparator) makes the engine's decisions on the same inputs: recorded transitions of a real
/// bundle, half of them with sensor noise, for every method; scores at float32 level, gates equal
/// except where a score lies within float32 rounding of its threshold.
#[test]
fn jax_reference_makes_the_engines_decisions() {
    use std::collections::BTreeMap;
    use triage::method::Method;
    let (dir, pol, bundle) = small_bundle("jaxref");
    let seed = common::seed("jax_reference_makes_the_engines_decisions");
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let data = triage::calibration::CalData::load(&dir.join("data.safetensors"), 36, 8).unwrap();
    let n = 300;
    let start = rng.gen_range(0..data.len(36) - n);
    let sigma = &bundle.manifest.sensor_sigma;
    let noisy = |rng: &mut rand::rngs::StdRng, rows: &[f32], scale: f32| -> Vec<f32> {
        rows.iter().enumerate().map(|(i, v)| v + scale * sigma[i % 36] * normal(rng) as f32).collect()
    };
    let clean = &data.next_obs[start * 36..(start + n) * 36];
    let mut obs_raw = noisy(&mut rng, clean, 1.0);
    // the first half clean, so that both sides of tau_alea occur
    obs_raw[..n / 2 * 36].copy_from_slice(&clean[..n / 2 * 36]);
    let obs_rec = noisy(&mut rng, clean, 1.0 / 5f32.sqrt());
    let prev_obs = data.obs[start * 36..(start + n) * 36].to_vec();
    let prev_act = data.act[start * 8..(start + n) * 8].to_vec();
    let input = dir.join("step_input.safetensors");
    let mut t = BTreeMap::new();
    t.insert("obs_raw".to_string(), (obs_raw.clone(), vec![n, 36]));
    t.insert("obs_recovered".to_string(), (obs_rec.clone(), vec![n, 36]));
    t.insert("prev_obs".to_string(), (prev_obs.clone(), vec![n, 36]));
    t.insert("prev_act".to_string(), (prev_act.clone(), vec![n, 8]));
    triage::tensors::write_f32(&input, &t).unwrap();

    // the bundle's tau_alea; tau_epis at the engine's median epis, so both sides of it occur
    // (the small test ensemble's own threshold may lie above all of these inputs)
    let tau_alea = bundle.manifest.thresholds.tau_alea;
    let mut cpu = triage::cpu::CpuBackend::new(bundle.spec(&pol.mlp), n).unwrap();
    let python = triage::worker::resolve_python(None).unwrap();
    let mut epis0 = vec![0.0; n];
    cpu.epistemic(&prev_obs, &prev_act, &obs_raw, &mut epis0, None).unwrap();
    epis0.sort_by(f32::total_cmp);
    let tau_epis = epis0[n / 2];
    let (mut fired_r, mut fired_d) = (0usize, 0usize);
    for method in Method::ALL {
        let gates = method.gates(tau_alea, tau_epis, 0.3);
        let mut out = triage::backend::StepOutput::default();
        let si = triage::backend::StepInput {
            obs_raw: &obs_raw,
            obs_recovered: &obs_rec,
            prev_obs: &prev_obs,
            prev_act: &prev_act,
            has_prev: true,
            prev_is_last_step: false,
            gates,
            rows: &[],
        };
        cpu.step(&si, &mut out).unwrap();
        let res = dir.join(format!("jax_{}.safetensors", method.key()));
        let o = std::process::Command::new(&python)
            .args(["-m", "triage_worker.jax_reference", "decide", "--method", method.key(), "--alpha", "0.3", "--bundle"])
            .arg(&dir)
            .arg("--tau-alea")
            .arg(tau_alea.to_string())
            .arg("--tau-epis")
            .arg(tau_epis.to_string())
            .arg("--policy")
            .arg(&pol.weights_path)
            .arg("--input")
            .arg(&input)
            .arg("--out")
            .arg(&res)
            .env("PYTHONPATH", triage::worker::python_env_dir())
            .env("JAX_PLATFORMS", "cpu")
            .output()
            .unwrap();
        assert!(o.status.success(), "jax_reference failed: {}", String::from_utf8_lossy(&o.stderr));
        let bytes = std::fs::read(&res).unwrap();
        let st = triage::tensors::parse(&bytes, &res).unwrap();
        let get = |k: &str| triage::tensors::f32_tensor(&st, k, &res).unwrap().0;
        let (alea, epis, rec, damp, act) = (get("alea"), get("epis"), get("recovered"), get("dampened"), get("actions"));
        let rel = |a: f32, b: f32| (a - b).abs() / b.abs().max(1e-3);
        let near = |v: f32, tau: f32| rel(v, tau) < 1e-4;
        let mut worst = (0.0f32, 0.0f32, 0.0f32);
        for i in 0..n {
            worst.0 = worst.0.max(rel(alea[i], out.alea[i]));
            worst.1 = worst.1.max(rel(epis[i], out.epis[i]));
            let ambiguous = near(out.alea[i], tau_alea) || near(out.epis[i], tau_epis);
            if !ambiguous {
                assert_eq!(rec[i] == 1.0, out.recovered[i], "{}: recovery gate of env {i} (alea {} / tau {})", method.key(), out.alea[i], tau_alea);
                assert_eq!(damp[i] == 1.0, out.dampened[i], "{}: dampening gate of env {i} (epis {} / tau {})", method.key(), out.epis[i], tau_epis);
                for j in 0..8 {
                    let (a, b) = (act[i * 8 + j], out.actions[i * 8 + j]);
                    worst.2 = worst.2.max((a - b).abs() / b.abs().max(1.0));
                }
            }
            if method == Method::Decomposed {
                fired_r += out.recovered[i] as usize;
                fired_d += out.dampened[i] as usize;
            }
        }
        eprintln!("{}: worst relative error alea {:.2e}, epis {:.2e}, actions {:.2e}", method.key(), worst.0, worst.1, worst.2);
        assert!(worst.0 < 1e-4 && worst.1 < 1e-3 && worst.2 < 1e-4, "{}: JAX and the engine differ beyond float32 level: {worst:?}", method.key());
    }
    assert!(fired_r > 0 && fired_r < n, "the inputs exercise both sides of tau_alea ({fired_r} of {n} recovered)");
    assert!(fired_d > 0 && fired_d < n, "the inputs exercise both sides of tau_epis ({fired_d} of {n} dampened)");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Intervention-aware calibration data really contain the interventions: every recorded action
/// is the policy's action on the recorded observation times 1 (not dampened) or 1 - alpha for an
/// alpha of the schedule (recomputed here with the CPU backend's policy), the dampened share is
/// near the schedule's (a stretch of 20.5 steps on average after 40 idle ones: about a third),
/// and the manifest says the bundle is intervention-aware.
#[test]
fn intervention_aware_calibration_data_contain_the_dampened_actions() {
    let (dir, pol, made) = small_bundle_with("aware", true);
    assert!(made.manifest.config.interventions);
    let data = triage::calibration::CalData::load(&dir.join("data.safetensors"), 36, 8).unwrap();
    let n = data.len(36);
    let mut cpu = triage::cpu::CpuBackend::new(EngineSpec::policy_only(pol.mlp.clone()), n).unwrap();
    let mut a = vec![0.0f32; n * 8];
    cpu.policy(&data.obs, &mut a).unwrap();
    let factors: Vec<f32> = std::iter::once(1.0).chain(triage::method::INTERVENTION_ALPHAS.iter().map(|x| 1.0 - x)).collect();
    let mut counts = vec![0usize; factors.len()];
    for i in 0..n {
        let (got, want) = (&data.act[i * 8..(i + 1) * 8], &a[i * 8..(i + 1) * 8]);
        let k = factors
            .iter()
            .position(|&f| got.iter().zip(want).all(|(g, w)| (g - f * w).abs() <= 1e-5 + 1e-5 * w.abs()))
            .unwrap_or_else(|| panic!("transition {i}: action {got:?} is no factor of the policy's {want:?}"));
        counts[k] += 1;
    }
    let dampened = (n - counts[0]) as f64 / n as f64;
    assert!((0.2..0.5).contains(&dampened), "dampened share {dampened} ({counts:?})");
    assert!(counts[1..].iter().all(|&c| c > 0), "every alpha occurs: {counts:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
