//! The perturbation suite's report, for an experiment whose conditions are single perturbations
//! at several severities (`experiments/perturbations.toml`): success against severity per
//! family and method, the areas under those curves with paired differences, which score each
//! perturbation trips (attribution), and what the recovery recovers.

use crate::evaluate::{Cell, Experiment};
use crate::method::Method;
use crate::perturb::{Condition, Family};
use crate::report::{pct, Curve};
use std::fmt::Write;

/// How far a severity takes a family from nominal: |ln k| for the families that scale a
/// quantity (neutral 1: friction 0.1 is further than 0.5, gain 0.5 and 2 are as far), k for
/// the others.
fn deviation(f: &Family, k: f32) -> f32 {
    if f.multiplies {
        k.ln().abs()
    } else {
        k
    }
}

/// The families of the experiment's single-perturbation conditions, in the registry's order,
/// each with its (severity, condition name) from the mildest to the most severe.
pub fn families(exp: &Experiment) -> Vec<(&'static Family, Vec<(f32, String)>)> {
    let mut out: Vec<(&'static Family, Vec<(f32, String)>)> = Vec::new();
    for f in &crate::perturb::FAMILIES {
        let mut pts: Vec<(f32, String)> = exp
            .conditions
            .iter()
            .filter_map(|c| Condition::parse(c).ok())
            .filter_map(|c| c.family_severity().filter(|(g, _)| g.name == f.name).map(|(_, k)| (k, c.name.clone())))
            .collect();
        if pts.is_empty() {
            continue;
        }
        pts.sort_by(|a, b| deviation(f, a.0).total_cmp(&deviation(f, b.0)).then(a.0.total_cmp(&b.0)));
        out.push((f, pts));
    }
    out
}

/// The paper's form's cell of a method, condition and alpha.
fn cell<'a>(cells: &'a [Cell], m: Method, cond: &str, alpha: f32) -> Option<&'a Cell> {
    crate::report::find(cells, "paper", m, cond, alpha)
}

/// A family's curve for a method: the nominal point (where the experiment has it) and each
/// severity, with the cells.
fn curve<'a>(exp: &Experiment, cells: &'a [Cell], f: &Family, pts: &[(f32, String)], m: Method) -> Vec<(f32, &'a Cell)> {
    let alpha = exp.alphas[0];
    let mut out = Vec::new();
    if let Some(c) = cell(cells, m, "nominal", alpha) {
        out.push((f.neutral, c));
    }
    for (k, name) in pts {
        if let Some(c) = cell(cells, m, name, alpha) {
            out.push((*k, c));
        }
    }
    out
}

/// An episode's area under a curve: the trapezoids over the points at equal spacing, divided by
/// their span (a mean success in [0, 1]; an invalid episode counts as a failure).
fn episode_areas(points: &[&Cell]) -> Option<Vec<f64>> {
    let n = points.first()?.per_episode.len();
    if points.len() < 2 || points.iter().any(|c| c.per_episode.len() != n) || n == 0 {
        return None;
    }
    let bytes: Vec<&[u8]> = points.iter().map(|c| c.per_episode.as_bytes()).collect();
    Some(
        (0..n)
            .map(|e| {
                let y: Vec<f64> = bytes.iter().map(|b| (b[e] == b'1') as u8 as f64).collect();
                y.windows(2).map(|w| (w[0] + w[1]) / 2.0).sum::<f64>() / (y.len() - 1) as f64
            })
            .collect(),
    )
}

/// Mean and 95% normal interval of a paired difference over episodes.
fn mean_ci(d: &[f64]) -> (f64, f64, f64) {
    let n = d.len() as f64;
    let mean = d.iter().sum::<f64>() / n;
    let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    let h = 1.959963984540054 * (var / n).sqrt();
    (mean, mean - h, mean + h)
}

