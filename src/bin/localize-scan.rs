//! `localize-scan`: where is this laser scan in this map?
//!
//! The main job localizes every scan of a ROS 2 bag or CARMEN log in a map_server map; `build-map`
//! makes such a map from a log with corrected poses; `info` shows what a map, bag or log holds.

use anyhow::{bail, Context, Result};
use cifloc::build_map::{build_map, BuildMapConfig};
use cifloc::geometry::heading;
use cifloc::io::{self, map_server, ScanRecord, ScanSourceKind};
use cifloc::localizer::{Localization, LocalizerConfig, MapIndex, Method as LocalizeMethod};
use cifloc::map::OccupancyGrid;
use cifloc::verify::Status;
use clap::{Args, Parser, Subcommand, ValueEnum};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(
    name = "localize-scan",
    version,
    about = "Global localization of one 2D laser scan in an occupancy-grid map, no initial guess",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    localize: LocalizeArgs,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Build a map_server map from a CARMEN log whose FLASER poses are corrected (map-frame) poses.
    BuildMap(BuildMapArgs),
    /// Show what a map (YAML), ROS 2 bag or CARMEN log holds, as this tool reads it.
    Info(InfoArgs),
    /// Convert the laser scans (and raw odometry) of a CARMEN log into a ROS 2 bag (MCAP, CDR).
    Convert(ConvertArgs),
    /// Run the protocol of EVAL.md: on corrected logs (map from the first half, queries from the second)
    /// or on a case (map, queries, reference CSV), and print the figures per building.
    Eval(EvalArgs),
}

