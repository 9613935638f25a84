"""``uwb-ibe keys``: the ZeroMQ CURVE key pairs of the link."""
from __future__ import annotations

from pathlib import Path

import click

__all__ = ["keys", "keys_generate"]


@click.group()
def keys():
    """ZeroMQ CURVE keys for the link."""


@keys.command("generate")
@click.argument("directory", type=click.Path(file_okay=False, path_type=Path))
def keys_generate(directory):
    """Write a server key pair and a vehicle key pair into DIRECTORY (one directory serves both
    sides: `offboard serve --curve-keys DIR` and `onboard fly --curve-keys DIR`). The server accepts
    the vehicle public keys in DIRECTORY/authorized/; secret files are mode 0600, the directories
    0700. A DIRECTORY that already holds keys is refused (its pairs would be replaced)."""
    from protocol.transport import CurveKeyError, generate_keys

    try:
        files = generate_keys(directory)
    except CurveKeyError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"wrote {files['server']} (server), {files['vehicle']} (vehicle), "
               f"{files['authorized']}/vehicle.key (accepted by the server)")
