//! The model configuration: what `AsymmetricCroCo3DStereo.__init__` takes, read from a `.pth`
//! constructor string or a hub `config.json` (see `checkpoint`). DPT widths are not here:
//! upstream hard-codes them, so the DPT head reads them from its weight shapes.

#[derive(Clone, Debug, PartialEq)]
pub enum HeadType {
    Dpt,
    Linear,
}

/// How the head's raw xyz channels become points (`heads/postprocess.py::reg_dense_depth`).
#[derive(Clone, Debug, PartialEq)]
pub enum DepthMode {
    /// `xyz / d * expm1(d)` with d = ‖xyz‖, clipped to [vmin, vmax].
    Exp { vmin: f64, vmax: f64 },
    Linear,
    Square,
}

/// How the raw confidence channel becomes a confidence (`reg_dense_conf`).
#[derive(Clone, Debug, PartialEq)]
pub enum ConfMode {
    /// `vmin + exp(x)` clipped to `vmax - vmin` above vmin.
    Exp { vmin: f64, vmax: f64 },
    /// `(vmax - vmin) * sigmoid(x) + vmin`.
    Sigmoid { vmin: f64, vmax: f64 },
}

#[derive(Clone, Debug, PartialEq)]
pub struct ModelConfig {
    pub patch_size: usize,
    pub img_size: (usize, usize),
    pub enc_embed_dim: usize,
    pub enc_depth: usize,
    pub enc_num_heads: usize,
    pub dec_embed_dim: usize,
    pub dec_depth: usize,
    pub dec_num_heads: usize,
    pub mlp_ratio: f64,
    pub norm_im2_in_dec: bool,
    pub head_type: HeadType,
    /// Only `pts3d` is supported (all released checkpoints).
    pub output_mode: String,
    pub depth_mode: DepthMode,
    pub conf_mode: ConfMode,
    /// `RoPE100` → 100.0.
    pub rope_base: f32,
    /// After `load_model`'s rewrite this is always `PatchEmbedDust3R`.
    pub patch_embed_cls: String,
    pub landscape_only: bool,
}

impl ModelConfig {
    /// The resolution the checkpoint was trained at, the default `--size`.
    pub fn training_size(&self) -> usize {
        self.img_size.0.max(self.img_size.1)
    }

    /// A short family name such as `512-dpt` or `224-linear`, for info panels and logs.
    pub fn family(&self) -> String {
        let head = match self.head_type {
            HeadType::Dpt => "dpt",
            HeadType::Linear => "linear",
        };
        format!("{}-{head}", self.training_size())
    }

    /// The released `DUSt3R_ViTLarge_BaseDecoder_512_dpt` architecture (used by `bench`).
    pub fn dust3r_512_dpt() -> Self {
        Self {
            patch_size: 16,
            img_size: (512, 512),
            enc_embed_dim: 1024,
            enc_depth: 24,
            enc_num_heads: 16,
            dec_embed_dim: 768,
            dec_depth: 12,
            dec_num_heads: 12,
            mlp_ratio: 4.0,
            norm_im2_in_dec: true,
            head_type: HeadType::Dpt,
            output_mode: "pts3d".into(),
            depth_mode: DepthMode::Exp { vmin: f64::NEG_INFINITY, vmax: f64::INFINITY },
            conf_mode: ConfMode::Exp { vmin: 1.0, vmax: f64::INFINITY },
            rope_base: 100.0,
            patch_embed_cls: "PatchEmbedDust3R".into(),
            landscape_only: false,
        }
    }
}
