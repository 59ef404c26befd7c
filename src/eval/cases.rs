//! Evaluation cases: a map, its query scans and their references, built from a corrected log (EVAL.md's
//! split), from a case directory like `../shared/data/cases/intel`, or from a user's own files.

use super::ground_truth::{match_to_queries, read_ground_truth};
use super::{localizable, Reference};
use crate::build_map::{build_map, BuildMapConfig, BuildMapError};
use crate::error::ReadError;
use crate::io::{self, map_server, ScanRecord};
use crate::map::OccupancyGrid;
use std::path::{Path, PathBuf};

/// Stamp tolerance of the default user-case matching [s].
pub const DEFAULT_STAMP_TOLERANCE_S: f64 = 0.01;

/// One building's evaluation input.
#[derive(Debug, Clone)]
pub struct EvalCase {
    /// Name in tables and file names (`intel`, `case intel`, ...).
    pub name: String,
    /// The map.
    pub grid: OccupancyGrid,
    /// The query scans, in file order, with no poses (the localizer must not see any).
    pub queries: Vec<ScanRecord>,
    /// The reference of each query; `None` where the ground truth has none (reported, not scored).
    pub references: Vec<Option<Reference>>,
    /// Where the references and the localizable flags came from, for the report.
    pub notes: Vec<String>,
}

