//! Union–find (disjoint sets) over `u32` elements, with path halving.
//!
//! The callers choose which root survives a union ([`UnionFind::link`]), since that choice
//! decides numberings they keep deterministic (the lowest index, the brightest peak, ...).
//!
//! ```
//! use calcmesh_mesh::union_find::UnionFind;
//! let mut u = UnionFind::new(4);
//! u.union_min(3, 1);
//! u.union_min(1, 2);
//! assert_eq!(u.find(3), 1);
//! assert_eq!(u.find(0), 0);
//! ```

/// Disjoint sets over `0..len()`.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct UnionFind {
    parent: Vec<u32>,
}

impl UnionFind {
    /// `n` singletons.
    pub fn new(n: usize) -> UnionFind {
        UnionFind { parent: (0..n as u32).collect() }
    }

    /// Makes it `n` singletons again, keeping the allocation (for a union–find reused
    /// across many small problems).
    pub fn reset(&mut self, n: usize) {
        self.parent.clear();
        self.parent.extend(0..n as u32);
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.parent.len()
    }

    /// True when there is no element.
    pub fn is_empty(&self) -> bool {
        self.parent.is_empty()
    }

    /// Adds a singleton; returns it.
    pub fn push(&mut self) -> u32 {
        let x = self.parent.len() as u32;
        self.parent.push(x);
        x
    }

    /// The root of `x`'s set (halving the path on the way).
    pub fn find(&mut self, mut x: u32) -> u32 {
        while self.parent[x as usize] != x {
            let g = self.parent[self.parent[x as usize] as usize];
            self.parent[x as usize] = g;
            x = g;
        }
        x
    }

    /// True when `x` is the root of its set.
    pub fn is_root(&self, x: u32) -> bool {
        self.parent[x as usize] == x
    }

    /// Makes the root `child` point to the root `root` (both must be roots).
    pub fn link(&mut self, child: u32, root: u32) {
        debug_assert!(self.parent[child as usize] == child && self.parent[root as usize] == root);
        self.parent[child as usize] = root;
    }

    /// Joins the sets of `a` and `b`, the smaller root surviving; returns the root.
    pub fn union_min(&mut self, a: u32, b: u32) -> u32 {
        let (ra, rb) = (self.find(a), self.find(b));
        let (lo, hi) = (ra.min(rb), ra.max(rb));
        if lo != hi {
            self.parent[hi as usize] = lo;
        }
        lo
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sets_merge_and_the_chosen_root_survives() {
        let mut u = UnionFind::new(6);
        assert_eq!(u.union_min(4, 2), 2);
        assert_eq!(u.union_min(5, 4), 2);
        let (r0, r5) = (u.find(0), u.find(5));
        u.link(r5, r0);
        assert_eq!((u.find(2), u.find(4), u.find(5)), (0, 0, 0));
        assert_eq!(u.find(1), 1);
        assert_eq!(u.push(), 6);
        assert_eq!(u.len(), 7);
    }
}
