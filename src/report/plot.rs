//! PNG pictures: learning curves with bands, 2-D scatters coloured by group, and CN/GRF
//! episodes. plotters draws into an RGB buffer, png encodes it, and the file is written
//! atomically: a run killed at any moment leaves no half-written image.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, bail, Result};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

/// The font every label is drawn with (Debian's fonts-dejavu-core, installed by setup.sh).
const FONT: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

pub const WIDTH: u32 = 960;
pub const HEIGHT: u32 = 640;

fn register_font() -> Result<()> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            let bytes = std::fs::read(FONT).map_err(|e| {
                format!("cannot read the plot font {FONT} ({e}): run `make setup` (it installs fonts-dejavu-core)")
            })?;
            plotters::style::register_font("sans-serif", FontStyle::Normal, Box::leak(bytes.into_boxed_slice()))
                .map_err(|_| format!("{FONT} is not a usable font"))
        })
        .clone()
        .map_err(|e| anyhow!(e))
}

/// A colour per series or group, distinguishable and stable.
pub fn colour(k: usize) -> RGBColor {
    const PALETTE: [RGBColor; 10] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
    ];
    PALETTE[k % PALETTE.len()]
}

/// Draws with `draw` on a white canvas and writes the PNG to `path`.
fn render(
    path: &Path,
    draw: impl FnOnce(DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> Result<()>,
) -> Result<()> {
    register_font()?;
    let mut rgb = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_error)?;
        draw(root.clone())?;
        root.present().map_err(plot_error)?;
    }
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, WIDTH, HEIGHT);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        // Plots are mostly flat colour: the best compression with adaptive filtering makes them
        // several times smaller.
        encoder.set_compression(png::Compression::Best);
        encoder.set_adaptive_filter(png::AdaptiveFilterType::Adaptive);
        encoder.write_header()?.write_image_data(&rgb)?;
    }
    crate::io::write_atomic(path, &bytes)
}

type Chart<'a, 'b> = ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The legend of the labelled series, in the top-right corner.
fn draw_legend<'a, 'b: 'a>(chart: &mut Chart<'a, 'b>, font_size: u32) -> Result<()> {
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", font_size))
        .draw()
        .map_err(plot_error)
}

fn plot_error<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing failed: {e:?}")
}

/// One line with its band: `(x, mean, low, high)` points.
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64, f64, f64)>,
}

/// A published figure drawn across a curves picture as a dashed line, in the colour of the
/// series it belongs to.
#[derive(Clone, Debug, PartialEq)]
pub struct Reference {
    pub label: String,
    pub value: f64,
    /// The index of its series (for the colour).
    pub series: usize,
}

fn span(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    // A lone value (one evaluation, a flat line) still gets a readable range around it.
    let pad = ((hi - lo) * 0.05).max(hi.abs().max(lo.abs()) * 0.05).max(1e-3);
    (lo - pad, hi + pad)
}

/// The x label of learning curves, whose axis is then written in k and M.
pub const STEPS: &str = "environment steps";

/// `v` with at most `decimals` decimals and no trailing zeros: 0.30000000000000004 is "0.3".
fn trimmed(v: f64, decimals: usize) -> String {
    let text = format!("{v:.decimals$}");
    let text = if text.contains('.') { text.trim_end_matches('0').trim_end_matches('.') } else { &text };
    if text == "-0" {
        "0".to_string()
    } else {
        text.to_string()
    }
}

/// A step count as people write it: 950, 250k, 1.5M.
pub fn steps_label(x: f64) -> String {
    match x.abs() {
        a if a >= 1e6 => format!("{}M", trimmed(x / 1e6, 2)),
        a if a >= 1e3 => format!("{}k", trimmed(x / 1e3, 2)),
        _ => trimmed(x, 2),
    }
}

/// A tick of any other axis (a study's key: a learning rate, a switch's 0 and 1): plotters
/// places ticks at sums of floats, which print as 0.30000000000000004 unless rounded.
pub fn tick_label(x: f64) -> String {
    trimmed(x, 6)
}

/// A fixed y axis, low to high; none: the data's span.
pub type YRange = Option<(f64, f64)>;

