"""Session state on disk (``uwb-ibe offboard serve --state-dir DIR``): nothing learned is lost.

After every update the server writes the vehicle's session — the hello it was opened with, the
RLS filters' state (Φ, S, θ per anchor and profile), the lap index, the barometer offset and the
last bias_update — to ``DIR/<vehicle>.state`` (``state_path``: ids that are not plain get a hash of
the exact id in the name) atomically (a temporary file, fsync, rename), in the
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


def _legacy_path(directory, vehicle: str) -> Path:
    return Path(directory) / (re.sub(r"[^A-Za-z0-9._-]", "_", vehicle) + ".state")


def state_path(directory, vehicle: str) -> Path:
    """DIR/<vehicle>.state for an id of lower-case letters, digits and ``._-`` alone; any other
    id has its characters outside those replaced by ``_`` and 16 hex digits of the SHA-256 of
    the exact id appended (``fleet_a-3f1c….state``), so ids that differ only there (``fleet/a``,
    ``fleet_a``, ``fleet a``, ``drone-α``, ``drone-β``) or only in case (on a case-insensitive
    file system) never share a file."""
    import hashlib

    if re.fullmatch(r"[a-z0-9._-]+", vehicle) and not vehicle.startswith("."):
        return Path(directory) / f"{vehicle}.state"
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", vehicle).lstrip(".")
    digest = hashlib.sha256(vehicle.encode("utf-8", "surrogatepass")).hexdigest()[:16]
    return Path(directory) / f"{safe}-{digest}.state"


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
    legacy = _legacy_path(directory, state["vehicle"])
    if legacy != path and legacy.exists():
        # the file an earlier version named for this id: gone once the new one is written (if it
        # holds this vehicle; another vehicle's file that collided there is left alone)
        try:
            if decode(legacy.read_bytes()).get("vehicle") == state["vehicle"]:
                legacy.unlink()
        except (OSError, CodecError, AttributeError):
            pass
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
        vehicle = state["vehicle"]
        if vehicle in out:
            raise StateError(f"state files {out[vehicle]['_path']} and {path} both hold vehicle {vehicle!r}; "
                             "move the stale one away")
        out[vehicle] = {**state, "_path": str(path)}
    for state in out.values():
        del state["_path"]
    return out
