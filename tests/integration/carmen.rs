//! The CARMEN log reader on every shared log and on bad input.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};

use cifloc::io::carmen::{
    is_carmen_log, log_info, open_laser_scans, open_laser_scans_with, read_odometry, CarmenOptions,
};
use cifloc::{Location, ReadError, ReadErrorKind};
use proptest::prelude::*;

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data");

fn data(rel: &str) -> PathBuf {
    Path::new(DATA).join(rel)
}

/// The whitespace-separated words of the first line starting with `keyword`, read without the
/// library (plain or gzip by extension).
fn first_line_words(path: &Path, keyword: &str) -> Vec<String> {
    let file = std::fs::File::open(path).unwrap();
    let reader: Box<dyn Read> = if path.extension().is_some_and(|e| e == "gz") {
        Box::new(flate2::read::MultiGzDecoder::new(file))
    } else {
        Box::new(file)
    };
    for line in BufReader::new(reader).lines() {
        let line = line.unwrap();
        let words: Vec<String> = line.split_whitespace().map(String::from).collect();
        if words.first().map(String::as_str) == Some(keyword) {
            return words;
        }
    }
    panic!("no {keyword} line in {}", path.display());
}

struct Spec {
    rel: &'static str,
    flaser: usize,
    robotlaser1: usize,
    odom: usize,
    beams: &'static [usize],
    /// Ranges in [lo, hi] are the log's no-return values and must be invalid.
    no_return: (f32, f32),
    /// Ranges in [0, this) must be valid.
    valid_below: f32,
}

fn check_log(spec: &Spec) {
    let path = data(spec.rel);
    let info = log_info(&path).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(info.flaser_count, spec.flaser, "{} FLASER", spec.rel);
    assert_eq!(
        info.robotlaser1_count, spec.robotlaser1,
        "{} ROBOTLASER1",
        spec.rel
    );
    assert_eq!(info.odom_count, spec.odom, "{} ODOM", spec.rel);
    assert_eq!(info.beams_per_scan, spec.beams, "{} beams", spec.rel);
    assert!(info.time_span_s.is_some());

    let mut count = 0;
    let mut no_return_beams = 0;
    for (i, record) in open_laser_scans(&path).unwrap().enumerate() {
        let record = record.unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(record.index, i);
        assert!(record.logged_pose.is_some() && record.odom_pose.is_some());
        let scan = &record.scan;
        assert!(spec.beams.contains(&scan.len()));
        for &r in &scan.ranges_m {
            if r >= spec.no_return.0 && r <= spec.no_return.1 {
                no_return_beams += 1;
                assert!(
                    !scan.is_valid_range(r),
                    "{} scan {i}: no-return {r} is valid (range_max {})",
                    spec.rel,
                    scan.range_max_m
                );
            }
            if (0.0..spec.valid_below).contains(&r) {
                assert!(
                    scan.is_valid_range(r),
                    "{} scan {i}: {r} is invalid (range_max {})",
                    spec.rel,
                    scan.range_max_m
                );
            }
        }
        count += 1;
    }
    assert_eq!(count, spec.flaser + spec.robotlaser1, "{} scans", spec.rel);
    assert!(no_return_beams > 0, "{}: no no-return beam seen", spec.rel);
    assert!(info.invalid_beams >= no_return_beams);
    assert_eq!(read_odometry(&path).unwrap().len(), spec.odom);

    // The first scan against the file's text.
    let first = open_laser_scans(&path).unwrap().next().unwrap().unwrap();
    let close = |a: f64, text: &str| (a - text.parse::<f64>().unwrap()).abs() < 1e-9;
    if spec.flaser > 0 {
        let w = first_line_words(&path, "FLASER");
        let n: usize = w[1].parse().unwrap();
        assert_eq!(first.scan.len(), n);
        assert_eq!(first.scan.ranges_m[0], w[2].parse::<f32>().unwrap());
        assert_eq!(first.scan.ranges_m[n - 1], w[1 + n].parse::<f32>().unwrap());
        let p = first.logged_pose.unwrap();
        assert!(close(p.translation.x, &w[2 + n]));
        assert!(close(p.translation.y, &w[3 + n]));
        assert!(close(p.rotation.angle(), &w[4 + n]));
        let o = first.odom_pose.unwrap();
        assert!(close(o.translation.x, &w[5 + n]));
        assert!(close(o.rotation.angle(), &w[7 + n]));
        assert!(close(first.scan.stamp_s, &w[8 + n]));
        // float32 precision, as a ROS LaserScan carries them.
        assert!((first.scan.angle_min_rad + std::f64::consts::FRAC_PI_2).abs() < 1e-7);
        assert!((first.scan.angle_max_rad() - std::f64::consts::FRAC_PI_2).abs() < 1e-5);
    } else {
        let w = first_line_words(&path, "ROBOTLASER1");
        let n: usize = w[8].parse().unwrap();
        let m: usize = w[9 + n].parse().unwrap();
        assert_eq!(first.scan.len(), n);
        assert_eq!(first.scan.ranges_m[0], w[9].parse::<f32>().unwrap());
        assert!(close(first.scan.angle_min_rad, &w[2]));
        assert!(close(first.scan.angle_increment_rad, &w[4]));
        let base = 10 + n + m;
        let p = first.logged_pose.unwrap();
        assert!(close(p.translation.x, &w[base]));
        assert!(close(p.translation.y, &w[base + 1]));
        let o = first.odom_pose.unwrap();
        assert!(close(o.translation.x, &w[base + 3]));
        assert!(close(first.scan.stamp_s, &w[base + 11]));
    }
}

