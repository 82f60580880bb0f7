"""The ``scanfit`` command: a click group with one subcommand per pipeline stage."""
from __future__ import annotations

import sys

import click

from scanfit import __version__
from scanfit.errors import ScanfitError


class ScanfitGroup(click.Group):
    """A click group that turns :class:`ScanfitError` into a one-line message and exit code 2."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except ScanfitError as exc:
            click.echo(f"scanfit: error: {exc}", err=True)
            sys.exit(2)


@click.group(cls=ScanfitGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="scanfit")
def main() -> None:
    """Learn an animatable body model of identity and pose from 3D range scans.

    Each subcommand is one stage of Allen et al. (SCA 2006); stages read and write HDF5
    artifacts, so they can be chained by the workflow in ``workflows/`` or run by hand.
    """


def _register() -> None:
    # Every module of the stages package that defines a click ``command`` is a subcommand, so a
    # new stage needs no edit here.
    import importlib
    import pkgutil

    import stages

    for info in sorted(pkgutil.iter_modules(stages.__path__), key=lambda m: m.name):
        if info.name in {"cli"} or info.name.startswith("_"):
            continue
        module = importlib.import_module(f"stages.{info.name}")
        if isinstance(getattr(module, "command", None), click.Command):
            main.add_command(module.command)


_register()
