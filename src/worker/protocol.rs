//! The worker protocol: frame kinds, the frame format, the handshake and the OBS payload.
//!
//! Frames: `u32 length (LE) | u8 kind | payload`; arrays are raw little-endian f32. The
//! worker's side is `python_env/triage_worker/protocol.py`.

use super::Observation;
use crate::error::{Result, TriageError};
use serde::Deserialize;
use std::io::Read;

/// Protocol version this host speaks.
pub const PROTOCOL_VERSION: u32 = 4;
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
pub(super) const MAX_FRAME: usize = 1 << 30;

/// Which physics engine the worker runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PhysicsKind {
    /// MuJoCo's C engine through mujoco.batch on a thread pool (CPU).
    Mujoco,
    /// MuJoCo MJX, jit of vmap over environments (for a GPU): Warp's implementation where
    /// warp-lang and a CUDA GPU are found, else JAX's.
    Mjx,
    /// MJX's JAX implementation.
    MjxJax,
    /// MJX's Warp implementation (MuJoCo Warp; warp-lang and a CUDA GPU).
    MjxWarp,
}

impl PhysicsKind {
    pub fn as_str(self) -> &'static str {
        match self {
            PhysicsKind::Mujoco => "mujoco",
            PhysicsKind::Mjx => "mjx",
            PhysicsKind::MjxJax => "mjx-jax",
            PhysicsKind::MjxWarp => "mjx-warp",
        }
    }

    /// Any of MJX's (on the GPU, its state in device memory).
    pub fn is_mjx(self) -> bool {
        self != PhysicsKind::Mujoco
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

/// One named slice of the observation, as the worker states it.
#[derive(Debug, Clone, Deserialize, serde::Serialize, PartialEq)]
pub struct LayoutEntry {
    pub name: String,
    pub start: usize,
    pub width: usize,
}

/// The task model a worker loaded: its file's sha256 and the constraint solver's iteration
/// counts in effect (the file's, or `TRIAGE_SOLVER_ITERATIONS`'s). A bundle records the one it
/// was calibrated on.
#[derive(Debug, Clone, Deserialize, serde::Serialize, PartialEq, Eq)]
pub struct TaskModel {
    pub sha256: String,
    pub iterations: u32,
    pub ls_iterations: u32,
}

impl std::fmt::Display for TaskModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "sha256 {}, solver {} iterations / {} line-search", &self.sha256[..12.min(self.sha256.len())], self.iterations, self.ls_iterations)
    }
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
    /// The task model it loaded (workers that do not say give None).
    #[serde(default)]
    pub model: Option<TaskModel>,
    /// Seconds of the worker's start-up by phase, as it measured them (MJX: `imports_s`,
    /// `gpu_start_s`, `warp_init_s`, `model_upload_s`, `device_map_s`; MuJoCo: `backend_s`).
    #[serde(default)]
    pub startup: std::collections::BTreeMap<String, f64>,
}

fn pipe() -> Transport {
    Transport::Pipe
}

fn absolute() -> ActionMode {
    ActionMode::Absolute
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

pub(super) fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

/// Decodes an OBS payload for `expected_n` environments of `obs_dim`.
pub fn parse_obs(payload: &[u8], obs_dim: usize, expected_n: usize) -> Result<Observation> {
    parse_obs_from(payload, None, obs_dim, expected_n)
}

/// Decodes an OBS payload, or with `shared` (the arrays after the header, from the shared
/// file) an OBS_SHM header and those arrays.
pub(super) fn parse_obs_from(payload: &[u8], shared: Option<&[u8]>, obs_dim: usize, expected_n: usize) -> Result<Observation> {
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
    // the flags: 1 the episode succeeded, 4 the cube was thrown by the solver this step
    let flags: Vec<u32> = f32s(&body[4 * n * (obs_dim + 1)..]).into_iter().map(|v| if v.is_finite() && v >= 0.0 { v as u32 } else { 0 }).collect();
    let success = flags.iter().map(|f| f & 1 != 0).collect();
    let thrown = flags.iter().map(|f| f & 4 != 0).collect();
    Ok(Observation { n, step, physics_seconds: secs, obs, height, success, valid: vec![true; n], thrown, on_device: false })
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn obs_flags_carry_success_and_a_thrown_cube() {
        let (n, d) = (6usize, 2usize);
        let mut p = Vec::new();
        p.extend_from_slice(&(n as u32).to_le_bytes());
        p.extend_from_slice(&1u32.to_le_bytes());
        p.extend_from_slice(&0.0f32.to_le_bytes());
        p.extend_from_slice(bytemuck::cast_slice(&vec![0.0f32; n * (d + 1)]));
        // success alone, thrown alone, both, neither, and two malformed values read as neither
        p.extend_from_slice(bytemuck::cast_slice(&[1.0f32, 4.0, 5.0, 0.0, f32::NAN, -4.0]));
        let o = parse_obs(&p, d, n).unwrap();
        assert_eq!(o.success, vec![true, false, true, false, false, false]);
        assert_eq!(o.thrown, vec![false, true, true, false, false, false]);
    }
}
