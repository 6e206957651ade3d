//! The convolutional encoder every model embeds image observations through, when the schema
//! declares an [`observation_shape`](crate::domain::Schema::observation_shape).
//!
//! The default stack is Le et al.'s maze network: two 3×3 convolutions of 32 (the first padded
//! to keep the size, the second unpadded), a 2×2 max-pool, the same with 64, and a dense layer
//! of 256, ReLU after every layer. On a `[3, 17, 17]` image: 17 → 17 → 15 → 7 → 7 → 5 → 2, so
//! the dense layer reads `2·2·64 = 256` values. (The authors' dropout is left out: training
//! here is deterministic given the seed.) [`ConvConfig`] sizes it (`config.model.conv`).
//!
//! How it runs: a convolution is `im2col` (a custom candle op with a hand-written `col2im`
//! backward) followed by one matmul over every output pixel of the batch, so the gradient of
//! the weights is a matmul too; activations stay channel-last (`(n·h·w) × c`), which is what
//! the matmul produces and the next `im2col` reads; the max-pool is a custom op as well. The
//! first `im2col` reads the observation in the schema's channel-first order directly.
//!
//! Any shape works: an unpadded convolution whose input is smaller than the kernel in a
//! dimension is padded in that dimension instead, and a pool over a dimension of 1 keeps it.
//!
//! Serving: [`CpuConv`] runs the same layers in plain Rust for one observation (im2col, then
//! the row kernel every served model uses, `kernels::affine`), without candle's per-op
//! dispatch and allocation, so serving needs no candle tensors at all (a test checks it
//! against the candle forward to 1e-5). Measured over HTTP (`hilt serve`, one worker, a
//! `[3, 17, 17]` schema, the `Server-Timing` of 200 steps, on this 2-core machine under a load
//! of ~8): a bc-mlp step takes 1.38 ms p50 in the server, an HVIL step (shared encoder)
//! 2.28 ms; the same request with a one-value-short observation, refused after its 866 floats
//! are parsed, 0.16 ms / 0.35 ms. JSON parsing is thus at most ~12–15% of a step: the
//! encoder dominates, and the step API keeps plain JSON floats (no compact form).
//!
//! Training throughput (`hilt bench train --image 3,17,17` beside
//! `python3 benches/conv_torch.py --image 3,17,17`, the same network, Adam, batch 32, one
//! thread, run one after the other under the same load): 118–120 samples/s here against
//! PyTorch 2.15's 332. A profile puts ~28% in gemm's microkernel, ~13% in candle's elementwise
//! ops (ReLU's backward, bias and gradient sums) and ~20% in page faults and zeroing of the
//! large per-batch buffers: fusing bias+ReLU into the ops and reusing buffers is the next step.

use candle_core::{CpuStorage, CustomOp1, Layout, Module, Result, Shape, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::lstm::{CpuDense, Dense};
use crate::domain::{FieldError, ObservationShape, Schema};

/// Sizes of the convolutional encoder (`config.model.conv`), used when the dataset's schema
/// has an observation shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ConvConfig {
    /// Output channels of each block: two `kernel × kernel` convolutions (the first padded,
    /// the second not) and a 2×2 max-pool. The authors: `[32, 64]`.
    pub blocks: Vec<usize>,
    /// Side of every convolution kernel (odd). The authors: 3.
    pub kernel: usize,
    /// Units of the dense layer after the last block: the embedding's width. The authors: 256.
    pub dense: usize,
}

impl Default for ConvConfig {
    fn default() -> Self {
        ConvConfig {
            blocks: vec![32, 64],
            kernel: 3,
            dense: 256,
        }
    }
}

impl ConvConfig {
    pub const MAX_BLOCKS: usize = 6;
    pub const MAX_CHANNELS: usize = 512;
    pub const MAX_KERNEL: usize = 9;
    pub const MAX_DENSE: usize = 4_096;

