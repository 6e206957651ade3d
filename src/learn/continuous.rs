//! Continuous action values: a diagonal Gaussian per continuous class (a procedure's callee, a
//! flat model's action), tanh-squashed into the action's bounds.
//!
//! A class's value `y` (`dim` components) is `squash(u)` with `u ~ N(μ(x), diag σ²)`: for a
//! bounded component `y = c + s·tanh(u)` (`c`, `s` the centre and half-width of `[low, high]`),
//! for an unbounded one `y = u`. The log-likelihood is that of `y` under this change of
//! variables, `log N(u; μ, σ) − log |dy/du|` with `u = atanh((y − c)/s)`, so it is the density
//! of exactly the distribution a sampling rollout draws from. Demonstrated values on (or
//! within 0.1% of the half-width of) a bound are moved [`EDGE`] inside it first, where `atanh`
//! is finite. A greedy rollout answers `squash(μ)`.
//!
//! Squashing rather than clipping: a clipped Gaussian puts a point mass on each bound, so a
//! consistent likelihood would mix densities and masses (a censored Gaussian); the squashed one
//! has a density everywhere, and every value it yields is inside the bounds.
//!
//! `σ` is either one learned vector per class, independent of the state
//! ([`ValueStd::Global`], the default), or a second linear head over the same row
//! ([`ValueStd::State`]); `log σ` is clamped to `[LOG_STD_MIN, LOG_STD_MAX]`.

use candle_core::{Device, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::algorithm::Footprint;
use super::lstm::{CpuDense, Dense};
use crate::domain::ContinuousSpec;

/// How far inside a bound (as a fraction of the half-width) a demonstrated value is moved
/// before `atanh`.
pub const EDGE: f32 = 1e-3;
pub const LOG_STD_MIN: f32 = -5.0;
pub const LOG_STD_MAX: f32 = 2.0;
const HALF_LN_TAU: f32 = 0.918_938_5; // ½ ln 2π

/// Where a value head's standard deviation comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ValueStd {
    /// One learned `log σ` per component, the same in every state.
    #[default]
    Global,
    /// `log σ` from a linear head over the same input as the mean.
    State,
}

/// The map of one component from the Gaussian's variable to the value: `c + s·tanh(u)` for a
/// bounded component, the identity for an unbounded one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Squash(Option<(f32, f32)>);

impl Squash {
    pub fn of(spec: &ContinuousSpec, k: usize) -> Squash {
        Squash(
            spec.bounds(k)
                .map(|(lo, hi)| ((lo + hi) / 2.0, (hi - lo) / 2.0)),
        )
    }
    /// The value of `u`.
    pub fn apply(self, u: f32) -> f32 {
        match self.0 {
            None => u,
            Some((c, s)) => (c + s * u.tanh()).clamp(c - s, c + s),
        }
    }
    /// `(u, log |dy/du|)` of a value `y` (moved [`EDGE`] inside the bounds first).
    pub fn invert(self, y: f32) -> (f32, f32) {
        match self.0 {
            None => (y, 0.0),
            Some((c, s)) => {
                let z = ((y - c) / s).clamp(-1.0 + EDGE, 1.0 - EDGE);
                (z.atanh(), s.ln() + (1.0 - z * z).ln())
            }
        }
    }
    /// A value normalised for a network's input: `(y − c)/s` when bounded, `y` otherwise.
    pub fn normalise(self, y: f32) -> f32 {
        match self.0 {
            None => y,
            Some((c, s)) => (y - c) / s,
        }
    }
}

/// Where each class's components sit in a value head's output, and how they squash.
#[derive(Debug, Clone, PartialEq)]
pub struct ValueLayout {
    /// Per class: `(offset, dim)`, `None` for a class without a value.
    slices: Vec<Option<(usize, usize)>>,
    /// Per output column.
    squash: Vec<Squash>,
}

