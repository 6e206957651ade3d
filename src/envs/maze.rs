//! Le et al.'s (2018) maze navigation domain, rebuilt from the facts of the authors' code
//! (`shared/research/maze-domain.md`): the environment, its value-iteration teacher as a
//! two-level hilt program, and the judge the interactive drivers ask.
//!
//! - **Grid.** 17×17 cells `(x, y)`, `x` west→east, `y` north→south. Walls on every
//!   `x, y ∈ {0, 4, 8, 12, 16}`: 4×4 rooms with 3×3 interiors. Between neighbouring rooms lies a
//!   wall *segment* of 3 cells; there are 24 interior segments. A map opens 10–21 of them, one
//!   door cell each (drawn uniformly among the segment's 3 cells, as the authors' per-reset
//!   jitter of a door by −1/0/+1 does).
//! - **Start and goal** are distinct corners among `(1,1), (1,15), (15,1), (15,15)`; the goal
//!   is reachable and, as in every one of the authors' maps, at least [`MIN_ROOM_HOPS`] room
//!   hops away (they measured 34–64 step BFS paths; this generator gives the same range).
//! - **Actions** `north` (y−1), `south`, `west` (x−1), `east`, deterministic. A move from a
//!   free cell always happens, even into a wall; in a wall the agent is trapped: a move happens
//!   only onto an already visited cell. Visited cells are the start and every free cell entered
//!   (never walls nor the goal). On the goal the episode is over: further actions do nothing.
//!   [`HORIZON`] = 100 actions; success = the goal reached within them.
//! - **Observation**: the authors' 17×17×3 image, `[x][y][c]`, sent channel-major as
//!   `[c][x][y]` (867 floats; the *row* is `x`): channel 0 is 0.4 at the agent; channel 1 is
//!   1.0 on walls and −0.5 on visited cells (the trail); channel 2 is −1.0 on the goal.
//! - **Maps from seeds.** Map `i` of seed `s` is drawn from its own generator,
//!   `StdRng::seed_from_u64(map_seed(s, i))`, so `generate(n, s, ..)`, `instances(n, s)`,
//!   `episodes(s)` and `teaching(s)` all walk maps `(s, 0), (s, 1), …` and every shorter list
//!   is a prefix of a longer one. The authors' split (1,000 training and 1,000 disjoint test
//!   maps) is seed [`TRAIN_SEED`] for training and [`TEST_SEED`] for testing:
//!   `hilt gen maze --seed 0 --traces 1000` and `hilt rollout --env maze --seed 1 --episodes
//!   1000`; a test checks the two sets share no map.
//!
//! The teacher is the authors' expert: value iteration at reset (−0.01 per cell, walls
//! terminal −1, goal terminal +1, γ = 0.99, 0.8 intended + 0.05 in each of the 4 directions,
//! stopping at δ < 0.001(1−γ)/γ, ties N, S, W, E), and when trapped, a step to the visited
//! neighbour of highest value. As a hilt hierarchy the root `navigate` calls `go_north`,
//! `go_south`, `go_west`, `go_east` (an option ends on the first cell inside the neighbouring
//! room in its direction, relative to where it started) and `stay` (chosen in the goal's
//! room; it never ends before the goal, where the episode does); each calls the four actions.

use std::sync::Arc;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};

use crate::domain::{ActionId, ActionSpec, Hierarchy, HierarchySpec, ProcedureSpec, Schema, Trace};
use crate::learn::rollout::{DecisionRef, Episode, Expert, Rollout, Segment};
use crate::policy::executor::{Choice, Frame};

pub const SIZE: usize = 17;
pub const CELLS: usize = SIZE * SIZE;
pub const OBSERVATION_DIM: usize = 3 * CELLS;
/// Primitive steps per episode.
pub const HORIZON: usize = 100;
pub const ACTIONS: [&str; 4] = ["north", "south", "west", "east"];
/// The root's callees, in the order of the authors' macro actions (N0 S1 W2 E3 Stay4).
pub const OPTIONS: [&str; 5] = ["go_north", "go_south", "go_west", "go_east", "stay"];
pub const ROOT: &str = "navigate";
/// The one procedure of [`flat_hierarchy`].
pub const FLAT_ROOT: &str = "act";
/// The parametrized option of [`go_hierarchy`]: `go(direction)`, its argument an index of
/// [`ACTIONS`] (N0 S1 W2 E3), ending as the option `OPTIONS[direction]` does.
pub const GO: &str = "go";
pub const STAY: usize = 4;
pub const CORNERS: [Pos; 4] = [(1, 1), (1, 15), (15, 1), (15, 15)];
pub const SEGMENTS: usize = 24;
pub const MIN_DOORS: usize = 10;
pub const MAX_DOORS: usize = 21;
/// Fewest room-to-room moves from the start's room to the goal's (the authors' maps: ≥ 9).
pub const MIN_ROOM_HOPS: usize = 9;
/// The seed of the training maps (the authors' ids 0–999).
pub const TRAIN_SEED: u64 = 0;
/// The seed of the held-out test maps (the authors' ids 1000–1999).
pub const TEST_SEED: u64 = 1;
pub const GAMMA: f64 = 0.99;
/// Unit moves of the actions N, S, W, E.
pub const MOVES: [(i32, i32); 4] = [(0, -1), (0, 1), (-1, 0), (1, 0)];

/// A cell `(x, y)`.
pub type Pos = (usize, usize);

/// The observation index of cell `p` in channel 0 (row `x`, column `y`).
pub fn cell(p: Pos) -> usize {
    p.0 * SIZE + p.1
}

fn step_to(p: Pos, a: usize) -> Option<Pos> {
    let (dx, dy) = MOVES[a];
    let x = p.0 as i32 + dx;
    let y = p.1 as i32 + dy;
    let ok = |v: i32| (0..SIZE as i32).contains(&v);
    (ok(x) && ok(y)).then_some((x as usize, y as usize))
}

/// On a wall line of the fixed layout (before doors are opened).
pub fn on_wall_line(p: Pos) -> bool {
    p.0.is_multiple_of(4) || p.1.is_multiple_of(4)
}

/// The room of a cell inside one, `(x / 4, y / 4)`; `None` on a wall line (a door cell).
pub fn room(p: Pos) -> Option<(usize, usize)> {
    (!on_wall_line(p)).then_some((p.0 / 4, p.1 / 4))
}

/// The 3 cells of interior wall segment `s` (0..24): 0–11 vertical walls `x ∈ {4, 8, 12}`
/// between the rooms of a row, 12–23 horizontal walls `y ∈ {4, 8, 12}` between the rooms of a
/// column.
pub fn segment_cells(s: usize) -> [Pos; 3] {
    assert!(s < SEGMENTS);
    let (wall, room) = (4 * (1 + (s % 12) / 4), 4 * (s % 4));
    if s < 12 {
        [(wall, room + 1), (wall, room + 2), (wall, room + 3)]
    } else {
        [(room + 1, wall), (room + 2, wall), (room + 3, wall)]
    }
}

/// The two rooms segment `s` separates.
pub fn segment_rooms(s: usize) -> [(usize, usize); 2] {
    let [a, _, _] = segment_cells(s);
    if s < 12 {
        [(a.0 / 4 - 1, a.1 / 4), (a.0 / 4, a.1 / 4)]
    } else {
        [(a.0 / 4, a.1 / 4 - 1), (a.0 / 4, a.1 / 4)]
    }
}

/// The seed of map `i` of seed `seed` (splitmix64 of both, so nearby seeds share no maps).
pub fn map_seed(seed: u64, i: u64) -> u64 {
    let mix = |mut z: u64| {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    mix(mix(seed) ^ i.wrapping_mul(0xD6E8_FEB8_6659_FD93))
}

/// One maze instance: the layout with its doors, the start and the goal.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Map {
    pub start: Pos,
    pub goal: Pos,
    /// The door cell of each open segment, by segment.
    pub doors: Vec<(usize, Pos)>,
    wall: Vec<bool>,
}

impl Map {
    /// A map with the given open segments (`(segment, door cell)`); panics on a door that is
    /// not a cell of its segment or a start/goal that is not a distinct corner.
    pub fn new(start: Pos, goal: Pos, mut doors: Vec<(usize, Pos)>) -> Map {
        assert!(CORNERS.contains(&start) && CORNERS.contains(&goal) && start != goal);
        doors.sort_unstable();
        let mut wall = vec![false; CELLS];
        for x in 0..SIZE {
            for y in 0..SIZE {
                wall[cell((x, y))] = on_wall_line((x, y));
            }
        }
        for (i, &(s, d)) in doors.iter().enumerate() {
            assert!(
                segment_cells(s).contains(&d),
                "door {d:?} is not on segment {s}"
            );
            assert!(i == 0 || doors[i - 1].0 != s, "segment {s} has two doors");
            wall[cell(d)] = false;
        }
        Map {
            start,
            goal,
            doors,
            wall,
        }
    }

