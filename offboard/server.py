"""The offboard server: one ROUTER socket, one session per vehicle (protocol/README.md).

Every frame gets exactly one reply (or none if the peer is gone): ``welcome`` for ``hello``,
``bias_update`` for ``iteration_log``, ``heartbeat`` for ``heartbeat``, and ``error`` (a code and a
reason) for anything that does not fit. Nothing a peer sends can stop the server: a bad frame is
answered and forgotten, a failing pipeline is an ``internal`` error for that message only.
"""
from __future__ import annotations

import logging
import threading
import time

from offboard.session import Session
from offboard.state import StateError, load_states, save_state
from protocol.codec import CodecError, decode, encode
from protocol.messages import ProtocolError, make_message, validate
from protocol.transport import DEFAULT_MAX_MESSAGE, ServerTransport

__all__ = ["OffboardServer"]

SERVER_ID = "server"

logger = logging.getLogger(__name__)


class OffboardServer:
    """Serves vehicles on ``endpoint`` (tcp://127.0.0.1:5555 by default in the CLI).

    ``handle(frames)`` → reply bytes (the whole protocol logic, testable without sockets);
    ``serve(stop)`` runs the socket loop until ``stop`` (a threading.Event) is set.
    """

    def __init__(self, endpoint: str = "tcp://127.0.0.1:5555", max_message: int = DEFAULT_MAX_MESSAGE,
                 transport=None, state_dir=None, curve=None, max_sessions: int = 256):
        self.max_message = int(max_message)
        self.max_sessions = int(max_sessions)
        self.state_dir = state_dir
        self.sessions: dict[str, Session] = {}
        if state_dir is not None:
            # refuse to start on a corrupt or foreign state file (StateError) before binding
            for vehicle, state in load_states(state_dir).items():
                try:
                    self.sessions[vehicle] = Session.from_state(state)
                except (ValueError, KeyError, ProtocolError) as exc:
                    raise StateError(f"state of vehicle {vehicle!r} in {state_dir} does not fit its hello: {exc}") from None
                logger.info("session %r: loaded from %s at iteration %d", vehicle, state_dir, self.sessions[vehicle].iteration)
        self.transport = transport or ServerTransport(endpoint, max_message=self.max_message, curve=curve)
        self.endpoint = self.transport.endpoint
        self.counters = {"frames": 0, "errors": 0, "updates": 0}
        self._seq = 0

    # ------------------------------------------------------------------ protocol logic
    def _error(self, code: str, reason: str, vehicle: str = "?", re: int | None = None) -> bytes:
        self.counters["errors"] += 1
        self._seq += 1
        return encode(make_message("error", vehicle, self._seq, {"code": code, "reason": reason}, re=re))

    def handle(self, frames: list) -> bytes:
        """One request (the frames after the routing identity) → the encoded reply."""
        self.counters["frames"] += 1
        if len(frames) != 1:
            return self._error("bad_encoding", f"a message is exactly one frame, got {len(frames)}")
        frame = frames[0]
        if len(frame) > self.max_message:
            return self._error("too_large", f"frame of {len(frame)} bytes exceeds the limit of {self.max_message}")
        try:
            msg = decode(frame)
        except CodecError as exc:
            return self._error("bad_encoding", str(exc))
        vehicle = msg.get("vehicle") if isinstance(msg, dict) and isinstance(msg.get("vehicle"), str) else "?"
        seq = msg.get("seq") if isinstance(msg, dict) and isinstance(msg.get("seq"), int) else None
        try:
            validate(msg)
            return self._dispatch(msg)
        except ProtocolError as exc:
            return self._error(exc.code, exc.reason, vehicle, seq)
        except Exception as exc:  # noqa: BLE001 - the server must survive any handler failure
            logger.error("internal error handling %r from %r: %r", msg.get("type"), vehicle, exc)
            return self._error("internal", f"{type(exc).__name__}: {exc}", vehicle, seq)

    def _dispatch(self, msg: dict) -> bytes:
        mtype, vehicle, seq, body = msg["type"], msg["vehicle"], msg["seq"], msg["body"]
        if mtype == "hello":
            session = self.sessions.get(vehicle)
            if session is None or session.framework != body["framework"] or not _same_geometry(session, body):
                if session is None and len(self.sessions) >= self.max_sessions:
                    raise ProtocolError("busy", f"the server already serves its maximum of {self.max_sessions} sessions")
                session = Session(vehicle, body)
                self.sessions[vehicle] = session
                logger.info("session %r: new, framework %s, %d anchors", vehicle, session.framework, session.n_anchors)
            else:
                logger.info("session %r: resumed at iteration %d", vehicle, session.iteration)
            return encode(make_message("welcome", SERVER_ID, session.next_seq(), session.welcome_body(), re=seq))
        if mtype == "heartbeat":
            self._seq += 1
            return encode(make_message("heartbeat", SERVER_ID, self._seq, {"time": time.time()}, re=seq))
        if mtype == "iteration_log":
            session = self.sessions.get(vehicle)
            if session is None:
                raise ProtocolError("no_session", f"vehicle {vehicle!r} sent an iteration_log before hello")
            body_out = session.process(body)
            if self.state_dir is not None:
                save_state(self.state_dir, session.to_state())  # before the reply: a lost reply loses nothing
            self.counters["updates"] += 1
            status = body_out["status"]
            logger.info("session %r: lap %d %s", vehicle, body_out["iteration"], status
                        + (f" ({body_out['reason']})" if status == "kept" else
                           f" in {body_out.get('timings', {}).get('total', 0.0):.3f} s"))
            return encode(make_message("bias_update", SERVER_ID, session.next_seq(), body_out, re=seq))
        raise ProtocolError("unexpected_type", f"the server does not accept {mtype!r} messages")

    # ------------------------------------------------------------------ socket loop
    def serve(self, stop: threading.Event | None = None, poll_ms: int = 100):
        """Receive and answer until ``stop`` is set (forever if None)."""
        stop = stop or threading.Event()
        while not stop.is_set():
            got = self.transport.recv(poll_ms)
            if got is None:
                continue
            identity, frames = got
            reply = self.handle(frames)
            if reply is not None:
                self.transport.send(identity, reply)

    def close(self):
        self.transport.close()


def _same_geometry(session: Session, hello: dict) -> bool:
    import numpy as np

    return (session.anchors.shape == hello["anchors"].shape and np.array_equal(session.anchors, hello["anchors"])
            and np.array_equal(session.path.waypoints, hello["waypoints"])
            and session.parametrization.kind == hello["parametrization"]
            and session.parametrization.n_basis == hello["n_basis"])
