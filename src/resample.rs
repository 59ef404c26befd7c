//! Stage 1 of the CIF fast path: scan -> polylines of uniformly spaced points, broken at gaps.
//!
//! Paper, Sec. 3.1 and Fig. 2 ("rearranging scan data"): the valid endpoints are chained in beam order, the
//! chain is broken where neighbouring endpoints are more than `delta_p_max` (0.5 m) apart, and each piece is
//! re-sampled so that consecutive points are `delta_p` (0.1 m) apart. Two changes from the paper:
//!
//! - **Range-adaptive breaks** (Borges & Aldon, the paper's ref. 11): the break distance between endpoints at
//!   ranges `r_a`, `r_b` whose beams are `dphi` apart is `max(min_break_m, r * sin(dphi) / sin(lambda - dphi))`,
//!   `r = min(r_a, r_b)`, capped at `max_break_m`. This is the largest gap a wall seen at grazing angle `lambda`
//!   can leave; the fixed 0.5 m of the paper cuts far walls at grazing angles into pieces (team measurement).
//! - **Chord re-sampling**: each new point is the first point of the raw chain at *straight-line* distance
//!   `spacing_m` from the previous one (a circle-polyline intersection), not at arc length `spacing_m`. Range
//!   noise makes the raw chain zig-zag, and arc length would then shrink the real spacing by tens of percent
//!   at short range; with chords the spacing is exact, which is what the index-based neighbourhoods of the
//!   later stages assume.
//!
//! Polylines always run **counter-clockwise** around the sensor (beam order reversed for clockwise scans), so
//! "before" and "after" a point mean the same thing for every scanner and for ray-cast virtual scans. A scan
//! that covers the full circle is joined across its seam; if it has no break at all it gives one closed
//! polyline.

use crate::error::ConfigError;
use crate::scan::Scan;
use nalgebra::Point2;
use serde::{Deserialize, Serialize};
use std::f64::consts::{FRAC_PI_2, PI};

/// Settings of the re-sampling stage.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ResampleConfig {
    /// Distance between consecutive output points [m] (paper's `delta_p`). Default 0.1.
    pub spacing_m: f64,
    /// Smallest break distance [m] (paper's fixed `delta_p_max`). Default 0.5.
    pub min_break_m: f64,
    /// Largest break distance [m]: caps the adaptive rule at long range. Default 10.0 (inert below about
    /// 40 m for 1 degree beams).
    pub max_break_m: f64,
    /// Grazing angle `lambda` of the adaptive break rule [rad]; 0 turns the rule off (fixed
    /// `min_break_m`, as in the paper). Default 5 degrees.
    pub grazing_angle_rad: f64,
    /// Polylines with fewer output points are dropped (clutter, chair legs). Default 5.
    pub min_points: usize,
}

impl Default for ResampleConfig {
    fn default() -> Self {
        Self {
            spacing_m: 0.1,
            min_break_m: 0.5,
            max_break_m: 10.0,
            grazing_angle_rad: 5f64.to_radians(),
            min_points: 5,
        }
    }
}

impl ResampleConfig {
    /// Checks every field; [`Resampler::new`] calls this.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let err = |field, message: &str| {
            Err(ConfigError {
                field,
                message: message.to_string(),
            })
        };
        if !(self.spacing_m.is_finite() && self.spacing_m >= 1e-3) {
            return err("spacing_m", "must be a finite number of metres >= 0.001");
        }
        if !(self.min_break_m.is_finite() && self.min_break_m > 0.0) {
            return err("min_break_m", "must be a positive finite number of metres");
        }
        if !(self.max_break_m.is_finite()
            && self.max_break_m >= self.min_break_m
            && self.max_break_m <= 1000.0)
        {
            return err("max_break_m", "must be finite, >= min_break_m and <= 1000");
        }
        if !(self.grazing_angle_rad.is_finite()
            && self.grazing_angle_rad >= 0.0
            && self.grazing_angle_rad < FRAC_PI_2)
        {
            return err("grazing_angle_rad", "must be in [0, pi/2)");
        }
        if self.min_points < 2 {
            return err("min_points", "must be at least 2");
        }
        Ok(())
    }
}

