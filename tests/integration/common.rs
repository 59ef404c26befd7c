//! Helpers shared by the integration tests.

use std::path::PathBuf;

/// The shared data folder, beside the repository (`../shared/data`): the same relative place in a
/// developer's checkout and in CI's clean clone.
pub fn shared_data() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data"))
}

/// Asserts that an error's file path and its message both name the file.
pub fn assert_names_file(err: &cifloc::ReadError, file: &str) {
    assert!(
        err.path
            .to_string_lossy()
            .ends_with(file.trim_start_matches('/'))
            || err.path.to_string_lossy() == file,
        "error path {} does not name {file}",
        err.path.display()
    );
    assert!(
        err.to_string().contains(&*err.path.to_string_lossy()),
        "{err}"
    );
}

/// A wall segment of a simulated world [m].
pub type Segment = (nalgebra::Point2<f64>, nalgebra::Point2<f64>);

/// Range along the ray from `origin` in direction `angle` [rad] to the nearest segment, if any.
pub fn cast_ray(segments: &[Segment], origin: nalgebra::Point2<f64>, angle: f64) -> Option<f64> {
    let d = nalgebra::Vector2::new(angle.cos(), angle.sin());
    let mut best: Option<f64> = None;
    for (a, b) in segments {
        let e = b - a;
        let denom = d.x * e.y - d.y * e.x;
        if denom.abs() < 1e-12 {
            continue;
        }
        let w = a - origin;
        let t = (w.x * e.y - w.y * e.x) / denom;
        let s = (w.x * d.y - w.y * d.x) / denom;
        if t > 1e-9 && (0.0..=1.0).contains(&s) && best.is_none_or(|bt| t < bt) {
            best = Some(t);
        }
    }
    best
}
