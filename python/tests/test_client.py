"""The Python client against the real runtime: `drivingagent run --source iceoryx`, driven from
here for >= 1000 frames in both start orders and both modes; bad frames named; a service
created with other settings named by the runtime.

Needs `$DRIVINGAGENT` (the binary; `tests/tests/kernel/python_client.rs` sets it) and the installed
package (`python/provision-venv.sh`). Run: `python -m unittest discover -s python/tests -v`.
"""

from __future__ import annotations

import csv
import ctypes
import os
import re
import subprocess
import sys
import tempfile
import time
import unittest
from pathlib import Path

import iceoryx2 as iox
import numpy as np

import drivingagent
from drivingagent import Client, ClientError, Contract, ContractError, FrameError

EXE = os.environ.get("DRIVINGAGENT", "drivingagent")
# The package under test is the installed one, not the source folder beside this file.
assert "site-packages" in drivingagent.__file__, drivingagent.__file__

TMP = Path(tempfile.mkdtemp(prefix="da-pyclient-"))
LOOPS = 9  # 9 x the 120-frame stream = 1080 frames per run
POLICY_CHARGE = ["--policy-latency-ms", "0.01"]  # a fixed charge per plan-policy decision


def sh(*args, **kw):
    out = subprocess.run([EXE, *map(str, args)], capture_output=True, text=True, **kw)
    if out.returncode != 0:
        raise AssertionError(f"drivingagent {' '.join(map(str, args))} failed:\n{out.stderr}")
    return out.stdout


def setUpModule():
    global STACK, STREAM, WORLD_RUN
    ref = TMP / "ref"
    # A barely trained reference stack (seconds), renamed so its services are this test's own.
    sh("reference", "--size", "smoke", "--out", ref, "--cache", TMP / "models")
    text = (ref / "stack.ron").read_text()
    name = f"pyclient-{os.getpid()}"
    (ref / "stack.ron").write_text(re.sub(r'name: "reference"', f'name: "{name}"', text, count=1))
    STACK = ref / "stack.ron"
    STREAM = TMP / "stream"
    sh("export-stream", STACK, "--source", "world:val:0..3", "--out", STREAM)
    # The same frames run in-process from the world source: what every replay must reproduce.
    # Each plan-policy decision is charged a fixed cost in both, so that the logs compare
    # byte for byte (by default the charge is the decision's measured wall time).
    WORLD_RUN = TMP / "world-run"
    sh("run", STACK, "--source", "world:val:0..3", "--policy", "zero-shot", *POLICY_CHARGE, "--out", WORLD_RUN)


def load_stream(contract):
    fields = {t.name: np.load(STREAM / f"{t.name}.npy") for t in contract.stream}
    return fields, np.load(STREAM / "frame_id.npy"), np.load(STREAM / "event_time_ns.npy"), np.load(STREAM / "first_of_scene.npy")


def frames_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


class Runtime:
    """`drivingagent run STACK --source iceoryx` as a child process."""

    def __init__(self, *extra, out=None, stack=None, idle_s=60):
        self.out = out
        args = [EXE, "run", str(stack or STACK), "--source", "iceoryx", "--idle-s", str(idle_s), "--policy", "zero-shot", *POLICY_CHARGE, *extra]
        if out is not None:
            args += ["--out", str(out)]
        self.p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def wait(self, timeout=120):
        try:
            stdout, stderr = self.p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()  # never leave a scheduler on the stack's services for the next test
            stdout, stderr = self.p.communicate()
            raise AssertionError(f"drivingagent run did not end within {timeout} s:\n{stderr}") from None
        return self.p.returncode, stdout, stderr


def renamed_stack(tag):
    """A copy of the stack under another name (its own services), beside the original."""
    path = STACK.with_name(f"stack-{tag}.ron")
    path.write_text(re.sub(r'name: "[^"]*"', f'name: "{tag}-{os.getpid()}"', STACK.read_text(), count=1))
    return path