/// One SVG per family: success against severity, a line per method with its 95% interval.
pub fn plots(exp: &Experiment, cells: &[Cell]) -> Vec<(String, String)> {
    families(exp)
        .into_iter()
        .map(|(f, pts)| {
            let curves: Vec<Curve> = exp
                .methods
                .iter()
                .map(|&m| Curve {
                    label: m.label().to_string(),
                    points: curve(exp, cells, f, &pts, m).iter().map(|(k, c)| (*k as f64, c.success_rate, c.ci95.0, c.ci95.1)).collect(),
                })
                .filter(|c| !c.points.is_empty())
                .collect();
            let title = format!("{}: success against severity, 95% intervals", f.name);
            (format!("severity_{}.svg", f.name), crate::report::curve_plot(&title, f.parameter, &curves))
        })
        .collect()
}

/// The suite's sections of summary.md; empty where the experiment has no perturbation family.
pub fn summary(exp: &Experiment, cells: &[Cell]) -> String {
    let fams = families(exp);
    if fams.is_empty() {
        return String::new();
    }
    let alpha = exp.alphas[0];
    let mut s = String::new();
    let _ = writeln!(s, "\n## The perturbation suite (alpha = {alpha})\n");
    let _ = writeln!(s, "Success (%) against severity, one plot per family (`severity_<family>.svg`); the nominal cells are each family's first point.\n");
    // areas under the severity curves
    let _ = writeln!(
        s,
        "### Area under the severity curve\n\nPer episode, the trapezoids over the family's points from nominal to the most severe (for the families that scale a quantity, by |ln k|) at equal spacing, over their span: a mean success in %. Paired differences over the same episodes, with 95% normal intervals.\n"
    );
    let _ = writeln!(s, "| family | method | area | - Vanilla | - Total-U |");
    let _ = writeln!(s, "|---|---|---:|---:|---:|");
    for (f, pts) in &fams {
        let area = |m: Method| -> Option<Vec<f64>> { episode_areas(&curve(exp, cells, f, pts, m).iter().map(|(_, c)| *c).collect::<Vec<_>>()) };
        let base_v = area(Method::Vanilla);
        let base_t = area(Method::TotalU);
        for &m in &exp.methods {
            let Some(a) = area(m) else { continue };
            let dv = if m == Method::Vanilla { "-".into() } else { diff_against(&a, &base_v) };
            let dt = if m == Method::TotalU { "-".into() } else { diff_against(&a, &base_t) };
            let _ = writeln!(s, "| {} | {} | {} | {dv} | {dt} |", f.name, m.label(), pct(a.iter().sum::<f64>() / a.len() as f64));
        }
    }
    // attribution
    let nominal = cell(cells, Method::Vanilla, "nominal", alpha);
    let _ = writeln!(
        s,
        "\n### Which score each perturbation trips\n\nVanilla's cells (no intervention): the share of steps on which alea exceeds tau_alea and epis exceeds tau_epis, and their rise over the nominal cell's. The expected score is alea for sensor families and out-of-distribution starts, epis for dynamics and actuator families; the attribution holds where the expected score rises by at least 2 points and by more than the other.\n"
    );
    let _ = writeln!(s, "| family | severity | alea % | epis % | alea rise | epis rise | expected | holds |");
    let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|---|---|");
    let (mut held, mut total) = (0, 0);
    for (f, pts) in &fams {
        for (k, name) in pts {
            let Some(c) = cell(cells, Method::Vanilla, name, alpha) else { continue };
            let (a0, e0) = nominal.map_or((0.0, 0.0), |n| (n.alea_trigger_rate, n.epis_trigger_rate));
            let (da, de) = (c.alea_trigger_rate - a0, c.epis_trigger_rate - e0);
            let expected = f.group.expected_score();
            let (want, other) = if expected == "alea" { (da, de) } else { (de, da) };
            let holds = want >= 0.02 && want > other;
            total += 1;
            held += holds as usize;
            let _ = writeln!(
                s,
                "| {} | {k} | {} | {} | {:+.1} | {:+.1} | {expected} | {} |",
                f.name,
                pct(c.alea_trigger_rate),
                pct(c.epis_trigger_rate),
                100.0 * da,
                100.0 * de,
                if holds { "yes" } else { "no" }
            );
        }
    }
    if total > 0 {
        let _ = writeln!(s, "\nThe attribution holds for {held} of {total} perturbations.");
    }
    // recovery errors
    let rec = [Method::RecoveryOnly, Method::Decomposed, Method::TotalU].into_iter().find(|m| exp.methods.contains(m));
    if let Some(m) = rec {
        let _ = writeln!(
            s,
            "\n### What the recovery recovers (`{}` recovery, {}'s cells)\n\nRMS error against the clean observation over the sensed entries and every step, of the raw reading and of the recovered one.\n",
            exp.recovery,
            m.label()
        );
        let _ = writeln!(s, "| family | severity | raw RMS error | recovered RMS error |");
        let _ = writeln!(s, "|---|---:|---:|---:|");
        for (f, pts) in fams.iter().filter(|(f, _)| f.group == crate::perturb::Group::Sensor) {
            for (k, name) in pts {
                let Some(c) = cell(cells, m, name, alpha) else { continue };
                let fmt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
                let _ = writeln!(s, "| {} | {k} | {} | {} |", f.name, fmt(c.raw_rms_error), fmt(c.recovered_rms_error));
            }
        }
    }
    s
}

