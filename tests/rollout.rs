//! The closed loop on the device transport's path (observations in the GPU backend's shared
//! buffer, actions left there, sensor offsets staged while the physics steps) against the same
//! loop on the host's path, with a stand-in physics: the same decisions and records, to the bit.

mod common;

use rand::{Rng, SeedableRng};
use triage::gpu::SharedTap;
use triage::method::Recovery;
use triage::method::{GateRule, Gates};
use triage::model::{EngineSpec, SpecShape};
use triage::rollout::{run_episodes, Condition, TriageController};
use triage::worker::{Handshake, Observation, Physics};
use triage::Result;

/// A deterministic toy dynamics on the host: o' = 0.9 o + 0.1 tanh(a) spread over the dims.
/// With a tap it hands its observations over through the shared buffer (as the MJX worker does
/// on the device transport) and takes its actions from there.
struct Toy {
    hello: Handshake,
    tap: Option<SharedTap>,
    state: Vec<f32>,
    n: usize,
    pending: Vec<f32>,
    /// From step 3 of every episode, this environment of a batch reports its cube thrown (as
    /// the worker does once the solver throws it), invalid for the rest of the episode.
    throws: Option<usize>,
    steps: u32,
}

impl Toy {
    fn new(tap: Option<SharedTap>) -> Self {
        let hello: Handshake = serde_json::from_value(serde_json::json!({
            "protocol": 3, "task": "toy", "backend": "toy", "threads": 1, "obs_dim": 36, "act_dim": 8,
            "layout": [], "substeps": 1, "timestep": 0.02, "episode_steps": 10, "success_height": 0.3,
            "action_scale": 1.0, "q_default": []
        }))
        .unwrap();
        Toy { hello, tap, state: vec![], n: 0, pending: vec![], throws: None, steps: 0 }
    }

    fn observe(&self, step: u32) -> Result<Observation> {
        let n = self.n;
        let height: Vec<f32> = (0..n).map(|i| self.state[i * 36 + 20]).collect();
        let on_device = self.tap.is_some();
        if let Some(tap) = &self.tap {
            let rows: Vec<f32> = (0..n).flat_map(|i| self.state[i * 36..(i + 1) * 36].iter().copied().chain([height[i]])).collect();
            tap.write_obs(&rows)?;
        }
        let success = height.iter().map(|h| *h > 0.3).collect();
        // the device transport's observations after the reset stay on the device
        let obs = if on_device && step > 0 { vec![] } else { self.state.clone() };
        let thrown: Vec<bool> = (0..n).map(|i| self.throws == Some(i) && step >= 3).collect();
        let valid = thrown.iter().map(|t| !t).collect();
        Ok(Observation { n, step, physics_seconds: 0.0, obs, height, success, valid, thrown, on_device })
    }

    fn advance(&mut self, actions: &[f32]) {
        for i in 0..self.n {
            for j in 0..36 {
                let a = actions[i * 8 + j % 8];
                let s = &mut self.state[i * 36 + j];
                *s = 0.9 * *s + 0.1 * a.tanh();
            }
        }
    }
}

impl Physics for Toy {
    fn info(&self) -> &Handshake {
        &self.hello
    }
    fn reset(&mut self, seed: u64, episodes: &[u64], params: &[triage::perturb::EnvParams]) -> Result<Observation> {
        self.n = params.len();
        self.steps = 0;
        // each episode's own start, as the worker's
        self.state = episodes
            .iter()
            .flat_map(|&e| {
                let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ e.wrapping_mul(0x9E37_79B9_7F4A_7C15));
                (0..36).map(move |_| rng.gen_range(-0.5..0.5))
            })
            .collect();
        self.observe(0)
    }
    fn send_step(&mut self, actions: &[f32]) -> Result<()> {
        assert!(self.tap.is_none(), "the device path steps with send_step_shared");
        self.pending = actions.to_vec();
        Ok(())
    }
    fn send_step_shared(&mut self) -> Result<()> {
        self.pending = self.tap.as_ref().expect("a tap").read_actions(self.n)?;
        Ok(())
    }
    fn recv_step(&mut self) -> Result<Observation> {
        let a = std::mem::take(&mut self.pending);
        self.advance(&a);
        self.steps += 1;
        self.observe(self.steps)
    }
    fn invalid_count(&self) -> usize {
        0
    }
}

