//! `wog plot RUN [RUN ...]`: the curves of one or several runs' `metrics.jsonl` as one PNG a person can read.
//!
//! Six panels, each with a title, labelled axes with tick values, and a legend naming every curve (one colour per
//! run; solid and dashed lines tell two quantities of one run apart):
//!
//! 1. training loss (log y): `flow` (velocity MSE, solid), `condition` (1 − cos, dashed) and `state` (the state
//!    decoder's MSE, solid with dots);
//! 2. held-out flow loss (log y): eval `flow_from_z` (solid) and `flow_with_future` (dashed, stage I's bound);
//! 3. held-out condition cosine (linear y in [−1, 1]): eval `condition_cos_mean`;
//! 4. learning rate (linear y); 5. gradient norm (log y); 6. throughput (samples/s, linear y).
//!
//! A panel without points says so in its frame ("no eval points …") instead of staying blank. The figure's title
//! names the run (its folder, the config's `name` and the model's name from the run's resolved config) and its
//! last step. Text is drawn with DejaVu Sans from the Debian package `fonts-dejavu-core` (set-up installs it;
//! `WOG_FONT` names another TrueType file), through plotters' `ab_glyph` renderer.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{anyhow, bail, Context};
use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::FontStyle;
use wog_train::metrics::Curves;

/// Width of the PNG in pixels.
pub const WIDTH: u32 = 1500;
/// Height of one row of panels in pixels; the PNG is `ROWS * ROW_HEIGHT + TITLE_HEIGHT` high.
pub const ROW_HEIGHT: u32 = 380;
const ROWS: u32 = 3;
const TITLE_HEIGHT: u32 = 50;
/// The PNG's height in pixels.
pub const HEIGHT: u32 = ROWS * ROW_HEIGHT + TITLE_HEIGHT;

/// Run colours (matplotlib's tab10), in the order the runs are given.
const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];
const GREY: RGBColor = RGBColor(110, 110, 110);

const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

type Series = Vec<(f64, f64)>;

/// One run: its legend label, the config/model names from its `config.toml` (when present) and its curves.
struct Run {
    label: String,
    preset: Option<String>,
    curves: Curves,
}

/// Reads every run (a folder holding `metrics.jsonl`, or the file itself) and writes one PNG (`WIDTH` x `HEIGHT`).
pub fn run(runs: &[PathBuf], out: &Path, title: Option<&str>) -> anyhow::Result<()> {
    if runs.is_empty() {
        bail!("wog plot: name at least one run folder or metrics.jsonl");
    }
    if runs.len() > PALETTE.len() {
        bail!("wog plot: at most {} runs on one figure, got {}", PALETTE.len(), runs.len());
    }
    let runs = runs.iter().map(|r| load(r)).collect::<anyhow::Result<Vec<_>>>()?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create the directory", dir.display()))?;
    }
    register_font()?;
    let title = title.map(str::to_string).unwrap_or_else(|| default_title(&runs));
    draw(&runs, &title, out)?;
    for r in &runs {
        tracing::info!(
            "{}: {} training points, {} eval points",
            r.label,
            r.curves.flow.len().max(r.curves.lr.len()),
            r.curves.eval_flow.len().max(r.curves.eval_cos.len())
        );
    }
    tracing::info!("wrote {}", out.display());
    Ok(())
}

fn load(path: &Path) -> anyhow::Result<Run> {
    let (dir, metrics) = if path.is_dir() {
        (path.to_path_buf(), path.join("metrics.jsonl"))
    } else {
        (parent(path), path.to_path_buf())
    };
    let text = std::fs::read_to_string(&metrics).with_context(|| format!("{}: cannot read", metrics.display()))?;
    let curves = Curves::parse(&text, &metrics)?;
    let label = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| dir.display().to_string());
    let preset = ["config.resolved.toml", "config.toml"]
        .iter()
        .find_map(|f| std::fs::read_to_string(dir.join(f)).ok())
        .and_then(|t| preset_name(&t));
    Ok(Run { label, preset, curves })
}

