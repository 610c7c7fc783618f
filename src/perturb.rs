//! Every perturbation the engine evaluates, in one registry: the sensor families, the dynamics
//! and actuator shifts, and starts beyond the training range, each a name with a severity. A
//! condition is nominal, one perturbation, or two from different families (`sensor0.45+mass5`).

use crate::error::{Result, TriageError};
use crate::sensor::{Corruption, SensorGroups, SensorModel};
use serde::{Deserialize, Serialize};

/// What a family perturbs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Group {
    /// The observation the policy and the scores see (the simulator's state is untouched).
    Sensor,
    /// The plant: the cube's mass and friction, gravity.
    Dynamics,
    /// The arm's drive: its servos' gain, the actions' latency.
    Actuator,
    /// Where episodes start.
    Start,
}

impl Group {
    /// The score the method expects a family of this group to raise: `alea` (an unusual
    /// observation) or `epis` (a plant that does not follow the ensemble).
    pub fn expected_score(self) -> &'static str {
        match self {
            Group::Sensor | Group::Start => "alea",
            Group::Dynamics | Group::Actuator => "epis",
        }
    }
}

/// One family of perturbations: its name (the condition's prefix), its group, its parameter
/// and what it does.
#[derive(Debug, Clone, Copy)]
pub struct Family {
    pub name: &'static str,
    pub group: Group,
    /// The severity's meaning.
    pub parameter: &'static str,
    /// The severity of the bare name (`sensor` = `sensor1`), where it has one.
    pub default: Option<f32>,
    /// What the family does, in one line.
    pub definition: &'static str,
    /// The severities it accepts, in words, and the check.
    pub accepts: &'static str,
    valid: fn(f32) -> bool,
    /// The severity that perturbs nothing (the nominal condition's place on its axis).
    pub neutral: f32,
    /// Whether the severity multiplies a quantity (so that k and 1/k are as far from nominal).
    pub multiplies: bool,
}

fn non_negative(k: f32) -> bool {
    k >= 0.0
}
fn positive(k: f32) -> bool {
    k > 0.0
}
fn probability(k: f32) -> bool {
    (0.0..1.0).contains(&k)
}
fn occlusion_share(k: f32) -> bool {
    (0.0..=MAX_OCCLUSION).contains(&k)
}
fn whole_steps(k: f32) -> bool {
    k >= 1.0 && k.fract() == 0.0 && k <= 64.0
}
fn latency_steps(k: f32) -> bool {
    k >= 0.0 && k.fract() == 0.0 && k <= 16.0
}
fn at_least_one(k: f32) -> bool {
    k >= 1.0
}

/// The largest occlusion share: an occlusion lasts 5 steps on average, so that a share p needs
/// a start probability of p / (5 (1 - p)) a visible step, at most 1.
pub const MAX_OCCLUSION: f32 = 5.0 / 6.0;

