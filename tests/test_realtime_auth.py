"""Keys, sessions, the replay window and the tick clock: the pure parts of the real-time runner."""

from __future__ import annotations

import os
import stat
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from npcs.network.auth import (
    MIN_KEY_BYTES,
    AuthError,
    ControllerGuard,
    Handshake,
    PlantGuard,
    ReplayWindow,
    connect,
    generate_key,
    load_key,
    new_session_id,
    parse_key,
    read_key_file,
    write_key_file,
)
from npcs.network.wire import ControlPacket, StatePacket, WireError, encode
from npcs.realtime.clock import TickClock

KEY = bytes(range(32))


# ---------------------------------------------------------------------- replay window


@settings(max_examples=400, deadline=None, database=None, derandomize=True)
@given(size=st.integers(1, 80), seqs=st.lists(st.integers(0, 300), max_size=300))
def test_replay_window_matches_a_reference_model(size, seqs):
    """Accept each number once while it is inside the window; refuse the rest with the right reason."""
    w = ReplayWindow(size)
    seen: set[int] = set()
    highest = 0
    for s in seqs:
        got = w.accept(s)
        if s <= 0 or s <= highest - size:
            assert got == "too_old"
        elif s in seen:
            assert got == "replay"
        else:
            assert got is None
            seen.add(s)
            highest = max(highest, s)
        assert w.highest == highest


def test_replay_window_accepts_reordering_inside_the_window():
    w = ReplayWindow(8)
    assert [w.accept(s) for s in (5, 3, 4, 1, 2)] == [None] * 5
    assert w.accept(13) is None
    assert w.accept(5) == "too_old"  # 13 - 8: no longer distinguishable from a replay
    assert w.accept(6) is None
    assert w.accept(6) == "replay"


# ---------------------------------------------------------------------- guards


def _pair(
    session: int = 77, *, cipher: str = "hmac", key: bytes | None = KEY
) -> tuple[PlantGuard, ControllerGuard]:
    plant = PlantGuard(key, session=session, cipher=cipher)
    ctrl = ControllerGuard(key, cipher=cipher)
    connect(plant, ctrl)
    return plant, ctrl


def _control(answer: int = 1) -> ControlPacket:
    return ControlPacket(answer, answer + 2, np.full((1, 4), 0.5))


def _state(tick: int) -> StatePacket:
    return StatePacket(tick, np.full((1, 4), 0.25))


@pytest.mark.parametrize("cipher", ["hmac", "aead"])
def test_guard_round_trip_and_each_refusal_counted(cipher):
    plant, ctrl = _pair(cipher=cipher)
    d1 = ctrl.seal(_control(0))
    d2 = ctrl.seal(_control(1))
    header, pkt = plant.open(d2)
    assert isinstance(pkt, ControlPacket) and pkt.answer_tick == 1
    assert plant.open(d1)[0].seq == header.seq - 1  # reordered, inside the window
    other_epoch = ControllerGuard(KEY, cipher=cipher)
    connect(PlantGuard(KEY, session=77, cipher=cipher), other_epoch)  # same session, another epoch
    cases = {
        "replay": d2,
        "auth": d2[:-1] + bytes([d2[-1] ^ 1]),
        "short": d2[:20],
        "direction": plant.seal(_state(2)),  # own packet reflected
        "session": _pair(78, cipher=cipher)[1].seal(_control()),
        "epoch": other_epoch.seal(_control()),
        "version": _pair(cipher="aead" if cipher == "hmac" else "hmac")[1].seal(_control()),
    }
    before = plant.accepted
    for reason, data in cases.items():
        with pytest.raises(WireError) as err:
            plant.open(data)
        assert err.value.reason in (reason, "length") if reason == "version" else err.value.reason == reason
    assert plant.accepted == before and plant.rejected_total == len(cases)


def test_wrong_key_is_an_auth_failure():
    plant, ctrl = _pair()
    forged = PlantGuard(generate_key(), session=77)
    forged.echo = plant.echo  # header copied from the real link, tag from another key
    with pytest.raises(WireError, match="auth"):
        ctrl.open(forged.seal(_state(9)))


