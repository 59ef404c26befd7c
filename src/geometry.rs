//! Poses and rigid fits in the plane. A pose is an [`Isometry2`] named by the frames it maps between,
//! `b_from_a`: it takes points in frame `a` to frame `b` (small_gicp's `T_target_source`).
//! Angles are radians, counter-clockwise, wrapped to (-pi, pi].

use nalgebra::{Isometry2, Point2, Vector2};
use std::f64::consts::PI;

/// A rigid 2D transform `b_from_a` [m, rad].
pub type Pose2 = Isometry2<f64>;

/// Builds a pose from a translation [m] and heading [rad].
pub fn pose2(x_m: f64, y_m: f64, theta_rad: f64) -> Pose2 {
    Isometry2::new(Vector2::new(x_m, y_m), theta_rad)
}

/// The heading of a pose [rad], in (-pi, pi].
pub fn heading(pose: &Pose2) -> f64 {
    pose.rotation.angle()
}

/// `x.floor() as i64`, exactly (NaN gives 0, out-of-range values saturate), without the libm call
/// that `f64::floor` becomes on the baseline x86-64 target: cell look-ups in ICP, verification and
/// clustering run it millions of times per scan, and the call was 4-5 % of the fast path.
#[inline]
pub fn floor_i64(x: f64) -> i64 {
    let truncated = x as i64;
    // Without a branch: the sign of `x` is often a coin toss (cell coordinates of a map whose
    // origin is inside it).
    truncated.saturating_sub(i64::from((truncated as f64) > x))
}

/// Wraps an angle to (-pi, pi] [rad]; non-finite input stays non-finite.
pub fn wrap_angle(angle_rad: f64) -> f64 {
    if !angle_rad.is_finite() {
        return angle_rad;
    }
    // `rem_euclid` (a libm `fmod`) only for angles more than a turn out: within one turn of the
    // range its value is the shifted angle itself, or that angle less or plus one turn (exact,
    // as `fmod` is: Sterbenz's lemma for the difference, the same addition for the sum).
    let shifted = angle_rad + PI;
    let turn = 2.0 * PI;
    let reduced = if (0.0..turn).contains(&shifted) {
        shifted
    } else if (turn..2.0 * turn).contains(&shifted) {
        shifted - turn
    } else if shifted < 0.0 && shifted > -turn {
        shifted + turn
    } else {
        shifted.rem_euclid(turn)
    };
    let wrapped = reduced - PI;
    if wrapped <= -PI {
        wrapped + 2.0 * PI
    } else {
        wrapped
    }
}

/// The signed smallest difference `a - b` of two angles [rad], in (-pi, pi].
pub fn angle_diff(a_rad: f64, b_rad: f64) -> f64 {
    wrap_angle(a_rad - b_rad)
}

/// `|angle_diff(a, b)|` [rad], in [0, pi]: the hot loops of matching and clustering compare angles
/// against tolerances millions of times per scan, and `rem_euclid` (a division) was a tenth of it.
/// NaN in, NaN out (so, like `angle_diff`, it never fails a `> tolerance` test).
pub fn angle_distance(a_rad: f64, b_rad: f64) -> f64 {
    let mut d = (a_rad - b_rad).abs();
    if d >= 2.0 * PI {
        // Only for inputs more than a turn apart.
        d %= 2.0 * PI;
    }
    if d > PI {
        2.0 * PI - d
    } else {
        d
    }
}

/// Keeps the first point of each square cell of side `cell_m` (KISS-ICP's voxel filter), in input
/// order; `cell_m <= 0` keeps every point.
pub fn voxel_filter(
    points: impl IntoIterator<Item = Point2<f64>>,
    cell_m: f64,
) -> Vec<Point2<f64>> {
    let mut seen = std::collections::HashSet::new();
    points
        .into_iter()
        .filter(|p| {
            cell_m <= 0.0 || seen.insert((floor_i64(p.x / cell_m), floor_i64(p.y / cell_m)))
        })
        .collect()
}