#[derive(Args, Debug)]
struct EvalArgs {
    /// Corrected CARMEN logs (map-frame poses): each is one building.
    #[arg(long, value_name = "CORRECTED_LOG")]
    log: Vec<PathBuf>,
    /// A case directory holding map.yaml, queries.clf (or queries_ros2/) and gt.csv, as in
    /// ../shared/data/cases.
    #[arg(long, value_name = "DIR")]
    case: Vec<PathBuf>,
    /// Every `*-corrected.log.gz` in this folder, in name order (e.g. ../shared/data/radish-corrected).
    #[arg(long, value_name = "DIR")]
    all: Option<PathBuf>,
    /// Methods to compare, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "auto")]
    methods: Vec<Method>,
    /// Use every N-th query only.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    every: u64,
    /// Worker threads; 1 for the published time figures (queries then do not compete for cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Write results.jsonl (one line per query and method) and summary.json here.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Localizer settings (TOML), as for the main command.
    #[arg(long, value_name = "FILE.toml")]
    config: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct ConvertArgs {
    /// The CARMEN log (.clf, .log, .gz).
    #[arg(long)]
    log: PathBuf,
    /// Which laser scans: `A..B`, `A..`, `..B`, `first-half`, `second-half` (default: all).
    #[arg(long, value_name = "RANGE")]
    scans: Option<String>,
    /// Keep every N-th scan of the range.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    every: u64,
    /// The bag directory to create (metadata.yaml + NAME_0.mcap).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
}

#[derive(Args, Debug)]
struct LocalizeArgs {
    /// The map: a map_server YAML (image + resolution + origin).
    #[arg(long, value_name = "MAP.yaml")]
    map: Option<PathBuf>,
    /// The query scans: a ROS 2 bag directory, an .mcap file, or a CARMEN log (.clf, .log, .gz).
    #[arg(long, value_name = "QUERIES")]
    scans: Option<PathBuf>,
    /// LaserScan topic of a bag (default: the only one).
    #[arg(long)]
    topic: Option<String>,
    /// Localize every N-th scan only.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    every: u64,
    /// Stop after this many localized scans.
    #[arg(long)]
    limit: Option<usize>,
    /// Output: a readable table, or one JSON object per scan (the EVAL.md contract).
    #[arg(long, value_enum, default_value_t = Format::Text)]
    format: Format,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Which localizer: the layered default, the CIF fast path alone, or branch and bound alone.
    #[arg(long, value_enum, default_value_t = Method::Auto)]
    method: Method,
    /// Localizer settings (TOML, sections per stage as in `LocalizerConfig`; unset keys keep their
    /// defaults).
    #[arg(long, value_name = "FILE.toml")]
    config: Option<PathBuf>,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
enum Format {
    Text,
    Jsonl,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
enum Method {
    Auto,
    Cif,
    Bnb,
}

#[derive(Args, Debug)]
struct BuildMapArgs {
    /// A CARMEN log with corrected poses (e.g. ../shared/data/radish-corrected/intel-corrected.log.gz).
    #[arg(long, value_name = "CORRECTED_LOG")]
    log: PathBuf,
    /// Which laser scans to use: `A..B` (0-based, B excluded), `A..`, `..B`, `first-half` or
    /// `second-half` (N/2 by integer division, as EVAL.md splits a log). Default: all.
    #[arg(long, value_name = "RANGE")]
    scans: Option<String>,
    /// Cell side, in metres.
    #[arg(long, default_value_t = 0.05)]
    resolution: f64,
    /// Output YAML; the PGM is written beside it with the same name.
    #[arg(long, value_name = "maps/NAME.yaml")]
    out: PathBuf,
    /// Also render the map as a PNG here, to look at.
    #[arg(long, value_name = "PATH.png")]
    png: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct InfoArgs {
    /// A map_server YAML, a ROS 2 bag (directory or .mcap) or a CARMEN log.
    path: PathBuf,
    /// For a bag: the LaserScan topic whose scans are summarised (default: the only one).
    #[arg(long)]
    topic: Option<String>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let outcome = match cli.command {
        Some(Command::BuildMap(args)) => run_build_map(&args),
        Some(Command::Info(args)) => run_info(&args),
        Some(Command::Convert(args)) => run_convert(&args),
        Some(Command::Eval(args)) => run_eval(&args),
        None => run_localize(&cli.localize),
    };
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("localize-scan: error: {error:#}");
            ExitCode::from(2)
        }
    }
}

/// A half-open range of scan indices chosen on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ScanRange {
    Indices(Option<usize>, Option<usize>),
    FirstHalf,
    SecondHalf,
}

impl ScanRange {
    fn parse(text: &str) -> Result<Self> {
        match text {
            "first-half" => return Ok(Self::FirstHalf),
            "second-half" => return Ok(Self::SecondHalf),
            _ => {}
        }
        let Some((a, b)) = text.split_once("..") else {
            bail!("--scans `{text}`: expected A..B, A.., ..B, first-half or second-half");
        };
        let bound = |s: &str| -> Result<Option<usize>> {
            if s.is_empty() {
                Ok(None)
            } else {
                s.parse()
                    .map(Some)
                    .with_context(|| format!("--scans `{text}`: `{s}` is not a scan index"))
            }
        };
        let (a, b) = (bound(a)?, bound(b)?);
        if let (Some(a), Some(b)) = (a, b) {
            if a >= b {
                bail!("--scans `{text}` selects no scan");
            }
        }
        Ok(Self::Indices(a, b))
    }