#[test]
fn slam_benchmark_intel() {
    check_log(&Spec {
        rel: "slam-benchmark/intel.clf",
        flaser: 13631,
        robotlaser1: 0,
        odom: 26915,
        beams: &[180],
        no_return: (81.83, 81.83),
        valid_below: 81.825,
    });
}

#[test]
fn slam_benchmark_aces() {
    check_log(&Spec {
        rel: "slam-benchmark/aces.clf",
        flaser: 7374,
        robotlaser1: 0,
        odom: 7375,
        beams: &[180],
        no_return: (50.0, 50.0),
        valid_below: 49.995,
    });
}

#[test]
fn slam_benchmark_fr079() {
    check_log(&Spec {
        rel: "slam-benchmark/fr079.clf",
        flaser: 4934,
        robotlaser1: 0,
        odom: 8951,
        beams: &[360],
        no_return: (81.91, 81.91),
        valid_below: 81.825,
    });
}

#[test]
fn slam_benchmark_mit_csail() {
    check_log(&Spec {
        rel: "slam-benchmark/mit-csail.clf",
        flaser: 1988,
        robotlaser1: 0,
        odom: 0,
        beams: &[361],
        no_return: (81.91, 81.91),
        valid_below: 81.825,
    });
}

#[test]
fn slam_benchmark_mit_killian() {
    check_log(&Spec {
        rel: "slam-benchmark/mit-killian.clf",
        flaser: 17480,
        robotlaser1: 0,
        odom: 0,
        beams: &[180],
        no_return: (51.05, 51.25),
        valid_below: 51.045,
    });
}

#[test]
fn slam_benchmark_fr_clinic() {
    check_log(&Spec {
        rel: "slam-benchmark/fr-clinic.clf",
        flaser: 0,
        robotlaser1: 6917,
        odom: 0,
        beams: &[180, 181],
        no_return: (81.83, 81.91),
        valid_below: 81.825,
    });
    // Angles come from the line: 181 beams span -90..+90 degrees, 180 beams 179 degrees.
    for record in open_laser_scans(&data("slam-benchmark/fr-clinic.clf")).unwrap() {
        let scan = record.unwrap().scan;
        assert!((scan.angle_increment_rad - 0.017453).abs() < 1e-9);
        let half_pi = std::f64::consts::FRAC_PI_2;
        assert!(scan.angle_min_rad >= -half_pi - 1e-6 && scan.angle_min_rad <= -1.5577);
        assert!(scan.angle_max_rad() <= half_pi + 1e-4 && scan.angle_max_rad() > 1.55);
    }
}

