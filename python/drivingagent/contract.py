"""The frame and control contract of a stack, as the runtime prints it.

Everything here is read from ``drivingagent describe --json <stack.ron>``: the service names and
their iceoryx2 settings, the wire header's fields with their offsets and types, the flag and
dtype values, every stream field's name, dtype and full shape, and the control tensor. Nothing
of it is copied by hand, so a client built from a contract matches the runtime that printed it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

import numpy as np


class ContractError(Exception):
    """A contract that cannot be read or that this client cannot serve."""


# The dtype names `describe` prints (`dtype_codes`) as NumPy dtypes, little endian.
_NUMPY = {
    "f32": "<f4",
    "f64": "<f8",
    "f16": "<f2",
    "i64": "<i8",
    "i32": "<i4",
    "i8": "i1",
    "u8": "u1",
    "bool": "?",
}

_SCALARS = {"u8": "u1", "u16": "<u2", "u32": "<u4", "u64": "<u8"}


@dataclass(frozen=True)
class TensorSpec:
    """One tensor of a frame or of the control output: its name, dtype and full shape."""

    name: str
    dtype: np.dtype
    dtype_code: int
    shape: Tuple[int, ...]

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize


@dataclass(frozen=True)
class ServiceSpec:
    """A publish-subscribe service: its name and the settings the runtime opens it with."""

    name: str
    max_publishers: int
    max_subscribers: int
    subscriber_max_buffer_size: int
    subscriber_max_borrowed_samples: int
    history_size: int
    enable_safe_overflow: bool
    payload_element_type: str


def _field_format(ty: str, desc: Optional[np.dtype]) -> Any:
    """A header field's type as printed (`u32`, `u64[6]`, `TensorDesc[8]`) as a NumPy format."""
    if ty in _SCALARS:
        return _SCALARS[ty]
    base, _, rest = ty.partition("[")
    if not rest.endswith("]"):
        raise ContractError(f"header field type `{ty}` is not known to this client")
    count = int(rest[:-1])
    if base in _SCALARS:
        return (_SCALARS[base], (count,))
    if base == "TensorDesc" and desc is not None:
        return (desc, (count,))
    raise ContractError(f"header field type `{ty}` is not known to this client")


def _struct(fields: List[Mapping[str, Any]], size: int, desc: Optional[np.dtype] = None) -> np.dtype:
    try:
        return np.dtype(
            {
                "names": [f["name"] for f in fields],
                "formats": [_field_format(f["type"], desc) for f in fields],
                "offsets": [int(f["offset"]) for f in fields],
                "itemsize": int(size),
            }
        )
    except KeyError as e:
        raise ContractError(f"a header field lacks {e} (a `describe` older than this client?)") from None


def _tensor(t: Mapping[str, Any]) -> TensorSpec:
    name = t["name"]
    if t["dtype"] not in _NUMPY:
        raise ContractError(f"tensor `{name}`: dtype `{t['dtype']}` is not known to this client")
    return TensorSpec(name, np.dtype(_NUMPY[t["dtype"]]), int(t["dtype_code"]), tuple(int(d) for d in t["shape"]))


def _service(s: Mapping[str, Any]) -> ServiceSpec:
    st = s["settings"]
    if st.get("service_type", "ipc") != "ipc" or st.get("messaging_pattern") != "publish_subscribe":
        raise ContractError(f"service `{s['name']}`: {st.get('messaging_pattern')} over {st.get('service_type')} is not served")
    return ServiceSpec(
        name=s["name"],
        max_publishers=int(st["max_publishers"]),
        max_subscribers=int(st["max_subscribers"]),
        subscriber_max_buffer_size=int(st["subscriber_max_buffer_size"]),
        subscriber_max_borrowed_samples=int(st["subscriber_max_borrowed_samples"]),
        history_size=int(st["history_size"]),
        enable_safe_overflow=bool(st["enable_safe_overflow"]),
        payload_element_type=st.get("payload_element_type", "u64"),
    )


def find_executable(exe: Optional[Union[str, os.PathLike]] = None) -> str:
    """The `drivingagent` binary: `exe`, else `$DRIVINGAGENT`, else the one on `PATH`."""
    for cand in (exe, os.environ.get("DRIVINGAGENT"), shutil.which("drivingagent")):
        if cand:
            return str(cand)
    raise ContractError("no `drivingagent` binary: pass exe=..., set $DRIVINGAGENT or put it on PATH")


