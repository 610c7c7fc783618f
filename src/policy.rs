//! The frozen lift policy: its safetensors weights and JSON manifest, checked and turned into
//! an [`Mlp`] that either scoring backend runs.

use crate::error::{Result, TriageError};
use crate::model::{Activation, Dense, Mlp, Standardize};
use crate::tensors;
use crate::worker::ActionMode;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Manifest format this host reads: version 2 names the action mode; version 1 (without it)
/// is read as the absolute mode it was trained for.
pub const FORMAT: &str = "triage-policy";
pub const FORMAT_VERSION: u32 = 2;

#[derive(Debug, Clone, Deserialize, serde::Serialize)]
pub struct Architecture {
    pub inputs: usize,
    pub hidden: Vec<usize>,
    pub outputs: usize,
    pub activation: String,
    pub output_activation: String,
}

#[derive(Debug, Clone, Deserialize, serde::Serialize)]
pub struct Normalisation {
    pub clip: f32,
    pub std_floor: f32,
}

#[derive(Debug, Clone, Deserialize, serde::Serialize)]
pub struct ObservationSpec {
    pub dim: usize,
    pub normalisation: Normalisation,
}

#[derive(Debug, Clone, Deserialize, serde::Serialize)]
pub struct ActionSpec {
    pub dim: usize,
    /// Absent in version 1 manifests (absolute).
    #[serde(default)]
    pub mode: Option<ActionMode>,
}

/// The fields of the manifest the host checks (the rest is for people).
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    pub task: String,
    pub architecture: Architecture,
    pub observation: ObservationSpec,
    pub action: ActionSpec,
    pub sha256: String,
}

/// A loaded policy.
#[derive(Debug, Clone)]
pub struct Policy {
    pub manifest: Manifest,
    pub mlp: Mlp,
    /// sha256 of the weights file.
    pub sha256: String,
    pub weights_path: PathBuf,
}

impl Policy {
    /// The action mode the policy was trained for (the worker must apply the same).
    pub fn action_mode(&self) -> ActionMode {
        self.manifest.action.mode.unwrap_or(ActionMode::Absolute)
    }
}

/// The manifest beside a weights file: `x.safetensors` -> `x.json`.
pub fn manifest_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

/// The shipped policy of this repository.
pub fn default_path() -> PathBuf {
    let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/policy/lift_policy.safetensors");
    if built.exists() {
        built
    } else {
        PathBuf::from("experiments/policy/lift_policy.safetensors")
    }
}

/// Loads and checks a policy for a task of `obs_dim` observations and `act_dim` actions.
pub fn load(weights: &Path, obs_dim: usize, act_dim: usize) -> Result<Policy> {
    let mpath = manifest_path(weights);
    let mbytes = std::fs::read(&mpath).map_err(|e| {
        TriageError::Config(format!("policy manifest {} could not be read ({e}); a policy needs its JSON manifest beside the weights", mpath.display()))
    })?;
    let probe: serde_json::Value = serde_json::from_slice(&mbytes).map_err(|e| TriageError::Config(format!("{} is not valid JSON: {e}", mpath.display())))?;
    if probe.get("format").and_then(|v| v.as_str()) != Some(FORMAT) {
        return Err(TriageError::Config(format!("{} is not a TRIAGE policy manifest (format must be '{FORMAT}')", mpath.display())));
    }
    let version = probe.get("format_version").and_then(|v| v.as_u64());
    if !matches!(version, Some(v) if v == 1 || v == FORMAT_VERSION as u64) {
        return Err(TriageError::Config(format!(
            "{}: manifest format version {version:?}, this host reads versions 1 and {FORMAT_VERSION}; retrain or convert the policy",
            mpath.display()
        )));
    }
    let manifest: Manifest = serde_json::from_value(probe).map_err(|e| TriageError::Config(format!("{}: {e}", mpath.display())))?;
    if version == Some(FORMAT_VERSION as u64) && manifest.action.mode.is_none() {
        return Err(TriageError::Config(format!(
            "{}: a version {FORMAT_VERSION} manifest names its action mode (action.mode: integral or absolute); retrain the policy",
            mpath.display()
        )));
    }
    let a = &manifest.architecture;
    if a.inputs != obs_dim || a.outputs != act_dim || manifest.observation.dim != obs_dim || manifest.action.dim != act_dim {
        return Err(TriageError::Shape(format!(
            "policy {} maps {} -> {} but the task has {obs_dim} observations and {act_dim} actions",
            weights.display(),
            a.inputs,
            a.outputs
        )));
    }
    let bytes = tensors::read_bytes(weights)?;
    let sha = tensors::sha256_hex(&bytes);
    if sha != manifest.sha256 {
        return Err(TriageError::Config(format!(
            "{}: sha256 {sha} does not match the manifest's {}; the weights file is not the one the manifest describes (truncated or replaced)",
            weights.display(),
            manifest.sha256
        )));
    }
    let st = tensors::parse(&bytes, weights)?;
    let hidden_act = Activation::parse(&a.activation)?;
    let out_act = Activation::parse(&a.output_activation)?;
    let mut widths = vec![a.inputs];
    widths.extend(&a.hidden);
    widths.push(a.outputs);
    let mut layers = Vec::new();
    for (i, w) in widths.windows(2).enumerate() {
        let (weight, ws) = tensors::f32_tensor(&st, &format!("layers.{i}.weight"), weights)?;
        let (bias, bs) = tensors::f32_tensor(&st, &format!("layers.{i}.bias"), weights)?;
        if ws != [w[0], w[1]] || bs != [w[1]] {
            return Err(TriageError::Shape(format!("{}: layer {i} has shapes {ws:?}/{bs:?}, expected [{}, {}]/[{}]", weights.display(), w[0], w[1], w[1])));
        }
        let activation = if i + 2 == widths.len() { out_act } else { hidden_act };
        layers.push(Dense { inputs: w[0], outputs: w[1], weight, bias, activation });
    }
    let (mean, ms) = tensors::f32_tensor(&st, "obs_mean", weights)?;
    let (std, ss) = tensors::f32_tensor(&st, "obs_std", weights)?;
    if ms != [obs_dim] || ss != [obs_dim] {
        return Err(TriageError::Shape(format!("{}: normalisation statistics of shape {ms:?}/{ss:?}", weights.display())));
    }
    let norm = &manifest.observation.normalisation;
    let input_norm = Standardize::from_mean_std(&mean, &std, norm.std_floor, Some(norm.clip));
    let mlp = Mlp { input_norm: Some(input_norm), layers, output_denorm: None };
    mlp.validate("policy")?;
    Ok(Policy { manifest, mlp, sha256: sha, weights_path: weights.to_path_buf() })
}
