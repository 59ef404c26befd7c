//! CARMEN logs (`.clf`, `.log`, plain or gzip-compressed): laser scans and odometry.
//!
//! # What is read
//! - `FLASER n r_1..r_n x y theta odom_x odom_y odom_theta ipc_ts host logger_ts`: a front laser scan.
//!   FLASER lines carry no angles; beam `i` is at `-pi/2 + i*pi/(n-1)` (180° counter-clockwise, as the
//!   data README and the ROS converters take it), so `angle_min = -pi/2` and `angle_increment = pi/(n-1)`
//!   (0 when `n < 2`). The stamp is `ipc_ts`; `logged_pose` is `x y theta`, `odom_pose` is
//!   `odom_x odom_y odom_theta`. The hostname and `logger_ts` may be missing.
//! - `ROBOTLASER1 laser_type start_angle fov ang_res max_range accuracy remission_mode n r_1..r_n
//!   n_rem rem_1..rem_m laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv fwd_safety
//!   side_safety turn_axis ipc_ts host logger_ts`: `angle_min = start_angle`,
//!   `angle_increment = ang_res`. The resolution is used rather than `fov/(n-1)` because it is the
//!   per-beam spacing CARMEN itself uses to place beams; in `fr-clinic.clf` the two agree to 1e-6 rad
//!   (181 beams with fov 3.14154 and 180 beams with fov 3.124087, both at 0.017453). When `ang_res` is
//!   not a non-zero finite number, `fov/(n-1)` is used instead. `logged_pose` is the laser pose,
//!   `odom_pose` the robot pose. Remissions are skipped.
//! - `ODOM x y theta tv rv accel ipc_ts host logger_ts`: an [`OdometryRecord`]. In the corrected
//!   (Radish) logs the ODOM line right after each FLASER repeats the corrected map-frame pose with
//!   timestamp 0; these lines are returned as written, like every other ODOM line.
//! - `PARAM robot_frontlaser_offset <m>` is parsed and exposed
//!   ([`CarmenScanReader::frontlaser_offset_m`], [`LogInfo::frontlaser_offset_m`]) but not applied.
//! - Everything else is skipped: `RLASER` (the rear laser, which would need its own frame), `NEFF`,
//!   `PARAM`, `SYNC`, `TRUEPOS`, `#` comments, blank lines and unknown keywords.
//!
//! Each reader checks only the records it returns: [`open_laser_scans`] does not parse ODOM lines and
//! [`read_odometry`] does not parse laser lines; [`log_info`] checks both. A record line that is not
//! UTF-8 text is an error; any other line that is not text is skipped.
//!
//! # No-return beams
//! A CARMEN log writes "no return" as a fixed large value: 81.83 or 81.91 m (SICK LMS codes), 50.0 m,
//! 51.x m or 32.767 m. Ranges keep the logged value; each scan's `range_max_m` is set just below the
//! no-return value so that such beams are invalid (see [`crate::scan`]). The file is streamed, so the
//! log's no-return value is not known in advance; the rule looks at each scan's values and at one fact
//! learnt from the lines before it:
//! - *high codes*: any value of at least 81.83 - [`CODE_TOLERANCE_M`] (81.83, 81.91 and above) is
//!   no return, always;
//! - *low codes*: within [`CODE_TOLERANCE_M`] of 50.0, in the 51.x band
//!   [[`NO_RETURN_51_LO_M`], [`NO_RETURN_51_HI_M`]] (less/plus the tolerance), or within 0.0005 m of
//!   32.767 (a millimetre code: 32.77 m is a real reading in several logs). They count only until the
//!   log shows a high code: a sensor that reports no return as 81.x m sees real objects at 50 or 51 m
//!   (`fr-clinic` has 20 scans and `freiburg-campus` 13 whose largest reading is a real 50.0 or 51.x);
//! - a code is only taken as no return when no ordinary (non-code) value of the same scan is larger;
//! - `range_max_m` = the smallest such top code minus [`CODE_TOLERANCE_M`] (e.g. 49.995 for 50.0,
//!   81.825 for 81.83, 81.905 for 81.91, 51.055 for 51.06), never below the scan's largest
//!   ordinary value; a scan with no code on top gets [`DEFAULT_RANGE_MAX_M`] (81.825 m).
//!
//! So `range_max_m` may differ from scan to scan (in `aces.clf`: 49.995 in scans with a 50.0 beam,
//! 81.825 in the others) while the valid beams are always the same readings. The cost of the rule: in
//! a log with low codes, a scan whose largest reading is a real one that happens to equal a code loses
//! that one beam, as does one in a long-range log before its first high code. On the shared logs no
//! reading outside the code values is dropped.
//!
//! The upper limit is 81.825 m rather than the 80 m of the ROS bags because the outdoor logs
//! (`freiburg-campus`, `fr-clinic`) hold a continuous spread of readings from 80 to 81.82 m beside
//! the 81.83 and 81.91 spikes. For ROBOTLASER1, `range_max_m` is also capped just below the logged
//! `max_range` (readings at or above it are no return). [`CarmenOptions::no_return_m`] replaces the
//! per-scan rule with one fixed value. `range_min_m` is [`CarmenOptions::range_min_m`] (default 0: the
//! logs state no minimum; the shortest readings in the shared logs are 0.12 to 0.56 m).

