//! Frame streams: one trait, several sources — the world, a recorded stream file, nuScenes
//! tables. A recording replays byte-identically, event times kept.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use crate::frame::{Frame, FutureBox, GroundTruth, INSTRUCTION_TOKENS, SceneFrames};
use crate::geom::{Box2, Pose};
use crate::scene::{HazardKind, LightState, NavCommand, SceneSpec, Slice, Split, scene};
use crate::sim::{Class, Object, Snapshot};

#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    #[error("`{path}`: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("`{path}` is not a DrivingAgent recording (bad magic)")]
    BadMagic { path: PathBuf },
    #[error(
        "`{path}` is truncated after {frames} whole frame(s){}; replayed up to it",
        last.as_ref().map_or(String::new(), |(s, i)| format!(" (last whole frame: scene {s}, frame {i})"))
    )]
    Truncated { path: PathBuf, frames: usize, last: Option<(String, usize)> },
    #[error("`{path}`, frame {frame}: corrupt record: {message}")]
    Corrupt { path: PathBuf, frame: usize, message: String },
    #[error("{0}")]
    NuScenes(String),
}

/// A source of frames in event-time order.
pub trait FrameSource {
    fn next_frame(&mut self) -> Result<Option<Frame>, StreamError>;
}

/// The world's frames, open loop: every frame of scenes `range` of a split, in order.
pub struct WorldSource {
    split: Split,
    slice: Option<Slice>,
    next_scene: usize,
    end_scene: usize,
    /// The scene being streamed, a frame rendered per `next_frame`.
    pending: Option<SceneFrames>,
}

impl WorldSource {
    pub fn new(split: Split, scenes: std::ops::Range<usize>) -> WorldSource {
        let end = scenes.end.min(split.scenes());
        WorldSource { split, slice: None, next_scene: scenes.start, end_scene: end, pending: None }
    }

    /// Scenes `scenes` of a slice of `split` ([`Slice::scene`]).
    pub fn slice(slice: Slice, split: Split, scenes: std::ops::Range<usize>) -> WorldSource {
        WorldSource { split, slice: Some(slice), next_scene: scenes.start, end_scene: scenes.end, pending: None }
    }

    fn spec(&self, i: usize) -> SceneSpec {
        match self.slice {
            None => scene(self.split, i),
            Some(s) => s.scene(self.split, i),
        }
    }
}

impl FrameSource for WorldSource {
    fn next_frame(&mut self) -> Result<Option<Frame>, StreamError> {
        loop {
            if let Some(f) = self.pending.as_mut().and_then(|p| p.next()) {
                return Ok(Some(f));
            }
            if self.next_scene >= self.end_scene {
                return Ok(None);
            }
            self.pending = Some(SceneFrames::new(self.spec(self.next_scene)));
            self.next_scene += 1;
        }
    }
}

const MAGIC: &[u8; 8] = b"DAREC001";

/// Record every frame of a source into a file; returns how many.
pub fn record(source: &mut dyn FrameSource, path: &Path) -> Result<usize, StreamError> {
    let io = |source| StreamError::Io { path: path.to_path_buf(), source };
    let mut out = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
    out.write_all(MAGIC).map_err(io)?;
    let mut n = 0;
    while let Some(f) = source.next_frame()? {
        let bytes = encode(&f);
        out.write_all(&(bytes.len() as u32).to_le_bytes()).map_err(io)?;
        out.write_all(&bytes).map_err(io)?;
        n += 1;
    }
    out.flush().map_err(io)?;
    Ok(n)
}

/// Replays a recording.
pub struct RecordedSource {
    path: PathBuf,
    reader: std::io::BufReader<std::fs::File>,
    frames: usize,
    last: Option<(String, usize)>,
    done: bool,
}

impl RecordedSource {
    pub fn open(path: &Path) -> Result<RecordedSource, StreamError> {
        let io = |source| StreamError::Io { path: path.to_path_buf(), source };
        let mut reader = std::io::BufReader::new(std::fs::File::open(path).map_err(io)?);
        let mut magic = [0u8; 8];
        if reader.read_exact(&mut magic).is_err() || &magic != MAGIC {
            return Err(StreamError::BadMagic { path: path.to_path_buf() });
        }
        Ok(RecordedSource { path: path.to_path_buf(), reader, frames: 0, last: None, done: false })
    }
}

fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..])? {
            0 => break,
            n => got += n,
        }
    }
    Ok(got)
}

impl FrameSource for RecordedSource {
    fn next_frame(&mut self) -> Result<Option<Frame>, StreamError> {
        if self.done {
            return Ok(None);
        }
        let io = |source| StreamError::Io { path: self.path.clone(), source };
        let mut len = [0u8; 4];
        let got = read_full(&mut self.reader, &mut len).map_err(io)?;
        if got == 0 {
            self.done = true;
            return Ok(None);
        }
        let truncated = |s: &mut Self| {
            s.done = true;
            Err(StreamError::Truncated { path: s.path.clone(), frames: s.frames, last: s.last.clone() })
        };
        if got < 4 {
            return truncated(self);
        }
        let mut buf = vec![0u8; u32::from_le_bytes(len) as usize];
        if read_full(&mut self.reader, &mut buf).map_err(io)? < buf.len() {
            return truncated(self);
        }
        let frame = decode(&buf).map_err(|message| StreamError::Corrupt {
            path: self.path.clone(),
            frame: self.frames,
            message,
        })?;
        self.frames += 1;
        self.last = Some((frame.scene.clone(), frame.index));
        Ok(Some(frame))
    }
}

// ---- encoding: little-endian, length-prefixed, field by field ----

struct Enc(Vec<u8>);

impl Enc {
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn str(&mut self, s: &str) {
        self.u64(s.len() as u64);
        self.0.extend_from_slice(s.as_bytes());
    }
    fn pose(&mut self, p: &Pose) {
        self.f64(p.x);
        self.f64(p.y);
        self.f64(p.yaw);
    }
    fn bbox(&mut self, b: &Box2) {
        for v in [b.x, b.y, b.yaw, b.length, b.width] {
            self.f64(v);
        }
    }
    fn class(&mut self, c: Class) {
        self.u64(match c {
            Class::Vehicle => 0,
            Class::Pedestrian => 1,
            Class::Hazard(HazardKind::Debris) => 2,
            Class::Hazard(HazardKind::Animal) => 3,
            Class::Hazard(HazardKind::Barrier) => 4,
        });
    }
}

struct Dec<'a>(&'a [u8]);

impl Dec<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        if self.0.len() < n {
            return Err(format!("needs {n} more bytes, {} left", self.0.len()));
        }
        let (a, b) = self.0.split_at(n);
        self.0 = b;
        Ok(a)
    }
    fn u64(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn f64(&mut self) -> Result<f64, String> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn len(&mut self, max: usize) -> Result<usize, String> {
        let n = self.u64()? as usize;
        if n > max {
            return Err(format!("length {n} exceeds {max}"));
        }
        Ok(n)
    }
    fn str(&mut self) -> Result<String, String> {
        let n = self.len(1 << 20)?;
        String::from_utf8(self.take(n)?.to_vec()).map_err(|e| e.to_string())
    }
    fn pose(&mut self) -> Result<Pose, String> {
        Ok(Pose::new(self.f64()?, self.f64()?, self.f64()?))
    }
    fn bbox(&mut self) -> Result<Box2, String> {
        Ok(Box2 { x: self.f64()?, y: self.f64()?, yaw: self.f64()?, length: self.f64()?, width: self.f64()? })
    }
    fn class(&mut self) -> Result<Class, String> {
        Ok(match self.u64()? {
            0 => Class::Vehicle,
            1 => Class::Pedestrian,
            2 => Class::Hazard(HazardKind::Debris),
            3 => Class::Hazard(HazardKind::Animal),
            4 => Class::Hazard(HazardKind::Barrier),
            c => return Err(format!("unknown class code {c}")),
        })
    }
}

