//! The real worker on the `mujoco` backend, through the binary protocol.

use triage::worker::{encode_frame, Physics, PhysicsKind, Worker, WorkerOptions, STEP};

/// Episodes 0..n, as a run's first batch.
fn episodes(n: usize) -> Vec<u64> {
    (0..n as u64).collect()
}

/// Per environment, these mass and friction scales, the rest nominal.
fn params(mass: &[f32], friction: &[f32]) -> Vec<triage::perturb::EnvParams> {
    mass.iter().zip(friction).map(|(&mass, &friction)| triage::perturb::EnvParams { mass, friction, ..Default::default() }).collect()
}

fn spawn() -> Worker {
    Worker::spawn(&WorkerOptions { physics: PhysicsKind::Mujoco, threads: 2, ..Default::default() }).expect("worker starts")
}

fn episode(w: &mut Worker, seed: u64, n: usize, steps: usize) -> Vec<Vec<f32>> {
    let ones = vec![1.0f32; n];
    let o = w.reset(seed, &episodes(ones.len()), &params(&ones, &ones)).unwrap();
    let mut all = vec![o.obs];
    for t in 0..steps {
        // A deterministic moving-arm action sequence.
        let a: Vec<f32> = (0..n * 8).map(|i| (((i * 7 + t * 13) % 17) as f32 / 8.0 - 1.0) * 0.8).collect();
        let o = w.step(&a).unwrap();
        assert_eq!(o.step as usize, t + 1);
        all.push(o.obs);
    }
    all
}

#[test]
fn sixteen_envs_sixty_steps_sane_and_reproducible() {
    let mut w = spawn();
    let h = w.info().clone();
    assert_eq!((h.obs_dim, h.act_dim, h.substeps, h.episode_steps), (36, 8, 4, 250));
    assert_eq!(h.layout.iter().map(|l| l.width).sum::<usize>(), 36);
    let a = episode(&mut w, 42, 16, 60);
    for (t, obs) in a.iter().enumerate() {
        assert_eq!(obs.len(), 16 * 36);
        assert!(obs.iter().all(|v| v.is_finite() && v.abs() < 100.0), "step {t}");
    }
    let last = &a[60];
    // the arm moved, the cube is near the table, the target is in range
    assert!(last.chunks(36).any(|r| r[..7].iter().any(|v| v.abs() > 0.05)));
    for r in last.chunks(36) {
        assert!(r[20] > -0.01 && r[20] < 1.0, "cube height {}", r[20]);
        assert!((0.4..=0.6).contains(&r[21]) && (0.25..=0.5).contains(&r[23]));
        assert_eq!(&r[24..28], &[1.0, 0.0, 0.0, 0.0]);
    }
    let b = episode(&mut w, 42, 16, 60);
    assert_eq!(a, b, "same seed, same actions: identical observations");
    let c = episode(&mut w, 43, 16, 3);
    assert_ne!(a[0], c[0], "another seed: other resets");
    assert_eq!(w.invalid_count(), 0);
    w.close().unwrap();
}

#[test]
fn malformed_and_truncated_frames_are_errors() {
    let mut w = spawn();
    let ones = vec![1.0f32; 4];
    w.reset(1, &episodes(ones.len()), &params(&ones, &ones)).unwrap();
    // a STEP whose payload is too short: the worker answers with an error frame and goes on
    w.send_raw(&encode_frame(STEP, &[4, 0, 0, 0, 1, 2])).unwrap();
    let msg = w.recv_reply().unwrap_err().to_string();
    assert!(msg.contains("STEP for 4 environments needs"), "{msg}");
    // an unknown frame kind
    w.send_raw(&encode_frame(0x7E, &[])).unwrap();
    let msg = w.recv_reply().unwrap_err().to_string();
    assert!(msg.contains("unknown frame kind"), "{msg}");
    // the worker is still in step with the host
    assert_eq!(w.step(&[0.0; 32]).unwrap().step, 1);
    // wrong number of actions is refused on the host side
    assert!(w.step(&[0.0; 31]).is_err());
    // a truncated frame: the header promises 41 bytes, 20 arrive, then the input closes
    let mut f = encode_frame(STEP, &[0u8; 40]);
    f.truncate(20);
    w.send_raw(&f).unwrap();
    w.close_input();
    let msg = w.recv_reply().unwrap_err().to_string();
    assert!(msg.contains("truncated frame"), "{msg}");
    // and then it is gone: the next request is an error, not a hang or a panic
    let msg = w.step(&[0.0; 32]).unwrap_err().to_string();
    assert!(msg.contains("died"), "{msg}");
}

