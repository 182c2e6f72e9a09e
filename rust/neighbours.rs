//! Neighbour search in O(n) (SPEC §10): a uniform grid over the horizontal plane with cells of
//! the communication range l, rebuilt each step by sorting the agents by cell. Everyone within
//! l of an agent lies in its own or one of the eight surrounding cells, so a query visits three
//! runs of the sorted list. Below [`GRID_MIN`] agents a plain scan is cheaper; both return the
//! same candidates and every caller orders or reduces them independently of the visiting
//! order, so results do not depend on which path ran.

use nalgebra::Vector3;

/// Fleets smaller than this scan every agent instead of using the grid.
pub const GRID_MIN: usize = 16;

#[derive(Debug, Clone, Default)]
pub struct Grid {
    inv_cell: f64,
    n: usize,
    /// (cell x, cell y, agent), sorted.
    entries: Vec<(i64, i64, u32)>,
}

impl Grid {
    fn cell(&self, p: &Vector3<f64>) -> (i64, i64) {
        // `as` saturates (and maps NaN to 0): a wild position lands in some cell, never panics.
        (
            (p.x * self.inv_cell).floor() as i64,
            (p.y * self.inv_cell).floor() as i64,
        )
    }

    /// Index `pos` with cells of `cell` metres.
    pub fn build(&mut self, pos: &[Vector3<f64>], cell: f64) {
        self.n = pos.len();
        self.entries.clear();
        if self.n < GRID_MIN {
            return;
        }
        self.inv_cell = 1.0 / cell;
        for (j, p) in pos.iter().enumerate() {
            let (x, y) = self.cell(p);
            self.entries.push((x, y, j as u32));
        }
        self.entries.sort_unstable();
    }

    /// Call `f(j)` for every agent j that may be within one cell of `p` horizontally (a
    /// superset of those within the cell size; the caller filters by distance).
    pub fn for_each_near(&self, p: &Vector3<f64>, mut f: impl FnMut(usize)) {
        if self.n < GRID_MIN {
            (0..self.n).for_each(f);
            return;
        }
        let (x, y) = self.cell(p);
        for cx in [x.saturating_sub(1), x, x.saturating_add(1)] {
            // Cells (cx, y − 1), (cx, y), (cx, y + 1) are one contiguous run of the sorted list.
            let lo = self
                .entries
                .partition_point(|e| (e.0, e.1) < (cx, y.saturating_sub(1)));
            for e in &self.entries[lo..] {
                if e.0 != cx || e.1 > y.saturating_add(1) {
                    break;
                }
                f(e.2 as usize);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    #[test]
    fn grid_finds_exactly_the_agents_within_range() {
        let mut rng = crate::rng::Rng::seed_from_u64(1);
        for n in [3, 20, 300] {
            let pos: Vec<_> = (0..n)
                .map(|_| {
                    Vector3::new(
                        rng.random::<f64>() * 60.0 - 30.0,
                        rng.random::<f64>() * 60.0 - 30.0,
                        1.0,
                    )
                })
                .collect();
            let mut g = Grid::default();
            g.build(&pos, 5.0);
            for i in 0..n {
                let mut got: Vec<usize> = Vec::new();
                g.for_each_near(&pos[i], |j| {
                    if (pos[j] - pos[i]).xy().norm() <= 5.0 {
                        got.push(j);
                    }
                });
                got.sort_unstable();
                let want: Vec<usize> = (0..n)
                    .filter(|&j| (pos[j] - pos[i]).xy().norm() <= 5.0)
                    .collect();
                assert_eq!(got, want, "n = {n}, agent {i}");
            }
        }
    }
}
