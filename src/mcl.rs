//! Monte Carlo Localization, the baseline the one-scan localizer is measured against: the particle
//! filter of Probabilistic Robotics (Thrun, Burgard, Fox 2005, "PR" below) as ROS AMCL implements it.
//!
//! - Global initialization: particles uniform over the map's free cells, headings uniform.
//! - Motion: `sample_motion_model_odometry` (PR Table 5.6) with AMCL's four `alpha` noise parameters.
//! - Sensor: the likelihood field (PR Table 6.3) on a distance field computed once per map
//!   ([`MclMap::new`]), `z_hit` / `z_rand` mixture, `sigma_hit`, up to `max_beams` beams, invalid and
//!   no-return beams skipped. Beams combine as PR's product (AMCL's `likelihood_field_prob`), tempered
//!   by an exponent (`likelihood_exponent`, GMapping's `ogain` idea): the untempered product of 60
//!   beams is so peaked that a uniform cloud collapses onto its first lucky particle, and AMCL's
//!   `likelihood_field` alternative, `1 + sum pz^3` ([`BeamModel::CubicSum`]), so flat that the cloud
//!   never gathered on the corrected logs (see [`MclConfig::default`]).
//! - Resampling: low variance (PR Table 4.4), only when the effective sample size drops below
//!   `resample_neff_ratio * N`; optionally KLD-adaptive (PR Table 8.4) and with augmented-MCL recovery
//!   (random particles when the short-term likelihood average falls below the long-term one, PR Table 8.3).
//! - Like AMCL, the filter updates only after the robot moved `update_min_translation_m` or turned
//!   `update_min_rotation_rad` (the first scan always updates); smaller motions accumulate.
//! - The estimate is the weighted mean of the heaviest cluster (AMCL's bins of 0.5 m x 0.5 m x 10
//!   degrees joined when adjacent): the mean of a cloud with two modes lies between them, on no pose.
//!   The status turns `localized` once the weighted spread of all particles is below
//!   `converged_xy_m` in x and y and `converged_theta_rad` in heading.
//!
//! Every random draw comes from one ChaCha8 generator seeded in [`Mcl::new`], so a run repeats
//! exactly; the parallel part (weighting, with rayon) draws nothing. The laser is taken to sit at the
//! robot's origin (odometry moves the laser frame): true for the CARMEN logs (`robot_frontlaser_offset
//! 0`), and there is no TF to say otherwise for a bag.

use crate::error::ConfigError;
use crate::geometry::{angle_diff, heading, pose2, wrap_angle, Pose2};
use crate::io::OdometryRecord;
use crate::map::{CellState, OccupancyGrid};
use crate::scan::Scan;
use nalgebra::Point2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;
use std::time::Instant;

/// KLD-adaptive sampling (Fox 2003, PR Table 8.4): the particle count follows the spread of the cloud.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KldConfig {
    /// Off by default: the comparison of EVAL.md fixes 5000 particles.
    pub enabled: bool,
    /// Fewest particles after a resampling.
    pub min_particles: usize,
    /// Most particles after a resampling (global initialization draws [`MclConfig::particles`]).
    pub max_particles: usize,
    /// Bound on the KL divergence between sample and true posterior (AMCL `kld_err`, 0.01).
    pub epsilon: f64,
    /// Upper standard normal quantile of 1 - delta (2.326 for delta = 0.01; AMCL's `kld_z`).
    pub z: f64,
    /// Histogram bin size in x and y [m].
    pub bin_xy_m: f64,
    /// Histogram bin size in heading [rad].
    pub bin_theta_rad: f64,
}

impl Default for KldConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            min_particles: 500,
            max_particles: 5000,
            epsilon: 0.01,
            z: 2.326,
            bin_xy_m: 0.5,
            bin_theta_rad: 10f64.to_radians(),
        }
    }
}

/// How the per-beam likelihoods `pz = z_hit exp(-d^2 / (2 sigma_hit^2)) + z_rand / range_max` of one
/// scan make one particle's likelihood.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BeamModel {
    /// AMCL's `likelihood_field` model: `1 + sum pz^3`. Soft: a uniform cloud does not collapse on
    /// its first lucky particle, but it sharpens so slowly that it spreads faster than it gathers.
    CubicSum,
    /// PR Table 6.3 and AMCL's `likelihood_field_prob`: `prod pz`, beams independent. Sharp.
    Product,
}

/// Every setting of the filter, readable from TOML with serde; defaults are AMCL's where AMCL has one,
/// except the noise and beam model, measured on the corrected logs (see the comments in `Default`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MclConfig {
    /// Particles of the global initialization (EVAL.md and the paper: 5000). Too few for these
    /// buildings: from 10 uniform starts (300 scans each) 5000 fixed 5 of 10 runs on Intel and 4 of
    /// 10 on ACES, 20000 fixed 7 and 7; the runs that fail lock onto a wrong place within 10-40
    /// scans, having lost every particle near the truth.
    pub particles: usize,
    /// Rotation noise from rotation (PR alpha1, AMCL `odom_alpha1`) [rad^2/rad^2].
    pub alpha1: f64,
    /// Rotation noise from translation (PR alpha2) [rad^2/m^2].
    pub alpha2: f64,
    /// Translation noise from translation (PR alpha3) [m^2/m^2].
    pub alpha3: f64,
    /// Translation noise from rotation (PR alpha4) [m^2/rad^2].
    pub alpha4: f64,
    /// Weight of the Gaussian hit term of a beam.
    pub z_hit: f64,
    /// Weight of the uniform random term of a beam (spread over `[0, range_max]`).
    pub z_rand: f64,
    /// Standard deviation of the hit term [m].
    pub sigma_hit_m: f64,
    /// Distances to the nearest obstacle are capped here (AMCL `laser_likelihood_max_dist`) [m].
    pub likelihood_max_dist_m: f64,
    /// How the beams of a scan combine into one particle's likelihood.
    pub beam_model: BeamModel,
    /// The likelihood is raised to this power (tempering, 0 < s <= 1): the beams of one scan are not
    /// independent, and a product over all of them is overconfident (GMapping's `ogain` does the same).
    pub likelihood_exponent: f64,
    /// Beams used per update, evenly spaced over the scan's valid beams (AMCL `laser_max_beams`).
    pub max_beams: usize,
    /// Scans with fewer valid beams leave the filter unchanged (their motion waits for the next scan).
    pub min_valid_beams: usize,
    /// Update only after this much travel since the last update (AMCL `update_min_d`) [m].
    pub update_min_translation_m: f64,
    /// ... or this much turning (AMCL `update_min_a`) [rad].
    pub update_min_rotation_rad: f64,
    /// Resample when the effective sample size falls below this share of the particle count.
    pub resample_neff_ratio: f64,
    /// Decay of the long-term likelihood average (AMCL `recovery_alpha_slow`; 0 disables recovery).
    pub recovery_alpha_slow: f64,
    /// Decay of the short-term likelihood average (AMCL `recovery_alpha_fast`).
    pub recovery_alpha_fast: f64,
    /// KLD-adaptive sampling.
    pub kld: KldConfig,
    /// Cluster bin size in x and y [m] (AMCL's kd-tree leaves).
    pub cluster_xy_m: f64,
    /// Cluster bin size in heading [rad].
    pub cluster_theta_rad: f64,
    /// Converged when the weighted standard deviation of x and of y is below this [m] ...
    pub converged_xy_m: f64,
    /// ... and the circular standard deviation of the heading below this [rad].
    pub converged_theta_rad: f64,
}