#[test]
fn killed_worker_gives_an_error_quoting_its_stderr() {
    let mut w = spawn();
    let ones = vec![1.0f32; 8];
    w.reset(3, &episodes(ones.len()), &params(&ones, &ones)).unwrap();
    w.step(&[0.1; 64]).unwrap();
    let pid = w.pid();
    std::process::Command::new("kill").arg("-9").arg(pid.to_string()).status().unwrap();
    std::thread::sleep(std::time::Duration::from_millis(200));
    let err = w.step(&[0.1; 64]).unwrap_err().to_string();
    assert!(err.contains("died"), "{err}");
    assert!(err.contains("triage_worker: ready"), "the error quotes the end of stderr: {err}");
}

#[test]
fn non_finite_action_marks_only_that_environment_invalid() {
    let mut w = spawn();
    let ones = vec![1.0f32; 4];
    w.reset(9, &episodes(ones.len()), &params(&ones, &ones)).unwrap();
    let mut a = vec![0.2f32; 32];
    a[8 * 2 + 3] = f32::NAN;
    let o = w.step(&a).unwrap();
    assert_eq!(o.valid, vec![true, true, false, true]);
    assert!(o.obs.iter().all(|v| v.is_finite()), "no NaN is passed on");
    assert!(o.obs[2 * 36..3 * 36].iter().all(|v| *v == 0.0));
    let o = w.step(&[0.2f32; 32]).unwrap();
    assert_eq!(o.valid, vec![true, true, false, true], "invalid for the rest of the episode");
    assert_eq!(w.invalid_count(), 1);
    let o = w.reset(9, &episodes(ones.len()), &params(&ones, &ones)).unwrap();
    assert!(o.valid.iter().all(|v| *v));
}

#[test]
fn shm_and_pipe_transports_give_the_same_episodes() {
    use triage::worker::Transport;
    let mk = |transport| Worker::spawn(&WorkerOptions { physics: PhysicsKind::Mujoco, threads: 2, transport, ..Default::default() }).unwrap();
    let (mut p, mut s) = (mk(Transport::Pipe), mk(Transport::Shm));
    assert_eq!((p.transport(), s.transport()), (Transport::Pipe, Transport::Shm));
    assert_eq!(s.info().transport, Transport::Shm, "the worker says it serves shm");
    // a small batch, then a larger one (the shared file grows and both sides map it again),
    // then a smaller one
    for (seed, n) in [(3u64, 8usize), (4, 40), (5, 5)] {
        let (a, b) = (episode(&mut p, seed, n, 12), episode(&mut s, seed, n, 12));
        assert!(a[12] != a[1], "the episode moved");
        assert_eq!(a, b, "seed {seed}, n {n}");
    }
    // success flags and heights cross too
    let ones = vec![1.0f32; 6];
    let (op, os) = (p.reset(9, &episodes(ones.len()), &params(&ones, &ones)).unwrap(), s.reset(9, &episodes(ones.len()), &params(&ones, &ones)).unwrap());
    assert_eq!((op.height, op.success), (os.height, os.success));
    let path = s.shared_path().expect("shm worker has a file").to_path_buf();
    assert!(path.exists());
    p.close().unwrap();
    s.close().unwrap();
    assert!(!path.exists(), "the shared file {} outlived its worker", path.display());
    // a file left by a host that was killed (its pid gone) is removed by the next host
    // (in the earlier naming, and in this one with this process's pid namespace); one from
    // another pid namespace is left alone, its pid meaning nothing here
    let ns = std::fs::read_link("/proc/self/ns/pid").ok().and_then(|l| l.to_str().map(|s| s.trim_start_matches("pid:[").trim_end_matches(']').to_string()));
    let dir = triage::worker::shared_dir();
    let stale = dir.join("triage-999999999-0.f32");
    let stale_ns = dir.join(format!("triage-ns{}-999999999-0.f32", ns.as_deref().unwrap_or("0")));
    let foreign = dir.join("triage-ns1-999999999-0.f32");
    for f in [&stale, &stale_ns, &foreign] {
        std::fs::write(f, [0u8; 16]).unwrap();
    }
    // a worker dropped without close (an error path) removes its own file too
    let w = mk(Transport::Shm);
    let path = w.shared_path().unwrap().to_path_buf();
    drop(w);
    assert!(!path.exists());
    assert!(!stale.exists() && !stale_ns.exists(), "a dead host's shared file was left in place");
    assert!(foreign.exists(), "a file of another pid namespace was removed");
    std::fs::remove_file(&foreign).unwrap();
}

