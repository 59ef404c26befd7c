//! Stage 4 of the CIF fast path: the map's keypoints indexed by triangles and pairs; scan keypoints ->
//! matched triangles / pairs -> pose hypotheses `map_from_laser`.
//!
//! Paper, Sec. 3.3-3.4: a single CIF descriptor is not distinctive in a large map, so correspondences are
//! proposed only for *triangles* of keypoints whose side lengths agree between scan and map (the geometric
//! constraint: distances are invariant under the unknown congruence transformation), scored by the histogram
//! intersection of the three descriptor pairs; the three correspondences fix the pose. Changes, each measured
//! by the team on the Intel and ACES cases (the issue of this stage):
//!
//! - **Map keypoints from virtual scans.** The map is observed from free-space viewpoints on a regular lattice
//!   by ray-casting full-circle virtual scans, which go through the *same* [`Resampler`], [`KeypointDetector`]
//!   and [`CifExtractor`] as the real scans, so map and scan descriptors are measured the same way (a traced
//!   contour has no viewpoint and no occlusion ends). Observations within `merge_radius_m` whose directions
//!   agree are merged into one map keypoint.
//! - **Wider triangles and a direction check.** Sides 1.5-15 m matched within 0.2 m instead of the paper's
//!   3-10 m within 0.1 m, and every keypoint direction, measured in the triangle's own frame, must agree
//!   within `direction_tolerance_rad`: it rejects most accidental side-length matches for free.
//! - **Chirality.** The key of a triangle is its three sides in counter-clockwise order starting from the
//!   shortest, not the sorted sides: a mirror image has the same sorted sides but the reverse cyclic order, and
//!   is not congruent by a rotation. The cyclic order also fixes which vertex corresponds to which.
//! - **Pairs.** A real scan holds a median of 9-12 keypoints and only 55-60 % of the queries have even one
//!   triangle whose three keypoints are all in the map; two keypoints *with their directions* already fix a
//!   pose, so matched pairs propose too.
//! - **Co-visibility.** Only keypoints seen together from one virtual viewpoint form map triangles and pairs:
//!   a real scan can only ever see such sets, and this bounds the index (a 2000-keypoint map does not give
//!   `2000^3` triangles).
//! - **Range queries.** Triangles are sorted by their quantised keys and pairs bucketed by distance and both
//!   relative directions, and looked up in tolerance windows (falkolib's CCDA), never compared all against
//!   all.
//!
//! Hypotheses that agree within `cluster_distance_m` / `cluster_angle_rad` are merged; each keeps its best
//! member and counts the votes.

use crate::cif::{histogram_intersection_f32, CifExtractor, Descriptor, Signature, DESCRIPTOR_LEN};
use crate::error::ConfigError;
use crate::geometry::{
    angle_distance, fit_rigid_pair, fit_rigid_weighted, floor_i64, wrap_angle, Pose2,
};
use crate::heading_prior::HeadingMask;
use crate::keypoints::{KeypointDetector, KeypointKind};
use crate::map::{CellState, DistanceField, OccupancyGrid};
use crate::prefetch;
use crate::resample::Resampler;
use crate::scan::Scan;
use nalgebra::{Point2, UnitComplex, Vector2};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::f64::consts::PI;
use std::hash::{BuildHasherDefault, Hasher};
use std::time::Instant;

/// Settings of the triangle stage (map side and query side).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TriangleConfig {
    /// Distance between virtual viewpoints on the lattice [m]. Default 0.5 (team measurement).
    pub viewpoint_spacing_m: f64,
    /// At most this many viewpoints: a map whose lattice holds more is observed from a wider
    /// lattice (the spacing grows until the count fits), so indexing time stays bounded on large
    /// maps. Default 6100: above every indoor map of the shared data (the Infinite Corridor has the
    /// most, 6035), while the 275 x 255 m Freiburg campus (79k viewpoints at 0.5 m, 196 s) gets
    /// about 1.75 m. At 8000 (until 2026-12-18; campus 7746 viewpoints at 1.55 m) the campus took
    /// 24-26 s to index on one thread and 28-32 s on slow days, at the 30 s limit: its open space
    /// makes a viewpoint cost about 3 ms, against 1.5 for the corridor. At 6100, on 60 of its
    /// queries (2026-12-18, one thread): indexing 19.4 s against 24.0, `auto` 78.3 % right / 3.3 %
    /// wrong for both, `cif` 51.7 / 5.0 against 53.3 / 3.3 (one answer).
    pub max_viewpoints: usize,
    /// Smallest distance of a viewpoint from the nearest occupied cell [m]; viewpoints sit only on free
    /// cells. Default 0.3 (a robot's laser is never inside a wall).
    pub min_clearance_m: f64,
    /// Beams of a virtual scan over the full circle. Default 720 (0.5 degree).
    pub virtual_beams: usize,
    /// Range limit of a virtual scan [m]; longer rays are no-return beams. Default 30.
    pub virtual_range_max_m: f64,
    /// Observations of the same keypoint from different viewpoints closer than this [m] (and with agreeing
    /// directions) are merged. Default 0.2 (team measurement).
    pub merge_radius_m: f64,
    /// A merged map keypoint must have been seen from at least this many viewpoints; single sightings are
    /// mostly raster artefacts of a grazing view. Default 2.
    pub min_views: usize,
    /// Shortest triangle side and pair distance [m]. Default 1.5 (team measurement; paper 3).
    pub min_side_m: f64,
    /// Longest triangle side and pair distance [m]. Default 15 (team measurement; paper 10). Pairs
    /// alone held to 10 (8) m (2026-12-18, the cases, `cif`): Intel 247 right / 16 wrong (244 / 17)
    /// and ACES 75 / 5 (75 / 9) against 248 / 16 and 76 / 0: the long pairs are the telling ones.
    pub max_side_m: f64,
    /// Largest difference of a side or pair distance between scan and map [m]. Default 0.2 (team
    /// measurement; paper 0.1).
    pub side_tolerance_m: f64,
    /// Largest difference of a keypoint direction between scan and map, in the triangle's or pair's own
    /// frame [rad]. Default 20 degrees (Intel sweep: 10 / 15 / 20 degrees put a correct pose first for
    /// 67.8 / 72.9 / 75.0 % of the queries). Pair proposals are 99 % of the proposals on ACES (60
    /// queries of the corrected log, 2026-12-15: a median 16,400 per scan against 120 from triangles)
    /// and most of the hypotheses' time. A tighter tolerance for pairs alone of 14 / 10 / 7 degrees
    /// cut them to 0.49 / 0.26 / 0.13x and the hypotheses' time to 0.54 / 0.43 / 0.31x, but on the
    /// ACES case's queries left a pose within 1 m / 10 degrees of the truth among the 12 refined for
    /// 95 / 92 / 88 of them instead of 101.
    pub direction_tolerance_rad: f64,
    /// Map triangles: at most this many triangles per viewpoint, taken from its keypoints nearest the
    /// viewpoint (a real scan sees mostly near keypoints). Bounds the index. Default 1000 (Intel: half the
    /// triangles of 4000 or 20000 at the same recall).
    ///
    /// 400 (2026-12-18, with triangles from the nearest 10 scan keypoints, one thread): indexing
    /// 0.9x (freiburg-campus 22.3 -> 20.0 s, ACES 3.2 -> 2.9 s), 0.4x the triangles in memory, the
    /// fast path's median unchanged within the noise (three alternating runs of 240 queries), the
    /// report's 422 outcomes unchanged and every 2nd log query (1225) `auto` 1023 right / 19 wrong
    /// -> 1021 / 18; but the triangles alone then put a pose within 0.3 m / 3 degrees of the truth
    /// among the hypotheses for 64 % of the Intel case's queries instead of 76 % (first for 59 %
    /// instead of 67 %): the paper's stage loses what the pairs make up for. Not taken.
    pub max_triangles_per_view: usize,
    /// Query: at most this many scan keypoints (the nearest to the laser) form triangles and pairs; bounds
    /// the cubic number of scan triangles. Default 16: scans with more keypoints are the easy ones, yet
    /// they spent 20-350 ms proposing. 16 against 40: the same outcome for every one of the report's
    /// 422 queries and of every 7th (203), in `auto` and in the fast path alone. At 14 the same in
    /// `auto`, but the fast path alone lost 4 right answers there and a right answer of the shipped
    /// sample (query 17); at 12 `auto` lost one, at 10 one lost and one gained. Pairs from only the
    /// nearest 10 (8) of the 16, triangles from all (2026-12-18, the whole cases): the hypotheses in
    /// 0.6-0.75x (0.55-0.6x) the time in a run beside another job, but `cif` Intel 254 right / 12
    /// wrong (252 / 11) and ACES 80 / 3 (78 / 4) against 258 / 11 and 81 / 3, `auto` Intel 279 / 4
    /// (280 / 3) and ACES 86 / 1 against 280 / 3 and 87 / 1. Pairs from the nearest 12 (10),
    /// triangles from the nearest 10 (2026-12-18, afternoon, the whole cases, `cif`): Intel 259 /
    /// 9 (259 / 10) and ACES 79 / 1 (80 / 1) against 262 / 8 and 82 / 1, for a median 0.9x.
    pub max_scan_keypoints: usize,
    /// Whether matched triangles propose hypotheses. Default true.
    pub use_triangles: bool,
    /// Triangles are formed from the nearest this many of the (at most `max_scan_keypoints`) scan
    /// keypoints; pairs from all of them. Default 10.
    ///
    /// Pairs carry the triangles' constraint on two keypoints (a distance and two directions), and
    /// there are far more of them: a few thousand pair proposals per scan against about a hundred
    /// from triangles. Measured 2026-12-18 (one thread, right / wrong answers), from 16 to 10:
    /// the hypotheses on the cases' queries 0.87x (Intel) and 0.84x (ACES); every 2nd localizable
    /// query of the five logs (1225) `auto` 1023 / 19 both, `cif` 930 / 42 -> 931 / 42; the whole
    /// cases (396) the same counts for both (`auto` 368 / 2, `cif` 344 / 9). With no triangles at
    /// all (`use_triangles = false`) the counts were as close (`auto` 1020 / 19 on the logs and
    /// 369 / 3 on the cases, before `stall_cost_change`), and the hypotheses took 0.6-0.7x: the
    /// paper's triangles stay, on the keypoints nearest the laser, where they are best measured.
    /// 8 instead of 10 (2026-12-18, evening, with `IcpConfig::approximate_stride` at 2): the logs'
    /// 1225 `auto` 1031 / 21 against 1031 / 20, `cif` 933 / 45 against 934 / 44, the whole cases
    /// `auto` 363 / 3 against 364 / 3; the hypotheses 0.85x on Intel and no measurable change on
    /// ACES over three alternating runs. Not adopted.
    pub max_triangle_keypoints: usize,
    /// Whether matched keypoint pairs propose hypotheses. Default true (Intel: a pose within 0.3 m / 3
    /// degrees among the hypotheses for 76 % of the queries from triangles alone, 87 % with pairs).
    pub use_pairs: bool,
    /// A matched pair proposes only when the mean histogram intersection of its two descriptor pairs
    /// reaches this: a speed knob. Default 0 (every geometric match proposes). 0.5 on the report's
    /// 422 queries: hypotheses 0.7x, `auto` 85.3 % right / 1.4 % wrong as at 0, but 39 outcomes of
    /// `auto` and `cif` changed both ways; 0.6: 84.4 / 1.7 %. 0.4 (2026-12-15, two workers): `auto`
    /// 85.5 / 1.4 % against 85.5 / 1.2 %, `cif` 73.5 / 5.0 against 73.9 / 4.5, `cif` median 0.89x.
    /// Keeping instead only the best 16 (24) geometric matches of each scan pair by this score
    /// (2026-12-18, the whole cases): hypotheses 0.6-0.75x, the fast path's median 0.8-0.9x, but
    /// `auto` went from 279 right / 3 wrong (Intel) and 87 / 0 (ACES) to 279 / 4 and 87 / 1 (279 / 3
    /// and 86 / 2), `cif` on ACES from 0 to 4 wrong: the low-scored matches carry support too.
    /// 0.4 again with the ICP phases (2026-12-18, afternoon): every 2nd query of the five logs
    /// (1225) `auto` 1019 / 19 against 1023 / 19, the whole cases 365 / 3 against 368 / 2.
    pub min_pair_score: f64,
    /// A scan pair's look-up proposes from at most this many of its matches (those past the
    /// sides, the directions, the heading prior and `min_pair_score`), the best by their
    /// descriptor bound ([`crate::cif::Signature`], within 0.03 of the score). Default 128.
    ///
    /// A look-up reads the pairs of the whole map near its key, so its matches, their fits and
    /// their clustering grow with the map's area: a mean of 22 matches per look-up on the Intel
    /// case, 55 on the ACES case and 390 on simulated scans of the Willow Garage map (`eval
    /// --simulate`, 1.15 million map pairs), whose fast path took 8x the Intel map's time.
    /// Measured 2026-12-25 (`cif`, one thread; time as per-query ratio medians between two
    /// indexes of one map, the queries alternated between them; right / wrong of the localizable):
    /// - Willow, 100 simulated scans: 0.685x at 128 (26.5 -> 17.8 ms), 0.869x at 256, 0.554x at
    ///   64; 94 / 0 with no cap and at 128, 93 / 0 at 64.
    /// - The Intel case: no look-up over 128 (2510 matches left out at 64), the same answers.
    /// - The ACES case: 0.99x at 128 and 64; 82 / 1 with no cap and at 128, 83 / 2 at 64.
    /// - Every query of the Infinite Corridor's second half: 185 / 22 with no cap, 186 / 21 at
    ///   128, 180 / 23 at 64.
    /// - freiburg-campus (2.4 million map pairs), every query of its second half: 0.58x at 128
    ///   (75.7 -> 43.1 ms); every 2nd, 106 / 2 with no cap, 104 / 2 at 256, 101 / 2 at 128; `auto`
    ///   on every 6th 48 / 0 with no cap, 49 / 0 at 128.
    /// - The report's 422 queries (`auto`, `cif`, `bnb`): every outcome the same; 3 of the 1266
    ///   answers' poses moved (by up to 0.12 m, right before and after).
    pub max_pair_matches: usize,
    /// A proposal scoring below this (the mean histogram intersection of its descriptor pairs) adds
    /// its vote and support to the first cluster within the tolerances that a better proposal
    /// founded, and founds none: low-scored matches carry support (see `min_pair_score`), but a pose
    /// that only they propose is seldom the truth, and the thousands of single-proposal clusters
    /// they found are most of the clustering's time. Default 0.6; 0 lets every proposal found one.
    ///
    /// Measured 2026-12-18 against 0 (one thread; right / wrong %, or answers on the whole cases):
    /// - the hypotheses alone on the cases' queries: 1.64 -> 1.29 ms per scan (Intel) and 4.14 ->
    ///   2.96 ms (ACES); clusters 3624 -> 441 and 8833 -> 1288 per scan; the clustering 0.70 ->
    ///   0.31 ms and 1.84 -> 0.84 ms. The fast path's median over three alternating runs of the
    ///   cases' queries (a busy machine): 0.82x (Intel), 0.78x (ACES).
    /// - the report's 422 queries: `auto` 86.0 / 0.9 -> 86.3 / 0.9, `cif` 78.4 / 3.6 -> 78.2 / 3.3;
    ///   every 7th (409) `auto` 85.3 / 1.5 -> 85.8 / 1.7, `cif` 73.1 / 4.6 -> 74.8 / 4.2; every 5th
    ///   (566) `auto` 86.4 / 1.2 both, `cif` 77.7 / 3.7 -> 78.1 / 4.4; the whole cases `auto` 280 / 3
    ///   -> 281 / 3 (Intel) and 87 / 1 -> 88 / 1 (ACES), `cif` 258 / 11 both and 81 / 3 -> 82 / 3.
    ///   The fast path's outcomes move both ways (on every 5th about 30 of them).
    /// - 0.5: every 5th `cif` 77.6 / 4.2, `auto` unchanged. 0.7: the whole cases `cif` 253 / 14 and
    ///   80 / 6, `auto` 278 / 4 and 87 / 1: too few founders.
    pub min_founding_score: f64,
    /// Hypotheses closer than this in translation [m] (and `cluster_angle_rad` in heading) are one.
    /// Default 0.3.
    pub cluster_distance_m: f64,
    /// Hypotheses closer than this in heading [rad] (and `cluster_distance_m`) are one. Default 3 degrees.
    pub cluster_angle_rad: f64,
    /// At most this many hypotheses are returned. Default 50.
    pub max_hypotheses: usize,
}

