//! PNG plots: the equivalents of the paper's figures 5–11, and a generic line chart that
//! every figure (and the tuning history) is drawn with.

use std::path::{Path, PathBuf};

use anyhow::anyhow;
use plotters::prelude::*;
use rehab_common::config::{ControllerKind, SessionConfig};
use rehab_common::exercise::Exercise;
use rehab_common::outcomes::OutcomeSummary;
use rehab_common::robot::RobotModel;
use rehab_common::samples::{v, TickRecord};

/// One line of a panel: its name in the legend, its colour, its (x, y) points.
pub struct Series {
    /// Its name in the legend.
    pub name: String,
    /// Its colour.
    pub color: RGBColor,
    /// Its points, (x, y).
    pub points: Vec<(f64, f64)>,
}

/// One panel of a figure: its title, its axes' labels, its lines.
pub struct Panel {
    /// The panel's title.
    pub title: String,
    /// The x axis's label, with its unit.
    pub x_label: String,
    /// The y axis's label, with its unit.
    pub y_label: String,
    /// Its lines.
    pub series: Vec<Series>,
}

/// The reference's colour (θ_r, p(θ_r)): black.
pub const REFERENCE: RGBColor = RGBColor(0, 0, 0);
/// HIPC's colour (its registry entry's), also the plots' second colour.
pub const HIPC: RGBColor = rgb(rehab_common::control::registry::HIPC.color_rgb);
/// HAIPC's colour (its registry entry's), also the plots' first colour.
pub const HAIPC: RGBColor = rgb(rehab_common::control::registry::HAIPC.color_rgb);
/// The true patient torque's colour: green.
pub const TRUTH: RGBColor = RGBColor(44, 160, 44);
/// A third run's colour: orange.
pub const EXTRA: RGBColor = RGBColor(255, 127, 14);

const fn rgb([r, g, b]: [u8; 3]) -> RGBColor {
    RGBColor(r, g, b)
}

/// Each controller's colour in every figure (its registry entry's).
pub fn controller_color(kind: ControllerKind) -> RGBColor {
    rgb(kind.entry().color_rgb)
}

/// `robot_share_per_movement.png`: the robot's share of the positive work in each movement,
/// one line per controller (none when no movement completed).
pub fn robot_share_per_movement(
    dir: &Path,
    runs: &[(ControllerKind, &OutcomeSummary)],
) -> anyhow::Result<Option<PathBuf>> {
    if runs.iter().all(|(_, o)| o.movements.is_empty()) {
        return Ok(None);
    }
    let panel = Panel {
        title: "The robot's share of the positive work, per movement".into(),
        x_label: "movement".into(),
        y_label: "robot's share [%]".into(),
        series: runs
            .iter()
            .map(|(kind, o)| Series {
                name: kind.name().into(),
                color: controller_color(*kind),
                points: o
                    .movements
                    .iter()
                    .map(|m| (f64::from(m.index + 1), 100.0 * m.robot_work_share))
                    .collect(),
            })
            .collect(),
    };
    let path = dir.join("robot_share_per_movement.png");
    draw(&path, &[panel])?;
    Ok(Some(path))
}

fn bounds(panel: &Panel) -> (f64, f64, f64, f64) {
    let pts = panel
        .series
        .iter()
        .flat_map(|s| s.points.iter())
        .filter(|(x, y)| x.is_finite() && y.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !x0.is_finite() {
        return (0.0, 1.0, -1.0, 1.0);
    }
    let pad = |lo: f64, hi: f64| {
        let span = (hi - lo).abs().max(1e-9);
        (lo - 0.05 * span, hi + 0.05 * span)
    };
    let (x0, x1) = if x1 > x0 { (x0, x1) } else { pad(x0, x1) };
    let (y0, y1) = pad(y0, y1);
    (x0, x1, y0, y1)
}

/// The plots' one typeface, embedded (DejaVu Sans, `fonts/DejaVuSans-LICENSE.txt`): drawn by
/// plotters' pure-Rust rasteriser, so no system font library is built or looked up.
static DEJAVU_SANS: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");

/// Registers the embedded typeface as plotters' "sans-serif", once per process.
fn fonts() -> anyhow::Result<()> {
    static REGISTERED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, DEJAVU_SANS).is_ok()
    });
    ok.then_some(())
        .ok_or_else(|| anyhow!("the embedded plot font (DejaVu Sans) could not be read"))
}