class ContractTest(unittest.TestCase):
    def test_the_header_dtype_is_the_runtimes_layout(self):
        c = Contract.from_stack(STACK)
        self.assertEqual(c.header_dtype.itemsize, c.header_size)
        for f in c.raw["wire_header"]["fields"]:
            self.assertEqual(c.header_dtype.fields[f["name"]][1], f["offset"], f["name"])
        for f in c.raw["wire_header"]["tensor_desc"]:
            self.assertEqual(c.tensor_desc_dtype.fields[f["name"]][1], f["offset"], f["name"])
        self.assertEqual([t.name for t in c.stream], ["bev", "open_view", "command", "speed", "instruction_bow"])
        self.assertEqual(c.stream_field("bev").shape, (1, 8, 64, 64))
        offsets, size = c.layout()
        self.assertTrue(all(o % c.tensor_align == 0 for o in offsets) and size >= offsets[-1])

    def test_a_broken_contract_is_named(self):
        bad = TMP / "bad.json"
        bad.write_text("{not json")
        with self.assertRaisesRegex(ContractError, "is not JSON"):
            Contract.from_json(bad)
        raw = Contract.from_stack(STACK).raw
        lacking = {k: v for k, v in raw.items() if k != "wire_header"}
        with self.assertRaisesRegex(ContractError, "lacks 'wire_header'"):
            Contract.from_json(lacking)
        with self.assertRaisesRegex(ContractError, "nonexistent"):
            Contract.from_stack("/nonexistent/stack.ron")


class BadFramesTest(unittest.TestCase):
    """Checked in the client before anything is published: each names the field and both sides."""

    @classmethod
    def setUpClass(cls):
        cls.contract = Contract.from_stack(STACK)
        cls.client = Client(cls.contract, node_name=f"da-pyclient-bad-{os.getpid()}")
        fields, *_ = load_stream(cls.contract)
        cls.good = {k: v[0] for k, v in fields.items()}

    @classmethod
    def tearDownClass(cls):
        cls.client.close()

    def test_transposed_wrong_dtype_missing_and_unknown(self):
        f = dict(self.good, bev=np.ascontiguousarray(self.good["bev"].reshape(1, 64, 64, 8)))
        with self.assertRaisesRegex(FrameError, r"field `bev` is float32 \[1, 64, 64, 8\], expected float32 \[1, 8, 64, 64\]"):
            self.client.check(f)
        f = dict(self.good, speed=self.good["speed"].astype(np.float64))
        with self.assertRaisesRegex(FrameError, "field `speed` is float64"):
            self.client.check(f)
        f = {k: v for k, v in self.good.items() if k != "command"}
        with self.assertRaisesRegex(FrameError, r"missing \['command'\]"):
            self.client.check(f)
        with self.assertRaisesRegex(FrameError, r"unknown \['lidar'\]"):
            self.client.check(dict(self.good, lidar=np.zeros(3, np.float32)))
        with self.assertRaisesRegex(FrameError, "field `bev`: a list"):
            self.client.check(dict(self.good, bev=[0.0]))

    def test_ids_and_times_must_increase_within_a_scene(self):
        self.client.publish(self.good, 5, 1_000, first_of_scene=True)
        with self.assertRaisesRegex(FrameError, "frame 5 at 2000 ns is not after frame 5 at 1000 ns"):
            self.client.publish(self.good, 5, 2_000)
        self.client.publish(self.good, 0, 0, first_of_scene=True)  # a new scene may restart both


class ReplayTest(unittest.TestCase):
    """>= 1000 frames through `run --source iceoryx`, each answered, in both start orders."""

    def replay(self, client, fields, ids, times, firsts):
        n = len(ids)
        period = int(times[-1] - times[0]) + 500_000_000
        got = []
        for loop in range(LOOPS):
            for i in range(n):
                frame = {k: v[i] for k, v in fields.items()}
                client.publish(frame, int(ids[i]), int(times[i]) + loop * period, first_of_scene=bool(firsts[i]))
                c = client.wait_control(int(ids[i]), timeout_s=30)
                got.append(c)
        client.end()
        return got

    def check(self, got, code, stdout, stderr, out, contract, kernel):
        n = len(np.load(STREAM / "frame_id.npy"))
        self.assertEqual(code, 0, stderr)
        self.assertEqual(len(got), LOOPS * n)
        self.assertGreaterEqual(len(got), 1000)
        ids = np.load(STREAM / "frame_id.npy")
        self.assertEqual([c.frame_id for c in got], [int(i) for _ in range(LOOPS) for i in ids])
        self.assertTrue(all(c.values.shape == contract.control_tensor.shape for c in got))
        self.assertNotIn("Input:", stdout)  # no frame rejected or dropped
        rows = frames_csv(out / "frames.csv")
        self.assertEqual(len(rows), len(got))
        world = frames_csv(WORLD_RUN / "frames.csv")
        # The frames arrived as the world source gives them: the same control outputs (frames.csv
        # holds 4 decimals) and, in theoretical mode, the same decisions frame for frame.
        # Kernel mode's decisions depend on when refreshes land (wall clock), so there only
        # the flags are checked: a held fallback is flagged exactly where the run logged one.
        if kernel:
            logged = [r["control_from"] == "fallback" for r in rows]
            self.assertEqual([c.fallback for c in got], logged)
            return
        self.assertFalse(any(c.fallback for c in got), "a held fallback in theoretical mode")
        want = np.array([[float(x) for x in r["control"].split()] for r in world])
        for loop in range(LOOPS):
            mine = np.stack([c.values.ravel() for c in got[loop * n : (loop + 1) * n]])
            self.assertLess(np.abs(mine - want).max(), 6e-5, f"loop {loop}")
        if True:
            keys = [k for k in world[0] if not k.startswith(("l2_", "col_", "event_time"))]
            for i, (a, b) in enumerate(zip(world, rows[:n])):
                self.assertEqual({k: a[k] for k in keys}, {k: b[k] for k in keys}, f"frame {i}")

    def run_order(self, runtime_first, kernel):
        contract = Contract.from_stack(STACK)
        stream = load_stream(contract)
        out = TMP / f"run-{'rt' if runtime_first else 'client'}-first-{'kernel' if kernel else 'theoretical'}"
        extra = ["--kernel"] if kernel else []
        if runtime_first:
            rt = Runtime(*extra, out=out)
            time.sleep(0.2)
            client = Client(contract)
        else:
            client = Client(contract)  # creates both services with the runtime's settings
            rt = Runtime(*extra, out=out)
        try:
            client.wait_ready(120)
            got = self.replay(client, *stream)
        finally:
            client.close()
        code, stdout, stderr = rt.wait()
        self.check(got, code, stdout, stderr, out, contract, kernel)

    def test_runtime_first_theoretical(self):
        self.run_order(runtime_first=True, kernel=False)

    def test_client_first_theoretical(self):
        self.run_order(runtime_first=False, kernel=False)

    def test_runtime_first_kernel(self):
        self.run_order(runtime_first=True, kernel=True)

    def test_client_first_kernel(self):
        self.run_order(runtime_first=False, kernel=True)


