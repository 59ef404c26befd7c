//! EVAL.md "Comparing with MCL": the one-scan localizer and Monte Carlo Localization on the same
//! queries, in one run.
//!
//! - **Single scan**: per localizable query, a fresh filter (particles uniform over the free space)
//!   updated once on that scan with zero motion, scored with [`classify`] like any answer (`localized`
//!   only when the particles have converged). One update is what AMCL does at start: it updates on the
//!   first scan, then waits for the robot to move (`update_min_d` / `update_min_a`); more updates
//!   without motion would only sharpen the same weights, as no particle moves. Beside the EVAL.md
//!   outcome, `estimate_correct_pct` says how often the estimate alone (status ignored) was within
//!   tolerance.
//! - **Time to fix**: from `starts` start indices spread over the queries, a fresh uniform filter fed
//!   the queries in order with their odometry ([`ScanRecord::odom_pose`], motion = the change since the
//!   previous query), until the estimate is within 0.30 m / 3.0 degrees of the reference and stays
//!   there for `confirm_scans` scans; `max_scans_per_start` caps a run ("no fix"). The scans and the
//!   filter's own wall time (sum of [`MclUpdate::elapsed_ms`]) up to the first scan of that streak are
//!   the time to fix.
//! - **One-scan localizer**: [`MapIndex::localize`] with [`Method::Auto`] on the same single-scan
//!   queries, one after the other, its own `total_ms` per query.
//!
//! The ratio is MCL's median computation time to fix over the localizer's median time per query.
//! The computation is not the whole cost of MCL: it also needs the robot to drive those scans, so
//! the log time from the start scan to the fix (`log_seconds_to_fix`) is reported beside it.

use crate::eval::{classify, quantile, summarize, Outcome, Reference, Scored, Summary};
use crate::io::ScanRecord;
use crate::localizer::{MapIndex, Method};
use crate::mcl::{Mcl, MclMap, MclStatus};
use crate::verify::Status;
use serde::{Deserialize, Serialize};

/// How much of the comparison to run; the cost is about `starts * max_scans_per_start` filter updates
/// plus two single-scan runs (MCL and the localizer) per chosen query.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CompareConfig {
    /// Start indices of the time-to-fix runs, spread evenly over the queries.
    pub starts: usize,
    /// Scans one run may take before it counts as "no fix".
    pub max_scans_per_start: usize,
    /// Consecutive scans the estimate must stay within tolerance.
    pub confirm_scans: usize,
    /// Single-scan part: every N-th localizable query.
    pub every: usize,
    /// Seed of the filters (each run adds its start or query index, so runs differ but repeat).
    pub seed: u64,
}

impl Default for CompareConfig {
    fn default() -> Self {
        Self {
            starts: 10,
            max_scans_per_start: 300,
            confirm_scans: 5,
            every: 1,
            seed: 0,
        }
    }
}

/// One time-to-fix run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FixRun {
    /// Index of the first query fed.
    pub start: usize,
    /// Scans fed up to and including the first scan of the confirmed streak; `None`: no fix.
    pub scans_to_fix: Option<usize>,
    /// The filter's wall time (computation) over those scans [s].
    pub seconds_to_fix: Option<f64>,
    /// Log time from the start scan to the first scan of the streak [s]: how long the robot drove.
    pub log_seconds_to_fix: Option<f64>,
    /// Scans fed in all (the run stops at the fix or at the cap).
    pub scans_run: usize,
    /// Scans fed until the status first turned `localized`.
    pub scans_to_localized: Option<usize>,
    /// Whether the estimate was within tolerance when the status first turned `localized`.
    pub localized_correct: Option<bool>,
    /// Translation [m] and rotation [deg] error of the estimate after the last scan fed.
    pub final_error: Option<(f64, f64)>,
    /// Median time of the run's filter updates that ran (moved enough) [ms].
    pub median_update_ms: Option<f64>,
}

/// The time-to-fix runs of one building and their summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TimeToFix {
    /// Every run.
    pub runs: Vec<FixRun>,
    /// Share of runs with a fix [%].
    pub fixed_pct: f64,
    /// Median scans to fix over the fixed runs.
    pub median_scans: Option<f64>,
    /// Median computation seconds to fix over the fixed runs [s].
    pub median_seconds: Option<f64>,
    /// Median log (driving) seconds to fix over the fixed runs [s].
    pub median_log_seconds: Option<f64>,
    /// Share of runs whose status turned `localized` on a wrong estimate [%].
    pub wrong_convergence_pct: f64,
}