fn parent(p: &Path) -> PathBuf {
    p.parent().filter(|d| !d.as_os_str().is_empty()).map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("."))
}

/// "config name (model name)" from a run's resolved config (`config.resolved.toml`, as the trainer writes it).
fn preset_name(text: &str) -> Option<String> {
    let t: toml::Table = text.parse().ok()?;
    let name = t.get("name")?.as_str()?.to_string();
    let model = t.get("model").and_then(|m| m.get("name")).and_then(|n| n.as_str());
    Some(match model {
        Some(m) => format!("{name} ({m})"),
        None => name,
    })
}

fn default_title(runs: &[Run]) -> String {
    let last = |r: &Run| {
        let c = &r.curves;
        [&c.flow, &c.lr, &c.eval_flow, &c.eval_cos].iter().filter_map(|s| s.last().map(|p| p.0)).fold(0.0, f64::max)
    };
    match runs {
        [r] => format!("{} — {}, {} steps", r.label, r.preset.as_deref().unwrap_or("training run"), last(r)),
        _ => {
            let names: Vec<String> = runs.iter().map(|r| format!("{} ({} steps)", r.label, last(r))).collect();
            format!("{} runs: {}", runs.len(), names.join(", "))
        }
    }
}

/// Registers the TrueType font plotters draws every text with (once per process).
fn register_font() -> anyhow::Result<()> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let candidates: Vec<PathBuf> = match std::env::var_os("WOG_FONT") {
            Some(p) => vec![PathBuf::from(p)],
            None => FONT_PATHS.iter().map(PathBuf::from).collect(),
        };
        let path = candidates.iter().find(|p| p.is_file()).ok_or_else(|| {
            format!(
                "no font for the plot's text: none of {} exists (install the Debian package fonts-dejavu-core, which \
                 scripts/setup.sh does, or set WOG_FONT to a .ttf file)",
                candidates.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
            )
        })?;
        let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        for style in [FontStyle::Normal, FontStyle::Bold] {
            plotters::style::register_font("sans-serif", style, bytes)
                .map_err(|_| format!("{}: not a TrueType font plotters can read", path.display()))?;
        }
        Ok(())
    })
    .clone()
    .map_err(|e| anyhow!(e))
}

/// One curve of a panel: legend text, points, colour, dashed or solid, with dots at its points or not.
struct Line<'a> {
    name: String,
    points: &'a Series,
    color: RGBColor,
    dashed: bool,
    dots: bool,
}

/// A panel: title, y-axis label, y scale, curves, and what to say when it has no points.
struct Panel<'a> {
    title: &'static str,
    y_label: &'static str,
    log: bool,
    /// A fixed y range (the cosine panel); None fits the data.
    y_range: Option<(f64, f64)>,
    lines: Vec<Line<'a>>,
    empty: &'static str,
}

