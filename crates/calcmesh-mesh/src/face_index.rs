//! Where `topology::index_faces` keeps a mesh's face matching: a slot inside
//! `VolumeMesh`, and the matching's data. The logic (making the index, checking
//! it against the mesh, selecting from it) is in the topology module; this leaf module only
//! holds the types, so that the mesh can hold one without depending on the topology.

use std::fmt;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

/// A mesh's kept face matching, if any (see `topology::index_faces`).
#[derive(Default)]
pub struct FaceIndexCache(Mutex<Option<Arc<FaceIndex>>>);

impl FaceIndexCache {
    pub(crate) fn lock(&self) -> MutexGuard<'_, Option<Arc<FaceIndex>>> {
        self.0.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

impl Clone for FaceIndexCache {
    fn clone(&self) -> Self {
        FaceIndexCache(Mutex::new(self.lock().clone()))
    }
}

impl PartialEq for FaceIndexCache {
    /// A cache is not part of a mesh's value.
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl fmt::Debug for FaceIndexCache {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(if self.lock().is_some() { "FaceIndexCache(kept)" } else { "FaceIndexCache(none)" })
    }
}

/// The faces of every sound volume cell of a mesh and their matching (the topology
/// module's `match_faces`).
pub(crate) struct FaceIndex {
    /// The fingerprint of the mesh's nodes and cells it was made from.
    pub(crate) fingerprint: u64,
    /// Cell `c`'s faces are `first[c]..first[c + 1]` (none for a shell or unsound cell).
    pub(crate) first: Vec<u32>,
    /// Per face: its cell, its local face index, and the next face with the same nodes.
    pub(crate) cell: Vec<u32>,
    pub(crate) local: Vec<u8>,
    pub(crate) next: Vec<u32>,
    /// The cells that are mirror images of a valid element, ascending.
    pub(crate) mirrored: Vec<u32>,
}
