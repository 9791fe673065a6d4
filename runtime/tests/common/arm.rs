//! A scripted arm on the virtual bus for control-loop tests: sends feedback, decodes what the loop
//! sent, plus a scripted policy (a test double; the real engine is covered by engine_parity).
#![allow(dead_code)]

use dynamind_firmware_config::DeviceConfig;
use dynamind_firmware_config::protocol::{
    EStopCommand, EStopRepr, JointFeedbackRepr, MAX_PAYLOAD, Message, Source,
};
use dynamind_runtime::can::virtual_bus::{Endpoint, VirtualBus};
use dynamind_runtime::can::{Bus, Frame};
use dynamind_runtime::control::{Policy, SimClock};
use dynamind_runtime::engine::EngineError;
use std::cell::Cell;
use std::rc::Rc;

pub fn cfg() -> DeviceConfig {
    dynamind_sim::default_config()
}

pub struct Arm {
    pub ep: Endpoint,
}

impl Arm {
    pub fn new(bus: &VirtualBus) -> Self {
        Self { ep: bus.endpoint() }
    }

    pub fn send(&mut self, cfg: &DeviceConfig, msg: Message) {
        let mut buf = [0u8; MAX_PAYLOAD];
        let (id, len) = msg.encode(cfg, &mut buf).unwrap();
        self.ep
            .send(&Frame::from_raw(id, false, &buf[..len]).unwrap())
            .unwrap();
    }

    pub fn feedback(&mut self, cfg: &DeviceConfig, positions_rad: &[f32]) {
        for (i, (j, &p)) in cfg.arm.joints.iter().zip(positions_rad).enumerate() {
            let repr = JointFeedbackRepr {
                position_lsb: j.rad_to_lsb(p),
                velocity_mrad_s: 0,
                sequence: 0,
                status: 1,
            };
            self.send(
                cfg,
                Message::JointFeedback {
                    joint: i as u8,
                    repr,
                },
            );
        }
    }

    pub fn estop(&mut self, cfg: &DeviceConfig, command: EStopCommand) {
        self.send(
            cfg,
            Message::EStop(EStopRepr {
                command,
                source: Source::Operator,
            }),
        );
    }

    /// Everything the loop sent since the last call, decoded.
    pub fn sent(&mut self, cfg: &DeviceConfig) -> Vec<Message> {
        let mut out = Vec::new();
        while let Some(f) = self.ep.recv().unwrap() {
            use embedded_can::Frame as _;
            out.push(Message::decode(cfg, f.raw_id(), f.is_extended(), f.data()).unwrap());
        }
        out
    }
}

/// Joint command positions (rad) and enable flags in a batch of sent messages.
pub fn joint_commands(cfg: &DeviceConfig, msgs: &[Message]) -> Vec<(usize, f32, bool)> {
    msgs.iter()
        .filter_map(|m| match m {
            Message::JointCommand { joint, repr } => {
                let j = &cfg.arm.joints[usize::from(*joint)];
                Some((
                    usize::from(*joint),
                    j.lsb_to_rad(repr.position_lsb),
                    repr.enable,
                ))
            }
            _ => None,
        })
        .collect()
}

/// A policy that plays back actions and can stall the simulated clock to make a tick late.
pub struct Scripted {
    pub actions: Vec<Vec<f32>>,
    pub calls: Rc<Cell<usize>>,
    /// (call index, µs to stall) pairs.
    pub stall: Vec<(usize, u64)>,
    pub clock: SimClock,
    pub on_call: Option<Box<dyn FnMut(usize)>>,
    current: Vec<f32>,
}

impl Scripted {
    pub fn new(actions: Vec<Vec<f32>>, clock: SimClock) -> Self {
        Self {
            actions,
            calls: Rc::new(Cell::new(0)),
            stall: Vec::new(),
            clock,
            on_call: None,
            current: Vec::new(),
        }
    }
}

impl Policy for Scripted {
    fn step(&mut self, _image: &[u8], _last: &[f32]) -> Result<&[f32], EngineError> {
        let n = self.calls.get();
        self.calls.set(n + 1);
        if let Some(f) = &mut self.on_call {
            f(n);
        }
        for &(at, us) in &self.stall {
            if at == n {
                self.clock.advance(us);
            }
        }
        self.current = self.actions[n.min(self.actions.len() - 1)].clone();
        Ok(&self.current)
    }
}