    /// Checks the sizes; pointers are relative to the `conv` object.
    /// The encoder's size on images of `shape` (the geometry of [`ConvEncoder::new`]), for a
    /// job's memory estimate: its parameters, the floats an image keeps for the backward pass
    /// (im2col columns, each convolution's output before and after the ReLU, the pooled maps,
    /// the dense layer's), and the width of the embedding.
    pub fn footprint(&self, shape: ObservationShape) -> (u64, u64, u64) {
        let [c0, h0, w0] = shape;
        let (mut ch, mut h, mut w) = (c0 as u64, h0 as u64, w0 as u64);
        let k = self.kernel as u64;
        let dense = |i: u64, o: u64| i * o + o;
        let (mut params, mut acts) = (0u64, 0u64);
        for &out in &self.blocks {
            let out = out as u64;
            for same in [true, false] {
                let pad = |d: u64| if same || d < k { k / 2 } else { 0 };
                let (ho, wo) = (h + 2 * pad(h) + 1 - k, w + 2 * pad(w) + 1 - k);
                let cols = k * k * ch;
                params += dense(cols, out);
                acts += ho * wo * (cols + 2 * out);
                (h, w, ch) = (ho, wo, out);
            }
            let (ho, wo) = (h / h.min(2), w / w.min(2));
            acts += ho * wo * ch;
            (h, w) = (ho, wo);
        }
        let width = self.dense as u64;
        params += dense(h * w * ch, width);
        acts += 2 * width;
        (params, acts, width)
    }

    pub fn check(&self) -> std::result::Result<(), FieldError> {
        if self.blocks.len() > Self::MAX_BLOCKS {
            return Err(FieldError::new(
                "/blocks",
                format!("at most {} blocks", Self::MAX_BLOCKS),
            ));
        }
        if let Some(i) = self
            .blocks
            .iter()
            .position(|&c| !(1..=Self::MAX_CHANNELS).contains(&c))
        {
            return Err(FieldError::new(
                format!("/blocks/{i}"),
                format!("must be between 1 and {}", Self::MAX_CHANNELS),
            ));
        }
        if self.kernel.is_multiple_of(2) || self.kernel > Self::MAX_KERNEL {
            return Err(FieldError::new(
                "/kernel",
                format!("must be odd, between 1 and {}", Self::MAX_KERNEL),
            ));
        }
        if !(1..=Self::MAX_DENSE).contains(&self.dense) {
            return Err(FieldError::new(
                "/dense",
                format!("must be between 1 and {}", Self::MAX_DENSE),
            ));
        }
        Ok(())
    }
}

/// One convolution's geometry: input `h × w × c` (channel-last, or channel-first when `chw`),
/// a `k × k` kernel, zero padding `ph`, `pw`, output `ho × wo`.
#[derive(Debug, Clone, Copy)]
struct ConvGeom {
    h: usize,
    w: usize,
    c: usize,
    k: usize,
    ph: usize,
    pw: usize,
    ho: usize,
    wo: usize,
    chw: bool,
}

impl ConvGeom {
    /// `same`: padded to keep the size; otherwise unpadded where the input is large enough.
    fn new(h: usize, w: usize, c: usize, k: usize, same: bool, chw: bool) -> Self {
        let pad = |d: usize| if same || d < k { k / 2 } else { 0 };
        let (ph, pw) = (pad(h), pad(w));
        ConvGeom {
            h,
            w,
            c,
            k,
            ph,
            pw,
            ho: h + 2 * ph + 1 - k,
            wo: w + 2 * pw + 1 - k,
            chw,
        }
    }
    fn in_len(&self) -> usize {
        self.h * self.w * self.c
    }
    fn cols(&self) -> usize {
        self.k * self.k * self.c
    }
    /// Index of input value `(y, x, ch)` of image `b`.
    #[inline(always)]
    fn at(&self, b: usize, y: usize, x: usize, ch: usize) -> usize {
        if self.chw {
            ((b * self.c + ch) * self.h + y) * self.w + x
        } else {
            ((b * self.h + y) * self.w + x) * self.c + ch
        }
    }
    /// Calls `f(input index, column index)` for every in-bounds tap of output row `(oy, ox)`.
    #[inline(always)]
    fn taps(&self, b: usize, oy: usize, ox: usize, mut f: impl FnMut(usize, usize)) {
        for ky in 0..self.k {
            let Some(iy) = (oy + ky).checked_sub(self.ph).filter(|&y| y < self.h) else {
                continue;
            };
            for kx in 0..self.k {
                let Some(ix) = (ox + kx).checked_sub(self.pw).filter(|&x| x < self.w) else {
                    continue;
                };
                let col = (ky * self.k + kx) * self.c;
                for ch in 0..self.c {
                    f(self.at(b, iy, ix, ch), col + ch);
                }
            }
        }
    }
}