/// Draws panels stacked vertically into one PNG.
pub fn draw(path: &Path, panels: &[Panel]) -> anyhow::Result<()> {
    let height = 360 * panels.len() as u32;
    let root = BitMapBackend::new(path, (1100, height)).into_drawing_area();
    draw_on(&root, panels)?;
    root.present()
        .map_err(|e| anyhow!("cannot write {}: {e}", path.display()))?;
    Ok(())
}

/// The same panels as an SVG document (for a self-contained HTML page).
pub fn draw_svg(panels: &[Panel], width: u32, panel_height: u32) -> anyhow::Result<String> {
    let mut svg = String::new();
    {
        let size = (width, panel_height * panels.len() as u32);
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        draw_on(&root, panels)?;
        root.present().map_err(|e| anyhow!("{e}"))?;
    }
    Ok(svg)
}

fn draw_on<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    panels: &[Panel],
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    fonts()?;
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let areas = root.split_evenly((panels.len(), 1));
    for (area, panel) in areas.iter().zip(panels) {
        let (x0, x1, y0, y1) = bounds(panel);
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| anyhow!("{e}"))?;
        chart
            .configure_mesh()
            .x_desc(panel.x_label.as_str())
            .y_desc(panel.y_label.as_str())
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
        for s in &panel.series {
            let color = s.color;
            chart
                .draw_series(LineSeries::new(
                    s.points.iter().copied(),
                    color.stroke_width(2),
                ))
                .map_err(|e| anyhow!("{e}"))?
                .label(s.name.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
    }
    Ok(())
}

/// A run to plot: its name, colour and records.
pub struct Run<'a> {
    /// Its name in the legend.
    pub name: &'a str,
    /// Its colour.
    pub color: RGBColor,
    /// Its ticks, in order.
    pub records: &'a [TickRecord],
}

const DECIMATE: usize = 10;

fn series(run: &Run, label: &str, dt: f64, f: impl Fn(&TickRecord) -> f64) -> Series {
    Series {
        name: format!("{label} {}", run.name),
        color: run.color,
        points: run
            .records
            .iter()
            .step_by(DECIMATE)
            .map(|r| (r.joint_state.tick as f64 * dt, f(r)))
            .collect(),
    }
}

/// Writes fig05…fig11 for the given runs into `dir`; returns the files written.
pub fn paper_figures(
    dir: &Path,
    cfg: &SessionConfig,
    runs: &[Run],
) -> anyhow::Result<Vec<PathBuf>> {
    let dt = cfg.control_period_s;
    let each_run = |label: &'static str, f: fn(&TickRecord, usize) -> f64| {
        move |j: usize| -> Vec<Series> {
            runs.iter()
                .map(|run| series(run, label, dt, |r| f(r, j)))
                .collect()
        }
    };
    let mut figures: Vec<(&str, Vec<Panel>)> = vec![
        (
            "fig05_joint_angles.png",
            joint_panels("Joint angle: θ_r, θ_d, θ", "rad", |j| {
                joint_angle_series(runs, dt, j)
            }),
        ),
        (
            "fig06_endpoint_path.png",
            vec![endpoint_path_panel(cfg, runs)],
        ),
        (
            "fig07_control_torque.png",
            joint_panels(
                "Control torque τ",
                "N·m",
                each_run("τ", |r, j| r.command.tau[j]),
            ),
        ),
        (
            "fig08_contact_torque.png",
            joint_panels("Estimated against true contact torque", "N·m", |j| {
                contact_torque_series(runs, dt, j)
            }),
        ),
        (
            "fig09_estimation_error.png",
            joint_panels(
                "Contact-torque estimation error τ_h − τ̂_h",
                "N·m",
                each_run("τ_h − τ̂_h", |r, j| {
                    r.joint_state.tau_h_true[j] - r.estimate.tau_h_hat[j]
                }),
            ),
        ),
    ];
    if let Some(run) = runs.iter().find(|r| r.name == "HAIPC") {
        figures.push(("fig10_adaptive_gains.png", adaptive_gain_panels(run, dt)));
    }
    figures.push((
        "fig11_impedance_torque.png",
        joint_panels(
            "Impedance torque τ_i",
            "N·m",
            each_run("τ_i", |r, j| r.command.tau_i[j]),
        ),
    ));
    figures
        .into_iter()
        .map(|(name, panels)| {
            let path = dir.join(name);
            draw(&path, &panels)?;
            Ok(path)
        })
        .collect()
}

