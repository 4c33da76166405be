//! Savitzky–Golay filtering, matching `scipy.signal.savgol_filter(..., mode="interp")`, which
//! nuPlan's comfort metrics use.
//!
//! scipy's behaviour, reproduced exactly:
//! - interior samples: least-squares polynomial over a sliding window, evaluated at the window
//!   position `window/2` (odd window: the centre sample). For an EVEN window the convolution puts
//!   samples `i − w/2 + 1 … i + w/2` under output `i` and evaluates at the window's midpoint, so
//!   the output is the fit at `i + 0.5` — a half-sample lead that scipy has too;
//! - the first and last `window/2` samples: one polynomial fitted to the first (last) `window`
//!   samples, evaluated at each of those positions ("interp" edge mode);
//! - derivatives are divided by `delta^deriv`.

use anyhow::{bail, Result};

use super::linalg::solve;

/// Weights `w` such that `Σ_j w[j]·y[j]` is the `deriv`-th derivative, at window position `pos`
/// (samples `0 … window−1`, unit spacing), of the least-squares polynomial of order `poly`.
fn weights(window: usize, poly: usize, deriv: usize, pos: f64) -> Result<Vec<f64>> {
    let n = poly + 1;
    // Normal matrix (AᵀA) of the Vandermonde design A[j][m] = (j − pos)^m.
    let mut ata = vec![vec![0.0; n]; n];
    for j in 0..window {
        let x = j as f64 - pos;
        for (a, row) in ata.iter_mut().enumerate() {
            for (b, v) in row.iter_mut().enumerate() {
                *v += x.powi((a + b) as i32);
            }
        }
    }
    // The derivative at x = 0 is deriv!·c_deriv; c = (AᵀA)⁻¹Aᵀy, so w = deriv!·e_derivᵀ(AᵀA)⁻¹Aᵀ.
    let mut unit = vec![0.0; n];
    unit[deriv] = (1..=deriv).product::<usize>() as f64;
    let g = solve(ata, unit)?; // (AᵀA) symmetric: row deriv of its inverse = solve(AᵀA, e)
    Ok((0..window)
        .map(|j| {
            let x = j as f64 - pos;
            (0..n).map(|m| g[m] * x.powi(m as i32)).sum()
        })
        .collect())
}

/// Savitzky–Golay filter of `y` (scipy's `savgol_filter(y, window, poly, deriv, delta,
/// mode="interp")`), with `window` first clipped to `y.len()` as nuPlan does.
pub fn savgol(y: &[f64], window: usize, poly: usize, deriv: usize, delta: f64) -> Result<Vec<f64>> {
    let n = y.len();
    let w = window.min(n);
    if poly >= w {
        bail!("Savitzky–Golay: polynomial order {poly} needs a window > {poly}, got {w} (series of {n})");
    }
    if deriv > poly {
        return Ok(vec![0.0; n]);
    }
    if delta.is_nan() || delta <= 0.0 {
        bail!("Savitzky–Golay: sample spacing must be > 0, got {delta}");
    }
    let scale = delta.powi(deriv as i32);
    let half = w / 2;
    let even = w.is_multiple_of(2);
    let mut out = vec![0.0; n];

    // Interior, as scipy's convolution (see the module doc for the even-window offset).
    let centre = if even { half as f64 - 0.5 } else { half as f64 };
    let interior = weights(w, poly, deriv, centre)?;
    let lead = if even { half - 1 } else { half };
    for (i, o) in out.iter_mut().enumerate().take(n - half).skip(half) {
        let start = i - lead;
        *o = interior.iter().zip(&y[start..start + w]).map(|(a, b)| a * b).sum::<f64>() / scale;
    }

    // Edges: one fit over the first / last `w` samples, evaluated at each edge position.
    for k in 0..half {
        let wl = weights(w, poly, deriv, k as f64)?;
        out[k] = wl.iter().zip(&y[..w]).map(|(a, b)| a * b).sum::<f64>() / scale;
        let pos = w - half + k; // position inside the last window
        let wr = weights(w, poly, deriv, pos as f64)?;
        out[n - half + k] = wr.iter().zip(&y[n - w..]).map(|(a, b)| a * b).sum::<f64>() / scale;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f64], b: &[f64], tol: f64) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() < tol, "index {i}: {x} vs {y}");
        }
    }

    #[test]
    fn derivative_of_quadratic_is_exact() {
        let dt = 0.1;
        let t: Vec<f64> = (0..41).map(|k| k as f64 * dt).collect();
        let y: Vec<f64> = t.iter().map(|t| 3.0 * t * t - 2.0 * t + 1.0).collect();
        let dy: Vec<f64> = t.iter().map(|t| 6.0 * t - 2.0).collect();
        for window in [5, 8, 15, 41, 100] {
            // Odd windows and edges are exact at the sample; an even window's interior leads by
            // half a sample (scipy), i.e. the derivative at t + dt/2.
            let d1 = savgol(&y, window, 2, 1, dt).unwrap();
            let w = window.min(41);
            let shift = |k: usize| if w % 2 == 0 && k >= w / 2 && k < 41 - w / 2 { 0.5 * dt } else { 0.0 };
            let expect: Vec<f64> = (0..41).map(|k| dy[k] + 6.0 * shift(k)).collect();
            close(&d1, &expect, 1e-9);
            close(&savgol(&y, window, 2, 2, dt).unwrap(), &[6.0; 41], 1e-7);
            close(&savgol(&y, window, 3, 2, dt).unwrap(), &[6.0; 41], 1e-6);
        }
        close(&savgol(&y, 15, 2, 0, dt).unwrap(), &y, 1e-9);
    }

    #[test]
    fn matches_scipy() {
        // Reference values from scipy 1.17.1: y = 0.01·i³, i = 0 … 11.
        let y: Vec<f64> = (0..12).map(|i| 0.01 * (i as f64).powi(3)).collect();
        let smooth8 = [
            0.105, -0.065, -0.025, 0.225, 0.91125, 1.66375, 2.74625, 4.21875, 5.165, 7.395, 10.075,
            13.205,
        ];
        close(&savgol(&y, 8, 2, 0, 1.0).unwrap(), &smooth8, 1e-9);
        let d7 = [-2.0, -0.2, 1.6, 3.4, 5.5, 8.2, 11.5, 15.4, 19.9, 24.7, 29.5, 34.3];
        close(&savgol(&y, 7, 2, 1, 0.1).unwrap(), &d7, 1e-9);
    }

    #[test]
    fn rejects_bad_orders() {
        assert!(savgol(&[1.0, 2.0], 15, 2, 1, 0.1).is_err());
        assert!(savgol(&[1.0, 2.0, 3.0], 3, 2, 1, 0.0).is_err());
    }
}
