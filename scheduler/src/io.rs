//! Frames in and control outputs out over iceoryx2, so that any process — a simulator written
//! in Python with iceoryx2's bindings, a recorder, a vehicle's sensor bridge — can drive the
//! scheduler. The wire format is the microkernel's (`schemas/src/wire.rs`; the README's
//! "External simulators" paragraph says the same for users):
//!
//! - service `da/<stack>/frames`, publish-subscribe, payload a `[u64]` slice, no user header;
//!   each sample is one frame: the 664-byte `WireHeader` (`schemas/src/wire.rs`, `#[repr(C)]`,
//!   little endian) with `kind` = 1, `frame_id`, `event_time_ns`, `flags` (bit 1: first frame
//!   of a scene; bit 2: end of stream, no tensors), then one f32 tensor per stream field of the
//!   blueprint, in its `stream_fields` order, each at a 64-byte-aligned offset given in the
//!   header;
//! - service `da/<stack>/control`: one sample per frame, `kind` = 2, the same `frame_id` and
//!   `event_time_ns`, one f32 tensor (the control output), `flags` bit 3 when it is a fallback.

use drivingagent_runtime::ipc::{self, SampleMeta, Sizing, TensorPublisher, TensorSubscriber};
use drivingagent_runtime::protocol::{FLAG_END_OF_STREAM, FLAG_FALLBACK, FLAG_FIRST_OF_SCENE, Names};
use drivingagent_runtime::worker::frames_sizing;
use drivingagent_schemas::DType;
use drivingagent_schemas::wire::WireKind;

use crate::error::SchedError;
use crate::graph::Graph;
use crate::sched::{FrameRecord, StreamFrame};

/// How `da/<stack>/control` is sized (the frames service: `worker::frames_sizing`).
pub const CONTROL_SIZING: Sizing = Sizing { max_subscribers: 4, hold: 4, buffer: 8, history: 0 };

fn terr(e: ipc::TransportError) -> SchedError {
    SchedError::Transport(e)
}

/// What a received sample was.
#[derive(Debug, PartialEq)]
pub enum Received {
    Frame,
    End,
    /// Rejected, with the reason (the frame is dropped and counted; the stream goes on).
    Rejected(String),
}

/// The scheduler's side of `da/<stack>/frames`.
pub struct FrameInput {
    _node: iceoryx2::node::Node<ipc::Svc>,
    sub: TensorSubscriber,
    /// Samples received but not yet handed out (sequence numbers, oldest first).
    queue: std::collections::VecDeque<u64>,
    pub rejected: u64,
    /// Of the rejected: frames with a NaN or an infinity in a stream field.
    pub nonfinite: u64,
    /// Frames published but never received: overwritten in the buffer before the scheduler
    /// took them (a burst), counted from gaps in the sample sequence.
    pub dropped: u64,
    /// The sample sequence of the last frame handed out: the workers read that sample in place
    /// (the same service), so the scheduler names it instead of writing the frame again.
    pub last_sequence: u64,
    /// Event time of the last frame handed out (None before the first).
    last_event_ns: Option<u64>,
    /// Id and event time of the last frame handed out.
    last_frame: Option<(u64, u64)>,
    /// Sequence of the last sample taken from the queue (accepted or rejected).
    last_taken: Option<u64>,
}

impl FrameInput {
    pub fn open(g: &Graph) -> Result<FrameInput, SchedError> {
        let node = ipc::node(&format!("da-{}-frames-in-{}", g.stack, std::process::id())).map_err(terr)?;
        let sizing = frames_sizing(g.stream_readers());
        let sub = TensorSubscriber::open(&node, &Names::new(&g.stack).frames(), sizing).map_err(terr)?;
        Ok(FrameInput {
            _node: node,
            sub,
            queue: Default::default(),
            rejected: 0,
            nonfinite: 0,
            dropped: 0,
            last_sequence: 0,
            last_event_ns: None,
            last_frame: None,
            last_taken: None,
        })
    }

