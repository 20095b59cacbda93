"""The studies: Experiments I-III, the fault campaign, tunings, the benchmark, the report."""
