//! Stage 3 of the CIF fast path: keypoints -> CIF descriptors (Congruence-transformation Invariant Features).
//!
//! Paper, Sec. 3.2, Figs. 3(b), 4 and 5. The OCR'd text keeps the structure but loses the details; this is
//! the reconstruction, chosen so that the invariance the name promises holds exactly:
//!
//! - **Frame.** Every angle is measured in the keypoint's own frame `Sigma_p`, whose x axis is the keypoint
//!   direction ([`Keypoint::direction_rad`], the arm bisector). A rigid motion of the scan moves `p` and turns
//!   its direction and every segment by the same angle, so the relative angles, hence the descriptor, do not
//!   change (up to floating point). Nothing depends on the laser frame or on the beam angles.
//! - **Neighbourhood.** `neighbor(p, M)` = the resampled points with index within `M` of the keypoint in its
//!   own polyline (truncated at the ends of an open polyline, wrapping on a closed one). Indices rather than
//!   radii because the paper counts neighbours (`M = 20` points, i.e. 2 m of contour each side at 0.1 m).
//!   Neighbourhoods never cross a polyline break: what lies across a gap depends on the viewpoint.
//! - **Two histograms per scale**, as the paper's `h = (H_SP[1..8], H_SD[1..8])` says:
//!   `H_SP` (Fig. 4) of the directions of the segments *from `p` to each neighbour* `p_i` (`SP_i`),
//!   `H_SD` (Fig. 5) of the directions of the *segments between consecutive neighbours* `p_i -> p_{i+1}` (`SD_i`,
//!   taken in polyline order, which is counter-clockwise around the sensor for every scan, see
//!   [`crate::resample`]). `H_SP` says where the contour is, `H_SD` which way it runs; points before and after `p`
//!   fall in different `H_SP` bins, so the two sides are told apart without splitting histograms by side.
//! - **Bins.** 8 bins over `[-pi, pi)` in `Sigma_p`. By default each vote is split linearly between the two
//!   nearest bin centres (circularly): from the bisector of a right-angle corner its walls lie at +-45 degrees
//!   (`H_SP`) and run at -45 and -135 or +45 and +135 degrees (`H_SD`), all exactly on hard bin edges, where a
//!   hard vote flips with a millimetre of noise; the soft vote is continuous in the angle. Hard votes (the paper)
//!   are one switch away ([`CifConfig::soft_binning`]).
//! - **Scales and normalisation.** Scales `M` and `2M`; the paper halves `h_2M` because it has twice the votes.
//!   We normalise each of the four 8-bin histograms to sum 1, which is the same for full neighbourhoods and
//!   also right for truncated ones near polyline ends. Layout: `[H_SP(M), H_SD(M), H_SP(2M), H_SD(2M)]`, 32
//!   values summing to 4.
//! - **Similarities.** [`histogram_intersection`] (paper, triangle scoring `S(alpha, beta)`), scaled to `[0, 1]`,
//!   and [`squared_distance`] `C = sum_k (h_k - h'_k)^2` with the ICP weight [`icp_weight`] `w = 1 / C`
//!   (paper, Sec. 3.5), guarded against `C = 0`.

use crate::error::ConfigError;
use crate::geometry::{angle_diff, floor_i64};
use crate::keypoints::Keypoint;
use crate::resample::Polyline;
use nalgebra::Vector2;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Bins of one histogram.
pub const BINS: usize = 8;
/// Length of a CIF descriptor: 2 histograms (SP, SD) x 2 scales (M, 2M) x [`BINS`].
pub const DESCRIPTOR_LEN: usize = 4 * BINS;

/// Settings of the descriptor stage.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CifConfig {
    /// The small neighbourhood `M` [points each side]; the large one is `2M`. Default 20 (paper).
    pub neighbourhood_points: usize,
    /// Split each vote between the two nearest bins (true) or give it to one bin (false, the paper).
    /// Default true (see the module docs).
    pub soft_binning: bool,
}

impl Default for CifConfig {
    fn default() -> Self {
        Self {
            neighbourhood_points: 20,
            soft_binning: true,
        }
    }
}

