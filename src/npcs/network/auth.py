"""Keys, sessions, epochs and replay protection for the wire codec: what makes a datagram trusted.

A link has two ends, a :class:`PlantGuard` and a :class:`ControllerGuard`. On receipt each
runs every check in a fixed order and either returns the packet or raises
:class:`~npcs.network.wire.WireError`, after counting the failure under its reason:

1. the checks that need no key, cheapest first, so a flood of garbage costs one ``unpack``
   a datagram: ``short``, ``magic``, ``version``, ``length``, ``type`` (the codec's
   :func:`~npcs.network.wire.peek`), ``version`` again (this link's protocol version),
   ``direction`` (the packet types this end takes in: a plant takes control and hello
   packets, so its own state packets reflected back are refused), ``session`` and
   ``epoch`` (see below);
2. ``auth``: the HMAC-SHA256 tag (protocol version 2) or the ChaCha20-Poly1305 tag, after
   which the payload is decrypted (version 3); skipped on an ``--insecure`` link;
3. the codec's checks on the authenticated bytes (``reserved``, ``shape``, ``range``,
   ``nonfinite``);
4. ``replay`` / ``too_old`` / ``too_new``: the sequence number against the sliding window
   of its epoch, and against how far a sender can have counted since the newest one;
5. the node's own checks (a callable given to ``open``: the plant's ``axes`` and
   ``future``, the controller's ``axes`` and tick bounds).

A sequence number is recorded in its window only after every check has passed, so a
refused packet never moves it.

**Freshness.** The plant's session id is random per plant run. The controller draws a
random *epoch* for every session it takes up: its control packets carry it, and their
sequence numbers count from 1 within it, so a restarted controller never reuses a number.
A controller takes up a session only after a handshake: it answers a state packet of a
session it has not verified with a *hello* carrying a fresh epoch; the plant echoes the
newest epoch it was greeted with in every state packet; the first state packet echoing
the controller's pending epoch proves that the session is live, not recorded. The plant,
in turn, takes a hello only if it answers a state tick it has sent recently and newer than
the one that set its current echo, so a recorded hello can never move it back to an
old epoch. Recorded traffic can thus neither open a session at the controller nor move
the plant to another epoch.

Only the tag makes a packet trusted: the source address of a datagram is not checked here
and never relied on. Everything in this module is pure: no sockets, no clock (arrival
times come in as arguments).
"""

from __future__ import annotations

import hmac
import os
import secrets
import stat
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .wire import (
    AEAD_TAG_SIZE,
    CONTROL,
    HEADER_SIZE,
    HELLO,
    STATE,
    TAG_SIZE,
    VERSION,
    VERSION_AEAD,
    ControlPacket,
    Header,
    HelloPacket,
    Packet,
    StatePacket,
    WireError,
    decode,
    encode,
    scan,
)
from .wire import REASONS as WIRE_REASONS

__all__ = [
    "KEY_BYTES",
    "MIN_KEY_BYTES",
    "KEY_ENV",
    "REJECT_REASONS",
    "CIPHERS",
    "AuthError",
    "Handshake",
    "generate_key",
    "format_key",
    "parse_key",
    "write_key_file",
    "read_key_file",
    "load_key",
    "new_session_id",
    "ReplayWindow",
    "PacketGuard",
    "PlantGuard",
    "ControllerGuard",
    "connect",
]

KEY_BYTES = 32
"""Length of a generated key [bytes] (the HMAC-SHA256 block-friendly size)."""
MIN_KEY_BYTES = 16
"""Shorter keys are refused."""
KEY_ENV = "NPCS_KEY"
"""Environment variable that may hold the key, as hex."""
CIPHERS = ("hmac", "aead")
"""'hmac': protocol version 2, HMAC-SHA256 tags, clear payloads; 'aead': version 3,
ChaCha20-Poly1305 (the ``cryptography`` package), payloads encrypted."""

_WIRE_ORDER = (
    "short",
    "magic",
    "version",
    "length",
    "type",
    "auth",
    "reserved",
    "shape",
    "range",
    "nonfinite",
)
_LINK_REASONS = ("direction", "session", "epoch", "replay", "too_old", "too_new", "axes", "future")

