//! Thin wrappers over iceoryx2: tensor publishers/subscribers that hold samples for reuse,
//! fixed-size message channels, wake-up events, and dead-node cleanup.
//!
//! Every service carries `[u64]` payloads: 8-byte alignment for any element type, one code
//! path for tensors and messages. A tensor sample is written once by its producer and read in
//! place by every consumer; a consumer *holds* samples (up to its hold window) so the memory
//! bank can reuse an output for later frames without a copy. iceoryx2 sizes each publisher's
//! pool from the service settings (subscribers × (buffer + held) + history + loans), so a
//! consumer that holds its full window never starves the publisher; the window is enforced
//! here by releasing the oldest held sample as soon as a newer one has been received (the
//! service allows one borrowed sample beyond the window for that moment).

use std::collections::VecDeque;
use std::mem::MaybeUninit;
use std::time::Duration;

use bytemuck::Pod;
use bytemuck::Zeroable as _;
use drivingagent_schemas::DType;
use drivingagent_schemas::wire::{HEADER_SIZE, TensorView, WireError, WireHeader, WireKind};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

pub type Svc = ipc::Service;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TransportError {
    #[error("iceoryx2 {what} `{name}`: {message}")]
    Service { what: &'static str, name: String, message: String },
    #[error("no shared memory left for a {bytes}-byte sample on `{name}`: {message}")]
    Exhausted { name: String, bytes: usize, message: String },
    #[error(
        "a {bytes}-byte sample on `{name}` is over the service's limit of {limit} bytes (the tool's `worker.max_sample_mib`; unset: {growth} × its tensors at batch 1): not sent",
        growth = drivingagent_schemas::SAMPLE_GROWTH
    )]
    TooLarge { name: String, bytes: usize, limit: usize },
    #[error("malformed sample on `{name}`: {source}")]
    Wire { name: String, source: WireError },
}

fn svc_err(what: &'static str, name: &str, e: impl std::fmt::Debug) -> TransportError {
    TransportError::Service { what, name: name.to_string(), message: format!("{e:?}") }
}

/// Quiet iceoryx2's start-up chatter ("No config file was loaded") unless IOX2_LOG_LEVEL asks.
pub fn init_logging() {
    set_log_level_from_env_or(LogLevel::Error);
}

pub fn node(name: &str) -> Result<Node<Svc>, TransportError> {
    init_logging();
    let node_name: NodeName = name.try_into().map_err(|e| svc_err("node name", name, e))?;
    let mut config = Config::global_config().clone();
    config.defaults.publish_subscribe.subscriber_expired_connection_buffer = EXPIRED_CONNECTIONS;
    NodeBuilder::new()
        .name(&node_name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| svc_err("node", name, e))
}

/// How many connections to publishers that went away a subscriber keeps while it still holds
/// their samples (iceoryx2's `subscriber_expired_connection_buffer`, 128 by default). Every
/// receive scans the subscriber's connection slots, the expired ones' included, whether or not
/// anything came: at 128 that scan was about half of what the scheduler spent taking the
/// background refreshes' replies each frame. A publisher here goes away when its worker
/// restarts, a few at a time. At least every service's `subscriber_max_borrowed_samples` here
/// (the frames service's 9 is the largest): below that iceoryx2 warns and raises it.
pub const EXPIRED_CONNECTIONS: usize = 16;

fn service_name(name: &str) -> Result<ServiceName, TransportError> {
    name.try_into().map_err(|e| svc_err("service name", name, e))
}

/// Remove what dead processes left behind (their nodes, ports and shared memory). Returns how
/// many dead nodes were cleaned.
pub fn clean_dead_nodes() -> usize {
    init_logging();
    let mut cleaned = 0;
    let _ = Node::<Svc>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// Names of the services that currently exist under `prefix`.
pub fn services_under(prefix: &str) -> Vec<String> {
    init_logging();
    let mut found = Vec::new();
    let _ = <Svc as iceoryx2::service::Service>::list(Config::global_config(), |s| {
        let name = s.static_details.name().to_string();
        if name.starts_with(prefix) {
            found.push(name);
        }
        CallbackProgression::Continue
    });
    found
}

/// How a tensor service is sized. All sides of a service must use the same sizing.
#[derive(Clone, Copy, Debug)]
pub struct Sizing {
    pub max_subscribers: usize,
    /// Samples a subscriber may hold (the reuse window).
    pub hold: usize,
    /// Samples delivered but not yet received, per subscriber.
    pub buffer: usize,
    /// Samples replayed to a late subscriber (a restarted worker).
    pub history: usize,
}

impl Default for Sizing {
    fn default() -> Self {
        Sizing { max_subscribers: 4, hold: 4, buffer: 2, history: 0 }
    }
}

/// The iceoryx2 publish-subscribe settings a tensor service is opened with — what an outside
/// peer (a simulator, a recorder) must open it with too (`drivingagent describe` prints them).
/// Payload type `[u64]`, no user header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ServiceSettings {
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub subscriber_max_buffer_size: usize,
    pub subscriber_max_borrowed_samples: usize,
    pub history_size: usize,
    pub enable_safe_overflow: bool,
}

