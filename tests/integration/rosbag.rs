//! ROS 2 bag reader: the two real bags, the case bags, hand-built MCAP files in every layout, CDR in
//! both byte orders, one test per bad input, and fuzzing for panics.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use cifloc::io::rosbag::{
    bag_info, decode_laser_scan, decode_odometry, is_bag, open_laser_scans, read_odometry,
    LASER_SCAN_TYPE, ODOMETRY_TYPE,
};
use cifloc::io::ScanRecord;
use cifloc::{ReadError, ReadErrorKind};
use mcap::records::MessageHeader;
use mcap::{Compression, WriteOptions};
use proptest::prelude::*;

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data");

fn data(rel: &str) -> PathBuf {
    Path::new(DATA).join(rel)
}

fn intel_dir() -> PathBuf {
    data("rosbag2/intel_ros2")
}

fn csail_dir() -> PathBuf {
    data("rosbag2/csail_ros2")
}

fn read_all(path: &Path, topic: Option<&str>) -> Result<Vec<ScanRecord>, ReadError> {
    open_laser_scans(path, topic)?.collect()
}

/// `topics_with_message_count` and `message_count` of a rosbag2 metadata.yaml.
fn metadata_counts(dir: &Path) -> (u64, BTreeMap<String, (String, u64)>) {
    let text = std::fs::read_to_string(dir.join("metadata.yaml")).unwrap();
    let docs = yaml_rust2::YamlLoader::load_from_str(&text).unwrap();
    let info = &docs[0]["rosbag2_bagfile_information"];
    let total = info["message_count"].as_i64().unwrap() as u64;
    let mut topics = BTreeMap::new();
    if let Some(list) = info["topics_with_message_count"].as_vec() {
        for t in list {
            let meta = &t["topic_metadata"];
            topics.insert(
                meta["name"].as_str().unwrap().to_string(),
                (
                    meta["type"].as_str().unwrap().to_string(),
                    t["message_count"].as_i64().unwrap() as u64,
                ),
            );
        }
    }
    (total, topics)
}

// ------------------------------------------------------------------------------------------
// Real bags
// ------------------------------------------------------------------------------------------

fn check_counts_against_metadata(dir: &Path, compression: &[&str]) {
    let (total, topics) = metadata_counts(dir);
    let info = bag_info(dir).unwrap();
    assert_eq!(info.message_count, total);
    assert_eq!(info.topics.len(), topics.len());
    for (name, (ty, count)) in &topics {
        let t = info.topic(name).unwrap_or_else(|| panic!("topic {name}"));
        assert_eq!(&t.message_type, ty, "{name}");
        assert_eq!(t.message_count, *count, "{name}");
        assert_eq!(t.message_encoding, "cdr");
        assert!(t.first_log_time_ns <= t.last_log_time_ns);
    }
    assert_eq!(info.compression, compression);
    assert_eq!(info.files.len(), 1);
    // Span: metadata gives the start and the duration in ns.
    let text = std::fs::read_to_string(dir.join("metadata.yaml")).unwrap();
    let docs = yaml_rust2::YamlLoader::load_from_str(&text).unwrap();
    let meta = &docs[0]["rosbag2_bagfile_information"];
    let start = meta["starting_time"]["nanoseconds_since_epoch"]
        .as_i64()
        .unwrap() as u64;
    let duration = meta["duration"]["nanoseconds"].as_i64().unwrap() as u64;
    assert_eq!(info.start_ns, Some(start));
    assert_eq!(info.end_ns, Some(start + duration));
    assert!((info.duration_s() - duration as f64 * 1e-9).abs() < 1e-6);
}

#[test]
fn intel_bag_info_counts_equal_metadata() {
    check_counts_against_metadata(&intel_dir(), &["zstd"]);
    let info = bag_info(&intel_dir()).unwrap();
    assert_eq!(info.topic("/scan").unwrap().message_count, 13631);
    assert_eq!(info.topic("/odom").unwrap().message_count, 26915);
}

#[test]
fn csail_bag_info_counts_equal_metadata() {
    check_counts_against_metadata(&csail_dir(), &["none"]);
    let info = bag_info(&csail_dir()).unwrap();
    assert_eq!(info.topic("/scan").unwrap().message_count, 1988);
    assert_eq!(info.topic("/tf_static").unwrap().message_count, 1);
}

/// The first FLASER line of the CARMEN log of the same run: (timestamp, ranges).
fn first_flaser(clf: &Path) -> (f64, Vec<f64>) {
    let text = std::fs::read_to_string(clf).unwrap();
    let line = text.lines().find(|l| l.starts_with("FLASER ")).unwrap();
    let fields: Vec<&str> = line.split_whitespace().collect();
    let n: usize = fields[1].parse().unwrap();
    let ranges = fields[2..2 + n]
        .iter()
        .map(|f| f.parse().unwrap())
        .collect();
    // After the ranges: x y theta odom_x odom_y odom_theta timestamp host logger_timestamp.
    let stamp = fields[2 + n + 6].parse().unwrap();
    (stamp, ranges)
}

