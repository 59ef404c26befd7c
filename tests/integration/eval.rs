//! The evaluation as a library: cases from a user's files (TUM ground truth matched by stamp), and the
//! report written for a small case: files, SVG that parses, one mark per query.

use crate::common::shared_data;
use cifloc::eval::cases::{case_from_dir, case_from_files};
use cifloc::eval::report::{map_figure_name, write_outputs, ReportContext, ReportSection};
use cifloc::eval::run::{evaluate_case, NoProgress, Selection};
use cifloc::eval::Outcome;
use cifloc::geometry::heading;
use cifloc::io::open_scans;
use cifloc::localizer::{LocalizerConfig, Method};
use std::fmt::Write as _;

#[test]
fn tum_ground_truth_matches_by_stamp_and_applies_the_localizable_rule() {
    let dir = shared_data().join("cases/intel");
    let reference = case_from_dir(&dir).unwrap();
    // The case's reference poses as a TUM trajectory on the query stamps, shifted by 4 ms (within
    // the default 10 ms), leaving out every 7th query.
    let stamps: Vec<f64> = open_scans(&dir.join("queries.clf"), None)
        .unwrap()
        .map(|r| r.unwrap().scan.stamp_s)
        .collect();
    let mut tum = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for (k, r) in reference.references.iter().enumerate() {
        if k % 7 == 3 {
            continue;
        }
        let p = r.as_ref().unwrap().map_from_laser;
        let half = heading(&p) / 2.0;
        writeln!(
            tum,
            "{:.6} {} {} 0 0 0 {} {}",
            stamps[k] + 0.004,
            p.translation.x,
            p.translation.y,
            half.sin(),
            half.cos()
        )
        .unwrap();
    }
    let tmp = tempfile::tempdir().unwrap();
    let gt = tmp.path().join("gt.txt");
    std::fs::write(&gt, tum).unwrap();
    let user = case_from_files(
        "mine",
        &dir.join("map.yaml"),
        &dir.join("queries.clf"),
        None,
        &gt,
        0.01,
    )
    .unwrap();
    assert_eq!(user.queries.len(), reference.queries.len());
    for (k, (mine, theirs)) in user
        .references
        .iter()
        .zip(&reference.references)
        .enumerate()
    {
        let theirs = theirs.as_ref().unwrap();
        match mine {
            None => assert_eq!(k % 7, 3, "query {k} unmatched"),
            Some(mine) => {
                assert_ne!(k % 7, 3);
                let d = (mine.map_from_laser.translation.vector
                    - theirs.map_from_laser.translation.vector)
                    .norm();
                assert!(d < 1e-5, "query {k}: {d}");
                // No localizable column in TUM: EVAL.md's rule on the map gives the case's own flags.
                assert_eq!(mine.localizable, theirs.localizable, "query {k}");
            }
        }
    }
    // A tolerance below the 4 ms shift matches nothing.
    let strict = case_from_files(
        "mine",
        &dir.join("map.yaml"),
        &dir.join("queries.clf"),
        None,
        &gt,
        0.001,
    )
    .unwrap();
    assert!(strict.references.iter().all(Option::is_none));
}

#[test]
fn report_for_a_small_case_has_its_files_and_one_mark_per_query() {
    let case = case_from_dir(&shared_data().join("cases/intel")).unwrap();
    let selection = Selection {
        every: 25,
        max_queries: Some(8),
        ..Selection::default()
    };
    let building = evaluate_case(
        case,
        &LocalizerConfig::default(),
        &[Method::Cif],
        &selection,
        &NoProgress,
    )
    .unwrap();
    assert_eq!(building.counts.chosen, 8);
    assert_eq!(building.runs[0].results.len(), 8);
    let out = tempfile::tempdir().unwrap();
    let extra = ReportSection {
        title: "Comparison with MCL".into(),
        markdown: "A section another part of the evaluation adds.".into(),
    };
    let buildings = [building];
    write_outputs(
        out.path(),
        &buildings,
        &ReportContext {
            command: "localize-scan eval --case ../shared/data/cases/intel".into(),
            selection,
            threads: Some(1),
            machine: Some("Test CPU (family 1, model 2), 2 logical CPUs, L3 1024K".into()),
            notes: vec![],
        },
        std::slice::from_ref(&extra),
    )
    .unwrap();
    let report = std::fs::read_to_string(out.path().join("REPORT.md")).unwrap();
    assert!(report.contains("## Comparison with MCL"), "{report}");
    assert!(
        report.contains("Timed on: Test CPU (family 1, model 2), 2 logical CPUs, L3 1024K."),
        "{report}"
    );
    assert!(report.contains("| case intel | cif | 8 |"), "{report}");
    for file in ["results.jsonl", "summary.json", "case-intel-cif.tum"] {
        assert!(out.path().join(file).is_file(), "{file}");
    }
    // Every figure REPORT.md links exists and parses as SVG.
    let figures: Vec<&str> = report
        .split("](figures/")
        .skip(1)
        .map(|s| &s[..s.find(')').unwrap()])
        .collect();
    assert!(figures.len() >= 4, "{figures:?}");
    for f in &figures {
        let text = std::fs::read_to_string(out.path().join("figures").join(f)).unwrap();
        let doc = roxmltree::Document::parse(&text).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert_eq!(doc.root_element().tag_name().name(), "svg");
    }
    // The map holds one mark per query, with the outcome as its class, and one line per wrong answer.
    let map = std::fs::read_to_string(
        out.path()
            .join("figures")
            .join(map_figure_name(&buildings[0], &buildings[0].runs[0])),
    )
    .unwrap();
    let doc = roxmltree::Document::parse(&map).unwrap();
    let marks = |class: &str| {
        doc.descendants()
            .filter(|n| n.attribute("class") == Some(class))
            .count()
    };
    let run = &buildings[0].runs[0];
    let count = |o: Outcome| run.results.iter().filter(|r| r.outcome == o).count();
    assert_eq!(
        marks("query correct") + marks("query wrong") + marks("query abstained"),
        8
    );
    assert_eq!(marks("query correct"), count(Outcome::Correct));
    assert_eq!(marks("query wrong"), count(Outcome::Wrong));
    assert_eq!(marks("answer wrong"), count(Outcome::Wrong));
    assert!(map.len() < 1_000_000, "{} bytes", map.len());
    // A verdict for exactly the queries not answered correctly, in the report and in results.jsonl.
    for r in &run.results {
        assert_eq!(
            r.diagnosis.is_some(),
            r.outcome != Outcome::Correct,
            "{r:?}"
        );
    }
    let not_correct = run.results.len() - count(Outcome::Correct);
    assert!(
        report.contains("## Where the right answers were lost"),
        "{report}"
    );
    let lines = std::fs::read_to_string(out.path().join("results.jsonl")).unwrap();
    assert_eq!(lines.matches("\"lost_at\"").count(), not_correct, "{lines}");
}
