//! ACVD (Valette, Chassery & Prost 2008): area-weighted discrete Voronoi clustering of a
//! surface's vertices, the fixed ones clusters of their own (see the
//! module docs of `remesh`, step 2).

use super::surface::{dual_areas, Rings};
use calcmesh_mesh::quality::{dot, sub};
use calcmesh_mesh::rng::SplitMix64;
use calcmesh_mesh::topology::EdgeMap;
use calcmesh_mesh::TriSurface;
use std::collections::{HashMap, VecDeque};

/// The result of [`cluster_vertices`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Clustering {
    /// Cluster of each vertex, numbered in order of each cluster's smallest vertex.
    pub cluster: Vec<u32>,
    /// Number of clusters.
    pub num_clusters: usize,
    /// Vertices that were free (not fixed, manifold, used by a triangle).
    pub free_vertices: usize,
    /// Seeds drawn: `num_seeds` clamped to `1..=free_vertices` (0 when none is free).
    pub seeds: usize,
    /// Energy `E` after the seeding and after every sweep, mm⁴.
    pub energy: Vec<f64>,
    /// Swaps made.
    pub swaps: usize,
    /// Effective fixed flags (the given ones, plus non-manifold and unused vertices).
    pub fixed: Vec<bool>,
}

/// Per-cluster running sums of the ACVD energy, in coordinates relative to `origin`.
struct Sums {
    mass: Vec<f64>,
    moment: Vec<[f64; 3]>,
    size: Vec<u32>,
}

impl Sums {
    fn centroid(&self, c: usize) -> [f64; 3] {
        let m = self.mass[c];
        self.moment[c].map(|x| x / m)
    }

    fn add(&mut self, c: usize, rho: f64, x: [f64; 3], sign: f64) {
        self.mass[c] += sign * rho;
        for k in 0..3 {
            self.moment[c][k] += sign * rho * x[k];
        }
        if sign > 0.0 {
            self.size[c] += 1;
        } else {
            self.size[c] -= 1;
        }
    }
}

/// The vertices of a surface for the ACVD energy: positions relative to its first vertex
/// (the differences stay exact-ish far from the origin), dual areas `ρ` kept away from 0,
/// and the energy change below which a swap is noise.
struct Energy {
    x: Vec<[f64; 3]>,
    rho: Vec<f64>,
    eps: f64,
}

impl Energy {
    fn of(s: &TriSurface, em: &EdgeMap) -> Energy {
        let nv = s.num_vertices();
        let origin = s.vertices.first().copied().unwrap_or([0.0; 3]);
        let x: Vec<[f64; 3]> = s.vertices.iter().map(|&p| sub(p, origin)).collect();
        let mut rho = dual_areas(s);
        let mean_rho = rho.iter().sum::<f64>() / nv.max(1) as f64;
        for r in rho.iter_mut() {
            *r = r.max(1e-12 * mean_rho).max(f64::MIN_POSITIVE);
        }
        let mean_len2 = if em.num_edges() > 0 {
            em.edges()
                .iter()
                .map(|e| {
                    let d = sub(x[e[0] as usize], x[e[1] as usize]);
                    dot(d, d)
                })
                .sum::<f64>()
                / em.num_edges() as f64
        } else {
            0.0
        };
        let eps = 1e-12 * mean_rho * mean_len2;
        Energy { x, rho, eps }
    }

    /// The running sums of the `nc` clusters of `cluster`.
    fn sums(&self, cluster: &[u32], nc: usize) -> Sums {
        let mut sums = Sums { mass: vec![0.0; nc], moment: vec![[0.0; 3]; nc], size: vec![0; nc] };
        for v in 0..cluster.len() {
            sums.add(cluster[v] as usize, self.rho[v], self.x[v], 1.0);
        }
        sums
    }

    /// `E` of the clustering.
    fn total(&self, cluster: &[u32], sums: &Sums) -> f64 {
        let (x, rho) = (&self.x, &self.rho);
        let mut e = 0.0;
        for v in 0..x.len() {
            let d = sub(x[v], sums.centroid(cluster[v] as usize));
            e += rho[v] * dot(d, d);
        }
        e
    }

    /// ΔE of moving `v` from its cluster `a` to `b` (Hartigan):
    /// ρ m_b/(m_b+ρ)|x−γ_b|² − ρ m_a/(m_a−ρ)|x−γ_a|².
    fn delta(&self, sums: &Sums, v: usize, a: usize, b: usize) -> f64 {
        let r = self.rho[v];
        let (ma, mb) = (sums.mass[a], sums.mass[b]);
        let da = sub(self.x[v], sums.centroid(a));
        let db = sub(self.x[v], sums.centroid(b));
        r * mb / (mb + r) * dot(db, db) - r * ma / (ma - r) * dot(da, da)
    }
}

