"""The lab: what is run (runner.py, dataset_comparison.py) and the tables made from the runs (results.py, tables.py).
It reads the algorithms only through `experiments.registry`; nothing below it imports it.
"""
