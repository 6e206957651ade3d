//! A fused LSTM layer: the whole recurrence of many variable-length sequences in one candle
//! op with a hand-written backward pass. Candle's composed LSTM costs ~12 tiny ops per step
//! and direction; this costs one op per layer and direction, whatever the sequence length.
//!
//! Sequences are packed row after row (no padding): sequence `s` owns rows
//! `start_s .. start_s + len_s` of every `(rows, ·)` tensor.

use candle_core::{CpuStorage, CustomOp2, Layout, Module, Result, Shape, Tensor};
use candle_nn::{Init, VarBuilder};

use super::kernels::{self, Seq};

/// The recurrence as a candle op: `(gx: rows × 4H, w_hh: H × 4H) → rows × 6H`
/// (`h, c, i, f, g, o` per row). Only the `h` columns carry gradient.
struct Recurrence {
    seqs: Vec<Seq>,
    hidden: usize,
    reverse: bool,
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("lstm: {what} must be f32")
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("lstm: {what} must be contiguous")
    };
    Ok(&v[a..b])
}

impl CustomOp2 for Recurrence {
    fn name(&self) -> &'static str {
        "fused-lstm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let hd = self.hidden;
        let gx = contiguous_f32(s1, l1, "gx")?;
        let w = contiguous_f32(s2, l2, "w_hh")?;
        let (rows, width) = l1.shape().dims2()?;
        if width != 4 * hd || l2.shape().dims2()? != (hd, 4 * hd) {
            candle_core::bail!(
                "lstm: shapes {:?} {:?} for hidden {hd}",
                l1.shape(),
                l2.shape()
            );
        }
        let mut out = vec![0.0f32; rows * 6 * hd];
        kernels::lstm_forward(gx, w, hd, &self.seqs, self.reverse, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((rows, 6 * hd))))
    }

    fn bwd(
        &self,
        gx: &Tensor,
        w: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let hd = self.hidden;
        let rows = gx.dim(0)?;
        let w_v = w.flatten_all()?.to_vec1::<f32>()?;
        let out = res.flatten_all()?.to_vec1::<f32>()?;
        let dh = grad_res.narrow(1, 0, hd)?.flatten_all()?.to_vec1::<f32>()?;
        let mut dgx = vec![0.0f32; rows * 4 * hd];
        let mut dw = vec![0.0f32; hd * 4 * hd];
        kernels::lstm_backward(
            &w_v,
            hd,
            &self.seqs,
            self.reverse,
            &out,
            &dh,
            &mut dgx,
            &mut dw,
        );
        let dev = gx.device();
        Ok((
            Some(Tensor::from_vec(dgx, (rows, 4 * hd), dev)?),
            Some(Tensor::from_vec(dw, (hd, 4 * hd), dev)?),
        ))
    }
}

/// Runs the recurrence: `gx` is `rows × 4H` input projections, returns `h` (`rows × H`).
pub fn recurrence(gx: &Tensor, w_hh: &Tensor, seqs: &[Seq], reverse: bool) -> Result<Tensor> {
    let hidden = w_hh.dim(0)?;
    let out = gx.contiguous()?.apply_op2(
        &w_hh.contiguous()?,
        Recurrence {
            seqs: seqs.to_vec(),
            hidden,
            reverse,
        },
    )?;
    out.narrow(1, 0, hidden)
}

/// `x·w + b` for `x`: `rows × in`, `w`: `in × out`, `b`: `out`. The bias goes in as a rank-1
/// matmul (`1·bᵀ`) rather than a broadcast add: its gradient is then a matmul too, where
/// candle's backward of a broadcast add is a slow strided column sum.
pub fn affine(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let rows = x.dim(0)?;
    let ones = Tensor::ones((rows, 1), x.dtype(), x.device())?;
    x.matmul(w)? + ones.matmul(&b.unsqueeze(0)?)?
}

/// One LSTM layer over packed sequences, PyTorch's initialisation (`U(±1/√H)`).
#[derive(Debug, Clone)]
pub struct LstmLayer {
    /// `in × 4H` (so that `x·w_ih` is one matmul over all rows).
    w_ih: Tensor,
    /// `4H`.
    b: Tensor,
    /// `H × 4H`.
    w_hh: Tensor,
    hidden: usize,
}