#[test]
fn intel_scans_match_source_md_and_the_carmen_log() {
    let scans = read_all(&intel_dir(), None).unwrap();
    assert_eq!(scans.len(), 13631);
    for (i, r) in scans.iter().enumerate() {
        assert_eq!(r.index, i);
        assert!(r.logged_pose.is_none() && r.odom_pose.is_none());
        let s = &r.scan;
        assert_eq!(s.ranges_m.len(), 180);
        assert!((s.angle_min_rad - (-1.5707964)).abs() < 1e-6);
        assert!((s.angle_increment_rad - 0.0175508).abs() < 1e-6);
        assert!((s.angle_increment_rad - std::f64::consts::PI / 179.0).abs() < 1e-6);
        assert!((s.range_min_m - 0.1).abs() < 1e-6);
        assert_eq!(s.range_max_m, 80.0);
        if i > 0 {
            assert!(s.stamp_s >= scans[i - 1].scan.stamp_s);
        }
    }
    // No-return beams carry 81.83, above range_max (SOURCE.md).
    assert!(scans
        .iter()
        .any(|r| r.scan.ranges_m.iter().any(|&x| (x - 81.83).abs() < 1e-3)));
    // The same run as intel.clf: first stamp and ranges agree with the first FLASER.
    let (stamp, ranges) = first_flaser(&data("slam-benchmark/intel.clf"));
    let first = &scans[0].scan;
    assert!((first.stamp_s - stamp).abs() < 1e-5, "{}", first.stamp_s);
    assert!((first.stamp_s - 976052857.33753).abs() < 1e-5);
    assert_eq!(first.ranges_m.len(), ranges.len());
    for (a, b) in first.ranges_m.iter().zip(&ranges) {
        assert!((*a as f64 - b).abs() < 1e-4, "{a} vs {b}");
    }
    // The stamp lies within the bag's log-time span (Dec 2000).
    let info = bag_info(&intel_dir()).unwrap();
    let scan_topic = info.topic("/scan").unwrap();
    let first_log = scan_topic.first_log_time_ns.unwrap() as f64 * 1e-9;
    assert!((first.stamp_s - first_log).abs() < 1.0);
}

#[test]
fn csail_scans_have_361_beams_at_half_degrees() {
    let scans = read_all(&csail_dir(), None).unwrap();
    assert_eq!(scans.len(), 1988);
    for r in &scans {
        assert_eq!(r.scan.ranges_m.len(), 361);
        assert!((r.scan.angle_increment_rad - std::f64::consts::PI / 360.0).abs() < 1e-6);
        assert!((r.scan.angle_increment_rad - 0.0087266).abs() < 1e-6);
    }
    let (stamp, ranges) = first_flaser(&data("slam-benchmark/mit-csail.clf"));
    assert!((scans[0].scan.stamp_s - stamp).abs() < 1e-5);
    for (a, b) in scans[0].scan.ranges_m.iter().zip(&ranges) {
        assert!((*a as f64 - b).abs() < 1e-4, "{a} vs {b}");
    }
    // Explicit topic gives the same.
    let explicit = read_all(&csail_dir(), Some("/scan")).unwrap();
    assert_eq!(explicit, scans);
}

#[test]
fn bag_directory_and_bare_mcap_give_the_same_scans() {
    for (dir, file) in [
        (intel_dir(), "intel_ros2.mcap"),
        (csail_dir(), "csail_ros2.mcap"),
    ] {
        assert!(is_bag(&dir));
        assert!(is_bag(&dir.join(file)));
        let from_dir = read_all(&dir, None).unwrap();
        let from_file = read_all(&dir.join(file), None).unwrap();
        assert_eq!(from_dir, from_file);
    }
    assert!(!is_bag(&data("slam-benchmark/intel.clf")));
    assert!(!is_bag(&data("rosbag2")));
}

#[test]
fn case_bags_with_minimal_metadata() {
    let intel = data("cases/intel/queries_ros2");
    let scans = read_all(&intel, None).unwrap();
    assert_eq!(scans.len(), 455);
    let (total, _) = metadata_counts(&intel);
    assert_eq!(bag_info(&intel).unwrap().message_count, total);

    let aces = data("cases/aces/queries_ros2");
    let case: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data("cases/aces/case.json")).unwrap())
            .unwrap();
    let queries = case["queries"].as_u64().unwrap() as usize;
    let scans = read_all(&aces, None).unwrap();
    assert_eq!(scans.len(), queries);
    let (total, _) = metadata_counts(&aces);
    assert_eq!(bag_info(&aces).unwrap().message_count, total);
    assert!(scans.iter().enumerate().all(|(i, r)| r.index == i));
}

// ------------------------------------------------------------------------------------------
// Odometry
// ------------------------------------------------------------------------------------------

/// The first `/odom` payload of the intel bag, found with the `mcap` crate's own reader.
fn first_raw_odom() -> Vec<u8> {
    let bytes = std::fs::read(intel_dir().join("intel_ros2.mcap")).unwrap();
    let stream = mcap::MessageStream::new(&bytes).unwrap();
    for message in stream {
        let message = message.unwrap();
        if message.channel.topic == "/odom" {
            return message.data.into_owned();
        }
    }
    panic!("no /odom message");
}