impl Default for TriangleConfig {
    fn default() -> Self {
        Self {
            viewpoint_spacing_m: 0.5,
            max_viewpoints: 6100,
            min_clearance_m: 0.3,
            virtual_beams: 720,
            virtual_range_max_m: 30.0,
            merge_radius_m: 0.2,
            min_views: 2,
            min_side_m: 1.5,
            max_side_m: 15.0,
            side_tolerance_m: 0.2,
            direction_tolerance_rad: 20f64.to_radians(),
            max_triangles_per_view: 1000,
            max_scan_keypoints: 16,
            use_triangles: true,
            max_triangle_keypoints: 10,
            use_pairs: true,
            min_pair_score: 0.0,
            max_pair_matches: 128,
            min_founding_score: 0.6,
            cluster_distance_m: 0.3,
            cluster_angle_rad: 3f64.to_radians(),
            max_hypotheses: 50,
        }
    }
}

impl TriangleConfig {
    /// Checks every field; [`MapFeatures::build`] and [`MapFeatures::from_keypoints`] call this.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let err = |field, message: &str| {
            Err(ConfigError {
                field,
                message: message.to_string(),
            })
        };
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !(positive(self.viewpoint_spacing_m) && self.viewpoint_spacing_m >= 1e-3) {
            return err(
                "viewpoint_spacing_m",
                "must be a finite number of metres >= 0.001",
            );
        }
        if self.max_viewpoints == 0 {
            return err("max_viewpoints", "must be at least 1");
        }
        if !(self.min_clearance_m.is_finite() && self.min_clearance_m >= 0.0) {
            return err("min_clearance_m", "must be a finite number of metres >= 0");
        }
        if !(8..=100_000).contains(&self.virtual_beams) {
            return err("virtual_beams", "must be in 8..=100000");
        }
        if !(positive(self.virtual_range_max_m) && self.virtual_range_max_m <= 1000.0) {
            return err("virtual_range_max_m", "must be in (0, 1000] metres");
        }
        if !(self.merge_radius_m.is_finite() && self.merge_radius_m >= 0.0) {
            return err("merge_radius_m", "must be a finite number of metres >= 0");
        }
        if self.min_views == 0 {
            return err("min_views", "must be at least 1");
        }
        if !(self.min_side_m.is_finite() && self.min_side_m >= 0.0) {
            return err("min_side_m", "must be a finite number of metres >= 0");
        }
        if !(self.max_side_m.is_finite() && self.max_side_m > self.min_side_m) {
            return err("max_side_m", "must be finite and larger than min_side_m");
        }
        if !(positive(self.side_tolerance_m) && self.side_tolerance_m < self.max_side_m) {
            return err("side_tolerance_m", "must be positive and below max_side_m");
        }
        if !(positive(self.direction_tolerance_rad) && self.direction_tolerance_rad <= PI) {
            return err("direction_tolerance_rad", "must be in (0, pi]");
        }
        if self.max_triangles_per_view > 10_000_000 {
            return err("max_triangles_per_view", "must be at most 10000000");
        }
        if !(2..=1000).contains(&self.max_scan_keypoints) {
            return err("max_scan_keypoints", "must be in 2..=1000");
        }
        if !(3..=1000).contains(&self.max_triangle_keypoints) {
            return err("max_triangle_keypoints", "must be in 3..=1000");
        }
        if !(self.use_triangles || self.use_pairs) {
            return err(
                "use_triangles",
                "at least one of use_triangles and use_pairs must be on",
            );
        }
        if !(0.0..=1.0).contains(&self.min_pair_score) {
            return err("min_pair_score", "must be in [0, 1]");
        }
        if self.max_pair_matches == 0 {
            return err("max_pair_matches", "must be at least 1");
        }
        if !(0.0..=1.0).contains(&self.min_founding_score) {
            return err("min_founding_score", "must be in [0, 1]");
        }
        if !(self.cluster_distance_m.is_finite() && self.cluster_distance_m >= 0.0) {
            return err(
                "cluster_distance_m",
                "must be a finite number of metres >= 0",
            );
        }
        if !(self.cluster_angle_rad.is_finite() && self.cluster_angle_rad >= 0.0) {
            return err("cluster_angle_rad", "must be a finite angle >= 0");
        }
        if self.max_hypotheses == 0 {
            return err("max_hypotheses", "must be at least 1");
        }
        Ok(())
    }
}

/// One keypoint of the map, in the map frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapKeypoint {
    /// Position [m], map frame.
    pub position_m: Point2<f64>,
    /// Direction [rad], map frame (see [`crate::keypoints::Keypoint::direction_rad`]).
    pub direction_rad: f64,
    /// Corner or end, as detected in the kept observation.
    pub kind: KeypointKind,
    /// The CIF histograms of the kept observation.
    pub histograms: [f64; DESCRIPTOR_LEN],
    /// From how many viewpoints the keypoint was seen (1 for hand-made keypoints).
    pub views: usize,
}

/// A map triangle in canonical order: vertices counter-clockwise, starting at the vertex where the shortest
/// side starts, `sides_m[k] = |v_k v_{k+1}|`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct MapTriangle {
    sides_m: [f32; 3],
    vertices: [u32; 3],
    /// Direction of vertex `k` relative to the side `v_k -> v_{k+1}` [rad].
    relative_rad: [f32; 3],
}

/// A map keypoint pair `a < b`: distance and both directions relative to `a -> b`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct MapPair {
    distance_m: f32,
    ends: [u32; 2],
    relative_rad: [f32; 2],
    /// Direction of `a -> b` in the map [rad]: a match's heading is this minus the scan pair's.
    base_rad: f32,
}

/// The pairs bucketed by distance and by both relative directions: a scan pair looks up only the
/// buckets its tolerances reach, not every pair of similar length (a distance window alone held
/// ~3000 map pairs per scan pair on Intel, nearly all rejected by the direction check).
/// Buckets of half or a third of the tolerances (2026-12-18, the ACES case's queries) gave the same
/// hypotheses with the pair stage at about 1.1x and 1.3x the time: its time is in the 12 thousand
/// proposals per scan (each scored, fitted and then clustered), not in the buckets' inspection.
/// Nor is it in the proposals below `min_founding_score` (3 in 4, and 93-95 % of them join no
/// cluster): proposing only from 0.6 up left the hypotheses' time on Intel as it was (2026-12-18,
/// evening). What remains is the reads of bucket starts and first records, scattered over the
/// index (6 MB of pairs on ACES). Buckets with the distance cells inside the direction bins, so
/// that a look-up's three cells lie side by side, gave no measurable gain; nor did gathering a
/// look-up's geometric matches and touching their map keypoints' histograms and positions before
/// scoring them (2026-12-18, late: the same hypotheses, four alternating runs of the cases).
///
/// A scan pair is looked up once, in its canonical order ([`orientation`] at least 0), and the
/// index holds each map pair in every order such a look-up can match ([`may_match_canonical`]):
/// one, or both where the keypoints' directions leave the order ambiguous within twice the
/// direction tolerance (1.45x the records of the shipped map). Until 2026-12-25 the index held
/// each pair once and a scan pair was looked up in both orders: the same matches, each group
/// capped by `max_pair_matches` as that look-up's was, and every answer the same (the shipped
/// sample and both whole cases, `cif` and `auto`, bit for bit); the fast path took 0.971x the time
/// (per-query ratio median, the report's 420 queries of the five indoor logs and the two cases in
/// one process, the queries alternated between the two indexes, three passes). One cap over both
/// groups took 0.954x, but changed 5 of those answers.
#[derive(Debug, Clone)]
struct PairIndex {
    /// Sorted by bucket, then by ends.
    pairs: Vec<MapPair>,
    /// `starts[b]..starts[b + 1]` are the pairs of bucket `b` (compressed sparse rows).
    starts: Vec<u32>,
    /// Distance cells of `side_tolerance_m` from `first_cell` on.
    first_cell: i32,
    cells: usize,
    distance_cell_m: f64,
    /// Direction bins over the circle, each at least `direction_tolerance_rad` wide.
    bins: DirectionBins,
    /// The direction tolerance [rad] of the look-ups (the distance tolerance is the cell).
    direction_tolerance_rad: f64,
}

/// Bins of a map pair's own direction (`base_rad`) modulo 180 degrees, the innermost key of the
/// pair buckets: a scan pair reads only the bins whose headings the scan's [`HeadingMask`] may allow.
/// Same hypotheses; on the ACES case's queries (2026-12-18, three alternating runs) the hypotheses
/// took 0.92-0.95x the time, Intel 0.97x. 36 bins instead (2026-12-18, night: the same hypotheses,
/// twice the bucket starts): the hypothesis stage alone no faster, 1.0-1.1x.
const BASE_BINS: usize = 18;

/// The base bin of a direction [rad].
fn base_bin(angle: f64) -> usize {
    ((angle.rem_euclid(PI) / PI * BASE_BINS as f64) as usize).min(BASE_BINS - 1)
}

/// The base bins a scan pair of direction `scan_base` [rad] reads: a match's heading is its map
/// pair's base minus `scan_base`, so bin `k` (bases in `[k, k + 1)` bin widths, modulo 180
/// degrees) is read when `headings` may allow a heading in `[k w - scan_base, (k + 1) w -
/// scan_base]`. Conservative: every match whose heading `headings` allows is in a bin read.
fn allowed_bases(headings: &HeadingMask, scan_base: f64) -> [bool; BASE_BINS] {
    let width = PI / BASE_BINS as f64;
    std::array::from_fn(|k| headings.allows_any(k as f64 * width - scan_base, width))
}

/// Equal bins over the circle, each at least one direction tolerance wide, so an angle's tolerance
/// window touches at most three of them.
#[derive(Debug, Clone, Copy)]
struct DirectionBins {
    count: usize,
}

impl DirectionBins {
    fn new(direction_tolerance_rad: f64) -> Self {
        Self {
            count: ((2.0 * PI / direction_tolerance_rad).floor() as usize).clamp(1, 64),
        }
    }

    /// The bin of an angle [rad]; the same formula serves storing and searching.
    fn of(&self, angle: f64) -> usize {
        let width = 2.0 * PI / self.count as f64;
        floor_i64((angle + PI) / width).rem_euclid(self.count as i64) as usize
    }

    /// The bins an angle within `tolerance` of `angle` can fall in (a hair wider for rounding).
    fn near(&self, angle: f64, tolerance: f64) -> impl Iterator<Item = usize> {
        let width = 2.0 * PI / self.count as f64;
        let slack = tolerance + 1e-9;
        let lo = floor_i64((angle - slack + PI) / width);
        let hi = floor_i64((angle + slack + PI) / width);
        let n = self.count as i64;
        let hi = hi.min(lo + n - 1);
        (lo..=hi).map(move |b| b.rem_euclid(n) as usize)
    }
}

impl PairIndex {
    fn new(mut pairs: Vec<MapPair>, distance_cell_m: f64, direction_tolerance_rad: f64) -> Self {
        let bins = DirectionBins::new(direction_tolerance_rad);
        let cell_of = |p: &MapPair| quantise(p.distance_m as f64, distance_cell_m);
        let first_cell = pairs.iter().map(cell_of).min().unwrap_or(0);
        let last_cell = pairs.iter().map(cell_of).max().unwrap_or(0);
        let cells = (last_cell - first_cell + 1).max(1) as usize;
        let mut index = Self {
            pairs: Vec::new(),
            starts: Vec::new(),
            first_cell,
            cells,
            distance_cell_m,
            bins,
            direction_tolerance_rad,
        };
        let key = |p: &MapPair| {
            let cell = (cell_of(p) - first_cell) as usize;
            index.bucket(
                cell,
                index.bins.of(p.relative_rad[0] as f64),
                index.bins.of(p.relative_rad[1] as f64),
            ) + base_bin(p.base_rad as f64)
        };
        // Each pair's bucket computed once, not at every comparison of the sort (there it was
        // about a tenth of freiburg-campus's one-thread index build). The ends are distinct, so the
        // unstable sort gives the one order of `(bucket, ends)`.
        let mut keyed: Vec<(usize, MapPair)> = pairs.drain(..).map(|p| (key(&p), p)).collect();
        keyed.sort_unstable_by(|a, b| a.0.cmp(&b.0).then(a.1.ends.cmp(&b.1.ends)));
        let buckets = cells * bins.count * bins.count * BASE_BINS;
        let mut starts = vec![0u32; buckets + 1];
        for &(bucket, _) in &keyed {
            starts[bucket + 1] += 1;
        }
        for b in 0..buckets {
            starts[b + 1] += starts[b];
        }
        pairs.extend(keyed.into_iter().map(|(_, p)| p));
        pairs.shrink_to_fit();
        index.pairs = pairs;
        index.starts = starts;
        index
    }

    /// The first bucket of `(cell, bin_a, bin_b)`; its `BASE_BINS` base bins follow.
    fn bucket(&self, cell: usize, bin_a: usize, bin_b: usize) -> usize {
        ((cell * self.bins.count + bin_a) * self.bins.count + bin_b) * BASE_BINS
    }

    /// Every pair whose bucket can hold a pair within the index's tolerances (the distance cell
    /// and the direction tolerance it was built with) of the look-up and whose base bin is in its
    /// `bases` (`bases[k]`: bin `k` may hold an allowed heading); the caller applies the exact
    /// tests. `ranges` is scratch space, reused across calls.
    #[cfg(test)]
    fn near(
        &self,
        lookup: &PairLookup,
        ranges: &mut Vec<(usize, usize)>,
        visit: impl FnMut(&MapPair),
    ) {
        self.ranges_near(lookup, ranges);
        self.visit(ranges, visit);
    }

    /// The first bucket of each `(distance cell, direction bin, direction bin)` group a look-up
    /// reads, in the order it reads them.
    fn for_each_group(&self, lookup: &PairLookup, mut group: impl FnMut(usize)) {
        let (distance_tolerance_m, direction_tolerance_rad) =
            (self.distance_cell_m, self.direction_tolerance_rad);
        let distance_m = lookup.distance_m;
        let lo =
            quantise(distance_m - distance_tolerance_m, self.distance_cell_m) - self.first_cell;
        let hi =
            quantise(distance_m + distance_tolerance_m, self.distance_cell_m) - self.first_cell;
        let (lo, hi) = (lo.max(0), hi.min(self.cells as i32 - 1));
        for cell in lo..=hi {
            for a in self
                .bins
                .near(lookup.relative_rad[0], direction_tolerance_rad)
            {
                for b in self
                    .bins
                    .near(lookup.relative_rad[1], direction_tolerance_rad)
                {
                    group(self.bucket(cell as usize, a, b));
                }
            }
        }
    }

    /// Asks the processor for the bucket starts [`PairIndex::ranges_near`] will read for this
    /// look-up, without waiting for them (each group's `BASE_BINS + 1` starts span at most two
    /// cache lines).
    fn prefetch_starts(&self, lookup: &PairLookup) {
        if self.pairs.is_empty() {
            return;
        }
        self.for_each_group(lookup, |first| {
            prefetch(&self.starts[first]);
            prefetch(&self.starts[first + BASE_BINS]);
        });
    }

