//! Reads a recording's `law.csv` (service/record.rs writes it): the law's internals per tick per
//! vehicle, by column name, so that a file with fewer columns (an older or a partial one) still
//! reads; a row that does not parse (a file cut off mid-line) is skipped and counted.

use std::collections::HashMap;

/// One vehicle at one tick, as far as the file has it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LawRow {
    pub t_law_s: f64,
    pub vehicle: String,
    /// Position the law used, common NED, m.
    pub p_m: Option<[f64; 3]>,
    pub thrust_n: Option<f64>,
    pub thrust_norm: Option<f64>,
    pub clamped: bool,
    pub rate_sp_radps: Option<[f64; 3]>,
    /// `Ω = ω̃ − β`, rad/s.
    pub omega_err_radps: Option<[f64; 3]>,
    pub theta_dot: Option<[f64; 3]>,
    pub xi_hat: Option<[f64; 3]>,
    /// The vehicle's reference `v_d + δ̇_j`, m/s.
    pub v_ref_mps: Option<[f64; 3]>,
    /// `δ_j(t)`, m.
    pub offset_m: Option<[f64; 3]>,
    /// `sat(d̂)`, m/s².
    pub d_comp_mps2: Option<[f64; 3]>,
}

/// What the reader kept and skipped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, utoipa::ToSchema)]
pub struct LawCounts {
    pub rows: u64,
    /// Rows without a time and a vehicle, or cut off.
    pub bad_rows: u64,
}

/// The rows of `text` in file order; an empty or headerless file has none.
pub fn read(text: &str) -> (Vec<LawRow>, LawCounts) {
    let mut lines = text.lines();
    let mut counts = LawCounts::default();
    let Some(header) = lines.next() else {
        return (Vec::new(), counts);
    };
    let col: HashMap<&str, usize> = header
        .split(',')
        .enumerate()
        .map(|(i, c)| (c.trim(), i))
        .collect();
    let (Some(&t_col), Some(&name_col)) = (col.get("t_law_s"), col.get("vehicle")) else {
        counts.bad_rows = lines.count() as u64;
        return (Vec::new(), counts);
    };
    let width = col.len();
    let mut rows = Vec::new();
    for line in lines {
        let cells: Vec<&str> = line.split(',').collect();
        let t = cells.get(t_col).and_then(|c| c.trim().parse::<f64>().ok());
        let name = cells
            .get(name_col)
            .map(|c| c.trim())
            .filter(|c| !c.is_empty());
        // A row with fewer cells than the header was cut off (the recording stopped mid-line).
        let (Some(t_law_s), Some(name), true) = (t, name, cells.len() == width) else {
            counts.bad_rows += 1;
            continue;
        };
        if !t_law_s.is_finite() {
            counts.bad_rows += 1;
            continue;
        }
        let num = |c: &str| {
            col.get(c)
                .and_then(|&i| cells.get(i))
                .and_then(|x| x.trim().parse::<f64>().ok())
                .filter(|x| x.is_finite())
        };
        let v3 = |pattern: &str| -> Option<[f64; 3]> {
            let mut out = [0.0; 3];
            for (k, axis) in ["x", "y", "z"].iter().enumerate() {
                out[k] = num(&pattern.replace("{}", axis))?;
            }
            Some(out)
        };
        rows.push(LawRow {
            t_law_s,
            vehicle: name.to_string(),
            p_m: v3("p_{}_m"),
            thrust_n: num("thrust_n"),
            thrust_norm: num("thrust_norm"),
            clamped: num("clamped").is_some_and(|c| c != 0.0),
            rate_sp_radps: v3("rate_sp_{}_radps"),
            omega_err_radps: v3("Omega_{}_radps"),
            theta_dot: v3("theta_dot_{}"),
            xi_hat: v3("xi_hat_{}"),
            v_ref_mps: v3("vd_{}_mps"),
            offset_m: v3("delta_{}_m"),
            d_comp_mps2: v3("d_comp_{}_mps2"),
        });
        counts.rows += 1;
    }
    (rows, counts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::record::LAW_CSV_HEADER;

    #[test]
    fn rows_read_by_column_name_and_a_cut_row_is_counted() {
        let n = LAW_CSV_HEADER.split(',').count();
        let cells: Vec<String> = (0..n).map(|i| format!("{}", i as f64 * 0.5)).collect();
        let mut row = cells.clone();
        row[1] = "uav1".into();
        let full = row.join(",");
        let cut = &full[..full.len() / 2];
        let text = format!("{LAW_CSV_HEADER}\n{full}\n{cut}");
        let (rows, counts) = read(&text);
        assert_eq!(
            counts,
            LawCounts {
                rows: 1,
                bad_rows: 1
            }
        );
        let r = &rows[0];
        assert_eq!(r.vehicle, "uav1");
        assert_eq!(r.t_law_s, 0.0);
        // p_x_m is the 4th column (index 3): 1.5.
        assert_eq!(r.p_m, Some([1.5, 2.0, 2.5]));
        let idx = |c: &str| LAW_CSV_HEADER.split(',').position(|h| h == c).unwrap() as f64 * 0.5;
        assert_eq!(r.thrust_norm, Some(idx("thrust_norm")));
        assert_eq!(r.offset_m.unwrap()[2], idx("delta_z_m"));
        assert!(r.clamped);
    }

    #[test]
    fn a_file_with_fewer_columns_reads_what_it_has() {
        let (rows, counts) = read("t_law_s,vehicle,thrust_norm\n1.5,uav2,0.4\n");
        assert_eq!(counts.rows, 1);
        assert_eq!(rows[0].thrust_norm, Some(0.4));
        assert_eq!(rows[0].p_m, None);
        let (rows, counts) = read("nonsense\n1,2\n");
        assert!(rows.is_empty());
        assert_eq!(counts.bad_rows, 1);
        assert!(read("").0.is_empty());
    }
}