/// Learning curves: a line per series and its band, shaded, and each reference as a dashed
/// line; the legend above them. `y_range` fixes the y axis (a rate on its whole scale, 0 to 1);
/// none: the data's span, the references included.
pub fn curves(
    path: &Path,
    title: &str,
    (x_label, y_label): (&str, &str),
    series: &[Series],
    references: &[Reference],
    y_range: YRange,
) -> Result<()> {
    if series.iter().all(|s| s.points.is_empty()) {
        bail!("no points to draw for {title}");
    }
    let all = || series.iter().flat_map(|s| s.points.iter());
    let (x0, x1) = span(all().map(|p| p.0));
    let marked = references.iter().map(|r| r.value);
    let (y0, y1) = y_range.unwrap_or_else(|| span(all().flat_map(|p| [p.2, p.3]).chain(marked)));
    // Headroom above the curves for the legend (about 20 px a line of the ~530 px plot), so
    // that it never covers a curve.
    let legend = (20.0 * (series.len() + references.len()) as f64 + 28.0) / 530.0;
    let y1 = y1 + (y1 - y0) * legend / (1.0 - legend);
    let steps_axis = x_label == STEPS;
    render(path, |root| {
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 24))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(64)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(plot_error)?;
        let steps = |x: &f64| steps_label(*x);
        let plain = |x: &f64| tick_label(*x);
        let x_format: &dyn Fn(&f64) -> String = if steps_axis { &steps } else { &plain };
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .x_label_formatter(x_format)
            .label_style(("sans-serif", 15))
            .draw()
            .map_err(plot_error)?;
        for (k, s) in series.iter().enumerate() {
            let c = colour(k);
            let mut band: Vec<(f64, f64)> = s.points.iter().map(|p| (p.0, p.3)).collect();
            band.extend(s.points.iter().rev().map(|p| (p.0, p.2)));
            chart.draw_series(std::iter::once(Polygon::new(band, c.mix(0.2)))).map_err(plot_error)?;
            chart
                .draw_series(LineSeries::new(s.points.iter().map(|p| (p.0, p.1)), c.stroke_width(2)))
                .map_err(plot_error)?
                .label(s.label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
            // Each evaluation marked, so that a curve of one point still shows.
            chart.draw_series(s.points.iter().map(|p| Circle::new((p.0, p.1), 3, c.filled()))).map_err(plot_error)?;
        }
        for r in references {
            let c = colour(r.series);
            chart
                .draw_series(DashedLineSeries::new([(x0, r.value), (x1, r.value)], 8, 6, c.stroke_width(2)))
                .map_err(plot_error)?
                .label(r.label.clone())
                .legend(move |(x, y)| {
                    plotters::element::DashedPathElement::new(vec![(x, y), (x + 20, y)], 5, 3, c.stroke_width(2))
                });
        }
        draw_legend(&mut chart, 16)?;
        Ok(())
    })
}

/// A scatter of points coloured by their group, the groups' centres marked and named
/// `"{legend} {g}"` in the legend (`legend`: what a group is, e.g. "group", "agent"), the axes
/// named `axes` (e.g. "PC 1", "PC 2").
pub fn scatter(
    path: &Path,
    title: &str,
    points: &[(f64, f64, usize)],
    centres: &[(f64, f64, usize)],
    legend: &str,
    axes: (&str, &str),
) -> Result<()> {
    if points.is_empty() {
        bail!("no points to draw for {title}");
    }
    let (x0, x1) = span(points.iter().chain(centres).map(|p| p.0));
    let (y0, y1) = span(points.iter().chain(centres).map(|p| p.1));
    render(path, |root| {
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(16)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .x_desc(axes.0)
            .y_desc(axes.1)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(plot_error)?;
        chart
            .draw_series(points.iter().map(|&(x, y, g)| Circle::new((x, y), 3, colour(g).mix(0.6).filled())))
            .map_err(plot_error)?;
        for &(x, y, g) in centres {
            chart
                .draw_series([
                    Circle::new((x, y), 9, colour(g).filled()),
                    Circle::new((x, y), 9, BLACK.stroke_width(2)),
                ])
                .map_err(plot_error)?
                .label(format!("{legend} {g}"))
                .legend(move |(x, y)| Circle::new((x + 8, y), 5, colour(g).filled()));
        }
        if !centres.is_empty() {
            draw_legend(&mut chart, 15)?;
        }
        Ok(())
    })
}

