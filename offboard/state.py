"""Session state on disk (``uwb-ibe offboard serve --state-dir DIR``): nothing learned is lost.

After every update the server writes the vehicle's session — the hello it was opened with, the
RLS filters' state (Φ, S, θ per anchor and profile), the lap index, the barometer offset and the
last bias_update — to ``DIR/<vehicle>.state`` atomically (a temporary file, fsync, rename), in the
protocol's codec (msgpack, arrays as typed binary). On start the server reads every state file;
one that does not decode, lacks a field, or was written for another format or protocol version
is refused with a ``StateError`` naming the file and the problem — never silently reused.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

from protocol.codec import CodecError, decode, encode
from protocol.messages import PROTOCOL_VERSION

__all__ = ["STATE_FORMAT", "StateError", "save_state", "load_states", "state_path"]

STATE_FORMAT = "uwb-ibe/session-state/1"


class StateError(ValueError):
    """A state file that cannot be used (corrupt, incomplete, or another version)."""


def state_path(directory, vehicle: str) -> Path:
    """DIR/<vehicle>.state, the vehicle id made safe for a file name."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", vehicle)
    return Path(directory) / f"{safe}.state"


def save_state(directory, state: dict) -> Path:
    """Write one session's state atomically; returns the file."""
    path = state_path(directory, state["vehicle"])
    path.parent.mkdir(parents=True, exist_ok=True)
    data = encode({"format": STATE_FORMAT, "protocol_version": PROTOCOL_VERSION, **state})
    tmp = path.with_suffix(".state.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


_REQUIRED = ("vehicle", "hello", "iteration", "baro_offset", "filter", "last_update")


def load_states(directory) -> dict:
    """vehicle → state dict for every ``*.state`` file in ``directory`` (missing dir: none)."""
    directory = Path(directory)
    if not directory.exists():
        return {}
    out = {}
    for path in sorted(directory.glob("*.state")):
        try:
            state = decode(path.read_bytes())
        except (OSError, CodecError) as exc:
            raise StateError(f"state file {path} is corrupt ({exc}); move it away to start that vehicle afresh") from None
        if not isinstance(state, dict):
            raise StateError(f"state file {path} does not hold a session state")
        if state.get("format") != STATE_FORMAT or state.get("protocol_version") != PROTOCOL_VERSION:
            raise StateError(f"state file {path} is {state.get('format')!r} for protocol version "
                             f"{state.get('protocol_version')!r}; this server reads {STATE_FORMAT!r} for version "
                             f"{PROTOCOL_VERSION}: move it away to start that vehicle afresh")
        missing = [k for k in _REQUIRED if k not in state]
        if missing:
            raise StateError(f"state file {path} lacks {', '.join(missing)}; move it away to start afresh")
        out[state["vehicle"]] = state
    return out
