//! hg-DAgger/Q on the built-in maze, in process (`hilt experiment maze --methods
//! hg-dagger-q,…`): Algorithm 3 of Le et al. ([`crate::learn::hgq`]) with the maze's options
//! as subgoals, their termination tests `β_g` ([`maze::option_done`]; `stay`: the goal) and
//! the teacher's high-level labels ([`maze::Env::expert_option`]). No low-level label is ever
//! asked for: the options learn from pseudo-rewards.
//!
//! **Pseudo-reward**: +1 on the step that reaches the option's subgoal (then the option's
//! transition is terminal), −`trap_penalty` on a step from a free cell into a wall, 0
//! otherwise. The penalty: in this maze a wall is not terminal but a trap (the agent can only
//! step back onto visited cells), so without it entering a wall costs the option nothing but
//! time, which the sparse +1 signals only through discounting; the authors' teacher scores
//! walls −1 (terminal) in its own planner, and their Montezuma code gives −1 for the analogous
//! loss of a life. The option is not ended there, so it also learns to step back out.
//!
//! Written next to the maze experiment's own rows: `hgq.csv` (environment samples, success
//! with the teacher's subgoals) and `hgq.svg` (success against high-level labels, and against
//! low-level cost: hg-DAgger's labels, hg-DAgger/Q's environment samples).

use std::io::Write;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use rand::SeedableRng;

use crate::domain::Schema;
use crate::envs::maze::{self, Env, Map, Plan, Pos};
use crate::learn::hgq::{HgDaggerQ, HgqConfig, SubgoalEpisode, SubgoalStep};

/// One maze episode seen through the options.
pub struct MazeSubgoals {
    env: Env,
    plan: Arc<Plan>,
    option: usize,
    from: Pos,
    trap_penalty: f32,
}

impl MazeSubgoals {
    pub fn new(map: Arc<Map>, plan: Arc<Plan>, trap_penalty: f32) -> MazeSubgoals {
        let env = Env::new(map);
        MazeSubgoals {
            from: env.pos,
            env,
            plan,
            option: 0,
            trap_penalty,
        }
    }
}

impl SubgoalEpisode for MazeSubgoals {
    fn observation(&self) -> Vec<f32> {
        self.env.observation()
    }
    fn begin(&mut self, g: usize) {
        self.option = g;
        self.from = self.env.pos;
    }
    fn act(&mut self, a: usize) -> SubgoalStep {
        let was_trapped = self.env.trapped();
        self.env.act(a);
        let reached = if self.option == maze::STAY {
            self.env.at_goal()
        } else {
            !self.env.trapped() && maze::option_done(self.option, self.from, self.env.pos)
        };
        let reward = if reached {
            1.0
        } else if !was_trapped && self.env.trapped() {
            -self.trap_penalty
        } else {
            0.0
        };
        SubgoalStep { reward, reached }
    }
    fn terminal(&self) -> bool {
        self.env.at_goal()
    }
    fn over(&self) -> bool {
        self.env.at_goal() || self.env.steps() >= maze::HORIZON
    }
    fn success(&self) -> bool {
        self.env.at_goal()
    }
    fn teacher_subgoal(&self) -> usize {
        self.env.expert_option(&self.plan)
    }
}

/// What a run reports at each point of the schedule.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    pub seed: u64,
    pub episodes: usize,
    pub high_level_labels: u64,
    /// Primitive steps taken in training episodes: the low-level environment samples.
    pub samples: u64,
    /// Held-out success of the learner (its meta-controller and options, greedy).
    pub success: f64,
    /// Held-out success of the options under the teacher's subgoals.
    pub options_success: f64,
    /// The meta-controller's agreement with the teacher at the high-level states of the
    /// teacher's own paths on the held-out maps.
    pub high_level_accuracy: f64,
    pub frozen: usize,
    pub seconds: f64,
}

/// The experiment's options of the run.
pub struct Run<'a> {
    pub schedule: &'a [usize],
    pub test: usize,
    /// The first training map.
    pub first_map: u64,
    pub config: HgqConfig,
    pub trap_penalty: f32,
    /// Warm start: the meta-controller first learns the high-level labels of the teacher's
    /// paths on the first `schedule[0]` training maps (their low-level actions are not used),
    /// as every other method of the experiment starts from those demonstrations.
    pub warm_start: bool,
    /// [`HgDaggerQ::teacher_chooses`]: the teacher picks the training episodes' subgoals.
    pub teacher_subgoals: bool,
}

