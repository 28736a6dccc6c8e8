//! `wog plot`: a run's `metrics.jsonl` rendered as a PNG of its training curves.
//!
//! The image has no text: `plotters` without a font feature cannot draw glyphs, and the project carries no font
//! file, so nothing here depends on a system font. Colours and panels are fixed instead (top to bottom):
//!
//! 1. log y: `loss` (blue), `flow` (red), `condition` (green); eval `flow_from_z` (magenta dots);
//!    light grey lines at every power of ten.
//! 2. log y: `lr` (black).
//! 3. log y: `grad_norm` (orange).
//! 4. linear y in [-1, 1]: eval `condition_cos_mean` (magenta line and dots); grey lines at -1, -0.5, 0, 0.5, 1.
//!
//! Every panel shares the step axis, from the first to the last step in the file. The ranges of each panel are
//! logged (`tracing::info`), so the numbers behind the picture are one `RUST_LOG=info` away.

use std::path::Path;

use anyhow::{anyhow, bail, Context};
use plotters::coord::Shift;
use plotters::prelude::*;

/// Width of the PNG in pixels.
pub const WIDTH: u32 = 1200;
/// Height of one panel in pixels; the PNG is `4 * PANEL_HEIGHT` high.
pub const PANEL_HEIGHT: u32 = 250;
const PANELS: u32 = 4;

const MAGENTA: RGBColor = RGBColor(200, 0, 200);
const ORANGE: RGBColor = RGBColor(230, 130, 0);
const DARK_GREEN: RGBColor = RGBColor(0, 150, 0);
const GRID: RGBColor = RGBColor(215, 215, 215);

/// The curves of one run, as (step, value) points in file order.
#[derive(Debug, Default)]
struct Curves {
    loss: Vec<(f64, f64)>,
    flow: Vec<(f64, f64)>,
    condition: Vec<(f64, f64)>,
    lr: Vec<(f64, f64)>,
    grad_norm: Vec<(f64, f64)>,
    eval_cos: Vec<(f64, f64)>,
    eval_flow: Vec<(f64, f64)>,
}

/// Reads `metrics` (one JSON object per line) and writes the curves to the PNG `out` (`WIDTH` x `4 * PANEL_HEIGHT`).
pub fn run(metrics: &Path, out: &Path) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(metrics).with_context(|| format!("{}: cannot read", metrics.display()))?;
    let curves = parse(&text, metrics)?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create the directory", dir.display()))?;
    }
    draw(&curves, out)?;
    tracing::info!(
        "{}: {} training points, {} eval points -> {}",
        metrics.display(),
        curves.loss.len().max(curves.lr.len()),
        curves.eval_cos.len().max(curves.eval_flow.len()),
        out.display()
    );
    Ok(())
}

/// A field that is absent or null gives None; a number gives Some; anything else is an error naming `what`.
fn number(obj: &serde_json::Map<String, serde_json::Value>, key: &str, what: &str) -> anyhow::Result<Option<f64>> {
    match obj.get(key) {
        None | Some(serde_json::Value::Null) => Ok(None),
        Some(v) => v.as_f64().map(Some).ok_or_else(|| anyhow!("{what}: `{key}` must be a number or null, got {v}")),
    }
}

fn parse(text: &str, metrics: &Path) -> anyhow::Result<Curves> {
    let mut c = Curves::default();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let what = format!("{}:{}", metrics.display(), i + 1);
        let value: serde_json::Value =
            serde_json::from_str(line).map_err(|e| anyhow!("{what}: expected one JSON object per line ({e})"))?;
        let obj = value.as_object().ok_or_else(|| anyhow!("{what}: expected a JSON object, got {value}"))?;
        let step = number(obj, "step", &what)?.ok_or_else(|| anyhow!("{what}: expected a numeric `step`"))?;
        if let Some(eval) = obj.get("eval").filter(|v| !v.is_null()) {
            let eval = eval.as_object().ok_or_else(|| anyhow!("{what}: `eval` must be an object, got {eval}"))?;
            if let Some(v) = number(eval, "condition_cos_mean", &what)? {
                c.eval_cos.push((step, v));
            }
            if let Some(v) = number(eval, "flow_from_z", &what)? {
                c.eval_flow.push((step, v));
            }
            continue;
        }
        let fields: [(&str, &mut Vec<(f64, f64)>); 5] = [
            ("loss", &mut c.loss),
            ("flow", &mut c.flow),
            ("condition", &mut c.condition),
            ("lr", &mut c.lr),
            ("grad_norm", &mut c.grad_norm),
        ];
        for (key, points) in fields {
            if let Some(v) = number(obj, key, &what)? {
                points.push((step, v));
            }
        }
    }
    let train = c.loss.len() + c.flow.len() + c.condition.len() + c.lr.len() + c.grad_norm.len();
    if train + c.eval_cos.len() + c.eval_flow.len() == 0 {
        bail!(
            "{}: no metrics found (expected lines with `step` and `loss`/`flow`/`condition`/`lr`/`grad_norm`, or `eval`)",
            metrics.display()
        );
    }
    Ok(c)
}

