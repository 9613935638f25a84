"""The offboard server: one ROUTER socket, one session per vehicle (protocol/README.md).

Every frame gets exactly one reply (or none if the peer is gone): ``welcome`` for ``hello``,
``bias_update`` for ``iteration_log``, ``heartbeat`` for ``heartbeat``, and ``error`` (a code and a
reason) for anything that does not fit. Nothing a peer sends can stop the server: a bad frame is
answered and forgotten, a failing pipeline is an ``internal`` error for that message only.

Binding needs none of the lap pipeline (``uwb_ibe.offboard.session`` and the numba and scipy it brings):
it is imported where a session is first made, and in a thread by ``serve`` as it starts, so a
server listens, and answers heartbeats and bad frames, before paying for it.
"""
from __future__ import annotations

import collections
import importlib
import logging
import threading
import time
from typing import TYPE_CHECKING

from uwb_ibe.offboard.state import SessionStore, StateError
from uwb_ibe.protocol.codec import CodecError, decode, encode
from uwb_ibe.protocol.messages import ProtocolError, make_message, validate
from uwb_ibe.protocol.transport import DEFAULT_MAX_MESSAGE, ServerTransport

if TYPE_CHECKING:
    from uwb_ibe.offboard.session import Session

__all__ = ["OffboardServer", "DEFAULT_SESSION_EXPIRY_S"]

SERVER_ID = "server"
DEFAULT_SESSION_EXPIRY_S = 24 * 3600.0  # s a session may stay idle before the server forgets it
DEFAULT_MAX_QUEUED_BYTES = 256 * 1024 * 1024  # bytes of lap logs waiting for a worker, all sessions together
IN_FLIGHT_POLL_MS = 5  # ms, the longest a finished lap waits for the socket loop to send its reply
UNLEARNED_GRACE_S = 120.0  # s a session that never learned is kept, however full the server, after its last message
STOP_LINGER_MS = 1000  # ms the replies sent as the server stops may take to leave
STOP_DRAIN_MS = 50     # ms of quiet after which a stopping server has read every request in its socket

logger = logging.getLogger(__name__)


