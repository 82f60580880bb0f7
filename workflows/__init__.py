"""The scanfit workflow: the Snakefile chaining the stages, its local and Slurm profiles, and the
script that starts a one-node Slurm cluster for tests. Found at run time through
``importlib.resources.files("scanfit.workflows")``."""