impl Default for MclConfig {
    fn default() -> Self {
        Self {
            particles: 5000,
            // AMCL's 0.2 assumes updates every 0.2 m; the corrected logs move 0.6-1 m between scans,
            // and with 0.2 the cloud spread faster than the scans could gather it (0 of 5 starts fixed
            // on Intel within 150 scans). Their odometry errs by about 0.1 m and 0.1 rad per metre.
            alpha1: 0.05,
            alpha2: 0.05,
            alpha3: 0.05,
            alpha4: 0.05,
            z_hit: 0.95,
            z_rand: 0.05,
            sigma_hit_m: 0.2,
            likelihood_max_dist_m: 2.0,
            // Measured on Intel (10 starts, 150 scans each): AMCL's cubic sum fixed 0 of 5 runs, the
            // tempered product 6 to 8 of 10 (exponent 0.1: 6, 0.05: 8, 0.03: 6).
            beam_model: BeamModel::Product,
            likelihood_exponent: 0.05,
            max_beams: 60,
            min_valid_beams: 10,
            update_min_translation_m: 0.2,
            update_min_rotation_rad: PI / 6.0,
            resample_neff_ratio: 0.5,
            recovery_alpha_slow: 0.001,
            recovery_alpha_fast: 0.1,
            kld: KldConfig::default(),
            cluster_xy_m: 0.5,
            cluster_theta_rad: 10f64.to_radians(),
            converged_xy_m: 0.25,
            converged_theta_rad: 0.15,
        }
    }
}

impl MclConfig {
    /// Checks every field once.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let non_negative = [
            ("alpha1", self.alpha1),
            ("alpha2", self.alpha2),
            ("alpha3", self.alpha3),
            ("alpha4", self.alpha4),
            ("z_hit", self.z_hit),
            ("z_rand", self.z_rand),
            ("update_min_translation_m", self.update_min_translation_m),
            ("update_min_rotation_rad", self.update_min_rotation_rad),
            ("recovery_alpha_slow", self.recovery_alpha_slow),
            ("recovery_alpha_fast", self.recovery_alpha_fast),
            ("converged_xy_m", self.converged_xy_m),
            ("converged_theta_rad", self.converged_theta_rad),
        ];
        for (field, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ConfigError {
                    field,
                    message: format!("must be a finite number >= 0, got {value}"),
                });
            }
        }
        let positive = [
            ("sigma_hit_m", self.sigma_hit_m),
            ("likelihood_exponent", self.likelihood_exponent),
            ("likelihood_max_dist_m", self.likelihood_max_dist_m),
            ("cluster_xy_m", self.cluster_xy_m),
            ("cluster_theta_rad", self.cluster_theta_rad),
            ("kld.epsilon", self.kld.epsilon),
            ("kld.z", self.kld.z),
            ("kld.bin_xy_m", self.kld.bin_xy_m),
            ("kld.bin_theta_rad", self.kld.bin_theta_rad),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ConfigError {
                    field,
                    message: format!("must be a finite number > 0, got {value}"),
                });
            }
        }
        if self.z_hit + self.z_rand <= 0.0 {
            return Err(ConfigError {
                field: "z_hit",
                message: "z_hit + z_rand must be > 0".into(),
            });
        }
        if !(self.resample_neff_ratio.is_finite()
            && (0.0..=1.0).contains(&self.resample_neff_ratio))
        {
            return Err(ConfigError {
                field: "resample_neff_ratio",
                message: format!("must lie in [0, 1], got {}", self.resample_neff_ratio),
            });
        }
        if self.recovery_alpha_slow > 0.0 && self.recovery_alpha_fast <= self.recovery_alpha_slow {
            return Err(ConfigError {
                field: "recovery_alpha_fast",
                message: "must exceed recovery_alpha_slow (the short-term average reacts faster)"
                    .into(),
            });
        }
        for (field, value) in [("particles", self.particles), ("max_beams", self.max_beams)] {
            if value == 0 {
                return Err(ConfigError {
                    field,
                    message: "must be at least 1".into(),
                });
            }
        }
        if self.kld.enabled
            && (self.kld.min_particles == 0 || self.kld.min_particles > self.kld.max_particles)
        {
            return Err(ConfigError {
                field: "kld.min_particles",
                message: format!(
                    "must lie in [1, kld.max_particles = {}], got {}",
                    self.kld.max_particles, self.kld.min_particles
                ),
            });
        }
        Ok(())
    }
}

/// The map side of the filter, built once per map and shared by any number of filters: the likelihood
/// field and the free cells that global initialization and recovery draw from.
#[derive(Debug, Clone)]
pub struct MclMap {
    config: MclConfig,
    width: usize,
    height: usize,
    resolution_m: f64,
    grid_from_map: Pose2,
    /// Heading of `grid_from_map` [rad].
    grid_yaw_rad: f64,
    /// Map-frame bounding box of the grid [m]: (min x, min y, max x, max y).
    extent_m: (f64, f64, f64, f64),
    /// Hit term `exp(-d^2 / (2 sigma_hit^2))` per cell, d capped at `likelihood_max_dist_m` (PR Table
    /// 6.3 with the distance precomputed, as AMCL's `map_update_cspace`).
    hit_likelihood: Vec<f32>,
    /// The hit term of an endpoint off the grid (at the capped distance).
    far_hit_likelihood: f32,
    free_cells: Vec<Point2<f64>>,
}