    /// The concrete bounds for a log of `total` scans.
    fn bounds(self, total: usize) -> (usize, usize) {
        match self {
            Self::FirstHalf => (0, total / 2),
            Self::SecondHalf => (total / 2, total),
            Self::Indices(a, b) => (a.unwrap_or(0), b.unwrap_or(total).min(total)),
        }
    }
}

fn run_build_map(args: &BuildMapArgs) -> Result<()> {
    let started = Instant::now();
    let range = args.scans.as_deref().map(ScanRange::parse).transpose()?;
    let records: Vec<ScanRecord> =
        io::carmen::open_laser_scans(&args.log)?.collect::<Result<_, _>>()?;
    let (start, end) = range.map_or((0, records.len()), |r| r.bounds(records.len()));
    let chosen = records.get(start..end).unwrap_or(&[]);
    if chosen.is_empty() {
        bail!(
            "{}: no laser scans in {start}..{end} (the log has {})",
            args.log.display(),
            records.len()
        );
    }
    let posed: Vec<_> = chosen
        .iter()
        .filter_map(|r| r.logged_pose.as_ref().map(|p| (p, &r.scan)))
        .collect();
    if posed.len() < chosen.len() {
        bail!("{}: some scans carry no pose", args.log.display());
    }
    let config = BuildMapConfig {
        resolution_m: args.resolution,
        ..BuildMapConfig::default()
    };
    let grid = build_map(posed.iter().copied(), &config)
        .with_context(|| format!("building a map from {}", args.log.display()))?;
    let pgm = map_server::write_map(&grid, &args.out)?;
    if let Some(png) = &args.png {
        io::png::write_grid_png(&grid, png)?;
    }
    let (free, occupied, unknown) = grid.state_counts();
    eprintln!(
        "built {} x {} cells at {} m from scans {start}..{end} of {} ({} scans) in {:.1} s: {free} free, {occupied} occupied, {unknown} unknown",
        grid.width(),
        grid.height(),
        grid.resolution_m(),
        args.log.display(),
        chosen.len(),
        started.elapsed().as_secs_f64()
    );
    println!("{}", args.out.display());
    println!("{}", pgm.display());
    Ok(())
}

fn run_convert(args: &ConvertArgs) -> Result<()> {
    let range = args.scans.as_deref().map(ScanRange::parse).transpose()?;
    let records: Vec<ScanRecord> =
        io::carmen::open_laser_scans(&args.log)?.collect::<Result<_, _>>()?;
    let (start, end) = range.map_or((0, records.len()), |r| r.bounds(records.len()));
    let scans: Vec<_> = records
        .get(start..end)
        .unwrap_or(&[])
        .iter()
        .step_by(args.every as usize)
        .map(|r| r.scan.clone())
        .collect();
    if scans.is_empty() {
        bail!("{}: no laser scans in {start}..{end}", args.log.display());
    }
    if args.out.join("metadata.yaml").exists() {
        bail!(
            "{}: a bag is already there; not overwriting it",
            args.out.display()
        );
    }
    // Odometry within the scans' time span; ODOM lines stamped 0 (the corrected poses that corrected
    // logs repeat after each scan) are not odometry and are left out.
    let (first, last) = (scans[0].stamp_s, scans[scans.len() - 1].stamp_s);
    let odometry: Vec<_> = io::carmen::read_odometry(&args.log)?
        .into_iter()
        .filter(|o| o.stamp_s > 0.0 && o.stamp_s >= first && o.stamp_s <= last)
        .collect();
    let mcap = io::rosbag_writer::write_bag(&args.out, &scans, &odometry)?;
    eprintln!(
        "wrote {} scans (scans {start}..{end} every {}) and {} odometry messages",
        scans.len(),
        args.every,
        odometry.len()
    );
    println!("{}", mcap.display());
    Ok(())
}

/// One building's evaluation input: a grid, the queries, and their references.
struct EvalCase {
    name: String,
    grid: OccupancyGrid,
    queries: Vec<ScanRecord>,
    references: Vec<Option<cifloc::eval::Reference>>,
}

fn eval_case_from_log(log: &Path) -> Result<EvalCase> {
    let records: Vec<ScanRecord> = io::carmen::open_laser_scans(log)?.collect::<Result<_, _>>()?;
    let half = records.len() / 2;
    let posed: Vec<_> = records[..half]
        .iter()
        .filter_map(|r| r.logged_pose.as_ref().map(|p| (p, &r.scan)))
        .collect();
    let grid = build_map(posed.iter().copied(), &BuildMapConfig::default())
        .with_context(|| format!("building the map of {}", log.display()))?;
    let field = grid.distance_field();
    let mut queries = Vec::new();
    let mut references = Vec::new();
    for (k, r) in records[half..].iter().enumerate() {
        let pose = r
            .logged_pose
            .with_context(|| format!("{}: scan {} has no pose", log.display(), r.index))?;
        let (localizable, _) = cifloc::eval::localizable(&r.scan, &pose, &field);
        let mut query = r.clone();
        query.index = k;
        query.logged_pose = None;
        query.odom_pose = None;
        queries.push(query);
        references.push(Some(cifloc::eval::Reference {
            index: k,
            map_from_laser: pose,
            localizable,
        }));
    }
    let name = log
        .file_name()
        .map(|n| n.to_string_lossy().replace("-corrected.log.gz", ""))
        .unwrap_or_default();
    Ok(EvalCase {
        name,
        grid,
        queries,
        references,
    })
}

fn eval_case_from_dir(dir: &Path) -> Result<EvalCase> {
    let grid = map_server::read_map(&dir.join("map.yaml"))?.grid;
    let queries_path = if dir.join("queries.clf").exists() {
        dir.join("queries.clf")
    } else {
        dir.join("queries_ros2")
    };
    let queries: Vec<ScanRecord> = io::open_scans(&queries_path, None)?
        .map(|r| {
            r.map(|mut q| {
                q.logged_pose = None;
                q.odom_pose = None;
                q
            })
        })
        .collect::<Result<_, _>>()?;
    let mut references = vec![None; queries.len()];
    for r in cifloc::eval::read_reference_csv(&dir.join("gt.csv"))? {
        if let Some(slot) = references.get_mut(r.index) {
            *slot = Some(r);
        }
    }
    let name = dir
        .file_name()
        .map(|n| format!("case {}", n.to_string_lossy()))
        .unwrap_or_default();
    Ok(EvalCase {
        name,
        grid,
        queries,
        references,
    })
}

fn run_eval(args: &EvalArgs) -> Result<()> {
    use cifloc::eval::{classify, summarize, Scored, Summary};
    use rayon::prelude::*;
    let mut logs = args.log.clone();
    if let Some(dir) = &args.all {
        let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("{}: cannot list the folder", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.to_string_lossy().ends_with("-corrected.log.gz"))
            .collect();
        if found.is_empty() {
            bail!("{}: no *-corrected.log.gz in this folder", dir.display());
        }
        found.sort();
        logs.extend(found);
    }
    if logs.is_empty() && args.case.is_empty() {
        bail!("give --log CORRECTED_LOG, --all DIR or --case DIR (several allowed)");
    }
    set_threads(args.threads)?;
    let config = load_config(args.config.as_deref())?;
    let mut cases = Vec::new();
    for log in &logs {
        cases.push(eval_case_from_log(log)?);
    }
    for dir in &args.case {
        cases.push(eval_case_from_dir(dir)?);
    }
    let mut results = Vec::new();
    // The estimated trajectory per building and method, TUM format (`stamp x y z qx qy qz qw`, as
    // `evo` reads it): localized answers only.
    let mut trajectories: Vec<(String, String)> = Vec::new();
    let mut table: Vec<(String, Method, Summary, f64, f64)> = Vec::new();
    let mut totals: std::collections::BTreeMap<String, Vec<Scored>> = Default::default();
    for case in &cases {
        let started = Instant::now();
        let index = MapIndex::build(&case.grid, &config)?;
        let index_s = started.elapsed().as_secs_f64();
        let chosen: Vec<usize> = (0..case.queries.len())
            .filter(|&k| (k as u64).is_multiple_of(args.every))
            .filter(|&k| case.references[k].as_ref().is_some_and(|r| r.localizable))
            .collect();
        for &method in &args.methods {
            let m = match method {
                Method::Auto => LocalizeMethod::Auto,
                Method::Cif => LocalizeMethod::Cif,
                Method::Bnb => LocalizeMethod::Bnb,
            };
            let progress = indicatif::ProgressBar::new(chosen.len() as u64).with_style(
                indicatif::ProgressStyle::with_template(
                    "{msg} [{bar:30}] {pos}/{len} queries, {elapsed}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            progress.set_message(format!(
                "{} {}",
                case.name,
                format!("{method:?}").to_lowercase()
            ));
            let answers: Vec<Localization> = chosen
                .par_iter()
                .map(|&k| {
                    let answer = index.localize(&case.queries[k].scan, m);
                    progress.inc(1);
                    answer
                })
                .collect();
            progress.finish_and_clear();
            let mut scored = Vec::new();
            let mut fast = 0usize;
            let mut tum = String::new();
            for (&k, a) in chosen.iter().zip(&answers) {
                let reference = case.references[k].as_ref().map(|r| r.map_from_laser);
                let Some(reference) = reference else { continue };
                let localized = (a.status == Status::Localized)
                    .then_some(())
                    .and(a.map_from_laser);
                let (outcome, errors) = classify(localized.as_ref(), &reference);
                if let Some(p) = localized {
                    let half = heading(&p) / 2.0;
                    tum.push_str(&format!(
                        "{:.6} {} {} 0 0 0 {} {}\n",
                        case.queries[k].scan.stamp_s,
                        p.translation.x,
                        p.translation.y,
                        half.sin(),
                        half.cos()
                    ));
                }
                if !a.stats.fallback_ran {
                    fast += 1;
                }
                let s = Scored {
                    outcome,
                    errors,
                    time_ms: a.stats.total_ms,
                };
                scored.push(s);
                totals.entry(format!("{method:?}")).or_default().push(s);
                let mut line = json_line(&case.queries[k], a);
                line["building"] = case.name.clone().into();
                line["requested_method"] = format!("{method:?}").to_lowercase().into();
                line["outcome"] = serde_json::to_value(outcome)?;
                line["gt"] = serde_json::json!([
                    reference.translation.x,
                    reference.translation.y,
                    heading(&reference)
                ]);
                line["error_m"] = errors.map(|e| e.0).into();
                line["error_deg"] = errors.map(|e| e.1.to_degrees()).into();
                results.push(line);
            }
            trajectories.push((
                format!(
                    "{}-{}.tum",
                    case.name.replace(' ', "-"),
                    format!("{method:?}").to_lowercase()
                ),
                tum,
            ));
            let fast_share = 100.0 * fast as f64 / scored.len().max(1) as f64;
            table.push((
                case.name.clone(),
                method,
                summarize(&scored),
                fast_share,
                index_s,
            ));
        }
    }
    let fmt = |v: Option<f64>, scale: f64, digits: usize| {
        v.map_or("-".into(), |v| format!("{:.*}", digits, v * scale))
    };
    println!(
        "| building | method | n | correct % | wrong % | abstained % | precision | median err m / deg | p95 err m / deg | median ms | p95 ms | fast path % | index s |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut rows: Vec<(String, String, Summary, String, String)> = table
        .iter()
        .map(|(name, m, s, fast, idx)| {
            (
                name.clone(),
                format!("{m:?}").to_lowercase(),
                s.clone(),
                format!("{fast:.0}"),
                format!("{idx:.1}"),
            )
        })
        .collect();
    for (method, scored) in &totals {
        rows.push((
            "**total**".into(),
            method.to_lowercase(),
            summarize(scored),
            "".into(),
            "".into(),
        ));
    }
    for (name, method, s, fast, idx) in &rows {
        println!(
            "| {name} | {method} | {} | {:.1} | {:.1} | {:.1} | {} | {} / {} | {} / {} | {} | {} | {fast} | {idx} |",
            s.n,
            s.correct_pct,
            s.wrong_pct,
            s.abstained_pct,
            fmt(s.precision, 1.0, 3),
            fmt(s.median_translation_m, 1.0, 3),
            fmt(s.median_rotation_deg, 1.0, 2),
            fmt(s.p95_translation_m, 1.0, 3),
            fmt(s.p95_rotation_deg, 1.0, 2),
            fmt(s.median_time_ms, 1.0, 1),
            fmt(s.p95_time_ms, 1.0, 1),
        );
    }
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let mut text = String::new();
        for line in &results {
            text.push_str(&line.to_string());
            text.push('\n');
        }
        std::fs::write(out.join("results.jsonl"), text)?;
        for (name, tum) in &trajectories {
            std::fs::write(out.join(name), tum)?;
        }
        let summary: Vec<_> = rows
            .iter()
            .map(|(name, method, s, fast, _)| serde_json::json!({"building": name, "method": method, "summary": s, "fast_path_pct": fast}))
            .collect();
        std::fs::write(
            out.join("summary.json"),
            serde_json::to_string_pretty(&summary)?,
        )?;
    }
    Ok(())
}

fn run_info(args: &InfoArgs) -> Result<()> {
    let path = &args.path;
    if map_server::is_map_yaml(path) {
        let map = map_server::read_map(path)?;
        print_map_info(path, &map);
        return Ok(());
    }
    match io::scan_source_kind(path) {
        ScanSourceKind::RosBag => {
            let info = io::rosbag::bag_info(path)?;
            print_bag_info(&info);
        }
        ScanSourceKind::Carmen => {
            if args.topic.is_some() {
                bail!("{}: --topic applies to ROS 2 bags only", path.display());
            }
            let info = io::carmen::log_info(path)?;
            print_log_info(path, &info);
        }
    }
    print_scan_summary(path, args.topic.as_deref())
}

fn print_bag_info(info: &io::rosbag::BagInfo) {
    println!("ROS 2 bag {}", info.path.display());
    for file in &info.files {
        println!("  file         {}", file.display());
    }
    let compression = if info.compression.is_empty() {
        "no chunks".to_string()
    } else {
        info.compression.join(", ")
    };
    println!("  chunks       {compression}");
    println!("  messages     {}", info.message_count);
    if let (Some(start), Some(_)) = (info.start_ns, info.end_ns) {
        println!(
            "  time span    {:.3} s from {:.3} s (log time since the epoch)",
            info.duration_s(),
            start as f64 * 1e-9
        );
    }
    println!("  topics");
    for topic in &info.topics {
        let span = match (topic.first_log_time_ns, topic.last_log_time_ns) {
            (Some(a), Some(b)) => format!("{:.3} .. {:.3} s", a as f64 * 1e-9, b as f64 * 1e-9),
            _ => "no messages".into(),
        };
        println!(
            "    {:<20} {:<28} {:>8} msgs  {}  {span}",
            topic.name, topic.message_type, topic.message_count, topic.message_encoding
        );
    }
}

fn print_log_info(path: &Path, info: &io::carmen::LogInfo) {
    println!("CARMEN log {}", path.display());
    println!(
        "  records      {} FLASER, {} ROBOTLASER1, {} ODOM, {} other lines skipped",
        info.flaser_count, info.robotlaser1_count, info.odom_count, info.skipped_lines
    );
    if let Some(max) = info.max_range_m {
        println!("  max value    {max} m (no-return codes included)");
    }
    if let Some(offset) = info.frontlaser_offset_m {
        println!("  laser offset {offset} m (PARAM robot_frontlaser_offset, not applied)");
    }
}

fn print_map_info(path: &Path, map: &map_server::MapServerMap) {
    let grid: &OccupancyGrid = &map.grid;
    let (free, occupied, unknown) = grid.state_counts();
    let n = (grid.width() * grid.height()) as f64;
    let origin = grid.map_from_grid();
    println!("map {}", path.display());
    println!("  image        {}", map.metadata.image.display());
    println!(
        "  size         {} x {} cells at {} m = {:.2} x {:.2} m",
        grid.width(),
        grid.height(),
        grid.resolution_m(),
        grid.width() as f64 * grid.resolution_m(),
        grid.height() as f64 * grid.resolution_m()
    );
    println!(
        "  origin       [{}, {}, {}] (x m, y m, yaw rad)",
        origin.translation.x,
        origin.translation.y,
        heading(origin)
    );
    println!(
        "  mode         {}, negate {}, occupied_thresh {}, free_thresh {}",
        map.metadata.mode.as_str(),
        map.metadata.negate as u8,
        map.metadata.occupied_thresh,
        map.metadata.free_thresh
    );
    println!(
        "  cells        {free} free ({:.1} %), {occupied} occupied ({:.1} %), {unknown} unknown ({:.1} %)",
        100.0 * free as f64 / n,
        100.0 * occupied as f64 / n,
        100.0 * unknown as f64 / n
    );
    let corners = grid.corners();
    let (min_x, max_x) = corners
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |a, c| {
            (a.0.min(c.x), a.1.max(c.x))
        });
    let (min_y, max_y) = corners
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |a, c| {
            (a.0.min(c.y), a.1.max(c.y))
        });
    println!("  map extent   x [{min_x:.2}, {max_x:.2}] m, y [{min_y:.2}, {max_y:.2}] m");
}

