//! The report's figures as SVG: each building's map with every query at its true pose coloured by
//! outcome, error CDFs, the time-per-query histogram, and query scans overlaid on the map.
//!
//! Query marks carry `class="query correct|wrong|abstained"` so tools (and the tests) can count them.

use super::run::{BuildingEval, MethodRun, QueryResult};
use super::svg::{axes, escape, legend, Scale, Svg};
use super::Outcome;
use crate::geometry::{heading, Pose2};
use crate::io::png::{grid_png, CellWindow};
use crate::localizer::Method;
use crate::map::OccupancyGrid;
use crate::verify::Status;
use nalgebra::Point2;

/// Outcome colours: correct green, wrong red, abstained amber.
pub fn outcome_colour(outcome: Outcome) -> &'static str {
    match outcome {
        Outcome::Correct => "#1a9850",
        Outcome::Wrong => "#d7191c",
        Outcome::Abstained => "#f29e0c",
    }
}

fn outcome_name(outcome: Outcome) -> &'static str {
    match outcome {
        Outcome::Correct => "correct",
        Outcome::Wrong => "wrong",
        Outcome::Abstained => "abstained",
    }
}

/// One colour per method.
pub fn method_colour(method: Method) -> &'static str {
    match method {
        Method::Auto => "#1f77b4",
        Method::Cif => "#ff7f0e",
        Method::Bnb => "#7b3294",
    }
}

/// Grey levels of the map backgrounds: free, occupied, unknown.
const MAP_LEVELS: [u8; 3] = [255, 40, 214];

/// Maps a window of the grid onto a rectangle of the figure.
struct MapView<'a> {
    grid: &'a OccupancyGrid,
    window: CellWindow,
    left: f64,
    top: f64,
    /// Figure units per cell.
    scale: f64,
    /// Cells per background pixel.
    factor: usize,
}

impl<'a> MapView<'a> {
    fn new(grid: &'a OccupancyGrid, window: CellWindow, left: f64, top: f64, side: f64) -> Self {
        let longest = window.cols.max(window.rows).max(1);
        Self {
            grid,
            window,
            left,
            top,
            scale: side / longest as f64,
            // About one background pixel per figure unit keeps the embedded PNG small.
            factor: (longest as f64 / side).ceil().max(1.0) as usize,
        }
    }

    fn width(&self) -> f64 {
        self.window.cols as f64 * self.scale
    }

    fn height(&self) -> f64 {
        self.window.rows as f64 * self.scale
    }

    fn point(&self, p_map: &Point2<f64>) -> (f64, f64) {
        let (col, row) = self.grid.world_to_grid_coords(p_map);
        (
            self.left + (col - self.window.col as f64) * self.scale,
            self.top + ((self.window.row + self.window.rows) as f64 - row) * self.scale,
        )
    }

    /// The map background (clipped to the window's rectangle).
    fn draw_background(&self, svg: &mut Svg) {
        if let Ok(png) = grid_png(self.grid, self.window, self.factor, MAP_LEVELS) {
            let w_px = self.window.cols.div_ceil(self.factor);
            let h_px = self.window.rows.div_ceil(self.factor);
            let f = self.factor as f64 * self.scale;
            svg.raw(&format!(
                r#"<clipPath id="map-clip"><rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}"/></clipPath><g clip-path="url(#map-clip)">"#,
                self.left,
                self.top,
                self.width(),
                self.height()
            ));
            svg.png(self.left, self.top, w_px as f64 * f, h_px as f64 * f, &png);
            svg.raw("</g>");
        }
        svg.rect(
            self.left,
            self.top,
            self.width(),
            self.height(),
            "fill:none;stroke:#888;stroke-width:1",
        );
    }

    /// A scale bar of a round length about a fifth of the width, below-left of the map.
    fn draw_scale_bar(&self, svg: &mut Svg) {
        let metres_wide = self.width() / self.scale * self.grid.resolution_m();
        let length_m = super::svg::nice_step(metres_wide / 5.0);
        let length = length_m / self.grid.resolution_m() * self.scale;
        let (x, y) = (self.left, self.top + self.height() + 16.0);
        svg.line(x, y, x + length, y, "stroke:#000;stroke-width:3");
        svg.line(x, y - 5.0, x, y + 5.0, "stroke:#000;stroke-width:1.5");
        svg.line(
            x + length,
            y - 5.0,
            x + length,
            y + 5.0,
            "stroke:#000;stroke-width:1.5",
        );
        svg.text(
            x + length + 6.0,
            y + 4.0,
            &format!("{} m", super::svg::tick_label(length_m)),
            "start",
            "font-size:12px",
        );
    }

