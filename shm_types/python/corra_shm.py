#!/usr/bin/env python3
"""Read corra's shared-memory streams from Python.

ctypes mirrors of the `#[repr(C)]` payloads of `shm_types` (schema 1; `ControlCommand`
schema 2, with the car's command `car`) and a small client
on iceoryx2's Python binding (PyPI `iceoryx2==0.10.0`, the same iceoryx2 release as the
Rust processes). It opens the services exactly as the Rust processes do (latest-value
QoS: history 1, buffer 1, safe overflow), so it can run beside a live corra, e.g. as a
vehicle driver reading `ControlCommand`, or as a logger.

    python3 shm_types/python/corra_shm.py --config configs/full_scale.toml --seconds 5
        prints one JSON line per new traffic frame, command and health record
    python3 shm_types/python/corra_shm.py --layout
        prints the mirrors' sizes and field offsets (checked against the Rust types by
        shm_types/tests/python_mirror.rs); needs no iceoryx2

As a library:

    import corra_shm
    client = corra_shm.Client.from_config("configs/full_scale.toml")
    cmd = client.latest_command()      # a ControlCommand, or None
    frame = client.latest_frame()      # a TrafficFrame, or None
    for health in client.health():     # every new Health record
        ...

The mirrors carry the Rust type names (`corra.TrafficFrame.v1`, `corra.ControlCommand.v2`,
...): iceoryx2 refuses a
service whose type name or size differs, so a mirror of another schema cannot misread.
"""

import ctypes
import json
import sys
import time

SCHEMA_VERSION = 1            # TrafficFrame, LambdaAdvice, Health
CONTROL_COMMAND_SCHEMA = 2    # ControlCommand (shm_types::CONTROL_COMMAND_SCHEMA)
MAX_OBSTACLES = 16
MAX_HORIZON = 64
MAX_METRICS = 48
METRIC_NAME_LEN = 24
DETAIL_LEN = 48

TRAFFIC_FRAME = "corra/traffic_frame"
LAMBDA_ADVICE = "corra/lambda_advice"
CONTROL_COMMAND = "corra/control_command"
HEALTH = "corra/health"

OBJ_VALID = 1 << 0
OBJ_OCCLUDED = 1 << 1
OBJ_OUTLIER = 1 << 2
OBJ_WARMING_UP = 1 << 3
MODE_NORMAL = 1
MODE_MINIMUM_RISK = 2
MODE_WAITING = 3

# The QoS every corra process opens its services with (shm_types::ipc).
MAX_PUBLISHERS = 8
MAX_SUBSCRIBERS = 16
MAX_NODES = 32

u32, u64, i32, f64 = ctypes.c_uint32, ctypes.c_uint64, ctypes.c_int32, ctypes.c_double


class _Payload(ctypes.Structure):
    TYPE_NAME = ""

    @classmethod
    def type_name(cls):
        return cls.TYPE_NAME

    def to_dict(self):
        out = {}
        for name, _ in self._fields_:
            v = getattr(self, name)
            if isinstance(v, _Payload):
                v = v.to_dict()
            elif isinstance(v, ctypes.Array):
                v = [x.to_dict() if isinstance(x, _Payload) else
                     (list(x) if isinstance(x, ctypes.Array) else x) for x in v]
            out[name] = v
        return out


class ObjectState(_Payload):
    TYPE_NAME = "corra.ObjectState.v1"
    _fields_ = [("x", f64), ("y", f64), ("vx", f64), ("vy", f64), ("ax", f64), ("ay", f64),
                ("yaw", f64), ("age_ns", u64), ("id", u32), ("flags", u32)]


class TrafficFrame(_Payload):
    TYPE_NAME = "corra.TrafficFrame.v1"
    _fields_ = [("schema", u32), ("n_obstacles", u32), ("seq", u64), ("stamp_ns", u64),
                ("vicon_frame", u64), ("source", u32), ("_reserved", u32),
                ("ego", ObjectState), ("obstacles", ObjectState * MAX_OBSTACLES)]


