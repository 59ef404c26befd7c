//! Exhaustive branch-and-bound correlative scan matching over a whole map (the global fallback).
//!
//! This is Cartographer's `FastCorrelativeScanMatcher2D`, after W. Hess, D. Kohler, H. Rapp and
//! D. Andor, "Real-time loop closure in 2D LIDAR SLAM", ICRA 2016 (section V, Algorithms 2 and 3).
//! The search space is discretised (one cell in translation, one angular step in heading); a pose is
//! scored by the mean of a likelihood grid over the scan's (subsampled) endpoints; the translation
//! space is searched by depth-first branch and bound over a stack of max-pooled grids whose values are
//! upper bounds of every leaf below a node, so the answer equals a brute-force search over the same
//! discretisation ([`BnbMatcher::exhaustive_search`] is that brute force, for tests).
//!
//! ## What a candidate pose means
//! The search runs in the grid frame (the frame of [`OccupancyGrid::map_from_grid`], which may be
//! yawed in the map frame). A candidate is a heading index `k` and a cell `(col, row)`: the laser
//! origin sits at the **centre** of that cell and the laser x axis is at `k * angular_step` from the
//! grid x axis. [`BnbCandidate::map_from_laser`] is that pose carried into the map frame. A scan point
//! counts for the cell of the grid it falls in after the rigid transform (exactly what
//! [`OccupancyGrid::world_to_cell`] returns, up to floating-point ties on cell borders). No sub-cell
//! refinement is done here: ICP downstream does it.
//!
//! ## How more than one candidate is found
//! The verifier downstream needs the runner-up to judge ambiguity, so the search returns up to
//! [`BnbConfig::max_candidates_returned`] poses, defined exactly (and order-independently) as greedy
//! non-maximum suppression over every leaf of the discretisation: candidate 1 is the best leaf,
//! candidate `m` is the best leaf *distinct* (at least `distinct_translation_m` apart **or** at least
//! `distinct_rotation_rad` apart) from candidates `1..m` that also reaches the runner-up floor
//! `max(threshold, min_relative_score * best)`. Pruning against the best score alone (as Hess et
//! al. do) would hide the runner-up, and a top-k of leaves would fill up with the best pose's
//! neighbours. So the one traversal prunes against the runner-up floor of the best leaf found so
//! far and collects every leaf that reaches it; the floor only rises and never passes its final
//! value, so every leaf that can be a candidate is collected, and the greedy rule is applied to
//! them at the end. The price is the nodes whose bound lies between the floor and the best score,
//! hence [`BnbConfig::min_relative_score`].
//!
//! ## Determinism
//! Headings and coarse nodes are spread over rayon's pool with one shared bound. Which nodes a
//! thread expands depends on timing, so the *counters* in [`BnbStats`] may vary with more than one
//! thread, but the *candidates* never do: a node is pruned only when its bound is strictly below
//! the floor (ties are explored), and every comparison uses one total order (score, then heading
//! index, row, column).

use crate::error::ConfigError;
use crate::geometry::{floor_i64, pose2, voxel_filter, Pose2};
use crate::heading_prior::HeadingMask;
use crate::map::{Cell, CellState, DistanceField, OccupancyGrid};
use crate::scan::Scan;
use nalgebra::Point2;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::cmp::Reverse;
use std::f64::consts::PI;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// A stored likelihood: one byte, so the precomputed grids take half the memory (and cache) of
/// `u16`. Measured against `u16` (2026-12-13): the same outcome for every one of the report's 421
/// `auto` queries and every 7th query (203), at 0.7x the search time on the ACES case and 0.67x on
/// the infinite corridor (one thread, `--method bnb`). Sorting each heading's point offsets into
/// memory order gained nothing.
pub type Likelihood = u8;

/// The stored value of probability 1.0 in the likelihood grids.
pub const PROBABILITY_SCALE: Likelihood = Likelihood::MAX;

/// Parameters of the branch-and-bound search. Every field has a default (see [`Default`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BnbConfig {
    /// Half-width [m] of the square translation window around the window centre; `None` searches
    /// every cell of the map (the global case). Default `None`.
    pub linear_window_m: Option<f64>,
    /// Heading step [rad]; `None` derives it from the scan like Cartographer,
    /// `acos(1 - res^2 / (2 r^2))` with `r` the 90th-percentile range of the points used (the step
    /// that moves a point at range `r` by one cell), clamped to
    /// `[angular_step_min_rad, angular_step_max_rad]`. Default 2 deg (fixed).
    pub angular_step_rad: Option<f64>,
    /// Smallest derived heading step [rad]; bounds the work for long-range scans. Default 0.2 deg.
    pub angular_step_min_rad: f64,
    /// Largest derived heading step [rad]; keeps short-range scans from being searched too coarsely
    /// for ICP to converge from the result. Default 1 deg.
    pub angular_step_max_rad: f64,
    /// Number of precomputed grids, widths `1, 2, ..., 2^(depth-1)` cells (Hess et al. use 7).
    /// Deeper trees prune more per node but score looser bounds at the top. Default 6 (the answer
    /// does not depend on it; every 3rd localizable query of the two cases, one thread, CPU time of
    /// the search: depth 5 / 6 / 7 / 8 took a median 80 / 60 / 81 / 106 ms on intel and 410 / 432 /
    /// 494 / 518 ms on aces).
    pub branch_and_bound_depth: u32,
    /// Smallest mean likelihood [0, 1] a candidate must reach. Default 0.55 (Cartographer's global
    /// constraint builder uses 0.6 on its own probability grids; ours are blurred and floor free
    /// space at 0.1, which lowers true-pose scores a little; measured on intel: see tests/bnb.rs).
    pub min_score: f64,
    /// How many distinct candidates to return, best first. Default 8.
    pub max_candidates_returned: usize,
    /// Candidates after the first must also score at least this fraction of the best's score.
    /// Proving that nothing distinct scores above a floor costs a traversal of every node whose
    /// bound reaches it, so the floor sets the price of the runner-up (on intel, a floor of
    /// `min_score` alone cost 1.6x the grid lookups of 0.8, for the same best poses). A runner-up below 0.8 of the best is
    /// no ambiguity a verifier would act on; its absence means "runner-up < 0.8 best". 1 returns the
    /// best only (and ties it). Default 0.8.
    pub min_relative_score: f64,
    /// Two candidates are distinct when their laser origins are at least this far apart [m]...
    /// Default 0.5 m.
    pub distinct_translation_m: f64,
    /// ...or their headings differ by at least this much [rad]. Default 10 deg.
    pub distinct_rotation_rad: f64,
    /// Standard deviation [m] of the Gaussian `exp(-d^2 / (2 sigma^2))` of the distance `d` to the
    /// nearest occupied cell that forms the likelihood grid. One to two cells: the search lands up
    /// to half a cell and half an angular step off the truth, and the blur keeps such points
    /// scoring. Default 0.075 m (intel, every 3rd localizable query: 0.05 -> 88 %, 0.075 -> 91 %,
    /// 0.1 -> 91 % within 0.3 m / 3 deg, 0.1 with ~6 % more work).
    pub blur_sigma_m: f64,
    /// Likelihood floor of known-free cells: a point there contradicts the map, but people and doors
    /// move, so it is not zero. Default 0.1 (Cartographer's minimum probability).
    pub free_probability: f64,
    /// Likelihood floor of unknown cells and of everything outside the grid. Default 0.2: above free
    /// (the map says nothing there, e.g. behind walls or past its edge) but well below `min_score`,
    /// so a placement whose points fall mostly outside the mapped area can never be a candidate.
    /// (0.5, "no information", made half-in-the-void placements near the outer walls compete.)
    pub unknown_probability: f64,
    /// Endpoints farther than this from the laser [m] are not used. Default 30 m.
    pub max_range_m: f64,
    /// Voxel-filter cell [m]: one endpoint (the first in beam order) is kept per square of this
    /// side, so dense near-range returns do not dominate the score and the search is faster.
    /// 0 disables the filter. Default 0.2 m (every 3rd localizable query of the two cases: the same
    /// correct and wrong rates as 0.1 m at 0.6x the search time; 0.3 m kept them too, at 0.4-0.6x).
    pub point_subsample_m: f64,
    /// Scans with fewer usable points than this return no candidate. Default 10.
    pub min_points: usize,
}