    /// A pose: a dot and a heading tick of 12 units.
    fn pose_mark(
        &self,
        pose: &Pose2,
        class: &str,
        colour: &str,
        radius: f64,
        title: &str,
    ) -> String {
        let (x, y) = self.point(&Point2::from(pose.translation.vector));
        // The heading in the figure: the map-frame heading minus the grid's yaw, y pointing down.
        let grid_heading = heading(pose) - heading(self.grid.map_from_grid());
        let (tx, ty) = (x + 12.0 * grid_heading.cos(), y - 12.0 * grid_heading.sin());
        format!(
            r#"<g class="{class}"><title>{}</title><line x1="{x:.1}" y1="{y:.1}" x2="{tx:.1}" y2="{ty:.1}" style="stroke:{colour};stroke-width:1.5"/><circle cx="{x:.1}" cy="{y:.1}" r="{radius}" style="fill:{colour};stroke:{stroke};stroke-width:{width}"/></g>"#,
            escape(title),
            stroke = if colour == "#fff" { "#d7191c" } else { "#000" },
            width = if colour == "#fff" { 1.5 } else { 0.6 },
        )
    }
}

fn answer_text(r: &QueryResult) -> String {
    let mut text = format!(
        "{} ({})",
        r.localization.status.as_str(),
        outcome_name(r.outcome)
    );
    if let Some((dt, dr)) = r.errors {
        text.push_str(&format!(", error {dt:.2} m / {:.1} deg", dr.to_degrees()));
    }
    text.push_str(&format!(
        ", score {:.2}, {:.0} ms",
        r.localization.score, r.localization.stats.total_ms
    ));
    text
}

/// The map of a building with every query of `run` at its true pose, coloured by outcome; a wrong
/// answer is linked by a red line to where it was placed.
pub fn map_figure(building: &BuildingEval, run: &MethodRun) -> String {
    let grid = &building.case.grid;
    let (top, side) = (58.0, 860.0);
    let view = MapView::new(grid, CellWindow::all(grid), 20.0, top, side);
    let mut svg = Svg::new(view.width() + 40.0, top + view.height() + 40.0);
    let count = |o: Outcome| run.results.iter().filter(|r| r.outcome == o).count();
    svg.text(
        20.0,
        20.0,
        &format!(
            "{} — method {}: {} queries at their true pose",
            building.case.name,
            run.method.as_str(),
            run.results.len()
        ),
        "start",
        "font-size:15px;font-weight:bold",
    );
    let entries: Vec<(&str, String)> = [Outcome::Correct, Outcome::Wrong, Outcome::Abstained]
        .into_iter()
        .map(|o| {
            (
                outcome_colour(o),
                format!("{} ({})", outcome_name(o), count(o)),
            )
        })
        .collect();
    for (i, (colour, label)) in entries.iter().enumerate() {
        let x = 20.0 + i as f64 * 140.0;
        svg.rect(x, 32.0, 14.0, 10.0, &format!("fill:{colour}"));
        svg.text(x + 20.0, 41.0, label, "start", "font-size:12px");
    }
    svg.text(
        450.0,
        41.0,
        "red line: from the true pose to the wrong answer",
        "start",
        "font-size:12px;fill:#555",
    );
    view.draw_background(&mut svg);
    view.draw_scale_bar(&mut svg);
    for r in run.results.iter().filter(|r| r.outcome == Outcome::Wrong) {
        if let Some(answer) = r.localization.map_from_laser {
            let (x1, y1) = view.point(&Point2::from(r.reference.translation.vector));
            let (x2, y2) = view.point(&Point2::from(answer.translation.vector));
            svg.line(
                x1,
                y1,
                x2,
                y2,
                "stroke:#d7191c;stroke-width:1.2;opacity:0.8",
            );
            svg.raw(&view.pose_mark(&answer, "answer wrong", "#fff", 3.0, "wrong answer"));
        }
    }
    // Wrong ones last, so they stay visible on top of the others.
    for outcome in [Outcome::Abstained, Outcome::Correct, Outcome::Wrong] {
        for r in run.results.iter().filter(|r| r.outcome == outcome) {
            let q = &building.case.queries[r.query];
            let title = format!("query {}: {}", q.index, answer_text(r));
            svg.raw(&view.pose_mark(
                &r.reference,
                &format!("query {}", outcome_name(outcome)),
                outcome_colour(outcome),
                3.5,
                &title,
            ));
        }
    }
    svg.finish()
}