/// One episode seen from above: each agent's path coloured, step by step, by its group (grey
/// without groups), from a ring (its start) to a numbered dot (its end); the marks (landmarks
/// or the ball's path) in black.
pub struct EpisodePicture {
    pub title: String,
    /// The field: `(x0, x1, y0, y1)`.
    pub field: (f64, f64, f64, f64),
    /// `[agent][step]` `(x, y, group)`.
    pub agents: Vec<Vec<(f64, f64, Option<usize>)>>,
    /// `[mark][step]`
    pub marks: Vec<Vec<(f64, f64)>>,
    /// Landmarks are fixed (crosses); the ball moves (a path).
    pub marks_move: bool,
    /// GRF: the players no agent controls, `[player][step]`, with whether each is an opponent
    /// and whether it is its team's keeper; the field is then drawn as a pitch.
    pub others: Vec<OtherPlayer>,
    pub pitch: bool,
    /// What the agents' colours are: "group" (CoS), "role" (RODE).
    pub legend: &'static str,
}

/// A player of a GRF episode that no agent controls.
pub struct OtherPlayer {
    pub track: Vec<(f64, f64)>,
    pub opponent: bool,
    pub keeper: bool,
}

/// The lines of gfootball's pitch in its coordinates (x in [-1, 1], y in [-0.42, 0.42]; a unit of
/// x is 52.5 m, one of y 81 m): touch and goal lines, halfway line, centre circle, both penalty
/// and goal areas, and the goals (7.32 m wide, drawn behind the goal lines).
fn pitch_lines() -> Vec<Vec<(f64, f64)>> {
    let (xl, yl) = (1.0, 0.42);
    let rect = |x0: f64, x1: f64, h: f64| vec![(x0, -h), (x1, -h), (x1, h), (x0, h), (x0, -h)];
    let mut lines = vec![rect(-xl, xl, yl), vec![(0.0, -yl), (0.0, yl)]];
    let circle: Vec<(f64, f64)> = (0..=48)
        .map(|k| {
            let a = k as f64 / 48.0 * std::f64::consts::TAU;
            (9.15 / 52.5 * a.cos(), 9.15 / 81.0 * a.sin())
        })
        .collect();
    lines.push(circle);
    for side in [-1.0, 1.0] {
        let box_at = |depth_m: f64, half_width_m: f64| {
            let x = side * (xl - depth_m / 52.5);
            rect(side * xl, x, half_width_m / 81.0)
        };
        lines.push(box_at(16.5, 20.16));
        lines.push(box_at(5.5, 9.16));
        lines.push(rect(side * xl, side * (xl + 0.03), 3.66 / 81.0));
    }
    lines
}

/// A GRF agent's position moving this far in one step means its controlled player changed (a
/// player runs about 0.015 a step).
const SWITCH: f64 = 0.15;