impl Sizing {
    pub fn settings(self) -> ServiceSettings {
        ServiceSettings {
            max_publishers: 2,
            max_subscribers: self.max_subscribers,
            subscriber_max_buffer_size: self.buffer.max(1),
            subscriber_max_borrowed_samples: self.hold.max(1) + 1,
            history_size: self.history,
            enable_safe_overflow: true,
        }
    }
}

fn open_pubsub(
    node: &Node<Svc>,
    name: &str,
    sizing: Sizing,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u64], ()>, TransportError> {
    let st = sizing.settings();
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<[u64]>()
        .max_publishers(st.max_publishers)
        .max_subscribers(st.max_subscribers)
        .subscriber_max_buffer_size(st.subscriber_max_buffer_size)
        .subscriber_max_borrowed_samples(st.subscriber_max_borrowed_samples)
        .history_size(st.history_size)
        .enable_safe_overflow(st.enable_safe_overflow)
        .open_or_create()
        .map_err(|e| {
            let mut err = svc_err("publish-subscribe service", name, e);
            if let TransportError::Service { message, .. } = &mut err
                && incompatible(message)
            {
                message.push_str(&format!(
                    " (the service exists with settings this process cannot use: another process created it first \
                     with other ones, e.g. iceoryx2's defaults; open it with exactly these: {st:?} — \
                     `drivingagent describe <stack>` prints them, the Python client uses them)"
                ));
            }
            err
        })
}

/// An open error that means "the existing service was created with other settings or types".
fn incompatible(message: &str) -> bool {
    message.contains("DoesNotSupport") || message.contains("Incompatible")
}

/// Writes tensor samples: header + tensors, each tensor written in place by the caller.
pub struct TensorPublisher {
    name: String,
    publisher: Publisher<Svc, [u64], ()>,
    sequence: u64,
    /// The largest sample (bytes) this publisher sends; a larger one is refused before any
    /// shared memory is touched ([`TransportError::TooLarge`]).
    limit_bytes: usize,
    /// A sample loaned ahead of need by [`TensorPublisher::prepare`], and the size of the
    /// last one sent (words).
    spare: Option<iceoryx2::sample_mut_uninit::SampleMutUninit<Svc, [MaybeUninit<u64>], ()>>,
    last_words: usize,
    /// The largest sample loaned so far (words): a larger one makes iceoryx2 create a new
    /// segment, which needs room in /dev/shm first (see `publish`).
    grown_to: usize,
    /// Samples in the publisher's pool (what iceoryx2 sizes a segment for).
    pool: usize,
}

/// The header fields of a sample to publish.
#[derive(Clone, Copy, Debug)]
pub struct SampleMeta {
    pub kind: WireKind,
    pub request_id: u64,
    pub frame_id: u64,
    pub event_time_ns: u64,
    /// Response timing: the model's time, and when the service of the command began (its
    /// `service_ns` is measured up to the moment the header is written).
    pub compute_ns: u64,
    pub started: Option<std::time::Instant>,
    pub flags: u32,
}

impl SampleMeta {
    pub fn request(request_id: u64, frame_id: u64, event_time_ns: u64) -> SampleMeta {
        SampleMeta {
            kind: WireKind::Request,
            request_id,
            frame_id,
            event_time_ns,
            compute_ns: 0,
            started: None,
            flags: 0,
        }
    }
}

impl TensorPublisher {
    /// A publisher whose samples start at `initial_bytes` and may grow to
    /// [`SAMPLE_GROWTH`](drivingagent_schemas::SAMPLE_GROWTH) times that
    /// ([`with_limit`](Self::with_limit) sets another limit).
    pub fn open(node: &Node<Svc>, name: &str, sizing: Sizing, initial_bytes: usize) -> Result<Self, TransportError> {
        let service = open_pubsub(node, name, sizing)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(initial_bytes.div_ceil(8).max(HEADER_SIZE / 8 + 8))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(MAX_LOANS)
            .create()
            .map_err(|e| svc_err("publisher", name, e))?;
        Ok(TensorPublisher {
            name: name.to_string(),
            publisher,
            sequence: 0,
            limit_bytes: initial_bytes.saturating_mul(drivingagent_schemas::SAMPLE_GROWTH),
            spare: None,
            last_words: 0,
            grown_to: initial_bytes.div_ceil(8).max(HEADER_SIZE / 8 + 8),
            pool: pool_samples(sizing.settings(), MAX_LOANS),
        })
    }

