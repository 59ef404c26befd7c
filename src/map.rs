//! The occupancy grid and all cell <-> world maths, in one place.
//!
//! Cells are stored as in ROS `nav_msgs/msg/OccupancyGrid`: row-major, row 0 at the *bottom* (smallest y
//! of the grid frame), values -1 (unknown) or 0..=100 (occupancy probability in percent). The grid frame's
//! origin is the outer corner of cell (0, 0); `map_from_grid` places it in the map frame and may be yawed,
//! exactly like the `origin: [x, y, yaw]` of a map_server YAML.

use crate::error::MapError;
use crate::geometry::Pose2;
use nalgebra::Point2;

/// Value of an unknown cell (ROS convention).
pub const UNKNOWN: i8 = -1;
/// Value of a free cell.
pub const FREE: i8 = 0;
/// Value of an occupied cell.
pub const OCCUPIED: i8 = 100;

/// The most cells a grid may have (about 2 GB of distance field): protects against absurd headers.
pub const MAX_CELLS: usize = 400_000_000;

/// What a cell is known to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CellState {
    /// Value 0: known free.
    Free,
    /// Value 100: known occupied.
    Occupied,
    /// Value -1 or anything in between: not known to be either (as AMCL reads it).
    Unknown,
}

/// A cell address: column `col` (x direction) and row `row` (y direction, 0 = bottom).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Cell {
    /// Column index.
    pub col: usize,
    /// Row index, 0 at the bottom.
    pub row: usize,
}

/// A 2D occupancy grid with its placement in the map frame.
#[derive(Debug, Clone, PartialEq)]
pub struct OccupancyGrid {
    width: usize,
    height: usize,
    resolution_m: f64,
    map_from_grid: Pose2,
    cells: Vec<i8>,
}

impl OccupancyGrid {
    /// Builds a grid from ROS-ordered cell values (row 0 at the bottom).
    pub fn new(
        width: usize,
        height: usize,
        resolution_m: f64,
        map_from_grid: Pose2,
        cells: Vec<i8>,
    ) -> Result<Self, MapError> {
        if !(resolution_m.is_finite() && resolution_m > 0.0) {
            return Err(MapError::BadResolution(resolution_m));
        }
        let count = width.checked_mul(height);
        if width == 0 || height == 0 || count != Some(cells.len()) {
            return Err(MapError::BadSize {
                width,
                height,
                cells: cells.len(),
            });
        }
        if cells.len() > MAX_CELLS {
            return Err(MapError::TooLarge {
                width,
                height,
                limit: MAX_CELLS,
            });
        }
        Ok(Self {
            width,
            height,
            resolution_m,
            map_from_grid,
            cells,
        })
    }

    /// A grid with every cell set to `value`.
    pub fn filled(
        width: usize,
        height: usize,
        resolution_m: f64,
        map_from_grid: Pose2,
        value: i8,
    ) -> Result<Self, MapError> {
        let count = width.checked_mul(height).ok_or(MapError::TooLarge {
            width,
            height,
            limit: MAX_CELLS,
        })?;
        if count > MAX_CELLS {
            return Err(MapError::TooLarge {
                width,
                height,
                limit: MAX_CELLS,
            });
        }
        Self::new(
            width,
            height,
            resolution_m,
            map_from_grid,
            vec![value; count],
        )
    }

    /// Columns.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Rows.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Cell side [m].
    pub fn resolution_m(&self) -> f64 {
        self.resolution_m
    }
    /// Pose of the grid's corner (outer corner of cell (0, 0)) in the map frame.
    pub fn map_from_grid(&self) -> &Pose2 {
        &self.map_from_grid
    }
    /// The cell values, row-major, row 0 at the bottom.
    pub fn cells(&self) -> &[i8] {
        &self.cells
    }

    /// Linear index of a cell.
    pub fn index(&self, cell: Cell) -> usize {
        cell.row * self.width + cell.col
    }

