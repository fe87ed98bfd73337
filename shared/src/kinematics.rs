//! Constant-curvature kinematics of the planar three-section robot (paper section 2,
//! `environment.md` section 1).
//!
//! Convention: base at the origin, backbone leaving the base along +y, positive curvature bends
//! toward +x, headings measured clockwise from +y. A section of curvature `k` and length `l`
//! turns the frame by `theta = k * l` and moves it by `R(Theta_prev) * t(k, l)` where
//!
//! ```text
//!   t(k, l) = ((1 - cos theta) / k, sin theta / k)      ->  (k l^2 / 2, l) as theta -> 0
//!   R(a)    = [[cos a, sin a], [-sin a, cos a]]          (a clockwise turn by a)
//! ```
//!
//! Everything here is `f64` and allocation-free except [`backbone`]; the environment calls
//! [`forward`] once per step.

use nalgebra::{Matrix3, Vector3};

/// Number of constant-curvature sections; the action space has one curvature rate per section.
pub const SECTIONS: usize = 3;

/// Below this bending angle a section uses the straight-line limit instead of dividing by `k`.
pub const SMALL_THETA: f64 = 1e-6;

/// Step of the paper's central-difference Jacobian (section 2.1, "we use eps = 0.001").
pub const NUMERIC_JACOBIAN_EPS: f64 = 1e-3;

/// Curvatures `[k1, k2, k3]` in 1/m.
pub type Curvatures = [f64; SECTIONS];

/// Tip position and heading of the robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Tip x in metres.
    pub x: f64,
    /// Tip y in metres.
    pub y: f64,
    /// Tip tangent angle in radians, clockwise from +y (`Theta_3 = sum k_i l_i`).
    pub heading: f64,
}

impl Pose {
    /// The tip as an `[x, y]` point.
    pub fn point(&self) -> [f64; 2] {
        [self.x, self.y]
    }
}

/// Forward kinematics in closed form:
/// `x = sum_i (cos Theta_{i-1} - cos Theta_i) / k_i`, `y = sum_i (sin Theta_i - sin Theta_{i-1}) / k_i`.
pub fn forward(q: &Curvatures, lengths: &[f64; SECTIONS]) -> Pose {
    let (mut x, mut y) = (0.0, 0.0);
    let mut angle = 0.0_f64;
    let (mut sin_prev, mut cos_prev) = (0.0_f64, 1.0_f64);
    for i in 0..SECTIONS {
        let (k, l) = (q[i], lengths[i]);
        let theta = k * l;
        let next = angle + theta;
        let (sin_next, cos_next) = next.sin_cos();
        if theta.abs() < SMALL_THETA {
            // Straight-line limit: R(Theta_{i-1}) * (k l^2 / 2, l).
            let (tx, ty) = (0.5 * k * l * l, l);
            x += cos_prev * tx + sin_prev * ty;
            y += -sin_prev * tx + cos_prev * ty;
        } else {
            x += (cos_prev - cos_next) / k;
            y += (sin_next - sin_prev) / k;
        }
        angle = next;
        sin_prev = sin_next;
        cos_prev = cos_next;
    }
    Pose { x, y, heading: angle }
}

/// The planar homogeneous transform of one section (`environment.md` section 1, the consistent
/// form of the paper's eq. 1).
pub fn section_transform(k: f64, l: f64) -> Matrix3<f64> {
    let theta = k * l;
    let (s, c) = theta.sin_cos();
    let (tx, ty) = section_translation(k, l);
    Matrix3::new(c, s, tx, -s, c, ty, 0.0, 0.0, 1.0)
}

/// Forward kinematics by chaining the section transforms, `T_tip = T1 T2 T3` (paper eq. 2).
/// Slower than [`forward`]; kept as the independent second derivation that tests compare with.
pub fn forward_chained(q: &Curvatures, lengths: &[f64; SECTIONS]) -> Pose {
    let t = (0..SECTIONS).fold(Matrix3::identity(), |acc, i| acc * section_transform(q[i], lengths[i]));
    let tip = t * Vector3::new(0.0, 0.0, 1.0);
    // The frame's local +y axis (the backbone tangent) is the second column: (sin H, cos H).
    let heading = t[(0, 1)].atan2(t[(1, 1)]);
    Pose { x: tip[0], y: tip[1], heading }
}

