//! Simulated queries on a map that has no recorded scans (a map_server map of your own building):
//! laser scans ray-cast from random free poses, with their true poses as the references.
//!
//! The scans are cleaner than real ones: the map's walls and nothing else, no people, no furniture
//! moved since the map was made, Gaussian range noise only. Their accuracy figures are therefore an
//! upper bound of what real scans would give; their times are what the map's size and clutter cost.
//! The rays are marched through the grid's cell states in steps of a quarter cell (the index's own
//! virtual scans are sphere-traced through the distance field instead), so the queries are not
//! made by the code that made the map keypoints.

use super::cases::EvalCase;
use super::{localizable, Reference};
use crate::geometry::Pose2;
use crate::io::ScanRecord;
use crate::map::{CellState, OccupancyGrid};
use crate::scan::Scan;
use nalgebra::{Point2, Translation2, UnitComplex, Vector2};
use rand::{Rng, SeedableRng};
use std::f64::consts::PI;

/// How the simulated queries are made.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimulationConfig {
    /// How many query scans.
    pub queries: usize,
    /// Beams per scan, evenly spread over the field of view, first and last beam at its edges.
    pub beams: usize,
    /// Field of view [rad], centred on the laser's heading.
    pub field_of_view_rad: f64,
    /// Longest range [m]; a beam that hits nothing closer, or leaves the map, is a no-return (+inf).
    pub range_max_m: f64,
    /// Standard deviation of the Gaussian range noise [m].
    pub range_noise_m: f64,
    /// Smallest distance of a laser pose from the nearest occupied cell [m].
    pub clearance_m: f64,
    /// Seed of the pose and noise draws: the same seed gives the same queries.
    pub seed: u64,
}

impl Default for SimulationConfig {
    /// A 180-degree laser of 181 beams and 30 m, like the SICK LMS of the shared logs, with 1 cm of
    /// noise, 0.4 m from any wall.
    fn default() -> Self {
        Self {
            queries: 100,
            beams: 181,
            field_of_view_rad: PI,
            range_max_m: 30.0,
            range_noise_m: 0.01,
            clearance_m: 0.4,
            seed: 1,
        }
    }
}

/// Why simulated queries could not be made.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SimulationError {
    /// A setting out of range.
    #[error("simulation setting {field}: {message}")]
    Config {
        /// The setting.
        field: &'static str,
        /// What is wrong with it.
        message: &'static str,
    },
    /// The map has no free cell far enough from its walls for a laser pose.
    #[error("the map has no free cell at least {clearance_m} m from an occupied one to simulate scans from")]
    NoFreeSpace {
        /// The clearance asked for [m].
        clearance_m: f64,
    },
}

impl SimulationConfig {
    fn validate(&self) -> Result<(), SimulationError> {
        let err = |field, message| Err(SimulationError::Config { field, message });
        if self.queries == 0 {
            return err("queries", "must be at least 1");
        }
        if !(2..=100_000).contains(&self.beams) {
            return err("beams", "must be in 2..=100000");
        }
        if !(self.field_of_view_rad > 0.0 && self.field_of_view_rad <= 2.0 * PI) {
            return err("field of view", "must be in (0, 360] degrees");
        }
        if !(self.range_max_m.is_finite() && self.range_max_m > 0.0 && self.range_max_m <= 1000.0) {
            return err("range", "must be in (0, 1000] metres");
        }
        if !(self.range_noise_m.is_finite() && self.range_noise_m >= 0.0) {
            return err("noise", "must be a finite number of metres >= 0");
        }
        if !(self.clearance_m.is_finite() && self.clearance_m >= 0.0) {
            return err("clearance", "must be a finite number of metres >= 0");
        }
        Ok(())
    }
}

