//! Small dense kernels in plain Rust for the hot loops candle would run op by op: the LSTM
//! recurrence (forward and backward over a whole sequence) and the tiny MLPs evaluated once per
//! decision while sampling and serving.
//!
//! Each kernel body is written once, `#[inline(always)]`, and compiled twice: for the baseline
//! target and with AVX2+FMA, picked at run time. The transcendental functions are polynomial
//! approximations written in plain arithmetic so that the loops vectorise (libm's `expf` does not).
//!
//! [`gemm`] is a safe, single-threaded entry to the `gemm` crate's matrix product for the
//! convolution layers (`conv.rs`), which call it on raw buffers inside their candle ops.

use std::sync::OnceLock;

fn has_avx2() -> bool {
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    })
}

/// Sets flush-to-zero and denormals-are-zero on this thread until the returned guard drops,
/// which restores the thread's previous mode: saturated gates of trained models otherwise
/// produce denormal floats that make every later multiply ~100× slower.
#[must_use = "the mode is restored when the guard drops"]
pub fn flush_denormals() -> DenormalsGuard {
    #[cfg(target_arch = "x86_64")]
    unsafe {
        let mut csr: u32 = 0;
        std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack));
        let flushed = csr | 0x8040;
        std::arch::asm!("ldmxcsr [{}]", in(reg) &flushed, options(nostack));
        DenormalsGuard {
            previous: csr,
            _thread: std::marker::PhantomData,
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    DenormalsGuard {
        _thread: std::marker::PhantomData,
    }
}

/// Restores the floating-point mode [`flush_denormals`] changed, on the thread that changed it
/// (the guard is neither `Send` nor `Sync`).
pub struct DenormalsGuard {
    #[cfg(target_arch = "x86_64")]
    previous: u32,
    _thread: std::marker::PhantomData<*const ()>,
}

impl Drop for DenormalsGuard {
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        unsafe {
            std::arch::asm!("ldmxcsr [{}]", in(reg) &self.previous, options(nostack));
        }
    }
}

/// Keeps freed memory in the process (glibc's allocator) instead of returning it to the system
/// after every batch: by default glibc maps blocks over a threshold afresh and trims the heap
/// top when it is free, so the convolution layers' large per-batch buffers were faulted in and
/// zeroed by the kernel on every batch (~20% of a training step, `perf record`). Blocks below
/// 32 MiB then come from the heap, and up to 64 MiB of free heap top is kept. Once per process;
/// a no-op on other allocators.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        // SAFETY: mallopt only sets allocator parameters; it takes the allocator's own lock.
        ONCE.call_once(|| unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
            libc::mallopt(libc::M_TRIM_THRESHOLD, 64 << 20);
        });
    }
}

/// `e^x`, relative error below 2e-7 on the range that matters, vectorisable.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let k = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - k * 0.693_145_75 - k * 1.428_606_8e-6;
    // Minimax polynomial for e^r on [-ln2/2, ln2/2] (Cephes expf).
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 5e-1;
    let y = p * r * r + r + 1.0;
    y * f32::from_bits(((k as i32 + 127) as u32) << 23)
}

#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    // tanh(x) = 1 − 2 / (e^{2x} + 1): exact at 0 and saturating cleanly.
    1.0 - 2.0 / (exp(2.0 * x) + 1.0)
}

/// Geometry of one sequence inside a packed `(rows, width)` buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Seq {
    pub start: usize,
    pub len: usize,
}

/// Row `k` of the processing order of a sequence (reversed sequences run from the end).
#[inline(always)]
fn row(seq: Seq, reverse: bool, k: usize) -> usize {
    if reverse {
        seq.start + seq.len - 1 - k
    } else {
        seq.start + k
    }
}

/// Sequences sorted longest first, so that those still running at step `k` are a prefix.
fn by_length(seqs: &[Seq]) -> Vec<Seq> {
    let mut s = seqs.to_vec();
    s.sort_by_key(|q| std::cmp::Reverse(q.len));
    s
}

