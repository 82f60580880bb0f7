"""The Snakemake workflow on a tiny sample world: locally, and through a real one-node Slurm."""
from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from scanfit.errors import ScanfitError
from scanfit.io.artifacts import load_template, read_artifact
from scanfit.io.inputs import read_project
from scanfit.pipeline.workflow import job_benchmarks
from scanfit.world.build import build_world, get_preset

REPO = Path(__file__).resolve().parents[1]
SNAKEFILE = REPO / "workflows" / "Snakefile"
CLUSTER = REPO / "workflows" / "slurm" / "local-cluster.sh"
SNAKEMAKE = Path(sys.executable).with_name("snakemake")

pytestmark = pytest.mark.skipif(not SNAKEMAKE.exists(), reason="snakemake is not installed")


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("wf") / "tiny"
    build_world(folder, get_preset("tiny"), seed=1, progress=False)
    return folder


# A decimated template, a short fit and a one-component model of the tiny world's two subjects
# keep the whole chain at a few minutes on one core; a checkpoint after every fit round gives
# the kill below a state to resume from.
FIT_ITERATIONS = "5,5,20,10"
SMALL = ["template_vertices=1500", f"fit_iterations={FIT_ITERATIONS}", "checkpoint_every=0", "ppca_components=1",
         "ppca_offset_components=1", "ppca_iterations=2"]


def workflow_command(world: Path, out: Path, profile: str, config: dict[str, str] | None = None,
                     targets: tuple[Path, ...] = ()) -> list[str]:
    """The workflow's Snakemake command on ``world`` with SMALL's config, ``config`` overriding it."""
    settings = dict(item.split("=", 1) for item in SMALL) | (config or {})
    return [str(SNAKEMAKE), *map(str, targets), "-s", str(SNAKEFILE),
            "--profile", str(REPO / "workflows" / "profiles" / profile),
            "--config", f"project={world / 'project.yaml'}", f"out={out}", *(f"{k}={v}" for k, v in settings.items())]


