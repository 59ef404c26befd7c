//! Reference poses a user gives for their queries: a CSV `index,x,y,theta[,localizable]` (as in
//! `../shared/data/cases/*/gt.csv`) or a TUM trajectory `stamp x y z qx qy qz qw` (as `evo` reads and
//! writes), matched to the query scans by stamp.

use super::Reference;
use crate::error::{ReadError, ReadErrorKind};
use crate::geometry::{pose2, Pose2};
use std::path::Path;

/// How a reference pose names its query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum QueryKey {
    /// By the query's 0-based index among the laser scans of the query file.
    Index(usize),
    /// By the scan's stamp [s].
    Stamp(f64),
}

/// One reference pose as a ground-truth file gives it.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruthPose {
    /// Which query it belongs to.
    pub key: QueryKey,
    /// The reference `map_from_laser`.
    pub map_from_laser: Pose2,
    /// The file's own localizable flag, when it has one (the cases' `localizable` column).
    pub localizable: Option<bool>,
}

/// Reads a ground-truth file: TUM when the name ends in `.tum`, or when it is not `.csv` and its first
/// data line is eight numbers separated by blanks; a CSV with a header otherwise.
pub fn read_ground_truth(path: &Path) -> Result<Vec<GroundTruthPose>, ReadError> {
    let text = std::fs::read_to_string(path).map_err(|e| ReadError::io(path, e))?;
    let extension = path
        .extension()
        .map(|e| e.to_string_lossy().to_lowercase())
        .unwrap_or_default();
    let looks_like_tum = || {
        data_lines(&text).next().is_some_and(|(_, line)| {
            let fields: Vec<&str> = line.split_whitespace().collect();
            fields.len() == 8 && fields.iter().all(|f| f.parse::<f64>().is_ok())
        })
    };
    if extension == "tum" || (extension != "csv" && looks_like_tum()) {
        parse_tum(path, &text)
    } else {
        parse_csv(path, &text)
    }
}

/// Reads a CSV with a header naming at least `index,x,y,theta` (optionally `localizable`), like
/// `../shared/data/cases/*/gt.csv`. A row without a `localizable` column counts as localizable.
pub fn read_reference_csv(path: &Path) -> Result<Vec<Reference>, ReadError> {
    let text = std::fs::read_to_string(path).map_err(|e| ReadError::io(path, e))?;
    Ok(parse_csv(path, &text)?
        .into_iter()
        .filter_map(|p| match p.key {
            QueryKey::Index(index) => Some(Reference {
                index,
                map_from_laser: p.map_from_laser,
                localizable: p.localizable.unwrap_or(true),
            }),
            QueryKey::Stamp(_) => None,
        })
        .collect())
}

/// Non-empty lines that are not `#` comments, with their 1-based line numbers.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(n, l)| (n + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

fn parse_csv(path: &Path, text: &str) -> Result<Vec<GroundTruthPose>, ReadError> {
    let mut lines = data_lines(text);
    let Some((header_line, header)) = lines.next() else {
        return Err(ReadError::new(path, ReadErrorKind::Empty));
    };
    let columns: Vec<&str> = header.split(',').map(str::trim).collect();
    let column = |name: &'static str| {
        columns
            .iter()
            .position(|c| *c == name)
            .ok_or_else(|| ReadError::at_line(path, header_line, ReadErrorKind::MissingKey(name)))
    };
    let (ci, cx, cy, ct) = (
        column("index")?,
        column("x")?,
        column("y")?,
        column("theta")?,
    );
    let cl = columns.iter().position(|c| *c == "localizable");
    let mut out = Vec::new();
    for (line_number, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() < columns.len() {
            return Err(ReadError::at_line(
                path,
                line_number,
                ReadErrorKind::TooFewFields {
                    record: "CSV row".into(),
                    expected: columns.len(),
                    found: fields.len(),
                },
            ));
        }
        let number = |i: usize| number_field(path, line_number, "CSV row", i, fields[i]);
        let index = number(ci)?;
        if !(index >= 0.0 && index.fract() == 0.0) {
            return Err(ReadError::at_line(
                path,
                line_number,
                ReadErrorKind::InvalidValue {
                    key: "index".into(),
                    message: format!("{index} is not a scan index"),
                },
            ));
        }
        let localizable = cl.map(|c| number(c).map(|v| v != 0.0)).transpose()?;
        out.push(GroundTruthPose {
            key: QueryKey::Index(index as usize),
            map_from_laser: pose2(number(cx)?, number(cy)?, number(ct)?),
            localizable,
        });
    }
    Ok(out)
}

