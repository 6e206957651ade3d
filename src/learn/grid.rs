//! The patch-grid encoder (`conv.grid`): for image observations whose decisions depend on
//! where a marked cell (the agent) sits in a larger layout, such as a maze's next room.
//!
//! The image is cut into overlapping `patch × patch` windows every `stride` cells (an
//! unpadded strided convolution of `channels` and a 1×1 one, ReLU after each), giving a
//! coarse grid of cells: on the maze's 17×17 image with patch 5 and stride 4, one cell per
//! room with its four walls. `rounds` 3×3 convolutions then carry information across the grid,
//! each reading the patch features beside the previous round's state (`h ← relu(conv([e ‖
//! h]))`, `h₀ = 0`), so that after `r` rounds a cell has seen the cells `r` steps away (a
//! learned, value-iteration-like propagation). The embedding is read out where the marker is:
//! the mean of `h` over the windows that hold the marker cell (the cell of largest magnitude
//! in channel `marker`, first in row-major order; the image's centre when the channel is all
//! zero or missing), beside the maximum of `h` over the whole grid, then a dense layer of
//! `dense` units with a ReLU.
//!
//! Why it exists (measured, `examples/maze_probe.rs`; the README's Maze section): the
//! maze teacher's root decisions (which neighbouring room next, ~10 per episode), learnt as
//! plain classification from 300 training maps and scored on 200 held-out ones: the authors'
//! stack 0.61 after 9 epochs (146 s), a dense layer on the raw image 0.72, this encoder 0.92
//! after 15 epochs (69 s); from 1,000 maps with 8 rounds, 0.95. Translation across the grid
//! is shared by construction, where a dense layer on a pooled map must learn each room apart.
//!
//! Built from candle ops, not the hand-written kernels of [`super::conv`]: each convolution
//! is a gather of its taps (`index_select`, channel-last cells) and one matrix product, since
//! the grid is small (16 cells on the maze). candle's own `conv2d` spent ~60% of an h-BC
//! training step in its direct backward kernels (`perf record`), and was replaced. [`CpuGrid`] runs the same forward on one
//! observation with plain loops, for serving (checked against the candle forward to 1e-5).

use candle_core::{Device, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::domain::{FieldError, ObservationShape};

/// Sizes of the patch-grid encoder (`config.model.conv.grid`); see the module's
/// documentation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridConfig {
    /// Side of each window. The maze: 5 (a room and its walls).
    pub patch: usize,
    /// Cells between windows. The maze: 4.
    pub stride: usize,
    /// Channels of the grid.
    pub channels: usize,
    /// Propagation rounds across the grid.
    pub rounds: usize,
    /// The channel whose largest-magnitude cell is the readout's place (the agent's marker).
    pub marker: usize,
}

impl GridConfig {
    pub const MAX_PATCH: usize = 17;
    pub const MAX_CHANNELS: usize = 256;
    pub const MAX_ROUNDS: usize = 32;

    /// Checks the sizes; pointers relative to the `grid` object.
    pub fn check(&self, shape: Option<ObservationShape>) -> std::result::Result<(), FieldError> {
        if !(1..=Self::MAX_PATCH).contains(&self.patch) {
            return Err(FieldError::new(
                "/patch",
                format!("must be between 1 and {}", Self::MAX_PATCH),
            ));
        }
        if !(1..=self.patch).contains(&self.stride) {
            return Err(FieldError::new(
                "/stride",
                "must be between 1 and the patch's side (windows may overlap, not leave gaps)",
            ));
        }
        if !(1..=Self::MAX_CHANNELS).contains(&self.channels) {
            return Err(FieldError::new(
                "/channels",
                format!("must be between 1 and {}", Self::MAX_CHANNELS),
            ));
        }
        if self.rounds > Self::MAX_ROUNDS {
            return Err(FieldError::new(
                "/rounds",
                format!("at most {}", Self::MAX_ROUNDS),
            ));
        }
        check_channel("/marker", self.marker, shape)
    }

    /// The grid's side along an image side of `d` (an image smaller than a window is padded
    /// to one).
    fn cells(&self, d: usize) -> usize {
        d.saturating_sub(self.patch) / self.stride + 1
    }

