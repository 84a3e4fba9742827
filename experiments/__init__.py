"""Reproduction of CM2's experiments (Georgakis et al., CVPR 2022) on the embedded benchmark.

``python -m experiments.run --budget small`` runs the baselines and the CM2 variants and writes ``results/``.
"""
