//! Weighted ICP: refines a pose hypothesis `map_from_laser` against the map's occupied cells.
//!
//! Dense scan endpoints pull towards the nearest occupied point along its normal (point-to-line, which
//! lets a scan slide along a wall instead of snagging on its cells), with a Cauchy robust kernel.
//! Keypoints that carry a CIF descriptor pull point-to-point towards the nearest map keypoint, weighted
//! as in the paper by w = 1/C, C the squared distance between the two descriptors (Nakamura & Wakita,
//! Sec. 3.5), so corners whose neighbourhoods agree dominate. Gauss-Newton on (x, y, theta); the
//! covariance comes from the final Hessian, scaled by the residual variance (Censi 2007 uses the same
//! first-order estimate for ICP).
//!
//! A refinement runs in two phases: correspondences read from the lookup cell alone while the pose
//! still moves (`IcpConfig::approximate_until_m`), then the exact nearest point until the updates
//! are negligible or the cost stalls (`IcpConfig::stall_cost_change`); a caller may stop a
//! refinement that can no longer matter ([`IcpMap::refine_while`]).
//!
//! Measured and not adopted (2026-12-18, `cif` on the whole cases): the dense term as the distance to
//! the nearest map point read from a bilinearly interpolated distance transform, with its gradient
//! (Fitzgibbon 2003's LM-ICP), instead of the nearest-point lookup and normals. An iteration costs
//! about 0.6 as much, but runs took more of them (a mean of 26.5 instead of 21: the interpolated
//! field is only piecewise smooth, and the 1e-4 stop is rarely met), so refinement took 0.74-0.79x
//! the time; Intel 249 right / 14 wrong against 248 / 16, ACES 76 / 2 against 76 / 0. With a 1e-3
//! stop, refinement 0.6x and in `auto` Intel 280 / 3, ACES 85 / 1 against 279 / 3 and 87 / 0.

use crate::error::ConfigError;
use crate::geometry::{floor_i64, pose2, voxel_filter, Pose2};
use crate::map::{distance_transform_1d, transform_columns, Scratch};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, Point2, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Settings of the ICP stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IcpConfig {
    /// Most Gauss-Newton iterations. Default 30 (15 took 0.7-0.75x the refinement time, but the fast
    /// path alone gave one more wrong answer on every 3rd localizable query of the ACES case). On
    /// the two cases' fast-path queries (2026-12-17) a refinement ran a median of 20 (Intel) and 21
    /// (ACES) iterations, and 25 % / 29 % of them stopped at this cap.
    ///
    /// In traces of the Intel case's refinements, those that reached the cap were wrong hypotheses
    /// with a third of the points or fewer in correspondence, sliding a centimetre per iteration
    /// with a cost that no longer falls. Stopping a run once its cost per residual had fallen less
    /// than 1 % over 3 iterations at the final correspondence distance (2026-12-18, `cif` on the
    /// whole cases) halved the iterations (a mean of 21 -> 11) and took refinement to 0.62x, but
    /// Intel went from 248 right / 16 wrong to 248 / 15 and ACES from 76 / 0 to 74 / 2. Held to
    /// runs with fewer than 30 % of the points in correspondence it changed no answer and saved 7 %
    /// of the iterations; under 50 %, ACES lost 2 right answers.
    pub max_iterations: usize,
    /// Correspondences farther than this are dropped in the first iteration [m].
    pub initial_max_distance_m: f64,
    /// ... shrinking geometrically to this by the last iterations [m].
    pub final_max_distance_m: f64,
    /// Factor applied to the correspondence distance each iteration.
    pub distance_decay: f64,
    /// Scale of the Cauchy kernel [m].
    pub kernel_scale_m: f64,
    /// Residuals below this count as inliers in the result [m].
    pub inlier_distance_m: f64,
    /// Neighbours within this radius estimate a map point's normal [m].
    pub normal_radius_m: f64,
    /// Scan keypoints look for a map keypoint within this radius [m].
    pub feature_radius_m: f64,
    /// Weight of a keypoint pair relative to a dense point, per unit of 1/C.
    pub feature_gain: f64,
    /// 1/C is capped here so identical descriptors (C = 0) do not take over.
    pub max_inverse_descriptor_distance: f64,
    /// Stop when an update moves less than this [m] ... Default 1e-4 (with `converged_rotation_rad`).
    /// 1e-3 m and 1e-3 rad (2026-12-17): refinement 0.87-0.91x on the two cases' queries, but on the
    /// report's 422 (two workers) `auto` 85.3 % right / 1.2 % wrong against 85.5 / 1.2, `cif` 73.0 /
    /// 5.0 against 73.9 / 4.5.
    pub converged_translation_m: f64,
    /// ... and turns less than this [rad].
    pub converged_rotation_rad: f64,
    /// Fewer dense correspondences than this is a failure.
    pub min_correspondences: usize,
    /// Cell [m] of the nearest-map-point lookup grid that replaces the k-d tree in the dense
    /// correspondence search (an exact distance transform that keeps the nearest point of each cell;
    /// the point returned is the nearest to the cell's centre, at most half a cell diagonal from the
    /// exact one). 0 uses the k-d tree. Default 0.05 m, the resolution of the maps we see.
    ///
    /// The query searches the 3 x 3 cells around the point's cell. Tried 2026-12-15: the 2 x 2 cells
    /// whose centres surround the point changed 3 outcomes of every 5th query (566; in `auto` one
    /// more right and one fewer wrong); refinement took 0.82-0.88x the time in the first of two
    /// alternating runs and 0.91-1.22x in the second, so its gain is unproven. The point's cell
    /// alone (refinement 0.67x) made 6 more answers of every 5th query wrong, mostly freiburg-079.
    pub lookup_cell_m: f64,
    /// Lookup grids of more cells than this are not built (the k-d tree answers instead).
    pub max_lookup_cells: usize,
    /// Voxel-filter cell [m] of the scan points ICP aligns ([`IcpMap::scan_points`]): one point per
    /// square of this side. 0 keeps them all. Default 0: at 0.15 m refinement takes about 0.7x the
    /// time, but `auto`'s answers move both ways: on the report's 422 queries 86.0 % right / 0.9 %
    /// wrong instead of 85.3 / 1.4, on every 7th (203) 86.2 / 1.5 instead of 86.7 / 2.0, on every
    /// 5th (566) 84.6 / 2.7 instead of 84.6 / 1.9 (freiburg-079: 10 wrong instead of 6); 0.12 m and
    /// 0.2 m did no better on the report's queries (84.6 / 1.4, 85.8 / 1.9).
    ///
    /// Nor did coarse-to-fine (2026-12-18): every 3rd point until an update is under 1e-3, then at
    /// most 3 iterations on all points. Refinement took 0.6x the time on the cases' queries, but on
    /// the report's 422 `auto` went from 86.3 % right / 0.9 % wrong to 85.3 / 1.2 (`cif` 78.2 / 3.3
    /// -> 78.2 / 3.1). Run to convergence on all points, the fine stage took 16 more iterations
    /// after 17 coarse ones (21 in all without it): the subsample's optimum is not the full set's.
    pub scan_voxel_m: f64,
    /// ICP starts in an approximate phase, in which a point's correspondence is the map point
    /// nearest to the centre of its lookup cell (one read instead of the 3 x 3 neighbourhood's
    /// list), and turns exact when an update moves less than this [m] and turns less than this
    /// [rad], or when the cost stalls (`stall_cost_change`). 0 keeps every iteration exact; without
    /// a lookup grid every iteration is exact. Default 1e-3.
    ///
    /// Measured 2026-12-18 (the cases' queries, `cif`, one thread): an approximate iteration costs
    /// 0.69x an exact one; with the default (and no other change) the refinements ran 57 thousand
    /// approximate and 23 thousand exact iterations on the Intel case instead of 70 thousand exact
    /// ones, refinement 0.85x. On every 2nd localizable query of the five logs (1225) `auto` went
    /// from 1023 right / 16 wrong to 1021 / 18 and `cif` from 923 / 46 to 928 / 40; on the whole
    /// cases (396) `auto` from 367 / 3 to 369 / 3. The answers that moved sat at the decision's
    /// margin (0.08 -> 0.09 and the like). The point's cell alone for every iteration (2026-12-15)
    /// had made 6 more answers of every 5th query wrong: the exact phase is what keeps them.
    pub approximate_until_m: f64,
    /// The approximate phase aligns every `approximate_stride`-th scan point (their dense terms
    /// weighted by the stride, so the keypoint pairs keep their share); the exact phase aligns
    /// them all. 1 uses every point. Default 1.
    ///
    /// Measured 2026-12-18 (evening), 2 against 1: refinement 0.85x on the cases' queries (`cif`,
    /// one thread). Answers moved both ways at the margin on the large samples: every 2nd
    /// localizable query of the five logs (1225) `auto` 1023 right / 19 wrong -> 1031 / 20, `cif`
    /// 931 / 42 -> 934 / 44; the whole cases (396) `auto` 368 / 2 -> 364 / 3, `cif` 344 / 9 -> 343 /
    /// 9 (Intel case query 66 crossed the 3-degree line, 2.8 -> 3.2 degrees off, the same place).
    /// But on the report's 422 queries `auto` fell from 86.7 % right / 0.7 % wrong to 84.6 / 1.4
    /// (10 right answers lost, 8 of them to abstentions whose margins shrank by 0.01-0.12, 1
    /// gained) and `cif` from 79.9 / 2.6 to 78.4 / 3.6: under the 85 % target, so not the default.
    ///
    /// Also tried then: skipping the exact phase of a refinement whose bound at the approximate
    /// phase's end was 0.15 under the best bound so far (refinement 0.92x). It turned 3
    /// abstentions of the logs' queries wrong (freiburg-079 400 and 1306, Intel 118): the skipped
    /// one was the twin whose exact phase would have kept the margin at 0.01-0.07, and the bound
    /// it was compared with is the best's bound, not its score. Not adopted.
    pub approximate_stride: usize,
    /// A phase (approximate, then exact) ends when the cost per residual, at the final
    /// correspondence distance, changed by less than this share over the last 3 iterations: the
    /// pose then slides millimetres per iteration over a flat cost (the lookup's nearest points
    /// and their normals make it bumpy at that scale), and runs that slide are mostly wrong
    /// hypotheses. 0 turns it off. Default 0.01.
    ///
    /// Measured 2026-12-18, with the approximate phase and `LayeringConfig::abandon_after_iterations`:
    /// iterations on the Intel case's queries 55 -> 45 thousand (ACES 25 -> 19), refinement about
    /// 0.9x; every 2nd query of the logs `auto` 1022 / 18 -> 1023 / 19, `cif` 929 / 40 -> 930 / 42;
    /// the whole cases `auto` 369 / 3 -> 368 / 2. 0.005 and 0.02 saved 0.8x and 1.1x as many
    /// iterations. Capping the exact phase at 2 iterations on top (2026-12-18): the whole cases
    /// `auto` 365 / 2 and `cif` 342 / 10 against 368 / 2 and 344 / 9, so the exact phase runs to
    /// its end.
    pub stall_cost_change: f64,
}

