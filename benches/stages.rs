//! One bench per pipeline stage, on the Intel map and queries, each stage fed what the stage before it
//! produced for the same scans (benches/README.md). One iteration runs the stage over a fixed set of
//! scans; criterion's throughput line gives scans (or calls) per second.

#[allow(dead_code)] // each bench binary uses part of it
mod common;

use cifloc::bnb::BnbMatcher;
use cifloc::cif::{CifExtractor, Descriptor};
use cifloc::icp::{Feature, IcpMap};
use cifloc::keypoints::{Keypoint, KeypointDetector};
use cifloc::localizer::LocalizerConfig;
use cifloc::resample::{Polyline, Resampler};
use cifloc::triangles::MapFeatures;
use cifloc::verify::Verifier;
use cifloc::{OccupancyGrid, Pose2, Scan};
use criterion::{criterion_group, BenchmarkId, Criterion, SamplingMode, Throughput};
use nalgebra::Point2;
use std::hint::black_box;

/// The queries carried through the fast path's stages, as `MapIndex::localize` carries them.
struct Staged {
    scans: Vec<Scan>,
    polylines: Vec<Vec<Polyline>>,
    keypoints: Vec<Vec<Keypoint>>,
    descriptors: Vec<Vec<Descriptor>>,
}

/// The map side of each stage, built as `MapIndex::build` builds it.
struct MapSide {
    resampler: Resampler,
    detector: KeypointDetector,
    extractor: CifExtractor,
    features: MapFeatures,
    icp: IcpMap,
    verifier: Verifier,
    bnb: BnbMatcher,
}

fn map_side(grid: &OccupancyGrid, config: &LocalizerConfig) -> MapSide {
    let resampler = Resampler::new(config.resample).expect("default resample config");
    let detector = KeypointDetector::new(config.keypoints).expect("default keypoint config");
    let extractor = CifExtractor::new(config.cif).expect("default CIF config");
    let features = MapFeatures::build(grid, &resampler, &detector, &extractor, &config.triangles)
        .expect("default triangle config");
    let map_features = features
        .keypoints()
        .iter()
        .map(|k| Feature {
            position: k.position_m,
            descriptor: k.histograms.to_vec(),
        })
        .collect();
    let icp = IcpMap::new(grid.occupied_points(), map_features, config.icp.clone())
        .expect("default ICP config");
    let verifier = Verifier::new(grid, config.verify.clone()).expect("default verify config");
    let bnb = BnbMatcher::new(grid, &config.bnb).expect("default BnB config");
    MapSide {
        resampler,
        detector,
        extractor,
        features,
        icp,
        verifier,
        bnb,
    }
}

fn staged(map: &MapSide, scans: Vec<Scan>) -> Staged {
    let polylines: Vec<Vec<Polyline>> = scans.iter().map(|s| map.resampler.resample(s)).collect();
    let keypoints: Vec<Vec<Keypoint>> = polylines.iter().map(|p| map.detector.detect(p)).collect();
    let descriptors = polylines
        .iter()
        .zip(&keypoints)
        .map(|(p, k)| map.extractor.describe(p, k))
        .collect();
    Staged {
        scans,
        polylines,
        keypoints,
        descriptors,
    }
}

/// One ICP problem as the fast path poses it for its best hypothesis: the resampled points (the raw
/// endpoints when resampling leaves fewer than 10), the scan's keypoint features, the hypothesis.
struct IcpProblem {
    scan: usize,
    points: Vec<Point2<f64>>,
    features: Vec<Feature>,
    initial: Pose2,
}

fn icp_problems(map: &MapSide, staged: &Staged) -> Vec<IcpProblem> {
    (0..staged.scans.len())
        .filter_map(|i| {
            let best = map
                .features
                .hypotheses(&staged.descriptors[i])
                .into_iter()
                .next()?;
            let mut points: Vec<Point2<f64>> = staged.polylines[i]
                .iter()
                .flat_map(|p| p.points_m.iter().copied())
                .collect();
            if points.len() < 10 {
                points = staged.scans[i]
                    .endpoints()
                    .into_iter()
                    .map(|(_, p)| p)
                    .collect();
            }
            let features = staged.descriptors[i]
                .iter()
                .map(|d| Feature {
                    position: d.keypoint.position_m,
                    descriptor: d.histograms.to_vec(),
                })
                .collect();
            Some(IcpProblem {
                scan: i,
                points,
                features,
                initial: best.map_from_laser,
            })
        })
        .collect()
}

