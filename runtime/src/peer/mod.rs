//! The ONNX Runtime peer: the same bundle's ONNX graphs run on ONNX Runtime (the `ort` crate,
//! `load-dynamic`, one intra-op thread to match tract's single thread), driven by the same
//! ring-buffer inference as [`crate::engine::Engine`], so `dynamind bench` compares tick with tick
//! and not only graph with graph.
//!
//! Only for measurement: the edge box runs tract. Built with the `ort-peer` feature (off by
//! default); `libonnxruntime.so` comes from the `onnxruntime` PyPI wheel
//! (`scripts/install-onnxruntime.sh`) and is loaded at run time by [`init`].
//!
//! The tick itself (frame → ring → fusion sums → reason when a window closed or at t = 0 → act on
//! the rings → feed the decision back) is the engine's own [`crate::engine::tick::TickState`]:
//! only the graph calls differ, so the two engines' actions agree to float rounding on the same
//! frames; `dynamind bench` prints the largest difference it saw, the check that the peer did the
//! same work.

use crate::engine::Ring;
use crate::engine::tick::{GoalSource, Graphs, TickReport, TickState, fill_mask};
use dynamind_firmware_config::MAX_JOINTS;
use dynamind_firmware_config::model::{DType, GraphRole, Manifest, ModelSpec, Precision, Variant};
use ort::environment::Environment;
use ort::session::{Session, SessionInputValue, builder::GraphOptimizationLevel};
use ort::value::{DynTensor, Tensor};
use std::path::{Path, PathBuf};

/// Why the peer could not load or run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PeerError {
    /// `libonnxruntime.so` could not be loaded.
    #[error(
        "cannot load ONNX Runtime from {path}: {message} (install it with scripts/install-onnxruntime.sh)"
    )]
    Library {
        /// The library path given.
        path: PathBuf,
        /// The loader's message.
        message: String,
    },
    /// The manifest is missing or malformed.
    #[error("{0}")]
    Manifest(#[from] dynamind_firmware_config::model::ManifestError),
    /// The bundle does not fit what the peer can run.
    #[error("bundle {bundle}: {message}")]
    Bundle {
        /// The bundle directory.
        bundle: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// ONNX Runtime refused a graph or failed while running it.
    #[error("{graph} graph on ONNX Runtime: {message}")]
    Ort {
        /// Which graph.
        graph: &'static str,
        /// ONNX Runtime's message.
        message: String,
    },
    /// The last joint command is missing or has the wrong length.
    #[error("last joint command: {0}")]
    LastCommand(String),
    /// The image has the wrong size.
    #[error("image has {got} bytes, the model needs {want}")]
    ImageSize {
        /// Bytes given.
        got: usize,
        /// Bytes needed.
        want: usize,
    },
}

/// Loads `libonnxruntime.so` from `lib` and builds the process-wide ONNX Runtime environment
/// (call once per process).
pub fn init(lib: &Path) -> Result<Environment, PeerError> {
    let lerr = |message: String| PeerError::Library {
        path: lib.to_path_buf(),
        message,
    };
    if !lib.exists() {
        return Err(lerr("no such file".into()));
    }
    ort::init_from(lib)
        .map_err(|e| lerr(e.to_string()))?
        .with_name("dynamind-peer")
        .build()
        .map_err(|e| lerr(e.to_string()))
}

fn role_name(role: GraphRole) -> &'static str {
    match role {
        GraphRole::Frame => "frame",
        GraphRole::Reason => "reason",
        GraphRole::Act => "act",
    }
}

/// What happened in the last [`PeerEngine::step`] (times in µs, f64 for sub-µs resolution).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PeerStepInfo {
    /// True if a fusion window closed at this tick.
    pub window_closed: bool,
    /// True if the reason graph ran this tick.
    pub reasoned: bool,
    /// Time in the frame graph (µs).
    pub frame_us: f64,
    /// Time in the reason graph (µs, 0 if it did not run).
    pub reason_us: f64,
    /// Time in the act graph (µs).
    pub act_us: f64,
}

/// One graph on ONNX Runtime with its preallocated input tensors.
struct PeerGraph {
    name: &'static str,
    session: Session,
    /// Inputs in the session's order, written in place every tick.
    inputs: Vec<DynTensor>,
    /// For each output of `expected_io`, its index in the session's outputs.
    output_order: Vec<usize>,
}

