//! Formation presets: slot positions for `n` vehicles with a given spacing, horizontal (NED
//! z = 0) and centred on the origin, so that a caller can put them where the formation is.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

type V3 = Vector3<f64>;

/// A named formation shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// Evenly spaced on the perimeter of a square (the corners for four vehicles).
    Square,
    /// A line along east.
    Line,
    /// A V opening backwards (south) from a leader, arms at 45°.
    Wedge,
    /// Evenly spaced on a circle, neighbours `spacing` apart.
    Circle,
    /// Rows of ⌈√n⌉ along east, rows stacked southwards.
    Grid,
}

impl Preset {
    pub const ALL: [Preset; 5] = [
        Preset::Square,
        Preset::Line,
        Preset::Wedge,
        Preset::Circle,
        Preset::Grid,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Preset::Square => "square",
            Preset::Line => "line",
            Preset::Wedge => "wedge",
            Preset::Circle => "circle",
            Preset::Grid => "grid",
        }
    }

    /// `n` slots with neighbours `spacing_m` apart, centred on the origin.
    pub fn slots(self, n: usize, spacing_m: f64) -> Vec<V3> {
        let s = spacing_m;
        let mut pts: Vec<V3> = match self {
            Preset::Line => (0..n).map(|i| V3::new(0.0, i as f64 * s, 0.0)).collect(),
            Preset::Grid => {
                let cols = (n as f64).sqrt().ceil().max(1.0) as usize;
                (0..n)
                    .map(|i| V3::new(-((i / cols) as f64) * s, (i % cols) as f64 * s, 0.0))
                    .collect()
            }
            Preset::Circle => {
                if n < 2 {
                    vec![V3::zeros(); n]
                } else {
                    let r = s / (2.0 * (std::f64::consts::PI / n as f64).sin());
                    (0..n)
                        .map(|i| {
                            let a = 2.0 * std::f64::consts::PI * i as f64 / n as f64;
                            V3::new(r * a.cos(), r * a.sin(), 0.0)
                        })
                        .collect()
                }
            }
            Preset::Wedge => {
                let arm = s / std::f64::consts::SQRT_2;
                (0..n)
                    .map(|i| {
                        let k = i.div_ceil(2) as f64;
                        let side = if i % 2 == 1 { 1.0 } else { -1.0 };
                        V3::new(-k * arm, side * k * arm, 0.0)
                    })
                    .collect()
            }
            Preset::Square => square_perimeter(n, s),
        };
        let c = pts.iter().fold(V3::zeros(), |a, p| a + p) / n.max(1) as f64;
        for p in &mut pts {
            *p -= c;
        }
        pts
    }
}

/// `n` points on the perimeter of a square whose sides hold `k = ⌈n/4⌉` steps of `spacing`,
/// filled corner first and then along the sides (four vehicles sit on the corners). Every two
/// perimeter points of that lattice are at least `spacing` apart.
fn square_perimeter(n: usize, spacing: f64) -> Vec<V3> {
    let k = n.div_ceil(4).max(1);
    let side = k as f64 * spacing;
    let corners = [
        V3::new(side / 2.0, -side / 2.0, 0.0),
        V3::new(side / 2.0, side / 2.0, 0.0),
        V3::new(-side / 2.0, side / 2.0, 0.0),
        V3::new(-side / 2.0, -side / 2.0, 0.0),
    ];
    // Position i: side i % 4, step i / 4 along it, so the corners come first.
    (0..n)
        .map(|i| {
            let (edge, step) = (i % 4, i / 4);
            let (a, b) = (corners[edge], corners[(edge + 1) % 4]);
            a + (b - a) * (step as f64 / k as f64)
        })
        .collect()
}

/// The smallest distance between two of `pts` (`None` for fewer than two).
pub fn min_pair_distance(pts: &[V3]) -> Option<f64> {
    let mut best: Option<f64> = None;
    for (i, a) in pts.iter().enumerate() {
        for b in &pts[i + 1..] {
            let d = (a - b).norm();
            best = Some(best.map_or(d, |x| x.min(d)));
        }
    }
    best
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| {
                format!("unknown preset '{s}': expected square, line, wedge, circle or grid")
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_keeps_neighbours_at_the_spacing_and_is_centred() {
        for p in Preset::ALL {
            for n in [1usize, 2, 3, 4, 5, 8, 9, 16, 100] {
                let pts = p.slots(n, 3.0);
                assert_eq!(pts.len(), n);
                let c = pts.iter().fold(V3::zeros(), |a, x| a + x) / n as f64;
                assert!(c.norm() < 1e-9, "{p:?} {n} not centred");
                assert!(pts.iter().all(|x| x.z == 0.0));
                if n >= 2 {
                    let d = min_pair_distance(&pts).unwrap();
                    assert!(d > 3.0 - 1e-9, "{p:?} n={n}: closest pair {d}");
                }
            }
        }
        let sq = Preset::Square.slots(4, 4.0);
        for x in &sq {
            assert!((x.x.abs() - 2.0).abs() < 1e-12 && (x.y.abs() - 2.0).abs() < 1e-12);
        }
        assert_eq!("line".parse::<Preset>(), Ok(Preset::Line));
        assert!("hexagon".parse::<Preset>().is_err());
    }
}
