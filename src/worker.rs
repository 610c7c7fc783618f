//! The simulation worker client: spawns and owns the Python worker (`python_env/`), speaks its
//! binary protocol, times out a silent worker, reports a dead one with the end of its stderr,
//! and kills it on drop.
//!
//! Frames: `u32 length (LE) | u8 kind | payload`; arrays are raw little-endian f32.

use crate::error::{Result, TriageError};
use serde::Deserialize;
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Protocol version this host speaks.
pub const PROTOCOL_VERSION: u32 = 3;
pub const RESET: u8 = 0x01;
pub const STEP: u8 = 0x02;
pub const CLOSE: u8 = 0x03;
/// STEP whose actions are in the shared-memory file (payload: u32 n).
pub const STEP_SHM: u8 = 0x04;
pub const HELLO: u8 = 0x10;
pub const OBS: u8 = 0x11;
/// OBS whose arrays are in the shared-memory file (payload: the 12-byte header only).
pub const OBS_SHM: u8 = 0x13;
/// STEP on the actions in the buffer shared on the GPU (the `device` transport; payload: u32 n).
pub const STEP_DEV: u8 = 0x05;
/// OBS whose observation is in the buffer shared on the GPU (payload: the 12-byte header, then
/// f32[n] flags: 1 success, 2 valid, then f32[n] cube heights).
pub const OBS_DEV: u8 = 0x14;
pub const BYE: u8 = 0x12;
pub const ERROR: u8 = 0x1F;
const MAX_FRAME: usize = 1 << 30;
const STDERR_TAIL: usize = 4096;

/// Which physics engine the worker runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PhysicsKind {
    /// MuJoCo's C engine through mujoco.batch on a thread pool (CPU).
    Mujoco,
    /// MuJoCo MJX (JAX), jit of vmap over environments (meant for a GPU).
    Mjx,
}

impl PhysicsKind {
    pub fn as_str(self) -> &'static str {
        match self {
            PhysicsKind::Mujoco => "mujoco",
            PhysicsKind::Mjx => "mjx",
        }
    }
}

/// How the task's 7 arm actions set the joint targets (a policy's manifest names the mode it
/// was trained for; the worker applies it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ActionMode {
    /// `target = base + 0.5 a`, the base a running sum (`base + 0.05 a` each step) from the
    /// targets that hold the default pose: dampening slows the arm's motion, the policy's
    /// feedback finishes it (the shipped policy's mode).
    #[default]
    Integral,
    /// `target = q_default + 0.5 a`: dampening pulls the target toward the default pose.
    Absolute,
}

impl ActionMode {
    pub fn as_str(self) -> &'static str {
        match self {
            ActionMode::Integral => "integral",
            ActionMode::Absolute => "absolute",
        }
    }
}
/// How actions and observations cross between the host and the worker. Control frames always
/// go through the pipes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// In the frames on the worker's stdin and stdout.
    Pipe,
    /// In a file both processes map (under /dev/shm where it exists), the frames carrying only
    /// headers; falls back to `pipe`, with a message, where the file cannot be made.
    Shm,
    /// In GPU buffers that the scoring backend (Vulkan) and the MJX worker (CUDA) share on one
    /// card: the observation and the actions never reach host memory (GPU backend and MJX only).
    Device,
}

impl Transport {
    pub fn as_str(self) -> &'static str {
        match self {
            Transport::Pipe => "pipe",
            Transport::Shm => "shm",
            Transport::Device => "device",
        }
    }
}

/// The memory-mapped file of the `shm` transport: `n x act` actions, then `n x obs`
/// observations, `n` cube heights and `n` success flags, all f32. The host sizes it at each
/// reset; the pipes order every access (one side writes before the frame that hands it over).
struct SharedFile {
    path: PathBuf,
    file: std::fs::File,
    map: Option<memmap2::MmapMut>,
}

