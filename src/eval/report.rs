//! What an evaluation writes: `results.jsonl` (one line per query and method), `summary.json`, the
//! estimated trajectories in TUM format, and `REPORT.md` with its SVG figures.

use super::figures;
use super::output_line;
use super::run::{totals, BuildingEval, MethodRun, Selection};
use super::{Outcome, Summary, CORRECT_ROTATION_RAD, CORRECT_TRANSLATION_M};
use crate::error::WriteError;
use crate::geometry::heading;
use crate::localizer::{LostAt, Method, NEAR_TRUTH};
use std::fmt::Write as _;
use std::path::Path;

/// A section of REPORT.md that another part of the evaluation supplies (e.g. a comparison with MCL):
/// appended after the localizer's own sections, before the notes.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportSection {
    /// The `##` heading.
    pub title: String,
    /// Its Markdown body (figures it links must be written into the output folder by the caller).
    pub markdown: String,
}

/// What REPORT.md says about how it was made.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ReportContext {
    /// The command that produced the report, as a reader would type it.
    pub command: String,
    /// The query subsampling used.
    pub selection: Selection,
    /// Worker threads of the localization (time figures are per query on one thread only if 1).
    pub threads: Option<usize>,
    /// The processor the run was timed on ([`super::machine::describe`]); `None` when unknown.
    pub machine: Option<String>,
    /// Free text about the machine and the run (e.g. that it was shared).
    pub notes: Vec<String>,
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.digits$}"))
}

fn summary_cells(s: &Summary) -> String {
    format!(
        "{} | {:.1} | {:.1} | {:.1} | {} | {} / {} | {} / {} | {} | {}",
        s.n,
        s.correct_pct,
        s.wrong_pct,
        s.abstained_pct,
        fmt_opt(s.precision, 3),
        fmt_opt(s.median_translation_m, 3),
        fmt_opt(s.median_rotation_deg, 2),
        fmt_opt(s.p95_translation_m, 3),
        fmt_opt(s.p95_rotation_deg, 2),
        fmt_opt(s.median_time_ms, 1),
        fmt_opt(s.p95_time_ms, 1),
    )
}

/// The outcome table (Markdown): one row per building and method, then the totals per method.
pub fn results_table(buildings: &[BuildingEval]) -> String {
    let mut t = String::from(
        "| building | method | n | correct % | wrong % | abstained % | precision | median err m / deg | p95 err m / deg | median ms | p95 ms | fast path % | index s |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for b in buildings {
        for run in &b.runs {
            let _ = writeln!(
                t,
                "| {} | {} | {} | {:.0} | {:.1} |",
                b.case.name,
                run.method.as_str(),
                summary_cells(&run.summary),
                run.fast_path_pct,
                b.index_s
            );
        }
    }
    for (method, s) in totals(buildings) {
        let _ = writeln!(
            t,
            "| **total** | {} | {} | | |",
            method.as_str(),
            summary_cells(&s)
        );
    }
    t
}

/// Where the right answers were lost (Markdown): per building and method, the queries not answered
/// correctly, by the stage that lost them (see `localizer::diagnose`), then the totals per method.
pub fn losses_table(buildings: &[BuildingEval]) -> String {
    // Per run: not correct, wrong, then one count per stage in `LostAt::ALL` order.
    const COLUMNS: usize = 2 + LostAt::ALL.len();
    let counts = |run: &MethodRun| {
        let mut row = [0usize; COLUMNS];
        for r in &run.results {
            if let Some(d) = &r.diagnosis {
                row[0] += 1;
                row[1] += usize::from(r.outcome == Outcome::Wrong);
                row[2 + LostAt::ALL
                    .iter()
                    .position(|&s| s == d.lost_at)
                    .unwrap_or(0)] += 1;
            }
        }
        row
    };
    let cells = |row: &[usize; COLUMNS]| row.iter().map(|n| format!(" {n} |")).collect::<String>();
    let mut t = String::from("| building | method | not correct | wrong |");
    for stage in LostAt::ALL {
        let _ = write!(t, " {} |", stage.as_str().replace('_', " "));
    }
    let _ = writeln!(t, "\n|---|---|{}", "---|".repeat(COLUMNS));
    let mut totals: Vec<(Method, [usize; COLUMNS])> = Vec::new();
    for b in buildings {
        for run in &b.runs {
            let row = counts(run);
            let _ = writeln!(
                t,
                "| {} | {} |{}",
                b.case.name,
                run.method.as_str(),
                cells(&row)
            );
            match totals.iter_mut().find(|(m, _)| *m == run.method) {
                Some((_, total)) => total.iter_mut().zip(row).for_each(|(a, n)| *a += n),
                None => totals.push((run.method, row)),
            }
        }
    }
    for (method, total) in &totals {
        let _ = writeln!(t, "| **total** | {} |{}", method.as_str(), cells(total));
    }
    t
}

