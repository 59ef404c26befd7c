//! ROS map_server maps: a YAML file naming an image (PGM P5/P2 or PNG) and its placement, read exactly as
//! nav2's `map_io` reads it, and written back the way `map_saver` writes a trinary map.
//!
//! Image row 0 is the *top* of the map; the grid stores row 0 at the bottom (ROS OccupancyGrid).
//! For each pixel, `shade` is the mean of its colour channels in [0, 1] (alpha averaged in for trinary
//! images that have one), `occ = negate ? shade : 1 - shade`, and:
//! - `trinary`: occ > occupied_thresh -> 100, occ < free_thresh -> 0, else -1;
//! - `scale`: as trinary, but in between -> round(99 * ... ) percent, and a non-opaque pixel -> -1;
//! - `raw`: round(shade * 255) if it is within 0..=100, else -1.

use crate::error::{ReadError, ReadErrorKind, WriteError};
use crate::geometry::{heading, pose2};
use crate::map::{OccupancyGrid, FREE, MAX_CELLS, OCCUPIED, UNKNOWN};
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};
use yaml_rust2::{Yaml, YamlLoader};

/// How pixel values become cell values (the map_server `mode` key).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapMode {
    /// Free, occupied or unknown, by the two thresholds.
    Trinary,
    /// Free and occupied by the thresholds, in-between values kept as percentages.
    Scale,
    /// The pixel value is the cell value.
    Raw,
}

impl MapMode {
    /// The YAML spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            MapMode::Trinary => "trinary",
            MapMode::Scale => "scale",
            MapMode::Raw => "raw",
        }
    }
}

/// The YAML keys of a map_server map.
#[derive(Debug, Clone, PartialEq)]
pub struct MapMetadata {
    /// The image file, resolved against the YAML's folder.
    pub image: PathBuf,
    /// Cell side [m].
    pub resolution_m: f64,
    /// `origin: [x, y, yaw]`: pose of the lower-left corner of the image in the map frame [m, m, rad].
    pub origin: [f64; 3],
    /// `negate`: whether white means occupied.
    pub negate: bool,
    /// `occupied_thresh` in [0, 1].
    pub occupied_thresh: f64,
    /// `free_thresh` in [0, 1].
    pub free_thresh: f64,
    /// `mode` (default trinary).
    pub mode: MapMode,
}

/// A map as read from disk: the grid and the metadata it came with.
#[derive(Debug, Clone)]
pub struct MapServerMap {
    /// The occupancy grid, row 0 at the bottom.
    pub grid: OccupancyGrid,
    /// The YAML's keys.
    pub metadata: MapMetadata,
}

/// Reads a map_server YAML and its image.
pub fn read_map(yaml_path: &Path) -> Result<MapServerMap, ReadError> {
    let metadata = read_metadata(yaml_path)?;
    let image = decode_image(&metadata.image)?;
    let grid = grid_from_image(&image, &metadata)
        .map_err(|e| ReadError::new(&metadata.image, ReadErrorKind::Image(e.to_string())))?;
    Ok(MapServerMap { grid, metadata })
}

