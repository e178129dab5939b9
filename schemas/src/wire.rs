//! The wire header in front of the tensors of one call in a shared-memory sample.
//!
//! Layout of a sample: `[WireHeader][tensor 0 bytes][pad][tensor 1 bytes]...`. Each tensor
//! starts at a multiple of [`TENSOR_ALIGN`] from the start of the sample, so a reader can view
//! it in place as `&[f32]` (or any other element type) without copying. The header is
//! `#[repr(C)]` and `Pod`: its bytes are its value, identical for a Rust, C or Python peer.

use bytemuck::{Pod, Zeroable};

use crate::tensor::{DType, Shape};

pub const WIRE_MAGIC: u32 = u32::from_le_bytes(*b"DAT1");
pub const WIRE_VERSION: u16 = 3;
pub const MAX_TENSORS: usize = 8;
pub const MAX_RANK: usize = 6;
/// Alignment of each tensor's first byte within a sample (one cache line).
pub const TENSOR_ALIGN: usize = 64;

/// What a sample carries.
#[repr(u16)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WireKind {
    Request = 1,
    Response = 2,
    /// A response that carries no tensors, only an error code and a UTF-8 message as tensor 0.
    Error = 3,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Pod, Zeroable)]
pub struct TensorDesc {
    pub dtype: u32,
    pub rank: u32,
    pub shape: [u64; MAX_RANK],
    /// Offset of the first byte from the start of the sample.
    pub byte_offset: u64,
    pub byte_len: u64,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Pod, Zeroable)]
pub struct WireHeader {
    pub magic: u32,
    pub version: u16,
    pub kind: u16,
    pub frame_id: u64,
    /// Source timestamp of the frame the call is for (ns).
    pub event_time_ns: u64,
    /// Sequence number of the sample on its service (monotonic per sender).
    pub sequence: u64,
    /// Id of the call; a response carries the id of its request.
    pub request_id: u64,
    /// 0 = ok; otherwise an error code (see the runtime's error reply).
    pub status: u32,
    pub tensor_count: u32,
    /// In a response: the model's own time (ns), the copy of its outputs into this sample
    /// (ns), and command-received-to-published (ns). Zero in a request.
    pub compute_ns: u64,
    pub copy_ns: u64,
    pub service_ns: u64,
    /// In a response: `CLOCK_MONOTONIC` (ns) when the worker took the command — the same clock
    /// in every process, so a trace can place the worker's span beside the scheduler's. Zero
    /// in a request. (Added in wire version 3.)
    pub started_ns: u64,
    /// Bit 0: the call was padded to its latency-table value.
    pub flags: u32,
    pub _reserved: u32,
    pub tensors: [TensorDesc; MAX_TENSORS],
}

pub const HEADER_SIZE: usize = std::mem::size_of::<WireHeader>();
/// The header's fields before its tensor descriptors.
const FIXED_SIZE: usize = std::mem::offset_of!(WireHeader, tensors);
// The header keeps every u64 field aligned when the sample is.
const _: () = assert!(HEADER_SIZE.is_multiple_of(8));

/// Why a sample's header cannot be trusted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("sample of {0} bytes is shorter than the {HEADER_SIZE}-byte wire header")]
    TooShort(usize),
    #[error("bad magic {0:#010x} (expected {WIRE_MAGIC:#010x}): not a DrivingAgent tensor sample")]
    BadMagic(u32),
    #[error("wire version {0} is not supported (this build speaks {WIRE_VERSION})")]
    BadVersion(u16),
    #[error("tensor count {0} exceeds the maximum of {MAX_TENSORS}")]
    TooManyTensors(u32),
    #[error("tensor {index}: unknown dtype code {code}")]
    BadDType { index: usize, code: u32 },
    #[error("tensor {index}: rank {rank} exceeds the maximum of {MAX_RANK}")]
    BadRank { index: usize, rank: u32 },
    #[error("tensor {index}: {byte_len} bytes do not match shape {shape} of {dtype} ({expected} bytes)")]
    BadLength { index: usize, byte_len: u64, shape: String, dtype: DType, expected: u64 },
    #[error("tensor {index}: bytes {start}..{end} lie outside the {len}-byte sample")]
    OutOfBounds { index: usize, start: u64, end: u64, len: usize },
    #[error("tensor {index}: offset {offset} is not aligned to {align} bytes")]
    Misaligned { index: usize, offset: u64, align: usize },
    #[error("tensor {index} is {found}, {expected} was asked for")]
    WrongDType { index: usize, expected: DType, found: DType },
}

