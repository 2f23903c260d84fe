//! The formation: an undirected, connected communication graph with symmetric gains `kjk` and the
//! offsets `δ_j` (position of vehicle `j` relative to the formation centre, so `δ_jk = δ_j − δ_k`).
//!
//! Every way of building one validates everything the law relies on (symmetry, connectivity,
//! finiteness, known vehicles) and names the offending entry, so a bad formation never reaches the
//! control tick.

use std::collections::HashMap;

use nalgebra::Vector3;

/// Largest offset component accepted, m: a formation spans at most tens of kilometres, and
/// larger numbers only lose precision in `p − δ`.
pub const MAX_OFFSET_M: f64 = 1e4;
/// Largest coupling gain `kjk` accepted.
pub const MAX_GAIN: f64 = 1e6;

/// An undirected edge between two vehicles (by index) with its gain `kjk = kkj > 0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Edge {
    pub a: usize,
    pub b: usize,
    pub k: f64,
}

/// What is wrong with a formation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GraphError {
    #[error("a formation needs at least one vehicle")]
    Empty,
    #[error("{got} offsets given for {expected} vehicles")]
    OffsetCount { expected: usize, got: usize },
    #[error(
        "offset of vehicle '{vehicle}' must be finite and within ±{MAX_OFFSET_M} m: {value:?}"
    )]
    NonFiniteOffset { vehicle: String, value: [f64; 3] },
    #[error("edge {edge} names vehicle {vehicle}, but the formation has {n} vehicles (0..{n})")]
    UnknownVehicleIndex {
        edge: usize,
        vehicle: usize,
        n: usize,
    },
    #[error("unknown vehicle '{name}' in {context}; known vehicles: {known}")]
    UnknownVehicle {
        name: String,
        context: String,
        known: String,
    },
    #[error("duplicate vehicle name '{0}'")]
    DuplicateName(String),
    #[error("edge {edge} joins vehicle '{vehicle}' to itself")]
    SelfLoop { edge: usize, vehicle: String },
    #[error("edge {edge} ('{a}'-'{b}') has gain {k}; kjk must be finite and in (0, {MAX_GAIN}]")]
    BadGain {
        edge: usize,
        a: String,
        b: String,
        k: f64,
    },
    #[error("edge '{a}'-'{b}' is given twice")]
    DuplicateEdge { a: String, b: String },
    #[error("gain matrix is {rows}x{cols}; expected {n}x{n}")]
    MatrixShape { rows: usize, cols: usize, n: usize },
    #[error("gain matrix is not symmetric: k['{a}']['{b}'] = {kab} but k['{b}']['{a}'] = {kba}")]
    Asymmetric {
        a: String,
        b: String,
        kab: f64,
        kba: f64,
    },
    #[error("gain matrix entry k['{a}']['{b}'] = {k} is negative or not finite")]
    BadMatrixEntry { a: String, b: String, k: f64 },
    #[error("the graph is not connected: components {0}")]
    Disconnected(String),
}

/// A validated formation graph. Neighbour lists are stored contiguously (CSR) so that the control
/// tick walks them without indirection.
#[derive(Debug, Clone, PartialEq)]
pub struct FormationGraph {
    names: Vec<String>,
    offsets_m: Vec<Vector3<f64>>,
    edges: Vec<Edge>,
    nbr_start: Vec<usize>,
    nbr: Vec<(usize, f64)>,
}

