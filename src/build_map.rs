//! Occupancy-grid mapping with known poses: every beam of every scan is ray-cast into a log-odds grid
//! (Probabilistic Robotics, Table 9.1 "occupancy_grid_mapping" with the inverse sensor model of
//! Table 9.2 reduced to its two cases: cells a beam passes through get evidence of free space, the
//! cell holding its endpoint gets evidence of occupancy). No-return beams clear free space up to a
//! limit and mark nothing.

use crate::error::{ConfigError, MapError};
use crate::geometry::pose2;
use crate::geometry::Pose2;
use crate::map::{OccupancyGrid, FREE, MAX_CELLS, OCCUPIED, UNKNOWN};
use crate::scan::Scan;
use nalgebra::Point2;
use serde::{Deserialize, Serialize};

/// How a map is built from posed scans.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BuildMapConfig {
    /// Cell side [m].
    pub resolution_m: f64,
    /// Log-odds added to a beam's endpoint cell (ln(0.7/0.3)).
    pub log_odds_hit: f32,
    /// Log-odds added to each cell a beam passes through (ln(0.4/0.6)).
    pub log_odds_miss: f32,
    /// Log-odds are clamped to +-this, so a cell can change its mind after many contrary beams.
    pub log_odds_clamp: f32,
    /// A cell is occupied when its log-odds reach this [nats].
    pub occupied_log_odds: f32,
    /// A cell is free when its log-odds fall to this or below [nats].
    pub free_log_odds: f32,
    /// Beams with no return clear free space up to this distance [m] (Cartographer's
    /// `missing_data_ray_length`); 0 disables.
    pub no_return_clear_m: f64,
    /// Hits farther than this are ignored [m]: long grazing rays smear walls.
    pub max_range_m: f64,
    /// Unknown border kept around the data [m].
    pub padding_m: f64,
}

impl Default for BuildMapConfig {
    fn default() -> Self {
        Self {
            resolution_m: 0.05,
            log_odds_hit: 0.847,
            log_odds_miss: -0.405,
            log_odds_clamp: 6.0,
            occupied_log_odds: 0.4,
            free_log_odds: -0.4,
            no_return_clear_m: 5.0,
            max_range_m: 40.0,
            padding_m: 1.0,
        }
    }
}

impl BuildMapConfig {
    /// Checks every field once.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = |field: &'static str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ConfigError {
                    field,
                    message: format!("must be a positive number, got {v}"),
                })
            }
        };
        positive("resolution_m", self.resolution_m)?;
        positive("max_range_m", self.max_range_m)?;
        positive("log_odds_hit", self.log_odds_hit as f64)?;
        positive("log_odds_clamp", self.log_odds_clamp as f64)?;
        positive("occupied_log_odds", self.occupied_log_odds as f64)?;
        positive("free_log_odds (negated)", -self.free_log_odds as f64)?;
        positive("log_odds_miss (negated)", -self.log_odds_miss as f64)?;
        if !(self.no_return_clear_m.is_finite() && self.no_return_clear_m >= 0.0) {
            return Err(ConfigError {
                field: "no_return_clear_m",
                message: format!("must be 0 or more, got {}", self.no_return_clear_m),
            });
        }
        if !(self.padding_m.is_finite() && self.padding_m >= 0.0) {
            return Err(ConfigError {
                field: "padding_m",
                message: format!("must be 0 or more, got {}", self.padding_m),
            });
        }
        Ok(())
    }
}

/// Why map building failed.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum BuildMapError {
    /// A configuration value is out of range.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The data cannot make a grid.
    #[error(transparent)]
    Map(#[from] MapError),
}

/// One beam of a posed scan in the map frame: where the laser was and where the beam ended.
struct Ray {
    from: Point2<f64>,
    to: Point2<f64>,
    hit: bool,
}

