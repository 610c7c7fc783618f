//! Network and density-model descriptions shared by every scoring backend.
//!
//! These are plain host-side values: weights in `f32`, the Gaussian observation model in `f64`.
//! A backend is configured once from an [`EngineSpec`] and then only sees batches.

use crate::error::{Result, TriageError};
use serde::{Deserialize, Serialize};

/// Element-wise activation of a dense layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Identity,
    Relu,
    Elu,
    Silu,
    Tanh,
}

impl Activation {
    /// The code the WGSL kernels use for this activation.
    pub fn code(self) -> u32 {
        match self {
            Activation::Identity => 0,
            Activation::Relu => 1,
            Activation::Elu => 2,
            Activation::Silu => 3,
            Activation::Tanh => 4,
        }
    }

    /// Applies the activation to one value (the CPU reference).
    #[inline]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::Identity => x,
            Activation::Relu => x.max(0.0),
            Activation::Elu => {
                if x > 0.0 {
                    x
                } else {
                    x.exp_m1()
                }
            }
            Activation::Silu => x / (1.0 + (-x).exp()),
            Activation::Tanh => x.tanh(),
        }
    }

    /// Parses a name such as `elu` (used by configs and manifests).
    pub fn parse(name: &str) -> Result<Self> {
        Ok(match name.to_ascii_lowercase().as_str() {
            "identity" | "linear" | "none" => Activation::Identity,
            "relu" => Activation::Relu,
            "elu" => Activation::Elu,
            "silu" | "swish" => Activation::Silu,
            "tanh" => Activation::Tanh,
            other => return Err(TriageError::Config(format!("unknown activation '{other}': use one of identity, relu, elu, silu, tanh"))),
        })
    }
}

/// One dense layer `y = act(x W + b)`, `weight` row-major `[inputs x outputs]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    pub inputs: usize,
    pub outputs: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub activation: Activation,
}

impl Dense {
    /// Checks that the weight and bias lengths match the stated shape.
    pub fn validate(&self, what: &str) -> Result<()> {
        if self.inputs == 0 || self.outputs == 0 {
            return Err(TriageError::Shape(format!("{what}: a layer of shape {}x{}", self.inputs, self.outputs)));
        }
        if self.weight.len() != self.inputs * self.outputs {
            return Err(TriageError::Shape(format!(
                "{what}: weight has {} values, expected {} x {} = {}",
                self.weight.len(),
                self.inputs,
                self.outputs,
                self.inputs * self.outputs
            )));
        }
        if self.bias.len() != self.outputs {
            return Err(TriageError::Shape(format!("{what}: bias has {} values, expected {}", self.bias.len(), self.outputs)));
        }
        if self.weight.iter().chain(&self.bias).any(|v| !v.is_finite()) {
            return Err(TriageError::Shape(format!("{what}: weights contain NaN or infinity")));
        }
        Ok(())
    }
}

/// Per-dimension affine map `y = (x - shift) * scale`, optionally clipped to `[-clip, clip]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Standardize {
    pub shift: Vec<f32>,
    pub scale: Vec<f32>,
    pub clip: Option<f32>,
}

impl Standardize {
    /// From a mean and standard deviation (`scale = 1 / max(std, eps)`).
    pub fn from_mean_std(mean: &[f32], std: &[f32], eps: f32, clip: Option<f32>) -> Self {
        Standardize { shift: mean.to_vec(), scale: std.iter().map(|s| 1.0 / s.max(eps)).collect(), clip }
    }

    #[inline]
    pub fn apply(&self, j: usize, x: f32) -> f32 {
        let v = (x - self.shift[j]) * self.scale[j];
        match self.clip {
            Some(c) => v.clamp(-c, c),
            None => v,
        }
    }
}

/// Output de-standardisation `y = y' * scale + shift`.
#[derive(Debug, Clone, PartialEq)]
pub struct Destandardize {
    pub scale: Vec<f32>,
    pub shift: Vec<f32>,
}

/// A multilayer perceptron with optional input standardisation and output de-standardisation.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    pub input_norm: Option<Standardize>,
    pub layers: Vec<Dense>,
    pub output_denorm: Option<Destandardize>,
}

impl Mlp {
    pub fn inputs(&self) -> usize {
        self.layers.first().map(|l| l.inputs).unwrap_or(0)
    }
    pub fn outputs(&self) -> usize {
        self.layers.last().map(|l| l.outputs).unwrap_or(0)
    }
    /// Multiply-accumulates per input row.
    pub fn macs_per_row(&self) -> usize {
        self.layers.iter().map(|l| l.inputs * l.outputs).sum()
    }

