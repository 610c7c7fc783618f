//! Fuzzing the files a user hands over: experiment files, bundle manifests and safetensors
//! files, on random mutations of valid ones (truncations, flipped, inserted and deleted bytes,
//! spliced copies). Each parser must refuse a bad input with an error or accept a valid one;
//! a panic is a failure. `triage bench fuzz` runs many cases; the tests run a few hundred.

use crate::error::Result;
use rand::Rng;
use std::path::Path;

/// What a parser made of one input.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Parsed and valid.
    Accepted,
    /// Refused with this error.
    Refused(String),
}

impl<T> From<Result<T>> for Verdict {
    fn from(r: Result<T>) -> Self {
        match r {
            Ok(_) => Verdict::Accepted,
            Err(e) => Verdict::Refused(e.to_string()),
        }
    }
}

/// A random mutation of `base`: one to four edits, each a truncation, a flipped byte, an
/// inserted or deleted run of bytes, a run overwritten with printable text, or a spliced copy of
/// a part of the input.
pub fn mutate(base: &[u8], rng: &mut impl Rng) -> Vec<u8> {
    let mut v = base.to_vec();
    for _ in 0..rng.gen_range(1..=4) {
        let len = v.len();
        let at = if len == 0 { 0 } else { rng.gen_range(0..len) };
        match rng.gen_range(0..6) {
            0 => v.truncate(at),
            1 if len > 0 => v[at] ^= 1 << rng.gen_range(0..8),
            2 => {
                let run: Vec<u8> = (0..rng.gen_range(1..16)).map(|_| rng.gen()).collect();
                v.splice(at..at, run);
            }
            3 if len > 0 => {
                let end = (at + rng.gen_range(1..32)).min(len);
                v.drain(at..end);
            }
            4 if len > 0 => {
                const TEXT: &[u8] = b"0123456789-.eE+ ,[]{}\"'=nulltruefalseNaNinf";
                let end = (at + rng.gen_range(1..8)).min(len);
                v[at..end].iter_mut().for_each(|b| *b = TEXT[rng.gen_range(0..TEXT.len())]);
            }
            _ if len > 0 => {
                let from = rng.gen_range(0..len);
                let part = v[from..(from + rng.gen_range(1..64)).min(len)].to_vec();
                v.splice(at..at, part);
            }
            _ => {}
        }
    }
    v
}

/// An experiment file's bytes, as `triage evaluate` reads them: UTF-8, TOML, then every value
/// checked.
pub fn experiment(bytes: &[u8]) -> Verdict {
    let Ok(text) = std::str::from_utf8(bytes) else { return Verdict::Refused("not UTF-8".into()) };
    match toml::from_str::<crate::evaluate::Experiment>(text) {
        Ok(e) => e.validate().into(),
        Err(e) => Verdict::Refused(e.to_string()),
    }
}

/// A safetensors file's bytes: the header, then every tensor as f32 (the readers of the
/// policy, the bundle and `triage score` go through these two calls).
pub fn safetensors(bytes: &[u8]) -> Verdict {
    let file = Path::new("fuzzed.safetensors");
    let st = match crate::tensors::parse(bytes, file) {
        Ok(st) => st,
        Err(e) => return Verdict::Refused(e.to_string()),
    };
    for name in st.names() {
        if let Err(e) = crate::tensors::f32_tensor(&st, name, file) {
            return Verdict::Refused(e.to_string());
        }
    }
    Verdict::Accepted
}

/// A bundle manifest's bytes, written into the bundle folder `dir` (a copy the caller owns),
/// then the whole bundle loaded as `triage evaluate` loads it.
pub fn manifest(dir: &Path, bytes: &[u8]) -> Verdict {
    if let Err(e) = std::fs::write(dir.join("manifest.json"), bytes) {
        return Verdict::Refused(e.to_string());
    }
    crate::calibration::load_bundle(dir, 36, 8, None).into()
}

/// The outcome of many cases of one parser.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FuzzReport {
    pub parser: String,
    pub cases: usize,
    pub accepted: usize,
    pub refused: usize,
    /// The cases that panicked: their index and the panic's message.
    pub panics: Vec<(usize, String)>,
    pub seconds: f64,
}

/// Runs `cases` mutations of `base` (seeded by `seed`) through `check`, catching panics.
pub fn run(parser: &str, base: &[u8], cases: usize, seed: u64, mut check: impl FnMut(&[u8]) -> Verdict) -> FuzzReport {
    use rand::SeedableRng;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let t0 = std::time::Instant::now();
    let mut report = FuzzReport { parser: parser.into(), cases, accepted: 0, refused: 0, panics: Vec::new(), seconds: 0.0 };
    for i in 0..cases {
        let input = mutate(base, &mut rng);
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| check(&input))) {
            Ok(Verdict::Accepted) => report.accepted += 1,
            Ok(Verdict::Refused(_)) => report.refused += 1,
            Err(p) => {
                let msg = p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_default();
                report.panics.push((i, msg));
            }
        }
    }
    report.seconds = t0.elapsed().as_secs_f64();
    report
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// Mutations change the input, stay within a bounded growth, and are reproducible by seed.
    #[test]
    fn mutations_are_reproducible_and_bounded() {
        let base = b"name = \"x\"\nmethods = [\"vanilla\"]\n".to_vec();
        let a: Vec<Vec<u8>> = (0..50).scan(rand::rngs::StdRng::seed_from_u64(3), |r, _| Some(mutate(&base, r))).collect();
        let b: Vec<Vec<u8>> = (0..50).scan(rand::rngs::StdRng::seed_from_u64(3), |r, _| Some(mutate(&base, r))).collect();
        assert_eq!(a, b);
        assert!(a.iter().filter(|m| **m != base).count() >= 45);
        assert!(a.iter().all(|m| m.len() <= base.len() + 4 * 64));
    }

    /// The experiment parser refuses what is not an experiment and accepts a valid one.
    #[test]
    fn verdicts() {
        assert_eq!(experiment(b"name = \"x\"\nmethods = [\"vanilla\"]\nconditions = [\"nominal\"]\n"), Verdict::Accepted);
        assert!(matches!(experiment(b"name = \"x\"\n"), Verdict::Refused(_)));
        assert!(matches!(experiment(&[0xff, 0xfe]), Verdict::Refused(_)));
        assert!(matches!(safetensors(b"\x08\x00\x00\x00\x00\x00\x00\x00{}      "), Verdict::Accepted | Verdict::Refused(_)));
        assert!(matches!(safetensors(b"\xff\xff\xff\xff\xff\xff\xff\xff"), Verdict::Refused(_)));
    }
}
