"""``scanfit schemas``: print every artifact schema (the on-disk formats)."""
from __future__ import annotations

import click

from scanfit.io.schema import describe_schemas


@click.command("schemas")
def command() -> None:
    """List every HDF5 artifact scanfit writes, with its version and datasets."""
    click.echo(describe_schemas())
