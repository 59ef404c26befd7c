//! Verification: how well a pose explains a scan, judged against the map, and the decision between
//! `localized`, `ambiguous` and `not_found`.
//!
//! Endpoint agreement alone (what a correlative matcher maximises) cannot tell a pose from its 180-degree
//! flip in a symmetric room: both put the endpoints on walls. Free space can: at the wrong pose some beams
//! pass *through* walls of the map, or the laser sits inside a wall or outside the mapped area. So a pose
//! is scored by the share of endpoints near occupied cells, minus a penalty for beams through walls, and
//! rejected when the laser is not in free space.

use crate::error::ConfigError;
use crate::geometry::{angle_diff, heading, Pose2};
use crate::map::{CellState, DistanceField, OccupancyGrid};
use crate::scan::Scan;
use nalgebra::{Point2, Vector2};
use serde::{Deserialize, Serialize};
use std::ops::ControlFlow;

/// Phases of [`Verifier::trace_next`]: a full score traces the beams in this many interleaved
/// shares. Of the 3391 full scores the fast path's lazy verification took on the cases' 396
/// queries (2026-12-18), 2508 only showed that a candidate was neither the best nor the
/// runner-up; a part of the tracing often shows it.
pub const TRACE_PHASES: usize = 4;

/// A [`Verifier::score`] in progress: the endpoints' counts (exact) and the beams through walls
/// found in the phases traced so far.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ScoreProgress {
    valid: usize,
    hits: usize,
    strict_hits: usize,
    /// Beams long enough to be traced.
    checked: usize,
    /// Beams through an occupied cell among those traced.
    through: usize,
    laser_in_free_space: bool,
    traced_phases: usize,
}

impl ScoreProgress {
    /// Whether every phase is traced: the score is exact.
    pub fn is_complete(&self) -> bool {
        self.traced_phases == TRACE_PHASES
    }
}

/// Settings of verification and of the decision.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VerifyConfig {
    /// An endpoint within this distance of an occupied cell counts as explained [m].
    pub hit_distance_m: f64,
    /// An endpoint in an unknown cell within this distance of an occupied cell also counts as
    /// explained [m]: a surface the map saw only sparsely is a scatter of occupied cells with unknown
    /// ones between, and an endpoint on it often lands a few cells from the nearest occupied one.
    /// `hit_distance_m` or less turns this off. Default 0.2.
    ///
    /// The ACES case's map is like that in its rooms: of the whole case's 10 lost 180-degree twins,
    /// the truth put more endpoints in unknown cells than the wrong twin in 8 (medians 19 % and 10 %
    /// of the valid beams), mostly within 0.3 m of an occupied cell (query 79: 56 of 57, the twin 7
    /// of 18). Measured 2026-12-18 (`auto`, two workers, with `layering.agreed_min_margin` off; right
    /// / wrong answers against 0.1, which was the rule before):
    /// - the whole cases: Intel 279 / 3 of 292 instead of 280 / 2, ACES 87 / 0 of 104 instead of
    ///   80 / 2 (76.9 -> 83.7 % right);
    /// - the report's 422 queries 365 / 3 instead of 361 / 5; every 7th query (203) 179 / 3 instead
    ///   of 177 / 3; every 5th (567) 486 / 7 instead of 481 / 10.
    ///
    /// 0.25 did about as well on the cases (Intel 279 / 3, ACES 88 / 1) and worse elsewhere (the
    /// report's queries 365 / 5, every 7th 178 / 5, every 5th 485 / 7). Counting such an endpoint
    /// only when its beam, continued, reaches the occupied cells (a wall seen from its far side)
    /// gained nothing on ACES: the occupied cells lie beside those endpoints, not behind them. The
    /// fast path's acceptance tiers, the fallback's seed and the pose polish keep the strict hits
    /// ([`PoseScore::strict_score`]), on which they were tuned; with the new hits for them too, at
    /// 0.25, a 180-degree twin 4.4 m off passed a tier on the Intel case (query 18).
    pub unknown_hit_distance_m: f64,
    /// A beam passes through a wall when an occupied cell lies on it more than this before its
    /// endpoint [m]: covers the wall thickness and pose error.
    ///
    /// Measured and not adopted (2026-12-18): occupied cells of small 8-connected groups treated as
    /// clutter (people, chairs) by the free-space checks. On freiburg-079 a run of queries (126-175
    /// of the corrected log's second half) loses the truth this way: it keeps most endpoints on walls
    /// (hit fraction 0.65-0.95) while 18-30 % of its beams cross small occupied specks around the
    /// robot, so it scores 0.1-0.3. Groups under 10 cells made free for these checks: on every 5th
    /// localizable query of freiburg-079 (335) `auto` went from 285 right / 7 wrong to 295 / 7, but
    /// on the whole ACES case from 87 / 0 to 81 / 4 (5 cells: 79 / 3), whose sparsely seen walls
    /// are such groups and tell its 180-degree twins apart. Linking groups within 0.2-0.3 m
    /// (ACES 80-82 / 3) or making free only groups with no unknown cell beside them (freiburg-079
    /// 286 / 7) lost the gain or kept the harm. Groups of at most 9 cells with at least 60 % of the
    /// cells around them free (the sparse walls have unknown cells behind them), read through a mask
    /// by the march: freiburg-079 293 / 8, the whole cases Intel 279 / 3 and ACES 89 / 1, but on the
    /// report's 422 queries `auto` 364 / 3 against 365 / 3 (17 outcomes moved, both ways: the wrong
    /// runner-ups that crossed specks rose too, and margins shrank) and `cif` 313 / 24 against
    /// 312 / 20.
    pub through_wall_margin_m: f64,
    /// Score lost per unit share of beams through walls.
    pub through_wall_penalty: f64,
    /// Beams longer than this are not checked for walls on the way [m] (cost, and far walls are thin).
    pub max_check_range_m: f64,
    /// Closest allowed distance from the laser to an occupied cell [m].
    pub min_clearance_m: f64,
    /// Least score for an answer at all.
    pub min_score: f64,
    /// The best must beat the best distinct runner-up by this much to be `localized`.
    pub min_margin: f64,
    /// A best below `min_score` is still `localized` when its score reaches this, its hit fraction
    /// reaches `weak_min_hit_fraction` and it beats the runner-up by `weak_min_margin`: most endpoints
    /// on walls and nothing else close means the beams through walls that pulled the score down are the
    /// map's fault (a door closed while it was built, a person in it), not the pose's.
    pub weak_min_score: f64,
    /// See `weak_min_score`.
    pub weak_min_hit_fraction: f64,
    /// See `weak_min_score`.
    pub weak_min_margin: f64,
    /// Two poses farther apart than this are distinct hypotheses [m].
    pub distinct_distance_m: f64,
    /// Or whose headings differ by more than this [rad].
    pub distinct_angle_rad: f64,
}

