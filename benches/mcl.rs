//! One Monte Carlo Localization step with 5000 particles (the paper's setting) on the Intel map: the
//! odometry motion model, the likelihood-field weights and, when N_eff drops, resampling.

#[allow(dead_code)] // each bench binary uses part of it
mod common;

use cifloc::geometry::pose2;
use cifloc::mcl::{Mcl, MclConfig, MclMap};
use criterion::{criterion_group, Criterion};

fn mcl_step(c: &mut Criterion) {
    let grid = common::intel_map();
    let scans = common::intel_queries();
    let config = MclConfig::default();
    let map = MclMap::new(&grid, &config).unwrap_or_else(|e| panic!("{e}"));
    let mut filter = Mcl::new(&map, 0);
    // Every step carries more motion than the update threshold (0.2 m), so each call is a full update.
    let motion = pose2(0.3, 0.0, 0.05);
    let mut next = 0;
    c.bench_function(&format!("mcl/update/{}_particles", config.particles), |b| {
        b.iter(|| {
            let update = filter.update(Some(motion), &scans[next % scans.len()]);
            next += 1;
            update
        })
    });
}

criterion_group! {
    name = benches;
    config = common::criterion();
    targets = mcl_step
}

fn main() {
    common::use_one_thread();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