    /// The cell at a linear index.
    pub fn cell_at(&self, index: usize) -> Cell {
        Cell {
            col: index % self.width,
            row: index / self.width,
        }
    }

    /// The value of a cell, or `None` outside the grid.
    pub fn value(&self, cell: Cell) -> Option<i8> {
        (cell.col < self.width && cell.row < self.height).then(|| self.cells[self.index(cell)])
    }

    /// Sets a cell's value; ignored outside the grid.
    pub fn set(&mut self, cell: Cell, value: i8) {
        if cell.col < self.width && cell.row < self.height {
            let i = self.index(cell);
            self.cells[i] = value;
        }
    }

    /// The state of a cell (outside the grid counts as unknown).
    pub fn state(&self, cell: Cell) -> CellState {
        Self::classify(self.value(cell).unwrap_or(UNKNOWN))
    }

    /// How a cell value reads: exactly 0 is free, exactly 100 occupied, the rest unknown (as AMCL does).
    pub fn classify(value: i8) -> CellState {
        match value {
            FREE => CellState::Free,
            OCCUPIED => CellState::Occupied,
            _ => CellState::Unknown,
        }
    }

    /// A point in the grid frame [m] from a map-frame point.
    pub fn map_to_grid_frame(&self, p_map: &Point2<f64>) -> Point2<f64> {
        self.map_from_grid.inverse_transform_point(p_map)
    }

    /// The cell containing a map-frame point, or `None` outside the grid.
    pub fn world_to_cell(&self, p_map: &Point2<f64>) -> Option<Cell> {
        let p = self.map_to_grid_frame(p_map);
        // Bounds on the unrounded quotient, then truncation: the same cell as `floor` (the two agree
        // on [0, width)), without its libm call.
        let col = p.x / self.resolution_m;
        let row = p.y / self.resolution_m;
        if col >= 0.0 && row >= 0.0 && col < self.width as f64 && row < self.height as f64 {
            Some(Cell {
                col: col as usize,
                row: row as usize,
            })
        } else {
            None
        }
    }

    /// Fractional cell coordinates (col, row) of a map-frame point; cell centres are at k + 0.5.
    pub fn world_to_grid_coords(&self, p_map: &Point2<f64>) -> (f64, f64) {
        let p = self.map_to_grid_frame(p_map);
        (p.x / self.resolution_m, p.y / self.resolution_m)
    }

    /// The map-frame centre of a cell [m].
    pub fn cell_center(&self, cell: Cell) -> Point2<f64> {
        let local = Point2::new(
            (cell.col as f64 + 0.5) * self.resolution_m,
            (cell.row as f64 + 0.5) * self.resolution_m,
        );
        self.map_from_grid * local
    }

    /// The four map-frame corners of the grid: (0,0), (w,0), (w,h), (0,h) in grid units.
    pub fn corners(&self) -> [Point2<f64>; 4] {
        let w = self.width as f64 * self.resolution_m;
        let h = self.height as f64 * self.resolution_m;
        [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)]
            .map(|(x, y)| self.map_from_grid * Point2::new(x, y))
    }

    /// Counts of (free, occupied, unknown) cells.
    pub fn state_counts(&self) -> (usize, usize, usize) {
        let mut counts = (0, 0, 0);
        for &v in &self.cells {
            match Self::classify(v) {
                CellState::Free => counts.0 += 1,
                CellState::Occupied => counts.1 += 1,
                CellState::Unknown => counts.2 += 1,
            }
        }
        counts
    }

    /// Map-frame centres of all occupied cells.
    pub fn occupied_points(&self) -> Vec<Point2<f64>> {
        (0..self.cells.len())
            .filter(|&i| self.cells[i] == OCCUPIED)
            .map(|i| self.cell_center(self.cell_at(i)))
            .collect()
    }

    /// The Euclidean distance from every cell centre to the nearest occupied cell centre.
    pub fn distance_field(&self) -> DistanceField {
        DistanceField::new(self)
    }
}

