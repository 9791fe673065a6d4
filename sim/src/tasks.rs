//! Task families, concrete tasks, their ids and their language instructions.
//!
//! A [`Task`] is a sequence of one or more [`Subtask`]s, each acting on one coloured block. Ids are
//! stable strings (`"reach/red"`, `"pick_place_bin/red"`, `"pick_place_zone/blue/left"`,
//! `"push/green/right"`; composites join their subtasks with `+`), so a data set, a log line and a
//! test can name a task exactly.
//!
//! Each subtask kind has [`PHRASINGS`] instruction templates. Phrasings `0..HELD_OUT_FROM` are for
//! training; phrasings `HELD_OUT_FROM..PHRASINGS` are held out for testing generalisation to new
//! wording ([`is_held_out`]). A composite's phrasing index picks both the clause templates and the
//! connector ("…, then …").

use crate::rng::Rng;
use std::fmt;
use std::str::FromStr;

/// Number of instruction phrasings per subtask kind.
pub const PHRASINGS: usize = 6;
/// Phrasings with an index at or above this are held out from training.
pub const HELD_OUT_FROM: usize = 4;
/// Most subtasks in a composite task.
pub const MAX_SUBTASKS: usize = 4;

/// Whether a phrasing index belongs to the held-out (test) split.
pub fn is_held_out(phrasing: usize) -> bool {
    phrasing >= HELD_OUT_FROM
}

/// Block colours. Every block in one world has a different colour, so a colour names a block.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Colour {
    /// Red.
    Red,
    /// Green.
    Green,
    /// Blue.
    Blue,
    /// Yellow.
    Yellow,
    /// Purple.
    Purple,
}

impl Colour {
    /// Every colour, in a fixed order.
    pub const ALL: [Colour; 5] = [
        Colour::Red,
        Colour::Green,
        Colour::Blue,
        Colour::Yellow,
        Colour::Purple,
    ];

    /// The word used in ids and instructions.
    pub fn name(self) -> &'static str {
        match self {
            Colour::Red => "red",
            Colour::Green => "green",
            Colour::Blue => "blue",
            Colour::Yellow => "yellow",
            Colour::Purple => "purple",
        }
    }

    /// The colour as the camera draws it (sRGB).
    pub fn rgb(self) -> [u8; 3] {
        match self {
            Colour::Red => [225, 30, 30],
            Colour::Green => [30, 175, 50],
            Colour::Blue => [25, 60, 225],
            Colour::Yellow => [240, 215, 20],
            Colour::Purple => [160, 40, 190],
        }
    }
}

/// The marked goal zones on the table (named by where they are, as seen by the camera).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Zone {
    /// The zone on the left of the table.
    Left,
    /// The zone on the right of the table.
    Right,
}

impl Zone {
    /// Both zones.
    pub const ALL: [Zone; 2] = [Zone::Left, Zone::Right];

    /// The word used in ids and instructions.
    pub fn name(self) -> &'static str {
        match self {
            Zone::Left => "left",
            Zone::Right => "right",
        }
    }
}

/// The task families of the issue; composites chain 2–4 subtasks of the other families.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum TaskFamily {
    /// Move the gripper to a block.
    Reach,
    /// Pick a block up and put it in the bin.
    PickPlaceBin,
    /// Pick a block up and put it in a goal zone.
    PickPlaceZone,
    /// Push a block (gripper closed, not carrying) into a goal zone.
    Push,
    /// A sequence of 2–4 of the above.
    Composite,
}

impl TaskFamily {
    /// Every family, in a fixed order.
    pub const ALL: [TaskFamily; 5] = [
        TaskFamily::Reach,
        TaskFamily::PickPlaceBin,
        TaskFamily::PickPlaceZone,
        TaskFamily::Push,
        TaskFamily::Composite,
    ];

    /// The family's name in ids, the data set index and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            TaskFamily::Reach => "reach",
            TaskFamily::PickPlaceBin => "pick_place_bin",
            TaskFamily::PickPlaceZone => "pick_place_zone",
            TaskFamily::Push => "push",
            TaskFamily::Composite => "composite",
        }
    }
}