REJECT_REASONS: tuple[str, ...] = (
    *_WIRE_ORDER,
    *sorted(set(WIRE_REASONS) - set(_WIRE_ORDER)),  # any the codec adds later
    *_LINK_REASONS,
    "other",
)
"""Every reason a receiver may refuse a datagram, in a fixed order (for counters and reports):
the codec's (:data:`npcs.network.wire.REASONS`), then this module's (``direction``,
``session``, ``epoch``: not the controller epoch of the session; ``replay``, ``too_old``,
``too_new``: the sequence number), then the nodes' own checks (``axes``: wrong number of
axes; ``future``: answers a state tick the plant has not sent yet); ``other`` catches a
reason none of these name."""


class AuthError(ValueError):
    """A key that cannot be used (missing, malformed, too short, exposed); the message is one line."""


class Handshake(WireError):
    """An authentic state packet of a session the controller has not verified yet.

    Not a refusal: the controller answers it with :meth:`ControllerGuard.hello`. ``session``
    and ``tick`` name the state packet.
    """

    def __init__(self, session: int, tick: int) -> None:
        super().__init__("handshake")
        self.session = session
        self.tick = tick


# ---------------------------------------------------------------------- keys


def generate_key() -> bytes:
    """A fresh random key of :data:`KEY_BYTES` bytes from the OS's CSPRNG."""
    return secrets.token_bytes(KEY_BYTES)


def format_key(key: bytes) -> str:
    """The key file's text: the key as lower-case hex, one line."""
    return key.hex() + "\n"


def parse_key(text: str, *, where: str) -> bytes:
    """Read a hex key; ``where`` names its source in the error message."""
    s = text.strip()
    if not s:
        raise AuthError(f"{where}: empty key")
    try:
        key = bytes.fromhex(s)
    except ValueError:
        raise AuthError(f"{where}: the key must be hex digits") from None
    if len(key) < MIN_KEY_BYTES:
        raise AuthError(f"{where}: key too short ({len(key)} bytes, need at least {MIN_KEY_BYTES})")
    return key


def write_key_file(path: str | Path, key: bytes, *, force: bool = False) -> Path:
    """Write ``key`` to ``path`` readable by its owner only (mode 0600).

    Refuses to replace an existing file unless ``force``.
    """
    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError:
        raise AuthError(f"{p}: exists (use --force to replace it)") from None
    except IsADirectoryError:
        raise AuthError(f"{p}: is a directory, not a key file") from None
    with os.fdopen(fd, "w", encoding="ascii") as f:
        os.fchmod(f.fileno(), 0o600)
        f.write(format_key(key))
    return p


def key_file_exposure(mode: int) -> str | None:
    """What the permission bits ``mode`` let others do with a key file, or None (0600, 0400)."""
    what = []
    if mode & (stat.S_IRGRP | stat.S_IROTH):
        who = "everyone" if mode & stat.S_IROTH else "its group"
        what.append(f"readable by {who}")
    if mode & (stat.S_IWGRP | stat.S_IWOTH):
        who = "everyone" if mode & stat.S_IWOTH else "its group"
        what.append(f"writable by {who}")
    if not what and mode & (stat.S_IXGRP | stat.S_IXOTH):
        what.append("executable by others")
    return " and ".join(what) if what else None


def read_key_file(path: str | Path, *, allow_insecure: bool = False) -> tuple[bytes, str | None]:
    """The key in ``path`` and, when its mode lets others read or change it, what they may do.

    A file readable or writable by others than its owner is refused unless
    ``allow_insecure`` (then the second value says what is wrong, for a warning).
    """
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise AuthError(f"key file not found: {p}") from None
    except OSError as err:
        raise AuthError(f"{p}: cannot read the key file ({err.strerror or err})") from None
    if stat.S_ISDIR(st.st_mode):
        raise AuthError(f"{p}: is a directory, not a key file")
    if not stat.S_ISREG(st.st_mode):
        raise AuthError(f"{p}: not a regular file")
    exposure = key_file_exposure(stat.S_IMODE(st.st_mode))
    if exposure is not None and not allow_insecure:
        raise AuthError(
            f"{p}: mode {stat.S_IMODE(st.st_mode):04o} makes the key {exposure}; "
            f"chmod 600 it, or pass --allow-insecure-key-file"
        )
    try:
        text = p.read_text(encoding="ascii")
    except UnicodeDecodeError:
        raise AuthError(f"{p}: the key must be hex digits") from None
    except OSError as err:
        raise AuthError(f"{p}: cannot read the key file ({err.strerror or err})") from None
    return parse_key(text, where=str(p)), exposure