impl MclMap {
    /// Precomputes the likelihood field and lists the free cells; fails on an invalid configuration or
    /// a map without a single free cell.
    pub fn new(grid: &OccupancyGrid, config: &MclConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        let field = grid.distance_field();
        let variance2 = 2.0 * config.sigma_hit_m * config.sigma_hit_m;
        let max_d = config.likelihood_max_dist_m;
        let hit = |d: f64| (-(d.min(max_d)).powi(2) / variance2).exp() as f32;
        let hit_likelihood = field.distances_m().iter().map(|&d| hit(d as f64)).collect();
        // Free cells by their lower-left corner: a draw adds a uniform offset inside the cell.
        let free_cells: Vec<Point2<f64>> = (0..grid.cells().len())
            .filter(|&i| OccupancyGrid::classify(grid.cells()[i]) == CellState::Free)
            .map(|i| {
                let cell = grid.cell_at(i);
                Point2::new(
                    cell.col as f64 * grid.resolution_m(),
                    cell.row as f64 * grid.resolution_m(),
                )
            })
            .collect();
        if free_cells.is_empty() {
            return Err(ConfigError {
                field: "map",
                message: "the map has no free cell to spread particles over".into(),
            });
        }
        let corners = grid.corners();
        let fold = |f: fn(f64, f64) -> f64, init: f64, c: fn(&Point2<f64>) -> f64| {
            corners.iter().map(c).fold(init, f)
        };
        let extent_m = (
            fold(f64::min, f64::INFINITY, |p| p.x),
            fold(f64::min, f64::INFINITY, |p| p.y),
            fold(f64::max, f64::NEG_INFINITY, |p| p.x),
            fold(f64::max, f64::NEG_INFINITY, |p| p.y),
        );
        Ok(Self {
            config: config.clone(),
            extent_m,
            width: grid.width(),
            height: grid.height(),
            resolution_m: grid.resolution_m(),
            grid_from_map: grid.map_from_grid().inverse(),
            grid_yaw_rad: heading(&grid.map_from_grid().inverse()),
            hit_likelihood,
            far_hit_likelihood: hit(max_d),
            free_cells,
        })
    }

    /// The settings the filters on this map use.
    pub fn config(&self) -> &MclConfig {
        &self.config
    }

    /// Number of free cells particles are drawn from.
    pub fn free_cell_count(&self) -> usize {
        self.free_cells.len()
    }

    /// A pose uniform over the free cells, heading uniform in (-pi, pi].
    fn random_particle(&self, rng: &mut ChaCha8Rng) -> Particle {
        let corner = self.free_cells[rng.random_range(0..self.free_cells.len())];
        let in_grid = Point2::new(
            corner.x + rng.random::<f64>() * self.resolution_m,
            corner.y + rng.random::<f64>() * self.resolution_m,
        );
        let p = self.grid_from_map.inverse_transform_point(&in_grid);
        Particle {
            x: p.x,
            y: p.y,
            theta: wrap_angle(rng.random_range(-PI..PI)),
        }
    }

    /// The natural log of the likelihood of one particle, the endpoints given in the laser frame:
    /// [`BeamModel::CubicSum`] `ln(1 + sum pz^3)` or [`BeamModel::Product`] `sum ln pz`.
    fn log_likelihood(
        &self,
        particle: &Particle,
        endpoints: &[Point2<f64>],
        rand_term: f64,
    ) -> f64 {
        // grid_from_laser = grid_from_map * map_from_laser, then each endpoint into cells.
        let g = &self.grid_from_map;
        let (gc, gs) = (g.rotation.cos_angle(), g.rotation.sin_angle());
        let gx = gc * particle.x - gs * particle.y + g.translation.x;
        let gy = gs * particle.x + gc * particle.y + g.translation.y;
        let (s, c) = (particle.theta + self.grid_yaw_rad).sin_cos();
        let inv_res = 1.0 / self.resolution_m;
        let (w, h) = (self.width as f64, self.height as f64);
        let z_hit = self.config.z_hit;
        let (mut cubic_sum, mut log_product, mut product) = (1.0, 0.0, 1.0);
        for (k, e) in endpoints.iter().enumerate() {
            let col = (gx + c * e.x - s * e.y) * inv_res;
            let row = (gy + s * e.x + c * e.y) * inv_res;
            // Truncation is floor for the non-negative coordinates inside the grid.
            let hit = if col >= 0.0 && row >= 0.0 && col < w && row < h {
                self.hit_likelihood[row as usize * self.width + col as usize]
            } else {
                self.far_hit_likelihood
            };
            let pz = z_hit * hit as f64 + rand_term;
            match self.config.beam_model {
                BeamModel::CubicSum => cubic_sum += pz * pz * pz,
                BeamModel::Product => {
                    // One logarithm per 16 beams: a product of 16 factors >= 1e-19 cannot underflow.
                    product *= pz.max(1e-19);
                    if k % 16 == 15 {
                        log_product += product.ln();
                        product = 1.0;
                    }
                }
            }
        }
        match self.config.beam_model {
            BeamModel::CubicSum => cubic_sum.ln(),
            BeamModel::Product => log_product + product.ln(),
        }
    }
}

/// One particle: a hypothesis of `map_from_laser` [m, m, rad].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Particle {
    /// x [m].
    pub x: f64,
    /// y [m].
    pub y: f64,
    /// Heading [rad], in (-pi, pi].
    pub theta: f64,
}

impl Particle {
    /// The particle as a pose.
    pub fn pose(&self) -> Pose2 {
        pose2(self.x, self.y, self.theta)
    }

    fn from_pose(pose: &Pose2) -> Self {
        Self {
            x: pose.translation.x,
            y: pose.translation.y,
            theta: heading(pose),
        }
    }
}

/// The motion between two odometry readings, as PR's odometry model splits it: turn `rot1`, drive
/// `trans` straight, turn `rot2` [rad, m, rad].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryMotion {
    /// First turn, towards the direction of travel [rad].
    pub rot1_rad: f64,
    /// Straight-line travel [m].
    pub trans_m: f64,
    /// Second turn, to the final heading [rad].
    pub rot2_rad: f64,
}