    /// Parameters, floats an image keeps for the backward pass, and the embedding's width
    /// `dense`, on images of `shape` (for a job's memory estimate).
    pub fn footprint(&self, shape: ObservationShape, dense: usize) -> (u64, u64, u64) {
        let [c, h, w] = shape.map(|v| v as u64);
        let (p, ch, r) = (self.patch as u64, self.channels as u64, self.rounds as u64);
        let g = (self.cells(h as usize) * self.cells(w as usize)) as u64;
        let params = (c * p * p + 1) * ch
            + (ch + 1) * ch
            + r * (18 * ch + 1) * ch
            + (2 * ch + 1) * dense as u64;
        // im2col columns and outputs before and after the ReLU, per layer.
        let acts = g * (c * p * p + 2 * ch) + g * 3 * ch + r * g * (18 * ch + 2 * ch) + c * h * w;
        (params, acts + 2 * dense as u64, dense as u64)
    }
}

/// Refuses a channel the images do not have (at `pointer`), when their shape is known.
pub(crate) fn check_channel(
    pointer: &str,
    channel: usize,
    shape: Option<ObservationShape>,
) -> std::result::Result<(), FieldError> {
    match shape {
        Some(shape) if channel >= shape[0] => Err(FieldError::new(
            pointer,
            format!("the images have {} channels", shape[0]),
        )),
        _ => Ok(()),
    }
}

/// The cell (`y · W + x`) of `image` where `channel` is largest in magnitude (first in
/// row-major order on ties); the image's centre when the channel is all zero or missing.
pub(crate) fn marker_cell(shape: ObservationShape, image: &[f32], channel: usize) -> usize {
    let [_, h, w] = shape;
    let plane = image
        .get(channel * h * w..(channel + 1) * h * w)
        .unwrap_or(&[]);
    let mut at = (h / 2) * w + w / 2;
    let mut best = 0.0f32;
    for (i, v) in plane.iter().enumerate() {
        if v.abs() > best {
            (best, at) = (v.abs(), i);
        }
    }
    at
}

/// Where the readout looks in one image: per grid cell, `1/k` if it is one of the `k`
/// windows holding the marker cell, else 0.
fn readout_mask(cfg: &GridConfig, shape: ObservationShape, image: &[f32], out: &mut Vec<f32>) {
    let [_, h, w] = shape;
    let at = marker_cell(shape, image, cfg.marker);
    let (y, x) = (at / w, at % w);
    let (gh, gw) = (cfg.cells(h), cfg.cells(w));
    let covers = |v: usize, i: usize| v >= i * cfg.stride && v < i * cfg.stride + cfg.patch;
    let start = out.len();
    out.resize(start + gh * gw, 0.0);
    let mut k = 0;
    for i in 0..gh {
        for j in 0..gw {
            if covers(y, i) && covers(x, j) {
                out[start + i * gw + j] = 1.0;
                k += 1;
            }
        }
    }
    for v in &mut out[start..] {
        *v /= k.max(1) as f32;
    }
}

/// One convolution as a gather and a matrix product: the taps of every output cell
/// (`index`, into the input's cells with one extra zero cell for the padding) times the
/// weights `(taps · in) × out` (row `tap · in + c`), plus the bias, then the ReLU.
/// Activations are channel-last, `n × cells × channels`.
#[derive(Debug, Clone)]
struct Gathered {
    w: Tensor,
    b: Tensor,
    /// Per output cell, per tap, the input cell (`cells_in` for a padded tap).
    index: Vec<u32>,
    taps: usize,
    cells_in: usize,
}