use std::fs::File;
use std::io::{BufRead, BufReader, ErrorKind};
use std::path::{Path, PathBuf};

use flate2::bufread::MultiGzDecoder;

use crate::error::{ReadError, ReadErrorKind};
use crate::geometry::{pose2, Pose2};
use crate::io::{OdometryRecord, ScanRecord};
use crate::scan::Scan;

/// How close [m] a range must be to a no-return code to count as that code.
pub const CODE_TOLERANCE_M: f64 = 0.005;

/// `range_max_m` [m] of a scan whose largest value is not a no-return code: just below 81.83 m, the
/// smallest of the high SICK codes.
pub const DEFAULT_RANGE_MAX_M: f64 = 81.83 - CODE_TOLERANCE_M;

/// Lower end [m] of the "51.x" no-return band (MIT Killian Court / Infinite Corridor logs write
/// no return as 51.05 to 51.22 m, while their real readings stop near 51.01 m).
pub const NO_RETURN_51_LO_M: f64 = 51.05;

/// Upper end [m] of the "51.x" no-return band.
pub const NO_RETURN_51_HI_M: f64 = 51.25;

/// The most beams a laser line may declare; larger counts are reported as invalid.
pub const MAX_BEAMS: usize = 100_000;

/// The longest line [bytes] the reader accepts.
pub const MAX_LINE_BYTES: usize = 8 << 20;

/// Options for reading laser scans.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CarmenOptions {
    /// The log's no-return value [m], when known: ranges at or above it (less
    /// [`CODE_TOLERANCE_M`]) are invalid in every scan. `None` applies the per-scan rule of the
    /// module documentation.
    pub no_return_m: Option<f32>,
    /// `range_min_m` [m] given to every scan.
    pub range_min_m: f64,
}

impl Default for CarmenOptions {
    fn default() -> Self {
        Self {
            no_return_m: None,
            range_min_m: 0.0,
        }
    }
}

/// A summary of one CARMEN log.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LogInfo {
    /// Number of FLASER lines.
    pub flaser_count: usize,
    /// Number of ROBOTLASER1 lines.
    pub robotlaser1_count: usize,
    /// Number of ODOM lines.
    pub odom_count: usize,
    /// Number of other lines (comments, blank lines, NEFF, PARAM, RLASER, unknown), skipped.
    pub skipped_lines: usize,
    /// The distinct beam counts of the laser scans, ascending.
    pub beams_per_scan: Vec<usize>,
    /// Smallest and largest laser-scan stamp [s] (ODOM stamps are left out: corrected logs hold
    /// ODOM lines stamped 0). `None` when there is no scan.
    pub time_span_s: Option<(f64, f64)>,
    /// The largest finite range value seen [m], no-return codes included.
    pub max_range_m: Option<f32>,
    /// Beams in all laser scans.
    pub total_beams: usize,
    /// Invalid beams (no return, NaN, out of limits) in all laser scans, by the default options.
    pub invalid_beams: usize,
    /// `PARAM robot_frontlaser_offset` [m], when the log has it (last value wins).
    pub frontlaser_offset_m: Option<f64>,
}

impl LogInfo {
    /// Number of laser scans (FLASER + ROBOTLASER1).
    pub fn scan_count(&self) -> usize {
        self.flaser_count + self.robotlaser1_count
    }
}

/// Whether `path` names a CARMEN log by its extension: `.clf`, `.log` or `.gz` (any case).
pub fn is_carmen_log(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| {
            let e = e.to_ascii_lowercase();
            e == "clf" || e == "log" || e == "gz"
        })
        .unwrap_or(false)
}