def run_workflow(world: Path, out: Path, profile: str, env: dict | None = None, config: dict[str, str] | None = None,
                 targets: tuple[Path, ...] = (), timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run(workflow_command(world, out, profile, config, targets), cwd=out.parent, capture_output=True,
                          text=True, env=env, timeout=timeout)


def fit_by_hand(world: Path, out: Path, subject: str, character: Path, iterations: str) -> list[str]:
    """The `scanfit fit` command the workflow's fit rule runs, on the workflow's artifacts in ``out``."""
    return [str(SNAKEMAKE.with_name("scanfit")), "fit", str(world / "project.yaml"), "--subject", subject,
            "--template", str(out / "template.h5"), "--weights", str(out / "weights.h5"),
            "--skeletons", str(out / "skeletons.h5"), "--matched", str(out / "matched"), "--out", str(character),
            "--iterations", iterations]


# The by-hand reference fits run with one BLAS thread, like the workflow's jobs.
ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def assert_same_character(resumed: Path, uninterrupted: Path) -> None:
    """Equal to the issue's 1e-10 of each array's largest value: the by-hand fit runs in another
    process, where BLAS may still order its sums differently (seen: 4e-14 m apart, and 1.5e-12 m
    on a bone length near zero)."""
    got, want = character_arrays(resumed), character_arrays(uninterrupted)
    for name, value in want.items():
        np.testing.assert_allclose(got[name], value, rtol=0, atol=1e-10 * np.abs(value).max(), err_msg=name)


def check_outputs(world: Path, out: Path) -> None:
    """Every artifact of the workflow is there, readable, and made for the same template."""
    bundle = load_template(out / "template.h5")
    read_artifact(out / "weights.h5", "weights", bundle.hash)
    read_artifact(out / "skeletons.h5", "skeletons", bundle.hash)
    project = read_project(world / "project.yaml")
    for _, scan in project.scans:
        read_artifact(out / "matched" / f"{scan.id}.h5", "matched", bundle.hash)
    many_pose = max(project.subjects, key=lambda s: len(s.scans))
    character = read_artifact(out / "characters" / f"{many_pose.id}.h5", "character", bundle.hash)
    assert character.attributes["status"] == "complete"
    model = read_artifact(out / "model.h5", "model", bundle.hash)
    assert model.attributes["status"] == "complete" and model["components"].shape[1] == 1
    page = (out / "report.html").read_text()
    assert "data:image/png;base64," in page and "<img src='http" not in page
    jobs = job_benchmarks(out)
    assert sorted({job.rule for job in jobs}) == ["fit", "ik", "match", "ppca", "report", "skin_init", "template"]
    assert sorted(job.name for job in jobs if job.rule == "match") == sorted(scan.id for _, scan in project.scans)
    assert all(job.seconds > 0 for job in jobs)
    assert max(job.peak_rss_gb for job in jobs) > 0.05   # a Python process with numpy and scipy imported


def test_job_benchmarks_reads_snakemakes_records(tmp_path: Path):
    header = "s\th:m:s\tmax_rss\tmax_vms\tmax_uss\tmax_pss\tio_in\tio_out\tmean_load\tcpu_time\n"
    (tmp_path / "benchmarks" / "match").mkdir(parents=True)
    (tmp_path / "benchmarks" / "ik.tsv").write_text(header + "12.5\t0:00:12\t512.0\t900\t500\t505\t1\t2\t95\t11.0\n")
    (tmp_path / "benchmarks" / "match" / "s00_a.tsv").write_text(header + "0.3\t0:00:00\tNA\tNA\tNA\tNA\tNA\tNA\tNA\tNA\n")
    ik, match = job_benchmarks(tmp_path)
    assert (ik.rule, ik.name, ik.seconds, ik.cpu_seconds, ik.peak_rss_gb) == ("ik", "ik", 12.5, 11.0, 0.5)
    assert (match.rule, match.name, match.seconds, match.cpu_seconds, match.peak_rss_gb) == ("match", "s00_a", 0.3, 0, 0)
    (tmp_path / "benchmarks" / "ppca.tsv").write_text(header)
    with pytest.raises(ScanfitError, match="ppca.tsv: not a Snakemake benchmark record"):
        job_benchmarks(tmp_path)


def character_arrays(path: Path) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as h5:
        return {name: h5[name][()] for name in ("dress", "bones", "scans/poses", "weights/data",
                                                 "correctives/offsets", "variances", "fit/log")}


def test_local_workflow_killed_during_fit_resumes_to_the_same_character(tiny_world: Path, tmp_path: Path):
    out = tmp_path / "work"
    out.mkdir()
    subject = max(read_project(tiny_world / "project.yaml").subjects, key=lambda s: len(s.scans)).id
    checkpoint = out / "characters" / f"{subject}.checkpoint.h5"
    # Killed as a terminal's Ctrl-C or a scheduler kills: a signal to the whole process group.
    first = subprocess.Popen(workflow_command(tiny_world, out, "local"), cwd=tmp_path, start_new_session=True,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 600
    while not checkpoint.exists() and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert first.poll() is None, "the workflow ended before the fit wrote a checkpoint:\n" + first.stdout.read()[-3000:]
    os.killpg(first.pid, signal.SIGTERM)
    log = first.communicate(timeout=120)[0]
    assert first.returncode != 0, log[-3000:]
    assert not (out / "characters" / f"{subject}.h5").exists()
    with h5py.File(checkpoint, "r") as h5:
        assert h5.attrs["status"] == "checkpoint", "the fit was complete before the kill"
    # The fit starts as soon as its subject's scans are matched (rule priorities): the other
    # subject's matches may still be to do.
    matched = {p.name: p.stat().st_mtime_ns for p in (out / "matched").glob("*.h5")}
    n_scans = len(read_project(tiny_world / "project.yaml").scans)
    assert matched

    again = run_workflow(tiny_world, out, "local")
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    check_outputs(tiny_world, out)
    after = {p.name: p.stat().st_mtime_ns for p in (out / "matched").glob("*.h5")}
    assert len(after) == n_scans and all(after[name] == stamp for name, stamp in matched.items())
    assert (again.stdout + again.stderr).count("rule match:") == n_scans - len(matched)
    assert "resuming at stage" in (out / "characters" / f"{subject}.checkpoint.h5.log").read_text()

    # The same fit run by hand, uninterrupted, gives the same character.
    reference = tmp_path / "reference.h5"
    by_hand = subprocess.run(fit_by_hand(tiny_world, out, subject, reference, FIT_ITERATIONS), capture_output=True,
                             text=True, timeout=600, env=os.environ | ONE_THREAD)
    assert by_hand.returncode == 0, by_hand.stderr[-3000:]
    assert_same_character(out / "characters" / f"{subject}.h5", reference)

    stamp = (out / "skeletons.h5").stat().st_mtime_ns
    idle = run_workflow(tiny_world, out, "local")
    assert idle.returncode == 0, idle.stderr[-3000:]
    assert "Nothing to be done" in idle.stdout + idle.stderr
    assert (out / "skeletons.h5").stat().st_mtime_ns == stamp


def test_local_cluster_replaces_only_an_abandoned_system_config(tmp_path):
    """start links /etc/slurm/slurm.conf to its own config; a link a killed run left behind
    (its daemons gone, its starter gone, or its folder deleted) is taken over, anything else
    is refused."""
    def abandoned(conf: Path) -> bool:
        return subprocess.run(["bash", str(CLUSTER), "abandoned", str(conf)], capture_output=True).returncode == 0

    left = tmp_path / "left"
    left.mkdir()
    (left / "slurm.conf").write_text("ClusterName=scanfit-local\nSlurmctldHost=localhost\n")
    dead = subprocess.Popen(["true"])
    dead.wait()
    (left / "slurmctld.pid").write_text(f"{dead.pid}\n")
    assert abandoned(left / "slurm.conf")
    assert abandoned(tmp_path / "deleted" / "slurm.conf")
    # A live daemon (a process by that name) keeps the link: another cluster is running,
    # unless the process that started it (its owner file: pid and start time) is gone.
    daemon = tmp_path / "slurmd"
    shutil.copy(shutil.which("sleep"), daemon)
    live = subprocess.Popen([str(daemon), "30"])
    try:
        (left / "slurmd.pid").write_text(f"{live.pid}\n")
        assert not abandoned(left / "slurm.conf")
        started = Path(f"/proc/{os.getpid()}/stat").read_text().rsplit(") ", 1)[1].split()[19]
        (left / "owner").write_text(f"{os.getpid()} {started}\n")
        assert not abandoned(left / "slurm.conf")
        (left / "owner").write_text(f"{dead.pid} {started}\n")
        assert abandoned(left / "slurm.conf")
    finally:
        live.kill()
        live.wait()
    foreign = tmp_path / "site.conf"
    foreign.write_text("ClusterName=production\n")
    assert not abandoned(foreign)


@pytest.fixture(scope="module")
def slurm_cluster(tmp_path_factory) -> dict:
    """A one-node Slurm on localhost for this module's tests, or the running cluster whose
    slurm.conf SCANFIT_TEST_SLURM_CONF names; the environment its clients need."""
    running = os.environ.get("SCANFIT_TEST_SLURM_CONF")
    if running:
        yield {**os.environ, "SLURM_CONF": running}
        return
    if not (shutil.which("slurmctld") and shutil.which("slurmd") and shutil.which("munged")):
        pytest.skip("Slurm and munge are not installed (scripts/install-slurm.sh)")
    if os.geteuid() != 0:
        pytest.skip("the local Slurm cluster needs root")
    state = tmp_path_factory.mktemp("slurm")
    started = subprocess.run(["bash", str(CLUSTER), "start", str(state)], capture_output=True, text=True)
    try:
        assert started.returncode == 0, started.stdout + started.stderr
        yield {**os.environ, "SLURM_CONF": str(state / "slurm.conf")}
    finally:
        subprocess.run(["bash", str(CLUSTER), "stop", str(state)], capture_output=True, text=True)


@pytest.fixture(scope="module")
def slurm_run(tiny_world: Path, tmp_path_factory, slurm_cluster: dict) -> tuple[Path, str]:
    """The whole workflow on the tiny world through the Slurm profile: its work folder and log."""
    out = tmp_path_factory.mktemp("slurm_run") / "work"
    out.mkdir()
    result = run_workflow(tiny_world, out, "slurm", env=slurm_cluster)
    assert result.returncode == 0, result.stderr[-3000:]
    return out, result.stdout + result.stderr


def test_slurm_profile_runs_through_the_batch_system(tiny_world: Path, slurm_run: tuple[Path, str]):
    out, log = slurm_run
    assert "has been submitted with SLURM jobid" in log
    check_outputs(tiny_world, out)


# Enough fit iterations to outlast a one-minute time limit (Slurm's granularity, enforced up to
# half a minute late) well: about three minutes on a lightly loaded machine (2500 stage-2
# iterations took 77 s at a load of 2 on 2 cores, too close to the limit: the job was then cut
# only in Snakemake's wrap-up); the resubmissions' longer limits (two, three, ... minutes) let
# it finish on a loaded one.
TIME_LIMITED_FIT = "5,5,6000,10"


def test_slurm_time_limit_cuts_the_fit_which_resubmits_and_resumes(tiny_world: Path, slurm_run: tuple[Path, str],
                                                                   slurm_cluster: dict, tmp_path: Path):
    out = tmp_path / "work"
    out.mkdir()
    # The Slurm run's upstream artifacts, mtimes kept, so that only the fit is left to do.
    for name in ("template.h5", "weights.h5", "skeletons.h5"):
        shutil.copy2(slurm_run[0] / name, out / name)
    shutil.copytree(slurm_run[0] / "matched", out / "matched")
    subject = max(read_project(tiny_world / "project.yaml").subjects, key=lambda s: len(s.scans)).id
    character = out / "characters" / f"{subject}.h5"
    # The uninterrupted fit runs by hand on the other core meanwhile.
    reference = tmp_path / "reference.h5"
    by_hand = subprocess.Popen(fit_by_hand(tiny_world, out, subject, reference, TIME_LIMITED_FIT), text=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=os.environ | ONE_THREAD)
    try:
        limited = run_workflow(tiny_world, out, "slurm", env=slurm_cluster, targets=(character,),
                               config={"fit_iterations": TIME_LIMITED_FIT, "fit_runtime": "1"},
                               timeout=1800)  # up to six attempts (1 + 2 + ... + 6 minutes) on a loaded machine
        log = limited.stdout + limited.stderr
        assert limited.returncode == 0, log[-3000:]
        assert not re.search(r"^rule (template|skin_init|ik|match):", log, re.M), "upstream work was redone"
        # Slurm cut the first job at its time limit, Snakemake resubmitted it, and the stage
        # continued from the checkpoint the SIGTERM made it write.
        # (The executor keeps the Slurm logs of failed jobs only.)
        cut = [p for p in (tmp_path / ".snakemake" / "slurm_logs" / "rule_fit" / subject).glob("*.log")
               if re.search(r"CANCELLED AT \S+ DUE TO TIME LIMIT", p.read_text())]
        assert cut, log[-3000:]
        assert "Trying to restart job" in log
        # Every resubmission followed a time limit. On a loaded machine a job can also reach
        # its limit after the fit inside it has finished (in Snakemake's wrap-up; seen once,
        # its log then has no CANCELLED line), which costs one more, idle, submission.
        submitted = log.count("has been submitted with SLURM jobid")
        assert log.count("SLURM status is: 'TIMEOUT'") == submitted - 1 >= len(cut), log[-3000:]
        stage_log = (out / "characters" / f"{subject}.checkpoint.h5.log").read_text()
        assert 1 <= stage_log.count("fit: stopped by signal 15") <= submitted - 1, stage_log
        assert "resuming at stage" in stage_log.partition("fit: stopped by signal 15")[2], stage_log
        assert read_artifact(character, "character").attributes["status"] == "complete"
        assert by_hand.wait(timeout=600) == 0, by_hand.stderr.read()[-3000:]
        assert_same_character(character, reference)
    finally:
        if by_hand.poll() is None:
            by_hand.kill()
            by_hand.wait()


def test_scanfit_run_is_the_snakemake_command(tiny_world: Path, tmp_path: Path):
    scanfit = str(SNAKEMAKE.with_name("scanfit"))
    out = tmp_path / "work"
    dry = subprocess.run([scanfit, "run", str(tiny_world), "--out", str(out), "--config", "template_vertices=1500",
                          "--", "--dry-run"], capture_output=True, text=True, timeout=300)
    assert dry.returncode == 0, dry.stderr[-3000:]
    first = dry.stdout.splitlines()[0].split()
    assert first[:3] == [str(SNAKEMAKE), "-s", str(SNAKEFILE)]
    assert str(REPO / "workflows" / "profiles" / "local") in first and f"out={out}" in first
    assert "template_vertices=1500" in first and first[-1] == "--dry-run"
    assert "rule fit:" in dry.stdout + dry.stderr and "rule ppca:" in dry.stdout + dry.stderr
    assert "--holdout-subject" not in dry.stdout + dry.stderr
    assert not out.exists() or not any(out.iterdir())
    subjects = [s.id for s in read_project(tiny_world / "project.yaml").subjects]
    held = subprocess.run([scanfit, "run", str(tiny_world), "--out", str(out), "--config",
                           f"ppca_holdout_subjects={subjects[-1]}", "--", "--dry-run"],
                          capture_output=True, text=True, timeout=300)
    assert held.returncode == 0, held.stderr[-3000:]
    assert f"--holdout-subject {subjects[-1]}" in held.stdout + held.stderr
    unknown = subprocess.run([scanfit, "run", str(tiny_world), "--out", str(out), "--config",
                              "ppca_holdout_subjects=nobody", "--", "--dry-run"], capture_output=True, text=True,
                             timeout=300)
    assert unknown.returncode != 0
    assert "ppca_holdout_subjects names unknown subjects nobody" in unknown.stdout + unknown.stderr
    bad = subprocess.run([scanfit, "run", str(tiny_world), "--profile", str(tmp_path / "nowhere")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and str(tmp_path / "nowhere") in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
