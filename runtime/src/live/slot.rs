//! The one-frame hand-over between the capture thread and inference.
//!
//! A camera does not wait for a slow model: with [`SlotPolicy::LatestWins`] a new frame replaces
//! the one still waiting (which is counted as dropped), so inference always works on the
//! freshest image and nothing queues up. Files must not lose frames, so [`SlotPolicy::Wait`]
//! makes the producer wait for the slot to empty. Either way at most one frame is held.

use std::sync::{Condvar, Mutex};
use std::time::Duration;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SlotPolicy {
    /// Replace the waiting frame (cameras).
    LatestWins,
    /// Block the producer until the frame is taken (files, pipes).
    Wait,
}

#[derive(Debug, PartialEq, Eq)]
pub enum Put {
    Stored,
    /// Stored, and an older frame that was never taken was thrown away.
    Replaced,
    /// The consumer has gone; the frame was not stored.
    Refused,
}

#[derive(Debug, PartialEq, Eq)]
pub enum Take<T> {
    Item(T),
    /// Nothing arrived within the timeout.
    Empty,
    /// The producer has finished and the slot is empty.
    Closed,
}

struct State<T> {
    item: Option<T>,
    producer_done: bool,
    consumer_gone: bool,
}

pub struct Slot<T> {
    policy: SlotPolicy,
    state: Mutex<State<T>>,
    changed: Condvar,
}

impl<T> Slot<T> {
    pub fn new(policy: SlotPolicy) -> Self {
        Slot {
            policy,
            state: Mutex::new(State { item: None, producer_done: false, consumer_gone: false }),
            changed: Condvar::new(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State<T>> {
        // A panic while holding this lock cannot leave the state half-written (every update is
        // one assignment), so a poisoned lock is still usable.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn put(&self, item: T) -> Put {
        let mut s = self.lock();
        if self.policy == SlotPolicy::Wait {
            while s.item.is_some() && !s.consumer_gone {
                s = self.changed.wait(s).unwrap_or_else(|p| p.into_inner());
            }
        }
        if s.consumer_gone {
            return Put::Refused;
        }
        let replaced = s.item.replace(item).is_some();
        self.changed.notify_all();
        if replaced {
            Put::Replaced
        } else {
            Put::Stored
        }
    }

    pub fn take(&self, timeout: Duration) -> Take<T> {
        let s = self.lock();
        let (mut s, _) = self
            .changed
            .wait_timeout_while(s, timeout, |s| s.item.is_none() && !s.producer_done)
            .unwrap_or_else(|p| p.into_inner());
        match s.item.take() {
            Some(item) => {
                self.changed.notify_all();
                Take::Item(item)
            }
            None if s.producer_done => Take::Closed,
            None => Take::Empty,
        }
    }

    /// The producer will put nothing more.
    pub fn close(&self) {
        self.lock().producer_done = true;
        self.changed.notify_all();
    }

    /// The consumer will take nothing more: a waiting producer is released, later puts refused.
    pub fn shut(&self) {
        let mut s = self.lock();
        s.consumer_gone = true;
        s.item = None;
        self.changed.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn latest_wins_keeps_only_the_newest() {
        let slot = Slot::new(SlotPolicy::LatestWins);
        assert_eq!(slot.put(1), Put::Stored);
        assert_eq!(slot.put(2), Put::Replaced);
        assert_eq!(slot.put(3), Put::Replaced);
        assert_eq!(slot.take(Duration::ZERO), Take::Item(3));
        assert_eq!(slot.take(Duration::from_millis(1)), Take::Empty);
        slot.close();
        assert_eq!(slot.take(Duration::from_secs(5)), Take::Closed);
    }

    #[test]
    fn wait_policy_blocks_the_producer_and_loses_nothing() {
        let slot = Arc::new(Slot::new(SlotPolicy::Wait));
        let producer = {
            let slot = slot.clone();
            std::thread::spawn(move || {
                let outcomes: Vec<Put> = (0..50).map(|i| slot.put(i)).collect();
                slot.close();
                outcomes
            })
        };
        let mut got = Vec::new();
        loop {
            match slot.take(Duration::from_secs(5)) {
                Take::Item(i) => got.push(i),
                Take::Closed => break,
                Take::Empty => panic!("producer stalled"),
            }
        }
        assert_eq!(got, (0..50).collect::<Vec<_>>());
        assert!(producer.join().unwrap().iter().all(|p| *p == Put::Stored));
    }

    #[test]
    fn shutting_releases_a_waiting_producer() {
        let slot = Arc::new(Slot::new(SlotPolicy::Wait));
        assert_eq!(slot.put(1), Put::Stored);
        let producer = {
            let slot = slot.clone();
            std::thread::spawn(move || slot.put(2))
        };
        std::thread::sleep(Duration::from_millis(20));
        slot.shut();
        assert_eq!(producer.join().unwrap(), Put::Refused);
    }
}