def load_key(
    key_file: str | Path | None = None,
    *,
    environ: dict[str, str] | None = None,
    allow_insecure_file: bool = False,
) -> tuple[bytes | None, str]:
    """The pre-shared key from ``key_file``, else from ``$NPCS_KEY``; None when neither is set.

    Returns
    -------
    key : bytes or None
    source : str
        Where it came from (a path, ``"$NPCS_KEY"`` or ``""``), for messages.
    """
    env = os.environ if environ is None else environ
    if key_file is not None:
        key, _ = read_key_file(key_file, allow_insecure=allow_insecure_file)
        return key, str(key_file)
    text = env.get(KEY_ENV)
    if text is not None:
        return parse_key(text, where=f"${KEY_ENV}"), f"${KEY_ENV}"
    return None, ""


def new_session_id() -> int:
    """A random, non-zero 64-bit session id (or epoch).

    Drawn from the OS's CSPRNG, not from the run's seed: two runs with the same seed must
    not share a session id, or one run's recorded packets would be accepted by the other.
    """
    while True:
        s = secrets.randbits(64)
        if s:
            return s


# ---------------------------------------------------------------------- the replay window


class ReplayWindow:
    """Sliding window of accepted sequence numbers (the IPsec/DTLS anti-replay scheme).

    A sequence number is accepted once: when above the highest seen, or inside the window
    below it and not seen before. Numbers at or below ``highest - size`` are refused as
    ``too_old``, since they can no longer be told apart from replays. Sequence numbers
    start at 1; 0 is never accepted. With ``max_rate_hz``, a number more than ``size +
    max_rate_hz * (t - t_highest)`` above the highest is refused as ``too_new``: no honest
    sender counts that fast, and one such number would otherwise push every later honest
    one out of the window.

    Parameters
    ----------
    size : int
        Window width [packets]. It must exceed the reordering depth of the link: with the
        default delay function (slope up to about 1 s/s) and 125 packets/s, a few tens.
    max_rate_hz : float, optional
        Most packets per second the sender can number; None: no bound.
    """

    def __init__(self, size: int = 1024, *, max_rate_hz: float | None = None) -> None:
        if size < 1:
            raise ValueError(f"replay window size must be >= 1, got {size}")
        self.size = int(size)
        self.max_rate_hz = max_rate_hz
        self.highest = 0
        self.t_highest = 0.0
        self._bits = 0  # bit i set: highest - i was seen
        self._mask = (1 << self.size) - 1

    def check(self, seq: int, t: float | None = None) -> str | None:
        """The reason ``seq`` would be refused, or None; does not change the window."""
        if seq <= 0 or seq <= self.highest - self.size:
            return "too_old"
        if seq > self.highest:
            if self.highest and self.max_rate_hz is not None and t is not None:
                ahead = self.size + self.max_rate_hz * max(t - self.t_highest, 0.0)
                if seq - self.highest > ahead:
                    return "too_new"
            return None
        if (self._bits >> (self.highest - seq)) & 1:
            return "replay"
        return None

    def commit(self, seq: int, t: float | None = None) -> None:
        """Record ``seq``, which :meth:`check` accepted."""
        if seq > self.highest:
            shift = seq - self.highest
            self._bits = ((self._bits << shift) | 1) & self._mask if shift < self.size else 1
            self.highest = seq
            if t is not None:
                self.t_highest = t
        else:
            self._bits |= 1 << (self.highest - seq)

    def accept(self, seq: int, t: float | None = None) -> str | None:
        """Record ``seq`` if it is new; otherwise return the reason it is refused."""
        reason = self.check(seq, t)
        if reason is None:
            self.commit(seq, t)
        return reason