    /// The next frame, if one has arrived: filled into `out` after checking every tensor
    /// against the stack's stream fields.
    pub fn try_next(&mut self, g: &Graph, out: &mut StreamFrame) -> Result<Option<Received>, SchedError> {
        if self.queue.is_empty() {
            let queue = &mut self.queue;
            match self.sub.drain_with(|h| queue.push_back(h.sequence)) {
                Ok(_) => {}
                Err(e) => {
                    self.rejected += 1;
                    return Ok(Some(Received::Rejected(e.to_string())));
                }
            }
        }
        let Some(seq) = self.queue.pop_front() else { return Ok(None) };
        // A gap in the sequence: samples overwritten in the buffer before they were taken.
        if let Some(prev) = self.last_taken
            && seq > prev
        {
            self.dropped += seq - prev - 1;
        }
        self.last_taken = Some(seq);
        let Some(sample) = self.sub.find(seq) else {
            self.rejected += 1;
            return Ok(Some(Received::Rejected(format!("frame sample {seq} was overwritten before it was read"))));
        };
        let h = sample.header;
        if h.flags & FLAG_END_OF_STREAM != 0 {
            return Ok(Some(Received::End));
        }
        let reject = |why: String| {
            Ok(Some(Received::Rejected(format!("frame {} (event time {} ns): {why}", h.frame_id, h.event_time_ns))))
        };
        if h.kind != WireKind::Request as u16 {
            self.rejected += 1;
            return reject(format!(
                "wire kind {} is not a frame ({}; {} is a control output, {} an error reply)",
                h.kind,
                WireKind::Request as u16,
                WireKind::Response as u16,
                WireKind::Error as u16
            ));
        }
        if h.tensor_count as usize != g.stream.len() {
            self.rejected += 1;
            let names: Vec<&str> = g.stream.iter().map(|&f| g.fields[f].name.as_str()).collect();
            return reject(format!(
                "{} tensors, expected {} (stream fields {names:?})",
                h.tensor_count,
                g.stream.len()
            ));
        }
        // The workers name the sample they read by its sequence: it must increase.
        if self.last_event_ns.is_some() && seq <= self.last_sequence {
            self.rejected += 1;
            return reject(format!(
                "sample sequence {seq} is not after the last frame's {}: a publisher must number its samples in increasing order",
                self.last_sequence
            ));
        }
        let first_of_scene = h.flags & FLAG_FIRST_OF_SCENE != 0;
        if let Some((last_id, _)) = self.last_frame
            && !first_of_scene
            && h.frame_id <= last_id
        {
            self.rejected += 1;
            return reject(format!(
                "frame id {} is not after the last frame's {last_id} (only a frame flagged first of a scene may restart the count)",
                h.frame_id
            ));
        }
        if let Some(last) = self.last_event_ns
            && !first_of_scene
            && h.event_time_ns <= last
        {
            self.rejected += 1;
            return reject(format!(
                "event time {} ns is not after the last frame's {last} ns (only a frame flagged first of a scene may start a new clock)",
                h.event_time_ns
            ));
        }
        out.frame_id = h.frame_id;
        out.event_time_ns = h.event_time_ns;
        out.first_of_scene = first_of_scene;
        out.set_field_count(g.stream.len());
        for (k, &f) in g.stream.iter().enumerate() {
            let info = &g.fields[f];
            let (view, bytes) = match sample.tensor(k) {
                Ok(t) => t,
                Err(e) => {
                    self.rejected += 1;
                    return reject(format!("tensor {k} (`{}`): {e}", info.name));
                }
            };
            // Exact dims, not only the element count: the workers read this very sample and
            // check its shape against their profiles (a transposed raster is not a raster).
            if view.dtype != DType::F32 || view.dims != info.dims.as_slice() {
                self.rejected += 1;
                return reject(format!(
                    "tensor {k} (`{}`) is {} {:?}, expected f32 {:?}",
                    info.name, view.dtype, view.dims, info.dims
                ));
            }
            let dst = out.field_mut(k);
            dst.extend_from_slice(bytemuck::cast_slice(bytes));
            // A NaN or an infinity in a stream field would reach every model that reads it
            // (and the control output): the frame is rejected, named and counted. The check
            // is branch-free so it vectorises (a few µs for the reference stack's 37k values).
            let nonfinite = dst.iter().map(|v| (v.to_bits() & 0x7f80_0000 == 0x7f80_0000) as u32).sum::<u32>();
            if nonfinite > 0 {
                self.rejected += 1;
                self.nonfinite += 1;
                let at = dst.iter().position(|v| !v.is_finite()).unwrap_or(0);
                return reject(format!(
                    "tensor {k} (`{}`) holds {nonfinite} non-finite value(s), the first {} at element {at}",
                    info.name, dst[at]
                ));
            }
        }
        self.last_sequence = seq;
        self.last_event_ns = Some(h.event_time_ns);
        self.last_frame = Some((h.frame_id, h.event_time_ns));
        Ok(Some(Received::Frame))
    }
}

