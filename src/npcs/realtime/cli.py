"""Sub-commands ``npcs plant``, ``npcs controller``, ``npcs realtime`` and ``npcs keygen``.

Registered with the main parser by :func:`register` (see ``npcs.cli._extra_commands``).
Every problem with the input (config, addresses, key) ends as one line on stderr and exit
status 2, through :class:`~npcs.cli.UsageError` or :class:`~npcs.config.ConfigError`.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import sys
from pathlib import Path
from typing import Any

from ..clikit import add_config_args, ensure_out_dir
from ..errors import UsageError

__all__ = ["register"]

NO_KEY = (
    "no key: pass --key-file FILE or set $NPCS_KEY (make one with `npcs keygen FILE`), or run with --insecure"
)


def register(sub: Any) -> None:
    """Add the real-time sub-commands to the ``npcs`` parser's sub-parsers."""
    p = sub.add_parser("plant", help="run the plant node: the simulated arm on the wall clock, over UDP")
    p.add_argument(
        "--listen", required=True, metavar="HOST:PORT", help="address to receive control packets on"
    )
    p.add_argument("--controller", required=True, metavar="HOST:PORT", help="where to send state packets")
    add_config_args(p)
    _add_key_args(p)
    p.add_argument("--duration", type=float, metavar="S", help="run this long (sets sim.duration_s)")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--out", type=Path, help="write config, metrics and the per-tick trace here")
    _add_hidden_args(p)
    p.set_defaults(func=cmd_plant)

    p = sub.add_parser("controller", help="run the controller node: answer state packets over UDP")
    p.add_argument("--listen", required=True, metavar="HOST:PORT", help="address to receive state packets on")
    add_config_args(p)
    _add_key_args(p)
    p.add_argument(
        "--session",
        metavar="HEX",
        help="accept only this session id (default: take up the first one proven live by the handshake)",
    )
    p.add_argument("--json", action="store_true", help="print the statistics as JSON on exit")
    p.add_argument("--raw", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--supervised", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_controller)

    p = sub.add_parser(
        "realtime",
        help="run plant and controller as processes over UDP on 127.0.0.1, through the configured channels",
    )
    add_config_args(p)
    _add_key_args(p, realtime=True)
    p.add_argument("--duration", type=float, metavar="S", help="run this long (sets sim.duration_s)")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--out", type=Path, help="write config, metrics and the per-tick trace here")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument(
        "--pcap", type=Path, metavar="FILE", help="capture the run's datagrams into FILE (tcpdump)"
    )
    p.set_defaults(func=cmd_realtime)

    p = sub.add_parser("keygen", help="make a pre-shared key for the real-time nodes")
    p.add_argument("path", nargs="?", type=Path, help="key file to write (mode 0600); stdout if omitted")
    p.add_argument("--force", action="store_true", help="replace an existing key file")
    p.set_defaults(func=cmd_keygen)


def _add_key_args(p: argparse.ArgumentParser, *, realtime: bool = False) -> None:
    extra = "; default: $NPCS_KEY, else a one-run key" if realtime else "; default: $NPCS_KEY"
    p.add_argument("--key-file", type=Path, metavar="FILE", help=f"pre-shared key (hex){extra}")
    p.add_argument(
        "--allow-insecure-key-file",
        action="store_true",
        help="use a key file that others may read or write (refused otherwise)",
    )
    p.add_argument("--insecure", action="store_true", help="no authentication (no tags); ignores $NPCS_KEY")
    p.add_argument(
        "--cipher",
        choices=("hmac", "aead"),
        default="hmac",
        help="hmac: protocol version 2, HMAC-SHA256 tags, clear payloads (default); "
        "aead: version 3, ChaCha20-Poly1305, payloads encrypted (both ends must agree)",
    )


def _cipher_label(key: bytes | None, cipher: str) -> str:
    if key is None:
        return "INSECURE"
    return "ChaCha20-Poly1305" if cipher == "aead" else "HMAC-SHA256"


