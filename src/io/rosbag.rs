//! ROS 2 bags in MCAP storage: `sensor_msgs/msg/LaserScan` and `nav_msgs/msg/Odometry` in CDR.
//!
//! A bag is either a directory holding `metadata.yaml` and the `.mcap` files it lists (read in the
//! listed order), or a bare `.mcap` file. Files are streamed record by record through
//! [`mcap::sans_io::LinearReader`] over a buffered file, so memory scales with the largest chunk, not
//! the file. Chunks may be uncompressed, zstd or lz4; a summary section is used when present (to find
//! the topics quickly) and not needed otherwise.
//!
//! Record bodies, chunks and CDR payloads are parsed here with bounds-checked cursors: every length
//! read from the file is checked against the bytes that are actually there before anything is
//! allocated, so no input makes these readers panic or run out of memory. Errors name the file, the
//! byte offset of the record at fault (for a message inside a chunk: the offset of that chunk) and
//! what is wrong.

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::McapError;

use crate::error::{ReadError, ReadErrorKind};
use crate::geometry::pose2;
use crate::io::{OdometryRecord, ScanRecord};
use crate::scan::Scan;

/// The schema name of a ROS 2 laser scan.
pub const LASER_SCAN_TYPE: &str = "sensor_msgs/msg/LaserScan";
/// The schema name of a ROS 2 odometry message.
pub const ODOMETRY_TYPE: &str = "nav_msgs/msg/Odometry";
/// The only message encoding these readers decode.
pub const CDR_ENCODING: &str = "cdr";

/// Largest decompressed chunk accepted [bytes]; a chunk header claiming more is an error.
const MAX_CHUNK_BYTES: u64 = 1 << 30;
/// Largest summary section loaded to find the topics [bytes]; past it the data section is read.
const MAX_SUMMARY_BYTES: u64 = 64 << 20;

// MCAP opcodes (https://mcap.dev/spec).
const OP_FOOTER: u8 = 0x02;
const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_CHUNK: u8 = 0x06;
const OP_DATA_END: u8 = 0x0F;
/// Opcode and length prefix of every record [bytes].
const RECORD_PREFIX: u64 = 9;
/// Footer record (prefix + 20-byte body) plus the end magic [bytes].
const FOOTER_AND_MAGIC: u64 = RECORD_PREFIX + 20 + 8;

// ---------------------------------------------------------------------------------------------
// Public API
// ---------------------------------------------------------------------------------------------

/// Whether `path` looks like a ROS 2 bag: a directory holding `metadata.yaml`, or a path (existing
/// or not) that is not a directory and ends in `.mcap`.
pub fn is_bag(path: &Path) -> bool {
    if path.is_dir() {
        return path.join("metadata.yaml").is_file();
    }
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("mcap"))
}

/// Opens the laser scans of a bag (directory or bare `.mcap`) for streaming.
///
/// `topic` names a `sensor_msgs/msg/LaserScan` topic; with `None` the bag must hold exactly one.
/// Errors: the bag cannot be opened ([`ReadErrorKind::NotFound`], [`ReadErrorKind::Empty`],
/// [`ReadErrorKind::MissingReferencedFile`], [`ReadErrorKind::Yaml`], ...), the topic is absent
/// ([`ReadErrorKind::TopicNotFound`]), has another type ([`ReadErrorKind::WrongSchema`]) or cannot be
/// chosen ([`ReadErrorKind::AmbiguousTopic`]). Problems further into the files come from the iterator.
pub fn open_laser_scans(path: &Path, topic: Option<&str>) -> Result<LaserScanReader, ReadError> {
    let bag = Bag::resolve(path)?;
    let topic = choose_topic(&bag, LASER_SCAN_TYPE, topic)?;
    Ok(LaserScanReader {
        inner: TopicStream::new(bag, topic, LASER_SCAN_TYPE),
    })
}

/// Streams the laser scans of one topic of a bag, in file order (files in `metadata.yaml` order).
///
/// Each item is one scan: [`ScanRecord::index`] counts the messages of the topic from 0,
/// `scan.stamp_s` is the header stamp [s], angles and limits are copied from the message, and both
/// poses are `None`. After the first error the iterator ends.
pub struct LaserScanReader {
    inner: TopicStream,
}

impl LaserScanReader {
    /// The topic being read.
    pub fn topic(&self) -> &str {
        &self.inner.topic
    }

    /// The `.mcap` files of the bag, in reading order.
    pub fn files(&self) -> &[PathBuf] {
        &self.inner.files
    }
}

impl Iterator for LaserScanReader {
    type Item = Result<ScanRecord, ReadError>;

    fn next(&mut self) -> Option<Self::Item> {
        let result = self.inner.next_decoded(decode_laser_scan)?;
        Some(result.map(|(index, scan)| ScanRecord {
            index,
            scan,
            logged_pose: None,
            odom_pose: None,
        }))
    }
}

/// Reads every `nav_msgs/msg/Odometry` message of one topic of a bag, in file order.
///
/// `topic` names the topic; with `None` the bag must hold exactly one odometry topic. Each record
/// carries the header stamp [s] and `odom_from_base = pose2(x, y, yaw)` with yaw [rad] from the
/// orientation quaternion. Errors as for [`open_laser_scans`], plus any error met while reading.
pub fn read_odometry(path: &Path, topic: Option<&str>) -> Result<Vec<OdometryRecord>, ReadError> {
    let bag = Bag::resolve(path)?;
    let topic = choose_topic(&bag, ODOMETRY_TYPE, topic)?;
    let mut stream = TopicStream::new(bag, topic, ODOMETRY_TYPE);
    let mut records = Vec::new();
    while let Some(item) = stream.next_decoded(decode_odometry) {
        records.push(item?.1);
    }
    Ok(records)
}

