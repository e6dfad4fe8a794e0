//! Pictures and exports: GeoJSON for GIS tools, and drawn maps (PNG or SVG) through plotters.

pub mod chart;
pub mod geojson;
pub mod map;
pub mod png;

use crate::error::{Error, Result};
use std::path::Path;

/// Output formats of `marvin graph export`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExportFormat {
    /// GeoJSON FeatureCollection of LineStrings (QGIS, kepler.gl).
    Geojson,
    /// Vector drawing.
    Svg,
    /// Raster drawing.
    Png,
}

marvin_base::from_str_by_name!(ExportFormat);

impl ExportFormat {
    /// Guesses the format from a file extension.
    pub fn from_path(path: &Path) -> Result<Self> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            Some("geojson" | "json") => Ok(ExportFormat::Geojson),
            Some("svg") => Ok(ExportFormat::Svg),
            Some("png") => Ok(ExportFormat::Png),
            _ => Err(Error::Invalid(format!(
                "{}: cannot tell the format from the extension; pass --format geojson|svg|png",
                path.display()
            ))),
        }
    }
}

/// The painter of every picture marvin writes: maps and charts drawn with plotters.
#[derive(Debug, Clone, Copy, Default)]
pub struct Plotters;

impl marvin_graph::picture::Painter for Plotters {
    fn map(&self, spec: &map::MapSpec, path: &Path, format: map::ImageFormat) -> Result<()> {
        map::render(spec, path, format)
    }

    fn charts(
        &self,
        path: &Path,
        (width, height): (u32, u32),
        charts: &[&chart::Chart],
    ) -> Result<()> {
        use chart::Draw;
        let parts = charts.len().max(1) as u32;
        png::write(path, (width, height), |root| {
            for (c, area) in charts.iter().zip(root.split_evenly((parts as usize, 1))) {
                c.draw(&area)?;
            }
            Ok(())
        })
    }
}