/// `x` (`n` images) → `(n·ho·wo) × (k·k·c)` patches, columns ordered `(ky, kx, c)`.
fn im2col(x: &[f32], g: &ConvGeom, n: usize) -> Vec<f32> {
    let cols = g.cols();
    let mut out = vec![0.0f32; n * g.ho * g.wo * cols];
    for b in 0..n {
        for oy in 0..g.ho {
            for ox in 0..g.wo {
                let row = &mut out[((b * g.ho + oy) * g.wo + ox) * cols..][..cols];
                g.taps(b, oy, ox, |i, c| row[c] = x[i]);
            }
        }
    }
    out
}

/// The adjoint of [`im2col`]: sums patch gradients back onto the input.
fn col2im(dcols: &[f32], g: &ConvGeom, n: usize) -> Vec<f32> {
    let cols = g.cols();
    let mut dx = vec![0.0f32; n * g.in_len()];
    for b in 0..n {
        for oy in 0..g.ho {
            for ox in 0..g.wo {
                let row = &dcols[((b * g.ho + oy) * g.wo + ox) * cols..][..cols];
                g.taps(b, oy, ox, |i, c| dx[i] += row[c]);
            }
        }
    }
    dx
}

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("conv: {what} must be f32")
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("conv: {what} must be contiguous")
    };
    Ok(&v[a..b])
}

/// [`im2col`] as a candle op, its backward [`col2im`].
struct Im2Col(ConvGeom);

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = &self.0;
        let x = contiguous(s, l, "input")?;
        let n = x.len() / g.in_len();
        if n * g.in_len() != x.len() {
            candle_core::bail!("im2col: input of {} values for {g:?}", x.len());
        }
        let out = im2col(x, g, n);
        Ok((
            CpuStorage::F32(out),
            Shape::from((n * g.ho * g.wo, g.cols())),
        ))
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = &self.0;
        let n = arg.elem_count() / g.in_len();
        let d = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let dx = col2im(&d, g, n);
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// A max-pool over channel-last `h × w × c` images, window and stride `wy × wx`.
#[derive(Debug, Clone, Copy)]
struct PoolGeom {
    h: usize,
    w: usize,
    c: usize,
    wy: usize,
    wx: usize,
    ho: usize,
    wo: usize,
}

impl PoolGeom {
    /// 2×2, stride 2, flooring; a dimension of 1 stays 1.
    fn new(h: usize, w: usize, c: usize) -> Self {
        let (wy, wx) = (h.min(2), w.min(2));
        PoolGeom {
            h,
            w,
            c,
            wy,
            wx,
            ho: h / wy,
            wo: w / wx,
        }
    }
    /// Calls `f(output index, input index of the window's first maximum)`.
    fn argmax(&self, x: &[f32], n: usize, mut f: impl FnMut(usize, usize)) {
        for b in 0..n {
            for oy in 0..self.ho {
                for ox in 0..self.wo {
                    for ch in 0..self.c {
                        let mut best = usize::MAX;
                        let mut v = f32::NEG_INFINITY;
                        for dy in 0..self.wy {
                            for dx in 0..self.wx {
                                let (y, xx) = (oy * self.wy + dy, ox * self.wx + dx);
                                let i = ((b * self.h + y) * self.w + xx) * self.c + ch;
                                if best == usize::MAX || x[i] > v {
                                    best = i;
                                    v = x[i];
                                }
                            }
                        }
                        f(((b * self.ho + oy) * self.wo + ox) * self.c + ch, best);
                    }
                }
            }
        }
    }
}

struct MaxPool(PoolGeom);

