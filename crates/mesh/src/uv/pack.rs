//! Packing the charts into the unit square: each chart turned to its minimal-area bounding box and
//! then stood upright (height ≥ width, Blender's `AXIS_ALIGNED_Y` rotation), then all boxes, grown by
//! a margin fixed in texels, placed by a bottom-left skyline packer at one common scale — the
//! largest scale (found by bisection) at which everything fits. The common scale keeps the texel
//! density uniform over the surface, as Blender's pack does without `scale_to_bounds`.

use glam::DVec2;
use lgaa_tensor::{Error, Result};

/// Where one chart goes: `uv = offset + scale · rotate(p)` for its projected points `p`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Placement {
    /// `(cos θ, sin θ)` of the rotation.
    pub rotation: DVec2,
    pub offset: DVec2,
}

impl Placement {
    pub fn apply(&self, p: DVec2, scale: f64) -> DVec2 {
        let r = self.rotation;
        self.offset + scale * DVec2::new(r.x * p.x - r.y * p.y, r.y * p.x + r.x * p.y)
    }
}

/// The result: one placement per chart and the common scale.
#[derive(Clone, Debug, PartialEq)]
pub struct Packing {
    pub placements: Vec<Placement>,
    /// UV units per world unit.
    pub scale: f64,
}

/// Convex hull of 2D points (Andrew's monotone chain), counter-clockwise, without collinear points.
fn hull_2d(points: &[DVec2]) -> Vec<DVec2> {
    let mut p: Vec<DVec2> = points.to_vec();
    p.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: DVec2, a: DVec2, b: DVec2| (a - o).perp_dot(b - o);
    let mut h: Vec<DVec2> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = h.len();
        let iter: Box<dyn Iterator<Item = &DVec2>> = if pass == 0 {
            Box::new(p.iter())
        } else {
            Box::new(p.iter().rev())
        };
        for &q in iter {
            while h.len() >= start + 2 && cross(h[h.len() - 2], h[h.len() - 1], q) <= 0.0 {
                h.pop();
            }
            h.push(q);
        }
        h.pop();
    }
    h
}

/// The rotation `(cos θ, sin θ)` that gives `points` their minimal-area axis-aligned box (one of
/// the hull's edges lies on a side of that box), then a quarter turn if needed so that the box is
/// at least as tall as wide. Returns the rotation and the rotated box's `(min, max)`.
pub fn upright_min_area_rotation(points: &[DVec2]) -> (DVec2, DVec2, DVec2) {
    let hull = hull_2d(points);
    let bbox = |r: DVec2| {
        let mut lo = DVec2::splat(f64::INFINITY);
        let mut hi = DVec2::splat(f64::NEG_INFINITY);
        for p in points {
            let q = DVec2::new(r.x * p.x - r.y * p.y, r.y * p.x + r.x * p.y);
            lo = lo.min(q);
            hi = hi.max(q);
        }
        (lo, hi)
    };
    let mut best = (DVec2::X, f64::INFINITY);
    for k in 0..hull.len() {
        let e = hull[(k + 1) % hull.len()] - hull[k];
        let len = e.length();
        if len <= 0.0 {
            continue;
        }
        // Rotate by −angle(e) so that the edge lies along +x.
        let r = DVec2::new(e.x / len, -e.y / len);
        let (lo, hi) = bbox(r);
        let area = (hi.x - lo.x) * (hi.y - lo.y);
        // Strictly smaller only: the first hull edge (in the hull's sorted order) wins ties.
        if area < best.1 - 1e-12 * area.abs().max(1e-300) {
            best = (r, area);
        }
    }
    let mut r = best.0;
    let (lo, hi) = bbox(r);
    if hi.x - lo.x > hi.y - lo.y {
        // A quarter turn: (x, y) → (−y, x).
        r = DVec2::new(-r.y, r.x);
    }
    let (lo, hi) = bbox(r);
    (r, lo, hi)
}

/// A bottom-left skyline packer in a strip of width 1: returns each box's lower-left corner and
/// the height used, or `None` if a box is wider than the strip.
fn skyline(boxes: &[DVec2], order: &[usize]) -> Option<(Vec<DVec2>, f64)> {
    // Segments (x, y) of the skyline, sorted by x; a segment reaches to the next one's x (or 1).
    let mut sky: Vec<(f64, f64)> = vec![(0.0, 0.0)];
    let mut pos = vec![DVec2::ZERO; boxes.len()];
    let mut top = 0.0f64;
    for &b in order {
        let (w, h) = (boxes[b].x, boxes[b].y);
        if w > 1.0 {
            return None;
        }
        let mut best: Option<(f64, f64, usize)> = None; // (y, x, segment)
        for s in 0..sky.len() {
            let x = sky[s].0;
            if x + w > 1.0 + 1e-12 {
                break;
            }
            let y = sky[s..]
                .iter()
                .take_while(|seg| seg.0 < x + w)
                .map(|seg| seg.1)
                .fold(f64::NEG_INFINITY, f64::max);
            if best.is_none_or(|(by, bx, _)| y < by || (y == by && x < bx)) {
                best = Some((y, x, s));
            }
        }
        let (y, x, s) = best?;
        pos[b] = DVec2::new(x, y);
        top = top.max(y + h);
        // Replace the skyline over [x, x + w) by the box's top.
        let end = x + w;
        let tail_y = sky[s..]
            .iter()
            .take_while(|seg| seg.0 <= end)
            .last()
            .map(|seg| seg.1)
            .unwrap_or(0.0);
        let mut next: Vec<(f64, f64)> = sky[..s].to_vec();
        next.push((x, y + h));
        let rest: Vec<(f64, f64)> = sky[s..].iter().copied().filter(|seg| seg.0 > end).collect();
        if end < 1.0 && rest.first().is_none_or(|seg| seg.0 > end) {
            next.push((end, tail_y));
        }
        next.extend(rest);
        sky = next;
    }
    Some((pos, top))
}

