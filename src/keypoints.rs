//! Stage 2 of the CIF fast path: polylines -> keypoints.
//!
//! Paper, Sec. 3.1 and Fig. 3(a): at resampled point `p_i` the direction of the polyline is
//! `eta_i = atan2(y_{i+alpha} - y_i, x_{i+alpha} - x_i)`, and `p_i` is a keypoint where the direction turns by
//! more than `thresh`. The OCR'd formula `theta_i = eta_{i+1} - eta_i` lost its subscripts; we take the turn
//! between the incoming chord `p_{i-alpha} -> p_i` and the outgoing chord `p_i -> p_{i+alpha}`, which is what
//! "the direction at `i` from `i - alpha` and `i + alpha`" means and what makes one corner peak at one point.
//! Defaults are the team's measurements (25 degrees, `alpha` = 2) rather than the paper's 30-40 degrees.
//!
//! Additions to the paper, each switchable in [`KeypointConfig`]:
//! - **Non-maximum suppression**: the turn stays above the threshold for about `2 alpha` points around a
//!   corner; only the point of largest turn within `suppression_points` on each side is kept.
//! - **Free ends**: a polyline end whose neighbouring beam sees something *farther* ([`EndKind::Free`]) is
//!   where a surface really ends (a door jamb, a cabinet side), and so is a keypoint too. Ends at the field of
//!   view, behind an occluder or next to a no-return beam move with the viewpoint and are never keypoints.
//! - **Direction**: every keypoint carries one, `direction_rad`, the angle of the sum of the unit vectors along
//!   its arms: for a corner the bisector of `p_i -> p_{i-alpha}` and `p_i -> p_{i+alpha}` (pointing into the
//!   angle), for an end the single arm into the polyline. The paper's keypoint frame `Sigma_p` (Fig. 3(b)) is
//!   built from the neighbours of `p`; the bisector is well defined for every turn above the threshold (the
//!   tangent `p_{i-alpha} -> p_{i+alpha}` is not, at hairpins), and it is what the CIF histograms are measured
//!   against.

use crate::error::ConfigError;
use crate::geometry::{angle_diff, wrap_angle, Pose2};
use crate::resample::{EndKind, Polyline};
use nalgebra::{Point2, Vector2};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Settings of the keypoint stage.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KeypointConfig {
    /// Arm length `alpha` [points] of the turn estimate. Default 2 (team measurement; 0.2 m at 0.1 m spacing).
    /// In the sweep of `tests/cif.rs` 3 gave the same repeatability with better descriptor agreement on the
    /// Intel, ACES and Freiburg 079 logs; left at 2 until end-to-end localization decides.
    pub arm_points: usize,
    /// A point is a corner when the direction turns by more than this [rad] (paper's `thresh`).
    /// Default 25 degrees (team measurement; the paper uses 30-40).
    pub turn_threshold_rad: f64,
    /// Half-width of the non-maximum suppression window [points]. Default 4 (two arms).
    pub suppression_points: usize,
    /// Whether free polyline ends ([`EndKind::Free`]) are keypoints too. Default true: on the Intel, ACES and
    /// Freiburg 079 logs they raise the median keypoint count from 7-10 to 11-13 per scan at the same
    /// scan-to-scan repeatability (0.54 vs 0.53 on Intel); the nearest-descriptor hit rate drops a little
    /// (0.73 vs 0.79), partly because there are more candidates (sweep in `tests/cif.rs`).
    pub free_ends: bool,
}

impl Default for KeypointConfig {
    fn default() -> Self {
        Self {
            arm_points: 2,
            turn_threshold_rad: 25f64.to_radians(),
            suppression_points: 4,
            free_ends: true,
        }
    }
}

impl KeypointConfig {
    /// Checks every field; [`KeypointDetector::new`] calls this.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=1000).contains(&self.arm_points) {
            return Err(ConfigError {
                field: "arm_points",
                message: "must be in 1..=1000".into(),
            });
        }
        if !(self.turn_threshold_rad.is_finite()
            && self.turn_threshold_rad > 0.0
            && self.turn_threshold_rad < PI)
        {
            return Err(ConfigError {
                field: "turn_threshold_rad",
                message: "must be in (0, pi)".into(),
            });
        }
        if self.suppression_points > 100_000 {
            return Err(ConfigError {
                field: "suppression_points",
                message: "must be at most 100000".into(),
            });
        }
        Ok(())
    }
}

