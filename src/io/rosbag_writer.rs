//! Writes laser scans (and odometry) as a ROS 2 bag: a directory with `metadata.yaml` and one MCAP
//! file, CDR little-endian messages, `ros2msg` schemas, zstd chunks, as `ros2 bag record -s mcap`
//! leaves it. Used to convert CARMEN logs for ROS 2 users and to make the repository's sample bag.

use crate::error::WriteError;
use crate::geometry::heading;
use crate::io::OdometryRecord;
use crate::scan::Scan;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// The `std_msgs/Header` and `builtin_interfaces/Time` sections both message definitions embed.
macro_rules! header_sections {
    () => {
        "\
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"
    };
}

const LASER_SCAN_DEFINITION: &str = concat!(
    "\
std_msgs/Header header
float32 angle_min
float32 angle_max
float32 angle_increment
float32 time_increment
float32 scan_time
float32 range_min
float32 range_max
float32[] ranges
float32[] intensities
",
    header_sections!()
);

const ODOMETRY_DEFINITION: &str = concat!(
    "\
std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
",
    header_sections!(),
    "\
================================================================================
MSG: geometry_msgs/PoseWithCovariance
geometry_msgs/Pose pose
float64[36] covariance
================================================================================
MSG: geometry_msgs/Pose
geometry_msgs/Point position
geometry_msgs/Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
================================================================================
MSG: geometry_msgs/TwistWithCovariance
geometry_msgs/Twist twist
float64[36] covariance
================================================================================
MSG: geometry_msgs/Twist
geometry_msgs/Vector3 linear
geometry_msgs/Vector3 angular
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"
);

/// Little-endian CDR with offsets aligned relative to the end of the 4-byte encapsulation header.
struct CdrWriter {
    bytes: Vec<u8>,
}

impl CdrWriter {
    fn new() -> Self {
        Self {
            bytes: vec![0x00, 0x01, 0x00, 0x00],
        }
    }
    fn align(&mut self, n: usize) {
        while !(self.bytes.len() - 4).is_multiple_of(n) {
            self.bytes.push(0);
        }
    }
    fn u32(&mut self, v: u32) {
        self.align(4);
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }
    fn i32(&mut self, v: i32) {
        self.align(4);
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.align(4);
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.align(8);
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }
    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.bytes.extend_from_slice(s.as_bytes());
        self.bytes.push(0);
    }
    fn header(&mut self, stamp_s: f64, frame_id: &str) {
        let sec = stamp_s.floor();
        let nanosec = ((stamp_s - sec) * 1e9).round().min(999_999_999.0);
        self.i32(sec as i32);
        self.u32(nanosec as u32);
        self.string(frame_id);
    }
}

/// CDR bytes of a `sensor_msgs/msg/LaserScan` for `scan` (no intensities).
pub fn encode_laser_scan(scan: &Scan, frame_id: &str) -> Vec<u8> {
    let mut w = CdrWriter::new();
    w.header(scan.stamp_s, frame_id);
    w.f32(scan.angle_min_rad as f32);
    w.f32(scan.angle_max_rad() as f32);
    w.f32(scan.angle_increment_rad as f32);
    w.f32(0.0);
    w.f32(0.0);
    w.f32(scan.range_min_m as f32);
    w.f32(scan.range_max_m as f32);
    w.u32(scan.ranges_m.len() as u32);
    for &r in &scan.ranges_m {
        w.f32(r);
    }
    w.u32(0);
    w.bytes
}

/// CDR bytes of a `nav_msgs/msg/Odometry` holding the pose of `odom` (zero twist and covariances).
pub fn encode_odometry(odom: &OdometryRecord, frame_id: &str, child_frame_id: &str) -> Vec<u8> {
    let mut w = CdrWriter::new();
    w.header(odom.stamp_s, frame_id);
    w.string(child_frame_id);
    let yaw = heading(&odom.odom_from_base);
    for v in [
        odom.odom_from_base.translation.x,
        odom.odom_from_base.translation.y,
        0.0,
        0.0,
        0.0,
        (yaw / 2.0).sin(),
        (yaw / 2.0).cos(),
    ] {
        w.f64(v);
    }
    for _ in 0..36 + 6 + 36 {
        w.f64(0.0);
    }
    w.bytes
}

