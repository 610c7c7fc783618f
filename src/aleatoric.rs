//! The aleatoric model: a Gaussian over the active observation dims, fitted in f64.

use crate::error::{Result, TriageError};
use crate::model::ObservationModel;

/// Dims whose variance is at most this are constant and dropped from A.
pub const ACTIVE_EPS: f64 = 1e-10;
/// Ridge added to the covariance.
pub const LAMBDA: f64 = 1e-6;

/// Fits the model to `rows` observations of width `dim`: A = dims with variance above
/// [`ACTIVE_EPS`], mean and 1/N covariance in f64, Cholesky of `cov + lambda I`.
pub fn fit(data: &[f32], dim: usize, lambda: f64) -> Result<ObservationModel> {
    if dim == 0 || !data.len().is_multiple_of(dim) || data.len() < 2 * dim {
        return Err(TriageError::Shape(format!("aleatoric fit: {} values do not form at least two rows of {dim}", data.len())));
    }
    if data.iter().any(|v| !v.is_finite()) {
        return Err(TriageError::Numeric("aleatoric fit: the calibration data contain NaN or infinity".into()));
    }
    let n = data.len() / dim;
    let mut mean = vec![0.0f64; dim];
    for row in data.chunks_exact(dim) {
        for (m, v) in mean.iter_mut().zip(row) {
            *m += *v as f64;
        }
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    let mut var = vec![0.0f64; dim];
    for row in data.chunks_exact(dim) {
        for j in 0..dim {
            var[j] += (row[j] as f64 - mean[j]).powi(2);
        }
    }
    var.iter_mut().for_each(|v| *v /= n as f64);
    let active: Vec<usize> = (0..dim).filter(|&j| var[j] > ACTIVE_EPS).collect();
    if active.is_empty() {
        return Err(TriageError::Numeric("aleatoric fit: every observation dim is constant".into()));
    }
    let d = active.len();
    let mut cov = vec![0.0f64; d * d];
    let mut c = vec![0.0f64; d];
    for row in data.chunks_exact(dim) {
        for (i, &a) in active.iter().enumerate() {
            c[i] = row[a] as f64 - mean[a];
        }
        for i in 0..d {
            let ci = c[i];
            for j in 0..=i {
                cov[i * d + j] += ci * c[j];
            }
        }
    }
    for i in 0..d {
        for j in 0..=i {
            let v = cov[i * d + j] / n as f64;
            cov[i * d + j] = v;
            cov[j * d + i] = v;
        }
    }
    let mu: Vec<f64> = active.iter().map(|&a| mean[a]).collect();
    ObservationModel::from_covariance(active, mu, &cov, lambda)
}

/// The q-quantile (linear interpolation between order statistics) of finite values.
pub fn quantile(values: &[f32], q: f64) -> Result<f32> {
    let mut v: Vec<f32> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return Err(TriageError::Numeric("quantile of no finite values".into()));
    }
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    let f = (pos - lo as f64) as f32;
    Ok(v[lo] * (1.0 - f) + v[hi] * f)
}
