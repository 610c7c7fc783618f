//! The frozen policy's robustness: Vanilla's success against sensor noise, mass and friction
//! severities, and Dampen-only's against alpha, for one or more policies side by side, from an
//! experiment file (`experiments/robustness.toml`). No uncertainty score is computed.

use crate::error::{Result, TriageError};
use crate::report::{curve_plot, Curve};
use crate::rollout::{Condition, Outcome};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// A policy to measure, by path (its manifest beside it), with the label its curves carry.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyEntry {
    pub label: String,
    pub path: PathBuf,
}

/// A robustness experiment: every policy at every point of every axis.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobustnessExperiment {
    /// Results go to `<results root>/<name>/`.
    pub name: String,
    pub policies: Vec<PolicyEntry>,
    /// Sensor noise at k x the task's sigmas (`sensor<k>`; 0 is nominal).
    pub sensor: Vec<f32>,
    /// Dampen-only at alpha under nominal physics (every action scaled by 1 - alpha).
    pub alpha: Vec<f32>,
    /// Cube mass x k (`mass<k>`).
    pub mass: Vec<f32>,
    /// Cube friction x k (`friction<k>`).
    pub friction: Vec<f32>,
    pub episodes: usize,
    pub envs: usize,
    pub steps: usize,
    pub seed: u64,
}

/// One point of an axis: the condition and alpha it runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub axis: String,
    pub value: f32,
    pub condition: String,
    pub alpha: f32,
}

/// A measured point of one policy.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Measured {
    pub policy: String,
    pub point: Point,
    pub episodes: usize,
    pub successes: usize,
    pub invalid: usize,
    pub success_rate: f64,
    pub ci95: (f64, f64),
    pub env_steps_per_s: f64,
}

impl Measured {
    pub fn new(policy: &str, point: &Point, o: &Outcome) -> Self {
        Measured {
            policy: policy.to_string(),
            point: point.clone(),
            episodes: o.episodes,
            successes: o.successes,
            invalid: o.invalid,
            success_rate: o.success_rate,
            ci95: o.ci95,
            env_steps_per_s: o.env_steps_per_s,
        }
    }
}

/// The axes in report order: name, the severity's meaning, and how a value becomes a point.
const AXES: [(&str, &str); 4] = [
    ("sensor", "sensor noise, x the task's sigmas"),
    ("alpha", "dampening alpha (every action x (1 - alpha))"),
    ("mass", "cube mass, x nominal"),
    ("friction", "cube friction, x nominal"),
];

impl RobustnessExperiment {
    /// Reads and checks an experiment file.
    pub fn load(path: &Path) -> Result<Self> {
        crate::evaluate::load_toml(path, Self::validate)
    }

    pub fn validate(&self) -> Result<()> {
        crate::evaluate::check_name(&self.name)?;
        if self.policies.is_empty() {
            return Err(TriageError::Config("policies must name at least one policy".into()));
        }
        if self.episodes == 0 || self.envs == 0 || self.steps < 2 {
            return Err(TriageError::Config(format!(
                "episodes ({}) and envs ({}) must be at least 1 and steps ({}) at least 2",
                self.episodes, self.envs, self.steps
            )));
        }
        // (key, values, the test each must pass, what it must be)
        type Check<'a> = (&'a str, &'a [f32], fn(f32) -> bool, &'a str);
        let checks: [Check<'_>; 4] = [
            ("sensor", &self.sensor, |k| k.is_finite() && k >= 0.0, "finite and at least 0"),
            ("alpha", &self.alpha, |a| (0.0..1.0).contains(&a), "in [0, 1)"),
            ("mass", &self.mass, |k| k.is_finite() && k > 0.0, "finite and above 0"),
            ("friction", &self.friction, |k| k.is_finite() && k > 0.0, "finite and above 0"),
        ];
        for (key, values, ok, range) in checks {
            if let Some(v) = values.iter().find(|v| !ok(**v)) {
                return Err(TriageError::Config(format!("{key} = {v}: each value must be {range}")));
            }
        }
        Ok(())
    }

    /// Every point of every axis, in report order.
    pub fn points(&self) -> Vec<Point> {
        // a severity axis: `<axis><k>`, nominal at its neutral value
        let severity = |axis: &str, values: &[f32], neutral: f32| -> Vec<Point> {
            let condition = |k: f32| if k == neutral { "nominal".to_string() } else { format!("{axis}{k}") };
            values.iter().map(|&k| Point { axis: axis.into(), value: k, condition: condition(k), alpha: 0.0 }).collect()
        };
        let alpha = self.alpha.iter().map(|&a| Point { axis: "alpha".into(), value: a, condition: "nominal".into(), alpha: a });
        let mut v = severity("sensor", &self.sensor, 0.0);
        v.extend(alpha);
        v.extend(severity("mass", &self.mass, 1.0));
        v.extend(severity("friction", &self.friction, 1.0));
        v
    }

    /// The distinct (condition, alpha) runs the points need, each once.
    pub fn runs(&self) -> Result<Vec<(Condition, f32)>> {
        let mut runs: Vec<(Condition, f32)> = Vec::new();
        for p in self.points() {
            if !runs.iter().any(|(c, a)| c.name == p.condition && *a == p.alpha) {
                runs.push((Condition::parse(&p.condition)?, p.alpha));
            }
        }
        Ok(runs)
    }
}

