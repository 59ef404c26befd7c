//! Tests of the branch-and-bound global search (`cifloc::bnb`).

use cifloc::bnb::{BnbConfig, BnbMatcher, BnbResult, BnbStatus};
use cifloc::geometry::{pose2, pose_error, Pose2};
use cifloc::map::{Cell, CellState, OccupancyGrid, FREE, OCCUPIED, UNKNOWN};
use cifloc::Scan;
use nalgebra::Point2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;
use std::path::Path;
use std::time::Duration;

// ---------------------------------------------------------------------------------------------
// Synthetic world
// ---------------------------------------------------------------------------------------------

/// An 8 m x 6 m room (walls 0.1 m thick) inside a 0.5 m unknown margin, with an inner wall, a pillar
/// and an L-shaped feature so that no symmetry maps the room onto itself.
fn room(resolution_m: f64, map_from_grid: Pose2) -> OccupancyGrid {
    let (w, h) = (
        (9.0 / resolution_m).round() as usize,
        (7.0 / resolution_m).round() as usize,
    );
    let mut grid = OccupancyGrid::filled(w, h, resolution_m, map_from_grid, UNKNOWN).unwrap();
    // Room-local coordinates: the room spans [0.5, 8.5] x [0.5, 6.5] in the grid frame.
    let inside =
        |x: f64, y: f64, x0: f64, y0: f64, x1: f64, y1: f64| x >= x0 && x < x1 && y >= y0 && y < y1;
    for row in 0..h {
        for col in 0..w {
            let (x, y) = (
                (col as f64 + 0.5) * resolution_m,
                (row as f64 + 0.5) * resolution_m,
            );
            let cell = Cell { col, row };
            if !inside(x, y, 0.5, 0.5, 8.5, 6.5) {
                continue;
            }
            let wall = !inside(x, y, 0.6, 0.6, 8.4, 6.4)
                || inside(x, y, 3.0, 0.6, 3.1, 3.0) // inner wall from the bottom
                || inside(x, y, 5.8, 3.8, 6.4, 4.6) // pillar
                || inside(x, y, 1.4, 4.4, 2.6, 4.5) // L, long leg
                || inside(x, y, 1.4, 4.4, 1.5, 5.6) // L, short leg
                || inside(x, y, 6.5, 1.2, 7.5, 1.3); // a lone wall segment
            grid.set(cell, if wall { OCCUPIED } else { FREE });
        }
    }
    grid
}

/// Standard normal sample (Box-Muller), so the tests need no extra crate.
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random_range(1e-12..1.0);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
}

/// Ray-casts a scan from `map_from_laser`: `beams` beams over 360 degrees, range noise `noise_m`.
fn simulate(
    grid: &OccupancyGrid,
    map_from_laser: &Pose2,
    beams: usize,
    noise_m: f64,
    rng: &mut ChaCha8Rng,
) -> Scan {
    let range_max_m = 20.0;
    let increment = 2.0 * PI / beams as f64;
    let march = grid.resolution_m() / 10.0;
    let ranges_m = (0..beams)
        .map(|i| {
            let a = -PI + i as f64 * increment;
            let dir = map_from_laser.rotation * nalgebra::Vector2::new(a.cos(), a.sin());
            let origin = Point2::from(map_from_laser.translation.vector);
            let mut r = 0.0;
            while r < range_max_m {
                let p = origin + dir * r;
                match grid.world_to_cell(&p).map(|c| grid.state(c)) {
                    Some(CellState::Occupied) => return (r + noise_m * gaussian(rng)) as f32,
                    None => return f32::INFINITY,
                    _ => r += march,
                }
            }
            f32::INFINITY
        })
        .collect();
    Scan {
        stamp_s: 0.0,
        angle_min_rad: -PI,
        angle_increment_rad: increment,
        range_min_m: 0.05,
        range_max_m,
        ranges_m,
    }
}

/// A random laser pose in known-free space at least `clearance_m` from any wall.
fn random_free_pose(grid: &OccupancyGrid, clearance_m: f64, rng: &mut ChaCha8Rng) -> Pose2 {
    let field = grid.distance_field();
    let corners = grid.corners();
    let (xs, ys): (Vec<f64>, Vec<f64>) = corners.iter().map(|p| (p.x, p.y)).unzip();
    let (x0, x1) = (
        xs.iter().cloned().fold(f64::MAX, f64::min),
        xs.iter().cloned().fold(f64::MIN, f64::max),
    );
    let (y0, y1) = (
        ys.iter().cloned().fold(f64::MAX, f64::min),
        ys.iter().cloned().fold(f64::MIN, f64::max),
    );
    loop {
        let p = Point2::new(rng.random_range(x0..x1), rng.random_range(y0..y1));
        let Some(cell) = grid.world_to_cell(&p) else {
            continue;
        };
        if grid.state(cell) == CellState::Free && field.at_cell(cell).unwrap() as f64 > clearance_m
        {
            return pose2(p.x, p.y, rng.random_range(-PI..PI));
        }
    }
}

