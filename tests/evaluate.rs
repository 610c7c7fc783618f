//! End to end through the real worker: a small calibration, cells of a few methods, identical
//! reruns, and `--resume` after an interrupted run.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use triage::calibration::{calibrate, load_bundle, Bundle, CalibrationConfig};
use triage::epistemic::EnsembleTraining;
use triage::evaluate::{run_cell, Experiment};
use triage::method::Method;

fn policy_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/policy/lift_policy.safetensors")
}

/// One small bundle shared by the tests of this file.
fn bundle() -> &'static (PathBuf, Bundle) {
    static B: OnceLock<(PathBuf, Bundle)> = OnceLock::new();
    B.get_or_init(|| {
        let pol = triage::policy::load(&policy_path(), 36, 8).unwrap();
        let mut w = triage::worker::Worker::spawn(&triage::worker::WorkerOptions::for_policy(&pol)).unwrap();
        let python = triage::worker::resolve_python(None).unwrap();
        let cfg = CalibrationConfig {
            transitions: 4000,
            envs: 40,
            steps: 100,
            seed: 5,
            m_a: 1.0,
            m_e: 1.5,
            runtime_steps: 30,
            heldout_fraction: 0.1,
            val_fraction: 0.05,
            ensemble: EnsembleTraining { members: 2, hidden: vec![32], epochs: 8, batch: 128, lr: 3e-3, ..Default::default() },
            interventions: false,
        };
        let dir = std::env::temp_dir().join(format!("triage-eval-bundle-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut mk = |spec, cap| triage::make_backend(triage::BackendKind::Cpu, spec, cap, &Default::default());
        calibrate(&cfg, &pol, &mut w, &python, &mut mk, &dir).unwrap();
        let b = load_bundle(&dir, 36, 8, Some(&pol.sha256)).unwrap();
        (dir, b)
    })
}

fn small_experiment(name: &str) -> Experiment {
    toml::from_str(&format!(
        "name = '{name}'\nmethods = ['vanilla', 'total_u', 'decomposed']\nconditions = ['nominal', 'compound']\nepisodes = 24\nenvs = 16\nsteps = 40\nseed = 9\ntrajectories = 2\n"
    ))
    .unwrap()
}

fn run_all(exp: &Experiment) -> Vec<triage::evaluate::Cell> {
    let (_, b) = bundle();
    let pol = triage::policy::load(&policy_path(), 36, 8).unwrap();
    let mut be = triage::make_backend(triage::BackendKind::Cpu, b.spec(&pol.mlp), exp.envs.unwrap(), &Default::default()).unwrap();
    let mut w = triage::worker::Worker::spawn(&triage::worker::WorkerOptions::for_policy(&pol)).unwrap();
    let t = &b.manifest.thresholds;
    exp.cells().iter().map(|k| run_cell(exp, k, &mut [be.as_mut()], &mut [&mut w], t.tau_alea, t.tau_epis, |_, _| {}).unwrap()).collect()
}

fn strip(c: &triage::evaluate::Cell) -> serde_json::Value {
    let mut v = serde_json::to_value(c).unwrap();
    v.as_object_mut().unwrap().remove("wall_s");
    v.as_object_mut().unwrap().remove("env_steps_per_s");
    v
}

/// cells.csv of a results root without the timing columns (wall_s, env_steps_per_s).
/// cells.csv without its timing columns (wall_s, env_steps_per_s), found by the header's names.
fn csv_without_timing(d: &Path, name: &str) -> Vec<String> {
    let text = std::fs::read_to_string(d.join(name).join("cells.csv")).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let keep: Vec<usize> = (0..header.len()).filter(|&i| !["wall_s", "env_steps_per_s"].contains(&header[i])).collect();
    assert_eq!(keep.len() + 2, header.len(), "cells.csv has both timing columns: {header:?}");
    text.lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&i| f[i]).collect::<Vec<_>>().join(",")
        })
        .collect()
}

