//! Plane points and distances, shared by episode generation, collision and observation.

/// A point `[x, y]` in metres.
pub type Point = [f64; 2];

/// Euclidean distance between two points.
#[inline]
pub fn distance(a: &Point, b: &Point) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Squared Euclidean distance; cheaper where only comparisons are needed.
#[inline]
pub fn distance_squared(a: &Point, b: &Point) -> f64 {
    let (dx, dy) = (a[0] - b[0], a[1] - b[1]);
    dx * dx + dy * dy
}