    /// Fault in every page of the publisher's data segment now, so that no sample's first use
    /// pays for it on the control path. The segment is a tmpfs file that the kernel fills a
    /// page at a time on first write: a 128 KiB frame written into a sample not used before
    /// took 150–170 µs instead of ~12, and each of the pool's samples is new once (the first
    /// frames, and again when a background reader starts holding more of them). Uses
    /// `madvise(MADV_POPULATE_WRITE)`, which maps the pages writable without changing what they
    /// hold and fails (instead of a SIGBUS) when /dev/shm has no room. Returns the bytes
    /// faulted in; only the segment that holds the current sample size (not ones a later
    /// growth creates).
    pub fn prefault(&mut self) -> Result<usize, TransportError> {
        let sample = self.publisher.loan_slice_uninit(self.grown_to).map_err(|e| TransportError::Exhausted {
            name: self.name.clone(),
            bytes: self.grown_to * 8,
            message: format!("{e:?}"),
        })?;
        let at = sample.payload().as_ptr() as usize;
        drop(sample);
        let maps = std::fs::read_to_string("/proc/self/maps").map_err(|e| svc_err("prefault", &self.name, e))?;
        let (start, end) = maps
            .lines()
            .find_map(|l| {
                let (a, b) = l.split_whitespace().next()?.split_once('-')?;
                let (a, b) = (usize::from_str_radix(a, 16).ok()?, usize::from_str_radix(b, 16).ok()?);
                (a <= at && at < b).then_some((a, b))
            })
            .ok_or_else(|| svc_err("prefault", &self.name, "the sample is in no mapping of /proc/self/maps"))?;
        // SAFETY: [start, end) is one whole mapping of this process (the publisher's segment,
        // which it keeps mapped); MADV_POPULATE_WRITE only faults its pages in, contents kept.
        if unsafe { libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_POPULATE_WRITE) } != 0 {
            let e = std::io::Error::last_os_error();
            return Err(TransportError::Exhausted {
                name: self.name.clone(),
                bytes: end - start,
                message: format!("faulting in the segment: {e}{}", shm_free_hint()),
            });
        }
        Ok(end - start)
    }

    /// Refuse samples over `bytes` (header and tensors) from now on.
    pub fn with_limit(mut self, bytes: usize) -> Self {
        self.limit_bytes = bytes;
        self
    }

    pub fn limit(&self) -> usize {
        self.limit_bytes
    }

    /// Loan the next sample now, sized like the last one sent, so that the next `publish`
    /// finds it ready. A worker calls this while it waits for its next command: after a model
    /// has walked a large tensor the loan's bookkeeping in shared memory is cold (some
    /// microseconds), and here it is off the call's path. A spare of another size than the
    /// next outputs is released and a fitting one loaned then; failing to loan here is not an
    /// error (`publish` loans and reports).
    pub fn prepare(&mut self) {
        if self.spare.is_none() && self.last_words > 0 {
            self.spare = self.publisher.loan_slice_uninit(self.last_words).ok();
        }
    }

    /// Loan one sample sized for `tensors` (dtype, dims), let `fill(i, bytes)` write tensor `i`
    /// in place, and send it. Returns the sample's sequence number.
    pub fn publish(
        &mut self,
        meta: SampleMeta,
        tensors: &[(DType, &[u64])],
        mut fill: impl FnMut(usize, &mut [u8]),
    ) -> Result<u64, TransportError> {
        let fill_all = |parts: &mut [&mut [u8]]| -> Result<SampleMeta, std::convert::Infallible> {
            for (i, part) in parts.iter_mut().enumerate() {
                fill(i, part);
            }
            Ok(meta)
        };
        // The header's `copy_ns` is the time `fill` took: the callers copy.
        let sent = self.loan_write_send(tensors, fill_all, true)?;
        Ok(sent.unwrap_or_else(|never| match never {}))
    }

    /// Loan one sample sized for `tensors` (dtype, dims) and hand `write` every tensor's bytes
    /// in it at once, to be written in place (a worker lets ONNX Runtime write its outputs
    /// there); `write` returns the sample's header fields, known only once the tensors are
    /// written (the model's time), and the sample is sent. If `write` fails the sample is
    /// returned to the pool unsent and its error handed back (the inner `Err`); the sequence
    /// does not advance.
    /// The header's `copy_ns` is 0: nothing was copied.
    pub fn publish_in_place<E>(
        &mut self,
        tensors: &[(DType, &[u64])],
        write: impl FnOnce(&mut [&mut [u8]]) -> Result<SampleMeta, E>,
    ) -> Result<Result<u64, E>, TransportError> {
        self.loan_write_send(tensors, write, false)
    }

    fn loan_write_send<E>(
        &mut self,
        tensors: &[(DType, &[u64])],
        write: impl FnOnce(&mut [&mut [u8]]) -> Result<SampleMeta, E>,
        copies: bool,
    ) -> Result<Result<u64, E>, TransportError> {
        if tensors.len() > drivingagent_schemas::wire::MAX_TENSORS {
            return Err(TransportError::Exhausted {
                name: self.name.clone(),
                bytes: 0,
                message: format!("{} tensors > {}", tensors.len(), drivingagent_schemas::wire::MAX_TENSORS),
            });
        }
        let mut all = [drivingagent_schemas::wire::TensorDesc::zeroed(); drivingagent_schemas::wire::MAX_TENSORS];
        let total = drivingagent_schemas::wire::layout_into(tensors, &mut all);
        let descs = &all[..tensors.len()];
        if total > self.limit_bytes {
            return Err(TransportError::TooLarge { name: self.name.clone(), bytes: total, limit: self.limit_bytes });
        }
        let words = total.div_ceil(8);
        // The spare serves if the outputs are the size of the last ones (a fixed-shape model).
        let spare = self.spare.take().filter(|s| s.payload().len() == words);
        if spare.is_none() && words > self.grown_to {
            // iceoryx2 grows the service by creating a larger segment, and writes into it as it
            // does: a sparse tmpfs file, so on a full /dev/shm that write is a SIGBUS inside the
            // loan, where no error can be returned. Check for room first (a conservative
            // estimate: the whole pool at the next power of two), and refuse by name.
            let need = (self.pool as u64) * (words * 8).next_power_of_two() as u64 + (64 << 10);
            if let Some(free) = shm_free()
                && free < need + need / 8
            {
                return Err(TransportError::Exhausted {
                    name: self.name.clone(),
                    bytes: total,
                    message: format!(
                        "growing the service to {}-byte samples needs about {} KiB of /dev/shm ({} samples in its pool){}",
                        total,
                        need >> 10,
                        self.pool,
                        shm_free_hint()
                    ),
                });
            }
        }
        let mut sample = match spare {
            Some(s) => s,
            None => self.publisher.loan_slice_uninit(words).map_err(|e| TransportError::Exhausted {
                name: self.name.clone(),
                bytes: total,
                message: format!("{e:?}{}", shm_free_hint()),
            })?,
        };
        if words > self.grown_to {
            // The loan grew the service into a new segment: a sparse file until written. Commit
            // it now, so /dev/shm filling from here on is this error, not a SIGBUS later.
            commit_shared_memory().map_err(|e| match e {
                TransportError::Exhausted { message, .. } => {
                    TransportError::Exhausted { name: self.name.clone(), bytes: total, message }
                }
                other => other,
            })?;
            self.grown_to = words;
        }
        self.last_words = words;
        let (meta, copy_ns) = {
            let payload: &mut [MaybeUninit<u64>] = sample.payload_mut();
            // SAFETY: the payload is `words` u64s of shared memory we hold exclusively until
            // `send`, 8-byte aligned, so `words * 8` bytes are valid for writes as `u8` (no
            // alignment or validity invariant). The bytes may be uninitialised: `write` only
            // writes its tensors' bytes (the callers copy into them or let ONNX Runtime write
            // them), and every other byte is written below before anything reads the sample.
            let bytes: &mut [u8] =
                unsafe { std::slice::from_raw_parts_mut(payload.as_mut_ptr().cast::<u8>(), words * 8) };
            // The gaps first: the header's room, the alignment gap before each tensor (at most
            // 63 bytes), the tail.
            let mut end = HEADER_SIZE;
            for d in descs {
                bytes[end..d.byte_offset as usize].fill(0);
                end = (d.byte_offset + d.byte_len) as usize;
            }
            bytes[end..].fill(0);
            // Then the tensors, handed over as disjoint slices of the payload.
            let mut parts: smallvec::SmallVec<[&mut [u8]; drivingagent_schemas::wire::MAX_TENSORS]> =
                smallvec::SmallVec::new();
            let mut rest = &mut bytes[HEADER_SIZE..];
            let mut at = HEADER_SIZE;
            for d in descs {
                let (_, tail) = rest.split_at_mut(d.byte_offset as usize - at);
                let (part, tail) = tail.split_at_mut(d.byte_len as usize);
                parts.push(part);
                rest = tail;
                at = (d.byte_offset + d.byte_len) as usize;
            }
            let t0 = std::time::Instant::now();
            let meta = match write(&mut parts) {
                Ok(meta) => meta,
                // The sample drops unsent, back to the pool.
                Err(e) => return Ok(Err(e)),
            };
            (meta, t0.elapsed().as_nanos() as u64)
        };
        self.sequence += 1;
        let mut header = WireHeader::new(meta.kind, meta.request_id, meta.frame_id, meta.event_time_ns);
        header.sequence = self.sequence;
        header.set_tensors(descs);
        header.compute_ns = meta.compute_ns;
        header.flags = meta.flags;
        header.copy_ns = if copies { copy_ns } else { 0 };
        header.service_ns = meta.started.map_or(0, |s| s.elapsed().as_nanos() as u64);
        header.started_ns =
            meta.started.map_or(0, |s| crate::protocol::monotonic_ns().saturating_sub(s.elapsed().as_nanos() as u64));
        {
            let payload: &mut [MaybeUninit<u64>] = sample.payload_mut();
            // SAFETY: as above; the header's bytes are the first HEADER_SIZE of the payload.
            let bytes: &mut [u8] =
                unsafe { std::slice::from_raw_parts_mut(payload.as_mut_ptr().cast::<u8>(), HEADER_SIZE) };
            bytes.copy_from_slice(bytemuck::bytes_of(&header));
        }
        // SAFETY: every byte of the payload was written above: the header, each tensor (by
        // `write`, which returned Ok), and the zeroed gaps between and after them.
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(|e| svc_err("send", &self.name, e))?;
        Ok(Ok(self.sequence))
    }

    pub fn name(&self) -> &str {
        &self.name
    }
}

