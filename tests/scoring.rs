//! Scoring backends: closed-form cases run on every device from one body each, and GPU-vs-CPU
//! parity on fresh random weights and inputs with poisoned output buffers.

mod common;

use common::{check_close, Device};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use triage::backend::{StepInput, StepOutput};
use triage::gpu::GpuOptions;
use triage::method::{GateRule, Gates, RowGates};
use triage::model::{Activation, Dense, Destandardize, EngineSpec, Mlp, ObservationModel, SpecShape};
use triage::Instrumented;
use triage::{ScoringBackend, TriageError};

/// Every output of a step as bits (NaN included), for exact comparisons.
fn output_bits(o: &StepOutput) -> Vec<u32> {
    let flags = o.recovered.iter().zip(&o.dampened).map(|(r, d)| *r as u32 | (*d as u32) << 1);
    o.alea.iter().chain(&o.epis).chain(&o.actions).map(|x| x.to_bits()).chain(flags).collect()
}

fn rows(rng: &mut impl Rng, n: usize, w: usize, scale: f32) -> Vec<f32> {
    (0..n * w).map(|_| rng.gen_range(-scale..scale)).collect()
}

/// A spec over a small observation: dims 0..obs_dim with `inactive` left out, the given
/// covariance model, constant-output ensemble members and a random policy.
fn small_spec(obs_dim: usize, act_dim: usize, model: ObservationModel, member_bias: &[Vec<f32>], rng: &mut impl Rng) -> EngineSpec {
    let a = model.dim();
    let ensemble = member_bias
        .iter()
        .map(|b| Mlp {
            input_norm: None,
            layers: vec![Dense { inputs: a + act_dim, outputs: a, weight: vec![0.0; (a + act_dim) * a], bias: b.clone(), activation: Activation::Identity }],
            output_denorm: Some(Destandardize { scale: vec![0.5; a], shift: vec![0.01; a] }),
        })
        .collect();
    let policy = Mlp::random(&[obs_dim, 7, act_dim], Activation::Tanh, Activation::Identity, rng);
    EngineSpec { obs_dim, act_dim, obs_model: model, ensemble, reliable: (0..a).collect(), policy }
}

/// Identity covariance: the Mahalanobis distance is the Euclidean norm of o_A - mu.
fn identity_covariance_gives_euclidean_norm(device: Device) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("identity_cov"));
    let active = vec![0, 2, 3, 5];
    let mean: Vec<f64> = (0..4).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let mut cov = vec![0.0; 16];
    for i in 0..4 {
        cov[i * 5] = 1.0;
    }
    let model = ObservationModel::from_covariance(active.clone(), mean.clone(), &cov, 0.0).unwrap();
    let spec = small_spec(6, 2, model, &[vec![0.0; 4]], &mut rng);
    let Some(mut b) = common::backend(device, spec, 100) else { return };
    let n = 77;
    let obs = rows(&mut rng, n, 6, 3.0);
    let mut alea = vec![f32::NAN; n];
    b.aleatoric(&obs, &mut alea).unwrap();
    let want: Vec<f32> =
        (0..n).map(|i| active.iter().enumerate().map(|(j, &a)| (obs[i * 6 + a] as f64 - mean[j]).powi(2)).sum::<f64>().sqrt() as f32).collect();
    check_close("alea", &alea, &want, 1e-5, 1e-6);
}

/// A known 2-D covariance: d^T Sigma^-1 d with the closed-form 2 x 2 inverse.
fn known_2d_covariance(device: Device) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("cov2d"));
    let (s11, s12, s22) = (4.0f64, 1.2f64, 1.0f64);
    let mean = vec![0.3, -0.7];
    let model = ObservationModel::from_covariance(vec![0, 2], mean.clone(), &[s11, s12, s12, s22], 0.0).unwrap();
    let spec = small_spec(3, 1, model, &[vec![0.0; 2]], &mut rng);
    let Some(mut b) = common::backend(device, spec, 64) else { return };
    let n = 64;
    let obs = rows(&mut rng, n, 3, 4.0);
    let mut alea = vec![f32::NAN; n];
    b.aleatoric(&obs, &mut alea).unwrap();
    let det = s11 * s22 - s12 * s12;
    let want: Vec<f32> = (0..n)
        .map(|i| {
            let x = obs[i * 3] as f64 - mean[0];
            let y = obs[i * 3 + 2] as f64 - mean[1];
            ((s22 * x * x - 2.0 * s12 * x * y + s11 * y * y) / det).sqrt() as f32
        })
        .collect();
    check_close("alea", &alea, &want, 1e-5, 1e-6);
}

/// Members predicting constants: the ensemble mean is known, so the residual is too; it is
/// zero when the observed change equals the mean prediction.
fn epistemic_closed_form(device: Device) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("epis_closed"));
    let active = vec![0, 1, 3];
    let model = ObservationModel::from_covariance(active.clone(), vec![0.0; 3], &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], 0.0).unwrap();
    let biases = vec![vec![0.2, -0.4, 1.0], vec![0.6, 0.0, -0.2]];
    // mean prediction in original units: 0.5 * mean(bias) + 0.01
    let fbar: Vec<f32> = (0..3).map(|j| 0.5 * (biases[0][j] + biases[1][j]) / 2.0 + 0.01).collect();
    let mut spec = small_spec(4, 2, model, &biases, &mut rng);
    spec.reliable = vec![0, 2];
    let Some(mut b) = common::backend(device, spec, 50) else { return };
    let n = 33;
    let prev = rows(&mut rng, n, 4, 1.0);
    let act = rows(&mut rng, n, 2, 1.0);
    let delta: Vec<f32> = rows(&mut rng, n, 3, 0.1);
    let mut obs = prev.clone();
    for i in 0..n {
        for (j, &a) in active.iter().enumerate() {
            obs[i * 4 + a] = prev[i * 4 + a] + fbar[j] + if i % 2 == 0 { 0.0 } else { delta[i * 3 + j] };
        }
    }
    let mut epis = vec![f32::NAN; n];
    let mut pred = vec![f32::NAN; n * 3];
    b.epistemic(&prev, &act, &obs, &mut epis, Some(&mut pred)).unwrap();
    for i in 0..n {
        check_close("pred", &pred[i * 3..i * 3 + 3], &fbar, 1e-6, 1e-6);
        let want = if i % 2 == 0 { 0.0 } else { ((delta[i * 3].powi(2) + delta[i * 3 + 2].powi(2)) / 2.0).sqrt() };
        assert!((epis[i] - want).abs() <= 2e-6 * (1.0 + want), "epis[{i}] = {}, want {want}", epis[i]);
    }
}

/// The fused step follows the gate table, uses the recovered observation where R fires, and
/// dampening scales the policy's actions by exactly (1 - alpha), keeping every sign; a hold flag
/// keeps its gate on, and a block flag off, whatever the rule says (hysteresis); and each row
/// may bring its own rules, alpha and thresholds (a population of cells).
/// A step's per-row gates, and what each row's gates and hold flags are.
type Plan<'a> = (&'a [RowGates], Box<dyn Fn(usize) -> (Gates, u8) + 'a>);

