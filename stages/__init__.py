"""Command-line stages: thin click glue over the :mod:`scanfit` library, one module per stage."""
