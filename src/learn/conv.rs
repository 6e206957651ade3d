//! The convolutional encoder every model embeds image observations through, when the schema
//! declares an [`observation_shape`](crate::domain::Schema::observation_shape).
//!
//! The default stack is Le et al.'s maze network: two 3×3 convolutions of 32 (the first padded
//! to keep the size, the second unpadded), a 2×2 max-pool, the same with 64, and a dense layer
//! of 256, ReLU after every layer. On a `[3, 17, 17]` image: 17 → 17 → 15 → 7 → 7 → 5 → 2, so
//! the dense layer reads `2·2·64 = 256` values. (The authors' dropout is left out: training
//! here is deterministic given the seed.) [`ConvConfig`] sizes it (`config.model.conv`).
//!
//! How it runs: each convolution and its ReLU is one candle op ([`ConvRelu`], on input,
//! weights and bias) written by hand, because candle's own ops spent most of a training step
//! outside the arithmetic (`perf record` of `hilt bench train`: 28% in gemm's microkernel, ~20%
//! in page faults and zeroing of fresh per-batch buffers, ~13% in candle's elementwise ops for
//! the bias, the ReLU and their gradients). The forward pass takes the batch in chunks of
//! images whose `im2col` patches fit the L2 cache, writes the bias into the output and adds
//! `patches · W` to it with the `gemm` crate (candle's own matmul kernels, called directly), then
//! applies the ReLU in place. The backward pass, chunk by chunk again, masks the gradient with
//! the ReLU, sums it for the bias, recomputes the chunk's patches for `dW += patchesᵀ · dZ`,
//! and (when the input needs one) computes `dZ · Wᵀ` and sums it back onto the input
//! (`col2im`). Buffers are per thread and reused. Activations stay channel-last
//! (`(n·h·w) × c`); the first `im2col` reads the observation in the schema's channel-first
//! order directly; the max-pool is a custom op as well, and the dense layer is a 1×1
//! convolution of a one-pixel image through the same op. Summation orders are fixed, so a seed
//! gives the same weights bit for bit.
//!
//! Any shape works: an unpadded convolution whose input is smaller than the kernel in a
//! dimension is padded in that dimension instead, and a pool over a dimension of 1 keeps it.
//!
//! Serving: [`CpuConv`] runs the same kernels on one observation without candle tensors (a
//! test checks it against the candle forward to 1e-5). `hilt bench serve --env maze
//! --concurrency 1 --train-steps 40` (an HVIL policy, shared encoder, JSON-float observations)
//! under a load of ~11: a step takes 239 µs p50 in the server (582 µs before these kernels,
//! measured right before it). A `perf record` of the step phase (client and server in one
//! process) puts ~50% in the encoder (gemm, `im2col`, the max-pool) and ~8% in deserialising
//! the request (serde_json's number parsing, serde_path_to_error): the step API keeps plain
//! JSON floats.
//!
//! Training throughput: `bash benches/conv_vs_torch.sh` runs `hilt bench train --env maze
//! --conv-only` (the policy network: this encoder and a dense softmax over the 4 actions, Adam
//! 5e-4, batch 32, one thread, on the teacher's observations) and `benches/conv_torch.py`
//! (the same network in PyTorch 2.15's CPU wheel: oneDNN convolutions, MKL) back to back,
//! twice. Under a load of ~11 on this 2-core machine: hilt 774 and 751 samples/s (1,955 and
//! 1,980 per CPU-second), PyTorch 604 and 581 (1,512 and 1,481): 1.28–1.34×. At batch 128:
//! 1,500 against 1,308 per CPU-second (1.15×). Two more rounds (load ~12): hilt 1,818 and
//! 1,659 per CPU-second against 1,601 and 1,298 (1.14–1.28×; per second 0.96–1.34×). Before these kernels, hilt's candle ops gave 155
//! samples/s where PyTorch gave 362–433 under the same load. Chunks of 16K or 256K floats
//! instead of 64K measured slower. What is left (`perf record`): ~55% in gemm's microkernel,
//! ~12% in `im2col`/`col2im`, ~4% in the max-pool, ~3% in Adam.

use std::cell::RefCell;
use std::ops::Range;