    /// The non-empty index ranges of the pairs a look-up visits, in order, into `ranges` (cleared
    /// first), and a prefetch of each range's first record.
    fn ranges_near(&self, lookup: &PairLookup, ranges: &mut Vec<(usize, usize)>) {
        ranges.clear();
        if self.pairs.is_empty() {
            return;
        }
        // Runs of allowed base bins are contiguous in `pairs`.
        let bases = &lookup.bases;
        let mut runs = [(0usize, 0usize); BASE_BINS / 2 + 1];
        let mut run_count = 0;
        let mut k = 0;
        while k < BASE_BINS {
            if !bases[k] {
                k += 1;
                continue;
            }
            let from = k;
            while k < BASE_BINS && bases[k] {
                k += 1;
            }
            runs[run_count] = (from, k);
            run_count += 1;
        }
        let runs = &runs[..run_count];
        self.for_each_group(lookup, |first| {
            for &(from, to) in runs {
                let range = (
                    self.starts[first + from] as usize,
                    self.starts[first + to] as usize,
                );
                // Kept only when not empty, without a branch: whether a bucket is empty is a
                // coin toss.
                ranges.push(range);
                ranges.truncate(ranges.len() - usize::from(range.0 >= range.1));
            }
        });
        for &(from, _) in ranges.iter() {
            prefetch(&self.pairs[from]);
        }
    }

    /// Visits the pairs of `ranges` in order.
    fn visit(&self, ranges: &[(usize, usize)], mut visit: impl FnMut(&MapPair)) {
        for &(from, to) in ranges {
            self.pairs[from..to].iter().for_each(&mut visit);
        }
    }
}

/// One look-up of a scan pair `s -> t` in the [`PairIndex`]: its distance, both directions
/// relative to `s -> t`, and the base bins whose headings the prior may allow.
#[derive(Debug, Clone, Copy)]
struct PairLookup {
    distance_m: f64,
    relative_rad: [f64; 2],
    bases: [bool; BASE_BINS],
}

/// What proposed a hypothesis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum HypothesisSource {
    /// Three keypoints matched as a triangle (the paper's constraint).
    Triangle,
    /// Two keypoints with their directions.
    Pair,
    /// Anything outside this stage (the branch-and-bound fallback uses the same type).
    Other,
}

/// A candidate pose of the laser in the map, with where it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Hypothesis {
    /// The pose [m, rad]: maps laser-frame points into the map frame.
    pub map_from_laser: Pose2,
    /// Score of the best proposal in the cluster: the mean histogram intersection of its matched descriptor
    /// pairs, in [0, 1] (paper, Sec. 3.3).
    pub score: f64,
    /// How many proposals (triangles and pairs) fell into the cluster [-]: a confidence.
    pub votes: usize,
    /// Sum of the scores of all proposals in the cluster [-]: the ranking key (a score-weighted vote).
    pub support: f64,
    /// What proposed the best member.
    pub source: HypothesisSource,
    /// The best member's correspondences: (index into the scan descriptors, index into
    /// [`MapFeatures::keypoints`]).
    pub correspondences: Vec<(usize, usize)>,
}

/// Counts and time of one [`MapFeatures::hypotheses_with_stats`] call.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HypothesisStats {
    /// Scan keypoints used (after `max_scan_keypoints`).
    pub scan_keypoints: usize,
    /// Scan triangles with all sides in range.
    pub scan_triangles: usize,
    /// Scan pairs with the distance in range.
    pub scan_pairs: usize,
    /// Map entries inspected in the tolerance windows.
    pub lookups: usize,
    /// Matches that passed sides, directions and the heading prior (each gives one proposal). A
    /// pair match scored lazily counts when its bound reaches `min_pair_score` (with the default
    /// 0, every one does, as when all were scored at once).
    pub candidates: usize,
    /// Matches that passed sides and directions but whose heading the prior rules out (of the map
    /// pairs read: a pair bucket whose headings the prior rules out as a whole is not read).
    pub turned_away: usize,
    /// Pair matches left out by `max_pair_matches` (the look-ups' worst by descriptor bound).
    pub pair_matches_left_out: usize,
    /// Clusters of proposals.
    pub clusters: usize,
    /// Hypotheses returned.
    pub kept: usize,
    /// Wall time [s].
    pub time_s: f64,
}

/// Counts and time of the map side.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MapFeatureStats {
    /// Virtual viewpoints used.
    pub viewpoints: usize,
    /// Their lattice spacing [m]: `viewpoint_spacing_m`, or wider when `max_viewpoints` capped them.
    pub viewpoint_spacing_m: f64,
    /// Keypoint observations over all virtual scans (before merging).
    pub observations: usize,
    /// Merged clusters before the `min_views` filter.
    pub clusters: usize,
    /// Map keypoints kept.
    pub keypoints: usize,
    /// Triangles indexed.
    pub triangles: usize,
    /// Keypoint pairs indexed (each once, whether it is stored in one order or both).
    pub pairs: usize,
    /// Pair records stored: a pair is stored in both orders where its keypoint directions leave
    /// its canonical order ambiguous within the direction tolerance.
    pub pair_records: usize,
    /// Heap memory of the index [bytes] (keypoints, triangles, pairs).
    pub memory_bytes: usize,
    /// Wall time of the build [s].
    pub time_s: f64,
}

/// The map side of the stage, built once and never mutated: merged map keypoints and their triangle and
/// pair indices.
#[derive(Debug, Clone)]
pub struct MapFeatures {
    config: TriangleConfig,
    keypoints: Vec<MapKeypoint>,
    /// Sorted by `(cell(s0), cell(s1), cell(s2))` with cells of `side_tolerance_m` (see [`quantise`]).
    triangles: Vec<MapTriangle>,
    /// `cell(s2)` of each triangle, beside them: the binary searches within a run read these
    /// 4-byte keys instead of quantising each probed triangle's side.
    third_cells: Vec<i32>,
    /// [`DirectionCodes`] of the second and third vertices' relative directions, beside the
    /// triangles: a lookup reads these 2 bytes to skip the triangles of a run whose directions
    /// cannot match (98 % of those inspected over every 3rd scan of the two cases' query logs)
    /// instead of each triangle's 36 bytes. The same hypotheses, in 0.8-0.9x the time over three
    /// alternating runs (the fast path 0.92-0.95x; 2026-12-18).
    direction_codes: Vec<[u8; 2]>,
    /// Where each `(cell(s0), cell(s1))` run of `triangles` starts: a dense table over the cells the
    /// triangles use, so a lookup binary-searches only its run instead of the whole list.
    runs: TriangleRuns,
    pairs: PairIndex,
    /// The keypoints' histograms in single precision, beside them: the histogram intersections of
    /// a scan's matches read these 128 bytes per map keypoint instead of 256. The same answers on
    /// the cases' queries; hypotheses 0.88x (ACES) and 0.97x (Intel) over three alternating runs,
    /// 2026-12-18.
    histograms32: Vec<[f32; DESCRIPTOR_LEN]>,
    /// Each keypoint's [`Signature`], for the pair matches' cheap upper bounds; `None` when a
    /// keypoint has none (histograms outside `[0, 1]`, which no CIF descriptor has).
    signatures: Option<Vec<Signature>>,
    /// The keypoints' positions, beside them: a match's fit reads these 16 bytes (the whole array
    /// stays in cache) instead of a line of each 300-byte keypoint.
    positions: Vec<Point2<f64>>,
    stats: MapFeatureStats,
}

/// One keypoint seen in one virtual scan, in the map frame.
#[derive(Debug, Clone, Copy)]
struct Observation {
    position_m: Point2<f64>,
    direction_rad: f64,
    kind: KeypointKind,
    histograms: [f64; DESCRIPTOR_LEN],
    viewpoint: u32,
}

impl MapFeatures {
    /// Builds the map side: viewpoints on free cells every `viewpoint_spacing_m` with `min_clearance_m`,
    /// a full-circle virtual scan from each (sphere tracing through the distance field), the same three
    /// stages as the query, merging, then the co-visibility triangle and pair indices. Deterministic
    /// (parallel over viewpoints, results kept in viewpoint order).
    pub fn build(
        grid: &OccupancyGrid,
        resampler: &Resampler,
        detector: &KeypointDetector,
        extractor: &CifExtractor,
        config: &TriangleConfig,
    ) -> Result<Self, ConfigError> {
        let start = Instant::now();
        Self::build_with_field(
            grid,
            &grid.distance_field(),
            resampler,
            detector,
            extractor,
            config,
            start,
        )
    }

    /// [`MapFeatures::build`] with `grid`'s distance field already computed
    /// (`grid.distance_field()`), which the map index shares between the parts it builds; the
    /// build's time is counted from `start`.
    pub(crate) fn build_with_field(
        grid: &OccupancyGrid,
        field: &DistanceField,
        resampler: &Resampler,
        detector: &KeypointDetector,
        extractor: &CifExtractor,
        config: &TriangleConfig,
        start: Instant,
    ) -> Result<Self, ConfigError> {
        config.validate()?;
        debug_assert_eq!(field.distances_m().len(), grid.cells().len());
        let (viewpoints, spacing_m) = viewpoints(grid, field, config);
        let per_view: Vec<Vec<Observation>> = viewpoints
            .par_iter()
            .enumerate()
            .map(|(v, origin)| {
                let scan = virtual_scan(grid, field, origin, config);
                let polylines = resampler.resample(&scan);
                let keypoints = detector.detect(&polylines);
                extractor
                    .describe(&polylines, &keypoints)
                    .into_iter()
                    .map(|d| Observation {
                        position_m: origin + d.keypoint.position_m.coords,
                        direction_rad: d.keypoint.direction_rad,
                        kind: d.keypoint.kind,
                        histograms: d.histograms,
                        viewpoint: v as u32,
                    })
                    .collect()
            })
            .collect();
        let observations: Vec<Observation> = per_view.into_iter().flatten().collect();
        let (keypoints, views, clusters) =
            merge(&observations, viewpoints.len(), config, &viewpoints);
        let mut features = Self::assemble(keypoints, &views, config);
        features.stats.viewpoints = viewpoints.len();
        features.stats.viewpoint_spacing_m = spacing_m;
        features.stats.observations = observations.len();
        features.stats.clusters = clusters;
        features.stats.time_s = start.elapsed().as_secs_f64();
        Ok(features)
    }

    /// Builds the index from given map keypoints; `views[v]` lists the keypoints seen together from one
    /// viewpoint `v` (triangles and pairs are formed only inside a view; indices out of range are ignored).
    pub fn from_keypoints(
        keypoints: Vec<MapKeypoint>,
        views: &[Vec<usize>],
        config: &TriangleConfig,
    ) -> Result<Self, ConfigError> {
        config.validate()?;
        let start = Instant::now();
        let n = keypoints.len();
        let views: Vec<(Point2<f64>, Vec<usize>)> = views
            .iter()
            .map(|v| {
                let ids: Vec<usize> = v.iter().copied().filter(|&i| i < n).collect();
                let centre = ids
                    .iter()
                    .fold(Vector2::zeros(), |s, &i| s + keypoints[i].position_m.coords)
                    / ids.len().max(1) as f64;
                (Point2::from(centre), ids)
            })
            .collect();
        let mut features = Self::assemble(keypoints, &views, config);
        features.stats.observations = n;
        features.stats.clusters = n;
        features.stats.time_s = start.elapsed().as_secs_f64();
        Ok(features)
    }

    fn assemble(
        keypoints: Vec<MapKeypoint>,
        views: &[(Point2<f64>, Vec<usize>)],
        config: &TriangleConfig,
    ) -> Self {
        let (min, max) = (config.min_side_m, config.max_side_m);
        let in_range = |d: f64| (min..=max).contains(&d);
        let dist = |a: usize, b: usize| (keypoints[a].position_m - keypoints[b].position_m).norm();
        // Pairs: every in-range pair seen together from some viewpoint, once. Not capped per view:
        // pairs only among a view's nearest 40-64 keypoints (2026-12-25, one thread) changed few
        // answers (the ACES case's `cif` 82 right / 1 wrong -> 82-83 / 0-1, the Infinite
        // Corridor's every 5th `auto` 40 / 3 -> 39-40 / 2; at 24-32 the ACES case lost 2-3 right
        // and gained 2-5 wrong) and neither freiburg-campus's indexing time (0.70x its pairs at
        // 48) nor a measurable query time: a look-up reads the pairs of the whole map near its
        // key, so its cost grows with the map's area, not with a view's keypoints.
        let mut pair_ids: Vec<(u32, u32)> = Vec::new();
        let mut triple_ids: Vec<[u32; 3]> = Vec::new();
        for (origin, ids) in views {
            let mut ids = ids.clone();
            ids.sort_unstable();
            ids.dedup();
            // Nearest keypoints first: the per-view triangle cap keeps what a real scan would see.
            ids.sort_by(|&a, &b| {
                let da = (keypoints[a].position_m - origin).norm_squared();
                let db = (keypoints[b].position_m - origin).norm_squared();
                da.total_cmp(&db).then(a.cmp(&b))
            });
            for (x, &a) in ids.iter().enumerate() {
                for &b in &ids[x + 1..] {
                    if in_range(dist(a, b)) {
                        pair_ids.push((a.min(b) as u32, a.max(b) as u32));
                    }
                }
            }
            let mut budget = config.max_triangles_per_view;
            'view: for z in 2..ids.len() {
                for y in 1..z {
                    if !in_range(dist(ids[y], ids[z])) {
                        continue;
                    }
                    for x in 0..y {
                        if budget == 0 {
                            break 'view;
                        }
                        if in_range(dist(ids[x], ids[y])) && in_range(dist(ids[x], ids[z])) {
                            let mut t = [ids[x] as u32, ids[y] as u32, ids[z] as u32];
                            t.sort_unstable();
                            triple_ids.push(t);
                            budget -= 1;
                        }
                    }
                }
            }
        }
        pair_ids.sort_unstable();
        pair_ids.dedup();
        triple_ids.sort_unstable();
        triple_ids.dedup();

        let points: Vec<Point2<f64>> = keypoints.iter().map(|k| k.position_m).collect();
        let dirs: Vec<f64> = keypoints.iter().map(|k| k.direction_rad).collect();
        let record = |a: u32, b: u32| {
            let (d, ra, rb, base) = pair_invariants(
                &points[a as usize],
                dirs[a as usize],
                &points[b as usize],
                dirs[b as usize],
            );
            MapPair {
                distance_m: d as f32,
                ends: [a, b],
                relative_rad: [ra as f32, rb as f32],
                base_rad: base as f32,
            }
        };
        // Each pair in every order a scan pair looked up in its canonical order can match: one
        // order, or both when the directions make the order ambiguous within the tolerance.
        let pairs: Vec<MapPair> = pair_ids
            .iter()
            .flat_map(|&(a, b)| [record(a, b), record(b, a)])
            .filter(|p| {
                may_match_canonical(
                    p.relative_rad.map(f64::from),
                    config.direction_tolerance_rad,
                )
            })
            .collect();
        let pairs = PairIndex::new(
            pairs,
            config.side_tolerance_m,
            config.direction_tolerance_rad,
        );