#[test]
fn frames_over_the_protocol_limit_are_refused_with_a_reason() {
    // through the pipes, 6M environments' observations would make a frame over 1 GiB: refused
    // on the host before anything is sent, naming the limit and how many fit
    let mut w = Worker::spawn(&WorkerOptions { physics: PhysicsKind::Mujoco, threads: 2, transport: triage::worker::Transport::Pipe, ..Default::default() })
        .expect("worker starts");
    let n = 6_000_000;
    let ones = vec![1.0f32; n];
    let msg = w.reset(1, &episodes(ones.len()), &params(&ones, &ones)).unwrap_err().to_string();
    assert!(msg.contains("6000000 environments in one worker") && msg.contains("over the worker protocol's 1024 MiB"), "{msg}");
    let most: usize = msg.split("use at most ").nth(1).and_then(|t| t.split(' ').next()).and_then(|t| t.parse().ok()).expect("a count");
    assert!(most > 1_000_000 && most < n, "{msg}");
    // the worker is untouched and still answers
    let small = vec![1.0f32; 4];
    assert_eq!(w.reset(1, &episodes(small.len()), &params(&small, &small)).unwrap().step, 0);
    // a header the worker refuses, then more bytes than the pipe holds: the host's write fails
    // once the worker has stopped reading, and the error is the worker's own reason
    let mut f = vec![0xF0u8, 0xFF, 0xFF, 0xFF];
    f.resize(64 << 20, 0);
    let msg = w.send_raw(&f).unwrap_err().to_string();
    assert!(msg.contains("worker reported") && msg.contains("out of range"), "{msg}");
}

#[test]
fn a_size_over_host_memory_is_refused_and_the_rows_before_it_are_kept() {
    // more environments than MemAvailable holds at the simulation's data buffer alone (a lower
    // bound of what the worker measures per simulation): the worker refuses the reset before
    // allocating, and `bench physics` writes the row it measured before that size
    let avail = triage::bench::available_memory_bytes().expect("Linux's MemAvailable");
    let big = (4 * avail / 20_000).min(50_000_000);
    let dir = std::env::temp_dir().join(format!("triage-partial-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let json = dir.join("rows.json");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_triage"))
        .args(["bench", "physics", "--physics", "mujoco", "--steps", "3", "--warmup-steps", "1", "--sizes"])
        .arg(format!("16,{big}"))
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("MemoryError") && err.contains(&format!("{big} environments need about")) && err.contains("fit"), "{err}");
    assert!(err.contains("stopped after 1 row, printed and written to"), "{err}");
    let rows: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(rows.len(), 1, "{rows:?}");
    assert_eq!(rows[0]["n"], 16);
    assert!(rows[0]["env_steps_per_s"].as_f64().unwrap() > 0.0);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The device transport: refused without the backend's buffers and on MuJoCo's C engine; with
/// a GPU backend's exported buffers (lavapipe exports them too) the descriptors reach an MJX
/// worker, which says what stops it where there is no CUDA driver (this machine, CI) and names
/// the transport to use.
#[test]
fn device_transport_needs_the_gpu_backend_mjx_and_cuda() {
    use triage::worker::Transport;
    let opts = |physics| WorkerOptions { physics, threads: 1, transport: Transport::Device, ..Default::default() };
    let e = Worker::spawn(&opts(PhysicsKind::Mjx)).err().expect("no buffers").to_string();
    assert!(e.contains("shared buffers"), "{e}");
    let spec = triage::model::EngineSpec::random(
        &triage::model::SpecShape { members: 1, ensemble_hidden: vec![8], policy_hidden: vec![8], ..Default::default() },
        &mut <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(3),
    );
    let gpu = triage::gpu::GpuOptions { allow_software: true, ..Default::default() };
    let place = [triage::placement::Placement { label: "default".into(), pci_bus_id: None, worker_env: vec![] }];
    let e = triage::placement::spawn_groups(&place, triage::BackendKind::Cpu, &spec, 8, &gpu, &opts(PhysicsKind::Mjx)).err().expect("cpu").to_string();
    assert!(e.contains("needs the GPU backend"), "{e}");
    let mut b = match triage::gpu::GpuBackend::new(spec.clone(), 8, &gpu) {
        Ok(b) => b,
        Err(e) => return eprintln!("SKIPPED: {e}"),
    };
    let export = match triage::ScoringBackend::share_with_physics(&mut b) {
        Ok(x) => x,
        Err(e) => return eprintln!("SKIPPED: {e}"),
    };
    let e = Worker::spawn_shared(&opts(PhysicsKind::Mujoco), triage::ScoringBackend::share_with_physics(&mut b).unwrap()).err().expect("mujoco").to_string();
    assert!(e.contains("--physics mjx"), "{e}");
    if std::path::Path::new("/dev/nvidia0").exists() {
        return eprintln!("SKIPPED: a CUDA device is here; the GPU runs cover the mapping");
    }
    let e = Worker::spawn_shared(&opts(PhysicsKind::Mjx), export).err().expect("no CUDA here").to_string();
    assert!(e.contains("device transport") && e.contains("--transport shm"), "{e}");
}