/// Distance [m] from each cell centre to the nearest occupied cell centre, computed exactly with the
/// two-pass squared Euclidean distance transform of Felzenszwalb & Huttenlocher (2012).
#[derive(Debug, Clone)]
pub struct DistanceField {
    width: usize,
    height: usize,
    resolution_m: f64,
    /// `1 / resolution_m`, for [`axis_cell`].
    inverse_resolution: f64,
    /// [`axis_cell`]'s limits of the product for `width` and `height`.
    product_limits: [f64; 2],
    map_from_grid: Pose2,
    /// Whether `map_from_grid` has no yaw (most maps), so that a point's grid coordinates are a
    /// subtraction: the inverse rotation by exactly 1 + 0i gives the same values (up to the sign
    /// of a zero, which no cell index depends on) in six more operations, on every endpoint and
    /// tracing step of verification.
    unrotated: bool,
    distances_m: Vec<f32>,
}

impl DistanceField {
    fn new(grid: &OccupancyGrid) -> Self {
        let (w, h) = (grid.width, grid.height);
        let distances_m = if grid.cells.contains(&OCCUPIED) {
            let resolution_m = grid.resolution_m;
            let mut distances_m = vec![0.0f32; w * h];
            transform_columns(
                &row_squared_distances(grid),
                w,
                h,
                false,
                |row, col, d2, _| {
                    distances_m[row * w + col] = (d2.sqrt() * resolution_m) as f32;
                },
            );
            distances_m
        } else {
            vec![f32::INFINITY; w * h]
        };
        Self {
            width: w,
            height: h,
            resolution_m: grid.resolution_m,
            inverse_resolution: 1.0 / grid.resolution_m,
            product_limits: [w, h].map(product_limit),
            map_from_grid: grid.map_from_grid,
            unrotated: grid.map_from_grid.rotation.re == 1.0
                && grid.map_from_grid.rotation.im == 0.0,
            distances_m,
        }
    }

    /// Distance [m] at a cell, or `None` outside the grid.
    pub fn at_cell(&self, cell: Cell) -> Option<f32> {
        (cell.col < self.width && cell.row < self.height)
            .then(|| self.distances_m[cell.row * self.width + cell.col])
    }

    /// Distance [m] at the cell holding a map-frame point, or `None` outside the grid.
    pub fn at_point(&self, p_map: &Point2<f64>) -> Option<f32> {
        self.index_of(p_map).map(|i| self.distances_m[i])
    }

    /// The row-major index of the cell holding a map-frame point (that of
    /// [`distances_m`](Self::distances_m) and of the grid's cells), or `None` outside the grid.
    pub fn index_of(&self, p_map: &Point2<f64>) -> Option<usize> {
        // Without yaw, a subtraction (see `unrotated`): the same answers, the fast path
        // 0.977-0.978x (per-query ratio medians in one process, on against off, two runs,
        // 2026-12-24).
        let p = if self.unrotated {
            p_map - self.map_from_grid.translation.vector
        } else {
            self.map_from_grid.inverse_transform_point(p_map)
        };
        // Both axes' products at once, one branch for the common case (both in the grid, away
        // from a cell border); `axis_cell` decides the rest. The same cells, the fast path 0.988x
        // (per-query ratio medians in one process, on against off, two runs, 2026-12-24).
        let [col_limit, row_limit] = self.product_limits;
        let (col, row) = (p.x * self.inverse_resolution, p.y * self.inverse_resolution);
        if col >= 0.0 && col < col_limit && row >= 0.0 && row < row_limit {
            // SAFETY: in [0, 2^30), so the truncations are representable.
            let (whole_col, whole_row) =
                unsafe { (col.to_int_unchecked::<i64>(), row.to_int_unchecked::<i64>()) };
            let away = |x: f64, whole: i64| (1e-6..=1.0 - 1e-6).contains(&(x - whole as f64));
            if away(col, whole_col) && away(row, whole_row) {
                return Some(whole_row as usize * self.width + whole_col as usize);
            }
        }
        let col = axis_cell(
            p.x,
            self.resolution_m,
            self.inverse_resolution,
            self.width,
            col_limit,
        )?;
        let row = axis_cell(
            p.y,
            self.resolution_m,
            self.inverse_resolution,
            self.height,
            row_limit,
        )?;
        Some(row * self.width + col)
    }