fn rays<'a>(
    map_from_laser: &'a Pose2,
    scan: &'a Scan,
    config: &'a BuildMapConfig,
) -> impl Iterator<Item = Ray> + 'a {
    let from = Point2::from(map_from_laser.translation.vector);
    (0..scan.len()).filter_map(move |i| {
        let r = scan.ranges_m[i] as f64;
        let (length, hit) = match scan.valid_range(i) {
            Some(r) if r <= config.max_range_m => (r, true),
            Some(_) => return None,
            // An invalid beam above range_max (or inf) is a no-return: clear, mark nothing.
            None if (r > scan.range_max_m || r == f64::INFINITY)
                && config.no_return_clear_m > 0.0 =>
            {
                (config.no_return_clear_m, false)
            }
            None => return None,
        };
        let a = scan.beam_angle(i);
        let to = map_from_laser * Point2::new(length * a.cos(), length * a.sin());
        Some(Ray { from, to, hit })
    })
}

/// Builds an occupancy grid from scans with known laser poses `map_from_laser`. The grid is axis
/// aligned, covers every laser position and hit with `padding_m` to spare, and holds 0 (free),
/// 100 (occupied) or -1 (never observed, or evidence that cancels out).
pub fn build_map<'a, I>(
    posed_scans: I,
    config: &BuildMapConfig,
) -> Result<OccupancyGrid, BuildMapError>
where
    I: IntoIterator<Item = (&'a Pose2, &'a Scan)>,
    I::IntoIter: Clone,
{
    config.validate()?;
    let posed_scans = posed_scans.into_iter();
    let (mut min, mut max) = (
        Point2::new(f64::INFINITY, f64::INFINITY),
        Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY),
    );
    let mut any = false;
    for (pose, scan) in posed_scans.clone() {
        for ray in rays(pose, scan, config) {
            for p in [ray.from, ray.to] {
                if p.x.is_finite() && p.y.is_finite() {
                    min = min.inf(&p);
                    max = max.sup(&p);
                    any = true;
                }
            }
        }
    }
    if !any {
        return Err(MapError::NoData("no scan has a valid beam".into()).into());
    }
    let res = config.resolution_m;
    let origin_x = ((min.x - config.padding_m) / res).floor() * res;
    let origin_y = ((min.y - config.padding_m) / res).floor() * res;
    let width_f = ((max.x + config.padding_m - origin_x) / res).ceil() + 1.0;
    let height_f = ((max.y + config.padding_m - origin_y) / res).ceil() + 1.0;
    if width_f * height_f > MAX_CELLS as f64 {
        return Err(MapError::TooLarge {
            width: width_f as usize,
            height: height_f as usize,
            limit: MAX_CELLS,
        }
        .into());
    }
    let (width, height) = (width_f as usize, height_f as usize);
    let mut grid =
        OccupancyGrid::filled(width, height, res, pose2(origin_x, origin_y, 0.0), UNKNOWN)?;
    let mut log_odds = vec![0.0f32; width * height];
    let mut observed = vec![false; width * height];
    let to_cell = |p: &Point2<f64>| -> (i64, i64) {
        (
            ((p.x - origin_x) / res).floor() as i64,
            ((p.y - origin_y) / res).floor() as i64,
        )
    };
    let clamp = config.log_odds_clamp;
    for (pose, scan) in posed_scans {
        for ray in rays(pose, scan, config) {
            let start = to_cell(&ray.from);
            let end = to_cell(&ray.to);
            let mut update = |(c, r): (i64, i64), delta: f32| {
                if c >= 0 && r >= 0 && (c as usize) < width && (r as usize) < height {
                    let i = r as usize * width + c as usize;
                    log_odds[i] = (log_odds[i] + delta).clamp(-clamp, clamp);
                    observed[i] = true;
                }
            };
            // Every cell before the endpoint is seen through; the endpoint cell is the hit.
            for cell in bresenham(start, end).take_while(|&c| c != end) {
                update(cell, config.log_odds_miss);
            }
            if ray.hit {
                update(end, config.log_odds_hit);
            } else {
                update(end, config.log_odds_miss);
            }
        }
    }
    for i in 0..width * height {
        let value = if !observed[i] {
            UNKNOWN
        } else if log_odds[i] >= config.occupied_log_odds {
            OCCUPIED
        } else if log_odds[i] <= config.free_log_odds {
            FREE
        } else {
            UNKNOWN
        };
        grid.set(grid.cell_at(i), value);
    }
    Ok(grid)
}