/// Each cell's outcome of `cells` run as one population of `envs` environments over 6 steps on
/// the toy physics (through `tap` on the device transport's path), the controller's gates per
/// cell, its draws ahead as `draw_ahead` says.
fn population(
    be: &mut dyn triage::ScoringBackend,
    tap: Option<SharedTap>,
    draw_ahead: Option<bool>,
    cells: &[triage::rollout::PopCell],
    envs: usize,
    seed: u64,
) -> Vec<triage::rollout::Outcome> {
    let mut ctl = TriageController::new(be, Gates::vanilla(), Recovery::Oracle { samples: 3 });
    ctl.draw_ahead = draw_ahead;
    let mut out = vec![None; cells.len()];
    triage::rollout::run_population(
        &mut [&mut Toy::new(tap)],
        &mut [&mut ctl],
        cells,
        envs,
        6,
        seed,
        |c, o| {
            out[c] = Some(o);
            Ok(())
        },
        |_, _| {},
    )
    .unwrap();
    out.into_iter().map(|o| o.unwrap()).collect()
}

/// The middle of `v`'s values.
fn median(v: &[f32]) -> f32 {
    let mut s = v.to_vec();
    s.sort_by(f32::total_cmp);
    s[s.len() / 2]
}

/// (tau_alea, tau_epis) at the medians of Vanilla's scores over `n` episodes of 3 steps under
/// the compound condition on the toy physics: gates there fire on about half the steps.
fn median_thresholds(be: &mut dyn triage::ScoringBackend, n: usize, seed: u64) -> (f32, f32) {
    let mut probe = TriageController::new(be, Gates::vanilla(), Recovery::Oracle { samples: 3 });
    let r = run_episodes(&mut Toy::new(None), &mut probe, &Condition::parse("compound").unwrap(), n, n, 3, seed, |_, _| {}).unwrap().record.unwrap();
    (median(&r.alea), median(&r.epis))
}

/// Two GPU backends of `spec` for `n` environments, the second with buffers shared with the
/// physics (the device transport's, mapped locally) and its tap; None without a GPU adapter.
fn host_and_device(spec: &EngineSpec, n: usize) -> Option<(triage::gpu::GpuBackend, triage::gpu::GpuBackend, SharedTap)> {
    let host = common::gpu(spec.clone(), n)?;
    let mut dev = common::gpu(spec.clone(), n)?;
    dev.share_locally().unwrap();
    let tap = dev.shared_tap().expect("made");
    Some((host, dev, tap))
}

/// Cells of two conditions, each with every method at two alphas, one of them with gate
/// hysteresis: a population whose environments carry different gates.
fn mixed_cells(ta: f32, te: f32) -> Vec<triage::rollout::PopCell> {
    use triage::method::{Hysteresis, Method};
    let hyst = Some(Hysteresis::new(3, 2, 1).unwrap());
    let mut cells = vec![];
    for c in ["sensor-cube2", "compound"] {
        for m in Method::ALL {
            for (alpha, h) in [(0.3, None), (0.5, hyst)] {
                cells.push(triage::rollout::PopCell {
                    condition: Condition::parse(c).unwrap(),
                    episodes: 5,
                    gates: Some((m.gates(ta, te, alpha), h)),
                    trajectories: 1,
                });
            }
        }
    }
    cells
}

#[test]
fn device_path_loop_gives_the_host_paths_decisions_and_records() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("device_path_loop"));
    let spec = EngineSpec::random(&SpecShape::default(), &mut rng);
    let n = 48;
    let Some((mut host_be, mut dev_be, tap)) = host_and_device(&spec, n) else { return };
    let cond = Condition::parse("compound").unwrap();
    let seed = rng.gen();
    // thresholds inside the scores' range, so that both gates fire and not everywhere
    let (tau_alea, tau_epis) = median_thresholds(&mut host_be, n, seed);
    let gates = Gates { recover: GateRule::AleaAbove, dampen: GateRule::EpisAbove, tau_alea, tau_epis, alpha: 0.3 };
    let run = |be: &mut dyn triage::ScoringBackend, tap: Option<SharedTap>| {
        let mut ctl = TriageController::new(be, gates, Recovery::Oracle { samples: 3 });
        // draws ahead on both paths (the device path then stages the offsets on the GPU)
        ctl.draw_ahead = Some(true);
        let cells = [triage::rollout::PopCell { condition: cond.clone(), episodes: 2 * n, gates: None, trajectories: 5 }];
        let mut out = None;
        triage::rollout::run_population(
            &mut [&mut Toy::new(tap)],
            &mut [&mut ctl],
            &cells,
            n,
            6,
            seed,
            |_, o| {
                out = Some(o);
                Ok(())
            },
            |_, _| {},
        )
        .unwrap();
        let o = out.unwrap();
        (o.successes, o.record.unwrap(), o.heights)
    };
    let (hs, hr, hh) = run(&mut host_be, None);
    let (ds, dr, dh) = run(&mut dev_be, Some(tap));
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(hs, ds, "successes");
    assert_eq!((hr.steps, hr.recovered, hr.dampened), (dr.steps, dr.recovered, dr.dampened));
    assert!(
        hr.recovered > 0 && hr.dampened > 0 && hr.recovered < hr.steps,
        "both gates fired, not everywhere: {} {} of {}",
        hr.recovered,
        hr.dampened,
        hr.steps
    );
    assert_eq!(bits(&hr.alea), bits(&dr.alea), "alea");
    assert_eq!(bits(&hr.epis), bits(&dr.epis), "epis");
    assert_eq!(hh, dh, "the kept height trajectories");
    assert_eq!(hh.len(), 5);
    assert!(hh.iter().all(|h| h.len() == 6));
}