impl ValueLayout {
    /// The layout of `classes` (`None`: no value); `None` when no class has one.
    pub fn new(classes: &[Option<&ContinuousSpec>]) -> Option<ValueLayout> {
        let mut squash = Vec::new();
        let slices = classes
            .iter()
            .map(|c| {
                c.map(|spec| {
                    let at = (squash.len(), spec.dim);
                    squash.extend((0..spec.dim).map(|k| Squash::of(spec, k)));
                    at
                })
            })
            .collect();
        (!squash.is_empty()).then_some(ValueLayout { slices, squash })
    }
    pub fn width(&self) -> usize {
        self.squash.len()
    }
    /// `(offset, dim)` of class `c`'s value; `None` if it has none.
    pub fn get(&self, c: usize) -> Option<(usize, usize)> {
        self.slices.get(c).copied().flatten()
    }
    fn max_dim(&self) -> usize {
        self.slices.iter().flatten().map(|s| s.1).max().unwrap_or(0)
    }
    /// `(u, Σ log |dy/du|)` of class `c`'s value `y`.
    pub fn invert(&self, c: usize, y: &[f32]) -> (Vec<f32>, f32) {
        let (o, _) = self.get(c).expect("a class with a value");
        let mut jac = 0.0;
        let u = y
            .iter()
            .zip(&self.squash[o..])
            .map(|(&y, s)| {
                let (u, j) = s.invert(y);
                jac += j;
                u
            })
            .collect();
        (u, jac)
    }
}

/// The Gaussian heads of a network's classes: a linear layer from the network's row to every
/// class's mean side by side (and, with [`ValueStd::State`], another to its `log σ`). Built
/// only when some class has a value, so a model without continuous actions draws no weights.
#[derive(Debug, Clone)]
pub struct ValueHead {
    mean: Dense,
    log_std: LogStd,
    layout: ValueLayout,
}

#[derive(Debug, Clone)]
enum LogStd {
    Global(Tensor),
    State(Dense),
}

/// The value of one row for [`ValueHead::nll_rows`]: its class and the demonstrated value.
pub type ValueTarget<'a> = Option<(usize, &'a [f32])>;

impl ValueHead {
    /// The head over `input`-wide rows; `None` (no weights drawn) when no class has a value.
    pub fn new(
        input: usize,
        classes: &[Option<&ContinuousSpec>],
        std: ValueStd,
        vb: VarBuilder,
    ) -> Result<Option<ValueHead>> {
        let Some(layout) = ValueLayout::new(classes) else {
            return Ok(None);
        };
        let w = layout.width();
        let log_std = match std {
            ValueStd::Global => {
                LogStd::Global(vb.get_with_hints(w, "log_std", Init::Const(0.0))?)
            }
            ValueStd::State => LogStd::State(Dense::new(input, w, vb.pp("log_std"))?),
        };
        Ok(Some(ValueHead {
            mean: Dense::new(input, w, vb.pp("mean"))?,
            log_std,
            layout,
        }))
    }

    pub fn layout(&self) -> &ValueLayout {
        &self.layout
    }

    /// `x`: `n × input` → `(μ, log σ)`, each `n × width` (`log σ` clamped).
    pub fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let mean = self.mean.forward(x)?;
        let log_std = match &self.log_std {
            LogStd::Global(v) => v.unsqueeze(0)?.broadcast_as(mean.shape())?.contiguous()?,
            LogStd::State(d) => d.forward(x)?,
        };
        Ok((mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)?))
    }

    /// `−log p(y_r | c_r)` of every row of `x` (`n`; 0 for a row whose target is `None`).
    pub fn nll_rows(&self, x: &Tensor, targets: &[ValueTarget]) -> Result<Tensor> {
        let dev = Device::Cpu;
        let n = targets.len();
        let dm = self.layout.max_dim();
        let mut idx = vec![0u32; n * dm];
        let mut u = vec![0f32; n * dm];
        let mut on = vec![0f32; n * dm];
        let mut constant = vec![0f32; n];
        for (r, t) in targets.iter().enumerate() {
            let Some((c, y)) = t else { continue };
            let (o, d) = self.layout.get(*c).expect("a class with a value");
            let (ur, jac) = self.layout.invert(*c, y);
            for k in 0..d {
                idx[r * dm + k] = (o + k) as u32;
                u[r * dm + k] = ur[k];
                on[r * dm + k] = 1.0;
            }
            constant[r] = jac + d as f32 * HALF_LN_TAU;
        }
        let (mean, log_std) = self.forward(x)?;
        let idx = Tensor::from_vec(idx, (n, dm), &dev)?;
        let m = mean.gather(&idx, 1)?;
        let ls = log_std.gather(&idx, 1)?;
        let z = ((Tensor::from_vec(u, (n, dm), &dev)? - m)? * ls.neg()?.exp()?)?;
        let per = ((z.sqr()? * 0.5)? + ls)?;
        let per = (per * Tensor::from_vec(on, (n, dm), &dev)?)?.sum(D::Minus1)?;
        per + Tensor::from_vec(constant, n, &dev)?
    }

    pub fn to_cpu(&self) -> Result<CpuValueHead> {
        Ok(CpuValueHead {
            mean: self.mean.to_cpu()?,
            log_std: match &self.log_std {
                LogStd::Global(v) => CpuLogStd::Global(v.to_vec1()?),
                LogStd::State(d) => CpuLogStd::State(d.to_cpu()?),
            },
            layout: self.layout.clone(),
        })
    }
}