#[test]
fn intel_odometry_counts_and_values() {
    let odom = read_odometry(&intel_dir(), None).unwrap();
    assert_eq!(odom.len(), 26915);
    assert_eq!(
        odom.len() as u64,
        metadata_counts(&intel_dir()).1["/odom"].1
    );
    assert!(odom
        .iter()
        .all(|o| o.odom_from_base.rotation.angle().is_finite()));
    assert_eq!(read_odometry(&intel_dir(), Some("/odom")).unwrap(), odom);

    // Decode the first message by hand: little-endian CDR, fields at fixed places after the
    // frame ids, doubles 8-aligned relative to the byte after the 4-byte header.
    let raw = first_raw_odom();
    assert_eq!(&raw[..2], &[0, 1], "little-endian CDR");
    let body = &raw[4..];
    let u32_at = |at: usize| u32::from_le_bytes(body[at..at + 4].try_into().unwrap());
    let f64_at = |at: usize| f64::from_le_bytes(body[at..at + 8].try_into().unwrap());
    let sec = u32_at(0) as f64;
    let nanosec = u32_at(4) as f64;
    let frame_len = u32_at(8) as usize;
    let mut at = 12 + frame_len;
    at = at.div_ceil(4) * 4;
    let child_len = u32_at(at) as usize;
    at += 4 + child_len;
    at = at.div_ceil(8) * 8;
    let (x, y) = (f64_at(at), f64_at(at + 8));
    let (qz, qw) = (f64_at(at + 40), f64_at(at + 48));
    let first = odom[0];
    assert!((first.stamp_s - (sec + nanosec * 1e-9)).abs() < 1e-9);
    assert_eq!(first.odom_from_base.translation.x, x);
    assert_eq!(first.odom_from_base.translation.y, y);
    let yaw = 2.0 * qz.atan2(qw);
    assert!((first.odom_from_base.rotation.angle() - yaw).abs() < 1e-9);
    // And against the CARMEN log of the same run: first ODOM is 0 0 -0.002458 at 976052857.337284.
    assert!((first.stamp_s - 976052857.337284).abs() < 1e-5);
    assert!(x.abs() < 1e-9 && y.abs() < 1e-9);
    assert!((first.odom_from_base.rotation.angle() - (-0.002458)).abs() < 1e-5);
}

// ------------------------------------------------------------------------------------------
// CDR encoding for hand-built messages
// ------------------------------------------------------------------------------------------

/// A minimal XCDR1 writer, alignment relative to the byte after the encapsulation header.
struct Enc {
    big: bool,
    buf: Vec<u8>,
}

impl Enc {
    fn new(big: bool) -> Self {
        Enc {
            big,
            buf: vec![0, if big { 0 } else { 1 }, 0, 0],
        }
    }
    fn align(&mut self, n: usize) {
        while !(self.buf.len() - 4).is_multiple_of(n) {
            self.buf.push(0);
        }
    }
    fn u32(&mut self, v: u32) {
        self.align(4);
        let b = if self.big {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        };
        self.buf.extend(b);
    }
    fn f32(&mut self, v: f32) {
        self.u32(v.to_bits());
    }
    fn f64(&mut self, v: f64) {
        self.align(8);
        let b = if self.big {
            v.to_bits().to_be_bytes()
        } else {
            v.to_bits().to_le_bytes()
        };
        self.buf.extend(b);
    }
    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend(s.as_bytes());
        self.buf.push(0);
    }
}

#[derive(Clone, Copy)]
struct ScanMsg<'a> {
    sec: i32,
    nanosec: u32,
    frame: &'a str,
    angle_min: f32,
    angle_increment: f32,
    range_min: f32,
    range_max: f32,
    ranges: &'a [f32],
    intensities: &'a [f32],
}

fn encode_scan(m: &ScanMsg, big: bool) -> Vec<u8> {
    let mut e = Enc::new(big);
    e.u32(m.sec as u32);
    e.u32(m.nanosec);
    e.string(m.frame);
    e.f32(m.angle_min);
    e.f32(m.angle_min + m.angle_increment * (m.ranges.len().max(1) - 1) as f32);
    e.f32(m.angle_increment);
    e.f32(0.0);
    e.f32(0.1);
    e.f32(m.range_min);
    e.f32(m.range_max);
    e.u32(m.ranges.len() as u32);
    for &r in m.ranges {
        e.f32(r);
    }
    e.u32(m.intensities.len() as u32);
    for &r in m.intensities {
        e.f32(r);
    }
    e.buf
}

fn encode_odom(sec: i32, nanosec: u32, x: f64, y: f64, yaw: f64, big: bool) -> Vec<u8> {
    let mut e = Enc::new(big);
    e.u32(sec as u32);
    e.u32(nanosec);
    e.string("odom");
    e.string("base_link");
    for v in [x, y, 0.0, 0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()] {
        e.f64(v);
    }
    for i in 0..36 {
        e.f64(i as f64);
    }
    for v in [0.5, 0.0, 0.0, 0.0, 0.0, 0.1] {
        e.f64(v);
    }
    for i in 0..36 {
        e.f64(-(i as f64));
    }
    e.buf
}

