//! What the status area tells the user: errors (something failed) and notes (something to know:
//! a cancelled run, a one-order analysis, the backend `auto` chose). The list is bounded — the
//! oldest go first — a repeat of the latest message counts up instead of adding a line, and each
//! line can be dismissed (or all at once).

use std::collections::VecDeque;

/// The most messages kept.
pub const MAX_MESSAGES: usize = 8;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Level {
    Error,
    Note,
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Message {
    pub level: Level,
    pub text: String,
    /// How many times in a row it came.
    pub count: usize,
}

#[derive(Clone, Debug, Default)]
pub struct Messages {
    items: VecDeque<Message>,
    /// Messages dropped to keep the bound (shown as "n older").
    pub dropped: usize,
}

impl Messages {
    pub fn error(&mut self, text: impl Into<String>) {
        self.push(Level::Error, text.into());
    }

    pub fn note(&mut self, text: impl Into<String>) {
        self.push(Level::Note, text.into());
    }

    fn push(&mut self, level: Level, text: String) {
        if let Some(last) = self.items.back_mut()
            && last.level == level
            && last.text == text
        {
            last.count += 1;
            return;
        }
        self.items.push_back(Message { level, text, count: 1 });
        while self.items.len() > MAX_MESSAGES {
            self.items.pop_front();
            self.dropped += 1;
        }
    }

    pub fn iter(&self) -> impl Iterator<Item = &Message> {
        self.items.iter()
    }

    pub fn errors(&self) -> impl Iterator<Item = &str> {
        self.items.iter().filter(|m| m.level == Level::Error).map(|m| m.text.as_str())
    }

    pub fn notes(&self) -> impl Iterator<Item = &str> {
        self.items.iter().filter(|m| m.level == Level::Note).map(|m| m.text.as_str())
    }

    pub fn has_errors(&self) -> bool {
        self.errors().next().is_some()
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    pub fn dismiss(&mut self, i: usize) {
        self.items.remove(i);
    }

    pub fn clear(&mut self) {
        self.items.clear();
        self.dropped = 0;
    }

    /// The list with a × per line and "dismiss all" (the status area).
    pub fn show(&mut self, ui: &mut egui::Ui) {
        let mut dismiss = None;
        for (i, m) in self.items.iter().enumerate() {
            ui.horizontal_top(|ui| {
                if ui.small_button("×").on_hover_text("dismiss").clicked() {
                    dismiss = Some(i);
                }
                if ui.small_button("copy").on_hover_text("copy to the clipboard").clicked() {
                    ui.ctx().copy_text(m.text.clone());
                }
                let text = if m.count > 1 { format!("{} (×{})", m.text, m.count) } else { m.text.clone() };
                let text = match m.level {
                    Level::Error => egui::RichText::new(text).color(egui::Color32::from_rgb(255, 110, 100)),
                    Level::Note => egui::RichText::new(text).weak(),
                };
                // Wrapped to the window's width: a long message never widens the status area.
                ui.add(egui::Label::new(text).wrap());
            });
        }
        if let Some(i) = dismiss {
            self.dismiss(i);
        }
        if self.items.len() > 1 || self.dropped > 0 {
            ui.horizontal(|ui| {
                if self.dropped > 0 {
                    ui.weak(format!("{} older not shown", self.dropped));
                }
                if ui.small_button("dismiss all").clicked() {
                    self.clear();
                }
            });
        }
    }
}