impl CustomOp1 for MaxPool {
    fn name(&self) -> &'static str {
        "max-pool"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = &self.0;
        let x = contiguous(s, l, "input")?;
        let n = x.len() / (g.h * g.w * g.c);
        let mut out = vec![0.0f32; n * g.ho * g.wo * g.c];
        g.argmax(x, n, |o, i| out[o] = x[i]);
        Ok((CpuStorage::F32(out), Shape::from((n * g.ho * g.wo, g.c))))
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = &self.0;
        let x = arg.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let d = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let n = x.len() / (g.h * g.w * g.c);
        let mut dx = vec![0.0f32; x.len()];
        g.argmax(&x, n, |o, i| dx[i] += d[o]);
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// One layer of the stack.
#[derive(Debug, Clone)]
enum Layer {
    Conv(ConvGeom, Dense),
    Pool(PoolGeom),
}

/// The convolutional encoder: `n × (C·H·W)` observations (the schema's row-major
/// `[c][h][w]`) → `n × dense` embeddings.
#[derive(Debug, Clone)]
pub struct ConvEncoder {
    layers: Vec<Layer>,
    dense: Dense,
    /// Values per image after the last block.
    flat: usize,
    out: usize,
    in_len: usize,
}

impl ConvEncoder {
    /// The stack for images of `shape`, weights `conv{i}.w`/`.b` and `dense.w`/`.b` under `vb`
    /// (PyTorch's default initialisation, `U(±1/√fan_in)`).
    pub fn new(cfg: &ConvConfig, shape: ObservationShape, vb: VarBuilder) -> Result<Self> {
        let [c0, h0, w0] = shape;
        let (mut h, mut w, mut c) = (h0, w0, c0);
        let mut layers = Vec::new();
        let mut conv = 0;
        for &out in &cfg.blocks {
            for same in [true, false] {
                let g = ConvGeom::new(h, w, c, cfg.kernel, same, conv == 0);
                let d = Dense::new(g.cols(), out, vb.pp(format!("conv{conv}")))?;
                layers.push(Layer::Conv(g, d));
                (h, w, c) = (g.ho, g.wo, out);
                conv += 1;
            }
            let p = PoolGeom::new(h, w, c);
            layers.push(Layer::Pool(p));
            (h, w) = (p.ho, p.wo);
        }
        let flat = h * w * c;
        Ok(ConvEncoder {
            layers,
            dense: Dense::new(flat, cfg.dense, vb.pp("dense"))?,
            flat,
            out: cfg.dense,
            in_len: c0 * h0 * w0,
        })
    }

    /// Width of an embedding.
    pub fn out_dim(&self) -> usize {
        self.out
    }

    /// `x`: `n × (C·H·W)` → `n × dense`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let n = x.dim(0)?;
        if x.dim(1)? != self.in_len {
            candle_core::bail!(
                "conv: observations of {} values, expected {}",
                x.dim(1)?,
                self.in_len
            );
        }
        // Images as channel-first values; the first im2col reads that layout.
        let mut h = x.contiguous()?;
        for layer in &self.layers {
            h = match layer {
                Layer::Conv(g, d) => d.forward(&h.apply_op1(Im2Col(*g))?)?.relu()?,
                Layer::Pool(p) => h.contiguous()?.apply_op1(MaxPool(*p))?,
            };
        }
        self.dense.forward(&h.reshape((n, self.flat))?)?.relu()
    }

    /// Plain-Rust weights for serving.
    pub fn to_cpu(&self) -> Result<CpuConv> {
        let layers = self
            .layers
            .iter()
            .map(|l| {
                Ok(match l {
                    Layer::Conv(g, d) => CpuLayer::Conv(*g, d.to_cpu()?),
                    Layer::Pool(p) => CpuLayer::Pool(*p),
                })
            })
            .collect::<Result<_>>()?;
        Ok(CpuConv {
            layers,
            dense: self.dense.to_cpu()?,
        })
    }
}

#[derive(Debug, Clone)]
enum CpuLayer {
    Conv(ConvGeom, CpuDense),
    Pool(PoolGeom),
}

/// The encoder's weights as plain vectors: one observation at a time, for serving.
#[derive(Debug, Clone)]
pub struct CpuConv {
    layers: Vec<CpuLayer>,
    dense: CpuDense,
}

impl CpuConv {
    /// One observation (`C·H·W` values) → its embedding.
    pub fn embed(&self, obs: &[f32]) -> Vec<f32> {
        let mut h = obs.to_vec();
        for layer in &self.layers {
            h = match layer {
                CpuLayer::Conv(g, d) => {
                    let cols = im2col(&h, g, 1);
                    let (k, o) = (g.cols(), d.out_dim());
                    let mut y = vec![0.0f32; g.ho * g.wo * o];
                    for (x, y) in cols.chunks_exact(k).zip(y.chunks_exact_mut(o)) {
                        d.apply(x, y);
                    }
                    y.iter_mut().for_each(|v| *v = v.max(0.0));
                    y
                }
                CpuLayer::Pool(p) => {
                    let mut y = vec![0.0f32; p.ho * p.wo * p.c];
                    p.argmax(&h, 1, |o, i| y[o] = h[i]);
                    y
                }
            };
        }
        let mut e = vec![0.0f32; self.dense.out_dim()];
        self.dense.apply(&h, &mut e);
        e.iter_mut().for_each(|v| *v = v.max(0.0));
        e
    }
}

