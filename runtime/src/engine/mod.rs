//! The engine: a bundle's three tract graphs plus the ring buffers that carry the inference state
//! from tick to tick, with exactly the semantics of `dynamind_firmware_config::model` (module docs).
//!
//! Start-up does all the fallible, allocating work: read the manifest, check every graph file's
//! SHA-256 and its inputs/outputs against `ModelSpec::expected_io`, load each graph in tract with
//! fixed input facts, optimise once and keep one `SimpleState` per graph. Each graph's input tensors
//! are allocated once and written in place every tick from the rings; [`Engine::step`] then does no
//! heap allocation of its own (what tract allocates inside a run is counted separately, see
//! [`crate::alloc_probe`]).

mod ring;

pub use ring::Ring;

use crate::alloc_probe::tract_scope;
use dynamind_firmware_config::MAX_JOINTS;
use dynamind_firmware_config::instruction;
use dynamind_firmware_config::model::{
    DType, FUSION_EPS, GraphEntry, GraphRole, Manifest, ModelSpec, Precision, TensorInfo, Variant,
    Weighting, io,
};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;
use tract_onnx::prelude::*;

/// Why a bundle could not be loaded or a graph could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EngineError {
    /// The manifest is missing or malformed.
    #[error("{0}")]
    Manifest(#[from] dynamind_firmware_config::model::ManifestError),
    /// The bundle does not fit what this runtime can run.
    #[error("bundle {bundle}: {message}")]
    Bundle {
        /// The bundle directory.
        bundle: PathBuf,
        /// What is wrong and how to fix it.
        message: String,
    },
    /// A graph file could not be read.
    #[error("{file}: {source}")]
    Io {
        /// The file.
        file: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// tract refused a graph at load time or failed while running it.
    #[error("{graph} graph: {message}")]
    Tract {
        /// Which graph.
        graph: &'static str,
        /// tract's error chain.
        message: String,
    },
    /// The image passed to [`Engine::step`] has the wrong size.
    #[error("image has {got} bytes, the model needs {want} (u8 RGB [3, H, W])")]
    ImageSize {
        /// Bytes given.
        got: usize,
        /// Bytes needed.
        want: usize,
    },
}

fn role_name(role: GraphRole) -> &'static str {
    match role {
        GraphRole::Frame => "frame",
        GraphRole::Reason => "reason",
        GraphRole::Act => "act",
    }
}

/// Where the goal token of the current tick came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GoalSource {
    /// The reason graph ran this tick.
    Reasoned,
    /// The goal predicted at an earlier tick (no window closed).
    Held,
    /// The instruction embedding (language-goal variant).
    Instruction,
    /// Zeros (behaviour-cloning variant).
    Zeros,
}

impl GoalSource {
    /// Lower-case name for traces.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Reasoned => "reasoned",
            Self::Held => "held",
            Self::Instruction => "instruction",
            Self::Zeros => "zeros",
        }
    }
}

/// What happened inside the last [`Engine::step`] (for traces and reports).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepInfo {
    /// Tick index since the last reset.
    pub tick: u64,
    /// The FrameScorer's weight for this frame (1.0 under equal weighting).
    pub score: f32,
    /// True if a fusion window closed at this tick.
    pub window_closed: bool,
    /// Windows held in the dynamics ring.
    pub windows: usize,
    /// L2 norm of the goal token used by the act graph.
    pub goal_norm: f32,
    /// Where the goal came from.
    pub goal_source: Option<GoalSource>,
    /// Time in the frame graph (µs).
    pub frame_us: u32,
    /// Time in the reason graph (µs, 0 if it did not run).
    pub reason_us: u32,
    /// Time in the act graph (µs).
    pub act_us: u32,
    /// The raw action (joint targets, gripper logit); only `..action_len` is meaningful.
    pub action: [f32; MAX_JOINTS + 1],
    /// Length of the action.
    pub action_len: usize,
}

