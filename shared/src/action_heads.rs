//! How an actor's output becomes an action.
//!
//! One head: the output is the action, [`SECTIONS`] values. `K >= 2` heads (a multiple-choice
//! actor): the output is `K` candidate actions of [`SECTIONS`] values each, then `K` scores, and
//! the actor acts with the candidate whose score is highest (the first of equal ones). So the
//! width alone says which: `SECTIONS`, or `K * (SECTIONS + 1)`, which is never `SECTIONS`.
//!
//! Why: a regression onto labels fits their mean, and where the labels near one state disagree
//! (two ways round an obstacle) that mean is a standstill. A multiple-choice actor trained by a
//! winner-takes-all regression (each label teaches the candidate nearest it, and the scores
//! learn which candidate that was; `crl-learner`'s `label_loss`) can keep each way round in its
//! own candidate and commit to one.

use crate::kinematics::SECTIONS;

/// Most heads an actor may have: far more than the ways round three obstacles, and few enough
/// that a malformed width is refused rather than run.
pub const MAX_HEADS: usize = 16;

/// The output width of an actor with `heads` heads.
pub fn width_for_heads(heads: usize) -> usize {
    if heads <= 1 {
        SECTIONS
    } else {
        heads * (SECTIONS + 1)
    }
}

/// The head count of an actor whose output is `width` wide, or why that width is no actor's.
pub fn heads_for_width(width: usize) -> Result<usize, String> {
    if width == SECTIONS {
        return Ok(1);
    }
    let heads = width / (SECTIONS + 1);
    if width.is_multiple_of(SECTIONS + 1) && (2..=MAX_HEADS).contains(&heads) {
        return Ok(heads);
    }
    Err(format!(
        "an actor's output is {SECTIONS} values (one action) or K * {} (K = 2..={MAX_HEADS} candidate actions and their scores), got {width}",
        SECTIONS + 1
    ))
}

/// The index of the highest score of one row's output (`heads` >= 2).
pub fn chosen_head(row: &[f32], heads: usize) -> usize {
    let scores = &row[heads * SECTIONS..heads * (SECTIONS + 1)];
    // `>` keeps the first of equal scores; a NaN score never wins.
    (1..heads).fold(0, |best, k| if scores[k] > scores[best] { k } else { best })
}

/// `rows` actions from `rows` outputs of an actor with `heads` heads: the output itself for one
/// head, else each row's chosen candidate.
pub fn select_actions(out: Vec<f32>, rows: usize, heads: usize) -> Vec<f32> {
    if heads <= 1 {
        return out;
    }
    let width = width_for_heads(heads);
    let mut actions = Vec::with_capacity(rows * SECTIONS);
    for row in out.chunks_exact(width).take(rows) {
        let k = chosen_head(row, heads);
        actions.extend_from_slice(&row[k * SECTIONS..(k + 1) * SECTIONS]);
    }
    actions
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn widths_and_head_counts_round_trip_and_other_widths_are_refused() {
        for heads in 1..=MAX_HEADS {
            assert_eq!(heads_for_width(width_for_heads(heads)), Ok(heads));
        }
        for width in [0, 1, 2, 4, 5, 6, 7, 9, 10, 11, 13, 4 * (MAX_HEADS + 1)] {
            let err = heads_for_width(width).unwrap_err();
            assert!(err.contains(&format!("got {width}")), "{err}");
        }
    }

    #[test]
    fn each_row_acts_with_its_highest_scoring_candidate() {
        // Two rows of three heads: candidates (k, k, k) scaled by the row, then the scores.
        let row = |scale: f32, scores: [f32; 3]| {
            let mut r: Vec<f32> = (0..3).flat_map(|k| [scale * k as f32; 3]).collect();
            r.extend(scores);
            r
        };
        let out = [row(0.1, [-0.5, 0.9, 0.2]), row(0.2, [0.3, 0.3, f32::NAN])].concat();
        assert_eq!(select_actions(out, 2, 3), vec![0.1, 0.1, 0.1, 0.0, 0.0, 0.0]);
        let one = vec![0.5, -0.5, 0.25];
        assert_eq!(select_actions(one.clone(), 1, 1), one);
    }
}
