//! The two LQR variants the tracker can use, both on nuPlan's decoupled small-angle models:
//! longitudinal state = velocity (input acceleration); lateral state = [lateral error, heading
//! error, steering angle] (input steering rate) with, per step j,
//! `e_lat' = e_lat + v_j·dt·e_head`, `e_head' = e_head + v_j·dt·δ/L − v_j·κ_j·dt`, `δ' = δ + dt·u`.
//! The affine `−v·κ·dt` term is the curvature feed-forward.
//!
//! - [`one_step_longitudinal`] / [`one_step_lateral`]: nuPlan / NAVSIM's "one-step" LQR — the
//!   input is held constant over the whole horizon, the dynamics are compounded over it, and
//!   only the state at the horizon's end is penalised (closed form).
//! - [`riccati_first_input`]: a finite-horizon affine LQR (backward Riccati recursion) that
//!   penalises every state of the horizon and lets the input vary; the first input is applied.

/// Dense N×N matrix.
pub type M<const N: usize> = [[f64; N]; N];

fn mat_vec<const N: usize>(a: &M<N>, x: &[f64; N]) -> [f64; N] {
    std::array::from_fn(|i| (0..N).map(|j| a[i][j] * x[j]).sum())
}

fn mat_t_vec<const N: usize>(a: &M<N>, x: &[f64; N]) -> [f64; N] {
    std::array::from_fn(|i| (0..N).map(|j| a[j][i] * x[j]).sum())
}

fn dot<const N: usize>(a: &[f64; N], b: &[f64; N]) -> f64 {
    (0..N).map(|i| a[i] * b[i]).sum()
}

fn mat_mul<const N: usize>(a: &M<N>, b: &M<N>) -> M<N> {
    std::array::from_fn(|i| std::array::from_fn(|k| (0..N).map(|j| a[i][j] * b[j][k]).sum()))
}

/// Per-step lateral dynamics (A_j, b, c_j) for speed `v`, curvature `kappa`.
pub fn lateral_step(v: f64, kappa: f64, dt: f64, wheelbase: f64) -> (M<3>, [f64; 3], [f64; 3]) {
    (
        [[1.0, v * dt, 0.0], [0.0, 1.0, v * dt / wheelbase], [0.0, 0.0, 1.0]],
        [0.0, 0.0, dt],
        [0.0, -v * kappa * dt, 0.0],
    )
}

/// nuPlan's longitudinal one-step LQR: `v_N = v_0 + N·dt·a`; minimises `q(v_N − v_ref)² + r a²`.
pub fn one_step_longitudinal(v0: f64, v_ref: f64, horizon: usize, dt: f64, q: f64, r: f64) -> f64 {
    let b = horizon as f64 * dt;
    -b * q * (v0 - v_ref) / (b * q * b + r)
}

/// nuPlan's lateral one-step LQR over the per-step `(A_j, b, c_j)`: one steering rate held over
/// the horizon, cost `e_Nᵀ diag(q) e_N + r u²`, with the heading and steering entries of the
/// zero-input end state wrapped to (−π, π].
pub fn one_step_lateral(steps: &[(M<3>, [f64; 3], [f64; 3])], x0: [f64; 3], q: [f64; 3], r: f64) -> f64 {
    let mut a: M<3> = std::array::from_fn(|i| std::array::from_fn(|j| if i == j { 1.0 } else { 0.0 }));
    let mut b = [0.0; 3];
    let mut g = [0.0; 3];
    for (aj, bj, cj) in steps {
        a = mat_mul(aj, &a);
        let ab = mat_vec(aj, &b);
        b = std::array::from_fn(|i| ab[i] + bj[i]);
        let ag = mat_vec(aj, &g);
        g = std::array::from_fn(|i| ag[i] + cj[i]);
    }
    let ax = mat_vec(&a, &x0);
    let mut e: [f64; 3] = std::array::from_fn(|i| ax[i] + g[i]);
    for i in [1, 2] {
        e[i] = e[i].sin().atan2(e[i].cos());
    }
    let bq: [f64; 3] = std::array::from_fn(|i| b[i] * q[i]);
    -dot(&bq, &e) / (dot(&bq, &b) + r)
}

