//! The regression of the actor onto labels (DAgger's update and the behaviour-cloning term): its
//! loss, each row's label error, and the loss's slope with respect to the actor's output, which
//! the fused backward pass takes from there.
//!
//! One head: `mean l(mu - a)` over rows and components, `l` squared or absolute.
//!
//! `K` heads (`crl_shared::action_heads`): each row's label teaches the candidate nearest it
//! (smallest summed `l`), the winner; the others get [`LOSER_SHARE`] of that pull between them, so
//! a candidate no label is nearest still moves towards the labels instead of staying where it
//! started (the relaxed winner-takes-all of multiple-choice learning). The scores regress onto
//! +1 for the winner and -1 for the rest, so at acting time the highest score names the
//! candidate the labels there were nearest. The loss reported is the winner's, per component:
//! the number the one-head loss is, so the two compare.

use crl_shared::action_heads::width_for_heads;
use crl_shared::kinematics::SECTIONS;

/// The share of a label's pull that the candidates it is not nearest get, between them. It biases
/// a winner towards the other labels: two candidates for labels of +0.8 and -0.8 at one state
/// settle at +-0.769 (`(0.8 - 0.02 * 0.8) / 1.02`), which
/// `fused::tests::a_multiple_choice_actor_commits_where_one_head_averages_disagreeing_labels` sees.
pub const LOSER_SHARE: f32 = 0.02;

/// What [`label_regression`] reads.
pub(crate) struct Regression<'a> {
    /// The actor's outputs, `rows` rows of its width (after its tanh).
    pub out: &'a [f32],
    /// The labels, `rows` rows of `SECTIONS`.
    pub labels: &'a [f32],
    pub heads: usize,
    /// Absolute instead of squared error.
    pub l1: bool,
}

/// The loss; fills `errors` (each row's Euclidean distance from its label to the action it is
/// compared with: the output, or the winning candidate) and `slope` (`scale * w_i * dloss/dout`,
/// `w_i` from `row_weight`).
pub(crate) fn label_regression(
    r: &Regression<'_>,
    row_weight: impl Fn(usize) -> f32,
    scale: f32,
    errors: &mut Vec<f32>,
    slope: &mut Vec<f32>,
) -> f32 {
    let (a, heads) = (SECTIONS, r.heads.max(1));
    let rows = r.labels.len() / a;
    let width = width_for_heads(heads);
    let count = (rows * a) as f32;
    let err = |m: f32, t: f32| if r.l1 { (m - t).abs() } else { (m - t) * (m - t) };
    let derr = |m: f32, t: f32| if r.l1 { sign(m - t) } else { 2.0 * (m - t) };
    let candidate_error = |c: &[f32], t: &[f32]| c.iter().zip(t).map(|(&m, &t)| err(m, t)).sum::<f32>();
    errors.clear();
    slope.clear();
    slope.resize(rows * width, 0.0);
    let mut loss = 0.0;
    for (i, (row, t)) in r.out.chunks_exact(width).zip(r.labels.chunks_exact(a)).enumerate() {
        let candidate = |k: usize| &row[k * a..(k + 1) * a];
        let winner =
            (1..heads).fold(0, |best, k| if candidate_error(candidate(k), t) < candidate_error(candidate(best), t) { k } else { best });
        let best = candidate(winner);
        loss += candidate_error(best, t);
        errors.push(best.iter().zip(t).map(|(m, t)| (m - t) * (m - t)).sum::<f32>().sqrt());
        let w = scale * row_weight(i);
        let g = &mut slope[i * width..(i + 1) * width];
        for k in 0..heads {
            let share = if k == winner { 1.0 } else { LOSER_SHARE / (heads - 1) as f32 };
            for j in 0..a {
                g[k * a + j] = w * share * derr(row[k * a + j], t[j]) / count;
            }
        }
        if heads > 1 {
            for k in 0..heads {
                let target = if k == winner { 1.0 } else { -1.0 };
                let s = row[heads * a + k];
                g[heads * a + k] = w * 2.0 * (s - target) / (rows * heads) as f32;
            }
        }
    }
    loss / count
}

