//! `bench memory`'s probes on the test adapter: each probe's output is checked against its
//! closed form inside `bench_memory` (a wrong kernel is an error there), at two sizes.

mod common;

use std::time::Duration;
use triage::bandwidth::{bench_memory, Probe};
use triage::bench::Repeats;
use triage::TriageError;

#[test]
fn memory_probes_write_what_they_should() {
    let opts = common::gpu_options();
    let rep = Repeats { warmup: 0, min_reps: 1, max_reps: 1, budget: Duration::ZERO };
    match bench_memory(&opts, &[1, 3], &Probe::ALL, rep, 2) {
        Ok(rows) => {
            assert_eq!(rows.len(), 2 * Probe::ALL.len());
            for r in &rows {
                eprintln!("{} {} MiB: {:.1} GB/s (wall)", r.probe, r.mib, r.wall_gb_s);
                assert!(r.wall_gb_s.is_finite() && r.wall_gb_s > 0.0, "{r:?}");
                assert_eq!(r.bytes_moved, Probe::ALL.iter().find(|p| p.name() == r.probe).unwrap().bytes_moved(r.mib << 20));
            }
        }
        Err(TriageError::NoAdapter(why)) if !common::gpu_required() => eprintln!("SKIPPED: no GPU adapter ({why})"),
        Err(e) => panic!("bench memory failed: {e}"),
    }
}
