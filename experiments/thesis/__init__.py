"""The thesis's Simple Objects experiments (Ch. 3-6), rerun at CPU sizes.

* :mod:`experiments.thesis.simple_objects`: the Simple Objects point clouds (Ch. 3);
* :mod:`experiments.thesis.training`: the thesis's bare PointNet training and its two
  multi-output configurations;
* :mod:`experiments.thesis.reproduce`: the Ch. 4-6 tables beside the thesis's figures;
* :mod:`experiments.thesis.probes` and :mod:`experiments.thesis.zscore_probes`: the probes of
  the Ch. 5-6 and Ch. 5.1 directions (``docs/thesis-reproduction/README.md``).

Command line: ``python -m experiments.thesis {reproduce,simple-objects}``.
"""
