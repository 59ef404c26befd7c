//! Running the localizer over cases: which queries, each method on the same queries, per-query records
//! and the summaries of EVAL.md.

use super::cases::EvalCase;
use super::{
    classify, summarize, Outcome, Scored, Summary, CORRECT_ROTATION_RAD, CORRECT_TRANSLATION_M,
};
use crate::error::ConfigError;
use crate::geometry::Pose2;
use crate::localizer::{Diagnosis, IndexStats, Localization, LocalizerConfig, MapIndex, Method};
use crate::verify::Status;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::time::Instant;

/// Which queries of a case run.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Selection {
    /// Keep query indices that are multiples of this (1: all).
    pub every: usize,
    /// At most this many localizable queries per building, spread evenly over them.
    pub max_queries: Option<usize>,
    /// Per-building caps overriding `max_queries`, by building name (spaces or dashes alike).
    pub max_queries_by_building: BTreeMap<String, usize>,
}

impl Selection {
    /// The cap for a building.
    pub fn cap_for(&self, building: &str) -> Option<usize> {
        let key = building.replace(' ', "-");
        self.max_queries_by_building
            .iter()
            .find(|(name, _)| name.replace(' ', "-") == key)
            .map(|(_, cap)| *cap)
            .or(self.max_queries)
    }

    /// One sentence for the report: what was kept.
    pub fn describe(&self) -> String {
        let mut text = if self.every.max(1) == 1 {
            "every localizable query".to_string()
        } else {
            format!(
                "the localizable queries whose index is a multiple of {}",
                self.every
            )
        };
        if let Some(cap) = self.max_queries {
            text.push_str(&format!(
                ", at most {cap} per building spread evenly over them"
            ));
        }
        for (name, cap) in &self.max_queries_by_building {
            text.push_str(&format!(", at most {cap} for {name}"));
        }
        text
    }
}

/// How many queries of a case were considered and why some were not run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct QueryCounts {
    /// Queries in the file.
    pub total: usize,
    /// Left after `every`.
    pub considered: usize,
    /// Of those, without a reference (e.g. no ground-truth stamp near).
    pub no_reference: usize,
    /// Of those, with a reference that fails the localizable rule.
    pub not_localizable: usize,
    /// Localizable queries not run because of the cap.
    pub capped: usize,
    /// Queries run.
    pub chosen: usize,
}

/// The positions (into `case.queries`) of the queries to run, and the counts behind them. The cap keeps
/// `cap` queries at evenly spaced positions of the localizable list, the same on every run.
pub fn select_queries(case: &EvalCase, selection: &Selection) -> (Vec<usize>, QueryCounts) {
    let every = selection.every.max(1);
    let mut counts = QueryCounts {
        total: case.queries.len(),
        ..QueryCounts::default()
    };
    let mut localizable = Vec::new();
    for (k, q) in case.queries.iter().enumerate() {
        if !q.index.is_multiple_of(every) {
            continue;
        }
        counts.considered += 1;
        match &case.references[k] {
            None => counts.no_reference += 1,
            Some(r) if !r.localizable => counts.not_localizable += 1,
            Some(_) => localizable.push(k),
        }
    }
    let chosen = match selection.cap_for(&case.name) {
        Some(cap) if cap < localizable.len() => (0..cap)
            .map(|i| localizable[i * localizable.len() / cap])
            .collect(),
        _ => localizable.clone(),
    };
    counts.capped = localizable.len() - chosen.len();
    counts.chosen = chosen.len();
    (chosen, counts)
}

/// One query's answer, scored.
#[derive(Debug, Clone)]
pub struct QueryResult {
    /// Position in the case's `queries`.
    pub query: usize,
    /// The reference pose.
    pub reference: Pose2,
    /// The localizer's answer.
    pub localization: Localization,
    /// EVAL.md's outcome.
    pub outcome: Outcome,
    /// Translation [m] and rotation [rad] error of a localized answer.
    pub errors: Option<(f64, f64)>,
    /// For an answer that is not correct: the stage that lost the right answer.
    pub diagnosis: Option<Diagnosis>,
}

/// One method over a case's chosen queries.
#[derive(Debug, Clone)]
pub struct MethodRun {
    /// The method.
    pub method: Method,
    /// One result per chosen query, in query order.
    pub results: Vec<QueryResult>,
    /// EVAL.md's figures.
    pub summary: Summary,
    /// Share of queries the fast path answered without the fallback running [%].
    pub fast_path_pct: f64,
}

/// Everything one building's evaluation produced.
#[derive(Debug, Clone)]
pub struct BuildingEval {
    /// The case (map, queries, references).
    pub case: EvalCase,
    /// Why queries were or were not run.
    pub counts: QueryCounts,
    /// Wall time of `MapIndex::build` [s].
    pub index_s: f64,
    /// What the index holds and its stage timings.
    pub index_stats: IndexStats,
    /// One run per method, in the order asked.
    pub runs: Vec<MethodRun>,
}

/// Told about progress while queries run (the binary draws a bar from it).
pub trait Progress: Sync {
    /// A method starts on a building with this many queries.
    fn start(&self, building: &str, method: Method, queries: usize);
    /// One query is done.
    fn query_done(&self);
}

/// Progress that goes nowhere.
pub struct NoProgress;

impl Progress for NoProgress {
    fn start(&self, _: &str, _: Method, _: usize) {}
    fn query_done(&self) {}
}

