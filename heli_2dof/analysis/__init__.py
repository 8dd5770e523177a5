"""Runs as data: metrics from bags, plots, comparison reports, regression replay."""