/// One `results.jsonl` line per query and method: the EVAL.md fields and diagnostics, plus the
/// building, the method asked for, the reference `gt` [x, y, theta], the errors and the outcome.
pub fn result_lines(buildings: &[BuildingEval]) -> Vec<serde_json::Value> {
    let mut lines = Vec::new();
    for b in buildings {
        for run in &b.runs {
            for r in &run.results {
                let q = &b.case.queries[r.query];
                let mut line = output_line(q.index, q.scan.stamp_s, &r.localization);
                line["building"] = b.case.name.clone().into();
                line["requested_method"] = run.method.as_str().into();
                line["outcome"] = serde_json::to_value(r.outcome).unwrap_or_default();
                line["gt"] = serde_json::json!([
                    r.reference.translation.x,
                    r.reference.translation.y,
                    heading(&r.reference)
                ]);
                line["error_m"] = r.errors.map(|e| e.0).into();
                line["error_deg"] = r.errors.map(|e| e.1.to_degrees()).into();
                if let Some(d) = &r.diagnosis {
                    line["lost_at"] = d.lost_at.as_str().into();
                    line["truth_rank"] = d.truth_rank.into();
                    line["refined_truth_score"] = d.refined_truth_score.into();
                    line["refined_truth_shift"] = serde_json::json!([
                        d.refined_truth_shift.0,
                        d.refined_truth_shift.1.to_degrees()
                    ]);
                }
                lines.push(line);
            }
        }
    }
    lines
}

/// `summary.json`: per building and method, then the totals (building `total`).
pub fn summary_json(buildings: &[BuildingEval]) -> serde_json::Value {
    let mut rows = Vec::new();
    for b in buildings {
        for run in &b.runs {
            rows.push(serde_json::json!({
                "building": b.case.name,
                "method": run.method.as_str(),
                "summary": run.summary,
                "fast_path_pct": run.fast_path_pct,
                "index_s": b.index_s,
                "queries": {
                    "total": b.counts.total,
                    "considered": b.counts.considered,
                    "no_reference": b.counts.no_reference,
                    "not_localizable": b.counts.not_localizable,
                    "capped": b.counts.capped,
                    "run": b.counts.chosen,
                },
            }));
        }
    }
    for (method, s) in totals(buildings) {
        rows.push(
            serde_json::json!({"building": "total", "method": method.as_str(), "summary": s}),
        );
    }
    serde_json::Value::Array(rows)
}

/// The estimated trajectory of one run in TUM format (`stamp x y z qx qy qz qw`, as `evo` reads it):
/// localized answers only.
pub fn tum_trajectory(building: &BuildingEval, run: &MethodRun) -> String {
    let mut tum = String::new();
    for r in &run.results {
        let Some(p) = r
            .localization
            .map_from_laser
            .filter(|_| r.localization.status == crate::verify::Status::Localized)
        else {
            continue;
        };
        let half = heading(&p) / 2.0;
        let _ = writeln!(
            tum,
            "{:.6} {} {} 0 0 0 {} {}",
            building.case.queries[r.query].scan.stamp_s,
            p.translation.x,
            p.translation.y,
            half.sin(),
            half.cos()
        );
    }
    tum
}

/// A name usable in file names: `case intel` -> `case-intel`.
pub fn file_stem(name: &str) -> String {
    name.chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect()
}

fn write(path: &Path, bytes: impl AsRef<[u8]>) -> Result<(), WriteError> {
    std::fs::write(path, bytes).map_err(|source| WriteError {
        path: path.to_path_buf(),
        source,
    })
}