    /// Map `i` of seed `seed` (see the module's documentation).
    pub fn draw(seed: u64, i: u64) -> Map {
        Map::random(&mut rand::rngs::StdRng::seed_from_u64(map_seed(seed, i)))
    }

    /// A random map: 10–21 segments opened, one door cell each, distinct start and goal
    /// corners at least [`MIN_ROOM_HOPS`] room hops apart (drawn again until they are).
    pub fn random(rng: &mut impl Rng) -> Map {
        loop {
            let open = rng.random_range(MIN_DOORS..=MAX_DOORS);
            let mut segments: Vec<usize> = (0..SEGMENTS).collect();
            segments.shuffle(rng);
            let doors = segments[..open]
                .iter()
                .map(|&s| (s, segment_cells(s)[rng.random_range(0..3)]))
                .collect();
            let start = CORNERS[rng.random_range(0..4)];
            let goal = loop {
                let g = CORNERS[rng.random_range(0..4)];
                if g != start {
                    break g;
                }
            };
            let map = Map::new(start, goal, doors);
            if map.room_hops().is_some_and(|h| h >= MIN_ROOM_HOPS) {
                return map;
            }
        }
    }

    /// The map as the dashboard's instance field writes it: `start 1,1; goal 15,15; doors 4,2 …`.
    pub fn instance_text(&self) -> String {
        let cell = |p: Pos| format!("{},{}", p.0, p.1);
        let doors: Vec<String> = self.doors.iter().map(|&(_, d)| cell(d)).collect();
        format!(
            "start {}; goal {}; doors {}",
            cell(self.start),
            cell(self.goal),
            doors.join(" ")
        )
    }

    pub fn is_wall(&self, p: Pos) -> bool {
        self.wall[cell(p)]
    }

    /// Fewest room-to-room moves from the start's room to the goal's, through open segments.
    pub fn room_hops(&self) -> Option<usize> {
        let id = |r: (usize, usize)| r.0 * 4 + r.1;
        let mut dist = [usize::MAX; 16];
        let from = id(room(self.start).expect("a corner is in a room"));
        dist[from] = 0;
        let mut queue = std::collections::VecDeque::from([from]);
        while let Some(r) = queue.pop_front() {
            for &(s, _) in &self.doors {
                let [a, b] = segment_rooms(s).map(id);
                let next = if a == r {
                    b
                } else if b == r {
                    a
                } else {
                    continue;
                };
                if dist[next] == usize::MAX {
                    dist[next] = dist[r] + 1;
                    queue.push_back(next);
                }
            }
        }
        let d = dist[id(room(self.goal).expect("a corner is in a room"))];
        (d != usize::MAX).then_some(d)
    }

    /// Length of a shortest path from the start to the goal over free cells (BFS).
    pub fn shortest_path(&self) -> Option<usize> {
        let mut dist = vec![usize::MAX; CELLS];
        dist[cell(self.start)] = 0;
        let mut queue = std::collections::VecDeque::from([self.start]);
        while let Some(p) = queue.pop_front() {
            if p == self.goal {
                return Some(dist[cell(p)]);
            }
            for a in 0..4 {
                if let Some(q) = step_to(p, a).filter(|&q| !self.is_wall(q)) {
                    if dist[cell(q)] == usize::MAX {
                        dist[cell(q)] = dist[cell(p)] + 1;
                        queue.push_back(q);
                    }
                }
            }
        }
        None
    }
}

/// The expert's plan for a map: value iteration as the authors run it at every reset.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// `U(s)` per cell ([`cell`] order).
    pub value: Vec<f64>,
    /// The greedy action per free cell; `None` on the terminal cells (walls and the goal).
    pub policy: Vec<Option<usize>>,
    /// Sweeps value iteration took.
    pub sweeps: usize,
}

impl Plan {
    /// aima's `value_iteration` on the authors' `MazeMDP`: synchronous sweeps from `U = 0`,
    /// `U'(s) = R(s) + γ max_a Σ p·U(s')` with the 0.8 + 4 × 0.05 slip model (a move off the
    /// grid stays), terminals `U = R`; it returns the iterate *before* the sweep whose change
    /// fell under `0.001(1−γ)/γ`, and `best_policy` takes the first action of highest expected
    /// utility in N, S, W, E order. Sums run in the authors' order, so ties break as theirs.
    pub fn new(map: &Map) -> Plan {
        let terminal = |c: usize| map.wall[c] || c == cell(map.goal);
        let reward = |c: usize| {
            if map.wall[c] {
                -1.0
            } else if c == cell(map.goal) {
                1.0
            } else {
                -0.01
            }
        };
        // Successor cells: the intended move, then the slips N, S, W, E.
        let go = |p: Pos, a: usize| cell(step_to(p, a).unwrap_or(p));
        let expected = |u: &[f64], p: Pos, a: usize| {
            let mut s = 0.8 * u[go(p, a)];
            for b in 0..4 {
                s += 0.05 * u[go(p, b)];
            }
            s
        };
        let cells: Vec<Pos> = (0..SIZE)
            .flat_map(|x| (0..SIZE).map(move |y| (x, y)))
            .collect();
        let epsilon = 0.001 * (1.0 - GAMMA) / GAMMA;
        let mut next = vec![0.0; CELLS];
        let mut sweeps = 0;
        let value = loop {
            let u = next.clone();
            let mut delta: f64 = 0.0;
            for &p in &cells {
                let c = cell(p);
                next[c] = if terminal(c) {
                    reward(c)
                } else {
                    let best = (0..4)
                        .map(|a| expected(&u, p, a))
                        .fold(f64::NEG_INFINITY, f64::max);
                    reward(c) + GAMMA * best
                };
                delta = delta.max((next[c] - u[c]).abs());
            }
            sweeps += 1;
            if delta < epsilon {
                break u;
            }
        };
        let policy = cells
            .iter()
            .map(|&p| {
                (!terminal(cell(p))).then(|| {
                    let mut best = 0;
                    for a in 1..4 {
                        if expected(&value, p, a) > expected(&value, p, best) {
                            best = a;
                        }
                    }
                    best
                })
            })
            .collect();
        Plan {
            value,
            policy,
            sweeps,
        }
    }
}

/// An episode on one map: where the agent is, which cells it has visited, its trail.
#[derive(Debug, Clone, PartialEq)]
pub struct Env {
    pub map: Arc<Map>,
    pub pos: Pos,
    visited: Vec<bool>,
    /// The agent's cell before every action and after the last (`trail[t]` = at step `t`).
    pub trail: Vec<Pos>,
}

impl Env {
    pub fn new(map: Arc<Map>) -> Env {
        let mut visited = vec![false; CELLS];
        visited[cell(map.start)] = true;
        Env {
            pos: map.start,
            trail: vec![map.start],
            visited,
            map,
        }
    }

    pub fn visited(&self, p: Pos) -> bool {
        self.visited[cell(p)]
    }
    pub fn at_goal(&self) -> bool {
        self.pos == self.map.goal
    }
    pub fn trapped(&self) -> bool {
        self.map.is_wall(self.pos)
    }
    /// Actions taken so far.
    pub fn steps(&self) -> usize {
        self.trail.len() - 1
    }

    /// The authors' deterministic `_update`: from a free cell the move always happens (into a
    /// wall too); from a wall only onto a visited cell. Nothing moves once on the goal.
    pub fn act(&mut self, a: usize) {
        assert!(a < 4, "the maze has 4 actions, not {}", a + 1);
        if !self.at_goal() {
            let next = step_to(self.pos, a);
            if !self.trapped() {
                self.pos = next.expect("a free cell is inside the border walls");
            } else if let Some(q) = next.filter(|&q| self.visited(q)) {
                self.pos = q;
            }
            if !self.trapped() && !self.at_goal() {
                self.visited[cell(self.pos)] = true;
            }
        }
        self.trail.push(self.pos);
    }

    /// `[c][x][y]`: the agent (0.4), walls (1.0) and visited cells (−0.5), the goal (−1.0).
    pub fn observation(&self) -> Vec<f32> {
        let mut o = vec![0.0; OBSERVATION_DIM];
        o[cell(self.pos)] = 0.4;
        for c in 0..CELLS {
            if self.map.wall[c] {
                o[CELLS + c] = 1.0;
            } else if self.visited[c] {
                o[CELLS + c] = -0.5;
            }
        }
        o[2 * CELLS + cell(self.map.goal)] = -1.0;
        o
    }

    /// The trapped agent's way out: the direction of the visited neighbour of highest value
    /// (first in N, S, W, E order), as the authors label it.
    pub fn escape(&self, plan: &Plan) -> usize {
        let mut best = None;
        let mut max_value = -1.0;
        for a in 0..4 {
            if let Some(q) = step_to(self.pos, a).filter(|&q| self.visited(q)) {
                if plan.value[cell(q)] > max_value {
                    max_value = plan.value[cell(q)];
                    best = Some(a);
                }
            }
        }
        // A wall is only ever entered from a visited cell, so there is one.
        best.unwrap_or(0)
    }

