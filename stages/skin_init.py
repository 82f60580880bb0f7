"""``scanfit skin-init``: initial enveloping weights from the template's influence regions (§4.1.2)."""
from __future__ import annotations

import click

from scanfit.pipeline.skin_init import run


@click.command("skin-init")
@click.option("--template", "template_path", type=click.Path(dir_okay=False), required=True,
              help="Template artifact (scanfit template build).")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Weights artifact to write.")
def command(template_path: str, out: str) -> None:
    """Initial skinning weights: minimise the squared umbrella prior (eq. 10) within the regions."""
    f = run(template_path, out)
    click.echo(f"weights -> {out} ({f['seconds']:.1f} s): "
               f"outside regions {f['max_outside_region']:.1e}, sum error {f['max_sum_error']:.1e}, range [{f['min_weight']:.3g}, {f['max_weight']:.3g}], "
               f"asymmetry {f['max_asymmetry']:.1e}, U² energy {f['energy_regions']:.3g} -> {f['energy']:.3g}")
