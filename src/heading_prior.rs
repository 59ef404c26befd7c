//! Heading prior: which headings of the laser in the map the scan's wall directions allow.
//!
//! Walls of a building run in a few directions, and a scan sees the same walls turned by the
//! laser's heading. Correlating the histogram of the scan's line directions with the map's (both
//! modulo 180 degrees) over all turns gives a score per heading; headings whose score is far below
//! the best cannot be the answer (the angle histograms of Weiss, Wetzler & von Puttkamer, "Keeping
//! track of position and orientation of moving indoor systems by correlation of range-finder
//! scans", IROS 1994, used here as a filter rather than as an estimate). The fast path drops the
//! triangle and pair matches whose pose heading the prior rules out before it scores and clusters
//! them: on the shared buildings most geometric matches are wrong, and most of those are turned.
//! `auto`'s fallback searches the allowed headings first and stops there when its answer is
//! `ambiguous` (`LayeringConfig::fallback_heading_prior`).
//!
//! Measured 2026-12-18 with the defaults (the integration test `heading_prior` checks the cases):
//! on the localizable queries of the five indoor corrected logs and the two cases the true heading
//! is allowed for all but two (Intel queries 286 and 287, a cluttered corner, which needed
//! `min_correlation` 0.2-0.24), with a mean of 30 % (the Infinite Corridor) to 76 % (CSAIL) of
//! the headings allowed: Intel 37-38 %, ACES 36 %, Freiburg 079 57 %. On the ACES case the pair
//! matches per scan fell from 11.9 to 6.1 thousand; the hypotheses took 0.75-0.93x the time (the
//! first in one binary with the prior off and on, the second against the previous commit's binary
//! on a busier machine, where the fast path's median moved within the noise); with them `cif` gained right answers on every
//! query set (the report's 422: 78.2 / 3.3 -> 79.1 / 3.3 % right / wrong; every 5th, 567: 78.1 /
//! 4.4 -> 79.2 / 3.9; the whole cases: 258 / 11 -> 259 / 9 of 292 and 82 / 3 -> 83 / 3 of 104)
//! and `auto` went 86.3 / 0.9 -> 86.5 / 0.9, 86.4 / 1.2 -> 86.6 / 1.2, 281 / 3 -> 280 / 4 and
//! 88 / 1 both.
//!
//! Measured and not adopted: a tighter mask (`min_correlation` 0.3 with 3 degrees of dilation, 0.5,
//! 0.7) cut the matches further (to 2.7, 2.0 and 1.4 thousand per scan over both cases) but gave
//! `cif` more wrong answers on the Intel case (right / wrong 259 / 13, 254 / 13 and 251 / 17
//! against 259 / 9); 0.2
//! keeps every truth but allows 44-50 % of the headings. Refining 8 + 2 hypotheses instead of
//! 10 + 2 with the prior (`LayeringConfig::max_cif_hypotheses`): the fast path 0.8x, the same on
//! the report's queries and better on the whole cases (`cif` Intel 259 / 8), but every 5th query
//! got 2 more wrong `auto` answers (86.4 / 1.6 %) and 5 more wrong `cif` ones.

use crate::error::ConfigError;
use crate::geometry::floor_i64;
use crate::resample::Polyline;
use nalgebra::Vector2;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Bins of the direction histograms over 180 degrees (1 degree each).
const BINS: usize = 180;

/// Settings of the heading prior.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HeadingPriorConfig {
    /// A heading is allowed when its correlation reaches this share of the best heading's, or is
    /// within `dilation_rad` of one that does. 0 allows every heading (the prior is off).
    pub min_correlation: f64,
    /// Allowed headings are widened by this on both sides [rad]: a match's heading is off the
    /// truth by its keypoints' errors (a few degrees for a pair 1.5 m long).
    pub dilation_rad: f64,
    /// Scans with fewer line directions than this allow every heading (too little wall to tell).
    pub min_scan_directions: usize,
    /// The chord that measures a scan line's direction at a resampled point spans this many
    /// points on each side (at the resampler's 0.1 m spacing, 2 points: a 0.4 m chord).
    pub chord_half_points: usize,
}

impl Default for HeadingPriorConfig {
    fn default() -> Self {
        Self {
            min_correlation: 0.3,
            dilation_rad: 5f64.to_radians(),
            min_scan_directions: 20,
            chord_half_points: 2,
        }
    }
}

impl HeadingPriorConfig {
    /// Checks every field once.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.min_correlation.is_finite() && (0.0..=1.0).contains(&self.min_correlation)) {
            return Err(ConfigError {
                field: "min_correlation",
                message: format!("must lie in [0, 1], got {}", self.min_correlation),
            });
        }
        if !(self.dilation_rad.is_finite() && self.dilation_rad >= 0.0) {
            return Err(ConfigError {
                field: "dilation_rad",
                message: format!("must be 0 or more, got {}", self.dilation_rad),
            });
        }
        if self.chord_half_points == 0 {
            return Err(ConfigError {
                field: "chord_half_points",
                message: "must be at least 1".into(),
            });
        }
        Ok(())
    }
}

