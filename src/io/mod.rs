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

/// A stream of scans read from a file, one at a time.
pub type ScanStream = Box<dyn Iterator<Item = Result<ScanRecord, crate::ReadError>> + Send>;

/// What kind of scan source a path is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScanSourceKind {
    /// A ROS 2 bag directory or a bare `.mcap` file.
    RosBag,
    /// A CARMEN log (`.clf`, `.log`, optionally gzipped).
    Carmen,
}

/// Tells a ROS 2 bag from a CARMEN log by the path (a directory with metadata.yaml or `.mcap` is a bag;
/// anything else is read as CARMEN, which detects gzip by its magic bytes).
pub fn scan_source_kind(path: &std::path::Path) -> ScanSourceKind {
    if rosbag::is_bag(path) {
        ScanSourceKind::RosBag
    } else {
        ScanSourceKind::Carmen
    }
}

/// Opens the laser scans of a ROS 2 bag (`topic` chooses; default the only LaserScan topic) or of a
/// CARMEN log (`topic` must be `None`).
pub fn open_scans(
    path: &std::path::Path,
    topic: Option<&str>,
) -> Result<ScanStream, crate::ReadError> {
    match scan_source_kind(path) {
        ScanSourceKind::RosBag => Ok(Box::new(rosbag::open_laser_scans(path, topic)?)),
        ScanSourceKind::Carmen => {
            if let Some(topic) = topic {
                return Err(crate::ReadError::new(
                    path,
                    crate::ReadErrorKind::InvalidValue {
                        key: "topic".into(),
                        message: format!("`{topic}` given, but a CARMEN log has no topics"),
                    },
                ));
            }
            Ok(Box::new(carmen::open_laser_scans(path)?))
        }
    }
}

/// Opens the odometry of a ROS 2 bag (`nav_msgs/msg/Odometry`, `topic` chooses) or a CARMEN log
/// (its ODOM lines).
pub fn read_odometry(
    path: &std::path::Path,
    topic: Option<&str>,
) -> Result<Vec<OdometryRecord>, crate::ReadError> {
    match scan_source_kind(path) {
        ScanSourceKind::RosBag => rosbag::read_odometry(path, topic),
        ScanSourceKind::Carmen => carmen::read_odometry(path),
    }
}