impl FormationGraph {
    /// Builds a graph from vehicle names, offsets `δ_j` (m, common NED frame) and undirected
    /// edges by index. A single vehicle needs no edge; two or more must be connected.
    pub fn new(
        names: Vec<String>,
        offsets_m: Vec<Vector3<f64>>,
        edges: Vec<Edge>,
    ) -> Result<Self, GraphError> {
        let n = names.len();
        if n == 0 {
            return Err(GraphError::Empty);
        }
        let mut seen = HashMap::new();
        for (i, name) in names.iter().enumerate() {
            if seen.insert(name.as_str(), i).is_some() {
                return Err(GraphError::DuplicateName(name.clone()));
            }
        }
        check_offsets(&names, &offsets_m)?;
        let mut pairs = HashMap::new();
        for (i, e) in edges.iter().enumerate() {
            for v in [e.a, e.b] {
                if v >= n {
                    return Err(GraphError::UnknownVehicleIndex {
                        edge: i,
                        vehicle: v,
                        n,
                    });
                }
            }
            if e.a == e.b {
                return Err(GraphError::SelfLoop {
                    edge: i,
                    vehicle: names[e.a].clone(),
                });
            }
            if !(e.k.is_finite() && e.k > 0.0 && e.k <= MAX_GAIN) {
                return Err(GraphError::BadGain {
                    edge: i,
                    a: names[e.a].clone(),
                    b: names[e.b].clone(),
                    k: e.k,
                });
            }
            if pairs.insert((e.a.min(e.b), e.a.max(e.b)), i).is_some() {
                return Err(GraphError::DuplicateEdge {
                    a: names[e.a].clone(),
                    b: names[e.b].clone(),
                });
            }
        }
        let mut lists: Vec<Vec<(usize, f64)>> = vec![Vec::new(); n];
        for e in &edges {
            lists[e.a].push((e.b, e.k));
            lists[e.b].push((e.a, e.k));
        }
        let mut nbr_start = Vec::with_capacity(n + 1);
        let mut nbr = Vec::with_capacity(2 * edges.len());
        for mut l in lists {
            l.sort_by_key(|&(k, _)| k);
            nbr_start.push(nbr.len());
            nbr.extend(l);
        }
        nbr_start.push(nbr.len());
        let graph = Self {
            names,
            offsets_m,
            edges,
            nbr_start,
            nbr,
        };
        let comps = graph.components(&vec![true; n]);
        if comps.len() > 1 {
            return Err(GraphError::Disconnected(graph.describe_components(&comps)));
        }
        Ok(graph)
    }

    /// Builds a graph from vehicle names, offsets by name and edges `(name, name, kjk)`; an
    /// unknown name is reported with the list of known ones.
    pub fn from_named(
        names: Vec<String>,
        offsets_m: &[(String, Vector3<f64>)],
        edges: &[(String, String, f64)],
    ) -> Result<Self, GraphError> {
        let index: HashMap<&str, usize> = names
            .iter()
            .enumerate()
            .map(|(i, s)| (s.as_str(), i))
            .collect();
        let lookup = |name: &str, context: String| {
            index
                .get(name)
                .copied()
                .ok_or_else(|| GraphError::UnknownVehicle {
                    name: name.to_string(),
                    context,
                    known: names.join(", "),
                })
        };
        let mut offs = vec![None; names.len()];
        for (name, d) in offsets_m {
            let i = lookup(name, "offsets".into())?;
            offs[i] = Some(*d);
        }
        let got = offs.iter().filter(|o| o.is_some()).count();
        if got != names.len() {
            return Err(GraphError::OffsetCount {
                expected: names.len(),
                got,
            });
        }
        let offsets: Vec<Vector3<f64>> = offs.into_iter().map(|o| o.unwrap_or_default()).collect();
        let mut es = Vec::with_capacity(edges.len());
        for (i, (a, b, k)) in edges.iter().enumerate() {
            es.push(Edge {
                a: lookup(a, format!("edge {i}"))?,
                b: lookup(b, format!("edge {i}"))?,
                k: *k,
            });
        }
        Self::new(names, offsets, es)
    }

    /// Builds a graph from a full symmetric gain matrix (`K[j][k] = kjk`, zero for no edge).
    pub fn from_matrix(
        names: Vec<String>,
        offsets_m: Vec<Vector3<f64>>,
        k: &[Vec<f64>],
    ) -> Result<Self, GraphError> {
        let n = names.len();
        if k.len() != n || k.iter().any(|r| r.len() != n) {
            return Err(GraphError::MatrixShape {
                rows: k.len(),
                cols: k.first().map_or(0, |r| r.len()),
                n,
            });
        }
        let mut edges = Vec::new();
        for a in 0..n {
            for b in 0..n {
                let kab = k[a][b];
                if !(kab.is_finite() && kab >= 0.0) {
                    return Err(GraphError::BadMatrixEntry {
                        a: names[a].clone(),
                        b: names[b].clone(),
                        k: kab,
                    });
                }
                if kab != k[b][a] {
                    return Err(GraphError::Asymmetric {
                        a: names[a].clone(),
                        b: names[b].clone(),
                        kab,
                        kba: k[b][a],
                    });
                }
                if a == b && kab != 0.0 {
                    return Err(GraphError::SelfLoop {
                        edge: a,
                        vehicle: names[a].clone(),
                    });
                }
                if b > a && kab > 0.0 {
                    edges.push(Edge { a, b, k: kab });
                }
            }
        }
        Self::new(names, offsets_m, edges)
    }