def test_insecure_link_sends_no_tag_and_refuses_tagged_datagrams():
    plant, ctrl = _pair(5, key=None)
    data = ctrl.seal(_control())
    assert len(data) == len(_pair(5)[1].seal(_control())) - 32
    plant.open(data)
    with pytest.raises(WireError, match="length"):
        plant.open(_pair(5)[1].seal(_control(2)))


def test_aead_hides_the_payload_is_16_bytes_shorter_and_keeps_the_rules():
    plant, ctrl = _pair(cipher="aead")
    samples = np.array([[0.123456789, -4.5, 2.25, 1.0 / 3.0]])
    clear = encode(StatePacket(7, samples), session=77, seq=1)
    sealed = plant.seal(StatePacket(7, samples))
    assert len(sealed) == len(clear) + 16 and len(_pair()[0].seal(StatePacket(7, samples))) == len(clear) + 32
    for v in samples.ravel():  # no value is on the wire in clear
        assert np.float64(v).astype(">f8").tobytes() not in sealed
    header, back = ctrl.open(sealed)
    assert np.array_equal(back.samples, samples) and header.version == 3
    with pytest.raises(WireError, match="replay"):
        ctrl.open(sealed)
    tampered = bytearray(sealed)
    tampered[40] ^= 1  # one ciphertext bit
    with pytest.raises(WireError, match="auth"):
        ctrl.open(bytes(tampered))
    tampered = bytearray(plant.seal(StatePacket(8, samples)))
    tampered[5] ^= 1  # one header bit: the header is authenticated too
    with pytest.raises(WireError, match="auth"):
        ctrl.open(bytes(tampered))


def test_restarted_controller_closes_the_loop_in_one_handshake():
    """Issue 13.1: a new controller counts from 1 again. Under its fresh epoch the plant takes
    its packets at once; the old controller's packets are refused from then on."""
    plant, old = _pair()
    for k in range(2, 1500):  # a long run: the old controller's numbers are far above 1
        plant.open(old.seal(_control(k)))
        plant.seal(_state(k))
    late = old.seal(_control(1499))
    new = ControllerGuard(KEY)
    with pytest.raises(Handshake) as hs:
        new.open(plant.seal(_state(1500)))
    plant.open(new.hello(hs.value.session, hs.value.tick))  # the plant now echoes the new epoch
    new.open(plant.seal(_state(1501)))
    assert new.adopted and new.session == 77
    first = new.seal(_control(1501))
    assert plant.open(first)[0].seq == 2  # after its hello: a number the old controller used long ago
    with pytest.raises(WireError, match="epoch"):
        plant.open(late)


def test_recorded_traffic_never_opens_a_session():
    """Issue 13.2: state packets and hellos recorded in an earlier session, replayed to a
    controller that is free to take up a session, only ever get a hello; the real plant
    completes the handshake, and a replay a second later cannot take its place."""
    old_plant, old_ctrl = _pair(1111)
    recorded = [old_plant.seal(_state(k)) for k in range(2, 40)]
    recorded_hello = old_ctrl.hello(1111, 39)
    ctrl = ControllerGuard(KEY, idle_s=1.0)
    for i, data in enumerate(recorded):
        with pytest.raises(Handshake):
            ctrl.open(data, t=0.001 * i)
    assert ctrl.session is None and ctrl.accepted == 0
    plant = PlantGuard(KEY, session=2222)
    with pytest.raises(Handshake) as hs:
        ctrl.open(plant.seal(_state(0)), t=0.1)
    hello = ctrl.hello(hs.value.session, hs.value.tick, t=0.1)
    plant.open(hello)
    with pytest.raises(WireError, match="session"):
        plant.open(recorded_hello)  # another session's hello
    ctrl.open(plant.seal(_state(1)), t=0.11)
    assert ctrl.session == 2222 and ctrl.adopted
    for i, data in enumerate(recorded):  # a replay each second: never idle, never displaced
        ctrl.open(plant.seal(_state(2 + i)), t=0.2 + i)
        with pytest.raises(WireError, match="session"):
            ctrl.open(data, t=0.7 + i)
    assert ctrl.session == 2222 and ctrl.sessions_adopted == 1