/// Commits the shared memory this process maps, so that a `/dev/shm` that fills later cannot
/// kill it. A tmpfs file is sparse: iceoryx2 zeroes (and so commits) each data segment when it
/// creates it, but not its other segments (service state, the queues of each connection
/// between two ports), whose pages are allocated on first write — and a write to a page the
/// full tmpfs cannot allocate is a SIGBUS, not an error. `commit_new` reads `/proc/self/maps`
/// and `fallocate`s every `/dev/shm` file mapped since its last call (connections appear when
/// ports first meet, so the worker looks at each heartbeat, through
/// [`ShmCommit::commit_if_mapped`] — a connection's file is shared by both ports, so that
/// commits the client's side too):
/// the memory is then allocated up front, and a full `/dev/shm` is an error here, by name,
/// instead of a crash later.
pub struct ShmCommit {
    /// (device, inode) of every file committed, as `/proc/self/maps` names them.
    done: std::collections::HashSet<(u64, u64)>,
    /// `/proc/self/maps`, read into the same buffer each time (no allocation once it is big
    /// enough and nothing is new: the worker's zero-allocation serving loop calls this).
    buf: Vec<u8>,
    /// Bytes committed so far (the files' sizes).
    pub bytes: u64,
    /// The process's `VmSize` (kB) at the last scan, and the looks since that skipped one
    /// ([`ShmCommit::commit_if_mapped`]).
    vm_kb: u64,
    skipped: u32,
    /// Scans of `/proc/self/maps` so far.
    pub scans: u64,
}

