//! The heading prior on real scans: it must keep the true heading and rule out most others.

use crate::common::shared_data;
use cifloc::eval::read_reference_csv;
use cifloc::geometry::heading;
use cifloc::heading_prior::{HeadingPriorConfig, WallDirections};
use cifloc::icp::{IcpConfig, IcpMap};
use cifloc::io::{carmen, map_server};
use cifloc::resample::{ResampleConfig, Resampler};

/// The localizable queries of both cases (396). Measured 2026-12-18 with the defaults: the truth
/// allowed for 290 of 292 (Intel) and 104 of 104 (ACES), a mean of 37 % of the headings allowed.
#[test]
fn the_prior_keeps_the_true_heading_of_real_queries_and_rules_out_most_others() {
    let resampler = Resampler::new(ResampleConfig::default()).unwrap();
    let (mut queries, mut kept, mut share) = (0, 0, 0.0);
    for case in ["intel", "aces"] {
        let dir = shared_data().join("cases").join(case);
        let grid = map_server::read_map(&dir.join("map.yaml")).unwrap().grid;
        let icp = IcpMap::new(grid.occupied_points(), Vec::new(), IcpConfig::default()).unwrap();
        let walls =
            WallDirections::from_normals(icp.normals(), HeadingPriorConfig::default()).unwrap();
        let scans: Vec<_> = carmen::open_laser_scans(&dir.join("queries.clf"))
            .unwrap()
            .map(|r| r.unwrap().scan)
            .collect();
        for r in read_reference_csv(&dir.join("gt.csv"))
            .unwrap()
            .into_iter()
            .filter(|r| r.localizable)
        {
            let scan = scans[r.index].with_canonical_angles();
            let mask = walls.mask(&resampler.resample(&scan));
            queries += 1;
            kept += mask.allows(heading(&r.map_from_laser)) as usize;
            share += mask.share();
        }
    }
    let share = share / queries as f64;
    eprintln!("heading prior: truth kept for {kept} of {queries}, {share:.2} of headings allowed");
    assert_eq!(queries, 396);
    assert!(kept >= 390, "truth kept for {kept} of {queries}");
    assert!(share <= 0.45, "{share:.2} of the headings allowed");
}
