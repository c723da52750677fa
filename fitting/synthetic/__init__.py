"""Synthetic captures with known constants (:mod:`fitting.synthetic.truth`; the command line
``python -m fitting.synthetic truth.yaml OUT``)."""

from fitting.synthetic.truth import TruthConfig, load_truth, sampled_capture, simulate_truth, write_synthetic

__all__ = ["TruthConfig", "load_truth", "sampled_capture", "simulate_truth", "write_synthetic"]
