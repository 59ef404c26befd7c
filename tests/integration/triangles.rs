//! Stage 4 (triangle and pair index -> pose hypotheses): planted triangles and pairs in hand-made keypoints,
//! a synthetic building ray-cast from a known pose, and the Intel case against its reference poses.
//!
//! `cargo test --test integration triangles -- --nocapture` prints the measurements.

use crate::common::{cast_ray, shared_data, Segment};
use cifloc::cif::{CifConfig, CifExtractor, Descriptor, DESCRIPTOR_LEN};
use cifloc::geometry::{pose2, pose_error, Pose2};
use cifloc::io::carmen::open_laser_scans;
use cifloc::io::map_server::read_map;
use cifloc::keypoints::{Keypoint, KeypointConfig, KeypointDetector, KeypointKind};
use cifloc::map::{Cell, OccupancyGrid, FREE, OCCUPIED, UNKNOWN};
use cifloc::resample::{ResampleConfig, Resampler};
use cifloc::triangles::{Hypothesis, HypothesisSource, MapFeatures, MapKeypoint, TriangleConfig};
use cifloc::Scan;
use nalgebra::Point2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;
use std::time::Instant;

struct Stages {
    resampler: Resampler,
    detector: KeypointDetector,
    extractor: CifExtractor,
}

impl Stages {
    fn default_settings() -> Self {
        Self {
            resampler: Resampler::new(ResampleConfig::default()).unwrap(),
            detector: KeypointDetector::new(KeypointConfig::default()).unwrap(),
            extractor: CifExtractor::new(CifConfig::default()).unwrap(),
        }
    }

    fn describe(&self, scan: &Scan) -> Vec<Descriptor> {
        let polylines = self.resampler.resample(scan);
        let keypoints = self.detector.detect(&polylines);
        self.extractor.describe(&polylines, &keypoints)
    }

    fn map_features(&self, grid: &OccupancyGrid, config: &TriangleConfig) -> MapFeatures {
        MapFeatures::build(
            grid,
            &self.resampler,
            &self.detector,
            &self.extractor,
            config,
        )
        .unwrap()
    }
}

fn near(h: &Hypothesis, truth: &Pose2, m: f64, deg: f64) -> bool {
    let (dt, dr) = pose_error(&h.map_from_laser, truth);
    dt <= m && dr <= deg.to_radians()
}

// ---------------------------------------------------------------------------------------------------------
// The index on hand-made keypoints.

fn random_histograms(rng: &mut ChaCha8Rng) -> [f64; DESCRIPTOR_LEN] {
    let mut h = [0.0; DESCRIPTOR_LEN];
    for chunk in h.chunks_mut(8) {
        let raw: Vec<f64> = (0..8)
            .map(|_| rng.random_range(0.0..1.0f64).powi(4))
            .collect();
        let total: f64 = raw.iter().sum();
        for (x, r) in chunk.iter_mut().zip(raw) {
            *x = r / total;
        }
    }
    h
}

fn map_keypoint(position: Point2<f64>, direction: f64, rng: &mut ChaCha8Rng) -> MapKeypoint {
    MapKeypoint {
        position_m: position,
        direction_rad: direction,
        kind: KeypointKind::Corner,
        histograms: random_histograms(rng),
        views: 1,
    }
}

/// A scan descriptor at `position` [laser frame] with the map keypoint's histograms.
fn scan_descriptor(m: &MapKeypoint, laser_from_map: &Pose2) -> Descriptor {
    let keypoint = Keypoint {
        position_m: m.position_m,
        direction_rad: m.direction_rad,
        turn_rad: 1.0,
        kind: m.kind,
        polyline: 0,
        index: 0,
    }
    .transformed(laser_from_map);
    Descriptor {
        keypoint,
        histograms: m.histograms,
    }
}

