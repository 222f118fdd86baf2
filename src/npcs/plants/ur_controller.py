"""A simulated UR controller on this machine, for ur_rtde to connect to unmodified.

It serves what ur_rtde's ``RTDEReceiveInterface`` and ``RTDEControlInterface`` use:

- the **RTDE** interface (TCP 30004, protocol version 2): protocol version, controller
  version, output recipes streamed as data packages at the asked frequency, input recipes
  written into the controller's registers, start and pause;
- the **dashboard server** (TCP 29999): the few text commands a client asks (version,
  serial number, modes, remote control);
- the **script ports** (TCP 30002 and 30003): a URScript program sent there is started.
  The control script ur_rtde uploads is recognised and its behaviour carried out here, as
  the robot's controller would run it: commands arrive in ``input_int_register_0`` with
  their arguments in the double registers, the script answers in ``output_int_register_0``
  (1 ready, 2 done), runs ``speedl`` in a thread, ``stopl`` for speedStop, sets the RTDE
  watchdog on ``input_int_register_0`` (a missed kick stops the program), ``movel``, and
  stops on command 255.

The arm moves as the MuJoCo arm of :class:`~npcs.plants.rtde.SimulatedUR` (the run's model,
starting at rest at the run's start point), one controller tick per 1/125 s (CB3) or
1/500 s (e-Series), on the wall clock. The protocol follows UR's RTDE guide and the
behaviour of the control script as the client sends it; the implementation is this
project's own. Only loopback addresses are served.

``python -m npcs.plants.ur_controller [CONFIG] [--set KEY=VALUE]`` serves until Ctrl-C, so
``npcs realtime --set plant.kind=ur5_rtde --set plant.ur.host=127.0.0.1`` can run against it.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import math
import re
import selectors
import socket
import struct
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import Config, ConfigError, load_config
from ..ur_models import ur_model_data

__all__ = [
    "SimulatedController",
    "ControllerProcess",
    "RTDE_PORT",
    "DASHBOARD_PORT",
    "SCRIPT_PORTS",
    "RTDEError",
    "field_type",
    "pack_message",
    "MessageReader",
    "encode_values",
    "decode_values",
    "main",
]

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORTS = (30002, 30003)
"""The primary and real-time client interfaces, where URScript programs are sent."""

# --------------------------------------------------------------------------- RTDE protocol

REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
SETUP_OUTPUTS = ord("O")
SETUP_INPUTS = ord("I")
START = ord("S")
PAUSE = ord("P")

_FORMATS = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}
"""RTDE data types and their big-endian struct codes (UR's RTDE guide)."""

_OUTPUTS: dict[str, str] = {
    **dict.fromkeys(
        (
            "timestamp", "actual_execution_time", "speed_scaling", "target_speed_fraction",
            "actual_momentum", "actual_main_voltage", "actual_robot_voltage", "actual_robot_current",
            "standard_analog_input0", "standard_analog_input1", "standard_analog_output0",
            "standard_analog_output1", "io_current", "euromap67_24V_voltage", "euromap67_24V_current",
            "tool_analog_input0", "tool_analog_input1", "tool_output_current", "tool_temperature",
            "tcp_force_scalar", "payload", "joint_position_deviation_ratio", "collision_detection_ratio",
        ),
        "DOUBLE",
    ),
    **dict.fromkeys(
        (
            "target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q",
            "actual_qd", "actual_current", "joint_control_output", "actual_TCP_pose", "actual_TCP_speed",
            "actual_TCP_force", "target_TCP_pose", "target_TCP_speed", "joint_temperatures",
            "actual_joint_voltage", "ft_raw_wrench", "payload_inertia", "actual_current_as_torque",
            "actual_current_window", "target_current_window",
        ),
        "VECTOR6D",
    ),
    **dict.fromkeys(
        ("actual_tool_accelerometer", "elbow_position", "elbow_velocity", "payload_cog"), "VECTOR3D"
    ),
    **dict.fromkeys(("robot_mode", "safety_mode", "safety_status", "tool_output_voltage"), "INT32"),
    **dict.fromkeys(
        (
            "runtime_state", "robot_status_bits", "safety_status_bits", "analog_io_types", "tool_mode",
            "tool_analog_input_types", "output_bit_registers0_to_31", "output_bit_registers32_to_63",
            "input_bit_registers0_to_31", "input_bit_registers32_to_63", "script_control_line",
            "euromap67_input_bits", "euromap67_output_bits", "time_scale_source",
        ),
        "UINT32",
    ),
    **dict.fromkeys(("actual_digital_input_bits", "actual_digital_output_bits"), "UINT64"),
    **dict.fromkeys(("tool_output_mode", "tool_digital_output0_mode", "tool_digital_output1_mode"), "UINT8"),
    "joint_mode": "VECTOR6INT32",
}  # fmt: skip
"""Output fields (controller to client) this controller knows."""

_INPUTS: dict[str, str] = {
    **dict.fromkeys(
        (
            "standard_digital_output_mask", "standard_digital_output", "configurable_digital_output_mask",
            "configurable_digital_output", "tool_digital_output_mask", "tool_digital_output",
            "standard_analog_output_mask", "standard_analog_output_type",
        ),
        "UINT8",
    ),
    **dict.fromkeys(("speed_slider_mask", "input_bit_registers0_to_31", "input_bit_registers32_to_63"), "UINT32"),
    **dict.fromkeys(("speed_slider_fraction", "standard_analog_output_0", "standard_analog_output_1"), "DOUBLE"),
    "external_force_torque": "VECTOR6D",
}  # fmt: skip
"""Input fields (client to controller) this controller knows, besides the registers."""

_REGISTER = re.compile(r"^(input|output)_(int|double|bit)_register_(\d+)$")
N_REGISTERS = 48
"""General-purpose integer and double registers of each direction (0-23 lower, 24-47 upper range)."""


class RTDEError(ValueError):
    """A malformed RTDE message from a client."""


def field_type(name: str, *, output: bool) -> str:
    """The RTDE type of field ``name``, or ``'NOT_FOUND'`` as the controller answers."""
    m = _REGISTER.match(name)
    if m is not None:
        direction, kind, index = m.group(1), m.group(2), int(m.group(3))
        if not output and direction == "output":
            return "NOT_FOUND"
        if kind == "bit":
            return "BOOL" if 64 <= index <= 127 else "NOT_FOUND"
        if index >= N_REGISTERS:
            return "NOT_FOUND"
        return "INT32" if kind == "int" else "DOUBLE"
    table = _OUTPUTS if output else _INPUTS
    return table.get(name, "NOT_FOUND")


def pack_message(command: int, payload: bytes = b"") -> bytes:
    """One RTDE message: ``uint16 size`` (header included), ``uint8 command``, payload."""
    size = 3 + len(payload)
    if size > 0xFFFF:
        raise RTDEError(f"message of {size} bytes does not fit RTDE's 16-bit size")
    return struct.pack(">HB", size, command) + payload


class MessageReader:
    """Splits a byte stream into RTDE messages ``(command, payload)``."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        self._buf += data
        out: list[tuple[int, bytes]] = []
        while len(self._buf) >= 3:
            size, command = struct.unpack_from(">HB", self._buf)
            if size < 3:
                raise RTDEError(f"message size {size} is smaller than its header")
            if len(self._buf) < size:
                break
            out.append((command, bytes(self._buf[3:size])))
            del self._buf[:size]
        return out


def _struct_of(types: Sequence[str]) -> struct.Struct:
    return struct.Struct(">" + "".join(_FORMATS[t] for t in types))


def encode_values(types: Sequence[str], values: Sequence[Any]) -> bytes:
    """Serialise one value per field (vectors as sequences), big-endian."""
    flat: list[Any] = []
    for t, v in zip(types, values, strict=True):
        if _FORMATS[t][0].isdigit():
            flat.extend(v)
        else:
            flat.append(v)
    return _struct_of(types).pack(*flat)


def decode_values(types: Sequence[str], data: bytes) -> list[Any]:
    """The inverse of :func:`encode_values`; RTDEError when the size does not match."""
    st = _struct_of(types)
    if len(data) != st.size:
        raise RTDEError(f"data package of {len(data)} bytes, the recipe needs {st.size}")
    flat = list(st.unpack(data))
    out: list[Any] = []
    i = 0
    for t in types:
        code = _FORMATS[t]
        n = int(code[0]) if code[0].isdigit() else 1
        out.append(flat[i : i + n] if n > 1 else flat[i])
        i += n
    return out


# --------------------------------------------------------------------------- controller state

RUNTIME_STOPPED = 1
RUNTIME_PLAYING = 2
ROBOT_MODE_RUNNING = 7
SAFETY_MODE_NORMAL = 1
SAFETY_MODE_PROTECTIVE_STOP = 3
JOINT_MODE_RUNNING = 253
SAFETY_BIT_NORMAL = 1 << 0
SAFETY_BIT_PROTECTIVE = 1 << 2
SAFETY_BIT_EMERGENCY = 1 << 7
ROBOT_BIT_POWER_ON = 1 << 0
ROBOT_BIT_PROGRAM_RUNNING = 1 << 1

CONTROL_SCRIPT_HEADER = "def rtde_control():"
"""The first line of the control script ur_rtde uploads."""
REALTIME_COMMANDS = frozenset({6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
"""Commands the control script processes at every cycle and answers with 'ready' (1)."""
CMD_MOVEL, CMD_SPEEDL, CMD_SPEED_STOP, CMD_SET_WATCHDOG, CMD_STOP_SCRIPT = 3, 10, 15, 35, 255
STATUS_READY, STATUS_DONE = 1, 2


@dataclass
class _Client:
    """One RTDE connection: its recipes and whether it streams."""

    sock: socket.socket
    reader: MessageReader = field(default_factory=MessageReader)
    protocol: int = 1
    outputs: list[str] = field(default_factory=list)
    output_types: list[str] = field(default_factory=list)
    period_ticks: int = 1
    inputs: dict[int, tuple[list[str], list[str]]] = field(default_factory=dict)
    started: bool = False


@dataclass
class _Motion:
    """A blocking motion of the script (stopl, movel): TCP velocity targets until done."""

    kind: str
    acceleration: float
    target: np.ndarray | None = None
    speed: float = 0.0


class SimulatedController:
    """The controller: servers on ``host`` (a loopback address), the script's behaviour, the arm.

    Parameters
    ----------
    cfg : Config
        The run's config: ``plant.ur.model`` (CB3 or e-Series: controller version, tick rate),
        the arm's start point and its MuJoCo model.
    host : str
        A loopback address to listen on (127.0.0.0/8 or ::1).

    Attributes
    ----------
    counters : dict
        ``speedl``, ``speed_stop``, ``movel``, ``watchdog_set``, ``watchdog_trips``,
        ``scripts``, ``unsupported`` commands seen, ``rtde_clients``, ``bad_messages``.
    """

    def __init__(self, cfg: Config, host: str = "127.0.0.1") -> None:
        from .rtde import SimulatedUR

        if not ipaddress.ip_address(host).is_loopback:
            raise ConfigError(f"the simulated controller serves loopback addresses only, not {host}")
        self.cfg = cfg
        self.host = host
        model = ur_model_data(cfg.plant.ur.model)
        self.series = model.series
        self.tick_hz = model.rtde_hz
        self.dt = 1.0 / self.tick_hz
        self.version = (5, 11, 0, 0) if model.series == "e-Series" else (3, 15, 7, 0)
        # the arm ticks at the controller's rate, whatever the run's tick
        arm_cfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"time_step_s": self.dt})})
        self.robot = SimulatedUR(arm_cfg)
        self.lock = threading.Lock()
        self.tick = 0
        self.inputs_int = [0] * N_REGISTERS
        self.inputs_double = [0.0] * N_REGISTERS
        self.outputs_int = [0] * N_REGISTERS
        self.outputs_double = [0.0] * N_REGISTERS
        self.running = False
        self.protective_stop = False
        self.emergency_stop = False
        self._executing = False
        self._speeding = False
        self._speed_target = np.zeros(3)
        self._speed_acc = 0.5
        self._motion: _Motion | None = None
        self._watchdog_ticks: float | None = None
        self._last_kick_tick = 0
        self.counters = dict.fromkeys(
            ("speedl", "speed_stop", "movel", "watchdog_set", "watchdog_trips", "scripts", "unsupported",
             "rtde_clients", "bad_messages"),
            0,
        )  # fmt: skip
        self.scripts: list[str] = []
        self._selector = selectors.DefaultSelector()
        self._clients: dict[socket.socket, _Client] = {}
        self._dash: dict[socket.socket, bytearray] = {}
        self._script_bufs: dict[socket.socket, bytearray] = {}
        self._listeners: dict[socket.socket, str] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifetime

    def start(self) -> SimulatedController:
        """Listen on the RTDE, dashboard and script ports and run the controller in a thread."""
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        for port, role in (
            (RTDE_PORT, "rtde"),
            (DASHBOARD_PORT, "dashboard"),
            *((p, "script") for p in SCRIPT_PORTS),
        ):
            s = socket.socket(family, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((self.host, port))
            except OSError as err:
                s.close()
                self._close_all()
                raise OSError(
                    err.errno, f"cannot listen on {self.host}:{port} ({role}): {err.strerror}"
                ) from None
            s.listen(8)
            s.setblocking(False)
            self._listeners[s] = role
            self._selector.register(s, selectors.EVENT_READ)
        self._thread = threading.Thread(target=self._loop, name="ur-controller", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and close every connection."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._close_all()

    def __enter__(self) -> SimulatedController:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def trigger_protective_stop(self) -> None:
        """A safety event: the robot stops, the program halts, the safety bits say so."""
        with self.lock:
            self.protective_stop = True
            self._halt()

    def _close_all(self) -> None:
        for s in [*self._listeners, *self._clients, *self._dash, *self._script_bufs]:
            with contextlib.suppress(KeyError, ValueError):
                self._selector.unregister(s)
            s.close()
        self._listeners.clear()
        self._clients.clear()
        self._dash.clear()
        self._script_bufs.clear()

    # ------------------------------------------------------------------ readings

    @property
    def tcp_position(self) -> np.ndarray:
        return self.robot.arm.tcp_position

    @property
    def tcp_velocity(self) -> np.ndarray:
        return self.robot.arm.tcp_velocity

    # ------------------------------------------------------------------ the loop

    def _loop(self) -> None:
        next_tick = time.monotonic()
        while not self._stop.is_set():
            timeout = max(0.0, next_tick - time.monotonic())
            for key, _ in self._selector.select(timeout):
                self._on_readable(key.fileobj)  # type: ignore[arg-type]
            now = time.monotonic()
            if now >= next_tick:
                with self.lock:
                    self._cycle()
                self._stream()
                next_tick += self.dt
                if now - next_tick > 0.5:  # far behind (a paused process): no burst of catch-up ticks
                    next_tick = now + self.dt

    def _on_readable(self, sock: socket.socket) -> None:
        role = self._listeners.get(sock)
        if role is not None:
            try:
                conn, _ = sock.accept()
            except OSError:
                return
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._selector.register(conn, selectors.EVENT_READ)
            if role == "rtde":
                self._clients[conn] = _Client(conn)
                self.counters["rtde_clients"] += 1
            elif role == "dashboard":
                self._dash[conn] = bytearray()
                self._send(conn, b"Connected: Universal Robots Dashboard Server\n")
            else:
                self._script_bufs[conn] = bytearray()
            return
        try:
            data = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(sock)
            return
        if sock in self._clients:
            self._on_rtde(self._clients[sock], data)
        elif sock in self._dash:
            self._on_dashboard(sock, data)
        elif sock in self._script_bufs:
            buf = self._script_bufs[sock]
            buf += data
            self._maybe_program(sock)

    def _drop(self, sock: socket.socket) -> None:
        if sock in self._script_bufs:
            self._maybe_program(sock, closing=True)
        for table in (self._clients, self._dash, self._script_bufs):
            table.pop(sock, None)
        with contextlib.suppress(KeyError, ValueError):
            self._selector.unregister(sock)
        sock.close()

    def _send(self, sock: socket.socket, data: bytes) -> None:
        try:
            sock.setblocking(True)
            sock.settimeout(1.0)
            sock.sendall(data)
        except OSError:
            self._drop(sock)
        else:
            sock.setblocking(False)

    # ------------------------------------------------------------------ RTDE

    def _on_rtde(self, client: _Client, data: bytes) -> None:
        try:
            messages = client.reader.feed(data)
            for command, payload in messages:
                self._rtde_message(client, command, payload)
        except (RTDEError, struct.error, UnicodeDecodeError):
            self.counters["bad_messages"] += 1
            self._drop(client.sock)

    def _rtde_message(self, client: _Client, command: int, payload: bytes) -> None:
        sock = client.sock
        if command == REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload)
            ok = version == 2
            if ok:
                client.protocol = 2
            self._send(sock, pack_message(command, struct.pack(">B", ok)))
        elif command == GET_URCONTROL_VERSION:
            self._send(sock, pack_message(command, struct.pack(">IIII", *self.version)))
        elif command == SETUP_OUTPUTS:
            if client.protocol != 2:
                raise RTDEError("output setup before protocol version 2 was agreed")
            (frequency,) = struct.unpack_from(">d", payload)
            names = [n for n in payload[8:].decode().split(",") if n]
            types = [field_type(n, output=True) for n in names]
            ok = (
                bool(names)
                and "NOT_FOUND" not in types
                and 0 < frequency <= self.tick_hz
                and not client.started
            )
            if ok:
                client.outputs, client.output_types = names, types
                client.period_ticks = max(1, round(self.tick_hz / frequency))
            self._send(
                sock, pack_message(command, struct.pack(">B", 1 if ok else 0) + ",".join(types).encode())
            )
        elif command == SETUP_INPUTS:
            names = [n for n in payload.decode().split(",") if n]
            types = [field_type(n, output=False) for n in names]
            recipe = 0
            if names and "NOT_FOUND" not in types and not client.started and len(client.inputs) < 255:
                recipe = len(client.inputs) + 1
                client.inputs[recipe] = (names, types)
            self._send(sock, pack_message(command, struct.pack(">B", recipe) + ",".join(types).encode()))
        elif command == START:
            client.started = bool(client.outputs) or bool(client.inputs)
            self._send(sock, pack_message(command, struct.pack(">B", client.started)))
        elif command == PAUSE:
            client.started = False
            self._send(sock, pack_message(command, struct.pack(">B", 1)))
        elif command == DATA_PACKAGE:
            if not payload:
                raise RTDEError("empty data package")
            setup = client.inputs.get(payload[0])
            if setup is None:
                raise RTDEError(f"data package for unknown input recipe {payload[0]}")
            names, types = setup
            values = decode_values(types, payload[1:])
            with self.lock:
                self._write_inputs(names, values)
        elif command == TEXT_MESSAGE:
            pass  # a client's log line
        else:
            raise RTDEError(f"unknown RTDE command {command}")

    def _write_inputs(self, names: list[str], values: list[Any]) -> None:
        for name, value in zip(names, values, strict=True):
            m = _REGISTER.match(name)
            if m is None:
                continue
            i = int(m.group(3))
            if m.group(2) == "int":
                self.inputs_int[i] = int(value)
                if i == 0:
                    self._last_kick_tick = self.tick  # the watchdog watches input_int_register_0
            elif m.group(2) == "double":
                self.inputs_double[i] = float(value)

    def _stream(self) -> None:
        with self.lock:
            snapshot = self._snapshot()
        for client in list(self._clients.values()):
            if client.started and client.outputs and self.tick % client.period_ticks == 0:
                values = [snapshot(n) for n in client.outputs]
                body = struct.pack(">B", 1) + encode_values(client.output_types, values)
                self._send(client.sock, pack_message(DATA_PACKAGE, body))

    def _snapshot(self) -> Any:
        """A function giving each output field's value now."""
        arm = self.robot.arm
        from .rtde import matrix_to_rotvec

        pose = [*arm.tcp_position.tolist(), *matrix_to_rotvec(arm.tcp_rotation).tolist()]
        speed = [*arm.tcp_velocity.tolist(), 0.0, 0.0, 0.0]
        q = [float(x) for x in arm.q]
        qd = [float(x) for x in arm.qd]
        safety_bits = SAFETY_BIT_NORMAL
        if self.protective_stop:
            safety_bits = SAFETY_BIT_PROTECTIVE
        if self.emergency_stop:
            safety_bits = SAFETY_BIT_EMERGENCY
        known = {
            "timestamp": self.tick * self.dt,
            "actual_q": q, "target_q": q, "actual_qd": qd, "target_qd": qd,
            "actual_TCP_pose": pose, "target_TCP_pose": pose,
            "actual_TCP_speed": speed, "target_TCP_speed": speed,
            "robot_mode": ROBOT_MODE_RUNNING,
            "joint_mode": [JOINT_MODE_RUNNING] * 6,
            "safety_mode": SAFETY_MODE_PROTECTIVE_STOP if self.protective_stop else SAFETY_MODE_NORMAL,
            "safety_status": SAFETY_MODE_PROTECTIVE_STOP if self.protective_stop else SAFETY_MODE_NORMAL,
            "runtime_state": RUNTIME_PLAYING if self.running else RUNTIME_STOPPED,
            "robot_status_bits": ROBOT_BIT_POWER_ON | (ROBOT_BIT_PROGRAM_RUNNING if self.running else 0),
            "safety_status_bits": safety_bits,
            "speed_scaling": 1.0, "target_speed_fraction": 1.0,
            "payload": self.cfg.plant.ur.payload_kg,
            "actual_execution_time": 0.0,
        }  # fmt: skip
        out_int, out_double = list(self.outputs_int), list(self.outputs_double)
        in_int, in_double = list(self.inputs_int), list(self.inputs_double)

        def value(name: str) -> Any:
            if name in known:
                return known[name]
            m = _REGISTER.match(name)
            if m is not None:
                i = int(m.group(3))
                if m.group(2) == "int":
                    return (out_int if m.group(1) == "output" else in_int)[i]
                if m.group(2) == "double":
                    return (out_double if m.group(1) == "output" else in_double)[i]
                return False
            code = _FORMATS[field_type(name, output=True)]
            return [0] * int(code[0]) if code[0].isdigit() else 0

        return value

    # ------------------------------------------------------------------ dashboard

    def _on_dashboard(self, sock: socket.socket, data: bytes) -> None:
        buf = self._dash[sock]
        buf += data
        while b"\n" in buf:
            line, _, rest = bytes(buf).partition(b"\n")
            buf[:] = rest
            self._send(sock, self._dashboard_answer(line.decode("utf-8", "replace").strip()).encode() + b"\n")

    def _dashboard_answer(self, cmd: str) -> str:
        model = self.cfg.plant.ur.model.upper().rstrip("E") + ("e" if self.series == "e-Series" else "")
        major, minor, bugfix, build = self.version
        with self.lock:
            running = self.running
        answers = {
            "PolyscopeVersion": f"URSoftware {major}.{minor}.{bugfix}.{build} (npcs simulated controller)",
            "polyscopeVersion": f"URSoftware {major}.{minor}.{bugfix}.{build} (npcs simulated controller)",
            "version": f"{major}.{minor}.{bugfix}.{build}",
            "get serial number": "20000000000",
            "get robot model": model.rstrip("e").upper(),
            "is in remote control": "true",
            "robotmode": "Robotmode: RUNNING",
            "safetymode": "Safetymode: PROTECTIVE_STOP" if self.protective_stop else "Safetymode: NORMAL",
            "safetystatus": "Safetystatus: PROTECTIVE_STOP"
            if self.protective_stop
            else "Safetystatus: NORMAL",
            "programState": f"{'PLAYING' if running else 'STOPPED'} <unnamed>",
            "running": f"Program running: {'true' if running else 'false'}",
            "isProgramSaved": "false <unnamed>",
            "get loaded program": "No program loaded",
            "close popup": "closing popup",
            "close safety popup": "closing safety popup",
            "power on": "Powering on",
            "brake release": "Brake releasing",
        }
        if cmd == "npcs status":  # this simulator's own: its counters and the arm, as JSON
            import json

            with self.lock:
                status = {
                    "counters": dict(self.counters),
                    "running": self.running,
                    "tick": self.tick,
                    "tcp_position": self.robot.arm.tcp_position.tolist(),
                    "tcp_velocity": self.robot.arm.tcp_velocity.tolist(),
                }
            return json.dumps(status)
        if cmd == "npcs protective stop":
            self.protective_stop = True
            self._halt()
            return "Protective stop"
        if cmd == "stop":
            with self.lock:
                self._halt()
            return "Stopped"
        if cmd == "unlock protective stop":
            with self.lock:
                self.protective_stop = False
            return "Protective stop releasing"
        return answers.get(cmd, f"could not understand: '{cmd}'")

    # ------------------------------------------------------------------ programs

    def _maybe_program(self, sock: socket.socket, *, closing: bool = False) -> None:
        """A complete program (``def name(): ... end``) on a script port starts running."""
        buf = self._script_bufs.get(sock)
        if buf is None:
            return
        text = buf.decode("utf-8", "replace")
        complete = re.search(r"^end\s*$", text, flags=re.M) is not None and text.lstrip().startswith("def ")
        if not complete and not closing:
            return
        buf.clear()
        if not text.strip():
            return
        with self.lock:
            self.counters["scripts"] += 1
            self.scripts.append(text)
            if text.lstrip().startswith(CONTROL_SCRIPT_HEADER):
                self._start_control_script()
            else:
                self._halt()  # a program we do not run replaces the running one and ends at once

    def _start_control_script(self) -> None:
        self.running = True
        self._executing = False
        self._speeding = False
        self._motion = None
        self._watchdog_ticks = None
        self.outputs_int[0] = STATUS_READY

    def _halt(self) -> None:
        """The program stops: motion threads end and the arm brakes to rest."""
        self.running = False
        self._speeding = False
        self._motion = None
        self._watchdog_ticks = None

    # ------------------------------------------------------------------ one controller cycle

    def _cycle(self) -> None:
        self.tick += 1
        if (
            self.running
            and self._watchdog_ticks is not None
            and self.tick - self._last_kick_tick > self._watchdog_ticks
        ):
            self.counters["watchdog_trips"] += 1
            self._halt()
        if self.running:
            if self._motion is not None:
                self._motion_step()
            else:
                self._script_step()
        self._move_arm()

    def _script_step(self) -> None:
        """One pass of the control script's main loop (up to its ``sync()``)."""
        cmd = self.inputs_int[0]
        if cmd in REALTIME_COMMANDS:
            self._process(cmd)
            self.outputs_int[0] = STATUS_READY
        elif cmd == 0:
            self._executing = False
            self.outputs_int[0] = STATUS_READY
        elif not self._executing:
            self._executing = True
            self._process(cmd)

    def _process(self, cmd: int) -> None:
        reg = self.inputs_double
        if cmd == CMD_SPEEDL:
            self.counters["speedl"] += 1
            self._speed_target = np.array(reg[0:3], dtype=float)
            self._speed_acc = float(reg[6])
            self._speeding = True
        elif cmd == CMD_SPEED_STOP:
            self.counters["speed_stop"] += 1
            self._speeding = False
            self._motion = _Motion("stop", max(float(reg[0]), 1e-3))
            return  # done when at rest
        elif cmd == CMD_MOVEL:
            self.counters["movel"] += 1
            self._speeding = False
            self._motion = _Motion(
                "movel", max(float(reg[7]), 1e-3), np.array(reg[0:3], dtype=float), max(float(reg[6]), 1e-4)
            )
            return
        elif cmd == CMD_SET_WATCHDOG:
            self.counters["watchdog_set"] += 1
            hz = float(reg[0])
            self._watchdog_ticks = self.tick_hz / hz if hz > 0 else None
            self._last_kick_tick = self.tick
        elif cmd == CMD_STOP_SCRIPT:
            self._halt()
            return
        elif cmd not in REALTIME_COMMANDS:
            self.counters["unsupported"] += 1
        if cmd not in REALTIME_COMMANDS:
            self.outputs_int[0] = STATUS_DONE

    def _motion_step(self) -> None:
        """A blocking motion advances one tick; at its end the command is done."""
        m = self._motion
        assert m is not None
        # as on the robot, a motion is done when its trajectory (the commanded velocity) ends,
        # while the arm's servo may still settle
        commanded = float(np.linalg.norm(self.robot.arm.v_cmd))
        if m.kind == "stop":
            if commanded < 1e-9:
                self._motion = None
                self.outputs_int[0] = STATUS_DONE
            return
        assert m.target is not None
        dist = float(np.linalg.norm(m.target - self.robot.arm.tcp_position))
        if dist < 1e-4 and commanded < 1e-3:
            self._motion = None
            self.outputs_int[0] = STATUS_DONE

    def _move_arm(self) -> None:
        """The arm's tick: the speedl thread, a blocking motion, or at rest (braking to it)."""
        robot = self.robot
        m = self._motion
        target, acc = np.zeros(3), float(self.cfg.plant.ur.brake_decel_mps2)
        if self.running and self._speeding:
            target, acc = self._speed_target, self._speed_acc
        elif self.running and m is not None and m.kind == "movel" and m.target is not None:
            gap = m.target - robot.arm.tcp_position
            dist = float(np.linalg.norm(gap))
            if dist > 1e-9:
                target = gap * (min(m.speed, math.sqrt(m.acceleration * dist), dist / self.dt) / dist)
            acc = m.acceleration
        elif m is not None and m.kind == "stop":
            acc = m.acceleration
        robot._advance(target, max(acc, 1e-6))


# --------------------------------------------------------------------------- in a process


class ControllerProcess:
    """The simulated controller in a process of its own (ur_rtde's Python bindings hold the
    interpreter while they wait, so the controller cannot share a process with them).

    Parameters
    ----------
    cfg : Config
    host : str
        Loopback address to serve on.
    """

    def __init__(self, cfg: Config, host: str = "127.0.0.1") -> None:
        self.cfg = cfg
        self.host = host
        self.proc: Any = None
        self._dir: Any = None

    def start(self, timeout: float = 30.0) -> ControllerProcess:
        import subprocess
        import tempfile
        from pathlib import Path

        from ..config import config_to_toml

        self._dir = tempfile.TemporaryDirectory(prefix="npcs-urctl-")
        path = Path(self._dir.name) / "config.toml"
        path.write_text(config_to_toml(self.cfg), encoding="utf-8")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "npcs.plants.ur_controller", str(path), "--host", self.host],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert self.proc.stderr is not None
        deadline = time.monotonic() + timeout
        said = ""
        while time.monotonic() < deadline:
            line = self.proc.stderr.readline()
            if not line:
                break
            said = line.strip() or said
            if "serving" in line:
                return self
        self.stop()
        raise OSError(f"the simulated UR controller did not start: {said or 'no output'}")

    def dashboard(self, command: str, timeout: float = 5.0) -> str:
        """One dashboard command's answer."""
        with socket.create_connection((self.host, DASHBOARD_PORT), timeout=timeout) as s:
            f = s.makefile("rwb")
            f.readline()  # the greeting
            f.write(command.encode() + b"\n")
            f.flush()
            return f.readline().decode().strip()

    def status(self) -> dict[str, Any]:
        """The controller's counters and the arm's TCP (``npcs status`` on the dashboard)."""
        import json

        data: dict[str, Any] = json.loads(self.dashboard("npcs status"))
        return data

    def stop(self) -> None:
        """End the process (SIGINT, then SIGKILL) and remove its config."""
        import signal

        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=5.0)
            except Exception:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        if self.proc is not None and self.proc.stderr is not None:
            self.proc.stderr.close()
        self.proc = None
        if self._dir is not None:
            self._dir.cleanup()
            self._dir = None

    def __enter__(self) -> ControllerProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# --------------------------------------------------------------------------- tool


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m npcs.plants.ur_controller``: serve a simulated controller until Ctrl-C."""
    p = argparse.ArgumentParser(
        prog="python -m npcs.plants.ur_controller",
        description="A simulated UR controller on loopback that ur_rtde connects to (RTDE, dashboard, script ports).",
    )
    p.add_argument("config", nargs="?", help="TOML config file (the arm's model and start point)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--host", default="127.0.0.1", help="loopback address to listen on (default 127.0.0.1)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    args = p.parse_args(argv)
    try:
        cfg = load_config(args.config, ["plant.kind=ur5_rtde", *args.overrides])
        ctl = SimulatedController(cfg, args.host).start()
    except (ConfigError, OSError) as err:
        print(f"ur_controller: error: {err}", file=sys.stderr)
        return 2
    print(
        f"ur_controller: serving a simulated {cfg.plant.ur.model} ({ctl.series}, {ctl.tick_hz:g} Hz) on {args.host}: "
        f"RTDE {RTDE_PORT}, dashboard {DASHBOARD_PORT}, scripts {SCRIPT_PORTS[0]}/{SCRIPT_PORTS[1]}",
        file=sys.stderr,
        flush=True,
    )
    try:
        if args.duration is not None:
            time.sleep(args.duration)
        else:
            while True:
                time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        ctl.stop()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