impl LstmLayer {
    pub fn new(input: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        let k = 1.0 / (hidden as f64).sqrt();
        let init = Init::Uniform { lo: -k, up: k };
        Ok(LstmLayer {
            w_ih: vb.get_with_hints((input, 4 * hidden), "w_ih", init)?,
            b: vb.get_with_hints(4 * hidden, "b", init)?,
            w_hh: vb.get_with_hints((hidden, 4 * hidden), "w_hh", init)?,
            hidden,
        })
    }

    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// `x`: `rows × in` packed sequences → `h`: `rows × H`.
    pub fn forward(&self, x: &Tensor, seqs: &[Seq], reverse: bool) -> Result<Tensor> {
        let gx = affine(x, &self.w_ih, &self.b)?;
        recurrence(&gx, &self.w_hh, seqs, reverse)
    }

    /// Plain-Rust weights for step-by-step inference.
    pub fn to_cpu(&self) -> Result<CpuLstm> {
        Ok(CpuLstm {
            w_ih: self.w_ih.flatten_all()?.to_vec1()?,
            b: self.b.to_vec1()?,
            w_hh: self.w_hh.flatten_all()?.to_vec1()?,
            input: self.w_ih.dim(0)?,
            hidden: self.hidden,
        })
    }
}

/// An LSTM layer's weights as plain vectors, for inference one step at a time.
#[derive(Debug, Clone)]
pub struct CpuLstm {
    w_ih: Vec<f32>,
    b: Vec<f32>,
    w_hh: Vec<f32>,
    pub input: usize,
    pub hidden: usize,
}

impl CpuLstm {
    /// Advances `(h, c)` by one input `x`.
    pub fn step(&self, x: &[f32], h: &mut [f32], c: &mut [f32]) {
        let mut gates = vec![0.0f32; 4 * self.hidden];
        kernels::affine(x, &self.w_ih, &self.b, &mut gates);
        kernels::lstm_step(&mut gates, &self.w_hh, h, c);
    }

    /// Runs a whole packed batch of sequences (no gradient): `x` is `rows × in`, returns
    /// `rows × H`.
    pub fn run(&self, x: &[f32], seqs: &[Seq], reverse: bool) -> Vec<f32> {
        let (hd, g4) = (self.hidden, 4 * self.hidden);
        let rows = x.len() / self.input;
        let mut gx = vec![0.0f32; rows * g4];
        for r in 0..rows {
            kernels::affine(
                &x[r * self.input..(r + 1) * self.input],
                &self.w_ih,
                &self.b,
                &mut gx[r * g4..(r + 1) * g4],
            );
        }
        let mut out = vec![0.0f32; rows * 6 * hd];
        kernels::lstm_forward(&gx, &self.w_hh, hd, seqs, reverse, &mut out);
        (0..rows)
            .flat_map(|r| out[r * 6 * hd..r * 6 * hd + hd].iter().copied())
            .collect()
    }
}

/// A linear layer with PyTorch's default initialisation, weights stored `in × out`.
#[derive(Debug, Clone)]
pub struct Dense {
    w: Tensor,
    b: Tensor,
}

impl Dense {
    pub fn new(input: usize, output: usize, vb: VarBuilder) -> Result<Self> {
        let k = 1.0 / (input.max(1) as f64).sqrt();
        let init = Init::Uniform { lo: -k, up: k };
        Ok(Dense {
            w: vb.get_with_hints((input, output), "w", init)?,
            b: vb.get_with_hints(output, "b", init)?,
        })
    }

    /// The width of the rows the layer takes.
    #[cfg(test)]
    pub fn input_dim(&self) -> usize {
        self.w.dims()[0]
    }

    pub fn to_cpu(&self) -> Result<CpuDense> {
        Ok(CpuDense {
            w: self.w.flatten_all()?.to_vec1()?,
            b: self.b.to_vec1()?,
        })
    }
}

impl Module for Dense {
    /// `x`: `rows × in` → `rows × out`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        affine(x, &self.w, &self.b)
    }
}