fn scan_msg(i: usize, ranges: &[f32]) -> ScanMsg<'_> {
    ScanMsg {
        sec: 1_000 + i as i32,
        nanosec: 250_000_000,
        frame: "laser",
        angle_min: -1.0,
        angle_increment: 0.25,
        range_min: 0.05,
        range_max: 30.0,
        ranges,
        intensities: &[],
    }
}

#[test]
fn cdr_both_byte_orders_decode_to_the_same_values() {
    let ranges = [1.0, 2.5, f32::INFINITY, 0.01, 29.0];
    let m = ScanMsg {
        frame: "base_laser_link_odd", // odd length, so the floats after it need padding
        intensities: &[7.0, 8.0],
        ..scan_msg(3, &ranges)
    };
    let le = decode_laser_scan(&encode_scan(&m, false)).unwrap();
    let be = decode_laser_scan(&encode_scan(&m, true)).unwrap();
    assert_eq!(le, be);
    assert_eq!(le.ranges_m, ranges.to_vec());
    assert!((le.stamp_s - 1003.25).abs() < 1e-9);
    assert_eq!(le.angle_min_rad, -1.0);
    assert_eq!(le.angle_increment_rad, 0.25);
    assert_eq!(le.range_min_m, 0.05f32 as f64);
    assert_eq!(le.range_max_m, 30.0);

    let le = decode_odometry(&encode_odom(5, 10, 1.5, -2.0, 2.0, false)).unwrap();
    let be = decode_odometry(&encode_odom(5, 10, 1.5, -2.0, 2.0, true)).unwrap();
    assert_eq!(le, be);
    assert!((le.stamp_s - 5.00000001).abs() < 1e-12);
    assert_eq!(le.odom_from_base.translation.x, 1.5);
    assert_eq!(le.odom_from_base.translation.y, -2.0);
    assert!((le.odom_from_base.rotation.angle() - 2.0).abs() < 1e-12);
    // Yaw past pi wraps.
    let wrapped = decode_odometry(&encode_odom(0, 0, 0.0, 0.0, 3.5, false)).unwrap();
    assert!(
        (wrapped.odom_from_base.rotation.angle() - (3.5 - 2.0 * std::f64::consts::PI)).abs()
            < 1e-12
    );
}

#[test]
fn cdr_bad_payloads_are_errors() {
    let ranges = [1.0f32; 4];
    let good = encode_scan(&scan_msg(0, &ranges), false);
    // Unknown encapsulation ids (PL_CDR, XCDR2, garbage).
    for id in [[0u8, 2], [0, 3], [0, 6], [1, 1], [0xff, 0xff]] {
        let mut bad = good.clone();
        bad[..2].copy_from_slice(&id);
        let err = decode_laser_scan(&bad).unwrap_err();
        assert!(
            matches!(err, ReadErrorKind::Cdr(ref m) if m.contains("encapsulation")),
            "{err}"
        );
    }
    // Every strict prefix is a truncated payload.
    for cut in 0..good.len() {
        assert!(
            matches!(decode_laser_scan(&good[..cut]), Err(ReadErrorKind::Cdr(_))),
            "cut at {cut}"
        );
    }
    let odom = encode_odom(1, 2, 3.0, 4.0, 0.5, true);
    for cut in 0..odom.len() {
        assert!(matches!(
            decode_odometry(&odom[..cut]),
            Err(ReadErrorKind::Cdr(_))
        ));
    }
    // A length prefix of 4 billion: an error, not an allocation.
    for big in [false, true] {
        let mut e = Enc::new(big);
        e.u32(1);
        e.u32(2);
        e.string("laser");
        for _ in 0..7 {
            e.f32(0.5);
        }
        e.u32(4_000_000_000);
        e.f32(1.0);
        let err = decode_laser_scan(&e.buf).unwrap_err();
        assert!(
            matches!(err, ReadErrorKind::Cdr(ref m) if m.contains("4000000000")),
            "{err}"
        );
        let mut e = Enc::new(big);
        e.u32(1);
        e.u32(2);
        e.u32(u32::MAX); // frame_id length
        let err = decode_laser_scan(&e.buf).unwrap_err();
        assert!(matches!(err, ReadErrorKind::Cdr(_)));
    }
}

// ------------------------------------------------------------------------------------------
// Hand-built MCAP files
// ------------------------------------------------------------------------------------------

/// (topic, schema name, payload, log time [ns]).
type Msg = (&'static str, &'static str, Vec<u8>, u64);