impl fmt::Display for TaskFamily {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TaskFamily {
    type Err = TaskError;
    fn from_str(s: &str) -> Result<Self, TaskError> {
        TaskFamily::ALL
            .into_iter()
            .find(|f| f.name() == s)
            .ok_or_else(|| TaskError::UnknownFamily(s.to_string()))
    }
}

/// What one subtask asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SubtaskKind {
    /// Bring the gripper to the block.
    Reach,
    /// Carry the block into the bin and let go.
    PickPlaceBin,
    /// Carry the block into a zone and let go.
    PickPlaceZone(Zone),
    /// Push the block into a zone without carrying it.
    Push(Zone),
}

impl SubtaskKind {
    /// The single-subtask family of this kind.
    pub fn family(self) -> TaskFamily {
        match self {
            SubtaskKind::Reach => TaskFamily::Reach,
            SubtaskKind::PickPlaceBin => TaskFamily::PickPlaceBin,
            SubtaskKind::PickPlaceZone(_) => TaskFamily::PickPlaceZone,
            SubtaskKind::Push(_) => TaskFamily::Push,
        }
    }

    /// The zone this subtask targets, if any.
    pub fn zone(self) -> Option<Zone> {
        match self {
            SubtaskKind::PickPlaceZone(z) | SubtaskKind::Push(z) => Some(z),
            _ => None,
        }
    }
}

/// One step of a task: a kind and the block (by colour) it acts on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Subtask {
    /// What to do.
    pub kind: SubtaskKind,
    /// Which block.
    pub colour: Colour,
}

impl Subtask {
    /// The subtask's id, e.g. `push/blue/left`.
    pub fn id(&self) -> String {
        let fam = self.kind.family().name();
        match self.kind.zone() {
            Some(z) => format!("{fam}/{}/{}", self.colour.name(), z.name()),
            None => format!("{fam}/{}", self.colour.name()),
        }
    }

    /// The instruction clause for this subtask in phrasing `p` (taken modulo [`PHRASINGS`]).
    pub fn clause(&self, p: usize) -> String {
        let c = self.colour.name();
        let p = p % PHRASINGS;
        match self.kind {
            SubtaskKind::Reach => match p {
                0 => format!("reach the {c} block"),
                1 => format!("touch the {c} block"),
                2 => format!("go to the {c} block"),
                3 => format!("reach for the {c} cube"),
                4 => format!("approach the {c} brick"),
                _ => format!("touch the {c} cube with the gripper"),
            },
            SubtaskKind::PickPlaceBin => match p {
                0 => format!("put the {c} block in the bin"),
                1 => format!("pick up the {c} block and put it in the bin"),
                2 => format!("place the {c} block into the bin"),
                3 => format!("move the {c} cube to the bin"),
                4 => format!("drop the {c} block in the basket"),
                _ => format!("carry the {c} brick to the container"),
            },
            SubtaskKind::PickPlaceZone(z) => {
                let z = z.name();
                match p {
                    0 => format!("put the {c} block in the {z} zone"),
                    1 => format!("pick up the {c} block and place it on the {z} zone"),
                    2 => format!("place the {c} block onto the {z} pad"),
                    3 => format!("move the {c} cube to the {z} area"),
                    4 => format!("carry the {c} brick to the {z} target"),
                    _ => format!("set the {c} block down on the {z} square"),
                }
            }
            SubtaskKind::Push(z) => {
                let z = z.name();
                match p {
                    0 => format!("push the {c} block to the {z} zone"),
                    1 => format!("push the {c} block {z}"),
                    2 => format!("slide the {c} block to the {z} zone"),
                    3 => format!("shove the {c} cube towards the {z} pad"),
                    4 => format!("nudge the {c} block to the {z} area"),
                    _ => format!("slide the {c} brick {z}ward"),
                }
            }
        }
    }
}

/// A concrete task: its family and its subtasks in order (one for the single-stage families).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Task {
    /// The family (for composites, [`TaskFamily::Composite`]).
    pub family: TaskFamily,
    /// The subtasks, done in order; each acts on a different block.
    pub subtasks: Vec<Subtask>,
}

/// A task id or family name that could not be understood.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum TaskError {
    /// Not one of the family names.
    #[error(
        "unknown task family {0:?}; known: reach, pick_place_bin, pick_place_zone, push, composite"
    )]
    UnknownFamily(String),
    /// A subtask id that does not parse.
    #[error("bad subtask id {id:?}: {why}")]
    BadSubtask {
        /// The offending part of the id.
        id: String,
        /// What is wrong.
        why: &'static str,
    },
    /// A task with no subtasks, too many, or two acting on one block.
    #[error("bad task id {id:?}: {why}")]
    BadTask {
        /// The id.
        id: String,
        /// What is wrong.
        why: &'static str,
    },
}

