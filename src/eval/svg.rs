//! A small hand-written SVG builder for the report's figures: shapes, text, embedded PNG, and axes
//! with linear or log-10 scales.

use std::fmt::Write as _;

/// An SVG document under construction, in user units (px).
pub struct Svg {
    width: f64,
    height: f64,
    body: String,
}

/// Escapes text for XML content and attribute values.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            _ => out.push(c),
        }
    }
    out
}

/// Standard base64 (RFC 4648, padded), for `data:` URIs.
pub fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            chunk.get(1).copied().unwrap_or(0),
            chunk.get(2).copied().unwrap_or(0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for (i, shift) in [18, 12, 6, 0].into_iter().enumerate() {
            if i <= chunk.len() {
                out.push(ALPHABET[((n >> shift) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

impl Svg {
    /// A white canvas.
    pub fn new(width: f64, height: f64) -> Self {
        let mut svg = Self {
            width,
            height,
            body: String::new(),
        };
        svg.rect(0.0, 0.0, width, height, "fill:#fff");
        svg
    }

    /// Appends raw SVG elements.
    pub fn raw(&mut self, element: &str) {
        self.body.push_str(element);
        self.body.push('\n');
    }

    /// A rectangle.
    pub fn rect(&mut self, x: f64, y: f64, w: f64, h: f64, style: &str) {
        let _ = writeln!(
            self.body,
            r#"<rect x="{x:.1}" y="{y:.1}" width="{w:.1}" height="{h:.1}" style="{style}"/>"#
        );
    }

    /// A line segment.
    pub fn line(&mut self, x1: f64, y1: f64, x2: f64, y2: f64, style: &str) {
        let _ = writeln!(
            self.body,
            r#"<line x1="{x1:.1}" y1="{y1:.1}" x2="{x2:.1}" y2="{y2:.1}" style="{style}"/>"#
        );
    }

    /// An open polyline through `points`.
    pub fn polyline(&mut self, points: &[(f64, f64)], style: &str) {
        let mut p = String::new();
        for (x, y) in points {
            let _ = write!(p, "{x:.1},{y:.1} ");
        }
        let _ = writeln!(
            self.body,
            r#"<polyline points="{}" style="fill:none;{style}"/>"#,
            p.trim_end()
        );
    }

    /// Text; `anchor` is start, middle or end.
    pub fn text(&mut self, x: f64, y: f64, text: &str, anchor: &str, style: &str) {
        let _ = writeln!(
            self.body,
            r#"<text x="{x:.1}" y="{y:.1}" text-anchor="{anchor}" style="font-family:sans-serif;{style}">{}</text>"#,
            escape(text)
        );
    }

    /// An embedded PNG, stretched to the rectangle without smoothing (cells stay crisp).
    pub fn png(&mut self, x: f64, y: f64, w: f64, h: f64, png: &[u8]) {
        let _ = writeln!(
            self.body,
            r#"<image x="{x:.1}" y="{y:.1}" width="{w:.1}" height="{h:.1}" preserveAspectRatio="none" style="image-rendering:pixelated" href="data:image/png;base64,{}"/>"#,
            base64(png)
        );
    }

    /// The document.
    pub fn finish(self) -> String {
        format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w:.0}\" height=\"{h:.0}\" viewBox=\"0 0 {w:.0} {h:.0}\">\n{}</svg>\n",
            self.body,
            w = self.width,
            h = self.height
        )
    }
}

/// One axis: a data range onto a pixel range, linear or log-10.
#[derive(Debug, Clone, Copy)]
pub struct Scale {
    /// Data at the start of the pixel range.
    pub min: f64,
    /// Data at the end.
    pub max: f64,
    /// Pixel of `min`.
    pub from_px: f64,
    /// Pixel of `max`.
    pub to_px: f64,
    /// Log-10 scale (min and max > 0).
    pub log: bool,
}

impl Scale {
    /// Pixel of a data value (clamped to the range).
    pub fn px(&self, v: f64) -> f64 {
        let t = if self.log {
            (v.max(self.min).log10() - self.min.log10()) / (self.max.log10() - self.min.log10())
        } else {
            (v - self.min) / (self.max - self.min)
        };
        self.from_px + t.clamp(0.0, 1.0) * (self.to_px - self.from_px)
    }

    /// Tick values: powers of ten on a log scale, 5 or so round steps on a linear one.
    pub fn ticks(&self) -> Vec<f64> {
        if self.log {
            let (a, b) = (
                self.min.log10().ceil() as i32,
                self.max.log10().floor() as i32,
            );
            (a..=b).map(|e| 10f64.powi(e)).collect()
        } else {
            let raw = (self.max - self.min) / 5.0;
            let step = nice_step(raw);
            let first = (self.min / step).ceil() as i64;
            let last = (self.max / step + 1e-9).floor() as i64;
            (first..=last).map(|k| k as f64 * step).collect()
        }
    }
}

/// A round step (1, 2 or 5 times a power of ten) near `raw`.
pub fn nice_step(raw: f64) -> f64 {
    let magnitude = 10f64.powf(raw.abs().max(1e-12).log10().floor());
    let f = raw / magnitude;
    let nice = if f < 1.5 {
        1.0
    } else if f < 3.5 {
        2.0
    } else if f < 7.5 {
        5.0
    } else {
        10.0
    };
    nice * magnitude
}

/// A tick label without needless digits.
pub fn tick_label(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let digits = (-(v.abs().log10().floor()) as i32).max(0) as usize;
    format!("{v:.digits$}")
}

/// A plot frame: draws the axes, ticks, grid lines and labels of `x` and `y` into `svg`.
pub fn axes(svg: &mut Svg, x: &Scale, y: &Scale, x_label: &str, y_label: &str) {
    let (left, right) = (x.from_px, x.to_px);
    let (bottom, top) = (y.from_px, y.to_px);
    for t in x.ticks() {
        let px = x.px(t);
        svg.line(px, bottom, px, top, "stroke:#e4e4e4;stroke-width:1");
        svg.line(px, bottom, px, bottom + 5.0, "stroke:#333;stroke-width:1");
        svg.text(
            px,
            bottom + 18.0,
            &tick_label(t),
            "middle",
            "font-size:11px",
        );
    }
    for t in y.ticks() {
        let py = y.px(t);
        svg.line(left, py, right, py, "stroke:#e4e4e4;stroke-width:1");
        svg.line(left - 5.0, py, left, py, "stroke:#333;stroke-width:1");
        svg.text(
            left - 8.0,
            py + 4.0,
            &tick_label(t),
            "end",
            "font-size:11px",
        );
    }
    svg.rect(
        left,
        top,
        right - left,
        bottom - top,
        "fill:none;stroke:#333;stroke-width:1",
    );
    svg.text(
        (left + right) / 2.0,
        bottom + 36.0,
        x_label,
        "middle",
        "font-size:12px",
    );
    let (cx, cy) = (left - 44.0, (top + bottom) / 2.0);
    svg.raw(&format!(
        r#"<text x="{cx:.1}" y="{cy:.1}" text-anchor="middle" transform="rotate(-90 {cx:.1} {cy:.1})" style="font-family:sans-serif;font-size:12px">{}</text>"#,
        escape(y_label)
    ));
}

/// A legend: one coloured swatch and label per entry, in a column from (x, y).
pub fn legend(svg: &mut Svg, x: f64, y: f64, entries: &[(&str, String)]) {
    for (i, (colour, label)) in entries.iter().enumerate() {
        let yy = y + i as f64 * 17.0;
        svg.rect(x, yy - 9.0, 14.0, 10.0, &format!("fill:{colour}"));
        svg.text(x + 20.0, yy, label, "start", "font-size:12px");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_of_known_strings() {
        assert_eq!(base64(b"Man"), "TWFu");
        assert_eq!(base64(b"Ma"), "TWE=");
        assert_eq!(base64(b"M"), "TQ==");
        assert_eq!(base64(b""), "");
    }

    #[test]
    fn scales_and_ticks() {
        let log = Scale {
            min: 0.001,
            max: 10.0,
            from_px: 0.0,
            to_px: 400.0,
            log: true,
        };
        assert_eq!(log.ticks(), vec![0.001, 0.01, 0.1, 1.0, 10.0]);
        assert!((log.px(0.1) - 200.0).abs() < 1e-9);
        let lin = Scale {
            min: 0.0,
            max: 1.0,
            from_px: 300.0,
            to_px: 0.0,
            log: false,
        };
        assert_eq!(lin.ticks().len(), 6);
        assert_eq!(lin.px(0.5), 150.0);
        assert_eq!(
            (tick_label(0.2), tick_label(20.0), tick_label(0.001)),
            ("0.2".into(), "20".into(), "0.001".into())
        );
        assert_eq!(escape("a<b & \"c\""), "a&lt;b &amp; &quot;c&quot;");
    }
}
