//! Everything that touches files: map_server maps, ROS 2 bags, CARMEN logs. The rest of the crate sees
//! only [`Scan`], [`OccupancyGrid`](crate::map::OccupancyGrid) and poses.

pub mod carmen;
pub mod map_server;
pub mod png;
pub mod rosbag;
pub mod rosbag_writer;

use crate::geometry::Pose2;
use crate::scan::Scan;

/// One laser scan as a file holds it, with the poses the file recorded next to it.
///
/// The localizer sees only `scan`; the poses are for map building (corrected logs), odometry-driven
/// filters and evaluation, never for localization.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanRecord {
    /// 0-based position among the laser scans of the file (the EVAL.md `index`).
    pub index: usize,
    /// The scan itself.
    pub scan: Scan,
    /// The laser pose written beside the scan (CARMEN FLASER `x y theta`): the corrected map-frame pose
    /// in a corrected log, odometry in a raw one. `None` for bags.
    pub logged_pose: Option<Pose2>,
    /// The odometry pose written beside the scan (CARMEN FLASER `odom_x odom_y odom_theta`).
    pub odom_pose: Option<Pose2>,
}

/// One odometry reading: the pose of the robot in the odometry frame at a time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryRecord {
    /// Time [s].
    pub stamp_s: f64,
    /// `odom_from_base`: the robot pose in the odometry frame.
    pub odom_from_base: Pose2,
}
