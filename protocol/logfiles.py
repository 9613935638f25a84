"""On-disk lap logs (protocol/README.md section 8): a recorded flight as a directory of messages.

Each file holds exactly one encoded UWB-IBE/1 message, validated on reading like a frame on the
wire:

* ``hello.msgpack`` — the ``hello`` the vehicle would send (geometry, parametrization, framework,
  tuning);
* ``lap_NNNN.msgpack`` — one ``iteration_log`` per lap (every sensor sample of the lap, the
  onboard estimates, optionally ground truth);
* ``update_NNNN.msgpack`` — optional: the ``bias_update`` the vehicle applied at the end of lap
  NNNN (so a learning flight can be replayed with the same θ);
* ``welcome.msgpack`` — optional: the ``welcome`` the flight started with.

Writing is atomic (a temporary file and a rename): a crash never leaves half a file.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

from uwb_ibe.protocol.codec import CodecError, decode, encode
from uwb_ibe.protocol.messages import ProtocolError, make_message, validate

__all__ = ["write_message", "read_message", "lap_file", "update_file", "lap_files", "LapLogWriter",
           "HELLO_FILE", "WELCOME_FILE"]

HELLO_FILE = "hello.msgpack"
WELCOME_FILE = "welcome.msgpack"
_LAP = re.compile(r"^lap_(\d{4,})\.msgpack$")


def lap_file(directory, iteration: int) -> Path:
    """The path of lap ``iteration``'s log (``lap_NNNN.msgpack``)."""
    return Path(directory) / f"lap_{int(iteration):04d}.msgpack"


def update_file(directory, iteration: int) -> Path:
    """The path of the bias_update applied after lap ``iteration`` (``update_NNNN.msgpack``)."""
    return Path(directory) / f"update_{int(iteration):04d}.msgpack"


def lap_files(directory) -> list:
    """The lap-log files of a directory, in lap order (by the number in the name)."""
    found = [(int(m.group(1)), p) for p in Path(directory).iterdir() if (m := _LAP.match(p.name))]
    return [p for _, p in sorted(found)]


def write_message(path, mtype: str, body: dict, seq: int = 0, sender: str = "vehicle") -> None:
    """Validate one message and write it, encoded, to ``path`` atomically."""
    msg = validate(make_message(mtype, sender, seq, body))
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(encode(msg))
    os.replace(tmp, path)


def read_message(path, expected_type: str) -> dict:
    """Decode and validate one message file; ValueError naming the file on any problem."""
    path = Path(path)
    try:
        msg = validate(decode(path.read_bytes()))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (CodecError, ProtocolError) as exc:
        raise ValueError(f"{path}: not a valid UWB-IBE/1 message: {exc}") from None
    if msg["type"] != expected_type:
        raise ValueError(f"{path}: holds a {msg['type']!r} message, expected {expected_type!r}")
    return msg


class LapLogWriter:
    """Writes a flight's files into ``directory`` (created if missing) as the flight goes."""

    def __init__(self, directory):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)

    def hello(self, body: dict) -> None:
        write_message(self.directory / HELLO_FILE, "hello", body)

    def welcome(self, body: dict) -> None:
        write_message(self.directory / WELCOME_FILE, "welcome", body, sender="server")

    def lap(self, body: dict) -> None:
        """One lap's iteration_log body (its ``iteration`` names the file)."""
        write_message(lap_file(self.directory, body["iteration"]), "iteration_log", body, int(body["iteration"]))

    def update(self, body: dict) -> None:
        """The bias_update applied at the end of lap ``body["iteration"]``."""
        write_message(update_file(self.directory, body["iteration"]), "bias_update", body, int(body["iteration"]),
                      sender="server")