# ---------------------------------------------------------------------- protection


class _Clear:
    """An ``--insecure`` link: version 2 without a tag."""

    version = VERSION
    tag = 0

    def seal(self, data: bytes, header: Header) -> bytes:
        return data

    def open(self, datagram: Any, header: Header) -> bytes | None:
        return bytes(datagram)


class _Hmac:
    """Version 2: HMAC-SHA256 over header and payload."""

    version = VERSION
    tag = TAG_SIZE

    def __init__(self, key: bytes) -> None:
        self.key = key

    def seal(self, data: bytes, header: Header) -> bytes:
        return data + hmac.digest(self.key, data, "sha256")

    def open(self, datagram: Any, header: Header) -> bytes | None:
        """The datagram without its tag; None when the tag is wrong."""
        view = memoryview(datagram)
        if not hmac.compare_digest(hmac.digest(self.key, view[:-TAG_SIZE], "sha256"), view[-TAG_SIZE:]):
            return None
        return bytes(view[:-TAG_SIZE])


class _Aead:
    """Version 3: ChaCha20-Poly1305, the header as associated data, the payload encrypted.

    Each sequence-number space has its own key, derived from the pre-shared one as
    HMAC-SHA256(key, label | session [| epoch]): state packets per plant session, control
    and hello packets per (session, controller epoch). The 96-bit nonce is 4 zero bytes and
    the 64-bit sequence number, so no nonce is ever used twice under one key.
    """

    version = VERSION_AEAD
    tag = AEAD_TAG_SIZE
    _CACHE = 8

    def __init__(self, key: bytes) -> None:
        try:
            from cryptography.exceptions import InvalidTag
            from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise AuthError(
                "the aead cipher needs the cryptography package: pip install 'npcs[aead]'"
            ) from err
        self._cls = ChaCha20Poly1305
        self._invalid = InvalidTag
        self.key = key
        self._keys: OrderedDict[tuple[bool, int, int], Any] = OrderedDict()

    def _aead(self, header: Header) -> Any:
        state = header.type == STATE
        slot = (state, header.session, 0 if state else header.epoch)
        a = self._keys.get(slot)
        if a is None:
            if state:
                label = b"npcs-v3 state" + header.session.to_bytes(8, "big")
            else:
                label = (
                    b"npcs-v3 control" + header.session.to_bytes(8, "big") + header.epoch.to_bytes(8, "big")
                )
            a = self._cls(hmac.digest(self.key, label, "sha256"))
            self._keys[slot] = a
            if len(self._keys) > self._CACHE:
                self._keys.popitem(last=False)
        return a

    def seal(self, data: bytes, header: Header) -> bytes:
        nonce = _NONCE_PAD + header.seq.to_bytes(8, "big")
        head = data[:HEADER_SIZE]
        return head + self._aead(header).encrypt(nonce, data[HEADER_SIZE:], head)

    def open(self, datagram: Any, header: Header) -> bytes | None:
        """Header and decrypted payload; None when the tag is wrong."""
        nonce = _NONCE_PAD + header.seq.to_bytes(8, "big")
        head = bytes(datagram[:HEADER_SIZE])
        try:
            body = self._aead(header).decrypt(nonce, bytes(datagram[HEADER_SIZE:]), head)
        except self._invalid:
            return None
        return head + body


_NONCE_PAD = bytes(4)


def _protection(key: bytes | None, cipher: str) -> _Clear | _Hmac | _Aead:
    if cipher not in CIPHERS:
        raise ValueError(f"cipher must be one of {CIPHERS}, got {cipher!r}")
    if key is None:
        if cipher == "aead":
            raise AuthError("the aead cipher needs a key (it cannot run --insecure)")
        return _Clear()
    return _Aead(key) if cipher == "aead" else _Hmac(key)


# ---------------------------------------------------------------------- the two ends

Check = Callable[[Header, Packet], str | None]
"""A node's own check on a packet that passed the link's: the refusal reason, or None."""


