"""Session state on disk (``uwb-ibe offboard serve --state-dir DIR``): nothing learned is lost.

One SQLite database, ``DIR/sessions.sqlite3`` (the standard library's ``sqlite3``; WAL journal,
``synchronous=FULL``), one row per session keyed by its token: the vehicle id, the CURVE key that
opened it (if any), when it was last used, and the state itself — the hello it was opened with,
the RLS filters' state (Φ, S, θ per anchor and profile), the lap index, the barometer offset and
the last bias_update — in the protocol's codec (msgpack, arrays as typed binary). The server
writes a session in one transaction after every update that learned something, before it
replies (``SessionStore.save``): a kill at any moment leaves the last committed state.

The store takes the database's lock for as long as it is open (``locking_mode=EXCLUSIVE``): a
second server on the same directory is refused at start with a ``StateError``. A row that does
not decode, lacks a field, holds an out-of-range value or was written for another format or
protocol version is refused with a ``StateError`` naming the session and the problem — never
silently reused; so is a directory of an earlier version's ``*.state`` files, a database file
that is not one or is damaged (truncated), and a ``sessions`` table of another layout.
"""
from __future__ import annotations

import math
import sqlite3
import time
from pathlib import Path

from uwb_ibe.protocol.codec import CodecError, decode, encode
from uwb_ibe.protocol.limits import MAX_ITERATION
from uwb_ibe.protocol.messages import PROTOCOL_VERSION, ProtocolError, validate, make_message

__all__ = ["STATE_FORMAT", "DATABASE", "StateError", "SessionStore"]

STATE_FORMAT = "uwb-ibe/session-state/2"
DATABASE = "sessions.sqlite3"

_REQUIRED = ("token", "vehicle", "hello", "iteration", "baro_offset", "filter", "last_update")
_COLUMNS = ("token", "vehicle", "owner", "last_seen", "state")


class StateError(ValueError):
    """A state directory or session that cannot be used (corrupt, incomplete, another version,
    locked by another server, not writable)."""


def _check_state(state, where: str) -> dict:
    """The state dict, checked field by field; StateError naming ``where`` and the field."""
    if not isinstance(state, dict):
        raise StateError(f"{where} does not hold a session state")
    if state.get("format") != STATE_FORMAT or state.get("protocol_version") != PROTOCOL_VERSION:
        raise StateError(f"{where} is {state.get('format')!r} for protocol version {state.get('protocol_version')!r}; "
                         f"this server reads {STATE_FORMAT!r} for version {PROTOCOL_VERSION}")
    missing = [k for k in _REQUIRED if k not in state]
    if missing:
        raise StateError(f"{where} lacks {', '.join(missing)}")
    it = state["iteration"]
    if not (isinstance(it, int) and not isinstance(it, bool) and 0 <= it <= MAX_ITERATION):
        raise StateError(f"{where}: iteration must be an integer in 0..{MAX_ITERATION}, got {it!r}")
    o = state["baro_offset"]
    if not (isinstance(o, (int, float)) and not isinstance(o, bool) and math.isfinite(o)):
        raise StateError(f"{where}: baro_offset must be a finite number, got {o!r}")
    if not isinstance(state["vehicle"], str) or not isinstance(state["token"], str):
        raise StateError(f"{where}: vehicle and token must be strings")
    for name, mtype in (("hello", "hello"), ("last_update", "bias_update")):
        if name == "last_update" and state[name] is None:
            continue
        if not isinstance(state[name], dict):
            raise StateError(f"{where}: {name} must be a {mtype} body, got {type(state[name]).__name__}")
        try:
            validate(make_message(mtype, "server" if mtype == "bias_update" else state["vehicle"], 1, state[name]))
        except ProtocolError as exc:
            raise StateError(f"{where}: {name} is not a valid {mtype} body: {exc.reason}") from None
    if state["last_update"] is None and it:
        raise StateError(f"{where}: iteration {it} without a last_update")
    if state["last_update"] is not None and state["last_update"]["iteration"] != it:
        raise StateError(f"{where}: last_update is for lap {state['last_update']['iteration']}, iteration is {it}")
    return state


