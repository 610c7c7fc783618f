//! The scoring-backend seam: one trait, a CPU (nalgebra) and a GPU (wgpu/WGSL) implementation.

use crate::error::{Result, TriageError};
use crate::method::{Gates, RowGates};
use crate::model::EngineSpec;

/// Inputs of one fused control step for a batch of `n` environments (row-major arrays).
#[derive(Debug, Clone, Copy)]
pub struct StepInput<'a> {
    /// Raw (sensor) observations o_raw_t, `n x obs_dim`.
    pub obs_raw: &'a [f32],
    /// The recovered observations, used where the recovery gate fires, `n x obs_dim`.
    pub obs_recovered: &'a [f32],
    /// The previous step's used observation o_used_{t-1}, `n x obs_dim`.
    pub prev_obs: &'a [f32],
    /// The previous step's applied action a'_{t-1}, `n x act_dim`.
    pub prev_act: &'a [f32],
    /// False at t = 0: epis is undefined (NaN) and no epistemic gate fires.
    pub has_prev: bool,
    /// The caller promises that `prev_obs` and `prev_act` are exactly the o_used and a' of this
    /// backend's previous `step` call (the closed loop's case): a backend that still holds them
    /// on its device may use its copy instead of uploading them again. It must give the same
    /// results either way, and ignores the promise when its copy is not from that call.
    pub prev_is_last_step: bool,
    /// The method's gates and thresholds, for every environment where `rows` is empty.
    pub gates: Gates,
    /// Per environment, its gates and thresholds, with the gates it holds on or keeps off
    /// whatever their rule says (the bits [`crate::method::HOLD_RECOVER`] and the rest: gate
    /// hysteresis); a population's environments run several cells. Empty: `gates` everywhere.
    pub rows: &'a [RowGates],
}

/// Inputs of one fused control step whose observations are already on the device, in the
/// buffer shared with the physics worker (the `device` transport): only the sensor model's
/// offsets cross from the host.
#[derive(Debug, Clone, Copy)]
pub struct SharedStepInput<'a> {
    pub n: usize,
    /// o_raw - o for each value, `n x obs_dim` (the sensor draws as `SensorNoise` adds them).
    pub noise_raw: &'a [f32],
    /// o_recovered - o, `n x obs_dim`; read only where the recovery gate can fire.
    pub noise_recovered: &'a [f32],
    /// False at t = 0; at t > 0 the previous step must be this backend's last shared step.
    pub has_prev: bool,
    pub gates: Gates,
    /// As [`StepInput::rows`].
    pub rows: &'a [RowGates],
    /// The offsets were given ahead ([`ScoringBackend::stage_sensor_offsets`]); the two
    /// slices are then unused.
    pub staged: bool,
}

/// Outputs of one fused control step; the vectors are resized to the batch, not reallocated.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepOutput {
    pub alea: Vec<f32>,
    pub epis: Vec<f32>,
    pub recovered: Vec<bool>,
    pub dampened: Vec<bool>,
    /// Applied actions a'_t, `n x act_dim`.
    pub actions: Vec<f32>,
}

impl StepOutput {
    pub fn resize(&mut self, n: usize, act_dim: usize) {
        self.alea.resize(n, f32::NAN);
        self.epis.resize(n, f32::NAN);
        self.recovered.resize(n, false);
        self.dampened.resize(n, false);
        self.actions.resize(n * act_dim, f32::NAN);
    }
}

/// What a backend reports about its last call for the benchmarks (`triage bench`): device
/// time, memory, the host's stages. Every method has a default for a backend with nothing to
/// report (the CPU's).
pub trait Instrumented {
    /// Bytes of device buffers the backend holds (0 for the CPU).
    fn device_bytes(&self) -> u64 {
        0
    }
    /// One submission of an empty pass and a 4-byte readback: the fixed cost of every call
    /// (nothing on the CPU).
    fn round_trip(&mut self) -> Result<()> {
        Ok(())
    }
    /// Seconds the device spent in the last call's compute pass, from GPU timestamps (None on
    /// the CPU, or where the adapter has no timestamp queries).
    fn last_device_seconds(&self) -> Option<f64> {
        None
    }
    /// Device seconds of each dispatch of the last call, labelled (GPU with profiling on;
    /// empty otherwise).
    fn last_profile(&self) -> Vec<(String, f64)> {
        Vec::new()
    }
    /// Where the host's time of the last `step` went (GPU); None on the CPU.
    fn last_host_split(&self) -> Option<HostSplit> {
        None
    }
}

