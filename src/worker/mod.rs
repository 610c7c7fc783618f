//! The simulation worker client: spawns and owns the Python worker (`python_env/`), speaks its
//! binary protocol ([`protocol`]), times out a silent worker, reports a dead one with the end of
//! its stderr, and kills it on drop.

mod protocol;
mod shm;

pub use protocol::*;
use protocol::{f32s, parse_obs_from};
pub use shm::shared_dir;
use shm::SharedFile;

use crate::error::{Result, TriageError};
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

const STDERR_TAIL: usize = 4096;

/// How to start the worker.
#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// Interpreter; default: `TRIAGE_PYTHON`, else `python_env/.venv/bin/python` (created on first use).
    pub python: Option<PathBuf>,
    pub physics: PhysicsKind,
    /// mujoco thread pool size (0: all cores).
    pub threads: usize,
    /// A worker silent for this long is an error.
    pub timeout: Duration,
    /// Extra environment of the child (e.g. `CUDA_VISIBLE_DEVICES` to pin it to one GPU).
    pub env: Vec<(String, String)>,
    /// How the arrays cross.
    pub transport: Transport,
    /// How the arm actions set the joint targets: the policy's (`Policy::action_mode`).
    pub action_mode: ActionMode,
}

impl WorkerOptions {
    /// The default options, for a worker that applies `policy`'s action mode.
    pub fn for_policy(policy: &crate::policy::Policy) -> Self {
        WorkerOptions { action_mode: policy.action_mode(), ..Default::default() }
    }
}

impl Default for WorkerOptions {
    fn default() -> Self {
        WorkerOptions {
            python: None,
            physics: PhysicsKind::Mujoco,
            threads: 0,
            timeout: Duration::from_secs(120),
            env: Vec::new(),
            transport: Transport::Shm,
            action_mode: ActionMode::Integral,
        }
    }
}

/// One batch of observations from the worker, after the host's validity check.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Observation {
    pub n: usize,
    /// Control step within the episode (0 after reset).
    pub step: u32,
    /// Seconds the worker spent in physics for this step.
    pub physics_seconds: f32,
    /// `n x obs_dim`; rows of invalid environments are zeros, never NaN.
    pub obs: Vec<f32>,
    /// Current cube centre height.
    pub height: Vec<f32>,
    /// Highest cube height of the episode exceeded the success height.
    pub success: Vec<bool>,
    /// False once an environment produced a NaN or infinite value in this episode, or its
    /// cube was thrown by the solver (below).
    pub valid: Vec<bool>,
    /// True where the environment became invalid because the solver threw its cube (faster
    /// than the scene allows: the worker's `task.MAX_CUBE_SPEED`), not a non-finite value.
    pub thrown: Vec<bool>,
    /// The observation (and the height) are in the buffer shared with the scoring backend on
    /// the GPU, not in `obs` (the `device` transport): step with `send_step_shared`.
    pub on_device: bool,
}

/// A physics seam: reset environments with per-environment dynamics, step them with actions.
pub trait Physics {
    /// The worker's handshake (dims, layout, backend).
    fn info(&self) -> &Handshake;
    /// Starts new episodes, one per environment: environment i runs episode `episodes[i]` of
    /// the run seeded `seed` (its initial state depends on those two only: the worker's
    /// `task.sample_reset`), with its own dynamics, drive and start (`params[i]`).
    fn reset(&mut self, seed: u64, episodes: &[u64], params: &[crate::perturb::EnvParams]) -> Result<Observation>;
    /// Applies one action per environment (`n x act_dim`) for one control step.
    fn step(&mut self, actions: &[f32]) -> Result<Observation> {
        self.send_step(actions)?;
        self.recv_step()
    }
    /// Starts a step and returns at once: the worker steps while the host does other work.
    fn send_step(&mut self, actions: &[f32]) -> Result<()>;
    /// Waits for the observation of the step started by `send_step`.
    fn recv_step(&mut self) -> Result<Observation>;
    /// Starts a step on the actions the scoring backend left in the buffer it shares with this
    /// worker (the `device` transport; after an observation with `on_device`).
    fn send_step_shared(&mut self) -> Result<()> {
        Err(TriageError::Config("this physics shares no buffers with the scoring backend: use --transport shm".into()))
    }
    /// Environments marked invalid (non-finite state) since the last reset.
    fn invalid_count(&self) -> usize;
    /// Whether the physics runs on this host's cores (MuJoCo's thread pool), so that host work
    /// during a step competes with it; MJX runs on the GPU.
    fn on_host_cores(&self) -> bool {
        self.info().backend == PhysicsKind::Mujoco.as_str()
    }
}