/// What made a point a keypoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum KeypointKind {
    /// The polyline turns sharply here.
    Corner,
    /// The first point of a polyline whose start is [`EndKind::Free`] (the clockwise end of a surface).
    FirstEnd,
    /// The last point of a polyline whose end is [`EndKind::Free`] (the counter-clockwise end of a surface).
    LastEnd,
}

/// A keypoint of a scan, in the frame of the polylines it came from (the laser frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Position [m]: the resampled point itself.
    pub position_m: Point2<f64>,
    /// Direction [rad]: the arm bisector of a corner, the arm of an end (see the module docs).
    pub direction_rad: f64,
    /// Signed turn of the polyline here [rad], counter-clockwise positive (polylines run counter-clockwise
    /// around the sensor, so the sign tells concave from convex corners); 0 for ends.
    pub turn_rad: f64,
    /// Corner or end.
    pub kind: KeypointKind,
    /// Index of the polyline in the slice given to [`KeypointDetector::detect`].
    pub polyline: usize,
    /// Index of the point in its polyline.
    pub index: usize,
}

impl Keypoint {
    /// The keypoint moved into frame `b` by `b_from_a` (position and direction; the rest is invariant).
    pub fn transformed(&self, b_from_a: &Pose2) -> Keypoint {
        Keypoint {
            position_m: b_from_a * self.position_m,
            direction_rad: wrap_angle(self.direction_rad + b_from_a.rotation.angle()),
            ..*self
        }
    }

    /// Unit vector along [`Keypoint::direction_rad`].
    pub fn direction(&self) -> Vector2<f64> {
        Vector2::new(self.direction_rad.cos(), self.direction_rad.sin())
    }
}

/// The keypoint stage: build once from a validated config, run on the polylines of any scan.
#[derive(Debug, Clone)]
pub struct KeypointDetector {
    config: KeypointConfig,
}