#[test]
fn corrected_intel() {
    check_log(&Spec {
        rel: "radish-corrected/intel-corrected.log.gz",
        flaser: 910,
        robotlaser1: 0,
        odom: 14541,
        beams: &[180],
        no_return: (81.83, 81.83),
        valid_below: 81.825,
    });
    let info = log_info(&data("radish-corrected/intel-corrected.log.gz")).unwrap();
    assert_eq!(info.frontlaser_offset_m, Some(0.0));
    assert_eq!(info.max_range_m, Some(81.83));
    // 4172 beams at 81.83 in this log, and nothing else invalid.
    assert_eq!(info.invalid_beams, 4172);
    assert_eq!(info.total_beams, 910 * 180);
}

#[test]
fn corrected_aces() {
    check_log(&Spec {
        rel: "radish-corrected/aces-corrected.log.gz",
        flaser: 440,
        robotlaser1: 0,
        odom: 7814,
        beams: &[180],
        no_return: (50.0, 50.0),
        valid_below: 49.995,
    });
    assert_eq!(
        log_info(&data("radish-corrected/aces-corrected.log.gz"))
            .unwrap()
            .invalid_beams,
        620
    );
}

#[test]
fn corrected_csail() {
    check_log(&Spec {
        rel: "radish-corrected/csail-corrected.log.gz",
        flaser: 406,
        robotlaser1: 0,
        odom: 2394,
        beams: &[361],
        no_return: (81.91, 81.91),
        valid_below: 81.825,
    });
}

#[test]
fn corrected_freiburg_079() {
    check_log(&Spec {
        rel: "radish-corrected/freiburg-079-corrected.log.gz",
        flaser: 4791,
        robotlaser1: 0,
        odom: 9725,
        beams: &[360],
        no_return: (81.91, 81.91),
        valid_below: 81.825,
    });
}

#[test]
fn corrected_infinite_corridor() {
    check_log(&Spec {
        rel: "radish-corrected/infinite-corridor-corrected.log.gz",
        flaser: 1941,
        robotlaser1: 0,
        odom: 18191,
        beams: &[180],
        no_return: (51.05, 51.25),
        valid_below: 51.045,
    });
}

#[test]
fn corrected_freiburg_campus() {
    // Outdoor: readings reach 81.82 m, and both 81.83 and 81.91 are no-return codes.
    check_log(&Spec {
        rel: "radish-corrected/freiburg-campus-corrected.log.gz",
        flaser: 2008,
        robotlaser1: 0,
        odom: 17691,
        beams: &[360],
        no_return: (81.83, 81.91),
        valid_below: 81.825,
    });
}

#[test]
fn case_queries() {
    let intel = data("cases/intel/queries.clf");
    let scans: Vec<_> = open_laser_scans(&intel)
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(scans.len(), 455);
    assert_eq!(scans.last().unwrap().index, 454);

    let case: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data("cases/aces/case.json")).unwrap())
            .unwrap();
    let aces = data("cases/aces/queries.clf");
    let n = open_laser_scans(&aces).unwrap().count();
    assert_eq!(n as u64, case["queries"].as_u64().unwrap());
    // The aces no-return value 50.0 is invalid here too.
    for record in open_laser_scans(&aces).unwrap() {
        let scan = record.unwrap().scan;
        assert!(scan
            .ranges_m
            .iter()
            .all(|&r| r != 50.0 || !scan.is_valid_range(r)));
    }
}

#[test]
fn carmen_names() {
    for name in ["a.clf", "a.log", "a.log.gz", "a.clf.gz", "a.CLF", "x.gz"] {
        assert!(is_carmen_log(Path::new(name)), "{name}");
    }
    for name in ["a.yaml", "a.mcap", "a", "clf", "a.pgm"] {
        assert!(!is_carmen_log(Path::new(name)), "{name}");
    }
}

// ---------------------------------------------------------------------------------------------
// Bad input: one test each. The Display text is printed (cargo test -- --nocapture).