/// What lies beyond one end of a polyline, as the raw scan tells it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum EndKind {
    /// The end is the first or last beam of the scan: the surface may go on outside the field of view.
    ScanEdge,
    /// The next beam has no valid return (no hit, NaN, out of limits): unknown whether the surface ends.
    NoReturn,
    /// The next beam hits something nearer: the surface goes on behind an occluder (a shadow edge).
    Occluded,
    /// The next beam hits something farther: the surface really ends here (an occlusion-free end).
    Free,
    /// The polyline is closed (full-circle scan without a break): it has no end.
    Closed,
}

/// A piece of the scan re-sampled at uniform spacing, in the laser frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Polyline {
    /// The points [m], counter-clockwise around the sensor, consecutive points `spacing_m` apart.
    pub points_m: Vec<Point2<f64>>,
    /// True when the last point connects back to the first (the seam gap may be shorter than the spacing).
    pub closed: bool,
    /// What lies beyond the first point (clockwise of it).
    pub start: EndKind,
    /// What lies beyond the last point (counter-clockwise of it).
    pub end: EndKind,
    /// Beam index of the first raw endpoint of the piece.
    pub first_beam: usize,
    /// Beam index of the last raw endpoint of the piece.
    pub last_beam: usize,
}

impl Polyline {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.points_m.len()
    }

    /// True when the polyline has no points.
    pub fn is_empty(&self) -> bool {
        self.points_m.is_empty()
    }

    /// Point `i` counted from point `base` (negative = clockwise), wrapping on closed polylines; `None`
    /// outside an open polyline.
    pub fn offset(&self, base: usize, i: isize) -> Option<Point2<f64>> {
        let n = self.points_m.len() as isize;
        let j = base as isize + i;
        if self.closed && n > 0 {
            Some(self.points_m[j.rem_euclid(n) as usize])
        } else if (0..n).contains(&j) {
            Some(self.points_m[j as usize])
        } else {
            None
        }
    }
}

/// The re-sampling stage: build once from a validated config, run on any number of scans.
#[derive(Debug, Clone)]
pub struct Resampler {
    config: ResampleConfig,
}

/// One valid raw endpoint in counter-clockwise order.
#[derive(Debug, Clone, Copy)]
struct Raw {
    /// Position in counter-clockwise order (0 = most clockwise beam).
    ccw: usize,
    beam: usize,
    range_m: f64,
    point: Point2<f64>,
}