/// The `python_env/` folder: `TRIAGE_PYTHON_ENV`, else the crate's, else `./python_env`.
pub fn python_env_dir() -> PathBuf {
    if let Ok(p) = std::env::var("TRIAGE_PYTHON_ENV") {
        return PathBuf::from(p);
    }
    let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("python_env");
    if built.join("triage_worker").is_dir() {
        return built;
    }
    PathBuf::from("python_env")
}

/// The interpreter to run the worker with, creating the virtual environment on first use.
pub fn resolve_python(explicit: Option<&Path>) -> Result<PathBuf> {
    if let Some(p) = explicit {
        return Ok(p.to_path_buf());
    }
    if let Ok(p) = std::env::var("TRIAGE_PYTHON") {
        return Ok(PathBuf::from(p));
    }
    let dir = python_env_dir();
    let venv = dir.join(".venv/bin/python");
    if venv.exists() {
        return Ok(venv);
    }
    let setup = dir.join("setup.sh");
    eprintln!("worker: no Python environment at {}; creating it with {} (first use, a few minutes)", venv.display(), setup.display());
    let status = Command::new("bash").arg(&setup).status().map_err(|e| TriageError::Io { path: setup.display().to_string(), reason: e })?;
    if !status.success() || !venv.exists() {
        return Err(TriageError::Worker(format!(
            "creating the Python environment failed ({status}); run `bash {}` by hand, or point --python / TRIAGE_PYTHON at an interpreter with mujoco installed",
            setup.display()
        )));
    }
    Ok(venv)
}

type FrameResult = Result<Option<(u8, Vec<u8>)>>;

/// A running worker process.
pub struct Worker {
    child: Child,
    stdin: Option<ChildStdin>,
    frames: Receiver<FrameResult>,
    stderr: Arc<Mutex<VecDeque<u8>>>,
    hello: Handshake,
    timeout: Duration,
    n: usize,
    valid: Vec<bool>,
    /// Why an invalid environment became so: its cube thrown (true) or a non-finite value.
    thrown: Vec<bool>,
    /// The `shm` transport's file (None: the arrays go through the pipes).
    shared: Option<SharedFile>,
    /// The device transport's capacity in environments (None: another transport).
    device: Option<usize>,
    /// Seconds from the process's launch to its handshake.
    start_s: f64,
}

impl Worker {
    /// Starts the worker and checks its handshake (pipe or shm transport; the device transport
    /// starts with [`spawn_shared`](Self::spawn_shared)).
    pub fn spawn(opts: &WorkerOptions) -> Result<Self> {
        Self::spawn_with(opts, None)
    }

    /// Starts an MJX worker on the device transport: it maps `export`'s buffers (the scoring
    /// backend's, on the same card) and steps on them.
    pub fn spawn_shared(opts: &WorkerOptions, export: crate::interop::SharedExport) -> Result<Self> {
        if !opts.physics.is_mjx() {
            return Err(TriageError::Config("the device transport needs --physics mjx (MuJoCo's C engine steps in host memory): use --transport shm".into()));
        }
        Self::spawn_with(opts, Some(export))
    }

