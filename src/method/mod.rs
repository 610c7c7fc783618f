//! Every decision of the TRIAGE method, in one place: the five methods' gate table, the gate
//! rules, the thresholds' formulas, the recovery kinds, dampening, and the named variants of the
//! method beside the paper's form (gate hysteresis, the oracle noise floor of the epistemic
//! score; intervention-aware calibration is the bundle's, see `calibration`).
//!
//! Both scoring backends apply these (the CPU backend calls [`GateRule::fires`] and
//! [`Gates::keep`]; the GPU's gate kernel, `shaders/gates.wgsl`, receives each rule's
//! [`GateRule::code`] and the factor, and a test below checks the kernel's codes against this
//! table), and the loop, the experiments and the reports read the methods from here.

use crate::error::{Result, TriageError};
use serde::{Deserialize, Serialize};

/// The five controllers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Vanilla,
    RecoveryOnly,
    DampenOnly,
    TotalU,
    Decomposed,
}

impl Method {
    pub const ALL: [Method; 5] = [Method::Vanilla, Method::RecoveryOnly, Method::DampenOnly, Method::TotalU, Method::Decomposed];

    /// The gate table: when each method recovers the observation and when it dampens.
    pub fn gates(self, tau_alea: f32, tau_epis: f32, alpha: f32) -> Gates {
        use GateRule::*;
        let (recover, dampen) = match self {
            Method::Vanilla => (Never, Never),
            Method::RecoveryOnly => (Always, Never),
            Method::DampenOnly => (Never, Always),
            Method::TotalU => (Either, Either),
            Method::Decomposed => (AleaAbove, EpisAbove),
        };
        Gates { recover, dampen, tau_alea, tau_epis, alpha }
    }

    /// Whether a gate of this method reads a score (the variants change only these methods).
    pub fn reads_scores(self) -> bool {
        let g = self.gates(0.0, 0.0, 0.0);
        ![GateRule::Never, GateRule::Always].contains(&g.recover) || ![GateRule::Never, GateRule::Always].contains(&g.dampen)
    }

    /// Whether the method has cells of its own in `variant`: every method in the paper's form,
    /// only those reading a score in the others (their cells would be the paper's).
    pub fn runs_in(self, variant: &str) -> bool {
        variant == "paper" || self.reads_scores()
    }

    /// The name reports print.
    pub fn label(self) -> &'static str {
        match self {
            Method::Vanilla => "Vanilla",
            Method::RecoveryOnly => "Obs. recovery only",
            Method::DampenOnly => "Dampen only",
            Method::TotalU => "Total-U",
            Method::Decomposed => "Decomposed",
        }
    }

    /// The name experiment files and result files use.
    pub fn key(self) -> &'static str {
        match self {
            Method::Vanilla => "vanilla",
            Method::RecoveryOnly => "recovery_only",
            Method::DampenOnly => "dampen_only",
            Method::TotalU => "total_u",
            Method::Decomposed => "decomposed",
        }
    }
}

/// When a gate fires at a step, from the step's scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GateRule {
    /// Never fires.
    Never,
    /// Fires at every step.
    Always,
    /// Fires when `alea > tau_alea`.
    AleaAbove,
    /// Fires when `epis > tau_epis` (never where epis is undefined).
    EpisAbove,
    /// Fires when `alea > tau_alea` or `epis > tau_epis`.
    Either,
}

impl GateRule {
    pub const ALL: [GateRule; 5] = [GateRule::Never, GateRule::Always, GateRule::AleaAbove, GateRule::EpisAbove, GateRule::Either];

    /// The code the WGSL gate kernel uses.
    pub fn code(self) -> u32 {
        match self {
            GateRule::Never => 0,
            GateRule::Always => 1,
            GateRule::AleaAbove => 2,
            GateRule::EpisAbove => 3,
            GateRule::Either => 4,
        }
    }