pub fn episode(path: &Path, picture: &EpisodePicture) -> Result<()> {
    let (x0, x1, y0, y1) = picture.field;
    render(path, |root| {
        let mut chart = ChartBuilder::on(&root)
            .caption(&picture.title, ("sans-serif", 22))
            .margin(16)
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(plot_error)?;
        if picture.pitch {
            chart.plotting_area().fill(&RGBColor(226, 240, 222)).map_err(plot_error)?;
            for line in pitch_lines() {
                chart.draw_series(LineSeries::new(line, WHITE.stroke_width(2))).map_err(plot_error)?;
            }
            for other in &picture.others {
                let c = if other.opponent { RGBColor(200, 40, 40) } else { RGBColor(90, 90, 90) };
                // A teammate is listed only while no agent controls it: its track has gaps.
                for pair in other.track.windows(2).filter(|p| (p[0].0 - p[1].0).hypot(p[0].1 - p[1].1) < SWITCH) {
                    chart
                        .draw_series(LineSeries::new(pair.iter().copied(), c.mix(0.4).stroke_width(1)))
                        .map_err(plot_error)?;
                }
                if let Some(&(x, y)) = other.track.last() {
                    let size = if other.keeper { 7 } else { 5 };
                    chart.draw_series([TriangleMarker::new((x, y), size, c.filled())]).map_err(plot_error)?;
                }
            }
        } else {
            chart.configure_mesh().label_style(("sans-serif", 14)).draw().map_err(plot_error)?;
        }
        for track in &picture.marks {
            if picture.marks_move {
                chart.draw_series(LineSeries::new(track.iter().copied(), BLACK.stroke_width(1))).map_err(plot_error)?;
            } else if let Some(&(x, y)) = track.first() {
                chart.draw_series([Cross::new((x, y), 10, BLACK.stroke_width(3))]).map_err(plot_error)?;
            }
        }
        let shade = |g: Option<usize>| g.map_or(RGBColor(120, 120, 120), colour);
        for (i, track) in picture.agents.iter().enumerate() {
            if let Some(&(x, y, g)) = track.first() {
                chart.draw_series([Circle::new((x, y), 6, shade(g).stroke_width(2))]).map_err(plot_error)?;
            }
            // On GRF an agent controls whichever player is active: a switch is a jump, not a run.
            for pair in track.windows(2).filter(|p| !picture.pitch || (p[0].0 - p[1].0).hypot(p[0].1 - p[1].1) < SWITCH)
            {
                let (a, b) = (pair[0], pair[1]);
                chart
                    .draw_series([PathElement::new(vec![(a.0, a.1), (b.0, b.1)], shade(a.2).stroke_width(3))])
                    .map_err(plot_error)?;
            }
            if let Some(&(x, y, g)) = track.last() {
                chart.draw_series([Circle::new((x, y), 7, shade(g).filled())]).map_err(plot_error)?;
                chart
                    .draw_series([Text::new(format!("{i}"), (x, y), ("sans-serif", 16).into_font())])
                    .map_err(plot_error)?;
            }
        }
        let mut groups: Vec<usize> = picture.agents.iter().flatten().filter_map(|p| p.2).collect();
        groups.sort();
        groups.dedup();
        for g in &groups {
            let c = colour(*g);
            chart
                .draw_series(std::iter::empty::<Circle<(f64, f64), i32>>())
                .map_err(plot_error)?
                .label(format!("{} {g}", picture.legend))
                .legend(move |(x, y)| Circle::new((x + 8, y), 5, c.filled()));
        }
        if picture.pitch {
            for (name, c) in
                [("opponents (last position)", RGBColor(200, 40, 40)), ("our other players", RGBColor(90, 90, 90))]
            {
                chart
                    .draw_series(std::iter::empty::<Circle<(f64, f64), i32>>())
                    .map_err(plot_error)?
                    .label(name)
                    .legend(move |(x, y)| TriangleMarker::new((x + 8, y), 5, c.filled()));
            }
            chart
                .draw_series(std::iter::empty::<Circle<(f64, f64), i32>>())
                .map_err(plot_error)?
                .label("ball")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(1)));
        }
        if !groups.is_empty() || picture.pitch {
            draw_legend(&mut chart, 15)?;
        }
        Ok(())
    })
}