    fn spawn_with(opts: &WorkerOptions, export: Option<crate::interop::SharedExport>) -> Result<Self> {
        let python = resolve_python(opts.python.as_deref())?;
        let dir = python_env_dir();
        let shared = match opts.transport {
            Transport::Device if export.is_none() => {
                return Err(TriageError::Config(
                    "the device transport needs the GPU backend's shared buffers, which only evaluate and bench pipeline make (with --backend gpu): use --transport shm here".into(),
                ))
            }
            Transport::Pipe | Transport::Device => None,
            Transport::Shm => match SharedFile::create() {
                Ok(f) => Some(f),
                Err(e) => {
                    eprintln!("worker: no shared-memory file ({e}); the arrays go through the pipes");
                    None
                }
            },
        };
        let mut cmd = Command::new(&python);
        cmd.arg("-m").arg("triage_worker").arg("--backend").arg(opts.physics.as_str()).arg("--threads").arg(opts.threads.to_string());
        cmd.arg("--action-mode").arg(opts.action_mode.as_str());
        if let Some(f) = &shared {
            cmd.arg("--shm").arg(&f.path);
        }
        if let Some(x) = &export {
            use std::os::fd::AsRawFd;
            // the two descriptors stay open across the exec (the child maps them, then this
            // process's copies close with `export` below)
            for fd in [x.obs.fd.as_raw_fd(), x.act.fd.as_raw_fd()] {
                // SAFETY: fcntl on descriptors this process owns
                if unsafe { libc::fcntl(fd, libc::F_SETFD, 0) } != 0 {
                    return Err(TriageError::Worker(format!("could not pass the shared buffers to the worker: {}", std::io::Error::last_os_error())));
                }
            }
            cmd.arg("--device-buffers")
                .arg(format!("{}:{},{}:{}", x.obs.fd.as_raw_fd(), x.obs.allocation_bytes, x.act.fd.as_raw_fd(), x.act.allocation_bytes))
                .arg("--device-capacity")
                .arg(x.capacity.to_string())
                .arg("--device-uuid")
                .arg(x.uuid_hex());
        }
        cmd.env(
            "PYTHONPATH",
            match std::env::var("PYTHONPATH") {
                Ok(p) if !p.is_empty() => format!("{}:{p}", dir.display()),
                _ => dir.display().to_string(),
            },
        )
        .env("PYTHONUNBUFFERED", "1")
        .envs(opts.env.iter().map(|(k, v)| (k, v)))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
        let launched = std::time::Instant::now();
        let mut child = cmd
            .spawn()
            .map_err(|e| TriageError::Worker(format!("could not start the worker with '{}': {e}; set --python or TRIAGE_PYTHON", python.display())))?;
        let device = export.map(|x| x.capacity);
        let mut stdout = child.stdout.take().expect("piped");
        let mut stderr = child.stderr.take().expect("piped");
        let tail = Arc::new(Mutex::new(VecDeque::with_capacity(STDERR_TAIL)));
        let t2 = tail.clone();
        std::thread::spawn(move || {
            let mut buf = [0u8; 1024];
            while let Ok(k) = stderr.read(&mut buf) {
                if k == 0 {
                    break;
                }
                let mut t = t2.lock().unwrap_or_else(|p| p.into_inner());
                for &b in &buf[..k] {
                    if t.len() == STDERR_TAIL {
                        t.pop_front();
                    }
                    t.push_back(b);
                }
            }
        });
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || loop {
            let r = read_frame(&mut stdout);
            let stop = !matches!(r, Ok(Some(_)));
            if tx.send(r).is_err() || stop {
                break;
            }
        });
        let stdin = child.stdin.take();
        let mut w = Worker {
            child,
            stdin,
            frames: rx,
            stderr: tail,
            hello: Handshake {
                protocol: 0,
                task: String::new(),
                backend: String::new(),
                threads: 0,
                obs_dim: 0,
                act_dim: 0,
                layout: vec![],
                substeps: 0,
                timestep: 0.0,
                episode_steps: 0,
                success_height: 0.0,
                action_scale: 0.0,
                q_default: vec![],
                action_mode: ActionMode::Absolute,
                transport: Transport::Pipe,
                model: None,
                startup: Default::default(),
            },
            timeout: opts.timeout,
            n: 0,
            valid: vec![],
            thrown: vec![],
            shared,
            device,
            start_s: 0.0,
        };
        let (kind, payload) = w.recv()?;
        if kind != HELLO {
            return Err(w.unexpected(kind, &payload, "HELLO"));
        }
        let hello: Handshake =
            serde_json::from_slice(&payload).map_err(|e| TriageError::Worker(format!("malformed handshake ({e}): {}", String::from_utf8_lossy(&payload))))?;
        if hello.protocol != PROTOCOL_VERSION {
            return Err(TriageError::Worker(format!(
                "worker speaks protocol {} but this host speaks {PROTOCOL_VERSION}: the python_env/ and the triage binary come from different versions",
                hello.protocol
            )));
        }
        if hello.backend != opts.physics.as_str() {
            return Err(TriageError::Worker(format!("asked for backend {} but the worker runs {}", opts.physics.as_str(), hello.backend)));
        }
        if hello.action_mode != opts.action_mode {
            return Err(TriageError::Worker(format!(
                "asked for the {} action mode but the worker applies {}: the python_env/ and the triage binary come from different versions",
                opts.action_mode.as_str(),
                hello.action_mode.as_str()
            )));
        }
        let asked = w.transport();
        if hello.transport != asked {
            return Err(TriageError::Worker(format!("asked for the {} transport but the worker serves {}", asked.as_str(), hello.transport.as_str())));
        }
        w.hello = hello;
        w.start_s = launched.elapsed().as_secs_f64();
        Ok(w)
    }

    /// Where the worker's start-up went, in seconds: `total_s` from launch to handshake, the
    /// phases the worker measured, and `python_start_s`, the rest (the interpreter and the
    /// worker's own imports).
    pub fn startup(&self) -> std::collections::BTreeMap<String, f64> {
        let mut m = self.hello.startup.clone();
        let parts: f64 = m.values().sum();
        m.insert("python_start_s".into(), (self.start_s - parts).max(0.0));
        m.insert("total_s".into(), self.start_s);
        m
    }

    /// The transport in use.
    pub fn transport(&self) -> Transport {
        match (&self.shared, self.device) {
            (_, Some(_)) => Transport::Device,
            (Some(_), None) => Transport::Shm,
            (None, None) => Transport::Pipe,
        }
    }

    /// The shared file of the `shm` transport (removed when the worker is dropped).
    pub fn shared_path(&self) -> Option<&Path> {
        self.shared.as_ref().map(|f| f.path.as_path())
    }

    /// The child's process id (tests kill it to check the error path).
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    fn stderr_tail(&self) -> String {
        let t = self.stderr.lock().unwrap_or_else(|p| p.into_inner());
        let v: Vec<u8> = t.iter().copied().collect();
        let s = String::from_utf8_lossy(&v).trim().to_string();
        if s.is_empty() {
            "(empty)".into()
        } else {
            s
        }
    }

    /// The worker's exit status, waiting up to a second for it to exit (None: still running).
    fn exit_status(&mut self) -> Option<std::process::ExitStatus> {
        for _ in 0..50 {
            if let Ok(Some(s)) = self.child.try_wait() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }

    fn dead(&mut self, what: &str) -> TriageError {
        // Give the process a moment to finish writing stderr and exit.
        let status = self.exit_status().map(|s| s.to_string()).unwrap_or_else(|| "still running".into());
        TriageError::Worker(format!("the worker died ({what}; exit status: {status}). End of its stderr:\n{}", self.stderr_tail()))
    }

    fn unexpected(&mut self, kind: u8, payload: &[u8], want: &str) -> TriageError {
        if kind == ERROR {
            TriageError::Worker(format!("worker reported: {}", String::from_utf8_lossy(payload)))
        } else {
            TriageError::Worker(format!("expected a {want} frame, got kind 0x{kind:02x} ({} bytes)", payload.len()))
        }
    }

    fn recv(&mut self) -> Result<(u8, Vec<u8>)> {
        match self.frames.recv_timeout(self.timeout) {
            Ok(Ok(Some(f))) => Ok(f),
            Ok(Ok(None)) => Err(self.dead("it closed its output")),
            Ok(Err(e)) => {
                let what = match e {
                    TriageError::Worker(m) => m,
                    other => other.to_string(),
                };
                // a frame cut short is most often a worker that died while writing it
                if self.child.try_wait().ok().flatten().is_some() || self.exit_status().is_some() {
                    return Err(self.dead(&what));
                }
                Err(TriageError::Worker(format!("{what}. End of the worker's stderr:\n{}", self.stderr_tail())))
            }
            Err(RecvTimeoutError::Timeout) => Err(TriageError::Worker(format!(
                "the worker sent nothing for {:.0} s (raise --worker-timeout for slow first compiles). End of its stderr:\n{}",
                self.timeout.as_secs_f64(),
                self.stderr_tail()
            ))),
            Err(RecvTimeoutError::Disconnected) => Err(self.dead("its output channel closed")),
        }
    }

    /// Sends raw bytes (tests use it for malformed frames).
    pub fn send_raw(&mut self, bytes: &[u8]) -> Result<()> {
        let r = match self.stdin.as_mut() {
            Some(s) => s.write_all(bytes).and_then(|_| s.flush()),
            None => Err(std::io::Error::new(std::io::ErrorKind::BrokenPipe, "stdin closed")),
        };
        match r {
            Ok(()) => Ok(()),
            // a worker that stopped reading has usually said why first: report its ERROR frame
            Err(e) => match self.frames.recv_timeout(Duration::from_millis(500)) {
                Ok(Ok(Some((ERROR, payload)))) => Err(self.unexpected(ERROR, &payload, "reply")),
                _ => Err(self.dead(&format!("writing to it failed: {e}"))),
            },
        }
    }

    /// Reads the next frame; an ERROR frame becomes an error (tests use it after `send_raw`).
    pub fn recv_reply(&mut self) -> Result<(u8, Vec<u8>)> {
        let (kind, payload) = self.recv()?;
        if kind == ERROR {
            return Err(self.unexpected(kind, &payload, "reply"));
        }
        Ok((kind, payload))
    }

    /// Closes the worker's input (it then sees the end of the stream).
    pub fn close_input(&mut self) {
        drop(self.stdin.take());
    }

    fn request_obs(&mut self, frame: Vec<u8>) -> Result<Observation> {
        self.send_raw(&frame)?;
        self.read_obs()
    }

    fn read_obs(&mut self) -> Result<Observation> {
        let (kind, payload) = self.recv()?;
        if kind == OBS_DEV {
            return self.device_obs(&payload);
        }
        if kind != OBS && kind != OBS_SHM {
            return Err(self.unexpected(kind, &payload, "OBS"));
        }
        let (od, ad) = (self.hello.obs_dim, self.hello.act_dim);
        let mut o = match (kind, &self.shared) {
            (OBS_SHM, Some(f)) => parse_obs_from(&payload, Some(f.bytes().get(4 * self.n * ad..).unwrap_or(&[])), od, self.n)?,
            (OBS_SHM, None) => return Err(TriageError::Worker("OBS_SHM frame, but this worker has no shared file".into())),
            _ => parse_obs(&payload, od, self.n)?,
        };
        self.mark_invalid(&mut o);
        // the device transport: the worker wrote the reset's observation to the shared buffer too
        o.on_device = self.device.is_some();
        Ok(o)
    }

    /// An OBS_DEV frame: the header and each environment's flags (the worker keeps an
    /// environment invalid once its actions or state were not finite, and zeroes its row).
    fn device_obs(&mut self, payload: &[u8]) -> Result<Observation> {
        let n = self.n;
        if self.device.is_none() {
            return Err(TriageError::Worker("OBS_DEV frame, but this worker is not on the device transport".into()));
        }
        if payload.len() != 12 + 8 * n || u32::from_le_bytes(payload[0..4].try_into().unwrap()) as usize != n {
            return Err(TriageError::Worker(format!("malformed OBS_DEV frame: {} bytes for {n} environments (expected {})", payload.len(), 12 + 8 * n)));
        }
        let step = u32::from_le_bytes(payload[4..8].try_into().unwrap());
        let secs = f32::from_le_bytes(payload[8..12].try_into().unwrap());
        let info = f32s(&payload[12..]);
        let (flags, mut height) = (&info[..n], info[n..].to_vec());
        let mut success = vec![false; n];
        for (i, f) in flags.iter().enumerate() {
            let f = *f as u32;
            if self.valid[i] && f & 2 == 0 {
                self.valid[i] = false;
                self.thrown[i] = f & 4 != 0;
            }
            success[i] = self.valid[i] && f & 1 != 0;
            if !self.valid[i] {
                height[i] = 0.0;
            }
        }
        Ok(Observation {
            n,
            step,
            physics_seconds: secs,
            obs: vec![],
            height,
            success,
            valid: self.valid.clone(),
            thrown: self.thrown.clone(),
            on_device: true,
        })
    }

    /// Marks environments with non-finite values, or whose cube the solver threw, invalid for
    /// the episode (with the reason) and zeroes their rows.
    fn mark_invalid(&mut self, o: &mut Observation) {
        let d = self.hello.obs_dim;
        for i in 0..o.n {
            let row = &mut o.obs[i * d..(i + 1) * d];
            let finite = row.iter().all(|v| v.is_finite()) && o.height[i].is_finite();
            if self.valid[i] && (!finite || o.thrown[i]) {
                self.valid[i] = false;
                self.thrown[i] = finite;
            }
            if !self.valid[i] {
                row.fill(0.0);
                o.height[i] = 0.0;
                o.success[i] = false;
            }
        }
        o.valid.clone_from(&self.valid);
        o.thrown.clone_from(&self.thrown);
    }

    /// Sends CLOSE and waits for the worker to exit.
    pub fn close(mut self) -> Result<()> {
        self.send_raw(&encode_frame(CLOSE, &[]))?;
        let (kind, payload) = self.recv()?;
        if kind != BYE {
            return Err(self.unexpected(kind, &payload, "BYE"));
        }
        let _ = self.child.wait();
        Ok(())
    }
}