/// The registry, in the order `--help` and the docs list it. The Gaussian family's group-wise
/// forms (`sensor-arm`, `sensor-fingers`, `sensor-cube`) come before `sensor`, whose prefix they
/// share.
pub const FAMILIES: [Family; 15] = [
    Family { name: "sensor-arm", group: Group::Sensor, parameter: "k x the task's sigmas", default: Some(1.0), definition: "Gaussian noise on the arm joints' positions and velocities only", accepts: "k >= 0", valid: non_negative, neutral: 0.0, multiplies: false },
    Family { name: "sensor-fingers", group: Group::Sensor, parameter: "k x the task's sigmas", default: Some(1.0), definition: "Gaussian noise on the fingers' positions and velocities only", accepts: "k >= 0", valid: non_negative, neutral: 0.0, multiplies: false },
    Family { name: "sensor-cube", group: Group::Sensor, parameter: "k x the task's sigmas", default: Some(1.0), definition: "Gaussian noise on the cube's position only", accepts: "k >= 0", valid: non_negative, neutral: 0.0, multiplies: false },
    Family {
        name: "sensor",
        group: Group::Sensor,
        parameter: "k x the task's sigmas",
        default: Some(1.0),
        definition: "Gaussian noise on every sensed entry: 0.05 on joint and cube positions, 0.1 on joint velocities, times k",
        accepts: "k >= 0",
        valid: non_negative,
        neutral: 0.0,
        multiplies: false,
    },
    Family {
        name: "occlusion",
        group: Group::Sensor,
        parameter: "p, the share of steps a group is occluded",
        default: None,
        definition: "each group of entries (arm, fingers, cube) is occluded for stretches of 5 steps on average, a share p of the steps, and reads its last value before the stretch (zero before any)",
        accepts: "0 <= p <= 5/6",
        valid: occlusion_share,
        neutral: 0.0,
        multiplies: false,
    },
    Family {
        name: "dropout",
        group: Group::Sensor,
        parameter: "p, per entry and step",
        default: None,
        definition: "each sensed entry reads zero with probability p at each step",
        accepts: "0 <= p < 1",
        valid: probability,
        neutral: 0.0,
        multiplies: false,
    },
    Family {
        name: "blur",
        group: Group::Sensor,
        parameter: "k steps",
        default: None,
        definition: "each sensed entry reads the mean of its last k true values (a moving average)",
        accepts: "a whole k from 1 to 64",
        valid: whole_steps,
        neutral: 1.0,
        multiplies: false,
    },
    Family {
        name: "bias",
        group: Group::Sensor,
        parameter: "b x the task's sigmas",
        default: None,
        definition: "each sensed entry is offset by a constant drawn per episode, normal with sd b x its task sigma",
        accepts: "b >= 0",
        valid: non_negative,
        neutral: 0.0,
        multiplies: false,
    },
    Family {
        name: "saltpepper",
        group: Group::Sensor,
        parameter: "p, per entry and step",
        default: None,
        definition: "each sensed entry reads one end of its measurement range (either, evenly) with probability p at each step",
        accepts: "0 <= p < 1",
        valid: probability,
        neutral: 0.0,
        multiplies: false,
    },
    Family { name: "mass", group: Group::Dynamics, parameter: "x k", default: Some(2.0), definition: "the cube's mass and inertia times k", accepts: "k > 0", valid: positive, neutral: 1.0, multiplies: true },
    Family { name: "friction", group: Group::Dynamics, parameter: "x k", default: None, definition: "the cube's sliding friction times k", accepts: "k > 0", valid: positive, neutral: 1.0, multiplies: true },
    Family {
        name: "gravity",
        group: Group::Dynamics,
        parameter: "x k",
        default: None,
        definition: "gravity times k on every body (a force (k - 1) m g at each body's centre of mass)",
        accepts: "k > 0",
        valid: positive,
        neutral: 1.0,
        multiplies: true,
    },
    Family {
        name: "gain",
        group: Group::Actuator,
        parameter: "x k",
        default: None,
        definition: "the arm's seven position servos' stiffness and damping times k (the gripper's untouched)",
        accepts: "k > 0",
        valid: positive,
        neutral: 1.0,
        multiplies: true,
    },
    Family {
        name: "latency",
        group: Group::Actuator,
        parameter: "k control steps",
        default: None,
        definition: "the action applied at step t is the one chosen at t - k (zero before the first)",
        accepts: "a whole k from 0 to 16",
        valid: latency_steps,
        neutral: 0.0,
        multiplies: false,
    },
    Family {
        name: "ood",
        group: Group::Start,
        parameter: "s x the training range",
        default: None,
        definition: "the cube starts beyond the training range on both axes, out to s half-widths from the rest position",
        accepts: "s >= 1",
        valid: at_least_one,
        neutral: 1.0,
        multiplies: true,
    },
];

/// A family by name.
pub fn family(name: &str) -> Option<&'static Family> {
    FAMILIES.iter().find(|f| f.name == name)
}