fn write_mcap(path: &Path, options: WriteOptions, messages: &[Msg]) {
    let mut buffer = Vec::new();
    {
        let mut writer = options.create(Cursor::new(&mut buffer)).unwrap();
        let mut channels: BTreeMap<&str, u16> = BTreeMap::new();
        for (sequence, (topic, schema, payload, log_time)) in messages.iter().enumerate() {
            let channel_id = match channels.get(topic) {
                Some(&id) => id,
                None => {
                    let schema_id = writer.add_schema(schema, "ros2msg", b"# text").unwrap();
                    let id = writer
                        .add_channel(schema_id, topic, "cdr", &BTreeMap::new())
                        .unwrap();
                    channels.insert(topic, id);
                    id
                }
            };
            writer
                .write_to_known_channel(
                    &MessageHeader {
                        channel_id,
                        sequence: sequence as u32,
                        log_time: *log_time,
                        publish_time: *log_time,
                    },
                    payload,
                )
                .unwrap();
        }
        writer.finish().unwrap();
    }
    std::fs::write(path, buffer).unwrap();
}

fn scan_messages(n: usize, first_log_ns: u64, big: bool) -> Vec<Msg> {
    let mut out = Vec::new();
    for i in 0..n {
        let ranges: Vec<f32> = (0..(5 + i % 3))
            .map(|k| (i * 10 + k) as f32 * 0.5)
            .collect();
        out.push((
            "/scan",
            LASER_SCAN_TYPE,
            encode_scan(&scan_msg(i, &ranges), big && i % 2 == 0),
            first_log_ns + i as u64 * 100,
        ));
        out.push((
            "/odom",
            ODOMETRY_TYPE,
            encode_odom(i as i32, 0, i as f64, 0.0, 0.1 * i as f64, big),
            first_log_ns + i as u64 * 100 + 50,
        ));
    }
    out
}

fn layouts() -> Vec<(&'static str, WriteOptions, Vec<&'static str>)> {
    vec![
        (
            "zstd",
            WriteOptions::new()
                .compression(Some(Compression::Zstd))
                .chunk_size(Some(300)),
            vec!["zstd"],
        ),
        (
            "lz4",
            WriteOptions::new()
                .compression(Some(Compression::Lz4))
                .chunk_size(Some(300)),
            vec!["lz4"],
        ),
        (
            "uncompressed_chunks",
            WriteOptions::new().compression(None).chunk_size(Some(300)),
            vec!["none"],
        ),
        (
            "no_chunks",
            WriteOptions::new().use_chunks(false).compression(None),
            vec![],
        ),
        (
            "zstd_no_summary",
            WriteOptions::new()
                .compression(Some(Compression::Zstd))
                .chunk_size(Some(300))
                .emit_summary_records(false)
                .emit_summary_offsets(false)
                .emit_message_indexes(false),
            vec!["zstd"],
        ),
        (
            "lz4_no_summary_one_chunk",
            WriteOptions::new()
                .compression(Some(Compression::Lz4))
                .emit_summary_records(false)
                .emit_summary_offsets(false),
            vec!["lz4"],
        ),
        (
            "no_chunks_no_summary",
            WriteOptions::new()
                .use_chunks(false)
                .compression(None)
                .emit_summary_records(false)
                .emit_summary_offsets(false),
            vec![],
        ),
    ]
}

#[test]
fn hand_built_mcaps_in_every_layout_read_back() {
    let dir = tempfile::tempdir().unwrap();
    let messages = scan_messages(12, 1_000_000_000, true);
    for (name, options, compression) in layouts() {
        let path = dir.path().join(format!("{name}.mcap"));
        write_mcap(&path, options, &messages);
        // Footer: opcode, length, summary_start, summary_offset_start, crc, end magic.
        let bytes = std::fs::read(&path).unwrap();
        let at = bytes.len() - 8 - 20;
        let summary_start = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap());
        assert_eq!(summary_start == 0, name.contains("no_summary"), "{name}");
        let scans = read_all(&path, None).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(scans.len(), 12, "{name}");
        for (i, r) in scans.iter().enumerate() {
            assert_eq!(r.index, i);
            let ranges: Vec<f32> = (0..(5 + i % 3))
                .map(|k| (i * 10 + k) as f32 * 0.5)
                .collect();
            assert_eq!(r.scan.ranges_m, ranges, "{name} scan {i}");
            assert!((r.scan.stamp_s - (1000.25 + i as f64)).abs() < 1e-9);
            assert_eq!(r.scan.angle_increment_rad, 0.25);
        }
        let odom = read_odometry(&path, None).unwrap();
        assert_eq!(odom.len(), 12, "{name}");
        assert!((odom[7].odom_from_base.rotation.angle() - 0.7).abs() < 1e-12);
        assert_eq!(odom[7].odom_from_base.translation.x, 7.0);
        let info = bag_info(&path).unwrap();
        assert_eq!(info.message_count, 24, "{name}");
        assert_eq!(info.topic("/scan").unwrap().message_count, 12);
        assert_eq!(info.topic("/odom").unwrap().message_type, ODOMETRY_TYPE);
        assert_eq!(info.start_ns, Some(1_000_000_000));
        assert_eq!(info.end_ns, Some(1_000_000_000 + 11 * 100 + 50));
        assert_eq!(info.compression, compression, "{name}");
    }
}