/// The cumulative distribution of translation and rotation errors of the localized answers, one
/// curve per method, pooled over buildings; dashed lines at EVAL.md's tolerances.
pub fn error_cdf_figure(buildings: &[BuildingEval]) -> String {
    let (panel_w, panel_h) = (380.0, 260.0);
    let mut svg = Svg::new(2.0 * panel_w + 190.0, panel_h + 110.0);
    svg.text(
        20.0,
        22.0,
        "Error of the localized answers (correct and wrong), all buildings",
        "start",
        "font-size:15px;font-weight:bold",
    );
    let methods = methods_of(buildings);
    let errors = |m: Method, rotation: bool| -> Vec<f64> {
        let mut v: Vec<f64> = runs_of(buildings, m)
            .flat_map(|run| run.results.iter())
            .filter_map(|r| r.errors)
            .map(|(dt, dr)| if rotation { dr.to_degrees() } else { dt })
            .collect();
        v.sort_by(f64::total_cmp);
        v
    };
    for (panel, (rotation, label, min, tolerance)) in [
        (false, "translation error [m]", 0.001, 0.30),
        (true, "rotation error [deg]", 0.01, 3.0),
    ]
    .into_iter()
    .enumerate()
    {
        let left = 70.0 + panel as f64 * (panel_w + 40.0);
        let max_error = methods
            .iter()
            .flat_map(|&m| errors(m, rotation))
            .fold(tolerance * 10.0, f64::max);
        let x = Scale {
            min,
            max: 10f64.powf(max_error.log10().ceil()),
            from_px: left,
            to_px: left + panel_w - 40.0,
            log: true,
        };
        let y = Scale {
            min: 0.0,
            max: 1.0,
            from_px: 40.0 + panel_h,
            to_px: 40.0,
            log: false,
        };
        axes(
            &mut svg,
            &x,
            &y,
            label,
            "share of localized answers ≤ error",
        );
        let tx = x.px(tolerance);
        svg.line(
            tx,
            y.px(0.0),
            tx,
            y.px(1.0),
            "stroke:#444;stroke-dasharray:5,4",
        );
        svg.text(
            tx + 4.0,
            y.px(0.04),
            "tolerance",
            "start",
            "font-size:11px;fill:#444",
        );
        for &m in &methods {
            let v = errors(m, rotation);
            if v.is_empty() {
                continue;
            }
            let mut points = vec![(x.px(v[0]), y.px(0.0))];
            for (i, e) in v.iter().enumerate() {
                let (px, before, after) = (
                    x.px(*e),
                    i as f64 / v.len() as f64,
                    (i + 1) as f64 / v.len() as f64,
                );
                points.push((px, y.px(before)));
                points.push((px, y.px(after)));
            }
            points.push((x.px(x.max), y.px(1.0)));
            svg.polyline(
                &points,
                &format!("stroke:{};stroke-width:2", method_colour(m)),
            );
        }
    }
    let entries: Vec<(&str, String)> = methods
        .iter()
        .map(|&m| {
            (
                method_colour(m),
                format!("{} (n = {})", m.as_str(), errors(m, false).len()),
            )
        })
        .collect();
    legend(&mut svg, 2.0 * panel_w + 70.0, 60.0, &entries);
    svg.finish()
}