fn panels<'a>(runs: &'a [Run]) -> Vec<Panel<'a>> {
    let many = runs.len() > 1;
    let name = |r: &Run, what: &str| if many { format!("{}: {what}", r.label) } else { what.to_string() };
    let mut p = vec![
        Panel {
            title: "training loss",
            y_label: "loss",
            log: true,
            y_range: None,
            lines: vec![],
            empty: "no training points",
        },
        Panel {
            title: "held-out flow loss",
            y_label: "flow loss (velocity MSE)",
            log: true,
            y_range: None,
            lines: vec![],
            empty: "no eval points (set run.eval_every and data.held_out_every)",
        },
        Panel {
            title: "held-out condition cosine cos(predicted, true O^c)",
            y_label: "cosine",
            log: false,
            y_range: Some((-1.05, 1.05)),
            lines: vec![],
            empty: "no eval points with conditions (stage II / WoG runs with run.eval_every)",
        },
        Panel {
            title: "learning rate",
            y_label: "lr",
            log: false,
            y_range: None,
            lines: vec![],
            empty: "no training points",
        },
        Panel {
            title: "gradient norm (before clipping)",
            y_label: "‖g‖₂",
            log: true,
            y_range: None,
            lines: vec![],
            empty: "no training points",
        },
        Panel {
            title: "throughput",
            y_label: "samples/s",
            log: false,
            y_range: None,
            lines: vec![],
            empty: "no training points",
        },
    ];
    for (r, &color) in runs.iter().zip(PALETTE.iter()) {
        let c = &r.curves;
        let line = |what: &str, points, dashed, dots| Line { name: name(r, what), points, color, dashed, dots };
        p[0].lines.push(line("flow (velocity MSE)", &c.flow, false, false));
        p[0].lines.push(line("condition (1 − cos)", &c.condition, true, false));
        p[0].lines.push(line("state decoder (MSE)", &c.state, false, true));
        p[1].lines.push(line("from z", &c.eval_flow, false, true));
        p[1].lines.push(line("with the true O^c", &c.eval_future, true, true));
        p[2].lines.push(line("predicted vs true O^c", &c.eval_cos, false, true));
        p[3].lines.push(line("lr", &c.lr, false, false));
        p[4].lines.push(line("grad norm", &c.grad_norm, false, false));
        p[5].lines.push(line("samples/s", &c.samples_per_s, false, false));
    }
    for panel in &mut p {
        panel.lines.retain(|l| l.points.iter().any(|q| !panel.log || q.1 > 0.0));
    }
    p
}

/// Step range over every curve, widened to a non-empty interval.
fn step_range(runs: &[Run]) -> (f64, f64) {
    let (lo, hi) = runs
        .iter()
        .flat_map(|r| r.curves.all())
        .flat_map(|s| s.iter().map(|p| p.0))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)));
    if hi > lo {
        (lo.min(0.0), hi)
    } else {
        (lo - 1.0, lo + 1.0)
    }
}

/// The y range of a panel's points: a log range (see below), or a linear one from 0 (throughput) padded above.
fn y_range(panel: &Panel) -> (f64, f64) {
    if let Some(r) = panel.y_range {
        return r;
    }
    let (lo, hi) = panel
        .lines
        .iter()
        .flat_map(|l| l.points.iter().map(|p| p.1))
        .filter(|v| !panel.log || *v > 0.0)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if panel.log {
        // Out to the next decade where it is near (plotters labels decades and what lies between them), else a
        // 15 % margin; at least a tenfold span.
        let (down, up) = (10f64.powf(lo.log10().floor()), 10f64.powf(hi.log10().ceil()));
        let mut lo = if lo / down < 3.0 { down } else { lo / 1.15 };
        let mut hi = if up / hi < 3.0 { up } else { hi * 1.15 };
        if hi / lo < 10.0 {
            let mid = (lo * hi).sqrt();
            (lo, hi) = (mid / 10f64.sqrt(), mid * 10f64.sqrt());
        }
        (lo, hi)
    } else {
        (0.0, if hi > 0.0 { hi * 1.1 } else { 1.0 })
    }
}

/// A log axis's key points over [lo, hi]: labels at 1, 2 and 5 of each decade (decades alone past three of them),
/// light lines at each decade's integer multiples. plotters' own log ticks label every multiple where fewer than two
/// decades show, and their labels run into each other.
fn log_key_points(lo: f64, hi: f64) -> (Vec<f64>, Vec<f64>) {
    let labelled: &[u32] = if hi / lo > 1e3 { &[1] } else { &[1, 2, 5] };
    let (mut bold, mut light) = (Vec::new(), Vec::new());
    for e in lo.log10().floor() as i32..=hi.log10().ceil() as i32 {
        for m in 1..10u32 {
            let v = f64::from(m) * 10f64.powi(e);
            if v >= lo * (1.0 - 1e-9) && v <= hi * (1.0 + 1e-9) {
                light.push(v);
                if labelled.contains(&m) {
                    bold.push(v);
                }
            }
        }
    }
    (bold, light)
}

