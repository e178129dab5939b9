//! A tool on another host.
//!
//! A stack file may place a tool on a remote host (`worker.remote` names a Zenoh endpoint).
//! The supervisor then spawns the tool's worker as it always does, and that process becomes the
//! **bridge** (`drivingagent-bridge local`): a worker in every respect the scheduler's client
//! and the supervisor can see (the same iceoryx2 services, input checks against the profile,
//! output checks, health, heartbeats, restarts), whose [`Engine`] is not ONNX Runtime but
//! [`RemoteEngine`]: each call's inputs, read in place from shared memory, are written once
//! into one Zenoh message to `drivingagent worker --remote` on the other host ([`serve_remote`]),
//! which runs the model in ONNX Runtime and answers with the outputs; the bridge copies them
//! into its output sample, as a local worker copies ONNX Runtime's.
//!
//! What crosses the network, per call: one message each way, `[header][descriptors][tensors]`
//! ([`encode`], [`decode`]), each tensor placed where the remote will find it 64-byte aligned
//! (Zenoh hands a message on at an offset within its receive batch; each reply tells the
//! bridge where the call landed, and the next call is laid out for that), so the remote's
//! model reads it in place. That is the copy the network forces; [`Traffic`] counts the bytes.
//!
//! - **Presence.** The remote declares a Zenoh liveliness token once it serves; the bridge is
//!   Starting until it sees it, then asks the remote what it serves (its profile's tensors) and
//!   fails its start, naming both sides, if that is not what this stack's profile declares.
//! - **The remote gone** (its process ended, its host or link down for one lease,
//!   `worker.remote.lease_ms`): the token disappears; the bridge ends without answering the call
//!   in flight, so the client hears from the supervisor that the process ended
//!   (`CallError::WorkerGone`), and the supervisor restarts the bridge, which waits for the
//!   remote again. The tool is not offered until it is Ready again.
//! - **A slow link**: no answer within `worker.remote.timeout_ms` → the call is answered with
//!   `Status::Timeout` (`CallError::Timeout`), which degrades that frame; a late answer is
//!   recognised by its request id and dropped. Until it arrives, further calls are answered
//!   with a timeout at once, not sent: a slow link costs one `timeout_ms`, not one per call.
//! - **Hostile bytes** from the network are decoded with every count, rank, dtype, length and
//!   offset checked ([`WireError`]); the remote checks each call's tensors against its profile
//!   again before ONNX Runtime sees them.
//!
//! An ORT session is not `Send`, so the remote runs the model on the thread that waits on its
//! Zenoh subscriber's queue, one hop after Zenoh's receive task.

use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use drivingagent_runtime::direct::DirectInput;
use drivingagent_runtime::protocol::Status;
use drivingagent_runtime::worker::accepts_with;
use drivingagent_runtime::{Engine, Failure, OrtEngine, OutTensor, Publish, WorkerSpec, fail};
use drivingagent_schemas::wire::{MAX_RANK, MAX_TENSORS};
use drivingagent_schemas::{DType, RemoteWorker, TensorSpec};
use serde::{Deserialize, Serialize};
use smallvec::SmallVec;
use zenoh::Wait;

/// The first word of every bridge message ("DARB").
pub const MAGIC: u32 = u32::from_le_bytes(*b"DARB");
/// A call: the inputs, in the profile's order.
pub const KIND_CALL: u32 = 1;
/// A call's outputs, in the profile's order; `aux` is the remote's compute time (ns).
pub const KIND_REPLY: u32 = 2;
/// A call failed on the remote: `status` says why, the text follows the header.
pub const KIND_ERROR: u32 = 3;

/// Header: magic, kind, request id, aux, a word (an error's status, a reply's `lands_at`),
/// tensor count.
const HEAD: usize = 32;
/// Per tensor: dtype code, rank, dims, offset, length.
const DESC: usize = 8 + 8 * MAX_RANK + 16;
/// Tensors sit at addresses that are multiples of this where the message is read (see
/// [`encode`]'s `lands_at`).
pub const ALIGN: usize = 64;

fn align_up(n: usize) -> usize {
    n.div_ceil(ALIGN) * ALIGN
}

/// Why bytes are not a bridge message.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum WireError {
    #[error("a message of {0} bytes is shorter than its {HEAD}-byte header")]
    Short(usize),
    #[error("first word {0:#010x} is not a bridge message's")]
    Magic(u32),
    #[error("message kind {0} is not one (1 call, 2 reply, 3 error)")]
    Kind(u32),
    #[error("{0} tensors in one message, at most {MAX_TENSORS}")]
    Count(u32),
    #[error("{count} tensor descriptors do not fit in a message of {size} bytes")]
    Descriptors { count: usize, size: usize },
    #[error("tensor {index}: dtype code {code} is not a dtype")]
    DType { index: usize, code: u32 },
    #[error("tensor {index}: rank {rank}, at most {MAX_RANK}")]
    Rank { index: usize, rank: u32 },
    #[error("tensor {index}: {len} bytes for dims {dims:?} of {dtype}")]
    Length { index: usize, len: u64, dims: Vec<u64>, dtype: DType },
    #[error("tensor {index}: bytes {offset}..+{len} lie outside the {size}-byte message or overlap its header")]
    Bounds { index: usize, offset: u64, len: u64, size: usize },
    #[error("an error message's text of {len} bytes does not fit in a message of {size} bytes")]
    Text { len: u64, size: usize },
}