/// Records what the loop hands a controller: the clean observations at t = 0, and at every step
/// the sensor's offsets (raw minus clean), taking the recovery's draws too where `recovers`
/// (as a method that can recover does), ahead of the step where `ahead`.
struct NoiseProbe {
    recovers: bool,
    ahead: bool,
    initial: Vec<Vec<f32>>,
    offsets: Vec<f32>,
}

impl triage::rollout::Controller for NoiseProbe {
    fn begin(&mut self, _cells: &[triage::rollout::PopCell], _slots: &[triage::rollout::Slot]) {}
    fn act(&mut self, t: usize, obs: &[f32], _valid: &[bool], noise: &mut triage::sensor::SensorNoise, actions: &mut [f32]) -> Result<()> {
        if t == 0 {
            self.initial.push(obs.to_vec());
        }
        let mut raw = vec![0.0; obs.len()];
        noise.corrupt(obs, &mut raw)?;
        if self.recovers {
            let mut rec = vec![0.0; obs.len()];
            noise.recover(obs, 5, &mut rec)?;
        }
        self.offsets.extend(raw.iter().zip(obs).map(|(r, o)| r - o));
        // actions that depend on the noise, so that the methods' states part ways
        for (i, a) in actions.iter_mut().enumerate() {
            *a = raw[(i / 8) * 36 + i % 8];
        }
        Ok(())
    }
    fn draw_ahead(&mut self, noise: &mut triage::sensor::SensorNoise, _on_host: bool) {
        use triage::sensor::Draw;
        if self.ahead {
            noise.draw_ahead(if self.recovers { &[Draw::Corrupt, Draw::Recover(5)] } else { &[Draw::Corrupt] });
        }
    }
}

/// The paired design: within a condition, a method that recovers and one that does not start
/// from the same states and see the same sensor noise at every step of every episode (the
/// recovery's draws come from their own streams), whether the draws are taken ahead or not;
/// another condition sees other noise.
#[test]
fn methods_of_a_condition_see_the_same_initial_states_and_noise() {
    let seed = common::seed("paired_design");
    let run = |cond: &str, recovers: bool, ahead: bool| {
        let mut p = NoiseProbe { recovers, ahead, initial: vec![], offsets: vec![] };
        run_episodes(&mut Toy::new(None), &mut p, &Condition::parse(cond).unwrap(), 70, 32, 5, seed, |_, _| {}).unwrap();
        p
    };
    let plain = run("sensor", false, false);
    assert!(plain.offsets.iter().any(|x| *x != 0.0));
    for (recovers, ahead) in [(true, false), (true, true), (false, true)] {
        let other = run("sensor", recovers, ahead);
        assert_eq!(other.initial, plain.initial, "initial states (recovers {recovers}, ahead {ahead})");
        assert_eq!(other.offsets, plain.offsets, "sensor noise (recovers {recovers}, ahead {ahead})");
    }
    let compound = run("compound", false, false);
    assert_eq!(compound.initial, plain.initial, "the same initial states in every condition");
    assert_ne!(compound.offsets, plain.offsets, "another condition draws other noise");
}