fn step_gates_recovery_and_dampening(device: Device) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("step_gates"));
    let spec = EngineSpec::random(&SpecShape { ensemble_hidden: vec![32], policy_hidden: vec![16], ..SpecShape::default() }, &mut rng);
    let Some(mut b) = common::backend(device, spec, 200) else { return };
    let n = 130;
    let raw = rows(&mut rng, n, 36, 1.0);
    let rec = rows(&mut rng, n, 36, 0.2);
    let prev = rows(&mut rng, n, 36, 1.0);
    let act = rows(&mut rng, n, 8, 1.0);
    let mut alea = vec![0.0; n];
    b.aleatoric(&raw, &mut alea).unwrap();
    let mut epis = vec![0.0; n];
    b.epistemic(&prev, &act, &raw, &mut epis, None).unwrap();
    let mut a_raw = vec![0.0; n * 8];
    let mut a_rec = vec![0.0; n * 8];
    b.policy(&raw, &mut a_raw).unwrap();
    b.policy(&rec, &mut a_rec).unwrap();
    let median = |v: &[f32]| {
        let mut s = v.to_vec();
        s.sort_by(|a, b| a.partial_cmp(b).unwrap());
        s[s.len() / 2]
    };
    let (ta, te) = (median(&alea), median(&epis));
    let rules = [GateRule::Never, GateRule::Always, GateRule::AleaAbove, GateRule::EpisAbove, GateRule::Either];
    // per row: none (the method's gates everywhere), the method's gates with random hold
    // flags (hysteresis), or each environment its own rules, alpha, thresholds and flags (a
    // population of cells)
    let held: Vec<u8> = (0..n).map(|_| rng.gen_range(0..16u8)).collect();
    let own: Vec<(Gates, u8)> = (0..n)
        .map(|_| {
            let g = Gates {
                recover: rules[rng.gen_range(0..5)],
                dampen: rules[rng.gen_range(0..5)],
                tau_alea: ta * rng.gen_range(0.5f32..1.5),
                tau_epis: te * rng.gen_range(0.5f32..1.5),
                alpha: [0.15f32, 0.3, 0.5][rng.gen_range(0..3)],
            };
            (g, if rng.gen_bool(0.3) { rng.gen_range(0..16u8) } else { 0 })
        })
        .collect();
    for has_prev in [false, true] {
        for &r in &rules {
            for &d in &rules {
                let gates = Gates { recover: r, dampen: d, tau_alea: ta, tau_epis: te, alpha: 0.3 };
                let held_rows: Vec<RowGates> = held.iter().map(|&h| RowGates::new(&gates, h)).collect();
                let own_rows: Vec<RowGates> = own.iter().map(|(g, h)| RowGates::new(g, *h)).collect();
                let plans: [Plan<'_>; 3] = [(&[], Box::new(|_| (gates, 0))), (&held_rows, Box::new(|i| (gates, held[i]))), (&own_rows, Box::new(|i| own[i]))];
                // each row's own gates ignore the method's: once per has_prev
                let first = r == GateRule::Never && d == GateRule::Never;
                for (rows, plan) in plans.into_iter().take(if first { 3 } else { 2 }) {
                    let input =
                        StepInput { obs_raw: &raw, obs_recovered: &rec, prev_obs: &prev, prev_act: &act, has_prev, prev_is_last_step: false, gates, rows };
                    let mut out = StepOutput::default();
                    b.step(&input, &mut out).unwrap();
                    for i in 0..n {
                        let (g, flags) = plan(i);
                        let e = if has_prev { epis[i] } else { f32::NAN };
                        assert_eq!(out.alea[i].to_bits(), alea[i].to_bits(), "alea differs from the stand-alone pass");
                        if has_prev {
                            assert_eq!(out.epis[i].to_bits(), epis[i].to_bits());
                        } else {
                            assert!(out.epis[i].is_nan(), "epis must be undefined at t = 0");
                        }
                        // on where held (1, 2), else the rule's verdict unless kept off (4, 8)
                        let gate = |fires: bool, on: u8, off: u8| flags & on != 0 || (fires && flags & off == 0);
                        let (ta, te) = (g.tau_alea, g.tau_epis);
                        assert_eq!(out.recovered[i], gate(g.recover.fires(alea[i], e, ta, te), 1, 4), "{g:?} at env {i}, hold {flags}");
                        assert_eq!(out.dampened[i], gate(g.dampen.fires(alea[i], e, ta, te), 2, 8), "{g:?} at env {i}, hold {flags}");
                        let base = if out.recovered[i] { &a_rec } else { &a_raw };
                        let k = if out.dampened[i] { 1.0 - g.alpha } else { 1.0 };
                        for j in 0..8 {
                            let want = base[i * 8 + j] * k;
                            assert_eq!(out.actions[i * 8 + j].to_bits(), want.to_bits(), "action {j} of env {i} ({g:?})");
                        }
                    }
                }
            }
        }
    }
}

/// A call that reads only the scores (which may run the ensemble's last layer over G's outputs
/// alone) gives the RMS residual over G of the prediction that a call reading it returns,
/// computed here in f64; the step's score is the same. G: the random spec's strict subset,
/// one listing dims twice and out of order, and every dim in reverse.
fn scores_alone_match_the_prediction(device: Device) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("scores_alone"));
    let base = EngineSpec::random(&SpecShape { ensemble_hidden: vec![48, 40], policy_hidden: vec![16], ..SpecShape::default() }, &mut rng);
    let d = base.obs_model.dim();
    for reliable in [base.reliable.clone(), vec![30, 2, 7, 2, 11, 19, 30], (0..d).rev().collect()] {
        let spec = EngineSpec { reliable: reliable.clone(), ..base.clone() };
        let active = spec.obs_model.active.clone();
        let Some(mut b) = common::backend(device, spec, 150) else { return };
        let n = 131;
        let prev = rows(&mut rng, n, 36, 1.0);
        let act = rows(&mut rng, n, 8, 1.0);
        let obs: Vec<f32> = prev.iter().zip(rows(&mut rng, n, 36, 0.05)).map(|(p, e)| p + e).collect();
        let (mut epis, mut pred) = (vec![f32::NAN; n], vec![f32::NAN; n * d]);
        b.epistemic(&prev, &act, &obs, &mut epis, Some(&mut pred)).unwrap();
        let want: Vec<f32> = (0..n)
            .map(|i| {
                let s: f64 =
                    reliable.iter().map(|&j| (pred[i * d + j] as f64 - (obs[i * 36 + active[j]] as f64 - prev[i * 36 + active[j]] as f64)).powi(2)).sum();
                (s / reliable.len() as f64).sqrt() as f32
            })
            .collect();
        let tag = format!("G of {} ({:?}...)", reliable.len(), &reliable[..3]);
        check_close(&format!("epis with the prediction, {tag}"), &epis, &want, 1e-5, 1e-6);
        let mut alone = vec![f32::NAN; n];
        b.epistemic(&prev, &act, &obs, &mut alone, None).unwrap();
        check_close(&format!("epis alone, {tag}"), &alone, &want, 1e-5, 1e-6);
        let gates = Gates { recover: GateRule::Never, dampen: GateRule::Never, tau_alea: 1.0, tau_epis: 1.0, alpha: 0.0 };
        let input =
            StepInput { obs_raw: &obs, obs_recovered: &obs, prev_obs: &prev, prev_act: &act, has_prev: true, prev_is_last_step: false, gates, rows: &[] };
        let mut out = StepOutput::default();
        b.step(&input, &mut out).unwrap();
        check_close(&format!("the step's epis, {tag}"), &out.epis, &want, 1e-5, 1e-6);
    }
}

