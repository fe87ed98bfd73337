//! The run directory: one folder per training run, named scenario-experiment-seed-time, holding
//! the resolved config, CSV metrics, evaluation reports, checkpoints and the exported actor.

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use crl_rollout_worker::EpisodeSummary;
use crl_shared::evaluation::Summary;

use crate::ddpg::UpdateStats;
use crate::tensorboard::EventWriter;
use crate::trainer::{Progress, TrainObserver};

/// `YYYYmmdd-HHMMSS` in UTC for a Unix time.
pub fn utc_stamp(unix_s: u64) -> String {
    let (days, rem) = (unix_s / 86_400, unix_s % 86_400);
    // Civil-from-days (Howard Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (m <= 2) as i64;
    format!("{y:04}{m:02}{d:02}-{:02}{:02}{:02}", rem / 3600, rem % 3600 / 60, rem % 60)
}

/// Writes a run's metrics as CSV files (episodes, updates, evaluations) and as TensorBoard
/// scalars (`charts/`, `losses/`, `eval/`, stepped by env steps).
pub struct RunDir {
    path: PathBuf,
    tb: EventWriter,
    episodes: BufWriter<File>,
    updates: BufWriter<File>,
    evals: BufWriter<File>,
    last_update: Option<(f64, u64, u64)>,
}

fn csv(path: &Path, header: &str, append: bool) -> Result<BufWriter<File>> {
    let exists = path.exists();
    let f = fs::OpenOptions::new()
        .create(true)
        .append(append)
        .write(true)
        .truncate(!append)
        .open(path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    let mut w = BufWriter::new(f);
    if !(append && exists) {
        writeln!(w, "{header}")?;
    }
    Ok(w)
}

impl RunDir {
    /// Creates (or, with `resume`, reopens for appending) the run directory at `path`.
    pub fn open(path: &Path, resume: bool) -> Result<Self> {
        fs::create_dir_all(path).with_context(|| format!("cannot create run directory {}", path.display()))?;
        Ok(Self {
            path: path.to_path_buf(),
            tb: EventWriter::create(path).with_context(|| format!("cannot create a TensorBoard event file in {}", path.display()))?,
            episodes: csv(&path.join("episodes.csv"), "episode,env_steps,updates,wall_s,return,length,status", resume)?,
            updates: csv(&path.join("updates.csv"), "updates,env_steps,wall_s,critic_loss,actor_loss,q_mean,updates_per_s,env_steps_per_s", resume)?,
            evals: csv(
                &path.join("evals.csv"),
                "env_steps,updates,wall_s,episodes,success,success_low,success_high,collision,timeout,effectiveness,final_error,mean_return",
                resume,
            )?,
            last_update: None,
        })
    }

    /// The folder.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Flushes the CSV files.
    pub fn flush(&mut self) -> Result<()> {
        self.episodes.flush()?;
        self.updates.flush()?;
        self.evals.flush()?;
        self.tb.flush()?;
        Ok(())
    }
}

impl TrainObserver for RunDir {
    fn flush(&mut self) -> anyhow::Result<()> {
        RunDir::flush(self)
    }

    fn episode(&mut self, t: &Progress, e: &EpisodeSummary) {
        let status = serde_json::to_string(&e.status).unwrap_or_default();
        let _ = writeln!(
            self.episodes,
            "{},{},{},{:.3},{:.4},{},{}",
            t.episodes,
            t.env_steps,
            t.updates,
            t.wall_s,
            e.episode_return,
            e.length,
            status.trim_matches('"')
        );
    }

    fn update(&mut self, t: &Progress, s: &UpdateStats) {
        let (ups, sps) = match self.last_update {
            Some((w, u, e)) if t.wall_s > w => ((t.updates - u) as f64 / (t.wall_s - w), (t.env_steps - e) as f64 / (t.wall_s - w)),
            _ => (0.0, 0.0),
        };
        self.last_update = Some((t.wall_s, t.updates, t.env_steps));
        let _ = writeln!(
            self.updates,
            "{},{},{:.3},{:.6},{:.6},{:.6},{:.1},{:.1}",
            t.updates, t.env_steps, t.wall_s, s.critic_loss, s.actor_loss, s.q_mean, ups, sps
        );
    }

    fn evaluation(&mut self, t: &Progress, s: &Summary) {
        let _ = writeln!(
            self.evals,
            "{},{},{:.3},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.1},{:.5},{:.3}",
            t.env_steps,
            t.updates,
            t.wall_s,
            s.episodes,
            s.success.rate,
            s.success.low,
            s.success.high,
            s.collision.rate,
            s.timeout.rate,
            s.effectiveness_score,
            s.mean_final_error,
            s.mean_return
        );
        let _ = self.tb.scalars(
            t.env_steps,
            &[
                ("eval/success", s.success.rate),
                ("eval/collision", s.collision.rate),
                ("eval/timeout", s.timeout.rate),
                ("eval/effectiveness", s.effectiveness_score),
                ("eval/final_error", s.mean_final_error),
            ],
        );
        let _ = self.flush();
    }
}

/// The columns `names` of a CSV file with a header (one the run directory wrote), as numbers.
pub fn read_columns(path: &Path, names: &[&str]) -> Result<Vec<Vec<f64>>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().ok_or_else(|| anyhow!("{} is empty", path.display()))?.split(',').collect();
    let cols: Vec<usize> = names
        .iter()
        .map(|n| header.iter().position(|h| h == n).ok_or_else(|| anyhow!("{} has no `{n}` column", path.display())))
        .collect::<Result<_>>()?;
    let mut out = vec![Vec::new(); names.len()];
    for (i, line) in lines.enumerate() {
        let cells: Vec<&str> = line.split(',').collect();
        for (k, &c) in cols.iter().enumerate() {
            let v = cells.get(c).and_then(|v| v.parse::<f64>().ok());
            out[k].push(v.ok_or_else(|| anyhow!("{} line {}: no number in column `{}`", path.display(), i + 2, names[k]))?);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_stamps_are_calendar_correct() {
        assert_eq!(utc_stamp(0), "19700101-000000");
        assert_eq!(utc_stamp(951_782_400), "20000229-000000");
        assert_eq!(utc_stamp(1_798_757_999), "20261231-225959");
    }
}