/// A batched scorer: configured once from an [`EngineSpec`], then fed batches of up to
/// `capacity()` environments. Its benchmarking hooks are on [`Instrumented`].
pub trait ScoringBackend: Instrumented {
    /// A human-readable name, e.g. `cpu (nalgebra)` or `gpu (NVIDIA H100, Vulkan)`.
    fn name(&self) -> String;
    /// The spec the backend was configured with.
    fn spec(&self) -> &EngineSpec;
    /// The largest batch accepted.
    fn capacity(&self) -> usize;
    /// `alea[i]` = Mahalanobis distance of `obs` row i over the active dims.
    fn aleatoric(&mut self, obs: &[f32], alea: &mut [f32]) -> Result<()>;
    /// `epis[i]` = RMS over G of (ensemble-mean predicted Delta o_A - observed Delta o_A);
    /// `pred`, if given, receives the ensemble-mean prediction `n x |A|` in original units.
    fn epistemic(&mut self, prev_obs: &[f32], prev_act: &[f32], obs: &[f32], epis: &mut [f32], pred: Option<&mut [f32]>) -> Result<()>;
    /// Both scores of a batch in one call: `alea` as [`aleatoric`](Self::aleatoric) gives it for
    /// `obs`, `epis` as [`epistemic`](Self::epistemic) does (the GPU runs them in one submission
    /// with one readback, the work that JAX's scoring step does in one call).
    fn scores(&mut self, prev_obs: &[f32], prev_act: &[f32], obs: &[f32], alea: &mut [f32], epis: &mut [f32]) -> Result<()> {
        self.aleatoric(obs, alea)?;
        self.epistemic(prev_obs, prev_act, obs, epis, None)
    }
    /// The policy's actions for a batch of observations, `n x act_dim`.
    fn policy(&mut self, obs: &[f32], actions: &mut [f32]) -> Result<()>;
    /// One fused control step (DESIGN.md steps 2 to 7): scores, gates, observation selection,
    /// policy and dampening.
    fn step(&mut self, input: &StepInput<'_>, out: &mut StepOutput) -> Result<()>;
    /// Encodes the work of a coming [`step`](Self::step) (`shared`: [`step_shared`](Self::step_shared))
    /// of `n` environments now, while the physics runs, so that the step only submits it; a step
    /// of another kind encodes its own (GPU; nothing on the CPU). Results are the same either way.
    fn prepare_step(&mut self, _n: usize, _has_prev: bool, _shared: bool) {}
    /// Makes the buffers the physics worker writes observations into and reads actions from,
    /// exported for the worker to map (the `device` transport; GPU on Vulkan only).
    fn share_with_physics(&mut self) -> Result<crate::interop::SharedExport> {
        Err(TriageError::Config(format!("the device transport needs the GPU backend; {} has no device buffers: use --transport shm", self.name())))
    }
    /// [`step`](Self::step) on the observations in the shared buffer: `out` as `step` gives it
    /// for o_raw = o + noise_raw (and o_recovered likewise), and a' written to the shared
    /// action buffer.
    fn step_shared(&mut self, _input: &SharedStepInput<'_>, _out: &mut StepOutput) -> Result<()> {
        Err(TriageError::Config(format!("{} has no buffers shared with the physics: use --transport shm", self.name())))
    }
    /// The next shared step's sensor offsets for `n` environments, given while the physics
    /// steps (so that their upload is off the loop's path); that step then sets `staged`.
    fn stage_sensor_offsets(&mut self, _n: usize, _noise_raw: &[f32], _noise_recovered: &[f32]) -> Result<()> {
        Err(TriageError::Config(format!("{} has no buffers shared with the physics: use --transport shm", self.name())))
    }
}

/// Host seconds of one GPU step, by stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct HostSplit {
    /// Writing the inputs and uniforms into the queue (wgpu copies them to staging).
    pub upload_s: f64,
    /// Encoding the pass and submitting it.
    pub submit_s: f64,
    /// From the submission until the readback is mapped (the GPU's work and the waits).
    pub wait_s: f64,
    /// Copying the readback out and unpacking it.
    pub read_s: f64,
}

impl std::ops::Add for HostSplit {
    type Output = HostSplit;
    fn add(self, o: HostSplit) -> HostSplit {
        HostSplit { upload_s: self.upload_s + o.upload_s, submit_s: self.submit_s + o.submit_s, wait_s: self.wait_s + o.wait_s, read_s: self.read_s + o.read_s }
    }
}

