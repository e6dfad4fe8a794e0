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

/// Standard base64 (RFC 4648, with padding), for the images inlined into the HTML page.
pub fn base64(bytes: &[u8]) -> String {
    const T: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            chunk.get(1).copied().unwrap_or(0),
            chunk.get(2).copied().unwrap_or(0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        out.push(T[(n >> 18) as usize & 63] as char);
        out.push(T[(n >> 12) as usize & 63] as char);
        out.push(if chunk.len() > 1 {
            T[(n >> 6) as usize & 63] as char
        } else {
            '='
        });
        out.push(if chunk.len() > 2 {
            T[n as usize & 63] as char
        } else {
            '='
        });
    }
    out
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Inline Markdown of the report's own text: `**bold**`, `` `code` ``, `*italic*`.
fn inline(s: &str) -> String {
    let s = escape(s);
    let mut out = String::new();
    let mut rest = s.as_str();
    // Markers are toggled in order of appearance; the report never nests them.
    let mut bold = false;
    let mut code = false;
    while let Some(i) = rest.find(['*', '`']) {
        out.push_str(&rest[..i]);
        if rest[i..].starts_with("**") && !code {
            out.push_str(if bold { "</b>" } else { "<b>" });
            bold = !bold;
            rest = &rest[i + 2..];
        } else if rest[i..].starts_with('`') {
            out.push_str(if code { "</code>" } else { "<code>" });
            code = !code;
            rest = &rest[i + 1..];
        } else {
            out.push('*');
            rest = &rest[i + 1..];
        }
    }
    out.push_str(rest);
    if bold {
        out.push_str("</b>");
    }
    if code {
        out.push_str("</code>");
    }
    out
}

/// Renders the report's Markdown (headings, paragraphs, lists, pipe tables, images) as one
/// self-contained HTML page; images are read from `dir` and inlined as base64 data URIs.
pub fn html_page(title: &str, markdown: &str, dir: &Path) -> String {
    let mut out = format!(
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{}</title>\n<style>\
body{{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.45}}\
table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}\
td:first-child,th:first-child{{text-align:left}}th{{background:#eee}}img{{max-width:100%}}\
code{{background:#f3f3f3}}</style></head><body>\n",
        escape(title)
    );
    let lines: Vec<&str> = markdown.lines().collect();
    let mut i = 0;
    let mut para: Vec<String> = Vec::new();
    let flush = |para: &mut Vec<String>, out: &mut String| {
        if !para.is_empty() {
            out.push_str(&format!("<p>{}</p>\n", para.join(" ")));
            para.clear();
        }
    };
    while i < lines.len() {
        let l = lines[i].trim_end();
        if l.trim().is_empty() {
            flush(&mut para, &mut out);
            i += 1;
        } else if let Some(h) = l.strip_prefix('#') {
            flush(&mut para, &mut out);
            let level = 1 + h.chars().take_while(|&c| c == '#').count();
            let text = h.trim_start_matches('#').trim();
            out.push_str(&format!("<h{level}>{}</h{level}>\n", inline(text)));
            i += 1;
        } else if l.starts_with('|') {
            flush(&mut para, &mut out);
            out.push_str("<table>\n");
            let mut first = true;
            while i < lines.len() && lines[i].starts_with('|') {
                let row = lines[i].trim().trim_matches('|');
                let cells: Vec<&str> = row.split('|').map(str::trim).collect();
                let separator = cells
                    .iter()
                    .all(|c| !c.is_empty() && c.chars().all(|ch| ch == '-' || ch == ':'));
                if !separator {
                    let tag = if first { "th" } else { "td" };
                    out.push_str("<tr>");
                    for c in cells {
                        out.push_str(&format!("<{tag}>{}</{tag}>", inline(c)));
                    }
                    out.push_str("</tr>\n");
                    first = false;
                }
                i += 1;
            }
            out.push_str("</table>\n");
        } else if l.starts_with("- ") {
            flush(&mut para, &mut out);
            out.push_str("<ul>\n");
            while i < lines.len() && lines[i].starts_with("- ") {
                out.push_str(&format!("<li>{}</li>\n", inline(&lines[i][2..])));
                i += 1;
            }
            out.push_str("</ul>\n");
        } else if let Some(img) = l.strip_prefix("![") {
            flush(&mut para, &mut out);
            let (alt, rest) = img.split_once("](").unwrap_or((img, ""));
            let file = rest.trim_end_matches(')');
            match std::fs::read(dir.join(file)) {
                Ok(bytes) => out.push_str(&format!(
                    "<p><img alt=\"{}\" src=\"data:image/png;base64,{}\"></p>\n",
                    escape(alt),
                    base64(&bytes)
                )),
                Err(e) => out.push_str(&format!(
                    "<p><i>image {} missing: {}</i></p>\n",
                    escape(file),
                    escape(&e.to_string())
                )),
            }
            i += 1;
        } else {
            para.push(inline(l));
            i += 1;
        }
    }
    flush(&mut para, &mut out);
    out.push_str("</body></html>\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc4648_vectors() {
        assert_eq!(base64(b""), "");
        assert_eq!(base64(b"f"), "Zg==");
        assert_eq!(base64(b"fo"), "Zm8=");
        assert_eq!(base64(b"foo"), "Zm9v");
        assert_eq!(base64(b"foobar"), "Zm9vYmFy");
    }

    #[test]
    fn tables_and_headings_become_html() {
        let md = "# T\n\ntext **b**\n\n| a | b |\n|---|---|\n| 1 | 2 |\n";
        let h = html_page("x", md, Path::new("."));
        assert!(h.contains("<h1>T</h1>"));
        assert!(h.contains("<b>b</b>"));
        assert!(h.contains("<th>a</th>") && h.contains("<td>2</td>"));
        assert!(!h.contains("---"));
    }
}