/// Opens a CARMEN log for streaming its laser scans (FLASER and ROBOTLASER1) with default options.
///
/// Fails at once when the file is missing, empty, or named `.gz` without being gzip data; later
/// problems come out of the iterator, which ends after the first error.
pub fn open_laser_scans(path: &Path) -> Result<CarmenScanReader, ReadError> {
    open_laser_scans_with(path, CarmenOptions::default())
}

/// [`open_laser_scans`] with explicit options.
pub fn open_laser_scans_with(
    path: &Path,
    options: CarmenOptions,
) -> Result<CarmenScanReader, ReadError> {
    Ok(CarmenScanReader {
        lines: Lines::open(path)?,
        options,
        next_index: 0,
        frontlaser_offset_m: None,
        no_return: NoReturnState::default(),
        done: false,
    })
}

/// Reads every ODOM line of a CARMEN log, in file order, as written (see the module documentation
/// on the repeated corrected poses of corrected logs).
pub fn read_odometry(path: &Path) -> Result<Vec<OdometryRecord>, ReadError> {
    let mut lines = Lines::open(path)?;
    let mut out = Vec::new();
    while let Some(line_no) = lines.next_line()? {
        if keyword(&lines.buf) == Keyword::Odom {
            let record = parse_odom(&lines.buf).map_err(|k| lines.error_at(line_no, k))?;
            out.push(record);
        }
    }
    Ok(out)
}

/// For each laser scan (FLASER, ROBOTLASER1) in file order, the odometry pose of the last ODOM line
/// before it (`None` before the first ODOM line).
///
/// Matching by file order, not by stamp, serves logs whose stamps are too coarse to order readings
/// (`1.13486e+09` in the csail and infinite-corridor corrected logs: every scan of a run shares it).
pub fn odometry_before_each_scan(path: &Path) -> Result<Vec<Option<Pose2>>, ReadError> {
    let mut lines = Lines::open(path)?;
    let mut last = None;
    let mut out = Vec::new();
    while let Some(line_no) = lines.next_line()? {
        match keyword(&lines.buf) {
            Keyword::Odom => {
                let record = parse_odom(&lines.buf).map_err(|k| lines.error_at(line_no, k))?;
                last = Some(record.odom_from_base);
            }
            Keyword::Flaser | Keyword::RobotLaser1 => out.push(last),
            Keyword::Param | Keyword::Other => {}
        }
    }
    Ok(out)
}

/// Reads a whole CARMEN log and summarises it; every FLASER, ROBOTLASER1 and ODOM line is checked.
pub fn log_info(path: &Path) -> Result<LogInfo, ReadError> {
    let mut lines = Lines::open(path)?;
    let options = CarmenOptions::default();
    let mut info = LogInfo::default();
    let mut state = NoReturnState::default();
    let mut beams = std::collections::BTreeSet::new();
    while let Some(line_no) = lines.next_line()? {
        let scan = match keyword(&lines.buf) {
            Keyword::Flaser => parse_flaser(&lines.buf, &options, &mut state),
            Keyword::RobotLaser1 => parse_robotlaser1(&lines.buf, &options, &mut state),
            Keyword::Odom => {
                parse_odom(&lines.buf).map_err(|k| lines.error_at(line_no, k))?;
                info.odom_count += 1;
                continue;
            }
            Keyword::Param => {
                if let Some(offset) = parse_frontlaser_offset(&lines.buf) {
                    info.frontlaser_offset_m = Some(offset);
                }
                info.skipped_lines += 1;
                continue;
            }
            Keyword::Other => {
                info.skipped_lines += 1;
                continue;
            }
        };
        let parsed = scan.map_err(|k| lines.error_at(line_no, k))?;
        match keyword(&lines.buf) {
            Keyword::Flaser => info.flaser_count += 1,
            _ => info.robotlaser1_count += 1,
        }
        let s = &parsed.scan;
        beams.insert(s.len());
        info.time_span_s = Some(match info.time_span_s {
            None => (s.stamp_s, s.stamp_s),
            Some((lo, hi)) => (lo.min(s.stamp_s), hi.max(s.stamp_s)),
        });
        for &r in &s.ranges_m {
            if r.is_finite() && info.max_range_m.is_none_or(|m| r > m) {
                info.max_range_m = Some(r);
            }
        }
        info.total_beams += s.len();
        info.invalid_beams += s.len() - s.valid_count();
    }
    info.beams_per_scan = beams.into_iter().collect();
    Ok(info)
}