/// The map side: a smoothed histogram of the map's wall directions modulo 180 degrees.
#[derive(Debug, Clone)]
pub struct WallDirections {
    /// The histogram, then the histogram again: `twice[a + turn]` needs no wrap.
    twice: Vec<f64>,
    config: HeadingPriorConfig,
}

/// The headings (modulo 180 degrees) a scan allows.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadingMask {
    allowed: [bool; BINS],
}

impl HeadingMask {
    /// Every heading allowed.
    pub fn all() -> Self {
        Self {
            allowed: [true; BINS],
        }
    }

    /// Whether a pose with this heading [rad] is allowed (a non-finite heading is not judged).
    pub fn allows(&self, heading_rad: f64) -> bool {
        !heading_rad.is_finite() || self.allowed[bin(heading_rad)]
    }

    /// Whether any heading in `[from_rad, from_rad + width_rad]` (modulo 180 degrees) may be allowed:
    /// conservative by one bin at each end, so it never rules out a heading [`allows`](Self::allows)
    /// admits. A width of half a turn or more, or a non-finite bound, admits.
    pub fn allows_any(&self, from_rad: f64, width_rad: f64) -> bool {
        if !(from_rad.is_finite() && width_rad.is_finite()) || width_rad >= PI {
            return true;
        }
        let first = bin(from_rad) + BINS - 1;
        let last = first + 2 + (width_rad.max(0.0) / PI * BINS as f64).ceil() as usize;
        (first..=last).any(|b| self.allowed[b % BINS])
    }

    /// A mask that allows the 1-degree bins (modulo 180 degrees) for which `allow(bin)` holds.
    #[cfg(test)]
    pub(crate) fn from_bins(allow: impl Fn(usize) -> bool) -> Self {
        Self {
            allowed: std::array::from_fn(allow),
        }
    }

    /// The share of headings allowed, in (0, 1].
    pub fn share(&self) -> f64 {
        self.allowed.iter().filter(|&&a| a).count() as f64 / BINS as f64
    }
}

/// The bin of a direction modulo 180 degrees.
fn bin(angle_rad: f64) -> usize {
    // A floor and an integer remainder, not `f64::rem_euclid` (a libm `fmod` per call: the pair
    // stage asks for a bin per map pair it reads).
    floor_i64(angle_rad * (BINS as f64 / PI)).rem_euclid(BINS as i64) as usize
}