/// `a - b` per episode, as a mean with its 95% interval in points; `-` without `b`.
fn diff_against(a: &[f64], b: &Option<Vec<f64>>) -> String {
    match b {
        Some(b) if b.len() == a.len() => {
            let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
            let (mean, lo, hi) = mean_ci(&d);
            format!("{:+.1} [{:+.1}, {:+.1}]", 100.0 * mean, 100.0 * lo, 100.0 * hi)
        }
        _ => "-".to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The area of an episode against its closed form, and a paired difference's interval
    /// against the normal formula.
    #[test]
    fn areas_and_paired_differences() {
        let mk = |s: &str| Cell { per_episode: s.to_string(), ..blank() };
        let (a, b, c) = (mk("110"), mk("100"), mk("011"));
        // episode 0: 1,1,0 -> (1 + 0.5) / 2 = 0.75; episode 1: 1,0,1 -> (0.5 + 0.5) / 2 = 0.5; episode 2: 0,0,1 -> 0.25
        assert_eq!(episode_areas(&[&a, &b, &c]).unwrap(), vec![0.75, 0.5, 0.25]);
        assert!(episode_areas(&[&a]).is_none() && episode_areas(&[&a, &mk("10")]).is_none());
        let (mean, lo, hi) = mean_ci(&[1.0, 0.0, 1.0, 0.0]);
        let h = 1.959963984540054 * (1.0f64 / 3.0 / 4.0).sqrt();
        assert!((mean - 0.5).abs() < 1e-12 && (lo - (0.5 - h)).abs() < 1e-12 && (hi - (0.5 + h)).abs() < 1e-12);
    }

    fn blank() -> Cell {
        serde_json::from_value(serde_json::json!({
            "key": {"method": "vanilla", "condition": "nominal", "alpha": 0.3},
            "episodes": 0, "successes": 0, "invalid": 0, "success_rate": 0.0, "ci95": [0.0, 1.0],
            "alea_trigger_rate": 0.0, "epis_trigger_rate": 0.0, "recovery_rate": 0.0, "dampening_rate": 0.0,
            "pearson_r": 0.0, "steps_recorded": 0, "moments": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], "hist2d": [], "heights": [],
            "wall_s": 0.0, "env_steps_per_s": 0.0, "tau_alea": 0.0, "tau_epis": 0.0
        }))
        .unwrap()
    }

    #[test]
    fn families_sort_their_severities_and_skip_compounds() {
        let exp: Experiment = toml::from_str(
            "name = 'x'\nmethods = ['vanilla']\nconditions = ['nominal', 'occlusion0.5', 'occlusion0.1', 'mass2', 'sensor+mass2', 'friction0.1', 'friction0.5', 'gain2', 'gain0.75', 'gain0.5']\n",
        )
        .unwrap();
        let f = families(&exp);
        let names: Vec<&str> = f.iter().map(|(f, _)| f.name).collect();
        assert_eq!(names, ["occlusion", "mass", "friction", "gain"]);
        let ks = |i: usize| f[i].1.iter().map(|(k, _)| *k).collect::<Vec<_>>();
        assert_eq!(ks(0), vec![0.1, 0.5]);
        assert_eq!(ks(2), vec![0.5, 0.1], "friction: further from 1 is more severe");
        assert_eq!(ks(3), vec![0.75, 0.5, 2.0]);
    }
}
