//! `triage`: the command-line front end of the TRIAGE engine.

use anyhow::{bail, Context, Result};
use clap::Parser;
mod cli;
use cli::*;
use triage::bench::{self, Repeats};
use triage::gpu::GpuOptions;
use triage::worker::{PhysicsKind, Worker};
use triage::BackendKind;

/// Vanilla (alpha 0) or Dampen-only episodes of the policy on `backend` under `c`, with a
/// progress line and a result line on stderr; `run` is (episodes, envs, steps, seed).
fn policy_run(
    w: &mut Worker,
    b: &mut dyn triage::ScoringBackend,
    c: &triage::rollout::Condition,
    alpha: f32,
    run: (usize, usize, usize, u64),
    prefix: &str,
) -> Result<triage::rollout::Outcome> {
    let (episodes, envs, steps, seed) = run;
    let label = if alpha == 0.0 { c.name.clone() } else { format!("{}, dampened {alpha}", c.name) };
    let o = triage::rollout::run_policy(w, b, c, alpha, episodes, envs, steps, seed, |d, t| {
        triage::report::progress(&format!("  {prefix}{label}: {d}/{t} episodes"))
    })
    .with_context(|| format!("condition {label}"))?;
    triage::report::progress_done(&format!(
        "  {prefix}{label}: success {:.1}% [{:.1}, {:.1}] over {} episodes ({} invalid), {:.0} env-steps/s",
        100.0 * o.success_rate,
        100.0 * o.ci95.0,
        100.0 * o.ci95.1,
        o.episodes,
        o.invalid,
        o.env_steps_per_s
    ));
    Ok(o)
}

/// The task's policy (36 observations, 8 actions) at `path`.
fn load_policy(path: &std::path::Path) -> Result<triage::policy::Policy> {
    triage::policy::load(path, 36, 8).with_context(|| format!("loading the policy {}", path.display()))
}

/// The policy at `policy` and the calibration bundle at `bundle` made with it (its sha256 checked).
fn load_calibrated(policy: &std::path::Path, bundle: &std::path::Path) -> Result<(triage::policy::Policy, triage::calibration::Bundle)> {
    let pol = load_policy(policy)?;
    let b = triage::calibration::load_bundle(bundle, 36, 8, Some(&pol.sha256))
        .with_context(|| format!("loading {} (run `triage calibrate` first)", bundle.display()))?;
    Ok((pol, b))
}

/// Prints to stdout; a closed pipe (e.g. `| head`) ends the output quietly instead of panicking.
fn emit(text: &str) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{text}").and_then(|_| out.flush());
}

