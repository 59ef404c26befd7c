//! One 2D laser scan with the fields of ROS `sensor_msgs/msg/LaserScan`.
//!
//! Beam `i` points at `angle_min + i * angle_increment` [rad] in the laser frame (x forward, y left,
//! counter-clockwise). A beam is *invalid* when its range is NaN, infinite, below `range_min` or above
//! `range_max`: such beams carry no hit and are skipped, never treated as errors (REP 117).

use nalgebra::Point2;

/// A laser scan in its own (laser) frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    /// Acquisition time [s] (since the epoch for bags; as logged for CARMEN).
    pub stamp_s: f64,
    /// Angle of the first beam [rad].
    pub angle_min_rad: f64,
    /// Angle between consecutive beams [rad]; negative for clockwise scans.
    pub angle_increment_rad: f64,
    /// Smallest valid range [m].
    pub range_min_m: f64,
    /// Largest valid range [m].
    pub range_max_m: f64,
    /// Measured ranges [m], one per beam.
    pub ranges_m: Vec<f32>,
}

impl Scan {
    /// Number of beams, valid or not.
    pub fn len(&self) -> usize {
        self.ranges_m.len()
    }

    /// True when the scan has no beams at all.
    pub fn is_empty(&self) -> bool {
        self.ranges_m.is_empty()
    }

    /// Angle of beam `i` [rad].
    pub fn beam_angle(&self, i: usize) -> f64 {
        self.angle_min_rad + i as f64 * self.angle_increment_rad
    }

    /// Angle of the last beam [rad] (ROS `angle_max`).
    pub fn angle_max_rad(&self) -> f64 {
        self.beam_angle(self.len().saturating_sub(1))
    }

    /// Whether range `r` [m] is a valid hit for this scan's limits.
    pub fn is_valid_range(&self, r: f32) -> bool {
        let r = r as f64;
        r.is_finite() && r >= self.range_min_m && r <= self.range_max_m
    }

    /// The range of beam `i` when it is a valid hit.
    pub fn valid_range(&self, i: usize) -> Option<f64> {
        let r = *self.ranges_m.get(i)?;
        self.is_valid_range(r).then_some(r as f64)
    }

    /// How many beams are valid hits.
    pub fn valid_count(&self) -> usize {
        self.ranges_m
            .iter()
            .filter(|&&r| self.is_valid_range(r))
            .count()
    }

    /// Endpoints of the valid beams in the laser frame [m], in beam order, with their beam indices.
    pub fn endpoints(&self) -> Vec<(usize, Point2<f64>)> {
        (0..self.len())
            .filter_map(|i| {
                let r = self.valid_range(i)?;
                let a = self.beam_angle(i);
                Some((i, Point2::new(r * a.cos(), r * a.sin())))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(ranges: Vec<f32>) -> Scan {
        Scan {
            stamp_s: 0.0,
            angle_min_rad: -std::f64::consts::FRAC_PI_2,
            angle_increment_rad: std::f64::consts::PI / 179.0,
            range_min_m: 0.1,
            range_max_m: 80.0,
            ranges_m: ranges,
        }
    }

    #[test]
    fn invalid_beams_are_nan_inf_and_out_of_limits() {
        let s = scan(vec![
            1.0,
            f32::NAN,
            f32::INFINITY,
            0.05,
            81.83,
            80.0,
            -1.0,
            0.1,
        ]);
        let valid: Vec<bool> = s.ranges_m.iter().map(|&r| s.is_valid_range(r)).collect();
        assert_eq!(
            valid,
            vec![true, false, false, false, false, true, false, true]
        );
        assert_eq!(s.valid_count(), 3);
        assert_eq!(s.endpoints().len(), 3);
    }

    #[test]
    fn beam_angles_follow_angle_min_and_increment() {
        let s = scan(vec![2.0; 180]);
        assert!((s.beam_angle(0) + std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((s.angle_max_rad() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let (_, first) = s.endpoints()[0];
        assert!(first.x.abs() < 1e-9 && (first.y + 2.0).abs() < 1e-9);
    }
}