/// 40 random keypoints in 30 x 30 m plus a planted scalene triangle (indices 0, 1, 2), all in one view.
fn planted_map(rng: &mut ChaCha8Rng) -> Vec<MapKeypoint> {
    let mut kps = vec![
        map_keypoint(Point2::new(4.0, 3.0), 0.3, rng),
        map_keypoint(Point2::new(7.0, 3.5), 2.0, rng),
        map_keypoint(Point2::new(5.5, 8.5), -1.7, rng),
    ];
    for _ in 0..40 {
        let p = Point2::new(rng.random_range(-15.0..15.0), rng.random_range(-15.0..15.0));
        kps.push(map_keypoint(p, rng.random_range(-PI..PI), rng));
    }
    kps
}

#[test]
fn planted_triangle_is_found_with_its_correspondences_and_its_mirror_is_not() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let kps = planted_map(&mut rng);
    let all: Vec<usize> = (0..kps.len()).collect();
    let config = TriangleConfig {
        use_pairs: false,
        // One view holds all 43 keypoints: index every triangle, not just those nearest the view's centre.
        max_triangles_per_view: 100_000,
        ..Default::default()
    };
    let features = MapFeatures::from_keypoints(kps.clone(), &[all], &config).unwrap();
    assert!(features.stats().triangles > 1000, "{:?}", features.stats());
    for trial in 0..20 {
        let map_from_laser = pose2(
            rng.random_range(-20.0..20.0),
            rng.random_range(-20.0..20.0),
            rng.random_range(-PI..PI),
        );
        let laser_from_map = map_from_laser.inverse();
        // Scan keypoints in a shuffled order, so the correspondences cannot be right by accident.
        let order = [2usize, 0, 1];
        let scan: Vec<Descriptor> = order
            .iter()
            .map(|&i| scan_descriptor(&kps[i], &laser_from_map))
            .collect();
        let (hyps, stats) = features.hypotheses_with_stats(&scan);
        assert_eq!(stats.scan_triangles, 1);
        let best = &hyps[0];
        assert!(
            near(best, &map_from_laser, 1e-6, 1e-6),
            "trial {trial}: {best:?}"
        );
        assert_eq!(best.source, HypothesisSource::Triangle);
        let mut corr = best.correspondences.clone();
        corr.sort_unstable();
        assert_eq!(corr, vec![(0, 2), (1, 0), (2, 1)], "trial {trial}");
        // Equal descriptors intersect fully (in single precision, see `histogram_intersection_f32`).
        assert!((best.score - 1.0).abs() < 1e-6);

        // The mirror image: same side lengths, reversed orientation, mirrored directions.
        let mirrored: Vec<Descriptor> = scan
            .iter()
            .map(|d| {
                let mut m = *d;
                m.keypoint.position_m.y = -m.keypoint.position_m.y;
                m.keypoint.direction_rad = -m.keypoint.direction_rad;
                m
            })
            .collect();
        let hyps = features.hypotheses(&mirrored);
        assert!(
            hyps.iter().all(|h| {
                let mut c: Vec<usize> = h.correspondences.iter().map(|&(_, m)| m).collect();
                c.sort_unstable();
                c != vec![0, 1, 2]
            }),
            "trial {trial}: the mirrored triangle matched: {hyps:?}"
        );
    }
}

/// Pairs alone (triangles off) over all of `kps`, seen from one view.
fn pairs_only(kps: &[MapKeypoint], config: TriangleConfig) -> MapFeatures {
    let all: Vec<usize> = (0..kps.len()).collect();
    let config = TriangleConfig {
        use_triangles: false,
        ..config
    };
    MapFeatures::from_keypoints(kps.to_vec(), &[all], &config).unwrap()
}

/// The planted pair (map keypoints 1 and 0) as a scan sees it from `map_from_laser`.
fn planted_pair_scan(kps: &[MapKeypoint], map_from_laser: &Pose2) -> Vec<Descriptor> {
    [1usize, 0]
        .iter()
        .map(|&i| scan_descriptor(&kps[i], &map_from_laser.inverse()))
        .collect()
}

