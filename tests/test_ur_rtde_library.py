"""The RTDE adapter against the real ur_rtde library and a simulated UR controller.

ur_rtde's ``RTDEReceiveInterface`` and ``RTDEControlInterface`` connect, unmodified, to
:mod:`npcs.plants.ur_controller` on 127.0.0.1 (RTDE 30004, dashboard 29999, script ports
30002/30003), which runs the control script's commands on the MuJoCo arm.
"""

from __future__ import annotations

import ast
import contextlib
import inspect
import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco", reason="the UR arm needs MuJoCo (the [robot] extra)")

from npcs.config import load_config
from npcs.plants import rtde as adapter_module
from npcs.plants.ur_controller import (
    MessageReader,
    RTDEError,
    decode_values,
    encode_values,
    field_type,
    pack_message,
)

rtde_control = pytest.importorskip("rtde_control", reason="ur_rtde is not installed (pip install 'npcs[ur]')")
rtde_receive = pytest.importorskip("rtde_receive", reason="ur_rtde is not installed (pip install 'npcs[ur]')")

from npcs.plants.ur_controller import ControllerProcess

HOST = "127.0.0.1"
"""The address of the end-to-end run, as a user would give it."""


def _own_loopback() -> str:
    """A loopback address of this test run's own (the controller's ports are fixed, so two
    test runs on one machine would collide on one address)."""
    import random

    r = random.Random()
    return f"127.{r.randint(64, 127)}.{r.randint(0, 255)}.{r.randint(1, 254)}"


@contextlib.contextmanager
def _machine_lock(host: str) -> Iterator[None]:
    """One controller on ``host`` at a time across this machine's test runs."""
    import fcntl

    # opened read-only (all flock needs), so a lock file another user created serves as well
    # (without O_CREAT first: /tmp's protected_regular refuses O_CREAT on another's file)
    path = f"/tmp/npcs-ur-controller-{host}.lock"
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        fd = os.open(path, os.O_RDONLY | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


# ---------------------------------------------------------------------- the adapter's calls


def _signatures(cls: Any, name: str) -> list[list[tuple[str, bool]]]:
    """Each overload of a pybind11 method as [(parameter, has_default), ...] after self."""
    doc = getattr(cls, name).__doc__ or ""
    out = []
    for m in re.finditer(rf"^(?:\d+\. )?{name}\((.*?)\) -> ", doc, flags=re.M):
        params = []
        for part in re.split(r", (?![^\[]*\])", m.group(1)):
            pname = part.split(":")[0].strip()
            if pname not in ("self", "*args", "**kwargs"):
                params.append((pname, "=" in part))
        out.append(params)
    return out


def _adapter_calls() -> list[tuple[str, str, int]]:
    """(interface, method, positional args) of every ur_rtde call in the adapter's source."""
    tree = ast.parse(inspect.getsource(adapter_module))
    calls = []
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and isinstance(node.func.value, ast.Attribute)
            and isinstance(node.func.value.value, ast.Name)
            and node.func.value.value.id == "self"
            and node.func.value.attr in ("control", "receive")
        ):
            calls.append((node.func.value.attr, node.func.attr, len(node.args)))
    return calls


def test_every_adapter_call_exists_in_the_installed_ur_rtde() -> None:
    calls = _adapter_calls()
    assert {m for _, m, _ in calls} >= {
        "speedL",
        "speedStop",
        "setWatchdog",
        "kickWatchdog",
        "getActualTCPPose",
    }
    classes = {"control": rtde_control.RTDEControlInterface, "receive": rtde_receive.RTDEReceiveInterface}
    for iface, method, nargs in calls:
        cls = classes[iface]
        assert hasattr(cls, method), f"{iface}.{method} is not in ur_rtde {cls}"
        fits = [
            sig
            for sig in _signatures(cls, method)
            if len(sig) >= nargs and all(has_default for _, has_default in sig[nargs:])
        ]
        assert fits, (
            f"{iface}.{method} with {nargs} positional arguments fits none of {_signatures(cls, method)}"
        )
    # the constructors as connect_rtde calls them: (hostname, frequency)
    for cls in classes.values():
        params = _signatures(cls, "__init__")[0]
        assert [p for p, _ in params[:2]] == ["hostname", "frequency"]
        assert all(d for _, d in params[2:])


