//! Line charts of the report (PNG, like the training curves) and the Markdown → HTML page with
//! its images inline.

use crate::error::Result;
use plotters::prelude::*;
use std::path::Path;

const W: u32 = 900;
const H: u32 = 520;

/// One curve of a chart: label and (x, y) points (non-finite y are skipped).
#[derive(Debug, Clone)]
pub struct Curve {
    /// Legend text.
    pub label: String,
    /// Points.
    pub points: Vec<(f64, f64)>,
}

/// Writes a line chart with markers to `path`; `log_y` draws the y axis logarithmically
/// (runtimes span orders of magnitude).
pub fn line_chart(
    path: &Path,
    title: &str,
    xlabel: &str,
    ylabel: &str,
    curves: &[Curve],
    log_y: bool,
) -> Result<()> {
    crate::viz::png::write(path, (W, H), |root| {
        draw(root, title, xlabel, ylabel, curves, log_y)
    })
}

fn draw(
    root: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    title: &str,
    xlabel: &str,
    ylabel: &str,
    curves: &[Curve],
    log_y: bool,
) -> std::result::Result<(), String> {
    let e = |x: &dyn std::fmt::Display| x.to_string();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let ok = |y: f64| y.is_finite() && (!log_y || y > 0.0);
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in curves.iter().flat_map(|c| c.points.iter()) {
        if ok(y) && x.is_finite() {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if x0 > x1 {
        // Nothing to draw: an empty chart with its title says so better than an error.
        root.draw(&Text::new(
            format!("{title}: no data"),
            (20, 20),
            ("sans-serif", 20),
        ))
        .map_err(|x| e(&x))?;
        return Ok(());
    }
    if x1 <= x0 {
        x0 -= 0.5;
        x1 += 0.5;
    }
    let pad = ((y1 - y0) * 0.08).max(y1.abs() * 0.02).max(1e-6);
    let mut builder = ChartBuilder::on(root);
    builder
        .caption(title, ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(75);
    // Two chart types (linear and log y) need two code paths in plotters.
    macro_rules! body {
        ($chart:expr) => {{
            let mut chart = $chart;
            chart
                .configure_mesh()
                .x_desc(xlabel)
                .y_desc(ylabel)
                .label_style(("sans-serif", 13))
                .draw()
                .map_err(|x| e(&x))?;
            for (i, c) in curves.iter().enumerate() {
                let col = crate::viz::map::distinct_color(i, curves.len());
                let pts: Vec<(f64, f64)> =
                    c.points.iter().copied().filter(|&(_, y)| ok(y)).collect();
                chart
                    .draw_series(LineSeries::new(pts.iter().copied(), col.stroke_width(2)))
                    .map_err(|x| e(&x))?
                    .label(c.label.clone())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], col.stroke_width(2))
                    });
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 4, col.filled())))
                    .map_err(|x| e(&x))?;
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 13))
                .draw()
                .map_err(|x| e(&x))?;
        }};
    }
    if log_y {
        let lo = (y0 / 1.5).max(1e-9);
        let chart = builder
            .build_cartesian_2d(x0..x1, (lo..y1 * 1.5).log_scale())
            .map_err(|x| e(&x))?;
        body!(chart);
    } else {
        let chart = builder
            .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
            .map_err(|x| e(&x))?;
        body!(chart);
    }
    Ok(())
}

/// Renders the report's Markdown (CommonMark with pipe tables, through pulldown-cmark) as one
/// self-contained HTML page; images are read from `dir` and inlined as base64 data URIs (an
/// image that cannot be read keeps its file name, so the page still works beside the files).
pub fn html_page(title: &str, markdown: &str, dir: &Path) -> String {
    use base64::Engine as _;
    use pulldown_cmark::{CowStr, Event, Options, Parser, Tag};
    let mut out = format!(
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{}</title>\n<style>\
body{{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.45}}\
table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}\
td:first-child,th:first-child{{text-align:left}}th{{background:#eee}}img{{max-width:100%}}\
code{{background:#f3f3f3}}</style></head><body>\n",
        quick_xml::escape::escape(title)
    );
    let events = Parser::new_ext(markdown, Options::ENABLE_TABLES).map(|event| match event {
        Event::Start(Tag::Image {
            link_type,
            dest_url,
            title,
            id,
        }) => {
            let dest_url = match std::fs::read(dir.join(dest_url.as_ref())) {
                Ok(bytes) => CowStr::from(format!(
                    "data:image/png;base64,{}",
                    base64::engine::general_purpose::STANDARD.encode(bytes)
                )),
                Err(_) => dest_url,
            };
            Event::Start(Tag::Image {
                link_type,
                dest_url,
                title,
                id,
            })
        }
        other => other,
    });
    pulldown_cmark::html::push_html(&mut out, events);
    out.push_str("</body></html>\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tables_headings_and_images_become_html() {
        let dir = tempfile::tempdir().expect("tempdir");
        std::fs::write(dir.path().join("p.png"), b"\x89PNG").expect("write");
        let md = "# T\n\ntext **b** & c\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n![plot](p.png)\n";
        let h = html_page("x <y>", md, dir.path());
        assert!(h.contains("<h1>T</h1>"));
        assert!(h.contains("<strong>b</strong>") && h.contains("&amp; c"));
        assert!(h.contains("<th>a</th>") && h.contains("<td>2</td>"));
        assert!(!h.contains("---"));
        assert!(h.contains("<title>x &lt;y&gt;</title>"));
        assert!(h.contains("src=\"data:image/png;base64,iVBORw==\""), "{h}");
    }
}