class PacketGuard:
    """What both ends share: protection, counters, the cheap checks. Use a subclass.

    Parameters
    ----------
    key : bytes or None
        Pre-shared key; None for an insecure link (no tag sent or expected).
    window : int
        Replay window width [packets]; also how old [ticks] a hello's answer may be.
    max_rate_hz : float, optional
        Most packets per second the peer can number (bounds sequence-number jumps).
    cipher : {"hmac", "aead"}
        Protocol version 2 (HMAC-SHA256) or 3 (ChaCha20-Poly1305).
    """

    accept_types: tuple[int, ...] = ()

    def __init__(
        self,
        key: bytes | None,
        *,
        window: int = 1024,
        max_rate_hz: float | None = None,
        cipher: str = "hmac",
    ) -> None:
        self.key = key
        self.cipher = cipher
        self._prot = _protection(key, cipher)
        self.version = self._prot.version
        self.window_size = int(window)
        self.max_rate_hz = max_rate_hz
        self.rejected: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self.accepted = 0
        self.next_seq = 1

    @property
    def authenticated(self) -> bool:
        return self.key is not None

    @property
    def overhead(self) -> int:
        """Bytes the tag adds to each datagram."""
        return self._prot.tag

    def reject(self, reason: str) -> WireError:
        """Count a refusal found by the caller (e.g. the plant's own checks) and return the error."""
        self.rejected[reason if reason in self.rejected else "other"] += 1
        return WireError(reason)

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def _new_window(self) -> ReplayWindow:
        return ReplayWindow(self.window_size, max_rate_hz=self.max_rate_hz)

    def _seal(self, packet: Packet, *, session: int, epoch: int, seq: int) -> bytes:
        data = encode(packet, session=session, seq=seq, epoch=epoch, version=self.version)
        kind = (
            STATE
            if isinstance(packet, StatePacket)
            else CONTROL
            if isinstance(packet, ControlPacket)
            else HELLO
        )
        return self._prot.seal(data, Header(kind, 0, session, seq, epoch, self.version))

    def _peek(self, datagram: Any) -> Header:
        """Every check that needs no key; raises the counted :class:`WireError`."""
        h = scan(datagram, self._prot.tag)
        if isinstance(h, str):
            raise self.reject(h)
        if h.version != self.version:
            raise self.reject("version")
        if h.type not in self.accept_types:
            raise self.reject("direction")
        return h

    def _open(self, datagram: Any, h: Header) -> Packet:
        """Tag (and decryption), then the codec's checks on the authentic bytes."""
        data = self._prot.open(datagram, h)
        if data is None:
            raise self.reject("auth")
        try:
            _, pkt = decode(data)
        except WireError as err:
            raise self.reject(err.reason) from None
        return pkt

    def _window_check(
        self, window: ReplayWindow, h: Header, pkt: Packet, t: float | None, check: Check | None
    ) -> None:
        reason = window.check(h.seq, t)
        if reason is None and check is not None:
            reason = check(h, pkt)
        if reason is not None:
            raise self.reject(reason)