    /// The rule of a kernel code ([`code`](Self::code)); None for any other number.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|r| r.code() == code)
    }

    /// Whether the gate fires. `epis` is NaN where it is undefined (t = 0), and NaN never
    /// exceeds a threshold.
    #[inline]
    pub fn fires(self, alea: f32, epis: f32, tau_alea: f32, tau_epis: f32) -> bool {
        match self {
            GateRule::Never => false,
            GateRule::Always => true,
            GateRule::AleaAbove => alea > tau_alea,
            GateRule::EpisAbove => epis > tau_epis,
            GateRule::Either => alea > tau_alea || epis > tau_epis,
        }
    }
}

/// The gates of one method at one step, with the dampening factor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Gates {
    pub recover: GateRule,
    pub dampen: GateRule,
    pub tau_alea: f32,
    pub tau_epis: f32,
    /// a' = (1 - alpha) a where dampened.
    pub alpha: f32,
}

impl Gates {
    /// Vanilla: no gate ever fires.
    pub fn vanilla() -> Self {
        Method::Vanilla.gates(0.0, 0.0, 0.0)
    }

    /// Dampen-only at `alpha`: every action scaled, no score read.
    pub fn dampen_only(alpha: f32) -> Self {
        Method::DampenOnly.gates(0.0, 0.0, alpha)
    }

    /// The factor on a dampened action: a' = (1 - alpha) a.
    pub fn keep(&self) -> f32 {
        1.0 - self.alpha
    }
}

/// A threshold from its calibration percentile and multiplier: `tau = Q95 x m`.
pub fn tau(q95: f32, multiplier: f32) -> f32 {
    q95 * multiplier
}

/// The thresholds a run uses, from the calibration's 95th percentiles: `tau_alea = Q95(alea) x
/// m_a`, and `tau_epis = Q95(epis) x m_e` over the runtime calibration rollouts (the default) or
/// over held-out offline transitions (`offline`).
pub fn thresholds(q95_alea: f32, q95_epis_runtime: f32, q95_epis_offline: f32, m_a: f32, m_e: f32, offline: bool) -> (f32, f32) {
    let q95_epis = if offline { q95_epis_offline } else { q95_epis_runtime };
    (tau(q95_alea, m_a), tau(q95_epis, m_e))
}

/// How the recovered observation is built.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Recovery {
    /// The mean of n fresh sensor samples of the clean observation (needs the simulator's state).
    Oracle { samples: usize },
    /// A per-environment exponential filter of raw observations with this weight on the newest
    /// one, that holds a sensed entry's last valid value through a reading it can tell is not
    /// one (exactly zero, a repeat of the last reading to the bit, an end of the entry's
    /// measurement range): uses raw observations only.
    Filter { weight: f32 },
}

/// The `filter` recovery's state for a batch: per value, the filtered value and the last raw
/// reading.
#[derive(Debug, Clone, Default)]
pub struct FilterState {
    value: Vec<f32>,
    last: Vec<f32>,
}

impl Recovery {
    /// `oracle` (n = samples) or `filter` (the newest reading's weight in (0, 1]).
    pub fn parse(name: &str, samples: usize, weight: f32) -> Result<Self> {
        match name {
            "oracle" => Ok(Recovery::Oracle { samples }),
            "filter" if weight > 0.0 && weight <= 1.0 => Ok(Recovery::Filter { weight }),
            "filter" => Err(TriageError::Config(format!("filter_weight = {weight}: the newest reading's weight must be in (0, 1]"))),
            other => Err(TriageError::Config(format!("unknown recovery mode '{other}': use oracle or filter"))),
        }
    }