impl SharedFile {
    fn create() -> Result<Self> {
        use std::sync::atomic::{AtomicUsize, Ordering};
        static NEXT: AtomicUsize = AtomicUsize::new(0);
        let dir = shared_dir();
        let ns = pid_namespace();
        remove_stale_shared_files(&dir, ns);
        let path = dir.join(format!("triage-ns{ns}-{}-{}.f32", std::process::id(), NEXT.fetch_add(1, Ordering::Relaxed)));
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|source| TriageError::Io { path: path.display().to_string(), source })?;
        Ok(SharedFile { path, file, map: None })
    }

    /// Grows the file to at least `bytes` and maps it.
    fn ensure(&mut self, bytes: usize) -> Result<()> {
        if self.map.as_ref().is_some_and(|m| m.len() >= bytes) {
            return Ok(());
        }
        let io = |source| TriageError::Io { path: self.path.display().to_string(), source };
        self.map = None;
        self.file.set_len(bytes as u64).map_err(io)?;
        // SAFETY: the file is this process's own (created above, removed on drop); the worker
        // writes it only between a STEP_SHM frame and its reply, while the host does not read it.
        let map = unsafe { memmap2::MmapMut::map_mut(&self.file) }.map_err(io)?;
        self.map = Some(map);
        Ok(())
    }

    fn bytes(&self) -> &[u8] {
        self.map.as_deref().unwrap_or(&[])
    }

    fn write_f32s(&mut self, offset: usize, v: &[f32]) -> Result<()> {
        let len = self.bytes().len();
        let dst = self.map.as_deref_mut().and_then(|m| m.get_mut(offset..offset + 4 * v.len()));
        match dst {
            Some(d) => {
                d.copy_from_slice(bytemuck::cast_slice(v));
                Ok(())
            }
            None => Err(TriageError::Worker(format!("shared file of {len} bytes too small for {} values at {offset}", v.len()))),
        }
    }
}

/// Where the shared files go: /dev/shm (memory) where it exists, else the temporary folder.
pub fn shared_dir() -> PathBuf {
    if Path::new("/dev/shm").is_dir() {
        PathBuf::from("/dev/shm")
    } else {
        std::env::temp_dir()
    }
}

/// This process's pid namespace (the inode `/proc/self/ns/pid` names; 0 where there is none):
/// a pid is only meaningful within it.
fn pid_namespace() -> u64 {
    std::fs::read_link("/proc/self/ns/pid")
        .ok()
        .and_then(|l| l.to_str().and_then(|s| s.strip_prefix("pid:[")).and_then(|s| s.strip_suffix(']')).and_then(|s| s.parse().ok()))
        .unwrap_or(0)
}

/// The namespace and pid of the host that made a shared file, from its name:
/// `triage-ns<namespace>-<pid>-<k>.f32`, or `triage-<pid>-<k>.f32` as earlier versions named it
/// (namespace unknown: None).
fn shared_file_owner(name: &str) -> Option<(Option<u64>, u32)> {
    let rest = name.strip_prefix("triage-")?.strip_suffix(".f32")?;
    let mut parts = rest.split('-');
    let first = parts.next()?;
    match first.strip_prefix("ns") {
        Some(ns) => Some((Some(ns.parse().ok()?), parts.next()?.parse().ok()?)),
        None => Some((None, first.parse().ok()?)),
    }
}

/// Removes the shared files of hosts that are gone (killed before they could remove their
/// own): those whose pid no longer exists in this process's pid namespace `ours` (Linux, where
/// /proc says so). Files of hosts in another pid namespace sharing the folder (containers) are
/// left alone, as their pids cannot be checked from here.
fn remove_stale_shared_files(dir: &Path, ours: u64) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let Some((ns, pid)) = e.file_name().to_str().and_then(shared_file_owner) else { continue };
        if ns.is_none_or(|ns| ns == ours) && !Path::new("/proc").join(pid.to_string()).exists() {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

impl Drop for SharedFile {
    fn drop(&mut self) {
        self.map = None;
        let _ = std::fs::remove_file(&self.path);
    }
}

/// One named slice of the observation, as the worker states it.
#[derive(Debug, Clone, Deserialize, serde::Serialize, PartialEq)]
pub struct LayoutEntry {
    pub name: String,
    pub start: usize,
    pub width: usize,
}

/// The worker's handshake.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
pub struct Handshake {
    pub protocol: u32,
    pub task: String,
    pub backend: String,
    pub threads: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub layout: Vec<LayoutEntry>,
    pub substeps: usize,
    pub timestep: f64,
    pub episode_steps: usize,
    pub success_height: f64,
    pub action_scale: f64,
    pub q_default: Vec<f64>,
    /// The action mode the worker applies (workers that do not say apply the absolute one).
    #[serde(default = "absolute")]
    pub action_mode: ActionMode,
    /// The transport the worker serves.
    #[serde(default = "pipe")]
    pub transport: Transport,
}

fn pipe() -> Transport {
    Transport::Pipe
}

fn absolute() -> ActionMode {
    ActionMode::Absolute
}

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
    /// False once an environment produced a NaN or infinite value in this episode.
    pub valid: Vec<bool>,
    /// The observation (and the height) are in the buffer shared with the scoring backend on
    /// the GPU, not in `obs` (the `device` transport): step with `send_step_shared`.
    pub on_device: bool,
}

