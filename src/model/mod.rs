//! The DUSt3R-family network (`AsymmetricCroCo3DStereo`), one file per layer family named after
//! its checkpoint keys. Every layer is written against [`Backend`], so the same code runs on the
//! CPU and through wgpu. See `../shared/spec/ARCHITECTURE.md` for the facts it implements.
//!
//! ```text
//! d2viz infer --model assets/checkpoints/dust3r-tiny-512dpt-RANDOM-WEIGHTS.pth IMG1 IMG2 --out pred.safetensors
//! ```

pub mod attention;
pub mod cross_attention;
pub mod decoder;
pub mod dpt_head;
pub mod encoder;
pub mod linear;
pub mod linear_head;
pub mod mlp;
pub mod norm;
pub mod patch_embed;
pub mod postprocess;
pub mod rope;
pub mod weights;

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use crate::backend::{Act, Backend, DeviceTensor};
use crate::config::{HeadType, ModelConfig};
use crate::error::{Error, Result};
use crate::prediction::{CrossAttnLayer, CrossAttention};
use crate::tensor::HostTensor;
use attention::Segment;
use cross_attention::KeyMask;
use decoder::{DecoderBlock, Side};
use dpt_head::DptHead;
use encoder::EncoderBlock;
use linear::Linear;
use linear_head::LinearHead;
use norm::LayerNorm;
use patch_embed::PatchEmbed;
pub use weights::{Source, Weights};

/// Key prefix of an optional dynamic-mask head: a DPT head with one output channel whose raw
/// output is a per-pixel logit (σ = probability of being dynamic). It is applied to each view's
/// decoder tokens with shared weights, like the encoder.
pub const DYN_HEAD_PREFIX: &str = "downstream_head_dyn";

/// Intermediate outputs collected under the parity fixtures' names, when enabled.
pub struct Trace<T> {
    pub enabled: bool,
    pub items: Vec<(String, T)>,
}

impl<T: Clone> Trace<T> {
    pub fn new(enabled: bool) -> Self {
        Self { enabled, items: Vec::new() }
    }

    pub fn push(&mut self, name: impl FnOnce() -> String, t: &T) {
        if self.enabled {
            self.items.push((name(), t.clone()));
        }
    }
}

enum Head<B: Backend> {
    Dpt(DptHead<B>),
    Linear(LinearHead<B>),
}

pub struct Dust3r<B: Backend> {
    pub config: ModelConfig,
    patch_embed: PatchEmbed<B>,
    enc_blocks: Vec<EncoderBlock<B>>,
    enc_norm: LayerNorm<B>,
    decoder_embed: Linear<B>,
    dec_blocks: Vec<DecoderBlock<B>>,
    dec_blocks2: Vec<DecoderBlock<B>>,
    dec_norm: LayerNorm<B>,
    head1: Head<B>,
    head2: Head<B>,
    dyn_head: Option<DptHead<B>>,
    /// Checkpoint keys the network does not use (one line each).
    pub warnings: Vec<String>,
}

#[derive(Default)]
pub struct ForwardOptions<'a> {
    /// Keep every decoder layer's cross-attention q and k (downloaded to the host).
    pub keep_attention: bool,
    /// Collect the intermediates the parity fixtures hold.
    pub trace: bool,
    /// Wait for the backend at stage boundaries so `stage_seconds` are exact (bench).
    pub time_stages: bool,
    pub progress: Option<&'a (dyn Fn(&str, f32) + Sync)>,
    pub cancel: Option<&'a AtomicBool>,
    /// Key tokens left out of the decoder's cross-attention (an intervention run).
    pub key_mask: Option<&'a KeyMask>,
}

pub struct ForwardOutput {
    /// Raw head outputs `[4, H, W]` (x, y, z, conf before post-processing).
    pub raw1: HostTensor,
    pub raw2: HostTensor,
    /// Dynamic-head logits `[1, H, W]` when the checkpoint has that head.
    pub dyn1: Option<HostTensor>,
    pub dyn2: Option<HostTensor>,
    pub attention: Option<CrossAttention>,
    /// `(name, tensor)` with the fixtures' names and shapes (leading batch axis of 1).
    pub trace: Vec<(String, HostTensor)>,
    /// Seconds per stage: `encoder`, `decoder`, `head1`, `head2` (+ `dyn_head`).
    pub stage_seconds: Vec<(String, f64)>,
}

