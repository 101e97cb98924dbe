//! [`TrackerSet`]: the trackers of many tags against one layout, routed by tag.

use std::collections::HashMap;
use std::sync::Arc;

use belfry_proto::api::Estimate;
use belfry_proto::{Frame, TagId};

use super::{Layout, Tracker, TrackerStats};

/// Trackers of many tags against one layout: what `belfryd replay` and each server pipeline
/// worker own.
#[derive(Debug)]
pub struct TrackerSet {
    pub(super) layout: Arc<Layout>,
    pub(super) trackers: HashMap<TagId, Tracker>,
    /// The tags' registry kinds, for profiles matched by kind.
    pub(super) kinds: Arc<HashMap<TagId, String>>,
}

impl TrackerSet {
    /// An empty set against `layout`.
    #[must_use]
    pub fn new(layout: Arc<Layout>) -> Self {
        Self {
            layout,
            trackers: HashMap::new(),
            kinds: Arc::new(HashMap::new()),
        }
    }

    /// Sets the tags' registry kinds (every entry with a kind; a tag not in `kinds` has
    /// none): new trackers take their profile from them, running ones re-match theirs
    /// ([`Tracker::set_kind`]).
    pub fn set_kinds(&mut self, kinds: Arc<HashMap<TagId, String>>) {
        for (tag, tr) in &mut self.trackers {
            tr.set_kind(kinds.get(tag).map(String::as_str));
        }
        self.kinds = kinds;
    }

    /// Routes a frame to its tag's tracker (creating it on first sight).
    pub fn push(&mut self, frame: Frame, out: &mut Vec<Estimate>) {
        if let Some(tr) = self.trackers.get_mut(frame.tag.as_str()) {
            tr.push(frame, out);
        } else {
            let tag = frame.tag.clone();
            let kind = self.kinds.get(&tag).map(String::as_str);
            let mut tr = Tracker::with_kind(tag.clone(), Arc::clone(&self.layout), kind);
            tr.push(frame, out);
            self.trackers.insert(tag, tr);
        }
    }

    /// [`Tracker::advance_to`] for every tag.
    pub fn advance_to(&mut self, t: f64, out: &mut Vec<Estimate>) {
        for tr in self.trackers.values_mut() {
            tr.advance_to(t, out);
        }
    }

    /// [`Tracker::flush`] for every tag, in tag order (deterministic output).
    pub fn flush(&mut self, out: &mut Vec<Estimate>) {
        let mut tags: Vec<&TagId> = self.trackers.keys().collect();
        tags.sort();
        let tags: Vec<TagId> = tags.into_iter().cloned().collect();
        for tag in tags {
            if let Some(tr) = self.trackers.get_mut(&tag) {
                tr.flush(out);
            }
        }
    }

    /// [`Tracker::flush`] for one tag (the server calls it when the tag has fallen silent).
    pub fn flush_tag(&mut self, tag: &str, out: &mut Vec<Estimate>) {
        if let Some(tr) = self.trackers.get_mut(tag) {
            tr.flush(out);
        }
    }

    /// Replaces the layout of every tracker.
    pub fn set_layout(&mut self, layout: Arc<Layout>) {
        for tr in self.trackers.values_mut() {
            tr.set_layout(Arc::clone(&layout));
        }
        self.layout = layout;
    }

    /// The trackers.
    pub fn trackers(&self) -> impl Iterator<Item = &Tracker> {
        self.trackers.values()
    }

    /// The sum of every tracker's counters.
    #[must_use]
    pub fn stats(&self) -> TrackerStats {
        let mut s = TrackerStats::default();
        for tr in self.trackers.values() {
            s.add(&tr.stats);
        }
        s
    }
}
