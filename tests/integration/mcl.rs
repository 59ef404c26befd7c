//! Monte Carlo Localization on real data: the Intel corrected log split as EVAL.md does (map from the
//! first half, queries from the second), raw odometry from the log's ODOM lines.

use crate::common::shared_data;
use cifloc::eval::cases::case_from_log;
use cifloc::eval::mcl_compare::{attach_odometry, time_to_fix, CompareConfig};
use cifloc::eval::Reference;
use cifloc::geometry::{angle_diff, heading, pose2, pose_error};
use cifloc::io::{carmen, ScanRecord};
use cifloc::map::OccupancyGrid;
use cifloc::mcl::{
    sample_motion_model_odometry, Mcl, MclConfig, MclMap, OdometryMotion, OdometryTrack,
};
use cifloc::Pose2;
use rand::SeedableRng;
use std::sync::OnceLock;

struct Intel {
    grid: OccupancyGrid,
    /// Second-half scans with raw odometry in `odom_pose`.
    queries: Vec<ScanRecord>,
    references: Vec<Pose2>,
}

fn intel() -> &'static Intel {
    static CASE: OnceLock<Intel> = OnceLock::new();
    CASE.get_or_init(|| {
        let log = shared_data().join("radish-corrected/intel-corrected.log.gz");
        let mut case = case_from_log(&log).unwrap();
        let references = case
            .references
            .iter()
            .map(|r| r.as_ref().unwrap().map_from_laser)
            .collect();
        let track = OdometryTrack::new(carmen::read_odometry(&log).unwrap());
        assert_eq!(
            attach_odometry(&mut case.queries, &track),
            case.queries.len()
        );
        Intel {
            grid: case.grid,
            queries: case.queries,
            references,
        }
    })
}

fn motion(queries: &[ScanRecord], k: usize) -> Option<Pose2> {
    let prev = queries.get(k.checked_sub(1)?)?.odom_pose?;
    Some(prev.inverse() * queries[k].odom_pose?)
}