def _add_hidden_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--session", help=argparse.SUPPRESS)
    p.add_argument("--raw", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--supervised", action="store_true", help=argparse.SUPPRESS)


# ---------------------------------------------------------------------- helpers


def _config(args: argparse.Namespace) -> Any:
    from ..config import load_config

    overrides = list(args.overrides)
    duration = getattr(args, "duration", None)
    if duration is not None:
        overrides.append(f"sim.duration_s={duration!r}")
    return load_config(args.config, overrides)


def _key(args: argparse.Namespace, *, required: bool = True) -> bytes | None:
    from ..network.auth import KEY_ENV, AuthError, load_key, read_key_file

    if args.insecure:
        if args.key_file is not None:
            raise UsageError("--insecure and --key-file exclude each other")
        if args.cipher == "aead":
            raise UsageError("--cipher aead needs a key: it cannot run --insecure")
        if os.environ.get(KEY_ENV) is not None:
            print(
                f"npcs {args.command}: warning: ${KEY_ENV} is set but ignored under --insecure",
                file=sys.stderr,
            )
        return None
    key: bytes | None
    try:
        if args.key_file is not None:
            key, exposure = read_key_file(args.key_file, allow_insecure=args.allow_insecure_key_file)
            if exposure is not None:
                print(
                    f"npcs {args.command}: warning: {args.key_file} is {exposure} "
                    "(--allow-insecure-key-file; chmod 600 it)",
                    file=sys.stderr,
                )
        else:
            key, _ = load_key(None)
    except AuthError as err:
        raise UsageError(str(err)) from None
    if key is None and required:
        raise UsageError(NO_KEY)
    return key


def _priority(cfg: Any, name: str) -> None:
    """Tight timer slack always; SCHED_FIFO when ``realtime.priority`` asks for it (the plant
    at that priority, the controller one below)."""
    from .process import raise_priority, tighten_timer_slack

    tighten_timer_slack()
    p = cfg.realtime.priority
    problem = raise_priority(p if name == "plant" else max(1, p - 1)) if p > 0 else None
    if problem is not None:
        print(f"npcs {name}: warning: {problem}", file=sys.stderr)


def _session(text: str | None) -> int | None:
    if text is None:
        return None
    try:
        s = int(text, 16)
    except ValueError:
        raise UsageError(f"--session {text!r}: expected a hex number") from None
    if not 0 < s < 2**64:
        raise UsageError(f"--session {text!r}: must be 1 .. 2^64-1")
    return s


class _LiveLine:
    """A status line rewritten in place on a terminal; silent elsewhere."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self.shown = False

    def show(self, text: str) -> None:
        if self.enabled:
            width = 159
            sys.stderr.write("\r" + text[:width] + "\x1b[K")
            sys.stderr.flush()
            self.shown = True

    def clear(self) -> None:
        if self.shown:
            sys.stderr.write("\r\x1b[K")
            sys.stderr.flush()
            self.shown = False


def _print_realtime_summary(metrics: dict[str, Any]) -> None:
    from ..clikit import print_summary as _print_summary
    from .clock import BUSY_HOST_STEAL

    _print_summary(metrics)  # a standalone plant counts what it sent and what it got

    def ms(v: Any) -> str:
        return "n/a" if v is None else f"{v * 1e3:.3f}"

    rej = metrics.get("packets_rejected", {})
    lines = [
        f"tick lateness p50/p99/max {ms(metrics.get('tick_lateness_p50_s'))} / "
        f"{ms(metrics.get('tick_lateness_p99_s'))} / {ms(metrics.get('tick_lateness_max_s'))} ms"
        f"   late {metrics.get('late_ticks')}  missed {metrics.get('missed_ticks')}",
        f"compute time p50/p99      {ms(metrics.get('compute_time_p50_s'))} / "
        f"{ms(metrics.get('compute_time_p99_s'))} ms",
        f"one-way delay fwd mean/p99 {ms(metrics.get('forward_delay_mean_s'))} / "
        f"{ms(metrics.get('forward_delay_p99_s'))} ms   fb {ms(metrics.get('feedback_delay_mean_s'))} / "
        f"{ms(metrics.get('feedback_delay_p99_s'))} ms",
    ]
    for end in ("plant", "controller"):
        nz = {k: v for k, v in rej.get(end, {}).items() if v}
        lines.append(f"rejected at {end:<10}   " + (", ".join(f"{k} {v}" for k, v in nz.items()) or "none"))
    episodes = metrics.get("brake_episodes") or []
    first = metrics.get("first_control_s")
    trips = [(a, b) for a, b in episodes if first is not None and a > first]
    waiting = [(a, b) for a, b in episodes if first is None or a <= first]

    def span(e: list[tuple[float, float | None]]) -> str:
        shown = ", ".join(f"{a:.2f}-{'end' if b is None else f'{b:.2f}'} s" for a, b in e[:6])
        return shown + (f" (+{len(e) - 6})" if len(e) > 6 else "")

    closed = "never closed" if first is None else f"closed at {first:.2f} s"
    line = f"watchdog trips           {len(trips)} (loop {closed})" + (f": {span(trips)}" if trips else "")
    if waiting:
        line += f"; braked {span(waiting)} before the first control packet"
    lines.append(line)
    if metrics.get("controller_exit") not in (None, 0):
        lines.append(f"controller exit status   {metrics.get('controller_exit')}")
    stolen = metrics.get("host_steal_fraction")
    if stolen is not None and stolen > BUSY_HOST_STEAL:
        lines.append(
            f"host                     its hypervisor took {stolen:.1%} of the CPU during the run: "
            "the timings above include what it stalled"
        )
    print("\n".join(lines))


def _emit(args: argparse.Namespace, result: Any) -> None:
    from ..result import json_ready, write_run

    if args.out is not None:
        write_run(result, args.out)
    if args.json:
        print(json.dumps(json_ready(result.metrics)))
    else:
        _print_realtime_summary(result.metrics)
        if args.out is not None:
            print(f"wrote {args.out}/config.toml, metrics.json, trace.parquet")


# ---------------------------------------------------------------------- commands


def cmd_keygen(args: argparse.Namespace) -> int:
    from ..network.auth import AuthError, format_key, generate_key, write_key_file

    key = generate_key()
    if args.path is None:
        sys.stdout.write(format_key(key))
        return 0
    try:
        write_key_file(args.path, key, force=args.force)
    except AuthError as err:
        raise UsageError(str(err)) from None
    print(f"wrote {args.path} (mode 0600)", file=sys.stderr)
    return 0


def cmd_plant(args: argparse.Namespace) -> int:
    import numpy as np

    from ..network.auth import new_session_id
    from .clock import cpu_steal, now, steal_fraction
    from .plant_node import PlantNode
    from .process import SupervisorLink, die_with_parent, install_stop_handlers
    from .report import assemble
    from .udp import NODE_RECV_BUFFER, format_address, open_socket, resolve

    cfg = _config(args)
    key = _key(args)
    ensure_out_dir(args.out)
    session = _session(args.session) or new_session_id()
    family, dest = resolve(args.controller, option="--controller")
    sock = open_socket(args.listen, recv_buffer=NODE_RECV_BUFFER)
    if sock.family != family:
        raise UsageError("--listen and --controller must be the same address family")
    stop = install_stop_handlers(supervised=args.supervised)
    if args.supervised:
        die_with_parent()  # a backstop: the supervisor's end of file on stdin stops us first
    node = PlantNode(cfg, sock=sock, controller=dest, key=key, session=session, cipher=args.cipher)
    node.warm_up()
    node.plant.connect()  # a real robot connects now, not in tick 0
    _priority(cfg, "plant")
    link: SupervisorLink | None = None
    here = format_address(sock.getsockname())
    if args.supervised:
        link = SupervisorLink()
        link.send(f"ready {here}")
        epoch = _wait_start(link, sock, stop)
        if epoch is None:
            return 0
    else:
        print(
            f"npcs plant: {here} -> {format_address(dest)}, session {session:016x}, "
            f"{cfg.sim.duration_s:g} s, {_cipher_label(key, args.cipher)}",
            file=sys.stderr,
        )
        epoch = now() + 0.05
    live = _LiveLine(not args.supervised and not args.json)

    def on_status(s: dict[str, Any]) -> None:
        live.show(
            f"t {s['t']:6.2f} s  late {s['late']} missed {s['missed']}  watchdog "
            f"{'BRAKING' if s['braking'] else 'ok'} (trips {s['watchdog_trips']})  rejected {s['rejected']}"
        )

    t0, steal0 = now(), cpu_steal()
    try:
        record = node.run(epoch, stop=stop, link=link, on_status=on_status if live.enabled else None)
    finally:
        node.plant.close()  # a real robot brakes to rest and stops its control script
    wall, stolen = now() - t0, steal_fraction(steal0)
    live.clear()
    sock.close()
    if args.raw is not None:
        args.raw.mkdir(parents=True, exist_ok=True)
        tmp = args.raw / ".plant.tmp.npz"
        np.savez(tmp, **record.to_arrays())
        os.replace(tmp, args.raw / "plant.npz")
    if not args.supervised:
        result = assemble(
            cfg,
            record,
            None,
            wall_time_s=wall,
            host_steal_fraction=stolen,
            extra={"authenticated": key is not None},
        )
        _emit(args, result)
    return 130 if stop.signal is not None and not args.supervised else 0


def _wait_start(link: Any, sock: Any, stop: Any) -> float | None:
    """Wait for ``start EPOCH`` from the supervisor; None if told to stop first."""
    from .udp import drain

    while not stop:
        ready, _, _ = select.select([link, sock], [], [], 0.5)
        if sock in ready:
            drain(sock)  # nothing can be valid before tick 0
        if link in ready:
            for cmd in link.commands():
                if cmd.startswith("start "):
                    try:
                        return float(cmd.split()[1])
                    except (IndexError, ValueError):
                        raise UsageError(f"bad start command {cmd!r}") from None
                if cmd == "stop":
                    return None
    return None


def cmd_controller(args: argparse.Namespace) -> int:
    from .controller_node import ControllerNode
    from .process import SupervisorLink, die_with_parent, install_stop_handlers
    from .udp import NODE_RECV_BUFFER, format_address, open_socket

    cfg = _config(args)
    key = _key(args)
    session = _session(args.session)
    sock = open_socket(args.listen, recv_buffer=NODE_RECV_BUFFER)
    stop = install_stop_handlers(supervised=args.supervised)
    if args.supervised:
        die_with_parent()
    node = ControllerNode(cfg, sock=sock, key=key, session=session, log_dir=args.raw, cipher=args.cipher)
    node.warm_up()
    _priority(cfg, "controller")
    here = format_address(sock.getsockname())
    link: SupervisorLink | None = None
    if args.supervised:
        link = SupervisorLink()
        link.send(f"ready {here}")
    else:
        which = f"session {session:016x}" if session is not None else "any session"
        print(
            f"npcs controller: listening on {here}, {which}, {_cipher_label(key, args.cipher)}"
            " (Ctrl-C to stop)",
            file=sys.stderr,
        )
    node.serve(stop=stop, link=link)
    sock.close()
    if not args.supervised:
        summary = node.summary()
        if args.json:
            from ..result import json_ready

            print(json.dumps(json_ready(summary)))
        else:
            print(format_controller_summary(summary))
    return 0


def format_controller_summary(summary: dict[str, Any]) -> str:
    """A standalone controller's statistics in words (``--json`` gives them as data)."""

    def ms(v: Any) -> str:
        return "n/a" if v is None else f"{v * 1e3:.3f}"

    rejected = {k: v for k, v in summary.get("packets_rejected", {}).items() if v}
    sent = f"{summary['control_packets_sent']} sent, {summary['control_bytes']} bytes"
    if summary.get("send_errors"):
        sent += f", {summary['send_errors']} send errors"
    rows = [
        ("state packets", f"{summary['state_packets_valid']} valid received"),
        ("control packets", sent),
        (
            "compute time p50/p99/max",
            f"{ms(summary.get('compute_time_p50_s'))} / {ms(summary.get('compute_time_p99_s'))} / "
            f"{ms(summary.get('compute_time_max_s'))} ms",
        ),
        ("sessions", str(summary.get("sessions", 0))),
        ("old states unanswered", str(summary.get("old_states", 0))),
        ("horizon overruns", str(summary.get("horizon_overruns", 0))),
        ("rejected", ", ".join(f"{k} {v}" for k, v in rejected.items()) or "none"),
    ]
    if summary.get("log_overflow"):
        rows.append(("log overflow", f"{summary['log_overflow']} rows not kept"))
    return "\n".join(f"{label:<25}{value}" for label, value in rows)


def _start_capture(path: Path | None) -> Any:
    """tcpdump on the loopback, started before the nodes pick their ports (None: no --pcap)."""
    if path is None:
        return None
    from ..capture import PacketCapture, capture_problem

    problem = capture_problem()
    if problem is not None:
        raise UsageError(problem)
    ensure_out_dir(path.parent if str(path.parent) else Path("."), option="--pcap")
    tmp = path.with_name(f".{path.name}.all.tmp")
    return PacketCapture(tmp, interface="lo", bpf="udp and host 127.0.0.1").start()


def _run_ports(run: Any) -> list[int]:
    addrs = [run.plant_address, run.controller_address]
    if run.relay is not None:
        addrs += [run.relay.plant_side_address, run.relay.controller_side_address]
    return [int(a[1]) for a in addrs if a is not None]


def _finish_capture(capture: Any, path: Path | None, ports: list[int]) -> None:
    """Stop the capture and keep the run's datagrams only (the run's ports) in ``path``."""
    if capture is None or path is None:
        return
    from ..capture import keep_ports

    capture.stop()
    try:
        n = keep_ports(capture.path, path, ports) if ports else 0
    finally:
        capture.path.unlink(missing_ok=True)
    print(f"npcs realtime: wrote {path} ({n} datagrams)", file=sys.stderr)


def _announce(run: Any) -> None:
    from .udp import format_address

    assert run.relay is not None
    print(
        f"npcs realtime: running {run.cfg.sim.duration_s:g} s: plant {format_address(run.plant_address)}, "
        f"controller {format_address(run.controller_address)}, relay "
        f"{format_address(run.relay.plant_side_address)} / {format_address(run.relay.controller_side_address)}, "
        f"session {run.session:016x}, {_cipher_label(run.key, run.cipher)}",
        file=sys.stderr,
        flush=True,
    )


def cmd_realtime(args: argparse.Namespace) -> int:
    from .loopback import LoopbackRun, format_status

    cfg = _config(args)
    key = _key(args, required=False)
    ensure_out_dir(args.out)
    capture = _start_capture(args.pcap)
    live = _LiveLine(not args.quiet)
    ports: list[int] = []

    def on_start(r: Any) -> None:
        ports.extend(_run_ports(r))
        if not args.quiet:
            _announce(r)

    run = LoopbackRun(
        cfg,
        key=key,
        insecure=args.insecure,
        cipher=args.cipher,
        status=(lambda s: live.show(format_status(s))) if live.enabled else None,
        on_start=on_start,
    )
    # SIGTERM and SIGHUP stop the run like Ctrl-C: children stopped, partial result kept
    # (SIGINT too, explicitly: started with SIGINT ignored, Ctrl-C would do nothing)
    previous = {
        s: signal.signal(s, signal.default_int_handler)
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    }
    try:
        result = run.run()
    finally:
        live.clear()
        for s, h in previous.items():
            signal.signal(s, h)
        _finish_capture(capture, args.pcap, ports)
    _emit(args, result)
    if run.interrupted:
        print("npcs realtime: interrupted", file=sys.stderr)
        return 130
    return 0
