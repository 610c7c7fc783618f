//! Property tests of the parsers of users' files: random mutations of a valid experiment file and
//! of the shipped policy's safetensors, and arbitrary bytes, are refused with an error or
//! accepted as valid, never a panic. (`triage bench fuzz` runs 10,000 cases a parser; the
//! bundle manifest's cases are in `tests/calibration.rs`, beside the bundle they mutate.)

use proptest::prelude::*;
use rand::SeedableRng;
use std::path::Path;
use triage::fuzz::{experiment, mutate, safetensors, Verdict};

fn file(rel: &str) -> Vec<u8> {
    std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)).unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    #[test]
    fn mutated_experiment_files_are_refused_or_valid(seed in any::<u64>()) {
        let input = mutate(&file("experiments/table1.toml"), &mut rand::rngs::StdRng::seed_from_u64(seed));
        if experiment(&input) == Verdict::Accepted {
            // accepted means loaded and every value checked
            let e: triage::evaluate::Experiment = toml::from_str(std::str::from_utf8(&input).unwrap()).unwrap();
            prop_assert!(e.validate().is_ok());
        }
    }

    #[test]
    fn mutated_safetensors_are_refused_or_read(seed in any::<u64>()) {
        let input = mutate(&file("experiments/policy/lift_policy.safetensors"), &mut rand::rngs::StdRng::seed_from_u64(seed));
        let _ = safetensors(&input);
    }

    #[test]
    fn arbitrary_bytes_are_refused(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        prop_assert!(matches!(experiment(&bytes), Verdict::Refused(_)));
        let _ = safetensors(&bytes);
    }
}