/// Tick labels: plain decimals for moderate magnitudes, scientific notation otherwise.
fn tick(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if !(1e-2..1e5).contains(&a) {
        format!("{v:.1e}").replace(".0e", "e") // 2.5e-4 stays apart from 3e-4
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
type DrawResult = Result<(), DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>>;

fn draw(runs: &[Run], title: &str, out: &Path) -> anyhow::Result<()> {
    let fail = |e: &dyn std::fmt::Display| anyhow!("{}: cannot draw the plot ({e})", out.display());
    let root = BitMapBackend::new(out, (WIDTH, HEIGHT)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(&e))?;
    let (head, body) = root.split_vertically(TITLE_HEIGHT);
    head.titled(title, ("sans-serif", 26).into_font().style(FontStyle::Bold)).map_err(|e| fail(&e))?;
    let areas = body.split_evenly((ROWS as usize, 2));
    let x = step_range(runs);
    for (panel, area) in panels(runs).iter().zip(areas.iter()) {
        draw_panel(area, x, panel).map_err(|e| fail(&e))?;
    }
    root.present().map_err(|e| fail(&e))?;
    Ok(())
}

fn draw_panel(area: &Area, x: (f64, f64), panel: &Panel) -> DrawResult {
    let (lo, hi) = if panel.lines.is_empty() { (0.0, 1.0) } else { y_range(panel) };
    let mut builder = ChartBuilder::on(area);
    builder.margin(14).caption(panel.title, ("sans-serif", 20)).x_label_area_size(42).y_label_area_size(78);
    if panel.log && !panel.lines.is_empty() {
        let (bold, light) = log_key_points(lo, hi);
        let y = (lo..hi).log_scale().with_key_points(bold).with_light_points(light);
        let mut chart = builder.build_cartesian_2d(x.0..x.1, y)?;
        mesh(&mut chart, panel)?;
        draw_lines(&mut chart, &panel.lines)?;
    } else {
        let mut chart = builder.build_cartesian_2d(x.0..x.1, lo..hi)?;
        mesh(&mut chart, panel)?;
        if panel.lines.is_empty() {
            let text = ("sans-serif", 17).into_font().color(&GREY).pos(Pos::new(HPos::Center, VPos::Center));
            chart.draw_series(std::iter::once(Text::new(panel.empty, ((x.0 + x.1) / 2.0, (lo + hi) / 2.0), text)))?;
            return Ok(());
        }
        draw_lines(&mut chart, &panel.lines)?;
    }
    Ok(())
}

fn mesh<'a, X, Y>(chart: &mut ChartContext<'a, BitMapBackend<'a>, Cartesian2d<X, Y>>, panel: &Panel) -> DrawResult
where
    X: Ranged<ValueType = f64> + ValueFormatter<f64>,
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let y_desc = if panel.log { format!("{} (log scale)", panel.y_label) } else { panel.y_label.to_string() };
    let mut mesh = chart.configure_mesh();
    if panel.lines.is_empty() {
        mesh.y_labels(0); // no numbers on an axis without data
    }
    mesh.x_desc("optimizer step")
        .y_desc(y_desc)
        .x_max_light_lines(1)
        .x_label_formatter(&|v: &f64| tick(*v))
        .y_label_formatter(&|v: &f64| tick(*v))
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 15))
        .light_line_style(RGBColor(235, 235, 235))
        .bold_line_style(RGBColor(210, 210, 210))
        .draw()
}

