# Submit every job to Slurm (snakemake-executor-plugin-slurm). Resources per rule are in the
# Snakefile (mem_mb, runtime in minutes); defaults below. Without an accounting database the
# executor must poll with squeue, or it waits forever.
executor: slurm
jobs: 8
printshellcmds: true
rerun-incomplete: true
latency-wait: 30
slurm-status-command: squeue
default-resources:
  mem_mb: 2000
  runtime: 30
  cpus_per_task: 1
# A failed job is resubmitted twice. fit and ppca checkpoint and exit 75 on the SIGTERM that
# Slurm sends at the time limit: they are resubmitted up to five times, each attempt continuing
# from the checkpoint with a longer time limit (runtime scales with the attempt in the Snakefile).
retries: 2
preemptible-rules: [fit, ppca]
preemptible-retries: 5
slurm-no-account: true
slurm-init-seconds-before-status-checks: 5