/// One panel per joint, against time.
fn joint_panels(title: &str, unit: &str, make: impl Fn(usize) -> Vec<Series>) -> Vec<Panel> {
    (0..2)
        .map(|j| Panel {
            title: format!("{title} — joint {}", j + 1),
            x_label: "t [s]".into(),
            y_label: unit.into(),
            series: make(j),
        })
        .collect()
}

/// Fig. 5: the exercise's θ_r, then each run's θ_d (paler) and θ.
fn joint_angle_series(runs: &[Run], dt: f64, j: usize) -> Vec<Series> {
    let mut s = vec![Series {
        name: "θ_r (exercise)".into(),
        color: REFERENCE,
        points: runs[0]
            .records
            .iter()
            .step_by(DECIMATE)
            .map(|r| (r.joint_state.tick as f64 * dt, r.command.theta_r[j]))
            .collect(),
    }];
    for run in runs {
        let mut d = series(run, "θ_d", dt, |r| r.command.theta_d[j]);
        let (r, g, b) = d.color.rgb();
        d.color = RGBColor(r / 2 + 127, g / 2 + 127, b / 2 + 127);
        s.push(d);
        s.push(series(run, "θ", dt, |r| r.joint_state.theta[j]));
    }
    s
}

/// Fig. 6: each run's end point against the exercise ellipse.
fn endpoint_path_panel(cfg: &SessionConfig, runs: &[Run]) -> Panel {
    let model = RobotModel::new(&cfg.robot);
    let exercise = Exercise::new(&cfg.exercise, &model);
    let ellipse: Vec<(f64, f64)> = (0..=400)
        .map(|i| {
            let p = exercise.point(cfg.exercise.period_s * i as f64 / 400.0);
            (p[0], p[1])
        })
        .collect();
    let mut path_series = vec![Series {
        name: "exercise ellipse".into(),
        color: REFERENCE,
        points: ellipse,
    }];
    for run in runs {
        path_series.push(Series {
            name: format!("end point {}", run.name),
            color: run.color,
            points: run
                .records
                .iter()
                .step_by(DECIMATE)
                .map(|r| {
                    let p = model.forward(&v(r.joint_state.theta));
                    (p[0], p[1])
                })
                .collect(),
        });
    }
    Panel {
        title: "End-point path against the exercise".into(),
        x_label: "x [m]".into(),
        y_label: "y [m]".into(),
        series: path_series,
    }
}

/// Fig. 8: each run's τ̂_h, then its true τ_h.
fn contact_torque_series(runs: &[Run], dt: f64, j: usize) -> Vec<Series> {
    let mut s: Vec<Series> = runs
        .iter()
        .map(|run| series(run, "τ̂_h", dt, |r| r.estimate.tau_h_hat[j]))
        .collect();
    for run in runs {
        let mut t = series(run, "τ_h (true)", dt, |r| r.joint_state.tau_h_true[j]);
        t.color = if run.color == runs[0].color {
            TRUTH
        } else {
            EXTRA
        };
        s.push(t);
    }
    s
}

/// Fig. 10: HAIPC's D̂ and K̂, both joints per panel.
fn adaptive_gain_panels(run: &Run, dt: f64) -> Vec<Panel> {
    let gain_panel = |title: &str, unit: &str, f: &dyn Fn(&TickRecord, usize) -> f64| Panel {
        title: title.into(),
        x_label: "t [s]".into(),
        y_label: unit.into(),
        series: (0..2)
            .map(|j| Series {
                name: format!("joint {}", j + 1),
                color: if j == 0 { HAIPC } else { EXTRA },
                points: run
                    .records
                    .iter()
                    .step_by(DECIMATE)
                    .map(|r| (r.joint_state.tick as f64 * dt, f(r, j)))
                    .collect(),
            })
            .collect(),
    };
    vec![
        gain_panel("HAIPC estimated damping D̂", "N·m·s/rad", &|r, j| {
            r.command.d_hat[j]
        }),
        gain_panel("HAIPC estimated stiffness K̂", "N·m/rad", &|r, j| {
            r.command.k_hat[j]
        }),
    ]
}