fn write(dir: &tempfile::TempDir, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.path().join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

/// The first error from streaming the scans, whether at open or later.
fn scan_error(path: &Path) -> ReadError {
    let err = match open_laser_scans(path) {
        Err(e) => e,
        Ok(reader) => reader.filter_map(Result::err).next().expect("an error"),
    };
    println!("{err}");
    assert_eq!(err.path, path, "the error names the file");
    err
}

fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    enc.write_all(bytes).unwrap();
    enc.finish().unwrap()
}

#[test]
fn too_few_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(&dir, "few.clf", b"# a comment\nFLASER 180 1.0 2.0\n");
    let err = scan_error(&path);
    assert!(matches!(
        err.kind,
        ReadErrorKind::TooFewFields { ref record, expected: 188, found: 3 } if record == "FLASER"
    ));
    assert_eq!(err.location, Some(Location::Line(2)));
    assert_eq!(
        err.to_string(),
        format!(
            "{}, line 2: FLASER record has 3 fields, needs at least 188",
            path.display()
        )
    );
}

#[test]
fn range_not_a_number() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(
        &dir,
        "nan.clf",
        b"ODOM 0 0 0 0 0 0 1 h 1\nFLASER 3 1.0 1.x 3.0 0 0 0 0 0 0 1.5 h 1.5\n",
    );
    let err = scan_error(&path);
    assert!(matches!(
        err.kind,
        ReadErrorKind::NotANumber { ref record, index: 2, ref text } if record == "FLASER" && text == "1.x"
    ));
    assert_eq!(err.location, Some(Location::Line(2)));
}

#[test]
fn negative_beam_count() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(&dir, "neg.clf", b"FLASER -3 1 2 3 0 0 0 0 0 0 1 h 1\n");
    let err = scan_error(&path);
    assert!(
        matches!(err.kind, ReadErrorKind::InvalidValue { ref key, .. } if key == "FLASER num_readings")
    );
    assert_eq!(err.location, Some(Location::Line(1)));
}

#[test]
fn absurd_beam_count() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(&dir, "big.clf", b"\n\nFLASER 99999999999\n");
    let err = scan_error(&path);
    assert!(
        matches!(err.kind, ReadErrorKind::InvalidValue { ref key, .. } if key == "FLASER num_readings")
    );
    assert_eq!(err.location, Some(Location::Line(3)));
    // A count within the limit but beyond the line is too few fields.
    let path = write(&dir, "big2.clf", b"FLASER 5000 1 2\n");
    let err = scan_error(&path);
    assert!(matches!(
        err.kind,
        ReadErrorKind::TooFewFields {
            expected: 5008,
            found: 3,
            ..
        }
    ));
}

#[test]
fn empty_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(&dir, "empty.clf", b"");
    let err = scan_error(&path);
    assert!(matches!(err.kind, ReadErrorKind::Empty));
    assert_eq!(err.location, None);
    // A gzip stream of nothing is empty too.
    let path = write(&dir, "empty.log.gz", &gzip(b""));
    assert!(matches!(scan_error(&path).kind, ReadErrorKind::Empty));
    assert!(matches!(
        read_odometry(&path).unwrap_err().kind,
        ReadErrorKind::Empty
    ));
    assert!(matches!(
        log_info(&path).unwrap_err().kind,
        ReadErrorKind::Empty
    ));
}

#[test]
fn missing_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nowhere.clf");
    let err = scan_error(&path);
    assert!(matches!(err.kind, ReadErrorKind::NotFound));
    assert_eq!(err.location, None);
    assert!(matches!(
        read_odometry(&path).unwrap_err().kind,
        ReadErrorKind::NotFound
    ));
}

#[test]
fn truncated_gzip() {
    let dir = tempfile::tempdir().unwrap();
    let whole = std::fs::read(data("radish-corrected/intel-corrected.log.gz")).unwrap();
    let path = write(&dir, "half.log.gz", &whole[..whole.len() / 2]);
    let mut reader = open_laser_scans(&path).unwrap();
    let mut good = 0;
    let err = loop {
        match reader.next().expect("an error before the end") {
            Ok(_) => good += 1,
            Err(e) => break e,
        }
    };
    println!("{err}");
    assert!(reader.next().is_none(), "the iterator ends after an error");
    assert!(good > 100 && good < 910, "{good} scans before the cut");
    assert!(matches!(err.kind, ReadErrorKind::Truncated(_)));
    assert!(matches!(err.location, Some(Location::Line(n)) if n > 1000));
    assert_eq!(err.path, path);
    assert!(matches!(
        read_odometry(&path).unwrap_err().kind,
        ReadErrorKind::Truncated(_)
    ));
}