/// Writes results.jsonl, summary.json, one `BUILDING-METHOD.tum` per run and REPORT.md (with its
/// figures) into `out`, creating it. `extra` sections go into REPORT.md after the localizer's own.
pub fn write_outputs(
    out: &Path,
    buildings: &[BuildingEval],
    context: &ReportContext,
    extra: &[ReportSection],
) -> Result<(), WriteError> {
    std::fs::create_dir_all(out).map_err(|source| WriteError {
        path: out.to_path_buf(),
        source,
    })?;
    let mut jsonl = String::new();
    for line in result_lines(buildings) {
        jsonl.push_str(&line.to_string());
        jsonl.push('\n');
    }
    write(&out.join("results.jsonl"), jsonl)?;
    write(
        &out.join("summary.json"),
        serde_json::to_string_pretty(&summary_json(buildings)).unwrap_or_default(),
    )?;
    for b in buildings {
        for run in &b.runs {
            let name = format!("{}-{}.tum", file_stem(&b.case.name), run.method.as_str());
            write(&out.join(name), tum_trajectory(b, run))?;
        }
    }
    let figures = out.join("figures");
    std::fs::create_dir_all(&figures).map_err(|source| WriteError {
        path: figures.clone(),
        source,
    })?;
    write(
        &figures.join(ERROR_CDF_FIGURE),
        figures::error_cdf_figure(buildings),
    )?;
    write(
        &figures.join(TIME_FIGURE),
        figures::time_histogram_figure(buildings),
    )?;
    for b in buildings {
        for run in &b.runs {
            write(
                &figures.join(map_figure_name(b, run)),
                figures::map_figure(b, run),
            )?;
        }
        if let Some(run) = b.runs.first() {
            for (kind, i) in figures::pick_overlays(run) {
                let r = &run.results[i];
                write(
                    &figures.join(overlay_figure_name(b, run, kind, r)),
                    figures::overlay_figure(b, run, r),
                )?;
            }
        }
    }
    write(
        &out.join("REPORT.md"),
        report_markdown(buildings, context, extra),
    )
}

/// The error CDF figure's file name (in `figures/`).
pub const ERROR_CDF_FIGURE: &str = "errors-cdf.svg";
/// The time histogram's file name (in `figures/`).
pub const TIME_FIGURE: &str = "time-per-query.svg";

/// The map figure of one building and method (in `figures/`).
pub fn map_figure_name(building: &BuildingEval, run: &MethodRun) -> String {
    format!(
        "map-{}-{}.svg",
        file_stem(&building.case.name),
        run.method.as_str()
    )
}

fn overlay_figure_name(
    building: &BuildingEval,
    run: &MethodRun,
    kind: &str,
    result: &super::run::QueryResult,
) -> String {
    format!(
        "overlay-{}-{}-{kind}-{}.svg",
        file_stem(&building.case.name),
        run.method.as_str(),
        building.case.queries[result.query].index
    )
}