#[test]
fn planted_pair_is_found_and_fixes_the_pose() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let kps = planted_map(&mut rng);
    let features = pairs_only(&kps, TriangleConfig::default());
    assert!(features.stats().pairs > 300, "{:?}", features.stats());
    for trial in 0..20 {
        let map_from_laser = pose2(
            rng.random_range(-20.0..20.0),
            rng.random_range(-20.0..20.0),
            rng.random_range(-PI..PI),
        );
        let scan = planted_pair_scan(&kps, &map_from_laser);
        let hyps = features.hypotheses(&scan);
        let best = &hyps[0];
        assert!(
            near(best, &map_from_laser, 1e-6, 1e-6),
            "trial {trial}: {best:?}"
        );
        assert_eq!(best.source, HypothesisSource::Pair);
        let mut corr = best.correspondences.clone();
        corr.sort_unstable();
        assert_eq!(corr, vec![(0, 1), (1, 0)]);
        // The pair with one direction flipped is not the same pair.
        let mut flipped = scan.clone();
        flipped[0].keypoint.direction_rad += PI;
        assert!(features
            .hypotheses(&flipped)
            .iter()
            .all(|h| !near(h, &map_from_laser, 0.3, 3.0)));
    }
}

#[test]
fn pairs_below_the_descriptor_bar_do_not_propose() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let kps = planted_map(&mut rng);
    let features = pairs_only(
        &kps,
        TriangleConfig {
            min_pair_score: 0.99,
            ..Default::default()
        },
    );
    let map_from_laser = pose2(3.0, -2.0, 0.7);
    let scan = planted_pair_scan(&kps, &map_from_laser);
    // Identical descriptors (intersection 1) pass the bar...
    assert!(near(
        &features.hypotheses(&scan)[0],
        &map_from_laser,
        1e-6,
        1e-6
    ));
    // ...another descriptor on the same geometry does not, and proposes without the bar.
    let mut other = scan.clone();
    other[0].histograms = random_histograms(&mut rng);
    assert!(features
        .hypotheses(&other)
        .iter()
        .all(|h| !near(h, &map_from_laser, 0.3, 3.0)));
    let unbarred = pairs_only(&kps, TriangleConfig::default());
    assert!(unbarred
        .hypotheses(&other)
        .iter()
        .any(|h| near(h, &map_from_laser, 1e-6, 1e-6)));
}

#[test]
fn bad_config_is_rejected() {
    for bad in [
        TriangleConfig {
            min_side_m: 5.0,
            max_side_m: 4.0,
            ..Default::default()
        },
        TriangleConfig {
            side_tolerance_m: 0.0,
            ..Default::default()
        },
        TriangleConfig {
            use_pairs: false,
            use_triangles: false,
            ..Default::default()
        },
        TriangleConfig {
            direction_tolerance_rad: f64::NAN,
            ..Default::default()
        },
        TriangleConfig {
            min_pair_score: 1.5,
            ..Default::default()
        },
        TriangleConfig {
            max_pair_matches: 0,
            ..Default::default()
        },
    ] {
        assert!(MapFeatures::from_keypoints(Vec::new(), &[], &bad).is_err());
    }
    let empty = MapFeatures::from_keypoints(Vec::new(), &[], &TriangleConfig::default()).unwrap();
    assert!(empty.hypotheses(&[]).is_empty());
}

// ---------------------------------------------------------------------------------------------------------
// A synthetic building drawn into a grid, and a scan ray-cast from a known pose against the same walls.

fn p(x: f64, y: f64) -> Point2<f64> {
    Point2::new(x, y)
}

/// An irregular floor (about 20 x 14 m): an outer wall with notches, an inner wall with a door, two pillars.
fn building() -> Vec<Segment> {
    let mut segs = Vec::new();
    let mut poly = |pts: &[Point2<f64>]| {
        for i in 0..pts.len() {
            segs.push((pts[i], pts[(i + 1) % pts.len()]));
        }
    };
    poly(&[
        p(1.0, 1.0),
        p(13.0, 1.0),
        p(13.0, 3.0),
        p(15.5, 3.0),
        p(15.5, 1.0),
        p(21.0, 1.0),
        p(21.0, 9.0),
        p(18.0, 9.0),
        p(18.0, 15.0),
        p(7.0, 15.0),
        p(7.0, 11.5),
        p(1.0, 11.5),
    ]);
    poly(&[p(4.0, 4.0), p(5.2, 4.0), p(5.2, 5.0), p(4.0, 5.0)]);
    poly(&[p(15.0, 6.0), p(16.5, 6.0), p(16.5, 6.8), p(15.0, 6.8)]);
    // Inner wall x = 10 from y = 1 to 5.5 and from 7 to 11.5 (a door between).
    segs.push((p(10.0, 1.0), p(10.0, 5.5)));
    segs.push((p(10.0, 7.0), p(10.0, 11.5)));
    segs.push((p(10.0, 11.5), p(7.0, 11.5)));
    segs
}