impl Default for IcpConfig {
    fn default() -> Self {
        Self {
            max_iterations: 30,
            initial_max_distance_m: 1.0,
            final_max_distance_m: 0.25,
            distance_decay: 0.75,
            kernel_scale_m: 0.1,
            inlier_distance_m: 0.1,
            normal_radius_m: 0.2,
            feature_radius_m: 0.5,
            feature_gain: 0.05,
            max_inverse_descriptor_distance: 100.0,
            converged_translation_m: 1e-4,
            converged_rotation_rad: 1e-4,
            min_correspondences: 10,
            lookup_cell_m: 0.05,
            max_lookup_cells: 100_000_000,
            scan_voxel_m: 0.0,
            approximate_until_m: 1e-3,
            approximate_stride: 1,
            stall_cost_change: 0.01,
        }
    }
}

impl IcpConfig {
    /// Checks every field once.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = [
            ("initial_max_distance_m", self.initial_max_distance_m),
            ("final_max_distance_m", self.final_max_distance_m),
            ("kernel_scale_m", self.kernel_scale_m),
            ("inlier_distance_m", self.inlier_distance_m),
            ("normal_radius_m", self.normal_radius_m),
            ("feature_radius_m", self.feature_radius_m),
            (
                "max_inverse_descriptor_distance",
                self.max_inverse_descriptor_distance,
            ),
            ("converged_translation_m", self.converged_translation_m),
            ("converged_rotation_rad", self.converged_rotation_rad),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ConfigError {
                    field,
                    message: format!("must be a positive number, got {value}"),
                });
            }
        }
        if !(self.distance_decay > 0.0 && self.distance_decay <= 1.0) {
            return Err(ConfigError {
                field: "distance_decay",
                message: format!("must lie in (0, 1], got {}", self.distance_decay),
            });
        }
        if !(self.lookup_cell_m.is_finite() && self.lookup_cell_m >= 0.0) {
            return Err(ConfigError {
                field: "lookup_cell_m",
                message: format!("must be 0 or more, got {}", self.lookup_cell_m),
            });
        }
        if !(self.scan_voxel_m.is_finite() && self.scan_voxel_m >= 0.0) {
            return Err(ConfigError {
                field: "scan_voxel_m",
                message: format!("must be 0 or more, got {}", self.scan_voxel_m),
            });
        }
        for (field, value) in [
            ("approximate_until_m", self.approximate_until_m),
            ("stall_cost_change", self.stall_cost_change),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ConfigError {
                    field,
                    message: format!("must be 0 or more, got {value}"),
                });
            }
        }
        if !(self.feature_gain.is_finite() && self.feature_gain >= 0.0) {
            return Err(ConfigError {
                field: "feature_gain",
                message: format!("must be 0 or more, got {}", self.feature_gain),
            });
        }
        if self.approximate_stride == 0 {
            return Err(ConfigError {
                field: "approximate_stride",
                message: "must be at least 1".into(),
            });
        }
        if self.max_iterations == 0 {
            return Err(ConfigError {
                field: "max_iterations",
                message: "must be at least 1".into(),
            });
        }
        Ok(())
    }
}

/// A point with a descriptor: a keypoint of the map (map frame) or of a scan (laser frame).
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    /// Position [m].
    pub position: Point2<f64>,
    /// Its descriptor (any fixed length; CIF uses 32 values).
    pub descriptor: Vec<f64>,
}

/// The map side of ICP, built once per map: a k-d tree and a nearest-point lookup grid over the
/// occupied points, and a grid of the map keypoints.
pub struct IcpMap {
    points: Vec<Point2<f64>>,
    normals: Vec<Option<Vector2<f64>>>,
    tree: ImmutableKdTree<f64, 2>,
    lookup: Option<NearestLookup>,
    /// Each map point with its normal in f32 (`x, y, nx, ny`; NaN normal where there is none), for
    /// the approximate phase: one 16-byte read per correspondence, and small enough to stay in
    /// cache (the exact phase reads `points` and `normals`; reading this there instead, 2026-12-18,
    /// gained nothing measurable).
    packed: Vec<[f32; 4]>,
    features: Vec<Feature>,
    feature_grid: Option<FeatureGrid>,
    config: IcpConfig,
}

impl std::fmt::Debug for IcpMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IcpMap")
            .field("points", &self.points.len())
            .field("features", &self.features.len())
            .finish()
    }
}

/// The outcome of one refinement.
#[derive(Debug, Clone, PartialEq)]
pub struct IcpResult {
    /// The refined `map_from_laser`.
    pub map_from_laser: Pose2,
    /// Whether the updates became negligible (or the cost stalled) before `max_iterations`.
    pub converged: bool,
    /// Iterations run.
    pub iterations: usize,
    /// Dense correspondences in the last iteration.
    pub correspondences: usize,
    /// Share of the scan points whose residual is below `inlier_distance_m` at the end.
    pub inlier_fraction: f64,
    /// Root-mean-square dense residual at the end [m].
    pub rmse_m: f64,
    /// Keypoint pairs used in the last iteration.
    pub feature_pairs: usize,
    /// The Gauss-Newton Hessian (J^T W J) at the end, in (x [m], y [m], theta [rad]).
    pub hessian: Matrix3<f64>,
    /// First-order covariance of (x, y, theta): residual variance times the inverse Hessian; `None`
    /// when the Hessian is singular (a featureless corridor leaves a direction unconstrained).
    pub covariance: Option<Matrix3<f64>>,
}

/// A refinement's pose before its statistics ([`IcpMap::align_while`]).
#[derive(Debug, Clone)]
pub struct Alignment {
    /// The refined `map_from_laser`.
    pub map_from_laser: Pose2,
    /// Whether the updates became negligible (or the cost stalled) before `max_iterations`.
    pub converged: bool,
    /// Iterations run.
    pub iterations: usize,
    /// `(x, y, theta)` as iterated (`map_from_laser` rounds theta through a rotation).
    state: Vector3<f64>,
    /// The correspondence distance of the statistics [m].
    statistics_distance_m: f64,
    /// The last iteration's linearization.
    last: Linearization,
}