/// How a model reads observations: as they are, or through a convolutional encoder when the
/// schema has an observation shape.
#[derive(Debug, Clone)]
pub enum ObsInput {
    Flat(usize),
    Conv(ConvEncoder),
}

impl ObsInput {
    /// Flat observations create no weights (models without a shape are unchanged); images
    /// get an encoder under `vb`.
    pub fn new(schema: &Schema, cfg: &ConvConfig, vb: VarBuilder) -> Result<Self> {
        Ok(match schema.observation_shape() {
            None => ObsInput::Flat(schema.observation_dim()),
            Some(shape) => ObsInput::Conv(ConvEncoder::new(cfg, shape, vb)?),
        })
    }
    /// Width of what the model reads for one observation.
    pub fn dim(&self) -> usize {
        match self {
            ObsInput::Flat(d) => *d,
            ObsInput::Conv(e) => e.out_dim(),
        }
    }
    pub fn is_flat(&self) -> bool {
        matches!(self, ObsInput::Flat(_))
    }
    /// `n × observation_dim` → `n × dim()`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            ObsInput::Flat(_) => Ok(x.clone()),
            ObsInput::Conv(e) => e.forward(x),
        }
    }
    pub fn to_cpu(&self) -> Result<CpuObsInput> {
        Ok(match self {
            ObsInput::Flat(_) => CpuObsInput::Flat,
            ObsInput::Conv(e) => CpuObsInput::Conv(e.to_cpu()?),
        })
    }
}

/// [`ObsInput`] for serving.
#[derive(Debug, Clone)]
pub enum CpuObsInput {
    Flat,
    Conv(CpuConv),
}