/// A physics seam: reset environments with per-environment dynamics, step them with actions.
pub trait Physics {
    /// The worker's handshake (dims, layout, backend).
    fn info(&self) -> &Handshake;
    /// Starts a new episode for `mass_scale.len()` environments.
    fn reset(&mut self, seed: u64, mass_scale: &[f32], friction_scale: &[f32]) -> Result<Observation>;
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
    let status = Command::new("bash").arg(&setup).status().map_err(|e| TriageError::Io { path: setup.display().to_string(), source: e })?;
    if !status.success() || !venv.exists() {
        return Err(TriageError::Worker(format!(
            "creating the Python environment failed ({status}); run `bash {}` by hand, or point --python / TRIAGE_PYTHON at an interpreter with mujoco installed",
            setup.display()
        )));
    }
    Ok(venv)
}

/// Reads one frame; `Ok(None)` at a clean end of stream.
pub fn read_frame(r: &mut impl Read) -> Result<Option<(u8, Vec<u8>)>> {
    let mut head = [0u8; 4];
    let mut got = 0;
    while got < 4 {
        match r.read(&mut head[got..]) {
            Ok(0) if got == 0 => return Ok(None),
            Ok(0) => return Err(TriageError::Worker(format!("truncated frame header ({got} of 4 bytes)"))),
            Ok(k) => got += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(TriageError::Worker(format!("reading from the worker: {e}"))),
        }
    }
    let len = u32::from_le_bytes(head) as usize;
    if len == 0 || len > MAX_FRAME {
        return Err(TriageError::Worker(format!("malformed frame: length {len} out of range")));
    }
    // the kind byte, then the payload straight into its own buffer (no shift of the payload)
    let truncated = |e: std::io::Error| TriageError::Worker(format!("truncated frame: expected {len} bytes ({e})"));
    let mut kind = [0u8; 1];
    r.read_exact(&mut kind).map_err(truncated)?;
    let mut body = vec![0u8; len - 1];
    r.read_exact(&mut body).map_err(truncated)?;
    Ok(Some((kind[0], body)))
}

/// Encodes one frame.
pub fn encode_frame(kind: u8, payload: &[u8]) -> Vec<u8> {
    let mut v = Vec::with_capacity(payload.len() + 5);
    v.extend_from_slice(&((payload.len() + 1) as u32).to_le_bytes());
    v.push(kind);
    v.extend_from_slice(payload);
    v
}

fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

/// Decodes an OBS payload for `expected_n` environments of `obs_dim`.
pub fn parse_obs(payload: &[u8], obs_dim: usize, expected_n: usize) -> Result<Observation> {
    parse_obs_from(payload, None, obs_dim, expected_n)
}