impl IcpMap {
    /// Indexes the occupied points of a map (e.g. `OccupancyGrid::occupied_points`) and its keypoints.
    pub fn new(
        points: Vec<Point2<f64>>,
        features: Vec<Feature>,
        config: IcpConfig,
    ) -> Result<Self, ConfigError> {
        config.validate()?;
        let coords: Vec<[f64; 2]> = points.iter().map(|p| [p.x, p.y]).collect();
        let tree = ImmutableKdTree::new_from_slice(&coords);
        let r2 = config.normal_radius_m * config.normal_radius_m;
        // Normal of each map point from the principal axes of its neighbours: the eigenvector of the
        // smallest eigenvalue, kept only where the neighbours form a line.
        let normals = points
            .iter()
            .map(|p| {
                let neighbours = tree.within_unsorted::<SquaredEuclidean>(&[p.x, p.y], r2);
                if neighbours.len() < 3 {
                    return None;
                }
                let n = neighbours.len() as f64;
                let mean = neighbours.iter().fold(Vector2::zeros(), |acc, nb| {
                    acc + points[nb.item as usize].coords
                }) / n;
                let mut cov = nalgebra::Matrix2::zeros();
                for nb in &neighbours {
                    let d = points[nb.item as usize].coords - mean;
                    cov += d * d.transpose();
                }
                let eig = cov.symmetric_eigen();
                let (small, large) = if eig.eigenvalues[0] < eig.eigenvalues[1] {
                    (0, 1)
                } else {
                    (1, 0)
                };
                (eig.eigenvalues[small] < 0.2 * eig.eigenvalues[large])
                    .then(|| eig.eigenvectors.column(small).into_owned().normalize())
            })
            .collect();
        let feature_grid = FeatureGrid::build(&features, config.feature_radius_m);
        let lookup = (config.lookup_cell_m > 0.0)
            .then(|| {
                NearestLookup::build(
                    &points,
                    config.lookup_cell_m,
                    config
                        .initial_max_distance_m
                        .max(config.final_max_distance_m),
                    config.max_lookup_cells,
                )
            })
            .flatten();
        let packed = points
            .iter()
            .zip(&normals)
            .map(|(p, n): (&Point2<f64>, &Option<Vector2<f64>>)| {
                let n = n.unwrap_or(Vector2::new(f64::NAN, f64::NAN));
                [p.x as f32, p.y as f32, n.x as f32, n.y as f32]
            })
            .collect();
        Ok(Self {
            points,
            normals,
            tree,
            lookup,
            packed,
            features,
            feature_grid,
            config,
        })
    }

    /// The settings.
    pub fn config(&self) -> &IcpConfig {
        &self.config
    }

    /// The unit normal of each map point where its neighbours form a line.
    pub fn normals(&self) -> &[Option<Vector2<f64>>] {
        &self.normals
    }

    /// The distance [m] from `q` (map frame) to the nearest map keypoint, `None` when none lies
    /// within `feature_radius_m`.
    pub fn nearest_feature_distance(&self, q: &Point2<f64>) -> Option<f64> {
        let grid = self.feature_grid.as_ref()?;
        let (_, position) = grid.nearest_within(q)?;
        Some((position - q).norm())
    }

    /// Number of map points indexed.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when the map has no occupied point.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The scan points to align, voxel-filtered at `scan_voxel_m` (once per scan, not per hypothesis).
    pub fn scan_points(&self, points: impl IntoIterator<Item = Point2<f64>>) -> Vec<Point2<f64>> {
        voxel_filter(points, self.config.scan_voxel_m)
    }

    /// Refines `initial` (`map_from_laser`) for scan points `scan_points` (laser frame) and scan keypoints
    /// `scan_features` (laser frame, may be empty). `None` when too few correspondences are found.
    pub fn refine(
        &self,
        scan_points: &[Point2<f64>],
        scan_features: &[Feature],
        initial: &Pose2,
    ) -> Option<IcpResult> {
        self.refine_while(scan_points, scan_features, initial, |_, _| true)
    }

    /// [`refine`](Self::refine) that asks `keep_going(iterations, pose)` after each iteration that
    /// has not converged, and stops there (not converged) when it says no: the caller abandons a
    /// hypothesis that can no longer matter.
    pub fn refine_while(
        &self,
        scan_points: &[Point2<f64>],
        scan_features: &[Feature],
        initial: &Pose2,
        keep_going: impl FnMut(usize, &Pose2) -> bool,
    ) -> Option<IcpResult> {
        let alignment = self.align_while(scan_points, scan_features, initial, keep_going)?;
        Some(self.statistics(scan_points, scan_features, &alignment))
    }

    /// [`refine_while`](Self::refine_while) without the final statistics: the pose and how it
    /// was reached; [`statistics`](Self::statistics) completes it (the same [`IcpResult`]). The
    /// localizer refines a dozen hypotheses per scan and reports one covariance: the statistics'
    /// exact linearization was an eighth of its refinement time.
    pub fn align_while(
        &self,
        scan_points: &[Point2<f64>],
        scan_features: &[Feature],
        initial: &Pose2,
        mut keep_going: impl FnMut(usize, &Pose2) -> bool,
    ) -> Option<Alignment> {
        let c = &self.config;
        if self.points.is_empty() {
            return None;
        }
        let mut x = Vector3::new(
            initial.translation.x,
            initial.translation.y,
            initial.rotation.angle(),
        );
        let mut max_distance = c.initial_max_distance_m;
        let mut converged = false;
        let mut iterations = 0;
        let mut last = None;
        // The lookup grid while the approximate phase lasts.
        let mut approximate = self.lookup.as_ref().filter(|_| c.approximate_until_m > 0.0);
        let mut similarity = FeatureSimilarity::new(scan_features.len());
        // The cost per residual of the last 4 iterations of this phase at the final distance.
        let mut costs = [0.0; 4];
        let mut counted = 0;
        for _ in 0..c.max_iterations {
            iterations += 1;
            let step = match approximate {
                Some(lookup) => self.linearize_approximate(
                    lookup,
                    scan_points,
                    scan_features,
                    &mut similarity,
                    &x,
                    max_distance,
                ),
                None => self.linearize(
                    scan_points,
                    scan_features,
                    &mut similarity,
                    &x,
                    max_distance,
                ),
            };
            if step.correspondences < c.min_correspondences {
                return None;
            }
            let hessian = step.hessian();
            let dx = match hessian.cholesky() {
                Some(ch) => ch.solve(&(-step.gradient)),
                None => {
                    // Rank-deficient (a corridor): damp like Levenberg-Marquardt.
                    let damped = hessian + Matrix3::identity() * 1e-6 * (1.0 + hessian.trace());
                    damped.cholesky()?.solve(&(-step.gradient))
                }
            };
            x += dx;
            if max_distance <= c.final_max_distance_m {
                costs[counted % 4] =
                    step.weighted_squared_residuals / step.residual_count.max(1) as f64;
                counted += 1;
            }
            let stalled = c.stall_cost_change > 0.0 && counted >= 4 && {
                let (now, before) = (costs[(counted - 1) % 4], costs[counted % 4]);
                (now - before).abs() <= c.stall_cost_change * before
            };
            last = Some(step);
            max_distance = (max_distance * c.distance_decay).max(c.final_max_distance_m);
            let small =
                |limit_m: f64, limit_rad: f64| dx.xy().norm() < limit_m && dx.z.abs() < limit_rad;
            if approximate.is_some() {
                if stalled || small(c.approximate_until_m, c.approximate_until_m) {
                    approximate = None;
                    counted = 0;
                }
            } else if stalled || small(c.converged_translation_m, c.converged_rotation_rad) {
                converged = true;
                break;
            }
            if !keep_going(iterations, &pose2(x.x, x.y, x.z)) {
                break;
            }
        }
        Some(Alignment {
            map_from_laser: pose2(x.x, x.y, x.z),
            converged,
            iterations,
            state: x,
            statistics_distance_m: c.final_max_distance_m.max(max_distance),
            last: last?,
        })
    }

    /// The [`IcpResult`] of an alignment of these scan points and features: the statistics at its
    /// pose (the last iteration's when too few points correspond there).
    pub fn statistics(
        &self,
        scan_points: &[Point2<f64>],
        scan_features: &[Feature],
        alignment: &Alignment,
    ) -> IcpResult {
        let c = &self.config;
        let end = self.linearize(
            scan_points,
            scan_features,
            &mut FeatureSimilarity::new(scan_features.len()),
            &alignment.state,
            alignment.statistics_distance_m,
        );
        let last = if end.correspondences >= c.min_correspondences {
            end
        } else {
            alignment.last.clone()
        };
        let dof = (last.residual_count as f64 - 3.0).max(1.0);
        let variance = last.weighted_squared_residuals / dof;
        let hessian = last.hessian();
        let covariance = hessian
            .try_inverse()
            .filter(|_| hessian.determinant() > 1e-12)
            .map(|inv| inv * variance);
        IcpResult {
            map_from_laser: alignment.map_from_laser,
            converged: alignment.converged,
            iterations: alignment.iterations,
            correspondences: last.correspondences,
            inlier_fraction: last.inliers as f64 / scan_points.len().max(1) as f64,
            rmse_m: (last.squared_residuals / last.correspondences.max(1) as f64).sqrt(),
            feature_pairs: last.feature_pairs,
            hessian,
            covariance,
        }
    }