/// What a bag holds, from reading all of it.
#[derive(Debug, Clone, PartialEq)]
pub struct BagInfo {
    /// The bag as given (directory or `.mcap` file).
    pub path: PathBuf,
    /// The `.mcap` files, in reading order.
    pub files: Vec<PathBuf>,
    /// One entry per topic, sorted by name; topics declared without messages have a count of 0.
    pub topics: Vec<TopicInfo>,
    /// Messages in all files, on all topics.
    pub message_count: u64,
    /// Earliest message log time [ns since the epoch], `None` without messages.
    pub start_ns: Option<u64>,
    /// Latest message log time [ns since the epoch], `None` without messages.
    pub end_ns: Option<u64>,
    /// The chunk compressions seen, sorted (`"zstd"`, `"lz4"`, `"none"` for uncompressed chunks);
    /// empty when no file uses chunks.
    pub compression: Vec<String>,
}

impl BagInfo {
    /// Time from the first to the last message [s]; 0 without messages.
    pub fn duration_s(&self) -> f64 {
        match (self.start_ns, self.end_ns) {
            (Some(start), Some(end)) => end.saturating_sub(start) as f64 * 1e-9,
            _ => 0.0,
        }
    }

    /// The entry of topic `name`, if the bag has it.
    pub fn topic(&self, name: &str) -> Option<&TopicInfo> {
        self.topics.iter().find(|t| t.name == name)
    }
}

/// One topic of a bag.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    /// Topic name, e.g. `/scan`.
    pub name: String,
    /// Schema (message type) name, e.g. `sensor_msgs/msg/LaserScan`; empty for a schemaless channel.
    pub message_type: String,
    /// Message encoding, e.g. `cdr`.
    pub message_encoding: String,
    /// Messages read on the topic.
    pub message_count: u64,
    /// Earliest log time of the topic's messages [ns since the epoch]; `None` without messages.
    pub first_log_time_ns: Option<u64>,
    /// Latest log time of the topic's messages [ns since the epoch]; `None` without messages.
    pub last_log_time_ns: Option<u64>,
}

/// Reads a whole bag and reports its topics, message counts, time span, files and compression.
///
/// Counts come from reading every message (not from the summary or `metadata.yaml`), so a truncated
/// or corrupt file is an error here too.
pub fn bag_info(path: &Path) -> Result<BagInfo, ReadError> {
    let bag = Bag::resolve(path)?;
    let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
    let mut compression = BTreeSet::new();
    let mut message_count = 0u64;
    for file in &bag.files {
        let mut cursor = FileCursor::open(file, None)?;
        while let Some(item) = cursor.next_item() {
            let item = item?;
            message_count += 1;
            let entry = topics
                .entry(item.channel.topic.clone())
                .or_insert_with(|| topic_info(&item.channel));
            entry.message_count += 1;
            entry.first_log_time_ns = Some(
                entry
                    .first_log_time_ns
                    .map_or(item.log_time, |t| t.min(item.log_time)),
            );
            entry.last_log_time_ns = Some(
                entry
                    .last_log_time_ns
                    .map_or(item.log_time, |t| t.max(item.log_time)),
            );
        }
        for channel in cursor.state.channels.values() {
            topics
                .entry(channel.topic.clone())
                .or_insert_with(|| topic_info(channel));
        }
        compression.extend(cursor.state.compressions.iter().cloned());
    }
    let topics: Vec<TopicInfo> = topics.into_values().collect();
    let start_ns = topics.iter().filter_map(|t| t.first_log_time_ns).min();
    let end_ns = topics.iter().filter_map(|t| t.last_log_time_ns).max();
    Ok(BagInfo {
        path: bag.path,
        files: bag.files,
        topics,
        message_count,
        start_ns,
        end_ns,
        compression: compression.into_iter().collect(),
    })
}

fn topic_info(channel: &ChannelInfo) -> TopicInfo {
    TopicInfo {
        name: channel.topic.clone(),
        message_type: channel.schema_name.clone().unwrap_or_default(),
        message_encoding: channel.message_encoding.clone(),
        message_count: 0,
        first_log_time_ns: None,
        last_log_time_ns: None,
    }
}

/// Decodes one CDR-serialized `sensor_msgs/msg/LaserScan` (4-byte encapsulation header included).
///
/// Both CDR byte orders are accepted (encapsulation `00 00` big-endian, `00 01` little-endian).
/// Angles [rad] and limits [m] are widened from `f32` as given; `stamp_s` = `sec + nanosec * 1e-9`.
/// Errors are always [`ReadErrorKind::Cdr`]: unknown encapsulation, truncated payload, or a sequence
/// length larger than the bytes left.
pub fn decode_laser_scan(payload: &[u8]) -> Result<Scan, ReadErrorKind> {
    let mut c = CdrCursor::new(payload)?;
    let stamp_s = c.stamp()?;
    c.skip_string("header.frame_id")?;
    let angle_min = c.f32("angle_min")?;
    let _angle_max = c.f32("angle_max")?;
    let angle_increment = c.f32("angle_increment")?;
    let _time_increment = c.f32("time_increment")?;
    let _scan_time = c.f32("scan_time")?;
    let range_min = c.f32("range_min")?;
    let range_max = c.f32("range_max")?;
    let ranges = c.f32_sequence("ranges")?;
    c.skip_f32_sequence("intensities")?;
    Ok(Scan {
        stamp_s,
        angle_min_rad: f64::from(angle_min),
        angle_increment_rad: f64::from(angle_increment),
        range_min_m: f64::from(range_min),
        range_max_m: f64::from(range_max),
        ranges_m: ranges,
    })
}

