//! `localize-scan`: where is this laser scan in this map?
//!
//! The main job localizes every scan of a ROS 2 bag or CARMEN log in a map_server map; `build-map`
//! makes such a map from a log with corrected poses; `info` shows what a map, bag or log holds.

use anyhow::{bail, Context, Result};
use cifloc::build_map::{build_map, BuildMapConfig};
use cifloc::eval::cases::{self, EvalCase};
use cifloc::eval::report;
use cifloc::eval::run::{self, Progress, Selection};
use cifloc::eval::simulate::SimulationConfig;
use cifloc::geometry::heading;
use cifloc::io::{self, map_server, ScanRecord, ScanSourceKind};
use cifloc::localizer::{Localization, LocalizerConfig, MapIndex, Method as LocalizeMethod};
use cifloc::map::OccupancyGrid;
use cifloc::mcl::{Mcl, MclConfig, MclMap, MclStatus, OdometryTrack};
use cifloc::verify::Status;
use clap::{Args, Parser, Subcommand, ValueEnum};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

// The index's look-up arrays on huge pages: fewer TLB misses in every query's random reads.
#[global_allocator]
static ALLOCATOR: cifloc::huge_pages::HugePageAlloc = cifloc::huge_pages::HugePageAlloc;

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
    Eval(Box<EvalArgs>),
    /// EVAL.md "Comparing with MCL": Monte Carlo Localization (single scan, time to fix) against the
    /// one-scan localizer on the same queries of corrected logs or cases, in one run.
    MclCompare(MclCompareArgs),
}