impl Default for BnbConfig {
    fn default() -> Self {
        Self {
            linear_window_m: None,
            // ICP refines every candidate, so a fixed step is enough. 1 degree kept the accuracy of the
            // derived step clamped to 0.2..1 degree at 2.5x less time on ACES (every 3rd localizable
            // query of the two cases). 2 degrees, measured in `auto` on the report's 421 queries (two
            // workers, one run each): 81.9 % right / 1.9 % wrong, the same as 1 degree, at 0.61x the
            // median and 0.55x the 95th-percentile time per query; 3 degrees: 81.5 / 2.1 %, 0.47x. On
            // every 7th query instead (203): 83.7 / 3.0 % against 83.3 / 3.0 % for 1 degree.
            angular_step_rad: Some(2.0_f64.to_radians()),
            angular_step_min_rad: 0.2_f64.to_radians(),
            angular_step_max_rad: 1.0_f64.to_radians(),
            branch_and_bound_depth: 6,
            min_score: 0.55,
            max_candidates_returned: 8,
            min_relative_score: 0.8,
            distinct_translation_m: 0.5,
            distinct_rotation_rad: 10.0_f64.to_radians(),
            blur_sigma_m: 0.075,
            free_probability: 0.1,
            unknown_probability: 0.2,
            max_range_m: 30.0,
            point_subsample_m: 0.2,
            min_points: 10,
        }
    }
}

fn config_error(field: &'static str, message: impl Into<String>) -> ConfigError {
    ConfigError {
        field,
        message: message.into(),
    }
}

impl BnbConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if let Some(w) = self.linear_window_m {
            if !(w.is_finite() && w > 0.0) {
                return Err(config_error(
                    "linear_window_m",
                    format!("must be a positive number of metres or absent, got {w}"),
                ));
            }
        }
        let step_ok = |s: f64| s.is_finite() && s > 0.0 && s <= PI / 4.0;
        if let Some(s) = self.angular_step_rad {
            if !step_ok(s) {
                return Err(config_error(
                    "angular_step_rad",
                    format!("must be in (0, pi/4] or absent, got {s}"),
                ));
            }
        }
        if !step_ok(self.angular_step_min_rad) {
            return Err(config_error(
                "angular_step_min_rad",
                format!("must be in (0, pi/4], got {}", self.angular_step_min_rad),
            ));
        }
        if !step_ok(self.angular_step_max_rad)
            || self.angular_step_max_rad < self.angular_step_min_rad
        {
            return Err(config_error(
                "angular_step_max_rad",
                format!(
                    "must be in [angular_step_min_rad, pi/4], got {}",
                    self.angular_step_max_rad
                ),
            ));
        }
        if !(1..=16).contains(&self.branch_and_bound_depth) {
            return Err(config_error(
                "branch_and_bound_depth",
                format!("must be in 1..=16, got {}", self.branch_and_bound_depth),
            ));
        }
        let unit = |v: f64| (0.0..=1.0).contains(&v);
        if !unit(self.min_score) {
            return Err(config_error(
                "min_score",
                format!("must be in [0, 1], got {}", self.min_score),
            ));
        }
        if !unit(self.min_relative_score) {
            return Err(config_error(
                "min_relative_score",
                format!("must be in [0, 1], got {}", self.min_relative_score),
            ));
        }
        if self.max_candidates_returned == 0 {
            return Err(config_error(
                "max_candidates_returned",
                "must be at least 1",
            ));
        }
        if !(self.distinct_translation_m.is_finite() && self.distinct_translation_m >= 0.0) {
            return Err(config_error(
                "distinct_translation_m",
                format!("must be >= 0, got {}", self.distinct_translation_m),
            ));
        }
        if !(self.distinct_rotation_rad.is_finite() && self.distinct_rotation_rad >= 0.0) {
            return Err(config_error(
                "distinct_rotation_rad",
                format!("must be >= 0, got {}", self.distinct_rotation_rad),
            ));
        }
        if !(self.blur_sigma_m.is_finite() && self.blur_sigma_m > 0.0) {
            return Err(config_error(
                "blur_sigma_m",
                format!("must be positive, got {}", self.blur_sigma_m),
            ));
        }
        if !unit(self.free_probability) {
            return Err(config_error(
                "free_probability",
                format!("must be in [0, 1], got {}", self.free_probability),
            ));
        }
        if !unit(self.unknown_probability) {
            return Err(config_error(
                "unknown_probability",
                format!("must be in [0, 1], got {}", self.unknown_probability),
            ));
        }
        if !(self.max_range_m.is_finite() && self.max_range_m > 0.0) {
            return Err(config_error(
                "max_range_m",
                format!("must be positive, got {}", self.max_range_m),
            ));
        }
        if !(self.point_subsample_m.is_finite() && self.point_subsample_m >= 0.0) {
            return Err(config_error(
                "point_subsample_m",
                format!("must be >= 0, got {}", self.point_subsample_m),
            ));
        }
        Ok(())
    }
}

/// One returned pose.
#[derive(Debug, Clone, PartialEq)]
pub struct BnbCandidate {
    /// The laser pose in the map frame: laser origin at the centre of `cell`, heading
    /// `heading_index * angular_step` in the grid frame.
    pub map_from_laser: Pose2,
    /// Mean likelihood of the points used, in [0, 1].
    pub score: f64,
    /// Index of the discretised heading (grid frame).
    pub heading_index: usize,
    /// The grid cell holding the laser origin.
    pub cell: Cell,
}

/// Why a search returned what it did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BnbStatus {
    /// At least one candidate reached the threshold.
    Found,
    /// Nothing reached `max(min_score, initial_bound)`.
    NothingAboveThreshold,
    /// The scan has fewer usable points than `min_points`.
    TooFewPoints,
    /// The translation window does not overlap the grid.
    EmptyWindow,
}

/// Work counters of one search.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BnbStats {
    /// Discretised headings of the search's step over the full turn.
    pub headings: usize,
    /// Of them, those searched (all but the ones a heading prior ruled out).
    pub headings_searched: usize,
    /// Scan points used after range and voxel filtering.
    pub points_used: usize,
    /// Coarsest-level nodes scored (over all headings).
    pub coarse_nodes: u64,
    /// Inner nodes branched into their four children.
    pub nodes_expanded: u64,
    /// Leaves scored on the finest grid.
    pub leaves_scored: u64,
}

/// A search split by a heading prior ([`BnbMatcher::search_split`]): the allowed heading steps
/// searched, the rest left for [`BnbMatcher::search_rest`].
#[derive(Debug)]
pub struct PriorSplit {
    space: SearchSpace,
    /// The leaves the allowed steps accepted.
    leaves: Vec<Node>,
    /// The heading steps left out.
    rest: Vec<usize>,
    within: BnbResult,
}

impl PriorSplit {
    /// The search over the allowed heading steps alone ([`BnbMatcher::search_within`]'s result).
    pub fn within(&self) -> &BnbResult {
        &self.within
    }

    /// The search over the allowed heading steps alone.
    pub fn into_within(self) -> BnbResult {
        self.within
    }

    /// Whether the allowed heading steps were all of them (the first half is the full search).
    pub fn is_complete(&self) -> bool {
        self.rest.is_empty()
    }
}

/// What a search returns.
#[derive(Debug, Clone, PartialEq)]
pub struct BnbResult {
    /// Up to `max_candidates_returned` mutually distinct candidates, best first.
    pub candidates: Vec<BnbCandidate>,
    /// Why the list is what it is.
    pub status: BnbStatus,
    /// The score every candidate reaches: `max(min_score, initial_bound)`.
    pub score_threshold: f64,
    /// The heading step used [rad] (`2 pi / headings`).
    pub angular_step_rad: f64,
    /// Work counters.
    pub stats: BnbStats,
    /// Wall time of the search.
    pub elapsed: Duration,
}

impl BnbResult {
    /// The best candidate, if any.
    pub fn best(&self) -> Option<&BnbCandidate> {
        self.candidates.first()
    }
}

/// One precomputed grid of Hess et al. eq. (14): the value at `(x, y)` is the max of the likelihood
/// grid over `[x, x + w) x [y, y + w)`. It is stored for `x` in `[-(w-1), width)` (and likewise `y`),
/// the only origins whose window touches the map; every other origin reads `outside`.
///
/// One grid per level, not the levels of an origin side by side (so that a node's children would
/// read the cache lines of its own score): interleaved, the search took 1.15x the time on the
/// Intel case and 1.98x on ACES (2026-12-24, alternated in one process). A scan's neighbouring
/// points fall in neighbouring cells, and one level's row shares its cache lines between them.
#[derive(Debug, Clone)]
struct PoolGrid {
    offset: i32,
    width: usize,
    height: usize,
    data: Vec<Likelihood>,
}