    /// Advances the filter state by the raw observations `raw` (rows of `dim`; the first step,
    /// or a state of another size, starts from `raw`) and returns the recovered observations.
    /// A sensed entry whose reading is not a valid one keeps its filtered value.
    pub fn filter_step<'s>(weight: f32, first: bool, raw: &[f32], dim: usize, state: &'s mut FilterState) -> &'s [f32] {
        if first || state.value.len() != raw.len() {
            state.value.clear();
            state.value.extend_from_slice(raw);
        } else {
            for (i, ((f, &r), last)) in state.value.iter_mut().zip(raw).zip(&state.last).enumerate() {
                let j = i % dim;
                let invalid = crate::sensor::SENSED.contains(&j) && {
                    let (lo, hi) = crate::sensor::measurement_range(j);
                    r == 0.0 || r.to_bits() == last.to_bits() || r == lo || r == hi
                };
                if !invalid {
                    *f = (1.0 - weight) * *f + weight * r;
                }
            }
        }
        state.last.clear();
        state.last.extend_from_slice(raw);
        &state.value
    }
}

/// Dampens the actions of the environments whose dampening gate fired: `actions` holds rows of
/// `act_dim`, and each row whose flag in `dampened` is set is scaled by its `keep`
/// ([`Gates::keep`]).
pub fn dampen(actions: &mut [f32], dampened: impl IntoIterator<Item = (bool, f32)>, act_dim: usize) {
    for (row, (d, keep)) in actions.chunks_exact_mut(act_dim).zip(dampened) {
        if d {
            row.iter_mut().for_each(|a| *a *= keep);
        }
    }
}

/// The parts a variant name joins with `+` (`hysteresis+floor`), with what each changes. `paper`
/// alone is the design's form.
pub const VARIANT_PARTS: [(&str, &str); 3] = [
    ("paper", "the design's form: gates read this step's scores only"),
    ("hysteresis", "a gate that fired stays on for at least `dwell` steps, turns off only after its score has stayed below the threshold for `release` steps, and then stays off for `refractory` steps (the transient of its own switch)"),
    ("floor", "an oracle: the epistemic threshold raised by the sensor model's noise floor, tau' = sqrt(tau^2 + floor^2)"),
];

/// A named variant of the method: the paper's form, or parts of [`VARIANT_PARTS`] joined.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Variant {
    /// The name as written (`paper`, `hysteresis`, `hysteresis+floor`, ...).
    pub name: String,
    pub hysteresis: Option<Hysteresis>,
    /// The epistemic threshold raised by the sensor's noise floor ([`floor_threshold`]).
    pub floor: bool,
}

impl Variant {
    /// The paper's form.
    pub fn paper() -> Self {
        Variant { name: "paper".into(), hysteresis: None, floor: false }
    }

    /// Parses a variant name; `hysteresis` takes `dwell` and `release` (both at least 1) and
    /// `refractory`.
    pub fn parse(name: &str, dwell: u32, release: u32, refractory: u32) -> Result<Self> {
        let listed = || VARIANT_PARTS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ");
        if name == "paper" {
            return Ok(Self::paper());
        }
        let mut v = Variant { name: name.to_string(), hysteresis: None, floor: false };
        let mut seen = Vec::new();
        for part in name.split('+') {
            if seen.contains(&part) {
                return Err(TriageError::Config(format!("variant '{name}' names '{part}' twice")));
            }
            seen.push(part);
            match part {
                "hysteresis" => v.hysteresis = Some(Hysteresis::new(dwell, release, refractory)?),
                "floor" => v.floor = true,
                "paper" => return Err(TriageError::Config(format!("variant '{name}': 'paper' stands alone (it is the form without any part)"))),
                other => {
                    return Err(TriageError::Config(format!("unknown variant part '{other}' in '{name}': join any of {} with '+', or use paper", listed())))
                }
            }
        }
        Ok(v)
    }

    pub fn is_paper(&self) -> bool {
        self.hysteresis.is_none() && !self.floor
    }
}