fn parse_tum(path: &Path, text: &str) -> Result<Vec<GroundTruthPose>, ReadError> {
    let mut out = Vec::new();
    for (line_number, line) in data_lines(text) {
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.len() != 8 {
            return Err(ReadError::at_line(
                path,
                line_number,
                ReadErrorKind::InvalidValue {
                    key: "TUM pose".into(),
                    message: format!(
                        "expected 8 values `stamp x y z qx qy qz qw`, got {}",
                        fields.len()
                    ),
                },
            ));
        }
        let mut v = [0.0; 8];
        for (i, (slot, text)) in v.iter_mut().zip(&fields).enumerate() {
            *slot = number_field(path, line_number, "TUM pose", i, text)?;
        }
        let [stamp, x, y, _z, qx, qy, qz, qw] = v;
        let norm = (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
        if norm <= 1e-6 {
            return Err(ReadError::at_line(
                path,
                line_number,
                ReadErrorKind::InvalidValue {
                    key: "quaternion".into(),
                    message: "qx qy qz qw is zero, not a rotation".into(),
                },
            ));
        }
        // The yaw of the (normalised) quaternion: the rotation about the map's z axis.
        let (qx, qy, qz, qw) = (qx / norm, qy / norm, qz / norm, qw / norm);
        let yaw = (2.0 * (qw * qz + qx * qy)).atan2(1.0 - 2.0 * (qy * qy + qz * qz));
        out.push(GroundTruthPose {
            key: QueryKey::Stamp(stamp),
            map_from_laser: pose2(x, y, yaw),
            localizable: None,
        });
    }
    if out.is_empty() {
        return Err(ReadError::new(path, ReadErrorKind::Empty));
    }
    Ok(out)
}

fn number_field(
    path: &Path,
    line_number: usize,
    record: &str,
    index: usize,
    text: &str,
) -> Result<f64, ReadError> {
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => Err(ReadError::at_line(
            path,
            line_number,
            ReadErrorKind::NotANumber {
                record: record.into(),
                index,
                text: text.into(),
            },
        )),
    }
}