/// [`fit_rigid_weighted`] for two equally weighted pairs, without a transcendental function: the
/// rotation turns `source[1] - source[0]` onto `target[1] - target[0]`, its cosine and sine read off
/// their dot and cross products, and the centroids fix the translation. The keypoint-pair matcher
/// fits 10-40k of these per scan; `atan2` and two `sin_cos` each were a tenth of its time. `None`
/// when either pair's points coincide.
pub fn fit_rigid_pair(source: &[Point2<f64>; 2], target: &[Point2<f64>; 2]) -> Option<Pose2> {
    let u = source[1] - source[0];
    let v = target[1] - target[0];
    let (dot, cross) = (u.dot(&v), u.perp(&v));
    let norm = (dot * dot + cross * cross).sqrt();
    if !norm.is_finite() || norm <= 1e-12 {
        return None;
    }
    let rotation = nalgebra::UnitComplex::from_cos_sin_unchecked(dot / norm, cross / norm);
    let mean_source = nalgebra::center(&source[0], &source[1]);
    let mean_target = nalgebra::center(&target[0], &target[1]);
    let translation = mean_target.coords - rotation * mean_source.coords;
    Some(Isometry2::from_parts(translation.into(), rotation))
}

/// Translation [m] and absolute rotation [rad] between two poses of the same frames.
pub fn pose_error(estimate: &Pose2, truth: &Pose2) -> (f64, f64) {
    let translation = (estimate.translation.vector - truth.translation.vector).norm();
    let rotation = angle_diff(heading(estimate), heading(truth)).abs();
    (translation, rotation)
}