/// A streaming reader of the laser scans of one CARMEN log: an iterator of [`ScanRecord`]s in file
/// order, `index` counting FLASER and ROBOTLASER1 lines from 0. It ends after the first error.
pub struct CarmenScanReader {
    lines: Lines,
    options: CarmenOptions,
    next_index: usize,
    frontlaser_offset_m: Option<f64>,
    no_return: NoReturnState,
    done: bool,
}

impl CarmenScanReader {
    /// The file being read.
    pub fn path(&self) -> &Path {
        &self.lines.path
    }

    /// `PARAM robot_frontlaser_offset` [m] from the lines read so far (PARAM lines usually come
    /// first). Exposed only; scans and poses are not shifted by it.
    pub fn frontlaser_offset_m(&self) -> Option<f64> {
        self.frontlaser_offset_m
    }

    /// Whether the file is gzip-compressed (by its magic bytes).
    pub fn is_gzip(&self) -> bool {
        self.lines.gzip
    }
}

impl std::fmt::Debug for CarmenScanReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CarmenScanReader")
            .field("path", &self.lines.path)
            .field("line", &self.lines.line_no)
            .field("next_index", &self.next_index)
            .finish_non_exhaustive()
    }
}

impl Iterator for CarmenScanReader {
    type Item = Result<ScanRecord, ReadError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        loop {
            let line_no = match self.lines.next_line() {
                Ok(Some(n)) => n,
                Ok(None) => {
                    self.done = true;
                    return None;
                }
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            };
            let parsed = match keyword(&self.lines.buf) {
                Keyword::Flaser => {
                    parse_flaser(&self.lines.buf, &self.options, &mut self.no_return)
                }
                Keyword::RobotLaser1 => {
                    parse_robotlaser1(&self.lines.buf, &self.options, &mut self.no_return)
                }
                Keyword::Param => {
                    if let Some(offset) = parse_frontlaser_offset(&self.lines.buf) {
                        self.frontlaser_offset_m = Some(offset);
                    }
                    continue;
                }
                Keyword::Odom | Keyword::Other => continue,
            };
            return Some(match parsed {
                Ok(laser) => {
                    let record = ScanRecord {
                        index: self.next_index,
                        scan: laser.scan,
                        logged_pose: Some(laser.logged_pose),
                        odom_pose: Some(laser.odom_pose),
                    };
                    self.next_index += 1;
                    Ok(record)
                }
                Err(kind) => {
                    self.done = true;
                    Err(self.lines.error_at(line_no, kind))
                }
            });
        }
    }
}

impl std::iter::FusedIterator for CarmenScanReader {}

// ---------------------------------------------------------------------------------------------
// Lines of a plain or gzip file.

struct Lines {
    path: PathBuf,
    reader: Box<dyn BufRead + Send>,
    gzip: bool,
    /// The current line, without its line ending.
    buf: Vec<u8>,
    /// 1-based number of the current line (0 before the first).
    line_no: usize,
}