/// Gate hysteresis: a gate that fired stays on for at least `dwell` steps (the onset counts),
/// then turns off at the first step that ends a run of `release` steps whose score was below
/// its threshold, and then stays off for `refractory` steps whatever its score (a switch of the
/// dampening gate itself makes the next two steps' residual jump). `dwell = release = 1`,
/// `refractory = 0` is the paper's memoryless gate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Hysteresis {
    pub dwell: u32,
    pub release: u32,
    pub refractory: u32,
}

/// One gate's memory of one environment, for [`Hysteresis`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GateMemory {
    /// The gate was on at the last step.
    pub on: bool,
    /// Steps it has been on, the last one included.
    pub on_for: u32,
    /// Steps in a row, ending at the last one, whose score was below the threshold.
    pub below: u32,
    /// Steps since the gate turned off, the last one included (0 while on or never on).
    pub off_for: u32,
}

impl Hysteresis {
    pub fn new(dwell: u32, release: u32, refractory: u32) -> Result<Self> {
        if dwell == 0 || release == 0 {
            return Err(TriageError::Config(format!("hysteresis needs dwell >= 1 and release >= 1 steps (got dwell {dwell}, release {release})")));
        }
        Ok(Hysteresis { dwell, release, refractory })
    }

    /// Whether the gate stays off at this step whatever its score says: it turned off within
    /// the last `refractory` steps.
    pub fn blocks(&self, m: &GateMemory) -> bool {
        !m.on && m.off_for >= 1 && m.off_for <= self.refractory
    }

    /// Whether the gate stays on at this step whatever its score says: it was on, and either
    /// its dwell has not passed or this step would not end a long enough run below the
    /// threshold. The step's gate is `fires || holds` (if the score fires, the gate is on anyway).
    pub fn holds(&self, m: &GateMemory) -> bool {
        m.on && !(m.on_for >= self.dwell && m.below + 1 >= self.release)
    }

    /// The memory after a step whose score fired (`fires`) and whose gate was `on`.
    pub fn update(m: &mut GateMemory, fires: bool, on: bool) {
        *m = if on {
            GateMemory { on: true, on_for: if m.on { m.on_for + 1 } else { 1 }, below: if fires { 0 } else { m.below + 1 }, off_for: 0 }
        } else {
            let off_for = if m.on {
                1
            } else if m.off_for == 0 {
                0
            } else {
                m.off_for.saturating_add(1)
            };
            GateMemory { off_for, ..GateMemory::default() }
        };
    }
}

/// The bits of a step's per-environment hold flags (the backends' `hold` input; the gate kernel
/// reads the same bits): a recovery gate held on, a dampening gate held on, a recovery gate
/// kept off, a dampening gate kept off (on wins where both are set).
pub const HOLD_RECOVER: u8 = 1;
pub const HOLD_DAMPEN: u8 = 2;
pub const BLOCK_RECOVER: u8 = 4;
pub const BLOCK_DAMPEN: u8 = 8;

/// One environment's gates as the backends read them per row (a population's environments run
/// several cells): both rules' codes and the step's hold flags in one word (recovery in bits
/// 0-3, dampening in 4-7, the hold flags in 8-15), the keep factor and both thresholds. The
/// layout of `RowGates` in gates.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RowGates {
    pub rules: u32,
    pub keep: f32,
    pub tau_alea: f32,
    pub tau_epis: f32,
}

impl RowGates {
    /// `gates` with the step's hold flags.
    pub fn new(gates: &Gates, hold: u8) -> Self {
        RowGates {
            rules: gates.recover.code() | gates.dampen.code() << 4 | (hold as u32) << 8,
            keep: gates.keep(),
            tau_alea: gates.tau_alea,
            tau_epis: gates.tau_epis,
        }
    }

    /// The row with other hold flags.
    pub fn with_hold(self, hold: u8) -> Self {
        RowGates { rules: (self.rules & 0xff) | (hold as u32) << 8, ..self }
    }

    pub fn recover_rule(&self) -> GateRule {
        GateRule::from_code(self.rules & 0xf).unwrap_or(GateRule::Never)
    }