/// Closed-form weighted least-squares rigid fit (2D Kabsch/Umeyama without scale): the pose
/// `target_from_source` minimising `sum w_i |target_i - T source_i|^2`. Returns `None` when fewer than
/// two pairs carry weight or the points are degenerate (all coincident).
pub fn fit_rigid_weighted(
    source: &[Point2<f64>],
    target: &[Point2<f64>],
    weights: &[f64],
) -> Option<Pose2> {
    if source.len() != target.len() || source.len() != weights.len() || source.len() < 2 {
        return None;
    }
    let total: f64 = weights.iter().filter(|w| w.is_finite() && **w > 0.0).sum();
    if total <= 0.0 {
        return None;
    }
    let mut mean_source = Vector2::zeros();
    let mut mean_target = Vector2::zeros();
    for ((s, t), &w) in source.iter().zip(target).zip(weights) {
        if w.is_finite() && w > 0.0 {
            mean_source += s.coords * w;
            mean_target += t.coords * w;
        }
    }
    mean_source /= total;
    mean_target /= total;
    // Cross-covariance terms: the optimal angle is atan2(sum w (s x t), sum w (s . t)).
    let (mut dot, mut cross) = (0.0, 0.0);
    for ((s, t), &w) in source.iter().zip(target).zip(weights) {
        if w.is_finite() && w > 0.0 {
            let a = s.coords - mean_source;
            let b = t.coords - mean_target;
            dot += w * a.dot(&b);
            cross += w * (a.x * b.y - a.y * b.x);
        }
    }
    if dot.abs() < 1e-12 && cross.abs() < 1e-12 {
        return None;
    }
    let theta = cross.atan2(dot);
    let rotation = nalgebra::Rotation2::new(theta);
    let translation = mean_target - rotation * mean_source;
    Some(Isometry2::new(translation, theta))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn wrap_angle_keeps_half_open_interval() {
        assert!((wrap_angle(PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        assert!((wrap_angle(-7.0) - (-7.0 + 2.0 * PI)).abs() < 1e-12);
        assert!((angle_diff(3.1, -3.1) - (6.2 - 2.0 * PI)).abs() < 1e-12);
        assert!(wrap_angle(f64::NAN).is_nan());
    }

    #[test]
    fn wrap_angle_is_the_remainder_formula_bit_for_bit() {
        let reference = |a: f64| {
            if !a.is_finite() {
                return a;
            }
            let wrapped = (a + PI).rem_euclid(2.0 * PI) - PI;
            if wrapped <= -PI {
                wrapped + 2.0 * PI
            } else {
                wrapped
            }
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
        let mut angles: Vec<f64> = (0..100_000)
            .map(|k| {
                let span = [4.0, 8.0, 13.0, 40.0, 1e6][k % 5];
                rng.random_range(-span..span)
            })
            .collect();
        // The turns' borders and their neighbours, where the shortcuts start and end.
        for k in -5..=5 {
            let border = k as f64 * PI;
            for x in [border, border - 1e-15, border + 1e-15] {
                angles.extend([x, x.next_up(), x.next_down()]);
            }
        }
        angles.extend([0.0, -0.0, f64::INFINITY, f64::NEG_INFINITY, 1e300, -1e300]);
        for a in angles {
            assert_eq!(wrap_angle(a).to_bits(), reference(a).to_bits(), "{a}");
        }
    }

    #[test]
    fn floor_i64_is_floor_then_cast() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut values: Vec<f64> = (0..10_000).map(|_| rng.random_range(-1e4..1e4)).collect();
        values.extend([
            0.0,
            -0.0,
            1.0,
            -1.0,
            0.5,
            -0.5,
            1e-300,
            -1e-300,
            2.5e15,
            -2.5e15,
            1e300,
            -1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
            f64::MIN_POSITIVE,
            -f64::MIN_POSITIVE,
        ]);
        for x in values {
            assert_eq!(floor_i64(x), x.floor() as i64, "{x}");
        }
    }

    #[test]
    fn angle_distance_is_the_absolute_wrapped_difference() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..10_000 {
            let a = rng.random_range(-20.0..20.0);
            let b = rng.random_range(-20.0..20.0);
            let expected = angle_diff(a, b).abs();
            assert!((angle_distance(a, b) - expected).abs() < 1e-9, "{a} {b}");
        }
        assert!((angle_distance(3.1, -3.1) - (2.0 * PI - 6.2)).abs() < 1e-12);
        assert_eq!(angle_distance(1.0, 1.0), 0.0);
        assert!((angle_distance(PI, -PI)).abs() < 1e-12);
        assert!(angle_distance(f64::NAN, 0.0).is_nan());
    }

    #[test]
    fn voxel_filter_keeps_the_first_point_per_cell() {
        let points = [
            Point2::new(0.05, 0.05),
            Point2::new(0.15, 0.1),
            Point2::new(0.25, 0.1),
            Point2::new(-0.05, 0.1),
        ];
        assert_eq!(
            voxel_filter(points, 0.2),
            vec![points[0], points[2], points[3]]
        );
        assert_eq!(voxel_filter(points, 0.0), points.to_vec());
    }

    #[test]
    fn rigid_fit_recovers_known_transform() {
        let map_from_scan = pose2(2.0, -1.5, 2.5);
        let source: Vec<Point2<f64>> = (0..10)
            .map(|i| Point2::new((i as f64 * 0.7).sin() * 3.0, i as f64 * 0.4 - 1.0))
            .collect();
        let target: Vec<Point2<f64>> = source.iter().map(|p| map_from_scan * p).collect();
        let weights = vec![1.0; source.len()];
        let fit = fit_rigid_weighted(&source, &target, &weights).unwrap();
        let (dt, dr) = pose_error(&fit, &map_from_scan);
        assert!(dt < 1e-9 && dr < 1e-9, "{dt} {dr}");
    }

    #[test]
    fn pair_fit_is_the_weighted_fit_of_two_points() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
        for _ in 0..1000 {
            let truth = pose2(
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
                rng.random_range(-3.2..3.2),
            );
            let source = [0, 1]
                .map(|_| Point2::new(rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0)));
            // Noisy targets: the two fits must agree on the least-squares answer, not only on exact data.
            let target = source.map(|p| {
                truth * p + Vector2::new(rng.random_range(-0.2..0.2), rng.random_range(-0.2..0.2))
            });
            let (Some(pair), Some(general)) = (
                fit_rigid_pair(&source, &target),
                fit_rigid_weighted(&source, &target, &[1.0, 1.0]),
            ) else {
                panic!("degenerate draw {source:?}");
            };
            let (dt, dr) = pose_error(&pair, &general);
            assert!(dt < 1e-9 && dr < 1e-12, "{dt} {dr}");
        }
        let p = Point2::new(1.0, 2.0);
        assert!(fit_rigid_pair(&[p, p], &[p, Point2::new(3.0, 2.0)]).is_none());
        assert!(fit_rigid_pair(&[p, Point2::new(3.0, 2.0)], &[p, p]).is_none());
    }

    #[test]
    fn rigid_fit_ignores_zero_weight_outlier() {
        let truth = pose2(-0.3, 0.8, -1.0);
        let source = vec![
            Point2::new(0.0, 0.0),
            Point2::new(1.0, 0.0),
            Point2::new(0.0, 2.0),
            Point2::new(5.0, 5.0),
        ];
        let mut target: Vec<Point2<f64>> = source.iter().map(|p| truth * p).collect();
        target[3] = Point2::new(100.0, -40.0);
        let fit = fit_rigid_weighted(&source, &target, &[1.0, 1.0, 1.0, 0.0]).unwrap();
        let (dt, dr) = pose_error(&fit, &truth);
        assert!(dt < 1e-9 && dr < 1e-9);
        assert!(fit_rigid_weighted(&source[..1], &target[..1], &[1.0]).is_none());
    }
}
