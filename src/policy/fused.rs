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