impl std::iter::Sum for HostSplit {
    fn sum<I: Iterator<Item = HostSplit>>(it: I) -> HostSplit {
        it.fold(HostSplit::default(), |a, b| a + b)
    }
}

/// Checks that `data` holds whole rows of `width` and returns the number of rows.
pub fn rows_of(what: &str, data: &[f32], width: usize) -> Result<usize> {
    if width == 0 || !data.len().is_multiple_of(width) {
        return Err(TriageError::Shape(format!("{what}: {} values is not a whole number of {width}-wide rows", data.len())));
    }
    Ok(data.len() / width)
}

/// Checks that every array of a call has `n` rows and `n` fits the capacity.
pub fn check_rows(what: &str, data: &[f32], width: usize, n: usize, capacity: usize) -> Result<()> {
    let rows = rows_of(what, data, width)?;
    if rows != n {
        return Err(TriageError::Shape(format!("{what}: {rows} rows, expected {n}")));
    }
    if n > capacity {
        return Err(TriageError::Capacity { requested: n, capacity });
    }
    Ok(())
}

/// Validates the arrays of a fused step against the spec and returns the batch size.
pub fn check_step(spec: &EngineSpec, input: &StepInput<'_>, capacity: usize) -> Result<usize> {
    let n = rows_of("obs_raw", input.obs_raw, spec.obs_dim)?;
    check_rows("obs_raw", input.obs_raw, spec.obs_dim, n, capacity)?;
    check_rows("obs_recovered", input.obs_recovered, spec.obs_dim, n, capacity)?;
    check_rows("prev_obs", input.prev_obs, spec.obs_dim, n, capacity)?;
    check_rows("prev_act", input.prev_act, spec.act_dim, n, capacity)?;
    if !input.rows.is_empty() && input.rows.len() != n {
        return Err(TriageError::Shape(format!("rows: {} rows of gates, expected {n}", input.rows.len())));
    }
    Ok(n)
}

/// Whether a step's recovery gate can fire in any environment (its recovered observations are
/// read).
pub fn may_recover(gates: &Gates, rows: &[RowGates]) -> bool {
    if rows.is_empty() {
        gates.recover != crate::method::GateRule::Never
    } else {
        rows.iter().any(RowGates::may_recover)
    }
}

/// Environment i's gates of a step: `rows[i]`, or `gates` where `rows` is empty.
pub fn row_gates(gates: &Gates, rows: &[RowGates], i: usize) -> RowGates {
    rows.get(i).copied().unwrap_or_else(|| RowGates::new(gates, 0))
}

/// Validates the arrays of an epistemic call and returns the batch size.
pub fn check_epistemic(
    spec: &EngineSpec,
    prev_obs: &[f32],
    prev_act: &[f32],
    obs: &[f32],
    epis: &[f32],
    pred: Option<&[f32]>,
    capacity: usize,
) -> Result<usize> {
    let n = rows_of("obs", obs, spec.obs_dim)?;
    check_rows("obs", obs, spec.obs_dim, n, capacity)?;
    check_rows("prev_obs", prev_obs, spec.obs_dim, n, capacity)?;
    check_rows("prev_act", prev_act, spec.act_dim, n, capacity)?;
    check_rows("epis", epis, 1, n, capacity)?;
    if let Some(p) = pred {
        check_rows("pred", p, spec.obs_model.dim(), n, capacity)?;
    }
    Ok(n)
}

/// Validates the arrays of an aleatoric call and returns the batch size.
pub fn check_aleatoric(spec: &EngineSpec, obs: &[f32], alea: &[f32], capacity: usize) -> Result<usize> {
    let n = rows_of("obs", obs, spec.obs_dim)?;
    check_rows("obs", obs, spec.obs_dim, n, capacity)?;
    check_rows("alea", alea, 1, n, capacity)?;
    Ok(n)
}

/// Validates the arrays of a policy call and returns the batch size.
pub fn check_policy(spec: &EngineSpec, obs: &[f32], actions: &[f32], capacity: usize) -> Result<usize> {
    let n = rows_of("obs", obs, spec.obs_dim)?;
    check_rows("obs", obs, spec.obs_dim, n, capacity)?;
    check_rows("actions", actions, spec.act_dim, n, capacity)?;
    Ok(n)
}
