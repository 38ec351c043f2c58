"""Throughput work (issue 19): result comparison, learner variants, scaling, floor analysis."""
