"""Click options shared by the stages that learn from matched scans (fit, variances, ppca)."""
from __future__ import annotations

from typing import Callable

import click

_LEARNING_INPUTS = (
    click.option("--template", "template_path", type=click.Path(dir_okay=False), required=True,
                 help="Template (scanfit template build)."),
    click.option("--weights", "weights_path", type=click.Path(dir_okay=False), required=True,
                 help="Initial weights (scanfit skin-init)."),
    click.option("--skeletons", "skeletons_path", type=click.Path(dir_okay=False), required=True,
                 help="Bones and poses (scanfit ik)."),
    click.option("--matched", "matched_dir", type=click.Path(file_okay=False), required=True,
                 help="Folder of matched/<scan>.h5 (scanfit match)."),
)


def learning_inputs(command: Callable) -> Callable:
    """Add ``--template --weights --skeletons --matched`` (as ``template_path``, ``weights_path``,
    ``skeletons_path``, ``matched_dir``) to a click command, in that order in ``--help``."""
    for option in reversed(_LEARNING_INPUTS):
        command = option(command)
    return command
