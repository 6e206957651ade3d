//! Proportional prioritized experience replay (Schaul et al. 2016), as Le et al.'s
//! hg-DAgger/Q code uses it for each subgoal's Q-network: a transition `i` is drawn with
//! probability `P(i) = p_i^α / Σ_k p_k^α`, a new transition enters with the largest priority
//! seen so far (so it is replayed at least once soon), a replayed one gets `|δ_i| + ε` back
//! from its TD error, and each draw carries the importance weight
//! `w_i = (N·P(i))^−β / max_j w_j` (the max over the batch; `β` annealed toward 1).
//!
//! The priorities live in a sum-tree (a complete binary tree over the leaves, each node the sum
//! of its children): a draw descends from the root in `O(log N)`, an update climbs back up.
//! A batch is drawn stratified: the total mass is cut into `batch` equal ranges and one value
//! is drawn uniformly inside each.

use std::sync::Arc;

use rand::Rng;

/// One low-level transition `(s, a, r̃, s̃)` of an option, with whether `s̃` ends it
/// (its subgoal reached, or the episode over): then the target does not bootstrap.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    /// The Q-network's input for `s` (consecutive transitions share their observations).
    pub obs: Arc<[f32]>,
    pub action: usize,
    pub reward: f32,
    pub next: Arc<[f32]>,
    pub done: bool,
}

/// A sum-tree over `capacity` leaves (rounded up to a power of two).
#[derive(Debug, Clone)]
pub struct SumTree {
    leaves: usize,
    /// `nodes[1]` is the root; the leaves are `nodes[leaves..2·leaves]`.
    nodes: Vec<f64>,
}

impl SumTree {
    pub fn new(capacity: usize) -> SumTree {
        let leaves = capacity.max(1).next_power_of_two();
        SumTree {
            leaves,
            nodes: vec![0.0; 2 * leaves],
        }
    }
    pub fn total(&self) -> f64 {
        self.nodes[1]
    }
    pub fn get(&self, i: usize) -> f64 {
        self.nodes[self.leaves + i]
    }
    /// Sets leaf `i` to `value` and every ancestor to the sum of its children.
    pub fn set(&mut self, i: usize, value: f64) {
        let mut n = self.leaves + i;
        self.nodes[n] = value;
        while n > 1 {
            n /= 2;
            self.nodes[n] = self.nodes[2 * n] + self.nodes[2 * n + 1];
        }
    }
    /// The leaf whose prefix range of mass holds `mass` (`0 ≤ mass < total`).
    pub fn find(&self, mut mass: f64) -> usize {
        let mut n = 1;
        while n < self.leaves {
            let left = self.nodes[2 * n];
            if mass < left || self.nodes[2 * n + 1] <= 0.0 {
                n *= 2;
            } else {
                mass -= left;
                n = 2 * n + 1;
            }
        }
        n - self.leaves
    }
}

/// Settings of the replay (`config.model.replay` of an hg-DAgger/Q job).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplayConfig {
    /// Transitions kept per option (the oldest are overwritten).
    pub capacity: usize,
    /// Priority exponent α (0: uniform replay). The authors: 0.6.
    pub alpha: f64,
    /// Importance-weight exponent β at the first update, annealed linearly to 1 over
    /// `beta_updates` updates. The authors: 0.4.
    pub beta: f64,
    pub beta_updates: u64,
    /// Added to `|δ|` so that no transition's priority is zero.
    pub epsilon: f64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            capacity: 20_000,
            alpha: 0.6,
            beta: 0.4,
            beta_updates: 20_000,
            epsilon: 1e-3,
        }
    }
}

impl ReplayConfig {
    /// β after `updates` updates.
    pub fn beta_at(&self, updates: u64) -> f64 {
        let f = (updates as f64 / self.beta_updates.max(1) as f64).min(1.0);
        self.beta + (1.0 - self.beta) * f
    }
}

/// A drawn batch: which transitions, and their normalised importance weights.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    pub indices: Vec<usize>,
    pub weights: Vec<f32>,
}