#[test]
fn small_run_is_sane_and_a_rerun_is_identical() {
    let exp = small_experiment("e2e");
    let a = run_all(&exp);
    assert_eq!(a.len(), 6);
    for c in &a {
        assert_eq!(c.episodes, 24);
        assert!(c.steps_recorded > 0 && c.heights.len() == 2 && c.heights[0].len() == 40);
        assert!((0.0..=1.0).contains(&c.success_rate));
        match c.key.method {
            Method::Vanilla => assert!(c.recovery_rate == 0.0 && c.dampening_rate == 0.0),
            Method::Decomposed | Method::TotalU => assert!(c.recovery_rate <= 1.0),
            _ => {}
        }
    }
    // under the compound condition the aleatoric score fires far more than nominally
    let rate = |m: Method, cond: &str| a.iter().find(|c| c.key.method == m && c.key.condition == cond).unwrap().alea_trigger_rate;
    assert!(rate(Method::Vanilla, "compound") > 0.5 && rate(Method::Vanilla, "nominal") < 0.3);
    let b = run_all(&exp);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(strip(x), strip(y), "rerun of {:?} differs", x.key);
    }
    // the summary lists invalid episodes with their reasons (non-finite, cube thrown), and only
    // where there are some
    assert!(!triage::report::summary(&exp, &a, "test").contains("Invalid episodes"));
    let mut c = a.clone();
    c[1].invalid = 3;
    c[1].per_episode.replace_range(..3, "xee");
    let s = triage::report::summary(&exp, &c, "test");
    assert!(
        s.contains("## Invalid episodes") && s.contains(&format!("| {} | {} | 0.3 | 3 of 24 | 1 | 2 |", c[1].key.method.label(), c[1].key.condition)),
        "{s}"
    );
}

/// A fresh scratch folder `triage-<tag>-<pid>` under the temp dir, with the experiment file
/// `exp.toml` written into it: (the folder, the file).
fn experiment_file(tag: &str, toml: &str) -> (PathBuf, PathBuf) {
    let root = std::env::temp_dir().join(format!("triage-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let expf = root.join("exp.toml");
    std::fs::write(&expf, toml).unwrap();
    (root, expf)
}

/// `triage evaluate` on the CPU backend: the experiment file, the bundle and the results root.
fn evaluate_command(experiment: &Path, bundle: &Path, results: &Path) -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_triage"));
    c.args(["evaluate", "--backend", "cpu", "--experiment"]).arg(experiment).arg("--bundle").arg(bundle).arg("--results").arg(results);
    c
}

/// A worker whose task model differs from the bundle's (here the solver's iterations, through
/// the worker's override) is refused before any cell runs, with the fix named.
#[test]
fn a_worker_on_another_task_model_is_refused_before_any_cell() {
    let (bdir, b) = bundle();
    let (root, expf) = experiment_file("model", "name = 'm'\nmethods = ['vanilla']\nconditions = ['nominal']\nepisodes = 4\nenvs = 4\nsteps = 5\nseed = 1\n");
    let tm = &b.manifest.task_model;
    let other = format!("{},{}", tm.iterations + 1, tm.ls_iterations);
    let out = evaluate_command(&expf, bdir, &root.join("r")).env("TRIAGE_SOLVER_ITERATIONS", &other).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("recalibrate") && err.contains(&format!("solver {} iterations", tm.iterations + 1)), "{err}");
    assert!(!root.join("r/m/cells").exists() || std::fs::read_dir(root.join("r/m/cells")).unwrap().next().is_none());
    let _ = std::fs::remove_dir_all(&root);
}