impl Resampler {
    /// Validates `config` and builds the stage.
    pub fn new(config: ResampleConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self { config })
    }

    /// The settings in use.
    pub fn config(&self) -> &ResampleConfig {
        &self.config
    }

    /// Break distance [m] between two endpoints whose nearer one is at `nearer_range_m` and whose beams are
    /// `beam_gap_rad` apart: `max(min_break, r sin(dphi) / sin(lambda - dphi))`, capped at `max_break_m`.
    /// When `dphi >= lambda` (beams missing in between) the adaptive term does not apply: `min_break_m`.
    pub fn break_distance_m(&self, nearer_range_m: f64, beam_gap_rad: f64) -> f64 {
        let c = &self.config;
        let lambda = c.grazing_angle_rad;
        let dphi = beam_gap_rad.abs();
        if lambda <= dphi || !nearer_range_m.is_finite() || !dphi.is_finite() {
            return c.min_break_m;
        }
        let adaptive = nearer_range_m * dphi.sin() / (lambda - dphi).sin();
        adaptive.clamp(c.min_break_m, c.max_break_m)
    }

    /// Paper step (1): re-samples the valid endpoints of `scan` into polylines. An empty or all-invalid scan,
    /// or one with non-finite beam angles, gives no polylines.
    pub fn resample(&self, scan: &Scan) -> Vec<Polyline> {
        let n = scan.len();
        let increment = scan.angle_increment_rad;
        if n == 0 || !scan.angle_min_rad.is_finite() || !increment.is_finite() {
            return Vec::new();
        }
        // Counter-clockwise beam order.
        let beam_of = |ccw: usize| if increment < 0.0 { n - 1 - ccw } else { ccw };
        let raw: Vec<Raw> = (0..n)
            .filter_map(|ccw| {
                let beam = beam_of(ccw);
                let r = scan.valid_range(beam)?;
                let a = scan.beam_angle(beam);
                let point = Point2::new(r * a.cos(), r * a.sin());
                (point.x.is_finite() && point.y.is_finite()).then_some(Raw {
                    ccw,
                    beam,
                    range_m: r,
                    point,
                })
            })
            .collect();
        if raw.is_empty() {
            return Vec::new();
        }
        // A scan covering the whole circle has no field-of-view edge: its first and last beams are neighbours.
        let full_circle = (n as f64) * increment.abs() >= 2.0 * PI - 0.5 * increment.abs();
        let step = increment.abs();
        let joined = |a: &Raw, b: &Raw| {
            let beams_apart = if b.ccw > a.ccw {
                b.ccw - a.ccw
            } else {
                b.ccw + n - a.ccw
            };
            let limit = self.break_distance_m(a.range_m.min(b.range_m), beams_apart as f64 * step);
            (b.point - a.point).norm() <= limit
        };
        // Break flags: breaks[k] is true when raw[k] and raw[k + 1] are in different pieces.
        let m = raw.len();
        let mut breaks: Vec<bool> = raw.windows(2).map(|w| !joined(&w[0], &w[1])).collect();
        let mut order_start = 0;
        if full_circle && m > 1 {
            breaks.push(!joined(&raw[m - 1], &raw[0]));
            match breaks.iter().position(|&b| b) {
                None => {
                    let points: Vec<Point2<f64>> = raw.iter().map(|r| r.point).collect();
                    let mut out = Vec::new();
                    self.push_piece(&raw, &points, true, scan, full_circle, &mut out);
                    return out;
                }
                // Start right after a break so that no piece crosses the seam.
                Some(k) => order_start = (k + 1) % m,
            }
        } else {
            breaks.push(true);
        }
        let mut out = Vec::new();
        let mut piece: Vec<Raw> = Vec::with_capacity(m);
        let mut points: Vec<Point2<f64>> = Vec::with_capacity(m);
        for t in 0..m {
            let k = (order_start + t) % m;
            piece.push(raw[k]);
            if breaks[k] {
                points.clear();
                points.extend(piece.iter().map(|r| r.point));
                self.push_piece(&piece, &points, false, scan, full_circle, &mut out);
                piece.clear();
            }
        }
        out
    }

    /// Re-samples one piece of raw endpoints and appends it when long enough.
    fn push_piece(
        &self,
        piece: &[Raw],
        points: &[Point2<f64>],
        closed: bool,
        scan: &Scan,
        full_circle: bool,
        out: &mut Vec<Polyline>,
    ) {
        let (first, last) = (piece[0], piece[piece.len() - 1]);
        let resampled = resample_chain(points, self.config.spacing_m, closed);
        if resampled.len() < self.config.min_points {
            return;
        }
        let (start, end) = if closed {
            (EndKind::Closed, EndKind::Closed)
        } else {
            (
                end_kind(scan, &first, -1, full_circle),
                end_kind(scan, &last, 1, full_circle),
            )
        };
        out.push(Polyline {
            points_m: resampled,
            closed,
            start,
            end,
            first_beam: first.beam,
            last_beam: last.beam,
        });
    }
}