#[test]
fn corrupt_gzip() {
    let dir = tempfile::tempdir().unwrap();
    let text = b"ODOM 1 2 3 0 0 0 5 h 5\nFLASER 2 1 2 0 0 0 0 0 0 1 h 1\n".repeat(20);
    // A bad checksum in the trailer: every line decodes, then the check fails.
    let mut bytes = gzip(&text);
    let n = bytes.len();
    bytes[n - 8] ^= 0xff;
    let path = write(&dir, "crc.log.gz", &bytes);
    let err = scan_error(&path);
    assert!(matches!(err.kind, ReadErrorKind::InvalidValue { ref key, .. } if key == "gzip data"));
    assert!(matches!(err.location, Some(Location::Line(n)) if n > 1));
    // An invalid deflate block type right after the 10-byte header.
    let mut bytes = gzip(&text);
    bytes[10] = 0xff;
    let path = write(&dir, "block.log.gz", &bytes);
    let err = scan_error(&path);
    assert!(matches!(err.kind, ReadErrorKind::InvalidValue { ref key, .. } if key == "gzip data"));
    assert_eq!(err.location, Some(Location::Line(1)));
    // Flipped bytes inside a real log: some error at a line (a garbled number or the checksum).
    let mut bytes = std::fs::read(data("radish-corrected/aces-corrected.log.gz")).unwrap();
    let mid = bytes.len() / 2;
    for b in &mut bytes[mid..mid + 64] {
        *b ^= 0x5a;
    }
    let path = write(&dir, "flipped.log.gz", &bytes);
    let err = scan_error(&path);
    assert!(matches!(err.location, Some(Location::Line(n)) if n > 1));
}

#[test]
fn garbage_with_gz_extension() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(
        &dir,
        "garbage.log.gz",
        b"GARBAGE\x00\x01\x02\xff not gzip at all",
    );
    let err = scan_error(&path);
    assert!(matches!(err.kind, ReadErrorKind::UnknownFormat(_)));
    assert_eq!(err.location, Some(Location::Line(1)));
    // Gzip magic followed by garbage.
    let path = write(&dir, "garbage2.log.gz", b"\x1f\x8bGARBAGE GARBAGE GARBAGE");
    let err = scan_error(&path);
    assert!(matches!(err.kind, ReadErrorKind::InvalidValue { ref key, .. } if key == "gzip data"));
    assert_eq!(err.location, Some(Location::Line(1)));
}

#[test]
fn non_utf8_laser_line_is_an_error_other_lines_are_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(
        &dir,
        "bytes.clf",
        b"# \xff\xfe comment\nPARAM x \xff\nFLASER 2 1 2 0 0 0 0 0 0 1 h\xe9 1\n",
    );
    let err = scan_error(&path);
    assert!(matches!(err.kind, ReadErrorKind::InvalidValue { ref key, .. } if key == "FLASER"));
    assert_eq!(err.location, Some(Location::Line(3)));
}

#[test]
fn bad_odometry_line() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(&dir, "odom.clf", b"ODOM 1 2 3 0 0 0 5 h 5\nODOM 1 2\n");
    let err = read_odometry(&path).unwrap_err();
    println!("{err}");
    assert!(matches!(
        err.kind,
        ReadErrorKind::TooFewFields { ref record, expected: 7, found: 2 } if record == "ODOM"
    ));
    assert_eq!(err.location, Some(Location::Line(2)));
    // The scan reader does not look at ODOM lines.
    assert_eq!(open_laser_scans(&path).unwrap().count(), 0);
    // log_info checks everything.
    assert!(matches!(
        log_info(&path).unwrap_err().location,
        Some(Location::Line(2))
    ));
}