    /// The teacher's primitive action here, toward the final goal.
    pub fn expert_action(&self, plan: &Plan) -> usize {
        if self.trapped() {
            self.escape(plan)
        } else {
            plan.policy[cell(self.pos)].unwrap_or(0)
        }
    }

    /// The authors' `identify_optimal_macro_action` at the agent's cell: `stay` in the goal's
    /// room; on a door cell the expert's direction; otherwise the direction of the next room
    /// the expert's path enters. Trapped, it asks from the cell the expert would escape to (the
    /// authors' intent; their code crashes there).
    pub fn expert_option(&self, plan: &Plan) -> usize {
        // A trapped agent's escape is a visited, so free, cell.
        let p = if self.trapped() {
            step_to(self.pos, self.escape(plan)).unwrap_or(self.pos)
        } else {
            self.pos
        };
        let goal_room = room(self.map.goal);
        let start_room = room(p);
        if start_room == goal_room {
            return STAY;
        }
        let Some(start_room) = start_room else {
            return plan.policy[cell(p)].unwrap_or(0);
        };
        let mut q = p;
        for _ in 0..CELLS {
            let Some(a) = plan.policy[cell(q)] else {
                break;
            };
            q = step_to(q, a).unwrap_or(q);
            if let Some(r) = room(q).filter(|&r| r != start_room) {
                let shift = (
                    r.0 as i32 - start_room.0 as i32,
                    r.1 as i32 - start_room.1 as i32,
                );
                return MOVES.iter().position(|&m| m == shift).unwrap_or(STAY);
            }
        }
        STAY
    }
}

/// `β_g` (the authors' `check_goal_achieve`): option `option` started at `from` is done at
/// `at`, the first cell inside the neighbouring room in its direction. `stay` never is.
pub fn option_done(option: usize, from: Pos, at: Pos) -> bool {
    let ((x, y), (fx, fy)) = (at, from);
    match option {
        0 => y % 4 == 3 && y < 15 && y < fy && x / 4 == fx / 4,
        1 => y % 4 == 1 && y > 1 && y > fy && x / 4 == fx / 4,
        2 => x % 4 == 3 && x < 15 && x < fx && y / 4 == fy / 4,
        3 => x % 4 == 1 && x > 1 && x > fx && y / 4 == fy / 4,
        _ => false,
    }
}

pub fn schema() -> Schema {
    Schema::new(
        OBSERVATION_DIM,
        ACTIONS.iter().map(|a| ActionSpec::named(*a)).collect(),
        0,
    )
    .and_then(|s| s.with_observation_shape([3, SIZE, SIZE]))
    .expect("the maze schema is valid")
}

/// The root meta-controller over the five options, each over the four actions.
pub fn hierarchy_spec() -> HierarchySpec {
    let p = |name: &str, calls: Vec<String>| ProcedureSpec {
        name: name.into(),
        calls,
        clocked: false,
        sees_last_call: true,
        arg_size: 0,
    };
    let actions: Vec<String> = ACTIONS.iter().map(|a| a.to_string()).collect();
    let mut procedures = vec![p(ROOT, OPTIONS.iter().map(|o| o.to_string()).collect())];
    procedures.extend(OPTIONS.iter().map(|o| p(o, actions.clone())));
    HierarchySpec {
        root: ROOT.into(),
        procedures,
    }
}

pub fn hierarchy() -> Hierarchy {
    Hierarchy::new(hierarchy_spec(), &schema()).expect("the maze hierarchy is valid")
}

/// The maze with one parametrized option (issue 13's public proof of learned arguments): the
/// root `navigate` calls `go(direction)` (`arg_size` 4, the direction an index of
/// [`ACTIONS`]) and `stay`; each calls the four actions. `go(d)` is the option `OPTIONS[d]`.
pub fn go_hierarchy_spec() -> HierarchySpec {
    let p = |name: &str, arg_size: u32| ProcedureSpec {
        name: name.into(),
        calls: ACTIONS.iter().map(|a| a.to_string()).collect(),
        clocked: false,
        sees_last_call: true,
        arg_size,
    };
    HierarchySpec {
        root: ROOT.into(),
        procedures: vec![
            ProcedureSpec {
                name: ROOT.into(),
                calls: vec![GO.into(), OPTIONS[STAY].into()],
                clocked: false,
                sees_last_call: true,
                arg_size: 0,
            },
            p(GO, 4),
            p(OPTIONS[STAY], 0),
        ],
    }
}

pub fn go_hierarchy() -> Hierarchy {
    Hierarchy::new(go_hierarchy_spec(), &schema()).expect("the go(direction) maze is valid")
}

/// The flat policy of Le et al.'s flat baselines: one procedure, [`FLAT_ROOT`], calling the
/// four actions (unclocked, as the maze's procedures are).
pub fn flat_hierarchy_spec() -> HierarchySpec {
    HierarchySpec {
        root: FLAT_ROOT.into(),
        procedures: vec![ProcedureSpec {
            name: FLAT_ROOT.into(),
            calls: ACTIONS.iter().map(|a| a.to_string()).collect(),
            clocked: false,
            sees_last_call: true,
            arg_size: 0,
        }],
    }
}

pub fn flat_hierarchy() -> Hierarchy {
    Hierarchy::new(flat_hierarchy_spec(), &schema()).expect("the flat maze hierarchy is valid")
}

/// The teacher's decision for frame `f` with the agent in `env` (whose trail gives where the
/// frame's option started: `f.tau` steps ago, each of an option's steps being an action), in
/// the maze's hierarchy or the [flat](flat_hierarchy) one (whose root calls the expert's
/// action and terminates on the goal).
pub fn teacher_choice(env: &Env, plan: &Plan, h: &Hierarchy, f: &Frame) -> Choice {
    let call = |callee: usize| Choice::Call { callee, arg: None };
    let name = h.procedure(f.proc).name.as_str();
    if name == FLAT_ROOT {
        return if env.at_goal() && f.tau > 0 {
            Choice::Terminate
        } else {
            call(env.expert_action(plan))
        };
    }
    if name == ROOT {
        return if env.at_goal() && f.tau > 0 {
            Choice::Terminate
        } else {
            option_choice(h, f.proc, env.expert_option(plan))
        };
    }
    let option = frame_option(h, f);
    let from = env.trail[env.steps().saturating_sub(f.tau as usize)];
    let done = env.at_goal() || (!env.trapped() && option_done(option, from, env.pos));
    if done && f.tau > 0 {
        Choice::Terminate
    } else {
        call(env.expert_action(plan))
    }
}

/// The option (an index of [`OPTIONS`]) a frame of `h` below the root pursues: its
/// procedure's, or for `go(d)` direction `d` (the argument's one-hot).
pub fn frame_option(h: &Hierarchy, f: &Frame) -> usize {
    let name = h.procedure(f.proc).name.as_str();
    if name == GO {
        return f
            .arg
            .iter()
            .position(|&v| v > 0.5)
            .expect("go has a direction");
    }
    OPTIONS
        .iter()
        .position(|o| *o == name)
        .expect("a maze procedure")
}

/// The root's call of option `option` (an index of [`OPTIONS`]) in `h`: the option's own
/// procedure, or `go(option)` where the root calls `go`.
pub fn option_choice(h: &Hierarchy, root: usize, option: usize) -> Choice {
    let p = h.procedure(root);
    let named = |n: &str| p.callees.iter().position(|&c| h.callee_name(c) == n);
    match named(OPTIONS[option]) {
        Some(callee) => Choice::Call { callee, arg: None },
        None => Choice::Call {
            callee: named(GO).expect("the root calls the options or go"),
            arg: Some(option as u32),
        },
    }
}

/// The option (an index of [`OPTIONS`]) the root's `choice` calls in `h`.
pub fn chosen_option(h: &Hierarchy, root: usize, callee: usize, arg: Option<u32>) -> usize {
    let name = h.callee_name(h.procedure(root).callees[callee]);
    if name == GO {
        return arg.map_or(0, |a| a as usize);
    }
    OPTIONS.iter().position(|o| *o == name).unwrap_or(STAY)
}

/// The teacher's annotated demonstration on `map` (with `plan`). With DART noise `noise` the
/// environment executes a uniformly random action instead of the teacher's with that
/// probability per step, and the trace records the teacher's intended action (see
/// [`super::demo::record`]); a demonstration that has not reached the goal after [`HORIZON`]
/// actions ends there (only possible with noise).
pub fn demonstrate(map: &Arc<Map>, plan: &Plan, noise: f64, rng: &mut impl Rng) -> Trace {
    demonstrate_in(&hierarchy(), map, plan, noise, rng)
}

