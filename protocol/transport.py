"""ZeroMQ transport: the server binds a ROUTER, each vehicle connects a DEALER.

One application message is one ZeroMQ frame (the codec's bytes); the ROUTER sees it behind the
peer's routing identity. Sockets never block the caller: sends use NOBLOCK and report failure,
receives take a timeout. ZeroMQ's own heartbeats (ZMTP PING/PONG, ``HEARTBEAT_IVL``) detect a dead
TCP peer; the protocol's ``heartbeat`` message tells the vehicle the *server application* is
alive. Frames above ``max_message`` bytes are refused by the application (and above
``4 × max_message`` by ZeroMQ itself, which then drops the connection).
"""
from __future__ import annotations

import ipaddress
import re
from urllib.parse import urlparse

import zmq

__all__ = ["DEFAULT_MAX_MESSAGE", "ServerTransport", "ClientTransport", "is_loopback_endpoint",
           "generate_keys", "generate_vehicle_key", "vehicle_key_bindings", "server_curve", "client_curve",
           "CurveKeyError", "KEY_FILES", "BINDABLE_VEHICLE_ID"]

DEFAULT_MAX_MESSAGE = 16 * 1024 * 1024  # bytes; a 15 s lap's log is ~1.5 MB
HEARTBEAT_IVL_MS = 1000                 # ms between ZMTP heartbeats (pyzmq's ZMQ_HEARTBEAT_IVL)
HEARTBEAT_TIMEOUT_MS = 5000             # ms without a heartbeat reply after which a peer is gone
WIRE_LIMIT_FACTOR = 4                   # ZeroMQ drops a peer whose frame exceeds this × max_message
SERVER_SEND_QUEUE = 100                 # frames queued per vehicle before the server drops replies
SERVER_RECV_QUEUE = 1000                # frames queued from all vehicles before the server stops reading
CLIENT_SEND_QUEUE = 10                  # frames a vehicle queues on a live connection
RECONNECT_IVL_MS = 100                  # ms before a vehicle's first reconnect attempt
RECONNECT_IVL_MAX_MS = 2000             # ms, the longest interval between reconnect attempts


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether an endpoint is reachable from this machine only: a tcp:// one on a loopback
    address, or any ipc:// (a local socket file) or inproc:// one."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    u = urlparse(endpoint)
    host = u.hostname or ""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class CurveKeyError(ValueError):
    """A CURVE key directory that lacks a file or holds an unreadable one."""


KEY_FILES = ("server.key", "server.key_secret", "vehicle.key", "vehicle.key_secret")
VEHICLE_KEYS = "vehicles"   # DIR/vehicles/ID.key(_secret): key pairs bound to one vehicle id each
#: the vehicle ids a key can be bound to (they name files)
BINDABLE_VEHICLE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
_BOUND_TO = re.compile(r'^\s+vehicle\s*=\s*"([^"]*)"\s*$', re.MULTILINE)


def generate_keys(directory) -> dict:
    """ZeroMQ CURVE keys for both sides in one directory (pyzmq's certificate files):
    server.key / server.key_secret, vehicle.key / vehicle.key_secret, and authorized/vehicle.key —
    the vehicle public keys the server accepts (add more vehicles' ``.key`` files there).

    Whatever the umask: the directory and authorized/ are 0700, secrets 0600, public keys 0644.
    CurveKeyError if DIR already holds key files (they would be replaced: every vehicle holding
    the old ones would be locked out)."""
    import shutil
    from pathlib import Path

    import zmq.auth

    d = Path(directory)
    present = [name for name in KEY_FILES if (d / name).exists()]
    if present:
        raise CurveKeyError(f"{d} already holds {', '.join(present)}: generating again would replace them "
                            "(choose a new directory, or remove them first)")
    try:
        d.mkdir(parents=True, exist_ok=True)
        d.chmod(0o700)
        server_public, server_secret = zmq.auth.create_certificates(d, "server")
        vehicle_public, vehicle_secret = zmq.auth.create_certificates(d, "vehicle")
        (d / "authorized").mkdir(exist_ok=True)
        (d / "authorized").chmod(0o700)
        shutil.copy(vehicle_public, d / "authorized" / "vehicle.key")
        for public in (server_public, vehicle_public, d / "authorized" / "vehicle.key"):
            Path(public).chmod(0o644)
        for secret in (server_secret, vehicle_secret):
            Path(secret).chmod(0o600)
    except OSError as exc:
        raise CurveKeyError(f"cannot write keys to {d}: {exc.strerror or exc}") from None
    return {"server": server_secret, "vehicle": vehicle_secret, "authorized": d / "authorized"}


