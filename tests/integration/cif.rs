//! The first three stages of the CIF fast path (resample -> keypoints -> descriptors) against simulated scans
//! with known geometry and against real scans of the Intel Research Lab with corrected poses.
//!
//! Measurements (`cargo test --test cif -- --nocapture` prints them; `cargo test --test cif -- --ignored
//! --nocapture` runs the parameter sweep that chose the defaults).

use crate::common::{cast_ray, Segment};
use cifloc::cif::{CifConfig, CifExtractor, Descriptor};
use cifloc::geometry::{angle_diff, pose2, Pose2};
use cifloc::keypoints::{Keypoint, KeypointConfig, KeypointDetector, KeypointKind};
use cifloc::resample::{EndKind, Polyline, ResampleConfig, Resampler};
use cifloc::Scan;
use nalgebra::Point2;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;
use std::sync::OnceLock;

// ---------------------------------------------------------------------------------------------------------
// The three stages with their default settings.

struct Pipeline {
    resampler: Resampler,
    detector: KeypointDetector,
    extractor: CifExtractor,
}

impl Pipeline {
    fn new(r: ResampleConfig, k: KeypointConfig, c: CifConfig) -> Self {
        Self {
            resampler: Resampler::new(r).unwrap(),
            detector: KeypointDetector::new(k).unwrap(),
            extractor: CifExtractor::new(c).unwrap(),
        }
    }

    fn default_settings() -> Self {
        Self::new(Default::default(), Default::default(), Default::default())
    }

    fn run(&self, scan: &Scan) -> (Vec<Polyline>, Vec<Keypoint>, Vec<Descriptor>) {
        let polylines = self.resampler.resample(scan);
        let keypoints = self.detector.detect(&polylines);
        let descriptors = self.extractor.describe(&polylines, &keypoints);
        (polylines, keypoints, descriptors)
    }
}

// ---------------------------------------------------------------------------------------------------------
// A tiny 2D ray caster over line segments (world frame).

fn p(x: f64, y: f64) -> Point2<f64> {
    Point2::new(x, y)
}

/// The closed polygon through `corners` as segments.
fn polygon(corners: &[Point2<f64>]) -> Vec<Segment> {
    (0..corners.len())
        .map(|i| (corners[i], corners[(i + 1) % corners.len()]))
        .collect()
}

/// Scan of `segments` from `world_from_laser`; `noise_m` is the half-width of uniform range noise.
fn simulate(
    segments: &[Segment],
    world_from_laser: &Pose2,
    angle_min: f64,
    increment: f64,
    beams: usize,
    noise_m: f64,
    rng: &mut ChaCha8Rng,
) -> Scan {
    let origin = Point2::from(world_from_laser.translation.vector);
    let heading = world_from_laser.rotation.angle();
    let range_max = 30.0;
    let ranges = (0..beams)
        .map(|i| {
            let a = heading + angle_min + i as f64 * increment;
            match cast_ray(segments, origin, a) {
                Some(r) if r <= range_max => {
                    let n = if noise_m > 0.0 {
                        rng.random_range(-noise_m..noise_m)
                    } else {
                        0.0
                    };
                    (r + n) as f32
                }
                _ => f32::INFINITY,
            }
        })
        .collect();
    Scan {
        stamp_s: 0.0,
        angle_min_rad: angle_min,
        angle_increment_rad: increment,
        range_min_m: 0.05,
        range_max_m: range_max,
        ranges_m: ranges,
    }
}

fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

// ---------------------------------------------------------------------------------------------------------
// Resampling.

