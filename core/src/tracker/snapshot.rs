//! Checkpoints of trackers: everything a [`Tracker`] carries from one frame to the next, as
//! plain serialisable data, so that a restarted server continues each track where it was
//! instead of re-converging from the initial state.
//!
//! [`TrackerSet::snapshot`] takes the state of every tag (sorted by tag, so the same state
//! always gives the same bytes) together with the anchors its per-anchor memories are indexed
//! by; [`TrackerSet::restore`] puts it back under the current layout, following each anchor
//! by id as a layout change does. What is not state is left out: the layout itself (the
//! restoring side has its own), the profile index (re-matched, from the id and the registry kind the restoring set knows;
//! a filter the re-matched profile's model does not fit starts again) and scratch buffers.
//! Restoring a snapshot and feeding the frames that followed gives exactly the estimates of
//! an uninterrupted run (tested bit for bit below), which is what lets the server re-derive
//! positions from its frame journal after a crash.
//!
//! Frames in the reorder buffer travel in their fixed JSON form (`Frame` has no derived
//! `Deserialize`: its parser is the hand-written one every other input goes through).

use std::collections::VecDeque;
use std::sync::Arc;

use belfry_proto::api::Status;
use belfry_proto::{AnchorId, Frame, TagId};
use serde::{Deserialize, Serialize};

use super::{AnyEkf, Layout, OdoAccum, OpenEpoch, Tracker, TrackerSet, TrackerStats};
use crate::Vector3;

/// Why a snapshot could not be restored.
#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    /// A buffered frame's JSON no longer parses (the snapshot was not written by this code).
    #[error("tag {tag}: buffered frame {index}: {reason}")]
    Frame {
        /// The tag.
        tag: TagId,
        /// The frame's place in the buffer.
        index: usize,
        /// The parser's message.
        reason: String,
    },
    /// A per-anchor memory refers to an anchor index the snapshot does not list.
    #[error("tag {tag}: anchor index {index} out of the snapshot's {count} anchors")]
    AnchorIndex {
        /// The tag.
        tag: TagId,
        /// The index.
        index: usize,
        /// The number of anchors listed.
        count: usize,
    },
}

/// The state of many trackers and the anchors their per-anchor memories refer to.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrackerSetSnapshot {
    /// The layout's anchors at snapshot time, by index: id and position.
    anchors: Vec<(AnchorId, [f64; 3])>,
    /// One entry per tag, sorted by tag.
    trackers: Vec<TrackerState>,
}

impl TrackerSetSnapshot {
    /// The number of tags in the snapshot.
    #[must_use]
    pub fn len(&self) -> usize {
        self.trackers.len()
    }

    /// Whether the snapshot holds no tag.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.trackers.is_empty()
    }
}

/// One tracker's state; the fields are those of [`Tracker`] that outlive a frame.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrackerState {
    tag: TagId,
    filter: Option<AnyEkf>,
    /// Buffered frames, in their JSON form.
    buffer: Vec<String>,
    max_t_seen: f64,
    released_t: f64,
    open: Option<OpenEpoch>,
    odo_current: OdoAccum,
    odo_next: OdoAccum,
    last_odom_t: Option<f64>,
    last_epoch_t: Option<f64>,
    previous: Vec<Option<(f64, f64)>>,
    nlos_posterior: Vec<Option<(f64, f64)>>,
    walk_heading: Option<(f64, f64)>,
    nis_avg: f64,
    /// Absent from checkpoints written before the mirror watch: no evidence yet.
    #[serde(default)]
    mirror_evidence: f64,
    last_measured_t: Option<f64>,
    scale_factor: Option<f64>,
    status: Status,
    stats: TrackerStats,
}

impl Tracker {
    fn state(&self) -> TrackerState {
        TrackerState {
            tag: self.tag.clone(),
            filter: self.filter.clone(),
            buffer: self.buffer.iter().map(Frame::to_json).collect(),
            max_t_seen: self.max_t_seen,
            released_t: self.released_t,
            open: self.open.clone(),
            odo_current: self.odo_current,
            odo_next: self.odo_next,
            last_odom_t: self.last_odom_t,
            last_epoch_t: self.last_epoch_t,
            previous: self.previous.clone(),
            nlos_posterior: self.nlos_posterior.clone(),
            walk_heading: self.walk_heading,
            nis_avg: self.nis_avg,
            mirror_evidence: self.mirror_evidence,
            last_measured_t: self.last_measured_t,
            scale_factor: self.scale_factor,
            status: self.status,
            stats: self.stats,
        }
    }