    /// All distances, row-major, row 0 at the bottom [m].
    pub fn distances_m(&self) -> &[f32] {
        &self.distances_m
    }
}

/// The cell along one axis of a grid-frame coordinate `x` [m]: `Some((x / resolution) as usize)`
/// when `0 <= x / resolution < count` (truncation of an in-range quotient is its floor, as in
/// `OccupancyGrid::world_to_cell`), `None` otherwise, bit for bit, but from the product by
/// `inverse` (1 / resolution) wherever that cannot differ: sphere tracing chains these reads, and
/// the division's latency was a fifth of each step. The product is within a few ulps of the
/// quotient, so when it lies more than 1e-6 from a whole number and in `[0, product_limit)`
/// (`product_limit(count)`: `count`, at most 2^30) the two have the same floor and the same side
/// of 0 and `count`; the quotient decides the rest.
#[inline(always)]
fn axis_cell(
    x: f64,
    resolution: f64,
    inverse: f64,
    count: usize,
    product_limit: f64,
) -> Option<usize> {
    let product = x * inverse;
    if product >= 0.0 && product < product_limit {
        // SAFETY: in [0, 2^30), so the truncation is representable.
        let whole = unsafe { product.to_int_unchecked::<i64>() };
        let fraction = product - whole as f64;
        if (1e-6..=1.0 - 1e-6).contains(&fraction) {
            return Some(whole as usize);
        }
    }
    let quotient = x / resolution;
    (quotient >= 0.0 && quotient < count as f64).then_some(quotient as usize)
}

/// [`axis_cell`]'s limit of the product for `count` cells.
fn product_limit(count: usize) -> f64 {
    count.min(1 << 30) as f64
}

/// The squared distance [cells^2] from each cell to the nearest occupied cell of its row, row by
/// row, and `far` (`w^2 + h^2 + 1`, more than any squared distance in the grid) in a row with none:
/// the row pass of the two-pass transform. The transform of a row of 0s and `far`s is the nearest
/// 0's squared distance, an exact integer, so two sweeps find it without the envelope's divisions
/// (the same values).
fn row_squared_distances(grid: &OccupancyGrid) -> Vec<f64> {
    let (w, h) = (grid.width, grid.height);
    let far = ((w * w + h * h) as f64) + 1.0;
    let mut out = vec![far; w * h];
    for (cells, out) in grid.cells.chunks_exact(w).zip(out.chunks_exact_mut(w)) {
        let mut last = None;
        for (q, (&cell, d2)) in cells.iter().zip(out.iter_mut()).enumerate() {
            if cell == OCCUPIED {
                last = Some(q);
            }
            if let Some(p) = last {
                *d2 = ((q - p) * (q - p)) as f64;
            }
        }
        let mut next = None;
        for (q, (&cell, d2)) in cells.iter().zip(out.iter_mut()).enumerate().rev() {
            if cell == OCCUPIED {
                next = Some(q);
            }
            if let Some(p) = next {
                *d2 = d2.min(((p - q) * (p - q)) as f64);
            }
        }
    }
    out
}