impl PoolGrid {
    #[inline]
    fn get(&self, x: i32, y: i32, outside: Likelihood) -> Likelihood {
        // Negative coordinates wrap to huge values and fail the bounds check.
        let xx = x.wrapping_add(self.offset) as u32 as usize;
        let yy = y.wrapping_add(self.offset) as u32 as usize;
        if xx < self.width && yy < self.height {
            self.data[yy * self.width + xx]
        } else {
            outside
        }
    }
}

/// Builds the stack of max-pooled grids of widths `1, 2, ..., 2^(depth-1)` from a base grid
/// (row-major, row 0 first). Level `d` is built from level `d-1` by a max over the four half-width
/// windows that tile its window, which is exact and O(cells) per level (Cartographer uses a sliding
/// window max per row and column instead; the result is the same).
fn build_pyramid(
    base: &[Likelihood],
    width: usize,
    height: usize,
    depth: u32,
    outside: Likelihood,
) -> Vec<PoolGrid> {
    let mut levels = Vec::with_capacity(depth as usize);
    levels.push(PoolGrid {
        offset: 0,
        width,
        height,
        data: base.to_vec(),
    });
    for d in 1..depth {
        let prev = &levels[d as usize - 1];
        let w = 1usize << d;
        let half = (w / 2) as i32;
        let offset = (w - 1) as i32;
        let (pw, ph) = (width + w - 1, height + w - 1);
        let mut data = vec![outside; pw * ph];
        data.par_chunks_mut(pw).enumerate().for_each(|(yy, row)| {
            let y = yy as i32 - offset;
            for (xx, v) in row.iter_mut().enumerate() {
                let x = xx as i32 - offset;
                *v = prev
                    .get(x, y, outside)
                    .max(prev.get(x + half, y, outside))
                    .max(prev.get(x, y + half, outside))
                    .max(prev.get(x + half, y + half, outside));
            }
        });
        levels.push(PoolGrid {
            offset,
            width: pw,
            height: ph,
            data,
        });
    }
    levels
}

/// The coarsest level's values (as [`PoolGrid::get`] reads them, `outside` included) over the
/// grid padded by `reach` cells on every side, with the columns split by their phase modulo the
/// coarse step: `data[(phase * rows + y) * row_len + i]` is the value at column `x_min + i * step +
/// phase`, row `y_min + y`. The coarse nodes of a row lie `step` columns apart, so one scan point's
/// values for a whole row of them are one contiguous run here, and a row's scores are sums of runs
/// that the compiler vectorizes, instead of a scalar read per point and node.
///
/// The same candidates, nodes and leaves for every query. Timed against the node-by-node scores
/// (2026-12-25, znver1, the search alone from no initial bound, alternated query by query in one
/// process): 0.795x the time on every 25th query of the Infinite Corridor, 0.91x on the ACES case,
/// 0.94x on freiburg-079, 0.97x on the Intel case, 1.05x on csail (9 queries); 0.93x over all 172.
/// The long rows of the large maps gain most, and those maps' searches are `auto`'s slowest.
#[derive(Debug, Clone)]
struct CoarsePhases {
    step: i32,
    x_min: i32,
    y_min: i32,
    rows: usize,
    row_len: usize,
    data: Vec<Likelihood>,
}

impl CoarsePhases {
    fn new(
        top: &PoolGrid,
        step: i32,
        width: usize,
        height: usize,
        reach: i32,
        outside: Likelihood,
    ) -> Self {
        let x_min = -(top.offset) - reach;
        let y_min = -(top.offset) - reach;
        let x_span = (width as i32 + reach) - x_min;
        let rows = ((height as i32 + reach) - y_min) as usize;
        // One more run than the span needs, so a run starting at any phase and column holds the
        // whole row of coarse origins.
        let row_len = (x_span / step + 2) as usize;
        let mut data = vec![outside; step as usize * rows * row_len];
        data.par_chunks_mut(rows * row_len)
            .enumerate()
            .for_each(|(phase, plane)| {
                for (y, run) in plane.chunks_mut(row_len).enumerate() {
                    for (i, v) in run.iter_mut().enumerate() {
                        let x = x_min + i as i32 * step + phase as i32;
                        *v = top.get(x, y_min + y as i32, outside);
                    }
                }
            });
        Self {
            step,
            x_min,
            y_min,
            rows,
            row_len,
            data,
        }
    }

    /// The run of `count` values at columns `x, x + step, ...` of row `y` (`None` when it leaves
    /// the stored span).
    #[inline]
    fn run(&self, x: i32, y: i32, count: usize) -> Option<&[Likelihood]> {
        let (dx, dy) = (x - self.x_min, y - self.y_min);
        if dx < 0 || dy < 0 || dy as usize >= self.rows {
            return None;
        }
        let (phase, i) = ((dx % self.step) as usize, (dx / self.step) as usize);
        let start = (phase * self.rows + dy as usize) * self.row_len + i;
        (i + count <= self.row_len).then(|| &self.data[start..start + count])
    }
}

/// A search node: a heading and the cell box `[col, col + 2^level) x [row, row + 2^level)`; `score` is
/// the sum of stored likelihoods (an upper bound of every leaf below it; exact for a leaf).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Node {
    score: u64,
    heading: u32,
    col: i32,
    row: i32,
    level: u8,
}

impl Node {
    /// The total order of the search: higher score first, then lower heading, row, column.
    #[inline]
    fn key(&self) -> (Reverse<u64>, u32, i32, i32) {
        (Reverse(self.score), self.heading, self.row, self.col)
    }
    #[inline]
    fn better_than(&self, other: &Node) -> bool {
        self.key() < other.key()
    }
}

fn best_of(a: Option<Node>, b: Option<Node>) -> Option<Node> {
    match (a, b) {
        (Some(x), Some(y)) => Some(if y.better_than(&x) { y } else { x }),
        (x, None) => x,
        (None, y) => y,
    }
}

/// Everything one search needs besides the matcher.
#[derive(Debug)]
struct SearchSpace {
    /// Per heading, the integer cell offsets of the rotated points from the origin cell.
    offsets: Vec<Vec<(i32, i32)>>,
    /// Per heading, the bounding box `[min dx, max dx, min dy, max dy]` of `offsets`.
    bounds: Vec<[i32; 4]>,
    /// Per level and heading (index `level * headings + heading`), the offsets as linear indices
    /// into that level's storage, for nodes whose points all land inside it.
    linear: Vec<Vec<i32>>,
    col_min: i32,
    col_max: i32,
    row_min: i32,
    row_max: i32,
    angular_step_rad: f64,
    threshold_sum: u64,
    min_relative_score: f64,
    /// Squared distinctness distance in cells^2 and the distinctness angle in heading steps
    /// (a heading difference of `dk` steps is distinct when `dk * step >= distinct_rotation_rad`).
    distinct_cells2: f64,
    distinct_steps: f64,
}

impl SearchSpace {
    fn heading_steps_between(&self, a: u32, b: u32) -> f64 {
        let n = self.offsets.len() as u32;
        let d = a.abs_diff(b) % n;
        d.min(n - d) as f64
    }

    /// Whether two leaves are *not* distinct: closer than the distinctness distance and angle.
    fn same_place(&self, a: &Node, b: &Node) -> bool {
        if self.heading_steps_between(a.heading, b.heading) >= self.distinct_steps {
            return false;
        }
        let dc = (a.col - b.col) as f64;
        let dr = (a.row - b.row) as f64;
        dc * dc + dr * dr < self.distinct_cells2
    }

    fn distinct_from_all(&self, leaf: &Node, picks: &[Node]) -> bool {
        !picks.iter().any(|p| self.same_place(leaf, p))
    }

    /// The score sum every candidate after the first must reach.
    fn runner_up_floor(&self, best_sum: u64) -> u64 {
        let relative = (self.min_relative_score * best_sum as f64 - 1e-6)
            .ceil()
            .max(0.0) as u64;
        self.threshold_sum.max(relative)
    }

    /// Greedy non-maximum suppression: appends to `picks` each leaf of the sorted `leaves` that is
    /// distinct from every pick so far, until there are `max` picks.
    fn greedy_distinct(&self, leaves: &[Node], picks: &mut Vec<Node>, max: usize) {
        for leaf in leaves {
            if picks.len() >= max {
                break;
            }
            if self.distinct_from_all(leaf, picks) {
                picks.push(*leaf);
            }
        }
    }
}