/// A case named `name` on `grid`: `config.queries` scans from poses drawn uniformly over the free
/// cells with the clearance (a uniform position within the cell, a uniform heading), each with its
/// true pose as the reference and EVAL.md's localizable rule applied to it as to a real scan.
pub fn case_from_simulation(
    name: &str,
    grid: OccupancyGrid,
    config: &SimulationConfig,
) -> Result<EvalCase, SimulationError> {
    config.validate()?;
    let field = grid.distance_field();
    let res = grid.resolution_m();
    let origins: Vec<usize> = (0..grid.width() * grid.height())
        .filter(|&i| {
            let cell = grid.cell_at(i);
            grid.state(cell) == CellState::Free
                && field
                    .at_cell(cell)
                    .is_some_and(|d| d as f64 >= config.clearance_m)
        })
        .collect();
    if origins.is_empty() {
        return Err(SimulationError::NoFreeSpace {
            clearance_m: config.clearance_m,
        });
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(config.seed);
    let increment = config.field_of_view_rad / (config.beams - 1) as f64;
    let mut queries = Vec::with_capacity(config.queries);
    let mut references = Vec::with_capacity(config.queries);
    for index in 0..config.queries {
        let centre = grid.cell_center(grid.cell_at(origins[rng.random_range(0..origins.len())]));
        let jitter = Vector2::new(
            rng.random_range(-0.5..0.5) * res,
            rng.random_range(-0.5..0.5) * res,
        );
        let pose = Pose2::from_parts(
            Translation2::from(centre.coords + jitter),
            UnitComplex::new(rng.random_range(-PI..PI)),
        );
        let ranges_m = (0..config.beams)
            .map(|i| {
                let beam = pose.rotation
                    * UnitComplex::new(-config.field_of_view_rad / 2.0 + i as f64 * increment);
                match cast(
                    &grid,
                    &Point2::from(pose.translation.vector),
                    &(beam * Vector2::x()),
                    config.range_max_m,
                ) {
                    Some(hit) => {
                        let noisy = hit + config.range_noise_m * standard_normal(&mut rng);
                        noisy.max(0.0) as f32
                    }
                    None => f32::INFINITY,
                }
            })
            .collect();
        let scan = Scan {
            stamp_s: index as f64,
            angle_min_rad: -config.field_of_view_rad / 2.0,
            angle_increment_rad: increment,
            range_min_m: 0.0,
            range_max_m: config.range_max_m,
            ranges_m,
        };
        references.push(Some(Reference {
            index,
            map_from_laser: pose,
            localizable: localizable(&scan, &pose, &field).0,
        }));
        queries.push(ScanRecord {
            index,
            scan,
            logged_pose: None,
            odom_pose: None,
        });
    }
    let note = format!(
        "{} simulated scans (seed {}): {} beams over {:.0} degrees, {} m range, {} m Gaussian range noise, \
         from free poses at least {} m from a wall, rays marched through the map's cells (unknown cells pass); \
         no clutter the map lacks, so the accuracy is an upper bound",
        config.queries,
        config.seed,
        config.beams,
        config.field_of_view_rad.to_degrees(),
        config.range_max_m,
        config.range_noise_m,
        config.clearance_m
    );
    Ok(EvalCase {
        name: name.to_string(),
        grid,
        queries,
        references,
        notes: vec![note],
    })
}

/// The distance from `origin` along the unit `direction` to the first occupied cell, marched in
/// quarter cells; `None` when the ray leaves the grid or passes `range_max_m` first.
fn cast(
    grid: &OccupancyGrid,
    origin: &Point2<f64>,
    direction: &Vector2<f64>,
    range_max_m: f64,
) -> Option<f64> {
    let step = grid.resolution_m() / 4.0;
    let mut t = 0.0;
    while t <= range_max_m {
        let cell = grid.world_to_cell(&(origin + direction * t))?;
        if grid.state(cell) == CellState::Occupied {
            return Some(t);
        }
        t += step;
    }
    None
}

/// A standard normal draw (Box-Muller).
fn standard_normal(rng: &mut impl Rng) -> f64 {
    let u: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
    let v: f64 = rng.random();
    (-2.0 * u.ln()).sqrt() * (2.0 * PI * v).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::{Cell, FREE, OCCUPIED};

    /// A 10 x 6 m room of 0.05 m cells: free inside, one cell of wall around, and a pillar.
    fn room() -> OccupancyGrid {
        let (w, h) = (200, 120);
        let mut grid = OccupancyGrid::filled(w, h, 0.05, Pose2::identity(), FREE).unwrap();
        for col in 0..w {
            for row in 0..h {
                let wall = col == 0 || row == 0 || col == w - 1 || row == h - 1;
                let pillar = (60..70).contains(&col) && (50..60).contains(&row);
                if wall || pillar {
                    grid.set(Cell { col, row }, OCCUPIED);
                }
            }
        }
        grid
    }

    #[test]
    fn simulated_endpoints_lie_on_the_walls_at_the_reference_pose() {
        let grid = room();
        let config = SimulationConfig {
            queries: 20,
            range_noise_m: 0.0,
            ..Default::default()
        };
        let case = case_from_simulation("room", grid.clone(), &config).unwrap();
        assert_eq!(case.queries.len(), 20);
        let field = grid.distance_field();
        for (q, r) in case.queries.iter().zip(&case.references) {
            let r = r.as_ref().unwrap();
            assert!(
                field
                    .at_point(&Point2::from(r.map_from_laser.translation.vector))
                    .unwrap() as f64
                    >= 0.4 - 0.05
            );
            // A closed room: every beam returns, within a cell of a wall (marched in quarter cells).
            assert_eq!(q.scan.valid_count(), config.beams);
            for (_, p) in q.scan.endpoints() {
                let d = field.at_point(&(r.map_from_laser * p)).unwrap();
                assert!(d <= 0.05 + 1e-6, "endpoint {d} m from the nearest wall");
            }
            assert!(r.localizable);
            assert!(q.logged_pose.is_none() && q.odom_pose.is_none());
        }
    }

    #[test]
    fn the_seed_fixes_the_queries_and_another_seed_moves_them() {
        let config = SimulationConfig {
            queries: 5,
            ..Default::default()
        };
        let a = case_from_simulation("room", room(), &config).unwrap();
        let b = case_from_simulation("room", room(), &config).unwrap();
        let c =
            case_from_simulation("room", room(), &SimulationConfig { seed: 2, ..config }).unwrap();
        let poses = |case: &EvalCase| -> Vec<Pose2> {
            case.references
                .iter()
                .map(|r| r.as_ref().unwrap().map_from_laser)
                .collect()
        };
        assert_eq!(poses(&a), poses(&b));
        assert_eq!(a.queries[0].scan.ranges_m, b.queries[0].scan.ranges_m);
        assert_ne!(poses(&a), poses(&c));
    }

    #[test]
    fn rays_leaving_the_map_or_the_range_are_no_returns() {
        // No walls at all: every beam leaves the grid.
        let grid = OccupancyGrid::filled(100, 100, 0.05, Pose2::identity(), FREE).unwrap();
        let config = SimulationConfig {
            queries: 3,
            clearance_m: 0.0,
            ..Default::default()
        };
        let case = case_from_simulation("open", grid, &config).unwrap();
        for (q, r) in case.queries.iter().zip(&case.references) {
            assert_eq!(q.scan.valid_count(), 0);
            assert!(q.scan.ranges_m.iter().all(|r| *r == f32::INFINITY));
            assert!(!r.as_ref().unwrap().localizable);
        }
        // A wall 8 m away with a 5 m range: no return either.
        let short = SimulationConfig {
            range_max_m: 5.0,
            ..Default::default()
        };
        let hit = cast(
            &room(),
            &Point2::new(1.0, 4.0),
            &Vector2::x(),
            short.range_max_m,
        );
        assert_eq!(hit, None);
        let far = cast(&room(), &Point2::new(1.0, 4.0), &Vector2::x(), 30.0).unwrap();
        assert!((far - 8.95).abs() <= 0.0125 + 1e-9, "{far}");
    }

    #[test]
    fn bad_settings_and_maps_without_room_are_errors() {
        let bad = [
            SimulationConfig {
                queries: 0,
                ..Default::default()
            },
            SimulationConfig {
                beams: 1,
                ..Default::default()
            },
            SimulationConfig {
                field_of_view_rad: 0.0,
                ..Default::default()
            },
            SimulationConfig {
                range_max_m: f64::NAN,
                ..Default::default()
            },
            SimulationConfig {
                range_noise_m: -0.1,
                ..Default::default()
            },
            SimulationConfig {
                clearance_m: f64::INFINITY,
                ..Default::default()
            },
        ];
        for config in bad {
            assert!(
                matches!(
                    case_from_simulation("room", room(), &config),
                    Err(SimulationError::Config { .. })
                ),
                "{config:?}"
            );
        }
        let tight = SimulationConfig {
            clearance_m: 5.0,
            ..Default::default()
        };
        assert_eq!(
            case_from_simulation("room", room(), &tight).unwrap_err(),
            SimulationError::NoFreeSpace { clearance_m: 5.0 }
        );
    }
}
