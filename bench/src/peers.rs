//! The comparison peers of the transport benchmark, each a separate process:
//! a bare iceoryx2 ping-pong (no header checks, no commands, no model) and the same model call
//! over a Unix domain socket that copies the payload both ways.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use drivingagent_runtime::OrtModel;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use ort::value::TensorRef;

type Svc = ipc::Service;

struct Ends {
    _node: Node<Svc>,
    tx: Publisher<Svc, [u64], ()>,
    rx: Subscriber<Svc, [u64], ()>,
    notify: Notifier<Svc>,
    listen: Listener<Svc>,
}

fn ends(id: &str, me: &str, peer: &str, max_words: usize) -> Result<Ends> {
    drivingagent_runtime::ipc::init_logging();
    let node = NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled).create::<Svc>()?;
    let svc = |dir: &str| -> Result<_> {
        let name: ServiceName = format!("dabench/{id}/{dir}").as_str().try_into()?;
        Ok(node
            .service_builder(&name)
            .publish_subscribe::<[u64]>()
            .subscriber_max_buffer_size(2)
            .history_size(0)
            .enable_safe_overflow(true)
            .open_or_create()?)
    };
    let ev = |dir: &str| -> Result<_> {
        let name: ServiceName = format!("dabench/{id}/{dir}-ev").as_str().try_into()?;
        Ok(node.service_builder(&name).event().open_or_create()?)
    };
    let tx = svc(me)?
        .publisher_builder()
        .initial_max_slice_len(max_words.max(8))
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()?;
    let rx = svc(peer)?.subscriber_builder().buffer_size(2).create()?;
    let notify = ev(me)?.notifier_builder().create()?;
    let listen = ev(peer)?.listener_builder().create()?;
    Ok(Ends { _node: node, tx, rx, notify, listen })
}

impl Ends {
    /// Send a sample of `words` (at least 2: tag and delay), writing `write_words` of it (the
    /// rest is not rewritten).
    fn send(&self, words: usize, write_words: usize, tag: u64, delay_ns: u64, blocking: bool) -> Result<()> {
        let words = words.max(2);
        let mut s = self.tx.loan_slice_uninit(words).map_err(|e| anyhow!("loan: {e:?}"))?;
        let p = s.payload_mut();
        for w in p.iter_mut().take(write_words.max(2)) {
            w.write(tag);
        }
        p[1].write(delay_ns);
        // SAFETY: the first `write_words` words are written; the peer reads only word 0 and
        // the last word, which is treated as an opaque value (any bit pattern is a valid u64,
        // and the shared memory was zeroed by the OS when it was first mapped).
        let s = unsafe { s.assume_init() };
        s.send().map_err(|e| anyhow!("send: {e:?}"))?;
        if blocking {
            self.notify.notify().map_err(|e| anyhow!("notify: {e:?}"))?;
        }
        Ok(())
    }

    fn recv(&self, blocking: bool, timeout: Duration) -> Result<iceoryx2::sample::Sample<Svc, [u64], ()>> {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.rx.receive().map_err(|e| anyhow!("receive: {e:?}"))? {
                return Ok(s);
            }
            if t0.elapsed() > timeout {
                return Err(anyhow!("no reply within {timeout:?}"));
            }
            if blocking {
                let _ = self.listen.timed_wait(|_| {}, Duration::from_millis(10));
            } else {
                std::hint::spin_loop();
            }
        }
    }
}

/// Word-1 flag of a ping: the peer reads the whole ping before it answers.
const READ: u64 = 1 << 63;