impl Default for VerifyConfig {
    fn default() -> Self {
        Self {
            hit_distance_m: 0.1,
            unknown_hit_distance_m: 0.2,
            through_wall_margin_m: 0.3,
            through_wall_penalty: 2.0,
            max_check_range_m: 30.0,
            min_clearance_m: 0.1,
            // Measured on every 5th localizable query of the five corrected logs and the two cases:
            // 0.6 left 9 % of right answers below the bar on Intel; at 0.45 a margin of 0.08 keeps
            // wrong answers at 1.1 % (0.06: 2.5 %, 0.10: 0.9 % with 2.5 points fewer right ones).
            min_score: 0.45,
            min_margin: 0.08,
            // In the report's queries before this rule, 12 `auto` answers of 420 (14 of `cif`, 17 of
            // `bnb`) were not_found with the right pose as the best candidate and cleared these bars;
            // none with a wrong one did (a weak margin of 0.2 would have let one through). Held out
            // (every 7th query, 203): +2 right, none wrong. A hit fraction of 0.45 instead of 0.6
            // (2026-12-13): +2 right, none wrong in `auto` on the report's queries (+1 / 0 `bnb`,
            // +3 / +1 `cif`, the wrong one a 1.06 m slide along an ACES corridor); no change on every
            // 7th; 0.4 let the same through.
            weak_min_score: 0.25,
            weak_min_hit_fraction: 0.45,
            weak_min_margin: 0.25,
            distinct_distance_m: 0.5,
            distinct_angle_rad: 10f64.to_radians(),
        }
    }
}

impl VerifyConfig {
    /// Checks every field once.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let fields = [
            ("hit_distance_m", self.hit_distance_m),
            ("unknown_hit_distance_m", self.unknown_hit_distance_m),
            ("through_wall_margin_m", self.through_wall_margin_m),
            ("through_wall_penalty", self.through_wall_penalty),
            ("max_check_range_m", self.max_check_range_m),
            ("min_clearance_m", self.min_clearance_m),
            ("min_score", self.min_score),
            ("min_margin", self.min_margin),
            ("weak_min_score", self.weak_min_score),
            ("weak_min_hit_fraction", self.weak_min_hit_fraction),
            ("weak_min_margin", self.weak_min_margin),
            ("distinct_distance_m", self.distinct_distance_m),
            ("distinct_angle_rad", self.distinct_angle_rad),
        ];
        for (field, value) in fields {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ConfigError {
                    field,
                    message: format!("must be a finite number >= 0, got {value}"),
                });
            }
        }
        Ok(())
    }
}

/// How well one pose explains one scan.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PoseScore {
    /// Share of valid endpoints within `hit_distance_m` of an occupied cell.
    pub hit_fraction: f64,
    /// Share of checked beams that pass through an occupied cell before their endpoint.
    pub through_wall_fraction: f64,
    /// Whether the laser stands inside the map, not in a wall and at least `min_clearance_m` from one.
    pub laser_in_free_space: bool,
    /// `hit_fraction - penalty * through_wall_fraction`, or 0 when the laser is not in free space.
    pub score: f64,
    /// [`hit_fraction`](Self::hit_fraction) counting only endpoints within `hit_distance_m` of an
    /// occupied cell (none in unknown cells near one).
    pub strict_hit_fraction: f64,
    /// [`score`](Self::score) from `strict_hit_fraction`.
    pub strict_score: f64,
}

impl PoseScore {
    /// The score as the strict one: `score` and `hit_fraction` replaced by their strict forms.
    pub fn strict(&self) -> PoseScore {
        PoseScore {
            score: self.strict_score,
            hit_fraction: self.strict_hit_fraction,
            ..*self
        }
    }
}

/// How the map explains one endpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Hit {
    /// Within `hit_distance_m` of an occupied cell.
    Strict,
    /// In an unknown cell within `unknown_hit_distance_m` of one.
    NearUnknown,
    Miss,
}

/// The map side of verification, built once per map.
///
/// Measured and not adopted (2026-12-18, evening): the endpoint tests read from bit masks of the
/// cells that count as hits (strict, near unknown) and as the coarse ranking's, 217 KB each on
/// ACES instead of the field's 7 MB. The same answers, but the cache misses moved to the sphere
/// tracing, which had found the endpoints' cells warm: the hypotheses 0.95x, the refinement and
/// the decision 1.05-1.3x, the fast path no faster.
#[derive(Debug, Clone)]
pub struct Verifier {
    grid: OccupancyGrid,
    distances: DistanceField,
    /// Per cell (row-major, as `distances`), what the endpoint tests read: the bits of
    /// [`CellClass`], one byte instead of a distance and a cell state. The endpoint counts of every
    /// bound and the coarse counts that rank hypotheses read only these, a quarter of the bytes
    /// the distance field takes, so more of them stay in cache.
    classes: Vec<u8>,
    /// The distance [m] whose bit `CellClass::COARSE` holds ([`Self::with_coarse_distance`]).
    coarse_distance_m: Option<f64>,
    config: VerifyConfig,
}

/// The bits of [`Verifier`]'s cell classes.
struct CellClass;

impl CellClass {
    /// Within `hit_distance_m` of an occupied cell.
    const STRICT: u8 = 1;
    /// Unknown and within `unknown_hit_distance_m` of an occupied cell.
    const NEAR_UNKNOWN: u8 = 2;
    /// Not occupied and at least `min_clearance_m` from an occupied cell: the laser may stand.
    const STAND: u8 = 4;
    /// Within the coarse distance of an occupied cell.
    const COARSE: u8 = 8;
}

impl Verifier {
    /// Precomputes the distance field of `grid` and its cell classes (one byte per cell).
    pub fn new(grid: &OccupancyGrid, config: VerifyConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        let distances = grid.distance_field();
        let classes = grid
            .cells()
            .iter()
            .zip(distances.distances_m())
            .map(|(&value, &d)| {
                let (d, state) = (d as f64, OccupancyGrid::classify(value));
                let mut class = 0;
                if d <= config.hit_distance_m {
                    class |= CellClass::STRICT;
                }
                if d <= config.unknown_hit_distance_m && state == CellState::Unknown {
                    class |= CellClass::NEAR_UNKNOWN;
                }
                if state != CellState::Occupied && d >= config.min_clearance_m {
                    class |= CellClass::STAND;
                }
                class
            })
            .collect();
        Ok(Self {
            grid: grid.clone(),
            distances,
            classes,
            coarse_distance_m: None,
            config,
        })
    }

    /// The verifier with the cells within `distance_m` of an occupied cell marked, so that
    /// [`coarse_hits`](Self::coarse_hits) at that distance reads one byte per endpoint.
    pub fn with_coarse_distance(mut self, distance_m: f64) -> Self {
        // `MapIndex::with_layering` sets it again on every switch; most keep the distance.
        if self.coarse_distance_m == Some(distance_m) {
            return self;
        }
        for (class, &d) in self.classes.iter_mut().zip(self.distances.distances_m()) {
            *class &= !CellClass::COARSE;
            if d as f64 <= distance_m {
                *class |= CellClass::COARSE;
            }
        }
        self.coarse_distance_m = Some(distance_m);
        self
    }