impl<B: Backend> Dust3r<B> {
    pub fn new(backend: &B, config: ModelConfig, source: Source<'_>) -> Result<Self> {
        validate(&config)?;
        let w = Weights::new(backend, source);
        let c = &config;
        let (ce, cd) = (c.enc_embed_dim, c.dec_embed_dim);
        let hidden = |dim: usize| (dim as f64 * c.mlp_ratio) as usize;
        let patch_embed = PatchEmbed::new(&w.pp("patch_embed"), ce, c.patch_size)?;
        let enc_blocks = (0..c.enc_depth)
            .map(|i| EncoderBlock::new(&w.pp(format!("enc_blocks.{i}")), ce, c.enc_num_heads, hidden(ce)))
            .collect::<Result<Vec<_>>>()?;
        let enc_norm = LayerNorm::new(&w.pp("enc_norm"), ce)?;
        let decoder_embed = Linear::new(&w.pp("decoder_embed"), ce, cd)?;
        let dec = |prefix: &str| {
            (0..c.dec_depth)
                .map(|i| DecoderBlock::new(&w.pp(format!("{prefix}.{i}")), cd, c.dec_num_heads, hidden(cd), c.norm_im2_in_dec))
                .collect::<Result<Vec<_>>>()
        };
        let dec_blocks = dec("dec_blocks")?;
        // Upstream copies dec_blocks into dec_blocks2 when a checkpoint lacks the second branch.
        let mut warnings = Vec::new();
        let dec_blocks2 = if w.store().is_some() && !w.has_prefix("dec_blocks2") {
            warnings.push("checkpoint has no `dec_blocks2.*`: branch 2 uses a copy of `dec_blocks.*` (as upstream)".into());
            dec("dec_blocks")?
        } else {
            dec("dec_blocks2")?
        };
        let dec_norm = LayerNorm::new(&w.pp("dec_norm"), cd)?;
        let dims = [ce, cd, cd, cd];
        let head = |name: &str| -> Result<Head<B>> {
            let hw = w.pp(name);
            Ok(match c.head_type {
                HeadType::Dpt => Head::Dpt(DptHead::new(&hw.pp("dpt"), dims, c.dec_depth, Some(4))?),
                HeadType::Linear => Head::Linear(LinearHead::new(&hw, cd, c.patch_size)?),
            })
        };
        let head1 = head("downstream_head1")?;
        let head2 = head("downstream_head2")?;
        let dyn_head = if w.has_prefix(DYN_HEAD_PREFIX) {
            Some(DptHead::new(&w.pp(DYN_HEAD_PREFIX).pp("dpt"), dims, c.dec_depth, Some(1))?)
        } else {
            None
        };
        if let Some(store) = w.store() {
            let used = w.used_keys();
            let unexpected: Vec<&str> = store.keys().filter(|k| !used.contains(*k) && !is_known_unused(k)).collect();
            if !unexpected.is_empty() {
                let shown: Vec<&str> = unexpected.iter().take(8).copied().collect();
                warnings.push(format!(
                    "{} checkpoint keys are not used by the network: {}{}",
                    unexpected.len(),
                    shown.join(", "),
                    if unexpected.len() > shown.len() { ", …" } else { "" }
                ));
            }
        }
        Ok(Self {
            config,
            patch_embed,
            enc_blocks,
            enc_norm,
            decoder_embed,
            dec_blocks,
            dec_blocks2,
            dec_norm,
            head1,
            head2,
            dyn_head,
            warnings,
        })
    }

    pub fn has_dyn_head(&self) -> bool {
        self.dyn_head.is_some()
    }