/// Per-thread state of the traversal.
#[derive(Default)]
struct Local {
    best: Option<Node>,
    /// Leaves that reached the bound when scored.
    accepted: Vec<Node>,
    kept_after_cleanup: usize,
    nodes_expanded: u64,
    leaves_scored: u64,
}

impl Local {
    fn merge(mut self, other: Local) -> Local {
        self.best = best_of(self.best, other.best);
        self.accepted.extend(other.accepted);
        self.nodes_expanded += other.nodes_expanded;
        self.leaves_scored += other.leaves_scored;
        self
    }
}

/// What one traversal shares between threads.
struct Pass<'a> {
    space: &'a SearchSpace,
    bound: &'a AtomicU64,
}

impl Pass<'_> {
    fn offer(&self, leaf: Node, st: &mut Local) {
        let bound = self.bound.load(Ordering::Relaxed);
        if leaf.score < bound {
            return;
        }
        st.accepted.push(leaf);
        if st.best.is_none_or(|b| leaf.better_than(&b)) {
            st.best = Some(leaf);
            self.bound
                .fetch_max(self.space.runner_up_floor(leaf.score), Ordering::Relaxed);
        }
        // Keep the collection small: what is below the floor now can never come back.
        if st.accepted.len() >= 2 * st.kept_after_cleanup + 4096 {
            let floor = self.bound.load(Ordering::Relaxed);
            st.accepted.retain(|l| l.score >= floor);
            st.kept_after_cleanup = st.accepted.len();
        }
    }
}

/// A map prepared for branch-and-bound search: built once per map, immutable, shareable across
/// threads.
#[derive(Debug, Clone)]
pub struct BnbMatcher {
    config: BnbConfig,
    width: usize,
    height: usize,
    resolution_m: f64,
    map_from_grid: Pose2,
    outside: Likelihood,
    /// `levels[d]` is the max-pooled grid of width `2^d`; `levels[0]` is the likelihood grid.
    levels: Vec<PoolGrid>,
    /// The coarsest level by column phase, for scoring the coarse nodes a row at a time.
    coarse_phases: CoarsePhases,
}

impl BnbMatcher {
    /// Validates `config` and precomputes the likelihood grid and its max-pooled stack.
    ///
    /// Likelihood of a cell: `max(floor, exp(-d^2 / (2 sigma^2)))` with `d` the distance to the
    /// nearest occupied cell centre and `floor` = 1 (occupied), `free_probability` or
    /// `unknown_probability`; stored as one byte (1.0 = [`PROBABILITY_SCALE`]). A blurred likelihood
    /// field rather than Cartographer's raw submap probabilities, because our map is a thresholded
    /// trinary image: without blur a half-cell offset would drop a wall point from 1 to the floor.
    pub fn new(grid: &OccupancyGrid, config: &BnbConfig) -> Result<BnbMatcher, ConfigError> {
        Self::with_field(grid, &grid.distance_field(), config)
    }

    /// [`BnbMatcher::new`] with `grid`'s distance field already computed (`grid.distance_field()`),
    /// which the map index shares between the parts it builds.
    pub(crate) fn with_field(
        grid: &OccupancyGrid,
        field: &DistanceField,
        config: &BnbConfig,
    ) -> Result<BnbMatcher, ConfigError> {
        config.validate()?;
        debug_assert_eq!(field.distances_m().len(), grid.cells().len());
        let quantise =
            |p: f64| (p.clamp(0.0, 1.0) * PROBABILITY_SCALE as f64).round() as Likelihood;
        let inv_two_sigma2 = 1.0 / (2.0 * config.blur_sigma_m * config.blur_sigma_m);
        let base: Vec<Likelihood> = grid
            .cells()
            .iter()
            .zip(field.distances_m())
            .map(|(&v, &d)| {
                let floor = match OccupancyGrid::classify(v) {
                    CellState::Occupied => 1.0,
                    CellState::Free => config.free_probability,
                    CellState::Unknown => config.unknown_probability,
                };
                let d = d as f64;
                let hit = if d.is_finite() {
                    (-d * d * inv_two_sigma2).exp()
                } else {
                    0.0
                };
                quantise(floor.max(hit))
            })
            .collect();
        let outside = quantise(config.unknown_probability);
        let levels = build_pyramid(
            &base,
            grid.width(),
            grid.height(),
            config.branch_and_bound_depth,
            outside,
        );
        let top = levels.last().expect("the depth is at least 1");
        // Points beyond `max_range_m` are not used, so none lands farther than this from its node's
        // origin. Capped at the map's larger side, so a long range cannot make the copy huge (rows
        // with points beyond it are scored node by node).
        let step = 1i32 << (levels.len() - 1);
        let longer_side = grid.width().max(grid.height()) as f64;
        let reach =
            ((config.max_range_m / grid.resolution_m()).ceil() + 2.0).min(longer_side) as i32;
        let coarse_phases =
            CoarsePhases::new(top, step, grid.width(), grid.height(), reach, outside);
        Ok(BnbMatcher {
            config: config.clone(),
            width: grid.width(),
            height: grid.height(),
            resolution_m: grid.resolution_m(),
            map_from_grid: *grid.map_from_grid(),
            outside,
            levels,
            coarse_phases,
        })
    }

    /// The configuration the matcher was built with.
    pub fn config(&self) -> &BnbConfig {
        &self.config
    }

    /// Bytes held by the precomputed grids.
    pub fn memory_bytes(&self) -> usize {
        let cells: usize =
            self.levels.iter().map(|l| l.data.len()).sum::<usize>() + self.coarse_phases.data.len();
        cells * std::mem::size_of::<Likelihood>()
    }

    /// The likelihood [0, 1] of one cell of the finest grid (outside the grid: the unknown floor).
    pub fn likelihood(&self, col: i64, row: i64) -> f64 {
        let v = if col < 0 || row < 0 || col >= self.width as i64 || row >= self.height as i64 {
            self.outside
        } else {
            self.levels[0].data[row as usize * self.width + col as usize]
        };
        v as f64 / PROBABILITY_SCALE as f64
    }

    /// The search's score of a given pose: the mean finest-level likelihood of the scan's points
    /// (from [`scan_points`](Self::scan_points)) placed by `map_from_laser`, in [0, 1]. Lets another
    /// path's answer seed `initial_bound` in this search's own units.
    pub fn score_pose(&self, points: &[Point2<f64>], map_from_laser: &Pose2) -> f64 {
        if points.is_empty() {
            return 0.0;
        }
        let grid_from_laser = self.map_from_grid.inverse() * map_from_laser;
        let sum: f64 = points
            .iter()
            .map(|p| {
                let q = grid_from_laser * p;
                let col = floor_i64(q.x / self.resolution_m);
                let row = floor_i64(q.y / self.resolution_m);
                self.likelihood(col, row)
            })
            .sum();
        sum / points.len() as f64
    }

    /// The scan points used (laser frame): valid endpoints within `max_range_m`, voxel-filtered.
    pub fn scan_points(&self, scan: &Scan) -> Vec<Point2<f64>> {
        let in_range = scan
            .endpoints()
            .into_iter()
            .map(|(_, p)| p)
            .filter(|p| p.coords.norm() <= self.config.max_range_m);
        voxel_filter(in_range, self.config.point_subsample_m)
    }

    /// The heading step used for these laser-frame points [rad], before rounding to `2 pi / n`.
    pub fn angular_step_for(&self, points: &[Point2<f64>]) -> f64 {
        if let Some(step) = self.config.angular_step_rad {
            return step;
        }
        let mut ranges: Vec<f64> = points.iter().map(|p| p.coords.norm()).collect();
        let (lo, hi) = (
            self.config.angular_step_min_rad,
            self.config.angular_step_max_rad,
        );
        if ranges.is_empty() {
            return hi;
        }
        ranges.sort_by(f64::total_cmp);
        let r = ranges[((ranges.len() - 1) as f64 * 0.9).round() as usize];
        if r <= 0.0 {
            return hi;
        }
        // Hess et al. eq. (7): the step that moves a point at range r by at most one cell.
        let res = self.resolution_m;
        let step = (1.0 - res * res / (2.0 * r * r)).clamp(-1.0, 1.0).acos();
        step.clamp(lo, hi)
    }

    /// Searches the whole map (or, when `linear_window_m` is set, the window around the grid's
    /// centre) for the laser pose of `scan`. `initial_bound` (e.g. the fast path's best score) raises
    /// the acceptance threshold to `max(min_score, initial_bound)`: the search then only looks for
    /// something at least that good and prunes from the start.
    pub fn search(&self, scan: &Scan, initial_bound: Option<f64>) -> BnbResult {
        self.search_around(scan, &self.centre(), initial_bound)
    }

