//! Renders a grid to PNG for looking at: free white, occupied black, unknown grey, north up.

use crate::error::WriteError;
use crate::map::{CellState, OccupancyGrid};
use std::path::Path;

/// Writes `grid` as an 8-bit grey PNG, one pixel per cell, image row 0 = the top row of the grid.
pub fn write_grid_png(grid: &OccupancyGrid, path: &Path) -> Result<(), WriteError> {
    let (w, h) = (grid.width(), grid.height());
    let mut pixels = Vec::with_capacity(w * h);
    for row in (0..h).rev() {
        for &value in &grid.cells()[row * w..(row + 1) * w] {
            pixels.push(match OccupancyGrid::classify(value) {
                CellState::Free => 255u8,
                CellState::Occupied => 0,
                CellState::Unknown => 180,
            });
        }
    }
    let to_io = |e: image::ImageError| WriteError {
        path: path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    };
    let image =
        image::GrayImage::from_raw(w as u32, h as u32, pixels).ok_or_else(|| WriteError {
            path: path.to_path_buf(),
            source: std::io::Error::other("grid too large for an image"),
        })?;
    image
        .save_with_format(path, image::ImageFormat::Png)
        .map_err(to_io)
}