/// [`demonstrate`] through hierarchy `h`: the maze's own or [`flat_hierarchy`].
pub fn demonstrate_in(
    h: &Hierarchy,
    map: &Arc<Map>,
    plan: &Plan,
    noise: f64,
    rng: &mut impl Rng,
) -> Trace {
    let mut env = Env::new(map.clone());
    super::demo::record(&mut env, h, &schema(), HORIZON, noise, rng, |env, f| {
        Ok(teacher_choice(env, plan, h, f))
    })
}

/// Map `i` of `seed` with its plan.
fn planned(seed: u64, i: u64) -> (Arc<Map>, Arc<Plan>) {
    let map = Arc::new(Map::draw(seed, i));
    let plan = Arc::new(Plan::new(&map));
    (map, plan)
}

/// `count` annotated teacher demonstrations on maps `(seed, 0..count)`, with DART noise
/// `noise` (its own stream per map, so the maps are those of `noise` = 0).
pub fn generate(count: usize, seed: u64, noise: f64) -> Vec<Trace> {
    generate_in(&hierarchy(), count, seed, noise)
}

/// [`generate`] annotated in hierarchy `h` (the maze's, [`go_hierarchy`] or the flat one).
pub fn generate_in(h: &Hierarchy, count: usize, seed: u64, noise: f64) -> Vec<Trace> {
    (0..count as u64)
        .map(|i| {
            let (map, plan) = planned(seed, i);
            let mut rng = rand::rngs::StdRng::seed_from_u64(map_seed(seed, i) ^ 0xDA27_DA27);
            demonstrate_in(h, &map, &plan, noise, &mut rng)
        })
        .collect()
}

/// Instances `(seed, 0..count)` with the teacher's demonstrations and judges in `h`.
fn instances_in(h: &Hierarchy, count: usize, seed: u64) -> Vec<super::Instance> {
    (0..count as u64)
        .map(|i| {
            let (map, plan) = planned(seed, i);
            let rng = &mut rand::rngs::StdRng::seed_from_u64(0);
            super::Instance {
                episode: Box::new(Env::new(map.clone())),
                demonstration: demonstrate_in(h, &map, &plan, 0.0, rng),
                judge: Box::new(Judge::in_hierarchy(h.clone(), map, plan)),
            }
        })
        .collect()
}

impl Episode for Env {
    fn task(&self) -> Vec<f32> {
        Vec::new()
    }
    fn observation(&self) -> Vec<f32> {
        Env::observation(self)
    }
    fn act(&mut self, action: ActionId, _arg: Option<u32>) {
        Env::act(self, action)
    }
}

/// The teacher as a judge of a learner's rollout on one map.
///
/// - `label`: [`teacher_choice`] in the state the learner was in (the root: the authors'
///   high-level label; an option: terminate where `β_g` holds, else the expert's action toward
///   the final goal, the escape when trapped).
/// - `inspect_full`: the goal reached within [`HORIZON`] actions.
/// - `inspect_low`: `β_g` of the segment's option on the segment's last cell (where control
///   came back to the root, or the episode's last cell), relative to its first; for `stay`, the
///   goal reached (the authors' `β` for stay is never true, but a stay segment is only ever
///   inspected in an episode that failed, where both answers are "fail").
pub struct Judge {
    start: Env,
    plan: Arc<Plan>,
    h: Hierarchy,
}

impl Judge {
    pub fn new(map: Arc<Map>, plan: Arc<Plan>) -> Judge {
        Judge::in_hierarchy(hierarchy(), map, plan)
    }

    /// The judge of rollouts of policies over `h`: the maze's hierarchy or [`flat_hierarchy`].
    pub fn in_hierarchy(h: Hierarchy, map: Arc<Map>, plan: Arc<Plan>) -> Judge {
        Judge {
            start: Env::new(map),
            plan,
            h,
        }
    }

    /// The episode after the actions of the rollout's first `steps` steps.
    fn state_at(&self, rollout: &Rollout, steps: usize) -> Env {
        let mut env = self.start.clone();
        for s in &rollout.steps[..steps.min(rollout.steps.len())] {
            if let Some(a) = s.action {
                env.act(a);
            }
        }
        env
    }
}

impl Expert for Judge {
    fn label(&self, rollout: &Rollout, at: DecisionRef) -> Choice {
        let env = self.state_at(rollout, at.step);
        let frame = &rollout.steps[at.step].decisions[at.decision].frame;
        teacher_choice(&env, &self.plan, &self.h, frame)
    }
    fn inspect_full(&self, rollout: &Rollout) -> bool {
        let mut env = self.start.clone();
        for a in rollout.steps.iter().filter_map(|s| s.action).take(HORIZON) {
            env.act(a);
        }
        env.at_goal()
    }
    fn inspect_low(&self, rollout: &Rollout, segment: &Segment) -> bool {
        let from = self.state_at(rollout, segment.root.step).pos;
        let last = self.state_at(rollout, segment.returned_at.unwrap_or(rollout.steps.len()));
        let arg = match rollout.decision(segment.root).map(|d| d.choice) {
            Some(Choice::Call { arg, .. }) => arg,
            _ => None,
        };
        let option = chosen_option(&self.h, self.h.root(), segment.callee, arg);
        if option == STAY {
            last.at_goal()
        } else {
            option_done(option, from, last.pos)
        }
    }
    /// The teacher's own option here is the segment's, or the option ends here.
    fn pursues(&self, rollout: &Rollout, segment: &Segment, at: DecisionRef) -> bool {
        let env = self.state_at(rollout, at.step);
        let Some(d) = rollout.decision(at) else {
            return true;
        };
        let option = frame_option(&self.h, &d.frame);
        env.expert_option(&self.plan) == option
            || teacher_choice(&env, &self.plan, &self.h, &d.frame) == Choice::Terminate
            || segment.decisions.is_empty()
    }
    /// The agent's cell.
    fn location(&self, rollout: &Rollout, step: usize) -> Option<u64> {
        Some(cell(self.state_at(rollout, step).pos) as u64)
    }
}

/// Maps `(seed, 0), (seed, 1), …` with the teacher, for the interactive drivers: every
/// `instance` and every `demonstrate` takes the next map.
pub struct Teaching {
    seed: u64,
    next: u64,
    h: Hierarchy,
}

impl Teaching {
    pub fn new(seed: u64) -> Teaching {
        Teaching {
            seed,
            next: 0,
            h: hierarchy(),
        }
    }
    /// The teacher for policies over `h` (the maze's hierarchy or [`flat_hierarchy`]): its
    /// demonstrations are annotated in `h`, its judges label frames of `h`.
    pub fn in_hierarchy(mut self, h: Hierarchy) -> Teaching {
        self.h = h;
        self
    }
    /// Starts at map `first` of the seed instead of map 0.
    pub fn starting_at(mut self, first: u64) -> Teaching {
        self.next = first;
        self
    }
    fn next_map(&mut self) -> (Arc<Map>, Arc<Plan>) {
        self.next += 1;
        planned(self.seed, self.next - 1)
    }
}

impl crate::learn::rollout::Teaching for Teaching {
    fn instance(&mut self) -> (Box<dyn Episode>, Box<dyn Expert>, usize) {
        let (map, plan) = self.next_map();
        (
            Box::new(Env::new(map.clone())),
            Box::new(Judge::in_hierarchy(self.h.clone(), map, plan)),
            HORIZON,
        )
    }
    fn demonstrate(&mut self) -> Trace {
        let (map, plan) = self.next_map();
        let rng = &mut rand::rngs::StdRng::seed_from_u64(0);
        demonstrate_in(&self.h, &map, &plan, 0.0, rng)
    }
}

/// The maze in the registry ([`crate::envs::get`]`("maze")`).
pub struct Maze;

impl super::Environment for Maze {
    fn name(&self) -> &'static str {
        "maze"
    }
    fn title(&self) -> &'static str {
        "Maze"
    }
    fn goal_reached(&self) -> &'static str {
        "reached the goal"
    }
    fn schema(&self) -> Schema {
        schema()
    }
    fn hierarchy_spec(&self) -> HierarchySpec {
        hierarchy_spec()
    }
    fn hierarchy(&self) -> Hierarchy {
        hierarchy()
    }
    fn generate(&self, count: usize, seed: u64, noise: f64) -> Vec<Trace> {
        generate(count, seed, noise)
    }
    fn episode_limit(&self, _: &Trace) -> usize {
        HORIZON
    }
    fn teaching(&self, seed: u64) -> Box<dyn crate::learn::rollout::Teaching> {
        Box::new(Teaching::new(seed))
    }
    fn instances(&self, count: usize, seed: u64) -> Vec<super::Instance> {
        instances_in(&hierarchy(), count, seed)
    }
    fn episodes(&self, seed: u64) -> super::Episodes<'_> {
        Box::new((0..).map(move |i| {
            Box::new(Env::new(Arc::new(Map::draw(seed, i)))) as Box<dyn Episode + Send>
        }))
    }
    fn dashboard_module(&self) -> Option<&'static str> {
        Some(include_str!("maze.js"))
    }
    fn variant(&self, name: &str) -> Option<&'static dyn super::Environment> {
        (name == GO).then_some(&MazeGo as &'static dyn super::Environment)
    }
}

