//! A fused linear layer for candle: `y = x Wᵀ + b`, optionally followed by ReLU, as one autograd
//! node with a hand-written backward pass that calls gemm directly.
//!
//! Stock candle spends most of an MLP's optimizer step outside the matrix products: the bias
//! add and the ReLU are separate nodes (each with its own zeros_like + add when gradients are
//! accumulated), ReLU's backward is four full-size ops, and the bias gradient's row sum takes a
//! slow strided path (../shared/reference/platform-facts.md measured 2-3x on the paper's
//! shapes). Here one node does the product, the bias and the ReLU; its backward masks the
//! incoming gradient once, computes `dx = g W` only when `x` is tracked (an observation batch
//! is not), `dW = gᵀ x` only when `W` is (a detached critic's is not) and `db` as a column sum.
//!
//! Results match candle's own ops to float rounding (the unit tests compare gradients); the sum
//! order of a product's dot products is gemm's in both.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor};

/// `relu(x Wᵀ + b)` (or without the ReLU) for `x` `[.., in]`, `w` `[out, in]`, `b` `[out]`;
/// the result is `[.., out]`. f32 on the CPU only (every pairlab policy is).
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor, relu: bool) -> candle_core::Result<Tensor> {
    let dims = x.dims().to_vec();
    let Some((&k, lead)) = dims.split_last() else {
        candle_core::bail!("linear: a scalar input")
    };
    let rows: usize = lead.iter().product();
    let x2 = x.contiguous()?.reshape((rows, k))?;
    let y = x2.apply_op3(&w.contiguous()?, &b.contiguous()?, Linear { relu })?;
    let mut out = lead.to_vec();
    out.push(y.dim(1)?);
    y.reshape(out)
}

struct Linear {
    relu: bool,
}

/// The f32 slice a contiguous layout covers.
fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("linear: {what} must be f32, not {:?}", s.dtype())
    };
    match l.contiguous_offsets() {
        Some((a, z)) => Ok(&v[a..z]),
        None => candle_core::bail!("linear: {what} must be contiguous"),
    }
}

fn parallelism() -> gemm::Parallelism {
    match candle_core::utils::get_num_threads() {
        n if n > 1 => gemm::Parallelism::Rayon(n),
        _ => gemm::Parallelism::None,
    }
}

/// Row-major matrix views for gemm: (data, row stride, column stride).
#[derive(Clone, Copy)]
struct View<'a> {
    data: &'a [f32],
    rs: isize,
    cs: isize,
}

impl<'a> View<'a> {
    /// A `[rows, cols]` row-major matrix.
    fn rows(data: &'a [f32], cols: usize) -> Self {
        View {
            data,
            rs: cols as isize,
            cs: 1,
        }
    }

    /// The transpose of a `[rows, cols]` row-major matrix.
    fn transposed(data: &'a [f32], cols: usize) -> Self {
        View {
            data,
            rs: 1,
            cs: cols as isize,
        }
    }
}

/// `dst [m, n] (row-major) = (dst if accumulate) + lhs [m, k] · rhs [k, n]`.
fn matmul(dst: &mut [f32], accumulate: bool, m: usize, n: usize, k: usize, a: View, b: View) {
    assert_eq!(dst.len(), m * n);
    assert!(a.data.len() >= m * k && b.data.len() >= k * n);
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: every index gemm reads or writes lies inside the slices, whose sizes were checked
    // above against the row-major shapes the strides describe.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs,
            a.rs,
            b.data.as_ptr(),
            b.cs,
            b.rs,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism(),
        )
    }
}