/// The prioritized buffer of one option.
#[derive(Debug, Clone)]
pub struct PrioritizedReplay {
    cfg: ReplayConfig,
    data: Vec<Transition>,
    /// Where the next transition goes once the buffer is full.
    next: usize,
    tree: SumTree,
    /// Largest `|δ| + ε` seen (before the exponent): a new transition's priority.
    max_priority: f64,
}

impl PrioritizedReplay {
    pub fn new(cfg: ReplayConfig) -> PrioritizedReplay {
        PrioritizedReplay {
            tree: SumTree::new(cfg.capacity),
            data: Vec::new(),
            next: 0,
            max_priority: 1.0,
            cfg,
        }
    }
    pub fn len(&self) -> usize {
        self.data.len()
    }
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
    pub fn get(&self, i: usize) -> &Transition {
        &self.data[i]
    }
    /// The sampling mass of transition `i`, `p_i^α`.
    pub fn mass(&self, i: usize) -> f64 {
        self.tree.get(i)
    }

    /// Stores `t` with the largest priority so far.
    pub fn push(&mut self, t: Transition) {
        let i = if self.data.len() < self.cfg.capacity.max(1) {
            self.data.push(t);
            self.data.len() - 1
        } else {
            let i = self.next;
            self.data[i] = t;
            self.next = (i + 1) % self.data.len();
            i
        };
        self.tree.set(i, self.max_priority.powf(self.cfg.alpha));
    }

    /// `batch` transitions drawn stratified by priority, with their importance weights for
    /// exponent `beta` (normalised so that the largest in the batch is 1).
    pub fn sample(&self, batch: usize, beta: f64, rng: &mut impl Rng) -> Batch {
        let total = self.tree.total();
        let n = self.data.len() as f64;
        let indices: Vec<usize> = (0..batch)
            .map(|k| {
                let lo = total * k as f64 / batch as f64;
                let hi = total * (k + 1) as f64 / batch as f64;
                let mass = lo + (hi - lo) * rng.random::<f64>();
                self.tree.find(mass.min(total * (1.0 - 1e-12)))
            })
            .collect();
        let raw: Vec<f64> = indices
            .iter()
            .map(|&i| (n * self.tree.get(i) / total).powf(-beta))
            .collect();
        let max = raw.iter().copied().fold(f64::MIN_POSITIVE, f64::max);
        Batch {
            indices,
            weights: raw.iter().map(|w| (w / max) as f32).collect(),
        }
    }

    /// The sampling masses of the stored transitions and the largest priority seen: what a
    /// checkpoint keeps of a buffer whose transitions are rebuilt from stored data.
    pub fn priorities(&self) -> (Vec<f64>, f64) {
        let masses = (0..self.data.len()).map(|i| self.tree.get(i)).collect();
        (masses, self.max_priority)
    }

    /// Restores what [`PrioritizedReplay::priorities`] gave, on a buffer holding the same
    /// transitions; `false` (and nothing changed) when the count differs.
    pub fn set_priorities(&mut self, masses: &[f64], max_priority: f64) -> bool {
        if masses.len() != self.data.len() {
            return false;
        }
        for (i, &m) in masses.iter().enumerate() {
            self.tree.set(i, m);
        }
        self.max_priority = max_priority;
        true
    }