/// A [`ValueHead`]'s weights as plain vectors, for serving.
#[derive(Debug, Clone)]
pub struct CpuValueHead {
    mean: CpuDense,
    log_std: CpuLogStd,
    pub layout: ValueLayout,
}

#[derive(Debug, Clone)]
enum CpuLogStd {
    Global(Vec<f32>),
    State(CpuDense),
}

impl CpuValueHead {
    /// Class `c`'s value on row `x`: `squash(μ)`, or with `rng` a draw `squash(μ + σ·ε)`.
    /// `None` if the class has no value.
    pub fn value(
        &self,
        x: &[f32],
        c: usize,
        rng: Option<&mut dyn rand::RngCore>,
    ) -> Option<Vec<f32>> {
        let (o, d) = self.layout.get(c)?;
        let mut mean = vec![0.0; self.mean.out_dim()];
        self.mean.apply(x, &mut mean);
        let mut u = mean[o..o + d].to_vec();
        if let Some(rng) = rng {
            let log_std = match &self.log_std {
                CpuLogStd::Global(v) => v.clone(),
                CpuLogStd::State(dense) => {
                    let mut y = vec![0.0; dense.out_dim()];
                    dense.apply(x, &mut y);
                    y
                }
            };
            for (k, u) in u.iter_mut().enumerate() {
                let ls = log_std[o + k].clamp(LOG_STD_MIN, LOG_STD_MAX);
                *u += ls.exp() * standard_normal(rng);
            }
        }
        Some(
            u.iter()
                .zip(&self.layout.squash[o..])
                .map(|(&u, s)| s.apply(u))
                .collect(),
        )
    }
}