    /// A tracker under `layout` in `state`, whose anchor indices refer to `anchors`.
    fn from_state(
        state: TrackerState,
        layout: Arc<Layout>,
        anchors: &[(AnchorId, [f64; 3])],
        kind: Option<&str>,
    ) -> Result<Self, SnapshotError> {
        let count = anchors.len();
        let bad_index = |index: usize| SnapshotError::AnchorIndex {
            tag: state.tag.clone(),
            index,
            count,
        };
        if state.previous.len() > count || state.nlos_posterior.len() > count {
            return Err(bad_index(
                state.previous.len().max(state.nlos_posterior.len()) - 1,
            ));
        }
        if let Some(i) = state
            .open
            .as_ref()
            .and_then(|o| o.ranges.iter().map(|r| r.0).find(|&i| i >= count))
        {
            return Err(bad_index(i));
        }
        let buffer = state
            .buffer
            .iter()
            .enumerate()
            .map(|(index, json)| {
                Frame::from_json(json).map_err(|e| SnapshotError::Frame {
                    tag: state.tag.clone(),
                    index,
                    reason: e.to_string(),
                })
            })
            .collect::<Result<VecDeque<Frame>, _>>()?;
        let mut tr = Tracker::with_kind(state.tag, layout, kind);
        tr.filter = state.filter;
        tr.buffer = buffer;
        tr.max_t_seen = state.max_t_seen;
        tr.released_t = state.released_t;
        tr.open = state.open;
        tr.odo_current = state.odo_current;
        tr.odo_next = state.odo_next;
        tr.last_odom_t = state.last_odom_t;
        tr.last_epoch_t = state.last_epoch_t;
        tr.previous = state.previous;
        tr.nlos_posterior = state.nlos_posterior;
        // Short vectors (fewer anchors than listed) are padded so that every index is valid.
        tr.previous.resize(count, None);
        tr.nlos_posterior.resize(count, None);
        tr.walk_heading = state.walk_heading;
        tr.nis_avg = state.nis_avg;
        tr.mirror_evidence = state.mirror_evidence;
        tr.last_measured_t = state.last_measured_t;
        tr.scale_factor = state.scale_factor;
        tr.status = state.status;
        tr.stats = state.stats;
        tr.remap_anchors(|i| {
            let (id, p) = &anchors[i];
            (id.as_str(), Vector3::new(p[0], p[1], p[2]))
        });
        // The profile may have changed while the server was down (a kind set, a file
        // edited): a filter of another model starts again.
        tr.rematch_profile();
        Ok(tr)
    }
}

impl TrackerSet {
    /// The state of every tracker, sorted by tag.
    #[must_use]
    pub fn snapshot(&self) -> TrackerSetSnapshot {
        let mut trackers: Vec<TrackerState> = self.trackers.values().map(Tracker::state).collect();
        trackers.sort_by(|a, b| a.tag.cmp(&b.tag));
        let layout = &self.layout;
        let anchors = (0..layout.anchor_count())
            .map(|i| {
                let p = layout.anchors[i].position;
                (layout.anchor(i).id.clone(), [p[0], p[1], p[2]])
            })
            .collect();
        TrackerSetSnapshot { anchors, trackers }
    }