/// The action modes, through the worker, against their closed forms on the base joint (a yaw
/// axis: no gravity torque). A step of action `a` on it, then zero actions until it settles: the
/// absolute mode's target returns to the default pose, the integral mode's keeps 0.05 of every
/// action it was sent (the running sum).
#[test]
fn action_modes_set_the_joint_targets_as_their_forms_say() {
    use triage::worker::ActionMode;
    let (n, push, settle) = (3usize, 40usize, 100usize);
    let amp = [0.1f32, 0.2, -0.3];
    for mode in [ActionMode::Absolute, ActionMode::Integral] {
        let mut w = Worker::spawn(&WorkerOptions { physics: PhysicsKind::Mujoco, threads: 2, action_mode: mode, ..Default::default() }).expect("worker starts");
        assert_eq!(w.info().action_mode, mode, "the handshake names the mode applied");
        let ones = vec![1.0f32; n];
        w.reset(5, &episodes(ones.len()), &params(&ones, &ones)).unwrap();
        let mut a = vec![0.0f32; n * 8];
        let mut last = Vec::new();
        for t in 0..push + settle {
            for (i, k) in amp.iter().enumerate() {
                a[i * 8] = if t < push { *k } else { 0.0 };
                a[i * 8 + 7] = 1.0; // gripper open
            }
            last = w.step(&a).unwrap().obs;
        }
        for (i, k) in amp.iter().enumerate() {
            let q0 = last[i * 36];
            let want = match mode {
                ActionMode::Absolute => 0.0,
                ActionMode::Integral => 0.05 * k * push as f32,
            };
            assert!((q0 - want).abs() < 0.02, "{mode:?}, env {i}: joint 1 at {q0}, its closed form {want}");
        }
        w.close().unwrap();
    }
}

/// The reset's per-environment parameters reach the worker in their places: a start beyond the
/// training range moves only its own environment's cube out, its episode's start otherwise the
/// same; a heavier gravity and a softer arm change their environments' steps and no other's;
/// a scale that is not positive is refused before the frame is sent.
#[test]
fn each_environments_reset_parameters_reach_its_own_simulation() {
    use triage::perturb::EnvParams;
    let mut w = spawn();
    let n = 4;
    let nominal = vec![EnvParams::default(); n];
    let o0 = w.reset(3, &episodes(n), &nominal).unwrap();
    let a: Vec<f32> = (0..n * 8).map(|i| if i % 8 == 0 { 1.0 } else { 0.0 }).collect();
    let s0 = w.step(&a).unwrap();
    let mut p = nominal.clone();
    p[1].init = 2.0;
    p[2].gravity = 2.0;
    p[3].gain = 0.5;
    let o1 = w.reset(3, &episodes(n), &p).unwrap();
    let s1 = w.step(&a).unwrap();
    let row = |v: &[f32], i: usize| v[i * 36..(i + 1) * 36].to_vec();
    // the start: only environment 1's cube moved, and beyond the training range (x within 0.1
    // of 0.5, y within 0.25 of 0)
    for i in [0, 2, 3] {
        assert_eq!(row(&o1.obs, i), row(&o0.obs, i), "env {i}'s start");
    }
    let (x, y) = (o1.obs[36 + 18], o1.obs[36 + 19]);
    assert!((x - 0.5).abs() > 0.1 && y.abs() > 0.25, "env 1's cube at {x}, {y}");
    // the step: environment 0 is untouched; 3's softer servo moves joint 1 less
    assert_eq!(row(&s1.obs, 0), row(&s0.obs, 0));
    assert!(s1.obs[3 * 36 + 9].abs() < s0.obs[3 * 36 + 9].abs(), "a softer arm");
    assert_ne!(row(&s1.obs, 2), row(&s0.obs, 2), "heavier gravity");
    let mut bad = nominal.clone();
    bad[2].gravity = 0.0;
    let e = w.reset(3, &episodes(n), &bad).unwrap_err().to_string();
    assert!(e.contains("gravity"), "{e}");
}