impl CpuObsInput {
    /// What the model reads for `obs`: the observation itself, or its embedding.
    pub fn embed<'a>(&self, obs: &'a [f32]) -> std::borrow::Cow<'a, [f32]> {
        match self {
            CpuObsInput::Flat => std::borrow::Cow::Borrowed(obs),
            CpuObsInput::Conv(c) => std::borrow::Cow::Owned(c.embed(obs)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::params::Params;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    fn images(n: usize, len: usize, seed: u64) -> Tensor {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let v: Vec<f32> = (0..n * len).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(v, (n, len), &Device::Cpu).unwrap()
    }

    #[test]
    fn the_authors_stack_maps_a_17_by_17_image_to_256_values_through_a_2_by_2_grid() {
        let (_, vb) = Params::seeded(1);
        let e = ConvEncoder::new(&ConvConfig::default(), [3, 17, 17], vb).unwrap();
        assert_eq!(e.flat, 2 * 2 * 64);
        let y = e.forward(&images(5, 867, 2)).unwrap();
        assert_eq!(y.dims(), &[5, 256]);
        // Any shape works, down to a single pixel.
        for shape in [[1, 1, 1], [2, 1, 9], [1, 4, 3], [3, 10, 10]] {
            let (_, vb) = Params::seeded(1);
            let e = ConvEncoder::new(&ConvConfig::default(), shape, vb).unwrap();
            let len = shape.iter().product();
            assert_eq!(e.forward(&images(2, len, 3)).unwrap().dims(), &[2, 256]);
        }
    }

    /// A direct convolution of channel-first images (the obvious loops), for reference.
    fn conv_ref(x: &[f32], g: &ConvGeom, w: &[f32], b: &[f32], o: usize) -> Vec<f32> {
        let mut y = vec![0.0; g.ho * g.wo * o];
        for oy in 0..g.ho {
            for ox in 0..g.wo {
                for oc in 0..o {
                    let mut s = b[oc];
                    for ky in 0..g.k {
                        for kx in 0..g.k {
                            let (iy, ix) = (oy + ky, ox + kx);
                            if iy < g.ph || ix < g.pw || iy - g.ph >= g.h || ix - g.pw >= g.w {
                                continue;
                            }
                            for c in 0..g.c {
                                let xi = x[(c * g.h + iy - g.ph) * g.w + ix - g.pw];
                                s += xi * w[((ky * g.k + kx) * g.c + c) * o + oc];
                            }
                        }
                    }
                    y[(oy * g.wo + ox) * o + oc] = s;
                }
            }
        }
        y
    }

    #[test]
    fn im2col_and_a_matmul_are_a_convolution() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(4);
        for same in [true, false] {
            let g = ConvGeom::new(6, 5, 2, 3, same, true);
            let x: Vec<f32> = (0..g.in_len())
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let o = 3;
            let w: Vec<f32> = (0..g.cols() * o)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let b = vec![0.5, -0.5, 0.1];
            let cols = im2col(&x, &g, 1);
            let d = CpuDense {
                w: w.clone(),
                b: b.clone(),
            };
            let mut y = vec![0.0; g.ho * g.wo * o];
            for (xr, yr) in cols.chunks_exact(g.cols()).zip(y.chunks_exact_mut(o)) {
                d.apply(xr, yr);
            }
            let r = conv_ref(&x, &g, &w, &b, o);
            assert!(y.iter().zip(&r).all(|(a, b)| (a - b).abs() < 1e-5));
        }
    }

    #[test]
    fn the_serving_path_matches_the_candle_forward() {
        let (_, vb) = Params::seeded(5);
        let e = ConvEncoder::new(&ConvConfig::default(), [3, 17, 17], vb).unwrap();
        let x = images(3, 867, 6);
        let y = e.forward(&x).unwrap().to_vec2::<f32>().unwrap();
        let cpu = e.to_cpu().unwrap();
        let rows = x.to_vec2::<f32>().unwrap();
        for (r, want) in rows.iter().zip(&y) {
            let got = cpu.embed(r);
            let diff = got
                .iter()
                .zip(want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(diff < 1e-5, "{diff}");
        }
    }

    #[test]
    fn the_encoder_gradient_matches_finite_differences() {
        let (params, vb) = Params::seeded(7);
        let cfg = ConvConfig {
            blocks: vec![3],
            kernel: 3,
            dense: 4,
        };
        let e = ConvEncoder::new(&cfg, [2, 6, 5], vb).unwrap();
        // A tracked input too: the gradient through col2im and the pool.
        let x = Var::from_tensor(&images(2, 60, 8)).unwrap();
        let weights = images(2, 4, 9);
        let loss = |x: &Tensor| {
            (e.forward(x).unwrap() * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64
        };
        let l = (e.forward(x.as_tensor()).unwrap() * &weights)
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = l.backward().unwrap();
        let eps = 1e-2f32;
        let mut checked = 0;
        let mut vars: Vec<Var> = params.vars().into_iter().map(|(_, v)| v).collect();
        vars.push(x.clone());
        for v in &vars {
            let g = grads
                .get(v)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let base = v
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            for i in (0..base.len()).step_by(7) {
                let mut p = base.clone();
                p[i] += eps;
                v.set(&Tensor::from_vec(p.clone(), v.shape(), &Device::Cpu).unwrap())
                    .unwrap();
                let up = loss(x.as_tensor());
                p[i] -= 2.0 * eps;
                v.set(&Tensor::from_vec(p, v.shape(), &Device::Cpu).unwrap())
                    .unwrap();
                let down = loss(x.as_tensor());
                v.set(&Tensor::from_vec(base.clone(), v.shape(), &Device::Cpu).unwrap())
                    .unwrap();
                let fd = (up - down) / (2.0 * eps as f64);
                assert!(
                    (fd - g[i] as f64).abs() < 2e-2 * (1.0 + fd.abs()),
                    "index {i}: finite difference {fd}, gradient {}",
                    g[i]
                );
                checked += 1;
            }
        }
        assert!(checked > 20);
    }

    #[test]
    fn a_conv_config_names_the_field_it_refuses() {
        let bad = |c: ConvConfig| c.check().unwrap_err().pointer;
        let d = ConvConfig::default();
        assert_eq!(
            bad(ConvConfig {
                kernel: 4,
                ..d.clone()
            }),
            "/kernel"
        );
        assert_eq!(
            bad(ConvConfig {
                dense: 0,
                ..d.clone()
            }),
            "/dense"
        );
        assert_eq!(
            bad(ConvConfig {
                blocks: vec![32, 0],
                ..d.clone()
            }),
            "/blocks/1"
        );
        assert_eq!(
            bad(ConvConfig {
                blocks: vec![8; 7],
                ..d.clone()
            }),
            "/blocks"
        );
        assert!(d.check().is_ok());
    }
}