/// Decodes an OBS payload, or with `shared` (the arrays after the header, from the shared
/// file) an OBS_SHM header and those arrays.
fn parse_obs_from(payload: &[u8], shared: Option<&[u8]>, obs_dim: usize, expected_n: usize) -> Result<Observation> {
    if payload.len() < 12 {
        return Err(TriageError::Worker(format!("malformed OBS frame: {} bytes, shorter than its header", payload.len())));
    }
    let n = u32::from_le_bytes(payload[0..4].try_into().unwrap()) as usize;
    let step = u32::from_le_bytes(payload[4..8].try_into().unwrap());
    let secs = f32::from_le_bytes(payload[8..12].try_into().unwrap());
    let body_len = 4 * n * (obs_dim + 2);
    let body: &[u8] = match shared {
        None if payload.len() == 12 + body_len => &payload[12..],
        None => return Err(TriageError::Worker(format!("malformed OBS frame: {n} environments need {} bytes, got {}", 12 + body_len, payload.len()))),
        Some(_) if payload.len() != 12 => return Err(TriageError::Worker(format!("malformed OBS_SHM frame: {} bytes, its header is 12", payload.len()))),
        Some(s) => s.get(..body_len).ok_or_else(|| {
            TriageError::Worker(format!("the shared file holds {} bytes, fewer than the {body_len} of {n} environments' observations", s.len()))
        })?,
    };
    if n != expected_n {
        return Err(TriageError::Worker(format!("OBS frame for {n} environments, expected {expected_n}")));
    }
    let obs = f32s(&body[..4 * n * obs_dim]);
    let height = f32s(&body[4 * n * obs_dim..4 * n * (obs_dim + 1)]);
    let success = f32s(&body[4 * n * (obs_dim + 1)..]).into_iter().map(|v| v > 0.5).collect();
    Ok(Observation { n, step, physics_seconds: secs, obs, height, success, valid: vec![true; n], on_device: false })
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
    /// The `shm` transport's file (None: the arrays go through the pipes).
    shared: Option<SharedFile>,
    /// The device transport's capacity in environments (None: another transport).
    device: Option<usize>,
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
        if opts.physics != PhysicsKind::Mjx {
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
            },
            timeout: opts.timeout,
            n: 0,
            valid: vec![],
            shared,
            device,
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
        Ok(w)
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

    fn dead(&mut self, what: &str) -> TriageError {
        // Give the process a moment to finish writing stderr and exit.
        let mut status = None;
        for _ in 0..50 {
            if let Ok(Some(s)) = self.child.try_wait() {
                status = Some(s);
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let status = status.map(|s| s.to_string()).unwrap_or_else(|| "still running".into());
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
                let tail = self.stderr_tail();
                Err(TriageError::Worker(format!("{e}. End of the worker's stderr:\n{tail}")))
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
            self.valid[i] &= f & 2 != 0;
            success[i] = self.valid[i] && f & 1 != 0;
            if !self.valid[i] {
                height[i] = 0.0;
            }
        }
        Ok(Observation { n, step, physics_seconds: secs, obs: vec![], height, success, valid: self.valid.clone(), on_device: true })
    }

    /// Marks environments with non-finite values invalid for the episode and zeroes their rows.
    fn mark_invalid(&mut self, o: &mut Observation) {
        let d = self.hello.obs_dim;
        for i in 0..o.n {
            let row = &mut o.obs[i * d..(i + 1) * d];
            if !row.iter().all(|v| v.is_finite()) || !o.height[i].is_finite() {
                self.valid[i] = false;
            }
            if !self.valid[i] {
                row.fill(0.0);
                o.height[i] = 0.0;
                o.success[i] = false;
            }
        }
        o.valid.clone_from(&self.valid);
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

    fn reset(&mut self, seed: u64, mass_scale: &[f32], friction_scale: &[f32]) -> Result<Observation> {
        let n = mass_scale.len();
        if n == 0 || friction_scale.len() != n {
            return Err(TriageError::Shape(format!("reset: {} mass scales and {} friction scales", n, friction_scale.len())));
        }
        if mass_scale.iter().chain(friction_scale).any(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(TriageError::Config("mass and friction scales must be finite and positive".into()));
        }
        // the RESET frame: count and seed, then two scales per environment
        let (reset_fixed, reset_per_env) = (12, 8);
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
        p.extend_from_slice(bytemuck::cast_slice(mass_scale));
        p.extend_from_slice(bytemuck::cast_slice(friction_scale));
        if let Some(f) = self.shared.as_mut() {
            f.ensure(bytes)?;
        }
        if let Some(cap) = self.device.filter(|c| n > *c) {
            return Err(TriageError::Capacity { requested: n, capacity: cap });
        }
        self.n = n;
        self.valid = vec![true; n];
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shared_file_names_give_their_owner() {
        assert_eq!(shared_file_owner("triage-ns4026531836-1234-0.f32"), Some((Some(4026531836), 1234)));
        assert_eq!(shared_file_owner("triage-99-3.f32"), Some((None, 99)));
        assert_eq!(shared_file_owner("triage-nsx-99-3.f32"), None);
        assert_eq!(shared_file_owner("other-99-3.f32"), None);
        assert_eq!(shared_file_owner("triage-99-3.bin"), None);
    }

    #[test]
    fn frames_round_trip_and_malformed_frames_are_errors() {
        let f = encode_frame(OBS, &[1, 2, 3]);
        let (k, p) = read_frame(&mut &f[..]).unwrap().unwrap();
        assert_eq!((k, p), (OBS, vec![1, 2, 3]));
        assert!(read_frame(&mut &[][..]).unwrap().is_none());
        assert!(read_frame(&mut &f[..2]).is_err(), "truncated header");
        assert!(read_frame(&mut &f[..6]).is_err(), "truncated body");
        assert!(read_frame(&mut &[0u8, 0, 0, 0][..]).is_err(), "zero length");
        assert!(read_frame(&mut &[255u8, 255, 255, 255, 1][..]).is_err(), "huge length");
    }

    #[test]
    fn obs_payload_checks() {
        let n = 3;
        let d = 4;
        let mut p = Vec::new();
        p.extend_from_slice(&(n as u32).to_le_bytes());
        p.extend_from_slice(&7u32.to_le_bytes());
        p.extend_from_slice(&0.5f32.to_le_bytes());
        let vals: Vec<f32> = (0..n * (d + 2)).map(|i| i as f32).collect();
        p.extend_from_slice(bytemuck::cast_slice(&vals));
        let o = parse_obs(&p, d, n).unwrap();
        assert_eq!(o.step, 7);
        assert_eq!(o.obs, vals[..n * d].to_vec());
        assert_eq!(o.height, vals[n * d..n * d + n].to_vec());
        assert!(parse_obs(&p[..p.len() - 1], d, n).is_err());
        assert!(parse_obs(&p, d + 1, n).is_err());
        assert!(parse_obs(&p, d, n + 1).is_err());
        assert!(parse_obs(&p[..5], d, n).is_err());
    }
}