/// ACVD clustering of the vertices of `s` (see the module docs of `remesh`, step 2):
/// fixed vertices (`fixed[v]`, plus non-manifold and unused ones) are clusters of their own;
/// `num_seeds` clusters (at most the number of free vertices, at least one when any is
/// free) are seeded among the free ones (seeded shuffle of `seed`), grown breadth-first,
/// then improved by greedy boundary swaps (at most `max_sweeps` sweeps) that each lower
/// the energy. Free vertices that no seed reaches (free islands between fixed vertices)
/// become clusters of their own.
pub fn cluster_vertices(s: &TriSurface, fixed: &[bool], num_seeds: usize, seed: u64, max_sweeps: usize) -> Clustering {
    let nv = s.num_vertices();
    let rings = Rings::new(nv, &s.triangles);
    let fixed: Vec<bool> = (0..nv).map(|v| fixed.get(v).copied().unwrap_or(false) || !rings.manifold[v]).collect();
    let free: Vec<u32> = (0..nv as u32).filter(|&v| !fixed[v as usize]).collect();
    let k = if free.is_empty() { 0 } else { num_seeds.clamp(1, free.len()) };
    let (mut cluster, nc) = grow_clusters(&rings, &fixed, &free, k, seed);
    let mut locked = vec![false; nc];
    for v in 0..nv {
        if fixed[v] {
            locked[cluster[v] as usize] = true;
        }
    }
    let em = EdgeMap::new(s);
    let energy_of = Energy::of(s, &em);
    let mut sums = energy_of.sums(&cluster, nc);
    let mut energy = vec![energy_of.total(&cluster, &sums)];
    let rules = SwapRules { rings: &rings, edges: &em, fixed: &fixed, locked: &locked };
    let swaps = swap_sweeps(&rules, &energy_of, &mut cluster, &mut sums, max_sweeps, &mut energy);
    let (cluster, num_clusters) = renumber(&cluster);
    Clustering { cluster, num_clusters, free_vertices: free.len(), seeds: k, energy, swaps, fixed }
}

/// The first `k` vertices of a seeded shuffle (Fisher–Yates) of `free` seed clusters
/// `0..k`, grown breadth-first over the free vertices; every vertex left (fixed ones, free
/// islands no seed reaches) is a cluster of its own. The clusters and their number.
fn grow_clusters(rings: &Rings, fixed: &[bool], free: &[u32], k: usize, seed: u64) -> (Vec<u32>, usize) {
    let nv = fixed.len();
    let mut order = free.to_vec();
    let mut g = SplitMix64(seed);
    for i in (1..order.len()).rev() {
        let j = g.below(i + 1);
        order.swap(i, j);
    }
    let mut cluster = vec![u32::MAX; nv];
    let mut queue = VecDeque::with_capacity(free.len());
    for (c, &v) in order[..k].iter().enumerate() {
        cluster[v as usize] = c as u32;
        queue.push_back(v);
    }
    while let Some(v) = queue.pop_front() {
        for &w in rings.of(v as usize) {
            if !fixed[w as usize] && cluster[w as usize] == u32::MAX {
                cluster[w as usize] = cluster[v as usize];
                queue.push_back(w);
            }
        }
    }
    let mut next = k as u32;
    for v in 0..nv {
        if cluster[v] == u32::MAX {
            cluster[v] = next;
            next += 1;
        }
    }
    (cluster, next as usize)
}

/// What a swap may change: the surface's one-rings and edges, with the fixed vertices and
/// the clusters that hold one (`locked`), which no swap joins.
struct SwapRules<'a> {
    rings: &'a Rings,
    edges: &'a EdgeMap,
    fixed: &'a [bool],
    locked: &'a [bool],
}

impl SwapRules<'_> {
    /// Whether `v`'s neighbours in cluster `a` form one arc of its ring (or there are none).
    fn contiguous(&self, cluster: &[u32], v: usize, a: u32) -> bool {
        let ring = self.rings.of(v);
        let n = ring.len();
        let inside = |i: usize| cluster[ring[i % n] as usize] == a;
        (0..n).filter(|&i| inside(i + 1) && !inside(i)).count() <= 1
    }
}

