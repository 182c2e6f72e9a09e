//! Neighbour search in O(n) (SPEC §10): a uniform grid over the horizontal plane with cells of
//! (at least) the communication range l, rebuilt each step by a counting sort of the agents
//! into a dense array of cells over their bounding box. Everyone within l of an agent lies in
//! its own or one of the eight surrounding cells, so a query visits three runs of the sorted
//! list, found in O(1); the pair search visits each pair of neighbouring cells once. The grid
//! keeps the agents' horizontal positions in cell order and answers with the agents within
//! the search radius by their squared distance, with a margin so that the answer is a superset
//! of what the caller's own distance test accepts; the caller applies its exact test. Building
//! again on the same positions (observe, then metrics) is skipped.
//!
//! Below [`GRID_MIN`] agents there are no cells: a query answers with everyone. Every caller
//! orders or reduces the candidates independently of the visiting order, so results depend
//! neither on the cells nor on which path ran.

use nalgebra::Vector3;

/// Fleets smaller than this scan every agent instead of using cells.
pub const GRID_MIN: usize = 16;

/// A small fleet's answer to every query: all of its agents.
pub const SCAN: [u32; GRID_MIN] = {
    let mut all = [0; GRID_MIN];
    let mut j = 0;
    while j < GRID_MIN {
        all[j] = j as u32;
        j += 1;
    }
    all
};

/// The dense grid holds at most this many cells per agent (plus [`CELLS_EXTRA`]): a fleet
/// spread far apart gets larger cells, so building stays O(n) in time and memory.
const CELLS_PER_AGENT: usize = 8;
const CELLS_EXTRA: usize = 64;

/// Bounding boxes wider than this (m) are not split into cells: one cell holds everyone. No
/// drone gets there (the arena ends long before); it keeps the cell arithmetic exact.
const MAX_EXTENT: f64 = 1e9;

/// Relative margin of the squared-distance filter: the caller's distance, rounded, may exceed
/// the exact one by a few ulps; 1e−9 is far above that and far below any physical distance.
const MARGIN: f64 = 1e-9;

#[derive(Debug, Clone, Default)]
pub struct Grid {
    /// The horizontal positions and cell size of the last build: building again on the same
    /// input (observe and metrics on the same positions) is skipped.
    src: Vec<[f64; 2]>,
    cell: f64,
    /// Origin of cell (0, 0) and 1 / cell size.
    ox: f64,
    oy: f64,
    inv: f64,
    /// Cells along x and y; cell (cx, cy) is number cx·ny + cy, so (cx, cy − 1 … cy + 1) are
    /// one contiguous run.
    nx: usize,
    ny: usize,
    /// Agents of cell c: `agents[start[c]..start[c + 1]]`, by index within a cell.
    start: Vec<u32>,
    agents: Vec<u32>,
    /// Their horizontal positions, in the same order.
    xy: Vec<[f64; 2]>,
    /// Cell of each agent (build scratch; `u32::MAX` for a non-finite position).
    cell_of: Vec<u32>,
    /// Fewer than [`GRID_MIN`] agents: no cells, only `xy` (in index order).
    small: bool,
    /// Query answers, kept to avoid allocating: `near` has room for every agent.
    near: Vec<u32>,
    close: Vec<(u32, u32)>,
}

