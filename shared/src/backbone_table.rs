//! Backbone points of many configurations at once, for the oracle's node tests, which visit a
//! whole grid ([`crate::oracle_grid`]) or lattice ([`crate::oracle_finish`]) of curvatures.
//!
//! Section `s`'s points in its own frame depend only on its curvature, and the end frame of
//! section 2, with the nearest approach of the base and sections 1 and 2 to the obstacles, only
//! on the first two curvatures: a row. So each axis's section points are tabled once, a row
//! costs two rotations of tabled points, and a node of the row one rotation per section-3 point,
//! where a plain backbone costs a `sin_cos` per point. The arithmetic is
//! [`crate::kinematics::backbone_into`]'s in the same order, so the points agree with it to
//! rounding.

use crate::geometry::{distance_squared, Point};
use crate::kinematics::{section_translation, SECTIONS};

/// Section points in their own frames for every curvature on each of the three axes.
pub(crate) struct BackboneTable {
    per_section: usize,
    lengths: [f64; SECTIONS],
    /// Per axis, the curvatures its indices stand for.
    curvatures: [Vec<f64>; SECTIONS],
    /// Per axis, at `v * per_section + j - 1`: `section_translation(k_v, l j / per_section)`,
    /// j = 1..=per_section (the section's end last).
    local: [Vec<Point>; SECTIONS],
}

/// What nodes `(a, b, *)` share: where section 2 ends and its heading there, and how close the
/// base and sections 1 and 2 come to the obstacles.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Row {
    end: Point,
    sin: f64,
    cos: f64,
    /// The smallest squared distance from the base or a section-1 or -2 point to an obstacle;
    /// infinite when the row was built without obstacles (only the tip is checked).
    pub(crate) min_sq: f64,
}

impl BackboneTable {
    /// Tables for `per_section` points on each section, over `curvatures[s]` on axis `s`.
    pub(crate) fn new(lengths: &[f64; SECTIONS], per_section: usize, curvatures: [Vec<f64>; SECTIONS]) -> Self {
        let local = std::array::from_fn(|s| {
            let l = lengths[s];
            curvatures[s]
                .iter()
                .flat_map(|&k| (1..=per_section).map(move |j| section_translation(k, l * j as f64 / per_section as f64)))
                .map(|(x, y)| [x, y])
                .collect()
        });
        Self { per_section, lengths: *lengths, curvatures, local }
    }

    /// The curvature index `v` of axis `s` stands for.
    pub(crate) fn curvature(&self, s: usize, v: usize) -> f64 {
        self.curvatures[s][v]
    }

    fn points(&self, s: usize, v: usize) -> &[Point] {
        &self.local[s][v * self.per_section..(v + 1) * self.per_section]
    }

    /// Row `(a, b)`; with `obstacles`, its nearest approach to them too.
    pub(crate) fn row(&self, a: usize, b: usize, obstacles: Option<&[Point]>) -> Row {
        let nearest = |p: &Point| obstacles.map_or(f64::INFINITY, |obs| nearest_squared(p, obs));
        // Section 1 starts at the base, heading 0, so its points are its own-frame ones.
        let s1 = self.points(0, a);
        let mut min_sq = s1.iter().fold(nearest(&[0.0, 0.0]), |m, p| m.min(nearest(p)));
        let e1 = s1[s1.len() - 1];
        let theta1 = self.curvatures[0][a] * self.lengths[0];
        let (sin1, cos1) = theta1.sin_cos();
        let mut end = e1;
        for p in self.points(1, b) {
            end = to_base_frame(e1, sin1, cos1, p);
            min_sq = min_sq.min(nearest(&end));
        }
        let (sin, cos) = (theta1 + self.curvatures[1][b] * self.lengths[1]).sin_cos();
        Row { end, sin, cos, min_sq }
    }

    /// Section 3's points of node `(a, b, c)` of `row` = `(a, b)`, in the base frame, the tip last.
    pub(crate) fn section3<'a>(&'a self, row: &'a Row, c: usize) -> impl Iterator<Item = Point> + 'a {
        self.points(2, c).iter().map(|p| to_base_frame(row.end, row.sin, row.cos, p))
    }
}

/// A point `p` of a section's own frame, for the section that starts at `origin` with the
/// heading whose sine and cosine are given (`backbone_into`'s frame change).
fn to_base_frame(origin: Point, sin: f64, cos: f64, p: &Point) -> Point {
    [origin[0] + cos * p[0] + sin * p[1], origin[1] - sin * p[0] + cos * p[1]]
}

/// The smallest squared distance from `p` to an obstacle.
pub(crate) fn nearest_squared(p: &Point, obstacles: &[Point]) -> f64 {
    obstacles.iter().map(|o| distance_squared(p, o)).fold(f64::INFINITY, f64::min)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::backbone;
    use rand::{Rng, SeedableRng};

    /// Every tabled point against the plain backbone, and each row's nearest approach against
    /// the plain points' own, for random curvature lists on each axis.
    #[test]
    fn tabled_points_are_the_plain_backbone_to_rounding() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let lengths = [0.12, 0.11, 0.10];
        let obstacles = [[0.05, 0.2], [-0.1, 0.25], [0.0, 0.1]];
        for per_section in [1, 10] {
            let curvatures: [Vec<f64>; SECTIONS] = std::array::from_fn(|_| (0..6).map(|_| rng.random_range(-4.0..16.0)).collect());
            let table = BackboneTable::new(&lengths, per_section, curvatures.clone());
            for a in 0..6 {
                for b in 0..6 {
                    let row = table.row(a, b, Some(&obstacles));
                    assert_eq!(table.row(a, b, None).min_sq, f64::INFINITY);
                    for c in 0..6 {
                        let q = [curvatures[0][a], curvatures[1][b], curvatures[2][c]];
                        assert_eq!([table.curvature(0, a), table.curvature(1, b), table.curvature(2, c)], q);
                        let plain = backbone(&q, &lengths, per_section);
                        let tabled: Vec<Point> = table.section3(&row, c).collect();
                        assert_eq!(tabled.len(), per_section);
                        for (t, p) in tabled.iter().zip(&plain[1 + 2 * per_section..]) {
                            assert!(crate::geometry::distance(t, p) < 1e-14, "{t:?} against {p:?}");
                        }
                        let near = plain[..=2 * per_section].iter().map(|p| nearest_squared(p, &obstacles)).fold(f64::INFINITY, f64::min);
                        assert!((row.min_sq - near).abs() < 1e-14, "{} against {near}", row.min_sq);
                    }
                }
            }
        }
    }
}