    /// The class bits of the cell holding `p_map` (0 outside the grid: no hit, no standing).
    fn class_at(&self, p_map: &Point2<f64>) -> u8 {
        self.distances
            .index_of(p_map)
            .map_or(0, |i| self.classes[i])
    }

    /// The settings.
    pub fn config(&self) -> &VerifyConfig {
        &self.config
    }

    /// The distance field [m] to the nearest occupied cell.
    pub fn distances(&self) -> &DistanceField {
        &self.distances
    }

    /// Scores `map_from_laser` for `scan`.
    pub fn score(&self, scan: &Scan, map_from_laser: &Pose2) -> PoseScore {
        let mut progress = self.start_score(scan, map_from_laser);
        while !progress.is_complete() {
            self.trace_next(scan, map_from_laser, &mut progress);
        }
        self.score_of(&progress)
    }

    /// [`score`](Self::score) when its strict score reaches `min_strict_score`, `None` otherwise:
    /// the tracing stops as soon as the bound falls under it (the bound never falls below the
    /// score).
    pub fn score_reaching(
        &self,
        scan: &Scan,
        map_from_laser: &Pose2,
        min_strict_score: f64,
    ) -> Option<PoseScore> {
        let mut progress = self.start_score(scan, map_from_laser);
        loop {
            let bound = self.score_of(&progress);
            if bound.strict_score < min_strict_score {
                return None;
            }
            if progress.is_complete() {
                return Some(bound);
            }
            self.trace_next(scan, map_from_laser, &mut progress);
        }
    }

    /// [`score`](Self::score) begun: the endpoints counted, no beam traced yet. The score is then
    /// completed phase by phase ([`trace_next`](Self::trace_next)), and [`score_of`](Self::score_of)
    /// gives an upper bound of it in between (exact once complete): a candidate that cannot win
    /// is set aside after a part of the tracing.
    pub fn start_score(&self, scan: &Scan, map_from_laser: &Pose2) -> ScoreProgress {
        let laser = Point2::from(map_from_laser.translation.vector);
        self.count_endpoints(scan, map_from_laser, self.laser_may_stand(&laser))
    }

    /// The endpoint counts of a score (hits, strict hits, beams long enough to trace), nothing
    /// traced.
    fn count_endpoints(
        &self,
        scan: &Scan,
        map_from_laser: &Pose2,
        laser_in_free_space: bool,
    ) -> ScoreProgress {
        let c = &self.config;
        let mut progress = ScoreProgress {
            laser_in_free_space,
            ..ScoreProgress::default()
        };
        let _ = self.visit_endpoint_hits(scan, map_from_laser, |_, r, hit| {
            progress.valid += 1;
            // Counted without a branch on the kind of hit (a coin toss per beam): a strict hit
            // counts in both, a hit near unknown cells in `hits` only.
            progress.strict_hits += usize::from(hit == Hit::Strict);
            progress.hits += usize::from(hit != Hit::Miss);
            if r <= c.max_check_range_m && r > c.through_wall_margin_m {
                progress.checked += 1;
            }
            ControlFlow::Continue(())
        });
        progress
    }

    /// Calls `visit` with each valid beam of `scan` (its index and range) and the kind of hit its
    /// endpoint is at `map_from_laser`, until it breaks: what the endpoint counts read. A loop
    /// around `visit` rather than an iterator, which took 1 % more of the fast path's
    /// instructions (callgrind, the shipped sample).
    fn visit_endpoint_hits(
        &self,
        scan: &Scan,
        map_from_laser: &Pose2,
        mut visit: impl FnMut(usize, f64, Hit) -> ControlFlow<()>,
    ) -> ControlFlow<()> {
        let laser = Point2::from(map_from_laser.translation.vector);
        for (i, direction) in beam_directions(scan, heading(map_from_laser)) {
            let Some(r) = scan.valid_range(i) else {
                continue;
            };
            visit(i, r, self.hit(&(laser + direction * r)))?;
        }
        ControlFlow::Continue(())
    }

    /// Traces the next of the [`TRACE_PHASES`] interleaved shares of the beams (beam `i` in phase
    /// `i % TRACE_PHASES`) for beams that pass through an occupied cell. Nothing once complete.
    pub fn trace_next(&self, scan: &Scan, map_from_laser: &Pose2, progress: &mut ScoreProgress) {
        if progress.is_complete() {
            return;
        }
        let c = &self.config;
        let phase = progress.traced_phases;
        progress.traced_phases += 1;
        let laser = Point2::from(map_from_laser.translation.vector);
        let resolution = self.grid.resolution_m();
        let step_min = 0.5 * resolution;
        let distances = self.distances.distances_m();
        // Every beam starts at the laser's cell.
        let laser_cell = self.distances.index_of(&laser);
        // The beams of this phase that get traced: (direction, distance so far, where to stop, the
        // cell at the distance so far). Room for the phase's share of the beams: a collect of a
        // filtered iterator grows the vector from 4 (four copies for a 180-beam scan, on every
        // phase of every trace).
        let mut marching: Vec<(Vector2<f64>, f64, f64, Option<usize>)> =
            Vec::with_capacity(scan.ranges_m.len().div_ceil(TRACE_PHASES));
        marching.extend(
            beam_directions(scan, heading(map_from_laser))
                .filter(|&(i, _)| i % TRACE_PHASES == phase)
                .filter_map(|(i, direction)| {
                    let r = scan.valid_range(i)?;
                    (r <= c.max_check_range_m && r > c.through_wall_margin_m).then_some((
                        direction,
                        0.0,
                        r - c.through_wall_margin_m,
                        laser_cell,
                    ))
                }),
        );
        // Sphere tracing on the distance field: a step of (distance - one cell) cannot jump over an
        // occupied cell, so the march is exact to a cell and takes few steps in open space. Each
        // step waits on the distance read before it, so the beams march in turn, one step each per
        // round: the reads of different beams overlap instead of queueing behind one another. Every
        // beam takes the steps it took marched alone (`stop` > 0, so each takes at least one), so
        // the counts are the same (2026-12-18, evening: the decision's tracing 0.55-0.6x the time
        // on the report's queries of Intel, ACES and freiburg-079). A step's cell is found, and its
        // distance prefetched, as the step is taken, a round before the beam reads it: the same
        // answers, the fast path 0.958-0.962x (per-query ratio medians in one process, on against
        // off, three runs, 2026-12-24).
        while !marching.is_empty() {
            let mut k = 0;
            while k < marching.len() {
                let (direction, t, stop, cell) = &mut marching[k];
                let done = match cell.map(|i| distances[i]) {
                    Some(0.0) => {
                        progress.through += 1;
                        true
                    }
                    Some(d) => {
                        *t += (d as f64 - resolution).max(step_min);
                        *t >= *stop || {
                            *cell = self.distances.index_of(&(laser + *direction * *t));
                            if let Some(i) = *cell {
                                crate::prefetch(&distances[i]);
                            }
                            false
                        }
                    }
                    None => true,
                };
                if done {
                    marching.swap_remove(k);
                } else {
                    k += 1;
                }
            }
        }
    }