/// A histogram of time per query on a log scale, one outline per method, pooled over buildings;
/// dashed lines at each method's median.
pub fn time_histogram_figure(buildings: &[BuildingEval]) -> String {
    let (w, h) = (620.0, 280.0);
    let mut svg = Svg::new(w + 380.0, h + 110.0);
    svg.text(
        20.0,
        22.0,
        "Time per query, all buildings (map indexing excluded)",
        "start",
        "font-size:15px;font-weight:bold",
    );
    let methods = methods_of(buildings);
    let times = |m: Method| -> Vec<f64> {
        runs_of(buildings, m)
            .flat_map(|run| run.results.iter())
            .map(|r| r.localization.stats.total_ms.max(1e-3))
            .collect()
    };
    let all: Vec<f64> = methods.iter().flat_map(|&m| times(m)).collect();
    let lo = all.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = all.iter().copied().fold(0.0, f64::max);
    let (lo, hi) = if all.is_empty() {
        (1.0, 10.0)
    } else {
        (
            10f64.powf(lo.log10().floor()),
            10f64.powf(hi.log10().ceil()).max(10.0 * lo),
        )
    };
    // Five bins per decade.
    let bins_per_decade = 5.0;
    let bins = ((hi / lo).log10() * bins_per_decade).round().max(1.0) as usize;
    let bin_of = |t: f64| (((t / lo).log10() * bins_per_decade).floor() as usize).min(bins - 1);
    let counts = |m: Method| {
        let mut c = vec![0usize; bins];
        for t in times(m) {
            c[bin_of(t)] += 1;
        }
        c
    };
    let tallest = methods
        .iter()
        .flat_map(|&m| counts(m))
        .max()
        .unwrap_or(1)
        .max(1);
    let x = Scale {
        min: lo,
        max: hi,
        from_px: 70.0,
        to_px: 70.0 + w,
        log: true,
    };
    let y = Scale {
        min: 0.0,
        max: tallest as f64 * 1.1,
        from_px: 40.0 + h,
        to_px: 40.0,
        log: false,
    };
    axes(
        &mut svg,
        &x,
        &y,
        "time per query [ms], log scale",
        "queries",
    );
    let edge = |i: usize| lo * 10f64.powf(i as f64 / bins_per_decade);
    let mut entries = Vec::new();
    for &m in &methods {
        let c = counts(m);
        let mut points = vec![(x.px(edge(0)), y.px(0.0))];
        for (i, &n) in c.iter().enumerate() {
            points.push((x.px(edge(i)), y.px(n as f64)));
            points.push((x.px(edge(i + 1)), y.px(n as f64)));
        }
        points.push((x.px(edge(bins)), y.px(0.0)));
        let colour = method_colour(m);
        svg.polyline(&points, &format!("stroke:{colour};stroke-width:2"));
        let t = times(m);
        if let Some(median) = super::quantile(&t, 0.5) {
            let px = x.px(median);
            svg.line(
                px,
                y.px(0.0),
                px,
                y.px(y.max),
                &format!("stroke:{colour};stroke-dasharray:4,4"),
            );
            entries.push((
                colour,
                format!("{} (n = {}, median {median:.0} ms)", m.as_str(), t.len()),
            ));
        }
    }
    legend(&mut svg, w + 90.0, 60.0, &entries);
    svg.finish()
}

/// Which queries of a run get an overlay: the correct answer with the lowest score, the wrong answer
/// with the highest score, and the ambiguous query with the smallest margin (those that exist), as
/// (kind, position in `run.results`).
pub fn pick_overlays(run: &MethodRun) -> Vec<(&'static str, usize)> {
    let by = |keep: &dyn Fn(&QueryResult) -> bool, key: &dyn Fn(&QueryResult) -> f64| {
        run.results
            .iter()
            .enumerate()
            .filter(|(_, r)| keep(r))
            .min_by(|a, b| key(a.1).total_cmp(&key(b.1)))
            .map(|(i, _)| i)
    };
    let mut picks = Vec::new();
    if let Some(i) = by(&|r| r.outcome == Outcome::Correct, &|r| {
        r.localization.score
    }) {
        picks.push(("correct", i));
    }
    if let Some(i) = by(&|r| r.outcome == Outcome::Wrong, &|r| -r.localization.score) {
        picks.push(("wrong", i));
    }
    if let Some(i) = by(&|r| r.localization.status == Status::Ambiguous, &|r| {
        r.localization.margin.unwrap_or(0.0)
    }) {
        picks.push(("ambiguous", i));
    }
    picks
}

