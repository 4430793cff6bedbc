//! What the passes share: the scaled-Jacobian guard of the angle passes and the
//! statistics of a pass its caller may undo.

/// A move (`nudge`) or a flip (`sliver_flips`) may lower the smallest
/// scaled Jacobian of the tetrahedra it changes to this fraction of what it was, no
/// further: both measure how flat the worst tetrahedron is, and a trade of a little of one
/// for more of the other gets more slivers out.
pub const J_KEEP: f64 = 0.9;

/// What a pass's statistics give the caller that may undo the pass (the schedule, when
/// the moved surface intersects itself).
pub(crate) trait PassStats {
    /// Vertex moves taken.
    fn moves(&self) -> usize;
    /// Marks every move undone: `reverted`, no move, the figures after equal to those
    /// before.
    fn revert(&mut self);
}