impl CifConfig {
    /// Checks every field; [`CifExtractor::new`] calls this.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=10_000).contains(&self.neighbourhood_points) {
            return Err(ConfigError {
                field: "neighbourhood_points",
                message: "must be in 1..=10000".into(),
            });
        }
        Ok(())
    }
}

/// The CIF descriptor of one keypoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Descriptor {
    /// The keypoint described (copied, so later stages need nothing else).
    pub keypoint: Keypoint,
    /// `[H_SP(M), H_SD(M), H_SP(2M), H_SD(2M)]`, each 8-bin histogram summing to 1 (or all 0 when its
    /// neighbourhood is empty).
    pub histograms: [f64; DESCRIPTOR_LEN],
}

impl Descriptor {
    /// Histogram intersection with `other`, in `[0, 1]` (see [`histogram_intersection`]).
    pub fn intersection(&self, other: &Descriptor) -> f64 {
        histogram_intersection(&self.histograms, &other.histograms)
    }

    /// Squared distance `C` to `other` (see [`squared_distance`]).
    pub fn squared_distance(&self, other: &Descriptor) -> f64 {
        squared_distance(&self.histograms, &other.histograms)
    }
}

/// Histogram intersection `sum_k min(a_k, b_k) / 4` [-]: 1 for equal descriptors, 0 for disjoint ones (each
/// descriptor holds four histograms of mass 1). The paper scores triangles with this, Sec. 3.3.
pub fn histogram_intersection(a: &[f64; DESCRIPTOR_LEN], b: &[f64; DESCRIPTOR_LEN]) -> f64 {
    // Four running sums (one per lane of a 256-bit register) instead of one: the fast path scores
    // 10-20 thousand matched pairs per scan, and a single chain of 32 dependent additions was a tenth
    // of its time.
    let mut lanes = [0.0f64; 4];
    for (x, y) in a.chunks_exact(4).zip(b.chunks_exact(4)) {
        for k in 0..4 {
            lanes[k] += x[k].min(y[k]);
        }
    }
    ((lanes[0] + lanes[1]) + (lanes[2] + lanes[3])) / 4.0
}

/// [`histogram_intersection`] in single precision (eight lanes): the fast path's matching scores
/// tens of thousands of keypoint pairs per scan, and the map side's histograms in `f32` take half
/// the memory reads. Within 1e-6 of the double-precision value. On x86-64 the eight lanes are two
/// SSE registers (`minps`): `f32::min`'s rule for NaN kept it scalar, 131 instructions a call
/// against about 54. The value is that of [`histogram_intersection_f32_scalar`], bit for bit, for
/// histograms without NaN (a descriptor's bins are counts over their sum, or 0).
pub fn histogram_intersection_f32(a: &[f32; DESCRIPTOR_LEN], b: &[f32; DESCRIPTOR_LEN]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{
            _mm_add_ps, _mm_loadu_ps, _mm_min_ps, _mm_setzero_ps, _mm_storeu_ps,
        };
        let mut lanes = [0.0f32; 8];
        // SAFETY: SSE is part of every x86-64 target; each load reads four floats of a 32-float
        // array (offsets 0 to 28), each store writes four of the eight lanes.
        unsafe {
            let (mut low, mut high) = (_mm_setzero_ps(), _mm_setzero_ps());
            for offset in (0..DESCRIPTOR_LEN).step_by(8) {
                let (a, b) = (a.as_ptr().add(offset), b.as_ptr().add(offset));
                low = _mm_add_ps(low, _mm_min_ps(_mm_loadu_ps(a), _mm_loadu_ps(b)));
                high = _mm_add_ps(
                    high,
                    _mm_min_ps(_mm_loadu_ps(a.add(4)), _mm_loadu_ps(b.add(4))),
                );
            }
            _mm_storeu_ps(lanes.as_mut_ptr(), low);
            _mm_storeu_ps(lanes.as_mut_ptr().add(4), high);
        }
        let sum = ((lanes[0] + lanes[1]) + (lanes[2] + lanes[3]))
            + ((lanes[4] + lanes[5]) + (lanes[6] + lanes[7]));
        f64::from(sum) / 4.0
    }
    #[cfg(not(target_arch = "x86_64"))]
    histogram_intersection_f32_scalar(a, b)
}