/// A draw from `N(0, 1)` (Box–Muller).
pub fn standard_normal(rng: &mut dyn rand::RngCore) -> f32 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// Footprint of a value head over `input`-wide rows of `width` components: parameters and
/// activations per row (mean, log σ, the standardised residual).
pub fn value_footprint(input: u64, width: u64, std: ValueStd) -> (u64, u64) {
    if width == 0 {
        return (0, 0);
    }
    let log_std = match std {
        ValueStd::Global => width,
        ValueStd::State => Footprint::dense(input, width),
    };
    (Footprint::dense(input, width) + log_std, 4 * width)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn spec(dim: usize, bounds: Option<(Vec<f32>, Vec<f32>)>) -> ContinuousSpec {
        let (low, high) = match bounds {
            Some((l, h)) => (Some(l), Some(h)),
            None => (None, None),
        };
        ContinuousSpec { dim, low, high }
    }

    /// A head over 2-wide rows for classes `[none, move (2-D, bounded [-1,1] and [0,4]),
    /// push (1-D, unbounded)]` with hand-set weights.
    fn head(std: ValueStd) -> ValueHead {
        let moving = spec(2, Some((vec![-1.0, 0.0], vec![1.0, 4.0])));
        let push = spec(1, None);
        let dev = Device::Cpu;
        let mut t = HashMap::new();
        // mean = x · w + b, w: 2 × 3.
        t.insert(
            "mean.w".to_string(),
            Tensor::new(&[[0.5f32, 0.0, 1.0], [0.0, -1.0, 2.0]], &dev).unwrap(),
        );
        t.insert(
            "mean.b".to_string(),
            Tensor::new(&[0.1f32, 0.2, -0.3], &dev).unwrap(),
        );
        t.insert(
            "log_std".to_string(),
            Tensor::new(&[-0.5f32, 0.25, 0.0], &dev).unwrap(),
        );
        t.insert(
            "log_std.w".to_string(),
            Tensor::new(&[[0.0f32, 0.0, 0.0], [1.0, 1.0, 1.0]], &dev).unwrap(),
        );
        t.insert(
            "log_std.b".to_string(),
            Tensor::new(&[0f32, 0.0, 0.0], &dev).unwrap(),
        );
        let vb = VarBuilder::from_tensors(t, candle_core::DType::F32, &dev);
        ValueHead::new(2, &[None, Some(&moving), Some(&push)], std, vb)
            .unwrap()
            .unwrap()
    }

    #[test]
    fn the_squashed_gaussian_log_likelihood_matches_a_hand_computation() {
        let x = Tensor::new(&[[1.0f32, 2.0], [0.0, -1.0]], &Device::Cpu).unwrap();
        let y0 = [0.5f32, 1.0];
        let y1 = [0.7f32];
        let got = head(ValueStd::Global)
            .nll_rows(&x, &[Some((1, &y0)), Some((2, &y1))])
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // Row 0, class 1: μ = (1·0.5 + 0.1, 2·(−1) + 0.2) = (0.6, −1.8), log σ = (−0.5, 0.25).
        // y = 0.5 in [−1, 1]: c = 0, s = 1, u = atanh(0.5); y = 1 in [0, 4]: c = 2, s = 2,
        // z = −0.5, u = atanh(−0.5); log |dy/du| = ln s + ln(1 − z²).
        let half_ln_tau = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let comp = |u: f64, m: f64, ls: f64, s: f64, z: f64| {
            0.5 * ((u - m) / ls.exp()).powi(2) + ls + half_ln_tau + s.ln() + (1.0 - z * z).ln()
        };
        let want0 = comp(0.5f64.atanh(), 0.6, -0.5, 1.0, 0.5)
            + comp((-0.5f64).atanh(), -1.8, 0.25, 2.0, -0.5);
        // Row 1, class 2 (unbounded): μ = 0·1 + (−1)·2 − 0.3 = −2.3, log σ = 0.
        let want1 = 0.5 * (0.7f64 + 2.3).powi(2) + half_ln_tau;
        assert!(
            (f64::from(got[0]) - want0).abs() < 1e-5,
            "{got:?} vs {want0}"
        );
        assert!(
            (f64::from(got[1]) - want1).abs() < 1e-5,
            "{got:?} vs {want1}"
        );

        // The state-dependent σ: log σ = x · w = x₁ for every component (row 1: −1).
        let got = head(ValueStd::State)
            .nll_rows(&x, &[None, Some((2, &y1))])
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let want = 0.5 * ((0.7f64 + 2.3) / (-1f64).exp()).powi(2) - 1.0 + half_ln_tau;
        assert_eq!(got[0], 0.0);
        assert!((f64::from(got[1]) - want).abs() < 1e-4, "{got:?} vs {want}");
    }

    #[test]
    fn a_greedy_value_is_the_squashed_mean_and_a_draw_stays_within_bounds() {
        let cpu = head(ValueStd::Global).to_cpu().unwrap();
        let v = cpu.value(&[1.0, 2.0], 1, None).unwrap();
        assert!((v[0] - 0.6f32.tanh()).abs() < 1e-6, "{v:?}");
        assert!(
            (v[1] - (2.0 + 2.0 * (-1.8f32).tanh())).abs() < 1e-6,
            "{v:?}"
        );
        assert_eq!(cpu.value(&[1.0, 2.0], 0, None), None);
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(3);
        let draws: Vec<Vec<f32>> = (0..200)
            .map(|_| cpu.value(&[1.0, 2.0], 1, Some(&mut rng)).unwrap())
            .collect();
        assert!(draws
            .iter()
            .all(|d| (-1.0..=1.0).contains(&d[0]) && (0.0..=4.0).contains(&d[1])));
        assert!(draws.iter().any(|d| (d[0] - v[0]).abs() > 0.05));
        // The mean of u = atanh(y) over draws is near μ = 0.6 (σ = e^−0.5 ≈ 0.61).
        let mean_u: f32 = draws.iter().map(|d| d[0].atanh()).sum::<f32>() / 200.0;
        assert!((mean_u - 0.6).abs() < 0.15, "{mean_u}");
    }
}
