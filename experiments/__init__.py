"""Research reruns that are not the product: the thesis reproduction and the probes.

Runnable (``python -m experiments.thesis``, ``python -m experiments.probes.<name>``) and lightly
tested; nothing in ``inspect_env``, ``detector`` or ``agents`` imports this package.
"""