impl Grid {
    /// Index `pos` with cells of at least `cell` metres.
    pub fn build(&mut self, pos: &[Vector3<f64>], cell: f64) {
        let n = pos.len();
        self.small = n < GRID_MIN;
        if self.small {
            // A plain scan: no cells.
            self.src.clear();
            self.cell = cell;
            self.xy.clear();
            self.xy.extend(pos.iter().map(|p| [p.x, p.y]));
            self.near.resize(n, 0);
            return;
        }
        if self.cell == cell
            && self.src.len() == n
            && self
                .src
                .iter()
                .zip(pos)
                .all(|(s, p)| s[0] == p.x && s[1] == p.y)
        {
            return;
        }
        self.cell = cell;
        self.src.clear();
        self.src.extend(pos.iter().map(|p| [p.x, p.y]));
        let finite = |p: &Vector3<f64>| p.x.is_finite() && p.y.is_finite();
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for p in pos.iter().filter(|p| finite(p)) {
            x0 = x0.min(p.x);
            y0 = y0.min(p.y);
            x1 = x1.max(p.x);
            y1 = y1.max(p.y);
        }
        let (ex, ey) = (x1 - x0, y1 - y0);
        // A hair above the range: two points within l are then at most one cell apart even
        // after the rounding of the cell arithmetic.
        let mut size = cell * (1.0 + MARGIN);
        let cap = (CELLS_PER_AGENT * n + CELLS_EXTRA) as f64;
        let dims = |s: f64| ((ex / s).floor() + 1.0, (ey / s).floor() + 1.0);
        let extent = 0.0..=MAX_EXTENT;
        let splits = extent.contains(&ex) && extent.contains(&ey) && size > 0.0;
        if splits {
            while dims(size).0 * dims(size).1 > cap {
                size *= 2.0;
            }
            let (nx, ny) = dims(size);
            (self.nx, self.ny, self.inv) = (nx as usize, ny as usize, 1.0 / size);
        } else {
            // One cell: a plain scan (also for no finite position, where ex = −inf).
            (self.nx, self.ny, self.inv) = (1, 1, 0.0);
        }
        (self.ox, self.oy) = (x0, y0);
        let cells = self.nx * self.ny;
        self.start.clear();
        self.start.resize(cells + 1, 0);
        self.cell_of.clear();
        for p in pos {
            let c = if finite(p) {
                let cx = (((p.x - x0) * self.inv) as usize).min(self.nx - 1);
                let cy = (((p.y - y0) * self.inv) as usize).min(self.ny - 1);
                let c = cx * self.ny + cy;
                self.start[c + 1] += 1;
                c as u32
            } else {
                // Never within range of anyone (its distances are NaN or infinite).
                u32::MAX
            };
            self.cell_of.push(c);
        }
        for c in 0..cells {
            self.start[c + 1] += self.start[c];
        }
        let placed = self.start[cells] as usize;
        self.agents.clear();
        self.agents.resize(placed, 0);
        self.xy.clear();
        self.xy.resize(placed, [0.0; 2]);
        // Fill each cell from its start; `start[c]` ends up at the old `start[c + 1]`, so it is
        // shifted back afterwards.
        for (j, &c) in self.cell_of.iter().enumerate() {
            if c != u32::MAX {
                let k = self.start[c as usize] as usize;
                self.agents[k] = j as u32;
                self.xy[k] = [pos[j].x, pos[j].y];
                self.start[c as usize] += 1;
            }
        }
        for c in (1..=cells).rev() {
            self.start[c] = self.start[c - 1];
        }
        self.start[0] = 0;
        // A query's answer: at most every agent once.
        self.near.resize(n, 0);
    }

    /// The indexed agents within horizontal distance `r` (≤ the cell size) of `p`, and
    /// possibly a few a hair farther, in no particular order: a superset of those the caller's
    /// own test `dist(x_j − p) ≤ r` accepts, horizontal or 3-D.
    #[inline]
    pub fn within(&mut self, p: &Vector3<f64>, r: f64) -> &[u32] {
        debug_assert!(
            r <= self.cell,
            "search radius {r} above the cell {}",
            self.cell
        );
        let r2 = r * r * (1.0 + MARGIN);
        if self.small {
            // Everyone: for a few agents the caller's own test is as cheap as a filter.
            return &SCAN[..self.xy.len()];
        }
        let out = &mut self.near;
        let mut found = 0;
        if self.nx * self.ny <= 1 {
            found = filter(
                &self.xy,
                &self.agents,
                0..self.agents.len(),
                [p.x, p.y],
                r2,
                out,
                0,
            );
            return &out[..found];
        }
        // The cells that meet the square of half-width r (plus the filter's margin) around p:
        // 3 × 3 for a search of the whole range, 2 × 2 at most for one of half the cell, which
        // is what an agent's first search (its last K-th nearest, `stages`) usually is.
        let reach = r * (1.0 + MARGIN);
        let coord = |v: f64, o: f64, cells: usize| {
            // floor without a libm call (baseline x86-64 has no rounding instruction); `as`
            // saturates and maps NaN to 0, so a wild point lands in some cell. A query point
            // may lie outside the agents' bounding box: clamped into the grid.
            let floor = |t: f64| {
                let c = t as i64;
                c - i64::from(t < c as f64)
            };
            let hi = cells as i64 - 1;
            let lo_c = floor((v - o - reach) * self.inv);
            let hi_c = floor((v - o + reach) * self.inv);
            (lo_c.clamp(0, hi) as usize, hi_c.clamp(0, hi) as usize)
        };
        let (x_lo, x_hi) = coord(p.x, self.ox, self.nx);
        let (y_lo, y_hi) = coord(p.y, self.oy, self.ny);
        for cx in x_lo..=x_hi {
            let row = cx * self.ny;
            let run = self.start[row + y_lo] as usize..self.start[row + y_hi + 1] as usize;
            found = filter(&self.xy, &self.agents, run, [p.x, p.y], r2, out, found);
        }
        &out[..found]
    }