/// Every point's row for one policy, from its runs' outcomes.
pub fn measured(exp: &RobustnessExperiment, policy: &str, outcomes: &[(Condition, f32, Outcome)]) -> Vec<Measured> {
    exp.points()
        .iter()
        .filter_map(|p| outcomes.iter().find(|(c, a, _)| c.name == p.condition && *a == p.alpha).map(|(_, _, o)| Measured::new(policy, p, o)))
        .collect()
}

/// The Markdown report: one table per axis, a column per policy.
pub fn summary(exp: &RobustnessExperiment, rows: &[Measured], machine: &str, command: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Robustness of the frozen policy: {}\n", exp.name);
    let _ = writeln!(
        s,
        "Made by `{command}` on {machine}, {}, {} episodes a point ({} parallel environments, {} steps, seed {}). Success %, \
         with the 95% Wilson interval, over the episodes the simulation carried (those it failed, a non-finite state or a cube the \
         solver threw, are counted after the interval); Vanilla, except on the alpha axis (Dampen-only, nominal physics).\n",
        crate::report::utc_date(),
        exp.episodes,
        exp.envs,
        exp.steps,
        exp.seed
    );
    for (axis, meaning) in AXES {
        let points: Vec<Point> = exp.points().into_iter().filter(|p| p.axis == axis).collect();
        if points.is_empty() {
            continue;
        }
        let _ = writeln!(s, "## {meaning}\n");
        let _ = write!(s, "| {axis} |");
        for p in &exp.policies {
            let _ = write!(s, " {} |", p.label);
        }
        let _ = writeln!(s, "\n|---:|{}", "---|".repeat(exp.policies.len()));
        for pt in &points {
            let _ = write!(s, "| {} |", pt.value);
            for p in &exp.policies {
                match rows.iter().find(|r| r.policy == p.label && r.point == *pt) {
                    Some(r) => {
                        let _ = write!(s, " {:.1} [{:.1}, {:.1}]", 100.0 * r.success_rate, 100.0 * r.ci95.0, 100.0 * r.ci95.1);
                        let _ = write!(s, "{} |", if r.invalid > 0 { format!(", {} invalid", r.invalid) } else { String::new() });
                    }
                    None => s.push_str(" - |"),
                }
            }
            s.push('\n');
        }
        s.push('\n');
    }
    s
}

/// The rows as CSV.
pub fn csv(rows: &[Measured]) -> String {
    let mut s = String::from("policy,axis,value,condition,alpha,episodes,successes,invalid,success_rate,ci95_low,ci95_high,env_steps_per_s\n");
    for r in rows {
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{:.6},{:.6},{:.6},{:.0}",
            r.policy,
            r.point.axis,
            r.point.value,
            r.point.condition,
            r.point.alpha,
            r.episodes,
            r.successes,
            r.invalid,
            r.success_rate,
            r.ci95.0,
            r.ci95.1,
            r.env_steps_per_s
        );
    }
    s
}

