//! VAD's open-loop collision check, as its reference code computes it
//! (`projects/mmdet3d_plugin/VAD/planner/metric_stp3.py`, `PlanningMetric`, used by
//! `VAD.py::compute_planner_metric_stp3`), so that a figure reported under the name "VAD" is
//! the figure VAD's own code gives for the same trajectories and boxes.
//!
//! VAD works in the LiDAR frame (x right, y forward); the project's ego frame is x forward,
//! y left, so a point (x, y) here is (−y, x) there. Its grid is 200 × 200 cells of 0.5 m;
//! cell (row r, column c) is centred at x = 50 − 0.5 r, y = 50 − 0.5 c in the project's frame
//! (cell centres on multiples of 0.5 m). Four rules differ from an exact-geometry test:
//!
//! 1. **Agent boxes** (`_get_poly_region_in_image`): each corner is mapped to the grid in VAD's
//!    own arithmetic order and rounded with `np.round` (half to even), and the quadrilateral is
//!    painted with OpenCV's `cv2.fillPoly` (8-connected edge lines, then a fixed-point scan-line
//!    fill) — [`fill_poly`] is a port of OpenCV 4.x `CollectPolyEdges` + `FillEdgeCollection`.
//!    The edge pixels are painted too, so a box grows by about half a cell per side.
//! 2. **Ego footprint** (`evaluate_single_coll`): the box of length 4.084 m and width 1.85 m,
//!    shifted 0.5 m forward, is rasterised once with `skimage.draw.polygon` on VAD's own
//!    lattice into a fixed block of 8 × 4 cells ([`EGO_ROWS`], [`EGO_COLS`]) and translated to
//!    each waypoint with `int32` truncation toward zero after the row flip `200 − row`.
//! 3. **Waypoints are float32** (VAD's trajectories are `float32` tensors; `traj / dx` is
//!    computed in float32 before the block is added in float64).
//! 4. **Grid edge**: footprint cells outside the grid are clipped onto the border row or
//!    column (`np.clip`), so a plan 54 m ahead is tested against the row at 50 m.
//!
//! Vehicles and pedestrians are painted (VAD's `segmentation` ∪ `pedestrian`); hazards and
//! static objects are not.

use crate::frame::FutureBox;
use crate::geom::Box2;
use crate::sim::Class;

/// Cells per side.
pub const SIZE: usize = 200;
/// OpenCV's fixed-point shift for polygon edges.
const XY_SHIFT: i64 = 16;
const XY_ONE: i64 = 1 << XY_SHIFT;
/// `bev_start_position` (−50 + 0.5 / 2) and `bev_resolution` of VAD's grid.
const START: f64 = -49.75;
const RES: f64 = 0.5;

/// The rows of the ego block on VAD's lattice (along the length), as `skimage.draw.polygon`
/// returns them for the shifted ego box: pixel centres strictly inside
/// rows [(−2.042 + 0.5 + 49.75) / 0.5, (2.042 + 0.5 + 49.75) / 0.5] = [96.416, 104.584].
pub const EGO_ROWS: std::ops::RangeInclusive<i64> = 97..=104;
/// The columns of the ego block (across the width): [(−0.925 + 49.75) / 0.5,
/// (0.925 + 49.75) / 0.5] = [97.65, 101.35].
pub const EGO_COLS: std::ops::RangeInclusive<i64> = 98..=101;

/// The ego block computed from VAD's constants (checked against [`EGO_ROWS`] / [`EGO_COLS`] in
/// the tests and against skimage itself in the differential test).
pub fn ego_block_bounds() -> ((f64, f64), (f64, f64)) {
    let (h, w) = (crate::sim::EGO_LENGTH, crate::sim::EGO_WIDTH);
    let rows = ((-h / 2.0 + 0.5 - START) / RES, (h / 2.0 + 0.5 - START) / RES);
    let cols = ((-w / 2.0 - START) / RES, (w / 2.0 - START) / RES);
    (rows, cols)
}

