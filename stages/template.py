"""``scanfit template``: build the canonical template artifact from the MakeHuman assets."""
from __future__ import annotations

import time

import click

from scanfit.io.artifacts import load_template
from scanfit.pipeline.template import run


@click.group("template")
def command() -> None:
    """The canonical template mesh M (paper §2.1) and what is derived from it once."""


@command.command("build")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Template artifact to write.")
@click.option("--vertices", "target_vertices", type=click.IntRange(1000, 20000), default=7000,
              show_default=True, help="Target vertex count of the decimated template.")
@click.option("--source", type=click.Path(), default=None, help="MakeHuman asset wheel or folder.")
def build(out: str, target_vertices: int, source: str | None) -> None:
    """Build the template from the MakeHuman HM08 body and write OUT."""
    start = time.perf_counter()
    bundle = run(out, target_vertices, source)
    t = bundle.template
    click.echo(f"template {t.hash[:12]}: {t.n_vertices} vertices, {len(t.faces)} faces, "
               f"{len(t.markers.names)} markers, {bundle.skeleton.n_joints} joints "
               f"-> {out} ({time.perf_counter() - start:.1f} s)")


@command.command("info")
@click.argument("path", type=click.Path(dir_okay=False))
def info(path: str) -> None:
    """Summarise a template artifact."""
    bundle = load_template(path)
    t, s = bundle.template, bundle.skeleton
    click.echo(f"template {t.hash}")
    click.echo(f"  mesh: {t.n_vertices} vertices, {len(t.faces)} faces")
    click.echo(f"  markers: {len(t.markers.names)}")
    click.echo(f"  skeleton: {s.n_joints} joints, {s.n_pose_dofs} pose DOFs, {s.n_bone_dofs} bone DOFs")
    click.echo(f"  influence regions: {len(bundle.influence_names)}, "
               f"deformation regions: {len(bundle.deformation_names)}")