impl Lines {
    fn open(path: &Path) -> Result<Self, ReadError> {
        let file = File::open(path).map_err(|e| ReadError::io(path, e))?;
        let mut raw = BufReader::with_capacity(1 << 16, file);
        let head = raw.fill_buf().map_err(|e| ReadError::io(path, e))?;
        if head.is_empty() {
            return Err(ReadError::new(path, ReadErrorKind::Empty));
        }
        let gzip = head.starts_with(&[0x1f, 0x8b]);
        let first: Vec<String> = head.iter().take(2).map(|b| format!("{b:#04x}")).collect();
        let named_gz = path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| e.eq_ignore_ascii_case("gz"));
        if named_gz && !gzip {
            return Err(ReadError::at_line(
                path,
                1,
                ReadErrorKind::UnknownFormat(format!(
                    "the name ends in .gz but the data is not gzip (it starts with {}, not 0x1f 0x8b)",
                    first.join(" ")
                )),
            ));
        }
        let reader: Box<dyn BufRead + Send> = if gzip {
            Box::new(BufReader::with_capacity(1 << 16, MultiGzDecoder::new(raw)))
        } else {
            Box::new(raw)
        };
        let mut lines = Self {
            path: path.to_path_buf(),
            reader,
            gzip,
            buf: Vec::new(),
            line_no: 0,
        };
        if gzip {
            // Decode the first block now, so an empty or broken stream fails at open.
            loop {
                match lines.reader.fill_buf() {
                    Ok([]) => {
                        return Err(ReadError::new(path, ReadErrorKind::Empty));
                    }
                    Ok(_) => break,
                    Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                    Err(e) => return Err(lines.read_error(e)),
                }
            }
        }
        Ok(lines)
    }

    fn read_error(&self, e: std::io::Error) -> ReadError {
        let kind = if self.gzip {
            match e.kind() {
                ErrorKind::UnexpectedEof => ReadErrorKind::Truncated(format!(
                    "the gzip stream ends before its end marker ({e})"
                )),
                ErrorKind::InvalidInput | ErrorKind::InvalidData => ReadErrorKind::InvalidValue {
                    key: "gzip data".into(),
                    message: format!("corrupt compressed stream ({e})"),
                },
                _ => ReadErrorKind::Io(e),
            }
        } else {
            ReadErrorKind::Io(e)
        };
        self.error_at(self.line_no + 1, kind)
    }

    fn error_at(&self, line: usize, kind: ReadErrorKind) -> ReadError {
        ReadError::at_line(&self.path, line, kind)
    }

    /// Reads the next line into `buf` and returns its number, or `None` at the end of the data.
    fn next_line(&mut self) -> Result<Option<usize>, ReadError> {
        self.buf.clear();
        loop {
            let (used, found) = match self.reader.fill_buf() {
                Ok(available) => {
                    if available.is_empty() {
                        break;
                    }
                    let (used, found) = match available.iter().position(|&b| b == b'\n') {
                        Some(i) => (i + 1, true),
                        None => (available.len(), false),
                    };
                    self.buf.extend_from_slice(&available[..used]);
                    (used, found)
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(e) => return Err(self.read_error(e)),
            };
            self.reader.consume(used);
            if found {
                break;
            }
            if self.buf.len() > MAX_LINE_BYTES {
                return Err(self.error_at(
                    self.line_no + 1,
                    ReadErrorKind::InvalidValue {
                        key: "line".into(),
                        message: format!("longer than {MAX_LINE_BYTES} bytes"),
                    },
                ));
            }
        }
        if self.buf.is_empty() {
            return Ok(None);
        }
        self.line_no += 1;
        while matches!(self.buf.last(), Some(b'\n' | b'\r')) {
            self.buf.pop();
        }
        Ok(Some(self.line_no))
    }
}

// ---------------------------------------------------------------------------------------------
// Records.

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Keyword {
    Flaser,
    RobotLaser1,
    Odom,
    Param,
    Other,
}

fn keyword(line: &[u8]) -> Keyword {
    let start = line
        .iter()
        .position(|b| !b.is_ascii_whitespace())
        .unwrap_or(line.len());
    let rest = &line[start..];
    let end = rest
        .iter()
        .position(|b| b.is_ascii_whitespace())
        .unwrap_or(rest.len());
    match &rest[..end] {
        b"FLASER" => Keyword::Flaser,
        b"ROBOTLASER1" => Keyword::RobotLaser1,
        b"ODOM" => Keyword::Odom,
        b"PARAM" => Keyword::Param,
        _ => Keyword::Other,
    }
}

/// The whitespace-separated fields after the keyword, or an error when the line is not UTF-8.
fn fields<'a>(line: &'a [u8], record: &str) -> Result<Vec<&'a str>, ReadErrorKind> {
    let text = std::str::from_utf8(line).map_err(|e| ReadErrorKind::InvalidValue {
        key: record.to_string(),
        message: format!(
            "the line is not UTF-8 text (bad byte at column {})",
            e.valid_up_to() + 1
        ),
    })?;
    Ok(text.split_ascii_whitespace().skip(1).collect())
}

fn shown(text: &str) -> String {
    const MAX: usize = 40;
    if text.chars().count() <= MAX {
        text.to_string()
    } else {
        let mut s: String = text.chars().take(MAX).collect();
        s.push_str("...");
        s
    }
}

fn number<T: std::str::FromStr>(f: &[&str], i: usize, record: &str) -> Result<T, ReadErrorKind> {
    f[i].parse().map_err(|_| ReadErrorKind::NotANumber {
        record: record.to_string(),
        index: i,
        text: shown(f[i]),
    })
}

/// A number that must be finite (poses, timestamps, angles).
fn finite(f: &[&str], i: usize, record: &str, key: &str) -> Result<f64, ReadErrorKind> {
    let v: f64 = number(f, i, record)?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(ReadErrorKind::InvalidValue {
            key: format!("{record} {key}"),
            message: format!("`{}` is not a finite number", shown(f[i])),
        })
    }
}