/// [`histogram_intersection_f32`] in plain Rust: the same eight lanes, summed in the same order.
pub fn histogram_intersection_f32_scalar(
    a: &[f32; DESCRIPTOR_LEN],
    b: &[f32; DESCRIPTOR_LEN],
) -> f64 {
    let mut lanes = [0.0f32; 8];
    for (x, y) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
        for k in 0..8 {
            lanes[k] += x[k].min(y[k]);
        }
    }
    let sum = ((lanes[0] + lanes[1]) + (lanes[2] + lanes[3]))
        + ((lanes[4] + lanes[5]) + (lanes[6] + lanes[7]));
    f64::from(sum) / 4.0
}

/// A descriptor's histograms rounded up to 255ths, one byte each: [`Signature::intersection_bound`]
/// bounds [`histogram_intersection_f32`] from above from 32 bytes instead of 128 (the fast path
/// reads a map keypoint's histograms only for the matches the bound cannot rule out).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(align(32))]
pub struct Signature(pub [u8; DESCRIPTOR_LEN]);

impl Signature {
    /// The signature of single-precision histograms; `None` when a value lies outside `[0, 1]`
    /// (a CIF descriptor's never do). NaN takes 255: an intersection's minimum with NaN is the
    /// other value (or NaN), which 255 bounds.
    pub fn of(histograms: &[f32; DESCRIPTOR_LEN]) -> Option<Self> {
        let mut bytes = [0u8; DESCRIPTOR_LEN];
        for (byte, &v) in bytes.iter_mut().zip(histograms) {
            if v.is_nan() {
                *byte = u8::MAX;
                continue;
            }
            if !(0.0..=1.0).contains(&v) {
                return None;
            }
            // `255 v` is exact in double precision, so its ceiling is at least it.
            *byte = (f64::from(v) * 255.0).ceil() as u8;
        }
        Some(Self(bytes))
    }

    /// At least [`histogram_intersection_f32`] of the histograms the two signatures were made
    /// of: each byte is at least 255 times its value, so the bytes' minima sum to at least 255
    /// times the values' minima. It exceeds the intersection by at most 32 / 1020 (about 0.03).
    pub fn intersection_bound(&self, other: &Self) -> f64 {
        f64::from(signature_min_sum(&self.0, &other.0)) / (255.0 * 4.0) + SIGNATURE_SLACK
    }
}

/// More than the rounding of [`histogram_intersection_f32`]'s single-precision sums (32 terms of
/// at most 1: under 1e-5 in all), so that a bound is never below the rounded intersection.
const SIGNATURE_SLACK: f64 = 1e-5;