/// One loaded graph: the optimised plan, its reused state and its preallocated input tensors.
struct Graph {
    role: GraphRole,
    state: TypedSimpleState,
    /// Input tensors in graph order; shared with tract only during a run.
    inputs: Vec<Arc<Tensor>>,
    /// For each output of `expected_io`, its index in tract's output list.
    output_order: Vec<usize>,
}

impl Graph {
    fn load(bundle: &Path, spec: &ModelSpec, entry: &GraphEntry) -> Result<Self, EngineError> {
        let role = entry.role;
        let name = role_name(role);
        let berr = |message: String| EngineError::Bundle {
            bundle: bundle.to_path_buf(),
            message,
        };
        let (want_in, want_out) = spec.expected_io(role);
        check_io(name, "inputs", &entry.inputs, &want_in).map_err(berr)?;
        check_io(name, "outputs", &entry.outputs, &want_out).map_err(berr)?;

        let file = bundle.join(&entry.file);
        let bytes = std::fs::read(&file).map_err(|source| EngineError::Io {
            file: file.clone(),
            source,
        })?;
        let digest = hex(&Sha256::digest(&bytes));
        if !digest.eq_ignore_ascii_case(&entry.sha256) {
            return Err(berr(format!(
                "{}: SHA-256 is {digest}, the manifest says {}; the file was changed or truncated — re-export the bundle",
                entry.file, entry.sha256
            )));
        }

        let terr = |e: anyhow::Error| EngineError::Tract {
            graph: name,
            message: format!("{}: {e:#}", entry.file),
        };
        let mut model = tract_onnx::onnx()
            .model_for_read(&mut bytes.as_slice())
            .map_err(terr)?;
        let outlets = model.input_outlets().map_err(terr)?.to_vec();
        if outlets.len() != want_in.len() {
            return Err(berr(format!(
                "{}: the ONNX graph has {} inputs, the spec needs {}",
                entry.file,
                outlets.len(),
                want_in.len()
            )));
        }
        for (i, (outlet, info)) in outlets.iter().zip(&want_in).enumerate() {
            let got = &model.node(outlet.node).name;
            if got != &info.name {
                return Err(berr(format!(
                    "{}: input {i} is named {got:?}, expected {:?}",
                    entry.file, info.name
                )));
            }
            let fact = InferenceFact::dt_shape(datum(info.dtype), info.shape.iter().copied());
            model = model.with_input_fact(i, fact).map_err(terr)?;
        }
        let typed = model.into_optimized().map_err(terr)?;
        let out_outlets = typed.output_outlets().map_err(terr)?.to_vec();
        let mut output_order = Vec::with_capacity(want_out.len());
        for info in &want_out {
            let pos = out_outlets
                .iter()
                .position(|o| {
                    typed.outlet_label(*o).unwrap_or(&typed.node(o.node).name) == info.name
                })
                .ok_or_else(|| berr(format!("{}: no output named {:?}", entry.file, info.name)))?;
            let fact = typed.output_fact(pos).map_err(terr)?;
            let shape: Option<Vec<usize>> = fact.shape.as_concrete().map(<[usize]>::to_vec);
            if shape.as_deref() != Some(info.shape.as_slice())
                || fact.datum_type != f32::datum_type()
            {
                return Err(berr(format!(
                    "{}: output {:?} is {:?}, expected f32 {:?}",
                    entry.file, info.name, fact, info.shape
                )));
            }
            output_order.push(pos);
        }
        let plan = typed.into_runnable().map_err(terr)?;
        let state = TypedSimpleState::new(&plan).map_err(terr)?;
        let inputs = want_in
            .iter()
            .map(|info| Tensor::zero_dt(datum(info.dtype), &info.shape).map(Arc::new))
            .collect::<TractResult<Vec<_>>>()
            .map_err(terr)?;
        Ok(Self {
            role,
            state,
            inputs,
            output_order,
        })
    }