fn parse_colour(s: &str) -> Option<Colour> {
    Colour::ALL.into_iter().find(|c| c.name() == s)
}

fn parse_zone(s: &str) -> Option<Zone> {
    Zone::ALL.into_iter().find(|z| z.name() == s)
}

impl FromStr for Subtask {
    type Err = TaskError;
    fn from_str(id: &str) -> Result<Self, TaskError> {
        let bad = |why| TaskError::BadSubtask {
            id: id.to_string(),
            why,
        };
        let parts: Vec<&str> = id.split('/').collect();
        let family: TaskFamily = parts[0].parse()?;
        let colour = parts
            .get(1)
            .and_then(|c| parse_colour(c))
            .ok_or_else(|| bad("second part must be a colour: red, green, blue, yellow, purple"))?;
        let zone = parts
            .get(2)
            .map(|z| parse_zone(z).ok_or_else(|| bad("zone must be left or right")));
        let kind = match (family, zone) {
            (TaskFamily::Reach, None) => SubtaskKind::Reach,
            (TaskFamily::PickPlaceBin, None) => SubtaskKind::PickPlaceBin,
            (TaskFamily::PickPlaceZone, Some(z)) => SubtaskKind::PickPlaceZone(z?),
            (TaskFamily::Push, Some(z)) => SubtaskKind::Push(z?),
            (TaskFamily::Composite, _) => {
                return Err(bad("composites are written as subtasks joined by '+'"));
            }
            (TaskFamily::PickPlaceZone | TaskFamily::Push, None) => {
                return Err(bad("this family needs a zone: FAMILY/COLOUR/ZONE"));
            }
            (TaskFamily::Reach | TaskFamily::PickPlaceBin, Some(_)) => {
                return Err(bad("this family takes no zone: FAMILY/COLOUR"));
            }
        };
        if parts.len() > 3 {
            return Err(bad("too many '/' parts"));
        }
        Ok(Subtask { kind, colour })
    }
}

impl Task {
    /// A task of one subtask.
    pub fn single(kind: SubtaskKind, colour: Colour) -> Self {
        Task {
            family: kind.family(),
            subtasks: vec![Subtask { kind, colour }],
        }
    }

    /// Sample a random task of `family` (colours, zones and, for composites, 2–4 subtasks).
    ///
    /// Composites use each destination (bin, left zone, right zone) at most once so that placed
    /// blocks never have to share a spot; reach subtasks may repeat.
    pub fn sample(family: TaskFamily, rng: &mut Rng) -> Task {
        let mut colours = Colour::ALL;
        rng.shuffle(&mut colours);
        let zone = |rng: &mut Rng| Zone::ALL[rng.below(2)];
        let kind_of = |f: TaskFamily, rng: &mut Rng| match f {
            TaskFamily::Reach => SubtaskKind::Reach,
            TaskFamily::PickPlaceBin => SubtaskKind::PickPlaceBin,
            TaskFamily::PickPlaceZone => SubtaskKind::PickPlaceZone(zone(rng)),
            _ => SubtaskKind::Push(zone(rng)),
        };
        if family != TaskFamily::Composite {
            return Task::single(kind_of(family, rng), colours[0]);
        }
        let n = 2 + rng.below(MAX_SUBTASKS - 1);
        let mut subtasks = Vec::with_capacity(n);
        let (mut bin_used, mut zones_used) = (false, [false; 2]);
        for &colour in colours.iter().take(n) {
            // Retry until a kind whose destination is still free comes up; reach is always free.
            let kind = loop {
                let f = TaskFamily::ALL[rng.below(4)];
                let k = kind_of(f, rng);
                let free = match k {
                    SubtaskKind::Reach => true,
                    SubtaskKind::PickPlaceBin => !bin_used,
                    SubtaskKind::PickPlaceZone(z) | SubtaskKind::Push(z) => !zones_used[z as usize],
                };
                if free {
                    break k;
                }
            };
            match kind {
                SubtaskKind::PickPlaceBin => bin_used = true,
                SubtaskKind::PickPlaceZone(z) | SubtaskKind::Push(z) => {
                    zones_used[z as usize] = true
                }
                SubtaskKind::Reach => {}
            }
            subtasks.push(Subtask { kind, colour });
        }
        Task {
            family: TaskFamily::Composite,
            subtasks,
        }
    }

