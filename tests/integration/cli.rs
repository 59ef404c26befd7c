//! The command line: `info`, `build-map`, `convert` and the main command's input checks, run as a user
//! runs them.

use crate::common::shared_data;
use std::path::Path;
use std::process::{Command, Output};

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_localize-scan"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("the binary runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The `message_count` of each topic in a bag's metadata.yaml, read independently of the library.
fn metadata_counts(bag: &Path) -> Vec<(String, u64)> {
    let text = std::fs::read_to_string(bag.join("metadata.yaml")).unwrap();
    let docs = yaml_rust2::YamlLoader::load_from_str(&text).unwrap();
    let topics = docs[0]["rosbag2_bagfile_information"]["topics_with_message_count"]
        .as_vec()
        .unwrap();
    topics
        .iter()
        .map(|t| {
            (
                t["topic_metadata"]["name"].as_str().unwrap().to_string(),
                t["message_count"].as_i64().unwrap() as u64,
            )
        })
        .collect()
}

#[test]
fn info_on_both_real_bags_prints_the_counts_of_their_metadata() {
    for bag in ["rosbag2/intel_ros2", "rosbag2/csail_ros2"] {
        let path = shared_data().join(bag);
        let out = run(&["info", path.to_str().unwrap()]);
        assert!(out.status.success(), "{}", stderr(&out));
        let text = stdout(&out);
        for (topic, count) in metadata_counts(&path) {
            let line = text
                .lines()
                .find(|l| l.trim_start().starts_with(&format!("{topic} ")))
                .unwrap_or_else(|| panic!("{bag}: no line for {topic} in\n{text}"));
            assert!(
                line.contains(&format!(" {count} msgs")),
                "{bag} {topic}: {line}"
            );
        }
        let scans = metadata_counts(&path)
            .into_iter()
            .find(|(t, _)| t == "/scan")
            .unwrap()
            .1;
        assert!(text.contains(&format!("laser scans    {scans}")), "{text}");
    }
}