/// hg-DAgger/Q on one seed, reporting at each schedule point (cumulative training episodes).
pub fn run_one(run: &Run, seed: u64, report: &mut dyn FnMut(Point) -> Result<()>) -> Result<()> {
    let started = Instant::now();
    let schema: Schema = maze::schema();
    let mut learner = HgDaggerQ::new(run.config.clone(), &schema, maze::OPTIONS.len(), seed)?;
    learner.teacher_chooses = run.teacher_subgoals;
    let rng = &mut rand::rngs::StdRng::seed_from_u64(seed ^ 0x4847_5144);
    let (mut labels, mut samples, mut done) = (0u64, 0u64, 0usize);
    let test: Vec<(Arc<Map>, Arc<Plan>)> = (0..run.test as u64)
        .map(|i| {
            let map = Arc::new(Map::draw(maze::TEST_SEED, i));
            let plan = Arc::new(Plan::new(&map));
            (map, plan)
        })
        .collect();
    if run.warm_start {
        let n = run.schedule.first().copied().unwrap_or(0);
        for i in 0..n as u64 {
            let map = Arc::new(Map::draw(maze::TRAIN_SEED, run.first_map + i));
            let plan = Plan::new(&map);
            for (obs, g) in teacher_high_level(&map, &plan) {
                learner.meta.labels.push((Arc::from(obs), g));
                labels += 1;
            }
        }
        learner.meta.refit(rng)?;
        done = n;
    }
    for &until in run.schedule {
        while done < until {
            let map = Arc::new(Map::draw(maze::TRAIN_SEED, run.first_map + done as u64));
            let plan = Arc::new(Plan::new(&map));
            let mut env = MazeSubgoals::new(map, plan, run.trap_penalty);
            let r = learner.episode(&mut env, rng)?;
            labels += r.high_level_labels;
            samples += r.samples;
            done += 1;
        }
        let (mut reached, mut guided) = (0usize, 0usize);
        for (map, plan) in &test {
            let mut env = MazeSubgoals::new(map.clone(), plan.clone(), run.trap_penalty);
            reached += usize::from(learner.evaluate(&mut env, false, rng)?);
            let mut env = MazeSubgoals::new(map.clone(), plan.clone(), run.trap_penalty);
            guided += usize::from(learner.evaluate(&mut env, true, rng)?);
        }
        let n = run.test.max(1) as f64;
        for (g, o) in learner.options.iter().enumerate() {
            let (rate, over) = o.recent_success();
            eprintln!(
                "  seed {seed} after {done} episodes, {}: {} samples, {} stored, {} updates, \
                 ε {:.2}, success {rate:.2} over its last {over} segments{}",
                maze::OPTIONS[g],
                o.samples,
                o.replay.len(),
                o.updates,
                o.epsilon(),
                if o.frozen { ", frozen" } else { "" }
            );
        }
        report(Point {
            seed,
            episodes: done,
            high_level_labels: labels,
            samples,
            success: reached as f64 / n,
            options_success: guided as f64 / n,
            high_level_accuracy: high_level_accuracy(&learner, &test)?,
            frozen: learner.options.iter().filter(|o| o.frozen).count(),
            seconds: started.elapsed().as_secs_f64(),
        })?;
    }
    Ok(())
}

/// Every point reported so far in this process (the seeds run on parallel threads), for
/// `hgq.csv`.
static POINTS: std::sync::Mutex<Vec<Point>> = std::sync::Mutex::new(Vec::new());

/// The trap penalty when `--hgq` does not set `trap_penalty`.
pub const TRAP_PENALTY: f32 = 1.0;

/// What `hilt experiment maze` hands hg-DAgger/Q: its cumulative episode counts, the number
/// of held-out maps, `--hgq` and the output directory.
pub struct MazeRun<'a> {
    pub schedule: &'a [usize],
    pub test: usize,
    pub hgq: Option<&'a serde_json::Value>,
    pub out: &'a std::path::Path,
}