/// The condition names [`Condition::parse`] accepts, for error messages and `--help`.
pub fn condition_forms() -> String {
    let mut s = String::from("nominal; ");
    for f in &FAMILIES {
        let bare = f.default.map(|d| format!(" ({} = {}{d})", f.name, f.name)).unwrap_or_default();
        s.push_str(&format!("{}<k>: {} ({}; {}){bare}; ", f.name, f.definition, f.parameter, f.accepts));
    }
    s.push_str("A+B: two of different families (e.g. sensor0.45+mass5, occlusion0.3+gravity1.5); compound (sensor+mass2), compound-<shift> (sensor+<shift>)");
    s
}

/// The registry as `--help` lists it: one family a line, with its parameter.
pub fn help() -> String {
    let mut s = String::from("Perturbations (condition names: nominal, one of these with its severity, or two of different families joined by '+'):\n");
    for f in &FAMILIES {
        let bare = f.default.map(|d| format!("; {} alone is {}{d}", f.name, f.name)).unwrap_or_default();
        s.push_str(&format!("  {}<k>  [{:?}] {} (k: {}; {}{bare})\n", f.name, f.group, f.definition, f.parameter, f.accepts));
    }
    s.push_str("  compound = sensor+mass2; compound-<shift> = sensor+<shift>");
    s
}

/// A perturbation condition: what the sensor does to the observation, and the plant's, the
/// drive's and the start's shifts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Condition {
    pub name: String,
    /// Multipliers of the task's Gaussian sensor sigmas per group (0 = clean).
    pub sensor: SensorGroups,
    /// The sensor's other corruptions (none by default).
    #[serde(default)]
    pub corruption: Corruption,
    pub mass_scale: f32,
    pub friction_scale: f32,
    #[serde(default = "one")]
    pub gravity_scale: f32,
    #[serde(default = "one")]
    pub gain_scale: f32,
    /// Control steps between an action's choice and its application.
    #[serde(default)]
    pub latency: u32,
    /// The start's range scale (1: the training range).
    #[serde(default = "one")]
    pub init_scale: f32,
    /// The families and severities of its parts, in the name's order.
    #[serde(default)]
    pub parts: Vec<(String, f32)>,
}

fn one() -> f32 {
    1.0
}

/// The per-environment parameters a condition gives the physics worker at a reset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvParams {
    pub mass: f32,
    pub friction: f32,
    pub gravity: f32,
    pub gain: f32,
    pub init: f32,
}

impl Default for EnvParams {
    fn default() -> Self {
        EnvParams { mass: 1.0, friction: 1.0, gravity: 1.0, gain: 1.0, init: 1.0 }
    }
}

/// A severity after a prefix: empty gives `default`; else a finite number.
fn severity(v: &str, default: Option<f32>) -> Option<f32> {
    if v.is_empty() {
        return default;
    }
    v.parse::<f32>().ok().filter(|k| k.is_finite())
}

impl Condition {
    /// The nominal condition: nothing perturbed.
    pub fn nominal() -> Self {
        Condition {
            name: "nominal".into(),
            sensor: SensorGroups::all(0.0),
            corruption: Corruption::default(),
            mass_scale: 1.0,
            friction_scale: 1.0,
            gravity_scale: 1.0,
            gain_scale: 1.0,
            latency: 0,
            init_scale: 1.0,
            parts: vec![],
        }
    }