use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Storage, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use super::grid::{check_channel, marker_cell, CpuGrid, GridConfig, GridEncoder};
use super::kernels::{self, Mat};
use super::lstm::CpuDense;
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
    /// A patch grid in place of the blocks (then `blocks` and `kernel` are not used; `dense`
    /// is still the embedding's width): see [`super::grid`]. Absent by default.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub grid: Option<GridConfig>,
    /// A second encoder read beside this one, its embedding after this one's (the widths
    /// add): e.g. an egocentric window beside the patch grid, for a flat maze policy that
    /// must both plan over the rooms and step through a door. Its weights are under
    /// `beside`; it may not have a `beside` of its own. Absent by default.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub beside: Option<Box<EncoderConfig>>,
}

/// An egocentric window: an encoder with a crop reads a `size × size` crop of the image
/// centred on the cell where channel `channel` is largest in magnitude (e.g. the agent's
/// marker), zeros outside the image, in place of the whole image
/// ([`ConvEncoder::cropped`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Crop {
    /// Side of the window (odd, so that the marked cell is its centre).
    pub size: usize,
    /// The channel whose largest-magnitude cell is the centre (first in row-major order on
    /// ties; the image's centre when the channel is all zero).
    pub channel: usize,
}

/// A convolutional encoder with an optional egocentric window (a model's second encoder,
/// e.g. HVIL's `option_encoder`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncoderConfig {
    pub conv: ConvConfig,
    pub crop: Option<Crop>,
}

impl EncoderConfig {
    /// Checks both; pointers relative to this object.
    pub fn check(&self, shape: Option<ObservationShape>) -> std::result::Result<(), FieldError> {
        self.conv.check().map_err(|e| e.under("/conv"))?;
        match &self.crop {
            Some(c) => c.check(shape).map_err(|e| e.under("/crop")),
            None => Ok(()),
        }
    }

    /// [`ConvConfig::footprint`] on the window.
    pub fn footprint(&self, shape: ObservationShape) -> (u64, u64, u64) {
        self.conv
            .footprint(self.crop.map_or(shape, |c| c.shape(shape)))
    }
}

impl Crop {
    pub const MAX_SIZE: usize = 65;

    /// Checks the window against the images' shape, if known; pointers relative to the crop.
    pub fn check(&self, shape: Option<ObservationShape>) -> std::result::Result<(), FieldError> {
        if self.size.is_multiple_of(2) || self.size > Self::MAX_SIZE {
            return Err(FieldError::new(
                "/size",
                format!("must be odd, between 1 and {}", Self::MAX_SIZE),
            ));
        }
        check_channel("/channel", self.channel, shape)
    }

    /// The shape the stack sees for images of `shape`.
    pub fn shape(&self, shape: ObservationShape) -> ObservationShape {
        [shape[0], self.size, self.size]
    }

    /// Appends the window of one image (`C·H·W` values, channel-first) to `out`.
    pub fn apply(&self, shape: ObservationShape, image: &[f32], out: &mut Vec<f32>) {
        let [c, h, w] = shape;
        let at = marker_cell(shape, image, self.channel);
        let (cy, cx) = ((at / w) as isize, (at % w) as isize);
        let r = (self.size / 2) as isize;
        let start = out.len();
        out.resize(start + c * self.size * self.size, 0.0);
        for ch in 0..c {
            let plane = &image[ch * h * w..(ch + 1) * h * w];
            for dy in 0..self.size as isize {
                let y = cy - r + dy;
                if y < 0 || y >= h as isize {
                    continue;
                }
                for dx in 0..self.size as isize {
                    let x = cx - r + dx;
                    if x < 0 || x >= w as isize {
                        continue;
                    }
                    out[start + (ch * self.size + dy as usize) * self.size + dx as usize] =
                        plane[y as usize * w + x as usize];
                }
            }
        }
    }
}

