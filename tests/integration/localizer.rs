//! The layered localizer end to end: a symmetric corridor must not be answered, and real queries
//! of the Intel case must stay right.

use crate::common::shared_data;
use cifloc::eval::{
    classify, read_reference_csv, Outcome, CORRECT_ROTATION_RAD, CORRECT_TRANSLATION_M,
};
use cifloc::geometry::pose2;
use cifloc::io::{carmen, map_server};
use cifloc::localizer::{LayeringConfig, Localization, LocalizerConfig, LostAt, MapIndex, Method};
use cifloc::map::{Cell, OccupancyGrid, FREE, OCCUPIED, UNKNOWN};
use cifloc::verify::Status;
use cifloc::Scan;

/// A 40 m x 2 m corridor with featureless walls: every position along it explains a scan equally.
fn corridor() -> OccupancyGrid {
    let res = 0.05;
    let (w, h) = (840, 60);
    let mut grid = OccupancyGrid::filled(w, h, res, pose2(-1.0, -0.5, 0.0), UNKNOWN).unwrap();
    for row in 0..h {
        for col in 0..w {
            let p = grid.cell_center(Cell { col, row });
            let cell = Cell { col, row };
            if p.x < 0.0 || p.x > 40.0 {
                continue;
            }
            if p.y.abs() < 0.03 || (p.y - 2.0).abs() < 0.03 {
                grid.set(cell, OCCUPIED);
            } else if p.y > 0.0 && p.y < 2.0 {
                grid.set(cell, FREE);
            }
        }
    }
    grid
}

/// 180 beams over 180 degrees looking along the corridor from (x, 1), heading 0: ranges to the walls,
/// no return where a beam runs out past 30 m.
fn corridor_scan(x: f64) -> Scan {
    let n = 180;
    let inc = std::f64::consts::PI / (n - 1) as f64;
    let ranges = (0..n)
        .map(|i| {
            let a = -std::f64::consts::FRAC_PI_2 + i as f64 * inc;
            let t = if a.sin().abs() < 1e-9 {
                f64::INFINITY
            } else {
                1.0 / a.sin().abs()
            };
            let end_x = x + t * a.cos();
            if t > 30.0 || !(0.0..=40.0).contains(&end_x) {
                f32::INFINITY
            } else {
                t as f32
            }
        })
        .collect();
    Scan {
        stamp_s: 0.0,
        angle_min_rad: -std::f64::consts::FRAC_PI_2,
        angle_increment_rad: inc,
        range_min_m: 0.1,
        range_max_m: 30.0,
        ranges_m: ranges,
    }
}

#[test]
fn a_featureless_corridor_is_ambiguous_not_localized() {
    let index = MapIndex::build(&corridor(), &LocalizerConfig::default()).unwrap();
    let scan = corridor_scan(20.0);
    for method in [Method::Auto, Method::Bnb] {
        let answer = index.localize(&scan, method);
        assert_ne!(answer.status, Status::Localized, "{method:?}: {answer:?}");
        // It is not "nothing fits": the scan fits, just in many places.
        assert_eq!(answer.status, Status::Ambiguous, "{method:?}: {answer:?}");
        assert!(answer.score > 0.8, "{answer:?}");
    }
    // A scan of NaNs has no answer at all.
    let blind = Scan {
        ranges_m: vec![f32::NAN; 180],
        ..scan
    };
    let answer = index.localize(&blind, Method::Auto);
    assert_eq!(answer.status, Status::NotFound);
    assert!(answer.map_from_laser.is_none());
}

/// A case of `../shared/data/cases`: its folder, its map and its query scans (by query index).
fn case_map_and_scans(name: &str) -> (std::path::PathBuf, OccupancyGrid, Vec<Scan>) {
    let dir = shared_data().join("cases").join(name);
    let grid = map_server::read_map(&dir.join("map.yaml")).unwrap().grid;
    let scans = carmen::open_laser_scans(&dir.join("queries.clf"))
        .unwrap()
        .map(|r| r.unwrap().scan)
        .collect();
    (dir, grid, scans)
}

