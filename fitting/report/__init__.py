"""What a finished fit writes and prints.

* :mod:`~fitting.report.fit_json`: the ``fit.json`` document (strict JSON);
* :mod:`~fitting.report.markdown`: ``report.md`` with its figures (:mod:`~fitting.report.figures`);
* :mod:`~fitting.report.rollout`: ``rollout.npz`` and the OBJ frames;
* :mod:`~fitting.report.summary`: the terminal summary.
"""