/// Reads and checks only the YAML of a map.
pub fn read_metadata(yaml_path: &Path) -> Result<MapMetadata, ReadError> {
    let text = fs::read_to_string(yaml_path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::InvalidData {
            ReadError::new(yaml_path, ReadErrorKind::Yaml("not UTF-8 text".into()))
        } else {
            ReadError::io(yaml_path, e)
        }
    })?;
    if text.trim().is_empty() {
        return Err(ReadError::new(yaml_path, ReadErrorKind::Empty));
    }
    let docs = YamlLoader::load_from_str(&text).map_err(|e| {
        ReadError::at_line(
            yaml_path,
            e.marker().line(),
            ReadErrorKind::Yaml(e.to_string()),
        )
    })?;
    let doc = match docs.first() {
        Some(doc @ Yaml::Hash(_)) => doc,
        _ => {
            return Err(ReadError::new(
                yaml_path,
                ReadErrorKind::Yaml("expected a mapping of keys to values".into()),
            ))
        }
    };
    let bad = |key: &str, message: String| {
        ReadError::new(
            yaml_path,
            ReadErrorKind::InvalidValue {
                key: key.to_string(),
                message,
            },
        )
    };
    let require = |key: &'static str| -> Result<&Yaml, ReadError> {
        match &doc[key] {
            Yaml::BadValue => Err(ReadError::new(yaml_path, ReadErrorKind::MissingKey(key))),
            value => Ok(value),
        }
    };
    let number = |key: &'static str| -> Result<f64, ReadError> {
        let value = require(key)?;
        yaml_number(value)
            .ok_or_else(|| bad(key, format!("expected a number, got {}", describe(value))))
    };

    let image_name = match require("image")? {
        Yaml::String(s) if !s.trim().is_empty() => s.trim().to_string(),
        other => {
            return Err(bad(
                "image",
                format!("expected a file name, got {}", describe(other)),
            ))
        }
    };
    let image = {
        let p = Path::new(&image_name);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            yaml_path.parent().unwrap_or(Path::new("")).join(p)
        }
    };
    let resolution_m = number("resolution")?;
    if !(resolution_m.is_finite() && resolution_m > 0.0) {
        return Err(bad(
            "resolution",
            format!("must be positive, got {resolution_m}"),
        ));
    }
    let origin_value = require("origin")?;
    let origin = match origin_value
        .as_vec()
        .map(|v| v.iter().map(yaml_number).collect::<Vec<_>>())
    {
        Some(v) if v.len() == 3 && v.iter().all(|x| x.is_some_and(f64::is_finite)) => [
            v[0].unwrap_or(0.0),
            v[1].unwrap_or(0.0),
            v[2].unwrap_or(0.0),
        ],
        _ => {
            return Err(bad(
                "origin",
                format!(
                    "expected [x, y, yaw] with 3 finite numbers, got {}",
                    describe(origin_value)
                ),
            ))
        }
    };
    let negate = match require("negate")? {
        Yaml::Integer(0) | Yaml::Boolean(false) => false,
        Yaml::Integer(1) | Yaml::Boolean(true) => true,
        other => {
            return Err(bad(
                "negate",
                format!("expected 0 or 1, got {}", describe(other)),
            ))
        }
    };
    let occupied_thresh = number("occupied_thresh")?;
    let free_thresh = number("free_thresh")?;
    for (key, value) in [
        ("occupied_thresh", occupied_thresh),
        ("free_thresh", free_thresh),
    ] {
        if !(0.0..=1.0).contains(&value) {
            return Err(bad(key, format!("must lie in [0, 1], got {value}")));
        }
    }
    if free_thresh > occupied_thresh {
        return Err(bad(
            "free_thresh",
            format!("{free_thresh} is above occupied_thresh {occupied_thresh}"),
        ));
    }
    let mode = match &doc["mode"] {
        Yaml::BadValue => MapMode::Trinary,
        Yaml::String(s) => match s.as_str() {
            "trinary" => MapMode::Trinary,
            "scale" => MapMode::Scale,
            "raw" => MapMode::Raw,
            other => {
                return Err(bad(
                    "mode",
                    format!("expected trinary, scale or raw, got `{other}`"),
                ))
            }
        },
        other => {
            return Err(bad(
                "mode",
                format!("expected a word, got {}", describe(other)),
            ))
        }
    };
    Ok(MapMetadata {
        image,
        resolution_m,
        origin,
        negate,
        occupied_thresh,
        free_thresh,
        mode,
    })
}

fn yaml_number(value: &Yaml) -> Option<f64> {
    match value {
        Yaml::Real(_) => value.as_f64(),
        Yaml::Integer(i) => Some(*i as f64),
        _ => None,
    }
}

fn describe(value: &Yaml) -> String {
    match value {
        Yaml::Real(s) => s.clone(),
        Yaml::Integer(i) => i.to_string(),
        Yaml::String(s) => format!("\"{s}\""),
        Yaml::Boolean(b) => b.to_string(),
        // The elements, so that `[nan, 0, 0]` reads as what it is, not as "a list of 3".
        Yaml::Array(a) if a.len() <= 8 => {
            let items: Vec<String> = a.iter().map(describe).collect();
            format!("[{}]", items.join(", "))
        }
        Yaml::Array(a) => format!("a list of {}", a.len()),
        Yaml::Hash(_) => "a mapping".into(),
        Yaml::Null => "nothing".into(),
        _ => "an unreadable value".into(),
    }
}