class PlantGuard(PacketGuard):
    """The plant's end: takes control and hello packets of its session.

    It echoes, in every state packet it seals, the controller epoch of the newest valid
    hello, and takes control packets of that epoch only, each epoch with its own replay
    window (the last few are kept, so a controller that comes back is not replayable).

    Parameters
    ----------
    session : int
        This plant run's session id.
    (others as :class:`PacketGuard`)
    """

    accept_types = (CONTROL, HELLO)
    _KEEP_EPOCHS = 4

    def __init__(self, key: bytes | None, *, session: int, **kw: Any) -> None:
        super().__init__(key, **kw)
        self.session = session
        self.echo = 0
        """The controller epoch this plant takes control packets of (0: none yet)."""
        self._hello_answer = -1
        self.last_tick = -1
        """The newest state tick sealed."""
        self._windows: OrderedDict[int, ReplayWindow] = OrderedDict()
        self.epochs_adopted = 0
        self.hellos = 0

    @property
    def window(self) -> ReplayWindow | None:
        return self._windows.get(self.echo)

    def seal(self, packet: StatePacket) -> bytes:
        """The datagram of the state ``packet``: the next sequence number, the echoed epoch."""
        data = self._seal(packet, session=self.session, epoch=self.echo, seq=self.next_seq)
        self.next_seq += 1
        self.last_tick = max(self.last_tick, packet.tick)
        return data

    def open(
        self, datagram: Any, t: float | None = None, *, check: Check | None = None
    ) -> tuple[Header, ControlPacket | HelloPacket]:
        """Check a received datagram; the packet, or :class:`WireError` (already counted).

        A hello is handled here (it may move the echo) and returned for information; a
        control packet is returned once ``check`` (the plant's own) accepted it too.
        """
        h = self._peek(datagram)
        if h.session != self.session:
            raise self.reject("session")
        greeting = False
        if h.type == CONTROL and h.epoch != self.echo:
            # before any controller, a control packet answering a recent state greets the
            # plant as a hello would (a controller given this session skips the hello)
            if self.echo != 0 or h.epoch == 0:
                raise self.reject("epoch")
            greeting = True
        pkt = self._open(datagram, h)
        if isinstance(pkt, HelloPacket):
            self._hello(h, pkt)
            return h, pkt
        assert isinstance(pkt, ControlPacket)
        if greeting:
            reason = self._fresh(pkt.answer_tick)
            if reason is not None:
                raise self.reject(reason)
            window = self._new_window()
        else:
            window = self._windows[self.echo]
        self._window_check(window, h, pkt, t, check)
        if greeting:
            self._take_epoch(h.epoch, pkt.answer_tick, window)
        window.commit(h.seq, t)
        self.accepted += 1
        return h, pkt

    def _fresh(self, answer: int) -> str | None:
        """Why a greeting answering state ``answer`` may not move the echo, or None."""
        if answer > self.last_tick:
            return "future"
        if answer <= self._hello_answer or answer < self.last_tick - self.window_size:
            return "too_old"
        return None

    def _take_epoch(self, epoch: int, answer: int, window: ReplayWindow | None = None) -> None:
        self.echo = epoch
        self._hello_answer = answer
        if epoch in self._windows:
            self._windows.move_to_end(epoch)
        else:
            self._windows[epoch] = window if window is not None else self._new_window()
            if len(self._windows) > self._KEEP_EPOCHS:
                self._windows.popitem(last=False)
        self.epochs_adopted += 1

    def _hello(self, h: Header, pkt: HelloPacket) -> None:
        if pkt.answer_tick > self.last_tick:
            raise self.reject("future")
        if h.epoch == self.echo:
            self.hellos += 1  # the controller greets until it sees its epoch echoed
            return
        reason = "too_old" if h.epoch == 0 else self._fresh(pkt.answer_tick)
        if reason is not None:
            raise self.reject(reason)
        self._take_epoch(h.epoch, pkt.answer_tick)
        self.hellos += 1


