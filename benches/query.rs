//! The map indexing (`MapIndex::build`) and the end-to-end query (`MapIndex::localize`) on the Intel
//! map alone and tiled 2x and 4x side by side, so the growth with map size shows (benches/README.md).

#[allow(dead_code)] // each bench binary uses part of it
mod common;

use cifloc::localizer::{LocalizerConfig, MapIndex, Method};
use cifloc::verify::Status;
use cifloc::Scan;
use criterion::{criterion_group, BenchmarkId, Criterion, SamplingMode, Throughput};
use std::hint::black_box;

/// Map sizes of the sweep: copies of the Intel map side by side.
const COPIES: [usize; 3] = [1, 2, 4];

/// Indexing is parallel over viewpoints and runs once per map, so it gets both cores, as the CLI
/// gives it by default (the 4x build, eleven times over, then takes about two minutes instead of
/// three); queries stay on one thread.
const INDEX_THREADS: usize = 2;

fn query(c: &mut Criterion) {
    let intel = common::intel_map();
    let queries = common::every(&common::intel_queries(), common::SLOW_QUERY_STEP);
    let config = LocalizerConfig::default();
    let index_pool = rayon::ThreadPoolBuilder::new()
        .num_threads(INDEX_THREADS)
        .build()
        .expect("a thread pool for indexing");
    let build =
        |grid| index_pool.install(|| MapIndex::build(grid, &config).expect("default config"));
    let maps: Vec<_> = COPIES
        .iter()
        .map(|&copies| (format!("{copies}x"), common::tiled(&intel, copies)))
        .collect();

    let mut group = c.benchmark_group("index_build");
    group.sampling_mode(SamplingMode::Flat);
    for (size, grid) in &maps {
        group.bench_function(BenchmarkId::from_parameter(size), |b| {
            b.iter(|| build(black_box(grid)))
        });
    }
    group.finish();

    let mut group = c.benchmark_group("localize");
    group.sampling_mode(SamplingMode::Flat);
    group.throughput(Throughput::Elements(queries.len() as u64));
    for (size, grid) in &maps {
        let index = build(grid);
        report_answers(size, &index, &queries);
        // Branch and bound alone only on the Intel map: on the tiled maps nothing can be localized
        // (the building repeats), so `auto` always falls back and its growth shows the search's.
        let methods: &[(&str, Method)] = if size == "1x" {
            &[
                ("cif", Method::Cif),
                ("auto", Method::Auto),
                ("bnb", Method::Bnb),
            ]
        } else {
            &[("cif", Method::Cif), ("auto", Method::Auto)]
        };
        for (name, method) in methods {
            group.bench_function(BenchmarkId::new(*name, size), |b| {
                b.iter(|| {
                    for scan in &queries {
                        black_box(index.localize(scan, *method));
                    }
                })
            });
        }
    }
    group.finish();
}

/// What the timed queries answer on this map (on stderr, beside criterion's output): the tiled
/// maps repeat the building, so there no answer should be `localized` and `auto` should fall back.
fn report_answers(size: &str, index: &MapIndex, queries: &[Scan]) {
    for method in [Method::Cif, Method::Auto] {
        let answers: Vec<_> = queries.iter().map(|s| index.localize(s, method)).collect();
        let count = |status| answers.iter().filter(|a| a.status == status).count();
        eprintln!(
            "{size} map, {method:?}: {} queries, {} localized, {} ambiguous, {} not found, fallback ran {}",
            answers.len(),
            count(Status::Localized),
            count(Status::Ambiguous),
            count(Status::NotFound),
            answers.iter().filter(|a| a.stats.fallback_ran).count(),
        );
    }
}

criterion_group! {
    name = benches;
    config = common::criterion();
    targets = query
}

fn main() {
    common::use_one_thread();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