/// Decodes an image file, with errors naming the image.
fn decode_image(path: &Path) -> Result<image::DynamicImage, ReadError> {
    let bytes = fs::read(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            ReadError::new(
                path,
                ReadErrorKind::MissingReferencedFile(path.to_path_buf()),
            )
        } else {
            ReadError::io(path, e)
        }
    })?;
    if bytes.is_empty() {
        return Err(ReadError::new(path, ReadErrorKind::Empty));
    }
    check_binary_pnm_length(path, &bytes)?;
    let mut reader = image::ImageReader::new(std::io::Cursor::new(&bytes))
        .with_guessed_format()
        .map_err(|e| ReadError::io(path, e))?;
    if reader.format().is_none() {
        return Err(ReadError::new(
            path,
            ReadErrorKind::UnknownFormat("not a PGM, PPM or PNG image".into()),
        ));
    }
    let mut limits = image::Limits::default();
    limits.max_alloc = Some((MAX_CELLS as u64) * 4);
    reader.limits(limits);
    reader
        .decode()
        .map_err(|e| ReadError::new(path, ReadErrorKind::Image(e.to_string())))
}

/// A binary PGM/PPM whose pixel data is shorter than its header promises is reported with the byte
/// offset where the data stops, before the decoder sees it.
fn check_binary_pnm_length(path: &Path, bytes: &[u8]) -> Result<(), ReadError> {
    let channels = match bytes.get(..2) {
        Some(b"P5") => 1u64,
        Some(b"P6") => 3,
        _ => return Ok(()),
    };
    // Header: magic, width, height, maxval, each separated by whitespace and `#` comments, then one
    // whitespace byte before the data.
    let mut pos = 2;
    let mut fields = [0u64; 3];
    for field in &mut fields {
        loop {
            match bytes.get(pos) {
                Some(b) if b.is_ascii_whitespace() => pos += 1,
                Some(b'#') => {
                    while bytes.get(pos).is_some_and(|&b| b != b'\n') {
                        pos += 1;
                    }
                }
                _ => break,
            }
        }
        let start = pos;
        while bytes.get(pos).is_some_and(u8::is_ascii_digit) {
            pos += 1;
        }
        let text = std::str::from_utf8(&bytes[start..pos]).unwrap_or("");
        match text.parse::<u64>() {
            Ok(v) => *field = v,
            Err(_) => {
                return Err(ReadError::at_byte(
                    path,
                    start as u64,
                    ReadErrorKind::Image("malformed PNM header: expected a number".into()),
                ))
            }
        }
    }
    let [width, height, maxval] = fields;
    let data_start = pos as u64 + 1;
    let bytes_per_sample = if maxval > 255 { 2 } else { 1 };
    let expected = width
        .saturating_mul(height)
        .saturating_mul(channels * bytes_per_sample);
    let available = (bytes.len() as u64).saturating_sub(data_start);
    if available < expected {
        return Err(ReadError::at_byte(
            path,
            bytes.len() as u64,
            ReadErrorKind::Truncated(format!(
                "{width} x {height} image needs {expected} bytes of pixels from byte {data_start}, the file ends after {available}"
            )),
        ));
    }
    Ok(())
}

/// Converts a decoded image to cells, following nav2 `map_io::loadMapFromFile`.
fn grid_from_image(
    image: &image::DynamicImage,
    meta: &MapMetadata,
) -> Result<OccupancyGrid, crate::error::MapError> {
    let (width, height) = (image.width() as usize, image.height() as usize);
    let has_alpha = image.color().has_alpha();
    let rgba = image.to_rgba16();
    let mut cells = vec![UNKNOWN; width.saturating_mul(height)];
    for (x, y, pixel) in rgba.enumerate_pixels() {
        let [r, g, b, a] = pixel.0.map(|c| c as f64 / 65535.0);
        let mut sum = r + g + b;
        let mut count = 3.0;
        if meta.mode == MapMode::Trinary && has_alpha {
            sum += a;
            count += 1.0;
        }
        let shade = sum / count;
        let occ = if meta.negate { shade } else { 1.0 - shade };
        let value = match meta.mode {
            MapMode::Trinary => trinary(occ, meta),
            MapMode::Scale => {
                if a < 1.0 {
                    UNKNOWN
                } else if occ > meta.occupied_thresh {
                    OCCUPIED
                } else if occ < meta.free_thresh {
                    FREE
                } else {
                    let span = (meta.occupied_thresh - meta.free_thresh).max(f64::EPSILON);
                    (((occ - meta.free_thresh) / span) * 99.0)
                        .round()
                        .clamp(0.0, 99.0) as i8
                }
            }
            MapMode::Raw => {
                let raw = (shade * 255.0).round();
                if (0.0..=100.0).contains(&raw) {
                    raw as i8
                } else {
                    UNKNOWN
                }
            }
        };
        let row = height - 1 - y as usize;
        cells[row * width + x as usize] = value;
    }
    let [ox, oy, oyaw] = meta.origin;
    OccupancyGrid::new(width, height, meta.resolution_m, pose2(ox, oy, oyaw), cells)
}