impl OdometryMotion {
    /// Splits `prev_from_curr` (the motion in the frame of the earlier reading, `odom_from_prev^-1 *
    /// odom_from_curr`) as PR Table 5.6 lines 2-4. Below 1 cm of travel the direction of travel is
    /// noise, so `rot1` is 0 (AMCL does the same).
    pub fn from_relative(prev_from_curr: &Pose2) -> Self {
        let t = prev_from_curr.translation.vector;
        let trans_m = t.norm();
        let rot1_rad = if trans_m < 0.01 { 0.0 } else { t.y.atan2(t.x) };
        let rot2_rad = angle_diff(heading(prev_from_curr), rot1_rad);
        Self {
            rot1_rad,
            trans_m,
            rot2_rad,
        }
    }

    /// The noise-free relative motion.
    pub fn relative(&self) -> Pose2 {
        pose2(
            self.trans_m * self.rot1_rad.cos(),
            self.trans_m * self.rot1_rad.sin(),
            self.rot1_rad + self.rot2_rad,
        )
    }

    /// The variances [rad^2, m^2, rad^2] of the noise `sample_motion_model_odometry` adds to rot1,
    /// trans and rot2 (PR Table 5.6 lines 5-7). For rotations, as AMCL, the smaller of the turn and
    /// the turn minus pi counts, so that driving backwards is not a half turn.
    pub fn noise_variances(&self, alphas: [f64; 4]) -> (f64, f64, f64) {
        let [a1, a2, a3, a4] = alphas;
        let turn = |r: f64| angle_diff(r, 0.0).abs().min(angle_diff(r, PI).abs());
        let (r1, r2, t) = (turn(self.rot1_rad), turn(self.rot2_rad), self.trans_m);
        (
            a1 * r1 * r1 + a2 * t * t,
            a3 * t * t + a4 * (r1 * r1 + r2 * r2),
            a1 * r2 * r2 + a2 * t * t,
        )
    }
}

/// PR Table 5.6, `sample_motion_model_odometry`: one sample of the pose after `motion` from `pose`.
pub fn sample_motion_model_odometry(
    pose: &Pose2,
    motion: &OdometryMotion,
    alphas: [f64; 4],
    rng: &mut ChaCha8Rng,
) -> Pose2 {
    let variances = motion.noise_variances(alphas);
    sample_particle(&Particle::from_pose(pose), motion, variances, rng).pose()
}

fn sample_particle(
    p: &Particle,
    motion: &OdometryMotion,
    (v_rot1, v_trans, v_rot2): (f64, f64, f64),
    rng: &mut ChaCha8Rng,
) -> Particle {
    let rot1 = motion.rot1_rad - gaussian(rng, v_rot1.sqrt());
    let trans = motion.trans_m - gaussian(rng, v_trans.sqrt());
    let rot2 = motion.rot2_rad - gaussian(rng, v_rot2.sqrt());
    let direction = p.theta + rot1;
    Particle {
        x: p.x + trans * direction.cos(),
        y: p.y + trans * direction.sin(),
        theta: wrap_angle(p.theta + rot1 + rot2),
    }
}

/// A zero-mean normal draw with standard deviation `sigma` (Box-Muller; no draw when sigma is 0, so a
/// motion without noise leaves the generator where it was).
fn gaussian(rng: &mut ChaCha8Rng, sigma: f64) -> f64 {
    if sigma <= 0.0 {
        return 0.0;
    }
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]: ln is finite
    let u2: f64 = rng.random();
    sigma * (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
}

/// Low-variance resampling (PR Table 4.4): `count` indices into `weights` (normalised), one random
/// offset and a fixed stride, so a particle of weight w is drawn `floor(count w)` or `ceil(count w)`
/// times.
pub fn low_variance_resample(weights: &[f64], count: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    let mut out = Vec::with_capacity(count);
    if weights.is_empty() || count == 0 {
        return out;
    }
    let stride = 1.0 / count as f64;
    let r = rng.random::<f64>() * stride;
    let mut c = weights[0];
    let mut i = 0;
    for m in 0..count {
        let u = r + m as f64 * stride;
        while u > c && i + 1 < weights.len() {
            i += 1;
            c += weights[i];
        }
        out.push(i);
    }
    out
}

/// KLD bound (PR Table 8.4 line 17): particles needed so that, with probability 1 - delta, the KL
/// divergence between the sample-based and the true posterior over `bins` occupied bins stays below
/// epsilon.
pub fn kld_bound(bins: usize, epsilon: f64, z: f64) -> f64 {
    if bins < 2 {
        return 0.0;
    }
    let k = (bins - 1) as f64;
    let a = 2.0 / (9.0 * k);
    k / (2.0 * epsilon) * (1.0 - a + a.sqrt() * z).powi(3)
}

/// Whether the filter trusts its estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MclStatus {
    /// The particles have not gathered yet.
    Converging,
    /// The spread of the particles is below the convergence thresholds.
    Localized,
}

impl MclStatus {
    /// The EVAL.md spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            MclStatus::Converging => "converging",
            MclStatus::Localized => "localized",
        }
    }
}

/// The filter's answer after an update.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MclEstimate {
    /// `converging` or `localized`.
    pub status: MclStatus,
    /// Weighted mean of the heaviest cluster: the estimated `map_from_laser`.
    #[serde(skip)]
    pub map_from_laser: Pose2,
    /// Share of the weight in that cluster (0..=1): the EVAL.md `score`.
    pub cluster_weight: f64,
    /// Clusters of adjacent occupied bins.
    pub clusters: usize,
    /// Weighted standard deviation of x and of y over all particles [m].
    pub spread_x_m: f64,
    /// See `spread_x_m` [m].
    pub spread_y_m: f64,
    /// Circular standard deviation of the heading over all particles [rad].
    pub spread_theta_rad: f64,
}

/// What one call of [`Mcl::update`] did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MclUpdate {
    /// Whether the motion and the scan were applied (false: too little motion since the last
    /// update, or too few valid beams).
    pub updated: bool,
    /// Whether the particles were resampled.
    pub resampled: bool,
    /// Random particles injected by recovery in that resampling.
    pub injected: usize,
    /// Effective sample size after weighting (before any resampling).
    pub n_eff: f64,
    /// Particles after the update.
    pub particles: usize,
    /// Wall time of the call [ms].
    pub elapsed_ms: f64,
}