def test_a_replayed_hello_cannot_move_the_plant_back():
    plant, first = _pair()
    old_hello = first.hello(77, 1)
    second = ControllerGuard(KEY)
    for k in range(2, 10):
        plant.seal(_state(k))
    with pytest.raises(Handshake) as hs:
        second.open(plant.seal(_state(10)))
    plant.open(second.hello(hs.value.session, hs.value.tick))
    echo = plant.echo
    with pytest.raises(WireError, match="too_old"):
        plant.open(old_hello)
    assert plant.echo == echo
    with pytest.raises(WireError, match="future"):  # answers a state not sent yet
        plant.open(ControllerGuard(KEY).hello(77, 10**6))


def test_a_refused_packet_does_not_move_the_window():
    """Issue 13.4: a packet refused by the node's own check (wrong axes) with sequence number
    2^64-2 used to move the window, refusing every later honest packet as too_old."""
    plant, ctrl = _pair()
    huge = ControllerGuard(KEY)
    huge.session, huge.epoch, huge.next_seq = ctrl.session, ctrl.epoch, 2**64 - 2
    bad = huge.seal(ControlPacket(1, 1, np.zeros((2, 4))))  # two axes at a one-axis plant
    with pytest.raises(WireError, match="axes"):
        plant.open(bad, check=lambda h, p: "axes" if p.values.shape[0] != 1 else None)
    assert plant.window.highest < 2**63
    plant.open(ctrl.seal(_control(1)))  # the loop goes on


def test_sequence_numbers_cannot_jump_further_than_a_sender_counts():
    """A keyed peer's single valid packet numbered 2^64-2 would push every honest number out
    of the window; with arrival times, a jump beyond window + rate * elapsed is refused."""
    plant = PlantGuard(KEY, session=77, window=64, max_rate_hz=250.0)
    ctrl = ControllerGuard(KEY, window=64)
    connect(plant, ctrl)
    plant.open(ctrl.seal(_control(1)), t=10.0)
    ctrl.next_seq = 2**64 - 2
    with pytest.raises(WireError, match="too_new"):
        plant.open(ctrl.seal(_control(1)), t=10.01)
    ctrl.next_seq = plant.window.highest + 64 + 240  # a second later, this far ahead is possible
    plant.open(ctrl.seal(_control(1)), t=11.0)


def test_session_ids_are_random_and_nonzero():
    ids = {new_session_id() for _ in range(1000)}
    assert len(ids) == 1000 and 0 not in ids and max(ids) < 2**64


# ---------------------------------------------------------------------- keys


def test_key_file_round_trip_mode_0600_and_no_overwrite(tmp_path):
    key = generate_key()
    p = write_key_file(tmp_path / "k", key)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    assert read_key_file(p) == (key, None)
    with pytest.raises(AuthError, match="exists"):
        write_key_file(p, generate_key())
    write_key_file(p, k2 := generate_key(), force=True)
    assert read_key_file(p)[0] == k2


@pytest.mark.parametrize(
    ("mode", "words"),
    [
        (0o644, "readable by everyone"),
        (0o640, "readable by its group"),
        (0o620, "writable by its group"),
        (0o602, "writable by everyone"),
        (0o666, "readable by everyone and writable by everyone"),
    ],
)
def test_an_exposed_key_file_is_refused_naming_what_others_may_do(tmp_path, mode, words):
    """Issue 13.14: it used to warn only, and called 0620 "readable by others"."""
    p = write_key_file(tmp_path / "k", key := generate_key())
    os.chmod(p, mode)
    with pytest.raises(AuthError) as err:
        read_key_file(p)
    msg = str(err.value)
    assert f"mode {mode:04o} makes the key {words};" in msg and "--allow-insecure-key-file" in msg
    assert "\n" not in msg
    assert read_key_file(p, allow_insecure=True) == (key, words)