impl Gathered {
    /// A `k × k` convolution from `h × w` cells of `input` channels to `output`, with
    /// `stride` and zero padding `pad`; weights `w`, `b` under `vb` (PyTorch's default
    /// initialisation).
    #[allow(clippy::too_many_arguments)]
    fn new(
        (h, w): (usize, usize),
        input: usize,
        output: usize,
        k: usize,
        stride: usize,
        pad: usize,
        vb: VarBuilder,
    ) -> Result<(Self, (usize, usize))> {
        let ho = (h + 2 * pad - k) / stride + 1;
        let wo = (w + 2 * pad - k) / stride + 1;
        let mut index = Vec::with_capacity(ho * wo * k * k);
        for i in 0..ho {
            for j in 0..wo {
                for di in 0..k {
                    for dj in 0..k {
                        let y = (i * stride + di) as isize - pad as isize;
                        let x = (j * stride + dj) as isize - pad as isize;
                        let inside = (0..h as isize).contains(&y) && (0..w as isize).contains(&x);
                        index.push(if inside {
                            (y as usize * w + x as usize) as u32
                        } else {
                            (h * w) as u32
                        });
                    }
                }
            }
        }
        let fan_in = input * k * k;
        let s = 1.0 / (fan_in.max(1) as f64).sqrt();
        let init = Init::Uniform { lo: -s, up: s };
        Ok((
            Gathered {
                w: vb.get_with_hints((fan_in, output), "w", init)?,
                b: vb.get_with_hints(output, "b", init)?,
                index,
                taps: k * k,
                cells_in: h * w,
            },
            (ho, wo),
        ))
    }

    /// `x`: `n × cells_in × in` → `n × cells_out × out`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, cells, c) = x.dims3()?;
        debug_assert_eq!(cells, self.cells_in);
        let padded = Tensor::cat(&[x, &Tensor::zeros((n, 1, c), x.dtype(), x.device())?], 1)?;
        let index = Tensor::from_slice(&self.index, self.index.len(), x.device())?;
        let out_cells = self.index.len() / self.taps;
        let cols = padded
            .index_select(&index, 1)?
            .reshape((n * out_cells, self.taps * c))?;
        cols.matmul(&self.w)?
            .broadcast_add(&self.b)?
            .relu()?
            .reshape((n, out_cells, ()))
    }

    fn to_cpu(&self) -> Result<CpuGathered> {
        Ok(CpuGathered {
            w: self.w.flatten_all()?.to_vec1()?,
            b: self.b.to_vec1()?,
            index: self.index.clone(),
            taps: self.taps,
            cells_in: self.cells_in,
        })
    }
}

/// The patch-grid encoder: `n × (C·H·W)` observations → `n × dense` embeddings.
#[derive(Debug, Clone)]
pub struct GridEncoder {
    cfg: GridConfig,
    shape: ObservationShape,
    patch: Gathered,
    mix: Gathered,
    rounds: Vec<Gathered>,
    /// `2·channels × dense`, as [`super::lstm::Dense`] stores it.
    dense_w: Tensor,
    dense_b: Tensor,
}

impl GridEncoder {
    /// Weights `patch`, `mix`, `round{i}` and `dense` under `vb`.
    pub fn new(
        cfg: GridConfig,
        dense: usize,
        shape: ObservationShape,
        vb: VarBuilder,
    ) -> Result<Self> {
        let [c, h, w] = shape;
        let ch = cfg.channels;
        // An image smaller than a window is read as if padded to one.
        let (hp, wp) = (h.max(cfg.patch), w.max(cfg.patch));
        let (patch, grid) =
            Gathered::new((hp, wp), c, ch, cfg.patch, cfg.stride, 0, vb.pp("patch"))?;
        debug_assert_eq!(grid, (cfg.cells(h), cfg.cells(w)));
        let (mix, _) = Gathered::new(grid, ch, ch, 1, 1, 0, vb.pp("mix"))?;
        let rounds = (0..cfg.rounds)
            .map(|i| {
                Gathered::new(grid, 2 * ch, ch, 3, 1, 1, vb.pp(format!("round{i}"))).map(|g| g.0)
            })
            .collect::<Result<_>>()?;
        let fan = 2 * ch;
        let s = 1.0 / (fan as f64).sqrt();
        let init = Init::Uniform { lo: -s, up: s };
        Ok(GridEncoder {
            cfg,
            shape,
            patch,
            mix,
            rounds,
            dense_w: vb.get_with_hints((fan, dense), "dense.w", init)?,
            dense_b: vb.get_with_hints(dense, "dense.b", init)?,
        })
    }

    pub fn out_dim(&self) -> usize {
        self.dense_b.dims1().unwrap_or(0)
    }