/// One particle filter on an [`MclMap`].
#[derive(Debug, Clone)]
pub struct Mcl<'a> {
    map: &'a MclMap,
    rng: ChaCha8Rng,
    particles: Vec<Particle>,
    /// Normalised weights, one per particle.
    weights: Vec<f64>,
    likelihoods: Vec<f64>,
    w_slow: f64,
    w_fast: f64,
    /// Odometry motion since the last update (`last_from_now`).
    pending_motion: Pose2,
    updated_once: bool,
    clusterer: Clusterer,
    estimate: MclEstimate,
}

impl<'a> Mcl<'a> {
    /// A filter with `config.particles` particles spread uniformly over the free cells (global
    /// initialization), every draw from a generator seeded with `seed`.
    pub fn new(map: &'a MclMap, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = map.config.particles;
        let particles: Vec<Particle> = (0..n).map(|_| map.random_particle(&mut rng)).collect();
        Self::with_particles(map, rng, particles)
    }

    /// A filter for tracking: `config.particles` particles normally spread around `map_from_laser`
    /// with standard deviations `sigma_xy_m` and `sigma_theta_rad` (what AMCL's initial pose does).
    pub fn new_at(
        map: &'a MclMap,
        seed: u64,
        map_from_laser: &Pose2,
        sigma_xy_m: f64,
        sigma_theta_rad: f64,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let centre = Particle::from_pose(map_from_laser);
        let particles = (0..map.config.particles)
            .map(|_| Particle {
                x: centre.x + gaussian(&mut rng, sigma_xy_m),
                y: centre.y + gaussian(&mut rng, sigma_xy_m),
                theta: wrap_angle(centre.theta + gaussian(&mut rng, sigma_theta_rad)),
            })
            .collect();
        Self::with_particles(map, rng, particles)
    }

    fn with_particles(map: &'a MclMap, rng: ChaCha8Rng, particles: Vec<Particle>) -> Self {
        let n = particles.len();
        let weights = vec![1.0 / n as f64; n];
        let (min_x, min_y, max_x, max_y) = map.extent_m;
        let mut clusterer = Clusterer::new(min_x, min_y, max_x, max_y, &map.config);
        let estimate = clusterer.estimate(&map.config, &particles, &weights);
        Self {
            clusterer,
            map,
            rng,
            particles,
            weights,
            likelihoods: Vec::with_capacity(n),
            w_slow: 0.0,
            w_fast: 0.0,
            pending_motion: Pose2::identity(),
            updated_once: false,
            estimate,
        }
    }

    /// The particles.
    pub fn particles(&self) -> &[Particle] {
        &self.particles
    }

    /// Their normalised weights.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// The current estimate: the one of the last update (or of the initial cloud), moved on by the
    /// odometry that arrived since (as AMCL's published pose follows odometry between updates).
    pub fn estimate(&self) -> MclEstimate {
        MclEstimate {
            map_from_laser: self.estimate.map_from_laser * self.pending_motion,
            ..self.estimate
        }
    }

    /// One step of the filter: `motion` is the odometry motion since the previous call
    /// (`odom_from_prev^-1 * odom_from_now`; `None` when unknown, taken as none), `scan` the new scan.
    /// Motion accumulates until it passes the update thresholds; then the particles move (PR Table
    /// 5.6), are weighted by the likelihood field (in parallel) and, when the effective sample size is
    /// low, resampled.
    pub fn update(&mut self, motion: Option<Pose2>, scan: &Scan) -> MclUpdate {
        let started = Instant::now();
        let config = &self.map.config;
        if let Some(motion) = motion {
            self.pending_motion *= motion;
        }
        let moved = self.pending_motion.translation.vector.norm()
            >= config.update_min_translation_m
            || heading(&self.pending_motion).abs() >= config.update_min_rotation_rad;
        let endpoints = beam_endpoints(scan, config.max_beams);
        let mut outcome = MclUpdate {
            updated: false,
            resampled: false,
            injected: 0,
            n_eff: effective_sample_size(&self.weights),
            particles: self.particles.len(),
            elapsed_ms: 0.0,
        };
        if (self.updated_once && !moved) || endpoints.len() < config.min_valid_beams {
            outcome.elapsed_ms = started.elapsed().as_secs_f64() * 1e3;
            return outcome;
        }
        self.apply_motion();
        self.weigh(&endpoints, scan.range_max_m);
        self.updated_once = true;
        self.estimate = self
            .clusterer
            .estimate(config, &self.particles, &self.weights);
        outcome.updated = true;
        outcome.n_eff = effective_sample_size(&self.weights);
        if outcome.n_eff < config.resample_neff_ratio * self.particles.len() as f64 {
            outcome.resampled = true;
            outcome.injected = self.resample();
        }
        outcome.particles = self.particles.len();
        outcome.elapsed_ms = started.elapsed().as_secs_f64() * 1e3;
        outcome
    }

    fn apply_motion(&mut self) {
        let motion = OdometryMotion::from_relative(&self.pending_motion);
        self.pending_motion = Pose2::identity();
        let c = &self.map.config;
        let variances = motion.noise_variances([c.alpha1, c.alpha2, c.alpha3, c.alpha4]);
        for p in &mut self.particles {
            *p = sample_particle(p, &motion, variances, &mut self.rng);
        }
    }

    /// PR Table 6.3 per particle (parallel, no random draws), then the weights normalised and the
    /// augmented-MCL averages (PR Table 8.3 lines 5-10) updated.
    fn weigh(&mut self, endpoints: &[Point2<f64>], range_max_m: f64) {
        use rayon::prelude::*;
        let map = self.map;
        let rand_term = if range_max_m > 0.0 {
            map.config.z_rand / range_max_m
        } else {
            0.0
        };
        self.particles
            .par_iter()
            .with_min_len(256)
            .map(|p| map.config.likelihood_exponent * map.log_likelihood(p, endpoints, rand_term))
            .collect_into_vec(&mut self.likelihoods);
        // Weights in log space, shifted by the largest so that a product of many beams cannot
        // underflow; `total * e^max` is then PR's w_avg (the weights summed to 1 before).
        let max_log = self
            .likelihoods
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        let mut total = 0.0;
        for (w, l) in self.weights.iter_mut().zip(&self.likelihoods) {
            *w *= (l - max_log).exp();
            total += *w;
        }
        if total > 0.0 && total.is_finite() {
            for w in &mut self.weights {
                *w /= total;
            }
        } else {
            let n = self.weights.len() as f64;
            self.weights.iter_mut().for_each(|w| *w = 1.0 / n);
        }
        let total = total * max_log.exp();
        let c = &map.config;
        // Both averages start at 0, as in AMCL: w_fast then leads w_slow until the long-term
        // average has built up, so a young filter does not inject.
        if c.recovery_alpha_slow > 0.0 && total.is_finite() {
            self.w_slow += c.recovery_alpha_slow * (total - self.w_slow);
            self.w_fast += c.recovery_alpha_fast * (total - self.w_fast);
        }
    }

