//! Random cases for the law's bit-for-bit tests (`gcs/law/tests/vehicle_step.rs`,
//! `gcs/tests/law_parallel.rs`): deterministic numbers from a seed, and random connected
//! formation graphs. A seed shrinks and replays where a strategy per entry would not.

use gcs_law::{Edge, FormationGraph};
use nalgebra::Vector3;

pub struct Lcg(pub u64);

impl Lcg {
    pub fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64) / ((1u64 << 53) as f64)
    }
    /// Uniform in `(-a, a)`.
    pub fn sym(&mut self, a: f64) -> f64 {
        (2.0 * self.next() - 1.0) * a
    }
    pub fn v3(&mut self, a: f64) -> Vector3<f64> {
        Vector3::new(self.sym(a), self.sym(a), self.sym(a))
    }
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next() * n as f64) as usize).min(n - 1)
    }
}

/// A random connected graph of `n` vehicles: a random spanning tree plus up to `chords` random
/// chords, edge weights in `(0.1, 0.1 + k_span)`, offsets uniform within `±offset_m` per axis.
pub fn graph(
    n: usize,
    chords: usize,
    k_span: f64,
    offset_m: [f64; 3],
    rng: &mut Lcg,
) -> FormationGraph {
    let mut edges = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for i in 1..n {
        let j = rng.below(i);
        seen.insert((j, i));
        edges.push(Edge {
            a: i,
            b: j,
            k: 0.1 + k_span * rng.next(),
        });
    }
    for _ in 0..chords {
        let (a, b) = (rng.below(n), rng.below(n));
        if a != b && seen.insert((a.min(b), a.max(b))) {
            edges.push(Edge {
                a,
                b,
                k: 0.1 + k_span * rng.next(),
            });
        }
    }
    let names = (0..n).map(|i| format!("v{i}")).collect();
    let offsets = (0..n)
        .map(|_| {
            let x = rng.sym(offset_m[0]);
            let y = rng.sym(offset_m[1]);
            Vector3::new(x, y, rng.sym(offset_m[2]))
        })
        .collect();
    FormationGraph::new(names, offsets, edges).unwrap()
}