impl Default for ConvConfig {
    fn default() -> Self {
        ConvConfig {
            blocks: vec![32, 64],
            kernel: 3,
            dense: 256,
            grid: None,
            beside: None,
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
        let own = self.own_footprint(shape);
        match &self.beside {
            None => own,
            Some(b) => {
                let (p, a, w) = b.footprint(shape);
                (own.0 + p, own.1 + a, own.2 + w)
            }
        }
    }

    /// [`ConvConfig::footprint`] without `beside`.
    fn own_footprint(&self, shape: ObservationShape) -> (u64, u64, u64) {
        if let Some(g) = &self.grid {
            return g.footprint(shape, self.dense);
        }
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
        if let Some(g) = &self.grid {
            g.check(None).map_err(|e| e.under("/grid"))?;
        }
        match &self.beside {
            Some(b) if b.conv.beside.is_some() => Err(FieldError::new(
                "/beside/conv/beside",
                "an encoder read beside another has no second one of its own",
            )),
            Some(b) => b.check(None).map_err(|e| e.under("/beside")),
            None => Ok(()),
        }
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
}

/// `dst = src` for the few channels of one tap, in 8-float blocks: `copy_from_slice` calls
/// `memmove`, whose call cost as much as the copy (~5% of a training step).
#[inline(always)]
fn copy(dst: &mut [f32], src: &[f32]) {
    let (d8, d) = dst.as_chunks_mut::<8>();
    let (s8, s) = src.as_chunks::<8>();
    for (d, s) in d8.iter_mut().zip(s8) {
        *d = *s;
    }
    for (d, s) in d.iter_mut().zip(s) {
        *d = *s;
    }
}

/// `dst += src`, in 8-float blocks.
#[inline(always)]
fn add(dst: &mut [f32], src: &[f32]) {
    let (d8, d) = dst.as_chunks_mut::<8>();
    let (s8, s) = src.as_chunks::<8>();
    for (d, s) in d8.iter_mut().zip(s8) {
        for (d, s) in d.iter_mut().zip(s) {
            *d += s;
        }
    }
    for (d, s) in d.iter_mut().zip(s) {
        *d += s;
    }
}

/// Images `images` of `x` → their patches in `out` (one row per output pixel, columns ordered
/// `(ky, kx, c)`, zero where the kernel overhangs the padding).
fn im2col_into(x: &[f32], g: &ConvGeom, images: Range<usize>, out: &mut [f32]) {
    let (cols, c) = (g.cols(), g.c);
    let mut rows = out.chunks_exact_mut(cols);
    for b in images {
        for oy in 0..g.ho {
            for ox in 0..g.wo {
                let row = rows.next().expect("im2col: output too small");
                for ky in 0..g.k {
                    let iy = (oy + ky).wrapping_sub(g.ph);
                    for kx in 0..g.k {
                        let ix = (ox + kx).wrapping_sub(g.pw);
                        let dst = &mut row[(ky * g.k + kx) * c..][..c];
                        if iy >= g.h || ix >= g.w {
                            dst.fill(0.0);
                        } else if g.chw {
                            for (ch, d) in dst.iter_mut().enumerate() {
                                *d = x[g.at(b, iy, ix, ch)];
                            }
                        } else {
                            let i = g.at(b, iy, ix, 0);
                            copy(dst, &x[i..i + c]);
                        }
                    }
                }
            }
        }
    }
}

/// The adjoint of [`im2col_into`]: adds the patch gradients `dcols` of `images` onto `dx`.
fn col2im_add(dcols: &[f32], g: &ConvGeom, images: Range<usize>, dx: &mut [f32]) {
    let (cols, c) = (g.cols(), g.c);
    let mut rows = dcols.chunks_exact(cols);
    for b in images {
        for oy in 0..g.ho {
            for ox in 0..g.wo {
                let row = rows.next().expect("col2im: patches too few");
                for ky in 0..g.k {
                    let iy = (oy + ky).wrapping_sub(g.ph);
                    if iy >= g.h {
                        continue;
                    }
                    for kx in 0..g.k {
                        let ix = (ox + kx).wrapping_sub(g.pw);
                        if ix >= g.w {
                            continue;
                        }
                        let src = &row[(ky * g.k + kx) * c..][..c];
                        if g.chw {
                            for (ch, v) in src.iter().enumerate() {
                                dx[g.at(b, iy, ix, ch)] += v;
                            }
                        } else {
                            let i = g.at(b, iy, ix, 0);
                            add(&mut dx[i..i + c], src);
                        }
                    }
                }
            }
        }
    }
}

/// Patches per chunk of images: the chunk's `im2col` buffer stays within ~256 KiB (the L2
/// cache), whatever the batch.
const CHUNK_FLOATS: usize = 64 * 1024;

impl ConvGeom {
    /// Images per chunk.
    fn chunk(&self) -> usize {
        (CHUNK_FLOATS / (self.ho * self.wo * self.cols()).max(1)).max(1)
    }
}

/// Per-thread buffers reused from batch to batch (the patches of a chunk, their gradient, the
/// gradient before the ReLU): reallocating and zeroing them per call cost as much as the
/// matmuls.
#[derive(Default)]
struct Scratch {
    cols: Vec<f32>,
    dcols: Vec<f32>,
    dz: Vec<f32>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::default();
}

fn sized(v: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if v.len() < len {
        v.resize(len, 0.0);
    }
    &mut v[..len]
}

/// `relu(im2col(x)·w + b)` for the `n` images of `x` (`w`: `k·k·c × out`): `(n·ho·wo) × out`,
/// channel-last. Chunk by chunk, so that the patches are read back from the cache.
fn conv_relu(x: &[f32], g: &ConvGeom, w: &[f32], bias: &[f32], n: usize) -> Vec<f32> {
    let (k, o, per) = (g.cols(), bias.len(), g.ho * g.wo);
    let mut y = Vec::with_capacity(n * per * o);
    for _ in 0..n * per {
        y.extend_from_slice(bias);
    }
    SCRATCH.with_borrow_mut(|s| {
        for b0 in (0..n).step_by(g.chunk()) {
            let b1 = (b0 + g.chunk()).min(n);
            let rows = (b1 - b0) * per;
            let cols = sized(&mut s.cols, rows * k);
            im2col_into(x, g, b0..b1, cols);
            let yc = &mut y[b0 * per * o..b1 * per * o];
            kernels::gemm(rows, o, k, yc, true, Mat::rows(cols, k), Mat::rows(w, o));
            yc.iter_mut().for_each(|v| *v = v.max(0.0));
        }
    });
    y
}

/// Gradients of [`conv_relu`] given its output `y` and the loss gradient `dy` there: for the
/// input (when `need_dx`), the weights and the bias.
struct ConvGrads {
    dx: Option<Vec<f32>>,
    dw: Vec<f32>,
    db: Vec<f32>,
}

#[allow(clippy::too_many_arguments)]
fn conv_relu_backward(
    x: &[f32],
    g: &ConvGeom,
    w: &[f32],
    o: usize,
    y: &[f32],
    dy: &[f32],
    n: usize,
    need_dx: bool,
) -> ConvGrads {
    let (k, per) = (g.cols(), g.ho * g.wo);
    let mut dw = vec![0.0f32; k * o];
    let mut db = vec![0.0f32; o];
    let mut dx = need_dx.then(|| vec![0.0f32; x.len()]);
    SCRATCH.with_borrow_mut(|s| {
        for b0 in (0..n).step_by(g.chunk()) {
            let b1 = (b0 + g.chunk()).min(n);
            let rows = (b1 - b0) * per;
            let range = b0 * per * o..b1 * per * o;
            // Through the ReLU: the gradient where the output is positive.
            let dz = sized(&mut s.dz, rows * o);
            for ((d, &yv), &gv) in dz.iter_mut().zip(&y[range.clone()]).zip(&dy[range]) {
                *d = if yv > 0.0 { gv } else { 0.0 };
            }
            for row in dz.chunks_exact(o) {
                for (b, v) in db.iter_mut().zip(row) {
                    *b += v;
                }
            }
            let cols = sized(&mut s.cols, rows * k);
            im2col_into(x, g, b0..b1, cols);
            // dW += patchesᵀ · dZ
            kernels::gemm(
                k,
                o,
                rows,
                &mut dw,
                true,
                Mat::transposed(cols, k),
                Mat::rows(dz, o),
            );
            if let Some(dx) = &mut dx {
                // dPatches = dZ · Wᵀ, summed back onto the input.
                let dcols = sized(&mut s.dcols, rows * k);
                kernels::gemm(
                    rows,
                    k,
                    o,
                    dcols,
                    false,
                    Mat::rows(dz, o),
                    Mat::transposed(w, o),
                );
                col2im_add(dcols, g, b0..b1, dx);
            }
        }
    });
    ConvGrads { dx, dw, db }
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

/// Calls `f` on the values of a contiguous f32 CPU tensor, without copying them.
fn with_values<R>(t: &Tensor, what: &str, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(s) = &*storage else {
        candle_core::bail!("conv: {what} must be on the CPU")
    };
    f(contiguous(s, layout, what)?)
}

/// A convolution and its ReLU as one candle op on (input, weights, bias), so that the forward
/// pass writes each output once and the backward pass is two matmuls per chunk of images.
struct ConvRelu(ConvGeom);

impl CustomOp3 for ConvRelu {
    fn name(&self) -> &'static str {
        "conv-relu"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = &self.0;
        let x = contiguous(s1, l1, "input")?;
        let w = contiguous(s2, l2, "weights")?;
        let b = contiguous(s3, l3, "bias")?;
        let n = x.len() / g.in_len();
        if n * g.in_len() != x.len() || w.len() != g.cols() * b.len() {
            candle_core::bail!(
                "conv: input of {} values, weights of {}, bias of {} for {g:?}",
                x.len(),
                w.len(),
                b.len()
            );
        }
        let y = conv_relu(x, g, w, b, n);
        Ok((CpuStorage::F32(y), Shape::from((n * g.ho * g.wo, b.len()))))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = &self.0;
        let (n, o) = (x.elem_count() / g.in_len(), b.elem_count());
        let grad = grad.contiguous()?;
        // The observations of the first layer need no gradient: skip its col2im.
        let need_dx = x.track_op();
        let r = with_values(x, "input", |xv| {
            with_values(w, "weights", |wv| {
                with_values(res, "output", |yv| {
                    with_values(&grad, "gradient", |dy| {
                        Ok(conv_relu_backward(xv, g, wv, o, yv, dy, n, need_dx))
                    })
                })
            })
        })?;
        let dev = x.device();
        Ok((
            r.dx.map(|d| Tensor::from_vec(d, x.shape(), dev))
                .transpose()?,
            Some(Tensor::from_vec(r.dw, w.shape(), dev)?),
            Some(Tensor::from_vec(r.db, b.shape(), dev)?),
        ))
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
        let grad = grad.contiguous()?;
        let dx = with_values(arg, "input", |x| {
            with_values(&grad, "gradient", |d| {
                let n = x.len() / (g.h * g.w * g.c);
                let mut dx = vec![0.0f32; x.len()];
                g.argmax(x, n, |o, i| dx[i] += d[o]);
                Ok(dx)
            })
        })?;
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// A layer's weights (`in × out`) and bias, PyTorch's default initialisation
/// (`U(±1/√fan_in)`), drawn as [`Dense`](super::lstm::Dense) draws them.
#[derive(Debug, Clone)]
struct Weights {
    w: Tensor,
    b: Tensor,
}

impl Weights {
    fn new(input: usize, output: usize, vb: VarBuilder) -> Result<Self> {
        let k = 1.0 / (input.max(1) as f64).sqrt();
        let init = Init::Uniform { lo: -k, up: k };
        Ok(Weights {
            w: vb.get_with_hints((input, output), "w", init)?,
            b: vb.get_with_hints(output, "b", init)?,
        })
    }
    fn to_cpu(&self) -> Result<CpuDense> {
        Ok(CpuDense {
            w: self.w.flatten_all()?.to_vec1()?,
            b: self.b.to_vec1()?,
        })
    }
}

/// One layer of the stack; the dense layer is a 1×1 convolution of a one-pixel image.
#[derive(Debug, Clone)]
enum Layer {
    Conv(ConvGeom, Weights),
    Pool(PoolGeom),
}

/// The convolutional encoder: `n × (C·H·W)` observations (the schema's row-major
/// `[c][h][w]`) → `n × dense` embeddings.
#[derive(Debug, Clone)]
pub struct ConvEncoder {
    layers: Vec<Layer>,
    out: usize,
    in_len: usize,
    /// The egocentric window and the images' own shape.
    crop: Option<(Crop, ObservationShape)>,
    /// The patch grid, in place of `layers` (boxed: most encoders have none).
    grid: Option<Box<GridEncoder>>,
    /// [`ConvConfig::beside`]'s encoder.
    beside: Option<Box<ConvEncoder>>,
}

impl ConvEncoder {
    /// The stack for images of `shape`, weights `conv{i}.w`/`.b` and `dense.w`/`.b` under `vb`
    /// (PyTorch's default initialisation, `U(±1/√fan_in)`).
    pub fn new(cfg: &ConvConfig, shape: ObservationShape, vb: VarBuilder) -> Result<Self> {
        Self::cropped(cfg, None, shape, vb)
    }

    /// The stack over `crop`'s window of images of `shape` (the whole image: `None`).
    pub fn cropped(
        cfg: &ConvConfig,
        crop: Option<Crop>,
        shape: ObservationShape,
        vb: VarBuilder,
    ) -> Result<Self> {
        let mut own = Self::own(cfg, crop, shape, vb.clone())?;
        if let Some(b) = &cfg.beside {
            own.beside = Some(Box::new(Self::cropped(
                &b.conv,
                b.crop,
                shape,
                vb.pp("beside"),
            )?));
        }
        Ok(own)
    }

    /// The encoder of `cfg` without its `beside`.
    fn own(
        cfg: &ConvConfig,
        crop: Option<Crop>,
        shape: ObservationShape,
        vb: VarBuilder,
    ) -> Result<Self> {
        kernels::keep_freed_memory();
        let [c0, h0, w0] = shape;
        let [_, ch, cw] = crop.map_or(shape, |c| c.shape(shape));
        let crop = crop.map(|c| (c, shape));
        if let Some(g) = cfg.grid {
            return Ok(ConvEncoder {
                layers: Vec::new(),
                out: cfg.dense,
                in_len: c0 * h0 * w0,
                crop,
                grid: Some(Box::new(GridEncoder::new(
                    g,
                    cfg.dense,
                    [c0, ch, cw],
                    vb.pp("grid"),
                )?)),
                beside: None,
            });
        }
        let (mut h, mut w, mut c) = (ch, cw, c0);
        let mut layers = Vec::new();
        let mut conv = 0;
        for &out in &cfg.blocks {
            for same in [true, false] {
                let g = ConvGeom::new(h, w, c, cfg.kernel, same, conv == 0);
                let d = Weights::new(g.cols(), out, vb.pp(format!("conv{conv}")))?;
                layers.push(Layer::Conv(g, d));
                (h, w, c) = (g.ho, g.wo, out);
                conv += 1;
            }
            let p = PoolGeom::new(h, w, c);
            layers.push(Layer::Pool(p));
            (h, w) = (p.ho, p.wo);
        }
        let flat = h * w * c;
        // Channel-last `(y, x, c)` values are the dense layer's input as they are.
        let g = ConvGeom::new(1, 1, flat, 1, true, false);
        layers.push(Layer::Conv(
            g,
            Weights::new(flat, cfg.dense, vb.pp("dense"))?,
        ));
        Ok(ConvEncoder {
            layers,
            out: cfg.dense,
            in_len: c0 * h0 * w0,
            crop,
            grid: None,
            beside: None,
        })
    }

    /// Width of an embedding: `dense`, plus the `beside` encoder's.
    pub fn out_dim(&self) -> usize {
        self.out + self.beside.as_ref().map_or(0, |b| b.out_dim())
    }

    /// `x`: `n × (C·H·W)` → `n × out_dim()`: this encoder's `dense` values, then the `beside`
    /// encoder's.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let own = self.own_forward(x)?;
        match &self.beside {
            None => Ok(own),
            Some(b) => Tensor::cat(&[own, b.forward(x)?], 1),
        }
    }

    /// `x`: `n × (C·H·W)` → `n × dense`, without `beside`.
    fn own_forward(&self, x: &Tensor) -> Result<Tensor> {
        let n = x.dim(0)?;
        if x.dim(1)? != self.in_len {
            candle_core::bail!(
                "conv: observations of {} values, expected {}",
                x.dim(1)?,
                self.in_len
            );
        }
        // Images as channel-first values; the first im2col reads that layout.
        let mut h = match &self.crop {
            None => x.contiguous()?,
            Some((crop, shape)) => {
                let values = x.flatten_all()?.to_vec1::<f32>()?;
                let mut out = Vec::with_capacity(n * shape[0] * crop.size * crop.size);
                for image in values.chunks_exact(self.in_len) {
                    crop.apply(*shape, image, &mut out);
                }
                let len = out.len() / n.max(1);
                Tensor::from_vec(out, (n, len), x.device())?
            }
        };
        if let Some(g) = &self.grid {
            return g.forward(&h);
        }
        for layer in &self.layers {
            h = match layer {
                Layer::Conv(g, d) => h.apply_op3(&d.w, &d.b, ConvRelu(*g))?,
                Layer::Pool(p) => h.apply_op1(MaxPool(*p))?,
            };
        }
        h.reshape((n, self.out))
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
            crop: self.crop,
            grid: self
                .grid
                .as_ref()
                .map(|g| g.to_cpu().map(Box::new))
                .transpose()?,
            beside: self
                .beside
                .as_ref()
                .map(|b| b.to_cpu().map(Box::new))
                .transpose()?,
        })
    }
}

#[derive(Debug, Clone)]
enum CpuLayer {
    Conv(ConvGeom, CpuDense),
    Pool(PoolGeom),
}

/// The encoder's weights as plain vectors: one observation at a time, for serving, through
/// the training forward's own kernels.
#[derive(Debug, Clone)]
pub struct CpuConv {
    layers: Vec<CpuLayer>,
    crop: Option<(Crop, ObservationShape)>,
    grid: Option<Box<CpuGrid>>,
    beside: Option<Box<CpuConv>>,
}

impl CpuConv {
    /// One observation (`C·H·W` values) → its embedding (the `beside` encoder's after it).
    pub fn embed(&self, obs: &[f32]) -> Vec<f32> {
        let mut own = self.own_embed(obs);
        if let Some(b) = &self.beside {
            own.extend(b.embed(obs));
        }
        own
    }