/// Step range over every curve, widened to a non-empty interval.
fn step_range(c: &Curves) -> (f64, f64) {
    let all = [&c.loss, &c.flow, &c.condition, &c.lr, &c.grad_norm, &c.eval_cos, &c.eval_flow];
    let (lo, hi) = all
        .iter()
        .flat_map(|s| s.iter().map(|p| p.0))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)));
    if hi > lo {
        (lo, hi)
    } else {
        (lo - 1.0, lo + 1.0)
    }
}

/// Positive finite values only (the log panels), with the y range widened to whole decades.
fn log_range(series: &[&Vec<(f64, f64)>]) -> Option<(f64, f64)> {
    let (lo, hi) = series
        .iter()
        .flat_map(|s| s.iter().map(|p| p.1))
        .filter(|v| v.is_finite() && *v > 0.0)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !lo.is_finite() {
        return None;
    }
    let (lo, hi) = (10f64.powf(lo.log10().floor()), 10f64.powf(hi.log10().ceil()));
    Some(if hi > lo { (lo, hi) } else { (lo, lo * 10.0) })
}

fn positive(points: &[(f64, f64)]) -> impl Iterator<Item = (f64, f64)> + '_ {
    points.iter().copied().filter(|p| p.1.is_finite() && p.1 > 0.0)
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