/// A beam or remission count.
fn count(f: &[&str], i: usize, record: &str, key: &str) -> Result<usize, ReadErrorKind> {
    let v: f64 = number(f, i, record)?;
    if v >= 0.0 && v.fract() == 0.0 && v <= MAX_BEAMS as f64 {
        Ok(v as usize)
    } else {
        Err(ReadErrorKind::InvalidValue {
            key: format!("{record} {key}"),
            message: format!("`{}` is not a count from 0 to {MAX_BEAMS}", shown(f[i])),
        })
    }
}

fn need(f: &[&str], expected: usize, record: &str) -> Result<(), ReadErrorKind> {
    if f.len() < expected {
        Err(ReadErrorKind::TooFewFields {
            record: record.to_string(),
            expected,
            found: f.len(),
        })
    } else {
        Ok(())
    }
}

fn ranges(f: &[&str], first: usize, n: usize, record: &str) -> Result<Vec<f32>, ReadErrorKind> {
    (first..first + n).map(|i| number(f, i, record)).collect()
}

fn pose_at(f: &[&str], i: usize, record: &str, names: [&str; 3]) -> Result<Pose2, ReadErrorKind> {
    Ok(pose2(
        finite(f, i, record, names[0])?,
        finite(f, i + 1, record, names[1])?,
        finite(f, i + 2, record, names[2])?,
    ))
}

struct LaserLine {
    scan: Scan,
    logged_pose: Pose2,
    odom_pose: Pose2,
}

/// What the no-return rule has learnt from the lines read so far.
#[derive(Debug, Clone, Copy, Default)]
struct NoReturnState {
    /// A high code (>= 81.825 m) has been seen: 50.0 / 51.x / 32.767 are ordinary readings.
    high_code_seen: bool,
}

fn is_high_code(r: f32) -> bool {
    f64::from(r) >= DEFAULT_RANGE_MAX_M
}

fn is_low_code(r: f32) -> bool {
    let r = f64::from(r);
    (r - 50.0).abs() <= CODE_TOLERANCE_M
        || (r - 32.767).abs() <= 0.0005
        || (NO_RETURN_51_LO_M - CODE_TOLERANCE_M..=NO_RETURN_51_HI_M + CODE_TOLERANCE_M)
            .contains(&r)
}

/// `range_max_m` for one scan by the rule of the module documentation.
fn range_max_for(ranges: &[f32], options: &CarmenOptions, state: &mut NoReturnState) -> f64 {
    if let Some(code) = options.no_return_m {
        return f64::from(code) - CODE_TOLERANCE_M;
    }
    if !state.high_code_seen && ranges.iter().any(|&r| is_high_code(r)) {
        state.high_code_seen = true;
    }
    let low_codes = !state.high_code_seen;
    let is_code = |r: f32| is_high_code(r) || (low_codes && is_low_code(r));
    let finite = || ranges.iter().copied().filter(|r| r.is_finite());
    let largest_ordinary = finite()
        .filter(|&r| !is_code(r))
        .map(f64::from)
        .fold(f64::NEG_INFINITY, f64::max);
    let smallest_top_code = finite()
        .filter(|&r| is_code(r) && f64::from(r) > largest_ordinary)
        .map(f64::from)
        .fold(f64::INFINITY, f64::min);
    if smallest_top_code.is_finite() {
        (smallest_top_code - CODE_TOLERANCE_M).max(largest_ordinary)
    } else {
        DEFAULT_RANGE_MAX_M
    }
}

fn parse_flaser(
    line: &[u8],
    options: &CarmenOptions,
    state: &mut NoReturnState,
) -> Result<LaserLine, ReadErrorKind> {
    const R: &str = "FLASER";
    let f = fields(line, R)?;
    need(&f, 1, R)?;
    let n = count(&f, 0, R, "num_readings")?;
    // n, the ranges, x y theta odom_x odom_y odom_theta, ipc_timestamp (hostname and logger_ts optional).
    need(&f, n + 8, R)?;
    let ranges_m = ranges(&f, 1, n, R)?;
    let logged_pose = pose_at(&f, n + 1, R, ["x", "y", "theta"])?;
    let odom_pose = pose_at(&f, n + 4, R, ["odom_x", "odom_y", "odom_theta"])?;
    let stamp_s = finite(&f, n + 7, R, "ipc_timestamp")?;
    // Angles are rounded to float32, the precision of a ROS LaserScan: the same scan read from a
    // bag converted from this log then has bit-identical beam angles, so it gets the same answer.
    let angle_increment_rad = if n >= 2 {
        (std::f64::consts::PI / (n - 1) as f64) as f32 as f64
    } else {
        0.0
    };
    let range_max_m = range_max_for(&ranges_m, options, state);
    Ok(LaserLine {
        scan: Scan {
            stamp_s,
            angle_min_rad: -std::f64::consts::FRAC_PI_2 as f32 as f64,
            angle_increment_rad,
            range_min_m: options.range_min_m,
            range_max_m,
            ranges_m,
        },
        logged_pose,
        odom_pose,
    })
}

