"""Evaluation: VLN metrics on real runs of the services, reports, plots, comparisons."""