fn assert_same_candidates(a: &BnbResult, b: &BnbResult) {
    assert_eq!(
        a.candidates.len(),
        b.candidates.len(),
        "{:#?}\n{:#?}",
        a.candidates,
        b.candidates
    );
    for (x, y) in a.candidates.iter().zip(&b.candidates) {
        assert_eq!(x.heading_index, y.heading_index);
        assert_eq!(x.cell, y.cell);
        assert!(
            (x.score - y.score).abs() < 1e-12,
            "{} vs {}",
            x.score,
            y.score
        );
        let (dt, dr) = pose_error(&x.map_from_laser, &y.map_from_laser);
        assert!(dt < 1e-12 && dr < 1e-12);
    }
}

/// Recomputes a candidate's score from its map-frame pose through the map's own cell maths.
fn rescore(matcher: &BnbMatcher, grid: &OccupancyGrid, scan: &Scan, pose: &Pose2) -> f64 {
    let points = matcher.scan_points(scan);
    let sum: f64 = points
        .iter()
        .map(|p| {
            let (x, y) = grid.world_to_grid_coords(&(pose * p));
            matcher.likelihood(x.floor() as i64, y.floor() as i64)
        })
        .sum();
    sum / points.len() as f64
}

#[test]
fn simulated_scans_are_found_within_one_cell_and_one_step() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for map_from_grid in [pose2(0.0, 0.0, 0.0), pose2(-3.2, 1.7, 0.4)] {
        let grid = room(0.05, map_from_grid);
        let matcher = BnbMatcher::new(&grid, &BnbConfig::default()).unwrap();
        for _ in 0..4 {
            let truth = random_free_pose(&grid, 0.4, &mut rng);
            let scan = simulate(&grid, &truth, 360, 0.01, &mut rng);
            let result = matcher.search(&scan, None);
            assert_eq!(result.status, BnbStatus::Found);
            let best = result.best().unwrap();
            // Within one cell and one heading step of the discretised truth (the truth's cell and
            // its nearest heading index): the truth lies between grid poses and noise may tip the
            // best to a neighbour.
            let n = result.stats.headings as i64;
            let grid_heading = (map_from_grid.inverse() * truth).rotation.angle();
            let true_k = (grid_heading / result.angular_step_rad).round() as i64;
            let dk = (best.heading_index as i64 - true_k).rem_euclid(n);
            let true_cell = grid
                .world_to_cell(&Point2::from(truth.translation.vector))
                .unwrap();
            let (dt, dr) = pose_error(&best.map_from_laser, &truth);
            assert!(
                dk.min(n - dk) <= 1
                    && best.cell.col.abs_diff(true_cell.col) <= 1
                    && best.cell.row.abs_diff(true_cell.row) <= 1,
                "truth {truth}, found {} (score {}): {dt} m, {dr} rad, step {}",
                best.map_from_laser,
                best.score,
                result.angular_step_rad
            );
            // The reported score is the mean likelihood at the reported pose, recomputed through
            // the map's own cell maths (the pose means: laser origin at the centre of its cell).
            let again = rescore(&matcher, &grid, &scan, &best.map_from_laser);
            assert!(
                (again - best.score).abs() < 1e-9,
                "{again} vs {}",
                best.score
            );
            // score_pose (the fast path's seed) agrees with both.
            let seeded = matcher.score_pose(&matcher.scan_points(&scan), &best.map_from_laser);
            assert!(
                (seeded - best.score).abs() < 1e-9,
                "{seeded} vs {}",
                best.score
            );
            // Candidates are mutually distinct and sorted.
            for (i, a) in result.candidates.iter().enumerate() {
                assert!(a.score >= result.score_threshold);
                for b in &result.candidates[i + 1..] {
                    assert!(a.score >= b.score);
                    let (t, r) = pose_error(&a.map_from_laser, &b.map_from_laser);
                    assert!(t >= 0.5 - 1e-9 || r >= 10f64.to_radians() - 1e-9, "{t} {r}");
                }
            }
        }
    }
}