    /// The score of `progress`: [`score`](Self::score)'s when complete, before that an upper bound
    /// of it (the beams not yet traced counted as clear of walls).
    pub fn score_of(&self, progress: &ScoreProgress) -> PoseScore {
        let c = &self.config;
        if progress.valid == 0 {
            return PoseScore {
                hit_fraction: 0.0,
                through_wall_fraction: 0.0,
                laser_in_free_space: progress.laser_in_free_space,
                score: 0.0,
                strict_hit_fraction: 0.0,
                strict_score: 0.0,
            };
        }
        let hit_fraction = progress.hits as f64 / progress.valid as f64;
        let strict_hit_fraction = progress.strict_hits as f64 / progress.valid as f64;
        let through_wall_fraction = progress.through as f64 / progress.checked.max(1) as f64;
        let penalised = |fraction: f64| {
            if progress.laser_in_free_space {
                (fraction - c.through_wall_penalty * through_wall_fraction).max(0.0)
            } else {
                0.0
            }
        };
        PoseScore {
            hit_fraction,
            through_wall_fraction,
            laser_in_free_space: progress.laser_in_free_space,
            score: penalised(hit_fraction),
            strict_hit_fraction,
            strict_score: penalised(strict_hit_fraction),
        }
    }

    /// Upper bounds of [`score`](Self::score)`(scan, map_from_laser).score` and `.strict_score` at a
    /// tenth of its cost: the hit fraction and the strict hit fraction when the laser is in free space
    /// (the scores subtract the through-wall penalty from them), 0 otherwise (the scores are 0 then
    /// too). No sphere tracing.
    pub fn score_bounds(&self, scan: &Scan, map_from_laser: &Pose2) -> (f64, f64) {
        let laser = Point2::from(map_from_laser.translation.vector);
        if !self.laser_may_stand(&laser) {
            return (0.0, 0.0);
        }
        // With nothing traced the penalty is 0: the scores are the hit fractions.
        let bounds = self.score_of(&self.count_endpoints(scan, map_from_laser, true));
        (bounds.score, bounds.strict_score)
    }

    /// The strict hits behind [`score_bounds`](Self::score_bounds)' strict bound (0 where the laser
    /// may not stand) when there are at least `min_hits`; `None` as soon as the beams left cannot
    /// reach that many.
    pub fn strict_hits_reaching(
        &self,
        scan: &Scan,
        map_from_laser: &Pose2,
        min_hits: usize,
    ) -> Option<usize> {
        let laser = Point2::from(map_from_laser.translation.vector);
        if !self.laser_may_stand(&laser) {
            return (min_hits == 0).then_some(0);
        }
        let beams = scan.len();
        let mut hits = 0;
        let counted = self.visit_endpoint_hits(scan, map_from_laser, |i, _, hit| {
            // Beams `i..` may all hit: `hits` cannot end higher than this.
            if hits + (beams - i) < min_hits {
                return ControlFlow::Break(());
            }
            hits += usize::from(hit == Hit::Strict);
            ControlFlow::Continue(())
        });
        (counted.is_continue() && hits >= min_hits).then_some(hits)
    }

    /// The share of `endpoints` (laser frame) that `map_from_laser` places within `distance_m` of an
    /// occupied cell, 0 when the laser may not stand there: a tolerant score of an unrefined pose,
    /// whose endpoints sit a few centimetres to decimetres off the walls. No sphere tracing, no trig.
    pub fn coarse_hit_fraction(
        &self,
        endpoints: &[Point2<f64>],
        map_from_laser: &Pose2,
        distance_m: f64,
    ) -> f64 {
        match self.coarse_hits(endpoints, map_from_laser, distance_m, None) {
            Some(hits) if !endpoints.is_empty() => hits as f64 / endpoints.len() as f64,
            _ => 0.0,
        }
    }

    /// The count behind [`coarse_hit_fraction`](Self::coarse_hit_fraction), when it exceeds
    /// `to_beat`; `None` as soon as the endpoints left cannot take it past `to_beat`. A ranking that
    /// keeps only the best few counts passes the last one it keeps: most poses are given up after a
    /// fraction of their endpoints, and the ranking is the one over full counts.
    pub fn coarse_hits(
        &self,
        endpoints: &[Point2<f64>],
        map_from_laser: &Pose2,
        distance_m: f64,
        to_beat: Option<usize>,
    ) -> Option<usize> {
        let can_beat = |hits: usize, left: usize| to_beat.is_none_or(|beat| hits + left > beat);
        let laser = Point2::from(map_from_laser.translation.vector);
        if !self.laser_may_stand(&laser) {
            return can_beat(0, 0).then_some(0);
        }
        let precomputed = self.coarse_distance_m == Some(distance_m);
        let mut hits = 0;
        for (i, p) in endpoints.iter().enumerate() {
            if !can_beat(hits, endpoints.len() - i) {
                return None;
            }
            let end = map_from_laser * *p;
            let hit = if precomputed {
                self.class_at(&end) & CellClass::COARSE != 0
            } else {
                self.distances
                    .at_point(&end)
                    .is_some_and(|d| d as f64 <= distance_m)
            };
            hits += usize::from(hit);
        }
        can_beat(hits, 0).then_some(hits)
    }

    /// Whether the laser may stand at `laser` for scoring: in free space and at least
    /// `min_clearance_m` from a wall.
    fn laser_may_stand(&self, laser: &Point2<f64>) -> bool {
        self.class_at(laser) & CellClass::STAND != 0
    }

    /// How the map explains a beam's endpoint (map frame).
    fn hit(&self, end: &Point2<f64>) -> Hit {
        let class = self.class_at(end);
        if class & CellClass::STRICT != 0 {
            Hit::Strict
        } else if class & CellClass::NEAR_UNKNOWN != 0 {
            Hit::NearUnknown
        } else {
            Hit::Miss
        }
    }

    /// Whether the laser may stand at a point: inside the grid and not in an occupied cell. Unknown
    /// cells are allowed: a map built by someone else often leaves the places a robot stood unknown
    /// (27 of the 292 reference poses of the Intel case are in unknown cells, some over 1 m from a
    /// free one); a pose outside the building is caught by its beams crossing the outer walls.
    pub fn in_free_space(&self, p_map: &Point2<f64>) -> bool {
        self.grid
            .world_to_cell(p_map)
            .is_some_and(|cell| self.grid.state(cell) != CellState::Occupied)
    }

    /// Whether two poses are distinct hypotheses (not the same answer twice).
    pub fn distinct(&self, a: &Pose2, b: &Pose2) -> bool {
        (a.translation.vector - b.translation.vector).norm() > self.config.distinct_distance_m
            || angle_diff(heading(a), heading(b)).abs() > self.config.distinct_angle_rad
    }