/// The maze with the parametrized option `go(direction)` ([`go_hierarchy`]), the maze's
/// variant `"go"` (`hilt gen maze --hierarchy go`; not a preset of its own): the same maps, observations, teacher and judge as [`Maze`], the teacher's
/// annotations written `["go", d]`.
pub struct MazeGo;

impl super::Environment for MazeGo {
    fn name(&self) -> &'static str {
        "maze-go"
    }
    fn title(&self) -> &'static str {
        "Maze, go(direction)"
    }
    fn goal_reached(&self) -> &'static str {
        "reached the goal"
    }
    fn schema(&self) -> Schema {
        schema()
    }
    fn hierarchy_spec(&self) -> HierarchySpec {
        go_hierarchy_spec()
    }
    fn hierarchy(&self) -> Hierarchy {
        go_hierarchy()
    }
    fn generate(&self, count: usize, seed: u64, noise: f64) -> Vec<Trace> {
        generate_in(&go_hierarchy(), count, seed, noise)
    }
    fn episode_limit(&self, _: &Trace) -> usize {
        HORIZON
    }
    fn teaching(&self, seed: u64) -> Box<dyn crate::learn::rollout::Teaching> {
        Box::new(Teaching::new(seed).in_hierarchy(go_hierarchy()))
    }
    fn instances(&self, count: usize, seed: u64) -> Vec<super::Instance> {
        instances_in(&go_hierarchy(), count, seed)
    }
    fn episodes(&self, seed: u64) -> super::Episodes<'_> {
        Maze.episodes(seed)
    }
    fn dashboard_module(&self) -> Option<&'static str> {
        Some(include_str!("maze.js"))
    }
}

/// One of the maze's eight symmetries (the square's dihedral group): a transpose `(x, y) →
/// (y, x)` if `transpose`, then the mirror images `x → 16 − x`, `y → 16 − y`. Each maps the
/// fixed wall layout onto itself, corners onto corners, and the first cell inside a
/// neighbouring room onto the first cell inside the image room, so a teacher demonstration
/// mapped through it is a demonstration on the image map (its directions, options and
/// observations mapped alike; the teacher's N, S, W, E tie-break is the only thing not mapped).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Symmetry {
    pub transpose: bool,
    pub flip_x: bool,
    pub flip_y: bool,
}

impl Symmetry {
    /// All eight, the identity first.
    pub fn all() -> [Symmetry; 8] {
        let mut out = [Symmetry {
            transpose: false,
            flip_x: false,
            flip_y: false,
        }; 8];
        for (i, s) in out.iter_mut().enumerate() {
            *s = Symmetry {
                transpose: i & 4 != 0,
                flip_x: i & 1 != 0,
                flip_y: i & 2 != 0,
            };
        }
        out
    }

    /// The image of cell `(x, y)`.
    pub fn cell(&self, (x, y): Pos) -> Pos {
        let (x, y) = if self.transpose { (y, x) } else { (x, y) };
        let m = SIZE - 1;
        (
            if self.flip_x { m - x } else { x },
            if self.flip_y { m - y } else { y },
        )
    }

    /// The image of direction `a` (an index of [`ACTIONS`] and of the first four [`OPTIONS`]).
    pub fn direction(&self, a: usize) -> usize {
        let (dx, dy) = MOVES[a];
        let (dx, dy) = if self.transpose { (dy, dx) } else { (dx, dy) };
        let d = (
            if self.flip_x { -dx } else { dx },
            if self.flip_y { -dy } else { dy },
        );
        MOVES.iter().position(|&m| m == d).expect("a direction")
    }

    /// The image of an observation (`[c][x][y]`).
    pub fn observation(&self, o: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0; o.len()];
        for c in 0..3 {
            for x in 0..SIZE {
                for y in 0..SIZE {
                    out[c * CELLS + cell(self.cell((x, y)))] = o[c * CELLS + cell((x, y))];
                }
            }
        }
        out
    }

    /// The image of a callee name: an action's or an option's direction mapped, any other
    /// name kept.
    fn name<'a>(&self, n: &'a str) -> &'a str {
        if let Some(a) = ACTIONS.iter().position(|&x| x == n) {
            return ACTIONS[self.direction(a)];
        }
        match OPTIONS[..4].iter().position(|&x| x == n) {
            Some(o) => OPTIONS[self.direction(o)],
            None => n,
        }
    }

    /// The image of a trace (its observations, actions and annotation) under `schema`.
    pub fn trace(&self, t: &Trace, schema: &Schema) -> Trace {
        let mut spec = t.to_spec(schema);
        for step in &mut spec.steps {
            step.observation = self.observation(&step.observation);
            if let Some(a) = &mut step.action {
                let image = self.name(a).to_string();
                *a = image;
            }
        }
        if let Some(ann) = &mut spec.annotation {
            for d in ann.iter_mut().flatten().flatten() {
                match d {
                    crate::domain::DecisionSpec::CallWithArg(n, v) if n == GO => {
                        *v = self.direction(*v as usize) as u32;
                    }
                    crate::domain::DecisionSpec::Call(n)
                    | crate::domain::DecisionSpec::CallWithArg(n, _) => {
                        let image = self.name(n).to_string();
                        *n = image;
                    }
                }
            }
        }
        Trace::parse(spec, schema).expect("the image of a maze trace is a maze trace")
    }

    /// The image of callee `c` of procedure `proc` of `h`, as a callee index of the image
    /// procedure.
    fn callee(&self, h: &Hierarchy, proc: usize, c: usize) -> usize {
        let p = h.procedure(proc);
        let name = self.name(h.callee_name(p.callees[c]));
        let image = h.procedure(self.proc(h, proc));
        image
            .callees
            .iter()
            .position(|&k| h.callee_name(k) == name)
            .expect("the image procedure calls the image callee")
    }

    fn proc(&self, h: &Hierarchy, proc: usize) -> usize {
        h.proc_id(self.name(&h.procedure(proc).name))
            .expect("the image of a procedure is a procedure")
    }

    fn choice(&self, h: &Hierarchy, proc: usize, c: Choice) -> Choice {
        match c {
            Choice::Call { callee, arg } => Choice::Call {
                callee: self.callee(h, proc, callee),
                arg: match h.callee_name(h.procedure(proc).callees[callee]) {
                    GO => arg.map(|v| self.direction(v as usize) as u32),
                    _ => arg,
                },
            },
            Choice::Terminate => Choice::Terminate,
        }
    }

    /// The image of a labelled rollout of a policy over `h`.
    pub fn labelled(
        &self,
        l: &crate::learn::feedback::LabelledRollout,
        h: &Hierarchy,
    ) -> crate::learn::feedback::LabelledRollout {
        let mut out = l.clone();
        for step in &mut out.rollout.steps {
            step.observation = self.observation(&step.observation);
            step.action = step.action.map(|a| self.direction(a));
            for d in &mut step.decisions {
                let proc = d.frame.proc;
                d.choice = self.choice(h, proc, d.choice);
                d.frame.last = d.frame.last.map(|c| self.callee(h, proc, c));
                d.frame.proc = self.proc(h, proc);
                if h.procedure(proc).name == GO {
                    let mut arg = vec![0.0; d.frame.arg.len()];
                    for (v, &x) in d.frame.arg.iter().enumerate() {
                        arg[self.direction(v)] = x;
                    }
                    d.frame.arg = arg;
                }
            }
        }
        for (label, original) in out.labels.iter_mut().zip(&l.labels) {
            if let Some(d) = l.rollout.decision(original.at) {
                label.choice = self.choice(h, d.frame.proc, original.choice);
            }
        }
        out
    }
}

