//! A dense linear solve for the small least-squares problems of this module (Savitzky–Golay
//! weights, the tracker's velocity / curvature fits). Sizes stay below ~50 unknowns.

use anyhow::{bail, Result};

/// Solves `m · x = rhs` by Gaussian elimination with partial pivoting (`m` square, row-major).
pub fn solve(mut m: Vec<Vec<f64>>, mut rhs: Vec<f64>) -> Result<Vec<f64>> {
    let n = rhs.len();
    if m.len() != n || m.iter().any(|row| row.len() != n) {
        bail!("linear solve: matrix is not {n}×{n}");
    }
    let scale = m.iter().flatten().fold(0.0f64, |a, v| a.max(v.abs())).max(f64::MIN_POSITIVE);
    for col in 0..n {
        let pivot = (col..n).max_by(|&a, &b| m[a][col].abs().total_cmp(&m[b][col].abs())).unwrap_or(col);
        if m[pivot][col].abs() <= 1e-14 * scale {
            bail!("linear solve: matrix is singular (column {col})");
        }
        m.swap(col, pivot);
        rhs.swap(col, pivot);
        for row in col + 1..n {
            let f = m[row][col] / m[col][col];
            if f == 0.0 {
                continue;
            }
            let (top, bottom) = m.split_at_mut(row);
            for (dst, src) in bottom[0][col..].iter_mut().zip(&top[col][col..]) {
                *dst -= f * src;
            }
            rhs[row] -= f * rhs[col];
        }
    }
    let mut x = vec![0.0; n];
    for row in (0..n).rev() {
        let s: f64 = (row + 1..n).map(|k| m[row][k] * x[k]).sum();
        x[row] = (rhs[row] - s) / m[row][row];
    }
    Ok(x)
}

/// Minimises `‖y − A·x‖² + xᵀ·P·x` (`A` given by columns, `P` symmetric): solves
/// `(AᵀA + P)·x = Aᵀy`.
pub fn regularised_least_squares(a_cols: &[Vec<f64>], y: &[f64], p: &[Vec<f64>]) -> Result<Vec<f64>> {
    let n = a_cols.len();
    let dot = |u: &[f64], v: &[f64]| u.iter().zip(v).map(|(a, b)| a * b).sum::<f64>();
    let normal: Vec<Vec<f64>> =
        (0..n).map(|i| (0..n).map(|j| dot(&a_cols[i], &a_cols[j]) + p[i][j]).collect()).collect();
    let rhs: Vec<f64> = a_cols.iter().map(|c| dot(c, y)).collect();
    solve(normal, rhs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solves_and_detects_singularity() {
        let x = solve(vec![vec![0.0, 2.0], vec![3.0, 1.0]], vec![4.0, 5.0]).unwrap();
        assert!((x[0] - 1.0).abs() < 1e-12 && (x[1] - 2.0).abs() < 1e-12);
        assert!(solve(vec![vec![1.0, 2.0], vec![2.0, 4.0]], vec![1.0, 2.0]).is_err());
        // a line fit y = 1 + 2t through exact data, no regularisation
        let t = [0.0, 1.0, 2.0, 3.0];
        let cols = vec![vec![1.0; 4], t.to_vec()];
        let y: Vec<f64> = t.iter().map(|t| 1.0 + 2.0 * t).collect();
        let fit = regularised_least_squares(&cols, &y, &[vec![0.0; 2], vec![0.0; 2]]).unwrap();
        assert!((fit[0] - 1.0).abs() < 1e-12 && (fit[1] - 2.0).abs() < 1e-12);
    }
}