impl Physics for Worker {
    fn info(&self) -> &Handshake {
        &self.hello
    }

    fn reset(&mut self, seed: u64, episodes: &[u64], params: &[crate::perturb::EnvParams]) -> Result<Observation> {
        let n = params.len();
        if n == 0 || episodes.len() != n {
            return Err(TriageError::Shape(format!("reset: {} episode indices and {n} environments' parameters", episodes.len())));
        }
        let scales = |p: &crate::perturb::EnvParams| [p.mass, p.friction, p.gravity, p.gain, p.init];
        if params.iter().flat_map(scales).any(|v| !(v.is_finite() && v > 0.0)) {
            return Err(TriageError::Config("mass, friction, gravity, gain and start scales must be finite and positive".into()));
        }
        // the RESET frame: count and seed, then an episode index and five scales per environment
        let (reset_fixed, reset_per_env) = (12, 28);
        // an environment's arrays (actions, observation, height, success)
        let arrays_per_env = 4 * (self.hello.act_dim + self.hello.obs_dim + 2);
        let bytes = n * arrays_per_env;
        // the largest frame of the episode, as fixed bytes plus bytes per environment: the RESET
        // itself, or (through the pipes) the arrays, which are larger
        let (fixed, per_env) = if self.shared.is_some() { (reset_fixed, reset_per_env) } else { (64, arrays_per_env) };
        if fixed + per_env * n + 1 > MAX_FRAME {
            return Err(TriageError::Config(format!(
                "{n} environments in one worker make a frame of {} MiB, over the worker protocol's {} MiB: \
                 use at most {} environments per worker (fewer environments, or more groups)",
                (fixed + per_env * n) >> 20,
                MAX_FRAME >> 20,
                (MAX_FRAME - 1 - fixed) / per_env
            )));
        }
        let mut p = Vec::with_capacity(reset_fixed + reset_per_env * n);
        p.extend_from_slice(&(n as u32).to_le_bytes());
        p.extend_from_slice(&seed.to_le_bytes());
        for e in episodes {
            p.extend_from_slice(&e.to_le_bytes());
        }
        for v in params.iter().flat_map(scales) {
            p.extend_from_slice(&v.to_le_bytes());
        }
        if let Some(f) = self.shared.as_mut() {
            f.ensure(bytes)?;
        }
        if let Some(cap) = self.device.filter(|c| n > *c) {
            return Err(TriageError::Capacity { requested: n, capacity: cap });
        }
        self.n = n;
        self.valid = vec![true; n];
        self.thrown = vec![false; n];
        self.request_obs(encode_frame(RESET, &p))
    }

