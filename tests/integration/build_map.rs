//! Map building on the real Intel corrected log: does the map explain scans it never saw?

use crate::common::shared_data;
use cifloc::build_map::{build_map, BuildMapConfig};
use cifloc::io::carmen::open_laser_scans;
use cifloc::io::ScanRecord;

/// EVAL.md's localizable rule, applied to our own map: of the second-half scans placed at their
/// corrected poses, the share whose valid endpoints lie within 0.10 m of an occupied cell for at least
/// 60 %. The foreign builder of ../shared/data/cases/intel reaches 292 / 455 = 64 % on the same scans;
/// a map with smeared or missing walls would fall well below it.
#[test]
fn the_intel_first_half_map_explains_the_second_half() {
    let records: Vec<ScanRecord> =
        open_laser_scans(&shared_data().join("radish-corrected/intel-corrected.log.gz"))
            .unwrap()
            .map(|r| r.unwrap())
            .collect();
    let half = records.len() / 2;
    let posed: Vec<_> = records[..half]
        .iter()
        .map(|r| (r.logged_pose.as_ref().unwrap(), &r.scan))
        .collect();
    let grid = build_map(posed.iter().copied(), &BuildMapConfig::default()).unwrap();
    let field = grid.distance_field();
    let mut localizable = 0;
    for r in &records[half..] {
        let pose = r.logged_pose.unwrap();
        let endpoints = r.scan.endpoints();
        let near = endpoints
            .iter()
            .filter(|(_, p)| field.at_point(&(pose * p)).is_some_and(|d| d <= 0.10))
            .count();
        if endpoints.len() >= 60 && near as f64 >= 0.6 * endpoints.len() as f64 {
            localizable += 1;
        }
    }
    let share = localizable as f64 / (records.len() - half) as f64;
    eprintln!(
        "localizable with our map: {localizable} of {}",
        records.len() - half
    );
    // Measured 296 / 455 = 65 % (2026-12-12); the floor sits below it.
    assert!(
        share > 0.60,
        "only {localizable} of {} second-half scans are explained",
        records.len() - half
    );
    // Walls are thin: occupied cells are a small share of the observed ones.
    let (free, occupied, _) = grid.state_counts();
    assert!(
        (occupied as f64) < 0.08 * (free + occupied) as f64,
        "{occupied} occupied vs {free} free"
    );
}