/// First input of the finite-horizon affine LQR `x_{j+1} = A_j x_j + b_j u_j + c_j`, cost
/// `Σ_{j=1..N} x_jᵀ diag(q) x_j + Σ_{j=0..N−1} r u_j²`, from `x_0`. Value function
/// `V_j(x) = xᵀP_j x + 2 p_jᵀx`, backward from `P_N = diag(q)`, `p_N = 0`.
pub fn riccati_first_input<const N: usize>(steps: &[(M<N>, [f64; N], [f64; N])], q: [f64; N], r: f64, x0: [f64; N]) -> f64 {
    let diag_q: M<N> = std::array::from_fn(|i| std::array::from_fn(|j| if i == j { q[i] } else { 0.0 }));
    let mut p_mat = diag_q;
    let mut p_vec = [0.0; N];
    for j in (0..steps.len()).rev() {
        let (aj, bj, cj) = &steps[j];
        let pb = mat_vec(&p_mat, bj); // P'b (P' symmetric)
        let s = r + dot(bj, &pb); // r + bᵀP'b
        let pc = mat_vec(&p_mat, cj);
        let h: [f64; N] = std::array::from_fn(|i| pc[i] + p_vec[i]); // P'c + p'
        let apb = mat_t_vec(aj, &pb); // AᵀP'b
        let bh = dot(bj, &h);
        if j == 0 {
            return -(dot(&apb, &x0) + bh) / s;
        }
        // P = Q + AᵀP'A − (AᵀP'b)(AᵀP'b)ᵀ/s ;  p = Aᵀh − (AᵀP'b)(bᵀh)/s
        let pa = mat_mul(&p_mat, aj);
        let mut next = diag_q;
        for i in 0..N {
            for k in 0..N {
                next[i][k] += (0..N).map(|m| aj[m][i] * pa[m][k]).sum::<f64>() - apb[i] * apb[k] / s;
            }
        }
        let ah = mat_t_vec(aj, &h);
        p_vec = std::array::from_fn(|i| ah[i] - apb[i] * bh / s);
        p_mat = next;
    }
    0.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_step_longitudinal_closed_form() {
        // q = 10, r = 1, B = 1 s: a = −10·(v − v_ref)/11
        let a = one_step_longitudinal(12.0, 10.0, 10, 0.1, 10.0, 1.0);
        assert!((a + 20.0 / 11.0).abs() < 1e-12);
    }

    #[test]
    fn feed_forward_holds_a_steady_turn() {
        // on a constant-curvature reference with δ = L·κ and zero errors, both variants keep u = 0
        let (v, kappa, dt, wb) = (10.0, 0.02, 0.1, 3.089);
        let steps = vec![lateral_step(v, kappa, dt, wb); 10];
        let x0 = [0.0, 0.0, (wb * kappa).atan()];
        assert!(one_step_lateral(&steps, [0.0, 0.0, wb * kappa], [1.0, 10.0, 0.0], 1.0).abs() < 1e-12);
        assert!(riccati_first_input(&steps, [1.0, 10.0, 0.0], 1.0, [0.0, 0.0, wb * kappa]).abs() < 1e-12);
        // a lateral offset to the left (positive error) is corrected by steering right
        assert!(one_step_lateral(&steps, [0.5, 0.0, x0[2]], [1.0, 10.0, 0.0], 1.0) < 0.0);
        assert!(riccati_first_input(&steps, [1.0, 10.0, 0.0], 1.0, [0.5, 0.0, x0[2]]) < 0.0);
    }

    #[test]
    fn riccati_matches_scalar_brute_force() {
        // one state, two steps: x1 = x0 + u0 + c, x2 = x1 + u1; cost q(x1² + x2²) + r(u0² + u1²)
        let (q, r, x0, c) = (2.0, 1.0, 1.0, 0.3);
        let steps = vec![([[1.0]], [1.0], [c]), ([[1.0]], [1.0], [0.0])];
        let u = riccati_first_input(&steps, [q], r, [x0]);
        // brute force over u0 with u1 optimal: u1 = −q·x1/(q + r)
        let cost = |u0: f64| {
            let x1 = x0 + u0 + c;
            let u1 = -q * x1 / (q + r);
            let x2 = x1 + u1;
            q * (x1 * x1 + x2 * x2) + r * (u0 * u0 + u1 * u1)
        };
        let best = (-4000..4000).map(|i| i as f64 * 1e-3).min_by(|a, b| cost(*a).total_cmp(&cost(*b))).unwrap();
        assert!((u - best).abs() < 2e-3, "{u} vs {best}");
    }
}