    /// `x`: `n × (C·H·W)` → `n × dense`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let n = x.dim(0)?;
        let [c, h, w] = self.shape;
        let p = self.cfg.patch;
        let mut img = x.reshape((n, c, h, w))?;
        if h < p {
            img = img.pad_with_zeros(2, 0, p - h)?;
        }
        if w < p {
            img = img.pad_with_zeros(3, 0, p - w)?;
        }
        let (hp, wp) = (h.max(p), w.max(p));
        // Channel-last cells.
        let img = img
            .reshape((n, c, hp * wp))?
            .transpose(1, 2)?
            .contiguous()?;
        let e = self.mix.forward(&self.patch.forward(&img)?)?;
        let mut state = e.zeros_like()?;
        for r in &self.rounds {
            state = r.forward(&Tensor::cat(&[&e, &state], 2)?)?;
        }
        let g = self.cfg.cells(h) * self.cfg.cells(w);
        let values = x.flatten_all()?.to_vec1::<f32>()?;
        let mut mask = Vec::with_capacity(n * g);
        for image in values.chunks_exact(c * h * w) {
            readout_mask(&self.cfg, self.shape, image, &mut mask);
        }
        let mask = Tensor::from_vec(mask, (n, 1, g), &Device::Cpu)?;
        let at = mask.matmul(&state)?.squeeze(1)?;
        let all = state.max(1)?;
        Tensor::cat(&[&at, &all], 1)?
            .matmul(&self.dense_w)?
            .broadcast_add(&self.dense_b)?
            .relu()
    }

    pub fn to_cpu(&self) -> Result<CpuGrid> {
        Ok(CpuGrid {
            cfg: self.cfg,
            shape: self.shape,
            patch: self.patch.to_cpu()?,
            mix: self.mix.to_cpu()?,
            rounds: self
                .rounds
                .iter()
                .map(Gathered::to_cpu)
                .collect::<Result<_>>()?,
            dense_w: self.dense_w.flatten_all()?.to_vec1()?,
            dense_b: self.dense_b.to_vec1()?,
        })
    }
}

#[derive(Debug, Clone)]
struct CpuGathered {
    w: Vec<f32>,
    b: Vec<f32>,
    index: Vec<u32>,
    taps: usize,
    cells_in: usize,
}

impl CpuGathered {
    /// `x`: `cells_in × in` (channel-last) → `cells_out × out`.
    fn forward(&self, x: &[f32]) -> Vec<f32> {
        let c = x.len() / self.cells_in;
        let out = self.b.len();
        let out_cells = self.index.len() / self.taps;
        let mut y = Vec::with_capacity(out_cells * out);
        for cell in self.index.chunks_exact(self.taps) {
            let mut acc = self.b.clone();
            for (t, &src) in cell.iter().enumerate() {
                if src as usize == self.cells_in {
                    continue;
                }
                let row = &x[src as usize * c..(src as usize + 1) * c];
                for (k, &v) in row.iter().enumerate() {
                    let w = &self.w[(t * c + k) * out..(t * c + k + 1) * out];
                    for (a, &wv) in acc.iter_mut().zip(w) {
                        *a += v * wv;
                    }
                }
            }
            y.extend(acc.iter().map(|v| v.max(0.0)));
        }
        y
    }
}

/// [`GridEncoder`]'s weights as plain vectors: one observation at a time, for serving.
#[derive(Debug, Clone)]
pub struct CpuGrid {
    cfg: GridConfig,
    shape: ObservationShape,
    patch: CpuGathered,
    mix: CpuGathered,
    rounds: Vec<CpuGathered>,
    dense_w: Vec<f32>,
    dense_b: Vec<f32>,
}

