#!/usr/bin/env bash
# Install Debian's Slurm (slurmctld, slurmd, client) and munge, for the workflow's Slurm test.
# Only what workflows/slurm/local-cluster.sh needs; skipped when already installed.
set -euo pipefail
if command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null \
        && command -v sbatch >/dev/null; then
    exit 0
fi
if ! command -v apt-get >/dev/null || [ "$(id -u)" != 0 ]; then
    echo "install-slurm: needs root and apt-get to install slurm-wlm and munge;" \
         "the Slurm workflow test will be skipped" >&2
    # CI must test the batch path for real, so there a missing Slurm is a failure.
    [ "${CI:-}" = true ] && exit 1
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends slurmctld slurmd slurm-client munge >/dev/null