    /// Replaces the offsets `δ_j` (they may change in one step: `F` stays bounded by (15)).
    pub fn set_offsets(&mut self, offsets_m: Vec<Vector3<f64>>) -> Result<(), GraphError> {
        check_offsets(&self.names, &offsets_m)?;
        self.offsets_m = offsets_m;
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.names.len()
    }

    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    pub fn names(&self) -> &[String] {
        &self.names
    }

    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }

    pub fn edges(&self) -> &[Edge] {
        &self.edges
    }

    /// `δ_j`.
    pub fn offset(&self, j: usize) -> &Vector3<f64> {
        &self.offsets_m[j]
    }

    pub fn offsets(&self) -> &[Vector3<f64>] {
        &self.offsets_m
    }

    /// `δ_jk = δ_j − δ_k`.
    pub fn delta_jk(&self, j: usize, k: usize) -> Vector3<f64> {
        self.offsets_m[j] - self.offsets_m[k]
    }

    /// Neighbours of `j` with their gains `kjk`.
    #[inline]
    pub fn neighbours(&self, j: usize) -> &[(usize, f64)] {
        &self.nbr[self.nbr_start[j]..self.nbr_start[j + 1]]
    }

    /// Connected components among the vehicles with `active[j]`, each sorted, in order of their
    /// smallest member.
    pub fn components(&self, active: &[bool]) -> Vec<Vec<usize>> {
        let n = self.len();
        let mut comp = vec![usize::MAX; n];
        let mut out = Vec::new();
        for start in 0..n {
            if !active[start] || comp[start] != usize::MAX {
                continue;
            }
            let id = out.len();
            let mut members = vec![start];
            comp[start] = id;
            let mut i = 0;
            while i < members.len() {
                let j = members[i];
                for &(k, _) in self.neighbours(j) {
                    if active[k] && comp[k] == usize::MAX {
                        comp[k] = id;
                        members.push(k);
                    }
                }
                i += 1;
            }
            members.sort_unstable();
            out.push(members);
        }
        out
    }

    /// `{a, b} {c}` with vehicle names, for messages.
    pub fn describe_components(&self, comps: &[Vec<usize>]) -> String {
        comps
            .iter()
            .map(|c| {
                let names: Vec<&str> = c.iter().map(|&i| self.names[i].as_str()).collect();
                format!("{{{}}}", names.join(", "))
            })
            .collect::<Vec<_>>()
            .join(" ")
    }

    /// The largest number of neighbours any vehicle has.
    pub fn max_degree(&self) -> usize {
        (0..self.len())
            .map(|j| self.neighbours(j).len())
            .max()
            .unwrap_or(0)
    }
}