impl CpuGrid {
    /// One observation (`C·H·W` values) → its embedding.
    pub fn embed(&self, obs: &[f32]) -> Vec<f32> {
        let [c, h, w] = self.shape;
        let p = self.cfg.patch;
        let (hp, wp) = (h.max(p), w.max(p));
        // Channel-last cells of the (padded) image.
        let mut img = vec![0.0f32; hp * wp * c];
        for ch in 0..c {
            for y in 0..h {
                for x in 0..w {
                    img[(y * wp + x) * c + ch] = obs[(ch * h + y) * w + x];
                }
            }
        }
        let e = self.mix.forward(&self.patch.forward(&img));
        let ch = self.cfg.channels;
        let g = e.len() / ch;
        let mut state = vec![0.0f32; e.len()];
        for r in &self.rounds {
            let mut input = Vec::with_capacity(2 * e.len());
            for cell in 0..g {
                input.extend_from_slice(&e[cell * ch..(cell + 1) * ch]);
                input.extend_from_slice(&state[cell * ch..(cell + 1) * ch]);
            }
            state = r.forward(&input);
        }
        let mut mask = Vec::with_capacity(g);
        readout_mask(&self.cfg, self.shape, obs, &mut mask);
        let mut z = vec![0.0f32; 2 * ch];
        z[ch..].fill(f32::NEG_INFINITY);
        for (cell, &m) in mask.iter().enumerate() {
            for k in 0..ch {
                let v = state[cell * ch + k];
                z[k] += m * v;
                z[ch + k] = z[ch + k].max(v);
            }
        }
        let dense = self.dense_b.len();
        let mut out = self.dense_b.clone();
        for (i, &zi) in z.iter().enumerate() {
            for (j, o) in out.iter_mut().enumerate() {
                *o += zi * self.dense_w[i * dense + j];
            }
        }
        for o in &mut out {
            *o = o.max(0.0);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::params::Params;
    use rand::{Rng, SeedableRng};

    const MAZE: GridConfig = GridConfig {
        patch: 5,
        stride: 4,
        channels: 8,
        rounds: 3,
        marker: 0,
    };

    #[test]
    fn the_readout_looks_at_every_window_holding_the_marker_and_only_there() {
        let shape = [3, 17, 17];
        let mut image = vec![0.0f32; 3 * 17 * 17];
        // Inside room (1, 2): one window.
        image[6 * 17 + 10] = 0.4;
        let mut m = Vec::new();
        readout_mask(&MAZE, shape, &image, &mut m);
        assert_eq!(m.len(), 16);
        assert_eq!(m[4 + 2], 1.0);
        assert_eq!(m.iter().sum::<f32>(), 1.0);
        // On the wall line between rooms (1, 2) and (2, 2): both windows, half each.
        image[6 * 17 + 10] = 0.0;
        image[8 * 17 + 10] = 0.4;
        m.clear();
        readout_mask(&MAZE, shape, &image, &mut m);
        assert_eq!((m[4 + 2], m[8 + 2]), (0.5, 0.5));
        assert_eq!(m.iter().filter(|&&v| v > 0.0).count(), 2);
    }

    #[test]
    fn serving_embeds_an_observation_as_the_training_forward_does() {
        for (cfg, shape) in [
            (MAZE, [3, 17, 17]),
            (
                GridConfig {
                    patch: 3,
                    stride: 2,
                    channels: 4,
                    rounds: 0,
                    marker: 1,
                },
                [2, 2, 7],
            ),
        ] {
            let (_, vb) = Params::seeded(4);
            let e = GridEncoder::new(cfg, 12, shape, vb).unwrap();
            let len = shape.iter().product::<usize>();
            let mut rng = rand::rngs::StdRng::seed_from_u64(9);
            let v: Vec<f32> = (0..3 * len).map(|_| rng.random_range(-1.0..1.0)).collect();
            let y = e
                .forward(&Tensor::from_vec(v.clone(), (3, len), &Device::Cpu).unwrap())
                .unwrap();
            assert_eq!(y.dims(), &[3, 12]);
            let y: Vec<Vec<f32>> = y.to_vec2().unwrap();
            let cpu = e.to_cpu().unwrap();
            for (row, image) in y.iter().zip(v.chunks(len)) {
                let got = cpu.embed(image);
                for (a, b) in got.iter().zip(row) {
                    assert!((a - b).abs() < 1e-5, "{a} against {b}");
                }
            }
        }
    }

    #[test]
    fn a_grid_refuses_sizes_it_cannot_build_naming_the_field() {
        let bad = |g: GridConfig| g.check(Some([3, 17, 17])).unwrap_err().pointer;
        assert_eq!(bad(GridConfig { patch: 0, ..MAZE }), "/patch");
        assert_eq!(bad(GridConfig { stride: 6, ..MAZE }), "/stride");
        assert_eq!(
            bad(GridConfig {
                channels: 0,
                ..MAZE
            }),
            "/channels"
        );
        assert_eq!(bad(GridConfig { rounds: 33, ..MAZE }), "/rounds");
        assert_eq!(bad(GridConfig { marker: 3, ..MAZE }), "/marker");
        assert!(MAZE.check(None).is_ok());
    }
}
