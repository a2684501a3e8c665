//! Charts and the data behind them: the embedded font, PNG encoding, a CSV read as columns,
//! and line charts (learning curves of `liftrl plot` and `liftrl experiment`). The filmstrip
//! draws with the same font and encoder.

use std::collections::HashMap;
use std::path::Path;
use std::sync::OnceLock;

use anyhow::{ensure, Context};
use plotters::prelude::*;
use plotters::style::{register_font, FontFamily, FontStyle};

const FONT: &str = "liftrl-dejavu-sans";

/// The embedded DejaVu Sans (the `dejavu` crate), registered with plotters once per process:
/// no system font is assumed.
pub fn font() -> anyhow::Result<FontFamily<'static>> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok());
    ensure!(ok, "the embedded DejaVu Sans font could not be loaded");
    Ok(FontFamily::Name(FONT))
}

/// An 8-bit RGB image as PNG bytes.
pub fn encode_png(rgb: &[u8], w: u32, h: u32) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header().context("encoding the PNG")?;
    writer.write_image_data(rgb).context("encoding the PNG")?;
    writer.finish().context("encoding the PNG")?;
    Ok(out)
}

/// A CSV file as columns.
pub struct Csv {
    cols: HashMap<String, Vec<f64>>,
}

impl Csv {
    /// Reads a CSV with a header line; cells that are not numbers are NaN.
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        let mut lines = text.lines();
        let header: Vec<String> = lines.next().unwrap_or_default().split(',').map(str::to_string).collect();
        let mut cols: HashMap<String, Vec<f64>> = header.iter().map(|h| (h.clone(), Vec::new())).collect();
        for l in lines.filter(|l| !l.is_empty()) {
            for (h, v) in header.iter().zip(l.split(',')) {
                cols.get_mut(h).expect("a header column").push(v.parse().unwrap_or(f64::NAN));
            }
        }
        Ok(Self { cols })
    }

    /// A column by its header name (empty if there is none).
    pub fn col(&self, name: &str) -> &[f64] {
        self.cols.get(name).map_or(&[], |v| v.as_slice())
    }

    /// `(x, y)` points where `y` is finite.
    pub fn series(&self, x: &str, y: &str) -> Vec<(f64, f64)> {
        self.col(x).iter().zip(self.col(y)).filter(|(a, b)| a.is_finite() && b.is_finite()).map(|(&a, &b)| (a, b)).collect()
    }
}

/// One curve of a chart: label, points, colour, dashed.
pub type Series = (String, Vec<(f64, f64)>, RGBColor, bool);

/// A line chart as PNG, written atomically: `(label, points, colour, dashed)` per series, an
/// optional horizontal reference line, an optional fixed y range.
pub fn line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    hline: Option<f64>,
    y_range: Option<(f64, f64)>,
) -> anyhow::Result<()> {
    let font = font()?;
    let (w, h) = (960u32, 560u32);
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    let pts = series.iter().flat_map(|s| s.1.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in pts {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if !x0.is_finite() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    let (y0, y1) = y_range.unwrap_or_else(|| {
        let pad = ((y1 - y0) * 0.05).max(1e-6);
        (y0 - pad, y1 + pad)
    });
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (font, 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .label_style((font, 13))
            .axis_desc_style((font, 14))
            .light_line_style(RGBColor(245, 245, 245))
            .x_label_formatter(&|v| tick(*v))
            .draw()?;
        for (label, points, color, dashed) in series {
            let (style, c) = (color.stroke_width(2), *color);
            if *dashed {
                chart
                    .draw_series(DashedLineSeries::new(points.iter().copied(), 6, 4, style))?
                    .label(label.as_str())
                    .legend(move |(x, y)| plotters::element::DashedPathElement::new(vec![(x, y), (x + 20, y)], 5, 3, c.stroke_width(2)));
            } else {
                chart
                    .draw_series(LineSeries::new(points.iter().copied(), style))?
                    .label(label.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
            }
        }
        if let Some(t) = hline {
            chart
                .draw_series(DashedLineSeries::new([(x0, t), (x1, t)], 3, 3, BLACK.stroke_width(1)))?
                .label(format!("threshold {t}"))
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
        }
        chart
            .configure_series_labels()
            .label_font((font, 13))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .position(SeriesLabelPosition::UpperLeft)
            .draw()?;
        root.present()?;
    }
    super::output::write(path, &encode_png(&rgb, w, h)?)
}

/// An axis tick: plain up to 10,000, then in thousands or millions (env-step axes).
fn tick(v: f64) -> String {
    match v.abs() {
        a if a >= 1e6 => format!("{:.1}M", v / 1e6),
        a if a >= 1e4 => format!("{:.0}k", v / 1e3),
        _ => format!("{v:.0}"),
    }
}