#[test]
fn multi_file_bag_directory_continues_indices_across_files() {
    let dir = tempfile::tempdir().unwrap();
    let all = scan_messages(10, 5_000, false);
    let (first, second) = all.split_at(8); // 4 scans + 4 odom, then 6 + 6
    write_mcap(
        &dir.path().join("run_0.mcap"),
        WriteOptions::new().compression(Some(Compression::Zstd)),
        first,
    );
    write_mcap(
        &dir.path().join("run_1.mcap"),
        WriteOptions::new().compression(Some(Compression::Lz4)),
        second,
    );
    std::fs::write(
        dir.path().join("metadata.yaml"),
        "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n  \
         relative_file_paths:\n  - run_0.mcap\n  - run_1.mcap\n  message_count: 20\n",
    )
    .unwrap();
    assert!(is_bag(dir.path()));
    let scans = read_all(dir.path(), None).unwrap();
    assert_eq!(scans.len(), 10);
    for (i, r) in scans.iter().enumerate() {
        assert_eq!(r.index, i);
        assert!((r.scan.stamp_s - (1000.25 + i as f64)).abs() < 1e-9);
    }
    let info = bag_info(dir.path()).unwrap();
    assert_eq!(info.files.len(), 2);
    assert!(info.files[0].ends_with("run_0.mcap") && info.files[1].ends_with("run_1.mcap"));
    assert_eq!(info.message_count, 20);
    assert_eq!(info.compression, vec!["lz4", "zstd"]);
    assert_eq!(read_odometry(dir.path(), None).unwrap().len(), 10);

    // The listed order is the reading order, not the alphabetical one.
    std::fs::write(
        dir.path().join("metadata.yaml"),
        "rosbag2_bagfile_information:\n  relative_file_paths: [run_1.mcap, run_0.mcap]\n",
    )
    .unwrap();
    let swapped = read_all(dir.path(), None).unwrap();
    assert!((swapped[0].scan.stamp_s - 1004.25).abs() < 1e-9);
    assert_eq!(swapped[6].index, 6);
    assert!((swapped[6].scan.stamp_s - 1000.25).abs() < 1e-9);
}

// ------------------------------------------------------------------------------------------
// Bad inputs: one test each, asserting the kind and that the error names the file
// ------------------------------------------------------------------------------------------

fn names(err: &ReadError, path: &Path) {
    assert_eq!(err.path, path, "{err}");
    assert!(err.to_string().starts_with(&path.display().to_string()));
    eprintln!("{err}");
}

#[test]
fn missing_path_is_not_found() {
    let path = data("rosbag2/no_such_bag");
    let err = open_laser_scans(&path, None).err().unwrap();
    assert!(matches!(err.kind, ReadErrorKind::NotFound));
    names(&err, &path);
    let path = data("rosbag2/no_such.mcap");
    let err = bag_info(&path).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::NotFound));
    names(&err, &path);
    let err = read_odometry(&path, None).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::NotFound));
}

#[test]
fn metadata_listing_a_missing_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let meta = dir.path().join("metadata.yaml");
    std::fs::write(
        &meta,
        "rosbag2_bagfile_information:\n  relative_file_paths:\n  - gone_0.mcap\n",
    )
    .unwrap();
    let err = open_laser_scans(dir.path(), None).err().unwrap();
    assert!(
        matches!(&err.kind, ReadErrorKind::MissingReferencedFile(p) if p.ends_with("gone_0.mcap")),
        "{err}"
    );
    names(&err, &meta);
    assert!(matches!(
        bag_info(dir.path()).unwrap_err().kind,
        ReadErrorKind::MissingReferencedFile(_)
    ));
}

#[test]
fn malformed_metadata_yaml() {
    let dir = tempfile::tempdir().unwrap();
    let meta = dir.path().join("metadata.yaml");
    std::fs::write(
        &meta,
        "rosbag2_bagfile_information:\n  relative_file_paths: [a.mcap\n  version: 5\n",
    )
    .unwrap();
    let err = open_laser_scans(dir.path(), None).err().unwrap();
    assert!(matches!(err.kind, ReadErrorKind::Yaml(_)), "{err}");
    assert!(matches!(err.location, Some(cifloc::Location::Line(_))));
    names(&err, &meta);

    // Parses, but is not a rosbag2 metadata file.
    std::fs::write(&meta, "hello: world\n").unwrap();
    let err = open_laser_scans(dir.path(), None).err().unwrap();
    assert!(matches!(
        err.kind,
        ReadErrorKind::MissingKey("rosbag2_bagfile_information")
    ));
    names(&err, &meta);
    std::fs::write(&meta, "rosbag2_bagfile_information:\n  version: 5\n").unwrap();
    let err = open_laser_scans(dir.path(), None).err().unwrap();
    assert!(matches!(
        err.kind,
        ReadErrorKind::MissingKey("relative_file_paths")
    ));
    std::fs::write(
        &meta,
        "rosbag2_bagfile_information:\n  relative_file_paths: 7\n",
    )
    .unwrap();
    let err = open_laser_scans(dir.path(), None).err().unwrap();
    assert!(
        matches!(err.kind, ReadErrorKind::InvalidValue { .. }),
        "{err}"
    );
    std::fs::write(
        &meta,
        "rosbag2_bagfile_information:\n  storage_identifier: sqlite3\n  relative_file_paths: [a.db3]\n",
    )
    .unwrap();
    let err = open_laser_scans(dir.path(), None).err().unwrap();
    assert!(matches!(err.kind, ReadErrorKind::UnknownFormat(_)), "{err}");
    names(&err, &meta);
    std::fs::write(&meta, "").unwrap();
    let err = open_laser_scans(dir.path(), None).err().unwrap();
    assert!(matches!(err.kind, ReadErrorKind::Empty));
    // A directory without metadata.yaml.
    std::fs::remove_file(&meta).unwrap();
    let err = open_laser_scans(dir.path(), None).err().unwrap();
    assert!(matches!(err.kind, ReadErrorKind::NotFound));
    names(&err, &meta);
}