#[test]
fn bad_robotlaser1_line() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(
        &dir,
        "rl.clf",
        b"ROBOTLASER1 0 -1.57 3.14 0.0175 81.9 0.01 0 3 1 2 3 0 0 0 0 0 0 0 0 0 0 0 0\n",
    );
    let err = scan_error(&path);
    assert!(matches!(
        err.kind,
        ReadErrorKind::TooFewFields { ref record, expected: 24, found: 23 } if record == "ROBOTLASER1"
    ));
}

// ---------------------------------------------------------------------------------------------
// Good small inputs.

#[test]
fn gzip_is_found_by_magic_bytes_and_crlf_is_accepted() {
    let text = b"PARAM robot_frontlaser_offset 0.25 nohost 0\r\n\
                 ODOM 1 2 0.5 0 0 0 10.0 h 10.0\r\n\
                 RLASER 2 1 1 0 0 0 0 0 0 10 h 10\r\n\
                 FLASER 3 1.5 81.83 2.5 1 2 0.5 3 4 0.25 10.5 h 10.5\r\n\
                 NEFF 30\r\n\
                 ROBOTLASER1 0 -1.0 2.0 1.0 20.0 0.01 0 3 1 20.0 3 0 7 8 0.1 5 6 0.2 0 0 0 0 0 11.5 h 11.5";
    let dir = tempfile::tempdir().unwrap();
    let path = write(&dir, "small.clf", &gzip(text));
    let reader = open_laser_scans(&path).unwrap();
    assert!(reader.is_gzip());
    let scans: Vec<_> = reader.collect::<Result<_, _>>().unwrap();
    assert_eq!(scans.len(), 2);
    let f = &scans[0];
    assert_eq!(f.index, 0);
    assert_eq!(f.scan.ranges_m, vec![1.5, 81.83, 2.5]);
    assert_eq!(f.scan.valid_count(), 2);
    assert_eq!(f.scan.stamp_s, 10.5);
    assert_eq!(f.logged_pose.unwrap().translation.x, 1.0);
    assert_eq!(f.odom_pose.unwrap().translation.y, 4.0);
    let r = &scans[1];
    assert_eq!(r.index, 1);
    assert_eq!(r.scan.angle_min_rad, -1.0);
    assert_eq!(r.scan.angle_increment_rad, 1.0);
    // max_range 20: the 20.0 reading is no return.
    assert_eq!(r.scan.valid_count(), 2);
    assert_eq!(r.logged_pose.unwrap().translation.x, 7.0);
    assert_eq!(r.odom_pose.unwrap().translation.x, 5.0);
    assert_eq!(r.scan.stamp_s, 11.5);

    let mut reader = open_laser_scans(&path).unwrap();
    assert_eq!(reader.frontlaser_offset_m(), None);
    reader.next();
    assert_eq!(reader.frontlaser_offset_m(), Some(0.25));

    let odom = read_odometry(&path).unwrap();
    assert_eq!(odom.len(), 1);
    assert_eq!(odom[0].stamp_s, 10.0);
    assert_eq!(odom[0].odom_from_base.translation.y, 2.0);

    let info = log_info(&path).unwrap();
    assert_eq!(
        (
            info.flaser_count,
            info.robotlaser1_count,
            info.odom_count,
            info.skipped_lines
        ),
        (1, 1, 1, 3)
    );
    assert_eq!(info.beams_per_scan, vec![3]);
    assert_eq!(info.time_span_s, Some((10.5, 11.5)));
    assert_eq!(info.max_range_m, Some(81.83));
    assert_eq!((info.total_beams, info.invalid_beams), (6, 2));
    assert_eq!(info.frontlaser_offset_m, Some(0.25));
}

#[test]
fn options_override_the_no_return_rule() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(&dir, "o.clf", b"FLASER 4 0.05 10 30 40 0 0 0 0 0 0 1 h 1\n");
    let options = CarmenOptions {
        no_return_m: Some(30.0),
        range_min_m: 0.1,
    };
    let scan = open_laser_scans_with(&path, options)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .scan;
    assert_eq!(scan.range_min_m, 0.1);
    assert_eq!(scan.valid_count(), 1); // 0.05 below min, 30 and 40 at or above the code
}

// ---------------------------------------------------------------------------------------------
// No panic on any input.

