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
@click.option("--vehicle", "vehicles", multiple=True, metavar="ID",
              help="Also write a key pair bound to vehicle ID (repeatable): DIRECTORY/vehicles/ID.key(_secret), "
                   "accepted by the server as ID only, and no other key may speak as ID. Adds to a DIRECTORY "
                   "that already holds keys.")
def keys_generate(directory, vehicles):
    """Write a server key pair and a vehicle key pair into DIRECTORY (one directory serves both
    sides: `offboard serve --curve-keys DIR` and `onboard fly --curve-keys DIR`). The server accepts
    the vehicle public keys in DIRECTORY/authorized/; secret files are mode 0600, the directories
    0700. A DIRECTORY that already holds keys is refused (its pairs would be replaced), unless
    --vehicle adds keys bound to vehicles to it.

    The fleet key (vehicle.key) lets its holders speak as any vehicle id not bound to a key; a
    key from --vehicle ID speaks as ID alone (`onboard fly --vehicle-id ID` takes it from
    DIRECTORY/vehicles/ where it is there). Delete authorized/vehicle.key to accept bound keys only."""
    from uwb_ibe.protocol.transport import CurveKeyError, generate_keys, generate_vehicle_key

    try:
        if not vehicles:
            files = generate_keys(directory)
            click.echo(f"wrote {files['server']} (server), {files['vehicle']} (vehicle), "
                       f"{files['authorized']}/vehicle.key (accepted by the server)")
            return
        for vehicle in vehicles:
            secret = generate_vehicle_key(directory, vehicle)
            click.echo(f"wrote {secret} (vehicle {vehicle}), {directory}/authorized/vehicle-{vehicle}.key "
                       f"(accepted by the server as {vehicle} only)")
    except CurveKeyError as exc:
        raise click.ClickException(str(exc)) from None
