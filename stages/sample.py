"""``scanfit sample build DIR``: write a simulated sample project with ground truth."""
from __future__ import annotations

from dataclasses import replace

import click

from scanfit.world.build import PRESETS, build_world, get_preset
from scanfit.world.scanner import SCAN_DENSITIES, scanner_at_density


@click.group("sample")
def command() -> None:
    """Simulated sample worlds: MakeHuman bodies, virtual scanner, ground truth."""


@command.command("build")
@click.argument("folder", type=click.Path(file_okay=False))
@click.option("--preset", default="small", show_default=True,
              help=f"world size: {', '.join(PRESETS)} (paper = §1.2's 1 x 69, 5 x 16, 44 x 2 scans)")
@click.option("--seed", default=0, show_default=True, type=int, help="random seed; same seed, same world")
@click.option("--scan-density", type=click.Choice(list(SCAN_DENSITIES)), default=None,
              help="scan mesh density instead of the preset's: cm (1 cm edges, about 18 500 vertices a "
                   "scan), scanner (2.3 mm, about 300 000: a whole-body laser or structured-light "
                   "scanner), million (1.25 mm, about 1 000 000); the world is named <preset>-<density>")
@click.option("--force", is_flag=True, help="replace the contents of an existing non-empty FOLDER")
def build(folder: str, preset: str, seed: int, scan_density: str | None, force: bool) -> None:
    """Write a complete scanfit project into FOLDER, and its ground truth into FOLDER/truth."""
    chosen = get_preset(preset)
    if scan_density is not None:
        # Another name: the bench does not take a denser world for the preset's own.
        chosen = replace(chosen, name=f"{chosen.name}-{scan_density}",
                         scanner=scanner_at_density(chosen.scanner, scan_density))
    summary = build_world(folder, chosen, seed=seed, force=force, progress=True)
    click.echo(f"{summary['n_scans']} scans of {summary['n_subjects']} subjects in {folder} "
               f"({summary['build_seconds']:.0f} s); observed fraction "
               f"{summary['observed_fraction_mean']:.2f} (min {summary['observed_fraction_min']:.2f}, "
               f"max {summary['observed_fraction_max']:.2f}); marker noise {summary['marker_noise_mm']:.1f} mm RMS")
