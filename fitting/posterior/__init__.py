"""Posteriors of a fit's constants.

* :mod:`~fitting.posterior.density`: the log-density (likelihood × prior) in the sampled coordinates;
* :mod:`~fitting.posterior.sampling`: the walkers' start, :func:`sample_posterior`, :func:`analyse`;
* :mod:`~fitting.posterior.emcee`, :mod:`~fitting.posterior.nuts`: the samplers;
* :mod:`~fitting.posterior.diagnostics`: ESS, R̂, the Laplace comparison, interval hits;
* :mod:`~fitting.posterior.steps`: per-frame one-step predictions;
* :mod:`~fitting.posterior.sbc`: calibration of the intervals over synthetic replicates;
* :mod:`~fitting.posterior.report`: ``posterior.json``, ``posterior.md`` and figures;
* ``python -m fitting.posterior``: the command line (:mod:`~fitting.posterior.__main__`).
"""
