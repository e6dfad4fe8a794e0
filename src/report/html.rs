//! The report's Markdown as one self-contained HTML page, its images inline.

use std::path::Path;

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