/// Packs charts given by their projected points (world units) into [0, 1]² with `margin` UV units
/// of empty space around every chart (so two charts are at least `2·margin` apart and no chart
/// touches the border closer than `margin`).
pub fn pack(charts: &[Vec<DVec2>], margin: f64) -> Result<Packing> {
    const OP: &str = "uv pack";
    if charts.is_empty() {
        return Err(Error::arg(OP, "no charts to pack"));
    }
    if !(0.0..0.25).contains(&margin) {
        return Err(Error::arg(
            OP,
            format!("margin {margin} (UV units) is outside [0, 0.25)"),
        ));
    }
    let upright: Vec<(DVec2, DVec2, DVec2)> = charts
        .iter()
        .map(|p| upright_min_area_rotation(p))
        .collect();
    let sizes: Vec<DVec2> = upright.iter().map(|(_, lo, hi)| *hi - *lo).collect();
    // Tallest first (then widest, then index): the order skyline packing does best with.
    let mut order: Vec<usize> = (0..charts.len()).collect();
    order.sort_by(|&a, &b| {
        sizes[b]
            .y
            .total_cmp(&sizes[a].y)
            .then(sizes[b].x.total_cmp(&sizes[a].x))
            .then(a.cmp(&b))
    });
    let boxes_at = |s: f64| -> Vec<DVec2> {
        sizes
            .iter()
            .map(|d| *d * s + DVec2::splat(2.0 * margin))
            .collect()
    };
    let fits = |s: f64| -> Option<Vec<DVec2>> {
        let (pos, top) = skyline(&boxes_at(s), &order)?;
        (top <= 1.0).then_some(pos)
    };
    if fits(0.0).is_none() {
        return Err(Error::arg(
            OP,
            format!(
                "{} charts do not fit into the texture even as points with a margin of {margin} \
                 UV units: use a larger texture or a smaller margin",
                charts.len()
            ),
        ));
    }
    let area: f64 = sizes.iter().map(|d| d.x * d.y).sum();
    let widest = sizes.iter().map(|d| d.x.max(d.y)).fold(0.0, f64::max);
    let mut hi = if area > 0.0 {
        (1.0 / area.sqrt()).min(if widest > 0.0 { 1.0 / widest } else { f64::MAX })
    } else {
        1.0
    };
    let mut lo = 0.0;
    if fits(hi).is_some() {
        lo = hi;
    } else {
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if fits(mid).is_some() {
                lo = mid;
            } else {
                hi = mid;
            }
        }
    }
    let pos = fits(lo).ok_or_else(|| Error::arg(OP, "internal: the bisection lost its fit"))?;
    let placements = upright
        .iter()
        .zip(&pos)
        .map(|((r, min, _), p)| Placement {
            rotation: *r,
            offset: *p + DVec2::splat(margin) - *min * lo,
        })
        .collect();
    Ok(Packing {
        placements,
        scale: lo,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rotated_rectangle_comes_back_upright_with_its_own_area() {
        // A 3 × 1 rectangle turned by 30°: its minimal box is itself, stood on its short side.
        let (s, c) = (30f64.to_radians()).sin_cos();
        let rect = [(0.0, 0.0), (3.0, 0.0), (3.0, 1.0), (0.0, 1.0)]
            .map(|(x, y)| DVec2::new(c * x - s * y, s * x + c * y));
        let (_, lo, hi) = upright_min_area_rotation(&rect);
        let d = hi - lo;
        assert!(
            (d.x - 1.0).abs() < 1e-12 && (d.y - 3.0).abs() < 1e-12,
            "{d}"
        );
    }

    #[test]
    fn equal_squares_pack_into_a_grid_without_overlap() {
        // 16 unit squares: the best common scale puts them in a 4 × 4 grid (scale 1/4 minus the
        // margins).
        let sq = vec![
            DVec2::ZERO,
            DVec2::new(1.0, 0.0),
            DVec2::new(1.0, 1.0),
            DVec2::new(0.0, 1.0),
        ];
        let charts = vec![sq; 16];
        let m = 0.01;
        let p = pack(&charts, m).unwrap();
        let expect = (1.0 - 8.0 * m) / 4.0;
        assert!((p.scale - expect).abs() < 1e-9, "{} vs {expect}", p.scale);
        let boxes: Vec<(DVec2, DVec2)> = p
            .placements
            .iter()
            .map(|pl| {
                let a = pl.apply(DVec2::ZERO, p.scale);
                let b = pl.apply(DVec2::ONE, p.scale);
                (a.min(b), a.max(b))
            })
            .collect();
        for (i, a) in boxes.iter().enumerate() {
            assert!(a.0.min_element() >= m - 1e-12 && a.1.max_element() <= 1.0 - m + 1e-12);
            for b in &boxes[i + 1..] {
                let gap_x = (b.0.x - a.1.x).max(a.0.x - b.1.x);
                let gap_y = (b.0.y - a.1.y).max(a.0.y - b.1.y);
                assert!(gap_x.max(gap_y) >= 2.0 * m - 1e-12, "{a:?} {b:?}");
            }
        }
    }
}