    /// Puts the trackers of `snapshot` whose tag `keep` accepts into this set (replacing a
    /// tracker of the same tag), under this set's layout. Returns how many were restored.
    ///
    /// # Errors
    /// A tracker's state does not fit its snapshot (see [`SnapshotError`]); nothing of that
    /// snapshot is restored then.
    pub fn restore(
        &mut self,
        snapshot: TrackerSetSnapshot,
        keep: impl Fn(&TagId) -> bool,
    ) -> Result<usize, SnapshotError> {
        let restored = snapshot
            .trackers
            .into_iter()
            .filter(|s| keep(&s.tag))
            .map(|s| {
                let kind = self.kinds.get(&s.tag).map(String::as_str);
                Tracker::from_state(s, Arc::clone(&self.layout), &snapshot.anchors, kind)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let n = restored.len();
        for tr in restored {
            self.trackers.insert(tr.tag.clone(), tr);
        }
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use belfry_proto::api::Estimate;

    use super::*;
    use crate::config::Facility;
    use crate::sim::{Event, Scenario, Simulator};

    /// The first `seconds` of a shipped scenario's frames.
    fn frames(scenario: &str, seconds: f64) -> (Facility, Vec<Frame>) {
        let text = std::fs::read_to_string(format!(
            "{}/../scenarios/{scenario}",
            env!("CARGO_MANIFEST_DIR")
        ))
        .unwrap();
        let sc = Scenario::from_toml(&text).unwrap();
        let mut sim = Simulator::new(&sc, Some(1)).unwrap();
        let end = sim.start_t() + seconds;
        let mut frames = Vec::new();
        while let Some(e) = sim.next_event() {
            if e.t() >= end {
                break;
            }
            if let Event::Frame(f) = e {
                frames.push(f);
            }
        }
        (sc.facility, frames)
    }

    fn run(set: &mut TrackerSet, frames: &[Frame], out: &mut Vec<Estimate>) {
        for f in frames {
            set.push(f.clone(), out);
        }
    }

    fn bits(e: &[Estimate]) -> Vec<String> {
        // The JSON form carries every field; floats print exactly (shortest round trip).
        e.iter()
            .map(|e| serde_json::to_string(e).unwrap())
            .collect()
    }

    /// Stopping anywhere, snapshotting through JSON and restoring into a fresh set gives the
    /// uninterrupted run's estimates bit for bit: the basis of re-deriving positions after a
    /// crash. Each scenario exercises other state: the warehouse has odometry, constant
    /// velocity and the hypotheses' NLOS memory; the CSS floor the scale factor; the
    /// ultrasonic room ETOA's memory.
    #[test]
    fn a_restored_set_continues_exactly_like_an_uninterrupted_one() {
        for (scenario, seconds) in [
            ("warehouse.toml", 40.0),
            ("css-floor.toml", 40.0),
            ("ultrasonic-room.toml", 40.0),
        ] {
            let (facility, frames) = frames(scenario, seconds);
            let layout = Arc::new(Layout::new(&facility));
            let mut whole = TrackerSet::new(Arc::clone(&layout));
            let mut expected = Vec::new();
            run(&mut whole, &frames, &mut expected);
            whole.flush(&mut expected);

            for cut in [frames.len() / 3, frames.len() / 2 + 7] {
                let mut first = TrackerSet::new(Arc::clone(&layout));
                let mut got = Vec::new();
                run(&mut first, &frames[..cut], &mut got);
                let json = serde_json::to_string(&first.snapshot()).unwrap();
                drop(first);
                let snap: TrackerSetSnapshot = serde_json::from_str(&json).unwrap();
                assert!(!snap.is_empty());
                let mut second = TrackerSet::new(Arc::clone(&layout));
                assert_eq!(
                    second.restore(snap, |_| true).unwrap(),
                    second.trackers.len()
                );
                run(&mut second, &frames[cut..], &mut got);
                second.flush(&mut got);
                assert_eq!(expected.len(), got.len(), "{scenario} cut {cut}");
                assert!(
                    bits(&expected) == bits(&got),
                    "{scenario} cut {cut}: estimates differ"
                );
                assert_eq!(
                    whole.stats(),
                    second.stats(),
                    "{scenario}: counters continue"
                );
            }
        }
    }

    /// A snapshot split by tag over several sets (another worker count after a restart)
    /// restores every tag exactly once.
    #[test]
    fn a_snapshot_restores_into_shards_by_tag() {
        let (facility, frames) = frames("warehouse.toml", 5.0);
        let layout = Arc::new(Layout::new(&facility));
        let mut set = TrackerSet::new(Arc::clone(&layout));
        let mut out = Vec::new();
        run(&mut set, &frames, &mut out);
        let snap = set.snapshot();
        let tags = snap.len();
        assert!(tags > 10, "{tags}");
        let mut shards: Vec<TrackerSet> = (0..3)
            .map(|_| TrackerSet::new(Arc::clone(&layout)))
            .collect();
        let mut total = 0;
        for (i, shard) in shards.iter_mut().enumerate() {
            total += shard
                .restore(snap.clone(), |t| t.as_str().len() % 3 == i)
                .unwrap();
        }
        assert_eq!(total, tags);
        let back: usize = shards.iter().map(|s| s.trackers.len()).sum();
        assert_eq!(back, tags);
    }

    /// The memories follow their anchors by id: restored under a layout with the anchors in
    /// another order, a tracker holds the same per-anchor values at the new indices, and a
    /// moved anchor's memory is forgotten.
    #[test]
    fn memories_follow_anchors_by_id_across_a_changed_layout() {
        let (facility, frames) = frames("ultrasonic-room.toml", 10.0);
        let layout = Arc::new(Layout::new(&facility));
        let mut set = TrackerSet::new(Arc::clone(&layout));
        let mut out = Vec::new();
        run(&mut set, &frames, &mut out);
        let snap = set.snapshot();

        let mut changed = facility.clone();
        changed.anchors.reverse();
        changed.anchors[0].position[0] += 1.0; // the last anchor of the old order moved
        let new_layout = Arc::new(Layout::new(&changed));
        let mut restored = TrackerSet::new(Arc::clone(&new_layout));
        restored.restore(snap, |_| true).unwrap();
        let n = layout.anchor_count();
        for (tag, old) in &set.trackers {
            let new = &restored.trackers[tag];
            for i in 0..n {
                let j = new_layout
                    .anchor_index(layout.anchor(i).id.as_str())
                    .unwrap();
                if i == n - 1 {
                    assert_eq!(new.previous[j], None, "moved anchor forgotten");
                } else {
                    assert_eq!(new.previous[j], old.previous[i], "{tag} anchor {i}");
                }
            }
            assert!(old.previous[..n - 1].iter().any(Option::is_some), "{tag}");
        }
    }

    #[test]
    fn a_state_with_an_index_beyond_its_anchors_is_refused() {
        let (facility, frames) = frames("ultrasonic-room.toml", 2.0);
        let layout = Arc::new(Layout::new(&facility));
        let mut set = TrackerSet::new(Arc::clone(&layout));
        let mut out = Vec::new();
        run(&mut set, &frames, &mut out);
        let mut snap = set.snapshot();
        snap.anchors.truncate(1);
        let e = TrackerSet::new(layout).restore(snap, |_| true).unwrap_err();
        assert!(matches!(e, SnapshotError::AnchorIndex { .. }), "{e}");
    }
}