impl KeypointDetector {
    /// Validates `config` and builds the stage.
    pub fn new(config: KeypointConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self { config })
    }

    /// The settings in use.
    pub fn config(&self) -> &KeypointConfig {
        &self.config
    }

    /// Paper step (2), first half: the keypoints of all `polylines`, polyline by polyline, in point order.
    pub fn detect(&self, polylines: &[Polyline]) -> Vec<Keypoint> {
        let mut out = Vec::new();
        let mut turns = Vec::new();
        for (k, polyline) in polylines.iter().enumerate() {
            self.detect_one(k, polyline, &mut turns, &mut out);
        }
        out
    }

    /// Signed turn and direction at point `i`, or `None` where the arms are missing or degenerate.
    fn turn_at(&self, polyline: &Polyline, i: usize) -> Option<(f64, f64)> {
        let alpha = self.config.arm_points as isize;
        if polyline.closed && polyline.len() < 2 * self.config.arm_points + 1 {
            return None;
        }
        let p = polyline.points_m[i];
        let back = polyline.offset(i, -alpha)? - p;
        let forward = polyline.offset(i, alpha)? - p;
        let (nb, nf) = (back.norm(), forward.norm());
        if !(nb > 1e-12 && nf > 1e-12) {
            return None;
        }
        let (ub, uf) = (back / nb, forward / nf);
        // Turn from the incoming chord (p_{i-alpha} -> p_i, i.e. -ub) to the outgoing one (uf).
        let turn = angle_diff(uf.y.atan2(uf.x), (-ub.y).atan2(-ub.x));
        let bisector = ub + uf;
        if !(turn.is_finite() && bisector.norm_squared() > 1e-18) {
            return None;
        }
        Some((turn, bisector.y.atan2(bisector.x)))
    }

    fn detect_one(
        &self,
        k: usize,
        polyline: &Polyline,
        turns: &mut Vec<f64>,
        out: &mut Vec<Keypoint>,
    ) {
        let n = polyline.len();
        let c = &self.config;
        turns.clear();
        turns.extend((0..n).map(|i| self.turn_at(polyline, i).map_or(0.0, |(t, _)| t.abs())));
        let first_corner = out.len();
        let r = c.suppression_points as isize;
        for i in 0..n {
            let t = turns[i];
            if t <= c.turn_threshold_rad {
                continue;
            }
            // Non-maximum suppression: strictly larger than later neighbours, at least as large as earlier
            // ones, so a plateau yields exactly one keypoint (its last point) and the result is deterministic.
            let wins = (1..=r).all(|d| {
                let later = neighbour(polyline, i, d).is_none_or(|j| turns[j] < t);
                let earlier = neighbour(polyline, i, -d).is_none_or(|j| turns[j] <= t);
                later && earlier
            });
            if !wins {
                continue;
            }
            if let Some((turn, direction)) = self.turn_at(polyline, i) {
                out.push(Keypoint {
                    position_m: polyline.points_m[i],
                    direction_rad: direction,
                    turn_rad: turn,
                    kind: KeypointKind::Corner,
                    polyline: k,
                    index: i,
                });
            }
        }
        if !c.free_ends || polyline.closed || n < 2 {
            return;
        }
        let alpha = c.arm_points.min(n - 1);
        let near_corner = |index: usize| {
            out[first_corner..]
                .iter()
                .any(|kp| kp.index.abs_diff(index) <= c.suppression_points)
        };
        let mut ends = [None, None];
        if polyline.start == EndKind::Free && !near_corner(0) {
            let arm = polyline.points_m[alpha] - polyline.points_m[0];
            ends[0] = Some((0, arm, KeypointKind::FirstEnd));
        }
        if polyline.end == EndKind::Free && !near_corner(n - 1) {
            let arm = polyline.points_m[n - 1 - alpha] - polyline.points_m[n - 1];
            ends[1] = Some((n - 1, arm, KeypointKind::LastEnd));
        }
        // Keep point order within the polyline: the first end goes before the corners.
        if let Some((index, arm, kind)) = ends[0] {
            if arm.norm_squared() > 1e-18 {
                out.insert(
                    first_corner,
                    Keypoint {
                        position_m: polyline.points_m[index],
                        direction_rad: arm.y.atan2(arm.x),
                        turn_rad: 0.0,
                        kind,
                        polyline: k,
                        index,
                    },
                );
            }
        }
        if let Some((index, arm, kind)) = ends[1] {
            if arm.norm_squared() > 1e-18 {
                out.push(Keypoint {
                    position_m: polyline.points_m[index],
                    direction_rad: arm.y.atan2(arm.x),
                    turn_rad: 0.0,
                    kind,
                    polyline: k,
                    index,
                });
            }
        }
    }
}

