//! The engine: a bundle's three tract graphs plus the ring buffers that carry the inference state
//! from tick to tick, with exactly the semantics of `dynamind_firmware_config::model` (module docs).
//!
//! Start-up does all the fallible, allocating work: read the manifest, check every graph file's
//! SHA-256 and its inputs/outputs against `ModelSpec::expected_io`, load each graph in tract with
//! fixed input facts, optimise once and keep one `SimpleState` per graph. Each graph's input tensors
//! are allocated once and written in place every tick from the rings; [`Engine::step`] then does no
//! heap allocation of its own (what tract allocates inside a run is counted separately, see
//! [`crate::alloc_probe`]).

mod embedded;
mod ring;
pub mod tick;

pub use ring::Ring;
pub use tick::GoalSource;
use tick::{Graphs, TickReport, TickState, fill_mask};

use crate::alloc_probe::tract_scope;
use dynamind_firmware_config::MAX_JOINTS;
use dynamind_firmware_config::model::{
    DType, GraphEntry, GraphRole, Manifest, ModelSpec, Precision, TensorInfo, Variant, io,
};
use sha2::{Digest, Sha256};
use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::sync::Arc;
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
    /// The first tick of a bundle that steps from the last command came without one.
    #[error(
        "the bundle's action_horizon is {horizon}: its first tick steps from the arm's measured joint positions; call Engine::step_from"
    )]
    NoLastCommand {
        /// The spec's `action_horizon`.
        horizon: u8,
    },
    /// The last joint command given to [`Engine::step_from`] does not fit the model.
    #[error(
        "the last joint command must be {want} finite values (one per joint), got {got} values or a NaN/Inf"
    )]
    LastCommand {
        /// Values given.
        got: usize,
        /// Joints of the model.
        want: usize,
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
    /// The tick's action before step 5 (joint targets, gripper logit): the act graph's output,
    /// or with `action_chunk > 1` the mean of every chunk's prediction for the tick; only
    /// `..action_len` is meaningful.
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
    fn load(
        bundle: &Path,
        files: &ReadFile<'_>,
        spec: &ModelSpec,
        entry: &GraphEntry,
    ) -> Result<Self, EngineError> {
        let role = entry.role;
        let name = role_name(role);
        let berr = |message: String| EngineError::Bundle {
            bundle: bundle.to_path_buf(),
            message,
        };
        let (want_in, want_out) = spec.expected_io(role);
        check_io(name, "inputs", &entry.inputs, &want_in).map_err(berr)?;
        check_io(name, "outputs", &entry.outputs, &want_out).map_err(berr)?;

        let bytes = files(&entry.file)?;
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
            .model_for_read(&mut &bytes[..])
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

/// Reads one file of a bundle by name (from disk, or from the bytes built into the binary).
type ReadFile<'a> = dyn Fn(&str) -> Result<Cow<'static, [u8]>, EngineError> + 'a;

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

/// The bundle's graphs on tract: the [`Graphs`] backend of the shared tick.
struct TractGraphs {
    frame: Graph,
    reason: Option<Graph>,
    act: Graph,
}

impl Graphs for TractGraphs {
    type Error = EngineError;

    fn set_instruction(&mut self, q: &[f32]) -> Result<(), EngineError> {
        // A FiLM encoder's frame graph takes q as its second input; it holds for the episode.
        let frame_q = 1;
        if self.frame.inputs.len() > frame_q {
            self.frame
                .with_input(frame_q, |buf| buf.copy_from_slice(q))?;
        }
        match &mut self.reason {
            Some(reason) => reason.with_input(0, |buf| buf.copy_from_slice(q)),
            None => Ok(()),
        }
    }

    fn frame(&mut self, image: &[u8], embedding: &mut [f32]) -> Result<f32, EngineError> {
        self.frame.input_u8(0)?.copy_from_slice(image);
        let mut score = 0.0;
        self.frame.run(|out| {
            embedding.copy_from_slice(&out[0][..embedding.len()]);
            score = out[1][0];
        })?;
        Ok(score)
    }

    fn reason(&mut self, dynamics: &Ring, goal: &mut [f32]) -> Result<(), EngineError> {
        let Some(reason) = &mut self.reason else {
            return Ok(());
        };
        let (dyn_in, mask_in) = (1, 2);
        reason.with_input(dyn_in, |buf| dynamics.copy_left_aligned(buf, None))?;
        reason.with_input(mask_in, |mask| fill_mask(mask, dynamics.len()))?;
        reason.run(|out| goal.copy_from_slice(&out[0][..goal.len()]))
    }

    fn act(
        &mut self,
        goal: &[f32],
        frames: &Ring,
        actions: &Ring,
        chunk: &mut [f32],
    ) -> Result<(), EngineError> {
        let (goal_in, frames_in, actions_in, mask_in) = (0, 1, 2, 3);
        let act = &mut self.act;
        act.with_input(goal_in, |buf| buf.copy_from_slice(goal))?;
        act.with_input(frames_in, |buf| frames.copy_left_aligned(buf, None))?;
        act.with_input(actions_in, |buf| actions.copy_left_aligned(buf, None))?;
        act.with_input(mask_in, |mask| fill_mask(mask, frames.len()))?;
        act.run(|out| chunk.copy_from_slice(&out[0][..chunk.len()]))
    }
}

/// The loaded model and its inference state (one episode at a time).
pub struct Engine {
    spec: ModelSpec,
    precision: Precision,
    graphs: TractGraphs,
    state: TickState,
    image_len: usize,
    report: TickReport,
    info: StepInfo,
}

impl Engine {
    /// Loads and checks the bundle in `dir` (see the module docs for every check).
    pub fn load(dir: &Path) -> Result<Self, EngineError> {
        let manifest = Manifest::read(dir)?;
        let read = |name: &str| {
            let file = dir.join(name);
            std::fs::read(&file)
                .map(Cow::Owned)
                .map_err(|source| EngineError::Io { file, source })
        };
        Self::load_parts(dir, manifest, &read)
    }

    /// Loads the demo bundle built into this binary (`runtime/bundles/demo-int8` at build time),
    /// with the same checks as [`Engine::load`], so `dynamind demo` runs wherever the binary is
    /// copied.
    pub fn load_embedded() -> Result<Self, EngineError> {
        let label = Path::new(embedded::LABEL);
        let manifest = Manifest::parse(embedded::MANIFEST, &label.join("manifest.json"))?;
        let read = |name: &str| {
            embedded::file(name)
                .map(Cow::Borrowed)
                .ok_or_else(|| EngineError::Bundle {
                    bundle: label.to_path_buf(),
                    message: format!("{name}: not built into this binary"),
                })
        };
        Self::load_parts(label, manifest, &read)
    }

    fn load_parts(
        dir: &Path,
        manifest: Manifest,
        files: &ReadFile<'_>,
    ) -> Result<Self, EngineError> {
        let spec = manifest.spec.clone();
        let berr = |message: String| EngineError::Bundle {
            bundle: dir.to_path_buf(),
            message,
        };
        if let Some(e) = spec.not_deployable() {
            return Err(berr(format!(
                "spec.{}: cannot be deployed; allowed: {}",
                e.field, e.allowed
            )));
        }
        let need = |role: GraphRole| {
            manifest
                .graph(role)
                .ok_or_else(|| berr(format!("manifest has no {} graph", role_name(role))))
        };
        let frame = Graph::load(dir, files, &spec, need(GraphRole::Frame)?)?;
        let act = Graph::load(dir, files, &spec, need(GraphRole::Act)?)?;
        let reason = match spec.variant {
            Variant::Dynamind => Some(Graph::load(dir, files, &spec, need(GraphRole::Reason)?)?),
            Variant::Bc | Variant::LanguageGoal => None,
        };
        let mut engine = Self {
            precision: manifest.precision,
            graphs: TractGraphs { frame, reason, act },
            state: TickState::new(&spec),
            image_len: 3 * usize::from(spec.image_height) * usize::from(spec.image_width),
            report: TickReport::default(),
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
        self.spec.action_dim()
    }

    /// Starts an episode: clears the rings and sums and encodes `instruction` as `q`.
    pub fn reset(&mut self, instruction: &str) -> Result<(), EngineError> {
        self.state.reset(&mut self.graphs, instruction)
    }

    /// What happened in the last step.
    pub fn info(&self) -> &StepInfo {
        &self.info
    }

    /// One control tick: `image` (u8 RGB `[3, H, W]`) → command (`joints` targets in rad, then the
    /// gripper logit, `> 0` = close), stepping from the engine's own previous command. A bundle
    /// with `action_horizon > 1` needs the arm's position at an episode's first tick: use
    /// [`Engine::step_from`] there (this returns [`EngineError::NoLastCommand`]). No heap
    /// allocation of the engine's own.
    pub fn step(&mut self, image: &[u8]) -> Result<&[f32], EngineError> {
        let mut last = [0.0f32; MAX_JOINTS];
        let j = self
            .state
            .own_last(&mut last)
            .ok_or(EngineError::NoLastCommand {
                horizon: self.spec.action_horizon,
            })?;
        self.step_from(image, &last[..j])
    }

    /// One control tick stepping from `last`: the joint command sent before this tick (the
    /// measured joint positions before the first). See the model docs, step 5: `last` replaces
    /// the engine's own previous command in the action history (they differ when the safety
    /// filter clamped it); with `action_horizon = 1` this tick's command is the tick's action.
    pub fn step_from(&mut self, image: &[u8], last: &[f32]) -> Result<&[f32], EngineError> {
        if image.len() != self.image_len {
            return Err(EngineError::ImageSize {
                got: image.len(),
                want: self.image_len,
            });
        }
        if !self.state.fits_last(last) {
            return Err(EngineError::LastCommand {
                got: last.len(),
                want: usize::from(self.spec.joints),
            });
        }
        let r = &mut self.report;
        self.state.step(&mut self.graphs, image, last, r)?;
        let action = self.state.action();
        let n = action.len().min(MAX_JOINTS + 1);
        let mut info = StepInfo {
            tick: r.tick,
            score: r.score,
            window_closed: r.window_closed,
            windows: r.windows,
            goal_norm: 0.0,
            goal_source: r.goal_source,
            frame_us: whole_us(r.frame_us),
            reason_us: whole_us(r.reason_us),
            act_us: whole_us(r.act_us),
            action: [0.0; MAX_JOINTS + 1],
            action_len: n,
        };
        info.action[..n].copy_from_slice(&action[..n]);
        info.goal_norm = self.state.goal().iter().map(|v| v * v).sum::<f32>().sqrt();
        self.info = info;
        Ok(self.state.command())
    }
}

fn whole_us(us: f64) -> u32 {
    // Saturating float → int cast: a tick never lasts 71 minutes.
    us as u32
}

/// Names of the graph inputs in the order the engine fills them (kept beside the indices above;
/// the frame graph's instruction only with `ModelSpec::encoder_film`).
pub const INPUT_ORDER: [(&str, &[&str]); 3] = [
    ("frame", &[io::IMAGE, io::INSTRUCTION]),
    (
        "reason",
        &[io::INSTRUCTION, io::DYNAMICS, io::DYNAMICS_MASK],
    ),
    ("act", &[io::GOAL, io::FRAMES, io::ACTIONS, io::MASK]),
];
