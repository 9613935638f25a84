"""The vehicle's link to the offboard server (protocol/README.md, "Vehicle behaviour").

``LinkClient`` says ``hello``, sends each lap's ``iteration_log`` and turns ``bias_update``
bodies into ``uwb_ibe.protocol.bias.BiasProfiles``. It never stops the vehicle: if the server is slow or
gone it says so once, the vehicle flies on with the last θ, and the link keeps trying (a new
``hello`` at the next lap's end until a ``welcome`` arrives).

Timing modes (docs/architecture.md): in ``lockstep`` the caller waits at a lap's end in
``end_of_lap`` for θ(j) or ``timeout_s``; in ``realtime`` ``end_of_lap`` only sends and the caller
polls ``poll()`` every control step, applying θ when it arrives.
"""
from __future__ import annotations

import collections
import logging
import math
import time

import numpy as np

from uwb_ibe.protocol.bias import BiasProfiles, make_parametrization
from uwb_ibe.protocol.codec import CodecError, decode, encode
from uwb_ibe.protocol.frameworks import PROFILE_KINDS
from uwb_ibe.protocol.messages import ProtocolError, make_message, validate
from uwb_ibe.protocol.transport import ClientTransport

__all__ = ["LinkClient", "mask_profiles", "profiles_from_update"]

logger = logging.getLogger(__name__)

POLL_SLICE_MS = 200          # ms, longest single wait on the socket while a deadline runs
RETRY_PAUSE_S = 0.05         # s, pause before retrying a send that found no connection
LAP_END_CONNECT_S = 1.0      # s, longest hello at a lockstep lap end without a session
MAX_BACKOFF_S = 8.0          # s, realtime: the longest interval between re-sends
MAX_QUEUED_LAPS = 2          # realtime: the newest laps kept for a server that is away
ERROR_BACKOFF_S = 0.5        # s, first pause before re-sending a lap the server answered busy/internal
#: error codes after which re-sending the same lap may succeed (the server was full or failed);
#: after any other code the same bytes would be refused again, so the lap is given up
RETRYABLE_ERRORS = ("busy", "internal", "no_session")
SENT_MEMORY = 256            # requests remembered (seq → type, lap) to match the replies' re
MAX_MESSAGES_PER_POLL = 100  # messages one poll() reads at most: a flood cannot stall a control period


def mask_profiles(profiles: BiasProfiles, applies=PROFILE_KINDS) -> BiasProfiles:
    """The profiles as a framework applies them (``uwb_ibe.protocol.frameworks.Framework.applies``): a
    profile not applied is zeroed (the variance with its floor), so the estimator sees b̄ = 0
    (variance only, F-3) or σ² = 0 (mean only, F-4)."""
    mean, var, floor = profiles.theta_mean, profiles.theta_var, profiles.variance_floor
    if "mean" not in applies:
        mean = np.zeros_like(mean)
    if "variance" not in applies:
        var, floor = np.zeros_like(var), 0.0
    return BiasProfiles(profiles.parametrization, mean, var, variance_floor=floor)


def profiles_from_update(body: dict, path_length: float, applies=PROFILE_KINDS) -> BiasProfiles:
    """BiasProfiles from a bias_update (or welcome) body's θ fields, as the vehicle applies them
    (``mask_profiles``); the variance floor is the body's ``variance_floor`` (m², 0 if absent)."""
    param = make_parametrization(body["parametrization"], int(body["n_basis"]), path_length)
    return mask_profiles(BiasProfiles(param, np.asarray(body["theta_mean"], dtype=np.float64),
                                      np.asarray(body["theta_var"], dtype=np.float64),
                                      variance_floor=float(body.get("variance_floor", 0.0))), applies)