#[derive(Args, Debug)]
struct MclCompareArgs {
    /// Corrected CARMEN logs (map from the first half, queries from the second, as `eval`).
    #[arg(long, value_name = "CORRECTED_LOG")]
    log: Vec<PathBuf>,
    /// Every `*-corrected.log.gz` in this folder, in name order.
    #[arg(long, value_name = "DIR")]
    all: Option<PathBuf>,
    /// Case directories (map.yaml, queries, gt.csv), as `eval --case`.
    #[arg(long, value_name = "DIR")]
    case: Vec<PathBuf>,
    /// Time-to-fix runs per building, their starts spread over the queries.
    #[arg(long, default_value_t = 10)]
    starts: usize,
    /// Scans one time-to-fix run may take before it counts as "no fix".
    #[arg(long, default_value_t = 300)]
    max_scans: usize,
    /// Single-scan part (MCL and the localizer): every N-th localizable query.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    every: u64,
    /// Seed of the filters.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Worker threads; 1 for the published time figures.
    #[arg(long)]
    threads: Option<usize>,
    /// MCL settings (TOML, fields of `MclConfig`; unset keys keep their defaults).
    #[arg(long, value_name = "FILE.toml")]
    mcl_config: Option<PathBuf>,
    /// Localizer settings (TOML), as for the main command.
    #[arg(long, value_name = "FILE.toml")]
    config: Option<PathBuf>,
    /// Write the whole comparison (every run and answer) as mcl_compare.json here.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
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
    /// A case of your own: the map (map_server YAML), with --scans and --gt.
    #[arg(long, value_name = "MAP.yaml")]
    map: Option<PathBuf>,
    /// The query scans of your case: a ROS 2 bag (directory or .mcap) or a CARMEN log.
    #[arg(long, value_name = "QUERIES")]
    scans: Option<PathBuf>,
    /// Ground truth of your case: a CSV `index,x,y,theta[,localizable]` or a TUM trajectory
    /// `stamp x y z qx qy qz qw` (as evo writes), matched to the scans by stamp.
    #[arg(long, value_name = "GROUND_TRUTH")]
    gt: Option<PathBuf>,
    /// LaserScan topic of your case's bag (default: the only one).
    #[arg(long)]
    topic: Option<String>,
    /// Name of your case in the tables (default: the map file's stem).
    #[arg(long)]
    name: Option<String>,
    /// A map_server map with no scans of its own: queries are simulated on it, ray-cast from random
    /// free poses, their true poses the references (repeatable). Cleaner than real scans: the
    /// accuracy is an upper bound, the time is the map's.
    #[arg(long, value_name = "MAP.yaml")]
    simulate: Vec<PathBuf>,
    /// Simulated queries per --simulate map [default: 100].
    #[arg(long, value_name = "N")]
    sim_queries: Option<usize>,
    /// Beams of a simulated scan [default: 181].
    #[arg(long, value_name = "N")]
    sim_beams: Option<usize>,
    /// Field of view of a simulated scan, centred on the heading [degrees; default: 180].
    #[arg(long, value_name = "DEGREES")]
    sim_fov: Option<f64>,
    /// Range limit of a simulated scan [m; default: 30].
    #[arg(long, value_name = "METRES")]
    sim_range: Option<f64>,
    /// Standard deviation of a simulated range's Gaussian noise [m; default: 0.01].
    #[arg(long, value_name = "METRES")]
    sim_noise: Option<f64>,
    /// Smallest distance of a simulated laser pose from a wall [m; default: 0.4].
    #[arg(long, value_name = "METRES")]
    sim_clearance: Option<f64>,
    /// Seed of the simulated poses and noise [default: 1].
    #[arg(long)]
    sim_seed: Option<u64>,
    /// A TUM reference pose matches the scan of the nearest stamp within this many seconds.
    #[arg(long, default_value_t = cases::DEFAULT_STAMP_TOLERANCE_S, value_name = "SECONDS")]
    stamp_tolerance: f64,
    /// Methods to compare, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "auto")]
    methods: Vec<Method>,
    /// Use every N-th query only (query indices that are multiples of N).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    every: u64,
    /// At most N localizable queries per building, evenly spread over them (after --every);
    /// `BUILDING=N` sets one building's cap (repeatable).
    #[arg(long, value_name = "N|BUILDING=N")]
    max_queries: Vec<String>,
    /// Worker threads; 1 for the published time figures (queries then do not compete for cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Write results.jsonl (one line per query and method), summary.json, BUILDING-METHOD.tum
    /// trajectories and REPORT.md with its figures here.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// A paragraph for REPORT.md (e.g. about the machine); repeatable.
    #[arg(long, value_name = "TEXT")]
    note: Vec<String>,
    /// Localizer settings (TOML), as for the main command.
    #[arg(long, value_name = "FILE.toml")]
    config: Option<PathBuf>,
    /// Also compare with MCL (EVAL.md "Comparing with MCL") from this many time-to-fix starts per
    /// building, as `mcl-compare` does; 0: no comparison.
    #[arg(long, default_value_t = 0)]
    mcl_starts: usize,
    /// Scans one MCL time-to-fix run may take before it counts as "no fix".
    #[arg(long, default_value_t = 300)]
    mcl_max_scans: usize,
    /// MCL's single-scan part runs on about this many localizable queries per building, spread evenly.
    #[arg(long, default_value_t = 30)]
    mcl_queries: usize,
    /// MCL settings (TOML, fields of `MclConfig`).
    #[arg(long, value_name = "FILE.toml")]
    mcl_config: Option<PathBuf>,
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
    /// Which localizer: the layered default, the CIF fast path alone, branch and bound alone, or the
    /// Monte Carlo Localization baseline (a particle filter over the scans in order, with odometry).
    #[arg(long, value_enum, default_value_t = LocalizeChoice::Auto)]
    method: LocalizeChoice,
    /// `--method mcl`: where odometry comes from. `auto`: the bag's Odometry topic or the log's ODOM
    /// lines (stamped > 0, interpolated at the scan stamps) when there are any, else the odometry
    /// fields of the scan lines (CARMEN FLASER `odom_x odom_y odom_theta`).
    #[arg(long, value_enum, default_value_t = OdometrySource::Auto)]
    odometry: OdometrySource,
    /// `--method mcl`: the nav_msgs/msg/Odometry topic of a bag (default: the only one).
    #[arg(long)]
    odom_topic: Option<String>,
    /// `--method mcl`: filter settings (TOML, fields of `MclConfig`).
    #[arg(long, value_name = "FILE.toml")]
    mcl_config: Option<PathBuf>,
    /// `--method mcl`: seed of the filter (the same seed repeats a run exactly).
    #[arg(long, default_value_t = 0)]
    seed: u64,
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
enum LocalizeChoice {
    Auto,
    Cif,
    Bnb,
    Mcl,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
enum OdometrySource {
    Auto,
    /// The bag's Odometry topic or the log's ODOM lines.
    Records,
    /// The odometry fields of the scan lines (CARMEN logs).
    ScanFields,
    /// No odometry: every scan is taken as no motion.
    None,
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
        Some(Command::MclCompare(args)) => run_mcl_compare(&args),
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

/// Draws one progress bar per building and method on stderr.
struct ProgressBar(indicatif::ProgressBar);

impl Progress for ProgressBar {
    fn start(&self, building: &str, method: LocalizeMethod, queries: usize) {
        self.0.reset();
        self.0.set_length(queries as u64);
        self.0
            .set_message(format!("{building} {}", method.as_str()));
    }
    fn query_done(&self) {
        self.0.inc(1);
    }
}

/// `--max-queries N` or `--max-queries BUILDING=N`.
fn parse_max_queries(values: &[String]) -> Result<(Option<usize>, BTreeMap<String, usize>)> {
    let mut all = None;
    let mut by_building = BTreeMap::new();
    for value in values {
        let (name, count) = match value.rsplit_once('=') {
            Some((name, count)) => (Some(name), count),
            None => (None, value.as_str()),
        };
        let count: usize = count.parse().ok().filter(|&c| c > 0).with_context(|| {
            format!("--max-queries `{value}`: expected N or BUILDING=N with N >= 1")
        })?;
        match name {
            Some(name) => {
                by_building.insert(name.to_string(), count);
            }
            None => all = Some(count),
        }
    }
    Ok((all, by_building))
}

fn run_eval(args: &EvalArgs) -> Result<()> {
    let mut logs = args.log.clone();
    if let Some(dir) = &args.all {
        logs.extend(corrected_logs_in(dir)?);
    }
    let user_case = match (&args.map, &args.scans, &args.gt) {
        (Some(map), Some(scans), Some(gt)) => Some((map, scans, gt)),
        (None, None, None) => None,
        _ => bail!("a case of your own needs all three of --map MAP.yaml, --scans QUERIES and --gt GROUND_TRUTH"),
    };
    if args.topic.is_some() && user_case.is_none() {
        bail!("--topic applies to --scans of a case given with --map, --scans and --gt");
    }
    if logs.is_empty() && args.case.is_empty() && user_case.is_none() && args.simulate.is_empty() {
        bail!("give --log CORRECTED_LOG, --all DIR, --case DIR (several allowed), --map, --scans and --gt, or --simulate MAP.yaml");
    }
    let simulation = simulation_config(args);
    if args.stamp_tolerance.is_nan() || args.stamp_tolerance < 0.0 {
        bail!("--stamp-tolerance must be a number of seconds >= 0");
    }
    let (max_queries, max_queries_by_building) = parse_max_queries(&args.max_queries)?;
    let selection = Selection {
        every: args.every as usize,
        max_queries,
        max_queries_by_building,
    };
    set_threads(args.threads)?;
    let config = load_config(args.config.as_deref())?;
    let methods: Vec<LocalizeMethod> = args.methods.iter().map(|&m| localize_method(m)).collect();
    let bar = ProgressBar(
        indicatif::ProgressBar::new(0).with_style(
            indicatif::ProgressStyle::with_template(
                "{msg} [{bar:30}] {pos}/{len} queries, {elapsed}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        ),
    );
    // Cases are built and evaluated one at a time, so only one map and its index are held at once
    // beside the results.
    let mut sources: Vec<Box<dyn Fn() -> Result<EvalCase>>> = Vec::new();
    // Per source, the file MCL's odometry comes from and whether it is a corrected log (none for
    // simulated queries).
    let mut odometry_sources: Vec<Option<(PathBuf, bool)>> = Vec::new();
    let message = &bar.0;
    for log in &logs {
        sources.push(Box::new(move || {
            message.set_message(format!("{}: building the map", cases::building_name(log)));
            Ok(cases::case_from_log(log)?)
        }));
        odometry_sources.push(Some((log.clone(), true)));
    }
    for dir in &args.case {
        sources.push(Box::new(move || Ok(cases::case_from_dir(dir)?)));
        odometry_sources.push(Some((case_queries_path(dir), false)));
    }
    if let Some((map, scans, gt)) = user_case {
        let name = args.name.clone().unwrap_or_else(|| {
            map.file_stem()
                .map_or("map".into(), |s| s.to_string_lossy().into_owned())
        });
        sources.push(Box::new(move || {
            Ok(cases::case_from_files(
                &name,
                map,
                scans,
                args.topic.as_deref(),
                gt,
                args.stamp_tolerance,
            )?)
        }));
        odometry_sources.push(Some((scans.clone(), false)));
    }
    for map in &args.simulate {
        let name = format!(
            "sim {}",
            map.file_stem()
                .map_or("map".into(), |s| s.to_string_lossy().into_owned())
        );
        sources.push(Box::new(move || {
            let grid = map_server::read_map(map)?.grid;
            cifloc::eval::simulate::case_from_simulation(&name, grid, &simulation)
                .with_context(|| format!("{}: simulating queries", map.display()))
        }));
        odometry_sources.push(None);
    }
    let mcl_config = load_mcl_config(args.mcl_config.as_deref())?;
    let mut buildings = Vec::new();
    let mut comparisons = Vec::new();
    for (source, odometry) in sources.iter().zip(&odometry_sources) {
        let case = source()?;
        bar.0
            .set_message(format!("{}: indexing the map", case.name));
        let building = run::evaluate_case(case, &config, &methods, &selection, &bar)?;
        // MCL needs the queries' odometry, which simulated queries do not have.
        if let (true, Some((odometry_path, is_log))) = (args.mcl_starts > 0, odometry) {
            bar.0
                .set_message(format!("{}: comparing with MCL", building.case.name));
            let mut case = building.case.clone();
            let localizable = case
                .references
                .iter()
                .flatten()
                .filter(|r| r.localizable)
                .count();
            let compare_config = cifloc::eval::mcl_compare::CompareConfig {
                starts: args.mcl_starts,
                max_scans_per_start: args.mcl_max_scans,
                every: localizable.div_ceil(args.mcl_queries.max(1)).max(1),
                ..Default::default()
            };
            attach_case_odometry(&mut case, odometry_path, *is_log)?;
            let index = MapIndex::build(&case.grid, &config)?;
            let map = MclMap::new(&case.grid, &mcl_config).context("preparing the map for MCL")?;
            comparisons.push(cifloc::eval::mcl_compare::compare(
                &case.name,
                &map,
                &index,
                &case.queries,
                &case.references,
                &compare_config,
            ));
        }
        buildings.push(building);
    }
    bar.0.finish_and_clear();
    print!("{}", report::results_table(&buildings));
    let mut sections = Vec::new();
    if !comparisons.is_empty() {
        let table = cifloc::eval::mcl_compare::markdown_table(&comparisons);
        print!("{table}");
        sections.push(report::ReportSection {
            title: "Against Monte Carlo Localization".into(),
            markdown: mcl_section_text(&mcl_config, args, &table),
        });
    }
    if let Some(out) = &args.out {
        let context = report::ReportContext {
            command: command_line(),
            selection,
            threads: args.threads,
            machine: cifloc::eval::machine::describe(),
            notes: args.note.clone(),
        };
        report::write_outputs(out, &buildings, &context, &sections)?;
    }
    Ok(())
}

/// The report's MCL section: the settings, how to read the table, and the table.
fn mcl_section_text(config: &MclConfig, args: &EvalArgs, table: &str) -> String {
    format!(
        "EVAL.md's baseline: Monte Carlo Localization (src/mcl.rs, as in Probabilistic Robotics and AMCL) \
started with {particles} particles spread uniformly over the map's free cells, odometry motion model \
(alpha {a1}/{a2}/{a3}/{a4}), likelihood-field sensor model ({beams} beams, sigma_hit {sigma} m, product of \
beam likelihoods tempered by the exponent {exponent}), low-variance resampling when N_eff < {neff} N, \
updates after {dist} m or {rot:.0} deg of motion, fed the query scans in order with the log's raw odometry \
(ODOM lines matched by stamp, or by file order where the stamps repeat). `localized` when the main \
cluster's spread is within {sxy} m and {sth:.2} rad.\n\n\
- **single scan**: one update on one query with zero motion, from a fresh uniform filter, on about \
{queries} localizable queries per building, scored by EVAL.md's rules; the localizer's correct rate and \
time are measured on the same queries in the same run.\n\
- **time to fix**: from {starts} starts per building spread over the queries, the scans and the filter's \
computation time until the estimate is within 0.30 m / 3.0 deg and stays so for 5 scans (at most \
{max_scans} scans per start); the log time is the robot's driving time to the fix (0 where the stamps \
repeat). The ratio divides MCL's computation to a fix by the localizer's median time per query: MCL's \
updates are cheap, but it needs the robot to drive (and 5000 particles fail on some starts; more \
particles fix more, see `MclConfig`).\n\n{table}",
        particles = config.particles,
        a1 = config.alpha1,
        a2 = config.alpha2,
        a3 = config.alpha3,
        a4 = config.alpha4,
        beams = config.max_beams,
        sigma = config.sigma_hit_m,
        exponent = config.likelihood_exponent,
        neff = config.resample_neff_ratio,
        dist = config.update_min_translation_m,
        rot = config.update_min_rotation_rad.to_degrees(),
        sxy = config.converged_xy_m,
        sth = config.converged_theta_rad,
        queries = args.mcl_queries,
        starts = args.mcl_starts,
        max_scans = args.mcl_max_scans,
    )
}

/// The command as typed, for the report to say how it was made.
fn command_line() -> String {
    let mut words = vec!["localize-scan".to_string()];
    for arg in std::env::args().skip(1) {
        if arg.is_empty() || arg.contains(|c: char| c.is_whitespace() || "'\"$`\\".contains(c)) {
            words.push(format!("'{}'", arg.replace('\'', r"'\''")));
        } else {
            words.push(arg);
        }
    }
    words.join(" ")
}

fn localize_method(method: Method) -> LocalizeMethod {
    match method {
        Method::Auto => LocalizeMethod::Auto,
        Method::Cif => LocalizeMethod::Cif,
        Method::Bnb => LocalizeMethod::Bnb,
    }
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

/// Settings: the defaults, overridden by a TOML file when given (`what` names them in errors).
fn load_toml_config<T: serde::de::DeserializeOwned + Default>(
    path: Option<&Path>,
    what: &str,
) -> Result<T> {
    let Some(path) = path else {
        return Ok(T::default());
    };
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    toml::from_str(&text)
        .with_context(|| format!("{}: not a valid {what} configuration", path.display()))
}

/// The localizer settings.
/// The `--sim-*` settings over `SimulationConfig`'s defaults (checked when a case is simulated).
fn simulation_config(args: &EvalArgs) -> SimulationConfig {
    let d = SimulationConfig::default();
    SimulationConfig {
        queries: args.sim_queries.unwrap_or(d.queries),
        beams: args.sim_beams.unwrap_or(d.beams),
        field_of_view_rad: args.sim_fov.map_or(d.field_of_view_rad, f64::to_radians),
        range_max_m: args.sim_range.unwrap_or(d.range_max_m),
        range_noise_m: args.sim_noise.unwrap_or(d.range_noise_m),
        clearance_m: args.sim_clearance.unwrap_or(d.clearance_m),
        seed: args.sim_seed.unwrap_or(d.seed),
    }
}

fn load_config(path: Option<&Path>) -> Result<LocalizerConfig> {
    load_toml_config(path, "localizer")
}

fn run_localize(args: &LocalizeArgs) -> Result<()> {
    let (Some(map_path), Some(scans_path)) = (&args.map, &args.scans) else {
        bail!("give --map MAP.yaml and --scans QUERIES, or a subcommand (build-map, info); see --help");
    };
    set_threads(args.threads)?;
    let config = load_config(args.config.as_deref())?;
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
    let method = match args.method {
        LocalizeChoice::Auto => LocalizeMethod::Auto,
        LocalizeChoice::Cif => LocalizeMethod::Cif,
        LocalizeChoice::Bnb => LocalizeMethod::Bnb,
        LocalizeChoice::Mcl => return run_mcl_sequence(args, &map.grid, scans_path, queries),
    };
    let started = Instant::now();
    let index = MapIndex::build(&map.grid, &config).context("indexing the map")?;
    let s = index.stats();
    eprintln!(
        "map indexed in {:.0} ms (distance field {:.0}, keypoints and triangles {:.0}, ICP trees {:.0}, branch-and-bound grids {:.0}): {} viewpoints every {:.2} m, {} map keypoints, {} triangles, {} pairs ({} records), {} occupied points",
        started.elapsed().as_secs_f64() * 1e3,
        s.verify_ms,
        s.features_ms,
        s.icp_ms,
        s.bnb_ms,
        s.map_viewpoints,
        s.viewpoint_spacing_m,
        s.map_keypoints,
        s.map_triangles,
        s.map_pairs,
        s.map_pair_records,
        s.map_points
    );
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
            Format::Jsonl => writeln!(
                out,
                "{}",
                cifloc::eval::output_line(q.index, q.scan.stamp_s, a)
            )?,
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

/// The MCL settings.
fn load_mcl_config(path: Option<&Path>) -> Result<MclConfig> {
    load_toml_config(path, "MCL")
}

/// Sets `odom_pose` of every query from the chosen source; returns a description for stderr.
fn attach_query_odometry(
    queries: &mut [ScanRecord],
    scans_path: &Path,
    source: OdometrySource,
    odom_topic: Option<&str>,
) -> Result<String> {
    let from_records = |queries: &mut [ScanRecord]| -> Result<Option<String>> {
        let is_bag = io::scan_source_kind(scans_path) == ScanSourceKind::RosBag;
        let records = match io::read_odometry(scans_path, odom_topic) {
            Ok(records) => records,
            // A bag without any Odometry topic has no records to offer; `auto` then moves on.
            Err(_) if is_bag && odom_topic.is_none() && source == OdometrySource::Auto => {
                return Ok(None)
            }
            Err(e) => return Err(e.into()),
        };
        let track = OdometryTrack::new(records);
        if track.is_empty() {
            return Ok(None);
        }
        let attached = cifloc::eval::mcl_compare::attach_odometry(queries, &track);
        Ok(Some(format!(
            "{} odometry readings, matched to {attached} of {} scans by stamp",
            track.len(),
            queries.len()
        )))
    };
    match source {
        OdometrySource::None => {
            queries.iter_mut().for_each(|q| q.odom_pose = None);
            Ok("no odometry".into())
        }
        OdometrySource::ScanFields => Ok(format!(
            "odometry from the scan lines: {} of {} scans carry it",
            queries.iter().filter(|q| q.odom_pose.is_some()).count(),
            queries.len()
        )),
        OdometrySource::Records => from_records(queries)?
            .with_context(|| format!("{}: no odometry readings stamped > 0", scans_path.display())),
        OdometrySource::Auto => match from_records(queries)? {
            Some(text) => Ok(text),
            None => Ok(format!(
                "odometry from the scan lines: {} of {} scans carry it",
                queries.iter().filter(|q| q.odom_pose.is_some()).count(),
                queries.len()
            )),
        },
    }
}

/// `--method mcl`: one particle filter over the scans in order, one EVAL.md line per scan.
fn run_mcl_sequence(
    args: &LocalizeArgs,
    grid: &OccupancyGrid,
    scans_path: &Path,
    mut queries: Vec<ScanRecord>,
) -> Result<()> {
    let config = load_mcl_config(args.mcl_config.as_deref())?;
    let odometry = attach_query_odometry(
        &mut queries,
        scans_path,
        args.odometry,
        args.odom_topic.as_deref(),
    )?;
    eprintln!("mcl: {odometry}");
    let from_records = matches!(
        args.odometry,
        OdometrySource::Auto | OdometrySource::Records
    );
    if stamps_are_coarse(&queries) {
        let by_order = if from_records && io::scan_source_kind(scans_path) == ScanSourceKind::Carmen
        {
            io::carmen::odometry_before_each_scan(scans_path)?
        } else {
            Vec::new()
        };
        if by_order.iter().any(Option::is_some) {
            // Stamps that cannot order readings: the last ODOM line before each scan in the file.
            for q in &mut queries {
                q.odom_pose = by_order.get(q.index).copied().flatten();
            }
            eprintln!("mcl: stamps repeat, so odometry is matched to scans by file order");
        } else {
            eprintln!(
                "mcl: warning: most scans repeat the previous scan's stamp; odometry matched by time cannot move between them (MCL then sees no motion)"
            );
        }
    }
    let started = Instant::now();
    let map = MclMap::new(grid, &config).context("preparing the map for MCL")?;
    eprintln!(
        "mcl: likelihood field and {} free cells in {:.0} ms; {} particles, seed {}",
        map.free_cell_count(),
        started.elapsed().as_secs_f64() * 1e3,
        config.particles,
        args.seed
    );
    let mut mcl = Mcl::new(&map, args.seed);
    let mut out = std::io::stdout().lock();
    use std::io::Write as _;
    if args.format == Format::Text {
        writeln!(
            out,
            "{:>6} {:>14} {:<10} {:>9} {:>9} {:>8} {:>6} {:>9} {:>8}",
            "index", "stamp", "status", "x", "y", "theta", "score", "particles", "time_ms"
        )?;
    }
    let mut previous_odom: Option<cifloc::Pose2> = None;
    let mut localized = 0usize;
    for q in &queries {
        let motion = match (previous_odom, q.odom_pose) {
            (Some(prev), Some(now)) => Some(prev.inverse() * now),
            _ => None,
        };
        previous_odom = q.odom_pose;
        let update = mcl.update(motion, &q.scan);
        let e = mcl.estimate();
        localized += (e.status == MclStatus::Localized) as usize;
        let p = &e.map_from_laser;
        match args.format {
            Format::Jsonl => writeln!(
                out,
                "{}",
                serde_json::json!({
                    "index": q.index,
                    "stamp": q.scan.stamp_s,
                    "status": e.status.as_str(),
                    "x": p.translation.x,
                    "y": p.translation.y,
                    "theta": heading(p),
                    "score": e.cluster_weight,
                    "time_ms": update.elapsed_ms,
                    "method": "mcl",
                    "mcl": {"update": update, "estimate": e},
                })
            )?,
            Format::Text => writeln!(
                out,
                "{:>6} {:>14.3} {:<10} {:>9.3} {:>9.3} {:>8.4} {:>6.3} {:>9} {:>8.1}",
                q.index,
                q.scan.stamp_s,
                e.status.as_str(),
                p.translation.x,
                p.translation.y,
                heading(p),
                e.cluster_weight,
                update.particles,
                update.elapsed_ms
            )?,
        }
    }
    eprintln!(
        "{} scans: {localized} with status localized, the rest converging",
        queries.len()
    );
    Ok(())
}

/// The corrected logs of a folder, in name order.
fn corrected_logs_in(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("{}: cannot list the folder", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().ends_with("-corrected.log.gz"))
        .collect();
    if found.is_empty() {
        bail!("{}: no *-corrected.log.gz in this folder", dir.display());
    }
    found.sort();
    Ok(found)
}

fn run_mcl_compare(args: &MclCompareArgs) -> Result<()> {
    use cifloc::eval::mcl_compare::{self, CompareConfig};
    let mut logs = args.log.clone();
    if let Some(dir) = &args.all {
        logs.extend(corrected_logs_in(dir)?);
    }
    if logs.is_empty() && args.case.is_empty() {
        bail!("give --log CORRECTED_LOG, --all DIR or --case DIR (several allowed)");
    }
    set_threads(args.threads)?;
    let localizer_config = load_config(args.config.as_deref())?;
    let mcl_config = load_mcl_config(args.mcl_config.as_deref())?;
    let compare_config = CompareConfig {
        starts: args.starts,
        max_scans_per_start: args.max_scans,
        every: args.every as usize,
        seed: args.seed,
        ..CompareConfig::default()
    };
    // Each case with the file its odometry comes from: a log's raw ODOM lines (its FLASER odometry
    // fields hold the corrected poses), or a case's query file.
    let mut sources: Vec<(PathBuf, PathBuf, bool)> = Vec::new();
    for log in &logs {
        sources.push((log.clone(), log.clone(), true));
    }
    for dir in &args.case {
        sources.push((dir.clone(), case_queries_path(dir), false));
    }
    let mut comparisons = Vec::new();
    for (source, odometry_path, is_log) in &sources {
        let started = Instant::now();
        let mut case = if *is_log {
            cifloc::eval::cases::case_from_log(source)?
        } else {
            cifloc::eval::cases::case_from_dir(source)?
        };
        let attached = attach_case_odometry(&mut case, odometry_path, *is_log)?;
        let index = MapIndex::build(&case.grid, &localizer_config)?;
        let map = MclMap::new(&case.grid, &mcl_config).context("preparing the map for MCL")?;
        let prepared_s = started.elapsed().as_secs_f64();
        let comparison = mcl_compare::compare(
            &case.name,
            &map,
            &index,
            &case.queries,
            &case.references,
            &compare_config,
        );
        eprintln!(
            "{}: odometry for {attached} of {} queries; map, index and likelihood field {prepared_s:.1} s; comparison {:.1} s",
            case.name,
            case.queries.len(),
            comparison.wall_s
        );
        comparisons.push(comparison);
    }
    print!("{}", mcl_compare::markdown_table(&comparisons));
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let json = serde_json::json!({
            "mcl_config": mcl_config,
            "compare_config": compare_config,
            "buildings": comparisons,
            "total": mcl_compare::pooled(&comparisons),
        });
        std::fs::write(
            out.join("mcl_compare.json"),
            serde_json::to_string_pretty(&json)?,
        )?;
    }
    Ok(())
}

/// Sets the queries' `odom_pose` for MCL from the file the odometry comes from (a log's raw ODOM
/// lines, or a case's query file); returns how many queries got one.
fn attach_case_odometry(case: &mut EvalCase, odometry_path: &Path, is_log: bool) -> Result<usize> {
    use cifloc::eval::mcl_compare;
    let track = OdometryTrack::new(io::read_odometry(odometry_path, None)?);
    let mut attached = mcl_compare::attach_odometry(&mut case.queries, &track);
    if is_log && stamps_are_coarse(&case.queries) {
        // Stamps that cannot order readings (csail, infinite-corridor): the last ODOM line
        // before each scan in the file. The queries are the log's second half.
        let by_order = io::carmen::odometry_before_each_scan(odometry_path)?;
        let first_query = by_order.len() - case.queries.len();
        for (q, pose) in case.queries.iter_mut().zip(&by_order[first_query..]) {
            q.odom_pose = *pose;
        }
        attached = case
            .queries
            .iter()
            .filter(|q| q.odom_pose.is_some())
            .count();
        eprintln!(
            "{}: stamps repeat, so odometry is matched to scans by file order",
            case.name
        );
    } else if stamps_are_coarse(&case.queries) {
        eprintln!(
                "{}: warning: most scans repeat the previous scan's stamp; odometry matched by time cannot move between them (MCL then sees no motion)",
                case.name
            );
    }
    Ok(attached)
}

/// The file a case's MCL odometry comes from: a corrected log itself (its raw ODOM lines; the FLASER
/// odometry fields hold the corrected poses), or a case's query file.
fn case_queries_path(dir: &Path) -> PathBuf {
    if dir.join("queries.clf").exists() {
        dir.join("queries.clf")
    } else {
        dir.join("queries_ros2")
    }
}

/// Whether the scans' stamps are too coarse to match odometry by time (more than a tenth of the scans
/// repeat the previous stamp).
fn stamps_are_coarse(queries: &[ScanRecord]) -> bool {
    let repeated = queries
        .windows(2)
        .filter(|w| w[1].scan.stamp_s == w[0].scan.stamp_s)
        .count();
    repeated * 10 > queries.len()
}