        let cell = config.side_tolerance_m;
        let bins = DirectionBins::new(config.direction_tolerance_rad);
        // Key: the first two side cells, the direction bin of the first vertex, the third side cell.
        let mut triangles: Vec<(MapTriangle, [i32; 4])> = triple_ids
            .iter()
            .filter_map(|t| {
                let v = t.map(|i| i as usize);
                let canon = canonical(&[points[v[0]], points[v[1]], points[v[2]]])?;
                let vertices = canon.order.map(|k| t[k]);
                let relative = triangle_relative(&canon, &[dirs[v[0]], dirs[v[1]], dirs[v[2]]]);
                let tri = MapTriangle {
                    sides_m: canon.sides_m.map(|s| s as f32),
                    vertices,
                    relative_rad: relative.map(|r| r as f32),
                };
                let sides = tri.sides_m.map(|s| quantise(s as f64, cell));
                let bin = bins.of(tri.relative_rad[0] as f64) as i32;
                Some((tri, [sides[0], sides[1], bin, sides[2]]))
            })
            .collect();
        // The vertex triples are distinct, so the unstable sort gives the one order.
        triangles.sort_unstable_by(|a, b| a.1.cmp(&b.1).then(a.0.vertices.cmp(&b.0.vertices)));
        let runs = TriangleRuns::new(&triangles.iter().map(|(_, k)| *k).collect::<Vec<_>>(), bins);
        let third_cells: Vec<i32> = triangles.iter().map(|(_, k)| k[3]).collect();
        let direction_codes: Vec<[u8; 2]> = triangles
            .iter()
            .map(|(t, _)| [1, 2].map(|k| DirectionCodes::of(t.relative_rad[k] as f64)))
            .collect();
        let mut triangles: Vec<MapTriangle> = triangles.into_iter().map(|(t, _)| t).collect();
        triangles.shrink_to_fit();
        let histograms32: Vec<[f32; DESCRIPTOR_LEN]> = keypoints
            .iter()
            .map(|k| k.histograms.map(|v| v as f32))
            .collect();
        let signatures: Option<Vec<Signature>> = histograms32.iter().map(Signature::of).collect();
        let positions: Vec<Point2<f64>> = keypoints.iter().map(|k| k.position_m).collect();
        let memory_bytes = keypoints.capacity() * std::mem::size_of::<MapKeypoint>()
            + histograms32.capacity() * std::mem::size_of::<[f32; DESCRIPTOR_LEN]>()
            + signatures.as_ref().map_or(0, Vec::capacity) * std::mem::size_of::<Signature>()
            + positions.capacity() * std::mem::size_of::<Point2<f64>>()
            + triangles.capacity() * std::mem::size_of::<MapTriangle>()
            + pairs.pairs.capacity() * std::mem::size_of::<MapPair>()
            + pairs.starts.capacity() * std::mem::size_of::<u32>()
            + third_cells.capacity() * std::mem::size_of::<i32>()
            + direction_codes.capacity() * std::mem::size_of::<[u8; 2]>()
            + runs.starts.capacity() * std::mem::size_of::<u32>();
        let stats = MapFeatureStats {
            keypoints: keypoints.len(),
            triangles: triangles.len(),
            pairs: pair_ids.len(),
            pair_records: pairs.pairs.len(),
            memory_bytes,
            ..Default::default()
        };
        Self {
            config: *config,
            keypoints,
            triangles,
            third_cells,
            direction_codes,
            runs,
            pairs,
            histograms32,
            signatures,
            positions,
            stats,
        }
    }

    /// The settings in use.
    pub fn config(&self) -> &TriangleConfig {
        &self.config
    }

    /// The same index proposing only from the chosen sources (query-time switch; consumes `self`, so a
    /// built index is still never changed behind a user's back). Errors when both are off.
    pub fn with_sources(
        mut self,
        use_triangles: bool,
        use_pairs: bool,
    ) -> Result<Self, ConfigError> {
        let config = TriangleConfig {
            use_triangles,
            use_pairs,
            ..self.config
        };
        config.validate()?;
        self.config = config;
        Ok(self)
    }

    /// The merged map keypoints, map frame.
    pub fn keypoints(&self) -> &[MapKeypoint] {
        &self.keypoints
    }

    /// Counts, memory and build time.
    pub fn stats(&self) -> &MapFeatureStats {
        &self.stats
    }

    /// Query: pose hypotheses for a scan from its descriptors (laser frame), best first, at most
    /// `max_hypotheses`.
    pub fn hypotheses(&self, scan_descriptors: &[Descriptor]) -> Vec<Hypothesis> {
        self.hypotheses_with_stats(scan_descriptors).0
    }

    /// [`MapFeatures::hypotheses`] with counts and timing.
    pub fn hypotheses_with_stats(
        &self,
        scan_descriptors: &[Descriptor],
    ) -> (Vec<Hypothesis>, HypothesisStats) {
        self.hypotheses_within(scan_descriptors, &HeadingMask::all())
    }

    /// [`MapFeatures::hypotheses_with_stats`] from the matches whose heading `headings` allows
    /// (see [`crate::heading_prior`]).
    pub fn hypotheses_within(
        &self,
        scan_descriptors: &[Descriptor],
        headings: &HeadingMask,
    ) -> (Vec<Hypothesis>, HypothesisStats) {
        let start = Instant::now();
        let c = &self.config;
        let mut stats = HypothesisStats::default();
        // The nearest keypoints are the best measured; the cap bounds the cubic triangle count.
        let mut used: Vec<usize> = (0..scan_descriptors.len())
            .filter(|&i| {
                let k = &scan_descriptors[i].keypoint;
                k.position_m.x.is_finite()
                    && k.position_m.y.is_finite()
                    && k.direction_rad.is_finite()
            })
            .collect();
        used.sort_by(|&a, &b| {
            let da = scan_descriptors[a]
                .keypoint
                .position_m
                .coords
                .norm_squared();
            let db = scan_descriptors[b]
                .keypoint
                .position_m
                .coords
                .norm_squared();
            da.total_cmp(&db).then(a.cmp(&b))
        });
        used.truncate(c.max_scan_keypoints);
        // Triangles from the nearest `max_triangle_keypoints` of them only.
        let mut corners: Vec<usize> = used
            .iter()
            .copied()
            .take(c.max_triangle_keypoints)
            .collect();
        corners.sort_unstable();
        used.sort_unstable();
        stats.scan_keypoints = used.len();
        let point = |i: usize| scan_descriptors[i].keypoint.position_m;
        let dir = |i: usize| scan_descriptors[i].keypoint.direction_rad;
        let in_range = |d: f64| (c.min_side_m..=c.max_side_m).contains(&d);
        let tol = c.side_tolerance_m;
        let dtol = c.direction_tolerance_rad;
        let mut proposals = Proposals::new(c.min_founding_score);
        let mut similarity = SimilarityMemo::new(
            scan_descriptors,
            &used,
            &self.histograms32,
            self.signatures.as_deref(),
        );

        if c.use_triangles {
            // The look-ups' runs and passing triangles, reused across the scan's triangles.
            let mut scratch = TriangleScratch::default();
            for z in 2..corners.len() {
                for y in 1..z {
                    if !in_range((point(corners[y]) - point(corners[z])).norm()) {
                        continue;
                    }
                    for x in 0..y {
                        let ids = [corners[x], corners[y], corners[z]];
                        let pts = ids.map(point);
                        if !(in_range((pts[0] - pts[1]).norm())
                            && in_range((pts[0] - pts[2]).norm()))
                        {
                            continue;
                        }
                        let Some(canon) = canonical(&pts) else {
                            continue;
                        };
                        stats.scan_triangles += 1;
                        self.match_triangle(
                            &ids,
                            &canon,
                            headings,
                            &mut similarity,
                            &mut proposals,
                            &mut stats,
                            &mut scratch,
                        );
                    }
                }
            }
        }

        if c.use_pairs {
            // Every scan pair in range, once, in its canonical order (the index holds each map pair
            // in every order that can match it): the scan keypoints `s -> t`, the direction of
            // `s -> t` and the look-up.
            struct ScanPairLookup {
                s: usize,
                t: usize,
                scan_base: f64,
                lookup: PairLookup,
            }
            let mut lookups: Vec<ScanPairLookup> = Vec::new();
            for x in 0..used.len() {
                for y in x + 1..used.len() {
                    let (a, b) = (used[x], used[y]);
                    let d = (point(a) - point(b)).norm();
                    if !in_range(d) {
                        continue;
                    }
                    stats.scan_pairs += 1;
                    // One look-up, in the pair's canonical order: the index holds every map
                    // pair in each order that can match it (see `may_match_canonical`).
                    let (mut s, mut t) = (a, b);
                    let (_, mut rs, mut rt, mut scan_base) =
                        pair_invariants(&point(s), dir(s), &point(t), dir(t));
                    if orientation([rs, rt]) < 0.0 {
                        (s, t) = (b, a);
                        (_, rs, rt, scan_base) =
                            pair_invariants(&point(s), dir(s), &point(t), dir(t));
                    }
                    let lookup = PairLookup {
                        distance_m: d,
                        relative_rad: [rs, rt],
                        bases: allowed_bases(headings, scan_base),
                    };
                    lookups.push(ScanPairLookup {
                        s,
                        t,
                        scan_base,
                        lookup,
                    });
                }
            }
            // A software pipeline over the look-ups, in their order: while look-up `k`'s pairs are
            // visited, `k + 1`'s bucket starts (prefetched a step before) give its ranges, whose
            // first records are prefetched, and `k + 2`'s starts are prefetched. The bucket starts
            // and first records were a fifth of the stage's time in a sampling profile (ACES case),
            // each read waiting for memory. The same hypotheses. Against the look-ups one at a time
            // (their first records touched, as before), in one binary, query by query in six
            // alternating passes (2026-12-24): the fast path's per-query ratio medians 0.973-0.992
            // on the two cases and two logs, 0.981 over all (the prefetches alone, on against off
            // in this pipeline: 0.966-0.973). Under callgrind the pipeline costs 1.02x the
            // instructions and 1.07x the mispredicted branches of the shipped sample.
            let (mut ranges, mut next_ranges) = (Vec::new(), Vec::new());
            // A look-up's matches (descriptor bound, map keypoints) of map pairs stored in their
            // ends' order and reversed, reused across look-ups.
            let mut forward: Vec<(f64, [usize; 2])> = Vec::new();
            let mut reversed: Vec<(f64, [usize; 2])> = Vec::new();
            let mut cut_scratch: Vec<f64> = Vec::new();
            for first in lookups.iter().take(2) {
                self.pairs.prefetch_starts(&first.lookup);
            }
            if let Some(first) = lookups.first() {
                self.pairs.ranges_near(&first.lookup, &mut ranges);
            }
            for k in 0..lookups.len() {
                if let Some(after_next) = lookups.get(k + 2) {
                    self.pairs.prefetch_starts(&after_next.lookup);
                }
                if let Some(next) = lookups.get(k + 1) {
                    self.pairs.ranges_near(&next.lookup, &mut next_ranges);
                }
                let ScanPairLookup {
                    s,
                    t,
                    scan_base,
                    lookup:
                        PairLookup {
                            distance_m: d,
                            relative_rad: [rs, rt],
                            ..
                        },
                } = lookups[k];
                // The matches of the map pairs stored as their ends' order (`ends[0] < ends[1]`)
                // and of those stored reversed, apart: each is what a look-up of one order of the
                // scan pair found when the index held one order of each map pair, and is capped
                // as that look-up's was. The reversed ones are kept as that look-up saw them (the
                // scan pair `t -> s`, the map pair `ends[1] -> ends[0]`).
                forward.clear();
                reversed.clear();
                self.pairs.visit(&ranges, |pair| {
                    stats.lookups += 1;
                    if (pair.distance_m as f64 - d).abs() > tol
                        || angle_distance(rs, pair.relative_rad[0] as f64) > dtol
                        || angle_distance(rt, pair.relative_rad[1] as f64) > dtol
                    {
                        return;
                    }
                    // The heading the match would give, before its descriptors are read.
                    if !headings.allows(pair.base_rad as f64 - scan_base) {
                        stats.turned_away += 1;
                        return;
                    }
                    let m = pair.ends.map(|e| e as usize);
                    // A match whose bound is under `min_founding_score` can only join a
                    // cluster: it is scored when the clustering finds it near one (most
                    // are near none, and their descriptors are never read).
                    let bound = similarity.pair_bound([(s, m[0]), (t, m[1])]);
                    if bound >= c.min_pair_score {
                        if m[0] < m[1] {
                            forward.push((bound, m));
                        } else {
                            reversed.push((bound, [m[1], m[0]]));
                        }
                    }
                });
                // In the order of the look-ups they stand for, `min(s, t) -> max(s, t)` first.
                let groups = if s < t {
                    [((s, t), &mut forward), ((t, s), &mut reversed)]
                } else {
                    [((t, s), &mut reversed), ((s, t), &mut forward)]
                };
                for ((s, t), matches) in groups {
                    stats.pair_matches_left_out +=
                        keep_best(matches, c.max_pair_matches, &mut cut_scratch);
                    for &(bound, m) in matches.iter() {
                        let matched = [(s, m[0]), (t, m[1])];
                        // No direction check after the fit: with two points its rotation is the
                        // turn from `s -> t` to `m0 -> m1`, so `dir(s) + theta - dir(m0)` is
                        // `rs - relative_rad[0]`, already within `dtol` (up to rounding).
                        let Some(map_from_laser) = fit_rigid_pair(
                            &[point(s), point(t)],
                            &[self.positions[m[0]], self.positions[m[1]]],
                        ) else {
                            continue;
                        };
                        if bound < c.min_founding_score {
                            stats.candidates += 1;
                            proposals.push_unscored(&map_from_laser, matched);
                            continue;
                        }
                        let score = similarity.pair_score(matched);
                        if score < c.min_pair_score {
                            continue;
                        }
                        stats.candidates += 1;
                        proposals.push(Proposal {
                            map_from_laser,
                            score,
                            source: HypothesisSource::Pair,
                            correspondences: [(s, m[0]), (t, m[1]), (usize::MAX, usize::MAX)],
                        });
                    }
                }
                std::mem::swap(&mut ranges, &mut next_ranges);
            }
        }

        // A lazily scored pair match's score, as the look-up would have computed it.
        let joiner_score = |j: &Joiner| {
            let score = similarity.pair_score(j.pair.map(|(a, b)| (a as usize, b as usize)));
            (score >= c.min_pair_score).then_some(score)
        };
        let (hypotheses, clusters) = cluster(proposals, c, c.max_hypotheses, joiner_score);
        stats.clusters = clusters;
        stats.kept = hypotheses.len();
        stats.time_s = start.elapsed().as_secs_f64();
        (hypotheses, stats)
    }

    /// Looks one scan triangle up in the index and appends the proposals of the matches (the scan's
    /// descriptors are those `similarity` scores).
    #[allow(
        clippy::too_many_arguments,
        reason = "the scan side's state, passed down as it is"
    )]
    fn match_triangle(
        &self,
        ids: &[usize; 3],
        canon: &Canonical,
        headings: &HeadingMask,
        similarity: &mut SimilarityMemo,
        proposals: &mut Proposals,
        stats: &mut HypothesisStats,
        scratch: &mut TriangleScratch,
    ) {
        let c = &self.config;
        let tol = c.side_tolerance_m;
        let dirs = ids.map(|i| similarity.scan[i].keypoint.direction_rad);
        // Which side is shortest can differ between scan and map when two sides are within tolerance:
        // every cyclic rotation whose first side could be the shortest is looked up.
        let shortest = canon.sides_m[0];
        let TriangleScratch { windows, passing } = scratch;
        for rot in 0..3 {
            let sides = [0, 1, 2].map(|k| canon.sides_m[(k + rot) % 3]);
            if sides[0] > shortest + 2.0 * tol {
                continue;
            }
            let order = [0, 1, 2].map(|k| canon.order[(k + rot) % 3]);
            let rotated = Canonical {
                sides_m: sides,
                order,
                points: [0, 1, 2].map(|k| canon.points[(k + rot) % 3]),
            };
            let relative = triangle_relative(&rotated, &[dirs[0], dirs[1], dirs[2]]);
            let codes =
                [1, 2].map(|k| DirectionCodes::window(relative[k], c.direction_tolerance_rad));
            let lo = sides.map(|s| quantise(s - tol, tol));
            let hi = sides.map(|s| quantise(s + tol, tol));
            let runs = (lo[0]..=hi[0]).flat_map(|c0| {
                (lo[1]..=hi[1]).flat_map(move |c1| {
                    self.runs
                        .bins
                        .near(relative[0], c.direction_tolerance_rad)
                        .map(move |bin| self.runs.get(c0, c1, bin))
                })
            });
            // The runs first, then the middles of their third sides, then the searches: the reads
            // of each stage are independent of one another, so their cache misses overlap.
            windows.clear();
            windows.extend(runs.filter(|run| !run.is_empty()));
            let touched = windows.iter().fold(0i32, |sum, run| {
                sum.wrapping_add(self.third_cells[(run.start + run.end) / 2])
            });
            std::hint::black_box(touched);
            for run in windows.iter_mut() {
                let thirds = &self.third_cells[run.clone()];
                let from = run.start + thirds.partition_point(|&c| c < lo[2]);
                let to = run.start + thirds.partition_point(|&c| c <= hi[2]);
                *run = from..to;
            }
            let touched = windows
                .iter()
                .filter(|w| !w.is_empty())
                .fold(0u8, |sum, w| {
                    sum.wrapping_add(self.direction_codes[w.start][0])
                });
            std::hint::black_box(touched);
            // The triangles whose direction codes pass, then their records touched, then the
            // visits: the records' misses overlap instead of each waiting behind its code (the
            // same hypotheses; 0.97x the stage on the ACES case's queries against refinement,
            // 0.98x on Intel, six alternating runs, 2026-12-18, late).
            passing.clear();
            for window in windows.iter() {
                stats.lookups += window.len();
                passing.extend(window.clone().filter(|&i| {
                    let code = &self.direction_codes[i];
                    DirectionCodes::within(code[0], codes[0])
                        && DirectionCodes::within(code[1], codes[1])
                }));
            }
            let touched = passing
                .iter()
                .fold(0.0f32, |sum, &i| sum + self.triangles[i].sides_m[0]);
            std::hint::black_box(touched);
            for tri in passing.iter().map(|&i| &self.triangles[i]) {
                if (0..3).any(|k| (tri.sides_m[k] as f64 - sides[k]).abs() > tol) {
                    continue;
                }
                // Directions in the triangle's own frame: invariant, and a cheap veto.
                if (0..3).any(|k| {
                    angle_distance(relative[k], tri.relative_rad[k] as f64)
                        > c.direction_tolerance_rad
                }) {
                    continue;
                }
                let scan_ids = order.map(|k| ids[k]);
                let map_ids = tri.vertices.map(|v| v as usize);
                let source = rotated.points;
                let target = map_ids.map(|m| self.positions[m]);
                let Some(map_from_laser) = fit_rigid_weighted(&source, &target, &[1.0; 3]) else {
                    continue;
                };
                if !headings.allows(map_from_laser.rotation.angle()) {
                    stats.turned_away += 1;
                    continue;
                }
                stats.candidates += 1;
                // Sec. 3.3: the triangle's score is the histogram intersection of its three
                // descriptor pairs (mean, so triangles and pairs share one scale).
                let score = (0..3)
                    .map(|k| similarity.get(scan_ids[k], map_ids[k]))
                    .sum::<f64>()
                    / 3.0;
                proposals.push(Proposal {
                    map_from_laser,
                    score,
                    source: HypothesisSource::Triangle,
                    correspondences: [0, 1, 2].map(|k| (scan_ids[k], map_ids[k])),
                });
            }
        }
    }
}