    /// The task's id: its subtask ids joined by `+`.
    pub fn id(&self) -> String {
        let ids: Vec<String> = self.subtasks.iter().map(Subtask::id).collect();
        ids.join("+")
    }

    /// Parse an id written by [`Task::id`].
    pub fn from_id(id: &str) -> Result<Task, TaskError> {
        let bad = |why| TaskError::BadTask {
            id: id.to_string(),
            why,
        };
        let subtasks = id
            .split('+')
            .map(|s| s.trim().parse())
            .collect::<Result<Vec<Subtask>, _>>()?;
        if subtasks.is_empty() || subtasks.len() > MAX_SUBTASKS {
            return Err(bad("a task has 1 to 4 subtasks"));
        }
        for (i, a) in subtasks.iter().enumerate() {
            if subtasks[..i].iter().any(|b| b.colour == a.colour) {
                return Err(bad("each subtask must act on a different colour"));
            }
        }
        let family = if subtasks.len() == 1 {
            subtasks[0].kind.family()
        } else {
            TaskFamily::Composite
        };
        Ok(Task { family, subtasks })
    }

    /// The instruction text in phrasing `p` (see [`PHRASINGS`], [`is_held_out`]).
    pub fn instruction(&self, p: usize) -> String {
        const CONNECTORS: [&str; PHRASINGS] = [
            ", then ",
            " and then ",
            ". then ",
            ", after that ",
            "; then ",
            ", and after that ",
        ];
        let clauses: Vec<String> = self.subtasks.iter().map(|s| s.clause(p)).collect();
        clauses.join(CONNECTORS[p % PHRASINGS])
    }

    /// The colours of the blocks the task acts on, in subtask order.
    pub fn colours(&self) -> impl Iterator<Item = Colour> + '_ {
        self.subtasks.iter().map(|s| s.colour)
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.id())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_round_trip_for_every_family() {
        let mut rng = Rng::new(3);
        for fam in TaskFamily::ALL {
            for _ in 0..50 {
                let t = Task::sample(fam, &mut rng);
                assert_eq!(t.family, fam);
                let back = Task::from_id(&t.id()).unwrap();
                assert_eq!(back, t, "{}", t.id());
            }
        }
        assert_eq!(
            Task::from_id("pick_place_bin/red+push/blue/left")
                .unwrap()
                .instruction(0),
            "put the red block in the bin, then push the blue block to the left zone"
        );
    }

    #[test]
    fn composites_have_two_to_four_distinct_blocks_and_free_destinations() {
        let mut rng = Rng::new(9);
        let mut lengths = [0usize; 5];
        for _ in 0..300 {
            let t = Task::sample(TaskFamily::Composite, &mut rng);
            lengths[t.subtasks.len()] += 1;
            let mut dests = Vec::new();
            for s in &t.subtasks {
                match s.kind {
                    SubtaskKind::Reach => {}
                    SubtaskKind::PickPlaceBin => dests.push(99),
                    SubtaskKind::PickPlaceZone(z) | SubtaskKind::Push(z) => dests.push(z as usize),
                }
            }
            let n = dests.len();
            dests.sort();
            dests.dedup();
            assert_eq!(dests.len(), n, "{}", t.id());
        }
        assert!(
            lengths[2] > 0 && lengths[3] > 0 && lengths[4] > 0,
            "{lengths:?}"
        );
    }

    #[test]
    fn bad_ids_are_refused_with_a_reason() {
        for (id, want) in [
            ("fly/red", "unknown task family"),
            ("reach/pink", "colour"),
            ("push/red", "needs a zone"),
            ("reach/red/left", "takes no zone"),
            ("push/red/up", "left or right"),
            ("reach/red+push/red/left", "different colour"),
        ] {
            let e = Task::from_id(id).unwrap_err().to_string();
            assert!(e.contains(want), "{id}: {e}");
        }
    }

    #[test]
    fn phrasings_differ_and_held_out_split_is_fixed() {
        let t = Task::from_id("push/green/right").unwrap();
        let all: std::collections::HashSet<String> =
            (0..PHRASINGS).map(|p| t.instruction(p)).collect();
        assert_eq!(all.len(), PHRASINGS);
        assert!(!is_held_out(0) && !is_held_out(HELD_OUT_FROM - 1));
        assert!(is_held_out(HELD_OUT_FROM) && is_held_out(PHRASINGS - 1));
    }
}