/// Beams, angles, range limits and invalid beams of every scan, as the localizer will see them.
fn print_scan_summary(path: &Path, topic: Option<&str>) -> Result<()> {
    let stream = io::open_scans(path, topic)?;
    let mut count = 0usize;
    let mut beams = std::collections::BTreeMap::<usize, usize>::new();
    let mut angles = std::collections::BTreeSet::<(i64, i64)>::new();
    let mut limits = std::collections::BTreeSet::<(i64, i64)>::new();
    let (mut total_beams, mut invalid_beams, mut too_few) = (0usize, 0usize, 0usize);
    let (mut first_stamp, mut last_stamp) = (f64::INFINITY, f64::NEG_INFINITY);
    for record in stream {
        let scan = record?.scan;
        count += 1;
        *beams.entry(scan.len()).or_default() += 1;
        angles.insert((
            (scan.angle_min_rad * 1e6).round() as i64,
            (scan.angle_increment_rad * 1e7).round() as i64,
        ));
        limits.insert((
            (scan.range_min_m * 1e3).round() as i64,
            (scan.range_max_m * 1e3).round() as i64,
        ));
        let valid = scan.valid_count();
        total_beams += scan.len();
        invalid_beams += scan.len() - valid;
        if valid < 60 {
            too_few += 1;
        }
        first_stamp = first_stamp.min(scan.stamp_s);
        last_stamp = last_stamp.max(scan.stamp_s);
    }
    println!("laser scans    {count}");
    if count == 0 {
        return Ok(());
    }
    let beams: Vec<String> = beams
        .iter()
        .map(|(b, n)| format!("{b} beams x {n}"))
        .collect();
    println!("  beams        {}", beams.join(", "));
    for (min, inc) in &angles {
        let (min, inc) = (*min as f64 * 1e-6, *inc as f64 * 1e-7);
        println!(
            "  angles       angle_min {min:.6} rad ({:.2} deg), angle_increment {inc:.7} rad ({:.4} deg)",
            min.to_degrees(),
            inc.to_degrees()
        );
    }
    for (lo, hi) in &limits {
        println!(
            "  range limits [{:.3}, {:.3}] m",
            *lo as f64 * 1e-3,
            *hi as f64 * 1e-3
        );
    }
    println!(
        "  invalid      {invalid_beams} of {total_beams} beams ({:.1} %): NaN, inf or outside the range limits",
        100.0 * invalid_beams as f64 / total_beams.max(1) as f64
    );
    println!("  few beams    {too_few} scans have fewer than 60 valid beams");
    println!(
        "  stamps       {first_stamp:.3} .. {last_stamp:.3} s ({:.1} s)",
        last_stamp - first_stamp
    );
    Ok(())
}