/// Indexes the case's map and runs every method on the same chosen queries, in parallel over queries
/// (rayon's current pool: one thread for time figures).
pub fn evaluate_case(
    case: EvalCase,
    config: &LocalizerConfig,
    methods: &[Method],
    selection: &Selection,
    progress: &dyn Progress,
) -> Result<BuildingEval, ConfigError> {
    let started = Instant::now();
    let index = MapIndex::build(&case.grid, config)?;
    let index_s = started.elapsed().as_secs_f64();
    let (chosen, counts) = select_queries(&case, selection);
    let mut runs = Vec::new();
    for &method in methods {
        progress.start(&case.name, method, chosen.len());
        let answers: Vec<Localization> = chosen
            .par_iter()
            .map(|&k| {
                let answer = index.localize(&case.queries[k].scan, method);
                progress.query_done();
                answer
            })
            .collect();
        let mut results: Vec<QueryResult> = chosen
            .iter()
            .zip(answers)
            .filter_map(|(&k, localization)| {
                let reference = case.references[k].as_ref()?.map_from_laser;
                Some(score(k, reference, localization))
            })
            .collect();
        // After the timed queries, so the diagnosis never competes with them for a core.
        results.par_iter_mut().for_each(|r| {
            r.diagnosis = index.diagnose(
                &case.queries[r.query].scan,
                &r.reference,
                &r.localization,
                method,
                (CORRECT_TRANSLATION_M, CORRECT_ROTATION_RAD),
            );
        });
        runs.push(method_run(method, results));
    }
    Ok(BuildingEval {
        case,
        counts,
        index_s,
        index_stats: *index.stats(),
        runs,
    })
}

/// Scores one answer against its reference.
pub fn score(query: usize, reference: Pose2, localization: Localization) -> QueryResult {
    let localized = localization
        .map_from_laser
        .filter(|_| localization.status == Status::Localized);
    let (outcome, errors) = classify(localized.as_ref(), &reference);
    QueryResult {
        query,
        reference,
        localization,
        outcome,
        errors,
        diagnosis: None,
    }
}

/// Summarises one method's scored results.
pub fn method_run(method: Method, results: Vec<QueryResult>) -> MethodRun {
    let scored: Vec<Scored> = results.iter().map(QueryResult::scored).collect();
    let fast = results
        .iter()
        .filter(|r| !r.localization.stats.fallback_ran)
        .count();
    MethodRun {
        method,
        summary: summarize(&scored),
        fast_path_pct: 100.0 * fast as f64 / results.len().max(1) as f64,
        results,
    }
}

impl QueryResult {
    /// What the summary needs of it.
    pub fn scored(&self) -> Scored {
        Scored {
            outcome: self.outcome,
            errors: self.errors,
            time_ms: self.localization.stats.total_ms,
        }
    }
}

/// The total per method over all buildings, in the order the methods first appear.
pub fn totals(buildings: &[BuildingEval]) -> Vec<(Method, Summary)> {
    let mut methods: Vec<Method> = Vec::new();
    for run in buildings.iter().flat_map(|b| &b.runs) {
        if !methods.contains(&run.method) {
            methods.push(run.method);
        }
    }
    methods
        .into_iter()
        .map(|m| {
            let scored: Vec<Scored> = buildings
                .iter()
                .flat_map(|b| &b.runs)
                .filter(|r| r.method == m)
                .flat_map(|r| r.results.iter().map(QueryResult::scored))
                .collect();
            (m, summarize(&scored))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::Reference;
    use crate::geometry::pose2;
    use crate::io::ScanRecord;
    use crate::map::{OccupancyGrid, FREE};
    use crate::scan::Scan;

    fn case(localizable: &[bool]) -> EvalCase {
        let scan = Scan {
            stamp_s: 0.0,
            angle_min_rad: 0.0,
            angle_increment_rad: 0.1,
            range_min_m: 0.1,
            range_max_m: 10.0,
            ranges_m: vec![1.0; 10],
        };
        EvalCase {
            name: "case tiny".into(),
            grid: OccupancyGrid::filled(4, 4, 0.05, pose2(0.0, 0.0, 0.0), FREE).unwrap(),
            queries: (0..localizable.len())
                .map(|index| ScanRecord {
                    index,
                    scan: scan.clone(),
                    logged_pose: None,
                    odom_pose: None,
                })
                .collect(),
            references: localizable
                .iter()
                .enumerate()
                .map(|(index, &localizable)| {
                    (index != 1).then(|| Reference {
                        index,
                        map_from_laser: pose2(0.0, 0.0, 0.0),
                        localizable,
                    })
                })
                .collect(),
            notes: vec![],
        }
    }

    #[test]
    fn selection_counts_and_spreads_evenly() {
        // 20 queries: query 1 has no reference, queries 10..20 are not localizable.
        let flags: Vec<bool> = (0..20).map(|i| i < 10).collect();
        let c = case(&flags);
        let all = Selection {
            every: 1,
            ..Selection::default()
        };
        let (chosen, counts) = select_queries(&c, &all);
        assert_eq!(chosen, vec![0, 2, 3, 4, 5, 6, 7, 8, 9]);
        assert_eq!(
            (counts.no_reference, counts.not_localizable, counts.capped),
            (1, 10, 0)
        );
        let capped = Selection {
            every: 2,
            max_queries: Some(10),
            max_queries_by_building: [("case-tiny".to_string(), 3)].into(),
        };
        let (chosen, counts) = select_queries(&c, &capped);
        // Every 2nd: 0, 2, 4, 6, 8 localizable; 3 of them spread evenly.
        assert_eq!(chosen, vec![0, 2, 6]);
        assert_eq!(
            (counts.considered, counts.capped, counts.chosen),
            (10, 2, 3)
        );
    }
}
