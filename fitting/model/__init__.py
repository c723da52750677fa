"""What is fitted: a capture's frames, the simulated scene, the fitted coordinates θ, r(θ).

* :mod:`~fitting.model.capture_data`: the fitted frames of a ``capture.npz``;
* :mod:`~fitting.model.placement`: the initial state placed from a frame's samples;
* :mod:`~fitting.model.observe`, :mod:`~fitting.model.geometry`: where an observation lies on the mesh;
* :mod:`~fitting.model.scene`: mesh, handles, colliders, initial state, the fitted frames;
* :mod:`~fitting.model.parameters`: :class:`FreeParameters`, θ ↔ the constants (log/linear, bounds);
* :mod:`~fitting.model.windows`: the window stages' frame counts;
* :mod:`~fitting.model.problem`: :class:`Problem`, the whitened residuals r(θ);
* :mod:`~fitting.model.prepared`: :func:`prepare`, a configuration made ready to fit.
"""
