//! The same raw Intel scans read from the real ROS 2 bag and from the CARMEN log: the readers must give
//! the same beams, and the localizer the same answer, whichever file a scan comes from (the README
//! quotes the check of a few hundred scans; this is a slice of it).

use crate::common::shared_data;
use cifloc::io::{self, map_server, ScanRecord};
use cifloc::localizer::{LocalizerConfig, MapIndex, Method};
use std::path::Path;

/// Two scans whose answers differed between the bag and the log before the localizer rounded beam
/// angles (one float32 ulp of angle increment flipped a decision).
const SENSITIVE_SCANS: [usize; 2] = [12330, 12510];

/// Every `every`-th scan of a source, and the sensitive ones.
fn every_nth(path: &Path, topic: Option<&str>, every: usize) -> Vec<ScanRecord> {
    io::open_scans(path, topic)
        .unwrap()
        .map(|r| r.unwrap())
        .filter(|r| r.index % every == 0 || SENSITIVE_SCANS.contains(&r.index))
        .collect()
}

#[test]
fn bag_and_log_give_identical_beams_and_answers() {
    let bag = every_nth(
        &shared_data().join("rosbag2/intel_ros2"),
        Some("/scan"),
        250,
    );
    let log = every_nth(&shared_data().join("slam-benchmark/intel.clf"), None, 250);
    assert_eq!(bag.len(), 13631usize.div_ceil(250) + SENSITIVE_SCANS.len());
    assert_eq!(bag.len(), log.len());
    for (b, l) in bag.iter().zip(&log) {
        let (sb, sl) = (&b.scan, &l.scan);
        assert_eq!(sb.stamp_s, sl.stamp_s, "scan {}", b.index);
        assert_eq!(sb.angle_min_rad, sl.angle_min_rad, "scan {}", b.index);
        // The bag's converter computed pi / 179 in float32 arithmetic, the log reader rounds the
        // float64 value: one float32 ulp apart, which the localizer's canonical angles absorb.
        let ulp = (sl.angle_increment_rad as f32)
            .to_bits()
            .abs_diff((sb.angle_increment_rad as f32).to_bits());
        assert!(ulp <= 1, "scan {}: increments {} ulp apart", b.index, ulp);
        assert_eq!(sb.ranges_m, sl.ranges_m, "scan {}", b.index);
        // The range limits differ (the bag says 0.1-80 m, the log's no-return rule 0-81.825 m) but
        // select the same beams.
        let valid = |s: &cifloc::Scan| {
            (0..s.len())
                .map(|i| s.valid_range(i).is_some())
                .collect::<Vec<_>>()
        };
        assert_eq!(valid(sb), valid(sl), "scan {}", b.index);
    }
    let grid = map_server::read_map(Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/maps/intel.yaml"
    )))
    .unwrap()
    .grid;
    let index = MapIndex::build(&grid, &LocalizerConfig::default()).unwrap();
    let mut localized = 0;
    let compared = bag
        .iter()
        .zip(&log)
        .enumerate()
        .filter(|(k, (b, _))| k % 4 == 0 || SENSITIVE_SCANS.contains(&b.index))
        .map(|(_, pair)| pair);
    for (b, l) in compared {
        let (ab, al) = (
            index.localize(&b.scan, Method::Auto),
            index.localize(&l.scan, Method::Auto),
        );
        assert_eq!(ab.status, al.status, "scan {}", b.index);
        assert_eq!(ab.map_from_laser, al.map_from_laser, "scan {}", b.index);
        assert_eq!(ab.score, al.score, "scan {}", b.index);
        localized += usize::from(ab.map_from_laser.is_some());
    }
    // Not a vacuous comparison of two empty answers.
    assert!(localized >= 5, "only {localized} answers with a pose");
}
