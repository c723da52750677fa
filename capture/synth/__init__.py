"""Synthetic captures with exact ground truth: line-art pattern, analytic cloth motion, a true
z-buffer rasteriser, a 2- or 3-camera rig and a writer for the capture-folder format.

Run ``python -m capture.synth <out_folder> [--frames N --size 320x240 --blur]``.
"""