pub fn encode(f: &Frame) -> Vec<u8> {
    let mut e = Enc(Vec::with_capacity(f.bev.len() * 4 + 4096));
    e.str(&f.scene);
    e.u64(f.index as u64);
    e.u64(f.event_time_ns);
    e.u64(f.bev.len() as u64);
    for v in &f.bev {
        e.0.extend_from_slice(&v.to_le_bytes());
    }
    for t in f.instruction {
        e.u64(t as u64);
    }
    e.str(&f.instruction_text);
    e.0.extend_from_slice(&f.ego_speed.to_le_bytes());
    e.u64(f.command.index() as u64);
    let gt = &f.gt;
    e.u64(gt.ego_future.len() as u64);
    for (x, y) in &gt.ego_future {
        e.f64(*x);
        e.f64(*y);
    }
    e.u64(gt.objects_future.len() as u64);
    for step in &gt.objects_future {
        e.u64(step.len() as u64);
        for b in step {
            e.u64(b.id as u64);
            e.class(b.class);
            e.bbox(&b.bbox);
        }
    }
    e.u64(gt.hazard_visible as u64);
    let s = &gt.snapshot;
    e.f64(s.t);
    e.pose(&s.ego);
    for v in [s.ego_v, s.ego_s, s.ego_d] {
        e.f64(v);
    }
    e.u64(s.objects.len() as u64);
    for o in &s.objects {
        e.u64(o.id as u64);
        e.class(o.class);
        e.bbox(&o.bbox);
        e.f64(o.velocity.0);
        e.f64(o.velocity.1);
    }
    e.u64(match s.light {
        None => 0,
        Some(LightState::Green) => 1,
        Some(LightState::Yellow) => 2,
        Some(LightState::Red) => 3,
    });
    e.0
}

pub fn decode(bytes: &[u8]) -> Result<Frame, String> {
    let mut d = Dec(bytes);
    let scene = d.str()?;
    let index = d.u64()? as usize;
    let event_time_ns = d.u64()?;
    let n = d.len(1 << 26)?;
    let raw = d.take(n * 4)?;
    let bev = raw.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
    let mut instruction = [0i64; INSTRUCTION_TOKENS];
    for t in instruction.iter_mut() {
        *t = d.u64()? as i64;
    }
    let instruction_text = d.str()?;
    let ego_speed = f32::from_le_bytes(d.take(4)?.try_into().unwrap());
    let command = match d.u64()? {
        0 => NavCommand::Left,
        1 => NavCommand::Straight,
        2 => NavCommand::Right,
        c => return Err(format!("unknown command code {c}")),
    };
    let mut ego_future = Vec::new();
    for _ in 0..d.len(64)? {
        ego_future.push((d.f64()?, d.f64()?));
    }
    let mut objects_future = Vec::new();
    for _ in 0..d.len(64)? {
        let mut step = Vec::new();
        for _ in 0..d.len(1 << 16)? {
            step.push(FutureBox { id: d.u64()? as u32, class: d.class()?, bbox: d.bbox()? });
        }
        objects_future.push(step);
    }
    let hazard_visible = d.u64()? != 0;
    let t = d.f64()?;
    let ego = d.pose()?;
    let (ego_v, ego_s, ego_d) = (d.f64()?, d.f64()?, d.f64()?);
    let mut objects = Vec::new();
    for _ in 0..d.len(1 << 16)? {
        objects.push(Object {
            id: d.u64()? as u32,
            class: d.class()?,
            bbox: d.bbox()?,
            velocity: (d.f64()?, d.f64()?),
        });
    }
    let light = match d.u64()? {
        0 => None,
        1 => Some(LightState::Green),
        2 => Some(LightState::Yellow),
        3 => Some(LightState::Red),
        c => return Err(format!("unknown light code {c}")),
    };
    if !d.0.is_empty() {
        return Err(format!("{} trailing bytes", d.0.len()));
    }
    Ok(Frame {
        scene,
        index,
        event_time_ns,
        bev,
        instruction,
        instruction_text,
        ego_speed,
        command,
        gt: GroundTruth {
            ego_future,
            objects_future,
            hazard_visible,
            snapshot: Snapshot { t, ego, ego_v, ego_s, ego_d, objects, light },
        },
    })
}