class RejectedByTheRuntimeTest(unittest.TestCase):
    def test_a_nan_frame_and_a_control_kind_frame_are_rejected_counted_and_the_stream_goes_on(self):
        contract = Contract.from_stack(STACK)
        fields, ids, times, firsts = load_stream(contract)
        rt = Runtime()
        client = Client(contract)
        client.wait_ready(60)
        frame = lambda i: {k: v[i] for k, v in fields.items()}
        got = []
        for i in range(6):
            f = frame(i)
            if i == 2:
                f["bev"] = f["bev"].copy()
                f["bev"][0, 3, 10, 11] = np.nan
            if i == 4:
                # A sample that says it is a control output (kind 2) on the frames service.
                client.contract.kinds["frame"], kind = contract.kinds["control"], contract.kinds["frame"]
            client.publish(f, int(ids[i]), int(times[i]), first_of_scene=bool(firsts[i]))
            if i == 4:
                client.contract.kinds["frame"] = kind
            if i in (2, 4):
                with self.assertRaises(ClientError):
                    client.wait_control(int(ids[i]), timeout_s=0.5)
            else:
                got.append(client.wait_control(int(ids[i]), timeout_s=30).frame_id)
        client.end()
        client.close()
        code, stdout, stderr = rt.wait()
        self.assertEqual(code, 0, stderr)
        self.assertEqual(got, [0, 1, 3, 5])
        self.assertIn("frame 2 (event time 1000000000 ns): tensor 0 (`bev`) holds 1 non-finite value(s), the first NaN at element 12939", stderr)
        self.assertIn("frame 4 (event time 2000000000 ns): wire kind 2 is not a frame (1; 2 is a control output", stderr)
        self.assertIn("Input: 2 frame(s) rejected (each named on stderr; 1 for a non-finite value), 0 dropped", stdout)

    def test_services_created_with_iceoryx2_defaults_are_named_with_the_settings_to_use(self):
        stack = renamed_stack("defaults")
        contract = Contract.from_stack(stack)
        node = iox.NodeBuilder.new().create(iox.ServiceType.Ipc)
        svc = (
            node.service_builder(iox.ServiceName.new(contract.frames.name))
            .publish_subscribe(iox.Slice[ctypes.c_uint64])
            .open_or_create()
        )
        pub = svc.publisher_builder().initial_max_slice_len(16).create()
        try:
            code, stdout, stderr = Runtime(stack=stack, idle_s=5).wait(timeout=60)
        finally:
            pub.delete()
            del svc, node
        self.assertNotEqual(code, 0)
        self.assertIn(contract.frames.name, stderr)
        self.assertIn("DoesNotSupport", stderr)
        self.assertIn("another process created it first with other ones", stderr)
        self.assertIn("subscriber_max_buffer_size: 8", stderr)


if __name__ == "__main__":
    unittest.main()
