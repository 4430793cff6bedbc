//! Element and node ids of the file formats, mapped to the 0-based indices of a
//! [`VolumeMesh`](calcmesh_mesh::VolumeMesh); shared by every mesh reader and writer.

use rayon::prelude::*;
use std::collections::HashMap;

/// Id → index lookup: a dense table when the ids are compact, else a hash map.
pub(crate) enum IdMap {
    Dense(Vec<u32>),
    Hash(HashMap<u64, u32>),
}

impl IdMap {
    /// Builds the map; `Err((first, second))` are the indices of a repeated id.
    pub(crate) fn build(ids: &[u64]) -> Result<IdMap, (usize, usize)> {
        let max = ids.par_iter().copied().max().unwrap_or(0);
        if (max as u128) <= 2 * ids.len() as u128 + 1_000_000 {
            let mut table = vec![u32::MAX; max as usize + 1];
            for (i, &id) in ids.iter().enumerate() {
                let slot = &mut table[id as usize];
                if *slot != u32::MAX {
                    return Err((*slot as usize, i));
                }
                *slot = i as u32;
            }
            Ok(IdMap::Dense(table))
        } else {
            let mut m = HashMap::with_capacity(ids.len());
            for (i, &id) in ids.iter().enumerate() {
                if let Some(first) = m.insert(id, i as u32) {
                    return Err((first as usize, i));
                }
            }
            Ok(IdMap::Hash(m))
        }
    }

    #[inline]
    pub(crate) fn get(&self, id: u64) -> Option<u32> {
        match self {
            IdMap::Dense(t) => t.get(id as usize).copied().filter(|&i| i != u32::MAX),
            IdMap::Hash(m) => m.get(&id).copied(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dense_and_hashed_maps_find_the_same_indices_and_the_same_repeat() {
        let compact = [5u64, 1, 9, 2];
        let sparse = [5u64, 1, 9_000_000_000, 2];
        for ids in [&compact[..], &sparse[..]] {
            let m = IdMap::build(ids).unwrap();
            assert_eq!(matches!(m, IdMap::Dense(_)), ids[2] == 9);
            for (i, &id) in ids.iter().enumerate() {
                assert_eq!(m.get(id), Some(i as u32));
            }
            assert_eq!(m.get(3), None);
            assert_eq!(m.get(u64::MAX), None);
        }
        assert_eq!(IdMap::build(&[4, 7, 4, 7]).err(), Some((0, 2)));
        assert_eq!(IdMap::build(&[4, 7, 8_000_000_000, 7]).err(), Some((1, 3)));
    }
}