impl Default for ShmCommit {
    fn default() -> Self {
        ShmCommit {
            done: std::collections::HashSet::with_capacity(1024),
            buf: Vec::with_capacity(64 << 10),
            bytes: 0,
            vm_kb: 0,
            skipped: 0,
            scans: 0,
        }
    }
}

/// A look that finds the address space unchanged skips the scan, except every this many looks
/// (see [`ShmCommit::commit_if_mapped`]).
pub const COMMIT_RESCAN_EVERY: u32 = 25;

impl ShmCommit {
    /// [`ShmCommit::commit_new`], if the process may have mapped something since the last scan:
    /// its `VmSize` (`/proc/self/status`, a few microseconds) changed, or the last
    /// [`COMMIT_RESCAN_EVERY`] looks skipped. A worker looks at every heartbeat, and reading
    /// `/proc/self/maps` costs far more than the status file in a worker of the reference stack
    /// (over a thousand mappings). The rescan covers a mapping that
    /// replaced one of the same size between two looks (a reconnection): it is committed at
    /// most that many heartbeats late. Returns how many files were new (0 when skipped).
    pub fn commit_if_mapped(&mut self) -> Result<usize, TransportError> {
        let vm_kb = self.vm_size_kb();
        if vm_kb.is_some_and(|kb| kb == self.vm_kb) && self.skipped + 1 < COMMIT_RESCAN_EVERY {
            self.skipped += 1;
            return Ok(0);
        }
        self.skipped = 0;
        self.vm_kb = vm_kb.unwrap_or(0);
        self.commit_new()
    }

    /// `VmSize` of `/proc/self/status` in kB, read into the scan's buffer (no allocation).
    fn vm_size_kb(&mut self) -> Option<u64> {
        use std::io::Read;
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        let read = std::fs::File::open("/proc/self/status").and_then(|mut f| f.read_to_end(&mut buf));
        let kb = read.ok().and_then(|_| {
            let line = buf.split(|&b| b == b'\n').find(|l| l.starts_with(b"VmSize:"))?;
            let value = line[7..].iter().filter(|b| b.is_ascii_digit()).fold(0u64, |v, &b| v * 10 + (b - b'0') as u64);
            Some(value)
        });
        self.buf = buf;
        kb
    }

    /// Commit every shared-memory file mapped since the last call. Returns how many were new.
    pub fn commit_new(&mut self) -> Result<usize, TransportError> {
        use std::io::Read;
        self.scans += 1;
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        let read = std::fs::File::open("/proc/self/maps").and_then(|mut f| f.read_to_end(&mut buf));
        let result = match read {
            Ok(_) => self.commit_listed(&buf),
            Err(e) => Err(svc_err("commit", "/proc/self/maps", e)),
        };
        self.buf = buf;
        result
    }

    fn commit_listed(&mut self, maps: &[u8]) -> Result<usize, TransportError> {
        let mut new = 0;
        for line in maps.split(|&b| b == b'\n') {
            // address perms offset dev inode path
            let mut fields = line.split(|&b| b == b' ').filter(|f| !f.is_empty());
            let (Some(dev), Some(inode), Some(path)) = (fields.nth(3), fields.next(), fields.next()) else { continue };
            if !path.starts_with(b"/dev/shm/") {
                continue;
            }
            let key = (parse_dev(dev), parse_dec(inode));
            if self.done.contains(&key) {
                continue;
            }
            let Ok(path) = std::str::from_utf8(path) else { continue };
            let Ok(file) = std::fs::OpenOptions::new().read(true).write(true).open(path) else { continue };
            let len = file.metadata().map(|m| m.len()).unwrap_or(0);
            // SAFETY: fallocate on a descriptor we own; mode 0 allocates the range inside the
            // file's size without changing its contents or size.
            let rc = unsafe { libc::fallocate(std::os::fd::AsRawFd::as_raw_fd(&file), 0, 0, len as libc::off_t) };
            if rc != 0 {
                let e = std::io::Error::last_os_error();
                return Err(TransportError::Exhausted {
                    name: path.to_string(),
                    bytes: len as usize,
                    message: format!("cannot commit its memory: {e}{}", shm_free_hint()),
                });
            }
            self.done.insert(key);
            self.bytes += len;
            new += 1;
        }
        Ok(new)
    }
}