/// Mismatched shapes and over-capacity batches are errors, never panics.
fn shape_errors(device: Device) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("shape_errors"));
    let shape = SpecShape { ensemble_hidden: vec![8], policy_hidden: vec![8], ..SpecShape::default() };
    let spec = EngineSpec::random(&shape, &mut rng);
    let mut bad = spec.clone();
    bad.policy.layers[0].weight.pop();
    let err = match device {
        Device::Cpu => triage::cpu::CpuBackend::new(bad, 10).err(),
        Device::Gpu => triage::gpu::GpuBackend::new(bad, 10, &triage::gpu::GpuOptions { allow_software: true, ..Default::default() }).err(),
    };
    assert!(matches!(err, Some(TriageError::Shape(_))), "a truncated weight must be refused: {err:?}");
    let mut bad = spec.clone();
    bad.reliable = vec![99];
    assert!(bad.validate().is_err());
    let Some(mut b) = common::backend(device, spec, 10) else { return };
    let mut alea = vec![0.0; 3];
    assert!(matches!(b.aleatoric(&[0.0; 35 * 3], &mut alea), Err(TriageError::Shape(_))));
    assert!(matches!(b.aleatoric(&[0.0; 36 * 2], &mut alea), Err(TriageError::Shape(_))));
    let mut big = vec![0.0; 11];
    assert!(matches!(b.aleatoric(&vec![0.0; 36 * 11], &mut big), Err(TriageError::Capacity { .. })));
    let mut actions = vec![0.0; 3 * 7];
    assert!(b.policy(&[0.0; 36 * 3], &mut actions).is_err());
    let mut epis = vec![0.0; 3];
    assert!(b.epistemic(&[0.0; 36 * 3], &[0.0; 8 * 2], &[0.0; 36 * 3], &mut epis, None).is_err());
}

per_device_tests!(
    identity_covariance_gives_euclidean_norm,
    known_2d_covariance,
    epistemic_closed_form,
    step_gates_recovery_and_dampening,
    scores_alone_match_the_prediction,
    shape_errors
);

/// GPU against CPU on fresh random weights and inputs at sizes around the workgroup size,
/// with every device buffer poisoned with NaN before each call.
fn parity(shape: SpecShape, sizes: &[usize], tag: &str) {
    parity_chunked(shape, sizes, tag, None)
}

/// Every kernel choice: the H100's per-layer rules (which here switch kernels from 64 rows, so
/// that the sizes run each of their kernels), the software rule, vec4-read 64 x 64 tiles
/// throughout, and the adapter's own choice with wgpu's shader runtime checks, against the CPU.
fn parity_chunked(shape: SpecShape, sizes: &[usize], tag: &str, members: Option<usize>) {
    for (tiles, checked) in [(common::Tiles::H100, false), (common::Tiles::Software, false), (common::Tiles::Small4, false), (common::Tiles::Auto, true)] {
        let name = format!("{tag}_{tiles:?}{}", if checked { "_checked" } else { "" });
        let opts = GpuOptions { members_per_dispatch: members, tiles, checked_shaders: checked, ..common::gpu_options() };
        parity_variant(shape.clone(), sizes, &name, &opts);
    }
}

fn parity_variant(shape: SpecShape, sizes: &[usize], tag: &str, opts: &GpuOptions) {
    parity_tweaked(shape, sizes, tag, opts, |_| {})
}

/// As [`parity_variant`], the random spec changed by `tweak` first.
fn parity_tweaked(shape: SpecShape, sizes: &[usize], tag: &str, opts: &GpuOptions, tweak: impl FnOnce(&mut EngineSpec)) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed(tag));
    let mut spec = EngineSpec::random(&shape, &mut rng);
    tweak(&mut spec);
    let cap = *sizes.iter().max().unwrap();
    let Some(mut gpu) = common::gpu_from(spec.clone(), cap, opts) else { return };
    let mut cpu = triage::cpu::CpuBackend::new(spec.clone(), cap).unwrap();
    let (od, ad, a) = (spec.obs_dim, spec.act_dim, spec.obs_model.dim());
    for &n in sizes {
        // Observations near the model's mean (so scores have realistic magnitudes) plus noise.
        let mut raw = vec![0.0f32; n * od];
        for i in 0..n {
            for j in 0..od {
                let z: f32 = StandardNormal.sample(&mut rng);
                raw[i * od + j] = 0.2 * z;
            }
        }
        let prev: Vec<f32> = raw.iter().map(|v| v + rng.gen_range(-0.05..0.05)).collect();
        let rec = rows(&mut rng, n, od, 0.5);
        let act = rows(&mut rng, n, ad, 1.0);
        let what = |s: &str| format!("{tag} N={n} {s}");

        let mut c = vec![0.0; n];
        let mut g = vec![f32::NAN; n];
        cpu.aleatoric(&raw, &mut c).unwrap();
        gpu.poison();
        gpu.aleatoric(&raw, &mut g).unwrap();
        check_close(&what("alea"), &g, &c, 2e-5, 1e-6);

        let (mut ce, mut ge) = (vec![0.0; n], vec![f32::NAN; n]);
        let (mut cp, mut gp) = (vec![0.0; n * a], vec![f32::NAN; n * a]);
        cpu.epistemic(&prev, &act, &raw, &mut ce, Some(&mut cp)).unwrap();
        gpu.poison();
        gpu.epistemic(&prev, &act, &raw, &mut ge, Some(&mut gp)).unwrap();
        check_close(&what("pred"), &gp, &cp, 1e-4, 1e-5);
        check_close(&what("epis"), &ge, &ce, 1e-4, 1e-5);

        // both scores in one submission
        let (mut sa, mut se) = (vec![f32::NAN; n], vec![f32::NAN; n]);
        gpu.poison();
        gpu.scores(&prev, &act, &raw, &mut sa, &mut se).unwrap();
        check_close(&what("scores alea"), &sa, &c, 2e-5, 1e-6);
        check_close(&what("scores epis"), &se, &ce, 1e-4, 1e-5);

        let (mut ca, mut ga) = (vec![0.0; n * ad], vec![f32::NAN; n * ad]);
        cpu.policy(&raw, &mut ca).unwrap();
        gpu.poison();
        gpu.policy(&raw, &mut ga).unwrap();
        check_close(&what("policy"), &ga, &ca, 1e-4, 1e-5);

        let median = |v: &[f32]| {
            let mut s = v.to_vec();
            s.sort_by(|a, b| a.partial_cmp(b).unwrap());
            s[s.len() / 2]
        };
        let gates =
            Gates { recover: GateRule::AleaAbove, dampen: GateRule::EpisAbove, tau_alea: median(&c) * 1.003, tau_epis: median(&ce) * 1.003, alpha: 0.3 };
        let input =
            StepInput { obs_raw: &raw, obs_recovered: &rec, prev_obs: &prev, prev_act: &act, has_prev: true, prev_is_last_step: false, gates, rows: &[] };
        let (mut co, mut go) = (StepOutput::default(), StepOutput::default());
        cpu.step(&input, &mut co).unwrap();
        gpu.poison();
        gpu.step(&input, &mut go).unwrap();
        check_close(&what("step alea"), &go.alea, &co.alea, 2e-5, 1e-6);
        check_close(&what("step epis"), &go.epis, &co.epis, 1e-4, 1e-5);
        let mut compared = 0;
        let (mut got_act, mut want_act) = (Vec::new(), Vec::new());
        for i in 0..n {
            // Scores within float32 noise of a threshold may fall either side of it.
            let near = (c[i] - gates.tau_alea).abs() < 1e-4 * gates.tau_alea || (ce[i] - gates.tau_epis).abs() < 1e-3 * gates.tau_epis;
            if near {
                continue;
            }
            assert_eq!(go.recovered[i], co.recovered[i], "{} R of env {i}", what("step"));
            assert_eq!(go.dampened[i], co.dampened[i], "{} D of env {i}", what("step"));
            got_act.extend_from_slice(&go.actions[i * ad..(i + 1) * ad]);
            want_act.extend_from_slice(&co.actions[i * ad..(i + 1) * ad]);
            compared += 1;
        }
        // the actions of every compared environment at once: the absolute part of the tolerance
        // scales with the batch's actions, as for `policy` above (an environment whose actions
        // all lie near zero carries the rounding of terms the size of the batch's)
        check_close(&what("step actions"), &got_act, &want_act, 1e-4, 1e-5);
        // most environments compared (a few may lie in the bands around the thresholds: in
        // small batches of clustered scores, one in ten is not enough room)
        let skipped = n - compared;
        assert!(n < 10 || skipped * 10 <= n || skipped <= 3, "{}: too few environments away from the thresholds ({compared} of {n})", what("step"));
    }
}

