"""The stage DAG, its cache and executors, recording sources, the dataset writer and
the `d3nav` command line."""

__version__ = "0.1.0"