/// `/proc/<pid>/maps`'s device field, `major:minor` in hex, as one number.
fn parse_dev(f: &[u8]) -> u64 {
    f.iter().filter(|&&b| b != b':').fold(0u64, |v, &b| (v << 4) | (b as char).to_digit(16).unwrap_or(0) as u64)
}

fn parse_dec(f: &[u8]) -> u64 {
    f.iter().fold(0u64, |v, &b| v.wrapping_mul(10).wrapping_add(b.wrapping_sub(b'0') as u64))
}

/// The process's one [`ShmCommit`]: commit what this process maps and has not committed yet.
/// The worker calls it before it announces anything (at its heartbeats it calls
/// [`commit_shared_memory_if_mapped`]), the client when its workers are ready, and a publisher
/// whenever a larger sample made it map a new segment.
pub fn commit_shared_memory() -> Result<usize, TransportError> {
    with_commit(ShmCommit::commit_new)
}

/// [`commit_shared_memory`] at a periodic look (the worker's heartbeat): skips the scan while
/// the address space is unchanged ([`ShmCommit::commit_if_mapped`]).
pub fn commit_shared_memory_if_mapped() -> Result<usize, TransportError> {
    with_commit(ShmCommit::commit_if_mapped)
}

fn with_commit(f: impl FnOnce(&mut ShmCommit) -> Result<usize, TransportError>) -> Result<usize, TransportError> {
    static COMMIT: std::sync::Mutex<Option<ShmCommit>> = std::sync::Mutex::new(None);
    let mut guard = COMMIT.lock().unwrap_or_else(|p| p.into_inner());
    f(guard.get_or_insert_with(ShmCommit::default))
}

/// Loans a tensor publisher may hold at once (one being written, one spare).
const MAX_LOANS: usize = 2;

/// How many samples iceoryx2 puts in a publisher's pool: every subscriber's buffer and borrows,
/// the history, and the publisher's own loans.
pub fn pool_samples(st: ServiceSettings, max_loans: usize) -> usize {
    st.max_subscribers * (st.subscriber_max_buffer_size + st.subscriber_max_borrowed_samples)
        + st.history_size
        + max_loans
}

/// (free, total) bytes of `/dev/shm`.
fn shm_space() -> Option<(u64, u64)> {
    let path = c"/dev/shm";
    // SAFETY: statvfs writes one struct we own; the path is a valid C string.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    if unsafe { libc::statvfs(path.as_ptr(), &mut st) } != 0 {
        return None;
    }
    Some((st.f_bavail as u64 * st.f_frsize as u64, st.f_blocks as u64 * st.f_frsize as u64))
}

/// Free bytes in `/dev/shm` (None: cannot tell).
pub fn shm_free() -> Option<u64> {
    shm_space().map(|(free, _)| free)
}

/// What is left in `/dev/shm`, for an error that may come from it being full ("" if unknown).
fn shm_free_hint() -> String {
    match shm_space() {
        Some((free, total)) => format!(" (/dev/shm has {} KiB free of {} KiB)", free >> 10, total >> 10),
        None => String::new(),
    }
}

/// A received tensor sample, read in place. Holding it keeps it loaned from its publisher.
pub struct HeldSample {
    sample: Sample<Svc, [u64], ()>,
    pub header: WireHeader,
}

impl HeldSample {
    pub fn bytes(&self) -> &[u8] {
        bytemuck::cast_slice(self.sample.payload())
    }

    pub fn sequence(&self) -> u64 {
        self.header.sequence
    }

    /// Tensor `i`: its validated descriptor and its bytes, in shared memory.
    pub fn tensor(&self, i: usize) -> Result<(TensorView<'_>, &[u8]), WireError> {
        let bytes = self.bytes();
        if i >= self.header.tensor_count as usize {
            return Err(WireError::TooManyTensors(i as u32));
        }
        let view = self.header.tensor(i, bytes.len())?;
        let start = view.byte_offset;
        Ok((view, &bytes[start..start + view.byte_len]))
    }

    /// Tensor `i` as f32 values, in place; a tensor of another dtype is an error, not a panic.
    pub fn f32s(&self, i: usize) -> Result<&[f32], WireError> {
        let (view, bytes) = self.tensor(i)?;
        if view.dtype != DType::F32 {
            return Err(WireError::WrongDType { index: i, expected: DType::F32, found: view.dtype });
        }
        // Offsets are 64-byte aligned in an 8-byte aligned sample and the length was checked
        // against the shape, so this cast cannot fail; say so if it ever does.
        bytemuck::try_cast_slice(bytes).map_err(|_| WireError::Misaligned {
            index: i,
            offset: view.byte_offset as u64,
            align: 4,
        })
    }
}