fn inside(pt: &Point2<f64>) -> bool {
    // Ray-crossing test against the outer wall only.
    let outer = &building()[..12];
    let mut crossings = 0;
    for (a, b) in outer {
        if (a.y > pt.y) != (b.y > pt.y) {
            let x = a.x + (pt.y - a.y) / (b.y - a.y) * (b.x - a.x);
            if x > pt.x {
                crossings += 1;
            }
        }
    }
    crossings % 2 == 1
}

/// The building as a 0.05 m grid: walls occupied (one cell thick lines), inside free, outside unknown.
fn building_grid() -> OccupancyGrid {
    let res = 0.05;
    let (w, h) = (460, 340);
    let mut grid = OccupancyGrid::filled(w, h, res, pose2(0.0, 0.0, 0.0), UNKNOWN).unwrap();
    for row in 0..h {
        for col in 0..w {
            let cell = Cell { col, row };
            if inside(&grid.cell_center(cell)) {
                grid.set(cell, FREE);
            }
        }
    }
    for (a, b) in building() {
        let steps = ((b - a).norm() / (0.25 * res)).ceil() as usize;
        for s in 0..=steps {
            let q = a + (b - a) * (s as f64 / steps as f64);
            if let Some(cell) = grid.world_to_cell(&q) {
                grid.set(cell, OCCUPIED);
            }
        }
    }
    grid
}

/// A 180-degree, 1-degree scan (the Intel laser) from `map_from_laser` with uniform noise of +-`noise_m`.
fn simulate(map_from_laser: &Pose2, noise_m: f64, rng: &mut ChaCha8Rng) -> Scan {
    let segs = building();
    let origin = Point2::from(map_from_laser.translation.vector);
    let heading = map_from_laser.rotation.angle();
    let ranges = (0..181)
        .map(|i| {
            let a = -PI / 2.0 + i as f64 * PI / 180.0;
            match cast_ray(&segs, origin, heading + a) {
                Some(r) if r < 30.0 => (r + rng.random_range(-noise_m..=noise_m)) as f32,
                _ => f32::INFINITY,
            }
        })
        .collect();
    Scan {
        stamp_s: 0.0,
        angle_min_rad: -PI / 2.0,
        angle_increment_rad: PI / 180.0,
        range_min_m: 0.05,
        range_max_m: 30.0,
        ranges_m: ranges,
    }
}

#[test]
fn synthetic_building_scan_finds_its_pose_among_the_top_two() {
    let stages = Stages::default_settings();
    let grid = building_grid();
    let features = stages.map_features(&grid, &TriangleConfig::default());
    let s = features.stats();
    eprintln!("synthetic building: {s:?}");
    // Deterministic despite the parallel virtual scans.
    let again = stages.map_features(&grid, &TriangleConfig::default());
    assert_eq!(again.keypoints(), features.keypoints());
    assert_eq!(
        (again.stats().triangles, again.stats().pairs),
        (s.triangles, s.pairs)
    );
    assert!(s.viewpoints > 300 && s.keypoints >= 15, "{s:?}");
    // Every corner of the drawing is a map keypoint (within the merge radius plus a raster cell).
    for (a, _) in building() {
        let nearest = features
            .keypoints()
            .iter()
            .map(|k| (k.position_m - a).norm())
            .fold(f64::INFINITY, f64::min);
        assert!(
            nearest < 0.25,
            "corner {a} has no map keypoint ({nearest:.2} m)"
        );
    }
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let poses = [
        pose2(3.0, 8.0, -0.4),
        pose2(12.0, 5.0, 2.6),
        pose2(17.0, 4.0, 1.2),
        pose2(14.0, 12.0, -2.0),
        pose2(8.0, 3.0, 0.9),
    ];
    for truth in poses {
        let scan = simulate(&truth, 0.01, &mut rng);
        let descriptors = stages.describe(&scan);
        let hyps = features.hypotheses(&descriptors);
        let rank = hyps.iter().position(|h| near(h, &truth, 0.2, 2.0));
        eprintln!(
            "pose {:?}: {} keypoints, {} hypotheses, true one at rank {rank:?}",
            (truth.translation.x, truth.translation.y),
            descriptors.len(),
            hyps.len()
        );
        assert!(
            matches!(rank, Some(0 | 1)),
            "pose {truth:?}: rank {rank:?}, top {:?}",
            hyps.first()
        );
    }
}