    /// Checks the chain of shapes and the normalisation lengths.
    pub fn validate(&self, what: &str) -> Result<()> {
        if self.layers.is_empty() {
            return Err(TriageError::Shape(format!("{what}: an MLP with no layers")));
        }
        for (i, l) in self.layers.iter().enumerate() {
            l.validate(&format!("{what} layer {i}"))?;
            if i > 0 && self.layers[i - 1].outputs != l.inputs {
                return Err(TriageError::Shape(format!("{what}: layer {} outputs {} but layer {i} takes {}", i - 1, self.layers[i - 1].outputs, l.inputs)));
            }
        }
        if let Some(n) = &self.input_norm {
            if n.shift.len() != self.inputs() || n.scale.len() != self.inputs() {
                return Err(TriageError::Shape(format!(
                    "{what}: input normalisation has {}/{} values for {} inputs",
                    n.shift.len(),
                    n.scale.len(),
                    self.inputs()
                )));
            }
        }
        if let Some(n) = &self.output_denorm {
            if n.shift.len() != self.outputs() || n.scale.len() != self.outputs() {
                return Err(TriageError::Shape(format!(
                    "{what}: output de-standardisation has {}/{} values for {} outputs",
                    n.shift.len(),
                    n.scale.len(),
                    self.outputs()
                )));
            }
        }
        Ok(())
    }

    /// The same MLP with only the outputs `cols` (in that order, repeats allowed): the last
    /// layer's columns and the output de-standardisation picked out; the hidden layers shared
    /// by copy. Output `c` of the result is output `cols[c]` of `self`.
    pub fn select_outputs(&self, cols: &[usize]) -> Mlp {
        let mut m = self.clone();
        if let Some(last) = m.layers.last_mut() {
            let n = last.outputs;
            last.weight = last.weight.chunks_exact(n).flat_map(|row| cols.iter().map(|&j| row[j])).collect();
            last.bias = cols.iter().map(|&j| last.bias[j]).collect();
            last.outputs = cols.len();
        }
        if let Some(d) = m.output_denorm.as_mut() {
            d.scale = cols.iter().map(|&j| d.scale[j]).collect();
            d.shift = cols.iter().map(|&j| d.shift[j]).collect();
        }
        m
    }

    /// A randomly initialised MLP (uniform fan-in scaling), used by tests and benchmarks.
    pub fn random(widths: &[usize], hidden: Activation, output: Activation, rng: &mut impl rand::Rng) -> Self {
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let bound = (3.0 / w[0] as f32).sqrt();
                Dense {
                    inputs: w[0],
                    outputs: w[1],
                    weight: (0..w[0] * w[1]).map(|_| rng.gen_range(-bound..bound)).collect(),
                    bias: (0..w[1]).map(|_| rng.gen_range(-0.1..0.1)).collect(),
                    activation: if i + 2 == widths.len() { output } else { hidden },
                }
            })
            .collect();
        Mlp { input_norm: None, layers, output_denorm: None }
    }
}

/// The Gaussian density model of observations over the active dims A.
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationModel {
    /// Indices of the active dims in the full observation.
    pub active: Vec<usize>,
    /// Mean over A, f64.
    pub mean: Vec<f64>,
    /// Lower Cholesky factor L of Sigma (Sigma = L L^T), row-major `[|A| x |A|]`, f64.
    pub chol: Vec<f64>,
}

impl ObservationModel {
    pub fn dim(&self) -> usize {
        self.active.len()
    }

    /// Builds the model from a mean and a covariance (f64), factorising `cov + lambda I`.
    pub fn from_covariance(active: Vec<usize>, mean: Vec<f64>, cov: &[f64], lambda: f64) -> Result<Self> {
        let d = active.len();
        if mean.len() != d || cov.len() != d * d {
            return Err(TriageError::Shape(format!("observation model: {} active dims but mean has {} and covariance {} values", d, mean.len(), cov.len())));
        }
        let m = nalgebra::DMatrix::from_row_slice(d, d, cov) + nalgebra::DMatrix::identity(d, d) * lambda;
        let chol = nalgebra::linalg::Cholesky::new(m)
            .ok_or_else(|| TriageError::Numeric("observation covariance is not positive definite even after regularisation".into()))?;
        let l = chol.l();
        let mut rows = Vec::with_capacity(d * d);
        for i in 0..d {
            for j in 0..d {
                rows.push(l[(i, j)]);
            }
        }
        Ok(ObservationModel { active, mean, chol: rows })
    }

    /// The whitening matrix W = L^-1 (lower triangular, row-major), computed in f64.
    pub fn whitening(&self) -> Vec<f64> {
        let d = self.dim();
        let l = nalgebra::DMatrix::from_row_slice(d, d, &self.chol);
        let inv = l.solve_lower_triangular(&nalgebra::DMatrix::identity(d, d)).expect("validated Cholesky factor has a non-zero diagonal");
        let mut rows = Vec::with_capacity(d * d);
        for i in 0..d {
            for j in 0..d {
                rows.push(inv[(i, j)]);
            }
        }
        rows
    }