/// `sum_k min(a_k, b_k)`: on x86-64 two `pminub` and two `psadbw` (against zero, which sums
/// bytes) instead of the loop of widened bytes the compiler makes of the scalar version.
fn signature_min_sum(a: &[u8; DESCRIPTOR_LEN], b: &[u8; DESCRIPTOR_LEN]) -> u32 {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{
            __m128i, _mm_add_epi64, _mm_cvtsi128_si64, _mm_loadu_si128, _mm_min_epu8, _mm_sad_epu8,
            _mm_setzero_si128, _mm_unpackhi_epi64,
        };
        // SAFETY: SSE2 is part of every x86-64 target; each load reads 16 bytes of a 32-byte
        // array (offsets 0 and 16), unaligned loads.
        unsafe {
            let (a, b) = (a.as_ptr() as *const __m128i, b.as_ptr() as *const __m128i);
            let zero = _mm_setzero_si128();
            let low = _mm_sad_epu8(_mm_min_epu8(_mm_loadu_si128(a), _mm_loadu_si128(b)), zero);
            let high = _mm_sad_epu8(
                _mm_min_epu8(_mm_loadu_si128(a.add(1)), _mm_loadu_si128(b.add(1))),
                zero,
            );
            let sums = _mm_add_epi64(low, high);
            (_mm_cvtsi128_si64(sums) + _mm_cvtsi128_si64(_mm_unpackhi_epi64(sums, sums))) as u32
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    signature_min_sum_scalar(a, b)
}

/// [`signature_min_sum`] in plain Rust.
#[cfg_attr(all(target_arch = "x86_64", not(test)), allow(dead_code))]
fn signature_min_sum_scalar(a: &[u8; DESCRIPTOR_LEN], b: &[u8; DESCRIPTOR_LEN]) -> u32 {
    a.iter().zip(b).map(|(&x, &y)| u32::from(x.min(y))).sum()
}

/// Squared Euclidean distance `C = sum_k (a_k - b_k)^2` [-] (paper, Sec. 3.5), in `[0, 8]`.
pub fn squared_distance(a: &[f64; DESCRIPTOR_LEN], b: &[f64; DESCRIPTOR_LEN]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// The paper's ICP weight of a correspondence, `w = 1 / C` (Sec. 3.5), with `C` floored at
/// `min_squared_distance` so that identical descriptors give a large finite weight; 0 for a NaN `C`.
pub fn icp_weight(squared_distance: f64, min_squared_distance: f64) -> f64 {
    if squared_distance.is_nan() {
        return 0.0;
    }
    let floor = if min_squared_distance > 0.0 {
        min_squared_distance
    } else {
        f64::MIN_POSITIVE
    };
    1.0 / squared_distance.max(floor)
}

/// The descriptor stage: build once from a validated config, run on any scan's polylines and keypoints.
#[derive(Debug, Clone)]
pub struct CifExtractor {
    config: CifConfig,
}

impl CifExtractor {
    /// Validates `config` and builds the stage.
    pub fn new(config: CifConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self { config })
    }

    /// The settings in use.
    pub fn config(&self) -> &CifConfig {
        &self.config
    }

    /// Paper step (2), second half: one descriptor per keypoint, in keypoint order. `polylines` must be the
    /// slice the keypoints were detected on; a keypoint whose polyline or index is out of range is skipped.
    pub fn describe(&self, polylines: &[Polyline], keypoints: &[Keypoint]) -> Vec<Descriptor> {
        // The directions of each polyline's segments, computed when a neighbourhood first needs
        // them: the neighbourhoods of near keypoints and the two scales of one share segments.
        let mut segments: Vec<Vec<f64>> = vec![Vec::new(); polylines.len()];
        let mut spokes = Vec::new();
        keypoints
            .iter()
            .filter_map(|kp| {
                let polyline = polylines.get(kp.polyline)?;
                (kp.index < polyline.len() && kp.direction_rad.is_finite()).then(|| {
                    let segments = &mut segments[kp.polyline];
                    if segments.is_empty() {
                        segments.resize(polyline.len(), NOT_YET);
                    }
                    self.describe_one(polyline, kp, segments, &mut spokes)
                })
            })
            .collect()
    }

    /// `segments`: the polyline's segment directions so far (see [`Directions::segment`]);
    /// `spokes`: working memory.
    fn describe_one(
        &self,
        polyline: &Polyline,
        kp: &Keypoint,
        segments: &mut [f64],
        spokes: &mut Vec<f64>,
    ) -> Descriptor {
        let mut histograms = [0.0; DESCRIPTOR_LEN];
        let m = self.config.neighbourhood_points;
        // The directions from the keypoint to its neighbours over the larger scale's range, which
        // holds the smaller's: each computed once for both.
        let (lo, hi) = neighbourhood(polyline, kp.index, 2 * m);
        let p = polyline.points_m[kp.index];
        spokes.clear();
        spokes.extend(
            (lo..=hi).map(|d| direction(polyline.points_m[wrapped(polyline, kp.index, d)] - p)),
        );
        let mut directions = Directions {
            spokes,
            first_spoke: lo,
            segments,
        };
        for (scale, half_width) in [m, 2 * m].into_iter().enumerate() {
            let (sp, rest) =
                histograms[scale * 2 * BINS..(scale + 1) * 2 * BINS].split_at_mut(BINS);
            self.fill(polyline, kp, half_width, &mut directions, sp, rest);
        }
        Descriptor {
            keypoint: *kp,
            histograms,
        }
    }

    /// Fills `H_SP` and `H_SD` of one scale, then normalises each to sum 1.
    fn fill(
        &self,
        polyline: &Polyline,
        kp: &Keypoint,
        half_width: usize,
        directions: &mut Directions,
        sp: &mut [f64],
        sd: &mut [f64],
    ) {
        let (lo, hi) = neighbourhood(polyline, kp.index, half_width);
        let frame = kp.direction_rad;
        for d in lo..=hi {
            // Fig. 4: segment SP_i from p to the neighbour p_i (a zero-length one votes NaN,
            // which counts nothing).
            if d != 0 {
                self.vote(sp, angle_diff(directions.spoke(d), frame));
            }
            // Fig. 5: segment SD_i between consecutive neighbours p_{i-1} -> p_i.
            if d != lo {
                let j = wrapped(polyline, kp.index, d);
                self.vote(sd, angle_diff(directions.segment(polyline, j), frame));
            }
        }
        for h in [sp, sd] {
            let total: f64 = h.iter().sum();
            if total > 0.0 {
                h.iter_mut().for_each(|x| *x /= total);
            }
        }
    }

    /// Adds one vote for relative angle `theta` [rad] in `[-pi, pi]` (non-finite votes are dropped).
    fn vote(&self, h: &mut [f64], theta: f64) {
        if !theta.is_finite() {
            return;
        }
        let width = 2.0 * PI / BINS as f64;
        let x = (theta + PI) / width;
        if self.config.soft_binning {
            // Bin k is centred at -pi + (k + 1/2) width; split linearly between the two nearest centres.
            let y = x - 0.5;
            // `floor_i64`, not `f64::floor`: the same whole number without a libm call.
            let k0 = floor_i64(y);
            let frac = y - k0 as f64;
            let k0 = k0.rem_euclid(BINS as i64) as usize;
            h[k0] += 1.0 - frac;
            h[(k0 + 1) % BINS] += frac;
        } else {
            h[floor_i64(x).clamp(0, BINS as i64 - 1) as usize] += 1.0;
        }
    }
}

/// Marks a segment direction not computed yet (no direction is infinite).
const NOT_YET: f64 = f64::INFINITY;

/// The neighbours' offsets `[lo, hi]` from point `i` within `half_width`; on a closed polyline at
/// most `n - 1` distinct neighbours.
fn neighbourhood(polyline: &Polyline, i: usize, half_width: usize) -> (isize, isize) {
    let n = polyline.len();
    if polyline.closed {
        let w = half_width.min((n - 1) / 2) as isize;
        (-w, w)
    } else {
        (
            -(half_width.min(i) as isize),
            half_width.min(n - 1 - i) as isize,
        )
    }
}

/// The index of the point `d` after point `i` (around a closed polyline).
fn wrapped(polyline: &Polyline, i: usize, d: isize) -> usize {
    (i as isize + d).rem_euclid(polyline.len() as isize) as usize
}

/// The direction of a vector [rad], NaN for the zero vector (which votes for nothing).
fn direction(v: Vector2<f64>) -> f64 {
    if v.norm_squared() > 0.0 {
        v.y.atan2(v.x)
    } else {
        f64::NAN
    }
}

/// The directions one keypoint's descriptor votes, each computed once for both scales.
struct Directions<'a> {
    /// From the keypoint to its neighbours at offsets `first_spoke..`.
    spokes: &'a [f64],
    first_spoke: isize,
    /// The polyline's segment directions so far, shared with its other keypoints (`NOT_YET`
    /// until needed).
    segments: &'a mut [f64],
}

