//! Observation layout, reward and termination (issue: observations, reward).
//!
//! One agent's observation is local only (the paper's planner is distributed): its own block,
//! then `slots` neighbour slots, nearest first, filled from the neighbours within range l.
//! Every value is in SI units, world frame, as f32.
//!
//! | field             | size | meaning                                        |
//! |-------------------|------|------------------------------------------------|
//! | `target_offset`   | 3    | P_d − x_i, m                                   |
//! | `velocity`        | 3    | v_i, m/s                                       |
//! | `attitude`        | 4    | q_i (w, x, y, z), body → world                 |
//! | `angular_velocity`| 3    | ω_i, body frame, rad/s                         |
//! | `target_velocity` | 3    | target velocity, m/s                           |
//! | `target_distance` | 1    | desired distance d_p, m                        |
//! | `last_h`          | 3    | previous displacement command h, m             |
//! | slot k: `rel_pos` | 3    | x_j − x_i, m                                   |
//! | slot k: `rel_vel` | 3    | v_j − v_i, m/s                                 |
//! | slot k: `desired` | 1    | desired distance d_ij, m                       |
//! | slot k: `alive`   | 1    | δ_j (1 alive, 0 failed/crashed)                |
//! | slot k: `valid`   | 1    | 1 if the slot holds a neighbour, else all zero |

/// Offsets into one agent's observation row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObsLayout {
    /// Number of neighbour slots K.
    pub slots: usize,
}

impl ObsLayout {
    pub const TARGET_OFFSET: usize = 0;
    pub const VELOCITY: usize = 3;
    pub const ATTITUDE: usize = 6;
    pub const ANGULAR_VELOCITY: usize = 10;
    pub const TARGET_VELOCITY: usize = 13;
    pub const TARGET_DISTANCE: usize = 16;
    pub const LAST_H: usize = 17;
    /// Size of the own block.
    pub const OWN: usize = 20;
    pub const SLOT_REL_POS: usize = 0;
    pub const SLOT_REL_VEL: usize = 3;
    pub const SLOT_DESIRED: usize = 6;
    pub const SLOT_ALIVE: usize = 7;
    pub const SLOT_VALID: usize = 8;
    /// Size of one neighbour slot.
    pub const SLOT: usize = 9;

    pub fn dim(&self) -> usize {
        Self::OWN + Self::SLOT * self.slots
    }

    pub fn slot_offset(&self, k: usize) -> usize {
        Self::OWN + Self::SLOT * k
    }

    /// Named slices (name, start, stop) of the row, for introspection from Python.
    pub fn fields(&self) -> Vec<(String, usize, usize)> {
        let mut f: Vec<(String, usize, usize)> = [
            ("target_offset", Self::TARGET_OFFSET, 3),
            ("velocity", Self::VELOCITY, 3),
            ("attitude", Self::ATTITUDE, 4),
            ("angular_velocity", Self::ANGULAR_VELOCITY, 3),
            ("target_velocity", Self::TARGET_VELOCITY, 3),
            ("target_distance", Self::TARGET_DISTANCE, 1),
            ("last_h", Self::LAST_H, 3),
        ]
        .iter()
        .map(|(n, s, l)| ((*n).to_string(), *s, s + l))
        .collect();
        for k in 0..self.slots {
            let o = self.slot_offset(k);
            for (n, s, l) in [
                ("rel_pos", Self::SLOT_REL_POS, 3),
                ("rel_vel", Self::SLOT_REL_VEL, 3),
                ("desired", Self::SLOT_DESIRED, 1),
                ("alive", Self::SLOT_ALIVE, 1),
                ("valid", Self::SLOT_VALID, 1),
            ] {
                f.push((format!("neighbour_{k}.{n}"), o + s, o + s + l));
            }
        }
        f
    }
}