    /// Run the network on two preprocessed images `[1, 3, H, W]` (each view its own size).
    pub fn forward(&self, b: &B, img1: &HostTensor, img2: &HostTensor, opts: &ForwardOptions<'_>) -> Result<ForwardOutput> {
        let c = &self.config;
        let grid1 = grid_of(img1, c.patch_size, "view 1")?;
        let grid2 = grid_of(img2, c.patch_size, "view 2")?;
        let mut run = Run::new(self.total_steps(true), opts);
        // Both views stacked through the encoder, so every weight is read once per pair.
        let enc = self.encode_stacked(b, &[img1, img2], &[grid1, grid2], &mut run)?;
        run.trace.push(|| "view1.enc_out".into(), &enc[0]);
        run.trace.push(|| "view2.enc_out".into(), &enc[1]);
        run.lap("encoder", b)?;
        self.decode_run(b, &enc[0], grid1, &enc[1], grid2, run)
    }

    /// The encoder alone on several images `[1, 3, H, W]` stacked through one pass (each image
    /// attends only to itself, as in [`Self::forward`]): each image's tokens `[N, C]` after
    /// `enc_norm`, to be decoded in any number of pairs by [`Self::decode`]. DUSt3R encodes each
    /// view on its own, so a sequence needs one encoder pass per image, not two per pair.
    pub fn encode(&self, b: &B, imgs: &[&HostTensor], cancel: Option<&AtomicBool>) -> Result<Vec<B::Tensor>> {
        let grids = imgs
            .iter()
            .enumerate()
            .map(|(i, img)| grid_of(img, self.config.patch_size, &format!("image {}", i + 1)))
            .collect::<Result<Vec<_>>>()?;
        let opts = ForwardOptions { cancel, ..Default::default() };
        let mut run = Run::new(self.config.enc_depth as f32, &opts);
        self.encode_stacked(b, imgs, &grids, &mut run)
    }

    /// Decoder and heads on two images' encoder tokens (from [`Self::encode`]): the same outputs
    /// as [`Self::forward`] on the two images. `grid1`/`grid2` are the token grids `(Hp, Wp)`.
    pub fn decode(
        &self,
        b: &B,
        enc1: &B::Tensor,
        grid1: (usize, usize),
        enc2: &B::Tensor,
        grid2: (usize, usize),
        opts: &ForwardOptions<'_>,
    ) -> Result<ForwardOutput> {
        for (t, g, what) in [(enc1, grid1, "view 1"), (enc2, grid2, "view 2")] {
            if t.shape() != [g.0 * g.1, self.config.enc_embed_dim] {
                return Err(Error::invalid(format!(
                    "{what}: encoder tokens have shape {:?}, expected [{}, {}] for a {}×{} token grid",
                    t.shape(),
                    g.0 * g.1,
                    self.config.enc_embed_dim,
                    g.1,
                    g.0
                )));
            }
        }
        let run = Run::new(self.total_steps(false), opts);
        self.decode_run(b, enc1, grid1, enc2, grid2, run)
    }

    /// Progress steps of a pair: encoder blocks (when encoded here), decoder blocks, heads.
    fn total_steps(&self, with_encoder: bool) -> f32 {
        let c = &self.config;
        (c.enc_depth * with_encoder as usize + c.dec_depth + 2 + 2 * self.dyn_head.is_some() as usize) as f32
    }

    fn encode_stacked(&self, b: &B, imgs: &[&HostTensor], grids: &[(usize, usize)], run: &mut Run<'_, B>) -> Result<Vec<B::Tensor>> {
        let c = &self.config;
        let max_pos = grids.iter().map(|g| g.0.max(g.1)).max().unwrap_or(1);
        let enc_rope = b.upload(rope::table(c.enc_embed_dim / c.enc_num_heads, c.rope_base, max_pos).view())?;
        // Encoder (siamese: same weights for every view), the views stacked row-wise.
        let mut patches = Vec::with_capacity(imgs.len());
        for (i, img) in imgs.iter().enumerate() {
            let shape = &img.shape[1..];
            let x = b.upload(crate::tensor::HostView { shape, data: &img.data })?;
            let x = self.patch_embed.forward(b, &x)?;
            run.trace.push(|| format!("view{}.patch_embed", i + 1), &x);
            patches.push(x);
        }
        let segments: Vec<Segment> = grids.iter().map(|g| Segment { rows: g.0 * g.1, grid_w: g.1 }).collect();
        let mut x = b.concat_rows(&patches.iter().collect::<Vec<_>>())?;
        drop(patches);
        for blk in &self.enc_blocks {
            x = blk.forward(b, &x, &segments, &enc_rope)?;
            run.advance("encoder")?;
        }
        let x = self.enc_norm.forward(b, &x)?;
        b.split_rows(&x, &segments.iter().map(|s| s.rows).collect::<Vec<_>>())
    }