/// A validated view of one tensor's descriptor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TensorView<'a> {
    pub dtype: DType,
    pub dims: &'a [u64],
    pub byte_offset: usize,
    pub byte_len: usize,
}

impl TensorDesc {
    pub fn new(dtype: DType, dims: &[u64], byte_offset: u64) -> TensorDesc {
        assert!(dims.len() <= MAX_RANK, "rank {} > {MAX_RANK}", dims.len());
        let mut shape = [0u64; MAX_RANK];
        shape[..dims.len()].copy_from_slice(dims);
        let elems: u64 = dims.iter().product();
        TensorDesc {
            dtype: dtype.code(),
            rank: dims.len() as u32,
            shape,
            byte_offset,
            byte_len: elems * dtype.size() as u64,
        }
    }

    pub fn dims(&self) -> &[u64] {
        &self.shape[..(self.rank as usize).min(MAX_RANK)]
    }
}

/// Round `n` up to the tensor alignment.
pub fn align_up(n: usize) -> usize {
    n.div_ceil(TENSOR_ALIGN) * TENSOR_ALIGN
}

/// Lay out tensors (dtype, dims) after the header; returns their descriptors and the total
/// sample size in bytes.
pub fn layout(tensors: &[(DType, &[u64])]) -> (Vec<TensorDesc>, usize) {
    let mut descs = [TensorDesc::zeroed(); MAX_TENSORS];
    let total = layout_into(tensors, &mut descs);
    (descs[..tensors.len()].to_vec(), total)
}

/// As [`layout`], into a fixed array (no allocation: the control path's form). Panics on more
/// than [`MAX_TENSORS`] tensors.
pub fn layout_into(tensors: &[(DType, &[u64])], descs: &mut [TensorDesc; MAX_TENSORS]) -> usize {
    assert!(tensors.len() <= MAX_TENSORS, "{} tensors > {MAX_TENSORS}", tensors.len());
    let mut offset = align_up(HEADER_SIZE);
    for (i, (dtype, dims)) in tensors.iter().enumerate() {
        let d = TensorDesc::new(*dtype, dims, offset as u64);
        offset = align_up(offset + d.byte_len as usize);
        descs[i] = d;
    }
    offset
}

impl WireHeader {
    pub fn new(kind: WireKind, request_id: u64, frame_id: u64, event_time_ns: u64) -> WireHeader {
        WireHeader {
            magic: WIRE_MAGIC,
            version: WIRE_VERSION,
            kind: kind as u16,
            frame_id,
            event_time_ns,
            sequence: 0,
            request_id,
            status: 0,
            tensor_count: 0,
            compute_ns: 0,
            copy_ns: 0,
            service_ns: 0,
            started_ns: 0,
            flags: 0,
            _reserved: 0,
            tensors: [TensorDesc::zeroed(); MAX_TENSORS],
        }
    }

    pub fn set_tensors(&mut self, descs: &[TensorDesc]) {
        assert!(descs.len() <= MAX_TENSORS, "{} tensors > {MAX_TENSORS}", descs.len());
        self.tensor_count = descs.len() as u32;
        self.tensors[..descs.len()].copy_from_slice(descs);
    }

    /// Read and validate the header at the start of `sample`, checking every tensor against
    /// the sample's bounds. Copies only the header (a few hundred bytes), never the payload.
    pub fn read(sample: &[u8]) -> Result<WireHeader, WireError> {
        if sample.len() < HEADER_SIZE {
            return Err(WireError::TooShort(sample.len()));
        }
        // The fixed fields, then only the descriptors in use: a reader in another process
        // than the writer takes each cache line it touches from the writer's core, and a
        // one-tensor reply uses 3 of the header's 11 lines. The unused descriptors read as
        // zero (what `WireHeader::new` writes there).
        let mut h = WireHeader::zeroed();
        bytemuck::bytes_of_mut(&mut h)[..FIXED_SIZE].copy_from_slice(&sample[..FIXED_SIZE]);
        if h.magic != WIRE_MAGIC {
            return Err(WireError::BadMagic(h.magic));
        }
        if h.version != WIRE_VERSION {
            return Err(WireError::BadVersion(h.version));
        }
        if h.tensor_count as usize > MAX_TENSORS {
            return Err(WireError::TooManyTensors(h.tensor_count));
        }
        let used = FIXED_SIZE + h.tensor_count as usize * std::mem::size_of::<TensorDesc>();
        bytemuck::bytes_of_mut(&mut h)[FIXED_SIZE..used].copy_from_slice(&sample[FIXED_SIZE..used]);
        for i in 0..h.tensor_count as usize {
            h.tensor(i, sample.len())?;
        }
        Ok(h)
    }