/// Writes `scans` on `/scan` (frame `laser`) and `odometry` on `/odom` (frame `odom`, child
/// `base_link`) into the bag directory `dir` (created; must not hold a bag already). Log times are
/// the stamps. Returns the MCAP path.
pub fn write_bag(
    dir: &Path,
    scans: &[Scan],
    odometry: &[OdometryRecord],
) -> Result<PathBuf, WriteError> {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "bag".into());
    let mcap_path = dir.join(format!("{name}_0.mcap"));
    let fail = |path: &Path| {
        let path = path.to_path_buf();
        move |e: mcap::McapError| WriteError {
            path: path.clone(),
            source: std::io::Error::other(e.to_string()),
        }
    };
    fs::create_dir_all(dir).map_err(|source| WriteError {
        path: dir.to_path_buf(),
        source,
    })?;
    let file = fs::File::create(&mcap_path).map_err(|source| WriteError {
        path: mcap_path.clone(),
        source,
    })?;
    let mut writer = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .profile("ros2")
        .library("cifloc")
        .create(BufWriter::new(file))
        .map_err(fail(&mcap_path))?;
    let no_metadata = BTreeMap::new();
    let scan_schema = writer
        .add_schema(
            "sensor_msgs/msg/LaserScan",
            "ros2msg",
            LASER_SCAN_DEFINITION.as_bytes(),
        )
        .map_err(fail(&mcap_path))?;
    let scan_channel = writer
        .add_channel(scan_schema, "/scan", "cdr", &no_metadata)
        .map_err(fail(&mcap_path))?;
    let odom_channel = if odometry.is_empty() {
        None
    } else {
        let schema = writer
            .add_schema(
                "nav_msgs/msg/Odometry",
                "ros2msg",
                ODOMETRY_DEFINITION.as_bytes(),
            )
            .map_err(fail(&mcap_path))?;
        Some(
            writer
                .add_channel(schema, "/odom", "cdr", &no_metadata)
                .map_err(fail(&mcap_path))?,
        )
    };
    // Messages in log-time order, odometry before a scan of the same time.
    let mut messages: Vec<(u64, u8, usize)> = scans
        .iter()
        .enumerate()
        .map(|(i, s)| (to_ns(s.stamp_s), 1, i))
        .chain(
            odometry
                .iter()
                .enumerate()
                .map(|(i, o)| (to_ns(o.stamp_s), 0, i)),
        )
        .collect();
    messages.sort();
    let (mut scan_sequence, mut odom_sequence) = (0u32, 0u32);
    for &(log_time, kind, i) in &messages {
        let (channel_id, sequence, data) = if kind == 1 {
            scan_sequence += 1;
            (
                scan_channel,
                scan_sequence,
                encode_laser_scan(&scans[i], "laser"),
            )
        } else {
            odom_sequence += 1;
            let channel = odom_channel.unwrap_or(scan_channel);
            (
                channel,
                odom_sequence,
                encode_odometry(&odometry[i], "odom", "base_link"),
            )
        };
        writer
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id,
                    sequence,
                    log_time,
                    publish_time: log_time,
                },
                &data,
            )
            .map_err(fail(&mcap_path))?;
    }
    writer.finish().map_err(fail(&mcap_path))?;

    let start = messages.first().map_or(0, |m| m.0);
    let duration = messages.last().map_or(0, |m| m.0) - start;
    let mut yaml = String::new();
    let _ = writeln!(yaml, "rosbag2_bagfile_information:");
    let _ = writeln!(yaml, "  version: 5");
    let _ = writeln!(yaml, "  storage_identifier: mcap");
    let _ = writeln!(yaml, "  duration:\n    nanoseconds: {duration}");
    let _ = writeln!(
        yaml,
        "  starting_time:\n    nanoseconds_since_epoch: {start}"
    );
    let _ = writeln!(yaml, "  message_count: {}", messages.len());
    let _ = writeln!(yaml, "  topics_with_message_count:");
    let mut topics = vec![("/scan", "sensor_msgs/msg/LaserScan", scans.len())];
    if !odometry.is_empty() {
        topics.push(("/odom", "nav_msgs/msg/Odometry", odometry.len()));
    }
    for (topic, ty, count) in topics {
        let _ = writeln!(
            yaml,
            "    - topic_metadata:\n        name: {topic}\n        type: {ty}\n        serialization_format: cdr\n        offered_qos_profiles: \"\"\n      message_count: {count}"
        );
    }
    let _ = writeln!(yaml, "  compression_format: \"\"\n  compression_mode: \"\"");
    let file_name = mcap_path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let _ = writeln!(yaml, "  relative_file_paths:\n    - {file_name}");
    let _ = writeln!(
        yaml,
        "  files:\n    - path: {file_name}\n      starting_time:\n        nanoseconds_since_epoch: {start}\n      duration:\n        nanoseconds: {duration}\n      message_count: {}",
        messages.len()
    );
    let meta_path = dir.join("metadata.yaml");
    fs::write(&meta_path, yaml).map_err(|source| WriteError {
        path: meta_path,
        source,
    })?;
    Ok(mcap_path)
}

fn to_ns(stamp_s: f64) -> u64 {
    (stamp_s.max(0.0) * 1e9).round() as u64
}