#[test]
fn branch_and_bound_equals_brute_force_on_a_small_map() {
    // A coarse map and a fixed 3-degree step keep the brute force affordable.
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let grid = room(0.1, pose2(1.0, -2.0, -0.7));
    let mut checked_runner_up = false;
    let cases = [
        (5, None, 0.8),
        (4, Some(1.7), 0.0),
        (3, None, 0.0),
        (1, Some(0.9), 0.5),
    ];
    for (depth, window, relative) in cases {
        let config = BnbConfig {
            min_relative_score: relative,
            angular_step_rad: Some(3f64.to_radians()),
            branch_and_bound_depth: depth,
            linear_window_m: window,
            min_score: 0.3,
            max_candidates_returned: 5,
            ..BnbConfig::default()
        };
        let matcher = BnbMatcher::new(&grid, &config).unwrap();
        for _ in 0..2 {
            let truth = random_free_pose(&grid, 0.4, &mut rng);
            let scan = simulate(&grid, &truth, 240, 0.02, &mut rng);
            let bnb = matcher.search(&scan, None);
            let brute = matcher.exhaustive_search(&scan, None);
            assert_eq!(brute.status, BnbStatus::Found);
            // Not only the best: the whole list of distinct runner-ups is the brute force's.
            assert_same_candidates(&bnb, &brute);
            checked_runner_up |= bnb.candidates.len() >= 2;
            assert!(
                bnb.stats.leaves_scored < brute.stats.leaves_scored,
                "{:?} vs {:?}",
                bnb.stats,
                brute.stats
            );
        }
    }
    assert!(checked_runner_up);
}

#[test]
fn initial_bound_above_the_best_finds_nothing_and_below_changes_nothing() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let grid = room(0.05, pose2(0.0, 0.0, 0.0));
    let matcher = BnbMatcher::new(&grid, &BnbConfig::default()).unwrap();
    let truth = random_free_pose(&grid, 0.4, &mut rng);
    let scan = simulate(&grid, &truth, 360, 0.01, &mut rng);
    let free = matcher.search(&scan, None);
    let best = free.best().unwrap().clone();

    let above = matcher.search(&scan, Some(best.score + 1e-3));
    assert!(above.candidates.is_empty());
    assert_eq!(above.status, BnbStatus::NothingAboveThreshold);
    assert!(above.stats.leaves_scored < free.stats.leaves_scored);

    let below = matcher.search(&scan, Some(best.score - 0.05));
    assert_eq!(below.best(), Some(&best));
    assert!(below
        .candidates
        .iter()
        .all(|c| c.score >= best.score - 0.05));
    // A bound below min_score is no bound at all.
    let low = matcher.search(&scan, Some(0.0));
    assert_same_candidates(&low, &free);
}

#[test]
fn results_are_deterministic_and_independent_of_the_thread_count() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let grid = room(0.05, pose2(0.3, 0.2, 1.0));
    let config = BnbConfig {
        min_score: 0.4,
        ..BnbConfig::default()
    };
    let matcher = BnbMatcher::new(&grid, &config).unwrap();
    for _ in 0..2 {
        let truth = random_free_pose(&grid, 0.4, &mut rng);
        let scan = simulate(&grid, &truth, 360, 0.02, &mut rng);
        let default_pool = matcher.search(&scan, None);
        assert!(
            default_pool.candidates.len() >= 2,
            "{:?}",
            default_pool.candidates
        );
        assert_same_candidates(&default_pool, &matcher.search(&scan, None));
        let single = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let one = single.install(|| matcher.search(&scan, None));
        let again = single.install(|| matcher.search(&scan, None));
        assert_same_candidates(&one, &default_pool);
        // With one thread even the work counters repeat.
        assert_eq!(one.stats, again.stats);
    }
}

#[test]
fn scans_without_enough_points_return_nothing() {
    let grid = room(0.1, pose2(0.0, 0.0, 0.0));
    let matcher = BnbMatcher::new(&grid, &BnbConfig::default()).unwrap();
    let scan = Scan {
        stamp_s: 0.0,
        angle_min_rad: 0.0,
        angle_increment_rad: 0.1,
        range_min_m: 0.1,
        range_max_m: 10.0,
        ranges_m: vec![f32::NAN; 50],
    };
    let result = matcher.search(&scan, None);
    assert_eq!(result.status, BnbStatus::TooFewPoints);
    assert!(result.candidates.is_empty());
}

// ---------------------------------------------------------------------------------------------
// The intel case
// ---------------------------------------------------------------------------------------------

fn read_intel_map(dir: &Path) -> OccupancyGrid {
    cifloc::io::map_server::read_map(&dir.join("map.yaml"))
        .unwrap()
        .grid
}

fn read_flaser_scans(path: &Path) -> Vec<Scan> {
    cifloc::io::carmen::open_laser_scans(path)
        .unwrap()
        .map(|r| r.unwrap().scan)
        .collect()
}

/// (query index, reference laser pose) of the localizable queries.
fn read_localizable(path: &Path) -> Vec<(usize, Pose2)> {
    cifloc::eval::read_reference_csv(path)
        .unwrap()
        .into_iter()
        .filter(|r| r.localizable)
        .map(|r| (r.index, r.map_from_laser))
        .collect()
}