    /// Writes f32 input `i` in place through `fill`.
    fn with_input<R>(
        &mut self,
        i: usize,
        fill: impl FnOnce(&mut [f32]) -> R,
    ) -> Result<R, EngineError> {
        let graph = role_name(self.role);
        // `ok_or_else`: the message is only built (allocated) on the error path.
        let t = Arc::get_mut(&mut self.inputs[i]).ok_or_else(|| EngineError::Tract {
            graph,
            message: "tract kept a reference to an input tensor after the run".into(),
        })?;
        let terr = |e: anyhow::Error| EngineError::Tract {
            graph,
            message: format!("{e:#}"),
        };
        let mut view = t.try_as_plain_ram_mut().map_err(terr)?;
        Ok(fill(view.as_slice_mut::<f32>().map_err(terr)?))
    }

    fn input_u8(&mut self, i: usize) -> Result<&mut [u8], EngineError> {
        let graph = role_name(self.role);
        // `ok_or_else`: the message is only built (allocated) on the error path.
        let t = Arc::get_mut(&mut self.inputs[i]).ok_or_else(|| EngineError::Tract {
            graph,
            message: "tract kept a reference to an input tensor after the run".into(),
        })?;
        Ok(t.as_bytes_mut())
    }

    /// Runs the graph on its input tensors; `outputs(i)` reads output `i` of `expected_io`.
    fn run(&mut self, mut read: impl FnMut(&[&[f32]])) -> Result<(), EngineError> {
        let graph = role_name(self.role);
        let terr = |e: anyhow::Error| EngineError::Tract {
            graph,
            message: format!("{e:#}"),
        };
        // Cloning an Arc into tract's inline TVec (≤ 4 inputs) does not allocate.
        let inputs: TVec<TValue> = self
            .inputs
            .iter()
            .map(|t| TValue::from_const(Arc::clone(t)))
            .collect();
        let outputs = tract_scope(|| self.state.run(inputs)).map_err(terr)?;
        let mut views: [&[f32]; 2] = [&[], &[]];
        for (slot, &pos) in self.output_order.iter().enumerate().take(2) {
            let view = outputs[pos].try_as_plain_ram().map_err(terr)?;
            views[slot] = view.as_slice::<f32>().map_err(terr)?;
        }
        read(&views[..self.output_order.len().min(2)]);
        // Dropping tract's output tensors is tract's work too.
        tract_scope(|| drop(outputs));
        Ok(())
    }
}

fn datum(d: DType) -> DatumType {
    match d {
        DType::U8 => u8::datum_type(),
        DType::I8 => i8::datum_type(),
        DType::F32 => f32::datum_type(),
    }
}