/// Index `d` points away from `i` (wrapping on closed polylines, never back onto `i` itself).
fn neighbour(polyline: &Polyline, i: usize, d: isize) -> Option<usize> {
    let n = polyline.len() as isize;
    let j = i as isize + d;
    if polyline.closed {
        (d.abs() < n).then(|| j.rem_euclid(n) as usize)
    } else {
        (0..n).contains(&j).then_some(j as usize)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose2;

    fn polyline(points: Vec<Point2<f64>>, closed: bool) -> Polyline {
        let last = points.len().saturating_sub(1);
        let (start, end) = if closed {
            (EndKind::Closed, EndKind::Closed)
        } else {
            (EndKind::ScanEdge, EndKind::ScanEdge)
        };
        Polyline {
            points_m: points,
            closed,
            start,
            end,
            first_beam: 0,
            last_beam: last,
        }
    }

    /// An L: along +x to (2, 0), then along +y, points 0.1 apart.
    fn ell() -> Vec<Point2<f64>> {
        let mut pts: Vec<Point2<f64>> =
            (0..=20).map(|i| Point2::new(i as f64 * 0.1, 0.0)).collect();
        pts.extend((1..=20).map(|i| Point2::new(2.0, i as f64 * 0.1)));
        pts
    }

    #[test]
    fn one_corner_gives_one_keypoint_with_bisector_direction() {
        let d = KeypointDetector::new(KeypointConfig::default()).unwrap();
        let kps = d.detect(&[polyline(ell(), false)]);
        assert_eq!(kps.len(), 1, "{kps:?}");
        let kp = kps[0];
        assert_eq!(kp.index, 20);
        assert!((kp.position_m - Point2::new(2.0, 0.0)).norm() < 1e-12);
        assert!((kp.turn_rad - PI / 2.0).abs() < 1e-9);
        // Bisector of -x and +y points up-left.
        assert!(angle_diff(kp.direction_rad, 0.75 * PI).abs() < 1e-9);
    }

    #[test]
    fn straight_line_and_short_polylines_give_nothing() {
        let d = KeypointDetector::new(KeypointConfig::default()).unwrap();
        let line: Vec<Point2<f64>> = (0..50).map(|i| Point2::new(i as f64 * 0.1, 1.0)).collect();
        assert!(d.detect(&[polyline(line, false)]).is_empty());
        let short = vec![
            Point2::new(0.0, 0.0),
            Point2::new(0.1, 0.0),
            Point2::new(0.1, 0.1),
        ];
        assert!(d.detect(&[polyline(short, false)]).is_empty());
        assert!(d.detect(&[]).is_empty());
    }

    #[test]
    fn free_ends_are_keypoints_only_when_enabled() {
        let mut p = polyline(ell(), false);
        p.start = EndKind::Free;
        p.end = EndKind::Occluded;
        let d = KeypointDetector::new(KeypointConfig::default()).unwrap();
        let kps = d.detect(std::slice::from_ref(&p));
        let kinds: Vec<KeypointKind> = kps.iter().map(|k| k.kind).collect();
        assert_eq!(kinds, vec![KeypointKind::FirstEnd, KeypointKind::Corner]);
        assert!(angle_diff(kps[0].direction_rad, 0.0).abs() < 1e-12);
        let off = KeypointDetector::new(KeypointConfig {
            free_ends: false,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(off.detect(&[p]).len(), 1);
    }

    #[test]
    fn closed_square_gives_its_four_corners() {
        let mut pts = Vec::new();
        for side in 0..4 {
            let a = side as f64 * PI / 2.0;
            let (c, s) = (a.cos(), a.sin());
            let corner = [
                Point2::new(-1.0, -1.0),
                Point2::new(1.0, -1.0),
                Point2::new(1.0, 1.0),
                Point2::new(-1.0, 1.0),
            ][side];
            pts.extend((0..20).map(|i| corner + Vector2::new(c, s) * (i as f64 * 0.1)));
        }
        let d = KeypointDetector::new(KeypointConfig::default()).unwrap();
        let kps = d.detect(&[polyline(pts, true)]);
        assert_eq!(kps.len(), 4, "{kps:?}");
        for kp in &kps {
            assert!(
                (kp.position_m.x.abs() - 1.0).abs() < 1e-9
                    && (kp.position_m.y.abs() - 1.0).abs() < 1e-9
            );
            assert!((kp.turn_rad - PI / 2.0).abs() < 1e-9);
        }
    }

    #[test]
    fn transformed_moves_position_and_direction() {
        let kp = Keypoint {
            position_m: Point2::new(1.0, 0.0),
            direction_rad: 0.0,
            turn_rad: 1.0,
            kind: KeypointKind::Corner,
            polyline: 0,
            index: 3,
        };
        let moved = kp.transformed(&pose2(1.0, 2.0, PI / 2.0));
        assert!((moved.position_m - Point2::new(1.0, 3.0)).norm() < 1e-12);
        assert!((moved.direction_rad - PI / 2.0).abs() < 1e-12);
        assert_eq!((moved.turn_rad, moved.index), (1.0, 3));
    }

    #[test]
    fn bad_config_is_rejected() {
        for (c, field) in [
            (
                KeypointConfig {
                    arm_points: 0,
                    ..Default::default()
                },
                "arm_points",
            ),
            (
                KeypointConfig {
                    turn_threshold_rad: 4.0,
                    ..Default::default()
                },
                "turn_threshold_rad",
            ),
        ] {
            assert_eq!(KeypointDetector::new(c).unwrap_err().field, field);
        }
    }
}
