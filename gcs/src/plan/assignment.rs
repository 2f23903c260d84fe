//! Which vehicle takes which slot of a new formation: the assignment that minimises the sum of
//! squared displacements. For synchronised straight-line moves (every vehicle blends along the
//! same smoothstep), this assignment keeps paths from crossing when the start and goal slots are
//! themselves well separated (Turpin, Michael and Kumar, "CAPT: Concurrent assignment and
//! planning of trajectories for multiple robots", IJRR 2014).
//!
//! The Hungarian method (shortest augmenting paths with potentials), O(n³).

use nalgebra::Vector3;

/// `slot[j]` for every vehicle `j`: the permutation minimising `Σ ‖from_j − to_slot[j]‖²`.
pub fn min_squared_displacement(from: &[Vector3<f64>], to: &[Vector3<f64>]) -> Vec<usize> {
    let n = from.len();
    assert_eq!(n, to.len(), "one slot per vehicle");
    let cost = |j: usize, s: usize| (from[j] - to[s]).norm_squared();
    hungarian(n, cost)
}

/// Minimum-cost perfect matching of rows to columns of an `n × n` cost; returns the column of
/// each row.
fn hungarian(n: usize, cost: impl Fn(usize, usize) -> f64) -> Vec<usize> {
    if n == 0 {
        return Vec::new();
    }
    // 1-based arrays with a virtual column 0, as in the classic formulation.
    let mut u = vec![0.0; n + 1];
    let mut v = vec![0.0; n + 1];
    let mut row_of_col = vec![0usize; n + 1];
    let mut way = vec![0usize; n + 1];
    let mut min_to = vec![0.0f64; n + 1];
    let mut used = vec![false; n + 1];
    for row in 1..=n {
        row_of_col[0] = row;
        let mut col0 = 0;
        min_to.fill(f64::INFINITY);
        used.fill(false);
        loop {
            used[col0] = true;
            let r0 = row_of_col[col0];
            let mut delta = f64::INFINITY;
            let mut col1 = 0;
            for c in 1..=n {
                if used[c] {
                    continue;
                }
                let cur = cost(r0 - 1, c - 1) - u[r0] - v[c];
                if cur < min_to[c] {
                    min_to[c] = cur;
                    way[c] = col0;
                }
                if min_to[c] < delta {
                    delta = min_to[c];
                    col1 = c;
                }
            }
            for c in 0..=n {
                if used[c] {
                    u[row_of_col[c]] += delta;
                    v[c] -= delta;
                } else {
                    min_to[c] -= delta;
                }
            }
            col0 = col1;
            if row_of_col[col0] == 0 {
                break;
            }
        }
        loop {
            let c1 = way[col0];
            row_of_col[col0] = row_of_col[c1];
            col0 = c1;
            if col0 == 0 {
                break;
            }
        }
    }
    let mut col_of_row = vec![0; n];
    for c in 1..=n {
        col_of_row[row_of_col[c] - 1] = c - 1;
    }
    col_of_row
}

#[cfg(test)]
mod tests {
    use super::*;

    type V3 = Vector3<f64>;

    fn total(from: &[V3], to: &[V3], a: &[usize]) -> f64 {
        a.iter()
            .enumerate()
            .map(|(j, &s)| (from[j] - to[s]).norm_squared())
            .sum()
    }

    fn permutations(n: usize) -> Vec<Vec<usize>> {
        if n == 0 {
            return vec![vec![]];
        }
        let mut out = Vec::new();
        for p in permutations(n - 1) {
            for i in 0..=p.len() {
                let mut q = p.clone();
                q.insert(i, n - 1);
                out.push(q);
            }
        }
        out
    }

    #[test]
    fn matches_brute_force_on_small_random_cases() {
        let mut seed = 7u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 * 10.0 - 5.0
        };
        for n in 1..=6 {
            for _ in 0..20 {
                let from: Vec<V3> = (0..n).map(|_| V3::new(rnd(), rnd(), rnd())).collect();
                let to: Vec<V3> = (0..n).map(|_| V3::new(rnd(), rnd(), rnd())).collect();
                let a = min_squared_displacement(&from, &to);
                let mut seen = a.clone();
                seen.sort();
                assert_eq!(seen, (0..n).collect::<Vec<_>>(), "a permutation");
                let best = permutations(n)
                    .iter()
                    .map(|p| total(&from, &to, p))
                    .fold(f64::INFINITY, f64::min);
                assert!((total(&from, &to, &a) - best).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn identical_sets_are_assigned_in_place() {
        let pts: Vec<V3> = (0..50)
            .map(|i| V3::new(i as f64, (i * i % 7) as f64, 0.0))
            .collect();
        let mut shuffled = pts.clone();
        shuffled.reverse();
        let a = min_squared_displacement(&pts, &shuffled);
        for (j, &s) in a.iter().enumerate() {
            assert_eq!(shuffled[s], pts[j]);
        }
    }
}