impl WallDirections {
    /// From the normals of the map's occupied points (any length; `None`s, where the neighbours
    /// form no line, are skipped): a wall's direction is its normal turned by 90 degrees, and
    /// modulo 180 degrees the turn is a constant shift shared by scan and map, so normals serve as
    /// they are.
    pub fn from_normals<'a>(
        normals: impl IntoIterator<Item = &'a Option<Vector2<f64>>>,
        config: HeadingPriorConfig,
    ) -> Result<Self, ConfigError> {
        config.validate()?;
        let mut raw = [0.0; BINS];
        for n in normals.into_iter().flatten() {
            if n.x.is_finite() && n.y.is_finite() {
                raw[bin(n.y.atan2(n.x))] += 1.0;
            }
        }
        // A box of 5 degrees: the map's walls are drawn from cells, their directions noisy.
        let mut histogram = [0.0; BINS];
        for (i, h) in histogram.iter_mut().enumerate() {
            *h = (0..5).map(|k| raw[(i + BINS + k - 2) % BINS]).sum();
        }
        let twice = histogram.iter().chain(&histogram).copied().collect();
        Ok(Self { twice, config })
    }

    /// The headings `polylines` (a scan resampled, laser frame) allow.
    pub fn mask(&self, polylines: &[Polyline]) -> HeadingMask {
        let c = &self.config;
        if c.min_correlation <= 0.0 {
            return HeadingMask::all();
        }
        let half = c.chord_half_points;
        let mut scan = [0.0; BINS];
        let mut directions = 0;
        for polyline in polylines {
            let p = &polyline.points_m;
            for i in half..p.len().saturating_sub(half) {
                let chord = p[i + half] - p[i - half];
                // A chord much shorter than the path along its points bends round a corner.
                let path: f64 = (i - half..i + half).map(|k| (p[k + 1] - p[k]).norm()).sum();
                if chord.norm() < 0.75 * path {
                    continue;
                }
                // The normal's direction, as the map's histogram holds.
                scan[bin(chord.y.atan2(chord.x) + 0.5 * PI)] += 1.0;
                directions += 1;
            }
        }
        if directions < c.min_scan_directions {
            return HeadingMask::all();
        }
        // A laser-frame direction `a` lies at `a + heading` in the map. Only the scan's occupied
        // bins count (a scan sees a few walls), read against the map's histogram laid out twice.
        let seen: Vec<(usize, f64)> = scan
            .iter()
            .enumerate()
            .filter(|(_, &w)| w > 0.0)
            .map(|(a, &w)| (a, w))
            .collect();
        let correlation: [f64; BINS] =
            std::array::from_fn(|turn| seen.iter().map(|&(a, w)| w * self.twice[a + turn]).sum());
        let best = correlation.iter().copied().fold(0.0, f64::max);
        if best <= 0.0 {
            return HeadingMask::all();
        }
        // Half the circle of reach already allows every heading.
        let reach = ((c.dilation_rad / PI * BINS as f64).ceil() as usize).min(BINS / 2);
        let mut allowed = [false; BINS];
        for (turn, &value) in correlation.iter().enumerate() {
            if value >= c.min_correlation * best {
                for k in 0..=2 * reach {
                    allowed[(turn + BINS + k - reach) % BINS] = true;
                }
            }
        }
        HeadingMask { allowed }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::resample::EndKind;
    use nalgebra::Point2;

    fn line(from: Point2<f64>, to: Point2<f64>) -> Polyline {
        let n = ((to - from).norm() / 0.1).round() as usize;
        Polyline {
            points_m: (0..=n)
                .map(|i| from + (to - from) * (i as f64 / n as f64))
                .collect(),
            closed: false,
            start: EndKind::Free,
            end: EndKind::Free,
            first_beam: 0,
            last_beam: 0,
        }
    }

    #[test]
    fn a_turned_room_allows_its_turn_modulo_90_degrees_and_not_45() {
        // A map whose walls run along x and y.
        let normals: Vec<Option<Vector2<f64>>> = (0..400)
            .map(|i| {
                Some(if i % 2 == 0 {
                    Vector2::new(1.0, 0.0)
                } else {
                    Vector2::new(0.0, 1.0)
                })
            })
            .collect();
        let walls = WallDirections::from_normals(&normals, HeadingPriorConfig::default()).unwrap();
        // A scan of two walls turned by -30 degrees (the laser's heading in the map is +30).
        let turn = nalgebra::Rotation2::new(-30f64.to_radians());
        let polylines = vec![
            line(turn * Point2::new(2.0, -2.0), turn * Point2::new(2.0, 2.0)),
            line(turn * Point2::new(-2.0, 3.0), turn * Point2::new(2.0, 3.0)),
        ];
        let mask = walls.mask(&polylines);
        for heading in [30.0, 120.0, 210.0, -60.0, 33.0] {
            assert!(mask.allows(f64::to_radians(heading)), "{heading}");
        }
        for heading in [75.0, 165.0, 0.0, 60.0] {
            assert!(!mask.allows(f64::to_radians(heading)), "{heading}");
        }
        assert!(mask.share() < 0.5, "{}", mask.share());
    }

    #[test]
    fn too_little_wall_or_the_prior_off_allows_every_heading() {
        let normals = vec![Some(Vector2::new(1.0, 0.0)); 100];
        let walls = WallDirections::from_normals(&normals, HeadingPriorConfig::default()).unwrap();
        let short = vec![line(Point2::new(1.0, 0.0), Point2::new(1.0, 0.5))];
        assert_eq!(walls.mask(&short), HeadingMask::all());
        assert_eq!(walls.mask(&[]), HeadingMask::all());
        let off = HeadingPriorConfig {
            min_correlation: 0.0,
            ..HeadingPriorConfig::default()
        };
        let walls = WallDirections::from_normals(&normals, off).unwrap();
        let long = vec![line(Point2::new(1.0, -3.0), Point2::new(1.0, 3.0))];
        assert_eq!(walls.mask(&long), HeadingMask::all());
    }

    #[test]
    fn allows_any_never_rules_out_an_allowed_heading() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for _ in 0..200 {
            // Masks of a few allowed runs, like real ones.
            let mut allowed = [false; BINS];
            for _ in 0..rng.random_range(1..4) {
                let (first, len) = (rng.random_range(0..BINS), rng.random_range(1..30));
                for b in first..first + len {
                    allowed[b % BINS] = true;
                }
            }
            let mask = HeadingMask { allowed };
            let from = rng.random_range(-10.0..10.0);
            let width = rng.random_range(0.0..0.5);
            let any = (0..=200).any(|k| mask.allows(from + width * k as f64 / 200.0));
            if any {
                assert!(mask.allows_any(from, width), "from {from} width {width}");
            }
        }
        // And it does rule out: a mask with one allowed bin refuses most windows.
        let mut one = [false; BINS];
        one[90] = true;
        let mask = HeadingMask { allowed: one };
        assert!(mask.allows_any(PI / 2.0, 0.01));
        assert!(!mask.allows_any(0.0, 0.1));
        assert!(mask.allows_any(0.0, PI));
    }

    #[test]
    fn settings_out_of_range_are_refused_naming_the_field() {
        let bad = HeadingPriorConfig {
            min_correlation: 1.5,
            ..HeadingPriorConfig::default()
        };
        let err = WallDirections::from_normals(&[], bad).unwrap_err();
        assert_eq!(err.field, "min_correlation");
    }
}
