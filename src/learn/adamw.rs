//! AdamW with its state in the open. `candle_nn::AdamW` keeps its moments and step count
//! private, so a run that stops cannot be continued exactly; this one does the same arithmetic,
//! operation for operation (a test holds it bit for bit to candle's), and its state can be read
//! out and put back, which a resumed DPO needs.

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};
use candle_nn::ParamsAdamW;

/// One trained variable with its first and second moments.
struct Slot {
    var: Var,
    m: Var,
    v: Var,
}

pub struct AdamW {
    slots: Vec<Slot>,
    step_t: usize,
    params: ParamsAdamW,
}

/// What [`AdamW::state`] reads out: the step count and each variable's moments, in the order of
/// the variables given to [`AdamW::new`].
pub struct AdamState {
    pub step_t: usize,
    pub m: Vec<Tensor>,
    pub v: Vec<Tensor>,
}

impl AdamW {
    /// Over the floating-point `vars` (others are left alone, as candle's does).
    pub fn new(vars: Vec<Var>, params: ParamsAdamW) -> Result<AdamW> {
        let slots = vars
            .into_iter()
            .filter(|v| v.dtype().is_float())
            .map(|var| {
                let m = Var::zeros(var.shape(), var.dtype(), var.device())?;
                let v = Var::zeros(var.shape(), var.dtype(), var.device())?;
                Ok(Slot { var, m, v })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(AdamW {
            slots,
            step_t: 0,
            params,
        })
    }

    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step(&grads)
    }

    /// One step on `grads` (a variable without a gradient is not moved).
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step_t += 1;
        let p = &self.params;
        let (lr, beta1, beta2) = (p.lr, p.beta1, p.beta2);
        let lr_lambda = lr * p.weight_decay;
        let scale_m = 1f64 / (1f64 - beta1.powi(self.step_t as i32));
        let scale_v = 1f64 / (1f64 - beta2.powi(self.step_t as i32));
        for s in &self.slots {
            let Some(g) = grads.get(&s.var) else {
                continue;
            };
            let next_m = ((s.m.as_tensor() * beta1)? + (g * (1.0 - beta1))?)?;
            let next_v = ((s.v.as_tensor() * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let m_hat = (&next_m * scale_m)?;
            let v_hat = (&next_v * scale_v)?;
            let next_theta = (s.var.as_tensor() * (1f64 - lr_lambda))?;
            let adjusted = (m_hat / (v_hat.sqrt()? + p.eps)?)?;
            let next_theta = (next_theta - (adjusted * lr)?)?;
            s.m.set(&next_m)?;
            s.v.set(&next_v)?;
            s.var.set(&next_theta)?;
        }
        Ok(())
    }

    /// The step count and the moments (copies).
    pub fn state(&self) -> Result<AdamState> {
        Ok(AdamState {
            step_t: self.step_t,
            m: self
                .slots
                .iter()
                .map(|s| s.m.as_tensor().copy())
                .collect::<Result<_>>()?,
            v: self
                .slots
                .iter()
                .map(|s| s.v.as_tensor().copy())
                .collect::<Result<_>>()?,
        })
    }

    /// Puts back a [`AdamW::state`] of an optimizer over the same variables.
    pub fn restore(&mut self, st: &AdamState) -> Result<()> {
        if st.m.len() != self.slots.len() || st.v.len() != self.slots.len() {
            candle_core::bail!(
                "the optimizer state has {} moments, the optimizer {} variables",
                st.m.len(),
                self.slots.len()
            );
        }
        for ((s, m), v) in self.slots.iter().zip(&st.m).zip(&st.v) {
            s.m.set(m)?;
            s.v.set(v)?;
        }
        self.step_t = st.step_t;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};
    use candle_nn::{Optimizer, ParamsAdamW};

    use super::*;

    fn bits(t: &Tensor) -> Vec<u32> {
        t.flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .into_iter()
            .map(f32::to_bits)
            .collect()
    }

    /// A small least-squares problem: `loss = |x w - y|^2`.
    fn problem() -> (Tensor, Tensor, Tensor) {
        let d = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (16, 5), &d).unwrap();
        let y = Tensor::randn(0f32, 1.0, (16, 1), &d).unwrap();
        let w = Tensor::randn(0f32, 1.0, (5, 1), &d).unwrap();
        (x, y, w)
    }

    fn loss(x: &Tensor, y: &Tensor, w: &Var) -> Tensor {
        x.matmul(w.as_tensor())
            .unwrap()
            .sub(y)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
    }

    #[test]
    fn steps_are_candles_bit_for_bit_and_a_restored_state_goes_on_the_same() {
        let (x, y, w0) = problem();
        let params = ParamsAdamW {
            lr: 0.01,
            weight_decay: 0.01,
            ..Default::default()
        };
        let (a, b) = (
            Var::from_tensor(&w0).unwrap(),
            Var::from_tensor(&w0).unwrap(),
        );
        let mut ours = AdamW::new(vec![a.clone()], params.clone()).unwrap();
        let mut theirs = candle_nn::AdamW::new(vec![b.clone()], params.clone()).unwrap();
        let mut saved = None;
        for step in 0..20 {
            ours.backward_step(&loss(&x, &y, &a)).unwrap();
            theirs.backward_step(&loss(&x, &y, &b)).unwrap();
            assert_eq!(bits(a.as_tensor()), bits(b.as_tensor()), "step {step}");
            if step == 9 {
                saved = Some((ours.state().unwrap(), a.as_tensor().copy().unwrap()));
            }
        }
        // From the state after step 10, a fresh optimizer reaches the same weights.
        let (state, w10) = saved.unwrap();
        assert_eq!(state.step_t, 10);
        let c = Var::from_tensor(&w10).unwrap();
        let mut again = AdamW::new(vec![c.clone()], params).unwrap();
        again.restore(&state).unwrap();
        for _ in 10..20 {
            again.backward_step(&loss(&x, &y, &c)).unwrap();
        }
        assert_eq!(bits(c.as_tensor()), bits(a.as_tensor()));
        // A state of another shape is refused.
        let bad = AdamState {
            step_t: 1,
            m: vec![],
            v: vec![],
        };
        assert!(again.restore(&bad).is_err());
    }
}
