"""Experiments: policy evaluation, detector evaluation, the DAgger rounds, baselines and the reproduction."""