    /// The map point nearest to `q` (from the lookup grid when there is one), `None` when the
    /// lookup knows it is beyond every correspondence distance.
    fn nearest_point(&self, q: &Point2<f64>) -> Option<usize> {
        match &self.lookup {
            Some(lookup) => lookup.get(q, &self.points),
            None => Some(self.tree.nearest_one::<SquaredEuclidean>(&[q.x, q.y]).item as usize),
        }
    }

    /// [`Self::linearize`] with each point's correspondence the map point nearest to the centre of
    /// its `lookup` cell (one read of the cell, one of the packed point and normal), over every
    /// `approximate_stride`-th point.
    fn linearize_approximate(
        &self,
        lookup: &NearestLookup,
        scan_points: &[Point2<f64>],
        scan_features: &[Feature],
        similarity: &mut FeatureSimilarity,
        x: &Vector3<f64>,
        max_distance: f64,
    ) -> Linearization {
        let stride = self.config.approximate_stride.max(1);
        let points = located(scan_points, stride, x, |q| lookup.own_entry(q));
        let mut out = self.linearize_points(&points, max_distance, |entry, _| {
            let [px, py, nx, ny] = *self.packed.get(entry as usize)?;
            let normal = (!nx.is_nan()).then(|| Vector2::new(nx as f64, ny as f64));
            Some((Point2::new(px as f64, py as f64), normal))
        });
        if stride > 1 {
            out.scale_dense(stride);
        }
        self.add_features(scan_features, similarity, x, &mut out);
        out
    }

    fn linearize(
        &self,
        scan_points: &[Point2<f64>],
        scan_features: &[Feature],
        similarity: &mut FeatureSimilarity,
        x: &Vector3<f64>,
        max_distance: f64,
    ) -> Linearization {
        let target = |nearest: usize| (self.points[nearest], self.normals[nearest]);
        let mut out = match &self.lookup {
            Some(lookup) => {
                let points = located(scan_points, 1, x, |q| lookup.neighbourhood_entry(q));
                lookup.touch(&points, &self.points);
                self.linearize_points(&points, max_distance, |entry, q| {
                    lookup.resolve(entry, q, &self.points).map(target)
                })
            }
            // No lookup grid (a map too large for it): the tree, which needs no entries.
            None => {
                let points = located(scan_points, 1, x, |_| 0);
                self.linearize_points(&points, max_distance, |_, q| {
                    self.nearest_point(q).map(target)
                })
            }
        };
        self.add_features(scan_features, similarity, x, &mut out);
        out
    }

    /// The dense terms of the located scan points, each with the map point and normal that
    /// `resolve` gives for its entry and transformed position (dropped beyond `max_distance`). All
    /// points are located first, then resolved: each pass's reads are independent of one another,
    /// so their cache misses overlap, where one pass would have each point's second read wait for
    /// its first.
    fn linearize_points(
        &self,
        points: &[Located],
        max_distance: f64,
        resolve: impl Fn(u32, &Point2<f64>) -> Option<(Point2<f64>, Option<Vector2<f64>>)>,
    ) -> Linearization {
        let c = &self.config;
        let mut out = Linearization::default();
        let max_d2 = max_distance * max_distance;
        for point in points {
            let Some((target, normal)) = resolve(point.entry, &point.in_map) else {
                continue;
            };
            let error = point.in_map - target;
            if error.norm_squared() > max_d2 {
                continue;
            }
            out.add_point(&error, &point.rotated, normal, c);
        }
        out
    }

    /// The keypoint correspondences of one linearization (weighted by descriptor similarity).
    fn add_features(
        &self,
        scan_features: &[Feature],
        similarity: &mut FeatureSimilarity,
        x: &Vector3<f64>,
        out: &mut Linearization,
    ) {
        let c = &self.config;
        let transformed = transformer(x);
        if let (Some(grid), true) = (&self.feature_grid, c.feature_gain > 0.0) {
            for (k, f) in scan_features.iter().enumerate() {
                let (_, q) = transformed(&f.position);
                let Some((nearest, target)) = grid.nearest_within(&q) else {
                    continue;
                };
                // The map feature itself is read only when its 1/C is not the last one's.
                let inverse = similarity.inverse(k, nearest, || {
                    let descriptor = &self.features[nearest].descriptor;
                    if descriptor.len() != f.descriptor.len() {
                        return f64::NAN;
                    }
                    // Paper: w = 1/C with C the squared descriptor distance.
                    let descriptor_distance: f64 = descriptor
                        .iter()
                        .zip(&f.descriptor)
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum();
                    (1.0 / descriptor_distance.max(1e-12)).min(c.max_inverse_descriptor_distance)
                });
                // Descriptors of different lengths are not compared.
                if inverse.is_nan() {
                    continue;
                }
                let error = q - target;
                let w = c.feature_gain * inverse * cauchy(error.norm(), c.kernel_scale_m * 2.0);
                let rp = Vector2::new(q.x - x.x, q.y - x.y);
                out.add(error.x, Vector3::new(1.0, 0.0, -rp.y), w);
                out.add(error.y, Vector3::new(0.0, 1.0, rp.x), w);
                out.feature_pairs += 1;
            }
        }
    }
}

/// Scan points at pose `x`: the rotated point (the lever of the rotation terms) and the point in
/// the map frame.
fn transformer(x: &Vector3<f64>) -> impl Fn(&Point2<f64>) -> (Vector2<f64>, Point2<f64>) + '_ {
    let (sin, cos) = x.z.sin_cos();
    move |p| {
        let rp = Vector2::new(cos * p.x - sin * p.y, sin * p.x + cos * p.y);
        (rp, Point2::new(rp.x + x.x, rp.y + x.y))
    }
}

/// A scan point at a pose, with its lookup entry.
struct Located {
    /// The rotated point (without the translation): the lever of the rotation terms.
    rotated: Vector2<f64>,
    /// The point in the map frame.
    in_map: Point2<f64>,
    entry: u32,
}

/// Every `stride`-th scan point at pose `x` with the lookup entry that `locate` reads for it: each
/// point is transformed once per iteration, here, and the linearization reads the result.
fn located(
    scan_points: &[Point2<f64>],
    stride: usize,
    x: &Vector3<f64>,
    locate: impl Fn(&Point2<f64>) -> u32,
) -> Vec<Located> {
    let transformed = transformer(x);
    scan_points
        .iter()
        .step_by(stride)
        .map(|p| {
            let (rotated, in_map) = transformed(p);
            Located {
                rotated,
                entry: locate(&in_map),
                in_map,
            }
        })
        .collect()
}

/// Per scan feature, the map feature it last paired with and their 1/C: a refinement's iterations
/// mostly pair a scan keypoint with the same map keypoint, whose 32-value descriptor (256 bytes
/// elsewhere on the heap) then need not be read again.
struct FeatureSimilarity {
    last: Vec<(usize, f64)>,
}

impl FeatureSimilarity {
    fn new(scan_features: usize) -> Self {
        Self {
            last: vec![(usize::MAX, 0.0); scan_features],
        }
    }

    /// 1/C of scan feature `scan` and map feature `map`, from `compute` unless it was the last pair.
    fn inverse(&mut self, scan: usize, map: usize, compute: impl FnOnce() -> f64) -> f64 {
        let (last_map, last_inverse) = &mut self.last[scan];
        if *last_map != map {
            (*last_map, *last_inverse) = (map, compute());
        }
        *last_inverse
    }
}