/// `d|x|/dx`, taken as 0 at 0 (a label met exactly pulls no way).
fn sign(x: f32) -> f32 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The objective the slope is of, written out on its own: winner's error, the losers' share,
    /// and the scores' squared distance from +1 / -1.
    fn objective(out: &[f32], labels: &[f32], heads: usize, l1: bool) -> f64 {
        let (a, rows) = (3, labels.len() / 3);
        let width = heads * (a + 1);
        let mut total = 0.0f64;
        for i in 0..rows {
            let row = &out[i * width..(i + 1) * width];
            let t = &labels[i * a..(i + 1) * a];
            let e: Vec<f64> = (0..heads)
                .map(|k| (0..a).map(|j| row[k * a + j] as f64 - t[j] as f64).map(|d| if l1 { d.abs() } else { d * d }).sum())
                .collect();
            let winner = (0..heads).fold(0, |b, k| if e[k] < e[b] { k } else { b });
            for (k, ek) in e.iter().enumerate() {
                let share = if k == winner { 1.0 } else { LOSER_SHARE as f64 / (heads - 1) as f64 };
                total += share * ek / (rows * a) as f64;
                let target = if k == winner { 1.0 } else { -1.0 };
                total += (row[heads * a + k] as f64 - target).powi(2) / (rows * heads) as f64;
            }
        }
        total
    }

    #[test]
    fn the_slope_is_the_derivative_of_the_multiple_choice_objective() {
        let (heads, rows) = (3, 5);
        let width = heads * 4;
        let out: Vec<f32> = (0..rows * width).map(|i| 0.8 * (i as f32 * 0.731).sin()).collect();
        let labels: Vec<f32> = (0..rows * 3).map(|i| (i as f32 * 1.37).cos()).collect();
        for l1 in [false, true] {
            let (mut errors, mut slope) = (Vec::new(), Vec::new());
            let r = Regression { out: &out, labels: &labels, heads, l1 };
            let loss = label_regression(&r, |_| 1.0, 1.0, &mut errors, &mut slope);
            assert_eq!((errors.len(), slope.len()), (rows, rows * width));
            for p in 0..out.len() {
                // Small enough that no step changes a row's winner or a component's sign.
                let h = 1e-4f32;
                let (mut up, mut down) = (out.clone(), out.clone());
                up[p] += h;
                down[p] -= h;
                let numeric = (objective(&up, &labels, heads, l1) - objective(&down, &labels, heads, l1)) / (2.0 * h as f64);
                assert!((numeric - slope[p] as f64).abs() < 2e-3, "l1 {l1}, output {p}: numeric {numeric}, slope {}", slope[p]);
            }
            // The reported squared loss is the winners' error per component.
            if !l1 {
                let winners = errors.iter().map(|e| e * e).sum::<f32>() / (rows * 3) as f32;
                assert!((loss - winners).abs() < 1e-6, "{loss} vs {winners}");
            }
        }
    }

    #[test]
    fn one_head_is_the_plain_regression() {
        let out = [0.5, -0.25, 0.0, 1.0, 0.0, -1.0];
        let labels = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let (mut errors, mut slope) = (Vec::new(), Vec::new());
        let r = Regression { out: &out, labels: &labels, heads: 1, l1: false };
        let loss = label_regression(&r, |i| [1.0, 2.0][i], 0.5, &mut errors, &mut slope);
        assert!((loss - (0.25 + 0.0625 + 1.0 + 1.0) / 6.0).abs() < 1e-6);
        assert!((errors[0] - 0.3125f32.sqrt()).abs() < 1e-6 && (errors[1] - 2f32.sqrt()).abs() < 1e-6);
        // 2 (mu - a) / 6 values, times the scale 0.5 and the row's weight.
        let diffs = [-0.5, -0.25, 0.0, 1.0, 0.0, -1.0];
        let want: Vec<f32> = diffs.iter().enumerate().map(|(p, d)| 2.0 * d / 6.0 * 0.5 * if p < 3 { 1.0 } else { 2.0 }).collect();
        assert!(slope.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-6), "{slope:?} vs {want:?}");
    }
}
