//! The epistemic model: the forward-dynamics ensemble (trained in `python_env/`), its held-out
//! R^2 per output dim and the reliable dims G.

use crate::error::{Result, TriageError};
use crate::model::{Activation, Dense, Destandardize, Mlp, Standardize};
use crate::tensors;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

/// Dims whose held-out R^2 is above this are reliable.
pub const R2_MIN: f64 = 0.3;

/// Training options of the ensemble (passed to `python -m triage_worker.train_ensemble`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct EnsembleTraining {
    pub members: usize,
    pub hidden: Vec<usize>,
    pub activation: String,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub patience: usize,
    pub seed: u64,
    /// Noise-augmented inputs (clean, 1x, 2x sensor sigma); false trains on clean inputs only.
    pub augmentation: bool,
}

impl Default for EnsembleTraining {
    fn default() -> Self {
        EnsembleTraining {
            members: 5,
            hidden: vec![256, 256],
            activation: "silu".into(),
            epochs: 12,
            batch: 1024,
            lr: 1e-3,
            patience: 3,
            seed: 0,
            augmentation: true,
        }
    }
}

/// Writes one split of ensemble training data: x = [o_A, a], y = Delta o_A, sigma per column.
pub fn write_split(path: &Path, x: Vec<f32>, y: Vec<f32>, sigma: Vec<f32>, xw: usize, yw: usize) -> Result<()> {
    let n = x.len() / xw;
    let mut t = BTreeMap::new();
    t.insert("x".to_string(), (x, vec![n, xw]));
    t.insert("y".to_string(), (y, vec![n, yw]));
    let sl = sigma.len();
    t.insert("sigma".to_string(), (sigma, vec![sl]));
    tensors::write_f32(path, &t)
}

/// Runs the Python trainer, relaying its per-epoch progress to stderr.
pub fn train(python: &Path, train: &Path, val: &Path, out: &Path, opts: &EnsembleTraining) -> Result<()> {
    let dir = crate::worker::python_env_dir();
    let hidden: Vec<String> = opts.hidden.iter().map(|h| h.to_string()).collect();
    let mut cmd = Command::new(python);
    cmd.args(["-m", "triage_worker.train_ensemble", "--train"])
        .arg(train)
        .arg("--val")
        .arg(val)
        .arg("--out")
        .arg(out)
        .args(["--members", &opts.members.to_string(), "--hidden", &hidden.join(","), "--activation", &opts.activation])
        .args(["--epochs", &opts.epochs.to_string(), "--batch", &opts.batch.to_string(), "--lr", &opts.lr.to_string()])
        .args(["--patience", &opts.patience.to_string(), "--seed", &opts.seed.to_string()])
        .env("PYTHONPATH", dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    if !opts.augmentation {
        cmd.arg("--no-augmentation");
    }
    let mut child = cmd.spawn().map_err(|e| TriageError::Worker(format!("could not start the ensemble trainer with {}: {e}", python.display())))?;
    let mut tail = Vec::new();
    for line in BufReader::new(child.stderr.take().expect("piped")).lines().map_while(|l| l.ok()) {
        if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) {
            if let Some(ep) = v.get("epoch") {
                eprintln!(
                    "  ensemble epoch {}/{}: train {:.4}, validation {}, {} s",
                    ep,
                    v["epochs"],
                    v["train_loss"].as_f64().unwrap_or(f64::NAN),
                    v["val_loss"],
                    v["seconds"]
                );
                continue;
            }
        }
        tail.push(line);
        if tail.len() > 30 {
            tail.remove(0);
        }
    }
    let status = child.wait().map_err(|e| TriageError::Worker(format!("ensemble trainer: {e}")))?;
    if !status.success() {
        return Err(TriageError::Worker(format!("the ensemble trainer failed ({status}). End of its stderr:\n{}", tail.join("\n"))));
    }
    Ok(())
}

/// Loads the ensemble the trainer wrote: K members with the shared standardisation.
pub fn load(path: &Path) -> Result<Vec<Mlp>> {
    let bytes = tensors::read_bytes(path)?;
    let st = tensors::parse(&bytes, path)?;
    let (in_mean, _) = tensors::f32_tensor(&st, "in_mean", path)?;
    let (in_std, _) = tensors::f32_tensor(&st, "in_std", path)?;
    let (out_mean, _) = tensors::f32_tensor(&st, "out_mean", path)?;
    let (out_std, _) = tensors::f32_tensor(&st, "out_std", path)?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| TriageError::Config(format!("{}: metadata: {e}", path.display())))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    let get = |k: &str| meta.get(k).cloned().ok_or_else(|| TriageError::Config(format!("{}: metadata lacks '{k}'", path.display())));
    let members: usize = get("members")?.parse().map_err(|_| TriageError::Config("bad 'members' metadata".into()))?;
    let widths: Vec<usize> =
        get("widths")?.split(',').map(|w| w.parse().map_err(|_| TriageError::Config("bad 'widths' metadata".into()))).collect::<Result<_>>()?;
    let act = Activation::parse(&get("activation")?)?;
    let mut out = Vec::with_capacity(members);
    for k in 0..members {
        let mut layers = Vec::new();
        for (i, w) in widths.windows(2).enumerate() {
            let (weight, ws) = tensors::f32_tensor(&st, &format!("members.{k}.layers.{i}.weight"), path)?;
            let (bias, _) = tensors::f32_tensor(&st, &format!("members.{k}.layers.{i}.bias"), path)?;
            if ws != [w[0], w[1]] {
                return Err(TriageError::Shape(format!("{}: member {k} layer {i} is {ws:?}, expected [{}, {}]", path.display(), w[0], w[1])));
            }
            let activation = if i + 2 == widths.len() { Activation::Identity } else { act };
            layers.push(Dense { inputs: w[0], outputs: w[1], weight, bias, activation });
        }
        out.push(Mlp {
            input_norm: Some(Standardize::from_mean_std(&in_mean, &in_std, 1e-6, None)),
            layers,
            output_denorm: Some(Destandardize { scale: out_std.clone(), shift: out_mean.clone() }),
        });
    }
    let m = Mlp { ..out[0].clone() };
    m.validate("ensemble member 0")?;
    Ok(out)
}

/// R^2 per dim of predictions against targets (`n x d` each).
pub fn r2_per_dim(pred: &[f32], target: &[f32], d: usize) -> Vec<f64> {
    let n = target.len() / d;
    (0..d)
        .map(|j| {
            let mean = (0..n).map(|i| target[i * d + j] as f64).sum::<f64>() / n as f64;
            let tot: f64 = (0..n).map(|i| (target[i * d + j] as f64 - mean).powi(2)).sum();
            let res: f64 = (0..n).map(|i| (target[i * d + j] as f64 - pred[i * d + j] as f64).powi(2)).sum();
            if tot <= 0.0 {
                f64::NEG_INFINITY
            } else {
                1.0 - res / tot
            }
        })
        .collect()
}

/// The reliable dims: R^2 above `min`.
pub fn reliable_dims(r2: &[f64], min: f64) -> Vec<usize> {
    r2.iter().enumerate().filter(|(_, r)| **r > min).map(|(j, _)| j).collect()
}