/// One single-scan answer of either method.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SingleScanAnswer {
    /// Query index.
    pub index: usize,
    /// The EVAL.md outcome (status counts).
    pub outcome: Outcome,
    /// Translation [m] and rotation [rad] error of a localized answer.
    pub errors: Option<(f64, f64)>,
    /// Whether the best estimate was within tolerance, status ignored.
    pub estimate_correct: bool,
    /// Time to answer [ms] (MCL: the update, initialization excluded).
    pub time_ms: f64,
}

impl SingleScanAnswer {
    fn scored(&self) -> Scored {
        Scored {
            outcome: self.outcome,
            errors: self.errors,
            time_ms: self.time_ms,
        }
    }
}

fn summarize_answers(answers: &[SingleScanAnswer]) -> Summary {
    summarize(
        &answers
            .iter()
            .map(SingleScanAnswer::scored)
            .collect::<Vec<_>>(),
    )
}

fn estimate_correct_pct(answers: &[SingleScanAnswer]) -> f64 {
    let correct = answers.iter().filter(|a| a.estimate_correct).count();
    100.0 * correct as f64 / answers.len().max(1) as f64
}

/// The comparison for one building.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Comparison {
    /// Building name.
    pub building: String,
    /// MCL's particle count.
    pub particles: usize,
    /// Queries whose odometry was known (the rest are fed as no motion).
    pub queries_with_odometry: usize,
    /// Queries in all.
    pub queries: usize,
    /// MCL single-scan answers.
    pub single_scan: Vec<SingleScanAnswer>,
    /// Their EVAL.md summary.
    pub single_scan_summary: Summary,
    /// Share of single-scan estimates within tolerance, status ignored [%].
    pub single_scan_estimate_correct_pct: f64,
    /// The one-scan localizer on the same queries.
    pub localizer: Vec<SingleScanAnswer>,
    /// Its EVAL.md summary.
    pub localizer_summary: Summary,
    /// Time to fix.
    pub time_to_fix: TimeToFix,
    /// MCL median computation seconds to fix / localizer median seconds per query.
    pub time_ratio: Option<f64>,
    /// Wall time of the whole comparison for this building [s].
    pub wall_s: f64,
}

/// Runs the comparison on one building: `queries[k]` has reference `references[k]` (`None`: not
/// scored). `map` and `index` are built once by the caller from the same grid.
pub fn compare(
    building: &str,
    map: &MclMap,
    index: &MapIndex,
    queries: &[ScanRecord],
    references: &[Option<Reference>],
    config: &CompareConfig,
) -> Comparison {
    let started = std::time::Instant::now();
    let every = config.every.max(1);
    let chosen: Vec<usize> = (0..queries.len())
        .filter(|&k| {
            references
                .get(k)
                .and_then(|r| r.as_ref())
                .is_some_and(|r| r.localizable)
        })
        .enumerate()
        .filter(|(n, _)| n % every == 0)
        .map(|(_, k)| k)
        .collect();
    let mut single_scan = Vec::new();
    let mut localizer = Vec::new();
    for &k in &chosen {
        let Some(reference) = references[k].as_ref().map(|r| r.map_from_laser) else {
            continue;
        };
        let mut mcl = Mcl::new(map, config.seed.wrapping_add(k as u64));
        let update = mcl.update(None, &queries[k].scan);
        let estimate = mcl.estimate();
        let answer = (estimate.status == MclStatus::Localized).then_some(estimate.map_from_laser);
        let (outcome, errors) = classify(answer.as_ref(), &reference);
        single_scan.push(SingleScanAnswer {
            index: k,
            outcome,
            errors,
            estimate_correct: classify(Some(&estimate.map_from_laser), &reference).0
                == Outcome::Correct,
            time_ms: update.elapsed_ms,
        });
        let a = index.localize(&queries[k].scan, Method::Auto);
        let localized = (a.status == Status::Localized)
            .then_some(())
            .and(a.map_from_laser);
        let (outcome, errors) = classify(localized.as_ref(), &reference);
        localizer.push(SingleScanAnswer {
            index: k,
            outcome,
            errors,
            estimate_correct: a
                .best_candidate
                .is_some_and(|p| classify(Some(&p), &reference).0 == Outcome::Correct),
            time_ms: a.stats.total_ms,
        });
    }
    let time_to_fix = time_to_fix(map, queries, references, config);
    comparison(
        building,
        map.config().particles,
        queries,
        single_scan,
        localizer,
        time_to_fix,
        started.elapsed().as_secs_f64(),
    )
}