/// Publishes frames into `da/<stack>/frames` (the simulator's side; Rust peers and tests).
pub struct FramePublisher {
    _node: iceoryx2::node::Node<ipc::Svc>,
    publisher: TensorPublisher,
}

impl FramePublisher {
    pub fn open(g: &Graph, bytes_per_frame: usize) -> Result<FramePublisher, SchedError> {
        let stack = &g.stack;
        let node = ipc::node(&format!("da-{stack}-frames-out-{}", std::process::id())).map_err(terr)?;
        let sizing = frames_sizing(g.stream_readers());
        let publisher =
            TensorPublisher::open(&node, &Names::new(stack).frames(), sizing, bytes_per_frame + 4096).map_err(terr)?;
        Ok(FramePublisher { _node: node, publisher })
    }

    /// One frame: f32 tensors (dims, values) in stream-field order.
    pub fn publish(&mut self, frame: &StreamFrame, dims: &[&[u64]]) -> Result<(), SchedError> {
        let mut meta = SampleMeta::request(0, frame.frame_id, frame.event_time_ns);
        meta.flags = if frame.first_of_scene { FLAG_FIRST_OF_SCENE } else { 0 };
        let shapes: Vec<(DType, &[u64])> = dims.iter().map(|d| (DType::F32, *d)).collect();
        self.publisher
            .publish(meta, &shapes, |k, dst| dst.copy_from_slice(bytemuck::cast_slice(frame.fields[k].as_slice())))
            .map(|_| ())
            .map_err(terr)
    }

    pub fn end(&mut self) -> Result<(), SchedError> {
        let mut meta = SampleMeta::request(0, 0, 0);
        meta.flags = FLAG_END_OF_STREAM;
        self.publisher.publish(meta, &[], |_, _| {}).map(|_| ()).map_err(terr)
    }
}

/// Publishes the control output of every frame on `da/<stack>/control`.
pub struct ControlOutput {
    _node: iceoryx2::node::Node<ipc::Svc>,
    publisher: TensorPublisher,
    dims: [u64; 2],
}

impl ControlOutput {
    pub fn open(g: &Graph) -> Result<ControlOutput, SchedError> {
        let node = ipc::node(&format!("da-{}-control-{}", g.stack, std::process::id())).map_err(terr)?;
        let n = g.control.iter().map(|&c| g.fields[c].elements).max().unwrap_or(0);
        let sizing = CONTROL_SIZING;
        let publisher =
            TensorPublisher::open(&node, &Names::new(&g.stack).control(), sizing, n * 4 + 1024).map_err(terr)?;
        Ok(ControlOutput { _node: node, publisher, dims: [1, n as u64] })
    }

    pub fn publish(&mut self, r: &FrameRecord) -> Result<(), SchedError> {
        let mut meta = SampleMeta::request(0, r.frame_id, r.event_time_ns);
        meta.kind = WireKind::Response;
        meta.flags = if r.control_field.is_none() { FLAG_FALLBACK } else { 0 };
        let dims = self.dims;
        self.publisher
            .publish(meta, &[(DType::F32, &dims)], |_, dst| dst.copy_from_slice(bytemuck::cast_slice(&r.control)))
            .map(|_| ())
            .map_err(terr)
    }
}

/// Reads control outputs (a simulator's side; tests).
pub struct ControlReader {
    _node: iceoryx2::node::Node<ipc::Svc>,
    pub sub: TensorSubscriber,
}

impl ControlReader {
    pub fn open(stack: &str) -> Result<ControlReader, SchedError> {
        let node = ipc::node(&format!("da-{stack}-control-in-{}", std::process::id())).map_err(terr)?;
        let sizing = CONTROL_SIZING;
        let sub = TensorSubscriber::open(&node, &Names::new(stack).control(), sizing).map_err(terr)?;
        Ok(ControlReader { _node: node, sub })
    }
}