/// The column pass of the two-pass transform over squared distances `row_d2` (`w` x `h`, row by
/// row, as the row pass left them): `visit(row, col, d2, source_row)` for every cell, with the
/// row whose value attains `d2` when `with_sources` (0 otherwise). The columns are transformed a
/// block at a time, each block gathered row by row (its cells of a row side by side in memory):
/// one cell per row and column, strided by the width, had been about half of the distance field's
/// time on a large map (28 million cells on freiburg-campus, in a sampling profile). The same
/// transform of the same columns: the same values. The distance field and ICP's lookup grid
/// both take their column pass here.
pub(crate) fn transform_columns(
    row_d2: &[f64],
    w: usize,
    h: usize,
    with_sources: bool,
    mut visit: impl FnMut(usize, usize, f64, usize),
) {
    const BLOCK: usize = 8;
    let mut lines = vec![0.0; BLOCK * h];
    let mut sources = vec![0usize; BLOCK * h];
    let mut out = vec![0.0; h];
    let mut scratch = Scratch::new(h);
    for first in (0..w).step_by(BLOCK) {
        let n = BLOCK.min(w - first);
        for row in 0..h {
            for (b, &d2) in row_d2[row * w + first..][..n].iter().enumerate() {
                lines[b * h + row] = d2;
            }
        }
        for (line, source) in lines
            .chunks_exact_mut(h)
            .zip(sources.chunks_exact_mut(h))
            .take(n)
        {
            distance_transform_1d(line, &mut out, with_sources.then_some(source), &mut scratch);
            line.copy_from_slice(&out);
        }
        for row in 0..h {
            for b in 0..n {
                visit(row, first + b, lines[b * h + row], sources[b * h + row]);
            }
        }
    }
}

/// Working memory of [`distance_transform_1d`], reused across lines.
pub(crate) struct Scratch {
    v: Vec<usize>,
    z: Vec<f64>,
}

impl Scratch {
    /// Room for lines of up to `n` values.
    pub(crate) fn new(n: usize) -> Self {
        Self {
            v: vec![0; n],
            z: vec![0.0; n + 1],
        }
    }
}