fn trinary(occ: f64, meta: &MapMetadata) -> i8 {
    if occ > meta.occupied_thresh {
        OCCUPIED
    } else if occ < meta.free_thresh {
        FREE
    } else {
        UNKNOWN
    }
}

/// Writes a grid as a trinary map_server map: `yaml_path` and a PGM beside it with the same stem.
/// Pixels are 254 (free), 0 (occupied) and 205 (unknown), as `map_saver` writes them; thresholds
/// 0.65 / 0.196. Cells between free and occupied are written as unknown.
pub fn write_map(grid: &OccupancyGrid, yaml_path: &Path) -> Result<PathBuf, WriteError> {
    let pgm_path = yaml_path.with_extension("pgm");
    let image_name = pgm_path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "map.pgm".into());
    let (w, h) = (grid.width(), grid.height());
    let mut pgm = format!(
        "P5\n# CREATOR: cifloc {:.3} m/pix\n{w} {h}\n255\n",
        grid.resolution_m()
    )
    .into_bytes();
    pgm.reserve(w * h);
    for row in (0..h).rev() {
        for &value in &grid.cells()[row * w..(row + 1) * w] {
            pgm.push(match value {
                FREE => 254,
                OCCUPIED => 0,
                _ => 205,
            });
        }
    }
    let origin = grid.map_from_grid();
    let mut yaml = String::new();
    let _ = writeln!(yaml, "image: {image_name}");
    let _ = writeln!(yaml, "mode: trinary");
    let _ = writeln!(yaml, "resolution: {}", fmt_float(grid.resolution_m()));
    let _ = writeln!(
        yaml,
        "origin: [{}, {}, {}]",
        fmt_float(origin.translation.x),
        fmt_float(origin.translation.y),
        fmt_float(heading(origin))
    );
    let _ = writeln!(yaml, "negate: 0");
    let _ = writeln!(yaml, "occupied_thresh: 0.65");
    let _ = writeln!(yaml, "free_thresh: 0.196");
    if let Some(dir) = yaml_path.parent().filter(|d| !d.as_os_str().is_empty()) {
        fs::create_dir_all(dir).map_err(|source| WriteError {
            path: dir.to_path_buf(),
            source,
        })?;
    }
    fs::write(&pgm_path, pgm).map_err(|source| WriteError {
        path: pgm_path.clone(),
        source,
    })?;
    fs::write(yaml_path, yaml).map_err(|source| WriteError {
        path: yaml_path.to_path_buf(),
        source,
    })?;
    Ok(pgm_path)
}

/// A float with at most 9 decimals (a nanometre), trailing zeros trimmed but always with a decimal
/// point, so YAML reads a real and the grid arithmetic's rounding noise does not show.
fn fmt_float(value: f64) -> String {
    if !value.is_finite() {
        return format!("{value}");
    }
    let text = format!("{value:.9}");
    let text = text.trim_end_matches('0');
    let text = if text.ends_with('.') {
        format!("{text}0")
    } else {
        text.to_string()
    };
    if text == "-0.0" {
        "0.0".into()
    } else {
        text
    }
}

/// True for a path that looks like a map_server YAML.
pub fn is_map_yaml(path: &Path) -> bool {
    matches!(
        path.extension().and_then(|e| e.to_str()),
        Some("yaml") | Some("yml")
    ) && !path.is_dir()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fmt_float_round_trips() {
        for v in [0.05, -17.805808, 0.0, 1e-7, 3.0, -2.93826] {
            assert_eq!(fmt_float(v).parse::<f64>().unwrap(), v);
            assert!(fmt_float(v).contains('.'));
        }
        assert_eq!(fmt_float(-11.700000000000001), "-11.7");
        assert_eq!(fmt_float(-1e-12), "0.0");
    }
}