/// Translation `t(k, l)` of one section in its own base frame, with the small-angle limit.
pub fn section_translation(k: f64, l: f64) -> (f64, f64) {
    let theta = k * l;
    if theta.abs() < SMALL_THETA {
        (0.5 * k * l * l, l)
    } else {
        // 1 - cos = 2 sin^2(theta/2) avoids cancellation for small theta.
        let half = (0.5 * theta).sin();
        (2.0 * half * half / k, theta.sin() / k)
    }
}

/// Points along the whole backbone: the base, then `points_per_section` evenly spaced points on
/// each arc ending at that section's tip. The last point is the tip.
pub fn backbone(q: &Curvatures, lengths: &[f64; SECTIONS], points_per_section: usize) -> Vec<[f64; 2]> {
    let mut out = Vec::with_capacity(1 + SECTIONS * points_per_section);
    out.push([0.0, 0.0]);
    backbone_into(q, lengths, points_per_section, &mut out);
    out
}

/// Appends the backbone points after the base (see [`backbone`]) to `out`; allocation-free when
/// `out` has capacity. Used by whole-body collision on every step.
pub fn backbone_into(q: &Curvatures, lengths: &[f64; SECTIONS], points_per_section: usize, out: &mut Vec<[f64; 2]>) {
    let (mut px, mut py, mut angle) = (0.0_f64, 0.0_f64, 0.0_f64);
    for i in 0..SECTIONS {
        let (s0, c0) = angle.sin_cos();
        let (k, l) = (q[i], lengths[i]);
        for j in 1..=points_per_section {
            let s = l * j as f64 / points_per_section as f64;
            let (tx, ty) = section_translation(k, s);
            out.push([px + c0 * tx + s0 * ty, py - s0 * tx + c0 * ty]);
        }
        let (tx, ty) = section_translation(k, l);
        px += c0 * tx + s0 * ty;
        py += -s0 * tx + c0 * ty;
        angle += k * l;
    }
}

/// Arc length from the base, metres, of the `i`-th point [`backbone_into`] appends (from 0; the
/// base is not one of them): the `(i % per + 1)`-th of `per` along section `i / per`.
pub fn backbone_arc(lengths: &[f64; SECTIONS], points_per_section: usize, i: usize) -> f64 {
    let (section, part) = (i / points_per_section, (i % points_per_section + 1) as f64 / points_per_section as f64);
    lengths[..section].iter().sum::<f64>() + part * lengths[section]
}

/// Jacobian `d(x, y, heading) / dq` of the tip (paper eq. 3-5), analytic.
pub fn jacobian(q: &Curvatures, lengths: &[f64; SECTIONS]) -> [[f64; SECTIONS]; 3] {
    point_jacobian(q, lengths, lengths.iter().sum())
}

