//! `downstream_headN.dpt` (`DPTOutputAdapter_fix`): four hooked token maps → `act_postprocess`
//! (1×1 conv, then ×4 / ×2 transposed conv, identity, or stride-2 conv) → `scratch.layerK_rn`
//! → `refinenet4..1` fusion (residual conv units, bilinear ×2) → `head` (conv, ×2, conv, ReLU,
//! 1×1 conv) = raw `[out, H, W]`.
//!
//! Widths are read from the weight shapes, since upstream hard-codes them outside any config;
//! random-weight builds use upstream's values.

use crate::backend::{Backend, DeviceTensor};
use crate::error::{Error, Result};
use crate::model::Trace;
use crate::model::weights::Weights;

/// Upstream's `create_dpt_head` constants, used when no checkpoint tells otherwise.
const DEFAULT_LAYER_DIMS: [usize; 4] = [96, 192, 384, 768];
const DEFAULT_FEATURE_DIM: usize = 256;
const DEFAULT_LAST_DIM: usize = 128;

struct Conv<B: Backend> {
    weight: B::Tensor,
    bias: Option<B::Tensor>,
    /// Always f32 operands ([`Backend::conv2d_f32`]).
    f32: bool,
}

impl<B: Backend> Conv<B> {
    fn new(w: &Weights<'_, B>, cout: usize, cin: usize, k: usize, bias: bool) -> Result<Self> {
        Ok(Self {
            weight: w.get("weight", &[cout, cin, k, k])?,
            bias: if bias { Some(w.get("bias", &[cout])?) } else { None },
            f32: false,
        })
    }

    /// The same in f32 whatever the backend's precision.
    fn new_f32(w: &Weights<'_, B>, cout: usize, cin: usize, k: usize, bias: bool) -> Result<Self> {
        Ok(Self { f32: true, ..Self::new(w, cout, cin, k, bias)? })
    }

    fn forward(&self, b: &B, x: &B::Tensor, stride: usize, pad: usize, relu_input: bool, residual: Option<&B::Tensor>) -> Result<B::Tensor> {
        if self.f32 {
            b.conv2d_f32(x, &self.weight, self.bias.as_ref(), stride, pad, relu_input, residual)
        } else {
            b.conv2d(x, &self.weight, self.bias.as_ref(), stride, pad, relu_input, residual)
        }
    }
}

/// `resConfUnitN`: `t + conv2(relu(conv1(relu(t))))`.
struct ResidualConvUnit<B: Backend> {
    conv1: Conv<B>,
    conv2: Conv<B>,
}

impl<B: Backend> ResidualConvUnit<B> {
    fn new(w: &Weights<'_, B>, f: usize) -> Result<Self> {
        Ok(Self { conv1: Conv::new(&w.pp("conv1"), f, f, 3, true)?, conv2: Conv::new(&w.pp("conv2"), f, f, 3, true)? })
    }

    fn forward(&self, b: &B, t: &B::Tensor) -> Result<B::Tensor> {
        let h = self.conv1.forward(b, t, 1, 1, true, None)?;
        self.conv2.forward(b, &h, 1, 1, true, Some(t))
    }
}

/// `refinenetK` (`FeatureFusionBlock_custom`): `out_conv(up2(RCU2(a [+ RCU1(skip)])))`.
struct FusionBlock<B: Backend> {
    rcu1: Option<ResidualConvUnit<B>>,
    rcu2: ResidualConvUnit<B>,
    out_conv: Conv<B>,
}

impl<B: Backend> FusionBlock<B> {
    fn new(w: &Weights<'_, B>, f: usize, with_skip: bool) -> Result<Self> {
        Ok(Self {
            rcu1: if with_skip { Some(ResidualConvUnit::new(&w.pp("resConfUnit1"), f)?) } else { None },
            rcu2: ResidualConvUnit::new(&w.pp("resConfUnit2"), f)?,
            out_conv: Conv::new(&w.pp("out_conv"), f, f, 1, true)?,
        })
    }