#[test]
fn gpu_cpu_parity_default_shapes() {
    parity(SpecShape::default(), &[1, 63, 64, 65, 1000], "parity_default");
}

#[test]
fn gpu_cpu_parity_members_split_over_dispatches() {
    // 5 members in dispatches of 2, 2 and 1, as on an adapter with a small binding limit.
    parity_chunked(SpecShape { ensemble_hidden: vec![96, 80], ..SpecShape::default() }, &[65, 300], "parity_chunked", Some(2));
}

#[test]
fn gpu_cpu_parity_odd_shapes() {
    // Widths that are not multiples of the tile, other activations, 3 members, 2 inactive dims.
    let shape = SpecShape {
        obs_dim: 30,
        act_dim: 5,
        inactive: vec![3, 17],
        members: 3,
        ensemble_hidden: vec![100, 37, 70],
        ensemble_act: Activation::Tanh,
        policy_hidden: vec![65, 129],
        policy_act: Activation::Relu,
    };
    parity(shape, &[1, 63, 64, 65, 1000], "parity_odd");
}

#[test]
fn gpu_cpu_parity_elu_silu_identity() {
    for (i, act) in [Activation::Elu, Activation::Silu, Activation::Identity].into_iter().enumerate() {
        let shape = SpecShape { ensemble_hidden: vec![48], ensemble_act: act, policy_hidden: vec![33], policy_act: act, members: 2, ..SpecShape::default() };
        parity(shape, &[65, 200], &format!("parity_act{i}"));
    }
}

/// Each activation on the dense kernels built for it (the activation a constant of the
/// pipeline), one in the ensemble's layers and another in the policy's, against the CPU.
#[test]
fn gpu_cpu_parity_activation_builds() {
    let acts = [Activation::Relu, Activation::Elu, Activation::Silu, Activation::Tanh, Activation::Identity];
    for (i, &act) in acts.iter().enumerate() {
        let policy_act = acts[(i + 2) % acts.len()];
        let shape =
            SpecShape { ensemble_hidden: vec![68, 132], ensemble_act: act, policy_hidden: vec![130, 36], policy_act, members: 2, ..SpecShape::default() };
        for tiles in [common::Tiles::H100, common::Tiles::Software] {
            let opts = GpuOptions { tiles, ..common::gpu_options() };
            parity_variant(shape.clone(), &[65, 300], &format!("parity_build_act{i}_{tiles:?}"), &opts);
        }
    }
}

/// CI sets TRIAGE_REQUIRE_GPU=1: then an adapter (lavapipe at least) must be found.
#[test]
fn an_adapter_is_found_when_required() {
    let list = triage::gpu::list_adapters();
    eprintln!("adapters: {list:?}");
    if common::gpu_required() {
        assert!(!list.is_empty(), "TRIAGE_REQUIRE_GPU=1 but wgpu found no adapter: install mesa-vulkan-drivers");
    }
}

/// A lost device (destroyed through wgpu, what a driver reset does): every later call returns
/// `DeviceLost`, whose message suggests the CPU and auto backends; none panics or hangs.
#[test]
fn every_call_after_a_lost_device_is_an_error_naming_the_fix() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("lost_device"));
    let spec = EngineSpec::random(&SpecShape::default(), &mut rng);
    let n = 64;
    let Some(mut gpu) = common::gpu(spec.clone(), n) else { return };
    let obs = rows(&mut rng, n, spec.obs_dim, 0.5);
    let act = rows(&mut rng, n, spec.act_dim, 1.0);
    let (mut alea, mut epis, mut actions) = (vec![0.0; n], vec![0.0; n], vec![0.0; n * spec.act_dim]);
    gpu.aleatoric(&obs, &mut alea).unwrap();
    gpu.destroy_device();
    let lost = |r: triage::Result<()>, what: &str| match r {
        Err(TriageError::DeviceLost(why)) => {
            let text = TriageError::DeviceLost(why).to_string();
            assert!(text.contains("--backend cpu") && text.contains("--backend auto"), "{what}: {text}");
        }
        other => panic!("{what} after the device was lost: {other:?}"),
    };
    lost(gpu.aleatoric(&obs, &mut alea), "aleatoric");
    lost(gpu.epistemic(&obs, &act, &obs, &mut epis, None), "epistemic");
    lost(gpu.policy(&obs, &mut actions), "policy");
    lost(gpu.round_trip(), "a round trip");
}

/// The GPU timestamps of a call: present where the adapter has them, positive, and no longer
/// than the call's wall time (a wrong tick period or swapped timestamps would show).
#[test]
fn gpu_device_time_is_positive_and_within_the_wall_time() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("gpu_device_time"));
    let spec = EngineSpec::random(&SpecShape::default(), &mut rng);
    let n = 1000;
    let Some(mut gpu) = common::gpu(spec.clone(), n) else { return };
    let mut cpu = triage::cpu::CpuBackend::new(spec.clone(), n).unwrap();
    assert_eq!(cpu.last_device_seconds(), None);
    let obs = rows(&mut rng, n, spec.obs_dim, 0.5);
    let act = rows(&mut rng, n, spec.act_dim, 1.0);
    let mut actions = vec![0.0; n * spec.act_dim];
    cpu.policy(&obs, &mut actions).unwrap();
    for _ in 0..3 {
        let t = std::time::Instant::now();
        let mut epis = vec![0.0; n];
        gpu.epistemic(&obs, &act, &obs, &mut epis, None).unwrap();
        let wall = t.elapsed().as_secs_f64();
        match gpu.last_device_seconds() {
            Some(d) => assert!(d > 0.0 && d <= wall * 1.01 + 1e-5, "device {d} s against wall {wall} s"),
            None => assert!(!gpu.has_timer(), "the adapter has timestamps but none came back"),
        }
    }
}

