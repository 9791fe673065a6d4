//! One bus, several senders: handles that share a [`Bus`] behind a mutex, each with its own tick
//! deadline. The control loop and the heartbeat thread ([`crate::heartbeat`]) each hold one, so
//! both send through the same backend (and the same candump recorder, when it wraps the backend).
//!
//! A send or receive locks the mutex for that one call; the lock is uncontended except when the
//! heartbeat thread sends (every `heartbeat_period_ms`), and locking allocates nothing.

use super::{Bus, BusError, Frame};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

/// A handle on a shared bus; [`SharedBus::handle`] makes another.
pub struct SharedBus<B> {
    inner: Arc<Mutex<B>>,
    /// This handle's deadline, applied to the backend before each of its sends.
    deadline: Option<Instant>,
}

impl<B: Bus> SharedBus<B> {
    /// Shares `bus`; this is the first handle.
    pub fn new(bus: B) -> Self {
        Self {
            inner: Arc::new(Mutex::new(bus)),
            deadline: None,
        }
    }

    /// Another handle on the same bus (no deadline yet).
    pub fn handle(&self) -> Self {
        Self {
            inner: Arc::clone(&self.inner),
            deadline: None,
        }
    }

    fn lock(&self) -> MutexGuard<'_, B> {
        // A holder that panicked mid-call leaves the backend as after a failed call: still usable.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Runs `f` on the bus itself (statistics, the recorder's log), holding the lock.
    pub fn with<R>(&self, f: impl FnOnce(&mut B) -> R) -> R {
        f(&mut self.lock())
    }
}

impl<B: Bus> Bus for SharedBus<B> {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        let mut bus = self.lock();
        // The other handle may have set its own deadline since: this send runs on ours.
        bus.set_tick_deadline(self.deadline);
        bus.send(frame)
    }

    fn recv(&mut self) -> Result<Option<Frame>, BusError> {
        self.lock().recv()
    }

    fn set_tick_deadline(&mut self, deadline: Option<Instant>) {
        self.deadline = deadline;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::virtual_bus::VirtualBus;
    use embedded_can::Frame as _;

    /// Records the deadline each send ran with.
    struct Deadlines(Vec<Option<Instant>>);

    impl Bus for Deadlines {
        fn send(&mut self, _f: &Frame) -> Result<(), BusError> {
            Ok(())
        }
        fn recv(&mut self) -> Result<Option<Frame>, BusError> {
            Ok(None)
        }
        fn set_tick_deadline(&mut self, d: Option<Instant>) {
            self.0.push(d);
        }
    }

    #[test]
    fn each_handle_sends_with_its_own_deadline() {
        let mut a = SharedBus::new(Deadlines(Vec::new()));
        let mut b = a.handle();
        let t = Instant::now();
        a.set_tick_deadline(Some(t));
        let f = Frame::from_raw(1, false, &[]).unwrap();
        b.send(&f).unwrap();
        a.send(&f).unwrap();
        assert_eq!(a.with(|d| d.0.clone()), vec![None, Some(t)]);
    }

    #[test]
    fn frames_from_both_handles_reach_the_peer_in_order() {
        let bus = VirtualBus::new();
        let mut peer = bus.endpoint();
        let mut a = SharedBus::new(bus.endpoint());
        let mut b = a.handle();
        for i in 0..4u8 {
            let h = if i % 2 == 0 { &mut a } else { &mut b };
            h.send(&Frame::from_raw(0x100 + u32::from(i), false, &[i]).unwrap())
                .unwrap();
        }
        let ids: Vec<u32> = std::iter::from_fn(|| peer.recv().unwrap())
            .map(|f| f.raw_id())
            .collect();
        assert_eq!(ids, vec![0x100, 0x101, 0x102, 0x103]);
        peer.send(&Frame::from_raw(0x181, false, &[9]).unwrap())
            .unwrap();
        assert_eq!(b.recv().unwrap().map(|f| f.data()[0]), Some(9));
        assert!(
            a.recv().unwrap().is_none(),
            "one receive queue behind both handles"
        );
    }
}
