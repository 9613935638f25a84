"""``uwb-ibe offboard serve``: an ``uwb_ibe.offboard.server.OffboardServer`` started from the command's
settings and served until SIGTERM or Ctrl-C."""
from __future__ import annotations

__all__ = ["ServeError", "start_server", "serve_until_stopped"]


class ServeError(ValueError):
    """The server could not start: unusable CURVE keys, an endpoint it cannot bind, a state
    directory it cannot use. The message says which."""


def start_server(bind: str, *, max_message: int, state_dir=None, curve_keys=None, max_sessions: int = 256,
                 session_expiry_s: float = 24 * 3600.0, workers: int | None = None) -> tuple:
    """(server, authenticator) of an ``OffboardServer`` bound to the ZeroMQ endpoint ``bind``.

    max_message: the largest accepted frame, bytes; state_dir: the directory of its sessions'
    store (None: kept in memory only); curve_keys: the directory of the server key pair and the
    accepted vehicle public keys (``uwb_ibe.protocol.transport.server_curve``; None: no CURVE, and the
    authenticator returned is None); max_sessions, session_expiry_s: the sessions held at once
    and the idle seconds before one is forgotten; workers: the processes solving laps (0: in the
    socket loop) [default: the cores, ``uwb_ibe.offboard.workers.default_workers``]. ServeError if it
    cannot start.
    """
    import zmq

    from uwb_ibe.offboard.server import OffboardServer
    from uwb_ibe.offboard.state import StateError
    from uwb_ibe.offboard.workers import default_workers
    from uwb_ibe.protocol.transport import CurveKeyError, server_curve, vehicle_key_bindings

    auth = curve = None
    bindings = {}
    try:
        if curve_keys is not None:
            bindings = vehicle_key_bindings(curve_keys)
            auth, curve = server_curve(curve_keys)
        server = OffboardServer(bind, max_message=max_message, state_dir=state_dir, curve=curve,
                                max_sessions=max_sessions, session_expiry_s=session_expiry_s,
                                workers=default_workers() if workers is None else workers, vehicle_keys=bindings)
    except (CurveKeyError, StateError) as exc:
        raise ServeError(str(exc)) from None
    except zmq.ZMQError as exc:
        raise ServeError(f"cannot bind {bind}: {exc}") from None
    return server, auth


def serve_until_stopped(server, auth=None, on_listening=None) -> None:
    """Serve ``server`` until SIGTERM or KeyboardInterrupt, then close it and stop ``auth`` (the
    authenticator ``start_server`` returned, or None).

    The SIGTERM handler is installed here (call it from the main thread), before
    ``on_listening(endpoint)`` is called: a caller that reports the endpoint there may be sent
    SIGTERM as soon as it is read.
    """
    import signal
    import threading

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if on_listening is not None:
        on_listening(server.endpoint)
    try:
        server.serve(stop)
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
        if auth is not None:
            auth.stop()
        # the process ends here: the replies sent as it stopped leave first (the lingering
        # sockets' at most STOP_LINGER_MS), then the context is gone
        import zmq

        from uwb_ibe.offboard.server import STOP_LINGER_MS

        zmq.Context.instance().destroy(linger=STOP_LINGER_MS)
