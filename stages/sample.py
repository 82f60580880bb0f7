"""``scanfit sample build DIR``: write a simulated sample project with ground truth."""
from __future__ import annotations

import click

from scanfit.world.build import PRESETS, build_world


@click.group("sample")
def command() -> None:
    """Simulated sample worlds: MakeHuman bodies, virtual scanner, ground truth."""


@command.command("build")
@click.argument("folder", type=click.Path(file_okay=False))
@click.option("--preset", default="small", show_default=True,
              help=f"world size: {', '.join(PRESETS)} (paper = §1.2's 1 x 69, 5 x 16, 44 x 2 scans)")
@click.option("--seed", default=0, show_default=True, type=int, help="random seed; same seed, same world")
@click.option("--force", is_flag=True, help="replace the contents of an existing non-empty FOLDER")
def build(folder: str, preset: str, seed: int, force: bool) -> None:
    """Write a complete scanfit project into FOLDER, and its ground truth into FOLDER/truth."""
    summary = build_world(folder, preset, seed=seed, force=force, progress=True)
    click.echo(f"{summary['n_scans']} scans of {summary['n_subjects']} subjects in {folder} "
               f"({summary['build_seconds']:.0f} s); observed fraction "
               f"{summary['observed_fraction_mean']:.2f} (min {summary['observed_fraction_min']:.2f}, "
               f"max {summary['observed_fraction_max']:.2f}); marker noise {summary['marker_noise_mm']:.1f} mm RMS")