    fn send_step(&mut self, actions: &[f32]) -> Result<()> {
        let ad = self.hello.act_dim;
        if self.n == 0 {
            return Err(TriageError::Config("step before reset".into()));
        }
        if actions.len() != self.n * ad {
            return Err(TriageError::Shape(format!("step: {} action values for {} environments of {ad}", actions.len(), self.n)));
        }
        let mut p = Vec::with_capacity(4 + 4 * actions.len());
        p.extend_from_slice(&(self.n as u32).to_le_bytes());
        // A non-finite action would poison the simulation: send zeros for those environments'
        // actions and mark them invalid instead.
        let mut clean = actions.to_vec();
        for i in 0..self.n {
            if !clean[i * ad..(i + 1) * ad].iter().all(|v| v.is_finite()) {
                self.valid[i] = false;
            }
            if !self.valid[i] {
                clean[i * ad..(i + 1) * ad].fill(0.0);
            }
        }
        match self.shared.as_mut() {
            Some(f) => {
                f.write_f32s(0, &clean)?;
                self.send_raw(&encode_frame(STEP_SHM, &p))
            }
            None => {
                p.extend_from_slice(bytemuck::cast_slice(&clean));
                self.send_raw(&encode_frame(STEP, &p))
            }
        }
    }

    fn recv_step(&mut self) -> Result<Observation> {
        self.read_obs()
    }

    fn send_step_shared(&mut self) -> Result<()> {
        if self.device.is_none() {
            return Err(TriageError::Config("this worker shares no buffers with the scoring backend: start it on the device transport".into()));
        }
        if self.n == 0 {
            return Err(TriageError::Config("step before reset".into()));
        }
        self.send_raw(&encode_frame(STEP_DEV, &(self.n as u32).to_le_bytes()))
    }

    fn invalid_count(&self) -> usize {
        self.valid.iter().filter(|v| !**v).count()
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        drop(self.stdin.take());
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}