/// Jacobian `d(x, y, heading) / dq` of the backbone point `arc` metres from the base (clamped to
/// the robot's length), analytic.
///
/// For the point in section j at `u` metres into it, column j is `R(Theta_{j-1}) t'(k_j, u)`;
/// column i < j is section i's own translation change plus the swing of everything distal to it
/// about the end of section i, `R(Theta_{i-1}) t'(k_i) + l_i * perp(p - p_i)`; sections beyond j
/// do not move the point. `d heading / d k_i` is `l_i`, and `u` for section j.
pub fn point_jacobian(q: &Curvatures, lengths: &[f64; SECTIONS], arc: f64) -> [[f64; SECTIONS]; 3] {
    // The section the point lies on, and how far into it; the tip belongs to the last section.
    let (mut section, mut u) = (SECTIONS - 1, 0.0);
    let mut start = 0.0;
    for (i, &l) in lengths.iter().enumerate() {
        if arc <= start + l || i == SECTIONS - 1 {
            // At or past the section's end the point is that end, exactly: the tip's Jacobian is
            // the same arithmetic as over whole sections.
            (section, u) = (i, if arc >= start + l { l } else { (arc - start).max(0.0) });
            break;
        }
        start += l;
    }
    // Joint positions p_0 .. p_j and the frame angles Theta_0 .. Theta_j, then the point itself.
    let mut joints = [[0.0_f64; 2]; SECTIONS + 1];
    let mut angles = [0.0_f64; SECTIONS];
    let mut angle = 0.0;
    for i in 0..=section {
        angles[i] = angle;
        let l = if i == section { u } else { lengths[i] };
        let (s0, c0) = angle.sin_cos();
        let (tx, ty) = section_translation(q[i], l);
        joints[i + 1] = [joints[i][0] + c0 * tx + s0 * ty, joints[i][1] - s0 * tx + c0 * ty];
        angle += q[i] * l;
    }
    let point = joints[section + 1];
    let mut jac = [[0.0; SECTIONS]; 3];
    for i in 0..=section {
        let l = if i == section { u } else { lengths[i] };
        let (s0, c0) = angles[i].sin_cos();
        let (dtx, dty) = section_translation_derivative(q[i], l);
        // A clockwise turn d(phi) of a vector w about p_i changes it by (w_y, -w_x) d(phi).
        let w = [point[0] - joints[i + 1][0], point[1] - joints[i + 1][1]];
        jac[0][i] = c0 * dtx + s0 * dty + l * w[1];
        jac[1][i] = -s0 * dtx + c0 * dty - l * w[0];
        jac[2][i] = l;
    }
    jac
}

/// Damped least-squares inverse of the position rows of `jac`:
/// `dq = J^T (J J^T + damping^2 I)^-1 dx`, the curvature change that moves the tip by about `dx`.
pub fn damped_inverse(jac: &[[f64; SECTIONS]; 3], dx: [f64; 2], damping: f64) -> [f64; SECTIONS] {
    let (mut a, mut b, mut d) = (0.0, 0.0, 0.0);
    for k in 0..SECTIONS {
        a += jac[0][k] * jac[0][k];
        b += jac[0][k] * jac[1][k];
        d += jac[1][k] * jac[1][k];
    }
    let l2 = damping * damping;
    let (a, d) = (a + l2, d + l2);
    let det = a * d - b * b;
    let w = [(d * dx[0] - b * dx[1]) / det, (-b * dx[0] + a * dx[1]) / det];
    let mut dq = [0.0; SECTIONS];
    for k in 0..SECTIONS {
        dq[k] = jac[0][k] * w[0] + jac[1][k] * w[1];
    }
    dq
}

/// Scales `dq` (1/m per step) to an action: divided by the per-step rate limit, then shrunk as a
/// whole so no component leaves `[-1, 1]` (the direction is kept).
pub fn rate_limited_action(dq: [f64; SECTIONS], max_step: f64) -> [f64; SECTIONS] {
    let raw = dq.map(|v| v / max_step);
    let peak = raw.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let shrink = if peak > 1.0 { 1.0 / peak } else { 1.0 };
    raw.map(|v| v * shrink)
}

/// `d t(k, l) / dk`, with a series expansion where the exact form cancels badly.
fn section_translation_derivative(k: f64, l: f64) -> (f64, f64) {
    // t = l * (f(theta), g(theta)) with f = (1 - cos)/theta, g = sin/theta, so dt/dk = l^2 (f', g').
    let theta = k * l;
    let (df, dg) = if theta.abs() < 1e-2 {
        let t2 = theta * theta;
        (0.5 - t2 / 8.0 + t2 * t2 / 144.0, -theta / 3.0 + theta * t2 / 30.0)
    } else {
        let (s, c) = theta.sin_cos();
        let t2 = theta * theta;
        ((theta * s - (1.0 - c)) / t2, (theta * c - s) / t2)
    };
    (l * l * df, l * l * dg)
}