# ---------------------------------------------------------------------- the protocol, pure


def test_rtde_messages_round_trip() -> None:
    types = ["DOUBLE", "VECTOR6D", "INT32", "UINT32", "UINT64", "VECTOR6INT32", "BOOL", "UINT8", "VECTOR3D"]
    values = [
        1.5,
        [1, 2, 3, 4, 5, 6.5],
        -7,
        2**32 - 1,
        2**64 - 1,
        [-1, 2, -3, 4, -5, 6],
        True,
        255,
        [0.1, 0.2, 0.3],
    ]
    data = encode_values(types, values)
    assert decode_values(types, data) == values
    reader = MessageReader()
    stream = pack_message(ord("U"), b"\x01" + data) + pack_message(ord("S"))
    got = []
    for i in range(0, len(stream), 7):  # arbitrary TCP segmentation
        got += reader.feed(stream[i : i + 7])
    assert got == [(ord("U"), b"\x01" + data), (ord("S"), b"")]
    with pytest.raises(RTDEError):
        decode_values(types, data[:-1])
    with pytest.raises(RTDEError):
        MessageReader().feed(b"\x00\x01U")


def test_field_types_follow_the_rtde_guide() -> None:
    assert field_type("actual_TCP_pose", output=True) == "VECTOR6D"
    assert field_type("runtime_state", output=True) == "UINT32"
    assert field_type("output_int_register_47", output=True) == "INT32"
    assert field_type("output_int_register_48", output=True) == "NOT_FOUND"
    assert field_type("input_double_register_3", output=False) == "DOUBLE"
    assert field_type("output_double_register_3", output=False) == "NOT_FOUND"
    assert field_type("input_bit_register_64", output=False) == "BOOL"
    assert field_type("no_such_field", output=True) == "NOT_FOUND"


# ---------------------------------------------------------------------- the library against it


@pytest.fixture
def host(request: pytest.FixtureRequest) -> str:
    return HOST if request.node.name.startswith("test_npcs_realtime") else _own_loopback()


@pytest.fixture
def controller(host: str) -> Iterator[ControllerProcess]:
    cfg = load_config(None, ["plant.kind=ur5_rtde", f"plant.ur.host={host}"])
    with _machine_lock(host):
        try:
            ctl = ControllerProcess(cfg, host).start()
        except OSError as err:
            pytest.fail(f"the simulated controller cannot serve on {host}: {err}")
        yield ctl
        ctl.stop()


def _interfaces(host: str) -> tuple[Any, Any]:
    return rtde_control.RTDEControlInterface(host, 125.0), rtde_receive.RTDEReceiveInterface(host, 125.0)


def test_speedl_moves_the_arm_at_the_commanded_speed(controller: ControllerProcess, host: str) -> None:
    control, receive = _interfaces(host)
    try:
        assert control.isConnected() and receive.isConnected() and control.isProgramRunning()
        p0 = np.array(receive.getActualTCPPose()[:3])
        v, acc = 0.05, 1.0
        tick0 = controller.status()["tick"]
        t_end = time.monotonic() + 0.6
        while time.monotonic() < t_end:
            assert control.speedL([0.0, v, 0.0, 0.0, 0.0, 0.0], acc, 0.0)
            time.sleep(0.008)
        st = controller.status()
        ticks = st["tick"] - tick0
        # the script's speedl thread: ramp at acc to v, then hold v (within the servo's error)
        assert abs(st["tcp_velocity"][1] - v) < 0.05 * v
        moved = st["tcp_position"][1] - p0[1]
        expected = v * ticks * 0.008 - v * v / (2 * acc)
        assert moved == pytest.approx(expected, rel=0.08, abs=0.002)
        assert abs(st["tcp_position"][0] - p0[0]) < 1e-3 and abs(st["tcp_position"][2] - p0[2]) < 1e-3
        assert control.speedStop(2.0)
        assert float(np.linalg.norm(receive.getActualTCPSpeed()[:3])) < 1e-3
        assert st["counters"]["speedl"] > 0 and controller.status()["counters"]["speed_stop"] == 1
        control.stopScript()
        time.sleep(0.05)
        assert not control.isProgramRunning()
    finally:
        control.disconnect()
        receive.disconnect()