/// `hilt experiment maze`'s hg-DAgger/Q on `seed` from training map `first_map`: its
/// schedule, its held-out maps, `--hgq` (an [`HgqConfig`] plus `trap_penalty` and
/// `warm_start`, true by default, and `teacher_subgoals`, false); every point
/// is reported and rewrites `hgq.csv`.
pub fn run_maze_method(
    args: &MazeRun<'_>,
    seed: u64,
    first_map: u64,
    report: &mut dyn FnMut(&Point) -> Result<()>,
) -> Result<()> {
    let mut json = args.hgq.cloned().unwrap_or_else(|| serde_json::json!({}));
    let trap_penalty = match json.as_object_mut().and_then(|o| o.remove("trap_penalty")) {
        Some(v) => v.as_f64().context("--hgq: trap_penalty must be a number")? as f32,
        None => TRAP_PENALTY,
    };
    let warm_start = match json.as_object_mut().and_then(|o| o.remove("warm_start")) {
        Some(v) => v.as_bool().context("--hgq: warm_start must be a boolean")?,
        None => true,
    };
    let teacher_subgoals = match json
        .as_object_mut()
        .and_then(|o| o.remove("teacher_subgoals"))
    {
        Some(v) => v
            .as_bool()
            .context("--hgq: teacher_subgoals must be a boolean")?,
        None => false,
    };
    let config: HgqConfig = crate::learn::algorithm::parse_model(Some(&json))
        .map_err(|e| anyhow::anyhow!("--hgq{}: {}", e.pointer, e.message))?;
    config
        .check(&maze::schema())
        .map_err(|e| anyhow::anyhow!("--hgq{}: {}", e.pointer, e.message))?;
    let run = Run {
        schedule: args.schedule,
        test: args.test,
        first_map,
        config,
        trap_penalty,
        warm_start,
        teacher_subgoals,
    };
    run_one(&run, seed, &mut |p| {
        report(&p)?;
        let mut all = POINTS.lock().expect("points");
        all.push(p);
        write_csv(args.out, &all)
    })
}

/// The high-level states of the teacher's own path on `map` with its subgoal there: the
/// start and every cell where one of its options ends.
fn teacher_high_level(map: &Arc<Map>, plan: &Plan) -> Vec<(Vec<f32>, usize)> {
    let mut out = Vec::new();
    let mut env = Env::new(map.clone());
    while !env.at_goal() && env.steps() < maze::HORIZON {
        let g = env.expert_option(plan);
        out.push((env.observation(), g));
        let from = env.pos;
        loop {
            env.act(env.expert_action(plan));
            if env.at_goal() || env.steps() >= maze::HORIZON || maze::option_done(g, from, env.pos)
            {
                break;
            }
        }
    }
    out
}

/// The meta-controller's agreement with the teacher at the high-level states of the teacher's
/// own paths.
fn high_level_accuracy(learner: &HgDaggerQ, maps: &[(Arc<Map>, Arc<Plan>)]) -> Result<f64> {
    let (mut right, mut total) = (0usize, 0usize);
    for (map, plan) in maps {
        for (obs, g) in teacher_high_level(map, plan) {
            right += usize::from(learner.meta.choose(&obs)? == g);
            total += 1;
        }
    }
    Ok(right as f64 / total.max(1) as f64)
}

/// Writes `hgq.csv` in `out`.
pub fn write_csv(out: &Path, points: &[Point]) -> Result<()> {
    let mut points = points.to_vec();
    points.sort_by_key(|p| (p.seed, p.episodes));
    let path = out.join("hgq.csv");
    let mut f = std::io::BufWriter::new(std::fs::File::create(&path)?);
    writeln!(
        f,
        "method,seed,episodes,high_level_labels,low_level_labels,environment_samples,success,\
         success_with_teacher_subgoals,high_level_accuracy,frozen_options,seconds"
    )?;
    for p in &points {
        writeln!(
            f,
            "hg-dagger-q,{},{},{},0,{},{:.4},{:.4},{:.4},{},{:.1}",
            p.seed,
            p.episodes,
            p.high_level_labels,
            p.samples,
            p.success,
            p.options_success,
            p.high_level_accuracy,
            p.frozen,
            p.seconds
        )?;
    }
    f.flush()?;
    Ok(())
}

/// One run's point on the figure: (high-level labels, low-level cost, success).
struct Mark {
    method: String,
    episodes: usize,
    high: f64,
    low: f64,
    success: f64,
}

