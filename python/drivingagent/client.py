"""Publish frames to a running stack and read its control outputs over iceoryx2.

A :class:`Client` opens the stack's two services exactly as the runtime does (the settings come
from the :class:`~drivingagent.contract.Contract`), so either side may start first. A frame is a
mapping from stream-field name to a NumPy array; it is checked against the contract (names,
dtypes, full shapes including the batch dimension) and written straight into a loaned
shared-memory sample: the runtime's scheduler and every worker that reads a stream field read
that sample in place.
"""

from __future__ import annotations

import ctypes
import os
import time
from dataclasses import dataclass
from typing import Iterator, Mapping, Optional

import iceoryx2 as iox
import numpy as np

from .contract import Contract, ContractError

# Quiet iceoryx2's start-up chatter ("No config file was loaded"), as the runtime does, unless
# IOX2_LOG_LEVEL asks for more.
iox.set_log_level_from_env_or(iox.LogLevel.Error)


class FrameError(ValueError):
    """A frame that does not match the stack's stream fields (names the field and both sides)."""


class ClientError(RuntimeError):
    """The services could not be opened, or the runtime is not there."""


@dataclass(frozen=True)
class Control:
    """One control output as the runtime published it."""

    frame_id: int
    event_time_ns: int
    #: Header flags (see :attr:`Contract.flags`).
    flags: int
    #: The control tensor (a copy, so it outlives the sample), shape as in the contract.
    values: np.ndarray
    #: True when this is the held fallback (no fresh output for the frame).
    fallback: bool
    #: When this process received it (``time.perf_counter_ns()``).
    received_ns: int


def _settings(builder, spec):
    return (
        builder.max_publishers(spec.max_publishers)
        .max_subscribers(spec.max_subscribers)
        .subscriber_max_buffer_size(spec.subscriber_max_buffer_size)
        .subscriber_max_borrowed_samples(spec.subscriber_max_borrowed_samples)
        .history_size(spec.history_size)
        .enable_safe_overflow(spec.enable_safe_overflow)
    )


_ELEMENTS = {"u64": ctypes.c_uint64}