fn comparison(
    building: &str,
    particles: usize,
    queries: &[ScanRecord],
    single_scan: Vec<SingleScanAnswer>,
    localizer: Vec<SingleScanAnswer>,
    time_to_fix: TimeToFix,
    wall_s: f64,
) -> Comparison {
    let localizer_summary = summarize_answers(&localizer);
    let time_ratio = match (time_to_fix.median_seconds, localizer_summary.median_time_ms) {
        (Some(s), Some(ms)) if ms > 0.0 => Some(s / (ms * 1e-3)),
        _ => None,
    };
    Comparison {
        building: building.to_string(),
        particles,
        queries_with_odometry: queries.iter().filter(|q| q.odom_pose.is_some()).count(),
        queries: queries.len(),
        single_scan_summary: summarize_answers(&single_scan),
        single_scan_estimate_correct_pct: estimate_correct_pct(&single_scan),
        single_scan,
        localizer_summary,
        localizer,
        time_to_fix,
        time_ratio,
        wall_s,
    }
}

/// The start indices: `starts` evenly spread so that each run has room for a full run of
/// `max_scans_per_start` scans when the sequence is long enough (else over its first half).
pub fn start_indices(queries: usize, config: &CompareConfig) -> Vec<usize> {
    if queries == 0 || config.starts == 0 {
        return Vec::new();
    }
    let room = config.max_scans_per_start.min(queries / 2);
    let span = queries - room;
    let mut starts: Vec<usize> = (0..config.starts)
        .map(|i| i * span / config.starts)
        .collect();
    starts.dedup();
    starts
}

/// The time-to-fix runs of one building.
pub fn time_to_fix(
    map: &MclMap,
    queries: &[ScanRecord],
    references: &[Option<Reference>],
    config: &CompareConfig,
) -> TimeToFix {
    let runs: Vec<FixRun> = start_indices(queries.len(), config)
        .into_iter()
        .map(|start| fix_run(map, queries, references, start, config))
        .collect();
    summarize_runs(runs)
}

fn summarize_runs(runs: Vec<FixRun>) -> TimeToFix {
    let fixed: Vec<&FixRun> = runs.iter().filter(|r| r.scans_to_fix.is_some()).collect();
    let scans: Vec<f64> = fixed
        .iter()
        .filter_map(|r| r.scans_to_fix.map(|s| s as f64))
        .collect();
    let seconds: Vec<f64> = fixed.iter().filter_map(|r| r.seconds_to_fix).collect();
    let log_seconds: Vec<f64> = fixed.iter().filter_map(|r| r.log_seconds_to_fix).collect();
    let share = |k: usize| 100.0 * k as f64 / runs.len().max(1) as f64;
    TimeToFix {
        fixed_pct: share(fixed.len()),
        median_scans: quantile(&scans, 0.5),
        median_seconds: quantile(&seconds, 0.5),
        median_log_seconds: quantile(&log_seconds, 0.5),
        wrong_convergence_pct: share(
            runs.iter()
                .filter(|r| r.localized_correct == Some(false))
                .count(),
        ),
        runs,
    }
}

fn fix_run(
    map: &MclMap,
    queries: &[ScanRecord],
    references: &[Option<Reference>],
    start: usize,
    config: &CompareConfig,
) -> FixRun {
    let mut mcl = Mcl::new(map, config.seed.wrapping_add(start as u64));
    let end = queries.len().min(start + config.max_scans_per_start);
    let mut elapsed_s = 0.0;
    let mut update_ms = Vec::new();
    let mut streak: Option<(usize, f64)> = None; // (scans fed at the streak's first scan, seconds)
    let mut streak_len = 0;
    let mut run = FixRun {
        start,
        scans_to_fix: None,
        seconds_to_fix: None,
        log_seconds_to_fix: None,
        scans_run: 0,
        scans_to_localized: None,
        localized_correct: None,
        final_error: None,
        median_update_ms: None,
    };
    for k in start..end {
        let motion = match (k.checked_sub(1).filter(|_| k > start), queries[k].odom_pose) {
            (Some(prev), Some(now)) => queries[prev].odom_pose.map(|p| p.inverse() * now),
            _ => None,
        };
        let update = mcl.update(motion, &queries[k].scan);
        elapsed_s += update.elapsed_ms * 1e-3;
        // Skipped updates (too little motion) cost microseconds and would hide the filter's cost.
        if update.updated {
            update_ms.push(update.elapsed_ms);
        }
        run.scans_run = k - start + 1;
        let estimate = mcl.estimate();
        let reference = references.get(k).and_then(|r| r.as_ref());
        let correct = reference.is_some_and(|r| {
            classify(Some(&estimate.map_from_laser), &r.map_from_laser).0 == Outcome::Correct
        });
        if let Some(r) = reference {
            let (dt, dr) = crate::geometry::pose_error(&estimate.map_from_laser, &r.map_from_laser);
            run.final_error = Some((dt, dr.to_degrees()));
        }
        if run.scans_to_localized.is_none() && estimate.status == MclStatus::Localized {
            run.scans_to_localized = Some(run.scans_run);
            run.localized_correct = Some(correct);
        }
        if correct {
            if streak.is_none() {
                streak = Some((run.scans_run, elapsed_s));
                streak_len = 0;
            }
            streak_len += 1;
            if streak_len >= config.confirm_scans.max(1) {
                let (scans, seconds) = streak.unwrap_or((run.scans_run, elapsed_s));
                run.scans_to_fix = Some(scans);
                run.seconds_to_fix = Some(seconds);
                let first = start + scans - 1;
                run.log_seconds_to_fix =
                    Some(queries[first].scan.stamp_s - queries[start].scan.stamp_s);
                break;
            }
        } else {
            streak = None;
        }
    }
    run.median_update_ms = quantile(&update_ms, 0.5);
    run
}