fn check_io(
    graph: &str,
    what: &str,
    got: &[TensorInfo],
    want: &[TensorInfo],
) -> Result<(), String> {
    if got == want {
        return Ok(());
    }
    let fmt = |v: &[TensorInfo]| {
        v.iter()
            .map(|t| format!("{} {:?} {:?}", t.name, t.dtype, t.shape))
            .collect::<Vec<_>>()
            .join(", ")
    };
    Err(format!(
        "manifest {graph}.{what} are [{}], the model spec needs [{}]",
        fmt(got),
        fmt(want)
    ))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The loaded model and its inference state (one episode at a time).
pub struct Engine {
    spec: ModelSpec,
    precision: Precision,
    frame: Graph,
    reason: Option<Graph>,
    act: Graph,
    d: usize,
    a: usize,
    window: usize,
    image_len: usize,
    /// Instruction embedding `q`.
    instruction: Box<[f32]>,
    frames: Ring,
    actions: Ring,
    dynamics: Ring,
    /// Running fusion sums: Σ w·e, Σ w, frames in the open window.
    sum_e: Box<[f32]>,
    sum_w: f32,
    in_window: usize,
    goal: Box<[f32]>,
    action: Box<[f32]>,
    tick: u64,
    info: StepInfo,
}

impl Engine {
    /// Loads and checks the bundle in `dir` (see the module docs for every check).
    pub fn load(dir: &Path) -> Result<Self, EngineError> {
        let manifest = Manifest::read(dir)?;
        let spec = manifest.spec.clone();
        let berr = |message: String| EngineError::Bundle {
            bundle: dir.to_path_buf(),
            message,
        };
        if matches!(spec.weighting, Weighting::Random | Weighting::RandomFrame) {
            return Err(berr(format!(
                "spec.weighting {:?} is a training/eval ablation; the runtime runs only learned or equal weighting",
                spec.weighting
            )));
        }
        let need = |role: GraphRole| {
            manifest
                .graph(role)
                .ok_or_else(|| berr(format!("manifest has no {} graph", role_name(role))))
        };
        let frame = Graph::load(dir, &spec, need(GraphRole::Frame)?)?;
        let act = Graph::load(dir, &spec, need(GraphRole::Act)?)?;
        let reason = match spec.variant {
            Variant::Dynamind => Some(Graph::load(dir, &spec, need(GraphRole::Reason)?)?),
            Variant::Bc | Variant::LanguageGoal => None,
        };
        let d = usize::from(spec.embed_dim);
        let a = spec.action_dim();
        let l = usize::from(spec.context);
        let k = usize::from(spec.max_windows);
        let image_len = 3 * usize::from(spec.image_height) * usize::from(spec.image_width);
        let mut engine = Self {
            precision: manifest.precision,
            frame,
            reason,
            act,
            d,
            a,
            window: usize::from(spec.window),
            image_len,
            instruction: vec![0.0; d].into_boxed_slice(),
            frames: Ring::new(l, d),
            actions: Ring::new(l, a),
            dynamics: Ring::new(k, d),
            sum_e: vec![0.0; d].into_boxed_slice(),
            sum_w: 0.0,
            in_window: 0,
            goal: vec![0.0; d].into_boxed_slice(),
            action: vec![0.0; a].into_boxed_slice(),
            tick: 0,
            info: StepInfo::default(),
            spec,
        };
        engine.reset("")?;
        Ok(engine)
    }

    /// The model spec of the loaded bundle.
    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    /// The bundle's precision.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Bytes of one camera image (u8 RGB, channel-first `[3, H, W]`).
    pub fn image_len(&self) -> usize {
        self.image_len
    }

    /// Width of the action vector (joints + gripper logit).
    pub fn action_dim(&self) -> usize {
        self.a
    }

    /// Starts an episode: clears the rings and sums and encodes `instruction` as `q`.
    pub fn reset(&mut self, instruction: &str) -> Result<(), EngineError> {
        instruction::encode(instruction, &mut self.instruction);
        self.frames.clear();
        self.actions.clear();
        self.dynamics.clear();
        self.sum_e.fill(0.0);
        self.sum_w = 0.0;
        self.in_window = 0;
        self.goal.fill(0.0);
        self.tick = 0;
        if let Some(reason) = &mut self.reason {
            let q = &self.instruction;
            reason.with_input(0, |buf| buf.copy_from_slice(q))?;
        }
        Ok(())
    }

    /// What happened in the last step.
    pub fn info(&self) -> &StepInfo {
        &self.info
    }

    /// One control tick: `image` (u8 RGB `[3, H, W]`) → action (`joints` targets in rad, then the
    /// gripper logit, `> 0` = close). No heap allocation of the engine's own.
    pub fn step(&mut self, image: &[u8]) -> Result<&[f32], EngineError> {
        if image.len() != self.image_len {
            return Err(EngineError::ImageSize {
                got: image.len(),
                want: self.image_len,
            });
        }
        let mut info = StepInfo {
            tick: self.tick,
            ..StepInfo::default()
        };
        let d = self.d;

        // 1. frame → e_t, w_t, straight into a new slot of the frame ring.
        self.frame.input_u8(0)?.copy_from_slice(image);
        let t0 = Instant::now();
        let e_t = self.frames.push();
        let mut score = 0.0;
        self.frame.run(|out| {
            e_t.copy_from_slice(&out[0][..d]);
            score = out[1][0];
        })?;
        info.frame_us = elapsed_us(t0);
        // The action slot of the newest frame holds zeros until the act graph decides it.
        self.actions.push();
        let w = match self.spec.weighting {
            Weighting::Equal => 1.0,
            _ => score,
        };
        info.score = w;

        // 2. fusion (eq. 2) with running sums.
        let e_t = self.frames.newest().unwrap_or(&[]);
        for (s, e) in self.sum_e.iter_mut().zip(e_t) {
            *s += w * e;
        }
        self.sum_w += w;
        self.in_window += 1;
        if self.in_window == self.window {
            let denom = self.sum_w.max(FUSION_EPS);
            let h = self.dynamics.push();
            for (h, s) in h.iter_mut().zip(self.sum_e.iter()) {
                *h = s / denom;
            }
            self.sum_e.fill(0.0);
            self.sum_w = 0.0;
            self.in_window = 0;
            info.window_closed = true;
        }
        info.windows = self.dynamics.len();

        // 3. reason at t = 0 and whenever a window closed.
        info.goal_source = Some(match self.spec.variant {
            Variant::Bc => GoalSource::Zeros,
            Variant::LanguageGoal => {
                self.goal.copy_from_slice(&self.instruction);
                GoalSource::Instruction
            }
            Variant::Dynamind => {
                if self.tick == 0 || info.window_closed {
                    if let Some(reason) = &mut self.reason {
                        let (dyn_in, mask_in) = (1, 2);
                        let t0 = Instant::now();
                        let dynamics = &self.dynamics;
                        reason.with_input(dyn_in, |buf| dynamics.copy_left_aligned(buf, None))?;
                        reason.with_input(mask_in, |mask| fill_mask(mask, dynamics.len()))?;
                        let goal = &mut self.goal;
                        reason.run(|out| goal.copy_from_slice(&out[0][..d]))?;
                        info.reason_us = elapsed_us(t0);
                    }
                    GoalSource::Reasoned
                } else {
                    GoalSource::Held
                }
            }
        });
        info.goal_norm = self.goal.iter().map(|v| v * v).sum::<f32>().sqrt();

        // 4. act on [g, e_0, a_0, …] from the rings.
        let t0 = Instant::now();
        let (goal, frames, actions) = (&self.goal, &self.frames, &self.actions);
        let (goal_in, frames_in, actions_in, mask_in) = (0, 1, 2, 3);
        self.act
            .with_input(goal_in, |buf| buf.copy_from_slice(goal))?;
        self.act
            .with_input(frames_in, |buf| frames.copy_left_aligned(buf, None))?;
        self.act
            .with_input(actions_in, |buf| actions.copy_left_aligned(buf, None))?;
        self.act
            .with_input(mask_in, |mask| fill_mask(mask, frames.len()))?;
        let action = &mut self.action;
        let a = self.a;
        self.act.run(|out| action.copy_from_slice(&out[0][..a]))?;
        info.act_us = elapsed_us(t0);

        // 5. feed the decision back: joint targets as predicted, gripper as 1.0/0.0.
        if let Some(slot) = self.actions.newest_mut() {
            slot.copy_from_slice(&self.action);
            let g = a - 1;
            slot[g] = if self.action[g] > 0.0 { 1.0 } else { 0.0 };
        }
        let n = a.min(MAX_JOINTS + 1);
        info.action[..n].copy_from_slice(&self.action[..n]);
        info.action_len = n;
        self.tick += 1;
        self.info = info;
        Ok(&self.action)
    }
}

/// 1.0 for the first `valid` slots, 0.0 after.
fn fill_mask(mask: &mut [f32], valid: usize) {
    for (i, m) in mask.iter_mut().enumerate() {
        *m = if i < valid { 1.0 } else { 0.0 };
    }
}

fn elapsed_us(t0: Instant) -> u32 {
    u32::try_from(t0.elapsed().as_micros()).unwrap_or(u32::MAX)
}

/// Names of the graph inputs in the order the engine fills them (kept beside the indices above).
pub const INPUT_ORDER: [(&str, &[&str]); 3] = [
    ("frame", &[io::IMAGE]),
    (
        "reason",
        &[io::INSTRUCTION, io::DYNAMICS, io::DYNAMICS_MASK],
    ),
    ("act", &[io::GOAL, io::FRAMES, io::ACTIONS, io::MASK]),
];