    /// The validated descriptor of tensor `index` within a sample of `sample_len` bytes.
    pub fn tensor(&self, index: usize, sample_len: usize) -> Result<TensorView<'_>, WireError> {
        let d = &self.tensors[index];
        let dtype = DType::from_code(d.dtype).ok_or(WireError::BadDType { index, code: d.dtype })?;
        if d.rank as usize > MAX_RANK {
            return Err(WireError::BadRank { index, rank: d.rank });
        }
        let dims = d.dims();
        let expected = dims.iter().try_fold(dtype.size() as u64, |acc, &n| acc.checked_mul(n)).unwrap_or(u64::MAX);
        if expected != d.byte_len {
            return Err(WireError::BadLength {
                index,
                byte_len: d.byte_len,
                shape: Shape::fixed(dims).to_string(),
                dtype,
                expected,
            });
        }
        let end = d.byte_offset.saturating_add(d.byte_len);
        if d.byte_offset < HEADER_SIZE as u64 || end > sample_len as u64 {
            return Err(WireError::OutOfBounds { index, start: d.byte_offset, end, len: sample_len });
        }
        if !d.byte_offset.is_multiple_of(dtype.size() as u64) {
            return Err(WireError::Misaligned { index, offset: d.byte_offset, align: dtype.size() });
        }
        Ok(TensorView { dtype, dims, byte_offset: d.byte_offset as usize, byte_len: d.byte_len as usize })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_with(descs: &[TensorDesc], len: usize) -> Vec<u8> {
        let mut h = WireHeader::new(WireKind::Request, 7, 3, 1_000);
        h.set_tensors(descs);
        let mut buf = vec![0u8; len];
        buf[..HEADER_SIZE].copy_from_slice(bytemuck::bytes_of(&h));
        buf
    }

    #[test]
    fn layout_aligns_every_tensor_and_reads_back() {
        let (descs, total) = layout(&[(DType::F32, &[2, 3]), (DType::U8, &[5]), (DType::I64, &[4])]);
        for d in &descs {
            assert_eq!(d.byte_offset as usize % TENSOR_ALIGN, 0);
        }
        assert!(total >= descs[2].byte_offset as usize + 32);
        let buf = sample_with(&descs, total);
        let h = WireHeader::read(&buf).unwrap();
        assert_eq!(h.request_id, 7);
        assert_eq!(h.tensor_count, 3);
        let t = h.tensor(0, buf.len()).unwrap();
        assert_eq!((t.dtype, t.dims, t.byte_len), (DType::F32, &[2u64, 3][..], 24));
    }

    /// A reader copies the descriptors in use and no more: whatever the unused ones hold in
    /// the sample (a sample's memory is reused, and a writer need not clear it), the header read
    /// back is the one written, with zeros there.
    #[test]
    fn the_unused_descriptors_are_not_read() {
        let (descs, total) = layout(&[(DType::F32, &[2, 3]), (DType::U8, &[5])]);
        let mut buf = sample_with(&descs, total);
        let used = FIXED_SIZE + 2 * std::mem::size_of::<TensorDesc>();
        buf[used..HEADER_SIZE].fill(0xA5);
        let h = WireHeader::read(&buf).unwrap();
        let mut want = WireHeader::new(WireKind::Request, 7, 3, 1_000);
        want.set_tensors(&descs);
        assert_eq!(h, want);
        assert!(h.tensors[2..].iter().all(|d| *d == TensorDesc::zeroed()));
    }

    #[test]
    fn corrupt_headers_are_rejected_with_the_reason() {
        assert_eq!(WireHeader::read(&[0u8; 10]), Err(WireError::TooShort(10)));
        let (descs, total) = layout(&[(DType::F32, &[4])]);
        let mut buf = sample_with(&descs, total);
        buf[0] = b'X';
        assert!(matches!(WireHeader::read(&buf), Err(WireError::BadMagic(_))));

        let buf = sample_with(&descs, descs[0].byte_offset as usize + 8);
        let e = WireHeader::read(&buf).unwrap_err();
        assert!(e.to_string().contains("outside the"), "{e}");

        let mut bad = descs.clone();
        bad[0].byte_len = 12;
        let e = WireHeader::read(&sample_with(&bad, total)).unwrap_err();
        assert_eq!(e.to_string(), "tensor 0: 12 bytes do not match shape (4) of f32 (16 bytes)");

        let mut bad = descs.clone();
        bad[0].dtype = 99;
        let e = WireHeader::read(&sample_with(&bad, total)).unwrap_err();
        assert_eq!(e, WireError::BadDType { index: 0, code: 99 });
    }
}