    /// A condition from its name (see [`condition_forms`]).
    pub fn parse(name: &str) -> Result<Self> {
        let bad = |why: &str| TriageError::Config(format!("condition '{name}' {why}: the accepted forms are {}", condition_forms()));
        let spelled = match name {
            "compound" => "sensor+mass2".to_string(),
            n if n.starts_with("compound-") => format!("sensor+{}", &n["compound-".len()..]),
            n => n.to_string(),
        };
        let mut c = Condition { name: name.to_string(), ..Condition::nominal() };
        if spelled == "nominal" {
            return Ok(c);
        }
        let parts: Vec<&str> = spelled.split('+').collect();
        if parts.len() > 2 {
            return Err(bad("combines more than two perturbations"));
        }
        let mut gaussian = false;
        for p in parts {
            let f = FAMILIES.iter().find(|f| p.starts_with(f.name)).ok_or_else(|| bad(&format!("has an unknown part '{p}'")))?;
            let k = severity(&p[f.name.len()..], f.default)
                .filter(|k| (f.valid)(*k))
                .ok_or_else(|| bad(&format!("has a malformed part '{p}': {} takes {}", f.name, f.accepts)))?;
            let is_gaussian = f.name.starts_with("sensor");
            if c.parts.iter().any(|(n, _)| n == f.name) || (is_gaussian && gaussian) {
                return Err(bad("combines two perturbations of one family"));
            }
            gaussian |= is_gaussian;
            c.parts.push((f.name.to_string(), k));
            match f.name {
                "sensor" => c.sensor = SensorGroups::all(k),
                "sensor-arm" => c.sensor = SensorGroups { arm: k, fingers: 0.0, cube: 0.0 },
                "sensor-fingers" => c.sensor = SensorGroups { arm: 0.0, fingers: k, cube: 0.0 },
                "sensor-cube" => c.sensor = SensorGroups { arm: 0.0, fingers: 0.0, cube: k },
                "occlusion" => c.corruption.occlusion = k,
                "dropout" => c.corruption.dropout = k,
                "blur" => c.corruption.blur = k as u32,
                "bias" => c.corruption.bias = k,
                "saltpepper" => c.corruption.saltpepper = k,
                "mass" => c.mass_scale = k,
                "friction" => c.friction_scale = k,
                "gravity" => c.gravity_scale = k,
                "gain" => c.gain_scale = k,
                "latency" => c.latency = k as u32,
                "ood" => c.init_scale = k,
                other => unreachable!("family {other} has no effect"),
            }
        }
        Ok(c)
    }

    /// The sensor model of the condition's observations.
    pub fn sensor(&self, obs_dim: usize) -> SensorModel {
        if self.sensor.is_clean() && self.corruption.is_none() {
            SensorModel::clean(obs_dim)
        } else {
            SensorModel { corruption: self.corruption, ..SensorModel::lift_task_groups(self.sensor) }
        }
    }

    /// What the worker sets per environment at a reset.
    pub fn env_params(&self) -> EnvParams {
        EnvParams { mass: self.mass_scale, friction: self.friction_scale, gravity: self.gravity_scale, gain: self.gain_scale, init: self.init_scale }
    }