/// Jacobian by central differences with step `eps` (the paper uses 0.001), for comparison with
/// [`jacobian`].
pub fn jacobian_numeric(q: &Curvatures, lengths: &[f64; SECTIONS], eps: f64) -> [[f64; SECTIONS]; 3] {
    let mut jac = [[0.0; SECTIONS]; 3];
    for j in 0..SECTIONS {
        let (mut plus, mut minus) = (*q, *q);
        plus[j] += eps;
        minus[j] -= eps;
        let (a, b) = (forward(&plus, lengths), forward(&minus, lengths));
        jac[0][j] = (a.x - b.x) / (2.0 * eps);
        jac[1][j] = (a.y - b.y) / (2.0 * eps);
        jac[2][j] = (a.heading - b.heading) / (2.0 * eps);
    }
    jac
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const L: [f64; 3] = [0.1, 0.1, 0.1];

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn straight_robot_tip_is_at_total_length_along_y() {
        let p = forward(&[0.0, 0.0, 0.0], &L);
        assert!(close(p.x, 0.0, 1e-15) && close(p.y, 0.3, 1e-15) && p.heading == 0.0, "{p:?}");
    }

    #[test]
    fn first_section_bent_matches_spec_reference() {
        let p = forward(&[10.0, 0.0, 0.0], &L);
        assert!(close(p.x, 0.214264, 1e-6), "x = {}", p.x);
        assert!(close(p.y, 0.192208, 1e-6), "y = {}", p.y);
        assert!(close(p.heading, 1.0, 1e-15));
    }

    #[test]
    fn positive_curvature_bends_toward_positive_x() {
        assert!(forward(&[5.0, 5.0, 5.0], &L).x > 0.0);
        assert!(forward(&[-5.0, -5.0, -5.0], &L).x < 0.0);
    }

    #[test]
    fn tiny_curvature_uses_the_straight_limit_without_blowing_up() {
        for k in [1e-12, -1e-9, 5e-6, 0.0] {
            let p = forward(&[k, k, k], &L);
            assert!(p.x.is_finite() && close(p.y, 0.3, 1e-9), "k={k}: {p:?}");
            let c = forward_chained(&[k, k, k], &L);
            assert!(close(p.x, c.x, 1e-12) && close(p.y, c.y, 1e-12));
        }
    }

    #[test]
    fn backbone_starts_at_base_and_ends_at_tip() {
        let q = [3.0, -2.0, 7.5];
        let pts = backbone(&q, &L, 10);
        assert_eq!(pts.len(), 31);
        assert_eq!(pts[0], [0.0, 0.0]);
        let tip = forward(&q, &L);
        let last = pts[30];
        assert!(close(last[0], tip.x, 1e-12) && close(last[1], tip.y, 1e-12));
    }

    proptest! {
        #[test]
        fn closed_form_equals_chained_transforms(k1 in -4.0..16.0f64, k2 in -4.0..16.0f64, k3 in -4.0..16.0f64) {
            let q = [k1, k2, k3];
            let a = forward(&q, &L);
            let b = forward_chained(&q, &L);
            prop_assert!(close(a.x, b.x, 1e-12) && close(a.y, b.y, 1e-12), "{a:?} vs {b:?}");
            // The chained heading is wrapped to (-pi, pi]; compare as angles.
            let d = (a.heading - b.heading).rem_euclid(std::f64::consts::TAU);
            prop_assert!(d < 1e-12 || std::f64::consts::TAU - d < 1e-12);
        }

        /// At each joint the arc arriving and the arc leaving share one tangent: the backbone has
        /// no kinks (the defect of eq. 1 as printed).
        #[test]
        fn backbone_tangent_is_continuous_at_every_joint(k1 in -4.0..16.0f64, k2 in -4.0..16.0f64, k3 in -4.0..16.0f64) {
            let q = [k1, k2, k3];
            let n = 2000;
            let pts = backbone(&q, &L, n);
            for joint in 1..SECTIONS {
                let j = joint * n; // index of the joint point
                let before = [pts[j][0] - pts[j - 1][0], pts[j][1] - pts[j - 1][1]];
                let after = [pts[j + 1][0] - pts[j][0], pts[j + 1][1] - pts[j][1]];
                let cross = before[0] * after[1] - before[1] * after[0];
                let norm = (before[0].hypot(before[1])) * (after[0].hypot(after[1]));
                // A chord of step h turns by about k h; a kink would be an O(1) angle.
                let angle = (cross / norm).asin().abs();
                prop_assert!(angle < 20.0 * 0.1 / n as f64, "joint {joint}: turn {angle}");
                let dot = before[0] * after[0] + before[1] * after[1];
                prop_assert!(dot > 0.0);
            }
        }

        #[test]
        fn analytic_jacobian_equals_central_differences(k1 in -4.0..16.0f64, k2 in -4.0..16.0f64, k3 in -4.0..16.0f64) {
            let q = [k1, k2, k3];
            let a = jacobian(&q, &L);
            let n = jacobian_numeric(&q, &L, NUMERIC_JACOBIAN_EPS);
            for r in 0..3 {
                for c in 0..SECTIONS {
                    // Central differences are O(eps^2): with |d3 x / dk3| ~ l^4 that is ~1e-10.
                    prop_assert!(close(a[r][c], n[r][c], 1e-8), "J[{r}][{c}]: {} vs {}", a[r][c], n[r][c]);
                }
            }
        }

        /// Every backbone point's Jacobian against central differences of [`backbone`] itself, at
        /// the arc lengths the `body` observation names its nearest points by.
        #[test]
        fn point_jacobian_equals_central_differences_of_the_backbone(k1 in -4.0..16.0f64, k2 in -4.0..16.0f64, k3 in -4.0..16.0f64) {
            let (q, per, eps) = ([k1, k2, k3], 10, NUMERIC_JACOBIAN_EPS);
            let at = |q: &Curvatures| backbone(q, &L, per);
            for idx in 1..=SECTIONS * per {
                let a = point_jacobian(&q, &L, backbone_arc(&L, per, idx - 1));
                for c in 0..SECTIONS {
                    let (mut plus, mut minus) = (q, q);
                    plus[c] += eps;
                    minus[c] -= eps;
                    for r in 0..2 {
                        let n = (at(&plus)[idx][r] - at(&minus)[idx][r]) / (2.0 * eps);
                        prop_assert!(close(a[r][c], n, 1e-8), "point {idx} J[{r}][{c}]: {} vs {n}", a[r][c]);
                    }
                }
            }
            prop_assert_eq!(point_jacobian(&q, &L, L.iter().sum()), jacobian(&q, &L));
            prop_assert_eq!(point_jacobian(&q, &L, 0.0), [[0.0; SECTIONS]; 3], "the base never moves");
        }
    }

    #[test]
    fn the_damped_inverse_moves_the_tip_by_the_requested_displacement() {
        let q = [3.0, -1.0, 5.0];
        let j = jacobian(&q, &L);
        let dx = [0.001, -0.0005];
        let dq = damped_inverse(&j, dx, 1e-6);
        let before = forward(&q, &L);
        let after = forward(&[q[0] + dq[0], q[1] + dq[1], q[2] + dq[2]], &L);
        assert!((after.x - before.x - dx[0]).abs() < 2e-5 && (after.y - before.y - dx[1]).abs() < 2e-5);
        let a = rate_limited_action([0.5, -0.1, 0.05], 0.05);
        assert_eq!(a, [1.0, -0.2, 0.1]);
    }

    #[test]
    fn jacobian_is_finite_and_right_at_zero_curvature() {
        let a = jacobian(&[0.0, 0.0, 0.0], &L);
        let n = jacobian_numeric(&[0.0, 0.0, 0.0], &L, NUMERIC_JACOBIAN_EPS);
        for r in 0..3 {
            for c in 0..3 {
                assert!(close(a[r][c], n[r][c], 1e-8), "J[{r}][{c}] {} vs {}", a[r][c], n[r][c]);
            }
        }
        // Straight robot: bending section 1 swings the 0.3 m chain, x moves by l1 * (l1/2 + l2 + l3).
        assert!(close(a[0][0], 0.1 * 0.25, 1e-12));
    }
}