impl PeerGraph {
    fn load(
        env: &Environment,
        bundle: &Path,
        spec: &ModelSpec,
        role: GraphRole,
        file: &str,
    ) -> Result<Self, PeerError> {
        let name = role_name(role);
        let oerr = |e: ort::Error| PeerError::Ort {
            graph: name,
            message: format!("{file}: {e}"),
        };
        let berr = |message: String| PeerError::Bundle {
            bundle: bundle.to_path_buf(),
            message,
        };
        let session = Session::builder(env)
            .map_err(oerr)?
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(|e| oerr(e.into()))?
            .with_intra_threads(1)
            .map_err(|e| oerr(e.into()))?
            .with_inter_threads(1)
            .map_err(|e| oerr(e.into()))?
            .commit_from_file(bundle.join(file))
            .map_err(oerr)?;
        let (want_in, want_out) = spec.expected_io(role);
        let got_in: Vec<&str> = session.inputs().iter().map(|o| o.name()).collect();
        let want_names: Vec<&str> = want_in.iter().map(|t| t.name.as_str()).collect();
        if got_in != want_names {
            return Err(berr(format!(
                "{file}: inputs are {got_in:?}, the spec needs {want_names:?}"
            )));
        }
        let mut inputs = Vec::with_capacity(want_in.len());
        for info in &want_in {
            let shape: Vec<i64> = info.shape.iter().map(|&d| d as i64).collect();
            let n: usize = info.shape.iter().product();
            let t = match info.dtype {
                DType::U8 => Tensor::from_array((shape, vec![0u8; n])).map(Tensor::upcast),
                DType::I8 => Tensor::from_array((shape, vec![0i8; n])).map(Tensor::upcast),
                DType::F32 => Tensor::from_array((shape, vec![0f32; n])).map(Tensor::upcast),
            };
            inputs.push(t.map_err(oerr)?);
        }
        let mut output_order = Vec::with_capacity(want_out.len());
        for info in &want_out {
            let pos = session
                .outputs()
                .iter()
                .position(|o| o.name() == info.name)
                .ok_or_else(|| berr(format!("{file}: no output named {:?}", info.name)))?;
            output_order.push(pos);
        }
        Ok(Self {
            name,
            session,
            inputs,
            output_order,
        })
    }

    fn input_f32(&mut self, i: usize) -> Result<&mut [f32], PeerError> {
        let name = self.name;
        self.inputs[i]
            .try_extract_tensor_mut::<f32>()
            .map(|(_, d)| d)
            .map_err(|e| PeerError::Ort {
                graph: name,
                message: e.to_string(),
            })
    }

    fn input_u8(&mut self, i: usize) -> Result<&mut [u8], PeerError> {
        let name = self.name;
        self.inputs[i]
            .try_extract_tensor_mut::<u8>()
            .map(|(_, d)| d)
            .map_err(|e| PeerError::Ort {
                graph: name,
                message: e.to_string(),
            })
    }

    /// Runs the graph; `read` gets the outputs in `expected_io` order.
    fn run(&mut self, read: impl FnOnce(&[&[f32]])) -> Result<(), PeerError> {
        let name = self.name;
        let oerr = |e: ort::Error| PeerError::Ort {
            graph: name,
            message: e.to_string(),
        };
        let values: Vec<SessionInputValue<'_>> =
            self.inputs.iter().map(SessionInputValue::from).collect();
        let outputs = self.session.run(values.as_slice()).map_err(oerr)?;
        let mut views: [&[f32]; 2] = [&[], &[]];
        for (slot, &pos) in self.output_order.iter().enumerate().take(2) {
            views[slot] = outputs[pos]
                .try_extract_tensor::<f32>()
                .map(|(_, d)| d)
                .map_err(oerr)?;
        }
        read(&views[..self.output_order.len().min(2)]);
        Ok(())
    }
}

/// The bundle's graphs on ONNX Runtime: the [`Graphs`] backend of the shared tick.
struct PeerGraphs {
    frame: PeerGraph,
    reason: Option<PeerGraph>,
    act: PeerGraph,
}

impl Graphs for PeerGraphs {
    type Error = PeerError;

    fn set_instruction(&mut self, q: &[f32]) -> Result<(), PeerError> {
        // A FiLM encoder's frame graph takes q as its second input; it holds for the episode.
        let frame_q = 1;
        if self.frame.inputs.len() > frame_q {
            self.frame.input_f32(frame_q)?.copy_from_slice(q);
        }
        if let Some(reason) = &mut self.reason {
            reason.input_f32(0)?.copy_from_slice(q);
        }
        Ok(())
    }

    fn frame(&mut self, image: &[u8], embedding: &mut [f32]) -> Result<f32, PeerError> {
        self.frame.input_u8(0)?.copy_from_slice(image);
        let mut score = 0.0;
        self.frame.run(|out| {
            embedding.copy_from_slice(&out[0][..embedding.len()]);
            score = out[1][0];
        })?;
        Ok(score)
    }