#[test]
fn info_on_a_map_and_a_log() {
    let out = run(&[
        "info",
        shared_data().join("cases/intel/map.yaml").to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        stdout(&out).contains("763 x 785 cells at 0.05 m"),
        "{}",
        stdout(&out)
    );
    let out = run(&["info", "scans/intel-queries.clf"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(
        text.contains("46 FLASER") && text.contains("laser scans    46"),
        "{text}"
    );
    assert!(text.contains("180 beams x 46"), "{text}");
}

#[test]
fn build_map_writes_a_map_that_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let yaml = dir.path().join("maps/intel-slice.yaml");
    let png = dir.path().join("intel-slice.png");
    let log = shared_data().join("radish-corrected/intel-corrected.log.gz");
    let out = run(&[
        "build-map",
        "--log",
        log.to_str().unwrap(),
        "--scans",
        "0..100",
        "--out",
        yaml.to_str().unwrap(),
        "--png",
        png.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let map = cifloc::io::map_server::read_map(&yaml).unwrap();
    let (free, occupied, _) = map.grid.state_counts();
    assert!(free > 10_000 && occupied > 1_000, "{free} {occupied}");
    assert!(png.exists());
    let out = run(&[
        "build-map",
        "--log",
        log.to_str().unwrap(),
        "--scans",
        "5000..",
        "--out",
        yaml.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("no laser scans in 5000..910"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn the_shipped_bag_and_log_hold_the_same_scans() {
    use cifloc::io::open_scans;
    let from_bag: Vec<_> = open_scans(
        Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scans/intel-queries")),
        None,
    )
    .unwrap()
    .map(|r| r.unwrap().scan)
    .collect();
    let from_log: Vec<_> = open_scans(
        Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/scans/intel-queries.clf"
        )),
        None,
    )
    .unwrap()
    .map(|r| r.unwrap().scan)
    .collect();
    assert_eq!(from_bag.len(), 46);
    assert_eq!(from_bag.len(), from_log.len());
    for (b, l) in from_bag.iter().zip(&from_log) {
        assert_eq!(b.ranges_m, l.ranges_m);
        assert!((b.stamp_s - l.stamp_s).abs() < 1e-6);
        assert!((b.angle_increment_rad - l.angle_increment_rad).abs() < 1e-7);
        // The same beams are valid in both, whatever each format calls its range limits.
        let valid = |s: &cifloc::Scan| {
            s.ranges_m
                .iter()
                .map(|&r| s.is_valid_range(r))
                .collect::<Vec<_>>()
        };
        assert_eq!(valid(b), valid(l));
    }
}

#[test]
fn bad_inputs_name_the_file_and_exit_nonzero() {
    let dir = tempfile::tempdir().unwrap();
    let bad_yaml = dir.path().join("bad.yaml");
    std::fs::write(&bad_yaml, "image: [unclosed\n").unwrap();
    let short_log = dir.path().join("short.clf");
    std::fs::write(&short_log, "FLASER 180 1.0 2.0\n").unwrap();
    let bag = shared_data().join("rosbag2/intel_ros2");
    let bad_config = dir.path().join("bad.toml");
    std::fs::write(&bad_config, "[layering]\nmin_valid_beam = 3\n").unwrap();
    let bad_tum = dir.path().join("gt.tum");
    std::fs::write(
        &bad_tum,
        "# stamp x y z qx qy qz qw\n1379.37 1 2 0 0 0 0 1\n1381.16 1 2 0\n",
    )
    .unwrap();
    let user_case = |gt: &std::path::Path| -> Vec<String> {
        [
            "eval",
            "--map",
            "maps/intel.yaml",
            "--scans",
            "scans/intel-queries.clf",
            "--gt",
            &gt.display().to_string(),
        ]
        .map(String::from)
        .to_vec()
    };
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            user_case(&bad_tum),
            "gt.tum, line 3: invalid `TUM pose`: expected 8 values `stamp x y z qx qy qz qw`, got 4",
        ),
        (
            user_case(std::path::Path::new("/no/such/gt.csv")),
            "/no/such/gt.csv: no such file or directory",
        ),
        (
            vec!["eval".into(), "--map".into(), "maps/intel.yaml".into()],
            "needs all three of --map MAP.yaml, --scans QUERIES and --gt",
        ),
        (
            vec![
                "--map".into(),
                "/no/such/map.yaml".into(),
                "--scans".into(),
                "scans/intel-queries.clf".into(),
            ],
            "/no/such/map.yaml: no such file or directory",
        ),
        (
            vec![
                "--map".into(),
                bad_yaml.display().to_string(),
                "--scans".into(),
                "scans/intel-queries.clf".into(),
            ],
            "bad.yaml, line",
        ),
        (
            vec![
                "--map".into(),
                "maps/intel.yaml".into(),
                "--scans".into(),
                short_log.display().to_string(),
            ],
            "short.clf, line 1: FLASER record has 3 fields",
        ),
        (
            vec![
                "--map".into(),
                "maps/intel.yaml".into(),
                "--scans".into(),
                bag.display().to_string(),
                "--topic".into(),
                "/odom".into(),
            ],
            "has schema `nav_msgs/msg/Odometry`, expected `sensor_msgs/msg/LaserScan`",
        ),
        (
            vec![
                "--map".into(),
                "maps/intel.yaml".into(),
                "--scans".into(),
                "scans/intel-queries.clf".into(),
                "--config".into(),
                bad_config.display().to_string(),
            ],
            "bad.toml: not a valid localizer configuration",
        ),
        (
            vec!["info".into(), "/no/such/log.clf".into()],
            "/no/such/log.clf: no such file or directory",
        ),
        (
            vec!["--map".into(), "maps/intel.yaml".into()],
            "give --map MAP.yaml and --scans QUERIES",
        ),
    ];
    for (args, expected) in cases {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = run(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        assert!(
            stderr(&out).contains(expected),
            "{args:?}: {}",
            stderr(&out)
        );
        assert!(!stderr(&out).contains("panicked"), "{}", stderr(&out));
    }
}

/// A successful `eval` run's table row that starts with `prefix`, its query count, and the
/// `results.jsonl` it wrote in `dir` (one line per query of that row, checked).
fn eval_row_and_results(
    out: &Output,
    dir: &Path,
    prefix: &str,
) -> (String, usize, Vec<serde_json::Value>) {
    assert!(out.status.success(), "{}", stderr(out));
    let table = stdout(out);
    let row = table
        .lines()
        .find(|l| l.starts_with(prefix))
        .unwrap_or_else(|| panic!("{table}"))
        .to_string();
    let n: usize = row.split('|').nth(3).unwrap().trim().parse().unwrap();
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(dir.join("results.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), n);
    (row, n, lines)
}

#[test]
fn eval_on_a_case_writes_results_that_add_up() {
    let dir = tempfile::tempdir().unwrap();
    let case = shared_data().join("cases/intel");
    let out = run(&[
        "eval",
        "--case",
        case.to_str().unwrap(),
        "--every",
        "50",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    let (row, n, lines) = eval_row_and_results(&out, dir.path(), "| case intel | auto |");
    // Only localizable queries with index a multiple of 50 were run.
    assert!(lines.iter().all(|l| l["index"].as_u64().unwrap() % 50 == 0));
    // The table's correct share is what the EVAL.md rule gives on the written lines.
    let correct = lines
        .iter()
        .filter(|l| {
            l["status"] == "localized"
                && l["error_m"].as_f64().unwrap() <= 0.30
                && l["error_deg"].as_f64().unwrap() <= 3.0
        })
        .count();
    assert!(lines.iter().all(|l| (l["outcome"] == "correct")
        == (l["status"] == "localized"
            && l["error_m"].as_f64().is_some_and(|e| e <= 0.30)
            && l["error_deg"].as_f64().is_some_and(|e| e <= 3.0))));
    let pct: f64 = row.split('|').nth(4).unwrap().trim().parse().unwrap();
    assert!(
        (pct - 100.0 * correct as f64 / n as f64).abs() < 0.06,
        "{row}"
    );
    let localized = lines.iter().filter(|l| l["status"] == "localized").count();
    let tum = std::fs::read_to_string(dir.path().join("case-intel-auto.tum")).unwrap();
    assert_eq!(tum.lines().count(), localized);
    assert!(tum.lines().all(|l| l.split_whitespace().count() == 8));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary[0]["summary"]["n"].as_u64(), Some(n as u64));
}

#[test]
fn eval_simulates_queries_on_a_map_without_scans() {
    let dir = tempfile::tempdir().unwrap();
    let out = run(&[
        "eval",
        "--simulate",
        "maps/intel.yaml",
        "--sim-queries",
        "12",
        "--methods",
        "cif",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    let (row, n, lines) = eval_row_and_results(&out, dir.path(), "| sim intel | cif |");
    assert!((10..=12).contains(&n), "{row}");
    // The fast path alone answers most clean scans of a mapped building right (19 of 20 localizable
    // with 17 right when written); a broken simulation or localizer would not.
    let correct = lines.iter().filter(|l| l["outcome"] == "correct").count();
    assert!(correct * 10 >= n * 6, "{correct} of {n} right");
    let report = std::fs::read_to_string(dir.path().join("REPORT.md")).unwrap();
    assert!(report.contains("12 simulated scans (seed 1)"), "{report}");

    // A setting out of range names the map and the setting.
    let bad = run(&["eval", "--simulate", "maps/intel.yaml", "--sim-beams", "1"]);
    assert!(!bad.status.success());
    let message = stderr(&bad);
    assert!(
        message.contains("maps/intel.yaml") && message.contains("beams"),
        "{message}"
    );
}

#[test]
fn the_main_command_takes_its_settings_from_config() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("strict.toml");
    // No scan has this many valid beams: every one must come back not_found.
    std::fs::write(&config, "[layering]\nmin_valid_beams = 100000\n").unwrap();
    let args = [
        "--map",
        "maps/intel.yaml",
        "--scans",
        "scans/intel-queries.clf",
        "--limit",
        "3",
        "--format",
        "jsonl",
    ];
    let with = run(&[&args[..], &["--config", &config.display().to_string()]].concat());
    assert!(with.status.success(), "{}", stderr(&with));
    let statuses = |o: &Output| -> Vec<String> {
        stdout(o)
            .lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                v["status"].as_str().unwrap().to_string()
            })
            .collect()
    };
    assert_eq!(statuses(&with), vec!["not_found"; 3]);
    let without = run(&args);
    assert!(statuses(&without).iter().any(|s| s == "localized"));
}