def test_a_missed_watchdog_kick_stops_the_program(controller: ControllerProcess, host: str) -> None:
    control, receive = _interfaces(host)
    try:
        assert control.setWatchdog(25.0)
        for _ in range(50):
            assert control.speedL([0.02, 0.0, 0.0, 0.0, 0.0, 0.0], 1.0, 0.0)
            control.kickWatchdog()
            time.sleep(0.008)
        assert control.isProgramRunning() and controller.status()["counters"]["watchdog_trips"] == 0
        time.sleep(0.25)  # no kicks for 250 ms: beyond 1/25 Hz
        st = controller.status()
        assert st["counters"]["watchdog_trips"] == 1 and not st["running"]
        assert not control.isProgramRunning()
        assert float(np.linalg.norm(st["tcp_velocity"])) < 1e-3  # braked to rest
    finally:
        control.disconnect()
        receive.disconnect()


def test_the_adapter_runs_on_ur_rtde(controller: ControllerProcess, host: str) -> None:
    cfg = load_config(None, ["plant.kind=ur5_rtde", f"plant.ur.host={host}"])
    plant, _, reference = adapter_module.make_rtde_plants(cfg, 200)
    assert isinstance(plant, adapter_module.RTDEPlant)
    try:
        plant.connect()
        u = np.array([0.3, 0.0, -0.2])
        for k in range(60):
            y = plant.measure(k)
            plant.step(k, u if k < 30 else -u)
            time.sleep(0.008)
        st = controller.status()
        assert st["counters"]["watchdog_set"] == 1 and st["counters"]["watchdog_trips"] == 0
        assert plant.counters()["command_failures"] == 0 and plant.refused_ticks == 0
        # accelerated one way, then back: it moved along u and came back towards rest
        moved = y[:, 0] - reference.at([0.0])[:, 0, 0]
        assert moved[0] > 0.005 and moved[2] < -0.003 and abs(moved[1]) < 1e-3
    finally:
        plant.close()
    st = controller.status()
    assert not st["running"] and float(np.linalg.norm(st["tcp_velocity"])) < 1e-3


def test_npcs_realtime_against_the_simulated_controller(controller: ControllerProcess) -> None:
    p = subprocess.run(
        [
            sys.executable, "-m", "npcs.cli", "realtime", "--set", "plant.kind=ur5_rtde",
            "--set", f"plant.ur.host={HOST}", "--duration", "6", "--set", "sim.eval_start_s=2",
            # 100 ms: a shared test machine may stall the plant's process longer than 40 ms
            "--set", "plant.ur.watchdog_hz=10",
            "--quiet", "--json",
        ],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert p.returncode == 0, (p.stderr[-2000:], controller.status())
    m = json.loads(p.stdout)
    st = controller.status()
    assert m["first_control_s"] is not None and m["first_control_s"] < 1.0  # the loop closed
    assert m["command_failures"] == 0 and m["state_packets_sent"] == 750
    assert st["counters"]["scripts"] == 1 and st["counters"]["watchdog_set"] == 1
    assert st["counters"]["speedl"] > 100 and st["counters"]["watchdog_trips"] == 0
    # the arm followed the 0.1 m circle: its RMS distance to the path is a fraction of the radius
    assert m["reference_rms_error_m"] < 0.05
    assert not st["running"]  # the plant stopped the script at the end


def test_the_robot_tool_moves_the_arm_to_the_start_over_ur_rtde(
    controller: ControllerProcess, host: str, capsys: pytest.CaptureFixture[str]
) -> None:
    # the tool's start point is 2 cm above where the controller's arm stands
    args = ["--host", host, "--set", "plant.ur.start_offset_m=[0, 0, 0.02]"]
    before = np.array(controller.status()["tcp_position"])
    assert adapter_module.main([*args, "--move-to-start", "--yes", "--speed", "0.1"]) == 0
    out = capsys.readouterr().out
    assert "distance 0.0200 m" in out and "at the start point" in out
    st = controller.status()
    np.testing.assert_allclose(np.array(st["tcp_position"]) - before, [0.0, 0.0, 0.02], atol=5e-4)
    assert st["counters"]["movel"] == 1 and not st["running"]