    pub fn validate(&self, obs_dim: usize) -> Result<()> {
        let d = self.dim();
        if d == 0 {
            return Err(TriageError::Shape("observation model has no active dims".into()));
        }
        if let Some(&bad) = self.active.iter().find(|&&a| a >= obs_dim) {
            return Err(TriageError::Shape(format!("observation model: active dim {bad} is outside the {obs_dim}-dim observation")));
        }
        if self.active.windows(2).any(|w| w[0] >= w[1]) {
            return Err(TriageError::Shape("observation model: active dims must be strictly increasing".into()));
        }
        if self.mean.len() != d || self.chol.len() != d * d {
            return Err(TriageError::Shape(format!(
                "observation model: {} active dims but mean has {} and Cholesky factor {} values",
                d,
                self.mean.len(),
                self.chol.len()
            )));
        }
        for i in 0..d {
            let v = self.chol[i * d + i];
            if !(v.is_finite() && v > 0.0) {
                return Err(TriageError::Numeric(format!("observation model: Cholesky diagonal {i} is {v}, not a positive number")));
            }
        }
        if self.mean.iter().chain(&self.chol).any(|v| !v.is_finite()) {
            return Err(TriageError::Numeric("observation model contains NaN or infinity".into()));
        }
        Ok(())
    }
}

/// Everything a scoring backend is configured with, once per run.
#[derive(Debug, Clone, PartialEq)]
pub struct EngineSpec {
    /// Full observation width (36 for the lift task).
    pub obs_dim: usize,
    /// Action width (8 for the lift task).
    pub act_dim: usize,
    /// Aleatoric model over the active dims A.
    pub obs_model: ObservationModel,
    /// K forward-dynamics members: input `[o_A, a]` (|A| + act_dim), output Delta o_A (|A|),
    /// de-standardised to original units by each member's `output_denorm`.
    pub ensemble: Vec<Mlp>,
    /// Reliable output dims G (indices into 0..|A|).
    pub reliable: Vec<usize>,
    /// The frozen policy: input the full observation, output `act_dim` actions.
    pub policy: Mlp,
}

impl EngineSpec {
    /// The distinct dims of A that G lists, ascending: the ensemble outputs that the epistemic
    /// score reads.
    pub fn reliable_outputs(&self) -> Vec<usize> {
        let mut cols = self.reliable.clone();
        cols.sort_unstable();
        cols.dedup();
        cols
    }

    /// Checks every shape against every other; a backend refuses a spec that fails this.
    pub fn validate(&self) -> Result<()> {
        self.obs_model.validate(self.obs_dim)?;
        let a = self.obs_model.dim();
        if self.ensemble.is_empty() {
            return Err(TriageError::Shape("the ensemble has no members".into()));
        }
        for (k, m) in self.ensemble.iter().enumerate() {
            let what = format!("ensemble member {k}");
            m.validate(&what)?;
            if m.inputs() != a + self.act_dim || m.outputs() != a {
                return Err(TriageError::Shape(format!(
                    "{what}: maps {} -> {}, expected (|A| + act) = {} -> |A| = {}",
                    m.inputs(),
                    m.outputs(),
                    a + self.act_dim,
                    a
                )));
            }
            let first = &self.ensemble[0];
            let same = m.layers.len() == first.layers.len()
                && m.layers.iter().zip(&first.layers).all(|(x, y)| x.inputs == y.inputs && x.outputs == y.outputs && x.activation == y.activation)
                && m.input_norm.is_some() == first.input_norm.is_some()
                && m.output_denorm.is_some() == first.output_denorm.is_some();
            if !same {
                return Err(TriageError::Shape(format!("{what}: its architecture differs from member 0")));
            }
        }
        if self.reliable.is_empty() {
            return Err(TriageError::Shape("no reliable dims G: the epistemic score would be undefined".into()));
        }
        if let Some(&bad) = self.reliable.iter().find(|&&g| g >= a) {
            return Err(TriageError::Shape(format!("reliable dim {bad} is outside the {a} active dims")));
        }
        self.policy.validate("policy")?;
        if self.policy.inputs() != self.obs_dim || self.policy.outputs() != self.act_dim {
            return Err(TriageError::Shape(format!(
                "policy maps {} -> {}, expected {} -> {}",
                self.policy.inputs(),
                self.policy.outputs(),
                self.obs_dim,
                self.act_dim
            )));
        }
        Ok(())
    }