class Contract:
    """The contract of one stack (see the module's doc)."""

    def __init__(self, raw: Mapping[str, Any]):
        try:
            self.raw = raw
            self.stack: str = raw["stack"]
            self.frames = _service(raw["services"]["frames"])
            self.control = _service(raw["services"]["control"])
            wh = raw["wire_header"]
            self.header_size: int = int(wh["size"])
            self.magic: int = int(wh["magic"])
            self.version: int = int(wh["version"])
            self.max_tensors: int = int(wh["max_tensors"])
            self.max_rank: int = int(wh["max_rank"])
            self.tensor_align: int = int(wh["tensor_align"])
            self.kinds: Dict[str, int] = {k: int(v) for k, v in wh["kinds"].items()}
            self.flags: Dict[str, int] = {k: int(v) for k, v in wh["flags"].items()}
            desc = _struct(wh["tensor_desc"], int(wh["tensor_desc_size"]))
            self.tensor_desc_dtype: np.dtype = desc
            self.header_dtype: np.dtype = _struct(wh["fields"], self.header_size, desc)
            self.dtype_codes: Dict[int, np.dtype] = {
                int(d["code"]): np.dtype(_NUMPY[d["dtype"]]) for d in raw["dtype_codes"] if d["dtype"] in _NUMPY
            }
            self.stream: List[TensorSpec] = [_tensor(t) for t in raw["frame"]["tensors"]]
            self.control_tensor: TensorSpec = _tensor(raw["control"]["tensors"][0])
            self.control_layout: str = raw["control"].get("layout", "")
            self.protocol: Dict[str, str] = dict(raw.get("protocol", {}))
        except KeyError as e:
            raise ContractError(f"the contract lacks {e} (a `describe` older than this client?)") from None
        except (IndexError, TypeError, ValueError) as e:
            raise ContractError(f"the contract is malformed: {e}") from None
        if self.header_dtype.itemsize != self.header_size:
            raise ContractError(f"header fields span {self.header_dtype.itemsize} bytes, the contract says {self.header_size}")
        if len(self.stream) > self.max_tensors:
            raise ContractError(f"{len(self.stream)} stream fields > {self.max_tensors} tensors per sample")

    @classmethod
    def from_stack(cls, stack: Union[str, os.PathLike], exe: Optional[Union[str, os.PathLike]] = None) -> "Contract":
        """Ask the runtime: run `drivingagent describe --json STACK`."""
        cmd = [find_executable(exe), "describe", "--json", str(stack)]
        try:
            out = subprocess.run(cmd, capture_output=True, check=False, text=True)
        except OSError as e:
            raise ContractError(f"cannot run `{cmd[0]}`: {e}") from None
        if out.returncode != 0:
            raise ContractError(f"`{' '.join(cmd)}` failed: {out.stderr.strip()}")
        return cls(json.loads(out.stdout))

    @classmethod
    def from_json(cls, source: Union[str, os.PathLike, Mapping[str, Any]]) -> "Contract":
        """From the output of `describe --json`: a parsed object or the path of a file holding it."""
        if isinstance(source, Mapping):
            return cls(source)
        try:
            return cls(json.loads(Path(source).read_text()))
        except OSError as e:
            raise ContractError(f"cannot read the contract `{source}`: {e}") from None
        except json.JSONDecodeError as e:
            raise ContractError(f"`{source}` is not JSON: {e}") from None

    def stream_field(self, name: str) -> TensorSpec:
        for t in self.stream:
            if t.name == name:
                return t
        raise KeyError(name)

    def layout(self) -> Tuple[List[int], int]:
        """Byte offsets of the stream fields in a frame sample, and the sample's size in bytes
        (the runtime's layout: each tensor after the header at the tensor alignment)."""

        def up(n: int) -> int:
            return -(-n // self.tensor_align) * self.tensor_align

        offsets, at = [], up(self.header_size)
        for t in self.stream:
            offsets.append(at)
            at = up(at + t.nbytes)
        return offsets, at