// ---------------------------------------------------------------------------------------------------------
// The Intel case.

struct Query {
    scan: Scan,
    truth: Pose2,
}

fn case_queries(case: &str, localizable_count: usize, every: usize) -> Vec<Query> {
    let dir = shared_data().join("cases").join(case);
    let gt = std::fs::read_to_string(dir.join("gt.csv")).unwrap();
    let mut truth = std::collections::HashMap::new();
    for line in gt.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f[5] == "1" {
            let v: Vec<f64> = f[2..5].iter().map(|x| x.parse().unwrap()).collect();
            truth.insert(f[0].parse::<usize>().unwrap(), pose2(v[0], v[1], v[2]));
        }
    }
    let mut out = Vec::new();
    let mut localizable = 0;
    for record in open_laser_scans(&dir.join("queries.clf")).unwrap() {
        let record = record.unwrap();
        if let Some(t) = truth.get(&record.index) {
            if localizable % every == 0 {
                out.push(Query {
                    scan: record.scan,
                    truth: *t,
                });
            }
            localizable += 1;
        }
    }
    assert_eq!(localizable, localizable_count);
    out
}

#[derive(Debug, Default)]
struct Recall {
    oracle: f64,
    top1: f64,
    median_time_s: f64,
    median_hypotheses: f64,
}

fn recall(features: &MapFeatures, queries: &[(Vec<Descriptor>, Pose2)]) -> Recall {
    let (mut oracle, mut top1) = (0, 0);
    let mut times = Vec::new();
    let mut counts = Vec::new();
    for (descriptors, truth) in queries {
        let (hyps, stats) = features.hypotheses_with_stats(descriptors);
        times.push(stats.time_s);
        counts.push(hyps.len() as f64);
        if hyps.iter().any(|h| near(h, truth, 0.3, 3.0)) {
            oracle += 1;
        }
        if hyps.first().is_some_and(|h| near(h, truth, 0.3, 3.0)) {
            top1 += 1;
        }
    }
    let n = queries.len().max(1) as f64;
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(0.0)
    };
    Recall {
        oracle: oracle as f64 / n,
        top1: top1 as f64 / n,
        median_time_s: median(&mut times),
        median_hypotheses: median(&mut counts),
    }
}

#[test]
fn intel_hypotheses_reach_the_reference_pose() {
    let stages = Stages::default_settings();
    let map = read_map(&shared_data().join("cases/intel/map.yaml")).unwrap();
    let start = Instant::now();
    let features = stages.map_features(&map.grid, &TriangleConfig::default());
    let build_s = start.elapsed().as_secs_f64();
    eprintln!(
        "intel map features ({build_s:.1} s): {:?}",
        features.stats()
    );
    let queries: Vec<(Vec<Descriptor>, Pose2)> = case_queries("intel", 292, 1)
        .into_iter()
        .map(|q| (stages.describe(&q.scan), q.truth))
        .collect();
    let both = recall(&features, &queries);
    let triangles = recall(
        &features.clone().with_sources(true, false).unwrap(),
        &queries,
    );
    let pairs = recall(
        &features.clone().with_sources(false, true).unwrap(),
        &queries,
    );
    eprintln!(
        "intel, {} localizable queries: oracle / top-1 recall within 0.3 m, 3 deg:\n  \
         triangles {:.3} / {:.3}\n  pairs {:.3} / {:.3}\n  both {:.3} / {:.3}\n  \
         median query {:.2} ms, median {} hypotheses",
        queries.len(),
        triangles.oracle,
        triangles.top1,
        pairs.oracle,
        pairs.top1,
        both.oracle,
        both.top1,
        both.median_time_s * 1e3,
        both.median_hypotheses
    );
    // Measured: triangles 0.757 / 0.668, pairs 0.870 / 0.740, both 0.873 / 0.757 (292 queries).
    let s = features.stats();
    assert!(s.keypoints > 1000 && s.keypoints < 5000, "{s:?}");
    assert!(
        s.triangles < 2_000_000 && s.memory_bytes < 100_000_000,
        "{s:?}"
    );
    assert!(
        triangles.oracle >= 0.70 && triangles.top1 >= 0.60,
        "{triangles:?}"
    );
    assert!(pairs.oracle >= 0.80 && pairs.top1 >= 0.68, "{pairs:?}");
    assert!(both.oracle >= 0.82 && both.top1 >= 0.70, "{both:?}");
    assert!(both.oracle >= triangles.oracle);
}