/// For each cell of a grid over the map points' bounding box (padded by the largest correspondence
/// distance), the points nearest to the centres of the 3 x 3 cells around it: one exact two-pass
/// distance transform with the nearest source carried along (Felzenszwalb & Huttenlocher), then each
/// cell's distinct neighbourhood points, so a query costs one array read (and, near a Voronoi
/// border, a short list) instead of a k-d tree descent (which was most of ICP's time).
struct NearestLookup {
    min_corner: Point2<f64>,
    /// `1 / cell` [1/m], kept so that a query multiplies: a division per point and iteration was
    /// in the loop (the compiler cannot hoist it past the entries' stores).
    inverse_cell_m: f64,
    width: usize,
    /// The width and the height in cells as floats, for the bounds tests of a query's cell:
    /// converted once here instead of per query (an unsigned conversion is several instructions).
    width_f: f64,
    height_f: f64,
    /// Per cell, row-major, the distinct points nearest to the 3 x 3 cells around it (the points a
    /// query in the cell compares): one point index when they agree (most cells), `LIST | offset`
    /// into `lists` when they do not, `u32::MAX` when none is within the padding (no correspondence
    /// can come from there) and on the outer ring, which no query reads. One read per query instead
    /// of nine over three rows: on the cases' queries the same answers, refinement 0.71-0.90x.
    /// (Two more exact rewrites of the linearization showed no gain and were left out: storing each
    /// point beside its normal, 1.13x over five alternating runs in which the unchanged hypotheses also took 1.12x;
    /// a copy of each list's points beside its indices, 1.06-1.15x over three, 2026-12-18. Two
    /// thirds of the lookups on the cases' queries read a list: of 2 points for 29 %, 3 for 16 %,
    /// 4 or more for 22 %. Storing both grids in 4 x 4-cell tiles, one cache line each, gave the
    /// same answers with no measurable gain over two alternating runs, 2026-12-18. Nor did each
    /// cell's entry beside its `own` one, so that the exact phase finds the lines the approximate
    /// phase read: three alternating runs, 2026-12-18, evening.)
    neighbourhood: Vec<u32>,
    /// Per cell, the point nearest to its centre (`u32::MAX` beyond the padding): the approximate
    /// phase's correspondence ([`IcpConfig::approximate_until_m`]), at most half a cell diagonal
    /// from the exact nearest point.
    own: Vec<u32>,
    /// `count, index, index, ...` for each cell whose neighbourhood holds several points.
    lists: Vec<u32>,
}

/// The row-major index of the cell at `(col, row)`: both truncated to `i64` without the
/// saturation of an `as` conversion (one `cvttsd2si` each, where `as i64` took about five
/// instructions and `as usize` a dozen; every point of every ICP iteration converts two; an
/// unchecked `u64` conversion is longer, without a signed instruction for it). The same values as
/// `as` for the coordinates it may be given. On the shipped sample the fast path's instructions
/// 0.984x.
///
/// # Safety
///
/// `col` and `row` must lie in `[0, 2^53)` (the callers test `[0, width)` and `[0, height)` of a
/// grid of at most `max_lookup_cells` cells just before).
#[inline(always)]
unsafe fn cell_index(col: f64, row: f64, width: usize) -> usize {
    debug_assert!((0.0..9e15).contains(&col) && (0.0..9e15).contains(&row));
    // SAFETY: finite, non-negative and below 2^53 (the caller's promise), so both truncations are
    // representable.
    unsafe {
        row.to_int_unchecked::<i64>() as usize * width + col.to_int_unchecked::<i64>() as usize
    }
}

/// Flag of a [`NearestLookup::neighbourhood`] entry that points into `lists`.
const LIST: u32 = 1 << 31;

impl NearestLookup {
    fn build(
        points: &[Point2<f64>],
        cell_m: f64,
        max_distance_m: f64,
        max_cells: usize,
    ) -> Option<Self> {
        // Point indices stay clear of the `LIST` flag (and so of `u32::MAX`).
        if points.is_empty() || points.len() >= LIST as usize {
            return None;
        }
        let pad = max_distance_m + 2.0 * cell_m;
        let (mut lo, mut hi) = (points[0], points[0]);
        for p in points {
            lo = Point2::new(lo.x.min(p.x), lo.y.min(p.y));
            hi = Point2::new(hi.x.max(p.x), hi.y.max(p.y));
        }
        // Points of a grid map are cell centres: a half-cell shift puts them at lookup cell centres
        // rather than on the lookup's cell borders when the two resolutions agree.
        let min_corner = Point2::new(lo.x - pad - 0.5 * cell_m, lo.y - pad - 0.5 * cell_m);
        let width = ((hi.x - lo.x + 2.0 * pad) / cell_m).ceil() as usize + 1;
        let height = ((hi.y - lo.y + 2.0 * pad) / cell_m).ceil() as usize + 1;
        if width.checked_mul(height)? > max_cells {
            return None;
        }
        // The point of each cell (the first one when several share it).
        let mut occupant = vec![u32::MAX; width * height];
        for (i, p) in points.iter().enumerate() {
            let col = ((p.x - min_corner.x) / cell_m) as usize;
            let row = ((p.y - min_corner.y) / cell_m) as usize;
            let slot = &mut occupant[row * width + col];
            if *slot == u32::MAX {
                *slot = i as u32;
            }
        }
        let far = (width * width + height * height) as f64 + 1.0;
        let n = width.max(height);
        let mut scratch = Scratch::new(n);
        let (mut line, mut out, mut source) = (vec![0.0; n], vec![0.0; n], vec![0; n]);
        // Rows: squared column distance to the nearest occupied cell of the row, and its column.
        let mut row_d2 = vec![0.0; width * height];
        let mut row_col = vec![0u32; width * height];
        for row in 0..height {
            let cells = row * width..(row + 1) * width;
            for (value, &o) in line.iter_mut().zip(&occupant[cells.clone()]) {
                *value = if o == u32::MAX { far } else { 0.0 };
            }
            distance_transform_1d(
                &line[..width],
                &mut out[..width],
                Some(&mut source[..width]),
                &mut scratch,
            );
            row_d2[cells.clone()].copy_from_slice(&out[..width]);
            for (dst, &src) in row_col[cells].iter_mut().zip(&source[..width]) {
                *dst = src as u32;
            }
        }
        // Columns: the row whose nearest occupied cell is nearest overall.
        let limit_cells = pad / cell_m;
        let limit_d2 = limit_cells * limit_cells;
        let mut nearest = vec![u32::MAX; width * height];
        transform_columns(&row_d2, width, height, true, |row, col, d2, from_row| {
            if d2 <= limit_d2 {
                let from_col = row_col[from_row * width + col] as usize;
                nearest[row * width + col] = occupant[from_row * width + from_col];
            }
        });
        // `get` takes the minimum of (squared distance, index) over a cell's distinct neighbourhood
        // points, which does not depend on their order.
        let mut neighbourhood = vec![u32::MAX; width * height];
        let mut lists = Vec::new();
        let mut distinct: Vec<u32> = Vec::with_capacity(9);
        for row in 1..height.saturating_sub(1) {
            for col in 1..width.saturating_sub(1) {
                // Most cells lie inside one point's region, or beyond every point's padding: all
                // nine entries alike, their one distinct point (or none) without a sort.
                let centre = nearest[row * width + col];
                let alike = (row - 1..=row + 1).all(|r| {
                    nearest[r * width + col - 1..=r * width + col + 1]
                        .iter()
                        .all(|&i| i == centre)
                });
                if alike {
                    neighbourhood[row * width + col] = centre;
                    continue;
                }
                distinct.clear();
                for r in row - 1..=row + 1 {
                    distinct.extend(
                        nearest[r * width + col - 1..=r * width + col + 1]
                            .iter()
                            .filter(|&&i| i != u32::MAX),
                    );
                }
                distinct.sort_unstable();
                distinct.dedup();
                neighbourhood[row * width + col] = match distinct.as_slice() {
                    [] => u32::MAX,
                    [only] => *only,
                    many => {
                        let offset = u32::try_from(lists.len()).ok().filter(|&o| o < LIST)?;
                        lists.push(many.len() as u32);
                        lists.extend_from_slice(many);
                        LIST | offset
                    }
                };
            }
        }
        lists.shrink_to_fit();
        Some(Self {
            min_corner,
            inverse_cell_m: 1.0 / cell_m,
            width,
            width_f: width as f64,
            height_f: height as f64,
            neighbourhood,
            own: nearest,
            lists,
        })
    }

    /// `q`'s cell's entry in `own`, the point nearest to the cell's centre (`u32::MAX` outside the
    /// grid or beyond the padding).
    fn own_entry(&self, q: &Point2<f64>) -> u32 {
        let inv = self.inverse_cell_m;
        let col = (q.x - self.min_corner.x) * inv;
        let row = (q.y - self.min_corner.y) * inv;
        if !(col >= 0.0 && row >= 0.0 && col < self.width_f && row < self.height_f) {
            return u32::MAX;
        }
        // SAFETY: tested just above to lie in the grid, whose sides are below 2^53 cells (it holds
        // a word per cell in memory).
        self.own[unsafe { cell_index(col, row, self.width) }]
    }

    /// The nearest of the points stored in the 3 x 3 cells around `q`'s cell, by true distance:
    /// nearly always the exact nearest (the test measures how nearly).
    fn get(&self, q: &Point2<f64>, points: &[Point2<f64>]) -> Option<usize> {
        self.resolve(self.neighbourhood_entry(q), q, points)
    }