    /// Draws the new particle set; returns how many random particles recovery injected.
    fn resample(&mut self) -> usize {
        let config = &self.map.config;
        let inject_probability = if config.recovery_alpha_slow > 0.0 && self.w_slow > 0.0 {
            (1.0 - self.w_fast / self.w_slow).max(0.0)
        } else {
            0.0
        };
        let (mut particles, injected) = if config.kld.enabled {
            self.resample_kld(inject_probability)
        } else {
            let n = self.particles.len();
            let injected = (0..n)
                .filter(|_| self.rng.random::<f64>() < inject_probability)
                .count();
            let chosen = low_variance_resample(&self.weights, n - injected, &mut self.rng);
            let mut particles: Vec<Particle> = chosen.iter().map(|&i| self.particles[i]).collect();
            particles.extend((0..injected).map(|_| self.map.random_particle(&mut self.rng)));
            (particles, injected)
        };
        if injected > 0 {
            // AMCL restarts both averages after an injection, so one bad scan does not keep injecting.
            self.w_slow = 0.0;
            self.w_fast = 0.0;
        }
        std::mem::swap(&mut self.particles, &mut particles);
        let n = self.particles.len() as f64;
        self.weights.clear();
        self.weights.resize(self.particles.len(), 1.0 / n);
        injected
    }

    /// PR Table 8.4: independent draws until the count passes the KLD bound of the bins occupied so far.
    fn resample_kld(&mut self, inject_probability: f64) -> (Vec<Particle>, usize) {
        let kld = &self.map.config.kld;
        let mut cumulative = Vec::with_capacity(self.weights.len());
        let mut sum = 0.0;
        for w in &self.weights {
            sum += w;
            cumulative.push(sum);
        }
        let mut bins = std::collections::BTreeSet::new();
        let mut out = Vec::new();
        let mut injected = 0;
        while out.len() < kld.max_particles {
            let particle = if self.rng.random::<f64>() < inject_probability {
                injected += 1;
                self.map.random_particle(&mut self.rng)
            } else {
                let u = self.rng.random::<f64>() * sum;
                let i = cumulative
                    .partition_point(|&c| c < u)
                    .min(self.particles.len() - 1);
                self.particles[i]
            };
            bins.insert(bin_of(&particle, kld.bin_xy_m, kld.bin_theta_rad));
            out.push(particle);
            let needed = kld_bound(bins.len(), kld.epsilon, kld.z).max(kld.min_particles as f64);
            if out.len() as f64 >= needed {
                break;
            }
        }
        (out, injected)
    }
}

/// Endpoints of up to `max_beams` valid beams, evenly spaced over the valid ones, in the laser frame.
fn beam_endpoints(scan: &Scan, max_beams: usize) -> Vec<Point2<f64>> {
    let all = scan.endpoints();
    if all.len() <= max_beams {
        return all.into_iter().map(|(_, p)| p).collect();
    }
    (0..max_beams)
        .map(|k| all[k * (all.len() - 1) / (max_beams - 1).max(1)].1)
        .collect()
}

/// 1 / sum w^2 of normalised weights.
pub fn effective_sample_size(weights: &[f64]) -> f64 {
    let s: f64 = weights.iter().map(|w| w * w).sum();
    if s > 0.0 {
        1.0 / s
    } else {
        0.0
    }
}

fn bin_of(p: &Particle, xy_m: f64, theta_rad: f64) -> (i64, i64, i64) {
    (
        (p.x / xy_m).floor() as i64,
        (p.y / xy_m).floor() as i64,
        ((p.theta + PI) / theta_rad).floor() as i64,
    )
}

/// Clusters particles as AMCL does: bins of `cluster_xy_m` x `cluster_xy_m` x `cluster_theta_rad`,
/// adjacent occupied bins joined (headings wrap around). The bins are a dense array over the map's
/// extent, allocated once; particles that drifted off the map fall into its border bins.
#[derive(Debug, Clone)]
struct Clusterer {
    min_x_m: f64,
    min_y_m: f64,
    nx: usize,
    ny: usize,
    nt: usize,
    /// Per bin: `EMPTY`, or the index of the bin among the occupied ones (then its cluster label).
    labels: Vec<u32>,
}

const EMPTY: u32 = u32::MAX;

impl Clusterer {
    fn new(min_x_m: f64, min_y_m: f64, max_x_m: f64, max_y_m: f64, config: &MclConfig) -> Self {
        let cells = |extent: f64| ((extent / config.cluster_xy_m).ceil() as usize).max(1);
        let (nx, ny) = (cells(max_x_m - min_x_m), cells(max_y_m - min_y_m));
        let nt = ((2.0 * PI) / config.cluster_theta_rad).ceil() as usize;
        Self {
            min_x_m,
            min_y_m,
            nx,
            ny,
            nt,
            labels: vec![EMPTY; nx * ny * nt],
        }
    }

    fn bin(&self, p: &Particle, config: &MclConfig) -> (usize, usize, usize) {
        let along = |v: f64, min: f64, n: usize| {
            ((v - min) / config.cluster_xy_m)
                .floor()
                .clamp(0.0, (n - 1) as f64) as usize
        };
        let t = ((p.theta + PI) / config.cluster_theta_rad).floor() as i64;
        (
            along(p.x, self.min_x_m, self.nx),
            along(p.y, self.min_y_m, self.ny),
            t.rem_euclid(self.nt as i64) as usize,
        )
    }

    fn index(&self, (x, y, t): (usize, usize, usize)) -> usize {
        (t * self.ny + y) * self.nx + x
    }