/// Working memory of [`MapFeatures::match_triangle`], reused across a scan's triangles.
#[derive(Default)]
struct TriangleScratch {
    /// The runs of one look-up, then the windows of their third sides.
    windows: Vec<std::ops::Range<usize>>,
    /// The triangles of the windows whose direction codes pass.
    passing: Vec<usize>,
}

/// Start of each `(c0, c1, bin)` run in the sorted triangle list (first two side cells in
/// `first..first + n`, direction bin of the first vertex): a lookup visits only the runs its side and
/// direction tolerances reach, then binary-searches the third side within each. About 0.4 % of the
/// triangles a lookup inspects pass the tolerances (2026-12-17, per query: 20 thousand inspected for
/// 80 matches on the Intel case, 35 thousand for 134 on ACES). Runs keyed on the second vertex's bin
/// too (three times the runs to binary-search, fewer triangles inspected) gave the same answers at
/// the same hypothesis time, 1.00-1.02x. Two more, 2026-12-18 (evening; the hypothesis stage alone
/// on the report's queries of Intel, ACES and freiburg-079, the minimum of 7 runs): a branch-free
/// count of a short run's third sides instead of the two binary searches, the same time (the
/// search's time is the first read of the run, not its steps); the third side's cell beside the
/// direction codes in one 8-byte array instead of two, 1.05x.
#[derive(Debug, Clone)]
struct TriangleRuns {
    first: i32,
    n: usize,
    bins: DirectionBins,
    /// `n * n * bins + 1` entries; run `(c0, c1, bin)` is `starts[i]..starts[i + 1]`,
    /// `i = ((c0 - first) * n + c1 - first) * bins + bin`.
    starts: Vec<u32>,
}

impl TriangleRuns {
    /// From the sorted keys `[c0, c1, bin, c2]` of the triangles.
    fn new(keys: &[[i32; 4]], bins: DirectionBins) -> Self {
        let Some(first) = keys.iter().map(|k| k[0].min(k[1])).min() else {
            return Self {
                first: 0,
                n: 0,
                bins,
                starts: vec![0],
            };
        };
        let last = keys.iter().map(|k| k[0].max(k[1])).max().unwrap_or(first);
        let n = (last - first + 1) as usize;
        let mut runs = Self {
            first,
            n,
            bins,
            starts: vec![0u32; n * n * bins.count + 1],
        };
        // Count each run, then prefix sums turn counts into starts (the keys are sorted, so the runs
        // are contiguous and in this order).
        for k in keys {
            let i = runs
                .index(k[0], k[1], k[2] as usize)
                .expect("keys within the runs' range");
            runs.starts[i + 1] += 1;
        }
        for i in 1..runs.starts.len() {
            runs.starts[i] += runs.starts[i - 1];
        }
        runs
    }

    fn index(&self, c0: i32, c1: i32, bin: usize) -> Option<usize> {
        let (a, b) = (c0 - self.first, c1 - self.first);
        if a < 0 || b < 0 || a as usize >= self.n || b as usize >= self.n || bin >= self.bins.count
        {
            return None;
        }
        Some((a as usize * self.n + b as usize) * self.bins.count + bin)
    }

    /// The index range of run `(c0, c1, bin)` (empty when no triangle has those cells).
    fn get(&self, c0: i32, c1: i32, bin: usize) -> std::ops::Range<usize> {
        match self.index(c0, c1, bin) {
            Some(i) => self.starts[i] as usize..self.starts[i + 1] as usize,
            None => 0..0,
        }
    }
}

/// Directions quantised to 256 codes over the circle: a conservative test of "within the
/// direction tolerance" on one byte, before the exact test on the triangle itself.
struct DirectionCodes;

impl DirectionCodes {
    const COUNT: u16 = 256;

    /// The code of an angle [rad].
    fn of(angle: f64) -> u8 {
        let width = 2.0 * PI / Self::COUNT as f64;
        floor_i64((angle + PI) / width).rem_euclid(Self::COUNT as i64) as u8
    }

    /// `(first, span)`: every angle within `tolerance` of `angle` has a code in
    /// `first, first + 1, ..., first + span` (mod 256); a window of half the circle or more
    /// admits every code.
    fn window(angle: f64, tolerance: f64) -> (u8, u16) {
        let width = 2.0 * PI / Self::COUNT as f64;
        // Two codes of slack: one for the floor of each end, one for rounding.
        let reach = (tolerance / width).floor() + 2.0;
        if reach.is_nan() || reach >= (Self::COUNT / 2) as f64 {
            return (0, u16::MAX);
        }
        let reach = reach as u8;
        (Self::of(angle).wrapping_sub(reach), 2 * reach as u16)
    }

    /// Whether `code` lies in the window `(first, span)` of [`window`](Self::window).
    fn within(code: u8, (first, span): (u8, u16)) -> bool {
        code.wrapping_sub(first) as u16 <= span
    }
}

/// The histogram intersections of the used scan keypoints with the map keypoints, each computed at
/// its first use in a scan: a keypoint pair recurs in many matched triangles and pairs (on ACES about
/// 30 thousand intersections per scan, 10-20 % of the hypothesis time).
struct SimilarityMemo<'a> {
    scan: &'a [Descriptor],
    /// The scan's histograms in single precision, by descriptor index.
    scan32: Vec<[f32; DESCRIPTOR_LEN]>,
    map: &'a [[f32; DESCRIPTOR_LEN]],
    /// The [`Signature`]s of both sides, for [`SimilarityMemo::upper_bound`] (`None`: no bounds).
    signatures: Option<(Vec<Signature>, &'a [Signature])>,
    /// Column of each scan descriptor in a block of `values` (`u32::MAX` for one not used).
    column_of: Vec<u32>,
    columns: usize,
    /// Block of each map keypoint in `values`, `u32::MAX` until the keypoint is first matched: only
    /// the keypoints a scan touches (a few thousand) get memory, which keeps it in cache on large maps.
    block_of: Vec<u32>,
    /// `columns` intersections per touched map keypoint, NaN until computed. Single precision
    /// loses nothing: an intersection is a single-precision sum divided by 4 (and half the bytes
    /// keep more of the memo in cache).
    values: Vec<f32>,
}

impl<'a> SimilarityMemo<'a> {
    fn new(
        scan: &'a [Descriptor],
        used: &[usize],
        map: &'a [[f32; DESCRIPTOR_LEN]],
        map_signatures: Option<&'a [Signature]>,
    ) -> Self {
        let scan32: Vec<[f32; DESCRIPTOR_LEN]> = scan
            .iter()
            .map(|d| d.histograms.map(|v| v as f32))
            .collect();
        let mut column_of = vec![u32::MAX; scan.len()];
        for (column, &s) in used.iter().enumerate() {
            column_of[s] = column as u32;
        }
        Self {
            scan,
            signatures: scan32
                .iter()
                .map(Signature::of)
                .collect::<Option<Vec<_>>>()
                .zip(map_signatures),
            scan32,
            map,
            column_of,
            columns: used.len(),
            block_of: vec![u32::MAX; map.len()],
            // Room for the keypoints a scan typically touches (1300 on Intel, 3200 on ACES).
            values: Vec::with_capacity(used.len() * map.len().min(1 << 12)),
        }
    }

    /// A pair match's score (Sec. 3.3: the descriptors decide how much a geometric match is
    /// worth): the mean intersection of its two keypoint pairs `(scan, map)`.
    fn pair_score(&mut self, [(s, m0), (t, m1)]: [(usize, usize); 2]) -> f64 {
        0.5 * (self.get(s, m0) + self.get(t, m1))
    }

    /// At least [`SimilarityMemo::pair_score`] of the same pairs, from their signatures alone.
    fn pair_bound(&self, [(s, m0), (t, m1)]: [(usize, usize); 2]) -> f64 {
        0.5 * (self.upper_bound(s, m0) + self.upper_bound(t, m1))
    }

    /// At least [`SimilarityMemo::get`] of `s` and `m`, from their signatures alone (no memory of
    /// the memo or of the 128-byte histograms read).
    fn upper_bound(&self, s: usize, m: usize) -> f64 {
        match &self.signatures {
            Some((scan, map)) => scan[s].intersection_bound(&map[m]),
            None => f64::INFINITY,
        }
    }

    /// `histogram_intersection` of scan descriptor `s` (one of the used) and map keypoint `m`.
    fn get(&mut self, s: usize, m: usize) -> f64 {
        if self.block_of[m] == u32::MAX {
            self.block_of[m] = (self.values.len() / self.columns) as u32;
            // A plain loop of stores (`resize`'s general path: 0.998x the fast path's instructions).
            self.values
                .extend(std::iter::repeat_n(f32::NAN, self.columns));
        }
        let i = self.block_of[m] as usize * self.columns + self.column_of[s] as usize;
        let slot = &mut self.values[i];
        if slot.is_nan() {
            let value = histogram_intersection_f32(&self.scan32[s], &self.map[m]);
            debug_assert!(value.is_nan() || f64::from(value as f32) == value);
            *slot = value as f32;
        }
        f64::from(*slot)
    }
}

/// Keeps the `cap` best of a look-up's `matches` by their descriptor bound (ties at the cut in
/// look-up order), in look-up order, and returns how many it left out. `bounds` is scratch, reused
/// across look-ups (on a large map nearly every look-up is capped).
fn keep_best(matches: &mut Vec<(f64, [usize; 2])>, cap: usize, bounds: &mut Vec<f64>) -> usize {
    if matches.len() <= cap {
        return 0;
    }
    bounds.clear();
    bounds.extend(matches.iter().map(|m| m.0));
    let cut = *bounds
        .select_nth_unstable_by(cap.max(1) - 1, |a, b| b.total_cmp(a))
        .1;
    let mut ties = cap - matches.iter().filter(|m| m.0 > cut).count();
    let before = matches.len();
    matches.retain(|m| {
        if m.0 > cut {
            return true;
        }
        let keep = m.0 == cut && ties > 0;
        ties -= usize::from(keep);
        keep
    });
    before - matches.len()
}

/// A scan's proposals, split as they come by `min_founding_score`: the founders, sorted and
/// clustered first, and the joiners, which found no cluster and keep only their pose and score (a
/// third of a proposal's bytes), in the order they were proposed. A score that compares with
/// neither (NaN) is neither.
struct Proposals {
    founding: f64,
    founders: Vec<Proposal>,
    joiners: Vec<Joiner>,
}

impl Proposals {
    fn new(founding: f64) -> Self {
        // Room for a typical scan's proposals (about a thousand founders and four thousand
        // joiners on ACES), so that they are not copied over and over as the vectors grow.
        Self {
            founding,
            founders: Vec::with_capacity(1 << 10),
            joiners: Vec::with_capacity(1 << 12),
        }
    }

    fn push(&mut self, p: Proposal) {
        if p.score >= self.founding {
            self.founders.push(p);
        } else if p.score < self.founding {
            self.joiners.push(Joiner {
                translation: p.map_from_laser.translation.vector,
                rotation: p.map_from_laser.rotation,
                score: p.score,
                pair: [(u32::MAX, u32::MAX); 2],
            });
        }
    }

    /// A pair match that can only join (its bound is under `founding`), to be scored from its
    /// keypoint pairs `(scan, map)` when the clustering finds it near a cluster.
    fn push_unscored(&mut self, map_from_laser: &Pose2, pair: [(usize, usize); 2]) {
        self.joiners.push(Joiner {
            translation: map_from_laser.translation.vector,
            rotation: map_from_laser.rotation,
            score: f64::NAN,
            pair: pair.map(|(s, m)| (s as u32, m as u32)),
        });
    }
}

/// A proposal below `min_founding_score`: it only adds its vote and score to a cluster.
#[derive(Debug, Clone, Copy)]
struct Joiner {
    translation: Vector2<f64>,
    rotation: UnitComplex<f64>,
    /// NaN until scored: a pair match whose bound ruled out founding is scored only when it is
    /// near a cluster (from `pair`, its scan and map keypoints).
    score: f64,
    pair: [(u32, u32); 2],
}

/// One matched triangle or pair before clustering.
#[derive(Debug, Clone, Copy)]
struct Proposal {
    map_from_laser: Pose2,
    score: f64,
    source: HypothesisSource,
    /// Pairs fill two entries; the third is `usize::MAX`.
    correspondences: [(usize, usize); 3],
}

/// A rectangle of clustering cells: the founders' cells grown by one.
#[derive(Debug, Clone, Copy)]
struct CellBox {
    min: (i64, i64),
    width: i64,
    height: i64,
}

impl CellBox {
    fn around(cells: &[(i64, i64)]) -> Self {
        let lo = cells
            .iter()
            .fold((i64::MAX, i64::MAX), |m, c| (m.0.min(c.0), m.1.min(c.1)));
        let hi = cells
            .iter()
            .fold((i64::MIN, i64::MIN), |m, c| (m.0.max(c.0), m.1.max(c.1)));
        let min = (lo.0.saturating_sub(1), lo.1.saturating_sub(1));
        Self {
            min,
            width: hi.0.saturating_add(2).saturating_sub(min.0).max(0),
            height: hi.1.saturating_add(2).saturating_sub(min.1).max(0),
        }
    }

    /// Its number of cells, `None` when that overflows.
    fn count(&self) -> Option<i64> {
        self.width.checked_mul(self.height)
    }

    /// The row-major index of a cell, `None` outside.
    fn index(&self, (x, y): (i64, i64)) -> Option<usize> {
        let (x, y) = (x.checked_sub(self.min.0)?, y.checked_sub(self.min.1)?);
        ((0..self.width).contains(&x) && (0..self.height).contains(&y))
            .then(|| (y * self.width + x) as usize)
    }

    /// The index of a cell whose 3 x 3 neighbours all lie inside, `None` for any other.
    fn interior_index(&self, (x, y): (i64, i64)) -> Option<usize> {
        let (x, y) = (x.wrapping_sub(self.min.0), y.wrapping_sub(self.min.1));
        (x >= 1 && y >= 1 && x < self.width - 1 && y < self.height - 1)
            .then(|| (y * self.width + x) as usize)
    }
}