class ControllerGuard(PacketGuard):
    """The controller's end: takes state packets of a session it verified by a handshake.

    Parameters
    ----------
    session : int, optional
        Accept only this session; None takes up the first one that completes a handshake,
        and another only after ``idle_s`` without a valid packet of the current one.
    idle_s : float
        See ``session`` [s]. Without arrival times (``t`` None) a session is never idle.
    hello_interval_s : float
        At most one hello per unverified session per this interval [s].
    (others as :class:`PacketGuard`)
    """

    accept_types = (STATE,)
    _HELLO_SESSIONS = 16

    def __init__(
        self,
        key: bytes | None,
        *,
        session: int | None = None,
        idle_s: float = 1.0,
        hello_interval_s: float = 0.004,
        **kw: Any,
    ) -> None:
        super().__init__(key, **kw)
        self.fixed = session
        self.session: int | None = None
        self.epoch = 0
        self.idle_s = float(idle_s)
        self.hello_interval_s = float(hello_interval_s)
        self.window = self._new_window()
        self.sessions_adopted = 0
        self.hellos_sent = 0
        self._pending = new_session_id()
        self._pending_seq = 1
        self._last_valid = -float("inf")
        self._hello_at: OrderedDict[int, float] = OrderedDict()
        self.adopted = False
        """True right after :meth:`open` took up a new session (the node starts afresh)."""
        self._unconfirmed = False
        self._greeted = False

    def may_adopt(self, session: int, t: float | None) -> bool:
        """Whether a handshake with ``session`` may take it up now."""
        if self.fixed is not None and session != self.fixed:
            return False
        if self.session is None:
            return True
        return t is not None and t - self._last_valid > self.idle_s

    def seal(self, packet: ControlPacket) -> bytes:
        """The datagram of the control ``packet`` in the current session and epoch."""
        if self.session is None:
            raise RuntimeError("no session yet: nothing can be sent")
        data = self._seal(packet, session=self.session, epoch=self.epoch, seq=self.next_seq)
        self.next_seq += 1
        return data

    def hello(self, session: int, tick: int, t: float | None = None) -> bytes | None:
        """The hello answering state ``tick`` of ``session``; None when one went out too recently."""
        if t is not None:
            last = self._hello_at.get(session)
            if last is not None and t - last < self.hello_interval_s:
                return None
            self._hello_at[session] = t
            self._hello_at.move_to_end(session)
            if len(self._hello_at) > self._HELLO_SESSIONS:
                self._hello_at.popitem(last=False)
        data = self._seal(HelloPacket(tick), session=session, epoch=self._pending, seq=self._pending_seq)
        self._pending_seq += 1
        self.hellos_sent += 1
        return data

    def open(
        self, datagram: Any, t: float | None = None, *, check: Check | None = None
    ) -> tuple[Header, StatePacket]:
        """Check a received datagram; the state packet, or :class:`WireError` (already counted).

        :class:`Handshake` (not counted as a refusal) means an authentic packet of a
        session that may be taken up once it echoes a hello: answer it with :meth:`hello`.
        """
        self.adopted = False
        h = self._peek(datagram)
        current = self.session is not None and h.session == self.session and h.epoch == self.epoch
        # the session this controller was given, at its very start (no controller greeted
        # it yet): answered at once, no hello; its echo then confirms the epoch
        start = (
            not self._greeted
            and h.session == self.fixed
            and h.epoch == 0
            and (self.session is None or (self._unconfirmed and h.session == self.session))
        )
        # while unconfirmed, a state packet echoing another epoch may show that this session
        # was greeted before (a restarted controller); it is looked at, once authentic
        foreign = self._unconfirmed and h.session == self.session and h.epoch not in (0, self.epoch)
        if not current and not start and not foreign and not self.may_adopt(h.session, t):
            raise self.reject("epoch" if h.session == self.session else "session")
        pkt = self._open(datagram, h)
        assert isinstance(pkt, StatePacket)
        if foreign:
            self._greeted = True  # no start without a hello from now on
        if current or (start and self.session is not None):
            self._window_check(self.window, h, pkt, t, check)
            self.window.commit(h.seq, t)
            if current:
                self._unconfirmed = False
        elif h.epoch == self._pending or start:
            window = self._new_window()
            self._window_check(window, h, pkt, t, check)
            window.commit(h.seq, t)
            self.session, self.epoch, self.window = h.session, self._pending, window
            self.next_seq = self._pending_seq
            self._pending = new_session_id()
            self._pending_seq = 1
            self._hello_at.clear()
            self.sessions_adopted += 1
            self.adopted = True
            self._unconfirmed = start
        else:
            raise Handshake(h.session, pkt.tick)
        if t is not None:
            self._last_valid = t
        self.accepted += 1
        return h, pkt


def connect(plant: PlantGuard, controller: ControllerGuard, *, tick: int = 0, samples: Any = None) -> None:
    """Run the handshake between two guards in memory (tests, benchmarks, warm-up).

    The plant seals a state packet of ``tick``; the controller greets; the plant echoes.
    """
    import numpy as np

    s = np.zeros((1, 4)) if samples is None else samples
    try:
        controller.open(plant.seal(StatePacket(tick, s)))
    except Handshake as hs:
        hello = controller.hello(hs.session, hs.tick)
        assert hello is not None
        plant.open(hello)
    controller.open(plant.seal(StatePacket(tick + 1, s)))
    if not controller.adopted and controller.session != plant.session:
        raise RuntimeError("handshake did not complete")