struct IntelRun {
    correct: usize,
    total: usize,
    times: Vec<Duration>,
    lookups: u64,
}

fn run_intel(every: usize, tune: bool) -> IntelRun {
    let dir = crate::common::shared_data().join("cases/intel");
    let dir = dir.as_path();
    let grid = read_intel_map(dir);
    let mut config = BnbConfig::default();
    if tune {
        // Tuning knobs for the ignored test only, e.g. `BNB_SIGMA=0.1 BNB_EVERY=3`.
        let env = |k: &str| std::env::var(k).ok().map(|v| v.parse::<f64>().unwrap());
        if let Some(v) = env("BNB_MIN_SCORE") {
            config.min_score = v;
        }
        if let Some(v) = env("BNB_RELATIVE") {
            config.min_relative_score = v;
        }
        if let Some(v) = env("BNB_SIGMA") {
            config.blur_sigma_m = v;
        }
        if let Some(v) = env("BNB_UNKNOWN") {
            config.unknown_probability = v;
        }
        if let Some(v) = env("BNB_SUBSAMPLE") {
            config.point_subsample_m = v;
        }
        if let Some(v) = env("BNB_DEPTH") {
            config.branch_and_bound_depth = v as u32;
        }
    }
    let matcher = BnbMatcher::new(&grid, &config).unwrap();
    eprintln!(
        "intel: {} x {} cells, grids {:.1} MB",
        grid.width(),
        grid.height(),
        matcher.memory_bytes() as f64 / 1e6
    );
    let scans = read_flaser_scans(&dir.join("queries.clf"));
    let queries = read_localizable(&dir.join("gt.csv"));
    let mut run = IntelRun {
        correct: 0,
        total: 0,
        times: Vec::new(),
        lookups: 0,
    };
    for &(index, truth) in queries.iter().step_by(every) {
        let result = matcher.search(&scans[index], None);
        run.total += 1;
        run.times.push(result.elapsed);
        let points = result.stats.points_used as u64;
        run.lookups += (result.stats.coarse_nodes + 4 * result.stats.nodes_expanded) * points;
        let (dt, dr) = result.best().map_or((f64::INFINITY, f64::INFINITY), |b| {
            pose_error(&b.map_from_laser, &truth)
        });
        let near = |p: &Pose2| {
            let (dt, dr) = pose_error(p, &truth);
            dt <= 0.3 && dr <= 3f64.to_radians()
        };
        let ok = near(
            &result
                .best()
                .map_or(Pose2::identity(), |b| b.map_from_laser),
        );
        let rank = result
            .candidates
            .iter()
            .position(|c| near(&c.map_from_laser));
        run.correct += ok as usize;
        eprintln!(
            "query {index:3}: {} {:.3} m {:5.2} deg, truth at rank {rank:?}, score {:.3} runner-up {:.3}, {} cands, {:?}, {:?}",
            if ok { "ok " } else { "BAD" },
            dt,
            dr.to_degrees(),
            result.best().map_or(0.0, |b| b.score),
            result.candidates.get(1).map_or(0.0, |b| b.score),
            result.candidates.len(),
            result.elapsed,
            result.stats,
        );
    }
    let mut sorted = run.times.clone();
    sorted.sort();
    let at = |q: f64| sorted[((sorted.len() - 1) as f64 * q).round() as usize];
    eprintln!(
        "intel: {}/{} within 0.3 m / 3 deg; {:.0} M grid lookups per query; time median {:?}, p95 {:?}, max {:?}",
        run.correct,
        run.total,
        run.lookups as f64 / run.total as f64 / 1e6,
        at(0.5),
        at(0.95),
        at(1.0)
    );
    run
}

#[test]
fn intel_every_tenth_localizable_query() {
    // Measured with the defaults: 29/30 within 0.3 m / 3 deg (every 3rd localizable query: 89/98),
    // 15 s for the 30 queries on one thread in the dev profile. The miss (query 381) is a 50-point
    // short-range scan whose truth is not among the 8 candidates.
    let run = run_intel(10, false);
    assert!(run.total >= 25);
    let rate = run.correct as f64 / run.total as f64;
    assert!(rate >= 0.8, "{}/{}", run.correct, run.total);
}

/// All localizable queries, for timing: `cargo test --release --test integration -- bnb:: --ignored --nocapture`
/// (with `RAYON_NUM_THREADS=1` for one core; `BNB_*` variables override the configuration).
#[test]
#[ignore]
fn intel_all_localizable_queries() {
    let every = std::env::var("BNB_EVERY").map_or(1, |v| v.parse().unwrap());
    let run = run_intel(every, true);
    assert!(run.correct as f64 >= 0.7 * run.total as f64);
}