/// The clustering cells within one cell of a cluster's (the 3 x 3 cells a proposal searches),
/// with the heading octants within one of the cluster's: a byte per cell over the founders' cells
/// grown by one, bit `k` for octant `k`. A proposal whose cell and octant are not marked can join
/// no cluster (its heading is within `cluster_angle_rad` of no cluster's nearby, an octant being
/// wider than that). Over 2^23 cells (proposals spread over kilometres) everything counts as
/// marked; with a heading tolerance of a tenth of a turn or more, every octant does. With the
/// octants, and the founders tested as the joiners are (2026-12-24): the same answers, the fast
/// path 0.981x (per-query ratio median in one process, on against off; the ACES case 0.955, Intel
/// 0.998). On the ACES case's queries a fifth of the searches had been a founder's with no cluster
/// near, and a quarter a joiner's with clusters near but none within the heading tolerance.
struct NearCells {
    cells: CellBox,
    octants: Option<Vec<u8>>,
    /// The octants a cluster marks, around octant 0 (rotated to the cluster's).
    spread: u8,
}

impl NearCells {
    fn around(cells: &[(i64, i64)], cluster_angle_rad: f64) -> Self {
        let cells = CellBox::around(cells);
        let octants = cells
            .count()
            .filter(|&n| n <= 1 << 23)
            .map(|n| vec![0u8; n as usize]);
        // Octant 0 and its neighbours 7 and 1, unless the tolerance could reach past them.
        let spread = if cluster_angle_rad < 0.2 * PI {
            0b1000_0011
        } else {
            u8::MAX
        };
        Self {
            cells,
            octants,
            spread,
        }
    }

    /// Marks the 3 x 3 cells around a cluster's cell (one of the cells it was built around), for
    /// the octants within one of the cluster's.
    fn mark(&mut self, (x, y): (i64, i64), octant: u32) {
        let Some(octants) = &mut self.octants else {
            return;
        };
        let mask = self.spread.rotate_left(octant);
        for dx in -1..=1 {
            for dy in -1..=1 {
                if let Some(b) = self.cells.index((x + dx, y + dy)) {
                    octants[b] |= mask;
                }
            }
        }
    }

    fn contains(&self, cell: (i64, i64), octant: u32) -> bool {
        let Some(octants) = &self.octants else {
            return true;
        };
        self.cells
            .index(cell)
            .is_some_and(|b| octants[b] & (1 << octant) != 0)
    }
}

/// The octant (0 to 7, counter-clockwise from the x axis, 45 degrees each) of a heading, from the
/// signs of its cosine and sine and which is larger: no `atan2`. Headings within 45 degrees of each
/// other lie in the same or adjacent octants.
fn heading_octant(rotation: &UnitComplex<f64>) -> u32 {
    let (upper, right) = (rotation.im >= 0.0, rotation.re >= 0.0);
    let steep = rotation.im.abs() > rotation.re.abs();
    // Quadrants 0 to 3 counter-clockwise; the first half of quadrants 0 and 2 is the flat one.
    let quadrant = 2 * u32::from(!upper) + u32::from(upper ^ right);
    2 * quadrant + u32::from(steep ^ (quadrant & 1 == 1))
}

/// The first and last cluster of each clustering cell (chained through `Tally::next`): dense over
/// the [`NearCells`] box when it has at most `DENSE_CELLS` cells, a hash map of the occupied cells
/// otherwise: a look-up's nine cells are three runs of adjacent words instead of nine hash probes.
/// With [`Proposals`] (2026-12-24, the same hypotheses and answers): the clustering 0.8-0.85x on
/// the ACES case's queries, the hypothesis stage 0.91x there and 0.94x on Intel against the
/// unchanged refinement (four alternating runs).
enum ClusterCells {
    Dense {
        cells: CellBox,
        chains: Vec<(u32, u32)>,
    },
    Sparse(HashMap<(i64, i64), (u32, u32), BuildHasherDefault<CellHasher>>),
}

impl ClusterCells {
    /// Dense when the box has at most this many cells (2 MB of chains).
    const DENSE_CELLS: i64 = 1 << 18;
    const EMPTY: (u32, u32) = (u32::MAX, u32::MAX);

    /// Over the box of `near`, for `founders` founders.
    fn over(near: &NearCells, founders: usize) -> Self {
        let cells = near.cells;
        match cells.count() {
            Some(n) if n <= Self::DENSE_CELLS => Self::Dense {
                cells,
                chains: vec![Self::EMPTY; n as usize],
            },
            _ => Self::Sparse(HashMap::with_capacity_and_hasher(
                founders,
                Default::default(),
            )),
        }
    }

    /// The (first, last) clusters of a cell, `None` when it has none.
    fn get(&self, cell: (i64, i64)) -> Option<(u32, u32)> {
        match self {
            Self::Dense { cells, chains } => cells
                .index(cell)
                .map(|i| chains[i])
                .filter(|&c| c != Self::EMPTY),
            Self::Sparse(map) => map.get(&cell).copied(),
        }
    }

    /// Calls `visit` with the first cluster of each non-empty cell of the 3 x 3 around `cell`, in
    /// the order `dx` then `dy` from -1 to 1, until it returns true.
    fn for_each_around(&self, (kx, ky): (i64, i64), mut visit: impl FnMut(u32) -> bool) {
        if let Self::Dense { cells, chains } = self {
            // Inside the box with its ring: the nine slots without a bounds check each.
            if let Some(centre) = cells.interior_index((kx, ky)) {
                let w = cells.width as usize;
                for dx in [centre - 1, centre, centre + 1] {
                    for i in [dx - w, dx, dx + w] {
                        let (head, _) = chains[i];
                        if head != u32::MAX && visit(head) {
                            return;
                        }
                    }
                }
                return;
            }
        }
        for dx in -1..=1 {
            for dy in -1..=1 {
                if let Some((head, _)) = self.get((kx + dx, ky + dy)) {
                    if visit(head) {
                        return;
                    }
                }
            }
        }
    }

    /// Makes cluster `new` the last of `cell` (a founder's cell, inside the box); returns the
    /// cluster that was last before, whose `next` becomes `new`.
    fn append(&mut self, cell: (i64, i64), new: u32) -> Option<u32> {
        let chain = match self {
            Self::Dense { cells, chains } => {
                let i = cells
                    .index(cell)
                    .expect("founders' cells lie inside the box");
                &mut chains[i]
            }
            Self::Sparse(map) => map.entry(cell).or_insert(Self::EMPTY),
        };
        if *chain == Self::EMPTY {
            *chain = (new, new);
            None
        } else {
            let last = chain.1;
            chain.1 = new;
            Some(last)
        }
    }
}

/// Greedy clustering: best proposals first, each joins the first earlier cluster within the tolerances
/// (or founds one, if it scores at least `min_founding_score`). Returns the best `max` clusters,
/// ranked, and how many there were.
///
/// On the ACES case's queries (2026-12-18, before `min_founding_score`) this was about a third of
/// the hypothesis time (12 thousand proposals per scan; the sort about a quarter of it), spent
/// mostly in memory reads of proposals, cells and clusters; with founders from 0.6 up, 0.45x that. A dense array of cells over the proposals' extent instead of the hash map,
/// with the loop reading the proposals in sorted order instead of gathering them first, gave the
/// same hypotheses at 1.0-1.05x the hypothesis time over three alternating runs.
fn cluster(
    proposals: Proposals,
    c: &TriangleConfig,
    max: usize,
    mut joiner_score: impl FnMut(&Joiner) -> Option<f64>,
) -> (Vec<Hypothesis>, usize) {
    // Order: score descending, then translation x, y and the correspondences. The key orders distinct
    // proposals totally (equal keys mean equal correspondences, hence the same fit), so an unstable
    // sort gives the stable sort's order. The sort moves 32-byte keys (`f64::total_cmp`'s integer
    // form) instead of the 96-byte proposals, which are gathered once afterwards.
    let total_order = |x: f64| {
        let bits = x.to_bits() as i64;
        bits ^ (((bits >> 63) as u64) >> 1) as i64
    };
    // Proposals below `min_founding_score` join clusters but found none: they are left out of the
    // sort and assigned after the founders, in the order they were proposed.
    let Proposals {
        founders: proposals,
        joiners,
        ..
    } = proposals;
    let mut keys: Vec<(i64, i64, i64, u32)> = proposals
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let t = p.map_from_laser.translation.vector;
            (
                !total_order(p.score),
                total_order(t.x),
                total_order(t.y),
                i as u32,
            )
        })
        .collect();
    keys.sort_unstable_by(|a, b| {
        (a.0, a.1, a.2).cmp(&(b.0, b.1, b.2)).then_with(|| {
            proposals[a.3 as usize]
                .correspondences
                .cmp(&proposals[b.3 as usize].correspondences)
        })
    });
    let founders: Vec<Proposal> = keys.iter().map(|k| proposals[k.3 as usize]).collect();
    let cell = c.cluster_distance_m.max(1e-3);
    let key = |t: &Vector2<f64>| (floor_i64(t.x / cell), floor_i64(t.y / cell));
    /// A cluster while proposals are assigned: its first (best) proposal and the tallies.
    struct Tally {
        first: usize,
        translation: Vector2<f64>,
        rotation: UnitComplex<f64>,
        votes: usize,
        support: f64,
        /// The next cluster of the same grid cell, in creation order (`NONE` at the end).
        next: u32,
    }
    const NONE: u32 = u32::MAX;
    let mut tallies: Vec<Tally> = Vec::with_capacity(founders.len());
    let max_distance_sq = c.cluster_distance_m * c.cluster_distance_m;
    // Headings within the tolerance have a rotation between them whose cosine is at least the
    // tolerance's: a dot product instead of an `atan2` per proposal.
    let min_cos = c.cluster_angle_rad.cos();
    let same_heading = |a: &UnitComplex<f64>, b: &UnitComplex<f64>| {
        c.cluster_angle_rad >= PI || a.re * b.re + a.im * b.im >= min_cos
    };
    // The first cluster within the tolerances, in the order of the 3 x 3 cells around `(kx, ky)`
    // and, within a cell, of creation.
    let find = |grid: &ClusterCells,
                tallies: &[Tally],
                cell: (i64, i64),
                t: &Vector2<f64>,
                rotation: &UnitComplex<f64>| {
        let mut found = None;
        grid.for_each_around(cell, |head| {
            let mut h = head;
            while h != NONE {
                let q = &tallies[h as usize];
                if (q.translation - t).norm_squared() <= max_distance_sq
                    && same_heading(&q.rotation, rotation)
                {
                    found = Some(h as usize);
                    return true;
                }
                h = q.next;
            }
            false
        });
        found
    };
    let founder_cells: Vec<(i64, i64)> = founders
        .iter()
        .map(|p| key(&p.map_from_laser.translation.vector))
        .collect();
    let mut near = NearCells::around(&founder_cells, c.cluster_angle_rad);
    // A founder near a cluster (in cell and octant) looks up nine cells, and most start a cluster
    // of their own; each cell's clusters are chained through the tallies (first, last).
    let mut grid = ClusterCells::over(&near, founders.len());
    for (i, (p, &cell)) in founders.iter().zip(&founder_cells).enumerate() {
        let (t, r) = (
            p.map_from_laser.translation.vector,
            p.map_from_laser.rotation,
        );
        // A founder with no cluster near its cell and octant starts one without a search (half
        // of them on the ACES case's queries).
        let octant = heading_octant(&r);
        if near.contains(cell, octant) {
            if let Some(h) = find(&grid, &tallies, cell, &t, &r) {
                tallies[h].votes += 1;
                tallies[h].support += p.score;
                continue;
            }
        }
        let new = tallies.len() as u32;
        if let Some(last) = grid.append(cell, new) {
            tallies[last as usize].next = new;
        }
        near.mark(cell, octant);
        tallies.push(Tally {
            first: i,
            translation: p.map_from_laser.translation.vector,
            rotation: p.map_from_laser.rotation,
            votes: 1,
            support: p.score,
            next: NONE,
        });
    }
    // The others, in the order they were proposed, join a cluster or nothing. Most join nothing
    // (93-95 % on the cases' and logs' queries, 2026-12-18): a cell near no cluster skips the
    // search.
    for p in &joiners {
        let cell = key(&p.translation);
        if !near.contains(cell, heading_octant(&p.rotation)) {
            continue;
        }
        let Some(h) = find(&grid, &tallies, cell, &p.translation, &p.rotation) else {
            continue;
        };
        // A lazy joiner's score: NaN never joins (nor did it as a proposal), nor does a score
        // under `min_pair_score` (never proposed).
        let score = if p.score.is_nan() {
            match joiner_score(p) {
                Some(score) if !score.is_nan() => score,
                _ => continue,
            }
        } else {
            p.score
        };
        tallies[h].votes += 1;
        tallies[h].support += score;
    }
    // Ranking by support: a pose that many independent triangles and pairs agree on beats one lucky match.
    // On Intel, ranking by support puts a correct pose first for 75.7 % of the localizable queries, by the
    // best score alone 20.5 % (pairs with two perfect-looking descriptors are common), by votes 71.9 %.
    // Creation order breaks the remaining ties, so selecting the best `max` and sorting only those is
    // the stable sort of all of them, truncated.
    let count = tallies.len();
    let mut ranked: Vec<usize> = (0..count).collect();
    let rank = |&a: &usize, &b: &usize| {
        let (ta, tb) = (&tallies[a], &tallies[b]);
        tb.support
            .total_cmp(&ta.support)
            .then(
                founders[tb.first]
                    .score
                    .total_cmp(&founders[ta.first].score),
            )
            .then(tb.votes.cmp(&ta.votes))
            .then(a.cmp(&b))
    };
    if max < count {
        ranked.select_nth_unstable_by(max, rank);
        ranked.truncate(max);
    }
    ranked.sort_unstable_by(rank);
    let hypotheses = ranked
        .iter()
        .map(|&k| {
            let t = &tallies[k];
            let p = &founders[t.first];
            Hypothesis {
                map_from_laser: p.map_from_laser,
                score: p.score,
                votes: t.votes,
                support: t.support,
                source: p.source,
                correspondences: p
                    .correspondences
                    .iter()
                    .copied()
                    .filter(|&(s, _)| s != usize::MAX)
                    .collect(),
            }
        })
        .collect();
    (hypotheses, count)
}

/// Fx-style hasher for small integer keys (the clustering's and the merge's cell coordinates): one
/// multiply per word.
#[derive(Default)]
struct CellHasher(u64);

impl Hasher for CellHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }
    fn write_i64(&mut self, x: i64) {
        self.write_u64(x as u64);
    }
    fn write_u64(&mut self, x: u64) {
        self.0 = (self.0.rotate_left(5) ^ x).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

/// A triangle in canonical order (see [`MapTriangle`]).
#[derive(Debug, Clone, Copy)]
struct Canonical {
    sides_m: [f64; 3],
    /// `order[k]` is the input index of canonical vertex `k`.
    order: [usize; 3],
    points: [Point2<f64>; 3],
}

/// Counter-clockwise order starting at the vertex that begins the shortest side; `None` for (near)
/// collinear points, whose orientation is not defined.
fn canonical(p: &[Point2<f64>; 3]) -> Option<Canonical> {
    let cross = (p[1] - p[0]).perp(&(p[2] - p[0]));
    let scale = (p[1] - p[0]).norm() * (p[2] - p[0]).norm();
    if !cross.is_finite() || cross.abs() <= 1e-3 * scale {
        return None;
    }
    let ccw = if cross > 0.0 { [0, 1, 2] } else { [0, 2, 1] };
    let side = |k: usize| (p[ccw[(k + 1) % 3]] - p[ccw[k]]).norm();
    let sides = [side(0), side(1), side(2)];
    let first = (0..3)
        .min_by(|&a, &b| sides[a].total_cmp(&sides[b]))
        .unwrap_or(0);
    let order = [0, 1, 2].map(|k| ccw[(first + k) % 3]);
    Some(Canonical {
        sides_m: [0, 1, 2].map(|k| sides[(first + k) % 3]),
        order,
        points: order.map(|i| p[i]),
    })
}

/// Direction of each canonical vertex relative to its outgoing side [rad]; `dirs` in input order.
fn triangle_relative(canon: &Canonical, dirs: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|k| {
        let e = canon.points[(k + 1) % 3] - canon.points[k];
        wrap_angle(dirs[canon.order[k]] - e.y.atan2(e.x))
    })
}