/// A table of counts as a picture: one row per `rows` name, one column per `columns` name, each
/// cell shaded and labelled by its share of its row (`counts[r][c]`), the row's total at its end.
/// The title may hold two lines.
pub fn heatmap(path: &Path, title: &str, rows: &[String], columns: &[String], counts: &[Vec<usize>]) -> Result<()> {
    if rows.is_empty() || columns.is_empty() {
        bail!("no cells to draw for {title}");
    }
    let (nr, nc) = (rows.len(), columns.len());
    render(path, |root| {
        let (top, left, right, bottom) = (70i32, 150i32, 110i32, 60i32);
        let (w, h) = (WIDTH as i32 - left - right, HEIGHT as i32 - top - bottom);
        let (cw, ch) = (w / nc as i32, h / nr as i32);
        for (i, line) in title.lines().take(2).enumerate() {
            let font = ("sans-serif", 20).into_font();
            root.draw(&Text::new(line.to_string(), (16, 6 + 22 * i as i32), font)).map_err(plot_error)?;
        }
        for (c, name) in columns.iter().enumerate() {
            let x = left + c as i32 * cw + 8;
            root.draw(&Text::new(name.clone(), (x, top - 24), ("sans-serif", 16).into_font())).map_err(plot_error)?;
        }
        for (r, name) in rows.iter().enumerate() {
            let y = top + r as i32 * ch;
            let total: usize = counts[r].iter().sum();
            root.draw(&Text::new(name.clone(), (16, y + ch / 2 - 8), ("sans-serif", 16).into_font()))
                .map_err(plot_error)?;
            for (c, &count) in counts[r].iter().enumerate() {
                let share = count as f64 / total.max(1) as f64;
                let shade = (255.0 * (1.0 - 0.85 * share)) as u8;
                let x = left + c as i32 * cw;
                let cell = [(x, y), (x + cw - 2, y + ch - 2)];
                root.draw(&Rectangle::new(cell, RGBColor(shade, shade, 255).filled())).map_err(plot_error)?;
                let label = format!("{:.0}%", 100.0 * share);
                let colour = if share > 0.6 { WHITE } else { BLACK };
                let font = ("sans-serif", 18).into_font().color(&colour);
                root.draw(&Text::new(label, (x + cw / 2 - 16, y + ch / 2 - 9), font)).map_err(plot_error)?;
            }
            let end = left + nc as i32 * cw + 10;
            root.draw(&Text::new(format!("n = {total}"), (end, y + ch / 2 - 8), ("sans-serif", 15).into_font()))
                .map_err(plot_error)?;
        }
        Ok(())
    })
}

/// Reads a PNG's width and height (for checks).
pub fn png_size(path: &Path) -> Result<(u32, u32)> {
    let decoder = png::Decoder::new(std::fs::File::open(path)?);
    let reader = decoder.read_info()?;
    let info = reader.info();
    Ok((info.width, info.height))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// How many pixels of `path` (RGB or RGBA) have exactly the colour `c`.
    fn pixels_of(path: &Path, c: RGBColor) -> usize {
        let mut reader = png::Decoder::new(std::fs::File::open(path).unwrap()).read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size()];
        let frame = reader.next_frame(&mut buf).unwrap();
        let width = frame.color_type.samples();
        buf[..frame.buffer_size()].chunks(width).filter(|p| p[0] == c.0 && p[1] == c.1 && p[2] == c.2).count()
    }

    #[test]
    fn a_reference_is_drawn_across_the_curves_in_its_series_colour() {
        let dir = std::env::temp_dir().join(format!("cos-grf-plot-ref-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let series = [Series { label: "mappo (n=1)".into(), points: vec![(0.0, 0.1, 0.0, 0.2), (1e6, 0.3, 0.2, 0.4)] }];
        // Its colour is another series' (1) than the one drawn (0), so only the line has it.
        let reference = Reference { label: "anchor: 0.82".into(), value: 0.82, series: 1 };
        let (plain, marked) = (dir.join("plain.png"), dir.join("marked.png"));
        curves(&plain, "t", (STEPS, "win rate"), &series, &[], Some((0.0, 1.0))).unwrap();
        curves(&marked, "t", (STEPS, "win rate"), &series, &[reference], Some((0.0, 1.0))).unwrap();
        assert_eq!(pixels_of(&plain, colour(1)), 0);
        assert!(pixels_of(&marked, colour(1)) > 500, "{} pixels", pixels_of(&marked, colour(1)));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn step_counts_read_in_k_and_m() {
        assert_eq!(steps_label(950.0), "950");
        assert_eq!(steps_label(250_000.0), "250k");
        assert_eq!(steps_label(1_500_000.0), "1.5M");
        assert_eq!(steps_label(2_502_400.0), "2.5M");
        assert_eq!(steps_label(100.0), "100");
    }

    #[test]
    fn ticks_at_sums_of_floats_print_rounded() {
        assert_eq!(tick_label(0.1 + 0.2), "0.3");
        assert_eq!(tick_label(0.7999999999999999), "0.8");
        assert_eq!(tick_label(0.0005), "0.0005");
        assert_eq!(tick_label(1.0), "1");
        assert_eq!(tick_label(-0.0000001), "0");
        assert_eq!(tick_label(20.0), "20");
    }
}