/// Sizes rayon's pool (default: all cores).
fn set_threads(threads: Option<usize>) -> Result<()> {
    if let Some(threads) = threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .build_global()
            .context("setting up the worker threads")?;
    }
    Ok(())
}

/// The localizer settings: defaults, overridden by a TOML file when given.
fn load_config(path: Option<&Path>) -> Result<LocalizerConfig> {
    let Some(path) = path else {
        return Ok(LocalizerConfig::default());
    };
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    let config: LocalizerConfig = toml::from_str(&text)
        .with_context(|| format!("{}: not a valid localizer configuration", path.display()))?;
    Ok(config)
}

fn run_localize(args: &LocalizeArgs) -> Result<()> {
    let (Some(map_path), Some(scans_path)) = (&args.map, &args.scans) else {
        bail!("give --map MAP.yaml and --scans QUERIES, or a subcommand (build-map, info); see --help");
    };
    set_threads(args.threads)?;
    let started = Instant::now();
    let map = map_server::read_map(map_path)?;
    eprintln!(
        "map {}: {} x {} cells at {} m, loaded in {:.0} ms",
        map_path.display(),
        map.grid.width(),
        map.grid.height(),
        map.grid.resolution_m(),
        started.elapsed().as_secs_f64() * 1e3
    );
    // Read and check every query before any work: a broken file fails fast with its name.
    let stream = io::open_scans(scans_path, args.topic.as_deref())?;
    let mut queries = Vec::new();
    for record in stream {
        let record = record?;
        if !(record.index as u64).is_multiple_of(args.every) {
            continue;
        }
        queries.push(record);
        if args.limit.is_some_and(|limit| queries.len() >= limit) {
            break;
        }
    }
    eprintln!(
        "queries {}: {} scans selected",
        scans_path.display(),
        queries.len()
    );
    let started = Instant::now();
    let index =
        MapIndex::build(&map.grid, &LocalizerConfig::default()).context("indexing the map")?;
    let s = index.stats();
    eprintln!(
        "map indexed in {:.0} ms (distance field {:.0}, keypoints and triangles {:.0}, ICP trees {:.0}, branch-and-bound grids {:.0}): {} map keypoints, {} triangles, {} occupied points",
        started.elapsed().as_secs_f64() * 1e3,
        s.verify_ms,
        s.features_ms,
        s.icp_ms,
        s.bnb_ms,
        s.map_keypoints,
        s.map_triangles,
        s.map_points
    );
    let method = match args.method {
        Method::Auto => LocalizeMethod::Auto,
        Method::Cif => LocalizeMethod::Cif,
        Method::Bnb => LocalizeMethod::Bnb,
    };
    // Scans are independent: localize them in parallel, print in input order.
    use rayon::prelude::*;
    let answers: Vec<Localization> = queries
        .par_iter()
        .map(|q| index.localize(&q.scan, method))
        .collect();
    let mut out = std::io::stdout().lock();
    use std::io::Write as _;
    if args.format == Format::Text {
        writeln!(
            out,
            "{:>6} {:>14} {:<10} {:>9} {:>9} {:>8} {:>6} {:>6} {:>7} {:>8}",
            "index", "stamp", "status", "x", "y", "theta", "score", "margin", "method", "time_ms"
        )?;
    }
    for (q, a) in queries.iter().zip(&answers) {
        match args.format {
            Format::Jsonl => writeln!(out, "{}", json_line(q, a))?,
            Format::Text => {
                let (x, y, t) = a
                    .map_from_laser
                    .map_or((f64::NAN, f64::NAN, f64::NAN), |p| {
                        (p.translation.x, p.translation.y, heading(&p))
                    });
                writeln!(
                    out,
                    "{:>6} {:>14.3} {:<10} {:>9.3} {:>9.3} {:>8.4} {:>6.3} {:>6.3} {:>7} {:>8.1}",
                    q.index,
                    q.scan.stamp_s,
                    a.status.as_str(),
                    x,
                    y,
                    t,
                    a.score,
                    a.margin.unwrap_or(f64::NAN),
                    a.method.map_or("-", |m| m.as_str()),
                    a.stats.total_ms
                )?;
            }
        }
    }
    let localized = answers
        .iter()
        .filter(|a| a.status == Status::Localized)
        .count();
    eprintln!(
        "{} scans: {localized} localized, {} ambiguous, {} not found",
        answers.len(),
        answers
            .iter()
            .filter(|a| a.status == Status::Ambiguous)
            .count(),
        answers
            .iter()
            .filter(|a| a.status == Status::NotFound)
            .count()
    );
    Ok(())
}