/// The ACES case, for the report (not part of the default run: it adds a second map build).
#[test]
#[ignore]
fn aces_hypotheses_reach_the_reference_pose() {
    let stages = Stages::default_settings();
    let map = read_map(&shared_data().join("cases/aces/map.yaml")).unwrap();
    let features = stages.map_features(&map.grid, &TriangleConfig::default());
    eprintln!("aces map features: {:?}", features.stats());
    let localizable = std::fs::read_to_string(shared_data().join("cases/aces/gt.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .filter(|l| l.split(',').nth(5) == Some("1"))
        .count();
    let queries: Vec<(Vec<Descriptor>, Pose2)> = case_queries("aces", localizable, 1)
        .into_iter()
        .map(|q| (stages.describe(&q.scan), q.truth))
        .collect();
    for (name, f) in [
        (
            "triangles",
            features.clone().with_sources(true, false).unwrap(),
        ),
        ("pairs", features.clone().with_sources(false, true).unwrap()),
        ("both", features.clone()),
    ] {
        let r = recall(&f, &queries);
        eprintln!("aces, {} queries, {name}: {r:?}", queries.len());
    }
}

/// The sweep behind the defaults (slow: one map build per setting).
#[test]
#[ignore]
fn sweep_triangle_settings_on_intel() {
    let stages = Stages::default_settings();
    let map = read_map(&shared_data().join("cases/intel/map.yaml")).unwrap();
    let queries: Vec<(Vec<Descriptor>, Pose2)> = case_queries("intel", 292, 1)
        .into_iter()
        .map(|q| (stages.describe(&q.scan), q.truth))
        .collect();
    let d = TriangleConfig::default();
    let settings = [
        ("default", d),
        ("min_views 1", TriangleConfig { min_views: 1, ..d }),
        ("min_views 3", TriangleConfig { min_views: 3, ..d }),
        (
            "direction 10",
            TriangleConfig {
                direction_tolerance_rad: 10f64.to_radians(),
                ..d
            },
        ),
        (
            "direction 15",
            TriangleConfig {
                direction_tolerance_rad: 15f64.to_radians(),
                ..d
            },
        ),
        (
            "tri/view 4000",
            TriangleConfig {
                max_triangles_per_view: 4000,
                ..d
            },
        ),
        (
            "tri/view 20000",
            TriangleConfig {
                max_triangles_per_view: 20000,
                ..d
            },
        ),
        (
            "tolerance 0.1",
            TriangleConfig {
                side_tolerance_m: 0.1,
                ..d
            },
        ),
        (
            "tolerance 0.3",
            TriangleConfig {
                side_tolerance_m: 0.3,
                ..d
            },
        ),
    ];
    for (name, config) in settings {
        let features = stages.map_features(&map.grid, &config);
        let r = recall(&features, &queries);
        let s = features.stats();
        eprintln!(
            "{name:>16}: oracle {:.3} top-1 {:.3}  median {:.1} ms  | {} keypoints {} triangles {} pairs {:.0} MB",
            r.oracle,
            r.top1,
            r.median_time_s * 1e3,
            s.keypoints,
            s.triangles,
            s.pairs,
            s.memory_bytes as f64 / 1e6
        );
    }
}