#[test]
fn straight_wall_resamples_at_uniform_spacing() {
    let wall = [(p(-5.0, 2.0), p(5.0, 2.0))];
    let inc = 0.5f64.to_radians();
    let pipeline = Pipeline::default_settings();
    for (noise, tolerance) in [(0.0, 1e-6), (0.01, 1e-6)] {
        let scan = simulate(
            &wall,
            &pose2(0.3, -0.2, 0.1),
            0.3,
            inc,
            250,
            noise,
            &mut rng(1),
        );
        let polylines = pipeline.resampler.resample(&scan);
        assert_eq!(polylines.len(), 1, "noise {noise}");
        let line = &polylines[0];
        assert!(line.len() > 50);
        // Chord re-sampling: straight-line spacing is exact even on noisy data.
        for w in line.points_m.windows(2) {
            let gap = (w[1] - w[0]).norm();
            assert!((gap - 0.1).abs() < tolerance, "noise {noise}: gap {gap}");
        }
        // ... and the points stay on the wall (laser frame: wall at distance 2.2 * cos(0.1) rotated).
        let world_from_laser = pose2(0.3, -0.2, 0.1);
        for q in &line.points_m {
            assert!(((world_from_laser * q).y - 2.0).abs() < noise + 1e-6);
        }
        assert!(
            pipeline.detector.detect(&polylines).is_empty(),
            "no keypoint on a straight wall"
        );
    }
}

#[test]
fn gap_larger_than_break_distance_splits_and_smaller_one_does_not() {
    let inc = 0.5f64.to_radians();
    let pipeline = Pipeline::default_settings();
    let laser = pose2(0.0, 0.0, 0.0);
    // A 1 m doorway in a wall 2 m ahead, nothing behind it: two pieces with no-return ends at the doorway.
    let wall = [(p(-4.0, 2.0), p(-0.5, 2.0)), (p(0.5, 2.0), p(4.0, 2.0))];
    let scan = simulate(&wall, &laser, 0.2, inc, 300, 0.0, &mut rng(2));
    let polylines = pipeline.resampler.resample(&scan);
    assert_eq!(polylines.len(), 2);
    assert_eq!(polylines[0].end, EndKind::NoReturn);
    assert_eq!(polylines[1].start, EndKind::NoReturn);
    // The same doorway with a back wall: the near pieces end free, the back wall's ends are occluded.
    let mut with_back = wall.to_vec();
    with_back.push((p(-3.0, 4.0), p(3.0, 4.0)));
    let scan = simulate(&with_back, &laser, 0.2, inc, 300, 0.0, &mut rng(2));
    let polylines = pipeline.resampler.resample(&scan);
    assert_eq!(polylines.len(), 3);
    assert_eq!(polylines[0].end, EndKind::Free);
    assert_eq!(
        (polylines[1].start, polylines[1].end),
        (EndKind::Occluded, EndKind::Occluded)
    );
    assert_eq!(polylines[2].start, EndKind::Free);
    let keypoints = pipeline.detector.detect(&polylines);
    let kinds: Vec<KeypointKind> = keypoints.iter().map(|k| k.kind).collect();
    assert_eq!(kinds, vec![KeypointKind::LastEnd, KeypointKind::FirstEnd]);
    for (kp, jamb) in keypoints.iter().zip([p(0.5, 2.0), p(-0.5, 2.0)]) {
        assert!((kp.position_m - jamb).norm() < 0.15, "{kp:?}");
    }
    // A 0.3 m gap (less than the 0.5 m break distance) with nothing behind stays one piece.
    let narrow = [(p(-4.0, 2.0), p(-0.15, 2.0)), (p(0.15, 2.0), p(4.0, 2.0))];
    let scan = simulate(&narrow, &laser, 0.2, inc, 300, 0.0, &mut rng(2));
    assert_eq!(pipeline.resampler.resample(&scan).len(), 1);
}

#[test]
fn far_grazing_wall_stays_whole_with_adaptive_breaks_only() {
    // A wall 1.74 m to the left, seen by 1 degree beams from 5.7 to 40 degrees: below about 14 degrees its
    // hits are more than 0.5 m apart (1 m at 10 degrees, 10 m range), so the paper's fixed break cuts the far
    // part into pieces; the adaptive rule keeps every wall seen at more than lambda - dphi = 4 degrees.
    let wall = [(p(1.0, 1.74), p(19.0, 1.74))];
    let laser = pose2(0.0, 0.0, 0.0);
    let scan = simulate(&wall, &laser, 0.1, 1f64.to_radians(), 35, 0.0, &mut rng(3));
    let adaptive = Resampler::new(ResampleConfig::default()).unwrap();
    let fixed = Resampler::new(ResampleConfig {
        grazing_angle_rad: 0.0,
        ..Default::default()
    })
    .unwrap();
    assert_eq!(adaptive.resample(&scan).len(), 1);
    let pieces = fixed.resample(&scan);
    let longest = pieces.iter().map(|l| l.len()).max().unwrap_or(0);
    assert!(
        longest < adaptive.resample(&scan)[0].len() / 2,
        "{}",
        pieces.len()
    );
}