    /// Sets the priorities of replayed transitions from their TD errors: `p = |δ| + ε`.
    pub fn update(&mut self, indices: &[usize], td_errors: &[f32]) {
        for (&i, &d) in indices.iter().zip(td_errors) {
            let p = f64::from(d.abs()) + self.cfg.epsilon;
            self.max_priority = self.max_priority.max(p);
            self.tree.set(i, p.powf(self.cfg.alpha));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn transition(reward: f32) -> Transition {
        let o: Arc<[f32]> = Arc::from(vec![0.0f32; 2]);
        Transition {
            obs: o.clone(),
            action: 0,
            reward,
            next: o,
            done: false,
        }
    }

    #[test]
    fn the_sum_tree_keeps_every_node_the_sum_of_its_leaves_and_finds_the_leaf_of_a_mass() {
        let mut t = SumTree::new(5);
        for (i, v) in [1.0, 2.0, 3.0, 4.0, 0.0].into_iter().enumerate() {
            t.set(i, v);
        }
        assert_eq!(t.total(), 10.0);
        // Prefix ranges: [0,1) → 0, [1,3) → 1, [3,6) → 2, [6,10) → 3.
        for (mass, leaf) in [(0.0, 0), (0.99, 0), (1.0, 1), (2.9, 1), (3.0, 2), (9.99, 3)] {
            assert_eq!(t.find(mass), leaf, "mass {mass}");
        }
        t.set(1, 0.5);
        assert_eq!(t.total(), 8.5);
        assert_eq!(t.find(1.4), 1);
        assert_eq!(t.find(1.5), 2);
    }

    #[test]
    fn priority_updates_set_p_to_td_error_plus_epsilon_to_the_alpha_and_new_ones_get_the_max() {
        let cfg = ReplayConfig {
            capacity: 4,
            alpha: 0.5,
            epsilon: 0.01,
            ..ReplayConfig::default()
        };
        let mut r = PrioritizedReplay::new(cfg);
        r.push(transition(0.0));
        r.push(transition(1.0));
        // The first ones enter at priority 1 (1^α = 1).
        assert_eq!((r.mass(0), r.mass(1)), (1.0, 1.0));
        r.update(&[0, 1], &[3.99, -0.15]);
        // (3.99 + 0.01)^0.5 = 2, (0.15 + 0.01)^0.5 = 0.4.
        assert!((r.mass(0) - 2.0).abs() < 1e-6);
        assert!((r.mass(1) - 0.4).abs() < 1e-6);
        // A new transition gets the largest priority seen, 4.0 → 2.0 after the exponent.
        r.push(transition(2.0));
        assert!((r.mass(2) - 2.0).abs() < 1e-6);
        // Full: the oldest is overwritten.
        r.push(transition(3.0));
        r.push(transition(4.0));
        assert_eq!(r.len(), 4);
        assert_eq!(r.get(0).reward, 4.0);
    }

    #[test]
    fn draws_follow_the_priorities_and_weights_are_n_p_to_the_minus_beta_over_their_max() {
        let cfg = ReplayConfig {
            capacity: 2,
            alpha: 1.0,
            epsilon: 0.0,
            ..ReplayConfig::default()
        };
        let mut r = PrioritizedReplay::new(cfg);
        r.push(transition(0.0));
        r.push(transition(1.0));
        r.update(&[0, 1], &[1.0, 3.0]);
        // P = (0.25, 0.75).
        let rng = &mut rand::rngs::StdRng::seed_from_u64(3);
        let mut ones = 0;
        for _ in 0..1000 {
            let b = r.sample(4, 0.5, rng);
            ones += b.indices.iter().filter(|&&i| i == 1).count();
        }
        // Stratified over 4 ranges: exactly 3 of 4 draws fall in transition 1's mass.
        assert_eq!(ones, 3000);
        let b = r.sample(4, 0.5, rng);
        // w = (N·P)^−β: (2·0.25)^−0.5 = √2, (2·0.75)^−0.5 = 1/√1.5; normalised by √2.
        for (&i, &w) in b.indices.iter().zip(&b.weights) {
            let want = if i == 0 {
                1.0
            } else {
                (1.0 / 1.5f64.sqrt() / 2f64.sqrt()) as f32
            };
            assert!((w - want).abs() < 1e-6, "{i}: {w} vs {want}");
        }
    }

    #[test]
    fn beta_anneals_linearly_to_one() {
        let cfg = ReplayConfig {
            beta: 0.4,
            beta_updates: 100,
            ..ReplayConfig::default()
        };
        assert_eq!(cfg.beta_at(0), 0.4);
        assert!((cfg.beta_at(50) - 0.7).abs() < 1e-12);
        assert_eq!(cfg.beta_at(100), 1.0);
        assert_eq!(cfg.beta_at(1_000), 1.0);
    }
}