/// Every 10th localizable query of the Intel case (a foreign map in a moved frame). Measured
/// 2026-12-12 with the defaults: 29 of 30 correct, none wrong. The floors sit below that.
#[test]
fn intel_case_queries_stay_right() {
    let (dir, grid, scans) = case_map_and_scans("intel");
    let references: Vec<_> = read_reference_csv(&dir.join("gt.csv"))
        .unwrap()
        .into_iter()
        .filter(|r| r.localizable)
        .step_by(10)
        .collect();
    let index = MapIndex::build(&grid, &LocalizerConfig::default()).unwrap();
    let (mut correct, mut wrong) = (0, 0);
    for r in &references {
        let answer = index.localize(&scans[r.index], Method::Auto);
        let localized = (answer.status == Status::Localized)
            .then_some(())
            .and(answer.map_from_laser);
        match classify(localized.as_ref(), &r.map_from_laser).0 {
            Outcome::Correct => correct += 1,
            Outcome::Wrong => wrong += 1,
            Outcome::Abstained => {}
        }
    }
    eprintln!(
        "intel case, every 10th localizable query: {correct} correct, {wrong} wrong of {}",
        references.len()
    );
    assert_eq!(references.len(), 30);
    assert!(correct >= 26, "{correct} of 30 correct");
    assert!(wrong <= 1, "{wrong} wrong");
}

/// The diagnosis names the stage that lost a real query's right answer. ACES case, measured
/// 2026-12-18 (`auto`): query 97's truth refined by ICP scores 0.74 while its 180-degree twin 33 m
/// away scores 0.82 (verification); query 82's truth and a 180-degree twin 25 m away tie (0.817
/// and 0.822 since ICP stops once its cost stalls, 0.833 and 0.822 before): the truth's hypothesis
/// was refined but ends just below the twin (refined away; it was the decision when the truth led
/// by 0.01), and either way the answer is `ambiguous`; query 83's best is right (0.83) but a
/// runner-up 29 m away comes within 0.07 (decision); query 0 is answered right (no diagnosis). Query 204's truth would win (0.67 against
/// 0.45) but its hypothesis ranks 16th by support: refining the first 12 by support alone loses it
/// (ranked out), while the default promotes it by its unrefined fit and answers it right.
#[test]
fn the_diagnosis_names_the_stage_that_lost_the_answer() {
    let (dir, grid, scans) = case_map_and_scans("aces");
    let references = read_reference_csv(&dir.join("gt.csv")).unwrap();
    let tolerance = (CORRECT_TRANSLATION_M, CORRECT_ROTATION_RAD);
    let diagnose = |index: &MapIndex, query: usize| {
        let r = references.iter().find(|r| r.index == query).unwrap();
        let answer = index.localize(&scans[query], Method::Auto);
        index.diagnose(
            &scans[query],
            &r.map_from_laser,
            &answer,
            Method::Auto,
            tolerance,
        )
    };
    let index = MapIndex::build(&grid, &LocalizerConfig::default()).unwrap();
    let d97 = diagnose(&index, 97).expect("query 97 is not answered right");
    assert_eq!(d97.lost_at, LostAt::Verification, "{d97:?}");
    assert_eq!(
        diagnose(&index, 82).map(|d| d.lost_at),
        Some(LostAt::RefinedAway)
    );
    assert_eq!(
        diagnose(&index, 83).map(|d| d.lost_at),
        Some(LostAt::Decision)
    );
    assert_eq!(diagnose(&index, 0), None);
    assert_eq!(diagnose(&index, 204), None);
    let by_support = LayeringConfig {
        max_cif_hypotheses: 12,
        promoted_cif_hypotheses: 0,
        ..LayeringConfig::default()
    };
    let index = index.with_layering(by_support).unwrap();
    let d204 = diagnose(&index, 204).expect("query 204 is answered right by support alone");
    assert_eq!(d204.lost_at, LostAt::RankedOut, "{d204:?}");
    assert!(d204.truth_rank.is_some_and(|r| r >= 12), "{d204:?}");
}

/// A place that explains a scan's walls but not its corners is not answered. Intel case query 387
/// (11 keypoints): neither path proposes the truth, and a place 15 m away scores 0.63 with a
/// margin of 0.36 but puts only 4 of the scan's keypoints on map keypoints (measured 2026-12-18).
/// With the check off it is a confident wrong answer.
#[test]
fn a_best_pose_whose_keypoints_miss_the_maps_is_not_localized() {
    let (dir, grid, scans) = case_map_and_scans("intel");
    let truth = read_reference_csv(&dir.join("gt.csv"))
        .unwrap()
        .into_iter()
        .find(|r| r.index == 387)
        .unwrap()
        .map_from_laser;
    let index = MapIndex::build(&grid, &LocalizerConfig::default()).unwrap();
    let checked = index.localize(&scans[387], Method::Auto);
    assert_ne!(checked.status, Status::Localized, "{checked:?}");
    let share = checked.stats.keypoint_agreement.unwrap();
    assert!(share < 0.5, "{share}");
    assert!(checked.stats.headings_allowed > 0.0 && checked.stats.headings_allowed < 1.0);
    let unchecked = index
        .with_layering(LayeringConfig {
            min_keypoint_agreement: 0.0,
            ..LayeringConfig::default()
        })
        .unwrap()
        .localize(&scans[387], Method::Auto);
    assert_eq!(unchecked.status, Status::Localized, "{unchecked:?}");
    let pose = unchecked.map_from_laser.unwrap();
    assert_eq!(classify(Some(&pose), &truth).0, Outcome::Wrong);
}