/// A decoded message; tensors borrow the message's bytes.
#[derive(Debug)]
pub struct Message<'a> {
    pub kind: u32,
    pub request_id: u64,
    /// A reply: the remote's compute time (ns).
    pub aux: u64,
    /// An error: the [`Status`] code.
    pub status: u32,
    /// A reply: where, modulo [`ALIGN`], the call it answers landed in the remote's memory;
    /// the bridge places the next call's tensors for that ([`encode`]'s `lands_at`).
    pub lands_at: usize,
    pub tensors: SmallVec<[OutTensor<'a>; MAX_TENSORS]>,
    /// An error: what went wrong, as the remote says it.
    pub text: Cow<'a, str>,
}

fn put_u32(b: &mut Vec<u8>, v: u32) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn put_u64(b: &mut Vec<u8>, v: u64) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().expect("4 bytes"))
}
fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}

/// A call or reply message carrying `tensors` (dtype, dims, bytes). The one copy of the
/// tensors a network link forces is this one (into the message).
///
/// `lands_at` is where, modulo [`ALIGN`], the receiver will find the message's first byte
/// (Zenoh hands a message on inside its receive batch, after its own framing, so that is
/// rarely 0): each tensor is placed so that its address there is a multiple of [`ALIGN`], and
/// the receiver can read it in place. `word` is the header's status word: a reply's
/// [`Message::lands_at`] (where the call landed), 0 in a call.
pub fn encode(
    kind: u32,
    request_id: u64,
    aux: u64,
    word: u32,
    lands_at: usize,
    tensors: &[TensorBytes<'_>],
) -> Vec<u8> {
    assert!(tensors.len() <= MAX_TENSORS, "{} tensors > {MAX_TENSORS}", tensors.len());
    let lands_at = lands_at % ALIGN;
    // The first offset past `end` whose address at the receiver is aligned.
    let place = |end: usize| align_up(end + lands_at) - lands_at;
    let mut offset = place(HEAD + DESC * tensors.len());
    let mut offsets = [0usize; MAX_TENSORS];
    for (i, (_, _, bytes)) in tensors.iter().enumerate() {
        offsets[i] = offset;
        offset = place(offset + bytes.len());
    }
    let mut b = Vec::with_capacity(offset);
    put_u32(&mut b, MAGIC);
    put_u32(&mut b, kind);
    put_u64(&mut b, request_id);
    put_u64(&mut b, aux);
    put_u32(&mut b, word);
    put_u32(&mut b, tensors.len() as u32);
    for (i, (dtype, dims, bytes)) in tensors.iter().enumerate() {
        assert!(dims.len() <= MAX_RANK, "rank {} > {MAX_RANK}", dims.len());
        put_u32(&mut b, dtype.code());
        put_u32(&mut b, dims.len() as u32);
        for k in 0..MAX_RANK {
            put_u64(&mut b, dims.get(k).copied().unwrap_or(0));
        }
        put_u64(&mut b, offsets[i] as u64);
        put_u64(&mut b, bytes.len() as u64);
    }
    for (i, (_, _, bytes)) in tensors.iter().enumerate() {
        b.resize(offsets[i], 0);
        b.extend_from_slice(bytes);
    }
    b.resize(offset, 0);
    b
}

/// An error message: the call `request_id` failed on the remote with `status`.
pub fn encode_error(request_id: u64, status: Status, text: &str) -> Vec<u8> {
    let mut b = Vec::with_capacity(HEAD + text.len());
    put_u32(&mut b, MAGIC);
    put_u32(&mut b, KIND_ERROR);
    put_u64(&mut b, request_id);
    put_u64(&mut b, text.len() as u64);
    put_u32(&mut b, status as u32);
    put_u32(&mut b, 0);
    b.extend_from_slice(text.as_bytes());
    b
}

/// Decode a message, checking every field against the bytes there are.
pub fn decode(b: &[u8]) -> Result<Message<'_>, WireError> {
    if b.len() < HEAD {
        return Err(WireError::Short(b.len()));
    }
    let magic = u32_at(b, 0);
    if magic != MAGIC {
        return Err(WireError::Magic(magic));
    }
    let kind = u32_at(b, 4);
    let (request_id, aux, status, count) = (u64_at(b, 8), u64_at(b, 16), u32_at(b, 24), u32_at(b, 28));
    let mut m =
        Message { kind, request_id, aux, status, lands_at: 0, tensors: SmallVec::new(), text: Cow::Borrowed("") };
    match kind {
        KIND_ERROR => {
            let len = aux;
            if len > (b.len() - HEAD) as u64 {
                return Err(WireError::Text { len, size: b.len() });
            }
            m.text = String::from_utf8_lossy(&b[HEAD..HEAD + len as usize]);
            return Ok(m);
        }
        KIND_REPLY => (m.status, m.lands_at) = (0, status as usize % ALIGN),
        KIND_CALL => m.status = 0,
        k => return Err(WireError::Kind(k)),
    }
    if count as usize > MAX_TENSORS {
        return Err(WireError::Count(count));
    }
    let count = count as usize;
    let data_start = HEAD + DESC * count;
    if data_start > b.len() {
        return Err(WireError::Descriptors { count, size: b.len() });
    }
    for index in 0..count {
        let d = HEAD + DESC * index;
        let code = u32_at(b, d);
        let dtype = DType::from_code(code).ok_or(WireError::DType { index, code })?;
        let rank = u32_at(b, d + 4);
        if rank as usize > MAX_RANK {
            return Err(WireError::Rank { index, rank });
        }
        let mut dims = [0u64; MAX_RANK];
        for (k, dim) in dims.iter_mut().enumerate() {
            *dim = u64_at(b, d + 8 + 8 * k);
        }
        let offset = u64_at(b, d + 8 + 8 * MAX_RANK);
        let len = u64_at(b, d + 16 + 8 * MAX_RANK);
        let rank = rank as usize;
        let elements = dims[..rank].iter().try_fold(1u64, |a, &n| a.checked_mul(n));
        if elements.and_then(|e| e.checked_mul(dtype.size() as u64)) != Some(len) {
            return Err(WireError::Length { index, len, dims: dims[..rank].to_vec(), dtype });
        }
        let end = offset.checked_add(len);
        if offset < data_start as u64 || end.is_none_or(|e| e > b.len() as u64) {
            return Err(WireError::Bounds { index, offset, len, size: b.len() });
        }
        m.tensors.push((dtype, dims, rank, &b[offset as usize..(offset + len) as usize]));
    }
    Ok(m)
}