/// Every demonstration and labelled rollout with its images under the maze's eight
/// symmetries (the originals first): the same teacher labels, eight times the maps.
pub fn with_symmetric_copies(
    schema: &Schema,
    h: &Hierarchy,
    demos: &[Trace],
    labelled: &[crate::learn::feedback::LabelledRollout],
) -> (Vec<Trace>, Vec<crate::learn::feedback::LabelledRollout>) {
    let all = Symmetry::all();
    let demos = all
        .iter()
        .flat_map(|s| demos.iter().map(move |t| s.trace(t, schema)))
        .collect();
    let labelled = all
        .iter()
        .flat_map(|s| labelled.iter().map(move |l| s.labelled(l, h)))
        .collect();
    (demos, labelled)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::domain::Decision;
    use crate::learn::feedback::{hg_dagger_feedback, Feedback};
    use crate::learn::rollout::RolloutStep;
    use crate::policy::executor::{CallStack, Decider, Guide, Recording, StepOutcome};

    fn maps(seed: u64, count: u64) -> impl Iterator<Item = Map> {
        (0..count).map(move |i| Map::draw(seed, i))
    }

    /// A map whose start (1,1) and goal (1,5) are one door apart (for hand-made cases: it
    /// skips the generator's room-hop rule).
    fn two_rooms() -> Arc<Map> {
        Arc::new(Map {
            start: (1, 1),
            goal: (1, 5),
            doors: vec![(12, (1, 4))],
            wall: {
                let mut w: Vec<bool> = (0..CELLS)
                    .map(|c| on_wall_line((c / SIZE, c % SIZE)))
                    .collect();
                w[cell((1, 4))] = false;
                w
            },
        })
    }

    #[test]
    fn walls_lie_on_every_fourth_line_with_one_door_per_open_segment() {
        for map in maps(3, 300) {
            assert!((MIN_DOORS..=MAX_DOORS).contains(&map.doors.len()));
            for x in 0..SIZE {
                for y in 0..SIZE {
                    let door = map.doors.iter().any(|&(_, d)| d == (x, y));
                    assert_eq!(map.is_wall((x, y)), on_wall_line((x, y)) && !door);
                }
            }
            for &(s, d) in &map.doors {
                assert!(segment_cells(s).contains(&d));
                // A door is never on a crossing or the border.
                assert!(d.0 % 4 != 0 || d.1 % 4 != 0);
                assert!(![0, 16].contains(&d.0) && ![0, 16].contains(&d.1));
            }
            let segments: std::collections::HashSet<_> = map.doors.iter().map(|d| d.0).collect();
            assert_eq!(segments.len(), map.doors.len(), "one door per segment");
        }
        // 24 segments of 3 cells: every interior wall cell off the crossings, once.
        let all: std::collections::HashSet<Pos> = (0..SEGMENTS).flat_map(segment_cells).collect();
        assert_eq!(all.len(), 72);
        assert!(all
            .iter()
            .all(|&p| on_wall_line(p) && (p.0 % 4 != 0 || p.1 % 4 != 0)));
        for s in 0..SEGMENTS {
            let [a, b] = segment_rooms(s);
            assert_eq!(a.0.abs_diff(b.0) + a.1.abs_diff(b.1), 1, "segment {s}");
        }
    }

    #[test]
    fn door_counts_span_10_to_21_and_every_goal_is_a_reachable_corner_9_rooms_away() {
        let mut counts = [0usize; 25];
        let mut paths = Vec::new();
        for map in maps(TRAIN_SEED, 1000) {
            counts[map.doors.len()] += 1;
            assert!(CORNERS.contains(&map.start) && CORNERS.contains(&map.goal));
            assert_ne!(map.start, map.goal);
            assert!(map.room_hops().unwrap() >= MIN_ROOM_HOPS);
            paths.push(map.shortest_path().expect("the goal is reachable"));
        }
        assert!(counts[..MIN_DOORS]
            .iter()
            .chain(&counts[MAX_DOORS + 1..])
            .all(|&c| c == 0));
        assert!(counts[MIN_DOORS] > 0 && counts[MAX_DOORS] > 0, "{counts:?}");
        paths.sort_unstable();
        // The authors' maps: BFS paths of 34–64 steps, median 44.
        let (lo, median, hi) = (paths[0], paths[500], paths[999]);
        assert!(
            (30..=40).contains(&lo) && (40..=48).contains(&median) && hi <= 70,
            "{lo} {median} {hi}"
        );
    }

    #[test]
    fn training_and_test_maps_are_disjoint_and_shorter_lists_are_prefixes() {
        let train: std::collections::HashSet<Map> = maps(TRAIN_SEED, 1000).collect();
        let test: std::collections::HashSet<Map> = maps(TEST_SEED, 1000).collect();
        assert_eq!(train.len(), 1000);
        assert_eq!(test.len(), 1000);
        assert!(train.is_disjoint(&test));
        assert_eq!(
            generate(3, TEST_SEED, 0.0),
            generate(5, TEST_SEED, 0.0)[..3]
        );
        let first = Map::draw(TEST_SEED, 0);
        assert_eq!(
            crate::learn::rollout::Teaching::demonstrate(&mut Teaching::new(TEST_SEED)),
            demonstrate(
                &Arc::new(first.clone()),
                &Plan::new(&first),
                0.0,
                &mut rand::rngs::StdRng::seed_from_u64(0)
            )
        );
    }

    #[test]
    fn a_move_into_a_wall_happens_and_traps_the_agent_until_it_steps_back_onto_the_trail() {
        let mut env = Env::new(two_rooms());
        env.act(3); // east to (2,1)
        env.act(0); // north into the border wall (2,0)
        assert_eq!(env.pos, (2, 0));
        assert!(env.trapped() && !env.visited((2, 0)));
        assert_eq!(
            env.observation()[CELLS + cell((2, 0))],
            1.0,
            "a wall stays a wall"
        );
        env.act(3); // east onto the unvisited wall (3,0): stays
        env.act(2); // west onto the unvisited wall (1,0): stays
        env.act(0); // north off the grid: stays
        assert_eq!(env.pos, (2, 0));
        env.act(1); // back south onto the visited (2,1)
        assert_eq!(env.pos, (2, 1));
        assert!(!env.trapped());
        assert_eq!(
            env.trail,
            vec![(1, 1), (2, 1), (2, 0), (2, 0), (2, 0), (2, 0), (2, 1)]
        );
        // The teacher labels the trapped agent towards its best visited neighbour.
        let plan = Plan::new(&env.map);
        let mut trapped = Env::new(two_rooms());
        trapped.act(2); // west into (0,1)
        assert_eq!(trapped.expert_action(&plan), 3);
        assert_eq!(
            trapped.expert_option(&plan),
            1,
            "from (1,1) the goal is south"
        );
        // On the goal nothing moves any more.
        let mut env = Env::new(two_rooms());
        for a in [1, 1, 1, 1, 1, 1] {
            env.act(a);
        }
        assert_eq!(env.pos, (1, 5));
        assert!(env.at_goal() && !env.visited((1, 5)));
    }

    #[test]
    fn observations_are_channel_major_with_x_as_the_row() {
        let mut env = Env::new(two_rooms());
        env.act(3);
        let o = env.observation();
        assert_eq!(o.len(), OBSERVATION_DIM);
        assert_eq!(o[2 * SIZE + 1], 0.4, "agent at x=2, y=1");
        assert_eq!(o.iter().take(CELLS).filter(|&&v| v != 0.0).count(), 1);
        assert_eq!(o[CELLS + SIZE + 1], -0.5, "the start is visited");
        assert_eq!(o[CELLS + 2 * SIZE + 1], -0.5, "so is the agent's cell");
        assert_eq!(o[CELLS + cell((4, 2))], 1.0);
        assert_eq!(o[CELLS + cell((1, 4))], 0.0, "the door is free");
        assert_eq!(o[2 * CELLS + SIZE + 5], -1.0, "goal at x=1, y=5");
        let walls = o[CELLS..2 * CELLS].iter().filter(|&&v| v == 1.0).count();
        assert_eq!(
            walls,
            CELLS - 16 * 9 - 1,
            "every wall-line cell but the door"
        );
        assert_eq!(schema().observation_dim(), 867);
        assert_eq!(schema().task_dim(), 0);
    }

    #[test]
    fn value_iteration_breaks_ties_north_south_west_east_and_converges_as_the_authors_does() {
        let plan = Plan::new(&two_rooms());
        assert_eq!(plan.value[cell((1, 5))], 1.0);
        assert_eq!(plan.value[cell((0, 0))], -1.0);
        assert_eq!(plan.policy[cell((1, 1))], Some(1), "south toward the door");
        assert_eq!(plan.policy[cell((1, 4))], Some(1));
        assert_eq!(plan.policy[cell((1, 5))], None);
        // Everything off the two rooms is the same: there N wins every tie.
        assert_eq!(plan.policy[cell((10, 10))], Some(0));
        let sweeps: Vec<usize> = maps(TRAIN_SEED, 200)
            .map(|m| Plan::new(&m).sweeps)
            .collect();
        let (lo, hi) = (sweeps.iter().min().unwrap(), sweeps.iter().max().unwrap());
        eprintln!("value iteration: {lo}–{hi} sweeps over 200 maps");
        assert!(
            (50..=400).contains(lo) && (50..=400).contains(hi),
            "{lo}–{hi}"
        );
    }

    /// The agent's cell in an observation.
    fn agent(o: &[f32]) -> Pos {
        let c = (0..CELLS).find(|&c| o[c] > 0.0).expect("an agent");
        (c / SIZE, c % SIZE)
    }

    #[test]
    fn a_demonstrations_images_under_the_eight_symmetries_replay_and_walk_the_image_path() {
        let h = hierarchy();
        let schema = schema();
        let demo = generate(1, 0, 0.0).remove(0);
        let all = Symmetry::all();
        assert_eq!(all[0].cell((3, 5)), (3, 5));
        let images: std::collections::HashSet<Pos> = all.iter().map(|s| s.cell((1, 2))).collect();
        assert_eq!(images.len(), 8);
        for s in all {
            let img = s.trace(&demo, &schema);
            crate::policy::replay_annotation(&h, &img).unwrap();
            assert_eq!(img.len(), demo.len());
            for t in 0..demo.len() {
                assert_eq!(
                    agent(img.observation(t)),
                    s.cell(agent(demo.observation(t)))
                );
                assert_eq!(img.action(t), demo.action(t).map(|a| s.direction(a)));
                // Walls stay walls: the fixed layout maps onto itself.
                let wall = |o: &[f32], p: Pos| o[CELLS + cell(p)] == 1.0;
                assert!(
                    (0..SIZE)
                        .all(|i| wall(img.observation(t), (0, i))
                            && wall(img.observation(t), (i, 16)))
                );
                if let (Some(a), true) = (img.action(t), t + 1 < img.len()) {
                    let here = agent(img.observation(t));
                    assert_eq!(Some(agent(img.observation(t + 1))), step_to(here, a));
                }
            }
        }
    }

    #[test]
    fn dagger_once_per_state_labels_a_learner_stuck_in_a_wall_once_and_every_step_otherwise() {
        use crate::learn::feedback::{dagger_feedback, dagger_feedback_once_per_state};
        let map = Arc::new(Map::draw(TEST_SEED, 3));
        let plan = Arc::new(Plan::new(&map));
        // Out through the outer wall beside the start, then on against it: one free state, then
        // the same trapped state for the rest of the episode.
        let out = if map.start.0 == 1 { 2 } else { 3 };
        let labels = |h: &Hierarchy, once: bool| {
            let judge = Judge::in_hierarchy(h.clone(), map.clone(), plan.clone());
            let r = rollout_in(h, &map, |_, _| Choice::Call {
                callee: out,
                arg: None,
            });
            assert_eq!(r.steps.len(), HORIZON);
            let fb = if once {
                dagger_feedback_once_per_state(&judge, &r, h)
            } else {
                dagger_feedback(&judge, &r)
            };
            fb.iter()
                .flat_map(|f| f.labels().to_vec())
                .collect::<Vec<_>>()
        };
        let flat = flat_hierarchy();
        let every = labels(&flat, false);
        assert_eq!(every.len(), HORIZON);
        let once = labels(&flat, true);
        assert_eq!(once.len(), 2, "{once:?}");
        assert_eq!((once[0].at.step, once[1].at.step), (0, 1));
        // The teacher's way back (onto the start, the one visited cell) is the label, as at
        // every copy of the state.
        let back = Choice::Call {
            callee: 5 - out,
            arg: None,
        };
        assert_eq!(once[1].choice, back);
        assert!(every[1..].iter().all(|l| l.choice == back));
        // A procedure that reads its step counter never reads the same state twice.
        let mut spec = flat.spec().clone();
        spec.procedures[0].clocked = true;
        let clocked = Hierarchy::new(spec, &schema()).unwrap();
        assert_eq!(labels(&clocked, true).len(), HORIZON);
    }

    #[test]
    fn a_labelled_rollouts_images_keep_every_label_on_its_image_decision() {
        let h = hierarchy();
        let map = Arc::new(Map::draw(TEST_SEED, 3));
        let plan = Arc::new(Plan::new(&map));
        let judge = Judge::new(map.clone(), plan.clone());
        let r = rollout_of(&map, |env, f| teacher_choice(env, &plan, &h, f));
        let fb = crate::learn::feedback::dagger_feedback(&judge, &r);
        let l = crate::learn::feedback::aggregate(&r, &fb).expect("labels");
        let flip_y = Symmetry {
            transpose: false,
            flip_x: false,
            flip_y: true,
        };
        for s in Symmetry::all() {
            let img = s.labelled(&l, &h);
            assert_eq!(img.labels.len(), l.labels.len());
            // The teacher's labels were its own choices, and stay those of the image.
            for label in &img.labels {
                assert_eq!(img.rollout.decision(label.at).unwrap().choice, label.choice);
            }
            let first = |l: &crate::learn::feedback::LabelledRollout| l.labels[0].choice;
            let Choice::Call { callee, .. } = first(&l) else {
                panic!("the root calls an option first")
            };
            if s == flip_y {
                // North and south swap (`go_north` ↔ `go_south`).
                let want = [1, 0, 2, 3, 4][callee];
                assert_eq!(
                    first(&img),
                    Choice::Call {
                        callee: want,
                        arg: None
                    }
                );
            }
            for (a, b) in img.rollout.steps.iter().zip(&r.steps) {
                assert_eq!(agent(&a.observation), s.cell(agent(&b.observation)));
                assert_eq!(a.action, b.action.map(|x| s.direction(x)));
            }
        }
    }

    /// The executor run by `decide` on `map` as a learner's rollout.
    pub(crate) fn rollout_of(
        map: &Arc<Map>,
        decide: impl FnMut(&Env, &Frame) -> Choice,
    ) -> Rollout {
        rollout_in(&hierarchy(), map, decide)
    }

    fn rollout_in(
        h: &Hierarchy,
        map: &Arc<Map>,
        mut decide: impl FnMut(&Env, &Frame) -> Choice,
    ) -> Rollout {
        struct D<'a, F>(&'a Env, &'a mut F);
        impl<F: FnMut(&Env, &Frame) -> Choice> Decider for D<'_, F> {
            fn decide(&mut self, _: &CallStack, f: &Frame, _: &[bool]) -> anyhow::Result<Choice> {
                Ok((self.1)(self.0, f))
            }
        }
        let h = h.clone();
        let mut env = Env::new(map.clone());
        let mut stack = CallStack::new(&h, &[], HORIZON);
        let mut steps = Vec::new();
        let mut terminated = false;
        while env.steps() < HORIZON {
            let observation = env.observation();
            let mut decisions = Vec::new();
            let outcome = stack
                .run_step(
                    &h,
                    Guide::Free,
                    &mut Recording {
                        inner: D(&env, &mut decide),
                        out: &mut decisions,
                    },
                )
                .unwrap();
            steps.push(RolloutStep {
                observation,
                action: outcome.action(),
                decisions,
                value: None,
            });
            match outcome {
                StepOutcome::Act { action, .. } => env.act(action),
                StepOutcome::Finished => {
                    terminated = true;
                    break;
                }
            }
        }
        Rollout {
            task: Vec::new(),
            steps,
            terminated,
        }
    }

    #[test]
    fn teacher_paths_are_bfs_shortest_on_most_maps_and_never_shorter() {
        let (mut equal, mut excess_max, n) = (0, 0, 500);
        let mut lengths = 0;
        for (i, trace) in generate(n, TRAIN_SEED, 0.0).iter().enumerate() {
            let map = Map::draw(TRAIN_SEED, i as u64);
            let bfs = map.shortest_path().unwrap();
            let mut env = Env::new(Arc::new(map));
            for &a in trace.actions() {
                env.act(a);
            }
            assert!(env.at_goal(), "map {i}");
            let steps = trace.actions().len();
            lengths += steps;
            assert!(
                steps >= bfs && (steps - bfs).is_multiple_of(2),
                "map {i}: {steps} vs {bfs}"
            );
            equal += usize::from(steps == bfs);
            excess_max = excess_max.max(steps - bfs);
        }
        eprintln!(
            "teacher = BFS on {equal}/{n} maps, at most {excess_max} longer, mean {:.1} steps",
            lengths as f64 / n as f64
        );
        // The authors' expert over 200 of their maps: BFS-shortest on 93%, +2 on 6.5%, +4 on 0.5%.
        assert!(equal as f64 >= 0.85 * n as f64, "{equal}/{n}");
        assert!(excess_max <= 6);
    }

    #[test]
    fn annotations_replay_and_every_option_ends_on_the_first_cell_of_the_next_room() {
        let h = hierarchy();
        for (i, trace) in generate(40, 7, 0.0).iter().enumerate() {
            let choices = crate::policy::replay_annotation(&h, trace).unwrap();
            let ann = trace.annotation().unwrap();
            assert_eq!(ann.steps.last().unwrap(), &vec![Decision::Return; 2]);
            let map = Arc::new(Map::draw(7, i as u64));
            let mut env = Env::new(map.clone());
            let mut from = map.start;
            let mut option = None;
            for (t, step) in choices.iter().enumerate() {
                for (k, c) in step.iter().enumerate() {
                    match (k, c) {
                        // The option's termination: its β holds here.
                        (0, Choice::Terminate) if option.is_some() => {
                            let o = option.take().unwrap();
                            assert!(
                                o == STAY || option_done(o, from, env.pos),
                                "map {i} step {t}"
                            );
                        }
                        (_, Choice::Call { callee, .. }) if option.is_none() => {
                            option = Some(*callee);
                            from = env.pos;
                            assert_eq!(*callee == STAY, room(env.pos) == room(map.goal));
                        }
                        _ => {}
                    }
                }
                if let Some(a) = trace.action(t) {
                    env.act(a);
                }
            }
            assert!(env.at_goal());
        }
        let noisy = generate(20, 7, 0.2);
        let mut differ = 0;
        for (n, c) in noisy.iter().zip(&generate(20, 7, 0.0)) {
            crate::policy::replay_annotation(&h, n).unwrap();
            differ += usize::from(n.observations() != c.observations());
        }
        assert!(differ > 15, "only {differ} of 20 traces saw a slip");
    }

    #[test]
    fn the_teachers_own_rollout_passes_every_inspection_and_a_wrong_option_is_caught() {
        let h = hierarchy();
        let map = Arc::new(Map::draw(TEST_SEED, 3));
        let plan = Arc::new(Plan::new(&map));
        let judge = Judge::new(map.clone(), plan.clone());
        let r = rollout_of(&map, |env, f| teacher_choice(env, &plan, &h, f));
        assert!(r.terminated);
        assert_eq!(
            hg_dagger_feedback(&judge, &r),
            vec![Feedback::FullInspection { passed: true }]
        );
        assert!(r.segments().len() >= MIN_ROOM_HOPS);
        assert!(r.segments().iter().all(|s| judge.inspect_low(&r, s)));
        for (at, d) in r.decisions() {
            assert_eq!(judge.label(&r, at), d.choice, "{at:?}");
        }
        // A learner whose first option goes the wrong way fails, and the first high-level
        // label says so.
        let first = r.decision(r.high_level()[0]).unwrap().choice;
        let Choice::Call { callee: right, .. } = first else {
            panic!("{first:?}")
        };
        // It walks its option's way into a wall and stays trapped there.
        let wrong = (right + 1) % 4;
        let bad = rollout_of(&map, |_, _| Choice::Call {
            callee: wrong,
            arg: None,
        });
        assert!(!bad.terminated && bad.steps.len() == HORIZON);
        let fb = hg_dagger_feedback(&judge, &bad);
        assert_eq!(fb[0], Feedback::FullInspection { passed: false }, "{fb:?}");
        let Feedback::HighLevelLabels { labels } = &fb[1] else {
            panic!("{fb:?}")
        };
        assert_eq!(labels[0].choice, first);
        for f in &fb {
            f.validate(&bad, &h).unwrap();
        }
    }

    #[test]
    fn the_flat_teacher_takes_the_same_actions_one_decision_a_step_and_judges_flat_rollouts() {
        let flat = flat_hierarchy();
        for i in 0..5 {
            let map = Arc::new(Map::draw(TRAIN_SEED, i));
            let plan = Plan::new(&map);
            let rng = &mut rand::rngs::StdRng::seed_from_u64(0);
            let t = demonstrate_in(&flat, &map, &plan, 0.0, rng);
            let rng = &mut rand::rngs::StdRng::seed_from_u64(0);
            let deep = demonstrate(&map, &plan, 0.0, rng);
            assert_eq!(t.without_annotation(), deep.without_annotation());
            crate::policy::replay_annotation(&flat, &t).unwrap();
            let steps = &t.annotation().unwrap().steps;
            assert!(steps.iter().all(|s| s.len() == 1));
            assert_eq!(steps.last().unwrap(), &vec![Decision::Return]);
        }
        // The flat judge's labels of the teacher's own flat rollout are its decisions.
        let map = Arc::new(Map::draw(TEST_SEED, 2));
        let plan = Arc::new(Plan::new(&map));
        let judge = Judge::in_hierarchy(flat.clone(), map.clone(), plan.clone());
        let mut env = Env::new(map.clone());
        let mut steps = Vec::new();
        while !env.at_goal() {
            let a = env.expert_action(&plan);
            steps.push(a);
            env.act(a);
        }
        let trace = demonstrate_in(
            &flat,
            &map,
            &plan,
            0.0,
            &mut rand::rngs::StdRng::seed_from_u64(0),
        );
        assert_eq!(trace.actions(), &steps[..]);
        let mut teaching = Teaching::new(TEST_SEED).in_hierarchy(flat).starting_at(2);
        let first = crate::learn::rollout::Teaching::demonstrate(&mut teaching);
        assert_eq!(first, trace);
        assert!(judge.inspect_full(&Rollout {
            task: Vec::new(),
            steps: steps
                .iter()
                .map(|&a| RolloutStep {
                    observation: Vec::new(),
                    action: Some(a),
                    decisions: Vec::new(),
                    value: None,
                })
                .collect(),
            terminated: false,
        }));
    }

    /// The options a demonstration's root calls, as indices of [`OPTIONS`] (`go(d)`: `d`).
    fn root_options(t: &Trace) -> Vec<usize> {
        let ann = t.annotation().unwrap();
        let mut out = Vec::new();
        for d in ann.steps.iter().flatten() {
            if let Decision::Call { name, arg } = d {
                if name == GO {
                    out.push(arg.unwrap() as usize);
                } else if let Some(o) = OPTIONS.iter().position(|o| o == name) {
                    out.push(o);
                }
            }
        }
        out
    }

    #[test]
    fn go_direction_annotations_replay_and_call_the_four_option_teachers_options() {
        let (go, schema) = (go_hierarchy(), schema());
        assert_eq!(go.procedure(go.proc_id(GO).unwrap()).arg_dim, 4);
        let demos = generate_in(&go, 30, 7, 0.0);
        for (t, f) in demos.iter().zip(generate(30, 7, 0.0)) {
            crate::policy::replay_annotation(&go, t).unwrap();
            assert_eq!(t.without_annotation(), f.without_annotation());
            let options = root_options(t);
            assert!(options.len() > MIN_ROOM_HOPS);
            assert_eq!(options, root_options(&f));
            // Every go has a direction; stay, none.
            for d in t.annotation().unwrap().steps.iter().flatten() {
                if let Decision::Call { name, arg } = d {
                    assert_eq!(name == GO, arg.is_some(), "{d:?}");
                }
            }
            // The images under the symmetries replay too, their directions mapped.
            for s in Symmetry::all() {
                let img = s.trace(t, &schema);
                crate::policy::replay_annotation(&go, &img).unwrap();
                let mapped: Vec<usize> = options
                    .iter()
                    .map(|&o| if o == STAY { STAY } else { s.direction(o) })
                    .collect();
                assert_eq!(root_options(&img), mapped);
            }
        }
        // The variant's judge: the teacher's own rollout passes every inspection, its labels
        // are its decisions, and a go the wrong way is caught.
        let map = Arc::new(Map::draw(TEST_SEED, 3));
        let plan = Arc::new(Plan::new(&map));
        let judge = Judge::in_hierarchy(go.clone(), map.clone(), plan.clone());
        let r = rollout_in(&go, &map, |env, f| teacher_choice(env, &plan, &go, f));
        assert!(r.terminated);
        assert!(r.segments().iter().all(|s| judge.inspect_low(&r, s)));
        for (at, d) in r.decisions() {
            assert_eq!(judge.label(&r, at), d.choice, "{at:?}");
        }
        let first = r.decision(r.high_level()[0]).unwrap().choice;
        let Choice::Call {
            arg: Some(right), ..
        } = first
        else {
            panic!("{first:?}")
        };
        let bad = rollout_in(&go, &map, |_, f| {
            if f.proc == go.root() {
                Choice::Call {
                    callee: 0,
                    arg: Some((right + 1) % 4),
                }
            } else {
                Choice::Call {
                    callee: (right as usize + 1) % 4,
                    arg: None,
                }
            }
        });
        assert!(!judge.inspect_full(&bad));
        assert!(!judge.inspect_low(&bad, &bad.segments()[0]));
        let fb = hg_dagger_feedback(&judge, &bad);
        for f in &fb {
            f.validate(&bad, &go).unwrap();
        }
        assert!(
            matches!(&fb[1], Feedback::HighLevelLabels { labels } if labels[0].choice == first)
        );
        // The within-segment rule: the teacher pursues its own options everywhere, not the
        // wrong go below the first decision.
        let pursued = |r: &Rollout| {
            let s = &r.segments()[0];
            s.decisions
                .iter()
                .filter(|&&at| judge.pursues(r, s, at))
                .count()
        };
        assert_eq!(pursued(&r), r.segments()[0].decisions.len());
        assert!(pursued(&bad) * 2 < bad.segments()[0].decisions.len());
        use crate::envs::Environment;
        assert_eq!(MazeGo.hierarchy_spec(), go_hierarchy_spec());
        assert_eq!(Maze.variant(GO).map(|e| e.name()), Some("maze-go"));
    }

    #[test]
    fn the_dashboards_example_is_a_generated_map() {
        let js = include_str!("maze.js");
        let text = Map::draw(TRAIN_SEED, 0).instance_text();
        assert!(js.contains(&format!("example: \"{text}\"")), "{text}");
    }
}