class LinkClient:
    """DEALER link of one vehicle.

    server: endpoint URL; vehicle: the vehicle/session id; hello_body: the ``hello`` body
    (framework, anchors, waypoints, parametrization, n_basis, tuning); timeout_s: how long a
    lockstep lap end waits for θ (and ``connect`` for the welcome). Notices go to the
    ``uwb_ibe.onboard.link`` logger: warnings when the server is away or answers with an error (each
    outage said once), info when it answers again or keeps θ.
    """

    def __init__(self, server: str, vehicle: str, hello_body: dict, timeout_s: float = 30.0,
                 mode: str = "lockstep", transport=None, resend_s: float = 5.0, curve=None):
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be lockstep or realtime, got {mode!r}")
        if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be a finite number of seconds > 0, got {timeout_s!r}")
        self.server = server
        self.vehicle = vehicle
        self.hello_body = hello_body
        self.timeout_s = float(timeout_s)
        self.mode = mode
        self.transport = transport or ClientTransport(server, curve=curve)
        self.seq = 0
        self.welcome = None
        self.degraded = False      # the last lap's update did not arrive in time
        self._warned = False
        self._pending = None       # (seq, iteration) of the log whose update we wait for
        self.last_iteration = 0    # iteration of the last θ received
        self.resend_s = float(resend_s)  # re-send an unanswered log this often (realtime: backoff from it)
        self._lost_session = False
        self.max_queued = MAX_QUEUED_LAPS
        self._queue = []
        self._next_try = 0.0
        self._backoff = self.resend_s
        self._asked_at = None
        self.token = None          # the welcome's session token (hello.resume, iteration_log.session)
        self._last_error = None    # code of the last error answering our pending request
        self._sent = collections.OrderedDict()  # seq → (type, lap) of the requests sent last (SENT_MEMORY)
        self._said = set()         # error notices already logged (each (code, reason) once)
        self.counters = {"sent_logs": 0, "updates": 0, "timeouts": 0, "errors": 0, "mismatched": 0, "invalid": 0}

    # ------------------------------------------------------------------ low level
    def _send(self, mtype: str, body: dict) -> int | None:
        self.seq += 1
        data = encode(make_message(mtype, self.vehicle, self.seq, body))
        if not self.transport.send(data):
            return None
        self._sent[self.seq] = (mtype, int(body.get("iteration", 0)))
        while len(self._sent) > SENT_MEMORY:
            self._sent.popitem(last=False)
        return self.seq

    def _fits(self, body: dict) -> bool:
        """Whether a bias_update's θ has this vehicle's parametrization, basis size and anchor
        count (its hello's): one that does not is dropped here, counted in
        ``counters['mismatched']`` and said once, and the link waits on for the lap's reply."""
        n_anchors = len(self.hello_body["anchors"])
        shape = (n_anchors, int(self.hello_body["n_basis"]))
        ok = (body.get("parametrization") == self.hello_body["parametrization"] and int(body["n_basis"]) == shape[1]
              and np.shape(body["theta_mean"]) == shape and np.shape(body["theta_var"]) == shape)
        if not ok:
            self.counters["mismatched"] += 1
            if self.counters["mismatched"] == 1:
                logger.warning("link: dropped a bias_update from %s whose θ (%s, n_basis %s, %s) does not fit this "
                               "vehicle (%s, %d anchors × %d)", self.server, body.get("parametrization"),
                               body.get("n_basis"), np.shape(body["theta_mean"]), self.hello_body["parametrization"],
                               *shape)
        return ok

    def _answers(self, msg: dict) -> bool:
        """Whether ``msg`` answers a request this link sent: a welcome or an error whose ``re`` is
        one of its requests, a bias_update whose ``re`` is one of its laps and whose lap is not
        older than that one. Any other reply (a server's mistake or a forgery) is dropped,
        counted in ``counters['mismatched']`` and said once."""
        sent = self._sent.get(msg.get("re"))
        ok = sent is not None and (
            msg["type"] == "error"
            or (msg["type"] == "welcome" and sent[0] == "hello")
            or (msg["type"] == "bias_update" and sent[0] == "iteration_log" and int(msg["body"]["iteration"]) >= sent[1]))
        if not ok:
            self.counters["mismatched"] += 1
            if self.counters["mismatched"] == 1:
                logger.warning("link: dropped a %s from %s that answers no request of this vehicle (re %r)",
                               msg["type"], self.server, msg.get("re"))
        return ok

    def _receive(self, timeout_ms: int):
        """One valid message or None (a corrupt reply is reported and dropped)."""
        data = self.transport.recv(timeout_ms)
        if data is None:
            return None
        try:
            return validate(decode(data))
        except (CodecError, ProtocolError) as exc:
            self.counters["errors"] += 1
            self.counters["invalid"] += 1
            # said once (the first, with its reason); a flood of them is counted, not logged
            (logger.warning if self.counters["invalid"] == 1 else logger.debug)(
                "link: dropped a reply from %s that does not fit the protocol: %s", self.server, exc)
            return None

    def _notice_down(self, what: str):
        if not self._warned:
            refused = getattr(self.transport, "refused", None)
            if refused is not None and refused():
                what += " — it refused this vehicle's CURVE key (not among its authorized/ keys)"
            logger.warning("link: server %s %s; flying on with the last θ (will keep trying)", self.server, what)
            self._warned = True

    def _notice_up(self):
        if self._warned:
            logger.info("link: server %s answered again", self.server)
            self._warned = False

    def _say_error(self, body: dict, what: str):
        """Log a server error once per (code, reason): a server refusing every lap the same way
        does not flood the log."""
        key = (body["code"], body["reason"])
        if key not in self._said:
            self._said.add(key)
            logger.warning("link: server answered %s with %s: %s", what, body["code"], body["reason"])

    def _hello(self) -> dict:
        """The hello body: the caller's, with ``resume`` once a welcome gave this flight a session."""
        return {**self.hello_body, "resume": self.token} if self.token else self.hello_body

    def _welcomed(self, body: dict):
        self.welcome = body
        self.token = body["session"]
        self.last_iteration = max(self.last_iteration, int(body["iteration"]))

    # ------------------------------------------------------------------ session
    def connect(self, timeout_s: float | None = None, refuse: bool = True):
        """Say hello and wait for the welcome; returns its body or None (server absent). A
        refusal (an error answering the hello, e.g. busy) raises ConnectionRefusedError if
        ``refuse`` (the flight's start), else is logged once and returns None (mid-flight: the
        vehicle flies on)."""
        timeout = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        seq = None
        while time.monotonic() < deadline:
            if seq is None:
                seq = self._send("hello", self._hello())
                if seq is None:
                    time.sleep(RETRY_PAUSE_S)
                    continue
            msg = self._receive(int(max(1, min(POLL_SLICE_MS, 1000 * (deadline - time.monotonic())))))
            if msg is None:
                continue
            if msg["type"] == "welcome" and msg.get("re") == seq:
                self._welcomed(msg["body"])
                self._notice_up()
                return self.welcome
            if msg["type"] == "error" and msg.get("re") == seq:
                self.counters["errors"] += 1
                if refuse:
                    raise ConnectionRefusedError(f"server refused hello: {msg['body']['code']}: {msg['body']['reason']}")
                self._say_error(msg["body"], "hello")
                self._last_error = msg["body"]["code"]
                return None
        self._notice_down(f"did not answer hello within {timeout:.1f} s")
        return None

    # ------------------------------------------------------------------ laps
    def end_of_lap(self, iteration: int, log: dict, baro_offset: float):
        """Send lap ``iteration``'s log. lockstep: wait for its bias_update and return its body
        (None after timeout_s); realtime: return None at once (see ``poll``).

        In lockstep the log is re-sent every ``resend_s`` until the update arrives (a server that
        was restarted answers a re-sent lap from its saved state, or learns it then), and after a
        ``no_session`` error (a server that lost the session) the link says hello again first."""
        body = {"iteration": int(iteration), "baro_offset": float(baro_offset), **log}
        if self.mode == "realtime":
            self._queue.append(body)
            del self._queue[:-self.max_queued]  # bounded: only the newest laps wait for a server
            self._pump(force=True)
            return None
        self._last_error = None
        if self.welcome is None:
            self.connect(timeout_s=min(self.timeout_s, LAP_END_CONNECT_S), refuse=False)
        deadline = time.monotonic() + self.timeout_s
        backoff = ERROR_BACKOFF_S
        while True:
            seq = self._send("iteration_log", {**body, "session": self.token}) if self.welcome is not None else None
            if seq is not None:
                self.counters["sent_logs"] += 1
                self._pending = (seq, int(iteration))
                resend_at = min(deadline, time.monotonic() + self.resend_s)
                while time.monotonic() < resend_at:
                    got = self.poll(timeout_ms=int(max(1, min(POLL_SLICE_MS, 1000 * (resend_at - time.monotonic())))))
                    if got is not None and int(got["iteration"]) >= int(iteration):
                        return got
                    if self._pending is None:  # answered with an error
                        break
            if self._last_error is not None and self._last_error not in RETRYABLE_ERRORS:
                break  # the same log would be refused the same way: give this lap up
            if time.monotonic() >= deadline:
                break
            if self._lost_session or self.welcome is None:
                self._lost_session = False
                self.welcome = None
                self._last_error = None
                self.connect(timeout_s=max(0.1, min(self.resend_s, deadline - time.monotonic())), refuse=False)
                if self._last_error is not None:  # the hello was refused (busy): back off before the next
                    if self._last_error not in RETRYABLE_ERRORS:
                        break
                    time.sleep(min(backoff, max(0.0, deadline - time.monotonic())))
                    backoff = min(2.0 * backoff, MAX_BACKOFF_S)
            elif self._last_error is not None:  # busy or internal: back off before the same lap again
                time.sleep(min(backoff, max(0.0, deadline - time.monotonic())))
                backoff = min(2.0 * backoff, MAX_BACKOFF_S)
            else:
                time.sleep(min(RETRY_PAUSE_S, max(0.0, deadline - time.monotonic())))
            self._last_error = None
        if self._last_error is None:
            self.counters["timeouts"] += 1
            self._notice_down(f"sent no θ for lap {iteration} within {self.timeout_s:.1f} s")
        self._last_error = None
        self.degraded = True
        self._pending = None
        return None

    # ------------------------------------------------------------------ realtime
    def start(self):
        """Realtime: say hello without waiting (the welcome is taken in ``poll``)."""
        self._pump(force=True)

    def _pump(self, force: bool = False):
        """Realtime, non-blocking: (re)send hello or the oldest queued log when due, with
        exponential backoff (``resend_s`` doubling up to MAX_BACKOFF_S) while nothing answers."""
        now = time.monotonic()
        if not force and now < self._next_try:
            return
        if self._asked_at is not None and now - self._asked_at > self.timeout_s:
            self._notice_down(f"has not answered for {self.timeout_s:.1f} s")
        if self.welcome is None:
            self._send("hello", self._hello())
        elif self._queue:
            seq = self._send("iteration_log", {**self._queue[0], "session": self.token})
            if seq is not None:
                self.counters["sent_logs"] += 1
                self._pending = (seq, int(self._queue[0]["iteration"]))
        else:
            self._backoff = self.resend_s
            self._asked_at = None
            return
        if self._asked_at is None:
            self._asked_at = now
        self._next_try = now + self._backoff
        self._backoff = min(2.0 * self._backoff, MAX_BACKOFF_S)

    def _answered(self):
        self._asked_at = None
        self._backoff = self.resend_s
        self._next_try = 0.0
        self._notice_up()

    def poll(self, timeout_ms: int = 0):
        """A bias_update body newer than the last θ, if one has arrived; else None. In realtime
        mode this also drives the link (hello, queued logs, backoff); it never blocks."""
        if self.mode == "realtime":
            self._pump()
        for _ in range(MAX_MESSAGES_PER_POLL):
            msg = self._receive(timeout_ms)
            if msg is None:
                return None
            timeout_ms = 0
            mtype, body = msg["type"], msg["body"]
            if mtype == "heartbeat":
                continue
            if mtype == "error" and msg.get("re") is None:   # a frame the server could not read (too large)
                self.counters["errors"] += 1
                self._say_error(body, "a request")
                continue
            if not self._answers(msg):
                continue
            if mtype == "bias_update" and body["status"] == "updated" and not self._fits(body):
                continue
            if mtype == "welcome":
                self._welcomed(body)
                if self.mode == "realtime":
                    self._answered()
                    self._pump(force=True)
                continue
            if mtype == "bias_update" and self.mode == "realtime":
                self._queue = [b for b in self._queue if int(b["iteration"]) > int(body["iteration"])]
                self._answered()
                if self._queue:
                    self._pump(force=True)
            if mtype == "bias_update":
                if int(body["iteration"]) <= self.last_iteration and body["status"] == "updated":
                    continue  # stale: a θ we already have
                if self._pending is not None and msg.get("re") == self._pending[0]:
                    self._pending = None
                self.last_iteration = max(self.last_iteration, int(body["iteration"]))
                self.counters["updates"] += 1
                self.degraded = False
                self._notice_up()
                if body["status"] == "kept":
                    logger.info("link: server kept θ for lap %s: %s", body["iteration"], body.get("reason", ""))
                return body
            if mtype == "error":
                self.counters["errors"] += 1
                if body["code"] == "no_session":
                    self._lost_session = True  # the server forgot us: hello again, then re-send
                    if self.mode == "realtime":
                        self.welcome = None
                        self._pump(force=True)
                else:
                    self._say_error(body, "a request")
                if self._pending is not None and msg.get("re") == self._pending[0]:
                    self._last_error = body["code"]
                    if self.mode == "realtime" and body["code"] not in RETRYABLE_ERRORS and self._queue:
                        self._queue.pop(0)  # refused as it is: give this lap up, go on with the next
                        self._last_error = None
                    self._pending = None
                    return None
        return None   # more messages wait: the next poll reads them

    def close(self):
        self.transport.close()