/// One query scan on the map: endpoints at the answer (or best pose), at the runner-up when there is
/// one, and at the true pose, over the part of the map they cover.
pub fn overlay_figure(building: &BuildingEval, run: &MethodRun, result: &QueryResult) -> String {
    let grid = &building.case.grid;
    let scan = &building.case.queries[result.query].scan;
    let endpoints: Vec<Point2<f64>> = scan.endpoints().into_iter().map(|(_, p)| p).collect();
    let truth = result.reference;
    let answer = result.localization.map_from_laser;
    let runner_up = result.localization.runner_up.map(|r| r.map_from_laser);
    let poses: Vec<Pose2> = [Some(truth), answer, runner_up]
        .into_iter()
        .flatten()
        .collect();
    // The window: every endpoint and laser position at these poses, 1.5 m to spare, within the grid.
    let (mut lo, mut hi) = (
        (f64::INFINITY, f64::INFINITY),
        (f64::NEG_INFINITY, f64::NEG_INFINITY),
    );
    for pose in &poses {
        let here = Point2::from(pose.translation.vector);
        for p in endpoints.iter().map(|p| pose * p).chain([here]) {
            let (c, r) = grid.world_to_grid_coords(&p);
            lo = (lo.0.min(c), lo.1.min(r));
            hi = (hi.0.max(c), hi.1.max(r));
        }
    }
    let pad = 1.5 / grid.resolution_m();
    let clamp = |v: f64, n: usize| v.clamp(0.0, n as f64) as usize;
    let (c0, r0) = (
        clamp(lo.0 - pad, grid.width()),
        clamp(lo.1 - pad, grid.height()),
    );
    let (c1, r1) = (
        clamp(hi.0 + pad, grid.width()),
        clamp(hi.1 + pad, grid.height()),
    );
    let window = CellWindow {
        col: c0,
        row: r0,
        cols: (c1 - c0).max(1),
        rows: (r1 - r0).max(1),
    };
    let (top, side) = (60.0 + 17.0 * 3.0, 560.0);
    let view = MapView::new(grid, window, 20.0, top, side);
    let mut svg = Svg::new(view.width().max(560.0) + 40.0, top + view.height() + 40.0);
    let q = &building.case.queries[result.query];
    svg.text(
        20.0,
        20.0,
        &format!(
            "{} — query {}, method {}",
            building.case.name,
            q.index,
            run.method.as_str()
        ),
        "start",
        "font-size:15px;font-weight:bold",
    );
    svg.text(20.0, 38.0, &answer_text(result), "start", "font-size:12px");
    let answer_colour = if result.outcome == Outcome::Wrong {
        "#d7191c"
    } else {
        "#2166ac"
    };
    let mut entries: Vec<(&str, String)> = vec![("#1a9850", "scan at the true pose".into())];
    if answer.is_some() {
        let label = if result.localization.status == Status::Localized {
            "scan at the answer"
        } else {
            "scan at the best pose (not given as an answer)"
        };
        entries.push((answer_colour, label.into()));
    }
    if runner_up.is_some() {
        entries.push(("#e66101", "scan at the runner-up".into()));
    }
    legend(&mut svg, 20.0, 60.0, &entries);
    view.draw_background(&mut svg);
    view.draw_scale_bar(&mut svg);
    let layers = [
        (runner_up, "#e66101", "runner-up"),
        (Some(truth), "#1a9850", "truth"),
        (answer, answer_colour, "answer"),
    ];
    for (pose, colour, class) in layers {
        let Some(pose) = pose else { continue };
        let mut dots = String::new();
        for p in &endpoints {
            let (x, y) = view.point(&(pose * p));
            dots.push_str(&format!(r#"<circle cx="{x:.1}" cy="{y:.1}" r="1.6"/>"#));
        }
        svg.raw(&format!(
            r#"<g class="endpoints {class}" style="fill:{colour};opacity:0.75">{dots}</g>"#
        ));
        svg.raw(&view.pose_mark(&pose, &format!("laser {class}"), colour, 4.0, class));
    }
    svg.finish()
}

fn methods_of(buildings: &[BuildingEval]) -> Vec<Method> {
    let mut methods = Vec::new();
    for run in buildings.iter().flat_map(|b| &b.runs) {
        if !methods.contains(&run.method) {
            methods.push(run.method);
        }
    }
    methods
}

fn runs_of(buildings: &[BuildingEval], method: Method) -> impl Iterator<Item = &MethodRun> {
    buildings
        .iter()
        .flat_map(|b| &b.runs)
        .filter(move |r| r.method == method)
}