    /// Every unordered pair of indexed agents within horizontal distance `r` (≤ the cell
    /// size), and possibly a few a hair farther (as [`Self::within`]), once, in no particular
    /// order of the pairs or of their members.
    pub fn pairs(&mut self, r: f64) -> &[(u32, u32)] {
        debug_assert!(
            r <= self.cell,
            "search radius {r} above the cell {}",
            self.cell
        );
        let r2 = r * r * (1.0 + MARGIN);
        let (ny, start, xy, agents) = (self.ny, &self.start, &self.xy, &self.agents);
        let (out, near) = (&mut self.close, &mut self.near);
        out.clear();
        if self.small {
            for (a, p) in xy.iter().enumerate() {
                let found = filter(xy, &SCAN, a + 1..xy.len(), *p, r2, near, 0);
                out.extend(near[..found].iter().map(|&j| (a as u32, j)));
            }
            return out;
        }
        let run = |c0: usize, c1: usize| start[c0] as usize..start[c1 + 1] as usize;
        for cx in 0..self.nx {
            for cy in 0..ny {
                let own = run(cx * ny + cy, cx * ny + cy);
                for a in own.clone() {
                    // The rest of its own cell, the cell above, and the three to the right:
                    // every pair of neighbouring cells once.
                    let mut found = filter(xy, agents, a + 1..own.end, xy[a], r2, near, 0);
                    if cy + 1 < ny {
                        let up = run(cx * ny + cy + 1, cx * ny + cy + 1);
                        found = filter(xy, agents, up, xy[a], r2, near, found);
                    }
                    if cx + 1 < self.nx {
                        let c = (cx + 1) * ny;
                        let right = run(c + cy.saturating_sub(1), c + (cy + 1).min(ny - 1));
                        found = filter(xy, agents, right, xy[a], r2, near, found);
                    }
                    out.extend(near[..found].iter().map(|&j| (agents[a], j)));
                }
            }
        }
        out
    }
}

