"""Replay a recorded stream into a running stack and print the control path's latency.

    drivingagent reference --size quick --out .cache/reference-quick
    drivingagent export-stream .cache/reference-quick/stack.ron --source world:val:0..3 --out /tmp/stream
    drivingagent run .cache/reference-quick/stack.ron --source iceoryx &      # or --kernel
    python python/examples/replay.py /tmp/stream

The stream folder is what `drivingagent export-stream` writes: one `.npy` per stream field
(`[N, <shape>]`), `frame_id.npy`, `event_time_ns.npy`, `first_of_scene.npy` and the runtime's
`contract.json`. Each frame is published, then its control output awaited (lock step, as a
simulator that steps on the control does); the latency is publish → control received, in this
process, on `time.perf_counter_ns`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from drivingagent import Client, Contract


def load_stream(folder: Path, contract: Contract):
    fields = {t.name: np.load(folder / f"{t.name}.npy", mmap_mode="r") for t in contract.stream}
    ids = np.load(folder / "frame_id.npy")
    times = np.load(folder / "event_time_ns.npy")
    firsts = np.load(folder / "first_of_scene.npy")
    for name, a in fields.items():
        if a.shape[0] != len(ids):
            raise SystemExit(f"{folder}/{name}.npy has {a.shape[0]} frames, frame_id.npy {len(ids)}")
    return fields, ids, times, firsts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("stream", type=Path, help="a folder written by `drivingagent export-stream`")
    ap.add_argument("--stack", type=Path, help="read the contract from the runtime (`describe --json`) instead of STREAM/contract.json")
    ap.add_argument("--loops", type=int, default=1, help="replay the stream this many times (each loop starts a scene)")
    ap.add_argument("--hz", type=float, default=0.0, help="pace frames at this rate (0: as fast as the stack answers)")
    ap.add_argument("--timeout-s", type=float, default=10.0, help="how long to wait for one control output")
    ap.add_argument("--ready-timeout-s", type=float, default=120.0, help="how long to wait for the runtime")
    ap.add_argument("--controls-out", type=Path, help="write every control output here (.npy, [frames, ...])")
    ap.add_argument("--no-end", action="store_true", help="do not send end-of-stream when done")
    args = ap.parse_args(argv)

    contract = Contract.from_stack(args.stack) if args.stack else Contract.from_json(args.stream / "contract.json")
    fields, ids, times, firsts = load_stream(args.stream, contract)
    n = len(ids)
    lat_us, controls, fallbacks = [], [], 0
    with Client(contract) as client:
        client.wait_ready(args.ready_timeout_s)
        t_start = time.perf_counter()
        # Frame ids and event times restart at each scene (flagged); a further loop shifts the
        # event time past the last one, so the whole replay is one increasing clock.
        period = int(times[-1] - times[0]) + 500_000_000 if n else 0
        for loop in range(args.loops):
            for i in range(n):
                frame = {name: np.asarray(a[i]) for name, a in fields.items()}
                first = bool(firsts[i]) or i == 0
                if args.hz > 0:
                    due = t_start + (loop * n + i) / args.hz
                    while time.perf_counter() < due:
                        time.sleep(min(0.001, max(0.0, due - time.perf_counter())))
                t0 = time.perf_counter_ns()
                client.publish(frame, int(ids[i]), int(times[i]) + loop * period, first_of_scene=first)
                c = client.wait_control(int(ids[i]), args.timeout_s)
                lat_us.append((c.received_ns - t0) / 1e3)
                fallbacks += c.fallback
                controls.append(c.values)
        wall = time.perf_counter() - t_start
        if not args.no_end:
            client.end()
    lat = np.array(lat_us)
    p = np.percentile(lat, [50, 90, 99, 99.9]) if len(lat) else [float("nan")] * 4
    print(f"{len(lat)} frame(s) from {args.stream}, each answered; {fallbacks} held fallback(s); {len(lat) / wall:.1f} frames/s")
    print(f"publish -> control received: p50 {p[0]:.0f} us, p90 {p[1]:.0f} us, p99 {p[2]:.0f} us, p99.9 {p[3]:.0f} us, max {lat.max():.0f} us")
    if args.controls_out:
        np.save(args.controls_out, np.stack(controls))
    return 0


if __name__ == "__main__":
    sys.exit(main())