    fn forward(&self, b: &B, a: &B::Tensor, skip: Option<&B::Tensor>) -> Result<B::Tensor> {
        let x = match (&self.rcu1, skip) {
            (Some(rcu1), Some(s)) => b.add(a, &rcu1.forward(b, s)?)?,
            _ => a.clone(),
        };
        // out_conv(up2(x)) computed as up2(out_conv(x)): a 1×1 conv and bilinear interpolation
        // (weights summing to 1) commute, and this runs the conv on a quarter of the pixels.
        let x = self.out_conv.forward(b, &self.rcu2.forward(b, &x)?, 1, 0, false, None)?;
        b.upsample2x(&x)
    }
}

/// One `act_postprocess[k]`: 1×1 conv then an optional resampling conv.
struct Postprocess<B: Backend> {
    project: Conv<B>,
    resample: Resample<B>,
}

enum Resample<B: Backend> {
    /// ConvTranspose2d with kernel = stride = k.
    Up { weight: B::Tensor, bias: B::Tensor, k: usize },
    None,
    /// Conv2d 3×3, stride 2, pad 1.
    Down(Conv<B>),
}

pub struct DptHead<B: Backend> {
    hooks: [usize; 4],
    act_postprocess: Vec<Postprocess<B>>,
    layer_rn: Vec<Conv<B>>,
    refinenet: Vec<FusionBlock<B>>, // refinenet1..4 at index 0..3
    head0: Conv<B>,
    head2: Conv<B>,
    head4: Conv<B>,
    pub out_channels: usize,
}

/// `hooks = [0, D*2//4, D*3//4, D]` into `[enc_out, dec_1, …, dec_norm(dec_D)]`.
pub fn hooks(dec_depth: usize) -> [usize; 4] {
    [0, dec_depth * 2 / 4, dec_depth * 3 / 4, dec_depth]
}

impl<B: Backend> DptHead<B> {
    /// `w` points at `downstream_headN.dpt`; `dims` are the hooked token widths
    /// `[C_enc, C_dec, C_dec, C_dec]`. `out_channels = None` reads it from `head.4`.
    pub fn new(w: &Weights<'_, B>, dims: [usize; 4], dec_depth: usize, out_channels: Option<usize>) -> Result<Self> {
        let hooks = hooks(dec_depth);
        if hooks[1] == 0 {
            return Err(Error::Config(format!("a DPT head needs dec_depth ≥ 2 (got {dec_depth})")));
        }
        let ap = w.pp("act_postprocess");
        let out0 = |name: &str, default: usize| w.shape_of(name).map_or(default, |s| s[0]);
        let layer_dims: Vec<usize> =
            (0..4).map(|k| ap.shape_of(&format!("{k}.0.weight")).map_or(DEFAULT_LAYER_DIMS[k], |s| s[0])).collect();
        let scratch = w.pp("scratch");
        let f = scratch.shape_of("layer1_rn.weight").or_else(|| scratch.shape_of("layer_rn.0.weight")).map_or(DEFAULT_FEATURE_DIM, |s| s[0]);
        let head_mid = out0("head.0.weight", f / 2);
        let last = out0("head.2.weight", DEFAULT_LAST_DIM);
        let out_channels = match out_channels {
            Some(c) => c,
            None => out0("head.4.weight", 4),
        };

        let mut act_postprocess = Vec::new();
        for k in 0..4 {
            let wk = ap.pp(k.to_string());
            let project = Conv::new(&wk.pp("0"), layer_dims[k], dims[k], 1, true)?;
            let c = layer_dims[k];
            let resample = match k {
                0 | 1 => {
                    let s = if k == 0 { 4 } else { 2 };
                    let r = wk.pp("1");
                    Resample::Up { weight: r.get("weight", &[c, c, s, s])?, bias: r.get("bias", &[c])?, k: s }
                }
                2 => Resample::None,
                _ => Resample::Down(Conv::new(&wk.pp("1"), c, c, 3, true)?),
            };
            act_postprocess.push(Postprocess { project, resample });
        }
        let mut layer_rn = Vec::new();
        for (k, &c) in layer_dims.iter().enumerate() {
            // `layer_rn.k` is an alias of `layer{k+1}_rn` (torch.save keeps both, safetensors one).
            let primary = format!("layer{}_rn", k + 1);
            let alias = format!("layer_rn.{k}");
            let name = if scratch.shape_of(&format!("{primary}.weight")).is_some() || scratch.shape_of(&format!("{alias}.weight")).is_none() {
                primary
            } else {
                alias
            };
            layer_rn.push(Conv::new(&scratch.pp(name), f, c, 3, false)?);
        }
        let refinenet = (1..=4)
            .map(|i| FusionBlock::new(&scratch.pp(format!("refinenet{i}")), f, i != 4))
            .collect::<Result<Vec<_>>>()?;
        let head = w.pp("head");
        Ok(Self {
            hooks,
            act_postprocess,
            layer_rn,
            refinenet,
            // The output convolutions in f32: with bf16 operands the confidence of the fixtures'
            // head 1 was 1.21× as far from upstream's f32 run as upstream's own autocast run.
            // At full size they are ~45 % of a head's direct-convolution FLOPs; f32 Winograd
            // F(4×4, 3×3) takes 2.25 products per output against direct bf16's 9 at twice the rate.
            head0: Conv::new_f32(&head.pp("0"), head_mid, f, 3, true)?,
            head2: Conv::new_f32(&head.pp("2"), last, head_mid, 3, true)?,
            head4: Conv::new_f32(&head.pp("4"), out_channels, last, 1, true)?,
            out_channels,
        })
    }

