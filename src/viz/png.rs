//! PNG output shared by every picture: draw into an RGB buffer with plotters, encode, write
//! atomically.

use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

/// A drawing area of a bitmap being rendered.
pub type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// Renders `draw` on a white `width` × `height` bitmap and writes it to `path` as PNG
/// (atomically); drawing errors become [`Error::Draw`] naming the file.
pub fn write(
    path: &Path,
    (width, height): (u32, u32),
    draw: impl FnOnce(&Area<'_>) -> std::result::Result<(), String>,
) -> Result<()> {
    super::map::ensure_font();
    let err = |m: String| Error::Draw {
        path: path.to_path_buf(),
        message: m,
    };
    let mut buf = vec![255u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        draw(&root).map_err(err)?;
        root.present().map_err(|e| err(e.to_string()))?;
    }
    let img = image::RgbImage::from_raw(width, height, buf)
        .ok_or_else(|| err("image buffer has the wrong size".into()))?;
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .map_err(|e| err(e.to_string()))?;
    write_atomic(path, &out)
}
