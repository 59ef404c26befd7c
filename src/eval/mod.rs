//! The protocol of `../shared/EVAL.md`: ground truth, outcomes and the summary figures.
//!
//! A localizable query is **correct** when the status is `localized` and the pose is within 0.30 m and
//! 3.0 degrees of the reference, **wrong** when `localized` but farther, **abstained** otherwise.
//!
//! [`cases`] builds the inputs (a corrected log, a case directory, a user's files), [`run`] runs the
//! methods over them and scores every answer, [`report`] writes what a reader and other tools read.

pub mod cases;
pub mod figures;
pub mod ground_truth;
pub mod machine;
pub mod mcl_compare;
pub mod report;
pub mod run;
pub mod simulate;
pub mod svg;

pub use ground_truth::read_reference_csv;

use crate::geometry::{heading, pose_error, Pose2};
use crate::localizer::Localization;
use serde::Serialize;

/// One reference pose.
#[derive(Debug, Clone, PartialEq)]
pub struct Reference {
    /// The query's index (0-based among the laser scans of the query file).
    pub index: usize,
    /// The reference `map_from_laser`.
    pub map_from_laser: Pose2,
    /// Whether the query counts (EVAL.md's localizable rule); `true` when the file does not say.
    pub localizable: bool,
}

/// One line of the EVAL.md output contract (`index`, `stamp`, `status`, `x`, `y`, `theta`, `score`,
/// `time_ms`), plus the localizer's diagnostics.
pub fn output_line(index: usize, stamp_s: f64, a: &Localization) -> serde_json::Value {
    let pose = a.map_from_laser;
    serde_json::json!({
        "index": index,
        "stamp": stamp_s,
        "status": a.status.as_str(),
        "x": pose.map(|p| p.translation.x),
        "y": pose.map(|p| p.translation.y),
        "theta": pose.map(|p| heading(&p)),
        "score": a.score,
        "time_ms": a.stats.total_ms,
        "method": a.method.map(|m| m.as_str()),
        "margin": a.margin,
        "runner_up": a.runner_up.map(|r| serde_json::json!({
            "x": r.map_from_laser.translation.x,
            "y": r.map_from_laser.translation.y,
            "theta": heading(&r.map_from_laser),
            "score": r.score,
            "method": r.method.as_str(),
        })),
        "best_candidate": a.best_candidate.map(|p| [p.translation.x, p.translation.y, heading(&p)]),
        "hit_fraction": a.hit_fraction,
        "through_wall_fraction": a.through_wall_fraction,
        "paths_agree": a.paths_agree,
        "covariance": a.covariance.map(|c| [c[(0, 0)], c[(0, 1)], c[(0, 2)], c[(1, 1)], c[(1, 2)], c[(2, 2)]]),
        "stats": a.stats,
    })
}

/// Translation tolerance of a correct answer [m].
pub const CORRECT_TRANSLATION_M: f64 = 0.30;
/// Rotation tolerance of a correct answer [rad] (3 degrees).
pub const CORRECT_ROTATION_RAD: f64 = 3.0 * std::f64::consts::PI / 180.0;

/// The outcome of one scored query.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Localized within tolerance.
    Correct,
    /// Localized, but outside tolerance.
    Wrong,
    /// Any other status, or no answer.
    Abstained,
}

/// Scores one answer against its reference; returns the outcome and, for a localized answer, the
/// translation [m] and rotation [rad] errors.
pub fn classify(
    localized_pose: Option<&Pose2>,
    reference: &Pose2,
) -> (Outcome, Option<(f64, f64)>) {
    match localized_pose {
        None => (Outcome::Abstained, None),
        Some(pose) => {
            let (dt, dr) = pose_error(pose, reference);
            let outcome = if dt <= CORRECT_TRANSLATION_M && dr <= CORRECT_ROTATION_RAD {
                Outcome::Correct
            } else {
                Outcome::Wrong
            };
            (outcome, Some((dt, dr)))
        }
    }
}