/// The closed loop on the GPU with the previous step's o_used and a' kept on the device
/// (`prev_is_last_step`) gives bit for bit what it gives when the host uploads them, also
/// after another call overwrote the device's copy and under a method that never recovers;
/// and the CPU on the same inputs agrees at float32 level.
#[test]
fn gpu_loop_with_the_previous_step_kept_on_the_device() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("gpu_loop_carry"));
    let spec = EngineSpec::random(&SpecShape::default(), &mut rng);
    let (n, od, ad) = (300, spec.obs_dim, spec.act_dim);
    let Some(mut carry) = common::gpu(spec.clone(), n) else { return };
    let Some(mut upload) = common::gpu(spec.clone(), n) else { return };
    let mut cpu = triage::cpu::CpuBackend::new(spec.clone(), n).unwrap();
    let raws: Vec<Vec<f32>> = (0..8).map(|_| rows(&mut rng, n, od, 0.6)).collect();
    let recs: Vec<Vec<f32>> = (0..8).map(|_| rows(&mut rng, n, od, 0.3)).collect();
    // thresholds from the first step's scores, so that both sides of each occur
    let mut probe = StepOutput::default();
    let mut prev = raws[0].clone();
    let mut act = rows(&mut rng, n, ad, 1.0);
    let g0 = Gates { recover: GateRule::Never, dampen: GateRule::Never, tau_alea: 0.0, tau_epis: 0.0, alpha: 0.3 };
    cpu.step(
        &StepInput {
            obs_raw: &raws[1],
            obs_recovered: &recs[1],
            prev_obs: &prev,
            prev_act: &act,
            has_prev: true,
            prev_is_last_step: false,
            gates: g0,
            rows: &[],
        },
        &mut probe,
    )
    .unwrap();
    let median = |v: &[f32]| {
        let mut s = v.to_vec();
        s.sort_by(f32::total_cmp);
        s[s.len() / 2]
    };
    let (ta, te) = (median(&probe.alea), median(&probe.epis));
    let mut fired = (0, 0);
    act.fill(0.0);
    for t in 0..8 {
        let recover = if t == 5 { GateRule::Never } else { GateRule::AleaAbove };
        let gates = Gates { recover, dampen: GateRule::EpisAbove, tau_alea: ta, tau_epis: te, alpha: 0.3 };
        let input = |reuse| StepInput {
            obs_raw: &raws[t],
            obs_recovered: &recs[t],
            prev_obs: &prev,
            prev_act: &act,
            has_prev: t > 0,
            prev_is_last_step: reuse,
            gates,
            rows: &[],
        };
        let (mut a, mut b, mut c) = (StepOutput::default(), StepOutput::default(), StepOutput::default());
        if t == 3 {
            // another call overwrites the device's copy: the promise must then be ignored
            let mut e = vec![0.0; n];
            carry.epistemic(&raws[0], &act, &raws[1], &mut e, None).unwrap();
        }
        // odd steps are encoded ahead (as the loop does while the physics runs); step 4's is
        // encoded for another batch size, and must be left unused
        if t % 2 == 1 {
            carry.prepare_step(n, t > 0, false);
        } else if t == 4 {
            carry.prepare_step(n - 1, true, false);
        }
        let t0 = std::time::Instant::now();
        carry.step(&input(t > 0), &mut a).unwrap();
        let wall = t0.elapsed().as_secs_f64();
        // the host's stages of the step are timed, and fit inside its wall time
        let h = carry.last_host_split().expect("the GPU times its host stages");
        let stages = [h.upload_s, h.submit_s, h.wait_s, h.read_s];
        assert!(stages.iter().all(|s| *s >= 0.0) && h.wait_s > 0.0 && stages.iter().sum::<f64>() <= wall, "{h:?} in {wall} s");
        assert!(cpu.last_host_split().is_none());
        upload.step(&input(false), &mut b).unwrap();
        cpu.step(&input(t > 0), &mut c).unwrap();
        assert_eq!(output_bits(&a), output_bits(&b), "step {t}: kept on the device vs uploaded");
        check_close(&format!("step {t} alea"), &a.alea, &c.alea, 2e-5, 1e-6);
        if t > 0 {
            check_close(&format!("step {t} epis"), &a.epis, &c.epis, 1e-4, 1e-5);
        }
        fired.0 += a.recovered.iter().filter(|r| **r).count();
        fired.1 += a.dampened.iter().filter(|d| **d).count();
        if t == 5 {
            assert!(a.recovered.iter().all(|r| !r), "a method that never recovers recovered");
        }
        // the next step's previous observation and action: this step's o_used and a'
        for i in 0..n {
            let src = if a.recovered[i] { &recs[t] } else { &raws[t] };
            prev[i * od..(i + 1) * od].copy_from_slice(&src[i * od..(i + 1) * od]);
        }
        act.copy_from_slice(&a.actions);
    }
    assert!(fired.0 > 0 && fired.1 > 0, "both gates fired somewhere: {fired:?}");
}

/// Waiting for readbacks by spinning (`--spin-wait`) and timing every dispatch (`--profile`)
/// change nothing in the results; the profile names every dispatch of the step, and its times
/// add up to no more than the pass's.
#[test]
fn gpu_spin_wait_and_profile_give_the_same_bits() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("gpu_spin_wait"));
    let spec = EngineSpec::random(&SpecShape::default(), &mut rng);
    let n = 130;
    let Some(mut blocking) = common::gpu(spec.clone(), n) else { return };
    let Some(mut spinning) = common::gpu_from(spec.clone(), n, &GpuOptions { spin_wait: true, ..common::gpu_options() }) else { return };
    assert!(spinning.name().contains("spin wait"));
    let (od, ad) = (spec.obs_dim, spec.act_dim);
    let (raw, rec, prev, act) = (rows(&mut rng, n, od, 0.5), rows(&mut rng, n, od, 0.5), rows(&mut rng, n, od, 0.5), rows(&mut rng, n, ad, 1.0));
    let gates = Gates { recover: GateRule::Always, dampen: GateRule::Always, tau_alea: 0.0, tau_epis: 0.0, alpha: 0.3 };
    let input = StepInput { obs_raw: &raw, obs_recovered: &rec, prev_obs: &prev, prev_act: &act, has_prev: true, prev_is_last_step: false, gates, rows: &[] };
    let (mut a, mut b) = (StepOutput::default(), StepOutput::default());
    blocking.step(&input, &mut a).unwrap();
    spinning.step(&input, &mut b).unwrap();
    assert_eq!(a, b);
    assert!(a.alea.iter().chain(&a.epis).chain(&a.actions).all(|v| v.is_finite()));
    assert!(blocking.last_profile().is_empty(), "no profile unless asked for");

    let opts = GpuOptions { profile: true, ..common::gpu_options() };
    let mut profiled = match triage::gpu::GpuBackend::new(spec.clone(), n, &opts) {
        Ok(p) => p,
        Err(TriageError::Config(why)) => {
            eprintln!("SKIPPED the profile half: {why}");
            return;
        }
        Err(e) => panic!("{e}"),
    };
    let mut c = StepOutput::default();
    profiled.step(&input, &mut c).unwrap();
    assert_eq!(a, c);
    let Some(total) = profiled.last_device_seconds() else { return };
    let prof = profiled.last_profile();
    let labels: Vec<&str> = prof.iter().map(|(l, _)| l.as_str()).collect();
    let layers = |what: &str| labels.iter().filter(|l| l.starts_with(&format!("{what} layer "))).count();
    // the per-environment kernel from gpu_options()'s 64 rows, the lane kernel below
    assert_eq!(labels.first(), Some(&if n >= 64 { "mahalanobis" } else { "mahalanobis (lanes)" }));
    assert_eq!(labels.last(), Some(&"finalize"));
    // the ensemble's last layer and the epistemic score: one head dispatch, or two kernels
    let head = labels.iter().any(|l| l.starts_with("ensemble head"));
    assert!((head || labels.contains(&"epistemic")) && labels.contains(&"select"), "{labels:?}");
    assert_eq!(layers("ensemble") + head as usize, spec.ensemble[0].layers.len(), "{labels:?}");
    assert_eq!(layers("policy"), spec.policy.layers.len(), "{labels:?}");
    assert_eq!(labels.len(), 4 + layers("ensemble") + layers("policy"));
    let sum: f64 = prof.iter().map(|(_, s)| s).sum();
    assert!(prof.iter().all(|(_, s)| *s >= 0.0) && sum <= total * (1.0 + 1e-9) + 1e-12, "{sum} > {total}");
}

