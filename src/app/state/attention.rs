//! What the attention views derive from the kept q/k, on the derived lane: the received attention of
//! both directions (every layer and head, so the selectors only pick a map) and ZeroCo's flow of
//! view 1 → view 2 (every layer and the mean) scored against the true flow. [`Memo`]s keyed by
//! the scene (and the truth, and the flow's options): cheap for the bundled tiny checkpoint,
//! seconds for ViT-L at 512. Swapped with B's side in compare mode; the options
//! ([`FlowSettings`], in [`super::Settings`]) are shared.

use std::sync::Arc;

use super::AppState;
use crate::app::lane::Memo;
use crate::compare::attn_flow::{FlowOptions, FlowScore, Grid, attention_flow, flow_scores};
use crate::compare::attn_stats::{QuerySample, query_samples};
use crate::compare::received::received;
use crate::pair::{DocId, PairModel};
use crate::prediction::Direction;
use crate::tensor::HostTensor;

/// A derived result, still computing, or why there is none.
pub enum Derived<T> {
    Ready(Arc<T>),
    Computing,
    Unavailable(String),
}

impl<T> Derived<T> {
    /// The result, or a placeholder in `ui` saying that `what` is being computed or why it is not there.
    pub fn ready_or_placeholder(self, ui: &mut egui::Ui, what: &str) -> Option<Arc<T>> {
        match self {
            Derived::Ready(v) => Some(v),
            Derived::Computing => {
                crate::app::widgets::placeholder(ui, &format!("computing the {what}…"));
                None
            }
            Derived::Unavailable(why) => {
                crate::app::widgets::placeholder(ui, &format!("No {what}: {why}."));
                None
            }
        }
    }
}

/// `[layers, heads, keys]` received maps: `[0]` over image 2's tokens (queries in image 1,
/// `dec_blocks`), `[1]` over image 1's (queries in image 2) when the pass kept that branch.
pub type Received = [Option<HostTensor>; 2];

/// ZeroCo's flow of view 1 → view 2 and, with ground truth, its scores.
pub struct AttnFlow {
    /// `[layers + 1, rows, cols, 2]` pixels, the last entry from the layer mean.
    pub flow: HostTensor,
    pub options: FlowOptions,
    /// Without ground truth `None`; else the scores of each entry of `flow` at the query
    /// tokens of image 1 scored (with their true targets), or why none could be.
    pub scored: Option<std::result::Result<(Vec<FlowScore>, Vec<QuerySample>), String>>,
}

/// The attention flow's options as the view sets them (β, reciprocity, sink suppression).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct FlowSettings {
    pub beta: f32,
    pub reciprocity: bool,
    pub sink: bool,
}

impl Default for FlowSettings {
    fn default() -> Self {
        let o = FlowOptions::default();
        Self { beta: o.beta, reciprocity: o.reciprocity, sink: o.sink }
    }
}

impl FlowSettings {
    pub fn options(&self) -> FlowOptions {
        FlowOptions { beta: self.beta, reciprocity: self.reciprocity, sink: self.sink }
    }
}

/// What the attention flow was computed for: the scene, the analysis its truth came with, the
/// options.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlowKey {
    scene: DocId,
    gt: Option<u64>,
    queries: usize,
    options: FlowOptions,
}

type Value<T> = std::result::Result<Arc<T>, String>;

pub struct AttnMaps {
    pub(crate) received: Memo<DocId, Value<Received>>,
    pub(crate) flow: Memo<FlowKey, Value<AttnFlow>>,
}

impl AttnMaps {
    /// Take `a` when it is one of these maps' ([`Memo::offer`]).
    pub(crate) fn offer(&mut self, a: crate::app::lane::Arrival) -> Option<crate::app::lane::Arrival> {
        let a = self.received.offer(a)?;
        self.flow.offer(a)
    }
}

impl Default for AttnMaps {
    fn default() -> Self {
        Self { received: Memo::new("received attention"), flow: Memo::new("attention flow") }
    }
}

/// The token grid of a view.
fn grid(scene: &PairModel, v: usize) -> Grid {
    let (rows, cols) = scene.grid(v);
    Grid { rows, cols, patch: scene.patch }
}

fn status<K: Clone + PartialEq + Send + 'static, T: Send + Sync + 'static>(memo: &Memo<K, Value<T>>, key: &K) -> Derived<T> {
    match (memo.key() == Some(key), memo.value()) {
        (true, Some(v)) => match &**v {
            Ok(r) => Derived::Ready(r.clone()),
            Err(e) => Derived::Unavailable(e.clone()),
        },
        _ => Derived::Computing,
    }
}