/// The fallback searches the headings the scan's prior allows first, and stops there only when the
/// answer is `ambiguous`. Intel case, measured 2026-12-25: query 19 is ambiguous at the allowed
/// headings (29 % of them); query 80, a scan of a place the map lacks, has its runner-up at a
/// heading the prior rules out (at the allowed headings alone it was `localized` 12 m off);
/// query 286, a cluttered corner, has its true heading ruled out. Every answer is the one of the
/// search over every heading.
#[test]
fn the_fallback_stops_at_the_prior_only_for_an_ambiguous_answer() {
    let (dir, grid, scans) = case_map_and_scans("intel");
    let references = read_reference_csv(&dir.join("gt.csv")).unwrap();
    let truth = |index: usize| references.iter().find(|r| r.index == index).unwrap();
    let index = MapIndex::build(&grid, &LocalizerConfig::default()).unwrap();
    let queries = [19, 80, 286];
    let with_prior: Vec<Localization> = queries
        .iter()
        .map(|&q| index.localize(&scans[q], Method::Auto))
        .collect();
    let every_heading = index
        .with_layering(LayeringConfig {
            fallback_heading_prior: false,
            ..LayeringConfig::default()
        })
        .unwrap();
    for (&q, answer) in queries.iter().zip(&with_prior) {
        let full = every_heading.localize(&scans[q], Method::Auto);
        assert_eq!(answer.status, full.status, "query {q}");
        assert_eq!(answer.map_from_laser, full.map_from_laser, "query {q}");
        assert!(answer.stats.fallback_ran, "query {q}");
        assert!(!full.stats.fallback_completed);
        assert!((full.stats.fallback_headings - 1.0).abs() < 1e-9);
    }
    let [ambiguous, unmapped, cluttered] = &with_prior[..] else {
        unreachable!()
    };
    assert_eq!(ambiguous.status, Status::Ambiguous);
    assert!(!ambiguous.stats.fallback_completed);
    assert!(ambiguous.stats.fallback_headings > 0.0 && ambiguous.stats.fallback_headings < 0.5);
    assert_ne!(unmapped.status, Status::Localized, "{unmapped:?}");
    assert!(unmapped.stats.fallback_completed);
    assert!((cluttered.stats.fallback_headings - 1.0).abs() < 1e-9);
    let localized = (cluttered.status == Status::Localized)
        .then_some(())
        .and(cluttered.map_from_laser);
    let outcome = classify(localized.as_ref(), &truth(286).map_from_laser).0;
    assert_eq!(outcome, Outcome::Correct, "{cluttered:?}");
}

/// The same scans from a ROS 2 bag and from a CARMEN log get the same answers: the CARMEN reader
/// rounds beam angles to float32 as a LaserScan carries them, so the scans are the same.
#[test]
fn a_bag_and_a_log_of_the_same_scans_give_the_same_answers() {
    let dir = shared_data().join("cases/intel");
    let grid = map_server::read_map(&dir.join("map.yaml")).unwrap().grid;
    let index = MapIndex::build(&grid, &LocalizerConfig::default()).unwrap();
    let read = |path: std::path::PathBuf| -> Vec<Scan> {
        cifloc::io::open_scans(&path, None)
            .unwrap()
            .step_by(23)
            .map(|r| r.unwrap().scan)
            .collect()
    };
    let from_bag = read(dir.join("queries_ros2"));
    let from_log = read(dir.join("queries.clf"));
    assert_eq!(from_bag.len(), 20);
    for (b, l) in from_bag.iter().zip(&from_log) {
        let (a, c) = (
            index.localize(b, Method::Auto),
            index.localize(l, Method::Auto),
        );
        assert_eq!(a.status, c.status);
        assert_eq!(b.ranges_m, l.ranges_m);
        assert_eq!(
            (b.angle_min_rad, b.angle_increment_rad),
            (l.angle_min_rad, l.angle_increment_rad)
        );
        assert_eq!(a.map_from_laser, c.map_from_laser);
        assert_eq!(a.score, c.score);
    }
}