class SessionStore:
    """The sessions of one ``--state-dir``: ``load()`` → {token: state}, ``save(state)``,
    ``delete(token)``, ``close()``. Opening it creates the directory and the database if needed,
    checks that they can be written, and takes the lock (StateError otherwise)."""

    def __init__(self, directory):
        self.directory = Path(directory)
        old = sorted(self.directory.glob("*.state")) if self.directory.is_dir() else []
        if old:
            raise StateError(f"{self.directory} holds {len(old)} session file(s) of an earlier version "
                             f"({old[0].name}, …) that no vehicle can resume (they have no session token); "
                             "move them away or use another --state-dir")
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            db = sqlite3.connect(self.directory / DATABASE, isolation_level=None, timeout=0)
        except (OSError, sqlite3.Error) as exc:
            raise StateError(f"cannot open the state directory {self.directory}: {exc}") from None
        try:
            db.execute("PRAGMA locking_mode=EXCLUSIVE")
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=FULL")
            db.execute("BEGIN EXCLUSIVE")  # takes the lock, held until close
            db.execute("CREATE TABLE IF NOT EXISTS sessions (token TEXT PRIMARY KEY, vehicle TEXT NOT NULL, "
                       "owner TEXT, last_seen REAL NOT NULL, state BLOB NOT NULL)")
            db.execute("COMMIT")
        except sqlite3.OperationalError as exc:
            db.close()
            if "locked" in str(exc):
                raise StateError(f"{self.directory / DATABASE} is in use by another server (one server per "
                                 "--state-dir)") from None
            raise StateError(f"cannot use the state directory {self.directory}: {exc}") from None
        except sqlite3.DatabaseError as exc:   # not a database, or a damaged one
            db.close()
            raise StateError(f"{self.directory / DATABASE} is not a usable session database ({exc}); move it "
                             "away or use another --state-dir") from None
        try:
            columns = [row[1] for row in db.execute("PRAGMA table_info(sessions)")]
        except sqlite3.DatabaseError as exc:
            db.close()
            raise StateError(f"{self.directory / DATABASE} cannot be read ({exc})") from None
        if columns != list(_COLUMNS):
            db.close()
            raise StateError(f"{self.directory / DATABASE} has a table 'sessions' of another layout (columns "
                             f"{', '.join(columns)}; this server writes {', '.join(_COLUMNS)}); move it away or use "
                             "another --state-dir")
        self.db = db

    def load(self) -> dict:
        """token → state (with ``last_seen``, s since the epoch) of every stored session."""
        out = {}
        try:
            rows = self.db.execute("SELECT token, vehicle, owner, last_seen, state FROM sessions ORDER BY token").fetchall()
        except sqlite3.DatabaseError as exc:
            raise StateError(f"{self.directory / DATABASE} cannot be read ({exc}); move it away or use another "
                             "--state-dir") from None
        for token, vehicle, owner, last_seen, blob in rows:
            where = f"session {token!r} (vehicle {vehicle!r}) in {self.directory / DATABASE}"
            if not (isinstance(last_seen, (int, float)) and math.isfinite(last_seen)):
                raise StateError(f"{where}: last_seen must be a finite time in seconds, got {last_seen!r}")
            if not isinstance(blob, bytes) or owner is not None and not isinstance(owner, str):
                raise StateError(f"{where}: state must be a blob and owner a key or empty")
            try:
                state = decode(bytes(blob))
            except CodecError as exc:
                raise StateError(f"{where} is corrupt ({exc}); delete it to start that vehicle afresh") from None
            state = _check_state(state, where)
            if state["token"] != token or state["vehicle"] != vehicle:
                raise StateError(f"{where} holds the state of session {state['token']!r} of {state['vehicle']!r}")
            out[token] = {**{k: v for k, v in state.items() if k not in ("format", "protocol_version")},
                          "owner": owner, "last_seen": float(last_seen)}
        return out

    def save(self, state: dict, last_seen: float | None = None) -> None:
        """Write one session's state in one transaction (committed when this returns)."""
        blob = encode({"format": STATE_FORMAT, "protocol_version": PROTOCOL_VERSION,
                       **{k: v for k, v in state.items() if k not in ("owner", "last_seen")}})
        try:
            self.db.execute("INSERT OR REPLACE INTO sessions VALUES (?, ?, ?, ?, ?)",
                            (state["token"], state["vehicle"], state.get("owner"),
                             time.time() if last_seen is None else last_seen, blob))
        except sqlite3.Error as exc:
            raise StateError(f"cannot write session {state['token']!r} to {self.directory / DATABASE}: {exc}") from None

    def delete(self, token: str) -> None:
        self.db.execute("DELETE FROM sessions WHERE token = ?", (token,))

    def close(self) -> None:
        self.db.close()