    /// Like [`search`](Self::search), with the translation window (if `linear_window_m` is set)
    /// centred on the map-frame point `centre_map`.
    pub fn search_around(
        &self,
        scan: &Scan,
        centre_map: &Point2<f64>,
        initial_bound: Option<f64>,
    ) -> BnbResult {
        let started = Instant::now();
        let (space, result) = self.begin(scan, centre_map, initial_bound, started);
        let mut result = match result {
            Ok(result) => result,
            Err(done) => return done,
        };
        let steps = (0..space.offsets.len()).collect();
        let mut leaves = self.search_steps(&space, steps, space.threshold_sum, &mut result.stats);
        self.finish(&space, &mut leaves, result, started)
    }

    /// Like [`search`](Self::search), over the heading steps `headings` may allow only (any
    /// heading within half a step allowed, [`HeadingMask::allows_any`]): the full search's
    /// discretisation with the other steps left out.
    pub fn search_within(
        &self,
        scan: &Scan,
        initial_bound: Option<f64>,
        headings: &HeadingMask,
    ) -> BnbResult {
        self.search_split(scan, initial_bound, headings)
            .into_within()
    }

    /// The map-frame centre of the grid.
    fn centre(&self) -> Point2<f64> {
        let centre = Point2::new(
            self.width as f64 * self.resolution_m / 2.0,
            self.height as f64 * self.resolution_m / 2.0,
        );
        self.map_from_grid * centre
    }

    /// The first half of a search split by a heading prior: the heading steps `headings` may allow
    /// ([`search_within`](Self::search_within)'s result, [`PriorSplit::within`]), with what
    /// [`search_rest`](Self::search_rest) needs to complete it to the full search.
    pub fn search_split(
        &self,
        scan: &Scan,
        initial_bound: Option<f64>,
        headings: &HeadingMask,
    ) -> PriorSplit {
        let started = Instant::now();
        let (space, within) = self.begin(scan, &self.centre(), initial_bound, started);
        let mut within = match within {
            Ok(within) => within,
            Err(within) => {
                return PriorSplit {
                    space,
                    leaves: Vec::new(),
                    rest: Vec::new(),
                    within,
                }
            }
        };
        let steps = self.searched_headings(&space, headings, true);
        let rest = self.searched_headings(&space, headings, false);
        let mut leaves = self.search_steps(&space, steps, space.threshold_sum, &mut within.stats);
        // The leaves `finish` keeps (sorted, best first, none under this half's runner-up floor)
        // hold every one the whole search can pick: its floor is at least this half's.
        let within = self.finish(&space, &mut leaves, within, started);
        PriorSplit {
            space,
            leaves,
            rest,
            within,
        }
    }

    /// Completes a split search: the heading steps the first half left out, searched from the
    /// runner-up floor of the first half's best (no leaf under it can be a candidate of the
    /// whole), and the candidates picked from the leaves of both. The result is the full
    /// search's ([`search`](Self::search) with the same bound), its counters the two halves'.
    pub fn search_rest(&self, split: PriorSplit) -> BnbResult {
        let started = Instant::now();
        let PriorSplit {
            space,
            mut leaves,
            rest,
            within,
        } = split;
        let mut result = within;
        if space.offsets.is_empty() {
            return result;
        }
        let floor = leaves.first().map_or(space.threshold_sum, |best| {
            space.runner_up_floor(best.score)
        });
        let more = self.search_steps(&space, rest, floor, &mut result.stats);
        leaves.extend(more);
        let first_half = result.elapsed;
        let mut result = self.finish(&space, &mut leaves, result, started);
        result.elapsed += first_half;
        result
    }

    /// Coarse level and traversal over the heading steps `steps` from the acceptance threshold
    /// `threshold_sum` (at least the space's): the leaves accepted, the counters added to `stats`.
    fn search_steps(
        &self,
        space: &SearchSpace,
        steps: Vec<usize>,
        threshold_sum: u64,
        stats: &mut BnbStats,
    ) -> Vec<Node> {
        let top_level = self.levels.len() - 1;
        let step = 1i32 << top_level;
        // Score the coarsest level for every heading (Hess et al. Algorithm 3, the initial set C_0):
        // each node's bound covers a 2^(depth-1)-cell square of origins.
        let coarse_count = AtomicU64::new(0);
        stats.headings_searched += steps.len();
        let mut coarse: Vec<Node> = steps
            .into_par_iter()
            .flat_map_iter(|h| {
                let mut nodes = Vec::new();
                let (mut acc, mut sums) = (Vec::new(), Vec::new());
                let mut row = space.row_min;
                while row <= space.row_max {
                    self.coarse_row(space, h, row, (&mut acc, &mut sums));
                    for (k, &score) in sums.iter().enumerate() {
                        if score >= threshold_sum {
                            nodes.push(Node {
                                score,
                                heading: h as u32,
                                col: space.col_min + k as i32 * step,
                                row,
                                level: top_level as u8,
                            });
                        }
                    }
                    row += step;
                }
                let cols = (space.col_max - space.col_min) / step + 1;
                let rows = (space.row_max - space.row_min) / step + 1;
                coarse_count.fetch_add((cols * rows) as u64, Ordering::Relaxed);
                nodes
            })
            .collect();
        coarse.sort_unstable_by_key(Node::key);
        stats.coarse_nodes += coarse_count.into_inner();

        // One traversal (Hess et al. Algorithm 3, depth first from the sorted coarse nodes) that
        // prunes against the runner-up floor of the best leaf found so far instead of the best
        // itself, and collects every leaf reaching that floor. The floor only rises and never
        // passes the final one, so every leaf reaching the final floor is collected: the best and
        // the greedy list of distinct runner-ups are then exact.
        let bound = AtomicU64::new(threshold_sum);
        let local = self.traverse(space, &coarse, &bound);
        stats.nodes_expanded += local.nodes_expanded;
        stats.leaves_scored += local.leaves_scored;
        local.accepted
    }

    /// The brute-force reference: scores every leaf of the same discretisation and applies the same
    /// greedy distinctness rule. O(headings x cells x points): for tests on small maps only.
    pub fn exhaustive_search(&self, scan: &Scan, initial_bound: Option<f64>) -> BnbResult {
        self.exhaustive_within(scan, initial_bound, &HeadingMask::all())
    }

    /// The brute-force reference of [`search_within`](Self::search_within).
    pub fn exhaustive_within(
        &self,
        scan: &Scan,
        initial_bound: Option<f64>,
        headings: &HeadingMask,
    ) -> BnbResult {
        let started = Instant::now();
        let (space, result) = self.begin(scan, &self.centre(), initial_bound, started);
        let mut result = match result {
            Ok(result) => result,
            Err(done) => return done,
        };
        let searched = self.searched_headings(&space, headings, true);
        result.stats.headings_searched = searched.len();
        result.stats.leaves_scored = (searched.len() as u64)
            * ((space.col_max - space.col_min + 1) as u64)
            * ((space.row_max - space.row_min + 1) as u64);
        let mut leaves: Vec<Node> = searched
            .into_par_iter()
            .flat_map_iter(|h| {
                let mut out = Vec::new();
                for row in space.row_min..=space.row_max {
                    for col in space.col_min..=space.col_max {
                        let score = self.score(&space, 0, h, col, row);
                        if score >= space.threshold_sum {
                            out.push(Node {
                                score,
                                heading: h as u32,
                                col,
                                row,
                                level: 0,
                            });
                        }
                    }
                }
                out
            })
            .collect();
        self.finish(&space, &mut leaves, result, started)
    }

    /// The heading steps of `space` that `headings` may allow (`inside`), or the others: a grid
    /// heading `h * step` is the laser's map heading `h * step + yaw`, allowed when any heading
    /// within half a step of it is.
    fn searched_headings(
        &self,
        space: &SearchSpace,
        headings: &HeadingMask,
        inside: bool,
    ) -> Vec<usize> {
        let yaw = self.map_from_grid.rotation.angle();
        let step = space.angular_step_rad;
        (0..space.offsets.len())
            .filter(|&h| headings.allows_any(yaw + (h as f64 - 0.5) * step, step) == inside)
            .collect()
    }

