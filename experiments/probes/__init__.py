"""Research probes behind figures in docs/detector-notes.md and docs/results.md.

Each is a module with a ``main(argv)``: ``python -m experiments.probes.<name> --help``.
"""