/// A dense layer's weights as plain vectors.
#[derive(Debug, Clone)]
pub struct CpuDense {
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

impl CpuDense {
    pub fn out_dim(&self) -> usize {
        self.b.len()
    }
    pub fn apply(&self, x: &[f32], y: &mut [f32]) {
        kernels::affine(x, &self.w, &self.b, y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use rand::{Rng, SeedableRng};

    fn rand_tensor(rng: &mut impl Rng, shape: (usize, usize), scale: f32) -> Var {
        let data: Vec<f32> = (0..shape.0 * shape.1)
            .map(|_| rng.random_range(-scale..scale))
            .collect();
        Var::from_tensor(&Tensor::from_vec(data, shape, &Device::Cpu).unwrap()).unwrap()
    }

    /// The same recurrence composed from candle ops (slow, obviously right).
    fn reference(gx: &Tensor, w: &Tensor, seqs: &[Seq], reverse: bool) -> Tensor {
        let hd = w.dim(0).unwrap();
        let mut rows: Vec<(usize, Tensor)> = Vec::new();
        for s in seqs {
            let mut h = Tensor::zeros((1, hd), DType::F32, &Device::Cpu).unwrap();
            let mut c = h.clone();
            for k in 0..s.len {
                let r = if reverse {
                    s.start + s.len - 1 - k
                } else {
                    s.start + k
                };
                let g = (gx.narrow(0, r, 1).unwrap() + h.matmul(w).unwrap()).unwrap();
                let i = candle_nn::ops::sigmoid(&g.narrow(1, 0, hd).unwrap()).unwrap();
                let f = candle_nn::ops::sigmoid(&g.narrow(1, hd, hd).unwrap()).unwrap();
                let gg = g.narrow(1, 2 * hd, hd).unwrap().tanh().unwrap();
                let o = candle_nn::ops::sigmoid(&g.narrow(1, 3 * hd, hd).unwrap()).unwrap();
                c = ((f * &c).unwrap() + (i * gg).unwrap()).unwrap();
                h = (o * c.tanh().unwrap()).unwrap();
                rows.push((r, h.clone()));
            }
        }
        rows.sort_by_key(|(r, _)| *r);
        Tensor::cat(&rows.into_iter().map(|(_, t)| t).collect::<Vec<_>>(), 0).unwrap()
    }

    #[test]
    fn the_fused_lstm_matches_composed_candle_ops_forward_and_backward() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let hd = 5;
        let seqs = [Seq { start: 0, len: 4 }, Seq { start: 4, len: 7 }];
        let gx = rand_tensor(&mut rng, (11, 4 * hd), 1.0);
        let w = rand_tensor(&mut rng, (hd, 4 * hd), 0.7);
        let weights = rand_tensor(&mut rng, (11, hd), 1.0);
        for reverse in [false, true] {
            let fused = recurrence(gx.as_tensor(), w.as_tensor(), &seqs, reverse).unwrap();
            let slow = reference(gx.as_tensor(), w.as_tensor(), &seqs, reverse);
            let diff = (&fused - &slow).unwrap().abs().unwrap().max_all().unwrap();
            assert!(diff.to_scalar::<f32>().unwrap() < 1e-5);
            let loss_f = (fused * weights.as_tensor()).unwrap().sum_all().unwrap();
            let loss_s = (slow * weights.as_tensor()).unwrap().sum_all().unwrap();
            let gf = loss_f.backward().unwrap();
            let gs = loss_s.backward().unwrap();
            for v in [&gx, &w] {
                let a = gf.get(v.as_tensor()).unwrap();
                let b = gs.get(v.as_tensor()).unwrap();
                let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
                assert!(d.to_scalar::<f32>().unwrap() < 1e-5, "gradient mismatch");
            }
        }
    }

    #[test]
    fn step_by_step_inference_matches_the_sequence_op() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(2);
        let (hd, input) = (4, 3);
        let x = rand_tensor(&mut rng, (6, input), 1.0);
        let w_ih = rand_tensor(&mut rng, (input, 4 * hd), 0.5);
        let b = rand_tensor(&mut rng, (1, 4 * hd), 0.5);
        let w_hh = rand_tensor(&mut rng, (hd, 4 * hd), 0.5);
        let layer = LstmLayer {
            w_ih: w_ih.as_tensor().clone(),
            b: b.as_tensor().flatten_all().unwrap(),
            w_hh: w_hh.as_tensor().clone(),
            hidden: hd,
        };
        let seqs = [Seq { start: 0, len: 6 }];
        let full = layer
            .forward(x.as_tensor(), &seqs, false)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let cpu = layer.to_cpu().unwrap();
        let (mut h, mut c) = (vec![0.0; hd], vec![0.0; hd]);
        let xs = x.as_tensor().to_vec2::<f32>().unwrap();
        for t in 0..6 {
            cpu.step(&xs[t], &mut h, &mut c);
            for u in 0..hd {
                assert!((h[u] - full[t][u]).abs() < 1e-5);
            }
        }
        let batch = cpu.run(&xs.concat(), &seqs, false);
        assert!((batch[5 * hd] - full[5][0]).abs() < 1e-5);
    }
}
