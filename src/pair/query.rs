//! The linked query: a pixel of one view that every view follows. Its 3D point, its
//! correspondence in the other view (nearest 3D point there) and the cross-attention of its
//! token over the other view, for every layer, are computed once per change of query or
//! layer/head choice (a few ms: one `N × C` product per layer).

use serde::{Deserialize, Serialize};

use crate::pair::{PairModel, ViewIdx};
use crate::prediction::{Direction, Prediction};
use crate::render::camera::project;
use crate::render::points::PointStyle;

/// Layer choice; `Layer(l)` counts from 0 (the UI and CLI show l + 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum LayerSel {
    Layer(usize),
    Mean,
}

/// Head choice; `Head(h)` counts from 0.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum HeadSel {
    Head(usize),
    Mean,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Query {
    pub view: ViewIdx,
    /// Pixel at the network's input resolution.
    pub x: usize,
    pub y: usize,
    /// Pinned by a click: hovering no longer moves it.
    pub pinned: bool,
}

/// The attention direction of a query in `view`: its image's queries over the other's keys.
pub fn direction_of(view: ViewIdx) -> Direction {
    if view == 0 { Direction::OneToTwo } else { Direction::TwoToOne }
}

pub fn num_layers(pred: &Prediction) -> usize {
    if let Some(a) = &pred.attention {
        return a.num_layers();
    }
    pred.attn_rows.values().next().map_or(0, |r| r.rows.shape[0])
}

pub fn num_heads(pred: &Prediction) -> usize {
    if let Some(a) = &pred.attention {
        return a.heads;
    }
    pred.attn_rows.values().next().map_or(0, |r| r.rows.shape[1])
}

/// The token whose attention we can show for `token`: itself when q/k were kept, else the
/// nearest (in the grid) of the tokens a file has rows for.
pub fn available_token(scene: &PairModel, dir: Direction, token: usize) -> Option<usize> {
    let pred = &scene.pred;
    if pred.attention.is_some() {
        return Some(token);
    }
    let rows = pred.attn_rows.get(&dir)?;
    let view = if dir == Direction::OneToTwo { 0 } else { 1 };
    let c = scene.token_center(view, token);
    rows.query_idx.iter().copied().min_by(|&a, &b| {
        let (pa, pb) = (scene.token_center(view, a), scene.token_center(view, b));
        let d = |p: [f32; 2]| (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2);
        d(pa).total_cmp(&d(pb))
    })
}

/// One attention row over the other view's tokens.
pub fn attention_row(pred: &Prediction, dir: Direction, layer: usize, head: HeadSel, token: usize) -> Option<Vec<f32>> {
    if let Some(a) = &pred.attention {
        return match head {
            HeadSel::Head(h) => a.row(dir, layer, h, token),
            HeadSel::Mean => a.row_head_mean(dir, layer, token),
        }
        .ok();
    }
    let r = pred.attn_rows.get(&dir)?;
    let qi = r.query_idx.iter().position(|&q| q == token)?;
    let [l, heads, nq, nk] = r.rows.shape[..] else { return None };
    if layer >= l || qi >= nq {
        return None;
    }
    let at = |h: usize| &r.rows.data[((layer * heads + h) * nq + qi) * nk..][..nk];
    match head {
        HeadSel::Head(h) if h < heads => Some(at(h).to_vec()),
        HeadSel::Head(_) => None,
        HeadSel::Mean => {
            let mut acc = vec![0f32; nk];
            for h in 0..heads {
                acc.iter_mut().zip(at(h)).for_each(|(a, v)| *a += v / heads as f32);
            }
            Some(acc)
        }
    }
}

/// The attention of one query token over the other view, for every layer and their mean.
#[derive(Clone, Debug, PartialEq)]
pub struct AttentionMaps {
    pub dir: Direction,
    /// The query token the maps belong to (may differ from the hovered one, see [`available_token`]).
    pub token: usize,
    /// `(rows, cols)` of the key view's token grid.
    pub key_grid: (usize, usize),
    /// Per layer, for the chosen head (or head mean).
    pub layers: Vec<Vec<f32>>,
    /// Mean over layers.
    pub mean: Vec<f32>,
}

impl AttentionMaps {
    pub fn selected(&self, layer: LayerSel) -> &[f32] {
        match layer {
            LayerSel::Layer(l) => self.layers.get(l).map_or(&self.mean[..], |v| &v[..]),
            LayerSel::Mean => &self.mean,
        }
    }
}

pub fn attention_maps(scene: &PairModel, view: ViewIdx, token: usize, head: HeadSel) -> Option<AttentionMaps> {
    let dir = direction_of(view);
    let token = available_token(scene, dir, token)?;
    let n = num_layers(&scene.pred);
    let layers: Vec<Vec<f32>> = (0..n).map(|l| attention_row(&scene.pred, dir, l, head, token)).collect::<Option<_>>()?;
    let nk = layers.first()?.len();
    let key_grid = scene.grid(1 - view);
    if key_grid.0 * key_grid.1 != nk {
        return None;
    }
    let mut mean = vec![0f32; nk];
    for row in &layers {
        mean.iter_mut().zip(row).for_each(|(m, v)| *m += v / n as f32);
    }
    Some(AttentionMaps { dir, token, key_grid, layers, mean })
}

/// Everything derived from the current query.
#[derive(Clone, Debug, PartialEq)]
pub struct QueryResult {
    pub query: Query,
    /// The head choice the attention maps were made with.
    pub head: HeadSel,
    pub point: [f32; 3],
    pub conf: f32,
    /// The other view's pixel whose 3D point is nearest.
    pub corr: Option<[usize; 2]>,
    pub attention: Option<AttentionMaps>,
}

pub fn resolve(scene: &PairModel, q: Query, head: HeadSel) -> QueryResult {
    let point = scene.point(q.view, q.x, q.y);
    let other = 1 - q.view;
    let corr = scene.index[other].nearest(&point).map(|n| {
        let i = n.index;
        let w = scene.sizes[other].0;
        [i % w, i / w]
    });
    let token = scene.token_of(q.view, q.x, q.y);
    QueryResult { query: q, head, point, conf: scene.conf(q.view, q.x, q.y), corr, attention: attention_maps(scene, q.view, token, head) }
}

/// The visible point nearest the cursor within `radius` pixels (front-most among ties),
/// as `(view, x, y)`.
pub fn pick_3d(scene: &PairModel, view_proj: &glam::Mat4, size: [f32; 2], cursor: [f32; 2], radius: f32, style: &PointStyle) -> Option<(ViewIdx, usize, usize)> {
    let mut best: Option<(f32, f32, usize)> = None;
    for (i, p) in scene.cloud.data.iter().enumerate() {
        if !style.confidence.keeps(p.conf) || !style.show_view[p.view() as usize & 1] {
            continue;
        }
        let Some((s, depth)) = project(view_proj, glam::Vec3::from(p.pos), size) else { continue };
        let d2 = (s[0] - cursor[0]).powi(2) + (s[1] - cursor[1]).powi(2);
        if d2 > radius * radius {
            continue;
        }
        if best.is_none_or(|(bd, _, _)| depth < bd) {
            best = Some((depth, d2, i));
        }
    }
    best.map(|(_, _, i)| scene.pixel_of(i))
}
