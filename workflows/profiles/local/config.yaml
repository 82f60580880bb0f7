# Run every job on this machine.
cores: all
printshellcmds: true
rerun-incomplete: true
keep-going: false