def generate_vehicle_key(directory, vehicle: str):
    """A key pair bound to one vehicle id: DIR/vehicles/ID.key and ID.key_secret (0600), and its
    public key in DIR/authorized/vehicle-ID.key, each with the metadata ``vehicle = "ID"``. A
    server reading that authorized/ (``vehicle_key_bindings``) lets this key speak as ID only,
    and no other key speak as ID. DIR gets the server's keys and a fleet key first if it holds
    none (``generate_keys``). Returns the secret's path. CurveKeyError for an id outside
    ``BINDABLE_VEHICLE_ID`` or one whose key exists (it would be replaced)."""
    import shutil
    from pathlib import Path

    import zmq.auth

    if not (isinstance(vehicle, str) and BINDABLE_VEHICLE_ID.fullmatch(vehicle)):
        raise CurveKeyError(f"a key can be bound to a vehicle id of 1–128 letters, digits, '.', '_' or '-' "
                            f"(starting with a letter or digit), not {vehicle!r}")
    d = Path(directory)
    if not (d / "server.key").exists():
        generate_keys(d)
    own = d / VEHICLE_KEYS
    if (own / f"{vehicle}.key").exists() or (d / "authorized" / f"vehicle-{vehicle}.key").exists():
        raise CurveKeyError(f"{d} already holds a key of vehicle {vehicle!r}: generating again would replace it")
    try:
        own.mkdir(exist_ok=True)
        own.chmod(0o700)
        public, secret = zmq.auth.create_certificates(own, vehicle)
        for path in (public, secret):   # the binding, in the certificates' metadata section
            text = Path(path).read_text()
            Path(path).write_text(text.replace("metadata\n", f'metadata\n    vehicle = "{vehicle}"\n', 1))
        shutil.copy(public, d / "authorized" / f"vehicle-{vehicle}.key")
        for path in (public, d / "authorized" / f"vehicle-{vehicle}.key"):
            Path(path).chmod(0o644)
        Path(secret).chmod(0o600)
    except OSError as exc:
        raise CurveKeyError(f"cannot write keys to {d}: {exc.strerror or exc}") from None
    return Path(secret)


def vehicle_key_bindings(directory) -> dict:
    """{client public key (Z85 str): vehicle id} of the accepted keys in DIR/authorized that are
    bound to a vehicle (``generate_vehicle_key``'s metadata); keys without it (a fleet key) are
    not in it. CurveKeyError for two keys bound to one id."""
    from pathlib import Path

    out, seen = {}, {}
    for path in sorted((Path(directory) / "authorized").glob("*.key")):
        bound = _BOUND_TO.search(path.read_text(errors="replace"))
        if bound is None:
            continue
        public, _ = _load(path, secret=False)
        vehicle = bound.group(1)
        if vehicle in seen and seen[vehicle] != public:
            raise CurveKeyError(f"{path} and {seen[vehicle]} bind two keys to vehicle {vehicle!r}")
        seen[vehicle] = public
        out[public.decode()] = vehicle
    return out


def _load(path, secret: bool):
    import os
    import stat

    import zmq.auth

    try:
        public, private = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise CurveKeyError(f"cannot read CURVE key file {path}: {exc}") from None
    if secret and private is None:
        raise CurveKeyError(f"{path} holds no secret key")
    if secret and os.name == "posix":
        mode = stat.S_IMODE(os.stat(path).st_mode)
        if mode & 0o077:
            raise CurveKeyError(f"{path} holds a secret key but is readable by others (mode {mode:04o}): "
                                f"chmod 600 {path}")
    return public, private


class _AuthLog:
    """The log pyzmq's authenticator writes to, with its refusals raised from debug to one
    warning per client key, so that a refused vehicle is visible in the server's log."""

    def __init__(self, logger):
        self.logger = logger
        self.refused = set()

    def debug(self, msg, *args):
        if args and "DENIED" in (msg % args) and "client_key" in msg:
            key = args[-1]
            if key not in self.refused:
                self.refused.add(key)
                self.logger.warning("refused a client whose CURVE public key %s is not in authorized/",
                                    key.decode() if isinstance(key, bytes) else key)
            return
        self.logger.debug(msg, *args)

    def info(self, msg, *args):
        self.logger.info(msg, *args)

    def warning(self, msg, *args):
        self.logger.warning(msg, *args)

    def error(self, msg, *args):
        self.logger.error(msg, *args)