fn owned(s: &Tensor) -> candle_core::Result<Vec<f32>> {
    s.flatten_all()?.to_vec1::<f32>()
}

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        if self.relu { "linear-relu" } else { "linear" }
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (&[rows, k], &[out, kw], &[ob]) = (lx.dims(), lw.dims(), lb.dims()) else {
            candle_core::bail!(
                "linear: shapes {:?} {:?} {:?} are not [N, in], [out, in], [out]",
                lx.dims(),
                lw.dims(),
                lb.dims()
            )
        };
        if kw != k || ob != out {
            candle_core::bail!(
                "linear: input {:?}, weight {:?} and bias {:?} do not fit",
                lx.dims(),
                lw.dims(),
                lb.dims()
            );
        }
        let (x, w, b) = (
            slice(sx, lx, "the input")?,
            slice(sw, lw, "the weight")?,
            slice(sb, lb, "the bias")?,
        );
        let mut y = Vec::with_capacity(rows * out);
        for _ in 0..rows {
            y.extend_from_slice(b);
        }
        matmul(
            &mut y,
            true,
            rows,
            out,
            k,
            View::rows(x, k),
            View::transposed(w, k),
        );
        if self.relu {
            for v in &mut y {
                *v = v.max(0.0);
            }
        }
        Ok((CpuStorage::F32(y), Shape::from((rows, out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        y: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (rows, k) = x.dims2()?;
        let out = w.dim(0)?;
        let dev = x.device();
        let mut g = owned(g)?;
        if self.relu {
            for (gi, yi) in g.iter_mut().zip(owned(y)?) {
                if yi <= 0.0 {
                    *gi = 0.0;
                }
            }
        }
        let dx = if x.track_op() {
            let wv = owned(w)?;
            let mut dx = vec![0f32; rows * k];
            matmul(
                &mut dx,
                false,
                rows,
                k,
                out,
                View::rows(&g, out),
                View::rows(&wv, k),
            );
            Some(Tensor::from_vec(dx, (rows, k), dev)?)
        } else {
            None
        };
        let dw = if w.track_op() {
            let xv = owned(x)?;
            let mut dw = vec![0f32; out * k];
            matmul(
                &mut dw,
                false,
                out,
                k,
                rows,
                View::transposed(&g, out),
                View::rows(&xv, k),
            );
            Some(Tensor::from_vec(dw, (out, k), dev)?)
        } else {
            None
        };
        let db = if b.track_op() {
            let mut db = vec![0f32; out];
            for row in g.chunks_exact(out) {
                for (d, v) in db.iter_mut().zip(row) {
                    *d += v;
                }
            }
            Some(Tensor::from_vec(db, out, dev)?)
        } else {
            None
        };
        debug_assert_eq!(DType::F32, y.dtype());
        Ok((dx, dw, db))
    }
}

/// A GRU layer over whole sequences from a zero hidden state, PyTorch's equations:
/// `r = σ(gi_r + gh_r)`, `z = σ(gi_z + gh_z)`, `n = tanh(gi_n + r ⊙ gh_n)`,
/// `h' = (1 - z) ⊙ n + z ⊙ h`, with `gh = h W_hhᵀ + b_hh`, for input projections `gi`
/// `[B, T, 3H]` (`x W_ihᵀ + b_ih` of every step, gates in the order r, z, n), `w_hh` `[3H, H]`,
/// `b_hh` `[3H]`. Returns every step's hidden state `[B, T, H]`.
///
/// One autograd node: its backward pass runs backpropagation through time itself, one step at a
/// time with gemm for `∂h` and `∂W_hh`, from the gates the forward pass kept (the node's output
/// is `[h | r | z | n | gh_n]` per step, of which the hidden states are returned), so the
/// gradient of `gi` is made once, not padded back to `[B, T, 3H]` for every step as a per-step
/// slice's would be.
pub fn gru_sequence(gi: &Tensor, w_hh: &Tensor, b_hh: &Tensor) -> candle_core::Result<Tensor> {
    let h = w_hh.dim(1)?;
    gi.contiguous()?
        .apply_op3(&w_hh.contiguous()?, &b_hh.contiguous()?, GruSequence)?
        .narrow(2, 0, h)
}

struct GruSequence;

/// Values kept per step and unit: h, r, z, n, gh_n.
const KEPT: usize = 5;

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// `dst [m, n] += lhs [m, k] · rhs [k, n]` where either side may have any row stride.
fn matmul_strided(dst: &mut [f32], m: usize, n: usize, k: usize, a: View, b: View) {
    assert_eq!(dst.len(), m * n);
    let need = |v: &View, rows: usize, cols: usize| {
        (rows.max(1) - 1) * v.rs as usize + (cols.max(1) - 1) * v.cs as usize + 1
    };
    assert!(a.data.len() >= need(&a, m, k) && b.data.len() >= need(&b, k, n));
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    // SAFETY: the largest index each view reaches was checked against its slice above.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            true,
            a.data.as_ptr(),
            a.cs,
            a.rs,
            b.data.as_ptr(),
            b.cs,
            b.rs,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism(),
        )
    }
}

/// The hidden states of step `t` in the kept values `[B, T, KEPT·H]`: `B` rows of `H`.
fn states_at(kept: &[f32], t: usize, t_len: usize, h: usize) -> View<'_> {
    View {
        data: &kept[t * KEPT * h..],
        rs: (t_len * KEPT * h) as isize,
        cs: 1,
    }
}