/// The echo peer (run as `drivingagent-bench echo`): answers each ping with a 1-word pong, or
/// with a pong as large as the ping, written once (`full_reply`). Word 1 of a ping asks it to
/// busy-wait that many nanoseconds first, standing in for a model's compute time, so the caller
/// waits as long as it waits for a real call; or, with [`READ`], to read every word of the ping
/// first (what a model does to its input, caches included), reporting the time it took.
pub fn echo_server(id: &str, blocking: bool, full_reply: bool) -> Result<()> {
    let e = ends(id, "pong", "ping", 1 << 20)?;
    loop {
        let s = e.recv(blocking, Duration::from_secs(3600))?;
        let words = s.payload();
        let tag = words[0];
        let word1 = words.get(1).copied().unwrap_or(0);
        let n = words.len();
        // READ: read every word of the ping in place (as a model reads its input) and report
        // how long that took in word 1 of the pong.
        let mut took = 0;
        if word1 & READ != 0 {
            let t0 = Instant::now();
            std::hint::black_box(words.iter().fold(0u64, |a, &w| a.wrapping_add(w)));
            took = t0.elapsed().as_nanos() as u64;
        } else {
            std::hint::black_box(words[n - 1]);
        }
        drop(s);
        if tag == u64::MAX {
            return Ok(());
        }
        let delay = Duration::from_nanos(word1 & !READ);
        let t0 = Instant::now();
        while t0.elapsed() < delay {
            std::hint::spin_loop();
        }
        let (reply, write) = if full_reply { (n, n) } else { (1, 1) };
        e.send(reply, write, tag, took, blocking)?;
    }
}

/// The caller side of the bare ping-pong.
pub struct BareClient {
    ends: Ends,
    blocking: bool,
    tag: u64,
}

impl BareClient {
    pub fn connect(id: &str, blocking: bool) -> Result<BareClient> {
        let ends = ends(id, "ping", "pong", 1 << 20)?;
        let mut c = BareClient { ends, blocking, tag: 0 };
        // The peer may not be listening yet: ping until it answers.
        let t0 = Instant::now();
        loop {
            c.tag += 1;
            c.ends.send(1, 1, c.tag, 0, true)?;
            if c.ends.recv(true, Duration::from_millis(100)).is_ok() {
                break;
            }
            if t0.elapsed() > Duration::from_secs(10) {
                return Err(anyhow!("the echo peer did not answer within 10 s"));
            }
        }
        // Drain stragglers of the handshake.
        std::thread::sleep(Duration::from_millis(20));
        while c.ends.rx.receive().ok().flatten().is_some() {}
        Ok(c)
    }

    /// One round trip with a `bytes` ping; `rewrite` writes every byte of it, else only its
    /// first words (the payload is "not rewritten"); the peer waits `delay` before answering.
    pub fn round_trip(&mut self, bytes: usize, rewrite: bool, delay: Duration) -> Result<Duration> {
        Ok(self.exchange(bytes, rewrite, delay.as_nanos() as u64)?.0)
    }

    /// One round trip in which the peer reads the whole `bytes` ping in place before it
    /// answers: (round trip, the peer's reading time).
    pub fn round_trip_reading(&mut self, bytes: usize) -> Result<(Duration, Duration)> {
        let (dt, read_ns) = self.exchange(bytes, false, READ)?;
        Ok((dt, Duration::from_nanos(read_ns)))
    }

    /// Send a ping carrying `word1` (a delay in ns, or [`READ`]) and wait for its pong:
    /// (round trip, word 1 of the pong).
    fn exchange(&mut self, bytes: usize, rewrite: bool, word1: u64) -> Result<(Duration, u64)> {
        let words = bytes.div_ceil(8).max(1);
        self.tag += 1;
        let t0 = Instant::now();
        self.ends.send(words, if rewrite { words } else { 1 }, self.tag, word1, self.blocking)?;
        let s = self.ends.recv(self.blocking, Duration::from_secs(10))?;
        let dt = t0.elapsed();
        // Every sample has at least 2 words (`Ends::send`).
        let p = s.payload();
        if p[0] != self.tag {
            return Err(anyhow!("pong {} for ping {}", p[0], self.tag));
        }
        Ok((dt, p[1]))
    }

    pub fn stop(&mut self) {
        let _ = self.ends.send(1, 1, u64::MAX, 0, true);
    }
}