/// A population of cells (each environment its cell's gates, alpha, sensor model and
/// hysteresis, in rounds that mix and split the cells) makes the decisions of each cell run
/// alone, on the CPU backend (to the bit) and on the GPU (the same gates and outcomes), with
/// the toy physics.
#[test]
fn a_population_makes_each_cells_decisions() {
    use triage::rollout::PopCell;
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("population_decisions"));
    let spec = EngineSpec::random(&SpecShape::default(), &mut rng);
    let seed: u64 = rng.gen();
    let Some(mut probe_be) = common::gpu(spec.clone(), 64) else { return };
    let (ta, te) = median_thresholds(&mut probe_be, 64, seed);
    let cells = mixed_cells(ta, te);
    let run = |be: &mut dyn triage::ScoringBackend, cells: &[PopCell], envs: usize| population(be, None, None, cells, envs, seed);
    let decisions = |o: &triage::rollout::Outcome| {
        let r = o.record.as_ref().unwrap();
        (o.per_episode.clone(), r.steps, r.recovered, r.dampened, r.alea_fired, r.epis_fired, o.heights.clone())
    };
    for device in [common::Device::Cpu, common::Device::Gpu] {
        let Some(mut be) = common::backend(device, spec.clone(), 128) else { return };
        let together = run(be.as_mut(), &cells, 40);
        for (k, cell) in cells.iter().enumerate() {
            let alone = run(be.as_mut(), std::slice::from_ref(cell), 3).remove(0);
            assert_eq!(decisions(&alone), decisions(&together[k]), "{device:?}: cell {k} ({}, {:?})", cell.condition.name, cell.gates);
            if device == common::Device::Cpu {
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                let (a, t) = (alone.record.as_ref().unwrap(), together[k].record.as_ref().unwrap());
                assert_eq!(a.moments(), t.moments(), "cell {k}");
                let sorted = |mut b: Vec<u32>| {
                    b.sort();
                    b
                };
                assert_eq!(sorted(bits(&a.epis)), sorted(bits(&t.epis)), "cell {k}");
            }
        }
        let fired = together.iter().filter(|o| o.record.as_ref().unwrap().dampened > 0).count();
        assert!(fired > 5 && fired < together.len(), "{device:?}: dampening fired in {fired} of {} cells", together.len());
    }
}

/// A population of cells with their own gates (every method, with and without hysteresis) on
/// the device transport's path makes the decisions and records of the same population on the
/// host's path, to the bit, with the sensor offsets staged ahead.
#[test]
fn device_path_population_gives_the_host_paths_decisions() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(common::seed("device_path_population"));
    let spec = EngineSpec::random(&SpecShape::default(), &mut rng);
    let seed: u64 = rng.gen();
    let n = 40;
    let Some((mut host_be, mut dev_be, tap)) = host_and_device(&spec, n) else { return };
    let (ta, te) = median_thresholds(&mut host_be, n, seed);
    let cells = mixed_cells(ta, te);
    let host = population(&mut host_be, None, Some(true), &cells, n, seed);
    let dev = population(&mut dev_be, Some(tap), Some(true), &cells, n, seed);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for (k, (h, d)) in host.iter().zip(&dev).enumerate() {
        let (hr, dr) = (h.record.as_ref().unwrap(), d.record.as_ref().unwrap());
        assert_eq!(h.per_episode, d.per_episode, "cell {k}: successes");
        assert_eq!(
            (hr.steps, hr.recovered, hr.dampened, hr.alea_fired, hr.epis_fired),
            (dr.steps, dr.recovered, dr.dampened, dr.alea_fired, dr.epis_fired),
            "cell {k}: decisions"
        );
        assert_eq!(bits(&hr.alea), bits(&dr.alea), "cell {k}: alea");
        assert_eq!(bits(&hr.epis), bits(&dr.epis), "cell {k}: epis");
        assert_eq!(h.heights, d.heights, "cell {k}: heights");
    }
    let fired = host.iter().filter(|o| o.record.as_ref().unwrap().dampened > 0).count();
    assert!(fired > 5 && fired < host.len(), "dampening fired in {fired} of {} cells", host.len());
}

/// An environment whose cube the solver throws (the worker's flag) ends its episode as invalid
/// with that reason (`e` in the cell's episode string), counted in `invalid` and left out of
/// the success rate; the other environments of its batch are untouched.
#[test]
fn a_thrown_cube_makes_its_episode_invalid_with_the_reason() {
    let seed = common::seed("thrown_cube");
    let run = |throws: Option<usize>| {
        let mut p = NoiseProbe { recovers: false, ahead: false, initial: vec![], offsets: vec![] };
        let mut toy = Toy::new(None);
        toy.throws = throws;
        run_episodes(&mut toy, &mut p, &Condition::parse("nominal").unwrap(), 12, 4, 6, seed, |_, _| {}).unwrap()
    };
    let (plain, thrown) = (run(None), run(Some(1)));
    assert_eq!(plain.invalid, 0);
    // batches of 4: environment 1 of each is episode 1, 5 and 9
    assert_eq!(thrown.invalid, 3);
    for (e, (a, b)) in plain.per_episode.bytes().zip(thrown.per_episode.bytes()).enumerate() {
        if e % 4 == 1 {
            assert_eq!(b, b'e', "episode {e}: {}", thrown.per_episode);
        } else {
            assert_eq!(a, b, "episode {e}");
        }
    }
    let valid_successes = thrown.per_episode.bytes().filter(|b| *b == b'1').count();
    assert_eq!(thrown.success_rate, valid_successes as f64 / 9.0);
}