/// Decodes one CDR-serialized `nav_msgs/msg/Odometry` (4-byte encapsulation header included).
///
/// The pose becomes `odom_from_base = pose2(x, y, yaw)` [m, rad], yaw from the orientation
/// quaternion; the stamp [s] comes from the header. Twist and covariances are checked for length
/// but not kept. Errors are always [`ReadErrorKind::Cdr`].
pub fn decode_odometry(payload: &[u8]) -> Result<OdometryRecord, ReadErrorKind> {
    let mut c = CdrCursor::new(payload)?;
    let stamp_s = c.stamp()?;
    c.skip_string("header.frame_id")?;
    c.skip_string("child_frame_id")?;
    let x = c.f64("pose.pose.position.x")?;
    let y = c.f64("pose.pose.position.y")?;
    let _z = c.f64("pose.pose.position.z")?;
    let qx = c.f64("pose.pose.orientation.x")?;
    let qy = c.f64("pose.pose.orientation.y")?;
    let qz = c.f64("pose.pose.orientation.z")?;
    let qw = c.f64("pose.pose.orientation.w")?;
    c.skip_f64s(36, "pose.covariance")?;
    c.skip_f64s(6, "twist.twist")?;
    c.skip_f64s(36, "twist.covariance")?;
    let yaw = (2.0 * (qw * qz + qx * qy)).atan2(1.0 - 2.0 * (qy * qy + qz * qz));
    Ok(OdometryRecord {
        stamp_s,
        odom_from_base: pose2(x, y, yaw),
    })
}

// ---------------------------------------------------------------------------------------------
// Bag layout: directory + metadata.yaml, or one .mcap
// ---------------------------------------------------------------------------------------------

struct Bag {
    /// As given by the caller; named in bag-level errors (topic choice).
    path: PathBuf,
    files: Vec<PathBuf>,
}

impl Bag {
    fn resolve(path: &Path) -> Result<Bag, ReadError> {
        let meta = std::fs::metadata(path).map_err(|e| ReadError::io(path, e))?;
        let files = if meta.is_dir() {
            read_metadata_yaml(&path.join("metadata.yaml"), path)?
        } else {
            vec![path.to_path_buf()]
        };
        Ok(Bag {
            path: path.to_path_buf(),
            files,
        })
    }
}

/// The `.mcap` files listed by a rosbag2 `metadata.yaml`, checked to exist.
fn read_metadata_yaml(meta_path: &Path, dir: &Path) -> Result<Vec<PathBuf>, ReadError> {
    let text = std::fs::read_to_string(meta_path).map_err(|e| ReadError::io(meta_path, e))?;
    if text.trim().is_empty() {
        return Err(ReadError::new(meta_path, ReadErrorKind::Empty));
    }
    let docs = yaml_rust2::YamlLoader::load_from_str(&text).map_err(|e| {
        ReadError::at_line(
            meta_path,
            e.marker().line().max(1),
            ReadErrorKind::Yaml(e.info().to_string()),
        )
    })?;
    let info = docs
        .first()
        .map(|doc| &doc["rosbag2_bagfile_information"])
        .filter(|info| info.as_hash().is_some())
        .ok_or_else(|| {
            ReadError::new(
                meta_path,
                ReadErrorKind::MissingKey("rosbag2_bagfile_information"),
            )
        })?;
    if let Some(storage) = info["storage_identifier"].as_str() {
        if !storage.eq_ignore_ascii_case("mcap") {
            return Err(ReadError::new(
                meta_path,
                ReadErrorKind::UnknownFormat(format!(
                    "bag storage `{storage}`; only `mcap` bags can be read"
                )),
            ));
        }
    }
    let mode = info["compression_mode"].as_str().unwrap_or("");
    let format = info["compression_format"].as_str().unwrap_or("");
    if mode.eq_ignore_ascii_case("file") && !format.is_empty() {
        return Err(ReadError::new(
            meta_path,
            ReadErrorKind::UnknownFormat(format!(
                "whole-file `{format}` compression; decompress the bag first"
            )),
        ));
    }
    let list = &info["relative_file_paths"];
    if list.is_badvalue() {
        return Err(ReadError::new(
            meta_path,
            ReadErrorKind::MissingKey("relative_file_paths"),
        ));
    }
    let invalid = |message: String| {
        ReadError::new(
            meta_path,
            ReadErrorKind::InvalidValue {
                key: "relative_file_paths".into(),
                message,
            },
        )
    };
    let entries = list
        .as_vec()
        .ok_or_else(|| invalid("not a list of file names".into()))?;
    if entries.is_empty() {
        return Err(invalid("lists no files".into()));
    }
    let mut files = Vec::with_capacity(entries.len());
    for entry in entries {
        let name = entry
            .as_str()
            .ok_or_else(|| invalid(format!("entry {entry:?} is not a file name")))?;
        let file = dir.join(name);
        if !file.is_file() {
            return Err(ReadError::new(
                meta_path,
                ReadErrorKind::MissingReferencedFile(file),
            ));
        }
        files.push(file);
    }
    Ok(files)
}

// ---------------------------------------------------------------------------------------------
// Topic choice
// ---------------------------------------------------------------------------------------------

/// The channels of one file: from its summary section when it has a usable one, else by reading
/// the file. A read error is returned only when it leaves no channel known; otherwise the caller
/// meets it again while streaming.
fn file_channels(path: &Path) -> Result<Vec<Arc<ChannelInfo>>, ReadError> {
    if let Some(channels) = summary_channels(path) {
        return Ok(channels);
    }
    let mut cursor = FileCursor::open(path, None)?;
    let mut error = None;
    while let Some(item) = cursor.next_item() {
        if let Err(e) = item {
            error = Some(e);
            break;
        }
    }
    let channels: Vec<_> = cursor.state.channels.into_values().collect();
    match error {
        Some(e) if channels.is_empty() => Err(e),
        _ => Ok(channels),
    }
}