fn draw(c: &Curves, out: &Path) -> anyhow::Result<()> {
    let fail = |e: &dyn std::fmt::Display| anyhow!("{}: cannot draw the plot ({e})", out.display());
    let root = BitMapBackend::new(out, (WIDTH, PANELS * PANEL_HEIGHT)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let panels = root.split_evenly((PANELS as usize, 1));
    let x = step_range(c);
    tracing::info!("steps {} .. {}", x.0, x.1);

    let losses: [(&str, &Vec<(f64, f64)>, RGBColor); 3] =
        [("loss", &c.loss, BLUE), ("flow", &c.flow, RED), ("condition", &c.condition, DARK_GREEN)];
    log_panel(&panels[0], x, &losses, &[("eval flow_from_z", &c.eval_flow, MAGENTA)]).map_err(|e| fail(&e))?;
    log_panel(&panels[1], x, &[("lr", &c.lr, BLACK)], &[]).map_err(|e| fail(&e))?;
    log_panel(&panels[2], x, &[("grad_norm", &c.grad_norm, ORANGE)], &[]).map_err(|e| fail(&e))?;
    cos_panel(&panels[3], x, &c.eval_cos).map_err(|e| fail(&e))?;
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}

type DrawResult = Result<(), DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>>;

/// A framed panel with a log y axis: `lines` drawn as polylines, `dots` as filled circles.
fn log_panel(
    area: &Area,
    x: (f64, f64),
    lines: &[(&str, &Vec<(f64, f64)>, RGBColor)],
    dots: &[(&str, &Vec<(f64, f64)>, RGBColor)],
) -> DrawResult {
    let all: Vec<&Vec<(f64, f64)>> = lines.iter().chain(dots).map(|s| s.1).collect();
    let Some((lo, hi)) = log_range(&all) else {
        return frame_only(area);
    };
    for (name, points, _) in lines.iter().chain(dots) {
        let (n, min, max) = positive(points)
            .fold((0, f64::INFINITY, f64::NEG_INFINITY), |(n, a, b), p| (n + 1, a.min(p.1), b.max(p.1)));
        if n > 0 {
            tracing::info!("{name}: {n} points, {min:.4e} .. {max:.4e}");
        }
    }
    let mut chart = ChartBuilder::on(area).margin(12).build_cartesian_2d(x.0..x.1, (lo..hi).log_scale())?;
    let mut decade = lo;
    while decade <= hi * 1.0001 {
        chart.draw_series(LineSeries::new([(x.0, decade), (x.1, decade)], GRID))?;
        decade *= 10.0;
    }
    for (_, points, color) in lines {
        chart.draw_series(LineSeries::new(positive(points), color.stroke_width(2)))?;
    }
    for (_, points, color) in dots {
        chart.draw_series(positive(points).map(|p| Circle::new(p, 4, color.filled())))?;
    }
    chart.draw_series([Rectangle::new([(x.0, lo), (x.1, hi)], BLACK.stroke_width(1))])?;
    Ok(())
}

/// The eval panel: cosine in [-1, 1] on a linear axis.
fn cos_panel(area: &Area, x: (f64, f64), points: &[(f64, f64)]) -> DrawResult {
    let mut chart = ChartBuilder::on(area).margin(12).build_cartesian_2d(x.0..x.1, -1.05f64..1.05f64)?;
    for y in [-1.0, -0.5, 0.0, 0.5, 1.0] {
        chart.draw_series(LineSeries::new([(x.0, y), (x.1, y)], GRID))?;
    }
    let finite = || points.iter().copied().filter(|p| p.1.is_finite());
    chart.draw_series(LineSeries::new(finite(), MAGENTA.stroke_width(2)))?;
    chart.draw_series(finite().map(|p| Circle::new(p, 4, MAGENTA.filled())))?;
    chart.draw_series([Rectangle::new([(x.0, -1.05), (x.1, 1.05)], BLACK.stroke_width(1))])?;
    if let (Some(first), Some(last)) = (finite().next(), finite().last()) {
        tracing::info!(
            "eval condition_cos_mean: {:.4} at step {} .. {:.4} at step {}",
            first.1,
            first.0,
            last.1,
            last.0
        );
    }
    Ok(())
}

/// A panel whose curves have no positive value: an empty frame, so the layout stays the same.
fn frame_only(area: &Area) -> DrawResult {
    let (w, h) = area.dim_in_pixel();
    area.draw(&Rectangle::new([(12, 12), (w as i32 - 12, h as i32 - 12)], BLACK.stroke_width(1)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp_dir(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("wog-plot-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn writes_a_png_of_the_expected_size_with_curves() {
        let dir = tmp_dir("ok");
        let metrics = dir.join("metrics.jsonl");
        let mut lines = String::new();
        for step in 0..60u32 {
            let s = f64::from(step);
            let condition = if step < 10 { "null".to_string() } else { format!("{}", 0.5 / (1.0 + s)) };
            lines.push_str(&format!(
                "{{\"step\":{step},\"loss\":{},\"flow\":{},\"condition\":{condition},\"lr\":{},\"grad_norm\":{}}}\n",
                2.0 / (1.0 + s),
                1.5 / (1.0 + s),
                1e-4 * (s + 1.0).min(10.0) / 10.0,
                3.0 + (s * 0.3).sin()
            ));
            if step % 20 == 19 {
                lines.push_str(&format!(
                    "{{\"step\":{step},\"eval\":{{\"condition_cos_mean\":{},\"flow_from_z\":{}}}}}\n",
                    s / 100.0,
                    1.0 / (1.0 + s)
                ));
            }
        }
        std::fs::write(&metrics, lines).unwrap();
        let out = dir.join("sub").join("curves.png");
        let _ = std::fs::remove_file(&out);
        run(&metrics, &out).unwrap();
        assert!(out.is_file(), "{} was not written", out.display());
        let img = image::open(&out).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (WIDTH, PANELS * PANEL_HEIGHT));
        // The loss panel holds blue pixels (the loss curve), the eval panel magenta ones.
        let count = |rgb: [u8; 3], y0: u32, y1: u32| {
            img.enumerate_pixels().filter(|(_, y, p)| (y0..y1).contains(y) && p.0 == rgb).count()
        };
        assert!(count([0, 0, 255], 0, PANEL_HEIGHT) > 100, "no loss curve drawn");
        assert!(count([200, 0, 200], 3 * PANEL_HEIGHT, 4 * PANEL_HEIGHT) > 20, "no eval curve drawn");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_lines_name_the_file_and_line() {
        let dir = tmp_dir("bad");
        let metrics = dir.join("metrics.jsonl");
        let out = dir.join("curves.png");
        std::fs::write(&metrics, "{\"step\":0,\"loss\":1.0}\nnot json\n").unwrap();
        let err = run(&metrics, &out).unwrap_err().to_string();
        assert!(err.contains("metrics.jsonl:2") && err.contains("JSON"), "{err}");
        std::fs::write(&metrics, "{\"step\":0,\"loss\":\"high\"}\n").unwrap();
        let err = run(&metrics, &out).unwrap_err().to_string();
        assert!(err.contains("metrics.jsonl:1") && err.contains("`loss`"), "{err}");
        std::fs::write(&metrics, "{\"loss\":1.0}\n").unwrap();
        let err = run(&metrics, &out).unwrap_err().to_string();
        assert!(err.contains("`step`"), "{err}");
        std::fs::write(&metrics, "\n").unwrap();
        assert!(run(&metrics, &out).unwrap_err().to_string().contains("no metrics"));
        assert!(!out.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
