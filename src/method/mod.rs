//! Every decision of the TRIAGE method, in one place: the five methods' gate table, the gate
//! rules, the thresholds' formulas, the recovery kinds and dampening.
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

/// The weight of the newest raw observation in the `filter` recovery.
pub const FILTER_WEIGHT: f32 = 0.3;

/// How the recovered observation is built.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Recovery {
    /// The mean of n fresh sensor samples of the clean observation (needs the simulator's state).
    Oracle { samples: usize },
    /// A per-environment exponential filter of raw observations with this weight on the newest
    /// one (uses raw observations only).
    Filter { weight: f32 },
}

impl Recovery {
    /// `oracle` (n = samples) or `filter` (weight [`FILTER_WEIGHT`]).
    pub fn parse(name: &str, samples: usize) -> Result<Self> {
        match name {
            "oracle" => Ok(Recovery::Oracle { samples }),
            "filter" => Ok(Recovery::Filter { weight: FILTER_WEIGHT }),
            other => Err(TriageError::Config(format!("unknown recovery mode '{other}': use oracle or filter"))),
        }
    }

    /// Advances the filter state `state` by the raw observation `raw` (the first step, or a
    /// state of another size, starts from `raw`) and returns the recovered observation.
    pub fn filter_step<'s>(weight: f32, first: bool, raw: &[f32], state: &'s mut Vec<f32>) -> &'s [f32] {
        if first || state.len() != raw.len() {
            state.clear();
            state.extend_from_slice(raw);
        } else {
            for (f, r) in state.iter_mut().zip(raw) {
                *f = (1.0 - weight) * *f + weight * r;
            }
        }
        state
    }
}

/// Dampens the actions of the environments whose dampening gate fired: `actions` holds rows of
/// `act_dim`, and each row whose flag in `dampened` is set is scaled by `keep` ([`Gates::keep`]).
pub fn dampen(actions: &mut [f32], dampened: impl IntoIterator<Item = bool>, act_dim: usize, keep: f32) {
    for (row, d) in actions.chunks_exact_mut(act_dim).zip(dampened) {
        if d {
            row.iter_mut().for_each(|a| *a *= keep);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
            GateRule::AleaAbove => Some("return a > m.tau_alea;"),
            GateRule::EpisAbove => Some("return ea;"),
            GateRule::Either => Some("return a > m.tau_alea || ea;"),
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
        dampen(&mut a, [false, true], 2, 0.7);
        assert_eq!(a, vec![1.0, -2.0, 3.0 * 0.7, 4.0 * 0.7]);
        let mut state = Vec::new();
        assert_eq!(Recovery::filter_step(0.3, true, &[1.0, 2.0], &mut state), &[1.0, 2.0]);
        let got = Recovery::filter_step(0.3, false, &[2.0, 0.0], &mut state).to_vec();
        assert!((got[0] - 1.3).abs() < 1e-6 && (got[1] - 1.4).abs() < 1e-6, "{got:?}");
        assert_eq!(Recovery::parse("filter", 5).unwrap(), Recovery::Filter { weight: FILTER_WEIGHT });
        assert!(Recovery::parse("mean", 5).is_err());
    }
}