    fn decode_run(
        &self,
        b: &B,
        enc1: &B::Tensor,
        grid1: (usize, usize),
        enc2: &B::Tensor,
        grid2: (usize, usize),
        mut run: Run<'_, B>,
    ) -> Result<ForwardOutput> {
        let c = &self.config;
        let max_pos = grid1.0.max(grid1.1).max(grid2.0).max(grid2.1);
        let dec_rope = b.upload(rope::table(c.dec_embed_dim / c.dec_num_heads, c.rope_base, max_pos).view())?;

        // Decoder: both branches read the other view's previous-layer tokens.
        let mut f1 = self.decoder_embed.forward(b, enc1, Act::None, None)?;
        let mut f2 = self.decoder_embed.forward(b, enc2, Act::None, None)?;
        run.trace.push(|| "view1.dec_embed".into(), &f1);
        run.trace.push(|| "view2.dec_embed".into(), &f2);
        let mut hooks1 = vec![enc1.clone()];
        let mut hooks2 = vec![enc2.clone()];
        let mut attn_layers = Vec::new();
        let kept = match run.key_mask {
            Some(m) => [m.kept(0, grid1.0 * grid1.1)?, m.kept(1, grid2.0 * grid2.1)?],
            None => [None, None],
        };
        for (i, (blk1, blk2)) in self.dec_blocks.iter().zip(&self.dec_blocks2).enumerate() {
            let s1 = Side { tokens: &f1, grid_w: grid1.1, kept: kept[0].as_deref() };
            let s2 = Side { tokens: &f2, grid_w: grid2.1, kept: kept[1].as_deref() };
            let (n1, qk1) = blk1.forward(b, s1, s2, &dec_rope)?;
            let s1 = Side { tokens: &f1, grid_w: grid1.1, kept: kept[0].as_deref() };
            let s2 = Side { tokens: &f2, grid_w: grid2.1, kept: kept[1].as_deref() };
            let (n2, qk2) = blk2.forward(b, s2, s1, &dec_rope)?;
            if run.keep_attention {
                attn_layers.push(CrossAttnLayer {
                    q1: b.download(&qk1.q)?,
                    k2: b.download(&qk1.k)?,
                    q2: b.download(&qk2.q)?,
                    k1: b.download(&qk2.k)?,
                });
            }
            f1 = n1;
            f2 = n2;
            run.trace.push(|| format!("view1.dec.{}", i + 1), &f1);
            run.trace.push(|| format!("view2.dec.{}", i + 1), &f2);
            if i + 1 < c.dec_depth {
                hooks1.push(f1.clone());
                hooks2.push(f2.clone());
            }
            run.advance("decoder")?;
        }
        let last1 = self.dec_norm.forward(b, &f1)?;
        let last2 = self.dec_norm.forward(b, &f2)?;
        run.trace.push(|| "view1.dec_norm".into(), &last1);
        run.trace.push(|| "view2.dec_norm".into(), &last2);
        hooks1.push(last1);
        hooks2.push(last2);
        run.lap("decoder", b)?;

        let mut raws = Vec::with_capacity(2);
        for (i, (head, hooks, grid)) in [(&self.head1, &hooks1, grid1), (&self.head2, &hooks2, grid2)].into_iter().enumerate() {
            let refs: Vec<&B::Tensor> = hooks.iter().collect();
            let raw = match head {
                Head::Dpt(h) => h.forward(b, &refs, grid, &format!("dpt{}", i + 1), &mut run.trace)?,
                Head::Linear(h) => h.forward(b, refs[refs.len() - 1], grid)?,
            };
            raws.push(b.download(&raw)?);
            run.advance(&format!("head {}", i + 1))?;
            run.lap(&format!("head{}", i + 1), b)?;
        }
        let (mut dyn1, mut dyn2) = (None, None);
        if let Some(h) = &self.dyn_head {
            let mut off = Trace::new(false);
            for (out, hooks, grid) in [(&mut dyn1, &hooks1, grid1), (&mut dyn2, &hooks2, grid2)] {
                let refs: Vec<&B::Tensor> = hooks.iter().collect();
                *out = Some(b.download(&h.forward(b, &refs, grid, "dyn", &mut off)?)?);
                run.advance("dynamic-mask head")?;
            }
            run.lap("dyn_head", b)?;
        }
        let mut items = Vec::with_capacity(run.trace.items.len());
        for (name, t) in &run.trace.items {
            let mut host = b.download(t)?;
            host.shape.insert(0, 1);
            items.push((name.clone(), host));
        }
        let raw2 = raws.pop().expect("two heads ran");
        let raw1 = raws.pop().expect("two heads ran");
        Ok(ForwardOutput {
            raw1,
            raw2,
            dyn1,
            dyn2,
            attention: run.keep_attention.then_some(CrossAttention { heads: c.dec_num_heads, layers: attn_layers }),
            trace: items,
            stage_seconds: run.stage_seconds,
        })
    }
}

