"""The lab: what is run, and the tables made from the runs. It sits above `algorithms/` and reads the algorithms
only through `experiments.registry`; nothing below it (`offrl/`, `world_model/`, `algorithms/`) imports it.

    registry.py            the algorithms: name, display name, script, config class and sections, ablation flags
    results.py             finished run folders read into the cells of a table, and the checks that keep them honest
    runner.py              the plan of runs that fills the tables, and the job runner that trains them
    tables.py              main and ablation tables, learning curves, and the command line:
                           python -m experiments.tables plan|main|ablation|curves
    dataset_comparison.py  one dataset's ReBRAC / MoReBRAC / MORE comparison end to end on one GPU
"""