/// `read_exact`; on a non-blocking socket it busy-polls until every byte came.
fn read_all(stream: &mut UnixStream, mut buf: &mut [u8]) -> std::io::Result<()> {
    while !buf.is_empty() {
        match stream.read(buf) {
            Ok(0) => return Err(std::io::ErrorKind::UnexpectedEof.into()),
            Ok(n) => buf = &mut buf[n..],
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// `write_all`; on a non-blocking socket it busy-polls while the socket buffer is full.
fn write_all(stream: &mut UnixStream, mut buf: &[u8]) -> std::io::Result<()> {
    while !buf.is_empty() {
        match stream.write(buf) {
            Ok(0) => return Err(std::io::ErrorKind::WriteZero.into()),
            Ok(n) => buf = &buf[n..],
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// The Unix-socket peer (run as `drivingagent-bench uds-server`): reads
/// `[u64 byte length][f32 payload]`, runs the model on a `[1, N]` view of it, writes back
/// `[u64 byte length][f32 outputs]`. Each direction copies the payload through the kernel.
/// `spin`: the socket is non-blocking and every read and write busy-polls (the spin mode of
/// the iceoryx2 comparison); otherwise both block in the kernel.
pub fn uds_server(model: &Path, socket: &Path, spin: bool) -> Result<()> {
    let mut m = OrtModel::load(model, 1)?;
    let _ = std::fs::remove_file(socket);
    let listener = UnixListener::bind(socket).with_context(|| format!("bind {}", socket.display()))?;
    let (mut stream, _) = listener.accept()?;
    stream.set_nonblocking(spin)?;
    let mut buf: Vec<f32> = Vec::new();
    loop {
        let mut len = [0u8; 8];
        if read_all(&mut stream, &mut len).is_err() {
            return Ok(()); // client closed
        }
        let n = u64::from_le_bytes(len) as usize / 4;
        buf.resize(n, 0.0);
        read_all(&mut stream, bytemuck::cast_slice_mut(&mut buf))?;
        let input = TensorRef::from_array_view(([1usize, n], &buf[..]))?;
        let outputs = m.session.run(ort::inputs!["x" => input])?;
        let (_, y) = outputs["y"].try_extract_tensor::<f32>()?;
        let bytes: &[u8] = bytemuck::cast_slice(y);
        write_all(&mut stream, &(bytes.len() as u64).to_le_bytes())?;
        write_all(&mut stream, bytes)?;
    }
}

pub struct UdsClient {
    stream: UnixStream,
    reply: Vec<u8>,
}

impl UdsClient {
    /// `spin`: busy-poll a non-blocking socket (see [`uds_server`]).
    pub fn connect(socket: &Path, spin: bool) -> Result<UdsClient> {
        let t0 = Instant::now();
        loop {
            match UnixStream::connect(socket) {
                Ok(stream) => {
                    stream.set_nonblocking(spin)?;
                    return Ok(UdsClient { stream, reply: Vec::new() });
                }
                Err(_) if t0.elapsed() < Duration::from_secs(20) => std::thread::sleep(Duration::from_millis(10)),
                Err(e) => return Err(anyhow!("cannot connect to {}: {e}", socket.display())),
            }
        }
    }

    /// One call: send the payload (copied into the socket), read the outputs (copied out).
    pub fn round_trip(&mut self, payload: &[f32]) -> Result<Duration> {
        let bytes: &[u8] = bytemuck::cast_slice(payload);
        let t0 = Instant::now();
        write_all(&mut self.stream, &(bytes.len() as u64).to_le_bytes())?;
        write_all(&mut self.stream, bytes)?;
        let mut len = [0u8; 8];
        read_all(&mut self.stream, &mut len)?;
        self.reply.resize(u64::from_le_bytes(len) as usize, 0);
        read_all(&mut self.stream, &mut self.reply)?;
        Ok(t0.elapsed())
    }
}