def test_a_directory_is_not_a_key_file(tmp_path):
    with pytest.raises(AuthError, match="is a directory, not a key file"):
        read_key_file(tmp_path)
    with pytest.raises(AuthError, match="not found"):
        read_key_file(tmp_path / "missing")


@pytest.mark.parametrize(
    ("text", "msg"),
    [("", "empty"), ("zz" * 16, "hex"), ("ab" * (MIN_KEY_BYTES - 1), "too short")],
)
def test_bad_keys_are_refused_with_one_line(text, msg):
    with pytest.raises(AuthError, match=msg) as err:
        parse_key(text, where="test")
    assert "\n" not in str(err.value)


def test_load_key_prefers_the_file_then_the_environment(tmp_path):
    key = generate_key()
    p = write_key_file(tmp_path / "k", key)
    other = generate_key()
    assert load_key(p, environ={"NPCS_KEY": other.hex()}) == (key, str(p))
    assert load_key(None, environ={"NPCS_KEY": other.hex()}) == (other, "$NPCS_KEY")
    assert load_key(None, environ={}) == (None, "")


# ---------------------------------------------------------------------- the tick clock


class FakeClock:
    """A clock that advances by a fixed step per read, plus any jumps an idle call adds."""

    def __init__(self, step: float) -> None:
        self.t = 0.0
        self.step = step

    def __call__(self) -> float:
        self.t += self.step
        return self.t


def test_tick_clock_has_absolute_deadlines_and_no_drift():
    fake = FakeClock(1e-6)
    clock = TickClock(0.01, 0.008, spin_s=0.0003, clock=fake)
    late = []
    for k in range(200):

        def idle(timeout: float) -> None:
            fake.t += timeout * 0.9  # a sleep that returns early: the loop must go on waiting

        late.append(clock.wait(k, idle))
        if k == 50:
            fake.t += 0.020  # a stall of 2.5 ticks: 51 and 52 start late, then back on schedule
    late_a = np.array(late)
    assert (late_a >= 0).all()
    assert late_a[51] > 0.008 and late_a[54] < 1e-5
    assert late_a[100:].max() < 1e-5  # no drift: deadlines do not move after a late tick
    assert clock.deadline(199) == pytest.approx(0.01 + 199 * 0.008)


# ---------------------------------------------------------------------- the command line


def _npcs(*args: str, env: dict[str, str] | None = None, timeout: float = 60) -> subprocess.CompletedProcess:
    e = {k: v for k, v in os.environ.items() if k != "NPCS_KEY"}
    e.update(env or {})
    return subprocess.run(
        [sys.executable, "-m", "npcs.realtime", *args],
        capture_output=True,
        text=True,
        env=e,
        timeout=timeout,
    )