#: s, how long ``server_curve`` waits for the ZAP endpoint of a just-stopped authenticator
ZAP_REBIND_S = 2.0


def server_curve(directory, context=None):
    """Start pyzmq's ZAP authenticator accepting the public keys in DIR/authorized and return
    (authenticator, (server_public, server_secret)) for ``ServerTransport(curve=...)``.

    CurveKeyError if the server secret is unreadable or readable by others, or if any ``.key``
    file in authorized/ is not a public key (a server that says ``listening`` must accept the
    keys it was given), or if authorized/ holds none."""
    import logging
    from pathlib import Path

    from zmq.auth.thread import ThreadAuthenticator

    d = Path(directory)
    public, secret = _load(d / "server.key_secret", secret=True)
    authorized = d / "authorized"
    if not authorized.is_dir():
        raise CurveKeyError(f"{authorized} (the accepted vehicle public keys) does not exist")
    keys = sorted(authorized.glob("*.key"))
    if not keys:
        raise CurveKeyError(f"{authorized} holds no vehicle public key (*.key): no vehicle could connect")
    for key in keys:
        _load(key, secret=False)
    import time

    auth = ThreadAuthenticator(context or zmq.Context.instance(), log=_AuthLog(logging.getLogger("uwb_ibe.offboard.server")))
    deadline = time.monotonic() + ZAP_REBIND_S
    while True:
        try:
            auth.start()
            break
        except zmq.ZMQError as exc:
            # the ZAP endpoint is one per context: an authenticator of this context stopped a moment
            # ago may still hold it until its socket is reaped
            if exc.errno != zmq.EADDRINUSE or time.monotonic() > deadline:
                raise
            if getattr(auth, "zap_socket", None) is not None:
                auth.zap_socket.close()
                auth.zap_socket = None
            time.sleep(0.02)
    auth.configure_curve(domain="*", location=str(authorized))
    return auth, (public, secret)


def client_curve(directory, vehicle: str | None = None):
    """(vehicle_public, vehicle_secret, server_public) from DIR for ``ClientTransport(curve=...)``:
    the key pair bound to ``vehicle`` (DIR/vehicles/ID.key_secret) where there is one, else the
    fleet key (DIR/vehicle.key_secret)."""
    from pathlib import Path

    d = Path(directory)
    own = d / VEHICLE_KEYS / f"{vehicle}.key_secret"
    use_own = isinstance(vehicle, str) and BINDABLE_VEHICLE_ID.fullmatch(vehicle) and own.exists()
    public, secret = _load(own if use_own else d / "vehicle.key_secret", secret=True)
    server_public, _ = _load(d / "server.key", secret=False)
    return public, secret, server_public


def _heartbeats(sock):
    sock.setsockopt(zmq.HEARTBEAT_IVL, HEARTBEAT_IVL_MS)
    sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, HEARTBEAT_TIMEOUT_MS)
    sock.setsockopt(zmq.HEARTBEAT_TTL, HEARTBEAT_TIMEOUT_MS)