class OffboardServer:
    """Serves vehicles on ``endpoint`` (tcp://127.0.0.1:5555 by default in the CLI).

    ``handle(frames, peer)`` → reply bytes (the whole protocol logic, testable without sockets;
    ``peer`` is the CURVE public key of the sender, None without CURVE); ``serve(stop)`` runs the
    socket loop until ``stop`` (a threading.Event) is set.

    Sessions are keyed by the token their welcome hands out (protocol/README.md §6): a hello
    without ``resume`` opens a new one, a lap is taken only with its session's token and, under
    CURVE, only from the key that opened the session. A session idle for ``session_expiry_s`` is
    forgotten (and deleted from the state directory); when the server holds ``max_sessions``, a
    new one takes the place of the longest-idle session that never learned a lap and has been
    idle for ``UNLEARNED_GRACE_S``, else ``busy``.

    ``workers`` > 0: ``serve`` solves laps in that many worker processes (``uwb_ibe.offboard.workers``),
    so heartbeats, hellos and other vehicles are answered while a lap is solved; laps of one
    session in order, one at a time; an idle worker takes the waiting lap of the vehicle served
    longest ago (round robin over vehicle ids); a worker that dies fails its own lap only; at
    most ``max_queued_bytes`` of lap logs waiting (a lap beyond is answered ``busy``). 0: every lap is solved in the socket loop (``handle``).
    """

    def __init__(self, endpoint: str = "tcp://127.0.0.1:5555", max_message: int = DEFAULT_MAX_MESSAGE,
                 transport=None, state_dir=None, curve=None, max_sessions: int = 256,
                 session_expiry_s: float = DEFAULT_SESSION_EXPIRY_S, workers: int = 0,
                 max_queued_bytes: int = DEFAULT_MAX_QUEUED_BYTES, vehicle_keys: dict | None = None):
        self.vehicle_keys = dict(vehicle_keys or {})   # CURVE key (Z85) → the one vehicle id it may speak as
        self._bound_ids = set(self.vehicle_keys.values())
        self.max_message = int(max_message)
        self.workers = int(workers)
        self.max_queued_bytes = int(max_queued_bytes)
        self.pool = None
        self._waiting: dict = {}   # token → deque of queued laps (dicts: identity, seq, vehicle, body, nbytes, askers)
        self._inflight: dict = {}  # token → (future, lap, the worker's slot)
        self._served: dict = {}    # vehicle id → the turn it was last given a worker
        self._turn = 0             # counts arrivals and turns (their order)
        self.queued_bytes = 0
        self.max_sessions = int(max_sessions)
        self.session_expiry_s = float(session_expiry_s)
        self.state_dir = state_dir
        self.sessions: dict[str, Session] = {}  # token → session
        self.store = None
        if state_dir is not None:
            # refuse to start on a locked, unwritable or corrupt state directory before binding
            self.store = SessionStore(state_dir)
            try:
                from uwb_ibe.offboard.session import Session

                for token, state in self.store.load().items():
                    try:
                        self.sessions[token] = Session.from_state(state)
                    except (ValueError, KeyError, ProtocolError) as exc:
                        raise StateError(f"state of session {token!r} (vehicle {state['vehicle']!r}) in {state_dir} "
                                         f"does not fit its hello: {exc}") from None
                    logger.info("session %r: loaded from %s at iteration %d", state["vehicle"], state_dir,
                                self.sessions[token].iteration)
                self._expire(time.time())
            except StateError:
                self.store.close()
                raise
        try:
            self.transport = transport or ServerTransport(endpoint, max_message=self.max_message, curve=curve)
        except BaseException:
            if self.store is not None:
                self.store.close()
            raise
        self.endpoint = self.transport.endpoint
        if self.workers > 0:
            from uwb_ibe.offboard.workers import LapPool

            self.pool = LapPool(self.workers)
        self.counters = {"frames": 0, "errors": 0, "updates": 0}
        self._linger_ms = 0   # how long close() lets the replies already sent leave
        self._seq = 0
        self._swept = time.monotonic()

    # ------------------------------------------------------------------ sessions
    def _expire(self, now: float) -> None:
        """Forget the sessions idle for longer than session_expiry_s (and their stored state)."""
        for token, session in list(self.sessions.items()):
            if now - session.last_seen > self.session_expiry_s:
                del self.sessions[token]
                if self.store is not None:
                    self.store.delete(token)
                logger.info("session %r: expired after %.0f s idle", session.vehicle, now - session.last_seen)

    def _make_room(self, vehicle: str, owner) -> None:
        """Before a new session: under CURVE, the earlier session of a vehicle whose key is bound
        to it is replaced (the same vehicle starting a new flight; a fleet key proves no more
        than membership, so its sessions are never replaced — two flights with one id each keep
        their own); when full, the longest-idle session
        that never learned a lap, has none waiting and has been idle for ``UNLEARNED_GRACE_S``
        gives way (a vehicle flying its first lap is never evicted by a flood of hellos); else
        ProtocolError busy."""
        if owner is not None and self.vehicle_keys.get(owner) == vehicle:
            for token, s in list(self.sessions.items()):
                if s.vehicle == vehicle and s.owner == owner:
                    del self.sessions[token]
                    if self.store is not None:
                        self.store.delete(token)
        if len(self.sessions) < self.max_sessions:
            return
        now = time.time()
        idle = [s for s in self.sessions.values() if s.iteration == 0 and now - s.last_seen >= UNLEARNED_GRACE_S
                and s.token not in self._waiting and s.token not in self._inflight]
        if not idle:
            raise ProtocolError("busy", f"the server already serves its maximum of {self.max_sessions} sessions")
        victim = min(idle, key=lambda s: s.last_seen)
        del self.sessions[victim.token]
        logger.info("session %r: dropped (never learned a lap) to make room", victim.vehicle)

    @staticmethod
    def _restored(state: dict, session: Session) -> Session:
        """A session rebuilt from ``state`` (``Session.to_state``), with the live session's
        last use and message counter."""
        from uwb_ibe.offboard.session import Session

        restored = Session.from_state(state)
        restored.last_seen, restored.seq = session.last_seen, session.seq
        return restored

    def _session_of(self, token, vehicle: str, owner):
        """The session with ``token`` if it belongs to ``vehicle`` and ``owner``, else None."""
        session = self.sessions.get(token) if isinstance(token, str) else None
        if session is None or session.vehicle != vehicle or session.owner != owner:
            return None
        return session

    # ------------------------------------------------------------------ protocol logic
    def _error(self, code: str, reason: str, vehicle: str = "?", re: int | None = None) -> bytes:
        self.counters["errors"] += 1
        self._seq += 1
        return encode(make_message("error", vehicle, self._seq, {"code": code, "reason": reason}, re=re))

    def handle(self, frames: list, peer: str | None = None, identity: bytes | None = None) -> bytes | None:
        """One request (the frames after the routing identity) → the encoded reply; None when a
        lap went to the worker pool (only with ``identity``: its reply is sent when it is done)."""
        self.counters["frames"] += 1
        now = time.monotonic()
        if now - self._swept > 1.0:
            self._swept = now
            self._expire(time.time())
        if len(frames) != 1:
            return self._error("bad_encoding", f"a message is exactly one frame, got {len(frames)}")
        frame = frames[0]
        if len(frame) > self.max_message:
            return self._error("too_large", f"frame of {len(frame)} bytes exceeds the limit of {self.max_message}")
        try:
            msg = decode(frame)
        except CodecError as exc:
            return self._error("bad_encoding", str(exc))
        vehicle, seq = _reply_address(msg)
        try:
            validate(msg)
            return self._dispatch(msg, peer, identity, len(frame))
        except ProtocolError as exc:
            return self._error(exc.code, exc.reason, vehicle, seq)
        except StateError as exc:
            logger.error("state directory: %s", exc)
            return self._error("internal", f"the server could not save the session: {exc}", vehicle, seq)
        except Exception as exc:  # noqa: BLE001 - the server must survive any handler failure
            logger.error("internal error handling %r from %r: %r", msg.get("type"), vehicle, exc)
            return self._error("internal", f"{type(exc).__name__}: {exc}", vehicle, seq)

    def _check_key(self, vehicle: str, peer) -> None:
        """Under CURVE with keys bound to vehicles: ProtocolError forbidden for a key bound to
        another vehicle id, or for an id bound to another key than the sender's."""
        bound = self.vehicle_keys.get(peer)
        if bound is not None and bound != vehicle:
            raise ProtocolError("forbidden", f"this CURVE key is bound to vehicle {bound!r}, not {vehicle!r}")
        if bound is None and vehicle in self._bound_ids:
            raise ProtocolError("forbidden", f"vehicle id {vehicle!r} is bound to another CURVE key than this one")

    def _dispatch(self, msg: dict, peer, identity=None, nbytes: int = 0) -> bytes | None:
        mtype, vehicle, seq, body = msg["type"], msg["vehicle"], msg["seq"], msg["body"]
        if mtype in ("hello", "iteration_log") and self.vehicle_keys:
            self._check_key(vehicle, peer)
        if mtype == "hello":
            session = self._session_of(body.get("resume"), vehicle, peer)
            if session is not None and not (session.framework == body["framework"] and _same_geometry(session, body)
                                            and session.hello.get("tuning") == body.get("tuning")):
                logger.info("session %r: hello with another framework, geometry or tuning: a new session", vehicle)
                session = None
            if session is None:
                from uwb_ibe.offboard.session import Session

                new = Session(vehicle, body, owner=peer)  # validates the tuning before making room
                self._make_room(vehicle, peer)
                session = self.sessions[new.token] = new
                logger.info("session %r: new, framework %s, %d anchors", vehicle, session.framework, session.n_anchors)
            else:
                logger.info("session %r: resumed at iteration %d", vehicle, session.iteration)
            session.last_seen = time.time()
            return encode(make_message("welcome", SERVER_ID, session.next_seq(), session.welcome_body(), re=seq))
        if mtype == "heartbeat":
            self._seq += 1
            return encode(make_message("heartbeat", SERVER_ID, self._seq, {"time": time.time()}, re=seq))
        if mtype == "iteration_log":
            session = self._session_of(body.get("session"), vehicle, peer)
            if session is None:
                raise ProtocolError("no_session", f"vehicle {vehicle!r} has no session with that token on this server "
                                                  "(say hello, then send the welcome's session token)")
            session.last_seen = time.time()
            resent = session.last_update is not None and int(body["iteration"]) <= session.iteration
            if self.pool is not None and identity is not None and not resent:
                session.check_limits(body)  # bad_field now, not from a worker
                self._enqueue(session, {"identity": identity, "seq": seq, "vehicle": vehicle, "body": body,
                                        "nbytes": nbytes})
                return None
            before = session.to_state() if self.store is not None and not resent else None
            body_out = session.process(body)
            if before is not None and session.iteration > 0:
                try:   # before the reply: a lost reply loses nothing
                    self.store.save(session.to_state(), session.last_seen)
                except StateError:
                    # not stored, so not learned: the session goes back to its state before the
                    # lap, and the lap's re-send is solved (and saved) again, never answered
                    # "updated" from memory
                    self.sessions[session.token] = self._restored(before, session)
                    raise
            self.counters["updates"] += 1
            status = body_out["status"]
            logger.info("session %r: lap %d %s", vehicle, int(body["iteration"]),
                        f"re-sent, answered with lap {body_out['iteration']}'s update" if resent else status
                        + (f" ({body_out['reason']})" if status == "kept" else
                           f" in {body_out.get('timings', {}).get('total', 0.0):.3f} s"))
            return encode(make_message("bias_update", SERVER_ID, session.next_seq(), body_out, re=seq))
        raise ProtocolError("unexpected_type", f"the server does not accept {mtype!r} messages")

    # ------------------------------------------------------------------ the worker pool
    def _enqueue(self, session: Session, lap: dict) -> None:
        """Queue a lap for the pool: the same lap again (a re-send while it waits or is solved)
        joins it and is answered with it; over the byte bound it is ProtocolError busy."""
        j = int(lap["body"]["iteration"])
        queued = list(self._waiting.get(session.token, ()))
        if session.token in self._inflight:
            queued.append(self._inflight[session.token][1])
        for other in queued:
            if int(other["body"]["iteration"]) == j:
                other["askers"].append((lap["identity"], lap["seq"]))
                return
        if self.queued_bytes + lap["nbytes"] > self.max_queued_bytes:
            raise ProtocolError("busy", f"the server's lap queue is full ({self.queued_bytes} bytes waiting, at most "
                                        f"{self.max_queued_bytes}): send the lap again later")
        lap["askers"] = [(lap["identity"], lap["seq"])]
        self._turn += 1
        lap["arrival"] = self._turn
        self.queued_bytes += lap["nbytes"]
        self._waiting.setdefault(session.token, collections.deque()).append(lap)
        self._start_waiting()

    def _start_waiting(self) -> None:
        """Hand queued laps to the idle workers: of the sessions with a lap waiting and none
        being solved, the one whose vehicle was served longest ago goes first (round robin over
        the vehicle ids, so one vehicle's backlog delays another's lap by one lap solve at most),
        its oldest lap first. Laps that need no worker (their session expired, or they became
        a re-send while they waited) are answered on the way."""
        while self._waiting:
            ready = [t for t in self._waiting if t not in self._inflight]
            if not ready:
                return
            for token in ready:   # the laps answered without a worker
                waiting, session = self._waiting[token], self.sessions.get(token)
                while waiting and (session is None or (session.last_update is not None and
                                                       int(waiting[0]["body"]["iteration"]) <= session.iteration)):
                    lap = waiting.popleft()
                    self.queued_bytes -= lap["nbytes"]
                    self._reply_all(lap, self._error("no_session", "the session expired", lap["vehicle"], lap["seq"])
                                    if session is None else
                                    encode(make_message("bias_update", SERVER_ID, session.next_seq(),
                                                        session.last_update, re=lap["seq"])))
                if not waiting:
                    del self._waiting[token]
            ready = [t for t in ready if t in self._waiting]
            if not ready or self.pool.idle() is None:
                return
            token = min(ready, key=lambda t: (self._served.get(self.sessions[t].vehicle, -1),
                                              self._waiting[t][0]["arrival"]))
            lap = self._waiting[token].popleft()
            if not self._waiting[token]:
                del self._waiting[token]
            session = self.sessions[token]
            self._turn += 1
            self._served[session.vehicle] = self._turn
            future, slot = self.pool.submit(session.to_state(), lap["body"])
            self._inflight[token] = (future, lap, slot)

    def _reply_all(self, lap: dict, reply: bytes) -> None:
        for identity, _ in lap["askers"]:
            self.transport.send(identity, reply)

    def _collect(self) -> None:
        """Take the laps the pool has finished: the session's new state (saved before the
        reply), the bias_update to everyone who sent the lap, the session's next lap started."""
        from concurrent.futures.process import BrokenProcessPool

        for token, (future, lap, slot) in list(self._inflight.items()):
            if not future.done():
                continue
            del self._inflight[token]
            self.queued_bytes -= lap["nbytes"]
            vehicle, j = lap["vehicle"], int(lap["body"]["iteration"])
            try:
                state, body_out = future.result()
            except Exception as exc:  # noqa: BLE001 - a failed lap is an error reply, never a stopped server
                logger.error("internal error solving lap %d of %r: %r", j, vehicle, exc)
                broken = isinstance(exc, BrokenProcessPool)
                if broken:
                    logger.error("the worker solving lap %d of %r died: starting that worker again", j, vehicle)
                self.pool.release(slot, broken=broken)
                for identity, seq in lap["askers"]:
                    self.transport.send(identity, self._error("internal", f"{type(exc).__name__}: {exc}", vehicle, seq))
                continue
            self.pool.release(slot)
            session = self.sessions.get(token)
            if session is not None:
                updated = self._restored(state, session)
                try:   # stored first: a session that is not on disk has not learned the lap
                    if self.store is not None and updated.iteration > 0:
                        self.store.save(updated.to_state(), updated.last_seen)
                    self.sessions[token] = session = updated
                except StateError as exc:
                    logger.error("state directory: %s", exc)
                    for identity, seq in lap["askers"]:
                        self.transport.send(identity, self._error(
                            "internal", f"the server could not save the session: {exc}", vehicle, seq))
                    continue
            self.counters["updates"] += 1
            status = body_out["status"]
            logger.info("session %r: lap %d %s", vehicle, j, status + (
                f" ({body_out['reason']})" if status == "kept" else
                f" in {body_out.get('timings', {}).get('total', 0.0):.3f} s"))
            for identity, seq in lap["askers"]:
                seq_out = session.next_seq() if session is not None else 0
                self.transport.send(identity, encode(make_message("bias_update", SERVER_ID, seq_out, body_out, re=seq)))
        self._start_waiting()

    # ------------------------------------------------------------------ socket loop
    def serve(self, stop: threading.Event | None = None, poll_ms: int = 100):
        """Receive and answer until ``stop`` is set (forever if None). The lap pipeline is imported
        in a thread meanwhile: heartbeats and bad frames are answered at once, and a hello or a
        lap that needs the pipeline waits on the import."""
        threading.Thread(target=importlib.import_module, args=("uwb_ibe.offboard.session",), daemon=True,
                         name="import-pipeline").start()
        stop = stop or threading.Event()
        while not stop.is_set():
            got = self.transport.recv(IN_FLIGHT_POLL_MS if self._inflight else poll_ms)
            if got is not None:
                identity, frames, peer = got
                reply = self.handle(frames, peer, identity if self.pool is not None else None)
                if reply is not None:
                    self.transport.send(identity, reply)
            if self._inflight:
                self._collect()
        self._refuse_pending()

    def _refuse_pending(self) -> None:
        """As the server stops: every lap waiting for or in a worker, or still in the socket
        (read until nothing more arrives for ``STOP_DRAIN_MS``, at most ``STOP_LINGER_MS``), is
        answered ``busy`` (the vehicle sends it again, to this server restarted or another),
        never left unanswered nor solved after the vehicle stopped waiting; other requests still
        in the socket are answered as always; what was stored stays stored."""
        laps = [lap for _, lap, _ in self._inflight.values()] + [lap for q in self._waiting.values() for lap in q]
        deadline = time.monotonic() + STOP_LINGER_MS / 1000
        while time.monotonic() < deadline:
            got = self.transport.recv(STOP_DRAIN_MS)
            if got is None:
                break
            identity, frames, peer = got
            try:
                msg = decode(frames[0]) if len(frames) == 1 else None
            except CodecError:
                msg = None
            if isinstance(msg, dict) and msg.get("type") == "iteration_log":
                vehicle, seq = _reply_address(msg)
                laps.append({"askers": [(identity, seq)], "vehicle": vehicle, "seq": seq})
                continue
            reply = self.handle(frames, peer, None)
            if reply is not None:
                self.transport.send(identity, reply)
        for lap in laps:
            for identity, seq in lap["askers"]:
                self.transport.send(identity, self._error("busy", "the server is stopping: send the lap again",
                                                          lap["vehicle"], seq))
        if laps:
            logger.info("stopping: %d lap(s) not solved, answered busy", len(laps))
            self._linger_ms = STOP_LINGER_MS
        self._inflight.clear()
        self._waiting.clear()
        self.queued_bytes = 0

    def close(self):
        if self.pool is not None:
            self.pool.close()
            self.pool = None
        self.transport.close(self._linger_ms)
        if self.store is not None:
            self.store.close()
            self.store = None


def _reply_address(msg) -> tuple:
    """(vehicle, seq) an error reply to the decoded ``msg`` may carry: its vehicle id where it is
    a valid one (1–128 characters) else "?", its seq where it is a 64-bit integer else None."""
    vehicle = msg.get("vehicle") if isinstance(msg, dict) else None
    vehicle = vehicle if isinstance(vehicle, str) and 0 < len(vehicle) <= 128 else "?"
    seq = msg.get("seq") if isinstance(msg, dict) else None
    seq = seq if isinstance(seq, int) and not isinstance(seq, bool) and -2 ** 63 <= seq < 2 ** 63 else None
    return vehicle, seq


def _same_geometry(session: Session, hello: dict) -> bool:
    import numpy as np

    return (session.anchors.shape == hello["anchors"].shape and np.array_equal(session.anchors, hello["anchors"])
            and np.array_equal(session.path.waypoints, hello["waypoints"])
            and session.parametrization.kind == hello["parametrization"]
            and session.parametrization.n_basis == hello["n_basis"])