    /// Decides from scored poses: the best, its best distinct runner-up, and the status.
    ///
    /// Every miss counts the same, in known free space or in unknown space. Measured and not adopted
    /// (2026-12-18, `auto`, two workers, with the strict hits of that time, before
    /// `unknown_hit_distance_m`): a miss in an unknown cell (the map never saw there) counting only a
    /// weight w in the hit fraction's denominator. On 8 of the whole ACES case's 10 lost
    /// 180-degree twins the true pose puts more of its endpoints in unknown cells than the wrong twin
    /// (medians 19 % and 10 %).
    /// - Scoring every pose so: w 0.5 took the ACES case from 76.9 / 1.9 % to 79.8 / 2.9 % and the
    ///   Intel case from 95.9 / 0.7 to 95.2 / 0.7; w 0.25 to 82.7 / 2.9 and 94.5 / 1.0. On the
    ///   report's 422 queries 85.5 / 1.2 became 86.0 / 1.4 (w 0.5) and 86.3 / 1.7 (w 0.25).
    /// - Only to break near-ties (a second decision on these scores when this one is `ambiguous`):
    ///   w 0.25 took the ACES case to 78.8 / 1.9 (queries 191 and 205 right), Intel unchanged, the
    ///   report's queries to 86.0 / 1.2, but every 5th query (567) from 84.8 / 1.8 to 86.1 / 2.3 and
    ///   every 7th (203) from 87.2 / 1.5 to 88.2 / 2.5. w 0 and 0.5 did the same or worse on every 7th
    ///   (88.7 / 3.0 and 87.7 / 2.5). The new wrong answers are repeated rooms 5-31 m away on
    ///   freiburg-079 and Intel, whose misses also fall in unknown cells, so the discount chose the
    ///   pose with fewer hits (freiburg-079 query 1095: 291 hits and 67 misses in unknown cells
    ///   against 335 hits and 14 at the right pose).
    pub fn decide(&self, scored: &[(Pose2, PoseScore)]) -> Decision {
        self.decide_by(scored.len(), |i| scored[i])
    }

    /// [`decide`](Self::decide) over `count` scored poses, the `i`-th from `scored(i)`: what the
    /// localizer's decisions (several per query while the scores settle) read without gathering
    /// the poses first.
    pub fn decide_by(
        &self,
        count: usize,
        scored: impl Fn(usize) -> (Pose2, PoseScore),
    ) -> Decision {
        // The best: the first of the highest scores (in `f64::total_cmp`'s order); the runner-up:
        // the first of the highest scores distinct from it. A stable sort by descending score
        // puts them first.
        let score = |i: usize| scored(i).1.score;
        let Some((best, best_score)) = first_highest(0..count, score) else {
            return Decision {
                status: Status::NotFound,
                best: None,
                runner_up: None,
            };
        };
        let best_pose = scored(best).0;
        let runner = first_highest(
            (0..count).filter(|&i| i != best && self.distinct(&scored(i).0, &best_pose)),
            score,
        );
        let runner_up = runner.map(|(i, _)| i);
        let runner_score = runner.map_or(0.0, |(_, score)| score);
        let c = &self.config;
        let margin = best_score - runner_score;
        let weak_but_clear = best_score >= c.weak_min_score
            && scored(best).1.hit_fraction >= c.weak_min_hit_fraction
            && margin >= c.weak_min_margin;
        let status = if best_score < c.min_score {
            if weak_but_clear {
                Status::Localized
            } else {
                Status::NotFound
            }
        } else if margin < c.min_margin {
            Status::Ambiguous
        } else {
            Status::Localized
        };
        Decision {
            status,
            best: Some(best),
            runner_up,
        }
    }
}

/// The first of `candidates` with the highest `score` (in `f64::total_cmp`'s order), and its score.
fn first_highest(
    candidates: impl Iterator<Item = usize>,
    score: impl Fn(usize) -> f64,
) -> Option<(usize, f64)> {
    candidates.fold(None, |best, i| {
        let value = score(i);
        match best {
            Some((_, top)) if value.total_cmp(&top).is_le() => best,
            _ => Some((i, value)),
        }
    })
}

/// The outcome of a localization.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// One pose explains the scan clearly better than any other.
    Localized,
    /// Distinct poses explain it about equally well (a corridor, a repeated room).
    Ambiguous,
    /// No pose explains it well enough.
    NotFound,
}

impl Status {
    /// The EVAL.md spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Localized => "localized",
            Status::Ambiguous => "ambiguous",
            Status::NotFound => "not_found",
        }
    }
}

/// The decision over a set of scored poses, by index into that set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Decision {
    /// The status.
    pub status: Status,
    /// Index of the best pose, if any.
    pub best: Option<usize>,
    /// Index of the best pose distinct from it, if any.
    pub runner_up: Option<usize>,
}