class ServerTransport:
    """ROUTER socket bound to ``endpoint`` (e.g. tcp://127.0.0.1:5555).

    ``recv(timeout_ms)`` → (identity bytes, frames list[bytes]) or None; ``send(identity, data)``
    → bool (False if the peer is gone or its queue is full: the message is dropped, never
    blocks). ``curve`` optionally a (server_public, server_secret) pair enabling CURVE.
    """

    def __init__(self, endpoint: str, max_message: int = DEFAULT_MAX_MESSAGE, context=None, curve=None):
        self.context = context or zmq.Context.instance()
        self.max_message = int(max_message)
        sock = self.context.socket(zmq.ROUTER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, WIRE_LIMIT_FACTOR * self.max_message)
        sock.setsockopt(zmq.SNDHWM, SERVER_SEND_QUEUE)
        sock.setsockopt(zmq.RCVHWM, SERVER_RECV_QUEUE)
        sock.setsockopt(zmq.ROUTER_HANDOVER, 1)  # a reconnecting vehicle takes its identity back
        _heartbeats(sock)
        if "://[" in endpoint:  # tcp://[::1]:5555, tcp://[::]:5555 (only then: it changes how IPv4 binds are named)
            sock.setsockopt(zmq.IPV6, 1)
        self.curve = curve is not None
        if curve is not None:
            sock.curve_server = True
            sock.curve_publickey, sock.curve_secretkey = curve
        sock.bind(endpoint)
        self.endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.socket = sock
        self._poller = zmq.Poller()
        self._poller.register(sock, zmq.POLLIN)

    def recv(self, timeout_ms: int):
        """(routing identity, frames, peer) or None after ``timeout_ms``; peer is the sender's
        CURVE public key (Z85, the ZAP User-Id pyzmq's authenticator sets) or None without CURVE."""
        if not self._poller.poll(timeout_ms):
            return None
        frames = self.socket.recv_multipart(copy=False)
        peer = None
        if self.curve:
            try:
                peer = frames[-1].get("User-Id")
            except zmq.ZMQError:
                peer = None
        return frames[0].bytes, [f.bytes for f in frames[1:]], peer

    def send(self, identity: bytes, data: bytes) -> bool:
        try:
            self.socket.send_multipart([identity, data], flags=zmq.NOBLOCK)
            return True
        except zmq.ZMQError:
            return False

    def close(self, linger_ms: int = 0):
        """Close the socket; ``linger_ms``: how long the context may still deliver the replies
        already sent (0: drop them)."""
        self.socket.close(int(linger_ms))


class ClientTransport:
    """DEALER socket connected to ``endpoint``; reconnects by itself after a server restart.

    ``send(data)`` → bool (False: no connection to a server right now, nothing queued);
    ``recv(timeout_ms)`` → bytes or None. ``curve`` optionally (client_public, client_secret,
    server_public).
    """

    def __init__(self, endpoint: str, identity: bytes | None = None, max_message: int = DEFAULT_MAX_MESSAGE,
                 context=None, curve=None):
        self.context = context or zmq.Context.instance()
        sock = self.context.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.IMMEDIATE, 1)  # queue only on a live connection: a down server is seen
        sock.setsockopt(zmq.MAXMSGSIZE, WIRE_LIMIT_FACTOR * int(max_message))
        sock.setsockopt(zmq.RECONNECT_IVL, RECONNECT_IVL_MS)
        sock.setsockopt(zmq.RECONNECT_IVL_MAX, RECONNECT_IVL_MAX_MS)
        sock.setsockopt(zmq.SNDHWM, CLIENT_SEND_QUEUE)
        _heartbeats(sock)
        if "://[" in endpoint:  # tcp://[::1]:5555, tcp://[::]:5555 (only then: it changes how IPv4 binds are named)
            sock.setsockopt(zmq.IPV6, 1)
        if identity is not None:
            sock.setsockopt(zmq.IDENTITY, identity)
        self._monitor = None
        self.auth_refused = False  # the server refused this client's CURVE key (seen by ``refused``)
        if curve is not None:
            sock.curve_publickey, sock.curve_secretkey, sock.curve_serverkey = curve
            self._monitor = sock.get_monitor_socket(zmq.EVENT_HANDSHAKE_FAILED_AUTH)
        sock.connect(endpoint)
        self.endpoint = endpoint
        self.socket = sock
        self._poller = zmq.Poller()
        self._poller.register(sock, zmq.POLLIN)

    def send(self, data: bytes) -> bool:
        try:
            self.socket.send(data, flags=zmq.NOBLOCK)
            return True
        except zmq.ZMQError:
            return False

    def recv(self, timeout_ms: int):
        if not self._poller.poll(timeout_ms):
            return None
        frames = self.socket.recv_multipart(copy=True)
        return frames[0] if len(frames) == 1 else b"".join(frames)

    def refused(self) -> bool:
        """Whether the server has refused this client's CURVE key (a ZMTP handshake that failed
        authentication: the key is not in the server's authorized/), so far; never blocks."""
        if self._monitor is not None:
            while self._monitor.poll(0):
                self._monitor.recv_multipart()
                self.auth_refused = True
        return self.auth_refused

    def close(self):
        if self._monitor is not None:
            self.socket.disable_monitor()
            self._monitor.close(0)
        self.socket.close(0)