/// Greedy boundary swaps: along every edge between two clusters, the end whose move to
/// the other cluster lowers `E` most moves, while its old cluster stays non-empty and
/// connected; sweeps until none does (at most `max_sweeps`). The sums are recomputed
/// exactly after each sweep (no drift) and its energy pushed to `energy`. The swaps made.
fn swap_sweeps(
    rules: &SwapRules<'_>,
    e: &Energy,
    cluster: &mut [u32],
    sums: &mut Sums,
    max_sweeps: usize,
    energy: &mut Vec<f64>,
) -> usize {
    let (x, rho) = (&e.x, &e.rho);
    let mut swaps = 0;
    for _ in 0..max_sweeps {
        let mut moved = 0;
        for ed in rules.edges.edges() {
            let (u, v) = (ed[0] as usize, ed[1] as usize);
            let (cu, cv) = (cluster[u] as usize, cluster[v] as usize);
            if cu == cv {
                continue;
            }
            let mut best: Option<(f64, usize, usize, usize)> = None;
            for (w, from, to) in [(u, cu, cv), (v, cv, cu)] {
                if rules.fixed[w] || rules.locked[to] || sums.size[from] < 2 {
                    continue;
                }
                let d = e.delta(sums, w, from, to);
                if d < -e.eps && best.is_none_or(|b| d < b.0) && rules.contiguous(cluster, w, from as u32) {
                    best = Some((d, w, from, to));
                }
            }
            if let Some((_, w, from, to)) = best {
                sums.add(from, rho[w], x[w], -1.0);
                sums.add(to, rho[w], x[w], 1.0);
                cluster[w] = to as u32;
                moved += 1;
            }
        }
        swaps += moved;
        if moved == 0 {
            break;
        }
        *sums = e.sums(cluster, sums.mass.len());
        energy.push(e.total(cluster, sums));
    }
    swaps
}

/// Renumbers cluster ids in order of each cluster's smallest vertex, dropping empty ones.
fn renumber(cluster: &[u32]) -> (Vec<u32>, usize) {
    let mut map: HashMap<u32, u32> = HashMap::new();
    let out = cluster
        .iter()
        .map(|&c| {
            let n = map.len() as u32;
            *map.entry(c).or_insert(n)
        })
        .collect();
    (out, map.len())
}

#[cfg(test)]
mod tests {
    use super::super::surface::test_surfaces::*;
    use super::super::surface::vertex_node_of;
    use super::*;
    use calcmesh_mesh::surface::NO_NODE;

    #[test]
    fn acvd_energy_never_increases_and_fixed_vertices_stay_alone() {
        let c = capped_sphere(3, 1.2);
        let s = &c.surface;
        let fixed: Vec<bool> = (0..s.num_vertices()).map(|v| vertex_node_of(&c, v) != NO_NODE).collect();
        let free = fixed.iter().filter(|&&f| !f).count();
        let cl = cluster_vertices(s, &fixed, (0.3 * free as f64).round() as usize, 7, 64);
        assert!(cl.energy.len() >= 2 && cl.swaps > 0, "{:?}", cl.energy);
        for w in cl.energy.windows(2) {
            assert!(w[1] <= w[0] * (1.0 + 1e-12), "energy rose: {:?}", cl.energy);
        }
        assert!(cl.energy.last().unwrap() < &cl.energy[0]);
        let mut size = vec![0usize; cl.num_clusters];
        for &k in &cl.cluster {
            size[k as usize] += 1;
        }
        for v in 0..s.num_vertices() {
            if fixed[v] {
                assert_eq!(size[cl.cluster[v] as usize], 1, "fixed vertex {v} shares its cluster");
            }
        }
        // free clusters: the seeds (no free island here)
        let free_clusters = (0..cl.num_clusters)
            .filter(|&k| !(0..s.num_vertices()).any(|v| fixed[v] && cl.cluster[v] as usize == k))
            .count();
        assert_eq!(free_clusters, cl.seeds);
        assert_eq!(cl.seeds, (0.3 * free as f64).round() as usize);
    }

    #[test]
    fn clusters_stay_connected() {
        let c = calc(icosphere(3, 1.0, [0.0; 3]));
        let s = &c.surface;
        let cl = cluster_vertices(s, &[], 60, 3, 64);
        let em = EdgeMap::new(s);
        // union-find over intra-cluster edges: one root per cluster
        let mut parent: Vec<usize> = (0..s.num_vertices()).collect();
        fn root(p: &mut [usize], mut x: usize) -> usize {
            while p[x] != x {
                p[x] = p[p[x]];
                x = p[x];
            }
            x
        }
        for e in em.edges() {
            let (a, b) = (e[0] as usize, e[1] as usize);
            if cl.cluster[a] == cl.cluster[b] {
                let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
                parent[ra.max(rb)] = ra.min(rb);
            }
        }
        let mut roots: Vec<(u32, usize)> =
            (0..s.num_vertices()).map(|v| (cl.cluster[v], root(&mut parent, v))).collect();
        roots.sort_unstable();
        roots.dedup();
        assert_eq!(roots.len(), cl.num_clusters, "a cluster is disconnected");
    }
}