/// Each beam of `scan` with its unit direction in the map frame for a laser at `laser_heading`: one
/// `sin_cos` per scan, then a turn by the beam increment per beam (a rounding drift of about 1e-14
/// over a scan) instead of two trigonometric calls per beam, which were most of a polish's time.
fn beam_directions(
    scan: &Scan,
    laser_heading: f64,
) -> impl Iterator<Item = (usize, Vector2<f64>)> + '_ {
    let (sin0, cos0) = (scan.beam_angle(0) + laser_heading).sin_cos();
    let (sin_step, cos_step) = scan.angle_increment_rad.sin_cos();
    (0..scan.len()).scan(Vector2::new(cos0, sin0), move |direction, i| {
        let current = *direction;
        *direction = Vector2::new(
            current.x * cos_step - current.y * sin_step,
            current.x * sin_step + current.y * cos_step,
        );
        Some((i, current))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn beam_directions_follow_the_beam_angles() {
        let scan = Scan {
            stamp_s: 0.0,
            angle_min_rad: -std::f64::consts::PI,
            angle_increment_rad: std::f64::consts::PI / 360.0,
            range_min_m: 0.1,
            range_max_m: 30.0,
            ranges_m: vec![1.0; 720],
        };
        let laser_heading = 2.5;
        let mut count = 0;
        for (i, direction) in beam_directions(&scan, laser_heading) {
            let a = scan.beam_angle(i) + laser_heading;
            assert!(
                (direction - Vector2::new(a.cos(), a.sin())).norm() < 1e-12,
                "beam {i}"
            );
            count += 1;
        }
        assert_eq!(count, 720);
    }
    use crate::geometry::pose2;
    use crate::map::{Cell, FREE, OCCUPIED, UNKNOWN};
    use rand::{Rng, SeedableRng};

    /// A 10 x 4 m room (walls one cell thick) with a short stub wall inside near one end, so it is not
    /// symmetric; unknown outside.
    fn room() -> OccupancyGrid {
        let res = 0.05;
        let (w, h) = (220, 100);
        let mut grid = OccupancyGrid::filled(w, h, res, pose2(-1.0, -1.0, 0.0), UNKNOWN).unwrap();
        for row in 0..h {
            for col in 0..w {
                let p = grid.cell_center(Cell { col, row });
                let inside = p.x > 0.0 && p.x < 10.0 && p.y > 0.0 && p.y < 4.0;
                let wall = (p.x.abs() < 0.03 || (p.x - 10.0).abs() < 0.03)
                    && (-0.03..4.03).contains(&p.y)
                    || (p.y.abs() < 0.03 || (p.y - 4.0).abs() < 0.03)
                        && (-0.03..10.03).contains(&p.x)
                    || ((p.x - 8.0).abs() < 0.03 && p.y < 1.5 && p.y > 0.0);
                if wall {
                    grid.set(Cell { col, row }, OCCUPIED);
                } else if inside {
                    grid.set(Cell { col, row }, FREE);
                }
            }
        }
        grid
    }

    /// A pose in or around `room()`, at any heading: lasers inside, in walls and outside.
    fn random_pose_around_the_room(rng: &mut impl Rng) -> Pose2 {
        pose2(
            rng.random_range(-1.0..11.0),
            rng.random_range(-1.0..5.0),
            rng.random_range(-3.2..3.2),
        )
    }

    /// Ray casts a 360-beam scan in `grid` from `map_from_laser` by marching.
    fn simulate(grid: &OccupancyGrid, map_from_laser: &Pose2) -> Scan {
        let n = 360;
        let inc = 2.0 * std::f64::consts::PI / n as f64;
        let laser = Point2::from(map_from_laser.translation.vector);
        let ranges = (0..n)
            .map(|i| {
                let a = -std::f64::consts::PI + i as f64 * inc + heading(map_from_laser);
                let mut t = 0.0;
                while t < 20.0 {
                    let p = laser + nalgebra::Vector2::new(a.cos(), a.sin()) * t;
                    if grid
                        .world_to_cell(&p)
                        .is_some_and(|c| grid.state(c) == CellState::Occupied)
                    {
                        return t as f32;
                    }
                    t += 0.01;
                }
                f32::INFINITY
            })
            .collect();
        Scan {
            stamp_s: 0.0,
            angle_min_rad: -std::f64::consts::PI,
            angle_increment_rad: inc,
            range_min_m: 0.1,
            range_max_m: 30.0,
            ranges_m: ranges,
        }
    }

    #[test]
    fn the_true_pose_beats_its_flip_through_free_space() {
        let grid = room();
        let verifier = Verifier::new(&grid, VerifyConfig::default()).unwrap();
        let truth = pose2(6.5, 2.2, 0.3);
        let scan = simulate(&grid, &truth);
        let good = verifier.score(&scan, &truth);
        assert!(good.laser_in_free_space);
        assert!(good.hit_fraction > 0.95, "{good:?}");
        assert!(good.through_wall_fraction < 0.01, "{good:?}");
        // The 180-degree flip about the room centre puts most endpoints on walls too, but the stub wall's
        // beams now cross the far wall.
        let flip = pose2(10.0 - 6.5, 4.0 - 2.2, 0.3 + std::f64::consts::PI);
        let bad = verifier.score(&scan, &flip);
        assert!(bad.through_wall_fraction > 0.0, "{bad:?}");
        assert!(bad.score < good.score - 0.1, "{bad:?} vs {good:?}");
        // Outside the grid or inside a wall is never a pose.
        assert!(
            !verifier
                .score(&scan, &pose2(-1.5, 2.0, 0.0))
                .laser_in_free_space
        );
        // Outside the room but inside the grid (unknown) is allowed, but the beams cross the walls.
        let outside = verifier.score(&scan, &pose2(-0.5, 2.0, 0.3));
        assert!(outside.laser_in_free_space);
        assert!(outside.through_wall_fraction > 0.3, "{outside:?}");
        assert!(outside.score < 0.1, "{outside:?}");
        assert!(
            !verifier
                .score(&scan, &pose2(0.0, 2.0, 0.0))
                .laser_in_free_space
        );
        assert_eq!(verifier.score(&scan, &pose2(0.0, 2.0, 0.0)).score, 0.0);
    }

    #[test]
    fn cell_classes_answer_as_the_distance_field_and_the_cell_states() {
        let grid = room();
        let field = grid.distance_field();
        let state = |p: &Point2<f64>| grid.world_to_cell(p).map(|c| grid.state(c));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
        // No clearance: only the cell state keeps the laser out of walls.
        for min_clearance_m in [0.15, 0.0] {
            let config = VerifyConfig {
                // Apart, so that each bit is tested on its own.
                hit_distance_m: 0.1,
                unknown_hit_distance_m: 0.2,
                min_clearance_m,
                ..VerifyConfig::default()
            };
            let plain = Verifier::new(&grid, config.clone()).unwrap();
            let coarse = Verifier::new(&grid, config.clone())
                .unwrap()
                .with_coarse_distance(0.3);
            let mut seen = [0usize; 4];
            for _ in 0..20_000 {
                let p = Point2::new(rng.random_range(-1.5..11.5), rng.random_range(-1.5..5.5));
                let expected_hit = match field.at_point(&p) {
                    Some(d) if d as f64 <= config.hit_distance_m => Hit::Strict,
                    Some(d)
                        if d as f64 <= config.unknown_hit_distance_m
                            && state(&p) == Some(CellState::Unknown) =>
                    {
                        Hit::NearUnknown
                    }
                    _ => Hit::Miss,
                };
                assert_eq!(coarse.hit(&p), expected_hit, "{p}");
                let stands = state(&p).is_some_and(|s| s != CellState::Occupied)
                    && field
                        .at_point(&p)
                        .is_some_and(|d| d as f64 >= config.min_clearance_m);
                assert_eq!(coarse.laser_may_stand(&p), stands, "{p}");
                seen[expected_hit as usize] += 1;
                seen[3] += usize::from(stands);
            }
            assert!(seen.iter().all(|&n| n > 100), "{seen:?}");
            // The coarse bit counts as the field does, at its distance and at any other.
            let truth = pose2(6.5, 2.2, 0.3);
            let scan = simulate(&grid, &truth);
            let endpoints: Vec<Point2<f64>> =
                scan.endpoints().into_iter().map(|(_, p)| p).collect();
            for _ in 0..300 {
                let pose = random_pose_around_the_room(&mut rng);
                for distance in [0.3, 0.2] {
                    assert_eq!(
                        coarse.coarse_hits(&endpoints, &pose, distance, None),
                        plain.coarse_hits(&endpoints, &pose, distance, None),
                        "{pose:?} {distance}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_coarse_hit_fraction_tolerates_small_offsets_and_falls_with_large_ones() {
        let grid = room();
        let verifier = Verifier::new(&grid, VerifyConfig::default()).unwrap();
        let truth = pose2(6.5, 2.2, 0.3);
        let scan = simulate(&grid, &truth);
        let endpoints: Vec<Point2<f64>> = scan.endpoints().into_iter().map(|(_, p)| p).collect();
        let at = |pose: &Pose2| verifier.coarse_hit_fraction(&endpoints, pose, 0.3);
        assert!(at(&truth) > 0.99, "{}", at(&truth));
        // 0.15 m and half a degree off, as an unrefined hypothesis is: still most within 0.3 m,
        // while the strict hits (0.1 m) have fallen.
        let near = pose2(6.65, 2.2, 0.3 + 0.5f64.to_radians());
        assert!(at(&near) > 0.8, "{}", at(&near));
        let strict = verifier.score_bounds(&scan, &near).1;
        assert!(strict < at(&near) - 0.1, "{strict} {}", at(&near));
        // A pose a metre and 20 degrees off explains far fewer.
        let far = pose2(5.5, 1.5, 0.3 + 20f64.to_radians());
        assert!(at(&far) < 0.6, "{}", at(&far));
        // No laser in a wall or outside the grid, and no endpoints, score 0.
        assert_eq!(at(&pose2(0.0, 2.0, 0.0)), 0.0);
        assert_eq!(at(&pose2(-5.0, 2.0, 0.0)), 0.0);
        assert_eq!(verifier.coarse_hit_fraction(&[], &truth, 0.3), 0.0);
        // The count to beat: the full count when it is beaten, nothing when it is not.
        for pose in [truth, near, far, pose2(0.0, 2.0, 0.0)] {
            let hits = verifier.coarse_hits(&endpoints, &pose, 0.3, None).unwrap();
            assert_eq!(hits as f64 / endpoints.len() as f64, at(&pose));
            for to_beat in [0, hits.saturating_sub(1), hits, hits + 1, endpoints.len()] {
                let expected = (hits > to_beat).then_some(hits);
                let counted = verifier.coarse_hits(&endpoints, &pose, 0.3, Some(to_beat));
                assert_eq!(counted, expected, "{pose:?} {hits} {to_beat}");
            }
        }
    }

    #[test]
    fn the_score_bound_is_the_hit_fraction_and_never_below_the_score() {
        let grid = room();
        let verifier = Verifier::new(&grid, VerifyConfig::default()).unwrap();
        let scan = simulate(&grid, &pose2(6.5, 2.2, 0.3));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut penalised = 0;
        for _ in 0..300 {
            let pose = random_pose_around_the_room(&mut rng);
            let score = verifier.score(&scan, &pose);
            let (bound, strict_bound) = verifier.score_bounds(&scan, &pose);
            assert!(bound >= score.score, "{bound} < {score:?}");
            assert!(
                strict_bound >= score.strict_score,
                "{strict_bound} < {score:?}"
            );
            if score.laser_in_free_space {
                assert_eq!(bound, score.hit_fraction, "{score:?}");
                penalised += usize::from(score.score < score.hit_fraction);
            } else {
                assert_eq!(bound, 0.0);
            }
        }
        // The bound is loose exactly where beams cross walls, which random poses do often.
        assert!(penalised > 50, "{penalised}");
    }

    #[test]
    fn a_score_reaching_a_threshold_is_the_score_exactly_when_it_does() {
        let grid = room();
        let verifier = Verifier::new(&grid, VerifyConfig::default()).unwrap();
        let scan = simulate(&grid, &pose2(6.5, 2.2, 0.3));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
        let (mut reached, mut missed) = (0, 0);
        for _ in 0..300 {
            let pose = random_pose_around_the_room(&mut rng);
            let full = verifier.score(&scan, &pose);
            // Around the score, on both sides and at it.
            let threshold = match rng.random_range(0..3) {
                0 => full.strict_score,
                _ => full.strict_score + rng.random_range(-0.1..0.1),
            };
            match verifier.score_reaching(&scan, &pose, threshold) {
                Some(score) => {
                    assert_eq!(score, full);
                    assert!(full.strict_score >= threshold);
                    reached += 1;
                }
                None => {
                    assert!(full.strict_score < threshold, "{full:?} {threshold}");
                    missed += 1;
                }
            }
        }
        assert!(reached > 20 && missed > 20, "{reached} {missed}");
    }

    #[test]
    fn strict_hits_reaching_a_count_are_the_strict_bounds_numerator_exactly_when_they_do() {
        let grid = room();
        let verifier = Verifier::new(&grid, VerifyConfig::default()).unwrap();
        let mut scan = simulate(&grid, &pose2(6.5, 2.2, 0.3));
        // Some beams without a return: the count is over the valid ones.
        for r in scan.ranges_m.iter_mut().step_by(7) {
            *r = f32::NAN;
        }
        let valid = (0..scan.len())
            .filter(|&i| scan.valid_range(i).is_some())
            .count();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(19);
        let (mut reached, mut missed) = (0, 0);
        for _ in 0..300 {
            let pose = random_pose_around_the_room(&mut rng);
            let hits = (verifier.score_bounds(&scan, &pose).1 * valid as f64).round() as usize;
            // Around the count, on both sides and at it.
            let min_hits = match rng.random_range(0..3) {
                0 => hits,
                _ => (hits as i64 + rng.random_range(-20..20)).max(0) as usize,
            };
            match verifier.strict_hits_reaching(&scan, &pose, min_hits) {
                Some(count) => {
                    assert_eq!(count, hits);
                    assert!(hits >= min_hits);
                    reached += 1;
                }
                None => {
                    assert!(hits < min_hits, "{hits} {min_hits}");
                    missed += 1;
                }
            }
        }
        assert!(reached > 20 && missed > 20, "{reached} {missed}");
    }

    #[test]
    fn a_score_traced_phase_by_phase_falls_to_the_full_score_and_never_below() {
        let grid = room();
        let verifier = Verifier::new(&grid, VerifyConfig::default()).unwrap();
        let scan = simulate(&grid, &pose2(6.5, 2.2, 0.3));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut tightened_early = 0;
        for _ in 0..300 {
            let pose = random_pose_around_the_room(&mut rng);
            let full = verifier.score(&scan, &pose);
            let mut progress = verifier.start_score(&scan, &pose);
            // Begun, it is the cheap bound.
            let first = verifier.score_of(&progress);
            assert_eq!(
                (first.score, first.strict_score),
                verifier.score_bounds(&scan, &pose)
            );
            let mut last = first;
            for phase in 0..TRACE_PHASES {
                assert!(!progress.is_complete());
                verifier.trace_next(&scan, &pose, &mut progress);
                let now = verifier.score_of(&progress);
                assert!(
                    now.score <= last.score && now.score >= full.score,
                    "{now:?}"
                );
                assert!(
                    now.strict_score <= last.strict_score && now.strict_score >= full.strict_score
                );
                if phase + 1 < TRACE_PHASES && now.score < first.score {
                    tightened_early += 1;
                }
                last = now;
            }
            assert!(progress.is_complete());
            assert_eq!(last, full);
            // Nothing more to trace.
            verifier.trace_next(&scan, &pose, &mut progress);
            assert_eq!(verifier.score_of(&progress), full);
        }
        assert!(tightened_early > 50, "{tightened_early}");
    }

    #[test]
    fn endpoints_in_unknown_cells_near_a_wall_are_hits_and_in_free_cells_misses() {
        let grid = room();
        let pose = pose2(6.5, 2.2, 0.3);
        let scan = simulate(&grid, &pose);
        // The map holds the room's outer walls 0.2 m too far out and knows nothing of the 0.2 m in
        // front of them: every endpoint on them lands in an unknown cell about 0.2 m from the
        // nearest occupied one.
        let mut far_faces = OccupancyGrid::filled(
            grid.width() + 8,
            grid.height() + 8,
            grid.resolution_m(),
            pose2(-1.2, -1.2, 0.0),
            UNKNOWN,
        )
        .unwrap();
        for row in 0..far_faces.height() {
            for col in 0..far_faces.width() {
                let cell = Cell { col, row };
                let p = far_faces.cell_center(cell);
                let outer_wall = (-0.23..=10.23).contains(&p.x)
                    && (-0.23..=4.23).contains(&p.y)
                    && !((-0.17..=10.17).contains(&p.x) && (-0.17..=4.17).contains(&p.y));
                let inside = (0.03..=9.97).contains(&p.x) && (0.03..=3.97).contains(&p.y);
                let inner_wall = (p.x - 8.0).abs() < 0.03 && (0.0..1.5).contains(&p.y);
                if outer_wall || inner_wall {
                    far_faces.set(cell, OCCUPIED);
                } else if inside {
                    far_faces.set(cell, FREE);
                }
            }
        }
        let config = |unknown_hit_distance_m| VerifyConfig {
            unknown_hit_distance_m,
            ..VerifyConfig::default()
        };
        let tolerant = Verifier::new(&far_faces, config(0.25))
            .unwrap()
            .score(&scan, &pose);
        let strict = Verifier::new(&far_faces, config(0.1))
            .unwrap()
            .score(&scan, &pose);
        assert!(tolerant.hit_fraction > 0.95, "{tolerant:?}");
        assert!(strict.hit_fraction < 0.3, "{strict:?}");
        assert_eq!(tolerant.strict_score, strict.score);
        // The same endpoints in known free space 0.2 m before a wall are misses: the map saw
        // through there.
        let mut seen = far_faces.clone();
        for row in 0..seen.height() {
            for col in 0..seen.width() {
                let cell = Cell { col, row };
                let p = seen.cell_center(cell);
                let gap = (-0.17..=10.17).contains(&p.x) && (-0.17..=4.17).contains(&p.y);
                if gap && seen.state(cell) == CellState::Unknown {
                    seen.set(cell, FREE);
                }
            }
        }
        let through = Verifier::new(&seen, config(0.25))
            .unwrap()
            .score(&scan, &pose);
        assert!(through.hit_fraction < 0.3, "{through:?}");
    }

    #[test]
    fn decision_abstains_when_the_runner_up_is_as_good() {
        let grid = room();
        let verifier = Verifier::new(&grid, VerifyConfig::default()).unwrap();
        let s = |score: f64| PoseScore {
            hit_fraction: score,
            through_wall_fraction: 0.0,
            laser_in_free_space: true,
            score,
            strict_hit_fraction: score,
            strict_score: score,
        };
        let a = pose2(2.0, 2.0, 0.0);
        let near_a = pose2(2.1, 2.0, 0.02);
        let far = pose2(7.0, 2.0, 0.0);
        // The same answer twice is not a runner-up.
        let d = verifier.decide(&[(a, s(0.9)), (near_a, s(0.89)), (far, s(0.5))]);
        assert_eq!(
            (d.status, d.best, d.runner_up),
            (Status::Localized, Some(0), Some(2))
        );
        let d = verifier.decide(&[(far, s(0.85)), (a, s(0.9))]);
        assert_eq!(
            (d.status, d.best, d.runner_up),
            (Status::Ambiguous, Some(1), Some(0))
        );
        let d = verifier.decide(&[(a, s(0.3))]);
        assert_eq!(d.status, Status::NotFound);
        // Below min_score but with most endpoints on walls and nothing close: localized.
        let weak = |score: f64, hit_fraction: f64| PoseScore {
            hit_fraction,
            through_wall_fraction: (hit_fraction - score) / 2.0,
            laser_in_free_space: true,
            score,
            strict_hit_fraction: hit_fraction,
            strict_score: score,
        };
        let d = verifier.decide(&[(a, weak(0.35, 0.75)), (far, weak(0.05, 0.4))]);
        assert_eq!((d.status, d.best), (Status::Localized, Some(0)));
        // ... not with a runner-up within the weak margin, few hits, or a very low score.
        let d = verifier.decide(&[(a, weak(0.35, 0.75)), (far, weak(0.2, 0.5))]);
        assert_eq!(d.status, Status::NotFound);
        let d = verifier.decide(&[(a, weak(0.35, 0.4))]);
        assert_eq!(d.status, Status::NotFound);
        let d = verifier.decide(&[(a, weak(0.2, 0.9))]);
        assert_eq!(d.status, Status::NotFound);
        assert_eq!(verifier.decide(&[]).status, Status::NotFound);
    }

    #[test]
    fn the_best_and_runner_up_are_the_first_two_distinct_of_a_stable_sort_by_score() {
        let grid = room();
        let verifier = Verifier::new(&grid, VerifyConfig::default()).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        let mut with_runner_up = 0;
        for _ in 0..2000 {
            // Few poses and few score levels: ties of score, and poses not distinct from the best.
            let scored: Vec<(Pose2, PoseScore)> = (0..rng.random_range(0..8))
                .map(|_| {
                    let pose = pose2(
                        rng.random_range(0..3) as f64,
                        1.0,
                        rng.random_range(0..2) as f64 * 0.01,
                    );
                    let score = match rng.random_range(0..6) {
                        0 => f64::NAN,
                        k => k as f64 * 0.2,
                    };
                    let s = PoseScore {
                        hit_fraction: 0.5,
                        through_wall_fraction: 0.0,
                        laser_in_free_space: true,
                        score,
                        strict_hit_fraction: 0.5,
                        strict_score: score,
                    };
                    (pose, s)
                })
                .collect();
            let mut order: Vec<usize> = (0..scored.len()).collect();
            order.sort_by(|&i, &j| scored[j].1.score.total_cmp(&scored[i].1.score));
            let best = order.first().copied();
            let runner_up = best.and_then(|best| {
                order[1..]
                    .iter()
                    .copied()
                    .find(|&i| verifier.distinct(&scored[i].0, &scored[best].0))
            });
            let d = verifier.decide(&scored);
            assert_eq!((d.best, d.runner_up), (best, runner_up), "{scored:?}");
            with_runner_up += usize::from(runner_up.is_some());
        }
        assert!(with_runner_up > 500, "{with_runner_up}");
    }
}
