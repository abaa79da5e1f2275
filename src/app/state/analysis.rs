//! One pair's dynamic analysis in the app, the same state machine for model A and model B: asked
//! for on the derived lane once per [`AnalysisKey`] (the pair, both orders or one, the slider's
//! confidence threshold), then its outcome taken into the pair's document — shown at the
//! sliders' τ and t, or its error said — with its notes and errors in the messages.

use std::sync::Arc;

use crate::app::document::Document;
use crate::app::messages::Messages;
use crate::app::lane::{Arrival, DerivedLane, Memo};
use crate::dynamic::analysis::AnalyzeParams;
use crate::dynamic::pair_analysis::{AnalysisKey, AnalysisOutcome, DynamicResult, DynamicState, analyse};
use crate::pair::PairModel;
use crate::prediction::Prediction;

pub struct PairAnalysis {
    memo: Memo<AnalysisKey, AnalysisOutcome>,
    /// Whose analysis the messages say it is: `""` (the pair on show) or `"model B: "`.
    who: &'static str,
}

impl PairAnalysis {
    /// `work` names the derived lane's slot; `who` goes before every message.
    pub fn new(work: &'static str, who: &'static str) -> Self {
        Self { memo: Memo::new(work), who }
    }

    /// Ask for the analysis of `scene` (both orders with `reverse`) unless it is there or on its
    /// way; `notes` go first among the result's notes.
    pub fn request(&mut self, lane: &DerivedLane, scene: Arc<PairModel>, reverse: Option<Arc<Prediction>>, notes: Vec<String>, params: AnalyzeParams) {
        let key = Self::key(&scene, reverse.is_some(), &params);
        if !self.wants(&key) {
            return;
        }
        self.memo.request(lane, key, move |cancel| {
            if cancel.is_cancelled() {
                return None;
            }
            Some(analyse(&scene, reverse.as_deref(), notes, &params))
        });
    }

    /// Whether the analysis for `key` is neither there nor on its way.
    pub fn wants(&self, key: &AnalysisKey) -> bool {
        self.memo.key() != Some(key) && self.memo.pending_key() != Some(key)
    }

    /// What [`Self::request`] computes for.
    pub fn key(scene: &PairModel, both_orders: bool, params: &AnalyzeParams) -> AnalysisKey {
        AnalysisKey::new(scene.id, both_orders, params)
    }

    /// Take a finished analysis into `doc` at τ and t: shown when it is still `doc`'s pair's, or
    /// its error as the document's note. True when the document changed.
    pub fn take(&mut self, doc: &mut Document, tau: f32, t: f32, messages: &mut Messages) -> bool {
        let mut changed = false;
        if let Some((_, outcome)) = self.memo.take_fresh() {
            match &*outcome {
                AnalysisOutcome::Done(r) => {
                    for n in &r.notes {
                        messages.note(format!("{}{n}", self.who));
                    }
                    changed = show(doc, r.clone(), tau, t);
                }
                AnalysisOutcome::Failed(e) => {
                    messages.error(format!("{}dynamic analysis: {e}", self.who));
                    doc.set_dynamic_note(Some(format!("The dynamic analysis failed: {e}")));
                    changed = true;
                }
            }
        }
        if self.memo.lost.take().is_some() {
            messages.error(format!("{}dynamic analysis: stopped unexpectedly (see the terminal)", self.who));
        }
        changed
    }

    pub fn busy(&self) -> bool {
        self.memo.busy()
    }

    /// Take `a` when it is this analysis's ([`Memo::offer`]).
    pub fn offer(&mut self, a: Arrival) -> Option<Arrival> {
        self.memo.offer(a)
    }

    /// Forget the analysis and drop any on its way.
    pub fn clear(&mut self) {
        self.memo.clear();
    }

    /// Stop the analysis on its way; returns what it was for.
    pub fn cancel(&mut self) -> Option<AnalysisKey> {
        let key = self.memo.pending_key().copied();
        self.memo.cancel();
        key
    }

    /// What the analysis on its way is for.
    pub fn pending_key(&self) -> Option<&AnalysisKey> {
        self.memo.pending_key()
    }
}

/// Show `result` in `doc` at τ and t when it belongs to `doc`'s pair (false otherwise: an
/// analysis of a pair no longer on show).
pub fn show(doc: &mut Document, result: Arc<DynamicResult>, tau: f32, t: f32) -> bool {
    match doc.pair_mut() {
        Some(p) if p.scene.id == result.scene => {
            p.dynamic = Some(DynamicState::new(result, tau, t));
            p.dynamic_note = None;
            true
        }
        _ => false,
    }
}