    fn reason(&mut self, dynamics: &Ring, goal: &mut [f32]) -> Result<(), PeerError> {
        let Some(reason) = &mut self.reason else {
            return Ok(());
        };
        dynamics.copy_left_aligned(reason.input_f32(1)?, None);
        fill_mask(reason.input_f32(2)?, dynamics.len());
        reason.run(|out| goal.copy_from_slice(&out[0][..goal.len()]))
    }

    fn act(
        &mut self,
        goal: &[f32],
        frames: &Ring,
        actions: &Ring,
        chunk: &mut [f32],
    ) -> Result<(), PeerError> {
        self.act.input_f32(0)?.copy_from_slice(goal);
        frames.copy_left_aligned(self.act.input_f32(1)?, None);
        actions.copy_left_aligned(self.act.input_f32(2)?, None);
        fill_mask(self.act.input_f32(3)?, frames.len());
        self.act
            .run(|out| chunk.copy_from_slice(&out[0][..chunk.len()]))
    }
}

/// The bundle on ONNX Runtime with the engine's ring-buffer inference (one episode at a time).
pub struct PeerEngine {
    precision: Precision,
    graphs: PeerGraphs,
    state: TickState,
    image_len: usize,
    report: TickReport,
    info: PeerStepInfo,
}

impl PeerEngine {
    /// Loads the bundle in `dir` on ONNX Runtime (the manifest's graphs; SHA-256 is the engine's check).
    pub fn load(env: &Environment, dir: &Path) -> Result<Self, PeerError> {
        let manifest = Manifest::read(dir)?;
        let spec = manifest.spec.clone();
        let berr = |message: String| PeerError::Bundle {
            bundle: dir.to_path_buf(),
            message,
        };
        let file = |role: GraphRole| {
            manifest
                .graph(role)
                .map(|g| g.file.clone())
                .ok_or_else(|| berr(format!("manifest has no {} graph", role_name(role))))
        };
        let frame = PeerGraph::load(env, dir, &spec, GraphRole::Frame, &file(GraphRole::Frame)?)?;
        let act = PeerGraph::load(env, dir, &spec, GraphRole::Act, &file(GraphRole::Act)?)?;
        let reason = match spec.variant {
            Variant::Dynamind => Some(PeerGraph::load(
                env,
                dir,
                &spec,
                GraphRole::Reason,
                &file(GraphRole::Reason)?,
            )?),
            Variant::Bc | Variant::LanguageGoal => None,
        };
        let mut peer = Self {
            precision: manifest.precision,
            graphs: PeerGraphs { frame, reason, act },
            state: TickState::new(&spec),
            image_len: 3 * usize::from(spec.image_height) * usize::from(spec.image_width),
            report: TickReport::default(),
            info: PeerStepInfo::default(),
        };
        peer.reset("")?;
        Ok(peer)
    }

    /// The bundle's precision.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// What happened in the last step.
    pub fn info(&self) -> &PeerStepInfo {
        &self.info
    }

    /// Starts an episode (as [`crate::engine::Engine::reset`]).
    pub fn reset(&mut self, text: &str) -> Result<(), PeerError> {
        self.state.reset(&mut self.graphs, text)
    }

    /// One tick, as [`crate::engine::Engine::step`] (from the peer's own previous command).
    pub fn step(&mut self, image: &[u8]) -> Result<&[f32], PeerError> {
        let mut last = [0.0f32; MAX_JOINTS];
        let j = self.state.own_last(&mut last).ok_or_else(|| {
            PeerError::LastCommand(format!(
                "action_horizon {}: the first tick needs the measured joint positions (step_from)",
                self.state.horizon()
            ))
        })?;
        self.step_from(image, &last[..j])
    }

    /// One tick, as [`crate::engine::Engine::step_from`].
    pub fn step_from(&mut self, image: &[u8], last: &[f32]) -> Result<&[f32], PeerError> {
        if !self.state.fits_last(last) {
            return Err(PeerError::LastCommand(format!(
                "{} values for {} joints, or a NaN/Inf among them",
                last.len(),
                self.state.command().len() - 1
            )));
        }
        if image.len() != self.image_len {
            return Err(PeerError::ImageSize {
                got: image.len(),
                want: self.image_len,
            });
        }
        let r = &mut self.report;
        self.state.step(&mut self.graphs, image, last, r)?;
        self.info = PeerStepInfo {
            window_closed: r.window_closed,
            reasoned: r.goal_source == Some(GoalSource::Reasoned),
            frame_us: r.frame_us,
            reason_us: r.reason_us,
            act_us: r.act_us,
        };
        Ok(self.state.command())
    }
}