/// The bookkeeping of one forward pass: progress steps, cancel, trace, stage times.
type StageProgress<'a> = &'a (dyn Fn(&str, f32) + Sync);

struct Run<'a, B: Backend> {
    total_steps: f32,
    step: f32,
    progress: Option<StageProgress<'a>>,
    cancel: Option<&'a AtomicBool>,
    keep_attention: bool,
    key_mask: Option<&'a KeyMask>,
    time_stages: bool,
    trace: Trace<B::Tensor>,
    stage_seconds: Vec<(String, f64)>,
    clock: Instant,
}

impl<'a, B: Backend> Run<'a, B> {
    fn new(total_steps: f32, opts: &ForwardOptions<'a>) -> Self {
        Self {
            total_steps,
            step: 0.0,
            progress: opts.progress,
            cancel: opts.cancel,
            keep_attention: opts.keep_attention,
            key_mask: opts.key_mask,
            time_stages: opts.time_stages,
            trace: Trace::new(opts.trace),
            stage_seconds: Vec::new(),
            clock: Instant::now(),
        }
    }

    fn advance(&mut self, stage: &str) -> Result<()> {
        if self.cancel.is_some_and(|f| f.load(Ordering::Relaxed)) {
            return Err(Error::Cancelled);
        }
        self.step += 1.0;
        if let Some(cb) = self.progress {
            cb(stage, self.step / self.total_steps);
        }
        Ok(())
    }

    fn lap(&mut self, name: &str, b: &B) -> Result<()> {
        if self.time_stages {
            b.sync()?;
            self.stage_seconds.push((name.to_string(), self.clock.elapsed().as_secs_f64()));
            self.clock = Instant::now();
        }
        Ok(())
    }
}

/// Keys real checkpoints carry that inference never reads.
fn is_known_unused(key: &str) -> bool {
    key == "mask_token" || key.contains(".dpt.scratch.refinenet4.resConfUnit1.") || key.contains(".dpt.scratch.layer_rn.")
}

fn grid_of(img: &HostTensor, p: usize, what: &str) -> Result<(usize, usize)> {
    let [1, 3, h, w] = img.shape[..] else {
        return Err(Error::invalid(format!("{what}: image tensor has shape {:?}, expected [1, 3, H, W]", img.shape)));
    };
    if h == 0 || w == 0 || h % p != 0 || w % p != 0 {
        return Err(Error::invalid(format!("{what}: image is {w}×{h} pixels, which is not a positive multiple of the patch size {p}")));
    }
    Ok((h / p, w / p))
}

