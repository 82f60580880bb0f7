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
# Long stages checkpoint; a job killed by its time limit is resubmitted and resumes.
retries: 2
slurm-no-account: true
slurm-init-seconds-before-status-checks: 5