/// A box's four corners on VAD's grid as OpenCV points (x = column, y = row), in VAD's
/// arithmetic: the corners `[[l/2, −l/2, −l/2, l/2], [w/2, w/2, −w/2, −w/2]]` rotated by the
/// LiDAR-frame yaw and translated, flipped to image axes, shifted by the grid start and half a
/// cell, divided by the cell size and rounded half to even.
pub fn box_corners(b: &Box2) -> [(i32, i32); 4] {
    // LiDAR frame: x_l = −y, y_l = x, heading + π/2.
    let (xa, ya) = (-b.y, b.x);
    let yaw = b.yaw + std::f64::consts::FRAC_PI_2;
    let (c, s) = (yaw.cos(), yaw.sin());
    let (hl, hw) = (b.length / 2.0, b.width / 2.0);
    let local = [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)];
    local.map(|(u, v)| {
        let xl = (c * u + -s * v) + xa;
        let yl = (s * u + c * v) + ya;
        // lidar2cv = [[1, 0], [0, −1]], then − start + res / 2, then / res.
        let col = ((xl - START) + RES / 2.0) / RES;
        let row = ((-yl - START) + RES / 2.0) / RES;
        (col.round_ties_even() as i32, row.round_ties_even() as i32)
    })
}

/// OpenCV `clipLine` (int64 version): clip the segment to [0, w) × [0, h); false when it lies
/// wholly outside. The points are moved in place as OpenCV moves them.
fn clip_line(w: i64, h: i64, p1: &mut (i64, i64), p2: &mut (i64, i64)) -> bool {
    let (right, bottom) = (w - 1, h - 1);
    if w <= 0 || h <= 0 {
        return false;
    }
    let code =
        |p: (i64, i64)| (p.0 < 0) as i32 + (p.0 > right) as i32 * 2 + (p.1 < 0) as i32 * 4 + (p.1 > bottom) as i32 * 8;
    let (mut c1, mut c2) = (code(*p1), code(*p2));
    if (c1 & c2) == 0 && (c1 | c2) != 0 {
        if c1 & 12 != 0 {
            let a = if c1 < 8 { 0 } else { bottom };
            p1.0 += ((a - p1.1) as f64 * (p2.0 - p1.0) as f64 / (p2.1 - p1.1) as f64) as i64;
            p1.1 = a;
            c1 = (p1.0 < 0) as i32 + (p1.0 > right) as i32 * 2;
        }
        if c2 & 12 != 0 {
            let a = if c2 < 8 { 0 } else { bottom };
            p2.0 += ((a - p2.1) as f64 * (p2.0 - p1.0) as f64 / (p2.1 - p1.1) as f64) as i64;
            p2.1 = a;
            c2 = (p2.0 < 0) as i32 + (p2.0 > right) as i32 * 2;
        }
        if (c1 & c2) == 0 && (c1 | c2) != 0 {
            if c1 != 0 {
                let a = if c1 == 1 { 0 } else { right };
                p1.1 += ((a - p1.0) as f64 * (p2.1 - p1.1) as f64 / (p2.0 - p1.0) as f64) as i64;
                p1.0 = a;
                c1 = 0;
            }
            if c2 != 0 {
                let a = if c2 == 1 { 0 } else { right };
                p2.1 += ((a - p2.0) as f64 * (p2.1 - p1.1) as f64 / (p2.0 - p1.0) as f64) as i64;
                p2.0 = a;
                c2 = 0;
            }
        }
    }
    (c1 | c2) == 0
}

/// A row-major `h × w` mask of 0/1 cells.
pub struct Mask<'a> {
    pub cells: &'a mut [u8],
    pub w: usize,
    pub h: usize,
}