    /// `tokens` = `[enc_out, dec_1, …, dec_norm(dec_D)]` for one view on a `grid` → raw `[out, H, W]`.
    /// Stage outputs go to `trace` under the fixtures' names (`<tag>.act_postprocess.k`, …).
    pub fn forward(&self, b: &B, tokens: &[&B::Tensor], grid: (usize, usize), tag: &str, trace: &mut Trace<B::Tensor>) -> Result<B::Tensor> {
        let mut layers = Vec::with_capacity(4);
        for (k, pp) in self.act_postprocess.iter().enumerate() {
            let map = b.tokens_to_map(tokens[self.hooks[k]], grid)?;
            let x = pp.project.forward(b, &map, 1, 0, false, None)?;
            let x = match &pp.resample {
                Resample::Up { weight, bias, k } => b.conv_transpose2d(&x, weight, Some(bias), *k)?,
                Resample::None => x,
                Resample::Down(conv) => conv.forward(b, &x, 2, 1, false, None)?,
            };
            trace.push(|| format!("{tag}.act_postprocess.{k}"), &x);
            let rn = self.layer_rn[k].forward(b, &x, 1, 1, false, None)?;
            trace.push(|| format!("{tag}.layer_rn.{k}"), &rn);
            layers.push(rn);
        }
        let path4 = self.refinenet[3].forward(b, &layers[3], None)?;
        trace.push(|| format!("{tag}.refinenet4"), &path4);
        let (h2, w2) = (layers[2].shape()[1], layers[2].shape()[2]);
        let path4 = b.crop(&path4, h2, w2)?;
        let mut path = path4;
        for i in (0..3).rev() {
            path = self.refinenet[i].forward(b, &path, Some(&layers[i]))?;
            trace.push(|| format!("{tag}.refinenet{}", i + 1), &path);
        }
        let x = self.head0.forward(b, &path, 1, 1, false, None)?;
        trace.push(|| format!("{tag}.head.0"), &x);
        let x = b.upsample2x(&x)?;
        trace.push(|| format!("{tag}.head.1"), &x);
        let x = self.head2.forward(b, &x, 1, 1, false, None)?;
        trace.push(|| format!("{tag}.head.2"), &x);
        if trace.enabled {
            let relu = b.relu(&x)?;
            trace.push(|| format!("{tag}.head.3"), &relu);
        }
        // head.3's ReLU is fused into head.4's input.
        let x = self.head4.forward(b, &x, 1, 0, true, None)?;
        trace.push(|| format!("{tag}.head.4"), &x);
        Ok(x)
    }
}
