"""The run stage's workflow: the installed Snakefile and profiles (``scanfit.workflows``) and
the Snakemake command line of a run, so that what ``scanfit run`` does stays runnable by hand."""
from __future__ import annotations

import sys
from importlib import resources
from pathlib import Path

from scanfit.errors import ScanfitError


def workflow_folder() -> Path:
    """The installed workflow: the ``scanfit.workflows`` package's folder (Snakefile, profiles)."""
    folder = Path(str(resources.files("scanfit.workflows")))
    if not (folder / "Snakefile").is_file():
        raise ScanfitError(f"{folder / 'Snakefile'}: the scanfit installation has no workflow; reinstall scanfit")
    return folder


def snakemake_command(project: Path, out: Path, profile: str, config: tuple[str, ...] = (),
                      extra: tuple[str, ...] = ()) -> list[str]:
    """The Snakemake command line of a run (profile: 'local', 'slurm' or a profile folder)."""
    folder = workflow_folder()
    profile_dir = folder / "profiles" / profile if (folder / "profiles" / profile).is_dir() else Path(profile)
    if not (profile_dir / "config.yaml").is_file():
        raise ScanfitError(f"{profile_dir}: not a Snakemake profile (no config.yaml); use local, slurm or a "
                           "profile folder")
    snakemake = Path(sys.executable).with_name("snakemake")
    return [str(snakemake), "-s", str(folder / "Snakefile"), "--profile", str(profile_dir.resolve()),
            "--config", f"project={project}", f"out={out}", *config, *extra]