    /// Multiply-accumulates per environment of each pass: (aleatoric, ensemble, policy), every
    /// output of every layer counted (the GPU's head of the scores alone computes only G's
    /// outputs, so a rate from these counts is the model's work per second, not the kernels').
    pub fn macs_per_env(&self) -> (usize, usize, usize) {
        let a = self.obs_model.dim();
        let alea = a * (a + 1) / 2 + a;
        let ens: usize = self.ensemble.iter().map(|m| m.macs_per_row()).sum();
        (alea, ens, self.policy.macs_per_row())
    }

    /// A spec that only runs `policy` (for rollouts before calibration): a placeholder
    /// identity observation model over dim 0 and a one-layer zero ensemble.
    pub fn policy_only(policy: Mlp) -> Self {
        let obs_dim = policy.inputs();
        let act_dim = policy.outputs();
        let member = Mlp {
            input_norm: None,
            layers: vec![Dense { inputs: 1 + act_dim, outputs: 1, weight: vec![0.0; 1 + act_dim], bias: vec![0.0], activation: Activation::Identity }],
            output_denorm: None,
        };
        EngineSpec {
            obs_dim,
            act_dim,
            obs_model: ObservationModel { active: vec![0], mean: vec![0.0], chol: vec![1.0] },
            ensemble: vec![member],
            reliable: vec![0],
            policy,
        }
    }

    /// A random spec of the given shapes, for tests and benchmarks.
    pub fn random(shape: &SpecShape, rng: &mut impl rand::Rng) -> Self {
        use rand_distr::{Distribution, StandardNormal};
        let active: Vec<usize> = (0..shape.obs_dim).filter(|j| !shape.inactive.contains(j)).collect();
        let d = active.len();
        // A random SPD covariance: B B^T / d + diag.
        let b: Vec<f64> = (0..d * d).map(|_| StandardNormal.sample(rng)).collect();
        let mut cov = vec![0.0; d * d];
        for i in 0..d {
            for j in 0..d {
                let mut s = 0.0;
                for k in 0..d {
                    s += b[i * d + k] * b[j * d + k];
                }
                cov[i * d + j] = s / d as f64 * 0.04 + if i == j { 0.01 } else { 0.0 };
            }
        }
        let mean: Vec<f64> = (0..d).map(|_| rng.gen_range(-0.5..0.5)).collect();
        let obs_model = ObservationModel::from_covariance(active, mean, &cov, 1e-6).expect("random SPD");
        let mut widths = vec![d + shape.act_dim];
        widths.extend(&shape.ensemble_hidden);
        widths.push(d);
        let ensemble = (0..shape.members)
            .map(|_| {
                let mut m = Mlp::random(&widths, shape.ensemble_act, Activation::Identity, rng);
                m.input_norm = Some(Standardize {
                    shift: (0..d + shape.act_dim).map(|_| rng.gen_range(-0.2..0.2)).collect(),
                    scale: (0..d + shape.act_dim).map(|_| rng.gen_range(0.5..2.0)).collect(),
                    clip: None,
                });
                m.output_denorm = Some(Destandardize {
                    scale: (0..d).map(|_| rng.gen_range(0.01..0.1)).collect(),
                    shift: (0..d).map(|_| rng.gen_range(-0.01..0.01)).collect(),
                });
                m
            })
            .collect();
        let mut pw = vec![shape.obs_dim];
        pw.extend(&shape.policy_hidden);
        pw.push(shape.act_dim);
        let mut policy = Mlp::random(&pw, shape.policy_act, Activation::Identity, rng);
        policy.input_norm = Some(Standardize {
            shift: (0..shape.obs_dim).map(|_| rng.gen_range(-0.2..0.2)).collect(),
            scale: (0..shape.obs_dim).map(|_| rng.gen_range(0.5..2.0)).collect(),
            clip: Some(5.0),
        });
        let reliable = (0..d).filter(|j| j % 4 != 3).collect();
        EngineSpec { obs_dim: shape.obs_dim, act_dim: shape.act_dim, obs_model, ensemble, reliable, policy }
    }
}

/// Shapes for a random [`EngineSpec`]; `Default` is the task's default shapes.
#[derive(Debug, Clone)]
pub struct SpecShape {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Dims left out of A.
    pub inactive: Vec<usize>,
    pub members: usize,
    pub ensemble_hidden: Vec<usize>,
    pub ensemble_act: Activation,
    pub policy_hidden: Vec<usize>,
    pub policy_act: Activation,
}

impl Default for SpecShape {
    /// 36-dim observation with 35 active dims, 8-dim action, K = 5 members of 2 x 256 (SiLU),
    /// policy 36-256-128-64-8 ELU.
    fn default() -> Self {
        SpecShape {
            obs_dim: 36,
            act_dim: 8,
            inactive: vec![24],
            members: 5,
            ensemble_hidden: vec![256, 256],
            ensemble_act: Activation::Silu,
            policy_hidden: vec![256, 128, 64],
            policy_act: Activation::Elu,
        }
    }
}