    /// `q`'s cell's entry in `neighbourhood` (`u32::MAX` outside the grid or on its outer ring).
    fn neighbourhood_entry(&self, q: &Point2<f64>) -> u32 {
        let inv = self.inverse_cell_m;
        let col = (q.x - self.min_corner.x) * inv;
        let row = (q.y - self.min_corner.y) * inv;
        // The padding leaves a ring of cells with no point in it, so the neighbours exist. The bounds
        // hold for the unrounded quotients exactly when they hold for their floors, and truncation
        // is then the floor (without its libm call).
        if !(col >= 1.0 && row >= 1.0 && col < self.width_f - 1.0 && row < self.height_f - 1.0) {
            return u32::MAX;
        }
        // SAFETY: tested just above to lie in the grid, whose sides are below 2^53 cells (it holds
        // a word per cell in memory).
        self.neighbourhood[unsafe { cell_index(col, row, self.width) }]
    }

    /// Reads the first point or list word each entry names, so that their misses overlap.
    fn touch(&self, located: &[Located], points: &[Point2<f64>]) {
        let mut sum = 0.0;
        for entry in located.iter().map(|l| l.entry) {
            if entry == u32::MAX {
                continue;
            }
            if entry & LIST == 0 {
                sum += points[entry as usize].x;
            } else {
                sum += self.lists[(entry & !LIST) as usize] as f64;
            }
        }
        std::hint::black_box(sum);
    }

    /// The point a `neighbourhood` entry names for `q`: itself, or the nearest of its list.
    fn resolve(&self, entry: u32, q: &Point2<f64>, points: &[Point2<f64>]) -> Option<usize> {
        if entry == u32::MAX {
            return None;
        }
        if entry & LIST == 0 {
            return Some(entry as usize);
        }
        let offset = (entry & !LIST) as usize;
        let count = self.lists[offset] as usize;
        let (mut best_d2, mut best) = (f64::INFINITY, u32::MAX);
        for &index in &self.lists[offset + 1..=offset + count] {
            let d2 = (points[index as usize] - q).norm_squared();
            if d2 < best_d2 || (d2 == best_d2 && index < best) {
                (best_d2, best) = (d2, index);
            }
        }
        Some(best as usize)
    }
}

/// The map keypoints bucketed in square cells of the feature radius: the nearest within the radius
/// is in the 3 x 3 cells around a query, a few reads instead of a k-d tree descent per scan keypoint
/// and iteration (the descent was 5 % of the fast path on Intel). Each cell (and a ring of cells
/// around the grid) holds the features of its 3 x 3 neighbourhood in one run: one short loop per
/// query instead of three rows of runs, whose ends the branch predictor missed (under callgrind's
/// branch simulation, 14 % of the fast path's mispredictions were in the three-row search).
struct FeatureGrid {
    min_corner: Point2<f64>,
    cell_m: f64,
    /// The padded grid: the features' cells and a ring of one cell around them.
    padded_width: usize,
    padded_height: usize,
    /// Padded cell `i` holds `around[starts[i]..starts[i + 1]]`: the features of the (unpadded)
    /// cells within one cell of it.
    starts: Vec<u32>,
    /// Each feature's position beside its index: a query reads no feature (each one 40 bytes
    /// elsewhere).
    around: Vec<(Point2<f64>, u32)>,
}

impl FeatureGrid {
    /// `None` without features, with a radius that is not positive, or when the grid would not fit
    /// in memory (features spread over an absurd extent).
    fn build(features: &[Feature], radius_m: f64) -> Option<Self> {
        if features.is_empty()
            || features.len() >= u32::MAX as usize / 9
            || radius_m.is_nan()
            || radius_m <= 0.0
        {
            return None;
        }
        let finite = |f: &&Feature| f.position.x.is_finite() && f.position.y.is_finite();
        let (mut lo, mut hi) = (
            Point2::new(f64::MAX, f64::MAX),
            Point2::new(f64::MIN, f64::MIN),
        );
        for f in features.iter().filter(finite) {
            lo = Point2::new(lo.x.min(f.position.x), lo.y.min(f.position.y));
            hi = Point2::new(hi.x.max(f.position.x), hi.y.max(f.position.y));
        }
        if lo.x > hi.x {
            return None;
        }
        let width = ((hi.x - lo.x) / radius_m) as usize + 1;
        let height = ((hi.y - lo.y) / radius_m) as usize + 1;
        let (padded_width, padded_height) = (width + 2, height + 2);
        let padded = padded_width
            .checked_mul(padded_height)
            .filter(|&n| n < 50_000_000)?;
        // The padded cell of each feature (never on the ring).
        let cell_of = |p: &Point2<f64>| {
            let col = ((p.x - lo.x) / radius_m) as usize;
            let row = ((p.y - lo.y) / radius_m) as usize;
            (row.min(height - 1) + 1) * padded_width + col.min(width - 1) + 1
        };
        let cells: Vec<(usize, u32)> = features
            .iter()
            .enumerate()
            .filter(|(_, f)| finite(f))
            .map(|(i, f)| (cell_of(&f.position), i as u32))
            .collect();
        // Each feature counts in the nine padded cells around its own.
        let around_of = |cell: usize| {
            [cell - padded_width, cell, cell + padded_width]
                .into_iter()
                .flat_map(|c| [c - 1, c, c + 1])
        };
        let mut starts = vec![0u32; padded + 1];
        for &(cell, _) in &cells {
            for c in around_of(cell) {
                starts[c + 1] += 1;
            }
        }
        for i in 1..starts.len() {
            starts[i] += starts[i - 1];
        }
        let mut next = starts.clone();
        let mut around = vec![(Point2::origin(), 0u32); starts[padded] as usize];
        for &(cell, i) in &cells {
            for c in around_of(cell) {
                around[next[c] as usize] = (features[i as usize].position, i);
                next[c] += 1;
            }
        }
        Some(Self {
            min_corner: lo,
            cell_m: radius_m,
            padded_width,
            padded_height,
            starts,
            around,
        })
    }

    /// The feature nearest to `q` among those within the radius (the lowest index on a tie), and
    /// its position.
    fn nearest_within(&self, q: &Point2<f64>) -> Option<(usize, Point2<f64>)> {
        // Columns and rows of the padded grid: the unpadded ones plus one.
        let col = floor_i64((q.x - self.min_corner.x) / self.cell_m).saturating_add(1);
        let row = floor_i64((q.y - self.min_corner.y) / self.cell_m).saturating_add(1);
        if !((0..self.padded_width as i64).contains(&col)
            && (0..self.padded_height as i64).contains(&row))
        {
            return None;
        }
        let cell = row as usize * self.padded_width + col as usize;
        let r2 = self.cell_m * self.cell_m;
        // The best so far as plain values (no feature yet: `u32::MAX`), instead of an `Option`
        // tested and copied for every entry. The lowest index wins a tie, so the order of the
        // run does not matter.
        let (mut best_d2, mut best_i, mut best_p) = (f64::INFINITY, u32::MAX, Point2::origin());
        let run = self.starts[cell] as usize..self.starts[cell + 1] as usize;
        for &(p, i) in &self.around[run] {
            let d = p - q;
            let d2 = d.x * d.x + d.y * d.y;
            if d2 <= r2 && (d2 < best_d2 || (d2 == best_d2 && i < best_i)) {
                (best_d2, best_i, best_p) = (d2, i, p);
            }
        }
        (best_i != u32::MAX).then_some((best_i as usize, best_p))
    }
}

/// Cauchy kernel weight for residual `r` at scale `s`: `1 / (1 + (r / s)^2)` with one division
/// instead of two (every dense correspondence of every iteration computes one).
fn cauchy(r: f64, s: f64) -> f64 {
    let s2 = s * s;
    s2 / (s2 + r * r)
}

/// The sums of one Gauss-Newton iteration.
///
/// The per-point loop is bound by latencies, not memory (2026-12-18, evening: the same 104 ACES
/// scans linearized 100 times at their reference poses took 19 ns per point in the approximate
/// phase, warm): a product by the inverse cell instead of two divisions in the lookups (17 ns),
/// the kernel with one division (16 ns), the Hessian's upper triangle summed in place instead of a
/// 3 x 3 outer product per term (14.5 ns; alone, before, it had shown no gain). The exact phase
/// went from 26 to 22 ns per point; refinement on the cases' queries 0.78-0.8x, the same answers.
#[derive(Debug, Clone, Default)]
struct Linearization {
    /// The Hessian's upper triangle, row by row: (0,0), (0,1), (0,2), (1,1), (1,2), (2,2).
    upper: [f64; 6],
    gradient: Vector3<f64>,
    correspondences: usize,
    inliers: usize,
    feature_pairs: usize,
    residual_count: usize,
    squared_residuals: f64,
    weighted_squared_residuals: f64,
}

/// The index pairs of [`Linearization::upper`].
const UPPER: [(usize, usize); 6] = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)];

