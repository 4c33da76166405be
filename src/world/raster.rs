//! Rasterisation primitives: scanline polygon fill (even–odd, any simple polygon) sampled at
//! pixel centres, and near-plane clipping of camera-space polygons.

/// Calls `put(x, y)` for every pixel whose centre lies inside the polygon `pts` (pixel
/// coordinates), clipped to a `width × height` image.
pub fn fill_polygon(pts: &[(f64, f64)], width: u32, height: u32, mut put: impl FnMut(u32, u32)) {
    if pts.len() < 3 {
        return;
    }
    let (mut y_min, mut y_max) = (f64::MAX, f64::MIN);
    for &(_, y) in pts {
        y_min = y_min.min(y);
        y_max = y_max.max(y);
    }
    if !y_min.is_finite() || !y_max.is_finite() {
        return;
    }
    let row0 = (y_min - 0.5).ceil().max(0.0) as i64;
    let row1 = ((y_max - 0.5).floor() as i64).min(height as i64 - 1);
    let mut xs: Vec<f64> = Vec::with_capacity(8);
    for row in row0..=row1 {
        let yc = row as f64 + 0.5;
        xs.clear();
        for i in 0..pts.len() {
            let (x0, y0) = pts[i];
            let (x1, y1) = pts[(i + 1) % pts.len()];
            // Half-open rule on y avoids double-counting shared vertices.
            if (y0 <= yc && y1 > yc) || (y1 <= yc && y0 > yc) {
                xs.push(x0 + (yc - y0) / (y1 - y0) * (x1 - x0));
            }
        }
        xs.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
        for pair in xs.chunks_exact(2) {
            let c0 = (pair[0] - 0.5).ceil().max(0.0) as i64;
            let c1 = ((pair[1] - 0.5).floor() as i64).min(width as i64 - 1);
            for col in c0..=c1 {
                put(col as u32, row as u32);
            }
        }
    }
}

/// Clips a camera-space polygon (z forward) to `z ≥ near` (Sutherland–Hodgman).
pub fn clip_near(poly: &[[f64; 3]], near: f64) -> Vec<[f64; 3]> {
    let mut out = Vec::with_capacity(poly.len() + 2);
    for i in 0..poly.len() {
        let a = poly[i];
        let b = poly[(i + 1) % poly.len()];
        let (ina, inb) = (a[2] >= near, b[2] >= near);
        if ina {
            out.push(a);
        }
        if ina != inb {
            let t = (near - a[2]) / (b[2] - a[2]);
            out.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), near]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fills_a_square_exactly() {
        let mut n = 0;
        fill_polygon(&[(1.0, 1.0), (5.0, 1.0), (5.0, 4.0), (1.0, 4.0)], 10, 10, |_, _| n += 1);
        assert_eq!(n, 12);
        // Clipped at the image border.
        let mut m = 0;
        fill_polygon(&[(-5.0, -5.0), (3.0, -5.0), (3.0, 2.0), (-5.0, 2.0)], 10, 10, |_, _| m += 1);
        assert_eq!(m, 6);
    }

    #[test]
    fn fills_a_concave_polygon() {
        // A "U": 3×3 block minus the middle top cell.
        let u = [(0.0, 0.0), (1.0, 0.0), (1.0, 2.0), (2.0, 2.0), (2.0, 0.0), (3.0, 0.0), (3.0, 3.0), (0.0, 3.0)];
        let mut cells = Vec::new();
        fill_polygon(&u, 10, 10, |x, y| cells.push((x, y)));
        assert_eq!(cells.len(), 7);
        assert!(!cells.contains(&(1, 0)) && !cells.contains(&(1, 1)));
    }

    #[test]
    fn near_clip() {
        let q = [[0.0, 0.0, -1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 3.0]];
        let c = clip_near(&q, 0.5);
        assert!(c.iter().all(|p| p[2] >= 0.5 - 1e-12));
        assert_eq!(c.len(), 4);
    }
}