#[test]
fn motion_model_matches_the_analytic_odometry_motion() {
    let start = pose2(1.0, 2.0, 0.3);
    let motion = OdometryMotion::from_relative(&pose2(0.8, 0.35, 0.2));
    let alphas = [0.1, 0.05, 0.02, 0.02];
    let (v_rot1, v_trans, v_rot2) = motion.noise_variances(alphas);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(42);
    let n = 20_000;
    // Each sample splits back into the rot1, trans, rot2 it was made of (trans stays far from 0).
    let mut samples = Vec::with_capacity(n);
    for _ in 0..n {
        let end = sample_motion_model_odometry(&start, &motion, alphas, &mut rng);
        let d = start.inverse() * end;
        let trans = d.translation.vector.norm();
        let rot1 = d.translation.y.atan2(d.translation.x);
        samples.push([rot1, trans, angle_diff(heading(&d), rot1)]);
    }
    let expected = [
        (motion.rot1_rad, v_rot1),
        (motion.trans_m, v_trans),
        (motion.rot2_rad, v_rot2),
    ];
    for (c, (mean_true, var_true)) in expected.iter().enumerate() {
        let mean = samples.iter().map(|s| s[c]).sum::<f64>() / n as f64;
        let var = samples.iter().map(|s| (s[c] - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        // 5 standard errors: of the mean sigma / sqrt(n), of a normal variance var sqrt(2 / (n - 1)).
        let mean_tol = 5.0 * (var_true / n as f64).sqrt();
        let var_tol = 5.0 * var_true * (2.0 / (n - 1) as f64).sqrt();
        assert!(
            (mean - mean_true).abs() < mean_tol,
            "component {c}: mean {mean} vs {mean_true}"
        );
        assert!(
            (var - var_true).abs() < var_tol,
            "component {c}: variance {var} vs {var_true}"
        );
    }
    // Without noise the sample is the odometry motion exactly.
    let exact = sample_motion_model_odometry(&start, &motion, [0.0; 4], &mut rng);
    let (dt, dr) = pose_error(&exact, &(start * pose2(0.8, 0.35, 0.2)));
    assert!(dt < 1e-12 && dr < 1e-12);
}

/// The settings the comparison uses, with fewer particles where a test only needs the mechanics.
fn config(particles: usize) -> MclConfig {
    MclConfig {
        particles,
        ..MclConfig::default()
    }
}

fn nan_scan(like: &cifloc::Scan) -> cifloc::Scan {
    cifloc::Scan {
        ranges_m: vec![f32::NAN; like.len()],
        ..like.clone()
    }
}

#[test]
fn resampling_keeps_the_count_and_normalised_weights_and_nan_scans_change_nothing() {
    let case = intel();
    let map = MclMap::new(&case.grid, &config(2000)).unwrap();
    let mut mcl = Mcl::new(&map, 3);
    let mut resampled = 0;
    for k in 0..15 {
        let update = mcl.update(motion(&case.queries, k), &case.queries[k].scan);
        resampled += update.resampled as usize;
        assert_eq!(mcl.particles().len(), 2000);
        assert_eq!(mcl.weights().len(), 2000);
        let sum: f64 = mcl.weights().iter().sum();
        assert!((sum - 1.0).abs() < 1e-9, "weights sum to {sum}");
        assert!(mcl.weights().iter().all(|w| w.is_finite() && *w >= 0.0));
    }
    assert!(
        resampled > 0,
        "15 scans from a uniform start never resampled"
    );
    let (particles, weights) = (mcl.particles().to_vec(), mcl.weights().to_vec());
    let blank = nan_scan(&case.queries[15].scan);
    for step in [None, Some(Pose2::identity()), motion(&case.queries, 15)] {
        let update = mcl.update(step, &blank);
        assert!(!update.updated);
        assert_eq!(mcl.particles(), &particles[..]);
        assert_eq!(mcl.weights(), &weights[..]);
    }
}

#[test]
fn a_run_repeats_exactly_with_its_seed() {
    let case = intel();
    let map = MclMap::new(&case.grid, &config(1000)).unwrap();
    let run = |seed| {
        let mut mcl = Mcl::new(&map, seed);
        for k in 200..206 {
            mcl.update(motion(&case.queries, k), &case.queries[k].scan);
        }
        mcl.particles().to_vec()
    };
    assert_eq!(run(9), run(9));
    assert_ne!(run(9), run(10));
}

#[test]
fn started_at_the_true_pose_it_tracks() {
    let case = intel();
    let map = MclMap::new(&case.grid, &MclConfig::default()).unwrap();
    let start = 100;
    let mut mcl = Mcl::new_at(&map, 1, &case.references[start], 0.1, 0.05);
    let mut errors = Vec::new();
    for k in start..start + 25 {
        let step = if k == start {
            None
        } else {
            motion(&case.queries, k)
        };
        mcl.update(step, &case.queries[k].scan);
        let (dt, dr) = pose_error(&mcl.estimate().map_from_laser, &case.references[k]);
        errors.push((dt, dr.to_degrees()));
    }
    // Turning on the spot, the odometry errs by up to 0.2 rad a scan (scans 113-116 here), so the
    // heading lags for a scan or two before the scans pull it back; the position never drifts.
    let worst_m = errors.iter().map(|e| e.0).fold(0.0, f64::max);
    let worst_deg = errors.iter().map(|e| e.1).fold(0.0, f64::max);
    let mut degrees: Vec<f64> = errors.iter().map(|e| e.1).collect();
    degrees.sort_by(f64::total_cmp);
    let median_deg = degrees[degrees.len() / 2];
    assert!(
        worst_m < 0.4 && worst_deg < 25.0 && median_deg < 3.0,
        "errors [m, deg] {errors:?}"
    );
}

#[test]
fn started_uniformly_it_converges_to_the_reference() {
    let case = intel();
    let map = MclMap::new(&case.grid, &MclConfig::default()).unwrap();
    let references: Vec<Option<Reference>> = case
        .references
        .iter()
        .enumerate()
        .map(|(index, p)| {
            Some(Reference {
                index,
                map_from_laser: *p,
                localizable: true,
            })
        })
        .collect();
    let settings = CompareConfig {
        starts: 1,
        max_scans_per_start: 40,
        ..CompareConfig::default()
    };
    let fix = time_to_fix(&map, &case.queries, &references, &settings);
    let run = &fix.runs[0];
    assert!(
        run.scans_to_fix.is_some_and(|s| s <= 35),
        "no fix within 35 scans: {run:?}"
    );
}

#[test]
fn kld_sampling_shrinks_a_gathered_cloud_within_its_bounds() {
    let case = intel();
    let mut settings = MclConfig::default();
    settings.kld.enabled = true;
    settings.kld.min_particles = 300;
    settings.kld.max_particles = 5000;
    let map = MclMap::new(&case.grid, &settings).unwrap();
    // A cloud 0.1 m / 0.05 rad around the truth covers a few bins: far fewer particles suffice.
    let start = 100;
    let mut mcl = Mcl::new_at(&map, 2, &case.references[start], 0.1, 0.05);
    let mut resampled_counts = Vec::new();
    for k in start..start + 10 {
        let step = if k == start {
            None
        } else {
            motion(&case.queries, k)
        };
        let update = mcl.update(step, &case.queries[k].scan);
        if update.resampled {
            resampled_counts.push(update.particles);
        }
        let sum: f64 = mcl.weights().iter().sum();
        assert!((sum - 1.0).abs() < 1e-9);
    }
    assert!(
        resampled_counts.first().is_some_and(|&n| n < 2000)
            && resampled_counts.iter().all(|&n| (300..=5000).contains(&n)),
        "{resampled_counts:?}"
    );
    // A uniform cloud fills thousands of bins: the bound asks for more than the cap.
    let mut uniform = Mcl::new(&map, 2);
    let mut first = None;
    for k in 0..10 {
        let update = uniform.update(motion(&case.queries, k), &case.queries[k].scan);
        if update.resampled && first.is_none() {
            first = Some(update.particles);
        }
    }
    assert_eq!(first, Some(5000));
}

fn run(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_localize-scan"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("the binary runs")
}

#[test]
fn method_mcl_follows_the_case_bag_with_its_odometry_topic() {
    // The case's map frame is moved by a rigid transform: the filter must work in it, not the log's.
    let case = shared_data().join("cases/intel");
    let out = run(&[
        "--map",
        case.join("map.yaml").to_str().unwrap(),
        "--scans",
        case.join("queries_ros2").to_str().unwrap(),
        "--method",
        "mcl",
        "--format",
        "jsonl",
        "--limit",
        "20",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 20);
    let references = cifloc::eval::read_reference_csv(&case.join("gt.csv")).unwrap();
    for (k, line) in lines.iter().enumerate() {
        assert_eq!(line["index"].as_u64(), Some(k as u64));
        for field in ["stamp", "x", "y", "theta", "score", "time_ms"] {
            assert!(line[field].is_number(), "{field} in {line}");
        }
        assert!(line["status"] == "converging" || line["status"] == "localized");
    }
    // After 15 scans of driving, the estimate sits on the reference.
    for line in &lines[15..] {
        let k = line["index"].as_u64().unwrap() as usize;
        let estimate = pose2(
            line["x"].as_f64().unwrap(),
            line["y"].as_f64().unwrap(),
            line["theta"].as_f64().unwrap(),
        );
        let (dt, dr) = pose_error(&estimate, &references[k].map_from_laser);
        assert!(
            dt < 0.3 && dr.to_degrees() < 3.0,
            "query {k}: {dt} m, {} deg",
            dr.to_degrees()
        );
    }
}

#[test]
fn mcl_compare_on_a_case_writes_its_table_and_runs() {
    let dir = tempfile::tempdir().unwrap();
    let out = run(&[
        "mcl-compare",
        "--case",
        shared_data().join("cases/intel").to_str().unwrap(),
        "--starts",
        "2",
        "--max-scans",
        "15",
        "--every",
        "100",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(
        table
            .lines()
            .any(|l| l.starts_with("| case intel | 5000 |")),
        "{table}"
    );
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("mcl_compare.json")).unwrap(),
    )
    .unwrap();
    let building = &json["buildings"][0];
    let runs = building["time_to_fix"]["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2);
    assert!(runs.iter().all(|r| r["scans_run"].as_u64().unwrap() <= 15));
    // The single-scan part ran both methods on the same queries.
    let mcl: Vec<u64> = building["single_scan"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["index"].as_u64().unwrap())
        .collect();
    let localizer: Vec<u64> = building["localizer"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["index"].as_u64().unwrap())
        .collect();
    assert!(!mcl.is_empty());
    assert_eq!(mcl, localizer);
    assert_eq!(building["queries_with_odometry"], building["queries"]);
}
