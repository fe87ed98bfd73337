//! The paper's figures from a run, as PNG: trajectories with backbones and obstacles (Fig. 4),
//! episode and averaged return with a log-scaled twin (Fig. 5), x / y / total error over 10 test
//! episodes (Fig. 6), tip position and curvatures over one episode (Fig. 7).
//!
//! Text needs a TrueType font; the DejaVu Sans file of Debian's `fonts-dejavu-core` is looked
//! up in the usual places (or `CRL_FONT`), and without one the figures are not drawn and the
//! error says what to install.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use crl_shared::evaluation::Trace;
use crl_shared::kinematics::backbone;
use crl_shared::EnvConfig;
use plotters::prelude::*;

const FONT_PATHS: [&str; 3] =
    ["/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf", "/usr/share/fonts/dejavu/DejaVuSans.ttf", "/usr/local/share/fonts/DejaVuSans.ttf"];

/// Registers a font for plotters' `sans-serif` family, once per process.
fn ensure_font() -> Result<()> {
    static DONE: std::sync::OnceLock<std::result::Result<(), String>> = std::sync::OnceLock::new();
    DONE.get_or_init(|| {
        let candidates: Vec<PathBuf> = std::env::var_os("CRL_FONT").map(PathBuf::from).into_iter().chain(FONT_PATHS.iter().map(PathBuf::from)).collect();
        let path = candidates.iter().find(|p| p.exists()).ok_or_else(|| {
            format!("no TrueType font for figures: install Debian's fonts-dejavu-core or set CRL_FONT to a .ttf file (looked in {FONT_PATHS:?})")
        })?;
        let bytes = std::fs::read(path).map_err(|e| format!("cannot read font {}: {e}", path.display()))?;
        // plotters keeps the font for the life of the process.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).map_err(|_| format!("{} is not a usable TrueType font", path.display()))
    })
    .clone()
    .map_err(|e| anyhow!(e))
}

fn draw_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing failed: {e:?}")
}