/// `timing.json` accounts for the whole process: its set-up stages add up to the set-up, the
/// worker's phases to its start, the start-up's parts fit inside it, and the end-to-end time
/// covers set-up, run and reports while fitting inside the command's wall time as this test
/// measures it; the summary names the physics.
#[test]
fn timing_accounts_for_the_process_stage_by_stage() {
    let (bdir, _) = bundle();
    let (root, expf) =
        experiment_file("timing", "name = 't'\nmethods = ['vanilla', 'decomposed']\nconditions = ['nominal', 'sensor']\nepisodes = 3\nsteps = 6\nseed = 3\n");
    let began = std::time::Instant::now();
    let out = evaluate_command(&expf, bdir, &root.join("r")).output().unwrap();
    let command_s = began.elapsed().as_secs_f64();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("ready in") && err.contains("closed in"), "{err}");
    let t: serde_json::Value = serde_json::from_slice(&std::fs::read(root.join("r/t/timing.json")).unwrap()).unwrap();
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"));
    let setup = &t["setup"];
    let workers = setup["workers"].as_array().unwrap();
    assert_eq!(workers.len(), 1);
    let w = workers[0].as_object().unwrap();
    let phases: f64 = w.iter().filter(|(k, _)| *k != "total_s").map(|(_, v)| f(v)).sum();
    assert!(w.contains_key("python_start_s") && w.contains_key("backend_s"), "{w:?}");
    assert!((phases - f(&w["total_s"])).abs() < 1e-9, "{w:?}");
    let stages = f(&setup["bundle_s"]) + f(&setup["scoring_backends_s"]) + f(&w["total_s"]);
    assert!((stages - f(&setup["total_s"])).abs() < 1e-6, "{setup}");
    let st = &t["startup"];
    assert!(f(&st["first_reset_worker_s"]) > 0.0 && f(&st["first_reset_worker_s"]) <= f(&st["first_reset_s"]), "{st}");
    assert!(f(&st["first_reset_s"]) + f(&st["first_step_worker_s"]) <= f(&t["startup_s"]), "{t}");
    assert!((f(&t["startup_s"]) + f(&t["later_resets_s"]) + f(&t["stepping_s"]) - f(&t["wall_s"])).abs() < 1e-6, "{t}");
    let e2e = f(&t["end_to_end_s"]);
    assert!(e2e >= f(&setup["total_s"]) + f(&t["wall_s"]) + f(&t["reports_s"]) && e2e <= command_s, "{t} in a command of {command_s} s");
    let summary = std::fs::read_to_string(root.join("r/t/summary.md")).unwrap();
    assert!(summary.contains("physics mujoco"), "{summary}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn resume_after_an_interruption_gives_the_same_results() {
    let (bdir, _) = bundle();
    let (root, expf) = experiment_file(
        "resume",
        "name = 'small'\nmethods = ['vanilla', 'decomposed']\nconditions = ['nominal', 'sensor']\nepisodes = 16\nenvs = 16\nsteps = 30\nseed = 4\n",
    );
    let run = |results: &Path, resume: bool| {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_triage"));
        cmd.args(["evaluate", "--backend", "cpu", "--experiment"]).arg(&expf).arg("--bundle").arg(bdir).arg("--results").arg(results);
        if resume {
            cmd.arg("--resume");
        }
        let out = cmd.output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let whole = root.join("whole");
    run(&whole, false);
    let part = root.join("part");
    run(&part, false);
    // an interruption after two cells: the other cells' files never got written
    let cells = part.join("small/cells");
    let mut files: Vec<_> = std::fs::read_dir(&cells).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    for f in &files[2..] {
        std::fs::remove_file(f).unwrap();
    }
    let log = run(&part, true);
    assert!(log.contains("2 of 4 cells finished earlier, kept") && log.contains("2 cells, 32 episodes"), "{log}");
    let csv = |d: &Path| csv_without_timing(d, "small");
    assert_eq!(csv(&whole), csv(&part));
    for f in ["summary.md", "metrics.json", "trigger_rates.svg", "heights.svg", "alea_epis_hist.svg"] {
        assert!(part.join("small").join(f).exists(), "{f}");
    }
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn shards_run_at_once_and_merged_equal_the_unsharded_run() {
    let (bdir, _) = bundle();
    let (root, expf) = experiment_file(
        "shard",
        "name = 'sh'\nmethods = ['vanilla', 'total_u', 'decomposed']\nconditions = ['nominal', 'compound']\nepisodes = 16\nenvs = 16\nsteps = 30\nseed = 6\n",
    );
    let cmd = |args: &[&str], results: &Path| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_triage"));
        c.args(args).arg("--experiment").arg(&expf).arg("--results").arg(results);
        c
    };
    let eval = |results: &Path, shard: Option<&str>| {
        let mut c = cmd(&["evaluate", "--backend", "cpu"], results);
        c.arg("--bundle").arg(bdir).args(["--threads", "1"]);
        if let Some(s) = shard {
            c.args(["--shard", s]);
        }
        c
    };
    let out = eval(&root.join("whole"), None).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // two shards as two processes at once, each with its own worker process
    let mut a = eval(&root.join("s0"), Some("0/2")).stderr(std::process::Stdio::piped()).spawn().unwrap();
    let mut b = eval(&root.join("s1"), Some("1/2")).stderr(std::process::Stdio::piped()).spawn().unwrap();
    assert!(a.wait().unwrap().success() && b.wait().unwrap().success());
    // merging one shard alone is refused and names the missing cells
    let lone = cmd(&["merge"], &root.join("m")).arg("--from").arg(root.join("s0")).output().unwrap();
    assert!(!lone.status.success() && String::from_utf8_lossy(&lone.stderr).contains("in none of the shard results"));
    let m = cmd(&["merge"], &root.join("m")).arg("--from").arg(root.join("s0")).arg(root.join("s1")).output().unwrap();
    assert!(m.status.success(), "{}", String::from_utf8_lossy(&m.stderr));
    let csv = |d: &Path| csv_without_timing(d, "sh");
    assert_eq!(csv(&root.join("whole")), csv(&root.join("m")));
    let tables = |d: &Path| {
        let s = std::fs::read_to_string(d.join("sh/summary.md")).unwrap();
        s.lines().filter(|l| l.starts_with('|')).map(String::from).collect::<Vec<_>>()
    };
    assert_eq!(tables(&root.join("whole")), tables(&root.join("m")));
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn grouped_loop_with_two_workers_and_draws_ahead_equals_the_plain_loop() {
    use triage::method::Recovery;
    use triage::rollout::{run_episodes, run_episodes_grouped, Condition, TriageController};
    let (_, b) = bundle();
    let pol = triage::policy::load(&policy_path(), 36, 8).unwrap();
    let t = &b.manifest.thresholds;
    let gates = Method::Decomposed.gates(t.tau_alea, t.tau_epis, 0.3);
    let cond = Condition::parse("compound").unwrap();
    let mk = || triage::make_backend(triage::BackendKind::Cpu, b.spec(&pol.mlp), 12, &Default::default()).unwrap();
    let opts = triage::worker::WorkerOptions { threads: 1, ..triage::worker::WorkerOptions::for_policy(&pol) };
    // plain: 3 batches of 12 one after the other, the sensor noise drawn on use (the groups
    // below draw it ahead, while their physics runs: the same bits)
    let mut be = mk();
    let mut w = triage::worker::Worker::spawn(&opts).unwrap();
    let mut plain = TriageController::new(be.as_mut(), gates, Recovery::Oracle { samples: 5 });
    plain.draw_ahead = Some(false);
    let p = run_episodes(&mut w, &mut plain, &cond, 36, 12, 25, 21, |_, _| {}).unwrap();
    // grouped: the same batches on two workers at once (batches 0 and 2 in group 0, 1 in group 1)
    let (mut b0, mut b1) = (mk(), mk());
    let (mut w0, mut w1) = (triage::worker::Worker::spawn(&opts).unwrap(), triage::worker::Worker::spawn(&opts).unwrap());
    let mut c0 = TriageController::new(b0.as_mut(), gates, Recovery::Oracle { samples: 5 });
    let mut c1 = TriageController::new(b1.as_mut(), gates, Recovery::Oracle { samples: 5 });
    (c0.draw_ahead, c1.draw_ahead) = (Some(true), Some(true));
    let g = run_episodes_grouped(&mut [&mut w0, &mut w1], &mut [&mut c0, &mut c1], &cond, 36, 12, 25, 21, |_, _| {}).unwrap();
    assert_eq!((p.successes, p.invalid, p.episodes), (g.successes, g.invalid, g.episodes));
    // the per-step records: the same steps (group 0 ran batches 0 and 2, group 1 batch 1),
    // and the same moments to the bit (summed episode by episode)
    let (ra, rg) = (p.record.unwrap(), g.record.unwrap());
    let sorted = |v: &[f32]| {
        let mut b: Vec<u32> = v.iter().map(|x| x.to_bits()).collect();
        b.sort();
        b
    };
    assert_eq!(ra.alea.len(), 36 * 25);
    assert_eq!(sorted(&ra.alea), sorted(&rg.alea));
    assert_eq!(sorted(&ra.epis), sorted(&rg.epis));
    assert_eq!((ra.recovered, ra.dampened), (rg.recovered, rg.dampened));
    assert_eq!(ra.moments(), rg.moments());
    assert_eq!(p.per_episode, g.per_episode);
}

/// A cell run on two groups (two workers and two backends, as `--groups 2` or two GPUs) gives
/// the one-group cell: the same episodes, gates, histograms and moments.
#[test]
fn a_cell_on_two_groups_equals_the_cell_on_one() {
    let (_, b) = bundle();
    let pol = triage::policy::load(&policy_path(), 36, 8).unwrap();
    let t = &b.manifest.thresholds;
    let exp = small_experiment("two_groups");
    let key = exp.cells().into_iter().find(|k| k.method == Method::Decomposed && k.condition == "compound").unwrap();
    let mk = || triage::make_backend(triage::BackendKind::Cpu, b.spec(&pol.mlp), exp.envs.unwrap(), &Default::default()).unwrap();
    let opts = triage::worker::WorkerOptions { threads: 1, ..triage::worker::WorkerOptions::for_policy(&pol) };
    let mut be = mk();
    let mut w = triage::worker::Worker::spawn(&opts).unwrap();
    let one = run_cell(&exp, &key, &mut [be.as_mut()], &mut [&mut w], t.tau_alea, t.tau_epis, |_, _| {}).unwrap();
    let (mut b0, mut b1) = (mk(), mk());
    let (mut w0, mut w1) = (triage::worker::Worker::spawn(&opts).unwrap(), triage::worker::Worker::spawn(&opts).unwrap());
    let two = run_cell(&exp, &key, &mut [b0.as_mut(), b1.as_mut()], &mut [&mut w0, &mut w1], t.tau_alea, t.tau_epis, |_, _| {}).unwrap();
    assert!(one.steps_recorded > 0 && one.recovery_rate > 0.0);
    assert_eq!((one.episodes, one.successes, one.invalid, one.steps_recorded), (two.episodes, two.successes, two.invalid, two.steps_recorded));
    assert_eq!((one.alea_trigger_rate, one.epis_trigger_rate), (two.alea_trigger_rate, two.epis_trigger_rate));
    assert_eq!((one.recovery_rate, one.dampening_rate), (two.recovery_rate, two.dampening_rate));
    assert_eq!(one.hist2d, two.hist2d);
    assert_eq!(one.heights, two.heights);
    assert_eq!(one.moments, two.moments);
    assert_eq!(one.pearson_r.to_bits(), two.pearson_r.to_bits());
}

/// The library runs an experiment as the binary does (`evaluate::run_experiment`): its cells
/// equal those of `run_cell` on the same seeds, the reports are written, and the results
/// folder's lock goes with the run.
#[test]
fn the_library_runs_an_experiment() {
    let (_, b) = bundle();
    let root = std::env::temp_dir().join(format!("triage-lib-run-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let exp: Experiment =
        toml::from_str("name = 'lib'\nmethods = ['vanilla', 'decomposed']\nconditions = ['sensor']\nepisodes = 16\nenvs = 16\nsteps = 30\nseed = 3\n").unwrap();
    exp.validate().unwrap();
    let pol = triage::policy::load(&policy_path(), 36, 8).unwrap();
    let mut bes = vec![triage::make_backend(triage::BackendKind::Cpu, b.spec(&pol.mlp), exp.envs.unwrap(), &Default::default()).unwrap()];
    let mut w = triage::worker::Worker::spawn(&triage::worker::WorkerOptions::for_policy(&pol)).unwrap();
    let opts = triage::evaluate::RunOptions { results: root.clone(), resume: false, shard: None, machine: "test".into(), setup: None };
    let run = triage::evaluate::run_experiment(&exp, &b.manifest.thresholds, &mut bes, &mut [&mut w], &opts).unwrap();
    assert!(run.reported && run.cells == 2, "{run:?}");
    for f in ["summary.md", "cells.csv", "metrics.json"] {
        assert!(run.dir.join(f).exists(), "{f}");
    }
    assert!(!run.dir.join(".lock").exists(), "the lock outlived the run");
    let cells = triage::evaluate::load_cells(&run.dir, &exp);
    let direct = run_all(&exp);
    for (x, y) in cells.iter().zip(&direct) {
        // both through the cell files' JSON (serde_json's float parsing may differ from the
        // value in memory in the last bit)
        let y: triage::evaluate::Cell = serde_json::from_str(&serde_json::to_string(y).unwrap()).unwrap();
        let (x, y) = (strip(x), strip(&y));
        let differ: Vec<&String> = x.as_object().unwrap().keys().filter(|k| x[k.as_str()] != y[k.as_str()]).collect();
        assert!(differ.is_empty(), "{differ:?} differ");
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// The pids of `parent`'s child processes (Linux: from /proc).
fn children(parent: u32) -> Vec<u32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { continue };
        // the fields after the command name, which is in parentheses: state, then ppid
        let after = &stat[stat.rfind(')').map_or(0, |i| i + 1)..];
        if after.split_whitespace().nth(1).and_then(|p| p.parse::<u32>().ok()) == Some(parent) {
            out.push(pid);
        }
    }
    out
}

/// Faults in the middle of a cell, injected into `triage evaluate`: the worker killed (SIGKILL)
/// stops the run within seconds with an error naming the worker, its signal and its stderr,
/// and leaves the finished cell byte for byte; the host killed leaves no partial cell file
/// (and its lock file behind, which the next run takes over). After either, `--resume`
/// finishes the experiment with the numbers of an uninterrupted run.
#[test]
fn faults_mid_cell_lose_no_finished_cell_and_resume_gives_the_same_numbers() {
    use std::io::BufRead;
    let (bdir, _) = bundle();
    let (root, expf) =
        experiment_file("faults", "name = 'f'\nmethods = ['vanilla', 'decomposed']\nconditions = ['sensor']\nepisodes = 96\nenvs = 16\nsteps = 60\nseed = 8\n");
    let eval = |results: &Path, resume: bool| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_triage"));
        c.args(["evaluate", "--backend", "cpu", "--threads", "1", "--experiment"]).arg(&expf).arg("--bundle").arg(bdir).arg("--results").arg(results);
        if resume {
            c.arg("--resume");
        }
        c
    };
    let whole = root.join("whole");
    let out = eval(&whole, false).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let csv = |d: &Path| csv_without_timing(d, "f");

    for kill_host in [false, true] {
        let part = root.join(if kill_host { "host" } else { "worker" });
        let mut child = eval(&part, false).stderr(std::process::Stdio::piped()).spawn().unwrap();
        let mut lines = std::io::BufReader::new(child.stderr.take().unwrap()).lines();
        let mut log = String::new();
        // the first cell finished (and written, right after its line)
        for l in lines.by_ref() {
            let l = l.unwrap();
            log.push_str(&l);
            log.push('\n');
            if l.contains("cell 1/2") && l.contains("success") {
                break;
            }
        }
        let cells = part.join("f/cells");
        let first = cells.join("vanilla__sensor__a0.30.json");
        let t0 = std::time::Instant::now();
        while !first.exists() && t0.elapsed().as_secs() < 10 {
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        let first_bytes = std::fs::read(&first).unwrap_or_else(|e| panic!("{}: {e}; {log}", first.display()));
        let victim = if kill_host { child.id() } else { *children(child.id()).first().expect("the worker process") };
        assert!(std::process::Command::new("kill").args(["-9", &victim.to_string()]).status().unwrap().success());
        let t_kill = std::time::Instant::now();
        let status = child.wait().unwrap();
        let rest: Vec<String> = lines.map_while(|l| l.ok()).collect();
        log.push_str(&rest.join("\n"));
        assert!(!status.success(), "{log}");
        assert!(t_kill.elapsed().as_secs() < 20, "the run took {:?} to stop", t_kill.elapsed());
        if !kill_host {
            assert!(log.contains("worker") && log.contains("SIGKILL"), "the error names the worker and its signal: {log}");
            assert!(!part.join("f/.lock").exists(), "the lock outlived the run");
        }
        let files: Vec<String> = std::fs::read_dir(&cells).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().to_string()).collect();
        assert_eq!(files, vec!["vanilla__sensor__a0.30.json".to_string()], "only the finished cell, no partial one");
        assert_eq!(std::fs::read(&first).unwrap(), first_bytes, "the finished cell changed");
        let out = eval(&part, true).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{err}");
        assert!(err.contains("1 of 2 cells finished earlier, kept"), "{err}");
        assert_eq!(csv(&whole), csv(&part));
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// An experiment's cells run as one population (each environment with its cell's method,
/// alpha, condition, variant and episode; rounds that mix cells and split them) equal the cells
/// run one by one, a few environments at a time, to the bit: CPU backend, mujoco physics, every
/// method, sensor noise with a mass shift, a friction shift, occlusion with gravity, latency,
/// blur with an actuator gain, two alphas, and the hysteresis and floor variants.
#[test]
fn a_population_of_cells_equals_the_cells_run_one_by_one() {
    use triage::evaluate::run_cells;
    let (_, b) = bundle();
    let pol = triage::policy::load(&policy_path(), 36, 8).unwrap();
    let t = &b.manifest.thresholds;
    let seed: u32 = rand::random();
    let exp: Experiment = toml::from_str(&format!(
        "name = 'pop'\nmethods = ['vanilla', 'recovery_only', 'dampen_only', 'total_u', 'decomposed']\n\
         conditions = ['nominal', 'sensor0.5+mass3', 'friction0.5', 'occlusion0.3+gravity1.5', 'latency2', 'blur3+gain0.7']\nalphas = [0.3, 0.5]\nvariants = ['paper', 'hysteresis+floor']\n\
         dwell = 3\nrelease = 2\nepisodes = 10\nsteps = 30\nseed = {seed}\ntrajectories = 2\n"
    ))
    .unwrap();
    exp.validate().unwrap();
    let keys = exp.cells();
    assert_eq!(keys.len(), 84);
    let opts = triage::worker::WorkerOptions { threads: 1, ..triage::worker::WorkerOptions::for_policy(&pol) };
    let mut be = triage::make_backend(triage::BackendKind::Cpu, b.spec(&pol.mlp), 64, &Default::default()).unwrap();
    let mut w = triage::worker::Worker::spawn(&opts).unwrap();
    let alone: Vec<triage::evaluate::Cell> = keys
        .iter()
        .map(|k| {
            let e = Experiment { envs: Some(4), ..exp.clone() };
            run_cell(&e, k, &mut [be.as_mut()], &mut [&mut w], t.tau_alea, t.tau_epis, |_, _| {}).unwrap()
        })
        .collect();
    let mut pop: Vec<Option<triage::evaluate::Cell>> = vec![None; keys.len()];
    let mut order = vec![];
    run_cells(
        &exp,
        &keys,
        &mut [be.as_mut()],
        &mut [&mut w],
        t.tau_alea,
        t.tau_epis,
        64,
        |c, cell| {
            order.push(c);
            pop[c] = Some(cell);
            Ok(())
        },
        |_, _| {},
    )
    .unwrap();
    assert_eq!(order, (0..keys.len()).collect::<Vec<_>>(), "cells end in order");
    for (a, p) in alone.iter().zip(&pop) {
        assert_eq!(strip(a), strip(p.as_ref().unwrap()), "cell {:?} (seed {seed})", a.key);
    }
    // the cells are not one another's copies: the shifts, methods and alphas change them (some
    // coincide by design: Vanilla's cells at either alpha, Recovery-only's under a clean sensor)
    let distinct: std::collections::HashSet<String> = alone.iter().map(|c| format!("{}{:?}", c.per_episode, c.moments)).collect();
    assert!(distinct.len() > 40, "{} distinct cells of 84", distinct.len());
    assert!(alone.iter().any(|c| c.dampening_rate > 0.0 && c.dampening_rate < 1.0 && c.recovery_rate > 0.0));
}

/// The GPU backend whose device is destroyed (what a driver reset or a GPU taken away does)
/// before its `steps`-th control step.
struct LosesItsDevice {
    gpu: triage::gpu::GpuBackend,
    steps: usize,
}

impl triage::backend::Instrumented for LosesItsDevice {}

impl triage::ScoringBackend for LosesItsDevice {
    fn name(&self) -> String {
        self.gpu.name()
    }
    fn spec(&self) -> &triage::model::EngineSpec {
        self.gpu.spec()
    }
    fn capacity(&self) -> usize {
        self.gpu.capacity()
    }
    fn aleatoric(&mut self, obs: &[f32], alea: &mut [f32]) -> triage::Result<()> {
        self.gpu.aleatoric(obs, alea)
    }
    fn epistemic(&mut self, prev_obs: &[f32], prev_act: &[f32], obs: &[f32], epis: &mut [f32], pred: Option<&mut [f32]>) -> triage::Result<()> {
        self.gpu.epistemic(prev_obs, prev_act, obs, epis, pred)
    }
    fn policy(&mut self, obs: &[f32], actions: &mut [f32]) -> triage::Result<()> {
        self.gpu.policy(obs, actions)
    }
    fn step(&mut self, input: &triage::backend::StepInput<'_>, out: &mut triage::backend::StepOutput) -> triage::Result<()> {
        self.steps = self.steps.saturating_sub(1);
        if self.steps == 0 {
            self.gpu.destroy_device();
        }
        self.gpu.step(input, out)
    }
}

/// A GPU device lost in the middle of an experiment (destroyed through wgpu, on lavapipe in
/// CI): the run stops with an error that says the device was lost and suggests `--backend cpu`
/// and `--backend auto` (no panic, no hang); the cell finished before is kept, no partial cell
/// file is left; `--resume` on the CPU backend finishes the experiment and keeps that cell's
/// file byte for byte.
#[test]
fn a_lost_gpu_device_stops_the_run_with_the_fix_and_keeps_finished_cells() {
    let (_, b) = bundle();
    let pol = triage::policy::load(&policy_path(), 36, 8).unwrap();
    let exp: Experiment =
        toml::from_str("name = 'lost'\nmethods = ['vanilla', 'decomposed']\nconditions = ['sensor']\nepisodes = 8\nenvs = 8\nsteps = 20\nseed = 4\n").unwrap();
    exp.validate().unwrap();
    let Some(gpu) = common::gpu(b.spec(&pol.mlp), 8) else { return };
    let root = std::env::temp_dir().join(format!("triage-lost-device-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let mut w = triage::worker::Worker::spawn(&triage::worker::WorkerOptions::for_policy(&pol)).unwrap();
    let run = |bes: &mut Vec<Box<dyn triage::ScoringBackend>>, resume: bool, w: &mut triage::worker::Worker| {
        let opts = triage::evaluate::RunOptions { results: root.clone(), resume, shard: None, machine: "test".into(), setup: None };
        triage::evaluate::run_experiment(&exp, &b.manifest.thresholds, bes, &mut [w], &opts)
    };
    // 8 environments: the first cell's 8 episodes, then the second's; the device goes in its 6th step
    let mut lost: Vec<Box<dyn triage::ScoringBackend>> = vec![Box::new(LosesItsDevice { gpu, steps: exp.steps + 6 })];
    let t = std::time::Instant::now();
    let err = run(&mut lost, false, &mut w).expect_err("a lost device must stop the run").to_string();
    eprintln!("the lost device gave: {err}");
    assert!(t.elapsed().as_secs() < 120, "the run hung on the lost device");
    assert!(err.contains("device was lost") && err.contains("--backend cpu") && err.contains("--backend auto"), "{err}");
    let cdir = triage::evaluate::results_dir(&root, &exp).join("cells");
    let files = |d: &Path| {
        let mut v: Vec<String> = std::fs::read_dir(d).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        v.sort();
        v
    };
    let keys = exp.cells();
    assert_eq!(files(&cdir), vec![keys[0].file_name()], "only the finished cell, and no partial file");
    let kept = std::fs::read(cdir.join(keys[0].file_name())).unwrap();
    drop(lost);
    let mut cpu = vec![triage::make_backend(triage::BackendKind::Cpu, b.spec(&pol.mlp), 8, &Default::default()).unwrap()];
    let mut w = triage::worker::Worker::spawn(&triage::worker::WorkerOptions::for_policy(&pol)).unwrap();
    let done = run(&mut cpu, true, &mut w).unwrap();
    assert_eq!(done.cells, 2);
    assert_eq!(std::fs::read(cdir.join(keys[0].file_name())).unwrap(), kept, "the finished cell was rewritten");
    assert!(cdir.join(keys[1].file_name()).exists());
    let _ = std::fs::remove_dir_all(&root);
}