impl Mask<'_> {
    fn set(&mut self, x: i64, y: i64) {
        self.cells[y as usize * self.w + x as usize] = 1;
    }

    /// OpenCV `Line` with 8-connectivity (`LineIterator`, left to right): Bresenham over the
    /// clipped segment, `dx + 1` pixels along the major axis.
    fn line(&mut self, p1: (i64, i64), p2: (i64, i64)) {
        let (w, h) = (self.w as i64, self.h as i64);
        let (mut p1, mut p2) = (p1, p2);
        let outside = |p: (i64, i64)| p.0 < 0 || p.0 >= w || p.1 < 0 || p.1 >= h;
        if (outside(p1) || outside(p2)) && !clip_line(w, h, &mut p1, &mut p2) {
            return;
        }
        let (mut delta_x, mut delta_y) = (1i64, 1i64);
        let (mut dx, mut dy) = (p2.0 - p1.0, p2.1 - p1.1);
        let mut start = p1;
        if dx < 0 {
            dx = -dx;
            dy = -dy;
            start = p2;
        }
        if dy < 0 {
            dy = -dy;
            delta_y = -1;
        }
        let vert = dy > dx;
        if vert {
            std::mem::swap(&mut dx, &mut dy);
            std::mem::swap(&mut delta_x, &mut delta_y);
        }
        let mut err = dx - (dy + dy);
        let plus_delta = dx + dx;
        let minus_delta = -(dy + dy);
        let (mut x, mut y) = start;
        for _ in 0..dx + 1 {
            self.set(x, y);
            let neg = err < 0;
            err += minus_delta + if neg { plus_delta } else { 0 };
            if vert {
                y += delta_x;
                if neg {
                    x += delta_y;
                }
            } else {
                x += delta_x;
                if neg {
                    y += delta_y;
                }
            }
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct PolyEdge {
    y0: i64,
    y1: i64,
    x: i64,
    dx: i64,
    next: usize,
}

const NIL: usize = usize::MAX;

/// `cv2.fillPoly(mask, [pts], 1)` for one polygon, `lineType = LINE_8`, `shift = 0`: the
/// polygon's edges are drawn as 8-connected lines, then its inside is filled scan line by scan
/// line in 16.16 fixed point (OpenCV 4.10 `CollectPolyEdges` + `FillEdgeCollection`, ported
/// statement by statement; checked cell for cell against OpenCV itself by the differential
/// test `tools/world/tests/world/vad_reference.rs` against the pinned `opencv-python-headless`).
/// Points are (x = column, y = row).
pub fn fill_poly(mask: &mut Mask, pts: &[(i32, i32)]) {
    if pts.is_empty() {
        return;
    }
    let (w, h) = (mask.w as i64, mask.h as i64);
    let mut edges: Vec<PolyEdge> = Vec::with_capacity(pts.len() + 2);
    // CollectPolyEdges
    let last = pts[pts.len() - 1];
    let mut pt0 = ((last.0 as i64) << XY_SHIFT, last.1 as i64);
    for v in pts {
        let pt1 = ((v.0 as i64) << XY_SHIFT, v.1 as i64);
        let (mut pt0c, mut pt1c) = (pt0, pt1);
        let mut t0 = ((pt0.0 + (XY_ONE >> 1)) >> XY_SHIFT, pt0.1);
        let mut t1 = ((pt1.0 + (XY_ONE >> 1)) >> XY_SHIFT, pt1.1);
        mask.line(t0, t1);
        let outside = |t: (i64, i64)| t.0 < 0 || t.0 >= w || t.1 < 0 || t.1 >= h;
        // use clipped endpoints to create a more accurate PolyEdge
        if outside(t0) || outside(t1) {
            clip_line(w, h, &mut t0, &mut t1);
            if t0.1 != t1.1 {
                pt0c = (t0.0 << XY_SHIFT, t0.1);
                pt1c = (t1.0 << XY_SHIFT, t1.1);
            }
        } else {
            pt0c.0 += XY_ONE >> 1;
            pt1c.0 += XY_ONE >> 1;
        }
        if pt0.1 != pt1.1 {
            let dx = (pt1c.0 - pt0c.0) / (pt1c.1 - pt0c.1);
            let e = if pt0.1 < pt1.1 {
                PolyEdge { y0: pt0.1, y1: pt1.1, x: pt0c.0 + (pt0.1 - pt0c.1) * dx, dx, next: NIL }
            } else {
                PolyEdge { y0: pt1.1, y1: pt0.1, x: pt1c.0 + (pt1.1 - pt1c.1) * dx, dx, next: NIL }
            };
            edges.push(e);
        }
        pt0 = pt1;
    }
    fill_edge_collection(mask, edges);
}

/// OpenCV `FillEdgeCollection`: the active-edge scan-line fill, with its linked list kept as
/// indices (`tmp`, the list head, is the last slot).
fn fill_edge_collection(mask: &mut Mask, mut edges: Vec<PolyEdge>) {
    let (w, h) = (mask.w as i64, mask.h as i64);
    let total = edges.len();
    // (OpenCV adds `delta` = 0 to the left end for the non-antialiased line types; the edges'
    // x already carry the half pixel from `fill_poly`.)
    if total < 2 {
        return;
    }
    let (mut y_min, mut y_max) = (i64::MAX, i64::MIN);
    let (mut x_min, mut x_max) = (i64::MAX, -1i64);
    for e in &edges {
        let x1 = e.x + (e.y1 - e.y0) * e.dx;
        y_min = y_min.min(e.y0);
        y_max = y_max.max(e.y1);
        x_min = x_min.min(e.x).min(x1);
        x_max = x_max.max(e.x).max(x1);
    }
    if y_max < 0 || y_min >= h || x_max < 0 || x_min >= (w << XY_SHIFT) {
        return;
    }
    edges.sort_by(|a, b| a.y0.cmp(&b.y0).then(a.x.cmp(&b.x)).then(a.dx.cmp(&b.dx)));
    // The sentinel after the last edge, then the list head `tmp`.
    edges.push(PolyEdge { y0: i64::from(i32::MAX), y1: 0, x: 0, dx: 0, next: NIL });
    let tmp = edges.len();
    edges.push(PolyEdge { y0: 0, y1: 0, x: 0, dx: 0, next: NIL });
    let mut i = 0usize;
    let mut e = 0usize;
    let y_max = y_max.min(h);
    let mut y = edges[e].y0;
    while y < y_max {
        let mut draw = false;
        let clipline = y < 0;
        let mut prelast = tmp;
        let mut last = edges[tmp].next;
        while last != NIL || edges[e].y0 == y {
            if last != NIL && edges[last].y1 == y {
                // exclude the edge: y reached its lower point
                edges[prelast].next = edges[last].next;
                last = edges[last].next;
                continue;
            }
            let keep_prelast = prelast;
            if last != NIL && (edges[e].y0 > y || edges[last].x < edges[e].x) {
                // go to the next edge in the active list
                prelast = last;
                last = edges[last].next;
            } else if i < total {
                // insert the new edge into the active list: y reached its upper point
                edges[prelast].next = e;
                edges[e].next = last;
                prelast = e;
                i += 1;
                e = i;
            } else {
                break;
            }
            if draw {
                if !clipline {
                    let (a, b) = (edges[keep_prelast].x, edges[prelast].x);
                    let (mut x1, mut x2) =
                        if a > b { (b >> XY_SHIFT, a >> XY_SHIFT) } else { (a >> XY_SHIFT, b >> XY_SHIFT) };
                    if x1 < w && x2 >= 0 {
                        x1 = x1.max(0);
                        x2 = x2.min(w - 1);
                        for x in x1..=x2 {
                            mask.set(x, y);
                        }
                    }
                }
                let (dk, dp) = (edges[keep_prelast].dx, edges[prelast].dx);
                edges[keep_prelast].x += dk;
                edges[prelast].x += dp;
            }
            draw = !draw;
        }
        // sort the active edges by x (bubble sort, as OpenCV does)
        let mut keep_prelast = NIL;
        loop {
            let mut prelast = tmp;
            let mut last = edges[tmp].next;
            let mut last_exchange = NIL;
            while last != keep_prelast && last != NIL && edges[last].next != NIL {
                let te = edges[last].next;
                if edges[last].x > edges[te].x {
                    edges[prelast].next = te;
                    edges[last].next = edges[te].next;
                    edges[te].next = last;
                    prelast = te;
                    last_exchange = prelast;
                } else {
                    prelast = last;
                    last = te;
                }
            }
            if last_exchange == NIL {
                break;
            }
            keep_prelast = last_exchange;
            if !(keep_prelast != edges[tmp].next && keep_prelast != tmp) {
                break;
            }
        }
        y += 1;
    }
}

/// VAD's occupancy of one future step: vehicles and pedestrians painted with [`fill_poly`].
pub struct VadOccupancy(Vec<u8>);

impl VadOccupancy {
    pub fn of(boxes: &[FutureBox]) -> VadOccupancy {
        Self::of_classes(boxes, |c| matches!(c, Class::Vehicle | Class::Pedestrian))
    }

    /// The same painting for the boxes whose class `keep` selects (the long-tail hazard metric
    /// paints the hazards with VAD's protocol).
    pub fn of_classes(boxes: &[FutureBox], keep: impl Fn(Class) -> bool) -> VadOccupancy {
        let mut cells = vec![0u8; SIZE * SIZE];
        let mut mask = Mask { cells: &mut cells, w: SIZE, h: SIZE };
        for b in boxes.iter().filter(|b| keep(b.class)) {
            fill_poly(&mut mask, &box_corners(&b.bbox));
        }
        VadOccupancy(cells)
    }

    /// Whether cell (row, column) is painted.
    pub fn painted(&self, row: usize, col: usize) -> bool {
        self.0[row * SIZE + col] != 0
    }

    /// The 32 cells of the ego block at waypoint (x, y) (project frame, metres), as VAD
    /// indexes them: float32 waypoint / 0.5, plus the block in float64, rows flipped
    /// (`200 − v`), truncated toward zero and clipped onto the grid.
    pub fn ego_cells(x: f64, y: f64) -> impl Iterator<Item = (usize, usize)> {
        // trajs_[..., [0, 1]] = [y_l, x_l] / dx in float32, with (x_l, y_l) = (−y, x).
        let along = (x as f32 / RES as f32) as f64;
        let across = (-(y as f32) / RES as f32) as f64;
        let last = SIZE as i64 - 1;
        EGO_ROWS.flat_map(move |rr| {
            EGO_COLS.map(move |cc| {
                let r = ((SIZE as f64 - (along + rr as f64)) as i32 as i64).clamp(0, last);
                let c = ((across + cc as f64) as i32 as i64).clamp(0, last);
                (r as usize, c as usize)
            })
        })
    }

    /// Whether the ego block at waypoint (x, y) covers a painted cell.
    pub fn ego_collides(&self, x: f64, y: f64) -> bool {
        Self::ego_cells(x, y).any(|(r, c)| self.painted(r, c))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_of(pts: &[(i32, i32)], w: usize, h: usize) -> Vec<u8> {
        let mut cells = vec![0u8; w * h];
        fill_poly(&mut Mask { cells: &mut cells, w, h }, pts);
        cells
    }

    #[test]
    fn the_ego_block_is_eight_by_four_cells() {
        let ((r0, r1), (c0, c1)) = ego_block_bounds();
        assert_eq!((r0.ceil() as i64)..=(r1.floor() as i64), EGO_ROWS);
        assert_eq!((c0.ceil() as i64)..=(c1.floor() as i64), EGO_COLS);
        // No lattice point lies on the block's border (skimage's boundary rule does not matter).
        for v in [r0, r1, c0, c1] {
            assert!(v.fract() != 0.0);
        }
        assert_eq!(VadOccupancy::ego_cells(0.0, 0.0).count(), 32);
    }

    #[test]
    fn an_axis_aligned_square_fills_its_edges_inclusive() {
        // Corners (1,1) (4,1) (4,3) (1,3): columns 1..=4 on rows 1..=3, edges included.
        let g = grid_of(&[(1, 1), (4, 1), (4, 3), (1, 3)], 6, 5);
        for y in 0..5 {
            for x in 0..6 {
                let inside = (1..=4).contains(&x) && (1..=3).contains(&y);
                assert_eq!(g[y * 6 + x] == 1, inside, "cell x {x} y {y}");
            }
        }
    }

    #[test]
    fn a_polygon_partly_off_the_grid_is_clipped_not_wrapped() {
        let g = grid_of(&[(-3, -2), (2, -2), (2, 1), (-3, 1)], 5, 5);
        let painted: Vec<(usize, usize)> = (0..25).filter(|i| g[*i] == 1).map(|i| (i % 5, i / 5)).collect();
        // Columns 0..=2, rows 0..=1.
        assert_eq!(painted, vec![(0, 0), (1, 0), (2, 0), (0, 1), (1, 1), (2, 1)]);
    }

    #[test]
    fn corners_round_half_to_even() {
        // A box whose corner lands exactly on x = 0.25 (a half-cell): col = (−y_l... ) → 0.5
        // steps. Box centre (0, −0.25) heading 0, 0.5 × 0.5: corners at y = 0 and −0.5,
        // x = ±0.25. In VAD's image: col = (50 − y) · 2 → 100 and 101; row = (50 − x) · 2 →
        // 99.5 and 100.5, rounded half to even → 100 and 100.
        let b = Box2 { x: 0.0, y: -0.25, yaw: 0.0, length: 0.5, width: 0.5 };
        let c = box_corners(&b);
        let rows: Vec<i32> = c.iter().map(|p| p.1).collect();
        let cols: Vec<i32> = c.iter().map(|p| p.0).collect();
        assert!(rows.iter().all(|&r| r == 100), "{rows:?}");
        assert!(cols.iter().all(|&k| k == 100 || k == 101), "{cols:?}");
    }
}
