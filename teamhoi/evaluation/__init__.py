"""Evaluation of policies with the paper's metrics (spec 10): `teamhoi eval`."""