impl Directions<'_> {
    /// The direction from the keypoint to its neighbour at offset `d`.
    fn spoke(&self, d: isize) -> f64 {
        self.spokes[(d - self.first_spoke) as usize]
    }

    /// The direction of the segment `p_{j-1} -> p_j` (the point before the first is the last,
    /// around a closed polyline), computed the first time it is asked for.
    fn segment(&mut self, polyline: &Polyline, j: usize) -> f64 {
        if self.segments[j] == NOT_YET {
            let before = polyline.points_m[(j + polyline.len() - 1) % polyline.len()];
            self.segments[j] = direction(polyline.points_m[j] - before);
        }
        self.segments[j]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose2;
    use crate::keypoints::{KeypointConfig, KeypointDetector, KeypointKind};
    use crate::resample::EndKind;
    use nalgebra::Point2;

    fn polyline(points: Vec<Point2<f64>>) -> Polyline {
        let last = points.len() - 1;
        Polyline {
            points_m: points,
            closed: false,
            start: EndKind::ScanEdge,
            end: EndKind::ScanEdge,
            first_beam: 0,
            last_beam: last,
        }
    }

    fn ell() -> Vec<Point2<f64>> {
        let mut pts: Vec<Point2<f64>> =
            (0..=50).map(|i| Point2::new(i as f64 * 0.1, 0.0)).collect();
        pts.extend((1..=50).map(|i| Point2::new(5.0, i as f64 * 0.1)));
        pts
    }

    fn describe(points: Vec<Point2<f64>>, soft: bool) -> Vec<Descriptor> {
        let polylines = [polyline(points)];
        let kps = KeypointDetector::new(KeypointConfig::default())
            .unwrap()
            .detect(&polylines);
        CifExtractor::new(CifConfig {
            soft_binning: soft,
            ..Default::default()
        })
        .unwrap()
        .describe(&polylines, &kps)
    }

    #[test]
    fn histograms_sum_to_one_and_corner_votes_land_where_expected() {
        for soft in [true, false] {
            let d = describe(ell(), soft);
            assert_eq!(d.len(), 1);
            for h in d[0].histograms.chunks(BINS) {
                assert!((h.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            }
            // The bisector points at 135 deg; the arms (-x, +y) are at +-45 deg from it: between bin centres
            // 2 (-67.5) and 3 (-22.5), and 4 (22.5) and 5 (67.5). Each arm holds half of H_SP.
            let sp = &d[0].histograms[..BINS];
            assert!(
                (sp[2] + sp[3] - 0.5).abs() < 1e-9 && (sp[4] + sp[5] - 0.5).abs() < 1e-9,
                "{sp:?}"
            );
            // The segments run along +x (-135 deg) and then +y (-45 deg): bins 0/1 and 2/3.
            let sd = &d[0].histograms[BINS..2 * BINS];
            assert!(
                (sd[0] + sd[1] - 0.5).abs() < 1e-9 && (sd[2] + sd[3] - 0.5).abs() < 1e-9,
                "{sd:?}"
            );
        }
    }

    #[test]
    fn rigid_motion_leaves_descriptor_unchanged() {
        let a = describe(ell(), true);
        let moved = pose2(-3.0, 7.5, 2.2);
        let b = describe(ell().iter().map(|p| moved * p).collect(), true);
        assert_eq!(a.len(), b.len());
        let diff = squared_distance(&a[0].histograms, &b[0].histograms);
        assert!(diff < 1e-20, "{diff}");
        assert!((a[0].intersection(&b[0]) - 1.0).abs() < 1e-9);
    }

    #[test]
    fn similarity_measures_and_weight_guard() {
        let mut a = [0.0; DESCRIPTOR_LEN];
        let mut b = [0.0; DESCRIPTOR_LEN];
        for h in 0..4 {
            a[h * BINS] = 1.0;
            b[h * BINS + 1] = 1.0;
        }
        assert_eq!(histogram_intersection(&a, &a), 1.0);
        assert_eq!(histogram_intersection(&a, &b), 0.0);
        assert_eq!(squared_distance(&a, &b), 8.0);
        assert_eq!(icp_weight(0.0, 1e-6), 1e6);
        assert_eq!(icp_weight(0.5, 1e-6), 2.0);
        assert!(icp_weight(0.0, 0.0).is_finite());
        assert_eq!(icp_weight(f64::NAN, 1e-6), 0.0);
    }

    #[test]
    fn single_precision_intersection_agrees_with_double() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut histograms = || {
            let mut h = [0.0f64; DESCRIPTOR_LEN];
            for block in h.chunks_exact_mut(BINS) {
                let raw: Vec<f64> = (0..BINS).map(|_| rng.random_range(0.0..1.0)).collect();
                let total: f64 = raw.iter().sum();
                for (v, r) in block.iter_mut().zip(&raw) {
                    *v = r / total;
                }
            }
            h
        };
        for _ in 0..1000 {
            let (a, b) = (histograms(), histograms());
            let exact = histogram_intersection(&a, &b);
            let single = histogram_intersection_f32(&a.map(|v| v as f32), &b.map(|v| v as f32));
            assert!((exact - single).abs() < 1e-6, "{exact} {single}");
        }
        let a = histograms();
        let a32 = a.map(|v| v as f32);
        assert!((histogram_intersection_f32(&a32, &a32) - 1.0).abs() < 1e-6);
    }

    /// The descriptor as first written: every direction computed where it is voted.
    fn reference_descriptor(c: &CifExtractor, polyline: &Polyline, kp: &Keypoint) -> Descriptor {
        let mut histograms = [0.0; DESCRIPTOR_LEN];
        let m = c.config.neighbourhood_points;
        for (scale, half_width) in [m, 2 * m].into_iter().enumerate() {
            let (sp, sd) = histograms[scale * 2 * BINS..(scale + 1) * 2 * BINS].split_at_mut(BINS);
            let (n, i) = (polyline.len(), kp.index);
            let p = polyline.points_m[i];
            let (lo, hi) = if polyline.closed {
                let w = half_width.min((n - 1) / 2) as isize;
                (-w, w)
            } else {
                (
                    -(half_width.min(i) as isize),
                    half_width.min(n - 1 - i) as isize,
                )
            };
            let point =
                |d: isize| polyline.points_m[(i as isize + d).rem_euclid(n as isize) as usize];
            let mut previous = point(lo);
            for d in lo..=hi {
                let q = point(d);
                for (h, v, counts) in [(&mut *sp, q - p, d != 0), (&mut *sd, q - previous, d != lo)]
                {
                    if counts && v.norm_squared() > 0.0 {
                        c.vote(h, angle_diff(v.y.atan2(v.x), kp.direction_rad));
                    }
                }
                previous = q;
            }
            for h in [sp, sd] {
                let total: f64 = h.iter().sum();
                if total > 0.0 {
                    h.iter_mut().for_each(|x| *x /= total);
                }
            }
        }
        Descriptor {
            keypoint: *kp,
            histograms,
        }
    }

    #[test]
    fn shared_directions_give_the_descriptors_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for closed in [false, true] {
            for n in [1, 2, 5, 30, 41, 90] {
                // A wobbly line with repeated points (zero-length segments vote for nothing).
                let mut points: Vec<Point2<f64>> = (0..n)
                    .map(|k| Point2::new(k as f64 * 0.1, rng.random_range(-0.05..0.05)))
                    .collect();
                if n > 3 {
                    points[2] = points[1];
                }
                let polylines = [Polyline {
                    closed,
                    ..polyline(points)
                }];
                let keypoints: Vec<Keypoint> = (0..n)
                    .map(|index| Keypoint {
                        position_m: polylines[0].points_m[index],
                        direction_rad: rng.random_range(-PI..PI),
                        turn_rad: 0.0,
                        kind: KeypointKind::Corner,
                        polyline: 0,
                        index,
                    })
                    .collect();
                for soft_binning in [true, false] {
                    let c = CifExtractor::new(CifConfig {
                        soft_binning,
                        ..CifConfig::default()
                    })
                    .unwrap();
                    let described = c.describe(&polylines, &keypoints);
                    assert_eq!(described.len(), keypoints.len());
                    for (d, kp) in described.iter().zip(&keypoints) {
                        let expected = reference_descriptor(&c, &polylines[0], kp);
                        assert_eq!(
                            d.histograms.map(f64::to_bits),
                            expected.histograms.map(f64::to_bits),
                            "closed {closed} n {n} at {}",
                            kp.index
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn the_vector_intersection_is_the_scalar_one_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // Random bins, some empty (as a descriptor's are) and some whole histograms empty.
        let mut histograms = || -> [f32; DESCRIPTOR_LEN] {
            let empty_block = rng.random_range(0..6);
            std::array::from_fn(|k| {
                if k / BINS == empty_block || rng.random_bool(0.3) {
                    0.0
                } else {
                    rng.random_range(0.0..1.0)
                }
            })
        };
        for _ in 0..20_000 {
            let (a, b) = (histograms(), histograms());
            assert_eq!(
                histogram_intersection_f32(&a, &b).to_bits(),
                histogram_intersection_f32_scalar(&a, &b).to_bits(),
                "{a:?} {b:?}"
            );
        }
        let zeros = [0.0f32; DESCRIPTOR_LEN];
        assert_eq!(
            histogram_intersection_f32(&zeros, &zeros).to_bits(),
            0.0f64.to_bits()
        );
    }

    #[test]
    fn signature_bounds_hold_the_intersection_from_above_and_closely() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        // Histograms of mass 1 (as a descriptor's), some bins empty, some values on 255ths.
        let mut histograms = || -> [f32; DESCRIPTOR_LEN] {
            let mut h: [f32; DESCRIPTOR_LEN] =
                std::array::from_fn(|_| match rng.random_range(0..4) {
                    0 => 0.0,
                    1 => rng.random_range(0..=255) as f32 / 255.0,
                    _ => rng.random_range(0.0..1.0),
                });
            for block in h.chunks_mut(BINS) {
                let sum: f32 = block.iter().sum();
                if sum > 0.0 {
                    block.iter_mut().for_each(|v| *v /= sum);
                }
            }
            h
        };
        let mut worst = 0.0f64;
        for _ in 0..20_000 {
            let (a, b) = (histograms(), histograms());
            let (sa, sb) = (Signature::of(&a).unwrap(), Signature::of(&b).unwrap());
            assert_eq!(
                signature_min_sum(&sa.0, &sb.0),
                signature_min_sum_scalar(&sa.0, &sb.0)
            );
            let exact = histogram_intersection_f32(&a, &b);
            let bound = sa.intersection_bound(&sb);
            assert!(bound >= exact, "{bound} < {exact}: {a:?} {b:?}");
            worst = worst.max(bound - exact);
        }
        // Rounding each value up gains at most a 255th per bin.
        assert!(worst <= 32.0 / 1020.0 + 1e-5, "{worst}");
    }

    #[test]
    fn a_signature_needs_values_in_the_unit_interval() {
        let mut h = [0.25f32; DESCRIPTOR_LEN];
        assert_eq!(Signature::of(&h).unwrap().0, [64; DESCRIPTOR_LEN]);
        h[3] = f32::NAN;
        assert_eq!(Signature::of(&h).unwrap().0[3], u8::MAX);
        h[5] = 1.5;
        assert!(Signature::of(&h).is_none());
        h[5] = -0.1;
        assert!(Signature::of(&h).is_none());
    }

    #[test]
    fn out_of_range_keypoints_are_skipped() {
        let polylines = [polyline(ell())];
        let mut kps = KeypointDetector::new(KeypointConfig::default())
            .unwrap()
            .detect(&polylines);
        let mut bad = kps[0];
        bad.polyline = 5;
        kps.push(bad);
        bad.polyline = 0;
        bad.index = 1000;
        kps.push(bad);
        let e = CifExtractor::new(CifConfig::default()).unwrap();
        assert_eq!(e.describe(&polylines, &kps).len(), 1);
        assert!(CifExtractor::new(CifConfig {
            neighbourhood_points: 0,
            ..Default::default()
        })
        .is_err());
    }
}