/// The CPU backend's results do not depend on how many threads share the rows (each row's
/// arithmetic is the same whatever the blocking): bit for bit, at sizes below, at and above
/// the per-pass row count.
#[test]
fn cpu_results_do_not_depend_on_the_thread_count() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("cpu_threads"));
    let spec = EngineSpec::random(&SpecShape::default(), &mut rng);
    let (od, ad) = (spec.obs_dim, spec.act_dim);
    let cap = 5000;
    let mut one = triage::cpu::CpuBackend::with_threads(spec.clone(), cap, 1).unwrap();
    let mut three = triage::cpu::CpuBackend::with_threads(spec.clone(), cap, 3).unwrap();
    assert_eq!((one.threads(), three.threads()), (1, 3));
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for n in [700, 2048, 5000] {
        let (raw, rec, prev, act) = (rows(&mut rng, n, od, 0.5), rows(&mut rng, n, od, 0.5), rows(&mut rng, n, od, 0.5), rows(&mut rng, n, ad, 1.0));
        let mut pa = vec![0.0; n * ad];
        let mut pb = vec![1.0; n * ad];
        one.policy(&raw, &mut pa).unwrap();
        three.policy(&raw, &mut pb).unwrap();
        assert_eq!(bits(&pa), bits(&pb), "policy N={n}");
        let gates = Gates { recover: GateRule::AleaAbove, dampen: GateRule::EpisAbove, tau_alea: 5.0, tau_epis: 0.1, alpha: 0.3 };
        let input =
            StepInput { obs_raw: &raw, obs_recovered: &rec, prev_obs: &prev, prev_act: &act, has_prev: true, prev_is_last_step: false, gates, rows: &[] };
        let (mut a, mut b) = (StepOutput::default(), StepOutput::default());
        one.step(&input, &mut a).unwrap();
        three.step(&input, &mut b).unwrap();
        assert_eq!(output_bits(&a), output_bits(&b), "step N={n}");
    }
}

/// The ensemble head (last layer, mean and epistemic score in one dispatch) against the CPU at
/// its edges: one output quad with one member and a single vec4 of hidden inputs (most slices
/// empty), 64 outputs (16 quads, 4 slices), members without an output de-standardisation; and
/// the split path it replaces, on the default shapes.
#[test]
fn gpu_cpu_parity_ensemble_head() {
    let one_quad = SpecShape { obs_dim: 6, act_dim: 2, inactive: vec![1, 2, 4], members: 1, ensemble_hidden: vec![4], ..SpecShape::default() };
    let wide = SpecShape { obs_dim: 64, act_dim: 3, inactive: vec![], members: 3, ensemble_hidden: vec![12, 20], ..SpecShape::default() };
    for (shape, tag) in [(one_quad, "parity_head_one_quad"), (wide, "parity_head_64"), (SpecShape::default(), "parity_head_default")] {
        parity_variant(shape, &[1, 17, 300], tag, &common::gpu_options());
    }
    parity_variant(SpecShape::default(), &[1, 65, 1000], "parity_split_head", &GpuOptions { split_head: true, ..common::gpu_options() });
    // members without an output de-standardisation (the head folds in a scale of 1)
    let plain = SpecShape { members: 3, ensemble_hidden: vec![24, 16], ..SpecShape::default() };
    parity_tweaked(plain, &[1, 70], "parity_head_no_denorm", &common::gpu_options(), |s| s.ensemble.iter_mut().for_each(|m| m.output_denorm = None));
}

/// The dispatch labels of one epistemic call of `n` random rows on a profiling backend (empty
/// where the adapter has no timestamps).
fn epistemic_profile(gpu: &mut triage::gpu::GpuBackend, spec: &EngineSpec, n: usize, rng: &mut rand::rngs::StdRng) -> Vec<String> {
    let raw = rows(rng, n, spec.obs_dim, 0.5);
    let act = rows(rng, n, spec.act_dim, 1.0);
    let mut epis = vec![0.0; n];
    gpu.epistemic(&raw, &act, &raw, &mut epis, None).unwrap();
    gpu.last_profile().into_iter().map(|(l, _)| l).collect()
}

/// The broadcast head (`ensemble_head_bcast`) against the CPU: one
/// member with one vec4 of hidden inputs (a k-step mostly past the inputs), 29 outputs (8 quads:
/// a column group partly empty) with 20 inputs a member (members meeting inside a k-step), the
/// default shapes at the sizes, and either side of a switch at 64 rows, whose profile
/// shows the kernel ran.
#[test]
fn gpu_cpu_parity_bcast_head() {
    let one_quad = SpecShape { obs_dim: 6, act_dim: 2, inactive: vec![1, 2, 4], members: 1, ensemble_hidden: vec![4], ..SpecShape::default() };
    let odd = SpecShape { obs_dim: 30, act_dim: 3, inactive: vec![2], members: 3, ensemble_hidden: vec![12, 20], ..SpecShape::default() };
    let bcast = GpuOptions { head_bcast_rows_from: Some(0), ..common::gpu_options() };
    parity_variant(one_quad, &[1, 17, 300], "parity_bcast_one_quad", &bcast);
    parity_variant(odd, &[1, 127, 129, 300], "parity_bcast_29", &bcast);
    parity_variant(SpecShape::default(), &[1, 63, 64, 65, 1000], "parity_bcast_default", &bcast);
    let switch = GpuOptions { head_bcast_rows_from: Some(64), ..common::gpu_options() };
    parity_variant(SpecShape::default(), &[63, 64, 200], "parity_bcast_switch", &switch);
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("bcast_head_profile"));
    let spec = EngineSpec::random(&SpecShape::default(), &mut rng);
    let Some(mut gpu) = common::gpu_from(spec.clone(), 100, &GpuOptions { profile: true, ..switch }) else { return };
    for (n, want) in [(63, false), (100, true)] {
        let labels = epistemic_profile(&mut gpu, &spec, n, &mut rng);
        if labels.is_empty() {
            return; // no timestamps on this adapter
        }
        let head = labels.iter().find(|l| l.starts_with("ensemble head")).unwrap_or_else(|| panic!("no head dispatch: {labels:?}"));
        assert_eq!(head.ends_with("ensemble_head_bcast)"), want, "N={n}: {head}");
    }
}

/// Calls that read only the epistemic score run the head over the outputs in G alone (27 of the
/// default shapes' 35) and a call that reads the prediction over all of them, as the profile
/// says; the numbers against the CPU: G listing a dim twice (it counts twice) and out of order,
/// and G every dim (no second head), on the 16-row and the broadcast heads.
#[test]
fn scores_head_takes_the_outputs_in_g() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("g_head_profile"));
    let spec = EngineSpec::random(&SpecShape::default(), &mut rng);
    assert!(spec.reliable.len() < spec.obs_model.dim());
    {
        let opts = GpuOptions { profile: true, ..common::gpu_options() };
        let Some(mut gpu) = common::gpu_from(spec.clone(), 300, &opts) else { return };
        let n = 300;
        let raw = rows(&mut rng, n, spec.obs_dim, 0.5);
        let act = rows(&mut rng, n, spec.act_dim, 1.0);
        let (mut epis, mut pred) = (vec![0.0; n], vec![0.0; n * spec.obs_model.dim()]);
        let head = |gpu: &triage::gpu::GpuBackend| gpu.last_profile().into_iter().map(|(l, _)| l).find(|l| l.starts_with("ensemble head"));
        gpu.epistemic(&raw, &act, &raw, &mut epis, None).unwrap();
        let Some(scores_only) = head(&gpu) else { return }; // no timestamps on this adapter
        gpu.epistemic(&raw, &act, &raw, &mut epis, Some(&mut pred)).unwrap();
        let with_pred = head(&gpu).expect("a head dispatch");
        let g = format!("256x{} of 35, the outputs in G", spec.reliable.len());
        assert!(scores_only.contains(&g), "{scores_only}");
        assert!(with_pred.starts_with("ensemble head (256x35, 5 members"), "{with_pred}");
    }
    // the tests' options switch to the broadcast head from 64 rows; `small`, the 16-row head always
    let small = GpuOptions { head_bcast_rows_from: Some(usize::MAX), ..common::gpu_options() };
    let twice = |s: &mut EngineSpec| s.reliable = vec![30, 2, 7, 2, 11, 19];
    parity_tweaked(SpecShape::default(), &[1, 65, 300], "parity_g_head_twice", &common::gpu_options(), twice);
    parity_tweaked(SpecShape::default(), &[1, 65, 300], "parity_g_head_twice_small", &small, twice);
    let every = |s: &mut EngineSpec| s.reliable = (0..s.obs_model.dim()).rev().collect();
    parity_tweaked(SpecShape::default(), &[1, 65, 300], "parity_g_head_every", &common::gpu_options(), every);
    parity_tweaked(SpecShape::default(), &[1, 65, 300], "parity_g_head_every_small", &small, every);
}