fn choose_topic(bag: &Bag, wanted: &str, topic: Option<&str>) -> Result<String, ReadError> {
    // topic -> (schema names, message encodings) over all files.
    let mut topics: BTreeMap<String, (BTreeSet<String>, BTreeSet<String>)> = BTreeMap::new();
    for file in &bag.files {
        for channel in file_channels(file)? {
            let entry = topics.entry(channel.topic.clone()).or_default();
            entry.0.insert(schema_label(&channel.schema_name));
            entry.1.insert(channel.message_encoding.clone());
        }
    }
    let of_type: Vec<String> = topics
        .iter()
        .filter(|(_, (schemas, _))| schemas.contains(wanted))
        .map(|(name, _)| name.clone())
        .collect();
    let name = match topic {
        Some(name) => name.to_string(),
        None => match of_type.as_slice() {
            [only] => only.clone(),
            [] => {
                return Err(ReadError::new(
                    &bag.path,
                    ReadErrorKind::TopicNotFound {
                        topic: format!("<any {wanted}>"),
                        available: of_type,
                    },
                ))
            }
            _ => {
                return Err(ReadError::new(
                    &bag.path,
                    ReadErrorKind::AmbiguousTopic {
                        message_type: wanted.to_string(),
                        available: of_type,
                    },
                ))
            }
        },
    };
    let Some((schemas, encodings)) = topics.get(&name) else {
        return Err(ReadError::new(
            &bag.path,
            ReadErrorKind::TopicNotFound {
                topic: name,
                available: of_type,
            },
        ));
    };
    if let Some(other) = schemas.iter().find(|s| s.as_str() != wanted) {
        return Err(ReadError::new(
            &bag.path,
            ReadErrorKind::WrongSchema {
                topic: name,
                expected: wanted.to_string(),
                found: other.clone(),
            },
        ));
    }
    if let Some(other) = encodings.iter().find(|e| e.as_str() != CDR_ENCODING) {
        return Err(ReadError::new(
            &bag.path,
            ReadErrorKind::WrongSchema {
                topic: name,
                expected: format!("{wanted} in {CDR_ENCODING}"),
                found: format!("{wanted} in {other}"),
            },
        ));
    }
    Ok(name)
}

fn schema_label(schema: &Option<String>) -> String {
    schema.clone().unwrap_or_else(|| "(no schema)".to_string())
}

// ---------------------------------------------------------------------------------------------
// Streaming one topic over the files of a bag
// ---------------------------------------------------------------------------------------------

struct TopicStream {
    files: Vec<PathBuf>,
    next_file: usize,
    cursor: Option<FileCursor>,
    topic: String,
    expected_type: &'static str,
    index: usize,
    done: bool,
}

impl TopicStream {
    fn new(bag: Bag, topic: String, expected_type: &'static str) -> Self {
        TopicStream {
            files: bag.files,
            next_file: 0,
            cursor: None,
            topic,
            expected_type,
            index: 0,
            done: false,
        }
    }

    /// The next message of the topic decoded by `decode`, with its index; fused after an error.
    fn next_decoded<T>(
        &mut self,
        decode: fn(&[u8]) -> Result<T, ReadErrorKind>,
    ) -> Option<Result<(usize, T), ReadError>> {
        if self.done {
            return None;
        }
        let result = self.next_inner(decode);
        if !matches!(result, Some(Ok(_))) {
            self.done = true;
            self.cursor = None;
        }
        result
    }

    fn next_inner<T>(
        &mut self,
        decode: fn(&[u8]) -> Result<T, ReadErrorKind>,
    ) -> Option<Result<(usize, T), ReadError>> {
        loop {
            let cursor = match &mut self.cursor {
                Some(cursor) => cursor,
                None => {
                    let path = self.files.get(self.next_file)?.clone();
                    self.next_file += 1;
                    match FileCursor::open(&path, Some(&self.topic)) {
                        Ok(cursor) => self.cursor.insert(cursor),
                        Err(e) => return Some(Err(e)),
                    }
                }
            };
            let item = match cursor.next_item() {
                None => {
                    self.cursor = None;
                    continue;
                }
                Some(Err(e)) => return Some(Err(e)),
                Some(Ok(item)) => item,
            };
            let Some(data) = item.data else { continue };
            let channel = &item.channel;
            let schema = schema_label(&channel.schema_name);
            if schema != self.expected_type || channel.message_encoding != CDR_ENCODING {
                return Some(Err(ReadError::at_byte(
                    &cursor.path,
                    item.offset,
                    ReadErrorKind::WrongSchema {
                        topic: channel.topic.clone(),
                        expected: format!("{} in {CDR_ENCODING}", self.expected_type),
                        found: format!("{schema} in {}", channel.message_encoding),
                    },
                )));
            }
            let index = self.index;
            self.index += 1;
            return Some(match decode(&data) {
                Ok(value) => Ok((index, value)),
                Err(kind) => {
                    let detail = match kind {
                        ReadErrorKind::Cdr(detail) => detail,
                        other => other.to_string(),
                    };
                    Err(ReadError::at_byte(
                        &cursor.path,
                        item.offset,
                        ReadErrorKind::Cdr(format!(
                            "message {index} on `{}` (log time {} ns): {detail}",
                            self.topic, item.log_time
                        )),
                    ))
                }
            });
        }
    }
}

// ---------------------------------------------------------------------------------------------
// One MCAP file, record by record
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone, PartialEq, Eq)]
struct SchemaInfo {
    name: String,
    encoding: String,
}

#[derive(Debug, Clone, PartialEq, Eq)]
struct ChannelInfo {
    topic: String,
    schema_id: u16,
    schema_name: Option<String>,
    message_encoding: String,
}

