"""The ``scanfit`` command: a click group with one subcommand per pipeline stage."""
from __future__ import annotations

import importlib
import pkgutil
import sys

import click

from scanfit import __version__, stages
from scanfit.errors import ScanfitError


class ScanfitGroup(click.Group):
    """The stage group: one subcommand per ``scanfit.stages.<module>`` that defines ``command``.

    Stages are found by module name (``skin_init`` is ``skin-init``) and imported only when
    invoked or listed, so ``scanfit match`` does not pay for importing every other stage's
    libraries, and a new stage needs no edit here. A :class:`ScanfitError` becomes a one-line
    message and exit code 2.
    """

    def list_commands(self, ctx: click.Context) -> list[str]:
        names = (m.name for m in pkgutil.iter_modules(stages.__path__))
        return sorted(n.replace("_", "-") for n in names if n != "cli" and not n.startswith("_")
                      and self.get_command(ctx, n.replace("_", "-")) is not None)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        module_name = name.replace("-", "_")
        if module_name == "cli" or module_name.startswith("_") or not module_name.isidentifier():
            return None
        try:
            module = importlib.import_module(f"scanfit.stages.{module_name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"scanfit.stages.{module_name}":
                return None
            raise
        command = getattr(module, "command", None)
        return command if isinstance(command, click.Command) and command.name == name else None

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