/// Write to `out` from `found` on the agents of `run` within squared horizontal distance `r2`
/// of `p`, without a branch per agent (each is written, and kept if it passes); returns the
/// new count. `out` holds every agent (see [`Grid::build`]), so it never runs out.
#[inline]
fn filter(
    xy: &[[f64; 2]],
    agents: &[u32],
    run: std::ops::Range<usize>,
    p: [f64; 2],
    r2: f64,
    out: &mut [u32],
    mut found: usize,
) -> usize {
    for (q, &j) in xy[run.clone()].iter().zip(&agents[run]) {
        let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
        out[found] = j;
        found += usize::from(dx * dx + dy * dy <= r2);
    }
    found
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn scatter(n: usize, half: f64, seed: u64) -> Vec<Vector3<f64>> {
        let mut rng = crate::rng::Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                Vector3::new(
                    rng.random::<f64>() * 2.0 * half - half,
                    rng.random::<f64>() * 2.0 * half - half,
                    1.0,
                )
            })
            .collect()
    }

    #[test]
    fn grid_finds_exactly_the_agents_within_range() {
        // 300 agents over 60 m use cells of l; 300 over 2 km use larger ones (the cell cap).
        for (n, half) in [(3, 30.0), (20, 30.0), (300, 30.0), (300, 2000.0)] {
            let pos = scatter(n, half, 1);
            let mut g = Grid::default();
            g.build(&pos, 5.0);
            let mut queries = pos.clone();
            // Points outside the agents' bounding box, and one exactly 5 m from an agent.
            queries.push(Vector3::new(half + 4.0, 0.0, 1.0));
            queries.push(Vector3::new(-half - 40.0, -half - 40.0, 1.0));
            queries.push(pos[0] + Vector3::new(5.0, 0.0, 0.0));
            // Searches of the whole cell and of less (which visit fewer cells), and one
            // exactly as far as an agent.
            let gap = (pos[1] - pos[0]).xy().norm().min(5.0);
            for r in [5.0, 3.7, 2.5, 1.0, 0.3, gap] {
                for q in &queries {
                    let mut got: Vec<usize> = g
                        .within(q, r)
                        .iter()
                        .map(|&j| j as usize)
                        .filter(|&j| (pos[j] - q).xy().norm() <= r)
                        .collect();
                    got.sort_unstable();
                    let want: Vec<usize> =
                        (0..n).filter(|&j| (pos[j] - q).xy().norm() <= r).collect();
                    assert_eq!(
                        got, want,
                        "n = {n}, half width {half}, r = {r}, query {q:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn grid_lists_every_close_pair_once() {
        for (n, half) in [(5, 10.0), (40, 20.0), (500, 40.0), (500, 3000.0)] {
            let mut pos = scatter(n, half, 2);
            pos[1] = Vector3::new(f64::NAN, 0.0, 1.0);
            pos[2] = Vector3::new(f64::INFINITY, 0.0, 1.0);
            let mut g = Grid::default();
            g.build(&pos, 5.0);
            let mut got: Vec<(usize, usize)> = g
                .pairs(5.0)
                .iter()
                .map(|&(i, j)| (i.min(j) as usize, i.max(j) as usize))
                .filter(|&(i, j)| (pos[i] - pos[j]).xy().norm() <= 5.0)
                .collect();
            let mut want = Vec::new();
            for i in 0..n {
                for j in (i + 1)..n {
                    if (pos[i] - pos[j]).xy().norm() <= 5.0 {
                        want.push((i, j));
                    }
                }
            }
            got.sort_unstable();
            assert_eq!(got, want, "n = {n}, half width {half}");
            assert!(!want.is_empty() || half > 100.0, "the test needs pairs");
        }
    }

    #[test]
    fn wild_positions_are_nobody_s_neighbours() {
        // No finite position at all, then a few wild ones among finite ones.
        let mut g = Grid::default();
        let nan = vec![Vector3::new(f64::NAN, f64::INFINITY, 1.0); 20];
        g.build(&nan, 5.0);
        assert!(g.within(&Vector3::zeros(), 5.0).is_empty());
        assert!(g.pairs(5.0).is_empty());
        let mut pos = scatter(30, 10.0, 4);
        pos[3] = Vector3::new(1e300, -1e300, 1.0);
        pos[4] = Vector3::new(f64::NEG_INFINITY, 0.0, 1.0);
        g.build(&pos, 5.0);
        let found = g.within(&pos[0], 5.0).to_vec();
        assert!(!found.contains(&3) && !found.contains(&4) && found.contains(&0));
        assert!(g.pairs(5.0).iter().all(|&(i, j)| ![i, j].contains(&4)));
    }

    #[test]
    fn rebuilding_on_other_positions_is_not_skipped() {
        let mut pos = scatter(50, 20.0, 3);
        let mut g = Grid::default();
        g.build(&pos, 5.0);
        pos[7] = pos[8] + Vector3::new(0.5, 0.0, 0.0);
        g.build(&pos, 5.0);
        let mut near = g.within(&pos[8], 1.0).to_vec();
        near.sort_unstable();
        assert_eq!(near, vec![7, 8]);
        // The same positions with another cell size are indexed again as well.
        g.build(&pos, 50.0);
        let want = (0..50).filter(|&j| (pos[j] - pos[8]).xy().norm() <= 50.0);
        assert_eq!(g.within(&pos[8], 50.0).len(), want.count());
    }
}