fn check_offsets(names: &[String], offsets_m: &[Vector3<f64>]) -> Result<(), GraphError> {
    if offsets_m.len() != names.len() {
        return Err(GraphError::OffsetCount {
            expected: names.len(),
            got: offsets_m.len(),
        });
    }
    for (name, d) in names.iter().zip(offsets_m) {
        if !d.iter().all(|x| x.is_finite() && x.abs() <= MAX_OFFSET_M) {
            return Err(GraphError::NonFiniteOffset {
                vehicle: name.clone(),
                value: [d.x, d.y, d.z],
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(n: usize) -> Vec<String> {
        (1..=n).map(|i| format!("uav{i}")).collect()
    }

    fn square() -> Vec<Vector3<f64>> {
        vec![
            Vector3::new(2.0, 2.0, 0.0),
            Vector3::new(-2.0, 2.0, 0.0),
            Vector3::new(-2.0, -2.0, 0.0),
            Vector3::new(2.0, -2.0, 0.0),
        ]
    }

    fn paper_edges() -> Vec<Edge> {
        [(0, 1), (0, 2), (1, 2), (1, 3)]
            .iter()
            .map(|&(a, b)| Edge { a, b, k: 3.0 })
            .collect()
    }

    #[test]
    fn paper_graph_is_accepted_and_symmetric() {
        let g = FormationGraph::new(names(4), square(), paper_edges()).unwrap();
        assert_eq!(g.neighbours(1), &[(0, 3.0), (2, 3.0), (3, 3.0)]);
        assert_eq!(g.neighbours(3), &[(1, 3.0)]);
        for j in 0..4 {
            for &(k, kjk) in g.neighbours(j) {
                assert!(g.neighbours(k).contains(&(j, kjk)));
            }
        }
        assert_eq!(g.delta_jk(0, 2), Vector3::new(4.0, 4.0, 0.0));
        assert_eq!(g.max_degree(), 3);
    }

    #[test]
    fn asymmetric_matrix_is_refused_with_the_entries() {
        let mut k = vec![vec![0.0; 3]; 3];
        k[0][1] = 3.0;
        k[1][0] = 2.0;
        k[1][2] = 1.0;
        k[2][1] = 1.0;
        let err = FormationGraph::from_matrix(names(3), square()[..3].to_vec(), &k).unwrap_err();
        assert_eq!(
            err,
            GraphError::Asymmetric {
                a: "uav1".into(),
                b: "uav2".into(),
                kab: 3.0,
                kba: 2.0
            }
        );
    }

    #[test]
    fn disconnected_graph_is_refused_with_its_components() {
        let edges = vec![Edge { a: 0, b: 1, k: 1.0 }, Edge { a: 2, b: 3, k: 1.0 }];
        let err = FormationGraph::new(names(4), square(), edges).unwrap_err();
        assert_eq!(
            err,
            GraphError::Disconnected("{uav1, uav2} {uav3, uav4}".into())
        );
    }

    #[test]
    fn bad_inputs_are_refused_precisely() {
        let mut offs = square();
        offs[2].y = f64::NAN;
        assert!(matches!(
            FormationGraph::new(names(4), offs, paper_edges()),
            Err(GraphError::NonFiniteOffset { vehicle, .. }) if vehicle == "uav3"
        ));
        let mut e = paper_edges();
        e[1].b = 7;
        assert_eq!(
            FormationGraph::new(names(4), square(), e).unwrap_err(),
            GraphError::UnknownVehicleIndex {
                edge: 1,
                vehicle: 7,
                n: 4
            }
        );
        let mut e = paper_edges();
        e[0].k = f64::INFINITY;
        assert!(matches!(
            FormationGraph::new(names(4), square(), e),
            Err(GraphError::BadGain { edge: 0, .. })
        ));
        let mut e = paper_edges();
        e.push(Edge { a: 1, b: 0, k: 3.0 });
        assert!(matches!(
            FormationGraph::new(names(4), square(), e),
            Err(GraphError::DuplicateEdge { .. })
        ));
        let e = vec![Edge { a: 2, b: 2, k: 1.0 }];
        assert!(matches!(
            FormationGraph::new(names(4), square(), e),
            Err(GraphError::SelfLoop { .. })
        ));
        assert_eq!(
            FormationGraph::new(names(4), square()[..3].to_vec(), paper_edges()).unwrap_err(),
            GraphError::OffsetCount {
                expected: 4,
                got: 3
            }
        );
        assert_eq!(
            FormationGraph::new(vec![], vec![], vec![]).unwrap_err(),
            GraphError::Empty
        );
    }

    #[test]
    fn unknown_vehicle_name_is_reported_with_the_known_ones() {
        let offs: Vec<(String, Vector3<f64>)> = names(2).into_iter().zip(square()).collect();
        let err =
            FormationGraph::from_named(names(2), &offs, &[("uav1".into(), "uav9".into(), 1.0)])
                .unwrap_err();
        assert_eq!(
            err.to_string(),
            "unknown vehicle 'uav9' in edge 0; known vehicles: uav1, uav2"
        );
    }

    #[test]
    fn components_follow_the_active_mask() {
        let g = FormationGraph::new(names(4), square(), paper_edges()).unwrap();
        // Losing vehicle 2 (index 1) isolates vehicle 4.
        let comps = g.components(&[true, false, true, true]);
        assert_eq!(comps, vec![vec![0, 2], vec![3]]);
        assert_eq!(g.components(&[true; 4]), vec![vec![0, 1, 2, 3]]);
    }

    #[test]
    fn single_vehicle_needs_no_edge() {
        let g = FormationGraph::new(names(1), vec![Vector3::zeros()], vec![]).unwrap();
        assert_eq!(g.len(), 1);
        assert!(g.neighbours(0).is_empty());
    }
}