fn exercise(path: &Path) {
    if let Ok(reader) = open_laser_scans(path) {
        let mut errors = 0;
        for record in reader {
            if let Err(e) = record {
                assert_eq!(e.path, path);
                assert!(e.location.is_some());
                errors += 1;
            }
        }
        assert!(errors <= 1);
    }
    let _ = read_odometry(path);
    let _ = log_info(path);
}

fn token() -> impl Strategy<Value = String> {
    prop_oneof![
        "[0-9]{1,2}",
        "-?[0-9]{0,3}\\.[0-9]{0,3}",
        Just("nan".to_string()),
        Just("inf".to_string()),
        Just("-inf".to_string()),
        Just("1e308".to_string()),
        Just("99999999999".to_string()),
        Just("81.83".to_string()),
        "[a-zA-Z#]{1,4}",
        "\\PC{1,3}",
    ]
}

fn record_line() -> impl Strategy<Value = String> {
    (
        prop_oneof![
            Just("FLASER"),
            Just("ODOM"),
            Just("ROBOTLASER1"),
            Just("PARAM robot_frontlaser_offset"),
            Just("#"),
        ],
        prop::collection::vec(token(), 0..40),
    )
        .prop_map(|(k, t)| format!("{k} {}", t.join(" ")))
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 160,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..3000)) {
        let dir = tempfile::tempdir().unwrap();
        exercise(&write(&dir, "a.clf", &bytes));
        exercise(&write(&dir, "a.log.gz", &bytes));
        exercise(&write(&dir, "b.log.gz", &gzip(&bytes)));
        let mut magic = vec![0x1f, 0x8b];
        magic.extend_from_slice(&bytes);
        exercise(&write(&dir, "c.clf", &magic));
    }

    #[test]
    fn arbitrary_record_lines_never_panic(lines in prop::collection::vec(record_line(), 1..12)) {
        let text = lines.join("\n");
        let dir = tempfile::tempdir().unwrap();
        exercise(&write(&dir, "a.clf", text.as_bytes()));
        exercise(&write(&dir, "b.clf.gz", &gzip(text.as_bytes())));
    }
}

#[test]
fn odometry_before_each_scan_follows_file_order() {
    let dir = tempfile::tempdir().unwrap();
    let flaser = |x: f64| format!("FLASER 2 1.0 1.0 {x} 0 0 {x} 0 0 5.0 host 5.0\n");
    let text = format!(
        "{}ODOM 1 0 0 0 0 0 5.0 host 5.0\n{}{}ODOM 2 0 0.5 0 0 0 5.0 host 5.0\nPARAM a b\n{}",
        flaser(0.0),
        flaser(1.0),
        flaser(1.5),
        flaser(2.0)
    );
    let path = write(&dir, "order.clf", text.as_bytes());
    let poses = cifloc::io::carmen::odometry_before_each_scan(&path).unwrap();
    let xs: Vec<Option<(f64, f64)>> = poses
        .iter()
        .map(|p| p.map(|p| (p.translation.x, p.rotation.angle())))
        .collect();
    assert_eq!(
        xs,
        vec![None, Some((1.0, 0.0)), Some((1.0, 0.0)), Some((2.0, 0.5))]
    );
    // One per scan on a real log whose stamps cannot order them (csail: every stamp 1.13486e+09).
    let csail = data("radish-corrected/csail-corrected.log.gz");
    let poses = cifloc::io::carmen::odometry_before_each_scan(&csail).unwrap();
    assert_eq!(poses.len(), log_info(&csail).unwrap().scan_count());
    let moved = poses
        .windows(2)
        .filter(|w| matches!(w, [Some(a), Some(b)] if a != b))
        .count();
    assert!(
        moved > poses.len() / 2,
        "odometry moves between {moved} of {} scans",
        poses.len()
    );
    // A bad ODOM line is an error naming its line.
    let path = write(&dir, "bad.clf", b"ODOM 1 x 0 0 0 0 5.0\n");
    let err = cifloc::io::carmen::odometry_before_each_scan(&path).unwrap_err();
    assert!(err.to_string().contains("line 1"), "{err}");
}