/// Receives tensor samples and holds the most recent ones (the hold window).
pub struct TensorSubscriber {
    name: String,
    subscriber: Subscriber<Svc, [u64], ()>,
    held: VecDeque<HeldSample>,
    hold: usize,
}

impl TensorSubscriber {
    pub fn open(node: &Node<Svc>, name: &str, sizing: Sizing) -> Result<Self, TransportError> {
        let service = open_pubsub(node, name, sizing)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(sizing.buffer.max(1))
            .create()
            .map_err(|e| svc_err("subscriber", name, e))?;
        Ok(TensorSubscriber { name: name.to_string(), subscriber, held: VecDeque::new(), hold: sizing.hold.max(1) })
    }

    /// Receive everything pending, keeping the newest `hold` samples. Returns how many arrived.
    /// A malformed sample is dropped and reported after the others were received.
    pub fn drain(&mut self) -> Result<usize, TransportError> {
        self.drain_with(|_| {})
    }

    /// As [`drain`](Self::drain), calling `seen` with the header of each sample that arrived.
    pub fn drain_with(&mut self, mut seen: impl FnMut(&WireHeader)) -> Result<usize, TransportError> {
        self.drain_until(|h| {
            seen(h);
            true
        })
    }

    /// As [`drain_with`](Self::drain_with), but stop as soon as `seen` returns false: a
    /// reader that knows how many samples it is owed spares itself the receive that finds the
    /// queue empty (each receive scans the subscriber's connections). Samples left in the queue
    /// are received by the next drain.
    pub fn drain_until(&mut self, mut seen: impl FnMut(&WireHeader) -> bool) -> Result<usize, TransportError> {
        let mut n = 0;
        let mut bad = None;
        loop {
            // The service lets a subscriber borrow hold + 1 samples: with the window full, the
            // next one can still be received before the oldest is released.
            match self.subscriber.receive() {
                Ok(Some(sample)) => {
                    n += 1;
                    let bytes: &[u8] = bytemuck::cast_slice(sample.payload());
                    match WireHeader::read(bytes) {
                        Ok(header) => {
                            let more = seen(&header);
                            self.held.push_back(HeldSample { sample, header });
                            if self.held.len() > self.hold {
                                self.held.pop_front();
                            }
                            if !more {
                                break;
                            }
                        }
                        Err(source) => bad = Some(source),
                    }
                }
                Ok(None) => break,
                Err(e) => return Err(svc_err("receive", &self.name, e)),
            }
        }
        match bad {
            Some(source) => Err(TransportError::Wire { name: self.name.clone(), source }),
            None => Ok(n),
        }
    }

    pub fn find(&self, sequence: u64) -> Option<&HeldSample> {
        self.held.iter().rev().find(|s| s.sequence() == sequence)
    }

    pub fn latest(&self) -> Option<&HeldSample> {
        self.held.back()
    }

    pub fn held_sequences(&self) -> impl Iterator<Item = u64> + '_ {
        self.held.iter().map(HeldSample::sequence)
    }

    /// The held samples, oldest first.
    pub fn held(&self) -> impl Iterator<Item = &HeldSample> + '_ {
        self.held.iter()
    }

    pub fn hold(&self) -> usize {
        self.hold
    }

    /// Release every held sample.
    pub fn release_all(&mut self) {
        self.held.clear();
    }
}

/// Publishes fixed-size `Pod` messages.
pub struct MsgPublisher<T: Pod> {
    name: String,
    publisher: Publisher<Svc, [u64], ()>,
    _t: std::marker::PhantomData<T>,
}

fn open_msg_service(
    node: &Node<Svc>,
    name: &str,
    buffer: usize,
    history: usize,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u64], ()>, TransportError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<[u64]>()
        .max_publishers(4)
        .max_subscribers(8)
        .subscriber_max_buffer_size(buffer)
        .subscriber_max_borrowed_samples(2)
        .history_size(history)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| svc_err("message service", name, e))
}

impl<T: Pod> MsgPublisher<T> {
    pub fn open(node: &Node<Svc>, name: &str, buffer: usize, history: usize) -> Result<Self, TransportError> {
        let service = open_msg_service(node, name, buffer, history)?;
        let words = std::mem::size_of::<T>() / 8;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(words)
            .create()
            .map_err(|e| svc_err("publisher", name, e))?;
        Ok(MsgPublisher { name: name.to_string(), publisher, _t: Default::default() })
    }

    pub fn send(&self, msg: &T) -> Result<(), TransportError> {
        let words: &[u64] = bytemuck::cast_slice(bytemuck::bytes_of(msg));
        let sample = self.publisher.loan_slice_uninit(words.len()).map_err(|e| svc_err("loan", &self.name, e))?;
        let sample = sample.write_from_slice(words);
        sample.send().map_err(|e| svc_err("send", &self.name, e))?;
        Ok(())
    }
}

/// Receives fixed-size `Pod` messages (copied out: they are a few hundred bytes).
pub struct MsgSubscriber<T: Pod> {
    name: String,
    subscriber: Subscriber<Svc, [u64], ()>,
    /// Messages of another size than `T` received so far (skipped: not ours to interpret).
    malformed: std::cell::Cell<u64>,
    _t: std::marker::PhantomData<T>,
}