/// One message: its channel, log time [ns], the byte offset of its record (or of its chunk) and,
/// for the topic being kept, its payload.
struct Item {
    channel: Arc<ChannelInfo>,
    log_time: u64,
    offset: u64,
    data: Option<Vec<u8>>,
}

/// What the records of a file have declared so far, and the messages waiting to be handed out.
#[derive(Default)]
struct FileState {
    schemas: HashMap<u16, SchemaInfo>,
    channels: HashMap<u16, Arc<ChannelInfo>>,
    keep: Option<String>,
    pending: VecDeque<Result<Item, ReadError>>,
    compressions: BTreeSet<String>,
    past_data_end: bool,
    saw_footer: bool,
}

struct FileCursor {
    path: PathBuf,
    source: BufReader<File>,
    reader: LinearReader,
    file_len: u64,
    /// Offset of the next top-level record.
    pos: u64,
    /// Bytes handed to the reader so far.
    fed: u64,
    state: FileState,
    done: bool,
}

impl FileCursor {
    fn open(path: &Path, keep: Option<&str>) -> Result<Self, ReadError> {
        let file = File::open(path).map_err(|e| ReadError::io(path, e))?;
        let file_len = file.metadata().map_err(|e| ReadError::io(path, e))?.len();
        if file_len == 0 {
            return Err(ReadError::at_byte(path, 0, ReadErrorKind::Empty));
        }
        // No record can be longer than the file: this bounds every buffer the reader allocates.
        let limit = usize::try_from(file_len).unwrap_or(usize::MAX);
        let options = LinearReaderOptions::default()
            .with_emit_chunks(true)
            .with_record_length_limit(limit);
        Ok(FileCursor {
            path: path.to_path_buf(),
            source: BufReader::with_capacity(1 << 16, file),
            reader: LinearReader::new_with_options(options),
            file_len,
            pos: mcap::MAGIC.len() as u64,
            fed: 0,
            state: FileState {
                keep: keep.map(str::to_string),
                ..FileState::default()
            },
            done: false,
        })
    }

    fn next_item(&mut self) -> Option<Result<Item, ReadError>> {
        loop {
            if let Some(item) = self.state.pending.pop_front() {
                return Some(item);
            }
            if self.done {
                return None;
            }
            match self.step() {
                Ok(true) => {}
                Ok(false) => self.done = true,
                Err(e) => {
                    self.state.pending.push_back(Err(e));
                    self.done = true;
                }
            }
        }
    }

    /// Reads and handles one top-level record; `Ok(false)` at the end of the file.
    fn step(&mut self) -> Result<bool, ReadError> {
        loop {
            match self.reader.next_event() {
                None => return Ok(false),
                Some(Err(e)) => return Err(self.mcap_error(e)),
                Some(Ok(LinearReadEvent::ReadRequest(need))) => {
                    let buf = self.reader.insert(need);
                    let read = loop {
                        match self.source.read(buf) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                            Err(e) => {
                                return Err(ReadError::at_byte(
                                    &self.path,
                                    self.fed,
                                    ReadErrorKind::Io(e),
                                ))
                            }
                        }
                    };
                    self.reader.notify_read(read);
                    self.fed += read as u64;
                }
                Some(Ok(LinearReadEvent::Record { opcode, data })) => {
                    let offset = self.pos;
                    self.pos += RECORD_PREFIX + data.len() as u64;
                    self.state
                        .handle_record(&self.path, opcode, data, offset, None)?;
                    return Ok(true);
                }
            }
        }
    }

    fn mcap_error(&self, error: McapError) -> ReadError {
        let (at, kind) = match error {
            McapError::UnexpectedEof => (
                self.fed,
                ReadErrorKind::Truncated(
                    "the file ends inside a record or before the MCAP footer and end magic".into(),
                ),
            ),
            McapError::BadMagic if self.state.saw_footer => (
                self.pos,
                ReadErrorKind::Mcap("bad end magic after the footer".into()),
            ),
            McapError::BadMagic => (
                0,
                ReadErrorKind::Mcap("not an MCAP file (bad start magic)".into()),
            ),
            McapError::RecordTooLarge { opcode, len } => (
                self.pos,
                ReadErrorKind::Truncated(format!(
                    "record of type 0x{opcode:02x} claims {len} bytes, more than the {}-byte file holds",
                    self.file_len
                )),
            ),
            other => (self.pos, ReadErrorKind::Mcap(other.to_string())),
        };
        ReadError::at_byte(&self.path, at, kind)
    }
}