/// LSTM recurrence over packed sequences, all advanced in lockstep so that each row of the
/// recurrent weights is loaded once per step for all of them. `gx` holds the input projections
/// `x_t·W_ih + b` (`rows × 4H`, gate order i, f, g, o), `w` the recurrent weights (`H × 4H`,
/// row k is what `h[k]` adds to the gates). Writes `h, c` and the activated gates `i, f, g, o`
/// of every step to `out` (`rows × 6H`).
pub fn lstm_forward(
    gx: &[f32],
    w: &[f32],
    hidden: usize,
    seqs: &[Seq],
    reverse: bool,
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: AVX2 and FMA were detected at run time.
        unsafe { lstm_forward_avx2(gx, w, hidden, seqs, reverse, out) };
        return;
    }
    lstm_forward_impl(gx, w, hidden, seqs, reverse, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn lstm_forward_avx2(
    gx: &[f32],
    w: &[f32],
    hidden: usize,
    seqs: &[Seq],
    reverse: bool,
    out: &mut [f32],
) {
    lstm_forward_impl(gx, w, hidden, seqs, reverse, out)
}

#[inline(always)]
fn lstm_forward_impl(
    gx: &[f32],
    w: &[f32],
    hd: usize,
    seqs: &[Seq],
    reverse: bool,
    out: &mut [f32],
) {
    let seqs = by_length(seqs);
    let n = seqs.len();
    let g4 = 4 * hd;
    let ow = 6 * hd;
    let mut gates = vec![0.0f32; n * g4];
    let mut h = vec![0.0f32; n * hd];
    let mut c = vec![0.0f32; n * hd];
    let max_len = seqs.first().map_or(0, |s| s.len);
    for k in 0..max_len {
        let active = seqs.iter().take_while(|s| s.len > k).count();
        for (s, seq) in seqs[..active].iter().enumerate() {
            let r = row(*seq, reverse, k);
            gates[s * g4..(s + 1) * g4].copy_from_slice(&gx[r * g4..(r + 1) * g4]);
        }
        if k > 0 {
            for j in 0..hd {
                let wr = &w[j * g4..(j + 1) * g4];
                for s in 0..active {
                    let hj = h[s * hd + j];
                    for (g, &wv) in gates[s * g4..(s + 1) * g4].iter_mut().zip(wr) {
                        *g += hj * wv;
                    }
                }
            }
        }
        for (s, seq) in seqs[..active].iter().enumerate() {
            let r = row(*seq, reverse, k);
            let gs = &gates[s * g4..(s + 1) * g4];
            let (hs, cs) = (&mut h[s * hd..(s + 1) * hd], &mut c[s * hd..(s + 1) * hd]);
            let o_row = &mut out[r * ow..(r + 1) * ow];
            let (oh, rest) = o_row.split_at_mut(hd);
            let (oc, og) = rest.split_at_mut(hd);
            for u in 0..hd {
                let i = sigmoid(gs[u]);
                let f = sigmoid(gs[hd + u]);
                let g = tanh(gs[2 * hd + u]);
                let o = sigmoid(gs[3 * hd + u]);
                let cn = f * cs[u] + i * g;
                let hn = o * tanh(cn);
                cs[u] = cn;
                hs[u] = hn;
                oh[u] = hn;
                oc[u] = cn;
                og[u] = i;
                og[hd + u] = f;
                og[2 * hd + u] = g;
                og[3 * hd + u] = o;
            }
        }
    }
}

/// Backward pass of [`lstm_forward`]: given `dh` (`rows × H`, the loss gradient with respect to
/// each step's `h`) and the forward output, writes the gradient with respect to `gx` into `dgx`
/// (`rows × 4H`) and adds the one for `w` into `dw` (`H × 4H`).
#[allow(clippy::too_many_arguments)]
pub fn lstm_backward(
    w: &[f32],
    hidden: usize,
    seqs: &[Seq],
    reverse: bool,
    out: &[f32],
    dh: &[f32],
    dgx: &mut [f32],
    dw: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: AVX2 and FMA were detected at run time.
        unsafe { lstm_backward_avx2(w, hidden, seqs, reverse, out, dh, dgx, dw) };
        return;
    }
    lstm_backward_impl(w, hidden, seqs, reverse, out, dh, dgx, dw)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn lstm_backward_avx2(
    w: &[f32],
    hidden: usize,
    seqs: &[Seq],
    reverse: bool,
    out: &[f32],
    dh: &[f32],
    dgx: &mut [f32],
    dw: &mut [f32],
) {
    lstm_backward_impl(w, hidden, seqs, reverse, out, dh, dgx, dw)
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn lstm_backward_impl(
    w: &[f32],
    hd: usize,
    seqs: &[Seq],
    reverse: bool,
    out: &[f32],
    dh_in: &[f32],
    dgx: &mut [f32],
    dw: &mut [f32],
) {
    let seqs = by_length(seqs);
    let n = seqs.len();
    let g4 = 4 * hd;
    let ow = 6 * hd;
    let zeros = vec![0.0f32; hd];
    let mut dh_next = vec![0.0f32; n * hd];
    let mut dc_next = vec![0.0f32; n * hd];
    // Wᵀ (4H × H), so that dh_{t−1} is a sum of contiguous rows.
    let mut wt = vec![0.0f32; g4 * hd];
    for j in 0..hd {
        for g in 0..g4 {
            wt[g * hd + j] = w[j * g4 + g];
        }
    }
    let max_len = seqs.first().map_or(0, |s| s.len);
    for k in (0..max_len).rev() {
        let active = seqs.iter().take_while(|s| s.len > k).count();
        for (s, seq) in seqs[..active].iter().enumerate() {
            let r = row(*seq, reverse, k);
            let o_row = &out[r * ow..(r + 1) * ow];
            let c = &o_row[hd..2 * hd];
            let gates = &o_row[2 * hd..];
            let c_prev = if k == 0 {
                &zeros[..]
            } else {
                let p = row(*seq, reverse, k - 1);
                &out[p * ow + hd..p * ow + 2 * hd]
            };
            let dgr = &mut dgx[r * g4..(r + 1) * g4];
            let (dhn, dcn) = (
                &dh_next[s * hd..(s + 1) * hd],
                &mut dc_next[s * hd..(s + 1) * hd],
            );
            for u in 0..hd {
                let (i, f, g, o) = (
                    gates[u],
                    gates[hd + u],
                    gates[2 * hd + u],
                    gates[3 * hd + u],
                );
                let dh = dh_in[r * hd + u] + dhn[u];
                let tc = tanh(c[u]);
                let d_o = dh * tc;
                let dc = dh * o * (1.0 - tc * tc) + dcn[u];
                let di = dc * g;
                let df = dc * c_prev[u];
                let dg = dc * i;
                dcn[u] = dc * f;
                dgr[u] = di * i * (1.0 - i);
                dgr[hd + u] = df * f * (1.0 - f);
                dgr[2 * hd + u] = dg * (1.0 - g * g);
                dgr[3 * hd + u] = d_o * o * (1.0 - o);
            }
        }
        // The first step's h_prev is zero: it adds nothing to dw and needs no dh_next.
        if k == 0 {
            continue;
        }
        for j in 0..hd {
            let dwr = &mut dw[j * g4..(j + 1) * g4];
            for seq in &seqs[..active] {
                let r = row(*seq, reverse, k);
                let p = row(*seq, reverse, k - 1);
                let hj = out[p * ow + j];
                for (dwv, &dg) in dwr.iter_mut().zip(&dgx[r * g4..(r + 1) * g4]) {
                    *dwv += hj * dg;
                }
            }
        }
        // dh_{t−1} = dG · Wᵀ, as axpys over the rows of Wᵀ (no horizontal sums).
        for (s, seq) in seqs[..active].iter().enumerate() {
            let r = row(*seq, reverse, k);
            let dhn = &mut dh_next[s * hd..(s + 1) * hd];
            dhn.iter_mut().for_each(|v| *v = 0.0);
            for (g, &dg) in dgx[r * g4..(r + 1) * g4].iter().enumerate() {
                for (v, &wv) in dhn.iter_mut().zip(&wt[g * hd..(g + 1) * hd]) {
                    *v += dg * wv;
                }
            }
        }
    }
}

/// One LSTM step for inference: `gates` holds `x·W_ih + b` on entry (clobbered); updates `h`, `c`.
pub fn lstm_step(gates: &mut [f32], w: &[f32], h: &mut [f32], c: &mut [f32]) {
    let hd = h.len();
    let g4 = 4 * hd;
    for (j, &hj) in h.iter().enumerate() {
        for (g, &wv) in gates.iter_mut().zip(&w[j * g4..(j + 1) * g4]) {
            *g += hj * wv;
        }
    }
    for u in 0..hd {
        let i = sigmoid(gates[u]);
        let f = sigmoid(gates[hd + u]);
        let g = tanh(gates[2 * hd + u]);
        let o = sigmoid(gates[3 * hd + u]);
        c[u] = f * c[u] + i * g;
        h[u] = o * tanh(c[u]);
    }
}

/// `y = x·W + b` for one row: `w` is `in × out` row-major (`x[k]` scales row k).
pub fn affine(x: &[f32], w: &[f32], b: &[f32], y: &mut [f32]) {
    let n = b.len();
    y.copy_from_slice(b);
    for (k, &xk) in x.iter().enumerate() {
        if xk != 0.0 {
            for (yv, &wv) in y.iter_mut().zip(&w[k * n..(k + 1) * n]) {
                *yv += xk * wv;
            }
        }
    }
}

/// A matrix operand of [`gemm`]: `data[r·rs + c·cs]` is element `(r, c)`, so a transpose is
/// the same data with the strides swapped.
#[derive(Clone, Copy)]
pub struct Mat<'a> {
    pub data: &'a [f32],
    pub rs: usize,
    pub cs: usize,
}

impl<'a> Mat<'a> {
    /// Row-major `rows × cols`.
    pub fn rows(data: &'a [f32], cols: usize) -> Self {
        Mat {
            data,
            rs: cols,
            cs: 1,
        }
    }
    /// The transpose of row-major `rows × cols` (so `cols × rows`).
    pub fn transposed(data: &'a [f32], cols: usize) -> Self {
        Mat {
            data,
            rs: 1,
            cs: cols,
        }
    }
    fn fits(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// `c = a·b` (`accumulate`: `c += a·b`) for `a`: `m × k`, `b`: `k × n` and `c` row-major
/// `m × n`, on this thread, with the `gemm` crate's kernels (those candle's matmul runs). Its
/// result depends only on the shapes, so a fixed sequence of calls is deterministic.
pub fn gemm(m: usize, n: usize, k: usize, c: &mut [f32], accumulate: bool, a: Mat, b: Mat) {
    assert!(
        c.len() >= m * n && a.fits(m, k) && b.fits(k, n),
        "gemm: operands too small"
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            c[..m * n].fill(0.0);
        }
        return;
    }
    // SAFETY: every index the kernel reads or writes was checked to be in bounds above, and
    // `c` does not alias `a` or `b` (it is borrowed mutably).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// Index of the largest allowed logit (first on ties).
pub fn argmax_masked(logits: &[f32], mask: &[bool]) -> usize {
    let mut best = usize::MAX;
    for (i, (&l, &m)) in logits.iter().zip(mask).enumerate() {
        if m && (best == usize::MAX || l > logits[best]) {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_and_tanh_match_the_standard_library() {
        for i in -2000..2000 {
            let x = i as f32 * 0.01;
            let e = exp(x);
            assert!(
                ((e - x.exp()) / x.exp()).abs() < 1e-6,
                "exp({x}) = {e} vs {}",
                x.exp()
            );
            assert!((tanh(x) - x.tanh()).abs() < 1e-6, "tanh({x})");
            assert!((sigmoid(x) - 1.0 / (1.0 + (-x).exp())).abs() < 1e-6);
        }
        assert!(exp(-1000.0).is_finite());
        assert!(exp(1000.0).is_finite());
    }

    #[cfg(target_arch = "x86_64")]
    fn mxcsr() -> u32 {
        let mut csr: u32 = 0;
        unsafe { std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack)) };
        csr
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn flushing_denormals_lasts_as_long_as_its_guard() {
        let before = mxcsr();
        {
            let _outer = flush_denormals();
            assert_eq!(mxcsr() & 0x8040, 0x8040);
            {
                let _inner = flush_denormals();
                assert_eq!(mxcsr() & 0x8040, 0x8040);
            }
            assert_eq!(
                mxcsr() & 0x8040,
                0x8040,
                "a nested guard keeps the outer mode"
            );
            let tiny = std::hint::black_box(f32::MIN_POSITIVE) / 4.0;
            assert_eq!(tiny, 0.0, "denormals flush to zero");
        }
        assert_eq!(mxcsr(), before);
    }
}