/// One line of the EVAL.md output contract, plus diagnostics.
fn json_line(query: &ScanRecord, a: &Localization) -> serde_json::Value {
    let pose = a.map_from_laser;
    serde_json::json!({
        "index": query.index,
        "stamp": query.scan.stamp_s,
        "status": a.status.as_str(),
        "x": pose.map(|p| p.translation.x),
        "y": pose.map(|p| p.translation.y),
        "theta": pose.map(|p| heading(&p)),
        "score": a.score,
        "time_ms": a.stats.total_ms,
        "method": a.method.map(|m| m.as_str()),
        "margin": a.margin,
        "runner_up": a.runner_up.map(|r| serde_json::json!({
            "x": r.map_from_laser.translation.x,
            "y": r.map_from_laser.translation.y,
            "theta": heading(&r.map_from_laser),
            "score": r.score,
            "method": r.method.as_str(),
        })),
        "best_candidate": a.best_candidate.map(|p| [p.translation.x, p.translation.y, heading(&p)]),
        "hit_fraction": a.hit_fraction,
        "through_wall_fraction": a.through_wall_fraction,
        "paths_agree": a.paths_agree,
        "covariance": a.covariance.map(|c| [c[(0, 0)], c[(0, 1)], c[(0, 2)], c[(1, 1)], c[(1, 2)], c[(2, 2)]]),
        "stats": a.stats,
    })
}