    pub fn dampen_rule(&self) -> GateRule {
        GateRule::from_code((self.rules >> 4) & 0xf).unwrap_or(GateRule::Never)
    }

    pub fn hold(&self) -> u8 {
        (self.rules >> 8) as u8
    }

    /// Whether the recovery gate can fire at all.
    pub fn may_recover(&self) -> bool {
        self.recover_rule() != GateRule::Never || self.hold() & HOLD_RECOVER != 0
    }

    /// The recovery and dampening gates at a step with scores `alea` and `epis` (NaN at t = 0).
    #[inline]
    pub fn fire(&self, alea: f32, epis: f32) -> (bool, bool) {
        let h = self.hold();
        let r = gate_with_hold(self.recover_rule().fires(alea, epis, self.tau_alea, self.tau_epis), h, HOLD_RECOVER, BLOCK_RECOVER);
        let d = gate_with_hold(self.dampen_rule().fires(alea, epis, self.tau_alea, self.tau_epis), h, HOLD_DAMPEN, BLOCK_DAMPEN);
        (r, d)
    }
}

/// A gate's state at a step from its rule's verdict and its hold flags (`on`, `off`: the
/// gate's HOLD and BLOCK bits).
#[inline]
pub fn gate_with_hold(fires: bool, flags: u8, on: u8, off: u8) -> bool {
    (fires && flags & off == 0) || flags & on != 0
}

/// The sensor model's noise floor of the epistemic score: the RMS over G of the noise that the
/// observed change `o_t - o_{t-1}` carries when the model predicts perfectly. `sigma` is the
/// condition's sensor sigma per observation dim, `g_obs` the observation dims of G, and
/// `prev_share` the share of the sensor's variance left in the previous used observation (1 for
/// a raw one, 1/n after oracle recovery of n samples).
pub fn noise_floor(sigma: &[f32], g_obs: &[usize], prev_share: f32) -> f32 {
    if g_obs.is_empty() {
        return 0.0;
    }
    let sum: f64 = g_obs.iter().map(|&j| (sigma[j] as f64).powi(2) * (1.0 + prev_share as f64)).sum();
    (sum / g_obs.len() as f64).sqrt() as f32
}

/// The epistemic threshold with the noise floor taken out of the score: `epis^2 - floor^2 >
/// tau^2` is `epis > sqrt(tau^2 + floor^2)`.
pub fn floor_threshold(tau_epis: f32, floor: f32) -> f32 {
    ((tau_epis as f64).powi(2) + (floor as f64).powi(2)).sqrt() as f32
}

/// Intervention-aware calibration: dampening at random onsets and durations. In each
/// environment, at a step where no dampened stretch runs, one starts with probability
/// 1 / [`INTERVENTION_GAP`]; it lasts a uniform 1 to [`INTERVENTION_MAX_LEN`] steps, at an alpha
/// drawn from the schedule's alphas.
pub struct InterventionSchedule {
    rng: rand::rngs::StdRng,
    alphas: Vec<f32>,
    /// Per environment: steps left of the running stretch, and its factor 1 - alpha.
    left: Vec<u32>,
    keep: Vec<f32>,
}

/// Mean steps between dampened stretches.
pub const INTERVENTION_GAP: u32 = 40;
/// The longest dampened stretch, in steps.
pub const INTERVENTION_MAX_LEN: u32 = 40;
/// The alphas of the calibration data's stretches: the experiments' range.
pub const INTERVENTION_ALPHAS: [f32; 3] = [0.15, 0.3, 0.5];

impl InterventionSchedule {
    pub fn new(seed: u64, alphas: &[f32]) -> Self {
        use rand::SeedableRng;
        InterventionSchedule { rng: rand::rngs::StdRng::seed_from_u64(seed), alphas: alphas.to_vec(), left: vec![], keep: vec![] }
    }

    /// Starts a batch of `n` environments, none dampened.
    pub fn begin(&mut self, n: usize) {
        self.left = vec![0; n];
        self.keep = vec![1.0; n];
    }

