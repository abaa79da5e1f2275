//! Upstream's `global_alignment_loop`: Adam with betas (0.9, 0.9) and eps 1e-8 over every
//! trainable parameter, full batch, the learning rate of iteration t (of n) following a cosine
//! (`lr_min + (lr − lr_min)(1 + cos(π t/n))/2`) or linear schedule down to `lr_min` = 1e-6.

use std::sync::atomic::{AtomicBool, Ordering};

use super::loss::Problem;
use super::params::Params;
use crate::error::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Schedule {
    #[default]
    Cosine,
    Linear,
}

impl Schedule {
    /// The learning rate at fraction `t` ∈ [0, 1] of the run (upstream's `cosine_schedule` and
    /// `linear_schedule`).
    pub fn lr(self, t: f64, lr: f64, lr_min: f64) -> f64 {
        match self {
            Schedule::Cosine => lr_min + (lr - lr_min) * (1.0 + (t * std::f64::consts::PI).cos()) / 2.0,
            Schedule::Linear => lr + (lr_min - lr) * t,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OptimOptions {
    pub niter: usize,
    pub lr: f64,
    pub lr_min: f64,
    pub schedule: Schedule,
}

impl Default for OptimOptions {
    fn default() -> Self {
        Self { niter: 300, lr: 0.01, lr_min: 1e-6, schedule: Schedule::Cosine }
    }
}

/// Adam as torch implements it (bias-corrected moments, `eps` added after the square root).
pub struct Adam {
    m: Vec<f64>,
    v: Vec<f64>,
    step: i32,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Adam {
    pub fn new(len: usize) -> Self {
        Self { m: vec![0.0; len], v: vec![0.0; len], step: 0, beta1: 0.9, beta2: 0.9, eps: 1e-8 }
    }

    /// One step on the values where `trainable` holds.
    pub fn step(&mut self, values: &mut [f64], grad: &[f64], trainable: &[bool], lr: f64) {
        self.step += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let bc1 = 1.0 - b1.powi(self.step);
        let bc2_sqrt = (1.0 - b2.powi(self.step)).sqrt();
        let step_size = lr / bc1;
        for k in 0..values.len() {
            if !trainable[k] {
                continue;
            }
            let g = grad[k];
            self.m[k] = b1 * self.m[k] + (1.0 - b1) * g;
            self.v[k] = b2 * self.v[k] + (1.0 - b2) * g * g;
            values[k] -= step_size * self.m[k] / (self.v[k].sqrt() / bc2_sqrt + self.eps);
        }
    }
}

/// What an iteration reports: its index, the loss before its step and its learning rate.
#[derive(Clone, Copy, Debug)]
pub struct Iteration {
    pub iter: usize,
    pub niter: usize,
    pub loss: f64,
    pub lr: f64,
}

/// Run the loop; returns the loss of every iteration (before its step). `cancel` stops it
/// between iterations with `Error::Cancelled`.
pub fn optimize(
    problem: &Problem<'_>,
    params: &mut Params,
    trainable: &[bool],
    opts: &OptimOptions,
    mut report: impl FnMut(&Iteration),
    cancel: Option<&AtomicBool>,
) -> Result<Vec<f64>> {
    if trainable.len() != params.values.len() {
        return Err(Error::invalid(format!("{} trainable flags for {} parameters", trainable.len(), params.values.len())));
    }
    let mut adam = Adam::new(params.values.len());
    let mut grad = vec![0.0; params.values.len()];
    let mut losses = Vec::with_capacity(opts.niter);
    for iter in 0..opts.niter {
        if cancel.is_some_and(|c| c.load(Ordering::Relaxed)) {
            return Err(Error::Cancelled);
        }
        let lr = opts.schedule.lr(iter as f64 / opts.niter as f64, opts.lr, opts.lr_min);
        let loss = problem.evaluate(params, Some(&mut grad));
        if !loss.is_finite() {
            return Err(Error::invalid(format!("global alignment diverged at iteration {iter} (loss {loss})")));
        }
        adam.step(&mut params.values, &grad, trainable, lr);
        losses.push(loss);
        report(&Iteration { iter, niter: opts.niter, loss, lr });
    }
    Ok(losses)
}