impl CustomOp3 for GruSequence {
    fn name(&self) -> &'static str {
        "gru-sequence"
    }

    fn cpu_fwd(
        &self,
        sg: &CpuStorage,
        lg: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (&[b, t_len, g3], &[w3, h], &[b3]) = (lg.dims(), lw.dims(), lb.dims()) else {
            candle_core::bail!(
                "gru: shapes {:?} {:?} {:?} are not [B, T, 3H], [3H, H], [3H]",
                lg.dims(),
                lw.dims(),
                lb.dims()
            )
        };
        if g3 != 3 * h || w3 != 3 * h || b3 != 3 * h {
            candle_core::bail!(
                "gru: input {:?}, weight {:?} and bias {:?} do not fit",
                lg.dims(),
                lw.dims(),
                lb.dims()
            );
        }
        let (gi, w, bias) = (
            slice(sg, lg, "the input projection")?,
            slice(sw, lw, "the weight")?,
            slice(sb, lb, "the bias")?,
        );
        let mut kept = vec![0f32; b * t_len * KEPT * h];
        let mut gh = vec![0f32; b * 3 * h];
        for t in 0..t_len {
            for row in gh.chunks_exact_mut(3 * h) {
                row.copy_from_slice(bias);
            }
            if t > 0 {
                let prev = states_at(&kept, t - 1, t_len, h);
                matmul_strided(&mut gh, b, 3 * h, h, prev, View::transposed(w, h));
            }
            for row in 0..b {
                let at = (row * t_len + t) * KEPT * h;
                let gir = &gi[(row * t_len + t) * 3 * h..][..3 * h];
                let ghr = &gh[row * 3 * h..][..3 * h];
                for j in 0..h {
                    let prev = if t > 0 { kept[at - KEPT * h + j] } else { 0.0 };
                    let r = sigmoid(gir[j] + ghr[j]);
                    let z = sigmoid(gir[h + j] + ghr[h + j]);
                    let n = (gir[2 * h + j] + r * ghr[2 * h + j]).tanh();
                    kept[at + j] = n + z * (prev - n);
                    kept[at + h + j] = r;
                    kept[at + 2 * h + j] = z;
                    kept[at + 3 * h + j] = n;
                    kept[at + 4 * h + j] = ghr[2 * h + j];
                }
            }
        }
        Ok((CpuStorage::F32(kept), Shape::from((b, t_len, KEPT * h))))
    }

    fn bwd(
        &self,
        gi_t: &Tensor,
        w_t: &Tensor,
        b_t: &Tensor,
        kept_t: &Tensor,
        g_t: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, t_len, g3) = gi_t.dims3()?;
        let h = g3 / 3;
        let dev = gi_t.device();
        let (w, kept, g) = (owned(w_t)?, owned(kept_t)?, owned(g_t)?);
        let mut dgi = vec![0f32; b * t_len * 3 * h];
        let mut dw = vec![0f32; 3 * h * h];
        let mut db = vec![0f32; 3 * h];
        let mut dh = vec![0f32; b * h]; // ∂loss/∂h_t from the steps after t
        let mut dgh = vec![0f32; b * 3 * h];
        for t in (0..t_len).rev() {
            for row in 0..b {
                let at = (row * t_len + t) * KEPT * h;
                let dgir = &mut dgi[(row * t_len + t) * 3 * h..][..3 * h];
                let dghr = &mut dgh[row * 3 * h..][..3 * h];
                for j in 0..h {
                    let prev = if t > 0 { kept[at - KEPT * h + j] } else { 0.0 };
                    let (r, z, n, ghn) = (
                        kept[at + h + j],
                        kept[at + 2 * h + j],
                        kept[at + 3 * h + j],
                        kept[at + 4 * h + j],
                    );
                    // Only the hidden states are returned: the gradient of the rest is zero.
                    let gj = g[at + j] + dh[row * h + j];
                    let dan = gj * (1.0 - z) * (1.0 - n * n);
                    let daz = gj * (prev - n) * z * (1.0 - z);
                    let dar = dan * ghn * r * (1.0 - r);
                    dgir[j] = dar;
                    dgir[h + j] = daz;
                    dgir[2 * h + j] = dan;
                    dghr[j] = dar;
                    dghr[h + j] = daz;
                    dghr[2 * h + j] = dan * r;
                    dh[row * h + j] = gj * z;
                }
            }
            for row in dgh.chunks_exact(3 * h) {
                for (d, v) in db.iter_mut().zip(row) {
                    *d += v;
                }
            }
            if t > 0 {
                // ∂h_{t-1} += ∂gh W_hh, ∂W_hh += ∂ghᵀ h_{t-1}.
                matmul_strided(
                    &mut dh,
                    b,
                    h,
                    3 * h,
                    View::rows(&dgh, 3 * h),
                    View::rows(&w, h),
                );
                let prev = states_at(&kept, t - 1, t_len, h);
                matmul_strided(&mut dw, 3 * h, h, b, View::transposed(&dgh, 3 * h), prev);
            }
        }
        let dgi = gi_t
            .track_op()
            .then(|| Tensor::from_vec(dgi, (b, t_len, 3 * h), dev))
            .transpose()?;
        let dw = w_t
            .track_op()
            .then(|| Tensor::from_vec(dw, (3 * h, h), dev))
            .transpose()?;
        let db = b_t
            .track_op()
            .then(|| Tensor::from_vec(db, 3 * h, dev))
            .transpose()?;
        Ok((dgi, dw, db))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;
    use crate::sim::rng::NpRandom;

    fn rand(rng: &mut NpRandom, shape: &[usize]) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn close(a: &Tensor, b: &Tensor) {
        let (a, b) = (owned(a).unwrap(), owned(b).unwrap());
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "{x} vs {y}");
        }
    }

    /// Values and gradients of x, W and b agree with candle's matmul, broadcast_add and relu,
    /// for a 3-d input, with and without the ReLU; a constant input gets no gradient.
    #[test]
    fn matches_candles_own_ops() {
        let mut rng = NpRandom::from_seed(3);
        for relu in [false, true] {
            let x = Var::from_tensor(&rand(&mut rng, &[3, 5, 7])).unwrap();
            let w = Var::from_tensor(&rand(&mut rng, &[4, 7])).unwrap();
            let b = Var::from_tensor(&rand(&mut rng, &[4])).unwrap();
            let up = rand(&mut rng, &[3, 5, 4]);
            let ours = linear(&x, &w, &b, relu).unwrap();
            let x2 = x.as_tensor().reshape((15, 7)).unwrap();
            let mut theirs = x2
                .matmul(&w.t().unwrap())
                .unwrap()
                .broadcast_add(&b)
                .unwrap();
            if relu {
                theirs = theirs.relu().unwrap();
            }
            let theirs = theirs.reshape((3, 5, 4)).unwrap();
            close(&ours, &theirs);
            let go = (&ours * &up)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let gt = (&theirs * &up)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for v in [&x, &w, &b] {
                close(go.get(v).unwrap(), gt.get(v).unwrap());
            }
        }
        // A constant input and a detached weight: only the bias is tracked.
        let x = rand(&mut rng, &[6, 7]);
        let w = rand(&mut rng, &[4, 7]);
        let b = Var::from_tensor(&rand(&mut rng, &[4])).unwrap();
        let y = linear(&x, &w, &b, true).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        assert!(g.get(&x).is_none() && g.get(&w).is_none());
        assert_eq!(g.get(&b).unwrap().dims(), &[4]);
    }

    /// The GRU sequence op against the same equations in candle's stock ops, step by step:
    /// hidden states and the gradients of the projections, W_hh and b_hh.
    #[test]
    fn the_gru_sequence_matches_the_stepwise_cell() {
        let mut rng = NpRandom::from_seed(5);
        let (b, t, h) = (3, 6, 4);
        let gi = Var::from_tensor(&rand(&mut rng, &[b, t, 3 * h])).unwrap();
        let w = Var::from_tensor(&rand(&mut rng, &[3 * h, h])).unwrap();
        let bias = Var::from_tensor(&rand(&mut rng, &[3 * h])).unwrap();
        let up = rand(&mut rng, &[b, t, h]);
        let ours = gru_sequence(&gi, &w, &bias).unwrap();
        let mut hprev = Tensor::zeros((b, h), DType::F32, &Device::Cpu).unwrap();
        let mut hs = Vec::new();
        for k in 0..t {
            let g = gi.narrow(1, k, 1).unwrap().squeeze(1).unwrap();
            let gh = hprev
                .matmul(&w.t().unwrap())
                .unwrap()
                .broadcast_add(&bias)
                .unwrap();
            let part = |x: &Tensor, i: usize| x.narrow(1, i * h, h).unwrap();
            let r = candle_nn::ops::sigmoid(&(part(&g, 0) + part(&gh, 0)).unwrap()).unwrap();
            let z = candle_nn::ops::sigmoid(&(part(&g, 1) + part(&gh, 1)).unwrap()).unwrap();
            let n = (part(&g, 2) + (r * part(&gh, 2)).unwrap())
                .unwrap()
                .tanh()
                .unwrap();
            hprev = (&n + (z * (&hprev - &n).unwrap()).unwrap()).unwrap();
            hs.push(hprev.clone());
        }
        let theirs = Tensor::stack(&hs, 1).unwrap();
        close(&ours, &theirs);
        let go = (&ours * &up)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let gt = (&theirs * &up)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for v in [&gi, &w, &bias] {
            close(go.get(v).unwrap(), gt.get(v).unwrap());
        }
    }

    #[test]
    fn refuses_shapes_that_do_not_fit() {
        let mut rng = NpRandom::from_seed(4);
        let x = rand(&mut rng, &[2, 3]);
        let w = rand(&mut rng, &[4, 5]);
        let b = rand(&mut rng, &[4]);
        let e = linear(&x, &w, &b, false).unwrap_err().to_string();
        assert!(e.contains("do not fit"), "{e}");
    }
}