/// Fig. 4: tip path, backbones at a few instants, obstacles, start and goal, one panel per trace.
pub fn trajectories(path: &Path, title: &str, traces: &[Trace], cfg: &EnvConfig) -> Result<()> {
    ensure_font()?;
    if traces.is_empty() {
        bail!("no episodes to draw");
    }
    let root = BitMapBackend::new(path, (560 * traces.len() as u32, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(draw_err)?;
    let panels = root.split_evenly((1, traces.len()));
    for (panel, t) in panels.iter().zip(traces) {
        let status = format!("{:?}, {} steps", t.record.status, t.record.steps);
        let mut chart = ChartBuilder::on(panel)
            .caption(format!("seed {} ({status})", t.episode.seed), ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(-0.32..0.32, -0.05..0.34)
            .map_err(draw_err)?;
        chart.configure_mesh().x_desc("x (m)").y_desc("y (m)").draw().map_err(draw_err)?;
        let n = t.q.len();
        for (k, q) in t.q.iter().enumerate().step_by((n / 6).max(1)) {
            let shade = 0.25 + 0.6 * (k as f64 / n as f64);
            let colour = RGBColor((200.0 * (1.0 - shade)) as u8, (200.0 * (1.0 - shade)) as u8, 255);
            let pts: Vec<(f64, f64)> = backbone(q, &cfg.robot.section_lengths, 10).into_iter().map(|p| (p[0], p[1])).collect();
            chart.draw_series(LineSeries::new(pts, colour.stroke_width(2))).map_err(draw_err)?;
        }
        let last = backbone(&t.q[n - 1], &cfg.robot.section_lengths, 10);
        chart.draw_series(LineSeries::new(last.into_iter().map(|p| (p[0], p[1])), BLUE.stroke_width(3))).map_err(draw_err)?;
        chart.draw_series(LineSeries::new(t.tips.iter().map(|p| (p[0], p[1])), BLACK.stroke_width(1))).map_err(draw_err)?;
        for o in &t.episode.obstacles {
            // Radius in pixels from the chart's x scale.
            let (x0, _) = chart.backend_coord(&(o[0], o[1]));
            let (x1, _) = chart.backend_coord(&(o[0] + cfg.r_obs, o[1]));
            chart.draw_series(std::iter::once(Circle::new((o[0], o[1]), (x1 - x0).max(1), RED.mix(0.5).filled()))).map_err(draw_err)?;
        }
        let s = t.episode.start;
        let g = t.episode.goal;
        chart.draw_series(std::iter::once(TriangleMarker::new((s[0], s[1]), 7, GREEN.filled()))).map_err(draw_err)?;
        chart.draw_series(std::iter::once(Cross::new((g[0], g[1]), 8, MAGENTA.stroke_width(3)))).map_err(draw_err)?;
    }
    root.present().map_err(draw_err)?;
    Ok(())
}

/// `sign(x) log10(1 + |x|)`: a log scale that keeps the sign of negative returns.
fn symlog(x: f64) -> f64 {
    x.signum() * (1.0 + x.abs()).log10()
}

/// Fig. 5: episode return and its 100-episode moving average, linear and log-scaled.
pub fn returns(path: &Path, title: &str, episode_returns: &[f64]) -> Result<()> {
    ensure_font()?;
    if episode_returns.is_empty() {
        bail!("no training episodes to draw");
    }
    let avg: Vec<f64> = (0..episode_returns.len())
        .map(|i| {
            let lo = i.saturating_sub(99);
            episode_returns[lo..=i].iter().sum::<f64>() / (i - lo + 1) as f64
        })
        .collect();
    let root = BitMapBackend::new(path, (1100, 450)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(draw_err)?;
    let halves = root.split_evenly((1, 2));
    for (k, area) in halves.iter().enumerate() {
        let f = |v: f64| if k == 0 { v } else { symlog(v) };
        let ys: Vec<f64> = episode_returns.iter().map(|v| f(*v)).collect();
        let (lo, hi) = ys.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
        let pad = ((hi - lo) * 0.05).max(1e-3);
        let mut chart = ChartBuilder::on(area)
            .caption(if k == 0 { "episode return" } else { "sign(r) log10(1 + |r|)" }, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(55)
            .build_cartesian_2d(0..episode_returns.len(), (lo - pad)..(hi + pad))
            .map_err(draw_err)?;
        chart.configure_mesh().x_desc("episode").draw().map_err(draw_err)?;
        chart.draw_series(LineSeries::new(ys.iter().enumerate().map(|(i, v)| (i, *v)), RGBColor(150, 170, 220))).map_err(draw_err)?;
        chart
            .draw_series(LineSeries::new(avg.iter().enumerate().map(|(i, v)| (i, f(*v))), RED.stroke_width(2)))
            .map_err(draw_err)?
            .label("100-episode average")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
        chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(draw_err)?;
    }
    root.present().map_err(draw_err)?;
    Ok(())
}

/// Fig. 6: final x, y and total tip error of each of (up to) 10 test episodes.
pub fn errors(path: &Path, title: &str, traces: &[Trace]) -> Result<()> {
    ensure_font()?;
    let rows: Vec<(f64, f64, f64)> = traces
        .iter()
        .take(10)
        .map(|t| {
            let tip = t.tips[t.tips.len() - 1];
            let (ex, ey) = (t.episode.goal[0] - tip[0], t.episode.goal[1] - tip[1]);
            (ex, ey, ex.hypot(ey))
        })
        .collect();
    if rows.is_empty() {
        bail!("no test episodes to draw");
    }
    let hi = rows.iter().fold(0.0f64, |m, r| m.max(r.0.abs()).max(r.1.abs()).max(r.2)) * 1.1 + 1e-4;
    let root = BitMapBackend::new(path, (800, 450)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(0.5..(rows.len() as f64 + 0.5), -hi..hi)
        .map_err(draw_err)?;
    chart.configure_mesh().x_desc("test episode").y_desc("final error (m)").draw().map_err(draw_err)?;
    for (k, (name, colour)) in [("x error", BLUE), ("y error", GREEN), ("total error", RED)].into_iter().enumerate() {
        let pts: Vec<(f64, f64)> = rows.iter().enumerate().map(|(i, r)| (i as f64 + 1.0, [r.0, r.1, r.2][k])).collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2)))
            .map_err(draw_err)?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
        chart.draw_series(pts.into_iter().map(|p| Circle::new(p, 4, colour.filled()))).map_err(draw_err)?;
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(draw_err)?;
    root.present().map_err(draw_err)?;
    Ok(())
}

/// Fig. 7: tip x, y and the three curvatures over one episode.
pub fn episode_states(path: &Path, title: &str, t: &Trace) -> Result<()> {
    ensure_font()?;
    let root = BitMapBackend::new(path, (1100, 450)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(draw_err)?;
    let halves = root.split_evenly((1, 2));
    let n = t.q.len();
    let series = [
        (
            vec![("x", t.tips.iter().map(|p| p[0]).collect::<Vec<_>>(), BLUE), ("y", t.tips.iter().map(|p| p[1]).collect(), GREEN)],
            "tip position (m)",
        ),
        (
            vec![
                ("k1", t.q.iter().map(|q| q[0]).collect::<Vec<_>>(), BLUE),
                ("k2", t.q.iter().map(|q| q[1]).collect(), GREEN),
                ("k3", t.q.iter().map(|q| q[2]).collect(), RED),
            ],
            "curvature (1/m)",
        ),
    ];
    for (area, (lines, label)) in halves.iter().zip(series) {
        let (lo, hi) = lines.iter().flat_map(|l| l.1.iter()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
        let pad = ((hi - lo) * 0.05).max(1e-3);
        let mut chart = ChartBuilder::on(area)
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(55)
            .build_cartesian_2d(0..n, (lo - pad)..(hi + pad))
            .map_err(draw_err)?;
        chart.configure_mesh().x_desc("step").y_desc(label).draw().map_err(draw_err)?;
        for (name, ys, colour) in lines {
            chart
                .draw_series(LineSeries::new(ys.into_iter().enumerate(), colour.stroke_width(2)))
                .map_err(draw_err)?
                .label(name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(draw_err)?;
    }
    root.present().map_err(draw_err)?;
    Ok(())
}

/// One line of a [`time_to_success`] panel: its label and `(wall seconds, success rate)` points.
pub type SuccessCurve = (String, Vec<(f64, f64)>);

/// Evaluation success against training wall time, one panel per scenario (issue 4's
/// time-to-success curves), each line one run.
pub fn time_to_success(path: &Path, panels: &[(String, Vec<SuccessCurve>)]) -> Result<()> {
    ensure_font()?;
    if panels.is_empty() {
        bail!("no runs to draw");
    }
    let root = BitMapBackend::new(path, (480 * panels.len() as u32, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let root = root.titled("evaluation success vs training wall time", ("sans-serif", 22)).map_err(draw_err)?;
    let palette = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(255, 127, 14),
        RGBColor(23, 190, 207),
    ];
    for (area, (scenario, curves)) in root.split_evenly((1, panels.len())).iter().zip(panels) {
        let t_max = curves.iter().flat_map(|(_, pts)| pts.iter().map(|p| p.0)).fold(1.0f64, f64::max);
        let mut chart = ChartBuilder::on(area)
            .caption(scenario, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(0.0..t_max * 1.05, 0.0..100.0)
            .map_err(draw_err)?;
        chart.configure_mesh().x_desc("wall time (s)").y_desc("success (%)").draw().map_err(draw_err)?;
        for (k, (label, pts)) in curves.iter().enumerate() {
            let colour = palette[k % palette.len()];
            chart
                .draw_series(LineSeries::new(pts.iter().map(|(t, s)| (*t, 100.0 * s)), colour.stroke_width(2)))
                .map_err(draw_err)?
                .label(label.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(draw_err)?;
    }
    root.present().map_err(draw_err)?;
    Ok(())
}

/// Reads the `return` column of a run's `episodes.csv`.
pub fn read_episode_returns(run: &Path) -> Result<Vec<f64>> {
    let mut cols = crate::run_dir::read_columns(&run.join("episodes.csv"), &["return"])?;
    Ok(cols.pop().unwrap_or_default())
}

/// Draws Figures 4-7 for a run directory: its training returns and 10 traced evaluation
/// episodes of `actor` on seeds `first_seed..`. Returns the files written (under `figures/`).
pub fn write_run_figures(
    run: &Path,
    actor: &crl_shared::export::ExportedActor,
    scenario: &crl_shared::Scenario,
    first_seed: u64,
) -> Result<Vec<PathBuf>> {
    let dir = run.join("figures");
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut policy = crl_shared::inference::ActorPolicy::from_weights(&actor.weights).map_err(|e| anyhow!(e))?;
    let mut traces = Vec::new();
    for seed in crl_shared::seeds::evaluation_seeds(first_seed, 10).map_err(|e| anyhow!(e))? {
        let mut env = crl_shared::Env::new(actor.env.clone(), scenario.clone(), seed)?;
        traces.push(crl_shared::evaluation::trace_episode(&mut env, &mut policy)?);
    }
    let name = &scenario.name;
    let files =
        [dir.join("fig4_trajectories.png"), dir.join("fig5_returns.png"), dir.join("fig6_errors.png"), dir.join("fig7_episode.png")];
    // Fig. 4 shows successful episodes first, as the paper does, then whatever else there is.
    let mut shown: Vec<Trace> = traces.iter().filter(|t| t.record.status == crl_shared::Status::Success).take(3).cloned().collect();
    shown.extend(traces.iter().filter(|t| t.record.status != crl_shared::Status::Success).take(3 - shown.len()).cloned());
    trajectories(&files[0], &format!("{name}: evaluation episodes"), &shown, &actor.env)?;
    returns(&files[1], &format!("{name}: training return"), &read_episode_returns(run)?)?;
    errors(&files[2], &format!("{name}: final error over 10 test episodes"), &traces)?;
    episode_states(&files[3], &format!("{name}: one test episode (seed {})", shown[0].episode.seed), &shown[0])?;
    Ok(files.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn symlog_keeps_sign_and_order() {
        assert_eq!(symlog(0.0), 0.0);
        assert!(symlog(-99.0) < symlog(-9.0) && symlog(-9.0) < 0.0 && symlog(9.0) > 0.0);
        assert!((symlog(99.0) - 2.0).abs() < 1e-12);
    }
}
