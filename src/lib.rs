//! # cifloc: where am I, from one laser scan
//!
//! Global localization of a 2D laser scan in an occupancy-grid map with no initial guess, after
//! Nakamura & Wakita (T. SICE 51(5), 2015): congruence-transformation-invariant feature (CIF) descriptors
//! at scan keypoints, matched through triangles of keypoints, refined by descriptor-weighted ICP, checked
//! against free space, with an exhaustive branch-and-bound correlative search as the fallback.
//!
//! ## Conventions
//! - Units: metres, radians, seconds. Angles counter-clockwise, wrapped to (-pi, pi].
//! - Frames are named in variables, `b_from_a` maps points of frame `a` into frame `b`:
//!   `map_from_laser` is the answer the localizer gives.
//! - A scan follows ROS `sensor_msgs/msg/LaserScan`: beam `i` at `angle_min + i * angle_increment`.
//!   Ranges that are NaN, infinite, below `range_min` or above `range_max` are invalid beams (no hit).
//! - Grids follow ROS `nav_msgs/msg/OccupancyGrid`: row 0 at the bottom, -1 unknown, 0 free, 100 occupied.
//!
//! ## Layout
//! [`io`] is the only module that touches files; [`geometry`], [`scan`] and [`map`] hold the types the
//! stages pass; [`build_map`] ray-casts a corrected log into a grid. The pipeline, one stage a module:
//! [`resample`] (scan -> polylines) -> [`keypoints`] -> [`cif`] (descriptors) -> [`triangles`] (map
//! keypoints from virtual scans, triangle and pair matching -> hypotheses, from the matches whose
//! heading [`heading_prior`] allows) -> [`icp`] (weighted refinement) -> [`verify`] (scores and the
//! decision); [`bnb`] is the exhaustive fallback producing
//! candidates for the same ICP and verification; [`localizer`] builds the map side once
//! ([`localizer::MapIndex::build`]) and layers the paths per scan; [`eval`] scores answers as
//! `../shared/EVAL.md` says. [`mcl`] is the Monte Carlo Localization baseline the paper's claim is
//! measured against, and [`eval::mcl_compare`] runs the comparison of EVAL.md.
#![warn(missing_docs)]
// Units are written in brackets, `[m]`, `[rad]`, which rustdoc would otherwise read as links.
#![allow(rustdoc::broken_intra_doc_links)]

pub mod bnb;
pub mod build_map;
pub mod cif;
pub mod error;
pub mod eval;
pub mod geometry;
pub mod heading_prior;
pub mod huge_pages;
pub mod icp;
pub mod io;
pub mod keypoints;
pub mod localizer;
pub mod map;
pub mod mcl;
pub mod resample;
pub mod scan;
pub mod triangles;
pub mod verify;

/// A hint to fetch the cache line holding `value` (no effect on the program's results; a no-op
/// off x86-64).
#[inline(always)]
pub(crate) fn prefetch<T>(value: &T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch reads nothing into the program and cannot fault; the address is a
    // reference's.
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
            (value as *const T).cast::<i8>(),
        );
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = value;
}

pub use error::{ConfigError, Location, MapError, ReadError, ReadErrorKind, WriteError};
pub use geometry::Pose2;
pub use map::OccupancyGrid;
pub use scan::Scan;