#[test]
fn empty_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("empty.mcap");
    std::fs::write(&path, b"").unwrap();
    let err = open_laser_scans(&path, None).err().unwrap();
    assert!(matches!(err.kind, ReadErrorKind::Empty));
    names(&err, &path);
    let err = bag_info(&path).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::Empty));
    // An empty file inside a bag directory names that file.
    std::fs::write(
        dir.path().join("metadata.yaml"),
        "rosbag2_bagfile_information:\n  relative_file_paths: [empty.mcap]\n",
    )
    .unwrap();
    let err = open_laser_scans(dir.path(), None).err().unwrap();
    assert!(matches!(err.kind, ReadErrorKind::Empty));
    names(&err, &path);
}

#[test]
fn not_an_mcap_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("text.mcap");
    std::fs::write(&path, "FLASER 3 1 2 3\n".repeat(10)).unwrap();
    let err = open_laser_scans(&path, None).err().unwrap();
    assert!(matches!(err.kind, ReadErrorKind::Mcap(_)), "{err}");
    assert_eq!(err.location, Some(cifloc::Location::Byte(0)));
    names(&err, &path);
}

#[test]
fn truncated_real_mcap_is_an_error_during_iteration() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(intel_dir().join("intel_ros2.mcap")).unwrap();
    for (name, cut) in [("half", bytes.len() / 2), ("tail", bytes.len() - 10)] {
        let path = dir.path().join(format!("{name}.mcap"));
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let mut ok = 0;
        let mut error = None;
        match open_laser_scans(&path, None) {
            Err(e) => error = Some(e),
            Ok(reader) => {
                for item in reader {
                    match item {
                        Ok(_) => ok += 1,
                        Err(e) => {
                            error = Some(e);
                            break;
                        }
                    }
                }
            }
        }
        let err = error.expect("a truncated file must give an error");
        assert!(matches!(err.kind, ReadErrorKind::Truncated(_)), "{err}");
        assert_eq!(err.location, Some(cifloc::Location::Byte(cut as u64)));
        names(&err, &path);
        assert!(ok < 13631 || name == "tail", "{name}: {ok}");
        let err = bag_info(&path).unwrap_err();
        assert!(matches!(err.kind, ReadErrorKind::Truncated(_)));
        let err = read_odometry(&path, None).unwrap_err();
        assert!(matches!(err.kind, ReadErrorKind::Truncated(_)));
    }
}

#[test]
fn wrong_schema_via_topic() {
    let err = open_laser_scans(&intel_dir(), Some("/odom")).err().unwrap();
    assert!(
        matches!(&err.kind, ReadErrorKind::WrongSchema { topic, expected, found }
            if topic == "/odom" && expected == LASER_SCAN_TYPE && found == ODOMETRY_TYPE),
        "{err}"
    );
    names(&err, &intel_dir());
    let err = read_odometry(&csail_dir(), Some("/tf")).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::WrongSchema { .. }));
    names(&err, &csail_dir());
}

#[test]
fn topic_not_found() {
    let err = open_laser_scans(&intel_dir(), Some("/base_scan"))
        .err()
        .unwrap();
    assert!(
        matches!(&err.kind, ReadErrorKind::TopicNotFound { topic, available }
            if topic == "/base_scan" && available == &["/scan".to_string()]),
        "{err}"
    );
    names(&err, &intel_dir());
    // No LaserScan topic at all: an empty list.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("odom_only.mcap");
    let odom: Vec<Msg> = scan_messages(3, 0, false)
        .into_iter()
        .filter(|m| m.0 == "/odom")
        .collect();
    write_mcap(&path, WriteOptions::new(), &odom);
    let err = open_laser_scans(&path, None).err().unwrap();
    assert!(
        matches!(&err.kind, ReadErrorKind::TopicNotFound { available, .. } if available.is_empty()),
        "{err}"
    );
    names(&err, &path);
}