/// The ensemble head's default switch: on a software adapter the broadcast head from 256 rows
/// and the 16-row one below; on a hardware adapter the 16-row one at every size.
#[test]
fn head_kernel_follows_the_adapter_default() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("head_switch"));
    let spec = EngineSpec::random(&SpecShape::default(), &mut rng);
    let opts = GpuOptions { profile: true, head_bcast_rows_from: None, ..common::gpu_options() };
    let Some(mut gpu) = common::gpu_from(spec.clone(), 4096, &opts) else { return };
    let software = gpu.adapter().software;
    for (n, bcast) in [(255, false), (256, software), (4096, software)] {
        let labels = epistemic_profile(&mut gpu, &spec, n, &mut rng);
        if labels.is_empty() {
            return; // no timestamps on this adapter
        }
        let head = labels.iter().find(|l| l.starts_with("ensemble head")).unwrap_or_else(|| panic!("no head dispatch: {labels:?}"));
        assert!(head.ends_with(if bcast { "ensemble_head_bcast)" } else { ", ensemble_head)" }), "N={n} on {}: {head}", gpu.adapter());
    }
}

/// `--tiles software` (a software adapter's default) runs the wide layers whose inputs are whole
/// vec4s (the ensemble's 44-256-256, the policy's 36-256-128) on the double-buffered 128 x 128
/// kernel and the others (the policy's 128-64-8) on vec4-read 64 x 64 tiles, as its profile
/// says; the numbers themselves are checked in `parity_chunked`.
#[test]
fn software_tiles_choose_their_kernels() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("software_profile"));
    let spec = EngineSpec::random(&SpecShape::default(), &mut rng);
    let opts = GpuOptions { tiles: common::Tiles::Software, profile: true, ..common::gpu_options() };
    let mut gpu = match triage::gpu::GpuBackend::new(spec.clone(), 100, &opts) {
        Ok(g) => g,
        Err(e) => {
            assert!(!common::gpu_required() || matches!(e, TriageError::Config(_)), "{e}");
            eprintln!("SKIPPED the profile check: {e}");
            return;
        }
    };
    let n = 100;
    let raw = rows(&mut rng, n, spec.obs_dim, 0.5);
    let mut actions = vec![0.0; n * spec.act_dim];
    let mut epis = vec![0.0; n];
    gpu.epistemic(&raw, &actions.clone(), &raw, &mut epis, None).unwrap();
    let mut labels: Vec<String> = gpu.last_profile().into_iter().map(|(l, _)| l).collect();
    gpu.policy(&raw, &mut actions).unwrap();
    labels.extend(gpu.last_profile().into_iter().map(|(l, _)| l));
    if labels.is_empty() {
        return; // no timestamps on this adapter
    }
    let kernel = |prefix: &str| labels.iter().find(|l| l.starts_with(prefix)).map(|l| l.rsplit(", ").next().unwrap_or("").trim_end_matches(')').to_string());
    for (layer, want) in [
        ("ensemble layer 1 (44x256", "dense_vec4db"),
        ("ensemble layer 2 (256x256", "dense_vec4db"),
        ("policy layer 1 (36x256", "dense_vec4db"),
        ("policy layer 2 (256x128", "dense_vec4db"),
        ("policy layer 3 (128x64", "dense_small4v"),
        ("policy layer 4 (64x8", "dense_small4v"),
    ] {
        assert_eq!(kernel(layer).as_deref(), Some(want), "{layer}: {labels:?}");
    }
    // members split over dispatches: each chunk's layers numbered from 1, with its members
    let split = GpuOptions { members_per_dispatch: Some(2), ..opts };
    let mut gpu = triage::gpu::GpuBackend::new(spec.clone(), 100, &split).unwrap();
    gpu.epistemic(&raw, &actions.clone(), &raw, &mut epis, None).unwrap();
    let labels: Vec<String> = gpu.last_profile().into_iter().map(|(l, _)| l).collect();
    let ens: Vec<String> = labels.iter().filter(|l| l.starts_with("ensemble layer")).map(|l| l.split(", dense").next().unwrap().to_string()).collect();
    let want: Vec<String> = ["members 1-2", "members 3-4", "member 5"]
        .iter()
        .flat_map(|m| ["1 (44x256", "2 (256x256", "3 (256x35"].map(|l| format!("ensemble layer {l}, {m}")))
        .collect();
    assert_eq!(ens, want, "{labels:?}");
}