#[test]
fn invalid_beams_are_skipped() {
    let wall = [(p(-5.0, 2.0), p(5.0, 2.0))];
    let inc = 0.5f64.to_radians();
    let mut scan = simulate(
        &wall,
        &pose2(0.0, 0.0, 0.0),
        0.4,
        inc,
        250,
        0.0,
        &mut rng(4),
    );
    for (i, bad) in [f32::NAN, f32::INFINITY, -1.0, 0.01, 1e9, f32::NEG_INFINITY]
        .into_iter()
        .enumerate()
    {
        scan.ranges_m[20 + 30 * i] = bad;
        scan.ranges_m[21 + 30 * i] = bad;
    }
    let polylines = Pipeline::default_settings().resampler.resample(&scan);
    assert_eq!(
        polylines.len(),
        1,
        "two missing beams 2 cm apart do not break a wall"
    );
    for q in &polylines[0].points_m {
        assert!(q.x.is_finite() && (q.y - 2.0).abs() < 1e-6, "{q:?}");
    }
}

#[test]
fn empty_and_all_invalid_scans_give_nothing() {
    let pipeline = Pipeline::default_settings();
    let mut scan = Scan {
        stamp_s: 0.0,
        angle_min_rad: -PI / 2.0,
        angle_increment_rad: PI / 179.0,
        range_min_m: 0.1,
        range_max_m: 80.0,
        ranges_m: vec![],
    };
    for ranges in [
        vec![],
        vec![f32::NAN; 180],
        vec![81.83; 180],
        vec![0.0; 180],
    ] {
        scan.ranges_m = ranges;
        let (polylines, keypoints, descriptors) = pipeline.run(&scan);
        assert!(polylines.is_empty() && keypoints.is_empty() && descriptors.is_empty());
    }
}

// ---------------------------------------------------------------------------------------------------------
// Keypoints on simulated corners and rooms.

/// Every keypoint is within `tol` of a corner and every corner in `expected` has exactly one keypoint.
fn assert_keypoints_at(keypoints_world: &[Point2<f64>], expected: &[Point2<f64>], tol: f64) {
    for k in keypoints_world {
        assert!(
            expected.iter().any(|c| (k - c).norm() < tol),
            "keypoint {k:?} is not at a corner {expected:?}"
        );
    }
    for c in expected {
        let n = keypoints_world
            .iter()
            .filter(|k| (*k - c).norm() < tol)
            .count();
        assert_eq!(n, 1, "corner {c:?} has {n} keypoints: {keypoints_world:?}");
    }
}

#[test]
fn l_shaped_corner_gives_one_keypoint_at_the_corner() {
    let corner = p(3.0, 2.0);
    let walls = [(p(-2.0, 2.0), corner), (corner, p(3.0, -3.0))];
    let pipeline = Pipeline::default_settings();
    let inc = PI / 179.0;
    for (seed, laser) in [
        pose2(0.0, 0.0, 0.0),
        pose2(0.5, -1.0, 0.6),
        pose2(-0.7, 0.4, -0.3),
    ]
    .into_iter()
    .enumerate()
    {
        let scan = simulate(
            &walls,
            &laser,
            -PI / 2.0,
            inc,
            180,
            0.01,
            &mut rng(10 + seed as u64),
        );
        let (_, keypoints, _) = pipeline.run(&scan);
        let world: Vec<Point2<f64>> = keypoints.iter().map(|k| laser * k.position_m).collect();
        assert_keypoints_at(&world, &[corner], 0.15);
        // The bisector of a concave corner seen from inside points back into the room.
        let kp = keypoints[0].transformed(&laser);
        assert!(
            angle_diff(kp.direction_rad, -0.75 * PI).abs() < 0.15,
            "{kp:?}"
        );
    }
}