    /// The heaviest cluster's weighted mean and the spread of the whole cloud.
    fn estimate(
        &mut self,
        config: &MclConfig,
        particles: &[Particle],
        weights: &[f64],
    ) -> MclEstimate {
        // Occupied bins, in order of first particle (deterministic).
        let mut occupied: Vec<usize> = Vec::new();
        let mut particle_bin = Vec::with_capacity(particles.len());
        for p in particles {
            let i = self.index(self.bin(p, config));
            if self.labels[i] == EMPTY {
                self.labels[i] = occupied.len() as u32;
                occupied.push(i);
            }
            particle_bin.push(self.labels[i] as usize);
        }
        // Connected components of the occupied bins over their 26 neighbours.
        let mut component = vec![usize::MAX; occupied.len()];
        let mut clusters = 0;
        let mut stack = Vec::new();
        for start in 0..occupied.len() {
            if component[start] != usize::MAX {
                continue;
            }
            component[start] = clusters;
            stack.push(start);
            while let Some(b) = stack.pop() {
                let i = occupied[b];
                let (x, y, t) = (
                    i % self.nx,
                    (i / self.nx) % self.ny,
                    i / (self.nx * self.ny),
                );
                for dt in [self.nt - 1, 0, 1] {
                    let nt = (t + dt) % self.nt;
                    for ny in y.saturating_sub(1)..=(y + 1).min(self.ny - 1) {
                        for nx in x.saturating_sub(1)..=(x + 1).min(self.nx - 1) {
                            let label = self.labels[self.index((nx, ny, nt))];
                            if label != EMPTY && component[label as usize] == usize::MAX {
                                component[label as usize] = clusters;
                                stack.push(label as usize);
                            }
                        }
                    }
                }
            }
            clusters += 1;
        }
        for &i in &occupied {
            self.labels[i] = EMPTY;
        }
        let mut cluster_weight = vec![0.0; clusters];
        for (b, w) in particle_bin.iter().zip(weights) {
            cluster_weight[component[*b]] += w;
        }
        let main = (0..clusters)
            .max_by(|&a, &b| {
                cluster_weight[a]
                    .total_cmp(&cluster_weight[b])
                    .then(b.cmp(&a))
            })
            .unwrap_or(0);
        let members = particles
            .iter()
            .zip(weights.iter().copied())
            .zip(&particle_bin)
            .filter(|(_, b)| component[**b] == main)
            .map(|(pw, _)| pw);
        let (mean, _) = weighted_mean(members);
        summarize_cloud(
            config,
            particles,
            weights,
            mean,
            &cluster_weight,
            main,
            clusters,
        )
    }
}

/// The estimate from the main cluster's mean, with the spread of the whole cloud deciding the status.
fn summarize_cloud(
    config: &MclConfig,
    particles: &[Particle],
    weights: &[f64],
    mean: Particle,
    cluster_weight: &[f64],
    main: usize,
    clusters: usize,
) -> MclEstimate {
    let (all_mean, resultant) = weighted_mean(particles.iter().zip(weights.iter().copied()));
    let total: f64 = weights.iter().sum();
    let (mut var_x, mut var_y) = (0.0, 0.0);
    for (p, &w) in particles.iter().zip(weights) {
        var_x += w * (p.x - all_mean.x).powi(2);
        var_y += w * (p.y - all_mean.y).powi(2);
    }
    let total = if total > 0.0 { total } else { 1.0 };
    let spread_x_m = (var_x / total).sqrt();
    let spread_y_m = (var_y / total).sqrt();
    // Circular standard deviation sqrt(-2 ln R) of the mean resultant length R.
    let spread_theta_rad = (-2.0 * resultant.clamp(1e-300, 1.0).ln()).sqrt();
    let converged = spread_x_m <= config.converged_xy_m
        && spread_y_m <= config.converged_xy_m
        && spread_theta_rad <= config.converged_theta_rad;
    MclEstimate {
        status: if converged {
            MclStatus::Localized
        } else {
            MclStatus::Converging
        },
        map_from_laser: mean.pose(),
        cluster_weight: cluster_weight.get(main).copied().unwrap_or(0.0) / total,
        clusters,
        spread_x_m,
        spread_y_m,
        spread_theta_rad,
    }
}

/// Weighted mean pose (circular mean for the heading) and the mean resultant length of the headings.
fn weighted_mean<'p>(items: impl Iterator<Item = (&'p Particle, f64)>) -> (Particle, f64) {
    let (mut w_sum, mut x, mut y, mut c, mut s) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (p, w) in items {
        w_sum += w;
        x += w * p.x;
        y += w * p.y;
        c += w * p.theta.cos();
        s += w * p.theta.sin();
    }
    if w_sum <= 0.0 {
        return (
            Particle {
                x: 0.0,
                y: 0.0,
                theta: 0.0,
            },
            0.0,
        );
    }
    let mean = Particle {
        x: x / w_sum,
        y: y / w_sum,
        theta: s.atan2(c),
    };
    (mean, (c * c + s * s).sqrt() / w_sum)
}

/// Odometry readings sorted by time, looked up at scan stamps by linear interpolation (heading along
/// the shorter arc).
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryTrack {
    records: Vec<OdometryRecord>,
}

impl OdometryTrack {
    /// Keeps the readings with a finite stamp above 0, sorted by stamp. Stamp 0 is left out because
    /// corrected CARMEN logs repeat the corrected (map-frame) pose after each scan as an ODOM line
    /// stamped 0: that is the answer, not odometry.
    pub fn new(records: impl IntoIterator<Item = OdometryRecord>) -> Self {
        let mut records: Vec<OdometryRecord> = records
            .into_iter()
            .filter(|r| r.stamp_s.is_finite() && r.stamp_s > 0.0)
            .collect();
        records.sort_by(|a, b| a.stamp_s.total_cmp(&b.stamp_s));
        Self { records }
    }

    /// Readings kept.
    pub fn len(&self) -> usize {
        self.records.len()
    }