fn read_marks(path: &Path, low_column: &str) -> Result<Vec<Mark>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("{} has no column {name}", path.display()))
    };
    let (m, e, h, l, s) = (
        col("method")?,
        col("episodes")?,
        col("high_level_labels")?,
        col(low_column)?,
        col("success")?,
    );
    lines
        .filter(|l| !l.is_empty())
        .map(|line| {
            let v: Vec<&str> = line.split(',').collect();
            Ok(Mark {
                method: v[m].to_string(),
                episodes: v[e].parse()?,
                high: v[h].parse()?,
                low: v[l].parse()?,
                success: v[s].parse()?,
            })
        })
        .collect()
}

/// `hgq.svg`: success against high-level labels (left) and against low-level cost (right),
/// for hg-DAgger/Q (`hgq.csv`) and hg-DAgger (its rows of `maze.csv`).
pub fn figure(out: &Path) -> Result<()> {
    use plotters::prelude::*;
    let mut marks = read_marks(&out.join("hgq.csv"), "environment_samples")?;
    if let Ok(m) = read_marks(&out.join("maze.csv"), "low_level_labels") {
        marks.extend(m.into_iter().filter(|m| m.method == "hg-dagger"));
    }
    let path = out.join("hgq.svg");
    let root = SVGBackend::new(&path, (1100, 460)).into_drawing_area();
    let (left, right) = root.split_horizontally(550);
    let panels: [(
        &DrawingArea<SVGBackend, plotters::coord::Shift>,
        &str,
        &str,
        bool,
    ); 2] = [
        (
            &left,
            "Maze: success against high-level labels",
            "high-level labels",
            true,
        ),
        (
            &right,
            "... against low-level cost",
            "low-level labels (hg-dagger) / environment samples (hg-dagger-q)",
            false,
        ),
    ];
    for (area, caption, x_desc, high) in panels {
        let x = |m: &Mark| if high { m.high } else { m.low };
        let max_x = marks.iter().map(x).fold(1.0, f64::max);
        let mut chart = super::experiment::exact_match_chart(
            area,
            caption,
            max_x,
            x_desc,
            "held-out success (line: mean; dots: seeds)",
        )?;
        for (i, method) in ["hg-dagger-q", "hg-dagger"].iter().enumerate() {
            let rows: Vec<&Mark> = marks.iter().filter(|m| m.method == *method).collect();
            let mut points: Vec<usize> = rows.iter().map(|m| m.episodes).collect();
            points.sort_unstable();
            points.dedup();
            let mean = points
                .iter()
                .map(|&e| {
                    let at: Vec<&&Mark> = rows.iter().filter(|m| m.episodes == e).collect();
                    let n = at.len() as f64;
                    (
                        at.iter().map(|m| x(m)).sum::<f64>() / n,
                        at.iter().map(|m| m.success).sum::<f64>() / n,
                    )
                })
                .collect();
            super::experiment::draw_mean_and_seeds(
                &mut chart,
                method,
                super::experiment::PALETTE[i],
                mean,
                rows.iter().map(|m| (x(m), m.success)).collect(),
            )?;
        }
        chart
            .configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE)
            .position(SeriesLabelPosition::UpperLeft)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pseudo_reward_is_one_on_the_subgoal_and_the_penalty_on_entering_a_wall() {
        // A map with every segment open at its middle cell: the door north of room (0, 3)
        // (segment 20, cells (1..=3, 12)) is (2, 12).
        let doors = (0..maze::SEGMENTS)
            .map(|s| (s, maze::segment_cells(s)[1]))
            .collect();
        let map = Arc::new(Map::new((1, 15), (15, 1), doors));
        let plan = Arc::new(Plan::new(&map));
        let mut e = MazeSubgoals::new(map, plan, 0.5);
        e.begin(0); // go_north from (1, 15)
        let step = |e: &mut MazeSubgoals, a| e.act(a);
        // West from (1, 15) is the border wall: trapped, penalised.
        assert_eq!(
            step(&mut e, 2),
            SubgoalStep {
                reward: -0.5,
                reached: false
            }
        );
        // Back east onto the visited start: no reward (a move within a wall costs nothing more).
        assert_eq!(step(&mut e, 3).reward, 0.0);
        // East to (2, 15), north to (2, 12) (the door), then (2, 11): the next room's first row.
        for a in [3, 0, 0, 0] {
            assert_eq!(step(&mut e, a).reward, 0.0);
        }
        assert_eq!(
            step(&mut e, 0),
            SubgoalStep {
                reward: 1.0,
                reached: true
            }
        );
        assert!(!e.over());
    }
}