#[test]
fn two_laser_topics_without_topic_is_ambiguous() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("two.mcap");
    let mut messages = scan_messages(4, 0, false);
    let extra: Vec<Msg> = messages
        .iter()
        .filter(|m| m.0 == "/scan")
        .map(|m| ("/scan_rear", m.1, m.2.clone(), m.3 + 1))
        .collect();
    messages.extend(extra);
    write_mcap(&path, WriteOptions::new(), &messages);
    let err = open_laser_scans(&path, None).err().unwrap();
    assert!(
        matches!(&err.kind, ReadErrorKind::AmbiguousTopic { message_type, available }
            if message_type == LASER_SCAN_TYPE && available.len() == 2),
        "{err}"
    );
    names(&err, &path);
    // Naming one works, with indices counting that topic only.
    let rear = read_all(&path, Some("/scan_rear")).unwrap();
    assert_eq!(rear.len(), 4);
    assert_eq!(rear[3].index, 3);
}

#[test]
fn bad_cdr_payload_inside_a_valid_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad_cdr.mcap");
    let mut messages = scan_messages(3, 0, false);
    messages[2].2[1] = 0x07; // second scan: unknown encapsulation id
    write_mcap(&path, WriteOptions::new().use_chunks(false), &messages);
    let items: Vec<_> = open_laser_scans(&path, None).unwrap().collect();
    assert_eq!(items.len(), 2, "stops after the error");
    assert!(items[0].is_ok());
    let err = items[1].as_ref().unwrap_err();
    assert!(
        matches!(&err.kind, ReadErrorKind::Cdr(m) if m.contains("message 1")),
        "{err}"
    );
    assert!(matches!(err.location, Some(cifloc::Location::Byte(b)) if b > 8));
    names(err, &path);
}

// ------------------------------------------------------------------------------------------
// Never panic
// ------------------------------------------------------------------------------------------

fn exercise(path: &Path) {
    if let Ok(reader) = open_laser_scans(path, None) {
        for item in reader.take(10_000) {
            if item.is_err() {
                break;
            }
        }
    }
    let _ = open_laser_scans(path, Some("/scan")).map(|r| r.count());
    let _ = read_odometry(path, None);
    let _ = bag_info(path);
}

/// One small valid file per layout, built once.
fn small_valid_mcaps() -> &'static [Vec<u8>] {
    static FILES: std::sync::OnceLock<Vec<Vec<u8>>> = std::sync::OnceLock::new();
    FILES.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let messages = scan_messages(3, 10, true);
        layouts()
            .into_iter()
            .map(|(name, options, _)| {
                let path = dir.path().join(format!("{name}.mcap"));
                write_mcap(&path, options, &messages);
                std::fs::read(&path).unwrap()
            })
            .collect()
    })
}

proptest! {
    // 256 cases each unless PROPTEST_CASES says otherwise.
    #![proptest_config(ProptestConfig { failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..2048), magic in any::<bool>()) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("fuzz.mcap");
        let mut content = if magic { mcap::MAGIC.to_vec() } else { Vec::new() };
        content.extend(bytes);
        std::fs::write(&path, content).unwrap();
        exercise(&path);
    }

    #[test]
    fn mutated_valid_mcaps_never_panic(
        which in 0usize..7usize,
        flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
        cut in proptest::option::of(any::<prop::sample::Index>()),
    ) {
        let mut bytes = small_valid_mcaps()[which].clone();
        for (at, value) in flips {
            let i = at.index(bytes.len());
            bytes[i] = value;
        }
        if let Some(cut) = cut {
            bytes.truncate(cut.index(bytes.len()));
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mutated.mcap");
        std::fs::write(&path, &bytes).unwrap();
        exercise(&path);
    }
}

#[test]
fn huge_lengths_in_records_do_not_allocate() {
    // A record whose length prefix claims 2^63 bytes, at top level and as a chunk.
    let dir = tempfile::tempdir().unwrap();
    for opcode in [0x01u8, 0x03, 0x06, 0x05, 0x0f, 0x02] {
        let path = dir.path().join(format!("huge_{opcode:02x}.mcap"));
        let mut bytes = mcap::MAGIC.to_vec();
        bytes.push(opcode);
        bytes.extend((1u64 << 63).to_le_bytes());
        bytes.extend([0u8; 64]);
        std::fs::write(&path, &bytes).unwrap();
        let err = bag_info(&path).unwrap_err();
        assert!(
            matches!(
                err.kind,
                ReadErrorKind::Truncated(_) | ReadErrorKind::Mcap(_)
            ),
            "{err}"
        );
        names(&err, &path);
    }
}

#[test]
fn deeply_nested_metadata_yaml_is_an_error_not_a_crash() {
    let dir = tempfile::tempdir().unwrap();
    let meta = dir.path().join("metadata.yaml");
    let text = format!(
        "rosbag2_bagfile_information:\n  relative_file_paths: {}\n",
        "[".repeat(200_000)
    );
    std::fs::write(&meta, text).unwrap();
    let err = open_laser_scans(dir.path(), None).err().unwrap();
    assert!(matches!(err.kind, ReadErrorKind::Yaml(_)), "{err}");
    names(&err, &meta);
}