    /// Shared end of both searches: the best leaf, then the best distinct ones above the runner-up
    /// floor, best first.
    fn finish(
        &self,
        space: &SearchSpace,
        leaves: &mut Vec<Node>,
        mut result: BnbResult,
        started: Instant,
    ) -> BnbResult {
        leaves.sort_unstable_by_key(Node::key);
        let mut picks: Vec<Node> = leaves.first().copied().into_iter().collect();
        if let Some(best) = picks.first() {
            let floor = space.runner_up_floor(best.score);
            leaves.retain(|l| l.score >= floor);
            space.greedy_distinct(leaves, &mut picks, self.config.max_candidates_returned);
        }
        result.candidates = picks.iter().map(|n| self.candidate(space, n)).collect();
        result.status = if result.candidates.is_empty() {
            BnbStatus::NothingAboveThreshold
        } else {
            BnbStatus::Found
        };
        result.elapsed = started.elapsed();
        result
    }

    /// The start shared by every search: its space ([`prepare`](Self::prepare)) and its empty
    /// result, `Ok` to search from, or `Err` already finished (timed from `started`) when there is
    /// nothing to search.
    fn begin(
        &self,
        scan: &Scan,
        centre_map: &Point2<f64>,
        initial_bound: Option<f64>,
        started: Instant,
    ) -> (SearchSpace, Result<BnbResult, BnbResult>) {
        let (space, status) = self.prepare(scan, centre_map, initial_bound);
        let mut result = self.empty_result(&space, status);
        if status.is_some() {
            result.elapsed = started.elapsed();
            return (space, Err(result));
        }
        (space, Ok(result))
    }

    /// Points, headings, window and threshold of one search; `Some(status)` when there is nothing
    /// to search.
    fn prepare(
        &self,
        scan: &Scan,
        centre_map: &Point2<f64>,
        initial_bound: Option<f64>,
    ) -> (SearchSpace, Option<BnbStatus>) {
        let points = self.scan_points(scan);
        let raw_step = self.angular_step_for(&points);
        let n = ((2.0 * PI / raw_step).ceil() as usize).max(1);
        let angular_step_rad = 2.0 * PI / n as f64;
        let threshold = self
            .config
            .min_score
            .max(initial_bound.unwrap_or(f64::NEG_INFINITY));
        let threshold_sum =
            (threshold.max(0.0) * points.len() as f64 * PROBABILITY_SCALE as f64 - 1e-6).ceil();
        let res = self.resolution_m;
        let distinct_cells = self.config.distinct_translation_m / res;
        let mut space = SearchSpace {
            offsets: Vec::new(),
            bounds: Vec::new(),
            linear: Vec::new(),
            col_min: 0,
            col_max: self.width as i32 - 1,
            row_min: 0,
            row_max: self.height as i32 - 1,
            angular_step_rad,
            threshold_sum: threshold_sum.max(0.0) as u64,
            min_relative_score: self.config.min_relative_score,
            distinct_cells2: distinct_cells * distinct_cells,
            distinct_steps: self.config.distinct_rotation_rad / angular_step_rad,
        };
        if let Some(w) = self.config.linear_window_m {
            let c = self.map_from_grid.inverse_transform_point(centre_map);
            let (cc, cr) = ((c.x / res).floor(), (c.y / res).floor());
            let half = (w / res).ceil();
            let clamp = |v: f64| v.clamp(i32::MIN as f64 / 2.0, i32::MAX as f64 / 2.0) as i32;
            space.col_min = space.col_min.max(clamp(cc - half));
            space.col_max = space.col_max.min(clamp(cc + half));
            space.row_min = space.row_min.max(clamp(cr - half));
            space.row_max = space.row_max.min(clamp(cr + half));
        }
        if points.len() < self.config.min_points.max(1) {
            return (space, Some(BnbStatus::TooFewPoints));
        }
        if space.col_min > space.col_max || space.row_min > space.row_max {
            return (space, Some(BnbStatus::EmptyWindow));
        }
        // The rotated point lands in cell floor(R p / res + 0.5) relative to the origin cell, because
        // the origin is the cell centre (Hess et al. discretise the same way: the rotated scan is
        // rasterised once per heading, translations are then integer cell shifts).
        space.offsets = (0..n)
            .map(|k| {
                let (s, c) = (k as f64 * angular_step_rad).sin_cos();
                points
                    .iter()
                    .map(|p| {
                        let x = (c * p.x - s * p.y) / res + 0.5;
                        let y = (s * p.x + c * p.y) / res + 0.5;
                        (x.floor() as i32, y.floor() as i32)
                    })
                    .collect()
            })
            .collect();
        space.bounds = space
            .offsets
            .iter()
            .map(|o| {
                o.iter().fold(
                    [i32::MAX, i32::MIN, i32::MAX, i32::MIN],
                    |[x0, x1, y0, y1], &(x, y)| [x0.min(x), x1.max(x), y0.min(y), y1.max(y)],
                )
            })
            .collect();
        space.linear = self
            .levels
            .iter()
            .flat_map(|g| {
                space.offsets.iter().map(move |o| {
                    o.iter()
                        .map(|&(x, y)| y * g.width as i32 + x)
                        .collect::<Vec<i32>>()
                })
            })
            .collect();
        (space, None)
    }

    fn empty_result(&self, space: &SearchSpace, status: Option<BnbStatus>) -> BnbResult {
        let threshold_sum = space.threshold_sum;
        let points = space.offsets.first().map_or(0, Vec::len);
        BnbResult {
            candidates: Vec::new(),
            status: status.unwrap_or(BnbStatus::NothingAboveThreshold),
            score_threshold: if points == 0 {
                self.config.min_score
            } else {
                threshold_sum as f64 / (points as f64 * PROBABILITY_SCALE as f64)
            },
            angular_step_rad: space.angular_step_rad,
            stats: BnbStats {
                headings: space.offsets.len(),
                headings_searched: 0,
                points_used: points,
                ..BnbStats::default()
            },
            elapsed: Duration::ZERO,
        }
    }

    fn candidate(&self, space: &SearchSpace, node: &Node) -> BnbCandidate {
        let res = self.resolution_m;
        let grid_from_laser = pose2(
            (node.col as f64 + 0.5) * res,
            (node.row as f64 + 0.5) * res,
            node.heading as f64 * space.angular_step_rad,
        );
        let points = space.offsets[0].len() as f64;
        BnbCandidate {
            map_from_laser: self.map_from_grid * grid_from_laser,
            score: node.score as f64 / (points * PROBABILITY_SCALE as f64),
            heading_index: node.heading as usize,
            cell: Cell {
                col: node.col as usize,
                row: node.row as usize,
            },
        }
    }

    /// The coarsest level's scores ([`score`](Self::score) at the top level) of the nodes of one row
    /// of heading `heading`, origins `col_min, col_min + step, ...` up to `col_max`, into `sums`
    /// (`acc` is scratch). A point's values for the whole row are one run of [`CoarsePhases`], added
    /// at once. Where a point lands beyond the runs' reach (only on a map whose larger side is
    /// shorter than `max_range_m`) the row is scored node by node instead.
    fn coarse_row(
        &self,
        space: &SearchSpace,
        heading: usize,
        row: i32,
        (acc, sums): (&mut Vec<u32>, &mut Vec<u64>),
    ) {
        let phases = &self.coarse_phases;
        let count = ((space.col_max - space.col_min) / phases.step + 1) as usize;
        let offsets = &space.offsets[heading];
        acc.clear();
        acc.resize(count, 0);
        sums.clear();
        // Sums in 32 bits (vectorized four at a time): at most 255 per point.
        let mut in_runs = offsets.len() <= (u32::MAX / PROBABILITY_SCALE as u32) as usize;
        if in_runs {
            for &(dx, dy) in offsets {
                let Some(run) = phases.run(space.col_min + dx, row + dy, count) else {
                    in_runs = false;
                    break;
                };
                for (sum, &v) in acc.iter_mut().zip(run) {
                    *sum += v as u32;
                }
            }
        }
        if in_runs {
            sums.extend(acc.iter().map(|&s| s as u64));
        } else {
            let top = self.levels.len() - 1;
            sums.extend((0..count).map(|k| {
                let col = space.col_min + k as i32 * phases.step;
                self.score(space, top, heading, col, row)
            }));
        }
    }