def test_keygen_writes_a_private_key_file_and_prints_otherwise(tmp_path, capsys):
    from npcs.cli import main

    assert main(["keygen", str(tmp_path / "key")]) == 0
    assert stat.S_IMODE((tmp_path / "key").stat().st_mode) == 0o600
    assert len(read_key_file(tmp_path / "key")[0]) == 32
    capsys.readouterr()
    assert main(["keygen", str(tmp_path / "key")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "exists" in err
    assert main(["keygen"]) == 0
    assert len(bytes.fromhex(capsys.readouterr().out.strip())) == 32


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["plant", "--listen", "127.0.0.1:0", "--controller", "127.0.0.1:9"], "no key"),
        (["controller", "--listen", "127.0.0.1:0"], "no key"),
        (["controller", "--listen", "nohostport", "--insecure"], "expected HOST:PORT"),
        (["plant", "--listen", "127.0.0.1:0", "--controller", "127.0.0.1:x", "--insecure"], "port"),
        (
            ["plant", "--listen", "127.0.0.1:0", "--controller", "127.0.0.1:9", "--key-file", "/nonexistent"],
            "not found",
        ),
        (["realtime", "--duration", "1"], "eval_start_s"),
        (["controller", "--listen", "127.0.0.1:0", "--insecure", "--session", "xyz"], "hex"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, needle, capsys, monkeypatch):
    from npcs.cli import main

    monkeypatch.delenv("NPCS_KEY", raising=False)
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err


def test_bad_input_from_the_real_command_line():
    r = _npcs("plant", "--listen", "127.0.0.1:0", "--controller", "127.0.0.1:9")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no key" in r.stderr
    assert "Traceback" not in r.stderr


def test_key_file_modes_and_insecure_from_the_command_line(tmp_path, capsys, monkeypatch):
    """Refused unless allowed (then a warning names the exposure); a directory is named as
    such; $NPCS_KEY under --insecure is reported as ignored, not silently dropped."""
    from npcs.cli import main

    monkeypatch.delenv("NPCS_KEY", raising=False)
    p = write_key_file(tmp_path / "k", generate_key())
    os.chmod(p, 0o620)
    base = ["controller", "--listen", "nohostport"]  # fails after the key: shows it passed
    assert main([*base, "--key-file", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "writable by its group" in err and "--allow-insecure-key-file" in err
    assert main([*base, "--key-file", str(p), "--allow-insecure-key-file"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert "warning" in err[0] and "writable by its group" in err[0] and "expected HOST:PORT" in err[1]
    assert main([*base, "--key-file", str(tmp_path)]) == 2
    assert "is a directory, not a key file" in capsys.readouterr().err
    monkeypatch.setenv("NPCS_KEY", generate_key().hex())
    assert main([*base, "--insecure"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert "$NPCS_KEY is set but ignored under --insecure" in err[0] and "expected HOST:PORT" in err[1]
    assert main([*base, "--insecure", "--cipher", "aead"]) == 2
    assert "cannot run --insecure" in capsys.readouterr().err


def test_a_controller_given_the_session_answers_its_start_at_once():
    """``npcs realtime`` and the testbed give the controller the run's fresh session: the
    plant's first state packets (echoing no epoch yet) are answered without a hello, and the
    first control packet greets the plant. No extra round trip at the start of a run."""
    plant = PlantGuard(KEY, session=9)
    ctrl = ControllerGuard(KEY, session=9)
    ctrl.open(plant.seal(_state(0)))
    assert ctrl.adopted and ctrl.session == 9
    first = ctrl.seal(_control(0))
    ctrl.open(plant.seal(_state(1)))  # still echoing nothing: answered too
    plant.open(first)  # the greeting: the plant now echoes the controller's epoch
    assert plant.echo == ctrl.epoch
    ctrl.open(plant.seal(_state(2)))
    with pytest.raises(WireError, match="epoch"):  # a late echo-0 packet, once confirmed
        ctrl.open(PlantGuard(KEY, session=9).seal(_state(3)))


def test_replayed_start_packets_cannot_hold_a_restarted_controller():
    """A controller restarted with the same --session, fed the session's recorded first
    packets (echoing no epoch), must still take the real plant, which echoes the old epoch."""
    plant = PlantGuard(KEY, session=9)
    early = [plant.seal(_state(k)) for k in range(3)]
    old = ControllerGuard(KEY, session=9)
    for d in early:
        old.open(d)
    plant.open(old.seal(_control(2)))
    for k in range(3, 50):
        old.open(plant.seal(_state(k)), t=0.008 * k)
    new = ControllerGuard(KEY, session=9)
    new.open(early[0], t=1.0)  # the replay is taken as the session's start
    with pytest.raises(Handshake) as hs:
        new.open(plant.seal(_state(50)), t=1.01)  # the real plant, greeted before: a hello
    plant.open(new.hello(hs.value.session, hs.value.tick, t=1.01))
    new.open(plant.seal(_state(51)), t=1.02)
    assert new.adopted and plant.echo == new.epoch
    with pytest.raises(WireError, match="epoch"):
        new.open(early[1], t=1.03)  # no second start from a replay
    plant.open(new.seal(_control(51)))