/// One scored query: what the summary needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scored {
    /// The outcome.
    pub outcome: Outcome,
    /// Errors of a localized answer [m, rad].
    pub errors: Option<(f64, f64)>,
    /// Time to answer [ms].
    pub time_ms: f64,
}

/// The figures EVAL.md asks for, per building and in total.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// Localizable queries scored.
    pub n: usize,
    /// Correct share [%].
    pub correct_pct: f64,
    /// Wrong share [%].
    pub wrong_pct: f64,
    /// Abstained share [%].
    pub abstained_pct: f64,
    /// correct / (correct + wrong); `None` without any localized answer.
    pub precision: Option<f64>,
    /// Median translation error of the correct answers [m].
    pub median_translation_m: Option<f64>,
    /// 95th percentile translation error of the correct answers [m].
    pub p95_translation_m: Option<f64>,
    /// Median rotation error of the correct answers [deg].
    pub median_rotation_deg: Option<f64>,
    /// 95th percentile rotation error of the correct answers [deg].
    pub p95_rotation_deg: Option<f64>,
    /// Median time per query [ms].
    pub median_time_ms: Option<f64>,
    /// 95th percentile time per query [ms].
    pub p95_time_ms: Option<f64>,
}

/// The `q`-quantile (0..=1) of `values` by the nearest-rank method; `None` when empty.
pub fn quantile(values: &[f64], q: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    Some(sorted[rank - 1])
}