/// The cells of Bresenham's line from `a` to `b`, both included.
fn bresenham(a: (i64, i64), b: (i64, i64)) -> impl Iterator<Item = (i64, i64)> {
    let dx = (b.0 - a.0).abs();
    let dy = -(b.1 - a.1).abs();
    let sx = if a.0 < b.0 { 1 } else { -1 };
    let sy = if a.1 < b.1 { 1 } else { -1 };
    let mut err = dx + dy;
    let mut current = Some(a);
    std::iter::from_fn(move || {
        let here = current?;
        if here == b {
            current = None;
        } else {
            let mut next = here;
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                next.0 += sx;
            }
            if e2 <= dx {
                err += dx;
                next.1 += sy;
            }
            current = Some(next);
        }
        Some(here)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::{Cell, CellState};

    #[test]
    fn bresenham_covers_both_ends_without_gaps() {
        let cells: Vec<_> = bresenham((0, 0), (5, -3)).collect();
        assert_eq!(cells.first(), Some(&(0, 0)));
        assert_eq!(cells.last(), Some(&(5, -3)));
        for w in cells.windows(2) {
            assert!((w[1].0 - w[0].0).abs() <= 1 && (w[1].1 - w[0].1).abs() <= 1);
        }
        assert_eq!(bresenham((2, 2), (2, 2)).count(), 1);
    }

    /// A laser at the centre of a 4 m square room, looking all around.
    fn room_scan() -> Scan {
        // 0.25 degree beams: a single scan then leaves no unobserved holes inside the room.
        let n = 1440;
        let ranges = (0..n)
            .map(|i| {
                let a = -std::f64::consts::PI + i as f64 * 2.0 * std::f64::consts::PI / n as f64;
                // distance to the walls x = +-2, y = +-2
                let tx = if a.cos().abs() > 1e-9 {
                    2.0 / a.cos().abs()
                } else {
                    f64::INFINITY
                };
                let ty = if a.sin().abs() > 1e-9 {
                    2.0 / a.sin().abs()
                } else {
                    f64::INFINITY
                };
                tx.min(ty) as f32
            })
            .collect();
        Scan {
            stamp_s: 0.0,
            angle_min_rad: -std::f64::consts::PI,
            angle_increment_rad: 2.0 * std::f64::consts::PI / n as f64,
            range_min_m: 0.1,
            range_max_m: 30.0,
            ranges_m: ranges,
        }
    }

    #[test]
    fn room_walls_are_occupied_and_inside_is_free() {
        let scan = room_scan();
        let pose = pose2(10.0, -3.0, 0.4);
        // Rotate the scan start so that the room stays axis aligned in the map frame.
        let mut turned = scan.clone();
        turned.angle_min_rad -= 0.4;
        let grid = build_map([(&pose, &turned)], &BuildMapConfig::default()).unwrap();
        let at = |x: f64, y: f64| grid.state(grid.world_to_cell(&Point2::new(x, y)).unwrap());
        assert_eq!(at(10.0, -3.0), CellState::Free);
        assert_eq!(at(11.5, -2.0), CellState::Free);
        assert_eq!(at(12.0 + 0.01, -3.3), CellState::Occupied);
        assert_eq!(at(10.7, -5.0 + 0.01), CellState::Occupied);
        // Beyond the walls nothing was seen.
        assert_eq!(at(12.6, -3.0), CellState::Unknown);
        let corner = grid.world_to_cell(&Point2::new(7.0, -6.0)).unwrap();
        assert!(corner.col < 40 && corner.row < 40, "{corner:?}");
        assert_eq!(grid.value(Cell { col: 0, row: 0 }), Some(UNKNOWN));
    }

    #[test]
    fn no_return_beams_clear_but_never_mark() {
        let mut scan = room_scan();
        for r in &mut scan.ranges_m {
            *r = 81.83;
        }
        scan.range_max_m = 80.0;
        let pose = Pose2::identity();
        let grid = build_map([(&pose, &scan)], &BuildMapConfig::default()).unwrap();
        let (free, occupied, _) = grid.state_counts();
        assert_eq!(occupied, 0);
        assert!(free > 1000);
        let empty = Scan {
            ranges_m: vec![f32::NAN; 10],
            ..scan
        };
        assert!(matches!(
            build_map([(&pose, &empty)], &BuildMapConfig::default()),
            Err(BuildMapError::Map(MapError::NoData(_)))
        ));
    }
}