/// For each query stamp [s], the reference whose key names it: the same index, or the nearest stamp
/// within `stamp_tolerance_s`. `None` where no reference matches (such a query is reported, not scored).
pub fn match_to_queries(
    poses: &[GroundTruthPose],
    query_stamps_s: &[f64],
    stamp_tolerance_s: f64,
) -> Vec<Option<GroundTruthPose>> {
    let mut matched = vec![None; query_stamps_s.len()];
    let mut stamped: Vec<(f64, &GroundTruthPose)> = Vec::new();
    for pose in poses {
        match pose.key {
            QueryKey::Index(i) => {
                if let Some(slot) = matched.get_mut(i) {
                    *slot = Some(pose.clone());
                }
            }
            QueryKey::Stamp(s) => stamped.push((s, pose)),
        }
    }
    if stamped.is_empty() {
        return matched;
    }
    stamped.sort_by(|a, b| a.0.total_cmp(&b.0));
    for (slot, &stamp) in matched.iter_mut().zip(query_stamps_s) {
        // The nearest reference stamp: one of the two around the insertion point.
        let at = stamped.partition_point(|(s, _)| *s < stamp);
        let nearest = [at.checked_sub(1), Some(at)]
            .into_iter()
            .flatten()
            .filter_map(|i| stamped.get(i))
            .min_by(|a, b| (a.0 - stamp).abs().total_cmp(&(b.0 - stamp).abs()));
        if let Some((s, pose)) = nearest {
            if (s - stamp).abs() <= stamp_tolerance_s {
                *slot = Some((*pose).clone());
            }
        }
    }
    matched
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::heading;
    use std::io::Write as _;

    fn file(name: &str, text: &str) -> (tempfile::TempDir, std::path::PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(name);
        std::fs::File::create(&path)
            .unwrap()
            .write_all(text.as_bytes())
            .unwrap();
        (dir, path)
    }

    #[test]
    fn reads_the_cases_reference() {
        let path = Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../shared/data/cases/intel/gt.csv"
        ));
        let refs = read_reference_csv(path).unwrap();
        assert_eq!(refs.len(), 455);
        assert_eq!(refs.iter().filter(|r| r.localizable).count(), 292);
        assert!((refs[0].map_from_laser.translation.x - 13.0248).abs() < 1e-9);
    }

    #[test]
    fn tum_is_detected_by_content_and_gives_the_yaw() {
        // A yaw of 3 rad about z: qz = sin(1.5), qw = cos(1.5).
        let line = format!(
            "# stamp x y z qx qy qz qw\n10.0 1.5 -2.0 0 0 0 {} {}\n",
            1.5f64.sin(),
            1.5f64.cos()
        );
        let (_dir, path) = file("gt.txt", &line);
        let poses = read_ground_truth(&path).unwrap();
        assert_eq!(poses.len(), 1);
        assert_eq!(poses[0].key, QueryKey::Stamp(10.0));
        assert!((heading(&poses[0].map_from_laser) - 3.0).abs() < 1e-12);
        assert_eq!(poses[0].localizable, None);
    }

    #[test]
    fn stamps_match_within_the_tolerance_only() {
        let at = |s: f64| GroundTruthPose {
            key: QueryKey::Stamp(s),
            map_from_laser: pose2(s, 0.0, 0.0),
            localizable: None,
        };
        let poses = [at(1.0), at(2.0), at(3.0)];
        let matched = match_to_queries(&poses, &[0.995, 2.004, 2.5, 3.02], 0.01);
        let x: Vec<Option<f64>> = matched
            .iter()
            .map(|m| m.as_ref().map(|p| p.map_from_laser.translation.x))
            .collect();
        assert_eq!(x, vec![Some(1.0), Some(2.0), None, None]);
    }

    #[test]
    fn malformed_files_name_the_line() {
        let (_d, path) = file("gt.tum", "1 2 3 0 0 0 0 1\n2 2 3 0 0 x 0 1\n");
        let e = read_ground_truth(&path).unwrap_err().to_string();
        assert!(e.contains("gt.tum, line 2") && e.contains("`x`"), "{e}");
        let (_d, path) = file("gt.tum", "1 2 3 0 0 0 1\n");
        let e = read_ground_truth(&path).unwrap_err().to_string();
        assert!(
            e.contains("line 1") && e.contains("expected 8 values"),
            "{e}"
        );
        let (_d, path) = file("gt.tum", "1 2 3 0 0 0 0 0\n");
        let e = read_ground_truth(&path).unwrap_err().to_string();
        assert!(e.contains("not a rotation"), "{e}");
        let (_d, path) = file("gt.csv", "index,x,y\n0,1,2\n");
        let e = read_ground_truth(&path).unwrap_err().to_string();
        assert!(
            e.contains("gt.csv, line 1: missing required key `theta`"),
            "{e}"
        );
        let (_d, path) = file("gt.csv", "index,x,y,theta\n0,1,2,0\n1,1,2\n");
        let e = read_ground_truth(&path).unwrap_err().to_string();
        assert!(
            e.contains("gt.csv, line 3") && e.contains("3 fields"),
            "{e}"
        );
        let (_d, path) = file("gt.csv", "index,x,y,theta\n-1,1,2,0\n");
        let e = read_ground_truth(&path).unwrap_err().to_string();
        assert!(
            e.contains("line 2") && e.contains("not a scan index"),
            "{e}"
        );
        let (_d, path) = file("gt.csv", "\n\n");
        let e = read_ground_truth(&path).unwrap_err().to_string();
        assert!(e.contains("empty"), "{e}");
    }
}
