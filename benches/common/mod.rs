//! What the benches share: the sample map and queries shipped in the repo (read with the library's own
//! readers), the tiled maps of the size sweep, and one criterion configuration that keeps every
//! bench short.

use cifloc::io::carmen;
use cifloc::map::OccupancyGrid;
use cifloc::Scan;
use criterion::Criterion;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The sample map (maps/README.md).
pub const MAP: &str = "maps/intel.yaml";
/// The sample queries (scans/README.md).
pub const QUERIES: &str = "scans/intel-queries.clf";

/// The end-to-end and branch-and-bound benches localize every this-many-th query (0, 16, 32): a
/// query that falls back costs about 0.4 s on the Intel map and several times that on the 4x map, and
/// criterion takes at least ten samples.
pub const SLOW_QUERY_STEP: usize = 16;

/// A path inside the repository, independent of the directory `cargo bench` runs in.
pub fn repo_path(relative: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(relative)
}

/// The Intel map. Panics with the reader's message (file and problem) when it cannot be read.
pub fn intel_map() -> OccupancyGrid {
    let path = repo_path(MAP);
    cifloc::io::map_server::read_map(&path)
        .unwrap_or_else(|e| panic!("{e}"))
        .grid
}

/// The 46 Intel queries, in file order.
pub fn intel_queries() -> Vec<Scan> {
    let path = repo_path(QUERIES);
    carmen::open_laser_scans(&path)
        .and_then(|scans| scans.map(|r| r.map(|record| record.scan)).collect())
        .unwrap_or_else(|e| panic!("{e}"))
}

/// Every `step`-th query, starting with the first.
pub fn every(scans: &[Scan], step: usize) -> Vec<Scan> {
    scans.iter().step_by(step).cloned().collect()
}

/// `copies` copies of `grid` side by side along its columns, the first in the original place, so
/// the queries still lie in the first copy (and match every copy equally well).
pub fn tiled(grid: &OccupancyGrid, copies: usize) -> OccupancyGrid {
    let width = grid.width();
    let cells: Vec<i8> = grid
        .cells()
        .chunks_exact(width)
        .flat_map(|row| std::iter::repeat_n(row, copies).flatten().copied())
        .collect();
    let tiled = OccupancyGrid::new(
        width * copies,
        grid.height(),
        grid.resolution_m(),
        *grid.map_from_grid(),
        cells,
    )
    .unwrap_or_else(|e| panic!("tiling the map {copies} times: {e}"));
    let (free, occupied, unknown) = grid.state_counts();
    assert_eq!(
        tiled.state_counts(),
        (copies * free, copies * occupied, copies * unknown)
    );
    tiled
}

/// Queries run on one thread, as EVAL.md times them (and so that the other agents' load on the
/// shared cores disturbs them less).
pub fn use_one_thread() {
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build_global()
        .expect("the benches set rayon's global pool first");
}

/// Ten samples, 1 s warm-up, 3 s measurement: the whole `cargo bench` stays within minutes.
pub fn criterion() -> Criterion {
    Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3))
}