/// Why a case could not be built.
#[derive(Debug, thiserror::Error)]
pub enum CaseError {
    /// A file could not be read.
    #[error(transparent)]
    Read(#[from] ReadError),
    /// The map could not be built from the log.
    #[error("{}: building the map: {source}", path.display())]
    BuildMap {
        /// The log.
        path: PathBuf,
        /// What went wrong.
        source: BuildMapError,
    },
    /// A corrected log's scan without a pose.
    #[error("{}: scan {index} has no pose (a corrected log gives every scan its map-frame pose)", path.display())]
    MissingPose {
        /// The log.
        path: PathBuf,
        /// The scan's index.
        index: usize,
    },
}

/// The name a corrected log's building goes by: `intel` for `intel-corrected.log.gz`.
pub fn building_name(log: &Path) -> String {
    let file = log
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    file.strip_suffix("-corrected.log.gz")
        .unwrap_or(&file)
        .to_string()
}

/// EVAL.md's split of a corrected log: the map from the first N/2 scans (build-map's code), the
/// second half as queries, the localizable rule at each query's corrected pose.
pub fn case_from_log(log: &Path) -> Result<EvalCase, CaseError> {
    let records: Vec<ScanRecord> = io::carmen::open_laser_scans(log)?.collect::<Result<_, _>>()?;
    let half = records.len() / 2;
    let mut posed = Vec::with_capacity(half);
    for r in &records[..half] {
        let pose = r.logged_pose.as_ref().ok_or(CaseError::MissingPose {
            path: log.to_path_buf(),
            index: r.index,
        })?;
        posed.push((pose, &r.scan));
    }
    let grid = build_map(posed.iter().copied(), &BuildMapConfig::default()).map_err(|source| {
        CaseError::BuildMap {
            path: log.to_path_buf(),
            source,
        }
    })?;
    let field = grid.distance_field();
    let mut queries = Vec::new();
    let mut references = Vec::new();
    for (k, r) in records[half..].iter().enumerate() {
        let pose = r.logged_pose.ok_or(CaseError::MissingPose {
            path: log.to_path_buf(),
            index: r.index,
        })?;
        references.push(Some(Reference {
            index: k,
            map_from_laser: pose,
            localizable: localizable(&r.scan, &pose, &field).0,
        }));
        queries.push(without_poses(r.clone(), k));
    }
    Ok(EvalCase {
        name: building_name(log),
        grid,
        queries,
        references,
        notes: vec![format!(
            "map from scans 0..{half} of {}, queries {half}..{}, localizable by EVAL.md's rule at the corrected pose",
            log.display(),
            records.len()
        )],
    })
}

/// A case directory as `../shared/data/cases` lays them out: `map.yaml`, `queries.clf` (or the bag
/// `queries_ros2/`) and `gt.csv`. Named `case DIR-NAME`.
pub fn case_from_dir(dir: &Path) -> Result<EvalCase, CaseError> {
    let queries = if dir.join("queries.clf").exists() {
        dir.join("queries.clf")
    } else {
        dir.join("queries_ros2")
    };
    let name = dir
        .file_name()
        .map(|n| format!("case {}", n.to_string_lossy()))
        .unwrap_or_else(|| "case".into());
    case_from_files(
        &name,
        &dir.join("map.yaml"),
        &queries,
        None,
        &dir.join("gt.csv"),
        DEFAULT_STAMP_TOLERANCE_S,
    )
}

/// A user's case: a map_server map, query scans (bag or CARMEN log; `topic` for a bag) and ground
/// truth ([`read_ground_truth`]: CSV by index or TUM by stamp within `stamp_tolerance_s`).
///
/// A query counts when the ground truth's own `localizable` column says so; without one, by EVAL.md's
/// rule on this map at the reference pose.
pub fn case_from_files(
    name: &str,
    map: &Path,
    queries: &Path,
    topic: Option<&str>,
    ground_truth: &Path,
    stamp_tolerance_s: f64,
) -> Result<EvalCase, CaseError> {
    let grid = map_server::read_map(map)?.grid;
    let queries: Vec<ScanRecord> = io::open_scans(queries, topic)?
        .map(|r| {
            r.map(|q| {
                let index = q.index;
                without_poses(q, index)
            })
        })
        .collect::<Result<_, _>>()?;
    let poses = read_ground_truth(ground_truth)?;
    let stamps: Vec<f64> = queries.iter().map(|q| q.scan.stamp_s).collect();
    let matched = match_to_queries(&poses, &stamps, stamp_tolerance_s);
    let field = grid.distance_field();
    let (mut by_file, mut by_rule, mut disagree) = (0usize, 0usize, 0usize);
    let references: Vec<Option<Reference>> = matched
        .into_iter()
        .zip(&queries)
        .map(|(pose, q)| {
            let pose = pose?;
            let by_map = localizable(&q.scan, &pose.map_from_laser, &field).0;
            let counts = match pose.localizable {
                Some(flag) => {
                    by_file += 1;
                    disagree += usize::from(flag != by_map);
                    flag
                }
                None => {
                    by_rule += 1;
                    by_map
                }
            };
            Some(Reference {
                index: q.index,
                map_from_laser: pose.map_from_laser,
                localizable: counts,
            })
        })
        .collect();
    let with_reference = references.iter().flatten().count();
    let mut notes = vec![format!(
        "map {}, queries {} ({} scans), ground truth {}: {with_reference} queries have a reference{}",
        map.display(),
        queries_label(&queries),
        queries.len(),
        ground_truth.display(),
        if with_reference < queries.len() {
            format!(
                ", {} have none (not scored; stamps matched within {stamp_tolerance_s} s)",
                queries.len() - with_reference
            )
        } else {
            String::new()
        }
    )];
    if by_file > 0 {
        notes.push(format!(
            "localizable as the ground truth's own column says for {by_file} queries; EVAL.md's rule on this map disagrees for {disagree} of them"
        ));
    }
    if by_rule > 0 {
        notes.push(format!(
            "localizable by EVAL.md's rule on this map at the reference pose for {by_rule} queries"
        ));
    }
    Ok(EvalCase {
        name: name.to_string(),
        grid,
        queries,
        references,
        notes,
    })
}

fn queries_label(queries: &[ScanRecord]) -> String {
    match (queries.first(), queries.last()) {
        (Some(a), Some(b)) => format!("stamps {:.3} .. {:.3} s", a.scan.stamp_s, b.scan.stamp_s),
        _ => "no scans".into(),
    }
}

/// The query as the localizer may see it: its scan and its index, no logged or odometry pose.
fn without_poses(mut record: ScanRecord, index: usize) -> ScanRecord {
    record.index = index;
    record.logged_pose = None;
    record.odom_pose = None;
    record
}
