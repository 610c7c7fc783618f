//! Gate rules: when a method recovers the observation and when it dampens the action.
//!
//! The rule is evaluated identically by every scoring backend (the GPU kernel receives the
//! rule's code and the thresholds; the CPU backend calls [`GateRule::fires`]).

use serde::{Deserialize, Serialize};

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
        Gates { recover: GateRule::Never, dampen: GateRule::Never, tau_alea: 0.0, tau_epis: 0.0, alpha: 0.0 }
    }

    /// Dampen-only at `alpha`: every action scaled, no score read.
    pub fn dampen_only(alpha: f32) -> Self {
        Gates { dampen: GateRule::Always, alpha, ..Self::vanilla() }
    }

    /// The factor on a dampened action: a' = (1 - alpha) a.
    pub fn keep(&self) -> f32 {
        1.0 - self.alpha
    }
}
