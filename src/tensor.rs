//! A plain host tensor: row-major f32 data with a shape. It is the exchange format between
//! checkpoints, backends, the model's outputs and the views; backends keep their own device types.

use crate::error::{Error, Result};

#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl HostTensor {
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Result<Self> {
        let n = checked_numel(&shape)?;
        if n != data.len() {
            return Err(Error::invalid(format!(
                "tensor of shape {shape:?} needs {n} values, got {}",
                data.len()
            )));
        }
        Ok(Self { shape, data })
    }

    pub fn zeros(shape: Vec<usize>) -> Self {
        let n = shape.iter().product();
        Self { shape, data: vec![0.0; n] }
    }

    pub fn numel(&self) -> usize {
        self.data.len()
    }

    /// The same data under another shape with as many elements.
    pub fn reshape(mut self, shape: Vec<usize>) -> Result<Self> {
        if checked_numel(&shape)? != self.data.len() {
            return Err(Error::invalid(format!("cannot reshape {:?} to {shape:?}", self.shape)));
        }
        self.shape = shape;
        Ok(self)
    }

    pub fn view(&self) -> HostView<'_> {
        HostView { shape: &self.shape, data: &self.data }
    }
}

/// A borrowed tensor, e.g. a checkpoint weight still in its memory map.
#[derive(Clone, Copy, Debug)]
pub struct HostView<'a> {
    pub shape: &'a [usize],
    pub data: &'a [f32],
}

/// Product of the dims, or an error instead of an overflow for absurd shapes.
pub fn checked_numel(shape: &[usize]) -> Result<usize> {
    shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| Error::invalid(format!("tensor shape {shape:?} overflows")))
}