fn stages(c: &mut Criterion) {
    let grid = common::intel_map();
    let config = LocalizerConfig::default();
    let map = map_side(&grid, &config);
    let all = staged(&map, common::intel_queries());
    let n = all.scans.len();
    let scans_id = |count: usize| BenchmarkId::from_parameter(format!("{count}_scans"));

    let mut group = c.benchmark_group("resample");
    group.throughput(Throughput::Elements(n as u64));
    group.bench_function(scans_id(n), |b| {
        b.iter(|| {
            for scan in &all.scans {
                black_box(map.resampler.resample(scan));
            }
        })
    });
    group.finish();

    let mut group = c.benchmark_group("keypoints");
    group.throughput(Throughput::Elements(n as u64));
    group.bench_function(scans_id(n), |b| {
        b.iter(|| {
            for polylines in &all.polylines {
                black_box(map.detector.detect(polylines));
            }
        })
    });
    group.finish();

    let mut group = c.benchmark_group("cif_descriptors");
    group.throughput(Throughput::Elements(n as u64));
    group.bench_function(scans_id(n), |b| {
        b.iter(|| {
            for (polylines, keypoints) in all.polylines.iter().zip(&all.keypoints) {
                black_box(map.extractor.describe(polylines, keypoints));
            }
        })
    });
    group.finish();

    let mut group = c.benchmark_group("triangle_hypotheses");
    group.throughput(Throughput::Elements(n as u64));
    group.sampling_mode(SamplingMode::Flat);
    group.bench_function(scans_id(n), |b| {
        b.iter(|| {
            for descriptors in &all.descriptors {
                black_box(map.features.hypotheses(descriptors));
            }
        })
    });
    group.finish();

    // One refinement per scan that has a hypothesis; the fast path runs up to 12 of them per
    // query (`max_cif_hypotheses` and `promoted_cif_hypotheses`).
    let problems = icp_problems(&map, &all);
    let mut group = c.benchmark_group("icp_refine");
    group.throughput(Throughput::Elements(problems.len() as u64));
    group.sampling_mode(SamplingMode::Flat);
    group.bench_function(
        BenchmarkId::from_parameter(format!("{}_best_hypotheses", problems.len())),
        |b| {
            b.iter(|| {
                for p in &problems {
                    black_box(map.icp.refine(&p.points, &p.features, &p.initial));
                }
            })
        },
    );
    group.finish();

    // Scored at the best hypothesis refined by ICP: the first pose the fast path verifies.
    let poses: Vec<(usize, Pose2)> = problems
        .iter()
        .map(|p| {
            let refined = map.icp.refine(&p.points, &p.features, &p.initial);
            (p.scan, refined.map_or(p.initial, |r| r.map_from_laser))
        })
        .collect();
    let mut group = c.benchmark_group("verify_score");
    group.throughput(Throughput::Elements(poses.len() as u64));
    group.bench_function(
        BenchmarkId::from_parameter(format!("{}_refined_poses", poses.len())),
        |b| {
            b.iter(|| {
                for (scan, pose) in &poses {
                    black_box(map.verifier.score(&all.scans[*scan], pose));
                }
            })
        },
    );
    group.finish();

    // The whole-map search `Method::Bnb` runs (no bound from the fast path).
    let slow = common::every(&all.scans, common::SLOW_QUERY_STEP);
    let mut group = c.benchmark_group("bnb_search");
    group.throughput(Throughput::Elements(slow.len() as u64));
    group.sampling_mode(SamplingMode::Flat);
    group.bench_function(scans_id(slow.len()), |b| {
        b.iter(|| {
            for scan in &slow {
                black_box(map.bnb.search(scan, None));
            }
        })
    });
    group.finish();
}

criterion_group! {
    name = benches;
    config = common::criterion();
    targets = stages
}

fn main() {
    common::use_one_thread();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