fn validate(c: &ModelConfig) -> Result<()> {
    if c.output_mode != "pts3d" {
        return Err(Error::Config(format!("output_mode `{}` is not supported (only `pts3d`)", c.output_mode)));
    }
    if c.patch_size == 0 || c.enc_depth == 0 || c.dec_depth == 0 {
        return Err(Error::Config("patch_size, enc_depth and dec_depth must be positive".into()));
    }
    rope::check_head_dim("encoder", c.enc_embed_dim, c.enc_num_heads)?;
    rope::check_head_dim("decoder", c.dec_embed_dim, c.dec_num_heads)?;
    if let crate::config::DepthMode::Exp { vmin, vmax } = c.depth_mode
        && (vmin != f64::NEG_INFINITY || vmax != f64::INFINITY)
    {
        return Err(Error::Config("bounded depth_mode is not supported (upstream asserts no bounds)".into()));
    }
    Ok(())
}

/// Number of multiply-adds ×2 of one pair, for GFLOP/s reports: `(encoder, decoder, heads)`.
pub fn flops(c: &ModelConfig, dpt_dims: Option<([usize; 4], usize, usize, usize)>, grid: (usize, usize)) -> (f64, f64, f64) {
    let n = (grid.0 * grid.1) as f64;
    let p = c.patch_size as f64;
    let lin = |k: f64, m: f64| 2.0 * n * k * m;
    let attn = |d: f64| 2.0 * 2.0 * n * n * d; // q·kᵀ and p·v
    let (ce, cd) = (c.enc_embed_dim as f64, c.dec_embed_dim as f64);
    let r = c.mlp_ratio;
    let enc_block = lin(ce, 3.0 * ce) + attn(ce) + lin(ce, ce) + 2.0 * lin(ce, r * ce);
    let encoder = 2.0 * (lin(3.0 * p * p, ce) + c.enc_depth as f64 * enc_block);
    let dec_block = lin(cd, 3.0 * cd) + attn(cd) + lin(cd, cd) + 4.0 * lin(cd, cd) + attn(cd) + 2.0 * lin(cd, r * cd);
    let decoder = 2.0 * (lin(ce, cd) + c.dec_depth as f64 * dec_block);
    let heads = match (&c.head_type, dpt_dims) {
        (HeadType::Linear, _) => 2.0 * lin(cd, 4.0 * p * p),
        (HeadType::Dpt, dims) => {
            let (ld, f, mid, last) = dims.unwrap_or(([96, 192, 384, 768], 256, 128, 128));
            let (hp, wp) = (grid.0 as f64, grid.1 as f64);
            let conv = |cin: f64, cout: f64, k: f64, h: f64, w: f64| 2.0 * cin * cout * k * k * h * w;
            let ld = ld.map(|v| v as f64);
            let (f, mid, last) = (f as f64, mid as f64, last as f64);
            let sizes = [(4.0 * hp, 4.0 * wp), (2.0 * hp, 2.0 * wp), (hp, wp), ((hp / 2.0).ceil(), (wp / 2.0).ceil())];
            let mut t = 0.0;
            t += conv(ce, ld[0], 1.0, hp, wp) + conv(ld[0], ld[0], 4.0, hp, wp);
            t += conv(cd, ld[1], 1.0, hp, wp) + conv(ld[1], ld[1], 2.0, hp, wp);
            t += conv(cd, ld[2], 1.0, hp, wp);
            t += conv(cd, ld[3], 1.0, hp, wp) + conv(ld[3], ld[3], 3.0, sizes[3].0, sizes[3].1);
            for k in 0..4 {
                t += conv(ld[k], f, 3.0, sizes[k].0, sizes[k].1);
            }
            // refinenet4..1: RCUs at the input size, out_conv at twice it.
            for (k, &(h, w)) in sizes.iter().enumerate() {
                let rcus = if k == 3 { 1.0 } else { 2.0 };
                t += rcus * 2.0 * conv(f, f, 3.0, h, w) + conv(f, f, 1.0, 2.0 * h, 2.0 * w);
            }
            let (h2, w2) = (8.0 * hp, 8.0 * wp);
            t += conv(f, mid, 3.0, h2, w2) + conv(mid, last, 3.0, 2.0 * h2, 2.0 * w2) + conv(last, 4.0, 1.0, 2.0 * h2, 2.0 * w2);
            2.0 * t
        }
    };
    (encoder, decoder, heads)
}