#[test]
fn rectangular_room_gives_keypoints_at_its_corners_only() {
    let corners = [p(-2.0, -1.5), p(4.0, -1.5), p(4.0, 2.5), p(-2.0, 2.5)];
    let room = polygon(&corners);
    let pipeline = Pipeline::default_settings();
    let mut r = rng(20);
    for trial in 0..5 {
        let laser = pose2(
            r.random_range(-1.0..2.0),
            r.random_range(-0.5..1.5),
            r.random_range(-PI..PI),
        );
        // Full circle (one closed polyline) and 270 degrees (only the corners in view).
        let full = simulate(&room, &laser, -PI, 2.0 * PI / 360.0, 360, 0.01, &mut r);
        let (polylines, keypoints, descriptors) = pipeline.run(&full);
        assert_eq!(polylines.len(), 1);
        assert!(polylines[0].closed, "trial {trial}");
        let world: Vec<Point2<f64>> = keypoints.iter().map(|k| laser * k.position_m).collect();
        assert_keypoints_at(&world, &corners, 0.15);
        assert_eq!(descriptors.len(), 4);
        let fov = simulate(
            &room,
            &laser,
            -0.75 * PI,
            0.75 * PI / 270.0 * 2.0,
            271,
            0.01,
            &mut r,
        );
        let (_, keypoints, _) = pipeline.run(&fov);
        let world: Vec<Point2<f64>> = keypoints.iter().map(|k| laser * k.position_m).collect();
        // Every keypoint is at a corner; every corner well inside the field of view has exactly one (a corner
        // at the very edge has lost an arm and may or may not be found).
        for k in &world {
            assert!(corners.iter().any(|c| (k - c).norm() < 0.15), "{k:?}");
        }
        for c in &corners {
            let v = laser.inverse() * c;
            if v.y.atan2(v.x).abs() < 0.75 * PI - 0.15 {
                let n = world.iter().filter(|k| (*k - c).norm() < 0.15).count();
                assert_eq!(n, 1, "corner {c:?}: {world:?}");
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------------------
// Invariance.

/// A room with recesses, a pillar and a cabinet: corners of both signs, free ends behind the pillar.
fn cluttered_room() -> (Vec<Segment>, Vec<Point2<f64>>) {
    let outline = [
        p(-3.0, -2.5),
        p(1.0, -2.5),
        p(1.0, -3.2),
        p(2.5, -3.2),
        p(2.5, -2.5),
        p(5.0, -2.5),
        p(5.0, 1.0),
        p(6.0, 1.5),
        p(5.0, 3.0),
        p(0.5, 3.0),
        p(0.5, 2.2),
        p(-1.0, 2.2),
        p(-1.0, 3.0),
        p(-3.0, 3.0),
    ];
    let pillar = [p(2.6, 0.9), p(3.2, 0.9), p(3.2, 1.5), p(2.6, 1.5)];
    let cabinet = [p(-2.2, -1.0), p(-1.4, -1.4), p(-1.0, -0.6), p(-1.8, -0.2)];
    let mut segments = polygon(&outline);
    segments.extend(polygon(&pillar));
    segments.extend(polygon(&cabinet));
    let mut corners = outline.to_vec();
    corners.extend(pillar);
    corners.extend(cabinet);
    (segments, corners)
}

/// A random laser position in the free part of [`cluttered_room`], at least 0.5 m from the pillar and the
/// cabinet (so a pose moved by 0.3 m is still outside them).
fn free_position(r: &mut ChaCha8Rng) -> (f64, f64) {
    let boxes = [(2.6, 3.2, 0.9, 1.5), (-2.2, -1.0, -1.4, -0.2)];
    loop {
        let (x, y) = (r.random_range(-2.3..4.3), r.random_range(-1.8..2.3));
        let clear = boxes
            .iter()
            .all(|&(x0, x1, y0, y1)| x < x0 - 0.5 || x > x1 + 0.5 || y < y0 - 0.5 || y > y1 + 0.5);
        if clear {
            return (x, y);
        }
    }
}

/// Statistics of keypoint correspondence between two scans whose keypoints are already in one frame.
#[derive(Debug, Default)]
struct Agreement {
    keypoints: usize,
    repeated: usize,
    intersections: Vec<f64>,
    nearest_is_same: usize,
    direction_errors: Vec<f64>,
}

/// For each descriptor of `a`, the descriptor of `b` at the same place (within `radius_m`, both given in a
/// common frame by `common_from_a`, `common_from_b`), its intersection, and whether the nearest
/// descriptor of `b` (least squared distance) is that one.
fn agreement(
    a: &[Descriptor],
    common_from_a: &Pose2,
    b: &[Descriptor],
    common_from_b: &Pose2,
    radius_m: f64,
) -> Agreement {
    let ka: Vec<Keypoint> = a
        .iter()
        .map(|d| d.keypoint.transformed(common_from_a))
        .collect();
    let kb: Vec<Keypoint> = b
        .iter()
        .map(|d| d.keypoint.transformed(common_from_b))
        .collect();
    let mut out = Agreement {
        keypoints: a.len(),
        ..Default::default()
    };
    for (i, da) in a.iter().enumerate() {
        let partner = (0..b.len())
            .filter(|&j| (kb[j].position_m - ka[i].position_m).norm() < radius_m)
            .min_by(|&x, &y| {
                let dx = (kb[x].position_m - ka[i].position_m).norm();
                let dy = (kb[y].position_m - ka[i].position_m).norm();
                dx.total_cmp(&dy)
            });
        let Some(j) = partner else { continue };
        out.repeated += 1;
        out.intersections.push(da.intersection(&b[j]));
        out.direction_errors
            .push(angle_diff(ka[i].direction_rad, kb[j].direction_rad).abs());
        let nearest = (0..b.len())
            .min_by(|&x, &y| {
                da.squared_distance(&b[x])
                    .total_cmp(&da.squared_distance(&b[y]))
            })
            .unwrap();
        if nearest == j {
            out.nearest_is_same += 1;
        }
    }
    out
}

#[test]
fn descriptors_agree_after_a_random_rigid_motion() {
    let (room, _) = cluttered_room();
    let pipeline = Pipeline::default_settings();
    let mut r = rng(30);
    let fov = 1.5 * PI;
    let beams = 541;
    let inc = fov / (beams - 1) as f64;
    let mut total = Agreement::default();
    for _ in 0..20 {
        let (x, y) = free_position(&mut r);
        let world_from_a = pose2(x, y, 0.0);
        // The moved pose: up to 0.3 m away, turned by up to 0.5 rad, with the scan start angle turned back
        // so the same part of the room stays in view.
        let (dx, dy, dtheta) = (
            r.random_range(-0.3..0.3),
            r.random_range(-0.3..0.3),
            r.random_range(-0.5..0.5),
        );
        let world_from_b = pose2(
            world_from_a.translation.x + dx,
            world_from_a.translation.y + dy,
            dtheta,
        );
        let scan_a = simulate(&room, &world_from_a, -fov / 2.0, inc, beams, 0.01, &mut r);
        let scan_b = simulate(
            &room,
            &world_from_b,
            -fov / 2.0 - dtheta,
            inc,
            beams,
            0.01,
            &mut r,
        );
        let (_, _, da) = pipeline.run(&scan_a);
        let (_, _, db) = pipeline.run(&scan_b);
        let a = agreement(&da, &world_from_a, &db, &world_from_b, 0.15);
        total.keypoints += a.keypoints;
        total.repeated += a.repeated;
        total.nearest_is_same += a.nearest_is_same;
        total.intersections.extend(a.intersections);
        total.direction_errors.extend(a.direction_errors);
    }
    let repeat = total.repeated as f64 / total.keypoints as f64;
    let nearest = total.nearest_is_same as f64 / total.repeated as f64;
    let mut sorted = total.intersections.clone();
    let median_intersection = median(&mut sorted);
    let p10_intersection = sorted[sorted.len() / 10];
    let median_direction = median(&mut total.direction_errors.clone());
    eprintln!(
        "simulated rigid motion: {} keypoints, repeated {:.3}, intersection median {:.3} p10 {:.3}, \
         nearest descriptor is the same corner {:.3}, direction error median {:.2} deg",
        total.keypoints,
        repeat,
        median_intersection,
        p10_intersection,
        nearest,
        median_direction.to_degrees()
    );
    assert!(total.keypoints > 100);
    assert!(repeat > 0.85, "repeat {repeat}");
    assert!(median_intersection > 0.85, "{median_intersection}");
    assert!(p10_intersection > 0.6, "{p10_intersection}");
    assert!(nearest > 0.75, "{nearest}");
    assert!(median_direction < 5f64.to_radians());
}

#[test]
fn rotating_the_laser_frame_leaves_descriptors_identical() {
    let (room, _) = cluttered_room();
    let pipeline = Pipeline::default_settings();
    let mut r = rng(40);
    for _ in 0..10 {
        let (x, y) = free_position(&mut r);
        let laser = pose2(x, y, r.random_range(-PI..PI));
        let beams = 541;
        let inc = 1.5 * PI / (beams - 1) as f64;
        let scan = simulate(&room, &laser, -0.75 * PI, inc, beams, 0.01, &mut r);
        // Same ranges, beams turned by theta: the endpoints rotate about the laser origin.
        let theta = r.random_range(-PI..PI);
        let rotated = Scan {
            angle_min_rad: scan.angle_min_rad + theta,
            ..scan.clone()
        };
        let (_, ka, da) = pipeline.run(&scan);
        let (_, kb, db) = pipeline.run(&rotated);
        assert!(!ka.is_empty());
        assert_eq!(ka.len(), kb.len());
        let turn = pose2(0.0, 0.0, theta);
        for (x, y) in da.iter().zip(&db) {
            let moved = x.keypoint.transformed(&turn);
            assert!((moved.position_m - y.keypoint.position_m).norm() < 1e-9);
            assert!(angle_diff(moved.direction_rad, y.keypoint.direction_rad).abs() < 1e-9);
            assert_eq!(
                (x.keypoint.kind, x.keypoint.index),
                (y.keypoint.kind, y.keypoint.index)
            );
            for (u, v) in x.histograms.iter().zip(&y.histograms) {
                assert!((u - v).abs() < 1e-9, "{u} vs {v}");
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------------------
// Real data: the Intel Research Lab, corrected poses.

/// Minimal FLASER reader for these tests only (to be replaced by `cifloc::io::carmen`): every
/// `FLASER n r_1..r_n x y theta ...` line of a gzipped CARMEN log as a scan (beam i at -pi/2 + i pi/(n-1),
/// no-return codes above 80 m invalid) and its logged map-frame laser pose.
fn read_flaser(name: &str) -> Vec<(Scan, Pose2)> {
    use std::io::BufRead;
    let path = format!(
        "{}/radish-corrected/{name}",
        concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data")
    );
    let file = std::fs::File::open(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let reader = std::io::BufReader::new(flate2::read::GzDecoder::new(file));
    let mut out = Vec::new();
    for line in reader.lines() {
        let line = line.unwrap();
        let mut fields = line.split_whitespace();
        if fields.next() != Some("FLASER") {
            continue;
        }
        let numbers: Vec<f64> = fields.filter_map(|f| f.parse().ok()).collect();
        let n = numbers[0] as usize;
        let ranges: Vec<f32> = numbers[1..=n].iter().map(|&r| r as f32).collect();
        let (x, y, theta) = (numbers[n + 1], numbers[n + 2], numbers[n + 3]);
        out.push((
            Scan {
                stamp_s: 0.0,
                angle_min_rad: -PI / 2.0,
                angle_increment_rad: PI / (n - 1) as f64,
                range_min_m: 0.0,
                range_max_m: 80.0,
                ranges_m: ranges,
            },
            pose2(x, y, theta),
        ));
    }
    out
}

fn intel() -> &'static [(Scan, Pose2)] {
    static LOG: OnceLock<Vec<(Scan, Pose2)>> = OnceLock::new();
    LOG.get_or_init(|| read_flaser("intel-corrected.log.gz"))
}

/// Keypoint counts and scan-to-scan statistics over the pairs `(k, k + 1)` for `k` in `starts`.
struct RealStats {
    median_keypoints: f64,
    repeatability: f64,
    median_intersection: f64,
    nearest: f64,
    median_direction_deg: f64,
    scans: usize,
}

fn real_stats(log: &[(Scan, Pose2)], pairs: &[usize], pipeline: &Pipeline) -> RealStats {
    let mut counts = Vec::new();
    let mut total = Agreement::default();
    let mut scans = std::collections::BTreeMap::new();
    for &k in pairs {
        for i in [k, k + 1] {
            scans.entry(i).or_insert_with(|| pipeline.run(&log[i].0).2);
        }
        let a = agreement(&scans[&k], &log[k].1, &scans[&(k + 1)], &log[k + 1].1, 0.2);
        total.keypoints += a.keypoints;
        total.repeated += a.repeated;
        total.nearest_is_same += a.nearest_is_same;
        total.intersections.extend(a.intersections);
        total.direction_errors.extend(a.direction_errors);
    }
    for d in scans.values() {
        counts.push(d.len() as f64);
    }
    RealStats {
        median_keypoints: median(&mut counts),
        repeatability: total.repeated as f64 / total.keypoints.max(1) as f64,
        median_intersection: median(&mut total.intersections),
        nearest: total.nearest_is_same as f64 / total.repeated.max(1) as f64,
        median_direction_deg: median(&mut total.direction_errors).to_degrees(),
        scans: scans.len(),
    }
}

/// 20 scans of the Intel log: four runs of five consecutive scans spread over the log.
fn intel_pairs() -> Vec<usize> {
    [100, 300, 500, 700]
        .into_iter()
        .flat_map(|s| s..s + 4)
        .collect()
}

#[test]
fn intel_scans_have_repeatable_keypoints() {
    let log = intel();
    assert_eq!(log.len(), 910);
    let stats = real_stats(log, &intel_pairs(), &Pipeline::default_settings());
    eprintln!(
        "intel, {} scans: median {} keypoints per scan; repeated in the next scan within 0.2 m: {:.3}; \
         intersection of repeated pairs median {:.3}; nearest descriptor is the repeated one {:.3}; \
         direction error median {:.1} deg",
        stats.scans,
        stats.median_keypoints,
        stats.repeatability,
        stats.median_intersection,
        stats.nearest,
        stats.median_direction_deg
    );
    assert_eq!(stats.scans, 20);
    assert!(
        (5.0..=25.0).contains(&stats.median_keypoints),
        "median keypoints {}",
        stats.median_keypoints
    );
    // Measured on these 20 scans: 11 keypoints, repeatability 0.533, intersection 0.874, nearest 0.802.
    assert!(
        stats.repeatability > 0.45,
        "repeatability {}",
        stats.repeatability
    );
    assert!(
        stats.median_intersection > 0.75,
        "{}",
        stats.median_intersection
    );
    assert!(stats.nearest > 0.6, "{}", stats.nearest);
}

/// Parameter sweep on all consecutive pairs of three logs (every 5th pair); prints a table, asserts only
/// that it ran. `cargo test --test cif -- --ignored --nocapture sweep`.
#[test]
#[ignore]
fn sweep_keypoint_and_descriptor_settings() {
    let logs: Vec<(&str, Vec<(Scan, Pose2)>)> = [
        "intel-corrected.log.gz",
        "aces-corrected.log.gz",
        "freiburg-079-corrected.log.gz",
    ]
    .into_iter()
    .map(|name| (name, read_flaser(name)))
    .collect();
    let variants: Vec<(&str, ResampleConfig, KeypointConfig, CifConfig)> = {
        let r = ResampleConfig::default();
        let k = KeypointConfig::default();
        let c = CifConfig::default();
        vec![
            ("default", r, k, c),
            (
                "no free ends",
                r,
                KeypointConfig {
                    free_ends: false,
                    ..k
                },
                c,
            ),
            (
                "hard bins",
                r,
                k,
                CifConfig {
                    soft_binning: false,
                    ..c
                },
            ),
            (
                "fixed 0.5 m breaks",
                ResampleConfig {
                    grazing_angle_rad: 0.0,
                    ..r
                },
                k,
                c,
            ),
            (
                "thresh 20",
                r,
                KeypointConfig {
                    turn_threshold_rad: 20f64.to_radians(),
                    ..k
                },
                c,
            ),
            (
                "thresh 30",
                r,
                KeypointConfig {
                    turn_threshold_rad: 30f64.to_radians(),
                    ..k
                },
                c,
            ),
            (
                "thresh 40",
                r,
                KeypointConfig {
                    turn_threshold_rad: 40f64.to_radians(),
                    ..k
                },
                c,
            ),
            ("alpha 1", r, KeypointConfig { arm_points: 1, ..k }, c),
            ("alpha 3", r, KeypointConfig { arm_points: 3, ..k }, c),
            ("min points 3", ResampleConfig { min_points: 3, ..r }, k, c),
            ("min points 8", ResampleConfig { min_points: 8, ..r }, k, c),
            (
                "suppress 2",
                r,
                KeypointConfig {
                    suppression_points: 2,
                    ..k
                },
                c,
            ),
        ]
    };
    for (name, log) in &logs {
        let pairs: Vec<usize> = (0..log.len() - 1).step_by(5).collect();
        eprintln!("{name}: {} pairs", pairs.len());
        eprintln!("  variant              kp/scan  repeat  inters  nearest  dir[deg]");
        for (label, r, k, c) in &variants {
            let s = real_stats(log, &pairs, &Pipeline::new(*r, *k, *c));
            eprintln!(
                "  {label:<20} {:>7.1} {:>7.3} {:>7.3} {:>8.3} {:>9.1}",
                s.median_keypoints,
                s.repeatability,
                s.median_intersection,
                s.nearest,
                s.median_direction_deg
            );
        }
    }
    assert_eq!(logs.len(), 3);
}

// ---------------------------------------------------------------------------------------------------------
// Robustness: nothing the ranges can hold makes any stage panic.

fn any_range() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => 0.0f32..30.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => -1e30f32..0.0,
        1 => Just(f32::MAX),
        1 => 1e3f32..1e30,
        1 => Just(0.0f32),
        1 => any::<f32>(),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn no_stage_panics_on_arbitrary_ranges(
        ranges in prop::collection::vec(any_range(), 0..400),
        angle_min in prop_oneof![Just(-PI), -10.0f64..10.0, Just(f64::NAN)],
        increment in prop_oneof![
            Just(PI / 179.0), Just(-PI / 179.0), Just(2.0 * PI / 360.0), Just(0.0), -1.0f64..1.0,
            Just(f64::INFINITY), Just(1e300)
        ],
        range_min in prop_oneof![Just(0.0f64), Just(0.1), Just(-1.0)],
        range_max in prop_oneof![Just(30.0f64), Just(f64::INFINITY), Just(1e30)],
    ) {
        let scan = Scan {
            stamp_s: 0.0,
            angle_min_rad: angle_min,
            angle_increment_rad: increment,
            range_min_m: range_min,
            range_max_m: range_max,
            ranges_m: ranges,
        };
        let pipeline = Pipeline::default_settings();
        let (polylines, keypoints, descriptors) = pipeline.run(&scan);
        for l in &polylines {
            prop_assert!(l.points_m.iter().all(|q| q.x.is_finite() && q.y.is_finite()));
        }
        prop_assert_eq!(keypoints.len(), descriptors.len());
        for d in &descriptors {
            prop_assert!(d.histograms.iter().all(|x| x.is_finite() && *x >= 0.0));
        }
    }
}
