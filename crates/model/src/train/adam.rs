//! Adam with its moments kept as plain tensors, so that a checkpoint can store them and a
//! resumed run continues bit for bit (candle-nn's optimiser does not expose its state).

use crate::model::{model_err, Marvin};
use candle_core::backprop::GradStore;
use candle_core::Tensor;
use marvin_base::error::Result;

/// Adam (no weight decay) over a network's parameters, in `named_vars` order.
#[derive(Debug, Clone)]
pub struct Adam {
    /// First moments.
    pub m: Vec<Tensor>,
    /// Second moments.
    pub v: Vec<Tensor>,
    /// Steps taken.
    pub step: u64,
    /// β₁.
    pub beta1: f64,
    /// β₂.
    pub beta2: f64,
    /// ε.
    pub eps: f64,
}

impl Adam {
    /// Zero moments for every parameter of `model`.
    pub fn new(model: &Marvin) -> Result<Self> {
        let mut m = Vec::new();
        for (_, var) in model.named_vars() {
            m.push(var.as_tensor().zeros_like().map_err(model_err)?);
        }
        Ok(Adam {
            v: m.clone(),
            m,
            step: 0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        })
    }

    /// Global L2 norm of the gradients.
    pub fn grad_norm(model: &Marvin, grads: &GradStore) -> Result<f64> {
        let mut total = 0.0f64;
        for (_, var) in model.named_vars() {
            if let Some(g) = grads.get(var.as_tensor()) {
                let s: f64 = g
                    .detach()
                    .sqr()
                    .and_then(|t| t.sum_all())
                    .and_then(|t| t.to_dtype(candle_core::DType::F64))
                    .and_then(|t| t.to_scalar())
                    .map_err(model_err)?;
                total += s;
            }
        }
        Ok(total.sqrt())
    }

    /// One update with learning rate `lr`; gradients are scaled by `scale` first (clipping).
    pub fn step(&mut self, model: &Marvin, grads: &GradStore, lr: f64, scale: f64) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let c1 = 1.0 - self.beta1.powi(t);
        let c2 = 1.0 - self.beta2.powi(t);
        for (i, (_, var)) in model.named_vars().into_iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let upd = (|| -> candle_core::Result<Tensor> {
                // Detached: a gradient built from forward values would otherwise keep the
                // whole rollout's graph alive through the moments, epoch after epoch.
                let g = (g.detach() * scale)?;
                let m = ((&self.m[i] * self.beta1)? + (&g * (1.0 - self.beta1))?)?;
                let v = ((&self.v[i] * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?;
                let mhat = (&m / c1)?;
                let vhat = (&v / c2)?;
                let delta = (mhat / (vhat.sqrt()? + self.eps)?)?;
                self.m[i] = m;
                self.v[i] = v;
                var.as_tensor().detach() - (delta * lr)?
            })()
            .map_err(model_err)?;
            var.set(&upd).map_err(model_err)?;
        }
        Ok(())
    }
}