/// Summarises scored queries.
pub fn summarize(scored: &[Scored]) -> Summary {
    let n = scored.len();
    let count = |o: Outcome| scored.iter().filter(|s| s.outcome == o).count();
    let (correct, wrong, abstained) = (
        count(Outcome::Correct),
        count(Outcome::Wrong),
        count(Outcome::Abstained),
    );
    let pct = |k: usize| {
        if n == 0 {
            0.0
        } else {
            100.0 * k as f64 / n as f64
        }
    };
    let correct_errors: Vec<(f64, f64)> = scored
        .iter()
        .filter(|s| s.outcome == Outcome::Correct)
        .filter_map(|s| s.errors)
        .collect();
    let translations: Vec<f64> = correct_errors.iter().map(|e| e.0).collect();
    let rotations: Vec<f64> = correct_errors.iter().map(|e| e.1.to_degrees()).collect();
    let times: Vec<f64> = scored.iter().map(|s| s.time_ms).collect();
    Summary {
        n,
        correct_pct: pct(correct),
        wrong_pct: pct(wrong),
        abstained_pct: pct(abstained),
        precision: (correct + wrong > 0).then(|| correct as f64 / (correct + wrong) as f64),
        median_translation_m: quantile(&translations, 0.5),
        p95_translation_m: quantile(&translations, 0.95),
        median_rotation_deg: quantile(&rotations, 0.5),
        p95_rotation_deg: quantile(&rotations, 0.95),
        median_time_ms: quantile(&times, 0.5),
        p95_time_ms: quantile(&times, 0.95),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose2;
    use std::f64::consts::PI;

    #[test]
    fn tolerances_and_angle_wrap_around() {
        let truth = pose2(1.0, 2.0, PI - 0.01);
        // Across +-pi: 0.02 rad apart, correct.
        let (o, e) = classify(Some(&pose2(1.0, 2.0, -PI + 0.01)), &truth);
        assert_eq!(o, Outcome::Correct);
        assert!((e.unwrap().1 - 0.02).abs() < 1e-9);
        // Just outside 0.30 m.
        assert_eq!(
            classify(Some(&pose2(1.301, 2.0, PI - 0.01)), &truth).0,
            Outcome::Wrong
        );
        assert_eq!(
            classify(Some(&pose2(1.299, 2.0, PI - 0.01)), &truth).0,
            Outcome::Correct
        );
        // Just outside 3 degrees.
        let off = (3.01f64).to_radians();
        assert_eq!(
            classify(Some(&pose2(1.0, 2.0, PI - 0.01 - off)), &truth).0,
            Outcome::Wrong
        );
        assert_eq!(classify(None, &truth).0, Outcome::Abstained);
    }

    #[test]
    fn summary_of_known_outcomes() {
        let s = |outcome, errors, time_ms| Scored {
            outcome,
            errors,
            time_ms,
        };
        let scored = [
            s(Outcome::Correct, Some((0.1, 0.01)), 10.0),
            s(Outcome::Correct, Some((0.2, 0.02)), 20.0),
            s(Outcome::Wrong, Some((5.0, 1.0)), 30.0),
            s(Outcome::Abstained, None, 40.0),
        ];
        let summary = summarize(&scored);
        assert_eq!(summary.n, 4);
        assert_eq!(
            (
                summary.correct_pct,
                summary.wrong_pct,
                summary.abstained_pct
            ),
            (50.0, 25.0, 25.0)
        );
        assert!((summary.precision.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(summary.median_translation_m, Some(0.1));
        assert_eq!(summary.median_time_ms, Some(20.0));
        assert_eq!(summary.p95_time_ms, Some(40.0));
        assert_eq!(summarize(&[]).precision, None);
    }
}

/// EVAL.md's localizable rule: at least 60 valid beams, and at least 60 % of the valid endpoints,
/// placed at the reference pose, within 0.10 m of an occupied cell. Returns (localizable, overlap share).
pub fn localizable(
    scan: &crate::scan::Scan,
    map_from_laser: &Pose2,
    distances: &crate::map::DistanceField,
) -> (bool, f64) {
    let endpoints = scan.endpoints();
    if endpoints.is_empty() {
        return (false, 0.0);
    }
    let near = endpoints
        .iter()
        .filter(|(_, p)| {
            distances
                .at_point(&(map_from_laser * p))
                .is_some_and(|d| d <= 0.10)
        })
        .count();
    let overlap = near as f64 / endpoints.len() as f64;
    (endpoints.len() >= 60 && overlap >= 0.6, overlap)
}

#[cfg(test)]
mod localizable_tests {
    use super::*;
    use crate::geometry::pose2;
    use crate::map::{Cell, OccupancyGrid, FREE, OCCUPIED};
    use crate::scan::Scan;

    #[test]
    fn overlap_decides_what_counts() {
        // A wall along x = 2 m (one column of cells), free elsewhere.
        let mut grid = OccupancyGrid::filled(100, 100, 0.05, pose2(0.0, -2.5, 0.0), FREE).unwrap();
        for row in 0..100 {
            grid.set(Cell { col: 40, row }, OCCUPIED);
        }
        let field = grid.distance_field();
        // 100 beams fanned over +-20 degrees, each ending exactly on the wall seen from the origin.
        let n = 100;
        let inc = 40f64.to_radians() / (n - 1) as f64;
        let ranges: Vec<f32> = (0..n)
            .map(|i| (2.025 / (-20f64.to_radians() + i as f64 * inc).cos()) as f32)
            .collect();
        let scan = Scan {
            stamp_s: 0.0,
            angle_min_rad: -20f64.to_radians(),
            angle_increment_rad: inc,
            range_min_m: 0.1,
            range_max_m: 30.0,
            ranges_m: ranges.clone(),
        };
        let (ok, overlap) = localizable(&scan, &pose2(0.0, 0.0, 0.0), &field);
        assert!(ok && overlap > 0.99, "{overlap}");
        // Half a metre back, every endpoint floats 0.5 m before the wall.
        let (ok, overlap) = localizable(&scan, &pose2(-0.5, 0.0, 0.0), &field);
        assert!(!ok && overlap < 0.01);
        // 40 of the beams invalid: overlap still full, but fewer than 60 valid beams.
        let mut sparse = scan.clone();
        for r in sparse.ranges_m.iter_mut().take(45) {
            *r = f32::NAN;
        }
        let (ok, overlap) = localizable(&sparse, &pose2(0.0, 0.0, 0.0), &field);
        assert!(!ok && overlap > 0.99);
    }
}
