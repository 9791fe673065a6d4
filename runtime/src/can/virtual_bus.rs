//! An in-process CAN bus: every frame one endpoint sends reaches every other endpoint, in order.
//!
//! Used by the demo (runtime ↔ sim firmware) and the control-loop tests. Each endpoint's receive
//! queue has a fixed capacity chosen at creation and never grows, so sending and receiving do not
//! allocate; a frame that finds a full queue is dropped for that endpoint and counted, as a real
//! controller's receive overrun would be. Faults can be injected to exercise the loop's handling of
//! bus-off, a full TX queue or a downed interface.

use super::{Bus, BusError, BusErrorKind, Frame};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

/// Receive queue length of each endpoint unless chosen otherwise.
pub const DEFAULT_QUEUE_LEN: usize = 256;

#[derive(Debug)]
struct Port {
    rx: VecDeque<Frame>,
    capacity: usize,
    overruns: u64,
    /// A fault that makes this endpoint's `send` fail until cleared.
    send_fault: Option<BusErrorKind>,
}

#[derive(Debug, Default)]
struct Medium {
    ports: Vec<Port>,
    delivered: u64,
}

/// The shared medium; create endpoints with [`VirtualBus::endpoint`].
#[derive(Debug, Clone, Default)]
pub struct VirtualBus {
    medium: Arc<Mutex<Medium>>,
}

/// One node on a [`VirtualBus`]; implements [`Bus`].
#[derive(Debug)]
pub struct Endpoint {
    medium: Arc<Mutex<Medium>>,
    index: usize,
}

fn lock(m: &Mutex<Medium>) -> MutexGuard<'_, Medium> {
    // A panic in another endpoint's holder cannot leave the queues inconsistent (each push/pop
    // is one call), so a poisoned lock is still usable.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl VirtualBus {
    /// An empty bus.
    pub fn new() -> Self {
        Self::default()
    }

    /// A new node with the default receive queue length.
    pub fn endpoint(&self) -> Endpoint {
        self.endpoint_with_queue(DEFAULT_QUEUE_LEN)
    }

    /// A new node whose receive queue holds `queue_len` frames.
    pub fn endpoint_with_queue(&self, queue_len: usize) -> Endpoint {
        let mut m = lock(&self.medium);
        m.ports.push(Port {
            rx: VecDeque::with_capacity(queue_len),
            capacity: queue_len,
            overruns: 0,
            send_fault: None,
        });
        Endpoint {
            medium: Arc::clone(&self.medium),
            index: m.ports.len() - 1,
        }
    }

    /// Frames delivered to receivers so far (each receiver counts once).
    pub fn delivered(&self) -> u64 {
        lock(&self.medium).delivered
    }
}

impl Endpoint {
    /// Make this endpoint's sends fail with `kind` (or succeed again with `None`).
    pub fn inject_send_fault(&self, kind: Option<BusErrorKind>) {
        lock(&self.medium).ports[self.index].send_fault = kind;
    }

    /// Frames dropped because this endpoint's receive queue was full.
    pub fn overruns(&self) -> u64 {
        lock(&self.medium).ports[self.index].overruns
    }

    /// Frames waiting in this endpoint's receive queue.
    pub fn pending(&self) -> usize {
        lock(&self.medium).ports[self.index].rx.len()
    }
}

impl Bus for Endpoint {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        let mut m = lock(&self.medium);
        if let Some(kind) = m.ports[self.index].send_fault {
            return Err(BusError::new(kind, "virtual bus: injected fault"));
        }
        let mut delivered = 0;
        for (i, port) in m.ports.iter_mut().enumerate() {
            // Like a raw CAN socket, a node does not receive its own frames.
            if i == self.index {
                continue;
            }
            if port.rx.len() >= port.capacity {
                port.overruns += 1;
            } else {
                port.rx.push_back(*frame);
                delivered += 1;
            }
        }
        m.delivered += delivered;
        Ok(())
    }

    fn recv(&mut self) -> Result<Option<Frame>, BusError> {
        Ok(lock(&self.medium).ports[self.index].rx.pop_front())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f(id: u32, b: u8) -> Frame {
        Frame::from_raw(id, false, &[b]).unwrap()
    }

    #[test]
    fn frames_reach_every_other_endpoint_in_order_but_not_the_sender() {
        let bus = VirtualBus::new();
        let (mut a, mut b, mut c) = (bus.endpoint(), bus.endpoint(), bus.endpoint());
        a.send(&f(0x100, 1)).unwrap();
        a.send(&f(0x101, 2)).unwrap();
        assert_eq!(a.recv().unwrap(), None, "sender must not hear itself");
        for ep in [&mut b, &mut c] {
            assert_eq!(ep.recv().unwrap(), Some(f(0x100, 1)));
            assert_eq!(ep.recv().unwrap(), Some(f(0x101, 2)));
            assert_eq!(ep.recv().unwrap(), None);
        }
        assert_eq!(bus.delivered(), 4);
    }

    #[test]
    fn full_queue_drops_and_counts_instead_of_growing() {
        let bus = VirtualBus::new();
        let mut a = bus.endpoint();
        let mut b = bus.endpoint_with_queue(2);
        for i in 0..5 {
            a.send(&f(0x10, i)).unwrap();
        }
        assert_eq!(b.overruns(), 3);
        assert_eq!(b.recv().unwrap(), Some(f(0x10, 0)));
        assert_eq!(b.recv().unwrap(), Some(f(0x10, 1)));
        assert_eq!(b.recv().unwrap(), None);
    }

    #[test]
    fn injected_fault_fails_sends_with_its_kind() {
        let bus = VirtualBus::new();
        let mut a = bus.endpoint();
        let mut b = bus.endpoint();
        a.inject_send_fault(Some(BusErrorKind::BusOff));
        assert_eq!(a.send(&f(1, 1)).unwrap_err().kind(), BusErrorKind::BusOff);
        assert_eq!(b.recv().unwrap(), None, "a failed send delivers nothing");
        a.inject_send_fault(None);
        a.send(&f(1, 1)).unwrap();
        assert_eq!(b.recv().unwrap(), Some(f(1, 1)));
    }
}
