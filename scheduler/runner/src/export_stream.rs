//! `drivingagent export-stream <stack.ron> --source … --out DIR`: a recorded stream of a
//! stack's stream fields as NumPy `.npy` files, so a program outside the project (the Python
//! client's replay example, a simulator's test) can publish exactly the frames a run of that
//! source would see.
//!
//! `DIR/<field>.npy` holds every frame's tensor, stacked: `[N, <the field's full shape>]`
//! (f32); `DIR/frame_id.npy`, `DIR/event_time_ns.npy` (u64) and `DIR/first_of_scene.npy`
//! (bool) are the header values a publisher sets; `DIR/contract.json` is `describe --json`.
//! The tensors are the ones [`crate::to_stream`] fills for a run, value for value.

use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use drivingagent_scheduler::{Graph, StreamFrame};
use drivingagent_schemas::load_stack;

use crate::Source;

/// Bytes reserved for a `.npy` file's header (magic + version + length + the padded dict), so
/// the frame count can be written in when the stream has ended.
const NPY_HEADER: usize = 128;

/// A `.npy` file (format 1.0, C order, little endian) written one row at a time.
struct NpyWriter {
    path: PathBuf,
    out: BufWriter<File>,
    descr: &'static str,
    row_shape: Vec<u64>,
    rows: u64,
}

impl NpyWriter {
    fn create(path: PathBuf, descr: &'static str, row_shape: &[u64]) -> Result<NpyWriter, String> {
        let f = File::create(&path).map_err(|e| format!("cannot write `{}`: {e}", path.display()))?;
        let mut w = NpyWriter { path, out: BufWriter::new(f), descr, row_shape: row_shape.to_vec(), rows: 0 };
        w.header()?;
        Ok(w)
    }

    fn header(&mut self) -> Result<(), String> {
        let mut shape = format!("({}", self.rows);
        for d in &self.row_shape {
            shape += &format!(", {d}");
        }
        shape += if self.row_shape.is_empty() { ",)" } else { ")" };
        let dict = format!("{{'descr': '{}', 'fortran_order': False, 'shape': {shape}, }}", self.descr);
        let pad = NPY_HEADER.checked_sub(10 + dict.len() + 1).ok_or_else(|| {
            format!("`{}`: a shape of {} dims does not fit the npy header", self.path.display(), self.row_shape.len())
        })?;
        let mut h = Vec::with_capacity(NPY_HEADER);
        h.extend_from_slice(b"\x93NUMPY\x01\x00");
        h.extend_from_slice(&((NPY_HEADER - 10) as u16).to_le_bytes());
        h.extend_from_slice(dict.as_bytes());
        h.extend(std::iter::repeat_n(b' ', pad));
        h.push(b'\n');
        self.out.write_all(&h).map_err(|e| format!("cannot write `{}`: {e}", self.path.display()))
    }

    fn row(&mut self, bytes: &[u8]) -> Result<(), String> {
        self.rows += 1;
        self.out.write_all(bytes).map_err(|e| format!("cannot write `{}`: {e}", self.path.display()))
    }

    /// Write the row count into the header and flush.
    fn finish(mut self) -> Result<(), String> {
        let path = self.path.clone();
        let io = |e: std::io::Error| format!("cannot write `{}`: {e}", path.display());
        self.out.flush().map_err(io)?;
        self.out.seek(SeekFrom::Start(0)).map_err(io)?;
        self.header()?;
        self.out.flush().map_err(io)
    }
}

/// Write the stream of `source` for `stack` into `out`; returns the number of frames.
pub fn export_stream(stack: &Path, source: &Source, out: &Path, max_frames: Option<usize>) -> Result<usize, String> {
    let loaded = load_stack(stack, None).map_err(|d| d.to_string())?;
    let g = Graph::new(&loaded, None).map_err(|e| e.to_string())?;
    let mut frames = source.open()?;
    std::fs::create_dir_all(out).map_err(|e| format!("cannot create `{}`: {e}", out.display()))?;
    let contract = crate::describe::contract(stack)?;
    let p = out.join("contract.json");
    std::fs::write(&p, serde_json::to_string_pretty(&contract).expect("a JSON value"))
        .map_err(|e| format!("cannot write `{}`: {e}", p.display()))?;
    let mut fields = Vec::with_capacity(g.stream.len());
    for &f in &g.stream {
        let info = &g.fields[f];
        fields.push(NpyWriter::create(out.join(format!("{}.npy", info.name)), "<f4", &info.dims)?);
    }
    let mut ids = NpyWriter::create(out.join("frame_id.npy"), "<u8", &[])?;
    let mut times = NpyWriter::create(out.join("event_time_ns.npy"), "<u8", &[])?;
    let mut firsts = NpyWriter::create(out.join("first_of_scene.npy"), "|b1", &[])?;
    let mut sf = StreamFrame::default();
    let mut n = 0;
    while max_frames.is_none_or(|m| n < m) {
        let Some(f) = frames.next_frame().map_err(|e| e.to_string())? else { break };
        crate::to_stream(&g, &f, &mut sf)?;
        for (w, v) in fields.iter_mut().zip(&sf.fields) {
            w.row(bytemuck::cast_slice(v.as_slice()))?;
        }
        ids.row(&sf.frame_id.to_le_bytes())?;
        times.row(&sf.event_time_ns.to_le_bytes())?;
        firsts.row(&[sf.first_of_scene as u8])?;
        n += 1;
    }
    for w in fields.into_iter().chain([ids, times, firsts]) {
        w.finish()?;
    }
    Ok(n)
}