/// The Zenoh key expressions of one remote tool.
pub struct Keys {
    /// Calls, bridge → remote.
    pub call: String,
    /// Replies, remote → bridge.
    pub reply: String,
    /// What the remote serves (a query).
    pub hello: String,
    /// The remote's liveliness token.
    pub alive: String,
}

impl Keys {
    pub fn new(stack: &str, tool: &str) -> Keys {
        let k = format!("da/{stack}/{tool}");
        Keys {
            call: format!("{k}/call"),
            reply: format!("{k}/reply"),
            hello: format!("{k}/hello"),
            alive: format!("{k}/alive"),
        }
    }
}

/// The Zenoh configuration of both ends: peer mode, no scouting (the endpoint is given), no
/// shared memory (the ends are on different hosts), a link lease of `lease_ms` (how long a
/// silent link takes to count as down), reconnection retried every 100 ms to 1 s.
pub fn config(remote: &RemoteWorker, listen: Option<&str>, connect: Option<&str>) -> anyhow::Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v).map_err(|e| anyhow::anyhow!("zenoh configuration {k} = {v}: {e}"))
    };
    set(&mut c, "mode", r#""peer""#)?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    set(&mut c, "scouting/gossip/enabled", "false")?;
    set(&mut c, "transport/shared_memory/enabled", "false")?;
    set(&mut c, "transport/link/tx/lease", &remote.lease_ms.to_string())?;
    set(&mut c, "transport/link/tx/keep_alive", "4")?;
    set(&mut c, "connect/retry", r#"{"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}"#)?;
    if let Some(e) = listen {
        set(&mut c, "listen/endpoints", &serde_json::to_string(&[e])?)?;
    }
    if let Some(e) = connect {
        set(&mut c, "connect/endpoints", &serde_json::to_string(&[e])?)?;
    }
    Ok(c)
}

/// What a remote worker serves, as it answers the bridge's hello query.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Hello {
    pub stack: String,
    pub tool: String,
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
    /// Its model's load time (ms).
    pub load_ms: f64,
    pub pid: u32,
}

fn describe(t: &[TensorSpec]) -> String {
    t.iter().map(|s| format!("{} {} {}", s.name, s.dtype, s.shape)).collect::<Vec<_>>().join(", ")
}

/// What differs between what the remote serves and this stack's profile (empty: nothing).
pub fn compare(hello: &Hello, spec: &WorkerSpec) -> Vec<String> {
    let mut problems = Vec::new();
    if hello.tool != spec.tool {
        problems.push(format!("it serves tool `{}`, not `{}`", hello.tool, spec.tool));
    }
    let same = |a: &[TensorSpec], b: &[TensorSpec]| {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.name == y.name && x.dtype == y.dtype && x.shape == y.shape)
    };
    for (side, theirs, ours) in [("inputs", &hello.inputs, &spec.inputs), ("outputs", &hello.outputs, &spec.outputs)] {
        if !same(theirs, ours) {
            problems.push(format!(
                "its profile's {side} are [{}], this stack's profile declares [{}]",
                describe(theirs),
                describe(ours)
            ));
        }
    }
    problems
}

/// Bytes that crossed the link, both ways, as the bridge counts them.
#[derive(Default, Debug)]
pub struct Traffic {
    pub calls: AtomicU64,
    pub sent_bytes: AtomicU64,
    pub received_bytes: AtomicU64,
    /// Replies that arrived after their call was answered with a timeout (dropped).
    pub late_replies: AtomicU64,
    /// Replies that arrived in pieces and were joined (one more copy).
    pub joined_replies: AtomicU64,
    /// Calls answered at once with a timeout, not sent: an earlier call had timed out and the
    /// remote had not answered it yet (the link is still slow).
    pub held_back: AtomicU64,
}