/// Prints a table and writes it, and the rows as JSON, where asked.
fn report<T: serde::Serialize>(rows: &T, table: &str, out: OutputArgs) -> Result<()> {
    emit(table);
    if let Some(p) = out.json {
        std::fs::write(&p, serde_json::to_string_pretty(rows)?).with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(p) = out.markdown {
        std::fs::write(&p, table).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// Reports the rows a loop measured (`run`: how the loop ended). Where it stopped on an error
/// after some rows, those rows are printed and written as usual, the table saying where the loop
/// stopped, and the error is returned with where they went: nothing measured is lost.
fn report_rows<R: serde::Serialize>(rows: &[R], table: impl Fn(&[R]) -> String, out: OutputArgs, run: Result<()>) -> Result<()> {
    let e = match run {
        Ok(()) => return report(&rows, &table(rows), out),
        Err(e) if rows.is_empty() => return Err(e),
        Err(e) => e,
    };
    let written: Vec<String> = [&out.json, &out.markdown].into_iter().flatten().map(|p| p.display().to_string()).collect();
    let done = format!("{} row{}", rows.len(), if rows.len() == 1 { "" } else { "s" });
    let t = format!("{}\nStopped early, after {done}: {e:#}\n", table(rows));
    report(&rows, &t, out).context("writing the rows measured before the error")?;
    let at = if written.is_empty() {
        "printed above (add --json PATH to keep them)".to_string()
    } else {
        format!("printed and written to {}", written.join(" and "))
    };
    Err(e.context(format!("stopped after {done}, {at}")))
}

/// The Markdown table of `rollout`'s conditions.
fn rollout_table(rows: &[triage::rollout::Outcome]) -> String {
    let mut table = String::from(
        "| condition | alpha | episodes | success % | 95% Wilson interval | invalid | env-steps/s | wall s |\n|---|---:|---:|---:|---|---:|---:|---:|\n",
    );
    for o in rows {
        table.push_str(&format!(
            "| {} | {} | {} | {:.1} | [{:.1}, {:.1}] | {} | {:.0} | {:.1} |\n",
            o.condition,
            o.alpha,
            o.episodes,
            100.0 * o.success_rate,
            100.0 * o.ci95.0,
            100.0 * o.ci95.1,
            o.invalid,
            o.env_steps_per_s,
            o.wall_s
        ));
    }
    table
}

fn main() {
    if let Err(e) = run() {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Adapters => {
            let list = triage::gpu::list_adapters();
            if list.is_empty() {
                emit(&format!("no adapters found (WGPU_BACKEND={})", std::env::var("WGPU_BACKEND").unwrap_or_else(|_| "unset".into())));
            }
            for a in &list {
                emit(&format!("{a}{}", if a.software { "  [software]" } else { "" }));
            }
            let gpus = triage::gpu::gpu_devices_from(&list);
            if !gpus.is_empty() {
                emit("GPUs for --gpus (index: name, PCI bus id, CUDA index under CUDA_DEVICE_ORDER=PCI_BUS_ID):");
                for (i, g) in gpus.iter().enumerate() {
                    emit(&format!("  {i}: {}, {}, CUDA {}", g.name, g.pci_bus_id, g.cuda_index.map(|c| c.to_string()).unwrap_or_else(|| "-".into())));
                }
            }
            Ok(())
        }
        Cmd::Bench(BenchCmd::Kernels {
            sizes,
            backends,
            warmup,
            settle_s,
            settle_max_s,
            min_reps,
            budget_s,
            seed,
            bundle,
            policy,
            dispatches_json,
            out,
            gpu,
        }) => {
            if sizes.is_empty() || sizes.contains(&0) {
                bail!("--sizes needs positive batch sizes");
            }
            for (flag, v) in [("--budget-s", budget_s), ("--settle-s", settle_s), ("--settle-max-s", settle_max_s)] {
                if !(v.is_finite() && (0.0..=86400.0).contains(&v)) {
                    bail!("{flag} must be a number of seconds from 0 to 86400, not {v}");
                }
            }
            let rep = Repeats { warmup, min_reps: min_reps.max(1), max_reps: 200, budget: std::time::Duration::from_secs_f64(budget_s) };
            let cap = *sizes.iter().max().unwrap();
            let spec = match &bundle {
                None => bench::default_spec(seed),
                Some(dir) => {
                    let (pol, b) = load_calibrated(&policy, dir).context("--bundle (leave it out for random weights of the default shapes)")?;
                    eprintln!("bench: the models of {}: {} reliable dims of {} active", dir.display(), b.manifest.reliable.len(), b.obs_model.dim());
                    b.spec(&pol.mlp)
                }
            };
            let need = cap as u64 * bench::kernels_host_bytes_per_row(&spec) as u64;
            if let Some(avail) = bench::available_memory_bytes().filter(|&a| need > a) {
                let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
                bail!(
                    "--sizes: {cap} rows need at least {:.1} GiB of host memory for the benchmark's buffers, and {:.1} GiB is available; use smaller sizes",
                    gib(need),
                    gib(avail)
                );
            }
            let opts = gpu.options();
            let mut kinds = Vec::new();
            for b in backends {
                match b {
                    BackendKind::Auto => {
                        kinds.push(BackendKind::Cpu);
                        let any = GpuOptions { allow_software: true, ..opts.clone() };
                        match triage::gpu::select_adapter(&any) {
                            Ok(a) => {
                                eprintln!("bench: GPU adapter present: {}", a.get_info().name);
                                kinds.push(BackendKind::Gpu)
                            }
                            Err(e) => eprintln!("bench: no GPU backend ({e})"),
                        }
                    }
                    k => kinds.push(k),
                }
            }
            kinds.dedup();
            let mut rows = Vec::new();
            let mut dispatches = Vec::new();
            let run = (|| -> Result<()> {
                for kind in kinds {
                    let spec = spec.clone();
                    let o = if kind == BackendKind::Gpu && opts.adapter.is_none() { GpuOptions { allow_software: true, ..opts.clone() } } else { opts.clone() };
                    let mut backend = triage::make_backend(kind, spec, cap, &o).with_context(|| format!("creating the {kind:?} backend"))?;
                    eprintln!("bench: {}", backend.name());
                    if settle_s > 0.0 {
                        let secs = |s: f64| std::time::Duration::from_secs_f64(s);
                        let s = bench::settle(backend.as_mut(), cap, seed, secs(settle_s), secs(settle_max_s.max(settle_s)))
                            .context("settling before the first cell")?;
                        eprintln!(
                            "bench: settled with {} steps of {cap} rows in {:.1} s: median step {:.1} us in the first window, {:.1} us in the last",
                            s.steps, s.seconds, s.first_us, s.last_us
                        );
                    }
                    for &n in &sizes {
                        let r = bench::bench_backend_at(backend.as_mut(), n, rep, seed).with_context(|| format!("N = {n}"))?;
                        for x in &r.rows {
                            eprintln!("  N={:>6} {:<20} {:>12.1} us  {:>8.1} GFLOP/s", x.n, x.pass, x.median_us, x.gflops);
                        }
                        rows.extend(r.rows);
                        dispatches.extend(r.dispatches);
                    }
                }
                Ok(())
            })();
            if gpu.profile && dispatches.is_empty() && run.is_ok() {
                eprintln!("bench: --profile gave no per-dispatch times (no GPU backend ran, or its adapter has no timestamps)");
            }
            // a failing write of the dispatches is reported beside the run's (or the rows') own
            // error, never in place of it; the kernel rows are still printed and written, and a
            // run that finished is not reported as stopped early
            let write_error = dispatches_json.filter(|_| run.is_ok() || !dispatches.is_empty()).and_then(|p| {
                serde_json::to_string_pretty(&dispatches)
                    .map_err(anyhow::Error::from)
                    .and_then(|s| std::fs::write(&p, s).map_err(anyhow::Error::from))
                    .with_context(|| format!("writing the per-dispatch times to {}", p.display()))
                    .err()
            });
            let table = |rows: &[bench::KernelRow]| {
                let mut table = bench::kernel_table(rows);
                if !dispatches.is_empty() {
                    table.push_str(&bench::dispatch_table(&dispatches, "step in the loop"));
                }
                table
            };
            match (write_error, report_rows(&rows, table, out, run)) {
                // the run or the rows' writes failed too: the dispatches' error is shown, that one returned
                (Some(w), Err(e)) => {
                    eprintln!("bench: {w:#}");
                    Err(e)
                }
                (Some(w), Ok(())) => Err(w.context("the kernel rows were printed and written as asked")),
                (None, reported) => reported,
            }
        }
        Cmd::Calibrate {
            policy,
            out,
            transitions,
            envs,
            steps,
            seed,
            m_a,
            m_e,
            runtime_steps,
            members,
            hidden,
            activation,
            epochs,
            batch,
            lr,
            patience,
            no_augmentation,
            interventions,
            backend,
            worker,
            gpu,
        } => {
            if transitions == 0 || envs == 0 || steps == 0 || runtime_steps < 2 || members == 0 {
                bail!("--transitions, --envs, --steps, --members must be positive and --runtime-steps at least 2");
            }
            triage::model::Activation::parse(&activation)?;
            let pol = load_policy(&policy)?;
            let cfg = triage::calibration::CalibrationConfig {
                transitions,
                envs,
                steps,
                seed,
                m_a,
                m_e,
                runtime_steps,
                heldout_fraction: 0.1,
                val_fraction: 0.05,
                ensemble: triage::epistemic::EnsembleTraining {
                    members,
                    hidden,
                    activation,
                    epochs,
                    batch,
                    lr,
                    patience,
                    seed,
                    augmentation: !no_augmentation,
                },
                interventions,
            };
            let mut w = Worker::spawn(&worker.options(PhysicsKind::Mujoco, pol.action_mode())).context("starting the worker")?;
            let python = triage::worker::resolve_python(worker.python.as_deref())?;
            let opts = gpu.options();
            let mut mk = |spec: triage::model::EngineSpec, cap: usize| triage::make_backend(backend, spec, cap, &opts);
            let b = triage::calibration::calibrate(&cfg, &pol, &mut w, &python, &mut mk, &out).context("calibration")?;
            w.close().context("closing the worker")?;
            emit(&triage::calibration::describe(&out, &b));
            Ok(())
        }
        Cmd::Merge { experiment, from, results, machine } => {
            let exp = triage::evaluate::Experiment::load(&experiment)?;
            let cells = triage::evaluate::merge_shards(&exp, &from, &results)?;
            let dir = triage::evaluate::results_dir(&results, &exp);
            triage::report::write_all(&dir, &exp, &cells, &format!("{machine} (merged from {} shard results)", from.len()))?;
            eprintln!("merge: {} cells into {}", cells.len(), dir.display());
            emit(&std::fs::read_to_string(dir.join("summary.md"))?);
            Ok(())
        }
        Cmd::Evaluate { experiment, bundle, policy, results, resume, shard, episodes, envs, steps, machine, backend, physics, place, worker, gpu } => {
            let mut exp = triage::evaluate::Experiment::load(&experiment)?;
            if let Some(e) = episodes {
                exp.episodes = e;
            }
            if let Some(e) = envs {
                exp.envs = Some(e);
            }
            if let Some(e) = steps {
                exp.steps = e;
            }
            exp.validate()?;
            let places = place.placements()?;
            let to_run = triage::evaluate::cells_to_run(&exp, &results, resume, shard).len();
            let population = triage::evaluate::population(&exp, to_run, places.len());
            let setup = std::time::Instant::now();
            let pol = load_policy(&policy)?;
            let wopts = worker.options(physics, pol.action_mode());
            let aware = exp.calibration == "aware";
            let bundle = bundle.unwrap_or_else(|| if aware { triage::calibration::aware_bundle_dir() } else { triage::calibration::default_bundle_dir() });
            let b = triage::calibration::ensure_bundle(&bundle, &pol, aware, backend, &gpu.options(), &wopts)
                .with_context(|| format!("the bundle {}", bundle.display()))?;
            let bundle_s = setup.elapsed().as_secs_f64();
            let (mut bes, mut ws) = triage::placement::spawn_groups(&places, backend, &b.spec(&pol.mlp), population, &gpu.options(), &wopts)
                .context("creating the groups' backends and workers")?;
            for w in &ws {
                triage::calibration::check_task_model(&bundle, &b.manifest, triage::worker::Physics::info(w))?;
            }
            let total_s = setup.elapsed().as_secs_f64();
            let workers: Vec<_> = ws.iter().map(|w| w.startup()).collect();
            let workers_s: f64 = workers.iter().map(|w| w["total_s"]).sum();
            // the backends are what the groups' set-up spent outside the workers' starts
            let backends_s = (total_s - bundle_s - workers_s).max(0.0);
            let stages = serde_json::json!({
                "total_s": total_s,
                "bundle_s": bundle_s,
                "scoring_backends_s": backends_s,
                "workers": workers,
            });
            let parts = |m: &std::collections::BTreeMap<String, f64>| {
                m.iter()
                    .filter(|(k, _)| *k != "total_s")
                    .map(|(k, v)| format!("{} {v:.1} s", k.trim_end_matches("_s").replace('_', " ")))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            eprintln!(
                "evaluate: {} physics; ready in {total_s:.1} s: the bundle {bundle_s:.1} s, {} scoring backend(s) {backends_s:.1} s, {} worker(s) {workers_s:.1} s ({})",
                physics.as_str(),
                bes.len(),
                ws.len(),
                workers.iter().map(parts).collect::<Vec<_>>().join("; ")
            );
            let setup = Some(triage::evaluate::Setup { began: setup, stages });
            let opts = triage::evaluate::RunOptions { results, resume, shard, machine, setup };
            let mut wrefs: Vec<&mut dyn triage::worker::Physics> = ws.iter_mut().map(|w| w as &mut dyn triage::worker::Physics).collect();
            let run = triage::evaluate::run_experiment(&exp, &b.manifest.thresholds, &mut bes, &mut wrefs, &opts)?;
            drop(wrefs);
            let closing = std::time::Instant::now();
            for w in ws {
                w.close().context("closing a worker")?;
            }
            eprintln!("evaluate: worker(s) closed in {:.1} s", closing.elapsed().as_secs_f64());
            if let Some((i, n)) = shard {
                eprintln!(
                    "evaluate: shard {i}/{n} wrote {} cells to {} in {:.0} s; combine the shards with `triage merge`",
                    run.cells,
                    run.dir.join("cells").display(),
                    run.wall_s
                );
                return Ok(());
            }
            eprintln!("evaluate: {} cells in {:.0} s; wrote {}", run.cells, run.wall_s, run.dir.display());
            emit(&std::fs::read_to_string(run.dir.join("summary.md"))?);
            Ok(())
        }
        Cmd::Inspect { dir } => {
            let b = triage::calibration::load_bundle(&dir, 36, 8, None).with_context(|| format!("loading {}", dir.display()))?;
            emit(&triage::calibration::describe(&dir, &b));
            Ok(())
        }
        Cmd::Score { bundle, input, backend, out, batch, gpu } => {
            let b = triage::calibration::load_bundle(&bundle, 36, 8, None).with_context(|| format!("loading {}", bundle.display()))?;
            let data = triage::calibration::CalData::load(&input, 36, 8).with_context(|| format!("reading {}", input.display()))?;
            let n = data.len(36);
            if data.obs.iter().chain(&data.act).chain(&data.next_obs).any(|v| !v.is_finite()) {
                bail!("{} contains NaN or infinite values; remove those rows first", input.display());
            }
            let probe = triage::model::Mlp::random(
                &[36, 1, 8],
                triage::model::Activation::Identity,
                triage::model::Activation::Identity,
                &mut <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0),
            );
            let mut be = triage::make_backend(backend, b.spec(&probe), batch.max(1).min(n.max(1)), &gpu.options())?;
            eprintln!("score: {n} transitions on {}", be.name());
            let (alea, epis) = triage::calibration::score(be.as_mut(), &data)?;
            let mut t = std::collections::BTreeMap::new();
            t.insert("alea".to_string(), (alea, vec![n]));
            t.insert("epis".to_string(), (epis, vec![n]));
            triage::tensors::write_f32(&out, &t).with_context(|| format!("writing {}", out.display()))?;
            eprintln!("score: wrote {}", out.display());
            Ok(())
        }
        Cmd::Robustness { experiment, results, episodes, envs, machine, backend, physics, worker, gpu } => {
            let mut exp = triage::robustness::RobustnessExperiment::load(&experiment)?;
            exp.episodes = episodes.unwrap_or(exp.episodes);
            exp.envs = envs.unwrap_or(exp.envs);
            exp.validate().with_context(|| format!("{} with the overrides", experiment.display()))?;
            let runs = exp.runs()?;
            let dir = results.join(&exp.name);
            let command = format!("triage robustness --experiment {} --physics {} --episodes {}", experiment.display(), physics.as_str(), exp.episodes);
            let mut rows = Vec::new();
            for entry in &exp.policies {
                let pol = load_policy(&entry.path)?;
                let spec = triage::model::EngineSpec::policy_only(pol.mlp.clone());
                let mut b = triage::make_backend(backend, spec, exp.envs, &gpu.options()).context("creating the scoring backend")?;
                eprintln!(
                    "robustness: {} ({}, {} mode, sha256 {}), backend {}",
                    entry.label,
                    entry.path.display(),
                    pol.action_mode().as_str(),
                    &pol.sha256[..12],
                    b.name()
                );
                let mut w = Worker::spawn(&worker.options(physics, pol.action_mode())).context("starting the worker")?;
                let mut outcomes = Vec::new();
                for (i, (c, alpha)) in runs.iter().enumerate() {
                    let o = policy_run(&mut w, b.as_mut(), c, *alpha, (exp.episodes, exp.envs, exp.steps, exp.seed), &format!("[{}/{}] ", i + 1, runs.len()))
                        .with_context(|| entry.label.clone())?;
                    outcomes.push((c.clone(), *alpha, o));
                }
                w.close().context("closing the worker")?;
                rows.extend(triage::robustness::measured(&exp, &entry.label, &outcomes));
                // what is measured so far stays written, should a later policy fail
                triage::robustness::write_all(&dir, &exp, &rows, &machine, &command).with_context(|| format!("writing {}", dir.display()))?;
            }
            emit(&triage::robustness::summary(&exp, &rows, &machine, &command));
            eprintln!("robustness: wrote {}", dir.display());
            Ok(())
        }
        Cmd::Rollout { policy, conditions, alphas, episodes, envs, steps, seed, backend, physics, worker, gpu, out } => {
            let conds = conditions.iter().map(|c| triage::rollout::Condition::parse(c)).collect::<Result<Vec<_>, _>>()?;
            let pol = load_policy(&policy)?;
            let spec = triage::model::EngineSpec::policy_only(pol.mlp.clone());
            let mut b = triage::make_backend(backend, spec, envs, &gpu.options()).context("creating the scoring backend")?;
            eprintln!("rollout: policy {} (sha256 {}), backend {}", policy.display(), &pol.sha256[..12], b.name());
            let mut w = Worker::spawn(&worker.options(physics, pol.action_mode())).context("starting the worker")?;
            let mut rows = Vec::new();
            let run = (|| -> Result<()> {
                for c in &conds {
                    for &alpha in &alphas {
                        rows.push(policy_run(&mut w, b.as_mut(), c, alpha, (episodes, envs, steps, seed), "")?);
                    }
                }
                w.close().context("closing the worker")
            })();
            report_rows(&rows, rollout_table, out, run)
        }
        Cmd::Bench(BenchCmd::Pipeline { sizes, steps, bundle, policy, backend, physics, seed, draw_ahead, place, worker, gpu, out }) => {
            if sizes.is_empty() || sizes.contains(&0) || steps < 2 {
                bail!("--sizes needs positive batch sizes and --steps at least 2");
            }
            let places = place.placements()?;
            let (pol, b) = load_calibrated(&policy, &bundle)?;
            let t = &b.manifest.thresholds;
            let cap = sizes.iter().max().unwrap().div_ceil(places.len());
            let (mut bes, mut ws) =
                triage::placement::spawn_groups(&places, backend, &b.spec(&pol.mlp), cap, &gpu.options(), &worker.options(physics, pol.action_mode()))
                    .context("creating the groups' backends and workers")?;
            eprintln!("bench pipeline: {} group(s) of {} with {} workers", places.len(), bes[0].name(), physics.as_str());
            for p in places.iter().filter(|p| p.pci_bus_id.is_some()) {
                eprintln!("  group on {}", p.label);
            }
            let mut rows = Vec::new();
            let run = (|| -> Result<()> {
                for &n in &sizes {
                    let mut wr: Vec<&mut dyn triage::worker::Physics> = ws.iter_mut().map(|w| w as &mut dyn triage::worker::Physics).collect();
                    // an untimed short run first (MJX compiles per batch size)
                    bench::bench_pipeline_at(&mut wr, &mut bes, t.tau_alea, t.tau_epis, n, 2, seed, draw_ahead)
                        .with_context(|| format!("N = {n} (warm-up)"))?;
                    let mut r =
                        bench::bench_pipeline_at(&mut wr, &mut bes, t.tau_alea, t.tau_epis, n, steps, seed, draw_ahead).with_context(|| format!("N = {n}"))?;
                    r.placements = places.iter().map(|p| p.label.clone()).collect();
                    r.transport = ws[0].transport().as_str().to_string();
                    eprintln!("  N={:>6} {:>9.0} env-steps/s, {:.0} without resets (physics {:.2} ms, transfer {:.2} ms, sensor {:.2} ms (+{:.2} ahead), scoring+policy {:.2} ms per step)", n, r.env_steps_per_s, r.stepping_env_steps_per_s, r.physics_ms, r.transfer_ms, r.sensor_ms, r.sensor_ahead_ms, r.scoring_policy_ms);
                    rows.push(r);
                }
                for w in ws.drain(..) {
                    w.close().context("closing a worker")?;
                }
                Ok(())
            })();
            report_rows(&rows, bench::pipeline_table, out, run)
        }
        Cmd::Bench(BenchCmd::Memory { sizes_mib, probes, per_submission, warmup, min_reps, budget_s, pick, checked_shaders, out }) => {
            if sizes_mib.is_empty() || sizes_mib.contains(&0) {
                bail!("--sizes-mib needs positive sizes");
            }
            if probes.is_empty() || per_submission == 0 {
                bail!("--probes needs at least one probe and --per-submission at least 1");
            }
            if !(budget_s.is_finite() && (0.0..=86400.0).contains(&budget_s)) {
                bail!("--budget-s must be a number of seconds from 0 to 86400, not {budget_s}");
            }
            let rep = Repeats { warmup, min_reps: min_reps.max(1), max_reps: 200, budget: std::time::Duration::from_secs_f64(budget_s) };
            let opts = GpuOptions { adapter: pick.adapter, allow_software: pick.allow_software, checked_shaders, ..Default::default() };
            let rows = triage::bandwidth::bench_memory(&opts, &sizes_mib, &probes, rep, per_submission).context("bench memory")?;
            report(&rows, &triage::bandwidth::bandwidth_table(&rows), out)
        }
        Cmd::Bench(BenchCmd::Physics { physics, sizes, steps, warmup_steps, seed, worker, out }) => {
            if sizes.is_empty() || sizes.contains(&0) || steps == 0 {
                bail!("--sizes needs positive batch sizes and --steps a positive count");
            }
            let mut rows = Vec::new();
            let run = (|| -> Result<()> {
                for kind in physics {
                    let mut w = Worker::spawn(&worker.options(kind, Default::default())).with_context(|| format!("starting the {} worker", kind.as_str()))?;
                    eprintln!("bench physics: worker {} ({} threads)", kind.as_str(), triage::worker::Physics::info(&w).threads);
                    for &n in &sizes {
                        let r = bench::bench_physics_at(&mut w, n, steps, warmup_steps, seed).with_context(|| format!("{} at N = {n}", kind.as_str()))?;
                        eprintln!("  N={:>6} {:>10.0} env-steps/s (warm-up {:.1} s, {} invalid)", n, r.env_steps_per_s, r.warmup_s, r.invalid_envs);
                        rows.push(r);
                    }
                    w.close().context("closing the worker")?;
                }
                Ok(())
            })();
            report_rows(&rows, bench::physics_table, out, run)
        }
        Cmd::Bench(BenchCmd::Fuzz { cases, seed, experiment, bundle, safetensors, out }) => {
            let read = |p: &std::path::Path| std::fs::read(p).with_context(|| format!("reading {}", p.display()));
            let copy = std::env::temp_dir().join(format!("triage-fuzz-bundle-{}", std::process::id()));
            std::fs::create_dir_all(&copy).with_context(|| format!("creating {}", copy.display()))?;
            for f in ["manifest.json", "aleatoric.safetensors", "ensemble.safetensors"] {
                std::fs::copy(bundle.join(f), copy.join(f)).with_context(|| format!("copying {} (a bundle: `triage calibrate`)", bundle.join(f).display()))?;
            }
            let rows = vec![
                triage::fuzz::run("experiment file", &read(&experiment)?, cases, seed, triage::fuzz::experiment),
                triage::fuzz::run("bundle manifest", &read(&bundle.join("manifest.json"))?, cases, seed, |b| triage::fuzz::manifest(&copy, b)),
                triage::fuzz::run("safetensors", &read(&safetensors)?, cases, seed, triage::fuzz::safetensors),
            ];
            let _ = std::fs::remove_dir_all(&copy);
            let panics: usize = rows.iter().map(|r| r.panics.len()).sum();
            let mut table = String::from("| parser | cases | accepted | refused | panics | cases/s |\n|---|---:|---:|---:|---:|---:|\n");
            for r in &rows {
                table.push_str(&format!(
                    "| {} | {} | {} | {} | {} | {:.0} |\n",
                    r.parser,
                    r.cases,
                    r.accepted,
                    r.refused,
                    r.panics.len(),
                    r.cases as f64 / r.seconds.max(1e-9)
                ));
            }
            report(&rows, &table, out)?;
            if panics > 0 {
                bail!("{panics} cases panicked (listed in the JSON with --json)");
            }
            Ok(())
        }
    }
}