    /// Sum of the level-`level` grid over the shifted points: Hess et al. eq. (12) for a leaf
    /// (level 0) and the bound of eq. (13)-(15) for an inner node. 75 % of the samples of a profiled
    /// `--method bnb` run over the ACES case's queries, indexing included. Stopping a sum once the points left cannot lift it to the floor (checked
    /// every 16 points; the same candidates) fired for 33-75 % of the nodes per level but skipped
    /// only 7-18 points of each, and the search took the same time (1.02x, 2026-12-17).
    ///
    /// [`score_shifted`](Self::score_shifted) with the one shift `(0, 0)` computes the same sum.
    /// This one-node loop stays apart from it: it is the reference the unit test checks the shifted
    /// sums against, and the one-shift call is no faster (2026-12-24, alternated by query, the
    /// search alone: 1.006x Intel case, 1.018x ACES case, 0.987x 4 freiburg-campus queries).
    #[inline]
    fn score(&self, space: &SearchSpace, level: usize, heading: usize, col: i32, row: i32) -> u64 {
        let grid = &self.levels[level];
        let [x0, x1, y0, y1] = space.bounds[heading];
        let (x, y) = (col + grid.offset, row + grid.offset);
        let (w, h) = (grid.width as i32, grid.height as i32);
        if x + x0 >= 0 && y + y0 >= 0 && x + x1 < w && y + y1 < h {
            // Every point lands inside the stored grid: no per-point bounds logic.
            let base = y * w + x;
            space.linear[level * space.offsets.len() + heading]
                .iter()
                .map(|&o| grid.data[(base + o) as usize] as u64)
                .sum()
        } else {
            space.offsets[heading]
                .iter()
                .map(|&(dx, dy)| grid.get(col + dx, row + dy, self.outside) as u64)
                .sum()
        }
    }

    /// The sums of [`score`](Self::score) for the `N` nodes at `level` whose origins are `(col, row)`
    /// shifted by each of `shifts` (cells, none negative), in one pass over the points: a point's
    /// `N` cells are read together, near each other in the grid and so in few cache lines, where
    /// `N` passes read each line again after the other points' lines may have pushed it out.
    ///
    /// The four children of a node scored this way, against one at a time (2026-12-24, the search
    /// alone from no initial bound, one thread, alternated query by query in one process, every
    /// candidate and node and leaf count the same), the nodes whose points fall partly outside the
    /// grid scored together too: 0.84x the time on every 2nd query of the two cases (Intel 0.85x,
    /// ACES 0.84x); on every 20th query of four corrected logs 0.91x (Infinite Corridor), 0.90x
    /// (csail), 0.84x (freiburg-079) and 0.93x (4 queries of freiburg-campus).
    ///
    /// The coarsest level's nodes in runs of four along a row this way too: a further 0.97x on the
    /// cases, but 1.04x on the corridor and 1.76x on the campus (against none fused there; its
    /// rows are 5.5 thousand cells long, but why the runs lose there was not found). Not taken.
    #[inline]
    fn score_shifted<const N: usize>(
        &self,
        space: &SearchSpace,
        level: usize,
        heading: usize,
        (col, row): (i32, i32),
        shifts: [(i32, i32); N],
    ) -> [u64; N] {
        let grid = &self.levels[level];
        let [x0, x1, y0, y1] = space.bounds[heading];
        let (x, y) = (col + grid.offset, row + grid.offset);
        let (w, h) = (grid.width as i32, grid.height as i32);
        let reach_x = shifts.iter().map(|s| s.0).max().unwrap_or(0);
        let reach_y = shifts.iter().map(|s| s.1).max().unwrap_or(0);
        let linear = shifts.map(|(dc, dr)| (dr * w + dc) as usize);
        let mut sums = [0u64; N];
        if x + x0 >= 0 && y + y0 >= 0 && x + reach_x + x1 < w && y + reach_y + y1 < h {
            // Every point of every node lands inside the stored grid.
            let base = y * w + x;
            for &o in &space.linear[level * space.offsets.len() + heading] {
                let i = (base + o) as usize;
                for (sum, &shift) in sums.iter_mut().zip(&linear) {
                    *sum += grid.data[i + shift] as u64;
                }
            }
        } else {
            let outside = self.outside;
            for &(dx, dy) in &space.offsets[heading] {
                let (gx, gy) = (x + dx, y + dy);
                if gx >= 0 && gy >= 0 && gx + reach_x < w && gy + reach_y < h {
                    let i = (gy * w + gx) as usize;
                    for (sum, &shift) in sums.iter_mut().zip(&linear) {
                        *sum += grid.data[i + shift] as u64;
                    }
                } else {
                    for (sum, (dc, dr)) in sums.iter_mut().zip(shifts) {
                        *sum += grid.get(col + dx + dc, row + dy + dr, outside) as u64;
                    }
                }
            }
        }
        sums
    }

    /// One parallel traversal of the tree from the sorted coarse nodes; `bound` is the runner-up
    /// floor, raised as better leaves are found.
    fn traverse(&self, space: &SearchSpace, coarse: &[Node], bound: &AtomicU64) -> Local {
        let pass = Pass { space, bound };
        coarse
            .par_iter()
            .fold(Local::default, |mut st, node| {
                if node.score >= bound.load(Ordering::Relaxed) {
                    if node.level == 0 {
                        pass.offer(*node, &mut st);
                    } else {
                        self.branch(&pass, *node, &mut st);
                    }
                }
                st
            })
            .reduce(Local::default, Local::merge)
    }