/// The bridge's engine: each call goes to the remote worker and back.
pub struct RemoteEngine {
    session: zenoh::Session,
    publisher: zenoh::pubsub::Publisher<'static>,
    replies: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    _presence: zenoh::pubsub::Subscriber<()>,
    alive: Arc<AtomicBool>,
    endpoint: String,
    timeout: Duration,
    next_id: u64,
    /// Where the last call landed in the remote's memory, modulo [`ALIGN`] (its reply says).
    lands_at: usize,
    /// A call that timed out and whose answer has not arrived (request id, when it was sent):
    /// while it is out, calls are answered at once with a timeout instead of each waiting
    /// `timeout_ms` on a link that has not delivered the last one.
    unanswered: Option<(u64, Instant)>,
    pub traffic: Arc<Traffic>,
    /// What the remote said it serves.
    pub hello: Hello,
}

impl RemoteEngine {
    /// Connect to the spec's remote, wait (until `stop`) for it to serve, check what it serves
    /// against the spec. Returns the engine and how long that took (ms).
    pub fn start(spec: &WorkerSpec, stop: &AtomicBool) -> Result<(RemoteEngine, f64), String> {
        let t0 = Instant::now();
        let remote = spec.settings.remote.clone().ok_or_else(|| format!("tool `{}` is not remote", spec.tool))?;
        let keys = Keys::new(&spec.stack, &spec.tool);
        let cfg = config(&remote, None, Some(&remote.endpoint)).map_err(|e| e.to_string())?;
        let session = zenoh::open(cfg).wait().map_err(|e| format!("zenoh session to {}: {e}", remote.endpoint))?;
        let alive = Arc::new(AtomicBool::new(false));
        let flag = alive.clone();
        let presence = session
            .liveliness()
            .declare_subscriber(&keys.alive)
            .history(true)
            .callback(move |s| flag.store(s.kind() == zenoh::sample::SampleKind::Put, Ordering::SeqCst))
            .wait()
            .map_err(|e| format!("liveliness subscriber: {e}"))?;
        let mut said = Instant::now();
        while !alive.load(Ordering::SeqCst) {
            if stop.load(Ordering::SeqCst) {
                return Err(format!("stopped while waiting for the remote worker at {}", remote.endpoint));
            }
            if said.elapsed() > Duration::from_secs(5) {
                eprintln!(
                    "bridge {}: waiting for the remote worker at {} (`drivingagent worker --remote --stack … --tool {}` there)",
                    spec.tool, remote.endpoint, spec.tool
                );
                said = Instant::now();
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let hello = ask_hello(&session, &keys, &remote.endpoint)?;
        let problems = compare(&hello, spec);
        if !problems.is_empty() {
            return Err(format!(
                "the remote worker at {} (pid {}) does not serve what this stack's profile declares: {}",
                remote.endpoint,
                hello.pid,
                problems.join("; ")
            ));
        }
        let replies =
            session.declare_subscriber(keys.reply.clone()).wait().map_err(|e| format!("reply subscriber: {e}"))?;
        let publisher = session
            .declare_publisher(keys.call.clone())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| format!("call publisher: {e}"))?;
        let engine = RemoteEngine {
            session,
            publisher,
            replies,
            _presence: presence,
            alive,
            endpoint: remote.endpoint.clone(),
            timeout: Duration::from_millis(remote.timeout_ms as u64),
            // Request ids unique to this bridge process: a late reply to a bridge that was
            // restarted never matches a call of its successor.
            next_id: ((std::process::id() as u64) << 32) | 1,
            traffic: Arc::default(),
            lands_at: 0,
            unanswered: None,
            hello,
        };
        Ok((engine, t0.elapsed().as_secs_f64() * 1e3))
    }

    /// The remote's endpoint (`worker.remote.endpoint`).
    pub fn endpoint(&self) -> &str {
        &self.endpoint
    }

    fn gone(&self) -> Failure {
        Failure {
            status: Status::BadCommand,
            message: format!("the remote worker at {} is gone", self.endpoint),
            fatal: true,
        }
    }

    /// A timeout to answer at once, without sending, while an earlier call that timed out is
    /// still unanswered (its late answer, and any older one, is taken off the queue and
    /// dropped here). After ten `timeout_ms` without it the call is given up on and calls are
    /// sent again: a remote that lost it (or hangs) then costs `timeout_ms` per call, as a
    /// slow one did before.
    fn still_unanswered(&mut self) -> Option<Failure> {
        let (id, sent) = self.unanswered?;
        while let Ok(Some(sample)) = self.replies.try_recv() {
            let bytes = sample.payload().to_bytes();
            self.traffic.received_bytes.fetch_add(bytes.len() as u64, Ordering::Relaxed);
            self.traffic.late_replies.fetch_add(1, Ordering::Relaxed);
            if decode(&bytes).is_ok_and(|m| m.request_id == id) {
                self.unanswered = None;
                return None;
            }
        }
        if sent.elapsed() > 10 * self.timeout {
            self.unanswered = None;
            return None;
        }
        self.traffic.held_back.fetch_add(1, Ordering::Relaxed);
        Some(fail(
            Status::Timeout,
            format!(
                "the remote worker at {} has not answered call {id:#x} in {} ms (timed out after {} ms): the link is still slow, this call was not sent",
                self.endpoint,
                sent.elapsed().as_millis(),
                self.timeout.as_millis()
            ),
        ))
    }
}

/// Ask the remote what it serves (its hello), retrying for a few seconds: its queryable is
/// declared before its liveliness token, but the declaration may still be on its way.
fn ask_hello(session: &zenoh::Session, keys: &Keys, endpoint: &str) -> Result<Hello, String> {
    let t0 = Instant::now();
    loop {
        let replies = session
            .get(keys.hello.clone())
            .timeout(Duration::from_millis(500))
            .wait()
            .map_err(|e| format!("hello query to {endpoint}: {e}"))?;
        if let Ok(reply) = replies.recv() {
            let sample = reply.result().map_err(|e| format!("the remote worker at {endpoint} refused hello: {e:?}"))?;
            let bytes = sample.payload().to_bytes();
            return serde_json::from_slice(&bytes)
                .map_err(|e| format!("the remote worker at {endpoint} answered hello with something else: {e}"));
        }
        if t0.elapsed() > Duration::from_secs(5) {
            return Err(format!("the remote worker at {endpoint} is present but did not answer hello within 5 s"));
        }
    }
}

impl Engine for RemoteEngine {
    fn run(&mut self, inputs: &[DirectInput<'_>], publish: &mut Publish<'_>) -> Result<u64, Failure> {
        if !self.alive.load(Ordering::SeqCst) {
            return Err(self.gone());
        }
        if let Some(failure) = self.still_unanswered() {
            return Err(failure);
        }
        let id = self.next_id;
        self.next_id += 1;
        let msg = encode(KIND_CALL, id, 0, 0, self.lands_at, inputs);
        let t = &self.traffic;
        t.calls.fetch_add(1, Ordering::Relaxed);
        t.sent_bytes.fetch_add(msg.len() as u64, Ordering::Relaxed);
        self.publisher
            .put(msg)
            .wait()
            .map_err(|e| fail(Status::BadCommand, format!("sending to the remote at {}: {e}", self.endpoint)))?;
        let t0 = Instant::now();
        loop {
            let left = self.timeout.saturating_sub(t0.elapsed());
            // Wake every 20 ms at most to see whether the remote is still there.
            let got = self.replies.recv_timeout(left.min(Duration::from_millis(20))).map_err(|e| {
                fail(Status::BadCommand, format!("receiving from the remote at {}: {e}", self.endpoint))
            })?;
            let Some(sample) = got else {
                if !self.alive.load(Ordering::SeqCst) {
                    return Err(self.gone());
                }
                if t0.elapsed() >= self.timeout {
                    self.unanswered = Some((id, t0));
                    return Err(fail(
                        Status::Timeout,
                        format!(
                            "the remote worker at {} did not answer within {} ms",
                            self.endpoint,
                            self.timeout.as_millis()
                        ),
                    ));
                }
                continue;
            };
            let bytes = sample.payload().to_bytes();
            t.received_bytes.fetch_add(bytes.len() as u64, Ordering::Relaxed);
            let m = match decode(&bytes) {
                Ok(m) => m,
                Err(e) => {
                    return Err(fail(Status::ModelError, format!("the remote at {} answered: {e}", self.endpoint)));
                }
            };
            if m.request_id != id {
                t.late_replies.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            if matches!(bytes, Cow::Owned(_)) {
                t.joined_replies.fetch_add(1, Ordering::Relaxed);
            }
            return match m.kind {
                KIND_REPLY => {
                    self.lands_at = m.lands_at;
                    publish(&m.tensors)
                }
                KIND_ERROR => {
                    Err(fail(Status::from_code(m.status), format!("on the remote at {}: {}", self.endpoint, m.text)))
                }
                k => Err(fail(
                    Status::ModelError,
                    format!("the remote at {} answered a message of kind {k}", self.endpoint),
                )),
            };
        }
    }

    fn check(&mut self) -> Result<(), String> {
        if self.alive.load(Ordering::SeqCst) {
            Ok(())
        } else {
            Err(format!("the remote worker at {} is gone", self.endpoint))
        }
    }
}

impl Drop for RemoteEngine {
    fn drop(&mut self) {
        let _ = self.session.close().wait();
    }
}

/// Told once the remote serves, with the endpoint it listens on.
pub type OnReady = Box<dyn FnOnce(&str)>;

/// One tensor to encode: dtype, dims, bytes.
pub type TensorBytes<'a> = (DType, &'a [u64], &'a [u8]);

/// The line a remote worker prints on stderr when it stops: its traffic (the transport
/// benchmark reads the numbers from it, in this order).
pub fn traffic_line(tool: &str, calls: u64, received: u64, sent: u64, realigned: u64) -> String {
    format!(
        "remote worker {tool}: {calls} call(s) served, {received} B received, {sent} B sent, {realigned} realigned before the model read them"
    )
}

/// What `drivingagent worker --remote` is given.
pub struct RemoteOpts {
    pub stack: PathBuf,
    pub tool: String,
    /// The endpoint to listen on (default: the stack file's `worker.remote.endpoint`).
    pub listen: Option<String>,
    /// Hold every answer back this long (a slow link, for tests and benchmarks).
    pub delay: Duration,
    /// Told once the remote serves (its token declared), with the endpoint it listens on.
    pub on_ready: Option<OnReady>,
}

/// The spec of a remote tool from its stack file.
pub fn remote_spec(stack: &Path, tool: &str) -> anyhow::Result<WorkerSpec> {
    let spec = WorkerSpec::load(stack, tool).map_err(|e| anyhow::anyhow!(e))?;
    if spec.settings.remote.is_none() {
        anyhow::bail!(
            "tool `{tool}` is not remote in `{}`: its worker has no `remote: Some((endpoint: \"tcp/<host>:<port>\"))`",
            stack.display()
        );
    }
    Ok(spec)
}

/// Check a call's tensors against the profile's inputs (count, dtype, shape, symbols).
fn check_inputs(specs: &[TensorSpec], given: &[OutTensor<'_>]) -> Result<(), String> {
    if given.len() != specs.len() {
        return Err(format!("the model takes {} input(s), the call gives {}", specs.len(), given.len()));
    }
    let mut bound = Vec::new();
    for (spec, (dtype, dims, rank, _)) in specs.iter().zip(given) {
        let dims = &dims[..*rank];
        if *dtype != spec.dtype {
            return Err(format!(
                "input `{}`: expected {} {}, given {dtype} {dims:?}",
                spec.name, spec.dtype, spec.shape
            ));
        }
        accepts_with(&spec.shape.0, dims, &mut bound).map_err(|why| {
            format!("input `{}`: expected {} {}, given {dims:?}: {why}", spec.name, spec.dtype, spec.shape)
        })?;
    }
    Ok(())
}

/// The offset in `b` of the first tensor of `m` (decoded from `b`) that does not sit at an
/// 8-byte aligned address there (ONNX Runtime reads inputs in place), or `None` when all do.
fn first_misaligned(b: &[u8], m: &Message<'_>) -> Option<usize> {
    m.tensors
        .iter()
        .map(|t| t.3.as_ptr() as usize - b.as_ptr() as usize)
        .find(|&offset| !(b.as_ptr() as usize + offset).is_multiple_of(8))
}

/// Serve one remote tool until `stop`: load its model (checked against its profile), listen,
/// declare presence, answer every call.
pub fn serve_remote(mut o: RemoteOpts, stop: &AtomicBool) -> anyhow::Result<()> {
    let spec = remote_spec(&o.stack, &o.tool)?;
    let remote = spec.settings.remote.clone().expect("checked by remote_spec");
    let listen = match &o.listen {
        Some(l) => l.clone(),
        None => remote.endpoint.clone(),
    };
    let (mut engine, load_ms) = OrtEngine::start(&spec).map_err(|e| anyhow::anyhow!("tool `{}`: {e}", spec.tool))?;
    let keys = Keys::new(&spec.stack, &spec.tool);
    let session = zenoh::open(config(&remote, Some(&listen), None)?)
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot listen on {listen}: {e}"))?;
    let hello = serde_json::to_vec(&Hello {
        stack: spec.stack.clone(),
        tool: spec.tool.clone(),
        inputs: spec.inputs.clone(),
        outputs: spec.outputs.clone(),
        load_ms,
        pid: std::process::id(),
    })?;
    let _hello = session
        .declare_queryable(keys.hello.clone())
        .callback(move |q| {
            let key = q.key_expr().clone();
            if let Err(e) = q.reply(key, hello.clone()).wait() {
                tracing::warn!("remote worker: answering hello: {e}");
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("hello queryable: {e}"))?;
    let calls =
        session.declare_subscriber(keys.call.clone()).wait().map_err(|e| anyhow::anyhow!("call subscriber: {e}"))?;
    let replies = session
        .declare_publisher(keys.reply.clone())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow::anyhow!("reply publisher: {e}"))?;
    let token = session
        .liveliness()
        .declare_token(keys.alive.clone())
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness: {e}"))?;
    if let Some(f) = o.on_ready.take() {
        f(&listen);
    }
    // Input tensors are read in place from the received message: the bridge places them
    // for where its previous call landed here (each reply says where), so only a call that
    // lands elsewhere (the first; one after Zenoh changed its framing) is copied to an
    // aligned scratch buffer first, and counted.
    let mut scratch: Vec<u64> = Vec::new();
    let (mut served, mut copies, mut received_bytes, mut sent_bytes) = (0u64, 0u64, 0u64, 0u64);
    while !stop.load(Ordering::SeqCst) {
        let Some(sample) = calls.recv_timeout(Duration::from_millis(100)).map_err(|e| anyhow::anyhow!("recv: {e}"))?
        else {
            continue;
        };
        let received = sample.payload().to_bytes();
        received_bytes += received.len() as u64;
        let lands_at = received.as_ptr() as usize % ALIGN;
        // Decoded once where it was received; again only from the aligned copy.
        let mut decoded = decode(&received);
        if let Some(offset) = decoded.as_ref().ok().and_then(|m| first_misaligned(&received, m)) {
            copies += 1;
            // A lead that puts the tensor (and every tensor placed like it) on 8 bytes.
            let lead = (8 - offset % 8) % 8;
            scratch.clear();
            scratch.resize((lead + received.len()).div_ceil(8), 0);
            let aligned = &mut bytemuck::cast_slice_mut::<u64, u8>(&mut scratch)[lead..lead + received.len()];
            aligned.copy_from_slice(&received);
            decoded = decode(aligned);
        }
        let answer = match decoded {
            Err(e) => {
                tracing::warn!(tool = %spec.tool, "remote worker: a call that is not one: {e}");
                // No request id to answer to when even the header is bad.
                if received.len() >= HEAD && u32_at(&received, 0) == MAGIC {
                    Some(encode_error(u64_at(&received, 8), Status::BadCommand, &e.to_string()))
                } else {
                    None
                }
            }
            Ok(m) if m.kind != KIND_CALL => {
                Some(encode_error(m.request_id, Status::BadCommand, &format!("message kind {} is not a call", m.kind)))
            }
            Ok(m) => Some(match check_inputs(&spec.inputs, &m.tensors) {
                Err(why) => encode_error(m.request_id, Status::ShapeRejected, &why),
                Ok(()) => {
                    let mut inputs: SmallVec<[DirectInput<'_>; MAX_TENSORS]> = SmallVec::new();
                    for (dtype, dims, rank, b) in &m.tensors {
                        inputs.push((*dtype, &dims[..*rank], b));
                    }
                    let t0 = Instant::now();
                    let mut out = None;
                    let r = engine.run(&inputs, &mut |outs: &[OutTensor<'_>]| {
                        let compute = t0.elapsed().as_nanos() as u64;
                        let t: SmallVec<[TensorBytes<'_>; MAX_TENSORS]> =
                            outs.iter().map(|(d, dims, rank, b)| (*d, &dims[..*rank], *b)).collect();
                        out = Some(encode(KIND_REPLY, m.request_id, compute, lands_at as u32, 0, &t));
                        Ok(0)
                    });
                    match (r, out) {
                        (Ok(_), Some(msg)) => msg,
                        (Err(f), _) => encode_error(m.request_id, f.status, &f.message),
                        (Ok(_), None) => encode_error(m.request_id, Status::ModelError, "no outputs"),
                    }
                }
            }),
        };
        served += 1;
        if let Some(msg) = answer {
            if !o.delay.is_zero() {
                std::thread::sleep(o.delay);
            }
            sent_bytes += msg.len() as u64;
            replies.put(msg).wait().map_err(|e| anyhow::anyhow!("reply: {e}"))?;
        }
    }
    drop(token);
    let _ = session.close().wait();
    eprintln!("{}", traffic_line(&spec.tool, served, received_bytes, sent_bytes, copies));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f32_bytes(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    fn call_landing_at(lands_at: usize) -> Vec<u8> {
        let a = f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let b = vec![7u8; 3];
        encode(KIND_CALL, 42, 7, 0, lands_at, &[(DType::F32, &[2, 3], &a), (DType::U8, &[3], &b)])
    }

    /// `msg` copied to an address that is `at` modulo [`ALIGN`], as Zenoh may hand it on.
    fn landed(msg: &[u8], at: usize, buf: &mut Vec<u64>) -> std::ops::Range<usize> {
        buf.clear();
        buf.resize((2 * ALIGN + msg.len()).div_ceil(8), 0);
        let base = buf.as_ptr() as usize;
        let start = (at + ALIGN - base % ALIGN) % ALIGN;
        bytemuck::cast_slice_mut::<u64, u8>(buf)[start..start + msg.len()].copy_from_slice(msg);
        start..start + msg.len()
    }

    /// A call laid out for where the remote said the last one landed is read there in place,
    /// every tensor on a 64-byte boundary; one that lands elsewhere is found misaligned (the
    /// remote copies it, counted) at the offset of its first tensor.
    #[test]
    fn a_call_laid_out_for_where_it_lands_is_aligned_there() {
        let (mut buf, mut other) = (Vec::new(), Vec::new());
        for at in [0, 8, 24, 37, 63] {
            let msg = call_landing_at(at);
            let range = landed(&msg, at, &mut buf);
            let there = &bytemuck::cast_slice::<u64, u8>(&buf)[range];
            let m = decode(there).unwrap();
            assert_eq!(m.tensors[0].3, &f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])[..]);
            for (_, _, _, b) in &m.tensors {
                assert_eq!(b.as_ptr() as usize % ALIGN, 0, "a call laid out for {at} read at {at}");
            }
            assert_eq!(first_misaligned(there, &m), None);
            let range = landed(&msg, at + 4, &mut other);
            let elsewhere = &bytemuck::cast_slice::<u64, u8>(&other)[range];
            let m = decode(elsewhere).unwrap();
            let first = m.tensors[0].3.as_ptr() as usize - elsewhere.as_ptr() as usize;
            assert_eq!(first_misaligned(elsewhere, &m), Some(first), "a call laid out for {at} read at {}", at + 4);
        }
        // A reply carries where its call landed; a call carries 0 there.
        let reply = encode(KIND_REPLY, 1, 0, 37, 0, &[(DType::F32, &[1], &f32_bytes(&[1.0]))]);
        assert_eq!(decode(&reply).unwrap().lands_at, 37);
        assert_eq!(
            (decode(&call_landing_at(37)).unwrap().lands_at, decode(&call_landing_at(37)).unwrap().status),
            (0, 0)
        );
    }

    fn call() -> Vec<u8> {
        call_landing_at(0)
    }

    #[test]
    fn a_call_decodes_to_what_was_encoded_with_every_tensor_64_byte_aligned() {
        let msg = call();
        let m = decode(&msg).unwrap();
        assert_eq!((m.kind, m.request_id, m.aux), (KIND_CALL, 42, 7));
        assert_eq!(m.tensors.len(), 2);
        let (d, dims, rank, b) = m.tensors[0];
        assert_eq!((d, &dims[..rank]), (DType::F32, &[2u64, 3][..]));
        assert_eq!(b, &f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])[..]);
        let (d, dims, rank, b) = m.tensors[1];
        assert_eq!((d, &dims[..rank], b), (DType::U8, &[3u64][..], &[7u8, 7, 7][..]));
        for (_, _, _, b) in &m.tensors {
            assert_eq!((b.as_ptr() as usize - msg.as_ptr() as usize) % ALIGN, 0);
        }
        assert_eq!(msg.len() % ALIGN, 0);
    }

    #[test]
    fn an_error_carries_its_status_and_text() {
        let msg = encode_error(9, Status::ShapeRejected, "input `traj`: dimension 1 is 11, expected 12");
        let m = decode(&msg).unwrap();
        assert_eq!((m.kind, m.request_id, Status::from_code(m.status)), (KIND_ERROR, 9, Status::ShapeRejected));
        assert_eq!(m.text, "input `traj`: dimension 1 is 11, expected 12");
    }

    /// Every way bytes from the network can lie is a typed error naming the field; nothing
    /// panics and nothing reads outside the message.
    #[test]
    fn hostile_messages_are_refused_naming_what_is_wrong() {
        let good = call();
        let set32 = |at: usize, v: u32| {
            let mut b = good.clone();
            b[at..at + 4].copy_from_slice(&v.to_le_bytes());
            b
        };
        let set64 = |at: usize, v: u64| {
            let mut b = good.clone();
            b[at..at + 8].copy_from_slice(&v.to_le_bytes());
            b
        };
        let d0 = HEAD;
        let cases: Vec<(Vec<u8>, WireError)> = vec![
            (good[..10].to_vec(), WireError::Short(10)),
            (set32(0, 0xdead_beef), WireError::Magic(0xdead_beef)),
            (set32(4, 9), WireError::Kind(9)),
            (set32(28, 9), WireError::Count(9)),
            (set32(28, 8)[..HEAD + DESC].to_vec(), WireError::Descriptors { count: 8, size: HEAD + DESC }),
            (set32(d0, 99), WireError::DType { index: 0, code: 99 }),
            (set32(d0 + 4, 7), WireError::Rank { index: 0, rank: 7 }),
            (
                set64(d0 + 8, u64::MAX),
                WireError::Length { index: 0, len: 24, dims: vec![u64::MAX, 3], dtype: DType::F32 },
            ),
            (
                set64(d0 + 8 + 8 * MAX_RANK, good.len() as u64 - 8),
                WireError::Bounds { index: 0, offset: good.len() as u64 - 8, len: 24, size: good.len() },
            ),
            (set64(d0 + 8 + 8 * MAX_RANK, 0), WireError::Bounds { index: 0, offset: 0, len: 24, size: good.len() }),
            (
                set64(d0 + 8 + 8 * MAX_RANK, u64::MAX - 4),
                WireError::Bounds { index: 0, offset: u64::MAX - 4, len: 24, size: good.len() },
            ),
        ];
        for (bytes, want) in cases {
            assert_eq!(decode(&bytes).unwrap_err(), want);
        }
        let mut text = encode_error(1, Status::ModelError, "short");
        text[16..24].copy_from_slice(&1000u64.to_le_bytes());
        assert_eq!(decode(&text).unwrap_err(), WireError::Text { len: 1000, size: text.len() });
        // Any prefix of a good message is refused or decodes within its bytes.
        for n in 0..good.len() {
            let _ = decode(&good[..n]);
        }
    }

    #[test]
    fn inputs_are_checked_against_the_profile_with_symbols_bound_across_them() {
        let spec = |name: &str, shape: &str| TensorSpec {
            name: name.into(),
            field: name.into(),
            dtype: DType::F32,
            shape: ron::from_str(shape).unwrap(),
        };
        let specs = [spec("a", r#"["B", 2]"#), spec("b", r#"["B", 1]"#)];
        let dims = |d: &[u64]| {
            let mut a = [0u64; MAX_RANK];
            a[..d.len()].copy_from_slice(d);
            a
        };
        let ok: [OutTensor<'_>; 2] = [(DType::F32, dims(&[3, 2]), 2, &[]), (DType::F32, dims(&[3, 1]), 2, &[])];
        check_inputs(&specs, &ok).unwrap();
        let bad_b: [OutTensor<'_>; 2] = [(DType::F32, dims(&[3, 2]), 2, &[]), (DType::F32, dims(&[4, 1]), 2, &[])];
        let e = check_inputs(&specs, &bad_b).unwrap_err();
        assert!(e.contains("input `b`") && e.contains("`B` is 3"), "{e}");
        let e = check_inputs(&specs, &ok[..1]).unwrap_err();
        assert!(e.contains("takes 2 input(s), the call gives 1"), "{e}");
        let wrong_type: [OutTensor<'_>; 2] = [(DType::I64, dims(&[3, 2]), 2, &[]), ok[1]];
        assert!(check_inputs(&specs, &wrong_type).unwrap_err().contains("expected f32"));
    }
}