impl FileState {
    /// Handles one record found at `offset` (top level), or inside the chunk at `offset`
    /// (`in_chunk` = the record's offset within the decompressed chunk).
    fn handle_record(
        &mut self,
        path: &Path,
        opcode: u8,
        body: &[u8],
        offset: u64,
        in_chunk: Option<usize>,
    ) -> Result<(), ReadError> {
        let fail = |what: String| {
            let message = match in_chunk {
                Some(inner) => format!("in the chunk at this offset, record at {inner}: {what}"),
                None => what,
            };
            ReadError::at_byte(path, offset, ReadErrorKind::Mcap(message))
        };
        match opcode {
            OP_FOOTER => self.saw_footer = true,
            OP_DATA_END if in_chunk.is_none() => self.past_data_end = true,
            // The summary section repeats schemas and channels; the data section is what counts.
            _ if self.past_data_end => {}
            OP_SCHEMA => {
                let mut b = Bytes::new(body);
                let parsed = (|| {
                    let id = b.u16()?;
                    let name = b.string()?;
                    let encoding = b.string()?;
                    let data_len = b.u32()?;
                    b.take(data_len as usize)?;
                    Ok::<_, String>((id, SchemaInfo { name, encoding }))
                })();
                let (id, schema) = parsed.map_err(|e| fail(format!("schema record: {e}")))?;
                if id == 0 {
                    return Err(fail("schema record with the reserved id 0".into()));
                }
                match self.schemas.get(&id) {
                    Some(old) if *old != schema => {
                        return Err(fail(format!("schema {id} redefined differently")))
                    }
                    Some(_) => {}
                    None => {
                        self.schemas.insert(id, schema);
                    }
                }
            }
            OP_CHANNEL => {
                let mut b = Bytes::new(body);
                let parsed = (|| {
                    let id = b.u16()?;
                    let schema_id = b.u16()?;
                    let topic = b.string()?;
                    let message_encoding = b.string()?;
                    Ok::<_, String>((id, schema_id, topic, message_encoding))
                })();
                let (id, schema_id, topic, message_encoding) =
                    parsed.map_err(|e| fail(format!("channel record: {e}")))?;
                let schema_name = if schema_id == 0 {
                    None
                } else {
                    let schema = self.schemas.get(&schema_id).ok_or_else(|| {
                        fail(format!(
                            "channel `{topic}` refers to schema {schema_id}, not defined before it"
                        ))
                    })?;
                    Some(schema.name.clone())
                };
                let channel = ChannelInfo {
                    topic,
                    schema_id,
                    schema_name,
                    message_encoding,
                };
                match self.channels.get(&id) {
                    Some(old) if **old != channel => {
                        return Err(fail(format!("channel {id} redefined differently")))
                    }
                    Some(_) => {}
                    None => {
                        self.channels.insert(id, Arc::new(channel));
                    }
                }
            }
            OP_MESSAGE => {
                let mut b = Bytes::new(body);
                let parsed = (|| {
                    let channel_id = b.u16()?;
                    let _sequence = b.u32()?;
                    let log_time = b.u64()?;
                    let _publish_time = b.u64()?;
                    Ok::<_, String>((channel_id, log_time))
                })();
                let (channel_id, log_time) =
                    parsed.map_err(|e| fail(format!("message record: {e}")))?;
                let channel = self.channels.get(&channel_id).ok_or_else(|| {
                    fail(format!(
                        "message on channel {channel_id}, not defined before it"
                    ))
                })?;
                let data = (self.keep.as_deref() == Some(channel.topic.as_str()))
                    .then(|| b.rest().to_vec());
                self.pending.push_back(Ok(Item {
                    channel: Arc::clone(channel),
                    log_time,
                    offset,
                    data,
                }));
            }
            OP_CHUNK if in_chunk.is_none() => {
                let records = self
                    .decompress_chunk(body)
                    .map_err(|e| fail(format!("chunk: {e}")))?;
                let mut at = 0usize;
                while at < records.len() {
                    let rest = &records[at..];
                    if rest.len() < RECORD_PREFIX as usize {
                        return Err(fail(format!(
                            "chunk: record at {at} is cut off after {} bytes",
                            rest.len()
                        )));
                    }
                    let inner_op = rest[0];
                    let mut len_bytes = [0u8; 8];
                    len_bytes.copy_from_slice(&rest[1..9]);
                    let len = u64::from_le_bytes(len_bytes);
                    let available = (rest.len() - RECORD_PREFIX as usize) as u64;
                    if len > available {
                        return Err(fail(format!(
                            "chunk: record at {at} claims {len} bytes, only {available} remain"
                        )));
                    }
                    let len = len as usize;
                    let inner = &rest[RECORD_PREFIX as usize..RECORD_PREFIX as usize + len];
                    self.handle_record(path, inner_op, inner, offset, Some(at))?;
                    at += RECORD_PREFIX as usize + len;
                }
            }
            _ => {}
        }
        Ok(())
    }

    /// The records of a chunk record body, decompressed and CRC-checked.
    fn decompress_chunk<'a>(
        &mut self,
        body: &'a [u8],
    ) -> Result<std::borrow::Cow<'a, [u8]>, String> {
        let mut b = Bytes::new(body);
        let _start = b.u64()?;
        let _end = b.u64()?;
        let uncompressed_size = b.u64()?;
        let crc = b.u32()?;
        let compression = b.string()?;
        let compressed_size = b.u64()?;
        let rest = b.rest();
        if compressed_size > rest.len() as u64 {
            return Err(format!(
                "holds {compressed_size} compressed bytes by its header, only {} are there",
                rest.len()
            ));
        }
        let data = &rest[..compressed_size as usize];
        if uncompressed_size > MAX_CHUNK_BYTES {
            return Err(format!(
                "claims {uncompressed_size} bytes uncompressed, more than the limit of {MAX_CHUNK_BYTES}"
            ));
        }
        self.compressions.insert(if compression.is_empty() {
            "none".to_string()
        } else {
            compression.clone()
        });
        let records: std::borrow::Cow<'a, [u8]> = match compression.as_str() {
            "" => {
                if uncompressed_size != compressed_size {
                    return Err(format!(
                        "uncompressed chunk with {compressed_size} bytes claims {uncompressed_size}"
                    ));
                }
                std::borrow::Cow::Borrowed(data)
            }
            "zstd" => {
                let decoder = zstd::stream::read::Decoder::with_buffer(data)
                    .map_err(|e| format!("zstd: {e}"))?;
                std::borrow::Cow::Owned(read_exactly(decoder, uncompressed_size, "zstd")?)
            }
            "lz4" => {
                let decoder = lz4::Decoder::new(data).map_err(|e| format!("lz4: {e}"))?;
                std::borrow::Cow::Owned(read_exactly(decoder, uncompressed_size, "lz4")?)
            }
            other => return Err(format!("unsupported compression `{other}`")),
        };
        if crc != 0 {
            let calculated = crc32fast::hash(&records);
            if calculated != crc {
                return Err(format!(
                    "CRC of the uncompressed records is {calculated:08x}, the header says {crc:08x}"
                ));
            }
        }
        Ok(records)
    }
}