/// Distance of a pair, both directions relative to the segment `a -> b`, and the segment's
/// direction [m, rad].
fn pair_invariants(
    a: &Point2<f64>,
    dir_a: f64,
    b: &Point2<f64>,
    dir_b: f64,
) -> (f64, f64, f64, f64) {
    let e = b - a;
    let base = e.y.atan2(e.x);
    (
        e.norm(),
        wrap_angle(dir_a - base),
        wrap_angle(dir_b - base),
        base,
    )
}

/// The orientation of a pair `a -> b` whose keypoint directions relative to it are `relative`:
/// `wrap(relative[0] - relative[1] + pi)`, the turn from `b`'s direction to `a`'s reversed. It
/// changes sign with the order (`b -> a`'s relative directions are `a -> b`'s swapped and turned
/// by pi), so every scan pair has an order in which it is at least 0, its canonical order.
fn orientation(relative: [f64; 2]) -> f64 {
    wrap_angle(relative[0] - relative[1] + PI)
}

/// Whether a map pair's order can match a scan pair in its canonical order: a match's relative
/// directions are each within `direction_tolerance_rad`, so their orientations are within twice
/// that (and a rounding's slack) on the circle, and a canonical one lies in `[0, pi]`.
fn may_match_canonical(relative: [f64; 2], direction_tolerance_rad: f64) -> bool {
    let u = orientation(relative);
    let reach = 2.0 * direction_tolerance_rad + 1e-6;
    !(u > -PI + reach && u < -reach)
}

fn quantise(x: f64, cell: f64) -> i32 {
    floor_i64(x / cell).clamp(-1_000_000_000, 1_000_000_000) as i32
}

/// Viewpoints: free cells on a lattice of `viewpoint_spacing_m` with at least `min_clearance_m` to the
/// nearest occupied cell, map frame, row by row from the bottom; the lattice is widened until at most
/// `max_viewpoints` remain. Returns them and the spacing used [m].
fn viewpoints(
    grid: &OccupancyGrid,
    field: &DistanceField,
    c: &TriangleConfig,
) -> (Vec<Point2<f64>>, f64) {
    let mut step = ((c.viewpoint_spacing_m / grid.resolution_m()).round() as usize).max(1);
    loop {
        let found = lattice(grid, field, c.min_clearance_m, step);
        if found.len() <= c.max_viewpoints {
            return (found, step as f64 * grid.resolution_m());
        }
        // Viewpoints scale with the inverse square of the spacing.
        let ratio = (found.len() as f64 / c.max_viewpoints as f64).sqrt();
        step = ((step as f64 * ratio).ceil() as usize).max(step + 1);
    }
}

/// Free cells every `step` cells with at least `min_clearance_m` to the nearest occupied cell.
fn lattice(
    grid: &OccupancyGrid,
    field: &DistanceField,
    min_clearance_m: f64,
    step: usize,
) -> Vec<Point2<f64>> {
    let mut out = Vec::new();
    for row in (step / 2..grid.height()).step_by(step) {
        for col in (step / 2..grid.width()).step_by(step) {
            let cell = crate::map::Cell { col, row };
            if grid.state(cell) != CellState::Free {
                continue;
            }
            if field
                .at_cell(cell)
                .is_some_and(|d| d as f64 >= min_clearance_m)
            {
                out.push(grid.cell_center(cell));
            }
        }
    }
    out
}

/// A full-circle virtual scan from `origin` (laser frame = map axes at `origin`): `virtual_beams` beams from
/// -pi, counter-clockwise. Each ray is sphere-traced through the distance field: a step of the distance to
/// the nearest occupied cell less a cell diagonal can never jump over a wall, and the ray stops in the first
/// occupied cell (distance 0). Rays that leave the grid or exceed the range limit are no-return beams.
pub fn virtual_scan(
    grid: &OccupancyGrid,
    field: &DistanceField,
    origin: &Point2<f64>,
    c: &TriangleConfig,
) -> Scan {
    let n = c.virtual_beams;
    let increment = 2.0 * PI / n as f64;
    let res = grid.resolution_m();
    let min_step = 0.5 * res;
    let mut ranges = vec![f32::INFINITY; n];
    // Sphere tracing to the first occupied cell, the beams in turn, one step each per round (as
    // in `Verifier::trace_next`: each step waits on the distance read before it, and the reads of
    // different beams overlap). Every beam takes the steps it would take alone.
    let mut marching: Vec<(usize, Vector2<f64>, f64)> = (0..n)
        .map(|i| {
            let a = -PI + i as f64 * increment;
            (i, Vector2::new(a.cos(), a.sin()), 0.0)
        })
        .collect();
    while !marching.is_empty() {
        let mut k = 0;
        while k < marching.len() {
            let (i, u, t) = &mut marching[k];
            let done = *t > c.virtual_range_max_m
                || match field.at_point(&(origin + *u * *t)) {
                    None => true,
                    Some(d) if d as f64 <= 0.0 => {
                        ranges[*i] = *t as f32;
                        true
                    }
                    Some(d) => {
                        *t += (d as f64 - 1.5 * res).max(min_step);
                        false
                    }
                };
            if done {
                marching.swap_remove(k);
            } else {
                k += 1;
            }
        }
    }
    Scan {
        stamp_s: 0.0,
        angle_min_rad: -PI,
        angle_increment_rad: increment,
        range_min_m: 0.0,
        range_max_m: c.virtual_range_max_m,
        ranges_m: ranges,
    }
}