/// The comparison table (Markdown), one row per building and a pooled total row: MCL's single-scan
/// outcome, time to fix, the localizer's correct share and time per query, and the ratio.
pub fn markdown_table(comparisons: &[Comparison]) -> String {
    let fmt =
        |v: Option<f64>, digits: usize| v.map_or("-".to_string(), |v| format!("{v:.digits$}"));
    let mut out = String::from(
        "| building | MCL particles | MCL single-scan correct % (estimate within tol. %) | MCL fixed (runs) | median scans to fix | median s to fix (computation) | median s to fix (log time) | MCL wrong convergence % | MCL median update ms | localizer correct % | localizer median ms | ratio MCL computation to fix / localizer per query |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let row = |name: &str,
               particles: String,
               single: &Summary,
               estimate_pct: f64,
               fix: &TimeToFix,
               localizer: &Summary,
               ratio: Option<f64>| {
        let updates: Vec<f64> = fix.runs.iter().filter_map(|r| r.median_update_ms).collect();
        format!(
            "| {name} | {particles} | {:.1} ({:.1}) | {:.0} % ({}) | {} | {} | {} | {:.0} | {} | {:.1} | {} | {} |\n",
            single.correct_pct,
            estimate_pct,
            fix.fixed_pct,
            fix.runs.len(),
            fmt(fix.median_scans, 0),
            fmt(fix.median_seconds, 3),
            fmt(fix.median_log_seconds, 1),
            fix.wrong_convergence_pct,
            fmt(quantile(&updates, 0.5), 1),
            localizer.correct_pct,
            fmt(localizer.median_time_ms, 1),
            fmt(ratio, 2),
        )
    };
    for c in comparisons {
        out.push_str(&row(
            &c.building,
            c.particles.to_string(),
            &c.single_scan_summary,
            c.single_scan_estimate_correct_pct,
            &c.time_to_fix,
            &c.localizer_summary,
            c.time_ratio,
        ));
    }
    if comparisons.len() > 1 {
        let total = pooled(comparisons);
        out.push_str(&row(
            "**total**",
            String::new(),
            &total.single_scan_summary,
            total.single_scan_estimate_correct_pct,
            &total.time_to_fix,
            &total.localizer_summary,
            total.time_ratio,
        ));
    }
    out
}

/// All buildings pooled: medians over every run and every query.
pub fn pooled(comparisons: &[Comparison]) -> Comparison {
    let runs = comparisons
        .iter()
        .flat_map(|c| c.time_to_fix.runs.iter().cloned())
        .collect();
    let answers = |f: fn(&Comparison) -> &[SingleScanAnswer]| -> Vec<SingleScanAnswer> {
        comparisons
            .iter()
            .flat_map(|c| f(c).iter().copied())
            .collect()
    };
    let mut total = comparison(
        "total",
        comparisons.first().map_or(0, |c| c.particles),
        &[],
        answers(|c| &c.single_scan),
        answers(|c| &c.localizer),
        summarize_runs(runs),
        comparisons.iter().map(|c| c.wall_s).sum(),
    );
    total.queries = comparisons.iter().map(|c| c.queries).sum();
    total.queries_with_odometry = comparisons.iter().map(|c| c.queries_with_odometry).sum();
    total
}

/// Sets each query's `odom_pose` from an odometry track at its stamp (`None` where the track has no
/// reading within 0.5 s); returns how many got one.
pub fn attach_odometry(queries: &mut [ScanRecord], track: &crate::mcl::OdometryTrack) -> usize {
    let mut attached = 0;
    for q in queries.iter_mut() {
        q.odom_pose = track.at(q.scan.stamp_s, 0.5);
        attached += q.odom_pose.is_some() as usize;
    }
    attached
}
