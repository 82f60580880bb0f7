"""The run stage's workflow: the installed Snakefile and profiles (``scanfit.workflows``) and
the Snakemake command line of a run, so that what ``scanfit run`` does stays runnable by hand,
and what each of its jobs cost (:func:`job_benchmarks`)."""
from __future__ import annotations

import sys
from dataclasses import dataclass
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


@dataclass(frozen=True)
class JobBenchmark:
    """What one finished job of a run cost, from Snakemake's ``benchmark`` record of it
    (``<out>/benchmarks/<rule>.tsv`` or ``<out>/benchmarks/<rule>/<wildcard>.tsv``): ``seconds``
    wall, ``cpu_seconds`` user + system of the job's processes, ``peak_rss_gb`` the largest
    resident memory of its process tree (GiB; sampled every 0.5 s for the first 15 s, every
    30 s after)."""

    rule: str
    name: str
    seconds: float
    cpu_seconds: float
    peak_rss_gb: float


def job_benchmarks(out: Path) -> list[JobBenchmark]:
    """Every job benchmark of the run whose output folder is ``out`` (the last attempt of each
    job); a record without measurements (a job too short to sample) counts zero memory."""
    records = []
    for path in sorted((Path(out) / "benchmarks").rglob("*.tsv")):
        rows = path.read_text().splitlines()
        if len(rows) < 2:
            raise ScanfitError(f"{path}: not a Snakemake benchmark record (no data row)")
        row = dict(zip(rows[0].split("\t"), rows[-1].split("\t")))
        seconds, cpu, rss = (0.0 if row.get(key, "NA") == "NA" else float(row[key])
                             for key in ("s", "cpu_time", "max_rss"))
        rule = path.parent.name if path.parent.name != "benchmarks" else path.stem
        records.append(JobBenchmark(rule, path.stem, seconds, cpu, rss / 1024.0))
    return records
