# Run every job on this machine.
cores: all
printshellcmds: true
rerun-incomplete: true
keep-going: false
# Snakemake re-runs its job selection (stat-ing every ready job's inputs) once per rate-limit
# timespan for every job it has started, so with the default of 1 s a run of a few hundred
# matches kept its scheduler at about half a core; 10 s costs at most 10 s at the end of a run.
max-jobs-per-timespan: "10000/10s"