/// Reads exactly `size` bytes out of a decompressor, never buffering more than `size + 1`.
fn read_exactly(decoder: impl Read, size: u64, name: &str) -> Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(size.min(1 << 24) as usize);
    decoder
        .take(size.saturating_add(1))
        .read_to_end(&mut out)
        .map_err(|e| format!("{name} decompression failed: {e}"))?;
    if out.len() as u64 != size {
        return Err(format!(
            "{name} data decompresses to {}{} bytes, the header says {size}",
            if out.len() as u64 > size {
                "more than "
            } else {
                ""
            },
            out.len().min(size as usize)
        ));
    }
    Ok(out)
}

/// The channels listed in a file's summary section, or `None` when there is no usable summary
/// (the caller then reads the data section instead).
fn summary_channels(path: &Path) -> Option<Vec<Arc<ChannelInfo>>> {
    let mut file = File::open(path).ok()?;
    let len = file.metadata().ok()?.len();
    let magic_len = mcap::MAGIC.len() as u64;
    if len < magic_len + FOOTER_AND_MAGIC {
        return None;
    }
    let footer_start = len - FOOTER_AND_MAGIC;
    let mut tail = [0u8; FOOTER_AND_MAGIC as usize];
    file.seek(SeekFrom::Start(footer_start)).ok()?;
    file.read_exact(&mut tail).ok()?;
    let mut b = Bytes::new(&tail);
    if b.u8().ok()? != OP_FOOTER || b.u64().ok()? != 20 {
        return None;
    }
    let summary_start = b.u64().ok()?;
    let _summary_offset_start = b.u64().ok()?;
    let _crc = b.u32().ok()?;
    // A summary is schemas, channels and indexes: small. A footer pointing further back is
    // corrupt, or at least not worth loading; the data section is read instead.
    if b.rest() != mcap::MAGIC
        || summary_start < magic_len
        || summary_start >= footer_start
        || footer_start - summary_start > MAX_SUMMARY_BYTES
    {
        return None;
    }
    let mut summary = vec![0u8; (footer_start - summary_start) as usize];
    file.seek(SeekFrom::Start(summary_start)).ok()?;
    file.read_exact(&mut summary).ok()?;
    let mut state = FileState::default();
    let mut at = 0usize;
    while at < summary.len() {
        let mut b = Bytes::new(&summary[at..]);
        let opcode = b.u8().ok()?;
        let body_len = usize::try_from(b.u64().ok()?).ok()?;
        let body = b.take(body_len).ok()?;
        if matches!(opcode, OP_SCHEMA | OP_CHANNEL) {
            state
                .handle_record(path, opcode, body, summary_start + at as u64, None)
                .ok()?;
        }
        at += RECORD_PREFIX as usize + body_len;
    }
    let channels: Vec<_> = state.channels.into_values().collect();
    (!channels.is_empty()).then_some(channels)
}

/// A bounds-checked little-endian cursor over an MCAP record body.
struct Bytes<'a> {
    buf: &'a [u8],
}

impl<'a> Bytes<'a> {
    fn new(buf: &'a [u8]) -> Self {
        Bytes { buf }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        if n > self.buf.len() {
            return Err(format!(
                "needs {n} more bytes, the record has {} left",
                self.buf.len()
            ));
        }
        let (head, tail) = self.buf.split_at(n);
        self.buf = tail;
        Ok(head)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N)?);
        Ok(out)
    }

    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.array::<1>()?[0])
    }

    fn u16(&mut self) -> Result<u16, String> {
        self.array().map(u16::from_le_bytes)
    }

    fn u32(&mut self) -> Result<u32, String> {
        self.array().map(u32::from_le_bytes)
    }

    fn u64(&mut self) -> Result<u64, String> {
        self.array().map(u64::from_le_bytes)
    }

    fn string(&mut self) -> Result<String, String> {
        let len = self.u32()? as usize;
        let bytes = self.take(len)?;
        String::from_utf8(bytes.to_vec()).map_err(|_| "a string is not UTF-8".to_string())
    }

    fn rest(&self) -> &'a [u8] {
        self.buf
    }
}

// ---------------------------------------------------------------------------------------------
// CDR
// ---------------------------------------------------------------------------------------------

/// A bounds-checked CDR (XCDR1) reader. Alignment is relative to the first byte after the
/// 4-byte encapsulation header.
struct CdrCursor<'a> {
    buf: &'a [u8],
    pos: usize,
    big_endian: bool,
}

fn cdr_error(message: String) -> ReadErrorKind {
    ReadErrorKind::Cdr(message)
}

impl<'a> CdrCursor<'a> {
    fn new(payload: &'a [u8]) -> Result<Self, ReadErrorKind> {
        let Some((header, body)) = payload.split_first_chunk::<4>() else {
            return Err(cdr_error(format!(
                "payload of {} bytes is shorter than the 4-byte encapsulation header",
                payload.len()
            )));
        };
        let big_endian = match [header[0], header[1]] {
            [0x00, 0x00] => true,
            [0x00, 0x01] => false,
            id => {
                return Err(cdr_error(format!(
                    "unknown encapsulation id 0x{:02x}{:02x} (only CDR_BE 0x0000 and CDR_LE 0x0001 are read)",
                    id[0], id[1]
                )))
            }
        };
        Ok(CdrCursor {
            buf: body,
            pos: 0,
            big_endian,
        })
    }

    fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn truncated(&self, what: &str, need: usize) -> ReadErrorKind {
        cdr_error(format!(
            "payload ends in `{what}`: needs {need} bytes at offset {}, only {} left",
            self.pos,
            self.remaining()
        ))
    }