fn parse_robotlaser1(
    line: &[u8],
    options: &CarmenOptions,
    state: &mut NoReturnState,
) -> Result<LaserLine, ReadErrorKind> {
    const R: &str = "ROBOTLASER1";
    // After n and the ranges: n_rem, remissions, laser pose (3), robot pose (3), tv rv fwd side
    // turn_axis (5), ipc_timestamp.
    const TAIL: usize = 1 + 3 + 3 + 5 + 1;
    let f = fields(line, R)?;
    need(&f, 8 + TAIL, R)?;
    let start_angle = finite(&f, 1, R, "start_angle")?;
    let fov: f64 = number(&f, 2, R)?;
    let ang_res: f64 = number(&f, 3, R)?;
    let max_range: f64 = number(&f, 4, R)?;
    number::<f64>(&f, 5, R)?; // accuracy
    number::<f64>(&f, 6, R)?; // remission_mode
    let n = count(&f, 7, R, "num_readings")?;
    need(&f, 8 + n + TAIL, R)?;
    let ranges_m = ranges(&f, 8, n, R)?;
    let m = count(&f, 8 + n, R, "num_remissions")?;
    need(&f, 8 + n + m + TAIL, R)?;
    for i in 9 + n..9 + n + m {
        number::<f64>(&f, i, R)?;
    }
    let base = 9 + n + m;
    let logged_pose = pose_at(&f, base, R, ["laser_x", "laser_y", "laser_theta"])?;
    let odom_pose = pose_at(&f, base + 3, R, ["robot_x", "robot_y", "robot_theta"])?;
    for i in base + 6..base + 11 {
        number::<f64>(&f, i, R)?;
    }
    let stamp_s = finite(&f, base + 11, R, "ipc_timestamp")?;
    let angle_increment_rad = if ang_res.is_finite() && ang_res != 0.0 {
        ang_res
    } else if fov.is_finite() && n >= 2 {
        fov / (n - 1) as f64
    } else {
        0.0
    };
    let mut range_max_m = range_max_for(&ranges_m, options, state);
    if max_range.is_finite() && max_range > 0.0 {
        range_max_m = range_max_m.min(max_range - CODE_TOLERANCE_M);
    }
    Ok(LaserLine {
        scan: Scan {
            stamp_s,
            angle_min_rad: start_angle,
            angle_increment_rad,
            range_min_m: options.range_min_m,
            range_max_m,
            ranges_m,
        },
        logged_pose,
        odom_pose,
    })
}

fn parse_odom(line: &[u8]) -> Result<OdometryRecord, ReadErrorKind> {
    const R: &str = "ODOM";
    let f = fields(line, R)?;
    // x y theta tv rv accel ipc_timestamp (hostname and logger_ts optional).
    need(&f, 7, R)?;
    let odom_from_base = pose_at(&f, 0, R, ["x", "y", "theta"])?;
    for i in 3..6 {
        number::<f64>(&f, i, R)?;
    }
    let stamp_s = finite(&f, 6, R, "ipc_timestamp")?;
    Ok(OdometryRecord {
        stamp_s,
        odom_from_base,
    })
}