/// What the beam next to `end` (one step clockwise for `dir = -1`, counter-clockwise for `+1`) shows.
fn end_kind(scan: &Scan, end: &Raw, dir: isize, full_circle: bool) -> EndKind {
    let n = scan.len() as isize;
    let mut ccw = end.ccw as isize + dir;
    if !(0..n).contains(&ccw) {
        if !full_circle {
            return EndKind::ScanEdge;
        }
        ccw = ccw.rem_euclid(n);
    }
    let ccw = ccw as usize;
    let beam = if scan.angle_increment_rad < 0.0 {
        scan.len() - 1 - ccw
    } else {
        ccw
    };
    match scan.valid_range(beam) {
        None => EndKind::NoReturn,
        Some(r) if r < end.range_m => EndKind::Occluded,
        Some(_) => EndKind::Free,
    }
}

/// Chord re-sampling of a chain of raw points: every output point is at straight-line distance `spacing`
/// from the previous one, found as the first crossing of the chain with the circle of that radius.
fn resample_chain(raw: &[Point2<f64>], spacing: f64, closed: bool) -> Vec<Point2<f64>> {
    let mut out = Vec::new();
    let Some(&first) = raw.first() else {
        return out;
    };
    out.push(first);
    let segments = if closed { raw.len() } else { raw.len() - 1 };
    // Safety budget: bounded by the chain length, so absurd coordinates can never make this loop forever.
    let length: f64 = (0..segments)
        .map(|k| (raw[(k + 1) % raw.len()] - raw[k]).norm())
        .sum();
    let budget = (2.0 * length / spacing).min(1e7) as usize + 2 * raw.len() + 2;
    let s2 = spacing * spacing;
    let mut q = first;
    let mut a = first;
    let mut k = 0;
    while k < segments && out.len() < budget {
        let b = raw[(k + 1) % raw.len()];
        let d = b - a;
        let dd = d.norm_squared();
        if dd > 0.0 && (b - q).norm_squared() >= s2 {
            // |a + t d - q| = spacing, larger root; |a - q| <= spacing guarantees a real root in [0, 1].
            let f = a - q;
            let fd = f.dot(&d);
            let c = f.norm_squared() - s2;
            let t = ((-fd + (fd * fd - dd * c).max(0.0).sqrt()) / dd).clamp(0.0, 1.0);
            let p = a + d * t;
            if p == q {
                k += 1;
                a = b;
                continue;
            }
            out.push(p);
            q = p;
            a = p;
        } else {
            k += 1;
            a = b;
        }
    }
    // On a closed chain the walk ends back at the first point: drop a last point that nearly repeats it.
    if closed && out.len() > 2 && (out[out.len() - 1] - first).norm_squared() < 0.25 * s2 {
        out.pop();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(ranges: Vec<f32>, angle_min: f64, increment: f64) -> Scan {
        Scan {
            stamp_s: 0.0,
            angle_min_rad: angle_min,
            angle_increment_rad: increment,
            range_min_m: 0.05,
            range_max_m: 30.0,
            ranges_m: ranges,
        }
    }

    /// Ranges of a wall `y = d` seen by beams over `[a0, a0 + (n-1) inc]`.
    fn wall(d: f64, a0: f64, inc: f64, n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (d / (a0 + i as f64 * inc).sin()) as f32)
            .collect()
    }

    #[test]
    fn default_config_is_valid_and_bad_fields_are_named() {
        assert!(Resampler::new(ResampleConfig::default()).is_ok());
        let bad = ResampleConfig {
            spacing_m: f64::NAN,
            ..Default::default()
        };
        assert_eq!(Resampler::new(bad).unwrap_err().field, "spacing_m");
        let bad = ResampleConfig {
            max_break_m: 0.1,
            ..Default::default()
        };
        assert_eq!(Resampler::new(bad).unwrap_err().field, "max_break_m");
        let bad = ResampleConfig {
            min_points: 1,
            ..Default::default()
        };
        assert_eq!(Resampler::new(bad).unwrap_err().field, "min_points");
    }

    #[test]
    fn config_reads_from_json_with_defaults() {
        let c: ResampleConfig = serde_json::from_str(r#"{"spacing_m": 0.05}"#).unwrap();
        assert_eq!(c.spacing_m, 0.05);
        assert_eq!(c.min_break_m, 0.5);
        assert!(serde_json::from_str::<ResampleConfig>(r#"{"spacing": 0.05}"#).is_err());
    }

    #[test]
    fn straight_wall_gives_exact_spacing() {
        let inc = 0.5f64.to_radians();
        let s = scan(wall(2.0, 0.5, inc, 200), 0.5, inc);
        let polylines = Resampler::new(ResampleConfig::default())
            .unwrap()
            .resample(&s);
        assert_eq!(polylines.len(), 1);
        let p = &polylines[0];
        for w in p.points_m.windows(2) {
            assert!(((w[1] - w[0]).norm() - 0.1).abs() < 1e-9);
            assert!((w[0].y - 2.0).abs() < 1e-5);
        }
        assert_eq!((p.start, p.end), (EndKind::ScanEdge, EndKind::ScanEdge));
        // Counter-clockwise: x decreases along a wall in front-left.
        assert!(p.points_m[0].x > p.points_m[p.len() - 1].x);
    }

    #[test]
    fn clockwise_scan_gives_the_same_counter_clockwise_polyline() {
        let inc = 0.5f64.to_radians();
        let ccw = scan(wall(2.0, 0.5, inc, 200), 0.5, inc);
        let mut ranges = ccw.ranges_m.clone();
        ranges.reverse();
        let cw = scan(ranges, ccw.angle_max_rad(), -inc);
        let r = Resampler::new(ResampleConfig::default()).unwrap();
        let (a, b) = (r.resample(&ccw), r.resample(&cw));
        assert_eq!(a.len(), 1);
        assert_eq!(a[0].len(), b[0].len());
        for (p, q) in a[0].points_m.iter().zip(&b[0].points_m) {
            assert!((p - q).norm() < 1e-9);
        }
    }

    #[test]
    fn adaptive_break_distance_follows_the_formula() {
        let r = Resampler::new(ResampleConfig::default()).unwrap();
        let dphi = 1f64.to_radians();
        let expect = 20.0 * dphi.sin() / (4f64.to_radians()).sin();
        assert!((r.break_distance_m(20.0, dphi) - expect).abs() < 1e-12);
        assert_eq!(r.break_distance_m(1.0, dphi), 0.5);
        assert_eq!(r.break_distance_m(1e9, dphi), 10.0);
        assert_eq!(r.break_distance_m(20.0, 6f64.to_radians()), 0.5);
    }

    #[test]
    fn chord_resampling_handles_duplicates_and_corners() {
        let raw = [
            Point2::new(0.0, 0.0),
            Point2::new(0.0, 0.0),
            Point2::new(1.0, 0.0),
            Point2::new(1.0, 1.0),
        ];
        let out = resample_chain(&raw, 0.1, false);
        for w in out.windows(2) {
            assert!(((w[1] - w[0]).norm() - 0.1).abs() < 1e-9);
        }
        assert!(out.len() >= 19 && out.len() <= 21, "{}", out.len());
    }

    #[test]
    fn full_circle_without_break_is_closed() {
        let n = 360;
        let inc = 2.0 * PI / n as f64;
        let s = scan(vec![3.0; n], -PI, inc);
        let p = Resampler::new(ResampleConfig::default())
            .unwrap()
            .resample(&s);
        assert_eq!(p.len(), 1);
        assert!(p[0].closed);
        assert_eq!(p[0].start, EndKind::Closed);
        // Circumference 6 pi / 0.1 is about 188 points.
        assert!((185..=189).contains(&p[0].len()), "{}", p[0].len());
    }
}