    /// Advances one step: each environment's factor on its action this step (1: not dampened).
    pub fn step(&mut self) -> &[f32] {
        use rand::Rng;
        for (left, keep) in self.left.iter_mut().zip(self.keep.iter_mut()) {
            if *left == 0 && self.rng.gen_range(0..INTERVENTION_GAP) == 0 {
                *left = self.rng.gen_range(1..=INTERVENTION_MAX_LEN);
                *keep = 1.0 - self.alphas[self.rng.gen_range(0..self.alphas.len())];
            }
            if *left == 0 {
                *keep = 1.0;
            } else {
                *left -= 1;
            }
        }
        &self.keep
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The schedule's stretches: onsets at rate 1/GAP where none runs, lengths uniform in
    /// 1..=MAX_LEN, factors from the given alphas (against the closed forms, on fresh seeds).
    #[test]
    fn the_intervention_schedule_has_its_stated_rates() {
        let mut sch = InterventionSchedule::new(rand::random(), &INTERVENTION_ALPHAS);
        let (n, steps) = (400, 500);
        sch.begin(n);
        let (mut on, mut onsets, mut idle) = (0usize, 0usize, 0usize);
        let mut prev = vec![1.0f32; n];
        let mut lens = vec![];
        let mut run = vec![0usize; n];
        for _ in 0..steps {
            let k = sch.step().to_vec();
            for i in 0..n {
                assert!(k[i] == 1.0 || INTERVENTION_ALPHAS.iter().any(|a| (1.0 - a - k[i]).abs() < 1e-6), "{}", k[i]);
                if k[i] < 1.0 {
                    on += 1;
                    run[i] += 1;
                } else if run[i] > 0 {
                    lens.push(run[i]);
                    run[i] = 0;
                }
                if prev[i] == 1.0 {
                    idle += 1;
                    onsets += (k[i] < 1.0) as usize;
                }
            }
            prev = k;
        }
        // back-to-back stretches read as one here; rare at this gap (1 in 40)
        let rate = onsets as f64 / idle as f64;
        assert!((rate - 1.0 / INTERVENTION_GAP as f64).abs() < 0.004, "onset rate {rate}");
        let mean_len = lens.iter().sum::<usize>() as f64 / lens.len() as f64;
        let want = (1.0 + INTERVENTION_MAX_LEN as f64) / 2.0;
        assert!((mean_len - want).abs() < 0.1 * want, "mean stretch {mean_len} against {want}");
        assert!(on > 0);
    }

    /// Hysteresis against a scripted score sequence, worked by hand: dwell 3, release 2.
    #[test]
    fn hysteresis_follows_a_scripted_score_sequence() {
        let h = Hysteresis::new(3, 2, 0).unwrap();
        //            t: 0  1  2  3  4  5  6  7  8  9 10 11 12 13
        let fires = [0, 1, 0, 0, 0, 0, 0, 1, 1, 0, 1, 0, 0, 0];
        // onset at 1; held at 2 and 3 (on for 1, then 2 steps: the dwell of 3 has not passed);
        // off at 4 (on for 3, and 3, 4 make a run of 2 below). Onset at 7; held at 9 (on for
        // 2); held at 11 (the run below is 1 step); off at 12.
        let want = [0, 1, 1, 1, 0, 0, 0, 1, 1, 1, 1, 1, 0, 0];
        let mut m = GateMemory::default();
        for (t, (&f, &w)) in fires.iter().zip(&want).enumerate() {
            let on = f == 1 || h.holds(&m);
            assert_eq!(on, w == 1, "step {t}");
            Hysteresis::update(&mut m, f == 1, on);
        }
        // dwell 1, release 1, refractory 0 is the memoryless gate
        let plain = Hysteresis::new(1, 1, 0).unwrap();
        let mut m = GateMemory::default();
        for &f in &fires {
            let on = f == 1 || plain.holds(&m);
            assert!(!plain.blocks(&m));
            assert_eq!(on, f == 1);
            Hysteresis::update(&mut m, f == 1, on);
        }
        assert!(Hysteresis::new(0, 2, 0).is_err() && Hysteresis::new(2, 0, 0).is_err());
        // refractory 2, dwell 1, release 1: a gate that turns off stays off for two steps
        //            t: 0  1  2  3  4  5  6  7  8
        let fires = [1, 0, 1, 1, 1, 0, 0, 1, 1];
        let want = [1, 0, 0, 0, 1, 0, 0, 0, 1];
        let r = Hysteresis::new(1, 1, 2).unwrap();
        let mut m = GateMemory::default();
        for (t, (&f, &w)) in fires.iter().zip(&want).enumerate() {
            let flags = if r.holds(&m) { HOLD_DAMPEN } else { 0 } | if r.blocks(&m) { BLOCK_DAMPEN } else { 0 };
            let on = gate_with_hold(f == 1, flags, HOLD_DAMPEN, BLOCK_DAMPEN);
            assert_eq!(on, w == 1, "step {t}");
            Hysteresis::update(&mut m, f == 1, on);
        }
    }

    #[test]
    fn variant_names_parse_and_bad_ones_are_refused() {
        assert!(Variant::parse("paper", 10, 5, 2).unwrap().is_paper());
        let v = Variant::parse("hysteresis+floor", 10, 5, 2).unwrap();
        assert_eq!((v.hysteresis, v.floor), (Some(Hysteresis { dwell: 10, release: 5, refractory: 2 }), true));
        for bad in ["", "hysteresis+hysteresis", "paper+floor", "floors", "floor+", "aware"] {
            let e = Variant::parse(bad, 10, 5, 2).unwrap_err().to_string();
            assert!(e.contains("variant"), "{bad}: {e}");
        }
    }

    /// The noise floor against its closed form on the task's sigmas: 12 dims of 0.05 and 9 of
    /// 0.1 among 29, after a raw previous observation: sqrt(2 (12 x 0.0025 + 9 x 0.01) / 29).
    #[test]
    fn noise_floor_against_the_closed_form() {
        let sigma = crate::sensor::SensorModel::lift_task(1.0).sigma;
        let g: Vec<usize> = (0..21).chain(24..32).collect();
        let want = (2.0f64 * (12.0 * 0.0025 + 9.0 * 0.01) / 29.0).sqrt();
        assert!((noise_floor(&sigma, &g, 1.0) as f64 - want).abs() < 1e-6);
        assert_eq!(noise_floor(&crate::sensor::SensorModel::clean(36).sigma, &g, 1.0), 0.0);
        assert!((floor_threshold(0.03, 0.04) - 0.05).abs() < 1e-7);
    }

    /// The gate kernel's rule codes (`fires` in shaders/gates.wgsl, and its header) are this
    /// module's: each code's case in the kernel fires on the same scores as the rule here.
    #[test]
    fn the_gate_kernel_reads_these_codes() {
        let wgsl = include_str!("../../shaders/gates.wgsl");
        let body = &wgsl[wgsl.find("fn fires(").expect("gates.wgsl has fires")..];
        let body = &body[..body.find("\n}\n").expect("fires ends")];
        // what each case returns, in the kernel's terms
        let case = |code: u32| body.lines().find(|l| l.trim_start().starts_with(&format!("case {code}u:"))).map(|l| l.trim().to_string());
        let want = |r: GateRule| match r {
            GateRule::Never => None,
            GateRule::Always => Some("return true;"),
            GateRule::AleaAbove => Some("return a > g.tau_alea;"),
            GateRule::EpisAbove => Some("return ea;"),
            GateRule::Either => Some("return a > g.tau_alea || ea;"),
        };
        for r in GateRule::ALL {
            match (want(r), case(r.code())) {
                (None, None) => assert!(body.contains("default: { return false; }"), "{body}"),
                (Some(w), Some(line)) => assert!(line.contains(w), "code {} ({r:?}): {line}", r.code()),
                (w, got) => panic!("code {} ({r:?}): want {w:?}, the kernel has {got:?}", r.code()),
            }
        }
        let header = "// Rules: 0 never, 1 always, 2 alea > tau_alea, 3 epis > tau_epis, 4 either.";
        assert!(wgsl.contains(header), "the kernel's header lists the codes");
    }

    /// The table against its closed form: which gate fires for scores below, between and above
    /// the thresholds (and NaN epis, t = 0).
    #[test]
    fn gate_table() {
        let (ta, te) = (1.0, 0.5);
        let cases = [(0.5, 0.1), (2.0, 0.1), (0.5, 0.9), (2.0, 0.9), (2.0, f32::NAN)];
        for m in Method::ALL {
            let g = m.gates(ta, te, 0.3);
            for &(a, e) in &cases {
                let (hi_a, hi_e) = (a > ta, e > te);
                let (r, d) = match m {
                    Method::Vanilla => (false, false),
                    Method::RecoveryOnly => (true, false),
                    Method::DampenOnly => (false, true),
                    Method::TotalU => (hi_a || hi_e, hi_a || hi_e),
                    Method::Decomposed => (hi_a, hi_e),
                };
                assert_eq!((g.recover.fires(a, e, ta, te), g.dampen.fires(a, e, ta, te)), (r, d), "{m:?} at ({a}, {e})");
            }
        }
    }

    /// The thresholds' formula, dampening and the filter against hand-worked values.
    #[test]
    fn thresholds_dampening_and_filter() {
        assert_eq!(thresholds(2.0, 0.1, 0.2, 1.5, 3.0, false), (3.0, 0.1 * 3.0));
        assert_eq!(thresholds(2.0, 0.1, 0.2, 1.5, 3.0, true), (3.0, 0.2 * 3.0));
        let mut a = vec![1.0, -2.0, 3.0, 4.0];
        dampen(&mut a, [(false, 0.7), (true, 0.7)], 2);
        assert_eq!(a, vec![1.0, -2.0, 3.0 * 0.7, 4.0 * 0.7]);
        // rows of 36: a sensed entry (0), and an entry past the sensed ones (30)
        let mut state = FilterState::default();
        let row = |a: f32, b: f32| {
            let mut r = vec![0.5f32; 36];
            (r[0], r[30]) = (a, b);
            r
        };
        let pick = |v: &[f32]| (v[0], v[30]);
        assert_eq!(pick(Recovery::filter_step(0.3, true, &row(1.0, 2.0), 36, &mut state)), (1.0, 2.0));
        let got = pick(Recovery::filter_step(0.3, false, &row(2.0, 0.0), 36, &mut state));
        assert!((got.0 - 1.3).abs() < 1e-6 && (got.1 - 1.4).abs() < 1e-6, "{got:?}");
        // hold the last valid value: a zero, a repeat of the last reading, a range end
        let (lo, _) = crate::sensor::measurement_range(0);
        for bad in [0.0, 2.0, lo] {
            let mut st = state.clone();
            let held = pick(Recovery::filter_step(0.3, false, &row(bad, 1.0), 36, &mut st));
            assert!((held.0 - 1.3).abs() < 1e-6, "{bad}: {held:?}");
            // an unsensed entry is filtered whatever it reads
            assert!((held.1 - (0.7 * 1.4 + 0.3)).abs() < 1e-6);
        }
        assert_eq!(Recovery::parse("filter", 5, 0.3).unwrap(), Recovery::Filter { weight: 0.3 });
        assert!(Recovery::parse("filter", 5, 0.0).is_err() && Recovery::parse("filter", 5, 1.5).is_err());
        assert!(Recovery::parse("mean", 5, 0.3).is_err());
    }
}