/// `triage bench kernels` on the CPU backend at two tiny sizes: it settles first (and says so),
/// writes a row per pass and size to its JSON, and refuses seconds that are not seconds.
#[test]
fn bench_kernels_settles_writes_json_and_refuses_bad_seconds_and_sizes() {
    let dir = std::env::temp_dir().join(format!("triage-bench-kernels-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let json = dir.join("k.json");
    let bench = |extra: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_triage"))
            .args(["bench", "kernels", "--backends", "cpu", "--sizes", "8,16", "--warmup", "1", "--min-reps", "2"])
            .args(extra)
            .output()
            .unwrap()
    };
    let out = bench(&["--budget-s", "0.05", "--settle-s", "0.3", "--settle-max-s", "0.6", "--json", json.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("settled with") && err.contains("steps of 16 rows"), "{err}");
    let rows: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for n in [8, 16] {
        for pass in ["aleatoric", "ensemble+epistemic", "policy", "step"] {
            let r = rows.iter().find(|r| r["n"] == n && r["pass"] == pass).unwrap_or_else(|| panic!("no {pass} row at N={n}: {rows:?}"));
            assert!(r["median_us"].as_f64().unwrap() > 0.0, "{r}");
        }
    }
    for (flag, v) in [("--budget-s", "-1"), ("--settle-s", "inf"), ("--settle-max-s", "NaN")] {
        let out = bench(&[&format!("{flag}={v}")]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(flag) && err.contains("seconds"), "{flag}={v}: {err}");
    }
    // a run that finished but cannot write its per-dispatch times fails, naming the write, while
    // its rows are still printed and written, and it is not reported as stopped early
    let _ = std::fs::remove_file(&json);
    let missing = dir.join("no-such-folder").join("d.json");
    let out = bench(&["--budget-s", "0.05", "--json", json.to_str().unwrap(), "--dispatches-json", missing.to_str().unwrap()]);
    let (err, table) = (String::from_utf8_lossy(&out.stderr), String::from_utf8_lossy(&out.stdout));
    assert!(!out.status.success() && err.contains("writing the per-dispatch times to") && err.contains("no-such-folder"), "{err}");
    assert!(!table.contains("Stopped early") && table.contains("| step |"), "{table}");
    let rows: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!(rows.iter().any(|r| r["n"] == 16 && r["pass"] == "step"), "{rows:?}");
    // a size whose buffers no host holds (about 1 KB a row, here 1.7 TB) is refused at once,
    // before anything is allocated
    let out =
        std::process::Command::new(env!("CARGO_BIN_EXE_triage")).args(["bench", "kernels", "--backends", "cpu", "--sizes", "8,1700000000"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    if triage::bench::available_memory_bytes().is_some() {
        assert!(!out.status.success() && err.contains("--sizes: 1700000000 rows need at least") && err.contains("use smaller sizes"), "{err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The device transport's step: observation rows in the buffer shared with the physics, the
/// sensor offsets added on the GPU, the actions left in the shared action buffer. Against the
/// same backend's step on the host's o_raw = o + eps (the same draws, one f32 addition either
/// way: the same bits) and the CPU backend; over steps with both gates and a step without
/// recovery, so that the ensemble input carried on the device is the shared step's.
#[test]
fn gpu_shared_step_matches_the_uploaded_step() {
    use triage::sensor::{SensorModel, SensorNoise};
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("gpu_shared_step"));
    let spec = EngineSpec::random(&SpecShape::default(), &mut rng);
    let (n, od, ad) = (300, spec.obs_dim, spec.act_dim);
    let Some(mut shared) = common::gpu(spec.clone(), n) else { return };
    let Some(mut upload) = common::gpu(spec.clone(), n) else { return };
    let mut cpu = triage::cpu::CpuBackend::new(spec.clone(), n).unwrap();
    shared.share_locally().unwrap();
    // made again (as for a second worker): the earlier buffers are replaced and counted once,
    // and work encoded ahead for them is not used
    let bytes = shared.memory().1;
    shared.prepare_step(n, false, true);
    shared.share_locally().unwrap();
    assert_eq!(shared.memory().1, bytes, "the shared buffers' bytes were counted twice");
    let tap = shared.shared_tap().expect("made");
    let model = SensorModel { sigma: (0..od).map(|j| if j % 3 == 2 { 0.0 } else { rng.gen_range(0.01..0.2) }).collect(), corruption: Default::default() };
    let (mut noise_dev, mut noise_host) = (SensorNoise::new(model.clone(), 9, 40, n), SensorNoise::new(model, 9, 40, n));
    let (mut prev, mut act) = (vec![0.0; n * od], vec![0.0; n * ad]);
    let (mut off_raw, mut off_rec) = (Vec::new(), Vec::new());
    let mut fired = (0, 0);
    let mut taus = (0.0, 0.0);
    for t in 0..4 {
        let clean = rows(&mut rng, n, od, 0.6);
        let heights = rows(&mut rng, n, 1, 0.2);
        let phys: Vec<f32> = (0..n).flat_map(|i| clean[i * od..(i + 1) * od].iter().copied().chain([heights[i]])).collect();
        tap.write_obs(&phys).unwrap();
        let recover = if t == 2 { GateRule::Never } else { GateRule::AleaAbove };
        let gates = Gates { recover, dampen: GateRule::EpisAbove, tau_alea: taus.0, tau_epis: taus.1, alpha: 0.3 };
        noise_dev.offsets(None, &mut off_raw).unwrap();
        if recover != GateRule::Never {
            noise_dev.offsets(Some(4), &mut off_rec).unwrap();
        } else {
            off_rec.clear();
        }
        let (mut raw, mut rec) = (vec![0.0; n * od], vec![0.0; n * od]);
        noise_host.corrupt(&clean, &mut raw).unwrap();
        if recover != GateRule::Never {
            noise_host.recover(&clean, 4, &mut rec).unwrap();
        }
        let (mut a, mut b, mut c) = (StepOutput::default(), StepOutput::default(), StepOutput::default());
        // odd steps give the offsets ahead (as the loop does while the physics steps)
        let staged = t % 2 == 1;
        if staged {
            shared.stage_sensor_offsets(n, &off_raw, &off_rec).unwrap();
            shared.prepare_step(n, t > 0, true);
        }
        let input = triage::SharedStepInput { n, noise_raw: &off_raw, noise_recovered: &off_rec, has_prev: t > 0, gates, rows: &[], staged };
        shared.step_shared(&input, &mut a).unwrap();
        let host =
            StepInput { obs_raw: &raw, obs_recovered: &rec, prev_obs: &prev, prev_act: &act, has_prev: t > 0, prev_is_last_step: false, gates, rows: &[] };
        upload.step(&host, &mut b).unwrap();
        cpu.step(&host, &mut c).unwrap();
        assert_eq!(output_bits(&a), output_bits(&b), "step {t}: shared vs uploaded");
        assert_eq!(tap.read_actions(n).unwrap(), a.actions, "step {t}: the actions left for the worker");
        check_close(&format!("step {t} alea"), &a.alea, &c.alea, 2e-5, 1e-6);
        check_close(&format!("step {t} actions"), &a.actions, &c.actions, 1e-4, 1e-5);
        if t == 0 {
            // thresholds from the first step's scores, so that both sides of each gate occur
            let median = |v: &[f32]| {
                let mut s = v.to_vec();
                s.sort_by(f32::total_cmp);
                s[s.len() / 2]
            };
            taus = (median(&a.alea), 0.0);
        } else {
            check_close(&format!("step {t} epis"), &a.epis, &c.epis, 1e-4, 1e-5);
            if t == 1 {
                let mut e = a.epis.clone();
                e.sort_by(f32::total_cmp);
                taus.1 = e[n / 2];
            }
        }
        fired.0 += a.recovered.iter().filter(|r| **r).count();
        fired.1 += a.dampened.iter().filter(|d| **d).count();
        for i in 0..n {
            let src = if a.recovered[i] { &rec } else { &raw };
            prev[i * od..(i + 1) * od].copy_from_slice(&src[i * od..(i + 1) * od]);
        }
        act.copy_from_slice(&a.actions);
    }
    assert!(fired.0 > 0 && fired.1 > 0, "both gates fired somewhere: {fired:?}");
    // a shared step at t > 0 after another call wrote the ensemble input is refused
    let mut e = vec![0.0; n];
    shared.epistemic(&prev, &act, &prev, &mut e, None).unwrap();
    let input =
        triage::SharedStepInput { n, noise_raw: &off_raw, noise_recovered: &off_raw, has_prev: true, gates: Gates::vanilla(), rows: &[], staged: false };
    let err = shared.step_shared(&input, &mut StepOutput::default()).unwrap_err().to_string();
    assert!(err.contains("previous step"), "{err}");
    // offsets said to be staged and not, or staged without the recovered ones where the gate can fire
    let unstaged = triage::SharedStepInput { has_prev: false, staged: true, ..input };
    let err = shared.step_shared(&unstaged, &mut StepOutput::default()).unwrap_err().to_string();
    assert!(err.contains("were not"), "{err}");
    shared.stage_sensor_offsets(n, &off_raw, &[]).unwrap();
    let gates = Gates { recover: GateRule::Always, ..Gates::vanilla() };
    let err = shared.step_shared(&triage::SharedStepInput { gates, ..unstaged }, &mut StepOutput::default()).unwrap_err().to_string();
    assert!(err.contains("no recovered sensor offsets"), "{err}");
}

/// Exporting the shared buffers either works (descriptors open, allocations large enough) or
/// says what is missing and the transport to use; the CPU backend has none to share.
#[test]
fn shared_buffers_export_or_say_why_not() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("shared_export"));
    let spec = EngineSpec::random(&SpecShape { members: 1, ensemble_hidden: vec![8], policy_hidden: vec![8], ..Default::default() }, &mut rng);
    let mut cpu = triage::cpu::CpuBackend::new(spec.clone(), 64).unwrap();
    let err = cpu.share_with_physics().unwrap_err().to_string();
    assert!(err.contains("--transport shm"), "{err}");
    let Some(mut gpu) = common::gpu(spec.clone(), 64) else { return };
    match gpu.share_with_physics() {
        Ok(x) => {
            use std::os::fd::AsRawFd;
            assert!(x.obs.allocation_bytes >= 64 * 37 * 4 && x.act.allocation_bytes >= 64 * 8 * 4, "{x:?}");
            assert!(x.obs.fd.as_raw_fd() >= 0 && x.act.fd.as_raw_fd() != x.obs.fd.as_raw_fd());
            assert_eq!(x.uuid_hex().len(), 32);
            eprintln!("exported on {}: {x:?}", gpu.name());
        }
        Err(e) => {
            let m = e.to_string();
            assert!(m.contains("--transport shm"), "{m}");
            eprintln!("no export on {}: {m}", gpu.name());
        }
    }
}