class LambdaEntry(_Payload):
    TYPE_NAME = "corra.LambdaEntry.v1"
    _fields_ = [("obstacle_id", u32), ("lambda_", i32)]


class LambdaAdvice(_Payload):
    TYPE_NAME = "corra.LambdaAdvice.v1"
    _fields_ = [("schema", u32), ("n", u32), ("seq", u64), ("decision_seq", u64),
                ("frame_seq", u64), ("vicon_frame", u64), ("decided_ns", u64),
                ("heartbeat_ns", u64), ("source", u32), ("reason", u32),
                ("entries", LambdaEntry * MAX_OBSTACLES), ("detail", ctypes.c_uint8 * DETAIL_LEN)]


class LambdaUsed(_Payload):
    TYPE_NAME = "corra.LambdaUsed.v1"
    _fields_ = [("obstacle_id", u32), ("lambda_", i32), ("source", u32), ("reason", u32)]


class CarCommand(_Payload):
    TYPE_NAME = "corra.CarCommand.v1"
    _fields_ = [("accel", f64), ("steer", f64), ("speed", f64), ("valid", u32), ("_pad", u32)]


class ControlCommand(_Payload):
    TYPE_NAME = "corra.ControlCommand.v2"
    _fields_ = [("schema", u32), ("mode", u32), ("seq", u64), ("stamp_ns", u64),
                ("frame_seq", u64), ("advice_seq", u64), ("frame_age_ns", u64),
                ("advice_age_ns", u64), ("solve_ns", u64), ("ux", f64), ("uy", f64),
                ("cost", f64), ("dt", f64), ("solve_status", u32), ("iterations", u32),
                ("horizon", u32), ("reason", u32), ("infeasible_stage", u32),
                ("n_obstacles", u32), ("lambda_", LambdaUsed * MAX_OBSTACLES),
                ("plan_states", (f64 * 4) * (MAX_HORIZON + 1)),
                ("plan_controls", (f64 * 2) * MAX_HORIZON), ("car", CarCommand)]


class Metric(_Payload):
    TYPE_NAME = "corra.Metric.v1"
    _fields_ = [("name", ctypes.c_uint8 * METRIC_NAME_LEN), ("value", f64)]


class Health(_Payload):
    TYPE_NAME = "corra.Health.v1"
    _fields_ = [("schema", u32), ("process", u32), ("pid", u32), ("state", u32),
                ("seq", u64), ("stamp_ns", u64), ("uptime_ns", u64), ("n_metrics", u32),
                ("_reserved", u32), ("metrics", Metric * MAX_METRICS),
                ("detail", ctypes.c_uint8 * DETAIL_LEN)]

    def metric(self, name):
        """The value of metric `name`, or None."""
        for m in self.metrics[: min(self.n_metrics, MAX_METRICS)]:
            if bytes(m.name).rstrip(b"\0").decode("ascii", "replace") == name:
                return m.value
        return None


MIRRORS = [ObjectState, TrafficFrame, LambdaEntry, LambdaAdvice, LambdaUsed, CarCommand,
           ControlCommand, Metric, Health]
# Rust field names where Python needs another (`lambda` is a Python keyword).
RUST_NAMES = {"lambda_": "lambda"}


def layout_lines():
    """`Type size N`, `Type version N` and `Type.field offset` lines for every mirror."""
    lines = []
    for t in MIRRORS:
        name = t.TYPE_NAME.split(".")[1]
        lines.append(f"{name} size {ctypes.sizeof(t)}")
        lines.append(f"{name} version {t.TYPE_NAME.rsplit('.v', 1)[1]}")
        for field, _ in t._fields_:
            lines.append(f"{name}.{RUST_NAMES.get(field, field)} {getattr(t, field).offset}")
    return lines


def ipc_settings(config_path):
    """The `[ipc]` prefix and root path of a corra config (the defaults when absent)."""
    import tomllib
    with open(config_path, "rb") as f:
        cfg = tomllib.load(f)
    ipc = cfg.get("ipc", {})
    return ipc.get("prefix", "corra_"), ipc.get("root_path", "/tmp/iceoryx2/")