/// 1D squared distance transform under the lower envelope of parabolas (Felzenszwalb & Huttenlocher).
/// With `source`, also the index `p` that attains `d[q] = (q - p)^2 + f[p]` (the nearest source).
pub(crate) fn distance_transform_1d(
    f: &[f64],
    d: &mut [f64],
    mut source: Option<&mut [usize]>,
    s: &mut Scratch,
) {
    let n = f.len();
    if n == 0 {
        return;
    }
    let (v, z) = (&mut s.v, &mut s.z);
    let mut k = 0;
    v[0] = 0;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    for q in 1..n {
        let qf = q as f64;
        let mut intersection;
        loop {
            let p = v[k] as f64;
            intersection = ((f[q] + qf * qf) - (f[v[k]] + p * p)) / (2.0 * qf - 2.0 * p);
            // z[0] is -inf, so this stops at k = 0 at the latest.
            if intersection <= z[k] {
                k -= 1;
            } else {
                break;
            }
        }
        k += 1;
        v[k] = q;
        z[k] = intersection;
        z[k + 1] = f64::INFINITY;
    }
    k = 0;
    for (q, out) in d.iter_mut().enumerate().take(n) {
        let qf = q as f64;
        while z[k + 1] < qf {
            k += 1;
        }
        let p = v[k] as f64;
        *out = (qf - p) * (qf - p) + f[v[k]];
        if let Some(source) = source.as_deref_mut() {
            source[q] = v[k];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose2;
    use rand::{Rng, SeedableRng};

    #[test]
    fn axis_cells_are_the_quotients_cells_bit_for_bit() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for resolution in [0.05, 0.1, 0.025, 0.3, 1.0 / 3.0] {
            let inverse = 1.0 / resolution;
            let count = 2000;
            let quotient_cell = |x: f64| {
                let q = x / resolution;
                (q >= 0.0 && q < count as f64).then_some(q as usize)
            };
            for _ in 0..100_000 {
                // Around cell borders (where product and quotient can round apart), anywhere, and
                // outside the grid on both sides.
                let border = rng.random_range(-2..=count as i64 + 2) as f64 * resolution;
                let x = match rng.random_range(0..3) {
                    0 => border + rng.random_range(-1e-12..1e-12),
                    1 => border * (1.0 + rng.random_range(-4e-16..4e-16)),
                    _ => rng.random_range(-1.0..count as f64 * resolution + 1.0),
                };
                assert_eq!(
                    axis_cell(x, resolution, inverse, count, product_limit(count)),
                    quotient_cell(x),
                    "{x}"
                );
            }
            for x in [
                0.0,
                -0.0,
                f64::NAN,
                f64::INFINITY,
                f64::NEG_INFINITY,
                1e300,
                -1e300,
                1e19,
                -1e19,
                -0.5,
                -1e-300,
            ] {
                assert_eq!(
                    axis_cell(x, resolution, inverse, count, product_limit(count)),
                    quotient_cell(x),
                    "{x}"
                );
            }
        }
    }

    #[test]
    fn cell_world_maths_with_yawed_origin() {
        // Origin at (1, 2) rotated by 90 degrees: grid +x is map +y, grid +y is map -x.
        let origin = pose2(1.0, 2.0, std::f64::consts::FRAC_PI_2);
        let grid = OccupancyGrid::filled(4, 3, 0.5, origin, FREE).unwrap();
        let c = grid.cell_center(Cell { col: 0, row: 0 });
        assert!(
            (c.x - 0.75).abs() < 1e-12 && (c.y - 2.25).abs() < 1e-12,
            "{c}"
        );
        let c = grid.cell_center(Cell { col: 3, row: 2 });
        // grid-frame centre (1.75, 1.25) -> map (1 - 1.25, 2 + 1.75)
        assert!(
            (c.x + 0.25).abs() < 1e-12 && (c.y - 3.75).abs() < 1e-12,
            "{c}"
        );
        let corners = grid.corners();
        assert!((corners[2] - Point2::new(1.0 - 1.5, 2.0 + 2.0)).norm() < 1e-12);
        assert_eq!(
            grid.world_to_cell(&Point2::new(-0.25, 3.75)),
            Some(Cell { col: 3, row: 2 })
        );
        assert_eq!(grid.world_to_cell(&Point2::new(1.1, 2.1)), None);
        for i in 0..12 {
            let cell = grid.cell_at(i);
            assert_eq!(grid.world_to_cell(&grid.cell_center(cell)), Some(cell));
        }
    }

    #[test]
    fn distance_field_cells_are_the_grids_with_and_without_a_yawed_origin() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (w, h, resolution) = (40, 30, 0.05);
        for origin in [
            pose2(-7.501696, -22.793551, 0.0),
            pose2(0.0, 0.0, 0.0),
            pose2(1.3, -0.4, 0.3),
        ] {
            let grid = OccupancyGrid::filled(w, h, resolution, origin, FREE).unwrap();
            let field = grid.distance_field();
            for _ in 0..100_000 {
                // Anywhere in and around the grid, and on its cell borders (grid frame) give or
                // take a rounding.
                let local = match rng.random_range(0..2) {
                    0 => Point2::new(
                        rng.random_range(-0.5..w as f64 * resolution + 0.5),
                        rng.random_range(-0.5..h as f64 * resolution + 0.5),
                    ),
                    _ => Point2::new(
                        rng.random_range(-1..=w as i64 + 1) as f64 * resolution,
                        rng.random_range(-1..=h as i64 + 1) as f64 * resolution,
                    ),
                };
                let p = origin * local;
                let p = Point2::new(
                    p.x + rng.random_range(-1e-12..1e-12),
                    p.y + rng.random_range(-1e-12..1e-12),
                );
                assert_eq!(
                    field.index_of(&p),
                    grid.world_to_cell(&p).map(|cell| grid.index(cell)),
                    "{p} with the origin at {origin}"
                );
            }
        }
    }

    #[test]
    fn distance_field_matches_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (w, h) = (23, 17);
        let cells: Vec<i8> = (0..w * h)
            .map(|_| {
                if rng.random_bool(0.05) {
                    OCCUPIED
                } else {
                    FREE
                }
            })
            .collect();
        let grid = OccupancyGrid::new(w, h, 0.1, pose2(-3.0, 4.0, 0.3), cells).unwrap();
        let field = grid.distance_field();
        let occupied: Vec<Cell> = (0..w * h)
            .filter(|&i| grid.cells()[i] == OCCUPIED)
            .map(|i| grid.cell_at(i))
            .collect();
        assert!(!occupied.is_empty());
        for i in 0..w * h {
            let c = grid.cell_at(i);
            let brute = occupied
                .iter()
                .map(|o| {
                    let dc = o.col as f64 - c.col as f64;
                    let dr = o.row as f64 - c.row as f64;
                    (dc * dc + dr * dr).sqrt() * 0.1
                })
                .fold(f64::INFINITY, f64::min);
            let got = field.at_cell(c).unwrap() as f64;
            assert!((got - brute).abs() < 1e-5, "cell {c:?}: {got} vs {brute}");
        }
        let p = grid.cell_center(occupied[0]);
        assert_eq!(field.at_point(&p), Some(0.0));
    }

    /// The field as the two-pass transform computed it before its row pass took two sweeps and its
    /// column pass blocks of columns (until 2026-12-25): one line at a time.
    fn line_by_line_distances(grid: &OccupancyGrid) -> Vec<f32> {
        let (w, h) = (grid.width(), grid.height());
        let far = ((w * w + h * h) as f64) + 1.0;
        let mut squared: Vec<f64> = grid
            .cells()
            .iter()
            .map(|&v| if v == OCCUPIED { 0.0 } else { far })
            .collect();
        let (mut line, mut out) = (vec![0.0; w.max(h)], vec![0.0; w.max(h)]);
        let mut scratch = Scratch::new(w.max(h));
        for row in 0..h {
            line[..w].copy_from_slice(&squared[row * w..row * w + w]);
            distance_transform_1d(&line[..w], &mut out[..w], None, &mut scratch);
            squared[row * w..row * w + w].copy_from_slice(&out[..w]);
        }
        for col in 0..w {
            for row in 0..h {
                line[row] = squared[row * w + col];
            }
            distance_transform_1d(&line[..h], &mut out[..h], None, &mut scratch);
            for row in 0..h {
                squared[row * w + col] = out[row];
            }
        }
        let any_occupied = grid.cells().contains(&OCCUPIED);
        squared
            .iter()
            .map(|&d2| {
                if any_occupied {
                    (d2.sqrt() * grid.resolution_m()) as f32
                } else {
                    f32::INFINITY
                }
            })
            .collect()
    }

    #[test]
    fn distance_field_is_the_line_by_line_transform_bit_for_bit() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(31);
        // Widths around the column blocks, single rows and columns, sparse and dense grids, rows
        // with no occupied cell, and grids with none or nothing else.
        for (w, h, share) in [
            (37, 29, 0.02),
            (64, 3, 0.3),
            (8, 1, 0.5),
            (1, 13, 0.2),
            (9, 17, 0.0),
            (5, 4, 1.0),
            (123, 77, 0.005),
        ] {
            let cells: Vec<i8> = (0..w * h)
                .map(|_| {
                    if rng.random_bool(share) {
                        OCCUPIED
                    } else {
                        FREE
                    }
                })
                .collect();
            let grid = OccupancyGrid::new(w, h, 0.05, Pose2::identity(), cells).unwrap();
            let field = grid.distance_field();
            let expected = line_by_line_distances(&grid);
            let same = field
                .distances_m()
                .iter()
                .zip(&expected)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "{w} x {h} at {share}");
        }
    }

    #[test]
    fn bad_sizes_are_errors() {
        assert!(OccupancyGrid::new(0, 3, 0.05, Pose2::identity(), vec![]).is_err());
        assert!(OccupancyGrid::new(2, 2, 0.05, Pose2::identity(), vec![0; 3]).is_err());
        assert!(OccupancyGrid::new(1, 1, -0.05, Pose2::identity(), vec![0]).is_err());
        assert!(OccupancyGrid::new(1, 1, f64::NAN, Pose2::identity(), vec![0]).is_err());
    }
}