    fn align(&mut self, n: usize, what: &str) -> Result<(), ReadErrorKind> {
        let pad = (n - self.pos % n) % n;
        if pad > self.remaining() {
            return Err(self.truncated(what, pad));
        }
        self.pos += pad;
        Ok(())
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], ReadErrorKind> {
        if n > self.remaining() {
            return Err(self.truncated(what, n));
        }
        let bytes = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(bytes)
    }

    fn word<const N: usize>(&mut self, what: &str) -> Result<[u8; N], ReadErrorKind> {
        self.align(N, what)?;
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N, what)?);
        Ok(out)
    }

    fn u32(&mut self, what: &str) -> Result<u32, ReadErrorKind> {
        let w = self.word::<4>(what)?;
        Ok(if self.big_endian {
            u32::from_be_bytes(w)
        } else {
            u32::from_le_bytes(w)
        })
    }

    fn i32(&mut self, what: &str) -> Result<i32, ReadErrorKind> {
        self.u32(what).map(|v| v as i32)
    }

    fn f32(&mut self, what: &str) -> Result<f32, ReadErrorKind> {
        self.u32(what).map(f32::from_bits)
    }

    fn f64(&mut self, what: &str) -> Result<f64, ReadErrorKind> {
        let w = self.word::<8>(what)?;
        Ok(f64::from_bits(if self.big_endian {
            u64::from_be_bytes(w)
        } else {
            u64::from_le_bytes(w)
        }))
    }

    /// `builtin_interfaces/Time` as seconds.
    fn stamp(&mut self) -> Result<f64, ReadErrorKind> {
        let sec = self.i32("header.stamp.sec")?;
        let nanosec = self.u32("header.stamp.nanosec")?;
        Ok(f64::from(sec) + f64::from(nanosec) * 1e-9)
    }

    fn skip_string(&mut self, what: &str) -> Result<(), ReadErrorKind> {
        let len = self.u32(what)? as usize;
        if len > self.remaining() {
            return Err(cdr_error(format!(
                "`{what}` has a length of {len} bytes, only {} left",
                self.remaining()
            )));
        }
        self.take(len, what).map(|_| ())
    }

    /// Checks a `float32[]` length prefix against the bytes left; returns the element count.
    fn f32_sequence_len(&mut self, what: &str) -> Result<usize, ReadErrorKind> {
        let count = self.u32(what)? as usize;
        let bytes = count.saturating_mul(4);
        if bytes > self.remaining() {
            return Err(cdr_error(format!(
                "`{what}` claims {count} elements ({bytes} bytes), only {} bytes left",
                self.remaining()
            )));
        }
        Ok(count)
    }

    fn f32_sequence(&mut self, what: &str) -> Result<Vec<f32>, ReadErrorKind> {
        let count = self.f32_sequence_len(what)?;
        let bytes = self.take(count * 4, what)?;
        let big = self.big_endian;
        Ok(bytes
            .chunks_exact(4)
            .map(|w| {
                let w = [w[0], w[1], w[2], w[3]];
                f32::from_bits(if big {
                    u32::from_be_bytes(w)
                } else {
                    u32::from_le_bytes(w)
                })
            })
            .collect())
    }

    fn skip_f32_sequence(&mut self, what: &str) -> Result<(), ReadErrorKind> {
        let count = self.f32_sequence_len(what)?;
        self.take(count * 4, what).map(|_| ())
    }

    fn skip_f64s(&mut self, count: usize, what: &str) -> Result<(), ReadErrorKind> {
        if count > 0 {
            self.align(8, what)?;
        }
        self.take(count * 8, what).map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn le_scan(ranges: &[f32]) -> Vec<u8> {
        let mut b = vec![0, 1, 0, 0];
        b.extend(7i32.to_le_bytes());
        b.extend(500_000_000u32.to_le_bytes());
        b.extend(6u32.to_le_bytes());
        b.extend(b"laser\0");
        b.extend([0, 0]); // align to 4
        for v in [-1.5f32, 1.5, 0.5, 0.0, 0.1, 0.1, 80.0] {
            b.extend(v.to_le_bytes());
        }
        b.extend((ranges.len() as u32).to_le_bytes());
        for r in ranges {
            b.extend(r.to_le_bytes());
        }
        b.extend(0u32.to_le_bytes());
        b
    }

    #[test]
    fn rosbag_cdr_scan_decodes_with_alignment_after_the_header() {
        let scan = decode_laser_scan(&le_scan(&[1.0, 2.0, 3.0])).unwrap();
        assert_eq!(scan.ranges_m, vec![1.0, 2.0, 3.0]);
        assert!((scan.stamp_s - 7.5).abs() < 1e-12);
        assert_eq!(scan.angle_increment_rad, 0.5);
        assert_eq!(scan.range_max_m, 80.0);
    }

    #[test]
    fn rosbag_cdr_length_prefix_is_checked_before_allocating() {
        let mut b = le_scan(&[]);
        let at = b.len() - 8; // the ranges length prefix
        b[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        let err = decode_laser_scan(&b).unwrap_err();
        assert!(
            matches!(err, ReadErrorKind::Cdr(ref m) if m.contains("ranges")),
            "{err}"
        );
    }

    #[test]
    fn rosbag_cdr_rejects_unknown_encapsulation() {
        let mut b = le_scan(&[1.0]);
        b[1] = 0x03;
        assert!(matches!(decode_laser_scan(&b), Err(ReadErrorKind::Cdr(_))));
        assert!(matches!(
            decode_laser_scan(&[0, 1]),
            Err(ReadErrorKind::Cdr(_))
        ));
    }

    #[test]
    fn rosbag_bytes_cursor_never_reads_past_the_end() {
        let mut b = Bytes::new(&[1, 0, 0, 0, 0xff]);
        assert!(b.string().is_err());
        let mut b = Bytes::new(&[0xff, 0xff, 0xff, 0xff]);
        assert!(b.string().is_err());
    }
}