/// REPORT.md's text.
pub fn report_markdown(
    buildings: &[BuildingEval],
    context: &ReportContext,
    extra: &[ReportSection],
) -> String {
    let mut md = String::from("# cifloc evaluation report\n\n");
    let _ = writeln!(
        md,
        "Regenerate with this command, from the repository root beside `../shared/data` (`localize-scan` is `cargo run --release --` in a clone):\n\n```sh\n{}\n```\n",
        context.command
    );
    let _ = write!(
        md,
        "The protocol is `../shared/EVAL.md`'s: a query is **correct** when `localized` within 0.30 m and 3.0 degrees of its reference, **wrong** when `localized` but farther, **abstained** otherwise. Queries run: {}.",
        context.selection.describe()
    );
    match context.threads {
        Some(1) => md.push_str(
            " Localization ran on one worker thread, so time per query is one query alone on one core (map loading and indexing excluded, reported as `index s`).\n",
        ),
        Some(n) => {
            let _ = writeln!(md, " Localization ran on {n} worker threads: queries competed for cores, so times are inflated.");
        }
        None => md.push_str(" Localization used all cores: queries competed for them, so times are inflated.\n"),
    }
    if let Some(machine) = &context.machine {
        let _ = writeln!(
            md,
            "\nTimed on: {machine}. Times per query depend on the processor: compare runs on the same one."
        );
    }
    for note in &context.notes {
        let _ = writeln!(md, "\n{note}");
    }
    md.push_str("\n## Outcomes per building and method\n\n");
    md.push_str(&results_table(buildings));
    md.push_str("\n`fast path %`: share of queries where the CIF fast path answered without the branch-and-bound fallback running (in `auto`; 100 for `cif`, 0 for `bnb`). Errors are of the correct answers; times are per query.\n");
    md.push_str("\n## Where the right answers were lost\n\n");
    md.push_str(&losses_table(buildings));
    let _ = writeln!(
        md,
        "\nFor every query not answered correctly, the stage that would have had to do better, checked from the last to the first with the true pose in hand: **decision**, the best candidate was right but not accepted (score bar or margin); **icp**, ICP started at the truth converges more than {:.2} m / {} degrees away; **verification**, a wrong pose scores at least as high as the truth refined by ICP, so finding the truth would not have changed the answer; otherwise the truth would have won and the search lost it: **not proposed**, no fast-path hypothesis within {} m / {} degrees of it (for `bnb`, every search loss), **ranked out**, one exists but below the hypotheses refined, **refined away**, one was refined but did not end at a pose that beats the answer. `results.jsonl` holds each query's verdict (`lost_at`), the truth's hypothesis rank and its refined score.",
        CORRECT_TRANSLATION_M,
        CORRECT_ROTATION_RAD.to_degrees().round(),
        NEAR_TRUTH.0,
        NEAR_TRUTH.1.to_degrees().round()
    );
    md.push_str("\n## Queries per building\n\n| building | queries | considered | no reference | not localizable | left out by the cap | run |\n|---|---|---|---|---|---|---|\n");
    for b in buildings {
        let c = &b.counts;
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} |",
            b.case.name,
            c.total,
            c.considered,
            c.no_reference,
            c.not_localizable,
            c.capped,
            c.chosen
        );
    }
    let _ = write!(
        md,
        "\n## Error and time\n\n![Error CDF](figures/{ERROR_CDF_FIGURE})\n\n![Time per query](figures/{TIME_FIGURE})\n"
    );
    md.push_str("\n## Per building\n\nEach map shows every query run at its true pose (dot and heading tick), coloured by outcome; a red line joins a wrong answer's true pose to where it was placed (white dot). Hover a mark for its index, status, error, score and time. The overlays show one query's scan endpoints on the map at the true pose (green) and at the answer or best pose, and at the runner-up when there is one (where the answer is right, its dots hide the green ones); the correct one shown is the lowest-scoring correct answer, the wrong one the highest-scoring wrong answer, the ambiguous one the one with the smallest margin.\n");
    for b in buildings {
        let _ = writeln!(md, "\n### {}\n", b.case.name);
        if let Some(first) = b.runs.first() {
            let _ = writeln!(
                md,
                "![{} {}](figures/{})\n",
                b.case.name,
                first.method.as_str(),
                map_figure_name(b, first)
            );
            let others: Vec<String> = b.runs[1..]
                .iter()
                .map(|r| format!("[{}](figures/{})", r.method.as_str(), map_figure_name(b, r)))
                .collect();
            if !others.is_empty() {
                let _ = writeln!(
                    md,
                    "The same map for the other methods: {}.\n",
                    others.join(", ")
                );
            }
            for (kind, i) in figures::pick_overlays(first) {
                let r = &first.results[i];
                let _ = writeln!(
                    md,
                    "![{kind} query {}](figures/{})\n",
                    b.case.queries[r.query].index,
                    overlay_figure_name(b, first, kind, r)
                );
            }
        }
    }
    for section in extra {
        let _ = write!(
            md,
            "\n## {}\n\n{}\n",
            section.title,
            section.markdown.trim_end()
        );
    }
    md.push_str("\n## Where the cases come from\n\n");
    for b in buildings {
        for note in &b.case.notes {
            let _ = writeln!(md, "- {}: {note}", b.case.name);
        }
    }
    md
}