class Client:
    """The simulator's side of a stack: publishes frames, reads control outputs."""

    def __init__(self, contract: Contract, node_name: Optional[str] = None):
        self.contract = c = contract
        if c.frames.payload_element_type not in _ELEMENTS or c.control.payload_element_type not in _ELEMENTS:
            raise ContractError(f"payload element type `{c.frames.payload_element_type}` is not served by this client")
        self._offsets, self.frame_bytes = c.layout()
        self._words = -(-self.frame_bytes // 8)
        self._sequence = 0
        self._last: Optional[tuple] = None
        name = node_name or f"da-{c.stack}-py-{os.getpid()}"
        try:
            self._node = iox.NodeBuilder.new().name(iox.NodeName.new(name)).create(iox.ServiceType.Ipc)
            payload = iox.Slice[_ELEMENTS[c.frames.payload_element_type]]
            self._frames = _settings(
                self._node.service_builder(iox.ServiceName.new(c.frames.name)).publish_subscribe(payload), c.frames
            ).open_or_create()
            self._control = _settings(
                self._node.service_builder(iox.ServiceName.new(c.control.name)).publish_subscribe(payload), c.control
            ).open_or_create()
            self._publisher = (
                self._frames.publisher_builder()
                .initial_max_slice_len(self._words)
                .allocation_strategy(iox.AllocationStrategy.PowerOfTwo)
                .create()
            )
            self._subscriber = self._control.subscriber_builder().create()
        except Exception as e:  # the bindings raise their own error types
            raise ClientError(
                f"cannot open `{c.frames.name}` / `{c.control.name}`: {type(e).__name__}: {e} "
                "(a service created earlier with other settings? `drivingagent describe` prints the runtime's)"
            ) from None
        self._header = np.zeros((), dtype=c.header_dtype)

    # ---- readiness ----

    def ready(self) -> bool:
        """The runtime is taking frames: it opens its control publisher last, after its frames
        subscriber and (kernel mode) every worker."""
        return (
            self._control.dynamic_config.number_of_publishers >= 1
            and self._frames.dynamic_config.number_of_subscribers >= 1
        )

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Block until :meth:`ready`; :class:`ClientError` after `timeout_s`."""
        t0 = time.monotonic()
        while not self.ready():
            if time.monotonic() - t0 > timeout_s:
                raise ClientError(f"no runtime took `{self.contract.frames.name}` within {timeout_s} s")
            time.sleep(0.01)
        # A publisher sees a new subscriber when it next looks at its connections.
        self._publisher.update_connections()

    # ---- frames ----

    def check(self, arrays: Mapping[str, np.ndarray]) -> None:
        """Raise :class:`FrameError` unless `arrays` holds exactly the stream fields, each with
        its dtype and full shape (an equal element count is not enough)."""
        names = [t.name for t in self.contract.stream]
        extra = sorted(set(arrays) - set(names))
        missing = [n for n in names if n not in arrays]
        if extra or missing:
            raise FrameError(f"frame fields: missing {missing}, unknown {extra} (the stack's stream fields: {names})")
        for t in self.contract.stream:
            a = arrays[t.name]
            if not isinstance(a, np.ndarray):
                raise FrameError(f"field `{t.name}`: a {type(a).__name__}, expected a numpy array")
            if a.dtype != t.dtype or tuple(a.shape) != t.shape:
                raise FrameError(f"field `{t.name}` is {a.dtype} {list(a.shape)}, expected {t.dtype} {list(t.shape)}")

    def publish(
        self,
        arrays: Mapping[str, np.ndarray],
        frame_id: int,
        event_time_ns: int,
        first_of_scene: bool = False,
    ) -> int:
        """Publish one frame; returns its sample sequence. Frame ids and event times must
        increase within a scene (the runtime rejects the frame otherwise); a frame flagged
        `first_of_scene` may restart both."""
        self.check(arrays)
        if self._last is not None and not first_of_scene:
            last_id, last_t = self._last
            if frame_id <= last_id or event_time_ns <= last_t:
                raise FrameError(
                    f"frame {frame_id} at {event_time_ns} ns is not after frame {last_id} at {last_t} ns "
                    "(only a frame flagged first_of_scene may restart them)"
                )
        c = self.contract
        flags = c.flags["first_of_scene"] if first_of_scene else 0
        sample = self._publisher.loan_slice_uninit(self._words)
        buf = np.ctypeslib.as_array((ctypes.c_uint8 * (self._words * 8)).from_address(sample.payload_ptr))
        h = self._fill_header(frame_id, event_time_ns, flags, len(c.stream))
        for k, (t, off) in enumerate(zip(c.stream, self._offsets)):
            d = h["tensors"][k]
            d["dtype"] = t.dtype_code
            d["rank"] = len(t.shape)
            d["shape"][: len(t.shape)] = t.shape
            d["byte_offset"] = off
            d["byte_len"] = t.nbytes
            dst = buf[off : off + t.nbytes].view(t.dtype).reshape(t.shape)
            np.copyto(dst, arrays[t.name])
        self._write(buf, h, sample)
        self._last = (frame_id, event_time_ns)
        return self._sequence

    def end(self) -> None:
        """Tell the runtime the stream has ended (its run stops after this)."""
        sample = self._publisher.loan_slice_uninit(self._words)
        buf = np.ctypeslib.as_array((ctypes.c_uint8 * (self._words * 8)).from_address(sample.payload_ptr))
        self._write(buf, self._fill_header(0, 0, self.contract.flags["end_of_stream"], 0), sample)

    def _fill_header(self, frame_id: int, event_time_ns: int, flags: int, tensors: int) -> np.ndarray:
        c = self.contract
        h = self._header
        h.fill(0)
        self._sequence += 1
        h["magic"] = c.magic
        h["version"] = c.version
        h["kind"] = c.kinds["frame"]
        h["frame_id"] = frame_id
        h["event_time_ns"] = event_time_ns
        h["sequence"] = self._sequence
        h["tensor_count"] = tensors
        h["flags"] = flags
        return h

    def _write(self, buf: np.ndarray, h: np.ndarray, sample) -> None:
        hs = self.contract.header_size
        buf[:hs] = np.frombuffer(h.tobytes(), dtype=np.uint8)
        # Padding between tensors is zeroed (the runtime reads only what the descriptors name).
        first = self._offsets[0] if self._offsets else hs
        buf[hs:first] = 0
        sample.assume_init().send()

    # ---- control outputs ----

    def receive(self) -> Optional[Control]:
        """The next control output, if one has arrived (never blocks)."""
        s = self._subscriber.receive()
        if s is None:
            return None
        try:
            return self._parse(s)
        finally:
            s.delete()

    def _parse(self, s) -> Control:
        c = self.contract
        n = s.payload().len() * 8
        raw = np.ctypeslib.as_array((ctypes.c_uint8 * n).from_address(s.payload_ptr))
        if n < c.header_size:
            raise ClientError(f"a control sample of {n} bytes is shorter than the {c.header_size}-byte header")
        h = np.frombuffer(raw[: c.header_size].tobytes(), dtype=c.header_dtype)[0]
        if int(h["magic"]) != c.magic or int(h["version"]) != c.version or int(h["kind"]) != c.kinds["control"]:
            raise ClientError(
                f"not a control sample: magic {int(h['magic']):#x}, version {int(h['version'])}, kind {int(h['kind'])}"
            )
        t = c.control_tensor
        d = h["tensors"][0]
        dtype = c.dtype_codes.get(int(d["dtype"]))
        shape = tuple(int(x) for x in d["shape"][: int(d["rank"])])
        off, length = int(d["byte_offset"]), int(d["byte_len"])
        if int(h["tensor_count"]) < 1 or dtype != t.dtype or off + length > n:
            raise ClientError(f"control sample for frame {int(h['frame_id'])}: tensor 0 is {dtype} {list(shape)}, expected {t.dtype} {list(t.shape)}")
        values = raw[off : off + length].view(dtype).reshape(shape).copy()
        flags = int(h["flags"])
        return Control(
            frame_id=int(h["frame_id"]),
            event_time_ns=int(h["event_time_ns"]),
            flags=flags,
            values=values,
            fallback=bool(flags & c.flags["fallback"]),
            received_ns=time.perf_counter_ns(),
        )

    def replies(self, timeout_s: float = 1.0, poll_s: float = 0.0001) -> Iterator[Control]:
        """Control outputs as they arrive; stops after `timeout_s` without one."""
        last = time.monotonic()
        while True:
            r = self.receive()
            if r is not None:
                last = time.monotonic()
                yield r
            elif time.monotonic() - last > timeout_s:
                return
            else:
                time.sleep(poll_s)

    def wait_control(self, frame_id: int, timeout_s: float = 10.0, poll_s: float = 0.00005) -> Control:
        """The control output of `frame_id` (older ones are passed over); :class:`ClientError`
        if it has not come within `timeout_s`."""
        t0 = time.monotonic()
        while True:
            r = self.receive()
            if r is not None:
                if r.frame_id == frame_id:
                    return r
                continue
            if time.monotonic() - t0 > timeout_s:
                raise ClientError(f"no control output for frame {frame_id} within {timeout_s} s")
            time.sleep(poll_s)

    def close(self) -> None:
        """Release the ports and the node (also done when the client is garbage collected)."""
        for a in ("_subscriber", "_publisher"):
            p = getattr(self, a, None)
            if p is not None:
                p.delete()
                setattr(self, a, None)
        # The services live as long as a node holds them: let go of ours.
        self._frames = self._control = self._node = None

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