    /// Hess et al. Algorithm 3, depth first: split a node into its (up to) four children one level
    /// finer, score them, and descend best first, stopping as soon as a child's bound falls below
    /// the best leaf found so far (strictly below: equal scores may still win on the tie-break).
    fn branch(&self, pass: &Pass, node: Node, st: &mut Local) {
        let space = pass.space;
        st.nodes_expanded += 1;
        let level = node.level - 1;
        let half = 1i32 << level;
        let mut children = [node; 4];
        let mut count = 0;
        let shifts = [(0, 0), (half, 0), (0, half), (half, half)];
        if node.col + half <= space.col_max && node.row + half <= space.row_max {
            let (origin, heading) = ((node.col, node.row), node.heading as usize);
            let scores = self.score_shifted(space, level as usize, heading, origin, shifts);
            for (k, (score, (dc, dr))) in scores.into_iter().zip(shifts).enumerate() {
                children[k] = Node {
                    score,
                    heading: node.heading,
                    col: node.col + dc,
                    row: node.row + dr,
                    level,
                };
            }
            count = 4;
            if level == 0 {
                st.leaves_scored += 4;
            }
        } else {
            // At the window's far edges: only the children inside it.
            for (dc, dr) in shifts {
                let (col, row) = (node.col + dc, node.row + dr);
                if col > space.col_max || row > space.row_max {
                    continue;
                }
                let score = self.score(space, level as usize, node.heading as usize, col, row);
                children[count] = Node {
                    score,
                    heading: node.heading,
                    col,
                    row,
                    level,
                };
                count += 1;
                if level == 0 {
                    st.leaves_scored += 1;
                }
            }
        }
        let children = &mut children[..count];
        children.sort_unstable_by_key(Node::key);
        for child in children.iter() {
            if child.score < pass.bound.load(Ordering::Relaxed) {
                break;
            }
            if level == 0 {
                pass.offer(*child, st);
            } else {
                self.branch(pass, *child, st);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn pooled_grids_equal_brute_force_window_max() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let (w, h, depth, outside) = (37usize, 23usize, 5u32, 177 as Likelihood);
        let base: Vec<Likelihood> = (0..w * h)
            .map(|_| rng.random_range(0..=PROBABILITY_SCALE))
            .collect();
        let levels = build_pyramid(&base, w, h, depth, outside);
        assert_eq!(levels.len(), depth as usize);
        let at = |x: i32, y: i32| {
            if x < 0 || y < 0 || x >= w as i32 || y >= h as i32 {
                outside
            } else {
                base[y as usize * w + x as usize]
            }
        };
        for (d, level) in levels.iter().enumerate() {
            let win = 1i32 << d;
            // Every stored origin and a margin of origins beyond the stored range on each side.
            for y in -win - 3..h as i32 + 3 {
                for x in -win - 3..w as i32 + 3 {
                    let mut brute: Likelihood = 0;
                    for yy in y..y + win {
                        for xx in x..x + win {
                            brute = brute.max(at(xx, yy));
                        }
                    }
                    assert_eq!(level.get(x, y, outside), brute, "level {d} at ({x}, {y})");
                }
            }
        }
    }

    /// A 70 x 45-cell grid of random occupied, unknown and free cells, its matcher (depth 5, no
    /// subsampling) and a scan of 90 points at 0.2-1.5 m: from most origins some points land
    /// outside the 3.5 x 2.25 m grid, from some none do.
    fn random_matcher_and_scan(max_range_m: f64) -> (BnbMatcher, Scan) {
        use crate::map::{FREE, OCCUPIED, UNKNOWN};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (w, h) = (70usize, 45usize);
        let cells: Vec<i8> = (0..w * h)
            .map(|_| match rng.random_range(0..10) {
                0..=1 => OCCUPIED,
                2 => UNKNOWN,
                _ => FREE,
            })
            .collect();
        let grid = OccupancyGrid::new(w, h, 0.05, Pose2::identity(), cells).unwrap();
        let config = BnbConfig {
            branch_and_bound_depth: 5,
            point_subsample_m: 0.0,
            max_range_m,
            ..BnbConfig::default()
        };
        let matcher = BnbMatcher::new(&grid, &config).unwrap();
        let ranges: Vec<f32> = (0..90).map(|_| rng.random_range(0.2..1.5f32)).collect();
        let scan = Scan {
            stamp_s: 0.0,
            angle_min_rad: -PI / 2.0,
            angle_increment_rad: PI / 89.0,
            range_min_m: 0.1,
            range_max_m: 10.0,
            ranges_m: ranges,
        };
        (matcher, scan)
    }

    #[test]
    fn nodes_scored_together_have_the_sums_of_nodes_scored_alone() {
        let (matcher, scan) = random_matcher_and_scan(BnbConfig::default().max_range_m);
        let (w, h) = (matcher.width, matcher.height);
        let (space, status) = matcher.prepare(&scan, &Point2::new(1.75, 1.1), None);
        assert_eq!(status, None);
        let (mut linear, mut edge) = (0, 0);
        for level in 0..matcher.levels.len() {
            let half = 1i32 << level.saturating_sub(1);
            let step = 1i32 << level;
            for heading in (0..space.offsets.len()).step_by(7) {
                for row in -step..h as i32 + step {
                    for col in -step..w as i32 + step {
                        let alone = |(dc, dr): (i32, i32)| {
                            matcher.score(&space, level, heading, col + dc, row + dr)
                        };
                        let children = [(0, 0), (half, 0), (0, half), (half, half)];
                        let together =
                            matcher.score_shifted(&space, level, heading, (col, row), children);
                        assert_eq!(
                            together,
                            children.map(alone),
                            "level {level} ({col}, {row})"
                        );
                        // A wider shape too: a run along the row, as the coarse level was tried.
                        let run: [(i32, i32); 4] = std::array::from_fn(|k| (k as i32 * step, 0));
                        let together =
                            matcher.score_shifted(&space, level, heading, (col, row), run);
                        assert_eq!(together, run.map(alone), "level {level} ({col}, {row}) run");
                        let g = &matcher.levels[level];
                        let [x0, x1, y0, y1] = space.bounds[heading];
                        let (x, y) = (col + g.offset, row + g.offset);
                        let inside = x + x0 >= 0
                            && y + y0 >= 0
                            && x + half + x1 < g.width as i32
                            && y + half + y1 < g.height as i32;
                        if inside {
                            linear += 1
                        } else {
                            edge += 1
                        }
                    }
                }
            }
        }
        assert!(
            linear > 100 && edge > 100,
            "both paths: {linear} linear, {edge} edge"
        );
    }

    #[test]
    fn coarse_rows_have_the_scores_of_their_nodes_alone() {
        // Built for 1.0 m, the runs reach 22 cells; searched with 30 m, points land up to 30 cells
        // out, so some rows take the node-by-node path.
        for built_for_m in [30.0, 1.0] {
            let (mut matcher, scan) = random_matcher_and_scan(built_for_m);
            matcher.config.max_range_m = 30.0;
            let top = matcher.levels.len() - 1;
            let step = 1i32 << top;
            // The whole map, then a window whose origins start inside it.
            for centre in [None, Some(Point2::new(2.5, 1.5))] {
                let mut m = matcher.clone();
                m.config.linear_window_m = centre.map(|_| 0.6);
                let at = centre.unwrap_or(Point2::new(1.75, 1.1));
                let (space, status) = m.prepare(&scan, &at, None);
                assert_eq!(status, None);
                let (mut acc, mut sums) = (Vec::new(), Vec::new());
                for heading in 0..space.offsets.len() {
                    for row in space.row_min..=space.row_max {
                        m.coarse_row(&space, heading, row, (&mut acc, &mut sums));
                        let alone: Vec<u64> = (space.col_min..=space.col_max)
                            .step_by(step as usize)
                            .map(|col| m.score(&space, top, heading, col, row))
                            .collect();
                        assert_eq!(
                            sums, alone,
                            "built for {built_for_m} m, heading {heading}, row {row}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn a_heading_mask_leaves_out_its_steps_and_changes_nothing_else() {
        let (mut matcher, scan) = random_matcher_and_scan(BnbConfig::default().max_range_m);
        // A yaw, so the mask is read in the map frame.
        matcher.map_from_grid = pose2(0.4, -0.2, 0.9);
        matcher.config.angular_step_rad = Some(4f64.to_radians());
        matcher.config.max_candidates_returned = 6;
        let all = matcher.search(&scan, None);
        assert_eq!(all.stats.headings_searched, all.stats.headings);
        assert!(all.candidates.len() >= 2, "{:?}", all.candidates);
        let mut searched_some = false;
        for (first, len) in [(0, 180), (10, 40), (100, 25), (170, 30), (33, 1)] {
            let mask = HeadingMask::from_bins(|b| (b + 180 - first) % 180 < len);
            let within = matcher.search_within(&scan, None, &mask);
            let brute = matcher.exhaustive_within(&scan, None, &mask);
            assert_eq!(within.candidates, brute.candidates, "bins {first}+{len}");
            assert_eq!(
                within.stats.headings_searched,
                brute.stats.headings_searched
            );
            assert!(within.stats.headings_searched <= within.stats.headings);
            searched_some |= within.stats.headings_searched < within.stats.headings;
            // Every candidate's heading is allowed, to within the half step searched around it.
            let half_step = within.angular_step_rad / 2.0;
            for c in &within.candidates {
                let theta = c.map_from_laser.rotation.angle();
                assert!(
                    mask.allows_any(theta - half_step, 2.0 * half_step),
                    "{theta}"
                );
            }
            if len == 180 {
                assert_eq!(within.candidates, all.candidates);
            }
            // Split in two, the search is the full one.
            let split = matcher.search_split(&scan, None, &mask);
            assert_eq!(split.within().candidates, within.candidates);
            assert_eq!(split.is_complete(), len == 180);
            let whole = matcher.search_rest(split);
            assert_eq!(whole.candidates, all.candidates, "bins {first}+{len}");
            assert_eq!(whole.stats.headings_searched, all.stats.headings);
            for bound in [0.6, 0.75] {
                let split = matcher.search_split(&scan, Some(bound), &mask);
                let whole = matcher.search_rest(split);
                assert_eq!(
                    whole.candidates,
                    matcher.search(&scan, Some(bound)).candidates,
                    "bins {first}+{len}, bound {bound}"
                );
            }
        }
        assert!(searched_some);
    }

    #[test]
    fn defaults_validate_and_bad_values_are_named() {
        BnbConfig::default().validate().unwrap();
        let bad = |f: fn(&mut BnbConfig)| {
            let mut c = BnbConfig::default();
            f(&mut c);
            c.validate().unwrap_err().field
        };
        assert_eq!(
            bad(|c| c.branch_and_bound_depth = 0),
            "branch_and_bound_depth"
        );
        assert_eq!(bad(|c| c.min_score = 1.5), "min_score");
        assert_eq!(bad(|c| c.linear_window_m = Some(-1.0)), "linear_window_m");
        assert_eq!(bad(|c| c.angular_step_rad = Some(0.0)), "angular_step_rad");
        assert_eq!(
            bad(|c| c.max_candidates_returned = 0),
            "max_candidates_returned"
        );
        assert_eq!(bad(|c| c.blur_sigma_m = f64::NAN), "blur_sigma_m");
        assert_eq!(bad(|c| c.unknown_probability = -0.1), "unknown_probability");
        assert_eq!(
            bad(|c| c.angular_step_max_rad = 0.001),
            "angular_step_max_rad"
        );
    }

    #[test]
    fn config_round_trips_through_json_with_defaults_for_missing_fields() {
        let c: BnbConfig = serde_json::from_str(r#"{"min_score": 0.6}"#).unwrap();
        assert_eq!(c.min_score, 0.6);
        assert_eq!(
            c.branch_and_bound_depth,
            BnbConfig::default().branch_and_bound_depth
        );
        let text = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<BnbConfig>(&text).unwrap(), c);
        assert!(serde_json::from_str::<BnbConfig>(r#"{"min_scor": 0.6}"#).is_err());
    }
}
