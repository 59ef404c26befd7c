//! Renders a grid to PNG for looking at: free white, occupied black, unknown grey, north up.

use crate::error::WriteError;
use crate::map::{CellState, OccupancyGrid};
use std::path::Path;

/// A rectangle of cells: columns `col..col + cols`, rows `row..row + rows` (row 0 at the bottom).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CellWindow {
    /// First column.
    pub col: usize,
    /// First (bottom) row.
    pub row: usize,
    /// Columns.
    pub cols: usize,
    /// Rows.
    pub rows: usize,
}

impl CellWindow {
    /// The whole grid.
    pub fn all(grid: &OccupancyGrid) -> Self {
        Self {
            col: 0,
            row: 0,
            cols: grid.width(),
            rows: grid.height(),
        }
    }
}

/// Writes `grid` as an 8-bit grey PNG, one pixel per cell, image row 0 = the top row of the grid.
pub fn write_grid_png(grid: &OccupancyGrid, path: &Path) -> Result<(), WriteError> {
    let bytes =
        grid_png(grid, CellWindow::all(grid), 1, [255, 0, 180]).map_err(|e| WriteError {
            path: path.to_path_buf(),
            source: std::io::Error::other(e),
        })?;
    std::fs::write(path, bytes).map_err(|source| WriteError {
        path: path.to_path_buf(),
        source,
    })
}

/// Encodes a window of `grid` as an 8-bit grey PNG in memory, `factor` x `factor` cells per pixel (a
/// pixel is occupied when any of its cells is, else free when any is, else unknown), with the grey
/// levels `[free, occupied, unknown]`. Image row 0 is the window's top row.
pub fn grid_png(
    grid: &OccupancyGrid,
    window: CellWindow,
    factor: usize,
    levels: [u8; 3],
) -> Result<Vec<u8>, String> {
    let factor = factor.max(1);
    let cols = window.cols.min(grid.width().saturating_sub(window.col));
    let rows = window.rows.min(grid.height().saturating_sub(window.row));
    let (w, h) = (cols.div_ceil(factor), rows.div_ceil(factor));
    if w == 0 || h == 0 {
        return Err("the window holds no cells".into());
    }
    let mut pixels = Vec::with_capacity(w * h);
    let cells = grid.cells();
    for py in 0..h {
        // Image rows run from the top of the window down.
        let top = rows - py * factor;
        let bottom = top.saturating_sub(factor);
        for px in 0..w {
            let (left, right) = (px * factor, ((px + 1) * factor).min(cols));
            let (mut free, mut occupied) = (false, false);
            for r in bottom..top {
                let start = (window.row + r) * grid.width() + window.col;
                for &value in &cells[start + left..start + right] {
                    match OccupancyGrid::classify(value) {
                        CellState::Occupied => occupied = true,
                        CellState::Free => free = true,
                        CellState::Unknown => {}
                    }
                }
            }
            pixels.push(if occupied {
                levels[1]
            } else if free {
                levels[0]
            } else {
                levels[2]
            });
        }
    }
    let image = image::GrayImage::from_raw(w as u32, h as u32, pixels)
        .ok_or_else(|| "grid too large for an image".to_string())?;
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .map_err(|e| e.to_string())?;
    Ok(bytes)
}