impl<T: Pod> MsgSubscriber<T> {
    pub fn open(node: &Node<Svc>, name: &str, buffer: usize, history: usize) -> Result<Self, TransportError> {
        let service = open_msg_service(node, name, buffer, history)?;
        let subscriber =
            service.subscriber_builder().buffer_size(buffer).create().map_err(|e| svc_err("subscriber", name, e))?;
        Ok(MsgSubscriber { name: name.to_string(), subscriber, malformed: Default::default(), _t: Default::default() })
    }

    pub fn try_recv(&self) -> Result<Option<T>, TransportError> {
        loop {
            match self.subscriber.receive() {
                Ok(Some(sample)) => {
                    let bytes: &[u8] = bytemuck::cast_slice(sample.payload());
                    if bytes.len() == std::mem::size_of::<T>() {
                        return Ok(Some(bytemuck::pod_read_unaligned(bytes)));
                    }
                    // A message of the wrong size is not ours to interpret: skip it, counted.
                    self.malformed.set(self.malformed.get() + 1);
                }
                Ok(None) => return Ok(None),
                Err(e) => return Err(svc_err("receive", &self.name, e)),
            }
        }
    }

    /// How many messages of another size than `T` arrived (and were skipped).
    pub fn malformed(&self) -> u64 {
        self.malformed.get()
    }
}

/// Notifiers an event service admits: `supervisor/wake` has one per worker, `client/wake`
/// one per worker, `client/reports` one per worker and the supervisor (a tool's wake-up, the
/// client alone). A stack of more than 63 tools fails its start with a transport error
/// naming the service.
pub const MAX_NOTIFIERS: usize = 64;

fn event_service(
    node: &Node<Svc>,
    name: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<Svc>, TransportError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(MAX_NOTIFIERS)
        .max_listeners(4)
        .open_or_create()
        .map_err(|e| svc_err("event service", name, e))
}

/// The sending end of a wake-up event.
pub fn notifier(node: &Node<Svc>, name: &str) -> Result<Notifier<Svc>, TransportError> {
    event_service(node, name)?.notifier_builder().create().map_err(|e| svc_err("notifier", name, e))
}

/// The waiting end of a wake-up event.
pub fn listener(node: &Node<Svc>, name: &str) -> Result<Listener<Svc>, TransportError> {
    event_service(node, name)?.listener_builder().create().map_err(|e| svc_err("listener", name, e))
}

/// How long a spinning wait polls without giving its core away (see [`wait_for`]).
pub const TIGHT_SPIN: Duration = Duration::from_micros(5);

/// Between two polls of a spinning wait that has waited `waited`: a pause instruction while
/// under `tight`, then a yield of the core (`sched_yield`, which returns at once when nothing
/// else is runnable there).
pub fn pause(waited: Duration, tight: Duration) {
    if waited < tight {
        std::hint::spin_loop();
    } else {
        std::thread::yield_now();
    }
}

/// Wait for work: spin on `ready()` for `spin`, then block on the listener for at most
/// `block`. Returns true if `ready()` became true.
///
/// The spin is tight for its first [`TIGHT_SPIN`], then polite: it yields the core between
/// polls ([`pause`]). A process spinning for work holds a core that, on a machine with
/// fewer cores than busy processes, the process it waits for may need: a worker spinning
/// after its reply held the core the next tool of an inline chain computed on.
pub fn wait_for(listener: &Listener<Svc>, spin: Duration, block: Duration, mut ready: impl FnMut() -> bool) -> bool {
    if ready() {
        return true;
    }
    let t0 = std::time::Instant::now();
    loop {
        let waited = t0.elapsed();
        if waited >= spin {
            break;
        }
        if ready() {
            return true;
        }
        pause(waited, TIGHT_SPIN);
    }
    // Consume stale wake-ups first, re-check, then block: a notification sent between the
    // check and the wait is not lost (it stays pending in the listener).
    let _ = listener.try_wait(|_| {});
    if ready() {
        return true;
    }
    if !block.is_zero() {
        precise_timed_wait(listener, block);
    }
    ready()
}

/// Block until the listener has a wake-up pending or `timeout` has passed, then consume what
/// is pending. iceoryx2's own `timed_wait` rounds its timeout up to the kernel's tick (a socket
/// receive timeout, 1 ms or more here), so a client that meant to sleep 600 µs and spin just
/// before the reply it expects slept past the reply instead; `ppoll` on the listener's socket
/// keeps the timeout to a high-resolution timer (late by the thread's timer slack, ~50 µs).
fn precise_timed_wait(listener: &Listener<Svc>, timeout: Duration) {
    // SAFETY: the descriptor belongs to the listener, which outlives this call; it is only
    // polled here, never read or closed (the listener consumes the wake-ups below).
    let fd = unsafe { listener.file_descriptor().native_handle() };
    let mut pfd = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    let ts = libc::timespec {
        tv_sec: timeout.as_secs().min(i32::MAX as u64) as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: one valid pollfd, a valid timespec, no signal mask. An error (EINTR) or a
    // timeout just returns: the caller re-checks its condition either way.
    unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
    let _ = listener.try_wait(|_| {});
}