class Client:
    """Subscribers to corra's traffic frames, commands, advice and health records."""

    def __init__(self, prefix="corra_", root_path="/tmp/iceoryx2/", name="corra_py_client"):
        import iceoryx2 as iox
        self._iox = iox
        iox.set_log_level_from_env_or(iox.LogLevel.Warn)
        cfg = iox.config.default()
        cfg.global_cfg.prefix = iox.FileName.new(prefix)
        cfg.global_cfg.root_path = iox.Path.new(root_path)
        # iceoryx2's own signal handlers off, as in every corra process.
        self.node = (iox.NodeBuilder.new().name(iox.NodeName.new(name)).config(cfg)
                     .signal_handling_mode(iox.SignalHandlingMode.Disabled)
                     .create(iox.ServiceType.Ipc))
        self._subs = {}

    @classmethod
    def from_config(cls, config_path, name="corra_py_client"):
        prefix, root = ipc_settings(config_path)
        return cls(prefix, root, name)

    def _sub(self, service, payload):
        if service not in self._subs:
            iox = self._iox
            svc = (self.node.service_builder(iox.ServiceName.new(service))
                   .publish_subscribe(payload)
                   .history_size(1).subscriber_max_buffer_size(1).enable_safe_overflow(True)
                   .max_publishers(MAX_PUBLISHERS).max_subscribers(MAX_SUBSCRIBERS)
                   .max_nodes(MAX_NODES)
                   .open_or_create())
            self._subs[service] = (svc, svc.subscriber_builder().create(), payload)
        return self._subs[service][1], payload

    def _receive_all(self, service, payload):
        sub, payload = self._sub(service, payload)
        out = []
        while True:
            sample = sub.receive()
            if sample is None:
                return out
            # Copy out of shared memory before the sample is released.
            value = payload()
            ctypes.memmove(ctypes.byref(value), sample.payload(), ctypes.sizeof(payload))
            out.append(value)

    def _latest(self, service, payload):
        got = self._receive_all(service, payload)
        return got[-1] if got else None

    def latest_frame(self):
        return self._latest(TRAFFIC_FRAME, TrafficFrame)

    def latest_command(self):
        return self._latest(CONTROL_COMMAND, ControlCommand)

    def latest_advice(self):
        return self._latest(LAMBDA_ADVICE, LambdaAdvice)

    def health(self):
        """Every new health record (one publisher per process)."""
        return self._receive_all(HEALTH, Health)


def main(argv):
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", help="a corra config: its [ipc] prefix and root_path")
    ap.add_argument("--seconds", type=float, default=5.0, help="how long to print")
    ap.add_argument("--layout", action="store_true", help="print the mirrors' layout and exit")
    a = ap.parse_args(argv)
    if a.layout:
        print("\n".join(layout_lines()))
        return 0
    client = Client.from_config(a.config) if a.config else Client()
    end = time.monotonic() + a.seconds
    last = {"frame": None, "command": None}
    while time.monotonic() < end:
        f = client.latest_frame()
        if f is not None and f.seq != last["frame"]:
            last["frame"] = f.seq
            print(json.dumps({"stream": "frame", "seq": f.seq, "vicon_frame": f.vicon_frame,
                              "stamp_ns": f.stamp_ns, "ego": f.ego.to_dict(),
                              "n_obstacles": f.n_obstacles}), flush=True)
        c = client.latest_command()
        if c is not None and c.seq != last["command"]:
            last["command"] = c.seq
            print(json.dumps({"stream": "command", "seq": c.seq, "stamp_ns": c.stamp_ns,
                              "schema": c.schema, "mode": c.mode, "ux": c.ux, "uy": c.uy,
                              "frame_seq": c.frame_seq, "solve_status": c.solve_status,
                              "iterations": c.iterations, "car": c.car.to_dict()}),
                  flush=True)
        for h in client.health():
            print(json.dumps({"stream": "health", "process": h.process, "seq": h.seq,
                              "state": h.state}), flush=True)
        time.sleep(0.002)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