/// Merges observations: seeds in order of support (direction-compatible observations within
/// `merge_radius_m`), each absorbing the unassigned compatible ones within the radius. The kept observation
/// of a cluster is the member nearest the cluster mean (its position, direction and histograms stay
/// together, so the descriptor is one that was really measured there). Returns the keypoints with
/// `min_views` viewpoints, the views (viewpoint position, its keypoints) and the cluster count.
#[allow(clippy::type_complexity)]
fn merge(
    obs: &[Observation],
    viewpoint_count: usize,
    c: &TriangleConfig,
    viewpoints: &[Point2<f64>],
) -> (Vec<MapKeypoint>, Vec<(Point2<f64>, Vec<usize>)>, usize) {
    let r = c.merge_radius_m.max(1e-6);
    let r2 = r * r;
    let key = |p: &Point2<f64>| ((p.x / r).floor() as i64, (p.y / r).floor() as i64);
    // Looked up for every observation twice (its support, then as a seed): the integer hasher
    // instead of SipHash. Only looked up, never iterated, so the hasher cannot change the result.
    let mut grid: HashMap<(i64, i64), Vec<usize>, BuildHasherDefault<CellHasher>> =
        HashMap::default();
    for (i, o) in obs.iter().enumerate() {
        grid.entry(key(&o.position_m)).or_default().push(i);
    }
    let compatible = |i: usize, j: usize| {
        (obs[i].position_m - obs[j].position_m).norm_squared() <= r2
            && angle_distance(obs[i].direction_rad, obs[j].direction_rad)
                <= c.direction_tolerance_rad
    };
    let neighbours = |i: usize, out: &mut Vec<usize>| {
        out.clear();
        let (kx, ky) = key(&obs[i].position_m);
        for dx in -1..=1 {
            for dy in -1..=1 {
                if let Some(list) = grid.get(&(kx + dx, ky + dy)) {
                    out.extend(list.iter().copied().filter(|&j| compatible(i, j)));
                }
            }
        }
    };
    let support: Vec<usize> = (0..obs.len())
        .into_par_iter()
        .map(|i| {
            let mut v = Vec::new();
            neighbours(i, &mut v);
            v.len()
        })
        .collect();
    let mut order: Vec<usize> = (0..obs.len()).collect();
    order.sort_by(|&a, &b| support[b].cmp(&support[a]).then(a.cmp(&b)));
    let mut assigned = vec![false; obs.len()];
    let mut members = Vec::new();
    let mut keypoints = Vec::new();
    let mut view_lists: Vec<Vec<usize>> = vec![Vec::new(); viewpoint_count];
    let mut clusters = 0;
    for &seed in &order {
        if assigned[seed] {
            continue;
        }
        neighbours(seed, &mut members);
        members.retain(|&j| !assigned[j]);
        members.sort_unstable();
        for &j in &members {
            assigned[j] = true;
        }
        clusters += 1;
        let mut seen: Vec<u32> = members.iter().map(|&j| obs[j].viewpoint).collect();
        seen.sort_unstable();
        seen.dedup();
        if seen.len() < c.min_views {
            continue;
        }
        let mean = members
            .iter()
            .fold(Vector2::zeros(), |s, &j| s + obs[j].position_m.coords)
            / members.len() as f64;
        let kept = members
            .iter()
            .copied()
            .min_by(|&a, &b| {
                let da = (obs[a].position_m.coords - mean).norm_squared();
                let db = (obs[b].position_m.coords - mean).norm_squared();
                da.total_cmp(&db).then(a.cmp(&b))
            })
            .unwrap_or(seed);
        let o = &obs[kept];
        let id = keypoints.len();
        for &v in &seen {
            view_lists[v as usize].push(id);
        }
        keypoints.push(MapKeypoint {
            position_m: o.position_m,
            direction_rad: o.direction_rad,
            kind: o.kind,
            histograms: o.histograms,
            views: seen.len(),
        });
    }
    let views = viewpoints.iter().copied().zip(view_lists).collect();
    (keypoints, views, clusters)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose2;
    use crate::map::{Cell, FREE, OCCUPIED};
    use std::f64::consts::FRAC_PI_2;

    fn pt(x: f64, y: f64) -> Point2<f64> {
        Point2::new(x, y)
    }

    #[test]
    fn canonical_order_is_rotation_invariant_and_keeps_chirality() {
        let tri = [pt(0.0, 0.0), pt(3.0, 0.0), pt(0.5, 5.0)];
        let a = canonical(&tri).unwrap();
        // Counter-clockwise, shortest side first.
        assert!(a.sides_m[0] <= a.sides_m[1] && a.sides_m[0] <= a.sides_m[2]);
        assert!((a.points[1] - a.points[0]).perp(&(a.points[2] - a.points[0])) > 0.0);
        let moved = pose2(4.0, -2.0, 2.1);
        for perm in [[0, 1, 2], [2, 0, 1], [1, 0, 2], [0, 2, 1]] {
            let b = canonical(&perm.map(|i| moved * tri[i])).unwrap();
            for k in 0..3 {
                assert!((a.sides_m[k] - b.sides_m[k]).abs() < 1e-12);
                assert_eq!(perm[b.order[k]], a.order[k]);
            }
        }
        // The mirror image has the same sorted sides but not the same cyclic order.
        let m = canonical(&tri.map(|p| pt(p.x, -p.y))).unwrap();
        assert!((m.sides_m[0] - a.sides_m[0]).abs() < 1e-12);
        assert!((m.sides_m[1] - a.sides_m[2]).abs() < 1e-12);
        assert!((m.sides_m[1] - a.sides_m[1]).abs() > 0.5);
        assert!(canonical(&[pt(0.0, 0.0), pt(1.0, 1.0), pt(2.0, 2.0)]).is_none());
    }

    #[test]
    fn sphere_traced_virtual_scan_hits_the_walls_of_a_box() {
        // 10 x 6 m box, walls one cell thick on the border, free inside.
        let (w, h, res) = (200, 120, 0.05);
        let mut grid = OccupancyGrid::filled(w, h, res, pose2(-1.0, 2.0, 0.0), FREE).unwrap();
        for col in 0..w {
            grid.set(Cell { col, row: 0 }, OCCUPIED);
            grid.set(Cell { col, row: h - 1 }, OCCUPIED);
        }
        for row in 0..h {
            grid.set(Cell { col: 0, row }, OCCUPIED);
            grid.set(Cell { col: w - 1, row }, OCCUPIED);
        }
        let field = grid.distance_field();
        let config = TriangleConfig {
            virtual_beams: 360,
            ..Default::default()
        };
        let origin = pt(2.0, 4.5);
        let scan = virtual_scan(&grid, &field, &origin, &config);
        assert_eq!(scan.len(), 360);
        // The inner faces of the walls: x = -0.95 and 8.95, y = 2.05 and 7.95.
        for (i, &r) in scan.ranges_m.iter().enumerate() {
            let a = scan.beam_angle(i);
            let (c, s) = (a.cos(), a.sin());
            let tx = if c > 1e-9 {
                (8.95 - 2.0) / c
            } else if c < -1e-9 {
                (-0.95 - 2.0) / c
            } else {
                f64::INFINITY
            };
            let ty = if s > 1e-9 {
                (7.95 - 4.5) / s
            } else if s < -1e-9 {
                (2.05 - 4.5) / s
            } else {
                f64::INFINITY
            };
            let expected = tx.min(ty);
            assert!(
                (r as f64 - expected).abs() < 0.06,
                "beam {i}: {r} vs {expected}"
            );
        }
        // Viewpoints keep their clearance and sit on the lattice.
        let (vps, spacing) = viewpoints(&grid, &field, &config);
        assert!(!vps.is_empty());
        assert!(vps.iter().all(|v| field.at_point(v).unwrap() as f64 >= 0.3));
        assert_eq!(spacing, 0.5);
        // A budget widens the lattice until it fits.
        let capped = TriangleConfig {
            max_viewpoints: vps.len() / 5,
            ..config
        };
        let (few, wider) = viewpoints(&grid, &field, &capped);
        assert!(
            !few.is_empty() && few.len() <= vps.len() / 5,
            "{}",
            few.len()
        );
        assert!(wider > 1.0, "{wider}");
        assert!(few.iter().all(|v| field.at_point(v).unwrap() as f64 >= 0.3));
    }

    /// Fewer than `most` random clustering cells (at least one), coordinates in `[-span, span)`.
    fn random_cells(rng: &mut impl rand::Rng, most: usize, span: i64) -> Vec<(i64, i64)> {
        (0..rng.random_range(1..most))
            .map(|_| (rng.random_range(-span..span), rng.random_range(-span..span)))
            .collect()
    }

    #[test]
    fn near_cells_hold_exactly_the_cells_and_octants_within_one_of_a_marked_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let circular = |a: u32, b: u32| (a + 8 - b) % 8;
        for _ in 0..200 {
            let cells = random_cells(&mut rng, 20, 30);
            let mut near = NearCells::around(&cells, 3f64.to_radians());
            let mut marked: Vec<((i64, i64), u32)> = Vec::new();
            for &c in &cells {
                if rng.random_bool(0.5) {
                    marked.push((c, rng.random_range(0..8)));
                }
            }
            for &(c, octant) in &marked {
                near.mark(c, octant);
            }
            for x in -35..35 {
                for y in -35..35 {
                    for octant in 0..8 {
                        let expected = marked.iter().any(|&((mx, my), mo)| {
                            (mx - x).abs() <= 1
                                && (my - y).abs() <= 1
                                && [0, 1, 7].contains(&circular(octant, mo))
                        });
                        assert_eq!(
                            near.contains((x, y), octant),
                            expected,
                            "{x} {y} {octant} {marked:?}"
                        );
                    }
                }
            }
        }
        // A heading tolerance past an octant's neighbours: a cluster marks every octant.
        let mut wide = NearCells::around(&[(0, 0)], 40f64.to_radians());
        wide.mark((0, 0), 2);
        assert!((0..8).all(|octant| wide.contains((1, -1), octant)));
        assert!(!wide.contains((2, 0), 2));
        // Founders kilometres apart: no cells, every cell may hold a cluster.
        let far = NearCells::around(&[(0, 0), (1 << 20, 1 << 20)], 3f64.to_radians());
        assert!(far.contains((5, -7), 0) && far.contains((i64::MIN, i64::MAX), 7));
    }

    #[test]
    fn headings_within_the_clustering_tolerance_lie_in_the_same_or_adjacent_octants() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let tolerance = 35f64.to_radians();
        let octant_of = |angle: f64| heading_octant(&UnitComplex::new(angle));
        // Each octant is the 45 degrees it names (away from its edges' rounding).
        for k in 0..8 {
            let middle = (k as f64 + 0.5) * PI / 4.0;
            assert_eq!(octant_of(middle), k, "{k}");
            assert_eq!(octant_of(middle - 0.39), k, "{k}");
            assert_eq!(octant_of(middle + 0.39), k, "{k}");
        }
        for _ in 0..100_000 {
            let a = rng.random_range(-PI..PI);
            // Axes and diagonals, where the octants meet, as often as anywhere else.
            let a = if rng.random_bool(0.3) {
                (a / (PI / 4.0)).round() * PI / 4.0
            } else {
                a
            };
            let b = a + rng.random_range(-tolerance..=tolerance);
            let (oa, ob) = (octant_of(a), octant_of(b));
            assert!(oa < 8 && ob < 8);
            assert!(
                [0, 1, 7].contains(&((oa + 8 - ob) % 8)),
                "{a} {b} {oa} {ob}"
            );
        }
    }

    #[test]
    fn dense_cluster_cells_chain_and_visit_as_the_hash_map_does() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for _ in 0..100 {
            let cells = random_cells(&mut rng, 40, 12);
            let near = NearCells::around(&cells, 3f64.to_radians());
            let mut dense = ClusterCells::over(&near, cells.len());
            assert!(matches!(dense, ClusterCells::Dense { .. }));
            let mut sparse = ClusterCells::Sparse(HashMap::default());
            // Clusters founded in these cells, in this order: both report the same previous last.
            for (new, &cell) in cells.iter().enumerate() {
                assert_eq!(
                    dense.append(cell, new as u32),
                    sparse.append(cell, new as u32)
                );
            }
            let visits = |grid: &ClusterCells, cell, stop_at: Option<u32>| {
                let mut seen = Vec::new();
                grid.for_each_around(cell, |head| {
                    seen.push(head);
                    Some(head) == stop_at
                });
                seen
            };
            // Inside the box, on its ring and beyond it, with and without an early stop.
            for x in -16..16 {
                for y in -16..16 {
                    assert_eq!(dense.get((x, y)), sparse.get((x, y)), "{x} {y}");
                    let all = visits(&sparse, (x, y), None);
                    assert_eq!(visits(&dense, (x, y), None), all, "{x} {y}");
                    if let Some(&middle) = all.get(all.len() / 2) {
                        assert_eq!(
                            visits(&dense, (x, y), Some(middle)),
                            visits(&sparse, (x, y), Some(middle))
                        );
                    }
                }
            }
        }
        // A box too large to hold densely.
        let far = NearCells::around(&[(0, 0), (1 << 12, 1 << 12)], 3f64.to_radians());
        assert!(matches!(
            ClusterCells::over(&far, 2),
            ClusterCells::Sparse(_)
        ));
    }

    /// On the shipped Intel map and queries: the pair matches scored lazily (see
    /// [`Signature`]) give the hypotheses of matches all scored as they are found, bit for bit
    /// (their supports are sums in the same order).
    #[test]
    fn a_capped_look_up_keeps_its_best_matches_in_their_order() {
        let bounds = [0.5, 0.9, 0.7, 0.7, 0.2, 0.7, 0.8];
        let all: Vec<(f64, [usize; 2])> = bounds
            .iter()
            .enumerate()
            .map(|(i, &b)| (b, [i, i + 10]))
            .collect();
        let kept = |cap: usize| {
            let mut m = all.clone();
            let left_out = keep_best(&mut m, cap, &mut Vec::new());
            assert_eq!(left_out + m.len(), all.len());
            m.iter().map(|(_, [i, _])| *i).collect::<Vec<_>>()
        };
        // Under or at the cap nothing moves.
        assert_eq!(kept(7), (0..7).collect::<Vec<_>>());
        assert_eq!(kept(100), (0..7).collect::<Vec<_>>());
        // 0.9, 0.8, then the ties at 0.7 in look-up order as far as the cap goes.
        assert_eq!(kept(1), vec![1]);
        assert_eq!(kept(2), vec![1, 6]);
        assert_eq!(kept(3), vec![1, 2, 6]);
        assert_eq!(kept(4), vec![1, 2, 3, 6]);
        assert_eq!(kept(5), vec![1, 2, 3, 5, 6]);
        assert_eq!(kept(6), vec![0, 1, 2, 3, 5, 6]);
    }

    #[test]
    fn signature_bounds_change_no_hypothesis() {
        use crate::keypoints::{KeypointConfig, KeypointDetector};
        use crate::resample::{ResampleConfig, Resampler};
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let grid = crate::io::map_server::read_map(&root.join("maps/intel.yaml"))
            .unwrap()
            .grid;
        let resampler = Resampler::new(ResampleConfig::default()).unwrap();
        let detector = KeypointDetector::new(KeypointConfig::default()).unwrap();
        let extractor = CifExtractor::new(crate::cif::CifConfig::default()).unwrap();
        let config = TriangleConfig::default();
        let bounded =
            MapFeatures::build(&grid, &resampler, &detector, &extractor, &config).unwrap();
        assert!(bounded.signatures.is_some());
        let unbounded = MapFeatures {
            signatures: None,
            ..bounded.clone()
        };
        let mut hypotheses = 0;
        let scans = crate::io::carmen::open_laser_scans(&root.join("scans/intel-queries.clf"))
            .unwrap()
            .step_by(3);
        for record in scans {
            let scan = record.unwrap().scan.with_canonical_angles();
            let polylines = resampler.resample(&scan);
            let descriptors = extractor.describe(&polylines, &detector.detect(&polylines));
            let (lazy, lazy_stats) = bounded.hypotheses_with_stats(&descriptors);
            let (eager, eager_stats) = unbounded.hypotheses_with_stats(&descriptors);
            assert_eq!(lazy, eager);
            assert_eq!(lazy_stats.candidates, eager_stats.candidates);
            hypotheses += lazy.len();
        }
        assert!(hypotheses > 100, "{hypotheses}");
    }

    #[test]
    fn pair_buckets_hold_every_pair_within_the_tolerances() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (tol, dtol) = (0.2, 20f64.to_radians());
        let pairs: Vec<MapPair> = (0..5000)
            .map(|i| MapPair {
                distance_m: rng.random_range(1.5..15.0),
                ends: [i, i + 1],
                relative_rad: [
                    wrap_angle(rng.random_range(-PI..=PI)) as f32,
                    wrap_angle(rng.random_range(-PI..=PI)) as f32,
                ],
                base_rad: rng.random_range(-PI..=PI) as f32,
            })
            .collect();
        let index = PairIndex::new(pairs.clone(), tol, dtol);
        let within = |p: &MapPair, d: f64, r: [f64; 2]| {
            (p.distance_m as f64 - d).abs() <= tol
                && angle_distance(r[0], p.relative_rad[0] as f64) <= dtol
                && angle_distance(r[1], p.relative_rad[1] as f64) <= dtol
        };
        let mut inspected = 0;
        for q in 0..500 {
            // Queries near stored pairs (borders of buckets included) and at random.
            let (d, r) = if q % 2 == 0 {
                let p = &pairs[q * 7];
                let (dd, da, db) = (
                    rng.random_range(-tol..=tol),
                    rng.random_range(-dtol..=dtol),
                    rng.random_range(-dtol..=dtol),
                );
                (
                    p.distance_m as f64 + dd,
                    [
                        wrap_angle(p.relative_rad[0] as f64 + da),
                        wrap_angle(p.relative_rad[1] as f64 + db),
                    ],
                )
            } else {
                (
                    rng.random_range(1.0..16.0),
                    [rng.random_range(-PI..=PI), rng.random_range(-PI..=PI)],
                )
            };
            // Every base bin, or a random half of them.
            let bases: [bool; BASE_BINS] = std::array::from_fn(|_| q % 3 == 0 || rng.random());
            let mut expected: Vec<[u32; 2]> = pairs
                .iter()
                .filter(|p| within(p, d, r) && bases[base_bin(p.base_rad as f64)])
                .map(|p| p.ends)
                .collect();
            let mut found = Vec::new();
            let lookup = PairLookup {
                distance_m: d,
                relative_rad: r,
                bases,
            };
            index.near(&lookup, &mut Vec::new(), |p| {
                inspected += 1;
                if within(p, d, r) {
                    found.push(p.ends);
                }
            });
            expected.sort_unstable();
            found.sort_unstable();
            assert_eq!(found, expected, "query {q}: d {d}, r {r:?}");
        }
        // The point of the buckets: far fewer pairs inspected than a distance window would.
        assert!(inspected < 500 * 5000 / 20, "{inspected}");
    }

    #[test]
    fn canonical_look_ups_find_the_matches_of_both_orders() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        let (tol, dtol) = (0.2, 20f64.to_radians());
        // Keypoints of a 30 m square, their directions at random or on a few right angles (the
        // ambiguous orders of a rectangular building).
        let points: Vec<(Point2<f64>, f64)> = (0..300)
            .map(|i| {
                let p = pt(rng.random_range(0.0..30.0), rng.random_range(0.0..30.0));
                let dir = if i % 2 == 0 {
                    rng.random_range(-PI..PI)
                } else {
                    f64::from(rng.random_range(-2..2)) * FRAC_PI_2 + rng.random_range(-0.05..0.05)
                };
                (p, dir)
            })
            .collect();
        let record = |a: usize, b: usize| {
            let ((pa, da), (pb, db)) = (points[a], points[b]);
            let (d, ra, rb, base) = pair_invariants(&pa, da, &pb, db);
            MapPair {
                distance_m: d as f32,
                ends: [a as u32, b as u32],
                relative_rad: [ra as f32, rb as f32],
                base_rad: base as f32,
            }
        };
        let mut one_order = Vec::new();
        for a in 0..points.len() {
            for b in a + 1..points.len() {
                if (1.5..=15.0).contains(&(points[a].0 - points[b].0).norm()) {
                    one_order.push(record(a, b));
                }
            }
        }
        let canonical: Vec<MapPair> = one_order
            .iter()
            .flat_map(|p| [*p, record(p.ends[1] as usize, p.ends[0] as usize)])
            .filter(|p| may_match_canonical(p.relative_rad.map(f64::from), dtol))
            .collect();
        assert!(canonical.len() > one_order.len() && canonical.len() < 2 * one_order.len());
        let (reference, index) = (
            PairIndex::new(one_order.clone(), tol, dtol),
            PairIndex::new(canonical, tol, dtol),
        );
        // The correspondences `[(scan, map); 2]` of a scan pair `s -> t` in an index.
        let matches = |index: &PairIndex, s: (Point2<f64>, f64), t: (Point2<f64>, f64)| {
            let (d, rs, rt, _) = pair_invariants(&s.0, s.1, &t.0, t.1);
            let lookup = PairLookup {
                distance_m: d,
                relative_rad: [rs, rt],
                bases: [true; BASE_BINS],
            };
            let mut found = Vec::new();
            index.near(&lookup, &mut Vec::new(), |p| {
                if (p.distance_m as f64 - d).abs() <= tol
                    && angle_distance(rs, p.relative_rad[0] as f64) <= dtol
                    && angle_distance(rt, p.relative_rad[1] as f64) <= dtol
                {
                    found.push(p.ends);
                }
            });
            found
        };
        let mut total = 0;
        for q in 0..400 {
            // A scan pair near a map pair (within the tolerances, borders included) or at random.
            let p = &one_order[q * 13 % one_order.len()];
            let jitter = |(p, dir): (Point2<f64>, f64), rng: &mut rand_chacha::ChaCha8Rng| {
                let r = if q % 3 == 0 { 3.0 } else { 0.07 };
                (
                    pt(p.x + rng.random_range(-r..r), p.y + rng.random_range(-r..r)),
                    dir + rng.random_range(-dtol..dtol),
                )
            };
            let s = jitter(points[p.ends[0] as usize], &mut rng);
            let t = jitter(points[p.ends[1] as usize], &mut rng);
            // Both orders against the pairs stored once, as (scan keypoint 0 or 1, map keypoint).
            let mut expected: Vec<[(u8, u32); 2]> = matches(&reference, s, t)
                .into_iter()
                .map(|[x, y]| [(0, x), (1, y)])
                .chain(
                    matches(&reference, t, s)
                        .into_iter()
                        .map(|[x, y]| [(1, x), (0, y)]),
                )
                .map(|mut m| {
                    m.sort_unstable();
                    m
                })
                .collect();
            // The canonical order alone against the pairs stored in the orders that can match.
            let (_, rs, rt, _) = pair_invariants(&s.0, s.1, &t.0, t.1);
            let (first, second, ids) = if orientation([rs, rt]) >= 0.0 {
                (s, t, [0, 1])
            } else {
                (t, s, [1, 0])
            };
            let mut found: Vec<[(u8, u32); 2]> = matches(&index, first, second)
                .into_iter()
                .map(|[x, y]| {
                    let mut m = [(ids[0], x), (ids[1], y)];
                    m.sort_unstable();
                    m
                })
                .collect();
            expected.sort_unstable();
            found.sort_unstable();
            assert_eq!(found, expected, "query {q}");
            total += found.len();
        }
        assert!(total > 400, "{total}");
    }

    #[test]
    fn the_base_bins_read_hold_every_heading_the_mask_allows() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let mut read = 0;
        for _ in 0..300 {
            // A mask of one run of allowed degrees, as the prior's often are.
            let (first, len) = (rng.random_range(0..180), rng.random_range(1..60));
            let mask = HeadingMask::from_bins(|b| (b + 180 - first) % 180 < len);
            let scan_base = rng.random_range(-PI..=PI);
            let bases = allowed_bases(&mask, scan_base);
            read += bases.iter().filter(|&&b| b).count();
            for _ in 0..200 {
                let base = rng.random_range(-PI..=PI) as f32 as f64;
                if mask.allows(base - scan_base) {
                    assert!(bases[base_bin(base)], "base {base} scan {scan_base}");
                }
            }
        }
        // The point: most bins are skipped for masks of a sixth of the headings or less.
        assert!(read < 300 * BASE_BINS / 2, "{read}");
    }

    #[test]
    fn quantised_windows_cover_the_tolerance() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let tol = 0.2;
        for _ in 0..10_000 {
            // A stored side within tolerance of the query side always lies in the searched cells.
            let query = rng.random_range(1.5..15.0);
            let stored = (query + rng.random_range(-tol..=tol)) as f32 as f64;
            if (stored - query).abs() > tol {
                continue;
            }
            let c = quantise(stored, tol);
            assert!(quantise(query - tol, tol) <= c && c <= quantise(query + tol, tol));
        }
        let (d, ra, rb, _) = pair_invariants(&pt(0.0, 0.0), 0.5, &pt(0.0, 2.0), -1.0);
        assert!((d - 2.0).abs() < 1e-12);
        assert!((ra - (0.5 - PI / 2.0)).abs() < 1e-12 && (rb - (-1.0 - PI / 2.0)).abs() < 1e-12);
    }

    #[test]
    fn direction_code_windows_hold_every_angle_within_the_tolerance_and_few_others() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (mut outside, mut passed) = (0, 0);
        for _ in 0..100_000 {
            let tol = [0.05, 20f64.to_radians(), 1.0][rng.random_range(0..3)];
            // Angles as the triangles store them (f32) and as lookups compute them, wrapping.
            let query = rng.random_range(-PI..PI);
            let stored = wrap_angle(query + rng.random_range(-PI..PI)) as f32 as f64;
            let window = DirectionCodes::window(query, tol);
            let within = DirectionCodes::within(DirectionCodes::of(stored), window);
            if angle_distance(query, stored) <= tol {
                assert!(within, "query {query} stored {stored} tol {tol}");
            } else {
                outside += 1;
                passed += usize::from(within);
            }
        }
        // The test is a filter: most angles beyond the tolerance fail it.
        assert!(passed * 5 < outside, "{passed} of {outside}");
        assert!(DirectionCodes::within(0, DirectionCodes::window(0.3, 4.0)));
    }
}