    /// [`CpuConv::embed`] without `beside`.
    fn own_embed(&self, obs: &[f32]) -> Vec<f32> {
        let mut h = match &self.crop {
            None => obs.to_vec(),
            Some((crop, shape)) => {
                let mut out = Vec::new();
                crop.apply(*shape, obs, &mut out);
                out
            }
        };
        if let Some(g) = &self.grid {
            return g.embed(&h);
        }
        for layer in &self.layers {
            h = match layer {
                CpuLayer::Conv(g, d) => conv_relu(&h, g, &d.w, &d.b, 1),
                CpuLayer::Pool(p) => {
                    let mut y = vec![0.0f32; p.ho * p.wo * p.c];
                    p.argmax(&h, 1, |o, i| y[o] = h[i]);
                    y
                }
            };
        }
        h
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

    /// A small stack of 3×3 convolutions: `blocks` channels, `dense` outputs.
    fn small(blocks: Vec<usize>, dense: usize) -> ConvConfig {
        ConvConfig {
            blocks,
            kernel: 3,
            dense,
            ..ConvConfig::default()
        }
    }

    /// The largest difference between two embeddings, value by value.
    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    fn images(n: usize, len: usize, seed: u64) -> Tensor {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let v: Vec<f32> = (0..n * len).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(v, (n, len), &Device::Cpu).unwrap()
    }

    #[test]
    fn the_authors_stack_maps_a_17_by_17_image_to_256_values_through_a_2_by_2_grid() {
        let (_, vb) = Params::seeded(1);
        let e = ConvEncoder::new(&ConvConfig::default(), [3, 17, 17], vb).unwrap();
        let Some(Layer::Conv(dense, _)) = e.layers.last() else {
            panic!("the stack ends in the dense layer")
        };
        assert_eq!(dense.c, 2 * 2 * 64);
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
            let mut cols = vec![0.0; g.ho * g.wo * g.cols()];
            im2col_into(&x, &g, 0..1, &mut cols);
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
            let diff = max_diff(&got, want);
            assert!(diff < 1e-5, "{diff}");
        }
    }