    /// True without any reading.
    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// `odom_from_base` at `stamp_s`, interpolated between the readings around it; `None` outside
    /// the span of the readings by more than `max_gap_s` (then the nearest reading is used inside it).
    pub fn at(&self, stamp_s: f64, max_gap_s: f64) -> Option<Pose2> {
        let after = self.records.partition_point(|r| r.stamp_s < stamp_s);
        match (
            after.checked_sub(1).map(|i| &self.records[i]),
            self.records.get(after),
        ) {
            (Some(a), Some(b)) => {
                let span = b.stamp_s - a.stamp_s;
                let f = if span > 0.0 {
                    (stamp_s - a.stamp_s) / span
                } else {
                    0.0
                };
                let (pa, pb) = (&a.odom_from_base, &b.odom_from_base);
                let t = pa.translation.vector + (pb.translation.vector - pa.translation.vector) * f;
                let theta = heading(pa) + f * angle_diff(heading(pb), heading(pa));
                Some(pose2(t.x, t.y, theta))
            }
            (Some(r), None) | (None, Some(r)) => {
                ((stamp_s - r.stamp_s).abs() <= max_gap_s).then_some(r.odom_from_base)
            }
            (None, None) => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::{Cell, FREE, OCCUPIED};

    /// A 10 m x 6 m room with walls on its border and a pillar, at 0.05 m.
    fn room() -> OccupancyGrid {
        let (w, h) = (200, 120);
        let mut grid = OccupancyGrid::filled(w, h, 0.05, pose2(-1.0, -1.0, 0.0), FREE).unwrap();
        for col in 0..w {
            grid.set(Cell { col, row: 0 }, OCCUPIED);
            grid.set(Cell { col, row: h - 1 }, OCCUPIED);
        }
        for row in 0..h {
            grid.set(Cell { col: 0, row }, OCCUPIED);
            grid.set(Cell { col: w - 1, row }, OCCUPIED);
        }
        for col in 60..70 {
            for row in 30..40 {
                grid.set(Cell { col, row }, OCCUPIED);
            }
        }
        grid
    }

    #[test]
    fn low_variance_resampling_follows_the_weights() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let weights = [0.5, 0.0, 0.25, 0.25];
        let chosen = low_variance_resample(&weights, 8, &mut rng);
        assert_eq!(chosen.len(), 8);
        let count = |i| chosen.iter().filter(|&&c| c == i).count();
        assert_eq!((count(0), count(1), count(2), count(3)), (4, 0, 2, 2));
    }

    #[test]
    fn kld_bound_grows_with_the_bins() {
        assert_eq!(kld_bound(1, 0.01, 2.326), 0.0);
        // Against the chi-square 0.99 quantiles (9 and 999 degrees of freedom: 21.666 and 1105.9)
        // divided by 2 epsilon; Wilson-Hilferty is within a fraction of a percent there.
        let few = kld_bound(10, 0.01, 2.326);
        let many = kld_bound(1000, 0.01, 2.326);
        assert!((few / 1083.3 - 1.0).abs() < 0.01, "{few}");
        assert!((many / 55295.0 - 1.0).abs() < 0.01, "{many}");
    }

    #[test]
    fn clusters_pick_the_heavier_mode_not_the_mean_between() {
        let config = MclConfig::default();
        let mut particles = Vec::new();
        let mut weights = Vec::new();
        for k in 0..100 {
            let d = (k % 10) as f64 * 0.02;
            particles.push(Particle {
                x: 1.0 + d,
                y: 1.0,
                theta: 0.1,
            });
            weights.push(0.6 / 100.0);
            particles.push(Particle {
                x: 8.0 + d,
                y: 4.0,
                theta: -2.0,
            });
            weights.push(0.4 / 100.0);
        }
        let e =
            Clusterer::new(-1.0, -1.0, 11.0, 11.0, &config).estimate(&config, &particles, &weights);
        assert_eq!(e.clusters, 2);
        assert!((e.cluster_weight - 0.6).abs() < 1e-9);
        assert!((e.map_from_laser.translation.x - 1.09).abs() < 1e-9);
        assert!((heading(&e.map_from_laser) - 0.1).abs() < 1e-9);
        assert_eq!(e.status, MclStatus::Converging);
    }

    #[test]
    fn headings_across_pi_form_one_cluster() {
        let config = MclConfig::default();
        let particles: Vec<Particle> = (0..20)
            .map(|k| Particle {
                x: 2.0,
                y: 2.0,
                theta: wrap_angle(PI - 0.05 + 0.005 * k as f64),
            })
            .collect();
        let weights = vec![0.05; 20];
        let e =
            Clusterer::new(-1.0, -1.0, 11.0, 11.0, &config).estimate(&config, &particles, &weights);
        assert_eq!(e.clusters, 1);
        assert_eq!(e.status, MclStatus::Localized);
        assert!(angle_diff(heading(&e.map_from_laser), PI).abs() < 0.01);
    }

    #[test]
    fn global_initialization_lies_in_free_space_and_repeats() {
        let grid = room();
        let map = MclMap::new(&grid, &MclConfig::default()).unwrap();
        let a = Mcl::new(&map, 5);
        let b = Mcl::new(&map, 5);
        assert_eq!(a.particles(), b.particles());
        assert_eq!(a.particles().len(), 5000);
        for p in a.particles() {
            let cell = grid.world_to_cell(&Point2::new(p.x, p.y)).unwrap();
            assert_eq!(grid.state(cell), CellState::Free);
        }
        assert_eq!(a.estimate().status, MclStatus::Converging);
    }

    #[test]
    fn invalid_configurations_are_refused() {
        let grid = room();
        let bad = MclConfig {
            sigma_hit_m: 0.0,
            ..MclConfig::default()
        };
        assert_eq!(MclMap::new(&grid, &bad).unwrap_err().field, "sigma_hit_m");
        let bad = MclConfig {
            particles: 0,
            ..MclConfig::default()
        };
        assert_eq!(MclMap::new(&grid, &bad).unwrap_err().field, "particles");
        let unknown = OccupancyGrid::filled(10, 10, 0.05, Pose2::identity(), -1).unwrap();
        assert_eq!(
            MclMap::new(&unknown, &MclConfig::default())
                .unwrap_err()
                .field,
            "map"
        );
    }

    #[test]
    fn odometry_track_interpolates_and_drops_stamp_zero() {
        let r = |stamp_s, x, theta| OdometryRecord {
            stamp_s,
            odom_from_base: pose2(x, 0.0, theta),
        };
        let track = OdometryTrack::new([r(2.0, 2.0, -3.0), r(0.0, 99.0, 0.0), r(1.0, 1.0, 3.0)]);
        assert_eq!(track.len(), 2);
        let mid = track.at(1.5, 0.1).unwrap();
        assert!((mid.translation.x - 1.5).abs() < 1e-12);
        // 3.0 -> -3.0 the short way round, across pi.
        assert!(angle_diff(heading(&mid), PI).abs() < 1e-9);
        assert!(track.at(2.05, 0.1).is_some());
        assert!(track.at(3.0, 0.1).is_none());
    }
}