    /// The condition's one family and its severity (None: nominal or two parts).
    pub fn family_severity(&self) -> Option<(&'static Family, f32)> {
        match self.parts.as_slice() {
            [(f, k)] => family(f).map(|f| (f, *k)),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The task's sigmas written out per dim: the reference the parsed conditions are checked against.
    fn task_sigma(dim: usize) -> f32 {
        match dim {
            0..=8 | 18..=20 => 0.05,
            9..=17 => 0.1,
            _ => 0.0,
        }
    }

    #[test]
    fn sensor_severities_scale_the_task_sigmas_per_group() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(rand::random());
        for _ in 0..20 {
            let k: f32 = (rng.gen_range(0.0f32..3.0) * 100.0).round() / 100.0;
            // a family's prefix and which observation entries it perturbs
            type Members = (&'static str, fn(usize) -> bool);
            let groups: [Members; 4] = [
                ("sensor", |_| true),
                ("sensor-arm", |j| j < 7 || (9..16).contains(&j)),
                ("sensor-fingers", |j| (7..9).contains(&j) || (16..18).contains(&j)),
                ("sensor-cube", |j| (18..21).contains(&j)),
            ];
            for (prefix, member) in groups {
                let c = Condition::parse(&format!("{prefix}{k}")).unwrap();
                let sigma = c.sensor(36).sigma;
                for (j, s) in sigma.iter().enumerate() {
                    let want = if member(j) { k * task_sigma(j) } else { 0.0 };
                    assert!((s - want).abs() <= 1e-6 * want.max(1.0), "{prefix}{k} dim {j}: {s} against {want}");
                }
                assert_eq!((c.mass_scale, c.friction_scale), (1.0, 1.0));
                assert_eq!(c.family_severity().map(|(f, s)| (f.name, s)), Some((prefix, k)));
            }
        }
        assert_eq!(Condition::parse("sensor").unwrap().sensor(36), SensorModel::lift_task(1.0));
        assert!(Condition::parse("sensor0").unwrap().sensor(36).is_clean());
    }

    #[test]
    fn every_family_parses_to_its_own_field() {
        let c = |n: &str| Condition::parse(n).unwrap();
        assert_eq!(c("occlusion0.3").corruption, Corruption { occlusion: 0.3, ..Default::default() });
        assert_eq!(c("dropout0.1").corruption.dropout, 0.1);
        assert_eq!(c("blur4").corruption.blur, 4);
        assert_eq!(c("bias2").corruption.bias, 2.0);
        assert_eq!(c("saltpepper0.05").corruption.saltpepper, 0.05);
        assert_eq!(c("gravity1.5").env_params(), EnvParams { gravity: 1.5, ..Default::default() });
        assert_eq!(c("gain0.5").env_params(), EnvParams { gain: 0.5, ..Default::default() });
        assert_eq!(c("ood2").env_params(), EnvParams { init: 2.0, ..Default::default() });
        assert_eq!(c("latency3").latency, 3);
        assert_eq!(c("mass5").env_params(), EnvParams { mass: 5.0, ..Default::default() });
        let both = c("occlusion0.3+gravity1.5");
        assert_eq!((both.corruption.occlusion, both.gravity_scale), (0.3, 1.5));
        assert!(both.family_severity().is_none() && c("nominal").family_severity().is_none());
        assert!(!c("occlusion0.3").sensor(36).is_clean() && c("gravity2").sensor(36).is_clean());
        // every family of the registry parses at some severity, and its group is stated
        for f in &FAMILIES {
            let k = match f.name {
                "blur" | "latency" => "2",
                "ood" => "1.5",
                _ => "0.5",
            };
            let cond = c(&format!("{}{k}", f.name));
            assert_eq!(cond.family_severity().unwrap().0.name, f.name);
            assert!(condition_forms().contains(f.definition));
        }
    }

    #[test]
    fn dynamics_and_compound_forms() {
        let c = |n: &str| {
            let c = Condition::parse(n).unwrap();
            (c.sensor.arm, c.sensor.cube, c.mass_scale, c.friction_scale)
        };
        assert_eq!(c("nominal"), (0.0, 0.0, 1.0, 1.0));
        assert_eq!(c("mass"), (0.0, 0.0, 2.0, 1.0));
        assert_eq!(c("mass5"), (0.0, 0.0, 5.0, 1.0));
        assert_eq!(c("friction0.2"), (0.0, 0.0, 1.0, 0.2));
        assert_eq!(c("compound"), (1.0, 1.0, 2.0, 1.0));
        assert_eq!(c("compound-friction0.5"), (1.0, 1.0, 1.0, 0.5));
        assert_eq!(c("sensor0.45+mass10"), (0.45, 0.45, 10.0, 1.0));
        assert_eq!(c("mass5+sensor-cube2"), (0.0, 2.0, 5.0, 1.0));
        assert_eq!(c("mass2+friction0.5"), (0.0, 0.0, 2.0, 0.5));
        assert_eq!(Condition::parse("sensor0.45+mass10").unwrap().name, "sensor0.45+mass10");
    }

    #[test]
    fn malformed_conditions_are_refused_with_the_accepted_forms() {
        for bad in [
            "",
            "sensors",
            "massive",
            "friction",
            "mass0",
            "friction-1",
            "sensor-2",
            "sensornan",
            "sensor+sensor-cube",
            "mass2+mass5",
            "sensor+mass2+friction0.5",
            "compound-sensor",
            "nominal+mass2",
            "+mass2",
            "occlusion0.9",
            "dropout1",
            "blur0",
            "blur2.5",
            "latency1.5",
            "ood0.5",
            "gain0",
            "gravity",
        ] {
            let e = Condition::parse(bad).unwrap_err().to_string();
            assert!(e.contains(&format!("'{bad}'")) && e.contains("sensor<k>") && e.contains("latency<k>"), "{bad}: {e}");
        }
    }
}