    #[test]
    fn the_encoder_gradient_matches_finite_differences() {
        let (params, vb) = Params::seeded(7);
        let cfg = small(vec![3], 4);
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
    fn a_crop_is_centred_on_the_marked_cell_with_zeros_outside_the_image() {
        let crop = Crop {
            size: 3,
            channel: 0,
        };
        // Two channels of 4 × 5; the marker in the top-right corner, (y, x) = (0, 4).
        let shape = [2, 4, 5];
        let mut img = vec![0.0; 40];
        img[4] = 0.4;
        for i in 0..20 {
            img[20 + i] = i as f32 + 1.0;
        }
        let mut out = Vec::new();
        crop.apply(shape, &img, &mut out);
        assert_eq!(crop.shape(shape), [2, 3, 3]);
        assert_eq!(out.len(), 18);
        assert_eq!(out[4], 0.4);
        assert_eq!(&out[9..], &[0.0, 0.0, 0.0, 4.0, 5.0, 0.0, 9.0, 10.0, 0.0]);
        // No marker: the image's centre.
        let mut out = Vec::new();
        crop.apply(shape, &[0.0; 40], &mut out);
        assert!(out.iter().all(|&v| v == 0.0));
        assert_eq!(crop.check(Some(shape)), Ok(()));
        let second = Crop { channel: 1, ..crop };
        assert_eq!(
            second.check(Some([1, 4, 5])).unwrap_err().pointer,
            "/channel"
        );
        let even = Crop { size: 4, ..crop };
        assert_eq!(even.check(None).unwrap_err().pointer, "/size");
    }

    #[test]
    fn a_cropped_encoder_sees_only_the_window_and_serves_as_it_trains() {
        let (_, vb) = Params::seeded(4);
        let crop = Crop {
            size: 5,
            channel: 0,
        };
        let cfg = small(vec![4], 6);
        let shape = [2, 9, 9];
        let e = ConvEncoder::cropped(&cfg, Some(crop), shape, vb).unwrap();
        // The same 5 × 5 neighbourhood around the marker at two places of two images whose
        // values elsewhere differ: the same embedding.
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let mut a: Vec<f32> = (0..162).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut b: Vec<f32> = (0..162).map(|_| rng.random_range(-1.0..1.0)).collect();
        a[..81].iter_mut().for_each(|v| *v = 0.0);
        b[..81].iter_mut().for_each(|v| *v = 0.0);
        let (ca, cb) = ((3, 3), (5, 6));
        a[ca.0 * 9 + ca.1] = 1.0;
        b[cb.0 * 9 + cb.1] = 1.0;
        for dy in 0..5 {
            for dx in 0..5 {
                let from = 81 + (ca.0 + dy - 2) * 9 + ca.1 + dx - 2;
                b[81 + (cb.0 + dy - 2) * 9 + cb.1 + dx - 2] = a[from];
            }
        }
        let x = Tensor::from_vec([a.clone(), b.clone()].concat(), (2, 162), &Device::Cpu).unwrap();
        let y: Vec<Vec<f32>> = e.forward(&x).unwrap().to_vec2().unwrap();
        assert_eq!(y[0], y[1]);
        let cpu = e.to_cpu().unwrap();
        for (img, row) in [&a, &b].into_iter().zip(&y) {
            let served = cpu.embed(img);
            let diff = max_diff(&served, row);
            assert!(diff < 1e-5, "{diff}");
        }
        // Without the crop the two differ.
        let (_, vb) = Params::seeded(4);
        let whole = ConvEncoder::new(&cfg, shape, vb).unwrap();
        let y: Vec<Vec<f32>> = whole.forward(&x).unwrap().to_vec2().unwrap();
        assert_ne!(y[0], y[1]);
    }

    #[test]
    fn an_encoder_beside_another_appends_its_embedding_and_serves_as_it_trains() {
        let window = EncoderConfig {
            conv: small(vec![], 5),
            crop: Some(Crop {
                size: 3,
                channel: 0,
            }),
        };
        let alone = small(vec![2], 4);
        let both = ConvConfig {
            beside: Some(Box::new(window.clone())),
            ..alone.clone()
        };
        let shape = [2, 6, 5];
        let e = ConvEncoder::new(&both, shape, Params::seeded(3).1).unwrap();
        assert_eq!(e.out_dim(), 9);
        let x = images(3, 60, 4);
        let y = e.forward(&x).unwrap().to_vec2::<f32>().unwrap();
        // The first four values are the encoder's own (its weights are drawn first), the
        // last five the window's.
        let own = ConvEncoder::new(&alone, shape, Params::seeded(3).1).unwrap();
        let own = own.forward(&x).unwrap().to_vec2::<f32>().unwrap();
        let cpu = e.to_cpu().unwrap();
        for ((row, own), image) in y.iter().zip(&own).zip(x.to_vec2::<f32>().unwrap()) {
            assert_eq!(&row[..4], &own[..]);
            let served = cpu.embed(&image);
            assert_eq!(served.len(), 9);
            let diff = max_diff(&served, row);
            assert!(diff < 1e-5, "{diff}");
        }
        // The memory estimate adds the window's parameters and width.
        let (p, _, w) = both.footprint(shape);
        let (pa, _, wa) = alone.footprint(shape);
        let (pw, _, ww) = window.footprint(shape);
        assert_eq!((p, w), (pa + pw, wa + ww));
        // A window of the window is refused, naming it.
        let mut nested = window.clone();
        nested.conv.beside = Some(Box::new(window));
        let bad = ConvConfig {
            beside: Some(Box::new(nested)),
            ..alone
        };
        assert_eq!(bad.check().unwrap_err().pointer, "/beside/conv/beside");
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