/// Writes robustness.json, robustness.csv, summary.md and one SVG per axis into `dir`.
pub fn write_all(dir: &Path, exp: &RobustnessExperiment, rows: &[Measured], machine: &str, command: &str) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| TriageError::Io { path: dir.display().to_string(), reason: e })?;
    let write = |name: &str, text: &str| crate::evaluate::write_atomic(&dir.join(name), text.as_bytes());
    let json = serde_json::json!({ "experiment": exp, "machine": machine, "date": crate::report::utc_date(), "command": command, "points": rows });
    write("robustness.json", &serde_json::to_string_pretty(&json).expect("serialisable"))?;
    write("robustness.csv", &csv(rows))?;
    write("summary.md", &summary(exp, rows, machine, command))?;
    for (axis, meaning) in AXES {
        let curves: Vec<Curve> = exp
            .policies
            .iter()
            .map(|p| Curve {
                label: p.label.clone(),
                points: rows
                    .iter()
                    .filter(|r| r.policy == p.label && r.point.axis == axis)
                    .map(|r| (r.point.value as f64, r.success_rate, r.ci95.0, r.ci95.1))
                    .collect(),
            })
            .filter(|c| !c.points.is_empty())
            .collect();
        if !curves.is_empty() {
            write(&format!("{axis}.svg"), &curve_plot(&format!("Success against {meaning}"), meaning, &curves))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exp() -> RobustnessExperiment {
        toml::from_str(
            r#"name = "r"
episodes = 10
envs = 5
steps = 20
seed = 1
sensor = [0.0, 0.45]
alpha = [0.0, 0.3]
mass = [1.0, 5.0]
friction = [0.2]
[[policies]]
label = "a"
path = "a.safetensors"
"#,
        )
        .unwrap()
    }

    #[test]
    fn points_share_their_runs() {
        let e = exp();
        e.validate().unwrap();
        let names: Vec<(String, f32)> = e.runs().unwrap().into_iter().map(|(c, a)| (c.name, a)).collect();
        // the nominal point of three axes runs once
        assert_eq!(
            names,
            [("nominal".to_string(), 0.0), ("sensor0.45".into(), 0.0), ("nominal".into(), 0.3), ("mass5".into(), 0.0), ("friction0.2".into(), 0.0)]
        );
        assert_eq!(e.points().len(), 7);
    }

    #[test]
    fn the_summary_counts_the_episodes_the_simulation_failed() {
        let e = exp();
        let rows: Vec<Measured> = e
            .points()
            .iter()
            .map(|p| {
                let invalid = if p.axis == "friction" { 4 } else { 0 };
                Measured {
                    policy: "a".into(),
                    point: p.clone(),
                    episodes: 10,
                    successes: 3,
                    invalid,
                    success_rate: 0.5,
                    ci95: (0.2, 0.8),
                    env_steps_per_s: 1.0,
                }
            })
            .collect();
        let s = summary(&e, &rows, "m", "c");
        assert!(s.contains("| 0.2 | 50.0 [20.0, 80.0], 4 invalid |"), "{s}");
        assert_eq!(s.matches("invalid |").count(), 1, "{s}");
    }

    #[test]
    fn bad_values_name_their_key() {
        type Case = (fn(&mut RobustnessExperiment), &'static str);
        let cases: [Case; 5] = [
            (|e| e.alpha = vec![1.0], "alpha = 1"),
            (|e| e.mass = vec![0.0], "mass = 0"),
            (|e| e.sensor = vec![-1.0], "sensor = -1"),
            (|e| e.episodes = 0, "episodes (0)"),
            (|e| e.name = "../x".into(), "plain name"),
        ];
        for (edit, want) in cases {
            let mut e = exp();
            edit(&mut e);
            let err = e.validate().unwrap_err().to_string();
            assert!(err.contains(want), "{want}: {err}");
        }
    }
}