fn draw_lines<'a, X, Y>(
    chart: &mut ChartContext<'a, BitMapBackend<'a>, Cartesian2d<X, Y>>,
    lines: &[Line],
) -> DrawResult
where
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    for l in lines {
        let color = l.color;
        let style = color.stroke_width(2);
        let pts = l.points.iter().copied();
        let anno = if l.dashed {
            chart.draw_series(DashedLineSeries::new(pts, 8, 5, style))?
        } else {
            chart.draw_series(LineSeries::new(pts, style))?
        };
        // A dashed curve's legend sample has a gap; one element type for both.
        let (a, b) = if l.dashed { (8, 14) } else { (11, 11) };
        anno.label(l.name.clone()).legend(move |(x, y)| {
            EmptyElement::at((x, y))
                + PathElement::new(vec![(0, 0), (a, 0)], color.stroke_width(2))
                + PathElement::new(vec![(b, 0), (22, 0)], color.stroke_width(2))
        });
        if l.dots {
            chart.draw_series(l.points.iter().map(|&p| Circle::new(p, 4, color.filled())))?;
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .label_font(("sans-serif", 14))
        .draw()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("wog-plot-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn write_run(dir: &Path, scale: f64, with_eval: bool) {
        std::fs::create_dir_all(dir).unwrap();
        let mut lines = String::new();
        for step in (10..=600u32).step_by(10) {
            let s = f64::from(step);
            let condition = if step < 100 { "null".to_string() } else { format!("{}", 0.5 / (1.0 + s / 50.0)) };
            lines.push_str(&format!(
                "{{\"step\":{step},\"loss\":{},\"flow\":{},\"condition\":{condition},\"lr\":{},\"grad_norm\":{},\
                 \"samples_per_s\":{}}}\n",
                scale * 2.0 / (1.0 + s / 50.0),
                scale * 1.5 / (1.0 + s / 50.0),
                3e-4 * (s / 100.0).min(1.0),
                3.0 + (s * 0.03).sin(),
                200.0 + 10.0 * (s * 0.1).cos()
            ));
            if with_eval && step % 200 == 0 {
                lines.push_str(&format!(
                    "{{\"step\":{step},\"eval\":{{\"condition_cos_mean\":{},\"flow_from_z\":{},\"flow_with_future\":{}}}}}\n",
                    s / 1000.0,
                    scale / (1.0 + s / 100.0),
                    scale / (2.0 + s / 100.0)
                ));
            }
        }
        std::fs::write(dir.join("metrics.jsonl"), lines).unwrap();
        std::fs::write(
            dir.join("config.resolved.toml"),
            "name = \"metaworld-vanilla\"\n[model]\nname = \"wog-metaworld-fast\"\n",
        )
        .unwrap();
    }

    fn count(img: &image::RgbImage, rgb: [u8; 3], x0: u32, y0: u32) -> usize {
        let (w, h) = (WIDTH / 2, ROW_HEIGHT);
        img.enumerate_pixels()
            .filter(|(x, y, p)| (x0..x0 + w).contains(x) && (y0..y0 + h).contains(y) && p.0 == rgb)
            .count()
    }

    /// Dark pixels (text, axes) in a band of the image: text rendered means many of them.
    fn dark(img: &image::RgbImage, y0: u32, y1: u32) -> usize {
        img.enumerate_pixels().filter(|(_, y, p)| (y0..y1).contains(y) && p.0.iter().all(|&c| c < 90)).count()
    }

    #[test]
    fn draws_titled_panels_with_text_curves_and_legends() {
        let dir = tmp_dir("ok");
        let (a, b) = (dir.join("vanilla"), dir.join("wog"));
        write_run(&a, 1.0, true);
        write_run(&b, 0.7, false);
        let out = dir.join("sub").join("curves.png");
        run(&[a.clone()], &out, None).unwrap();
        let img = image::open(&out).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
        // The title band holds text (a blank band would be all white).
        assert!(dark(&img, 0, TITLE_HEIGHT) > 300, "no title drawn");
        let blue = [31, 119, 180];
        let row = |r: u32| TITLE_HEIGHT + r * ROW_HEIGHT;
        assert!(count(&img, blue, 0, row(0)) > 300, "no training loss curve");
        assert!(count(&img, blue, WIDTH / 2, row(0)) > 50, "no held-out flow points");
        assert!(count(&img, blue, 0, row(1)) > 50, "no cosine points");
        // Two runs: the second run's colour appears in the training loss panel; its missing eval points are
        // not drawn there.
        run(&[a, b], &out, None).unwrap();
        let img = image::open(&out).unwrap().to_rgb8();
        let red = [214, 39, 40];
        assert!(count(&img, red, 0, row(0)) > 300, "second run's loss curve missing");
        assert!(count(&img, red, 0, row(1)) < 40, "a run without eval points drew cosine points");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_run_without_eval_points_says_so_in_the_panel() {
        let dir = tmp_dir("noeval");
        let a = dir.join("vanilla");
        write_run(&a, 1.0, false);
        let out = dir.join("curves.png");
        run(&[a.clone()], &out, None).unwrap();
        let with_text = image::open(&out).unwrap().to_rgb8();
        // The "no eval points" message is grey text in the middle of the held-out panel.
        let grey = count(&with_text, [GREY.0, GREY.1, GREY.2], WIDTH / 2, TITLE_HEIGHT);
        assert!(grey > 100, "the empty held-out panel says nothing ({grey} grey pixels)");
        assert_eq!(default_title(&[load(&a).unwrap()]), "vanilla — metaworld-vanilla (wog-metaworld-fast), 600 steps");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn log_axes_label_one_two_five_of_each_decade() {
        let (bold, light) = log_key_points(0.9, 35.0); // a gradient norm's range: 1.6 decades
        assert_eq!(bold, vec![1.0, 2.0, 5.0, 10.0, 20.0]);
        assert_eq!(light.len(), 1 + 9 + 3); // 0.9; 1 to 9; 10, 20, 30
        assert!(light.iter().all(|v| (0.9 * (1.0 - 1e-9)..=35.0).contains(v)));
        let (bold, _) = log_key_points(1e-3, 10.0); // four decades: the decades alone
        assert_eq!(bold.len(), 5);
        assert!(bold.iter().zip([1e-3, 1e-2, 0.1, 1.0, 10.0]).all(|(a, b)| (a / b - 1.0).abs() < 1e-9), "{bold:?}");
    }

    #[test]
    fn ticks_read_as_numbers() {
        assert_eq!(tick(0.0), "0");
        assert_eq!(tick(0.25), "0.25");
        assert_eq!(tick(3000.0), "3000");
        assert_eq!(tick(3e-4), "3e-4");
        assert_eq!(tick(2.5e-4), "2.5e-4");
        assert_eq!(tick(1.0), "1");
    }

    #[test]
    fn bad_lines_name_the_file_and_line() {
        let dir = tmp_dir("bad");
        let metrics = dir.join("metrics.jsonl");
        let out = dir.join("curves.png");
        let runs = [metrics.clone()];
        std::fs::write(&metrics, "{\"step\":0,\"loss\":1.0}\nnot json\n").unwrap();
        let err = run(&runs, &out, None).unwrap_err().to_string();
        assert!(err.contains("metrics.jsonl:2") && err.contains("JSON"), "{err}");
        std::fs::write(&metrics, "{\"step\":0,\"loss\":\"high\"}\n").unwrap();
        let err = run(&runs, &out, None).unwrap_err().to_string();
        assert!(err.contains("metrics.jsonl:1") && err.contains("`loss`"), "{err}");
        std::fs::write(&metrics, "{\"loss\":1.0}\n").unwrap();
        let err = run(&runs, &out, None).unwrap_err().to_string();
        assert!(err.contains("`step`"), "{err}");
        std::fs::write(&metrics, "\n").unwrap();
        assert!(run(&runs, &out, None).unwrap_err().to_string().contains("no metrics"));
        assert!(!out.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