impl Linearization {
    /// The Hessian: the upper triangle mirrored (`J_a J_b w` is `J_b J_a w` to the bit).
    fn hessian(&self) -> Matrix3<f64> {
        let h = &self.upper;
        Matrix3::new(h[0], h[1], h[2], h[1], h[3], h[4], h[2], h[4], h[5])
    }

    /// One weighted residual with its Jacobian in (x, y, theta).
    #[inline(always)]
    fn add(&mut self, residual: f64, jacobian: Vector3<f64>, weight: f64) {
        let j = jacobian;
        for (sum, (a, b)) in self.upper.iter_mut().zip(UPPER) {
            *sum += j[a] * j[b] * weight;
        }
        self.gradient += jacobian * (residual * weight);
        self.weighted_squared_residuals += weight * residual * residual;
        self.residual_count += 1;
    }

    /// The dense terms of a subsample of every `stride`-th point, counted as the whole set's.
    fn scale_dense(&mut self, stride: usize) {
        let s = stride as f64;
        for sum in &mut self.upper {
            *sum *= s;
        }
        self.gradient *= s;
        self.weighted_squared_residuals *= s;
        self.squared_residuals *= s;
        self.correspondences *= stride;
        self.inliers *= stride;
        self.residual_count *= stride;
    }

    /// One dense correspondence: `error` from the map point to the transformed scan point, `rp`
    /// the rotated scan point (without the translation); point-to-plane along the map point's
    /// normal, point-to-point where it has none.
    #[inline(always)]
    fn add_point(
        &mut self,
        error: &Vector2<f64>,
        rp: &Vector2<f64>,
        normal: Option<Vector2<f64>>,
        c: &IcpConfig,
    ) {
        // d(R p)/d theta = (-(R p)_y, (R p)_x)
        let d_theta = Vector2::new(-rp.y, rp.x);
        self.correspondences += 1;
        let distance = error.norm();
        self.squared_residuals += distance * distance;
        if distance < c.inlier_distance_m {
            self.inliers += 1;
        }
        match normal {
            Some(n) => {
                let r = n.dot(error);
                let w = cauchy(r, c.kernel_scale_m);
                self.add(r, Vector3::new(n.x, n.y, n.dot(&d_theta)), w);
            }
            None => {
                let w = cauchy(distance, c.kernel_scale_m);
                self.add(error.x, Vector3::new(1.0, 0.0, d_theta.x), w);
                self.add(error.y, Vector3::new(0.0, 1.0, d_theta.y), w);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_error;
    use rand::{Rng, SeedableRng};

    /// Points every 5 cm on the walls of an L-shaped room with a pillar: not symmetric.
    fn walls() -> Vec<Point2<f64>> {
        let segments: [((f64, f64), (f64, f64)); 8] = [
            ((0.0, 0.0), (8.0, 0.0)),
            ((8.0, 0.0), (8.0, 3.0)),
            ((8.0, 3.0), (4.0, 3.0)),
            ((4.0, 3.0), (4.0, 6.0)),
            ((4.0, 6.0), (0.0, 6.0)),
            ((0.0, 6.0), (0.0, 0.0)),
            ((2.0, 2.0), (2.5, 2.0)),
            ((2.5, 2.0), (2.5, 2.5)),
        ];
        let mut points = Vec::new();
        for ((x0, y0), (x1, y1)) in segments {
            let n = ((x1 - x0).hypot(y1 - y0) / 0.05_f64).round() as usize;
            for i in 0..n {
                let t = i as f64 / n as f64;
                points.push(Point2::new(x0 + t * (x1 - x0), y0 + t * (y1 - y0)));
            }
        }
        points
    }

    #[test]
    fn feature_grid_finds_the_nearest_feature_within_the_radius() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        let features: Vec<Feature> = (0..400)
            .map(|_| Feature {
                position: Point2::new(rng.random_range(-20.0..5.0), rng.random_range(3.0..9.0)),
                descriptor: vec![],
            })
            .collect();
        let radius = 0.5;
        let grid = FeatureGrid::build(&features, radius).unwrap();
        let mut found = 0;
        for _ in 0..5000 {
            let q = Point2::new(rng.random_range(-22.0..7.0), rng.random_range(1.0..11.0));
            let brute = features
                .iter()
                .enumerate()
                .map(|(i, f)| ((f.position - q).norm_squared(), i))
                .filter(|&(d2, _)| d2 <= radius * radius)
                .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
                .map(|(_, i)| i);
            assert_eq!(grid.nearest_within(&q).map(|(i, _)| i), brute, "{q}");
            if let Some((i, p)) = grid.nearest_within(&q) {
                assert_eq!(p, features[i].position);
            }
            found += usize::from(brute.is_some());
        }
        assert!(found > 500, "{found}");
        assert!(FeatureGrid::build(&[], radius).is_none());
        assert!(FeatureGrid::build(&features, 0.0).is_none());
    }

    #[test]
    fn converges_from_perturbed_starts() {
        let map_points = walls();
        let icp = IcpMap::new(map_points.clone(), vec![], IcpConfig::default()).unwrap();
        let truth = pose2(3.0, 1.5, 0.7);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let scan = noisy_scan(&map_points, &truth, &mut rng);
        for _ in 0..10 {
            let start = perturbed(&truth, &mut rng);
            let result = icp.refine(&scan, &[], &start).unwrap();
            let (dt, dr) = pose_error(&result.map_from_laser, &truth);
            assert!(dt < 0.02 && dr < 0.005, "from {start:?}: {dt} m {dr} rad");
            assert!(result.inlier_fraction > 0.9, "{result:?}");
            let cov = result.covariance.unwrap();
            assert!(cov[(0, 0)] > 0.0 && cov[(0, 0)] < 1e-3, "{cov}");
        }
    }

    #[test]
    fn without_a_lookup_grid_the_k_d_tree_aligns_as_well() {
        let map_points = walls();
        let grid = IcpMap::new(map_points.clone(), vec![], IcpConfig::default()).unwrap();
        let tree_config = IcpConfig {
            lookup_cell_m: 0.0,
            ..IcpConfig::default()
        };
        let tree = IcpMap::new(map_points.clone(), vec![], tree_config).unwrap();
        let truth = pose2(-2.0, 0.5, 2.4);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(23);
        let scan = noisy_scan(&map_points, &truth, &mut rng);
        for _ in 0..5 {
            let start = perturbed(&truth, &mut rng);
            let by_tree = tree.refine(&scan, &[], &start).unwrap();
            let (dt, dr) = pose_error(&by_tree.map_from_laser, &truth);
            assert!(dt < 0.02 && dr < 0.005, "from {start:?}: {dt} m {dr} rad");
            let by_grid = grid.refine(&scan, &[], &start).unwrap();
            let (dt, dr) = pose_error(&by_tree.map_from_laser, &by_grid.map_from_laser);
            assert!(
                dt < 2e-3 && dr < 1e-3,
                "tree and grid apart: {dt} m {dr} rad"
            );
        }
    }

    /// `truth` moved by up to 0.3 m along each axis and turned by up to 0.08 rad: an ICP start.
    fn perturbed(truth: &Pose2, rng: &mut impl Rng) -> Pose2 {
        pose2(
            truth.translation.x + rng.random_range(-0.3..0.3),
            truth.translation.y + rng.random_range(-0.3..0.3),
            truth.rotation.angle() + rng.random_range(-0.08..0.08),
        )
    }

    /// The scan of [`walls`] seen from `truth`: every third wall point, with 1 cm of noise drawn
    /// from `rng`, in the laser frame.
    fn noisy_scan(
        map_points: &[Point2<f64>],
        truth: &Pose2,
        rng: &mut impl Rng,
    ) -> Vec<Point2<f64>> {
        map_points
            .iter()
            .step_by(3)
            .map(|p| {
                let noisy =
                    p + Vector2::new(rng.random_range(-0.01..0.01), rng.random_range(-0.01..0.01));
                truth.inverse_transform_point(&noisy)
            })
            .collect()
    }

    #[test]
    fn the_approximate_phase_ends_where_exact_icp_does() {
        let map_points = walls();
        let exact_config = IcpConfig {
            approximate_until_m: 0.0,
            stall_cost_change: 0.0,
            ..IcpConfig::default()
        };
        let exact = IcpMap::new(map_points.clone(), vec![], exact_config).unwrap();
        let truth = pose2(3.0, 1.5, 0.7);
        let scan = noisy_scan(
            &map_points,
            &truth,
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(5),
        );
        // Every point, and every 2nd and 3rd, in the approximate phase.
        for stride in [1, 2, 3] {
            let config = IcpConfig {
                approximate_stride: stride,
                ..IcpConfig::default()
            };
            let phased = IcpMap::new(map_points.clone(), vec![], config).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
            for _ in 0..10 {
                let start = perturbed(&truth, &mut rng);
                let a = phased.refine(&scan, &[], &start).unwrap();
                let b = exact.refine(&scan, &[], &start).unwrap();
                let (dt, dr) = pose_error(&a.map_from_laser, &b.map_from_laser);
                assert!(
                    dt < 0.005 && dr < 0.002,
                    "stride {stride} from {start:?}: {dt} m {dr} rad apart"
                );
                assert!(a.converged && b.converged);
            }
        }
    }

    /// ICP over [`walls`] with the default settings, and its [`noisy_scan`] from (3, 1.5, 0.7)
    /// drawn with `seed`.
    fn walls_and_scan(seed: u64) -> (IcpMap, Vec<Point2<f64>>) {
        let map_points = walls();
        let scan = noisy_scan(
            &map_points,
            &pose2(3.0, 1.5, 0.7),
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(seed),
        );
        let icp = IcpMap::new(map_points, vec![], IcpConfig::default()).unwrap();
        (icp, scan)
    }

    #[test]
    fn statistics_after_the_alignment_are_the_refinements_own() {
        let (icp, scan) = walls_and_scan(11);
        for (start, stop_after) in [
            (pose2(3.25, 1.3, 0.64), usize::MAX),
            (pose2(2.8, 1.7, 0.75), usize::MAX),
            (pose2(3.25, 1.3, 0.64), 3),
        ] {
            let keep_going = |iterations: usize, _: &Pose2| iterations < stop_after;
            let refined = icp.refine_while(&scan, &[], &start, keep_going).unwrap();
            let alignment = icp.align_while(&scan, &[], &start, keep_going).unwrap();
            assert_eq!(alignment.map_from_laser, refined.map_from_laser);
            assert_eq!(icp.statistics(&scan, &[], &alignment), refined);
        }
    }

    #[test]
    fn a_zero_approximate_stride_is_refused() {
        let err = IcpMap::new(
            walls(),
            vec![],
            IcpConfig {
                approximate_stride: 0,
                ..IcpConfig::default()
            },
        )
        .unwrap_err();
        assert_eq!(err.field, "approximate_stride");
    }

    #[test]
    fn a_refinement_stops_where_the_caller_says() {
        let (icp, scan) = walls_and_scan(7);
        let truth = pose2(3.0, 1.5, 0.7);
        let start = pose2(3.25, 1.3, 0.64);
        let mut asked = Vec::new();
        let stopped = icp
            .refine_while(&scan, &[], &start, |iterations, _| {
                asked.push(iterations);
                iterations < 3
            })
            .unwrap();
        assert_eq!(asked, [1, 2, 3]);
        assert_eq!(stopped.iterations, 3);
        assert!(!stopped.converged);
        // Left to run, the same refinement goes further.
        let full = icp.refine(&scan, &[], &start).unwrap();
        assert!(full.iterations > 3 && full.converged, "{full:?}");
        assert!(pose_error(&full.map_from_laser, &truth).0 < 0.02);
    }

    #[test]
    fn voxel_filtered_scan_points_still_converge() {
        let map_points = walls();
        let config = IcpConfig {
            scan_voxel_m: 0.15,
            ..IcpConfig::default()
        };
        let icp = IcpMap::new(map_points.clone(), vec![], config).unwrap();
        let truth = pose2(-1.0, 2.0, -2.2);
        let scan = icp.scan_points(map_points.iter().map(|p| truth.inverse_transform_point(p)));
        // Every 5 cm on the walls, one point per 15 cm square: a third or so remain.
        assert!(scan.len() * 2 < map_points.len() && scan.len() * 4 > map_points.len());
        let start = pose2(-0.8, 2.2, -2.15);
        let result = icp.refine(&scan, &[], &start).unwrap();
        let (dt, dr) = pose_error(&result.map_from_laser, &truth);
        assert!(dt < 0.01 && dr < 0.002, "{dt} m {dr} rad");
        let bad = IcpConfig {
            scan_voxel_m: -0.1,
            ..IcpConfig::default()
        };
        assert_eq!(
            IcpMap::new(map_points, vec![], bad).unwrap_err().field,
            "scan_voxel_m"
        );
    }

    #[test]
    fn a_corridor_leaves_one_direction_unconstrained() {
        // Two parallel walls along x: nothing fixes x.
        let mut map_points = Vec::new();
        for i in 0..400 {
            let x = i as f64 * 0.05;
            map_points.push(Point2::new(x, 0.0));
            map_points.push(Point2::new(x, 2.0));
        }
        let icp = IcpMap::new(map_points.clone(), vec![], IcpConfig::default()).unwrap();
        let truth = pose2(10.0, 1.0, 0.0);
        let scan: Vec<Point2<f64>> = map_points
            .iter()
            .filter(|p| (p.x - 10.0).abs() < 4.0)
            .map(|p| truth.inverse_transform_point(p))
            .collect();
        let result = icp.refine(&scan, &[], &pose2(10.2, 1.1, 0.02)).unwrap();
        let h = result.hessian;
        // Curvature along x is tiny compared with y.
        assert!(h[(0, 0)] < 1e-3 * h[(1, 1)], "{h}");
        assert!((result.map_from_laser.translation.y - 1.0).abs() < 0.01);
    }

    #[test]
    fn matched_descriptors_pull_keypoints_together() {
        let map_points = walls();
        let corners = [
            Point2::new(8.0, 3.0),
            Point2::new(4.0, 3.0),
            Point2::new(2.5, 2.0),
        ];
        let features: Vec<Feature> = corners
            .iter()
            .enumerate()
            .map(|(i, p)| Feature {
                position: *p,
                descriptor: vec![i as f64, 1.0, 0.5],
            })
            .collect();
        let truth = pose2(3.0, 1.5, 0.7);
        let scan_features: Vec<Feature> = features
            .iter()
            .map(|f| Feature {
                position: truth.inverse_transform_point(&f.position),
                descriptor: f.descriptor.iter().map(|v| v + 0.01).collect(),
            })
            .collect();
        let scan: Vec<Point2<f64>> = map_points
            .iter()
            .step_by(4)
            .map(|p| truth.inverse_transform_point(p))
            .collect();
        let config = IcpConfig {
            feature_gain: 1.0,
            ..IcpConfig::default()
        };
        let icp = IcpMap::new(map_points, features, config).unwrap();
        let result = icp
            .refine(&scan, &scan_features, &pose2(3.2, 1.35, 0.65))
            .unwrap();
        assert_eq!(result.feature_pairs, 3);
        let (dt, dr) = pose_error(&result.map_from_laser, &truth);
        assert!(dt < 0.01 && dr < 0.003, "{dt} {dr}");
    }

    #[test]
    fn the_lookup_grid_returns_the_nearest_point_to_within_half_a_cell() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // Occupied cell centres of a 5 cm grid, as a map gives them.
        let cell = 0.05;
        let points: Vec<Point2<f64>> = (0..300)
            .map(|_| {
                let (col, row) = (rng.random_range(0..160), rng.random_range(0..60));
                Point2::new(
                    -3.0 + (col as f64 + 0.5) * cell,
                    1.0 + (row as f64 + 0.5) * cell,
                )
            })
            .collect();
        let lookup = NearestLookup::build(&points, cell, 1.0, usize::MAX).unwrap();
        // Cells near Voronoi borders keep several points: the queries below exercise both kinds.
        assert!(!lookup.lists.is_empty());
        let half_diagonal = cell * std::f64::consts::FRAC_1_SQRT_2;
        let mut inexact = 0;
        for _ in 0..5000 {
            let q = Point2::new(rng.random_range(-5.0..7.0), rng.random_range(-1.0..6.0));
            let exact = points
                .iter()
                .map(|p| (p - q).norm())
                .fold(f64::INFINITY, f64::min);
            match lookup.get(&q, &points) {
                Some(i) => {
                    let found = (points[i] - q).norm();
                    assert!(
                        found <= exact + half_diagonal,
                        "{q}: {found} against {exact}"
                    );
                    inexact += usize::from(found > exact + 1e-12);
                }
                None => assert!(exact > 1.0, "{q}: nearest at {exact} but none returned"),
            }
        }
        // 2 of 5000 measured (a point two cells away beating the 3 x 3 neighbourhood's best).
        assert!(inexact <= 5, "{inexact} of 5000 not the exact nearest");
    }

    #[test]
    fn too_few_correspondences_is_none() {
        let icp = IcpMap::new(walls(), vec![], IcpConfig::default()).unwrap();
        let far = vec![Point2::new(100.0, 100.0); 50];
        assert!(icp.refine(&far, &[], &Pose2::identity()).is_none());
        let empty = IcpMap::new(vec![], vec![], IcpConfig::default()).unwrap();
        assert!(empty.refine(&walls(), &[], &Pose2::identity()).is_none());
    }
}