fn no_attention(scene: &PairModel) -> Option<String> {
    crate::pair::query::num_layers(&scene.pred).eq(&0).then(|| "this result has no cross-attention (run the network in the app, or `snapshot --model`, to keep it)".to_string())
}

impl AppState {
    /// The pair on show when it has cross-attention, or why the attention views have nothing.
    fn attention_scene(&self) -> std::result::Result<Arc<PairModel>, String> {
        let scene = self.doc.scene().cloned().ok_or("no reconstruction yet")?;
        match no_attention(&scene) {
            Some(why) => Err(why),
            None => Ok(scene),
        }
    }

    /// The received attention of the pair on show as it is now ([`Self::received_maps`] asks for it).
    pub fn received_status(&self) -> Derived<Received> {
        match self.attention_scene() {
            Ok(scene) => status(&self.attn_maps.received, &scene.id),
            Err(why) => Derived::Unavailable(why),
        }
    }

    /// The received attention of the pair on show, asked for when missing.
    pub fn received_maps(&mut self) -> Derived<Received> {
        let scene = match self.attention_scene() {
            Ok(scene) => scene,
            Err(why) => return Derived::Unavailable(why),
        };
        let key = scene.id;
        self.attn_maps.received.request(&self.lane, key, move |cancel| {
            let Some(att) = scene.pred.attention.as_ref() else { return Some(Err("no cross-attention".into())) };
            let flag = cancel.flag();
            let one = |dir| received(att, dir, Some(&flag));
            let r = one(Direction::OneToTwo).and_then(|a| {
                let other = (att.num_queries(Direction::TwoToOne) > 0 && att.num_keys(Direction::TwoToOne) > 0).then(|| one(Direction::TwoToOne)).transpose()?;
                Ok([Some(a), other])
            });
            match r {
                Err(crate::error::Error::Cancelled) => None,
                r => Some(r.map(Arc::new).map_err(|e| e.to_string())),
            }
        });
        self.received_status()
    }

    /// What the attention flow of the pair on show is computed for now.
    fn flow_key(&self, scene: &PairModel) -> FlowKey {
        let gt = self.compare_gt().map(|(id, _)| id);
        FlowKey { scene: scene.id, gt, queries: self.settings.compare.stats_queries, options: self.settings.attn_flow.options() }
    }

    /// The attention flow as it is now ([`Self::attention_flow`] asks for it).
    pub fn attention_flow_status(&self) -> Derived<AttnFlow> {
        match self.attention_scene() {
            Ok(scene) => status(&self.attn_maps.flow, &self.flow_key(&scene)),
            Err(why) => Derived::Unavailable(why),
        }
    }

    /// ZeroCo's attention flow of view 1 → view 2 of the pair on show, scored against the
    /// ground-truth flow when the pair has it; asked for when missing.
    pub fn attention_flow(&mut self) -> Derived<AttnFlow> {
        let scene = match self.attention_scene() {
            Ok(scene) => scene,
            Err(why) => return Derived::Unavailable(why),
        };
        let gt = self.compare_gt().map(|(_, g)| (g.flows[0].clone(), g.occlusion[0].clone()));
        let key = self.flow_key(&scene);
        let (queries, options) = (key.queries, key.options);
        self.attn_maps.flow.request(&self.lane, key, move |cancel| {
            let Some(att) = scene.pred.attention.as_ref() else { return Some(Err("no cross-attention".into())) };
            let flag = cancel.flag();
            let r = attention_flow(att, Direction::OneToTwo, grid(&scene, 0), grid(&scene, 1), &options, Some(&flag)).map(|flow| {
                // A truth that scores nothing (no sample inside image 2) still shows the flow.
                let scored = gt.as_ref().map(|(f, occ)| {
                    let samples = query_samples(scene.sizes[0], scene.sizes[1], scene.patch, f, Some(occ), |_| true, queries).map_err(|e| e.to_string())?;
                    let truth: Vec<(usize, [f32; 2])> = samples.iter().map(|s| (s.token, [s.target[0] - s.pixel[0] as f32, s.target[1] - s.pixel[1] as f32])).collect();
                    Ok((flow_scores(&flow, &truth).map_err(|e| e.to_string())?, samples))
                });
                AttnFlow { flow, options, scored }
            });
            match r {
                Err(crate::error::Error::Cancelled) => None,
                r => Some(r.map(Arc::new).map_err(|e| e.to_string())),
            }
        });
        self.attention_flow_status()
    }

    /// Block until the received maps and/or the attention flow have arrived (snapshots, tests).
    pub fn attention_maps_blocking(&mut self, received: bool, flow: bool) {
        if received {
            self.received_maps();
        }
        if flow {
            self.attention_flow();
        }
        self.settle();
    }
}