/// `PARAM robot_frontlaser_offset <value> ...`: the value, when the line is that parameter and the
/// value is a finite number.
fn parse_frontlaser_offset(line: &[u8]) -> Option<f64> {
    let text = std::str::from_utf8(line).ok()?;
    let mut words = text.split_ascii_whitespace().skip(1);
    if words.next()? != "robot_frontlaser_offset" {
        return None;
    }
    words.next()?.parse().ok().filter(|v: &f64| v.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts() -> CarmenOptions {
        CarmenOptions::default()
    }

    #[test]
    fn keywords_are_the_first_word() {
        assert_eq!(keyword(b"FLASER 1 2"), Keyword::Flaser);
        assert_eq!(keyword(b"  ODOM 1"), Keyword::Odom);
        assert_eq!(keyword(b"ROBOTLASER1"), Keyword::RobotLaser1);
        assert_eq!(keyword(b"FLASERX 1"), Keyword::Other);
        assert_eq!(keyword(b"RLASER 180"), Keyword::Other);
        assert_eq!(keyword(b"# FLASER"), Keyword::Other);
        assert_eq!(keyword(b""), Keyword::Other);
        assert_eq!(keyword(b"\xff\xfe"), Keyword::Other);
    }

    fn range_max(ranges: &[f32]) -> f64 {
        range_max_for(ranges, &opts(), &mut NoReturnState::default())
    }

    #[test]
    fn no_return_rule() {
        // 50.0 on top: just below it.
        assert!((range_max(&[1.0, 49.91, 50.0]) - 49.995).abs() < 1e-5);
        // 81.83 and 81.91 both on top: the smaller.
        assert!((range_max(&[1.0, 81.91, 81.83]) - 81.825).abs() < 1e-5);
        assert!((range_max(&[1.0, 81.91]) - 81.905).abs() < 1e-5);
        // Low codes are ordinary in a scan or log with high codes.
        let r = range_max(&[50.0, 81.91]);
        assert!(r > 50.0 && r < 81.91);
        let mut state = NoReturnState::default();
        range_max_for(&[1.0, 81.91], &opts(), &mut state);
        assert_eq!(
            range_max_for(&[1.0, 51.06], &opts(), &mut state),
            DEFAULT_RANGE_MAX_M
        );
        // 51.x band, and real readings next to it.
        assert!((range_max(&[3.0, 51.06, 51.11]) - 51.055).abs() < 1e-5);
        assert!(range_max(&[3.0, 51.05]) < 51.05f32 as f64);
        assert_eq!(range_max(&[3.0, 51.74]), DEFAULT_RANGE_MAX_M);
        assert_eq!(range_max(&[3.0, 32.77]), DEFAULT_RANGE_MAX_M);
        assert!(range_max(&[3.0, 32.767]) < 32.767);
        // No code: the default.
        assert_eq!(range_max(&[1.0, 2.0]), DEFAULT_RANGE_MAX_M);
        assert_eq!(range_max(&[]), DEFAULT_RANGE_MAX_M);
        // All codes: all invalid.
        assert!(range_max(&[50.0, 50.0]) < 50.0);
        // Override.
        let o = CarmenOptions {
            no_return_m: Some(40.0),
            range_min_m: 0.1,
        };
        let r = range_max_for(&[1.0, 81.83], &o, &mut NoReturnState::default());
        assert!((r - 39.995).abs() < 1e-5);
    }

    #[test]
    fn flaser_line_parses() {
        let line = b"FLASER 3 1.5 81.83 nan 1 2 0.5 3 4 -0.5 12.25 host 12.3";
        let l = parse_flaser(line, &opts(), &mut NoReturnState::default()).unwrap();
        assert_eq!(l.scan.len(), 3);
        assert_eq!(l.scan.stamp_s, 12.25);
        assert!((l.scan.angle_increment_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-7);
        assert_eq!(
            l.scan.angle_increment_rad,
            std::f64::consts::FRAC_PI_2 as f32 as f64
        );
        assert_eq!(l.scan.valid_count(), 1);
        assert_eq!(l.logged_pose.translation.x, 1.0);
        assert_eq!(l.odom_pose.translation.y, 4.0);
        assert!(parse_flaser(
            b"FLASER 0 1 2 3 4 5 6 7",
            &opts(),
            &mut NoReturnState::default()
        )
        .is_ok());
        assert!(parse_flaser(
            b"FLASER 1 2.0 1 2 3 4 5 6 7",
            &opts(),
            &mut NoReturnState::default()
        )
        .is_ok());
    }

    #[test]
    fn param_offset() {
        assert_eq!(
            parse_frontlaser_offset(b"PARAM robot_frontlaser_offset 0.25 nohost 0"),
            Some(0.25)
        );
        assert_eq!(
            parse_frontlaser_offset(b"PARAM robot_rearlaser_offset 0.25"),
            None
        );
        assert_eq!(
            parse_frontlaser_offset(b"PARAM robot_frontlaser_offset x"),
            None
        );
    }
}