/// A grid of values to draw as a heat map: cell (i, j) is x label i, y label j.
pub struct HeatMap {
    /// The map's title.
    pub title: String,
    /// The x axis's label.
    pub x_label: String,
    /// The y axis's label.
    pub y_label: String,
    /// The x axis's values, one per column.
    pub x_ticks: Vec<String>,
    /// The y axis's values, one per row.
    pub y_ticks: Vec<String>,
    /// `z[j][i]`; `None` marks a cell where the run went wrong (drawn black with a cross).
    pub z: Vec<Vec<Option<f64>>>,
    /// Cells to mark, with their labels (e.g. the paper's cases).
    pub marks: Vec<(usize, usize, String)>,
}

/// A diverging colour for `v` against the largest magnitude `m`: red for positive, blue for
/// negative, white at zero.
fn diverging(v: f64, m: f64) -> RGBColor {
    let u = (v / m.max(1e-12)).clamp(-1.0, 1.0);
    let fade = |c: u8, w: f64| (255.0 - (255.0 - c as f64) * w) as u8;
    if u >= 0.0 {
        RGBColor(fade(214, u), fade(39, u), fade(40, u))
    } else {
        RGBColor(fade(31, -u), fade(119, -u), fade(180, -u))
    }
}

/// Draws a heat map, with each cell's value written in it.
pub fn draw_heat_map(path: &Path, h: &HeatMap) -> anyhow::Result<()> {
    fonts()?;
    let (nx, ny) = (h.x_ticks.len(), h.y_ticks.len());
    let root = BitMapBackend::new(path, (1100, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(&h.title, ("sans-serif", 20))
        .margin(16)
        .x_label_area_size(50)
        .y_label_area_size(90)
        .build_cartesian_2d(0f64..nx as f64, 0f64..ny as f64)
        .map_err(|e| anyhow!("{e}"))?;
    let tick = |ticks: &[String], v: f64| {
        let i = v.floor() as usize;
        match ticks.get(i) {
            Some(t) if (v - i as f64 - 0.5).abs() < 0.26 => t.clone(),
            _ => String::new(),
        }
    };
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(h.x_label.as_str())
        .y_desc(h.y_label.as_str())
        .x_labels(2 * nx + 1)
        .y_labels(2 * ny + 1)
        .x_label_formatter(&|v| tick(&h.x_ticks, *v))
        .y_label_formatter(&|v| tick(&h.y_ticks, *v))
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    let m =
        h.z.iter()
            .flatten()
            .flatten()
            .fold(0.0f64, |m, v| m.max(v.abs()));
    for (j, row) in h.z.iter().enumerate() {
        for (i, cell) in row.iter().enumerate() {
            let (x, y) = (i as f64, j as f64);
            let color = cell.map_or(BLACK, |v| diverging(v, m));
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x, y), (x + 1.0, y + 1.0)],
                    color.filled(),
                )))
                .map_err(|e| anyhow!("{e}"))?;
            let text = cell.map_or("×".to_string(), |v| format!("{v:.0}"));
            let style =
                ("sans-serif", 14)
                    .into_font()
                    .color(if cell.is_some() { &BLACK } else { &WHITE });
            chart
                .draw_series(std::iter::once(Text::new(text, (x + 0.35, y + 0.6), style)))
                .map_err(|e| anyhow!("{e}"))?;
        }
    }
    for (i, j, label) in &h.marks {
        let (x, y) = (*i as f64, *j as f64);
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(x + 0.04, y + 0.04), (x + 0.96, y + 0.96)],
                BLACK.stroke_width(3),
            )))
            .map_err(|e| anyhow!("{e}"))?;
        chart
            .draw_series(std::iter::once(Text::new(
                label.clone(),
                (x + 0.08, y + 0.3),
                ("sans-serif", 13).into_font(),
            )))
            .map_err(|e| anyhow!("{e}"))?;
    }
    root.present()
        .map_err(|e| anyhow!("cannot write {}: {e}", path.display()))?;
    Ok(())
}
