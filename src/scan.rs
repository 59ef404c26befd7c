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

    /// The scan with `angle_min` and `angle_increment` rounded to 16 significant bits.
    ///
    /// A LaserScan stores its angles as float32, and converters of the same log disagree in the last
    /// bit (`(pi / 179) as f32` or `pi_f32 / 179.0`: the real Intel bag and the Intel case bag differ so).
    /// The pipeline's thresholds turn such a 1e-9 rad difference into a different answer for about one
    /// scan in 150; computing beam directions from the rounded angles gives both the same input. The
    /// rounding moves the last beam of a 180-beam scan by at most 3e-5 rad (1 mm at 30 m).
    pub fn with_canonical_angles(&self) -> Scan {
        Scan {
            angle_min_rad: round_significant_bits(self.angle_min_rad, 16),
            angle_increment_rad: round_significant_bits(self.angle_increment_rad, 16),
            ..self.clone()
        }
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

/// `x` rounded to `bits` significant bits of mantissa (0, NaN and infinities unchanged).
fn round_significant_bits(x: f64, bits: i32) -> f64 {
    if x == 0.0 || !x.is_finite() {
        return x;
    }
    let exponent = x.abs().log2().floor() as i32;
    let step = 2f64.powi(exponent + 1 - bits);
    (x / step).round() * step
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
    fn canonical_angles_agree_across_float32_conventions() {
        for n in [180usize, 181, 361, 541, 1081] {
            let of = |increment: f32| Scan {
                angle_min_rad: -std::f64::consts::FRAC_PI_2 as f32 as f64,
                angle_increment_rad: increment as f64,
                ..scan(vec![1.0; n])
            };
            let rounded_f64 = of((std::f64::consts::PI / (n - 1) as f64) as f32);
            let f32_arithmetic = of(std::f32::consts::PI / (n - 1) as f32);
            let (a, b) = (
                rounded_f64.with_canonical_angles(),
                f32_arithmetic.with_canonical_angles(),
            );
            assert_eq!(a.angle_increment_rad, b.angle_increment_rad, "{n} beams");
            assert_eq!(a.angle_min_rad, b.angle_min_rad, "{n} beams");
            let last = n - 1;
            assert!((a.beam_angle(last) - rounded_f64.beam_angle(last)).abs() < 5e-5);
        }
        assert_eq!(round_significant_bits(0.0, 16), 0.0);
        assert_eq!(round_significant_bits(-0.75, 16), -0.75);
        assert!(round_significant_bits(f64::NAN, 16).is_nan());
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
